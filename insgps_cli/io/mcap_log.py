"""MCAP (ROS 2 CDR + JSON) writer and reader for :class:`insgps_cli.log.Log`.

File layout written by :func:`write_mcap` (see ``formats/README.md``):

=================  ==============================================  ================================
topic              schema (encoding)                               content
=================  ==============================================  ================================
``/imu/data``      ``sensor_msgs/msg/Imu`` (ros2msg / cdr)         gyro/accel in FLU (REP-103/145),
                                                                   frame_id ``imu_link``, no
                                                                   orientation (cov[0] = -1)
``/gps/fix``       ``sensor_msgs/msg/NavSatFix``                   lat/lon deg, h ellipsoidal m,
                                                                   covariance ENU row-major m^2
``/gps/vel``       ``geometry_msgs/msg/TwistWithCovarianceStamped``linear = ENU velocity m/s,
                                                                   cov 6x6, ENU 3x3 block
``/imu/mag``       ``sensor_msgs/msg/MagneticField``               FLU, tesla
``/insgps/truth``  ``insgps.Truth`` (jsonschema / json)            NED/FRD, see the JSON Schema
=================  ==============================================  ================================

header.stamp = log_time = publish_time = ``t0_ns + round(t * 1e9)``; metadata record ``insgps``
carries t0_ns, time_base, imu_sampling and Log.meta. Time values therefore round-trip to the
nearest nanosecond.

Speed: the container is written by a small vectorised MCAP writer of our own (:func:`_write_container`,
records built with numpy, chunks zstd-compressed in a thread pool) that produces the same records as
``mcap.writer.Writer`` (chunked, message indexes, chunk indexes, statistics, summary offsets, CRCs);
``engine="mcap"`` uses ``mcap.writer.Writer.add_message`` instead (slower; used as a cross-check).
JSON numbers are written in the fixed-width form of ``'% .16e'`` (17 significant digits, lossless),
so every truth payload has the same length and both encoding and decoding are vectorised.

The reader picks channels by schema name, decodes fixed-layout CDR with numpy (falling back to
``mcap_ros2`` per message) and converts FLU->FRD, ENU->NED.
"""

from __future__ import annotations

import json
import math
import os
import re
import struct
import zlib
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import LogError, OutputError
from ..log import Gps, Imu, Log, Mag, Truth
from .atomic import atomic_output
from .formats import json_schema_text, ros2_msgdef
from .formats import json_default as _jsonable

try:
    from importlib.metadata import version as _pkg_version

    _VERSION = _pkg_version("insgps")
except Exception:  # pragma: no cover - not installed
    _VERSION = "0.0.0"

LIBRARY = f"insgps {_VERSION}"
PROFILE = "ros2"

SCHEMA_IMU = "sensor_msgs/msg/Imu"
SCHEMA_FIX = "sensor_msgs/msg/NavSatFix"
SCHEMA_VEL = "geometry_msgs/msg/TwistWithCovarianceStamped"
SCHEMA_MAG = "sensor_msgs/msg/MagneticField"
SCHEMA_TRUTH = "insgps.Truth"

TOPIC_IMU, FRAME_IMU = "/imu/data", "imu_link"
TOPIC_FIX, FRAME_FIX = "/gps/fix", "gps"
TOPIC_VEL, FRAME_VEL = "/gps/vel", "enu"
TOPIC_MAG, FRAME_MAG = "/imu/mag", "imu_link"
TOPIC_TRUTH, FRAME_TRUTH = "/insgps/truth", "ned"

CHUNK_SIZE = 1024 * 1024
ZSTD_LEVEL = 3

#: FRD <-> FLU (its own inverse): (x, -y, -z)
_FLIP = np.array([1.0, -1.0, -1.0])
#: NED <-> ENU permutation matrix T (its own inverse): v_enu = T v_ned, P_enu = T P_ned T^T
_T_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def ned_to_enu(v):
    """(..., 3) NED -> ENU (E, N, -D); also ENU -> NED."""
    v = np.asarray(v, dtype=float)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def cov_ned_to_enu(p):
    """(..., 3, 3) covariance NED -> ENU (T P T^T, T the NED/ENU permutation); also ENU -> NED."""
    p = np.asarray(p, dtype=float)
    return _T_NED_ENU @ p @ _T_NED_ENU.T


# =================================================================================================
# Vectorised ROS 2 CDR (XCDR1, little-endian) of fixed-layout messages.
#
# A message whose only variable-length member is header.frame_id has one fixed byte layout per
# frame_id length, so a whole channel is one numpy structured array. Layout (APIS.md B6): 4-byte
# encapsulation header 00 01 00 00; int32 sec, uint32 nanosec, uint32 string length (incl. NUL),
# the frame_id bytes and NUL; then each primitive aligned to its own size *relative to byte 4*.
# No trailing padding.
# =================================================================================================

ENCAPSULATION_LE = b"\x00\x01\x00\x00"

#: Body of each supported message after ``std_msgs/Header``: (field, primitive dtype, count).
BODIES: dict[str, tuple] = {
    "sensor_msgs/msg/Imu": (
        ("orientation", "<f8", 4),            # x, y, z, w
        ("orientation_covariance", "<f8", 9),
        ("angular_velocity", "<f8", 3),
        ("angular_velocity_covariance", "<f8", 9),
        ("linear_acceleration", "<f8", 3),
        ("linear_acceleration_covariance", "<f8", 9),
    ),
    "sensor_msgs/msg/NavSatFix": (
        ("status", "<i1", 1),
        ("service", "<u2", 1),
        ("latitude", "<f8", 1),
        ("longitude", "<f8", 1),
        ("altitude", "<f8", 1),
        ("position_covariance", "<f8", 9),
        ("position_covariance_type", "<u1", 1),
    ),
    "geometry_msgs/msg/TwistWithCovarianceStamped": (
        ("linear", "<f8", 3),
        ("angular", "<f8", 3),
        ("covariance", "<f8", 36),
    ),
    "sensor_msgs/msg/MagneticField": (
        ("magnetic_field", "<f8", 3),
        ("magnetic_field_covariance", "<f8", 9),
    ),
}


@lru_cache(maxsize=None)
def layout(schema_name: str, frame_len: int) -> np.dtype:
    """Structured dtype of one CDR payload of ``schema_name`` whose frame_id has ``frame_len``
    bytes (without the NUL). Field names: ``encap``, ``sec``, ``nanosec``, ``frame_len``,
    ``frame_id`` and those of :data:`BODIES`."""
    names = ["encap", "sec", "nanosec", "frame_len", "frame_id"]
    formats: list = [("u1", 4), "<i4", "<u4", "<u4", f"S{frame_len + 1}"]
    offsets = [0, 4, 8, 12, 16]
    pos = 16 + frame_len + 1
    for name, dt, count in BODIES[schema_name]:
        a = np.dtype(dt).itemsize
        rel = pos - 4
        rel = (rel + a - 1) // a * a
        pos = rel + 4
        names.append(name)
        formats.append(dt if count == 1 else (dt, count))
        offsets.append(pos)
        pos += a * count
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": pos})


def new_payloads(schema_name: str, frame_id: str, n: int, stamp_ns: np.ndarray) -> np.ndarray:
    """Zeroed structured array of ``n`` payloads with header filled (``stamp_ns``: int64 ns >= 0)."""
    fid = frame_id.encode("utf-8")
    arr = np.zeros(n, dtype=layout(schema_name, len(fid)))
    arr["encap"] = np.frombuffer(ENCAPSULATION_LE, np.uint8)
    arr["sec"] = stamp_ns // 1_000_000_000
    arr["nanosec"] = stamp_ns % 1_000_000_000
    arr["frame_len"] = len(fid) + 1
    arr["frame_id"] = fid
    return arr


def view_payloads(schema_name: str, mat: np.ndarray) -> np.ndarray | None:
    """Interpret an ``(n, P)`` uint8 matrix of equal-length payloads as structured CDR records.

    Returns None when the layout does not fit (big-endian encapsulation, differing frame_id
    lengths, size mismatch); the caller then decodes message by message."""
    n, p = mat.shape
    if n == 0 or p < 16:
        return None
    if not (mat[:, :4] == np.frombuffer(ENCAPSULATION_LE, np.uint8)).all():
        return None
    flen = np.ascontiguousarray(mat[:, 12:16]).view("<u4")[:, 0]
    if not (flen == flen[0]).all() or flen[0] < 1:
        return None
    dt = layout(schema_name, int(flen[0]) - 1)
    if dt.itemsize != p:
        return None
    return np.ascontiguousarray(mat).view(dt)[:, 0]


def stamps_ns(rec: np.ndarray) -> np.ndarray:
    """header.stamp of structured CDR records as int64 ns."""
    return rec["sec"].astype(np.int64) * 1_000_000_000 + rec["nanosec"].astype(np.int64)


# =================================================================================================
# Fixed-width decimal text of float64 / uint columns, vectorised (for the JSON truth channel).
#
# Floats are written exactly as Python's ``'% .16e' % x`` (sign or space, 17 significant digits,
# 2- or 3-digit exponent; ``null`` right-aligned for non-finite values): lossless, valid JSON and
# of constant width, so every truth message has the same length. The digits come from an 80-bit
# long-double product x * 10^k (error < 0.011 units of the 17th digit); the few values that lie
# within 0.02 units of a rounding tie are re-formatted by Python, so the text is always the
# correctly rounded one. Without an 80-bit long double everything goes through Python.
# =================================================================================================
_HAVE_LD = np.finfo(np.longdouble).nmant >= 63
_P10_OFF = 400
_PW17 = 10 ** np.arange(16, -1, -1, dtype=np.int64)
_SP, _MINUS, _PLUS, _DOT, _E, _ZERO = (ord(c) for c in " -+.e0")


@lru_cache(maxsize=1)
def _pow10() -> np.ndarray:
    """10^k as long double for k in [-400, 400] (correctly rounded by strtold)."""
    return np.array([np.longdouble(f"1e{k}") for k in range(-_P10_OFF, _P10_OFF + 1)])


def _e16_text(v: float, big: bool) -> str:
    if not math.isfinite(v):
        return "null".rjust(24 if big else 23)
    t = "% .16e" % v
    if big and len(t) == 23:          # 2-digit exponent in a 3-digit column: zero-pad (e+05 -> e+005)
        t = t[:21] + "0" + t[21:]
    return t


def _python_e16(x: np.ndarray, big: bool) -> np.ndarray:
    rows = [_e16_text(v, big) for v in x.tolist()]
    return np.frombuffer("".join(rows).encode("ascii"), np.uint8).reshape(len(rows), 24 if big else 23)


def format_e16(x) -> np.ndarray:
    """(n,) float64 -> (n, W) uint8 ASCII, each row ``'% .16e' % x`` (``null`` right-aligned for
    nan/inf). W = 23 when every finite exponent has 2 digits, else 24 (3-digit exponents are
    zero-padded, e.g. ``e+005``, valid JSON)."""
    x = np.ascontiguousarray(x, dtype=np.float64).reshape(-1)
    n = len(x)
    fin = np.isfinite(x)
    a = np.where(fin, np.abs(x), 0.0)
    nz = a > 0
    e = np.zeros(n, np.int64)
    if nz.any():
        e[nz] = np.floor(np.log10(a[nz])).astype(np.int64)
    if not _HAVE_LD:
        return _python_e16(x, bool((np.abs(e[fin]) >= 100).any()))
    p10 = _pow10()
    ald = a.astype(np.longdouble)
    for _ in range(4):
        y = ald * p10[_P10_OFF + 16 - e]
        m = np.rint(y).astype(np.int64)
        hi = m >= 10 ** 17
        lo = nz & (m < 10 ** 16)
        if not (hi.any() or lo.any()):
            break
        e = e + hi - lo
    # distance of y from its rounded value; within 0.02 of a tie the long-double error (< 0.011)
    # could flip the rounding: those few values are formatted by Python (correctly rounded)
    near_tie = fin & (np.abs((y - m.astype(np.longdouble)).astype(np.float64)) > 0.48)
    big = bool((np.abs(e[fin]) >= 100).any())
    w = 24 if big else 23
    out = np.empty((w, n), np.uint8)          # filled column by column, transposed at the end
    out[0] = np.where(np.signbit(x), _MINUS, _SP)
    hi = (m // 1_000_000_000).astype(np.uint32)
    lo = (m % 1_000_000_000).astype(np.uint32)
    ten = np.uint32(10)
    # digit j of the 17 goes to column 1 (j = 0) or 2 + j (j >= 1)
    for r, js in ((lo, range(16, 7, -1)), (hi, range(7, -1, -1))):
        for j in js:
            q = r // ten
            out[1 if j == 0 else 2 + j] = (r - q * ten) + _ZERO
            r = q
    out[2] = _DOT
    out[19] = _E
    out[20] = np.where(e < 0, _MINUS, _PLUS)
    ae = np.abs(e)
    if big:
        out[21] = ae // 100 % 10 + _ZERO
    out[w - 2] = ae // 10 % 10 + _ZERO
    out[w - 1] = ae % 10 + _ZERO
    out = np.ascontiguousarray(out.T)
    if near_tie.any():
        out[near_tie] = _python_e16(x[near_tie], big)
    if not fin.all():
        out[~fin] = np.frombuffer(b"null".rjust(w), np.uint8)
    return out


def parse_e16(cols: np.ndarray) -> np.ndarray | None:
    """Inverse of :func:`format_e16` on an (n, W) uint8 block; None if any row has another form."""
    n, w = cols.shape
    if w not in (23, 24):
        return None
    null = (cols == np.frombuffer(b"null".rjust(w), np.uint8)).all(axis=1)
    c = cols[~null] if null.any() else cols
    dg = np.concatenate([c[:, 1:2], c[:, 3:19], c[:, 21:w]], axis=1) - np.uint8(_ZERO)   # uint8 wraps
    ok = (((c[:, 0] == _SP) | (c[:, 0] == _MINUS)).all() and (c[:, 2] == _DOT).all() and (c[:, 19] == _E).all()
          and ((c[:, 20] == _PLUS) | (c[:, 20] == _MINUS)).all() and (dg <= 9).all())
    if not ok:
        return None
    f = dg.astype(np.float64)
    hi = f[:, :8] @ (10.0 ** np.arange(7, -1, -1))        # exact: < 1e8
    lo = f[:, 8:17] @ (10.0 ** np.arange(8, -1, -1))      # exact: < 1e9
    m = hi.astype(np.int64) * 1_000_000_000 + lo.astype(np.int64)
    e = (f[:, 17:] @ (10.0 ** np.arange(w - 22, -1, -1))).astype(np.int64)
    e = np.where(c[:, 20] == _MINUS, -e, e)
    if _HAVE_LD:
        v = (m.astype(np.longdouble) * _pow10()[_P10_OFF + e - 16]).astype(np.float64)
    else:
        v = np.array([float(f"{mi}e{ei - 16}") for mi, ei in zip(m.tolist(), e.tolist())])
    v = np.where(c[:, 0] == _MINUS, -v, v)
    if not null.any():
        return v
    out = np.full(n, np.nan)
    out[~null] = v
    return out


def format_uint(v, width: int) -> np.ndarray:
    """(n,) non-negative ints -> (n, width) uint8, right-aligned decimal, space padded."""
    v = np.asarray(v, dtype=np.int64)
    if (v < 0).any() or (v >= 10 ** width).any():
        raise ValueError(f"integer out of range for width {width}")
    pw = 10 ** np.arange(width - 1, -1, -1, dtype=np.int64)
    d = (v[:, None] // pw) % 10
    lead = np.cumsum(d, axis=1) == 0
    lead[:, -1] = False
    return np.where(lead, _SP, d + _ZERO).astype(np.uint8)


def parse_uint(cols: np.ndarray) -> np.ndarray | None:
    """Inverse of :func:`format_uint`; None when a row is not spaces followed by digits."""
    isd = (cols >= _ZERO) & (cols <= _ZERO + 9)
    iss = cols == _SP
    if not (isd | iss).all() or not isd[:, -1].all():
        return None
    if (np.diff(isd.astype(np.int8), axis=1) < 0).any():   # a space after a digit
        return None
    d = np.where(isd, cols.astype(np.int64) - _ZERO, 0)
    pw = 10 ** np.arange(cols.shape[1] - 1, -1, -1, dtype=np.int64)
    return (d * pw).sum(axis=1)


# =================================================================================================
# JSON truth payloads (fixed width)
# =================================================================================================
def _truth_fields(tr: Truth) -> list[tuple[tuple[str, ...], str, np.ndarray]]:
    """(JSON path, kind, column) in payload order; kind 'f' = float, 'u10'/'u9' = uint width."""
    f = [(("latitude",), "f", np.degrees(tr.lat)), (("longitude",), "f", np.degrees(tr.lon)),
         (("altitude",), "f", np.asarray(tr.h, float))]
    v = np.asarray(tr.vel, float)
    f += [(("velocity_ned", k), "f", v[:, i]) for i, k in enumerate(("north", "east", "down"))]
    q = np.asarray(tr.quat, float)
    f += [(("orientation", k), "f", q[:, i]) for i, k in enumerate("wxyz")]
    for name, b in (("bias_accel", tr.bias_accel), ("bias_gyro", tr.bias_gyro)):
        if b is not None:
            b = np.asarray(b, float)
            f += [((name, k), "f", b[:, i]) for i, k in enumerate("xyz")]
    return f


def encode_truth_json(tr: Truth, stamp_ns: np.ndarray) -> np.ndarray:
    """(L, P) uint8: one ``insgps.Truth`` JSON text per row, all of equal length P (fixed-width
    numbers, see :func:`format_e16`). lat/lon written in degrees, everything else as in Log."""
    n = len(tr.t)
    pieces: list = []   # literal bytes or (n, w) uint8 blocks
    pieces.append(b'{"timestamp":{"sec":')
    pieces.append(format_uint(stamp_ns // 1_000_000_000, 10))
    pieces.append(b',"nsec":')
    pieces.append(format_uint(stamp_ns % 1_000_000_000, 9))
    pieces.append(b"}")
    open_obj = None
    for path, _kind, col in _truth_fields(tr):
        if len(path) == 1:
            if open_obj:
                pieces.append(b"}")
                open_obj = None
            pieces.append(b',"%s":' % path[0].encode())
        else:
            if open_obj != path[0]:
                if open_obj:
                    pieces.append(b"}")
                pieces.append(b',"%s":{"%s":' % (path[0].encode(), path[1].encode()))
                open_obj = path[0]
            else:
                pieces.append(b',"%s":' % path[1].encode())
        pieces.append(format_e16(col))
    pieces.append(b"}}" if open_obj else b"}")
    width = sum(len(p) if isinstance(p, bytes) else p.shape[1] for p in pieces)
    out = np.empty((n, width), np.uint8)
    pos = 0
    for p in pieces:
        if isinstance(p, bytes):
            out[:, pos:pos + len(p)] = np.frombuffer(p, np.uint8)
            pos += len(p)
        else:
            out[:, pos:pos + p.shape[1]] = p
            pos += p.shape[1]
    return out


_JSON_TOKEN = re.compile(rb'\s*(?:"((?:[^"\\]|\\.)*)"\s*:|(-?[0-9][0-9.eE+-]*|null)|([{}\[\],]))')


def _json_spans(first: bytes):
    """Number spans of a flat-object JSON text: list of (path, start, end); None if unsupported."""
    spans, stack, key, pos = [], [], None, 0
    while pos < len(first):
        m = _JSON_TOKEN.match(first, pos)
        if m is None:
            return None if first[pos:].strip() else spans
        k, num, punct = m.groups()
        if k is not None:
            key = k.decode()
        elif num is not None:
            if key is None:
                return None
            start = m.start(2)
            while start > 0 and first[start - 1:start] in (b" ",):
                start -= 1
            spans.append((tuple(stack + [key]), start, m.end(2)))
            key = None
        elif punct == b"{":
            if key is not None:
                stack.append(key)
            key = None
        elif punct == b"}":
            if stack:
                stack.pop()
        elif punct == b"[":
            return None
        pos = m.end()
    return spans


@lru_cache(maxsize=16)
def _json_spans_cached(first: bytes):
    return _json_spans(first)


def decode_json_block(mat: np.ndarray, first: bytes | None = None) -> dict[tuple[str, ...], np.ndarray] | None:
    """Vectorised decode of equal-length JSON payloads written with fixed-width numbers
    (:func:`encode_truth_json`): {path: float64 column}. None when the layout does not fit
    (different literal bytes between rows, other number forms, arrays): use :func:`_decode_json_list`.

    ``first``: the reference payload whose layout every row must have (default: the first row),
    e.g. the channel's first message when a channel is decoded block by block."""
    if first is None:
        first = mat[0].tobytes()
    if len(first) != mat.shape[1]:
        return None
    spans = _json_spans_cached(first)
    if not spans:
        return None
    mask = np.ones(mat.shape[1], bool)
    out: dict = {}
    e16: dict[int, list] = {}          # width -> [(path, start, end)]: parsed together
    for path, s, e in spans:
        mask[s:e] = False
        out[path] = None
        if e - s in (23, 24) and (first[e - 4:e] == b"null" or b"e" in first[s:e]):
            e16.setdefault(e - s, []).append((path, s, e))
        else:
            v = parse_uint(mat[:, s:e])
            if v is None:
                return None
            out[path] = v
    n = mat.shape[0]
    for w, grp in e16.items():
        block = np.empty((len(grp), n, w), np.uint8)
        for i, (_p, s, e) in enumerate(grp):
            block[i] = mat[:, s:e]
        v = parse_e16(block.reshape(-1, w))        # row by row: the same numbers as field by field
        if v is None:
            return None
        v = v.reshape(len(grp), n)
        for i, (path, _s, _e) in enumerate(grp):
            out[path] = v[i]
    if not (mat[:, mask] == np.frombuffer(first, np.uint8)[mask]).all():
        return None
    return out


def _decode_json_list(payloads: list[bytes]) -> dict[tuple[str, ...], np.ndarray]:
    """Generic JSON decode (one json.loads of all payloads): {path: column} for every numeric
    leaf found in the first message (missing/null -> NaN; integers stay exact as int64 when they
    are all integers)."""
    objs = json.loads(b"[" + b",".join(payloads) + b"]")
    if not objs or not all(isinstance(o, dict) for o in objs):
        raise ValueError("JSON messages are not objects")
    paths: list[tuple[str, ...]] = []

    def walk(o, pre):
        for k, v in o.items():
            if isinstance(v, dict):
                walk(v, pre + (k,))
            elif isinstance(v, (int, float)) and not isinstance(v, bool) or v is None:
                paths.append(pre + (k,))
    walk(objs[0], ())

    def get(o, path):
        for k in path:
            if not isinstance(o, dict) or k not in o:
                return None
            o = o[k]
        return o
    out = {}
    for p in paths:
        vals = [get(o, p) for o in objs]
        if all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
            out[p] = np.array(vals, dtype=np.int64)
        else:
            out[p] = np.array([np.nan if v is None or isinstance(v, (bool, str, list, dict)) else v
                               for v in vals], dtype=np.float64)
    return out


# =================================================================================================
# Vectorised MCAP container writer
# =================================================================================================
_MAGIC = b"\x89MCAP0\r\n"
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 1, 2, 3, 4, 5, 6
_OP_MESSAGE_INDEX, _OP_CHUNK_INDEX, _OP_STATISTICS, _OP_METADATA = 7, 8, 11, 12
_OP_METADATA_INDEX, _OP_SUMMARY_OFFSET, _OP_DATA_END = 13, 14, 15
_MSG_HDR = np.dtype([("op", "u1"), ("len", "<u8"), ("ch", "<u2"), ("seq", "<u4"), ("log", "<u8"),
                     ("pub", "<u8")])   # packed: 31 bytes


def _rec(op: int, body: bytes) -> bytes:
    return struct.pack("<BQ", op, len(body)) + body


def _s(x: str) -> bytes:
    b = x.encode("utf-8")
    return struct.pack("<I", len(b)) + b


def _map(d: dict[str, str]) -> bytes:
    body = b"".join(_s(k) + _s(v) for k, v in d.items())
    return struct.pack("<I", len(body)) + body


def _schema_rec(sid: int, name: str, encoding: str, data: bytes) -> bytes:
    return _rec(_OP_SCHEMA, struct.pack("<H", sid) + _s(name) + _s(encoding) + struct.pack("<I", len(data)) + data)


def _channel_rec(cid: int, sid: int, topic: str, enc: str, meta: dict[str, str]) -> bytes:
    return _rec(_OP_CHANNEL, struct.pack("<HH", cid, sid) + _s(topic) + _s(enc) + _map(meta))


def _compress(raw: bytes) -> bytes:
    import zstandard
    return zstandard.ZstdCompressor(level=ZSTD_LEVEL).compress(raw)


def _write_container(f, schemas: list[tuple[str, str, bytes]],
                     channels: list[tuple[int, str, str, dict[str, str]]],
                     metadata: list[tuple[str, dict[str, str]]],
                     streams: list[tuple[np.ndarray, np.ndarray]],
                     chunk_size: int = CHUNK_SIZE, workers: int | None = None) -> None:
    """Write a complete chunked, zstd-compressed, indexed MCAP file to binary stream ``f``.

    ``schemas``: (name, encoding, data), ids 1..; ``channels``: (schema_id, topic, message
    encoding, metadata), ids 1..; ``streams[i]``: (log_time int64 ns (n,), payloads (n, P) uint8)
    of channel i+1. Messages are merged in log_time order (ties: channel order, then input
    order); publish_time = log_time; sequence = index within the channel. Schema, channel and
    metadata records precede the first chunk, so a truncated file still has them.
    """
    out = [_MAGIC, _rec(_OP_HEADER, _s(PROFILE) + _s(LIBRARY))]
    for sid, (name, enc, data) in enumerate(schemas, 1):
        out.append(_schema_rec(sid, name, enc, data))
    for cid, (sid, topic, enc, meta) in enumerate(channels, 1):
        out.append(_channel_rec(cid, sid, topic, enc, meta))
    pos = sum(len(b) for b in out)
    meta_idx = []
    for name, d in metadata:
        r = _rec(_OP_METADATA, _s(name) + _map(d))
        meta_idx.append((pos, len(r), name))
        out.append(r)
        pos += len(r)
    head = b"".join(out)
    f.write(head)
    crc = zlib.crc32(head)

    # ---- per-channel record blobs, merged order ----
    lens, logs, chans, seqs = [], [], [], []
    parts: list[bytes] = []
    for cid, (lt, pay) in enumerate(streams, 1):
        n = len(lt)
        if n == 0:
            continue
        p = pay.shape[1]
        rec = np.empty(n, dtype=np.dtype([("h", _MSG_HDR), ("d", "u1", (p,))]))
        rec["h"]["op"] = _OP_MESSAGE
        rec["h"]["len"] = 22 + p
        rec["h"]["ch"] = cid
        rec["h"]["seq"] = np.arange(n) % (1 << 32)
        rec["h"]["log"] = lt
        rec["h"]["pub"] = lt
        rec["d"] = pay
        blob = rec.tobytes()
        r = 31 + p
        parts.extend([blob[i:i + r] for i in range(0, n * r, r)])
        lens.append(np.full(n, r, np.int64))
        logs.append(np.asarray(lt, np.int64))
        chans.append(np.full(n, cid, np.int64))
        seqs.append(np.arange(n))
    if parts:
        lens_a, logs_a, chans_a = np.concatenate(lens), np.concatenate(logs), np.concatenate(chans)
        order = np.lexsort((np.concatenate(seqs), chans_a, logs_a))
        if len(order) > 1:
            from operator import itemgetter
            parts = list(itemgetter(*order.tolist())(parts))
        lens_a, logs_a, chans_a = lens_a[order], logs_a[order], chans_a[order]
        cum = np.cumsum(lens_a)
    else:
        cum = np.zeros(0, np.int64)
    # greedy chunks: close a chunk once its size exceeds chunk_size (as mcap.writer.Writer)
    bounds, s, total = [], 0, len(cum)
    while s < total:
        base = cum[s - 1] if s else 0
        e = int(np.searchsorted(cum, base + chunk_size, side="right")) + 1
        e = min(max(e, s + 1), total)
        bounds.append((s, e))
        s = e

    chunk_indexes = []
    stats_counts = {cid: 0 for cid in range(1, len(channels) + 1)}
    for cid, (lt, _p) in enumerate(streams, 1):
        stats_counts[cid] = len(lt)
    workers = workers or min(4, os.cpu_count() or 1)
    batch = max(2 * workers, 8)
    with ThreadPoolExecutor(max_workers=workers) as pool:
        for b0 in range(0, len(bounds), batch):
            bb = bounds[b0:b0 + batch]
            raws = [b"".join(parts[s:e]) for s, e in bb]
            comps = list(pool.map(_compress, raws))
            for (s, e), raw, comp in zip(bb, raws, comps):
                t0, t1 = int(logs_a[s:e].min()), int(logs_a[s:e].max())
                body = (struct.pack("<QQQI", t0, t1, len(raw), zlib.crc32(raw)) + _s("zstd")
                        + struct.pack("<Q", len(comp)))
                chunk = struct.pack("<BQ", _OP_CHUNK, len(body) + len(comp)) + body
                chunk_start = pos
                f.write(chunk)
                f.write(comp)
                crc = zlib.crc32(comp, zlib.crc32(chunk, crc))
                chunk_len = len(chunk) + len(comp)
                pos += chunk_len
                # message indexes, one per channel present in the chunk (ascending channel id)
                off = cum[s:e] - lens_a[s:e] - (cum[s - 1] if s else 0)
                ch = chans_a[s:e]
                lt = logs_a[s:e]
                mi_offsets, mi = {}, []
                mi_pos = pos
                for cid in np.unique(ch).tolist():
                    sel = ch == cid
                    pairs = np.empty((int(sel.sum()), 2), "<u8")
                    pairs[:, 0] = lt[sel]
                    pairs[:, 1] = off[sel]
                    pb = pairs.tobytes()
                    r = _rec(_OP_MESSAGE_INDEX, struct.pack("<HI", cid, len(pb)) + pb)
                    mi_offsets[cid] = mi_pos
                    mi_pos += len(r)
                    mi.append(r)
                mib = b"".join(mi)
                f.write(mib)
                crc = zlib.crc32(mib, crc)
                pos += len(mib)
                chunk_indexes.append((t0, t1, chunk_start, chunk_len, mi_offsets, len(mib), len(comp), len(raw)))
            del raws, comps

    # ---- data end, summary, footer ----
    de = _rec(_OP_DATA_END, struct.pack("<I", crc))
    f.write(de)
    pos += len(de)
    summary_start = pos
    groups = []
    g = [_schema_rec(sid, n, e, d) for sid, (n, e, d) in enumerate(schemas, 1)]
    groups.append((_OP_SCHEMA, b"".join(g)))
    g = [_channel_rec(cid, sid, t, e, m) for cid, (sid, t, e, m) in enumerate(channels, 1)]
    groups.append((_OP_CHANNEL, b"".join(g)))
    n_msgs = int(total)
    cmc = b"".join(struct.pack("<HQ", cid, c) for cid, c in stats_counts.items())
    st = struct.pack("<QHIIII", n_msgs, len(schemas), len(channels), 0, len(metadata), len(bounds))
    st += struct.pack("<QQ", int(logs_a.min()) if n_msgs else 0, int(logs_a.max()) if n_msgs else 0)
    st += struct.pack("<I", len(cmc)) + cmc
    groups.append((_OP_STATISTICS, _rec(_OP_STATISTICS, st)))
    g = []
    for t0, t1, cs, cl, mio, mil, csz, usz in chunk_indexes:
        mo = b"".join(struct.pack("<HQ", c, o) for c, o in mio.items())
        g.append(_rec(_OP_CHUNK_INDEX, struct.pack("<QQQQ", t0, t1, cs, cl) + struct.pack("<I", len(mo)) + mo
                      + struct.pack("<Q", mil) + _s("zstd") + struct.pack("<QQ", csz, usz)))
    groups.append((_OP_CHUNK_INDEX, b"".join(g)))
    g = [_rec(_OP_METADATA_INDEX, struct.pack("<QQ", o, ln) + _s(name)) for o, ln, name in meta_idx]
    groups.append((_OP_METADATA_INDEX, b"".join(g)))
    summary, offsets = b"", b""
    for op, data in groups:
        if not data:
            continue
        offsets += _rec(_OP_SUMMARY_OFFSET, struct.pack("<BQQ", op, summary_start + len(summary), len(data)))
        summary += data
    summary_offset_start = summary_start + len(summary)
    summary += offsets
    footer_head = struct.pack("<BQQQ", _OP_FOOTER, 20, summary_start, summary_offset_start)
    summary_crc = zlib.crc32(footer_head, zlib.crc32(summary))
    f.write(summary)
    f.write(footer_head + struct.pack("<I", summary_crc))
    f.write(_MAGIC)


def _write_container_mcap(f, schemas, channels, metadata, streams, chunk_size: int = CHUNK_SIZE) -> None:
    """Same content through ``mcap.writer.Writer.add_message`` (reference/cross-check; slower)."""
    from mcap.writer import CompressionType, Writer
    w = Writer(f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
    w.start(profile=PROFILE, library=LIBRARY)
    for name, enc, data in schemas:
        w.register_schema(name, enc, data)
    for sid, topic, enc, meta in channels:
        w.register_channel(topic, enc, sid, meta)
    for name, d in metadata:
        w.add_metadata(name, d)
    logs = [(np.asarray(lt, np.int64), cid, np.arange(len(lt))) for cid, (lt, _p) in enumerate(streams, 1)]
    if logs:
        lt_all = np.concatenate([a for a, _c, _i in logs])
        ch_all = np.concatenate([np.full(len(a), c) for a, c, _i in logs])
        ix_all = np.concatenate([i for _a, _c, i in logs])
        order = np.lexsort((ix_all, ch_all, lt_all))
        add = w.add_message
        for k in order.tolist():
            cid, i = int(ch_all[k]), int(ix_all[k])
            t = int(lt_all[k])
            add(cid, log_time=t, data=streams[cid - 1][1][i].tobytes(), publish_time=t, sequence=i)
    w.finish()


# =================================================================================================
# Log -> MCAP
# =================================================================================================
def _stamps(t: np.ndarray, t0_ns: int, what: str) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    if not np.isfinite(t).all():
        raise OutputError(f"cannot write {what}: non-finite time stamps")
    ns = np.rint(t * 1e9).astype(np.int64) + np.int64(t0_ns)
    if len(ns) and ns.min() < 0:
        raise OutputError(f"cannot write {what}: time stamps before the epoch (t0_ns + t < 0)")
    return ns


def _dumps(o) -> str:
    return json.dumps(o, sort_keys=True, separators=(",", ":"), default=_jsonable, allow_nan=True)


def log_metadata(log: Log) -> dict[str, str]:
    """The ``insgps`` metadata record (string values): scenario, preset, seed, t0_ns, time_base,
    imu_sampling, lever_arm (JSON), meta (JSON of the remaining Log.meta keys)."""
    meta = dict(log.meta)
    d = {"format_version": "1", "t0_ns": str(int(log.t0_ns)), "time_base": str(log.time_base),
         "imu_sampling": log.imu.sampling}
    for k in ("scenario", "preset"):
        if k in meta:
            d[k] = str(meta.pop(k))
    for k in ("seed", "lever_arm"):
        if k in meta:
            d[k] = _dumps(meta.pop(k))
    d["meta"] = _dumps(meta)
    return dict(sorted(d.items()))


def encode_log(log: Log):
    """Log -> (schemas, channels, metadata, streams) for :func:`_write_container`.

    Conversions: body FRD -> FLU (x, -y, -z); NED -> ENU (E, N, -D) for positions'
    covariances and velocities; lat/lon rad -> deg."""
    schemas: list = []
    channels: list = []
    streams: list = []

    def add(schema_name, encoding, schema_data, topic, msg_enc, ch_meta, lt, pay):
        schemas.append((schema_name, encoding, schema_data))
        channels.append((len(schemas), topic, msg_enc, ch_meta))
        streams.append((lt, pay.view(np.uint8).reshape(len(lt), -1) if pay.dtype.names else pay))

    t0 = int(log.t0_ns)
    imu = log.imu
    n = len(imu.t)
    ns = _stamps(imu.t, t0, "IMU")
    rec = new_payloads(SCHEMA_IMU, FRAME_IMU, n, ns)
    rec["orientation"][:, 3] = 1.0
    rec["orientation_covariance"][:, 0] = -1.0       # REP-145: orientation not provided
    rec["angular_velocity"] = np.asarray(imu.gyro, float) * _FLIP
    rec["linear_acceleration"] = np.asarray(imu.accel, float) * _FLIP
    add(SCHEMA_IMU, "ros2msg", ros2_msgdef(SCHEMA_IMU).encode(), TOPIC_IMU, "cdr",
        {"sampling": imu.sampling, "frame": "FLU"}, ns, rec)

    gps = log.gps
    if gps is not None and len(gps.t):
        m = len(gps.t)
        ns = _stamps(gps.t, t0, "GPS")
        rec = new_payloads(SCHEMA_FIX, FRAME_FIX, m, ns)
        rec["status"] = 0        # STATUS_FIX
        rec["service"] = 1       # SERVICE_GPS
        rec["latitude"] = np.degrees(gps.lat)
        rec["longitude"] = np.degrees(gps.lon)
        rec["altitude"] = gps.h
        if gps.pos_cov is not None:
            pc = cov_ned_to_enu(gps.pos_cov)
            known = np.isfinite(pc).all(axis=(1, 2))
            offd = (pc * (1.0 - np.eye(3)) != 0).any(axis=(1, 2))
            rec["position_covariance"] = np.where(known[:, None], pc.reshape(m, 9), 0.0)
            rec["position_covariance_type"] = np.where(known, np.where(offd, 3, 2), 0)
        add(SCHEMA_FIX, "ros2msg", ros2_msgdef(SCHEMA_FIX).encode(), TOPIC_FIX, "cdr", {}, ns, rec)
        if gps.vel is not None:
            vel = np.asarray(gps.vel, float)
            ok = np.isfinite(vel).all(axis=1)
            k = int(ok.sum())
            if k:
                rec = new_payloads(SCHEMA_VEL, FRAME_VEL, k, ns[ok])
                rec["linear"] = ned_to_enu(vel[ok])
                if gps.vel_cov is not None:
                    vc = cov_ned_to_enu(np.asarray(gps.vel_cov, float)[ok])
                    cov = np.zeros((k, 6, 6))
                    cov[:, :3, :3] = np.where(np.isfinite(vc), vc, 0.0)
                    rec["covariance"] = cov.reshape(k, 36)
                add(SCHEMA_VEL, "ros2msg", ros2_msgdef(SCHEMA_VEL).encode(), TOPIC_VEL, "cdr", {},
                    ns[ok], rec)

    mag = log.mag
    if mag is not None and len(mag.t):
        ns = _stamps(mag.t, t0, "magnetometer")
        rec = new_payloads(SCHEMA_MAG, FRAME_MAG, len(mag.t), ns)
        rec["magnetic_field"] = np.asarray(mag.field, float) * _FLIP
        add(SCHEMA_MAG, "ros2msg", ros2_msgdef(SCHEMA_MAG).encode(), TOPIC_MAG, "cdr", {"frame": "FLU"}, ns, rec)

    tr = log.truth
    if tr is not None and len(tr.t):
        ns = _stamps(tr.t, t0, "truth")
        pay = encode_truth_json(tr, ns)
        add(SCHEMA_TRUTH, "jsonschema", json_schema_text(SCHEMA_TRUTH).encode(), TOPIC_TRUTH, "json",
            {"frame": "NED/FRD"}, ns, pay)
    return schemas, channels, [("insgps", log_metadata(log))], streams


def write_mcap(log: Log, path, force: bool = False, *, engine: str = "fast",
               chunk_size: int = CHUNK_SIZE) -> Path:
    """Write ``log`` as an MCAP file at ``path`` (atomically; see :func:`atomic_output`).

    ``engine="fast"``: vectorised container writer (default); ``"mcap"``: mcap.writer.Writer.
    The output is a pure function of ``log`` (no wall-clock time, fixed library string)."""
    path = Path(path)
    enc = encode_log(log)
    with atomic_output(path, force) as tmp:
        with open(tmp, "wb") as f:
            if engine == "fast":
                _write_container(f, *enc, chunk_size=chunk_size)
            elif engine == "mcap":
                _write_container_mcap(f, *enc, chunk_size=chunk_size)
            else:
                raise ValueError(f"unknown MCAP engine {engine!r}")
    return path


# =================================================================================================
# MCAP -> Log
# =================================================================================================
_WANTED = (SCHEMA_IMU, SCHEMA_FIX, SCHEMA_VEL, SCHEMA_MAG, SCHEMA_TRUTH)


class _Collected:
    """Raw payloads of the channels we decode: per channel id, lists of (log_time array, payload
    matrix) blocks and of single payloads."""

    def __init__(self):
        self.blocks: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}
        self.singles: dict[int, tuple[list[int], list[bytes]]] = {}
        self.decoded: _DecodedChannels | None = None   # set when the channels were decoded while reading

    def add_block(self, cid, lt, mat):
        self.blocks.setdefault(cid, []).append((lt, mat))

    def add_single(self, cid, lt, data):
        lts, ds = self.singles.setdefault(cid, ([], []))
        lts.append(lt)
        ds.append(data)

    def get(self, cid):
        """(log_time int64 (n,), payloads: (n, P) uint8 matrix or list of bytes) in file order."""
        blocks = self.blocks.get(cid, [])
        lts, ds = self.singles.get(cid, ([], []))
        if ds and blocks:
            ds = [r.tobytes() for _lt, m in blocks for r in m] + ds
            lts = [int(x) for lt, _m in blocks for x in lt] + lts
            blocks = []
        if blocks:
            widths = {m.shape[1] for _lt, m in blocks}
            lt = np.concatenate([b[0] for b in blocks])
            if len(widths) == 1:
                return lt, np.concatenate([b[1] for b in blocks])
            return lt, [r.tobytes() for _lt, m in blocks for r in m]
        if ds and len({len(d) for d in ds}) == 1:
            return np.array(lts, np.int64), np.frombuffer(b"".join(ds), np.uint8).reshape(len(ds), -1)
        return np.array(lts, np.int64), ds


#: CDR fields that :func:`_to_log` uses (the others only take part in the duplicate test)
_USED = {SCHEMA_IMU: ("angular_velocity", "linear_acceleration"), SCHEMA_MAG: ("magnetic_field",)}


class _Irregular(Exception):
    """A channel cannot be decoded block by block exactly as a whole: read it raw instead."""


def _eq_rows(a: np.ndarray, row: np.ndarray) -> bool:
    """Every row of ``a`` equals ``row`` (NaN equal to NaN, as in the duplicate test of :func:`_order`)."""
    if a.dtype.kind == "f":
        return bool(((a == row) | (np.isnan(a) & np.isnan(row))).all())
    return bool((a == row).all())


class _DecodedChannels:
    """Channels decoded chunk by chunk while reading (memory: the decoded columns only, never all
    raw payloads at once). A block is decoded with the same vectorised decoders as a whole
    channel; whenever that could give a different result than decoding the whole channel
    (layouts differing between chunks, a block that needs the per-message decoder, messages
    outside the message indexes) :class:`_Irregular` is raised and the file is read raw.

    CDR fields :func:`_to_log` does not use are kept per block only as a constant row when they
    are constant there; when they are constant over the whole channel they are left out (they
    cannot change the duplicate test), else expanded again."""

    def __init__(self, names: dict[int, str]):
        self.names = names                  # channel id -> schema name
        self.sig: dict[int, Any] = {}
        self.parts: dict[int, list] = {}

    def add_block(self, cid, lt, mat):
        name = self.names.get(cid)
        if name is None:
            return
        if name == SCHEMA_TRUTH:
            # the layout of the channel's first message, as when the whole channel is decoded
            first = self.sig.setdefault(cid, mat[0].tobytes())
            sig = first
            cols = decode_json_block(mat, first)
            if cols is None:
                raise _Irregular
            d = {k: ("full", v) for k, v in cols.items()}
        else:
            rec = view_payloads(name, mat)
            if rec is None:
                raise _Irregular
            sig = (mat.shape[1], rec.dtype)
            used = _USED.get(name)
            d = {}
            for k, _dt, _c in BODIES[name]:
                v = rec[k]
                if used is not None and k not in used and len(v) and _eq_rows(v, v[0]):
                    d[k] = ("const", np.array(v[0]), len(v))
                else:
                    d[k] = ("full", np.array(v))
            d["stamp"] = ("full", stamps_ns(rec))
        if self.sig.setdefault(cid, sig) != sig:
            raise _Irregular
        self.parts.setdefault(cid, []).append((np.asarray(lt, np.int64), d))

    def add_single(self, cid, lt, data):
        raise _Irregular

    def get(self, cid):
        """(log_time int64 (n,), {field: column}) in file order, or None when nothing was read;
        the channel's blocks are released."""
        parts = self.parts.pop(cid, None)
        if not parts:
            return None
        lt = np.concatenate([p[0] for p in parts])
        out = {}
        for k in parts[0][1]:
            items = [p[1][k] for p in parts]
            if all(it[0] == "const" for it in items) and all(_eq_rows(it[1][None], items[0][1]) for it in items):
                continue
            out[k] = np.concatenate([it[1] if it[0] == "full" else np.repeat(it[1][None], it[2], axis=0)
                                     for it in items])
        return lt, out


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    """Chunk data -> records; every failure is a ValueError."""
    try:
        if compression == "zstd":
            import zstandard
            return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
        if compression == "lz4":
            import lz4.frame  # type: ignore
            return lz4.frame.decompress(data)
    except ValueError:
        raise
    except Exception as e:  # noqa: BLE001 - zstandard.ZstdError, lz4 RuntimeError
        raise ValueError(f"{compression} decompression failed: {e}") from None
    if compression == "":
        return data
    raise ValueError(f"unsupported chunk compression {compression!r}")


def _read_indexed(f, summary, wanted: set[int], col) -> None:
    """Read the wanted channels chunk by chunk (seeking via the chunk indexes), CRC-checked.
    Uses the message indexes to gather equal-length records with numpy; otherwise walks the
    chunk's records."""
    for ci in summary.chunk_indexes:
        if ci.message_index_length and ci.message_index_offsets and not any(
                c in wanted for c in ci.message_index_offsets):
            continue
        f.seek(ci.chunk_start_offset)
        raw = f.read(ci.chunk_length)
        if len(raw) != ci.chunk_length or raw[0] != _OP_CHUNK:
            raise ValueError(f"chunk at offset {ci.chunk_start_offset}: bad chunk record")
        t0, t1, usize, ucrc = struct.unpack_from("<QQQI", raw, 9)
        (clen,) = struct.unpack_from("<I", raw, 37)
        comp = raw[41:41 + clen].decode()
        (dlen,) = struct.unpack_from("<Q", raw, 41 + clen)
        data = raw[49 + clen:49 + clen + dlen]
        if len(data) != dlen:
            raise ValueError(f"chunk at offset {ci.chunk_start_offset}: truncated")
        buf = _decompress(comp, data, usize)
        if len(buf) != usize:
            raise ValueError(f"chunk at offset {ci.chunk_start_offset}: size mismatch")
        if ucrc != 0 and zlib.crc32(buf) != ucrc:
            raise ValueError(f"chunk at offset {ci.chunk_start_offset}: CRC mismatch")
        present = [c for c in ci.message_index_offsets if c in wanted]
        if ci.message_index_length and ci.message_index_offsets:
            if not present:
                continue
            u8 = np.frombuffer(buf, np.uint8)
            got = _gather_indexed(f, ci, present, buf, u8)
            if got is not None:
                for cid, lt, mat in got:
                    col.add_block(cid, lt, mat)
                continue
        _walk_chunk(buf, wanted, col)


def _gather_indexed(f, ci, present, buf, u8):
    """Equal-length records of each channel in ``present`` gathered through the chunk's message
    indexes; None when an index does not match the chunk (then the chunk is walked instead)."""
    got = []
    for cid in present:
        f.seek(ci.message_index_offsets[cid])
        hdr = f.read(15)
        if len(hdr) != 15 or hdr[0] != _OP_MESSAGE_INDEX:
            return None
        c2, rlen = struct.unpack_from("<HI", hdr, 9)
        body = f.read(rlen)
        if c2 != cid or len(body) != rlen or rlen % 16 or rlen == 0:
            return None
        off = np.frombuffer(body, "<u8").reshape(-1, 2)[:, 1].astype(np.int64)
        if off.min() < 0 or off.max() + 31 > len(buf):
            return None
        h = np.lib.stride_tricks.sliding_window_view(u8, 31)[off].view(_MSG_HDR)[:, 0]
        rl = int(h["len"][0])
        if (rl < 22 or (h["op"] != _OP_MESSAGE).any() or (h["ch"] != cid).any() or (h["len"] != rl).any()
                or off.max() + 9 + rl > len(buf) or len(np.unique(off)) != len(off)):
            return None
        mat = np.lib.stride_tricks.sliding_window_view(u8, rl - 22)[off + 31]
        got.append((cid, h["log"].astype(np.int64), mat))
    return got


def _walk_chunk(buf: bytes, wanted: set[int], col: _Collected) -> None:
    pos, end = 0, len(buf)
    unpack = struct.unpack_from
    while pos + 9 <= end:
        op, ln = unpack("<BQ", buf, pos)
        if pos + 9 + ln > end:
            raise ValueError("record overruns its chunk")
        if op == _OP_MESSAGE:
            cid, _seq, lt, _pt = unpack("<HIQQ", buf, pos + 9)
            if cid in wanted:
                col.add_single(cid, lt, buf[pos + 31:pos + 9 + ln])
        pos += 9 + ln


def _read_stream(f, col: _Collected, schemas: dict, channels: dict, metadata: dict,
                 wanted_names=_WANTED) -> tuple[int, str | None]:
    """Linear scan (no summary needed): every record up to the first damaged one. Returns
    (messages kept, error text or None)."""
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    f.seek(0)
    n = 0
    wanted: set[int] = set()
    try:
        for r in StreamReader(f, validate_crcs=True).records:
            if isinstance(r, Message):
                if r.channel_id in wanted:
                    col.add_single(r.channel_id, r.log_time, r.data)
                n += 1
            elif isinstance(r, Schema):
                schemas[r.id] = r
            elif isinstance(r, Channel):
                channels[r.id] = r
                sc = schemas.get(r.schema_id)
                if sc is not None and sc.name in wanted_names:
                    wanted.add(r.id)
            elif isinstance(r, Metadata):
                metadata[r.name] = dict(r.metadata)
    except Exception as e:  # noqa: BLE001 - every failure here means "file ends/damaged here"
        return n, f"{type(e).__name__}: {e}"
    return n, None


def _ros2_decoder(schema):
    from mcap_ros2.decoder import DecoderFactory
    return DecoderFactory().decoder_for("cdr", schema)


def _vec(o, names="xyz"):
    return [float(getattr(o, k)) for k in names]


def _decode_cdr(schema, name: str, payload) -> dict[str, np.ndarray]:
    """Decode one channel's CDR payloads into column arrays (names as in :data:`BODIES`, plus
    ``stamp``). Vectorised when the payloads share one fixed layout, else via mcap_ros2."""
    if isinstance(payload, np.ndarray):
        rec = view_payloads(name, payload)
        if rec is not None:
            d = {k: np.array(rec[k]) for k, _dt, _c in BODIES[name]}
            d["stamp"] = stamps_ns(rec)
            return d
        payload = [r.tobytes() for r in payload]
    dec = _ros2_decoder(schema)
    rows = [dec(p) for p in payload]
    st = np.array([r.header.stamp.sec * 1_000_000_000 + r.header.stamp.nanosec for r in rows], np.int64)
    if name == SCHEMA_IMU:
        d = {"angular_velocity": np.array([_vec(r.angular_velocity) for r in rows]).reshape(-1, 3),
             "linear_acceleration": np.array([_vec(r.linear_acceleration) for r in rows]).reshape(-1, 3)}
    elif name == SCHEMA_FIX:
        d = {"status": np.array([r.status.status for r in rows], np.int8),
             "latitude": np.array([r.latitude for r in rows], float),
             "longitude": np.array([r.longitude for r in rows], float),
             "altitude": np.array([r.altitude for r in rows], float),
             "position_covariance": np.array([list(r.position_covariance) for r in rows], float).reshape(-1, 9),
             "position_covariance_type": np.array([r.position_covariance_type for r in rows], np.uint8)}
    elif name == SCHEMA_VEL:
        d = {"linear": np.array([_vec(r.twist.twist.linear) for r in rows]).reshape(-1, 3),
             "covariance": np.array([list(r.twist.covariance) for r in rows], float).reshape(-1, 36)}
    else:
        d = {"magnetic_field": np.array([_vec(r.magnetic_field) for r in rows]).reshape(-1, 3)}
    d["stamp"] = st
    return d


def _order(stamp: np.ndarray, log_time: np.ndarray, cols: dict[str, np.ndarray]):
    """Stamp (log_time where the stamp is 0), sorted stably; exact duplicate rows dropped.
    Returns (stamp, cols, n_dropped)."""
    st = np.where(stamp == 0, log_time, stamp).astype(np.int64)
    if len(st) < 2:
        return st, cols, 0
    if not (st[1:] >= st[:-1]).all():          # else the stable sort is the identity: no copies
        o = np.argsort(st, kind="stable")
        st = st[o]
        cols = {k: v[o] for k, v in cols.items()}
    dup = st[1:] == st[:-1]
    if not dup.any():
        return st, cols, 0
    for v in cols.values():
        vv = v.reshape(len(st), -1)
        dup &= ((vv[1:] == vv[:-1]) | (np.isnan(vv[1:]) & np.isnan(vv[:-1])) if vv.dtype.kind == "f"
                else (vv[1:] == vv[:-1])).all(axis=1)
    if not dup.any():
        return st, cols, 0
    keep = np.concatenate([[True], ~dup])
    return st[keep], {k: v[keep] for k, v in cols.items()}, int((~keep).sum())


def _describe_channels(schemas, channels) -> str:
    items = []
    for ch in channels.values():
        sc = schemas.get(ch.schema_id)
        items.append(f"{ch.topic} ({sc.name if sc else 'no schema'})")
    return ", ".join(items) if items else "none"


def read_mcap(path, **_options) -> Log:
    """Read an MCAP file into a :class:`Log` (NED/FRD, SI, lat/lon rad, t relative to t0_ns).

    Channels are chosen by schema name (first channel of each kind). Conversions: FLU -> FRD
    (x, -y, -z) for IMU and magnetometer; ENU -> NED for GPS covariances and velocities;
    lat/lon deg -> rad. Times come from header.stamp (log_time when the stamp is 0), sorted;
    exact duplicates are dropped. NavSatFix rows with status < 0 are dropped
    (``meta["gps_dropped_no_fix"]``); rows with covariance type 0 (unknown) get an all-NaN
    ``pos_cov`` matrix (``pos_cov`` is None when no row has one). GPS velocity is attached to
    the fix with the same stamp (NaN where there is none). A damaged or truncated file is read
    up to the last complete chunk with a warning in ``meta["warnings"]``.
    """
    from mcap.exceptions import InvalidMagic, McapError
    from mcap.reader import make_reader
    path = Path(path)
    try:
        f = open(path, "rb")
    except OSError as e:
        raise LogError(path, None, f"cannot open: {e.strerror or e}") from None
    warnings: list[str] = []
    with f:
        head = f.read(8)
        if len(head) == 0:
            raise LogError(path, None, "empty file (not an MCAP file)")
        if head != _MAGIC:
            raise LogError(path, None, "not an MCAP file (bad magic)")
        f.seek(0)
        col = _Collected()
        schemas: dict = {}
        channels: dict = {}
        metadata: dict = {}
        summary = None
        try:
            reader = make_reader(f, validate_crcs=True)
            summary = reader.get_summary()
            if summary is not None:
                schemas, channels = dict(summary.schemas), dict(summary.channels)
                for ch in channels.values():     # KeyError when the summary lacks schema records
                    if ch.schema_id:
                        schemas[ch.schema_id]
                metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        except (McapError, struct.error, ValueError, EOFError, KeyError, OSError) as e:
            if isinstance(e, InvalidMagic):
                raise LogError(path, None, "not an MCAP file (bad magic)") from None
            summary = None
            warnings.append(f"MCAP summary unreadable ({type(e).__name__}: {e}); file read linearly")
        indexed_ok = False
        if summary is not None and summary.chunk_indexes:
            wanted = {cid for cid, ch in channels.items()
                      if ch.schema_id in schemas and schemas[ch.schema_id].name in _WANTED}
            try:
                # decoded chunk by chunk; read raw (all payloads, decoded per channel) when a
                # channel is irregular
                dec = _DecodedChannels({cid: schemas[channels[cid].schema_id].name for cid in wanted})
                try:
                    _read_indexed(f, summary, wanted, dec)
                    col.decoded = dec
                except _Irregular:
                    _read_indexed(f, summary, wanted, col)
                indexed_ok = True
            except (McapError, struct.error, ValueError, EOFError, KeyError, OSError, IndexError) as e:
                warnings.append(f"indexed read failed ({type(e).__name__}: {e}); file read linearly")
                col = _Collected()
        if not indexed_ok:
            schemas2, channels2, metadata2 = {}, {}, {}
            nmsg, err = _read_stream(f, col, schemas2, channels2, metadata2)
            schemas = {**schemas2, **schemas} if summary is not None else schemas2
            channels = {**channels2, **channels} if summary is not None else channels2
            metadata = {**metadata2, **metadata}
            if err is not None:
                warnings.append(f"MCAP file damaged or truncated: stopped after {nmsg} messages ({err}); "
                                f"data after the last complete chunk is lost")
        return _to_log(path, schemas, channels, metadata, col, warnings)


def _first(schemas, channels, name):
    for cid, ch in sorted(channels.items()):
        sc = schemas.get(ch.schema_id)
        if sc is not None and sc.name == name:
            return cid, sc, ch
    return None


def _channel(col: _Collected, ch, name):
    """(log_time (n,), decoded columns or None when n = 0) of channel ``ch`` (from :func:`_first`):
    CDR columns as :func:`_decode_cdr` (with ``stamp``), truth JSON {path: column}."""
    got = col.decoded.get(ch[0]) if col.decoded is not None else None
    if got is not None:
        return got
    lt, pay = col.get(ch[0])
    if not len(lt):
        return lt, None
    if name != SCHEMA_TRUTH:
        return lt, _decode_cdr(ch[1], name, pay)
    cols = decode_json_block(pay) if isinstance(pay, np.ndarray) else None
    if cols is None:
        cols = _decode_json_list([r.tobytes() for r in pay] if isinstance(pay, np.ndarray) else pay)
    return lt, cols


def _to_log(path, schemas, channels, metadata, col: _Collected, warnings: list[str]) -> Log:
    md = metadata.get("insgps", {})
    meta: dict[str, Any] = {}
    try:
        if md.get("meta"):
            meta.update(json.loads(md["meta"]))
        for k in ("scenario", "preset"):
            if k in md:
                meta[k] = md[k]
        for k in ("seed", "lever_arm"):
            if k in md:
                meta[k] = json.loads(md[k])
        t0_md = int(md["t0_ns"]) if "t0_ns" in md else None
    except (ValueError, TypeError) as e:
        raise LogError(path, "metadata 'insgps'", f"bad value: {e}") from None
    imu_ch = _first(schemas, channels, SCHEMA_IMU)
    if imu_ch is None:
        raise LogError(path, None, f"no IMU channel (sensor_msgs/msg/Imu) found; channels: "
                       f"{_describe_channels(schemas, channels)}")
    record = f"channel {imu_ch[2].topic}"
    try:
        lt, d = _channel(col, imu_ch, SCHEMA_IMU)
        if len(lt) == 0:
            raise LogError(path, record, "no IMU messages could be read")
        st, d, ndup = _order(d.pop("stamp"), lt, d)
        if ndup:
            warnings.append(f"{ndup} duplicate IMU messages dropped")
        t0 = t0_md if t0_md is not None else int(st[0])
        time_base = md.get("time_base") or ("unix" if st[0] > 10 ** 17 else "relative")
        sampling = md.get("imu_sampling") or imu_ch[2].metadata.get("sampling") or "instantaneous"
        if sampling not in ("instantaneous", "average"):
            raise LogError(path, "metadata 'insgps'", f"bad imu_sampling {sampling!r}")
        rel = lambda s: (s - t0) / 1e9  # noqa: E731
        imu = Imu(t=rel(st), gyro=d["angular_velocity"] * _FLIP, accel=d["linear_acceleration"] * _FLIP,
                  sampling=sampling)

        gps = None
        fix = _first(schemas, channels, SCHEMA_FIX)
        if fix is not None:
            record = f"channel {fix[2].topic}"
            lt, d = _channel(col, fix, SCHEMA_FIX)
            if len(lt):
                st, d, _ = _order(d.pop("stamp"), lt, d)
                good = d["status"] >= 0
                if (~good).any():
                    meta["gps_dropped_no_fix"] = int((~good).sum())
                st = st[good]
                d = {k: v[good] for k, v in d.items()}
                m = len(st)
                pc = cov_ned_to_enu(d["position_covariance"].reshape(m, 3, 3))
                pc[d["position_covariance_type"] == 0] = np.nan
                pos_cov = pc if (d["position_covariance_type"] != 0).any() else None
                vel = vel_cov = None
                vch = _first(schemas, channels, SCHEMA_VEL)
                if vch is not None:
                    record = f"channel {vch[2].topic}"
                    vlt, vd = _channel(col, vch, SCHEMA_VEL)
                    vel = np.full((m, 3), np.nan)
                    vel_cov = np.full((m, 3, 3), np.nan)
                    if len(vlt):
                        vst, vd, _ = _order(vd.pop("stamp"), vlt, vd)
                        idx = np.searchsorted(st, vst)
                        hit = (idx < m) & (st[np.minimum(idx, m - 1)] == vst)
                        vel[idx[hit]] = ned_to_enu(vd["linear"][hit])
                        vel_cov[idx[hit]] = cov_ned_to_enu(vd["covariance"].reshape(-1, 6, 6)[hit, :3, :3])
                        if (~hit).any():
                            warnings.append(f"{int((~hit).sum())} GPS velocity messages without a fix at the same stamp ignored")
                gps = Gps(t=rel(st), lat=np.radians(d["latitude"]), lon=np.radians(d["longitude"]),
                          h=d["altitude"], pos_cov=pos_cov, vel=vel, vel_cov=vel_cov)

        mag = None
        mch = _first(schemas, channels, SCHEMA_MAG)
        if mch is not None:
            record = f"channel {mch[2].topic}"
            lt, d = _channel(col, mch, SCHEMA_MAG)
            if len(lt):
                st, d, _ = _order(d.pop("stamp"), lt, d)
                mag = Mag(t=rel(st), field=d["magnetic_field"] * _FLIP)

        truth = None
        tch = _first(schemas, channels, SCHEMA_TRUTH)
        if tch is not None:
            record = f"channel {tch[2].topic}"
            lt, cols = _channel(col, tch, SCHEMA_TRUTH)
            if len(lt):
                truth = _truth_from_cols(cols, lt, rel, path, record)
    except LogError:
        raise
    except (struct.error, ValueError, EOFError, KeyError, TypeError, IndexError, AttributeError) as e:
        raise LogError(path, record, f"cannot decode: {type(e).__name__}: {e}") from None
    conv = "MCAP (ROS REP-103): body FLU -> FRD (x, -y, -z), ENU -> NED, lat/lon deg -> rad"
    meta.setdefault("conversions", [])
    if conv not in meta["conversions"]:
        meta["conversions"] = list(meta["conversions"]) + [conv]
    if warnings:
        meta["warnings"] = list(meta.get("warnings", [])) + warnings
    return Log(imu=imu, gps=gps, mag=mag, truth=truth, t0_ns=t0, time_base=time_base, meta=meta)


def _truth_from_cols(cols, lt, rel, path, record) -> Truth:
    def c(*p):
        if p not in cols:
            raise LogError(path, record, f"truth field {'.'.join(p)} missing")
        return np.asarray(cols[p], dtype=float) if p[0] != "timestamp" else np.asarray(cols[p], np.int64)
    stamp = c("timestamp", "sec") * 1_000_000_000 + c("timestamp", "nsec")
    d = {"lat": c("latitude"), "lon": c("longitude"), "h": c("altitude"),
         "vel": np.column_stack([c("velocity_ned", k) for k in ("north", "east", "down")]),
         "quat": np.column_stack([c("orientation", k) for k in "wxyz"])}
    for name in ("bias_accel", "bias_gyro"):
        if all((name, k) in cols for k in "xyz"):
            d[name] = np.column_stack([c(name, k) for k in "xyz"])
    st, d, _ = _order(stamp, np.asarray(lt, np.int64), d)
    return Truth(t=rel(st), lat=np.radians(d["lat"]), lon=np.radians(d["lon"]), h=np.array(d["h"]), vel=d["vel"],
                 quat=d["quat"], bias_accel=d.get("bias_accel"), bias_gyro=d.get("bias_gyro"))
