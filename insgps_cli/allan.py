"""Allan deviation of a static IMU log and the noise model fitted to it (``insgps allan``).

Plain functions over arrays, SI inside (rad/s, m/s²); the command wires them (cli_allan.py).

**Estimator.** The overlapping Allan variance (IEEE Std 952-1997 annex C, IEEE Std 1554-2005) of
the averaged rate over clusters of m samples, from the integral θ_k = Σ_{j<k} Δθ_j of the log's
increments (which are exact averages of the rate over each interval)::

    σ²(m τ0) = Σ_{k=0}^{N−2m} (θ_{k+2m} − 2 θ_{k+m} + θ_k)² / (2 (m τ0)² (N − 2m + 1))

on cluster sizes spaced ``per_decade`` to the decade, up to m = (N−1)/4 (four clusters: beyond
that the estimate has fewer than ~3 degrees of freedom). The mean rate is removed before the sum
(exact: a constant rate has no Allan variance) so that gravity and the Earth rate cost no precision.

**Model fitted** (per axis; the noise processes are independent, so their Allan variances add)::

    σ²(τ) = 3 Q² / τ²  +  N² / τ  +  σ_GM² a(τ / Tc)  +  K² τ / 3

* Q: quantisation noise (slope −1 of the deviation), N: white noise, i.e. the angle / velocity
  random walk (slope −1/2, read at τ = 1 s), K: the rate / acceleration random walk (slope +1/2,
  read at τ = 3 s), as IEEE 952's straight-line model;
* the bias instability as a first-order Gauss–Markov process of steady-state σ_GM and correlation
  time Tc, a(x) = (2/x)[1 − (3 − 4e^(−x) + e^(−2x)) / (2x)]: the process the generator injects and
  the filter carries, whose deviation rises as +1/2, peaks at 0.6174 σ_GM at τ = 1.893 Tc and falls
  as −1/2 (:func:`insgps_cli.datasheet.gm_allan_variance`). Its peak is the data sheets' "bias
  instability" (the floor), which ``insgps datasheet`` turns back into σ_GM = BI / 0.6174,
  Tc = τ_BI / 1.893 (formats/sensors.md). IEEE 952's flicker floor (0.664 B, constant) is not used:
  a constant cannot say where the process stops being correlated, and nothing we simulate or
  filter is flicker noise.

For a given Tc the model is linear in (Q², N², σ_GM², K²) ≥ 0: a non-negative least-squares fit
(scipy.optimize.nnls) of the relative residuals ``(model / measured − 1)·√edf`` (edf from the
white-noise formula of Howe, Allan & Barnes 1981, a weight ∝ the number of independent clusters),
reweighted twice with the model in the denominator (the measured value there favours the points
that fell low); Tc by a grid over [10 τ0, 10 τ_max] (8 to the decade) refined by a bounded scalar search
(deterministic); which terms take part is chosen by an information criterion (fit_noise_model). A GM whose Tc is beyond the longest cluster shows only its +1/2 rise: it is then
indistinguishable from a random walk of PSD 2σ²/Tc (what the filter carries anyway) and the fit
says so (``gm_resolved`` False).

**Maximum likelihood** (``method="ml"``, the default of :func:`allan_analysis`): the curve fit's
quantisation and white noise are kept and its bias terms seed the exact Gaussian likelihood of the
data's bin means (insgps_cli/allan_ml.py), which chooses σ_GM, Tc, K and the structure: the long-τ
points of the curve are few and strongly correlated, which the edf weights above ignore (20 seeds
of the consumer 2 h log: spread of ln σ_GM 0.174 against the curve fit's 0.224 and the Cramér–Rao
bound's 0.156; bench/bench_allan.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .datasheet import gm_allan_variance, gm_peak

#: shortest GM correlation time tried [s] (and at least 10 τ0): a Gauss–Markov faster than this is
#: coloured white noise (a sensor's own low-pass), not a bias the filter could track
TC_MIN = 1.0
#: the information criterion's penalty per parameter, in units of ln(M) · cost per dof: 3, since the
#: overlapping estimates at 10 cluster sizes per decade are far from independent (with 1, a GM of
#: Tc = 0.1 s fitted the residual wiggles of pure white noise on a 900 s tactical log)
PENALTY = 3.0
#: fitted terms, in the order of FitResult.coef
TERMS = ("quantization", "white", "gauss_markov", "random_walk")


def cluster_sizes(n: int, per_decade: int = 10, max_fraction: float = 0.25) -> np.ndarray:
    """Cluster sizes m (samples per cluster), log-spaced ``per_decade`` to the decade from 1 to
    ``max_fraction`` · (n − 1), distinct and increasing."""
    top = max(1, int((n - 1) * max_fraction))
    k = int(math.floor(math.log10(top) * per_decade)) if top > 1 else 0
    m = np.unique(np.round(10.0 ** (np.arange(k + 1) / per_decade)).astype(np.int64))
    return m[m <= top]


def overlapping_avar(inc: np.ndarray, m: np.ndarray, tau0: float) -> np.ndarray:
    """Overlapping Allan variance of the mean rate ``inc / tau0`` over clusters of ``m`` samples.

    ``inc``: (N,) or (N, k) increments over consecutive intervals of length ``tau0`` (angle [rad] or
    velocity [m/s]); returns (len(m),) or (len(m), k) in (unit/s)²."""
    x = np.asarray(inc, dtype=np.float64)
    one = x.ndim == 1
    if one:
        x = x[:, None]
    n = x.shape[0]
    x = x - x.mean(axis=0)               # a constant rate has no Allan variance: keeps θ small
    theta = np.zeros((n + 1, x.shape[1]))
    np.cumsum(x, axis=0, out=theta[1:])
    out = np.empty((len(m), x.shape[1]))
    for i, mi in enumerate(np.asarray(m, dtype=np.int64)):
        if not 1 <= mi <= (n - 1) // 2:
            raise ValueError(f"cluster size {mi} outside [1, {(n - 1) // 2}] for {n} samples")
        d = theta[2 * mi:] - 2.0 * theta[mi:n + 1 - mi] + theta[:n + 1 - 2 * mi]
        out[i] = np.einsum("ij,ij->j", d, d) / (2.0 * (mi * tau0) ** 2 * (n - 2 * mi + 1))
    return out[:, 0] if one else out


def edf_white(n: int, m: np.ndarray) -> np.ndarray:
    """Equivalent degrees of freedom of the overlapping Allan variance for white rate noise
    (Howe, Allan & Barnes 1981): (3(N−1)/2m − 2(N−2)/N) · 4m²/(4m²+5), at least 1."""
    m = np.asarray(m, dtype=float)
    e = (3.0 * (n - 1) / (2.0 * m) - 2.0 * (n - 2) / n) * 4.0 * m ** 2 / (4.0 * m ** 2 + 5.0)
    return np.maximum(e, 1.0)


#: a(x) = -sum_{k>=3} s_k x^(k-2), s_k = (4 (-1)^(k+1) + (-2)^k) / k! the Taylor coefficients of
#: 3 - 4 e^(-x) + e^(-2x): used below x = 0.1, where the closed form loses digits to cancellation
_GM_SERIES = np.array([-(4.0 * (-1) ** (k + 1) + (-2.0) ** k) / math.factorial(k) for k in range(3, 17)])


def _gm_basis(tau, tc):
    """a(τ/Tc): the Allan variance of a unit-σ Gauss–Markov process of correlation time Tc."""
    x = np.asarray(tau, dtype=float) / tc
    small = x < 0.1
    xs = np.where(small, 1.0, x)
    a = (2.0 / xs) * (1.0 - (3.0 - 4.0 * np.exp(-xs) + np.exp(-2.0 * xs)) / (2.0 * xs))
    xl = np.where(small, x, 0.0)
    ser = np.polynomial.polynomial.polyval(xl, np.concatenate([[0.0], _GM_SERIES]))
    return np.where(small, ser, a)


def model_avar(tau, coef, tc):
    """The fitted model's Allan variance at ``tau`` for coef = (Q², N², σ_GM², K²) and Tc."""
    tau = np.asarray(tau, dtype=float)
    q2, n2, s2, k2 = coef
    gm = s2 * _gm_basis(tau, tc) if s2 > 0 and math.isfinite(tc) else 0.0
    return 3.0 * q2 / tau ** 2 + n2 / tau + gm + k2 * tau / 3.0


def _design(tau, tc):
    cols = [3.0 / tau ** 2, 1.0 / tau, _gm_basis(tau, tc) if math.isfinite(tc) else np.zeros_like(tau), tau / 3.0]
    return np.column_stack(cols)


def _nnls_fit(tau, avar, w, tc, iters=3, use=(True, True, True, True)):
    """(coef, cost) of the relative-residual NNLS fit for one Tc (IRLS with the model's value);
    ``use``: which of TERMS take part (the others stay 0)."""
    from scipy.optimize import nnls

    a = _design(tau, tc) * np.asarray(use, dtype=float)
    den = avar.copy()
    coef = np.zeros(4)
    for _ in range(iters):
        aw = a * (w / den)[:, None]
        scale = np.maximum(np.abs(aw).max(axis=0), 1e-300)
        c, _ = nnls(aw / scale, w, maxiter=200)
        coef = c / scale
        mod = a @ coef
        if not np.all(mod > 0):
            break
        den = mod
    mod = a @ coef
    r = (mod / avar - 1.0) * w if np.all(mod > 0) else w
    return coef, float(r @ r)


@dataclass(frozen=True)
class FitResult:
    """One axis's fitted model, SI: ``coef`` = (Q² [u²], N² [u²/s], σ_GM² [u²/s²], K² [u²/s³]) with
    u = rad (gyro) or m/s (accel) so that σ²(τ) is in (u/s)²; ``tc`` [s] (inf: no GM term)."""

    coef: tuple
    tc: float
    cost: float
    tau_max: float
    method: str = "allan"           # "allan": the curve fit; "ml": insgps_cli/allan_ml.py

    @property
    def quantization(self) -> float:        # Q [u]
        return math.sqrt(self.coef[0])

    @property
    def white(self) -> float:               # N [u/√s]: the deviation of the −1/2 line at τ = 1 s
        return math.sqrt(self.coef[1])

    @property
    def gm_sigma(self) -> float:            # σ_GM [u/s]
        return math.sqrt(self.coef[2])

    @property
    def random_walk(self) -> float:         # K [u/s/√s]: the +1/2 line at τ = 3 s
        return math.sqrt(self.coef[3])

    @property
    def gm_resolved(self) -> bool:
        """True when the GM's peak (τ = 1.893 Tc) lies inside the measured curve."""
        return self.coef[2] > 0 and gm_peak()[0] * self.tc <= self.tau_max

    @property
    def bias_instability(self) -> float:    # the GM's Allan deviation peak, 0.6174 σ_GM [u/s]
        return gm_peak()[1] * self.gm_sigma

    @property
    def bias_instability_tau(self) -> float:  # where it peaks [s]
        return gm_peak()[0] * self.tc

    def avar(self, tau):
        return model_avar(tau, self.coef, self.tc)


def _fit_terms(tau, avar, w, use, tc_grid_per_decade, tc_min):
    """((coef, cost), Tc) of the best fit with the terms ``use``, Tc over a grid from ``tc_min`` to
    10 τ_max then refined."""
    from scipy.optimize import minimize_scalar

    lo, hi = math.log10(tc_min), math.log10(10.0 * tau[-1])
    grid = np.logspace(lo, hi, max(2, int(round((hi - lo) * tc_grid_per_decade)) + 1))
    best = (_nnls_fit(tau, avar, w, math.inf, use=use), math.inf)
    if use[2]:
        for tc in grid:
            fit = _nnls_fit(tau, avar, w, tc, use=use)
            if fit[1] < best[0][1] and fit[0][2] > 0:
                best = (fit, tc)
    if math.isfinite(best[1]):
        i = int(np.argmin(np.abs(grid - best[1])))
        a, b = math.log10(grid[max(i - 1, 0)]), math.log10(grid[min(i + 1, len(grid) - 1)])
        r = minimize_scalar(lambda lt: _nnls_fit(tau, avar, w, 10.0 ** lt, use=use)[1], bounds=(a, b),
                            method="bounded", options={"xatol": 1e-4})
        tc = 10.0 ** float(r.x)
        fit = _nnls_fit(tau, avar, w, tc, use=use)
        if fit[1] <= best[0][1] and fit[0][2] > 0:
            best = (fit, tc)
    return best


def fit_noise_model(tau, avar, edf, tc_grid_per_decade=8, use=(True, True, True, True), tc_min=None) -> FitResult:
    """Fit the model of the module docstring to one axis's Allan variance (see there).

    The Gauss–Markov and random-walk terms are model choices: each candidate (with or without
    each) is scored by its cost plus ln(M) times the cost per degree of freedom of the fullest model
    per parameter (GM: σ and Tc; random walk: K; M points): the Bayesian information criterion with
    the residuals' own scale, so that a term is kept only when the curve asks for it. Without this,
    a GM whose correlation time is near the longest cluster trades its σ for a spurious random walk
    (measured over 8 seeds of the consumer preset's 2 h static log, no random walk injected: 81 %
    of the GM σ within 30 % with K always free, 96 % with this rule). ``tc_min``: shortest Tc
    tried (default 10 τ[0]: a shorter one is coloured white noise, e.g. a sensor's own low-pass)."""
    tau = np.asarray(tau, dtype=float)
    avar = np.asarray(avar, dtype=float)
    ok = np.isfinite(avar) & (avar > 0)
    tau, avar, w = tau[ok], avar[ok], np.sqrt(np.asarray(edf, dtype=float)[ok])
    if len(tau) < 6:
        raise ValueError("fewer than 6 usable points on the Allan curve")
    use = tuple(bool(u) for u in use)
    tc_min = max(TC_MIN, 10.0 * tau[0]) if tc_min is None else tc_min
    cands = []
    for gm in ((True, False) if use[2] else (False,)):
        for rw in ((True, False) if use[3] else (False,)):
            u = (use[0], use[1], gm, rw)
            (coef, cost), tc = _fit_terms(tau, avar, w, u, tc_grid_per_decade, tc_min)
            if coef[2] <= 0:
                gm = False
            cands.append((cost, 2 * gm + rw, coef, tc if gm else math.inf))
    full = min(c[0] for c in cands if c[1] == max(x[1] for x in cands))
    npar = sum(use[:2]) + 2 * use[2] + use[3]
    scale = max(full / max(len(tau) - npar, 1), 1.0)
    pen = PENALTY * math.log(len(tau)) * scale
    cost, _, coef, tc = min(cands, key=lambda c: (c[0] + pen * c[1], c[1]))
    return FitResult(coef=tuple(float(c) for c in coef), tc=float(tc), cost=cost, tau_max=float(tau[-1]))


@dataclass(frozen=True)
class AllanResult:
    """The curves and fits of one log: ``tau`` (M,) [s]; ``gyro_adev`` [rad/s], ``accel_adev``
    [m/s²] (M, 3); ``edf`` (M,); ``gyro_fit``, ``accel_fit``: a FitResult per axis (x, y, z);
    ``duration`` [s], ``n`` samples, ``tau0`` [s]."""

    tau: np.ndarray
    gyro_adev: np.ndarray
    accel_adev: np.ndarray
    edf: np.ndarray
    gyro_fit: tuple
    accel_fit: tuple
    duration: float
    n: int
    tau0: float
    gyro_curve_fit: tuple = None    # the Allan-curve fits (the same as gyro_fit / accel_fit with method "curve")
    accel_curve_fit: tuple = None
    method: str = "ml"


#: the fits allan_analysis can report
METHODS = ("ml", "curve")


def allan_analysis(dtheta: np.ndarray, dv: np.ndarray, tau0: float, per_decade: int = 10,
                   method: str = "ml") -> AllanResult:
    """Allan deviation of uniformly spaced gyro and accelerometer increments (N, 3) and the noise
    model fitted to each axis: ``method`` "curve" the fit of the Allan curve (fit_noise_model), "ml"
    (default) that fit refined by the exact likelihood of the data (insgps_cli/allan_ml.py: the
    curve's quantisation and white noise kept, the bias terms and their structure by maximum
    likelihood). Measured on generated 2 h consumer logs (bench/bench_allan.py, 20 seeds): see
    allan_ml's docstring."""
    if method not in METHODS:
        raise ValueError(f"unknown fit method {method!r} (one of {', '.join(METHODS)})")
    n = len(dtheta)
    if n < 64:
        raise ValueError(f"{n} samples are too few for an Allan deviation (need at least 64)")
    m = cluster_sizes(n, per_decade)
    tau = m * tau0
    av_g = overlapping_avar(dtheta, m, tau0)
    av_a = overlapping_avar(dv, m, tau0)
    edf = edf_white(n, m)
    gc = tuple(fit_noise_model(tau, av_g[:, i], edf) for i in range(3))
    ac = tuple(fit_noise_model(tau, av_a[:, i], edf) for i in range(3))
    gf, af = gc, ac
    if method == "ml":
        from .allan_ml import fit_ml

        gf = tuple(fit_ml(dtheta[:, i], tau0, gc[i], tau, av_g[:, i], edf) for i in range(3))
        af = tuple(fit_ml(dv[:, i], tau0, ac[i], tau, av_a[:, i], edf) for i in range(3))
    return AllanResult(tau=tau, gyro_adev=np.sqrt(av_g), accel_adev=np.sqrt(av_a), edf=edf, gyro_fit=gf,
                       accel_fit=af, duration=n * tau0, n=n, tau0=tau0, gyro_curve_fit=gc, accel_curve_fit=ac,
                       method=method)


def uniform_increments(t: np.ndarray, dtheta: np.ndarray, dv: np.ndarray):
    """(dtheta, dv, tau0, gaps) on a uniform grid at the median step: the integrals θ(t), v(t) of the
    increments interpolated linearly at the grid's edges (exact for jitter-free data; a gap becomes
    its mean rate). ``gaps``: (count, largest [s]) of steps longer than 1.5 median steps."""
    t = np.asarray(t, dtype=float)
    dt = np.diff(t)
    tau0 = float(np.median(dt))
    big = dt > 1.5 * tau0
    gaps = (int(big.sum()), float(dt[big].max()) if big.any() else 0.0)
    if not gaps[0] and float(np.ptp(dt)) <= 1e-6 * tau0:
        return dtheta, dv, tau0, gaps
    edges = np.concatenate([[t[0] - tau0], t])   # row k covers (t[k-1], t[k]]
    n = int(math.floor((edges[-1] - edges[0]) / tau0 + 1e-9))
    grid = edges[0] + np.arange(n + 1) * tau0
    out = []
    step = np.diff(edges)[:, None]
    for inc in (dtheta, dv):
        rate = inc.sum(axis=0) / (edges[-1] - edges[0])      # the mean rate, removed and put back exactly
        cum = np.vstack([np.zeros((1, 3)), np.cumsum(inc - rate * step, axis=0)])
        c = np.column_stack([np.interp(grid, edges, cum[:, i]) for i in range(3)])
        out.append(np.diff(c, axis=0) + rate * tau0)
    return out[0], out[1], tau0, gaps


def motion_check(t, gyro, accel, window=1.0) -> tuple[float, float]:
    """(largest deviation of the ``window``-s averaged rate vector from its median [rad/s], same for
    the specific force [m/s²]): large values mean the log is not static (a sensor at rest sees a
    constant rate and force, whatever its biases)."""
    n = len(t)
    tau0 = float(np.median(np.diff(t))) if n > 1 else 1.0
    k = max(1, int(round(window / tau0)))
    nb = n // k
    if nb < 2:
        return 0.0, 0.0
    g = gyro[:nb * k].reshape(nb, k, 3).mean(axis=1)
    a = accel[:nb * k].reshape(nb, k, 3).mean(axis=1)
    dg = np.linalg.norm(g - np.median(g, axis=0), axis=1)
    da = np.linalg.norm(a - np.median(a, axis=0), axis=1)
    return float(dg.max()), float(da.max())


def gps_motion(gps, t0, t1) -> float:
    """Largest GNSS speed [m/s] (or, without velocity, the horizontal spread of the fixes [m] over
    the span divided by its length) between ``t0`` and ``t1``; 0 without fixes."""
    if gps is None or not len(gps.t):
        return 0.0
    sel = (gps.t >= t0) & (gps.t <= t1)
    if not sel.any():
        return 0.0
    if gps.vel is not None:
        v = np.linalg.norm(gps.vel[sel], axis=1)
        v = v[np.isfinite(v)]
        if len(v):
            return float(np.median(v)) if len(v) < 5 else float(np.percentile(v, 90))
    from .earth import radii

    rm, rn = radii(float(np.median(gps.lat[sel])))
    dn = (gps.lat[sel] - np.median(gps.lat[sel])) * rm
    de = (gps.lon[sel] - np.median(gps.lon[sel])) * rn * math.cos(float(np.median(gps.lat[sel])))
    return float(np.hypot(dn, de).max() / max(t1 - t0, 1.0))


# --- datasheet units ----------------------------------------------------------------------------
DEG_H = math.pi / 180.0 / 3600.0           # rad/s per deg/h
MG = 9.80665e-3                            # m/s² per mg


def sheet_values(res: AllanResult) -> dict:
    """The fitted values per axis in data sheet units (the keys of insgps_cli.datasheet.SHEET_KEYS):
    {"gyro": {arw [deg/√h], bias_instability [deg/h] (the GM's Allan peak), bias_instability_tau [s],
    rrw [deg/h/√h]}, "accel": {vrw [m/s/√h], bias_instability [mg], bias_instability_tau [s],
    bias_random_walk [m/s/h/√h]}}; an axis without a GM term gives bias_instability 0 (its τ is then
    the default Tc's, never used)."""
    xp, _ = gm_peak()

    def per(fits, wn_unit, bi_unit, rw_unit):
        wn = [f.white / wn_unit for f in fits]
        bi = [f.bias_instability / bi_unit for f in fits]
        bt = [f.bias_instability_tau if math.isfinite(f.tc) else 3600.0 * xp for f in fits]
        rw = [f.random_walk / rw_unit for f in fits]
        return wn, bi, bt, rw

    wn, bi, bt, rw = per(res.gyro_fit, math.pi / 180.0 / 60.0, DEG_H, DEG_H / 60.0)
    gyro = {"arw": wn, "bias_instability": bi, "bias_instability_tau": bt, "rrw": rw}
    wn, bi, bt, rw = per(res.accel_fit, 1.0 / 60.0, MG, 1.0 / 3600.0 / 60.0)
    accel = {"vrw": wn, "bias_instability": bi, "bias_instability_tau": bt, "bias_random_walk": rw}
    return {"gyro": gyro, "accel": accel}



# --- a log -> the analysis, the tuning, the table -------------------------------------------------
#: a log is taken as static when its 1-s averaged rate vector stays within this of its median [rad/s]
#: (1 deg/s), its 1-s averaged specific force within this [m/s²], and its GNSS speed below this [m/s]
STATIC_GYRO_RANGE = math.radians(1.0)
STATIC_ACCEL_DEV = 0.5
STATIC_GNSS_SPEED = 0.5


def analyse_log(log, start=None, end=None, allow_motion=False, per_decade=10, method="ml"):
    """(AllanResult, notes) of ``log``'s IMU between ``start`` and ``end`` [s, log time]. Raises
    LogError when the span is too short, not uniformly sampled enough or not static."""
    from .errors import LogError

    t = np.asarray(log.imu.t, dtype=float)
    dth, dv = log.imu.increments()
    sel = np.ones(len(t), dtype=bool)
    if start is not None:
        sel &= t >= start
    if end is not None:
        sel &= t <= end
    t, dth, dv = t[sel], dth[sel], dv[sel]
    gyro, accel = log.imu.gyro[sel], log.imu.accel[sel]
    if len(t) < 64:
        raise LogError(log.name, "imu", f"{len(t)} IMU samples in the chosen span: an Allan deviation needs at "
                       "least 64 (and hours for the bias instability)")
    notes = []
    gr, ad = motion_check(t, gyro, accel)
    sp = gps_motion(log.gps, t[0], t[-1])
    if (gr > STATIC_GYRO_RANGE or ad > STATIC_ACCEL_DEV or sp > STATIC_GNSS_SPEED) and not allow_motion:
        raise LogError(log.name, "imu", f"not static: the 1-s mean rate moves {math.degrees(gr):.3g} deg/s and the "
                       f"specific force {ad:.3g} m/s^2 from their medians, the GNSS speed reaches {sp:.3g} m/s (limits "
                       f"{math.degrees(STATIC_GYRO_RANGE):g} deg/s, {STATIC_ACCEL_DEV:g} m/s^2, {STATIC_GNSS_SPEED:g} m/s); "
                       "choose a static span with --start/--end (or --allow-motion)")
    dth, dv, tau0, gaps = uniform_increments(t, dth, dv)
    if gaps[0]:
        notes.append(f"{gaps[0]} gaps in the IMU time axis (largest {gaps[1]:.3g} s): the integrals were resampled "
                     f"at the median step {tau0:.6g} s, each gap's increment spread over it")
    res = allan_analysis(dth, dv, tau0, per_decade, method)
    for sensor, fits in (("gyro", res.gyro_fit), ("accel", res.accel_fit)):
        unres = [a for a, f in zip("xyz", fits) if f.coef[2] > 0 and not f.gm_resolved]
        if unres:
            notes.append(f"{sensor} {', '.join(unres)}: the Gauss-Markov peak (1.893 Tc) is beyond the longest cluster "
                         f"({res.tau[-1]:.4g} s): its sigma and Tc are not separable, only 2 sigma^2/Tc (the random "
                         "walk the filter carries) is; a longer log gives the bias instability")
    return res, notes


def allan_tuning(res: AllanResult) -> dict:
    """The filter's [imu] keys from the fit, through ``insgps datasheet``'s conversion (the GM's
    Allan peak -> σ = BI / 0.6174, Tc = τ / 1.893 -> a bias random walk of PSD 2σ²/Tc). The turn-on
    bias keys are left out: a single static log says nothing about the run-to-run bias, so the
    preset's (or the user's) values stay."""
    from .datasheet import datasheet_tuning

    tab, _ = datasheet_tuning(sheet_values(res))
    imu = {k: v for k, v in tab["imu"].items() if not k.endswith("turn_on_bias")}
    return {"imu": imu}


def _f(v, p=4):
    return f"{v:.{p}g}"


def table_rows(res: AllanResult) -> list[list[str]]:
    """Header + one row per sensor axis, data sheet units (a quantisation below 1 % of the white
    noise's variance at the sampling interval is shown as -)."""
    sv = sheet_values(res)
    rows = [["sensor", "axis", "white noise", "bias instability (peak)", "at tau [s]", "GM sigma", "GM Tc [s]",
             "random walk", "quantization"]]
    units = {"gyro": ("deg/sqrt(h)", "deg/h", "deg/h/sqrt(h)", "urad"),
             "accel": ("m/s/sqrt(h)", "mg", "m/s/h/sqrt(h)", "mm/s")}
    _, ratio = gm_peak()
    for sensor, fits in (("gyro", res.gyro_fit), ("accel", res.accel_fit)):
        s = sv[sensor]
        wn = s["arw" if sensor == "gyro" else "vrw"]
        rw = s["rrw" if sensor == "gyro" else "bias_random_walk"]
        u = units[sensor]
        for i, f in enumerate(fits):
            bi = s["bias_instability"][i]
            has = f.coef[2] > 0
            rows.append([sensor, "xyz"[i], f"{_f(wn[i])} {u[0]}",
                         (f"{_f(bi)} {u[1]}" + ("" if f.gm_resolved else " (beyond the log)")) if has else "-",
                         _f(f.bias_instability_tau) if has else "-", f"{_f(bi / ratio)} {u[1]}" if has else "-",
                         _f(f.tc) if has else "-", f"{_f(rw[i])} {u[2]}" if rw[i] > 0 else "-",
                         f"{_f(f.quantization * 1e6 if sensor == 'gyro' else f.quantization * 1e3)} {u[3]}"
                         if 3.0 * f.coef[0] / res.tau0 ** 2 >= 0.01 * f.coef[1] / res.tau0 else "-"])
    return rows


def render_text(rows) -> str:
    w = [max(len(r[j]) for r in rows) for j in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w[j]) for j, c in enumerate(r)).rstrip() for r in rows) + "\n"


def render_markdown(rows) -> str:
    out = ["| " + " | ".join(rows[0]) + " |", "|" + "---|" * len(rows[0])]
    out += ["| " + " | ".join(r) + " |" for r in rows[1:]]
    return "\n".join(out) + "\n"
