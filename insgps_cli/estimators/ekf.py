"""Loosely coupled error-state EKF (SPEC §5) with 15, 21 or 27 IMU error states ([filter] states,
:mod:`.error_model`) in three modes.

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

import dataclasses
import math
import os
import sys
import time

import numpy as np

from .. import chisq, earth, rotation
from ..config import FilterConfig
from ..log import Log
from .base import Innovations, InitialState, Result
from .error_model import N_GNSS_MARKOV, N_MARKOV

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

    n_imu = int(getattr(cfg, "states", 15) or 15)
    if n_imu > 15:
        from ..errors import UsageError

        if store is not None:
            raise UsageError(f"[filter] states = {n_imu}: the RTS smoother (ekf-rts) has the 15-state model only; "
                             "run ekf-closed / ekf-open, or states = 15")
    i_c = markov_index(cfg, n_imu, mode=mode)
    i_p = gnss_markov_index(cfg, n_imu, i_c, mode)
    if i_p >= 0 and store is not None:
        _gnss_markov_smoother()
    cov_step = float(getattr(cfg, "covariance_step", 0.0) or 0.0)
    sig0 = initial_sigma(init, cfg, n_imu, i_p >= 0)  # 15 core, the IMU error states ([filter] states), hidden ones
    aid = _aiding_schedule(log, cfg, t, k0, mode, cov_step, store, n_imu=n_imu, n_pre=len(sig0))
    _markov_aiding_smoother(i_c, aid, store is not None)
    s_extra = markov_nominal(init, n_imu, i_c)      # the turn-on parts' estimates (bias_model = "markov")
    if aid is not None and aid.states:
        # the aiding sources' own error states (the odometer scale factor) after the IMU ones (and the
        # Gauss-Markov turn-on states), their nominal values in s after the navigation state
        # (_ekf_kernel._feedback: s[10 + i] += dx[15 + i])
        sig0 = np.concatenate([sig0, [st.sigma for st in aid.states]])
        init = dataclasses.replace(init, sigma=sig0)
        s_extra = tuple(s_extra) + (0.0,) * (aid.n_pre - 15 - len(s_extra)) + tuple(st.init for st in aid.states)
    ns = len(sig0)                  # error states: 15 core, the IMU ones, the turn-on ones, then the aiding ones
    i_h, n_h = hidden_states(n_imu, i_c, i_p)
    n_sig = _sigma_columns(ns, i_h, n_h)  # sigma output: not the Gauss-Markov states (see _sigma_columns)
    # outputs, preallocated once; the kernels write row k at IMU epoch t[k]
    o = {"lat": np.empty(n), "lon": np.empty(n), "h": np.empty(n), "vel": np.empty((n, 3)), "quat": np.empty((n, 4)),
         "sig": np.empty((n, n_sig)), "catt": np.empty((n, 3, 3)), "ba": np.empty((n, 3)), "bg": np.empty((n, 3)),
         "dx": np.zeros((n, ns)) if mode == "open" else None,
         "ck_every": 0, "ck_p": np.zeros((1, ns, ns)), "r_pm": np.zeros((1, ns, ns)), "r_dx": np.zeros((1, ns)),
         "xs": np.zeros((n, 12)) if n_imu > 15 else np.zeros((1, 12)),
         "u": np.zeros((n, 6)) if n_imu > 15 else np.zeros((1, 6))}

    s0 = init.nav_tuple() + s_extra
    ba = np.array(init.bias_accel, dtype=float)
    bg = np.array(init.bias_gyro, dtype=float)
    P = initial_covariance(sig0, cfg, i_c)
    o["lat"][0], o["lon"][0], o["h"][0] = s0[0], s0[1], s0[2]
    o["vel"][0], o["quat"][0] = s0[3:6], s0[6:10]
    o["sig"][0] = np.sqrt(np.diag(P))[:n_sig]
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
    p_upd = None
    if store is not None:
        if mode != "closed" or not store["ck_every"] > 0:
            raise ValueError("store: closed loop and ck_every > 0 only")
        every = o["ck_every"] = int(store["ck_every"])
        o["ck_p"] = store["ck_p"] = store["alloc"]((n // every + 1, ns, ns))
        # rows m_fix.. : the aiding events (at most one per aiding epoch; aiding.runner keep_events)
        n_ev = len(aid.epochs) if aid is not None else 0
        o["r_pm"] = store["r_pm"] = store["alloc"]((max(m_fix + n_ev, 1), ns, ns))
        o["r_dx"] = store["r_dx"] = store["alloc"]((max(m_fix + n_ev, 1), ns))
        o["ck_p"][0] = P
        if aid is not None:
            store["p_all"] = store["alloc"]((max(m_fix + n_ev, 1), ns, ns))
            p_upd = store["p_all"][:m_fix]
            aid.keep_events(o["r_pm"][m_fix:m_fix + n_ev], o["r_dx"][m_fix:m_fix + n_ev],
                            store["p_all"][m_fix:m_fix + n_ev])
    inn = {"nu": np.full((m_fix, 6), np.nan), "s": np.full((m_fix, 6), np.nan), "nis": np.full(m_fix, np.nan),
           "dof": np.zeros(m_fix, dtype=np.int64), "ok": np.zeros(m_fix, dtype=bool),
           "p": np.empty((m_fix, ns, ns)) if p_upd is None else p_upd, "pt": np.full(m_fix, np.nan),
           "re": np.zeros(m_fix, dtype=np.int64)}
    args = (t, th, vv, imu, k0, s0, ba, bg, P, fx, inn, o, cfg, mode, cov_step, progress, n_imu, i_c, i_p)
    kernel = "numba" if jit else "python"
    _run(*args, jit, aid=aid)
    if progress is not None:
        progress(n, n)
    if store is not None:
        store.update(p_upd=inn["p"], p_upd_t=inn["pt"], ok=inn["ok"], t=t, dv=vv, k0=k0)
        if aid is not None:
            store["aid_k"], store["aid_n"] = aid.events()

    lat, lon, h, vel, quat, ba_hist, bg_hist = o["lat"], o["lon"], o["h"], o["vel"], o["quat"], o["ba"], o["bg"]
    # [filter] curvature_consider (estimators/curvature.py): the reported covariance only; not in the RTS
    # smoother's forward pass (run_rts adds it after the backward pass, which takes the filter's own)
    consider = None
    if mode != "none" and store is None and _consider_on(cfg):
        consider = {"dv": vv, "quat_lin": quat, "ba_lin": ba_hist.copy() if mode == "open" else None,
                    "dx": o["dx"] if mode == "open" else None}
    if mode == "open":
        dx_hist = o["dx"]
        lat, lon, h, vel, quat = correct_open_loop(lat, lon, h, vel, quat, dx_hist)
        ba_hist += dx_hist[:, 9:12]
        bg_hist += dx_hist[:, 12:15]
        if n_imu > 15:
            o["xs"][:, :n_imu - 15] += dx_hist[:, 15:n_imu]
        o["dx"] = dx_hist = None
    inn_ok, inn_nis = inn["ok"], inn["nis"]
    fixes_used = int(inn_ok.sum())
    aid_meta = None
    extra = None
    if aid is not None:
        from ..aiding.runner import summary as aiding_summary

        aid_rec = aid.records()
        aid_meta = {"sources": list(cfg.aiding.sources), "records": aid_rec,
                    "still": None if aid.still is None else still_intervals(t, aid.still),
                    "summary": aiding_summary(aid_rec, aid.still),
                    "states": {st.name: aid.n_pre + i for i, st in enumerate(aid.states)}}
        if "ext" in o:
            extra = {st.name: o["ext"][:, aid.n_pre - 15 + i].copy() for i, st in enumerate(aid.states)}
    innovations = Innovations(t=fx["t"], nu=inn["nu"], s_diag=inn["s"], nis=inn_nis, dof=inn["dof"], accepted=inn_ok,
                              reanchor=inn["re"])
    considered = ~np.isnan(inn_nis)
    if n_imu > 15:
        o["u"][0] = o["u"][1] if n > 1 else 0.0       # (row 0 is the initial state: no step yet)
        extra = {**(extra or {}), "imu_errors": o["xs"][:, :n_imu - 15], "imu_rates": o["u"]}
    res = Result(
        name=name, t=t, lat=lat, lon=lon, h=h, vel=vel, quat=quat, bias_accel=ba_hist, bias_gyro=bg_hist,
        sigma=_strip_markov(o["sig"], ns, i_h, n_h), cov_att=o["catt"],
        innovations=innovations if mode != "none" else None,
        p_update_t=inn["pt"][considered], p_update=_p_after_aiding(inn, considered), extra=extra,
        meta={"mode": mode, "states": n_imu, **({"bias_model": "markov"} if i_c >= 0 else {}),
              **({"gnss_error_model": "markov"} if i_p >= 0 else {}),
              "fixes_used": fixes_used, "fixes_rejected": int((considered & ~inn_ok).sum()),
              "fixes_available": m_fix, "init": init.method, "init_note": init.note,
              "q_discretization": cfg.q_discretization, "mechanization": cfg.mechanization,
              "covariance_step": cov_step, "kernel": kernel, "reanchors": reanchor_events(innovations),
              "aiding": aid_meta, **({"curvature_consider": True} if consider is not None else {})})
    if consider is not None:
        from .curvature import Consider

        Consider().apply(res, consider["dv"], quat_lin=consider["quat_lin"], ba_lin=consider["ba_lin"],
                         dx=consider["dx"], copy=False)
    return res


def _consider_on(cfg) -> bool:
    """[filter] curvature_consider: the reported accelerometer-bias covariance with the second-order
    consider term (estimators/curvature.py, docs/curvature.md)."""
    return bool(getattr(cfg, "curvature_consider", False))


def _p_after_aiding(inn, considered):
    """P of each fix considered (for the NEES against the epoch's output), that after the epoch's aiding
    updates where the aiding schedule updated the state at the fix's epoch after the fix (the output
    row of that epoch is the state after them; ``inn["p_post"]``, from :func:`_run`)."""
    p = inn["p"][considered]
    post = inn.get("p_post")
    if post:
        row = np.cumsum(considered) - 1
        for j, pj in post.items():
            if considered[j]:
                p[row[j]] = pj
    return p


def still_intervals(t, still) -> np.ndarray:
    """The standstill detector's decisions as intervals (K, 2) [start, end] of the epochs t."""
    d = np.diff(np.concatenate([[0], np.asarray(still, dtype=np.int8), [0]]))
    a, b = np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1
    return np.column_stack([t[a], t[b]]) if len(a) else np.empty((0, 2))


def _aiding_schedule(log, cfg, t, k0, mode, cov_step, store, n_imu=15, n_pre=None):
    """The aiding schedule of this run (insgps_cli.aiding.runner), None without aiding sources or
    for the free INS; ``n_imu`` the IMU error states, ``n_pre`` the states before the aiding ones (the
    IMU ones and the Gauss-Markov turn-on states)."""
    acfg = getattr(cfg, "aiding", None)
    if acfg is None or not acfg.sources or mode == "none":
        return None
    from ..errors import UsageError

    if "odometer" in acfg.sources and (log.odometer is None or not len(log.odometer.t)):
        raise UsageError(f"{log.name}: --aiding odometer, but the log has no odometer stream")
    from ..aiding.runner import Schedule
    from . import _ekf_kernel as kn

    return Schedule(log, acfg, t, k0, feedback=mode == "closed", reset=kn._feedback, n_imu=n_imu,
                    smoother=store is not None, n_pre=n_pre)


def _aiding_stream(info, cfg, mode, aiding_input, n_imu, smoother=False, n_pre=None):
    """The aiding schedule of a chunked run (FilterRun), None without aiding sources or for the free
    INS; ``aiding_input`` = (gps, odometer) of the whole run."""
    acfg = getattr(cfg, "aiding", None)
    if acfg is None or not acfg.sources or mode == "none":
        return None
    from ..errors import UsageError

    gps, odo = aiding_input if aiding_input is not None else (None, None)
    if aiding_input is None:
        raise ValueError("FilterRun with aiding sources needs aiding_input=(gps, odometer) of the whole run")
    if "odometer" in acfg.sources and (odo is None or not len(odo.t)):
        raise UsageError(f"{info.name}: --aiding odometer, but the log has no odometer stream")
    from ..aiding.runner import Schedule
    from . import _ekf_kernel as kn

    dt = info.dt_nominal if info.n_imu > 1 else 0.01
    return Schedule.streamed(acfg, dt, gps, odo, feedback=mode == "closed", reset=kn._feedback, n_imu=n_imu,
                             smoother=smoother, n_pre=n_pre)


def warm() -> None:
    """Compile the filter loop for the argument types :func:`run_filter` passes (or load it from numba's
    cache), on a 3-sample log: a replay calls it in a thread beside the read of the log
    (pipeline._preload_modules), so that the first run after an install compiles while it reads."""
    from .. import config as cfgmod
    from ..log import Gps, Imu, Log

    cfg = cfgmod.to_si(cfgmod.resolve(None)[0])
    t = np.array([0.0, 0.01, 0.02])
    imu = Imu(t=t, gyro=np.zeros((3, 3)), accel=np.tile([0.0, 0.0, -9.8], (3, 1)))
    gps = Gps(t=np.array([0.01]), lat=np.array([0.7]), lon=np.array([0.1]), h=np.array([10.0]), vel=np.zeros((1, 3)))
    init = InitialState(t=0.0, lat=0.7, lon=0.1, h=10.0, vel=np.zeros(3), quat=np.array([1.0, 0.0, 0.0, 0.0]),
                        bias_accel=np.zeros(3), bias_gyro=np.zeros(3), sigma=np.ones(15), method="warm")
    run_filter(Log(imu=imu, gps=gps), cfg, init, "closed", "warm")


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


def _markov_aiding_smoother(i_c: int, aid, smoother: bool) -> None:
    """UsageError for the RTS smoother's forward pass with the Gauss-Markov states and aiding together
    (each works on its own; the backward pass through the aiding events with the turn-on states, and its
    sigma layout with aiding states after them, are not built and tested)."""
    if i_c >= 0 and aid is not None and smoother:
        from ..errors import UsageError

        raise UsageError('[filter] bias_model = "markov" with --aiding: the RTS smoother (ekf-rts) does not take '
                         'them together yet; run ekf-closed / ekf-open, or one of the two')


def hidden_states(n_imu: int, i_c: int, i_p: int) -> tuple[int, int]:
    """(first index, count) of the block of Gauss-Markov states after the n_imu IMU ones that the sigma
    output leaves out: the six turn-on states (bias_model = "markov", at i_c) and the receiver's three
    position error states ([gps] error_model = "markov", at i_p, after them); (-1, 0) without either."""
    n_h = (N_MARKOV if i_c >= 0 else 0) + (N_GNSS_MARKOV if i_p >= 0 else 0)
    return (n_imu if n_h else -1), n_h


def _sigma_columns(ns: int, i_c: int, n_h: int = N_MARKOV) -> int:
    """The sigma columns the kernel writes (the first of P's diagonal): every state but the Gauss-Markov
    ones (bias_model = "markov": the turn-on states, the total biases 9-14 are the estimates; [gps]
    error_model = "markov": the receiver's position error), the n_h states from i_c (:func:`hidden_states`);
    when aiding states follow them, all ns (:func:`_strip_markov` then drops the hidden columns)."""
    if i_c < 0:
        return ns
    return ns - n_h if i_c + n_h == ns else ns


def _strip_markov(sig: np.ndarray, ns: int, i_c: int, n_h: int = N_MARKOV) -> np.ndarray:
    """The result's sigma (N, k): the written columns without the hidden states' (see _sigma_columns),
    in state order: 15 core, the IMU ones, then any aiding states'."""
    if i_c < 0 or sig.shape[1] != ns or i_c + n_h == ns:
        return sig
    return np.concatenate([sig[:, :i_c], sig[:, i_c + n_h:]], axis=1)


def gnss_markov_index(cfg, n_imu: int, i_c: int, mode: str = "closed") -> int:
    """The first of the receiver's Gauss-Markov position error states ([gps] error_model = "markov":
    after the IMU states and the six turn-on states, before any aiding states), -1 for the white model
    or the free INS (no fixes)."""
    if getattr(cfg, "gnss_error_model", "white") != "markov" or mode == "none":
        return -1
    return n_imu + (N_MARKOV if i_c >= 0 else 0)


def gnss_markov_consts(cfg) -> tuple[np.ndarray, np.ndarray]:
    """run_chunk's (gm_rate, gm_var) (3,) each: 1/tau and sigma^2 of the receiver's Gauss-Markov position
    error ([gps] markov_tau, markov_sigma; zeros for the white model)."""
    if getattr(cfg, "gnss_error_model", "white") != "markov":
        return np.zeros(3), np.zeros(3)
    tau = np.asarray(cfg.gnss_markov_tau, dtype=float).reshape(3)
    sig = np.asarray(cfg.gnss_markov_sigma, dtype=float).reshape(3)
    return np.ascontiguousarray(1.0 / tau), np.ascontiguousarray(sig ** 2)


def _gnss_markov_smoother() -> None:
    from ..errors import UsageError

    raise UsageError('[gps] error_model = "markov": the RTS smoother (ekf-rts) has no receiver position error states '
                     'yet; run ekf-closed / ekf-open, or error_model = "white"')


def initial_sigma(init: InitialState, cfg, n_imu: int, gnss_markov: bool = False) -> np.ndarray:
    """The initial error-state sigma: the 15 core ones of ``init``, then (n_imu > 15) the IMU error
    states' of the configuration ([imu] scale factor / misalignment sigmas), then ([filter] bias_model
    = "markov") the six turn-on parts' ([imu] *_turn_on_bias), then (``gnss_markov``: [gps] error_model
    = "markov") the receiver's position error's stationary sigma ([gps] markov_sigma), then any states
    of ``init`` beyond its 15 (aiding)."""
    sig = np.asarray(init.sigma, dtype=float)
    markov = getattr(cfg, "bias_model", "single") == "markov"
    if n_imu <= 15 and not markov and not gnss_markov:
        return sig
    parts = [sig[:15], np.asarray(cfg.sigma_imu0, dtype=float)[:n_imu - 15]]
    if markov:
        parts.append(np.asarray(cfg.sigma_turn_on, dtype=float).reshape(N_MARKOV))
    if gnss_markov:
        parts.append(np.asarray(cfg.gnss_markov_sigma, dtype=float).reshape(N_GNSS_MARKOV))
    return np.concatenate(parts + [sig[15:]])


def markov_index(cfg, n_imu: int, mode: str = "closed") -> int:
    """The first Gauss-Markov turn-on state's index ([filter] bias_model = "markov": after the n_imu IMU
    error states), -1 for the single-state bias model. The aiding updates take them (their H columns
    are zero: the aiding sees the total biases, states 9-14; the aiding states come after them). (The
    RTS smoother rebuilds the same F and G Q G^T with the turn-on states in its backward pass:
    _rts_kernel._fill_f.)"""
    if getattr(cfg, "bias_model", "single") != "markov":
        return -1
    return n_imu


def markov_nominal(init: InitialState, n_imu: int, i_c: int) -> tuple:
    """The nominal state's entries after the navigation state (s[10:]) up to the Gauss-Markov turn-on
    states' estimates: zeros for the IMU error states (their nominal is set by the caller), then the
    turn-on parts' initial estimates, the initial bias estimates (the instability's mean is 0); ()
    without them."""
    if i_c < 0:
        return ()
    return ((0.0,) * (n_imu - 15) + tuple(float(x) for x in init.bias_accel) + tuple(float(x) for x in init.bias_gyro))


def initial_covariance(sig0, cfg, i_c: int) -> np.ndarray:
    """P0 = diag(sig0^2) and, with the Gauss-Markov bias states at i_c (-1: none), the covariance of
    each total bias error with its turn-on part's, var(turn-on) (b = c + g, c and g independent)."""
    P = np.diag(np.asarray(sig0, dtype=float) ** 2)
    if i_c >= 0:
        for i in range(N_MARKOV):
            P[9 + i, i_c + i] = P[i_c + i, 9 + i] = P[i_c + i, i_c + i]
    return P


def reset_mode(cfg) -> int:
    """The kernel's code (_ekf_kernel.RESET_*) of [filter] attitude_reset."""
    from . import _ekf_kernel as kn

    mode = getattr(cfg, "attitude_reset", "rotate")
    return {"none": kn.RESET_NONE, "jacobian": kn.RESET_JACOBIAN, "rotate": kn.RESET_ROTATE}[mode]


def _imu_consts(cfg, n_imu):
    """(kg, ka, fx, qx) of run_chunk: identity compensations, the extra states' F diagonal (random
    constants / walks: 0) and their random-walk PSDs."""
    return (np.eye(3).reshape(9).copy(), np.eye(3).reshape(9).copy(), np.zeros(12),
            np.ascontiguousarray(getattr(cfg, "q_imu", np.zeros(12)), dtype=float).reshape(12))


def nhc_projector(cfg, n_imu: int, mode: str) -> np.ndarray:
    """run_chunk's nhc_pc (9,): with the NHC among the aiding sources and the accelerometer error states
    estimated (n_imu > 15), the body-frame projector onto the vehicle axes the NHC constrains, C_v^b
    diag(0, 1, 1) C_b^v (the accelerometer states' columns of F then take the specific force of the
    constrained motion, aiding/_nhc_kernel.py; [aiding] nhc_specific_force = "constrained", the default);
    zeros otherwise (the measured specific force)."""
    acfg = getattr(cfg, "aiding", None)
    if (n_imu <= 15 or mode == "none" or acfg is None or "nhc" not in acfg.sources
            or getattr(acfg, "nhc_specific_force", "constrained") != "constrained"):
        return np.zeros(9)
    c_bv = np.asarray(acfg.c_bv, dtype=float)
    return np.ascontiguousarray((c_bv.T @ np.diag([0.0, 1.0, 1.0]) @ c_bv).reshape(9))


def markov_q(cfg) -> np.ndarray:
    """The random-walk PSDs (6,) that drive the Gauss-Markov turn-on states (accelerometer, gyro)."""
    return np.ascontiguousarray(getattr(cfg, "q_bias_rw", np.zeros(6)), dtype=float).reshape(6)


def _run(t, th, vv, imu, k0, s0, ba, bg, P, fx, inn, o, cfg, mode, cov_step, progress, n_imu, i_c, i_p, jit, aid=None):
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
    ns = P.shape[0]
    s0 = np.asarray(s0, dtype=float)            # extra states' nominal after the navigation state (0 if not given)
    s = np.concatenate([s0, np.zeros(10 + ns - kn.N_CORE - len(s0))])
    ba, bg, P = ba.copy(), bg.copy(), c(P, dtype=float).copy()
    dx, prev = np.zeros(ns), np.zeros(6)
    Phi, S_acc, F1, F, Sg, M = (np.zeros((ns, ns)) for _ in range(6))
    ist, xst = np.zeros(3, dtype=np.int64), np.zeros(2)
    o_dx = o["dx"] if o["dx"] is not None else np.zeros((1, ns))
    n_aid = len(aid.states) if aid is not None else 0
    fptr, fcol = kn.f_csr(ns, n_imu, i_c >= 0)      # the aiding states' rows (after the IMU's): no dynamics
    kg, ka, fxd, qx = _imu_consts(cfg, n_imu)
    if aid is not None and n_imu > 15:
        # the aiding's closed-loop resets change the scale factor / misalignment estimates: the compensation
        aid.on_reset = lambda s_: kn._update_gains(s_, kg, ka, n_imu)
    fixed = (mode_i, alg, t, th, vv, gy, ac,
             c(fx["t"], dtype=float), c(fx["lat"], dtype=float), c(fx["lon"], dtype=float),
             c(fx["h"], dtype=float), g_vel, g_pcov, g_vcov, use_pcov, use_vcov, r_default, _gates(cfg),
             v3(cfg.lever_arm), v3(cfg.q_accel), v3(cfg.q_gyro), v3(cfg.q_bias_accel), v3(cfg.q_bias_gyro),
             fa, fg, cfg.q_discretization != "first", cov_step,
             s, ba, bg, P, dx, prev, Phi, S_acc, F1, ist, xst, F, Sg, M, fptr, fcol,
             o["lat"], o["lon"], o["h"], o["vel"], o["quat"], o["sig"], o["catt"], o["ba"], o["bg"], o_dx,
             inn["nu"], inn["s"], inn["nis"], inn["dof"], inn["ok"], inn["p"], inn["pt"],
             o["ck_every"], o["ck_p"], o["r_pm"], o["r_dx"], inn["re"])
    imu_args = (n_imu, kg, ka, fxd, qx, o["xs"], o["u"], reset_mode(cfg), i_c, markov_q(cfg), nhc_projector(cfg, n_imu, mode),
                i_p, *gnss_markov_consts(cfg))
    k = 1
    epochs = aid.epochs if aid is not None else np.empty(0, dtype=np.int64)
    ext = None
    if n_aid:
        # the extra states' estimates change only at updates (no dynamics; closed loop: in s at each reset,
        # open loop: s + dx): a chunk also ends at each fix's epoch, and the history is kept as steps
        due = np.zeros(n, dtype=bool)
        due[epochs] = True
        k_fix = np.searchsorted(t, np.asarray(fx["t"], dtype=float) - 1e-6)
        epochs = np.union1d(epochs, k_fix[(k_fix >= 1) & (k_fix < n)]).astype(np.int64)
        ext = {"k": [0], "v": [s[10:].copy()]}
    ei = int(np.searchsorted(epochs, 1))
    last_report = time.monotonic()
    while k < n:
        k_end = min(n, k + _CHUNK)
        at = -1
        if ei < len(epochs) and epochs[ei] < k_end:
            at = int(epochs[ei])
            k_end = at + 1
            ei += 1
        # k_last: the epoch where the coarse covariance step (covariance_step > 0) propagates P whatever
        # time it has accumulated: the log's last, or an aiding epoch (P is propagated before an update)
        run_chunk(k, k_end, *fixed, at if at >= 0 else n - 1, 0, *imu_args)
        if at >= 0 and (ext is None or due[at]):
            dt = t[at] - t[at - 1]
            if dt > 0:
                aid.apply(at, s, ba, bg, P, dx, prev[0:3] / dt)
                _write_epoch(o, at, s, ba, bg, P, dx, n_imu)
                # the fixes of this epoch: their NEES compares the epoch's output (after the aiding
                # updates) with P, so P after them (the fix's own posterior stays in inn["p"]: the
                # smoother's backward pass goes through the fix and the aiding event apart)
                j = int(ist[0]) - 1
                while j >= 0 and inn["pt"][j] == t[at]:
                    inn.setdefault("p_post", {})[j] = P.copy()
                    j -= 1
                every = o["ck_every"]
                if every > 0 and at % every == 0:     # the smoother's checkpoint: P after the epoch's updates
                    o["ck_p"][at // every] = P
        if ext is not None and at >= 0:
            ext["k"].append(at)
            ext["v"].append(s[10:] + (dx[kn.N_CORE:] if mode_i == kn.MODE_OPEN else 0.0))
        k = k_end
        if progress is not None and k < n and (at < 0 or time.monotonic() - last_report > 0.2):
            progress(k, n)
            last_report = time.monotonic()
    if ext is not None:
        # (n, ns - 15): row k = the estimate after epoch k's updates
        kk, vv_ = np.asarray(ext["k"]), np.asarray(ext["v"])
        o["ext"] = vv_[np.searchsorted(kk, np.arange(n), side="right") - 1]


def _write_epoch(o, k, s, ba, bg, P, dx, n_imu=15):
    """Row k of the outputs from the state arrays (after an aiding update at that epoch)."""
    if n_imu > 15:
        o["xs"][k, :n_imu - 15] = s[10:n_imu - 5]      # the IMU error states' estimates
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


class _InnovationRows:
    """The innovation rows of a run (t, nu, s, nis, dof, ok, re: 17 float64 columns a fix, the integers
    and flags exactly) appended chunk by chunk to an anonymous temporary file, read back once at the end
    into arrays of the run's length (in blocks: no second copy of the whole)."""

    COLS = (("t", 1, np.float64), ("nu", 6, np.float64), ("s", 6, np.float64), ("nis", 1, np.float64),
            ("dof", 1, np.int64), ("ok", 1, np.bool_), ("re", 1, np.int64))
    BLOCK = 1 << 15

    def __init__(self):
        self.spill = None

    def append(self, part: dict) -> None:
        m = len(part["t"])
        if not m:
            return
        if self.spill is None:
            from .rts import _Spill

            self.spill = _Spill(sum(w for _k, w, _d in self.COLS))
        a = np.empty((m, self.spill.cols))
        j = 0
        for key, w, _dt in self.COLS:
            a[:, j:j + w] = np.asarray(part[key]).reshape(m, w)
            j += w
        self.spill.append(a)

    def read(self) -> dict:
        """{key: array} of every row appended, in order (and the file closed)."""
        n = 0 if self.spill is None else self.spill.rows
        out = {key: np.empty((n, w) if w > 1 else n, dtype=dt) for key, w, dt in self.COLS}
        for a in range(0, n, self.BLOCK):
            blk = self.spill.read(a, min(a + self.BLOCK, n))
            j = 0
            for key, w, _dt in self.COLS:
                out[key][a:a + len(blk)] = blk[:, j] if w == 1 else blk[:, j:j + w]
                j += w
        if self.spill is not None:
            self.spill.close()
            self.spill = None
        return out


class FilterRun:
    """:func:`run_filter` over the log chunk by chunk (``insgps_cli.chunks``): the filter's state, the
    fixes not yet due and the innovations of the last fixes (the gate recovery looks back to the last
    accepted fix) are carried from one chunk to the next, so that the numbers are those of one
    run_filter over the whole log while memory holds one chunk. :meth:`feed` returns the Result of the
    chunk's epochs (its ``p_update`` the fixes used in it); :meth:`finish` the run's innovations and
    meta. ``jit`` as for run_filter (None: compiled when numba is available)."""

    def __init__(self, info, cfg: FilterConfig, init: InitialState, mode: str, name: str, jit: bool | None = None,
                 aiding_input=None, smoother: bool = False):
        from .. import _jit
        from . import _ekf_kernel as kn

        if mode not in MODES:
            raise ValueError(mode)
        if jit is None:
            jit = use_jit()
        if jit and not _jit.kernel_compiler_available():
            raise RuntimeError("jit=True but numba is not importable")
        self.jit = bool(jit)
        self.run_chunk = kn.run_chunk if jit else _jit.pure(kn.run_chunk)
        self.kn, self.info, self.cfg, self.init, self.mode, self.name = kn, info, cfg, init, mode, name
        self.alg = kn.ALG_B if cfg.mechanization == "B" else (
            kn.ALG_A_INST if info.sampling == "instantaneous" else kn.ALG_A_AVG)
        self.mode_i = {"closed": kn.MODE_CLOSED, "open": kn.MODE_OPEN, "none": kn.MODE_NONE}[mode]
        self.cov_step = float(getattr(cfg, "covariance_step", 0.0) or 0.0)
        v3 = lambda x: np.array(x, dtype=float).reshape(3)  # noqa: E731
        self.consts = dict(
            r_default=np.concatenate([cfg.gps_sigma_pos, cfg.gps_sigma_vel]).astype(float) ** 2, gate=_gates(cfg),
            lever=v3(cfg.lever_arm), qa=v3(cfg.q_accel), qg=v3(cfg.q_gyro), qba=v3(cfg.q_bias_accel),
            qbg=v3(cfg.q_bias_gyro), fa=np.array([0.0 if math.isinf(x) else -1.0 / x for x in cfg.tau_accel]),
            fg=np.array([0.0 if math.isinf(x) else -1.0 / x for x in cfg.tau_gyro]))
        self.n_imu = n_imu = int(getattr(cfg, "states", 15) or 15)
        self.i_c = markov_index(cfg, n_imu, mode=mode)
        self.i_p = gnss_markov_index(cfg, n_imu, self.i_c, mode)
        if self.i_p >= 0 and smoother:
            _gnss_markov_smoother()
        self.gm_rate, self.gm_var = gnss_markov_consts(cfg)
        self.nhc_pc = nhc_projector(cfg, n_imu, mode)
        sig0 = initial_sigma(init, cfg, n_imu, self.i_p >= 0)
        # --aiding: the schedule built as the chunks come (aiding.runner.Schedule.streamed); ``aiding_input``
        # = (gps, odometer) of the whole run (the standstill detector's GNSS / odometer criteria, the
        # odometer's samples)
        self.aid = _aiding_stream(info, cfg, mode, aiding_input, n_imu, smoother, n_pre=len(sig0))
        _markov_aiding_smoother(self.i_c, self.aid, smoother)
        n_st = 0
        if self.aid is not None and self.aid.states:
            n_st = len(self.aid.states)
            sig0 = np.concatenate([sig0, [st.sigma for st in self.aid.states]])
        ns = self.ns = len(sig0)     # error states: 15 core, the IMU ones (states), then aiding ones
        self.i_h, self.n_h = hidden_states(n_imu, self.i_c, self.i_p)
        self.n_sig = _sigma_columns(ns, self.i_h, self.n_h)     # sigma output: not the Gauss-Markov states
        ext = markov_nominal(init, n_imu, self.i_c)
        self.s = np.concatenate([np.array(init.nav_tuple(), dtype=float), ext, np.zeros(ns - kn.N_CORE - len(ext))])
        if n_st:
            self.s[10 + ns - kn.N_CORE - n_st:] = [st.init for st in self.aid.states]
        self.ext_cur = self.s[10 + ns - kn.N_CORE - n_st:].copy()   # the aiding states' estimate (a step function)
        self.k0 = None           # the IMU record's index of the run's first epoch (the init time)
        self.pend = None         # --aiding: epochs read but not run yet (their standstill decisions wait)
        self.pend_dec = None     # ... and the detector's decisions of the first of them (still, gyro mean)
        self.ba = np.array(init.bias_accel, dtype=float)
        self.bg = np.array(init.bias_gyro, dtype=float)
        self.P = initial_covariance(sig0, cfg, self.i_c)
        self.fptr, self.fcol = kn.f_csr(ns, n_imu, self.i_c >= 0)
        self.kg, self.ka, self.fxd, self.qx = _imu_consts(cfg, n_imu)
        if self.aid is not None and n_imu > 15:
            kg, ka = self.kg, self.ka
            self.aid.on_reset = lambda s_: kn._update_gains(s_, kg, ka, n_imu)
        self.dx, self.prev = np.zeros(ns), np.zeros(6)
        self.Phi, self.S_acc, self.F1, self.F, self.Sg, self.M = (np.zeros((ns, ns)) for _ in range(6))
        self.ist, self.xst = np.zeros(3, dtype=np.int64), np.zeros(2)
        self.row = None          # the last epoch of the chunk before: t, th, vv, gyro, accel and the outputs
        self.imu_prev = None     # (t, gyro, accel) of the last IMU sample seen (increments)
        self.k_seen = 0          # IMU samples seen
        self.epochs = 0          # epochs output
        # fixes: the pending ones (not yet due) and the recent history (innovations kept for the gate)
        self.fx = None           # dict of arrays: t, lat, lon, h, vel, pcov, vcov (pending)
        self.hist = None         # dict of innovation arrays of past fixes still needed
        # the innovations of every fix considered or passed, in order: each chunk's rows written to a
        # temporary file (_InnovationRows), the last chunk's also kept (inn_last: the smoother's forward
        # pass takes it); held as arrays they were ~130 B a fix for the whole run, and their small
        # per-chunk blocks, left between the chunks' large temporaries, kept the heap from shrinking
        self.inn_rows = _InnovationRows()
        self.inn_last = None
        self.m_fix = 0
        # a smoother's forward pass (rts.RtsRun): keep(t, vv, k_off, nh, m) before each kernel call returns
        # (ck_every, ck_p, r_pm, r_dx, k_off) for run_chunk's store (closed loop; see run_filter's store)
        self.keep = None
        # [filter] curvature_consider: the reported covariance of each chunk's rows (not in a smoother's
        # forward pass: rts.RtsRun adds it after storing the filter's own, which its backward pass takes)
        self.consider = None
        if mode != "none" and not smoother and _consider_on(cfg):
            from .curvature import Consider

            self.consider = Consider()

    # -- fixes ------------------------------------------------------------------------------
    def _take_fixes(self, gps):
        cfg = self.cfg
        if gps is None or self.mode == "none" or not len(gps.t):
            return
        gm = gps.t > self.init.t + 1e-9
        if not gm.any():
            return
        k = int(gm.sum())
        new = {"t": gps.t[gm], "lat": gps.lat[gm], "lon": gps.lon[gm], "h": gps.h[gm],
               "vel": gps.vel[gm] if (gps.vel is not None and cfg.use_velocity) else np.full((k, 3), np.nan),
               "pcov": (floor_covariance(gps.pos_cov[gm], getattr(cfg, "min_sigma_pos", None))
                        if gps.pos_cov is not None and cfg.use_receiver_cov else None),
               "vcov": (floor_covariance(gps.vel_cov[gm], getattr(cfg, "min_sigma_vel", None))
                        if gps.vel_cov is not None and cfg.use_receiver_cov else None)}
        self.m_fix += k
        if self.fx is None:
            self.fx = new
            return
        for key in ("t", "lat", "lon", "h", "vel"):
            self.fx[key] = np.concatenate([self.fx[key], new[key]])
        for key in ("pcov", "vcov"):
            a, b = self.fx[key], new[key]
            if a is None and b is None:
                continue
            na, nb = len(self.fx["t"]) - k, k
            a = np.full((na, 3, 3), np.nan) if a is None else a
            b = np.full((nb, 3, 3), np.nan) if b is None else b
            self.fx[key] = np.concatenate([a, b])

    def _fix_arrays(self, t_last, final):
        """The fixes of the kernel call: the kept history (already processed) + the pending ones due by
        t_last (all of them in the last chunk); returns (arrays, history rows, due rows)."""
        fx = self.fx
        n_pend = 0 if fx is None else len(fx["t"])
        due = n_pend if final else (0 if fx is None else int(np.searchsorted(fx["t"], t_last + 1e-6, "right")))
        h = self.hist
        nh = 0 if h is None else len(h["t"])
        m = nh + due
        g = {}
        for key in ("t", "lat", "lon", "h"):
            parts = ([h[key]] if nh else []) + ([fx[key][:due]] if due else [])
            g[key] = np.ascontiguousarray(np.concatenate(parts) if parts else np.empty(0), dtype=float)
        parts = ([h["vel"]] if nh else []) + ([fx["vel"][:due]] if due else [])
        g["vel"] = np.ascontiguousarray(np.concatenate(parts) if parts else np.empty((0, 3)), dtype=float)
        for key in ("pcov", "vcov"):
            use = fx is not None and fx[key] is not None
            g["use_" + key] = use
            if use:
                parts = ([h[key]] if nh else []) + ([fx[key][:due]] if due else [])
                g[key] = np.ascontiguousarray(np.concatenate(parts) if parts else np.zeros((0, 3, 3)), dtype=float)
            else:
                g[key] = np.zeros((m, 3, 3))
        inn = {"nu": np.full((m, 6), np.nan), "s": np.full((m, 6), np.nan), "nis": np.full(m, np.nan),
               "dof": np.zeros(m, dtype=np.int64), "ok": np.zeros(m, dtype=bool), "p": np.empty((m, self.ns, self.ns)),
               "pt": np.full(m, np.nan), "re": np.zeros(m, dtype=np.int64)}
        if nh:
            for key in ("nu", "s", "nis", "dof", "ok", "re", "pt"):
                inn[key][:nh] = h[key]
        if due and fx is not None:
            for key in ("t", "lat", "lon", "h", "vel", "pcov", "vcov"):
                if fx[key] is not None:
                    fx[key] = fx[key][due:]
        return g, inn, nh, due

    def _keep_history(self, g, inn, j):
        """Keep the fixes from the last accepted one before the current run of rejections (what
        _reanchor_kind and consecutive_rejections look back at; at least gate_reset_after fixes)."""
        ok = inn["ok"][:j]
        acc = np.flatnonzero(ok)
        need = max(int(self._gate_need()), 1)
        a = int(acc[-1]) if len(acc) else 0
        a = max(0, min(a, j - need))
        h = {k: g[k][a:j] for k in ("t", "lat", "lon", "h", "vel")}
        for key in ("pcov", "vcov"):
            h[key] = g[key][a:j] if g["use_" + key] else None
        for key in ("nu", "s", "nis", "dof", "ok", "re", "pt"):
            h[key] = inn[key][a:j].copy()
        self.hist = h

    def _gate_need(self):
        return self.consts["gate"][7]

    # -- chunks -----------------------------------------------------------------------------
    def feed(self, chunk) -> Result | None:
        """Run the chunk's epochs; the Result of those at or after the init time (None: none yet). With
        --aiding and a standstill detector the last epochs of a chunk wait for the next one (an epoch's
        decision needs the samples a window after it): the Result then ends before the chunk's end."""
        from ..chunks import increments

        info, imu = self.info, chunk.imu
        dth, dvv = increments(imu, self.imu_prev, info.dt_nominal)
        self.imu_prev = (float(imu.t[-1]), imu.gyro[-1].copy(), imu.accel[-1].copy())
        g0 = self.k_seen                # the record's index of the chunk's first sample
        self.k_seen += len(imu.t)
        aid = self.aid
        dec = None
        if aid is not None and aid.detector is not None:
            dec = aid.detector.push(imu.t, imu.gyro, imu.accel, chunk.last)
        a = int(np.searchsorted(imu.t, self.init.t - 1e-9)) if self.k0 is None else 0
        self._take_fixes(chunk.gps)
        if a >= len(imu.t):
            return None
        if self.k0 is None:
            self.k0 = g0 + a
        if aid is None:
            return self._block(imu.t[a:], dth[a:], dvv[a:], imu.gyro[a:], imu.accel[a:], chunk.last, None)
        return self._aided(imu, a, dth, dvv, dec, chunk.last)

    def _aided(self, imu, a, dth, dvv, dec, final):
        """--aiding: the chunk's epochs joined to those waiting; those whose standstill decisions are known
        scheduled (Schedule.extend) and run."""
        new = [imu.t[a:], dth[a:], dvv[a:], imu.gyro[a:], imu.accel[a:]]
        p = self.pend = new if self.pend is None else [np.concatenate([x, y]) for x, y in zip(self.pend, new)]
        aid, k_lo = self.aid, self.epochs
        if aid.detector is not None:
            g_lo, still, gm = dec
            skip = max(self.k0 - g_lo, 0)            # decisions of samples before the run's first epoch
            still, gm = still[skip:], gm[skip:]
            if self.pend_dec is not None:
                still, gm = (np.concatenate([x, y]) for x, y in zip(self.pend_dec, (still, gm)))
            m = len(still)
        else:
            still = gm = None
            m = len(p[0])
        if final:
            assert m == len(p[0]), (m, len(p[0]))
        if m == 0:
            self.pend_dec = None if still is None else (still, gm)
            return None
        run = [x[:m] for x in p]
        self.pend = [x[m:] for x in p] if m < len(p[0]) else None
        self.pend_dec = None
        epochs = aid.extend(k_lo, run[0], still, gm)
        return self._block(*run, final, epochs)

    def _block(self, t_c, th_c, vv_c, gy_c, ac_c, final, aid_epochs):
        """Run epochs t_c (the next ones of the run; the raw rates gy_c, ac_c are used by ALG_A_INST
        only); ``aid_epochs``: the run's epochs among them that get aiding updates (None: no aiding)."""
        inst = self.alg == self.kn.ALG_A_INST
        first = self.row is None
        L = len(t_c) + (0 if first else 1)
        o = {"lat": np.empty(L), "lon": np.empty(L), "h": np.empty(L), "vel": np.empty((L, 3)),
             "quat": np.empty((L, 4)), "sig": np.empty((L, self.n_sig)), "catt": np.empty((L, 3, 3)),
             "ba": np.empty((L, 3)), "bg": np.empty((L, 3)),
             "dx": np.zeros((L, self.ns)) if self.mode == "open" else np.zeros((1, self.ns)),
             "xs": np.zeros((L, 12)) if self.n_imu > 15 else np.zeros((1, 12)),
             "u": np.zeros((L, 6)) if self.n_imu > 15 else np.zeros((1, 6))}
        if first:
            t = np.ascontiguousarray(t_c, dtype=float)
            th = np.ascontiguousarray(th_c, dtype=float)
            vv = np.ascontiguousarray(vv_c, dtype=float)
            gy = np.ascontiguousarray(gy_c, dtype=float) if inst else np.zeros((1, 3))
            ac = np.ascontiguousarray(ac_c, dtype=float) if inst else np.zeros((1, 3))
            s0 = self.s
            o["lat"][0], o["lon"][0], o["h"][0] = s0[0], s0[1], s0[2]
            o["vel"][0], o["quat"][0] = s0[3:6], s0[6:10]
            o["sig"][0] = np.sqrt(np.diag(self.P))[:self.n_sig]
            o["catt"][0] = self.P[6:9, 6:9]
            o["ba"][0], o["bg"][0] = self.ba, self.bg
            if self.n_imu > 15:
                o["xs"][0, :self.n_imu - 15] = self.s[10:10 + self.n_imu - 15]
        else:
            r = self.row
            t = np.concatenate([[r["t"]], t_c])
            th = np.concatenate([r["th"][None], th_c])
            vv = np.concatenate([r["vv"][None], vv_c])
            gy = np.concatenate([r["gy"][None], gy_c]) if inst else np.zeros((1, 3))
            ac = np.concatenate([r["ac"][None], ac_c]) if inst else np.zeros((1, 3))
            for key in o:
                if (key != "dx" or self.mode == "open") and (key not in ("xs", "u") or self.n_imu > 15):
                    o[key][0] = r["o"][key]
        g, inn, nh, due = self._fix_arrays(float(t[-1]), final)
        self.ist[0] = nh
        self.kept_events = None
        if self.keep is not None:
            ck_every, ck_p, r_pm, r_dx, k_off = self.keep(t, vv, 0 if first else self.epochs - 1, nh, len(g["t"]))
            if aid_epochs is not None:
                # the smoother's aiding events of this call (aiding.runner keep_events): one per aiding epoch
                # at most, the prior P before its first update, the composed correction, P after the last
                ne, ns = max(len(aid_epochs), 1), self.ns
                ev = (np.empty((ne, ns, ns)), np.empty((ne, ns)), np.empty((ne, ns, ns)))
                self.aid.keep_events(*ev)
                self.kept_events = ev
        else:
            ck_every, ck_p, r_pm, r_dx, k_off = (0, np.zeros((1, self.ns, self.ns)), np.zeros((1, self.ns, self.ns)),
                                                 np.zeros((1, self.ns)), 0)
        c = self.consts

        def run(k_beg, k_end, k_last):
            self.run_chunk(k_beg, k_end, self.mode_i, self.alg, t, th, vv, gy, ac,
                           g["t"], g["lat"], g["lon"], g["h"], g["vel"], g["pcov"], g["vcov"], g["use_pcov"],
                           g["use_vcov"], c["r_default"], c["gate"], c["lever"], c["qa"], c["qg"], c["qba"], c["qbg"],
                           c["fa"], c["fg"], self.cfg.q_discretization != "first", self.cov_step,
                           self.s, self.ba, self.bg, self.P, self.dx, self.prev, self.Phi, self.S_acc, self.F1,
                           self.ist, self.xst, self.F, self.Sg, self.M, self.fptr, self.fcol,
                           o["lat"], o["lon"], o["h"], o["vel"], o["quat"], o["sig"], o["catt"], o["ba"], o["bg"],
                           o["dx"], inn["nu"], inn["s"], inn["nis"], inn["dof"], inn["ok"], inn["p"], inn["pt"],
                           ck_every, ck_p, r_pm, r_dx, inn["re"], k_last, k_off,
                           self.n_imu, self.kg, self.ka, self.fxd, self.qx, o["xs"], o["u"], reset_mode(self.cfg),
                           self.i_c, markov_q(self.cfg), self.nhc_pc, self.i_p, self.gm_rate, self.gm_var)

        k_end_last = len(t) - 1 if final else -1
        ext_h = None
        if aid_epochs is None:
            run(1, len(t), k_end_last)
        else:
            ext_h = self._run_aided(run, t, o, inn, g, nh, due, aid_epochs, 0 if first else self.epochs - 1,
                                    k_end_last, (ck_every, ck_p, k_off))
            if self.kept_events is not None:
                k_ev, n_ev = self.aid.events()
                self.kept_events = (k_ev.copy(),) + tuple(a[:n_ev] for a in self.kept_events)
        # the fixes of this call that are new: their innovations, in order
        new = slice(nh, nh + due)
        self.inn_last = {"t": g["t"][new].copy(), **{k: inn[k][new].copy() for k in ("nu", "s", "nis", "dof", "ok", "re")}}
        self.inn_rows.append(self.inn_last)
        self._keep_history(g, inn, nh + due)
        considered = ~np.isnan(inn["nis"][new])
        p_upd_t, p_upd = inn["pt"][new][considered], inn["p"][new][considered]
        self.p_fix = p_upd          # each considered fix's own posterior (the smoother's event), before the below
        post = inn.get("p_post")
        if post:        # the NEES at a fix epoch with aiding updates after the fix: P after them (_p_after_aiding)
            row = np.cumsum(considered) - 1
            p_upd = p_upd.copy()
            for j, pj in post.items():
                if nh <= j < nh + due and considered[j - nh]:
                    p_upd[row[j - nh]] = pj
        r = {"t": float(t[-1]), "th": th[-1].copy(), "vv": vv[-1].copy(),
             "gy": gy[-1].copy() if inst else None, "ac": ac[-1].copy() if inst else None,
             "o": {k: v[-1].copy() for k, v in o.items()}}
        self.row = r
        keep = slice(0, L) if first else slice(1, L)
        lat, lon, h, vel, quat, ba_h, bg_h = (o[k][keep] for k in ("lat", "lon", "h", "vel", "quat", "ba", "bg"))
        if self.mode == "open":
            dx_h = o["dx"][keep]
            lat, lon, h, vel, quat = correct_open_loop(lat, lon, h, vel, quat, dx_h)
            ba_h = ba_h + dx_h[:, 9:12]
            bg_h = bg_h + dx_h[:, 12:15]
        xs_h = None
        if self.n_imu > 15:
            if first and L > 1:
                o["u"][0] = o["u"][1]       # (row 0 is the initial state: no step yet)
            xs_h = o["xs"][keep][:, :self.n_imu - 15].copy()
            if self.mode == "open":
                xs_h += o["dx"][keep][:, 15:self.n_imu]
        tt = t[keep]
        self.epochs += len(tt)
        extra = None if xs_h is None else {"imu_errors": xs_h, "imu_rates": o["u"][keep].copy()}
        if ext_h is not None:
            extra = {**(extra or {}), **{st.name: ext_h[keep, i].copy() for i, st in enumerate(self.aid.states)}}
        res = Result(name=self.name, t=tt, lat=lat, lon=lon, h=h, vel=vel, quat=quat, bias_accel=ba_h,
                     bias_gyro=bg_h, sigma=_strip_markov(o["sig"][keep], self.ns, self.i_h, self.n_h),
                     cov_att=o["catt"][keep],
                     innovations=None,
                     p_update_t=p_upd_t, p_update=p_upd, meta={"init": self.init.method, "states": self.n_imu},
                     extra=extra)
        if self.consider is not None:
            op = self.mode == "open"
            self.consider.apply(res, vv[keep], quat_lin=o["quat"][keep], ba_lin=o["ba"][keep] if op else None,
                                dx=o["dx"][keep] if op else None)
        return res

    def _run_aided(self, run, t, o, inn, g, nh, due, aid_epochs, k_base, k_end_last, ck):
        """The kernel over rows 1 .. len(t) - 1 stopping at each aiding epoch (the run's epochs
        ``aid_epochs``, row = epoch - k_base), where the schedule's updates are applied to the state and
        the row's outputs rewritten (as ekf._run over the whole log); with aiding states (the odometer
        scale factor) also at each fix's epoch, their estimate kept per row (returned, else None)."""
        kn, aid, L = self.kn, self.aid, len(t)
        stops = np.asarray(aid_epochs, dtype=np.int64) - k_base
        is_aid = None
        ext_h = None
        if aid.states:
            k_fix = np.searchsorted(t, np.asarray(g["t"][nh:nh + due], dtype=float) - 1e-6)
            is_aid = np.zeros(L, dtype=bool)
            is_aid[stops] = True
            stops = np.union1d(stops, k_fix[(k_fix >= 1) & (k_fix < L)]).astype(np.int64)
            ext_h = np.empty((L, len(aid.states)))
            ext_h[0] = self.ext_cur
        n_st = len(aid.states)
        oo = o if self.mode == "open" else {**o, "dx": None}
        k = 1
        for at in list(stops) + [-1]:
            at = int(at)
            k_end = at + 1 if at >= 0 else L
            if k_end > k:
                run(k, k_end, at if at >= 0 else k_end_last)
                if ext_h is not None:
                    ext_h[k:k_end] = self.ext_cur
            k = max(k, k_end)
            if at < 0:
                break
            if is_aid is None or is_aid[at]:
                dt = t[at] - t[at - 1]
                if dt > 0:
                    aid.apply(k_base + at, self.s, self.ba, self.bg, self.P, self.dx, self.prev[0:3] / dt)
                    _write_epoch(oo, at, self.s, self.ba, self.bg, self.P, self.dx, self.n_imu)
                    # the fixes of this epoch: P after the epoch's aiding updates for their NEES (_run)
                    j = int(self.ist[0]) - 1
                    while j >= 0 and inn["pt"][j] == t[at]:
                        inn.setdefault("p_post", {})[j] = self.P.copy()
                        j -= 1
                    every, ck_p, k_off = ck
                    if every > 0 and (at + k_off) % every == 0:    # the smoother's checkpoint: P after the updates
                        ck_p[(at + k_off) // every] = self.P
            if ext_h is not None:
                x = self.s[10 + self.ns - kn.N_CORE - n_st:]
                if self.mode_i == kn.MODE_OPEN:
                    x = x + self.dx[self.ns - n_st:]
                self.ext_cur = np.array(x, dtype=float)
                ext_h[at] = self.ext_cur
        return ext_h

    def finish(self) -> tuple[Innovations | None, dict]:
        """The innovations of the run (every fix after the init time; those never due, stamped after
        the log's last epoch, not considered) and its meta (as run_filter's)."""
        fx = self.fx
        if fx is not None and len(fx["t"]):
            k = len(fx["t"])
            self.inn_rows.append({"t": fx["t"], "nu": np.full((k, 6), np.nan), "s": np.full((k, 6), np.nan),
                                  "nis": np.full(k, np.nan), "dof": np.zeros(k, dtype=np.int64),
                                  "ok": np.zeros(k, dtype=bool), "re": np.zeros(k, dtype=np.int64)})
        a = self.inn_rows.read()
        innovations = Innovations(t=a["t"], nu=a["nu"], s_diag=a["s"], nis=a["nis"], dof=a["dof"], accepted=a["ok"],
                                  reanchor=a["re"])
        a = None
        considered = ~np.isnan(innovations.nis)
        cfg = self.cfg
        meta = {"mode": self.mode, "fixes_used": int(innovations.accepted.sum()),
                "fixes_rejected": int((considered & ~innovations.accepted).sum()),
                "fixes_available": self.m_fix, "init": self.init.method, "init_note": self.init.note,
                "q_discretization": cfg.q_discretization, "mechanization": cfg.mechanization,
                "covariance_step": self.cov_step, "kernel": "numba" if self.jit else "python", "reanchors": reanchor_events(innovations),
                "aiding": None, "states": self.n_imu, **({"bias_model": "markov"} if self.i_c >= 0 else {}),
                **({"curvature_consider": True} if self.consider is not None else {}),
                **({"gnss_error_model": "markov"} if self.i_p >= 0 else {})}
        aid = self.aid
        if aid is not None:
            from ..aiding.runner import summary as aiding_summary

            rec = aid.records()
            still, counts = aid.still_meta()
            meta["aiding"] = {"sources": list(cfg.aiding.sources), "records": rec, "still": still,
                              "summary": aiding_summary(rec, counts),
                              "states": {st.name: aid.n_pre + i for i, st in enumerate(aid.states)}}
        return (innovations if self.mode != "none" else None), meta
