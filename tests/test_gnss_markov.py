"""The receiver's Gauss-Markov position error ([gps] error_model = "markov": three error states after
the IMU and turn-on states, error_model.gnss_markov_*) against independent references: H by central
differences of the measurement model (the fix made by the generator's receiver model,
sim/gnss.simulate_gps, from the truth plus a known Gauss-Markov error; the estimate's antenna via
ECEF), the covariance the kernel propagates against van Loan's exact discretisation (scipy.linalg.expm)
and the stationary variance, the generator's error process against its own definition (variance,
lag-1 autocorrelation), the filter on a generated log with that error (the states track the
generator's truth within their sigma); then the plumbing: streamed == whole bit for bit, the white
model unchanged, the refusals and key checks."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from insgps_cli import config, earth, rotation
from insgps_cli.chunks import concat, iter_chunks, log_info
from insgps_cli.errors import ConfigError, UsageError
from insgps_cli.estimators import error_model
from insgps_cli.estimators.base import Result
from insgps_cli.estimators.ekf import FilterRun, run_filter
from insgps_cli.estimators.init import initial_state
from insgps_cli.sim import gnss, sensors
from insgps_cli.sim.generate import generate, physical_tuning
from insgps_cli.sim.trajectory import scenario

from streamcases import gate_recovery_case
from test_bias_markov import _init, _static_log, _van_loan  # the static log, its initial state, van Loan

SIG, TAU = [0.3, 0.5, 0.8], [20.0, 45.0, 90.0]
GM = {"error_model": "markov", "markov_sigma": SIG, "markov_tau": TAU}


def _cfg(gps=GM, **filt):
    doc, _ = config.resolve(None, {"gps": dict(gps), "filter": dict(filt)})
    return config.to_si(doc)


# --- H by finite differences ------------------------------------------------------------------------
def _truth_state(rng):
    lat, lon, h = rng.uniform(-1.2, 1.2), rng.uniform(-3.0, 3.0), rng.uniform(0.0, 3000.0)
    v = rng.standard_normal(3) * 20.0
    C = rotation.rotvec_to_dcm(rng.standard_normal(3))
    return lat, lon, h, v, C


def _perturbed(x, d):
    """The estimate whose error (SPEC §5.1, estimate minus truth) against x is d[:9]."""
    lat, lon, h, v, C = x
    rm, rn = earth.radii(lat)
    return (lat + d[0] / (rm + h), lon + d[1] / ((rn + h) * np.cos(lat)), h - d[2], v + d[3:6],
            rotation.rotvec_to_dcm(-d[6:9]) @ C)


def _antenna_position(x, lever):
    lat, lon, h, _, C = x
    dl, dn, dh = earth.ned_increment_to_geodetic(lat, h, C @ lever)
    return lat + dl, lon + dn, h + dh


def _nav(x):
    lat, lon, h, v, C = x
    return np.array([lat, lon, h, *v, *rotation.dcm_to_quat(C)])


def _z_exact(xh, e_hat, fix, lever):
    """INS - GPS position [NED m]: the estimate's antenna (exact, via ECEF) relative to the fix, plus
    the estimated receiver error e^ (the predicted fix is the antenna plus e^)."""
    la, lo, ha = _antenna_position(xh, lever)
    return earth.geodetic_to_local_ned(la, lo, ha, fix.lat[0], fix.lon[0], fix.h[0]) + e_hat


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("n_imu", [15, 21])
def test_h_equals_finite_differences_of_the_measurement(seed, n_imu):
    rng = np.random.default_rng(40 + seed)
    x = _truth_state(rng)
    lever = rng.uniform(-1.5, 1.5, 3)
    e = rng.standard_normal(3) * np.array(SIG)             # the receiver's error at this fix (truth)
    spec = gnss.GpsSpec(sigma_pos=0.0, sigma_vel=0.0, lever_arm=tuple(lever))
    w_b = np.zeros(3)
    fix = gnss.simulate_gps([0.0], x[0], x[1], x[2], x[3][None], rotation.dcm_to_quat(x[4])[None], w_b[None], spec,
                            None, normals=(np.zeros((1, 3)), np.zeros((1, 3))), markov_error=e[None])
    i_p = n_imu
    n = n_imu + 3 + 1                       # one aiding state after them
    z0, Hk = error_model.gps_innovation(_nav(x), w_b, lever, fix.lat[0], fix.lon[0], fix.h[0], fix.vel[0],
                                        n_imu=n_imu, n_states=n, i_gm=i_p, e_gm=e)
    np.testing.assert_allclose(z0, 0.0, atol=1e-6)          # truth and the true receiver error: z = 0
    steps = {0: 1e-2, 1: 1e-2, 2: 1e-2, 6: 1e-3, 7: 1e-3, 8: 1e-3, i_p: 1e-2, i_p + 1: 1e-2, i_p + 2: 1e-2}
    Hn = np.zeros((3, n))
    for j, st in steps.items():
        d = np.zeros(n)
        d[j] = st
        zs = []
        for sgn in (1.0, -1.0):
            dd = sgn * d
            zs.append(_z_exact(_perturbed(x, dd[:9]), e + dd[i_p:i_p + 3], fix, lever))
        Hn[:, j] = (zs[0] - zs[1]) / (2 * st)
    cols = sorted(steps)
    # (the antenna offset by the first-order D_R^-1 of the generator: ~l^2/R off the exact, 1e-6 here)
    np.testing.assert_allclose(Hk[:3, cols], Hn[:, cols], rtol=1e-5, atol=5e-6)
    np.testing.assert_array_equal(Hk[:3, i_p:i_p + 3], np.eye(3))
    np.testing.assert_array_equal(Hk[3:, i_p:i_p + 3], 0.0)    # the velocity rows stay white
    np.testing.assert_array_equal(Hk[:, n - 1], 0.0)
    # the white model's H is the same but for the three columns, and its z lacks e^
    zw, Hw = error_model.gps_innovation(_nav(x), w_b, lever, fix.lat[0], fix.lon[0], fix.h[0], fix.vel[0],
                                        n_imu=n_imu, n_states=n)
    Hd = Hk.copy()
    Hd[:3, i_p:i_p + 3] = 0.0
    np.testing.assert_array_equal(Hd, Hw)
    np.testing.assert_allclose(z0[:3] - zw[:3], e, rtol=0, atol=1e-12)
    # the kernel's innovation at a perturbed estimate is the exact one to first order
    d = np.zeros(n)
    d[:9] = [0.2, -0.1, 0.3, 0, 0, 0, 2e-4, -1e-4, 3e-4]
    d[i_p:i_p + 3] = [0.05, -0.07, 0.02]
    xh = _perturbed(x, d[:9])
    zk, _ = error_model.gps_innovation(_nav(xh), w_b, lever, fix.lat[0], fix.lon[0], fix.h[0], fix.vel[0],
                                       n_imu=n_imu, n_states=n, i_gm=i_p, e_gm=e + d[i_p:i_p + 3])
    np.testing.assert_allclose(zk[:3], _z_exact(xh, e + d[i_p:i_p + 3], fix, lever), atol=2e-6)
    np.testing.assert_allclose(zk[:3], Hk[:3] @ d, atol=1e-5)


# --- covariance: van Loan and the stationary variance -------------------------------------------------
@pytest.mark.parametrize("disc,step,mode", [("trapezoid", 0.0, "closed"), ("first", 0.0, "open"),
                                            ("trapezoid", 0.1, "closed"), ("first", 0.25, "open")])
def test_propagated_covariance_is_the_exact_discretisation(disc, step, mode):
    """300 s of propagation (no fixes) from a P0 that is not stationary (the receiver error's variances
    at 0.2 and 3 times sigma^2, correlated with each other and with the accelerometer bias states, a
    random constant here): the block of [b_a, e] against van Loan's Phi P0 Phi^T + Qd of the continuous
    model e' = -e/tau + w, E[w w'] = 2 sigma^2/tau (b_a' = 0) over the whole interval, at every IMU
    sample and with the coarse covariance step alike; the open loop's dx of those states decays as
    Phi; a long run keeps the stationary variance sigma^2."""
    cfg = dataclasses.replace(_cfg(**{"q_discretization": disc, "covariance_step": step}),
                              tau_accel=np.full(3, np.inf), q_bias_accel=np.zeros(3))
    lg = _static_log(300.0)
    run = FilterRun(log_info(lg), cfg, _init(cfg), mode, "x")
    i_p = run.i_p
    assert i_p == 15 and run.P.shape == (18, 18)
    np.testing.assert_allclose(np.diag(run.P)[15:], np.array(SIG) ** 2, rtol=1e-15)   # P0: stationary
    idx = [9, 10, 11, 15, 16, 17]
    rng = np.random.default_rng(5)
    A = rng.standard_normal((6, 6)) * 0.3
    P0 = A @ A.T + np.diag(np.concatenate([np.diag(run.P)[9:12], np.array(SIG) ** 2 * [0.2, 3.0, 1.0]]))
    run.P[np.ix_(idx, idx)] = P0
    dx0 = np.array([0.0, 0.0, 0.0, 0.4, -0.3, 0.2])
    if mode == "open":
        run.dx[idx] = dx0
    for c, _ in iter_chunks(lg, 7000):
        run.feed(c)
    F = np.zeros((6, 6))
    F[3:, 3:] = np.diag(-1.0 / np.array(TAU))
    Qc = np.zeros((6, 6))
    Qc[3:, 3:] = np.diag(2 * np.array(SIG) ** 2 / np.array(TAU))
    T = 300.0
    Phi, Qd = _van_loan(F, Qc, T)
    Pe = Phi @ P0 @ Phi.T + Qd
    Pk = run.P[np.ix_(idx, idx)]
    scale = np.sqrt(np.outer(np.diag(Pe), np.diag(Pe)))
    assert (np.abs(Pk - Pe) / scale).max() < 1e-9
    assert abs(Pe[2, 5]) > 1e-2 * scale[2, 5]       # the cross terms are exercised (not decayed to 0)
    if mode == "open":
        np.testing.assert_allclose(run.dx[idx], Phi @ dx0, rtol=1e-9, atol=1e-15)
    # the stationary variance: from P0 = sigma^2, 20 correlation times later still sigma^2
    long = _static_log(1800.0, rate=20.0)
    run = FilterRun(log_info(long), cfg, _init(cfg), mode, "x")
    for c, _ in iter_chunks(long, 9000):
        run.feed(c)
    np.testing.assert_allclose(np.diag(run.P)[15:], np.array(SIG) ** 2, rtol=1e-10)


def test_nominal_estimate_decays_as_its_mean_and_is_not_fed_into_the_position():
    """Closed loop: the estimate lives in the nominal state (s[10 + i_p - 15 ..] = -e^) and decays as
    exp(-t/tau) between fixes; the navigation position is the INS's (no fix: unchanged by it)."""
    cfg = _cfg()
    lg = _static_log(10.0)
    run = FilterRun(log_info(lg), cfg, _init(cfg), "closed", "x")
    e0 = np.array([0.5, -0.4, 0.3])
    run.s[10:13] = e0
    r = concat([run.feed(c) for c, _ in iter_chunks(lg, 400)], Result)
    np.testing.assert_allclose(run.s[10:13], e0 * np.exp(-10.0 / np.array(TAU)), rtol=1e-10)
    ref = FilterRun(log_info(lg), cfg, _init(cfg), "closed", "x")
    r0 = concat([ref.feed(c) for c, _ in iter_chunks(lg, 400)], Result)
    assert np.array_equal(r.lat, r0.lat) and np.array_equal(r.h, r0.h)


# --- the generator ------------------------------------------------------------------------------------
def _gm_spec(**kw):
    base = dict(rate=2.0, sigma_pos=(0.05, 0.05, 0.1), sigma_vel=(0.05,) * 3, markov_sigma=tuple(SIG),
                markov_tau=tuple(TAU))
    return gnss.GpsSpec(**{**base, **kw})


def _gm_log(duration=240.0, seed=7, spec=None, preset="tactical", scen="circle", rate=50.0):
    return generate(scenario(scen, duration=duration), imu_rate=rate, imu_spec=sensors.get_preset(preset),
                    preset_name=preset, gps_spec=spec or _gm_spec(), gps_preset="", mag_spec=None, seed=seed)


def test_generator_process_is_the_gauss_markov_definition():
    """markov_position_error over 40 000 epochs at 1 Hz: the variance sigma^2 and the lag-1
    autocorrelation exp(-1/tau) per axis (sampling error: a few % with n_eff = N (1 - rho^2)/(1 + rho^2)),
    and pieces joined at the carried epoch equal the whole."""
    spec = _gm_spec(rate=1.0)
    t = np.arange(40000.0)
    nu = np.random.default_rng(1).standard_normal((len(t), 3))
    e = gnss.markov_position_error(t, spec, nu)
    rho = np.array([np.corrcoef(e[:-1, a], e[1:, a])[0, 1] for a in range(3)])
    phi = np.exp(-1.0 / np.array(TAU))
    np.testing.assert_allclose(rho, phi, atol=0.01)
    n_eff = len(t) * (1 - phi ** 2) / (1 + phi ** 2)
    for a in range(3):      # (the sd's relative sampling error ~ 1/sqrt(2 n_eff): 3.4 % at tau = 90 s)
        assert abs(e[:, a].std() / SIG[a] - 1.0) < 3.0 / np.sqrt(2 * n_eff[a]), (a, e[:, a].std())
    a = gnss.markov_position_error(t[:777], spec, nu[:777])
    b = gnss.markov_position_error(t[777:], spec, nu[777:], prev=(t[776], a[-1]))
    assert np.array_equal(np.concatenate([a, b]), e)


def test_generated_log_carries_the_error_and_defaults_are_unchanged():
    """The fixes of a log with the error minus those of the same seed without it are exactly the
    error of the seed's own stream (markov_rng) at the fix epochs (the other streams unchanged: IMU,
    velocity identical); the receiver's covariance stays the white one; the physical preset maps it
    onto the filter's states; a log without it has the metadata of before."""
    spec = _gm_spec()
    a = _gm_log(duration=60.0, spec=dataclasses.replace(spec, markov_sigma=(0.0, 0.0, 0.0)))
    b = _gm_log(duration=60.0, spec=spec)
    assert "markov_sigma" not in a.meta["gps_spec"] and b.meta["gps_spec"]["markov_tau"] == TAU
    assert np.array_equal(a.imu.accel, b.imu.accel) and np.array_equal(a.gps.vel, b.gps.vel)
    assert np.array_equal(a.gps.pos_cov, b.gps.pos_cov)
    e = gnss.markov_position_error(b.gps.t, spec, gnss.markov_rng(7).standard_normal((len(b.gps.t), 3)))
    d = earth.geodetic_to_local_ned(b.gps.lat, b.gps.lon, b.gps.h, a.gps.lat, a.gps.lon, a.gps.h)
    np.testing.assert_allclose(d, e, atol=1e-6)
    phys = physical_tuning(b.meta, b.imu)
    assert phys["gps"]["error_model"] == "markov" and phys["gps"]["markov_sigma"] == SIG
    assert "error_model" not in physical_tuning(a.meta, a.imu)["gps"]
    with pytest.raises(ValueError, match="markov_tau"):
        gnss.GpsSpec(markov_sigma=1.0)
    # a sensor profile's [gps] table: both keys together, each checked with the other
    s = gnss.gps_spec_from_mapping({"markov_sigma": [0.3, 0.3, 0.5], "markov_tau": 20.0}, "s.toml", section="gps")
    assert s.markov and s.markov_tau == (20.0, 20.0, 20.0)
    with pytest.raises(ConfigError) as exc:
        gnss.gps_spec_from_mapping({"markov_sigma": 0.3}, "s.toml", section="gps")
    assert exc.value.key == "gps.markov_sigma"
    with pytest.raises(ConfigError) as exc:
        gnss.gps_spec_from_mapping({"markov_sigma": 0.3, "markov_tau": -1.0}, "s.toml", section="gps")
    assert exc.value.key == "gps.markov_tau"


@pytest.fixture(scope="module")
def gm_log():
    return _gm_log()


def _phys(lg, gps=None, **filt):
    user = {"filter": filt} if filt else {}
    if gps is not None:
        user["gps"] = gps
    doc, _ = config.resolve(None, user, None, physical_tuning(lg.meta, lg.imu))
    return config.to_si(doc)


def test_states_track_the_generators_error_on_a_generated_log(gm_log):
    """Closed loop on a log with the receiver error (2 Hz, sigma 0.3-0.8 m against 5-10 cm white): the
    estimate e^ after each update against the generator's e (markov_rng's stream), normalised by the
    states' own sigma: mean square per axis near 1 (sampling over 480 correlated fixes) and e^ explains
    most of e; the mean NIS near its 6 dof, and the white model on the same log optimistic (a mean NIS
    more than twice as large)."""
    lg = gm_log
    cfg = _phys(lg)
    assert cfg.gnss_error_model == "markov"
    res = run_filter(lg, cfg, initial_state(lg, cfg, "truth"), "closed", "x")
    assert res.meta["gnss_error_model"] == "markov" and res.sigma.shape[1] == 15
    inn = res.innovations
    e = gnss.markov_position_error(lg.gps.t, _gm_spec(), gnss.markov_rng(7).standard_normal((len(lg.gps.t), 3)))
    # e^ after each update: the nominal state of the run, read between chunks of one fix each
    run = FilterRun(log_info(lg), cfg, initial_state(lg, cfg, "truth"), "closed", "x")
    ehat, sig, tfix = [], [], []
    for c, _ in iter_chunks(lg.with_(truth=None), 25):       # 25 samples at 50 Hz = one fix per chunk
        r = run.feed(c)
        if r is not None and len(r.p_update_t):
            ehat.append(-run.s[10:13])      # (the nominal is the fix correction -e^)
            sig.append(np.sqrt(np.diag(run.P)[15:18]))
            tfix.append(r.p_update_t[-1])
    ehat, sig, tfix = np.array(ehat), np.array(sig), np.array(tfix)
    k = np.searchsorted(lg.gps.t, tfix - 1e-9)
    ok = tfix > 30.0
    err = (ehat - e[k])[ok] / sig[ok]
    ms = (err ** 2).mean(axis=0)
    assert np.all(ms > 0.4) and np.all(ms < 2.0), ms
    assert np.all(np.var((ehat - e[k])[ok], axis=0) < 0.5 * np.var(e[k][ok], axis=0))
    nis_gm = np.nanmean(inn.nis[inn.accepted])
    white = _phys(lg, gps={"error_model": "white"})
    rw = run_filter(lg, white, initial_state(lg, white, "truth"), "closed", "x")
    nis_w = np.nanmean(rw.innovations.nis)
    assert 4.0 < nis_gm < 8.5, nis_gm
    assert nis_w > 2 * nis_gm, (nis_w, nis_gm)     # (measured: 15.4 against 6.04)


# --- plumbing -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("states,bias_model,step", [(15, "single", 0.0), (21, "markov", 0.0), (15, "single", 0.1)])
def test_streamed_run_is_run_filter_bit_for_bit(gm_log, states, bias_model, step):
    lg = gm_log
    filt = {"states": states, "covariance_step": step}
    if bias_model != "single":
        filt["bias_model"] = bias_model
        doc, _ = config.resolve(None, {"filter": filt}, None,
                                lambda st, **kw: physical_tuning(lg.meta, lg.imu, states=st, **kw))
        cfg = config.to_si(doc)
    else:
        cfg = _phys(lg, **filt)
    init = initial_state(lg, cfg, None)
    i_p = states + (6 if bias_model == "markov" else 0)
    for mode in ("closed", "open"):
        ref = run_filter(lg, cfg, init, mode, "x")
        assert ref.sigma.shape[1] == states and ref.p_update.shape[1:] == (i_p + 3, i_p + 3)
        run = FilterRun(log_info(lg), cfg, init, mode, "x")
        r = concat([run.feed(c) for c, _ in iter_chunks(lg.with_(truth=None), 777)], Result)
        for f in ("lat", "vel", "quat", "bias_accel", "bias_gyro", "sigma", "p_update"):
            assert np.array_equal(getattr(ref, f), getattr(r, f)), (mode, f)
        inn, inn_s = ref.innovations, run.finish()[0]
        assert np.array_equal(inn.nis, inn_s.nis, equal_nan=True)


def test_gate_recovery_and_aiding_with_the_states_streamed_bit_for_bit():
    """The re-anchoring case (an outage, fixes rejected then re-anchored) with the receiver error states,
    closed loop, with --aiding nhc: FilterRun == run_filter, and the re-anchoring still happens."""
    lg, cfg, init, k80 = gate_recovery_case()
    cfg = dataclasses.replace(cfg, gnss_error_model="markov", gnss_markov_sigma=np.array([0.01, 0.01, 0.02]),
                              gnss_markov_tau=np.full(3, 30.0))
    for aid in (False, True):
        c = cfg
        if aid:
            c = dataclasses.replace(cfg, aiding=config.aiding_to_si({}, sources="nhc"))
        ref = run_filter(lg, c, init, "closed", "x")
        assert ref.meta["reanchors"], "the case must re-anchor"
        run = FilterRun(log_info(lg), c, init, "closed", "x", aiding_input=(lg.gps, lg.odometer) if aid else None)
        parts = [run.feed(ch) for ch, _ in iter_chunks(lg.with_(truth=None), k80)]
        r = concat([p for p in parts if p is not None], Result)
        inn, meta = run.finish()
        for f in ("lat", "vel", "quat", "sigma", "p_update"):
            assert np.array_equal(getattr(ref, f), getattr(r, f)), (aid, f)
        assert np.array_equal(ref.innovations.nis, inn.nis, equal_nan=True)
        assert meta["reanchors"] == ref.meta["reanchors"]


def test_white_model_is_unchanged_by_the_keys(gm_log):
    """error_model = "white" (the default) is the filter of before: the same numbers with and without
    the keys, with sigma / tau given or not (the goldens guard the numbers themselves)."""
    lg = gm_log
    c0 = _phys(lg, gps={"error_model": "white"})
    c1 = _phys(lg, gps={"error_model": "white", "markov_sigma": 1.0, "markov_tau": 5.0})
    init = initial_state(lg, c0, None)
    r0 = run_filter(lg, c0, init, "closed", "x")
    r1 = run_filter(lg, c1, init, "closed", "x")
    assert np.array_equal(r0.lat, r1.lat) and np.array_equal(r0.sigma, r1.sigma)
    assert r0.p_update.shape[1:] == (15, 15) and "gnss_error_model" not in r0.meta
    # the free INS has no fixes: no receiver states
    rn = run_filter(lg, c1, init, "none", "x")
    assert "gnss_error_model" not in rn.meta


def test_keys_are_validated_and_the_smoother_refuses():
    with pytest.raises(ConfigError, match="gps.error_model"):
        config.resolve(None, {"gps": {"error_model": "gm"}})
    with pytest.raises(ConfigError, match="gps.markov_sigma"):
        _cfg({"error_model": "markov", "markov_tau": 10.0})
    with pytest.raises(ConfigError, match="gps.markov_sigma"):
        _cfg({"error_model": "markov", "markov_sigma": [0.1, 0.0, 0.1], "markov_tau": 10.0})
    with pytest.raises(ConfigError, match="gps.markov_tau"):
        _cfg({"error_model": "markov", "markov_sigma": 0.1, "markov_tau": math.inf})
    with pytest.raises(ConfigError, match="gps.markov_tau"):
        _cfg({"error_model": "markov", "markov_sigma": 0.1, "markov_tau": 0.0})
    doc, _ = config.resolve(None, {"gps": GM})
    assert 'error_model = "markov"' in config.to_toml(doc)
    from insgps_cli.estimators.rts import run_rts

    lg = _gm_log(duration=20.0)
    cfg = _phys(lg)
    with pytest.raises(UsageError, match="error_model"):
        run_rts(lg, cfg, initial_state(lg, cfg, None), "x")
