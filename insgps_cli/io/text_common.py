"""Shared helpers of the text readers (RTKLIB .pos, KF-GINS, mapped CSV).

* :func:`read_lines`: a text file as ``(line number, text)`` pairs; unreadable files are a
  :class:`LogError`, undecodable bytes become U+FFFD so that the error names the line.
* :func:`parse_numeric`: selected columns of delimited lines as float64, with a fast numpy path and
  a per-line fallback that finds the first bad line (or drops bad lines, when asked).
* :func:`numeric_block`: a whole file of numbers only, parsed in one vectorised block (pyarrow's
  CSV parser over the bytes with the blanks normalised by numpy), or None when the file holds
  anything else; the caller's per-line path then reads it and names the bad line.
* covariance helpers: RTKLIB's signed square roots, ENU -> NED, ECEF -> NED.
* :func:`check_time`: time must be finite and never go backwards; exact duplicates are dropped.
* :func:`stream_entry`: one ``Log.meta["streams"]`` record (see COMMON contract).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..errors import LogError

#: delimiters a mapping may name, and their meaning for str.split
DELIMITERS = {",": ",", ";": ";", "\t": "\t", "tab": "\t", "|": "|", " ": None, "whitespace": None}


def read_lines(path, max_bytes: int | None = None) -> list[tuple[int, str]]:
    """(1-based line number, line without end-of-line) for every line of ``path``."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            raw = f.read() if max_bytes is None else f.read(max_bytes)
    except IsADirectoryError:
        raise LogError(path, None, "is a folder, not a file") from None
    except OSError as e:
        raise LogError(path, None, f"cannot read: {e.strerror or e}") from None
    if b"\x00" in raw[:4096] and not raw.startswith((b"\xff\xfe", b"\xfe\xff")):
        raise LogError(path, None, "binary data, not a text file")
    text = raw.decode("utf-8-sig", errors="replace")
    lines = text.splitlines()
    if max_bytes is not None and len(raw) == max_bytes and lines:
        lines = lines[:-1]          # the last line may be cut
    return [(i + 1, ln) for i, ln in enumerate(lines)]


def split_fields(line: str, delim):
    """Fields of one line (``delim`` None = runs of whitespace), stripped of blanks and quotes."""
    parts = line.split() if delim is None else line.split(delim)
    return [p.strip().strip('"').strip("'").strip() for p in parts]


def _to_float(s: str) -> float:
    s = s.strip()
    if s == "":
        return math.nan
    if "_" in s:            # Python's float() would accept 1_000
        raise ValueError(s)
    return float(s)


def parse_numeric(path, rows: list[tuple[int, str]], delim, usecols: list[int], names: list[str],
                  on_bad: str = "error") -> tuple[np.ndarray, np.ndarray, int, str | None]:
    """Columns ``usecols`` (0-based field indexes) of ``rows`` as float64 (n, len(usecols)).

    Empty fields are NaN. A field that is not a number, or a line with too few fields, is a
    LogError naming the file, the line and the column (``names[j]``), unless ``on_bad == "drop"``:
    then the line is dropped and counted. Returns (data, line numbers, dropped count, first
    dropped line's reason)."""
    k = len(usecols)
    if not rows:
        return np.empty((0, k)), np.empty(0, dtype=np.int64), 0, None
    texts = [ln for _n, ln in rows]
    try:
        data = np.loadtxt(texts, delimiter=delim, usecols=usecols, dtype=np.float64, ndmin=2, comments=None,
                          quotechar='"')
        if data.shape != (len(rows), k):
            data = None
    except Exception:       # numpy's parser refused something: find it line by line below
        data = None
    if data is not None:
        return data, np.fromiter((n for n, _l in rows), dtype=np.int64, count=len(rows)), 0, None
    need = max(usecols) + 1
    out = np.empty((len(rows), k))
    keep = np.ones(len(rows), dtype=bool)
    dropped, first_reason = 0, None
    for r, (lineno, ln) in enumerate(rows):
        f = split_fields(ln, delim)
        reason = None
        if len(f) < need:
            reason = f"expected at least {need} fields, found {len(f)}"
        else:
            for j, c in enumerate(usecols):
                try:
                    out[r, j] = _to_float(f[c])
                except ValueError:
                    shown = f[c] if len(f[c]) <= 40 else f[c][:37] + "..."
                    reason = f"column {names[j]}: {shown!r} is not a number"
                    break
        if reason is not None:
            if on_bad != "drop":
                raise LogError(path, f"line {lineno}", reason)
            keep[r] = False
            dropped += 1
            if first_reason is None:
                first_reason = f"line {lineno}: {reason}"
    lines = np.fromiter((n for n, _l in rows), dtype=np.int64, count=len(rows))
    return out[keep], lines[keep], dropped, first_reason


def numeric_block(path) -> tuple[np.ndarray, np.ndarray] | None:
    """(data (n, ncols) float64, 1-based line numbers (n,)) of a file whose non-blank lines all hold
    the same number of plain decimal numbers, separated by blanks (spaces, tabs, runs of them) or by
    commas. None when pyarrow is missing or the file holds anything else (comments, quotes, a word,
    an empty field, ragged lines, non-ASCII bytes, nothing): the per-line path then reads it and
    reports the line. Same numbers as ``float()`` of each field (pyarrow parses correctly rounded).

    The bytes go to pyarrow's CSV reader in one call as they are (one space between fields, LF or
    CRLF: KF-GINS's own files); when that fails, the blanks are normalised once as a numpy byte
    array (tabs -> spaces, runs -> one space, none at line ends; with commas: every blank dropped)
    and the reader is tried again. Figures: bench/bench_kfgins_hour.py."""
    try:
        import pyarrow as pa
        import pyarrow.csv as pacsv
    except ImportError:
        return None
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError:
        return None
    if raw.startswith(b"\xef\xbb\xbf"):
        raw = raw[3:]
    end = raw.find(b"\n")
    comma = b"," in raw[:end if end >= 0 else len(raw)]
    got, raw = _plain_numbers(pa, pacsv, raw, comma)
    if got is None:
        return None
    n_lines = raw.count(b"\n") + (0 if raw.endswith(b"\n") else 1)
    if len(got) == n_lines:
        return got, np.arange(1, n_lines + 1, dtype=np.int64)
    u8 = np.frombuffer(raw, np.uint8)                                # blank lines: find the others
    nl = np.flatnonzero(u8 == 10)
    ends, starts = np.append(nl, len(u8)), np.concatenate(([0], nl + 1))
    cr = np.zeros(len(ends), bool)
    has = ends > starts
    cr[has] = u8[ends[has] - 1] == 13
    lines = np.flatnonzero(ends - starts - cr > 0).astype(np.int64) + 1
    return (got, lines) if len(lines) == len(got) else None


def _plain_numbers(pa, pacsv, raw: bytes, comma):
    """(every field of ``raw`` as float64 (n, ncols) or None, the bytes parsed): ``raw`` as it is,
    else with its blanks normalised once as a numpy byte array (whitespace-separated: tabs -> spaces,
    runs -> one space, none at line ends; with a separator character: every blank dropped).
    ``comma``: True for ",", False for whitespace, or the separator itself (",", ";", "|", "\t")."""
    sep = "," if comma is True else " " if comma is False else comma
    got = _arrow_numbers(pa, pacsv, raw, sep)
    if got is None:
        u8 = np.frombuffer(raw, np.uint8)
        blank = (u8 == 32) | (u8 == 9) | (u8 == 13)
        if sep != " ":
            blank &= u8 != ord(sep)
            if _blank_inside_field(u8, blank, ord(sep)):
                return None, raw          # "1 2,3": one field "1 2" (not a number), never 12
            u8 = u8[~blank]
        else:
            u = u8.copy()
            u[blank] = 32
            sep_ = blank | (u8 == 10)
            # a blank after a blank, a newline or the start goes; then a blank before a newline or the end
            u = u[~(blank & np.concatenate(([True], sep_[:-1])))]
            u8 = u[~((u == 32) & np.concatenate(((u == 10)[1:], [True])))]
        raw = u8.tobytes()
        got = _arrow_numbers(pa, pacsv, raw, sep)
    return got, raw


def _blank_inside_field(u8: np.ndarray, blank: np.ndarray, sep: int = 44) -> bool:
    """A blank (or a run of them) between two bytes of one ``sep``-separated field ("1 2,3"): dropping
    the blanks would join two numbers into one that no per-line reader sees."""
    at = np.flatnonzero(~blank)
    if len(at) < 2:
        return False
    gap = np.flatnonzero(np.diff(at) > 1)          # non-blank bytes with blanks between them
    if not len(gap):
        return False
    a, b = u8[at[gap]], u8[at[gap + 1]]
    sep_a = (a == sep) | (a == 10)
    sep_b = (b == sep) | (b == 10)
    return bool((~sep_a & ~sep_b).any())


class NotPlain(Exception):
    """A block of a file is not plain numbers (see :func:`numeric_blocks`): read the file whole."""


#: bytes of a text file parsed at once by :func:`numeric_blocks`
BLOCK_BYTES = 1 << 23


def numeric_blocks(path, skip_lines: int = 0, block_bytes: int | None = None, comma: bool | None = None,
                   start: int = 0, stop: int | None = None):
    """The numbers of a file that :func:`numeric_block` would parse whole, as consecutive float64
    blocks (m, ncols) of whole lines (the file read ``block_bytes`` at a time, cut after the last line
    end of each read; memory O(block)). ``skip_lines`` lines at the start are skipped (a CSV header);
    ``comma``: the separator (True ",", False whitespace, or the character itself: ",", ";", "|",
    "\t"; None: a comma on the first line read, as numeric_block decides). Blank
    lines are skipped. Raises :class:`NotPlain` (possibly after some blocks) for anything else: a
    comment, a word, an empty field, another column count than the first block's, pyarrow missing,
    an unreadable file: the caller then reads the file whole, which reports the line. ``start`` /
    ``stop``: the byte range of the file read (a line start / a line end; skip_lines counted from
    ``start``, a BOM dropped only at byte 0)."""
    try:
        import pyarrow as pa
        import pyarrow.csv as pacsv
    except ImportError:
        raise NotPlain("pyarrow is missing") from None
    block_bytes = block_bytes or BLOCK_BYTES
    try:
        f = open(path, "rb")
    except OSError as e:
        raise NotPlain(str(e)) from None
    with f:
        rest, first, ncols = b"", True, None
        left = None if stop is None else max(stop - start, 0)
        try:
            if start:
                f.seek(start)
        except OSError as e:
            raise NotPlain(str(e)) from None
        while True:
            try:
                buf = f.read(block_bytes if left is None else min(block_bytes, left))
            except OSError as e:
                raise NotPlain(str(e)) from None
            if left is not None:
                left -= len(buf)
            eof = not buf
            data = rest + buf if rest else buf
            end = len(data) if eof else data.rfind(b"\n") + 1
            if not eof and end == 0:
                rest = data
                continue
            rest = b"" if eof else data[end:]
            start = 0
            if first:
                first = False
                if not start and data.startswith(b"\xef\xbb\xbf"):
                    start = 3
                for _ in range(skip_lines):
                    k = data.find(b"\n", start, end)
                    start = end if k < 0 else k + 1
                if comma is None:
                    k = data.find(b"\n", start, end)
                    comma = data.find(b",", start, end if k < 0 else k) >= 0
                lead = b" \r\n" if comma == "\t" else b" \t\r\n"   # a leading tab: an empty first field
            while start < end and data[start] in lead:     # blank lines between blocks (and leading blanks)
                start += 1
            if start < end:
                got, _raw = _plain_numbers(pa, pacsv, memoryview(data)[start:end], comma)   # no copy of the block
                if got is None:
                    raise NotPlain("not plain numbers")
                if ncols is None:
                    ncols = got.shape[1]
                elif got.shape[1] != ncols:
                    raise NotPlain("another number of columns")
                yield got
            if eof:
                return


def _arrow_numbers(pa, pacsv, raw: bytes, delim: str) -> np.ndarray | None:
    """Every field of ``raw`` as float64 (n, ncols), ncols from the first line; None if any field
    is not a number or a line has another count (quotes are not special, nothing is null)."""
    head = bytes(raw[:1 << 16])          # raw: bytes or a memoryview of them
    if b"\n" not in head and len(raw) > len(head):
        head = bytes(raw)
    first = head[:head.find(b"\n")] if b"\n" in head else head
    first = first.rstrip(b"\r")
    if not first:
        return None
    names = [f"c{i}" for i in range(first.count(delim.encode()) + 1)]
    try:
        tbl = pacsv.read_csv(pa.py_buffer(raw), pacsv.ReadOptions(column_names=names, block_size=1 << 22),
                             pacsv.ParseOptions(delimiter=delim, quote_char=False),
                             pacsv.ConvertOptions(column_types={c: pa.float64() for c in names}, null_values=[],
                                                  strings_can_be_null=False))
    except Exception:       # ArrowInvalid & co.: ragged or not a number
        return None
    if not tbl.num_rows:
        return None
    data = np.empty((tbl.num_rows, len(names)))
    for j in range(len(names)):
        data[:, j] = tbl.column(j).to_numpy()
    return data


# --- covariance ---------------------------------------------------------------------------------
def signed_square(s):
    """RTKLIB writes off-diagonal covariances as sign(c) * sqrt(|c|): c = sign(s) * s^2."""
    s = np.asarray(s, dtype=float)
    return np.sign(s) * s * s


def enu_sd_to_ned_cov(sdn, sde, sdu, sdne=None, sdeu=None, sdun=None) -> np.ndarray:
    """(M, 3, 3) NED covariance from RTKLIB ENU std devs and signed-sqrt off-diagonals."""
    sdn, sde, sdu = (np.asarray(x, dtype=float) for x in (sdn, sde, sdu))
    m = len(sdn)
    z = np.zeros(m)
    ne = z if sdne is None else signed_square(sdne)
    eu = z if sdeu is None else signed_square(sdeu)
    nu = z if sdun is None else signed_square(sdun)
    cov = np.empty((m, 3, 3))
    cov[:, 0, 0], cov[:, 1, 1], cov[:, 2, 2] = sdn * sdn, sde * sde, sdu * sdu
    cov[:, 0, 1] = cov[:, 1, 0] = ne
    cov[:, 0, 2] = cov[:, 2, 0] = -nu      # N-D = -(N-U)
    cov[:, 1, 2] = cov[:, 2, 1] = -eu      # E-D = -(E-U)
    return cov


def ecef_cov_to_ned(cov_e: np.ndarray, lat, lon) -> np.ndarray:
    """P_n = C_e^n P_e C_n^e for (M, 3, 3) ECEF covariances at (lat, lon) [rad]."""
    from ..earth import dcm_ned_to_ecef

    c = dcm_ned_to_ecef(lat, lon)          # C_n^e
    return np.einsum("mji,mjk,mkl->mil", c, cov_e, c)


def ecef_vec_to_ned(v_e: np.ndarray, lat, lon) -> np.ndarray:
    from ..earth import dcm_ned_to_ecef

    c = dcm_ned_to_ecef(lat, lon)
    return np.einsum("mji,mj->mi", c, v_e)


def sym_from_6(xx, yy, zz, xy, yz, zx) -> np.ndarray:
    m = len(np.asarray(xx))
    cov = np.empty((m, 3, 3))
    cov[:, 0, 0], cov[:, 1, 1], cov[:, 2, 2] = xx, yy, zz
    cov[:, 0, 1] = cov[:, 1, 0] = xy
    cov[:, 1, 2] = cov[:, 2, 1] = yz
    cov[:, 0, 2] = cov[:, 2, 0] = zx
    return cov


# --- time ---------------------------------------------------------------------------------------
def check_time(path, t: np.ndarray, lines: np.ndarray, what: str, rec: str = "line") -> tuple[np.ndarray, list[str]]:
    """Mask of rows to keep and warnings: non-finite time or time going backwards is a LogError;
    exact duplicate stamps are dropped (the first is kept)."""
    warnings: list[str] = []
    t = np.asarray(t, dtype=float)
    bad = ~np.isfinite(t)
    if bad.any():
        raise LogError(path, f"{rec} {int(lines[int(np.flatnonzero(bad)[0])])}", f"{what}: time is not a finite number")
    keep = np.ones(len(t), dtype=bool)
    if len(t) > 1:
        d = np.diff(t)
        back = d < 0
        if back.any():
            i = int(np.flatnonzero(back)[0]) + 1
            raise LogError(path, f"{rec} {int(lines[i])}",
                           f"{what}: time goes backwards ({float(t[i - 1])!r} then {float(t[i])!r})")
        dup = d == 0
        if dup.any():
            keep[1:][dup] = False
            warnings.append(f"{Path(path).name}: {int(dup.sum())} {what} rows with a duplicate time stamp dropped "
                            f"(first at {rec} {int(lines[int(np.flatnonzero(dup)[0]) + 1])})")
    return keep, warnings


def unwrap_week(sow: np.ndarray) -> tuple[np.ndarray, int]:
    """Seconds of week that roll over (604799 -> 0) made continuous; returns (sow, rollovers)."""
    sow = np.asarray(sow, dtype=float)
    if len(sow) < 2:
        return sow, 0
    jumps = np.diff(sow) < -302_400.0
    if not jumps.any():
        return sow, 0
    return sow + 604_800.0 * np.concatenate([[0], np.cumsum(jumps)]), int(jumps.sum())


def stream_entry(source, schema, count, role, frame=None, units=None, t=None, note=None) -> dict:
    """One ``Log.meta["streams"]`` record."""
    t_first = t_last = None
    if t is not None and len(t):
        t_first, t_last = float(t[0]), float(t[-1])
    return {"source": str(source), "schema": schema, "count": int(count), "role": role, "frame": frame,
            "units": units, "t_first": t_first, "t_last": t_last, "note": note}
