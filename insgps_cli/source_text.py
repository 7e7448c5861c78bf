"""Text logs read streamed (issue 22): a KF-GINS dataset (io/kfgins.py) and our CSV folder
(io/csv_log.py) as a :class:`TextSource`, the log source of the replay (source.py).

The high-rate files (the KF-GINS IMU file and truth ``.nav``; ``imu.csv`` and ``truth.csv``) are
parsed in byte blocks of whole lines (``text_common.numeric_blocks``: pyarrow's CSV parser, the
parser of the whole read's ``numeric_block``), converted per block exactly as the whole read
converts the arrays (the same element-wise operations, so the same floats) and written to anonymous
temporary files (rows of float64, ``source._Spill``). The GNSS fixes, magnetometer and odometer
(1-100 Hz) are read whole by the whole read's own functions (a mapped stream in the IMU's file:
parsed from the IMU's blocks, see :class:`_MappedBlocks`). Then ``validate.Checker`` gets the
GPS first and the IMU and truth rows in step, 65 536 rows at a time, as ``validate.check_log``
feeds it for the whole log (so the findings, facts and kept rows are those of the whole read); the
rows it keeps go to a second temporary file, read back chunk by chunk (``source.McapSource``'s
reading side, inherited). Memory: O(block) + the IMU stamps (8 B a sample) + the low-rate streams.

Only the plain case streams; anything else raises :class:`NotStreamable` and
``source.open_source`` reads the log whole (``read_log`` + ``check_log``), which gives every error
and warning as before (one line naming the file, the line and the problem): a comment, a word or
an empty field, another column count, non-finite values or any value the reader refuses, stamps
not strictly increasing (duplicates, backwards, a week rollover), a KF-GINS ``.bin`` IMU file, a
Checker that finds stamps going backwards, fewer than 2 IMU samples, reader options. Reader errors
are never reported from here.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .log import Imu, Log, Truth
from .source import McapSource, _col, _patch_imu, _Spill, _SpilledRows
from .stamps import StampsWriter, median_step

#: the readers whose logs stream (io.choose_reader's names)
READERS = ("kfgins", "csv", "mapped", "rosbag2")


class NotStreamable(Exception):
    """The log is not the plain case the streamed read handles: read it whole."""


def open_text(reader: str, path, opts: dict, accept, warn):
    """A :class:`TextSource` of the log at ``path`` (``reader``: io.choose_reader's name), its warnings
    handed to ``warn`` prefixed by the file as the whole read's are; None when it must be read whole
    (another reader, reader options, not the plain case). Raises ValidationError as check_log would."""
    if reader not in READERS:
        return None
    try:
        src, warnings = TextSource.open(reader, path, opts, accept)
    except NotStreamable:
        return None
    for w in warnings:
        warn(f"{path}: {w}")
    return src


class _Scan:
    """What the scan of a text log gives: the converted IMU rows (t, gyro, accel[, dtheta, dv]) and
    truth rows (t, lat, lon, h, vel, quat[, bias_accel][, bias_gyro]) in temporary files, and the Log
    skeleton (gps, mag, odometer whole, meta, t0_ns, time_base; imu: an empty Imu of its kind)."""

    def __init__(self):
        self.imu: _Spill | None = None
        self.truth: _Spill | None = None
        self.tbias = (False, False)
        self.incr = False
        self.skel: Log | None = None
        self.sow: _Spill | None = None      # KF-GINS: the IMU's stamps while it is scanned

    def close(self):
        for sp in (self.imu, self.truth, self.sow):
            if sp is not None:
                sp.close()


def _stack(cols, ncol: int) -> np.ndarray:
    """Columns (1-D or (m, k)) side by side as (m, ncol) float64 rows (what _Spill.append writes)."""
    m = len(cols[0])
    a = np.empty((m, ncol))
    j = 0
    for c in cols:
        c = np.asarray(c, float).reshape(m, -1)
        a[:, j:j + c.shape[1]] = c
        j += c.shape[1]
    return a


def _same_bits(cols, blk: np.ndarray) -> bool:
    """The columns side by side are ``blk`` bit for bit (compared as 64-bit words, without a copy)."""
    m, j = len(blk), 0
    words = blk.view(np.uint64)
    for c in cols:
        c = np.asarray(c, float).reshape(m, -1)
        k = c.shape[1]
        if j + k > blk.shape[1] or not np.array_equal(c.view(np.uint64), words[:, j:j + k]):
            return False
        j += k
    return j == blk.shape[1]


class _Kept:
    """The rows the Checker keeps of a scanned spill: the scanned file itself while every block comes
    back whole and unchanged (the plain case: no second copy on disk), else a new file (the kept
    rows before the first changed block copied into it first)."""

    def __init__(self, raw: _Spill):
        self.raw, self.out = raw, None

    def put(self, a: int, blk: np.ndarray, cols) -> None:
        if self.out is None and cols is not None and len(cols[0]) == len(blk) and _same_bits(cols, blk):
            return
        rows = _stack(cols, self.raw.ncol) if cols is not None and len(cols[0]) else np.empty((0, self.raw.ncol))
        if self.out is None:
            self.out = _Spill(self.raw.ncol)
            for k in range(0, a, 1 << 16):
                self.out.append(self.raw.read(k, min(a, k + (1 << 16))))
        if len(rows):
            self.out.append(rows)

    def done(self, scan: "_Scan", key: str) -> _Spill:
        """The kept rows' file (the scan then does not close the scanned one when it is that)."""
        if self.out is None:
            setattr(scan, key, None)
            return self.raw
        return self.out


class TextSource(McapSource):
    """A text log read in one streamed pass (see the module docstring); the reading side (chunks,
    head, whole, the truth, the RMS of the physical tuning) is McapSource's."""

    streamed = True

    #: IMU rows per block fed to the Checker (validate._validate_stream's block)
    CHECK_ROWS = 1 << 16

    @classmethod
    def open(cls, reader: str, path, opts: dict, accept=()) -> tuple["TextSource", list[str]]:
        from .errors import LogError
        from .validate import Checker, ValidationError, reader_warnings

        if opts and reader not in ("mapped", "rosbag2"):
            raise NotStreamable(f"options {sorted(opts)}")
        self = cls()
        self._imu = self._truth = self._mag = self._stamps = self._tstamps = None
        scan = _Scan()
        try:
            try:
                if reader == "mapped":
                    _scan_mapped(path, scan, opts)
                elif reader == "rosbag2":
                    from .source_bag import scan_rosbag2

                    scan_rosbag2(path, scan, opts)
                else:
                    (_scan_kfgins if reader == "kfgins" else _scan_csv)(path, scan)
            except LogError as e:           # the whole read reports it, with the whole read's context
                raise NotStreamable(str(e)) from None
            skel = scan.skel
            self._incr, self._tbias, self.sampling = scan.incr, scan.tbias, skel.imu.sampling
            # as validate.check_log (the --accept overrides applied at finish; imu-spikes: the spikes kept as read)
            checker = Checker(path, meta=skel.meta if isinstance(skel.meta, dict) else None, accept=accept)
            kept_t, kept_tt = self._check(checker, scan, skel)
            if checker.unsorted:
                raise NotStreamable("the checker found stamps going backwards")
            rep = checker.finish(skel.gps, skel.mag, skel.odometer)
            if {"imu-mostly-bad", "imu-too-short"} & rep.codes():
                raise NotStreamable("no usable IMU record")
            if rep.errors:
                raise ValidationError(path, rep.errors[0])
            _patch_imu(self._imu, checker.imu_repairs())
            if checker._truth_none() and self._truth is not None:
                self._truth.close()
                self._truth, kept_tt = None, None
                self._tstamps.close()
                self._tstamps = None
        except BaseException:
            self.close()
            raise
        finally:
            scan.close()
        self.name, self.meta, self.t0_ns, self.time_base = str(path), skel.meta, skel.t0_ns, skel.time_base
        self.gps, self.mag, self.odometer = rep.log.gps, rep.log.mag, rep.log.odometer
        self.facts = rep.facts
        self._set_stamps(kept_t, kept_tt if kept_tt is not None and len(kept_tt) else None)
        mag = self.mag
        if mag is not None and len(mag.t):
            n = len(mag.t)                   # checked whole; read back per chunk (as McapSource)
            self._mag = _Spill(4)
            self._mag.append(mag.t, mag.field)
            self.mag = dataclasses.replace(mag, t=_SpilledRows(self._mag, n, 0), field=_SpilledRows(self._mag, n, 1, 4))
        return self, reader_warnings(skel) + [f.message for f in rep.warnings]

    def _check(self, checker, scan: _Scan, skel: Log):
        """Feed the scanned rows to ``checker`` as validate._validate_stream feeds a whole log (the GPS
        first, then IMU blocks of CHECK_ROWS, after each the truth blocks of CHECK_ROWS whose last
        stamp it has passed); the kept rows to the source's files. Returns the kept IMU and truth
        stamps (None without truth)."""
        if skel.gps is not None and len(skel.gps.t):
            checker.gps(skel.gps)
        B = self.CHECK_ROWS
        imu_raw, tr_raw = scan.imu, scan.truth
        n, L = imu_raw.n, 0 if tr_raw is None else tr_raw.n
        imu_out, tr_out = _Kept(imu_raw), None if tr_raw is None else _Kept(tr_raw)
        # the kept stamps: temporary files with a small index (insgps_cli.stamps), as McapSource's
        self._stamps = _Spill(1)
        ts = StampsWriter(self._stamps)
        tts = None
        if tr_raw is not None:
            self._tstamps = _Spill(1)
            tts = StampsWriter(self._tstamps)
        j = 0
        pending = None                       # (j, the truth block at j), read to see its last stamp

        def truth_block():
            nonlocal j, pending
            b = min(j + B, L)
            blk = pending[1] if pending is not None and pending[0] == j else tr_raw.read(j, b)
            pending = None
            kept = checker.truth(self._truth_block(blk))
            cols = None if kept is None else [kept.t, kept.lat, kept.lon, kept.h, kept.vel, kept.quat,
                                              *[x for x in (kept.bias_accel, kept.bias_gyro) if x is not None]]
            tr_out.put(j, blk, cols)
            if kept is not None and len(kept.t):
                tts.append(np.asarray(kept.t, float))
            j = b

        try:
            for a in range(0, n, B):
                b = min(a + B, n)
                blk = imu_raw.read(a, b)
                kept = checker.imu(self._imu_block(blk))
                imu_out.put(a, blk, None if kept is None else
                            [kept.t, kept.gyro, kept.accel, *([kept.dtheta, kept.dv] if self._incr else [])])
                if kept is not None and len(kept.t):
                    ts.append(np.asarray(kept.t, float))
                while j < L:
                    if b < n:
                        if pending is None or pending[0] != j:
                            pending = (j, tr_raw.read(j, min(j + B, L)))
                        if pending[1][-1, 0] > blk[-1, 0]:
                            break
                    truth_block()
                if checker.unsorted:
                    return None, None
            while j < L:
                truth_block()
            if tr_raw is not None and not L:
                checker.truth(self._truth_block(np.empty((0, tr_raw.ncol))))
        finally:
            self._imu = imu_out.done(scan, "imu")
            self._truth = None if tr_out is None else tr_out.done(scan, "truth")
        return ts.done(), (tts.done() if tts is not None and tts.n else None)

    def _imu_block(self, blk) -> Imu:
        kw = dict(dtheta=_col(blk, 7, 10), dv=_col(blk, 10, 13)) if self._incr else {}
        return Imu(t=_col(blk, 0), gyro=_col(blk, 1, 4), accel=_col(blk, 4, 7), sampling=self.sampling, **kw)

    def imu_rows(self, a, b, cls=Imu, **kw) -> Imu:
        """The IMU samples [a, b) with their increments when the log has them."""
        blk = self._imu.read(a, b)
        if self._incr:
            kw.update(dtheta=_col(blk, 7, 10), dv=_col(blk, 10, 13))
        return cls(t=_col(blk, 0), gyro=_col(blk, 1, 4), accel=_col(blk, 4, 7), sampling=self.sampling, **kw)


# ------------------------------------------------------------------------------------------ KF-GINS
def _strictly_after(t, prev) -> bool:
    """t (a block of stamps) strictly increases, also from ``prev`` (the last stamp before it, or None)."""
    d = np.diff(t) if prev is None else np.diff(t, prepend=prev)
    return bool((d > 0).all())


def _scan_kfgins(path, scan: _Scan) -> None:
    """The KF-GINS dataset as kfgins.read reads it (kfgins.plan, read_imu_file + imu_from_increments,
    read_gnss_file, read_nav): the IMU and the .nav in blocks."""
    from .io import kfgins as kg
    from .io import text_common as tc
    from .rotation import euler_to_quat
    from .timebase import NS, WEEK_S

    p = kg.plan(path)
    if p.imu.suffix.lower() == ".bin":
        raise NotStreamable("binary IMU file")
    # ---- IMU: sow, dtheta, dv (+ an ignored odometer column)
    scan.incr = True
    imu = scan.imu = _Spill(13)
    sow_sp = scan.sow = _Spill(1)           # the stamps, for the whole record's median step (insgps_cli.stamps)
    sows = StampsWriter(sow_sp)
    prev_all, prev, ncols, outside = None, None, None, 0
    row0 = None
    for d in _blocks(tc, p.imu):
        if ncols is None:
            ncols = d.shape[1]
            if ncols not in (7, 8):
                raise NotStreamable("IMU columns")
        d = d[:, :7]
        sow = d[:, 0]
        if not (np.isfinite(d).all() and ((sow >= 0) & (sow <= WEEK_S)).all() and _strictly_after(sow, prev_all)
                and not (np.abs(d[:, 1:7]) > 10.0).any()):
            raise NotStreamable("IMU values")
        prev_all = float(sow[-1])
        if p.window is not None:
            m = (sow >= p.window[0]) & (sow <= p.window[1])
            outside += int((~m).sum())
            d, sow = d[m], sow[m]
        if not len(sow):
            continue
        if row0 is None:
            row0 = d[0].copy()
            sow0 = float(sow[0])
        dt = np.diff(sow, prepend=np.nan if prev is None else prev)
        prev = float(sow[-1])
        dth, dv = d[:, 1:4], d[:, 4:7]
        imu.append(sow - sow0, dth / dt[:, None], dv / dt[:, None], dth, dv)
        sows.append(sow)
    if imu.n < 2:
        raise NotStreamable("fewer than 2 IMU samples")
    sow_all = sows.done()
    nominal = median_step(sow_all)
    r = imu.read(0, 1)                      # row 0's rates use the nominal step (imu_from_increments)
    r[0, 1:4], r[0, 4:7] = row0[1:4] / nominal, row0[4:7] / nominal
    imu.f.seek(0)
    imu.f.write(r.data)
    if ncols == 8:
        p.warnings.append(kg.odometer_note(p.imu))
    if outside:
        p.conversions.append(kg.window_note(outside))
    t_ends = np.array([0.0, float(sow_all[len(sow_all) - 1]) - sow0])
    t0_ns = kg.imu_stream(p, np.array([sow0]), imu.n, t_ends)
    gps = kg.gnss(p, sow0)
    # ---- truth .nav: week sow lat lon h vN vE vD roll pitch yaw [deg]
    if p.nav is not None:
        tr = scan.truth = _Spill(11)
        base = week0 = s0 = shift = None
        prev_t = None
        t_first = t_last = None
        for d in _blocks(tc, p.nav):
            if d.shape[1] != 11 or not np.isfinite(d).all():
                raise NotStreamable("nav columns")
            week, sow = d[:, 0], d[:, 1]
            if (week != np.round(week)).any() or (week < 0).any() or (week > 9999).any() \
                    or ((sow < 0) | (sow > WEEK_S)).any():
                raise NotStreamable("nav week/sow")
            week = week.astype(np.int64)
            if base is None:
                base = "gps_sow" if week[0] == 0 else "gps"
                week0, s0 = week[0], sow[0]
                tr_t0 = int(round(s0 * 1e9)) if base == "gps_sow" else int(week0) * WEEK_S * NS + int(round(s0 * 1e9))
                shift = kg.nav_shift(tr_t0, base, t0_ns)
            if ((week == 0) != (base == "gps_sow")).any():
                raise NotStreamable("nav weeks")
            t = sow - s0 if base == "gps_sow" else (week - week0) * float(WEEK_S) + (sow - s0)
            if not _strictly_after(t, prev_t):
                raise NotStreamable("nav stamps")
            prev_t = float(t[-1])
            lat, lon = d[:, 2], d[:, 3]
            if ((np.abs(lat) > 90) | (np.abs(lon) > 360)).any():
                raise NotStreamable("nav lat/lon")
            q = euler_to_quat(np.radians(d[:, 8]), np.radians(d[:, 9]), np.radians(d[:, 10]))
            tt = t + shift
            tr.append(tt, np.radians(lat), np.radians(lon), d[:, 4], d[:, 5:8], q)
            t_first = float(tt[0]) if t_first is None else t_first
            t_last = float(tt[-1])
        if not tr.n:
            raise NotStreamable("empty .nav")
        kg.nav_stream(p, tr.n, np.array([t_first, t_last]), base)
    scan.skel = Log(imu=Imu(t=np.zeros(0), gyro=np.zeros((0, 3)), accel=np.zeros((0, 3)), sampling="average",
                            dtheta=np.zeros((0, 3)), dv=np.zeros((0, 3))),
                    gps=gps, mag=None, truth=None, t0_ns=t0_ns, time_base="gps_sow", meta=kg.finish_meta(p),
                    path=str(path))


def _blocks(tc, path, **kw):
    """text_common.numeric_blocks, its NotPlain as NotStreamable."""
    it = tc.numeric_blocks(path, **kw)
    while True:
        try:
            d = next(it)
        except StopIteration:
            return
        except tc.NotPlain as e:
            raise NotStreamable(str(e)) from None
        yield d


# ------------------------------------------------------------------------------------------ CSV
def _scan_csv(path, scan: _Scan) -> None:
    """Our CSV folder as csv_log.read_csv reads it (read_meta, imu_of, read_low_rate, truth_of,
    finish_meta): imu.csv and truth.csv in blocks."""
    from pathlib import Path

    from .io import csv_log as cl
    from .io import text_common as tc

    folder = Path(path)
    t0_ns, time_base, sampling, meta = cl.read_meta(folder)
    spans = {}

    def table(name, kind, of, put):
        p = folder / name
        header = cl.parse_header(p, kind, _first_line(p))
        n, lo, hi = 0, np.inf, -np.inf
        for d in _blocks(tc, p, skip_lines=1, comma=True):
            if d.shape[1] != len(header):
                raise NotStreamable(f"{name}: columns")
            x = of({h: d[:, j] for j, h in enumerate(header)}, p)
            put(x)
            n += len(x.t)
            fin = x.t[np.isfinite(x.t)]
            if len(fin):
                lo, hi = min(lo, float(fin.min())), max(hi, float(fin.max()))
        if not n:
            raise NotStreamable(f"{name}: no rows")
        spans[name] = (n, (lo, hi) if hi >= lo else (None, None))

    def put_imu(x):
        if x.gyro is None or x.accel is None or (x.dtheta is None) != (x.dv is None):
            raise NotStreamable("imu.csv columns")
        if scan.imu is None:
            scan.incr = x.dtheta is not None
            scan.imu = _Spill(13 if scan.incr else 7)
        scan.imu.append(x.t, x.gyro, x.accel, *([x.dtheta, x.dv] if scan.incr else []))

    table("imu.csv", "imu", lambda c, p: cl.imu_of(c, p, sampling), put_imu)
    reader_warn: list[str] = []
    gps, mag, odo = cl.read_low_rate(folder, reader_warn)

    def put_truth(x):
        biases = x.bias_accel is not None, x.bias_gyro is not None
        if scan.truth is None:
            scan.tbias, scan.truth = biases, _Spill(11 + 3 * sum(biases))
        scan.truth.append(x.t, x.lat, x.lon, x.h, x.vel, x.quat,
                          *[b for b in (x.bias_accel, x.bias_gyro) if b is not None])

    if (folder / "truth.csv").is_file():
        table("truth.csv", "truth", cl.truth_of, put_truth)
    z3 = np.zeros((0, 3))
    imu = Imu(t=np.zeros(0), gyro=z3, accel=z3, sampling=sampling, **(dict(dtheta=z3, dv=z3) if scan.incr else {}))
    truth = None if scan.truth is None else Truth(t=np.zeros(0), lat=np.zeros(0), lon=np.zeros(0), h=np.zeros(0),
                                                   vel=z3, quat=np.zeros((0, 4)))
    meta = cl.finish_meta(folder, meta, imu, gps, mag, truth, odo, reader_warn, spans)
    scan.skel = Log(imu=imu, gps=gps, mag=mag, truth=None, t0_ns=t0_ns, time_base=time_base, meta=meta,
                    odometer=odo, path=str(path))


def _first_line(p) -> str:
    """The first line of a text file as the whole read sees it (UTF-8, a BOM dropped)."""
    try:
        with open(p, "rb") as f:
            raw = f.readline(1 << 16)
    except OSError as e:
        raise NotStreamable(str(e)) from None
    try:
        line = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise NotStreamable("header encoding") from None
    line = line.rstrip("\n").rstrip("\r")
    if not line.strip() or len(line.splitlines()) != 1:
        raise NotStreamable("header line")
    return line


# ------------------------------------------------------------------------------------------ mapped
#: bytes read at the start and the end of a mapped file to find its header and its footer lines
_EDGE_BYTES = 1 << 20
#: line breaks str.splitlines knows besides LF and CRLF (the whole read's lines): a file with one of
#: them near its header or footer is read whole
_ODD_BREAKS = (b"\x0b", b"\x0c", b"\x1c", b"\x1d", b"\x1e", b"\xc2\x85", b"\xe2\x80\xa8", b"\xe2\x80\xa9")


def _scan_mapped(path, scan: _Scan, opts: dict) -> None:
    """A log read with a column mapping (io/mapped.py) as mapped.read reads it: every line of
    ``mapped.read_with`` runs, with the [imu] and [truth] files read by :class:`_MappedBlocks` in
    blocks (converted by the whole read's own ``imu_values`` / ``truth_values``); GNSS,
    magnetometer, odometer whole. Any error of the reader: NotStreamable (the whole read reports it)."""
    from .errors import UsageError
    from .io import mapped as mm

    opts = dict(opts)
    mapping, imu_frame, quality = opts.pop("mapping", None), opts.pop("imu_frame", None), opts.pop("gps_quality", None)
    if opts:
        raise NotStreamable(f"options {sorted(opts)}")
    try:
        rd = mm._Reader(path, mapping, require_imu=True)
        mm.read_with(rd, imu_frame, quality, _MappedBlocks(scan, path))
    except UsageError as e:               # ConfigError, OutputError too; LogError is caught by open
        raise NotStreamable(str(e)) from None


#: the mapping's delimiters as text_common.numeric_blocks' separator (" ": runs of whitespace)
_SEPARATORS = {",": ",", ";": ";", "\t": "\t", "tab": "\t", "|": "|", " ": " ", "whitespace": " "}


class _MappedBlocks:
    """The streamed read's block reader of mapped.read_with (see _scan_mapped): the plain case only
    (numbers only between the header and the footer, any of the mapping's delimiters; required
    values finite; stamps strictly increasing), else NotStreamable. An RTKLIB .tag time spreads the
    ticks over the record's span: its last tick is read from the file's tail first (and checked
    against the last block's at the end). Streams sharing the IMU's file ([gps], [mag], [odometer]
    without a file of their own, the same layout) are parsed from the IMU's blocks and handed to
    mapped's csv_stream (rd.shared), which does the rest as for the whole read."""

    def __init__(self, scan: _Scan, path):
        self.scan, self.path = scan, path
        self.truth_rel = None

    def stream(self, rd, s, required, convert):
        """Read stream ``s`` (role imu or truth) into the scan's spill; returns (rows, (time base,
        origin, [first, last] stamp on the stream's own origin), note) as csv_stream + the array
        conversion would give them."""
        from .io import mapped as mm
        from .io import text_common as tc

        if s.role not in ("imu", "truth") or s.sparse:
            raise NotStreamable(f"[{s.role}] shares another stream's file")
        here = s.file.resolve()
        others = [st for st in rd.m.streams.values() if st is not s and st.file is not None
                  and st.file.resolve() == here]
        if s.role != "imu" and others:
            raise NotStreamable("another stream reads this file")
        for st in others:
            if not (st.sparse and st.role in ("gps", "mag", "odometer") and st.tab.get("format", "csv") == "csv"):
                raise NotStreamable(f"[{st.role}] reads the IMU's file with its own layout")
        tab = s.tab
        delim = tab.get("delimiter", ",")
        if delim not in _SEPARATORS:
            raise NotStreamable(f"delimiter {delim!r}")
        sep = _SEPARATORS[delim]
        com = tab.get("comment")
        if com is not None and (com[0].isalnum() or com[0] in "+-. \t"):
            raise NotStreamable("a comment prefix that can start a number")
        start, stop, head = _mapped_edges(s.file, tab.get("skip_rows", 0), tab.get("skip_footer", 0))
        tbl = mm._Table(s.file, s, rd.mp, {}, head=[(k, t) for k, t, _e in head])
        if tbl.names is not None:
            start = _line_end(head, tbl.header_line)
        else:
            start = _line_end(head, tab.get("skip_rows", 0)) if tab.get("skip_rows", 0) else start
        if stop is not None and stop <= start:
            raise NotStreamable("no data lines between the header and the footer")
        specs, need = _specs(tbl, s, rd.mp), required + list(_time_cols(s))
        # the streams sharing this file: their own table (columns by their names) on the same lines
        shared = []
        for st in others:
            t2 = mm._Table(s.file, st, rd.mp, {}, head=[(k, t) for k, t, _e in head])
            if (t2.key[1:], t2.header_line, t2.names) != (tbl.key[1:], tbl.header_line, tbl.names):
                raise NotStreamable(f"[{st.role}] reads the IMU's file with its own layout")
            shared.append((st, t2, _specs(t2, st, rd.mp), mm.stream_required(st) + list(_time_cols(st)), []))
        last = max(i for sp_ in [specs] + [x[2] for x in shared] for _q, idx in sp_ for i in idx)
        tag = None
        if s.time["base"] == "rtklib_tag":      # the span of the ticks: the last one from the file's tail
            row = _last_row(s.file, start, stop, sep)
            ti = dict(specs)["column"][0]
            if ti >= len(row):
                raise NotStreamable("a mapped column past the last field")
            tag = dict(first=None, last=row[ti] * s.time["factor"],
                       info=mm.read_tag(mm.tag_path(s, s.file, rd.base_dir)))
        incr = s.role == "imu" and "dtheta" in s.cols
        if s.role == "imu":
            self.scan.incr = incr
            sp = self.scan.imu = _Spill(13 if incr else 7)
            rel_sp = _Spill(1) if incr and "dt" not in s.cols else None
        else:
            sp = self.scan.truth = _Spill(11)
            rel_sp = None
        rels = None if rel_sp is None else StampsWriter(rel_sp)     # the stamps, for the record's median step
        n, org, prev, rel0 = 0, None, None, None
        prev_v = None
        try:
            for d in _blocks(tc, s.file, start=start, stop=stop, comma=sep):
                m = len(d)
                if last >= d.shape[1]:
                    raise NotStreamable("a mapped column past the last field")
                raw = {q: d[:, idx] for q, idx in specs}
                for q in need:
                    if q in raw and not np.isfinite(raw[q]).all():
                        raise NotStreamable(f"an empty or non-finite {q}")
                for _st, _t2, sspecs, sneed, parts in shared:     # a row without them: dropped (as _drop_nan)
                    r2 = {q: d[:, idx] for q, idx in sspecs}
                    ok = np.ones(m, bool)
                    for q in sneed:
                        if q in r2:
                            ok &= np.isfinite(r2[q]).all(axis=1)
                    parts.append(r2 if ok.all() else {q: x[ok] for q, x in r2.items()})
                v = raw["column"][:, 0] * s.time["factor"]
                if s.time["base"] == "gps_sow" and (np.diff(v, prepend=v[0] if prev_v is None else prev_v)
                                                    < -302_400.0).any():
                    raise NotStreamable("a week rollover")
                prev_v = float(v[-1])
                lines = np.zeros(m, np.int64)        # line numbers only name a bad line: then the whole read runs
                if not (np.abs(v) < 1e13).all():
                    raise NotStreamable("time out of range")
                span = None
                if tag is not None:
                    if tag["first"] is None:
                        tag["first"] = v[0]
                    span = (tag["first"], tag["last"], tag["info"])
                    if not span[1] > span[0]:
                        raise NotStreamable("the last tick is not after the first")
                # the whole read's warnings of the time (a .tag file's) once, at the first block
                base, origin, rel, note, o = mm._stream_time(s, raw, lines, s.file, rd.base_dir, rd.mp,
                                                             rd.warnings if org is None else [], org, span)
                if org is None:
                    org, first = o, (base, origin, note)
                    rel0 = float(rel[0])
                if not ((np.abs(rel) < 3.2e9).all() and abs(origin) < 4 * 10**18):
                    raise NotStreamable("time out of range")
                if not (np.isfinite(rel).all() and _strictly_after(rel, prev)):
                    raise NotStreamable("stamps not strictly increasing")
                x = convert(raw, rel, lines, np.nan if prev is None else prev)
                if s.role == "imu":
                    self.sampling = x["sampling"]
                    sp.append(rel - rel0, x["gyro"], x["accel"], *([x["dtheta"], x["dv"]] if incr else []))
                    if rels is not None:
                        rels.append(rel)
                else:
                    sp.append(rel, x["lat"], x["lon"], x["h"], x["vel"], x["quat"])
                prev = float(rel[-1])
                n += m
            if s.role == "imu" and n < 2:
                raise NotStreamable("fewer than 2 IMU samples")
            if not n:
                raise NotStreamable("no data rows")
            if tag is not None and prev_v != float(tag["last"]):
                raise NotStreamable("the tail's last tick is not the last block's")
            if rels is not None:                  # row 0's rates: the increments over the record's median step
                med = median_step(rels.done())
                r = sp.read(0, 1)
                r[0, 1:4], r[0, 4:7] = r[0, 7:10] / med, r[0, 10:13] / med
                sp.f.seek(0)
                sp.f.write(r.data)
        finally:
            if rel_sp is not None:
                rel_sp.close()
        tbl.n_rows = n
        rd.used.setdefault(str(s.file), set()).update(tbl.used)
        rd.tables.setdefault(str(s.file), tbl)
        for st, t2, sspecs, _need, parts in shared:
            t2.n_rows = n
            cols = {}
            for q, _i in sspecs:            # one quantity at a time: its blocks freed as it is joined
                cols[q] = np.concatenate([p.pop(q) for p in parts])
            rd.shared[st.key] = (t2, cols)
        base, origin, note = first
        return n, (base, origin, np.array([rel0, prev])), note

    def finish(self, rd, shifted, t0_ns, cb, gps, mag, odo):
        """The truth's stamps put on the log's origin (as read_with's rel_to_t0) in its spill; the
        scan's skeleton Log."""
        tr = self.scan.truth
        if tr is not None:
            o, _rel = shifted["truth"]
            off = (o - t0_ns) / 1e9
            B = 1 << 16
            for a in range(0, tr.n, B):
                blk = tr.read(a, min(tr.n, a + B))
                blk[:, 0] = blk[:, 0] + off
                tr.f.seek(a * tr.ncol * 8)
                tr.f.write(blk.data)
        z3 = np.zeros((0, 3))
        incr = self.scan.incr
        imu = Imu(t=np.zeros(0), gyro=z3, accel=z3, sampling=self.sampling, **(dict(dtheta=z3, dv=z3) if incr else {}))
        self.scan.skel = Log(imu=imu, gps=gps, mag=mag, truth=None, t0_ns=int(t0_ns), time_base=cb, meta=rd.meta,
                             odometer=odo, path=str(self.path))
        return self.scan.skel


def _specs(tbl, s, mp):
    """(quantity, [field indexes]) of a stream's columns and time columns, as mapped._read_columns."""
    specs = [(q, [tbl.index(r, mp, f"{s.key}.columns.{q}") for r in refs]) for q, refs in s.cols.items()]
    return specs + [(q, [tbl.index(ref, mp, f"{s.key}.time.{q}")]) for q, ref in _time_cols(s).items()]


def _time_cols(s) -> dict:
    return {"column": s.time["column"], **{k: s.time[k] for k in ("week", "cycle") if k in s.time}}


def _last_row(path, start: int, stop, sep: str) -> np.ndarray:
    """The numbers of the last non-blank line of the bytes [start, stop) of a file (stop None: its
    end), parsed as numeric_blocks parses it (the same floats): the last data line of a plain file."""
    from .io import text_common as tc

    try:
        import pyarrow as pa
        import pyarrow.csv as pacsv

        with open(path, "rb") as f:
            end = f.seek(0, 2) if stop is None else stop
            a = max(start, end - _EDGE_BYTES)
            f.seek(a)
            raw = f.read(end - a)
    except (ImportError, OSError) as e:
        raise NotStreamable(str(e)) from None
    body = raw.rstrip(b" \t\r\n")
    k = body.rfind(b"\n")
    if k < 0 and a > start:
        raise NotStreamable("the last line is longer than the bytes read")
    line = body[k + 1:]
    if not line:
        raise NotStreamable("no data line")
    if sep == "\t" and raw[k + 1:k + 2] == b"\t":
        raise NotStreamable("a leading tab")
    got, _raw = tc._plain_numbers(pa, pacsv, line + b"\n", sep)
    if got is None or len(got) != 1:
        raise NotStreamable("the last line is not plain numbers")
    return got[0]


def _line_end(head, k: int) -> int:
    """The byte just after physical line ``k`` (1-based) of the head (head: (number, text, end byte))."""
    if k < 1:
        return 0
    if k > len(head):
        raise NotStreamable("the header is past the bytes read")
    return head[k - 1][2]


def _mapped_edges(path, skip_rows: int, skip_footer: int):
    """(data start byte: after skip_rows lines, footer start byte or None, the head's lines as
    (number, text, end byte) for mapped._Table: the first _EDGE_BYTES of the file split as
    str.splitlines splits the whole read's text (LF or CRLF only: else NotStreamable))."""
    try:
        with open(path, "rb") as f:
            raw = f.read(_EDGE_BYTES)
            size = f.seek(0, 2)
            tail = b""
            if skip_footer:
                f.seek(max(0, size - _EDGE_BYTES))
                tail = f.read()
    except OSError as e:
        raise NotStreamable(str(e)) from None
    if b"\x00" in raw[:4096]:
        raise NotStreamable("binary data")
    for part in (raw, tail):
        if any(b in part for b in _ODD_BREAKS) or part.replace(b"\r\n", b"").find(b"\r") >= 0:
            raise NotStreamable("line breaks other than LF and CRLF")
    whole = len(raw) == size
    segs = raw.split(b"\n")
    ends, pos = [], 0
    for seg in segs:
        pos += len(seg) + 1
        ends.append(pos)
    if whole:
        if raw.endswith(b"\n") or not raw:
            segs, ends = segs[:-1], ends[:-1]
    else:
        segs, ends = segs[:-1], ends[:-1]                  # the last one may be cut
    head = []
    for k, (seg, end) in enumerate(zip(segs, ends)):
        txt = seg.decode("utf-8-sig" if k == 0 else "utf-8", errors="replace")
        head.append((k + 1, txt.removesuffix("\r"), min(end, size)))
    start = _line_end(head, skip_rows) if skip_rows else 0
    if start == 0 and raw.startswith(b"\xef\xbb\xbf"):
        start = 3
    stop = None
    if skip_footer:
        base = size - len(tail)
        nl = (base + np.flatnonzero(np.frombuffer(tail, np.uint8) == 10)).tolist()
        k = skip_footer + (1 if tail.endswith(b"\n") else 0)
        if len(nl) >= k:
            stop = nl[-k] + 1
        elif base == 0:
            stop = 0                                        # every line is footer
        else:
            raise NotStreamable("the footer is longer than the bytes read")
    return start, stop, head
