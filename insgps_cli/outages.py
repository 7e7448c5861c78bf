"""GNSS outage schedules: which windows to remove, and a log without the fixes inside them."""

from __future__ import annotations

import numpy as np

from .log import Gps, Log


def outage_windows(start: float, length: float, period: float | None, t_end: float) -> list[tuple[float, float]]:
    """[start, start+length) windows, repeated every `period` s (None = once), up to t_end [s]."""
    windows = []
    a = start
    while a < t_end:
        windows.append((a, min(a + length, t_end)))
        if period is None:
            break
        a += period
    return windows


def _subset(g: Gps, mask) -> Gps:
    pick = lambda x: None if x is None else x[mask]  # noqa: E731
    return Gps(t=g.t[mask], lat=g.lat[mask], lon=g.lon[mask], h=g.h[mask], pos_cov=pick(g.pos_cov),
               vel=pick(g.vel), vel_cov=pick(g.vel_cov))


def remove_gps(log: Log, windows) -> tuple[Log, Gps | None]:
    """(log without the fixes inside the windows, the held-back fixes) — the held-back ones are the
    reference for the drift of a coasting solution when the log has no truth."""
    g = log.gps
    if g is None:
        return log, None
    drop = np.zeros(len(g.t), dtype=bool)
    for a, b in windows:
        drop |= (g.t >= a) & (g.t < b)
    meta = dict(log.meta)
    meta["gnss_outage"] = {"windows": [list(w) for w in windows], "removed_fixes": int(drop.sum())}
    return log.with_(gps=_subset(g, ~drop), meta=meta), _subset(g, drop)
