"""The per-channel decoder base: payload rows grouped by length, exact-duplicate row hashes, column concatenation."""

from __future__ import annotations


import numpy as np

from .records import Schema


class _Irregular(Exception):
    """Raised by a block decoder to have every channel collected raw and decoded at once instead
    (the reference for the block-by-block decode; see :class:`_RawChannels`)."""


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
    """Decodes the blocks of one channel into columns (only rows that decode are kept). ``hashes``:
    False for a channel whose rows are never compared (the streamed read's IMU, truth and
    magnetometer: their stamps must strictly increase, so no two rows are duplicates; the column
    is then zeros)."""

    hashes = True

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
            cols["hash"] = row_hash(mat) if self.hashes else np.zeros(len(mat), np.uint64)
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
