"""``ekf-rts``: the Rauch-Tung-Striebel fixed-interval smoother over the closed-loop error-state EKF.

The forward pass is :func:`.ekf.run_filter` in closed loop, asked to keep what the backward pass
needs (``store``): P every :data:`CHECKPOINT_EVERY` epochs and, per accepted fix, its prior P and its
correction dx (the posterior P it keeps anyway). Those arrays go to a temporary file
(``np.memmap``) once they exceed :data:`SPILL_BYTES`. The backward pass (:mod:`._rts_kernel`)
re-propagates P block by block from the checkpoints and smooths the error of the forward nominal
trajectory; the derivation and the equations are in docs/rts.md.

The result is the smoothed solution at every IMU epoch with its smoothed sigma, the smoothed P at
the fix epochs (NEES), the forward pass's innovations (a smoother has none of its own) and the
forward result itself in ``Result.forward`` (shown beside it in the recording).
"""

from __future__ import annotations

import math
import os
import tempfile

import numpy as np

from ..errors import UsageError
from .base import Result

#: epochs between stored covariance checkpoints (the backward pass holds 2 x this many 15x15 matrices)
CHECKPOINT_EVERY = 256
#: stored arrays above this size go to a temporary file; INSGPS_RTS_SPILL_MB overrides (tests, bench)
SPILL_BYTES = 64 << 20


def _spill_bytes() -> int:
    v = os.environ.get("INSGPS_RTS_SPILL_MB", "")
    return int(float(v) * (1 << 20)) if v else SPILL_BYTES


class _Store:
    """Allocates the forward pass's stored arrays: in memory, or (above the spill size) in a temporary
    folder as np.memmap, removed by :meth:`close`."""

    def __init__(self):
        self.limit = _spill_bytes()
        self.tmp = None
        self.spilled = 0
        self._maps = []

    def alloc(self, shape):
        nbytes = int(np.prod(shape)) * 8
        if nbytes <= self.limit:
            return np.empty(shape)
        if self.tmp is None:
            self.tmp = tempfile.TemporaryDirectory(prefix="insgps-rts-")
        mm = np.memmap(os.path.join(self.tmp.name, f"a{len(self._maps)}.f8"), dtype=np.float64, mode="w+",
                       shape=shape)
        self._maps.append(mm)
        self.spilled += nbytes
        return mm

    def close(self):
        for mm in self._maps:
            mm._mmap.close()
        self._maps = []
        if self.tmp is not None:
            self.tmp.cleanup()
            self.tmp = None


def run_rts(log, cfg, init, name, progress=None) -> Result:
    from . import _rts_kernel as kn
    from ._ekf_kernel import f_csr
    from .ekf import reset_mode, run_filter

    if float(getattr(cfg, "covariance_step", 0.0) or 0.0) > 0:
        raise UsageError("ekf-rts needs [filter] covariance_step = 0 (P propagated at every IMU sample: the "
                         "backward pass re-propagates it with the same steps)")
    store_mem = _Store()
    store = {"ck_every": CHECKPOINT_EVERY, "alloc": store_mem.alloc}
    try:
        fwd = run_filter(log, cfg, init, "closed", f"{name}.forward", progress=progress, store=store)
        t = store["t"]
        n = len(t)
        ok = store["ok"]
        pt = store["p_upd_t"]
        ev_j = np.flatnonzero(ok).astype(np.int64)
        ev_k = np.searchsorted(t, pt[ev_j]).astype(np.int64)
        p_all = store["p_upd"]
        if "aid_k" in store:
            # the aiding updates: one event per epoch (rows m_fix.. of r_pm, r_dx, p_all), after the epoch's
            # fixes (the kernel applies the fixes, the aiding schedule its updates after them)
            m_fix = len(ok)
            a_k = np.asarray(store["aid_k"], dtype=np.int64)
            a_j = m_fix + np.arange(len(a_k), dtype=np.int64)
            ev_k = np.concatenate([ev_k, a_k])
            ev_j = np.concatenate([ev_j, a_j])
            order = np.lexsort((ev_j, ev_k))
            ev_k, ev_j = ev_k[order], ev_j[order]
            p_all = store["p_all"]
        considered = np.isfinite(pt)
        pk_t = pt[considered]
        pk_k = np.unique(np.searchsorted(t, pk_t)).astype(np.int64)
        g = ev_j < len(ok)
        if len(ev_k) and (ev_k.max() >= n or np.any(t[ev_k[g]] != pt[ev_j[g]])):
            raise RuntimeError("ekf-rts: a fix epoch is not an IMU epoch of the forward pass")

        ns = store["ck_p"].shape[1]          # error states (15 core, then extra ones)
        s = {"lat": np.empty(n), "lon": np.empty(n), "h": np.empty(n), "vel": np.empty((n, 3)),
             "quat": np.empty((n, 4)), "ba": np.empty((n, 3)), "bg": np.empty((n, 3)), "sig": np.empty((n, ns)),
             "catt": np.empty((n, 3, 3))}
        s_pk = np.empty((max(len(pk_k), 1), ns, ns))
        ratio = np.zeros(ns)
        fptr, fcol = f_csr(ns)
        L = CHECKPOINT_EVERY
        v3 = lambda x: np.array(x, dtype=float).reshape(3)  # noqa: E731
        fa = np.array([0.0 if math.isinf(x) else -1.0 / x for x in cfg.tau_accel])
        fg = np.array([0.0 if math.isinf(x) else -1.0 / x for x in cfg.tau_gyro])
        p_upd = p_all if len(p_all) else np.zeros((1, ns, ns))
        bad = kn.smooth(L, np.asarray(store["ck_p"]), fwd.lat, fwd.lon, fwd.h, fwd.vel, fwd.quat, fwd.bias_accel,
                        fwd.bias_gyro, fwd.sigma, t, store["dv"], v3(cfg.q_accel), v3(cfg.q_gyro),
                        v3(cfg.q_bias_accel), v3(cfg.q_bias_gyro), fa, fg, cfg.q_discretization != "first",
                        fptr, fcol, ev_k, ev_j, p_upd, np.asarray(store["r_pm"]), np.asarray(store["r_dx"]), pk_k,
                        s["lat"], s["lon"], s["h"], s["vel"], s["quat"], s["ba"], s["bg"], s["sig"], s["catt"],
                        s_pk, ratio, np.empty((L, ns, ns)), np.empty((L, ns, ns)), np.empty(L),
                        np.zeros((1, ns, ns)), np.zeros((1, ns, ns)), np.zeros((1, ns)), len(ok), reset_mode(cfg))
        spilled = store_mem.spilled
    finally:
        store.clear()
        store_mem.close()
    if bad >= 0:
        raise RuntimeError(f"ekf-rts: the prior P of {'fix' if bad < len(ok) else 'aiding event'} "
                           f"{bad if bad < len(ok) else bad - len(ok)} is not positive definite")
    # the smoothed P at each considered fix's epoch (as the forward result keeps P at those epochs)
    row = np.searchsorted(pk_k, np.searchsorted(t, pk_t))
    meta = dict(fwd.meta)
    meta.update({"smoother": "rts", "forward": fwd.name, "checkpoint_every": L, "spilled_bytes": int(spilled),
                 "sigma_ratio_max": ratio.tolist(),
                 "note": "innovations and NIS are the forward pass's"})
    res = Result(name=name, t=fwd.t, lat=s["lat"], lon=s["lon"], h=s["h"], vel=s["vel"], quat=s["quat"],
                 bias_accel=s["ba"], bias_gyro=s["bg"], sigma=s["sig"], cov_att=s["catt"],
                 innovations=fwd.innovations, p_update_t=pk_t, p_update=s_pk[row] if len(pk_k) else s_pk[:0],
                 meta=meta)
    res.forward = fwd
    return res
