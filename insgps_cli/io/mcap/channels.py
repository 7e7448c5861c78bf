"""Decoder per channel (make_decoder; our JSON truth decoder) and the sinks of the scan: decoded block by block, or collected raw and decoded at once."""

from __future__ import annotations

import json
from typing import Callable

import numpy as np

from .cdr import CDR_SPECS, _CdrDecoder
from .decoder import _concat, _Decoder
from .foxglove import _LocationFixJsonDecoder, _LocationFixProtobufDecoder
from .numjson import decode_json_block, _decode_json_list
from .records import Schema
from .roles import S_TRUTH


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


def make_decoder(name: str, schema: Schema | None, topic: str, encoding: str = "json") -> _Decoder:
    if name in CDR_SPECS:
        return _CdrDecoder(name, schema, topic)
    if name == S_TRUTH:
        return _TruthJsonDecoder(name, schema, topic)
    if encoding == "protobuf":
        return _LocationFixProtobufDecoder(name, schema, topic)
    return _LocationFixJsonDecoder(name, schema, topic)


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
            self.put(cid, self.decoder(cid).decode(u8, offs, lens, lts))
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
            self.put(cid, self.decoder(cid).decode(u8, offs, lens, lts))

    def put(self, cid, cols: dict) -> None:
        """Keep a decoded block of channel ``cid`` (in file order) for :meth:`result`; a streamed read
        (insgps_cli.io.mcap.stream) hands it on instead."""
        self.parts.setdefault(cid, []).append(cols)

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
