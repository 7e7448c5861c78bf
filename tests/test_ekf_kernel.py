"""The EKF's covariance and update kernels, generic in the number of error states n (15 core states,
then extra ones): checked against dense numpy references (Phi P Phi^T + Q, the Kalman update), and an
extra state that nothing couples to leaves the 15-state numbers unchanged, bit for bit."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from insgps_cli import config
from insgps_cli.estimators import _ekf_kernel as kn
from insgps_cli.estimators import error_model as em
from insgps_cli.estimators.ekf import run_filter
from insgps_cli.estimators.init import initial_state
from insgps_cli.rotation import quat_to_dcm
from insgps_cli.sim import gnss, sensors
from insgps_cli.sim.generate import generate, physical_tuning
from insgps_cli.sim.trajectory import scenario


def _spd(rng, n, scale=1.0):
    a = rng.normal(size=(n, n))
    return scale * (a @ a.T + n * np.eye(n))


def _random_core_f(rng):
    """F of error_model at a random state (random attitude, velocity, specific force, bias time constants)."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return em.system_matrix(rng.uniform(-1.2, 1.2), rng.uniform(-100, 3000), *rng.normal(0, 30, 3),
                            quat_to_dcm(q), rng.normal(0, 5, 3), rng.uniform(10, 1e4, 3), rng.uniform(10, 1e4, 3))


def _extended(rng, n):
    """An n-state F (core block of error_model, extra states coupled into the velocity and attitude rows
    and first-order Markov themselves), its pattern rows, and a noise Sg with the extras' random walks."""
    F = np.zeros((n, n))
    F[:15, :15] = _random_core_f(rng)
    rows = [list(r) for r in kn.F_ROWS] + [[] for _ in range(n - 15)]
    for e in range(15, n):
        for r in (3 + e % 3, 6 + e % 3):
            F[r, e] = rng.normal()
            rows[r].append(e)
        F[e, e] = -1.0 / rng.uniform(100, 1000)
        rows[e].append(e)
    Sg = np.zeros((n, n))
    Sg[:15, :15] = em.noise_gqg(quat_to_dcm(np.array([1.0, 0, 0, 0])), *(rng.uniform(1e-8, 1e-4, 3) for _ in range(4)))
    for e in range(15, n):
        Sg[e, e] = rng.uniform(1e-10, 1e-8)
    return F, rows, Sg


def test_pattern_covers_every_entry_of_f():
    rng = np.random.default_rng(1)
    mask = np.zeros((15, 15), dtype=bool)
    for i, r in enumerate(kn.F_ROWS):
        mask[i, list(r)] = True
    seen = np.zeros((15, 15), dtype=bool)
    for _ in range(50):
        F = _random_core_f(rng)
        assert not np.any(F[~mask]), np.argwhere(F != 0)[~mask[F != 0]]
        seen |= F != 0
    assert np.array_equal(seen, mask)            # and the pattern holds nothing F never has
    fptr, fcol = kn.csr_pattern(mask)
    assert np.array_equal(fptr, kn.F_PTR) and np.array_equal(fcol, kn.F_COL)


@pytest.mark.parametrize("n", [15, 16, 21, 27])
@pytest.mark.parametrize("trap", [True, False])
def test_propagate_is_phi_p_phi_t_plus_q(n, trap):
    rng = np.random.default_rng(n)
    F, rows, Sg = _extended(rng, n)
    fptr, fcol = kn.csr_pattern(rows)
    P0 = _spd(rng, n, 1e-2)
    dt = 0.01
    Phi = np.eye(n) + F * dt
    ref = Phi @ (P0 + Sg / 2) @ Phi.T + Sg / 2 if trap else Phi @ P0 @ Phi.T + Sg
    P = P0.copy()
    kn.propagate(P, F, dt, Sg, trap, fptr, fcol, kn.cov_work(n))
    np.testing.assert_allclose(P, ref, rtol=1e-12, atol=1e-14 * np.abs(ref).max())
    assert np.array_equal(P, P.T)
    # the accumulated transition and the dense form (the coarse covariance step)
    Phi_acc = np.eye(n) + F * dt
    kn.accumulate_phi(Phi_acc, F, 2 * dt, np.zeros((n, n)), fptr, fcol)
    np.testing.assert_allclose(Phi_acc, (np.eye(n) + 2 * dt * F) @ Phi, rtol=1e-13, atol=1e-15)
    P = P0.copy()
    kn.propagate_dense(P, Phi_acc, Sg, trap, kn.cov_work(n))
    ref = Phi_acc @ (P0 + Sg / 2) @ Phi_acc.T + Sg / 2 if trap else Phi_acc @ P0 @ Phi_acc.T + Sg
    np.testing.assert_allclose(P, ref, rtol=1e-12, atol=1e-14 * np.abs(ref).max())
    x = rng.normal(size=n)
    want = Phi @ x
    kn.phi_vec(x, F, dt, fptr, fcol, np.zeros(n))
    np.testing.assert_allclose(x, want, rtol=1e-13, atol=1e-15)


def test_csr_pattern_rejects_a_column_outside():
    with pytest.raises(ValueError):
        kn.csr_pattern([(0, 1), (2,)])


def _update_args(n, P, dx, rng):
    """_gps_update's arguments for one fix 2 m / 0.1 m/s off the state, no lever arm."""
    s = np.concatenate([[0.7, 0.1, 50.0, 10.0, -2.0, 0.1, 1.0, 0.0, 0.0, 0.0], np.zeros(n - 15)])
    gate = np.array([np.inf] * 7 + [0.0, 0.0])
    m = 1
    return dict(
        j=0, tk=1.0, dt=0.01, cth0=0.0, cth1=0.0, cth2=0.0, s=s, ba=np.zeros(3), bg=np.zeros(3), P=P, dx=dx,
        feedback=False, g_lat=0.7 + 2.0 / 6.4e6, g_lon=0.1, g_h=49.0, g_vel=np.array([10.1, -2.0, 0.0]),
        dt_align=0.0, g_pcov=np.zeros((3, 3)), g_vcov=np.zeros((3, 3)), use_pcov=False, use_vcov=False,
        r_default=np.array([1.0, 1.0, 4.0, 0.01, 0.01, 0.04]), gate=gate, lever=np.zeros(3),
        inn_nu=np.full((m, 6), np.nan), inn_s=np.full((m, 6), np.nan), inn_nis=np.full(m, np.nan),
        inn_dof=np.zeros(m, dtype=np.int64), inn_ok=np.zeros(m, dtype=bool), p_upd=np.zeros((m, n, n)),
        p_upd_t=np.zeros(m), store=False, r_pm=np.zeros((1, n, n)), r_dx=np.zeros((1, n)), g_t=np.array([1.0]),
        inn_re=np.zeros(m, dtype=np.int64), H=np.zeros((6, n)), Hc=np.zeros((6, n)), W=np.zeros((n, 6)),
        K=np.zeros((n, 6)), M=np.zeros((n, n)), N=np.zeros((n, n)), X=np.zeros((n, n)), m6=np.zeros((4, 6, 6)), v6=np.zeros((4, 6)),
        idx=np.zeros(6, dtype=np.int64), kg=np.eye(3).reshape(9), ka=np.eye(3).reshape(9), n_imu=15,
        reset_jac=False, i_p=-1)


@pytest.mark.parametrize("n", [16, 21])
def test_gps_update_with_extra_states_is_the_kalman_update(n):
    rng = np.random.default_rng(7)
    P0 = _spd(rng, n, 1e-1)
    dx0 = rng.normal(0, 0.1, n)
    a = _update_args(n, P0.copy(), dx0.copy(), rng)
    assert kn._gps_update(*a.values())
    z, H15 = em.gps_innovation(a["s"][:10], np.zeros(3), np.zeros(3), a["g_lat"], a["g_lon"], a["g_h"], a["g_vel"])
    H = np.zeros((6, n))
    H[:, :15] = H15
    R = np.diag(a["r_default"])
    S = H @ P0 @ H.T + R
    K = P0 @ H.T @ np.linalg.inv(S)
    nu = z - H @ dx0
    IKH = np.eye(n) - K @ H
    np.testing.assert_allclose(a["dx"], dx0 + K @ nu, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(a["P"], IKH @ P0 @ IKH.T + K @ R @ K.T, rtol=1e-9, atol=1e-12)
    assert a["inn_nis"][0] == pytest.approx(nu @ np.linalg.solve(S, nu), rel=1e-10)


def test_uncoupled_extra_state_leaves_the_core_unchanged():
    rng = np.random.default_rng(3)
    P15 = _spd(rng, 15, 1e-2)
    P16 = np.zeros((16, 16))
    P16[:15, :15] = P15
    P16[15, 15] = 0.25
    a15 = _update_args(15, P15.copy(), np.zeros(15), rng)
    a16 = _update_args(16, P16.copy(), np.zeros(16), rng)
    kn._gps_update(*a15.values())
    kn._gps_update(*a16.values())
    assert np.array_equal(a16["P"][:15, :15], a15["P"]) and np.array_equal(a16["dx"][:15], a15["dx"])
    assert a16["P"][15, 15] == 0.25 and not np.any(a16["P"][15, :15]) and a16["dx"][15] == 0.0


def test_feedback_adds_the_extra_states():
    s = np.array([0.7, 0.1, 50.0, 1.0, 2.0, 3.0, 1.0, 0.0, 0.0, 0.0, 0.01, -0.02])
    dx = np.zeros(17)
    dx[15], dx[16] = 0.001, 0.002
    kn._feedback(s, np.zeros(3), np.zeros(3), dx)
    assert s[10] == pytest.approx(0.011) and s[11] == pytest.approx(-0.018) and not dx.any()


@pytest.fixture(scope="module")
def short_log():
    spec = sensors.get_preset("tactical")
    log = generate(scenario("circle", duration=20.0), imu_rate=100, imu_spec=spec, preset_name="tactical",
                   gps_spec=gnss.get_gps_preset("realistic"), gps_preset="", mag_spec=None, seed=2)
    cfg = config.to_si(config.resolve(None, {}, None, physical_tuning(log.meta, log.imu))[0])
    return log, cfg, initial_state(log, cfg, None)


@pytest.mark.parametrize("mode", ["closed", "open"])
@pytest.mark.parametrize("jit", [True, False])
def test_run_filter_with_an_uncoupled_extra_state(short_log, mode, jit):
    """The whole filter loop with 16 states, the 16th a random constant nothing observes: the 15 core
    states' numbers are those of the 15-state run, bit for bit; the 16th sigma stays what it was."""
    log, cfg, init = short_log
    r15 = run_filter(log, cfg, init, mode, "x", jit=jit)
    init16 = dataclasses.replace(init, sigma=np.concatenate([init.sigma, [0.5]]))
    r16 = run_filter(log, cfg, init16, mode, "x", jit=jit)
    for f in ("lat", "lon", "h", "vel", "quat", "bias_accel", "bias_gyro", "cov_att"):
        assert np.array_equal(getattr(r16, f), getattr(r15, f)), f
    assert np.array_equal(r16.sigma[:, :15], r15.sigma)
    assert np.all(r16.sigma[:, 15] == 0.5)
    assert np.array_equal(r16.p_update[:, :15, :15], r15.p_update)
