"""Chunk inflation: decompression (zstd, lz4, none) with the declared size and CRC checked."""

from __future__ import annotations

import zlib

from .records import _Damaged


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
