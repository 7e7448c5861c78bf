"""Isolated one-sample spikes in an IMU record: found, and repaired from their neighbours (the
``imu-spikes`` load-time check, validate.py).

A corrupted digit in one line of a text log (an increment of 4.4 m/s where 0.049 was recorded, a
rate of 880 m/s^2 for one 5 ms sample) passes every range check, yet the strapdown integrates it:
4.4 m/s of velocity error in one step, which the filter then "explains" with re-anchors and a
wrong attitude. Such a sample is told from real motion by its shape, judged per axis of each
signal (gyro, accelerometer and, when the log has them, the increments dtheta and dv: what the
strapdown integrates):

* it is far from BOTH neighbours, on the same side: the excursion ``e = x[i] - (x[i-1] + x[i+1])/2``;
* the neighbours agree with each other and the signal beyond them is smooth on one side at least:
  ``|e| > R c`` with ``c = max(|x[i+1] - x[i-1]|, min(left, right))``, ``left`` the largest of the
  :data:`SIDE` steps before x[i-1] (``|x[i-1] - x[i-2]|``, ``|x[i-2] - x[i-3]|``, ...), ``right``
  mirrored (R = :data:`RATIO`): a shock lasting three samples or more has a neighbour that is
  itself off, a burst of vibration has large steps on both sides;
* it is large against the local robust spread of the signal: ``|e| > K s``, ``s`` = 1.4826 x the
  median of ``|x[k-1] - 2 x[k] + x[k+1]| / 2`` (the second differences: bias, slow motion and
  turns cancel) over the :data:`HALF` samples on each side (the three second differences that
  contain x[i] left out), which is the standard deviation of e for white noise (K = :data:`K`);
  a strong vibration or a rough road raise s, and their samples stay unflagged;
* it is large in absolute terms: ``|e|`` above :data:`FLOOR` (accelerometer 10 m/s^2, gyro
  1 rad/s; for the increments the same rates x the longer of the two steps around the sample), so
  that a quiet or quantised signal (s near 0 at rest) does not flag a few counts of noise, and
  what is repaired is large enough to matter (10 m/s^2 for one 5 ms sample is 5 cm/s).

The first and last samples have one neighbour: ``e = x[0] - x[1]`` with ``c = right`` (the steps
after x[1]; mirrored at the end). Two spikes with one good sample between them are both
found (the min of the outer steps). A record of 3 samples: its middle one is judged (c = its
neighbours' disagreement, no spread), not its ends (one step beyond a neighbour: a step looks the
same); of 2 samples nothing (which one is off?).

Two corrupted samples in a row (a damaged block across a line end) have a neighbour that is itself
off: judged as a pair (a, a + 1) against the line between its outer neighbours x[a-1], x[a+2]
(``e_a = x[a] - (2 x[a-1] + x[a+2]) / 3``, mirrored for a + 1): both excursions above RATIO x
``max(|x[a+2] - x[a-1]|, the SIDE steps beyond x[a-1] AND beyond x[a+2])`` (smooth on both
sides: a burst of vibration is rough on one), above K x the local spread (the second differences
containing either sample left out) and above :data:`PAIR_FLOOR`, the full scale of a vehicle's IMU
(50 g, 40 rad/s): a real shock two samples long (a pothole at 50 Hz, tests/test_validate_spikes.py)
has exactly a pair's shape, and only a value no such sensor can output tells the corruption apart.
A pair is repaired to that line; pairs at the record's first or last two samples, three or more in
a row, and pairs below the pair floor are left.

Repair: the value is replaced by the mean of its two neighbours (at the ends: the one
neighbour; a pair: see above), on the flagged axis of the flagged signal only. For an increment that is the
integrated specific force / rotation of the interval to within the noise; dropping the row instead
would lose the interval's g dt of integrated specific force (5 cm/s per 5 ms row), and keeping it
keeps the corruption. Every judgment uses the values as read (a repair never feeds the next), and
each depends only on the samples within :data:`HALF` + 2 rows of it, so a record judged whole and
the same record fed in blocks of any size (:class:`Stage`) give the same verdicts and repairs.
"""

from __future__ import annotations

import warnings

import numpy as np

#: samples on each side of the local spread's window
HALF = 32
#: |e| above K x the local robust spread
K = 8.0
#: |e| above RATIO x the neighbours' own disagreement
RATIO = 3.0
#: steps beyond each neighbour that must be smooth (on one side at least)
SIDE = 3
#: absolute floor of |e| per signal, in rate units (m/s^2, rad/s); increments: x their step
FLOOR = {"accel": 10.0, "gyro": 1.0, "dv": 10.0, "dtheta": 1.0}
#: the floor of a pair (two corrupted samples in a row), in rate units: beyond the full scale of the
#: IMUs a vehicle carries (50 g; 40 rad/s = 2300 deg/s): a real shock of two samples (a pothole
#: sampled at 50 Hz) has the shape of a pair and stays below it, as the sensor saturates
PAIR_FLOOR = {"accel": 490.0, "gyro": 40.0, "dv": 490.0, "dtheta": 40.0}
INCREMENTS = ("dtheta", "dv")
#: rows after a sample that its verdict needs (its window's last second difference; a pair's first
#: sample: the window of the pair)
AHEAD = HALF + 2
#: rows before a sample that its verdict needs
BEHIND = HALF + 2
_MAD = 1.4826


def judge(x: np.ndarray, t: np.ndarray, b0: int, lo: int, hi: int, n: int | None, increment: bool,
          floor: float, pair_floor: float = np.inf):
    """The spikes among rows [lo, hi) (global indices) of one signal ``x`` (m, 3) whose row 0 is
    global row ``b0`` (stamps ``t``). ``n``: the record's length when the rows given end it, else
    None (then every judged row must have :data:`AHEAD` rows after it in ``x``). The rows from
    ``lo - BEHIND`` (or 0) must be in ``x``. Returns (global rows, axes, excursions e, local spreads
    s, repaired values), rows ascending, axes ascending within a row."""
    single = _single(x, t, b0, lo, hi, n, increment, floor)
    pair = _pairs(x, t, b0, lo, hi, n, increment, pair_floor) if np.isfinite(pair_floor) else _none()
    if not len(pair[0]):
        return single
    # a sample of a pair is the pair's (its repair: the line between the pair's outer neighbours)
    mine = set(zip(pair[0].tolist(), pair[1].tolist()))
    keep = np.array([(r, a) not in mine for r, a in zip(single[0].tolist(), single[1].tolist())], bool)
    rows, axes, e, sp, rp = (np.concatenate([a[keep] if len(a) else a, b]) for a, b in zip(single, pair))
    o = np.lexsort((axes, rows))
    return rows[o], axes[o], e[o], sp[o], rp[o]


def _single(x, t, b0, lo, hi, n, increment, floor):
    """:func:`judge`'s one-sample spikes."""
    m = len(x)
    end = b0 + m if n is None else n            # one past the last row that exists
    g = np.arange(lo, hi)
    if not len(g) or end < 3:
        return _none()
    xs = _padded(x, lo - b0, len(g), SIDE + 1)
    P = SIDE + 1
    xm1, x0, xp1 = xs[P - 1:P - 1 + len(g)], xs[P:P + len(g)], xs[P + 1:P + 1 + len(g)]
    e = x0 - 0.5 * (xm1 + xp1)
    first, last = g == 0, (g == end - 1) if n is not None else np.zeros(len(g), bool)
    if first.any():
        e[first] = (x0 - xp1)[first]
    if last.any():
        e[last] = (x0 - xm1)[last]
    fl = floor
    if increment:
        ts = _padded(t, lo - b0, len(g), 1)
        tp, t0, tn = ts[:-2], ts[1:-1], ts[2:]
        step = np.maximum(np.where(g >= 1, t0 - tp, 0.0), np.where(g + 1 <= end - 1, tn - t0, 0.0))
        fl = floor * step[:, None]
    ae = np.abs(e)
    big = ae > fl                                # the floor first: it leaves few rows to look at
    r = np.flatnonzero(big.any(axis=1))
    if not len(r):
        return _none()
    gr = g[r]

    def at(off):            # x[clip(L + off, 0, m - 1)] at the rows r
        return xs[P + off + r]

    with np.errstate(invalid="ignore"):
        out_l, out_r = _side(at, gr, end, -1), _side(at, gr, end, 1)
        lr = np.minimum(out_l, out_r)
        lr = np.where(np.isinf(lr), 0.0, lr)    # neither side has a step (the middle of 3 samples)
        c = np.maximum(np.abs(at(1) - at(-1)), lr)
        rep = 0.5 * (at(-1) + at(1))
        fr, lr = first[r], last[r]
        c[fr], rep[fr] = out_r[fr], at(1)[fr]
        c[lr], rep[lr] = out_l[lr], at(-1)[lr]
    cand = big[r] & (ae[r] > RATIO * c)
    if end == 3:                                # 3 samples: an end has one step beyond its neighbour,
        cand[gr != 1] = False                   # a step there looks the same: the middle one only
    ci, ca = np.nonzero(cand)
    if not len(ci):
        return _none()
    rep_c, ci = rep[ci, ca], r[ci]
    # the local robust spread at each candidate: second differences k in [i - HALF, i + HALF], |k - i| > 1
    s = _spread(x, b0, end, g[ci], ca, [k for k in range(-HALF, HALF + 1) if abs(k) > 1])
    hit = ae[ci, ca] > K * s
    ci, ca, s, rep_c = ci[hit], ca[hit], s[hit], rep_c[hit]
    return g[ci], ca, e[ci, ca], s, rep_c


def _pairs(x, t, b0, lo, hi, n, increment, floor):
    """:func:`judge`'s two corrupted samples in a row: the rows [lo, hi) that are one of a pair (a,
    a + 1) whose excursions from the line between its outer neighbours x[a-1], x[a+2] both pass the
    one-sample tests, the signal smooth beyond the outer neighbours on BOTH sides (a burst of
    vibration is rough on one side at least); repaired to that line. Pairs need an outer neighbour on
    each side (not the record's first or last two samples)."""
    m = len(x)
    end = b0 + m if n is None else n
    g = np.arange(lo, hi)
    if not len(g) or end < 4:
        return _none()
    P = SIDE + 2
    xs = _padded(x, lo - b0, len(g), P)
    ts = _padded(t, lo - b0, len(g), 2) if increment else None
    idx = np.arange(len(g))
    out = []
    for member in (0, 1):                        # g is the pair's first / second sample
        a = g - member

        def at(off, sel=slice(None)):            # x[a + off] (rows clipped to x)
            return xs[P - member + off + idx[sel]]

        ok = (a >= 1) & (a + 2 <= end - 1)
        p, q = at(-1), at(2)
        ba, bb = p + (q - p) / 3.0, p + 2.0 * (q - p) / 3.0
        ea, eb = at(0) - ba, at(1) - bb
        fl = floor
        if increment:                            # the longest of the pair's three steps
            tt = [ts[2 - member + k + idx] for k in (-1, 0, 1, 2)]
            fl = floor * np.maximum.reduce([tt[1] - tt[0], tt[2] - tt[1], tt[3] - tt[2]])[:, None]
        big = ok[:, None] & (np.abs(ea) > fl) & (np.abs(eb) > fl)
        r = np.flatnonzero(big.any(axis=1))
        if not len(r):
            continue
        ar = a[r]
        with np.errstate(invalid="ignore"):
            left = right = None
            for j in range(SIDE):                # steps beyond x[a-1] and beyond x[a+2]
                dl = np.where((ar - 2 - j >= 0)[:, None], np.abs(at(-1 - j, r) - at(-2 - j, r)), -np.inf)
                dr = np.where((ar + 3 + j <= end - 1)[:, None], np.abs(at(3 + j, r) - at(2 + j, r)), -np.inf)
                left = dl if left is None else np.maximum(left, dl)
                right = dr if right is None else np.maximum(right, dr)
            side = np.maximum(left, right)
            side = np.where(np.isneginf(side), 0.0, side)
            c = np.maximum(np.abs(q[r] - p[r]), side)
        ear, ebr = ea[r], eb[r]
        cand = big[r] & (np.abs(ear) > RATIO * c) & (np.abs(ebr) > RATIO * c)
        ci, ca = np.nonzero(cand)
        if not len(ci):
            continue
        # the local spread: second differences k in [a - HALF, a + 1 + HALF], those containing x[a] or
        # x[a + 1] (k = a - 1 .. a + 2) left out
        sp = _spread(x, b0, end, ar[ci], ca, [k for k in range(-HALF, HALF + 2) if not -1 <= k <= 2])
        e1, e2 = ear[ci, ca], ebr[ci, ca]
        hit = (np.abs(e1) > K * sp) & (np.abs(e2) > K * sp)
        rows = r[ci][hit]
        mine = (e1 if member == 0 else e2)[hit]
        fix = (ba if member == 0 else bb)[rows, ca[hit]]
        out.append((g[rows], ca[hit], mine, sp[hit], fix))
    if not out:
        return _none()
    return tuple(np.concatenate(c) for c in zip(*out))


def _spread(x, b0, end, centres, axes, offs):
    """The local robust spread (MAD of the second differences / 2) at each of the global rows
    ``centres`` on its axis ``axes`` of ``x`` (whose row 0 is global row ``b0``; the record ends
    before ``end``): over the second differences k = centre + offs with 1 <= k <= end - 2; 0 where
    none is."""
    m = len(x)
    kk = np.asarray(centres)[:, None] + np.asarray(offs)[None, :]
    ok = (kk >= 1) & (kk <= end - 2)
    kl = np.clip(kk - b0, 1, m - 2)
    col = np.asarray(axes)[:, None]
    d2 = np.where(ok, np.abs(x[kl - 1, col] - 2.0 * x[kl, col] + x[kl + 1, col]), np.nan)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)     # nanmedian's 'All-NaN slice': no window, s = 0
        s = _MAD * 0.5 * np.nanmedian(d2, axis=1)
    return np.where(np.isfinite(s), s, 0.0)


def _padded(x, a, cnt, p):
    """Rows [a - p, a + cnt + p) of x, the rows outside x repeating its first / last row."""
    m = len(x)
    a0, a1 = a - p, a + cnt + p
    core = x[max(a0, 0): min(a1, m)]
    pre, post = max(0, -a0), max(0, a1 - m)
    if pre or post:
        core = np.concatenate([np.repeat(core[:1], pre, axis=0), core, np.repeat(core[-1:], post, axis=0)])
    return core


def _side(at, g, end, sign):
    """The largest of the SIDE steps beyond the neighbour on one side (sign -1: |x[i-1] - x[i-2]|,
    |x[i-2] - x[i-3]|, ...; +1 mirrored): how smooth the signal is there; inf without any."""
    out = None
    for j in range(1, SIDE + 1):
        ok = (g + sign * (j + 1) >= 0) & (g + sign * (j + 1) <= end - 1)
        d = np.where(ok[:, None], np.abs(at(sign * (j + 1)) - at(sign * j)), -np.inf)
        out = d if out is None else np.maximum(out, d)
    return np.where(np.isneginf(out), np.inf, out)


def _none():
    z = np.zeros(0)
    return np.zeros(0, np.int64), np.zeros(0, np.int64), z, z, z


FIELDS = ("dtheta", "dv", "gyro", "accel")   # the increments first: what the strapdown integrates


class Hits:
    """The spikes found so far: each value (global row, signal, axis), its excursion, the local
    spread, the value as read, its neighbours and the repaired value."""

    def __init__(self):
        self._parts: list[tuple] = []
        self.first = None           # ((row, signal, axis), signal, t, value, left, right, spread, extra)

    def add(self, name, x, t, b0, res, extra=None):
        """One signal's :func:`judge` result on rows ``x`` (from global row b0; ``extra``: a per-row
        payload, e.g. the row number as read, recorded for the first spike)."""
        rows, axes, e, s, rep = res
        if not len(rows):
            return
        L = rows - b0
        val = x[L, axes]
        m = len(x)
        left = np.where(L >= 1, x[np.clip(L - 1, 0, m - 1), axes], np.nan)
        right = np.where(L + 1 <= m - 1, x[np.clip(L + 1, 0, m - 1), axes], np.nan)
        self._parts.append((rows, np.full(len(rows), FIELDS.index(name)), axes, rep, s))
        k = 0
        key = (int(rows[k]), FIELDS.index(name), int(axes[k]))
        if self.first is None or key < self.first[0]:
            self.first = (key, name, float(t[L[k]]), float(val[k]), float(left[k]), float(right[k]), float(s[k]),
                          None if extra is None else int(extra[L[k]]))

    def repairs(self):
        """(rows, signal indices into FIELDS, axes, repaired values), sorted by (row, signal, axis)."""
        return self.table()[:4]

    def table(self):
        """(rows, signal indices, axes, repaired values, local spreads), sorted by (row, signal, axis)."""
        if not self._parts:
            z = np.zeros(0, np.int64)
            return z, z, z, np.zeros(0), np.zeros(0)
        rows, fld, ax, val, s = (np.concatenate(c) for c in zip(*self._parts))
        o = np.lexsort((ax, fld, rows))
        return rows[o], fld[o], ax[o], val[o], s[o]

    @property
    def n_values(self) -> int:
        return int(sum(len(p[0]) for p in self._parts))

    @property
    def n_rows(self) -> int:
        if not self._parts:
            return 0
        return int(len(np.unique(np.concatenate([p[0] for p in self._parts]))))


def apply(cols: dict, b0: int, rows, fld, ax, val) -> dict:
    """``cols`` (signal -> (m, 3), global rows from b0) with the repairs that fall in them (copies of
    the signals that change)."""
    out = dict(cols)
    m = len(next(iter(cols.values()))) if cols else 0
    sel = (rows >= b0) & (rows < b0 + m)
    for j in np.unique(fld[sel]):
        name = FIELDS[j]
        w = sel & (fld == j)
        a = np.array(out[name], float, copy=True)
        a[rows[w] - b0, ax[w]] = val[w]
        out[name] = a
    return out


def scan(cols: dict, t: np.ndarray, extra=None) -> Hits:
    """The spikes of a whole record (signal -> (n, 3) as read; stamps t; extra: see Hits.add)."""
    hits = Hits()
    n = len(t)
    for name in FIELDS:
        x = cols.get(name)
        if x is None:
            continue
        x = np.asarray(x, float)
        hits.add(name, x, t, 0, judge(x, t, 0, 0, n, n, name in INCREMENTS, FLOOR[name], PAIR_FLOOR[name]), extra)
    return hits


class Stage:
    """:func:`scan` for a record fed in blocks (validate.Checker): each block's rows are held until
    the :data:`AHEAD` rows after them have come (or :meth:`flush` at the end), then released with
    their repairs applied (unless ``keep``). The rows before the first held one that a verdict needs
    are carried from block to block, so a spike on a block boundary is judged as in the whole record."""

    def __init__(self, names, keep: bool = False):
        self.names = [f for f in FIELDS if f in names]
        self.keep = keep
        self.hits = Hits()
        self.b0 = 0                 # global row of the buffer's first row
        self.next = 0               # first row not judged yet
        self.t = np.zeros(0)
        self.cols = {k: np.zeros((0, 3)) for k in self.names}
        self.extra = None           # per-row payload carried along (the raw row numbers)

    def feed(self, t, cols: dict, extra):
        """Rows appended; returns the rows released (t, cols, extra), or None."""
        if len(t):
            self.t = np.concatenate([self.t, np.asarray(t, float)])
            for k in self.names:
                self.cols[k] = np.concatenate([self.cols[k], np.asarray(cols[k], float)])
            self.extra = np.asarray(extra) if self.extra is None else np.concatenate([self.extra, extra])
        end = self.b0 + len(self.t)
        return self._release(max(self.next, end - AHEAD), None)

    def flush(self):
        return self._release(self.b0 + len(self.t), self.b0 + len(self.t))

    def _release(self, hi, n):
        lo = self.next
        if hi <= lo:
            return None
        now = Hits()
        for k in self.names:
            x = self.cols[k]
            res = judge(x, self.t, self.b0, lo, hi, n, k in INCREMENTS, FLOOR[k], PAIR_FLOOR[k])
            now.add(k, x, self.t, self.b0, res)
            self.hits.add(k, x, self.t, self.b0, res, self.extra)
        a, b = lo - self.b0, hi - self.b0
        out = {k: self.cols[k][a:b] for k in self.names}
        if not self.keep and now.n_values:
            out = apply(out, lo, *now.repairs())
        rel = (self.t[a:b], out, self.extra[a:b])
        self.next = hi
        cut = max(0, hi - BEHIND - self.b0)
        if cut:
            self.t = self.t[cut:]
            self.cols = {k: v[cut:] for k, v in self.cols.items()}
            self.extra = self.extra[cut:]
            self.b0 += cut
        return rel
