"""Standstill detector from the IMU (and the GNSS speed where the log has it), for ZUPT / ZARU.

At every IMU epoch, over a centred window of ``window`` seconds: still when the standard deviation
of the specific-force norm is below ``accel_std`` (m/s^2; engine and road vibration), the norm of
the *mean* gyro rate is below ``gyro_rate`` (rad/s; the mean averages the vibration out and leaves
the bias plus any turn) and, when a GNSS velocity lies within ``gnss_window`` s, its speed is below
``gnss_speed`` (m/s), and when the log has an odometer, the mean of its |speed| over the window is
below ``odo_speed_max`` (an IMU alone cannot tell a smooth constant-velocity drive from rest). Vectorised over the log (cumulative sums), decided once before the filter;
the decisions are recorded (``/aiding/still``) and counted in the summary.

Measured on the rtklibexplorer drive (consumer MEMS in a car with the engine running; RTK speed as
reference): at rest the 1 s accel-norm std is 0.03-0.16 m/s^2 (5-95 %) and the mean-gyro norm
0.16-0.29 deg/s (the bias); moving above 3 m/s 0.23-1.0 m/s^2 and 0.4-26 deg/s. The defaults
(0.15 m/s^2, 0.5 deg/s, 1 s) miss few rest epochs; the few cruise epochs they take for rest are
refused by the ZUPT's chi-square gate (an innovation of 10 m/s against a sigma well below).
"""

from __future__ import annotations

import numpy as np


def _window_mean(x: np.ndarray, half: int) -> np.ndarray:
    """Mean over the centred window [k - half, k + half] (clipped at the ends), along axis 0."""
    n = len(x)
    c = np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(x, axis=0)])
    lo = np.clip(np.arange(n) - half, 0, n)
    hi = np.clip(np.arange(n) + half + 1, 0, n)
    cnt = (hi - lo).reshape((n,) + (1,) * (x.ndim - 1))
    return (c[hi] - c[lo]) / cnt


def detect(t, gyro, accel, *, window: float, accel_std: float, gyro_rate: float,
           gps_t=None, gps_vel=None, gnss_speed: float = 0.2, gnss_window: float = 0.5,
           odo_t=None, odo_speed=None, odo_speed_max: float = 0.05):
    """Returns (still (N,) bool, gyro_mean (N, 3) raw gyro averaged over the window [rad/s])."""
    t = np.asarray(t, dtype=float)
    n = len(t)
    if n < 2:
        return np.zeros(n, dtype=bool), np.zeros((n, 3))
    dt = float(np.median(np.diff(t)))
    half = max(int(round(0.5 * window / dt)), 1)
    an = np.linalg.norm(accel, axis=1)
    m1 = _window_mean(an, half)
    m2 = _window_mean(an * an, half)
    sd = np.sqrt(np.maximum(m2 - m1 * m1, 0.0))
    gm = _window_mean(np.asarray(gyro, dtype=float), half)
    still = (sd < accel_std) & (np.linalg.norm(gm, axis=1) < gyro_rate)
    if gps_t is not None and gps_vel is not None and len(gps_t):
        ok = np.all(np.isfinite(gps_vel), axis=1)
        still &= _slow_near(t, np.asarray(gps_t)[ok], np.linalg.norm(np.asarray(gps_vel)[ok], axis=1), gnss_speed,
                            gnss_window)
    if odo_t is not None and odo_speed is not None and len(odo_t):
        still &= _slow_over(t, np.asarray(odo_t, dtype=float), np.asarray(odo_speed, dtype=float), odo_speed_max,
                            0.5 * window)
    # eroded by half a window: an epoch is still only when every epoch of its window is (the window
    # statistics blur a start or a stop over +-half a window)
    still = _window_mean(still.astype(float), half) > 1.0 - 1e-9
    return still, gm


def _slow_over(t, st, sp, limit, half):
    """True where the mean |speed| of the samples within +-half s is below ``limit`` (no sample
    there: True, nothing known)."""
    c = np.concatenate([[0.0], np.cumsum(np.abs(sp))])
    lo = np.searchsorted(st, t - half)
    hi = np.searchsorted(st, t + half, side="right")
    cnt = hi - lo
    mean = np.where(cnt > 0, (c[hi] - c[lo]) / np.maximum(cnt, 1), 0.0)
    return (cnt == 0) | (mean < limit)


def _slow_near(t, st, sp, limit, window):
    """True where no sample of the speed series (st, sp) lies within ``window`` s, or the nearest
    one is below ``limit``."""
    if not len(st):
        return np.ones(len(t), dtype=bool)
    i = np.clip(np.searchsorted(st, t), 0, len(st) - 1)
    im = np.clip(i - 1, 0, len(st) - 1)
    j = np.where(np.abs(st[im] - t) <= np.abs(st[i] - t), im, i)
    return (np.abs(st[j] - t) > window) | (sp[j] < limit)
