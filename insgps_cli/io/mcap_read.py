"""MCAP -> :class:`insgps_cli.log.Log`: our own files and other people's (ROS 2, Foxglove).

Supported channels (chosen by schema name, see :data:`ROLE_OF`):

==========  ================================================  ================  ======================
role        schema                                            encoding          conversion
==========  ================================================  ================  ======================
imu         ``sensor_msgs/msg/Imu``                           cdr               body FLU -> FRD
                                                                                (REP-145; ``imu_frame
                                                                                ="frd"``: no flip)
gps         ``sensor_msgs/msg/NavSatFix``                     cdr               deg -> rad, covariance
                                                                                ENU -> NED by its type
gps         ``foxglove.LocationFix``                          json, protobuf    same (+ velocity ENU)
gps         ``foxglove_msgs/msg/LocationFix``                 cdr               same
vel         ``geometry_msgs/msg/TwistWithCovarianceStamped``  cdr               ENU -> NED, attached to
            ``geometry_msgs/msg/TwistStamped``                                  the nearest fix
mag         ``sensor_msgs/msg/MagneticField``                 cdr               FLU -> FRD
truth       ``insgps_msgs/msg/Truth`` (ours)                   cdr               deg -> rad (NED/FRD)
truth       ``insgps.Truth`` (ours, before 2026-12)           json              deg -> rad (NED/FRD)
truth       ``nav_msgs/msg/Odometry``                         cdr               ECEF or local ENU ->
                                                                                geodetic, FLU/ENU ->
                                                                                q_b^n FRD/NED
==========  ================================================  ================  ======================

Container: the file is walked record by record (``mmap``; no summary needed), so files from any
writer read the same way: chunked or not, zstd / lz4 / uncompressed chunks, with or without
message indexes, chunk indexes, statistics or summary, summaries without schema or channel
records. The summary, when present and intact, supplies the message counts and lets chunks that
hold no wanted channel be skipped without decompressing them. Every chunk used is CRC-checked
(and the data section CRC when nothing was skipped). A chunk that fails its CRC or does not
decompress is skipped when an intact record follows it, and reading goes on; otherwise, and for
a truncated file, reading stops after the last complete, intact chunk (unchunked: message). One
warning line says what was lost.

Decoding: fixed-layout CDR is decoded with numpy over the chunk bytes, grouped by payload length
and string lengths (frame ids may differ between messages), little- or big-endian, trailing
padding allowed; whatever does not fit goes through ``mcap_ros2`` message by message. The first
message of every CDR channel is cross-checked against ``mcap_ros2`` when its schema is a
``ros2msg`` text.

Time: header.stamp (``time="log"``: the MCAP log time); a zero stamp falls back to the log time.
Messages are sorted; exact duplicates (same time, same bytes) are dropped, and of messages with
the same time but different content the first is kept; both are counted in the warnings.
"""

from __future__ import annotations

import contextlib
import io
import json
import mmap
import re
import struct
import zlib
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..errors import InsgpsError, LogError, UsageError
from ..log import Gps, Imu, Log, Mag, Truth
from .mcap_log import (_MAGIC, _MSG_HDR, _OP_CHANNEL, _OP_CHUNK, _OP_DATA_END, _OP_FOOTER, _OP_HEADER,
                       _OP_MESSAGE, _OP_MESSAGE_INDEX, _OP_METADATA, _OP_SCHEMA, _OP_STATISTICS,
                       _decode_json_list, cov_ned_to_enu, decode_json_block, ned_to_enu)

S_IMU = "sensor_msgs/msg/Imu"
S_FIX = "sensor_msgs/msg/NavSatFix"
S_TWC = "geometry_msgs/msg/TwistWithCovarianceStamped"
S_TW = "geometry_msgs/msg/TwistStamped"
S_MAG = "sensor_msgs/msg/MagneticField"
S_ODOM = "nav_msgs/msg/Odometry"
S_LOCFIX = "foxglove.LocationFix"
S_LOCFIX_ROS = "foxglove_msgs/msg/LocationFix"   # the same in ROS 2 (CDR), as foxglove_msgs defines it
S_TRUTH = "insgps.Truth"                  # our JSON truth (logs written before 2026-12)
S_TRUTH_CDR = "insgps_msgs/msg/Truth"     # our CDR truth

ROLES = ("imu", "gps", "vel", "mag", "truth")
ROLE_OF = {S_IMU: "imu", S_FIX: "gps", S_LOCFIX: "gps", S_LOCFIX_ROS: "gps", S_TWC: "vel", S_TW: "vel", S_MAG: "mag",
           S_ODOM: "truth", S_TRUTH: "truth", S_TRUTH_CDR: "truth"}
ROLE_NAME = {"imu": "IMU", "gps": "GPS fix", "vel": "GPS velocity", "mag": "magnetometer", "truth": "truth"}
ROLE_FLAG = {r: f"--{r}-topic" for r in ROLES}
CDR_SCHEMAS = (S_IMU, S_FIX, S_LOCFIX_ROS, S_TWC, S_TW, S_MAG, S_ODOM, S_TRUTH_CDR)
JSON_SCHEMAS = (S_LOCFIX, S_TRUTH)


class _Irregular(Exception):
    """Raised by a block decoder to have every channel collected raw and decoded at once instead
    (the reference for the block-by-block decode; see :class:`_RawChannels`)."""


class _Damaged(Exception):
    """The file is damaged at this point: reading stops, what was read before is kept."""


class _Bad(Exception):
    """A malformed record (field overruns its record)."""


class _BadChunk(_Damaged):
    """A chunk whose header or compressed records are damaged, found before any of its messages
    was delivered: when the records after it are intact (see _Scan._next_is_intact) only this
    chunk is lost."""


# =================================================================================================
# Records
# =================================================================================================
@dataclass
class Schema:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass
class Channel:
    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: dict


class _Cur:
    """Bounds-checked reader of one record body."""

    __slots__ = ("b", "p", "end")

    def __init__(self, b, p: int = 0, end: int | None = None):
        self.b, self.p, self.end = b, p, (len(b) if end is None else end)

    def take(self, n: int) -> int:
        if n < 0 or self.p + n > self.end:
            raise _Bad("a field overruns its record")
        s = self.p
        self.p += n
        return s

    def u(self, fmt: str):
        s = self.take(struct.calcsize(fmt))
        return struct.unpack_from(fmt, self.b, s)

    def blob(self, lenfmt: str = "<I") -> bytes:
        (n,) = self.u(lenfmt)
        s = self.take(n)
        return bytes(self.b[s:s + n])

    def str(self) -> str:
        return self.blob().decode("utf-8", "replace")

    def map(self) -> dict:
        (n,) = self.u("<I")
        end = self.p + n
        if end > self.end:
            raise _Bad("a map overruns its record")
        out = {}
        while self.p < end:
            k = self.str()
            out[k] = self.str()
        if self.p != end:
            raise _Bad("a map overruns its length")
        return out


def _parse_schema(b) -> Schema:
    c = _Cur(b)
    (sid,) = c.u("<H")
    return Schema(sid, c.str(), c.str(), c.blob())


def _parse_channel(b) -> Channel:
    c = _Cur(b)
    cid, sid = c.u("<HH")
    return Channel(cid, sid, c.str(), c.str(), c.map())


def _parse_metadata(b) -> tuple[str, dict]:
    c = _Cur(b)
    return c.str(), c.map()


def _parse_statistics(b) -> tuple[int, dict[int, int]]:
    c = _Cur(b)
    (n,) = c.u("<Q")
    c.u("<HIIII")
    c.u("<QQ")
    (ln,) = c.u("<I")
    if ln % 10:
        raise _Bad("bad channel_message_counts")
    s = c.take(ln)
    counts = {}
    for k in range(ln // 10):
        cid, cnt = struct.unpack_from("<HQ", b, s + 10 * k)
        counts[cid] = cnt
    return n, counts


@dataclass
class _Summary:
    footer: bool = False                     # the file ends with a footer record and the magic
    present: bool = False                    # a footer with a summary section was found and parsed
    problem: str | None = None               # why an existing footer/summary could not be used
    schemas: dict = field(default_factory=dict)
    channels: dict = field(default_factory=dict)
    counts: dict | None = None               # statistics.channel_message_counts
    n_messages: int | None = None

    @property
    def complete(self) -> bool:
        """Channels and schemas of every listed channel are in the summary."""
        return (self.present and self.problem is None and bool(self.channels)
                and all(ch.schema_id == 0 or ch.schema_id in self.schemas for ch in self.channels.values()))


def _read_summary(mm, size: int) -> _Summary:
    """Footer + summary section (a file without them, e.g. truncated, gives ``present=False``)."""
    s = _Summary()
    if size < 8 + 29 + 8 or mm[size - 8:size] != _MAGIC:
        return s
    fp = size - 8 - 29
    op, ln = struct.unpack_from("<BQ", mm, fp)
    if op != _OP_FOOTER or ln != 20:
        s.problem = "no footer record before the closing magic"
        return s
    start, _offs, crc = struct.unpack_from("<QQI", mm, fp + 9)
    s.footer = True
    if start == 0:
        return s                               # written without a summary
    if not 8 <= start <= fp:
        s.problem = f"footer points to a summary at byte {start}, outside the file"
        return s
    if crc != 0 and zlib.crc32(mm[start:fp + 9 + 16]) != crc:
        s.problem = "summary CRC mismatch"
        return s
    pos = start
    try:
        while pos < fp:
            op, ln = struct.unpack_from("<BQ", mm, pos)
            end = pos + 9 + ln
            if end > fp:
                raise _Bad("a summary record overruns the summary section")
            if op == _OP_SCHEMA:
                sc = _parse_schema(mm[pos + 9:end])
                s.schemas[sc.id] = sc
            elif op == _OP_CHANNEL:
                ch = _parse_channel(mm[pos + 9:end])
                s.channels[ch.id] = ch
            elif op == _OP_STATISTICS:
                s.n_messages, s.counts = _parse_statistics(mm[pos + 9:end])
            pos = end
    except (_Bad, struct.error) as e:
        s.problem = f"summary section unreadable ({e})"
        s.schemas, s.channels, s.counts, s.n_messages = {}, {}, None, None
        return s
    s.present = True
    return s


_MAX_CHUNK = 4 << 30          # as mcap's record size limit


def _decompress(compression: str, data, size: int) -> bytes:
    if compression == "":
        return bytes(data)
    try:
        if compression == "zstd":
            import zstandard
            declared = zstandard.frame_content_size(data)
            if declared not in (-1, size):
                raise _Damaged(f"zstd frame holds {declared} bytes, the chunk header says {size}")
            return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
        if compression == "lz4":
            import lz4.frame
            declared = lz4.frame.get_frame_info(data).get("content_size") or 0
            if declared not in (0, size):
                raise _Damaged(f"lz4 frame holds {declared} bytes, the chunk header says {size}")
            return lz4.frame.decompress(data)
    except _Damaged:
        raise
    except Exception as e:  # noqa: BLE001 - zstandard.ZstdError, lz4's RuntimeError, ...
        raise _Damaged(f"{compression} decompression failed ({e})") from None
    raise _Damaged(f"unsupported chunk compression {compression!r}")


_PREFETCH = True     # inflate the next chunk in a worker thread (see _Scan._prefetch)


def _inflate(comp: str, mm, d0: int, rlen: int, usize: int, ucrc: int) -> bytes:
    """A chunk's records: decompressed, length and CRC checked (_Damaged otherwise)."""
    if usize > _MAX_CHUNK:
        raise _Damaged(f"implausible uncompressed size {usize}")
    with memoryview(mm) as whole, whole[d0:d0 + rlen] as data:    # no copy of the compressed bytes
        buf = _decompress(comp, data, usize)
    if len(buf) != usize:
        raise _Damaged(f"decompressed to {len(buf)} bytes, expected {usize}")
    if ucrc != 0 and zlib.crc32(buf) != ucrc:
        raise _Damaged("CRC mismatch")
    return buf


# =================================================================================================
# Linear scan of the file
# =================================================================================================
_TOP_FLUSH = 1 << 16
_RELEASE = 64 << 20          # bytes walked between releases of the mapped pages


def _same_run(u8: np.ndarray, pos: int, end: int, ln: int, w: int) -> int:
    """How many message records of body length ``ln`` follow each other from ``pos`` (at most w):
    the bytes from pos seen as a (k, 9 + ln) matrix, every row checked (opcode, length)."""
    step = 9 + ln
    k = min((end - pos) // step, w)
    if k < 1:
        return 0
    mat = u8[pos:pos + k * step].reshape(k, step)
    good = (mat[:, 0] == _OP_MESSAGE) & (np.ascontiguousarray(mat[:, 1:9]).view("<u8")[:, 0] == ln)
    return k if good.all() else int(np.argmin(good))


class _Msgs:
    """Message records found by walking, in file order: single records and verified runs."""

    __slots__ = ("cids", "offs", "lens", "lts", "runs", "n")

    def __init__(self):
        self.cids, self.offs, self.lens, self.lts, self.runs, self.n = [], [], [], [], [], 0

    def one(self, cid, off, ln, lt):
        self.cids.append(cid)
        self.offs.append(off)
        self.lens.append(ln)
        self.lts.append(lt)
        self.n += 1

    def run(self, pos, step, m):
        self.runs.append((pos, step, m))
        self.n += m

    def arrays(self, u8):
        """(channel ids, payload offsets, payload lengths, log times), int64, in file order."""
        parts = []
        if self.cids:
            parts.append((np.array(self.cids, np.int64), np.array(self.offs, np.int64),
                          np.array(self.lens, np.int64), np.array(self.lts, np.uint64).astype(np.int64)))
        for pos, step, m in self.runs:
            mat = u8[pos:pos + m * step].reshape(m, step)
            parts.append((np.ascontiguousarray(mat[:, 9:11]).view("<u2")[:, 0].astype(np.int64),
                          pos + 31 + np.arange(m, dtype=np.int64) * step, np.full(m, step - 31, np.int64),
                          np.ascontiguousarray(mat[:, 15:23]).view("<u8")[:, 0].astype(np.int64)))
        if len(parts) == 1:
            return parts[0]
        out = [np.concatenate([p[i] for p in parts]) for i in range(4)]
        o = np.argsort(out[1], kind="stable")
        return [a[o] for a in out]


class _Runs:
    """When to try :func:`_same_run` while walking: after two equal messages in a row; a try that
    finds a short run pauses the tries for a while (interleaved channels), long runs widen them."""

    __slots__ = ("w", "cool")

    def __init__(self):
        self.w, self.cool = 32, 0

    def after(self, m: int) -> None:
        if m < 16:
            self.w, self.cool = 32, 64
        elif m == self.w:
            self.w = min(2 * self.w, 1 << 16)


class _Scan:
    """Walks the records of an MCAP file held in ``mm`` and hands the messages of wanted channels
    to ``sink.add_block(cid, u8, offsets, lengths, log_times)`` (chunk by chunk, in file order)."""

    def __init__(self, mm, size: int, summary: _Summary, sink, want: Callable[[Channel, Schema | None], bool]):
        self.mm, self.size, self.sink, self.want_fn = mm, size, sink, want
        self.summary = summary
        self.schemas: dict[int, Schema] = dict(summary.schemas) if summary.problem is None else {}
        self.channels: dict[int, Channel] = dict(summary.channels) if summary.problem is None else {}
        self.skippable = set(summary.channels) if summary.complete else set()
        self.metadata: dict[str, dict] = {}
        self.header: tuple[str, str] | None = None
        self.counts: dict[int, int] = {}
        self.lt_min: dict[int, int] = {}
        self.lt_max: dict[int, int] = {}
        self.n_chunks = 0
        self.n_skipped = 0
        self.data_end = False
        self.stop: dict | None = None          # why reading stopped early (see _stop_warning)
        self.bad_chunks: list[dict] = []       # damaged chunks skipped, reading went on after them
        self.crc_note: str | None = None
        self.end_pos = 8                       # end of the last record read completely
        self._wanted: dict[int, bool] = {}
        self._top = _Msgs()
        self._u8: np.ndarray | None = None     # the file as uint8 while run() runs
        self._released = 0
        self._crc, self._crc_pos = 0, 0         # running data-section CRC of the bytes before _crc_pos
        self.unchunked = 0
        self._pool = None                       # one thread inflating the next chunk (see _prefetch)
        self._ahead: dict[int, object] = {}     # chunk record position -> Future of its bytes

    # ---- channels ----
    def wanted(self, cid: int) -> bool:
        w = self._wanted.get(cid)
        if w is None:
            ch = self.channels.get(cid)
            if ch is None:
                return False
            sc = self.schemas.get(ch.schema_id) if ch.schema_id else None
            if ch.schema_id and sc is None:
                return False                   # not resolvable (yet): never decoded
            w = self._wanted[cid] = bool(self.want_fn(ch, sc))
        return w

    def resolved(self, cid: int) -> bool:
        ch = self.channels.get(cid)
        return ch is not None and (ch.schema_id == 0 or ch.schema_id in self.schemas)

    def _count(self, cid: int, lts: np.ndarray) -> None:
        if not len(lts):
            return
        self.counts[cid] = self.counts.get(cid, 0) + len(lts)
        lo, hi = int(lts.min()), int(lts.max())
        self.lt_min[cid] = min(lo, self.lt_min.get(cid, lo))
        self.lt_max[cid] = max(hi, self.lt_max.get(cid, hi))

    def _register(self, op: int, body) -> None:
        if op == _OP_SCHEMA:
            sc = _parse_schema(body)
            self.schemas.setdefault(sc.id, sc)
        else:
            ch = _parse_channel(body)
            if ch.id not in self.channels:
                self.channels[ch.id] = ch
                self._wanted.pop(ch.id, None)

    # ---- walk ----
    def run(self) -> None:
        mm, n = self.mm, self.size
        pos = 8
        unpack = struct.unpack_from
        runs = _Runs()
        self._u8 = np.frombuffer(mm, np.uint8)
        try:
            self._run(mm, n, pos, unpack, runs)
            flush = getattr(self.sink, "flush", None)
            if flush is not None:
                flush()                         # decode the last batch here (a decoder may raise _Irregular)
        except BaseException:
            if isinstance(self.sink, _DecodedChannels):
                self.sink.discard()             # held blocks may be views of the mapping
            raise
        finally:
            if self._pool is not None:          # no thread may still read the mapping after this
                self._pool.shutdown(wait=True, cancel_futures=True)
                self._pool = None
            self._ahead.clear()
            del self._u8

    def _run(self, mm, n, pos, unpack, runs) -> None:
        try:
            while True:
                if pos == n:
                    self.stop = {"kind": "unfinished", "pos": pos}
                    break
                if pos + 9 > n:
                    self.stop = {"kind": "truncated", "pos": pos, "op": None}
                    break
                op, ln = unpack("<BQ", mm, pos)
                end = pos + 9 + ln
                if end > n:
                    st = {"kind": "truncated", "pos": pos, "op": op}
                    if op == _OP_CHUNK:
                        st["t_span"] = _chunk_span(mm, pos, n)
                    self.stop = st
                    break
                if op == _OP_MESSAGE:
                    if ln < 22:
                        raise _Damaged(f"message record at byte {pos} is too short")
                    cid, _seq, lt = unpack("<HIQ", mm, pos + 9)
                    top = self._top
                    top.one(cid, pos + 31, ln - 22, lt)
                    self.unchunked += 1
                    if runs.cool:
                        runs.cool -= 1
                    elif end + 9 <= n and mm[end] == _OP_MESSAGE and unpack("<Q", mm, end + 1)[0] == ln:
                        m = _same_run(self._u8, end, n, ln, runs.w)
                        runs.after(m)
                        if m:
                            top.run(end, 9 + ln, m)
                            self.unchunked += m
                            end += m * (9 + ln)
                    if top.n >= _TOP_FLUSH:
                        self._flush_top()
                        if end - self._released > _RELEASE:
                            self._release(end)
                elif op == _OP_CHUNK:
                    q, mis = end, []
                    while q + 9 <= n and mm[q] == _OP_MESSAGE_INDEX:
                        (l2,) = unpack("<Q", mm, q + 1)
                        if q + 9 + l2 > n:
                            break
                        mis.append((q, q + 9 + l2))
                        q += 9 + l2
                    self._flush_top()
                    self._prefetch(q)
                    k_chunk = self.n_chunks + len(self.bad_chunks) + 1
                    try:
                        self._chunk(pos, end, mis)
                    except _BadChunk as e:
                        if not self._next_is_intact(q):
                            raise _Damaged(f"chunk {k_chunk} at byte {pos}: {e}") from None
                        # only this chunk is lost: its message indexes (outside it) tell what it held
                        index = _message_index(mm, mis) or {}
                        self.bad_chunks.append({"chunk": k_chunk, "pos": pos, "why": str(e),
                                                "lost": {k: len(v) for k, v in index.items()},
                                                "t_span": _chunk_span(mm, pos, end)})
                        self.end_pos = pos = q
                        continue
                    except _Damaged as e:
                        raise _Damaged(f"chunk {k_chunk} at byte {pos}: {e}") from None
                    except (_Bad, struct.error, ValueError, UnicodeError) as e:
                        raise _Damaged(f"chunk {k_chunk} at byte {pos}: bad record ({e})") from None
                    self.n_chunks += 1
                    self.end_pos = pos = q
                    if pos - self._released > _RELEASE:
                        self._release(pos)
                    continue
                elif op in (_OP_SCHEMA, _OP_CHANNEL):
                    self._register(op, mm[pos + 9:end])
                elif op == _OP_METADATA:
                    name, d = _parse_metadata(mm[pos + 9:end])
                    self.metadata[name] = d
                elif op == _OP_HEADER:
                    c = _Cur(mm[pos + 9:end])
                    self.header = (c.str(), c.str())
                elif op == _OP_DATA_END:
                    self._flush_top()
                    (crc,) = unpack("<I", mm, pos + 9) if ln >= 4 else (0,)
                    if crc and not self.n_skipped:
                        if zlib.crc32(mm[self._crc_pos:pos], self._crc) != crc:
                            self.crc_note = "data section CRC mismatch"
                    self.data_end = True
                    self.end_pos = end
                    break
                elif op == _OP_FOOTER:
                    self.data_end = True
                    break
                elif op == 0 or 0x10 <= op <= 0x7F:
                    raise _Damaged(f"invalid record opcode 0x{op:02x} at byte {pos}")
                self.end_pos = pos = end
            self._flush_top()
        except _Damaged as e:
            self.stop = {"kind": "damaged", "pos": pos, "why": str(e)}
        except (_Bad, struct.error, UnicodeError, ValueError) as e:
            self.stop = {"kind": "damaged", "pos": pos, "why": f"bad record at byte {pos} ({e})"}
        self._flush_top()            # the complete messages before a damaged or truncated record

    def _next_is_intact(self, q: int) -> bool:
        """After a damaged chunk whose record ends at ``q`` (its message indexes included): True when
        the file goes on there with an intact record, so the chunk's own length field was right.
        Only a chunk whose header fields add up to its record length, a schema, channel or
        metadata record whose fields fill it, the data-end record, or the end of the file counts
        (a wrong length lands on such a record with odds of ~2^-60)."""
        mm, n = self.mm, self.size
        if q == n:
            return True
        if q + 9 > n:
            return False
        op, ln = struct.unpack_from("<BQ", mm, q)
        if op == _OP_DATA_END:
            return ln == 4 and q + 13 <= n
        if q + 9 + ln > n:
            return False
        if op == _OP_CHUNK:
            if ln < 40:
                return False
            (clen,) = struct.unpack_from("<I", mm, q + 9 + 28)
            if clen > 16 or 32 + clen + 8 > ln:
                return False
            comp = bytes(mm[q + 41:q + 41 + clen])
            (rlen,) = struct.unpack_from("<Q", mm, q + 41 + clen)
            return comp in (b"", b"zstd", b"lz4") and 32 + clen + 8 + rlen == ln
        # schema (id, name, encoding, data), channel (id, schema id, topic, encoding, metadata) and
        # metadata (name, map) records between chunks: their length-prefixed fields must fill them
        fields = {_OP_SCHEMA: (2, 3), _OP_CHANNEL: (4, 3), _OP_METADATA: (0, 2)}.get(op)
        if fields is None:
            return False
        p, end = q + 9 + fields[0], q + 9 + ln
        for _ in range(fields[1]):
            if p + 4 > end:
                return False
            p += 4 + struct.unpack_from("<I", mm, p)[0]
        return p == end

    def _release(self, pos: int) -> None:
        """Drop the mapped pages before ``pos`` from memory (they are read again if needed), after
        adding them to the running data-section CRC."""
        if not self.n_skipped:
            for a in range(self._crc_pos, pos, 1 << 24):
                self._crc = zlib.crc32(self.mm[a:min(pos, a + (1 << 24))], self._crc)
            self._crc_pos = pos
        upto = pos // mmap.PAGESIZE * mmap.PAGESIZE
        if upto > 0 and hasattr(self.mm, "madvise") and hasattr(mmap, "MADV_DONTNEED"):
            try:
                self.mm.madvise(mmap.MADV_DONTNEED, 0, upto)
            except (OSError, ValueError):
                pass
        self._released = pos

    def _flush_top(self) -> None:
        top = self._top
        if not top.n:
            return
        self._top = _Msgs()
        self._deliver(self._u8, *top.arrays(self._u8))

    def _deliver(self, u8, cids, offs, lens, lts) -> None:
        for cid in np.unique(cids).tolist():
            sel = cids == cid
            lt = lts[sel]
            self._count(cid, lt)
            if self.wanted(cid):
                self.sink.add_block(cid, u8, offs[sel], lens[sel], lt)

    def _prefetch(self, q: int) -> None:
        """Start inflating (decompression and CRC, which release the GIL) the chunk record at ``q``
        in a worker thread, so that it overlaps the decoding of the chunk before it. Only a
        well-formed record that will not be skipped; anything odd is left to the main walk, which
        reports it in order. At most one chunk is in flight (memory stays bounded)."""
        mm, n = self.mm, self.size
        if not _PREFETCH or q + 9 > n or mm[q] != _OP_CHUNK or q in self._ahead:
            return
        try:
            (ln,) = struct.unpack_from("<Q", mm, q + 1)
            if q + 9 + ln > n:
                return
            c = _Cur(mm, q + 9, q + 9 + ln)
            _t0, _t1, usize, ucrc = c.u("<QQQI")
            comp = c.blob().decode("ascii", "replace")
            (rlen,) = c.u("<Q")
            d0 = c.take(rlen)
        except (_Bad, struct.error):
            return
        if usize > _MAX_CHUNK or comp not in ("zstd", "lz4", ""):
            return
        if self.skippable and self._would_skip(q + 9 + ln):
            return
        if self._pool is None:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="insgps-mcap")
        self._ahead[q] = self._pool.submit(_inflate, comp, mm, d0, rlen, usize, ucrc)

    def _would_skip(self, q: int) -> bool:
        """True when the message indexes after a chunk ending at ``q`` name only channels that are
        known now and not wanted (such a chunk is skipped without inflating it)."""
        mm, n, cids = self.mm, self.size, []
        while q + 15 <= n and mm[q] == _OP_MESSAGE_INDEX:
            (l2,) = struct.unpack_from("<Q", mm, q + 1)
            cids.append(struct.unpack_from("<H", mm, q + 9)[0])
            q += 9 + l2
        return bool(cids) and all(self.resolved(k) and k in self.skippable and not self.wanted(k) for k in cids)

    def _chunk(self, pos: int, end: int, mis) -> None:
        mm = self.mm
        fut = self._ahead.pop(pos, None)
        try:
            c = _Cur(mm, pos + 9, end)
            _t0, _t1, usize, ucrc = c.u("<QQQI")
            comp = c.blob().decode("ascii", "replace")
            (rlen,) = c.u("<Q")
            d0 = c.take(rlen)
        except (_Bad, struct.error) as e:
            if fut is not None:
                fut.cancel()
            raise _BadChunk(f"bad chunk header ({e})") from None
        index = _message_index(mm, mis)
        resolved = index is not None and all(self.resolved(k) for k in index)
        if (resolved and all(k in self.skippable for k in index) and not any(self.wanted(k) for k in index)):
            for k, arr in index.items():
                self._count(k, arr[:, 0].astype(np.int64))
            self.n_skipped += 1
            if fut is not None:
                fut.cancel()
            return
        try:
            buf = fut.result() if fut is not None else _inflate(comp, mm, d0, rlen, usize, ucrc)
        except _Damaged as e:                  # nothing of this chunk was delivered yet
            raise _BadChunk(str(e)) from None
        u8 = np.frombuffer(buf, np.uint8)
        if resolved and self._gather(u8, index):
            return
        self._walk(buf, u8)

    def _gather(self, u8: np.ndarray, index: dict[int, np.ndarray]) -> bool:
        """Messages located through the chunk's message indexes (vectorised); False when an index
        does not match the chunk (then the chunk is walked)."""
        size = len(u8)
        got = []
        if size < 31:
            return False
        win = np.lib.stride_tricks.sliding_window_view(u8, 31)
        for cid, arr in index.items():
            off = arr[:, 1]
            if len(off) == 0:
                continue
            if int(off.max()) > size - 31:
                return False
            off = np.sort(off.astype(np.int64))
            if len(off) > 1 and (np.diff(off) <= 0).any():
                return False
            h = win[off].view(_MSG_HDR)[:, 0]
            ln = h["len"].astype(np.int64)
            if ((h["op"] != _OP_MESSAGE).any() or (h["ch"] != cid).any() or (ln < 22).any()
                    or (off + 9 + ln > size).any()):
                return False
            got.append((cid, off + 31, ln - 22, h["log"].astype(np.int64)))
        for cid, offs, lens, lts in got:
            self._count(cid, lts)
            if self.wanted(cid):
                self.sink.add_block(cid, u8, offs, lens, lts)
        return True

    def _walk(self, buf: bytes, u8: np.ndarray) -> None:
        pos, end = 0, len(buf)
        unpack = struct.unpack_from
        msgs, runs = _Msgs(), _Runs()
        while pos + 9 <= end:
            op, ln = unpack("<BQ", buf, pos)
            e = pos + 9 + ln
            if e > end:
                raise _Damaged(f"record at byte {pos} of the chunk overruns it")
            if op == _OP_MESSAGE:
                if ln < 22:
                    raise _Damaged(f"message record at byte {pos} of the chunk is too short")
                cid, _s, lt = unpack("<HIQ", buf, pos + 9)
                msgs.one(cid, pos + 31, ln - 22, lt)
                if runs.cool:
                    runs.cool -= 1
                elif e + 9 <= end and buf[e] == _OP_MESSAGE and unpack("<Q", buf, e + 1)[0] == ln:
                    m = _same_run(u8, e, end, ln, runs.w)
                    runs.after(m)
                    if m:
                        msgs.run(e, 9 + ln, m)
                        e += m * (9 + ln)
            elif op == _OP_SCHEMA or op == _OP_CHANNEL:
                self._register(op, buf[pos + 9:e])
            pos = e
        if pos != end:
            raise _Damaged("chunk ends inside a record")
        if msgs.n:
            self._deliver(u8, *msgs.arrays(u8))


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
    S_TWC: (("linear", "f8", 3), ("covariance", "f8", 36)),
    S_TW: (("linear", "f8", 3),),
    S_MAG: (("magnetic_field", "f8", 3),),
    S_ODOM: (("position", "f8", 3), ("orientation", "f8", 4), ("linear", "f8", 3), ("angular", "f8", 3)),
    S_TRUTH_CDR: (("latitude", "f8", 1), ("longitude", "f8", 1), ("altitude", "f8", 1), ("velocity_ned", "f8", 3),
                  ("orientation", "f8", 4), ("bias_accel", "f8", 3), ("bias_gyro", "f8", 3)),
}


def _xyz(o, names="xyz"):
    return [float(getattr(o, k)) for k in names]


#: the same columns from an mcap_ros2-decoded message (the reference and the fallback)
ROS2_GET: dict[str, Callable] = {
    S_IMU: lambda m: (_xyz(m.angular_velocity), _xyz(m.linear_acceleration)),
    S_FIX: lambda m: (m.status.status, m.latitude, m.longitude, m.altitude, list(m.position_covariance),
                      m.position_covariance_type),
    S_LOCFIX_ROS: lambda m: (m.latitude, m.longitude, m.altitude, list(m.position_covariance),
                             m.position_covariance_type),
    S_TWC: lambda m: (_xyz(m.twist.twist.linear), list(m.twist.covariance)),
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

    Returns (ok (k,) bool, columns {field: (k, ...)} for :data:`CDR_OUT` plus ``sec``/``nanosec``,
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
        cols[f][idx] = rec[f]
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


# =================================================================================================
# Row hashes (exact-duplicate test without keeping every payload)
# =================================================================================================
_HASH_K = np.random.default_rng(0x1C4A5).integers(1, 2 ** 62, 64, dtype=np.uint64) * np.uint64(2) + np.uint64(1)


def _coeffs(w: int) -> np.ndarray:
    global _HASH_K
    if w > len(_HASH_K):
        extra = np.random.default_rng(len(_HASH_K)).integers(1, 2 ** 62, w, dtype=np.uint64)
        extra = extra * np.uint64(2) + np.uint64(1)
        _HASH_K = np.concatenate([_HASH_K, extra])
    return _HASH_K[:w]


def row_hash(mat: np.ndarray) -> np.ndarray:
    """(k, L) uint8 -> (k,) uint64: a 64-bit hash of each row's bytes and length."""
    k, L = mat.shape
    w = (L + 7) // 8
    if L % 8:
        p = np.zeros((k, w * 8), np.uint8)
        p[:, :L] = mat
    else:
        p = np.ascontiguousarray(mat)
    h = p.view("<u8") @ _coeffs(w) if w else np.zeros(k, np.uint64)
    return h ^ np.uint64((L * 0x9E3779B97F4A7C15) & 0xFFFFFFFFFFFFFFFF)


# =================================================================================================
# Per-channel decoders
# =================================================================================================
def _rows(u8: np.ndarray, offs: np.ndarray, L: int) -> np.ndarray:
    """(k, L) copy of the payloads of length L at ``offs``."""
    if L == 0:
        return np.zeros((len(offs), 0), np.uint8)
    return np.lib.stride_tricks.sliding_window_view(u8, L)[offs]


class _Decoder:
    """Decodes the blocks of one channel into columns (only rows that decode are kept)."""

    def __init__(self, name: str, schema: Schema | None, topic: str):
        self.name, self.schema, self.topic = name, schema, topic
        self.bad = 0                          # messages that could not be decoded
        self.bad_why: str | None = None
        self.strings: dict[str, set] = {}
        self.notes: list[str] = []

    def decode(self, u8, offs, lens, lts) -> dict:
        n = len(offs)
        if n == 0:
            return {}
        groups = [(None, int(lens[0]))] if (lens == lens[0]).all() else [
            (np.flatnonzero(lens == L), int(L)) for L in np.unique(lens)]
        parts = []
        for idx, L in groups:
            o = offs if idx is None else offs[idx]
            mat = _rows(u8, o, L)
            ok, cols = self.decode_mat(mat)
            cols["hash"] = row_hash(mat)
            cols["log_time"] = lts if idx is None else lts[idx]
            if idx is not None:
                cols["#order"] = idx
            if not ok.all():
                self.bad += int((~ok).sum())
                cols = {k: v[ok] for k, v in cols.items()}
            parts.append(cols)
        out = parts[0] if len(parts) == 1 else _concat(parts)
        if "#order" in out:
            o = np.argsort(out.pop("#order"), kind="stable")
            out = {k: v[o] for k, v in out.items()}
        return out

    def decode_mat(self, mat) -> tuple[np.ndarray, dict]:
        raise NotImplementedError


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


class _TruthJsonDecoder(_Decoder):
    """``insgps.Truth`` JSON (fixed-width numbers: vectorised; anything else: json.loads)."""

    def __init__(self, name, schema, topic):
        super().__init__(name, schema, topic)
        self.first: dict[int, bytes] = {}

    def decode_mat(self, mat):
        k = len(mat)
        cols = None
        if k:
            # the layout (number spans) of the channel's first payload of this length: parsed once
            first = self.first.setdefault(mat.shape[1], mat[0].tobytes())
            cols = decode_json_block(mat, first)
        ok = np.ones(k, bool)
        if cols is None:
            rows = [r.tobytes() for r in mat]
            good = []
            for i, r in enumerate(rows):
                try:
                    if not isinstance(json.loads(r), dict):
                        raise ValueError
                    good.append(i)
                except ValueError:
                    ok[i] = False
            if not good:
                self.bad_why = self.bad_why or "not a JSON object"
                return ok, {"stamp": np.zeros(k, np.int64)}
            sub = _decode_json_list([rows[i] for i in good])
            cols = {}
            for p, v in sub.items():
                full = np.full(k, np.nan) if v.dtype.kind == "f" or not ok.all() else np.zeros(k, v.dtype)
                full[good] = v
                cols[p] = full
        if not ok.all():
            self.bad_why = self.bad_why or "not a JSON object"
        sec = cols.get(("timestamp", "sec"))
        nsec = cols.get(("timestamp", "nsec"))
        if sec is None or nsec is None:
            stamp = np.zeros(k, np.int64)
        else:
            fin = np.isfinite(sec) & np.isfinite(nsec)
            stamp = np.where(fin, np.nan_to_num(sec).astype(np.int64) * 1_000_000_000
                             + np.nan_to_num(nsec).astype(np.int64), 0)
        cols = {p: v for p, v in cols.items() if p[0] != "timestamp"}
        cols["stamp"] = stamp
        return ok, cols


def _num(v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError("not a number")
    return float(v)


class _LocationFixJsonDecoder(_Decoder):
    """``foxglove.LocationFix`` as JSON."""

    def decode_mat(self, mat):
        k = len(mat)
        ok = np.zeros(k, bool)
        st = np.zeros(k, np.int64)
        lat, lon, alt = np.full(k, np.nan), np.full(k, np.nan), np.full(k, np.nan)
        cov = np.full((k, 9), np.nan)
        ctype = np.zeros(k, np.uint8)
        vel = np.full((k, 3), np.nan)
        rows = [r.tobytes() for r in mat]
        try:
            objs = json.loads(b"[" + b",".join(rows) + b"]")
        except ValueError:
            objs = []
            for r in rows:
                try:
                    objs.append(json.loads(r))
                except ValueError:
                    objs.append(None)
        frames = self.strings.setdefault("frame_id", set())
        for i, o in enumerate(objs):
            try:
                if not isinstance(o, dict):
                    raise ValueError("not a JSON object")
                lat[i], lon[i], alt[i] = _num(o["latitude"]), _num(o["longitude"]), _num(o["altitude"])
                ts = o.get("timestamp")
                if isinstance(ts, dict):
                    ns = ts.get("nsec", ts.get("nanosec", 0))
                    st[i] = int(_num(ts.get("sec", 0))) * 1_000_000_000 + int(_num(ns))
                c = o.get("position_covariance")
                if isinstance(c, list) and len(c) == 9:
                    cov[i] = [_num(x) if x is not None else np.nan for x in c]
                t = o.get("position_covariance_type", 0)
                ctype[i] = int(t) if isinstance(t, int) and 0 <= t < 256 else 255
                v = o.get("velocity")
                if isinstance(v, dict):
                    vel[i] = [_num(v[a]) for a in "xyz"]
                if len(frames) < 8 and isinstance(o.get("frame_id"), str):
                    frames.add(o["frame_id"])
                ok[i] = True
            except (KeyError, ValueError, TypeError, OverflowError) as e:
                self.bad_why = self.bad_why or f"{type(e).__name__}: {e}"
        return ok, {"stamp": st, "latitude": lat, "longitude": lon, "altitude": alt, "position_covariance": cov,
                    "position_covariance_type": ctype, "velocity": vel}


def _varint(b: bytes, i: int) -> tuple[int, int]:
    """A protobuf base-128 varint at ``b[i]``: (value, index after it)."""
    v = shift = 0
    while True:
        if i >= len(b) or shift > 63:
            raise ValueError("truncated or overlong varint")
        c = b[i]
        i += 1
        v |= (c & 0x7F) << shift
        if c < 0x80:
            return v, i
        shift += 7


def _pb_fields(b: bytes):
    """The top-level fields of one protobuf message: (field number, wire type, value) with value an
    int (varint), or the bytes of a fixed64 / fixed32 / length-delimited field."""
    i, n = 0, len(b)
    while i < n:
        key, i = _varint(b, i)
        f, wt = key >> 3, key & 7
        if wt == 0:
            v, i = _varint(b, i)
        elif wt in (1, 5):
            w = 8 if wt == 1 else 4
            v, i = b[i:i + w], i + w
        elif wt == 2:
            ln, i = _varint(b, i)
            v, i = b[i:i + ln], i + ln
        else:
            raise ValueError(f"field {f}: unsupported wire type {wt}")
        if i > n or f == 0:
            raise ValueError(f"field {f} overruns the message" if f else "field number 0")
        yield f, wt, v


#: field numbers of foxglove/schemas LocationFix.proto (used when the schema's descriptor is unreadable)
_LOCFIX_FIELDS = {"latitude": 1, "longitude": 2, "altitude": 3, "position_covariance": 4,
                  "position_covariance_type": 5, "timestamp": 6, "frame_id": 7}


def _pb_message_fields(fds: bytes, full_name: str) -> dict[str, int] | None:
    """Field name -> number of the message ``full_name`` (e.g. "foxglove.LocationFix") in a
    serialized google.protobuf.FileDescriptorSet (an MCAP protobuf schema's data: file = 1;
    FileDescriptorProto package = 2, message_type = 4; DescriptorProto name = 1, field = 2,
    nested_type = 3; FieldDescriptorProto name = 1, number = 3). None when absent or unreadable."""

    def find(msgs, prefix):
        for m in msgs:
            name, fields, nested = None, {}, []
            for h, wt, v in _pb_fields(m):
                if h == 1 and wt == 2:
                    name = v.decode()
                elif h == 2 and wt == 2:
                    fname = num = None
                    for i, wt2, u in _pb_fields(v):
                        if i == 1 and wt2 == 2:
                            fname = u.decode()
                        elif i == 3 and wt2 == 0:
                            num = u
                    if fname and num:
                        fields[fname] = num
                elif h == 3 and wt == 2:
                    nested.append(v)
            full = f"{prefix}.{name}" if prefix else name
            if full == full_name:
                return fields
            got = find(nested, full)
            if got is not None:
                return got
        return None

    try:
        for f, wt, fdp in _pb_fields(bytes(fds)):
            if f != 1 or wt != 2:
                continue
            pkg, msgs = "", []
            for g, wt2, v in _pb_fields(fdp):
                if g == 2 and wt2 == 2:
                    pkg = v.decode()
                elif g == 4 and wt2 == 2:
                    msgs.append(v)
            got = find(msgs, pkg)
            if got is not None:
                return got
    except (ValueError, UnicodeError):
        return None
    return None


class _LocationFixProtobufDecoder(_Decoder):
    """``foxglove.LocationFix`` as protobuf (as the Foxglove SDK logs it). Fields are found by name
    through the schema's own descriptor (the schema has changed between versions: field 11 is
    ``velocity``, a foxglove.Vector3 in ENU, in some and ``heading_variance`` in others), and by the
    numbers of LocationFix.proto when the descriptor is unreadable. Absent fields take proto3's
    defaults (0, no covariance); heading, colour and metadata are not used."""

    def __init__(self, name, schema, topic):
        super().__init__(name, schema, topic)
        data = schema.data if schema is not None else b""
        fields = _pb_message_fields(data, S_LOCFIX) or _LOCFIX_FIELDS
        self.by_num = {v: k for k, v in fields.items()}
        vec = _pb_message_fields(data, "foxglove.Vector3") or {"x": 1, "y": 2, "z": 3}
        self.vec = [vec.get(a) for a in "xyz"]

    def decode_mat(self, mat):
        k = len(mat)
        ok = np.zeros(k, bool)
        st = np.zeros(k, np.int64)
        geo = {"latitude": np.zeros(k), "longitude": np.zeros(k), "altitude": np.zeros(k)}
        cov = np.full((k, 9), np.nan)
        ctype = np.zeros(k, np.uint8)
        vel = np.full((k, 3), np.nan)
        frames = self.strings.setdefault("frame_id", set())
        f64 = struct.Struct("<d").unpack
        for i in range(k):
            try:
                c: list[float] = []
                for f, wt, v in _pb_fields(mat[i].tobytes()):
                    name = self.by_num.get(f)
                    if name is None:
                        continue
                    if name in geo and wt == 1:
                        geo[name][i] = f64(v)[0]
                    elif name == "position_covariance" and wt == 2:
                        if len(v) % 8:
                            raise ValueError("position_covariance is not a whole number of doubles")
                        c.extend(np.frombuffer(v, "<f8").tolist())
                    elif name == "position_covariance" and wt == 1:
                        c.append(f64(v)[0])
                    elif name == "position_covariance_type" and wt == 0:
                        ctype[i] = v if v < 256 else 255
                    elif name == "timestamp" and wt == 2:
                        sec = ns = 0
                        for g, wt2, u in _pb_fields(v):
                            if g == 1 and wt2 == 0:
                                sec = u - (1 << 64) if u >= 1 << 63 else u
                            elif g == 2 and wt2 == 0:
                                ns = u - (1 << 64) if u >= 1 << 63 else u
                        st[i] = sec * 1_000_000_000 + ns
                    elif name == "frame_id" and wt == 2:
                        if len(frames) < 8:
                            frames.add(v.decode("utf-8", "replace"))
                    elif name == "velocity" and wt == 2:
                        xyz = [0.0, 0.0, 0.0]
                        for g, wt2, u in _pb_fields(v):
                            if wt2 == 1 and g in self.vec:
                                xyz[self.vec.index(g)] = f64(u)[0]
                        vel[i] = xyz
                    elif name in _LOCFIX_FIELDS or name == "velocity":
                        raise ValueError(f"{name} (field {f}) has wire type {wt}, not the one its schema gives")
                if len(c) == 9:
                    cov[i] = c
                elif c:
                    raise ValueError(f"position_covariance has {len(c)} values, not 9")
                ok[i] = True
            except (ValueError, struct.error) as e:
                self.bad_why = self.bad_why or f"protobuf: {e}"
        return ok, {"stamp": st, **geo, "position_covariance": cov, "position_covariance_type": ctype,
                    "velocity": vel}


def make_decoder(name: str, schema: Schema | None, topic: str, encoding: str = "json") -> _Decoder:
    if name in CDR_SPECS:
        return _CdrDecoder(name, schema, topic)
    if name == S_TRUTH:
        return _TruthJsonDecoder(name, schema, topic)
    if encoding == "protobuf":
        return _LocationFixProtobufDecoder(name, schema, topic)
    return _LocationFixJsonDecoder(name, schema, topic)


def _concat(parts: list[dict]) -> dict:
    """Concatenate column dicts; a column missing from a part is NaN there (0 for integers)."""
    parts = [p for p in parts if p]
    if not parts:
        return {}
    if len(parts) == 1:
        return parts[0]
    keys = list(dict.fromkeys(k for p in parts for k in p))
    sizes = [len(next(iter(p.values()))) for p in parts]
    out = {}
    for k in keys:                      # column by column, each part's column freed once copied
        ref = next(p[k] for p in parts if k in p)
        if all(k in p for p in parts):
            out[k] = np.concatenate([p.pop(k) for p in parts])
            continue
        pieces = []
        for p, n in zip(parts, sizes):
            if k in p:
                v = p.pop(k)
                pieces.append(v.astype(float) if ref.dtype.kind in "iu" else v)
            else:
                pieces.append(np.full((n,) + ref.shape[1:], np.nan))
        out[k] = np.concatenate(pieces)
    return out


class _DecodedChannels:
    """Sink of :class:`_Scan` that decodes every block as it arrives (memory: decoded columns only).
    ``factory(cid)`` makes the channel's decoder on its first block."""

    #: blocks from chunk buffers are held until their buffers add up to this many bytes, then decoded
    #: together (one decode per channel per batch instead of one per chunk: a 1 MiB chunk holds only
    #: about a thousand messages, and each decode has a fixed cost of some thirty numpy calls)
    BATCH_BYTES = 8 << 20

    def __init__(self, factory: Callable[[int], _Decoder]):
        self.factory = factory
        self.decoders: dict[int, _Decoder] = {}
        self.parts: dict[int, list] = {}
        self._pending: list = []                 # (cid, buffer index, offs, lens, lts)
        self._buffers: list[np.ndarray] = []
        self._buffer_ids: dict[int, int] = {}
        self._pending_bytes = 0

    def decoder(self, cid) -> _Decoder:
        dec = self.decoders.get(cid)
        if dec is None:
            dec = self.decoders[cid] = self.factory(cid)
        return dec

    def add_block(self, cid, u8, offs, lens, lts):
        if len(u8) > self.BATCH_BYTES:           # e.g. the whole file, for messages outside chunks
            self.flush()
            self.parts.setdefault(cid, []).append(self.decoder(cid).decode(u8, offs, lens, lts))
            return
        self.decoder(cid)
        b = self._buffer_ids.get(id(u8))
        if b is None:
            b = self._buffer_ids[id(u8)] = len(self._buffers)
            self._buffers.append(u8)
            self._pending_bytes += len(u8)
        self._pending.append((cid, b, offs, lens, lts))
        if self._pending_bytes >= self.BATCH_BYTES:
            self.flush()

    def flush(self) -> None:
        """Decode the held blocks: per channel, in the order they came, as one block."""
        pending, buffers = self._pending, self._buffers
        if not pending:
            return
        self._pending, self._buffers, self._buffer_ids, self._pending_bytes = [], [], {}, 0
        if len(buffers) == 1:
            u8, base = buffers[0], [0]
        else:
            base = np.concatenate([[0], np.cumsum([len(x) for x in buffers])[:-1]]).tolist()
            u8 = np.concatenate(buffers)
        by: dict[int, list] = {}
        for cid, b, offs, lens, lts in pending:
            by.setdefault(cid, []).append((offs + base[b], lens, lts))
        for cid, blocks in by.items():
            if len(blocks) == 1:
                offs, lens, lts = blocks[0]
            else:
                offs, lens, lts = (np.concatenate([x[i] for x in blocks]) for i in range(3))
            self.parts.setdefault(cid, []).append(self.decoder(cid).decode(u8, offs, lens, lts))

    def discard(self) -> None:
        self._pending, self._buffers, self._buffer_ids, self._pending_bytes = [], [], {}, 0

    def result(self, cid) -> dict:
        self.flush()
        return _concat(self.parts.pop(cid, []))


class _RawChannels(_DecodedChannels):
    """Collects every payload and decodes each channel at once (the reference of the block-wise
    decode, used when a decoder raises :class:`_Irregular`)."""

    def add_block(self, cid, u8, offs, lens, lts):
        self.decoder(cid)
        if not len(offs):
            return
        blob = np.concatenate([u8[o:o + n] for o, n in zip(offs.tolist(), lens.tolist())])
        starts = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64)
        self.parts.setdefault(cid, []).append((blob, starts, np.asarray(lens, np.int64), np.asarray(lts, np.int64)))

    def result(self, cid) -> dict:
        parts = self.parts.pop(cid, [])
        if not parts:
            return {}
        sizes = [len(p[0]) for p in parts]
        base = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        u8 = np.concatenate([p[0] for p in parts] + [np.zeros(8, np.uint8)])
        offs = np.concatenate([p[1] + b for p, b in zip(parts, base)])
        return self.decoders[cid].decode(u8, offs, np.concatenate([p[2] for p in parts]),
                                         np.concatenate([p[3] for p in parts]))


# =================================================================================================
# Channel selection
# =================================================================================================
def canonical_name(name: str, encoding: str) -> str:
    """``sensor_msgs/Imu`` on a cdr channel -> ``sensor_msgs/msg/Imu``."""
    m = re.fullmatch(r"(\w+)/(\w+)", name)
    if m and encoding == "cdr":
        return f"{m.group(1)}/msg/{m.group(2)}"
    m = re.fullmatch(r"(\w+)::msg::(\w+)", name)
    if m:
        return f"{m.group(1)}/msg/{m.group(2)}"
    return name


@dataclass
class _Info:
    cid: int
    topic: str
    schema: str | None         # schema name as in the file
    name: str | None           # canonical schema name
    role: str | None           # role the schema can play
    decodable: bool
    why: str | None            # why a channel of a known schema cannot be decoded
    count: int | None = None


def classify(ch: Channel, sc: Schema | None) -> _Info:
    if sc is None:
        why = None if ch.schema_id == 0 else f"its schema record (id {ch.schema_id}) is missing"
        return _Info(ch.id, ch.topic, None, None, None, False, why)
    name = canonical_name(sc.name, ch.message_encoding)
    role = ROLE_OF.get(name)
    info = _Info(ch.id, ch.topic, sc.name, name, role, False, None)
    if role is None:
        return info
    enc = ch.message_encoding
    if name in CDR_SCHEMAS:
        if enc == "cdr" and sc.encoding in ("ros2msg", "ros2idl", "omgidl", ""):
            info.decodable = True
        elif enc == "ros1":
            info.why = "ROS 1 messages (ros1) are not supported"
        else:
            info.why = f"message encoding {enc!r} / schema encoding {sc.encoding!r} not supported (expected cdr)"
    elif enc == "json":
        info.decodable = True
    elif enc == "protobuf" and name == S_LOCFIX and sc.encoding == "protobuf":
        info.decodable = True
    elif enc == "protobuf":
        info.why = (f"protobuf {name} messages are not supported (foxglove.LocationFix is); "
                    "write sensor_msgs/msg/NavSatFix or foxglove.LocationFix")
    else:
        info.why = f"message encoding {enc!r} not supported (expected json)"
    return info


def _is_command_topic(topic: str) -> bool:
    return "cmd" in topic.lower()


def _listing(infos: list[_Info], limit: int = 20) -> str:
    """Channels as `topic (schema) N msgs, ...` (at most ``limit``, those of known roles first)."""
    if not infos:
        return "none"
    shown = infos if len(infos) <= limit else sorted(infos, key=lambda i: i.role is None)[:limit]
    out = []
    for i in shown:
        c = "" if i.count is None else f" {i.count} msg{'' if i.count == 1 else 's'}"
        out.append(f"{i.topic} ({i.schema or 'no schema'}){c}")
    if len(infos) > limit:
        out.append(f"... ({len(infos) - limit} more)")
    return ", ".join(out)


def select(path, infos: dict[int, _Info], topics: dict[str, str]) -> tuple[dict[str, list[int]], dict[int, str]]:
    """role -> channel ids (one topic; several channels when they share it), and notes per
    channel id. Raises UsageError on an ambiguous automatic choice or a bad ``topics`` entry."""
    chosen: dict[str, list[int]] = {}
    notes: dict[int, str] = {}
    allinfo = sorted(infos.values(), key=lambda i: i.cid)
    for role in ROLES:
        flag = ROLE_FLAG[role]
        want = topics.get(role)
        if want is not None:
            if want.lower() == "none" and role != "imu":
                chosen[role] = []
                continue
            hits = [i for i in allinfo if i.topic == want]
            if not hits:
                raise UsageError(f"{path}: {flag} {want}: no such topic; topics: {_listing(allinfo)}")
            good = [i for i in hits if i.role == role]
            if not good:
                acc = ", ".join(s for s, r in ROLE_OF.items() if r == role)
                raise UsageError(f"{path}: {flag} {want}: its schema is {hits[0].schema or 'none'}, not one of "
                                 f"{acc}; topics: {_listing(allinfo)}")
            dec = [i for i in good if i.decodable]
            if not dec:
                raise LogError(path, f"topic {want}", f"cannot be decoded: {good[0].why}")
            chosen[role] = [i.cid for i in dec]
            continue
        cands = [i for i in allinfo if i.role == role and i.count != 0]
        usable = []
        for i in cands:
            if not i.decodable:
                notes[i.cid] = f"not used: {i.why}"
            elif role == "vel" and _is_command_topic(i.topic):
                notes[i.cid] = f"not used: looks like a command topic ({flag} {i.topic} to use it)"
            else:
                usable.append(i)
        by_topic: dict[tuple, list[_Info]] = {}
        for i in usable:
            by_topic.setdefault((i.topic, i.name), []).append(i)
        if len(by_topic) > 1:
            first = [v[0] for v in by_topic.values()]
            for v in by_topic.values():
                v[0].count = sum(i.count or 0 for i in v) if all(i.count is not None for i in v) else None
            alt = f" (or {flag} none)" if role != "imu" else ""
            raise UsageError(f"{path}: {len(first)} {ROLE_NAME[role]} topics found: {_listing(first)}; "
                             f"choose one with {flag} TOPIC{alt}")
        chosen[role] = [i.cid for v in by_topic.values() for i in v]
    return chosen, notes


# =================================================================================================
# Time order, duplicates
# =================================================================================================
def order(cols: dict, use_log: bool) -> tuple[np.ndarray, dict, dict]:
    """(time ns sorted, columns in that order with duplicates removed, counts {'zero', 'dup',
    'conflict'}). Time = header stamp (the log time where the stamp is unset, see below) or the
    log time."""
    lt = cols.pop("log_time")
    st = cols.pop("stamp")
    h = cols.pop("hash")
    counts = {"zero": 0, "dup": 0, "conflict": 0}
    if use_log:
        t = lt.astype(np.int64)
    else:
        t = st.astype(np.int64)
        zero = (st <= 0) & (lt != st)
        if zero.any():
            # a stamp <= 0 is "unset" (and takes the log time) when no stamp is set at all, or when
            # the others are epoch times (> 1 day) on the log time's clock; among relative or
            # simulation-time stamps, 0 is a real time
            rest = ~(st <= 0)
            day = 86_400 * 10 ** 9
            if not rest.any() or (st[rest].min() > day and np.median(np.abs(st[rest] - lt[rest])) < day):
                counts["zero"] = int(zero.sum())
                t = np.where(zero, lt, st).astype(np.int64)
    n = len(t)
    if n > 1 and not (t[1:] >= t[:-1]).all():
        o = np.argsort(t, kind="stable")
        t, h = t[o], h[o]
        cols = {k: v[o] for k, v in cols.items()}
    if n > 1:
        same = t[1:] == t[:-1]
        if same.any():
            first = np.concatenate([[True], ~same])
            start = np.maximum.accumulate(np.where(first, np.arange(n), 0))
            drop = ~first
            exact = drop & (h == h[start])
            counts["dup"] = int(exact.sum())
            counts["conflict"] = int((drop & ~exact).sum())
            t = t[first]
            cols = {k: v[first] for k, v in cols.items()}
    return t, cols, counts


# =================================================================================================
# Reading
# =================================================================================================
def _options(imu_frame, topics, time) -> tuple[bool, dict, bool]:
    if imu_frame is not None and str(imu_frame).lower() not in ("flu", "frd"):
        raise UsageError(f"--imu-frame must be flu or frd, not {imu_frame!r}")
    if time is not None and time not in ("header", "log"):
        raise UsageError(f"--time must be header or log, not {time!r}")
    topics = dict(topics or {})
    for k, v in topics.items():
        if k not in ROLES:
            raise UsageError(f"unknown topic role {k!r} (roles: {', '.join(ROLES)})")
        if not isinstance(v, str) or not v:
            raise UsageError(f"{ROLE_FLAG[k]}: a topic name is required")
    if topics.get("imu", "").lower() == "none":
        raise UsageError("--imu-topic none: the IMU is required")
    return imu_frame is not None and str(imu_frame).lower() == "frd", topics, time == "log"


def read_mcap(path, imu_frame=None, topics=None, time=None) -> Log:
    """Read an MCAP file into a :class:`Log` (NED/FRD, SI, lat/lon rad, t relative to t0_ns);
    see the module docstring. Options: ``imu_frame`` ("flu" default | "frd"), ``topics``
    ({role: topic}, roles imu gps vel mag truth; "none" = do not use), ``time`` ("header" | "log")."""
    frd, topics, use_log = _options(imu_frame, topics, time)
    path = Path(path)
    try:
        f = open(path, "rb")
    except OSError as e:
        raise LogError(path, None, f"cannot open: {e.strerror or e}") from None
    with f:
        head = f.read(8)
        if len(head) == 0:
            raise LogError(path, None, "empty file (not an MCAP file)")
        if head != _MAGIC:
            raise LogError(path, None, "not an MCAP file (bad magic)")
        size = f.seek(0, 2)
        if size < 9:
            raise LogError(path, None, "MCAP file ends after its magic (no records)")
        try:
            mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        except (OSError, ValueError) as e:
            raise LogError(path, None, f"cannot map the file: {e}") from None
        try:
            return _read(path, mm, size, frd, topics, use_log)
        except InsgpsError:
            raise
        except MemoryError:
            raise LogError(path, None, "not enough memory to read the file") from None
        except Exception as e:  # noqa: BLE001 - never a traceback for bad input
            raise LogError(path, None, f"cannot read: {type(e).__name__}: {e}") from None
        finally:
            try:
                mm.close()
            except BufferError:      # a numpy view still alive: released with it
                pass


def _read(path, mm, size, frd, topics, use_log) -> Log:
    summary = _read_summary(mm, size)
    infos0: dict[int, _Info] = {}
    pre = None
    if summary.complete and summary.counts is not None:
        for cid, ch in summary.channels.items():
            i = classify(ch, summary.schemas.get(ch.schema_id))
            i.count = summary.counts.get(cid, 0)
            infos0[cid] = i
        pre, _ = select(path, infos0, topics)           # ambiguity / bad topic: fail before decoding
        pre_ids = {c for v in pre.values() for c in v}

    def want(ch: Channel, sc: Schema | None) -> bool:
        if pre is not None and ch.id in summary.channels:
            return ch.id in pre_ids
        i = classify(ch, sc)
        if not i.decodable:
            return False
        return any(i.topic == t for t in topics.values()) or (i.role is not None and i.role not in topics)

    def factory(cid: int) -> _Decoder:
        ch = scan.channels[cid]
        sc = scan.schemas.get(ch.schema_id) if ch.schema_id else None
        return make_decoder(classify(ch, sc).name, sc, ch.topic, ch.message_encoding)

    sink: _DecodedChannels = _DecodedChannels(factory)
    scan = _Scan(mm, size, summary, sink, want)
    try:
        scan.run()
    except _Irregular:
        sink = _RawChannels(factory)
        scan = _Scan(mm, size, summary, sink, want)
        scan.run()
    scan.record = None
    try:
        return _assemble(path, scan, summary, sink, sink.decoders, frd, topics, use_log)
    except InsgpsError:
        raise
    except (ValueError, KeyError, IndexError, TypeError, AttributeError) as e:
        raise LogError(path, scan.record, f"cannot convert: {type(e).__name__}: {e}") from None


def _message_index(mm, mis) -> dict[int, np.ndarray] | None:
    """A chunk's message-index records (``mis``: their (start, end) positions): channel id -> (n, 2)
    uint64 rows (log time, offset in the chunk); None when there are none or one is malformed."""
    index: dict[int, np.ndarray] = {}
    for q, e2 in mis:
        cid, alen = struct.unpack_from("<HI", mm, q + 9) if e2 - q >= 15 else (0, -1)
        if alen < 0 or alen % 16 or q + 15 + alen > e2 or cid in index:
            return None
        index[cid] = np.frombuffer(bytes(mm[q + 15:q + 15 + alen]), "<u8").reshape(-1, 2)
    return index or None


def _chunk_span(mm, pos: int, end: int) -> float | None:
    """Seconds of log time a chunk's header says it holds (None when implausible)."""
    if pos + 9 + 16 > end:
        return None
    a, b = struct.unpack_from("<QQ", mm, pos + 9)
    return (b - a) / 1e9 if 0 <= b - a < 10 ** 15 else None


def _bad_chunk_warning(scan: _Scan) -> str | None:
    """One line about the damaged chunks skipped (reading went on after each)."""
    bad = scan.bad_chunks
    if not bad:
        return None
    lost: dict[int, int] = {}
    for b in bad:
        for cid, k in b["lost"].items():
            lost[cid] = lost.get(cid, 0) + k
    spans = [b["t_span"] for b in bad if b["t_span"] is not None]

    def topic(cid):
        ch = scan.channels.get(cid)
        return ch.topic if ch is not None else f"channel {cid}"

    what = ", ".join(f"{b['chunk']} at byte {b['pos']} ({b['why']})" for b in bad[:3]) + (
        f" and {len(bad) - 3} more" if len(bad) > 3 else "")
    some = "at least " if any(not b["lost"] for b in bad) else ""       # a chunk whose index is unreadable too
    held = (f"{some}{sum(lost.values())} messages (" + ", ".join(f"{topic(c)} {k}" for c, k in sorted(lost.items()))
            + ")") if lost else "their messages"
    span = f", {sum(spans):.3f} s of log time" if spans else ""
    return (f"MCAP file damaged: {len(bad)} chunk{'s' if len(bad) > 1 else ''} skipped, {held}{span} missing: "
            f"chunk{'s' if len(bad) > 1 else ''} {what}; the {scan.n_chunks} other chunks were read")


def _stop_warning(scan: _Scan, summary: _Summary, size: int) -> str | None:
    """One line about a damaged/truncated/unfinished file (None: nothing to say)."""
    n = sum(scan.counts.values())
    kept = f"kept {n} messages" + (f" from {scan.n_chunks} complete chunks" if scan.n_chunks else "")
    st = scan.stop
    if st is None:
        if scan.data_end and not summary.footer:
            return (f"MCAP file truncated after its data section (summary or footer incomplete): all {n} "
                    f"messages were read")
        if scan.data_end and summary.problem:
            return (f"MCAP summary section damaged ({summary.problem}); the data section is complete and was "
                    f"read in full")
        if scan.crc_note and not scan.bad_chunks:      # a skipped chunk already explains it
            extra = (" (messages outside chunks have no CRC of their own: they may be corrupted)"
                     if scan.unchunked else " (every chunk CRC was valid)")
            return f"MCAP file damaged: {scan.crc_note}{extra}"
        return None
    lost = size - scan.end_pos
    if st["kind"] == "unfinished":
        return (f"MCAP file ends without its data-end record and summary (truncated at a record boundary, "
                f"or the writer did not finish): {kept}")
    if st["kind"] == "truncated":
        what = "an incomplete chunk" if st.get("op") == _OP_CHUNK else "an incomplete record"
        span = "" if st.get("t_span") is None else f" holding {st['t_span']:.3f} s of log time"
        return (f"MCAP file truncated (no summary or footer): {kept}; the last {lost} bytes "
                f"({what}{span}) were lost")
    return (f"MCAP file damaged or truncated: {st['why']}; {kept} read before it; the remaining "
            f"{lost} bytes were not read")


def _assemble(path, scan: _Scan, summary: _Summary, sink, decoders, frd, topics, use_log) -> Log:
    warnings: list[str] = []
    for w in (_bad_chunk_warning(scan), _stop_warning(scan, summary, scan.size)):
        if w:
            warnings.append(w)
    complete = scan.stop is None and not scan.bad_chunks
    infos: dict[int, _Info] = {}
    for cid, ch in scan.channels.items():
        i = classify(ch, scan.schemas.get(ch.schema_id) if ch.schema_id else None)
        if complete and summary.counts is not None and cid in summary.counts:
            i.count = int(summary.counts[cid])
        else:
            i.count = scan.counts.get(cid, 0)
        infos[cid] = i
    for cid in scan.counts:
        if cid not in infos:
            infos[cid] = _Info(cid, f"channel {cid}", None, None, None, False, "no channel record", scan.counts[cid])
    chosen, notes = select(path, infos, topics)
    for i in sorted(infos.values(), key=lambda i: i.cid):
        if i.role is not None and not i.decodable and i.count != 0 and i.why:
            ch = scan.channels.get(i.cid)
            enc = f", {ch.message_encoding}" if ch is not None else ""
            warnings.append(f"topic {i.topic} ({i.schema}{enc}) not used: {i.why}")

    md = scan.metadata.get("insgps", {})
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
    for k in ("conversions", "warnings", "streams", "format"):
        meta.pop(k, None)          # they described an earlier read
    conversions: list[str] = []
    stream_info: dict[int, dict] = {}

    def columns(role) -> tuple[list[int], dict, _Decoder | None]:
        cids = chosen.get(role) or []
        parts = [sink.result(c) for c in cids]
        decs = [decoders.get(c) for c in cids]
        dec = next((d for d in decs if d is not None), None)
        for d in decs:
            if d is not None and d.bad:
                warnings.append(f"{d.bad} {ROLE_NAME[role]} messages on {d.topic} could not be decoded and were "
                                f"dropped ({d.bad_why})")
        return cids, _concat(parts), dec

    def timed(role, cols, topic):
        t, cols, c = order(cols, use_log)
        what = ROLE_NAME[role]
        if c["zero"]:
            warnings.append(f"{c['zero']} {what} messages on {topic} have header.stamp 0: their log time was used")
        if c["dup"]:
            warnings.append(f"{c['dup']} exact duplicate {what} messages on {topic} dropped")
        if c["conflict"]:
            warnings.append(f"{c['conflict']} {what} messages on {topic} repeat an earlier time stamp with different "
                            f"content: the first was kept, the others dropped")
        return t, cols, c

    # ---- IMU ----
    imu_ids, cols, imu_dec = columns("imu")
    if not imu_ids:
        raise LogError(path, None, f"no IMU channel ({S_IMU}) found; channels: "
                       f"{_listing(sorted(infos.values(), key=lambda i: i.cid))}"
                       + (f" ({warnings[0]})" if warnings else ""))
    imu_topic = infos[imu_ids[0]].topic
    record = scan.record = f"topic {imu_topic}"
    n_imu_read = len(cols.get("log_time", ()))
    if n_imu_read == 0:
        why = (f"; {imu_dec.bad} could not be decoded ({imu_dec.bad_why})" if imu_dec is not None and imu_dec.bad
               else "")
        raise LogError(path, record, "no IMU messages could be read" + why + (f" ({warnings[0]})" if warnings else ""))
    t_imu, cols, _c = timed("imu", cols, imu_topic)
    t0 = t0_md if t0_md is not None else int(t_imu[0])
    time_base = md.get("time_base") or ("unix" if t_imu[0] > 10 ** 17 else "relative")
    ch0 = scan.channels.get(imu_ids[0])
    sampling = md.get("imu_sampling") or (ch0.metadata.get("sampling") if ch0 else None) or "instantaneous"
    if sampling not in ("instantaneous", "average"):
        raise LogError(path, "metadata 'insgps'", f"bad imu_sampling {sampling!r}")

    def rel(ns):
        return (np.asarray(ns, np.int64) - t0) / 1e9

    flip = np.array([1.0, 1.0, 1.0]) if frd else np.array([1.0, -1.0, -1.0])
    gyro, accel = cols.pop("angular_velocity"), cols.pop("linear_acceleration")   # arrays of our own
    if not frd:
        gyro *= flip
        accel *= flip
    cols = None
    imu = Imu(t=rel(t_imu), gyro=gyro, accel=accel, sampling=sampling)
    frame = "FRD (--imu-frame frd)" if frd else "FLU -> FRD"
    conversions.append(f"IMU {imu_topic}: " + ("axes taken as FRD (--imu-frame frd), no flip" if frd else
                                                "body FLU -> FRD (x, -y, -z) (ROS REP-103/145)"))
    for c in imu_ids:
        stream_info[c] = {"role": "imu", "frame": frame, "units": "rad/s, m/s^2", "t": t_imu}
    span = (t_imu[0], t_imu[-1])

    def overlap_check(role, t, topic):
        if len(t) and (t[-1] < span[0] or t[0] > span[1]):
            warnings.append(f"{ROLE_NAME[role]} times on {topic} ({rel(t[0]):.3f} .. {rel(t[-1]):.3f} s) do not "
                            f"overlap the IMU's ({rel(span[0]):.3f} .. {rel(span[1]):.3f} s): different clocks? "
                            f"(--time log uses the recording time)")

    # ---- GPS ----
    gps = None
    gps_t = None
    fix_ids, cols, fix_dec = columns("gps")
    if fix_ids and len(cols.get("log_time", ())):
        topic = infos[fix_ids[0]].topic
        record = scan.record = f"topic {topic}"
        t, cols, _c = timed("gps", cols, topic)
        keep = np.ones(len(t), bool)
        if "status" in cols:
            nofix = cols["status"] < 0
            if nofix.any():
                meta["gps_dropped_no_fix"] = int(nofix.sum())
                warnings.append(f"{int(nofix.sum())} NavSatFix messages on {topic} with status < 0 (no fix) dropped")
            keep &= ~nofix
        bad = keep & ~(np.isfinite(cols["latitude"]) & np.isfinite(cols["longitude"]) & np.isfinite(cols["altitude"])
                       & (np.abs(cols["latitude"]) <= 90) & (np.abs(cols["longitude"]) <= 360))
        if bad.any():
            warnings.append(f"{int(bad.sum())} GPS fixes on {topic} without a valid latitude/longitude/altitude "
                            f"dropped")
            keep &= ~bad
        t = t[keep]
        cols = {k: v[keep] for k, v in cols.items()}
        m = len(t)
        if m:
            pos_cov, cnote = _fix_covariance(cols["position_covariance"], cols["position_covariance_type"])
            if cnote:
                warnings.append(f"GPS {topic}: {cnote}")
            vel = vel_cov = None
            vconv = None
            if "velocity" in cols and np.isfinite(cols["velocity"]).all(axis=1).any():
                vel = ned_to_enu(cols["velocity"])
                vel_cov = np.full((m, 3, 3), np.nan)
                vconv = f"GPS velocity from {topic} (LocationFix.velocity): ENU -> NED"
            gps_t = t
            gps = Gps(t=rel(t), lat=np.radians(cols["latitude"]), lon=np.radians(cols["longitude"]),
                      h=np.asarray(cols["altitude"], float), pos_cov=pos_cov, vel=vel, vel_cov=vel_cov)
            conversions.append(f"GPS {topic}: lat/lon deg -> rad; position covariance ENU -> NED")
            if vconv:
                conversions.append(vconv)
            overlap_check("gps", t, topic)
        for c in fix_ids:
            stream_info[c] = {"role": "gps", "frame": "ENU -> NED (covariance)", "units": "deg, m, m^2", "t": t}
            if not m:
                stream_info[c].update(role=None, note="not used: no valid fix")

    # ---- GPS velocity ----
    vel_ids, vcols, _vd = columns("vel")
    if vel_ids and len(vcols.get("log_time", ())):
        topic = infos[vel_ids[0]].topic
        record = scan.record = f"topic {topic}"
        vt, vcols, _c = timed("vel", vcols, topic)
        for c in vel_ids:
            stream_info[c] = {"role": "vel", "frame": "ENU -> NED", "units": "m/s", "t": vt}
        if gps is None:
            warnings.append(f"GPS velocity on {topic} not used: no GPS fixes to attach it to")
            for c in vel_ids:
                stream_info[c]["role"] = None
                stream_info[c]["note"] = "not used: no GPS fixes"
        else:
            v = ned_to_enu(vcols["linear"])
            if "covariance" in vcols:
                cv = cov_ned_to_enu(vcols["covariance"].reshape(-1, 6, 6)[:, :3, :3])
                unknown = ~np.isfinite(cv).all(axis=(1, 2)) | (np.diagonal(cv, axis1=1, axis2=2) <= 0).any(axis=1)
                cv[unknown] = np.nan
            else:
                cv = np.full((len(vt), 3, 3), np.nan)
            vel, vel_cov, unmatched, max_off = _attach(gps_t, vt, v, cv)
            gps = Gps(t=gps.t, lat=gps.lat, lon=gps.lon, h=gps.h, pos_cov=gps.pos_cov, vel=vel, vel_cov=vel_cov)
            conversions.append(f"GPS velocity {topic}: ENU -> NED, attached to the nearest fix within half the GPS "
                               f"period (largest offset {max_off * 1e3:.1f} ms)")
            if unmatched:
                warnings.append(f"{unmatched} GPS velocity messages on {topic} have no fix within half the GPS "
                                f"period and were not used")

    # ---- magnetometer ----
    mag = None
    mag_ids, mcols, _md = columns("mag")
    if mag_ids and len(mcols.get("log_time", ())):
        topic = infos[mag_ids[0]].topic
        record = scan.record = f"topic {topic}"
        mt, mcols, _c = timed("mag", mcols, topic)
        mag = Mag(t=rel(mt), field=mcols["magnetic_field"] * flip)
        conversions.append(f"magnetometer {topic}: " + ("axes taken as FRD, no flip" if frd else "FLU -> FRD"))
        overlap_check("mag", mt, topic)
        for c in mag_ids:
            stream_info[c] = {"role": "mag", "frame": frame, "units": "T", "t": mt}

    # ---- truth ----
    truth = None
    tr_ids, tcols, tdec = columns("truth")
    if tr_ids and len(tcols.get("log_time", ())):
        topic = infos[tr_ids[0]].topic
        record = scan.record = f"topic {topic}"
        tt, tcols, _c = timed("truth", tcols, topic)
        sinfo = {"role": "truth", "units": None, "t": tt}
        try:
            if infos[tr_ids[0]].name == S_TRUTH:
                truth = _truth_json(tcols, tt, rel, path, record)
                sinfo.update(frame="NED/FRD", units="deg, m, m/s")
            elif infos[tr_ids[0]].name == S_TRUTH_CDR:
                truth = _truth_cdr(tcols, tt, rel)
                sinfo.update(frame="NED/FRD", units="deg, m, m/s")
            else:
                truth, tconv, twarn, tframe = _truth_odometry(tcols, tt, rel, tdec, gps, gps_t, topic)
                if tconv:
                    conversions.append(tconv)
                warnings.extend(twarn)
                sinfo.update(frame=tframe, units="m, m/s")
                if truth is None:
                    sinfo.update(role=None, note="not used (see warnings)")
        except LogError:
            raise
        except (ValueError, KeyError, IndexError, TypeError) as e:
            raise LogError(path, record, f"cannot convert the truth: {type(e).__name__}: {e}") from None
        if truth is not None:
            overlap_check("truth", tt, topic)
        for c in tr_ids:
            stream_info[c] = sinfo

    conversions.append("time: MCAP log time (--time log)" if use_log else
                       "time: header.stamp (MCAP log time where the stamp is 0)")
    # ---- streams ----
    streams = []
    for cid in sorted(infos):
        i = infos[cid]
        s = stream_info.get(cid)
        note = notes.get(cid) or (f"not used: {i.why}" if i.why and s is None else None)
        dec = decoders.get(cid)
        if dec is not None and dec.notes:
            note = "; ".join(([note] if note else []) + dec.notes)
        if s is not None:
            t = s["t"]
            tf, tl = (float(rel(t[0])), float(rel(t[-1]))) if len(t) else (None, None)
            if s.get("note"):
                note = s["note"]
        else:
            tf = float(rel(scan.lt_min[cid])) if cid in scan.lt_min else None
            tl = float(rel(scan.lt_max[cid])) if cid in scan.lt_max else None
            if i.role is not None and note is None and i.decodable and i.count:
                note = "not used (another topic was chosen)"
        frames = sorted(dec.strings.get("frame_id", ())) if dec is not None else []
        fr = (s or {}).get("frame")
        if frames and s is not None:
            more = ", ..." if len(frames) > 3 else ""
            fr = f"{fr}; frame_id {', '.join(repr(x) for x in frames[:3])}{more}" if fr else \
                f"frame_id {', '.join(repr(x) for x in frames[:3])}{more}"
        streams.append({"source": i.topic, "schema": i.schema, "count": int(i.count or 0),
                        "role": (s or {}).get("role"), "frame": fr, "units": (s or {}).get("units"),
                        "t_first": tf, "t_last": tl, "note": note})
    meta["format"] = "mcap"
    meta["conversions"] = conversions
    meta["streams"] = streams
    if warnings:
        meta["warnings"] = warnings
    return Log(imu=imu, gps=gps, mag=mag, truth=truth, t0_ns=t0, time_base=time_base, meta=meta)


def _fix_covariance(cov9: np.ndarray, ctype: np.ndarray) -> tuple[np.ndarray | None, str | None]:
    """NavSatFix/LocationFix covariance (ENU, row-major) -> (M, 3, 3) NED with NaN where unknown
    (type 0, unknown type, non-finite, or a non-positive variance); None when no row is known."""
    m = len(cov9)
    pc = cov_ned_to_enu(np.asarray(cov9, float).reshape(m, 3, 3))
    ctype = np.asarray(ctype)
    diag = ctype == 2
    if diag.any():
        d = np.diagonal(pc[diag], axis1=1, axis2=2)
        pc[diag] = d[:, :, None] * np.eye(3)
    known = (ctype >= 1) & (ctype <= 3)
    valid = np.isfinite(pc).all(axis=(1, 2)) & (np.diagonal(pc, axis1=1, axis2=2) > 0).all(axis=1)
    badk = known & ~valid
    odd = (ctype > 3)
    pc[~(known & valid)] = np.nan
    notes = []
    if badk.any():
        notes.append(f"{int(badk.sum())} fixes with a covariance type but no usable covariance (NaN or "
                     f"non-positive variances): treated as unknown")
    if odd.any():
        notes.append(f"{int(odd.sum())} fixes with an unknown position_covariance_type: treated as unknown")
    note = "; ".join(notes) or None
    if not (known & valid).any():
        return None, note
    return pc, note


def _attach(fix_t, vt, v, cv):
    """Velocity rows attached to the nearest fix within half the median GPS period (one per fix,
    the nearest). Returns (vel (M,3), vel_cov (M,3,3), unmatched count, largest offset s)."""
    m = len(fix_t)
    vel = np.full((m, 3), np.nan)
    vel_cov = np.full((m, 3, 3), np.nan)
    if m == 0 or len(vt) == 0:
        return vel, vel_cov, len(vt), 0.0
    d = np.diff(fix_t)
    d = d[d > 0]
    tol = float(np.median(d)) / 2 if len(d) else 0.5e9
    j = np.clip(np.searchsorted(fix_t, vt), 0, m - 1)
    jm = np.clip(j - 1, 0, m - 1)
    dj = np.abs(fix_t[j] - vt)
    djm = np.abs(fix_t[jm] - vt)
    pick = np.where(djm < dj, jm, j)
    off = np.minimum(dj, djm)
    hit = (off < tol) | (off == 0)
    idx = np.flatnonzero(hit)
    o = idx[np.lexsort((off[idx], pick[idx]))]          # by fix, nearest first
    first = np.concatenate([[True], pick[o][1:] != pick[o][:-1]]) if len(o) else np.zeros(0, bool)
    use = o[first]
    vel[pick[use]] = v[use]
    vel_cov[pick[use]] = cv[use]
    return vel, vel_cov, int(len(vt) - len(use)), float(off[use].max() / 1e9) if len(use) else 0.0


def _truth_json(cols, t, rel, path, record) -> Truth:
    def c(*p):                              # (columns are released as they are used)
        if p not in cols:
            raise LogError(path, record, f"truth field {'.'.join(p)} missing")
        return np.asarray(cols.pop(p), dtype=float)
    d = {"lat": c("latitude"), "lon": c("longitude"), "h": c("altitude"),
         "vel": np.column_stack([c("velocity_ned", k) for k in ("north", "east", "down")]),
         "quat": np.column_stack([c("orientation", k) for k in "wxyz"])}
    for name in ("bias_accel", "bias_gyro"):
        if all((name, k) in cols for k in "xyz"):
            d[name] = np.column_stack([c(name, k) for k in "xyz"])
    cols.clear()
    np.radians(d["lat"], out=d["lat"])
    np.radians(d["lon"], out=d["lon"])
    return Truth(t=rel(t), lat=d["lat"], lon=d["lon"], h=d["h"], vel=d["vel"],
                 quat=d["quat"], bias_accel=d.get("bias_accel"), bias_gyro=d.get("bias_gyro"))


def _truth_cdr(cols, t, rel) -> Truth:
    """insgps_msgs/msg/Truth columns -> Truth (lat/lon deg -> rad; a bias that is NaN in every
    message is absent)."""
    f = lambda k: np.ascontiguousarray(cols.pop(k), dtype=float)     # noqa: E731
    lat, lon, h = f("latitude"), f("longitude"), f("altitude")
    vel, quat = f("velocity_ned"), f("orientation")
    b = {k: f(k) for k in ("bias_accel", "bias_gyro")}
    cols.clear()
    b = {k: (None if np.isnan(v).all() else v) for k, v in b.items()}
    np.radians(lat, out=lat)
    np.radians(lon, out=lon)
    return Truth(t=rel(t), lat=lat, lon=lon, h=h, vel=vel, quat=quat, bias_accel=b["bias_accel"],
                 bias_gyro=b["bias_gyro"])


_T = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])   # ENU <-> NED
_F = np.diag([1.0, -1.0, -1.0])                                      # FLU <-> FRD


def _truth_odometry(cols, t, rel, dec, gps, gps_t, topic):
    """nav_msgs/Odometry -> Truth. Returns (truth or None, conversion line, warnings, frame text)."""
    from ..earth import dcm_ned_to_ecef, ecef_to_geodetic, geodetic_to_local_ned, local_ned_to_geodetic
    from ..rotation import dcm_to_quat, quat_to_dcm

    warns = []
    frames = sorted(dec.strings.get("frame_id", ())) if dec is not None else []
    childs = sorted(dec.strings.get("child_frame_id", ())) if dec is not None else []
    parent = frames[0] if frames else ""
    child = childs[0] if childs else ""
    if len(frames) > 1 or len(childs) > 1:
        warns.append(f"truth {topic}: several frame ids ({', '.join(frames)} / {', '.join(childs)}); "
                     f"all messages are read as {parent!r} -> {child!r}")
    q = np.asarray(cols["orientation"], float)                         # x, y, z, w
    nq = np.linalg.norm(q, axis=1)
    good = np.isfinite(q).all(axis=1) & (nq > 1e-6) & np.isfinite(cols["position"]).all(axis=1)
    if not good.all():
        warns.append(f"truth {topic}: {int((~good).sum())} messages without a valid pose dropped")
    t = t[good]
    if not len(t):
        return None, None, warns + [f"truth {topic} not used: no valid pose"], None
    q = q[good] / nq[good, None]
    pos = np.asarray(cols["position"], float)[good]
    v_child = np.asarray(cols["linear"], float)[good]
    r = quat_to_dcm(q[:, [3, 0, 1, 2]])                                  # C_child^parent
    child_frd = child.lower().endswith("frd")
    fb = np.eye(3) if child_frd else _F
    pl = parent.lower()
    ecef = pl in ("earth", "ecef") or "ecef" in pl
    local_ned = (pl == "ned" or pl.endswith("_ned")) and not ecef
    cname = "FRD" if child_frd else "FLU"
    if ecef:
        lat, lon, h = ecef_to_geodetic(pos)
        cbn = np.swapaxes(dcm_ned_to_ecef(lat, lon), -1, -2) @ r @ fb
        conv = (f"truth {topic} (nav_msgs/Odometry): position ECEF ({parent!r}) -> geodetic; orientation "
                f"{child!r} ({cname}) in ECEF -> q_b^n FRD -> NED; twist ({child!r} frame) -> NED")
        tframe = f"ECEF -> geodetic, {cname} -> FRD"
    else:
        if gps is None or gps_t is None or not len(gps_t):
            return None, None, warns + [f"truth {topic} not used: its positions are in the local frame {parent!r} "
                                        f"and there is no GPS fix to place that frame's origin"], None
        inside = np.flatnonzero((gps_t >= t[0]) & (gps_t <= t[-1]))
        if not len(inside):
            return None, None, warns + [f"truth {topic} not used: its positions are in the local frame {parent!r} "
                                        f"and no GPS fix falls in its time span to place that frame's origin"], None
        k = int(inside[0])
        tg = gps_t[k]
        p_at = np.array([np.interp(tg, t, pos[:, a]) for a in range(3)])
        tn = np.eye(3) if local_ned else _T
        ned = pos @ tn.T
        p_ned = tn @ p_at
        g = (float(gps.lat[k]), float(gps.lon[k]), float(gps.h[k]))
        lat0, lon0, h0 = local_ned_to_geodetic(-p_ned, *g)
        for _ in range(3):            # the local axes at the origin, not at the fix
            resid = geodetic_to_local_ned(*g, lat0, lon0, h0) - p_ned
            lat0, lon0, h0 = local_ned_to_geodetic(resid, lat0, lon0, h0)
        lat0, lon0, h0 = float(lat0), float(lon0), float(h0)
        lat, lon, h = local_ned_to_geodetic(ned, lat0, lon0, h0)
        cbn = tn @ r @ fb
        axes = "NED" if local_ned else "ENU"
        warns.append(f"truth {topic}: positions are in the local frame {parent!r}, assumed {axes}-aligned; its "
                     f"origin was placed so that the odometry matches the GPS fix at t = {rel(tg):.3f} s "
                     f"(lat {np.degrees(lat0):.7f}, lon {np.degrees(lon0):.7f}, h {h0:.2f} m; antenna lever arm "
                     f"ignored)")
        conv = (f"truth {topic} (nav_msgs/Odometry): local {axes} frame {parent!r} -> geodetic (origin from GPS); "
                f"orientation {child!r} ({cname}) -> q_b^n FRD -> NED; twist ({child!r} frame) -> NED")
        tframe = f"local {axes} -> geodetic, {cname} -> FRD"
    vel = np.einsum("nij,nj->ni", cbn, v_child @ fb.T)
    quat = dcm_to_quat(cbn)
    return (Truth(t=rel(t), lat=np.asarray(lat, float), lon=np.asarray(lon, float), h=np.asarray(h, float), vel=vel,
                  quat=quat), conv, warns, tframe)
