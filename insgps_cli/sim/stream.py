"""`insgps generate` in time chunks: the log of :func:`insgps_cli.sim.generate.generate`, bit for bit,
piece by piece, in memory O(chunk) instead of O(log).

:func:`generate_stream` returns a :class:`GeneratedLog`: the metadata, the counts of each stream and
:meth:`GeneratedLog.pieces`, consecutive :class:`~insgps_cli.log.Log` pieces of ``chunk`` IMU samples
(each with the GPS fixes, magnetometer and odometer samples and truth rows at its IMU samples) that
the writers (:func:`insgps_cli.io.mcap_log.write_mcap_stream`, :func:`insgps_cli.io.csv_log.write_csv_stream`)
append to the file as they come. Concatenated, the pieces are the whole generator's log exactly
(tests/test_sim_stream.py compares them with it), because:

* the trajectory (position from the dense ODE solution, everything else analytic) and the ideal IMU
  (Gauss-Legendre increments) are evaluated element by element, so per chunk as on the whole log;
  the one whole-log choice of the increments (the fast path for steps <= 0.05 s) is made once;
* each random stream is drawn in the same order: every IMU error source has its own child stream
  (:mod:`.sensors`) drawn sample by sample, so a chunk draws its rows; the GPS draws the position
  noise of every epoch and then the velocity noise, so a second copy of its bit generator is moved
  past the position draws once and then draws the velocity noise chunk by chunk;
* cumulative sums (random walk, the Gauss-Markov blocks' sums and time constants) carry their last
  value: a cumsum over (carry, x) is the whole cumsum's continuation to the last bit, and the
  Gauss-Markov recursion keeps its blocks of <= 30 time constants where the whole pass has them;
* the few whole-log reductions (mean IMU step, by numpy's own pairwise summation; median step;
  largest step) are computed once over the time grid, block by block, as the whole pass does.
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
        length dt), as :func:`insgps_cli.sim.sensors.apply_imu_errors` computes them."""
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


# --- IMU errors, chunk by chunk ---------------------------------------------------------------
class _GaussMarkov:
    """One axis of :func:`insgps_cli.sim.sensors._gauss_markov` continued chunk by chunk: the
    blocks of at most ``_CHUNK_DECAY`` time constants, their running sums and starting values carried."""

    def __init__(self, sigma: float, tau: float, b0):
        self.sigma, self.tau = sigma, tau
        self.cum_last, self.out_last = 0.0, b0     # cum and b at the sample before the next one
        self.open, self.first = False, True
        self.base = self.cur = self.total = None

    def step(self, cum: np.ndarray, nu: np.ndarray, dt: np.ndarray) -> np.ndarray:
        """b at the ends of the chunk's intervals, from their cumulative decay exponents ``cum``
        (cumsum(dt) / tau, continued), normals ``nu`` and steps ``dt``."""
        u = self.sigma * np.sqrt(-np.expm1(-2.0 * dt / self.tau)) * nu
        m = len(cum)
        out = np.empty(m)
        pos = 0
        while pos < m:
            if not self.open:
                self.base, self.cur, self.total = self.cum_last, self.out_last, None
                self.open, self.first = True, True
            end = pos + int(np.searchsorted(cum[pos:], self.base + sensors._CHUNK_DECAY, side="right"))
            if self.first:
                end = max(end, pos + 1)
            if end == pos:              # the block ended with the previous chunk
                self.open = False
                continue
            e = cum[pos:end] - self.base
            x = u[pos:end] * np.exp(e)
            s = np.cumsum(x) if self.total is None else np.cumsum(np.concatenate([[self.total], x]))[1:]
            out[pos:end] = np.exp(-e) * (self.cur + s)
            self.total, self.first = s[-1], False
            self.cum_last, self.out_last = cum[end - 1], out[end - 1]
            if end < m:
                self.open = False
            pos = end
        return out


def _rows_at(x: np.ndarray, k: np.ndarray) -> np.ndarray:
    """``x @ k.T`` for (m, 3) rows as the whole log's product computes each row: numpy sends a
    single row to BLAS's matrix-vector product, whose sums differ in the last bit from the
    matrix-matrix product of two or more rows (measured), so one row is multiplied as two."""
    if len(x) == 1:
        return (np.concatenate([x, x]) @ k.T)[:1]
    return x @ k.T


def _cumsum_from(carry, x: np.ndarray) -> np.ndarray:
    """np.cumsum(x, axis=0) continuing a cumsum whose last row was ``carry`` (None: a new one)."""
    if carry is None:
        return np.cumsum(x, axis=0)
    return np.cumsum(np.concatenate([carry[None], x]), axis=0)[1:]


class _TriadErrors:
    """:func:`insgps_cli.sim.sensors._sensor_errors` of one triad, chunk by chunk (same streams drawn
    in the same order, same arithmetic)."""

    def __init__(self, p: dict, mode, stream, dt_uniform: bool):
        self.p, self.scalar_dt = p, dt_uniform
        self.scale = np.zeros(3)
        self.mis = np.zeros((3, 3))
        const = np.zeros(3)
        self.thesis = None
        if np.any(p["turn_on"] > 0):
            const += p["turn_on"] * stream(sensors._SRC_TURN_ON).standard_normal(3)
        if np.any(p["scale"] > 0):
            self.scale = p["scale"] * stream(sensors._SRC_SCALE).standard_normal(3)
        if np.any(p["misalign"] > 0):
            z = stream(sensors._SRC_MISALIGN).standard_normal(6)
            for k, (i, j) in enumerate(sensors._OFF_DIAGONAL):
                self.mis[i, j] = p["misalign"][i] * z[k]
        if mode is not None and p["bound"] > 0:
            g = stream(sensors._SRC_THESIS)
            if mode == "constant":
                const += p["bound"] * g.random(3)
            else:
                self.thesis = g
                const += 0.5 * p["bound"]
        self.const = const
        self.gm = None
        var0 = None
        if np.any(p["gm_sigma"] > 0):
            self.gm_rng = stream(sensors._SRC_GM)
            b0 = self.gm_rng.standard_normal(3)
            self.gm = [_GaussMarkov(p["gm_sigma"][i], p["gm_tau"][i], p["gm_sigma"][i] * b0[i]) for i in range(3)]
            self.cum_dt = None            # last value of cumsum(dt)
            var0 = np.array([g.out_last for g in self.gm], dtype=float)
        self.rw = stream(sensors._SRC_RW) if np.any(p["rw_psd"] > 0) else None
        self.rw_carry = None
        if self.rw is not None and var0 is None:
            var0 = np.zeros(3)
        self.var_last = var0               # the time-varying bias at the chunk's start (None: none)
        self.white = stream(sensors._SRC_WHITE) if np.any(p["psd"] > 0) else None
        self.k = np.diag(self.scale) + self.mis

    def chunk(self, rate, inc, dt):
        """(rate_meas, inc_meas, bias) of the chunk's rows; ``dt``: the whole log's scalar step or the
        chunk's (m, 1) steps."""
        p, n = self.p, len(rate)
        white = None
        if self.thesis is not None:
            white = self.thesis.random((n, 3))
            white -= 0.5
            white *= p["bound"]
        var = None
        if self.gm is not None:
            nu = self.gm_rng.standard_normal((n, 3))
            dts = np.full(n, float(dt)) if self.scalar_dt else dt[:, 0]
            raw = _cumsum_from(None if self.cum_dt is None else np.asarray(self.cum_dt), dts)
            self.cum_dt = raw[-1]
            var = np.empty((n + 1, 3))
            var[0] = self.var_last
            for i, g in enumerate(self.gm):
                var[1:, i] = g.step(raw / g.tau, nu[:, i], dts)
        if self.rw is not None:
            nu = self.rw.standard_normal((n, 3))
            nu *= np.sqrt(p["rw_psd"] * dt)
            cs = _cumsum_from(self.rw_carry, nu)
            self.rw_carry = cs[-1]
            if var is None:
                var = np.empty((n + 1, 3))
                var[0] = self.var_last
                var[1:] = cs
            else:
                var[1:] += cs
        if self.white is not None:
            nu = self.white.standard_normal((n, 3))
            nu *= np.sqrt(p["psd"] / dt)
            if white is None:
                white = nu
            else:
                white += nu
        const = self.const
        if var is not None:
            self.var_last = var[-1].copy()
            bias = var[1:] + const
            avg = var[:-1] + var[1:]
            avg *= 0.5
            avg += const
        else:
            bias = np.tile(const, (n, 1))
            avg = bias
        any_bias = var is not None or np.any(const != 0)
        err_rate = err_inc = None
        if any_bias or white is not None:
            if white is None:
                err_rate, err_inc = bias.copy(), avg * dt
            else:
                err_rate = white + bias if any_bias else white
                err_inc = (white + avg) * dt if any_bias else white * dt
        k = self.k
        if np.any(k != 0):
            sr, si = _rows_at(rate, k), _rows_at(inc, k)
            if err_rate is None:
                err_rate, err_inc = sr, si
            else:
                err_rate += sr
                err_inc += si
        rate_m = rate + err_rate if err_rate is not None else rate.copy()
        inc_m = inc + err_inc if err_inc is not None else inc.copy()
        return rate_m, inc_m, bias


class ImuErrorStream:
    """:func:`insgps_cli.sim.sensors.apply_imu_errors` on a :class:`TimeGrid`, chunk by chunk: the
    constants (turn-on bias, S, M) are drawn at construction, the processes per chunk."""

    def __init__(self, model: sensors.ImuErrorModel, rng: np.random.Generator, dt_mean: float, uniform: bool):
        self.dt_mean, self.uniform = dt_mean, uniform
        root = int(rng.integers(0, 2 ** 63 - 1))
        self.ideal = model.is_ideal
        self.triads = {}
        if not self.ideal:
            for sensor in ("gyro", "accel"):
                s_idx = sensors._SENSOR_INDEX[sensor]

                def stream(src, _s=s_idx):
                    return np.random.default_rng([root, _s, src])

                self.triads[sensor] = _TriadErrors(model._sensor(sensor), model.thesis_bias_mode, stream, uniform)

    def constants(self) -> dict:
        """The drawn S and M (Truth.sensor_errors)."""
        z, zz = np.zeros(3), np.zeros((3, 3))
        g, a = self.triads.get("gyro"), self.triads.get("accel")
        return {"scale_gyro": (z if g is None else g.scale).copy(), "scale_accel": (z if a is None else a.scale).copy(),
                "misalign_gyro": (zz if g is None else g.mis).copy(),
                "misalign_accel": (zz if a is None else a.mis).copy()}

    def chunk(self, gyro, accel, dtheta, dv, steps):
        """(gyro, accel, dtheta, dv, bias_gyro, bias_accel) measured, for the chunk's rows."""
        if self.ideal:
            z = np.zeros((len(gyro), 3))
            return gyro.copy(), accel.copy(), dtheta.copy(), dv.copy(), z, z.copy()
        dt_b = self.dt_mean if self.uniform else steps[:, None]
        g = self.triads["gyro"].chunk(gyro, dtheta, dt_b)
        a = self.triads["accel"].chunk(accel, dv, dt_b)
        return g[0], a[0], g[1], a[1], g[2], a[2]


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
        st = {"imu": ImuErrorStream(self.imu_model, rng_imu, self.plan.dt_mean, self.plan.uniform),
              "gps_p": rng_gps, "mag": rng_mag}
        # the velocity noise follows the position noise of every epoch: move a copy past those
        gps_v = _copy_rng(rng_gps)
        m = len(range(self.plan.gps[0], self.plan.grid.size, self.plan.gps[1]))
        for j in range(0, m, 1 << 16):
            gps_v.standard_normal((min(m - j, 1 << 16), 3))
        st["gps_v"] = gps_v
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
            gps = gnss.simulate_gps(t[gi], state["lat"][gi], state["lon"][gi], state["h"][gi], state["vel"][gi],
                                    state["quat"][gi], w_b[gi], self.gps_spec, None, normals=normals)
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
            ti = slice(None) if plan.truth is None else _epochs(k0, k1, *plan.truth) - k0
            bias_a = bias_a0 + _rows_at(f_b, k_a)
            bias_g = bias_g0 + _rows_at(w_b, k_g)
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
        """All pieces concatenated into one Log (for tests and small logs)."""
        return concat_pieces(list(self.pieces()))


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
    """:func:`insgps_cli.sim.generate.generate`'s log (same arguments) as a :class:`GeneratedLog`."""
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
