"""Generic delimited text (CSV) logs described by a TOML column mapping (formats/mapping.md).

The mapping names, per stream ([imu], [gps], [mag], [truth]), the file, its layout (delimiter,
header, skipped lines), which columns hold which quantity, their units, the axes they are given
in, an optional fixed sensor-to-body rotation, and the time column with its time base (Unix, GPST,
GPS week + seconds, seconds of week, relative, or an RTKLIB ``.tag`` time-tag file) and offset.
``[gps] format = "rtklib-pos"`` reads the fixes from an RTKLIB solution file instead.

Everything is converted to the canonical Log (body FRD, NED, SI, lat/lon in rad); each conversion
is listed in ``meta["conversions"]``. Every key is checked: an unknown key, a bad unit or frame, or
a column that is not in the file is a ConfigError naming the mapping file and the key; a bad data
line is a LogError naming the data file and the line.
"""

from __future__ import annotations

import math
import struct
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ConfigError, LogError, UsageError
from ..log import Gps, Imu, Log, Mag, Odometer, Truth
from ..timebase import GPS_EPOCH_UNIX_S, NS, WEEK_S, common_base, convert_t0
from . import text_common as tc

G0 = 9.80665
D2R = math.pi / 180.0
MU = ("u", "µ", "μ")

# --- units ----------------------------------------------------------------------------------------
_RATE = {"rad/s": 1.0, "deg/s": D2R, "mrad/s": 1e-3, "deg/h": D2R / 3600.0, "rad/h": 1 / 3600.0, "rpm": 2 * math.pi / 60,
         "dps": D2R}
_ACCEL = {"m/s^2": 1.0, "m/s2": 1.0, "m/s²": 1.0, "g": G0, "mg": G0 * 1e-3, "ug": G0 * 1e-6, "ft/s^2": 0.3048,
          "ft/s2": 0.3048, "cm/s^2": 0.01, "gal": 0.01, "mgal": 1e-5}
_ANGLE = {"rad": 1.0, "deg": D2R, "mrad": 1e-3, "urad": 1e-6, "arcsec": D2R / 3600.0, "arcmin": D2R / 60.0}
_DVEL = {"m/s": 1.0, "ft/s": 0.3048, "cm/s": 0.01, "mm/s": 1e-3}
_VEL = {"m/s": 1.0, "km/h": 1 / 3.6, "kn": 1852 / 3600, "knots": 1852 / 3600, "cm/s": 0.01, "mm/s": 1e-3, "ft/s": 0.3048}
_LEN = {"m": 1.0, "mm": 1e-3, "cm": 1e-2, "km": 1e3, "ft": 0.3048}
_MAG = {"T": 1.0, "tesla": 1.0, "mT": 1e-3, "uT": 1e-6, "nT": 1e-9, "gauss": 1e-4, "Gauss": 1e-4, "G": 1e-4,
        "mgauss": 1e-7, "mGauss": 1e-7, "mG": 1e-7}
_TIME = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9, "min": 60.0, "h": 3600.0}
_ONE = {"1": 1.0, "": 1.0}
_DIM = {"rate": _RATE, "accel": _ACCEL, "angle": _ANGLE, "dvel": _DVEL, "vel": _VEL, "length": _LEN, "mag": _MAG,
        "time": _TIME, "one": _ONE}
_SI = {"rate": "rad/s", "accel": "m/s^2", "angle": "rad", "dvel": "m/s", "vel": "m/s", "length": "m", "mag": "T",
       "time": "s", "one": ""}

# --- per-stream column quantities: name -> (allowed column counts, dimension, default unit or None = required)
_QUANT = {
    "imu": {"gyro": ((3,), "rate", None), "accel": ((3,), "accel", None), "dtheta": ((3,), "angle", None),
            "dv": ((3,), "dvel", None), "dt": ((1,), "time", "s")},
    "gps": {"lat": ((1,), "angle", "deg"), "lon": ((1,), "angle", "deg"), "h": ((1,), "length", "m"),
            "ecef": ((3,), "length", "m"), "vel": ((3,), "vel", "m/s"), "sigma_pos": ((1, 2, 3), "length", "m"),
            "sigma_vel": ((1, 3), "vel", "m/s"), "quality": ((1,), "one", "1")},
    "mag": {"field": ((3,), "mag", None)},
    "odometer": {"speed": ((1,), "vel", None), "scale": ((1,), "one", "1")},
    "truth": {"lat": ((1,), "angle", "deg"), "lon": ((1,), "angle", "deg"), "h": ((1,), "length", "m"),
              "vel": ((3,), "vel", "m/s"), "euler": ((3,), "angle", None), "quat": ((4,), "one", "1")},
}
_COMMON = {"file", "format", "delimiter", "header", "skip_rows", "skip_footer", "comment", "on_bad_row", "columns",
           "units", "time"}
_KEYS = {"imu": _COMMON | {"frame", "rotation", "sampling"},
         "gps": _COMMON | {"frame", "quality", "lever_arm"},
         "mag": _COMMON | {"frame", "rotation"},
         "odometer": _COMMON | {"sign"},
         "truth": _COMMON | {"frame", "quat_order"}}
_TOP = {"version", "name", "description", "imu", "gps", "mag", "truth", "odometer"}
_TIME_KEYS = {"column", "unit", "base", "week", "cycle", "tag", "offset"}
_TIME_BASES = ("unix", "gpst_1970", "gps", "gps_sow", "relative", "rtklib_tag")
_ROT_KEYS = {"euler_deg", "convention", "matrix"}
_ROT_CONVENTIONS = ("groves", "zyx")
_POS_KEYS = {"file", "format", "quality", "lever_arm", "time"}

_BODY_AXES = {"F": (1, 0, 0), "B": (-1, 0, 0), "R": (0, 1, 0), "L": (0, -1, 0), "D": (0, 0, 1), "U": (0, 0, -1)}
_NAV_AXES = {"N": (1, 0, 0), "S": (-1, 0, 0), "E": (0, 1, 0), "W": (0, -1, 0), "D": (0, 0, 1), "U": (0, 0, -1)}


def _unit_factor(mp, key, dim, unit):
    table = _DIM[dim]
    if not isinstance(unit, str):
        raise ConfigError(mp, key, f"a unit must be a string, not {unit!r}")
    u = unit.strip()
    for m in MU[1:]:
        u = u.replace(m, "u")
    if u in table:
        return table[u]
    low = {k.lower(): v for k, v in table.items() if dim != "mag" and dim != "accel"}
    if u.lower() in low:
        return low[u.lower()]
    raise ConfigError(mp, key, f"unknown unit {unit!r} (known: {', '.join(k for k in table if k)})")


def _frame_matrix(mp, key, frame, axes, allow_left=False):
    """Matrix A with v_canonical = A v_given for a frame named by 3 axis letters (e.g. FLU, ENU)."""
    if not isinstance(frame, str):
        raise ConfigError(mp, key, f"a frame must be a string like FRD or FLU, not {frame!r}")
    f = frame.strip().upper()
    if len(f) != 3 or any(c not in axes for c in f):
        raise ConfigError(mp, key, f"unknown frame {frame!r}: give three axis letters from {''.join(axes)} "
                          f"(e.g. {'FRD, FLU, RFU' if 'F' in axes else 'NED, ENU, NEU'})")
    a = np.array([axes[c] for c in f], dtype=float).T      # column j = canonical direction of given axis j
    if abs(abs(np.linalg.det(a)) - 1) > 1e-9:
        raise ConfigError(mp, key, f"frame {frame!r} names an axis twice")
    if not allow_left and np.linalg.det(a) < 0:
        raise ConfigError(mp, key, f"frame {frame!r} is left-handed; a sensor frame is right-handed (check the "
                          "axis letters)")
    return a


def _rotate(x, a):
    """``x @ a.T`` (v_out = a v_in for each row) as elementwise products and sums, so that every row
    gets the same floats whatever rows it is computed with (a BLAS product of a block of rows can
    round otherwise; the streamed read converts the rows block by block: source_text.py)."""
    x = np.asarray(x, dtype=float)
    a = np.asarray(a, dtype=float)
    return x[:, 0:1] * a[:, 0] + x[:, 1:2] * a[:, 1] + x[:, 2:3] * a[:, 2]


def _euler_dcm(r, p, y):
    """Rz(y) Ry(p) Rx(r) (our C_b^n convention)."""
    from ..rotation import euler_to_dcm

    return np.asarray(euler_to_dcm(r, p, y), dtype=float)


@dataclass
class Stream:
    role: str
    tab: dict
    key: str                        # "imu", "gps", ...
    file: Path | None = None
    cols: dict = field(default_factory=dict)       # quantity -> list of refs
    units: dict = field(default_factory=dict)      # quantity -> factor
    unit_names: dict = field(default_factory=dict)
    time: dict | None = None
    time_inherited: bool = False
    sparse: bool = False            # shares another stream's file (rows with empty fields dropped silently)


class _Mapping:
    """A validated mapping document."""

    def __init__(self, mp: Path, doc: dict, require_imu: bool = True):
        self.mp = mp
        self.doc = doc
        if not isinstance(doc, dict):
            raise ConfigError(mp, None, "the mapping must be a TOML table")
        for k in doc:
            if k not in _TOP:
                raise ConfigError(mp, k, f"unknown key (known: {', '.join(sorted(_TOP))})")
        if "version" in doc and doc["version"] != 1:
            raise ConfigError(mp, "version", f"unsupported mapping version {doc['version']!r} (this insgps reads 1)")
        for k in ("name", "description"):
            if k in doc and not isinstance(doc[k], str):
                raise ConfigError(mp, k, "must be a string")
        if "imu" not in doc and require_imu:
            raise ConfigError(mp, "imu", "missing: a mapping needs an [imu] table")
        self.streams: dict[str, Stream] = {}
        for role in ("imu", "gps", "mag", "truth", "odometer"):
            if role in doc:
                tab = doc[role]
                if not isinstance(tab, dict):
                    raise ConfigError(mp, role, "must be a table")
                self.streams[role] = self._stream(role, tab)

    # -- validation helpers
    def _keys(self, tab, allowed, where):
        for k in tab:
            if k not in allowed:
                raise ConfigError(self.mp, f"{where}.{k}", f"unknown key (known: {', '.join(sorted(allowed))})")

    def _int(self, tab, k, where, default, lo=0):
        v = tab.get(k, default)
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise ConfigError(self.mp, f"{where}.{k}", f"must be an integer >= {lo}, not {v!r}")
        return v

    def _str(self, tab, k, where, choices=None, default=None):
        v = tab.get(k, default)
        if v is None:
            return None
        if not isinstance(v, str):
            raise ConfigError(self.mp, f"{where}.{k}", f"must be a string, not {v!r}")
        if choices is not None and v not in choices:
            raise ConfigError(self.mp, f"{where}.{k}", f"must be one of {', '.join(choices)}, not {v!r}")
        return v

    def _vec3(self, v, key):
        if not (isinstance(v, list) and len(v) == 3 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                            and math.isfinite(x) for x in v)):
            raise ConfigError(self.mp, key, f"must be a list of 3 numbers, not {v!r}")
        return [float(x) for x in v]

    def _stream(self, role, tab) -> Stream:
        mp = self.mp
        fmt = self._str(tab, "format", role, ("csv", "rtklib-pos") if role == "gps" else ("csv",), "csv")
        s = Stream(role=role, tab=tab, key=role)
        if "file" in tab and not (isinstance(tab["file"], str) and tab["file"].strip()):
            raise ConfigError(mp, f"{role}.file", "must be a file name (string)")
        if fmt == "rtklib-pos":
            self._keys(tab, _POS_KEYS, role)
            if "file" not in tab:
                raise ConfigError(mp, f"{role}.file", "required with format = \"rtklib-pos\"")
            t = tab.get("time", {})
            if not isinstance(t, dict):
                raise ConfigError(mp, f"{role}.time", "must be a table")
            self._keys(t, {"offset"}, f"{role}.time")
            s.time = {"offset": self._num(t.get("offset", 0.0), f"{role}.time.offset")}
            if "quality" in tab:
                s.tab = dict(tab, quality=self._quality(tab["quality"], f"{role}.quality"))
            if "lever_arm" in tab:
                self._vec3(tab["lever_arm"], f"{role}.lever_arm")
            return s
        self._keys(tab, _KEYS[role], role)
        d = self._str(tab, "delimiter", role, default=",")
        if d not in tc.DELIMITERS:
            raise ConfigError(mp, f"{role}.delimiter", f"must be one of {', '.join(repr(k) for k in tc.DELIMITERS)}, "
                              f"not {d!r}")
        if "header" in tab and not isinstance(tab["header"], bool):
            raise ConfigError(mp, f"{role}.header", "must be true or false")
        self._int(tab, "skip_rows", role, 0)
        self._int(tab, "skip_footer", role, 0)
        c = self._str(tab, "comment", role)
        if c is not None and not c:
            raise ConfigError(mp, f"{role}.comment", "must not be empty")
        self._str(tab, "on_bad_row", role, ("error", "drop"), "error")
        if role == "imu":
            self._str(tab, "sampling", role, ("average", "instantaneous"))
        if role == "truth":
            self._str(tab, "quat_order", role, ("wxyz", "xyzw"))
        if role == "gps" and "quality" in tab:
            s.tab = tab = dict(tab, quality=self._quality(tab["quality"], f"{role}.quality"))
        if role == "gps" and "lever_arm" in tab:
            self._vec3(tab["lever_arm"], f"{role}.lever_arm")
        # columns
        cols = tab.get("columns")
        if not isinstance(cols, dict) or not cols:
            raise ConfigError(mp, f"{role}.columns", "missing: a table naming the columns of each quantity "
                              f"(known for [{role}]: {', '.join(_QUANT[role])})")
        for q, ref in cols.items():
            if q not in _QUANT[role]:
                raise ConfigError(mp, f"{role}.columns.{q}", f"unknown quantity (known for [{role}]: "
                                  f"{', '.join(_QUANT[role])})")
            counts = _QUANT[role][q][0]
            refs = ref if isinstance(ref, list) else [ref]
            if len(refs) not in counts or (counts == (1,) and isinstance(ref, list) and len(ref) != 1):
                need = " or ".join(f"{n} column{'s' if n > 1 else ''}" for n in counts)
                raise ConfigError(mp, f"{role}.columns.{q}", f"needs {need}, got {ref!r}")
            for r in refs:
                if isinstance(r, bool) or not isinstance(r, (int, str)) or (isinstance(r, int) and r < 0) \
                        or (isinstance(r, str) and not r.strip()):
                    raise ConfigError(mp, f"{role}.columns.{q}", f"a column is a 0-based index or a header name, "
                                      f"not {r!r}")
            s.cols[q] = refs
        self._required_columns(role, s.cols)
        # units
        units = tab.get("units", {})
        if not isinstance(units, dict):
            raise ConfigError(mp, f"{role}.units", "must be a table")
        for q in units:
            if q not in s.cols:
                raise ConfigError(mp, f"{role}.units.{q}", f"no column is mapped to {q!r} in [{role}.columns]")
        for q in s.cols:
            _counts, dim, default = _QUANT[role][q]
            u = units.get(q, default)
            if u is None:
                raise ConfigError(mp, f"{role}.units.{q}", f"required: the unit of {q} (e.g. "
                                  f"{', '.join(k for k in list(_DIM[dim])[:4])})")
            s.units[q] = _unit_factor(mp, f"{role}.units.{q}", dim, u)
            s.unit_names[q] = u
        # frames and rotation
        if role in ("imu", "mag"):
            if "frame" in tab:
                _frame_matrix(mp, f"{role}.frame", tab["frame"], _BODY_AXES)
            elif role == "imu" and "rotation" not in tab:
                raise ConfigError(mp, "imu.frame", "required: the axes of the IMU columns (e.g. FRD, FLU), or an "
                                  "[imu.rotation] that maps the sensor axes to body FRD")
            if "rotation" in tab:
                self._rotation(tab["rotation"], f"{role}.rotation")
        if role in ("gps", "truth"):
            needs_frame = "vel" in s.cols or (role == "gps" and (len(s.cols.get("sigma_pos", [])) == 3
                                                                 or len(s.cols.get("sigma_vel", [])) == 3))
            if "frame" in tab:
                self._nav_frame(tab["frame"], f"{role}.frame")
            elif needs_frame:
                raise ConfigError(mp, f"{role}.frame", "required with velocity or 3 sigma columns: the axes they are "
                                  "given in (NED, ENU, NEU for RTKLIB-style N-E-Up, or ECEF)")
        if role == "truth" and "quat" in s.cols and "quat_order" not in tab:
            raise ConfigError(mp, "truth.quat_order", "required with a quat column group: wxyz or xyzw")
        if role == "gps" and "quality" in tab and "quality" not in s.cols:
            raise ConfigError(mp, "gps.quality", "accepted quality values given but no [gps.columns] quality column")
        # time
        if "time" in tab:
            s.time = self._time(tab["time"], f"{role}.time", role)
        elif role == "imu":
            raise ConfigError(mp, "imu.time", "missing: an [imu.time] table with column and base")
        return s

    def _num(self, v, key):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(self.mp, key, f"must be a number, not {v!r}")
        return float(v)

    def _quality(self, v, key):
        vals = v if isinstance(v, list) else [v]
        if not vals or any(isinstance(x, bool) or not isinstance(x, int) for x in vals):
            raise ConfigError(self.mp, key, f"must be an integer or a list of integers, not {v!r}")
        return tuple(vals)

    def _nav_frame(self, frame, key):
        if isinstance(frame, str) and frame.strip().upper() == "ECEF":
            return "ECEF"
        _frame_matrix(self.mp, key, frame, _NAV_AXES, allow_left=True)
        return frame

    def _required_columns(self, role, cols):
        mp = self.mp
        if role == "imu":
            rates = "gyro" in cols or "accel" in cols
            incr = "dtheta" in cols or "dv" in cols
            if rates and incr:
                raise ConfigError(mp, "imu.columns", "give either gyro + accel (rates) or dtheta + dv (increments), "
                                  "not both")
            if rates and not ("gyro" in cols and "accel" in cols):
                raise ConfigError(mp, "imu.columns", "rates need both gyro and accel")
            if incr and not ("dtheta" in cols and "dv" in cols):
                raise ConfigError(mp, "imu.columns", "increments need both dtheta and dv")
            if not rates and not incr:
                raise ConfigError(mp, "imu.columns", "needs gyro + accel (rates) or dtheta + dv (increments)")
            if "dt" in cols and not incr:
                raise ConfigError(mp, "imu.columns.dt", "an interval column goes with increments (dtheta, dv)")
        elif role in ("gps", "truth"):
            llh = [k for k in ("lat", "lon", "h") if k in cols]
            if role == "gps" and "ecef" in cols:
                if llh:
                    raise ConfigError(mp, "gps.columns", "give lat/lon/h or ecef, not both")
            elif len(llh) != 3:
                raise ConfigError(mp, f"{role}.columns", "needs lat, lon and h" + (" (or ecef)" if role == "gps" else ""))
            if role == "truth" and "euler" in cols and "quat" in cols:
                raise ConfigError(mp, "truth.columns", "give euler or quat, not both")
        elif role == "mag" and "field" not in cols:
            raise ConfigError(mp, "mag.columns", "needs field (3 columns)")
        elif role == "odometer" and "speed" not in cols:
            raise ConfigError(mp, "odometer.columns", "needs speed (1 column: the forward wheel speed)")

    def _rotation(self, rot, key):
        mp = self.mp
        if not isinstance(rot, dict):
            raise ConfigError(mp, key, "must be a table with euler_deg and convention, or matrix")
        self._keys(rot, _ROT_KEYS, key)
        if ("euler_deg" in rot) == ("matrix" in rot):
            raise ConfigError(mp, key, "give euler_deg (with convention) or matrix")
        if "matrix" in rot:
            m = rot["matrix"]
            if "convention" in rot:
                raise ConfigError(mp, f"{key}.convention", "does not apply to a matrix (v_body = M v_sensor)")
            ok = isinstance(m, list) and len(m) == 3 and all(isinstance(r, list) and len(r) == 3 for r in m)
            if ok:
                try:
                    a = np.array(m, dtype=float)
                except (TypeError, ValueError):
                    ok = False
            if not ok or any(isinstance(x, bool) for r in m for x in r):
                raise ConfigError(mp, f"{key}.matrix", "must be 3 rows of 3 numbers")
            if not np.all(np.isfinite(a)) or np.abs(a @ a.T - np.eye(3)).max() > 1e-6 or np.linalg.det(a) < 0:
                raise ConfigError(mp, f"{key}.matrix", "must be a rotation matrix (orthonormal, determinant +1, to 1e-6)")
            return a
        e = self._vec3(rot["euler_deg"], f"{key}.euler_deg")
        conv = rot.get("convention")
        if conv not in _ROT_CONVENTIONS:
            raise ConfigError(mp, f"{key}.convention", f"required: {' or '.join(_ROT_CONVENTIONS)} (groves: v_body = "
                              "Euler_to_CTM(roll, pitch, yaw) v_sensor as in Groves' book; zyx: v_body = Rz(yaw) "
                              "Ry(pitch) Rx(roll) v_sensor)")
        c = _euler_dcm(*(np.radians(e)))
        return c.T if conv == "groves" else c

    def _time(self, t, key, role):
        mp = self.mp
        if not isinstance(t, dict):
            raise ConfigError(mp, key, "must be a table (column, base, unit, ...)")
        self._keys(t, _TIME_KEYS, key)
        if "column" not in t:
            raise ConfigError(mp, f"{key}.column", "required: the time column (0-based index or header name)")
        for k in ("column", "week", "cycle"):
            if k in t:
                r = t[k]
                if isinstance(r, bool) or not isinstance(r, (int, str)) or (isinstance(r, int) and r < 0):
                    raise ConfigError(mp, f"{key}.{k}", f"a column is a 0-based index or a header name, not {r!r}")
        base = t.get("base")
        if base not in _TIME_BASES:
            raise ConfigError(mp, f"{key}.base", f"required: one of {', '.join(_TIME_BASES)}" +
                              (f", not {base!r}" if base is not None else ""))
        if "week" in t and base != "gps":
            raise ConfigError(mp, f"{key}.week", "a week column goes with base = \"gps\" (the column is then seconds "
                              "of week)")
        if "cycle" in t and "week" not in t:
            raise ConfigError(mp, f"{key}.cycle", "a week-rollover cycle column needs a week column")
        if "tag" in t and base != "rtklib_tag":
            raise ConfigError(mp, f"{key}.tag", "a tag file goes with base = \"rtklib_tag\"")
        if "tag" in t and not (isinstance(t["tag"], str) and t["tag"].strip()):
            raise ConfigError(mp, f"{key}.tag", "must be a file name")
        unit = t.get("unit", "ms" if base == "rtklib_tag" else "s")
        out = dict(t)
        out["base"] = base
        out["factor"] = _unit_factor(mp, f"{key}.unit", "time", unit)
        out["unit"] = unit
        out["offset"] = self._num(t.get("offset", 0.0), f"{key}.offset")
        return out


# --- data ---------------------------------------------------------------------------------------
class _Table:
    """One data file's lines after skip_rows / header / skip_footer / comments."""

    def __init__(self, path: Path, s: Stream, mp: Path, lines_cache: dict, head: list | None = None):
        """``head``: the first lines of the file only (the streamed read: the header and the lines
        before it; ``rows`` then holds the data lines among them, ``n_rows`` is set by the caller)."""
        self.path = path
        tab = s.tab
        key = (str(path), tab.get("delimiter", ","), tab.get("header"), tab.get("skip_rows", 0),
               tab.get("skip_footer", 0), tab.get("comment"))
        self.delim = tc.DELIMITERS[tab.get("delimiter", ",")]
        if head is not None:
            lines = head
        else:
            if str(path) not in lines_cache:
                lines_cache[str(path)] = tc.read_lines(path)
            lines = lines_cache[str(path)]
        skip, foot = tab.get("skip_rows", 0), 0 if head is not None else tab.get("skip_footer", 0)
        lines = lines[skip:len(lines) - foot if foot else None]
        com = tab.get("comment")
        lines = [(n, ln) for n, ln in lines if ln.strip() and not (com and ln.lstrip().startswith(com))]
        has_names = any(isinstance(r, str) for refs in s.cols.values() for r in refs) or \
            any(isinstance((s.time or {}).get(k), str) for k in ("column", "week", "cycle"))
        header = tab.get("header", has_names)
        self.header_line = None
        self.names: list[str] | None = None
        if header:
            if not lines:
                raise LogError(path, None, "no header line (the file is empty after skip_rows)")
            self.header_line, hl = lines[0]
            self.names = tc.split_fields(hl, self.delim)
            lines = lines[1:]
        elif has_names:
            raise ConfigError(mp, f"{s.key}.header", f"columns are given by name but header = false ({path.name})")
        self.rows = lines
        self.n_rows = len(lines)         # the data lines (what the stream list's unused-columns entry counts)
        self.key = key
        self.used: set[int] = set()

    def index(self, ref, mp, key):
        if isinstance(ref, int):
            if self.names is not None and ref >= len(self.names):
                raise ConfigError(mp, key, f"column index {ref} is past the last column of {self.path.name} "
                                  f"({len(self.names)} columns, 0-based)")
            self.used.add(ref)
            return ref
        names = self.names or []
        if ref in names:
            if names.count(ref) > 1:
                raise ConfigError(mp, key, f"column {ref!r} appears {names.count(ref)} times in the header of "
                                  f"{self.path.name}")
            i = names.index(ref)
        else:
            import re

            strip = [re.sub(r"\s*\[[^\]]*\]\s*$", "", n) for n in names]
            hits = [i for i, n in enumerate(strip) if n == ref.strip()]
            if len(hits) != 1:
                shown = ", ".join(repr(n) for n in names[:12]) + (", ..." if len(names) > 12 else "")
                raise ConfigError(mp, key, f"column {ref!r} is not in the header of {self.path.name} (line "
                                  f"{self.header_line}; columns: {shown})")
            i = hits[0]
        self.used.add(i)
        return i


def _resolve_file(rel: str, base: Path) -> Path:
    p = Path(rel).expanduser()
    return p if p.is_absolute() else base / p


def _read_columns(tbl: _Table, s: Stream, mp: Path, extra: dict):
    """{quantity: (n, k) float array scaled to SI}, line numbers, warnings. ``extra``: other
    columns to read unscaled (time, week, cycle) as {name: ref}."""
    specs = []          # (quantity, [field indexes])
    for q, refs in s.cols.items():
        specs.append((q, [tbl.index(r, mp, f"{s.key}.columns.{q}") for r in refs]))
    for q, ref in extra.items():
        specs.append((q, [tbl.index(ref, mp, f"{s.key}.time.{q}")]))
    usecols, names = [], []
    for q, idx in specs:
        for j, i in enumerate(idx):
            usecols.append(i)
            if tbl.names is not None and i < len(tbl.names):
                names.append(repr(tbl.names[i]))
            else:
                label = "time" if q == "column" else (q if len(idx) == 1 else f"{q}[{j}]")
                names.append(f"{i} ({label})")
    on_bad = s.tab.get("on_bad_row", "error")
    try:
        data, lines, dropped, first = tc.parse_numeric(tbl.path, tbl.rows, tbl.delim, usecols, names, on_bad)
    except LogError as e:
        if tbl.rows and e.record == f"line {tbl.rows[0][0]}" and tbl.names is None and "not a number" in str(e):
            raise LogError(tbl.path, e.record, str(e).split(": ", 1)[1] +
                           f" (is it a header line? set {s.key}.header = true or skip_rows in {mp.name})") from None
        raise
    warnings = []
    if dropped:
        warnings.append(f"{tbl.path.name}: {dropped} unreadable [{s.key}] lines dropped ({first})")
    out, k = {}, 0
    for q, idx in specs:
        out[q] = data[:, k:k + len(idx)]
        k += len(idx)
    return out, lines, warnings


def _drop_nan(tbl_path, raw: dict, lines, required, key, warnings, total, sparse=False):
    """Rows with NaN in a required quantity are dropped and counted; most rows bad -> LogError.
    ``sparse``: a stream that shares the IMU's file (fixes on some rows only): dropped silently."""
    bad = np.zeros(len(lines), dtype=bool)
    for q in required:
        if q in raw:
            bad |= ~np.all(np.isfinite(raw[q]), axis=1)
    if bad.any() and not sparse:
        nb = int(bad.sum())
        if nb * 2 > max(total, 1) and nb >= 2:
            raise LogError(tbl_path, None, f"[{key}]: {nb} of {total} rows have empty or non-finite values in "
                           f"{', '.join(required)} (first at line {int(lines[int(np.flatnonzero(bad)[0])])})")
        warnings.append(f"{Path(tbl_path).name}: {nb} [{key}] rows with empty or non-finite "
                        f"{'/'.join(required)} dropped (first at line {int(lines[int(np.flatnonzero(bad)[0])])})")
    if not bad.any():
        return raw, lines               # (no copy of a stream without such rows)
    keep = ~bad
    return {q: v[keep] for q, v in raw.items()}, lines[keep]


def read_tag(path) -> tuple[int, float, int, list[str]]:
    """RTKLIB time-tag file: (start GPST whole seconds since 1970 on the GPS scale, fraction [s], last tick
    [ms], warnings). Layout: 60-byte text header, uint32 tick_f, uint32 time, float64 sec, then
    (uint32 tick_ms, uint32 file_pos) records, little-endian."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise LogError(path, None, f"cannot read the time-tag file: {e.strerror or e}") from None
    if len(raw) < 76 or not raw.startswith(b"TIMETAG"):
        raise LogError(path, "header", "not an RTKLIB time-tag file (expected a 60-byte 'TIMETAG RTKLIB ...' header, "
                       "tick_f, time, sec)")
    _tick_f, t_int = struct.unpack_from("<II", raw, 60)
    (sec,) = struct.unpack_from("<d", raw, 68)
    warnings = []
    body = len(raw) - 76
    if body < 8:
        raise LogError(path, "byte 76", "no (tick, file position) records after the header")
    if body % 8:
        warnings.append(f"{path.name}: {body % 8} trailing bytes (a cut record) ignored")
    (last_tick, _fpos) = struct.unpack_from("<II", raw, 76 + (body // 8 - 1) * 8)
    if not (math.isfinite(sec) and 0 <= sec < 1e6) or t_int == 0:
        raise LogError(path, "header", f"bad start time (time {t_int}, sec {sec!r})")
    if last_tick == 0:
        raise LogError(path, f"byte {76 + (body // 8 - 1) * 8}", "last tick is 0 ms: no time span")
    return int(t_int), float(sec), int(last_tick), warnings


def tag_path(s: Stream, tbl_path: Path, base_dir: Path) -> Path:
    """The RTKLIB time-tag file of a stream with base = "rtklib_tag": [time] tag, else DATA.tag."""
    ts = s.time
    return _resolve_file(ts["tag"], base_dir) if "tag" in ts else Path(str(tbl_path) + ".tag")


def _stream_time(s: Stream, cols: dict, lines, tbl_path: Path, base_dir: Path, mp: Path, warnings: list,
                 org=None, span=None):
    """(log time base, origin_ns, rel_s array, note, org) of a stream's rows; ``org`` (the week and
    whole second of the stream's first row, as returned) given: rows after the first block, on the
    first block's origin (the streamed read). An RTKLIB .tag time spreads the ticks over the whole
    record: ``span`` (the streamed read: the first and last tick of the record, times the unit, and
    read_tag's result) gives it for a block of rows, else the rows are the whole record."""
    ts = s.time
    v = cols["column"][:, 0] * ts["factor"]
    base = ts["base"]
    big = ~(np.abs(v) < 1e13)
    if big.any():
        raise LogError(tbl_path, f"line {int(lines[int(np.flatnonzero(big)[0])])}",
                       f"[{s.key}]: time {v[big][0]!r} s out of range (unit {ts['unit']})")
    note = f"time: {base}"
    w0 = s0 = None
    if base == "rtklib_tag":
        tag = tag_path(s, tbl_path, base_dir)
        t_int, t_sec, last_tick, w = read_tag(tag) if span is None else span[2]
        warnings.extend(w)
        if span is None and len(v) < 2:
            raise LogError(tbl_path, None, f"[{s.key}]: fewer than 2 rows to spread over the time-tag span")
        keep, w = tc.check_time(tbl_path, v, lines, f"[{s.key}] tick")
        if (~keep).any():
            raise LogError(tbl_path, f"line {int(lines[int(np.flatnonzero(~keep)[0])])}",
                           f"[{s.key}]: repeated IMU tick; the .tag interpolation needs increasing ticks")
        v0, v1 = (v[0], v[-1]) if span is None else span[:2]
        span = v1 - v0
        scale = (last_tick / 1000.0) / span
        if not (0.99 < scale < 1.01):
            warnings.append(f"{tbl_path.name}: the .tag span {last_tick / 1000:.3f} s and the tick span {span:.3f} s "
                            f"differ by a factor {scale:.3f}: check [{s.key}.time] unit")
        rel = (v - v0) * scale
        origin = (t_int - GPS_EPOCH_UNIX_S) * NS + int(round(t_sec * 1e9))
        note = f"time: RTKLIB .tag {tag.name} (GPST start + ticks scaled by {scale:.9f})"
        lb = "gps"
    elif base == "gps" and "week" in cols:
        week = cols["week"][:, 0]
        if "cycle" in cols:
            week = week + 1024 * cols["cycle"][:, 0]
        badw = ~np.isfinite(week) | (week != np.round(week)) | (week < 0) | (week > 9999)
        if badw.any():
            i = int(np.flatnonzero(badw)[0])
            raise LogError(tbl_path, f"line {int(lines[i])}", f"[{s.key}]: GPS week {week[i]!r} is not a week number")
        w0, s0 = org if org is not None else (int(week[0]), math.floor(v[0]))
        origin = (w0 * WEEK_S + s0) * NS
        rel = (week - w0) * float(WEEK_S) + (v - s0)
        lb = "gps"
        note = "time: GPS week + seconds of week"
    else:
        if base == "gps_sow":
            v, _n = tc.unwrap_week(v)
        if org is not None:
            s0 = org[1]
        else:
            s0 = math.floor(v[0]) if len(v) and math.isfinite(v[0]) else 0
        w0 = None
        rel = v - s0
        origin = int(s0) * NS
        lb = {"unix": "unix", "gpst_1970": "gps", "gps": "gps", "gps_sow": "gps_sow", "relative": "relative"}[base]
        if base == "gpst_1970":
            origin -= GPS_EPOCH_UNIX_S * NS
            note = "time: GPST seconds since 1970 (RTKLIB count)"
    if ts["offset"]:
        rel = rel + ts["offset"]
        note += f"; offset {ts['offset']:+g} s"
    return lb, origin, rel, note, (w0, s0)


def stream_required(s: Stream) -> list[str]:
    """The quantities a [gps] (csv), [mag] or [odometer] row needs (a row without them is dropped)."""
    return {"gps": ["ecef"] if "ecef" in s.cols else ["lat", "lon", "h"], "mag": ["field"],
            "odometer": ["speed"]}[s.role]


def _nav_matrix(frame, mp, key):
    if isinstance(frame, str) and frame.strip().upper() == "ECEF":
        return "ECEF"
    return _frame_matrix(mp, key, frame, _NAV_AXES, allow_left=True)


def _to_ned(vec, frame_m, lat, lon):
    if isinstance(frame_m, str):
        return tc.ecef_vec_to_ned(vec, lat, lon)
    return _rotate(vec, frame_m)


def _diag_cov(sig, frame_m, lat, lon):
    """NED covariance from 1, 2 (horizontal, vertical) or 3 (frame axes) std-dev columns."""
    m = len(sig)
    if sig.shape[1] == 1:
        s3 = np.repeat(sig, 3, axis=1)
        frame_m = np.eye(3)
    elif sig.shape[1] == 2:
        s3 = sig[:, [0, 0, 1]]
        frame_m = np.eye(3)
    else:
        s3 = sig
    cov = np.zeros((m, 3, 3))
    for i in range(3):
        # a negative sigma stays a negative variance: the validation stage refuses it (gps-cov-invalid)
        # instead of squaring it into a plausible one
        cov[:, i, i] = np.sign(s3[:, i]) * s3[:, i] ** 2
    if isinstance(frame_m, str):
        return tc.ecef_cov_to_ned(cov, lat, lon)
    return np.einsum("ij,mjk,lk->mil", frame_m, cov, frame_m)


def _toml_doc(path) -> dict | None:
    """The TOML document of a small ``.toml`` file, or None (a sniffer: never raises)."""
    p = Path(path)
    if p.is_dir() or p.suffix.lower() != ".toml":
        return None
    try:
        if p.stat().st_size > 1 << 20:
            return None
        doc = tomllib.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return None
    return doc if isinstance(doc, dict) else None


def _names_file(doc, role) -> bool:
    return isinstance(doc.get(role), dict) and "file" in doc[role]


def sniff(path: Path) -> bool:
    """A .toml file with an [imu] table that names a file, or without [imu] but with a [gps] or [truth]
    table that names one (a reference mapping: read() then says that a log needs an [imu] table)."""
    doc = _toml_doc(path)
    if doc is None:
        return False
    if "imu" in doc:
        return _names_file(doc, "imu")
    return _names_file(doc, "gps") or _names_file(doc, "truth")


def sniff_reference(path) -> bool:
    """A .toml mapping that :func:`read_reference_streams` reads as LOG itself: its [imu], [gps] or
    [truth] names a file."""
    doc = _toml_doc(path)
    return doc is not None and any(_names_file(doc, r) for r in ("imu", "gps", "truth"))


def load_mapping(mp, require_imu: bool = True) -> _Mapping:
    """The validated mapping ``mp``; ``require_imu=False`` accepts one without [imu] (a reference:
    [truth] and/or [gps] only, :func:`read_reference_streams`)."""
    mp = Path(mp)
    try:
        text = mp.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UsageError(f"--mapping {mp}: no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(mp, None, f"cannot read: {e}") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(mp, None, f"invalid TOML: {e}") from None
    return _Mapping(mp, doc, require_imu=require_imu)


class _Reader:
    """The state of one read of a mapping: files, accumulated metadata and the streams read so far."""

    def __init__(self, path, mapping, require_imu: bool):
        path = Path(path)
        if mapping is None:
            if path.is_file() and path.suffix.lower() == ".toml":
                mapping = path
            else:
                raise UsageError(f"{path}: the mapped reader needs --mapping FILE.toml (formats/mapping.md)")
        self.path = path
        self.mp = mp = Path(mapping)
        self.m = m = load_mapping(mp, require_imu=require_imu)
        self.log_is_mapping = path.is_file() and path.resolve() == mp.resolve()
        if self.log_is_mapping:
            self.base_dir = mp.parent
        elif path.is_dir():
            self.base_dir = path
        else:
            self.base_dir = path.parent
        self.conversions, self.warnings, self.streams = [], [], []
        self.meta = {"format": "mapped", "source": str(path), "mapping": str(mp)}
        for k in ("name", "description"):
            if k in m.doc:
                self.meta[k] = m.doc[k]
        self.lines_cache: dict = {}
        #: the streamed read (source_text._MappedBlocks): {role: (_Table, raw columns)} of the streams that
        #: share the IMU's file, parsed in the IMU's blocks; csv_stream takes them instead of the file
        self.shared: dict = {}
        self.timed: dict = {}       # role -> (base, origin_ns, rel)
        self.data: dict = {}
        self.used: dict = {}
        self.tables: dict = {}

    # -- files
    def resolve(self, roles) -> None:
        """Set ``file`` (and inherited layout/time) of the streams in ``roles``; check they exist."""
        m, mp, path = self.m, self.mp, self.path
        imu_s = m.streams.get("imu")
        data_file = path.is_file() and not self.log_is_mapping
        if imu_s is not None and "imu" in roles:
            self._resolve_imu(imu_s)
        no_file = [r for r in roles if r != "imu" and "file" not in m.streams[r].tab]
        for role in roles:
            s = m.streams[role]
            if role == "imu":
                continue
            if "file" in s.tab:
                s.file = _resolve_file(s.tab["file"], self.base_dir)
                s.sparse = False
            elif imu_s is not None:
                if imu_s.file is None:
                    self._resolve_imu(imu_s)
                s.file = imu_s.file
                s.sparse = True
                # the IMU's file: its layout too, unless this table says otherwise
                s.tab = dict(s.tab)
                for k in ("delimiter", "header", "skip_rows", "skip_footer", "comment", "on_bad_row"):
                    if k in imu_s.tab and k not in s.tab:
                        s.tab[k] = imu_s.tab[k]
                if s.time is None:
                    s.time = imu_s.time
                    s.time_inherited = True
            elif data_file:
                s.file = path            # no [imu]: LOG itself is the stream's file
                s.sparse = len(no_file) > 1
            else:
                raise ConfigError(mp, f"{role}.file", "required when LOG is a folder or the mapping itself")
            if s.time is None:
                why = "not the IMU's file" if imu_s is not None else "and the mapping has no [imu] to take it from"
                raise ConfigError(mp, f"{role}.time", f"missing: [{role}] reads {s.file.name}, {why}, so it "
                                  "needs its own time table")
        for role in roles:
            s = m.streams[role]
            if not s.file.is_file():
                raise LogError(s.file, None, f"no such file (named by {mp.name} [{role}] file)")

    def _resolve_imu(self, imu_s) -> None:
        if "file" in imu_s.tab:
            imu_s.file = _resolve_file(imu_s.tab["file"], self.base_dir)
        elif self.path.is_file() and not self.log_is_mapping:
            imu_s.file = self.path
        else:
            raise ConfigError(self.mp, "imu.file", "required when LOG is a folder or the mapping itself")

    def quality(self, gps_quality):
        if gps_quality is None:
            return None
        mp = self.mp
        try:
            quality = tuple(int(x) for x in (gps_quality if isinstance(gps_quality, (list, tuple)) else [gps_quality]))
        except (TypeError, ValueError):
            raise UsageError(f"--gps-quality: {gps_quality!r} is not a list of integers") from None
        gs = self.m.streams.get("gps")
        if gs is None:
            raise UsageError(f"--gps-quality does not apply: the mapping {mp} has no [gps] stream")
        if gs.tab.get("format", "csv") == "csv" and "quality" not in gs.cols:
            raise UsageError(f"--gps-quality does not apply: [gps] in {mp} maps no quality column")
        return quality

    # -- one CSV stream: columns read, NaN rows dropped, time on the stream's own base
    def csv_stream(self, s: Stream, required: list[str]):
        mp, warnings = self.mp, self.warnings
        shared = self.shared.pop(s.key, None)
        extra = {"column": s.time["column"]}
        for k in ("week", "cycle"):
            if k in s.time:
                extra[k] = s.time[k]
        if shared is None:
            tbl = _Table(s.file, s, mp, self.lines_cache)
            raw, lines, w = _read_columns(tbl, s, mp, extra)
        else:               # parsed with the IMU's blocks; line numbers unknown (only a bad line needs one)
            tbl, raw = shared
            lines, w = np.zeros(len(raw["column"]), np.int64), []
        warnings.extend(w)
        raw, lines = _drop_nan(s.file, raw, lines, required + ["column"] + [k for k in ("week", "cycle") if k in extra],
                               s.key, warnings, len(lines), s.sparse)
        if len(lines) == 0:
            raise LogError(s.file, None, f"[{s.key}]: no data rows")
        lb, origin, rel, note, _org = _stream_time(s, raw, lines, s.file, self.base_dir, mp, warnings)
        far = ~(np.abs(rel) < 3.2e9)
        if far.any() or not abs(origin) < 4 * 10**18:
            i = int(np.flatnonzero(far)[0]) if far.any() else 0
            raise LogError(s.file, f"line {int(lines[i])}", f"[{s.key}]: time out of range for base {s.time['base']} "
                           f"(unit {s.time['unit']})")
        keep, w = tc.check_time(s.file, rel, lines, f"[{s.key}]")
        if shared is not None and w:
            raise LogError(s.file, None, f"[{s.key}]: duplicate stamps (the whole read names the line)")
        warnings.extend(w)
        if not keep.all():
            raw = {q: v[keep] for q, v in raw.items()}
            rel = rel[keep]
            lines = lines[keep]
        self.used.setdefault(str(s.file), set()).update(tbl.used)
        self.tables.setdefault(str(s.file), tbl)
        return tbl, raw, lines, (lb, origin, rel), note

    # -- GNSS
    def gps(self, gs: Stream, quality) -> None:
        mp, conversions, warnings, streams = self.mp, self.conversions, self.warnings, self.streams
        if gs.tab.get("format", "csv") == "rtklib-pos":
            from .rtklib_pos import parse_pos, stream_meta

            acc_q = quality if quality is not None else gs.tab.get("quality")
            p = parse_pos(gs.file, acc_q)
            conversions.extend(p.conversions)
            warnings.extend(p.warnings)
            rel_g = p.gps.t + gs.time["offset"]
            if gs.time["offset"]:
                conversions.append(f"GPS time offset {gs.time['offset']:+g} s")
            self.timed["gps"] = (p.time_base, p.t0_ns, rel_g)
            self.data["gps"] = ("pos", p.gps)
            st = stream_meta(p, gs.file)
            streams.append(dict((k, st[k]) for k in ("source", "schema", "role", "frame", "units", "count", "note")))
            return
        _tbl, raw, lines, self.timed["gps"], tnote = self.csv_stream(gs, stream_required(gs))
        if "quality" in gs.cols:
            acc_q = quality if quality is not None else gs.tab.get("quality")
            if acc_q is not None:
                qv = raw["quality"][:, 0]
                keep = np.isin(qv, np.asarray(acc_q, dtype=float))
                if not keep.any():
                    vals = ", ".join(str(int(x)) if math.isfinite(x) else "nan" for x in np.unique(qv)[:10])
                    raise LogError(gs.file, None, f"[gps]: no rows with quality in {list(acc_q)} (found: {vals})")
                if (~keep).any():
                    warnings.append(f"{gs.file.name}: {int((~keep).sum())} [gps] rows dropped, quality not in "
                                    f"{list(acc_q)}")
                raw = {q: v[keep] for q, v in raw.items()}
                lines = lines[keep]
                tg = self.timed["gps"]
                self.timed["gps"] = (tg[0], tg[1], tg[2][keep])
        if "ecef" in raw:
            from ..earth import ecef_to_geodetic

            xyz = raw["ecef"] * gs.units["ecef"]
            r_ = np.linalg.norm(xyz, axis=1)
            bad = (r_ < 6.0e6) | (r_ > 5.0e7)
            if bad.any():
                raise LogError(gs.file, f"line {int(lines[int(np.flatnonzero(bad)[0])])}",
                               "[gps] ecef is not a position near the Earth (check units)")
            lat, lon, h = ecef_to_geodetic(xyz)
            conversions.append("GPS ECEF -> geodetic lat/lon/h")
        else:
            lat = raw["lat"][:, 0] * gs.units["lat"]
            lon = raw["lon"][:, 0] * gs.units["lon"]
            h = raw["h"][:, 0] * gs.units["h"]
            bad = (np.abs(lat) > math.pi / 2) | (np.abs(lon) > 2 * math.pi)
            if bad.any():
                raise LogError(gs.file, f"line {int(lines[int(np.flatnonzero(bad)[0])])}",
                               f"[gps] latitude/longitude out of range (units {gs.unit_names['lat']})")
            conversions.append(f"GPS lat/lon {gs.unit_names['lat']} -> rad")
        fm = _nav_matrix(gs.tab["frame"], mp, "gps.frame") if "frame" in gs.tab else np.eye(3)
        vel = vcov = pcov = None
        if "vel" in raw:
            vel = _to_ned(raw["vel"] * gs.units["vel"], fm, lat, lon)
            vel[~np.all(np.isfinite(vel), axis=1)] = np.nan
            if str(gs.tab["frame"]).upper() != "NED":
                conversions.append(f"GPS velocity {str(gs.tab['frame']).upper()} -> NED")
        if "sigma_pos" in raw:
            pcov = _diag_cov(raw["sigma_pos"] * gs.units["sigma_pos"], fm, lat, lon)
            badc = ~np.all(np.isfinite(pcov.reshape(len(lat), 9)), axis=1) | np.all(raw["sigma_pos"] == 0, axis=1)
            pcov[badc] = np.nan
            if badc.any():
                warnings.append(f"{gs.file.name}: {int(badc.sum())} [gps] rows without a position sigma: the "
                                "configured [gps] sigma_pos is used for them")
        if "sigma_vel" in raw:
            vcov = _diag_cov(raw["sigma_vel"] * gs.units["sigma_vel"], fm, lat, lon)
            badc = ~np.all(np.isfinite(vcov.reshape(len(lat), 9)), axis=1) | np.all(raw["sigma_vel"] == 0, axis=1)
            vcov[badc] = np.nan
        self.data["gps"] = ("csv", dict(lat=lat, lon=lon, h=h, pos_cov=pcov, vel=vel, vel_cov=vcov))
        streams.append(dict(source=gs.file.name, schema=f"csv ({mp.name} [gps])", role="gps",
                            frame=(None if "frame" not in gs.tab else "NED" if str(gs.tab["frame"]).upper() == "NED"
                                   else f"{str(gs.tab['frame']).upper()} -> NED"),
                            units=", ".join(f"{q} {u}" for q, u in gs.unit_names.items() if q != "quality"),
                            count=len(lat), note=tnote))

    # -- reference trajectory
    def truth(self, trs: Stream, big=None) -> None:
        """The [truth] stream read whole, or (``big``: the streamed read's block reader) in blocks."""
        mp = self.mp
        if big is None:
            _tbl, raw, lines, self.timed["truth"], tnote = self.csv_stream(trs, ["lat", "lon", "h"])
            self.data["truth"] = truth_values(trs, raw, lines, mp)
            n_t = len(lines)
        else:
            n_t, self.timed["truth"], tnote = big.stream(self, trs, ["lat", "lon", "h"],
                                                         lambda raw, rel, lines, prev: truth_values(trs, raw, lines, mp))
        if "vel" not in trs.cols:
            self.warnings.append(f"{trs.file.name}: the truth has no velocity columns (NaN)")
        if "euler" in trs.cols:
            self.conversions.append("truth roll/pitch/yaw (ZYX, body FRD -> NED) -> quaternion")
        elif "quat" not in trs.cols:
            self.warnings.append(f"{trs.file.name}: the truth has no attitude columns (NaN)")
        self.streams.append(dict(source=trs.file.name, schema=f"csv ({mp.name} [truth])", role="truth",
                                 frame="NED / FRD", units=", ".join(f"{q} {u}" for q, u in trs.unit_names.items()),
                                 count=n_t, note=tnote))

    # -- magnetometer
    def mag(self, ms: Stream, a_imu, frame_txt) -> None:
        m, mp = self.m, self.mp
        _tbl, raw, lines, self.timed["mag"], tnote = self.csv_stream(ms, stream_required(ms))
        if "frame" in ms.tab or "rotation" in ms.tab:
            fr = ms.tab.get("frame", "FRD")
            a_m = _frame_matrix(mp, "mag.frame", fr, _BODY_AXES)
            if "rotation" in ms.tab:
                a_m = m._rotation(ms.tab["rotation"], "mag.rotation") @ a_m
            mframe = f"{fr.upper()} -> FRD" + (" + rotation" if "rotation" in ms.tab else "")
        else:
            a_m = a_imu
            mframe = f"as [imu]: {frame_txt}"
        fld = _rotate(raw["field"] * ms.units["field"], a_m)
        self.data["mag"] = fld
        self.conversions.append(f"magnetometer {ms.unit_names['field']} -> T, {mframe}")
        self.streams.append(dict(source=ms.file.name, schema=f"csv ({mp.name} [mag])", role="mag", frame=mframe,
                                 units=f"{ms.unit_names['field']} -> T", count=len(fld), note=tnote))

    # -- wheel odometer: speed along the vehicle's forward axis (times an optional scale column,
    # e.g. a wheel radius or a gear ratio; sign = -1 for an odometer counting backwards)
    def odometer(self, ods: Stream) -> None:
        mp = self.mp
        _tbl, raw, lines, self.timed["odometer"], tnote = self.csv_stream(ods, stream_required(ods))
        sign = ods.tab.get("sign", 1)
        if sign not in (1, -1) or isinstance(sign, bool):
            raise ConfigError(mp, "odometer.sign", f"must be 1 or -1, not {sign!r}")
        sp = raw["speed"].reshape(-1) * ods.units["speed"] * float(sign)
        if "scale" in raw:
            sp = sp * raw["scale"].reshape(-1)
        self.data["odometer"] = sp
        self.conversions.append(f"odometer {ods.unit_names['speed']} -> m/s (forward speed)"
                                + (", times the scale column" if "scale" in raw else "")
                                + (", sign flipped" if sign < 0 else ""))
        self.streams.append(dict(source=ods.file.name, schema=f"csv ({mp.name} [odometer])", role="odometer",
                                 frame="vehicle x (forward)", units=f"{ods.unit_names['speed']} -> m/s",
                                 count=len(sp), note=tnote))

    # -- common time base
    def common_time(self, first: str):
        """(common base, {role: (origin_ns on it, rel)}); ``first`` names the stream the others are put on."""
        bases = {r: v[0] for r, v in self.timed.items()}
        cb = bases[first]
        for r, b in bases.items():
            nb = common_base(cb, b)
            if nb is None:
                raise ConfigError(self.mp, f"{r}.time.base", f"[{r}] time ({b}) cannot be put on the same scale as "
                                  f"the [{first}] time ({bases[first]})")
            cb = nb
        shifted = {}
        for r, (b, origin, rel) in self.timed.items():
            try:
                o = convert_t0(origin, b, cb)
            except ValueError as e:
                raise ConfigError(self.mp, f"{r}.time.base", str(e)) from None
            shifted[r] = (o, rel)
        if len(set(bases.values())) > 1:
            self.conversions.append(f"time bases {', '.join(f'[{r}] {b}' for r, b in bases.items())} -> {cb}")
        return cb, shifted

    def gps_obj(self, tg) -> Gps:
        kind, g = self.data["gps"]
        if kind == "pos":
            return Gps(t=tg, lat=g.lat, lon=g.lon, h=g.h, pos_cov=g.pos_cov, vel=g.vel, vel_cov=g.vel_cov)
        return Gps(t=tg, **g)

    def finish_meta(self, tmap: dict) -> dict:
        out_streams = []
        for st in self.streams:
            tt = tmap.get(st["role"])
            out_streams.append(tc.stream_entry(st["source"], st["schema"], st["count"], st["role"], st["frame"],
                                               st["units"], tt, st["note"]))
        for fname, tbl in self.tables.items():
            if tbl.names is not None:
                unused = [n for i, n in enumerate(tbl.names) if i not in self.used.get(fname, set())]
                if unused:
                    shown = ", ".join(unused[:8]) + (f", ... ({len(unused)} in all)" if len(unused) > 8 else "")
                    out_streams.append(tc.stream_entry(Path(fname).name, "csv columns", tbl.n_rows, None,
                                                       note=f"not used: {shown}"))
        self.meta.update({"conversions": self.conversions, "warnings": self.warnings, "streams": out_streams})
        return self.meta


def truth_values(trs: Stream, raw: dict, lines, mp) -> dict:
    """The [truth] rows in canonical form (lat, lon [rad], h, vel NED, quat wxyz): element by element,
    so that a block of rows gives the floats of the whole read (the streamed read converts blocks)."""
    lat = raw["lat"][:, 0] * trs.units["lat"]
    lon = raw["lon"][:, 0] * trs.units["lon"]
    h = raw["h"][:, 0] * trs.units["h"]
    bad = (np.abs(lat) > math.pi / 2) | (np.abs(lon) > 2 * math.pi)
    if bad.any():
        raise LogError(trs.file, f"line {int(lines[int(np.flatnonzero(bad)[0])])}",
                       f"[truth] latitude/longitude out of range (units {trs.unit_names['lat']})")
    n_t = len(lat)
    if "vel" in raw:
        fm = _nav_matrix(trs.tab["frame"], mp, "truth.frame")
        vel = _to_ned(raw["vel"] * trs.units["vel"], fm, lat, lon)
    else:
        vel = np.full((n_t, 3), np.nan)
    if "euler" in raw:
        from ..rotation import euler_to_quat

        e = raw["euler"] * trs.units["euler"]
        quat = euler_to_quat(e[:, 0], e[:, 1], e[:, 2])
    elif "quat" in raw:
        qq = raw["quat"]
        quat = qq if trs.tab["quat_order"] == "wxyz" else qq[:, [3, 0, 1, 2]]
        nq = np.linalg.norm(quat, axis=1, keepdims=True)
        # a zero quaternion stays zero: the validation stage refuses it (truth-quat), as for every reader
        quat = np.where(nq > 0, quat / np.where(nq > 0, nq, 1), np.where(np.isfinite(nq), 0.0, np.nan))
    else:
        quat = np.full((n_t, 4), np.nan)
    return dict(lat=lat, lon=lon, h=h, vel=vel, quat=quat)


def imu_values(s: Stream, raw: dict, rel, lines, a_imu, mp, prev=None) -> dict:
    """The IMU rows in canonical form (body FRD, SI; increments with their rates = increment / dt),
    element by element (the streamed read converts blocks: the same floats). Without a dt column the
    interval is the time step, the first row's the median step of the record: ``prev`` is the stamp
    before these rows (a block of the streamed read; NaN before the first block: the caller puts the
    whole record's median step in), None for the whole record."""
    if "dtheta" not in raw:
        return dict(gyro=_rotate(raw["gyro"] * s.units["gyro"], a_imu),
                    accel=_rotate(raw["accel"] * s.units["accel"], a_imu),
                    sampling=s.tab.get("sampling", "instantaneous"))
    dth = _rotate(raw["dtheta"] * s.units["dtheta"], a_imu)
    dvv = _rotate(raw["dv"] * s.units["dv"], a_imu)
    if "dt" in raw:
        dt = raw["dt"][:, 0] * s.units["dt"]
        bad = ~(dt > 0)
        if bad.any():
            raise LogError(s.file, f"line {int(lines[int(np.flatnonzero(bad)[0])])}", "[imu] dt must be positive")
    elif prev is None:
        d = np.diff(rel)
        dt = np.concatenate([[float(np.median(d))], d])
    else:
        dt = np.diff(rel, prepend=prev)
    if "sampling" in s.tab and s.tab["sampling"] != "average":
        raise ConfigError(mp, "imu.sampling", "increments are interval averages: sampling must be \"average\"")
    return dict(gyro=dth / dt[:, None], accel=dvv / dt[:, None], sampling="average", dtheta=dth, dv=dvv)


def read(path, mapping=None, imu_frame=None, gps_quality=None, **_ignored) -> Log:
    """Read LOG (a folder, a data file, or the mapping TOML itself) with a column mapping."""
    return read_with(_Reader(path, mapping, require_imu=True), imu_frame, gps_quality)


def read_with(rd, imu_frame=None, gps_quality=None, big=None):
    """:func:`read` of the reader state ``rd``; ``big`` (the streamed read's block reader,
    source_text.py): the [imu] and [truth] files are read by ``big.stream`` in blocks instead of
    whole (every other line of this function is the same for both), and ``big.finish`` gets the
    assembled skeleton (its IMU and truth: the first and last stamp only)."""
    m, mp = rd.m, rd.mp
    conversions, warnings, streams, meta = rd.conversions, rd.warnings, rd.streams, rd.meta
    rd.resolve(list(m.streams))
    imu_s = m.streams["imu"]

    # imu_frame / gps_quality options
    imu_frame_m = None
    if imu_frame is not None:
        if str(imu_frame).lower() not in ("flu", "frd"):
            raise UsageError(f"--imu-frame must be flu or frd, not {imu_frame!r}")
        imu_frame_m = _frame_matrix(mp, "imu.frame", str(imu_frame).upper(), _BODY_AXES)
    quality = rd.quality(gps_quality)

    # ---- IMU
    s = imu_s
    incr = "dtheta" in s.cols
    frame_name = s.tab.get("frame", "FRD")
    a_frame = _frame_matrix(mp, "imu.frame", frame_name, _BODY_AXES)
    frame_notes = []
    if imu_frame_m is not None:
        a_frame = imu_frame_m
        frame_notes.append(f"IMU frame {str(imu_frame).upper()} (--imu-frame, overrides the mapping's {frame_name})")
        frame_name = str(imu_frame).upper()
    rot = m._rotation(s.tab["rotation"], "imu.rotation") if "rotation" in s.tab else None
    a_imu = a_frame if rot is None else rot @ a_frame
    frame_txt = (f"{frame_name.upper()} -> FRD" if frame_name.upper() != "FRD" else "FRD") if "frame" in s.tab or \
        imu_frame_m is not None else "sensor axes"
    if frame_name.upper() != "FRD":
        frame_notes.append(f"IMU {frame_name.upper()} -> FRD")
    if rot is not None:
        r = s.tab["rotation"]
        desc = (f"Euler {r['euler_deg']} deg ({r['convention']})" if "euler_deg" in r else "matrix")
        frame_notes.append(f"IMU fixed rotation sensor -> body ({desc})")
        frame_txt += f" -> FRD by rotation ({desc})" if frame_txt == "sensor axes" else f" + rotation ({desc})"
    required = ["dtheta", "dv", "dt"] if incr else ["gyro", "accel"]
    if big is None:
        _tbl, raw, lines, rd.timed["imu"], tnote = rd.csv_stream(s, required)
        n_imu = len(lines)
        if n_imu < 2:
            raise LogError(s.file, None, "[imu]: fewer than 2 samples")
        imu_kw = imu_values(s, raw, rd.timed["imu"][2], lines, a_imu, mp)
    else:
        n_imu, rd.timed["imu"], tnote = big.stream(rd, s, required,
                                                   lambda raw, rel, lines, prev: imu_values(s, raw, rel, lines, a_imu,
                                                                                            mp, prev))
        imu_kw = None
    conversions.extend(frame_notes)
    if incr:
        units_txt = f"{s.unit_names['dtheta']}, {s.unit_names['dv']} (increments) -> rad, m/s"
        conversions.append(f"IMU increments {s.unit_names['dtheta']} -> rad, {s.unit_names['dv']} -> m/s; rates = "
                           "increment / dt")
    else:
        units_txt = f"{s.unit_names['gyro']}, {s.unit_names['accel']} -> rad/s, m/s^2"
        if s.unit_names["gyro"] != "rad/s" or s.unit_names["accel"] not in ("m/s^2", "m/s2", "m/s²"):
            conversions.append(f"IMU gyro {s.unit_names['gyro']} -> rad/s, accel {s.unit_names['accel']} -> m/s^2")
    if s.time["base"] == "rtklib_tag":
        conversions.append("IMU time: " + tnote.split("; offset")[0].removeprefix("time: "))
    if s.time["offset"]:
        conversions.append(f"IMU time offset {s.time['offset']:+g} s")
    streams.append(dict(source=s.file.name, schema=f"csv ({mp.name} [imu])", role="imu", frame=frame_txt,
                        units=units_txt, count=n_imu, note=tnote))

    # ---- GPS
    gs = m.streams.get("gps")
    if gs is not None:
        rd.gps(gs, quality)
        if "lever_arm" in gs.tab:
            lever = [float(x) for x in gs.tab["lever_arm"]]
            meta["lever_arm"] = lever
            conversions.append(f"lever arm IMU -> antenna {lever} m (body FRD) from the mapping")
    if m.streams.get("mag") is not None:
        rd.mag(m.streams["mag"], a_imu, frame_txt)
    if m.streams.get("odometer") is not None:
        rd.odometer(m.streams["odometer"])
    trs = m.streams.get("truth")
    if trs is not None:
        rd.truth(trs, big)

    # ---- common time base: t0 is the first IMU sample
    cb, shifted = rd.common_time("imu")
    o_imu, rel_imu = shifted["imu"]
    t0_ns = o_imu + int(round(float(rel_imu[0]) * 1e9))

    def rel_to_t0(r):
        o, rel_ = shifted[r]
        return rel_ + (o - t0_ns) / 1e9

    t_imu = rel_imu - rel_imu[0]        # exactly 0 at the first sample (t0_ns rounds it to the ns)
    gps = mag = truth = None
    if "gps" in rd.data:
        tg = rel_to_t0("gps")
        gps = rd.gps_obj(tg)
        if len(tg) and (tg[-1] < t_imu[0] or tg[0] > t_imu[-1]):
            warnings.append(f"GPS fixes ({tg[0]:.3f} .. {tg[-1]:.3f} s) do not overlap the IMU samples (0 .. "
                            f"{t_imu[-1]:.3f} s): check the time bases and offsets in {mp.name}")
    if "mag" in rd.data:
        mag = Mag(t=rel_to_t0("mag"), field=rd.data["mag"])
    t_truth = rel_to_t0("truth") if "truth" in rd.timed else None
    odo = Odometer(t=rel_to_t0("odometer"), speed=rd.data["odometer"]) if "odometer" in rd.data else None
    tmap = {"imu": t_imu, "gps": None if gps is None else gps.t, "mag": None if mag is None else mag.t,
            "truth": t_truth}
    if odo is not None:
        tmap["odometer"] = odo.t
    rd.finish_meta(tmap)
    if big is not None:          # the IMU and truth rows are the block reader's
        return big.finish(rd, shifted, t0_ns, cb, gps, mag, odo)
    imu = Imu(t=t_imu, **imu_kw)
    if "truth" in rd.data:
        truth = Truth(t=t_truth, **rd.data["truth"])
    return Log(imu=imu, gps=gps, mag=mag, truth=truth, t0_ns=int(t0_ns), time_base=cb, meta=meta, odometer=odo)


def read_reference_streams(path, mapping, gps_quality=None):
    """The [truth] and/or [gps] streams of a mapping (with or without [imu]) for ``insgps score``.

    Files are found as in :func:`read` (relative to LOG when LOG is a folder, to the mapping when LOG
    is the mapping itself; LOG itself when LOG is a data file and the stream has no ``file``; with an
    [imu] table, a stream without ``file`` shares the IMU's file, layout and time as in a full read).
    The IMU and the magnetometer are not read. Returns ``(truth | None, gps | None, t0_ns, time_base,
    meta)``: times relative to ``t0_ns``, the first epoch of the streams read. A [truth] without
    velocity or attitude columns has NaN there, and ``meta["truth_has"]`` says which it has
    (``{"velocity": bool, "attitude": bool}``)."""
    rd = _Reader(path, mapping, require_imu=False)
    m, mp = rd.m, rd.mp
    roles = [r for r in ("truth", "gps") if r in m.streams]
    if not roles:
        raise ConfigError(mp, None, "a reference mapping needs a [truth] or a [gps] table (formats/mapping.md)")
    rd.resolve(roles)
    quality = rd.quality(gps_quality)
    if "truth" in roles:
        rd.truth(m.streams["truth"])
    if "gps" in roles:
        gs = m.streams["gps"]
        rd.gps(gs, quality)
        if "lever_arm" in gs.tab:
            rd.meta["lever_arm"] = [float(x) for x in gs.tab["lever_arm"]]
    skipped = [r for r in ("imu", "mag") if r in m.streams]
    if skipped:
        rd.meta["not_read"] = skipped
    cb, shifted = rd.common_time(roles[0])
    t0_ns = min(o + int(round(float(rel[0]) * 1e9)) for o, rel in shifted.values())

    def rel_to_t0(r):
        o, rel_ = shifted[r]
        return rel_ + (o - t0_ns) / 1e9

    truth = gps = None
    if "truth" in rd.data:
        truth = Truth(t=rel_to_t0("truth"), **rd.data["truth"])
        trs = m.streams["truth"]
        rd.meta["truth_has"] = {"velocity": "vel" in trs.cols, "attitude": "euler" in trs.cols or "quat" in trs.cols}
    if "gps" in rd.data:
        gps = rd.gps_obj(rel_to_t0("gps"))
    rd.finish_meta({"gps": None if gps is None else gps.t, "truth": None if truth is None else truth.t})
    return truth, gps, int(t0_ns), cb, rd.meta
