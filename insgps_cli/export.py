"""Solution export: one file per estimator, ``DIR/NAME.csv`` (and/or ``DIR/NAME.parquet``).

Columns, units and groups are specified in ``formats/csv/export.json`` (loaded here, by the writer
and by the reader :mod:`insgps_cli.io.reference`); the prose is ``formats/export.md``.

* ``time``: the epoch on the log's own scale (``Log.time_base``): ``t0_ns + round(t * 1e9)``
  nanoseconds written as an exact decimal number of seconds (CSV) or as the nearest float64
  (Parquet). The header line ``# insgps export: {json}`` (Parquet: schema metadata
  ``insgps_export``) states ``time_base`` and ``t0_ns``, so ``t = time - t0_ns / 1e9`` is the
  replay's clock (the one of ``--gnss-outage`` and of ``score --from/--to/--outages``).
* position lat/lon deg, h m; velocity NED m/s; roll/pitch/yaw deg and the quaternion q_b^n;
  1-sigma columns; estimated biases (accelerometer m/s^2, gyroscope deg/h) and their sigmas.
* Floats are written as the shortest decimal that reads back to the same float64 (lossless).
"""

from __future__ import annotations

import json
import math
import os
from functools import lru_cache
from pathlib import Path

import numpy as np

from .errors import OutputError, UsageError

NS = 1_000_000_000
FORMAT_NAME = "insgps-export"
FORMAT_VERSION = 1
HEADER_PREFIX = "# insgps export: "
PARQUET_META_KEY = b"insgps_export"
EXTENSIONS = {"csv": (".csv",), "parquet": (".parquet",), "both": (".csv", ".parquet"),
              "kml": (".kml",), "gpx": (".gpx",), "pos": (".pos",)}
#: what --export-format accepts, comma separated (e.g. "parquet,kml,gpx,pos")
FORMAT_WORDS = tuple(EXTENSIONS)
#: deg/h per rad/s
DEGPH = math.degrees(1.0) * 3600.0

#: what ``time`` counts from, per time base
TIME_ORIGINS = {
    "unix": "seconds since 1970-01-01T00:00:00 UTC (POSIX: leap seconds not counted)",
    "gps": "seconds since 1980-01-06T00:00:00 GPST (GPS time)",
    "gps_sow": "GPS seconds of week (the week is unknown)",
    "relative": "seconds since the log's origin (no absolute epoch known)",
}


@lru_cache(maxsize=None)
def _spec_cached() -> str:
    from .io.formats import formats_dir

    return (formats_dir() / "csv" / "export.json").read_text(encoding="utf-8")


def spec() -> dict:
    """The parsed ``formats/csv/export.json`` (a fresh dict each call)."""
    return json.loads(_spec_cached())


def column_names() -> list[str]:
    return [c["name"] for c in spec()["columns"]]


def groups() -> dict[str, list[str]]:
    """{group: [column names]} in file order (time, position, velocity, euler, quaternion, sigmas, biases)."""
    out: dict[str, list[str]] = {}
    for c in spec()["columns"]:
        out.setdefault(c["group"], []).append(c["name"])
    return out


def required_groups() -> list[str]:
    g = []
    for c in spec()["columns"]:
        if c["required"] and c["group"] not in g:
            g.append(c["group"])
    return g


def extensions(export_format: str) -> tuple[str, ...]:
    """The file extensions of an --export-format value: one word or a comma-separated list of
    csv, parquet, both (= csv,parquet), kml, gpx, pos (UsageError for anything else)."""
    out: list[str] = []
    words = [w.strip().lower() for w in str(export_format).split(",")]
    for w in words:
        if w not in EXTENSIONS:
            raise UsageError(f"--export-format: {w!r} is not one of {', '.join(FORMAT_WORDS)} "
                             "(a comma-separated list is accepted, e.g. parquet,kml,gpx,pos)")
        out += [e for e in EXTENSIONS[w] if e not in out]
    return tuple(out)


def _want_parquet(export_format: str) -> bool:
    return ".parquet" in extensions(export_format)


def _check_pyarrow(what: str):
    try:
        import pyarrow  # noqa: F401
        import pyarrow.parquet  # noqa: F401  (the check is the import)
    except ImportError:
        raise UsageError(f"{what} needs pyarrow (it comes with rerun-sdk; pip install pyarrow)") from None


def check_export_dir(export_dir, names, export_format: str = "csv", force: bool = False) -> list[Path]:
    """Before a run: DIR's parent must exist and no target file may exist without ``force``;
    DIR is created when missing. Returns the paths that will be written."""
    exts = extensions(export_format)
    d = Path(export_dir)
    parent = os.path.dirname(os.path.abspath(d))
    if not os.path.isdir(parent):
        raise OutputError(f"{export_dir}: folder {parent} does not exist")
    if d.exists() and not d.is_dir():
        raise OutputError(f"{export_dir} exists and is not a folder")
    if _want_parquet(export_format):
        _check_pyarrow("--export-format parquet")
    targets = [d / f"{n}{ext}" for n in names for ext in exts]
    if not force:
        for p in targets:
            if p.exists() or p.is_symlink():
                raise OutputError(f"{p} exists; use --force to overwrite")
    try:
        d.mkdir(exist_ok=True)
    except OSError as e:
        raise OutputError(f"cannot create {export_dir}: {e.strerror or e}") from None
    return targets


# ------------------------------------------------------------------------------------------------
def time_ns(t, t0_ns: int) -> np.ndarray:
    """Absolute integer nanoseconds ``t0_ns + round(t * 1e9)`` (int64)."""
    return np.rint(np.asarray(t, dtype=float) * 1e9).astype(np.int64) + np.int64(int(t0_ns))


def ns_to_decimal(ns) -> list[str]:
    """Exact decimal seconds of integer nanoseconds (trailing zeros trimmed, at least one decimal)."""
    try:
        return _ns_to_decimal_arrow(ns).to_pylist()
    except ImportError:     # a build without pyarrow
        out = []
        for n in np.asarray(ns, dtype=np.int64).tolist():
            a = -n if n < 0 else n
            s = f"{'-' if n < 0 else ''}{a // NS}.{a % NS:09d}".rstrip("0")
            out.append(s + "0" if s.endswith(".") else s)
        return out


def _ns_to_decimal_arrow(ns):
    """:func:`ns_to_decimal` as a pyarrow string array, built by vectorised string kernels (1 h at
    200 Hz: 0.1 s against 1.5 s for a Python loop of f-strings, load average 12 on 2 cores)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    ns = np.asarray(ns, dtype=np.int64)
    neg = ns < 0
    a = np.abs(ns)          # |int64 min| is not representable, but no epoch is 292 years before 1970
    whole = pc.cast(pa.array(a // NS), pa.string())
    frac = pc.utf8_rtrim(pc.utf8_lpad(pc.cast(pa.array(a % NS), pa.string()), 9, "0"), "0")
    frac = pc.if_else(pc.equal(frac, ""), "0", frac)
    txt = pc.binary_join_element_wise(whole, frac, ".")
    if neg.any():
        txt = pc.if_else(pa.array(neg), pc.binary_join_element_wise("-", txt, ""), txt)
    return txt


def ns_to_seconds(ns) -> np.ndarray:
    """Nearest float64 of integer nanoseconds / 1e9 (Python's correctly rounded int division: the same
    float as parsing the exact decimal of :func:`ns_to_decimal`)."""
    return np.array([n / NS for n in np.asarray(ns, dtype=np.int64).tolist()], dtype=float)


def solution_columns(res, log) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(time ns, {column: float64 array}) of a Result, in spec order (groups the estimator has)."""
    from . import rotation
    from .metrics import _sigma_euler

    n = len(res.t)
    cols: dict[str, np.ndarray] = {}
    cols["lat"] = np.degrees(np.asarray(res.lat, float))
    cols["lon"] = np.degrees(np.asarray(res.lon, float))
    cols["h"] = np.asarray(res.h, float)
    vel = np.asarray(res.vel, float)
    for i, a in enumerate("NED"):
        cols[f"v_{a}"] = vel[:, i]
    quat = np.asarray(res.quat, float)
    roll, pitch, yaw = rotation.quat_to_euler(quat)
    cols["roll"], cols["pitch"], cols["yaw"] = np.degrees(roll), np.degrees(pitch), np.degrees(yaw)
    for i, a in enumerate("wxyz"):
        cols[f"q{a}"] = quat[:, i]
    sig = None if res.sigma is None else np.asarray(res.sigma, float)
    if sig is not None:
        for i, a in enumerate("NED"):
            cols[f"sigma_{a}"] = sig[:, i]
        for i, a in enumerate("NED"):
            cols[f"sigma_v_{a}"] = sig[:, 3 + i]
        if res.cov_att is not None:
            se = np.degrees(_sigma_euler(pitch, yaw, res.cov_att, np.ones(n, dtype=bool)))
            for i, a in enumerate(("roll", "pitch", "yaw")):
                cols[f"sigma_{a}"] = se[:, i]
    if res.bias_accel is not None:
        b = np.asarray(res.bias_accel, float)
        for i, a in enumerate("xyz"):
            cols[f"bias_accel_{a}"] = b[:, i]
    if res.bias_gyro is not None:
        b = np.asarray(res.bias_gyro, float) * DEGPH
        for i, a in enumerate("xyz"):
            cols[f"bias_gyro_{a}"] = b[:, i]
    if sig is not None and res.bias_accel is not None:
        for i, a in enumerate("xyz"):
            cols[f"sigma_bias_accel_{a}"] = sig[:, 9 + i]
    if sig is not None and res.bias_gyro is not None:
        for i, a in enumerate("xyz"):
            cols[f"sigma_bias_gyro_{a}"] = sig[:, 12 + i] * DEGPH
    # the 21/27-state filters' scale factors (ppm) and misalignments (mrad), states 15.. (error_model)
    x = (getattr(res, "extra", None) or {}).get("imu_errors")
    if x is not None:
        x = np.asarray(x, float)
        names = [f"scale_{k}_{a}" for k in ("gyro", "accel") for a in "xyz"] + [
            f"misalign_{k}_{a}" for k, a in (("gyro", "xy"), ("gyro", "xz"), ("gyro", "yz"), ("accel", "yx"),
                                             ("accel", "zx"), ("accel", "zy"))]
        for j in range(min(x.shape[1], 12)):
            f = 1e6 if j < 6 else 1e3
            cols[names[j]] = x[:, j] * f
            if sig is not None and sig.shape[1] > 15 + j:
                cols["sigma_" + names[j]] = sig[:, 15 + j] * f
    # the writer must produce what the spec describes: known names, whole groups, spec order
    order = column_names()
    bad = [k for k in cols if k not in order]
    if bad:
        raise AssertionError(f"export columns {bad} not in formats/csv/export.json")
    for g, members in groups().items():
        have = [m in cols for m in members if m != "time"]
        if any(have) and not all(have):
            raise AssertionError(f"export group {g} incomplete")
    cols = {k: np.ascontiguousarray(cols[k]) for k in order if k in cols}
    return time_ns(res.t, log.t0_ns), cols


def header_meta(res, log) -> dict:
    from . import __version__

    md = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "estimator": res.name, "time_base": log.time_base,
          "t0_ns": int(log.t0_ns), "time_origin": TIME_ORIGINS.get(log.time_base, ""), "insgps": __version__}
    for k in ("init", "position_estimated", "position_source"):
        if k in res.meta:
            md[k] = res.meta[k]
    src = log.meta.get("source") if isinstance(log.meta, dict) else None
    if isinstance(src, str):
        md["source"] = src
    return md


def header_lines(md: dict) -> list[str]:
    tb = md["time_base"]
    return [HEADER_PREFIX + json.dumps(md, sort_keys=True, separators=(",", ":")),
            f"# time: {TIME_ORIGINS.get(tb, tb)} (time_base {tb}); t = time - t0_ns/1e9 with t0_ns = "
            f"{md['t0_ns']} is the replay's clock",
            "# columns and units: formats/csv/export.json (lat/lon deg, h m above WGS-84, v_N/v_E/v_D m/s, "
            "roll/pitch/yaw deg of q_b^n FRD->NED, sigma_* 1-sigma, accel bias m/s^2, gyro bias deg/h)"]


def _csv_bytes_numpy(header: list[str], time_txt: list[str], cols: dict) -> str:
    arr = np.column_stack(list(cols.values())) if cols else np.empty((len(time_txt), 0))
    lines = [",".join(header)]
    lines += [",".join([t, *map(repr, r)]) for t, r in zip(time_txt, arr.tolist())]
    return "\n".join(lines) + "\n"


def write_csv_file(path, md: dict, ns: np.ndarray, cols: dict, force: bool = False) -> Path:
    from .io.atomic import atomic_output

    path = Path(path)
    header = ["time", *cols]
    with atomic_output(path, force=force) as tmp:
        with open(tmp, "wb") as f:
            f.write(("\n".join(header_lines(md)) + "\n").encode("utf-8"))
            try:
                import pyarrow as pa
                import pyarrow.csv as pacsv
            except ImportError:     # a build without pyarrow: Python's repr, same text
                f.write(_csv_bytes_numpy(header, ns_to_decimal(ns), cols).encode("utf-8"))
            else:
                f.write((",".join(header) + "\n").encode("utf-8"))
                table = pa.table({"time": _ns_to_decimal_arrow(ns),
                                  **{k: pa.array(v, pa.float64()) for k, v in cols.items()}})
                pacsv.write_csv(table, f, pacsv.WriteOptions(include_header=False, quoting_style="none"))
    return path


def write_parquet_file(path, md: dict, ns: np.ndarray, cols: dict, force: bool = False) -> Path:
    from .io.atomic import atomic_output

    _check_pyarrow("a Parquet export")
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    table = pa.table({"time": pa.array(ns_to_seconds(ns), pa.float64()),
                      **{k: pa.array(v, pa.float64()) for k, v in cols.items()}})
    table = table.replace_schema_metadata({PARQUET_META_KEY: json.dumps(md, sort_keys=True).encode("utf-8")})
    with atomic_output(path, force=force) as tmp:
        # float64 columns of a solution have next to no repeated values: no dictionary pages, and
        # LZ4 instead of zstd (35 x 720 001 columns: 0.8 s against 3.3 s with the defaults and
        # zstd, the same size within 5 %, load average 12 on 2 cores; bench/bench_kfgins_hour.py)
        pq.write_table(table, str(tmp), compression="lz4", use_dictionary=False)
    return path


def export_result(res, log, export_dir, export_format: str = "csv", force: bool = False) -> list[Path]:
    """Write ``res`` (with its sigma and cov_att still present) to DIR/NAME.csv and/or .parquet, and
    the map tracks .kml/.gpx/.pos (insgps_cli.export_geo) when asked; returns the paths written."""
    exts = extensions(export_format)
    out = []
    d = Path(export_dir)
    if ".csv" in exts or ".parquet" in exts:
        ns, cols = solution_columns(res, log)
        md = header_meta(res, log)
        for ext in exts:
            p = d / f"{res.name}{ext}"
            if ext == ".csv":
                out.append(write_csv_file(p, md, ns, cols, force=force))
            elif ext == ".parquet":
                out.append(write_parquet_file(p, md, ns, cols, force=force))
    geo = [e[1:] for e in exts if e in (".kml", ".gpx", ".pos")]
    if geo:
        from .export_geo import write_geo

        for fmt in geo:
            out.append(write_geo(res, log, d, fmt, force=force))
    return out


class SolutionWriter:
    """One estimator's solution written chunk by chunk (the streaming replay): DIR/NAME.csv and/or
    .parquet, each in a temporary file renamed by :meth:`close` (removed by :meth:`abort`), the same
    files as :func:`export_result` of the whole run. The Parquet file gets one row group per chunk.
    The map tracks (.kml, .gpx, .pos: at most export_geo.RATE_HZ epochs a second) keep the epochs
    they show, chunk by chunk, and are written by :meth:`close`. ``log`` is anything with the log's
    ``t0_ns``, ``time_base`` and ``meta`` (a Log or a LogInfo)."""

    def __init__(self, export_dir, name: str, export_format: str, log, force: bool = False):
        import contextlib

        self.dir, self.name, self.format, self.log, self.force = Path(export_dir), name, export_format, log, force
        self.stack = contextlib.ExitStack()
        self.paths: list[Path] = []
        self.csv = self.parquet = None
        self.opened = False
        exts = extensions(export_format)
        self.table_exts = [e for e in exts if e in (".csv", ".parquet")]
        self.geo = [e[1:] for e in exts if e in (".kml", ".gpx", ".pos")]
        self.track, self.track_bin, self.last_row = [], None, None

    def _open(self, res, cols):
        from .io.atomic import atomic_output

        md = header_meta(res, self.log)
        for ext in self.table_exts:
            p = self.dir / f"{self.name}{ext}"
            tmp = self.stack.enter_context(atomic_output(p, force=self.force))
            self.paths.append(p)
            if ext == ".csv":
                f = self.stack.enter_context(open(tmp, "wb"))
                f.write(("\n".join(header_lines(md)) + "\n").encode("utf-8"))
                f.write((",".join(["time", *cols]) + "\n").encode("utf-8"))
                self.csv = f
            else:
                _check_pyarrow("a Parquet export")
                import pyarrow as pa
                import pyarrow.parquet as pq

                schema = pa.schema([("time", pa.float64())] + [(k, pa.float64()) for k in cols],
                                   metadata={PARQUET_META_KEY: json.dumps(md, sort_keys=True).encode("utf-8")})
                # no dictionary pages, LZ4 (see write_parquet_file)
                self.parquet = self.stack.enter_context(pq.ParquetWriter(str(tmp), schema, compression="lz4",
                                                                         use_dictionary=False))
        self.opened = True

    def write(self, res) -> None:
        """The chunk's epochs (a Result with its sigma and cov_att)."""
        if res is None or not len(res.t):
            return
        if self.geo:
            self._keep_track(res)
        if not self.table_exts:
            return
        ns, cols = solution_columns(res, self.log)
        if not self.opened:
            self._open(res, cols)
        if self.csv is not None:
            try:
                import pyarrow as pa
                import pyarrow.csv as pacsv
            except ImportError:
                body = _csv_bytes_numpy(["time", *cols], ns_to_decimal(ns), cols)
                self.csv.write(body.split("\n", 1)[1].encode("utf-8"))
            else:
                table = pa.table({"time": _ns_to_decimal_arrow(ns),
                                  **{k: pa.array(v, pa.float64()) for k, v in cols.items()}})
                pacsv.write_csv(table, self.csv, pacsv.WriteOptions(include_header=False, quoting_style="none"))
        if self.parquet is not None:
            import pyarrow as pa

            self.parquet.write_table(pa.table({"time": pa.array(ns_to_seconds(ns), pa.float64()),
                                               **{k: pa.array(v, pa.float64()) for k, v in cols.items()}}))

    def _keep_track(self, res):
        """The epochs export_geo.epochs keeps of the whole run: the first of each 1/RATE_HZ s bin
        (bins counted over the run, across chunks) and the last."""
        import dataclasses

        from .export_geo import RATE_HZ

        b = np.floor(np.asarray(res.t, float) * RATE_HZ + 1e-9)
        prev = b[0] - 1 if self.track_bin is None else self.track_bin
        keep = np.flatnonzero(np.diff(b, prepend=prev) > 0)
        self.track_bin = b[-1]
        few = dataclasses.replace(res, cov_att=None, p_update=None, p_update_t=None, innovations=None, extra=None)
        self.last_row = _rows(few, slice(len(res.t) - 1, len(res.t)))
        if len(keep):
            self.track.append(_rows(few, keep))
            self.track_last_kept = True if keep[-1] == len(res.t) - 1 else False
        else:
            self.track_last_kept = False

    def close(self) -> list[Path]:
        """Finish and rename the files; returns their paths."""
        self.stack.close()
        if self.geo and self.last_row is not None:
            from .chunks import concat
            from .export_geo import write_geo

            parts = self.track + ([] if self.track_last_kept else [self.last_row])
            track = concat(parts)
            for fmt in self.geo:
                self.paths.append(write_geo(track, self.log, self.dir, fmt, force=self.force))
        return self.paths

    def abort(self) -> None:
        """Remove the temporary files (an error stopped the run)."""
        try:
            raise RuntimeError("export aborted")
        except RuntimeError:
            import sys

            self.stack.__exit__(*sys.exc_info())


def _rows(res, idx):
    """A copy of Result ``res`` with its per-epoch arrays at ``idx``."""
    import dataclasses

    n = len(res.t)
    kw = {f.name: np.ascontiguousarray(v[idx]) for f in dataclasses.fields(res)
          for v in [getattr(res, f.name)] if isinstance(v, np.ndarray) and v.ndim >= 1 and len(v) == n}
    return dataclasses.replace(res, **kw)
