"""The 15-state error model of SPEC §5.2-5.4 as plain kernels (F, Q_d, GPS H and innovation).

State order: dr^n (NED m), dv^n, phi (attitude error in the true n frame), db_a, db_g;
estimate minus truth; C_est = (I - [phi x]) C_true.
"""

from __future__ import annotations

import math

import numpy as np

from .. import earth


def skew3(x, y, z):
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def system_matrix(lat, h, vn, ve, vd, cbn, f_n, tau_a, tau_g):
    """Continuous-time F (15x15) at the current best estimate (SPEC §5.2).

    cbn: C_b^n (3x3); f_n: specific force in NED (3,); tau_*: (3,) correlation times (inf ok)."""
    rm, rn = earth.radii_s(lat)
    rm += h
    rn += h
    w = earth.OMEGA_IE
    s, c = math.sin(lat), math.cos(lat)
    t = s / c
    g = earth.gravity_s(lat, h)
    rm0, rn0 = rm - h, rn - h
    F = np.zeros((15, 15))
    # F_rr
    F[0, 0] = -vd / rm
    F[0, 2] = vn / rm
    F[1, 0] = ve * t / rn
    F[1, 1] = -(vd + vn * t) / rn
    F[1, 2] = ve / rn
    F[0:3, 3:6] = np.eye(3)
    # F_vr
    F[3, 0] = -2 * ve * w * c / rm - ve * ve / (rm * rn * c * c)
    F[3, 2] = vn * vd / (rm * rm) - ve * ve * t / (rn * rn)
    F[4, 0] = 2 * w * (vn * c - vd * s) / rm + vn * ve / (rm * rn * c * c)
    F[4, 2] = (ve * vd + vn * ve * t) / (rn * rn)
    F[5, 0] = 2 * w * ve * s / rm
    F[5, 2] = -ve * ve / (rn * rn) - vn * vn / (rm * rm) + 2 * g / (math.sqrt(rm0 * rn0) + h)
    # F_vv
    F[3, 3] = vd / rm
    F[3, 4] = -2 * (w * s + ve * t / rn)
    F[3, 5] = vn / rm
    F[4, 3] = 2 * w * s + ve * t / rn
    F[4, 4] = (vd + vn * t) / rn
    F[4, 5] = 2 * w * c + ve / rn
    F[5, 3] = -2 * vn / rm
    F[5, 4] = -2 * (w * c + ve / rn)
    # F_v,phi = [f^n x]
    F[3:6, 6:9] = skew3(f_n[0], f_n[1], f_n[2])
    F[3:6, 9:12] = cbn
    # F_phi,r
    F[6, 0] = -w * s / rm
    F[6, 2] = ve / (rn * rn)
    F[7, 2] = -vn / (rm * rm)
    F[8, 0] = -w * c / rm - ve / (rm * rn * c * c)
    F[8, 2] = -ve * t / (rn * rn)
    # F_phi,v
    F[6, 4] = 1.0 / rn
    F[7, 3] = -1.0 / rm
    F[8, 4] = -t / rn
    # F_phi,phi = -[w_in x]
    F[6:9, 6:9] = -skew3(w * c + ve / rn, -vn / rm, -w * s - ve * t / rn)
    F[6:9, 12:15] = -cbn
    # bias Gauss-Markov blocks
    for i in range(3):
        F[9 + i, 9 + i] = 0.0 if math.isinf(tau_a[i]) else -1.0 / tau_a[i]
        F[12 + i, 12 + i] = 0.0 if math.isinf(tau_g[i]) else -1.0 / tau_g[i]
    return F


def noise_gqg(cbn, q_accel, q_gyro, q_bias_accel, q_bias_gyro):
    """G Q_c G^T (15x15) for the white-noise PSDs (3,) each (SPEC §5.2)."""
    Q = np.zeros((15, 15))
    Q[3:6, 3:6] = (cbn * q_accel) @ cbn.T
    Q[6:9, 6:9] = (cbn * q_gyro) @ cbn.T
    i = np.arange(3)
    Q[9 + i, 9 + i] = q_bias_accel
    Q[12 + i, 12 + i] = q_bias_gyro
    return Q


_DIAG = np.arange(15)


def discretize(F, gqg, dt, method="trapezoid"):
    """(Phi, Q_d) with Phi = I + F dt and Q_d first order or trapezoidal (SPEC §5.3)."""
    phi = F * dt
    phi[_DIAG, _DIAG] += 1.0
    if method == "first":
        qd = gqg * dt
    else:
        qd = 0.5 * (phi @ gqg @ phi.T + gqg) * dt
    return phi, qd


def gps_model(lat, lon, h, vel, cbn, omega_ib_b, omega_in_n, lever, gps_lat, gps_lon, gps_h, gps_vel, dt_align=0.0):
    """Innovation z (6,) = INS - GPS [NED m, m/s] and H (6x15) with the lever arm (SPEC §5.4).

    dt_align: the fix is dt_align seconds older than the INS state; the predicted antenna position is
    moved back along its velocity by that much (first-order time alignment)."""
    rm, rn = earth.radii_s(lat)
    cl = cbn @ lever
    wxl = np.cross(omega_ib_b, lever)
    v_ant = vel + cbn @ wxl - np.cross(omega_in_n, cl)
    z = np.empty(6)
    z[0] = (lat - gps_lat) * (rm + h) + cl[0]
    z[1] = (lon - gps_lon) * (rn + h) * math.cos(lat) + cl[1]
    z[2] = -(h - gps_h) + cl[2]
    z[:3] -= v_ant * dt_align
    z[3:] = v_ant - gps_vel
    H = np.zeros((6, 15))
    H[0:3, 0:3] = np.eye(3)
    H[3:6, 3:6] = np.eye(3)
    if np.any(lever != 0.0):
        scl = skew3(*cl)
        H[0:3, 6:9] = scl
        H[3:6, 6:9] = -skew3(*omega_in_n) @ scl - skew3(*(cbn @ np.cross(lever, omega_ib_b)))
        H[3:6, 12:15] = -cbn @ skew3(*lever)
    return z, H
