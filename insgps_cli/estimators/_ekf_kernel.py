"""The error-state EKF's per-sample loop (private; see :mod:`.ekf`), compiled by numba.

One entry point, :func:`run_chunk`, runs a chunk of IMU samples: strapdown (Algorithm B or A, the
kernels of :mod:`insgps_cli.mechanization`), the covariance propagation over the non-zeros of F
(F and G Qc G^T from :mod:`.error_model`), the GPS update (Joseph form, Cholesky, chi-square gate),
the closed-loop reset and the open-loop dx propagation. It works only on preallocated arrays: the
filter state lives in small arrays carried from one chunk to the next (so the caller can report
progress between chunks), the outputs in the caller's (N, ...) arrays.

The covariance kernels (:func:`propagate`, :func:`propagate_dense`, :func:`accumulate_phi`,
:func:`phi_vec`, :func:`add_scaled`) and the update (:func:`_gps_update`) are generic in the number of
error states n = P.shape[0]: the 15 core states of SPEC §5 first, then any extra sensor-error states
(scale factors, misalignment, an aiding sensor's scale factor). F's sparsity pattern is data, CSR arrays
from :func:`csr_pattern` (:data:`F_PTR`, :data:`F_COL` for the 15 core states). They are loops, not
code written out per entry: one compiled copy serves every n (a generated, unrolled 15-state version
took ~9 s of the first run's compile time for the same arithmetic).

Each kernel is written once (:mod:`insgps_cli._jit`): ``run_chunk`` is compiled by numba at its first
call with every kernel it calls, or run as plain Python (``_jit.pure``, ``INSGPS_NO_JIT=1``).
"""

from __future__ import annotations

import math

import numpy as np

from .._jit import entry, kernel
from ..aiding._nhc_kernel import constrained_specific_force
from ..earth import radii_s
from ..mechanization import step_a, step_b
from ..rotation import quat_mul_s, quat_to_dcm_s, rotvec_to_quat_s
from .error_model import (f_pattern, fill_bias_markov, fill_imu_states, fill_noise, fill_system_matrix, gain_inverse,
                          gnss_markov_measurement, gnss_markov_step, gps_model)

MODE_CLOSED, MODE_OPEN, MODE_NONE = 0, 1, 2
#: what the closed-loop reset C <- Exp(phi^) C does to P ([filter] attitude_reset): nothing (KF-GINS),
#: the attitude error's Jacobian G = I + [phi^ x]/2 (_reset_jacobian), or the rotation of the attitude
#: rows and columns by Exp(phi^) (_reset_rotate, the default)
RESET_NONE, RESET_JACOBIAN, RESET_ROTATE = 0, 1, 2
#: the largest acceleration error an INS that was following its fixes can carry [m/s^2] (one g: a
#: tilt error of 90 deg, or an accelerometer off by 1 g); a fix further from the solution than
#: 3 sigma_h + JUMP_ACCEL dt^2 / 2, dt after the last accepted fix, is a GNSS jump, not INS drift
JUMP_ACCEL = 9.80665
ALG_B, ALG_A_INST, ALG_A_AVG = 0, 1, 2
#: the core error states (dr, dv, phi, b_a, b_g); states n_core.. of an n-state filter are extra
#: sensor-error states (scale factors, misalignment, an odometer scale factor, ...)
N_CORE = 15

#: sparsity pattern of the core F (SPEC §5.2, error_model.fill_system_matrix) by row: the columns that
#: can be non-zero (error_model.f_pattern gives it for 21 and 27 IMU states and aiding states)
F_ROWS = f_pattern(N_CORE)


def csr_pattern(rows):
    """F's sparsity pattern in CSR form for the covariance kernels: ``(fptr (n+1,), fcol)`` int64, row i's
    possibly non-zero columns fcol[fptr[i]:fptr[i+1]] (ascending). ``rows``: one sequence of columns per
    row (as :data:`F_ROWS`, extended by a caller's extra states), or an (n, n) boolean mask. A column left
    out of the pattern is never read: the pattern must hold every entry the caller's F can have."""
    if isinstance(rows, np.ndarray) and rows.ndim == 2:
        rows = [np.flatnonzero(r) for r in rows]
    cols = [sorted(int(c) for c in r) for r in rows]
    n = len(cols)
    if any(c < 0 or c >= n for r in cols for c in r):
        raise ValueError(f"csr_pattern: a column outside 0..{n - 1}")
    fptr = np.cumsum([0] + [len(r) for r in cols]).astype(np.int64)
    fcol = np.array([c for r in cols for c in r], dtype=np.int64)
    return fptr, fcol


F_PTR, F_COL = csr_pattern(F_ROWS)


def f_csr(n, n_imu=N_CORE, markov=False):
    """(fptr, fcol) of F for an n-state filter with n_imu IMU error states and, with ``markov``, the six
    Gauss-Markov turn-on states after them (error_model.f_pattern): the rows after those empty (aiding
    states without modelled dynamics: random constants or random walks, their noise in Sg). A model
    that couples such states into F gives its own rows (:func:`csr_pattern`)."""
    if n == N_CORE and n_imu == N_CORE and not markov:
        return F_PTR, F_COL
    return csr_pattern(f_pattern(n_imu, n, markov))


# indices into the integer / float state arrays carried between chunks
I_J, I_HAVE_PREV, I_NACC = 0, 1, 2
X_ACC_T, X_DT1 = 0, 1


# --- covariance kernels, generic in the state dimension n = P.shape[0] ----------------------------
# Every matrix is a float64 (n, n) array; F's non-zeros are given by (fptr, fcol) (csr_pattern).
@kernel
def add_scaled(P, Sg, a):
    """P += a * Sg (n x n; the zeros of Sg add nothing)."""
    n = P.shape[0]
    for i in range(n):
        for k in range(n):
            P[i, k] += a * Sg[i, k]


@kernel
def matmul(C, A, B, n1, n2, n3, tb):
    """C[:n1, :n3] = A[:n1, :n2] B[:n2, :n3], or A B^T with B[:n3, :n2] when tb; each entry summed over
    the inner index from 0 up. One compiled copy serves every dense product of the filter (each loop
    nest written out costs ~0.2 s of the first run's compile)."""
    for i in range(n1):
        for c in range(n3):
            acc = 0.0
            if tb:
                for k in range(n2):
                    acc += A[i, k] * B[c, k]
            else:
                for k in range(n2):
                    acc += A[i, k] * B[k, c]
            C[i, c] = acc


@kernel
def propagate(P, F, dt, Sg, trap, fptr, fcol, work):
    """P <- Phi P Phi^T + Q_d with Phi = I + F dt and Sg = G Qc G^T dt: first order (Q_d = Sg) or
    trapezoidal (Phi (P + Sg/2) Phi^T + Sg/2), as A + dt (F A + (F A)^T) + dt^2 F A F^T over the
    non-zeros of F (fptr, fcol). n = P.shape[0]; work is a (4, n, n) work array (A, M = F A, M^T and
    F M^T). Only the upper triangles of P and Sg are read; P is written exactly symmetric."""
    n = P.shape[0]
    A = work[0]
    M = work[1]
    MT = work[2]
    Q = work[3]
    a = 0.5 if trap else 0.0
    b = 0.5 if trap else 1.0
    # A = P + a Sg from the upper triangle, mirrored (exactly symmetric)
    for i in range(n):
        for k in range(i, n):
            A[i, k] = P[i, k] + a * Sg[i, k]
        for k in range(i):
            A[i, k] = A[k, i]
    # M = F A, row by row over the non-zeros of F (contiguous rows), two of them per pass over the row
    # (half the loads and stores of M; the same sums in the same order)
    for i in range(n):
        p = fptr[i]
        e = fptr[i + 1]
        for c in range(n):
            M[i, c] = 0.0
        while e - p >= 2:
            j0 = fcol[p]
            j1 = fcol[p + 1]
            f0 = F[i, j0]
            f1 = F[i, j1]
            for c in range(n):
                M[i, c] = M[i, c] + f0 * A[j0, c] + f1 * A[j1, c]
            p += 2
        if e > p:
            j0 = fcol[p]
            f0 = F[i, j0]
            for c in range(n):
                M[i, c] += f0 * A[j0, c]
    for c in range(n):
        for i in range(n):
            MT[c, i] = M[i, c]
    # Q[k, :k+1] = (F M^T)[k, :k+1] = (F A F^T)[k, :k+1], then row k of the result
    dt2 = dt * dt
    for k in range(n):
        p = fptr[k]
        e = fptr[k + 1]
        for i in range(k + 1):
            Q[k, i] = 0.0
        while e - p >= 2:
            j0 = fcol[p]
            j1 = fcol[p + 1]
            f0 = F[k, j0]
            f1 = F[k, j1]
            for i in range(k + 1):
                Q[k, i] = Q[k, i] + MT[j0, i] * f0 + MT[j1, i] * f1
            p += 2
        if e > p:
            j0 = fcol[p]
            f0 = F[k, j0]
            for i in range(k + 1):
                Q[k, i] += MT[j0, i] * f0
        for i in range(k + 1):
            v = A[k, i] + dt * (MT[k, i] + M[k, i]) + dt2 * Q[k, i] + b * Sg[i, k]
            P[i, k] = v
            P[k, i] = v


def cov_work(n):
    """The work array of :func:`propagate` for n states."""
    return np.zeros((4, n, n))


@kernel
def propagate_dense(P, Phi, Sg, trap, work):
    """P <- Phi (P [+ Sg/2]) Phi^T + Sg [/2] with a dense Phi (the accumulated transition); n = P.shape[0],
    work (>= 2, n, n) as for :func:`propagate`."""
    n = P.shape[0]
    M = work[0]
    X = work[1]
    if trap:
        add_scaled(P, Sg, 0.5)
    b = 0.5 if trap else 1.0
    matmul(M, Phi, P, n, n, n, False)
    matmul(X, M, Phi, n, n, n, True)
    for i in range(n):
        for k in range(i, n):
            v = X[i, k] + b * Sg[i, k]
            P[i, k] = v
            P[k, i] = v


@kernel
def phi_vec(x, F, dt, fptr, fcol, tmp):
    """x <- (I + F dt) x over the non-zeros of F; tmp (n,) work."""
    n = x.shape[0]
    for i in range(n):
        acc = 0.0
        for p in range(fptr[i], fptr[i + 1]):
            acc += F[i, fcol[p]] * x[fcol[p]]
        tmp[i] = acc
    for i in range(n):
        x[i] += dt * tmp[i]


@kernel
def accumulate_phi(Phi, F, dt, M, fptr, fcol):
    """Phi <- (I + F dt) Phi over the non-zeros of F; M (n, n) work."""
    n = Phi.shape[0]
    for i in range(n):
        p = fptr[i]
        e = fptr[i + 1]
        for c in range(n):
            M[i, c] = 0.0
        while e - p >= 2:          # two non-zeros per pass (as in propagate)
            j0 = fcol[p]
            j1 = fcol[p + 1]
            f0 = F[i, j0]
            f1 = F[i, j1]
            for c in range(n):
                M[i, c] = M[i, c] + f0 * Phi[j0, c] + f1 * Phi[j1, c]
            p += 2
        if e > p:
            j0 = fcol[p]
            f0 = F[i, j0]
            for c in range(n):
                M[i, c] += f0 * Phi[j0, c]
    for i in range(n):
        for c in range(n):
            Phi[i, c] += dt * M[i, c]


@kernel
def copy_into(dst, src):
    """dst[:, :] = src for (n, n) arrays, as a loop (a slice assignment compiles numba's shape check and
    its formatted error message into the caller)."""
    for i in range(src.shape[0]):
        for k in range(src.shape[1]):
            dst[i, k] = src[i, k]


# --- GPS update ---------------------------------------------------------------------------------
@kernel
def _cholesky(S, L, m):
    """Lower Cholesky factor of S[:m, :m] into L; False if not positive definite (as LAPACK potrf)."""
    for j in range(m):
        d = S[j, j]
        for p in range(j):
            d -= L[j, p] * L[j, p]
        if not d > 0.0:
            return False
        d = math.sqrt(d)
        L[j, j] = d
        for i in range(j + 1, m):
            v = S[i, j]
            for p in range(j):
                v -= L[i, p] * L[j, p]
            L[i, j] = v / d
        for i in range(j):
            L[i, j] = 0.0
    return True


@kernel
def _chol_solve(L, m, b):
    """Solve (L L^T) x = b in place (b of length >= m)."""
    for i in range(m):
        v = b[i]
        for p in range(i):
            v -= L[i, p] * b[p]
        b[i] = v / L[i, i]
    for i in range(m - 1, -1, -1):
        v = b[i]
        for p in range(i + 1, m):
            v -= L[p, i] * b[p]
        b[i] = v / L[i, i]


@kernel
def _feedback(s, ba, bg, dx):
    """The closed-loop reset: the nominal state s (10 + n - 15,) = (lat, lon, h, v^n, q, extra states),
    ba, bg (3,) corrected by the error estimate dx (n,), then dx = 0. Extra states (dx[15:]) are
    sensor-error states like the biases: s[10 + i] += dx[15 + i]."""
    lat, lon, h = s[0], s[1], s[2]
    rm, rn = radii_s(lat)
    lat_new = lat - dx[0] / (rm + h)
    lon_new = lon - dx[1] / ((rn + h) * math.cos(lat))
    h_new = h + dx[2]
    dq = rotvec_to_quat_s(dx[6], dx[7], dx[8])
    q = quat_mul_s(dq[0], dq[1], dq[2], dq[3], s[6], s[7], s[8], s[9])
    nq = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    s[0], s[1], s[2] = lat_new, lon_new, h_new
    s[3], s[4], s[5] = s[3] - dx[3], s[4] - dx[4], s[5] - dx[5]
    s[6], s[7], s[8], s[9] = q[0] / nq, q[1] / nq, q[2] / nq, q[3] / nq
    for i in range(3):
        ba[i] = ba[i] + dx[9 + i]
        bg[i] = bg[i] + dx[12 + i]
    for i in range(s.shape[0] - 10):
        s[10 + i] += dx[N_CORE + i]
    for i in range(dx.shape[0]):
        dx[i] = 0.0


@kernel
def _update_gains(s, kg, ka, n_imu):
    """The compensation matrices (I + S^ + M^)^-1 of the gyro (kg) and the accelerometer (ka), flat (9,),
    from the estimated IMU errors in the nominal state, s[10:] = gyro scale factors, accelerometer scale
    factors, the misalignment entries (error_model's layout, states 15..n_imu-1); identity for 15."""
    if n_imu <= N_CORE:
        return
    x = s[10:10 + n_imu - N_CORE]
    gain_inverse(kg, x[0:3], x[6:], n_imu >= 27, 0)
    gain_inverse(ka, x[3:6], x[6:], n_imu >= 27, 1)


@kernel
def attitude_congruence(P, c, M):
    """P <- G P G^T with G the identity but G[6:9, 6:9] = c (a row-major 9-tuple): the attitude rows and
    columns of an n-state covariance. M: work array with at least 3 rows and n columns."""
    n = P.shape[0]
    for col in range(n):
        for i in range(3):
            M[i, col] = c[3 * i] * P[6, col] + c[3 * i + 1] * P[7, col] + c[3 * i + 2] * P[8, col]
    for col in range(n):
        for i in range(3):
            P[6 + i, col] = M[i, col]
    for r in range(n):
        for i in range(3):
            M[i, r] = P[r, 6] * c[3 * i] + P[r, 7] * c[3 * i + 1] + P[r, 8] * c[3 * i + 2]
    for r in range(n):
        for i in range(3):
            P[r, 6 + i] = M[i, r]


@kernel
def _reset_jacobian(P, e0, e1, e2, M):
    """P <- G P G^T with G the attitude reset's Jacobian: identity but G[6:9, 6:9] = I + 1/2 [phi^ x]
    (the error after C <- Exp(phi^) C is phi' = (I + 1/2 [phi^ x]) (phi - phi^) to second order; the
    covariance of the new error is G P G^T, [filter] attitude_reset = "jacobian", formats/config.md). M: work
    array with at least 3 rows and n columns."""
    attitude_congruence(P, (1.0, -0.5 * e2, 0.5 * e1, 0.5 * e2, 1.0, -0.5 * e0, -0.5 * e1, 0.5 * e0, 1.0), M)


@kernel
def _reset_rotate(P, e0, e1, e2, M):
    """P <- G P G^T with G the identity but G[6:9, 6:9] = Exp(phi^) (the rotation the reset C <- Exp(phi^) C
    applies to the attitude): the covariance of the body-frame attitude error C^T phi, and its
    cross-covariances with every other state, is the same before and after the reset ([filter]
    attitude_reset = "rotate", formats/config.md). G is orthogonal: P's eigenvalues are unchanged. M: work
    array with at least 3 rows and n columns."""
    q = rotvec_to_quat_s(e0, e1, e2)
    attitude_congruence(P, quat_to_dcm_s(q[0], q[1], q[2], q[3]), M)


@kernel
def _put_cov(R, off, c):
    """R[off:off+3, off:off+3] = c when every entry of the receiver covariance c is finite."""
    for a in range(3):
        for b in range(3):
            if not math.isfinite(c[a, b]):
                return
    for a in range(3):
        for b in range(3):
            R[off + a, off + b] = c[a, b]


@kernel
def _consecutive_rejections(inn_ok, inn_nis, j, limit):
    """Fixes rejected by the gate immediately before fix j (counting back at most ``limit``; a fix not
    considered, NaN NIS, ends the run)."""
    n = 0
    i = j - 1
    while i >= 0 and n < limit and not inn_ok[i] and inn_nis[i] == inn_nis[i]:
        n += 1
        i -= 1
    return n


@kernel
def _nis(nu, L, m, y):
    """nu^T S^-1 nu with L = chol(S); y is work space."""
    for a in range(m):
        y[a] = nu[a]
    _chol_solve(L, m, y)
    nis = 0.0
    for a in range(m):
        nis += nu[a] * y[a]
    return nis


@kernel
def _reanchor_kind(j, tk, g_t, inn_nu, inn_s, inn_ok, inn_nis, P, gate):
    """Whether the gate-rejected fix j re-anchors the filter: 0 = no (still rejected), 1 = yes, the
    INS drifted, 2 = yes, on a GNSS jump (further from the solution than the INS can have drifted
    since the last accepted fix). It re-anchors when it ends a run of gate[7] consecutive rejected
    fixes whose innovations agree pairwise (componentwise chi-square of their difference against
    S_a + S_b, at the gate): the fixes agree with each other and the filter is what is off; or when
    the rejections have lasted gate[8] s (fixes that keep disagreeing: the filter gives way anyway)."""
    n_prev = _consecutive_rejections(inn_ok, inn_nis, j, 1 << 30)
    need = int(gate[7])
    kind = 0
    if n_prev + 1 >= need:
        kind = 1
        for q in range(need - 1):
            a = j - q
            b = a - 1
            chi = 0.0
            c = 0
            for r in range(6):
                if math.isfinite(inn_nu[a, r]) and math.isfinite(inn_nu[b, r]):
                    d = inn_nu[a, r] - inn_nu[b, r]
                    chi += d * d / (inn_s[a, r] + inn_s[b, r])
                    c += 1
            if c > 0 and chi > gate[c]:
                kind = 0
                break
    if kind == 0 and n_prev >= 1 and gate[8] > 0 and tk - g_t[j - n_prev] >= gate[8]:
        kind = 1
    if kind == 1 and math.isfinite(inn_nu[j, 0]) and math.isfinite(inn_nu[j, 1]):
        i = j - n_prev - 1
        while i >= 0 and not inn_ok[i]:
            i -= 1
        gap = tk - g_t[i] if i >= 0 else math.inf
        bound = 3.0 * math.sqrt(max(P[0, 0] + P[1, 1], 0.0)) + 0.5 * JUMP_ACCEL * gap * gap
        if math.hypot(inn_nu[j, 0], inn_nu[j, 1]) > bound:
            kind = 2
    return kind


@kernel
def _innovation_cov(P, Hc, m, Rc, W, S, L):
    """W = P Hc^T (n x m), S = Hc W + Rc (symmetrised), L = chol(S); False when S is not positive definite.
    Hc (6, n), Rc (6, 6): the m rows / entries of the components present."""
    n = P.shape[0]
    matmul(W, P, Hc, n, n, m, True)
    matmul(S, Hc, W, m, n, m, False)
    for a in range(m):
        for b in range(m):
            S[a, b] += Rc[a, b]
    for a in range(m):
        for b in range(a + 1, m):
            v = 0.5 * (S[a, b] + S[b, a])
            S[a, b] = v
            S[b, a] = v
    return _cholesky(S, L, m)


@kernel
def gain_correct(W, L, m, nu, K, row, dx):
    """K = W S^-1 row by row (L = chol S: S k_i = w_i; row (m,) work) and dx += K nu, over the first m
    columns: the gain and state correction of the EKF's fix update and of every aiding update."""
    for i in range(dx.shape[0]):
        for a in range(m):
            row[a] = W[i, a]
        _chol_solve(L, m, row)
        for a in range(m):
            K[i, a] = row[a]
    for i in range(dx.shape[0]):
        acc = 0.0
        for a in range(m):
            acc += K[i, a] * nu[a]
        dx[i] = dx[i] + acc


@kernel
def _joseph(P, dx, W, L, m, Hc, Rc, nu, K, N, M, X, row):
    """The update with the gain K = W S^-1 (L = chol S, row by row: S k_i = w_i): dx += K nu and the
    Joseph form P = (I - K Hc) P (I - K Hc)^T + K Rc K^T, symmetrised. W is overwritten (K Rc); K (n, 6),
    N, M, X (n, n), row (6,) work."""
    n = P.shape[0]
    gain_correct(W, L, m, nu, K, row, dx)
    # N = I - K H; M = N P; X = M N^T; W = K R; N = W K^T; P = X + N
    matmul(N, K, Hc, n, m, n, False)
    for i in range(n):
        for q in range(n):
            N[i, q] = (1.0 if i == q else 0.0) - N[i, q]
    matmul(M, N, P, n, n, n, False)
    matmul(X, M, N, n, n, n, True)
    matmul(W, K, Rc, n, m, m, False)
    matmul(N, W, K, n, m, n, True)
    for i in range(n):
        for q in range(n):
            P[i, q] = X[i, q] + N[i, q]
    for i in range(n):
        for q in range(i + 1, n):
            v = 0.5 * (P[i, q] + P[q, i])
            P[i, q] = v
            P[q, i] = v


@kernel
def _gps_update(j, tk, dt, cth0, cth1, cth2, s, ba, bg, P, dx, feedback,
                g_lat, g_lon, g_h, g_vel, dt_align, g_pcov, g_vcov, use_pcov, use_vcov, r_default, gate, lever,
                inn_nu, inn_s, inn_nis, inn_dof, inn_ok, p_upd, p_upd_t, store, r_pm, r_dx, g_t, inn_re,
                H, Hc, W, K, M, N, X, m6, v6, idx, kg, ka, n_imu, reset_mode, i_p):
    """One fix: the innovation and H of error_model.gps_model, the gate and the update, for an n-state
    filter (n = P.shape[0]; H's columns past what gps_model writes stay zero). Work arrays: H, Hc (6, n),
    W, K (n, 6), M, N, X (n, n), m6 (4, 6, 6) (R, the present components' R, S, chol S), v6 (4, 6)
    (z, nu, y, row), idx (6,) int64. Returns False when S is not positive definite (fix skipped).
    ``store`` (for the RTS smoother): an accepted fix's prior P into r_pm[j] and its correction dx
    (before the reset) into r_dx[j]; a gate recovery then uses the fix without inflating P. i_p >= 0: the
    receiver's Gauss-Markov position error states there (error_model.gnss_markov_measurement), the
    nominal s[10 + i_p - 15 ..] = -e^ (the correction of the fix)."""
    n = P.shape[0]
    R = m6[0]
    Rc = m6[1]
    S = m6[2]
    L = m6[3]
    z = v6[0]
    nu = v6[1]
    y = v6[2]
    gps_model(s, cth0 / dt, cth1 / dt, cth2 / dt, lever, g_lat, g_lon, g_h, g_vel, dt_align, z, H, n_imu)
    if i_p >= 0:
        e = 10 + i_p - N_CORE       # the nominal holds the fix correction -e^ (run_chunk's docstring)
        gnss_markov_measurement(z, H, i_p, -s[e], -s[e + 1], -s[e + 2])
    # R (6x6) and the components present (their rows of H and entries of R compressed to the first m)
    for r in range(6):
        for c in range(6):
            R[r, c] = 0.0
        R[r, r] = r_default[r]
    if use_pcov:
        _put_cov(R, 0, g_pcov)
    if use_vcov:
        _put_cov(R, 3, g_vcov)
    m = 0
    for r in range(6):
        if math.isfinite(z[r]):
            idx[m] = r
            m += 1
    for a in range(m):
        for q in range(n):
            Hc[a, q] = H[idx[a], q]
        for b in range(m):
            Rc[a, b] = R[idx[a], idx[b]]
    # nu = z - H dx
    for a in range(m):
        acc = 0.0
        for q in range(n):
            acc += Hc[a, q] * dx[q]
        nu[a] = z[idx[a]] - acc
    if not _innovation_cov(P, Hc, m, Rc, W, S, L):
        return False
    nis = _nis(nu, L, m, y)
    nis_first = nis                  # the recorded NIS: the innovation against P before any re-anchoring
    for a in range(m):
        inn_nu[j, idx[a]] = nu[a]
        inn_s[j, idx[a]] = S[a, a]
    forced = False
    if feedback and nis > gate[m] and gate[7] > 0:
        kind = _reanchor_kind(j, tk, g_t, inn_nu, inn_s, inn_ok, inn_nis, P, gate)
        if kind > 0 and store:
            # a smoother's forward pass (store): the fix is used with its prior P; an inflation is no
            # process noise of a linear-Gaussian model (docs/rts.md)
            inn_re[j] = kind
            forced = True
        elif kind > 0:
            # re-anchor: the rows/columns of the states that drifted (position, velocity and attitude;
            # position alone after a GNSS jump) scaled by sqrt(NIS/m), the innovation test ratio, until
            # the NIS is its expected value m (a congruence: P stays positive definite and keeps its
            # correlations, so velocity and attitude are corrected as the drift's covariance says);
            # closed loop only: the open loop's reference INS is never corrected, so its growing
            # innovations are the honest result and the gate keeps them out
            inn_re[j] = kind
            hi = 9 if kind == 1 else 3
            for _ in range(30):
                if nis <= m:
                    break
                prev_nis = nis
                sq = math.sqrt(nis / m)
                for a in range(n):
                    for b in range(n):
                        fa = sq if a < hi else 1.0
                        fb = sq if b < hi else 1.0
                        P[a, b] *= fa * fb
                if not _innovation_cov(P, Hc, m, Rc, W, S, L):
                    return False
                nis = _nis(nu, L, m, y)
                if nis > 0.9 * prev_nis:     # what is left is not in the scaled states
                    break
            forced = True
    for a in range(m):
        inn_s[j, idx[a]] = S[a, a]
    inn_nis[j] = nis_first
    inn_dof[j] = m
    if nis <= gate[m] or forced:
        inn_ok[j] = True
        if store:
            copy_into(r_pm[j], P)
        _joseph(P, dx, W, L, m, Hc, Rc, nu, K, N, M, X, v6[3])
        if store:
            for i in range(n):
                r_dx[j, i] = dx[i]
        if feedback:
            if reset_mode == RESET_ROTATE:
                _reset_rotate(P, dx[6], dx[7], dx[8], M)
            elif reset_mode == RESET_JACOBIAN:
                _reset_jacobian(P, dx[6], dx[7], dx[8], M)
            _feedback(s, ba, bg, dx)
            _update_gains(s, kg, ka, n_imu)
    copy_into(p_upd[j], P)
    p_upd_t[j] = tk
    return True


# --- the loop -----------------------------------------------------------------------------------
@kernel
def _write_outputs(k, s, ba, bg, P, dx, openl, o_lat, o_lon, o_h, o_vel, o_quat, o_sig, o_catt, o_ba, o_bg,
                   o_dx, sig_from_p):
    """Row k of the outputs from the state (sigma: sqrt diag P, or row k-1's when not sig_from_p)."""
    o_lat[k], o_lon[k], o_h[k] = s[0], s[1], s[2]
    for i in range(3):
        o_vel[k, i] = s[3 + i]
        o_ba[k, i] = ba[i]
        o_bg[k, i] = bg[i]
    for i in range(4):
        o_quat[k, i] = s[6 + i]
    for i in range(o_sig.shape[1]):
        o_sig[k, i] = math.sqrt(max(P[i, i], 0.0)) if sig_from_p else o_sig[k - 1, i]
    if openl:
        for i in range(o_dx.shape[1]):
            o_dx[k, i] = dx[i]
    for a in range(3):
        for b in range(3):
            o_catt[k, a, b] = P[6 + a, 6 + b] if sig_from_p else o_catt[k - 1, a, b]


@entry(nogil=True)
def run_chunk(k_beg, k_end, mode, alg, t, th, vv, gy, ac,
              g_t, g_lat, g_lon, g_h, g_vel, g_pcov, g_vcov, use_pcov, use_vcov, r_default, gate, lever,
              qa, qg, qba, qbg, fa, fg, trap, cov_step,
              s, ba, bg, P, dx, prev, Phi, S_acc, F1, ist, xst, F, Sg, M, fptr, fcol,
              o_lat, o_lon, o_h, o_vel, o_quat, o_sig, o_catt, o_ba, o_bg, o_dx,
              inn_nu, inn_s, inn_nis, inn_dof, inn_ok, p_upd, p_upd_t, ck_every, ck_p, r_pm, r_dx, inn_re,
              k_last, k_off, n_imu, kg, ka, fx, qx, o_xs, o_u, reset_mode, i_c, qrw, nhc_pc, i_p, gm_rate, gm_var):
    """Samples k_beg .. k_end-1 (k >= 1) of ekf.run_filter. ``t`` may be one chunk of the log (row 0 the
    last epoch of the chunk before, whose outputs are already in row 0 of the o_* arrays): ``k_last`` is
    the row of the log's last epoch (-1: not in this chunk; the coarse covariance step propagates
    there), ``k_off`` the log's epoch number of row 0 (for the RTS store's every-ck_every rows).
    The error state has n = P.shape[0] >= 15 components (15 core, then extra sensor-error states, see
    _feedback). State arrays (in/out): s (10 + n - 15,), ba, bg (3,), P (n,n), dx (n,), prev (6,) =
    previous compensated (dtheta, dv), Phi / S_acc / F1 (n,n) the coarse-step accumulators, ist = [j,
    have_prev, n_acc] (int64), xst = [acc_time, dt_first] (float); F, Sg, M (n,n) work (F and Sg zero
    outside what fill_system_matrix / fill_noise write), (fptr, fcol) F's pattern (csr_pattern). Outputs:
    o_sig (N, k <= n) the first k sigmas, o_dx (N, k <= n) (open loop), p_upd (M, n, n).
    What the RTS smoother needs (ck_every > 0 only, else ck_p, r_pm, r_dx may be dummies): P at every
    epoch k with k % ck_every == 0 into ck_p[k // ck_every], and per accepted fix (see _gps_update).
    IMU error states (error_model): the first n_imu (15, 21, 27) of the n; their estimates (scale factors,
    misalignments) are the nominal s[10:10 + n_imu - 15]; kg / ka (9,) the compensation matrices
    (I + S^ + M^)^-1 of the gyro / accelerometer increments (in/out, updated at each feedback), fx / qx
    (12,) the F diagonal and random-walk PSDs of states 15..n_imu-1; outputs o_xs (N, 12) the estimates
    and o_u (N, 6) the compensated rate and specific force at every epoch (n_imu > 15, else dummies; the
    statistics map the generator's truth onto the states with them). reset_mode: what the closed-loop
    reset does to P (RESET_NONE, RESET_JACOBIAN, RESET_ROTATE). Gauss-Markov bias states ([filter]
    bias_model = "markov", error_model.fill_bias_markov): i_c their first index (-1: none), their
    nominal turn-on estimates s[10 + i_c - 15 ..] (accelerometer, gyro), qrw (6,) the random-walk
    PSDs; the nominal total biases ba, bg then decay toward them, b^ <- c^ + (b^ - c^) exp(-dt/tau),
    at each step. nhc_pc (9,): with the NHC on and n_imu > 15, the projector onto the axes it constrains
    (aiding/_nhc_kernel.py: the accelerometer error states' columns of F then take the specific force
    of the constrained motion); all zero: the measured specific force. The receiver's Gauss-Markov
    position error ([gps] error_model = "markov"): i_p its first state (-1: none; no F entries, the
    exact transition error_model.gnss_markov_step after each propagation of P), gm_rate (3,) 1/tau,
    gm_var (3,) sigma^2. Their error states are de = e^ - e (estimate minus truth, as dr: z_r = dr + de
    - noise, H = +I); the nominal s[10 + i_p - 15 ..] holds the fix's correction u = -e^, so that the
    generic closed-loop reset s += dx of the sensor-error states (_feedback) is e^ <- e^ - de^ (never
    anything into the navigation state); it decays as the process's mean, u <- u exp(-dt/tau)."""
    n = P.shape[0]
    extra = n_imu > N_CORE
    use_pc = False
    for i in range(9):
        if nhc_pc[i] != 0.0:
            use_pc = True
    store = ck_every > 0
    m_fix = len(g_t)
    feedback = mode == MODE_CLOSED
    openl = mode == MODE_OPEN
    coarse = cov_step > 0.0
    # work arrays (every one a float64 2-D/3-D array or a row of one: one np.zeros signature each)
    H = np.zeros((6, n))
    Hc = np.zeros((6, n))
    W = np.zeros((n, 6))
    K = np.zeros((n, 6))
    N = np.zeros((n, n))
    m6 = np.zeros((4, 6, 6))
    v6 = np.zeros((4, 6))
    vn_ = np.zeros((2, n + 10))
    tmp = vn_[0]
    sp = vn_[1]
    idx = np.zeros(6, dtype=np.int64)
    work = np.zeros((4, n, n))
    j = ist[I_J]
    for k in range(k_beg, k_end):
        dt = t[k] - t[k - 1]
        if not dt > 0:
            _write_outputs(k, s, ba, bg, P, dx, openl, o_lat, o_lon, o_h, o_vel, o_quat, o_sig, o_catt, o_ba, o_bg,
                           o_dx, False)
            if extra:
                for i in range(n_imu - N_CORE):
                    o_xs[k, i] = s[10 + i]
                for i in range(6):
                    o_u[k, i] = o_u[k - 1, i]
            if store and (k + k_off) % ck_every == 0:
                copy_into(ck_p[(k + k_off) // ck_every], P)
            continue
        c0, c1, c2 = th[k, 0] - bg[0] * dt, th[k, 1] - bg[1] * dt, th[k, 2] - bg[2] * dt
        d0, d1, d2 = vv[k, 0] - ba[0] * dt, vv[k, 1] - ba[1] * dt, vv[k, 2] - ba[2] * dt
        if extra:       # (I + S^ + M^)^-1 (x~ - b^ dt)
            c0, c1, c2 = (kg[0] * c0 + kg[1] * c1 + kg[2] * c2, kg[3] * c0 + kg[4] * c1 + kg[5] * c2,
                          kg[6] * c0 + kg[7] * c1 + kg[8] * c2)
            d0, d1, d2 = (ka[0] * d0 + ka[1] * d1 + ka[2] * d2, ka[3] * d0 + ka[4] * d1 + ka[5] * d2,
                          ka[6] * d0 + ka[7] * d1 + ka[8] * d2)
        if ist[I_HAVE_PREV] == 0:
            prev[0], prev[1], prev[2], prev[3], prev[4], prev[5] = c0, c1, c2, d0, d1, d2
            ist[I_HAVE_PREV] = 1
        for i in range(10):
            sp[i] = s[i]
        if alg == ALG_B:
            step_b(s, c0, c1, c2, d0, d1, d2, prev[0], prev[1], prev[2], prev[3], prev[4], prev[5], dt)
        elif alg == ALG_A_INST:
            w0, w1, w2 = gy[k - 1, 0] - bg[0], gy[k - 1, 1] - bg[1], gy[k - 1, 2] - bg[2]
            a0, a1, a2 = ac[k - 1, 0] - ba[0], ac[k - 1, 1] - ba[1], ac[k - 1, 2] - ba[2]
            if extra:
                w0, w1, w2 = (kg[0] * w0 + kg[1] * w1 + kg[2] * w2, kg[3] * w0 + kg[4] * w1 + kg[5] * w2,
                              kg[6] * w0 + kg[7] * w1 + kg[8] * w2)
                a0, a1, a2 = (ka[0] * a0 + ka[1] * a1 + ka[2] * a2, ka[3] * a0 + ka[4] * a1 + ka[5] * a2,
                              ka[6] * a0 + ka[7] * a1 + ka[8] * a2)
            step_a(s, w0, w1, w2, a0, a1, a2, dt)
        else:
            step_a(s, c0 / dt, c1 / dt, c2 / dt, d0 / dt, d1 / dt, d2 / dt, dt)
        prev[0], prev[1], prev[2], prev[3], prev[4], prev[5] = c0, c1, c2, d0, d1, d2
        # --- covariance propagation with F at the start of the step
        vn, ve, vd = sp[3], sp[4], sp[5]
        cb = quat_to_dcm_s(sp[6], sp[7], sp[8], sp[9])
        if openl:
            vn, ve, vd = vn - dx[3], ve - dx[4], vd - dx[5]
            e0, e1, e2 = dx[6], dx[7], dx[8]
            # (I + [e x]) C
            cb = (cb[0] - e2 * cb[3] + e1 * cb[6], cb[1] - e2 * cb[4] + e1 * cb[7], cb[2] - e2 * cb[5] + e1 * cb[8],
                  e2 * cb[0] + cb[3] - e0 * cb[6], e2 * cb[1] + cb[4] - e0 * cb[7], e2 * cb[2] + cb[5] - e0 * cb[8],
                  -e1 * cb[0] + e0 * cb[3] + cb[6], -e1 * cb[1] + e0 * cb[4] + cb[7], -e1 * cb[2] + e0 * cb[5] + cb[8])
        fb0, fb1, fb2 = d0 / dt, d1 / dt, d2 / dt
        fn0 = cb[0] * fb0 + cb[1] * fb1 + cb[2] * fb2
        fn1 = cb[3] * fb0 + cb[4] * fb1 + cb[5] * fb2
        fn2 = cb[6] * fb0 + cb[7] * fb1 + cb[8] * fb2
        fill_system_matrix(F, sp[0], sp[2], vn, ve, vd, cb, fn0, fn1, fn2, fa, fg)
        fill_noise(Sg, cb, qa, qg, qba, qbg, dt)
        if extra:
            fs0, fs1, fs2 = fb0, fb1, fb2
            if use_pc:
                fs0, fs1, fs2 = constrained_specific_force(nhc_pc, fb0, fb1, fb2, c0 / dt, c1 / dt, c2 / dt, cb,
                                                           sp[0], sp[2], vn, ve, vd)
            fill_imu_states(F, Sg, cb, fs0, fs1, fs2, c0 / dt, c1 / dt, c2 / dt, n_imu, fx, qx, dt)
        if i_c >= 0:
            fill_bias_markov(F, Sg, i_c, fa, fg, qrw, dt)
            # the nominal total biases follow the mean of the model: b^' = -(b^ - c^)/tau (exact over dt)
            for i in range(3):
                ca = s[10 + i_c - N_CORE + i]
                cg = s[13 + i_c - N_CORE + i]
                ba[i] = ca + (ba[i] - ca) * math.exp(fa[i] * dt)
                bg[i] = cg + (bg[i] - cg) * math.exp(fg[i] * dt)
        if i_p >= 0:
            for i in range(3):
                s[10 + i_p - N_CORE + i] *= math.exp(-dt * gm_rate[i])
        tk = t[k]
        if not coarse:
            propagate(P, F, dt, Sg, trap, fptr, fcol, work)
            if openl:
                phi_vec(dx, F, dt, fptr, fcol, tmp)
            if i_p >= 0:
                gnss_markov_step(P, dx, i_p, gm_rate, gm_var, dt, openl)
        else:
            nacc = ist[I_NACC]
            if nacc == 0:
                copy_into(F1, F)
                copy_into(S_acc, Sg)
                xst[X_DT1] = dt
                xst[X_ACC_T] = dt
            else:
                if nacc == 1:   # Phi = I + F1 dt1
                    for a in range(n):
                        for b in range(n):
                            Phi[a, b] = F1[a, b] * xst[X_DT1] + (1.0 if a == b else 0.0)
                accumulate_phi(Phi, F, dt, M, fptr, fcol)
                add_scaled(S_acc, Sg, 1.0)
                xst[X_ACC_T] += dt
            ist[I_NACC] = nacc + 1
            due = (xst[X_ACC_T] >= cov_step * (1.0 - 1e-9) or k == k_last
                   or (j < m_fix and g_t[j] <= tk + 1e-6))
            if due:
                if ist[I_NACC] == 1:
                    propagate(P, F1, xst[X_DT1], S_acc, trap, fptr, fcol, work)
                    if openl:
                        phi_vec(dx, F1, xst[X_DT1], fptr, fcol, tmp)
                else:
                    propagate_dense(P, Phi, S_acc, trap, work)
                    if openl:
                        for a in range(n):
                            acc = 0.0
                            for b in range(n):
                                acc += Phi[a, b] * dx[b]
                            tmp[a] = acc
                        for a in range(n):
                            dx[a] = tmp[a]
                if i_p >= 0:
                    gnss_markov_step(P, dx, i_p, gm_rate, gm_var, xst[X_ACC_T], openl)
                ist[I_NACC] = 0
        # --- GPS updates due by this epoch
        while j < m_fix and g_t[j] <= tk + 1e-6:
            if g_t[j] < t[k - 1] - 1e-6:
                j += 1
                continue
            _gps_update(j, tk, dt, c0, c1, c2, s, ba, bg, P, dx, feedback,
                        g_lat[j], g_lon[j], g_h[j], g_vel[j], tk - g_t[j], g_pcov[j], g_vcov[j], use_pcov, use_vcov,
                        r_default, gate, lever, inn_nu, inn_s, inn_nis, inn_dof, inn_ok, p_upd, p_upd_t,
                        store, r_pm, r_dx, g_t, inn_re, H, Hc, W, K, M, N, work[0], m6, v6, idx, kg, ka, n_imu,
                        reset_mode, i_p)
            j += 1
        _write_outputs(k, s, ba, bg, P, dx, openl, o_lat, o_lon, o_h, o_vel, o_quat, o_sig, o_catt, o_ba, o_bg,
                       o_dx, True)
        if extra:
            for i in range(n_imu - N_CORE):
                o_xs[k, i] = s[10 + i]
            o_u[k, 0], o_u[k, 1], o_u[k, 2] = c0 / dt, c1 / dt, c2 / dt
            o_u[k, 3], o_u[k, 4], o_u[k, 5] = d0 / dt, d1 / dt, d2 / dt
        if store and (k + k_off) % ck_every == 0:
            copy_into(ck_p[(k + k_off) // ck_every], P)
    ist[I_J] = j
