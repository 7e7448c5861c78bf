"""The maximum-likelihood Allan fit (insgps_cli/allan_ml.py) against independent references: the
bin-mean covariance by numerical integration of the continuous processes' covariance functions,
the likelihood by scipy's dense multivariate normal, the Fisher information by finite differences
of the expected −2 ln L, and the fit on simulated data of known parameters."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate
from scipy.linalg import toeplitz
from scipy.stats import multivariate_normal

from insgps_cli import allan, allan_ml


def _gm_bin_cov_quad(t_bin, lag, s2, tc):
    """cov(z_0, z_lag) of GM bin means by 2-D quadrature of σ² e^(−|t−s|/Tc)."""
    f = lambda s, t: s2 * math.exp(-abs(t - s) / tc)  # noqa: E731
    v, _ = integrate.dblquad(f, lag * t_bin, (lag + 1) * t_bin, 0.0, t_bin, epsabs=1e-13, epsrel=1e-11)
    return v / t_bin ** 2


@pytest.mark.filterwarnings("ignore::scipy.integrate.IntegrationWarning")   # quadpack's roundoff note at 1e-11
@pytest.mark.parametrize("t_bin,tc", [(1.0, 20.0), (0.5, 0.3), (2.0, 5000.0)])
def test_binned_autocov_matches_quadrature_of_the_gm_covariance(t_bin, tc):
    g = allan_ml.binned_autocov(t_bin, 4, 0.0, 0.0, 3.0, tc)
    for lag in range(4):
        assert g[lag] == pytest.approx(_gm_bin_cov_quad(t_bin, lag, 3.0, tc), rel=1e-7, abs=1e-14)


def _neg2ll_dense(z, cov, kappa):
    """−2 ln L of z with the constant's diffuse prior (variance kappa) in the covariance, minus ln kappa
    and n ln 2π (the normalisation allan_ml.neg2ll uses)."""
    n = len(z)
    return -2.0 * multivariate_normal(np.zeros(n), cov + kappa).logpdf(z) - n * math.log(2 * math.pi) - math.log(kappa)


def test_kalman_likelihood_equals_the_dense_gaussian_stationary_terms():
    rng = np.random.default_rng(3)
    t_bin, n = 1.0, 250
    truth = dict(n2=2.0, q2=0.3, s2=5.0, tc=20.0)
    cov = toeplitz(allan_ml.binned_autocov(t_bin, n, **truth))
    z = np.linalg.cholesky(cov) @ rng.standard_normal(n) + 7.0
    z -= z.mean()
    kappa = 1e6 * float(np.mean(z * z))
    for p in [(2.0, 0.3, 5.0, 20.0), (1.5, 0.0, 8.0, 50.0), (2.5, 0.1, 0.0, math.inf)]:
        c = toeplitz(allan_ml.binned_autocov(t_bin, n, *p))
        assert allan_ml.neg2ll(z, t_bin, p[0], p[1], p[2], p[3], 0.0) == pytest.approx(
            _neg2ll_dense(z, c, kappa), abs=1e-5)


def test_kalman_likelihood_equals_the_dense_gaussian_random_walk():
    """A random walk from 0 of PSD K²: cov of bin means (1/T²)∫∫ K² min(s, t) = K² T (i + 1/2) for
    bins i < j, K² T (i + 1/3) for i = j; with a GM and white noise on top."""
    rng = np.random.default_rng(4)
    t_bin, n, k2, n2, s2, tc = 2.0, 200, 0.05, 2.0, 1.0, 30.0
    i = np.arange(n)
    rw = k2 * t_bin * (np.minimum.outer(i, i) + 0.5)
    rw[i, i] = k2 * t_bin * (i + 1.0 / 3.0)
    cov = rw + toeplitz(allan_ml.binned_autocov(t_bin, n, n2, 0.0, s2, tc))
    z = np.linalg.cholesky(cov) @ rng.standard_normal(n)
    z -= z.mean()
    kappa = 1e6 * float(np.mean(z * z))
    assert allan_ml.neg2ll(z, t_bin, n2, 0.0, s2, tc, k2) == pytest.approx(_neg2ll_dense(z, cov, kappa), abs=1e-5)


def test_fisher_information_is_the_curvature_of_the_expected_neg2ll():
    """E[−2 ln L(θ)] = ln det Σ(θ) + tr(Σ(θ)⁻¹ Σ(θ0)) (+ const); half its Hessian at θ0 is the Fisher
    information: by central differences in the log-parameters, independent of the trace formula."""
    t_bin, dur = 1.0, 300.0
    base = dict(n2=1.0, q2=0.0, s2=4.0, tc=15.0)
    n = int(dur / t_bin)
    s0 = toeplitz(allan_ml.binned_autocov(t_bin, n, **base))
    keys = ("n2", "s2", "tc")

    def expected(th):
        p = dict(base)
        for k, v in zip(keys, th):
            p[k] = base[k] * math.exp(v)
        s = toeplitz(allan_ml.binned_autocov(t_bin, n, **p))
        return np.linalg.slogdet(s)[1] + np.trace(np.linalg.solve(s, s0))

    h = 1e-3
    hess = np.empty((3, 3))
    for a in range(3):
        for b in range(3):
            e = np.zeros(3)
            e2 = np.zeros(3)
            e[a] = h
            e2[b] = h
            hess[a, b] = (expected(e + e2) - expected(e - e2) - expected(-e + e2) + expected(-e - e2)) / (4 * h * h)
    fim = allan_ml.fisher_information(dur, t_bin, base["n2"], 0.0, base["s2"], base["tc"], params=keys,
                                      level_var=0.0)
    assert np.allclose(fim, 0.5 * hess, rtol=2e-4, atol=1e-6)


@pytest.mark.parametrize("level_var", [0.0, 5.0, math.inf])
def test_fisher_information_with_a_random_constant(level_var):
    """The data plus a random constant of variance v: the same curvature with Σ + v 1 1ᵀ (v = 0:
    the known-mean information above); v = inf (the constant unknown) is the restricted likelihood's,
    the information of the contrasts Bᵀz (B: an orthonormal basis of the vectors summing to 0)."""
    t_bin, dur = 1.0, 200.0
    base = dict(n2=1.0, q2=0.0, s2=4.0, tc=40.0)
    n = int(dur / t_bin)
    keys = ("s2", "tc")
    one = np.ones((n, n))
    basis = np.linalg.qr(np.eye(n) - one / n)[0][:, :n - 1]

    def cov(th):
        p = dict(base)
        for k, v in zip(keys, th):
            p[k] = base[k] * math.exp(v)
        s = toeplitz(allan_ml.binned_autocov(t_bin, n, **p))
        return basis.T @ s @ basis if math.isinf(level_var) else s + level_var * one

    s0 = cov(np.zeros(2))

    def expected(th):
        s = cov(th)
        return np.linalg.slogdet(s)[1] + np.trace(np.linalg.solve(s, s0))

    h = 1e-3
    hess = np.empty((2, 2))
    for a in range(2):
        for b in range(2):
            e, e2 = np.zeros(2), np.zeros(2)
            e[a], e2[b] = h, h
            hess[a, b] = (expected(e + e2) - expected(e - e2) - expected(-e + e2) + expected(-e - e2)) / (4 * h * h)
    fim = allan_ml.fisher_information(dur, t_bin, base["n2"], 0.0, base["s2"], base["tc"], params=keys,
                                      level_var=level_var)
    assert np.allclose(fim, 0.5 * hess, rtol=2e-4, atol=1e-6)
    # white noise alone: ½ tr(I) = n/2 for ln N²
    assert allan_ml.fisher_information(dur, t_bin, 1.0, 0.0, 0.0, math.inf, params=("n2",), level_var=0.0)[0, 0] \
        == pytest.approx(n / 2, rel=1e-6)
    # ... and with the mean unknown: one degree of freedom less
    assert allan_ml.fisher_information(dur, t_bin, 1.0, 0.0, 0.0, math.inf, params=("n2",))[0, 0] == \
        pytest.approx((n - 1) / 2, rel=1e-6)


def _simulate(n, tau0, n2, s2, tc, seed):
    """Increments (N,) of white rate noise N² plus the generator's discrete GM (trapezoid average)."""
    rng = np.random.default_rng(seed)
    a = math.exp(-tau0 / tc)
    u = rng.standard_normal(n + 1) * math.sqrt(s2 * (1 - a * a))
    b = np.empty(n + 1)
    b[0] = math.sqrt(s2) * rng.standard_normal()
    for k in range(n):
        b[k + 1] = a * b[k] + u[k]
    rate = rng.standard_normal(n) * math.sqrt(n2 / tau0) + 0.5 * (b[:-1] + b[1:]) + 3e-3
    return rate * tau0


def _fit(inc, tau0, **kw):
    m = allan.cluster_sizes(len(inc))
    tau = m * tau0
    av = allan.overlapping_avar(inc, m, tau0)
    edf = allan.edf_white(len(inc), m)
    curve = allan.fit_noise_model(tau, av, edf)
    return allan_ml.fit_ml(inc, tau0, curve, tau, av, edf, **kw), curve


def test_fit_recovers_a_gauss_markov_and_its_structure():
    """600 correlation times (Tc 10 s over 6000 s at 10 Hz): σ within 10 %, Tc within 30 % (about 3
    times the Cramér–Rao bound here: std of ln σ 0.032, of ln Tc 0.091; seeds 11-14 gave σ ratios
    0.96-1.03, Tc 9.7-10.8 s); the white noise is the curve fit's."""
    tau0, n2, s2, tc = 0.1, 1e-6, 1e-6, 10.0
    inc = _simulate(60000, tau0, n2, s2, tc, 11)
    f, curve = _fit(inc, tau0)
    assert f.method == "ml" and f.coef[1] == curve.coef[1]
    assert f.gm_sigma == pytest.approx(math.sqrt(s2), rel=0.10)
    assert f.tc == pytest.approx(tc, rel=0.30)
    assert f.coef[3] == 0.0 and f.gm_resolved
    fim = allan_ml.fisher_information(6000.0, 1.0, n2, 0.0, s2, tc)
    cov = np.linalg.inv(fim)
    assert 0.5 * math.sqrt(cov[0, 0]) < 0.035
    assert math.sqrt(cov[1, 1]) < 0.095


def test_fit_of_white_noise_keeps_no_bias_terms():
    tau0 = 0.01
    inc = np.random.default_rng(2).standard_normal(200000) * 1e-4 * tau0
    f, _ = _fit(inc, tau0)
    assert f.coef[2] == 0.0 and f.coef[3] == 0.0 and not f.gm_resolved
