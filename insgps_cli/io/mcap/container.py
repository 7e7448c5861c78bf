"""The MCAP container: footer and summary section, and the linear record-by-record scan of the file (chunks inflated ahead in a worker thread) that hands the messages of wanted channels to a sink."""

from __future__ import annotations

import bisect
import mmap
import struct
import zlib
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .inflate import _inflate, _MAX_CHUNK
from .records import (_Bad, _BadChunk, Channel, _chunk_span, _Cur, _Damaged, _MAGIC, _message_index, _MSG_HDR,
                      _OP_CHANNEL, _OP_CHUNK, _OP_CHUNK_INDEX, _OP_DATA_END, _OP_FOOTER, _OP_HEADER, _OP_MESSAGE, _OP_MESSAGE_INDEX,
                      _OP_METADATA, _OP_SCHEMA, _OP_STATISTICS, _parse_channel, _parse_metadata, _parse_schema,
                      _parse_statistics, Schema)


@dataclass
class _Summary:
    footer: bool = False                     # the file ends with a footer record and the magic
    present: bool = False                    # a footer with a summary section was found and parsed
    problem: str | None = None               # why an existing footer/summary could not be used
    schemas: dict = field(default_factory=dict)
    channels: dict = field(default_factory=dict)
    counts: dict | None = None               # statistics.channel_message_counts
    n_messages: int | None = None
    # chunk-index records: chunk record start -> (record length, message-index records' start and
    # total length, log time of its first and last message [ns]); lets the scan go on after a
    # damaged chunk whose own length field cannot be trusted (see _Scan._resume_after)
    chunk_index: dict = field(default_factory=dict)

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
            elif op == _OP_CHUNK_INDEX:
                _add_chunk_index(s.chunk_index, mm, pos + 9, end, fp)
            pos = end
    except (_Bad, struct.error) as e:
        s.problem = f"summary section unreadable ({e})"
        s.schemas, s.channels, s.counts, s.n_messages, s.chunk_index = {}, {}, None, None, {}
        return s
    s.present = True
    return s


def _add_chunk_index(out: dict, mm, a: int, end: int, limit: int) -> None:
    """One chunk-index record (fields: first/last message time, chunk start, chunk length, the
    message-index offsets map, their total length, ...) into ``out``; an entry pointing outside the
    data (before byte 8 or past ``limit``, the footer) is ignored."""
    if a + 36 > end:
        return
    t0, t1, start, length, map_len = struct.unpack_from("<QQQQI", mm, a)
    b = a + 36 + map_len
    if map_len % 10 or b + 8 > end:
        return
    offs = [struct.unpack_from("<HQ", mm, a + 36 + 10 * i)[1] for i in range(map_len // 10)]
    (mi_len,) = struct.unpack_from("<Q", mm, b)
    if not (8 <= start and length >= 9 and start + length + mi_len <= limit):
        return
    mi_start = min(offs) if offs else start + length
    out[int(start)] = (int(length), int(mi_start), int(mi_len), int(t0), int(t1))


_PREFETCH = True     # inflate the next chunk in a worker thread (see _Scan._prefetch)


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
        # the summary's chunk index (chunk start -> entry), trusted while every intact chunk read
        # agrees with it: where to go on after a damaged chunk whose length field is wrong too
        self._chunk_at: dict = dict(summary.chunk_index) if summary.problem is None else {}
        self._starts = sorted(self._chunk_at)
        self._t_last: int | None = None         # message end time of the last chunk read [ns]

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
            while True:
                self._run(mm, n, pos, unpack, runs)
                st = self.stop
                if st is None or st["kind"] == "unfinished" or (q := self._resync(st["pos"] + 1)) is None:
                    break
                self._skip_region(st, q)        # records unreadable from st["pos"]: go on at the intact chunk at q
                self.stop, pos = None, q
            flush = getattr(self.sink, "flush", None)
            if flush is not None:
                flush()                         # decode the last batch here (a decoder may raise _Irregular)
        except BaseException:
            discard = getattr(self.sink, "discard", None)
            if discard is not None:
                discard()                       # held blocks may be views of the mapping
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
                if self._chunk_at:
                    ci = self._chunk_at.get(pos)
                    if ci is not None and (op != _OP_CHUNK or 9 + ln != ci[0]) and not self._next_is_intact(pos):
                        # the summary says a chunk of ci[0] bytes starts here; its header is damaged
                        pos = self._skip_indexed(pos, "its opcode or length disagrees with the summary's chunk index")
                        continue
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
                            # its length field may be wrong too: the summary's chunk index, if any,
                            # says where the next chunk starts
                            pos = self._skip_indexed(pos, str(e), k_chunk)
                            continue
                        # only this chunk is lost: its message indexes (outside it) tell what it held
                        index = _message_index(mm, mis) or self._indexed_messages(pos) or {}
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
                    (self._t_last,) = unpack("<Q", mm, pos + 17)      # the chunk's message end time
                    if self._chunk_at and self._chunk_at.get(pos, (None,))[0] != end - pos:
                        self._chunk_at, self._starts = {}, []     # the index disagrees with an intact chunk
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

    def _skip_indexed(self, pos: int, why: str, k_chunk: int | None = None) -> int:
        """A damaged chunk at ``pos`` whose end cannot be read from its own record: the chunk index
        of an intact summary locates the next chunk (or, after the last one, the end of its message
        indexes); the chunk is listed as skipped with what its message indexes say it held. No index
        entry to go on with: stop there (_Damaged), as without a summary."""
        k_chunk = k_chunk or self.n_chunks + len(self.bad_chunks) + 1
        ci = self._chunk_at.get(pos)
        nxt = None
        if ci is not None:
            i = bisect.bisect_right(self._starts, pos)
            if i < len(self._starts):
                nxt = self._starts[i]
            else:
                q = max(pos + ci[0], ci[1] + ci[2])
                nxt = q if self._next_is_intact(q) else None
        if nxt is None and (nxt := self._resync(pos + 1)) is not None:
            why += f"; went on at the next intact chunk found after it, at byte {nxt}"
        elif nxt is not None:
            why += "; went on at the next chunk the summary lists"
        if nxt is None:
            raise _Damaged(f"chunk {k_chunk} at byte {pos}: {why}")
        index = self._indexed_messages(pos) or {}
        span = ((ci[4] - ci[3]) / 1e9 if 0 <= ci[4] - ci[3] < 10 ** 15 else None) if ci is not None else self._gap_to(nxt)
        self.bad_chunks.append({"chunk": k_chunk, "pos": pos, "why": why, "lost": {k: len(v) for k, v in index.items()},
                                "t_span": span})
        self._ahead.pop(pos, None)
        self.end_pos = nxt
        return nxt

    def _resync(self, start: int) -> int | None:
        """The first position at or after ``start`` where an intact chunk (or the data-end record)
        starts, as _next_is_intact judges it (a chunk's header fields must add up to its record
        length: a random byte string passes with odds of ~2^-60; the chunk's CRC and decompression
        are checked when it is read); None when there is none before the end of the file. Used
        where the file cannot be read on from its own records or the summary (bytes inserted or
        lost inside a chunk, a damaged record between chunks): the chunks after the damage are
        read instead of being lost."""
        u8, n = self._u8, self.size
        a = start
        while a + 9 <= n:
            b = min(n, a + (1 << 22))
            w = u8[a:b]
            for c in np.flatnonzero((w == _OP_CHUNK) | (w == _OP_DATA_END)):
                q = a + int(c)
                if self._next_is_intact(q) and q < n:
                    return q
            a = b
        return None

    def _gap_to(self, q: int) -> float | None:
        """Log time [s] from the end of the last chunk read to the start of the chunk at ``q`` (what a
        skipped region held at most), None when either is unknown."""
        if self._t_last is None or self.mm[q] != _OP_CHUNK:
            return None
        (t0,) = struct.unpack_from("<Q", self.mm, q + 9)
        d = t0 - self._t_last
        return d / 1e9 if 0 <= d < 10 ** 15 else None

    def _skip_region(self, st: dict, q: int) -> None:
        """Reading stopped at ``st["pos"]`` (a damaged or truncated record, see _run) but an intact
        chunk starts at ``q``: list the bytes between as skipped (what they held is unknown)."""
        why = st.get("why") or (f"a record at byte {st['pos']} runs past the end of the file" if st["kind"] ==
                                "truncated" else "unreadable records")
        self.bad_chunks.append({"chunk": self.n_chunks + len(self.bad_chunks) + 1, "pos": st["pos"],
                                "why": f"{why}; the {q - st['pos']} bytes up to byte {q} were skipped, reading went "
                                       "on at the intact chunk found there", "lost": {}, "t_span": self._gap_to(q)})
        self.end_pos = q

    def _indexed_messages(self, pos: int):
        """The message indexes of the chunk at ``pos`` where the summary's chunk index puts them
        (channel id -> rows, as _message_index), None when there are none or they are unreadable."""
        ci = self._chunk_at.get(pos)
        if ci is None:
            return None
        mm, q, end, mis = self.mm, ci[1], ci[1] + ci[2], []
        while q + 9 <= end and mm[q] == _OP_MESSAGE_INDEX:
            (l2,) = struct.unpack_from("<Q", mm, q + 1)
            if q + 9 + l2 > end:
                return None
            mis.append((q, q + 9 + l2))
            q += 9 + l2
        return _message_index(mm, mis) if q == end else None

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
