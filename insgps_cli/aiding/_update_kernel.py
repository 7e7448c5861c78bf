"""The aiding update's arithmetic (private; see :mod:`.update`): nu = z - H dx, S = H P H^T + R,
Cholesky, NIS, gate, K = P H^T S^-1, dx += K nu, Joseph-form P, in place, for an n-state filter and
an m-component measurement (m small). Written once (:mod:`insgps_cli._jit`): compiled by numba at
the first call, or run as plain Python (``_jit.pure``, ``INSGPS_NO_JIT=1``)."""

from __future__ import annotations

import math

import numpy as np
from .._jit import entry, kernel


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
    for j in range(m):
        d = S[j, j]
        for p in range(j):
            d -= L[j, p] * L[j, p]
        if not d > 0.0:
            return math.nan, False
        d = math.sqrt(d)
        L[j, j] = d
        for i in range(j + 1, m):
            v = S[i, j]
            for p in range(j):
                v -= L[i, p] * L[j, p]
            L[i, j] = v / d
    y = np.empty(m)
    _solve(L, nu, y)
    nis = 0.0
    for a in range(m):
        nis += nu[a] * y[a]
    if not nis <= gate:
        return nis, False
    K = np.empty((n, m))
    row = np.empty(m)
    out = np.empty(m)
    for i in range(n):
        for a in range(m):
            row[a] = W[i, a]
        _solve(L, row, out)
        for a in range(m):
            K[i, a] = out[a]
    for i in range(n):
        acc = 0.0
        for a in range(m):
            acc += K[i, a] * nu[a]
        dx[i] += acc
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


@kernel
def _solve(L, b, x):
    """x = (L L^T)^-1 b."""
    m = L.shape[0]
    for i in range(m):
        v = b[i]
        for p in range(i):
            v -= L[i, p] * x[p]
        x[i] = v / L[i, i]
    for i in range(m - 1, -1, -1):
        v = x[i]
        for p in range(i + 1, m):
            v -= L[p, i] * x[p]
        x[i] = v / L[i, i]
