import numpy as np
from scipy.stats import chi2

from insgps_cli import chisq


def test_ppf_equals_scipy_stats():
    p = np.array([1e-6, 0.001, 0.025, 0.5, 0.95, 0.975, 0.999, 1 - 1e-9])
    for dof in (1, 2, 3, 6, 15, 15 * 25, 15 * 100 * 1000):
        np.testing.assert_allclose(chisq.ppf(p, dof), chi2.ppf(p, dof), rtol=0, atol=0)
    assert isinstance(chisq.ppf(0.99, 3), float)
    np.testing.assert_allclose(chisq.ppf(0.975, np.array([3.0, 6.0])), chi2.ppf(0.975, [3, 6]), rtol=0, atol=0)
