"""Loosely coupled 15-state error-state EKF (SPEC §5) in three modes.

* ``closed``: after each GPS update the estimated errors are fed back into the navigation state
  and the bias estimates, and reset (SPEC §5.6).
* ``open``: the INS runs on IMU data compensated with the fixed initial bias estimate and is never
  corrected; the filter carries the total INS error and the output is INS - dx (SPEC §5.5).
* ``none``: free strapdown navigation with the covariance propagated (the ``ins`` estimator): its
  sigma envelopes show how fast a free INS of this grade drifts.

Per-sample work runs in one loop over preallocated arrays, :func:`._ekf_kernel.run_chunk`, written
once: compiled by numba (imported lazily) by default, or the same function run as plain Python
(``INSGPS_NO_JIT=1`` or ``jit=False``; slow, for debugging). The covariance
is propagated at every IMU step, or with ``[filter] covariance_step`` > 0 once per step of that length
(and always before an update) with the accumulated transition Phi = Phi_k ... Phi_1 and the summed
noise S = sum G Qc G^T dt.
"""

from __future__ import annotations

import math
import os
import sys
import time

import numpy as np

from .. import chisq, earth, rotation
from ..config import FilterConfig
from ..log import Log
from .base import Innovations, InitialState, Result

MODES = ("closed", "open", "none")


def use_jit() -> bool:
    """True when the compiled kernel is used: numba importable and INSGPS_NO_JIT not set."""
    if os.environ.get("INSGPS_NO_JIT", "") not in ("", "0"):
        return False
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


#: the modules of the compiled kernels (their numba dispatchers count cache misses)
KERNEL_MODULES = ("insgps_cli.estimators._ekf_kernel", "insgps_cli.estimators._rts_kernel", "insgps_cli.estimators._ogg_kernel",
                  "insgps_cli._metrics_kernel", "insgps_cli.aiding._update_kernel")


def jit_compiled_here() -> bool:
    """True when a kernel of :data:`KERNEL_MODULES` was compiled in this process (not loaded from
    numba's cache): a cold JIT cache, or none usable; LLVM then holds its compile memory."""
    for name in KERNEL_MODULES:
        mod = sys.modules.get(name)
        for obj in vars(mod).values() if mod is not None else ():
            stats = getattr(obj, "stats", None)
            if stats is not None and getattr(stats, "cache_misses", None):
                return True
    return False


def on_first_compile(callback) -> None:
    """Call ``callback()`` once in this process, when numba starts to compile a function: numba fires
    its ``numba:compile`` event only after the lookup in its cache missed (a fresh install, a changed
    kernel, another machine), never for a kernel loaded from the cache. Does nothing without numba."""
    if not use_jit():
        return
    import threading

    from numba.core import event

    lock, fired = threading.Lock(), []

    class _First(event.Listener):
        def on_start(self, ev):
            with lock:
                if fired:
                    return
                fired.append(True)
            callback()

        def on_end(self, ev):
            pass

    event.register("numba:compile", _First())


def run_filter(log: Log, cfg: FilterConfig, init: InitialState, mode: str, name: str, progress=None,
               jit: bool | None = None, store: dict | None = None) -> Result:
    """Run the filter over the log. ``jit``: None = compiled when numba is available (see :func:`use_jit`),
    False = the same kernel run as plain Python (slow; debugging), True = compiled (fails without numba).
    ``store`` (closed loop, for the RTS smoother of :mod:`.rts`): a dict with ``ck_every`` (> 0) and
    ``alloc(shape)`` (returns a float64 array, in memory or in a temporary file); receives ``ck_p``
    (N // ck_every + 1, 15, 15) = P every ck_every epochs, ``r_pm`` (M, 15, 15) and ``r_dx`` (M, 15) =
    each accepted fix's prior P and correction dx (M = fixes after the init time), the per-fix arrays of
    the run (``p_upd``, ``p_upd_t``, ``ok``) and the inputs (``t``, ``dv``, ``k0``). With ``store`` the
    gate recovery (gps.gate_reset_after) uses the fix with its prior P instead of inflating P first:
    the attitude congruence is no positive semi-definite process noise, and the smoother's model must
    be linear-Gaussian (docs/rts.md)."""
    if mode not in MODES:
        raise ValueError(mode)
    if jit is None:
        jit = use_jit()
    imu = log.imu
    t_all = imu.t
    dth_all, dv_all = imu.increments()
    k0 = int(np.searchsorted(t_all, init.t - 1e-9))    # first sample at or after the init time
    t = np.ascontiguousarray(t_all[k0:], dtype=float)
    n = len(t)
    th = np.ascontiguousarray(dth_all[k0:], dtype=float)
    vv = np.ascontiguousarray(dv_all[k0:], dtype=float)

    # outputs, preallocated once; the kernels write row k at IMU epoch t[k]
    o = {"lat": np.empty(n), "lon": np.empty(n), "h": np.empty(n), "vel": np.empty((n, 3)), "quat": np.empty((n, 4)),
         "sig": np.empty((n, 15)), "catt": np.empty((n, 3, 3)), "ba": np.empty((n, 3)), "bg": np.empty((n, 3)),
         "dx": np.zeros((n, 15)) if mode == "open" else None,
         "ck_every": 0, "ck_p": np.zeros((1, 15, 15)), "r_pm": np.zeros((1, 15, 15)), "r_dx": np.zeros((1, 15))}

    s0 = init.nav_tuple()
    ba = np.array(init.bias_accel, dtype=float)
    bg = np.array(init.bias_gyro, dtype=float)
    P = np.diag(np.asarray(init.sigma, dtype=float) ** 2)
    o["lat"][0], o["lon"][0], o["h"][0] = s0[0], s0[1], s0[2]
    o["vel"][0], o["quat"][0] = s0[3:6], s0[6:10]
    o["sig"][0] = np.sqrt(np.diag(P))
    o["catt"][0] = P[6:9, 6:9]
    o["ba"][0], o["bg"][0] = ba, bg

    # GPS fixes to use (after the init time)
    gps = log.gps if mode != "none" else None
    fx = {"pcov": None, "vcov": None}
    if gps is not None and len(gps):
        gm = gps.t > init.t + 1e-9
        fx["t"], fx["lat"], fx["lon"], fx["h"] = gps.t[gm], gps.lat[gm], gps.lon[gm], gps.h[gm]
        fx["vel"] = gps.vel[gm] if (gps.vel is not None and cfg.use_velocity) else np.full((int(gm.sum()), 3), np.nan)
        if gps.pos_cov is not None and cfg.use_receiver_cov:
            fx["pcov"] = floor_covariance(gps.pos_cov[gm], getattr(cfg, "min_sigma_pos", None))
        if gps.vel_cov is not None and cfg.use_receiver_cov:
            fx["vcov"] = floor_covariance(gps.vel_cov[gm], getattr(cfg, "min_sigma_vel", None))
    else:
        fx["t"] = fx["lat"] = fx["lon"] = fx["h"] = np.empty(0)
        fx["vel"] = np.empty((0, 3))
    m_fix = len(fx["t"])
    if store is not None:
        if mode != "closed" or not store["ck_every"] > 0:
            raise ValueError("store: closed loop and ck_every > 0 only")
        every = o["ck_every"] = int(store["ck_every"])
        o["ck_p"] = store["ck_p"] = store["alloc"]((n // every + 1, 15, 15))
        o["r_pm"] = store["r_pm"] = store["alloc"]((max(m_fix, 1), 15, 15))
        o["r_dx"] = store["r_dx"] = store["alloc"]((max(m_fix, 1), 15))
        o["ck_p"][0] = P
    inn = {"nu": np.full((m_fix, 6), np.nan), "s": np.full((m_fix, 6), np.nan), "nis": np.full(m_fix, np.nan),
           "dof": np.zeros(m_fix, dtype=np.int64), "ok": np.zeros(m_fix, dtype=bool),
           "p": np.empty((m_fix, 15, 15)), "pt": np.full(m_fix, np.nan), "re": np.zeros(m_fix, dtype=np.int64)}
    cov_step = float(getattr(cfg, "covariance_step", 0.0) or 0.0)
    aid = _aiding_schedule(log, cfg, t, k0, mode, cov_step, store)
    args = (t, th, vv, imu, k0, s0, ba, bg, P, fx, inn, o, cfg, mode, cov_step, progress)
    kernel = "numba" if jit else "python"
    _run(*args, jit, aid=aid)
    if progress is not None:
        progress(n, n)
    if store is not None:
        store.update(p_upd=inn["p"], p_upd_t=inn["pt"], ok=inn["ok"], t=t, dv=vv, k0=k0)

    lat, lon, h, vel, quat, ba_hist, bg_hist = o["lat"], o["lon"], o["h"], o["vel"], o["quat"], o["ba"], o["bg"]
    if mode == "open":
        dx_hist = o["dx"]
        lat, lon, h, vel, quat = correct_open_loop(lat, lon, h, vel, quat, dx_hist)
        ba_hist += dx_hist[:, 9:12]
        bg_hist += dx_hist[:, 12:15]
        o["dx"] = dx_hist = None
    inn_ok, inn_nis = inn["ok"], inn["nis"]
    fixes_used = int(inn_ok.sum())
    aid_meta = None
    if aid is not None:
        from ..aiding.runner import summary as aiding_summary

        aid_rec = aid.records()
        aid_meta = {"sources": list(cfg.aiding.sources), "records": aid_rec,
                    "still": None if aid.still is None else still_intervals(t, aid.still),
                    "summary": aiding_summary(aid_rec, aid.still)}
    innovations = Innovations(t=fx["t"], nu=inn["nu"], s_diag=inn["s"], nis=inn_nis, dof=inn["dof"], accepted=inn_ok,
                              reanchor=inn["re"])
    considered = ~np.isnan(inn_nis)
    return Result(
        name=name, t=t, lat=lat, lon=lon, h=h, vel=vel, quat=quat, bias_accel=ba_hist, bias_gyro=bg_hist,
        sigma=o["sig"], cov_att=o["catt"], innovations=innovations if mode != "none" else None,
        p_update_t=inn["pt"][considered], p_update=inn["p"][considered],
        meta={"mode": mode, "fixes_used": fixes_used, "fixes_rejected": int((considered & ~inn_ok).sum()),
              "fixes_available": m_fix, "init": init.method, "init_note": init.note,
              "q_discretization": cfg.q_discretization, "mechanization": cfg.mechanization,
              "covariance_step": cov_step, "kernel": kernel, "reanchors": reanchor_events(innovations),
              "aiding": aid_meta})


def still_intervals(t, still) -> np.ndarray:
    """The standstill detector's decisions as intervals (K, 2) [start, end] of the epochs t."""
    d = np.diff(np.concatenate([[0], np.asarray(still, dtype=np.int8), [0]]))
    a, b = np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1
    return np.column_stack([t[a], t[b]]) if len(a) else np.empty((0, 2))


def _aiding_schedule(log, cfg, t, k0, mode, cov_step, store):
    """The aiding schedule of this run (insgps_cli.aiding.runner), None without aiding sources or
    for the free INS."""
    acfg = getattr(cfg, "aiding", None)
    if acfg is None or not acfg.sources or mode == "none":
        return None
    from ..errors import UsageError

    if store is not None:
        raise UsageError("--aiding: the RTS smoother (ekf-rts) does not take aiding updates yet; run ekf-closed")
    if cov_step > 0:
        raise UsageError("--aiding needs [filter] covariance_step = 0 (P propagated at every IMU sample)")
    if "odometer" in acfg.sources and (log.odometer is None or not len(log.odometer.t)):
        raise UsageError(f"{log.name}: --aiding odometer, but the log has no odometer stream")
    from ..aiding.runner import Schedule
    from . import _ekf_kernel as kn

    return Schedule(log, acfg, t, k0, feedback=mode == "closed", reset=kn._feedback, gps_sigma_vel=cfg.gps_sigma_vel)


def reanchor_events(inn: Innovations) -> list[dict]:
    """The fixes that re-anchored the filter: time, kind ("drift": the INS had drifted; "jump": the
    GNSS jumped further than the INS can drift), the fixes rejected just before, the time since the
    last accepted fix, and the horizontal innovation (solution - fix) [m]."""
    from ._ekf_kernel import _consecutive_rejections

    out = []
    if inn.reanchor is None:
        return out
    for j in np.flatnonzero(inn.reanchor):
        n = _consecutive_rejections(inn.accepted, inn.nis, int(j), 1 << 30)
        i = int(j) - n - 1
        while i >= 0 and not inn.accepted[i]:
            i -= 1
        out.append({"t": float(inn.t[j]), "kind": "jump" if inn.reanchor[j] == 2 else "drift", "rejected_before": n,
                    "first_rejected_t": float(inn.t[j - n]) if n else float(inn.t[j]),
                    "since_accepted_s": float(inn.t[j] - inn.t[i]) if i >= 0 else None,
                    "innovation_m": float(np.hypot(inn.nu[j, 0], inn.nu[j, 1]))})
    return out


def floor_covariance(cov, floor):
    """Receiver covariances (M, 3, 3) with each sigma raised to at least ``floor`` (3,): rows and
    columns scaled by max(sigma, floor)/sigma, so the correlations are kept. NaN rows stay NaN."""
    if floor is None or not np.any(np.asarray(floor) > 0):
        return cov
    floor = np.asarray(floor, dtype=float)
    d = np.sqrt(np.maximum(np.diagonal(cov, axis1=1, axis2=2), 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.where(d > 0, np.maximum(d, floor) / d, 1.0)
    out = cov * f[:, :, None] * f[:, None, :]
    zero = (d == 0) & (floor > 0)
    if zero.any():
        i, a = np.nonzero(zero)
        out[i, a, a] = floor[a] ** 2
    return out


def reanchor_message(name: str, ev: dict) -> str:
    """One line for a re-anchoring (an event of :func:`reanchor_events`)."""
    since = ev["since_accepted_s"]
    since_txt = "since the start" if since is None else f"in the {since:.2f} s since the last accepted fix"
    rej = ev["rejected_before"]
    rej_txt = f"after {rej} fix{'es' if rej != 1 else ''} rejected by the gate from t={ev['first_rejected_t']:.2f} s"
    if ev["kind"] == "jump":
        return (f"{name}: GNSS position jump at t={ev['first_rejected_t']:.2f} s: the fixes are "
                f"{ev['innovation_m']:.1f} m from the solution, further than the INS can drift {since_txt}; the filter "
                f"re-anchored on them (position only) at t={ev['t']:.2f} s {rej_txt}: check the receiver and antenna, "
                "or keep the fixes out ([gps] gate_reset_after = 0 never re-anchors)")
    return (f"{name}: re-anchored on the GNSS at t={ev['t']:.2f} s {rej_txt}: the solution was "
            f"{ev['innovation_m']:.2f} m from the fixes (the INS drifted {since_txt} further than its covariance "
            "allowed; position, velocity and attitude covariance scaled up)")


def _gates(cfg):
    """chi-square gate per number of components used (index 0..6), then [7] = the number of consecutive
    agreeing rejected fixes that re-anchor the filter (0 = never; gps.gate_reset_after) and [8] = the
    time [s] after which a run of rejections re-anchors it even when they disagree (0 = never;
    gps.reanchor_timeout); see :func:`._ekf_kernel._reanchor_kind`."""
    g = [chisq.ppf(cfg.gate_probability, m) if (cfg.gate_probability > 0 and m > 0) else np.inf for m in range(7)]
    return np.array(g + [float(getattr(cfg, "gate_reset_after", 0) or 0),
                         float(getattr(cfg, "reanchor_timeout", 0.0) or 0.0)])


_CHUNK = 1 << 16


def _run(t, th, vv, imu, k0, s0, ba, bg, P, fx, inn, o, cfg, mode, cov_step, progress, jit, aid=None):
    """The loop of :mod:`._ekf_kernel` in chunks (progress between them); compiled, or as plain Python.
    With ``aid`` (an aiding schedule, insgps_cli.aiding.runner) a chunk also ends at each aiding
    epoch, where the aiding updates are applied to the state arrays and the epoch's outputs rewritten."""
    from .. import _jit
    from . import _ekf_kernel as kn

    if jit and not _jit.kernel_compiler_available():
        raise RuntimeError("jit=True but numba is not importable")
    run_chunk = kn.run_chunk if jit else _jit.pure(kn.run_chunk)

    n = len(t)
    m_fix = len(fx["t"])
    alg = kn.ALG_B if cfg.mechanization == "B" else (kn.ALG_A_INST if imu.sampling == "instantaneous" else kn.ALG_A_AVG)
    if alg == kn.ALG_A_INST:
        gy = np.ascontiguousarray(imu.gyro[k0:], dtype=float)
        ac = np.ascontiguousarray(imu.accel[k0:], dtype=float)
    else:
        gy = ac = np.zeros((1, 3))
    c = np.ascontiguousarray
    g_vel = c(fx["vel"], dtype=float)
    use_pcov, use_vcov = fx["pcov"] is not None, fx["vcov"] is not None
    g_pcov = c(fx["pcov"], dtype=float) if use_pcov else np.zeros((m_fix, 3, 3))
    g_vcov = c(fx["vcov"], dtype=float) if use_vcov else np.zeros((m_fix, 3, 3))
    r_default = np.concatenate([cfg.gps_sigma_pos, cfg.gps_sigma_vel]).astype(float) ** 2
    fa = np.array([0.0 if math.isinf(x) else -1.0 / x for x in cfg.tau_accel])
    fg = np.array([0.0 if math.isinf(x) else -1.0 / x for x in cfg.tau_gyro])
    v3 = lambda x: np.array(x, dtype=float).reshape(3)  # noqa: E731
    mode_i = {"closed": kn.MODE_CLOSED, "open": kn.MODE_OPEN, "none": kn.MODE_NONE}[mode]
    s = np.array(s0, dtype=float)
    ba, bg, P = ba.copy(), bg.copy(), c(P, dtype=float).copy()
    dx, prev = np.zeros(15), np.zeros(6)
    Phi, S_acc, F1, F, Sg, M = (np.zeros((15, 15)) for _ in range(6))
    ist, xst = np.zeros(3, dtype=np.int64), np.zeros(2)
    o_dx = o["dx"] if o["dx"] is not None else np.zeros((1, 15))
    fixed = (mode_i, alg, t, th, vv, gy, ac,
             c(fx["t"], dtype=float), c(fx["lat"], dtype=float), c(fx["lon"], dtype=float),
             c(fx["h"], dtype=float), g_vel, g_pcov, g_vcov, use_pcov, use_vcov, r_default, _gates(cfg),
             v3(cfg.lever_arm), v3(cfg.q_accel), v3(cfg.q_gyro), v3(cfg.q_bias_accel), v3(cfg.q_bias_gyro),
             fa, fg, cfg.q_discretization != "first", cov_step,
             s, ba, bg, P, dx, prev, Phi, S_acc, F1, ist, xst, F, Sg, M, kn.F_PTR, kn.F_COL,
             o["lat"], o["lon"], o["h"], o["vel"], o["quat"], o["sig"], o["catt"], o["ba"], o["bg"], o_dx,
             inn["nu"], inn["s"], inn["nis"], inn["dof"], inn["ok"], inn["p"], inn["pt"],
             o["ck_every"], o["ck_p"], o["r_pm"], o["r_dx"], inn["re"])
    k = 1
    epochs = aid.epochs if aid is not None else np.empty(0, dtype=np.int64)
    ei = int(np.searchsorted(epochs, 1))
    last_report = time.monotonic()
    while k < n:
        k_end = min(n, k + _CHUNK)
        at = -1
        if ei < len(epochs) and epochs[ei] < k_end:
            at = int(epochs[ei])
            k_end = at + 1
            ei += 1
        run_chunk(k, k_end, *fixed)
        if at >= 0:
            dt = t[at] - t[at - 1]
            if dt > 0:
                aid.apply(at, s, ba, bg, P, dx, prev[0:3] / dt)
                _write_epoch(o, at, s, ba, bg, P, dx)
        k = k_end
        if progress is not None and k < n and (at < 0 or time.monotonic() - last_report > 0.2):
            progress(k, n)
            last_report = time.monotonic()


def _write_epoch(o, k, s, ba, bg, P, dx):
    """Row k of the outputs from the state arrays (after an aiding update at that epoch)."""
    o["lat"][k], o["lon"][k], o["h"][k] = s[0], s[1], s[2]
    o["vel"][k], o["quat"][k] = s[3:6], s[6:10]
    o["ba"][k], o["bg"][k] = ba, bg
    m = o["sig"].shape[1]
    o["sig"][k] = np.sqrt(np.maximum(np.diag(P)[:m], 0.0))
    o["catt"][k] = P[6:9, 6:9]
    if o["dx"] is not None:
        o["dx"][k] = dx[:o["dx"].shape[1]]


def correct_open_loop(lat, lon, h, vel, quat, dx):
    """Corrected output of the open loop: INS minus the estimated error (SPEC §5.5), vectorised."""
    rm, rn = earth.radii(lat)
    lat_c = lat - dx[:, 0] / (rm + h)
    lon_c = lon - dx[:, 1] / ((rn + h) * np.cos(lat))
    h_c = h + dx[:, 2]
    vel_c = vel - dx[:, 3:6]
    quat_c = rotation.quat_normalize(rotation.quat_multiply(rotation.rotvec_to_quat(dx[:, 6:9]), quat))
    return lat_c, lon_c, h_c, vel_c, quat_c
