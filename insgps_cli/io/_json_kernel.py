"""Compiled scan of fixed-layout JSON payloads (private; see :func:`.mcap_log.decode_json_block`).

One pass over an (n, P) uint8 block of equal-length payloads: every byte outside a number span
must equal the reference payload's, every number span is parsed in place — ``'% .16e'`` spans
(sign or space, d.dddddddddddddddde±XX[X], or ``null`` right-aligned) into an exact 17-digit
integer mantissa and a decimal exponent, unsigned spans (spaces then digits) into their value.
The conversion of mantissa × 10^exponent to float64 stays in numpy (80-bit long double), exactly
as in the plain path, so both give the same bits; tests/test_io_mcap.py compares them.

This replaces about ten full-size numpy temporaries per block (concatenate, compare, matmul):
0.25 s against 0.78 s per 100 k truth payloads of 591 bytes, measured here.
This module imports numba at import time; :mod:`.mcap_log` imports it lazily.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_SP, _MINUS, _PLUS, _DOT, _E, _ZERO = (ord(c) for c in " -+.e0")
_N, _U, _L = ord("n"), ord("u"), ord("l")


@njit(cache=True, nogil=True)
def scan(mat, ref, segs, starts, widths, kinds, slots, p10_off, e_min, e_max, nan_idx, negz_idx, mant, pidx, uval):
    """mat (n, P) uint8; ref (P,) uint8 the reference payload; segs (S, 2) the [start, end) byte
    ranges that are literal (must equal ref); per span j: starts[j], widths[j], kinds[j] (0 = e16,
    1 = unsigned) and slots[j], its row in mant/pidx (e16) or in uval (unsigned).

    An e16 span gives the signed 17-digit integer mantissa (mant) and the index into the caller's
    long-double table of 10^k (pidx = p10_off + exponent - 16), or nan_idx for null, or negz_idx
    for a negative zero (the table holds NaN and -0.0 there). An unsigned span gives its value.
    Returns -1 when every row fits, else the index of the first row that does not (a byte that is
    not the layout's, or a decimal exponent outside [e_min, e_max]).

    Each row is checked without branches (a flag accumulated over its bytes) and refused at its
    end; the mantissa is built as 8 + 9 digits (two short dependency chains)."""
    n = mat.shape[0]
    nj = len(starts)
    ns = segs.shape[0]
    for i in range(n):
        diff = 0
        for k in range(ns):
            for b in range(segs[k, 0], segs[k, 1]):
                diff |= mat[i, b] ^ ref[b]
        bad = diff != 0
        for j in range(nj):
            s = starts[j]
            w = widths[j]
            r = slots[j]
            if kinds[j] == 1:
                # unsigned: spaces, then at least one digit, no space after a digit
                v = np.int64(0)
                seen = False
                for b in range(s, s + w):
                    c = np.int64(mat[i, b])
                    d = c - _ZERO
                    isd = (d >= 0) & (d <= 9)
                    bad |= (not isd) & ((c != _SP) | seen)
                    seen |= isd
                    v = v * 10 + (d if isd else 0)
                bad |= not seen
                uval[r, i] = v
                continue
            c0 = mat[i, s]
            if c0 == _SP and mat[i, s + w - 4] == _N:
                # null, right-aligned: spaces then "null"
                for b in range(s + 1, s + w - 4):
                    bad |= mat[i, b] != _SP
                bad |= (mat[i, s + w - 3] != _U) | (mat[i, s + w - 2] != _L) | (mat[i, s + w - 1] != _L)
                mant[r, i] = 0
                pidx[r, i] = nan_idx
                continue
            hi = np.int64(mat[i, s + 1]) - _ZERO
            bad |= (hi < 0) | (hi > 9)
            for b in range(s + 3, s + 10):
                d = np.int64(mat[i, b]) - _ZERO
                bad |= (d < 0) | (d > 9)
                hi = hi * 10 + d
            lo = np.int64(0)
            for b in range(s + 10, s + 19):
                d = np.int64(mat[i, b]) - _ZERO
                bad |= (d < 0) | (d > 9)
                lo = lo * 10 + d
            e = np.int64(0)
            for b in range(s + 21, s + w):
                d = np.int64(mat[i, b]) - _ZERO
                bad |= (d < 0) | (d > 9)
                e = e * 10 + d
            es = mat[i, s + 20]
            if es == _MINUS:
                e = -e
            bad |= ((mat[i, s + 2] != _DOT) | (mat[i, s + 19] != _E) | ((es != _PLUS) & (es != _MINUS))
                    | ((c0 != _SP) & (c0 != _MINUS)) | (e < e_min) | (e > e_max))
            m = hi * 1_000_000_000 + lo
            neg = c0 == _MINUS
            mant[r, i] = -m if neg else m
            pidx[r, i] = negz_idx if (neg and m == 0) else p10_off + e - 16
        if bad:
            return i
    return -1
