"""Process and measurement noise from the log itself (``insgps tune LOG -o tuned.toml``).

Deterministic stages:

0. **The GNSS velocity's time of validity** ([gps] velocity_delay, insgps_cli/gnss_model.py): from the
   fixes alone (the positions' central-difference velocity against the velocity rows), kept when
   significant, else 0; every filter run below takes the velocity retimed to its stamps. On the
   rtklibexplorer drive 0.132 s (RTKLIB's velocity is the mean over the 0.25 s epoch interval): the
   velocity innovations' correlation with the acceleration (0.55) and their autocorrelation at 1-2 s
   (0.6-0.8) go, and −2 ln L at the likelihood's optimum falls from about −45 950 to −57 800.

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
   the tuning). Each scale has a log-normal prior around its start: the maximised function is the
   posterior (MAP), so a scale the innovations cannot see stays where the measurement or the base
   tuning put it instead of wandering along a flat likelihood. For the white noises the prior σ is
   what stage 1 knows (:func:`white_prior_sigma`): ln 1.02 combined with the spread of the estimate
   over the cluster sizes. On generated logs (white noise: the same q at 1 to 64 samples within
   0.98-1.06) that keeps ARW/VRW within ~3 % of the generator; with the earlier fixed σ = ln 1.25 the
   likelihood pulled them to 1.1-1.36 times the generator's, also on a log generated exactly as the
   15-state model (no scale factor or misalignment: ARW 1.12, VRW 1.29 on the tactical circle), i.e.
   a drift along a nearly flat likelihood, not a measurement. On a car (the rtklibexplorer drive:
   q changes by 0.6-13 x between 1 and 64 samples: vibration, not white) the prior is loose and the
   likelihood decides. The others: σ = ln 10. Powell's method from θ = 0 (initial directions the
   log-scales, steps ln 3), at most ``max_evals`` evaluations.

3. **What the log can tell** (``scan``): per scale, −2 ln L on a grid of ln 2 steps up to a factor 4
   each way, the others held (:func:`likelihood_interval`): the conditional 95 % interval, or the side
   on which the innovations do not bound it. Ten minutes of a tactical IMU bound its bias random walks
   from above only (bench/bench_tune.py): their value is then the prior's, and the output says so.

With the receiver's Gauss-Markov position error in the base tuning (``[gps] error_model = "markov"``,
``insgps tune --gnss-error-model markov``), its sigma (from the base's ``markov_sigma`` or the white
part's start) and correlation time (from ``markov_tau`` or 10 s), each horizontal (N and E together)
and vertical, are four more scales of θ (prior σ ln 10 each), searched with the rest by the same
likelihood; the receiver's covariance is then taken as the total error it is meant to be and the
white part becomes constant sigmas (``use_receiver_covariance = false``, ``sigma_pos`` / ``sigma_vel``
tuned from its median: a floor cannot take it below the receiver's sigma). A time-correlated
receiver error shows as innovations correlated from fix to fix, which the Gauss-Markov states whiten,
and the likelihood is that of the whitened innovations; the white part (the GNSS scales above) is
searched with them.

With aiding sources in the base tuning (``[aiding] sources``), their sigmas (AIDING_PARAMS) are scales
of theta too, and −2 ln L of the aiding updates (:func:`aiding_neg2_loglik`) is added, each aiding scale
refined alone after the search (bounded Brent: Powell's line searches stop at their bracket). On a
generated consumer car (120 s) with sideslip 0.05 m/s, suspension 0.03 m/s and odometer noise 0.05 m/s,
from starts of 0.2 m/s: NHC 0.0497 / 0.0300, odometer 0.0495 m/s (tests/test_tune_aiding.py). The result
also carries the NIS the replay would report for the tuned run (:func:`replay_nis`: the fixes inside the
gate) and its band.

Options: ``[filter] states`` chosen by the likelihood among 15/21/27 (:func:`tune_states`); simulated
outages (``outages``): the criterion then adds the likelihood of the held-back fixes as the coasting
filter predicts them (:func:`held_neg2_loglik`), which scores the drift over an outage that the
one-step innovations do not; with ``criterion = "drift"`` the IMU scales are then searched again for
the smallest drift over those outages (a likelihood rewards a covariance that covers the drift, not
a small drift: on the rtklibexplorer drive, with outages 50:15:60, the held-out likelihood's optimum
drifted 16.4 m RMS, the drift search's 8.1 m, and 7.0 m on the judged outages 80:15:60 against the
hand tuning's 8.08 m).

The IMU-GNSS time offset (``time_offset = "auto"``, ``--time-offset auto``; ``[gps] time_offset``,
gnss_model.shift_fixes): an additive entry of θ (in TIME_UNIT seconds, prior σ TIME_PRIOR), searched alone
first (a grid of one IMU step over ±TIME_SPAN, then bounded Brent within a step of the grid's best: the
filter takes each fix at an IMU epoch, so −2 ln L is rough on that scale), then with the rest by Powell.
A misalignment d of the two clocks is a position error d × speed (12 mm per ms at 12 m/s against an RTK
fix's centimetre) that the other scales would absorb: on the rtklibexplorer drive (its mapping with the
author's −0.125 s IMU logging delay) +71.9 ms, −2 ln L 1 528 below the Gauss-Markov tuning without it,
and the replay's drift over the outages 80:15:60 9.59 → 7.30 m.

With ``nis_band`` and the likelihood criterion: after the free search (and the aiding refinement), the
likelihood searched again from its optimum over the GNSS white sigmas alone (NIS_PARAMS: R, the part of S
that is the measurement's), the other scales held, with the run's replay NIS kept in the inner half of
its band (:func:`nis_penalty` with NIS_WEIGHT_LIKELIHOOD). The capped likelihood's optimum is not where
the in-gate mean NIS is its dof when the innovations are heavier-tailed than normal (rejections and
re-anchors: the drive's free optimum 4.89 for 6 dof); the constrained optimum is the likeliest tuning
whose NIS the replay's band accepts (drive: −2 ln L 1 001 above the free one, NIS 5.92; judged outages
80:15:60: drift 7.21 m against the hand tuning's 8.15, NIS 5.90 inside both bands).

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
#: the receiver's Gauss-Markov position error's scales ([gps] error_model = "markov" in the base tuning):
#: its sigma and its correlation time, horizontal (N, E together) and vertical, after the aiding sigmas
GNSS_MARKOV_PARAMS = ("gnss_markov_sigma_h", "gnss_markov_sigma_v", "gnss_markov_tau_h", "gnss_markov_tau_v")
#: their starts when the base tuning gives none: sigma as the white part's start, tau [s]
GNSS_MARKOV_TAU0 = 10.0
#: the coarse grid of their start (steps of ln 3 on the sigma and tau scales, :func:`tune`)
GM_GRID = (-1, 0, 1, 2, 3)
#: the IMU-GNSS time offset ([gps] time_offset, ``time_offset="auto"``): an additive entry of theta (not a log-scale)
#: in units of TIME_UNIT seconds, after the Gauss-Markov scales; first searched alone within +-TIME_SPAN s of its
#: start (a grid of one IMU step, then bounded Brent within a step of the grid's best in at most TIME_RUNS filter
#: runs), then with the rest
TIME_PARAM = "gnss_time_offset"
TIME_UNIT = 0.05
TIME_SPAN = 0.3
TIME_RUNS = 10
#: its prior sigma [s]: wide (the search's span is the real limit)
TIME_PRIOR = 1.0
#: the [aiding] sigmas tuned with each aiding source (``[aiding] sources`` of the base tuning), appended
#: to PARAMS in this order
AIDING_PARAMS = {"nhc": ("nhc_sigma_lateral", "nhc_sigma_vertical"), "zupt": ("zupt_sigma",),
                 "zaru": ("zaru_sigma",), "odometer": ("odometer_sigma",)}
#: the refinement of each aiding scale after the search: a bounded Brent search this far each way
#: (log-scale) in at most this many filter runs
AID_REFINE_SPAN = math.log(8.0)
AID_REFINE_RUNS = 14
#: the drift criterion's NIS constraint: weight, and the part of the band it aims inside
NIS_WEIGHT = 400.0
NIS_INNER = 0.5
#: the NIS constraint's weight on the likelihood search: -2 ln L changes by hundreds where the NIS moves by a
#: tenth (the rtklibexplorer drive: 560 between the free optimum, NIS 4.89, and the band), so NIS_WEIGHT would
#: leave the constrained optimum outside the inner half (NIS 5.89 for the inner half's 5.93: 5.82 on the judged
#: outages, on the white band's edge); this one keeps it within a hundredth of a half band of it
NIS_WEIGHT_LIKELIHOOD = 1.0e5
#: the constrained likelihood search's first steps (log-scale; it starts at the free optimum), and the scales it
#: moves (the GNSS white sigmas: R)
NIS_STEP = math.log(1.5)
NIS_PARAMS = ("gnss_pos", "gnss_vel")
#: prior standard deviation of each log-scale past the white noises (whose prior is measured:
#: :func:`white_prior_sigma`)
PRIOR_SIGMA = (math.log(10.0), math.log(10.0), math.log(10.0), math.log(10.0))
#: the stage-1 estimate's own relative error on white noise (tests: within 2 % of the generator)
WHITE_FLOOR = math.log(1.02)
GATE_CAP = 0.9999
CHI2_1_95 = 3.841458820694124         # scipy.stats.chi2.ppf(0.95, 1)
#: the likelihood-interval scan: steps of ln 2 in each log-scale, at most 2 each way (a factor 4)
SCAN_STEP = math.log(2.0)
SCAN_STEPS = 2
#: the scales the drift criterion searches (the GNSS sigmas stay the likelihood's)
IMU_PARAMS = ("arw", "vrw", "gyro_bias_rw", "accel_bias_rw")
#: spacing of the held-back fixes scored in each simulated outage [s]
HELD_STEP = 5.0
#: the [filter] states tune_states chooses from, and the fall in -2 ln L a larger model must bring
STATE_CANDIDATES = (15, 21, 27)
EVIDENCE_MARGIN = 2.0
CHI2_1_MEDIAN = 0.45493642311957305   # scipy.stats.chi2.ppf(0.5, 1)


def hadamard_white_psd_clusters(inc: np.ndarray, tau0: float, clusters=WHITE_CLUSTERS) -> np.ndarray:
    """White-noise PSD [u²/s] per cluster size and column of the increments ``inc`` (N, k): row j is
    HVAR(m_j τ0)·m_j τ0 of the overlapping Hadamard variance, robustly (see the module docstring).
    Clusters with 3 m >= N are left out."""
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
    return np.array(qs)


def hadamard_white_psd(inc: np.ndarray, tau0: float, clusters=WHITE_CLUSTERS) -> np.ndarray:
    """White-noise PSD [u²/s] per column of the increments ``inc`` (N, k) from the overlapping
    Hadamard variance at the given cluster sizes (see the module docstring): the median over the
    clusters of HVAR(mτ0)·mτ0."""
    return np.median(hadamard_white_psd_clusters(inc, tau0, clusters), axis=0)


def white_prior_sigma(q_clusters: np.ndarray) -> float:
    """Prior σ of the log-scale of a white noise (ARW or VRW, i.e. √q) measured by stage 1 at several
    cluster sizes: ``WHITE_FLOOR`` (the estimate's own error on white noise) combined with the spread of
    ½ ln q over the cluster sizes (RMS over the axes). White noise gives the same q at every cluster
    size, so a small spread says the samples are white and measured: the likelihood, which hardly sees
    the white noise, may not move it; coloured noise (a car's vibration: q changes by a factor 0.6-13
    between 1 and 64 samples on the rtklibexplorer drive) leaves the value to the likelihood."""
    lq = 0.5 * np.log(np.maximum(np.asarray(q_clusters, dtype=float), 1e-300))
    spread = float(np.sqrt(np.mean(np.var(lq, axis=0)))) if lq.shape[0] > 1 else 0.0
    return math.hypot(WHITE_FLOOR, spread)


def white_noise(log, with_prior: bool = False):
    """(ARW [deg/√h], VRW [m/s/√h]) per axis from the log's IMU increments (stage 1); with
    ``with_prior`` also the prior σ of their log-scales (:func:`white_prior_sigma`)."""
    dth, dv = log.imu.increments()
    tau0 = log.imu.dt_nominal
    qg = hadamard_white_psd_clusters(dth, tau0)
    qa = hadamard_white_psd_clusters(dv, tau0)
    arw = np.sqrt(np.median(qg, axis=0)) / (math.pi / 180.0 / 60.0)
    vrw = np.sqrt(np.median(qa, axis=0)) * 60.0
    if with_prior:
        return arw, vrw, (white_prior_sigma(qg), white_prior_sigma(qa))
    return arw, vrw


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
    prior_sigma: list = field(default_factory=list)   # prior σ of each log-scale (PARAMS order)
    intervals: list | None = None     # per PARAMS: (lo, hi) factors of the conditional 95 % interval, None = unbounded
    scan_runs: int = 0                # filter runs of the interval scan
    # the scan's best point when it beats the search's result by > 3.84 in the posterior's -2 ln:
    # [(scale, factor on its tuned value, fall)] (the search had not converged: more max_evals), else None
    unconverged: list | None = None
    # criterion "drift": {windows, rms_ml (RMS of the per-outage max horizontal drift at the likelihood's
    # optimum), rms (after the drift search), runs}
    drift: dict | None = None
    # the replay's NIS statistic of the tuned filter's run (statistics.gps_summary: the fixes inside the
    # gate): {mean, band_time_mean, inside, fixes}; None without fixes
    nis_replay: dict | None = None
    velocity_delay: float = 0.0       # s, [gps] velocity_delay of every run
    held_outages: int = 0             # simulated outages in the criterion
    params: tuple = PARAMS            # the tuned scales in theta's order: PARAMS + the aiding sigmas
    delay_estimate: object = None     # gnss_model.DelayEstimate when measured ("auto")
    states: int = 15                  # [filter] states of the tuned filter
    candidates: dict = field(default_factory=dict)   # states -> (-2 ln L at its optimum, mean NIS) when chosen
    time_offset: float = 0.0          # s, [gps] time_offset of every run (tuned when time_offset_start is not None)
    time_offset_start: float | None = None
    # nis_band with the likelihood criterion: {neg2ll_free, nis_free (at the free optimum), runs (of the
    # constrained search)}, else None
    nis_constrained: dict | None = None


def aiding_sources(doc) -> tuple:
    """The aiding sources a tuning runs with ([aiding] sources, checked)."""
    from .aiding.base import parse_list

    return parse_list((doc.get("aiding") or {}).get("sources", "") or "")


def aiding_params(doc) -> tuple:
    """The [aiding] sigma keys tuned with the base tuning ``doc``'s aiding sources (AIDING_PARAMS)."""
    return tuple(k for src in aiding_sources(doc) for k in AIDING_PARAMS.get(src, ()))


def aiding_neg2_loglik(records, cap: float = GATE_CAP) -> tuple[float, int]:
    """(−2 ln L, updates) of the aiding updates of a run (``Result.meta["aiding"]["records"]``): per
    update Σ over its components of ν²/S (the recorded S is the diagonal; the updates are one or two
    components of nearly uncorrelated axes) + ln S + ln 2π, the NIS capped as the GNSS one's
    (:func:`innovation_neg2_loglik`), over the updates the gate accepted and the refused ones alike (a
    sigma that refuses everything must not look good)."""
    from scipy.stats import chi2

    total, n = 0.0, 0
    for name in sorted(records or {}):
        r = records[name]
        nu, sd = np.asarray(r["nu"], float), np.asarray(r["s"], float)
        if not len(nu):
            continue
        ok = np.all(np.isfinite(nu), axis=1) & np.all(np.isfinite(sd) & (sd > 0), axis=1)
        if not ok.any():
            continue
        dof = nu.shape[1]
        nis = np.minimum(np.sum(nu[ok] ** 2 / sd[ok], axis=1), chi2.ppf(cap, dof))
        total += float(np.sum(nis + np.sum(np.log(sd[ok]), axis=1) + dof * math.log(2.0 * math.pi)))
        n += int(ok.sum())
    return total, n


def replay_nis(inn) -> dict | None:
    """The NIS block the replay's summary reports for these innovations (statistics.gps_summary: mean
    over the fixes inside the gate, not re-anchoring ones, and its 95 % band), or None."""
    from .statistics import gps_summary

    if inn is None or not len(inn.t):
        return None
    return gps_summary(inn, {}).get("nis")


def _rw_from(doc_imu, kind):
    """The bias random walk a tuning carries [datasheet units]: its RW and its GM as 2σ²/τ."""
    bi = np.broadcast_to(np.asarray(doc_imu[f"{kind}_bias_instability"], dtype=float), (3,))
    tau = np.broadcast_to(np.asarray(doc_imu[f"{kind}_bias_tau"], dtype=float), (3,))
    rw = np.broadcast_to(np.asarray(doc_imu[f"{kind}_bias_rw"], dtype=float), (3,))
    to_rw = math.sqrt(2.0) * 60.0 if kind == "gyro" else math.sqrt(2.0) * 60.0 * 3600.0 * 9.80665e-3
    gm = np.where(np.isfinite(tau) & (tau > 0), bi * to_rw / np.sqrt(np.where(np.isfinite(tau), tau, 1.0)), 0.0)
    return np.hypot(rw, gm)


def likelihood_interval(neg2ll, theta, i: int, at: float, step: float = SCAN_STEP, steps: int = SCAN_STEPS):
    """The conditional 95 % likelihood interval of log-scale ``i`` around ``theta`` (the other scales
    held): −2 ln L (``neg2ll(theta)``, prior not included; ``at`` its value at theta) on the grid
    theta[i] + k·step, |k| <= steps; the interval is where it lies within χ²₁(0.95) = 3.84 of the
    grid's minimum, its ends interpolated in the log-scale (as a parabola from the minimum in the
    segment next to it, where a well-determined scale crosses; linearly further out), as factors (lo, hi) relative to
    theta[i]; None on a side where the scan has not risen that much (the innovations do not bound
    the scale there within a factor exp(steps·step)). Holding the other scales makes the interval
    narrower than the profile one: a lower bound on the uncertainty."""
    ks = range(-steps, steps + 1)
    vals = {}
    for k in ks:
        th = np.array(theta, dtype=float)
        th[i] += k * step
        vals[k] = at if k == 0 else neg2ll(th)
    ref = min(v for v in vals.values() if math.isfinite(v)) if any(math.isfinite(v) for v in vals.values()) else at
    k0 = min(ks, key=lambda k: vals[k] if math.isfinite(vals[k]) else math.inf)
    out = []
    for sign in (-1, 1):
        found = None
        k = k0
        while -steps <= k + sign <= steps:
            nxt = k + sign
            d, prev = vals[nxt] - ref, vals[k] - ref
            if not math.isfinite(d) or d >= CHI2_1_95:
                if not math.isfinite(d) or d <= prev:
                    frac = 0.0
                elif prev <= 0.0:   # a segment rising from the minimum: quadratic there (a likelihood's shape)
                    frac = math.sqrt((CHI2_1_95 - prev) / (d - prev))
                else:
                    frac = (CHI2_1_95 - prev) / (d - prev)
                found = math.exp((k + sign * frac) * step)
                break
            k = nxt
        out.append(found)
    return tuple(out)


def held_points(held, windows, step: float = HELD_STEP):
    """The held-back fixes scored by :func:`held_neg2_loglik`: in each outage window [a, b) the last
    fix at or before a + k·step (k = 1, 2, ...) and the window's last fix, so that a window counts a
    few nearly independent points (the drift of one outage is one smooth curve, not 4 Hz of
    independent evidence)."""
    if held is None or not len(held.t):
        return None
    pick = []
    for a, b in windows:
        idx = np.flatnonzero((held.t >= a) & (held.t < b))
        if not len(idx):
            continue
        marks = [a + k * step for k in range(1, int((b - a) / step) + 1)] + [b]
        for m in marks:
            j = idx[held.t[idx] <= m + 1e-9]
            if len(j):
                pick.append(int(j[-1]))
    pick = np.unique(np.asarray(pick, dtype=int))
    from .outages import _subset

    mask = np.zeros(len(held.t), dtype=bool)
    mask[pick] = True
    return _subset(held, mask)


def held_neg2_loglik(res, held, cfg, cap: float = GATE_CAP) -> tuple[float, int]:
    """(−2 ln L, points) of the held-back fixes ``held`` (position only) under the coasting
    solution ``res``: per point e = antenna position − fix (NED), S = diag(σ_p² + r²) with σ_p the
    filter's position sigma interpolated to the fix and r the fix's sigma as the filter would take it
    (the receiver's, floored by ``gps.min_sigma_pos``, or ``gps.sigma_pos``);
    Σ [eᵀS⁻¹e (capped like an innovation's NIS) + ln det S + 3 ln 2π]. The k-step prediction of the
    drift over an outage and its uncertainty, which the one-step innovations do not score."""
    from scipy.stats import chi2

    from .estimators.ekf import floor_covariance
    from .metrics import antenna_position, position_error_ned

    t = held.t
    inside = (t >= res.t[0]) & (t <= res.t[-1])
    if not inside.any() or res.sigma is None:
        return 0.0, 0
    t = t[inside]
    lat, lon, h = antenna_position(res, t, cfg.lever_arm)
    e = position_error_ned(lat, lon, h, held.lat[inside], held.lon[inside], held.h[inside])
    sp2 = np.stack([np.interp(t, res.t, res.sigma[:, i] ** 2) for i in range(3)], axis=1)
    if cfg.use_receiver_cov and held.pos_cov is not None:
        r2 = np.diagonal(floor_covariance(held.pos_cov[inside], cfg.min_sigma_pos), axis1=1, axis2=2)
        r2 = np.where(np.isfinite(r2), r2, np.asarray(cfg.gps_sigma_pos, float) ** 2)
    else:
        r2 = np.broadcast_to(np.asarray(cfg.gps_sigma_pos, float) ** 2, e.shape)
    if getattr(cfg, "gnss_error_model", "white") == "markov":
        # the receiver's Gauss-Markov error of a held-back fix: its stationary variance (the estimate of it
        # at the outage's start has decayed over the outage; the Result keeps no P of those states)
        r2 = r2 + np.asarray(cfg.gnss_markov_sigma, float) ** 2
    s = sp2 + r2
    ok = np.all(np.isfinite(e), axis=1) & np.all(np.isfinite(s), axis=1)
    nis = np.minimum(np.sum(e[ok] ** 2 / s[ok], axis=1), chi2.ppf(cap, 3))
    return float(np.sum(nis + np.sum(np.log(s[ok]), axis=1) + 3 * math.log(2 * math.pi))), int(ok.sum())


def nis_penalty(nis: dict | None, weight: float = NIS_WEIGHT) -> float:
    """The drift criterion's NIS constraint (``nis_band``): 0 while the run's replay NIS (:func:`replay_nis`)
    lies in the inner half of its 95 % band (so that the same tuning judged on other outages, whose NIS
    differs by a few hundredths, still lands inside it), else NIS_WEIGHT x (distance / half band)²: a
    half band outside costs 100, against n ln(mean d²) changing by 1.9 for a 10 % change of the drift
    over 9 outages."""
    if not nis:
        return weight
    m, (lo, hi) = nis["dof"], nis["band_time_mean"]
    lo_in, hi_in = m - NIS_INNER * (m - lo), m + NIS_INNER * (hi - m)
    x = nis["mean"]
    dist = (lo_in - x) / (m - lo) if x < lo_in else (x - hi_in) / (hi - m) if x > hi_in else 0.0
    return weight * dist * dist


def tune(log, base_doc: dict, *, init_method=None, max_evals: int = 80, progress=None, scan: bool = True,
         outages=None, criterion: str = "likelihood", velocity_delay="auto", nis_band: bool = False,
         drift_outages=(), time_offset=None) -> TuneResult:
    """Tune ``base_doc`` (a resolved configuration, datasheet units) on ``log`` (module docstring).
    ``progress(k, n, text)`` is called after each filter run. ``scan``: afterwards the conditional
    likelihood interval of each scale (:func:`likelihood_interval`, up to 2·SCAN_STEPS runs each).
    ``outages``: simulated GNSS outage windows [(a, b), ...]; the criterion is then the innovation
    likelihood of the fixes outside them plus that of the held-back fixes inside them as predicted
    by the coasting filter (:func:`held_neg2_loglik`, every HELD_STEP s of each window).
    ``criterion`` "drift" (needs ``outages``): after that search, the IMU scales (IMU_PARAMS) searched
    again, the GNSS sigmas held, for the smallest drift over the simulated outages: n ln(mean d_w²) +
    the prior, d_w the largest horizontal error of outage w against its held-back fixes (as the
    replay's outage statistic), i.e. the -2 ln L of the maxima as zero-mean normal with a free
    variance. Cross-validation in time when the outages the result is judged on are others. ``nis_band``
    (with "drift"): the drift search is constrained to keep the run's NIS, the replay's statistic, in its
    band (:func:`nis_penalty`); with "likelihood" the likelihood search is (a constrained maximum
    likelihood: the in-gate mean NIS at the likelihood's optimum is not its dof when the innovations have
    heavier tails than normal, module docstring). ``drift_outages``: more schedules of simulated outages [[(a, b), ...], ...]
    that the drift search pools with ``outages`` (each a run of its own: the drift over all their outages,
    the NIS as the mean of the runs'): the NIS of a tuning changes with where the outages fall by more
    than its band's width (the drive: 5.10 vs 6.01 for starts 80 and 50), so one schedule does not
    constrain it for another.
    ``velocity_delay``: the GNSS velocity's lag behind its stamps ([gps] velocity_delay) in every run, a
    number [s] or "auto": measured from the fixes alone first (gnss_model.estimate_velocity_delay; 0 unless
    significant), and written to the result.
    ``time_offset``: the fixes' time offset on the IMU's clock ([gps] time_offset, gnss_model.shift_fixes) in
    every run: None = the base tuning's, a number [s], or "auto": tuned with the rest by the same criterion
    (module docstring), and written to the result."""
    from scipy.optimize import minimize, minimize_scalar

    from . import config as cfgmod
    from .estimators.ekf import run_filter
    from .estimators.init import initial_state

    from .gnss_model import estimate_velocity_delay, retime_velocity

    t0 = time.monotonic()
    delay_est = None
    if velocity_delay == "auto":
        delay_est = estimate_velocity_delay(log.gps)
        velocity_delay = delay_est.delay if delay_est is not None else 0.0
    velocity_delay = float(velocity_delay)
    arw, vrw, white_sigma = white_noise(log, with_prior=True)
    imu0 = base_doc["imu"]
    start = {"arw": np.maximum(arw, 1e-4), "vrw": np.maximum(vrw, 1e-4),
             "gyro_bias_rw": np.maximum(_rw_from(imu0, "gyro"), 1e-3),
             "accel_bias_rw": np.maximum(_rw_from(imu0, "accel"), 1e-3)}
    gps0 = base_doc["gps"]
    has_cov = log.gps is not None and log.gps.pos_cov is not None and bool(gps0.get("use_receiver_covariance", True))
    const = False
    gnss_markov = str(gps0.get("error_model", "white")) == "markov"
    if has_cov:
        d = np.sqrt(np.diagonal(log.gps.pos_cov, axis1=1, axis2=2))
        # with the receiver's Gauss-Markov error tuned, its covariance is taken as the total (white +
        # correlated) error it is meant to be: the white part becomes constant sigmas tuned from its
        # median, the correlated one the Gauss-Markov states' (a floor could not take the white part below
        # the receiver's sigma: on the rtklibexplorer drive RTKLIB's 1 cm against a fix-to-fix scatter of 5 mm)
        const = gnss_markov or bool(np.all(np.nanmax(d, axis=0) <= 1.001 * np.nanmin(d, axis=0)))
    if has_cov and not const:
        # the receiver's sigmas vary: tune the floors on them (scales below 1 would do nothing)
        keys = ("min_sigma_pos", "min_sigma_vel")
        sp = np.sqrt(np.nanmedian(np.diagonal(log.gps.pos_cov, axis1=1, axis2=2), axis=0))
        sv = (np.sqrt(np.nanmedian(np.diagonal(log.gps.vel_cov, axis1=1, axis2=2), axis=0))
              if log.gps.vel_cov is not None else np.broadcast_to(np.asarray(gps0["sigma_vel"], float), (3,)))
        start["gnss_pos"] = np.maximum(np.maximum(sp, np.asarray(gps0.get("min_sigma_pos", 0.0), float)), 1e-3)
        start["gnss_vel"] = np.maximum(np.maximum(sv, np.asarray(gps0.get("min_sigma_vel", 0.0), float)), 1e-3)
    elif const:
        # a constant receiver sigma (a simulator's), or the white part of the Gauss-Markov model: tune
        # constant sigmas in place of the receiver's
        keys = ("sigma_pos", "sigma_vel")
        start["gnss_pos"] = np.sqrt(np.nanmedian(np.diagonal(log.gps.pos_cov, axis1=1, axis2=2), axis=0))
        start["gnss_vel"] = (np.sqrt(np.nanmedian(np.diagonal(log.gps.vel_cov, axis1=1, axis2=2), axis=0))
                             if log.gps.vel_cov is not None else
                             np.broadcast_to(np.asarray(gps0["sigma_vel"], float), (3,)).copy())
    else:
        keys = ("sigma_pos", "sigma_vel")
        start["gnss_pos"] = np.broadcast_to(np.asarray(gps0["sigma_pos"], float), (3,)).copy()
        start["gnss_vel"] = np.broadcast_to(np.asarray(gps0["sigma_vel"], float), (3,)).copy()

    aid_keys = aiding_params(base_doc)
    # the receiver's Gauss-Markov position error (error_model = "markov"): its sigma and tau are scales too
    gm_keys = GNSS_MARKOV_PARAMS if gnss_markov else ()
    params = PARAMS + aid_keys + gm_keys
    for k in aid_keys:
        start[k] = np.asarray(float(base_doc["aiding"][k]))
    if gm_keys:
        sg0 = (np.broadcast_to(np.asarray(gps0["markov_sigma"], float), (3,)).copy()
               if "markov_sigma" in gps0 else np.asarray(start["gnss_pos"], float).copy())
        tau0 = (np.broadcast_to(np.asarray(gps0["markov_tau"], float), (3,)).copy()
                if "markov_tau" in gps0 else np.full(3, GNSS_MARKOV_TAU0))
        start["gnss_markov_sigma_h"], start["gnss_markov_sigma_v"] = sg0[:2], sg0[2:]
        start["gnss_markov_tau_h"], start["gnss_markov_tau_v"] = tau0[:2], tau0[2:]

    t_keys = (TIME_PARAM,) if time_offset == "auto" else ()
    fixed_offset = float(gps0.get("time_offset", 0.0)) if time_offset in (None, "auto") else float(time_offset)
    # the offset search's grid (t_keys): one IMU step (in TIME_UNIT) over +-TIME_SPAN
    t_step = max(float(log.imu.dt_nominal), 1e-3) / TIME_UNIT if t_keys else None
    n_grid = int(TIME_SPAN / TIME_UNIT / t_step) if t_keys else 0
    if t_keys:
        params = params + t_keys
        start[TIME_PARAM] = np.asarray(fixed_offset)

    def offset_of(theta):
        return float(start[TIME_PARAM] + TIME_UNIT * theta[params.index(TIME_PARAM)]) if t_keys else fixed_offset

    def tables(theta):
        v = {p: (start[p] * math.exp(th)).tolist() for p, th in zip(params, theta) if p != TIME_PARAM}
        imu = {"arw": v["arw"], "vrw": v["vrw"], "gyro_bias_instability": 0.0, "gyro_bias_tau": math.inf,
               "gyro_bias_rw": v["gyro_bias_rw"], "accel_bias_instability": 0.0, "accel_bias_tau": math.inf,
               "accel_bias_rw": v["accel_bias_rw"]}
        gps = {keys[0]: v["gnss_pos"], keys[1]: v["gnss_vel"], "velocity_delay": velocity_delay}
        if t_keys or fixed_offset:
            gps["time_offset"] = offset_of(theta)
        if const:
            gps["use_receiver_covariance"] = False
        if gm_keys:
            gps.update(error_model="markov", markov_sigma=v["gnss_markov_sigma_h"] + v["gnss_markov_sigma_v"],
                       markov_tau=v["gnss_markov_tau_h"] + v["gnss_markov_tau_v"])
        out = {"imu": imu, "gps": gps}
        if aid_keys:
            out["aiding"] = {k: float(v[k]) for k in aid_keys}
        return out

    def doc_of(theta):
        d = {k: dict(t) for k, t in base_doc.items()}
        for sec, tab in tables(theta).items():
            d[sec].update(tab)
        for k in ("gyro_psd", "accel_psd", "gyro_bias_psd", "accel_bias_psd"):
            d["imu"].pop(k, None)          # SI overrides would hide the tuned keys
        return d

    cache, hist = {}, []
    total = (max_evals * (2 if criterion == "drift" else 1) + (2 * SCAN_STEPS * len(params) if scan else 0)
             + AID_REFINE_RUNS * len(aid_keys) + (len(GM_GRID) ** 2 if gm_keys else 0) + ((TIME_RUNS + 2 * n_grid + 1) if t_keys else 0))
    prior = np.asarray(white_sigma + PRIOR_SIGMA + (math.log(10.0),) * (len(aid_keys) + len(gm_keys))
                       + (TIME_PRIOR / TIME_UNIT,) * len(t_keys))

    # more schedules of simulated outages (drift_outages): the drift search (and its NIS constraint) pools
    # them; the likelihood search takes the first one (outages)
    schedules = [list(outages)] + [list(w) for w in (drift_outages or ())] if outages else []
    from .gnss_model import shift_fixes
    from .outages import remove_gps

    prepared = {}

    def prep(d):
        """(run log, held-back points, [(log, held-back fixes, windows)] per schedule) with the fixes at time
        offset d, as the replay builds them: the fixes shifted onto the IMU's clock, then the outages cut out,
        then the velocity retimed."""
        key = round(float(d), 9)
        if key in prepared:
            return prepared[key]
        sched_logs = []
        lg_d = log.with_(gps=shift_fixes(log.gps, d)) if d else log
        for wins in schedules:
            lg_k, held_k = remove_gps(lg_d, wins)
            held_k = held_k if held_k is not None and len(held_k.t) else None
            if velocity_delay:          # as the replay does: after the outages are cut out
                lg_k = lg_k.with_(gps=retime_velocity(lg_k.gps, velocity_delay))
            sched_logs.append((lg_k, held_k, wins))
        if outages:
            out = (sched_logs[0][0], held_points(sched_logs[0][1], outages), sched_logs)
        else:
            out = (lg_d.with_(gps=retime_velocity(lg_d.gps, velocity_delay)) if velocity_delay else lg_d, None, [])
        if len(prepared) > 64:          # the offset search visits a few dozen offsets
            prepared.clear()
        prepared[key] = out
        return out

    def run(theta):
        key = tuple(np.round(theta, 10))
        if key in cache:
            return cache[key]
        cfg = cfgmod.to_si(doc_of(theta))
        run_log, held, _ = prep(cfg.gps_time_offset)
        init = initial_state(run_log, cfg, init_method)
        res = run_filter(run_log, cfg, init, "closed", "tune")
        v, nfix, nis = innovation_neg2_loglik(res.innovations)
        if held is not None and math.isfinite(v):
            v += held_neg2_loglik(res, held, cfg)[0]
        if aid_keys and math.isfinite(v):
            v += aiding_neg2_loglik(((res.meta or {}).get("aiding") or {}).get("records"))[0]
        out = (v, nfix, nis, replay_nis(res.innovations))
        cache[key] = out
        hist.append((np.array(theta), v, nis))
        if progress is not None:
            progress(len(hist), total, f"-2 ln L {v:.1f}, mean NIS {nis:.2f}, "
                     + ", ".join(f"{p} x{math.exp(t):.3g}" for p, t in zip(params, theta)))
        return out

    # nis_band with the likelihood criterion: after the free search, the likelihood searched again from its
    # optimum with the run's replay NIS kept inside its band (with the drift criterion the drift search is
    # constrained, and the likelihood free). From the start, the constraint's penalty would steer the search
    # (measured on the rtklibexplorer drive: the time offset to -145 ms, -2 ln L 9700 above the free optimum)
    nis_constrained = False

    def objective(theta):
        out = run(theta)
        v = out[0]
        if not math.isfinite(v):
            return 1e300
        return v + float(np.sum((np.asarray(theta) / prior) ** 2)) + (nis_penalty(out[3], NIS_WEIGHT_LIKELIHOOD)
                                                                     if nis_constrained else 0.0)

    x0 = np.zeros(len(params))
    first = run(x0)
    if gm_keys:
        # the Gauss-Markov error's start: a coarse grid of its sigma and tau (horizontal and vertical scaled
        # together, steps of ln 3: sigma x1/3..x27, tau x1/3..x27 of their starts), the best point the
        # search's start. Powell's line searches from the white part's sigma and 10 s alone stopped in a
        # poorer optimum on a generated log (sigma x3, tau x2.5 of the generator's, -2 ln L 430 above
        # the generator's own values)
        i_s = [params.index(k) for k in GNSS_MARKOV_PARAMS[:2]]
        i_t = [params.index(k) for k in GNSS_MARKOV_PARAMS[2:]]
        best_x, best_f = x0, objective(x0)
        for ks in GM_GRID:
            for kt in GM_GRID:
                th = np.zeros(len(params))
                th[i_s], th[i_t] = ks * math.log(3.0), kt * math.log(3.0)
                f = objective(th)
                if f < best_f:
                    best_x, best_f = th, f
        x0 = best_x
    if t_keys:
        # the time offset first, alone (bounded Brent from the start point): the fixes' misalignment in time is
        # a position error of offset x speed, which every other scale would otherwise absorb (on the
        # rtklibexplorer drive -2 ln L falls by ~1200 between the mapping's offset and the optimum 60 ms away)
        i_t = params.index(TIME_PARAM)

        def along_t(x):
            th = np.array(x0, dtype=float)
            th[i_t] = x
            return objective(th)

        # a grid of one IMU step first: the filter takes each fix at an IMU epoch, so -2 ln L is rough on that
        # scale (measured on a generated figure eight stamped 60 ms early: -17 657 at 60 ms, -17 643 at 55,
        # -17 649 at 50), and a line search from one point stops in the nearest dip (49.7 ms there)
        grid = [k * t_step for k in range(-n_grid, n_grid + 1)]
        f_grid = [along_t(x) for x in grid]
        k_best = int(np.argmin(f_grid))
        rt = minimize_scalar(along_t, bounds=(grid[k_best] - t_step, grid[k_best] + t_step), method="bounded",
                             options={"xatol": 0.0005 / TIME_UNIT, "maxiter": TIME_RUNS})
        x_t, f_t = (float(rt.x), float(rt.fun)) if rt.fun < f_grid[k_best] else (grid[k_best], f_grid[k_best])
        if f_t < objective(x0):
            x0 = np.array(x0, dtype=float)
            x0[i_t] = x_t
    # Powell's method: a line search along each log-scale in turn (both directions), then along the
    # directions it has learnt. Measured on the tactical 600 s circle, 80 runs: -2 ln(posterior) 5412.5
    # after 67 runs against 5423.6 for Nelder-Mead (steps ln 3 up from theta = 0) after 79, whose result
    # the scan beat by 6.4 (the accelerometer bias random walk x1/4): the start is often far above the
    # answer, and a simplex of upward steps is slow to turn round
    r = minimize(objective, x0, method="Powell",
                 options={"direc": math.log(3.0) * np.eye(len(params)), "maxfev": max(max_evals - 1, 1),
                          "xtol": 0.05, "ftol": 1e-4})
    theta = np.asarray(r.x, dtype=float)
    if aid_keys:
        # the aiding sigmas start far from their values (the defaults 0.02-0.1 m/s against a car's 0.01-0.05)
        # and Powell's line searches stop at their bracket (scipy's Brent tolerance is 100 xtol): measured on a
        # generated car, every aiding scale ended at exactly -1.618 ln 3 (x0.169) while the likelihood's minimum
        # lay at the generator's value. So each is refined alone (bounded Brent, the others held), in turn
        for i in range(len(PARAMS), len(PARAMS) + len(aid_keys)):
            def along(x, i=i):
                th = np.array(theta, dtype=float)
                th[i] = x
                return objective(th)

            ri = minimize_scalar(along, bounds=(theta[i] - AID_REFINE_SPAN, theta[i] + AID_REFINE_SPAN),
                                 method="bounded", options={"xatol": 0.01, "maxiter": AID_REFINE_RUNS})
            if ri.fun < objective(theta):
                theta[i] = float(ri.x)
    constrained = None
    if nis_band and criterion == "likelihood":
        free = run(theta)
        n_before = len(hist)
        nis_constrained = True
        if nis_penalty(free[3]) > 0.0:
            # over the GNSS white sigmas alone (NIS_PARAMS), the rest held at the free optimum: the NIS is the
            # innovations normalised by S, and R is the part of S that is the measurement's
            i_r = [params.index(k) for k in NIS_PARAMS]
            th_free = np.array(theta, dtype=float)

            def on_r(x):
                th = th_free.copy()
                th[i_r] = x
                return th

            rc = minimize(lambda x: objective(on_r(x)), th_free[i_r], method="Powell",
                          options={"direc": NIS_STEP * np.eye(len(i_r)), "maxfev": max(max_evals - 1, 1),
                                   "xtol": 0.02, "ftol": 1e-5})
            if rc.fun < objective(theta):
                theta = on_r(np.asarray(rc.x, dtype=float))
        constrained = {"neg2ll_free": free[0], "nis_free": (free[3] or {}).get("mean"), "runs": len(hist) - n_before}
    best = run(theta)
    better = []
    if scan:
        n_search = len(hist)
        intervals = [likelihood_interval(lambda th: run(th)[0], theta, i, best[0]) for i in range(len(params))]
        scan_runs = len(hist) - n_search
        # a scan point with a better posterior than the search's result: the search had not converged
        f0 = objective(theta)
        for th, _, _ in hist[n_search:]:
            d = f0 - objective(th)
            i = int(np.argmax(np.abs(th - theta)))
            if d > CHI2_1_95 and (not better or d > better[-1][2]):
                better.append((params[i], math.exp(th[i] - theta[i]), d))
    else:
        intervals, scan_runs = None, 0
    drift = None
    if criterion == "drift":
        if not outages:
            raise ValueError("criterion 'drift' needs simulated outages")
        from .metrics import outage_drift

        dcache, ncache = {}, {}
        imu_idx = [params.index(p) for p in IMU_PARAMS]
        theta_l = np.array(theta, dtype=float)

        def full(phi):
            th = theta_l.copy()
            th[imu_idx] = phi
            return th

        def drift_of(phi):
            key = tuple(np.round(phi, 10))
            if key not in dcache:
                cfg = cfgmod.to_si(doc_of(full(phi)))
                ds, ns = [], []
                for lg_k, held_k, wins in prep(cfg.gps_time_offset)[2]:
                    res = run_filter(lg_k, cfg, initial_state(lg_k, cfg, init_method), "closed", "tune")
                    if held_k is not None:
                        rows = outage_drift(res, wins, held_k.t, held_k.lat, held_k.lon, held_k.h,
                                            lever_arm=cfg.lever_arm)["windows"]
                        ds += [r["max_horizontal"] for r in rows if not r["cut_short"]]
                    ns.append(replay_nis(res.innovations))
                d = np.array(ds)
                dcache[key] = d
                # the NIS of the schedules' runs: their mean, with the first run's band (each run is a replay)
                ok_n = [n for n in ns if n]
                ncache[key] = None if not ok_n else {**ok_n[0], "mean": float(np.mean([n["mean"] for n in ok_n])),
                                                     "runs": [n["mean"] for n in ok_n]}
                hist.append((full(phi), math.nan, math.nan))
                if progress is not None:
                    n = ncache[key]
                    progress(len(hist), total, f"-2 ln L nan, drift RMS {float(np.sqrt(np.mean(d * d))):.2f} m over "
                             f"{len(d)} outages" + (f", NIS {n['mean']:.2f}" if n else "") + ", "
                             + ", ".join(f"{p} x{math.exp(t):.3g}" for p, t in zip(IMU_PARAMS, phi)))
            return dcache[key]

        def drift_objective(phi):
            d = drift_of(phi)
            if not len(d):
                return 1e300
            pr = prior[imu_idx]
            v = len(d) * math.log(float(np.mean(d * d))) + float(np.sum((np.asarray(phi) / pr) ** 2))
            if nis_band:
                v += nis_penalty(ncache[tuple(np.round(phi, 10))])
            return v

        phi0 = theta_l[imu_idx]
        d_ml = drift_of(phi0)
        r2 = minimize(drift_objective, phi0, method="Powell",
                      options={"direc": math.log(3.0) * np.eye(len(imu_idx)), "maxfev": max(max_evals - 1, 1),
                               "xtol": 0.05, "ftol": 1e-4})
        d_end = drift_of(np.asarray(r2.x, float))
        theta = full(np.asarray(r2.x, float))
        best = run(theta)
        n_end = ncache[tuple(np.round(np.asarray(r2.x, float), 10))] or {}
        drift = {"windows": len(d_end), "rms_ml": float(np.sqrt(np.mean(d_ml ** 2))),
                 "rms": float(np.sqrt(np.mean(d_end ** 2))), "runs": len(dcache) * len(schedules),
                 "nis_band": bool(nis_band), "nis_ml": (ncache[tuple(np.round(phi0, 10))] or {}).get("mean"),
                 "schedules": len(schedules), "nis_runs": n_end.get("runs"), "nis_mean": n_end.get("mean")}
    tuned = tables(theta)
    states = int(base_doc.get("filter", {}).get("states", 15))
    names = params
    return TuneResult(states=states, doc=tuned, start={k: np.asarray(v).tolist() for k, v in start.items()}, theta=theta,
                      neg2ll_start=first[0], neg2ll=best[0], nis_start=first[2], nis=best[2], fixes=best[1],
                      evals=len(hist) - scan_runs, seconds=time.monotonic() - t0, white=(arw.tolist(), vrw.tolist()),
                      gnss_keys=keys, history=hist, prior_sigma=prior.tolist(), intervals=intervals,
                      scan_runs=scan_runs, unconverged=better[-1:] or None, drift=drift, nis_replay=best[3],
                      velocity_delay=velocity_delay, delay_estimate=delay_est,
                      held_outages=len(outages or ()), params=names,
                      time_offset=offset_of(theta), time_offset_start=fixed_offset if t_keys else None,
                      nis_constrained=constrained)


def tune_states(log, base_doc: dict, candidates=STATE_CANDIDATES, *, progress=None, **kw) -> TuneResult:
    """:func:`tune` with each of the ``candidates`` for ``[filter] states`` (15: biases; 21: + scale
    factors; 27: + misalignment, their P0 / random walks from the base tuning's [imu] keys), and the
    one whose tuned filter has the largest innovation likelihood (a larger model only if it lowers
    -2 ln L by more than ``EVIDENCE_MARGIN`` below the best smaller one). The likelihood of a state-space
    model is the evidence for it (the states are integrated out by the filter; each candidate has the
    same six tuned scales), so a larger model only wins when the data show its errors: on a 600 s
    consumer figure-eight (scale factor 2000 ppm, misalignment 2 mrad) -2 ln L 5610.9 with 15 states
    against 5595.3 with 27; a tactical one keeps 15 (bench/bench_tune.py). The result's doc carries
    ``[filter] states``; ``candidates`` maps each count to (-2 ln L, mean NIS). With ``criterion``
    "drift" the candidates are compared by their likelihood searches, and the chosen one is tuned
    again with the drift criterion."""
    results, done = {}, [0]
    drift = kw.get("criterion", "likelihood") == "drift"
    n_total = [None]

    for s in candidates:
        doc = {k: dict(v) for k, v in base_doc.items()}
        doc.setdefault("filter", {})["states"] = int(s)

        def prog(k, n, text, s=s):
            if n_total[0] is None:
                n_total[0] = n * len(candidates)
            if progress is not None:
                progress(done[0] + k, n_total[0], f"states {s}: {text}")

        r = tune(log, doc, progress=prog, **(kw if not drift else {**kw, "criterion": "likelihood", "scan": False}))
        done[0] += len(r.history)
        results[int(s)] = r
    best = min(results)
    for s in sorted(results):       # a larger model needs positive evidence (Kass & Raftery: 2 ln B > 2)
        if results[s].neg2ll < results[best].neg2ll - EVIDENCE_MARGIN:
            best = s
    r = results[best]
    if drift:       # the state count by the evidence, then the drift search (and the scan) with it alone
        doc = {k: dict(v) for k, v in base_doc.items()}
        doc.setdefault("filter", {})["states"] = best
        r = tune(log, doc, progress=(lambda k, n, text: progress(done[0] + k, done[0] + n, f"states {best}: {text}"))
                 if progress is not None else None, **kw)
        results = {**results, "final": r}
    r.doc["filter"] = {"states": best}
    r.candidates = {s: (results[s].neg2ll, results[s].nis) for s in results if s != "final"}
    r.seconds = sum(x.seconds for x in results.values())
    return r


def bias_rw_deg_h(doc_imu) -> np.ndarray:
    """The gyro bias random walk of a tuning [deg/h/√h] (its GM as 2σ²/τ included); for reports."""
    return _rw_from(doc_imu, "gyro")


__all__ = ["DEG_H", "hadamard_white_psd", "hadamard_white_psd_clusters", "white_prior_sigma", "white_noise",
           "innovation_neg2_loglik", "likelihood_interval", "tune", "tune_states", "TuneResult"]
