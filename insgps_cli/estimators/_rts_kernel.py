"""The backward pass of the RTS smoother (private; see :mod:`.rts` and docs/rts.md), compiled by numba
(one entry point, :func:`smooth`, with the kernels it calls; see :mod:`insgps_cli._jit`).

One function, :func:`smooth`, runs the whole backward pass over what the closed-loop forward pass
stored: the forward nominal trajectory (its output rows), P every ``L`` epochs (checkpoints), and per
accepted fix the prior P, the correction dx (before the reset) and the posterior P. Blocks of ``L``
epochs are processed from the last to the first: P_k is re-propagated forward from the block's
checkpoint with the forward filter's own F_k, G Q G^T and ``propagate`` (F_k is rebuilt from output
row k-1 and the IMU increment of step k, exactly as the forward kernel built it), then swept
backward with the adjoint pair (lambda_k, Lambda_k):

    e_k = P_k lambda_k                 smoothed error of the forward nominal at epoch k
    P^s_k = P_k + P_k Lambda_k P_k     its covariance
    at an accepted fix (posterior P+, prior P-, correction dx):
        e- = e (+) dx                  (SO(3) composition for the attitude, additive otherwise)
        lambda <- P-^-1 e-,  Lambda <- P-^-1 (P^s - P-) P-^-1
    one IMU step back (Phi_k = I + F_k dt_k): lambda <- Phi_k^T lambda, Lambda <- Phi_k^T Lambda Phi_k

Only O(L) matrices are held at a time; the work per epoch is about two forward covariance
propagations.
"""

from __future__ import annotations

import math

import numpy as np

from .._jit import entry, kernel
from ..rotation import quat_mul_s, quat_to_dcm_s, rotvec_to_quat_s
from ._ekf_kernel import (RESET_NONE, RESET_ROTATE, _cholesky, _chol_solve, _feedback, attitude_congruence,
                          copy_into, propagate)
from .error_model import fill_bias_markov, fill_noise, fill_system_matrix


@kernel
def _fill_f(F, Sg, k, lat, h, vel, quat, ba, t, dv, qa, qg, qba, qbg, fa, fg, i_c, qrw):
    """F_k and G Q G^T dt_k of the forward step k-1 -> k (closed loop: from output row k-1); returns dt_k.
    i_c >= 0: the Gauss-Markov turn-on states there ([filter] bias_model = "markov", qrw (6,) their
    random-walk PSDs), written as the forward kernel writes them (error_model.fill_bias_markov)."""
    dt = t[k] - t[k - 1]
    if not dt > 0:
        return dt
    cb = quat_to_dcm_s(quat[k - 1, 0], quat[k - 1, 1], quat[k - 1, 2], quat[k - 1, 3])
    d0, d1, d2 = dv[k, 0] - ba[k - 1, 0] * dt, dv[k, 1] - ba[k - 1, 1] * dt, dv[k, 2] - ba[k - 1, 2] * dt
    fb0, fb1, fb2 = d0 / dt, d1 / dt, d2 / dt
    fn0 = cb[0] * fb0 + cb[1] * fb1 + cb[2] * fb2
    fn1 = cb[3] * fb0 + cb[4] * fb1 + cb[5] * fb2
    fn2 = cb[6] * fb0 + cb[7] * fb1 + cb[8] * fb2
    fill_system_matrix(F, lat[k - 1], h[k - 1], vel[k - 1, 0], vel[k - 1, 1], vel[k - 1, 2], cb, fn0, fn1, fn2, fa, fg)
    fill_noise(Sg, cb, qa, qg, qba, qbg, dt)
    if i_c >= 0:
        fill_bias_markov(F, Sg, i_c, fa, fg, qrw, dt)
    return dt


@kernel
def _model(F, Sg, k, lat, h, vel, quat, ba, t, dv, qa, qg, qba, qbg, fa, fg, F_all, Sg_all, i_c, qrw):
    """F_k and G Q G^T dt_k: from the nominal (:func:`_fill_f`), or given (F_all, Sg_all (N, n, n) when
    len(F_all) > 1: the linear-Gaussian test)."""
    if len(F_all) > 1:
        dt = t[k] - t[k - 1]
        copy_into(F, F_all[k])
        copy_into(Sg, Sg_all[k])
        return dt
    return _fill_f(F, Sg, k, lat, h, vel, quat, ba, t, dv, qa, qg, qba, qbg, fa, fg, i_c, qrw)


@kernel
def _step_back(lam, Lam, F, dt, fptr, fcol, M, N, tmp):
    """lambda <- Phi^T lambda, Lambda <- Phi^T Lambda Phi with Phi = I + F dt, over the non-zeros of F."""
    n = lam.shape[0]
    for c in range(n):
        tmp[c] = 0.0
        for i in range(n):
            M[i, c] = 0.0
            N[i, c] = 0.0
    for j in range(n):
        for p in range(fptr[j], fptr[j + 1]):
            c = fcol[p]
            f = F[j, c]
            tmp[c] += f * lam[j]
            for i in range(n):
                M[i, c] += Lam[i, j] * f          # M = Lambda F
    for j in range(n):
        for p in range(fptr[j], fptr[j + 1]):
            a = fcol[p]
            f = F[j, a]
            for b in range(n):
                N[a, b] += f * M[j, b]            # N = F^T Lambda F
    dt2 = dt * dt
    for i in range(n):
        lam[i] += dt * tmp[i]
        for k in range(i, n):
            v = Lam[i, k] + dt * (M[i, k] + M[k, i]) + dt2 * N[i, k]
            Lam[i, k] = v
            Lam[k, i] = v


@kernel
def _smoothed_cov(P, Lam, A, Ps, full):
    """Ps = P + P Lambda P: in full, or only its diagonal and attitude block (the rest left stale)."""
    n = P.shape[0]
    for i in range(n):
        for c in range(n):
            acc = 0.0
            for j in range(n):
                acc += P[i, j] * Lam[j, c]
            A[i, c] = acc
    if full:
        for i in range(n):
            for c in range(i, n):
                acc = 0.0
                for j in range(n):
                    acc += A[i, j] * P[j, c]
                v = P[i, c] + acc
                Ps[i, c] = v
                Ps[c, i] = v
    else:
        for i in range(n):
            acc = 0.0
            for j in range(n):
                acc += A[i, j] * P[j, i]
            Ps[i, i] = P[i, i] + acc
        for a in range(6, 9):
            for b in range(6, 9):
                acc = 0.0
                for j in range(n):
                    acc += A[a, j] * P[j, b]
                Ps[a, b] = P[a, b] + acc


@kernel
def _solve_sym(Pm, d, L, S, v):
    """v <- Pm^-1 v with the Cholesky factor L of D Pm D (D = diag(d), d = diag(Pm)^-1/2, see _factor)."""
    n = Pm.shape[0]
    for i in range(n):
        v[i] *= d[i]
    _chol_solve(L, n, v)
    for i in range(n):
        v[i] *= d[i]


@kernel
def _factor(Pm, d, L, S):
    """Cholesky of the diagonally scaled prior; False when it is not positive definite."""
    n = Pm.shape[0]
    for i in range(n):
        if not Pm[i, i] > 0.0:
            return False
        d[i] = 1.0 / math.sqrt(Pm[i, i])
    for i in range(n):
        for c in range(n):
            S[i, c] = Pm[i, c] * d[i] * d[c]
    return _cholesky(S, L, n)


@kernel
def _rotvec_of(q0, q1, q2, q3):
    """Log map of a unit quaternion (rotation vector, angle in [0, pi])."""
    if q0 < 0.0:
        q0, q1, q2, q3 = -q0, -q1, -q2, -q3
    s = math.sqrt(q1 * q1 + q2 * q2 + q3 * q3)
    if s < 1e-12:
        k = 2.0 / q0
    else:
        k = 2.0 * math.atan2(s, q0) / s
    return k * q1, k * q2, k * q3


@kernel
def _inverse_reset(P, e, dx, mode, M, w, with_mean):
    """Undo what the forward reset did to the covariance (ekf _gps_update, [filter] attitude_reset):
    P <- G^-1 P G^-T with G the identity but its attitude block, Exp(dx[6:9]) (rotate; G^-1 = Exp(-dx)) or
    I + [dx x]/2 (jacobian; (I + [a x])^-1 = (I - [a x] + a a^T) / (1 + |a|^2)), and, with_mean (the
    linear-Gaussian test), e <- G^-1 e. Nothing for RESET_NONE. M (>= 3, n), w (>= 3) work."""
    if mode == RESET_NONE:
        return
    if mode == RESET_ROTATE:
        q = rotvec_to_quat_s(-dx[6], -dx[7], -dx[8])
        c = quat_to_dcm_s(q[0], q[1], q[2], q[3])
    else:
        a0, a1, a2 = 0.5 * dx[6], 0.5 * dx[7], 0.5 * dx[8]
        k = 1.0 / (1.0 + a0 * a0 + a1 * a1 + a2 * a2)
        c = (k * (1.0 + a0 * a0), k * (a2 + a0 * a1), k * (-a1 + a0 * a2),
             k * (-a2 + a1 * a0), k * (1.0 + a1 * a1), k * (a0 + a1 * a2),
             k * (a1 + a2 * a0), k * (-a0 + a2 * a1), k * (1.0 + a2 * a2))
    attitude_congruence(P, c, M)
    if with_mean:
        for i in range(3):
            w[i] = c[3 * i] * e[6] + c[3 * i + 1] * e[7] + c[3 * i + 2] * e[8]
        for i in range(3):
            e[6 + i] = w[i]


@kernel
def _through_fix(lam, Lam, Pm, dx, e, Ps, d, L, S, X, v, so3, mode):
    """Back through one accepted fix: from (e, Ps) w.r.t. the nominal after its reset to (lambda, Lambda) of
    its prior. Ps <- G^-1 Ps G^-T, G what the forward reset did to P (``mode``, _inverse_reset);
    e <- e (+) dx: NED position, velocity and biases add; attitude composes on SO(3) (so3),
    exp(e-) = exp(e) exp(dx) (the reset was q+ = exp(dx) q-: the nominal's exact relation), or, in the
    linear-Gaussian test (not so3), e- = G^-1 e + dx. Returns False if the prior is not PD."""
    n = lam.shape[0]
    _inverse_reset(Ps, e, dx, mode, X, v, not so3)
    for i in range(n):
        v[i] = e[i] + dx[i]
    if so3:
        qa = rotvec_to_quat_s(e[6], e[7], e[8])
        qb = rotvec_to_quat_s(dx[6], dx[7], dx[8])
        q = quat_mul_s(qa[0], qa[1], qa[2], qa[3], qb[0], qb[1], qb[2], qb[3])
        v[6], v[7], v[8] = _rotvec_of(q[0], q[1], q[2], q[3])
    if not _factor(Pm, d, L, S):
        return False
    _solve_sym(Pm, d, L, S, v)
    for i in range(n):
        lam[i] = v[i]
    # X = Pm^-1 (Ps - Pm), then Lambda = Pm^-1 X^T (symmetric: both factors are)
    for c in range(n):
        for i in range(n):
            v[i] = Ps[i, c] - Pm[i, c]
        _solve_sym(Pm, d, L, S, v)
        for i in range(n):
            X[i, c] = v[i]
    for c in range(n):
        for i in range(n):
            v[i] = X[c, i]
        _solve_sym(Pm, d, L, S, v)
        for i in range(n):
            Lam[i, c] = v[i]
    for i in range(n):
        for c in range(i + 1, n):
            w = 0.5 * (Lam[i, c] + Lam[c, i])
            Lam[i, c] = w
            Lam[c, i] = w
    return True


@entry
def smooth(L_ck, ck_p, lat, lon, h, vel, quat, ba, bg, sig, t, dv, qa, qg, qba, qbg, fa, fg, trap, fptr, fcol,
           ev_k, ev_j, p_upd, r_pm, r_dx, pk_k,
           s_lat, s_lon, s_h, s_vel, s_quat, s_ba, s_bg, s_sig, s_catt, s_pk, ratio_max, Pbuf, Fbuf, dtbuf,
           F_all, Sg_all, s_err, m_fix, reset_mode, off, n_all, b_lo, b_hi, lam, Lam, i_c, qrw):
    """The backward pass (see the module docstring). Forward rows lat .. sig (N, ...); events = accepted fixes
    (ev_k epoch, ev_j fix index into p_upd / r_pm / r_dx), ascending; pk_k: ascending epochs whose full smoothed
    P goes to s_pk. Outputs s_* (N, ...); ratio_max (k,) = max over epochs of smoothed / forward sigma
    (s_sig, sig (N, k)). The error state has ns = ck_p.shape[1] components (15 core, then extra states: their
    F, Sg come from F_all/Sg_all, _fill_f writes the core block). Pbuf, Fbuf (L, ns, ns), dtbuf (L,) are
    work arrays. The linear-Gaussian test gives F_all, Sg_all (N, ns, ns) (else (1, ns, ns) dummies: F from
    the nominal) and s_err (N, ns) for e_k itself (else (1, ns)); the attitude then composes additively.
    Events j < m_fix are GNSS fixes, whose reset transformed P as ``reset_mode`` says (_ekf_kernel.RESET_*,
    [filter] attitude_reset), the others aiding events (P unchanged by their resets).
    Per block (the chunked smoother, rts.RtsRun): only the checkpoint blocks b_hi down to b_lo of a log of
    n_all epochs are run; row r of the forward rows lat .. sig, t, dv and of the outputs s_*, s_err is
    epoch off + r (off <= b_lo * L_ck - 1 when b_lo > 0: the step back from the block's first epoch uses
    the row before it), ck_p[0] is the checkpoint of block b_lo; the events and pk_k are those inside
    the blocks (their epochs global); lam (ns,), Lam (ns, ns) the adjoint pair carried from the block after
    (zeros at the log's end), updated in place; ratio_max is accumulated (the caller zeroes it). The whole
    pass is one call with off = 0, b_lo = 0, b_hi = the last block. i_c >= 0: the six Gauss-Markov
    turn-on states at i_c.. ([filter] bias_model = "markov"; qrw (6,) their random-walk PSDs) in the F and
    G Q G^T rebuilt from the nominal (the forward's nominal total biases, rows ba / bg, already carry its
    decay toward the turn-on estimates), -1: none; s_sig may then have fewer columns than ns (the forward's
    sigma output leaves the turn-on states out). Returns -1, or the fix index whose
    prior P was not positive definite."""
    linear = len(F_all) > 1
    want_err = len(s_err) > 1
    n = n_all
    ns = ck_p.shape[1]
    nsig = s_sig.shape[1]
    # work arrays: rows of 2-D / 3-D float64 arrays (one np.zeros signature each)
    vec = np.zeros((7, ns))
    d, v, e, e2, tmp = vec[1], vec[2], vec[3], vec[4], vec[5]
    b3 = np.zeros((2, 3))
    b3a, b3g = b3[0], b3[1]
    mats = np.zeros((11, ns, ns))
    F, Sg, A, M, N, Ps, X, Lc, Sc = mats[1], mats[2], mats[3], mats[4], mats[5], mats[6], mats[7], mats[8], mats[9]
    st = np.zeros((1, 10 + ns - 15))[0]     # the extra states' nominal: not kept (their reset is not output)
    work = np.zeros((4, ns, ns))
    ie = len(ev_k) - 1           # last event not yet passed (backward)
    ip = len(pk_k) - 1
    for b in range(b_hi, b_lo - 1, -1):
        k0 = b * L_ck
        k1 = min(n, k0 + L_ck)
        # --- forward: P_k of the block from its checkpoint (the forward filter's own arithmetic)
        copy_into(Pbuf[0], ck_p[b - b_lo])
        je = ie
        while je >= 0 and ev_k[je] > k1 - 1:
            je -= 1
        # first event of the block at or after epoch k0 + 1
        jf = je
        while jf >= 0 and ev_k[jf] > k0:
            jf -= 1
        jf += 1
        for k in range(k0 + 1, k1):
            r = k - k0
            dt = _model(F, Sg, k - off, lat, h, vel, quat, ba, t, dv, qa, qg, qba, qbg, fa, fg, F_all, Sg_all, i_c,
                        qrw)
            dtbuf[r] = dt
            copy_into(Pbuf[r], Pbuf[r - 1])
            if not dt > 0:
                continue
            copy_into(Fbuf[r], F)
            propagate(Pbuf[r], F, dt, Sg, trap, fptr, fcol, work)
            # the posterior of the last accepted fix at this epoch replaces the prediction
            last = -1
            while jf <= je and ev_k[jf] == k:
                last = ev_j[jf]
                jf += 1
            if last >= 0:
                copy_into(Pbuf[r], p_upd[last])
        # --- backward sweep over the block
        for k in range(k1 - 1, k0 - 1, -1):
            r = k - k0
            q = k - off          # row of the forward / output arrays
            P = Pbuf[r]
            has_ev = ie >= 0 and ev_k[ie] == k
            want = ip >= 0 and pk_k[ip] == k
            for i in range(ns):
                acc = 0.0
                for c in range(ns):
                    acc += P[i, c] * lam[c]
                e[i] = acc
            _smoothed_cov(P, Lam, A, Ps, has_ev or want)
            if want:
                copy_into(s_pk[ip], Ps)
                ip -= 1
            if want_err:
                for i in range(ns):
                    s_err[q, i] = e[i]
            # the smoothed state: the forward nominal of row k corrected by e (the closed-loop reset)
            st[0], st[1], st[2] = lat[q], lon[q], h[q]
            for i in range(3):
                st[3 + i] = vel[q, i]
                b3a[i] = ba[q, i]
                b3g[i] = bg[q, i]
            for i in range(4):
                st[6 + i] = quat[q, i]
            for i in range(ns):
                e2[i] = e[i]
            _feedback(st, b3a, b3g, e2)
            s_lat[q], s_lon[q], s_h[q] = st[0], st[1], st[2]
            for i in range(3):
                s_vel[q, i] = st[3 + i]
                s_ba[q, i] = b3a[i]
                s_bg[q, i] = b3g[i]
            for i in range(4):
                s_quat[q, i] = st[6 + i]
            for i in range(nsig):
                sv = math.sqrt(max(Ps[i, i], 0.0))
                s_sig[q, i] = sv
                if sig[q, i] > 0.0:
                    w = sv / sig[q, i]
                    if w > ratio_max[i]:
                        ratio_max[i] = w
            for a in range(3):
                for c in range(3):
                    s_catt[q, a, c] = Ps[6 + a, 6 + c]
            # back through the accepted fixes of this epoch, last first
            first = True
            while ie >= 0 and ev_k[ie] == k:
                j = ev_j[ie]
                if not first:     # (e, Ps) w.r.t. the nominal after this fix: from its posterior
                    Pp = p_upd[j]
                    for i in range(ns):
                        acc = 0.0
                        for c in range(ns):
                            acc += Pp[i, c] * lam[c]
                        e[i] = acc
                    _smoothed_cov(Pp, Lam, A, Ps, True)
                # the forward's reset transformed P at the GNSS fixes (j < m_fix), not at aiding events
                if not _through_fix(lam, Lam, r_pm[j], r_dx[j], e, Ps, d, Lc, Sc, X, v, not linear,
                                    reset_mode if j < m_fix else RESET_NONE):
                    return j
                first = False
                ie -= 1
            # one IMU step back
            if k >= 1:
                if k > k0:
                    dt = dtbuf[r]
                    if dt > 0:
                        _step_back(lam, Lam, Fbuf[r], dt, fptr, fcol, M, N, tmp)
                else:
                    dt = _model(F, Sg, k - off, lat, h, vel, quat, ba, t, dv, qa, qg, qba, qbg, fa, fg, F_all,
                                Sg_all, i_c, qrw)
                    if dt > 0:
                        _step_back(lam, Lam, F, dt, fptr, fcol, M, N, tmp)
    return -1
