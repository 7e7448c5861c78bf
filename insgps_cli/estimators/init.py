"""Initial state for the estimators: from the log's truth, by coarse alignment, or from GPS."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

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
    method = method or default_method(log)
    if method not in INIT_METHODS:
        raise UsageError(f"unknown --init '{method}' (choose from: {', '.join(INIT_METHODS)})")
    src = log.meta.get("source", "log")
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
        t_end = imu.t[0] + cfg.align_duration
        m = imu.t <= t_end
        if m.sum() < 10:
            raise LogError(src, None, "too few IMU samples for a coarse alignment")
        dth, dv = imu.increments()
        dur = float(np.sum(np.diff(imu.t[m])))
        f_mean = dv[m][1:].sum(axis=0) / dur
        w_mean = dth[m][1:].sum(axis=0) / dur
        j = int(np.argmin(np.abs(gps.t - imu.t[m][-1])))
        lat, lon, h = float(gps.lat[j]), float(gps.lon[j]), float(gps.h[j])
        spin = np.linalg.norm(w_mean)
        f_norm = np.linalg.norm(f_mean)
        if abs(f_norm - 9.8) > 0.5 or spin > 1e-3:
            raise LogError(src, None, f"--init align: the first {cfg.align_duration:g} s are not static "
                           f"(|f| = {f_norm:.2f} m/s^2, |w| = {spin:.2e} rad/s); use --init gps")
        roll, pitch, yaw = coarse_alignment(f_mean, w_mean, lat)
        t0 = float(imu.t[m][-1])
        # SPEC §4: the tilt error is about b_a/g and the heading error about eps_E/(w_ie cos lat), so
        # the attitude P0 follows from the bias uncertainty (a fixed 10 deg let the filter wander)
        sigma = cfg.sigma0.copy()
        g = float(earth.gravity(lat, h))
        sigma[6:8] = np.maximum(np.hypot(sigma[9:11], 0.0) / g, np.radians(0.01))
        sigma[8] = float(np.clip(np.hypot(sigma[12], sigma[13]) / (earth.OMEGA_IE * math.cos(lat)),
                                 np.radians(0.05), np.radians(60.0)))
        return InitialState(t0, lat, lon, h, np.zeros(3), rotation.euler_to_quat(roll, pitch, yaw),
                            cfg.bias_accel0.copy(), cfg.bias_gyro0.copy(), sigma, "align",
                            f"coarse alignment over {dur:.1f} s: roll {np.degrees(roll):.2f}, pitch "
                            f"{np.degrees(pitch):.2f}, yaw {np.degrees(yaw):.2f} deg; sigma tilt "
                            f"{np.degrees(sigma[6]):.3f}, yaw {np.degrees(sigma[8]):.2f} deg from the bias sigmas")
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
