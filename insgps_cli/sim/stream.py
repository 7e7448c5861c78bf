"""The generator: the log of a :class:`~insgps_cli.sim.setup.GenerationSetup` and seed, piece by
piece, in memory O(chunk). It is the only implementation: :func:`insgps_cli.sim.generate.generate`
(the whole log in memory: montecarlo, tests, benches) is one piece of the whole length, ``insgps
generate`` writes pieces of :data:`CHUNK` samples as they come.

:func:`generate_stream` returns a :class:`GeneratedLog`: the metadata, the counts of each stream and
:meth:`GeneratedLog.pieces`, consecutive :class:`~insgps_cli.log.Log` pieces of ``chunk`` IMU samples
(each with the GPS fixes, magnetometer and odometer samples and truth rows at its IMU samples) that
the writers (:func:`insgps_cli.io.mcap_log.write_mcap_stream`, :func:`insgps_cli.io.csv_log.write_csv_stream`)
append to the file as they come. The pieces do not depend on the chunk size, to the last bit
(tests/test_sim_stream.py: every scenario and option at several chunk sizes against one piece), because:

* the trajectory (position from the dense ODE solution, everything else analytic) and the ideal IMU
  (Gauss-Legendre increments) are evaluated element by element; the one whole-log choice of the
  increments (the fast path for steps <= 0.05 s) is made once;
* each random stream is drawn in the same order: every IMU error source has its own child stream
  (:class:`insgps_cli.sim.sensors.ImuErrorStream`) drawn sample by sample, so a chunk draws its rows;
  the GPS draws the position noise of every epoch and then the velocity noise, so a second copy of
  its bit generator is moved past the position draws once and then draws the velocity noise chunk
  by chunk;
* cumulative sums (random walk, the Gauss-Markov blocks' sums and time constants) carry their last
  value: a cumsum over (carry, x) is the whole cumsum's continuation to the last bit, and the
  Gauss-Markov recursion keeps its blocks of <= 30 time constants where one pass has them;
* the few whole-log reductions (mean IMU step, by numpy's own pairwise summation; median step;
  largest step) are computed once over the time grid, block by block, as one pass over it gives them;
* a one-row product is multiplied as two rows (numpy sends one row to BLAS gemv, whose sums differ
  in the last bit from gemm's).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from ..log import Gps, Imu, Log, Mag, Odometer, Truth
from . import gnss, sensors
from .generate import (OdometerSpec, VehicleMotionSpec, draw_wander, forward_speed, imu_grid, log_meta, odometer_of,
                       streams)
from .trajectory import Trajectory, TrajectoryModel, ideal_imu_from_state

CHUNK = 1 << 15          # IMU samples per piece (164 s at 200 Hz)
_GRID_BLOCK = 1 << 20    # samples per block of the passes over the time grid
_PW_LEAF = 1 << 20       # numpy sums blocks up to this length itself (same pairwise tree)


# --- the time grid t_k = k dt, k = 0..N-1, and its whole-log reductions ---------------------------
def _pairwise_sum(get, i0: int, n: int) -> float:
    """numpy's float64 ``add.reduce`` of the n values get(i0, i0 + n) without holding them all: its
    pairwise tree (halves rounded down to a multiple of 8, blocks of <= 128 summed by 8 accumulators)
    is split here down to blocks of _PW_LEAF, which numpy then sums with the same tree."""
    if n <= _PW_LEAF:
        return np.add.reduce(get(i0, i0 + n))
    n2 = n // 2
    n2 -= n2 % 8
    return _pairwise_sum(get, i0, n2) + _pairwise_sum(get, i0 + n2, n - n2)


@dataclass(frozen=True)
class TimeGrid:
    """The IMU time grid of a generated log: N samples at t_k = k dt (as ``np.arange(N) * dt``)."""

    size: int
    dt: float

    def t(self, k0: int, k1: int) -> np.ndarray:
        return np.arange(k0, k1) * self.dt

    def steps(self, k0: int, k1: int) -> np.ndarray:
        """Rows k0..k1-1 of ``np.diff(t, prepend=t[0] - dt)`` (the intervals (t[k-1], t[k]], row 0 of
        length dt), as :func:`insgps_cli.sim.sensors.apply_imu_errors` computes them for ``t``."""
        if k0 == 0:
            t = self.t(0, k1)
            return np.diff(t, prepend=t[0] - self.dt)
        return np.diff(self.t(k0 - 1, k1))

    def facts(self):
        """(mean step, step range (max - min), median of np.diff(t), largest step), each exactly as a
        numpy reduction over the whole grid gives it."""
        n = self.size
        mean = _pairwise_sum(self.steps, 0, n) / n
        lo, hi, counts = math.inf, -math.inf, {}
        for k0 in range(0, n, _GRID_BLOCK):
            s = self.steps(k0, min(n, k0 + _GRID_BLOCK))
            lo, hi = min(lo, float(s.min())), max(hi, float(s.max()))
            d = s[1:] if k0 == 0 else s          # np.diff(t): no prepended row
            v, c = np.unique(d, return_counts=True)
            for x, m in zip(v.tolist(), c.tolist()):
                counts[x] = counts.get(x, 0) + m
        return float(mean), hi - lo, _median(counts), hi


def _median(counts: dict) -> float:
    """np.median of the values with these multiplicities."""
    vals = sorted(counts)
    total = sum(counts.values())
    want = [(total - 1) // 2, total // 2]
    got, seen = [], 0
    for v in vals:
        c = counts[v]
        while want and want[0] < seen + c:
            got.append(v)
            want.pop(0)
        seen += c
    return float(np.mean(np.array(got))) if got[0] != got[1] else got[0]


def _epochs(k0: int, k1: int, first: int, step: int) -> np.ndarray:
    """The sensor epochs first + j step that fall in [k0, k1)."""
    j0 = max(0, -(-(k0 - first) // step))
    return np.arange(first + j0 * step, k1, step)


# --- the generated log ------------------------------------------------------------------------
def _copy_rng(rng: np.random.Generator) -> np.random.Generator:
    bg = type(rng.bit_generator)()
    bg.state = rng.bit_generator.state
    return np.random.Generator(bg)


@dataclass
class _Plan:
    """Everything :meth:`GeneratedLog.pieces` needs, fixed before the first piece."""

    grid: TimeGrid
    fast: bool
    dt_mean: float
    uniform: bool
    gps: tuple            # (first, step)
    mag: tuple | None
    odo: tuple | None
    truth: tuple | None   # None: every IMU sample


class GeneratedLog:
    """A generated log as consecutive pieces (see the module docstring). ``meta``, ``t0_ns``,
    ``time_base``, ``imu_sampling`` are the log's; ``counts`` the number of rows of each stream
    ("imu", "gps", "mag", "odometer", "truth"; None for a stream the log does not have); ``t_end`` the
    last IMU stamp [s]. :meth:`pieces` may be called again (it starts from the seed each time)."""

    def __init__(self, traj: Trajectory, *, imu_rate, imu_spec, preset_name, gps_spec, gps_preset, mag_spec, seed,
                 imu_sampling, truth_rate, t0_ns, odometer_spec, motion_spec, chunk: int):
        dt, n = imu_grid(traj, imu_rate, imu_sampling)
        if chunk < 1:
            raise ValueError(f"chunk must be >= 1 sample, not {chunk}")
        self.traj, self.seed, self.chunk = traj, int(seed), int(chunk)
        self.imu_sampling, self.t0_ns, self.time_base = imu_sampling, int(t0_ns), "relative"
        self.imu_model = imu_spec.to_si()
        self.gps_spec, self.mag_spec, self.motion_spec = gps_spec, mag_spec, motion_spec
        self.odometer_spec = odometer_of(traj, odometer_spec)
        grid = TimeGrid(n + 1, dt)
        mean, spread, median, largest = grid.facts()

        def epochs(rate):
            return gnss.epoch_grid(median, rate, lambda step: grid.t(0, min(grid.size, step)))

        gps_e = epochs(gps_spec.rate)
        mag_e = None if mag_spec is None else epochs(mag_spec.rate)
        odo_e = None if self.odometer_spec is None else epochs(self.odometer_spec.rate)
        truth_e = None if truth_rate is None else epochs(truth_rate)
        self.plan = _Plan(grid=grid, fast=grid.size > 0 and largest <= 0.05, dt_mean=mean,
                          uniform=grid.size > 0 and spread <= sensors._UNIFORM_TOL * mean,
                          gps=gps_e, mag=mag_e, odo=odo_e, truth=truth_e)
        count = lambda e: None if e is None else len(range(e[0], grid.size, e[1]))  # noqa: E731
        n_gps = 0
        for k0 in range(0, grid.size, _GRID_BLOCK):     # the fixes outside the outages
            idx = _epochs(k0, min(grid.size, k0 + _GRID_BLOCK), *gps_e)
            n_gps += int(gnss.outage_mask(idx * dt, gps_spec.outages).sum())
        self.counts = {"imu": grid.size, "gps": n_gps, "mag": count(mag_e), "odometer": count(odo_e),
                       "truth": grid.size if truth_e is None else count(truth_e)}
        self.t_end = float(grid.t(grid.size - 1, grid.size)[0])
        rng_motion = streams(self.seed)[4]
        self.wander = draw_wander(motion_spec, rng_motion)
        self.model = TrajectoryModel(traj, self.wander)
        # the drawn constants (S, M, odometer scale) for the metadata: the state of a first pass
        st = self._start()
        self.sensor_errors = st["imu"].constants()
        self.odometer_scale = st.get("odo_scale")
        self.meta = log_meta(traj, imu_rate=imu_rate, imu_spec=imu_spec, preset_name=preset_name, gps_spec=gps_spec,
                             gps_preset=gps_preset, mag_spec=mag_spec, seed=seed, imu_sampling=imu_sampling,
                             sensor_errors=self.sensor_errors, odometer_spec=self.odometer_spec,
                             odo_scale=self.odometer_scale,
                             motion_spec=motion_spec if self.wander is not None else None)

    def _start(self) -> dict:
        """Fresh random state: the streams of the seed and what is drawn before the first sample
        (the trajectory model, with the vehicle motion of the seed's motion stream, is built once)."""
        rng_imu, rng_gps, rng_mag, rng_odo, _rng_motion = streams(self.seed)
        st = {"imu": sensors.ImuErrorStream(self.imu_model, rng_imu, self.plan.dt_mean, self.plan.uniform),
              "gps_p": rng_gps, "mag": rng_mag}
        # the velocity noise follows the position noise of every epoch: move a copy past those
        gps_v = _copy_rng(rng_gps)
        m = len(range(self.plan.gps[0], self.plan.grid.size, self.plan.gps[1]))
        for j in range(0, m, 1 << 16):
            gps_v.standard_normal((min(m - j, 1 << 16), 3))
        st["gps_v"] = gps_v
        if self.gps_spec.markov:
            st["gps_gm"] = gnss.markov_rng(self.seed)
        if self.odometer_spec is not None:
            spec = self.odometer_spec
            st["odo_scale"] = float(spec.scale_mean + spec.scale_sigma * rng_odo.standard_normal())
            st["odo"] = rng_odo
        return st

    def pieces(self) -> Iterator[Log]:
        """The log as consecutive pieces of ``chunk`` IMU samples (the last one shorter)."""
        plan, st, dt = self.plan, self._start(), self.plan.grid.dt
        model, errs = self.model, st["imu"]
        eye = np.eye(3)
        c = self.sensor_errors
        k_a = eye + np.diag(c["scale_accel"]) + c["misalign_accel"] - eye    # (I + S + M) - I, as generate()
        k_g = eye + np.diag(c["scale_gyro"]) + c["misalign_gyro"] - eye
        size = plan.grid.size
        for k0 in range(0, size, self.chunk):
            k1 = min(size, k0 + self.chunk)
            t = plan.grid.t(k0, k1)
            edges = np.concatenate([[-dt], t]) if k0 == 0 else plan.grid.t(k0 - 1, k1)
            dth, dv = model.imu_increments(edges, fast=plan.fast)
            state = model.state(t)
            f_b, w_b = ideal_imu_from_state(state["lat"], state["h"], state["vel"], state["acc"], state["quat"],
                                            state["omega_nb_b"])
            g_m, a_m, dth_m, dv_m, bias_g0, bias_a0 = errs.chunk(w_b, f_b, dth, dv, plan.grid.steps(k0, k1))
            del dth, dv
            if self.imu_sampling == "average":
                imu = Imu(t=t, gyro=dth_m / dt, accel=dv_m / dt, sampling="average", dtheta=dth_m, dv=dv_m)
            else:
                imu = Imu(t=t, gyro=g_m, accel=a_m, sampling="instantaneous", dtheta=dth_m, dv=dv_m)
            gi = _epochs(k0, k1, *plan.gps) - k0
            m = len(gi)
            normals = (st["gps_p"].standard_normal((m, 3)), st["gps_v"].standard_normal((m, 3)))
            e_gm = None
            if "gps_gm" in st and m:
                # the receiver's Gauss-Markov position error, carried from the last epoch of the piece before
                e_gm = gnss.markov_position_error(t[gi], self.gps_spec, st["gps_gm"].standard_normal((m, 3)),
                                                  st.get("gps_gm_prev"))
                st["gps_gm_prev"] = (float(t[gi][-1]), e_gm[-1].copy())
            gps = gnss.simulate_gps(t[gi], state["lat"][gi], state["lon"][gi], state["h"][gi], state["vel"][gi],
                                    state["quat"][gi], w_b[gi], self.gps_spec, None, normals=normals,
                                    markov_error=e_gm)
            mag = None
            if plan.mag is not None:
                mi = _epochs(k0, k1, *plan.mag) - k0
                mag = gnss.simulate_mag(t[mi], state["quat"][mi], self.mag_spec, st["mag"])
            odo = None
            if plan.odo is not None:
                oi = _epochs(k0, k1, *plan.odo) - k0
                spec = self.odometer_spec
                u = forward_speed(state["vel"][oi], state["quat"][oi])
                odo = Odometer(t=np.asarray(t[oi], dtype=float),
                               speed=(1.0 + st["odo_scale"]) * u + spec.sigma * st["odo"].standard_normal(len(oi)))
            # rows picked by index (copies: the truth shares no array with the IMU or another piece)
            ti = np.arange(k1 - k0) if plan.truth is None else _epochs(k0, k1, *plan.truth) - k0
            bias_a = bias_a0 + sensors._rows_at(f_b, k_a)
            bias_g = bias_g0 + sensors._rows_at(w_b, k_g)
            truth = Truth(t=t[ti], lat=state["lat"][ti], lon=state["lon"][ti], h=state["h"][ti],
                          vel=state["vel"][ti], quat=state["quat"][ti], bias_accel=bias_a[ti], bias_gyro=bias_g[ti],
                          sensor_errors={k: v.copy() for k, v in c.items()})
            yield Log(imu=imu, gps=gps, mag=mag, truth=truth, t0_ns=self.t0_ns, time_base=self.time_base,
                      meta=self.meta, odometer=odo)

    def channels(self) -> list[str]:
        """The MCAP channel keys of the log (as :func:`insgps_cli.io.mcap_log.log_channels` of the
        whole log: a stream with messages; the GNSS velocity with every fix, its rows being finite)."""
        c = self.counts
        keys = ["imu"]
        if c["gps"]:
            keys += ["fix", "vel"]
        keys += [k for k, n in (("mag", c["mag"]), ("odom", c["odometer"]), ("truth", c["truth"])) if n]
        return keys

    def whole(self) -> Log:
        """The whole log in memory: the one piece when ``chunk`` covers every sample (no copy), else
        the pieces concatenated."""
        pieces = list(self.pieces())
        return pieces[0] if len(pieces) == 1 else concat_pieces(pieces)


def concat_pieces(pieces: list[Log]) -> Log:
    """One Log from consecutive pieces."""
    first = pieces[0]

    def cat(get, cls, fields):
        parts = [get(p) for p in pieces]
        if parts[0] is None:
            return None
        kw = {f: np.concatenate([getattr(x, f) for x in parts]) for f in fields}
        return cls(**kw)

    imu = cat(lambda p: p.imu, Imu, ("t", "gyro", "accel", "dtheta", "dv"))
    imu = Imu(t=imu.t, gyro=imu.gyro, accel=imu.accel, sampling=first.imu.sampling, dtheta=imu.dtheta, dv=imu.dv)
    gps = cat(lambda p: p.gps, Gps, ("t", "lat", "lon", "h", "pos_cov", "vel", "vel_cov"))
    mag = cat(lambda p: p.mag, Mag, ("t", "field"))
    odo = cat(lambda p: p.odometer, Odometer, ("t", "speed"))
    tr = cat(lambda p: p.truth, Truth, ("t", "lat", "lon", "h", "vel", "quat", "bias_accel", "bias_gyro"))
    if tr is not None:
        tr = Truth(**{**tr.__dict__, "sensor_errors": first.truth.sensor_errors})
    return Log(imu=imu, gps=gps, mag=mag, truth=tr, t0_ns=first.t0_ns, time_base=first.time_base, meta=first.meta,
               odometer=odo)


def generate_stream(traj: Trajectory, *, imu_rate=100.0, imu_spec: sensors.ImuErrorSpec, preset_name: str,
                    gps_spec: gnss.GpsSpec, gps_preset: str, mag_spec: gnss.MagSpec | None, seed: int = 0,
                    imu_sampling="average", truth_rate=None, t0_ns=0, odometer_spec: OdometerSpec | None = None,
                    motion_spec: VehicleMotionSpec | None = None, chunk: int = CHUNK) -> GeneratedLog:
    """The log of ``traj`` (arguments as :func:`insgps_cli.sim.generate.generate`) as a
    :class:`GeneratedLog` of pieces of ``chunk`` IMU samples."""
    return GeneratedLog(traj, imu_rate=imu_rate, imu_spec=imu_spec, preset_name=preset_name, gps_spec=gps_spec,
                        gps_preset=gps_preset, mag_spec=mag_spec, seed=seed, imu_sampling=imu_sampling,
                        truth_rate=truth_rate, t0_ns=t0_ns, odometer_spec=odometer_spec, motion_spec=motion_spec,
                        chunk=chunk)


def write_stream(gen: GeneratedLog, path, force: bool = False):
    """Write ``gen`` as :func:`insgps_cli.io.write_log` writes its whole log (MCAP or a CSV folder, by
    :func:`insgps_cli.io.output_kind`), piece by piece: the same file, in memory O(chunk)."""
    from pathlib import Path

    from ..io import output_kind

    if output_kind(path) == "mcap":
        from ..io.mcap_log import write_mcap_stream

        return write_mcap_stream(gen.pieces(), path, gen.channels(), force=force)
    from ..io.csv_log import write_csv_stream

    return write_csv_stream(gen.pieces(), Path(str(path).rstrip("/\\") or "."), force=force)
