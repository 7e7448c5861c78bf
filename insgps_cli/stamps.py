"""Sorted stamps (the IMU's, the truth's) of a streamed log without holding them (issue 22).

A streamed log (source.McapSource) keeps its IMU stamps in a temporary file instead of in memory
(8 bytes a sample: 23 MB at 4 h, 58 MB at 10 h at 200 Hz). What the replay asks of them is answered
from a small index built while they are written (:class:`StampsWriter`), reading back at most a few
blocks of :data:`BLOCK` stamps:

* ``len``, ``t[i]``, ``t[a:b]`` (an ndarray read back), :meth:`Stamps.searchsorted` (exact: the first
  stamp of every block in memory, then the block read);
* :meth:`Stamps.median_step` (``np.median(np.diff(t[a:b]))`` exactly: the nominal step, the display
  strides): from the exact counts of the distinct steps of the whole record, minus the steps outside
  the range, while there are at most :data:`MAX_DISTINCT` distinct steps; else an exact radix
  selection over the stamps read back (four passes);
* :meth:`Stamps.gaps` (estimators.gaps.find_gaps: the steps longer than a limit): the largest step
  of every block in memory, the blocks that hold a longer one read back;
* :meth:`Stamps.view` (a sub-range, lazily) and :func:`same_from` (whether the truth is on the IMU
  epochs).

Every function here also takes a plain ndarray (source.MemorySource, the whole-log readers) and gives
the numbers numpy gives for it.
"""

from __future__ import annotations

import numpy as np

#: stamps per block of the index (the first stamp and the largest step of each block are kept)
BLOCK = 4096

#: distinct step values counted exactly over the whole record (beyond: the radix selection)
MAX_DISTINCT = 1 << 15


def _merge(vals, cnts, v, c):
    """The counts (sorted distinct values, their counts) of two such count lists together."""
    if vals is None or not len(vals):
        return v, c
    u, inv = np.unique(np.concatenate([vals, v]), return_inverse=True)
    out = np.zeros(len(u), np.int64)
    np.add.at(out, inv, np.concatenate([cnts, c]))
    return u, out


def _count(d):
    v, c = np.unique(d, return_counts=True)
    return v, c.astype(np.int64)


class StampsWriter:
    """Appends sorted stamps block by block to ``spill`` (source._Spill of one column) and builds the
    index; :meth:`done` gives the :class:`Stamps`."""

    def __init__(self, spill):
        self.spill = spill
        self.n = 0
        self.first: list = []          # t[j * BLOCK]
        self.step_max: list = []       # per block j: the largest step t[k] - t[k-1], k in block j (k >= 1)
        self.vals = np.zeros(0)
        self.cnts = np.zeros(0, np.int64)
        self.counting = True
        self.prev = None               # the last stamp written

    def append(self, t) -> None:
        t = np.ascontiguousarray(t, dtype=float)
        m = len(t)
        if not m:
            return
        n0 = self.n
        self.spill.append(t)
        ks = np.arange(-(-n0 // BLOCK) * BLOCK, n0 + m, BLOCK)
        self.first.extend(t[ks - n0].tolist())
        if self.prev is None:
            d, e0 = np.diff(t), n0 + 1             # d[i]: the step ending at stamp e0 + i
        else:
            d, e0 = np.diff(t, prepend=self.prev), n0
        if len(d):
            e1 = e0 + len(d)
            for j in range(e0 // BLOCK, (e1 - 1) // BLOCK + 1):
                a, b = max(e0, j * BLOCK) - e0, min(e1, (j + 1) * BLOCK) - e0
                mx = float(np.max(d[a:b]))
                if j < len(self.step_max):
                    self.step_max[j] = max(self.step_max[j], mx)
                else:
                    self.step_max.extend([-np.inf] * (j - len(self.step_max)) + [mx])
            if self.counting:
                self.vals, self.cnts = _merge(self.vals, self.cnts, *_count(d))
                if len(self.vals) > MAX_DISTINCT:
                    self.counting, self.vals, self.cnts = False, None, None
        self.prev = float(t[-1])
        self.n += m

    def done(self) -> "Stamps":
        nb = -(-self.n // BLOCK)
        sm = np.full(nb, -np.inf)
        sm[:len(self.step_max)] = self.step_max[:nb]
        data = _Data(self.spill, self.n, np.asarray(self.first, float), sm,
                     (self.vals, self.cnts) if self.counting else None)
        return Stamps(data, 0, self.n)


class _Data:
    def __init__(self, spill, n, first, step_max, counts):
        self.spill, self.n, self.first, self.step_max, self.counts = spill, n, first, step_max, counts
        self.cache: dict = {}          # block index -> its stamps (the last two read)

    def read(self, a: int, b: int) -> np.ndarray:
        if b <= a:
            return np.zeros(0)
        j = a // BLOCK
        if b <= (j + 1) * BLOCK:                  # inside one block: through the cache
            blk = self.cache.get(j)
            if blk is None:
                blk = np.ascontiguousarray(self.spill.read(j * BLOCK, min(self.n, (j + 1) * BLOCK))[:, 0])
                if len(self.cache) >= 2:
                    self.cache.pop(next(iter(self.cache)))
                self.cache[j] = blk
            return blk[a - j * BLOCK:b - j * BLOCK].copy()
        return np.ascontiguousarray(self.spill.read(a, b)[:, 0])

    def searchsorted(self, v: float, side: str) -> int:
        m = int(np.searchsorted(self.first, v, side))
        if m == 0:
            return 0
        j = m - 1
        blk = self.read(j * BLOCK, min(self.n, (j + 1) * BLOCK))
        return j * BLOCK + int(np.searchsorted(blk, v, side))

    def steps(self, e0: int, e1: int):
        """The steps ending at stamps e0..e1-1 (e0 >= 1), block by block."""
        for a in range(e0, e1, 1 << 16):
            b = min(e1, a + (1 << 16))
            yield np.diff(self.read(a - 1, b))


class Stamps:
    """The stamps [lo, hi) of a record written by :class:`StampsWriter` (see the module docstring)."""

    ndim = 1

    def __init__(self, data: _Data, lo: int, hi: int):
        self._d, self.lo, self.hi = data, lo, hi

    def __len__(self) -> int:
        return self.hi - self.lo

    @property
    def shape(self):
        return (len(self),)

    def __getitem__(self, key):
        n = len(self)
        if isinstance(key, slice):
            a, b, step = key.indices(n)
            if step != 1:
                raise TypeError("a streamed log's stamps are read by contiguous slices")
            return self._d.read(self.lo + a, self.lo + max(a, b))
        i = int(key)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"stamp {key} of {n}")
        return float(self._d.read(self.lo + i, self.lo + i + 1)[0])

    def view(self, a: int = 0, b: int | None = None) -> "Stamps":
        a, b, _ = slice(a, b).indices(len(self))
        return Stamps(self._d, self.lo + a, self.lo + max(a, b))

    def __array__(self, dtype=None, copy=None):
        """All the stamps read back (O(log): what the whole-log paths ask for)."""
        a = self[0:len(self)]
        return a if dtype is None else a.astype(dtype)

    def searchsorted(self, v, side: str = "left", sorter=None):
        """np.searchsorted(t, v, side) of a scalar v (an array of them: one by one)."""
        if sorter is not None:
            raise TypeError("sorted stamps take no sorter")
        if np.ndim(v):
            return np.array([self.searchsorted(x, side) for x in np.asarray(v).ravel()],
                            np.int64).reshape(np.shape(v))
        k = self._d.searchsorted(float(v), side)
        return min(max(k, self.lo), self.hi) - self.lo

    def gaps(self, max_gap: float, t_start: float) -> np.ndarray:
        """estimators.gaps.find_gaps of these stamps: indices k with t[k+1] - t[k] > max_gap and
        t[k+1] > t_start."""
        d = self._d
        e0, e1 = self.lo + 1, self.hi              # the steps ending at e0..e1-1
        out = []
        if e1 > e0:
            for j in np.flatnonzero(d.step_max > max_gap):
                a, b = max(e0, int(j) * BLOCK), min(e1, (int(j) + 1) * BLOCK)
                if b <= a:
                    continue
                t = d.read(a - 1, b)
                k = np.flatnonzero((np.diff(t) > max_gap) & (t[1:] > t_start))
                out.append(k + a - 1 - self.lo)
        return np.concatenate(out).astype(np.int64) if out else np.empty(0, dtype=np.int64)

    def median_step(self) -> float:
        """np.median(np.diff(t)) of these stamps, exactly (nan for fewer than two)."""
        e0, e1 = self.lo + 1, self.hi
        m = e1 - e0
        if m < 1:
            return float("nan")
        ranks = [m // 2] if m % 2 else [m // 2 - 1, m // 2]
        d = self._d
        counts = None
        if d.counts is not None:
            vals, cnts = d.counts
            outside = (e0 - 1) + (d.n - e1)        # steps ending at 1..e0-1 and e1..n-1
            if outside <= m:
                cnts = cnts.copy()
                for a, b in ((1, e0), (e1, d.n)):
                    for s in d.steps(a, b):
                        v, c = _count(s)
                        cnts[np.searchsorted(vals, v)] -= c
                counts = vals, cnts
            else:
                vals = cnts = None
                for s in d.steps(e0, e1):
                    vals, cnts = _merge(vals, cnts, *_count(s))
                    if len(vals) > MAX_DISTINCT:
                        break
                else:
                    counts = vals, cnts
        if counts is not None:
            vals, cnts = counts
            c = np.cumsum(cnts)
            x = [vals[int(np.searchsorted(c, r, "right"))] for r in ranks]
        else:
            x = _radix_select(lambda: d.steps(e0, e1), ranks)
        return float(x[0]) if len(x) == 1 else float(np.mean(np.array(x)))


def _keys(d):
    """float64 -> uint64 keys in the same order."""
    bits = np.ascontiguousarray(d, dtype=np.float64).view(np.uint64)
    neg = (bits >> np.uint64(63)).astype(bool)
    return np.where(neg, ~bits, bits | np.uint64(1 << 63))


def _radix_select(blocks, ranks):
    """The values of the given ranks (0-based, in increasing order) among the values of ``blocks()``
    (a fresh iterator of arrays each call): four passes of 16-bit digits over the order-keeping
    integer keys of the values."""
    prefix = [np.uint64(0)] * len(ranks)
    rank = list(ranks)
    for p in range(4):
        shift = np.uint64(48 - 16 * p)
        hist = [np.zeros(1 << 16, np.int64) for _ in ranks]
        for blk in blocks():
            k = _keys(blk)
            dig = ((k >> shift) & np.uint64(0xFFFF)).astype(np.int64)
            for i in range(len(ranks)):
                sel = dig if p == 0 else dig[(k >> (shift + np.uint64(16))) == prefix[i]]
                hist[i] += np.bincount(sel, minlength=1 << 16)
        for i in range(len(ranks)):
            c = np.cumsum(hist[i])
            g = int(np.searchsorted(c, rank[i], "right"))
            rank[i] -= int(c[g - 1]) if g else 0
            prefix[i] = (prefix[i] << np.uint64(16)) | np.uint64(g)
    out = []
    for key in prefix:
        bits = key & ~np.uint64(1 << 63) if key >> np.uint64(63) else ~key
        out.append(np.array([bits], np.uint64).view(np.float64)[0])
    return out


# ---- the same questions of a plain ndarray or of Stamps
def median_step(t) -> float:
    """np.median(np.diff(t)) (nan for fewer than two stamps)."""
    if isinstance(t, Stamps):
        return t.median_step()
    return float(np.median(np.diff(np.asarray(t, dtype=float)))) if len(t) > 1 else float("nan")


def view(t, a: int = 0, b: int | None = None):
    """t[a:b] without reading a streamed record's stamps back."""
    return t.view(a, b) if isinstance(t, Stamps) else t[a:b]


def same_from(tt, t, k: int) -> bool:
    """True when the stamps ``tt`` are t[k:] (the truth on the IMU's epochs from its k-th)."""
    if len(tt) != len(t) - k:
        return False
    if isinstance(tt, Stamps) and isinstance(t, Stamps) and tt._d is t._d:
        return tt.lo == t.lo + k
    n = len(tt)
    for a in range(0, n, 1 << 16):
        b = min(n, a + (1 << 16))
        if not np.array_equal(tt[a:b], t[k + a:k + b]):
            return False
    return True
