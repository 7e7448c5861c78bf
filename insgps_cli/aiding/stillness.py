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


class StillStream:
    """:func:`detect` over the IMU record fed in blocks (a replay's chunks), with the same numbers: the
    window sums are differences of running sums carried from block to block (the whole-record cumulative
    sums, continued), the GNSS and odometer criteria are pointwise against the whole (small) series.
    An epoch's decision needs the samples up to a window after it (the statistics' window, then the
    erosion's): :meth:`push` returns the decisions known so far, all of them at the record's last block.
    ``dt``: the record's median step (``detect`` computes it; a streamed log knows it beforehand)."""

    def __init__(self, dt, *, window: float, accel_std: float, gyro_rate: float, gps_t=None, gps_vel=None,
                 gnss_speed: float = 0.2, gnss_window: float = 0.5, odo_t=None, odo_speed=None,
                 odo_speed_max: float = 0.05):
        self.half = half = max(int(round(0.5 * window / dt)), 1)
        self.lag = 2 * half              # samples after an epoch its decision waits for
        self.accel_std, self.gyro_rate = accel_std, gyro_rate
        self.gps = None
        if gps_t is not None and gps_vel is not None and len(gps_t):
            ok = np.all(np.isfinite(gps_vel), axis=1)
            self.gps = (np.asarray(gps_t)[ok], np.linalg.norm(np.asarray(gps_vel)[ok], axis=1), gnss_speed,
                        gnss_window)
        self.odo = None
        if odo_t is not None and odo_speed is not None and len(odo_t):
            self.odo = (np.asarray(odo_t, dtype=float), np.asarray(odo_speed, dtype=float), odo_speed_max,
                        0.5 * window)
        # running sums (row i = the sum of samples 0 .. i-1) of |f|, |f|^2 and the gyro, from row c0 on
        self.c0 = 0
        self.c = np.zeros((1, 5))
        self.t = np.empty(0)             # stamps of the samples from row r0 on (the raw decisions' epochs)
        self.n = 0                       # samples fed
        self.r0 = 0                      # first sample whose raw decision is kept (self.raw[0])
        self.raw = np.zeros(0, dtype=bool)
        self.gm = np.zeros((0, 3))       # window mean of the gyro from sample r0 on
        self.nr = 0                      # raw decisions made (samples 0 .. nr-1)
        self.nd = 0                      # final decisions made

    def push(self, t, gyro, accel, last: bool):
        """Feed the next block of samples; returns (first index, still (m,), gyro_mean (m, 3)) of the
        decisions made by it (m may be 0)."""
        t = np.asarray(t, dtype=float)
        an = np.linalg.norm(accel, axis=1)
        x = np.column_stack([an, an * an, np.asarray(gyro, dtype=float)])
        c = np.cumsum(np.concatenate([self.c[-1:], x]), axis=0)
        self.c = np.concatenate([self.c, c[1:]])
        self.t = np.concatenate([self.t, t])
        self.n += len(t)
        half, n = self.half, self.n
        # raw decisions: the window [i - half, i + half] within the record (clipped at its ends)
        hi_raw = n if last else max(n - half, self.nr)
        i = np.arange(self.nr, hi_raw)
        lo = np.clip(i - half, 0, None)
        hi = np.minimum(i + half + 1, n)
        cnt = (hi - lo)[:, None]
        w = (self.c[hi - self.c0] - self.c[lo - self.c0]) / cnt
        m1, m2, gm = w[:, 0], w[:, 1], w[:, 2:]
        sd = np.sqrt(np.maximum(m2 - m1 * m1, 0.0))
        raw = (sd < self.accel_std) & (np.linalg.norm(gm, axis=1) < self.gyro_rate)
        ti = self.t[i - self.r0]
        if self.gps is not None:
            raw &= _slow_near(ti, *self.gps)
        if self.odo is not None:
            raw &= _slow_over(ti, *self.odo)
        self.raw = np.concatenate([self.raw, raw])
        self.gm = np.concatenate([self.gm, gm])
        self.nr = hi_raw
        # final decisions: every raw decision of the window still (the erosion)
        hi_fin = n if last else max(hi_raw - half, self.nd)
        j = np.arange(self.nd, hi_fin)
        cs = np.concatenate([[0], np.cumsum(self.raw, dtype=np.int64)])
        lo = np.clip(j - half, 0, None) - self.r0
        hi = np.minimum(j + half + 1, n) - self.r0
        still = (cs[hi] - cs[lo]) == (hi - lo)
        out = (self.nd, still, self.gm[j - self.r0])
        self.nd = hi_fin
        # keep what the next decisions need: raw decisions from nd - half, running sums from nr - half
        keep_r = max(self.nd - half, 0)
        self.raw, self.gm, self.t = (a[keep_r - self.r0:] for a in (self.raw, self.gm, self.t))
        self.r0 = keep_r
        keep_c = max(min(self.nr - half, keep_r), 0)
        self.c = self.c[keep_c - self.c0:]
        self.c0 = keep_c
        return out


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
