"""Solution export for other tools: KML (Google Earth), GPX (GPS track tools) and RTKLIB ``.pos``
(rtkplot, and ``insgps score`` with ``--gps-quality 7``).

One file per estimator, ``DIR/NAME.kml`` / ``.gpx`` / ``.pos``, at most :data:`RATE_HZ` epochs a
second (the first epoch of each 1/RATE_HZ s bin, and the last): a track for a map, not the
lossless solution (that is the Parquet/CSV export). Layouts and their limits: formats/export.md.

* Time. GPX and KML carry UTC (ISO 8601) when the log's time base is absolute (``unix``, or
  ``gps`` converted with the leap seconds); for ``gps_sow`` and ``relative`` logs GPX points have
  no ``<time>`` and KML no TimeSpan. ``.pos`` is GPST: the calendar form for ``unix``/``gps`` logs,
  the ``week tow`` form with week 0 for ``gps_sow`` (the week is unknown) and ``relative`` (the
  replay clock as tow; a header line says so).
* Heights are the solution's WGS-84 ellipsoidal heights; KML and GPX readers take heights above
  mean sea level, so a map shows them off by the geoid undulation (tens of metres).
* ``.pos``: Q = 7 (RTKLIB's SOLQ_DR, "dead reckoning"), ns = 0, the std devs from the filter's
  diagonal sigmas (off-diagonals 0), velocity North-East-Up.
"""

from __future__ import annotations

import datetime as _dt
import math
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np

from . import __version__
from .timebase import GPS_EPOCH_UNIX_S, NS, WEEK_S, gps_minus_utc_s

#: most epochs a second written to a KML, GPX or .pos export
RATE_HZ = 10.0
#: RTKLIB's solution status "dead reckoning" (rtklib.h SOLQ_DR)
POS_Q = 7
FORMATS = ("kml", "gpx", "pos")


def epochs(t, rate_hz: float = RATE_HZ) -> np.ndarray:
    """Indices of the epochs kept: the first of each 1/rate s bin (on the replay clock) and the last."""
    t = np.asarray(t, float)
    if not len(t):
        return np.zeros(0, dtype=np.int64)
    b = np.floor(t * rate_hz + 1e-9)
    keep = np.flatnonzero(np.diff(b, prepend=b[0] - 1) > 0)
    if keep[-1] != len(t) - 1:
        keep = np.append(keep, len(t) - 1)
    return keep


def _finite(res, idx):
    ok = np.isfinite(res.lat[idx]) & np.isfinite(res.lon[idx]) & np.isfinite(res.h[idx])
    return idx[ok]


def utc_ns(t, t0_ns: int, time_base: str) -> np.ndarray | None:
    """UTC nanoseconds since 1970 of replay times ``t`` (None when the log has no absolute time)."""
    ns = np.rint(np.asarray(t, float) * 1e9).astype(np.int64) + np.int64(int(t0_ns))
    if time_base == "unix":
        return ns
    if time_base != "gps":
        return None
    u = ns + np.int64(GPS_EPOCH_UNIX_S * NS)          # GPST counted like Unix time
    off = np.array([gps_minus_utc_s(x / NS - 20) for x in (u[0], u[-1])]) if len(u) else np.zeros(2)
    if off[0] == off[1]:
        return u - np.int64(int(off[0]) * NS)
    return np.array([x - gps_minus_utc_s(x / NS - 20) * NS for x in u.tolist()], dtype=np.int64)


def _iso(ns: int) -> str:
    s, frac = divmod(int(ns), NS)
    d = _dt.datetime(1970, 1, 1, tzinfo=_dt.timezone.utc) + _dt.timedelta(seconds=s)
    return d.strftime("%Y-%m-%dT%H:%M:%S") + f".{frac // 1_000_000:03d}Z"


# ------------------------------------------------------------------------------------------------
def kml_text(res, log, rate_hz: float = RATE_HZ) -> str:
    idx = _finite(res, epochs(res.t, rate_hz))
    lat, lon, h = np.degrees(res.lat[idx]), np.degrees(res.lon[idx]), np.asarray(res.h, float)[idx]
    coords = "\n".join(f"{b:.9f},{a:.9f},{c:.3f}" for a, b, c in zip(lat.tolist(), lon.tolist(), h.tolist()))
    u = utc_ns(res.t[idx], log.t0_ns, log.time_base) if len(idx) else None
    span = (f"<TimeSpan><begin>{_iso(u[0])}</begin><end>{_iso(u[-1])}</end></TimeSpan>" if u is not None else "")
    name = escape(res.name)
    desc = escape(f"insgps {__version__} {res.name}: {len(idx)} epochs at most {rate_hz:g} Hz; heights are "
                  "WGS-84 ellipsoidal (KML takes them above mean sea level)")
    return (
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        '<kml xmlns="http://www.opengis.net/kml/2.2">\n<Document>\n'
        f"<name>{name}</name>\n"
        '<Style id="track"><LineStyle><color>ffff7f1e</color><width>3</width></LineStyle></Style>\n'
        f"<Placemark>\n<name>{name}</name>\n<description>{desc}</description>\n{span}\n"
        "<styleUrl>#track</styleUrl>\n<LineString>\n<altitudeMode>absolute</altitudeMode>\n"
        f"<coordinates>\n{coords}\n</coordinates>\n</LineString>\n</Placemark>\n</Document>\n</kml>\n")


def gpx_text(res, log, rate_hz: float = RATE_HZ) -> str:
    idx = _finite(res, epochs(res.t, rate_hz))
    lat, lon, h = np.degrees(res.lat[idx]), np.degrees(res.lon[idx]), np.asarray(res.h, float)[idx]
    u = utc_ns(res.t[idx], log.t0_ns, log.time_base) if len(idx) else None
    pts = []
    for i, (a, b, c) in enumerate(zip(lat.tolist(), lon.tolist(), h.tolist())):
        tm = f"<time>{_iso(u[i])}</time>" if u is not None else ""
        pts.append(f'<trkpt lat="{a:.9f}" lon="{b:.9f}"><ele>{c:.3f}</ele>{tm}</trkpt>')
    note = ("" if u is not None else f"; the log has no absolute time ({log.time_base}): points carry none")
    return (
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        f'<gpx version="1.1" creator="insgps {__version__}" xmlns="http://www.topografix.com/GPX/1/1">\n'
        f"<trk><name>{escape(res.name)}</name>"
        f"<desc>{escape(f'{len(idx)} epochs at most {rate_hz:g} Hz; ele = WGS-84 ellipsoidal height' + note)}</desc>\n"
        "<trkseg>\n" + "\n".join(pts) + "\n</trkseg></trk>\n</gpx>\n")


POS_HEADER = ("%  GPST                  latitude(deg) longitude(deg)  height(m)   Q  ns   sdn(m)   sde(m)   sdu(m)"
              "  sdne(m)  sdeu(m)  sdun(m) age(s)  ratio    vn(m/s)    ve(m/s)    vu(m/s)      sdvn     sdve     sdvu"
              "    sdvne    sdveu    sdvun")


def _gpst_ns(t, t0_ns, time_base):
    """GPS ns since the GPS epoch (unix/gps logs), else None."""
    ns = np.rint(np.asarray(t, float) * 1e9).astype(np.int64) + np.int64(int(t0_ns))
    if time_base == "gps":
        return ns
    if time_base == "unix":
        return np.array([x - GPS_EPOCH_UNIX_S * NS + gps_minus_utc_s(x / NS) * NS for x in ns.tolist()],
                        dtype=np.int64)
    return None


def pos_text(res, log, rate_hz: float = RATE_HZ) -> str:
    idx = _finite(res, epochs(res.t, rate_hz))
    t = np.asarray(res.t, float)[idx]
    g = _gpst_ns(t, log.t0_ns, log.time_base)
    if g is not None:
        times = []
        for x in g.tolist():
            s, frac = divmod(x + GPS_EPOCH_UNIX_S * NS, NS)   # RTKLIB: GPST counted from 1970
            d = _dt.datetime(1970, 1, 1) + _dt.timedelta(seconds=s)
            ms = int(round(frac / 1e6))
            if ms == 1000:
                d, ms = d + _dt.timedelta(seconds=1), 0
            times.append(d.strftime("%Y/%m/%d %H:%M:%S") + f".{ms:03d}")
        note = []
    else:
        base = np.rint(t * 1e9).astype(np.int64) + np.int64(int(log.t0_ns))
        times = []
        for x in base.tolist():
            w, r = divmod(x, WEEK_S * NS)
            times.append(f"{w:4d} {r / NS:10.3f}")
        note = [f"% time: week 0 is not a GPS week: the log's time base is {log.time_base!r} "
                + ("(GPS seconds of week, the week unknown)" if log.time_base == "gps_sow"
                   else "(no absolute epoch); tow = seconds since the log's origin")]
    lat, lon, h = np.degrees(res.lat[idx]), np.degrees(res.lon[idx]), np.asarray(res.h, float)[idx]
    vel = np.asarray(res.vel, float)[idx]
    sig = np.full((len(idx), 6), 0.0) if res.sigma is None else np.asarray(res.sigma, float)[idx][:, :6]
    sig = np.where(np.isfinite(sig), sig, 0.0)
    lines = [f"% program   : insgps {__version__} ({res.name}, INS solution; Q=7 dead reckoning)",
             f"% epochs    : {len(idx)} at most {rate_hz:g} Hz",
             "% (lat/lon/height=WGS84/ellipsoidal,Q=1:fix,2:float,3:sbas,4:dgps,5:single,6:ppp,7:dr)",
             *note, POS_HEADER]
    z = 0.0
    for i in range(len(idx)):
        vn, ve, vu = vel[i, 0], vel[i, 1], -vel[i, 2]
        s = sig[i]
        lines.append(f"{times[i]:<23} {lat[i]:14.9f} {lon[i]:14.9f} {h[i]:10.4f} {POS_Q:3d} {0:3d} "
                     f"{s[0]:8.4f} {s[1]:8.4f} {s[2]:8.4f} {z:8.4f} {z:8.4f} {z:8.4f} {z:6.2f} {z:6.1f} "
                     f"{_f(vn)} {_f(ve)} {_f(vu)} {s[3]:9.5f} {s[4]:8.5f} {s[5]:8.5f} {z:8.5f} {z:8.5f} {z:8.5f}")
    return "\n".join(lines) + "\n"


def _f(v):
    return f"{v:10.5f}" if math.isfinite(v) else f"{0.0:10.5f}"


WRITERS = {"kml": kml_text, "gpx": gpx_text, "pos": pos_text}


def write_geo(res, log, export_dir, fmt: str, force: bool = False) -> Path:
    """Write DIR/NAME.<fmt> (fmt: kml, gpx, pos) atomically; returns the path."""
    from .io.atomic import atomic_output

    p = Path(export_dir) / f"{res.name}.{fmt}"
    text = WRITERS[fmt](res, log)
    with atomic_output(p, force=force) as tmp:
        Path(tmp).write_text(text, encoding="utf-8")
    return p
