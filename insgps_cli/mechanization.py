"""Strapdown mechanization in NED (SPEC §3).

* Algorithm B (default): increment based, two-sample coning and sculling, mid-step earth and
  transport rates, order velocity -> position -> attitude (SPEC §3.4, after Shin 2005 / KF-GINS).
* Algorithm A: first order on rate samples, the thesis's scheme done right (exact quaternion
  exponential, trapezoidal position; SPEC §3.3).

The step kernels work in place on a state array ``s`` (10,) = (lat, lon, h, vn, ve, vd, q0..q3) with
scalar increments; they are written once and compiled by numba into the filters' loops (see
:mod:`insgps_cli._jit`). :func:`mechanize` runs a whole record through the same kernels.
"""

from __future__ import annotations

import math

import numpy as np

from ._jit import disabled, entry, kernel, pure
from .earth import gravity_s, radii_s, rates_s
from .rotation import quat_mul_s, quat_to_dcm_s, rotvec_to_quat_s

ALGORITHMS = ("B", "A")


@kernel
def cross(a0, a1, a2, b0, b1, b2):
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@kernel
def _frame_terms(lat, h, vn, ve, vd, dt):
    """(zeta = w_in^n dt, dv_gc = (g - (2 w_ie + w_en) x v) dt) at (lat, h, v), as 6 floats."""
    wie_n, wie_d, wen_n, wen_e, wen_d = rates_s(lat, h, vn, ve)
    g = gravity_s(lat, h)
    z0, z1, z2 = (wie_n + wen_n) * dt, wen_e * dt, (wie_d + wen_d) * dt
    c0, c1, c2 = cross(2.0 * wie_n + wen_n, wen_e, 2.0 * wie_d + wen_d, vn, ve, vd)
    return z0, z1, z2, -c0 * dt, -c1 * dt, (g - c2) * dt


@kernel
def _dv_f(c, z0, z1, z2, d0, d1, d2):
    """(I - 1/2 [zeta x]) C_b^n dv_sf."""
    x = c[0] * d0 + c[1] * d1 + c[2] * d2
    y = c[3] * d0 + c[4] * d1 + c[5] * d2
    z = c[6] * d0 + c[7] * d1 + c[8] * d2
    k0, k1, k2 = cross(z0, z1, z2, x, y, z)
    return x - 0.5 * k0, y - 0.5 * k1, z - 0.5 * k2


@kernel
def step_b(s, t0, t1, t2, v0, v1, v2, pt0, pt1, pt2, pv0, pv1, pv2, dt):
    """One Algorithm-B step (SPEC §3.4) on the state array ``s`` = (lat, lon, h, vn, ve, vd, q0..q3) at
    t[k-1], in place: t*, v* the compensated increments over (t[k-1], t[k]], pt*, pv* those of the
    previous step. Leaves the state at t[k]."""
    lat, lon, h, vn, ve, vd, q0, q1, q2, q3 = s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7], s[8], s[9]
    r0, r1, r2 = cross(t0, t1, t2, v0, v1, v2)
    a0, a1, a2 = cross(pt0, pt1, pt2, v0, v1, v2)
    b0, b1, b2 = cross(pv0, pv1, pv2, t0, t1, t2)
    d0 = v0 + 0.5 * r0 + (a0 + b0) / 12.0
    d1 = v1 + 0.5 * r1 + (a1 + b1) / 12.0
    d2 = v2 + 0.5 * r2 + (a2 + b2) / 12.0
    c = quat_to_dcm_s(q0, q1, q2, q3)
    z0, z1, z2, g0, g1, g2 = _frame_terms(lat, h, vn, ve, vd, dt)
    f0, f1, f2 = _dv_f(c, z0, z1, z2, d0, d1, d2)
    hn, he, hd = vn + 0.5 * (f0 + g0), ve + 0.5 * (f1 + g1), vd + 0.5 * (f2 + g2)
    rm, rn = radii_s(lat)
    lat_h = lat + 0.5 * hn * dt / (rm + h)
    h_h = h - 0.5 * hd * dt
    z0, z1, z2, g0, g1, g2 = _frame_terms(lat_h, h_h, hn, he, hd, dt)
    f0, f1, f2 = _dv_f(c, z0, z1, z2, d0, d1, d2)
    vn1, ve1, vd1 = vn + f0 + g0, ve + f1 + g1, vd + f2 + g2
    mn, me, md = 0.5 * (vn + vn1), 0.5 * (ve + ve1), 0.5 * (vd + vd1)
    h1 = h - md * dt
    hb = 0.5 * (h + h1)
    rm, _ = radii_s(lat)
    lat_mid = lat + 0.5 * mn * dt / (rm + hb)
    rm, _ = radii_s(lat_mid)
    lat1 = lat + mn * dt / (rm + hb)
    latb = 0.5 * (lat + lat1)
    _, rn = radii_s(latb)
    lon1 = lon + me * dt / ((rn + hb) * math.cos(latb))
    wie_n, wie_d, wen_n, wen_e, wen_d = rates_s(latb, hb, mn, me)
    y0, y1, y2 = (wie_n + wen_n) * dt, wen_e * dt, (wie_d + wen_d) * dt
    c0, c1, c2 = cross(pt0, pt1, pt2, t0, t1, t2)
    qb = rotvec_to_quat_s(t0 + c0 / 12.0, t1 + c1 / 12.0, t2 + c2 / 12.0)
    qn = rotvec_to_quat_s(-y0, -y1, -y2)
    p = quat_mul_s(q0, q1, q2, q3, qb[0], qb[1], qb[2], qb[3])
    p = quat_mul_s(qn[0], qn[1], qn[2], qn[3], p[0], p[1], p[2], p[3])
    nq = math.sqrt(p[0] * p[0] + p[1] * p[1] + p[2] * p[2] + p[3] * p[3])
    s[0], s[1], s[2], s[3], s[4], s[5] = lat1, lon1, h1, vn1, ve1, vd1
    s[6], s[7], s[8], s[9] = p[0] / nq, p[1] / nq, p[2] / nq, p[3] / nq


@kernel
def step_a(s, w0, w1, w2, a0, a1, a2, dt):
    """One Algorithm-A step (SPEC §3.3) on ``s`` in place, with the compensated rates w*, a* held over
    the step."""
    lat, lon, h, vn, ve, vd, q0, q1, q2, q3 = s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7], s[8], s[9]
    wie_n, wie_d, wen_n, wen_e, wen_d = rates_s(lat, h, vn, ve)
    i0, i1, i2 = wie_n + wen_n, wen_e, wie_d + wen_d
    c = quat_to_dcm_s(q0, q1, q2, q3)
    wb0 = w0 - (c[0] * i0 + c[3] * i1 + c[6] * i2)
    wb1 = w1 - (c[1] * i0 + c[4] * i1 + c[7] * i2)
    wb2 = w2 - (c[2] * i0 + c[5] * i1 + c[8] * i2)
    fn = c[0] * a0 + c[1] * a1 + c[2] * a2
    fe = c[3] * a0 + c[4] * a1 + c[5] * a2
    fd = c[6] * a0 + c[7] * a1 + c[8] * a2
    k0, k1, k2 = cross(2.0 * wie_n + wen_n, wen_e, 2.0 * wie_d + wen_d, vn, ve, vd)
    g = gravity_s(lat, h)
    vn1, ve1, vd1 = vn + (fn - k0) * dt, ve + (fe - k1) * dt, vd + (fd - k2 + g) * dt
    mn, me, md = 0.5 * (vn + vn1), 0.5 * (ve + ve1), 0.5 * (vd + vd1)
    h1 = h - md * dt
    hb = 0.5 * (h + h1)
    rm, _ = radii_s(lat)
    lat1 = lat + mn * dt / (rm + hb)
    latb = 0.5 * (lat + lat1)
    _, rn = radii_s(latb)
    lon1 = lon + me * dt / ((rn + hb) * math.cos(latb))
    dq = rotvec_to_quat_s(wb0 * dt, wb1 * dt, wb2 * dt)
    p = quat_mul_s(q0, q1, q2, q3, dq[0], dq[1], dq[2], dq[3])
    nq = math.sqrt(p[0] * p[0] + p[1] * p[1] + p[2] * p[2] + p[3] * p[3])
    s[0], s[1], s[2], s[3], s[4], s[5] = lat1, lon1, h1, vn1, ve1, vd1
    s[6], s[7], s[8], s[9] = p[0] / nq, p[1] / nq, p[2] / nq, p[3] / nq


@entry
def _mechanize(alg_b, s, dt, a, b, out):
    """The loop of :func:`mechanize`: a, b = dtheta, dv (Algorithm B) or gyro, accel (A), (N, 3)."""
    for k in range(len(dt)):
        if alg_b:
            kp = k - 1 if k > 0 else 0
            step_b(s, a[k, 0], a[k, 1], a[k, 2], b[k, 0], b[k, 1], b[k, 2],
                   a[kp, 0], a[kp, 1], a[kp, 2], b[kp, 0], b[kp, 1], b[kp, 2], dt[k])
        else:
            step_a(s, a[k, 0], a[k, 1], a[k, 2], b[k, 0], b[k, 1], b[k, 2], dt[k])
        for i in range(10):
            out[k, i] = s[i]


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
    dt = np.ascontiguousarray(dt, dtype=float)
    out = np.empty((len(dt), 10))
    s = np.array(state0, dtype=float)
    a, b = (dtheta, dv) if algorithm == "B" else (gyro, accel)
    run = pure(_mechanize) if disabled() else _mechanize
    run(algorithm == "B", s, dt, np.ascontiguousarray(a, dtype=float), np.ascontiguousarray(b, dtype=float), out)
    return out
