"""The 15-state error model of SPEC §5.2-5.4 as kernels (F, G Qc G^T, GPS innovation and H).

State order: dr^n (NED m), dv^n, phi (attitude error in the true n frame), db_a, db_g;
estimate minus truth; C_est = (I - [phi x]) C_true. The kernels are written once and compiled into
the filter's loop (:mod:`._ekf_kernel`, see :mod:`insgps_cli._jit`); :func:`system_matrix`,
:func:`noise_gqg` and :func:`gps_innovation` call them from Python (tests, analysis).
"""

from __future__ import annotations

import math

import numpy as np

from .._jit import kernel
from ..earth import OMEGA_IE, gravity_s, radii_s, rates_s
from ..mechanization import cross
from ..rotation import quat_to_dcm_s


@kernel
def fill_system_matrix(F, lat, h, vn, ve, vd, c, fn0, fn1, fn2, fa, fg):
    """Continuous-time F (SPEC §5.2) at the current best estimate into F (15x15; entries outside the
    pattern of _ekf_codegen.F_ROWS are left untouched, zero in the caller's array). c = C_b^n flat (9,),
    fn* the specific force in NED, fa/fg (3,) the bias rates -1/tau (0 for tau = inf)."""
    rm, rn = radii_s(lat)
    rm += h
    rn += h
    w = OMEGA_IE
    s, co = math.sin(lat), math.cos(lat)
    t = s / co
    g = gravity_s(lat, h)
    rm0, rn0 = rm - h, rn - h
    F[0, 0] = -vd / rm
    F[0, 2] = vn / rm
    F[1, 0] = ve * t / rn
    F[1, 1] = -(vd + vn * t) / rn
    F[1, 2] = ve / rn
    F[0, 3] = 1.0
    F[1, 4] = 1.0
    F[2, 5] = 1.0
    F[3, 0] = -2 * ve * w * co / rm - ve * ve / (rm * rn * co * co)
    F[3, 2] = vn * vd / (rm * rm) - ve * ve * t / (rn * rn)
    F[4, 0] = 2 * w * (vn * co - vd * s) / rm + vn * ve / (rm * rn * co * co)
    F[4, 2] = (ve * vd + vn * ve * t) / (rn * rn)
    F[5, 0] = 2 * w * ve * s / rm
    F[5, 2] = -ve * ve / (rn * rn) - vn * vn / (rm * rm) + 2 * g / (math.sqrt(rm0 * rn0) + h)
    F[3, 3] = vd / rm
    F[3, 4] = -2 * (w * s + ve * t / rn)
    F[3, 5] = vn / rm
    F[4, 3] = 2 * w * s + ve * t / rn
    F[4, 4] = (vd + vn * t) / rn
    F[4, 5] = 2 * w * co + ve / rn
    F[5, 3] = -2 * vn / rm
    F[5, 4] = -2 * (w * co + ve / rn)
    # [f^n x]
    F[3, 7] = -fn2
    F[3, 8] = fn1
    F[4, 6] = fn2
    F[4, 8] = -fn0
    F[5, 6] = -fn1
    F[5, 7] = fn0
    for i in range(3):
        for j in range(3):
            F[3 + i, 9 + j] = c[3 * i + j]
            F[6 + i, 12 + j] = -c[3 * i + j]
    F[6, 0] = -w * s / rm
    F[6, 2] = ve / (rn * rn)
    F[7, 2] = -vn / (rm * rm)
    F[8, 0] = -w * co / rm - ve / (rm * rn * co * co)
    F[8, 2] = -ve * t / (rn * rn)
    F[6, 4] = 1.0 / rn
    F[7, 3] = -1.0 / rm
    F[8, 4] = -t / rn
    # -[w_in x]
    x0, x1, x2 = w * co + ve / rn, -vn / rm, -w * s - ve * t / rn
    F[6, 7] = x2
    F[6, 8] = -x1
    F[7, 6] = -x2
    F[7, 8] = x0
    F[8, 6] = x1
    F[8, 7] = -x0
    for i in range(3):
        F[9 + i, 9 + i] = fa[i]
        F[12 + i, 12 + i] = fg[i]


@kernel
def fill_noise(Sg, c, qa, qg, qba, qbg, dt):
    """G Q_c G^T dt (SPEC §5.2) into Sg (zero outside its blocks)."""
    for i in range(3):
        for k in range(3):
            va = 0.0
            vg = 0.0
            for j in range(3):
                va += c[3 * i + j] * qa[j] * c[3 * k + j]
                vg += c[3 * i + j] * qg[j] * c[3 * k + j]
            Sg[3 + i, 3 + k] = va * dt
            Sg[6 + i, 6 + k] = vg * dt
        Sg[9 + i, 9 + i] = qba[i] * dt
        Sg[12 + i, 12 + i] = qbg[i] * dt


@kernel
def gps_model(s, wb0, wb1, wb2, lever, g_lat, g_lon, g_h, g_vel, dt_align, z, H):
    """Innovation z (6,) = INS - GPS [NED m, m/s] and H (6x15) with the lever arm (SPEC §5.4), for the
    navigation state s (10,) and the body rate w_ib^b = (wb0, wb1, wb2). Components of z are NaN where
    the fix lacks them (velocity). dt_align: the fix is that many seconds older than the INS state; the
    predicted antenna position is moved back along its velocity (first-order time alignment)."""
    lat, lon, h, vn, ve, vd = s[0], s[1], s[2], s[3], s[4], s[5]
    c = quat_to_dcm_s(s[6], s[7], s[8], s[9])
    wie_n, wie_d, wen_n, wen_e, wen_d = rates_s(lat, h, vn, ve)
    wn0, wn1, wn2 = wie_n + wen_n, wen_e, wie_d + wen_d
    l0, l1, l2 = lever[0], lever[1], lever[2]
    rm, rn = radii_s(lat)
    cl0 = c[0] * l0 + c[1] * l1 + c[2] * l2
    cl1 = c[3] * l0 + c[4] * l1 + c[5] * l2
    cl2 = c[6] * l0 + c[7] * l1 + c[8] * l2
    x0, x1, x2 = cross(wb0, wb1, wb2, l0, l1, l2)
    y0, y1, y2 = cross(wn0, wn1, wn2, cl0, cl1, cl2)
    va0 = vn + (c[0] * x0 + c[1] * x1 + c[2] * x2) - y0
    va1 = ve + (c[3] * x0 + c[4] * x1 + c[5] * x2) - y1
    va2 = vd + (c[6] * x0 + c[7] * x1 + c[8] * x2) - y2
    z[0] = (lat - g_lat) * (rm + h) + cl0
    z[1] = (lon - g_lon) * (rn + h) * math.cos(lat) + cl1
    z[2] = -(h - g_h) + cl2
    z[0] -= va0 * dt_align
    z[1] -= va1 * dt_align
    z[2] -= va2 * dt_align
    z[3] = va0 - g_vel[0]
    z[4] = va1 - g_vel[1]
    z[5] = va2 - g_vel[2]
    for r in range(6):
        for q in range(15):
            H[r, q] = 0.0
        H[r, r] = 1.0
    if l0 != 0.0 or l1 != 0.0 or l2 != 0.0:
        # H_r,phi = [cl x]
        H[0, 7], H[0, 8], H[1, 6], H[1, 8], H[2, 6], H[2, 7] = -cl2, cl1, cl2, -cl0, -cl1, cl0
        # -[w_in x][cl x] - [(C (l x w_ib)) x]
        u0, u1, u2 = cross(l0, l1, l2, wb0, wb1, wb2)
        e0 = c[0] * u0 + c[1] * u1 + c[2] * u2
        e1 = c[3] * u0 + c[4] * u1 + c[5] * u2
        e2 = c[6] * u0 + c[7] * u1 + c[8] * u2
        sw = ((0.0, -wn2, wn1), (wn2, 0.0, -wn0), (-wn1, wn0, 0.0))
        sc = ((0.0, -cl2, cl1), (cl2, 0.0, -cl0), (-cl1, cl0, 0.0))
        se = ((0.0, -e2, e1), (e2, 0.0, -e0), (-e1, e0, 0.0))
        sl = ((0.0, -l2, l1), (l2, 0.0, -l0), (-l1, l0, 0.0))
        for a in range(3):
            for b in range(3):
                acc = 0.0
                acc2 = 0.0
                for q in range(3):
                    acc += sw[a][q] * sc[q][b]
                    acc2 += c[3 * a + q] * sl[q][b]
                H[3 + a, 6 + b] = -acc - se[a][b]
                H[3 + a, 12 + b] = -acc2


# --- from Python (tests, analysis): the same kernels on new arrays ---------------------------------
def system_matrix(lat, h, vn, ve, vd, cbn, f_n, tau_a, tau_g):
    """F (15x15) of :func:`fill_system_matrix`; cbn (3x3) C_b^n, f_n (3,), tau_* (3,) (inf ok)."""
    F = np.zeros((15, 15))
    rate = lambda tau: np.array([0.0 if math.isinf(x) else -1.0 / x for x in tau])  # noqa: E731
    fill_system_matrix(F, lat, h, vn, ve, vd, np.ascontiguousarray(cbn, dtype=float).reshape(9),
                       float(f_n[0]), float(f_n[1]), float(f_n[2]), rate(tau_a), rate(tau_g))
    return F


def noise_gqg(cbn, q_accel, q_gyro, q_bias_accel, q_bias_gyro):
    """G Q_c G^T (15x15) of :func:`fill_noise` (per second) for the white-noise PSDs (3,) each."""
    Q = np.zeros((15, 15))
    f = lambda x: np.ascontiguousarray(x, dtype=float).reshape(3)  # noqa: E731
    fill_noise(Q, np.ascontiguousarray(cbn, dtype=float).reshape(9), f(q_accel), f(q_gyro), f(q_bias_accel),
               f(q_bias_gyro), 1.0)
    return Q


def gps_innovation(s, omega_ib_b, lever, gps_lat, gps_lon, gps_h, gps_vel, dt_align=0.0):
    """(z (6,), H (6x15)) of :func:`gps_model` for the state s (10,)."""
    z, H = np.empty(6), np.empty((6, 15))
    w = np.asarray(omega_ib_b, dtype=float)
    gps_model(np.asarray(s, dtype=float), float(w[0]), float(w[1]), float(w[2]), np.asarray(lever, dtype=float),
              gps_lat, gps_lon, gps_h, np.asarray(gps_vel, dtype=float), dt_align, z, H)
    return z, H
