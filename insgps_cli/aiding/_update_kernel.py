"""The aiding update's arithmetic (private; see :mod:`.update`): nu = z - H dx, S = H P H^T + R,
Cholesky, NIS, gate, K = P H^T S^-1, dx += K nu, Joseph-form P, in place, for an n-state filter and
an m-component measurement (m small). Written once (:mod:`insgps_cli._jit`): compiled by numba at
the first call, or run as plain Python (``_jit.pure``, ``INSGPS_NO_JIT=1``)."""

from __future__ import annotations

import math

import numpy as np
from .._jit import entry
from ..estimators._ekf_kernel import _chol_solve, _cholesky, gain_correct


@entry
def joseph_update(P, dx, z, H, R, gate, nu, sd):
    """Returns (nis, accepted); nu (m,) and sd (m,) = diag S are written. nis = NaN when S is not
    positive definite (nothing changed)."""
    n = P.shape[0]
    m = z.shape[0]
    for a in range(m):
        acc = 0.0
        for q in range(n):
            acc += H[a, q] * dx[q]
        nu[a] = z[a] - acc
    W = np.empty((n, m))                      # P H^T
    for i in range(n):
        for a in range(m):
            acc = 0.0
            for q in range(n):
                acc += P[i, q] * H[a, q]
            W[i, a] = acc
    S = np.empty((m, m))
    for a in range(m):
        for b in range(m):
            acc = 0.0
            for q in range(n):
                acc += H[a, q] * W[q, b]
            S[a, b] = acc + R[a, b]
    for a in range(m):
        for b in range(a + 1, m):
            v = 0.5 * (S[a, b] + S[b, a])
            S[a, b] = v
            S[b, a] = v
        sd[a] = S[a, a]
    L = np.zeros((m, m))
    if not _cholesky(S, L, m):
        return math.nan, False
    y = nu.copy()
    _chol_solve(L, m, y)
    nis = 0.0
    for a in range(m):
        nis += nu[a] * y[a]
    if not nis <= gate:
        return nis, False
    K = np.empty((n, m))
    gain_correct(W, L, m, nu, K, np.empty(m), dx)
    A = np.empty((n, n))                      # I - K H
    for i in range(n):
        for q in range(n):
            acc = 0.0
            for a in range(m):
                acc += K[i, a] * H[a, q]
            A[i, q] = (1.0 if i == q else 0.0) - acc
    B = np.empty((n, n))                      # (I - K H) P
    for i in range(n):
        for q in range(n):
            acc = 0.0
            for p in range(n):
                acc += A[i, p] * P[p, q]
            B[i, q] = acc
    KR = np.empty((n, m))
    for i in range(n):
        for b in range(m):
            acc = 0.0
            for a in range(m):
                acc += K[i, a] * R[a, b]
            KR[i, b] = acc
    for i in range(n):
        for q in range(i, n):
            acc = 0.0
            for p in range(n):
                acc += B[i, p] * A[q, p]
            acc2 = 0.0
            for b in range(m):
                acc2 += KR[i, b] * K[q, b]
            P[i, q] = acc + acc2
    for i in range(n):
        for q in range(i + 1, n):
            P[q, i] = P[i, q]
    return nis, True
