"""RTKLIB solution files (``.pos``): the ``%`` header, the fixes, their std devs and velocity.

Specification: formats/rtklib_pos.md. Summary of what RTKLIB (``solution.c``, ``outsolheads`` /
``outpos`` / ``outecef``) writes and how it is read here:

* time: ``yyyy/mm/dd hh:mm:ss.sss`` or ``week tow``, on the scale the header names (GPST, UTC, or
  JST = UTC + 9 h). GPST gives time base "gps", UTC and JST give "unix" (JST shifted to UTC).
* position: lat/lon in degrees (``latitude(deg)``) or as ``ddd mm ss.sss`` (``latitude(d'")``),
  ellipsoidal height; or ECEF ``x-ecef(m)``; an ENU baseline (``e-baseline(m)``) cannot be used
  without the base position and is refused.
* ``Q`` (1 fix, 2 float, 3 sbas, 4 dgps, 5 single, 6 ppp) and ``ns``; rows whose Q is not
  accepted (default 1, 2) are dropped and counted.
* std devs ``sdn sde sdu sdne sdeu sdun`` (or ``sdx sdy sdz sdxy sdyz sdzx``): the off-diagonal
  entries are written as sign(c)·sqrt(|c|), so c = sign(s)·s²; ENU is turned into NED
  (and ECEF rotated into NED at the fix).
* velocity ``vn ve vu`` (North-East-**Up**, m/s) or ECEF ``vx vy vz`` with the same std-dev columns,
  when RTKLIB's "output velocity" option was on.

A ``.pos`` file has no IMU data: it is read through a column mapping (formats/mapping.md,
``[gps] format = "rtklib-pos"``) or by ``insgps score`` through :func:`read_pos`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import LogError, UsageError
from ..log import Gps
from ..timebase import GPS_EPOCH_UNIX_S, NS, WEEK_S
from . import text_common as tc

DEFAULT_QUALITY = (1, 2)
Q_NAMES = {1: "fix", 2: "float", 3: "sbas", 4: "dgps", 5: "single", 6: "ppp"}
NO_IMU = "an RTKLIB .pos holds no IMU data; use a mapping that combines it with an IMU file (formats/mapping.md)"

# header labels of the value columns -> canonical names
_LLH_DEG = ["lat", "lon", "h", "Q", "ns", "sdn", "sde", "sdu", "sdne", "sdeu", "sdun", "age", "ratio",
            "vn", "ve", "vu", "sdvn", "sdve", "sdvu", "sdvne", "sdveu", "sdvun"]
_XYZ = ["x", "y", "z", "Q", "ns", "sdx", "sdy", "sdz", "sdxy", "sdyz", "sdzx", "age", "ratio",
        "vx", "vy", "vz", "sdvx", "sdvy", "sdvz", "sdvxy", "sdvyz", "sdvzx"]
_ALIASES = {"latitude": "lat", "longitude": "lon", "height": "h", "x-ecef": "x", "y-ecef": "y", "z-ecef": "z",
            "vn": "vn", "ve": "ve", "vu": "vu", "vx": "vx", "vy": "vy", "vz": "vz"}


@dataclass
class PosFile:
    """Everything :func:`parse_pos` found (for the readers' metadata)."""

    gps: Gps
    t0_ns: int
    time_base: str
    q: np.ndarray
    time_system: str = "GPST"
    position_form: str = "llh"
    conversions: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    rows: int = 0
    q_counts: dict = field(default_factory=dict)
    has_velocity: bool = False


def _quality(quality, path) -> tuple[int, ...]:
    if quality is None:
        return DEFAULT_QUALITY
    if isinstance(quality, (int, np.integer)):
        quality = (int(quality),)
    try:
        q = tuple(int(x) for x in quality)
    except (TypeError, ValueError):
        raise UsageError(f"GPS quality for {path} must be a list of integers, not {quality!r}") from None
    if not q:
        raise UsageError(f"GPS quality for {path}: the list of accepted Q values is empty")
    return q


def _header(comments: list[tuple[int, str]], path):
    """(time system, position form, value column names or None, height note) from the % lines."""
    times, form, names, notes = None, None, None, []
    for lineno, ln in comments:
        body = ln.lstrip("%").strip()
        if times is None:
            if "GPST" in body:
                times = "GPST"
            elif "UTC" in body:
                times = "UTC"
            elif "JST" in body:
                times = "JST"
        if "e-baseline(m)" in body or "e-baseline" in body and "n-baseline" in body:
            raise LogError(path, f"line {lineno}", "an ENU baseline solution (e-baseline/n-baseline/u-baseline) "
                           "cannot be used without the base position: output lat/lon/height or x/y/z-ecef in RTKLIB")
        label = None
        if "x-ecef(m)" in body:
            label, form = "x-ecef(m)", "xyz"
        elif "latitude(d'\")" in body or "latitude(d'" in body:
            label, form = "latitude(d'", "dms"
        elif "latitude(deg)" in body:
            label, form = "latitude(deg)", "llh"
        if label is not None:
            rest = body[body.index(label):]
            toks = rest.split()
            if len(toks) < 4 and "," in rest:
                toks = [x for x in rest.replace(",", " ").split()]
            names = []
            for tok in toks:
                base = re.sub(r"\(.*$", "", tok).strip().lower()
                names.append(_ALIASES.get(base, base if base not in ("q",) else "Q"))
            if form == "dms":
                # RTKLIB labels the third off-diagonal "sdue(m)" in this form; it holds N-U
                names = ["sdun" if (n == "sdue" and i > 0 and names[i - 1] == "sdeu") else n for i, n in enumerate(names)]
        if "geodetic" in body and "height" in body:
            notes.append("height is geodetic (above the geoid), not ellipsoidal: an offset of the geoid undulation "
                         "remains (tens of metres); output ellipsoidal height in RTKLIB")
        if "Tokyo" in body:
            notes.append("datum Tokyo, not WGS84: positions are offset by hundreds of metres")
    return times, form, names, notes


def _dec_ns(s: str) -> int:
    """Exact ns of a non-negative decimal number of seconds '123.456789' (ValueError otherwise)."""
    whole, _, frac = s.partition(".")
    if not whole.isdigit() or not (frac == "" or frac.isdigit()) or len(whole) > 12:
        raise ValueError(s)
    ns = int(whole) * NS + (int((frac + "000000000")[:9]) if frac else 0)
    if len(frac) > 9 and frac[9] >= "5":
        ns += 1
    return ns


def _parse_clock(s: str, lineno: int, path) -> int:
    """'hh:mm:ss.sss' -> ns of day (exact)."""
    try:
        hh, mm, ss = s.split(":")
        if not (hh.isdigit() and mm.isdigit()):
            raise ValueError
        h, m, sec_ns = int(hh), int(mm), _dec_ns(ss)
    except ValueError:
        raise LogError(path, f"line {lineno}", f"bad time of day {s!r} (expected hh:mm:ss.sss)") from None
    if not (0 <= h < 24 and 0 <= m < 60 and 0 <= sec_ns < 61 * NS):
        raise LogError(path, f"line {lineno}", f"time of day {s!r} out of range")
    return (h * 60 + m) * 60 * NS + sec_ns


_DAY_CACHE: dict = {}


def _parse_date(s: str, lineno: int, path) -> int:
    """'yyyy/mm/dd' -> ns of 00:00 counted from 1970-01-01 on the same scale (no leap seconds)."""
    v = _DAY_CACHE.get(s)
    if v is not None:
        return v
    import datetime as dt

    try:
        y, mo, d = (int(x) for x in s.split("/"))
        if y < 100:
            y += 2000 if y < 80 else 1900
        days = (dt.date(y, mo, d) - dt.date(1970, 1, 1)).days
    except (ValueError, OverflowError):
        raise LogError(path, f"line {lineno}", f"bad date {s!r} (expected yyyy/mm/dd)") from None
    v = days * 86400 * NS
    if len(_DAY_CACHE) < 10000:
        _DAY_CACHE[s] = v
    return v


def _dms(deg_tok: str, m: float, s: float) -> float:
    d = float(deg_tok)
    sign = -1.0 if deg_tok.strip().startswith("-") else 1.0      # '-0 30 00.0' keeps its sign
    return sign * (abs(d) + m / 60.0 + s / 3600.0)


#: solution lines whose fields are converted to numbers at once (parse_pos)
POS_BLOCK = 8192


def parse_pos(path, quality=None) -> PosFile:
    """Read an RTKLIB .pos file (see module docstring)."""
    path = Path(path)
    accepted = _quality(quality, path)
    lines = tc.read_lines(path)
    comments = [(n, ln) for n, ln in lines if ln.lstrip().startswith("%")]
    body = [(n, ln) for n, ln in lines if ln.strip() and not ln.lstrip().startswith("%")]
    times, form, names, notes = _header(comments, path)
    conversions, warnings = [], []
    if not body:
        raise LogError(path, None, "no solution lines (an empty or header-only RTKLIB .pos file)")
    if times is None:
        times = "GPST"
        warnings.append(f"{path.name}: no RTKLIB time-system header line; assuming GPST")
    if form is None:
        form = "llh"
        if comments:
            warnings.append(f"{path.name}: no RTKLIB column header (latitude(deg)/x-ecef(m)); assuming lat/lon/height "
                            "in degrees in RTKLIB's default column order")
    for n_ in notes:
        warnings.append(f"{path.name}: {n_}")

    # separator: RTKLIB may write another single-character separator; the date/time keeps a space
    sample = body[0][1]
    sep = None
    for cand in (",", ";", "\t"):
        if cand in sample:
            sep = cand
            break

    def fields(ln):
        return (ln.replace(sep, " ") if sep else ln).split()

    toks0 = fields(sample)
    date_form = "/" in toks0[0]
    if names is None:
        base = _XYZ if form == "xyz" else _LLH_DEG
        n_vals = len(toks0) - 2
        if form == "dms":
            n_vals -= 4
        names = base[:max(n_vals, 0)]
        if n_vals > len(base):
            raise LogError(path, f"line {body[0][0]}", f"{len(toks0)} fields: more than RTKLIB writes")
    # value names -> field positions (after the 2 time fields; dms lat/lon take 3 fields each)
    pos_of, k = {}, 2
    for nm in names:
        pos_of[nm] = k
        k += 3 if (form == "dms" and nm in ("lat", "lon")) else 1
    n_fields = k
    need = ("x", "y", "z", "Q") if form == "xyz" else ("lat", "lon", "h", "Q")
    for nm in need:
        if nm not in pos_of:
            raise LogError(path, "header", f"column {nm} missing from the RTKLIB header")

    n = len(body)
    ns = np.empty(n, dtype=np.int64)
    lines_no = np.empty(n, dtype=np.int64)
    # the value fields as float64 columns, converted POS_BLOCK lines at a time (numpy's string cast of
    # each block, as of the whole column: the same floats); the first bad field of each column is
    # kept to be reported when the column is asked for. A table of every field's text (the whole
    # file as str objects and a str array) took ~20x the fixes' size at its peak (10 h at 4 Hz:
    # 590 MB for 29 MB of fixes; notes/readers.md)
    values: dict[int, list] = {j: [] for j in range(2, n_fields)}
    bad_field: dict[int, tuple[int, str]] = {}
    texts: list[list[str]] | None = [] if form == "dms" else None
    cur: list[list[str]] = []

    def flush(r0):
        blk = np.array(cur, dtype=str)
        for j, out in values.items():
            if j in bad_field:
                continue
            try:
                out.append(blk[:, j].astype(np.float64))
                continue
            except ValueError:
                pass
            for r, f in enumerate(cur):       # find the bad line
                try:
                    if "_" in f[j]:
                        raise ValueError
                    float(f[j])
                except ValueError:
                    bad_field[j] = (int(lines_no[r0 + r]), f[j])
                    break
            else:
                out.append(blk[:, j].astype(np.float64))
        if texts is not None:
            texts.extend(cur)
        cur.clear()

    gps_epoch_ns = GPS_EPOCH_UNIX_S * NS
    for r, (lineno, ln) in enumerate(body):
        f = fields(ln)
        if len(f) != n_fields:
            raise LogError(path, f"line {lineno}", f"expected {n_fields} fields as in the header, found {len(f)}")
        if date_form:
            if "/" not in f[0]:
                raise LogError(path, f"line {lineno}", f"bad date {f[0]!r} (expected yyyy/mm/dd)")
            cnt = _parse_date(f[0], lineno, path) + _parse_clock(f[1], lineno, path)   # 1970-based count
            if times == "GPST":
                t_ns = cnt - gps_epoch_ns
            elif times == "UTC":
                t_ns = cnt
            else:
                t_ns = cnt - 9 * 3600 * NS
        else:
            try:
                if not f[0].isdigit():
                    raise ValueError
                week = int(f[0])
                tow_ns = _dec_ns(f[1])
            except ValueError:
                raise LogError(path, f"line {lineno}", f"bad time {f[0][:20]!r} {f[1][:20]!r} (expected GPS week and "
                               "seconds of week)") from None
            if not (week <= 9999 and tow_ns <= WEEK_S * NS):
                raise LogError(path, f"line {lineno}", f"week {f[0]} / seconds of week {f[1]} out of range")
            cnt = week * WEEK_S * NS + tow_ns
            if times == "GPST":
                t_ns = cnt
            elif times == "UTC":
                t_ns = cnt + gps_epoch_ns
            else:
                t_ns = cnt + gps_epoch_ns - 9 * 3600 * NS
        if not -(1 << 62) < t_ns < (1 << 62):
            raise LogError(path, f"line {lineno}", "time out of range")
        ns[r] = t_ns
        lines_no[r] = lineno
        cur.append(f)
        if len(cur) == POS_BLOCK:
            flush(r + 1 - POS_BLOCK)
    if cur:
        flush(n - len(cur))

    def col(nm):
        if nm not in pos_of:
            return None
        j = pos_of[nm]
        if j in bad_field:
            lineno, text = bad_field[j]
            raise LogError(path, f"line {lineno}", f"column {nm}: {text[:40]!r} is not a number")
        return np.concatenate(values[j]) if len(values[j]) > 1 else values[j][0]

    qv = col("Q")
    if not np.all(np.isfinite(qv)) or np.any(qv != np.round(qv)) or np.any(qv < 0) or np.any(qv > 255):
        r = int(np.flatnonzero(~np.isfinite(qv) | (qv != np.round(qv)) | (qv < 0) | (qv > 255))[0])
        raise LogError(path, f"line {int(lines_no[r])}",
                       f"column Q: {fields(body[r][1])[pos_of['Q']]!r} is not a quality flag 0..255")
    q = qv.astype(np.int64)
    uq, cnt_q = np.unique(q, return_counts=True)
    q_counts = {int(a): int(b) for a, b in zip(uq, cnt_q)}
    keep = np.isin(q, np.asarray(accepted, dtype=np.int64))
    if not keep.any():
        found = ", ".join(f"Q={a} ({Q_NAMES.get(a, '?')}): {b}" for a, b in q_counts.items())
        raise LogError(path, None, f"no fixes with Q in {{{', '.join(map(str, accepted))}}} (found {found})")
    if (~keep).any():
        dropped = {a: b for a, b in q_counts.items() if a not in accepted}
        warnings.append(f"{path.name}: {int((~keep).sum())} fixes dropped, their Q is not in "
                        f"{{{', '.join(map(str, accepted))}}} ("
                        + ", ".join(f"Q={a} {Q_NAMES.get(a, '?')}: {b}" for a, b in dropped.items()) + ")")

    # position
    if form == "xyz":
        from ..earth import ecef_to_geodetic

        xyz = np.column_stack([col("x"), col("y"), col("z")])
        bad = ~np.all(np.isfinite(xyz), axis=1) | (np.linalg.norm(xyz, axis=1) < 6.0e6) | (np.linalg.norm(xyz, axis=1) > 5.0e7)
        if bad.any():
            r = int(np.flatnonzero(bad)[0])
            raise LogError(path, f"line {int(lines_no[r])}", "x/y/z-ecef is not a position near the Earth")
        lat, lon, h = ecef_to_geodetic(xyz)
        conversions.append("RTKLIB .pos: x/y/z-ecef -> geodetic lat/lon/h (WGS-84)")
    else:
        if form == "dms":
            jl, jo = pos_of["lat"], pos_of["lon"]
            lat_d = np.empty(n)
            lon_d = np.empty(n)
            for r, f in enumerate(texts):
                try:
                    lat_d[r] = _dms(f[jl], float(f[jl + 1]), float(f[jl + 2]))
                    lon_d[r] = _dms(f[jo], float(f[jo + 1]), float(f[jo + 2]))
                except ValueError:
                    raise LogError(path, f"line {int(lines_no[r])}", "latitude/longitude is not 'ddd mm ss.sss'") from None
            conversions.append("RTKLIB .pos: lat/lon ddd mm ss.sss -> rad")
        else:
            lat_d, lon_d = col("lat"), col("lon")
            conversions.append("RTKLIB .pos: lat/lon deg -> rad")
        h = col("h")
        bad = ~(np.isfinite(lat_d) & np.isfinite(lon_d) & np.isfinite(h)) | (np.abs(lat_d) > 90) | (np.abs(lon_d) > 360)
        if bad.any():
            r = int(np.flatnonzero(bad)[0])
            raise LogError(path, f"line {int(lines_no[r])}", "latitude/longitude/height out of range or not finite")
        lat, lon = np.radians(lat_d), np.radians(lon_d)

    # covariance
    pos_cov = vel_cov = vel = None
    zero_cov = 0
    if form == "xyz":
        if all(c in pos_of for c in ("sdx", "sdy", "sdz")):
            sd = [col(c) for c in ("sdx", "sdy", "sdz")]
            off = [signed_or_zero(col(c), n) for c in ("sdxy", "sdyz", "sdzx")]
            cov_e = tc.sym_from_6(sd[0] ** 2, sd[1] ** 2, sd[2] ** 2, *off)
            pos_cov = tc.ecef_cov_to_ned(cov_e, lat, lon)
            zero = (sd[0] == 0) & (sd[1] == 0) & (sd[2] == 0)
            conversions.append("RTKLIB .pos: ECEF std devs (signed-sqrt off-diagonals) -> NED covariance")
        if all(c in pos_of for c in ("vx", "vy", "vz")):
            v_e = np.column_stack([col("vx"), col("vy"), col("vz")])
            vel = tc.ecef_vec_to_ned(v_e, lat, lon)
            conversions.append("RTKLIB .pos: ECEF velocity -> NED")
            if all(c in pos_of for c in ("sdvx", "sdvy", "sdvz")):
                sd = [col(c) for c in ("sdvx", "sdvy", "sdvz")]
                off = [signed_or_zero(col(c), n) for c in ("sdvxy", "sdvyz", "sdvzx")]
                vel_cov = tc.ecef_cov_to_ned(tc.sym_from_6(sd[0] ** 2, sd[1] ** 2, sd[2] ** 2, *off), lat, lon)
    else:
        if all(c in pos_of for c in ("sdn", "sde", "sdu")):
            sdn, sde, sdu = col("sdn"), col("sde"), col("sdu")
            pos_cov = tc.enu_sd_to_ned_cov(sdn, sde, sdu, col("sdne"), col("sdeu"), col("sdun"))
            zero = (sdn == 0) & (sde == 0) & (sdu == 0)
            conversions.append("RTKLIB .pos: ENU std devs (signed-sqrt off-diagonals) -> NED covariance")
        if all(c in pos_of for c in ("vn", "ve", "vu")):
            vel = np.column_stack([col("vn"), col("ve"), -col("vu")])
            conversions.append("RTKLIB .pos: velocity N-E-Up -> NED (vD = -vU)")
            if all(c in pos_of for c in ("sdvn", "sdve", "sdvu")):
                vel_cov = tc.enu_sd_to_ned_cov(col("sdvn"), col("sdve"), col("sdvu"), col("sdvne"), col("sdveu"),
                                               col("sdvun"))
    if pos_cov is not None:
        bad = ~np.all(np.isfinite(pos_cov.reshape(n, 9)), axis=1) | zero
        zero_cov = int((bad & keep).sum())
        pos_cov[bad] = np.nan
        if zero_cov:
            warnings.append(f"{path.name}: {zero_cov} fixes with zero or missing std devs: the configured "
                            "[gps] sigma_pos is used for them")
    if vel_cov is not None:
        vbad = ~np.all(np.isfinite(vel_cov.reshape(n, 9)), axis=1) | np.all(vel_cov.reshape(n, 9) == 0, axis=1)
        vel_cov[vbad] = np.nan
    if vel is not None:
        vel[~np.all(np.isfinite(vel), axis=1)] = np.nan

    # time order
    ns_k = ns[keep]
    t0 = int(ns_k[0])
    t = (ns_k - t0) / 1e9
    order_keep, w = tc.check_time(path, t, lines_no[keep], "fix")
    warnings += w
    idx = np.flatnonzero(keep)[order_keep]
    t = t[order_keep]

    def pick(a):
        return None if a is None else a[idx]

    gps = Gps(t=t, lat=lat[idx], lon=lon[idx], h=h[idx], pos_cov=pick(pos_cov), vel=pick(vel), vel_cov=pick(vel_cov))
    base = "gps" if times == "GPST" else "unix"
    if times == "JST":
        conversions.append("RTKLIB .pos: JST -> UTC (-9 h)")
    conversions.append(f"RTKLIB .pos: {times} time -> {base} time base")
    return PosFile(gps=gps, t0_ns=t0, time_base=base, q=q[idx], time_system=times, position_form=form,
                   conversions=conversions, warnings=warnings, rows=n, q_counts=q_counts, has_velocity=vel is not None)


def signed_or_zero(s, n):
    return np.zeros(n) if s is None else tc.signed_square(s)


def read_pos(path, quality=None) -> tuple[Gps, int, str, np.ndarray]:
    """(Gps, t0_ns, time_base, Q per kept fix) of an RTKLIB .pos file; ``quality`` = accepted Q values
    (default 1, 2). Used by ``insgps score`` and by the mapped reader."""
    p = parse_pos(path, quality)
    return p.gps, p.t0_ns, p.time_base, p.q


def stream_meta(p: PosFile, path, t_shift: float = 0.0) -> dict:
    q = ", ".join(f"Q={a} {Q_NAMES.get(a, '?')}: {b}" for a, b in p.q_counts.items())
    return tc.stream_entry(Path(path).name, "rtklib-pos", len(p.gps.t), "gps",
                           frame=("ECEF -> NED" if p.position_form == "xyz" else "ENU (N-E-Up) -> NED"),
                           units="deg, m, m/s" if p.position_form != "xyz" else "m (ECEF), m/s",
                           t=p.gps.t + t_shift, note=f"{p.time_system}; {p.rows} rows ({q}); "
                           f"{'with' if p.has_velocity else 'no'} velocity")


def sniff(path: Path) -> bool:
    """A text file whose '%' header names an RTKLIB solution, or a .pos file whose first line is one."""
    if path.is_dir():
        return False
    try:
        head = tc.read_lines(path, max_bytes=8192)
    except LogError:
        return False
    for _n, ln in head[:120]:
        s = ln.strip()
        if not s:
            continue
        if s.startswith("%"):
            if ("latitude(" in s or "x-ecef(m)" in s or "e-baseline(m)" in s) and any(x in s for x in ("GPST", "UTC", "JST")):
                return True
            if "RTKPOST" in s or "RTKLIB" in s or "rtkpos" in s.lower():
                return True
            continue
        f = s.split()
        return (path.suffix.lower() == ".pos" and len(f) >= 7 and re.fullmatch(r"\d{2,4}/\d{1,2}/\d{1,2}", f[0]) is not None
                and ":" in f[1])
    return False


def read(path, gps_quality=None, **_ignored):
    """The registered reader: a .pos alone cannot be replayed (no IMU)."""
    raise LogError(path, None, NO_IMU)
