"""MCAP records: the opcodes and message-record layout (shared by the writer, :mod:`insgps_cli.io.mcap_log`), the parsed Schema and Channel records, a bounds-checked record-body reader, and the exceptions of a damaged file."""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np


_MAGIC = b"\x89MCAP0\r\n"
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 1, 2, 3, 4, 5, 6
_OP_MESSAGE_INDEX, _OP_CHUNK_INDEX, _OP_STATISTICS, _OP_METADATA = 7, 8, 11, 12
_OP_METADATA_INDEX, _OP_SUMMARY_OFFSET, _OP_DATA_END = 13, 14, 15
_MSG_HDR = np.dtype([("op", "u1"), ("len", "<u8"), ("ch", "<u2"), ("seq", "<u4"), ("log", "<u8"),
                     ("pub", "<u8")])   # packed: 31 bytes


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
