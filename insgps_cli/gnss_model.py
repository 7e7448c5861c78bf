"""The GNSS fixes' times of validity (``[gps] velocity_delay``, ``[gps] time_offset``).

A receiver's velocity is not always the velocity at the fix's time stamp. RTKLIB's solution velocity
on the rtklibexplorer drive is the mean velocity over the epoch interval that ends at the stamp:
p(T) − p(T − 0.25 s) equals 0.25 s · v(T) to 8 mm RMS horizontally (the positions' own noise), against
25 mm for the trapezoid of v(T − 0.25) and v(T), so its time of validity is T − 0.125 s (half the 4 Hz
step). The filter compares it with its velocity at T: in the car's accelerations that is an error of
−0.125 s · a, correlated over the seconds a turn lasts (the velocity innovations' autocorrelation 0.3-0.5
at 2 s, their correlation with the GNSS acceleration 0.55), which no white R describes.

``velocity_delay = d`` says the velocity rows lag their stamps by d: :func:`retime_velocity` gives each
fix the velocity at its own stamp T, linearly interpolated between the rows' times of validity
(T_k − d); a fix past the last row of its run of fixes (before a gap, an outage, the end) takes the
extrapolation from the previous pair, and a fix alone in its run keeps its row. Its covariance is the
rows' covariance interpolated with the same weights (not the smaller variance of a weighted mean: the
neighbouring fixes share a row, so their errors are correlated, and the filter takes them as independent).

:func:`estimate_velocity_delay` measures d from the fixes alone (no IMU, no filter): the velocity from
the positions' central difference (p(T + Δ) − p(T − Δ)) / 2Δ, an estimate of v(T) to O(Δ²), against the
rows at T + d, least squares over d in [−Δ, Δ]; kept only when it lowers the residual sum of squares
significantly (n ln(RSS(0) / RSS(d)) > the 99.9 % point of χ²₁), else 0: a receiver whose velocity is
the instantaneous one (a simulator's) keeps 0.

``time_offset = d`` moves every fix (position and velocity together) to stamp + d on the IMU's clock
(:func:`shift_fixes`): the two sensors' clocks disagree by d, e.g. an IMU logging delay that the log's
time axis does not remove. The fixes alone cannot tell it (a constant shift of all of them); the IMU
can: a position error of d times the velocity, 12 mm per millisecond at 12 m/s against an RTK fix's
centimetre. ``insgps tune --time-offset auto`` estimates it by the innovation likelihood with the noise
(insgps_cli/tune.py). Applied first, to the whole log's fixes: a simulated outage schedule is then a set
of windows on the IMU's clock (the held-back fixes at their moved stamps), and ``velocity_delay`` is
relative to the moved stamps.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

#: the significance a delay must reach to be kept (the 99.9 % point of chi2 with 1 dof)
CHI2_1_999 = 10.827566170662733
#: fixes farther apart than this many median steps start a new run (no interpolation across)
GAP_STEPS = 1.5


def _runs(t: np.ndarray, step: float) -> np.ndarray:
    """Run index of each fix: consecutive fixes no farther apart than GAP_STEPS steps."""
    if len(t) < 2:
        return np.zeros(len(t), dtype=int)
    return np.concatenate([[0], np.cumsum(np.diff(t) > GAP_STEPS * step)])


def median_step(t) -> float:
    d = np.diff(np.asarray(t, dtype=float))
    d = d[d > 0]
    return float(np.median(d)) if len(d) else math.nan


def shift_fixes(gps, offset: float):
    """The fixes ``gps`` (log.Gps) with every stamp moved by ``offset`` [s] (``[gps] time_offset``: the fixes are
    valid that long after their stamps on the IMU's clock). Returns ``gps`` itself when ``offset`` is 0."""
    if gps is None or not offset:
        return gps
    return dataclasses.replace(gps, t=np.asarray(gps.t, dtype=float) + float(offset))


def retime_velocity(gps, delay: float):
    """The fixes ``gps`` (log.Gps) with each velocity moved to its stamp (module docstring): the rows
    are valid at t − ``delay``. Returns ``gps`` itself when ``delay`` is 0 or there is no velocity."""
    if gps is None or gps.vel is None or not delay or len(gps.t) < 2:
        return gps
    t = np.asarray(gps.t, dtype=float)
    step = median_step(t)
    run = _runs(t, step)
    vel = np.array(gps.vel, dtype=float)
    cov = None if gps.vel_cov is None else np.array(gps.vel_cov, dtype=float)
    out_v = vel.copy()
    out_c = None if cov is None else cov.copy()
    tv = t - delay                              # each row's time of validity
    for r in np.unique(run):
        idx = np.flatnonzero(run == r)
        if len(idx) < 2:
            continue
        x = tv[idx]
        # the pair of rows around each stamp (the last pair past the end, the first before the start)
        j = np.clip(np.searchsorted(x, t[idx], side="right") - 1, 0, len(idx) - 2)
        w = (t[idx] - x[j]) / (x[j + 1] - x[j])
        a, b = idx[j], idx[j + 1]
        out_v[idx] = (1.0 - w)[:, None] * vel[a] + w[:, None] * vel[b]
        if cov is not None:
            # weights outside [0, 1] (extrapolation) add variance: |1 - w| and |w| of each row's sigma
            ca, cb = np.abs(1.0 - w)[:, None, None], np.abs(w)[:, None, None]
            out_c[idx] = ca * cov[a] + cb * cov[b]
    return dataclasses.replace(gps, vel=out_v, vel_cov=out_c)


@dataclasses.dataclass
class DelayEstimate:
    delay: float              # s, 0 when not significant
    best: float               # s, the least-squares delay before the significance test
    rms0: np.ndarray          # (3,) residual RMS N, E, D at delay 0 [m/s]
    rms: np.ndarray           # (3,) at the best delay
    n: int                    # fixes compared (x 3 components)
    statistic: float          # n ln(RSS(0) / RSS(best)), compared with CHI2_1_999


def estimate_velocity_delay(gps, grid_step: float = 0.001) -> DelayEstimate | None:
    """The delay of the velocity rows behind their stamps from the fixes alone (module docstring);
    None without velocity or with fewer than 10 fixes that have both neighbours one step away."""
    from .metrics import position_error_ned

    if gps is None or gps.vel is None or len(gps.t) < 12:
        return None
    t = np.asarray(gps.t, dtype=float)
    step = median_step(t)
    if not math.isfinite(step):
        return None
    p = position_error_ned(gps.lat, gps.lon, gps.h, np.full(len(t), gps.lat[0]), np.full(len(t), gps.lon[0]),
                           np.full(len(t), gps.h[0]))
    run = _runs(t, step)
    mid = np.arange(1, len(t) - 1)
    ok = (run[mid - 1] == run[mid]) & (run[mid + 1] == run[mid])
    ok &= np.all(np.isfinite(p[mid - 1]) & np.isfinite(p[mid + 1]) & np.isfinite(gps.vel[mid]), axis=1)
    mid = mid[ok]
    if len(mid) < 10:
        return None
    vp = (p[mid + 1] - p[mid - 1]) / (t[mid + 1] - t[mid - 1])[:, None]
    tv_ok = np.all(np.isfinite(gps.vel), axis=1)

    def rss(d):
        """residuals of the rows interpolated to T + d (within each run) against the positions' velocity"""
        out = np.empty((len(mid), 3))
        for r in np.unique(run[mid]):
            sel = run[mid] == r
            rows = np.flatnonzero((run == r) & tv_ok)
            for c in range(3):
                out[sel, c] = np.interp(t[mid[sel]] + d, t[rows], gps.vel[rows, c])
        e = vp - out
        return e

    grid = np.arange(-step, step + 0.5 * grid_step, grid_step)
    # coarse first (every 10th point), then the fine grid around the coarse minimum
    coarse = grid[::10]
    s_coarse = [float(np.sum(rss(d) ** 2)) for d in coarse]
    k = int(np.argmin(s_coarse))
    lo, hi = coarse[max(k - 1, 0)], coarse[min(k + 1, len(coarse) - 1)]
    fine = grid[(grid >= lo) & (grid <= hi)]
    s_fine = [float(np.sum(rss(d) ** 2)) for d in fine]
    best = float(fine[int(np.argmin(s_fine))])
    e0, e1 = rss(0.0), rss(best)
    n = e0.size
    rss0, rss1 = float(np.sum(e0 ** 2)), float(np.sum(e1 ** 2))
    stat = n * math.log(rss0 / rss1) if rss1 > 0 else math.inf
    keep = stat > CHI2_1_999 and abs(best) >= grid_step
    return DelayEstimate(delay=round(best, 6) if keep else 0.0, best=best, rms0=np.sqrt(np.mean(e0 ** 2, axis=0)),
                         rms=np.sqrt(np.mean(e1 ** 2, axis=0)), n=n, statistic=stat)


__all__ = ["shift_fixes", "retime_velocity", "estimate_velocity_delay", "DelayEstimate", "median_step"]
