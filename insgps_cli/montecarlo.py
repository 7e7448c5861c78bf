"""Monte-Carlo campaigns and filter consistency (SPEC §8): NEES, NIS, RMS error against σ.

One run ``i`` = the generator with seed ``base_seed + i`` (one :class:`~insgps_cli.sim.setup.GenerationSetup`
for the whole campaign), then each selected estimator on that log with the resolved tuning. A run returns
plain numpy arrays and dicts (picklable, small):

* on a common time grid (``grid_rate`` Hz; the same epochs in every run): the error of each of the 15
  components (position N/E/D [m], velocity N/E/D [m/s], roll/pitch/yaw [rad], accelerometer bias x/y/z
  [m/s²], gyro bias x/y/z [rad/s]; estimate − truth) and the filter's σ of it (Euler-angle σ for the
  attitude, SPEC §5.8);
* at the update epochs (every fix the filter considered): the NEES in the state's own convention
  (SPEC §8: total and per block) with P after the update / reset, and the NIS with its dof;
* full-rate statistics: per component the sums of e² and (e/σ)² over every IMU epoch, the replay summary
  (:func:`insgps_cli.metrics.summarize`) and the errors at the last epoch.

A run or one estimator in it that fails (an exception, NaN/inf in the solution, the covariance or the
NEES, or an aided estimator whose position error exceeds ``divergence_m``) is returned as failed with
its seed and the reason; the campaign goes on. :func:`aggregate` averages in run order, so the numbers
do not depend on the order in which the executor finished the runs.

Executors (:func:`run_campaign`): in this process (``workers=1``), a local process pool (default), an
embedded ``dask.distributed.LocalCluster`` (``scheduler="local"``) or an existing Dask cluster
(``scheduler="tcp://HOST:PORT"``). Each run is a pure function of (setup, tuning, seed), so every
executor gives the same numbers.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from .sim.setup import GenerationSetup

#: the 15 components on the grid, their unit (internal SI) and their display unit and factor
COMPONENTS = ("pos_n", "pos_e", "pos_d", "vel_n", "vel_e", "vel_d", "roll", "pitch", "yaw",
              "ba_x", "ba_y", "ba_z", "bg_x", "bg_y", "bg_z")
GROUPS = (("position", "m", 1.0, ("n", "e", "d")), ("velocity", "m/s", 1.0, ("n", "e", "d")),
          ("attitude", "deg", 180.0 / math.pi, ("roll", "pitch", "yaw")),
          ("bias_accel", "m/s²", 1.0, ("x", "y", "z")),
          ("bias_gyro", "deg/h", 180.0 / math.pi * 3600.0, ("x", "y", "z")))
DISPLAY_UNIT = [g[1] for g in GROUPS for _ in range(3)]
DISPLAY_SCALE = np.array([g[2] for g in GROUPS for _ in range(3)])

#: NEES blocks (SPEC §8) in the error-state layout of SPEC §5.1 ("total": every state of the NEES;
#: the 21/27-state filters add their scale-factor and misalignment blocks, estimators/error_model.py)
NEES_BLOCKS = {"total": (0, 15), "position": (0, 3), "velocity": (3, 6), "attitude": (6, 9),
               "accel_bias": (9, 12), "gyro_bias": (12, 15), "gyro_scale": (15, 18), "accel_scale": (18, 21),
               "misalignment": (21, 27)}
#: a consistent filter: the time mean inside the N-run band and at least this fraction of epochs inside
MIN_FRACTION_INSIDE = 0.90
FAULT_KINDS = ("nan", "raise")
DEFAULT_DIVERGENCE_M = 1000.0


@dataclass(frozen=True)
class CampaignSpec:
    """Everything a run needs besides its index (sent once to each worker)."""

    setup: GenerationSetup
    estimators: tuple[str, ...] = ("ekf-closed",)
    tuning_preset: str | None = None      # None: physical (the generated log carries its sensor model)
    user_config: dict = field(default_factory=dict)   # the --config TOML tables
    config_path: str | None = None
    init_method: str | None = None        # None: truth
    base_seed: int = 1
    grid_rate: float = 1.0                # Hz, the common grid of the per-run series
    divergence_m: float = DEFAULT_DIVERGENCE_M    # 0 = no divergence check
    # "sample": with a truth initialisation, the initial position/velocity/attitude error of each run is
    # drawn from the filter's P0 (the Monte-Carlo convention: the initial estimate error is a random
    # variable of covariance P0); "none": every run starts exactly at the truth (the filter then looks
    # conservative until it has forgotten P0)
    init_error: str = "sample"
    # test hook: ((seed, kind), ...) with kind "nan" (one IMU sample of that run set to NaN: the
    # estimators then produce NaN and are recorded as failed) or "raise" (the run raises before the
    # estimators: recorded as failed with the exception)
    faults: tuple = ()

    def seed(self, i: int) -> int:
        return int(self.base_seed) + int(i)


def grid_times(spec: CampaignSpec) -> np.ndarray:
    """The common grid: every 1/grid_rate s from 0 over the log's span."""
    s = spec.setup
    n = int(math.floor(s.traj.duration * s.imu_rate + 1e-9))
    t_end = n / s.imu_rate
    step = 1.0 / spec.grid_rate
    return np.arange(0.0, t_end + 1e-9, step)


def resolve_config(spec: CampaignSpec, log):
    """(FilterConfig, resolved doc, preset name) for one run's log (physical tuning depends on the log)."""
    from . import config as cfgmod
    from .sim.generate import physical_tuning

    physical = lambda states, **kw: physical_tuning(log.meta, log.imu, states=states, **kw)  # noqa: E731
    doc, name = cfgmod.resolve(spec.tuning_preset, dict(spec.user_config), spec.config_path, physical)
    return cfgmod.to_si(doc), doc, name


# --------------------------------------------------------------------------------------------
# one run
def _inject(log, kind, seed):
    if kind == "raise":
        raise RuntimeError(f"injected failure (fault hook, seed {seed})")
    if kind == "nan":
        imu = log.imu
        k = len(imu.t) // 2
        dth = imu.dtheta.copy() if imu.dtheta is not None else None
        gyro = imu.gyro.copy()
        gyro[k] = np.nan
        if dth is not None:
            dth[k] = np.nan
        return dataclasses.replace(log, imu=dataclasses.replace(imu, gyro=gyro, dtheta=dth))
    raise ValueError(f"unknown fault kind {kind!r} (known: {', '.join(FAULT_KINDS)})")


INIT_ERRORS = ("sample", "none")
from .estimators.init import perturb_initial_state  # noqa: E402,F401 - moved there; the name stays here


def _first_bad_time(t, *arrays):
    bad = np.zeros(len(t), dtype=bool)
    for a in arrays:
        if a is None:
            continue
        a = np.asarray(a)
        bad |= ~np.isfinite(a.reshape(len(a), -1)).all(axis=1)
    return float(t[np.argmax(bad)]) if bad.any() else None


def _nees_blocks(es, res, log=None):
    """NEES per block at the update epochs, P after the update/reset (SPEC §8): ({block: (M,)}, t (M,),
    {block: dof}); the total over every state whose truth is known (metrics.state_errors: 15, or 21/27
    with the generator's scale factors and misalignments). With ``log``, an aiding state whose truth the
    generated log carries (the odometer scale factor, ``log.meta["odometer_scale"]``, estimated in
    ``res.extra``) joins the total and has a block of its own."""
    from .metrics import state_errors

    if res.p_update is None or not len(res.p_update) or es.bias_accel is None or es.bias_gyro is None:
        return None, None, None
    se = state_errors(es, res, full_p=True)
    if se is None:
        return None, None, None
    t, _, e, P = se
    dof = e.shape[1]
    cols = list(range(dof))
    blocks = {}
    for name, (a, b) in NEES_BLOCKS.items():
        if name == "total":
            b = dof
        if b <= dof:
            blocks[name] = list(range(a, b))
    states = ((res.meta or {}).get("aiding") or {}).get("states") or {}
    for name, col in states.items():
        truth = None if log is None else (log.meta or {}).get(name)
        est = (res.extra or {}).get(name)
        if truth is None or est is None or col >= P.shape[1]:
            continue
        ke = np.searchsorted(res.t, t - 1e-9)
        e = np.concatenate([e, (float(truth) - est[ke])[:, None]], axis=1)     # truth - estimate (s = s_hat + ds)
        blocks[name] = [len(cols)]
        cols.append(int(col))
        blocks["total"] = list(range(len(cols)))
    P = P[:, cols][:, :, cols]
    out = {}
    for name, bc in blocks.items():
        eb = e[:, bc]
        with np.errstate(all="ignore"):
            try:
                out[name] = np.einsum("ni,ni->n", eb, np.linalg.solve(P[:, bc][:, :, bc], eb[..., None])[..., 0])
            except np.linalg.LinAlgError:
                out[name] = np.full(len(eb), np.nan)
    return t.copy(), out, {name: len(bc) for name, bc in blocks.items()}


def _on_grid(t_grid, t, arr):
    """arr (N, k) sampled at t, placed on t_grid (exact epochs within 1 µs; NaN elsewhere)."""
    out = np.full((len(t_grid), arr.shape[1]), np.nan)
    idx = np.searchsorted(t, t_grid - 1e-6)
    ok = idx < len(t)
    ok[ok] &= np.abs(t[idx[ok]] - t_grid[ok]) < 1e-6
    out[ok] = arr[idx[ok]]
    return out


def _run_estimator(spec, name, log, cfg, init, t_grid):
    from . import estimators as est
    from . import metrics

    res = est.get(name)(log, cfg, init, name)
    bad = _first_bad_time(res.t, res.lat, res.lon, res.h, res.vel, res.quat)
    aided = res.innovations is not None
    if aided and spec.divergence_m > 0:
        # the earliest of the two events is the reason (a diverged filter often ends in NaN)
        m, tr = metrics.truth_at(log.truth, res.t)
        with np.errstate(invalid="ignore"):
            d = np.linalg.norm(metrics.position_error_ned(res.lat[m], res.lon[m], res.h[m], tr["lat"], tr["lon"],
                                                          tr["h"]), axis=1)
            over = np.flatnonzero(d > spec.divergence_m)
        if len(over) and (bad is None or res.t[m][over[0]] <= bad):
            k = int(over[0])
            return {"ok": False, "diverged": True,
                    "reason": f"diverged: position error {d[k]:.1f} m > {spec.divergence_m:g} m at t = {res.t[m][k]:.1f} s "
                    f"(max {np.nanmax(d):.4g} m" + (f"; NaN/inf from t = {bad:.1f} s)" if bad is not None else ")")}
    if bad is not None:
        return {"ok": False, "reason": f"NaN/inf in the navigation solution from t = {bad:.3f} s"}
    bad = _first_bad_time(res.t, res.sigma)
    if bad is not None:
        return {"ok": False, "reason": f"NaN/inf in the covariance from t = {bad:.3f} s"}
    es = metrics.error_series(res, log.truth)
    if es is None:
        return {"ok": False, "reason": "no overlap with the truth"}
    n = len(es.t)
    err = np.concatenate([es.pos, es.vel, es.att,
                          es.bias_accel if es.bias_accel is not None else np.full((n, 3), np.nan),
                          es.bias_gyro if es.bias_gyro is not None else np.full((n, 3), np.nan)], axis=1)
    nan3 = np.full((n, 3), np.nan)
    sig = np.concatenate([x if x is not None else nan3 for x in (es.sigma_pos, es.sigma_vel, es.sigma_att,
                                                                 es.sigma_bias_accel, es.sigma_bias_gyro)], axis=1)
    nees_t, nees, nees_dof = _nees_blocks(es, res, log)
    if nees is not None and not np.all(np.isfinite(nees["total"])):
        k = int(np.argmax(~np.isfinite(nees["total"])))
        return {"ok": False, "reason": f"NaN/inf NEES from t = {nees_t[k]:.3f} s (covariance not positive definite)"}
    out = {"ok": True, "err": _on_grid(t_grid, es.t, err), "sig": _on_grid(t_grid, es.t, sig),
           "final_err": err[-1].copy(), "final_sig": sig[-1].copy(), "final_t": float(es.t[-1])}
    with np.errstate(all="ignore"):
        z2 = (err / sig) ** 2
    out["full"] = {"n": np.sum(np.isfinite(err), axis=0).astype(np.int64), "sum_e2": np.nansum(err ** 2, axis=0),
                   "n_z": np.sum(np.isfinite(z2), axis=0).astype(np.int64), "sum_z2": np.nansum(z2, axis=0),
                   "max_abs": np.nanmax(np.abs(err), axis=0) if n else np.full(15, np.nan)}
    if nees is not None:
        out["nees_t"] = nees_t
        out["nees"] = nees
        out["nees_dof"] = nees_dof
    inn = res.innovations
    if inn is not None and len(inn.t):
        considered = np.isfinite(inn.nis)
        out["nis_t"] = np.asarray(inn.t, float)[considered]
        out["nis"] = np.asarray(inn.nis, float)[considered]
        out["nis_dof"] = np.asarray(inn.dof, float)[considered]
        out["fixes"] = {"available": int(len(inn.t)), "used": int(inn.accepted.sum()),
                        "rejected": int((considered & ~inn.accepted).sum())}
    s = metrics.summarize(res, es)
    out["summary"] = {k: s[k] for k in ("errors", "final_bias_error") if k in s}
    windows = outage_windows_of(spec)
    if windows:
        out["outages"] = metrics.window_drift(es.t, es.pos, windows, es.att)
    if "sigma_ratio_max" in res.meta:      # a smoother: its sigma against its forward pass's, max over epochs
        out["sigma_ratio_max"] = float(max(res.meta["sigma_ratio_max"]))
    return out


def outage_windows_of(spec: CampaignSpec) -> list[tuple[float, float]]:
    """The [start, end) GPS outage windows of the generated runs (--outage), cut at the run's end."""
    end = float(spec.setup.traj.duration)
    return [(float(a), min(float(a) + float(d), end)) for a, d in spec.setup.gps_spec.outages if a < end and d > 0]


def run_one(spec: CampaignSpec, i: int) -> dict:
    """Run ``i`` of the campaign: never raises (a failure is returned with its reason)."""
    t0 = time.perf_counter()
    seed = spec.seed(i)
    out = {"run": int(i), "seed": seed, "estimators": {}, "error": None}
    try:
        t_grid = grid_times(spec)
        log = spec.setup.generate(seed)
        for s, kind in spec.faults:
            if int(s) == seed:
                log = _inject(log, kind, seed)
        cfg, _, _ = resolve_config(spec, log)
        from .estimators.init import initial_state

        init = initial_state(log, cfg, spec.init_method or "truth")
        if spec.init_error == "sample" and init.method == "truth":
            init = perturb_initial_state(init, seed)
    except Exception as e:  # noqa: BLE001 - every failure is a result
        out["error"] = f"{type(e).__name__}: {e}"
        for n in spec.estimators:
            out["estimators"][n] = {"ok": False, "reason": out["error"]}
        out["wall_s"] = time.perf_counter() - t0
        return out
    for n in spec.estimators:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                out["estimators"][n] = _run_estimator(spec, n, log, cfg, init, t_grid)
        except Exception as e:  # noqa: BLE001
            out["estimators"][n] = {"ok": False, "reason": f"{type(e).__name__}: {e}"}
    out["wall_s"] = time.perf_counter() - t0
    return out


# --------------------------------------------------------------------------------------------
# executors
def warm_jit(spec: CampaignSpec) -> float:
    """Compile (or load from the numba cache) the kernels the campaign's estimators use, in this process,
    before any worker starts: workers then load the cached machine code instead of each compiling it
    (about 40 s cold). Returns the seconds spent."""
    from .estimators.ekf import use_jit

    t0 = time.perf_counter()
    if not use_jit():
        return 0.0
    from . import config
    from .estimators import get
    from .estimators.init import initial_state
    from .sim import gnss, sensors
    from .sim.generate import generate, physical_tuning
    from .sim.trajectory import scenario

    mag = dataclasses.replace(gnss.get_mag_preset("thesis"), rate=50.0) if "ogg" in spec.estimators else None
    log = generate(scenario("circle", duration=3.0), imu_rate=50, imu_spec=sensors.get_preset("tactical"),
                   preset_name="tactical", gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic",
                   mag_spec=mag, seed=0)
    cfg = config.to_si(config.resolve(None, {}, None, physical_tuning(log.meta, log.imu))[0])
    init = initial_state(log, cfg, "truth")
    for name in spec.estimators:
        try:
            get(name)(log, cfg, init, name)
        except Exception:  # noqa: BLE001 - the campaign itself reports the estimator's failure
            pass
    from ._metrics_kernel import warm   # the error series of every run

    warm()
    return time.perf_counter() - t0


def _mp_context():
    import multiprocessing as mp
    import threading

    # fork: the workers inherit the compiled kernels and the imports (no start-up cost); only from a
    # single-threaded parent on Linux, else spawn (the workers then load the numba cache)
    if sys.platform.startswith("linux") and "fork" in mp.get_all_start_methods() and threading.active_count() == 1:
        return mp.get_context("fork")
    return mp.get_context("spawn")


def _failed_run(spec, i, reason):
    return {"run": int(i), "seed": spec.seed(i), "error": reason, "wall_s": float("nan"),
            "estimators": {n: {"ok": False, "reason": reason} for n in spec.estimators}}


def run_campaign(spec: CampaignSpec, runs: int, *, workers: int | None = None, scheduler: str | None = None,
                 progress=None, warm: bool = True, info: dict | None = None) -> list[dict]:
    """Run ``runs`` runs and return their results sorted by run index.

    ``scheduler``: None = local process pool over ``workers`` processes (default os.cpu_count(); 1 = in
    this process), "local" = embedded dask LocalCluster (``workers`` worker processes, one thread each),
    an address (tcp://HOST:PORT) = an existing Dask cluster. ``progress(done, total)`` is called after each
    run. ``info`` (a dict) receives the executor description and timings."""
    from .errors import UsageError

    if runs < 1:
        raise UsageError(f"--runs must be at least 1, not {runs}")
    workers = int(workers or os.cpu_count() or 1)
    if workers < 1:
        raise UsageError(f"--workers must be at least 1, not {workers}")
    info = info if info is not None else {}
    info["warm_s"] = warm_jit(spec) if warm else 0.0
    t0 = time.perf_counter()
    done = [0]

    def tick():
        done[0] += 1
        if progress is not None:
            progress(done[0], runs)

    results: dict[int, dict] = {}
    if scheduler is None and (workers == 1 or runs == 1):
        info["executor"] = "in-process"
        for i in range(runs):
            results[i] = run_one(spec, i)
            tick()
    elif scheduler is None:
        from concurrent.futures import ProcessPoolExecutor, as_completed

        ctx = _mp_context()
        n = min(workers, runs)
        info["executor"] = f"process pool ({n} workers, {ctx.get_start_method()})"
        with ProcessPoolExecutor(max_workers=n, mp_context=ctx) as pool:
            futs = {pool.submit(run_one, spec, i): i for i in range(runs)}
            for f in as_completed(futs):
                i = futs[f]
                try:
                    results[i] = f.result()
                except Exception as e:  # noqa: BLE001 - e.g. a worker killed (out of memory)
                    results[i] = _failed_run(spec, i, f"worker: {type(e).__name__}: {e}")
                tick()
    else:
        results = _run_dask(spec, runs, workers, scheduler, tick, info)
    info["run_s"] = time.perf_counter() - t0
    return [results[i] for i in range(runs)]


def _run_dask(spec, runs, workers, scheduler, tick, info):
    from .errors import UsageError

    try:
        import logging

        from distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise UsageError("--scheduler needs dask.distributed: pip install 'insgps[dask]'") from None
    cluster = None
    results = {}
    if scheduler == "local":
        import dask

        # processes, one thread each (the kernels hold the GIL); on the loopback interface, no dashboard,
        # quiet logs (the scheduler's small HTTP server warns when its default port is taken: harmless);
        # the workers' statistical profiler (a stack sample every 10 ms) off: it slows GIL-bound runs down
        with warnings.catch_warnings(), dask.config.set({"distributed.worker.profile.enabled": False}):
            warnings.filterwarnings("ignore", message="Port .* is already in use")
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                                   dashboard_address=None, silence_logs=logging.ERROR)
        client = Client(cluster)
        info["executor"] = f"dask LocalCluster ({workers} worker processes)"
    else:
        if "://" not in scheduler:
            raise UsageError(f"--scheduler: '{scheduler}' is neither 'local' nor an address like tcp://HOST:PORT")
        try:
            client = Client(scheduler)      # connect timeout: dask's distributed.comm.timeouts.connect
        except (OSError, TimeoutError) as e:
            raise UsageError(f"--scheduler: cannot connect to the Dask scheduler at {scheduler}: {e}") from None
        nw = len(client.scheduler_info(n_workers=-1).get("workers", {})) if _accepts_n_workers(client) else \
            len(client.scheduler_info().get("workers", {}))
        info["executor"] = f"dask cluster at {scheduler} ({nw} workers)"
    try:
        fspec = client.scatter(spec, broadcast=True)
        futs = {client.submit(run_one, fspec, i, pure=False): i for i in range(runs)}
        for f in as_completed(list(futs)):
            i = futs[f]
            try:
                results[i] = f.result()
            except Exception as e:  # noqa: BLE001 - a worker lost, a task that could not be unpickled...
                results[i] = _failed_run(spec, i, f"dask: {type(e).__name__}: {e}")
            f.release()
            tick()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return results


def _accepts_n_workers(client) -> bool:
    import inspect

    try:
        return "n_workers" in inspect.signature(client.scheduler_info).parameters
    except (TypeError, ValueError):
        return False


# --------------------------------------------------------------------------------------------
# aggregation
def chi2_band(dof, n_avg=1, p=0.95):
    from .metrics import chi2_band as band

    return band(dof, n_avg, p)


def _stack_on_times(items, key_t, key_v):
    """[(t (M,), v (M,))...] per run -> (times (K,), values (R, K) NaN where a run has no value)."""
    ts = [np.round(np.asarray(it[key_t]) * 1e9).astype(np.int64) for it in items]
    allt = np.unique(np.concatenate(ts)) if ts else np.zeros(0, np.int64)
    out = np.full((len(items), len(allt)), np.nan)
    for r, (t, it) in enumerate(zip(ts, items)):
        v = key_v(it)
        idx = np.searchsorted(allt, t)
        out[r, idx] = v
    return allt / 1e9, out


def _consistency(values, dof):
    """Run average per epoch of chi2(dof) statistics (R runs x K epochs, NaN = absent) against the
    two-sided 95 % band of an N-run average (N = runs present at that epoch)."""
    from . import chisq

    cnt = np.sum(np.isfinite(values), axis=0)
    keep = cnt > 0
    values, cnt = values[:, keep], cnt[keep]
    dof = np.broadcast_to(np.asarray(dof, float), values.shape)
    dof_e = np.nanmean(np.where(np.isfinite(values), dof, np.nan), axis=0) if values.size else np.zeros(0)
    avg = np.nanmean(values, axis=0) if values.size else np.zeros(0)
    lo = chisq.ppf(0.025, dof_e * cnt) / cnt
    hi = chisq.ppf(0.975, dof_e * cnt) / cnt
    if not len(avg):
        return None, keep, None
    n_runs = int(cnt.max())
    d = float(np.mean(dof_e))
    band = chi2_band(d, n_runs)
    k = len(avg)
    tm = float(np.mean(avg))
    stats = {"dof": d, "runs": n_runs, "epochs": int(k), "time_mean": tm, "band": list(band),
             "fraction_inside": float(np.mean((avg >= lo) & (avg <= hi))),
             "fraction_above": float(np.mean(avg > hi)), "fraction_below": float(np.mean(avg < lo)),
             "mean_inside_band": bool(band[0] <= tm <= band[1]),
             # for information: the band of the mean over all N*K values (tight: the epochs are correlated)
             "band_time_mean": list(chi2_band(d, n_runs * k)),
             "median": float(np.median(avg)), "max": float(np.max(avg))}
    return stats, keep, (avg, lo, hi)


def _side(st):
    """'in' / 'high' / 'low' of one statistic (None when absent)."""
    if st is None:
        return None
    lo, hi = st["band"]
    if st["mean_inside_band"] and st["fraction_inside"] >= MIN_FRACTION_INSIDE:
        return "in"
    if st["time_mean"] > hi:
        return "high"
    if st["time_mean"] < lo:
        return "low"
    # mean inside, too few epochs inside: the side with clearly more epochs out, else both
    above, below = st["fraction_above"], st["fraction_below"]
    if above >= 2 * below:
        return "high"
    if below >= 2 * above:
        return "low"
    return "both"


def verdict(nees_total, nis):
    """(verdict, reason): consistent when the time mean of the run-averaged NEES is inside the N-run
    95 % band and at least MIN_FRACTION_INSIDE of the epochs are inside it, and the same for the NIS.
    Otherwise a statistic is high (its time mean above the band, or epochs out mostly above: at least
    twice as many above as below) or low (the reverse): optimistic (P too small, overconfident) when
    high, conservative when low, inconsistent when one is high and the other low, or when epochs fall
    out on both sides alike (e.g. conservative early in the run, optimistic late)."""
    parts = []
    for label, st in (("NEES", nees_total), ("NIS", nis)):
        if st is not None:
            parts.append(f"{label} {st['time_mean']:.3g} (band [{st['band'][0]:.2f}, {st['band'][1]:.2f}] for "
                         f"N={st['runs']}), {100 * st['fraction_inside']:.0f}% of epochs inside "
                         f"({100 * st['fraction_above']:.0f}% above, {100 * st['fraction_below']:.0f}% below)")
    sides = {s for s in (_side(nees_total), _side(nis)) if s is not None}
    if not sides:
        return "n/a", "no NEES or NIS (the estimator has no covariance updates)"
    if sides == {"in"}:
        v = "consistent"
    elif "both" in sides or ("high" in sides and "low" in sides):
        v = "inconsistent"
    elif "high" in sides:
        v = "optimistic"
    else:
        v = "conservative"
    need = f"consistent needs the time mean inside the band and >= {100 * MIN_FRACTION_INSIDE:.0f}% of epochs inside"
    return v, "; ".join(parts) + f" ({need})"


def aggregate(spec: CampaignSpec, results: list[dict], keep_runs: int = 5) -> tuple[dict, dict]:
    """(summary, series): the per-estimator aggregates (JSON-ready numbers) and the time series for the
    recording (numpy). Runs are combined in run order."""
    results = sorted(results, key=lambda r: r["run"])
    t_grid = grid_times(spec)
    summary = {"runs": len(results), "base_seed": int(spec.base_seed), "estimators": [], "failed": []}
    series = {"grid_t": t_grid, "estimators": {}}
    for r in results:
        for n, e in r["estimators"].items():
            if not e.get("ok"):
                summary["failed"].append({"run": r["run"], "seed": r["seed"], "estimator": n, "reason": e["reason"]})
    for n in spec.estimators:
        ok = [(r["run"], r["seed"], r["estimators"][n]) for r in results if r["estimators"].get(n, {}).get("ok")]
        s = {"estimator": n, "runs_ok": len(ok), "runs_failed": len(results) - len(ok),
             "diverged": sum(1 for r in results if r["estimators"].get(n, {}).get("diverged"))}
        ser = {}
        if not ok:
            s["verdict"], s["verdict_reason"] = "no successful run", "every run failed (see failed)"
            summary["estimators"].append(s)
            series["estimators"][n] = ser
            continue
        items = [e for _, _, e in ok]
        # --- NEES per block
        nees_stats = {}
        if all("nees" in e for e in items):
            ser["nees"] = {}
            dof = items[0].get("nees_dof") or {b: c - a for b, (a, c) in NEES_BLOCKS.items()}
            for b in [b for b in dof if all(b in e["nees"] for e in items)]:
                t, v = _stack_on_times(items, "nees_t", lambda e, b=b: e["nees"][b])
                st, keep, arr = _consistency(v, dof[b])
                if st is not None:
                    nees_stats[b] = st
                    ser["nees"][b] = (t[keep], *arr)
            s["nees"] = nees_stats
        # --- NIS
        nis_st = None
        if all("nis" in e for e in items):
            t, v = _stack_on_times(items, "nis_t", lambda e: e["nis"])
            _, dof = _stack_on_times(items, "nis_t", lambda e: e["nis_dof"])
            nis_st, keep, arr = _consistency(v, np.where(np.isfinite(dof), dof, 0.0))
            if nis_st is not None:
                s["nis"] = nis_st
                ser["nis"] = (t[keep], *arr)
            s["fixes"] = {k: int(sum(e["fixes"][k] for e in items)) for k in ("available", "used", "rejected")}
        s["verdict"], s["verdict_reason"] = verdict(nees_stats.get("total"), nis_st)
        if all("sigma_ratio_max" in e for e in items):
            # smoothed sigma / forward sigma, the largest over every epoch, state and run (<= 1 expected)
            s["sigma_ratio_max"] = max(e["sigma_ratio_max"] for e in items)
        s["blocks"] = {b: _side(st) for b, st in nees_stats.items()}
        # --- RMS over runs against the mean sigma, per component, on the grid
        err = np.stack([e["err"] for e in items])      # (R, G, 15)
        sig = np.stack([e["sig"] for e in items])
        with np.errstate(all="ignore"):
            cnt = np.sum(np.isfinite(err), axis=0)
            rms = np.sqrt(np.nanmean(err ** 2, axis=0)) if len(items) else None
            msig = np.nanmean(sig, axis=0)
            ratio = rms / msig
        comps = {}
        full = {k: sum(e["full"][k] for e in items) for k in ("n", "sum_e2", "n_z", "sum_z2")}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            for j, c in enumerate(COMPONENTS):
                sc = DISPLAY_SCALE[j]
                valid = cnt[:, j] > 0
                rj = np.where(valid, rms[:, j], np.nan)
                has_sig = np.any(np.isfinite(msig[:, j]))
                comps[c] = {
                    "unit": DISPLAY_UNIT[j],
                    "rms_error": _f(np.nanmean(rj) * sc),
                    "mean_sigma": _f(np.nanmean(msig[:, j]) * sc) if has_sig else None,
                    "ratio": _f(np.nanmean(ratio[:, j])) if has_sig else None,
                    "final_rms_error": _f(_last(rj) * sc), "final_mean_sigma": _f(_last(msig[:, j]) * sc)
                    if has_sig else None,
                    "full_rate_rms_error": _f(math.sqrt(full["sum_e2"][j] / full["n"][j]) * sc)
                    if full["n"][j] else None,
                    "full_rate_rms_normalized": _f(math.sqrt(full["sum_z2"][j] / full["n_z"][j]))
                    if full["n_z"][j] else None,
                }
            s["components"] = comps
            # --- final bias errors (last epoch of each run): RMS over runs vs mean sigma
            fe = np.stack([e["final_err"] for e in items])
            fs = np.stack([e["final_sig"] for e in items])
            fb = {}
            for j in range(9, 15):
                sc = DISPLAY_SCALE[j]
                col = fe[:, j]
                if not np.any(np.isfinite(col)):
                    continue
                r_ = math.sqrt(float(np.nanmean(col ** 2)))
                ms = float(np.nanmean(fs[:, j])) if np.any(np.isfinite(fs[:, j])) else None
                fb[COMPONENTS[j]] = {"unit": DISPLAY_UNIT[j], "rms_error": _f(r_ * sc),
                                     "mean_error": _f(float(np.nanmean(col)) * sc),
                                     "mean_sigma": _f(ms * sc) if ms else None,
                                     "ratio": _f(r_ / ms) if ms else None}
            s["final_bias_error"] = fb
        if all("outages" in e for e in items):
            # the KF-GINS Table 2 statistic over the outages of every successful run, pooled
            from .metrics import kfgins_table2

            s["outages"] = kfgins_table2([w for e in items for w in e["outages"]])
        from .metrics import time_mean_band

        per_run_band = {run: time_mean_band(e["nees"]["total"], (e.get("nees_dof") or {}).get("total", 15)) for run, _, e in ok
                        if "nees" in e and len(e["nees"]["total"])}
        inside = [bool(b[0] <= float(np.mean(e["nees"]["total"])) <= b[1]) for run, _, e in ok
                  if (b := per_run_band.get(run)) is not None]
        if inside:
            # each run's own single-run test (replay's NEES line): a consistent campaign's runs mostly pass it
            s["nees_runs_inside_own_band"] = {"inside": int(sum(inside)), "runs": len(inside)}
        s["per_run"] = [{"run": run, "seed": seed,
                         "nees_mean": _f(np.mean(e["nees"]["total"])) if "nees" in e else None,
                         "nees_band": [_f(x) for x in per_run_band[run][:2]] if run in per_run_band else None,
                         "nees_effective_samples": _f(per_run_band[run][2]) if run in per_run_band else None,
                         "nees_epochs": int(len(e["nees"]["total"])) if "nees" in e else None,
                         "nis_mean": _f(np.mean(e["nis"])) if "nis" in e and len(e["nis"]) else None,
                         "position_rms_3d_m": _f(math.sqrt(float(np.sum(e["full"]["sum_e2"][:3]) /
                                                                 max(int(e["full"]["n"][0]), 1))))}
                        for run, seed, e in ok]
        ser.update({"rms": rms, "mean_sigma": msig,
                    "runs": np.stack([e["err"] for e in items[:keep_runs]]),
                    "run_seeds": [seed for _, seed, _ in ok[:keep_runs]]})
        summary["estimators"].append(s)
        series["estimators"][n] = ser
    return summary, series


def _last(col):
    ok = np.flatnonzero(np.isfinite(col))
    return float(col[ok[-1]]) if len(ok) else float("nan")


def _f(x):
    x = float(x)
    return x if math.isfinite(x) else None


def run_and_aggregate(spec, runs, **kw):
    """:func:`run_campaign` then :func:`aggregate`: (summary, series, results)."""
    info = kw.pop("info", None)
    if info is None:
        info = {}
    results = run_campaign(spec, runs, info=info, **kw)
    summary, series = aggregate(spec, results)
    summary["executor"] = info.get("executor")
    return summary, series, results
