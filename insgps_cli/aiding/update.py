"""One Kalman measurement update for any aiding model, over an error state of any dimension n:
innovation nu = z - H dx, S = H P H^T + R (Cholesky), NIS = nu^T S^-1 nu, a chi-square gate, and
on acceptance the Joseph-form update of SPEC §5.4 (P and dx in place)."""

from __future__ import annotations

import numpy as np
from scipy.linalg import cho_factor, cho_solve

from .. import chisq


def gate_threshold(probability: float, dof: int) -> float:
    """chi-square quantile of ``probability`` for ``dof`` components; inf when gating is off (0)."""
    return chisq.ppf(probability, dof) if probability > 0 else np.inf


def kalman_update(P: np.ndarray, dx: np.ndarray, z, H, R, gate: float):
    """Returns (nu (m,), diag S (m,), nis, accepted); P (n, n) and dx (n,) updated in place when the
    NIS is inside the gate. A non positive definite S gives nis = NaN and nothing is changed."""
    nu = np.asarray(z, dtype=float) - H @ dx
    PHt = P @ H.T
    S = H @ PHt + R
    S = 0.5 * (S + S.T)
    try:
        cf = cho_factor(S, lower=True)
    except np.linalg.LinAlgError:
        return nu, np.diag(S).copy(), float("nan"), False
    nis = float(nu @ cho_solve(cf, nu))
    if not nis <= gate:
        return nu, np.diag(S).copy(), nis, False
    K = cho_solve(cf, PHt.T).T
    dx += K @ nu
    ikh = -K @ H
    ikh[np.diag_indices_from(ikh)] += 1.0
    Pn = ikh @ P @ ikh.T + K @ R @ K.T
    P[:, :] = 0.5 * (Pn + Pn.T)
    return nu, np.diag(S).copy(), nis, True
