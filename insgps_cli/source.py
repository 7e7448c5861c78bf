"""Where the replay gets its log from: a :class:`LogSource` (issue 22).

A source gives the pipeline what it needs of the log without holding all of it: the metadata, the
IMU stamps (``imu_t``: an ndarray, or for a streamed log :class:`insgps_cli.stamps.Stamps`, read
back from a temporary file with a small index: len, items, slices, searchsorted, the median step,
the gaps; the display strides, the IMU gaps, the pieces of a restarted run), the GPS fixes, magnetometer and odometer whole (small next to the IMU), the first seconds of the
log (:meth:`LogSource.head`: the initial state), the exact RMS specific force and rate (the
physical tuning), and :meth:`LogSource.chunks`, the log as :class:`insgps_cli.chunks.LogChunk`
slices, callable again (outage passes), and rows by index range (:meth:`LogSource.imu_rows`,
:meth:`LogSource.mag_range`: a run restarted after IMU gaps). :meth:`LogSource.whole` materialises
the Log for what still needs all of it (``--aiding``, the smoother restarted after IMU gaps): O(log).

* :class:`MemorySource`: a Log read whole (every reader; CSV, KF-GINS text, rosbag2, ..., and the
  MCAP files the streamed read does not take); chunks are views (``chunks.iter_chunks``).
* :class:`McapSource`: an MCAP file read in one streamed pass (``io.mcap.stream``): each IMU and
  truth block converted, checked (``validate.Checker``) and written to a temporary file (rows of
  float64, read back per chunk with plain file reads); the rest assembled whole. Its chunks hold
  the numbers of ``iter_chunks(read_log + check_log)``, bit for bit (tests/test_source.py).

:func:`open_source` chooses: the streamed MCAP read when the file is the plain case, else the
whole read (``read_log`` + ``validate.check_log``) as before, with the same warnings and errors.
"""

from __future__ import annotations

import copy
import dataclasses
import os
import tempfile
from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np

from .chunks import LogChunk, LogInfo, _sl, iter_chunks, log_info
from .log import Imu, Log, Truth
from .stamps import StampsWriter, median_step, same_from

#: seconds of log at the start that :meth:`LogSource.head` holds (the initial state looks there)
HEAD_S = 900.0


@dataclass(frozen=True)
class HeadImu(Imu):
    """The first samples of an IMU record with the nominal step of the whole record (so that the
    increments of its first row are those of the whole record)."""

    dt_whole: float = float("nan")

    @property
    def dt_nominal(self) -> float:
        return self.dt_whole


class LogSource:
    """The log the replay runs on (see the module docstring). Attributes: ``name`` (what messages
    call it), ``meta``, ``t0_ns``, ``time_base``, ``gps``, ``mag``, ``odometer``, ``imu_t`` (the IMU
    stamps), ``truth_t`` (the truth stamps, None without truth), ``info`` (chunks.LogInfo),
    ``truth_sensor_errors`` (attached to every truth chunk)."""

    name: str
    meta: dict
    t0_ns: int
    time_base: str
    gps = mag = odometer = None
    imu_t: np.ndarray
    truth_t: np.ndarray | None = None
    sampling: str
    dt_nominal: float
    truth_sensor_errors: dict | None = None
    streamed = False

    def with_(self, **kw) -> "LogSource":
        """A copy with some attributes replaced (gps, meta: the outage passes); the data are shared."""
        s = copy.copy(self)
        for k, v in kw.items():
            setattr(s, k, v)
        return s

    @property
    def info(self) -> LogInfo:
        t = self.imu_t
        return LogInfo(name=self.name, meta=self.meta, sampling=self.sampling, dt_nominal=self.dt_nominal,
                       n_imu=len(t), t_first=float(t[0]), t_last=float(t[-1]),
                       has_gps=self.gps is not None and len(self.gps.t) > 0,
                       has_mag=self.mag is not None and len(self.mag.t) > 0,
                       has_truth=self.truth_t is not None and len(self.truth_t) > 0, t0_ns=self.t0_ns,
                       time_base=self.time_base)

    @property
    def has_truth(self) -> bool:
        return self.truth_t is not None

    def chunks(self, rows: int | None = None) -> Iterator[tuple[LogChunk, Truth | None]]:
        """(chunk, its truth) of ``rows`` IMU samples (default chunks.CHUNK_ROWS), as
        chunks.iter_chunks cuts the whole log."""
        raise NotImplementedError

    def whole(self) -> Log:
        raise NotImplementedError

    def imu_rows(self, a: int, b: int, cls=Imu, **kw) -> Imu:
        """The IMU samples [a, b) (``cls``: Imu, or HeadImu with ``dt_whole``)."""
        raise NotImplementedError

    def mag_count(self, t: float) -> int:
        """The number of magnetometer samples stamped <= t."""
        return int(np.searchsorted(self.mag.t, t, "right"))

    def mag_range(self, a: int, b: int):
        """The magnetometer samples [a, b) as the source holds them (slices of a streamed log's read
        back when asked)."""
        return _sl(self.mag, a, b)

    def head(self, seconds: float = HEAD_S) -> Log:
        raise NotImplementedError

    def truth_first(self) -> tuple[float, float, float] | None:
        """(lat, lon, h) of the first truth sample (the recording's display origin)."""
        raise NotImplementedError

    @property
    def truth_biases(self) -> bool:
        """The truth has the injected accelerometer or gyro biases."""
        raise NotImplementedError

    def whole_truth(self) -> Truth | None:
        """The whole truth (O(log) for a streamed log; what an estimator run over the whole log is
        compared with)."""
        raise NotImplementedError

    def imu_rms(self) -> tuple[float, float]:
        """(RMS |f| [m/s^2], RMS |omega| [rad/s]) over the IMU record: the numbers of
        ``sqrt(mean(sum(x ** 2, axis=1)))`` over the whole arrays (the physical tuning's)."""
        raise NotImplementedError

    def close(self) -> None:
        pass


class MemorySource(LogSource):
    """A Log held whole (the readers that do not stream)."""

    def __init__(self, log: Log):
        self.log = log
        self.name, self.meta, self.t0_ns, self.time_base = log.name, log.meta, log.t0_ns, log.time_base
        self.gps, self.mag, self.odometer = log.gps, log.mag, log.odometer
        self.imu_t = log.imu.t
        self.truth_t = None if log.truth is None else log.truth.t
        self.sampling = log.imu.sampling
        self._dt = None

    @property
    def dt_nominal(self) -> float:          # computed once, when asked
        if self._dt is None:
            self._dt = self.log.imu.dt_nominal
        return self._dt

    @property
    def info(self) -> LogInfo:
        return log_info(self.whole())

    def whole(self) -> Log:
        log = self.log.with_(gps=self.gps, meta=self.meta, mag=self.mag, odometer=self.odometer)
        se = self.truth_sensor_errors
        if se is not None and log.truth is not None and log.truth.sensor_errors is None:
            log = log.with_(truth=dataclasses.replace(log.truth, sensor_errors=se))
        return log

    def chunks(self, rows: int | None = None):
        from . import chunks

        return iter_chunks(self.whole(), rows or chunks.CHUNK_ROWS)

    def imu_rows(self, a, b, cls=Imu, **kw):
        imu = _sl(self.log.imu, a, b)
        if cls is Imu:
            return imu
        return cls(**{f.name: getattr(imu, f.name) for f in dataclasses.fields(Imu)}, **kw)

    def head(self, seconds: float = HEAD_S) -> Log:
        return self.whole()

    @property
    def truth_biases(self) -> bool:
        tr = self.log.truth
        return tr is not None and (tr.bias_accel is not None or tr.bias_gyro is not None)

    def whole_truth(self):
        return self.whole().truth

    def truth_first(self):
        tr = self.log.truth
        if tr is None or not len(tr.t):
            return None
        return float(tr.lat[0]), float(tr.lon[0]), float(tr.h[0])

    def imu_rms(self):
        imu = self.log.imu
        return (float(np.sqrt(np.mean(np.sum(imu.accel ** 2, axis=1)))),
                float(np.sqrt(np.mean(np.sum(imu.gyro ** 2, axis=1)))))


class _Spill:
    """Rows of ``ncol`` float64 appended to an anonymous temporary file and read back by row range
    with plain file reads (sequential binary; the file is deleted when closed)."""

    def __init__(self, ncol: int):
        self.ncol, self.n = ncol, 0
        self.f = tempfile.TemporaryFile(prefix="insgps-spill-")

    def append(self, *cols) -> None:
        m = len(cols[0])
        if not m:
            return
        a = np.empty((m, self.ncol))
        j = 0
        for c in cols:
            c = np.asarray(c, float).reshape(m, -1)
            a[:, j:j + c.shape[1]] = c
            j += c.shape[1]
        self.f.seek(self.n * self.ncol * 8)
        self.f.write(a.data)
        self.n += m

    def read(self, a: int, b: int) -> np.ndarray:
        out = np.empty((max(b - a, 0), self.ncol))
        if b > a:
            self.f.seek(a * self.ncol * 8)
            if self.f.readinto(out.data) != out.nbytes:
                raise OSError("the spilled log is shorter than written")
        return out

    def patch(self, rows, cols, vals) -> None:
        """Single values overwritten in place (row, column, value): the IMU's repaired spikes."""
        for r, c, v in sorted(zip(np.asarray(rows).tolist(), np.asarray(cols).tolist(), np.asarray(vals, float).tolist())):
            self.f.seek((int(r) * self.ncol + int(c)) * 8)
            self.f.write(np.float64(v).tobytes())

    def close(self) -> None:
        self.f.close()


#: the first column of each IMU signal in an IMU spill (t, gyro, accel[, dtheta, dv])
_IMU_COL = {"gyro": 1, "accel": 4, "dtheta": 7, "dv": 10}


def _patch_imu(spill: "_Spill", repairs) -> None:
    """The Checker's repaired IMU values (validate.Checker.imu_repairs) written into the kept rows' spill."""
    rows, names, axes, vals = repairs
    if len(rows):
        spill.patch(rows, [_IMU_COL[k] + int(a) for k, a in zip(names, axes)], vals)


class _SpilledRows:
    """Columns [j0, j1) of the rows of a spill, read back when sliced (``x[a:b]`` -> ndarray; j1 None:
    the column j0 alone, 1-D): what a streamed log holds in place of the magnetometer's stamps and field
    (the observer checks the field in blocks; every other user gets the rows of its chunk)."""

    def __init__(self, spill: _Spill, n: int, j0: int = 0, j1: int | None = None, lo: int = 0):
        self.spill, self.n, self.j0, self.j1, self.lo = spill, n, j0, j1, lo     # rows [lo, lo + n) of the spill
        self.shape = (n,) if j1 is None else (n, j1 - j0)
        self.ndim = len(self.shape)

    def __len__(self):
        return self.n

    def __getitem__(self, key):
        if not isinstance(key, slice):
            raise TypeError("the rows of a streamed log's stream are read by slices (source.whole() for more)")
        a, b, step = key.indices(self.n)
        if step != 1:
            raise TypeError("the rows of a streamed log's stream are read by contiguous slices")
        return _col(self.spill.read(self.lo + a, self.lo + max(a, b)), self.j0, self.j1)

    def count_upto(self, t: float, start: int = 0) -> int:
        """(1-D stamps) the number of values <= t (they increase), reading forward from ``start``."""
        k = start
        while k < self.n:
            v = self[k:min(self.n, k + 65536)]
            m = int(np.searchsorted(v, t, "right"))
            k += m
            if m < len(v):
                break
        return k


def _col(block, a, b=None):
    return np.ascontiguousarray(block[:, a] if b is None else block[:, a:b])


class McapSource(LogSource):
    """An MCAP file read in one streamed pass (see the module docstring). Build it with
    :meth:`open`; raises io.mcap.stream.NotStreamable when the file is not the plain case."""

    streamed = True

    @classmethod
    def open(cls, path, read_kwargs: dict, accept=()) -> tuple["McapSource", list[str]]:
        """(the source, the warning lines of read_log + check_log). Raises ValidationError as
        check_log would, NotStreamable when the whole read must be used instead."""
        from .io.mcap.stream import NotStreamable, stream_mcap
        from .validate import Checker, ValidationError, _labels, reader_warnings

        self = cls()
        self._imu = self._truth = self._stamps = self._tstamps = None
        raw: dict = {"imu": _Spill(7), "truth": None, "tbias": None}
        # the stamps kept: written to temporary files with a small index (insgps_cli.stamps; 8 B a
        # sample in memory was 23 MB at 4 h)
        st: dict = {"t": None, "tt": None}

        def on_imu(block):          # the scan's blocks, raw (checked once the GPS is known: _check)
            if block.dtheta is not None or block.dv is not None:
                raise NotStreamable("increments")
            raw["imu"].append(block.t, block.gyro, block.accel)

        def on_truth(block):
            biases = block.bias_accel is not None, block.bias_gyro is not None
            if raw["truth"] is None:
                raw["tbias"], raw["truth"] = biases, _Spill(11 + 3 * sum(biases))
            elif biases != raw["tbias"]:
                raise NotStreamable("truth biases in some blocks only")
            raw["truth"].append(block.t, block.lat, block.lon, block.h, block.vel, block.quat,
                                *[x for x in (block.bias_accel, block.bias_gyro) if x is not None])

        topics_used: dict = {}
        try:
            opts = dict(read_kwargs)
            skel = stream_mcap(path, on_imu, on_truth, imu_frame=opts.pop("imu_frame", None),
                               topics=opts.pop("topics", None), time=opts.pop("time", None), labels_out=topics_used)
            if opts:
                raise NotStreamable(f"options {sorted(opts)}")
            mine = _labels(Log(imu=None, meta={"streams": [{"role": r, "source": t} for r, t in topics_used.items()]}))
            if mine != _labels(skel):
                raise NotStreamable("labels")
            self._tbias = raw["tbias"]
            checker = Checker(str(path), labels=dict(topics_used), accept=accept, meta={})
            self._check(checker, raw, st, skel)
            rep = checker.finish(skel.gps, skel.mag, skel.odometer)
            if rep.errors:
                raise ValidationError(str(path), rep.errors[0])
            _patch_imu(self._imu, checker.imu_repairs())
            if getattr(checker, "truth_dropped", False) and self._truth is not None:
                self._truth.close()
                self._truth = None
        except BaseException:
            self.close()
            raise
        finally:
            for sp in (raw["imu"], raw["truth"]):
                if sp is not None:
                    sp.close()
        self.name, self.meta, self.t0_ns, self.time_base = str(path), skel.meta, skel.t0_ns, skel.time_base
        self.gps, self.mag, self.odometer = rep.log.gps, rep.log.mag, rep.log.odometer
        self.facts = rep.facts             # the validation's facts (validate.Validation.facts)
        self.sampling = skel.imu.sampling
        self._set_stamps(st["t"].done(), st["tt"].done() if self._truth is not None and st["tt"].n else None)
        mag = self.mag
        if mag is not None and len(mag.t) and isinstance(mag.field, np.ndarray):
            # checked whole (validate wants it so); from here on it is read back per chunk (32 B a sample:
            # 100 Hz in our logs, 46 MB over 4 h)
            n = len(mag.t)
            self._mag = _Spill(4)
            for a in range(0, n, self.CHECK_ROWS):    # in blocks: one (n, 4) copy was 46 MB at 4 h, the read's peak
                self._mag.append(mag.t[a:a + self.CHECK_ROWS], mag.field[a:a + self.CHECK_ROWS])
            self.mag = dataclasses.replace(mag, t=_SpilledRows(self._mag, n, 0), field=_SpilledRows(self._mag, n, 1, 4))
        return self, reader_warnings(skel) + [f.message for f in rep.warnings]

    #: IMU rows per block fed to the Checker
    CHECK_ROWS = 1 << 16

    def _set_stamps(self, imu_t, truth_t) -> None:
        """The IMU and truth stamps (stamps.Stamps) and the nominal step; a truth on the IMU's epochs
        becomes a view of the IMU stamps (one file: the truth's own is closed)."""
        self.imu_t, self.truth_t = imu_t, truth_t
        if truth_t is not None:
            k = int(imu_t.searchsorted(truth_t[0]))
            if same_from(truth_t, imu_t.view(0, k + len(truth_t)), k):
                self.truth_t = imu_t.view(k, k + len(truth_t))     # the truth on the IMU's epochs: one file
                self._tstamps.close()
                self._tstamps = None
        self.dt_nominal = median_step(imu_t)

    def _check(self, checker, raw, st, skel) -> None:
        """Feed the raw IMU and truth rows spilled by the scan to ``checker`` (the GPS first: the turn
        and truth checks look the IMU sums and the truth up at its stamps), in step (after each block
        of IMU rows the truth rows up to its last stamp); the kept rows to the source's spills."""
        from .io.mcap.stream import NotStreamable

        if hasattr(checker, "gps") and skel.gps is not None and len(skel.gps.t):
            checker.gps(skel.gps)
        imu_raw, tr_raw = raw["imu"], raw["truth"]
        # the kept rows are the raw rows while the checker keeps every row of each block as it is (the
        # plain case): the raw spill is then the source's, written once; at the first block it changes,
        # the rows before it are copied to a spill of the kept rows, which goes on from there
        self._imu, self._truth = imu_raw, tr_raw
        raw["imu"] = raw["truth"] = None          # the source's now (closed by self.close())
        own = set()

        def put(key, a, inp, kept, fields, cols):
            """Rows [a, a + len(inp.t)) of a raw spill checked: ``kept`` what the checker kept of them."""
            if key not in own and not (kept is not None and all(getattr(kept, f) is getattr(inp, f) for f in fields)):
                own.add(key)
                raw_sp = getattr(self, key)
                sp = _Spill(raw_sp.ncol)
                for b in range(0, a, self.CHECK_ROWS):
                    sp.append(raw_sp.read(b, min(a, b + self.CHECK_ROWS)))
                setattr(self, key, sp)
                raw[key[1:]] = raw_sp                 # closed in open's finally
            if key in own and kept is not None and len(kept.t):
                getattr(self, key).append(*cols(kept))

        self._stamps = _Spill(1)
        st["t"] = StampsWriter(self._stamps)
        if tr_raw is not None:
            self._tstamps = _Spill(1)
            st["tt"] = StampsWriter(self._tstamps)

        def keep(key, t):
            st[key].append(t)

        def truth_until(j, t_end):
            """Feed the truth rows from j up to t_end (None: all); returns the next row."""
            while tr_raw is not None and j < tr_raw.n:
                blk = tr_raw.read(j, min(tr_raw.n, j + self.CHECK_ROWS))
                m = len(blk) if t_end is None else int(np.searchsorted(blk[:, 0], t_end, "right"))
                if m == 0:
                    break
                inp = self._truth_block(blk[:m])
                kept = checker.truth(inp)
                put("_truth", j, inp, kept, ("t", "lat", "lon", "h", "vel", "quat", "bias_accel", "bias_gyro"),
                    lambda k: (k.t, k.lat, k.lon, k.h, k.vel, k.quat,
                               *[x for x in (k.bias_accel, k.bias_gyro) if x is not None]))
                if kept is not None and len(kept.t):
                    keep("tt", kept.t)
                j += m
                if m < len(blk):
                    break
            return j

        j = 0
        for a in range(0, imu_raw.n, self.CHECK_ROWS):
            blk = imu_raw.read(a, min(imu_raw.n, a + self.CHECK_ROWS))
            inp = Imu(t=_col(blk, 0), gyro=_col(blk, 1, 4), accel=_col(blk, 4, 7), sampling=skel.imu.sampling)
            kept = checker.imu(inp)
            put("_imu", a, inp, kept, ("t", "gyro", "accel"), lambda k: (k.t, k.gyro, k.accel))
            if kept is not None and len(kept.t):
                keep("t", kept.t)
            j = truth_until(j, float(blk[-1, 0]))
        truth_until(j, None)
        if checker.unsorted:
            raise NotStreamable("the checker found stamps going backwards")

    def _truth_block(self, blk) -> Truth:
        """A Truth of spilled rows (t, lat, lon, h, vel, quat, [bias_accel], [bias_gyro])."""
        ba, bg = self._tbias
        bias, j = {}, 11
        for k, has in (("bias_accel", ba), ("bias_gyro", bg)):
            if has:
                bias[k] = _col(blk, j, j + 3)
                j += 3
        return Truth(t=_col(blk, 0), lat=_col(blk, 1), lon=_col(blk, 2), h=_col(blk, 3), vel=_col(blk, 4, 7),
                     quat=_col(blk, 7, 11), **bias)

    # ---- reading back
    def _mag_rows(self, a, b):

        """The magnetometer samples [a, b) (a Mag of arrays)."""
        mag = self.mag
        if isinstance(mag.field, _SpilledRows):
            blk = self._mag.read(a, b)
            return dataclasses.replace(mag, t=_col(blk, 0), field=_col(blk, 1, 4))
        return _sl(mag, a, b)

    def _mag_upto(self, t: float, start: int = 0) -> int:
        """The number of magnetometer samples stamped <= t (searchsorted 'right')."""
        mt = self.mag.t
        if isinstance(mt, _SpilledRows):
            return mt.count_upto(t, start)
        return int(np.searchsorted(mt, t, "right"))

    def mag_count(self, t: float) -> int:
        return self._mag_upto(t)

    def mag_range(self, a, b):
        mag = self.mag
        if isinstance(mag.field, _SpilledRows):
            m = max(b - a, 0)
            return dataclasses.replace(mag, t=_SpilledRows(self._mag, m, 0, lo=a), field=_SpilledRows(self._mag, m, 1, 4, lo=a))
        return _sl(mag, a, b)

    def imu_rows(self, a, b, cls=Imu, **kw) -> Imu:
        blk = self._imu.read(a, b)
        return cls(t=_col(blk, 0), gyro=_col(blk, 1, 4), accel=_col(blk, 4, 7), sampling=self.sampling, **kw)

    def truth_rows(self, a, b) -> Truth:
        """The truth samples [a, b) (read back from the truth's temporary file)."""
        tr = self._truth_block(self._truth.read(a, b))
        return dataclasses.replace(tr, sensor_errors=self.truth_sensor_errors)

    def chunks(self, rows: int | None = None):
        from . import chunks

        return chunks.cut_chunks(self.imu_t, rows or chunks.CHUNK_ROWS, self.gps,
                                 None if self.mag is None else self.mag.t, self.truth_t, imu_rows=self.imu_rows,
                                 mag_rows=self._mag_rows, truth_rows=self.truth_rows, mag_upto=self._mag_upto)

    def whole(self) -> Log:
        """The whole Log (O(log)), as read_log + check_log give it."""
        n = len(self.imu_t)
        truth = None if self.truth_t is None else self.truth_rows(0, len(self.truth_t))
        mag = None if self.mag is None else self._mag_rows(0, len(self.mag.t))
        return Log(imu=self.imu_rows(0, n), gps=self.gps, mag=mag, truth=truth, t0_ns=self.t0_ns,
                   time_base=self.time_base, meta=self.meta, path=self.name, odometer=self.odometer)

    def head(self, seconds: float = HEAD_S) -> Log:
        """The Log of the first ``seconds`` of IMU samples (their increments those of the whole record)
        and of the truth up to then (at least its first sample); GPS, magnetometer, odometer whole."""
        t = self.imu_t
        k = int(np.searchsorted(t, float(t[0]) + seconds, "right"))
        truth = None
        if self.truth_t is not None:
            tt = self.truth_t
            kt = max(int(np.searchsorted(tt, float(t[min(k, len(t)) - 1]) + 1.0, "right")), 1)
            truth = self.truth_rows(0, min(kt, len(tt)))
        mag = None
        if self.mag is not None:
            mag = self._mag_rows(0, self._mag_upto(float(t[min(k, len(t)) - 1]) + 1.0))
        return Log(imu=self.imu_rows(0, k, HeadImu, dt_whole=self.dt_nominal), gps=self.gps, mag=mag,
                   truth=truth, t0_ns=self.t0_ns, time_base=self.time_base, meta=self.meta, path=self.name,
                   odometer=self.odometer)

    def head_covers(self, log: Log, t: float) -> bool:
        """True when ``log`` (a :meth:`head`) holds every IMU sample, or those up to ``t`` + 2 s."""
        return len(log.imu.t) == len(self.imu_t) or t + 2.0 < float(log.imu.t[-1])

    @property
    def truth_biases(self) -> bool:
        return self.truth_t is not None and any(self._tbias)

    def whole_truth(self):
        if self.truth_t is None:
            return None
        if getattr(self, "_all_truth", None) is None:
            self._all_truth = self.truth_rows(0, len(self.truth_t))
        tr = self._all_truth
        if tr.sensor_errors is not self.truth_sensor_errors:
            tr = dataclasses.replace(tr, sensor_errors=self.truth_sensor_errors)
        return tr

    def truth_first(self):
        if self.truth_t is None or not len(self.truth_t):
            return None
        r = self.truth_rows(0, 1)
        return float(r.lat[0]), float(r.lon[0]), float(r.h[0])

    def imu_rms(self):
        n = len(self.imu_t)
        blk = {}

        def values(a, b, j):
            key = (a, b)
            if key not in blk:
                blk.clear()
                x = self._imu.read(a, b)
                blk[key] = (np.sum(_col(x, 4, 7) ** 2, axis=1), np.sum(_col(x, 1, 4) ** 2, axis=1))
            return blk[key][j]

        f = pairwise_sum(lambda a, b: values(a, b, 0), n)
        w = pairwise_sum(lambda a, b: values(a, b, 1), n)
        return float(np.sqrt(f / n)), float(np.sqrt(w / n))

    def close(self) -> None:
        for sp in (getattr(self, "_imu", None), getattr(self, "_truth", None), getattr(self, "_mag", None),
                   getattr(self, "_stamps", None), getattr(self, "_tstamps", None)):
            if sp is not None:
                sp.close()


#: the largest node of the pairwise summation read at once (values)
_PAIRWISE_LEAF = 1 << 18


def pairwise_sum(values: Callable[[int, int], np.ndarray], n: int, lo: int = 0) -> np.float64:
    """numpy's ``np.add.reduce`` of a float64 vector of ``n`` values, bit for bit, with the values read
    by ranges (``values(a, b)`` -> the values [a, b)): numpy sums a contiguous vector pairwise,
    splitting a node of m > 128 values at m/2 rounded down to a multiple of 8 (a node of <= 128 is
    summed in 8 interleaved accumulators); every node is the sum numpy gives for that slice alone,
    so nodes of up to _PAIRWISE_LEAF values are summed by numpy itself (checked against numpy in
    tests/test_source.py)."""
    if n <= max(_PAIRWISE_LEAF, 128):      # numpy sums a node of <= 128 values without splitting it
        return np.add.reduce(values(lo, lo + n)) if n else np.float64(0.0)
    n2 = n // 2
    n2 -= n2 % 8
    return pairwise_sum(values, n2, lo) + pairwise_sum(values, n - n2, lo + n2)


def _open_text(*args):
    from .source_text import open_text

    return open_text(*args)


def open_source(path, read_kwargs: dict, warn: Callable[[str], None], accept=()) -> LogSource:
    """The log at ``path`` as a source: streamed when it is an MCAP file of the plain case (see
    io.mcap.stream), else read whole (read_log + check_log). Each warning handed to ``warn``
    (prefixed by the file), as ``pipeline.load_checked_log`` does; the same errors. Set
    INSGPS_READ_WHOLE=1 to read every log whole (the reference path)."""
    from .io import choose_reader

    reader, opts = choose_reader(path, read_kwargs)
    if not os.environ.get("INSGPS_READ_WHOLE") and (src := _open_text(reader.name, path, opts, accept, warn)):
        return src                # a text log streamed (source_text.py), None when it must be read whole
    if reader.name == "mcap" and not os.environ.get("INSGPS_READ_WHOLE"):
        from .io.mcap.stream import NotStreamable

        try:
            src, warnings = McapSource.open(path, opts, accept)
        except NotStreamable:
            pass
        else:
            for w in warnings:
                warn(f"{path}: {w}")
            return src
    from .pipeline import load_checked_log

    return MemorySource(load_checked_log(path, read_kwargs, warn, accept))

