"""The local NED frame the recording and the report draw tracks in: its origin and the conversion."""

from __future__ import annotations

import numpy as np

from .earth import geodetic_to_local_ned


def display_origin(log, results) -> tuple[float, float, float]:
    """(lat, lon, h) of the first truth sample, else the first GPS fix, else the first estimate."""
    tr = getattr(log, "truth", None)
    if tr is not None and len(tr.t):
        return float(tr.lat[0]), float(tr.lon[0]), float(tr.h[0])
    gps = getattr(log, "gps", None)
    if gps is not None and len(gps.t):
        return float(gps.lat[0]), float(gps.lon[0]), float(gps.h[0])
    for r in results:
        if len(r.t):
            return float(r.lat[0]), float(r.lon[0]), float(r.h[0])
    return 0.0, 0.0, 0.0


def to_local_ned(lat, lon, h, ref) -> np.ndarray:
    """Geodetic positions (rad, rad, m) as N, E, D [m] about the origin ``ref``."""
    return geodetic_to_local_ned(np.asarray(lat, float), np.asarray(lon, float), np.asarray(h, float), *ref)
