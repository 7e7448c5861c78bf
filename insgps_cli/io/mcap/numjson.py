"""Fixed-width decimal text of float64 / uint columns and the vectorised decode of JSON payloads that share one layout (our JSON truth channel, Foxglove JSON): the writer formats with it, the reader parses with it."""

from __future__ import annotations

import json
import math
import os
import re
from functools import lru_cache

import numpy as np


# =================================================================================================
# Fixed-width decimal text of float64 / uint columns, vectorised (for the JSON truth channel).
#
# Floats are written exactly as Python's ``'% .16e' % x`` (sign or space, 17 significant digits,
# 2- or 3-digit exponent; ``null`` right-aligned for non-finite values): lossless, valid JSON and
# of constant width, so every truth message has the same length. The digits come from an 80-bit
# long-double product x * 10^k (error < 0.011 units of the 17th digit); the few values that lie
# within 0.02 units of a rounding tie are re-formatted by Python, so the text is always the
# correctly rounded one. Without an 80-bit long double everything goes through Python.
# =================================================================================================
_HAVE_LD = np.finfo(np.longdouble).nmant >= 63
_P10_OFF = 400
_PW17 = 10 ** np.arange(16, -1, -1, dtype=np.int64)
_SP, _MINUS, _PLUS, _DOT, _E, _ZERO = (ord(c) for c in " -+.e0")
_E_MIN, _E_MAX = -324, 308      # the decimal exponents of finite float64 ('% .16e' of 5e-324 .. 1.8e308)


@lru_cache(maxsize=1)
def _pow10() -> np.ndarray:
    """10^k as long double for k in [-400, 400] (correctly rounded by strtold)."""
    return np.array([np.longdouble(f"1e{k}") for k in range(-_P10_OFF, _P10_OFF + 1)])


def _e16_text(v: float, big: bool) -> str:
    if not math.isfinite(v):
        return "null".rjust(24 if big else 23)
    t = "% .16e" % v
    if big and len(t) == 23:          # 2-digit exponent in a 3-digit column: zero-pad (e+05 -> e+005)
        t = t[:21] + "0" + t[21:]
    return t


def _python_e16(x: np.ndarray, big: bool) -> np.ndarray:
    rows = [_e16_text(v, big) for v in x.tolist()]
    return np.frombuffer("".join(rows).encode("ascii"), np.uint8).reshape(len(rows), 24 if big else 23)


def format_e16(x) -> np.ndarray:
    """(n,) float64 -> (n, W) uint8 ASCII, each row ``'% .16e' % x`` (``null`` right-aligned for
    nan/inf). W = 23 when every finite exponent has 2 digits, else 24 (3-digit exponents are
    zero-padded, e.g. ``e+005``, valid JSON)."""
    x = np.ascontiguousarray(x, dtype=np.float64).reshape(-1)
    n = len(x)
    fin = np.isfinite(x)
    a = np.where(fin, np.abs(x), 0.0)
    nz = a > 0
    e = np.zeros(n, np.int64)
    if nz.any():
        e[nz] = np.floor(np.log10(a[nz])).astype(np.int64)
    if not _HAVE_LD:
        return _python_e16(x, bool((np.abs(e[fin]) >= 100).any()))
    p10 = _pow10()
    ald = a.astype(np.longdouble)
    for _ in range(4):
        y = ald * p10[_P10_OFF + 16 - e]
        m = np.rint(y).astype(np.int64)
        hi = m >= 10 ** 17
        lo = nz & (m < 10 ** 16)
        if not (hi.any() or lo.any()):
            break
        e = e + hi - lo
    # distance of y from its rounded value; within 0.02 of a tie the long-double error (< 0.011)
    # could flip the rounding: those few values are formatted by Python (correctly rounded)
    near_tie = fin & (np.abs((y - m.astype(np.longdouble)).astype(np.float64)) > 0.48)
    big = bool((np.abs(e[fin]) >= 100).any())
    w = 24 if big else 23
    out = np.empty((w, n), np.uint8)          # filled column by column, transposed at the end
    out[0] = np.where(np.signbit(x), _MINUS, _SP)
    hi = (m // 1_000_000_000).astype(np.uint32)
    lo = (m % 1_000_000_000).astype(np.uint32)
    ten = np.uint32(10)
    # digit j of the 17 goes to column 1 (j = 0) or 2 + j (j >= 1)
    for r, js in ((lo, range(16, 7, -1)), (hi, range(7, -1, -1))):
        for j in js:
            q = r // ten
            out[1 if j == 0 else 2 + j] = (r - q * ten) + _ZERO
            r = q
    out[2] = _DOT
    out[19] = _E
    out[20] = np.where(e < 0, _MINUS, _PLUS)
    ae = np.abs(e)
    if big:
        out[21] = ae // 100 % 10 + _ZERO
    out[w - 2] = ae // 10 % 10 + _ZERO
    out[w - 1] = ae % 10 + _ZERO
    out = np.ascontiguousarray(out.T)
    if near_tie.any():
        out[near_tie] = _python_e16(x[near_tie], big)
    if not fin.all():
        out[~fin] = np.frombuffer(b"null".rjust(w), np.uint8)
    return out


def parse_e16(cols: np.ndarray) -> np.ndarray | None:
    """Inverse of :func:`format_e16` on an (n, W) uint8 block; None if any row has another form."""
    n, w = cols.shape
    if w not in (23, 24):
        return None
    null = (cols == np.frombuffer(b"null".rjust(w), np.uint8)).all(axis=1)
    c = cols[~null] if null.any() else cols
    dg = np.concatenate([c[:, 1:2], c[:, 3:19], c[:, 21:w]], axis=1) - np.uint8(_ZERO)   # uint8 wraps
    ok = (((c[:, 0] == _SP) | (c[:, 0] == _MINUS)).all() and (c[:, 2] == _DOT).all() and (c[:, 19] == _E).all()
          and ((c[:, 20] == _PLUS) | (c[:, 20] == _MINUS)).all() and (dg <= 9).all())
    if not ok:
        return None
    f = dg.astype(np.float64)
    hi = f[:, :8] @ (10.0 ** np.arange(7, -1, -1))        # exact: < 1e8
    lo = f[:, 8:17] @ (10.0 ** np.arange(8, -1, -1))      # exact: < 1e9
    m = hi.astype(np.int64) * 1_000_000_000 + lo.astype(np.int64)
    e = (f[:, 17:] @ (10.0 ** np.arange(w - 22, -1, -1))).astype(np.int64)
    e = np.where(c[:, 20] == _MINUS, -e, e)
    if len(e) and (e.min() < _E_MIN or e.max() > _E_MAX):    # not what format_e16 writes (damaged?)
        return None
    if _HAVE_LD:
        v = (m.astype(np.longdouble) * _pow10()[_P10_OFF + e - 16]).astype(np.float64)
    else:
        v = np.array([float(f"{mi}e{ei - 16}") for mi, ei in zip(m.tolist(), e.tolist())])
    v = np.where(c[:, 0] == _MINUS, -v, v)
    if not null.any():
        return v
    out = np.full(n, np.nan)
    out[~null] = v
    return out


def format_uint(v, width: int) -> np.ndarray:
    """(n,) non-negative ints -> (n, width) uint8, right-aligned decimal, space padded."""
    v = np.asarray(v, dtype=np.int64)
    if (v < 0).any() or (v >= 10 ** width).any():
        raise ValueError(f"integer out of range for width {width}")
    pw = 10 ** np.arange(width - 1, -1, -1, dtype=np.int64)
    d = (v[:, None] // pw) % 10
    lead = np.cumsum(d, axis=1) == 0
    lead[:, -1] = False
    return np.where(lead, _SP, d + _ZERO).astype(np.uint8)


def parse_uint(cols: np.ndarray) -> np.ndarray | None:
    """Inverse of :func:`format_uint`; None when a row is not spaces followed by digits."""
    isd = (cols >= _ZERO) & (cols <= _ZERO + 9)
    iss = cols == _SP
    if not (isd | iss).all() or not isd[:, -1].all():
        return None
    if (np.diff(isd.astype(np.int8), axis=1) < 0).any():   # a space after a digit
        return None
    d = np.where(isd, cols.astype(np.int64) - _ZERO, 0)
    pw = 10 ** np.arange(cols.shape[1] - 1, -1, -1, dtype=np.int64)
    return (d * pw).sum(axis=1)


_JSON_TOKEN = re.compile(rb'\s*(?:"((?:[^"\\]|\\.)*)"\s*:|(-?[0-9][0-9.eE+-]*|null)|([{}\[\],]))')


def _json_spans(first: bytes):
    """Number spans of a flat-object JSON text: list of (path, start, end); None if unsupported."""
    spans, stack, key, pos = [], [], None, 0
    while pos < len(first):
        m = _JSON_TOKEN.match(first, pos)
        if m is None:
            return None if first[pos:].strip() else spans
        k, num, punct = m.groups()
        if k is not None:
            key = k.decode()
        elif num is not None:
            if key is None:
                return None
            start = m.start(2)
            while start > 0 and first[start - 1:start] in (b" ",):
                start -= 1
            spans.append((tuple(stack + [key]), start, m.end(2)))
            key = None
        elif punct == b"{":
            if key is not None:
                stack.append(key)
            key = None
        elif punct == b"}":
            if stack:
                stack.pop()
        elif punct == b"[":
            return None
        pos = m.end()
    return spans


@lru_cache(maxsize=16)
def _json_spans_cached(first: bytes):
    return _json_spans(first)


def decode_json_block(mat: np.ndarray, first: bytes | None = None) -> dict[tuple[str, ...], np.ndarray] | None:
    """Vectorised decode of equal-length JSON payloads written with fixed-width numbers
    (:func:`encode_truth_json`): {path: float64 column}. None when the layout does not fit
    (different literal bytes between rows, other number forms, arrays): use :func:`_decode_json_list`.

    ``first``: the reference payload whose layout every row must have (default: the first row),
    e.g. the channel's first message when a channel is decoded block by block."""
    if first is None:
        first = mat[0].tobytes()
    if len(first) != mat.shape[1]:
        return None
    spans = _json_spans_cached(first)
    if not spans:
        return None
    kinds = [0 if (e - s in (23, 24) and (first[e - 4:e] == b"null" or b"e" in first[s:e])) else 1
             for _p, s, e in spans]
    kernel = _json_scan_kernel()
    if kernel is not None and all(k == 0 or e - s <= 18 for k, (_p, s, e) in zip(kinds, spans)):
        return _decode_json_block_compiled(kernel, mat, first, spans, kinds)
    mask = np.ones(mat.shape[1], bool)
    out: dict = {}
    e16: dict[int, list] = {}          # width -> [(path, start, end)]: parsed together
    for (path, s, e), kind in zip(spans, kinds):
        mask[s:e] = False
        out[path] = None
        if kind == 0:
            e16.setdefault(e - s, []).append((path, s, e))
        else:
            v = parse_uint(mat[:, s:e])
            if v is None:
                return None
            out[path] = v
    n = mat.shape[0]
    for w, grp in e16.items():
        block = np.empty((len(grp), n, w), np.uint8)
        for i, (_p, s, e) in enumerate(grp):
            block[i] = mat[:, s:e]
        v = parse_e16(block.reshape(-1, w))        # row by row: the same numbers as field by field
        if v is None:
            return None
        v = v.reshape(len(grp), n)
        for i, (path, _s, _e) in enumerate(grp):
            out[path] = v[i]
    if not (mat[:, mask] == np.frombuffer(first, np.uint8)[mask]).all():
        return None
    return out


def _json_scan_kernel():
    """The compiled scan of :mod:`._json_kernel`, or None (numba missing, or INSGPS_NO_JIT set:
    the numpy path of :func:`decode_json_block`, which gives the same numbers)."""
    if os.environ.get("INSGPS_NO_JIT", "") not in ("", "0"):
        return None
    if not _HAVE_LD:      # pragma: no cover - the numpy path converts through Python floats then
        return None
    try:
        from .._json_kernel import scan
    except ImportError:   # pragma: no cover - numba is a dependency
        return None
    return scan


@lru_cache(maxsize=1)
def _pow10_ext() -> np.ndarray:
    """_pow10() followed by NaN (null) and -0.0 (0 x -0.0 = -0.0): the compiled scan's table."""
    return np.concatenate([_pow10(), np.array([np.nan, -0.0], np.longdouble)])


def _decode_json_block_compiled(kernel, mat, first, spans, kinds):
    n, w = mat.shape
    ref = np.frombuffer(first, np.uint8)
    lit = np.ones(w + 1, bool)
    for _p, s, e in spans:
        lit[s:e] = False
    lit[w] = False
    edge = np.flatnonzero(np.diff(np.concatenate([[False], lit]).astype(np.int8)))
    segs = edge.reshape(-1, 2).astype(np.int64)          # [start, end) of each literal run
    starts = np.array([s for _p, s, _e in spans], np.int64)
    widths = np.array([e - s for _p, s, e in spans], np.int64)
    kind = np.array(kinds, np.int64)
    slots = np.zeros(len(spans), np.int64)
    n16 = nu = 0
    for i, k in enumerate(kinds):
        if k == 0:
            slots[i], n16 = n16, n16 + 1
        else:
            slots[i], nu = nu, nu + 1
    mant = np.empty((n16, n), np.int64)
    pidx = np.empty((n16, n), np.int64)
    uval = np.empty((nu, n), np.int64)
    table = _pow10_ext()
    if kernel(np.ascontiguousarray(mat), ref, segs, starts, widths, kind, slots, _P10_OFF, _E_MIN, _E_MAX,
              len(table) - 2, len(table) - 1, mant, pidx, uval) >= 0:
        return None
    v = (mant.astype(np.longdouble) * table[pidx]).astype(np.float64) if n16 else None
    return {p: (v[slots[i]] if k == 0 else uval[slots[i]]) for i, ((p, _s, _e), k) in enumerate(zip(spans, kinds))}


def _decode_json_list(payloads: list[bytes]) -> dict[tuple[str, ...], np.ndarray]:
    """Generic JSON decode (one json.loads of all payloads): {path: column} for every numeric
    leaf found in the first message (missing/null -> NaN; integers stay exact as int64 when they
    are all integers)."""
    objs = json.loads(b"[" + b",".join(payloads) + b"]")
    if not objs or not all(isinstance(o, dict) for o in objs):
        raise ValueError("JSON messages are not objects")
    paths: list[tuple[str, ...]] = []

    def walk(o, pre):
        for k, v in o.items():
            if isinstance(v, dict):
                walk(v, pre + (k,))
            elif isinstance(v, (int, float)) and not isinstance(v, bool) or v is None:
                paths.append(pre + (k,))
    walk(objs[0], ())

    def get(o, path):
        for k in path:
            if not isinstance(o, dict) or k not in o:
                return None
            o = o[k]
        return o
    out = {}
    for p in paths:
        vals = [get(o, p) for o in objs]
        if all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
            out[p] = np.array(vals, dtype=np.int64)
        else:
            out[p] = np.array([np.nan if v is None or isinstance(v, (bool, str, list, dict)) else v
                               for v in vals], dtype=np.float64)
    return out
