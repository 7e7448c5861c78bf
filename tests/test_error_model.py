"""The error-state model against independent references (SPEC §5.1-5.5): F and H by finite
differences of the nonlinear model written here from SPEC §3.2 / §5.1 / §5.4 (the continuous NED
equations, the exact error definitions, the exact antenna position via ECEF), the lever arm and the
open loop judged against the generator's truth. Nothing here compares with goldens or with a
second copy of the kernels."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from insgps_cli import config, earth, metrics, rotation
from insgps_cli.estimators.ekf import run_filter
from insgps_cli.estimators import error_model
from insgps_cli.estimators.error_model import gps_innovation, system_matrix
from insgps_cli.estimators.init import initial_state
from insgps_cli.sim import gnss, sensors
from insgps_cli.sim.generate import generate, physical_tuning
from insgps_cli.sim.trajectory import scenario

W = earth.OMEGA_IE


# --- the nonlinear model, from SPEC §3.2 and §5.1 (numpy, no kernel code) ----------------------------
def _xdot(x, f_b, w_b):
    """Time derivative of the navigation state x = (lat, lon, h, v (3,), C (3, 3)) (SPEC §3.2)."""
    lat, lon, h, v, C = x
    rm, rn = earth.radii(lat)
    w_ie = np.array([W * np.cos(lat), 0.0, -W * np.sin(lat)])
    w_en = np.array([v[1] / (rn + h), -v[0] / (rm + h), -v[1] * np.tan(lat) / (rn + h)])
    g = np.array([0.0, 0.0, float(earth.gravity(lat, h))])
    vdot = C @ f_b - np.cross(2.0 * w_ie + w_en, v) + g
    cdot = C @ rotation.skew(w_b) - rotation.skew(w_ie + w_en) @ C
    return (v[0] / (rm + h), v[1] / ((rn + h) * np.cos(lat)), -v[2], vdot, cdot)


def _advance(x, xd, tau):
    return tuple(a + tau * b for a, b in zip(x, xd))


def _error(xh, x):
    """The 9 navigation error states of SPEC §5.1: estimate minus truth, D_R at the truth, phi-angle."""
    lat, lon, h, v, C = x
    lath, lonh, hh, vh, Ch = xh
    rm, rn = earth.radii(lat)
    dr = [(rm + h) * (lath - lat), (rn + h) * np.cos(lat) * (lonh - lon), -(hh - h)]
    # phi = -Log(C_hat C^T); C_hat, C off SO(3) by O(tau^2) only (central differences cancel it)
    u, _, vt = np.linalg.svd(Ch @ C.T)
    phi = -rotation.dcm_to_rotvec(u @ vt)
    return np.concatenate([dr, vh - v, phi])


def _perturbed(x, dx):
    """The estimate whose error (SPEC §5.1) against truth x is dx[:9]."""
    lat, lon, h, v, C = x
    rm, rn = earth.radii(lat)
    return (lat + dx[0] / (rm + h), lon + dx[1] / ((rn + h) * np.cos(lat)), h - dx[2], v + dx[3:6],
            rotation.rotvec_to_dcm(-dx[6:9]) @ C)


# --- the IMU outputs the estimate integrates: the sensor model of sim/sensors.py, compensated exactly --
# the 27-state model's misalignment entries (sensor 0 = gyro, 1 = accelerometer, row, column), in order
MIS = ((0, 0, 1), (0, 0, 2), (0, 1, 2), (1, 1, 0), (1, 2, 0), (1, 2, 1))


def _mis_matrix(m6, sensor=None):
    """M (3x3) with the entries m6 at MIS (those of ``sensor`` only, when given)."""
    M = np.zeros((3, 3))
    for k, (sen, i, j) in enumerate(MIS):
        if sensor is None or sen == sensor:
            M[i, j] = m6[k]
    return M


def _full_mis(rng, sigma):
    """A generator-like M: every off-diagonal entry drawn."""
    return (rng.standard_normal((3, 3)) * sigma) * (1.0 - np.eye(3))


def _compensated(x_true, dx, sensor):
    """What the estimate integrates: (I + S^ + M^)^-1 (x~ - b^) for the true rate / specific force
    x_true, the measured x~ = (I + S + M) x_true + b of the sensor (truth S, M, b: ``sensor``), and the
    estimate's S^, M^, b^ whose errors truth - estimate are dx[9:] (SPEC §5.1 and error_model's layout).
    Returns (f^, w^)."""
    f_b, w_b = x_true
    n = len(dx)
    Sa, Sg, Mg, Ma, ba, bg = (sensor[k] for k in ("Sa", "Sg", "Mg", "Ma", "ba", "bg"))
    dsg = dx[15:18] if n >= 21 else np.zeros(3)
    dsa = dx[18:21] if n >= 21 else np.zeros(3)
    dmg = _mis_matrix(dx[21:27], 0) if n >= 27 else np.zeros((3, 3))
    dma = _mis_matrix(dx[21:27], 1) if n >= 27 else np.zeros((3, 3))
    f_meas = (np.eye(3) + np.diag(Sa) + Ma) @ f_b + ba
    w_meas = (np.eye(3) + np.diag(Sg) + Mg) @ w_b + bg
    f_hat = np.linalg.solve(np.eye(3) + np.diag(Sa - dsa) + (Ma - dma), f_meas - (ba - dx[9:12]))
    w_hat = np.linalg.solve(np.eye(3) + np.diag(Sg - dsg) + (Mg - dmg), w_meas - (bg - dx[12:15]))
    return f_hat, w_hat


NO_SENSOR_ERRORS = {"Sa": np.zeros(3), "Sg": np.zeros(3), "Mg": np.zeros((3, 3)), "Ma": np.zeros((3, 3)),
                    "ba": np.zeros(3), "bg": np.zeros(3)}


def _error_rate(x, f_b, w_b, dx, tau, sensor=NO_SENSOR_ERRORS):
    """d/dt of the 9 navigation errors for the truth x and the estimate with error dx (15, 21 or 27,),
    the estimate driven by the compensated IMU outputs of :func:`_compensated` (SPEC §5.1), by a central
    difference in time."""
    xh = _perturbed(x, dx)
    fh, wh = _compensated((f_b, w_b), dx, sensor)
    xd, xhd = _xdot(x, f_b, w_b), _xdot(xh, fh, wh)
    return (_error(_advance(xh, xhd, tau), _advance(x, xd, tau))
            - _error(_advance(xh, xhd, -tau), _advance(x, xd, -tau))) / (2.0 * tau)


# perturbation per state (position, velocity, attitude, biases, scale factors, misalignments)
STEP = np.array([100.0] * 3 + [0.1] * 3 + [1e-5] * 3 + [1e-3] * 3 + [1e-6] * 3 + [1e-4] * 12)


def _f_numeric(x, f_b, w_b, tau=1e-2, n=15, sensor=NO_SENSOR_ERRORS):
    F = np.zeros((9, n))
    for j in range(n):
        d = np.zeros(n)
        d[j] = STEP[j]
        F[:, j] = (_error_rate(x, f_b, w_b, d, tau, sensor) - _error_rate(x, f_b, w_b, -d, tau, sensor)) / (2.0 * STEP[j])
    return F


def _random_state(rng):
    lat = rng.uniform(-1.3, 1.3)
    v = rng.standard_normal(3) * np.array([150.0, 150.0, 10.0])
    C = rotation.rotvec_to_dcm(rng.uniform(-2.0, 2.0, 3))
    return (lat, rng.uniform(-3, 3), rng.uniform(0.0, 12_000.0), v, C)


def _f_kernel(x, f_b, tau_a=np.inf, tau_g=np.inf, n=15, w_b=None, tau_x=None):
    lat, _, h, v, C = x
    return system_matrix(lat, h, v[0], v[1], v[2], C, C @ f_b, np.full(3, tau_a), np.full(3, tau_g), n_imu=n,
                         f_b=f_b, w_b=w_b, tau_x=tau_x)


# tolerances: 1e-4 of the largest entry of the entry's 3x3 block (the blocks F_rr .. F_phi,bg have
# their own units and scales; the smallest entries of a block are where the SPEC's first-order
# approximations live, e.g. F_rr neglects dR/dlat: ~2e-4 of -v_D/R_M itself), and the approximations
# SPEC §5.2 documents (found by the same check there)
def _tolerances(n):
    atol = np.full((9, n), 1e-13)
    atol[3, 0] = atol[4, 0] = 1e-10       # F_vr(1,1), F_vr(2,1): dR_N/dlat neglected in w_en (<= 2e-11 s^-2)
    atol[5, 0] = 3e-8                     # F_vr(3,1): the latitude gradient of gravity omitted (~8e-9 s^-2)
    rtol = np.full((9, n), 1e-4)
    rtol[5, 2] = 1e-2                     # F_vr(3,3): the KF-GINS form 2 gamma / (sqrt(R_M R_N) + h), 0.35 %
    return atol, rtol


def _block_scale(F):
    """Per entry, max |F| over its 3x3 block."""
    b = np.abs(F).reshape(F.shape[0] // 3, 3, F.shape[1] // 3, 3).max(axis=(1, 3))
    return np.repeat(np.repeat(b, 3, axis=0), 3, axis=1)


def _check_f(Fk, Fn, rtol_extra=0.0):
    atol, rtol = _tolerances(Fn.shape[1])
    err = np.abs(Fk[:9] - Fn)
    bad = err > atol + (rtol + rtol_extra) * np.maximum(np.abs(Fn), _block_scale(Fn))
    assert not bad.any(), "F entries off: " + ", ".join(
        f"[{i},{j}] kernel {Fk[i, j]:.6e} numeric {Fn[i, j]:.6e}" for i, j in zip(*np.nonzero(bad)))


def _imu_sample(rng, x):
    f_b = rng.standard_normal(3) * 3.0 + x[4].T @ np.array([0.0, 0.0, -9.8])
    w_b = rng.standard_normal(3) * 0.05
    return f_b, w_b


@pytest.mark.parametrize("n", [15, 21, 27])
@pytest.mark.parametrize("seed", range(6))
def test_f_equals_finite_differences_of_the_nonlinear_error_dynamics(seed, n):
    """F (15, 21, 27 states) against central differences of the nonlinear error dynamics, the estimate
    integrating the exactly compensated outputs of the sensor model (scale factor, misalignment)."""
    rng = np.random.default_rng(seed)
    x = _random_state(rng)
    f_b, w_b = _imu_sample(rng, x)
    Fn = _f_numeric(x, f_b, w_b, n=n)
    Fk = _f_kernel(x, f_b, n=n, w_b=w_b)
    assert Fk.shape == (n, n)
    _check_f(Fk, Fn)
    # the pattern is used: every structural entry of F_rr..F_phi,bg that the numbers make non-zero is there
    assert (np.abs(Fn) > 1e-9).sum() >= {15: 50, 21: 68, 27: 86}[n]
    # every non-zero the kernel writes is in the declared sparsity pattern (the covariance kernels
    # touch only those), and every entry of the 9 navigation rows that is numerically non-zero (above
    # the differences' own noise, the tolerance of _check_f) too
    pat = error_model.f_pattern(n)
    mask = np.zeros((n, n), dtype=bool)
    for i, row in enumerate(pat):
        mask[i, list(row)] = True
    assert not (np.abs(Fk) > 0)[~mask].any()
    atol, rtol = _tolerances(n)
    assert not (np.abs(Fn) > atol + rtol * _block_scale(Fn))[~mask[:9]].any()


@pytest.mark.parametrize("n", [21, 27])
def test_f_with_scale_factor_and_misalignment_present(n):
    """At a truth with consumer-grade S and M (2000 ppm, 2 mrad) the kernel's F, which takes the
    compensated outputs as the rates that the errors multiply, differs from the exact derivative
    (I + S^ + M^)^-1 e_i w^_i only at the order of |S + M| (documented first-order approximation)."""
    rng = np.random.default_rng(40 + n)
    x = _random_state(rng)
    f_b, w_b = _imu_sample(rng, x)
    sensor = {"Sa": rng.standard_normal(3) * 2e-3, "Sg": rng.standard_normal(3) * 2e-3,
              "Mg": _full_mis(rng, 2e-3), "Ma": _full_mis(rng, 2e-3),
              "ba": rng.standard_normal(3) * 0.05, "bg": rng.standard_normal(3) * 1e-3}
    Fn = _f_numeric(x, f_b, w_b, n=n, sensor=sensor)
    _check_f(_f_kernel(x, f_b, n=n, w_b=w_b), Fn, rtol_extra=2e-2)
    with pytest.raises(AssertionError):          # and the check is sharp enough to see a wrong sign
        Fw = _f_kernel(x, f_b, n=n, w_b=w_b)
        Fw[3:9, 15:] *= -1.0
        _check_f(Fw, Fn, rtol_extra=2e-2)


def test_f_bias_rows_are_the_gauss_markov_model():
    rng = np.random.default_rng(3)
    x = _random_state(rng)
    F = _f_kernel(x, np.array([0.1, 0.2, -9.7]), tau_a=300.0, tau_g=np.inf)
    np.testing.assert_array_equal(F[9:12], np.hstack([np.zeros((3, 9)), -np.eye(3) / 300.0, np.zeros((3, 3))]))
    np.testing.assert_array_equal(F[12:15], 0.0)
    tau_x = np.concatenate([np.full(6, 1000.0), np.full(6, np.inf)])
    F = _f_kernel(x, np.array([0.1, 0.2, -9.7]), n=27, w_b=np.array([0.01, 0.02, 0.3]), tau_x=tau_x)
    np.testing.assert_array_equal(F[15:27], np.hstack([np.zeros((12, 15)), np.diag(
        np.concatenate([np.full(6, -1e-3), np.zeros(6)]))]))


def _g_spec(C, n):
    """G (n x (12 + n - 15)) of SPEC §5.2 extended by identity driving noises of the extra states."""
    G = np.zeros((n, 12 + n - 15))
    G[3:6, 0:3] = C
    G[6:9, 3:6] = -C
    G[9:15, 6:12] = np.eye(6)
    G[15:, 12:] = np.eye(n - 15)
    return G


@pytest.mark.parametrize("n", [15, 21, 27])
def test_noise_is_g_qc_gt(n):
    rng = np.random.default_rng(7)
    C = rotation.rotvec_to_dcm(rng.uniform(-2, 2, 3))
    q = [rng.uniform(0.1, 2.0, 3) * 1e-6 for _ in range(4)]
    qx = rng.uniform(0.1, 2.0, n - 15) * 1e-12
    G = _g_spec(C, n)
    Qc = np.diag(np.concatenate(q + [qx]))
    np.testing.assert_allclose(error_model.noise_gqg(C, *q, n_imu=n, q_x=qx), G @ Qc @ G.T, rtol=1e-12, atol=1e-25)
    # and its non-zeros are in the declared pattern
    Q = error_model.noise_gqg(C, *q, n_imu=n, q_x=qx)
    mask = np.zeros((n, n), dtype=bool)
    for i, k in error_model.noise_pattern(n):
        mask[i, k] = True
    assert not (Q != 0)[~mask].any()


def test_compensation_is_the_inverse_gain():
    assert error_model.MISALIGN_ENTRIES == MIS          # the layout these tests are written for
    rng = np.random.default_rng(9)
    s, m = rng.standard_normal(3) * 0.01, rng.standard_normal(6) * 0.01
    for sensor in (0, 1):
        np.testing.assert_allclose(error_model.compensation(s, m, sensor),
                                   np.linalg.inv(np.eye(3) + np.diag(s) + _mis_matrix(m, sensor)), rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(error_model.compensation(s), np.diag(1.0 / (1.0 + s)), rtol=1e-14)


# --- H: the measurement z = INS - GPS of SPEC §5.4 with the exact antenna position --------------------
def _antenna(x, w_b, lever):
    """Antenna (lat, lon, h) exactly (via ECEF) and its NED velocity for the state x."""
    lat, lon, h, v, C = x
    rm, rn = earth.radii(lat)
    w_in = np.array([W * np.cos(lat) + v[1] / (rn + h), -v[0] / (rm + h), -W * np.sin(lat) - v[1] * np.tan(lat) / (rn + h)])
    la, lo, ha = earth.local_ned_to_geodetic(C @ lever, lat, lon, h)
    return (float(la), float(lo), float(ha)), v + C @ np.cross(w_b, lever) - np.cross(w_in, C @ lever)


def _z_exact(xh, x, w_b, w_bh, lever):
    """INS - GPS in NED metres at the estimate's antenna (noise-free GPS at the true antenna)."""
    (la, lo, ha), va = _antenna(x, w_b, lever)
    (lah, loh, hah), vah = _antenna(xh, w_bh, lever)
    zr = earth.geodetic_to_local_ned(lah, loh, hah, la, lo, ha)
    return np.concatenate([zr, vah - va])


def _nav(x):
    lat, lon, h, v, C = x
    return np.array([lat, lon, h, *v, *rotation.dcm_to_quat(C)])


# H's steps relative to F's: position 1 m, attitude 1e-3 rad (the exact antenna positions go through
# ECEF, whose rounding, ~1e-9 m, would be 5e-5 of a 1e-5 rad rotation of a 2 m lever arm); the scale
# factors and misalignments 1e-3 (their effect is the rate times the lever arm)
H_STEP = np.array([1e-2] * 3 + [1.0] * 3 + [100.0] * 3 + [1.0] * 6 + [10.0] * 12)


@pytest.mark.parametrize("n", [15, 21, 27])
@pytest.mark.parametrize("seed", range(4))
def test_h_equals_finite_differences_of_the_measurement(seed, n):
    rng = np.random.default_rng(100 + seed)
    x = _random_state(rng)
    lever = rng.uniform(-2.0, 2.0, 3)
    w_b = rng.standard_normal(3) * 0.3
    f_b = x[4].T @ np.array([0.0, 0.0, -9.8])
    (la, lo, ha), va = _antenna(x, w_b, lever)
    z0, Hk = gps_innovation(_nav(x), w_b, lever, la, lo, ha, va, n_imu=n, n_states=n + 1)
    assert Hk.shape == (6, n + 1)
    np.testing.assert_array_equal(Hk[:, n], 0.0)             # an aiding state after the IMU states
    Hk = Hk[:, :n]
    np.testing.assert_allclose(z0, 0.0, atol=1e-6)           # at the truth the innovation vanishes
    Hn = np.zeros((6, n))
    for j in range(n):
        d = np.zeros(n)
        d[j] = STEP[j] * H_STEP[j]
        wp = _compensated((f_b, w_b), d, NO_SENSOR_ERRORS)[1]
        wm = _compensated((f_b, w_b), -d, NO_SENSOR_ERRORS)[1]
        zp = _z_exact(_perturbed(x, d), x, w_b, wp, lever)
        zm = _z_exact(_perturbed(x, -d), x, w_b, wm, lever)
        Hn[:, j] = (zp - zm) / (2.0 * d[j])
    np.testing.assert_allclose(Hk, Hn, rtol=1e-5, atol=3e-6)
    if n > 15:
        assert np.abs(Hn[3:6, 15:18]).max() > 1e-2          # the scale-factor columns are exercised
    # and the kernel's own innovation at a perturbed estimate is the exact one to first order
    d = np.concatenate([[0.3, -0.2, 0.1], [0.02, -0.01, 0.03], [1e-4, -2e-4, 3e-4], np.zeros(6)])
    xh = _perturbed(x, d)
    zk, _ = gps_innovation(_nav(xh), w_b, lever, la, lo, ha, va)
    np.testing.assert_allclose(zk, _z_exact(xh, x, w_b, w_b, lever), rtol=0, atol=2e-6)


# --- runs against the generator's truth --------------------------------------------------------------
def _log(lever=(0.0, 0.0, 0.0), duration=240.0, preset="tactical", seed=11, scen="figure8"):
    gps = dataclasses.replace(gnss.get_gps_preset("realistic"), lever_arm=tuple(lever))
    return generate(scenario(scen, duration=duration), imu_rate=100.0, imu_spec=sensors.get_preset(preset),
                    preset_name=preset, gps_spec=gps, gps_preset="", mag_spec=None, seed=seed)


def _cfg(log, lever):
    doc, _ = config.resolve(None, {}, None, physical_tuning(log.meta, log.imu))
    return dataclasses.replace(config.to_si(doc), lever_arm=np.asarray(lever, dtype=float))


LEVER = np.array([1.2, -0.7, -1.5])


@pytest.fixture(scope="module")
def lever_log():
    return _log(lever=LEVER)


def _errors(log, cfg, mode):
    res = run_filter(log, cfg, initial_state(log, cfg, None), mode, "x")
    es = metrics.error_series(res, log.truth)
    return res, es


def test_lever_arm_against_truth(lever_log):
    """The generator puts the antenna at a lever arm: with it the IMU position is consistent with truth
    (errors explained by their sigma), without it the position carries the lever arm: in height by the
    lever arm's down component in the true attitude (the figure-8's heading averages the horizontal
    part only partly out)."""
    res, es = _errors(lever_log, _cfg(lever_log, LEVER), "closed")
    half = es.t >= es.t[0] + 60.0
    for e, s in ((es.pos[half], es.sigma_pos[half]), (es.vel[half], es.sigma_vel[half])):
        r = np.sqrt(np.mean((e / s) ** 2, axis=0))
        assert np.all(r < 2.0), r
    _, es0 = _errors(lever_log, _cfg(lever_log, np.zeros(3)), "closed")
    hor = np.sqrt(np.mean(es.pos[half, 0] ** 2 + es.pos[half, 1] ** 2))
    hor0 = np.sqrt(np.mean(es0.pos[half, 0] ** 2 + es0.pos[half, 1] ** 2))
    assert hor0 > 1.5 * hor
    assert np.max(np.sqrt(np.mean((es0.pos[half] / es0.sigma_pos[half]) ** 2, axis=0))) > 2.0
    # the down error without the lever arm: the antenna's height offset (C_b^n l)_D from truth
    m, tr = metrics.truth_at(lever_log.truth, es.t[half])
    cl_down = np.mean((rotation.quat_to_dcm(tr["quat"]) @ LEVER)[:, 2])
    assert cl_down == pytest.approx(-1.5, abs=0.1)                       # nearly level
    shift = np.mean(es0.pos[half, 2]) - np.mean(es.pos[half, 2])
    assert shift == pytest.approx(cl_down, abs=0.3), (shift, cl_down)


def test_open_loop_is_consistent_against_truth():
    """Open loop on a tactical IMU (small biases, SPEC §5.5): the corrected output's error against
    truth is explained by P: mean NEES at the update epochs inside a two-sided band around 15."""
    log = _log(duration=300.0, scen="circle", seed=4)
    cfg = _cfg(log, np.zeros(3))
    res, es = _errors(log, cfg, "open")
    nees = es.nees[es.nees_t > es.t[0] + 30.0]
    assert len(nees) > 200
    assert 15.0 / 3.0 < np.mean(nees) < 15.0 * 2.0
    assert np.mean(nees < metrics.chi2_band(15, 1, 0.99)[1]) > 0.8
    # position and velocity errors against their sigmas
    for e, s in ((es.pos, es.sigma_pos), (es.vel, es.sigma_vel)):
        r = np.sqrt(np.mean((e / s) ** 2, axis=0))
        assert np.all((r > 0.3) & (r < 2.0)), r


def test_reset_jacobian_is_the_derivative_of_the_exact_attitude_reset():
    """The closed-loop reset C <- Exp(phi^) C^ changes the attitude error to phi' = f(phi); its
    Jacobian at phi = phi^ (central differences of the exact rotations, scipy) is what
    _reset_jacobian applies to P (P <- G P G^T, every other state untouched)."""
    from scipy.spatial.transform import Rotation

    from insgps_cli.estimators._ekf_kernel import _reset_jacobian

    exp = lambda v: Rotation.from_rotvec(v).as_matrix()  # noqa: E731
    rng = np.random.default_rng(21)
    C = exp(rng.uniform(-2, 2, 3))
    phi_hat = np.array([0.02, -0.03, 0.05])

    def after(phi):            # SPEC §5.1: C^ = Exp(-phi) C; reset C^+ = Exp(phi^) C^; phi' = -Log(C^+ C^T)
        return -Rotation.from_matrix(exp(phi_hat) @ exp(-phi) @ C @ C.T).as_rotvec()

    G = np.eye(27)
    for j in range(3):
        d = np.zeros(3)
        d[j] = 1e-6
        G[6:9, 6 + j] = (after(phi_hat + d) - after(phi_hat - d)) / 2e-6
    A = rng.standard_normal((27, 27))
    P = A @ A.T
    got = P.copy()
    _reset_jacobian(got, phi_hat[0], phi_hat[1], phi_hat[2], np.zeros((27, 27)))
    # second order in phi^: the exact Jacobian differs from I + [phi^ x]/2 by O(|phi^|^2) ~ 4e-3
    np.testing.assert_allclose(got, G @ P @ G.T, rtol=0, atol=5e-3 * np.abs(P).max())
    assert not np.allclose(got, P, rtol=0, atol=1e-2 * np.abs(P).max())       # and it does something
    sel = np.r_[0:6, 9:27]
    np.testing.assert_array_equal(got[np.ix_(sel, sel)], P[np.ix_(sel, sel)])


def test_reset_rotate_keeps_the_body_frame_attitude_covariance():
    """[filter] attitude_reset = "rotate": with the nominal reset by the kernel's own _feedback
    (C^+ = Exp(phi^) C^-), P's attitude rows and columns are rotated so that the covariance of the
    body-frame attitude error C^T phi and its cross-covariances with every other state are the same
    before and after; G[6:9, 6:9] is scipy's Exp(phi^); every other entry of P untouched."""
    from scipy.spatial.transform import Rotation

    from insgps_cli.estimators._ekf_kernel import _feedback, _reset_rotate

    rng = np.random.default_rng(5)
    q = Rotation.from_euler("xyz", [0.3, -0.2, 2.5]).as_quat()          # xyzw at the scipy edge
    s = np.array([0.6, 0.1, 300.0, 20.0, -3.0, 0.5, q[3], q[0], q[1], q[2]] + [0.0] * 12)
    dx = np.zeros(27)
    dx[6:9] = [0.03, -0.05, 0.09]
    A = rng.standard_normal((27, 27))
    P = A @ A.T
    got = P.copy()
    _reset_rotate(got, dx[6], dx[7], dx[8], np.zeros((27, 27)))
    dcm = lambda s: Rotation.from_quat([s[7], s[8], s[9], s[6]]).as_matrix()  # noqa: E731
    c_before = dcm(s)
    s2 = s.copy()
    _feedback(s2, np.zeros(3), np.zeros(3), dx.copy())
    c_after = dcm(s2)
    np.testing.assert_allclose(c_after, Rotation.from_rotvec(dx[6:9]).as_matrix() @ c_before, atol=1e-12)
    a = slice(6, 9)
    np.testing.assert_allclose(c_after.T @ got[a, a] @ c_after, c_before.T @ P[a, a] @ c_before, atol=1e-10)
    others = np.r_[0:6, 9:27]
    np.testing.assert_allclose(c_after.T @ got[a][:, others], c_before.T @ P[a][:, others], atol=1e-10)
    np.testing.assert_array_equal(got[np.ix_(others, others)], P[np.ix_(others, others)])
    G = np.eye(27)
    G[a, a] = Rotation.from_rotvec(dx[6:9]).as_matrix()
    np.testing.assert_allclose(got, G @ P @ G.T, atol=1e-10)
    assert not np.allclose(got[a, a], P[a, a], atol=1e-2)                   # and it does something
    np.testing.assert_allclose(np.linalg.eigvalsh(got), np.linalg.eigvalsh(P), rtol=1e-10)   # orthogonal G
