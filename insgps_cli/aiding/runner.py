"""The aiding updates inside the EKF's loop: which IMU epochs get which update, and the updates.

The filter (estimators/ekf.py) runs its compiled kernel up to each epoch of :attr:`Schedule.epochs`
and then calls :meth:`Schedule.apply` with its state arrays (navigation state s, bias estimates,
P, dx), which it updates in place: every source due at that epoch, each a measurement model of its
own module (z, H, R), gated and applied in Joseph form (:mod:`.update`), then the closed-loop reset.
P may be larger than 15 x 15: the models fill only their columns.

Per source the schedule keeps one row per update considered: time, innovation, diag S, NIS,
degrees of freedom, accepted by the gate (``records()``), and the standstill detector's decisions
at the IMU epochs (``still``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .. import earth, rotation
from .base import NavPoint, gyro_error_columns
from .update import gate_threshold, kalman_update


class State(NamedTuple):
    """An aiding error state appended after the IMU ones."""

    name: str
    init: float         # initial estimate
    sigma: float        # initial 1-sigma

#: consecutive gate-refused ZUPTs of one standstill after which the velocity covariance gives way
ZUPT_REANCHOR_AFTER = 5


class _Rows:
    """Float rows appended one at a time, kept in an array that grows by doubling (a long log has
    10^5-10^6 aiding updates: a Python list of small arrays or tuples would take ~5-10x the room)."""

    def __init__(self, width):
        self.n, self.buf = 0, np.empty((64, width))

    def add(self, *parts):
        if self.n == len(self.buf):
            self.buf = np.concatenate([self.buf, np.empty_like(self.buf)])
        self.buf[self.n] = np.concatenate([np.ravel(np.asarray(p, dtype=float)) for p in parts])
        self.n += 1

    def __len__(self):
        return self.n

    def array(self):
        return self.buf[:self.n].copy()


class _Records:
    def __init__(self, name, components):
        self.name, self.components = name, components
        self.rows = _Rows(3 + 2 * len(components))       # t, nu (m), s (m), nis, accepted

    def add(self, t, nu, s, nis, ok):
        self.rows.add(t, nu, s, nis, float(bool(ok)))

    def arrays(self):
        m, b = len(self.components), self.rows.array()
        return {"t": b[:, 0], "nu": b[:, 1:1 + m].copy(), "s": b[:, 1 + m:1 + 2 * m].copy(),
                "nis": b[:, 1 + 2 * m].copy(), "accepted": b[:, 2 + 2 * m] != 0.0, "dof": m,
                "components": list(self.components)}


class _StillIntervals:
    """The standstill decisions of the filter's epochs, given block by block, as intervals [start, end]
    (ekf.still_intervals of the whole series) and counts."""

    def __init__(self):
        self.done, self.open_t, self.last_t, self.count, self.total = [], None, None, 0, 0

    def add(self, t, still):
        still = np.asarray(still, dtype=bool)
        self.count += int(still.sum())
        self.total += len(still)
        if not len(still):
            return
        d = np.diff(np.concatenate([[0], still.astype(np.int8), [0]]))
        starts, ends = list(np.flatnonzero(d == 1)), list(np.flatnonzero(d == -1) - 1)
        prev, self.open_t = self.open_t, None
        if prev is not None:
            if still[0]:
                starts[0] = None          # the run of the block before goes on
            else:
                self.done.append((prev, self.last_t))
        for a, b in zip(starts, ends):
            ta = prev if a is None else float(t[a])
            if b == len(still) - 1:
                self.open_t = ta          # may go on in the next block
            else:
                self.done.append((ta, float(t[b])))
        self.last_t = float(t[-1])

    def intervals(self):
        rows = self.done + ([(self.open_t, self.last_t)] if self.open_t is not None else [])
        return np.array(rows, dtype=float).reshape(-1, 2)


class Schedule:
    """Aiding for one run: ``t`` = the filter's IMU epochs (the log's from index ``k0``), the whole
    run's at once. :meth:`streamed` builds the schedule of a run fed chunk by chunk (ekf.FilterRun):
    its :attr:`detector` (a :class:`.stillness.StillStream`, None without ZUPT/ZARU) decides the
    standstill epochs as the samples come, and :meth:`extend` schedules each block of epochs once
    their decisions are known; the updates are those of the whole-run schedule, bit for bit."""

    def __init__(self, log, acfg, t, k0, feedback, reset, n_imu=15, smoother=False, n_pre=None):
        from . import stillness

        imu = log.imu
        dt = imu.dt_nominal if len(imu.t) > 1 else 0.01
        self._setup(acfg, dt, log.gps, log.odometer, feedback, reset, n_imu, smoother, float(t[0]) if len(t) else 0.0,
                    n_pre)
        still = gmean = None
        if self.need_still:
            gps, odo = log.gps, log.odometer
            still, gmean = stillness.detect(
                imu.t, imu.gyro, imu.accel, window=acfg.still_window, accel_std=acfg.still_accel_std,
                gyro_rate=acfg.still_gyro, gps_t=None if gps is None else gps.t,
                gps_vel=None if gps is None else gps.vel, gnss_speed=acfg.still_gnss_speed,
                odo_t=None if odo is None else odo.t, odo_speed=None if odo is None else odo.speed,
                odo_speed_max=acfg.still_odometer_speed)
            n = len(t)
            still, gmean = still[k0:k0 + n], gmean[k0:k0 + n]
            self.still = still
        self.epochs = self.extend(0, t, still, gmean)

    @classmethod
    def streamed(cls, acfg, dt, gps, odometer, feedback, reset, n_imu=15, t0=0.0, smoother=False, n_pre=None):
        """The schedule of a chunked run (see the class); ``dt``: the IMU record's median step, ``gps``
        and ``odometer`` the run's whole series (the detector's GNSS / odometer criteria)."""
        from . import stillness

        self = cls.__new__(cls)
        self._setup(acfg, dt, gps, odometer, feedback, reset, n_imu, smoother, t0, n_pre)
        self.detector = None
        if self.need_still:
            self.detector = stillness.StillStream(
                dt, window=acfg.still_window, accel_std=acfg.still_accel_std, gyro_rate=acfg.still_gyro,
                gps_t=None if gps is None else gps.t, gps_vel=None if gps is None else gps.vel,
                gnss_speed=acfg.still_gnss_speed, odo_t=None if odometer is None else odometer.t,
                odo_speed=None if odometer is None else odometer.speed, odo_speed_max=acfg.still_odometer_speed)
        return self

    def _setup(self, acfg, dt, gps, odo, feedback, reset, n_imu, smoother, t0, n_pre=None):
        from . import nhc, odometer, zupt

        #: the error states of the aiding sources, appended after the filter's own n_pre (the n_imu IMU
        #: error states, then the six Gauss-Markov turn-on states with [filter] bias_model = "markov", whose
        #: H columns are zero: every aiding model sees the total biases 9-14) in this order (the odometer
        #: scale factor: index n_pre); no dynamics (F rows empty), their random walk added to P before each
        #: update that uses them (nothing depends on them in between)
        self.n_imu, self.states = int(n_imu), []
        self.n_pre = int(n_imu if n_pre is None else n_pre)
        self.cfg, self.feedback, self.reset, self.dt = acfg, feedback, reset, float(dt)
        # the RTS smoother's forward pass (closed loop): each epoch's accepted updates kept as one event
        # (see keep_events); no covariance inflation (the ZUPT re-anchor uses the update with its prior P)
        self.smoother = bool(smoother)
        self.ev = None
        #: called with s after each closed-loop reset (the filter's compensation matrices, states > 15)
        self.on_reset = None
        self.nhc, self.odo_mod, self.zupt = nhc, odometer, zupt
        src = self.src = set(acfg.sources)
        self.rec = {}
        self.still = None
        self.still_iv = _StillIntervals()
        self.need_still = bool(src & {"zupt", "zaru"})
        if self.need_still:
            self._zupt_step = max(int(round(1.0 / (acfg.zupt_rate * dt))), 1)
            self._zupt_rej, self._zupt_last, self.zupt_reanchors = 0, -(1 << 40), 0
            for name in ("zupt", "zaru"):
                if name in src:
                    self.rec[name] = _Records(name, zupt.COMPONENTS if name == "zupt" else zupt.ZARU_COMPONENTS)
        if "nhc" in src:
            self._nhc_step = max(int(round(1.0 / (acfg.nhc_rate * dt))), 1)
            self.rec["nhc"] = _Records("nhc", nhc.COMPONENTS)
        self.odo = None
        if "odometer" in src:
            if odo is not None and len(odo.t):
                good = np.isfinite(odo.t) & np.isfinite(odo.speed)
                order = np.argsort(odo.t[good], kind="stable")
                self.odo = (odo.t[good][order], odo.speed[good][order])
                self._odo_i = 0           # the next sample not yet given an epoch (extend)
            self.rec["odometer"] = _Records("odometer", odometer.COMPONENTS)
            self.scale_hist = _Rows(3)    # t, estimate, sigma after each odometer update
            self.scale_index = self.n_pre
            self.states.append(State("odometer_scale", float(acfg.odometer_scale_init), float(acfg.odometer_scale_sigma)))
            self._scale_t = t0
        self.gate = {name: gate_threshold(acfg.gate_probability, len(r.components)) for name, r in self.rec.items()}
        self.lo = 0                       # the epochs [lo, lo + len(t)) of the block scheduled last (extend)
        self.t, self.due, self.gyro_mean, self.odo_at = np.empty(0), {}, None, {}

    def extend(self, k_lo, t, still, gmean):
        """Schedule the filter's epochs k_lo .. k_lo + len(t) - 1 (``t`` their stamps; ``still`` and
        ``gmean`` the detector's decisions and gyro window means there, None without ZUPT/ZARU), the
        block after the one scheduled before; returns the epochs (absolute indices) that get updates."""
        acfg, n, src = self.cfg, len(t), self.src
        t_prev = float(self.t[-1]) if (k_lo > 0 and len(self.t)) else -np.inf
        self.lo, self.t, self.gyro_mean = int(k_lo), np.asarray(t, dtype=float), gmean
        if k_lo == 0 and n and "odometer" in src:
            self._scale_t = float(self.t[0])      # the scale factor's random walk counts from the first epoch
        ks = np.arange(k_lo, k_lo + n)
        due = {}
        if still is not None:
            self.still_iv.add(self.t, still)
            grid = (ks > 0) & (ks % self._zupt_step == 0)
            for name in ("zupt", "zaru"):
                if name in src:
                    due[name] = grid & still
        if "nhc" in src:
            grid = (ks > 0) & (ks % self._nhc_step == 0)
            if "zupt" in src:
                grid &= ~still          # the ZUPT holds the whole velocity then
            due["nhc"] = grid
        if "odometer" in src and self.odo is not None:
            # a sample's epoch: the first at or after it (within one step), not the run's first
            ot, osp = self.odo
            x = ot - 1e-9
            i0 = self._odo_i
            i1 = int(np.searchsorted(x, self.t[-1], "right")) if n else i0
            i0 = max(i0, int(np.searchsorted(x, t_prev, "right")))
            self._odo_i = i1
            k = np.searchsorted(self.t, x[i0:i1])
            ok = (k + k_lo >= 1) & (k < n)
            ok[ok] &= (self.t[k[ok]] - ot[i0:i1][ok]) < self.dt + 1e-9
            grid = np.zeros(n, dtype=bool)
            self.odo_at = {}
            for kk, v in zip(k[ok], osp[i0:i1][ok]):   # the last sample wins when two fall on one epoch
                self.odo_at[int(kk) + k_lo] = float(v)
                grid[kk] = True
            due["odometer"] = grid
        self.due = due
        anyd = np.zeros(n, dtype=bool)
        for d in due.values():
            anyd |= d
        return np.flatnonzero(anyd) + k_lo

    def still_meta(self):
        """(intervals (K, 2), (still epochs, epochs)) of the epochs scheduled; None without a detector."""
        if not self.need_still:
            return None, None
        iv = self.still_iv
        return iv.intervals(), (iv.count, iv.total)

    def _nav(self, s, bg, w_ib, n):
        lat, lon, h = float(s[0]), float(s[1]), float(s[2])
        vel = np.array(s[3:6], dtype=float)
        cbn = np.array(rotation.quat_to_dcm_s(*map(float, s[6:10]))).reshape(3, 3)
        wie_n, wie_d, wen_n, wen_e, wen_d = earth.rates_s(lat, h, vel[0], vel[1])
        w_in = np.array([wie_n + wen_n, wen_e, wie_d + wen_d])
        m = self.n_imu
        x = np.array(s[10:10 + m - 15], dtype=float) if m > 15 else None
        return NavPoint(lat, lon, h, vel, cbn, np.asarray(w_ib, dtype=float), w_in, np.array(bg, dtype=float), n,
                        m, x)

    def apply(self, k, s, ba, bg, P, dx, w_ib):
        """The updates due at epoch k (index into t), on the filter's arrays in place. Closed loop:
        the measurement predicted at the navigation state (dx = 0 after each reset). Open loop: at
        the corrected solution (INS - dx; SPEC §5.5: H on the corrected solution), so that
        nu = h(corrected) - y, entered as z = nu + H dx."""
        acfg, n, r = self.cfg, P.shape[0], k - self.lo
        tk = float(self.t[r])
        ev = self.ev
        d = self.due.get("odometer")
        if d is not None and d[r]:
            # the scale factor's random walk since its last update (before the event's prior is taken)
            i = self.scale_index
            P[i, i] += acfg.odometer_scale_rw ** 2 * max(tk - self._scale_t, 0.0)
            self._scale_t = tk
        if ev is not None:
            p_prior, dx_sum, n_acc = P.copy(), np.zeros(n), 0
        for name in ("zupt", "zaru", "nhc", "odometer"):
            d = self.due.get(name)
            if d is None or not d[r]:
                continue
            if self.feedback or not np.any(dx):
                nav = self._nav(s, bg, w_ib, n)
            else:
                sc, bac, bgc, dxc = s.copy(), ba.copy(), bg.copy(), dx.copy()
                self.reset(sc, bac, bgc, dxc)
                w_c = (np.asarray(w_ib) - dx[12:15] if self.n_imu <= 15
                       else np.asarray(w_ib) - gyro_error_columns(np.asarray(w_ib, dtype=float), n, self.n_imu) @ dx)
                nav = self._nav(sc, bgc, w_c, n)
            extra = None
            if name == "zupt":
                z, H, R = self.zupt.zupt_measurement(nav, acfg.zupt_sigma)
            elif name == "zaru":
                z, H, R = self.zupt.zaru_measurement(nav, self.gyro_mean[r], acfg.zaru_sigma)
            elif name == "nhc":
                if acfg.nhc_min_speed > 0 and math.sqrt(float(nav.vel @ nav.vel)) < acfg.nhc_min_speed:
                    continue
                z, H, R = self.nhc.measurement(nav, acfg.c_bv, acfg.nhc_lever_arm, acfg.nhc_sigma)
            else:
                i = self.scale_index
                sc = self._scale(s, dx)
                z, H, R, u = self.odo_mod.measurement(nav, self.odo_at[k], acfg.c_bv, acfg.odometer_lever_arm,
                                                      acfg.odometer_sigma, scale=sc, scale_index=i)
                extra = True
            if not self.feedback:
                z = z + H @ dx
            nu, sd, nis, ok = kalman_update(P, dx, z, H, R, self.gate[name])
            if name == "zupt":
                self._zupt_q = None
                nu, sd, ok = self._zupt_reanchor(k, P, dx, z, H, R, nu, sd, nis, ok)
                if self._zupt_q is not None and ev is not None:
                    # the re-anchoring's noise came before this update (the first of the epoch: the ZUPT
                    # goes first, a refused update changes nothing): the event's prior carries it
                    assert n_acc == 0
                    p_prior[3:9, 3:9] += np.diag(self._zupt_q)

            self.rec[name].add(tk, nu, sd, nis, ok)
            if ok and ev is not None:
                _compose_reset(dx_sum, dx)
                n_acc += 1
            if ok and self.feedback:
                self.reset(s, ba, bg, dx)
                if self.on_reset is not None:
                    self.on_reset(s)        # the IMU compensation from the new scale / misalignment estimates
            if extra is not None:           # the scale factor after the update
                self.scale_hist.add(tk, self._scale(s, dx), math.sqrt(max(P[i, i], 0.0)))
        if ev is not None and n_acc:
            i = ev["n"]
            ev["prior"][i], ev["dx"][i], ev["post"][i] = p_prior, dx_sum, P
            ev["k"][i] = k
            ev["n"] = i + 1

    def _scale(self, s, dx):
        """The odometer scale factor's estimate: the nominal (closed loop), corrected by dx (open loop)."""
        i = self.scale_index
        return float(s[10 + i - 15]) + (0.0 if self.feedback else float(dx[i]))

    def keep_events(self, prior, dx, post):
        """For the RTS smoother (closed loop): the accepted aiding updates of each epoch kept as one event,
        the prior P before the first (prior[i]), the composed correction of all of them (dx[i]: the reset
        that takes the nominal before them to the one after, attitude composed on SO(3)) and the P after
        the last (post[i]); arrays of len(self.epochs) rows, filled in order (``events()``). With the
        closed-loop reset between them (P unchanged by it, G = I), successive updates at one epoch are one
        update with their measurements stacked: the backward pass goes through them as one (docs/rts.md)."""
        self.ev = {"prior": prior, "dx": dx, "post": post, "k": np.zeros(len(prior), dtype=np.int64), "n": 0}

    def events(self):
        """(epochs (E,), rows used E) of the events kept (keep_events)."""
        ev = self.ev
        return (ev["k"][:ev["n"]], ev["n"]) if ev is not None else (np.empty(0, dtype=np.int64), 0)

    def _zupt_reanchor(self, k, P, dx, z, H, R, nu, sd, nis, ok):
        """ZUPTs refused by the gate through ZUPT_REANCHOR_AFTER consecutive updates of one standstill:
        the vehicle stands (the detector says so for that long) and the INS velocity drifted beyond
        what P allows (after an outage): the velocity and attitude rows and columns of P are scaled
        by sqrt(NIS / 3) (a congruence: P stays positive definite, its correlations kept) and the
        update applied, as the GNSS gate recovery does (ekf gate_reset_after). A false detection on a
        moving vehicle does not last that long."""
        step = self._zupt_step
        if ok or not np.isfinite(nis):
            self._zupt_rej = 0
        else:
            self._zupt_rej = self._zupt_rej + 1 if k - self._zupt_last <= step else 1
        self._zupt_last = k
        if ok or self._zupt_rej < ZUPT_REANCHOR_AFTER:
            return nu, sd, ok
        if self.smoother:
            # the smoother's model must stay linear-Gaussian: the congruence D P D - P is no process noise
            # (indefinite where attitude and position correlate; docs/rts.md); a diagonal white noise of
            # the same variances, (NIS/3 - 1) P_ii on velocity and attitude, is (positive semi-definite),
            # and the event's stored prior then carries it (apply)
            q = max(nis / 3.0 - 1.0, 0.0) * np.diag(P)[3:9]
            P[3:9, 3:9] += np.diag(q)
            self._zupt_q = q
        else:
            d = np.ones(P.shape[0])
            d[3:9] = math.sqrt(nis / 3.0)           # velocity and attitude: a tilt error drives the drift
            P *= d[:, None] * d[None, :]
        nu, sd, _, ok = kalman_update(P, dx, z, H, R, np.inf)
        self._zupt_rej = 0
        self.zupt_reanchors += 1
        return nu, sd, ok

    def records(self) -> dict:
        out = {name: r.arrays() for name, r in self.rec.items()}
        if "zupt" in out:
            out["zupt"]["reanchors"] = self.zupt_reanchors
        if "odometer" in out and len(self.scale_hist):
            h = self.scale_hist.array()
            out["odometer"]["scale"] = {"t": h[:, 0], "value": h[:, 1], "sigma": h[:, 2]}
        return out


def _compose_reset(acc, dx):
    """acc <- the correction equivalent to the reset with acc followed by the reset with dx (SPEC §5.6):
    position, velocity and biases add (the radii at latitudes metres apart: < 1e-9 relative); the
    attitude composes, Exp(acc') = Exp(dx) Exp(acc) (each reset is C <- Exp(phi) C)."""
    m = min(len(acc), len(dx))
    att = rotation.quat_to_rotvec(rotation.quat_multiply(rotation.rotvec_to_quat(np.asarray(dx[6:9], dtype=float)),
                                                         rotation.rotvec_to_quat(acc[6:9])))
    acc[:m] += dx[:m]
    acc[6:9] = att


def summary(records: dict, still=None, t=None) -> dict:
    """Per source: updates considered / accepted / rejected by the gate, mean NIS of the accepted
    ones against its dof; the detector's share of still epochs; the odometer scale factor."""
    out = {}
    for name, r in records.items():
        ok = r["accepted"]
        nis = r["nis"][ok & np.isfinite(r["nis"])]
        e = {"updates": int(len(r["t"])), "accepted": int(ok.sum()), "rejected": int((~ok).sum()), "dof": int(r["dof"]),
             "mean_nis": float(nis.mean()) if len(nis) else None}
        if "reanchors" in r:
            e["reanchors"] = int(r["reanchors"])
        if "scale" in r:
            e["scale_factor"] = float(r["scale"]["value"][-1])
            e["scale_factor_sigma"] = float(r["scale"]["sigma"][-1])
        out[name] = e
    if isinstance(still, tuple):        # (still epochs, epochs) of a chunked run (Schedule.still_meta)
        out["still"] = {"epochs": int(still[0]), "fraction": still[0] / still[1] if still[1] else 0.0}
    elif still is not None:
        out["still"] = {"epochs": int(still.sum()), "fraction": float(still.mean()) if len(still) else 0.0}
    return out


def against_truth(summary: dict, meta: dict | None) -> dict:
    """The summary with the odometer scale factor's error against the generator's drawn one
    (``meta["odometer_scale"]``, a generated log) in sigmas, when both are there."""
    o = summary.get("odometer")
    truth = (meta or {}).get("odometer_scale")
    if o is None or truth is None or o.get("scale_factor") is None:
        return summary
    o = dict(o, scale_factor_truth=float(truth))
    if o.get("scale_factor_sigma"):
        o["scale_factor_error_sigmas"] = (o["scale_factor"] - float(truth)) / o["scale_factor_sigma"]
    return {**summary, "odometer": o}
