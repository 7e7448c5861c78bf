"""Vectorised CDR (XCDR1) of fixed-layout ROS 2 messages, with mcap_ros2 as reference and fallback."""

from __future__ import annotations

import contextlib
import io
from functools import lru_cache
from typing import Callable

import numpy as np

from .decoder import _Decoder
from .roles import S_FIX, S_IMU, S_LOCFIX_ROS, S_MAG, S_ODOM, S_TRUTH_CDR, S_TW, S_TWC


# =================================================================================================
# Vectorised CDR (XCDR1) of fixed-layout messages
# =================================================================================================
_STR = "string"
_HDR = (("sec", "i4", 1), ("nanosec", "u4", 1), ("frame_id", _STR))

#: complete wire layout of each supported message (primitive: (name, dtype, count); string: (name, _STR))
CDR_SPECS: dict[str, tuple] = {
    S_IMU: _HDR + (("orientation", "f8", 4), ("orientation_covariance", "f8", 9), ("angular_velocity", "f8", 3),
                   ("angular_velocity_covariance", "f8", 9), ("linear_acceleration", "f8", 3),
                   ("linear_acceleration_covariance", "f8", 9)),
    S_FIX: _HDR + (("status", "i1", 1), ("service", "u2", 1), ("latitude", "f8", 1), ("longitude", "f8", 1),
                   ("altitude", "f8", 1), ("position_covariance", "f8", 9), ("position_covariance_type", "u1", 1)),
    # its header is `builtin_interfaces/Time timestamp, string frame_id`: the wire layout of _HDR.
    # Later versions append heading, speed, course, colour and metadata[]: see CDR_PREFIX
    S_LOCFIX_ROS: _HDR + (("latitude", "f8", 1), ("longitude", "f8", 1), ("altitude", "f8", 1),
                          ("position_covariance", "f8", 9), ("position_covariance_type", "u1", 1)),
    S_TWC: _HDR + (("linear", "f8", 3), ("angular", "f8", 3), ("covariance", "f8", 36)),
    S_TW: _HDR + (("linear", "f8", 3), ("angular", "f8", 3)),
    S_MAG: _HDR + (("magnetic_field", "f8", 3), ("magnetic_field_covariance", "f8", 9)),
    S_ODOM: _HDR + (("child_frame_id", _STR), ("position", "f8", 3), ("orientation", "f8", 4),
                    ("pose_covariance", "f8", 36), ("linear", "f8", 3), ("angular", "f8", 3),
                    ("twist_covariance", "f8", 36)),
    S_TRUTH_CDR: _HDR + (("latitude", "f8", 1), ("longitude", "f8", 1), ("altitude", "f8", 1),
                         ("velocity_ned", "f8", 3), ("orientation", "f8", 4), ("bias_accel", "f8", 3),
                         ("bias_gyro", "f8", 3)),
}

#: decoded columns kept per schema: (name, dtype, count)
CDR_OUT: dict[str, tuple] = {
    S_IMU: (("angular_velocity", "f8", 3), ("linear_acceleration", "f8", 3)),
    S_FIX: (("status", "i1", 1), ("latitude", "f8", 1), ("longitude", "f8", 1), ("altitude", "f8", 1),
            ("position_covariance", "f8", 9), ("position_covariance_type", "u1", 1)),
    S_LOCFIX_ROS: (("latitude", "f8", 1), ("longitude", "f8", 1), ("altitude", "f8", 1),
                   ("position_covariance", "f8", 9), ("position_covariance_type", "u1", 1)),
    S_TWC: (("linear", "f8", 3), ("linear_covariance", "f8", 9)),
    S_TW: (("linear", "f8", 3),),
    S_MAG: (("magnetic_field", "f8", 3),),
    S_ODOM: (("position", "f8", 3), ("orientation", "f8", 4), ("linear", "f8", 3), ("angular", "f8", 3)),
    S_TRUTH_CDR: (("latitude", "f8", 1), ("longitude", "f8", 1), ("altitude", "f8", 1), ("velocity_ned", "f8", 3),
                  ("orientation", "f8", 4), ("bias_accel", "f8", 3), ("bias_gyro", "f8", 3)),
}


#: kept columns that are a part of a wire field: (schema, column) -> (wire field, its elements kept). The
#: velocity's 6x6 twist covariance (288 B a message) is used only for its linear 3x3 block (row-major)
_LIN3 = (0, 1, 2, 6, 7, 8, 12, 13, 14)
CDR_PICK: dict[tuple[str, str], tuple[str, tuple[int, ...]]] = {(S_TWC, "linear_covariance"): ("covariance", _LIN3)}


def _xyz(o, names="xyz"):
    return [float(getattr(o, k)) for k in names]


#: the same columns from an mcap_ros2-decoded message (the reference and the fallback)
ROS2_GET: dict[str, Callable] = {
    S_IMU: lambda m: (_xyz(m.angular_velocity), _xyz(m.linear_acceleration)),
    S_FIX: lambda m: (m.status.status, m.latitude, m.longitude, m.altitude, list(m.position_covariance),
                      m.position_covariance_type),
    S_LOCFIX_ROS: lambda m: (m.latitude, m.longitude, m.altitude, list(m.position_covariance),
                             m.position_covariance_type),
    S_TWC: lambda m: (_xyz(m.twist.twist.linear), [m.twist.covariance[i] for i in _LIN3]),
    S_TW: lambda m: (_xyz(m.twist.linear),),
    S_MAG: lambda m: (_xyz(m.magnetic_field),),
    S_ODOM: lambda m: (_xyz(m.pose.pose.position), _xyz(m.pose.pose.orientation, "xyzw"),
                       _xyz(m.twist.twist.linear), _xyz(m.twist.twist.angular)),
    S_TRUTH_CDR: lambda m: (m.latitude, m.longitude, m.altitude, list(m.velocity_ned), list(m.orientation),
                            list(m.bias_accel), list(m.bias_gyro)),
}
ROS2_STRINGS: dict[str, Callable] = {
    S_ODOM: lambda m: (m.header.frame_id, m.child_frame_id),
    S_LOCFIX_ROS: lambda m: (m.frame_id,),
}

#: schemas whose fields we use are a prefix of the message: any bytes after them are accepted
#: (foxglove_msgs/LocationFix has grown trailing fields, some of variable length)
CDR_PREFIX = frozenset({S_LOCFIX_ROS})


def _ros2_stamp(m) -> tuple[int, int]:
    """(sec, nanosec) of an mcap_ros2-decoded message: header.stamp, or foxglove's timestamp."""
    st = m.header.stamp if hasattr(m, "header") else m.timestamp
    return st.sec, st.nanosec


def _n_strings(name: str) -> int:
    return sum(1 for f in CDR_SPECS[name] if f[1] == _STR)


def _align(pos: int, a: int) -> int:
    rel = pos - 4
    return 4 + (rel + a - 1) // a * a


def cdr_fields(name: str, str_lens: tuple[int, ...], big: bool = False):
    """(names, formats, offsets, size, next string-length offset or None) of ``name`` with the
    given string lengths (each incl. its NUL; fewer lengths than strings: the layout up to the
    next string's length field, whose offset is returned)."""
    bo = ">" if big else "<"
    names, formats, offsets = [], [], []
    pos, si = 4, 0
    for f in CDR_SPECS[name]:
        if f[1] == _STR:
            pos = _align(pos, 4)
            if si == len(str_lens):
                return names, formats, offsets, pos, pos
            names.append(f[0] + "#len")
            formats.append(bo + "u4")
            offsets.append(pos)
            pos += 4
            n = str_lens[si]
            si += 1
            if n > 0:
                names.append(f[0])
                formats.append(f"S{n}")
                offsets.append(pos)
                pos += n
        else:
            dt = np.dtype(bo + f[1]) if np.dtype(f[1]).itemsize > 1 else np.dtype(f[1])
            pos = _align(pos, min(dt.itemsize, 8))
            names.append(f[0])
            formats.append(dt if f[2] == 1 else (dt, f[2]))
            offsets.append(pos)
            pos += dt.itemsize * f[2]
    return names, formats, offsets, pos, None


_MAX_PAD = 8   # trailing padding accepted after the last field (Fast-DDS pads payloads to 4 bytes)


@lru_cache(maxsize=1024)
def _fields(name: str, lens: tuple, big: bool):
    return cdr_fields(name, lens, big)


@lru_cache(maxsize=1024)
def _dtype(name: str, lens: tuple, big: bool, itemsize: int) -> np.dtype:
    names, formats, offsets, _size, _nxt = _fields(name, lens, big)
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": itemsize})


def cdr_decode_rows(name: str, mat: np.ndarray):
    """Vectorised decode of ``mat`` ((k, L) uint8, one CDR payload per row, all of length L).

    Returns (ok (k,) bool, columns {field: (k, ...)} for :data:`CDR_OUT` (parts of a field: :data:`CDR_PICK`)
    plus ``sec``/``nanosec``,
    strings {field: list of distinct values}). Rows that do not fit a layout (other
    encapsulations, strings without NUL, lengths that do not add up) have ok False."""
    k, L = mat.shape
    ok = np.zeros(k, bool)
    cols: dict[str, np.ndarray] = {"sec": np.zeros(k, np.int64), "nanosec": np.zeros(k, np.int64)}
    for f, dt, cnt in CDR_OUT[name]:
        cols[f] = np.zeros((k,) if cnt == 1 else (k, cnt), np.dtype(dt))
    strings: dict[str, set] = {}
    if L < 16 or k == 0:
        return ok, cols, strings
    nstr = _n_strings(name)
    e0, e1 = mat[:, 0], mat[:, 1]
    for big, sel in ((False, (e0 == 0) & (e1 == 1)), (True, (e0 == 0) & (e1 == 0))):
        if sel.all():
            rows = None
        else:
            rows = np.flatnonzero(sel)
            if not len(rows):
                continue
        _split(name, mat, rows, (), big, L, nstr, ok, cols, strings)
    return ok, cols, strings


def _split(name, mat, rows, lens, big, L, nstr, ok, cols, strings):
    sub = mat if rows is None else mat[rows]
    names, formats, offsets, size, nxt = _fields(name, lens, big)
    if len(lens) < nstr:
        if nxt + 4 > L:
            return
        v = np.ascontiguousarray(sub[:, nxt:nxt + 4]).view(">u4" if big else "<u4")[:, 0]
        uniq = np.unique(v)
        for n in uniq.tolist():
            if n > L:
                continue
            if len(uniq) == 1:
                _split(name, mat, rows, lens + (n,), big, L, nstr, ok, cols, strings)
            else:
                r = np.flatnonzero(v == n)
                _split(name, mat, r if rows is None else rows[r], lens + (n,), big, L, nstr, ok, cols, strings)
        return
    if not size <= L or (L >= size + _MAX_PAD and name not in CDR_PREFIX):
        return
    dt = _dtype(name, lens, big, L)
    rec = np.ascontiguousarray(sub).view(dt)[:, 0]
    good = np.ones(len(rec), bool)
    for f in names:
        if f.endswith("#len"):
            continue
        if dt.fields[f][0].kind == "S":
            n = dt.fields[f][0].itemsize
            off = dt.fields[f][1]
            good &= sub[:, off + n - 1] == 0           # NUL-terminated
    if not good.any():
        return
    if not good.all():
        rec = rec[good]
        rows = np.flatnonzero(good) if rows is None else rows[good]
    idx = slice(None) if rows is None else rows
    ok[idx] = True
    cols["sec"][idx] = rec["sec"]
    cols["nanosec"][idx] = rec["nanosec"]
    for f, _dt, _c in CDR_OUT[name]:
        src, pick = CDR_PICK.get((name, f), (f, None))
        cols[f][idx] = rec[src] if pick is None else rec[src][:, pick]
    for f in names:
        if not f.endswith("#len") and dt.fields[f][0].kind == "S":
            s = strings.setdefault(f, set())
            col = rec[f]
            first = col[0]
            vals = [first] if (col == first).all() else np.unique(col).tolist()
            for v in vals[:8]:
                s.add(v.rstrip(b"\0").decode("utf-8", "replace"))
    for f, n in zip((g[0] for g in CDR_SPECS[name] if g[1] == _STR), lens):
        if n == 0:
            strings.setdefault(f, set()).add("")


class _CdrDecoder(_Decoder):
    def __init__(self, name, schema, topic):
        super().__init__(name, schema, topic)
        self._ros2 = None
        self._ros2_failed = False
        self.checked = False
        self.slow = False

    def ros2(self):
        """mcap_ros2 decoder of this channel's schema (None when there is no usable msgdef)."""
        if self._ros2 is None and not self._ros2_failed:
            try:
                if self.schema is None or self.schema.encoding != "ros2msg":
                    raise ValueError("no ros2msg schema")
                from mcap.records import Schema as McapSchema
                from mcap_ros2.decoder import DecoderFactory
                sc = McapSchema(id=self.schema.id, name=self.schema.name, encoding=self.schema.encoding,
                                data=self.schema.data)
                with contextlib.redirect_stderr(io.StringIO()):      # its msgdef parser prints errors
                    self._ros2 = DecoderFactory().decoder_for("cdr", sc)
                if self._ros2 is None:
                    raise ValueError("no decoder")
            except Exception as e:  # noqa: BLE001 - any failure: no reference decoder
                self._ros2_failed = True
                self.bad_why = self.bad_why or f"mcap_ros2 cannot use the schema ({type(e).__name__}: {e})"
        return self._ros2

    def decode_mat(self, mat):
        if self.slow:
            ok = np.zeros(len(mat), bool)
            cols = self._empty(len(mat))
        else:
            ok, cols, strings = cdr_decode_rows(self.name, mat)
            for k, v in strings.items():
                self.strings.setdefault(k, set()).update(v)
            if not self.checked and ok.any():
                self.checked = True
                self._cross_check(mat, ok, cols)
                if self.slow:
                    ok[:] = False
        if not ok.all() and self.ros2() is not None:
            self._slow_rows(mat, ok, cols)
        elif not ok.all() and self.bad_why is None:
            self.bad_why = "payload does not match the message layout"
        cols["stamp"] = cols.pop("sec") * 1_000_000_000 + cols.pop("nanosec")
        return ok, cols

    def _empty(self, k):
        cols = {"sec": np.zeros(k, np.int64), "nanosec": np.zeros(k, np.int64)}
        for f, dt, cnt in CDR_OUT[self.name]:
            cols[f] = np.zeros((k,) if cnt == 1 else (k, cnt), np.dtype(dt))
        return cols

    def _cross_check(self, mat, ok, cols):
        """The first decoded message against mcap_ros2 (a schema with this name but another
        definition would decode differently): on disagreement the channel goes through mcap_ros2."""
        dec = self.ros2()
        if dec is None:
            return
        i = int(np.flatnonzero(ok)[0])
        try:
            m = dec(mat[i].tobytes())
            ref = ROS2_GET[self.name](m)
            st = _ros2_stamp(m)
        except Exception:  # noqa: BLE001 - the reference cannot read it either
            return
        same = st == (int(cols["sec"][i]), int(cols["nanosec"][i]))
        for (f, _dt, _c), v in zip(CDR_OUT[self.name], ref):
            a = np.asarray(cols[f][i], float).ravel()
            b = np.asarray(v, float).ravel()
            same &= a.shape == b.shape and bool(np.all((a == b) | (np.isnan(a) & np.isnan(b))))
        if not same:
            self.slow = True
            self.notes.append("decoded by mcap_ros2 (its schema differs from the standard layout)")

    def _slow_rows(self, mat, ok, cols):
        dec = self._ros2
        get = ROS2_GET[self.name]
        sget = ROS2_STRINGS.get(self.name)
        outs = CDR_OUT[self.name]
        for i in np.flatnonzero(~ok).tolist():
            try:
                m = dec(mat[i].tobytes())
                vals = get(m)
                cols["sec"][i], cols["nanosec"][i] = _ros2_stamp(m)
                for (f, _dt, _c), v in zip(outs, vals):
                    cols[f][i] = v
                strs = sget(m) if sget is not None else (m.header.frame_id,)
                for f, v in zip(("frame_id", "child_frame_id"), strs):
                    s = self.strings.setdefault(f, set())
                    if len(s) < 8:
                        s.add(v)
                ok[i] = True
            except Exception as e:  # noqa: BLE001 - a message the reference decoder rejects
                self.bad_why = self.bad_why or f"{type(e).__name__}: {e}"
