"""Never integrate across a long IMU gap (issue 16 §1): split the run there and restart.

A hole in the IMU record (samples lost by the logger, chunks of a damaged MCAP skipped by the
reader) would otherwise be integrated as one strapdown step of the whole gap: 165 m to 9.7 km
of error after a 30 s hole. :func:`run_segmented` wraps every estimator (EKF closed/open loop,
free INS, the observer): the IMU record is cut at every interval longer than
``[filter] max_imu_gap`` (``cfg.max_imu_gap``, seconds; 0 = never), the first piece runs from the
run's initial state, and every later piece restarts at the first GPS fix at or after its first
IMU sample:

* position from the fix (the antenna, moved to the IMU by the lever arm with the attitude carried);
* velocity from the fix's velocity, else from the displacement to the next fix (sigma 1 m/s), else
  the velocity carried from before the gap (sigma 10 m/s, noted);
* attitude: when the GPS has a velocity and the vehicle moves, as ``--init gps`` makes it on the
  piece (heading from the course, roll and pitch from the specific force against the GPS
  acceleration, its sigmas); else carried from the end of the previous piece with the larger of
  its sigma there and the run's initial sigma;
* bias estimates and their sigmas carried from the end of the previous piece (what the filter had
  learnt about the sensor still holds);
* position and velocity sigma from the fix's covariance, else the configured [gps] sigma.

IMU samples between the end of the gap and that fix have no solution (the rows are absent from
the Result, as the gap itself is); a piece with no fix after it is left out. The pieces' Results
are concatenated, and ``Result.meta["imu_gaps"]`` lists every gap (start, end, length, restart
time, the seconds without a solution), for the summary and the recording; with --aiding,
``Result.meta["aiding"]`` holds every piece's update records, standstill intervals and their summary
(:func:`join_aiding`).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .. import earth, rotation
from ..log import Log
from .base import InitialState, Innovations, Result

#: velocity sigma of a restart whose velocity comes from two fixes / from before the gap [m/s]
SIGMA_VEL_FROM_FIXES = 1.0
SIGMA_VEL_CARRIED = 10.0


def find_gaps(t: np.ndarray, max_gap: float, t_start: float = -math.inf) -> np.ndarray:
    """Indices k with t[k+1] - t[k] > max_gap and t[k+1] > t_start (gaps after the start)."""
    if not max_gap or max_gap <= 0 or len(t) < 2:
        return np.empty(0, dtype=np.int64)
    if hasattr(t, "gaps"):              # a streamed log's stamps (insgps_cli.stamps)
        return t.gaps(max_gap, t_start)
    d = np.diff(t)
    return np.flatnonzero((d > max_gap) & (t[1:] > t_start)).astype(np.int64)


def _slice_rows(obj, mask):
    n = len(obj.t)
    kw = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, np.ndarray) and v.shape[:1] == (n,):
            kw[f.name] = v[mask]
    return dataclasses.replace(obj, **kw)


def _sub_log(log: Log, t_a: float, t_b: float, k_a: int, k_b: int) -> Log:
    """IMU rows k_a..k_b-1; GPS and magnetometer within [t_a, t_b]; the truth kept whole."""
    imu = _slice_rows(log.imu, slice(k_a, k_b))
    gps = log.gps
    if gps is not None and len(gps.t):
        gps = _slice_rows(gps, (gps.t >= t_a - 1e-9) & (gps.t <= t_b + 1e-9))
    mag = log.mag
    if mag is not None and len(mag.t):
        mag = _slice_rows(mag, (mag.t >= t_a - 1e-9) & (mag.t <= t_b + 1e-9))
    odo = getattr(log, "odometer", None)
    if odo is not None and len(odo.t):
        odo = _slice_rows(odo, (odo.t >= t_a - 1e-9) & (odo.t <= t_b + 1e-9))
        return log.with_(imu=imu, gps=gps, mag=mag, odometer=odo)
    return log.with_(imu=imu, gps=gps, mag=mag)


def _restart_state(log: Log, cfg, prev: Result | None, init: InitialState, t_a: float, t_b: float,
                   piece: Log | None = None):
    """The initial state at the first GPS fix in [t_a, t_b], or None (no fix). ``prev``: the
    previous piece's Result (None: nothing solved yet, the run's initial state is carried)."""
    gps = log.gps
    if gps is None or not len(gps.t):
        return None
    ok = (gps.t >= t_a - 1e-9) & (gps.t <= t_b) & np.isfinite(gps.lat) & np.isfinite(gps.lon) & np.isfinite(gps.h)
    idx = np.flatnonzero(ok)
    if not len(idx):
        return None
    j = int(idx[0])
    q = np.asarray(init.quat if prev is None else prev.quat[-1], float)
    ba = np.asarray(prev.bias_accel[-1] if prev is not None and prev.bias_accel is not None else init.bias_accel, float)
    bg = np.asarray(prev.bias_gyro[-1] if prev is not None and prev.bias_gyro is not None else init.bias_gyro, float)
    lat, lon, h = float(gps.lat[j]), float(gps.lon[j]), float(gps.h[j])
    lever = np.asarray(getattr(cfg, "lever_arm", np.zeros(3)), float)
    if np.any(lever):                       # antenna -> IMU with the carried attitude
        d_ned = rotation.quat_to_dcm(q) @ lever
        rm, rn = earth.radii(lat)
        lat -= d_ned[0] / (rm + h)
        lon -= d_ned[1] / ((rn + h) * math.cos(lat))
        h += d_ned[2]
    sigma = np.array(init.sigma, float)
    pc = None if gps.pos_cov is None else np.asarray(gps.pos_cov[j], float)
    sp = np.sqrt(np.diag(pc)) if pc is not None and np.all(np.isfinite(pc)) else np.asarray(cfg.gps_sigma_pos, float)
    sigma[0:3] = sp
    how = "fix velocity"
    vel = None
    if gps.vel is not None and np.all(np.isfinite(gps.vel[j])):
        vel = np.asarray(gps.vel[j], float)
        vc = None if gps.vel_cov is None else np.asarray(gps.vel_cov[j], float)
        sigma[3:6] = np.sqrt(np.diag(vc)) if vc is not None and np.all(np.isfinite(vc)) else \
            np.asarray(cfg.gps_sigma_vel, float)
    elif j + 1 < len(gps.t) and ok[j + 1] and 0 < gps.t[j + 1] - gps.t[j] <= 5.0:
        rm, rn = earth.radii(gps.lat[j])
        dt = float(gps.t[j + 1] - gps.t[j])
        vel = np.array([(gps.lat[j + 1] - gps.lat[j]) * (rm + gps.h[j]) / dt,
                        (gps.lon[j + 1] - gps.lon[j]) * (rn + gps.h[j]) * math.cos(gps.lat[j]) / dt,
                        -(gps.h[j + 1] - gps.h[j]) / dt])
        sigma[3:6] = SIGMA_VEL_FROM_FIXES
        how = "velocity from the next fix"
    else:
        vel = np.asarray(init.vel if prev is None else prev.vel[-1], float)
        sigma[3:6] = SIGMA_VEL_CARRIED
        how = "velocity carried across the gap"
    if prev is not None and prev.sigma is not None and np.all(np.isfinite(prev.sigma[-1])):
        # the filter's own sigma (with [filter] curvature_consider the reported one has the consider term,
        # which is no part of the filter's P: the restarted filter starts from its own)
        last = np.asarray(prev.meta.get("sigma_filter_last", prev.sigma[-1]), float)
        sigma[6:9] = np.maximum(sigma[6:9], last[6:9])
        sigma[9:15] = last[9:15]
    st = InitialState(t=float(gps.t[j]), lat=lat, lon=lon, h=h, vel=vel, quat=q, bias_accel=ba, bias_gyro=bg,
                      sigma=sigma, method="restart",
                      note=f"restart after an IMU gap at the GPS fix of t={float(gps.t[j]):.3f} s ({how}; attitude "
                           "and biases carried)")
    # moving: the attitude from the course (of the GPS velocity, else of the fixes) and the specific
    # force against the GPS acceleration (the --init gps initialisation on the piece), unless that
    # fix is much later
    if callable(piece):                 # SegmentedRun: the piece's first seconds after that fix
        piece = piece(st.t)
    if piece is not None:
        from ..errors import InsgpsError
        from .init import initial_state

        try:
            g = initial_state(piece, cfg, "gps")
        except (InsgpsError, ValueError):
            g = None
        if g is not None and g.t <= st.t + 5.0:
            sg = np.array(g.sigma, float)
            sg[9:15] = sigma[9:15]
            st = dataclasses.replace(g, bias_accel=ba, bias_gyro=bg, sigma=sg, method="restart",
                                     note=f"restart after an IMU gap: {g.note}; biases carried")
    return st


def _restart_cfg(cfg):
    """The configuration of a restarted piece: the observer's configured initial attitude error is a
    test of the start of the run, not added again at a restart."""
    ogg = getattr(cfg, "ogg", None)
    if ogg is not None and hasattr(ogg, "initial_attitude_error"):
        try:
            return dataclasses.replace(cfg, ogg=dataclasses.replace(ogg, initial_attitude_error=np.zeros(3)))
        except (TypeError, ValueError):
            return cfg
    return cfg


def _concat(parts: list[Result], gaps: list[dict]) -> Result:
    first = parts[0]
    if len(parts) == 1:
        first.meta["imu_gaps"] = gaps
        return first

    def cat(name):
        vals = [getattr(p, name) for p in parts]
        if any(v is None for v in vals):
            return None
        return np.concatenate(vals, axis=0)

    inn = None
    if all(p.innovations is not None for p in parts):
        kw = {}
        for f in dataclasses.fields(Innovations):
            vals = [getattr(p.innovations, f.name) for p in parts]
            kw[f.name] = None if any(v is None for v in vals) else np.concatenate(vals, axis=0)
        inn = Innovations(**kw)
    extra = None
    if all(p.extra is not None for p in parts):
        keys = set(parts[0].extra)
        for p in parts[1:]:
            keys &= set(p.extra)
        extra = {k: np.concatenate([p.extra[k] for p in parts], axis=0) for k in keys}
    meta = dict(first.meta)
    for k in ("fixes_used", "fixes_rejected", "fixes_available"):
        if all(isinstance(p.meta.get(k), (int, np.integer)) for p in parts):
            meta[k] = int(sum(int(p.meta[k]) for p in parts))
    # events of every piece (the EKF's gate re-anchorings), and the smoother's largest sigma ratio
    if all(isinstance(p.meta.get("reanchors"), list) for p in parts):
        meta["reanchors"] = [e for p in parts for e in p.meta["reanchors"]]
    if all(p.meta.get("sigma_ratio_max") is not None for p in parts):
        meta["sigma_ratio_max"] = np.max([np.asarray(p.meta["sigma_ratio_max"], float) for p in parts],
                                         axis=0).tolist()
    aiding = join_aiding([p.meta for p in parts], [len(p.t) for p in parts])
    if aiding is not None:
        meta["aiding"] = aiding
    meta["imu_gaps"] = gaps
    meta["segments"] = len(parts)
    if "sigma_filter_last" in parts[-1].meta:      # [filter] curvature_consider: the last piece's own
        meta["sigma_filter_last"] = parts[-1].meta["sigma_filter_last"]
    # a two-pass estimator (ekf-rts): its forward passes joined the same way, recorded beside it
    forward = _concat([p.forward for p in parts], gaps) if all(p.forward is not None for p in parts) else None
    return Result(name=first.name, t=cat("t"), lat=cat("lat"), lon=cat("lon"), h=cat("h"), vel=cat("vel"),
                  quat=cat("quat"), bias_accel=cat("bias_accel"), bias_gyro=cat("bias_gyro"), sigma=cat("sigma"),
                  cov_att=cat("cov_att"), innovations=inn, p_update_t=cat("p_update_t"), p_update=cat("p_update"),
                  extra=extra, meta=meta, forward=forward)


def join_aiding(metas: list[dict], epochs: list[int]):
    """The aiding meta (``meta["aiding"]`` of ekf.run_filter / FilterRun) of a run restarted after IMU
    gaps, from its pieces' (``epochs``: each piece's epochs): every piece's update records end to end
    per source (the ZUPT re-anchorings summed; the odometer scale history of every piece, each piece
    restarting from the configured scale), the standstill intervals of every piece, and the summary of
    all of them (the still fraction over every piece's epochs). None when a piece has no aiding meta.
    With one piece, its own."""
    aids = [m.get("aiding") for m in metas]
    if not aids or any(not isinstance(a, dict) or not isinstance(a.get("records"), dict) for a in aids):
        return None
    if len(aids) == 1:
        return aids[0]
    from ..aiding.runner import summary

    rec = {}
    for name, r0 in aids[0]["records"].items():
        rs = [a["records"][name] for a in aids if name in a["records"]]
        r = {}
        for k, v in r0.items():
            vals = [x.get(k) for x in rs]
            if isinstance(v, np.ndarray):
                r[k] = np.concatenate([x for x in vals if x is not None], axis=0)
            elif k == "reanchors":
                r[k] = int(sum(int(x or 0) for x in vals))
            elif k == "scale":
                sc = [x for x in vals if isinstance(x, dict)]
                r[k] = {c: np.concatenate([x[c] for x in sc]) for c in v}
            else:
                r[k] = v                          # dof, components: the same in every piece
        if "scale" not in r0:
            sc = [x["scale"] for x in rs if isinstance(x.get("scale"), dict)]
            if sc:
                r["scale"] = {c: np.concatenate([x[c] for x in sc]) for c in sc[0]}
        rec[name] = r
    still = None
    if all(a.get("still") is not None for a in aids):
        still = np.concatenate([np.asarray(a["still"], float).reshape(-1, 2) for a in aids])
    counts = None
    if all(isinstance((a.get("summary") or {}).get("still"), dict) for a in aids):
        counts = (sum(int(a["summary"]["still"]["epochs"]) for a in aids), int(sum(epochs)))
    out = dict(aids[0])
    out.update(records=rec, still=still, summary=summary(rec, counts))
    return out


def run_segmented(runner, log: Log, cfg, init: InitialState, name: str, progress=None) -> Result:
    """``runner(log, cfg, init, name, progress=...)`` over the pieces of the log between IMU gaps
    longer than ``cfg.max_imu_gap`` (see the module docstring). Without such a gap: one call."""
    max_gap = float(getattr(cfg, "max_imu_gap", 0.0) or 0.0)
    t = log.imu.t
    ks = find_gaps(t, max_gap, init.t)
    if not len(ks):
        res = runner(log, cfg, init, name, progress=progress)
        res.meta.setdefault("imu_gaps", [])
        return res
    bounds = [0] + [int(k) + 1 for k in ks] + [len(t)]
    parts, gaps = [], []
    cur_init, cur_cfg = init, cfg
    for s in range(len(bounds) - 1):
        k_a, k_b = bounds[s], bounds[s + 1]
        t_a, t_b = float(t[k_a]), float(t[k_b - 1])
        if s > 0:
            gap = {"start": float(t[k_a - 1]), "end": t_a, "length_s": t_a - float(t[k_a - 1]),
                   "restart_t": None, "unsolved_s": None}
            gaps.append(gap)
            piece = _sub_log(log, t_a, t_b, k_a, k_b)
            st = _restart_state(log, cfg, parts[-1] if parts else None, init, t_a, t_b, piece)
            if st is None:
                gap["unsolved_s"] = t_b - t_a
                gap["note"] = "no GPS fix after the gap in this piece: no solution until the next piece"
                continue
            cur_init, cur_cfg = st, _restart_cfg(cfg)
            gap["restart_t"] = st.t
            gap["unsolved_s"] = st.t - t_a
        if cur_init.t > t_b:
            continue
        sub = _sub_log(log, t_a if s > 0 else -math.inf, t_b if s < len(bounds) - 2 else math.inf, k_a, k_b)
        if len(sub.imu.t) - int(np.searchsorted(sub.imu.t, cur_init.t - 1e-9)) < 2:
            continue
        parts.append(runner(sub, cur_cfg, cur_init, name, progress=progress))
    if not parts:
        from ..errors import LogError

        raise LogError(log.name, None, f"the IMU record is cut by {len(gaps)} gap(s) longer than [filter] "
                       f"max_imu_gap = {max_gap:g} s and no piece between them has a GPS fix to restart from")
    return _concat(parts, gaps)


#: seconds of a piece after its restart fix that SegmentedRun reads for the restart's attitude
#: (initial_state "gps" looks at the samples up to its epoch; it is used only when that epoch is
#: within 5 s of the fix)
RESTART_HEAD_S = 60.0


class SegmentedRun:
    """:func:`run_segmented` chunk by chunk: the log's pieces between IMU gaps, each one a chunked run
    (``make_run(info, cfg, init, gps, mag)``: an ``ekf.FilterRun``, ``ogg.ObserverRun`` or
    ``rts.RtsRun``; with ``odometer=True`` also ``odometer=`` the piece's odometer samples, for
    --aiding) started at its restart state when the chunks reach it, fed the part of each chunk
    inside it (the fixes, magnetometer and odometer samples of its time span, as :func:`_sub_log`
    gives them), finished at its last sample; the numbers of run_segmented over the whole log.
    ``src``: the log as a source.LogSource (a Log is taken as a MemorySource): its IMU stamps (the
    pieces' bounds, gaps and nominal steps), GPS (the restarts), magnetometer (each piece's) and, for
    a restart's attitude, the IMU samples of the first RESTART_HEAD_S after the restart fix (read
    back: O(chunk)); the chunks drive the runs. :meth:`feed` returns the Result of the epochs done,
    :meth:`finish` (innovations, meta) as run_segmented's Result has them.

    A two-pass run (rts.RtsRun, ``smoothed``): :meth:`feed` returns its forward rows (NAME.forward);
    at each piece's last sample its backward pass runs (spilled: O(chunk)) and the next piece restarts
    from the piece's last smoothed epoch (run_segmented's ``parts[-1]`` is the smoothed Result);
    :meth:`smoothed` yields the smoothed rows of the pieces finished since it was last called, in time
    order, ``rows`` epochs per Result; :meth:`forward_finish` gives the forward passes' (innovations,
    meta) joined as run_segmented joins ``Result.forward``."""

    def __init__(self, make_run, src, cfg, init: InitialState, name: str, odometer: bool = False):
        if isinstance(src, Log):
            from ..source import MemorySource

            src = MemorySource(src)
        self.make_run, self.src, self.cfg, self.init, self.name = make_run, src, cfg, init, name
        self.odometer = bool(odometer)     # make_run takes the piece's odometer (--aiding)
        self.ready = []                    # two-pass runs finished whose smoothed rows are not delivered yet
        self.done_fwd: list[tuple] = []    # (innovations, meta) of their forward passes
        self.n = 0                         # epochs returned by feed (progress)
        self.n_piece = 0                   # ... by the piece being run
        self.epochs: list[int] = []        # epochs of every piece solved (the aiding's still fraction)
        self.max_gap = float(getattr(cfg, "max_imu_gap", 0.0) or 0.0)
        t = src.imu_t
        ks = find_gaps(t, self.max_gap, init.t)
        bounds = [0] + [int(k) + 1 for k in ks] + [len(t)]
        self.pieces = [(bounds[s], bounds[s + 1]) for s in range(len(bounds) - 1)]
        self.s = -1                  # the piece being run
        self.run = None              # its run (None: the piece has no solution)
        self.last = None             # the last epoch (a 1-row Result) of the last piece solved
        self.gaps: list[dict] = []
        self.done: list[tuple] = []  # (innovations, meta) of every piece solved

    def _window(self, s):
        """The time span [lo, hi] of piece s's fixes and magnetometer samples (_sub_log's)."""
        t = self.src.imu_t
        k_a, k_b = self.pieces[s]
        lo = float(t[k_a]) if s > 0 else -math.inf
        hi = float(t[k_b - 1]) if s < len(self.pieces) - 1 else math.inf
        return lo, hi

    def _piece_head(self, k_a, k_b, t_a, t_b, dt, t_fix):
        """The Log of piece [k_a, k_b) from its first sample to RESTART_HEAD_S after ``t_fix`` (the IMU
        samples read back, their increments those of the whole piece: nominal step ``dt``), with the
        piece's GPS, magnetometer and odometer (_sub_log's)."""
        from ..source import HeadImu

        src = self.src
        k_e = min(k_b, max(k_a + 1, int(np.searchsorted(src.imu_t, t_fix + RESTART_HEAD_S, "right"))))
        imu = src.imu_rows(k_a, k_e, HeadImu, dt_whole=dt)
        odo = getattr(src, "odometer", None)
        if odo is not None and len(odo.t):
            odo = self._in(odo, t_a, t_b)
        return Log(imu=imu, gps=self._in(src.gps, t_a, t_b), mag=self._mag_in(t_a, t_b), meta=src.meta,
                   t0_ns=src.t0_ns, time_base=src.time_base, path=src.name, odometer=odo)

    def _mag_in(self, lo, hi):
        """The magnetometer samples stamped in [lo - 1e-9, hi + 1e-9] (_sub_log's), as the source holds
        them (a streamed log's read back by slices)."""
        mag = self.src.mag
        if mag is None or not len(mag.t):
            return mag
        if isinstance(mag.t, np.ndarray):
            return self._in(mag, lo, hi)
        i0 = 0 if lo == -math.inf else self.src.mag_count(np.nextafter(lo - 1e-9, -math.inf))
        i1 = len(mag.t) if hi == math.inf else self.src.mag_count(hi + 1e-9)
        return self.src.mag_range(i0, max(i0, i1))

    def _start(self, s):
        """Piece s's run (or None), as run_segmented starts it."""
        from ..chunks import LogInfo
        from ..stamps import median_step, view

        src, cfg, t = self.src, self.cfg, self.src.imu_t
        k_a, k_b = self.pieces[s]
        t_a, t_b = float(t[k_a]), float(t[k_b - 1])
        dt = median_step(view(t, k_a, k_b))
        cur_init, cur_cfg = self.init, cfg
        if s > 0:
            t_prev = float(t[k_a - 1])
            gap = {"start": t_prev, "end": t_a, "length_s": t_a - t_prev, "restart_t": None, "unsolved_s": None}
            self.gaps.append(gap)
            st = _restart_state(src, cfg, self.last, self.init, t_a, t_b,
                                lambda t_fix: self._piece_head(k_a, k_b, t_a, t_b, dt, t_fix))
            if st is None:
                gap["unsolved_s"] = t_b - t_a
                gap["note"] = "no GPS fix after the gap in this piece: no solution until the next piece"
                return None
            cur_init, cur_cfg = st, _restart_cfg(cfg)
            gap["restart_t"] = st.t
            gap["unsolved_s"] = st.t - t_a
        if cur_init.t > t_b:
            return None
        if (k_b - k_a) - int(np.searchsorted(view(t, k_a, k_b), cur_init.t - 1e-9)) < 2:
            return None
        lo, hi = self._window(s)
        gps, mag = self._in(src.gps, lo, hi), self._mag_in(lo, hi)
        info = LogInfo(name=src.name, meta=src.meta, sampling=src.sampling, dt_nominal=dt,
                       n_imu=k_b - k_a, t_first=t_a, t_last=t_b, has_gps=gps is not None and len(gps.t) > 0,
                       has_mag=mag is not None and len(mag.t) > 0, has_truth=False, t0_ns=src.t0_ns,
                       time_base=src.time_base)
        if self.odometer:
            return self.make_run(info, cur_cfg, cur_init, gps, mag,
                                 odometer=self._in(getattr(src, "odometer", None), lo, hi))
        return self.make_run(info, cur_cfg, cur_init, gps, mag)

    @staticmethod
    def _in(obj, lo, hi):
        if obj is None or not len(obj.t):
            return obj
        return _slice_rows(obj, (obj.t >= lo - 1e-9) & (obj.t <= hi + 1e-9))

    def feed(self, chunk):
        from ..chunks import LogChunk, _sl, concat

        out = []
        n = len(chunk.imu.t)
        a = 0
        while a < n:
            g = chunk.start + a
            while self.s + 1 < len(self.pieces) and self.pieces[self.s + 1][0] <= g:
                self.s += 1
                self.run = self._start(self.s)
            k_a, k_b = self.pieces[self.s]
            b = min(n, k_b - chunk.start)
            if self.run is not None:
                lo, hi = self._window(self.s)
                end = k_b <= chunk.start + n
                part = LogChunk(index=chunk.index, start=g - k_a, imu=_sl(chunk.imu, a, b),
                                gps=self._in(chunk.gps, lo, hi), mag=self._in(chunk.mag, lo, hi), last=end)
                r = self.run.feed(part)
                if r is not None and len(r.t):
                    out.append(r)
                    self.n += len(r.t)
                    self.n_piece += len(r.t)
                    self.last = _sl(r, len(r.t) - 1, len(r.t))
                if end:
                    if hasattr(self.run, "smoothed"):
                        # a two-pass run: its backward pass now; the next piece restarts from its last
                        # smoothed epoch; its rows wait in its spill files for smoothed()
                        if self.run.n:
                            self.last = self.run.last_smoothed()
                        self.ready.append(self.run)
                    else:
                        self.done.append(self.run.finish())
                    self.epochs.append(self.n_piece)
                    self.n_piece = 0
                    self.run = None
            a = b
        if not out:
            return None
        from .base import Result

        return concat(out, Result)

    def smoothed(self, rows: int | None = None):
        """A two-pass run's smoothed rows: those of every piece finished since the last call, in time
        order, ``rows`` epochs (default the run's super-block) per Result; each piece's (innovations,
        meta) kept once its rows are out (its temporary files removed)."""
        while self.ready:
            run = self.ready[0]
            yield from run.smoothed(rows)
            self.ready.pop(0)
            self.done.append(run.finish())
            self.done_fwd.append(run.forward_finish())

    def _none_solved(self):
        from ..errors import LogError

        return LogError(self.src.name, None, f"the IMU record is cut by {len(self.gaps)} gap(s) longer than "
                        f"[filter] max_imu_gap = {self.max_gap:g} s and no piece between them has a GPS fix to "
                        "restart from")

    def finish(self):
        if self.ready:
            raise RuntimeError("SegmentedRun.finish before every piece's smoothed rows were taken (smoothed())")
        if not self.done:
            raise self._none_solved()
        return _join(self.done, self.gaps, self.epochs)

    def forward_finish(self):
        """A two-pass run's forward passes (innovations, meta), joined as run_segmented joins them."""
        if self.ready:
            raise RuntimeError("SegmentedRun.forward_finish before every piece's smoothed rows were taken")
        if not self.done_fwd:
            raise self._none_solved()
        return _join(self.done_fwd, self.gaps, self.epochs, forward=True)

    def close(self):
        """Removes the temporary files of the two-pass runs not finished (an aborted replay)."""
        for run in [self.run] + self.ready:
            if run is not None and hasattr(run, "close"):
                run.close()
        self.run, self.ready = None, []


def _join(done, gaps, epochs, forward=False):
    """(innovations, meta) of the pieces' (innovations, meta) (``epochs``: each one's epochs), as
    :func:`_concat` joins the pieces' Results (``forward``: as it joins their ``Result.forward``: with
    one piece, that piece's meta as it is)."""
    inns = [x[0] for x in done]
    metas = [x[1] for x in done]
    meta = dict(metas[0])
    if len(metas) > 1:
        aiding = join_aiding(metas, epochs)
        if aiding is not None:
            meta["aiding"] = aiding
        for k in ("fixes_used", "fixes_rejected", "fixes_available"):
            if all(isinstance(m.get(k), (int, np.integer)) for m in metas):
                meta[k] = int(sum(int(m[k]) for m in metas))
        if all(isinstance(m.get("reanchors"), list) for m in metas):
            meta["reanchors"] = [e for m in metas for e in m["reanchors"]]
        if all(m.get("sigma_ratio_max") is not None for m in metas):
            meta["sigma_ratio_max"] = np.max([np.asarray(m["sigma_ratio_max"], float) for m in metas],
                                             axis=0).tolist()
        meta["segments"] = len(metas)
    if len(metas) > 1 or not forward:
        meta["imu_gaps"] = gaps
    inn = None
    if all(i is not None for i in inns):
        if len(inns) == 1:
            inn = inns[0]
        else:
            kw = {}
            for f in dataclasses.fields(Innovations):
                vals = [getattr(i, f.name) for i in inns]
                kw[f.name] = None if any(v is None for v in vals) else np.concatenate(vals, axis=0)
            inn = Innovations(**kw)
    return inn, meta
