"""Stationary coarse alignment: levelling and gyrocompassing (SPEC §4)."""

from __future__ import annotations

import numpy as np

from . import earth


def coarse_alignment(f_mean, w_mean, lat):
    """(roll, pitch, yaw) [rad] from time-averaged specific force f (m/s^2, FRD) and body rate w
    (rad/s) at rest. Tilt error ~ b_a/g; heading error ~ -eps_E/(w_ie cos lat): gyrocompassing
    needs a gyro bias far below 7.3e-5 cos(lat) rad/s."""
    fx, fy, fz = (float(x) for x in f_mean)
    wx, wy, wz = (float(x) for x in w_mean)
    roll = np.arctan2(-fy, -fz)
    pitch = np.arctan2(fx, np.hypot(fy, fz))
    sin_psi = -wy * np.cos(roll) + wz * np.sin(roll)
    cos_psi = wx * np.cos(pitch) + (wy * np.sin(roll) + wz * np.cos(roll)) * np.sin(pitch)
    yaw = np.arctan2(sin_psi, cos_psi)
    return float(roll), float(pitch), float(yaw)


def alignment_dcm_triad(f_mean, w_mean, lat, h=0.0):
    """C_b^n by TRIAD: [g, w_ie, g x w_ie] [-f, w, (-f) x w]^-1, orthonormalised (SPEC §4)."""
    g = earth.gravity_ned(lat, h)
    wie = earth.earth_rate_ned(lat)
    f = -np.asarray(f_mean, dtype=float)
    w = np.asarray(w_mean, dtype=float)
    a = np.column_stack([g, wie, np.cross(g, wie)])
    b = np.column_stack([f, w, np.cross(f, w)])
    c = a @ np.linalg.inv(b)
    u, _, vt = np.linalg.svd(c)
    return u @ vt
