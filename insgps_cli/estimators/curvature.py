"""The second-order (curvature) consider covariance of the accelerometer-bias estimate ([filter]
curvature_consider; derivation and limits in docs/curvature.md).

The EKF's velocity-error dynamics are first order in the attitude error phi (SPEC §5: C^ = Exp(-phi) C)
and the accelerometer-bias error db = b - b^. Exactly, the error of the computed navigation-frame specific
force is

    C^ (f~ - b^) - C (f~ - b) = Exp(-phi) (f^n + beta) - f^n = -phi x f^n + beta + q(phi, beta),
    q = -phi x beta + 1/2 phi x (phi x f^n) + O(3),      beta = C db,

and the filter drops q. (Expanded about the estimate instead, C = Exp(phi) C^, the remainder is -q with
beta = C^ db and f = f^: the same covariance to second order; only the mean changes sign, and the mean
is not reported.) On a steady turn (f_b constant in body axes) an accelerometer-bias error
perpendicular to f_b trades against a body-fixed tilt and is unobservable; the data pin the magnitude
|f_b + db|, so the bias estimate along f_b absorbs q (|db_perp|^2 / (2 |f|)), an error the first-order
covariance cannot contain. This module adds the variance of that dropped term to the REPORTED bias
covariance (a Schmidt "consider" covariance): with x = (phi, beta) ~ N(m, S) from the filter's own P,
q_i = x^T A_i x and

    Cov(q_i, q_j) = 2 tr(A_i S A_j S) + 4 m^T A_i S A_j m,        P_ba += C^T Cov(q) C.

m = 0 in closed loop (the error state is reset at each fix: the linearisation point is the estimate);
in open loop the filter is linearised about the uncorrected INS, whose estimated error dx^ is the mean.
The navigation solution and the filter's internal P are not changed: only what is reported.

It is evaluated at each GNSS fix the filter considers (where it keeps the full P), with the mean
compensated specific force over the interval since the previous one, and held until the next fix.
"""

from __future__ import annotations

import numpy as np

from .. import rotation

# Levi-Civita symbol: (a x b)_i = EPS[i, j, k] a_j b_k
EPS = np.zeros((3, 3, 3))
EPS[0, 1, 2] = EPS[1, 2, 0] = EPS[2, 0, 1] = 1.0
EPS[0, 2, 1] = EPS[2, 1, 0] = EPS[1, 0, 2] = -1.0


def quad_forms(f_n) -> np.ndarray:
    """A (..., 3, 6, 6), symmetric: q_i = x^T A_i x for x = (phi, beta) and
    q = -phi x beta + 1/2 phi x (phi x f_n) = -phi x beta + 1/2 (phi (phi . f_n) - f_n |phi|^2)."""
    f_n = np.asarray(f_n, dtype=float)
    A = np.zeros(f_n.shape[:-1] + (3, 6, 6))
    A[..., :3, 3:] = -0.5 * EPS
    A[..., 3:, :3] = -0.5 * np.swapaxes(EPS, -1, -2)
    eye = np.eye(3)
    # 1/2 phi_i (phi . f): 1/4 (e_i f^T + f e_i^T); -1/2 f_i |phi|^2: -1/2 f_i I
    ef = eye[:, :, None] * f_n[..., None, None, :]               # (..., i, a, b) = e_i[a] f[b]
    A[..., :3, :3] = 0.25 * (ef + np.swapaxes(ef, -1, -2)) - 0.5 * f_n[..., :, None, None] * eye
    return A


def remainder_moments(S, f_n, m=None):
    """(mean (..., 3), covariance (..., 3, 3)) of q(x) for x ~ N(m, S) (S (..., 6, 6)); m None = 0.
    Gaussian moments of quadratic forms: E q_i = tr(A_i S) + m^T A_i m,
    Cov(q_i, q_j) = 2 tr(A_i S A_j S) + 4 m^T A_i S A_j m."""
    A = quad_forms(f_n)
    S = np.asarray(S, dtype=float)
    AS = A @ S[..., None, :, :]
    mean = np.trace(AS, axis1=-2, axis2=-1)
    cov = 2.0 * np.einsum("...aij,...bji->...ab", AS, AS)
    if m is not None:
        m = np.asarray(m, dtype=float)
        Am = np.einsum("...aij,...j->...ai", A, m)
        mean = mean + np.einsum("...i,...ai->...a", m, Am)
        cov = cov + 4.0 * np.einsum("...ai,...ij,...bj->...ab", Am, S, Am)
    return mean, cov


def ba_consider(P, quat, f_b, dx=None) -> np.ndarray:
    """The consider covariance (M, 3, 3) to add to the accelerometer-bias block (body axes) of P (M, ns, ns),
    the error state's layout (SPEC §5.1: phi at 6-8, db at 9-11); ``quat`` (M, 4) the attitude the filter
    is linearised about (q_b^n), ``f_b`` (M, 3) the compensated body specific force there; ``dx`` (M, ns)
    the error state's mean (open loop: the estimated INS error; None = 0, closed loop)."""
    P = np.asarray(P, dtype=float)
    C = rotation.quat_to_dcm(np.asarray(quat, dtype=float))
    Ct = np.swapaxes(C, -1, -2)
    S = np.empty(P.shape[:-2] + (6, 6))
    S[..., :3, :3] = P[..., 6:9, 6:9]
    S[..., :3, 3:] = P[..., 6:9, 9:12] @ Ct
    S[..., 3:, :3] = np.swapaxes(S[..., :3, 3:], -1, -2)
    S[..., 3:, 3:] = C @ P[..., 9:12, 9:12] @ Ct
    f_n = np.einsum("...ij,...j->...i", C, np.asarray(f_b, dtype=float))
    m = None
    if dx is not None:
        dx = np.asarray(dx, dtype=float)
        m = np.concatenate([dx[..., 6:9], np.einsum("...ij,...j->...i", C, dx[..., 9:12])], axis=-1)
    _, cov = remainder_moments(S, f_n, m)
    out = Ct @ cov @ C
    return 0.5 * (out + np.swapaxes(out, -1, -2))


BA = slice(9, 12)


#: rows per block of the running sum of the velocity increments (memory: O(block), not O(run))
_BLOCK = 1 << 16


class Consider:
    """The consider covariance over a run's Result rows, in order (whole, or chunk after chunk: the same
    numbers bit for bit). :meth:`apply` adds it, IN PLACE, to the Result's accelerometer-bias sigma
    (sigma columns 9-11) and to the accelerometer-bias block of each kept P (``p_update``), and sets
    ``meta["sigma_filter_last"]`` to the filter's own sigma of the last row (a restart after an IMU gap
    carries the filter's own, estimators/gaps.py). Rows before the first considered fix: nothing added."""

    def __init__(self):
        self.held = np.zeros((3, 3))     # the last fix's consider covariance
        self.cs = np.zeros(3)            # the running sum of the velocity increments at the last row
        self.cs_fix = np.zeros(3)        # ... at the last fix (the run's first row before any)
        self.t_fix = None
        self.f_last = None

    def apply(self, res, dv, quat_lin=None, ba_lin=None, dx=None, copy=True):
        """``res``: the next rows of the run (t, sigma, p_update_t / p_update at the considered fixes among
        them); ``dv`` (n, 3) the IMU velocity increments ending at each row (the run's first row's is
        not used); ``quat_lin`` / ``ba_lin`` (n, 4) / (n, 3) the attitude and bias estimate the filter is
        linearised about (None: the Result's, closed loop), ``dx`` (n, ns) the error state's mean (open
        loop; None = 0). ``copy``: ``res.p_update`` copied first (it may be another's array), else changed
        in place. Returns ``res``."""
        t = np.asarray(res.t, dtype=float)
        n = len(t)
        if n == 0:
            return res
        first = self.t_fix is None
        if first:
            self.t_fix = float(t[0])
        pt = res.p_update_t
        m = 0 if pt is None or res.p_update is None else len(pt)
        k = np.minimum(np.searchsorted(t, np.asarray(pt, dtype=float) - 1e-9), n - 1) if m else np.zeros(0, int)
        # the running sum of the increments at the fix rows: one sequential sum over the run (np.cumsum
        # from the carried value), so that any cut into chunks or blocks gives the same bits
        cs_at = np.empty((m, 3))
        carry = self.cs
        for a in range(0, n, _BLOCK):
            blk = np.asarray(dv[a:a + _BLOCK], dtype=float)
            if a == 0 and first:
                blk = blk.copy()
                blk[0] = 0.0
            c = np.cumsum(np.concatenate([carry[None], blk]), axis=0)[1:]
            sel = (k >= a) & (k < a + len(blk))
            cs_at[sel] = c[k[sel] - a]
            carry = c[-1]
        self.cs = np.array(carry, dtype=float)
        quat_lin = res.quat if quat_lin is None else quat_lin
        ba_lin = res.bias_accel if ba_lin is None else ba_lin
        sigma = res.sigma
        held_rows = np.broadcast_to(np.diagonal(self.held), (n, 3)).copy()
        if m:
            # the mean specific force since the previous fix (its running sum and time: the previous fix's,
            # the carried one for the first of this call)
            prev_cs = np.concatenate([self.cs_fix[None], cs_at[:-1]])
            prev_t = np.concatenate([[self.t_fix], t[k[:-1]]])
            T = t[k] - prev_t
            ok = T > 0
            f_b = np.empty((m, 3))
            f_b[ok] = (cs_at[ok] - prev_cs[ok]) / T[ok, None] - ba_lin[k[ok]]
            if not ok.all():            # fixes on the same epoch: the previous fix's force
                last = np.maximum.accumulate(np.where(ok, np.arange(m), -1))
                for j in np.flatnonzero(~ok):
                    if last[j] >= 0:
                        f_b[j] = f_b[last[j]]
                    elif self.f_last is not None:
                        f_b[j] = self.f_last
                    else:
                        dt = float(t[k[j]] - t[k[j] - 1]) if k[j] > 0 else 0.0
                        f_b[j] = (np.asarray(dv[k[j]], float) / dt - ba_lin[k[j]] if dt > 0
                                  else (0.0, 0.0, -9.80665))
            self.f_last = f_b[-1].copy()
            self.cs_fix, self.t_fix = cs_at[-1].copy(), float(t[k[-1]])
            p_upd = np.array(res.p_update, dtype=float) if copy else res.p_update
            res.p_update = p_upd
            dP = ba_consider(p_upd, quat_lin[k], f_b, None if dx is None else dx[k])
            p_upd[:, BA, BA] += dP
            # every row from a fix on holds its consider covariance (the last fix of a row's epoch)
            last = np.searchsorted(k, np.arange(n), "right") - 1
            have = last >= 0
            held_rows[have] = np.diagonal(dP, axis1=1, axis2=2)[last[have]]
            self.held = dP[-1].copy()
        if sigma is not None:
            res.meta = {**res.meta, "sigma_filter_last": np.asarray(sigma[-1], dtype=float).tolist()}
            sigma[:, BA] = np.sqrt(sigma[:, BA] ** 2 + held_rows)
        return res
