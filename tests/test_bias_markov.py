"""The Gauss-Markov bias states ([filter] bias_model = "markov", error_model.fill_bias_markov) against
independent references: the bias rows of F by central differences of the bias model's mean dynamics
(the generator's b = turn-on + GM, sim/sensors.py) with the estimate propagated by the kernel itself,
the covariance the kernel propagates against the exact discretisation of the continuous model
(van Loan's matrix exponential, scipy.linalg.expm) and the Gauss-Markov part's stationary variance;
then the plumbing: P0, the configuration and physical preset, the streamed run bit for bit, refusals."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.linalg import expm

from insgps_cli import config
from insgps_cli.chunks import concat, iter_chunks, log_info
from insgps_cli.errors import ConfigError, UsageError
from insgps_cli.estimators import error_model
from insgps_cli.estimators.base import InitialState, Result
from insgps_cli.estimators.ekf import FilterRun, run_filter
from insgps_cli.estimators.init import initial_state
from insgps_cli.log import Imu, Log
from insgps_cli.sim import gnss, sensors
from insgps_cli.sim.generate import generate, physical_tuning
from insgps_cli.sim.trajectory import scenario

MG, DEG_H = config.MG, config.DEG_H
# a model whose random walk matters beside the turn-on sigma over the test's 300 s (so that a wrong
# cross term of Q shows): turn-on 1 mg / 50 deg/h, instability 0.5 mg / 20 deg/h, tau 100 / 60 s,
# random walks 60 m/s/h/sqrt(h) / 30 deg/h/sqrt(h)
IMU = {"accel_turn_on_bias": 1.0, "accel_bias_instability": 0.5, "accel_bias_tau": 100.0, "accel_bias_rw": 60.0,
       "gyro_turn_on_bias": 50.0, "gyro_bias_instability": 20.0, "gyro_bias_tau": 60.0, "gyro_bias_rw": 30.0}


def _cfg(imu=IMU, **filt):
    doc, _ = config.resolve(None, {"imu": dict(imu), "filter": {"bias_model": "markov", **filt}})
    return config.to_si(doc)


def _static_log(seconds, rate=100.0):
    n = int(round(seconds * rate)) + 1
    t = np.arange(n) / rate
    imu = Imu(t=t, gyro=np.zeros((n, 3)), accel=np.tile([0.0, 0.0, -9.80665], (n, 1)))
    return Log(imu=imu, gps=None)


def _init(cfg):
    return InitialState(t=0.0, lat=0.7, lon=0.1, h=10.0, vel=np.zeros(3), quat=np.array([1.0, 0.0, 0.0, 0.0]),
                        bias_accel=np.zeros(3), bias_gyro=np.zeros(3), sigma=cfg.sigma0, method="test")


def _run_static(cfg, seconds, ba=None, ca=None, bg=None, cg=None):
    """FilterRun (no fixes: mode none) over a static log from the given nominal total biases and turn-on
    estimates; the run after its last chunk (its state arrays: s, ba, bg, P)."""
    lg = _static_log(seconds)
    run = FilterRun(log_info(lg), cfg, _init(cfg), "none", "x")
    ic = run.i_c
    assert ic == 15 + (cfg.states - 15)
    for arr, val in ((run.ba, ba), (run.bg, bg)):
        if val is not None:
            arr[:] = val
    for off, val in ((0, ca), (3, cg)):
        if val is not None:
            run.s[10 + ic - 15 + off:13 + ic - 15 + off] = val
    for c, _ in iter_chunks(lg, 4096):
        run.feed(c)
    return run


def test_f_bias_rows_are_finite_differences_of_the_bias_model():
    """F's bias rows (accelerometer and gyro totals, the turn-on states) against central differences of
    the error rate d(b - b^)/dt, d(c - c^)/dt: the truth's mean from the generator's model (b = c + GM
    with E[GM(t + dt)] = exp(-dt/tau) GM(t), c constant), the estimate's from the kernel's own step; and
    the navigation rows see the turn-on states only through the total (their columns are zero)."""
    cfg = _cfg()
    dt = 0.01
    tau = np.concatenate([cfg.tau_accel, cfg.tau_gyro])
    b0 = np.array([3e-3, -2e-3, 1e-3, 2e-4, -1e-4, 3e-4])        # truth: totals (accel, gyro)
    c0 = np.array([1e-3, 1e-3, -1e-3, 1e-4, 1e-4, -1e-4])        # truth: turn-on parts

    def error_rate(d):            # d = (db (6,), dc (6,)), truth minus estimate
        bh, ch = b0 - d[:6], c0 - d[6:]
        run = _run_static(cfg, dt, ba=bh[:3], bg=bh[3:], ca=ch[:3], cg=ch[3:])
        bh1 = np.concatenate([run.ba, run.bg])
        ic = run.i_c - 15
        ch1 = run.s[10 + ic:16 + ic]
        b1 = c0 + (b0 - c0) * np.exp(-dt / tau)
        return np.concatenate([((b1 - bh1) - (b0 - bh)) / dt, ((c0 - ch1) - (c0 - ch)) / dt])

    Fn = np.zeros((12, 12))
    for j in range(12):
        e = np.zeros(12)
        e[j] = 1e-4
        Fn[:, j] = (error_rate(e) - error_rate(-e)) / 2e-4
    cbn = np.eye(3)
    Fk = error_model.system_matrix(0.7, 10.0, 0.0, 0.0, 0.0, cbn, [0.0, 0.0, -9.8], cfg.tau_accel, cfg.tau_gyro,
                                   markov=True)
    assert Fk.shape == (21, 21)
    rows = list(range(9, 15)) + list(range(15, 21))
    np.testing.assert_allclose(Fk[np.ix_(rows, rows)], Fn, rtol=1e-4, atol=1e-9)
    assert np.abs(Fn[:6, 6:]).max() > 5e-3             # the coupling is there (1/tau)
    F15 = error_model.system_matrix(0.7, 10.0, 0.0, 0.0, 0.0, cbn, [0.0, 0.0, -9.8], cfg.tau_accel, cfg.tau_gyro)
    np.testing.assert_array_equal(Fk[:15, :15], F15)
    assert not Fk[:9, 15:].any() and not Fk[15:].any()
    # every non-zero is in the declared pattern (the covariance kernels touch only those)
    mask = np.zeros((21, 21), dtype=bool)
    for i, row in enumerate(error_model.f_pattern(15, markov=True)):
        mask[i, list(row)] = True
    assert not (Fk != 0)[~mask].any()


def _van_loan(F, Qc, T):
    """(Phi, Qd) of x' = F x + w, E[w w^T] = Qc delta: Phi = expm(F T), Qd = int_0^T e^{Fs} Qc e^{F^T s} ds."""
    n = F.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n], M[:n, n:], M[n:, n:] = -F, Qc, F.T
    E = expm(M * T)
    Phi = E[n:, n:].T
    return Phi, Phi @ E[:n, n:]


def _pair_model(cfg, cross=True):
    """The 12 bias states (totals 9-14, turn-on parts 15-20) as a continuous linear model: F, Qc, P0."""
    a = -1.0 / np.concatenate([cfg.tau_accel, cfg.tau_gyro])
    q_tot = np.concatenate([cfg.q_bias_accel, cfg.q_bias_gyro])
    q_rw = cfg.q_bias_rw
    F = np.zeros((12, 12))
    F[:6, :6] = np.diag(a)
    F[:6, 6:] = -np.diag(a)
    Qc = np.zeros((12, 12))
    Qc[:6, :6] = np.diag(q_tot)
    Qc[6:, 6:] = np.diag(q_rw)
    if cross:
        Qc[:6, 6:] = Qc[6:, :6] = np.diag(q_rw)
    to = cfg.sigma_turn_on
    P0 = np.zeros((12, 12))
    P0[:6, :6] = np.diag(cfg.sigma0[9:15] ** 2)
    P0[6:, 6:] = P0[:6, 6:] = P0[6:, :6] = np.diag(to ** 2)
    return F, Qc, P0


@pytest.mark.parametrize("disc", ["trapezoid", "first"])
def test_propagated_covariance_is_the_exact_discretisation(disc):
    """300 s of the kernel's propagation (every 10 ms sample, no fixes) against van Loan's exact
    discretisation of the continuous bias model over the whole interval; and the Gauss-Markov part
    b - c keeps its stationary variance sigma^2 (the generator's exact recursion, sim/sensors.py),
    while the turn-on part's grows by its random walk only."""
    cfg = dataclasses.replace(_cfg(), q_discretization=disc)
    T = 300.0
    run = _run_static(cfg, T)
    idx = list(range(9, 15)) + list(range(15, 21))
    Pk = run.P[np.ix_(idx, idx)]
    F, Qc, P0 = _pair_model(cfg)
    P0k = run_p0(cfg)[np.ix_(idx, idx)]
    np.testing.assert_allclose(P0k, P0, rtol=1e-15)
    assert P0k[0, 6] > 0
    Phi, Qd = _van_loan(F, Qc, T)
    Pe = Phi @ P0 @ Phi.T + Qd
    scale = np.sqrt(np.outer(np.diag(Pe), np.diag(Pe)))      # each entry against sqrt(P_ii P_jj)
    rel = np.abs(Pk - Pe) / scale
    assert rel.max() < 2e-5, rel.max()
    bi = np.array([IMU["accel_bias_instability"] * MG] * 3 + [IMU["gyro_bias_instability"] * DEG_H] * 3)
    var_gm = np.diag(Pk[:6, :6]) - 2 * np.diag(Pk[:6, 6:]) + np.diag(Pk[6:, 6:])
    # (the per-sample transition I + F dt holds a stationary variance off by dt / (2 tau): 8e-5 at 60 s)
    np.testing.assert_allclose(var_gm, bi ** 2, rtol=1.5e-4)
    np.testing.assert_allclose(np.diag(Pk[6:, 6:]), cfg.sigma_turn_on ** 2 + cfg.q_bias_rw * T, rtol=2e-5)
    # the check is sharp enough to see a Q without the random walk's cross term
    _, Qw = _van_loan(*_pair_model(cfg, cross=False)[:2], T)
    Pw = Phi @ P0 @ Phi.T + Qw
    assert (np.abs(Pk - Pw) / scale).max() > 100 * rel.max()


def run_p0(cfg):
    return FilterRun(log_info(_static_log(0.02)), cfg, _init(cfg), "none", "x").P


def _log(preset="consumer", seed=4, duration=60.0, rate=50.0, scen="circle"):
    return generate(scenario(scen, duration=duration), imu_rate=rate, imu_spec=sensors.get_preset(preset),
                    preset_name=preset, gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic",
                    mag_spec=None, seed=seed)


def _phys_cfg(lg, states=15, **filt):
    doc, _ = config.resolve(None, {"filter": {"states": states, **filt}}, None,
                            lambda st, **kw: physical_tuning(lg.meta, lg.imu, states=st, **kw))
    return config.to_si(doc), doc


@pytest.fixture(scope="module")
def lg():
    return _log()


def test_nominal_bias_decays_to_the_turn_on_estimate_between_fixes(lg):
    """Closed loop: between two fixes the output total bias follows b^ = c^ + (b^0 - c^) exp(-t/tau)
    (three equally spaced epochs: the ratio of the differences is exp(-dt/tau)); tau = 2 s to see it."""
    cfg, _ = _phys_cfg(lg, bias_model="markov")
    cfg = dataclasses.replace(cfg, tau_gyro=np.full(3, 2.0), tau_accel=np.full(3, 3.0))
    res = run_filter(lg, cfg, initial_state(lg, cfg, "truth"), "closed", "x")
    t = res.t
    fix = res.innovations.t[res.innovations.accepted]
    a = int(np.searchsorted(t, fix[10] + 0.05))
    k = [a, a + 10, a + 20]
    assert t[k[-1]] < fix[11] - 1e-6
    for b, tau in ((res.bias_gyro, 2.0), (res.bias_accel, 3.0)):
        d1, d2 = b[k[1]] - b[k[0]], b[k[2]] - b[k[1]]
        assert np.all(np.abs(d1) > 0)
        np.testing.assert_allclose(d2 / d1, math.exp(-(t[k[1]] - t[k[0]]) / tau), rtol=1e-6)


def test_streamed_run_is_run_filter_bit_for_bit(lg):
    cfg, _ = _phys_cfg(lg, states=21, bias_model="markov")
    init = initial_state(lg, cfg, None)
    for mode in ("closed", "open"):
        ref = run_filter(lg, cfg, init, mode, "x")
        assert ref.sigma.shape[1] == 21 and ref.p_update.shape[1:] == (27, 27)
        assert ref.meta["bias_model"] == "markov"
        run = FilterRun(log_info(lg), cfg, init, mode, "x")
        r = concat([run.feed(c) for c, _ in iter_chunks(lg.with_(truth=None), 777)], Result)
        for f in ("lat", "vel", "quat", "bias_accel", "bias_gyro", "sigma", "p_update"):
            assert np.array_equal(getattr(ref, f), getattr(r, f)), (mode, f)


def test_physical_preset_keeps_the_instability_for_the_markov_states(lg):
    spec = lg.meta["imu_error_spec"]
    single = physical_tuning(lg.meta, lg.imu)
    assert physical_tuning(lg.meta, lg.imu, bias_model="single") == single
    assert single["imu"]["gyro_bias_instability"] == 0.0 and math.isinf(single["imu"]["gyro_bias_tau"])
    cfg, doc = _phys_cfg(lg, bias_model="markov")
    assert doc["filter"]["bias_model"] == "markov" and cfg.bias_model == "markov"
    assert np.allclose(doc["imu"]["gyro_bias_instability"], spec["gyro_bias_instability"])
    assert np.allclose(doc["imu"]["accel_bias_tau"], spec["accel_bias_tau"])
    # the totals' PSD is the instability's 2 sigma^2 / tau (the consumer preset has no random walk)
    np.testing.assert_allclose(cfg.q_bias_gyro, 2 * (spec["gyro_bias_instability"] * DEG_H) ** 2
                               / spec["gyro_bias_tau"])
    assert not cfg.q_bias_rw.any()
    np.testing.assert_allclose(np.hypot(cfg.sigma_turn_on[3:], spec["gyro_bias_instability"] * DEG_H),
                               cfg.sigma0[12:15])
    ideal = _log(preset="ideal", duration=10.0)
    with pytest.raises(UsageError, match="bias_model"):
        physical_tuning(ideal.meta, ideal.imu, bias_model="markov")
    with pytest.raises(UsageError, match="single-state bias model only"):
        config.resolve(None, {"filter": {"bias_model": "markov"}}, None,
                       lambda st: physical_tuning(lg.meta, lg.imu, states=st))


def test_key_is_validated():
    with pytest.raises(ConfigError, match="filter.bias_model"):
        config.resolve(None, {"filter": {"bias_model": "gm"}})
    with pytest.raises(ConfigError, match="imu.gyro_bias_tau"):
        _cfg({**IMU, "gyro_bias_tau": math.inf})
    with pytest.raises(ConfigError, match="imu.accel_bias_instability"):
        _cfg({**IMU, "accel_bias_instability": 0.0})
    with pytest.raises(ConfigError, match="imu.gyro_bias_psd"):
        _cfg({**IMU, "gyro_bias_psd": 1e-12})
    doc, _ = config.resolve(None, {"filter": {"bias_model": "markov"}})
    assert 'bias_model = "markov"' in config.to_toml(doc)
    assert config.to_si(config.resolve(None, {})[0]).bias_model == "single"


def test_smoother_with_aiding_refuses_the_markov_states(lg):
    """The filter with aiding takes them (tests/test_aiding_markov.py); the smoother with aiding not yet."""
    cfg, _ = _phys_cfg(lg, bias_model="markov")
    init = initial_state(lg, cfg, None)
    acfg = dataclasses.replace(cfg.aiding, sources=("nhc",))
    res = run_filter(lg, dataclasses.replace(cfg, aiding=acfg), init, "closed", "x")
    assert res.meta["bias_model"] == "markov" and res.meta["aiding"]["sources"] == ["nhc"]
    from insgps_cli.estimators.rts import RtsRun, run_rts

    with pytest.raises(UsageError, match="aiding"):
        run_rts(lg, dataclasses.replace(cfg, aiding=acfg), init, "ekf-rts")
    with pytest.raises(UsageError, match="aiding"):
        RtsRun(log_info(lg), dataclasses.replace(cfg, aiding=acfg), init, "ekf-rts",
               aiding_input=(lg.gps, None))


# --- the RTS smoother (ekf-rts) with the Gauss-Markov states -------------------------------------
def _markov_linear_model(n, dt, rng, cfg):
    """F_k and G Qc G^T dt of the 21-state model (error_model.system_matrix / noise_gqg with markov, at
    a manoeuvring state) with the test's bias model (tau 100 / 60 s, random walks on both parts)."""
    from insgps_cli.rotation import euler_to_dcm

    F_all, Sg_all = np.zeros((n, 21, 21)), np.zeros((n, 21, 21))
    for k in range(1, n):
        yaw = 0.3 * k * dt
        c = euler_to_dcm(0.1 * math.sin(k * dt), 0.05, yaw)
        vel = np.array([50.0 * math.cos(yaw), 50.0 * math.sin(yaw), 0.5])
        f_n = np.array([-3.0 * math.sin(yaw), 3.0 * math.cos(yaw), -9.8]) + rng.normal(0, 0.5, 3)
        F_all[k] = error_model.system_matrix(0.6, 500.0, *vel, c, f_n, cfg.tau_accel, cfg.tau_gyro, markov=True)
        Sg_all[k] = error_model.noise_gqg(c, np.full(3, 1e-2), np.full(3, 1e-7), cfg.q_bias_accel * 1e3,
                                          cfg.q_bias_gyro * 1e3, q_rw=cfg.q_bias_rw * 1e3) * dt
    return F_all, Sg_all


def test_smoother_backward_pass_with_the_markov_states_is_the_dense_rts():
    """The backward pass over the 21-state model (the turn-on states' columns in the total bias rows,
    F's pattern f_csr(21, 15, markov)) against the textbook two-pass RTS smoother in dense numpy
    (x^s_k = x_k + C_k (x^s_k+1 - x^-_k+1), P^s_k = P_k + C_k (P^s_k+1 - P^-_k+1) C_k^T,
    C_k = P_k Phi^T (P^-_k+1)^-1) of the closed-loop filter on the same linear model; with the pattern
    of the single model the coupling is dropped and the answer differs."""
    from insgps_cli.estimators import _ekf_kernel as ek
    from insgps_cli.estimators import _rts_kernel as kn

    cfg = _cfg()
    rng = np.random.default_rng(5)
    n, dt, L, ns = 60, 0.2, 8, 21
    t = np.arange(n) * dt
    F_all, Sg_all = _markov_linear_model(n, dt, rng, cfg)
    H = np.zeros((6, ns))
    H[:, :6] = np.eye(6)
    R = np.diag([0.5, 0.6, 0.8, 0.05, 0.05, 0.08]) ** 2
    fix_k = [k for k in range(3, n, 3) if not 20 <= k <= 40] + [8]        # an outage 20..40, one on a block edge
    fix_k = sorted(set(fix_k))
    P0 = np.diag(np.r_[np.full(3, 2.0), np.full(3, 0.3), np.full(3, 0.01), cfg.sigma0[9:15] * 30,
                       cfg.sigma_turn_on * 30]) ** 2
    for i in range(6):
        P0[9 + i, 15 + i] = P0[15 + i, 9 + i] = P0[15 + i, 15 + i]
    y = {k: rng.normal(0, 3.0, 6) for k in fix_k}

    def prop(P, k):
        phi = np.eye(ns) + F_all[k] * dt
        Sg = Sg_all[k]
        return phi @ (P + 0.5 * Sg) @ phi.T + 0.5 * Sg, phi

    # forward: the closed-loop filter (nominal error x_nom - x fed back at each fix, reset none)
    nom, x = np.zeros((n, ns)), np.zeros(ns)
    P = P0.copy()
    ck = np.zeros((n // L + 1, ns, ns))
    ck[0] = P
    P_post, P_prior, phis = [P0.copy()], [None], [None]
    r_pm, r_dx, p_upd, ev_k = [], [], [], []
    for k in range(1, n):
        P, phi = prop(P, k)
        x = phi @ x
        phis.append(phi)
        P_prior.append(P.copy())
        if k in fix_k:
            S = H @ P @ H.T + R
            K = P @ H.T @ np.linalg.inv(S)
            dx = K @ (H @ x - y[k])
            r_pm.append(P.copy())
            r_dx.append(dx)
            ikh = np.eye(ns) - K @ H
            P = ikh @ P @ ikh.T + K @ R @ K.T
            p_upd.append(P.copy())
            ev_k.append(k)
            x = x - dx
        nom[k] = x
        P_post.append(P.copy())
        if k % L == 0:
            ck[k // L] = P

    def smooth(fptr, fcol):
        m = len(ev_k)
        zeros = np.zeros(n)
        out = {k: np.zeros(sh) for k, sh in (("lat", n), ("lon", n), ("h", n), ("vel", (n, 3)), ("quat", (n, 4)),
                                               ("ba", (n, 3)), ("bg", (n, 3)), ("sig", (n, 15)), ("catt", (n, 3, 3)))}
        pk_k = np.array(ev_k, dtype=np.int64)
        s_pk, s_err = np.zeros((m, ns, ns)), np.zeros((n, ns))
        bad = kn.smooth(L, ck, zeros, zeros, zeros, np.zeros((n, 3)), np.tile([1.0, 0, 0, 0], (n, 1)),
                        np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 15)), t, np.zeros((n, 3)), np.zeros(3),
                        np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), True, fptr, fcol,
                        pk_k, np.arange(m, dtype=np.int64), np.array(p_upd), np.array(r_pm), np.array(r_dx), pk_k,
                        out["lat"], out["lon"], out["h"], out["vel"], out["quat"], out["ba"], out["bg"], out["sig"],
                        out["catt"], s_pk, np.zeros(ns), np.zeros((L, ns, ns)), np.zeros((L, ns, ns)), np.zeros(L),
                        F_all, Sg_all, s_err, m, ek.RESET_NONE, 0, n, 0, (n - 1) // L, np.zeros(ns),
                        np.zeros((ns, ns)), 15, cfg.q_bias_rw)
        assert bad == -1
        return out, s_err, s_pk, pk_k

    out, s_err, s_pk, pk_k = smooth(*ek.f_csr(ns, 15, True))
    # the dense two-pass RTS of the estimate of x (x^+_k = nom_k, x^-_k+1 = Phi nom_k)
    xs, Ps = nom[-1].copy(), P_post[-1].copy()
    sm_x, sm_P = [None] * n, [None] * n
    sm_x[-1], sm_P[-1] = xs, Ps
    for k in range(n - 2, -1, -1):
        C = P_post[k] @ phis[k + 1].T @ np.linalg.inv(P_prior[k + 1])
        xs = nom[k] + C @ (xs - phis[k + 1] @ nom[k])
        Ps = P_post[k] + C @ (Ps - P_prior[k + 1]) @ C.T
        sm_x[k], sm_P[k] = xs, Ps
    for k in range(n):
        sig = np.sqrt(np.diag(sm_P[k]))
        # the kernel's e_k is the error of the forward nominal, nom_k - x^s_k
        np.testing.assert_allclose(s_err[k] / sig, (nom[k] - sm_x[k]) / sig, rtol=0, atol=1e-7)
        np.testing.assert_allclose(out["sig"][k], sig[:15], rtol=1e-7)
        if k in ev_k:
            ps = s_pk[int(np.searchsorted(pk_k, k))]
            np.testing.assert_allclose(ps, sm_P[k], rtol=1e-6, atol=1e-9 * np.sqrt(np.outer(sig, sig)).max())
    # the smoothing matters inside the outage: position, and the turn-on states too
    k = 30
    assert out["sig"][k, 0] < 0.7 * math.sqrt(P_post[k][0, 0])
    assert math.sqrt(sm_P[k][15, 15]) < 0.95 * math.sqrt(P_post[k][15, 15])
    # F's pattern without the markov columns drops the coupling: a different (wrong) answer
    out_w, _, _, _ = smooth(*ek.f_csr(ns))
    assert np.abs(out_w["sig"][:, 9:15] / out["sig"][:, 9:15] - 1).max() > 1e-3


def test_smoother_rebuilds_the_forward_markov_model(lg):
    """F_k and G Q G^T dt_k that the backward pass rebuilds from a forward row (_rts_kernel._fill_f)
    are error_model's 21-state model with the turn-on states (system_matrix / noise_gqg with markov) at
    that row's nominal and compensated specific force, as the forward kernel built them."""
    from insgps_cli.estimators import _rts_kernel as kn
    from insgps_cli.rotation import quat_to_dcm

    cfg, _ = _phys_cfg(lg, bias_model="markov")
    res = run_filter(lg, cfg, initial_state(lg, cfg, "truth"), "closed", "x")
    _, dv = lg.imu.increments()
    k0 = int(np.searchsorted(lg.imu.t, res.t[0] - 1e-9))
    dv = np.ascontiguousarray(dv[k0:])
    fa = -1.0 / np.asarray(cfg.tau_accel, dtype=float)
    fg = -1.0 / np.asarray(cfg.tau_gyro, dtype=float)
    qrw = np.array([1e-12, 2e-12, 3e-12, 1e-14, 2e-14, 3e-14])      # (the preset has none: any, to see it)
    for k in (1, 200, len(res.t) - 1):
        F, Sg = np.zeros((21, 21)), np.zeros((21, 21))
        v3 = [np.asarray(x, dtype=float).reshape(3) for x in (cfg.q_accel, cfg.q_gyro, cfg.q_bias_accel, cfg.q_bias_gyro)]
        dt = kn._fill_f(F, Sg, k, res.lat, res.h, res.vel, res.quat, res.bias_accel, res.t, dv, *v3, fa, fg, 15, qrw)
        c = quat_to_dcm(res.quat[k - 1])
        f_b = dv[k] / dt - res.bias_accel[k - 1]
        Fe = error_model.system_matrix(res.lat[k - 1], res.h[k - 1], *res.vel[k - 1], c, c @ f_b, cfg.tau_accel,
                                       cfg.tau_gyro, markov=True)
        Qe = error_model.noise_gqg(c, cfg.q_accel, cfg.q_gyro, cfg.q_bias_accel, cfg.q_bias_gyro, q_rw=qrw) * dt
        np.testing.assert_allclose(F, Fe, rtol=1e-12, atol=1e-18)
        np.testing.assert_allclose(Sg, Qe, rtol=1e-12, atol=1e-30)
        assert F[9, 15] > 0 and Sg[9, 15] > 0


@pytest.fixture(scope="module")
def rts_markov():
    lg = _log(duration=150.0, seed=6)
    from insgps_cli.outages import outage_windows, remove_gps

    lg, _ = remove_gps(lg, outage_windows(60.0, 30.0, None, float(lg.imu.t[-1])))
    cfg, _ = _phys_cfg(lg, bias_model="markov")
    init = initial_state(lg, cfg, "truth")
    from insgps_cli.estimators.rts import run_rts

    return lg, cfg, init, run_rts(lg, cfg, init, "ekf-rts")


def test_smoother_with_the_markov_states_on_a_generated_log(rts_markov):
    """ekf-rts with bias_model = "markov" on a consumer circle with an outage: its forward pass is
    ekf-closed with the same model, the smoothed sigma never exceeds the filter's and equals it at the
    end, the turn-on states stay out of the sigma output (as the filter's), and the smoothed errors
    (truth) lie within their sigma."""
    from insgps_cli import metrics

    lg, cfg, init, sm = rts_markov
    fwd = run_filter(lg, cfg, init, "closed", "x")
    assert sm.meta["bias_model"] == "markov" and sm.meta["smoother"] == "rts"
    np.testing.assert_array_equal(sm.forward.lat, fwd.lat)
    np.testing.assert_array_equal(sm.forward.sigma, fwd.sigma)
    assert sm.sigma.shape == fwd.sigma.shape == (len(sm.t), 15) and sm.p_update.shape[1:] == (21, 21)
    assert len(sm.meta["sigma_ratio_max"]) == 15 and max(sm.meta["sigma_ratio_max"]) <= 1 + 1e-9
    assert np.all(sm.sigma <= fwd.sigma * (1 + 1e-9) + 1e-15)
    np.testing.assert_allclose(sm.sigma[-1], fwd.sigma[-1], rtol=1e-9)
    # smoothing matters: in the outage (60-90 s) and for the biases early in the run
    k = int(np.searchsorted(sm.t, 75.0))
    assert np.all(sm.sigma[k, 0:3] < 0.5 * fwd.sigma[k, 0:3])
    k = int(np.searchsorted(sm.t, 10.0))
    assert np.all(sm.sigma[k, 12:15] < 0.5 * fwd.sigma[k, 12:15])
    es = metrics.error_series(sm, lg.truth)
    for err, sig in ((es.pos, es.sigma_pos), (es.bias_accel, es.sigma_bias_accel),
                     (es.bias_gyro, es.sigma_bias_gyro)):
        z = np.sqrt(np.mean((err / sig) ** 2))
        assert 0.2 < z < 2.5, z


def test_streamed_smoother_with_the_markov_states_is_run_rts(rts_markov):
    """rts.RtsRun (forward pass chunk by chunk, backward pass per super-block) == run_rts bit for bit
    with the Gauss-Markov states, chunk boundaries inside the outage and on checkpoint blocks."""
    from insgps_cli.estimators.rts import CHECKPOINT_EVERY, RtsRun

    lg, cfg, init, ref = rts_markov
    L = CHECKPOINT_EVERY
    for rows, block in ((777, None), (3 * L, L), (len(lg.imu.t), None)):
        run = RtsRun(log_info(lg), cfg, init, "ekf-rts", rows=block)
        fwd = concat([r for r in (run.feed(c) for c, _ in iter_chunks(lg.with_(truth=None), rows)) if r is not None],
                     Result)
        sm = concat(list(run.smoothed()), Result)
        _, meta = run.finish()
        for f in ("t", "lat", "lon", "h", "vel", "quat", "bias_accel", "bias_gyro", "sigma", "cov_att",
                  "p_update_t", "p_update"):
            assert np.array_equal(getattr(ref, f), getattr(sm, f)), (rows, f)
            assert np.array_equal(getattr(ref.forward, f), getattr(fwd, f)), (rows, "forward", f)
        assert meta["bias_model"] == "markov" and meta["sigma_ratio_max"] == ref.meta["sigma_ratio_max"]


def test_single_model_is_unchanged_by_the_key(lg):
    """bias_model = "single" (the default) is the filter of before: the same numbers with and without
    the key (the goldens guard the numbers themselves)."""
    c0, _ = _phys_cfg(lg)
    c1, _ = _phys_cfg(lg, bias_model="single")
    init = initial_state(lg, c0, None)
    r0 = run_filter(lg, c0, init, "closed", "x")
    r1 = run_filter(lg, c1, init, "closed", "x")
    assert np.array_equal(r0.lat, r1.lat) and np.array_equal(r0.sigma, r1.sigma)
    assert r0.p_update.shape[1:] == (15, 15)
