"""Strapdown mechanization in NED (SPEC §3).

* Algorithm B (default): increment based, two-sample coning and sculling, mid-step earth and
  transport rates, order velocity -> position -> attitude (SPEC §3.4, after Shin 2005 / KF-GINS).
* Algorithm A: first order on rate samples, the thesis's scheme done right (exact quaternion
  exponential, trapezoidal position; SPEC §3.3).

The step kernels work on Python floats (state = a 10-tuple ``lat, lon, h, vn, ve, vd, q0..q3``)
so that the filters can call them per sample, and a later issue can compile them with numba
without changing their signatures. :func:`mechanize` runs a whole record.
"""

from __future__ import annotations

import math

import numpy as np

from . import earth
from .rotation import quat_mul_s, quat_to_dcm_s, rotvec_to_quat_s

ALGORITHMS = ("B", "A")


def _cross(a0, a1, a2, b0, b1, b2):
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


def _frame_terms(lat, h, vn, ve, vd, dt):
    """(zeta = w_in^n dt, dv_gc = (g - (2 w_ie + w_en) x v) dt) at (lat, h, v)."""
    wie_n, wie_d, wen_n, wen_e, wen_d = earth.rates_s(lat, h, vn, ve)
    g = earth.gravity_s(lat, h)
    zeta = ((wie_n + wen_n) * dt, wen_e * dt, (wie_d + wen_d) * dt)
    c0, c1, c2 = _cross(2.0 * wie_n + wen_n, wen_e, 2.0 * wie_d + wen_d, vn, ve, vd)
    return zeta, (-c0 * dt, -c1 * dt, (g - c2) * dt)


def _dv_f(c, zeta, dvs):
    """(I - 1/2 [zeta x]) C_b^n dv_sf."""
    x = c[0] * dvs[0] + c[1] * dvs[1] + c[2] * dvs[2]
    y = c[3] * dvs[0] + c[4] * dvs[1] + c[5] * dvs[2]
    z = c[6] * dvs[0] + c[7] * dvs[1] + c[8] * dvs[2]
    k0, k1, k2 = _cross(zeta[0], zeta[1], zeta[2], x, y, z)
    return x - 0.5 * k0, y - 0.5 * k1, z - 0.5 * k2


def step_b(s, dth, dv, dth_prev, dv_prev, dt):
    """One Algorithm-B step (SPEC §3.4). `s` = (lat, lon, h, vn, ve, vd, q0, q1, q2, q3) at t[k-1];
    dth/dv the compensated increments over (t[k-1], t[k]] (3-sequences), *_prev those of the
    previous step. Returns the state at t[k]."""
    lat, lon, h, vn, ve, vd, q0, q1, q2, q3 = s
    t0, t1, t2 = dth[0], dth[1], dth[2]
    v0, v1, v2 = dv[0], dv[1], dv[2]
    pt0, pt1, pt2 = dth_prev[0], dth_prev[1], dth_prev[2]
    pv0, pv1, pv2 = dv_prev[0], dv_prev[1], dv_prev[2]
    # 1. sculling and rotation compensation
    r0, r1, r2 = _cross(t0, t1, t2, v0, v1, v2)
    a0, a1, a2 = _cross(pt0, pt1, pt2, v0, v1, v2)
    b0, b1, b2 = _cross(pv0, pv1, pv2, t0, t1, t2)
    dvs = (v0 + 0.5 * r0 + (a0 + b0) / 12.0, v1 + 0.5 * r1 + (a1 + b1) / 12.0, v2 + 0.5 * r2 + (a2 + b2) / 12.0)
    c = quat_to_dcm_s(q0, q1, q2, q3)
    # 2. first pass at t[k-1], extrapolate to mid-step
    zeta, gc = _frame_terms(lat, h, vn, ve, vd, dt)
    f = _dv_f(c, zeta, dvs)
    hn, he, hd = vn + 0.5 * (f[0] + gc[0]), ve + 0.5 * (f[1] + gc[1]), vd + 0.5 * (f[2] + gc[2])
    rm, rn = earth.radii_s(lat)
    lat_h = lat + 0.5 * hn * dt / (rm + h)
    h_h = h - 0.5 * hd * dt
    # 3. second pass at mid-step
    zeta, gc = _frame_terms(lat_h, h_h, hn, he, hd, dt)
    f = _dv_f(c, zeta, dvs)
    vn1, ve1, vd1 = vn + f[0] + gc[0], ve + f[1] + gc[1], vd + f[2] + gc[2]
    # 4. position
    mn, me, md = 0.5 * (vn + vn1), 0.5 * (ve + ve1), 0.5 * (vd + vd1)
    h1 = h - md * dt
    hb = 0.5 * (h + h1)
    rm, _ = earth.radii_s(lat)
    lat_mid = lat + 0.5 * mn * dt / (rm + hb)
    rm, _ = earth.radii_s(lat_mid)
    lat1 = lat + mn * dt / (rm + hb)
    latb = 0.5 * (lat + lat1)
    _, rn = earth.radii_s(latb)
    lon1 = lon + me * dt / ((rn + hb) * math.cos(latb))
    # 5.-7. attitude
    wie_n, wie_d, wen_n, wen_e, wen_d = earth.rates_s(latb, hb, mn, me)
    z0, z1, z2 = (wie_n + wen_n) * dt, wen_e * dt, (wie_d + wen_d) * dt
    c0, c1, c2 = _cross(pt0, pt1, pt2, t0, t1, t2)
    qb = rotvec_to_quat_s(t0 + c0 / 12.0, t1 + c1 / 12.0, t2 + c2 / 12.0)
    qn = rotvec_to_quat_s(-z0, -z1, -z2)
    p = quat_mul_s(q0, q1, q2, q3, qb[0], qb[1], qb[2], qb[3])
    p = quat_mul_s(qn[0], qn[1], qn[2], qn[3], p[0], p[1], p[2], p[3])
    nq = math.sqrt(p[0] * p[0] + p[1] * p[1] + p[2] * p[2] + p[3] * p[3])
    return (lat1, lon1, h1, vn1, ve1, vd1, p[0] / nq, p[1] / nq, p[2] / nq, p[3] / nq)


def step_a(s, gyro, accel, dt):
    """One Algorithm-A step (SPEC §3.3) with compensated rates (3-sequences) held over the step."""
    lat, lon, h, vn, ve, vd, q0, q1, q2, q3 = s
    wie_n, wie_d, wen_n, wen_e, wen_d = earth.rates_s(lat, h, vn, ve)
    win = (wie_n + wen_n, wen_e, wie_d + wen_d)
    c = quat_to_dcm_s(q0, q1, q2, q3)
    # 1. w_nb^b = w_ib^b - C_n^b w_in^n
    wb0 = gyro[0] - (c[0] * win[0] + c[3] * win[1] + c[6] * win[2])
    wb1 = gyro[1] - (c[1] * win[0] + c[4] * win[1] + c[7] * win[2])
    wb2 = gyro[2] - (c[2] * win[0] + c[5] * win[1] + c[8] * win[2])
    # 3. velocity with the attitude at t[k-1]
    fn = c[0] * accel[0] + c[1] * accel[1] + c[2] * accel[2]
    fe = c[3] * accel[0] + c[4] * accel[1] + c[5] * accel[2]
    fd = c[6] * accel[0] + c[7] * accel[1] + c[8] * accel[2]
    k0, k1, k2 = _cross(2.0 * wie_n + wen_n, wen_e, 2.0 * wie_d + wen_d, vn, ve, vd)
    g = earth.gravity_s(lat, h)
    vn1, ve1, vd1 = vn + (fn - k0) * dt, ve + (fe - k1) * dt, vd + (fd - k2 + g) * dt
    # 4. trapezoidal position
    mn, me, md = 0.5 * (vn + vn1), 0.5 * (ve + ve1), 0.5 * (vd + vd1)
    h1 = h - md * dt
    hb = 0.5 * (h + h1)
    rm, _ = earth.radii_s(lat)
    lat1 = lat + mn * dt / (rm + hb)
    latb = 0.5 * (lat + lat1)
    _, rn = earth.radii_s(latb)
    lon1 = lon + me * dt / ((rn + hb) * math.cos(latb))
    # 2. attitude: exact exponential of the constant rate
    dq = rotvec_to_quat_s(wb0 * dt, wb1 * dt, wb2 * dt)
    p = quat_mul_s(q0, q1, q2, q3, dq[0], dq[1], dq[2], dq[3])
    nq = math.sqrt(p[0] * p[0] + p[1] * p[1] + p[2] * p[2] + p[3] * p[3])
    return (lat1, lon1, h1, vn1, ve1, vd1, p[0] / nq, p[1] / nq, p[2] / nq, p[3] / nq)


def mechanize(state0, dt, dtheta=None, dv=None, gyro=None, accel=None, algorithm="B"):
    """Free-inertial navigation over a record.

    state0: (lat, lon, h, vn, ve, vd, q0, q1, q2, q3) at the start of the first step.
    dt: (N,) step lengths [s] (dt[k] = t[k] - t[k-1]).
    Algorithm B takes increments dtheta, dv (N, 3) over each step; Algorithm A takes the rates
    gyro, accel (N, 3) to hold over each step. Returns an (N, 10) array: the state at the end of
    every step.
    """
    if algorithm not in ALGORITHMS:
        raise ValueError(f"algorithm must be one of {ALGORITHMS}")
    dt = np.asarray(dt, dtype=float)
    n = len(dt)
    out = np.empty((n, 10))
    s = tuple(float(x) for x in state0)
    if algorithm == "B":
        th = np.asarray(dtheta, dtype=float).tolist()
        vv = np.asarray(dv, dtype=float).tolist()
        dtl = dt.tolist()
        for k in range(n):
            kp = k - 1 if k > 0 else 0
            s = step_b(s, th[k], vv[k], th[kp], vv[kp], dtl[k])
            out[k] = s
    else:
        gg = np.asarray(gyro, dtype=float).tolist()
        aa = np.asarray(accel, dtype=float).tolist()
        dtl = dt.tolist()
        for k in range(n):
            s = step_a(s, gg[k], aa[k], dtl[k])
            out[k] = s
    return out
