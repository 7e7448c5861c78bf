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
``/vehicle/odom    ``geometry_msgs/msg/TwistStamped``              wheel odometer: linear.x = forward
eter``                                                             speed m/s, frame_id ``base_link``,
                                                                   channel metadata role=odometer
``/insgps/truth``  ``insgps_msgs/msg/Truth`` (ros2msg / cdr)       NED/FRD, lat/lon deg, float64
                                                                   (``truth_encoding="json"``: the
                                                                   older ``insgps.Truth`` JSON)
=================  ==============================================  ================================

header.stamp = log_time = publish_time = ``t0_ns + round(t * 1e9)``; metadata record ``insgps``
carries t0_ns, time_base, imu_sampling and Log.meta. Time values therefore round-trip to the
nearest nanosecond.

Speed: the container is written by a small vectorised MCAP writer of our own (:func:`_write_container`,
records built with numpy, chunks zstd-compressed in a thread pool) that produces the same records as
``mcap.writer.Writer`` (chunked, message indexes, chunk indexes, statistics, summary offsets, CRCs);
``engine="mcap"`` uses ``mcap.writer.Writer.add_message`` instead (slower; used as a cross-check).
The JSON truth (older logs, ``truth_encoding="json"``) has its numbers in the fixed-width form of
``'% .16e'`` (17 significant digits, lossless), so every payload has the same length and both
encoding and decoding are vectorised.

The reading side (our files and other people's: ROS 2, Foxglove, any MCAP writer) is the package
:mod:`insgps_cli.io.mcap`, which never imports this module; :func:`read_mcap` here delegates to it.
Shared with it: the record opcodes (``mcap/records.py``), the fixed-width JSON numbers
(``mcap/numjson.py``) and the NED/ENU conversions (``mcap/frames.py``).
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache
from pathlib import Path

import numpy as np

from ..errors import OutputError
from ..log import Log, Truth
from .atomic import atomic_output
from .formats import json_schema_text, ros2_msgdef
from .formats import json_default as _jsonable
from .mcap.frames import cov_ned_to_enu, ned_to_enu
# the fixed-width numbers and the JSON block decode, also reachable here (tests use them through this module)
from .mcap.numjson import (_e16_text, _decode_json_list, _json_scan_kernel, decode_json_block,  # noqa: F401
                           format_e16, format_uint, parse_e16, parse_uint)
from .mcap.records import (_MAGIC, _MSG_HDR, _OP_CHANNEL, _OP_CHUNK, _OP_CHUNK_INDEX, _OP_DATA_END, _OP_FOOTER,
                           _OP_HEADER, _OP_MESSAGE, _OP_MESSAGE_INDEX, _OP_METADATA, _OP_METADATA_INDEX,
                           _OP_SCHEMA, _OP_STATISTICS, _OP_SUMMARY_OFFSET)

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
SCHEMA_ODOM = "geometry_msgs/msg/TwistStamped"   # the wheel odometer (channel metadata role = odometer)
SCHEMA_TRUTH = "insgps.Truth"                 # JSON (written before 2026-12; still read)
SCHEMA_TRUTH_CDR = "insgps_msgs/msg/Truth"    # CDR (written by default)

TOPIC_IMU, FRAME_IMU = "/imu/data", "imu_link"
TOPIC_FIX, FRAME_FIX = "/gps/fix", "gps"
TOPIC_VEL, FRAME_VEL = "/gps/vel", "enu"
TOPIC_MAG, FRAME_MAG = "/imu/mag", "imu_link"
TOPIC_TRUTH, FRAME_TRUTH = "/insgps/truth", "ned"
TOPIC_ODOM, FRAME_ODOM = "/vehicle/odometer", "base_link"

CHUNK_SIZE = 1024 * 1024
ZSTD_LEVEL = 3

#: FRD <-> FLU (its own inverse): (x, -y, -z)
_FLIP = np.array([1.0, -1.0, -1.0])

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
    "geometry_msgs/msg/TwistStamped": (
        ("linear", "<f8", 3),
        ("angular", "<f8", 3),
    ),
    "sensor_msgs/msg/MagneticField": (
        ("magnetic_field", "<f8", 3),
        ("magnetic_field_covariance", "<f8", 9),
    ),
    "insgps_msgs/msg/Truth": (                # formats/ros2/insgps_msgs/msg/Truth.msg
        ("latitude", "<f8", 1),               # deg
        ("longitude", "<f8", 1),              # deg
        ("altitude", "<f8", 1),               # m above the ellipsoid
        ("velocity_ned", "<f8", 3),           # m/s
        ("orientation", "<f8", 4),            # q_b^n w, x, y, z (FRD -> NED)
        ("bias_accel", "<f8", 3),             # m/s^2, FRD; NaN when the log has none
        ("bias_gyro", "<f8", 3),              # rad/s, FRD; NaN when the log has none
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



# =================================================================================================
# Vectorised MCAP container writer
# =================================================================================================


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
    w = _ContainerWriter(f, schemas, channels, metadata, chunk_size=chunk_size, workers=workers)
    w.add(streams)
    w.finish()


class _ContainerWriter:
    """The MCAP container of :func:`_write_container`, written piece by piece: :meth:`add` takes each
    channel's next messages (a piece whose messages all come after the previous piece's in log time),
    writes every chunk that is complete and keeps the rest for the next piece; :meth:`finish` writes
    the last chunk, the summary and the footer. Chunks close where the whole-file writer closes them
    (once their size exceeds ``chunk_size``), so the bytes are those of one :meth:`add` with all the
    messages. Memory: one piece plus a batch of chunks being compressed."""

    def __init__(self, f, schemas, channels, metadata, chunk_size: int = CHUNK_SIZE, workers: int | None = None):
        self.f, self.schemas, self.channels, self.metadata = f, schemas, channels, metadata
        self.chunk_size = chunk_size
        out = [_MAGIC, _rec(_OP_HEADER, _s(PROFILE) + _s(LIBRARY))]
        for sid, (name, enc, data) in enumerate(schemas, 1):
            out.append(_schema_rec(sid, name, enc, data))
        for cid, (sid, topic, enc, meta) in enumerate(channels, 1):
            out.append(_channel_rec(cid, sid, topic, enc, meta))
        pos = sum(len(b) for b in out)
        self.meta_idx = []
        for name, d in metadata:
            r = _rec(_OP_METADATA, _s(name) + _map(d))
            self.meta_idx.append((pos, len(r), name))
            out.append(r)
            pos += len(r)
        head = b"".join(out)
        f.write(head)
        self.crc = zlib.crc32(head)
        self.pos = pos
        self.counts = {cid: 0 for cid in range(1, len(channels) + 1)}
        self.chunk_indexes: list = []
        self.t_min = self.t_max = None
        # messages not yet in a chunk: record bytes and (length, log_time, channel) of each
        self.parts: list[bytes] = []
        self.lens = np.zeros(0, np.int64)
        self.logs = np.zeros(0, np.int64)
        self.chans = np.zeros(0, np.int64)
        self.todo: list = []        # complete chunks waiting for compression
        self.workers = workers or min(4, os.cpu_count() or 1)
        self.batch = max(2 * self.workers, 8)
        self.pool = ThreadPoolExecutor(max_workers=self.workers)

    def add(self, streams: list[tuple[np.ndarray, np.ndarray]]) -> None:
        """The next messages of each channel (``streams[i]`` for channel i+1, as in
        :func:`_write_container`); ValueError if one sorts before a message of an earlier piece."""
        lens, logs, chans, seqs = [], [], [], []
        parts: list[bytes] = []
        for cid, (lt, pay) in enumerate(streams, 1):
            n = len(lt)
            if n == 0:
                continue
            p = pay.shape[1]
            seq0 = self.counts[cid]
            rec = np.empty(n, dtype=np.dtype([("h", _MSG_HDR), ("d", "u1", (p,))]))
            rec["h"]["op"] = _OP_MESSAGE
            rec["h"]["len"] = 22 + p
            rec["h"]["ch"] = cid
            rec["h"]["seq"] = (seq0 + np.arange(n)) % (1 << 32)
            rec["h"]["log"] = lt
            rec["h"]["pub"] = lt
            rec["d"] = pay
            blob = rec.tobytes()
            del rec
            r = 31 + p
            parts.extend([blob[i:i + r] for i in range(0, n * r, r)])
            del blob
            lens.append(np.full(n, r, np.int64))
            logs.append(np.asarray(lt, np.int64))
            chans.append(np.full(n, cid, np.int64))
            seqs.append(np.arange(n))
            self.counts[cid] += n
        if not parts:
            return
        lens_a, logs_a, chans_a = np.concatenate(lens), np.concatenate(logs), np.concatenate(chans)
        lo, hi = int(logs_a.min()), int(logs_a.max())
        if self.t_max is not None and lo <= self.t_max:
            raise ValueError("MCAP pieces must follow each other in log time")
        self.t_min = lo if self.t_min is None else self.t_min
        self.t_max = hi
        order = np.lexsort((np.concatenate(seqs), chans_a, logs_a))
        if len(order) > 1:
            from operator import itemgetter
            parts = list(itemgetter(*order.tolist())(parts))
        self.parts.extend(parts)
        del parts
        self.lens = np.concatenate([self.lens, lens_a[order]])
        self.logs = np.concatenate([self.logs, logs_a[order]])
        self.chans = np.concatenate([self.chans, chans_a[order]])
        self._cut(final=False)

    def _cut(self, final: bool) -> None:
        """Close the chunks that are complete (greedy: a chunk ends with the message that takes it past
        chunk_size, as mcap.writer.Writer); with ``final`` the rest is the last chunk."""
        cum = np.cumsum(self.lens)
        s, total = 0, len(cum)
        while s < total:
            base = cum[s - 1] if s else 0
            i = int(np.searchsorted(cum, base + self.chunk_size, side="right"))
            if i >= total and not final:
                break
            e = min(i + 1, total)
            off = cum[s:e] - self.lens[s:e] - base
            self.todo.append((b"".join(self.parts[s:e]), off, self.logs[s:e], self.chans[s:e]))
            s = e
            if len(self.todo) >= self.batch:
                self._flush()
        if s:
            del self.parts[:s]
            self.lens, self.logs, self.chans = self.lens[s:], self.logs[s:], self.chans[s:]
        if final:
            self._flush()

    def _flush(self) -> None:
        """Compress the waiting chunks (in the thread pool) and write them with their message indexes."""
        if not self.todo:
            return
        f = self.f
        comps = list(self.pool.map(_compress, [raw for raw, _o, _l, _c in self.todo]))
        for (raw, off, lt, ch), comp in zip(self.todo, comps):
            t0, t1 = int(lt.min()), int(lt.max())
            body = (struct.pack("<QQQI", t0, t1, len(raw), zlib.crc32(raw)) + _s("zstd")
                    + struct.pack("<Q", len(comp)))
            chunk = struct.pack("<BQ", _OP_CHUNK, len(body) + len(comp)) + body
            chunk_start = self.pos
            f.write(chunk)
            f.write(comp)
            self.crc = zlib.crc32(comp, zlib.crc32(chunk, self.crc))
            chunk_len = len(chunk) + len(comp)
            self.pos += chunk_len
            # message indexes, one per channel present in the chunk (ascending channel id)
            mi_offsets, mi = {}, []
            mi_pos = self.pos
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
            self.crc = zlib.crc32(mib, self.crc)
            self.pos += len(mib)
            self.chunk_indexes.append((t0, t1, chunk_start, chunk_len, mi_offsets, len(mib), len(comp), len(raw)))
        self.todo = []

    def close(self) -> None:
        """Stop the compression threads (also when the file is abandoned)."""
        self.pool.shutdown()

    def finish(self) -> None:
        """The last chunk, data end, summary (schemas, channels, statistics, chunk and metadata
        indexes, summary offsets) and footer."""
        self._cut(final=True)
        self.close()
        f, pos, schemas, channels = self.f, self.pos, self.schemas, self.channels
        de = _rec(_OP_DATA_END, struct.pack("<I", self.crc))
        f.write(de)
        pos += len(de)
        summary_start = pos
        groups = []
        g = [_schema_rec(sid, n, e, d) for sid, (n, e, d) in enumerate(schemas, 1)]
        groups.append((_OP_SCHEMA, b"".join(g)))
        g = [_channel_rec(cid, sid, t, e, m) for cid, (sid, t, e, m) in enumerate(channels, 1)]
        groups.append((_OP_CHANNEL, b"".join(g)))
        n_msgs = sum(self.counts.values())
        cmc = b"".join(struct.pack("<HQ", cid, c) for cid, c in self.counts.items())
        st = struct.pack("<QHIIII", n_msgs, len(schemas), len(channels), 0, len(self.metadata),
                         len(self.chunk_indexes))
        st += struct.pack("<QQ", self.t_min if n_msgs else 0, self.t_max if n_msgs else 0)
        st += struct.pack("<I", len(cmc)) + cmc
        groups.append((_OP_STATISTICS, _rec(_OP_STATISTICS, st)))
        g = []
        for t0, t1, cs, cl, mio, mil, csz, usz in self.chunk_indexes:
            mo = b"".join(struct.pack("<HQ", c, o) for c, o in mio.items())
            g.append(_rec(_OP_CHUNK_INDEX, struct.pack("<QQQQ", t0, t1, cs, cl) + struct.pack("<I", len(mo)) + mo
                          + struct.pack("<Q", mil) + _s("zstd") + struct.pack("<QQ", csz, usz)))
        groups.append((_OP_CHUNK_INDEX, b"".join(g)))
        g = [_rec(_OP_METADATA_INDEX, struct.pack("<QQ", o, ln) + _s(name)) for o, ln, name in self.meta_idx]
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


#: the channels of a log in the order they are written: key -> (schema, schema encoding, topic, message
#: encoding, channel metadata); "imu"'s metadata gets the sampling, "truth" depends on truth_encoding
CHANNEL_KEYS = ("imu", "fix", "vel", "mag", "odom", "truth")


def log_channels(log: Log) -> list[str]:
    """The channel keys (:data:`CHANNEL_KEYS`) that :func:`encode_log` writes for ``log``: the IMU, the
    streams with messages (the GNSS velocity: with at least one finite row) and the truth."""
    keys = ["imu"]
    gps = log.gps
    if gps is not None and len(gps.t):
        keys.append("fix")
        if gps.vel is not None and np.isfinite(np.asarray(gps.vel, float)).all(axis=1).any():
            keys.append("vel")
    if log.mag is not None and len(log.mag.t):
        keys.append("mag")
    if log.odometer is not None and len(log.odometer.t):
        keys.append("odom")
    if log.truth is not None and len(log.truth.t):
        keys.append("truth")
    return keys


def channel_defs(keys, imu_sampling: str, truth_encoding: str = "cdr"):
    """(schemas, channels) of :func:`_write_container` for these channel keys (one schema each)."""
    schemas, channels = [], []
    for key in keys:
        if key == "imu":
            d = (SCHEMA_IMU, "ros2msg", TOPIC_IMU, "cdr", {"sampling": imu_sampling, "frame": "FLU"})
        elif key == "fix":
            d = (SCHEMA_FIX, "ros2msg", TOPIC_FIX, "cdr", {})
        elif key == "vel":
            d = (SCHEMA_VEL, "ros2msg", TOPIC_VEL, "cdr", {})
        elif key == "mag":
            d = (SCHEMA_MAG, "ros2msg", TOPIC_MAG, "cdr", {"frame": "FLU"})
        elif key == "odom":
            d = (SCHEMA_ODOM, "ros2msg", TOPIC_ODOM, "cdr", {"role": "odometer", "frame": "FLU"})
        elif truth_encoding == "json":
            d = (SCHEMA_TRUTH, "jsonschema", TOPIC_TRUTH, "json", {"frame": "NED/FRD"})
        elif truth_encoding == "cdr":
            d = (SCHEMA_TRUTH_CDR, "ros2msg", TOPIC_TRUTH, "cdr", {"frame": "NED/FRD"})
        else:
            raise ValueError(f"unknown truth encoding {truth_encoding!r}")
        name, enc, topic, msg_enc, meta = d
        data = json_schema_text(name) if enc == "jsonschema" else ros2_msgdef(name)
        schemas.append((name, enc, data.encode()))
        channels.append((len(schemas), topic, msg_enc, meta))
    return schemas, channels


def encode_streams(log: Log, keys, truth_encoding: str = "cdr") -> list[tuple[np.ndarray, np.ndarray]]:
    """The (log_time, payloads) of each channel key for the messages of ``log`` (or of one piece of a
    log: a stream it lacks gives no messages).

    Conversions: body FRD -> FLU (x, -y, -z); NED -> ENU (E, N, -D) for positions'
    covariances and velocities; lat/lon rad -> deg."""
    t0 = int(log.t0_ns)
    empty = (np.zeros(0, np.int64), np.zeros((0, 0), np.uint8))

    def u8(lt, pay):
        return lt, (pay.view(np.uint8).reshape(len(lt), -1) if pay.dtype.names else pay)

    out = []
    for key in keys:
        if key == "imu":
            imu = log.imu
            ns = _stamps(imu.t, t0, "IMU")
            rec = new_payloads(SCHEMA_IMU, FRAME_IMU, len(imu.t), ns)
            rec["orientation"][:, 3] = 1.0
            rec["orientation_covariance"][:, 0] = -1.0       # REP-145: orientation not provided
            rec["angular_velocity"] = np.asarray(imu.gyro, float) * _FLIP
            rec["linear_acceleration"] = np.asarray(imu.accel, float) * _FLIP
            out.append(u8(ns, rec))
        elif key == "fix":
            gps = log.gps
            if gps is None or not len(gps.t):
                out.append(empty)
                continue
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
            out.append(u8(ns, rec))
        elif key == "vel":
            gps = log.gps
            if gps is None or not len(gps.t) or gps.vel is None:
                out.append(empty)
                continue
            ns = _stamps(gps.t, t0, "GPS")
            vel = np.asarray(gps.vel, float)
            ok = np.isfinite(vel).all(axis=1)
            k = int(ok.sum())
            if not k:
                out.append(empty)
                continue
            rec = new_payloads(SCHEMA_VEL, FRAME_VEL, k, ns[ok])
            rec["linear"] = ned_to_enu(vel[ok])
            if gps.vel_cov is not None:
                vc = cov_ned_to_enu(np.asarray(gps.vel_cov, float)[ok])
                cov = np.zeros((k, 6, 6))
                cov[:, :3, :3] = np.where(np.isfinite(vc), vc, 0.0)
                rec["covariance"] = cov.reshape(k, 36)
            out.append(u8(ns[ok], rec))
        elif key == "mag":
            mag = log.mag
            if mag is None or not len(mag.t):
                out.append(empty)
                continue
            ns = _stamps(mag.t, t0, "magnetometer")
            rec = new_payloads(SCHEMA_MAG, FRAME_MAG, len(mag.t), ns)
            rec["magnetic_field"] = np.asarray(mag.field, float) * _FLIP
            out.append(u8(ns, rec))
        elif key == "odom":
            od = log.odometer
            if od is None or not len(od.t):
                out.append(empty)
                continue
            ns = _stamps(od.t, t0, "odometer")
            rec = new_payloads(SCHEMA_ODOM, FRAME_ODOM, len(od.t), ns)
            rec["linear"][:, 0] = np.asarray(od.speed, float)
            out.append(u8(ns, rec))
        else:
            tr = log.truth
            if tr is None or not len(tr.t):
                out.append(empty)
                continue
            ns = _stamps(tr.t, t0, "truth")
            if truth_encoding == "json":
                out.append((ns, encode_truth_json(tr, ns)))
            elif truth_encoding == "cdr":
                rec = new_payloads(SCHEMA_TRUTH_CDR, FRAME_TRUTH, len(tr.t), ns)
                rec["latitude"] = np.degrees(tr.lat)
                rec["longitude"] = np.degrees(tr.lon)
                rec["altitude"] = tr.h
                rec["velocity_ned"] = tr.vel
                rec["orientation"] = tr.quat
                for name in ("bias_accel", "bias_gyro"):
                    b = getattr(tr, name)
                    rec[name] = np.nan if b is None else b
                out.append(u8(ns, rec))
            else:
                raise ValueError(f"unknown truth encoding {truth_encoding!r}")
    return out


def encode_log(log: Log, truth_encoding: str = "cdr"):
    """Log -> (schemas, channels, metadata, streams) for :func:`_write_container` (see
    :func:`encode_streams` for the conversions)."""
    keys = log_channels(log)
    schemas, channels = channel_defs(keys, log.imu.sampling, truth_encoding)
    return schemas, channels, [("insgps", log_metadata(log))], encode_streams(log, keys, truth_encoding)


def write_mcap(log: Log, path, force: bool = False, *, engine: str = "fast",
               chunk_size: int = CHUNK_SIZE, truth_encoding: str = "cdr") -> Path:
    """Write ``log`` as an MCAP file at ``path`` (atomically; see :func:`atomic_output`).

    ``engine="fast"``: vectorised container writer (default); ``"mcap"``: mcap.writer.Writer.
    The output is a pure function of ``log`` (no wall-clock time, fixed library string)."""
    path = Path(path)
    enc = encode_log(log, truth_encoding)
    with atomic_output(path, force) as tmp:
        with open(tmp, "wb") as f:
            if engine == "fast":
                _write_container(f, *enc, chunk_size=chunk_size)
            elif engine == "mcap":
                _write_container_mcap(f, *enc, chunk_size=chunk_size)
            else:
                raise ValueError(f"unknown MCAP engine {engine!r}")
    return path


def write_mcap_stream(pieces, path, channels, force: bool = False, *, chunk_size: int = CHUNK_SIZE,
                      truth_encoding: str = "cdr") -> Path:
    """Write a log given as consecutive :class:`Log` pieces (each piece's messages after the previous
    piece's; the first one's meta, t0_ns, time_base and IMU sampling are the log's) as
    :func:`write_mcap` writes the whole log, chunk by chunk (memory O(piece)). ``channels``: the
    channel keys of the whole log (:func:`log_channels` of it: known before the first piece, since
    the schemas and channels precede the messages). Atomic as :func:`write_mcap`."""
    path = Path(path)
    keys = list(channels)
    it = iter(pieces)
    with atomic_output(path, force) as tmp:      # an existing output is refused before any work
        first = next(it)
        schemas, chans = channel_defs(keys, first.imu.sampling, truth_encoding)
        with open(tmp, "wb") as f:
            w = _ContainerWriter(f, schemas, chans, [("insgps", log_metadata(first))], chunk_size=chunk_size)
            try:
                w.add(encode_streams(first, keys, truth_encoding))
                del first
                for piece in it:
                    w.add(encode_streams(piece, keys, truth_encoding))
                w.finish()
            finally:
                w.close()
    return path


# =================================================================================================
# MCAP -> Log: see the package mcap/ (the reading side, for our own files and other people's)
# =================================================================================================
def read_mcap(path, **options) -> Log:
    """Read an MCAP file into a :class:`Log` (see :func:`insgps_cli.io.mcap.read_mcap`)."""
    from .mcap import read_mcap as _read
    return _read(path, **options)


def _ros2_decoder(schema):
    from mcap_ros2.decoder import DecoderFactory
    return DecoderFactory().decoder_for("cdr", schema)


def _vec(o, names="xyz"):
    return [float(getattr(o, k)) for k in names]


def _decode_cdr(schema, name: str, payload) -> dict[str, np.ndarray]:
    """Decode one channel's CDR payloads into column arrays (names as in :data:`BODIES`, plus
    ``stamp``). Vectorised when the payloads share one fixed layout, else via mcap_ros2 (a
    cross-check of the writer's layout; the reader uses :mod:`.mcap`)."""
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
