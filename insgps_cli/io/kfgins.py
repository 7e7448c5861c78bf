"""KF-GINS / i2Nav text data (formats/kfgins.md).

* IMU file, 7 columns: ``sow  dθx dθy dθz [rad]  dvx dvy dvz [m/s]``, body FRD, increments over
  (t[k-1], t[k]] (an 8th odometer column is ignored); or the binary ``.bin`` form of
  awesome-gins-datasets (7 little-endian float64 per record).
* GNSS file, 7 columns ``sow lat lon [deg] h [m] σN σE σD [m]``, or 13 columns with
  ``vN vE vD [m/s] σvN σvE σvD [m/s]`` after the position sigmas (KF-GINS-Matlab's GNSS-POSVEL).
* truth / result ``.nav``, 11 columns ``week sow lat lon [deg] h [m] vN vE vD [m/s] roll pitch yaw
  [deg]`` (ZYX Euler angles of body FRD in NED). KF-GINS writes week 0 in its own results: the
  week is then unknown.

A dataset is a folder holding an IMU file and a GNSS file (and optionally a truth ``.nav``); the
files are recognised by their content (column count, sample interval, value ranges), not by name.
LOG may also be a KF-GINS configuration YAML (``imupath``, ``gnsspath``, ``antlever``,
``starttime``/``endtime``): its few top-level ``key: value`` lines are read without a YAML library.
Times are GPS seconds of week: the Log's time base is "gps_sow".
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import LogError
from ..log import Gps, Imu, Log, Truth
from ..rotation import euler_to_quat
from ..timebase import NS, WEEK_S, convert_t0
from . import text_common as tc

_SUFFIXES = {".txt", ".pos", ".nav", ".bin", ".dat", ".imu", ".gnss", ".gps", ""}
_OUTPUT_PREFIX = ("kf_gins_", "navresult", "imuerr", "navstd")


def _rows(path, lines=None):
    lines = tc.read_lines(path) if lines is None else lines
    rows = [(n, ln) for n, ln in lines if ln.strip() and not ln.lstrip().startswith(("#", "%", "//"))]
    delim = "," if rows and "," in rows[0][1] else None
    return rows, delim


def _table(path, ncols_allowed: tuple[int, ...], what: str, use: int | None = None):
    """Numeric table of a whitespace/comma text file: (data (n, use), line numbers, ncols)."""
    block = tc.numeric_block(path)       # the whole file in one vectorised parse, when it is plain numbers
    if block is not None and block[0].shape[1] in ncols_allowed:
        data, lines = block
        ncols = data.shape[1]
        data = data[:, :ncols if use is None else use]
        bad = ~np.isfinite(data).all(axis=1)
        if not bad.any():
            return data, lines, ncols
    rows, delim = _rows(path)
    if not rows:
        raise LogError(path, None, f"no data lines in this {what} file")
    ncols = len(tc.split_fields(rows[0][1], delim))
    if ncols not in ncols_allowed:
        raise LogError(path, f"line {rows[0][0]}", f"{ncols} columns; a KF-GINS {what} file has "
                       f"{' or '.join(map(str, ncols_allowed))}")
    use = ncols if use is None else use
    for lineno, ln in rows:            # every line must have the same number of columns
        if len(tc.split_fields(ln, delim)) != ncols:
            raise LogError(path, f"line {lineno}", f"expected {ncols} columns as on line {rows[0][0]}, "
                           f"found {len(tc.split_fields(ln, delim))}")
    data, lines, _d, _r = tc.parse_numeric(path, rows, delim, list(range(use)), [f"{i + 1}" for i in range(use)])
    bad = ~np.all(np.isfinite(data), axis=1)
    if bad.any():
        raise LogError(path, f"line {int(lines[int(np.flatnonzero(bad)[0])])}", "empty or non-finite value")
    return data, lines, ncols


def _clock_hint(v: float) -> str:
    """What clock a time outside a GPS week may be on."""
    for unit, k in (("ms", 1e3), ("us", 1e6), ("ns", 1e9)):
        if 0 <= v / k <= WEEK_S:
            return f"; in {unit}? (divided by {k:g} it would be {v / k:.10g} s of week: convert the column to seconds)"
    if 3e8 < v < 3e9:
        return "; Unix or full GPS seconds? (KF-GINS files hold seconds of the GPS week)"
    return ""


def _sow(path, sow, lines, what, rec="line"):
    bad = (sow < 0) | (sow > WEEK_S)
    if bad.any():
        raise LogError(path, f"{rec} {int(lines[int(np.flatnonzero(bad)[0])])}",
                       f"column 1: {float(sow[bad][0])!r} is not GPS seconds of week (0 .. 604800)"
                       + _clock_hint(float(sow[bad][0])))
    sow, wraps = tc.unwrap_week(sow)
    keep, warnings = tc.check_time(path, sow, lines, what, rec)
    if wraps:
        warnings.append(f"{Path(path).name}: seconds of week roll over {wraps} time(s); made continuous")
    return sow, keep, warnings


def read_imu_file(path):
    """(sow (N,), dtheta (N,3), dv (N,3), warnings) of a KF-GINS IMU text or .bin file."""
    path = Path(path)
    warnings = []
    if path.suffix.lower() == ".bin":
        try:
            raw = path.read_bytes()
        except OSError as e:
            raise LogError(path, None, f"cannot read: {e.strerror or e}") from None
        if len(raw) < 56 or len(raw) % 56:
            raise LogError(path, None, f"{len(raw)} bytes: not a whole number of 56-byte IMU records "
                           "(7 float64: sow, dtheta xyz, dv xyz)")
        data = np.frombuffer(raw, dtype="<f8").reshape(-1, 7).astype(float)
        lines = np.arange(len(data), dtype=np.int64)
        bad = ~np.all(np.isfinite(data), axis=1)
        if bad.any():
            raise LogError(path, f"record {int(np.flatnonzero(bad)[0])}", "non-finite value")
        rec = "record"
    else:
        data, lines, ncols = _table(path, (7, 8), "IMU", use=7)
        if ncols == 8:
            warnings.append(odometer_note(path))
        rec = "line"
    sow, keep, w = _sow(path, data[:, 0], lines, "IMU", rec)
    warnings += w
    sow, dth, dv, lines = sow[keep], data[keep, 1:4], data[keep, 4:7], lines[keep]
    dth, dv, w = _implausible(path, sow, dth, dv, lines, rec)
    return sow, dth, dv, warnings + w


#: an increment beyond this (rad, m/s: 10 m/s in one step is 200 g at 200 Hz) is no IMU's
PLAUSIBLE = 10.0
#: implausible lines repaired as corrupted samples at most: this many, and one per REPAIR_PER lines
MAX_REPAIRED, REPAIR_PER = 10, 1000


def _implausible(path, sow, dth, dv, lines, rec):
    """(dtheta, dv, warnings) with the values beyond :data:`PLAUSIBLE` repaired, when they are few
    (at most :data:`MAX_REPAIRED` lines, one per :data:`REPAIR_PER`) and each is an isolated
    spike of one or two lines on its axis (insgps_cli/spikes.py, the ``imu-spikes`` check's detector on
    the increments): replaced from its neighbours (the mean of the two; a pair: the line between its
    outer neighbours), which is the interval's integrated specific force
    / rotation to within the noise; dropping the line would lose its g dt and stretch the next
    line's interval over two steps). Else a LogError naming the line: many such lines are not a
    KF-GINS IMU file (increments in rad and m/s) or hold rates instead of increments."""
    big = np.abs(np.concatenate([dth, dv], axis=1)) > PLAUSIBLE
    rows = np.flatnonzero(big.any(axis=1))
    if not len(rows):
        return dth, dv, []
    allowed = max(1, min(MAX_REPAIRED, len(sow) // REPAIR_PER))
    what = "not a KF-GINS IMU file (increments in rad and m/s), or rates instead of increments"
    if len(rows) > allowed:
        raise LogError(path, f"{rec} {int(lines[rows[0]])}", f"increments larger than 10 rad or 10 m/s on "
                       f"{len(rows)} {rec}s of {len(sow)} (the first here; at most {allowed} are repaired as "
                       f"corrupted samples): {what}")
    from .. import spikes

    cols = {"dtheta": dth, "dv": dv}
    hr, hf, ha, hv = spikes.scan(cols, sow - sow[0]).repairs()
    found = {(int(r), spikes.FIELDS[f], int(a)): k for k, (r, f, a) in enumerate(zip(hr, hf, ha))}
    def column(j):          # column j of [dtheta | dv]: (name, unit, its values on that axis)
        name, unit = ("dtheta", "rad") if j < 3 else ("dv", "m/s")
        return name, unit, cols[name][:, j % 3]

    def neighbours(x, r):
        return " / ".join(f"{x[i]:.6g}" for i in (r - 1, r + 1) if 0 <= i < len(x))

    take = []
    for r, j in zip(*np.nonzero(big)):
        name, ax, x = column(j)
        k = found.get((int(r), name, int(j % 3)))
        if k is None:
            nb = neighbours(x, r)
            raise LogError(path, f"{rec} {int(lines[r])}", f"{name} {'xyz'[j % 3]} = {x[r]:.6g} {ax}, beyond "
                           f"10 {ax}, and not an isolated spike of one or two lines (neighbours {nb or 'none'}) that could "
                           f"be repaired: {what}")
        take.append(k)
    take = np.array(take)
    out = spikes.apply(cols, 0, hr[take], hf[take], ha[take], hv[take])
    r0, j0 = int(rows[0]), int(np.flatnonzero(big[rows[0]])[0])
    name, unit, x = column(j0)
    n = len(rows)
    pairs = bool((np.diff(rows) == 1).any())
    how = ("each replaced from its neighbours (two in a row: by the line between their outer neighbours)" if pairs
           else "replaced by the mean of its neighbours" if n == 1 else "each replaced by the mean of its neighbours")
    msg = (f"{Path(path).name}: {n} {rec}{'' if n == 1 else 's'} with an increment beyond 10 rad or 10 m/s, "
           f"{'an isolated spike' if n == 1 else 'isolated spikes of one or two lines'} ({len(take)} value"
           f"{'' if len(take) == 1 else 's'}; {'' if len(take) == 1 else 'first: '}{rec} {int(lines[r0])}, {name} "
           f"{'xyz'[j0 % 3]} = {x[r0]:.6g} {unit} against its neighbours {neighbours(x, r0)}): {how}")
    return out["dtheta"], out["dv"], [msg]


def odometer_note(path) -> str:
    return f"{Path(path).name}: 8th column (odometer) ignored"


def imu_from_increments(sow, dth, dv) -> Imu:
    dt = np.diff(sow)
    nominal = float(np.median(dt)) if len(dt) else 0.005
    dt = np.concatenate([[nominal], dt])
    return Imu(t=sow - sow[0], gyro=dth / dt[:, None], accel=dv / dt[:, None], sampling="average",
               dtheta=np.array(dth), dv=np.array(dv))


def read_gnss_file(path):
    """(sow, lat rad, lon rad, h, pos_cov NED, vel or None, vel_cov or None, warnings)."""
    path = Path(path)
    data, lines, ncols = _table(path, (7, 13), "GNSS")
    sow, keep, warnings = _sow(path, data[:, 0], lines, "GNSS")
    lat, lon, h = data[:, 1], data[:, 2], data[:, 3]
    bad = (np.abs(lat) > 90) | (np.abs(lon) > 360)
    if bad.any():
        raise LogError(path, f"line {int(lines[int(np.flatnonzero(bad)[0])])}",
                       "latitude/longitude out of range (columns 2, 3 must be degrees)")
    sig = data[:, 4:7]
    if (sig < 0).any():
        raise LogError(path, f"line {int(lines[int(np.flatnonzero((sig < 0).any(axis=1))[0])])}",
                       "negative position std dev in columns 5-7 (σN σE σD); a 13-column file must be "
                       "sow lat lon h σN σE σD vN vE vD σvN σvE σvD")
    cov = np.zeros((len(sow), 3, 3))
    for i in range(3):
        cov[:, i, i] = sig[:, i] ** 2
    cov[np.all(sig == 0, axis=1)] = np.nan
    vel = vcov = None
    if ncols == 13:
        vel = data[:, 7:10].copy()
        vs = data[:, 10:13]
        if (vs < 0).any():
            raise LogError(path, f"line {int(lines[int(np.flatnonzero((vs < 0).any(axis=1))[0])])}",
                           "negative velocity std dev in columns 11-13")
        vcov = np.zeros((len(sow), 3, 3))
        for i in range(3):
            vcov[:, i, i] = vs[:, i] ** 2
        vcov[np.all(vs == 0, axis=1)] = np.nan
    k = keep
    return (sow[k], np.radians(lat[k]), np.radians(lon[k]), h[k], cov[k], None if vel is None else vel[k],
            None if vcov is None else vcov[k], warnings)


def _nav_table(path):
    data, lines, ncols = _table(path, (11,), "truth/result .nav")
    week = data[:, 0]
    if np.any(week != np.round(week)) or np.any(week < 0) or np.any(week > 9999):
        r = int(np.flatnonzero((week != np.round(week)) | (week < 0) | (week > 9999))[0])
        raise LogError(path, f"line {int(lines[r])}", f"column 1: {week[r]!r} is not a GPS week")
    return data, lines


def read_nav(path) -> tuple[Truth, int, str]:
    """(Truth, t0_ns, time_base) of a KF-GINS .nav file: "gps" when the week column is set,
    "gps_sow" when it is 0 (KF-GINS's own results)."""
    path = Path(path)
    data, lines = _nav_table(path)
    week = data[:, 0].astype(np.int64)
    sow = data[:, 1]
    bad = (sow < 0) | (sow > WEEK_S)
    if bad.any():
        raise LogError(path, f"line {int(lines[int(np.flatnonzero(bad)[0])])}", "column 2 is not seconds of week")
    if np.all(week == 0):
        base = "gps_sow"
        sow_u, _w = tc.unwrap_week(sow)
        t0_ns = int(round(sow_u[0] * 1e9))
        t = sow_u - sow_u[0]
    else:
        if np.any(week == 0):
            r = int(np.flatnonzero(week == 0)[0])
            raise LogError(path, f"line {int(lines[r])}", "GPS week 0 among rows with a week")
        base = "gps"
        t0_ns = int(week[0]) * WEEK_S * NS + int(round(sow[0] * 1e9))
        t = (week - week[0]) * float(WEEK_S) + (sow - sow[0])
    keep, _w = tc.check_time(path, t, lines, "truth")
    d = data[keep]
    lat, lon = d[:, 2], d[:, 3]
    bad = (np.abs(lat) > 90) | (np.abs(lon) > 360)
    if bad.any():
        raise LogError(path, f"line {int(lines[keep][int(np.flatnonzero(bad)[0])])}", "latitude/longitude out of range")
    q = euler_to_quat(np.radians(d[:, 8]), np.radians(d[:, 9]), np.radians(d[:, 10]))
    truth = Truth(t=t[keep], lat=np.radians(lat), lon=np.radians(lon), h=d[:, 4], vel=d[:, 5:8].copy(), quat=q)
    return truth, t0_ns, base


# --- dataset discovery ---------------------------------------------------------------------------
def _classify(path: Path) -> str | None:
    """'imu', 'gnss', 'nav' or None, from the first lines of ``path`` (cheap, never raises)."""
    try:
        if path.suffix.lower() == ".bin":
            size = path.stat().st_size
            if size < 112 or size % 56:
                return None
            with open(path, "rb") as f:
                a = np.frombuffer(f.read(56 * 20 if size >= 56 * 20 else size), dtype="<f8").reshape(-1, 7)
            if np.all(np.isfinite(a)) and 0 <= a[0, 0] <= WEEK_S and np.all(np.diff(a[:, 0]) > 0) \
                    and _increments(a[:, 1:]):
                return "imu"
            return None
        rows, delim = _rows(path, tc.read_lines(path, max_bytes=16384))
        rows = rows[:30]
        if len(rows) < 2:
            return None
        fl = [tc.split_fields(ln, delim) for _n, ln in rows]
        fl = [f for f in fl if len(f) == len(fl[0])]     # ragged lines are reported when the file is read
        if len(fl) < 2:
            return None
        a = np.array([[float(x) for x in f] for f in fl])
    except (OSError, ValueError, LogError):
        return None
    if a.ndim != 2 or not np.all(np.isfinite(a)):
        return None
    nc = a.shape[1]
    if nc == 11:
        return "nav" if 0 <= a[0, 1] <= WEEK_S and np.all(np.abs(a[:, 2]) <= 90) else None
    if nc not in (7, 8, 13):
        return None
    sow = a[:, 0]
    if not np.all(np.diff(sow) > 0):
        return None
    if not (0 <= sow[0] <= WEEK_S):
        # increments of a KF-GINS IMU file on another clock (ms, Unix seconds): reported by the reader
        # with the value, when the folder also holds a KF-GINS GNSS file
        return "imu_badtime" if nc in (7, 8) and _increments(a[:, 1:7]) else None
    dt = float(np.median(np.diff(sow)))
    if nc in (7, 8) and dt <= 0.05 and _increments(a[:, 1:7]):
        return "imu"
    if nc in (7, 13) and np.all(np.abs(a[:, 1]) <= 90) and np.all(np.abs(a[:, 2]) <= 360) \
            and np.all(np.abs(a[:, 3]) < 1e5):
        return "gnss"           # sigma signs etc. are checked when the file is read, with line numbers
    return None


def _increments(a) -> bool:
    """The first lines' columns 2-7 look like increments (rad, m/s): every line below the plausibility
    limit but one at most (a corrupted line, repaired by the reader: :func:`_implausible`)."""
    return int((np.abs(a) >= PLAUSIBLE).any(axis=1).sum()) <= 1 and len(a) >= 2


def _is_output(p: Path) -> bool:
    return p.name.lower().startswith(_OUTPUT_PREFIX)


def _candidates(folder: Path):
    found = {"imu": [], "gnss": [], "nav": [], "imu_badtime": []}
    skipped = []
    try:
        files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in _SUFFIXES)
    except OSError:
        return found, skipped
    for p in files[:60]:
        kind = _classify(p)
        if kind is None:
            continue
        if _is_output(p):
            skipped.append(p)
            continue
        found[kind].append(p)
    return found, skipped


def _pick(kind, paths, folder, hints):
    if not paths:
        return None
    if len(paths) == 1:
        return paths[0]
    hinted = [p for p in paths if any(h in p.name.lower() for h in hints)]
    if len(hinted) == 1:
        return hinted[0]
    raise LogError(folder, None, f"several KF-GINS {kind} files: {', '.join(p.name for p in paths)}; point at a "
                   "KF-GINS YAML (imupath/gnsspath) or use a --mapping")


def parse_yaml(path) -> dict:
    """The top-level scalar and flow-list ``key: value`` entries of a KF-GINS YAML file, and one level
    of nested blocks (``imunoise:`` followed by indented ``key: value`` lines) as a dict."""
    out = {}
    block = None
    for lineno, ln in tc.read_lines(path):
        if not ln or ln[0] in "#-":
            continue
        nested = ln[0] in " \t"
        if nested and block is None:
            continue
        m = re.match(r"^\s*([A-Za-z_][\w-]*)\s*:\s*(.*)$", ln)
        if not m:
            continue
        key, val = m.group(1), m.group(2)
        val = re.sub(r"(^|\s+)#.*$", "", val).strip()
        if not nested:
            block = None
        if val == "":
            if not nested:
                block = out.setdefault(key, {})
            continue
        if val[0] in "\"'":
            q = val[0]
            end = val.find(q, 1)
            if end < 0:
                raise LogError(path, f"line {lineno}", f"{key}: unterminated quoted string")
            v = val[1:end]
        elif val.startswith("["):
            if not val.endswith("]"):
                raise LogError(path, f"line {lineno}", f"{key}: a list must be written [a, b, c] on one line")
            try:
                v = [float(x) for x in val[1:-1].split(",") if x.strip()]
            except ValueError:
                raise LogError(path, f"line {lineno}", f"{key}: not a list of numbers") from None
        else:
            try:
                v = float(val)
            except ValueError:
                v = val
        (block if nested else out)[key] = v
    return out


MGAL = 1e-3     # mg per mGal (1 mGal = 1e-5 m/s^2)


def yaml_tuning(path, y: dict) -> tuple[dict, list]:
    """The insgps tuning tables ([init], [imu]) a KF-GINS YAML states: initpos/initvel/initatt and
    their std (initposstd, initvelstd, initattstd), initgyrbias/initaccbias, initbgstd/initbastd and
    imunoise (arw, vrw, gbstd, abstd, corrtime), in insgps's key units. KF-GINS's bias model is a
    first-order Gauss-Markov process of sigma gbstd/abstd and correlation time corrtime [h], its
    initial bias sigma initbgstd/initbastd (default: gbstd/abstd): insgps's P0 of a bias is
    hypot(turn_on_bias, bias_instability), so turn_on_bias = sqrt(initstd^2 - std^2). Scale factors
    (gsstd, asstd, init*scale) have no state in the 15-state filter and are not used. Returns
    (tables, the keys used, warnings)."""

    def vec(key, n=3):
        v = y.get(key)
        if v is None:
            return None
        if not (isinstance(v, list) and len(v) == n and all(np.isfinite(v))):
            raise LogError(path, key, f"must be a list of {n} numbers")
        return [float(x) for x in v]

    init, imu, used, warns = {}, {}, [], []
    pos, att = vec("initpos"), vec("initatt")
    if pos is not None and att is None:
        warns.append(f"{path.name}: initpos is given without initatt (roll, pitch, yaw): the YAML's initial state "
                     "is not used")
    elif pos is not None:
        init.update(latitude=pos[0], longitude=pos[1], height=pos[2], attitude=att)
        used += ["initpos", "initatt"]
        vel = vec("initvel")
        if vel is not None:
            init["velocity"] = vel
            used.append("initvel")
    for key, dst in (("initposstd", "sigma_pos"), ("initvelstd", "sigma_vel"), ("initattstd", "sigma_att")):
        v = vec(key)
        if v is not None:
            if any(x <= 0 for x in v):
                raise LogError(path, key, "must be positive")
            init[dst] = v
            used.append(key)
    noise = y.get("imunoise") if isinstance(y.get("imunoise"), dict) else {}

    def nvec(key):
        v = noise.get(key)
        if v is None:
            return None
        v = [v] * 3 if isinstance(v, float) else v
        if not (isinstance(v, list) and len(v) == 3 and all(np.isfinite(v)) and all(x >= 0 for x in v)):
            raise LogError(path, f"imunoise.{key}", "must be 3 non-negative numbers")
        used.append(f"imunoise.{key}")
        return [float(x) for x in v]

    for key, dst, scale in (("arw", "arw", 1.0), ("vrw", "vrw", 1.0)):
        v = nvec(key)
        if v is not None:
            imu[dst] = [x * scale for x in v]
    gb, ab = nvec("gbstd"), nvec("abstd")
    if gb is not None:
        imu["gyro_bias_instability"] = gb
    if ab is not None:
        imu["accel_bias_instability"] = [x * MGAL for x in ab]
    ct = noise.get("corrtime")
    if ct is not None:
        if not (isinstance(ct, float) and ct > 0):
            raise LogError(path, "imunoise.corrtime", "must be a positive number of hours")
        imu["gyro_bias_tau"] = imu["accel_bias_tau"] = ct * 3600.0
        used.append("imunoise.corrtime")
    for key, inst, dst, scale in (("initbgstd", gb, "gyro_turn_on_bias", 1.0),
                                  ("initbastd", ab, "accel_turn_on_bias", MGAL)):
        v = vec(key)
        base = [x * scale for x in inst] if inst is not None else None
        if v is None:
            if base is not None:      # KF-GINS: the initial bias std defaults to the process's std
                imu[dst] = [0.0, 0.0, 0.0]
            continue
        v = [x * scale for x in v]
        base = base or [0.0, 0.0, 0.0]
        imu[dst] = [float(np.sqrt(max(a * a - b * b, 0.0))) for a, b in zip(v, base)]
        used.append(key)
    for key, dst, scale in (("initgyrbias", "gyro_bias_init", 1.0), ("initaccbias", "accel_bias_init", MGAL)):
        v = vec(key)
        if v is not None:
            imu[dst] = [x * scale for x in v]
            used.append(key)
    tables = {k: v for k, v in (("init", init), ("imu", imu)) if v}
    return tables, used, warns


def resolve_path(yaml_path: Path, key: str, rel: str) -> tuple[Path, str]:
    """(file, how it was found) of the YAML's ``key: rel``. Relative paths are the YAML's folder's:
    1. YAML folder / path; 2. the file name beside the YAML (a dataset copied flat with its YAML:
    ``./dataset/IMU.txt`` next to it); 3. the YAML's parent / path (KF-GINS's repository: the YAML
    in ``dataset/`` or ``config/``, paths from the repository root); 4. the current folder / path,
    which is what KF-GINS itself reads, tried last and only when the file is there. None found: a
    one-line LogError naming the key, the path and the places looked in."""
    p = Path(rel)
    if p.is_absolute():
        if p.is_file():
            return p, "absolute path"
        raise LogError(yaml_path, key, f"'{rel}': no such file")
    here = yaml_path.parent
    tries = [(here / p, "relative to the YAML's folder"), (here / p.name, "the file of that name beside the YAML"),
             (here.parent / p, "relative to the YAML's parent folder (KF-GINS's repository layout)"),
             (Path.cwd() / p, "relative to the current folder (as KF-GINS reads it)")]
    seen = []
    for cand, how in tries:
        if cand in seen:
            continue
        seen.append(cand)
        if cand.is_file():
            return cand, how
    raise LogError(yaml_path, key, f"'{rel}': no such file (looked for {', '.join(str(c) for c in seen)})")


def is_yaml(path: Path) -> bool:
    if path.is_dir() or path.suffix.lower() not in (".yaml", ".yml"):
        return False
    try:
        text = "\n".join(ln for _n, ln in tc.read_lines(path, max_bytes=65536))
    except LogError:
        return False
    return re.search(r"^imupath\s*:", text, re.M) is not None and re.search(r"^gnsspath\s*:", text, re.M) is not None


def folder_yamls(folder: Path) -> list[Path]:
    """The KF-GINS configuration YAMLs (top-level imupath and gnsspath) in ``folder``."""
    try:
        return sorted(p for p in folder.iterdir() if p.is_file() and is_yaml(p))
    except OSError:
        return []


def sniff(path: Path) -> bool:
    if is_yaml(path):
        return True
    if not path.is_dir() or (path / "imu.csv").is_file():
        return False
    found, _s = _candidates(path)
    return (bool(found["imu"] or found["imu_badtime"]) and bool(found["gnss"])) or bool(folder_yamls(path))


def read(path, **_options) -> Log:
    """Read a KF-GINS dataset folder or configuration YAML into a Log (time base gps_sow)."""
    p = plan(path)
    sow, dth, dv, w = read_imu_file(p.imu)
    p.warnings += w
    if p.window is not None:
        m = (sow >= p.window[0]) & (sow <= p.window[1])
        if m.sum() < 2:
            raise LogError(p.path, "starttime/endtime", "fewer than 2 IMU samples in the processing interval")
        if not m.all():
            p.conversions.append(window_note(int((~m).sum())))
        sow, dth, dv = sow[m], dth[m], dv[m]
    if len(sow) < 2:
        raise LogError(p.imu, None, "fewer than 2 IMU samples")
    imu = imu_from_increments(sow, dth, dv)
    t0_ns = imu_stream(p, sow, len(imu.t), imu.t)
    gps = gnss(p, float(sow[0]))
    truth = None
    if p.nav is not None:
        tr, tr_t0, tr_base = read_nav(p.nav)
        shift = nav_shift(tr_t0, tr_base, t0_ns)
        truth = Truth(t=tr.t + shift, lat=tr.lat, lon=tr.lon, h=tr.h, vel=tr.vel, quat=tr.quat)
        nav_stream(p, len(truth.t), truth.t, tr_base)
    return Log(imu=imu, gps=gps, mag=None, truth=truth, t0_ns=t0_ns, time_base="gps_sow", meta=finish_meta(p))


@dataclass
class Plan:
    """What :func:`read` reads (the files found from a folder or a YAML) and the metadata gathered so
    far (the streamed read, insgps_cli/source_text.py, reads the same files from the same plan)."""

    path: Path
    imu: Path
    gnss: Path
    nav: Path | None
    lever: list | None
    window: tuple | None
    meta: dict
    conversions: list
    warnings: list
    streams: list


def window_note(outside: int) -> str:
    return f"KF-GINS YAML: IMU cut to starttime/endtime ({outside} samples outside)"


def imu_stream(p: Plan, sow, n: int, t) -> int:
    """The IMU's stream entry (``t``: its stamps, or the first and last); returns t0_ns."""
    t0_ns = int(round(float(sow[0]) * 1e9))
    p.streams.append(tc.stream_entry(p.imu.name, "kfgins-imu", n, "imu", frame="FRD", units="rad, m/s (increments)",
                                     t=t))
    return t0_ns


def gnss(p: Plan, sow0: float) -> Gps:
    """The GNSS file read whole, on the clock of the IMU's first stamp ``sow0`` (its stream entry added)."""
    gs, glat, glon, gh, gcov, gvel, gvcov, w = read_gnss_file(p.gnss)
    p.warnings += w
    gps = Gps(t=gs - sow0, lat=glat, lon=glon, h=gh, pos_cov=gcov, vel=gvel, vel_cov=gvcov)
    p.streams.append(tc.stream_entry(p.gnss.name, "kfgins-gnss", len(gps.t), "gps", frame="NED",
                                     units="deg, m" + (", m/s" if gvel is not None else ""), t=gps.t))
    return gps


def nav_shift(tr_t0: int, tr_base: str, t0_ns: int) -> float:
    """Seconds added to the .nav's own time (from its first row) to put it on the IMU's clock."""
    sow_t0 = convert_t0(tr_t0, tr_base, "gps_sow")
    shift = (sow_t0 - t0_ns) / 1e9
    if shift < -WEEK_S / 2:
        shift += WEEK_S
    return shift


def nav_stream(p: Plan, n: int, t, tr_base: str) -> None:
    p.conversions.append("KF-GINS .nav: roll/pitch/yaw deg (ZYX, FRD -> NED) -> quaternion")
    p.streams.append(tc.stream_entry(p.nav.name, "kfgins-nav", n, "truth", frame="NED / FRD", units="deg, m, m/s",
                                     t=t, note=None if tr_base == "gps" else "week 0: seconds of week only"))


def finish_meta(p: Plan) -> dict:
    meta = p.meta
    if p.lever is not None:
        meta["lever_arm"] = p.lever
        p.conversions.append("KF-GINS YAML: antlever -> lever_arm (IMU -> antenna, FRD)")
    meta.update({"conversions": p.conversions, "warnings": p.warnings, "streams": p.streams})
    return meta


def plan(path) -> Plan:
    """The files of a KF-GINS dataset folder or YAML and the metadata of finding them (see read)."""
    path = Path(path)
    conversions = ["KF-GINS: IMU increments (rad, m/s, FRD) kept; rates = increment / dt",
                   "KF-GINS: lat/lon deg -> rad"]
    warnings, streams, meta = [], [], {"format": "kfgins", "source": str(path)}
    lever = None
    t_window = None
    if path.is_dir():
        # a folder with its KF-GINS YAML is read through the YAML (its files, lever arm, interval)
        yamls = folder_yamls(path)
        if len(yamls) > 1:
            raise LogError(path, None, f"several KF-GINS YAML files: {', '.join(p.name for p in yamls)}; "
                           "give the one to use as LOG")
        if yamls:
            try:
                y = parse_yaml(yamls[0])
                for k in ("imupath", "gnsspath"):
                    if isinstance(y.get(k), str):
                        resolve_path(yamls[0], k, y[k])
                path = yamls[0]
            except LogError as e:
                found, _s = _candidates(path)
                if not (found["imu"] and found["gnss"]):
                    raise
                # the YAML points elsewhere, but the folder holds a dataset: read that, and say so
                warnings.append(f"{e}; the folder's IMU and GNSS files are found by content instead")
    if path.is_file():
        if not is_yaml(path):
            raise LogError(path, None, "not a KF-GINS YAML (needs imupath and gnsspath) nor a dataset folder")
        y = parse_yaml(path)
        for k in ("imupath", "gnsspath"):
            if not isinstance(y.get(k), str):
                raise LogError(path, k, "must be a file path")
        (imu_p, imu_how), (gnss_p, gnss_how) = (resolve_path(path, k, y[k]) for k in ("imupath", "gnsspath"))
        for k, p, how in (("imupath", imu_p, imu_how), ("gnsspath", gnss_p, gnss_how)):
            conversions.append(f"KF-GINS YAML: {k} '{y[k]}' -> {p} ({how})")
        if "antlever" in y:
            if not (isinstance(y["antlever"], list) and len(y["antlever"]) == 3):
                raise LogError(path, "antlever", "must be [forward, right, down] in m")
            lever = [float(x) for x in y["antlever"]]
        st, et = y.get("starttime"), y.get("endtime")
        if isinstance(st, float) or isinstance(et, float):
            t_window = (st if isinstance(st, float) else -np.inf,
                        et if isinstance(et, float) and et >= 0 else np.inf)
        navs = [p for p in _candidates(imu_p.parent)[0]["nav"]]
        nav_p = _pick("truth .nav", navs, imu_p.parent, ("truth", "ref", "gt")) if navs else None
        meta["kfgins_yaml"] = {k: v for k, v in y.items() if isinstance(v, (str, float, list, dict))}
        tuning, used, w = yaml_tuning(path, y)
        warnings += w
        if tuning:
            # the replay's tuning starts from these (a --config file overrides them key by key)
            meta["tuning"] = tuning
            meta["tuning_source"] = f"{path.name} ({', '.join(used)})"
            conversions.append(f"KF-GINS YAML: {', '.join(used)} -> tuning [init]/[imu] (mGal -> mg, corrtime h -> s)")
    else:
        if not path.is_dir():
            raise LogError(path, None, "no such file or folder")
        found, skipped = _candidates(path)
        if not found["imu"] and len(found["imu_badtime"]) == 1:
            read_imu_file(found["imu_badtime"][0])      # raises: its time column is not GPS seconds of week
        imu_p = _pick("IMU", found["imu"], path, ("imu",))
        gnss_p = _pick("GNSS", found["gnss"], path, ("gnss", "gps", "rtk"))
        if imu_p is None or gnss_p is None:
            seen = f"IMU: {imu_p.name if imu_p else 'none'}, GNSS: {gnss_p.name if gnss_p else 'none'}"
            raise LogError(path, None, "not a KF-GINS dataset: needs an IMU file (7 columns: sow, dtheta, dv) and a "
                           f"GNSS file (7 or 13 columns: sow, lat, lon, h, sigmas [, velocity]); found {seen}")
        nav_p = _pick("truth .nav", found["nav"], path, ("truth", "ref", "gt"))
        for p in skipped:
            streams.append(tc.stream_entry(p.name, "kfgins-output", 0, None, note="KF-GINS output file, not read"))
    return Plan(path=path, imu=imu_p, gnss=gnss_p, nav=nav_p, lever=lever, window=t_window, meta=meta,
                conversions=conversions, warnings=warnings, streams=streams)
