"""Process and measurement noise from the log itself (``insgps tune LOG -o tuned.toml``).

Two stages, both deterministic:

1. **White noise (ARW, VRW) from the IMU samples.** The overlapping Hadamard variance of the gyro and
   accelerometer increments at the shortest clusters (m = 1, 2, 4, 8 samples: τ of a few hundredths of
   a second, where the vehicle's motion is smooth): the third difference of the integral
   θ_{k+3m} − 3θ_{k+2m} + 3θ_{k+m} − θ_k removes the rate and its first derivative, i.e. the
   motion to second order, and for white rate noise of PSD q its variance is 6 q (mτ0) exactly
   (HVAR(τ) = q/τ, as the Allan variance), taken robustly as median(d²)/0.4549 (the median of χ²₁),
   so that a step of the rate does not count. q = the median over the four cluster sizes of HVAR(τ)·τ.
   The innovations cannot measure this part: with fixes once a second the IMU's white noise adds
   ~1e-3 of the GNSS variance to the innovation variance.

2. **The rest by maximising the innovation log-likelihood** of the closed-loop EKF over the fixes,
   ln L = −½ Σ_k [ν_kᵀ S_k⁻¹ ν_k + ln det S_k + m_k ln 2π], as a function of multiplicative scales
   (log-parameters θ) of: the white noise of stage 1 (gyro, accelerometer), the bias random walks
   (gyro, accelerometer: the bias instability carried as a random walk, as the physical preset and
   ``insgps datasheet`` do), and the GNSS position and velocity sigmas (the receiver's floors
   ``gps.min_sigma_*`` when the fixes carry a varying covariance; ``gps.sigma_*`` in place of a
   constant one, as a simulator's, with ``use_receiver_covariance = false``, or without one). Each evaluation is
   one run of the filter. ln det S_k is taken as Σ ln S_ii (the Hadamard bound; the stored
   innovation keeps S's diagonal, and with R dominating S its correlations are small), and the
   NIS of a fix is capped at the 99.99 % χ² point of its dof (an outlier then costs a constant, not
   the tuning). Each scale has a log-normal prior around its start (σ = ln 1.25 for the white
   noise, which stage 1 measured to ~1 %, ln 10 for the others): the maximised function is the
   posterior (MAP), so a scale the innovations cannot see stays where the measurement or the base
   tuning put it instead of wandering along a flat likelihood (with σ = ln 2 a tactical 600 s
   circle moved the VRW to 1.8 times the generator's for a likelihood gain of 5 in 5400), while
   strong evidence still moves it (vibration on a car: the scale 2 costs 23 in −2 ln L). Nelder–Mead from θ = 0 with a fixed initial
   simplex (steps ln 3), at most ``max_evals`` evaluations.

The base tuning (what is not tuned: P0 from the turn-on biases, lever arm, gate...) is the
``default`` preset unless a preset or ``--config`` is given: a generated log's ``physical`` preset
is its generator's truth, which a tuning meant to find it must not start from.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from .allan import DEG_H

#: cluster sizes of the white-noise estimate (samples)
WHITE_CLUSTERS = (1, 2, 4, 8)
#: the tuned scales, in the order of theta
PARAMS = ("arw", "vrw", "gyro_bias_rw", "accel_bias_rw", "gnss_pos", "gnss_vel")
#: prior standard deviation of each log-scale
PRIOR_SIGMA = (math.log(1.25), math.log(1.25), math.log(10.0), math.log(10.0), math.log(10.0), math.log(10.0))
GATE_CAP = 0.9999
CHI2_1_MEDIAN = 0.45493642311957305   # scipy.stats.chi2.ppf(0.5, 1)


def hadamard_white_psd(inc: np.ndarray, tau0: float, clusters=WHITE_CLUSTERS) -> np.ndarray:
    """White-noise PSD [u²/s] per column of the increments ``inc`` (N, k) from the overlapping
    Hadamard variance at the given cluster sizes (see the module docstring): the median over the
    clusters of HVAR(mτ0)·mτ0."""
    x = np.asarray(inc, dtype=np.float64)
    x = x - x.mean(axis=0)
    n = x.shape[0]
    th = np.zeros((n + 1, x.shape[1]))
    np.cumsum(x, axis=0, out=th[1:])
    qs = []
    for m in clusters:
        if 3 * m >= n:
            continue
        d = th[3 * m:] - 3.0 * th[2 * m:n + 1 - m] + 3.0 * th[m:n + 1 - 2 * m] - th[:n + 1 - 3 * m]
        # robust second moment: median(d^2) / median of chi2(1); a step of the rate (figure8's turn
        # reversal, a bump) spoils the mean of squares (measured: z gyro 0.41 for 0.1 deg/sqrt(h))
        hvar = np.median(d * d, axis=0) / CHI2_1_MEDIAN / (6.0 * (m * tau0) ** 2)
        qs.append(hvar * m * tau0)
    if not qs:
        raise ValueError(f"{n} samples are too few for the white-noise estimate")
    return np.median(np.array(qs), axis=0)


def white_noise(log) -> tuple[np.ndarray, np.ndarray]:
    """(ARW [deg/√h], VRW [m/s/√h]) per axis from the log's IMU increments (stage 1)."""
    dth, dv = log.imu.increments()
    tau0 = log.imu.dt_nominal
    qg = hadamard_white_psd(dth, tau0)
    qa = hadamard_white_psd(dv, tau0)
    return np.sqrt(qg) / (math.pi / 180.0 / 60.0), np.sqrt(qa) * 60.0


def innovation_neg2_loglik(inn, cap: float = GATE_CAP) -> tuple[float, int, float]:
    """(−2 ln L, fixes, mean NIS) over the fixes of an Innovations record (see the module
    docstring: ln det S ≈ Σ ln S_ii, NIS capped at the ``cap`` χ² point of each fix's dof)."""
    from scipy.stats import chi2

    if inn is None or not len(inn.t):
        return math.inf, 0, math.nan
    dof = np.asarray(inn.dof, dtype=int)
    ok = (dof > 0) & np.isfinite(inn.nis)
    if not ok.any():
        return math.inf, 0, math.nan
    s = np.where(np.isfinite(inn.s_diag), inn.s_diag, 1.0)
    logdet = np.sum(np.log(np.where(np.isfinite(inn.nu), s, 1.0)), axis=1)
    nis = np.minimum(inn.nis, chi2.ppf(cap, np.maximum(dof, 1)))
    val = nis + logdet + dof * math.log(2.0 * math.pi)
    return float(np.sum(val[ok])), int(ok.sum()), float(np.mean(inn.nis[ok]))


@dataclass
class TuneResult:
    doc: dict                         # the tuned configuration tables to write (datasheet units)
    start: dict                       # the starting values per parameter
    theta: np.ndarray                 # the log-scales found
    neg2ll_start: float
    neg2ll: float
    nis_start: float
    nis: float
    fixes: int
    evals: int
    seconds: float
    white: tuple                      # stage 1 (ARW, VRW) per axis
    gnss_keys: tuple                  # which gps keys were tuned
    history: list = field(default_factory=list)


def _rw_from(doc_imu, kind):
    """The bias random walk a tuning carries [datasheet units]: its RW and its GM as 2σ²/τ."""
    bi = np.broadcast_to(np.asarray(doc_imu[f"{kind}_bias_instability"], dtype=float), (3,))
    tau = np.broadcast_to(np.asarray(doc_imu[f"{kind}_bias_tau"], dtype=float), (3,))
    rw = np.broadcast_to(np.asarray(doc_imu[f"{kind}_bias_rw"], dtype=float), (3,))
    to_rw = math.sqrt(2.0) * 60.0 if kind == "gyro" else math.sqrt(2.0) * 60.0 * 3600.0 * 9.80665e-3
    gm = np.where(np.isfinite(tau) & (tau > 0), bi * to_rw / np.sqrt(np.where(np.isfinite(tau), tau, 1.0)), 0.0)
    return np.hypot(rw, gm)


def tune(log, base_doc: dict, *, init_method=None, max_evals: int = 80, progress=None) -> TuneResult:
    """Tune ``base_doc`` (a resolved configuration, datasheet units) on ``log`` (module docstring).
    ``progress(k, n, text)`` is called after each filter run."""
    from scipy.optimize import minimize

    from . import config as cfgmod
    from .estimators.ekf import run_filter
    from .estimators.init import initial_state

    t0 = time.monotonic()
    arw, vrw = white_noise(log)
    imu0 = base_doc["imu"]
    start = {"arw": np.maximum(arw, 1e-4), "vrw": np.maximum(vrw, 1e-4),
             "gyro_bias_rw": np.maximum(_rw_from(imu0, "gyro"), 1e-3),
             "accel_bias_rw": np.maximum(_rw_from(imu0, "accel"), 1e-3)}
    gps0 = base_doc["gps"]
    has_cov = log.gps is not None and log.gps.pos_cov is not None and bool(gps0.get("use_receiver_covariance", True))
    const = False
    if has_cov:
        d = np.sqrt(np.diagonal(log.gps.pos_cov, axis1=1, axis2=2))
        const = bool(np.all(np.nanmax(d, axis=0) <= 1.001 * np.nanmin(d, axis=0)))
    if has_cov and not const:
        # the receiver's sigmas vary: tune the floors on them (scales below 1 would do nothing)
        keys = ("min_sigma_pos", "min_sigma_vel")
        sp = np.sqrt(np.nanmedian(np.diagonal(log.gps.pos_cov, axis1=1, axis2=2), axis=0))
        sv = (np.sqrt(np.nanmedian(np.diagonal(log.gps.vel_cov, axis1=1, axis2=2), axis=0))
              if log.gps.vel_cov is not None else np.broadcast_to(np.asarray(gps0["sigma_vel"], float), (3,)))
        start["gnss_pos"] = np.maximum(np.maximum(sp, np.asarray(gps0.get("min_sigma_pos", 0.0), float)), 1e-3)
        start["gnss_vel"] = np.maximum(np.maximum(sv, np.asarray(gps0.get("min_sigma_vel", 0.0), float)), 1e-3)
    elif const:
        # a constant receiver sigma (a simulator's): tune constant sigmas in place of the receiver's
        keys = ("sigma_pos", "sigma_vel")
        start["gnss_pos"] = np.sqrt(np.nanmedian(np.diagonal(log.gps.pos_cov, axis1=1, axis2=2), axis=0))
        start["gnss_vel"] = (np.sqrt(np.nanmedian(np.diagonal(log.gps.vel_cov, axis1=1, axis2=2), axis=0))
                             if log.gps.vel_cov is not None else
                             np.broadcast_to(np.asarray(gps0["sigma_vel"], float), (3,)).copy())
    else:
        keys = ("sigma_pos", "sigma_vel")
        start["gnss_pos"] = np.broadcast_to(np.asarray(gps0["sigma_pos"], float), (3,)).copy()
        start["gnss_vel"] = np.broadcast_to(np.asarray(gps0["sigma_vel"], float), (3,)).copy()

    def tables(theta):
        v = {p: (start[p] * math.exp(th)).tolist() for p, th in zip(PARAMS, theta)}
        imu = {"arw": v["arw"], "vrw": v["vrw"], "gyro_bias_instability": 0.0, "gyro_bias_tau": math.inf,
               "gyro_bias_rw": v["gyro_bias_rw"], "accel_bias_instability": 0.0, "accel_bias_tau": math.inf,
               "accel_bias_rw": v["accel_bias_rw"]}
        gps = {keys[0]: v["gnss_pos"], keys[1]: v["gnss_vel"]}
        if const:
            gps["use_receiver_covariance"] = False
        return {"imu": imu, "gps": gps}

    def doc_of(theta):
        d = {k: dict(t) for k, t in base_doc.items()}
        for sec, tab in tables(theta).items():
            d[sec].update(tab)
        for k in ("gyro_psd", "accel_psd", "gyro_bias_psd", "accel_bias_psd"):
            d["imu"].pop(k, None)          # SI overrides would hide the tuned keys
        return d

    cache, hist = {}, []
    prior = np.asarray(PRIOR_SIGMA)

    def run(theta):
        key = tuple(np.round(theta, 10))
        if key in cache:
            return cache[key]
        cfg = cfgmod.to_si(doc_of(theta))
        init = initial_state(log, cfg, init_method)
        res = run_filter(log, cfg, init, "closed", "tune")
        v, nfix, nis = innovation_neg2_loglik(res.innovations)
        out = (v, nfix, nis)
        cache[key] = out
        hist.append((np.array(theta), v, nis))
        if progress is not None:
            progress(len(hist), max_evals, f"-2 ln L {v:.1f}, mean NIS {nis:.2f}, "
                     + ", ".join(f"{p} x{math.exp(t):.3g}" for p, t in zip(PARAMS, theta)))
        return out

    def objective(theta):
        v = run(theta)[0]
        return v + float(np.sum((np.asarray(theta) / prior) ** 2)) if math.isfinite(v) else 1e300

    x0 = np.zeros(len(PARAMS))
    first = run(x0)
    simplex = np.vstack([x0] + [x0 + math.log(3.0) * np.eye(len(PARAMS))[i] for i in range(len(PARAMS))])
    r = minimize(objective, x0, method="Nelder-Mead",
                 options={"initial_simplex": simplex, "maxfev": max(max_evals - 1, 1), "xatol": 0.05, "fatol": 0.5})
    theta = np.asarray(r.x, dtype=float)
    best = run(theta)
    tuned = tables(theta)
    return TuneResult(doc=tuned, start={k: np.asarray(v).tolist() for k, v in start.items()}, theta=theta,
                      neg2ll_start=first[0], neg2ll=best[0], nis_start=first[2], nis=best[2], fixes=best[1],
                      evals=len(hist), seconds=time.monotonic() - t0, white=(arw.tolist(), vrw.tolist()),
                      gnss_keys=keys, history=hist)


def bias_rw_deg_h(doc_imu) -> np.ndarray:
    """The gyro bias random walk of a tuning [deg/h/√h] (its GM as 2σ²/τ included); for reports."""
    return _rw_from(doc_imu, "gyro")


__all__ = ["DEG_H", "hadamard_white_psd", "white_noise", "innovation_neg2_loglik", "tune", "TuneResult"]
