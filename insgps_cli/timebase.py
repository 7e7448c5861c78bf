"""Time scales of logs and references (``Log.time_base``) and conversions between them.

``Log.t0_ns`` is an integer count of nanoseconds whose origin and scale ``time_base`` names:

* ``"unix"``: UTC, nanoseconds since 1970-01-01T00:00:00 UTC (POSIX: leap seconds not counted);
* ``"gps"``: GPS time, nanoseconds since the GPS epoch 1980-01-06T00:00:00 GPST
  (= 604800 s * week + seconds of week);
* ``"gps_sow"``: GPS seconds of week only (the week is unknown, e.g. KF-GINS IMU files);
  nanoseconds since the start of that unknown week;
* ``"relative"``: no absolute origin (simulations).

RTKLIB counts GPST "like Unix seconds" (its gtime_t: seconds since 1970-01-01 on the GPS scale);
:func:`gps_from_rtklib_ns` converts that count.
"""

from __future__ import annotations

import datetime as _dt

TIME_BASES = ("unix", "gps", "gps_sow", "relative")

NS = 1_000_000_000
WEEK_S = 604_800
#: Unix seconds of the GPS epoch 1980-01-06T00:00:00 (UTC = GPST at that instant)
GPS_EPOCH_UNIX_S = 315_964_800

#: UTC instants (Unix seconds) from which GPST - UTC took the given value (IERS Bulletin C)
_LEAPS = [
    (362793600, 1), (394329600, 2), (425865600, 3), (489024000, 4), (567993600, 5), (631152000, 6),
    (662688000, 7), (709948800, 8), (741484800, 9), (773020800, 10), (820454400, 11), (867715200, 12),
    (915148800, 13), (1136073600, 14), (1230768000, 15), (1341100800, 16), (1435708800, 17),
    (1483228800, 18),
]


def gps_minus_utc_s(unix_s: float) -> int:
    """GPST - UTC in whole seconds at a UTC instant given as Unix seconds (0 before 1981-07-01)."""
    off = 0
    for t, n in _LEAPS:
        if unix_s >= t:
            off = n
    return off


def gps_ns_from_week_sow(week: int, sow_s: float) -> int:
    """GPS nanoseconds since the GPS epoch from week and seconds of week."""
    return int(week) * WEEK_S * NS + int(round(float(sow_s) * NS))


def week_sow_from_gps_ns(gps_ns: int) -> tuple[int, float]:
    w, r = divmod(int(gps_ns), WEEK_S * NS)
    return int(w), r / NS


def gps_from_rtklib_ns(ns: int) -> int:
    """RTKLIB's GPST count (seconds since 1970-01-01 on the GPS scale, as ns) -> "gps" ns."""
    return int(ns) - GPS_EPOCH_UNIX_S * NS


def gps_ns_from_calendar(year, month, day, hour, minute, second: float) -> int:
    """A GPST calendar date and time (as RTKLIB prints it) -> "gps" ns."""
    whole = int(second // 1)
    frac_ns = int(round((second - whole) * NS))
    d = _dt.datetime(int(year), int(month), int(day), int(hour), int(minute), 0, tzinfo=_dt.timezone.utc)
    unix_s = int(d.timestamp()) + whole
    return (unix_s - GPS_EPOCH_UNIX_S) * NS + frac_ns


def unix_ns_from_calendar(year, month, day, hour, minute, second: float) -> int:
    """A UTC calendar date and time -> "unix" ns."""
    return gps_ns_from_calendar(year, month, day, hour, minute, second) + GPS_EPOCH_UNIX_S * NS


def unix_to_gps_ns(unix_ns: int) -> int:
    """UTC (Unix ns) -> GPS ns since the GPS epoch (leap seconds added)."""
    return int(unix_ns) - GPS_EPOCH_UNIX_S * NS + gps_minus_utc_s(int(unix_ns) / NS) * NS


def gps_to_unix_ns(gps_ns: int) -> int:
    """GPS ns since the GPS epoch -> UTC (Unix ns)."""
    approx = int(gps_ns) + GPS_EPOCH_UNIX_S * NS
    off = gps_minus_utc_s(approx / NS - 20)
    u = approx - off * NS
    # settle the leap second that may fall between the approximate and the true instant
    return approx - gps_minus_utc_s(u / NS) * NS


def convert_t0(t0_ns: int, src: str, dst: str) -> int:
    """Express an origin ``t0_ns`` given on scale ``src`` on scale ``dst``.

    unix <-> gps convert exactly (leap seconds); gps -> gps_sow keeps the seconds of week;
    gps_sow -> gps and anything <-> relative are impossible (ValueError)."""
    if src == dst:
        return int(t0_ns)
    if src == "unix" and dst == "gps":
        return unix_to_gps_ns(t0_ns)
    if src == "gps" and dst == "unix":
        return gps_to_unix_ns(t0_ns)
    if dst == "gps_sow" and src in ("gps", "unix"):
        g = t0_ns if src == "gps" else unix_to_gps_ns(t0_ns)
        return int(g) % (WEEK_S * NS)
    raise ValueError(f"cannot express a {src!r} time on the {dst!r} scale")


def common_base(a: str, b: str) -> str | None:
    """The scale two logs can both be put on (None when they cannot be compared)."""
    if a == b:
        return a
    s = {a, b}
    if "relative" in s:
        return None
    if s == {"unix", "gps"}:
        return "gps"
    if "gps_sow" in s:
        return "gps_sow"
    return None
