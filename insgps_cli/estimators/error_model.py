"""The error model of SPEC §5.2-5.4 as kernels (F, G Qc G^T, GPS innovation and H), with 15, 21 or
27 IMU error states ([filter] states; docs in formats/config.md).

State order (``n_imu`` = 15, 21 or 27 IMU states; aiding states, e.g. an odometer scale factor, follow
at index n_imu):

* 0-2 dr^n (NED m), 3-5 dv^n, 6-8 phi (attitude error in the true n frame), estimate minus truth,
  C_est = (I - [phi x]) C_true;
* 9-11 db_a, 12-14 db_g: the residual additive biases (truth minus estimate);
* 15-17 ds_g, 18-20 ds_a (n_imu >= 21): the residual gyro / accelerometer scale-factor errors;
* 21-26 (n_imu = 27): six misalignment / non-orthogonality entries of the sensor models' M
  (:data:`MISALIGN_ENTRIES`, (sensor, row, column); row = sensing axis, column = the axis of the true
  rate / force that leaks into it): the gyro's upper triangle (0,1), (0,2), (1,2) and the
  accelerometer's lower triangle (1,0), (2,0), (2,1). The accelerometer's is the classic 3-angle
  non-orthogonality of a triad (its x axis and x-y plane define the body's); the gyro's are the
  complementary entries, among them the leak of the yaw rate into the x and y gyros, which every
  turn excites. The other six entries (gyro (1,0), (2,0), (2,1), accelerometer (0,1), (0,2), (1,2))
  stay folded into the bias states. Measured on figure8 tactical (10 runs, bench/bench_models.py):
  the gyro's six entries alone or the accelerometer's upper triangle leave the accelerometer-bias
  NEES block at 4.7-4.9 (3 dof) after the turn reversal; this choice keeps it at 2.7.

Sensor model (sim/sensors.py): w~ = (I + S_g + M_g) w + b_g + n_g, f~ = (I + S_a + M_a) f + b_a + n_a.
The filter compensates w^ = (I + S^_g + M^_g)^-1 (w~ - b^_g) (and f^ with S^_a), so the residual
errors of the compensated outputs are, to first order,
d w = w^ - w = db_g + diag(w) ds_g + dM_g w,  d f = db_a + diag(f) ds_a + dM_a f
(dM_* with the estimated entries only), with every d = truth minus estimate (so the feedback is
s^ <- s^ + ds^, as for the biases), which adds to F (SPEC §5.2): dv' += C_b^n (diag(f) ds_a + dM_a f),
phi' -= C_b^n (diag(w) ds_g + dM_g w).
The new states are first-order Markov / random constants (F = -1/tau or 0, random-walk PSDs in Q).

Gauss-Markov bias states ([filter] bias_model = "markov", six more states after the n_imu IMU ones,
at i_c = n_imu: c_a (3), c_g (3)): the sensor's bias b = c + g is a turn-on constant (plus any random
walk) c and a first-order Gauss-Markov instability g (sigma, tau; the generator's model, sim/sensors.py).
States 9-14 stay the TOTAL bias errors db = b - b^ (so every coupling into velocity, attitude and the
GPS rows, the feedback and the outputs are those of the 15-state model); the new states are the
turn-on parts' errors dc. With the nominal b^' = -(b^ - c^)/tau, c^' = 0 (the kernel's bias decay):
db' = -(db - dc)/tau + w_gm + w_rw, dc' = w_rw, so F[9+i, 9+i] = -1/tau (as the single state),
F[9+i, i_c+i] = +1/tau, and Q_bb = 2 sigma^2/tau + q_rw, Q_cc = Q_bc = q_rw (the random walk drives
both, the instability the total only). P0: var(db) = turn_on^2 + sigma^2, var(dc) = cov(db, dc) =
turn_on^2. Exact for the generator's b = turn-on + GM + RW, where one state per axis is not (a GM on
the single state decays the turn-on part's P, a random walk standing in for the GM integrates to
more than its variance along a mode the fixes do not observe).

The kernels are written once and compiled into the filter's loop (:mod:`._ekf_kernel`, see
:mod:`insgps_cli._jit`); :func:`system_matrix`, :func:`noise_gqg` and :func:`gps_innovation` call them
from Python (tests, analysis).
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
    pattern of f_pattern(15) are left untouched, zero in the caller's array). c = C_b^n flat (9,),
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
def fill_bias_markov(F, Sg, i_c, fa, fg, qrw, dt):
    """The Gauss-Markov bias states ([filter] bias_model = "markov") into F and Sg = G Qc G^T dt: the
    total bias rows' coupling +1/tau to the turn-on states i_c.. (accelerometer i_c..i_c+2, gyro
    i_c+3..i_c+5; fa/fg = -1/tau, 0 for tau = inf) and the random walk qrw (6,) (accelerometer, gyro;
    PSDs) driving both the turn-on state and the total (Sg[9+i, 9+i], the total's, is fill_noise's:
    the instability's 2 sigma^2/tau plus qrw)."""
    for i in range(3):
        F[9 + i, i_c + i] = -fa[i]
        F[12 + i, i_c + 3 + i] = -fg[i]
        qa = qrw[i] * dt
        qg = qrw[3 + i] * dt
        Sg[i_c + i, i_c + i] = qa
        Sg[9 + i, i_c + i] = qa
        Sg[i_c + i, 9 + i] = qa
        Sg[i_c + 3 + i, i_c + 3 + i] = qg
        Sg[12 + i, i_c + 3 + i] = qg
        Sg[i_c + 3 + i, 12 + i] = qg


#: the receiver's Gauss-Markov position error states ([gps] error_model = "markov"): N, E, D, after the
#: IMU states and the six turn-on states (bias_model = "markov"), before any aiding states
N_GNSS_MARKOV = 3


@kernel
def gnss_markov_step(P, dx, i_p, rate, var, dt, openl):
    """The exact transition of the receiver's Gauss-Markov position error states i_p..i_p+2 over dt
    ([gps] error_model = "markov"; e' = -e/tau + w, E[w w'] = 2 sigma^2/tau delta): with phi = exp(-dt/tau),
    P <- G P G^T + Q, G the identity but phi on those states, Q = sigma^2 (1 - phi^2) on their diagonal
    (van Loan's Phi and Q of the scalar process, exactly); open loop (``openl``) also dx_e <- phi dx_e.
    The states have no F entries of their own (their rows and columns of F are zero: nothing drives
    them but their noise, they drive nothing), so applied after the propagation of the rest with
    I + F dt over the same dt it completes the step exactly: the two transitions act on disjoint
    blocks. rate (3,) = 1/tau, var (3,) = sigma^2."""
    n = P.shape[0]
    for a in range(3):
        i = i_p + a
        ph = math.exp(-dt * rate[a])
        for c in range(n):
            P[i, c] *= ph
        for r in range(n):
            P[r, i] *= ph
        P[i, i] += var[a] * (1.0 - ph * ph)
        if openl:
            dx[i] *= ph


@kernel
def gnss_markov_measurement(z, H, i_p, e0, e1, e2):
    """The receiver's Gauss-Markov position error in the GNSS position rows ([gps] error_model =
    "markov"): the fix is p~ = p_ant + e + white noise, so the predicted fix is the INS's antenna
    position plus the estimate e^ (e0, e1, e2, NED m) and z_r = p^_ant + e^ - p~; with the state
    de = e^ - e (estimate minus truth, as every error state), z_r = H_r dx + de - noise: H[a, i_p + a]
    = +1 for the position rows a = 0..2 (the lever arm's columns unchanged); the velocity rows stay
    those of the white model."""
    z[0] += e0
    z[1] += e1
    z[2] += e2
    for a in range(3):
        H[a, i_p + a] = 1.0


def gnss_markov_transition(tau, sigma, dt):
    """(phi (3,), q (3,)) of :func:`gnss_markov_step` over dt for tau, sigma (3,) each."""
    tau = np.broadcast_to(np.asarray(tau, dtype=float), (3,))
    sig = np.broadcast_to(np.asarray(sigma, dtype=float), (3,))
    ph = np.exp(-dt / tau)
    return ph, sig ** 2 * (1.0 - ph ** 2)


#: the Gauss-Markov bias model's extra states (bias_model = "markov"): the turn-on parts of the
#: accelerometer and gyro biases, after the n_imu IMU error states
N_MARKOV = 6

#: IMU error-state counts ([filter] states) and the blocks beyond the 15 of SPEC §5.1
N_IMU_STATES = (15, 21, 27)
I_SG, I_SA, I_MG = 15, 18, 21
#: the misalignment entries (sensor 0 = gyro / 1 = accelerometer, row, column) of M that the 27-state
#: model estimates, in state order 21..26
MISALIGN_ENTRIES = ((0, 0, 1), (0, 0, 2), (0, 1, 2), (1, 1, 0), (1, 2, 0), (1, 2, 1))
_MIS_SEN = tuple(e[0] for e in MISALIGN_ENTRIES)
_MIS_ROW = tuple(e[1] for e in MISALIGN_ENTRIES)
_MIS_COL = tuple(e[2] for e in MISALIGN_ENTRIES)

#: the IMU error states 15..26 for display, export and the summary: (group, axis label, unit, factor
#: from SI) in state order; groups: scale_factor/gyro, scale_factor/accel (ppm), misalignment/gyro,
#: misalignment/accel (mrad; axis "xy" = the x sensing axis's sensitivity to the y axis)
IMU_STATE_LABELS = tuple([("scale_factor/gyro", a, "ppm", 1e6) for a in "xyz"]
                         + [("scale_factor/accel", a, "ppm", 1e6) for a in "xyz"]
                         + [(("misalignment/gyro", "misalignment/accel")[sen], "xyz"[r] + "xyz"[c], "mrad", 1e3)
                            for sen, r, c in MISALIGN_ENTRIES])

# F's sparsity pattern of the 15 states (SPEC §5.2) by row: the columns that can be non-zero
_F_ROWS_15 = (
    (0, 2, 3), (0, 1, 2, 4), (5,),
    (0, 2, 3, 4, 5, 7, 8, 9, 10, 11), (0, 2, 3, 4, 5, 6, 8, 9, 10, 11), (0, 2, 3, 4, 6, 7, 9, 10, 11),
    (0, 2, 4, 7, 8, 12, 13, 14), (2, 3, 6, 8, 12, 13, 14), (0, 2, 4, 6, 7, 12, 13, 14),
    (9,), (10,), (11,), (12,), (13,), (14,),
)


def f_pattern(n_imu: int, n_states: int | None = None, markov: bool = False) -> tuple:
    """F's sparsity pattern by row (the columns that can be non-zero) for ``n_imu`` IMU states (15, 21,
    27), ``markov``: then the six Gauss-Markov turn-on states (:func:`fill_bias_markov`), padded with
    empty rows up to ``n_states`` (aiding states, whose rows their owner adds)."""
    if n_imu not in N_IMU_STATES:
        raise ValueError(f"n_imu must be one of {N_IMU_STATES}, got {n_imu}")
    rows = [list(r) for r in _F_ROWS_15]
    if n_imu >= 21:
        for i in range(3, 6):
            rows[i] += [I_SA, I_SA + 1, I_SA + 2]
        for i in range(6, 9):
            rows[i] += [I_SG, I_SG + 1, I_SG + 2]
    if n_imu >= 27:
        for k, (sen, _, _) in enumerate(MISALIGN_ENTRIES):
            for i in ((6, 7, 8) if sen == 0 else (3, 4, 5)):
                rows[i].append(I_MG + k)
    rows += [[i] for i in range(15, n_imu)]
    n_own = n_imu + (N_MARKOV if markov else 0)
    if markov:
        for i in range(6):
            rows[9 + i].append(n_imu + i)
        rows += [[] for _ in range(N_MARKOV)]
    n_states = n_own if n_states is None else n_states
    if n_states < n_own:
        raise ValueError(f"n_states {n_states} < the {n_own} IMU error states")
    rows += [[] for _ in range(n_own, n_states)]
    return tuple(tuple(sorted(r)) for r in rows)


def noise_pattern(n_imu: int, markov: bool = False) -> tuple:
    """The non-zeros (i, k) of G Qc G^T dt for ``n_imu`` IMU states (the velocity and attitude 3x3
    blocks, the diagonal of every IMU error state from 9 on; ``markov``: the turn-on states' diagonal
    and their cross terms with the total biases)."""
    out = tuple((i, k) for b in (3, 6) for i in range(b, b + 3) for k in range(b, b + 3)) + tuple(
        (i, i) for i in range(9, n_imu))
    if markov:
        out += tuple(p for i in range(6) for p in ((9 + i, n_imu + i), (n_imu + i, 9 + i), (n_imu + i, n_imu + i)))
    return out


@kernel
def fill_imu_states(F, Sg, c, fb0, fb1, fb2, wb0, wb1, wb2, n_imu, fx, qx, dt):
    """The states beyond the 15 (n_imu = 21 or 27) into F and Sg = G Qc G^T dt: the columns of the
    scale factors (and the gyro misalignment) in the velocity and attitude rows, evaluated with the
    compensated body specific force fb* and rate wb*, and their own rows: F[i, i] = fx[i - 15]
    (-1/tau, 0 for a random constant / walk), Sg[i, i] = qx[i - 15] dt (random-walk PSD). c = C_b^n
    flat (9,). Nothing is written for n_imu = 15."""
    if n_imu <= 15:
        return
    for i in range(3):
        for j in range(3):
            cij = c[3 * i + j]
            fj = fb0 if j == 0 else (fb1 if j == 1 else fb2)
            wj = wb0 if j == 0 else (wb1 if j == 1 else wb2)
            F[3 + i, I_SA + j] = cij * fj          # dv' = C diag(f) ds_a
            F[6 + i, I_SG + j] = -cij * wj         # phi' = -C diag(w) ds_g
    if n_imu >= 27:
        for i in range(3):
            for k in range(6):
                col = _MIS_COL[k]
                if _MIS_SEN[k] == 0:
                    wc = wb0 if col == 0 else (wb1 if col == 1 else wb2)
                    F[6 + i, I_MG + k] = -c[3 * i + _MIS_ROW[k]] * wc    # phi' = -C dM_g w
                else:
                    fc = fb0 if col == 0 else (fb1 if col == 1 else fb2)
                    F[3 + i, I_MG + k] = c[3 * i + _MIS_ROW[k]] * fc     # dv' = C dM_a f
    for i in range(15, n_imu):
        F[i, i] = fx[i - 15]
        Sg[i, i] = qx[i - 15] * dt


@kernel
def gain_inverse(out, s, m, use_m, sensor):
    """out (9,) = (I + diag(s) + M)^-1 flat (row-major): the compensation of one triad (``sensor`` 0 =
    gyro, 1 = accelerometer) for the scale factors s (3,) and, when use_m, the misalignment M with
    that sensor's entries of m (6,) (MISALIGN_ENTRIES order; else M = 0). The exact 3x3 inverse by
    cofactors."""
    a = np.zeros(9)
    a[0], a[4], a[8] = 1.0 + s[0], 1.0 + s[1], 1.0 + s[2]
    if use_m:
        for k in range(6):
            if _MIS_SEN[k] == sensor:
                a[3 * _MIS_ROW[k] + _MIS_COL[k]] = m[k]
    c00 = a[4] * a[8] - a[5] * a[7]
    c01 = a[5] * a[6] - a[3] * a[8]
    c02 = a[3] * a[7] - a[4] * a[6]
    det = a[0] * c00 + a[1] * c01 + a[2] * c02
    out[0] = c00 / det
    out[1] = (a[2] * a[7] - a[1] * a[8]) / det
    out[2] = (a[1] * a[5] - a[2] * a[4]) / det
    out[3] = c01 / det
    out[4] = (a[0] * a[8] - a[2] * a[6]) / det
    out[5] = (a[2] * a[3] - a[0] * a[5]) / det
    out[6] = c02 / det
    out[7] = (a[1] * a[6] - a[0] * a[7]) / det
    out[8] = (a[0] * a[4] - a[1] * a[3]) / det


@kernel
def gps_model(s, wb0, wb1, wb2, lever, g_lat, g_lon, g_h, g_vel, dt_align, z, H, n_imu):
    """Innovation z (6,) = INS - GPS [NED m, m/s] and H (6 x N, zero beyond the 15th column) with the lever arm (SPEC §5.4), for the
    navigation state s (10,) and the body rate w_ib^b = (wb0, wb1, wb2). Components of z are NaN where
    the fix lacks them (velocity). dt_align: the fix is that many seconds older than the INS state; the
    predicted antenna position is moved back along its velocity (first-order time alignment). n_imu:
    the IMU error states (15, 21, 27): the antenna velocity's gyro columns (bias, and scale factor and
    misalignment through the compensated rate) are filled for those present."""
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
        for q in range(H.shape[1]):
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
        # the compensated rate's other error states: d w = diag(w) ds_g + dM_g w
        wb = (wb0, wb1, wb2)
        if n_imu >= 21:
            for a in range(3):
                for b in range(3):
                    H[3 + a, I_SG + b] = H[3 + a, 12 + b] * wb[b]
        if n_imu >= 27:
            for a in range(3):
                for k in range(6):
                    if _MIS_SEN[k] == 0:
                        H[3 + a, I_MG + k] = H[3 + a, 12 + _MIS_ROW[k]] * wb[_MIS_COL[k]]


# --- from Python (tests, analysis): the same kernels on new arrays ---------------------------------
def _rates(tau):
    return np.array([0.0 if math.isinf(x) else -1.0 / x for x in np.ravel(tau)], dtype=float)


def system_matrix(lat, h, vn, ve, vd, cbn, f_n, tau_a, tau_g, n_imu=15, f_b=None, w_b=None, tau_x=None,
                  markov=False):
    """F (n_imu x n_imu) of :func:`fill_system_matrix` and :func:`fill_imu_states`; cbn (3x3) C_b^n,
    f_n (3,) the specific force in NED, tau_* (3,) (inf ok); for n_imu > 15 also the compensated body
    specific force f_b and rate w_b (3,) and tau_x (n_imu - 15,) of the extra states (default inf).
    ``markov``: (n_imu + 6) square, with the Gauss-Markov turn-on states of :func:`fill_bias_markov`."""
    nt = n_imu + (N_MARKOV if markov else 0)
    F = np.zeros((nt, nt))
    c = np.ascontiguousarray(cbn, dtype=float).reshape(9)
    fill_system_matrix(F, lat, h, vn, ve, vd, c, float(f_n[0]), float(f_n[1]), float(f_n[2]), _rates(tau_a),
                       _rates(tau_g))
    if n_imu > 15:
        f_b = np.asarray(f_b, dtype=float)
        w_b = np.asarray(w_b, dtype=float)
        fx = _rates(np.full(n_imu - 15, np.inf) if tau_x is None else tau_x)
        fill_imu_states(F, np.zeros((nt, nt)), c, float(f_b[0]), float(f_b[1]), float(f_b[2]),
                        float(w_b[0]), float(w_b[1]), float(w_b[2]), n_imu, fx, np.zeros(n_imu - 15), 1.0)
    if markov:
        fill_bias_markov(F, np.zeros((nt, nt)), n_imu, _rates(tau_a), _rates(tau_g), np.zeros(6), 1.0)
    return F


def noise_gqg(cbn, q_accel, q_gyro, q_bias_accel, q_bias_gyro, n_imu=15, q_x=None, q_rw=None):
    """G Q_c G^T (n_imu x n_imu) of :func:`fill_noise` / :func:`fill_imu_states` (per second) for the
    white-noise PSDs (3,) each and q_x (n_imu - 15,) the random-walk PSDs of the extra states;
    ``q_rw`` (6,) (accelerometer, gyro): with the Gauss-Markov turn-on states ((n_imu + 6) square,
    :func:`fill_bias_markov`; q_bias_* are then the totals' PSDs, instability plus random walk)."""
    nt = n_imu + (0 if q_rw is None else N_MARKOV)
    Q = np.zeros((nt, nt))
    f = lambda x: np.ascontiguousarray(x, dtype=float).reshape(3)  # noqa: E731
    c = np.ascontiguousarray(cbn, dtype=float).reshape(9)
    fill_noise(Q, c, f(q_accel), f(q_gyro), f(q_bias_accel), f(q_bias_gyro), 1.0)
    if n_imu > 15:
        qx = np.zeros(n_imu - 15) if q_x is None else np.ascontiguousarray(q_x, dtype=float)
        fill_imu_states(np.zeros((nt, nt)), Q, c, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, n_imu, np.zeros(n_imu - 15),
                        qx, 1.0)
    if q_rw is not None:
        fill_bias_markov(np.zeros((nt, nt)), Q, n_imu, np.zeros(3), np.zeros(3),
                         np.ascontiguousarray(q_rw, dtype=float).reshape(6), 1.0)
    return Q


def gps_innovation(s, omega_ib_b, lever, gps_lat, gps_lon, gps_h, gps_vel, dt_align=0.0, n_imu=15, n_states=None,
                   i_gm=-1, e_gm=None):
    """(z (6,), H (6 x n_states)) of :func:`gps_model` for the state s (10,), n_imu IMU error states
    (n_states >= n_imu: aiding states after them, zero columns here); ``i_gm`` >= 0: the receiver's
    Gauss-Markov position error states there with the estimate ``e_gm`` (3,) NED m
    (:func:`gnss_markov_measurement`)."""
    z, H = np.empty(6), np.empty((6, n_imu if n_states is None else n_states))
    w = np.asarray(omega_ib_b, dtype=float)
    gps_model(np.asarray(s, dtype=float), float(w[0]), float(w[1]), float(w[2]), np.asarray(lever, dtype=float),
              gps_lat, gps_lon, gps_h, np.asarray(gps_vel, dtype=float), dt_align, z, H, n_imu)
    if i_gm >= 0:
        e = np.zeros(3) if e_gm is None else np.asarray(e_gm, dtype=float)
        gnss_markov_measurement(z, H, int(i_gm), float(e[0]), float(e[1]), float(e[2]))
    return z, H


def compensation(s, m=None, sensor=0):
    """(I + diag(s) + M)^-1 (3x3) of :func:`gain_inverse`; m (6,) in MISALIGN_ENTRIES order or None."""
    out = np.empty(9)
    gain_inverse(out, np.ascontiguousarray(s, dtype=float), np.zeros(6) if m is None else np.ascontiguousarray(
        m, dtype=float), m is not None, sensor)
    return out.reshape(3, 3)
