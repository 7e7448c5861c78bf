"""Initial state for the estimators: from the log's truth, by coarse alignment, from GPS, or as given
in the configuration ([init] latitude/longitude/height/velocity/attitude)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .. import earth, rotation
from ..alignment import coarse_alignment
from ..config import FilterConfig
from ..errors import LogError, UsageError
from ..log import Log
from .base import InitialState

INIT_METHODS = ("truth", "align", "gps", "config")


def has_explicit_state(cfg: FilterConfig) -> bool:
    """True when the configuration gives the initial position ([init] latitude/longitude/height)."""
    p = getattr(cfg, "init_position", None)
    return p is not None and bool(np.all(np.isfinite(p)))


def default_method(log: Log, cfg: FilterConfig | None = None) -> str:
    if cfg is not None and has_explicit_state(cfg):
        return "config"
    if log.truth is not None and len(log.truth):
        return "truth"
    gps = log.gps
    if gps is not None and len(gps):
        if gps.vel is not None and np.any(np.isfinite(gps.vel[:5, 0])):
            if np.nanmax(np.linalg.norm(gps.vel[:5], axis=1)) > 1.0:
                return "gps"
        if not _has_gps_velocity(gps) and cfg is not None:
            # position-only GNSS: moving at the start when the course over the first fixes is defined
            c = first_course(log, cfg, float(log.imu.t[0]), max_start=float(gps.t[0]) + 2.0 * COURSE_WINDOW_S)
            if c is not None:
                return "gps"
    return "align"


def initial_state(log: Log, cfg: FilterConfig, method: str | None) -> InitialState:
    if method is None:
        method = default_method(log, cfg)
        if method == "align" and log.gps is not None and len(log.gps):
            # automatic choice: when the start cannot be aligned (it moves, or no heading source) but
            # the GPS moves, start from the GPS course instead, and say why in the same sentence
            try:
                return _initial_state(log, cfg, "align")
            except LogError as e:
                try:
                    st = _initial_state(log, cfg, "gps")
                except LogError:
                    raise e from None
                st.note = f"{st.note}; not aligned at rest: {getattr(e, 'reason', str(e))}"
                return st
    return _initial_state(log, cfg, method)


def _initial_state(log: Log, cfg: FilterConfig, method: str) -> InitialState:
    if method not in INIT_METHODS:
        raise UsageError(f"unknown --init '{method}' (choose from: {', '.join(INIT_METHODS)})")
    src = log.name
    if method == "config":
        return _from_config(log, cfg)
    if method == "truth":
        tr = log.truth
        if tr is None or not len(tr):
            raise UsageError(f"--init truth: {src} has no truth channel; use --init align or --init gps")
        t0 = max(float(tr.t[0]), float(log.imu.t[0]))
        k = int(np.searchsorted(tr.t, t0 - 1e-9))
        k = min(k, len(tr.t) - 1)
        t0 = float(tr.t[k])
        q = tr.quat[k]
        note = "truth at t=%.3f s" % t0
        if np.any(cfg.attitude_error0 != 0):
            r, p, y = rotation.quat_to_euler(q)
            q = rotation.euler_to_quat(r + cfg.attitude_error0[0], p + cfg.attitude_error0[1], y + cfg.attitude_error0[2])
            note += " + attitude error %s deg" % np.round(np.degrees(cfg.attitude_error0), 3).tolist()
        return InitialState(t0, float(tr.lat[k]), float(tr.lon[k]), float(tr.h[k]), tr.vel[k].astype(float).copy(),
                            np.asarray(q, float), cfg.bias_accel0.copy(), cfg.bias_gyro0.copy(), cfg.sigma0.copy(),
                            "truth", note)
    gps = log.gps
    if gps is None or not len(gps):
        raise LogError(src, None, f"--init {method} needs GPS fixes for the initial position, and the log has none")
    imu = log.imu
    if method == "align":
        return _align(log, cfg, src)
    # gps: position and velocity at the first fix where the course is defined, heading from the
    # course (the GPS velocity, or the course over ground of successive fixes)
    c = first_course(log, cfg, float(imu.t[0]))
    if c is None:
        what = "GPS velocity" if _has_gps_velocity(gps) else "course over ground of successive fixes"
        raise LogError(src, None, f"--init gps: the {what} never shows a ground speed above 1 m/s (and above its "
                       "noise): the log does not move, so it cannot give a heading; use --init align")
    j, v, a_n, sig_v, source = c
    yaw = float(np.arctan2(v[1], v[0]))
    roll, pitch, yaw, tilt_src = _tilt_from_motion(log, j, v, a_n, yaw)
    speed = float(np.hypot(v[0], v[1]))
    sigma = cfg.sigma0.copy()
    sig_a = float(np.max(c[3][3:])) if len(c[3]) > 3 else 0.0
    sigma[6:8] = np.maximum(sigma[6:8], max(np.radians(3.0), math.atan2(sig_a, 9.8)))
    sigma[8] = max(sigma[8], np.radians(5.0), float(np.max(sig_v[:2])) / max(speed, 1e-3))
    sigma[0:3] = np.maximum(sigma[0:3], 2.0)
    sigma[3:6] = np.maximum(sigma[3:6], np.maximum(0.3, sig_v[:3]))
    return InitialState(float(gps.t[j]), float(gps.lat[j]), float(gps.lon[j]), float(gps.h[j]), v,
                        rotation.euler_to_quat(roll, pitch, yaw), cfg.bias_accel0.copy(), cfg.bias_gyro0.copy(),
                        sigma, "gps", f"from the GPS fix at t={gps.t[j]:.3f} s, heading {np.degrees(yaw):.2f} deg from "
                        f"the {source} ({speed:.1f} m/s), roll/pitch {np.degrees(roll):.2f}/{np.degrees(pitch):.2f} deg "
                        f"from {tilt_src}")


def _has_gps_velocity(gps) -> bool:
    return gps.vel is not None and bool(np.any(np.all(np.isfinite(gps.vel), axis=1)))


#: half-width of the window of fixes over which the course over ground (velocity and acceleration)
#: is fitted when the GPS gives no velocity: a quadratic in time per axis, least squares
COURSE_WINDOW_S = 5.0
#: a course is taken when the ground speed is above this and above this many sigmas of its noise
#: (the heading sigma is then below 3 deg)
COURSE_MIN_SPEED = 1.0
COURSE_MIN_SNR = 20.0


def gps_sigma_h(gps, cfg: FilterConfig) -> np.ndarray:
    """(M,) horizontal 1-sigma [m] of each fix: the receiver's (larger of N, E) where it is usable,
    else the configured [gps] sigma_pos."""
    default = float(np.max(cfg.gps_sigma_pos[:2]))
    out = np.full(len(gps.t), default)
    if gps.pos_cov is not None and cfg.use_receiver_cov:
        d = np.maximum(gps.pos_cov[:, 0, 0], gps.pos_cov[:, 1, 1])
        ok = np.isfinite(d) & (d > 0)
        out[ok] = np.sqrt(d[ok])
    return np.maximum(out, np.max(cfg.min_sigma_pos[:2]))


def _local_ned(gps, j0, idx):
    lat0, h0 = float(gps.lat[j0]), float(gps.h[j0])
    rm, rn = earth.radii(lat0)
    return np.stack([(gps.lat[idx] - lat0) * (rm + h0),
                     rotation.wrap_angle(gps.lon[idx] - gps.lon[j0]) * (rn + h0) * math.cos(lat0),
                     -(gps.h[idx] - h0)], axis=1)


def course_fit(gps, j, sig_h, window=COURSE_WINDOW_S):
    """Velocity and acceleration (NED) at fix ``j`` from the positions of the fixes within ``window`` s
    of it: least-squares quadratic per axis. Returns (v (3,), a (3,), sigma (6,) of v and a from the
    fixes' sigma) or None unless fixes fill both sides of the window."""
    t = gps.t
    tj = float(t[j])
    lo, hi = np.searchsorted(t, tj - window - 1e-9), np.searchsorted(t, tj + window + 1e-9)
    idx = np.arange(lo, hi)
    idx = idx[np.isfinite(gps.lat[idx]) & np.isfinite(gps.lon[idx]) & np.isfinite(gps.h[idx])]
    dt = t[idx] - tj
    # both sides of the window filled: a one-sided fit's acceleration is several times noisier (with
    # 2 m fixes at 1 Hz, 4 deg of tilt error against 0.8 deg)
    if (dt < -1e-9).sum() < 2 or (dt > 1e-9).sum() < 2 or dt[0] > -0.8 * window or dt[-1] < 0.8 * window:
        return None
    p = _local_ned(gps, j, idx)
    A = np.stack([np.ones_like(dt), dt, 0.5 * dt * dt], axis=1)
    coef, *_ = np.linalg.lstsq(A, p, rcond=None)
    s = float(np.sqrt(np.mean(np.square(sig_h[idx]))))
    cov = np.linalg.inv(A.T @ A) * s * s
    sv, sa = math.sqrt(cov[1, 1]), math.sqrt(cov[2, 2])
    return coef[1], coef[2], np.array([sv, sv, 2.0 * sv, sa, sa, 2.0 * sa])


def first_course(log: Log, cfg: FilterConfig, t_after: float, max_start: float = math.inf):
    """The first fix at or after ``t_after`` (and not after ``max_start``) whose ground velocity
    defines a course: speed above COURSE_MIN_SPEED and COURSE_MIN_SNR sigmas. From the GPS velocity
    when the log has it, else from the course over ground of the fixes (:func:`course_fit`).
    Returns (j, v (3,), a_n (3,), sigma (3 or 6,), source) or None."""
    gps = log.gps
    if gps is None or not len(gps):
        return None
    cand = np.flatnonzero((gps.t >= t_after - 1e-9) & (gps.t <= max_start + 1e-9) & (gps.t >= log.imu.t[0] - 1e-9))
    if _has_gps_velocity(gps):
        speed = np.linalg.norm(gps.vel[:, :2], axis=1)
        sv = np.full(len(gps.t), float(np.max(cfg.gps_sigma_vel[:2])))
        if gps.vel_cov is not None and cfg.use_receiver_cov:
            d = np.maximum(gps.vel_cov[:, 0, 0], gps.vel_cov[:, 1, 1])
            ok = np.isfinite(d) & (d > 0)
            sv[ok] = np.sqrt(d[ok])
        good = cand[np.isfinite(speed[cand]) & (speed[cand] > np.maximum(COURSE_MIN_SPEED, COURSE_MIN_SNR * sv[cand]))]
        if not len(good):
            return None
        j = int(good[0])
        v = gps.vel[j].astype(float)
        jj = [i for i in (j - 1, j, j + 1) if 0 <= i < len(gps.t) and np.all(np.isfinite(gps.vel[i]))]
        a_n = np.zeros(3)
        if len(jj) >= 2 and gps.t[jj[-1]] > gps.t[jj[0]]:
            a_n = (gps.vel[jj[-1]] - gps.vel[jj[0]]) / (gps.t[jj[-1]] - gps.t[jj[0]])
        return j, v, a_n, np.array([sv[j]] * 3), "GPS velocity"
    sig_h = gps_sigma_h(gps, cfg)
    for j in cand:
        fit = course_fit(gps, int(j), sig_h)
        if fit is None:
            continue
        v, a, sig = fit
        speed = float(np.hypot(v[0], v[1]))
        if speed > max(COURSE_MIN_SPEED, COURSE_MIN_SNR * sig[0]):
            return int(j), np.asarray(v, float), np.asarray(a, float), sig, "course over ground of the fixes"
    return None


def _tilt_from_motion(log: Log, j, v, a_n, yaw):
    """Roll/pitch at fix ``j``: the specific force measured over 1 s around the fix must equal, in NED,
    the acceleration seen by GPS minus gravity (plus Coriolis/transport): align the two exactly and
    put the body x axis as close as possible to the track (scipy's align_vectors, primary vector
    exact). Plain levelling would be off by atan(a/g), 11 deg in the thesis's skidding turn."""
    gps, imu = log.gps, log.imu
    m = (imu.t >= gps.t[j] - 0.5) & (imu.t <= gps.t[j] + 0.5)
    if m.sum() < 2:
        return 0.0, 0.0, yaw, "nothing (no IMU samples around the fix: level assumed)"
    _, dv = imu.increments()
    f_b = dv[m].sum(axis=0) / max(float(np.sum(np.diff(imu.t[m]))), 1e-9)
    lat, h = float(gps.lat[j]), float(gps.h[j])
    w = 2.0 * earth.earth_rate_ned(lat) + earth.transport_rate_ned(lat, h, v)
    f_n = a_n + np.cross(w, v) - earth.gravity_ned(lat, h)
    track = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    from scipy.spatial.transform import Rotation   # only this method needs scipy.spatial (0.5 s to import)

    rot, _ = Rotation.align_vectors([f_n / np.linalg.norm(f_n), track], [f_b / np.linalg.norm(f_b), [1.0, 0.0, 0.0]],
                                    weights=[np.inf, 1.0])
    roll, pitch, yaw = rotation.quat_to_euler(rotation.quat_from_xyzw(rot.as_quat()))
    return float(roll), float(pitch), float(yaw), "the specific force against the GPS acceleration"


#: motion test of the static interval, per 1 s window: the GPS ground speed (when the log has GPS
#: velocity), the displacement of the GPS fixes from the first one (above its noise: a steady turn
#: reads as a constant gyro rate, which the IMU tests below cannot tell from a bias), the change of
#: the window's mean gyro rate from the first window's (a turn or a tilt; the mean itself holds the
#: gyro bias, which for MEMS units is 10-100x the earth rate, so it is not tested), and loose bounds
#: on the gyro and |f| scatter (a parked car with its engine running shows up to ~0.05 rad/s and
#: ~0.15 m/s^2 of vibration: measured on the rtklibexplorer drive).
STATIC_GYRO_STD = 0.1       # rad/s
STATIC_GYRO_MEAN_CHANGE = 0.01   # rad/s
STATIC_ACCEL_STD = 0.5      # m/s^2
STATIC_GPS_SPEED = 0.3      # m/s
#: a fix further than this many sigmas of the difference of two fixes (and at least the floor) from
#: the first fix of the interval means motion
STATIC_GPS_DISPLACEMENT_SIGMAS = 5.0
STATIC_GPS_DISPLACEMENT_MIN = 1.0   # m
MIN_ALIGN_S = 5.0
#: above this heading sigma (from the gyro bias sigma) gyrocompassing tells nothing: the heading
#: must come from the magnetometer, from [init] heading, or from the GPS course once moving
GYROCOMPASS_MAX_SIGMA = np.radians(20.0)


def _static_prefix(log: Log, t_max: float, sig_h: np.ndarray | None = None) -> tuple[np.ndarray, str]:
    """Mask of the IMU samples of the static interval at the start (up to ``t_max`` s), and a
    description of what ended it. ``sig_h``: (M,) horizontal sigma of each GPS fix (the
    displacement test), None = 2 m."""
    imu = log.imu
    t = imu.t
    dth, dv = imu.increments()
    dt = np.diff(t, prepend=t[0] - imu.dt_nominal)
    w = dth / dt[:, None]
    fn = np.linalg.norm(dv / dt[:, None], axis=1)
    t_end = min(float(t[0]) + t_max, float(t[-1]))
    edges = np.arange(float(t[0]), t_end + 1e-9, 1.0)
    if len(edges) < 2 or edges[-1] < t_end - 1e-6:
        edges = np.append(edges, t_end)
    stop, why = t_end, f"the end of the alignment window, {t_end - t[0]:.1f} s"
    gps = log.gps
    p_ok = None
    if gps is not None and len(gps):
        p_ok = np.flatnonzero(np.isfinite(gps.lat) & np.isfinite(gps.lon) & (gps.t >= t[0] - 0.5))
        if sig_h is None:
            sig_h = np.full(len(gps.t), 2.0)
    w_first = None
    for a, b in zip(edges[:-1], edges[1:]):
        m = (t >= a) & (t <= b)
        if m.sum() < 3:
            continue
        gstd = float(np.max(np.std(w[m], axis=0)))
        fstd = float(np.std(fn[m]))
        w_mean = np.mean(w[m], axis=0)
        if w_first is None:
            w_first = w_mean
        dmean = float(np.max(np.abs(w_mean - w_first)))
        moving = None
        if dmean > STATIC_GYRO_MEAN_CHANGE:
            moving = f"mean gyro rate changed by {dmean:.3f} rad/s"
        elif gstd > STATIC_GYRO_STD:
            moving = f"gyro std {gstd:.3f} rad/s"
        elif fstd > STATIC_ACCEL_STD:
            moving = f"|f| std {fstd:.2f} m/s^2"
        if moving is None and gps is not None and gps.vel is not None:
            gm = (gps.t >= a) & (gps.t <= b)
            sp = np.linalg.norm(gps.vel[gm][:, :2], axis=1) if gm.any() else np.empty(0)
            sp = sp[np.isfinite(sp)]
            if len(sp) and float(sp.max()) > STATIC_GPS_SPEED:
                moving = f"GPS speed {float(sp.max()):.2f} m/s"
        if moving is None and p_ok is not None and len(p_ok):
            j0 = int(p_ok[0])
            sel = p_ok[(gps.t[p_ok] >= a - 1e-9) & (gps.t[p_ok] <= b + 1e-9)]
            if len(sel):
                d = np.hypot(*_local_ned(gps, j0, sel)[:, :2].T)
                thr = np.maximum(STATIC_GPS_DISPLACEMENT_MIN,
                                 STATIC_GPS_DISPLACEMENT_SIGMAS * np.hypot(sig_h[sel], sig_h[j0]))
                if np.any(d > thr):
                    k = int(np.argmax(d - thr))
                    moving = (f"the GPS fixes moved {d[k]:.1f} m from the first one, more than their noise "
                              f"allows ({thr[k]:.1f} m)")
        if moving is not None:
            stop, why = a, f"motion at t={a:.1f} s ({moving})"
            break
    return (t <= stop + 1e-9), why


def _no_align(src, reason, advice):
    e = LogError(src, None, f"--init align: {reason}; {advice}")
    e.reason = reason
    return e


def _align(log: Log, cfg: FilterConfig, src) -> InitialState:
    """Static coarse alignment (SPEC §4) over the static interval at the start: levelling from the
    mean specific force; heading by gyrocompassing when the gyro bias sigma allows it, else from the
    magnetometer ([init] declination added), else [init] heading, else from the GPS course once the
    log moves (the levelled attitude carried there by the gyros)."""
    gps = log.gps
    imu = log.imu
    span = float(imu.t[-1] - imu.t[0])
    # at most half the log, so that the filter has something left to run on
    m, why = _static_prefix(log, min(cfg.align_duration, 0.5 * span), gps_sigma_h(gps, cfg))
    dur = float(imu.t[m][-1] - imu.t[0]) if m.any() else 0.0
    if m.sum() < 10 or dur < min(MIN_ALIGN_S, cfg.align_duration):
        raise _no_align(src, f"it needs a static start of at least {MIN_ALIGN_S:g} s and the log moves after "
                        f"{dur:.1f} s ({why})", "use --init gps")
    dth, dv = imu.increments()
    f_mean = dv[m][1:].sum(axis=0) / dur
    w_mean = dth[m][1:].sum(axis=0) / dur
    t0 = float(imu.t[m][-1])
    j = int(np.argmin(np.abs(gps.t - t0)))
    lat, lon, h = float(gps.lat[j]), float(gps.lon[j]), float(gps.h[j])
    g = float(earth.gravity(lat, h))
    f_norm = float(np.linalg.norm(f_mean))
    if abs(f_norm - g) > 0.5:
        raise LogError(src, None, f"--init align: the mean specific force over the static start is {f_norm:.2f} m/s^2, "
                       f"not gravity ({g:.2f}): check the accelerometer units")
    roll, pitch, yaw = coarse_alignment(f_mean, w_mean, lat)
    sigma = cfg.sigma0.copy()
    # SPEC §4: the tilt error is about b_a/g and the heading error about eps_E/(w_ie cos lat), so
    # the attitude P0 follows from the bias uncertainty (a fixed 10 deg let the filter wander)
    sigma[6:8] = np.maximum(np.hypot(sigma[9:11], 0.0) / g, np.radians(0.01))
    sig_gc = float(np.hypot(sigma[12], sigma[13]) / (earth.OMEGA_IE * max(math.cos(lat), 1e-3)))
    heading_note = f"gyrocompassing (sigma {np.degrees(min(sig_gc, np.pi)):.2f} deg from the gyro bias sigma)"
    sigma[8] = float(np.clip(sig_gc, np.radians(0.05), np.radians(60.0)))
    if sig_gc > GYROCOMPASS_MAX_SIGMA:
        heading = getattr(cfg, "init_heading", None)
        decl = float(getattr(cfg, "declination", 0.0) or 0.0)
        mag = log.mag
        mm = None if mag is None else (mag.t >= imu.t[0]) & (mag.t <= t0)
        if heading is not None and math.isfinite(heading):
            yaw = float(heading)
            sigma[8] = max(float(getattr(cfg, "init_heading_sigma", np.radians(5.0))), np.radians(0.05))
            heading_note = f"[init] heading {np.degrees(yaw):.2f} deg (gyro bias too large for gyrocompassing)"
        elif mm is not None and mm.sum() >= 3:
            b = np.mean(mag.field[mm], axis=0)
            yaw = magnetic_heading(b, roll, pitch) + decl
            sigma[8] = max(float(getattr(cfg, "init_heading_sigma", np.radians(5.0))), np.radians(0.05))
            heading_note = (f"magnetometer (declination {np.degrees(decl):.2f} deg; the gyro bias sigma "
                            f"{np.degrees(sig_gc):.0f} deg rules out gyrocompassing)")
        else:
            st = _level_then_course(log, cfg, src, m, dur, roll, pitch, w_mean, sigma, why, sig_gc)
            if st is not None:
                return st
            raise _no_align(src, "the gyro bias sigma ([imu] gyro_turn_on_bias) makes the gyrocompassing heading "
                            f"meaningless (sigma {np.degrees(min(sig_gc, np.pi)):.0f} deg), the log has no "
                            "magnetometer and never moves", "give [init] heading")
    yaw = float(rotation.wrap_angle(yaw))
    return InitialState(t0, lat, lon, h, np.zeros(3), rotation.euler_to_quat(roll, pitch, yaw),
                        cfg.bias_accel0.copy(), cfg.bias_gyro0.copy(), sigma, "align",
                        f"coarse alignment over {dur:.1f} s at rest (until {why}): roll {np.degrees(roll):.2f}, "
                        f"pitch {np.degrees(pitch):.2f}, yaw {np.degrees(yaw):.2f} deg by {heading_note}; sigma tilt "
                        f"{np.degrees(sigma[6]):.3f}, yaw {np.degrees(sigma[8]):.2f} deg")


def _level_then_course(log, cfg, src, m, dur, roll, pitch, w_mean, sigma, why, sig_gc):
    """A static start without a heading source followed by motion: the tilt levelled at rest is
    carried by the gyros (their bias taken as the mean rate at rest: the earth rate it holds is far
    below a MEMS bias) to the first fix where the GPS course is defined, which gives the heading.
    The tilt of C = Rz(psi) Ry(theta) Rx(phi) dC does not depend on psi, so the unknown heading does
    not enter. None when the log never moves."""
    imu, gps = log.imu, log.gps
    k_end = int(np.flatnonzero(m)[-1])
    c = first_course(log, cfg, float(imu.t[k_end]))
    if c is None:
        return None
    j, v, a_n, sig_v, source = c
    tj = float(gps.t[j])
    k1 = int(np.searchsorted(imu.t, tj - 1e-9))
    k1 = min(k1, len(imu.t) - 1)
    dth, _ = imu.increments()
    dts = np.diff(imu.t[k_end:k1 + 1])
    q = rotation.euler_to_quat(roll, pitch, 0.0)
    for i, d in zip(range(k_end + 1, k1 + 1), dts):
        q = rotation.quat_multiply(q, rotation.rotvec_to_quat(dth[i] - w_mean * d))
    q = rotation.quat_normalize(q)
    r1, p1, _ = rotation.quat_to_euler(q)
    yaw = float(np.arctan2(v[1], v[0]))
    qn = rotation.euler_to_quat(float(r1), float(p1), yaw)
    speed = float(np.hypot(v[0], v[1]))
    sigma = sigma.copy()
    sigma[8] = max(sigma[8] if sig_gc <= GYROCOMPASS_MAX_SIGMA else 0.0, np.radians(5.0),
                   float(np.max(sig_v[:2])) / max(speed, 1e-3))
    sigma[0:3] = np.maximum(sigma[0:3], 2.0)
    sigma[3:6] = np.maximum(sigma[3:6], np.maximum(0.3, sig_v[:3]))
    # the gyro bias estimate: the mean rate at rest less the earth rate seen in the body
    cbn0 = rotation.quat_to_dcm(rotation.euler_to_quat(roll, pitch, float(yaw)))
    bg = w_mean - cbn0.T @ earth.earth_rate_ned(float(gps.lat[j]))
    return InitialState(tj, float(gps.lat[j]), float(gps.lon[j]), float(gps.h[j]), np.asarray(v, float).copy(),
                        qn, cfg.bias_accel0.copy(), bg, sigma, "align",
                        f"levelled over {dur:.1f} s at rest (until {why}), then carried by the gyros to the GPS fix "
                        f"at t={tj:.3f} s, where the {source} gives the heading {np.degrees(yaw):.2f} deg "
                        f"({speed:.1f} m/s): roll {np.degrees(r1):.2f}, pitch {np.degrees(p1):.2f} deg; gyro bias "
                        f"from the mean rate at rest")


def _from_config(log: Log, cfg: FilterConfig) -> InitialState:
    """The initial state the configuration gives ([init] latitude, longitude, height, velocity,
    attitude, time), with the [init] sigmas."""
    if not has_explicit_state(cfg):
        raise UsageError("--init config needs [init] latitude, longitude and height (deg, deg, m) in the "
                         "configuration (formats/config.md)")
    lat, lon, h = (float(x) for x in cfg.init_position)
    att = np.asarray(cfg.init_attitude, float)
    vel = np.asarray(cfg.init_velocity, float)
    t0 = float(cfg.init_time) if math.isfinite(cfg.init_time) else float(log.imu.t[0])
    if not (log.imu.t[0] - 1e-9 <= t0 <= log.imu.t[-1]):
        raise UsageError(f"[init] time {t0:g} s is outside the log's IMU record "
                         f"({log.imu.t[0]:g} to {log.imu.t[-1]:g} s)")
    if not np.all(np.isfinite(att)):
        raise UsageError("--init config needs [init] attitude (roll, pitch, yaw in deg) as well as the position")
    sigma = cfg.sigma0.copy()
    return InitialState(t0, lat, lon, h, vel.copy(), rotation.euler_to_quat(*att), cfg.bias_accel0.copy(),
                        cfg.bias_gyro0.copy(), sigma, "config",
                        f"as configured at t={t0:.3f} s: lat {math.degrees(lat):.7f}, lon {math.degrees(lon):.7f} deg, "
                        f"h {h:.3f} m, velocity {np.round(vel, 3).tolist()} m/s, roll/pitch/yaw "
                        f"{np.round(np.degrees(att), 3).tolist()} deg; sigma position "
                        f"{np.round(sigma[0:3], 3).tolist()} m, velocity {np.round(sigma[3:6], 3).tolist()} m/s, "
                        f"attitude {np.round(np.degrees(sigma[6:9]), 3).tolist()} deg")


def perturb_initial_state(init, seed: int):
    """``init`` with a position, velocity and attitude error drawn from N(0, diag(init.sigma[:9]²)) in
    the error-state convention of SPEC §5.1 (δr = D_R(p̂ − p), δv = v̂ − v, Ĉ = Exp(−φ) C). The stream
    is the 4th child of SeedSequence(seed): independent of the generator's IMU, GPS and magnetometer
    streams (children 0-2), so the sensor data of a seed are the same with or without it."""
    rng = np.random.default_rng(np.random.SeedSequence(int(seed)).spawn(4)[3])
    d = rng.standard_normal(9) * np.asarray(init.sigma[:9], dtype=float)
    rm, rn = earth.radii(init.lat)
    lat = init.lat + d[0] / (rm + init.h)
    lon = init.lon + d[1] / ((rn + init.h) * math.cos(init.lat))
    h = init.h - d[2]
    q = rotation.quat_normalize(rotation.quat_multiply(rotation.rotvec_to_quat(-d[6:9]), np.asarray(init.quat)))
    note = (init.note + "; initial error drawn from P0: " +
            f"pos {np.round(d[0:3], 3).tolist()} m, vel {np.round(d[3:6], 4).tolist()} m/s, "
            f"att {np.round(np.degrees(d[6:9]), 4).tolist()} deg")
    return dataclasses.replace(init, lat=float(lat), lon=float(lon), h=float(h),
                               vel=np.asarray(init.vel, dtype=float) + d[3:6], quat=np.asarray(q, dtype=float),
                               note=note)


def magnetic_heading(b_frd, roll, pitch) -> float:
    """Magnetic heading [rad] of the body x axis from the body-frame field (any unit) levelled by roll
    and pitch: psi = atan2(-B_east_level..., B_north_level) (the field's horizontal part points to
    magnetic north)."""
    bx, by, bz = (float(x) for x in b_frd)
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    # horizontal components in the yaw-only frame (rotate body by roll then pitch)
    xh = bx * cp + by * sr * sp + bz * cr * sp
    yh = by * cr - bz * sr
    return math.atan2(-yh, xh)
