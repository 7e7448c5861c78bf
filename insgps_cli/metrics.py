"""Error statistics against truth, NEES/NIS with chi-square bands, GNSS-outage drift (SPEC §5.8, §8).

Everything here runs at the estimator's full rate; only the recording decimates for display.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from . import chisq, earth, rotation
from .estimators.base import Result
from .log import Truth


@dataclass
class ErrorSeries:
    t: np.ndarray
    pos: np.ndarray            # (N, 3) NED m, estimate - truth
    vel: np.ndarray            # (N, 3) m/s
    att: np.ndarray            # (N, 3) roll/pitch/yaw error, rad, wrapped
    phi: np.ndarray            # (N, 3) phi-angle attitude error (SPEC §5.1), rad
    sigma_pos: np.ndarray | None = None
    sigma_vel: np.ndarray | None = None
    sigma_att: np.ndarray | None = None     # Euler-angle sigma, rad (M P_phiphi M^T)
    bias_accel: np.ndarray | None = None    # estimate - truth
    bias_gyro: np.ndarray | None = None
    sigma_bias_accel: np.ndarray | None = None
    sigma_bias_gyro: np.ndarray | None = None
    nees_t: np.ndarray | None = None
    nees: np.ndarray | None = None
    nees_blocks: dict | None = None
    nees_bounds: tuple | None = None
    nees_dof: int = 15
    # the 21/27-state filters' scale factors and misalignments (error_model layout from state 15):
    # estimate - truth (None without the generator's truth of them) and their sigma
    imu_errors: np.ndarray | None = None
    sigma_imu_errors: np.ndarray | None = None
    # True for a copy whose full-rate series were already strided for display
    # (recording.decimate_errors); the statistics are always computed on the full-rate series
    display_strided: bool = False


def truth_at(truth: Truth, t: np.ndarray):
    """Truth interpolated to times t (inside its span): linear in lat/lon/h/v/biases, slerp for attitude.
    Returns (mask of usable t, dict of arrays for t[mask])."""
    t = np.asarray(t, dtype=float)
    m = (t >= truth.t[0] - 1e-9) & (t <= truth.t[-1] + 1e-9)
    tt = np.clip(t[m], truth.t[0], truth.t[-1])
    idx = np.searchsorted(truth.t, tt)
    exact = (idx < len(truth.t)) & (np.abs(truth.t[np.minimum(idx, len(truth.t) - 1)] - tt) < 1e-9)
    out = {}
    if np.all(exact):
        i = idx
        if len(idx) and idx[-1] - idx[0] == len(idx) - 1 and (len(idx) < 2 or bool(np.all(np.diff(idx) == 1))):
            i = slice(int(idx[0]), int(idx[-1]) + 1)     # the same epochs in order: views, not copies
        out = {"lat": truth.lat[i], "lon": truth.lon[i], "h": truth.h[i], "vel": truth.vel[i], "quat": truth.quat[i],
               "bias_accel": None if truth.bias_accel is None else truth.bias_accel[i],
               "bias_gyro": None if truth.bias_gyro is None else truth.bias_gyro[i]}
        return m, out
    lin = lambda y: np.stack([np.interp(tt, truth.t, y[:, j]) for j in range(y.shape[1])], axis=1)  # noqa: E731
    out["lat"] = np.interp(tt, truth.t, truth.lat)
    out["lon"] = np.interp(tt, truth.t, np.unwrap(truth.lon))
    out["h"] = np.interp(tt, truth.t, truth.h)
    out["vel"] = lin(truth.vel)
    from scipy.spatial.transform import Rotation, Slerp   # here: 0.5 s of imports the exact-epoch path never needs

    slerp = Slerp(truth.t, Rotation.from_quat(rotation.quat_to_xyzw(truth.quat)))
    out["quat"] = rotation.quat_from_xyzw(slerp(tt).as_quat())
    out["bias_accel"] = None if truth.bias_accel is None else lin(truth.bias_accel)
    out["bias_gyro"] = None if truth.bias_gyro is None else lin(truth.bias_gyro)
    return m, out


def position_error_ned(lat, lon, h, lat_ref, lon_ref, h_ref):
    """D_R (p_est - p_ref) in NED metres (SPEC §5.1 definition of dr)."""
    rm, rn = earth.radii(lat_ref)
    dlon = rotation.wrap_angle(lon - lon_ref)
    return np.stack([(lat - lat_ref) * (rm + h_ref), dlon * (rn + h_ref) * np.cos(lat_ref), -(h - h_ref)], axis=-1)


def _kernels(jit: bool | None = None):
    """The passes of :mod:`._metrics_kernel` (error series, summary reductions) as a namespace:
    compiled (``jit`` None = when numba is available and INSGPS_NO_JIT is not set, see
    :func:`.estimators.ekf.use_jit`; True = compiled, fails without numba) or the same functions as
    plain Python (``jit`` False)."""
    if jit is None:
        from .estimators.ekf import use_jit

        jit = use_jit()
    from types import SimpleNamespace

    from . import _jit, _metrics_kernel as K

    names = ("error_rows", "abs_stats", "norm_stats", "ratio_stats", "euler_rows")
    return SimpleNamespace(compiled=bool(jit), **{n: getattr(K, n) if jit else _jit.pure(getattr(K, n)) for n in names})


def error_series(res: Result, truth: Truth, jit: bool | None = None) -> ErrorSeries | None:
    """Errors of ``res`` against ``truth`` at every epoch of ``res`` inside the truth's span.
    ``jit``: None = the compiled pass when numba is available, False = the same pass as plain Python."""
    m, tr = truth_at(truth, res.t)
    if not np.any(m):
        return None
    tr["sensor_errors"] = getattr(truth, "sensor_errors", None)
    return _error_series_compiled(_kernels(jit).error_rows, res, m, tr)


def n_imu_states(res: Result) -> int:
    """The IMU error states of an EKF result (15, 21, 27; 15 for every other estimator)."""
    return int((res.meta or {}).get("states", 15) or 15)


def imu_state_truth(sensor: dict, n_imu: int) -> np.ndarray:
    """The generator's values of the states 15 .. n_imu-1 (error_model's layout): gyro scale factors,
    accelerometer scale factors, the misalignment entries MISALIGN_ENTRIES."""
    from .estimators.error_model import MISALIGN_ENTRIES

    mis = (np.asarray(sensor["misalign_gyro"], dtype=float), np.asarray(sensor["misalign_accel"], dtype=float))
    v = np.concatenate([np.asarray(sensor["scale_gyro"], float), np.asarray(sensor["scale_accel"], float),
                        [mis[k][i, j] for k, i, j in MISALIGN_ENTRIES]])
    return v[:n_imu - 15]


def _state_biases(res: Result, sel, tr, n_imu):
    """For a 21/27-state result with the generator's truth: (truth of the additive bias states (accel,
    gyro) at the epochs, imu_errors estimate - truth). The truth's bias is the total systematic error
    b + (S + M) x of each output; the filter's bias states exclude what it estimates as scale factor
    (and misalignment): b_state = total - diag(x) S - M^ x, M^ the estimated entries of M, x the compensated rate / specific force
    (= the true one to first order; the filter's per-epoch "imu_rates"). None when they are missing."""
    sensor = tr.get("sensor_errors")
    extra = res.extra or {}
    if sensor is None or "imu_errors" not in extra or "imu_rates" not in extra or tr["bias_accel"] is None:
        return None
    from .estimators.error_model import MISALIGN_ENTRIES

    u = sel(extra["imu_rates"])
    w, f = u[:, 0:3], u[:, 3:6]
    truth_x = imu_state_truth(sensor, n_imu)
    bg = tr["bias_gyro"] - w * truth_x[0:3]
    ba = tr["bias_accel"] - f * truth_x[3:6]
    if n_imu >= 27:
        mis = np.zeros((2, 3, 3))
        for k, (sen, i, j) in enumerate(MISALIGN_ENTRIES):
            mis[sen, i, j] = truth_x[6 + k]
        bg = bg - w @ mis[0].T
        ba = ba - f @ mis[1].T
    return ba, bg, sel(extra["imu_errors"]) - truth_x


#: rows below which the compiled pass runs in the calling thread only
THREAD_MIN_ROWS = 200_000


def _rows_in_threads(kernel, n, args):
    """kernel(*args) over rows [0, n), split in halves on two threads when n is large (the kernel is
    compiled with nogil; every row is independent, so the result is the same as one call)."""
    workers = min(2, os.cpu_count() or 1)
    if n < THREAD_MIN_ROWS or workers < 2:
        kernel(*args)
        return
    from concurrent.futures import ThreadPoolExecutor

    cuts = [0, n // 2, n]

    def part(a, b):
        # every per-row array is cut; an empty one (no covariance: cov_att and sig_att) is passed as is
        kernel(*(x[a:b] if len(x) == n else x for x in args))

    with ThreadPoolExecutor(workers) as ex:
        list(ex.map(part, cuts[:-1], cuts[1:]))


def _error_series_compiled(kernel, res: Result, m, tr) -> ErrorSeries:
    """error_series through the pass of :mod:`._metrics_kernel` (``kernel``: error_rows, compiled or not)."""
    allm = bool(m.all())
    sel = (lambda a: a) if allm else (lambda a: a[m])   # noqa: E731
    n = int(m.sum())
    pos, vel, att, phi = (np.empty((n, 3)) for _ in range(4))
    with_cov = res.sigma is not None and res.cov_att is not None
    sig_att = np.empty((n, 3)) if with_cov else np.empty((0, 3))
    cov = sel(res.cov_att) if with_cov else np.empty((0, 3, 3))
    c = np.ascontiguousarray
    args = (c(sel(res.lat)), c(sel(res.lon)), c(sel(res.h)), c(sel(res.vel)), c(sel(res.quat)),
            c(tr["lat"]), c(tr["lon"]), c(tr["h"]), c(tr["vel"]), c(tr["quat"]), c(cov), pos, vel, att, phi, sig_att)
    _rows_in_threads(kernel, n, args)
    es = ErrorSeries(t=res.t[m], pos=pos, vel=vel, att=att, phi=phi)
    if res.sigma is not None:
        sig = sel(res.sigma)
        es.sigma_pos, es.sigma_vel = sig[:, 0:3], sig[:, 3:6]          # views: no full-rate copies
        es.sigma_bias_accel, es.sigma_bias_gyro = sig[:, 9:12], sig[:, 12:15]
        del sig
        if with_cov:
            es.sigma_att = sig_att
    n_imu = n_imu_states(res)
    sb = _state_biases(res, sel, tr, n_imu) if n_imu > 15 else None
    if sb is not None:
        es.bias_accel = sel(res.bias_accel) - sb[0]
        es.bias_gyro = sel(res.bias_gyro) - sb[1]
        es.imu_errors = sb[2]
    else:
        if res.bias_accel is not None and tr["bias_accel"] is not None:
            es.bias_accel = sel(res.bias_accel) - tr["bias_accel"]
        if res.bias_gyro is not None and tr["bias_gyro"] is not None:
            es.bias_gyro = sel(res.bias_gyro) - tr["bias_gyro"]
    if n_imu > 15 and res.sigma is not None and res.sigma.shape[1] >= n_imu:
        es.sigma_imu_errors = sel(res.sigma)[:, 15:n_imu]
    if res.p_update is not None and len(res.p_update) and es.bias_accel is not None and es.bias_gyro is not None:
        _nees(es, res)
    return es


#: rows per block of the Euler-angle sigma (bounds the (n, 3, 3) temporaries)
SIGMA_BLOCK = 1 << 15


def _sigma_euler(pitch, yaw, cov_att, m):
    """(For the export, vectorised.) sqrt(diag(M P_phiphi M^T)) of the rows ``m`` of ``cov_att``, block by block (each row on its
    own: the same numbers as one full-size product)."""
    idx = np.flatnonzero(m)
    n = len(idx)
    out = np.empty((n, 3))
    full = n == len(cov_att)
    for a in range(0, n, SIGMA_BLOCK):
        b = min(n, a + SIGMA_BLOCK)
        M = rotation.phi_to_euler_error_matrix(pitch[a:b], yaw[a:b])
        P = cov_att[a:b] if full else cov_att[idx[a:b]]
        pe = M @ P @ np.swapaxes(M, -1, -2)
        out[a:b] = np.sqrt(np.maximum(np.diagonal(pe, axis1=-2, axis2=-1), 0.0))
    return out


def nees_dof(es: ErrorSeries, res: Result) -> int:
    """The NEES's degrees of freedom: every IMU error state of the filter when the truth of its scale
    factors / misalignments is known (es.imu_errors), else the 15 of SPEC §5.1 (a 21/27-state filter
    without that truth: the 9 navigation states)."""
    n_imu = n_imu_states(res)
    if n_imu == 15:
        return 15
    return n_imu if es.imu_errors is not None else 9


def state_errors(es: ErrorSeries, res: Result, full_p: bool = False):
    """(t, idx of es rows, e (M, dof), P (M, dof, dof)) at the update epochs, P after the update/reset:
    the true error in the state's own convention (SPEC §8: dr, dv, phi, b - b^ and, for 21/27 states,
    the scale factors and misalignments truth - estimate); None when there is none. ``full_p``: P of
    every state (aiding states after the IMU ones), not only those of e."""
    if res.p_update_t is None or res.p_update is None or not len(res.p_update):
        return None
    idx = np.searchsorted(es.t, res.p_update_t - 1e-9)
    ok = (idx < len(es.t))
    idx = idx[ok]
    ok2 = np.abs(es.t[idx] - res.p_update_t[ok]) < 1e-6
    idx = idx[ok2]
    P = res.p_update[ok][ok2]
    dof = nees_dof(es, res)
    if dof == 9:
        e = np.concatenate([es.pos[idx], es.vel[idx], es.phi[idx]], axis=1)
    else:
        parts = [es.pos[idx], es.vel[idx], es.phi[idx], -es.bias_accel[idx], -es.bias_gyro[idx]]
        if dof > 15:
            parts.append(-es.imu_errors[idx])
        e = np.concatenate(parts, axis=1)
    return es.t[idx], idx, e, (P if full_p else P[:, :dof, :dof])


#: NEES blocks beyond the navigation states (index ranges in the state layout, SPEC §5.1, error_model)
IMU_BLOCKS = (("biases", 9, 15), ("scale_factors", 15, 21), ("misalignment", 21, 27))


def _nees(es: ErrorSeries, res: Result):
    """NEES at the update epochs with P after the update/reset (SPEC §8)."""
    se = state_errors(es, res)
    if se is None:
        return
    t, idx, e, P = se
    dof = e.shape[1]
    blocks = {"total": slice(0, dof), "position": slice(0, 3), "velocity": slice(3, 6), "attitude": slice(6, 9)}
    for name, a, b in IMU_BLOCKS:
        if b <= dof:
            blocks[name] = slice(a, b)
    out = {}
    for name, sl in blocks.items():
        Pb = P[:, sl, sl]
        eb = e[:, sl]
        out[name] = np.einsum("ni,ni->n", eb, np.linalg.solve(Pb, eb[..., None])[..., 0])
    es.nees_t = t
    es.nees = out["total"]
    es.nees_blocks = out
    es.nees_bounds = chi2_band(dof, 1)
    es.nees_dof = dof


def effective_sample_size(x, mean=None) -> float:
    """Effective number of independent samples of the time average of the series ``x`` (finite
    values in time order): N / tau, tau = 1 + 2 sum_k rho_k the integrated autocorrelation time,
    estimated by Geyer's initial monotone sequence (pairs rho_2k + rho_2k+1 summed while positive,
    made non-increasing; Geyer 1992, the estimator of MCMC effective sample sizes). The
    autocovariance is taken about ``mean`` when given (a known mean), else about the sample mean.
    Between 1 and N."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    n = len(x)
    if n < 4:
        return float(n)
    d = x - (x.mean() if mean is None else float(mean))
    if not np.dot(d, d) > 0:
        return float(n)
    m = 1 << int(np.ceil(np.log2(2 * n)))
    f = np.fft.rfft(d, m)
    acov = np.fft.irfft(f * np.conj(f), m)[:n]
    rho = acov / acov[0]
    npair = n // 2
    g = rho[0:2 * npair:2] + rho[1:2 * npair:2]
    neg = np.flatnonzero(g <= 0)
    g = np.minimum.accumulate(g[:int(neg[0]) if len(neg) else npair])
    tau = max(-1.0 + 2.0 * float(np.sum(g)), 1.0 / n)
    return float(min(max(n / tau, 1.0), n))


def time_mean_band(x, dof, p=0.95):
    """(low, high, n_eff): the two-sided band of the time average of one run's chi-square(dof)
    statistic (NEES) whose epochs are correlated. The average of N epochs carries the information
    of n_eff independent ones, so its band is that of an average of n_eff independent
    chi-square(dof) variables: chi2.ppf(., dof n_eff) / n_eff (mean dof, variance 2 dof / n_eff).

    n_eff = :func:`effective_sample_size` of the deviations from ``dof``, the mean under the
    hypothesis tested (a consistent filter). About the run's own mean instead, the error components
    slower than the run (bias and heading errors: nearly constant over a few minutes) look like
    noise: single-run estimates of 5-23 where the spread of a consistent campaign's per-run means
    says 1.6, and 14 of its 25 runs outside. About dof, a persistent deviation lengthens tau, so the
    band is valid (coverage 94.5 % over AR(1) runs) at a cost in power: a filter 1.5 times
    optimistic on such a run stays inside 62 % of the time, 2 times: 0 %. The campaign verdict
    (insgps montecarlo) is the powerful test. Counting every epoch as independent (n_eff = N, the
    old band) held 8 of 50 runs of a consistent campaign."""
    ne = effective_sample_size(x, mean=dof)
    lo, hi = chi2_band(dof, ne, p)
    return lo, hi, ne


def chi2_band(dof, n_avg=1, p=0.95):
    """Two-sided band of an average of n_avg chi-square(dof) variables (SPEC §8)."""
    a = (1.0 - p) / 2.0
    return (float(chisq.ppf(a, dof * n_avg) / n_avg), float(chisq.ppf(1.0 - a, dof * n_avg) / n_avg))


#: the axes of the KF-GINS Table 2 statistic (:func:`kfgins_table2`) and their units
TABLE2_AXES = (("north_m", "max_north"), ("east_m", "max_east"), ("horizontal_m", "max_horizontal"),
               ("height_m", "max_height"), ("roll_deg", "max_roll"), ("pitch_deg", "max_pitch"),
               ("yaw_deg", "max_yaw"))


def window_drift(t, pos_err, windows, att_err=None, t_end=None) -> list[dict]:
    """Per outage window [a, b): the largest error of the coasting solution at the epochs
    ``a <= t < b`` (the fixes of [a, b) are removed; the one at b is the first returning fix).
    A window that reaches ``t_end`` (the end of the solution; default the last ``t``) was cut short
    by the end of the log: its row says ``cut_short`` and :func:`kfgins_table2` leaves it out.

    ``pos_err`` (N, 3) NED [m], ``att_err`` (N, 3) roll/pitch/yaw [rad] or None. Each row: start, end,
    epochs, max |N|, |E|, horizontal, |D| (height), 3-D norm [m], the horizontal error at the last
    epoch, and with attitude max |roll|, |pitch|, |yaw| [deg]. Non-finite epochs are left out; a
    window without a finite epoch gives no row."""
    t = np.asarray(t, dtype=float)
    if t_end is None:
        t_end = float(t[-1]) if len(t) else -np.inf
    rows = []
    for (a, b) in windows:
        i0, i1 = np.searchsorted(t, a, "left"), np.searchsorted(t, b, "left")
        e = np.asarray(pos_err[i0:i1], dtype=float)
        ok = np.all(np.isfinite(e), axis=1)
        if not ok.any():
            continue
        e = e[ok]
        hor = np.hypot(e[:, 0], e[:, 1])
        r = {"start": float(a), "end": float(b), "epochs": int(ok.sum()),
             "max_north": float(np.abs(e[:, 0]).max()), "max_east": float(np.abs(e[:, 1]).max()),
             "max_horizontal": float(hor.max()), "max_height": float(np.abs(e[:, 2]).max()),
             "max_3d": float(np.sqrt(np.einsum("ij,ij->i", e, e)).max()), "final_horizontal": float(hor[-1]),
             "cut_short": bool(b >= t_end - 1e-9)}
        if att_err is not None:
            d = np.abs(np.degrees(np.asarray(att_err[i0:i1], dtype=float)[ok]))
            fin = np.isfinite(d)
            for j, k in enumerate(("max_roll", "max_pitch", "max_yaw")):
                r[k] = float(d[fin[:, j], j].max()) if fin[:, j].any() else None
        rows.append(r)
    return rows


def kfgins_table2(rows) -> dict:
    """The outage statistic of KF-GINS (Tang et al. 2023, Table 2; i2Nav's OutageStatistic.m): the
    maximum error of each outage, then the RMS over the outages, per axis: north, east,
    horizontal, height [m], roll, pitch, yaw [deg] (None when no row has the axis), and
    ``3d_m`` = hypot(horizontal RMS, height RMS) as the paper's 3D column (0.647 and 0.587 give
    0.874). ``rms_max_3d_norm_m`` is a different number: the RMS over the outages of the maximum
    of the 3-D error norm (never above ``3d_m``). Windows cut short by the end of the log
    (``cut_short``) are left out of every RMS and counted in ``cut_short``."""
    short = sum(1 for r in rows if r.get("cut_short"))
    rows = [r for r in rows if not r.get("cut_short")]
    out = {"outages": len(rows), "cut_short": short}
    if not rows:
        return out

    def rms(key):
        v = [r[key] for r in rows if r.get(key) is not None]
        return float(np.sqrt(np.mean(np.square(v)))) if v else None

    for name, key in TABLE2_AXES:
        out[name] = rms(key)
    out["3d_m"] = float(np.hypot(out["horizontal_m"], out["height_m"]))
    out["rms_max_3d_norm_m"] = rms("max_3d")
    return out


def antenna_position(res: Result, t, lever_arm):
    """(lat, lon, h) at times ``t`` of the point ``lever_arm`` (F, R, D body metres) away from the
    solution's IMU: p + C_b^n l, the attitude of the nearest epoch (a rotation within half an IMU
    step moves a 1 m arm by well under a millimetre)."""
    t = np.asarray(t, dtype=float)
    lat, lon, h = np.interp(t, res.t, res.lat), np.interp(t, res.t, res.lon), np.interp(t, res.t, res.h)
    la = np.asarray(lever_arm, dtype=float)
    if not np.any(la):
        return lat, lon, h
    k = np.clip(np.searchsorted(res.t, t), 0, len(res.t) - 1)
    km = np.clip(k - 1, 0, len(res.t) - 1)
    k = np.where(np.abs(res.t[km] - t) < np.abs(res.t[k] - t), km, k)
    d = np.einsum("nij,j->ni", rotation.quat_to_dcm(res.quat[k]), la)     # NED offset of the antenna
    rm, rn = earth.radii(lat)
    return lat + d[:, 0] / (rm + h), lon + d[:, 1] / ((rn + h) * np.cos(lat)), h - d[:, 2]


def outage_drift(res: Result, windows, ref_t, ref_lat, ref_lon, ref_h, es: ErrorSeries | None = None,
                 lever_arm=None, t_end=None):
    """Drift in each outage window (:func:`window_drift`) and the KF-GINS Table 2 statistic over them
    (:func:`kfgins_table2`). With an error series against truth (``es``) the errors are those at the
    estimator's epochs, attitude included; else the solution is interpolated to the reference
    points (the held-back fixes) inside each window, position only, at the point those fixes
    measure: the antenna, ``lever_arm`` (F, R, D) from the IMU (:func:`antenna_position`). ``t_end``:
    the end of the solution (default the last epoch of ``res``; a window reaching it is cut short)."""
    t_end = float(res.t[-1]) if t_end is None else float(t_end)
    if es is not None:
        rows = window_drift(es.t, es.pos, windows, es.att, t_end=t_end)
    else:
        ref_t = np.asarray(ref_t, dtype=float)
        inside = (ref_t >= res.t[0]) & (ref_t <= res.t[-1])
        tt = ref_t[inside]
        lat, lon, h = antenna_position(res, tt, np.zeros(3) if lever_arm is None else lever_arm)
        e = position_error_ned(lat, lon, h, np.asarray(ref_lat)[inside], np.asarray(ref_lon)[inside],
                               np.asarray(ref_h)[inside])
        rows = window_drift(tt, e, windows, t_end=t_end)
    return {"windows": rows, "kfgins_table2": kfgins_table2(rows)}


def _stats(x):
    """RMS and max |x| over the finite values of a 1-D array (score's tables; vectorised)."""
    x = np.ascontiguousarray(x, dtype=float)
    fin = np.isfinite(x)
    if not fin.all():
        x = x[fin]                 # e.g. an estimator whose position starts at the first GPS fix
    if not len(x):
        return {"rms": float("nan"), "max": float("nan")}
    return {"rms": float(np.sqrt(np.dot(x, x) / len(x))), "max": float(max(x.max(), -x.min()))}


def _moments(acc) -> dict:
    """{"rms", "max"} from a row (sum of squares, max |x|, count) of the reductions."""
    ss, mx, cnt = (float(v) for v in acc)
    if not cnt:
        return {"rms": float("nan"), "max": float("nan")}
    return {"rms": float(np.sqrt(ss / cnt)), "max": mx}


def _stays_below(t, x, thr):
    """(first time x < thr, first time after which x < thr until the end); None when never."""
    ok = np.isfinite(x) & (x < thr)
    first = float(t[np.argmax(ok)]) if ok.any() else None
    if not ok[-1]:
        return first, None
    bad = np.flatnonzero(~ok)
    return first, float(t[0] if not len(bad) else t[bad[-1] + 1])


def attitude_convergence(es: ErrorSeries, threshold_deg=1.0, steady_from=None) -> dict:
    """Convergence of the attitude error: the first time the total attitude error (rotation angle
    |phi|) drops below ``threshold_deg`` and the time after which it stays below (also per Euler
    axis); the RMS / max roll, pitch, yaw errors from ``steady_from`` [s] on (default: the time it
    stays below the threshold, else the second half of the run)."""
    t = es.t
    ang = np.degrees(np.linalg.norm(es.phi, axis=1))
    att = np.degrees(np.abs(es.att))
    first, stays = _stays_below(t, ang, threshold_deg)
    axes = [_stays_below(t, att[:, i], threshold_deg)[1] for i in range(3)]
    if steady_from is None:
        steady_from = stays if stays is not None else float(t[0] + 0.5 * (t[-1] - t[0]))
    m = t >= steady_from
    a = att[m]
    return {"threshold_deg": float(threshold_deg), "first_below_s": first, "stays_below_s": stays,
            "stays_below_axes_s": axes, "steady_from_s": float(steady_from),
            "steady_rms_deg": np.sqrt(np.nanmean(a ** 2, axis=0)).tolist() if len(a) else [float("nan")] * 3,
            "steady_max_deg": np.nanmax(a, axis=0).tolist() if len(a) else [float("nan")] * 3,
            "steady_angle_max_deg": float(np.nanmax(ang[m])) if len(a) else float("nan")}


def summarize(res: Result, es: ErrorSeries | None, jit: bool | None = None) -> dict:
    """The numbers of the terminal table and of --summary-json for one estimator: its whole run fed
    once to the running accumulators of :mod:`.statistics` (the streaming replay feeds them chunk by
    chunk). ``jit``: None = the compiled reductions when numba is available, False = numpy."""
    from .statistics import RunningSummary

    acc = RunningSummary(res.name, jit=jit)
    acc.add(res, es)
    return acc.summary(res.meta, res.innovations)
