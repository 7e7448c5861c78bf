"""One Kalman measurement update for any aiding model, over an error state of any dimension n:
innovation nu = z - H dx, S = H P H^T + R (Cholesky), NIS = nu^T S^-1 nu, a chi-square gate, and
on acceptance the Joseph-form update of SPEC §5.4 (P and dx in place)."""

from __future__ import annotations

import numpy as np

from .. import chisq


def gate_threshold(probability: float, dof: int) -> float:
    """chi-square quantile of ``probability`` for ``dof`` components; inf when gating is off (0)."""
    return chisq.ppf(probability, dof) if probability > 0 else np.inf


def kalman_update(P: np.ndarray, dx: np.ndarray, z, H, R, gate: float, jit: bool | None = None):
    """Returns (nu (m,), diag S (m,), nis, accepted); P (n, n) and dx (n,) updated in place when the
    NIS is inside the gate. A non positive definite S gives nis = NaN and nothing is changed.
    ``jit``: None = compiled unless INSGPS_NO_JIT is set; False = the same kernel as plain Python."""
    from .. import _jit
    from ._update_kernel import joseph_update

    if jit is None:
        jit = not _jit.disabled() and _jit.kernel_compiler_available()
    fn = joseph_update if jit else _jit.pure(joseph_update)
    z = np.ascontiguousarray(z, dtype=float)
    nu = np.empty(len(z))
    sd = np.empty(len(z))
    nis, ok = fn(P, dx, z, np.ascontiguousarray(H, dtype=float), np.ascontiguousarray(R, dtype=float), float(gate),
                 nu, sd)
    return nu, sd, float(nis), bool(ok)
