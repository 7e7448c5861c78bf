"""Loosely coupled 15-state error-state EKF (SPEC §5) in three modes.

* ``closed``: after each GPS update the estimated errors are fed back into the navigation state
  and the bias estimates, and reset (SPEC §5.6).
* ``open``: the INS runs on IMU data compensated with the fixed initial bias estimate and is never
  corrected; the filter carries the total INS error and the output is INS - dx (SPEC §5.5).
* ``none``: free strapdown navigation with the covariance propagated (the ``ins`` estimator): its
  sigma envelopes show how fast a free INS of this grade drifts.

Per-sample work lives in this plain loop over preallocated arrays; the model kernels are in
:mod:`.error_model`.
"""

from __future__ import annotations

import math
import time

import numpy as np
from scipy.linalg import cho_factor, cho_solve
from scipy.stats import chi2

from .. import earth, rotation
from ..config import FilterConfig
from ..log import Log
from ..mechanization import step_a, step_b
from .base import Innovations, InitialState, Result
from ..rotation import quat_to_dcm_s
from .error_model import discretize, gps_model, noise_gqg, skew3, system_matrix

MODES = ("closed", "open", "none")


def run_filter(log: Log, cfg: FilterConfig, init: InitialState, mode: str, name: str, progress=None) -> Result:
    if mode not in MODES:
        raise ValueError(mode)
    imu = log.imu
    t_all = imu.t
    dth_all, dv_all = imu.increments()
    k0 = int(np.searchsorted(t_all, init.t - 1e-9))    # first sample at or after the init time
    t = t_all[k0:]
    n = len(t)
    th = dth_all[k0:]
    vv = dv_all[k0:]

    nav = np.empty((n, 10))
    dx_hist = np.zeros((n, 15)) if mode == "open" else None
    sig = np.empty((n, 15))
    catt = np.empty((n, 3, 3))
    ba_hist = np.empty((n, 3))
    bg_hist = np.empty((n, 3))

    s = init.nav_tuple()
    ba = np.array(init.bias_accel, dtype=float)
    bg = np.array(init.bias_gyro, dtype=float)
    P = np.diag(np.asarray(init.sigma, dtype=float) ** 2)
    dx = np.zeros(15)
    nav[0] = s
    sig[0] = np.sqrt(np.diag(P))
    catt[0] = P[6:9, 6:9]
    ba_hist[0], bg_hist[0] = ba, bg

    # GPS fixes to use (after the init time)
    gps = log.gps if mode != "none" else None
    if gps is not None and len(gps):
        gm = gps.t > init.t + 1e-9
        g_t, g_lat, g_lon, g_h = gps.t[gm], gps.lat[gm], gps.lon[gm], gps.h[gm]
        g_vel = gps.vel[gm] if (gps.vel is not None and cfg.use_velocity) else np.full((len(g_t), 3), np.nan)
        g_pcov = gps.pos_cov[gm] if (gps.pos_cov is not None and cfg.use_receiver_cov) else None
        g_vcov = gps.vel_cov[gm] if (gps.vel_cov is not None and cfg.use_receiver_cov) else None
    else:
        g_t = np.empty(0)
    m_fix = len(g_t)
    inn_nu = np.full((m_fix, 6), np.nan)
    inn_s = np.full((m_fix, 6), np.nan)
    inn_nis = np.full(m_fix, np.nan)
    inn_dof = np.zeros(m_fix, dtype=np.int64)
    inn_ok = np.zeros(m_fix, dtype=bool)
    p_upd = np.empty((m_fix, 15, 15))
    p_upd_t = np.full(m_fix, np.nan)
    r_default = np.concatenate([cfg.gps_sigma_pos, cfg.gps_sigma_vel]) ** 2
    gate = {m: (chi2.ppf(cfg.gate_probability, m) if cfg.gate_probability > 0 else np.inf) for m in (3, 6)}
    lever = np.asarray(cfg.lever_arm, dtype=float)
    j = 0
    # skip fixes earlier than the first IMU epoch processed
    q_a, q_g, q_ba, q_bg = cfg.q_accel, cfg.q_gyro, cfg.q_bias_accel, cfg.q_bias_gyro
    tau_a, tau_g = cfg.tau_accel, cfg.tau_gyro
    disc = cfg.q_discretization
    feedback = mode == "closed"
    eye15 = np.eye(15)
    eye3 = np.eye(3)

    alg_b = cfg.mechanization == "B"
    inst = imu.sampling == "instantaneous"
    if not alg_b and inst:
        gy_l = imu.gyro[k0:].tolist()
        ac_l = imu.accel[k0:].tolist()
    th_l = th.tolist()
    vv_l = vv.tolist()
    dts = np.diff(t)
    dts_l = dts.tolist()
    last_report = time.monotonic()
    prev_th = prev_dv = None
    for k in range(1, n):
        dt = dts_l[k - 1]
        if not dt > 0:
            nav[k] = s
            sig[k], catt[k] = sig[k - 1], catt[k - 1]
            ba_hist[k], bg_hist[k] = ba, bg
            if dx_hist is not None:
                dx_hist[k] = dx
            continue
        a = th_l[k]
        b = vv_l[k]
        cth = (a[0] - bg[0] * dt, a[1] - bg[1] * dt, a[2] - bg[2] * dt)
        cdv = (b[0] - ba[0] * dt, b[1] - ba[1] * dt, b[2] - ba[2] * dt)
        if prev_th is None:
            prev_th, prev_dv = cth, cdv
        s_prev = s
        if alg_b:
            s = step_b(s, cth, cdv, prev_th, prev_dv, dt)
        elif inst:   # Algorithm A on instantaneous rates: hold the sample at t[k-1] over the step
            g, f = gy_l[k - 1], ac_l[k - 1]
            s = step_a(s, (g[0] - bg[0], g[1] - bg[1], g[2] - bg[2]), (f[0] - ba[0], f[1] - ba[1], f[2] - ba[2]), dt)
        else:        # Algorithm A on interval-average rates
            s = step_a(s, (cth[0] / dt, cth[1] / dt, cth[2] / dt), (cdv[0] / dt, cdv[1] / dt, cdv[2] / dt), dt)
        prev_th, prev_dv = cth, cdv
        # --- covariance propagation with F at the start of the step (on the corrected solution in open loop)
        lat, _, h, vn, ve, vd = s_prev[:6]
        cbn = np.array(quat_to_dcm_s(*s_prev[6:10])).reshape(3, 3)
        if mode == "open":
            vn, ve, vd = vn - dx[3], ve - dx[4], vd - dx[5]
            cbn = (eye3 + skew3(dx[6], dx[7], dx[8])) @ cbn
        f_b = np.array(cdv) / dt
        f_n = cbn @ f_b
        F = system_matrix(lat, h, vn, ve, vd, cbn, f_n, tau_a, tau_g)
        phi, qd = discretize(F, noise_gqg(cbn, q_a, q_g, q_ba, q_bg), dt, disc)
        P = phi @ P @ phi.T + qd
        if mode == "open":
            dx = phi @ dx
        # --- GPS updates due by this epoch
        tk = t[k]
        while j < m_fix and g_t[j] <= tk + 1e-6:
            if g_t[j] < t[k - 1] - 1e-6:      # older than the previous epoch: too late to use well
                j += 1
                continue
            lat, lon, h, vn, ve, vd = s[:6]
            cbn = np.array(quat_to_dcm_s(*s[6:10])).reshape(3, 3)
            vel = np.array([vn, ve, vd])
            wie_n, wie_d, wen_n, wen_e, wen_d = earth.rates_s(lat, h, vn, ve)
            w_in = np.array([wie_n + wen_n, wen_e, wie_d + wen_d])
            w_ib = np.array(cth) / dt
            z, H = gps_model(lat, lon, h, vel, cbn, w_ib, w_in, lever, g_lat[j], g_lon[j], g_h[j], g_vel[j],
                             dt_align=tk - g_t[j])
            rdiag = r_default.copy()
            R = np.diag(rdiag)
            if g_pcov is not None and np.all(np.isfinite(g_pcov[j])):
                R[:3, :3] = g_pcov[j]
            if g_vcov is not None and np.all(np.isfinite(g_vcov[j])):
                R[3:, 3:] = g_vcov[j]
            use = np.isfinite(z)
            zi, Hi, Ri = z[use], H[use], R[np.ix_(use, use)]
            nu = zi - Hi @ dx
            S = Hi @ P @ Hi.T + Ri
            S = 0.5 * (S + S.T)
            try:
                cf = cho_factor(S, lower=True)
            except np.linalg.LinAlgError:
                j += 1
                continue
            nis = float(nu @ cho_solve(cf, nu))
            m = int(use.sum())
            inn_nu[j, use] = nu
            inn_s[j, use] = np.diag(S)
            inn_nis[j] = nis
            inn_dof[j] = m
            thr = gate.get(m)
            if thr is None:
                thr = chi2.ppf(cfg.gate_probability, m) if cfg.gate_probability > 0 else np.inf
                gate[m] = thr
            if nis <= thr:
                inn_ok[j] = True
                K = cho_solve(cf, Hi @ P).T           # P H^T S^-1
                dx = dx + K @ nu
                ikh = eye15 - K @ Hi
                P = ikh @ P @ ikh.T + K @ Ri @ K.T
                P = 0.5 * (P + P.T)
                if feedback:
                    s, ba, bg = _feedback(s, ba, bg, dx)
                    dx = np.zeros(15)
            p_upd[j] = P
            p_upd_t[j] = tk
            j += 1
        nav[k] = s
        d = np.diag(P)
        sig[k] = np.sqrt(np.maximum(d, 0.0))
        catt[k] = P[6:9, 6:9]
        ba_hist[k], bg_hist[k] = ba, bg
        if dx_hist is not None:
            dx_hist[k] = dx
        if progress is not None and (k & 1023) == 0:
            now = time.monotonic()
            if now - last_report > 0.2:
                progress(k, n)
                last_report = now
    if progress is not None:
        progress(n, n)

    lat, lon, h = nav[:, 0].copy(), nav[:, 1].copy(), nav[:, 2].copy()
    vel = nav[:, 3:6].copy()
    quat = nav[:, 6:10].copy()
    if mode == "open":
        lat, lon, h, vel, quat = correct_open_loop(lat, lon, h, vel, quat, dx_hist)
        ba_hist = ba_hist + dx_hist[:, 9:12]
        bg_hist = bg_hist + dx_hist[:, 12:15]
    fixes_used = int(inn_ok.sum())
    inn = Innovations(t=g_t, nu=inn_nu, s_diag=inn_s, nis=inn_nis, dof=inn_dof, accepted=inn_ok)
    considered = ~np.isnan(inn_nis)
    return Result(
        name=name, t=t, lat=lat, lon=lon, h=h, vel=vel, quat=quat, bias_accel=ba_hist, bias_gyro=bg_hist,
        sigma=sig, cov_att=catt, innovations=inn if mode != "none" else None,
        p_update_t=p_upd_t[considered], p_update=p_upd[considered],
        meta={"mode": mode, "fixes_used": fixes_used, "fixes_rejected": int((considered & ~inn_ok).sum()),
              "fixes_available": m_fix, "init": init.method, "init_note": init.note,
              "q_discretization": disc, "mechanization": cfg.mechanization})


def _feedback(s, ba, bg, dx):
    """Closed-loop reset (SPEC §5.6)."""
    lat, lon, h, vn, ve, vd, q0, q1, q2, q3 = s
    rm, rn = earth.radii_s(lat)
    lat_new = lat - dx[0] / (rm + h)
    lon_new = lon - dx[1] / ((rn + h) * math.cos(lat))
    h_new = h + dx[2]
    dq = rotation.rotvec_to_quat_s(dx[6], dx[7], dx[8])
    q = rotation.quat_mul_s(dq[0], dq[1], dq[2], dq[3], q0, q1, q2, q3)
    nq = math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
    s_new = (lat_new, lon_new, h_new, vn - dx[3], ve - dx[4], vd - dx[5], q[0] / nq, q[1] / nq, q[2] / nq, q[3] / nq)
    return s_new, ba + dx[9:12], bg + dx[12:15]


def correct_open_loop(lat, lon, h, vel, quat, dx):
    """Corrected output of the open loop: INS minus the estimated error (SPEC §5.5), vectorised."""
    rm, rn = earth.radii(lat)
    lat_c = lat - dx[:, 0] / (rm + h)
    lon_c = lon - dx[:, 1] / ((rn + h) * np.cos(lat))
    h_c = h + dx[:, 2]
    vel_c = vel - dx[:, 3:6]
    quat_c = rotation.quat_normalize(rotation.quat_multiply(rotation.rotvec_to_quat(dx[:, 6:9]), quat))
    return lat_c, lon_c, h_c, vel_c, quat_c
