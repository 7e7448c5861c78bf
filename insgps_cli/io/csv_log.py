"""CSV folder log: ``imu.csv`` (+ ``gps.csv``, ``mag.csv``, ``truth.csv``, ``odometer.csv``) and ``meta.json``.

Columns, units and frames are specified in ``formats/csv/*.json`` and ``meta.json`` by
``formats/jsonschema/insgps.CsvMeta.json``; frames are ours (NED/FRD), lat/lon in degrees, time
``t`` in seconds relative to ``meta.json: t0_ns``. Values are written as Python's shortest
round-trip repr (lossless), NaN as ``nan``; the reader also accepts empty fields as NaN. The
reader rejects what it cannot parse (header, field count, non-numbers); rows with NaN/Inf
values, times out of order and duplicate times are left to the load-time checks
(insgps_cli.sanity), which drop, sort and count them as for every reader. ``meta["streams"]``
lists the files read (for ``insgps inspect``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..errors import LogError
from ..log import Gps, Imu, Log, Mag, Odometer, Truth
from ..timebase import TIME_BASES
from .atomic import atomic_output
from .formats import csv_columns
from .formats import json_default as _jsonable

_COV_IJ = (("nn", 0, 0), ("ne", 0, 1), ("nd", 0, 2), ("ee", 1, 1), ("ed", 1, 2), ("dd", 2, 2))
CONVERSION = "CSV: lat/lon deg -> rad"


def _rows_text(header: list[str], cols: list[np.ndarray]) -> str:
    return ",".join(header) + "\n" + _rows_body(cols)


def _rows_body(cols: list[np.ndarray]) -> str:
    """One line per row (each ending in a newline), values as their shortest round-trip repr."""
    arr = np.column_stack([np.asarray(c, dtype=np.float64) for c in cols])
    return "".join(",".join(map(repr, r)) + "\n" for r in arr.tolist())


def _cov_cols(prefix: str, cov: np.ndarray) -> tuple[list[str], list[np.ndarray]]:
    return [f"{prefix}_{ij}" for ij, _i, _j in _COV_IJ], [cov[:, i, j] for _ij, i, j in _COV_IJ]


def log_columns(log: Log) -> dict[str, tuple[list[str], list[np.ndarray]]]:
    """{file name: (header, columns)} of the log's tables (lat/lon in degrees), checked against
    formats/csv/*.json."""
    out = {}
    imu = log.imu
    h = ["t", "gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z"]
    c = [imu.t, *np.asarray(imu.gyro, float).T, *np.asarray(imu.accel, float).T]
    if imu.dtheta is not None and imu.dv is not None:
        h += ["dtheta_x", "dtheta_y", "dtheta_z", "dv_x", "dv_y", "dv_z"]
        c += [*np.asarray(imu.dtheta, float).T, *np.asarray(imu.dv, float).T]
    out["imu.csv"] = (h, c)
    g = log.gps
    if g is not None:
        h = ["t", "lat", "lon", "h"]
        c = [g.t, np.degrees(g.lat), np.degrees(g.lon), g.h]
        if g.pos_cov is not None:
            hh, cc = _cov_cols("cov", np.asarray(g.pos_cov, float))
            h += hh
            c += cc
        if g.vel is not None:
            h += ["vel_n", "vel_e", "vel_d"]
            c += [*np.asarray(g.vel, float).T]
        if g.vel_cov is not None:
            hh, cc = _cov_cols("vel_cov", np.asarray(g.vel_cov, float))
            h += hh
            c += cc
        out["gps.csv"] = (h, c)
    od = log.odometer
    if od is not None:
        out["odometer.csv"] = (["t", "speed"], [od.t, od.speed])
    m = log.mag
    if m is not None:
        out["mag.csv"] = (["t", "mag_x", "mag_y", "mag_z"], [m.t, *np.asarray(m.field, float).T])
    tr = log.truth
    if tr is not None:
        h = ["t", "lat", "lon", "h", "vel_n", "vel_e", "vel_d", "qw", "qx", "qy", "qz"]
        c = [tr.t, np.degrees(tr.lat), np.degrees(tr.lon), tr.h, *np.asarray(tr.vel, float).T,
             *np.asarray(tr.quat, float).T]
        if tr.bias_accel is not None:
            h += ["bias_accel_x", "bias_accel_y", "bias_accel_z"]
            c += [*np.asarray(tr.bias_accel, float).T]
        if tr.bias_gyro is not None:
            h += ["bias_gyro_x", "bias_gyro_y", "bias_gyro_z"]
            c += [*np.asarray(tr.bias_gyro, float).T]
        out["truth.csv"] = (h, c)
    for name, (header, _c) in out.items():     # the writer must produce what the spec describes
        kind = name[:-4]
        known = {col["name"] for col in csv_columns(kind)}
        bad = [x for x in header if x not in known]
        if bad:
            raise AssertionError(f"{name}: columns {bad} not in formats/csv/{kind}.json")
    return out


def _meta_text(log: Log) -> str:
    meta = {"format": "insgps-csv", "version": 1, "t0_ns": int(log.t0_ns), "time_base": log.time_base,
            "imu_sampling": log.imu.sampling, "meta": log.meta}
    return json.dumps(meta, indent=2, sort_keys=True, default=_jsonable) + "\n"


def log_to_tables(log: Log) -> dict[str, str]:
    """{file name: CSV text} for the log (lat/lon written in degrees)."""
    out = {name: _rows_text(h, c) for name, (h, c) in log_columns(log).items()}
    out["meta.json"] = _meta_text(log)
    return out


def write_csv(log: Log, folder, force: bool = False) -> Path:
    """Write ``log`` as a CSV folder at ``folder`` (atomically: a temp folder renamed into place)."""
    folder = Path(folder)
    tables = log_to_tables(log)
    with atomic_output(folder, force, directory=True) as tmp:
        for name, text in tables.items():
            (tmp / name).write_text(text, encoding="utf-8")
    return folder


def write_csv_stream(pieces, folder, force: bool = False) -> Path:
    """Write a log given as consecutive :class:`Log` pieces (the first one's meta, t0_ns, time_base
    and IMU sampling are the log's; every piece has the streams the log has, possibly without rows)
    as :func:`write_csv` writes the whole log, the rows appended piece by piece (memory O(piece))."""
    folder = Path(folder)
    it = iter(pieces)
    with atomic_output(folder, force, directory=True) as tmp:      # an existing output is refused first
        first = next(it)
        (tmp / "meta.json").write_text(_meta_text(first), encoding="utf-8")
        files = {}
        try:
            for name, (h, c) in log_columns(first).items():
                files[name] = open(tmp / name, "w", encoding="utf-8")
                files[name].write(",".join(h) + "\n" + _rows_body(c))
            del first
            for piece in it:
                cols = log_columns(piece)
                if cols.keys() != files.keys():
                    raise ValueError(f"CSV pieces must have the same tables ({', '.join(files)}), not "
                                     f"{', '.join(cols)}")
                for name, (_h, c) in cols.items():
                    files[name].write(_rows_body(c))
        finally:
            for fh in files.values():
                fh.close()
    return folder


# ------------------------------------------------------------------------------------------------
def parse_numeric_rows(path, body: list[tuple[int, str]], header: list[str]) -> np.ndarray:
    """(line number, text) rows of comma-separated numbers -> (n, len(header)) float64; empty fields
    are NaN. Fast path np.loadtxt; on any irregularity the rows are parsed one by one so that the
    error names the line and the column."""
    k = len(header)
    if body:
        try:
            data = np.loadtxt([ln for _i, ln in body], delimiter=",", dtype=np.float64, ndmin=2)
            if data.shape[1] == k:
                return data
        except ValueError:
            pass
    data = np.empty((len(body), k))
    for r, (lineno, ln) in enumerate(body):
        fields = ln.split(",")
        if len(fields) != k:
            raise LogError(path, f"line {lineno}", f"expected {k} values, found {len(fields)}")
        for j, f in enumerate(fields):
            f = f.strip()
            if f == "":
                data[r, j] = math.nan
                continue
            try:
                data[r, j] = float(f)
            except ValueError:
                raise LogError(path, f"line {lineno}", f"column {header[j]}: {f!r} is not a number") from None
    return data


def _parse_table(path: Path, kind: str) -> dict[str, np.ndarray]:
    """Parse ``path`` against ``formats/csv/<kind>.json``: {column: float64 array}."""
    try:
        text = path.read_text(encoding="utf-8-sig")     # a UTF-8 BOM (spreadsheet exports) is not a column
    except (OSError, UnicodeDecodeError) as e:
        raise LogError(path, None, f"cannot read: {e}") from None
    lines = text.splitlines()
    header = parse_header(path, kind, lines[0] if lines else "")
    body = [(i + 2, ln) for i, ln in enumerate(lines[1:]) if ln.strip()]
    data = parse_numeric_rows(path, body, header)
    # Values are not judged here: NaN/Inf rows, unsorted and duplicate stamps are dropped,
    # sorted and counted by the load-time checks (insgps_cli.sanity), as for every reader.
    return {h: data[:, j] for j, h in enumerate(header)}


def parse_header(path: Path, kind: str, line: str) -> list[str]:
    """The column names of a table's first line, checked against ``formats/csv/<kind>.json``."""
    spec = csv_columns(kind)
    known = {c["name"]: c for c in spec}
    if not line.strip():
        raise LogError(path, "line 1", "missing header row")
    header = [h.strip() for h in line.split(",")]
    for h in header:
        if h not in known:
            raise LogError(path, "line 1", f"unknown column {h!r} (expected: {', '.join(known)})")
    dup = {h for h in header if header.count(h) > 1}
    if dup:
        raise LogError(path, "line 1", f"duplicate column(s) {', '.join(sorted(dup))}")
    missing = [c["name"] for c in spec if c["required"] and c["name"] not in header]
    if missing:
        raise LogError(path, "line 1", f"missing required column(s) {', '.join(missing)}")
    return header


def _group(cols, path, names: list[str], label: str):
    have = [n in cols for n in names]
    if not any(have):
        return None
    if not all(have):
        raise LogError(path, "line 1", f"{label}: columns {', '.join(n for n, h in zip(names, have) if not h)} missing")
    return np.column_stack([cols[n] for n in names])


def _cov(cols, path, prefix, warnings=None):
    """The covariance columns as (n, 3, 3); a row of zeros is unknown (NaN), as the MCAP, RTKLIB,
    KF-GINS and mapped readers read it (the configured sigma is used for those fixes)."""
    names = [f"{prefix}_{ij}" for ij, _i, _j in _COV_IJ]
    flat = _group(cols, path, names, f"{prefix} covariance")
    if flat is None:
        return None
    cov = np.empty((len(flat), 3, 3))
    for k, (_ij, i, j) in enumerate(_COV_IJ):
        cov[:, i, j] = flat[:, k]
        cov[:, j, i] = flat[:, k]
    zero = np.all(flat == 0.0, axis=1)
    if zero.any():
        cov[zero] = np.nan
        if warnings is not None:
            warnings.append(f"{Path(path).name}: {int(zero.sum())} of {len(flat)} fixes with an all-zero {prefix} "
                            "covariance: read as unknown (the configured [gps] sigma is used for them)")
    return cov


def read_csv(folder, **_options) -> Log:
    """Read a CSV folder log (see module docstring) into a :class:`Log` (lat/lon -> rad)."""
    folder = Path(folder)
    t0_ns, time_base, sampling, meta = read_meta(folder)
    p = folder / "imu.csv"
    imu = imu_of(_parse_table(p, "imu"), p, sampling)
    reader_warn: list[str] = []
    gps, mag, odo = read_low_rate(folder, reader_warn)
    truth = None
    p = folder / "truth.csv"
    if p.is_file():
        truth = truth_of(_parse_table(p, "truth"), p)
    meta = finish_meta(folder, meta, imu, gps, mag, truth, odo, reader_warn)
    return Log(imu=imu, gps=gps, mag=mag, truth=truth, t0_ns=t0_ns, time_base=time_base, meta=meta, odometer=odo)


def read_meta(folder: Path) -> tuple[int, str, str, dict]:
    """(t0_ns, time_base, IMU sampling, the stored meta) of ``meta.json``; the folder must hold imu.csv."""
    mp = folder / "meta.json"
    md: dict = {}
    if mp.exists():
        try:
            md = json.loads(mp.read_text(encoding="utf-8-sig"))
        except (OSError, ValueError, RecursionError) as e:
            raise LogError(mp, None, f"invalid JSON: {e}") from None
        if not isinstance(md, dict):
            raise LogError(mp, None, "must be a JSON object")
    t0 = md.get("t0_ns", 0)
    try:
        if isinstance(t0, bool) or not isinstance(t0, (int, float)):
            raise TypeError
        t0_ns = int(t0)
    except (TypeError, ValueError, OverflowError):
        raise LogError(mp, "key 't0_ns'", "must be an integer") from None
    time_base = md.get("time_base", "relative")
    if time_base not in TIME_BASES:
        raise LogError(mp, "key 'time_base'", f"must be one of unix, gps, gps_sow, relative, not {time_base!r}")
    sampling = md.get("imu_sampling", "average")
    if sampling not in ("instantaneous", "average"):
        raise LogError(mp, "key 'imu_sampling'", f"must be instantaneous or average, not {sampling!r}")
    meta = md.get("meta") or {}
    if not isinstance(meta, dict):
        raise LogError(mp, "key 'meta'", "must be a JSON object")
    if not (folder / "imu.csv").is_file():
        raise LogError(folder, None, "no imu.csv in the folder")
    return t0_ns, time_base, sampling, dict(meta)


def imu_of(c: dict, p: Path, sampling: str) -> Imu:
    """The Imu of imu.csv's columns (all rows, or a block of them: the streamed read)."""
    return Imu(t=c["t"], gyro=_group(c, p, ["gyro_x", "gyro_y", "gyro_z"], "gyro"),
               accel=_group(c, p, ["accel_x", "accel_y", "accel_z"], "accel"), sampling=sampling,
               dtheta=_group(c, p, ["dtheta_x", "dtheta_y", "dtheta_z"], "dtheta"),
               dv=_group(c, p, ["dv_x", "dv_y", "dv_z"], "dv"))


def truth_of(c: dict, p: Path) -> Truth:
    """The Truth of truth.csv's columns (lat/lon deg -> rad; all rows or a block of them)."""
    return Truth(t=c["t"], lat=np.radians(c["lat"]), lon=np.radians(c["lon"]), h=c["h"],
                 vel=_group(c, p, ["vel_n", "vel_e", "vel_d"], "velocity"),
                 quat=_group(c, p, ["qw", "qx", "qy", "qz"], "quaternion"),
                 bias_accel=_group(c, p, ["bias_accel_x", "bias_accel_y", "bias_accel_z"], "bias_accel"),
                 bias_gyro=_group(c, p, ["bias_gyro_x", "bias_gyro_y", "bias_gyro_z"], "bias_gyro"))


def read_low_rate(folder: Path, reader_warn: list):
    """(gps, mag, odometer) of gps.csv, mag.csv, odometer.csv (None when absent), read whole."""
    gps = mag = odo = None
    p = folder / "gps.csv"
    if p.is_file():
        c = _parse_table(p, "gps")
        gps = Gps(t=c["t"], lat=np.radians(c["lat"]), lon=np.radians(c["lon"]), h=c["h"],
                  pos_cov=_cov(c, p, "cov", reader_warn), vel=_group(c, p, ["vel_n", "vel_e", "vel_d"], "velocity"),
                  vel_cov=_cov(c, p, "vel_cov", reader_warn))
    p = folder / "mag.csv"
    if p.is_file():
        c = _parse_table(p, "mag")
        mag = Mag(t=c["t"], field=_group(c, p, ["mag_x", "mag_y", "mag_z"], "mag"))
    p = folder / "odometer.csv"
    if p.is_file():
        c = _parse_table(p, "odometer")
        odo = Odometer(t=c["t"], speed=c["speed"])
    return gps, mag, odo


def finish_meta(folder: Path, meta: dict, imu, gps, mag, truth, odo, reader_warn: list, spans=None) -> dict:
    """The Log's meta: the stored one with this reader's conversions, format, streams and warnings
    (``spans``: {file: (count, (first, last))} of tables not held whole, see _streams)."""
    conv = meta.get("conversions", [])
    conv = [str(c) for c in conv] if isinstance(conv, list) else []
    if CONVERSION not in conv:
        conv.append(CONVERSION)
    meta["conversions"] = conv
    # what this reader found (insgps inspect); a stored copy of another reader's findings is kept
    # under source_* names so that it is not shown as this file's
    for k in ("warnings", "streams", "format"):
        if k in meta:
            meta[f"source_{k}"] = meta.pop(k)
    meta["format"] = "csv"
    meta["streams"] = _streams(folder, imu, gps, mag, truth, odo, spans)
    if reader_warn:
        meta["warnings"] = reader_warn
    return meta


def _span(t):
    t = np.asarray(t, dtype=float)
    t = t[np.isfinite(t)]
    return (float(t.min()), float(t.max())) if len(t) else (None, None)


def _streams(folder: Path, imu, gps, mag, truth, odo=None, spans=None) -> list[dict]:
    """meta["streams"]: one entry per file (the reader metadata contract of insgps inspect); the
    count and the finite stamps' span of a table in ``spans`` ({file: (count, (min, max))}) are given
    (a streamed table), the others' are those of their rows."""
    out = []

    def add(name, obj, role, frame, units, note=None):
        count, (a, b) = (spans or {}).get(name) or (len(obj.t), _span(obj.t))
        out.append({"source": name, "schema": f"insgps-csv {name[:-4]}", "count": int(count), "role": role,
                    "frame": frame, "units": units, "t_first": a, "t_last": b, "note": note})

    add("imu.csv", imu, "imu", "FRD", "rad/s, m/s^2" + ("; increments rad, m/s" if imu.dtheta is not None else ""),
        f"{imu.sampling} rates")
    if gps is not None:
        parts = ["lat/lon deg, h m"]
        if gps.pos_cov is not None:
            parts.append("cov m^2 NED")
        if gps.vel is not None:
            parts.append("vel m/s NED")
        add("gps.csv", gps, "gps", "NED", ", ".join(parts))
    if mag is not None:
        add("mag.csv", mag, "mag", "FRD", "T")
    if truth is not None:
        add("truth.csv", truth, "truth", "NED, q_b^n FRD->NED", "lat/lon deg, h m, vel m/s")
    if odo is not None:
        add("odometer.csv", odo, "odometer", "vehicle x (forward)", "m/s")
    for extra in sorted(p.name for p in folder.iterdir() if p.is_file() and p.suffix.lower() == ".csv"
                        and p.name not in ("imu.csv", "gps.csv", "mag.csv", "truth.csv", "odometer.csv")):
        out.append({"source": extra, "schema": None, "count": None, "role": None, "frame": None, "units": None,
                    "t_first": None, "t_last": None, "note": "not an insgps CSV table: ignored"})
    return out
