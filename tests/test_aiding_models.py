"""Aiding measurement models: each H against central finite differences of the nonlinear
measurement function, with the true state built from the estimate by the error definitions of
SPEC §5.1 (position: estimate minus truth in NED metres; v = v_hat - dv; C_b^n = Exp(phi) C_hat;
b_g = b_hat_g + dbg so the true rate is w_hat - dbg; odometer scale s = s_hat + ds)."""

from __future__ import annotations

import numpy as np
import pytest

from insgps_cli import earth, rotation
from insgps_cli.aiding import nhc, odometer, zupt
from insgps_cli.aiding.base import NavPoint
from insgps_cli.aiding.update import gate_threshold, kalman_update


def _w_in(lat, h, v):
    return earth.earth_rate_ned(lat) + earth.transport_rate_ned(lat, h, v)


def _estimate(rng, n=15):
    lat, lon, h = np.radians(40.0 + rng.uniform(-30, 30)), np.radians(rng.uniform(-180, 180)), rng.uniform(0, 3000)
    v = rng.normal(0, 10, 3)
    cbn = rotation.euler_to_dcm(*np.radians(rng.uniform([-30, -30, -180], [30, 30, 180])))
    w_hat = rng.normal(0, 0.3, 3)        # compensated body rate
    bg = rng.normal(0, 1e-3, 3)
    return dict(lat=lat, lon=lon, h=h, v=v, cbn=cbn, w_hat=w_hat, bg=bg, n=n)


def _nav(e, dx):
    """The state whose error relative to the estimate e is dx (dx = 0: the estimate itself)."""
    rm, rn = earth.radii(e["lat"])
    lat = e["lat"] - dx[0] / (rm + e["h"])
    lon = e["lon"] - dx[1] / ((rn + e["h"]) * np.cos(e["lat"]))
    h = e["h"] + dx[2]
    v = e["v"] - dx[3:6]
    cbn = rotation.rotvec_to_dcm(dx[6:9]) @ e["cbn"]
    bg = e["bg"] + dx[12:15]
    w = e["w_hat"] - dx[12:15]
    return NavPoint(lat=float(lat), lon=float(lon), h=float(h), vel=v, cbn=cbn, w_ib=w, w_in=_w_in(lat, h, v),
                    bias_gyro=bg, n=e["n"])


def _fd(fun, e, eps):
    """H by central differences of z(x_hat) - z(x_hat (-) dx) = H dx."""
    n = e["n"]
    z0 = fun(_nav(e, np.zeros(n)), np.zeros(n))
    H = np.zeros((len(z0), n))
    for i in range(n):
        d = np.zeros(n)
        d[i] = eps[i]
        zp = fun(_nav(e, d), d)
        zm = fun(_nav(e, -d), -d)
        H[:, i] = -(zp - zm) / (2 * eps[i])
    return H


EPS = np.array([1.0] * 3 + [1e-3] * 3 + [1e-6] * 3 + [1e-4] * 3 + [1e-6] * 3 + [1e-5])


def _compare(H, Hfd, scale):
    err = np.abs(H - Hfd)
    assert np.all(err <= 1e-6 * scale + 1e-6 * np.abs(Hfd)), (np.max(err), np.unravel_index(np.argmax(err), err.shape))


@pytest.mark.parametrize("seed", range(8))
def test_nhc_jacobian(seed):
    rng = np.random.default_rng(seed)
    e = _estimate(rng)
    c_bv = rotation.euler_to_dcm(*np.radians(rng.normal(0, 5, 3)))
    lever = rng.normal(0, 1.5, 3)
    sig = np.array([0.1, 0.2])
    z, H, R = nhc.measurement(_nav(e, np.zeros(15)), c_bv, lever, sig)
    Hfd = _fd(lambda nav, d: nhc.measurement(nav, c_bv, lever, sig)[0], e, EPS)
    _compare(H, Hfd, np.abs(Hfd).max())
    assert np.allclose(R, np.diag(sig ** 2))
    # the constraint itself: a vehicle moving along its own x axis gives z = 0
    nav = _nav(e, np.zeros(15))
    u_v = np.array([7.0, 0.0, 0.0])
    v_n = nav.cbn @ c_bv.T @ u_v
    still = NavPoint(nav.lat, nav.lon, nav.h, v_n, nav.cbn, nav.cbn.T @ nav.w_in, nav.w_in, nav.bias_gyro)
    assert np.allclose(nhc.measurement(still, c_bv, lever, sig)[0], 0.0, atol=1e-12)


@pytest.mark.parametrize("seed", range(6))
def test_odometer_jacobian_with_scale_state(seed):
    rng = np.random.default_rng(100 + seed)
    e = _estimate(rng, n=16)
    c_bv = rotation.euler_to_dcm(*np.radians(rng.normal(0, 5, 3)))
    lever = rng.normal(0, 1.5, 3)
    s_hat, y = 0.013, 9.0

    def fun(nav, d):
        return odometer.measurement(nav, y, c_bv, lever, 0.05, scale=s_hat + d[15], scale_index=15)[0]

    z, H, R, u = odometer.measurement(_nav(e, np.zeros(16)), y, c_bv, lever, 0.05, scale=s_hat, scale_index=15)
    Hfd = _fd(fun, e, EPS)
    _compare(H, Hfd, np.abs(Hfd).max())
    assert np.isclose(H[0, 15], -u) and abs(u) > 0.1 and np.isclose(R[0, 0], 0.05 ** 2)


@pytest.mark.parametrize("seed", range(4))
def test_zupt_zaru_jacobians(seed):
    rng = np.random.default_rng(200 + seed)
    e = _estimate(rng)
    z, H, R = zupt.zupt_measurement(_nav(e, np.zeros(15)), 0.02)
    _compare(H, _fd(lambda nav, d: zupt.zupt_measurement(nav, 0.02)[0], e, EPS), 1.0)
    g = rng.normal(0, 1e-3, 3)
    z, H, R = zupt.zaru_measurement(_nav(e, np.zeros(15)), g, 1e-3)
    Hfd = _fd(lambda nav, d: zupt.zaru_measurement(nav, g, 1e-3)[0], e, EPS)
    _compare(H, Hfd, 1.0)
    assert np.abs(H[:, 6:9]).max() > 1e-6     # the Earth-rate term is there (not only the bias)


def test_zaru_at_rest_is_zero_for_the_truth():
    rng = np.random.default_rng(7)
    e = _estimate(rng)
    nav = _nav(e, np.zeros(15))
    gyro = nav.cbn.T @ earth.earth_rate_ned(nav.lat) + nav.bias_gyro   # what a still gyro reads
    assert np.allclose(zupt.zaru_measurement(nav, gyro, 1e-3)[0], 0.0, atol=1e-15)


@pytest.mark.parametrize("jit", [True, False])
def test_kalman_update_matches_the_information_form_and_gates(jit):
    rng = np.random.default_rng(3)
    n = 16
    A = rng.normal(size=(n, n))
    P0 = A @ A.T + n * np.eye(n)
    H = rng.normal(size=(2, n))
    R = np.diag([0.3, 0.5])
    z = rng.normal(size=2)
    P, dx = P0.copy(), np.zeros(n)
    nu, s, nis, ok = kalman_update(P, dx, z, H, R, gate_threshold(0.9999, 2), jit=jit)
    assert ok
    # the posterior from the information form (independent of the Joseph form used)
    Pi = np.linalg.inv(np.linalg.inv(P0) + H.T @ np.linalg.inv(R) @ H)
    assert np.allclose(P, Pi, rtol=1e-9, atol=1e-9)
    assert np.allclose(dx, Pi @ H.T @ np.linalg.inv(R) @ z, rtol=1e-9, atol=1e-12)
    S = H @ P0 @ H.T + R
    assert np.isclose(nis, z @ np.linalg.solve(S, z))
    # outside the gate: nothing changes
    P, dx = P0.copy(), np.zeros(n)
    nu, s, nis, ok = kalman_update(P, dx, 1e3 * z, H, R, gate_threshold(0.9999, 2), jit=jit)
    assert not ok and np.array_equal(P, P0) and not dx.any()


def _imu_nav(e, dx, n_imu, w_raw, x_hat):
    """As _nav with the IMU error states (states 15..n_imu-1, estimators/error_model.py): the true
    gyro errors are the estimated ones plus dx (truth minus estimate), the true rate the raw gyro
    compensated exactly with them, (I + S + M)^-1 (w~ - b)."""
    from insgps_cli.estimators.error_model import compensation

    nav = _nav(e, dx)
    x = x_hat + dx[15:n_imu]
    m = x[6:12] if n_imu >= 27 else None
    w = compensation(x[0:3], m, 0) @ (w_raw - nav.bias_gyro)
    return NavPoint(nav.lat, nav.lon, nav.h, nav.vel, nav.cbn, w, nav.w_in, nav.bias_gyro, e["n"], n_imu, x)


def _fd_imu(fun, e, n_imu, w_raw, x_hat):
    n = e["n"]
    eps = np.concatenate([EPS[:15], [1e-5] * (n_imu - 15), EPS[15:][:n - n_imu]])
    z0 = fun(_imu_nav(e, np.zeros(n), n_imu, w_raw, x_hat))
    H = np.zeros((len(z0), n))
    for i in range(n):
        d = np.zeros(n)
        d[i] = eps[i]
        H[:, i] = -(fun(_imu_nav(e, d, n_imu, w_raw, x_hat)) - fun(_imu_nav(e, -d, n_imu, w_raw, x_hat))) / (2 * eps[i])
    return H


@pytest.mark.parametrize("n_imu", [21, 27])
@pytest.mark.parametrize("seed", range(4))
def test_aiding_jacobians_with_scale_factor_and_misalignment_states(seed, n_imu):
    """NHC, odometer (with its scale state after the IMU ones) and ZARU: the columns of the gyro's
    scale factors and misalignments (through the compensated rate, and for ZARU the raw gyro's
    prediction) against central differences of the measurement at the true sensor errors; the
    accelerometer's columns zero (none of them sees the specific force)."""
    from insgps_cli.estimators.error_model import I_MG, I_SA, MISALIGN_ENTRIES

    rng = np.random.default_rng(300 + seed)
    n = n_imu + 1
    e = _estimate(rng, n=n)
    w_raw = rng.normal(0, 0.3, 3)
    x_hat = np.zeros(n_imu - 15)          # at zero estimates the first-order model is exact to O(dx^2)
    nav = _imu_nav(e, np.zeros(n), n_imu, w_raw, x_hat)
    c_bv = rotation.euler_to_dcm(*np.radians(rng.normal(0, 5, 3)))
    lever = rng.normal(0, 1.5, 3)
    sig = np.array([0.1, 0.2])
    z, H, R = nhc.measurement(nav, c_bv, lever, sig)
    Hfd = _fd_imu(lambda nv: nhc.measurement(nv, c_bv, lever, sig)[0], e, n_imu, w_raw, x_hat)
    _compare(H, Hfd, np.abs(Hfd).max())
    assert np.abs(H[:, 15:18]).max() > 1e-3              # the gyro scale factors are seen through the lever arm
    gyro_mis = [I_MG + k for k, m in enumerate(MISALIGN_ENTRIES) if m[0] == 0]
    acc = list(range(I_SA, I_SA + 3)) + [I_MG + k for k, m in enumerate(MISALIGN_ENTRIES) if m[0] == 1]
    assert not np.any(H[:, [c for c in acc if c < n_imu]])
    if n_imu >= 27:
        assert np.abs(H[:, gyro_mis]).max() > 1e-3
    s_hat, y = 0.013, 9.0
    fun = lambda nv: odometer.measurement(nv, y, c_bv, lever, 0.05, scale=s_hat, scale_index=n_imu)[0]  # noqa: E731
    z, H, R, u = odometer.measurement(nav, y, c_bv, lever, 0.05, scale=s_hat, scale_index=n_imu)
    Hfd = _fd_imu(fun, e, n_imu, w_raw, x_hat)
    Hfd[:, n_imu] = -u                     # (the scale state is the measurement's own parameter: checked above)
    _compare(H, Hfd, np.abs(Hfd).max())
    g = rng.normal(0, 1e-3, 3)
    z, H, R = zupt.zaru_measurement(nav, g, 1e-3)

    def zaru_truth(nv):
        # what a still gyro with the true errors reads: (I + S + M) C_n^b w_ie + b, minus the measured mean
        from insgps_cli.estimators.error_model import compensation

        x = nv.imu_x
        A = np.linalg.inv(compensation(x[0:3], x[6:12] if n_imu >= 27 else None, 0))
        return A @ nv.cbn.T @ earth.earth_rate_ned(nv.lat) + nv.bias_gyro - g

    Hfd = _fd_imu(zaru_truth, e, n_imu, w_raw, x_hat)
    _compare(H, Hfd, 1.0)
    assert np.abs(H[:, 15:18]).max() > 1e-6


def test_zaru_prediction_with_estimated_scale_factors():
    """With non-zero scale factor / misalignment estimates the ZARU predicts the raw gyro of a still IMU
    with those errors: zero innovation for the truth."""
    from insgps_cli.estimators.error_model import compensation

    rng = np.random.default_rng(11)
    e = _estimate(rng, n=27)
    nav0 = _nav(e, np.zeros(27))
    x = rng.normal(0, 3e-3, 12)
    nav = NavPoint(nav0.lat, nav0.lon, nav0.h, nav0.vel, nav0.cbn, nav0.w_ib, nav0.w_in, nav0.bias_gyro, 27, 27, x)
    A = np.linalg.inv(compensation(x[0:3], x[6:12], 0))
    gyro = A @ nav.cbn.T @ earth.earth_rate_ned(nav.lat) + nav.bias_gyro
    assert np.allclose(zupt.zaru_measurement(nav, gyro, 1e-3)[0], 0.0, atol=1e-18)
    assert not np.allclose(zupt.zaru_measurement(nav0, gyro, 1e-3)[0], 0.0, atol=1e-12)


def _constrained(pc, f, w, cbn, lat, h, v):
    from insgps_cli.aiding._nhc_kernel import constrained_specific_force

    return np.array(constrained_specific_force(np.ascontiguousarray(pc.reshape(9)), *map(float, f), *map(float, w),
                                               tuple(map(float, cbn.reshape(9))), float(lat), float(h),
                                               *map(float, v)))


@pytest.mark.parametrize("mount_deg", [(0.0, 0.0, 0.0), (3.0, -4.0, 20.0)])
def test_constrained_specific_force_against_the_generator_truth(mount_deg):
    """f_c = f - Pc d(C_n^b v^n)/dt (aiding/_nhc_kernel.py) with the body-frame velocity's rate by
    central differences of the generator's truth (the car with its [vehicle] motion off the path) and
    f, w the truth's ideal IMU rates: the kernel's mechanisation identity (Coriolis, transport rate,
    gravity, w_nb x v_b) is the truth's. Without the motion the path holds the NHC exactly, so f_c is the
    measured specific force: the constrained motion is the path's."""
    from insgps_cli.sim import trajectory as tr

    c_bv = rotation.euler_to_dcm(*np.radians(mount_deg))
    pc = c_bv.T @ np.diag([0.0, 1.0, 1.0]) @ c_bv
    traj = tr.scenario("car", duration=120.0)
    wander = tr.Wander.draw(0.02, 0.01, 5.0, 16, 0.5, np.random.default_rng(5))
    h = 1e-4
    t = np.linspace(5.0, 115.0, 57)
    # off the path's segment joints, where the acceleration steps (no central difference there)
    t = t[np.min(np.abs(t[:, None] - tr.TrajectoryModel(traj).kin.breakpoints[None, :]), axis=1) > 10 * h]
    assert len(t) > 40
    for wd in (wander, None):
        m = tr.TrajectoryModel(traj, wd)
        s = m.state(t)
        f, w = m.imu_rates(t)

        def vb(tt):
            st = m.state(tt)
            return np.einsum("nji,nj->ni", rotation.quat_to_dcm(st["quat"]), st["vel"])

        vdot = (vb(t + h) - vb(t - h)) / (2 * h)
        cbn = rotation.quat_to_dcm(s["quat"])
        got = np.array([_constrained(pc, f[i], w[i], cbn[i], s["lat"][i], s["h"][i], s["vel"][i])
                        for i in range(len(t))])
        want = f - vdot @ pc.T
        np.testing.assert_allclose(got, want, atol=2e-6)
        if wd is not None:
            # the motion's acceleration is what f_c leaves out (0.1-1 m/s^2 here), the forward axis kept
            assert np.abs(got - f).max() > 0.05
            if not any(mount_deg):
                np.testing.assert_array_equal(got[:, 0], f[:, 0])
        elif not any(mount_deg):     # (the generator's IMU axes are the vehicle's)
            np.testing.assert_allclose(got, f, atol=2e-6)


def test_nhc_projector_only_with_the_nhc_and_accelerometer_states():
    """run_chunk's nhc_pc: C_v^b diag(0, 1, 1) C_b^v with the NHC on and states 21 / 27 (closed, open
    loop); zeros (F as without the NHC) for 15 states, without the NHC, without GNSS (mode none) and with
    [aiding] nhc_specific_force = "measured"."""
    import dataclasses

    from insgps_cli import config as C
    from insgps_cli.errors import ConfigError
    from insgps_cli.estimators.ekf import nhc_projector

    def cfg(states, sources, force="constrained", mounting=(0.0, 0.0, 0.0)):
        doc, _ = C.resolve(None, {"filter": {"states": states},
                                  "aiding": {"sources": sources, "nhc_specific_force": force,
                                             "mounting": list(mounting)}})
        return C.to_si(doc)

    c_bv = rotation.euler_to_dcm(*np.radians([2.0, -3.0, 90.0]))
    want = (c_bv.T @ np.diag([0.0, 1.0, 1.0]) @ c_bv).reshape(9)
    for states in (21, 27):
        for mode in ("closed", "open"):
            got = nhc_projector(cfg(states, "nhc,odometer", mounting=(2.0, -3.0, 90.0)), states, mode)
            np.testing.assert_allclose(got, want, atol=1e-15)
        assert not nhc_projector(cfg(states, "nhc"), states, "none").any()
        assert not nhc_projector(cfg(states, "zupt,odometer"), states, "closed").any()
        assert not nhc_projector(cfg(states, "nhc", "measured"), states, "closed").any()
    assert not nhc_projector(cfg(15, "nhc"), 15, "closed").any()
    c = cfg(27, "nhc")
    assert not nhc_projector(dataclasses.replace(c, aiding=None), 27, "closed").any()
    with pytest.raises(ConfigError, match="nhc_specific_force"):
        C.resolve(None, {"aiding": {"nhc_specific_force": "smoothed"}})
