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
    from .ekf import markov_index, markov_q, reset_mode, run_filter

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
        n_sig = fwd.sigma.shape[1]           # the sigma output (not the Gauss-Markov turn-on states)
        i_c = markov_index(cfg, 15)
        s = {"lat": np.empty(n), "lon": np.empty(n), "h": np.empty(n), "vel": np.empty((n, 3)),
             "quat": np.empty((n, 4)), "ba": np.empty((n, 3)), "bg": np.empty((n, 3)), "sig": np.empty((n, n_sig)),
             "catt": np.empty((n, 3, 3))}
        s_pk = np.empty((max(len(pk_k), 1), ns, ns))
        ratio = np.zeros(ns)
        fptr, fcol = f_csr(ns, 15, i_c >= 0)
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
                        np.zeros((1, ns, ns)), np.zeros((1, ns, ns)), np.zeros((1, ns)), len(ok), reset_mode(cfg),
                        0, n, 0, (n - 1) // L, np.zeros(ns), np.zeros((ns, ns)), i_c, markov_q(cfg))
        spilled = store_mem.spilled
        dv = np.asarray(store["dv"]) if _consider_on(cfg) else None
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
                 "sigma_ratio_max": ratio[:n_sig].tolist(),
                 "note": "innovations and NIS are the forward pass's"})
    res = Result(name=name, t=fwd.t, lat=s["lat"], lon=s["lon"], h=s["h"], vel=s["vel"], quat=s["quat"],
                 bias_accel=s["ba"], bias_gyro=s["bg"], sigma=s["sig"], cov_att=s["catt"],
                 innovations=fwd.innovations, p_update_t=pk_t, p_update=s_pk[row] if len(pk_k) else s_pk[:0],
                 meta=meta)
    res.forward = fwd
    if dv is not None:
        # [filter] curvature_consider: the reported covariance of the smoothed rows and of the forward pass's
        # (after the backward pass, which takes the filter's own sigma and P)
        from .curvature import Consider

        Consider().apply(res, dv, copy=False)
        Consider().apply(fwd, dv)
        res.meta["curvature_consider"] = fwd.meta["curvature_consider"] = True
    return res


def _consider_on(cfg) -> bool:
    from .ekf import _consider_on as on

    return on(cfg)


class _Spill:
    """A temporary file of float64 rows of ``cols`` columns (anonymous: gone when closed): appended or
    written at a row, read back by rows with file reads (nothing mapped)."""

    def __init__(self, cols: int):
        self.cols = int(cols)
        self.f = tempfile.TemporaryFile(prefix="insgps-rts-")
        self.rows = 0            # rows appended (or written up to)
        self.nbytes = 0          # bytes written

    def append(self, a):
        self.write_at(self.rows, a)

    def write_at(self, row: int, a):
        a = np.ascontiguousarray(a, dtype=np.float64).reshape(-1, self.cols)
        if not len(a):
            return
        self.f.seek(int(row) * self.cols * 8)
        self.f.write(memoryview(a).cast("B"))
        self.rows = max(self.rows, int(row) + len(a))
        self.nbytes += a.nbytes

    def read(self, a: int, b: int) -> np.ndarray:
        out = np.empty((max(int(b) - int(a), 0), self.cols))
        if len(out):
            self.f.seek(int(a) * self.cols * 8)
            got = self.f.readinto(memoryview(out).cast("B"))
            if got != out.nbytes:
                raise OSError(f"ekf-rts: the temporary spill file ended early ({got} of {out.nbytes} bytes at row {a})")
        return out

    def close(self):
        if self.f is not None:
            self.f.close()
            self.f = None


def _col(a, i, j=None):
    """Columns i:j of a spill block as a C-contiguous array (the kernel's signature)."""
    return np.ascontiguousarray(a[:, i] if j is None else a[:, i:j])


class _Columns:
    """Rows of named column groups (``widths``: name -> columns; a shape (w1, w2) is read back as
    (rows, w1, w2)), each group in a temporary file of its own (a :class:`_Spill`): written from the
    arrays as they are and read back by row range straight into C-contiguous arrays, so neither a
    row-major block is assembled on the way in nor its columns copied out on the way back (on 1 h at
    200 Hz: the 200 MB of forward rows and the 240 MB of smoothed rows, each twice)."""

    def __init__(self, widths: dict):
        self.shapes = {k: (w if isinstance(w, tuple) else (w,)) for k, w in widths.items()}
        self.sp = {k: _Spill(int(np.prod(sh))) for k, sh in self.shapes.items()}

    @property
    def rows(self) -> int:
        return min(sp.rows for sp in self.sp.values())

    @property
    def nbytes(self) -> int:
        return sum(sp.nbytes for sp in self.sp.values())

    def write_at(self, row: int, **arrays) -> None:
        for k, a in arrays.items():
            self.sp[k].write_at(row, a)

    def append(self, **arrays) -> None:
        self.write_at(self.rows, **arrays)

    def read(self, a: int, b: int) -> dict:
        """{name: rows [a, b) of the group: (m,) for one column, (m, w) or (m, w1, w2)}."""
        out = {}
        for k, sp in self.sp.items():
            x = sp.read(a, b)
            sh = self.shapes[k]
            out[k] = x.reshape(-1) if sh == (1,) else x.reshape((-1,) + sh)
        return out

    def files(self) -> list:
        return [sp.f for sp in self.sp.values()]

    @property
    def closed(self) -> bool:
        return all(sp.f is None for sp in self.sp.values())

    def close(self) -> None:
        for sp in self.sp.values():
            sp.close()


class RtsRun:
    """``ekf-rts`` over the log chunk by chunk, memory O(chunk): the numbers of :func:`run_rts` bit for bit.

    :meth:`feed` runs the forward pass (:class:`.ekf.FilterRun` in closed loop, asked to keep what the
    backward pass needs, as run_filter's ``store``) and returns the chunk's forward rows (the Result named
    ``NAME.forward``); it appends to temporary files the forward rows (nominal state, sigma, the IMU
    velocity increment), the P checkpoints and per accepted fix its posterior P, prior P and correction.
    After the last chunk :meth:`smoothed` runs the backward pass (:func:`._rts_kernel.smooth`) over
    super-blocks of ``rows`` epochs (whole checkpoint blocks) from the end, the adjoint pair carried from
    one to the one before, writes the smoothed rows to a third file and yields them in time order, ``rows``
    epochs at a time (Results named NAME, ``p_update`` the smoothed P at the considered fixes in them).
    :meth:`finish` gives the smoother's (innovations, meta) (the forward pass's innovations, as run_rts),
    :meth:`forward_finish` the forward pass's. The IMU record must have no gap the pipeline restarts at
    (FilterRun takes none): restarted after IMU gaps, each piece is an RtsRun of a gaps.SegmentedRun.
    With --aiding (``aiding_input`` = (gps, odometer) of the run, as FilterRun's) each aiding epoch's
    accepted updates are one more event (prior P, composed correction, P after; aiding.runner
    keep_events), spilled beside the fixes' in time order (a fix before the aiding event of its epoch,
    as run_rts orders them)."""

    #: forward rows: t, lat, lon, h, vel, quat, ba, bg, dv (the IMU velocity increment), then sigma (ns)
    _F = {"t": 1, "lat": 1, "lon": 1, "h": 1, "vel": 3, "quat": 4, "ba": 3, "bg": 3, "dv": 3}
    #: smoothed rows: t, lat, lon, h, vel, quat, ba, bg, cov_att (3 x 3), then sigma (ns)
    _S = {"t": 1, "lat": 1, "lon": 1, "h": 1, "vel": 3, "quat": 4, "ba": 3, "bg": 3, "catt": (3, 3)}

    def __init__(self, info, cfg, init, name: str, jit: bool | None = None, rows: int | None = None,
                 aiding_input=None):
        from ..chunks import CHUNK_ROWS
        from .ekf import FilterRun

        if float(getattr(cfg, "covariance_step", 0.0) or 0.0) > 0:
            raise UsageError("ekf-rts needs [filter] covariance_step = 0 (P propagated at every IMU sample: the "
                             "backward pass re-propagates it with the same steps)")
        n_imu = int(getattr(cfg, "states", 15) or 15)
        if n_imu > 15:
            raise UsageError(f"[filter] states = {n_imu}: the RTS smoother (ekf-rts) has the 15-state model only; "
                             "run ekf-closed / ekf-open, or states = 15")
        from .ekf import markov_index

        self.i_c = markov_index(cfg, n_imu)           # the Gauss-Markov turn-on states' index (-1: none)
        self.fwd = FilterRun(info, cfg, init, "closed", f"{name}.forward", jit=jit, aiding_input=aiding_input,
                             smoother=True)
        self.fwd.keep = self._keep
        self.name, self.cfg = name, cfg
        self.L = CHECKPOINT_EVERY
        self.rows = max(int(rows or CHUNK_ROWS) // self.L, 1) * self.L     # whole checkpoint blocks
        ns = self.ns = self.fwd.ns
        self.n_sig = self.fwd.n_sig                     # the sigma output (not the turn-on states)
        self.sp_fwd = _Columns({**self._F, "sig": self.n_sig})
        self.sp_ck = _Spill(ns * ns)
        self.sp_ev = _Spill(2 * ns * ns + ns)          # per event (accepted fix, aiding epoch): posterior P, prior P, dx
        self.sp_out = self.sp_pk = None
        self.sp_ck.append(self.fwd.P)                   # checkpoint 0: P at the first epoch
        self.n = 0                                      # forward epochs
        self.n_fix = 0                                  # fixes passed (considered or not) before this chunk
        self.ev_k, self.ev_fix, self.pk_k, self.pk_t = [], [], [], []     # ev_fix: the fix's number, -1 - i: aiding
        self._call = None
        self._fwd_end = None
        self.consider = _consider_on(cfg)     # [filter] curvature_consider: forward rows and smoothed rows
        if self.consider:
            from .curvature import Consider

            self.c_fwd = Consider()
        self._ratio = None
        self._spilled = 0

    def _keep(self, t, vv, k_off, nh, m):
        L, ns = self.L, self.ns
        kl = k_off % L
        ck = np.empty(((len(t) - 1 + kl) // L + 1, ns, ns))
        r_pm, r_dx = np.empty((max(m, 1), ns, ns)), np.empty((max(m, 1), ns))
        self._call = (vv, kl, nh, ck, r_pm, r_dx)
        return L, ck, r_pm, r_dx, kl

    def feed(self, chunk):
        """The forward pass over the chunk; its Result (NAME.forward), None before the init time."""
        rc = self.fwd.feed(chunk)
        if rc is None or self._call is None:
            return rc
        vv, kl, nh, ck, r_pm, r_dx = self._call
        self._call = None
        ns, L, m = self.ns, self.L, len(rc.t)
        first = self.n == 0
        self.sp_fwd.append(t=rc.t, lat=rc.lat, lon=rc.lon, h=rc.h, vel=rc.vel, quat=rc.quat, ba=rc.bias_accel,
                           bg=rc.bias_gyro, dv=vv if first else vv[1:], sig=rc.sigma)
        # the checkpoints this call wrote: epochs k_off + 1 .. k_off + len(t) - 1 that are multiples of L
        n_rows = m + (0 if first else 1)
        a, b = (kl + L) // L, (n_rows - 1 + kl) // L
        if b >= a:
            self.sp_ck.append(ck[a:b + 1])
        # the fixes of this call: the considered ones' epochs (the smoothed P goes there), the accepted ones
        part = self.fwd.inn_last
        considered = ~np.isnan(part["nis"])
        okc = part["ok"][considered]
        pt = rc.p_update_t
        kk = self.n + np.searchsorted(rc.t, pt)
        acc = np.flatnonzero(part["ok"])
        k_acc = kk[okc]
        if len(k_acc) and (k_acc.max() >= self.n + m or np.any(rc.t[k_acc - self.n] != pt[okc])):
            raise RuntimeError("ekf-rts: a fix epoch is not an IMU epoch of the forward pass")
        ev_fix = (self.n_fix + acc).astype(np.int64)
        ev = np.empty((len(acc), 2 * ns * ns + ns))
        ev[:, :ns * ns] = self.fwd.p_fix[okc].reshape(len(acc), ns * ns)      # the fix's own posterior
        ev[:, ns * ns:2 * ns * ns] = r_pm[nh + acc].reshape(len(acc), ns * ns)
        ev[:, 2 * ns * ns:] = r_dx[nh + acc]
        aev = self.fwd.kept_events
        if aev is not None and len(aev[0]):
            # the aiding events of the call: after the fixes of their epoch
            a_k, prior, dx, post = aev
            na = len(a_k)
            ea = np.empty((na, 2 * ns * ns + ns))
            ea[:, :ns * ns] = post.reshape(na, -1)
            ea[:, ns * ns:2 * ns * ns] = prior.reshape(na, -1)
            ea[:, 2 * ns * ns:] = dx
            n_aid = sum(len(x) for x in self.ev_fix) - sum(int((x >= 0).sum()) for x in self.ev_fix)
            k_all = np.concatenate([k_acc.astype(np.int64), a_k.astype(np.int64)])
            kind = np.concatenate([np.zeros(len(acc), np.int64), np.ones(na, np.int64)])
            order = np.lexsort((kind, k_all))
            ev = np.concatenate([ev, ea])[order]
            k_acc = k_all[order]
            ev_fix = np.concatenate([ev_fix, -1 - (n_aid + np.arange(na, dtype=np.int64))])[order]
        if len(ev):
            self.sp_ev.append(ev)
        self.ev_k.append(k_acc.astype(np.int64))
        self.ev_fix.append(ev_fix)
        self.pk_k.append(kk.astype(np.int64))
        self.pk_t.append(np.asarray(pt, dtype=float))
        self.n_fix += len(part["t"])
        self.n += m
        if self.consider:       # after the filter's own sigma is stored (the backward pass takes it)
            self.c_fwd.apply(rc, vv if first else vv[1:])
        return rc

    def _backward(self):
        from . import _rts_kernel as kn
        from ._ekf_kernel import f_csr
        from .ekf import markov_q, reset_mode

        cfg, n, L, ns = self.cfg, self.n, self.L, self.ns
        cat = (lambda xs, dt: np.concatenate(xs).astype(dt) if xs else np.zeros(0, dt))  # noqa: E731
        ev_k, ev_fix = cat(self.ev_k, np.int64), cat(self.ev_fix, np.int64)
        self.pk_k, self.pk_t = cat(self.pk_k, np.int64), cat(self.pk_t, float)
        self.pk_u = pk_u = np.unique(self.pk_k)
        self.ev_k = self.ev_fix = None
        self.sp_out = _Columns({**self._S, "sig": self.n_sig})
        self.sp_pk = _Spill(ns * ns)
        ratio = np.zeros(ns)
        self._ratio = ratio
        if n == 0:
            return
        fptr, fcol = f_csr(ns, 15, self.i_c >= 0)
        v3 = lambda x: np.array(x, dtype=float).reshape(3)  # noqa: E731
        fa = np.array([0.0 if math.isinf(x) else -1.0 / x for x in cfg.tau_accel])
        fg = np.array([0.0 if math.isinf(x) else -1.0 / x for x in cfg.tau_gyro])
        consts = (v3(cfg.q_accel), v3(cfg.q_gyro), v3(cfg.q_bias_accel), v3(cfg.q_bias_gyro), fa, fg,
                  cfg.q_discretization != "first", fptr, fcol)
        rmode = reset_mode(cfg)      # what the forward's reset did to P at each fix (every event is a GNSS fix)
        lam, Lam = np.zeros(ns), np.zeros((ns, ns))
        work = (np.empty((L, ns, ns)), np.empty((L, ns, ns)), np.empty(L),
                np.zeros((1, ns, ns)), np.zeros((1, ns, ns)), np.zeros((1, ns)))
        nb = (n - 1) // L + 1
        B = self.rows // L
        for sb in range((nb - 1) // B, -1, -1):
            b_lo, b_hi = sb * B, min(nb - 1, sb * B + B - 1)
            k0, k1 = b_lo * L, min(n, (b_hi + 1) * L)
            off = k0 - 1 if k0 > 0 else 0
            fw = self.sp_fwd.read(off, k1)
            ck = self.sp_ck.read(b_lo, b_hi + 1).reshape(-1, ns, ns)
            i0, i1 = (int(x) for x in np.searchsorted(ev_k, [k0, k1]))
            ev = self.sp_ev.read(i0, i1)
            # the kernel's event rows: the fixes first, then the aiding events (j >= their count), each in time order
            is_fix = ev_fix[i0:i1] >= 0
            m_f = int(is_fix.sum())
            rank = np.empty(i1 - i0, dtype=np.int64)
            rank[is_fix] = np.arange(m_f)
            rank[~is_fix] = m_f + np.arange(i1 - i0 - m_f)
            ev_rows = np.empty_like(ev)
            ev_rows[rank] = ev
            if i1 > i0:
                p_upd = np.ascontiguousarray(ev_rows[:, :ns * ns].reshape(-1, ns, ns))
                r_pm = np.ascontiguousarray(ev_rows[:, ns * ns:2 * ns * ns].reshape(-1, ns, ns))
                r_dx = _col(ev_rows, 2 * ns * ns, 2 * ns * ns + ns)
            else:
                p_upd, r_pm, r_dx = np.zeros((1, ns, ns)), np.zeros((1, ns, ns)), np.zeros((1, ns))
            del ev, ev_rows
            u0, u1 = (int(x) for x in np.searchsorted(pk_u, [k0, k1]))
            nr = k1 - off
            s = {"lat": np.empty(nr), "lon": np.empty(nr), "h": np.empty(nr), "vel": np.empty((nr, 3)),
                 "quat": np.empty((nr, 4)), "ba": np.empty((nr, 3)), "bg": np.empty((nr, 3)), "sig": np.empty((nr, self.n_sig)),
                 "catt": np.empty((nr, 3, 3))}
            s_pk = np.empty((max(u1 - u0, 1), ns, ns))
            bad = kn.smooth(L, ck, fw["lat"], fw["lon"], fw["h"], fw["vel"], fw["quat"], fw["ba"], fw["bg"],
                            fw["sig"], fw["t"], fw["dv"], *consts, ev_k[i0:i1], rank, p_upd, r_pm, r_dx,
                            np.ascontiguousarray(pk_u[u0:u1]),
                            s["lat"], s["lon"], s["h"], s["vel"], s["quat"], s["ba"], s["bg"], s["sig"], s["catt"],
                            s_pk, ratio, *work, m_f, rmode, off, n, b_lo, b_hi, lam, Lam, self.i_c, markov_q(cfg))
            if bad >= 0:
                e = int(ev_fix[i0 + int(np.flatnonzero(rank == bad)[0])])
                raise RuntimeError(f"ekf-rts: the prior P of {f'fix {e}' if e >= 0 else f'aiding event {-1 - e}'} "
                                   "is not positive definite")
            r = k0 - off
            self.sp_out.write_at(k0, t=fw["t"][r:], **{k: s[k][r:] for k in self._S if k != "t"}, sig=s["sig"][r:])
            if u1 > u0:
                self.sp_pk.write_at(u0, s_pk[:u1 - u0])
            del fw, ck, s, s_pk

    def smoothed(self, rows: int | None = None, start: int = 0):
        """After the last chunk: the backward pass, then the smoothed rows in time order from epoch
        ``start``, ``rows`` epochs (default the run's super-block) per Result."""
        if self.sp_out is None:
            self._backward()
        rows = int(rows or self.rows)
        ns = self.ns
        meta = {"init": self.fwd.init.method, "states": 15}
        consider = None
        if self.consider and start == 0:      # [filter] curvature_consider, over the rows in order
            from .curvature import Consider

            consider = Consider()
        for a in range(int(start), self.n, rows):
            b = min(self.n, a + rows)
            o = self.sp_out.read(a, b)
            c0, c1 = (int(x) for x in np.searchsorted(self.pk_k, [a, b]))
            u0, u1 = (int(x) for x in np.searchsorted(self.pk_u, [a, b]))
            pk = self.sp_pk.read(u0, u1).reshape(-1, ns, ns)
            row = np.searchsorted(self.pk_u, self.pk_k[c0:c1]) - u0
            res = Result(name=self.name, t=o["t"], lat=o["lat"], lon=o["lon"], h=o["h"], vel=o["vel"], quat=o["quat"],
                         bias_accel=o["ba"], bias_gyro=o["bg"], sigma=o["sig"], cov_att=o["catt"], innovations=None,
                         p_update_t=self.pk_t[c0:c1].copy(), p_update=pk[row], meta=dict(meta))
            if consider is not None:
                consider.apply(res, self.sp_fwd.sp["dv"].read(a, b).reshape(-1, 3), copy=False)
            yield res

    def last_smoothed(self):
        """After the last chunk: the last epoch's smoothed row (a 1-row Result; the backward pass runs
        first if it has not): where a run restarted after an IMU gap carries its state from."""
        return next(self.smoothed(1, start=self.n - 1))

    def forward_finish(self):
        """The forward pass's (innovations, meta), as FilterRun.finish (once, then kept)."""
        if self._fwd_end is None:
            self._fwd_end = self.fwd.finish()
            if self.consider:
                self._fwd_end[1]["curvature_consider"] = True
        return self._fwd_end

    def finish(self):
        """The smoother's (innovations, meta): those of run_rts (the forward pass's innovations); removes
        the temporary files."""
        if self.sp_out is None:
            self._backward()
        inn, fmeta = self.forward_finish()
        spills = [self.sp_fwd, self.sp_ck, self.sp_ev, self.sp_out, self.sp_pk]
        spilled = sum(sp.nbytes for sp in spills if sp is not None)
        self.close()
        meta = dict(fmeta)
        if self.consider:
            meta["curvature_consider"] = True
        meta.update({"smoother": "rts", "forward": self.fwd.name, "checkpoint_every": self.L,
                     "spilled_bytes": int(spilled), "sigma_ratio_max": self._ratio[:self.n_sig].tolist(),
                     "note": "innovations and NIS are the forward pass's"})
        return inn, meta

    def close(self):
        for sp in (self.sp_fwd, self.sp_ck, self.sp_ev, self.sp_out, self.sp_pk):
            if sp is not None:
                sp.close()
