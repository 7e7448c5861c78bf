"""Chi-square quantiles for the gates and the consistency bands.

``scipy.stats.chi2.ppf(p, dof)`` is ``2 * scipy.special.gammaincinv(dof / 2, p)`` underneath; we
call the special function directly because importing ``scipy.stats`` alone costs about 1.2 s here (it
builds every distribution's docstring), which is a tenth of a one-hour replay. tests/test_chisq.py
checks the two agree.
"""

from __future__ import annotations

import numpy as np
from scipy.special import gammaincinv


def ppf(p, dof):
    """Quantile: x with P(chi2(dof) <= x) = p (array-like p, dof broadcast)."""
    p = np.asarray(p, dtype=float)
    dof = np.asarray(dof, dtype=float)
    out = 2.0 * gammaincinv(dof / 2.0, p)
    return out if np.ndim(out) else float(out)
