"""Maximum-likelihood fit of the Allan noise model to an IMU axis's samples, and its Fisher information.

The Allan-curve fit (insgps_cli/allan.py) weights the overlapping estimates as if they were
independent; at long τ they are not, and the few independent clusters there decide the bias
instability. This module fits the same model (white noise N², quantisation Q², a first-order
Gauss–Markov σ², Tc, a random walk K²) by the exact Gaussian likelihood of the data themselves:

* the increments are averaged over bins of T = m τ0 (at most ``MAX_BINS`` bins; the information about
  the bias terms lies at periods far longer than T) and the bin means z_j are a linear Gaussian
  state-space model, exactly (continuous GM and random walk integrated over each bin)::

      state   c (the constant: turn-on bias, Earth rate, gravity; diffuse prior),
              g (GM at the bin's end), w (random walk at the bin's end),
              A (the mean of g + w over the bin just ended), e1, e0 (angle quantisation at the bin's
              ends)
      g' = r g + u1, w' = w + v1, A' = c_g g + w + u2 + v2, with r = e^(−x), x = T/Tc,
      c_g = (1 − r)/x, var u1 = σ²(1 − r²), cov(u1, u2) = c_g σ² (1 − r),
      var u2 = σ² 2(x − 1 + r)/x² − c_g² σ², var v1 = K² T, cov(v1, v2) = K² T/2, var v2 = K² T/3
      z_j = c + A + (e1 − e0)/T + white of variance N²/T

  and −2 ln L is one Kalman filter pass (_allan_kernel.kalman_neg2ll);
* N² and Q² are held at the Allan-curve fit's values (the curve at τ ≪ T measures them to ~0.3 %
  from every sample; the bin means carry little about them), and (σ², Tc, K²) maximise the
  likelihood (L-BFGS-B in the log-parameters), each structure (with or without the GM, with or
  without the random walk) from the curve fit's start and a grid of Tc, the structure chosen by the
  information criterion −2 ln L + 2k (Akaike's; k = 2 for the GM, 1 for the random walk; see PENALTY).

:func:`fisher_information` gives ½ tr(Σ⁻¹ ∂_iΣ Σ⁻¹ ∂_jΣ) of the stationary part's exact
covariance Σ of n bin means (the Cramér–Rao bound of any unbiased estimator from such data): the
statistical limit the bench compares the fits with.
"""

from __future__ import annotations

import math

import numpy as np

#: most bins in the likelihood (sets T = ceil(n / MAX_BINS) τ0): the Fisher information of σ² and Tc
#: of the 2 h consumer / tactical logs is the same with 2 s and 4 s bins (bench/bench_allan.py)
MAX_BINS = 4096
#: the structure criterion's cost per parameter in −2 ln L: Akaike's 2. BIC's ln n (n = bins, 8.3 at
#: 4096) counts every bin as independent evidence, but the GM and random-walk terms are carried by
#: the ~duration/Tc independent stretches of the log, not by the bins: on a consumer 2 h log (GM
#: 10 deg/h, Tc 300 s) the true GM beat the best random walk by only 7 in −2 ln L, so BIC chose the walk
PENALTY = 2.0
#: Tc starts of each GM candidate: log-spaced over [tc_min, 10 τ_max]
TC_STARTS = 7


def bin_means(inc: np.ndarray, tau0: float, max_bins: int = MAX_BINS):
    """(z (n_bins,), T): the mean rate over consecutive bins of m = ceil(N / max_bins) samples of the
    increments ``inc`` (N,), the log's mean removed (the remainder past the last whole bin dropped)."""
    x = np.asarray(inc, dtype=float)
    m = max(1, -(-len(x) // max_bins))
    nb = len(x) // m
    z = x[:nb * m].reshape(nb, m).sum(axis=1) / (m * tau0)
    return z - z.mean(), m * tau0


def state_space(t_bin, n2, q2, s2, tc, k2, kappa):
    """(F, Qd, H, r, x0, P0) of the bin-mean model of the module docstring (the states of absent
    terms left out); ``kappa``: the diffuse prior variance of the constant."""
    gm = s2 > 0 and math.isfinite(tc)
    rw = k2 > 0
    qu = q2 > 0
    names = ["c"] + (["g"] if gm else []) + (["w"] if rw else []) + ["A"] + (["e1", "e0"] if qu else [])
    ix = {k: i for i, k in enumerate(names)}
    d = len(names)
    f = np.zeros((d, d))
    qd = np.zeros((d, d))
    h = np.zeros(d)
    p0 = np.zeros((d, d))
    f[0, 0] = 1.0
    p0[0, 0] = kappa
    h[0] = 1.0
    a = ix["A"]
    h[a] = 1.0
    if gm:
        g = ix["g"]
        x = t_bin / tc
        r = math.exp(-x)
        cg = -math.expm1(-x) / x
        gam0 = s2 * 2.0 * (x + math.expm1(-x)) / (x * x)
        f[g, g] = r
        f[a, g] = cg
        qd[g, g] = -s2 * math.expm1(-2.0 * x)
        qd[g, a] = qd[a, g] = cg * s2 * (-math.expm1(-x))
        qd[a, a] += max(gam0 - cg * cg * s2, 0.0)
        p0[g, g] = s2
    if rw:
        w = ix["w"]
        f[w, w] = 1.0
        f[a, w] = 1.0
        qd[w, w] = k2 * t_bin
        qd[w, a] = qd[a, w] = k2 * t_bin / 2.0
        qd[a, a] += k2 * t_bin / 3.0
    if qu:
        e1, e0 = ix["e1"], ix["e0"]
        f[e0, e1] = 1.0
        qd[e1, e1] = q2
        p0[e1, e1] = q2
        h[e1] = 1.0 / t_bin
        h[e0] = -1.0 / t_bin
    return f, qd, h, n2 / t_bin, np.zeros(d), p0


def neg2ll(z, t_bin, n2, q2, s2, tc, k2) -> float:
    """−2 ln L (+ a constant that depends only on the data) of the bin means ``z`` under the model."""
    from ._allan_kernel import kalman_neg2ll

    kappa = 1e6 * max(float(np.mean(z * z)), 1e-300)
    f, qd, h, r, x0, p0 = state_space(t_bin, n2, q2, s2, tc, k2, kappa)
    d = len(h)
    return float(kalman_neg2ll(np.ascontiguousarray(z), f, qd, h, float(r), x0, p0, np.zeros((3, d, d)))) \
        - math.log(kappa)


def _fit_structure(z, t_bin, n2, q2, gm, rw, starts, bounds):
    """(−2 ln L, s2, tc, k2) maximising the likelihood for one structure from the best of ``starts``
    (a list of (s2, tc, k2))."""
    from scipy.optimize import minimize

    def unpack(p):
        i = 0
        s2, tc, k2 = 0.0, math.inf, 0.0
        if gm:
            s2, tc = math.exp(p[0]), math.exp(p[1])
            i = 2
        if rw:
            k2 = math.exp(p[i])
        return s2, tc, k2

    def obj(p):
        v = neg2ll(z, t_bin, n2, q2, *unpack(p))
        return v if math.isfinite(v) else 1e300

    if not gm and not rw:
        return obj(np.zeros(0)), 0.0, math.inf, 0.0
    vecs = []
    for s2, tc, k2 in starts:
        p = ([math.log(s2), math.log(tc)] if gm else []) + ([math.log(k2)] if rw else [])
        p = [min(max(v, lo), hi) for v, (lo, hi) in zip(p, bounds(gm, rw))]
        vecs.append(np.array(p))
    vals = [obj(p) for p in vecs]
    best = None
    for k in np.argsort(vals)[:1]:
        r = minimize(obj, vecs[k], method="L-BFGS-B", bounds=bounds(gm, rw),
                     options={"maxiter": 200, "ftol": 1e-12, "gtol": 1e-6})
        cand = (float(r.fun), *unpack(r.x))
        if best is None or cand[0] < best[0]:
            best = cand
    return best


def fit_ml(inc, tau0, curve_fit, tau_curve, avar_curve, edf, use=(True, True, True, True), tc_min=None,
           max_bins: int = MAX_BINS, structures=None):
    """The maximum-likelihood FitResult of one axis (module docstring): ``inc`` (N,) increments,
    ``curve_fit`` the Allan-curve FitResult (its N², Q² are kept and it seeds the search),
    ``tau_curve``, ``avar_curve``, ``edf`` the measured curve (seeding the other structures); ``use``
    as fit_noise_model's; ``structures``: the (GM, random walk) pairs to choose from (default every
    one ``use`` allows; [(True, False)] is the fit told a GM and no walk). ``cost`` is the chosen
    structure's −2 ln L, ``method`` "ml"."""
    from .allan import TC_MIN, FitResult, _fit_terms, _nnls_fit

    z, t_bin = bin_means(inc, tau0, max_bins)
    n = len(z)
    q2, n2 = curve_fit.coef[0], curve_fit.coef[1]
    tau = np.asarray(tau_curve, float)
    avar = np.asarray(avar_curve, float)
    ok = np.isfinite(avar) & (avar > 0)
    tau, avar, w = tau[ok], avar[ok], np.sqrt(np.asarray(edf, float)[ok])
    tc_min = max(TC_MIN, 10.0 * tau[0]) if tc_min is None else tc_min
    duration = len(inc) * tau0
    ref = max(float(np.max(avar)), 1e-300)
    lref = math.log(ref)

    def bounds(gm, rw):
        b = []
        if gm:
            b += [(lref - 12 * math.log(10), lref + 6 * math.log(10)), (math.log(tc_min), math.log(100.0 * duration))]
        if rw:
            b += [(lref - math.log(duration) - 12 * math.log(10), lref + 6 * math.log(10))]
        return b

    cands = []
    grid = np.logspace(math.log10(tc_min), math.log10(10.0 * tau[-1]), TC_STARTS)
    if structures is None:
        structures = [(gm, rw) for gm in ((True, False) if use[2] else (False,))
                      for rw in ((True, False) if use[3] else (False,))]
    for gm, rw in structures:
        u = (use[0], use[1], gm, rw)
        (coef, _), tc = _fit_terms(tau, avar, w, u, 8, tc_min)
        starts = []
        k2_0 = coef[3] if coef[3] > 0 else ref / max(tau[-1], 1.0)
        if gm:
            s2_0 = coef[2] if coef[2] > 0 else ref
            if math.isfinite(tc) and coef[2] > 0:
                starts.append((s2_0, tc, k2_0))
            for tcg in grid:       # σ² (and K²) of the curve's fit at that Tc
                c = _nnls_fit(tau, avar, w, float(tcg), use=u)[0]
                starts.append((c[2] if c[2] > 0 else s2_0, float(tcg), c[3] if c[3] > 0 else k2_0))
        else:
            starts.append((0.0, math.inf, k2_0))
        val, s2, tcf, k2 = _fit_structure(z, t_bin, n2, q2, gm, rw, starts, bounds)
        k = 2 * gm + rw
        cands.append((val + PENALTY * k, k, val, s2, tcf, k2))
    _, k, val, s2, tc, k2 = min(cands, key=lambda c: (c[0], c[1]))
    return FitResult(coef=(float(q2), float(n2), float(s2), float(k2)), tc=float(tc), cost=float(val),
                     tau_max=float(tau[-1]), method="ml")


# --- the statistical limit ----------------------------------------------------------------------------
def binned_autocov(t_bin, n, n2, q2, s2, tc):
    """Autocovariance γ_l, l = 0..n−1, of the bin means (bins of ``t_bin``) of white noise N²,
    quantisation Q² and a GM (σ², Tc): the stationary part of the model."""
    g = np.zeros(n)
    g[0] = n2 / t_bin + 2.0 * q2 / t_bin ** 2
    if n > 1:
        g[1] -= q2 / t_bin ** 2
    if s2 > 0 and math.isfinite(tc):
        x = t_bin / tc
        cg = -math.expm1(-x) / x
        g[0] += s2 * 2.0 * (x + math.expm1(-x)) / (x * x)
        g[1:] += s2 * cg * cg * np.exp(-x * np.arange(n - 1))
    return g


def fisher_information(duration, t_bin, n2, q2, s2, tc, params=("s2", "tc"), rel_step=1e-4, level_var=math.inf):
    """Fisher information matrix of the log-parameters ``params`` (of "n2", "q2", "s2", "tc") from
    the bin means of ``duration`` s of data: ½ tr(Σ'⁻¹ ∂_iΣ Σ'⁻¹ ∂_jΣ) with Σ the exact Toeplitz
    covariance (binned_autocov), ∂ by central differences in the log-parameter, and Σ' = Σ + v 1 1ᵀ:
    the data also carry a random constant of variance v = ``level_var`` (a turn-on bias: the data's
    own offset, which takes the level of a slow GM with it); v = inf (default) is the constant
    unknown (the information of the data's contrasts, restricted likelihood); v = 0 a known zero
    mean. Σ'⁻¹ by Sherman–Morrison on Σ's Cholesky factor."""
    from scipy.linalg import cho_factor, cho_solve, toeplitz

    n = int(round(duration / t_bin))
    base = {"n2": n2, "q2": q2, "s2": s2, "tc": tc}
    cf = cho_factor(toeplitz(binned_autocov(t_bin, n, n2, q2, s2, tc)), lower=True)
    u = cho_solve(cf, np.ones(n))                       # Σ⁻¹ 1
    den = (1.0 / level_var if level_var > 0 else math.inf) + float(np.sum(u))
    ws = []
    for p in params:
        up, dn = dict(base), dict(base)
        up[p] = base[p] * math.exp(rel_step)
        dn[p] = base[p] * math.exp(-rel_step)
        dg = (binned_autocov(t_bin, n, **up) - binned_autocov(t_bin, n, **dn)) / (2.0 * rel_step)
        w = cho_solve(cf, toeplitz(dg))                 # Σ⁻¹ ∂Σ
        if math.isfinite(den):
            w = w - np.outer(u, (np.ones(n) @ w)) / den     # Σ'⁻¹ ∂Σ = Σ⁻¹∂Σ − Σ⁻¹1 (1ᵀΣ⁻¹∂Σ) / (1/v + 1ᵀΣ⁻¹1)
        ws.append(w)
    k = len(params)
    fim = np.empty((k, k))
    for i in range(k):
        for j in range(i, k):
            fim[i, j] = fim[j, i] = 0.5 * float(np.sum(ws[i] * ws[j].T))
    return fim
