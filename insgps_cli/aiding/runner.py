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
from .base import NavPoint
from .update import gate_threshold, kalman_update


class State(NamedTuple):
    """An aiding error state appended after the IMU ones."""

    name: str
    init: float         # initial estimate
    sigma: float        # initial 1-sigma

#: consecutive gate-refused ZUPTs of one standstill after which the velocity covariance gives way
ZUPT_REANCHOR_AFTER = 5


class _Records:
    def __init__(self, name, components):
        self.name, self.components = name, components
        self.t, self.nu, self.s, self.nis, self.ok = [], [], [], [], []

    def add(self, t, nu, s, nis, ok):
        self.t.append(t)
        self.nu.append(nu)
        self.s.append(s)
        self.nis.append(nis)
        self.ok.append(ok)

    def arrays(self):
        m = len(self.components)
        return {"t": np.array(self.t, dtype=float), "nu": np.array(self.nu, dtype=float).reshape(-1, m),
                "s": np.array(self.s, dtype=float).reshape(-1, m), "nis": np.array(self.nis, dtype=float),
                "accepted": np.array(self.ok, dtype=bool), "dof": m, "components": list(self.components)}


class Schedule:
    """Aiding for one run: ``t`` = the filter's IMU epochs (the log's from index ``k0``)."""

    def __init__(self, log, acfg, t, k0, feedback, reset, n_imu=15, smoother=False):
        from . import nhc, odometer, stillness, zupt

        #: the error states of the aiding sources, appended after the n_imu IMU error states in this
        #: order (the odometer scale factor: index n_imu); no dynamics (F rows empty), their random walk
        #: added to P before each update that uses them (nothing depends on them in between)
        self.n_imu, self.states = int(n_imu), []

        self.cfg, self.t, self.feedback, self.reset = acfg, t, feedback, reset
        # the RTS smoother's forward pass (closed loop): each epoch's accepted updates kept as one event
        # (see keep_events); no covariance inflation (the ZUPT re-anchor uses the update with its prior P)
        self.smoother = bool(smoother)
        self.ev = None
        self.nhc, self.odo_mod, self.zupt = nhc, odometer, zupt
        src = set(acfg.sources)
        n = len(t)
        dt = float(np.median(np.diff(t))) if n > 1 else 0.01
        self.rec = {}
        due = {}
        self.still = None
        imu = log.imu
        if src & {"zupt", "zaru"}:
            gps = log.gps
            odo = log.odometer
            still, gmean = stillness.detect(
                imu.t, imu.gyro, imu.accel, window=acfg.still_window, accel_std=acfg.still_accel_std,
                gyro_rate=acfg.still_gyro, gps_t=None if gps is None else gps.t,
                gps_vel=None if gps is None else gps.vel, gnss_speed=acfg.still_gnss_speed,
                odo_t=None if odo is None else odo.t, odo_speed=None if odo is None else odo.speed,
                odo_speed_max=acfg.still_odometer_speed)
            self.still, self.gyro_mean = still[k0:k0 + n], gmean[k0:k0 + n]
            step = max(int(round(1.0 / (acfg.zupt_rate * dt))), 1)
            self._zupt_step, self._zupt_rej, self._zupt_last, self.zupt_reanchors = step, 0, -(1 << 40), 0
            grid = np.zeros(n, dtype=bool)
            grid[step::step] = True
            for name in ("zupt", "zaru"):
                if name in src:
                    due[name] = grid & self.still
                    self.rec[name] = _Records(name, zupt.COMPONENTS if name == "zupt" else zupt.ZARU_COMPONENTS)
        if "nhc" in src:
            step = max(int(round(1.0 / (acfg.nhc_rate * dt))), 1)
            grid = np.zeros(n, dtype=bool)
            grid[step::step] = True
            if "zupt" in src:
                grid &= ~self.still          # the ZUPT holds the whole velocity then
            due["nhc"] = grid
            self.rec["nhc"] = _Records("nhc", nhc.COMPONENTS)
        self.odo_at = {}
        if "odometer" in src:
            odo = log.odometer
            if odo is not None and len(odo.t):
                good = np.isfinite(odo.t) & np.isfinite(odo.speed)
                order = np.argsort(odo.t[good], kind="stable")
                odo = type(odo)(t=odo.t[good][order], speed=odo.speed[good][order])
                k = np.searchsorted(t, odo.t - 1e-9)
                ok = (k >= 1) & (k < n)
                ok[ok] &= (t[k[ok]] - odo.t[ok]) < dt + 1e-9
                grid = np.zeros(n, dtype=bool)
                for kk, v in zip(k[ok], odo.speed[ok]):   # the last sample wins when two fall on one epoch
                    self.odo_at[int(kk)] = float(v)
                    grid[kk] = True
                due["odometer"] = grid
            self.rec["odometer"] = _Records("odometer", odometer.COMPONENTS)
            self.scale_hist = []
            self.scale_index = n_imu
            self.states.append(State("odometer_scale", float(acfg.odometer_scale_init), float(acfg.odometer_scale_sigma)))
            self._scale_t = float(t[0]) if n else 0.0
        self.due = due
        anyd = np.zeros(n, dtype=bool)
        for d in due.values():
            anyd |= d
        self.epochs = np.flatnonzero(anyd)
        self.gate = {name: gate_threshold(acfg.gate_probability, len(r.components)) for name, r in self.rec.items()}

    def _nav(self, s, bg, w_ib, n):
        lat, lon, h = float(s[0]), float(s[1]), float(s[2])
        vel = np.array(s[3:6], dtype=float)
        cbn = np.array(rotation.quat_to_dcm_s(*map(float, s[6:10]))).reshape(3, 3)
        wie_n, wie_d, wen_n, wen_e, wen_d = earth.rates_s(lat, h, vel[0], vel[1])
        w_in = np.array([wie_n + wen_n, wen_e, wie_d + wen_d])
        return NavPoint(lat, lon, h, vel, cbn, np.asarray(w_ib, dtype=float), w_in, np.array(bg, dtype=float), n)

    def apply(self, k, s, ba, bg, P, dx, w_ib):
        """The updates due at epoch k (index into t), on the filter's arrays in place. Closed loop:
        the measurement predicted at the navigation state (dx = 0 after each reset). Open loop: at
        the corrected solution (INS - dx; SPEC §5.5: H on the corrected solution), so that
        nu = h(corrected) - y, entered as z = nu + H dx."""
        acfg, tk, n = self.cfg, float(self.t[k]), P.shape[0]
        ev = self.ev
        d = self.due.get("odometer")
        if d is not None and d[k]:
            # the scale factor's random walk since its last update (before the event's prior is taken)
            i = self.scale_index
            P[i, i] += acfg.odometer_scale_rw ** 2 * max(tk - self._scale_t, 0.0)
            self._scale_t = tk
        if ev is not None:
            p_prior, dx_sum, n_acc = P.copy(), np.zeros(n), 0
        for name in ("zupt", "zaru", "nhc", "odometer"):
            d = self.due.get(name)
            if d is None or not d[k]:
                continue
            if self.feedback or not np.any(dx):
                nav = self._nav(s, bg, w_ib, n)
            else:
                sc, bac, bgc, dxc = s.copy(), ba.copy(), bg.copy(), dx.copy()
                self.reset(sc, bac, bgc, dxc)
                nav = self._nav(sc, bgc, np.asarray(w_ib) - dx[12:15], n)
            extra = None
            if name == "zupt":
                z, H, R = self.zupt.zupt_measurement(nav, acfg.zupt_sigma)
            elif name == "zaru":
                z, H, R = self.zupt.zaru_measurement(nav, self.gyro_mean[k], acfg.zaru_sigma)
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
            if extra is not None:           # the scale factor after the update
                self.scale_hist.append((tk, self._scale(s, dx), math.sqrt(max(P[i, i], 0.0))))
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
        self.ev = {"prior": prior, "dx": dx, "post": post, "k": np.zeros(len(self.epochs), dtype=np.int64), "n": 0}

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
        if "odometer" in out and self.scale_hist:
            h = np.array(self.scale_hist)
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
    if still is not None:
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
