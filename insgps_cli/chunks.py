"""Chunks of the canonical log: what the streaming replay (insgps_cli.pipeline) hands from the reader
to the estimators, one time slice at a time.

A :class:`LogChunk` holds the IMU samples of one slice of the log and the aiding samples (GPS fixes,
magnetometer) stamped inside it, as views of the reader's arrays; the truth of the slice travels
beside it to the statistics only (an estimator never sees it). :class:`LogInfo` is what an
estimator may know of the whole log before its first chunk (the IMU's nominal step, its sampling,
the metadata). An estimator run (``estimators.base.Run``) takes the chunks in order and returns the
epochs it could finish with each; its state is carried from one chunk to the next, so its memory
is that of one chunk.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterator

import numpy as np

from .log import Gps, Imu, Log, Mag, Truth

#: IMU samples per chunk (at 200 Hz: 328 s); a multiple of the statistics kernels' block
CHUNK_ROWS = 1 << 16

#: a GPS fix stamped up to this much after an IMU epoch is used at that epoch (the EKF's rule)
FIX_TOLERANCE = 1e-6


@dataclass(frozen=True)
class LogInfo:
    """What is known of the whole log before its first chunk."""

    name: str
    meta: dict[str, Any]
    sampling: str                 # the IMU's ("average" | "instantaneous")
    dt_nominal: float             # median IMU step [s]
    n_imu: int
    t_first: float
    t_last: float
    has_gps: bool
    has_mag: bool
    has_truth: bool
    t0_ns: int = 0
    time_base: str = "relative"


@dataclass(frozen=True)
class LogChunk:
    """One slice of the log: IMU samples [start, start + len(imu)) of the log, the fixes and
    magnetometer samples stamped after the previous chunk's last IMU epoch (+ FIX_TOLERANCE for
    fixes) up to this one's, and whether it is the last."""

    index: int
    start: int
    imu: Imu
    gps: Gps | None
    mag: Mag | None
    last: bool
    meta: dict = field(default_factory=dict)


def log_info(log: Log) -> LogInfo:
    t = log.imu.t
    return LogInfo(name=log.name, meta=log.meta, sampling=log.imu.sampling, dt_nominal=log.imu.dt_nominal,
                   n_imu=len(t), t_first=float(t[0]), t_last=float(t[-1]),
                   has_gps=log.gps is not None and len(log.gps.t) > 0,
                   has_mag=log.mag is not None and len(log.mag.t) > 0,
                   has_truth=log.truth is not None and len(log.truth.t) > 0, t0_ns=log.t0_ns,
                   time_base=log.time_base)


def _sl(obj, a, b):
    """dataclasses.replace of a Gps / Mag / Truth / Imu with every per-sample array cut to [a, b)."""
    import dataclasses

    n = len(obj.t)
    kw = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, np.ndarray) and v.ndim >= 1 and len(v) == n:
            kw[f.name] = v[a:b]
    return dataclasses.replace(obj, **kw)


def iter_chunks(log: Log, rows: int = CHUNK_ROWS) -> Iterator[tuple[LogChunk, Truth | None]]:
    """(chunk, its truth) over an in-memory log, as views (no copies). The truth of a chunk is the
    truth samples from the last one at or before the chunk's first IMU epoch to the first one at or
    after its last (so that a truth at other epochs is interpolated inside the chunk as in the whole)."""
    imu, mag, truth = log.imu, log.mag, log.truth
    return cut_chunks(imu.t, rows, log.gps, None if mag is None else mag.t, None if truth is None else truth.t,
                      imu_rows=lambda a, b: _sl(imu, a, b), mag_rows=lambda a, b: _sl(mag, a, b),
                      truth_rows=lambda a, b: _sl(truth, a, b),
                      mag_upto=lambda t, start: int(np.searchsorted(mag.t, t, "right")))


def cut_chunks(t, rows, gps, mag_t, truth_t, imu_rows, mag_rows, truth_rows, mag_upto):
    """The rule every source cuts its chunks by (iter_chunks: views of a log in memory;
    source.McapSource: rows read back): (chunk, its truth) of ``rows`` IMU samples of the stamps
    ``t``, the fixes of ``gps`` stamped up to the chunk's last epoch + FIX_TOLERANCE, the magnetometer
    samples (stamps ``mag_t``, None: none) up to it (``mag_upto(t, start)``: how many are <= t), the
    truth samples (stamps ``truth_t``) around it; ``imu_rows(a, b)``, ``mag_rows``, ``truth_rows``: the
    samples [a, b) of each."""
    n = len(t)
    g_prev = m_prev = 0
    for i, a in enumerate(range(0, n, rows)):
        b = min(n, a + rows)
        last = b == n
        t_end = float(t[b - 1])
        gc = mc = None
        if gps is not None:
            g1 = len(gps.t) if last else int(np.searchsorted(gps.t, t_end + FIX_TOLERANCE, "right"))
            gc = _sl(gps, g_prev, g1)
            g_prev = g1
        if mag_t is not None:
            m1 = len(mag_t) if last else mag_upto(t_end, m_prev)
            mc = mag_rows(m_prev, m1)
            m_prev = m1
        tc = None
        if truth_t is not None:
            r0 = max(0, int(np.searchsorted(truth_t, float(t[a]), "right")) - 1)
            r1 = min(len(truth_t), int(np.searchsorted(truth_t, t_end, "left")) + 1)
            tc = truth_rows(r0, r1)
        yield LogChunk(index=i, start=a, imu=imu_rows(a, b), gps=gc, mag=mc, last=last), tc


def increments(imu: Imu, prev: tuple | None, dt_nominal: float):
    """(dtheta, dv) per interval of one chunk's IMU samples, the same numbers as
    :meth:`Imu.increments` of the whole log: ``prev`` = (t, gyro, accel) of the sample before the
    chunk (None for the first chunk, whose first interval has the nominal step)."""
    if imu.dtheta is not None and imu.dv is not None:
        return imu.dtheta, imu.dv
    t0 = imu.t[0] - dt_nominal if prev is None else prev[0]
    dt = np.diff(imu.t, prepend=t0)[:, None]
    if imu.sampling == "average":
        return imu.gyro * dt, imu.accel * dt
    g0 = imu.gyro[:1] if prev is None else np.asarray(prev[1], float).reshape(1, 3)
    a0 = imu.accel[:1] if prev is None else np.asarray(prev[2], float).reshape(1, 3)
    g = np.vstack([g0, imu.gyro])
    a = np.vstack([a0, imu.accel])
    return 0.5 * (g[1:] + g[:-1]) * dt, 0.5 * (a[1:] + a[:-1]) * dt


def concat(parts, cls=None):
    """One dataclass (Result, ErrorSeries...) of the parts' arrays end to end: a field that is an array
    in some parts is their arrays' concatenation (a dict of arrays likewise, key by key); any other
    field is the first part's."""
    import dataclasses

    parts = [p for p in parts if p is not None]
    if not parts:
        return None
    if len(parts) == 1:
        return parts[0]
    kw = {}
    for f in dataclasses.fields(parts[0]):
        vals = [getattr(p, f.name) for p in parts]
        arrs = [v for v in vals if isinstance(v, np.ndarray)]
        dicts = [v for v in vals if isinstance(v, dict) and v and all(isinstance(x, np.ndarray) for x in v.values())]
        if arrs:
            kw[f.name] = np.concatenate(arrs)
        elif dicts:
            kw[f.name] = {k: np.concatenate([d[k] for d in dicts if k in d]) for k in dicts[0]}
        else:
            kw[f.name] = next((v for v in vals if v is not None), None)
    return dataclasses.replace(parts[0], **kw)
