"""Read a navigation solution or a reference trajectory into one structure (for ``insgps score``).

Accepted inputs (detected, or forced with ``format``):

* ``export``: our solution export, CSV or Parquet (``formats/export.md``, ``formats/csv/export.json``);
* ``kfgins`` (a file): a KF-GINS ``.nav`` result or truth file (:func:`insgps_cli.io.kfgins.read_nav`);
* ``rtklib-pos``: an RTKLIB ``.pos`` solution (:func:`insgps_cli.io.rtklib_pos.read_pos`; position,
  velocity when the file has it, sigmas from its covariance);
* ``mapping``: a generic CSV described by a TOML column ``mapping`` (formats/mapping.md), with or
  without an [imu] table (:func:`insgps_cli.io.mapped.read_reference_streams`): its [truth] stream,
  or without one its [gps] positions; a ``.toml`` mapping whose streams name their files is
  recognised as REF itself;
* any log :func:`insgps_cli.io.read_log` reads (MCAP, CSV folder, KF-GINS folder...): its truth
  channel.

Everything comes out in our conventions: time ``t`` float seconds relative to ``t0_ns`` on scale
``time_base``, lat/lon rad, h m (WGS-84 ellipsoid), velocity NED m/s, attitude q_b^n (Hamilton,
scalar first, FRD -> NED), sigmas 1-sigma SI (attitude: Euler-angle sigmas in rad).
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..errors import LogError, UsageError
from . import READER_OPTIONS

NS = 1_000_000_000


@dataclass
class Reference:
    t: np.ndarray                           # (N,) s relative to t0_ns
    t0_ns: int
    time_base: str
    lat: np.ndarray                         # rad
    lon: np.ndarray                         # rad
    h: np.ndarray                           # m
    vel: np.ndarray | None = None           # (N, 3) NED m/s
    quat: np.ndarray | None = None          # (N, 4) q_b^n
    sigma_pos: np.ndarray | None = None     # (N, 3) NED m
    sigma_vel: np.ndarray | None = None     # (N, 3) m/s
    sigma_att: np.ndarray | None = None     # (N, 3) roll/pitch/yaw rad
    bias_accel: np.ndarray | None = None    # (N, 3) m/s^2
    bias_gyro: np.ndarray | None = None     # (N, 3) rad/s
    sigma_bias_accel: np.ndarray | None = None
    sigma_bias_gyro: np.ndarray | None = None
    source: str = ""                        # the path
    kind: str = ""                          # human description ("insgps export (ekf-closed)", ...)
    meta: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)

    ARRAYS = ("t", "lat", "lon", "h", "vel", "quat", "sigma_pos", "sigma_vel", "sigma_att", "bias_accel",
              "bias_gyro", "sigma_bias_accel", "sigma_bias_gyro")

    def __len__(self):
        return len(self.t)

    def subset(self, mask) -> "Reference":
        kw = {}
        for k in self.ARRAYS:
            v = getattr(self, k)
            kw[k] = None if v is None else v[mask]
        return replace(self, **kw, notes=list(self.notes))


# ------------------------------------------------------------------------------------------------
def _first_bytes(path: Path, n: int = 4096) -> bytes:
    try:
        with open(path, "rb") as f:
            return f.read(n)
    except OSError:
        return b""


def sniff(path) -> str:
    """'export-csv', 'export-parquet', 'nav', 'pos', 'mapping' or 'log' (anything else: left to read_log)."""
    p = Path(path)
    if p.is_dir():
        return "log"
    if p.suffix.lower() == ".toml":
        from .mapped import sniff_reference

        if sniff_reference(p):
            return "mapping"
    head = _first_bytes(p)
    if head[:4] == b"PAR1":
        return "export-parquet"
    suf = p.suffix.lower()
    if suf == ".mcap" or head[:8] == b"\x89MCAP0\r\n":
        return "log"
    text = head.decode("utf-8", errors="replace")
    if text.startswith("# insgps export"):
        return "export-csv"
    first = next((ln for ln in text.splitlines() if ln.strip() and not ln.startswith("#")), "")
    if first.replace(" ", "").startswith("time,lat,lon,h"):
        return "export-csv"
    if suf == ".nav":
        return "nav"
    if suf == ".pos":
        return "pos"
    if suf == ".parquet":
        return "export-parquet"
    try:                       # content sniffers of the text readers (cheap, never raise)
        from . import rtklib_pos

        if rtklib_pos.sniff(p):
            return "pos"
    except ImportError:
        pass
    try:
        from . import kfgins

        if kfgins._classify(p) == "nav":
            return "nav"
    except ImportError:
        pass
    return "log"


def _is_kfgins_yaml(p: Path) -> bool:
    try:
        from .kfgins import is_yaml
    except ImportError:
        return False
    try:
        return bool(is_yaml(p))
    except Exception:       # a sniffer: never raises
        return False


def _no_options(path, what: str, options: dict, allowed=()):
    for k, v in options.items():
        if v is not None and k not in allowed:
            raise UsageError(f"{READER_OPTIONS.get(k, k)} does not apply to {what} ({path})")


def read_reference(path, format: str | None = None, mapping=None, gps_quality=None, imu_frame=None,
                   topics=None, time=None) -> Reference:
    """Read ``path`` (see the module docstring); raises LogError / UsageError (one line) on bad input."""
    p = Path(path)
    if not p.exists():
        raise LogError(p, None, "no such file or folder")
    opts = {"mapping": mapping, "gps_quality": gps_quality, "imu_frame": imu_frame, "topics": topics, "time": time}
    kind = None
    if format in ("export", "insgps-export"):
        kind = "export-parquet" if (_first_bytes(p, 4) == b"PAR1" or p.suffix.lower() == ".parquet") else "export-csv"
    elif format in ("kfgins", "kfgins-nav") and p.is_file() and not _is_kfgins_yaml(p):
        kind = "nav"
    elif format in ("rtklib-pos", "rtklib") and p.is_file():
        kind = "pos"
    elif format == "mapped" or (mapping is not None and format is None):
        kind = "mapping"
    elif format is not None or mapping is not None:
        kind = "log"
    else:
        kind = sniff(p)
    if kind == "log" and p.is_dir():
        _refuse_export_folder(p)
    if kind == "export-csv":
        _no_options(p, "insgps export files", opts)
        ref = read_export_csv(p)
    elif kind == "export-parquet":
        _no_options(p, "insgps export files", opts)
        ref = read_export_parquet(p)
    elif kind == "nav":
        _no_options(p, "KF-GINS .nav files", opts)
        ref = _read_nav(p)
    elif kind == "pos":
        _no_options(p, "RTKLIB .pos files", opts, allowed=("gps_quality",))
        ref = _read_pos(p, gps_quality)
    elif kind == "mapping":
        _no_options(p, "a reference read through a column mapping (only its [truth] and [gps] are read)", opts,
                    allowed=("mapping", "gps_quality"))
        ref = _read_mapped(p, mapping if mapping is not None else p, gps_quality)
    else:
        ref = _read_log(p, format, opts)
    return check_time(ref)


def _refuse_export_folder(p: Path) -> None:
    """A folder written by ``replay --export DIR`` (one export per estimator) is not a log: name its files."""
    if any(p.glob("imu*")) or any(p.glob("*.mcap")):
        return
    exports = sorted(f.name for f in p.iterdir() if f.is_file() and sniff(f) in ("export-parquet", "export-csv"))
    if exports:
        raise LogError(p, None, f"a folder of replay exports ({', '.join(exports)}): give one of them, "
                                f"e.g. {p / exports[0]}")


# ------------------------------------------------------------------------------------------------
def _export_module():
    from .. import export
    return export


def _validate_columns(path, header: list[str], where: str) -> None:
    ex = _export_module()
    known = ex.column_names()
    for h in header:
        if h not in known:
            raise LogError(path, where, f"unknown column {h!r} (expected columns of formats/csv/export.json: "
                           f"{', '.join(known)})")
    dup = sorted({h for h in header if header.count(h) > 1})
    if dup:
        raise LogError(path, where, f"duplicate column(s) {', '.join(dup)}")
    spec = ex.spec()["columns"]
    missing = [c["name"] for c in spec if c["required"] and c["name"] not in header]
    if missing:
        raise LogError(path, where, f"missing required column(s) {', '.join(missing)}")
    for g, members in ex.groups().items():
        have = [m in header for m in members]
        if any(have) and not all(have):
            raise LogError(path, where, f"column group {g}: {', '.join(m for m, x in zip(members, have) if not x)} "
                           "missing")


_DEC = re.compile(r"\s*([+-]?)(\d+)(?:\.(\d{0,9}))?\s*")


def _exact_ns(strings) -> np.ndarray | None:
    """Integer ns of decimal strings with at most 9 decimals (None when one is not of that form)."""
    if isinstance(strings, np.ndarray) and strings.dtype == np.int64:
        return strings
    out = np.empty(len(strings), dtype=np.int64)
    for i, s in enumerate(strings):
        m = _DEC.fullmatch(s)
        if m is None:
            return None
        v = int(m[2]) * NS + int((m[3] or "").ljust(9, "0"))
        out[i] = -v if m[1] == "-" else v
    return out


def _header_json(path, text: str, where: str) -> dict:
    ex = _export_module()
    try:
        md = json.loads(text)
    except ValueError as e:
        raise LogError(path, where, f"invalid export header JSON: {e}") from None
    if not isinstance(md, dict) or md.get("format") != ex.FORMAT_NAME:
        raise LogError(path, where, "export header is not an insgps-export JSON object")
    return md


def _times_from_header(path, md: dict | None, where: str) -> tuple[int, str]:
    from ..timebase import TIME_BASES

    if md is None:
        return 0, "relative"
    tb = md.get("time_base", "relative")
    if tb not in TIME_BASES:
        raise LogError(path, where, f"time_base must be one of {', '.join(TIME_BASES)}, not {tb!r}")
    try:
        t0 = int(md.get("t0_ns", 0))
    except (TypeError, ValueError):
        raise LogError(path, where, "t0_ns must be an integer") from None
    return t0, tb


def read_export_csv(path) -> Reference:
    path = Path(path)
    ex = _export_module()
    md, md_line, n_skip, header_line = None, None, 0, None
    try:
        with open(path, encoding="utf-8") as f:
            for ln in f:
                if ln.startswith("#") or not ln.strip():
                    if ln.startswith(ex.HEADER_PREFIX):
                        md_line = f"line {n_skip + 1}"
                        md = _header_json(path, ln[len(ex.HEADER_PREFIX):].rstrip("\r\n"), md_line)
                    n_skip += 1
                    continue
                header_line = ln
                break
    except (OSError, UnicodeDecodeError) as e:
        raise LogError(path, None, f"cannot read: {e}") from None
    if header_line is None:
        raise LogError(path, None, "no column header row")
    header = [h.strip() for h in header_line.rstrip("\r\n").split(",")]
    _validate_columns(path, header, f"line {n_skip + 1}")
    t0, tb = _times_from_header(path, md, md_line)
    got = _read_body_arrow(path, n_skip, header)
    if got is None:
        got = _read_body_text(path, n_skip, header)
    cols, time_txt, line_of = got
    if not len(cols["time"]):
        raise LogError(path, None, "no data rows")
    ns = _exact_ns(time_txt)
    t = (ns - np.int64(t0)) / 1e9 if ns is not None else _relative_seconds(cols["time"], t0)
    _check_time_column(path, t, line_of)
    return _from_columns(path, cols, t, t0, tb, md)


def _read_body_arrow(path, n_skip, header):
    """Fast path (pyarrow's CSV reader): ({column: float64}, time strings, line-number function) or
    None when pyarrow is missing or the file does not parse cleanly (the text path then names the line)."""
    try:
        import pyarrow as pa
        import pyarrow.csv as pacsv
    except ImportError:
        return None
    types = {h: (pa.string() if h == "time" else pa.float64()) for h in header}
    try:
        tbl = pacsv.read_csv(path, pacsv.ReadOptions(skip_rows=n_skip),
                             pacsv.ParseOptions(delimiter=","),
                             pacsv.ConvertOptions(column_types=types, strings_can_be_null=False,
                                                  null_values=["", "nan", "NaN", "-nan", "NAN"]))
    except Exception:       # ArrowInvalid & co.: let the text path find and name the bad line
        return None
    if [c.strip() for c in tbl.column_names] != header:
        return None
    cols = {h: np.asarray(tbl.column(j).to_numpy(), dtype=np.float64) for j, h in enumerate(header) if h != "time"}
    import pyarrow.compute as pc

    tcol = tbl.column(header.index("time"))
    ns = _exact_ns_arrow(tcol)
    if ns is not None:
        cols["time"] = ns / 1e9
    else:
        try:
            cols["time"] = np.asarray(pc.cast(tcol, pa.float64()).to_numpy(), dtype=np.float64)
        except Exception:   # not a number: the text path names the line
            return None
    cols = {h: cols[h] for h in header}
    return cols, (ns if ns is not None else tcol.to_pylist()), lambda i: n_skip + 2 + i


def _exact_ns_arrow(col):
    """Integer ns of a pyarrow string column of decimals with 1..9 decimals (None otherwise)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    col = pc.utf8_trim_whitespace(col)
    if not pc.all(pc.match_substring_regex(col, r"^-?[0-9]+\.[0-9]{1,9}$")).as_py():
        return None
    parts = pc.split_pattern(col, ".")
    whole = pc.list_element(parts, 0)
    neg = np.asarray(pc.starts_with(whole, "-").to_numpy(zero_copy_only=False), dtype=bool)
    w = np.abs(np.asarray(pc.cast(whole, pa.int64()).to_numpy(), dtype=np.int64))
    frac = pc.utf8_rpad(pc.list_element(parts, 1), width=9, padding="0")
    fr = np.asarray(pc.cast(frac, pa.int64()).to_numpy(), dtype=np.int64)
    v = w * np.int64(NS) + fr
    return np.where(neg, -v, v)


def _read_body_text(path, n_skip, header):
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise LogError(path, None, f"cannot read: {e}") from None
    body = [(k + 1, ln) for k, ln in enumerate(lines) if k > n_skip and ln.strip()]
    from .csv_log import parse_numeric_rows

    data = parse_numeric_rows(path, body, header)
    cols = {h: data[:, j] for j, h in enumerate(header)}
    jt = header.index("time")
    return cols, [ln.split(",")[jt] for _k, ln in body], lambda i: body[i][0]


def _relative_seconds(time_s: np.ndarray, t0_ns: int) -> np.ndarray:
    sec0, frac0 = divmod(int(t0_ns), NS)
    return (np.asarray(time_s, float) - float(sec0)) - frac0 / 1e9


def read_export_parquet(path) -> Reference:
    path = Path(path)
    try:
        import pyarrow.parquet as pq
    except ImportError:
        raise LogError(path, None, "reading Parquet needs pyarrow (it comes with rerun-sdk)") from None
    ex = _export_module()
    try:
        table = pq.read_table(str(path))
    except Exception as e:      # pyarrow raises ArrowInvalid / OSError / ... on a damaged file
        raise LogError(path, None, f"cannot read Parquet: {str(e).splitlines()[0] if str(e) else type(e).__name__}") \
            from None
    md = None
    raw = (table.schema.metadata or {}).get(ex.PARQUET_META_KEY)
    if raw is not None:
        md = _header_json(path, raw.decode("utf-8", errors="replace"), "schema metadata")
    header = list(table.column_names)
    _validate_columns(path, header, "schema")
    if table.num_rows == 0:
        raise LogError(path, None, "no data rows")
    cols = {}
    for h in header:
        try:
            cols[h] = np.asarray(table.column(h).to_numpy(), dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise LogError(path, f"column {h}", f"not numeric: {e}") from None
    t0, tb = _times_from_header(path, md, "schema metadata")
    t = _relative_seconds(cols["time"], t0)
    _check_time_column(path, t, None)
    return _from_columns(path, cols, t, t0, tb, md)


def _check_time_column(path, t, line_of):
    def where(i):
        return f"line {line_of(i)}" if line_of else f"row {i + 1}"

    bad = ~np.isfinite(t)
    if bad.any():
        raise LogError(path, where(int(np.flatnonzero(bad)[0])), "column time: must be a finite number")
    back = np.flatnonzero(np.diff(t) < 0)
    if len(back):
        raise LogError(path, where(int(back[0]) + 1), "column time: time goes backwards")


def _from_columns(path, cols, t, t0, tb, md) -> Reference:
    ex = _export_module()
    g = ex.groups()

    def grp(name, scale=1.0):
        names = g[name]
        if not all(n in cols for n in names):
            return None
        return np.column_stack([cols[n] for n in names]) * scale

    quat = grp("quaternion")
    if quat is not None:
        nrm = np.linalg.norm(quat, axis=1)
        off = np.abs(nrm - 1.0) > 1e-6
        if off.any():
            with np.errstate(invalid="ignore", divide="ignore"):
                quat = np.where(off[:, None], quat / nrm[:, None], quat)
    else:
        from .. import rotation

        e = grp("euler", math.radians(1.0))
        quat = rotation.euler_to_quat(e[:, 0], e[:, 1], e[:, 2])
    name = (md or {}).get("estimator")
    ref = Reference(t=np.asarray(t, float), t0_ns=int(t0), time_base=tb, lat=np.radians(cols["lat"]),
                    lon=np.radians(cols["lon"]), h=np.asarray(cols["h"], float), vel=grp("velocity"), quat=quat,
                    sigma_pos=grp("sigma_position"), sigma_vel=grp("sigma_velocity"),
                    sigma_att=grp("sigma_euler", math.radians(1.0)), bias_accel=grp("bias_accel"),
                    bias_gyro=grp("bias_gyro", 1.0 / ex.DEGPH), sigma_bias_accel=grp("sigma_bias_accel"),
                    sigma_bias_gyro=grp("sigma_bias_gyro", 1.0 / ex.DEGPH), source=str(path),
                    kind=f"insgps export{f' ({name})' if name else ''}", meta=dict(md or {}))
    if md is None:
        ref.notes.append("no '# insgps export:' header: time read as relative seconds")
    return ref


# ------------------------------------------------------------------------------------------------
def _read_nav(path) -> Reference:
    try:
        from .kfgins import read_nav
    except ImportError:
        raise LogError(path, None, "KF-GINS .nav files need insgps_cli.io.kfgins (not in this build)") from None
    truth, t0, tb = read_nav(path)
    return _from_truth(path, truth, t0, tb, "KF-GINS .nav")


def _read_pos(path, quality) -> Reference:
    try:
        from .rtklib_pos import read_pos
    except ImportError:
        raise LogError(path, None, "RTKLIB .pos files need insgps_cli.io.rtklib_pos (not in this build)") from None
    gps, t0, tb, q = read_pos(path, quality=quality)
    ref = _from_gps(path, gps, t0, tb, "RTKLIB .pos")
    if q is not None and len(np.atleast_1d(q)) == len(ref.t):
        ref.meta["quality"] = np.asarray(q)
    if quality:
        ref.notes.append(f"solutions of quality {','.join(map(str, quality))} only")
    return ref


def _read_log(path, format, opts) -> Reference:
    from . import read_log

    log = read_log(path, format=format, **opts)
    fmt = log.meta.get("format") or format or _sniffed_reader(path)
    if log.truth is not None and len(log.truth.t):
        ref = _from_truth(path, log.truth, log.t0_ns, log.time_base, f"truth of the {fmt} log")
        w = log.meta.get("warnings") if isinstance(log.meta, dict) else None
        ref.notes.extend(str(x) for x in (w if isinstance(w, (list, tuple)) else [w] if w else []))
        return _unit_quaternions(ref)
    raise LogError(path, None, f"the {fmt} log has no truth channel to score against")


def _unit_quaternions(ref: Reference) -> Reference:
    """Zero or non-finite attitude quaternions made NaN (their rows are then dropped with a note),
    others normalised (noted when they were not unit)."""
    q = ref.quat
    if q is None:
        return ref
    q = np.array(q, float)
    n = np.linalg.norm(q, axis=1)
    zero = ~(n > 1e-6)
    if zero.any():
        q[zero] = np.nan
        ref.notes.append(f"{int(zero.sum())} of {len(q)} rows with a zero or non-finite attitude quaternion "
                         "(no attitude): left out")
    off = ~zero & (np.abs(n - 1) > 1e-3)
    if off.any():
        ref.notes.append(f"{int(off.sum())} of {len(q)} attitude quaternions not unit (norm {float(np.median(n[off])):.4g}): "
                         "normalised")
    q[~zero] /= n[~zero, None]
    ref.quat = q
    return ref


def _read_mapped(path, mapping, gps_quality) -> Reference:
    """A generic CSV through a column mapping: its [truth] (velocity/attitude absent when the mapping
    has no such columns), else its [gps] positions (with their sigmas and velocity)."""
    from .mapped import read_reference_streams

    truth, gps, t0, tb, meta = read_reference_streams(path, mapping, gps_quality=gps_quality)
    if truth is not None and len(truth.t):
        has = meta.get("truth_has", {})
        ref = _from_truth(path, truth, t0, tb, "truth of the mapped log")
        for k, what, name in (("vel", "velocity", "velocity"), ("quat", "attitude", "attitude")):
            if not has.get(name, True):
                setattr(ref, k, None)
                ref.notes.append(f"the mapping's [truth] has no {what} columns")
    elif gps is not None and len(gps.t):
        ref = _from_gps(path, gps, t0, tb, "GNSS positions of the mapped file")
        if gps.vel is not None and not np.isfinite(gps.vel).any():
            ref.vel = None
    else:
        raise LogError(path, None, f"the mapping {mapping} has no [truth] or [gps] rows to score against")
    ref.notes.extend(w for w in meta.get("warnings", ()) if "the truth has no" not in w)
    ref.meta = dict(meta)
    return ref


def _sniffed_reader(path) -> str:
    from . import readers

    for r in readers():
        try:
            if r.sniff(Path(path)):
                return r.name
        except (OSError, ValueError, TypeError):
            pass
    return "input"


def _from_truth(path, truth, t0, tb, kind) -> Reference:
    return Reference(t=np.asarray(truth.t, float), t0_ns=int(t0), time_base=tb, lat=np.asarray(truth.lat, float),
                     lon=np.asarray(truth.lon, float), h=np.asarray(truth.h, float),
                     vel=None if truth.vel is None else np.asarray(truth.vel, float),
                     quat=None if truth.quat is None else np.asarray(truth.quat, float),
                     bias_accel=truth.bias_accel, bias_gyro=truth.bias_gyro, source=str(path), kind=kind)


def _from_gps(path, gps, t0, tb, kind) -> Reference:
    sig = None
    if gps.pos_cov is not None:
        sig = np.sqrt(np.maximum(np.diagonal(np.asarray(gps.pos_cov, float), axis1=1, axis2=2), 0.0))
    sv = None
    if gps.vel_cov is not None:
        sv = np.sqrt(np.maximum(np.diagonal(np.asarray(gps.vel_cov, float), axis1=1, axis2=2), 0.0))
    return Reference(t=np.asarray(gps.t, float), t0_ns=int(t0), time_base=tb, lat=np.asarray(gps.lat, float),
                     lon=np.asarray(gps.lon, float), h=np.asarray(gps.h, float),
                     vel=None if gps.vel is None else np.asarray(gps.vel, float), sigma_pos=sig, sigma_vel=sv,
                     source=str(path), kind=kind)


# ------------------------------------------------------------------------------------------------
def check_time(ref: Reference) -> Reference:
    """Finite, non-decreasing times (LogError otherwise); exact duplicate epochs dropped (noted)."""
    if not len(ref.t):
        raise LogError(ref.source, None, "no epochs")
    t = ref.t
    if not np.isfinite(t).all():
        raise LogError(ref.source, f"row {int(np.flatnonzero(~np.isfinite(t))[0]) + 1}", "time is not finite")
    d = np.diff(t)
    if (d < 0).any():
        raise LogError(ref.source, f"row {int(np.flatnonzero(d < 0)[0]) + 2}", "time goes backwards")
    dup = np.concatenate([[False], d == 0])
    if dup.any():
        ref = ref.subset(~dup)
        ref.notes.append(f"{int(dup.sum())} rows with a repeated epoch dropped (first kept)")
    return ref


def drop_nonfinite(ref: Reference, label: str, strict: bool = True) -> Reference:
    """Rows with a non-finite position (and, with ``strict``, velocity or attitude) dropped, with a
    note saying how many; a velocity or attitude group that is non-finite everywhere is treated as
    absent. Raises LogError when no row is left."""
    n = len(ref.t)
    ref = replace(ref, notes=list(ref.notes))
    for k in ("vel", "quat"):
        v = getattr(ref, k)
        if v is not None and not np.isfinite(v).any():
            setattr(ref, k, None)
            ref.notes.append(f"{'velocity' if k == 'vel' else 'attitude'} is missing (non-finite) in every row: "
                             "not scored")
    bad = ~(np.isfinite(ref.lat) & np.isfinite(ref.lon) & np.isfinite(ref.h))
    what = ["position"]
    if strict:
        for k, w in (("vel", "velocity"), ("quat", "attitude")):
            v = getattr(ref, k)
            if v is not None:
                b = ~np.isfinite(v).all(axis=1)
                if b.any():
                    what.append(w)
                bad |= b
    if bad.all():
        raise LogError(ref.source, None, f"{label}: no row with a finite {'/'.join(what)} (all {n} rows have NaN)")
    if bad.any():
        ref = ref.subset(~bad)
        ref.notes.append(f"{int(bad.sum())} of {n} rows with NaN ({'/'.join(what)}) dropped")
    return ref
