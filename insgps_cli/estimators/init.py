"""Initial state for the estimators: from the log's truth, by coarse alignment, or from GPS."""

from __future__ import annotations

import math

import numpy as np

from .. import earth, rotation
from ..alignment import coarse_alignment
from ..config import FilterConfig
from ..errors import LogError, UsageError
from ..log import Log
from .base import InitialState

INIT_METHODS = ("truth", "align", "gps")


def default_method(log: Log) -> str:
    if log.truth is not None and len(log.truth):
        return "truth"
    if log.gps is not None and log.gps.vel is not None and len(log.gps) and \
            np.nanmax(np.linalg.norm(log.gps.vel[:5], axis=1)) > 1.0:
        return "gps"
    return "align"


def initial_state(log: Log, cfg: FilterConfig, method: str | None) -> InitialState:
    if method is None:
        method = default_method(log)
        if method == "align" and log.gps is not None and log.gps.vel is not None:
            # automatic choice: when the static start cannot give an attitude (too short, or no
            # heading source) but the GPS moves later, start from the GPS course instead, and say so
            try:
                return _initial_state(log, cfg, "align")
            except LogError as e:
                try:
                    st = _initial_state(log, cfg, "gps")
                except LogError:
                    raise e from None
                why = str(e).split(": ", 1)[-1].replace("--init align: ", "")
                st.note = f"{st.note} (align impossible: {why})"
                return st
    return _initial_state(log, cfg, method)


def _initial_state(log: Log, cfg: FilterConfig, method: str) -> InitialState:
    if method not in INIT_METHODS:
        raise UsageError(f"unknown --init '{method}' (choose from: {', '.join(INIT_METHODS)})")
    src = log.name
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
    # gps: position and velocity from the first fix with a velocity, heading from the velocity
    if gps.vel is None:
        raise LogError(src, None, "--init gps needs GPS velocity (the heading comes from it); use --init align")
    speed = np.linalg.norm(gps.vel[:, :2], axis=1)
    ok = np.flatnonzero(np.isfinite(speed) & (speed > 1.0) & (gps.t >= imu.t[0]))
    if not len(ok):
        raise LogError(src, None, "--init gps: the GPS never reports a ground speed above 1 m/s")
    j = int(ok[0])
    v = gps.vel[j].astype(float)
    yaw = float(np.arctan2(v[1], v[0]))
    # roll/pitch: the specific force measured over 1 s around the fix must equal, in NED, the
    # acceleration seen by GPS minus gravity (plus Coriolis/transport): align the two exactly and
    # put the body x axis as close as possible to the track (scipy's align_vectors, primary vector
    # exact). Plain levelling would be off by atan(a/g), 11 deg in the thesis's skidding turn.
    m = (imu.t >= gps.t[j] - 0.5) & (imu.t <= gps.t[j] + 0.5)
    roll = pitch = 0.0
    if m.sum() >= 2:
        _, dv = imu.increments()
        f_b = dv[m].sum(axis=0) / max(float(np.sum(np.diff(imu.t[m]))), 1e-9)
        jj = [i for i in (j - 1, j, j + 1) if 0 <= i < len(gps.t) and np.all(np.isfinite(gps.vel[i]))]
        a_n = np.zeros(3)
        if len(jj) >= 2 and gps.t[jj[-1]] > gps.t[jj[0]]:
            a_n = (gps.vel[jj[-1]] - gps.vel[jj[0]]) / (gps.t[jj[-1]] - gps.t[jj[0]])
        lat, h = float(gps.lat[j]), float(gps.h[j])
        w = 2.0 * earth.earth_rate_ned(lat) + earth.transport_rate_ned(lat, h, v)
        f_n = a_n + np.cross(w, v) - earth.gravity_ned(lat, h)
        track = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        from scipy.spatial.transform import Rotation   # only this method needs scipy.spatial (0.5 s to import)

        rot, _ = Rotation.align_vectors([f_n / np.linalg.norm(f_n), track], [f_b / np.linalg.norm(f_b), [1.0, 0.0, 0.0]],
                                        weights=[np.inf, 1.0])
        roll, pitch, yaw = rotation.quat_to_euler(rotation.quat_from_xyzw(rot.as_quat()))
        roll, pitch, yaw = float(roll), float(pitch), float(yaw)
    sigma = cfg.sigma0.copy()
    sigma[6:8] = np.maximum(sigma[6:8], np.radians(3.0))
    sigma[8] = max(sigma[8], np.radians(5.0))
    sigma[0:3] = np.maximum(sigma[0:3], 2.0)
    sigma[3:6] = np.maximum(sigma[3:6], 0.3)
    return InitialState(float(gps.t[j]), float(gps.lat[j]), float(gps.lon[j]), float(gps.h[j]), v,
                        rotation.euler_to_quat(roll, pitch, yaw), cfg.bias_accel0.copy(), cfg.bias_gyro0.copy(),
                        sigma, "gps", f"GPS fix at t={gps.t[j]:.3f} s, heading {np.degrees(yaw):.2f} deg from "
                        f"GPS velocity, roll/pitch {np.degrees(roll):.2f}/{np.degrees(pitch):.2f} deg from the specific force "
                        "against the GPS acceleration")


#: motion test of the static interval, per 1 s window: the GPS ground speed (when the log has GPS
#: velocity), the change of the window's mean gyro rate from the first window's (a turn or a tilt;
#: the mean itself holds the gyro bias, which for MEMS units is 10-100x the earth rate, so it is not
#: tested), and loose bounds on the gyro and |f| scatter (a parked car with its engine running shows
#: up to ~0.05 rad/s and ~0.15 m/s^2 of vibration: measured on the rtklibexplorer drive).
STATIC_GYRO_STD = 0.1       # rad/s
STATIC_GYRO_MEAN_CHANGE = 0.01   # rad/s
STATIC_ACCEL_STD = 0.5      # m/s^2
STATIC_GPS_SPEED = 0.3      # m/s
MIN_ALIGN_S = 5.0
#: above this heading sigma (from the gyro bias sigma) gyrocompassing tells nothing: the heading
#: must come from the magnetometer or from [init] heading
GYROCOMPASS_MAX_SIGMA = np.radians(20.0)


def _static_prefix(log: Log, t_max: float) -> tuple[np.ndarray, str]:
    """Mask of the IMU samples of the static interval at the start (up to ``t_max`` s), and a
    description of what ended it."""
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
        elif gps is not None and gps.vel is not None:
            gm = (gps.t >= a) & (gps.t <= b)
            sp = np.linalg.norm(gps.vel[gm][:, :2], axis=1) if gm.any() else np.empty(0)
            sp = sp[np.isfinite(sp)]
            if len(sp) and float(sp.max()) > STATIC_GPS_SPEED:
                moving = f"GPS speed {float(sp.max()):.2f} m/s"
        if moving is not None:
            stop, why = a, f"motion at t={a:.1f} s ({moving})"
            break
    return (t <= stop + 1e-9), why


def _align(log: Log, cfg: FilterConfig, src) -> InitialState:
    """Static coarse alignment (SPEC §4) over the static interval at the start: levelling from the
    mean specific force; heading by gyrocompassing when the gyro bias sigma allows it, else from the
    magnetometer ([init] declination added), else [init] heading."""
    gps = log.gps
    imu = log.imu
    span = float(imu.t[-1] - imu.t[0])
    # at most half the log, so that the filter has something left to run on
    m, why = _static_prefix(log, min(cfg.align_duration, 0.5 * span))
    dur = float(imu.t[m][-1] - imu.t[0]) if m.any() else 0.0
    if m.sum() < 10 or dur < min(MIN_ALIGN_S, cfg.align_duration):
        raise LogError(src, None, f"--init align needs a static start of at least {MIN_ALIGN_S:g} s; the log moves "
                       f"after {dur:.1f} s ({why}); use --init gps")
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
            raise LogError(src, None, "--init align: the gyro bias sigma ([imu] gyro_turn_on_bias) makes the "
                           f"gyrocompassing heading meaningless (sigma {np.degrees(min(sig_gc, np.pi)):.0f} deg) and "
                           "the log has no magnetometer: give [init] heading, or use --init gps on a moving start")
    yaw = float(rotation.wrap_angle(yaw))
    return InitialState(t0, lat, lon, h, np.zeros(3), rotation.euler_to_quat(roll, pitch, yaw),
                        cfg.bias_accel0.copy(), cfg.bias_gyro0.copy(), sigma, "align",
                        f"coarse alignment over {dur:.1f} s (static until {why}): roll {np.degrees(roll):.2f}, "
                        f"pitch {np.degrees(pitch):.2f}, yaw {np.degrees(yaw):.2f} deg by {heading_note}; sigma tilt "
                        f"{np.degrees(sigma[6]):.3f}, yaw {np.degrees(sigma[8]):.2f} deg")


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
