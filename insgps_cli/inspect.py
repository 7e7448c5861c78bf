"""`insgps inspect LOG`: what a log holds and what `replay` would make of it.

:func:`inspect_log` reads the log (any reader), runs the load-time checks
(:func:`insgps_cli.sanity.run_checks`, errors collected instead of raised) and returns a plain,
JSON-ready report; :func:`render_text` prints it as compact aligned tables.

Report keys: ``path``, ``format``, ``time`` (time base, t0, absolute start as UTC / GPST ISO
dates, GPS week and seconds of week where known), ``streams`` (one row per channel, topic or
file: source, schema, count, rate, first/last time, gaps, role, frame, units, note; from the
reader's ``meta["streams"]``, or built from the canonical log when the reader gives none),
``replay`` (per role: what replay uses, in which frames and units: IMU sampling and
increments, GPS covariance / velocity availability, magnetometer, truth), ``conversions``,
``checks`` (the numbers the sanity checks measured), ``warnings`` (the reader's, then the
checks'), ``errors`` (the checks' errors: replay would stop with them) and ``usable``.
"""

from __future__ import annotations

import datetime as _dt
import math
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__
from .log import Log
from .validate import SanityReport, reader_warnings, run_checks, validate  # noqa: F401
from .timebase import GPS_EPOCH_UNIX_S, NS, WEEK_S, gps_to_unix_ns, unix_to_gps_ns

ROLE_LABEL = {"imu": "IMU", "gps": "GPS", "vel": "GPS velocity", "mag": "magnetometer", "truth": "truth",
              "odometer": "odometer"}


def inspect_log(path, accept=(), **reader_values) -> dict:
    """Read ``path`` with the reader options of the command line (see cli.reader_options) and
    build the report. Unreadable data raises LogError as for every command."""
    from .cli import reader_kwargs
    from .io import read_log

    from .errors import LogError

    try:
        log = read_log(path, **reader_kwargs(**reader_values))
    except LogError as e:
        # a well-formed MCAP that replay cannot use (no IMU channel, nothing decodable) is still
        # described: its channels and what replay would need (exit 0); a damaged one is an error
        report = mcap_without_log(path, e)
        if report is None:
            raise
        return report
    return build_report(path, log, validate(log, path, accept))


def mcap_without_log(path, error) -> dict | None:
    """The report of an MCAP file the reader refused (``error``), from the file's own summary
    (channels, schemas, message counts and times, by the mcap library); None when the file is not
    a readable MCAP (then the reader's error stands)."""
    p = Path(path)
    if not p.is_file():
        return None
    try:
        with open(p, "rb") as f:
            if f.read(8) != b"\x89MCAP0\r\n":
                return None
            f.seek(0)
            from mcap.reader import make_reader

            summary = make_reader(f).get_summary()
    except Exception:  # noqa: BLE001 - not readable by the library either: the reader's error stands
        return None
    if summary is None:
        return None
    st = summary.statistics
    counts = dict(st.channel_message_counts) if st is not None else {}
    t0 = int(st.message_start_time) if st is not None and st.message_count else 0
    span = ((int(st.message_end_time) - t0) / 1e9) if st is not None and st.message_count else None
    streams = []
    for cid, ch in sorted(summary.channels.items()):
        sch = summary.schemas.get(ch.schema_id)
        n = int(counts.get(cid, 0))
        streams.append({"source": ch.topic, "schema": sch.name if sch is not None else None, "count": n,
                        "rate_hz": (n - 1) / span if span and n > 1 else None, "t_first": None, "t_last": None,
                        "gaps": None, "role": None, "frame": None, "units": None,
                        "note": f"message encoding {ch.message_encoding or '-'}"})
    msg = str(error)
    need = ("replay needs an IMU: a sensor_msgs/msg/Imu channel (or --imu-topic naming one); GPS "
            "(sensor_msgs/msg/NavSatFix or foxglove LocationFix) for every estimator but ins")
    report = {
        "insgps": __version__, "path": str(path), "format": "mcap",
        "time": {"base": "unix" if t0 > 10 ** 17 else "relative", "t0_ns": t0, "t_first_s": 0.0,
                 "t_last_s": span or 0.0, "duration_s": span or 0.0, "start_utc": None, "start_gpst": None,
                 "gps_week": None, "gps_sow": None, "note": "message log times (the reader found no IMU)"},
        "streams": streams, "streams_from": "file summary", "replay": None, "conversions": [],
        "checks": {}, "warnings": [], "warning_codes": [], "errors": [msg], "error_codes": ["reader"],
        "check_status": {}, "usable": False, "needs": need,
    }
    return _jsonable(report)


# ------------------------------------------------------------------------------------------------
def _f(x):
    """float or None (JSON has no NaN)."""
    if x is None:
        return None
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return _f(x)
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if x is None or isinstance(x, str):
        return x
    return str(x)


def _iso(ns: int, epoch_unix_s: int, scale: str) -> str | None:
    try:
        d = _dt.datetime(1970, 1, 1) + _dt.timedelta(seconds=epoch_unix_s) + _dt.timedelta(microseconds=ns // 1000)
    except (OverflowError, ValueError):
        return None
    return d.strftime("%Y-%m-%d %H:%M:%S.") + f"{d.microsecond // 1000:03d} {scale}"


def time_info(log: Log) -> dict:
    """Time base, t0 and the absolute start/end of the IMU data where the base allows it."""
    t = log.imu.t
    t_first = float(t[0]) if len(t) else 0.0
    t_last = float(t[-1]) if len(t) else 0.0
    out: dict[str, Any] = {"base": log.time_base, "t0_ns": int(log.t0_ns), "t_first_s": t_first, "t_last_s": t_last,
                           "duration_s": t_last - t_first, "start_utc": None, "start_gpst": None, "gps_week": None,
                           "gps_sow": None, "note": None}
    try:
        start = int(log.t0_ns) + int(round(t_first * NS))
    except (OverflowError, ValueError):
        out["note"] = "start time out of range"
        return out
    try:
        if log.time_base == "unix":
            g = unix_to_gps_ns(start)
            out["start_utc"] = _iso(start, 0, "UTC")
            out["start_gpst"] = _iso(g, GPS_EPOCH_UNIX_S, "GPST")
        elif log.time_base == "gps":
            g = start
            out["start_gpst"] = _iso(g, GPS_EPOCH_UNIX_S, "GPST")
            out["start_utc"] = _iso(gps_to_unix_ns(g), 0, "UTC")
        elif log.time_base == "gps_sow":
            g = None
            out["gps_sow"] = (start % (WEEK_S * NS)) / NS
            out["note"] = "GPS seconds of week; the week is unknown (no calendar date)"
        else:
            g = None
            out["note"] = "relative times: no absolute origin"
        if g is not None:
            w, r = divmod(int(g), WEEK_S * NS)
            out["gps_week"], out["gps_sow"] = int(w), r / NS
            if out["start_utc"] is None:
                out["note"] = "start time out of the calendar range"
    except (OverflowError, ValueError, OSError):
        out["note"] = "start time out of range"
    return out


def _rate(count, a, b):
    if count is None or a is None or b is None or count < 2 or not b > a:
        return None
    return (count - 1) / (b - a)


def _gaps_of(t) -> dict | None:
    from .validate import _gaps

    return _gaps(np.asarray(t, dtype=float)) if t is not None and len(t) > 2 else None


def _role_arrays(log: Log) -> dict:
    return {"imu": log.imu.t, "gps": None if log.gps is None else log.gps.t,
            "mag": None if log.mag is None else log.mag.t, "truth": None if log.truth is None else log.truth.t}


def streams_table(path, log: Log, clean: Log) -> tuple[list[dict], str]:
    """The channel rows and where they come from ("reader" or "log")."""
    arrays = _role_arrays(clean)
    raw = log.meta.get("streams") if isinstance(log.meta, dict) else None
    rows = []
    if isinstance(raw, list) and raw:
        origin = "reader"
        for s in raw:
            if not isinstance(s, dict):
                continue
            row = {k: s.get(k) for k in ("source", "schema", "count", "role", "frame", "units", "t_first", "t_last",
                                         "note")}
            row["t_first"], row["t_last"] = _f(row["t_first"]), _f(row["t_last"])
            try:
                row["count"] = None if row["count"] is None else int(row["count"])
            except (TypeError, ValueError):
                row["count"] = None
            row["rate_hz"] = _rate(row["count"], row["t_first"], row["t_last"])
            g = _gaps_of(arrays.get(row["role"])) if row["role"] in arrays else None
            row["gaps"] = None if g is None else g["count"]
            rows.append(row)
    else:
        origin = "log"
        canon = {"imu": ("FRD", "rad/s, m/s^2"), "gps": ("geodetic, NED", "rad, m, m/s"), "mag": ("FRD", "T"),
                 "truth": ("NED, q_b^n", "rad, m, m/s")}
        for role, t in _role_arrays(log).items():
            if t is None:
                continue
            a, b = (float(t[0]), float(t[-1])) if len(t) else (None, None)
            g = _gaps_of(arrays.get(role))
            rows.append({"source": role, "schema": None, "count": int(len(t)), "role": role,
                         "frame": canon[role][0], "units": canon[role][1], "t_first": _f(a), "t_last": _f(b),
                         "note": None, "rate_hz": _rate(len(t), _f(a), _f(b)),
                         "gaps": None if g is None else g["count"]})
    return rows, origin


def _rows_with_cov(cov, m):
    if cov is None:
        return 0
    return int(np.isfinite(np.asarray(cov, dtype=float).reshape(m, -1)).all(axis=1).sum())


def replay_view(clean: Log, streams: list[dict]) -> dict:
    """Per role: what replay would use, in which frame and units."""
    by_role: dict[str, dict] = {}
    for s in streams:
        if s.get("role") and s["role"] not in by_role:
            by_role[s["role"]] = s

    def common(role, t):
        s = by_role.get(role, {})
        a, b = (float(t[0]), float(t[-1])) if len(t) else (None, None)
        g = _gaps_of(t)
        med = float(np.median(np.diff(t))) if len(t) > 1 else float("nan")
        return {"source": s.get("source"), "count": int(len(t)), "t_first": _f(a), "t_last": _f(b),
                "rate_hz": _f(1.0 / med) if med > 0 else None, "source_frame": s.get("frame"),
                "source_units": s.get("units"),
                "gaps": g}

    imu = clean.imu
    out: dict[str, Any] = {}
    r = common("imu", imu.t)
    r.update(frame="FRD", units="rad/s, m/s^2", sampling=imu.sampling,
             increments=imu.dtheta is not None and imu.dv is not None)
    out["imu"] = r
    gps = clean.gps
    if gps is not None and len(gps.t):
        m = len(gps.t)
        r = common("gps", gps.t)
        vel_rows = 0 if gps.vel is None else int(np.isfinite(np.asarray(gps.vel, float)).all(axis=1).sum())
        r.update(frame="geodetic lat/lon/h (WGS-84), covariance NED", units="rad, m, m^2",
                 position_covariance_rows=_rows_with_cov(gps.pos_cov, m), velocity_rows=vel_rows,
                 velocity_covariance_rows=_rows_with_cov(gps.vel_cov, m) if vel_rows else 0,
                 velocity_source=(by_role.get("vel") or {}).get("source"))
        out["gps"] = r
    else:
        out["gps"] = None
    if clean.mag is not None and len(clean.mag.t):
        r = common("mag", clean.mag.t)
        r.update(frame="FRD", units="T")
        out["mag"] = r
    else:
        out["mag"] = None
    odo = getattr(clean, "odometer", None)
    if odo is not None and len(odo.t):
        r = common("odometer", odo.t)
        r.update(frame="vehicle x (forward)", units="m/s")
        out["odometer"] = r
    if clean.truth is not None and len(clean.truth.t):
        r = common("truth", clean.truth.t)
        r.update(frame="NED, q_b^n", units="rad, m, m/s", biases=clean.truth.bias_accel is not None)
        out["truth"] = r
    else:
        out["truth"] = None
    return out


def build_report(path, log: Log, rep: SanityReport) -> dict:
    clean = rep.log
    streams, origin = streams_table(path, log, clean)
    meta = log.meta if isinstance(log.meta, dict) else {}
    fmt = meta.get("format")
    if not fmt:
        p = Path(path)
        fmt = "mcap" if p.suffix.lower() == ".mcap" else ("csv" if p.is_dir() else None)
    conv = meta.get("conversions")
    report = {
        "insgps": __version__,
        "path": str(path),
        "format": fmt,
        "time": time_info(clean if len(clean.imu.t) else log),
        "streams": streams,
        "streams_from": origin,
        "replay": replay_view(clean, streams),
        "conversions": [str(c) for c in conv] if isinstance(conv, (list, tuple)) else [],
        "checks": rep.facts,
        "warnings": reader_warnings(log) + [f.message for f in rep.warnings],
        "warning_codes": [f.code for f in rep.warnings],
        "errors": [f.message for f in rep.errors],
        "error_codes": [f.code for f in rep.errors],
        "check_status": rep.status(),
        "usable": not rep.errors,
    }
    return _jsonable(report)


# ------------------------------------------------------------------------------------------------
def _num(v, fmt="{:.3f}", none="-"):
    return none if v is None else fmt.format(v)


def _table(rows: list[list[str]], right: set[int], indent="  ") -> list[str]:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    out = []
    for r in rows:
        cells = [c.rjust(w) if i in right else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths))]
        out.append((indent + "  ".join(cells)).rstrip())
    return out


def _wrapped(rows: list[list[str]], width: int = 100, indent: str = "  ") -> list[str]:
    """key  value rows with the value wrapped under itself."""
    import textwrap

    kw = max(len(k) for k, _ in rows)
    out = []
    for k, v in rows:
        body = textwrap.wrap(v, max(40, width - len(indent) - kw - 2)) or [""]
        out.append(f"{indent}{k.ljust(kw)}  {body[0]}".rstrip())
        out += [f"{indent}{' ' * kw}  {b}" for b in body[1:]]
    return out


def _bullets(items: list[str], width: int = 100) -> list[str]:
    import textwrap

    from .errors import plain

    out = []
    for it in items:
        out += textwrap.wrap(plain(it), width, initial_indent="  - ", subsequent_indent="    ")
    return out or ["  none"]


def _rate_txt(hz):
    if hz is None:
        return "-"
    return f"{hz:.1f} Hz" if hz >= 1 else f"{hz:.3g} Hz"


def _gap_txt(g):
    if not g or not g.get("count"):
        return "no gaps"
    return (f"{g['count']} gap{'s' if g['count'] > 1 else ''} (largest {g['largest_s']:.3f} s at "
            f"t = {g['largest_at_s']:.3f} s)")


def _of(n, m):
    if m == 0:
        return "-"
    if n == m:
        return f"all {m}"
    return "none" if n == 0 else f"{n} of {m}"


def render_text(r: dict) -> str:
    lines = [f"{r['path']}  ({r['format'] or 'unknown format'}, insgps {r['insgps']})"]
    t = r["time"]
    lines.append("")
    lines.append("time")
    base = {"unix": "unix (UTC)", "gps": "gps (GPST since 1980-01-06)", "gps_sow": "gps_sow (GPS seconds of week)",
            "relative": "relative"}.get(t["base"], t["base"])
    kv = [["base", f"{base}, t0_ns = {t['t0_ns']}"],
          ["span", f"{_num(t['t_first_s'])} .. {_num(t['t_last_s'])} s ({'IMU' if r['replay'] is not None else 'messages'}, "
                   f"{_num(t['duration_s'], '{:.1f}')} s)"]]
    if t.get("start_utc") or t.get("start_gpst"):
        s = " = ".join(x for x in (t.get("start_utc"), t.get("start_gpst")) if x)
        if t.get("gps_week") is not None:
            s += f" (GPS week {t['gps_week']}, {t['gps_sow']:.3f} s of week)"
        kv.append(["start", s])
    elif t.get("gps_sow") is not None:
        kv.append(["start", f"{t['gps_sow']:.3f} s of an unknown GPS week"])
    if t.get("note"):
        kv.append(["note", t["note"]])
    lines += _wrapped(kv)

    lines.append("")
    lines.append("channels" + (" (from the reader)" if r["streams_from"] == "reader" else
                               " (from the file's summary)" if r["streams_from"] == "file summary" else
                               " (the reader lists none: the canonical log's streams)"))
    rows = [["source", "schema", "count", "rate", "first [s]", "last [s]", "gaps", "role"]]
    for s in r["streams"]:
        rows.append([str(s.get("source") or "-"), str(s.get("schema") or "-"),
                     "-" if s.get("count") is None else str(s["count"]), _rate_txt(s.get("rate_hz")),
                     _num(s.get("t_first")), _num(s.get("t_last")),
                     "-" if s.get("gaps") is None else str(s["gaps"]), s.get("role") or "unused"])
    lines += _table(rows, {2, 3, 4, 5, 6})
    notes = [f"    {s.get('source')}: {s['note']}" for s in r["streams"] if s.get("note")]
    lines += notes

    lines.append("")
    rp = r["replay"]
    if rp is None:             # a file the reader could not make a log of (mcap_without_log)
        lines.append("replay cannot use this file")
        lines += _bullets([r.get("needs") or "", *r["errors"]])
        return "\n".join(lines) + "\n"
    lines.append("replay uses (converted to NED / FRD, SI)")
    vel_stream = next((s for s in r["streams"] if s.get("role") == "vel"), None)

    def frame_units(frame, units):
        fu = "; ".join(f"{k} {v}" for k, v in (("frame", frame), ("units", units)) if v)
        return f" ({fu})" if fu else ""

    def src(x):
        return (f" from {x['source']}" if x.get("source") else "") + frame_units(x.get("source_frame"),
                                                                                 x.get("source_units"))

    rows = []
    i = rp["imu"]
    rows.append(["IMU", f"{i['count']} samples at {_rate_txt(i['rate_hz'])}{src(i)}; {i['sampling']} rates"
                 + (" + increments" if i["increments"] else "") + f"; {_gap_txt(i['gaps'])}"])
    g = rp.get("gps")
    if g:
        m = g["count"]
        txt = (f"{m} fixes at {_rate_txt(g['rate_hz'])}{src(g)}; covariance: {_of(g['position_covariance_rows'], m)}; "
               f"velocity: {_of(g['velocity_rows'], m)}")
        if g["velocity_rows"]:
            txt += f" (covariance {_of(g['velocity_covariance_rows'], g['velocity_rows'])})"
            if vel_stream:
                txt += f" from {vel_stream.get('source')}" + frame_units(vel_stream.get("frame"), vel_stream.get("units"))
        rows.append(["GPS", f"{txt}; {_gap_txt(g['gaps'])}"])
    else:
        rows.append(["GPS", "none: only -e ins can run"])
    mg = rp.get("mag")
    rows.append(["magnetometer", f"{mg['count']} samples at {_rate_txt(mg['rate_hz'])}{src(mg)}" if mg
                 else "none (-e ogg needs one)"])
    od = rp.get("odometer")
    if od:
        rows.append(["odometer", f"{od['count']} samples at {_rate_txt(od['rate_hz'])}{src(od)} (for --aiding odometer)"])
    tr = rp.get("truth")
    rows.append(["truth", f"{tr['count']} rows at {_rate_txt(tr['rate_hz'])}{src(tr)}: position, velocity, attitude"
                 + (", biases" if tr["biases"] else "") if tr else "none: no error statistics; --init gps or align"])
    lines += _wrapped(rows)

    if r["conversions"]:
        lines.append("")
        lines.append("conversions")
        lines += [f"  {c}" for c in r["conversions"]]

    ck = r.get("checks") or {}
    lines.append("")
    lines.append("checks")
    rows = []
    gv = ck.get("gravity")
    if gv:
        d = gv.get("direction_frd") or [None] * 3
        dtxt = ", ".join("-" if x is None else f"{x:+.2f}" for x in d)
        rows.append(["gravity", f"|f| {_num(gv.get('f_mps2'), '{:.4f}')} m/s^2 over the {gv.get('source')}; normal "
                     f"gravity {_num(gv.get('normal_gravity_mps2'), '{:.4f}')}"
                     + ("" if gv.get("latitude_known") else " (45 deg assumed)")
                     + f"; ratio {_num(gv.get('ratio'), '{:.4f}')}; direction f/|f| (FRD) {dtxt}"])
    gy = ck.get("gyro") or {}
    turn = gy.get("turn")
    if turn:
        if turn.get("used"):
            rows.append(["gyro (turns)", f"rotation about the vertical = {turn['ratio']:.3g} x course change of the "
                         f"{turn['source']} ({turn['method']}, {turn['intervals']} intervals, "
                         f"{turn['turned_deg']:.0f} deg, R^2 {turn['r2']:.2f}): {turn.get('verdict', '-')}"])
        else:
            rows.append(["gyro (turns)", f"not conclusive ({turn.get('reason', '-')})"])
    st = gy.get("static")
    if st:
        rows.append(["gyro (at rest)", f"{st['duration_s']:.0f} s static: {st['vertical']:.3g} rad/s about the "
                     f"vertical, {st['horizontal']:.3g} horizontal"])
    if ck.get("gps_truth_median_m") is not None:
        d = ck["gps_truth_median_m"]
        rows.append(["GPS vs truth", "median horizontal distance "
                     + (f"{d:.3g} m" if d < 1000 else f"{d / 1000:.4g} km")])
    if ck.get("gps_vel_mismatch") is not None:
        rows.append(["GPS vel vs track", f"median mismatch {100 * ck['gps_vel_mismatch']:.1f} % of the speed"])
    if ck.get("mag_median_T") is not None:
        rows.append(["magnetometer", f"median |B| {1e6 * ck['mag_median_T']:.4g} uT"])
    lines += _wrapped(rows) if rows else ["  (no IMU physics checks possible)"]

    lines.append("")
    lines.append(f"warnings ({len(r['warnings'])})")
    lines += _bullets(r["warnings"])
    lines.append("")
    lines.append(f"errors ({len(r['errors'])})" + (": replay would stop here" if r["errors"] else ""))
    lines += _bullets(r["errors"])
    st = r.get("check_status") or {}
    if st:
        lines.append("")
        ok = [k for k, v in st.items() if v == "ok"]
        bad = [f"{k} ({v})" for k, v in st.items() if v != "ok"]
        lines.append(f"checks ({len(st)} run: {len(ok)} ok" + (f"; {', '.join(bad)}" if bad else "") + ")")
        lines += _bullets(["ok: " + ", ".join(ok)] if ok else [])
    return "\n".join(lines) + "\n"
