"""The velocity-aided attitude observer ("OGG", SPEC §6): convergence from the 128° error of §6.5 in
both earth models, the limitation with [T]'s biases next to the EKF (§6.8), the sign / k1 ṽ checks
of §6.1(c), and the command line. Seeded; each test can fail."""

from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from insgps_cli import config, metrics
from insgps_cli.errors import LogError
from insgps_cli.estimators import get, names
from insgps_cli.estimators.init import initial_state
from insgps_cli.estimators.ogg import attitude_error_deg, run_ogg, truth_error
from insgps_cli.sim import gnss, sensors
from insgps_cli.sim.generate import generate, physical_tuning
from insgps_cli.sim.trajectory import scenario


def _log(preset="ideal", duration=90.0, rate=100.0, seed=1, sigma_vel=0.0, mag=True):
    spec = sensors.get_preset(preset)
    if preset == "thesis":
        spec = dataclasses.replace(spec, thesis_bias_mode="constant")
    g = gnss.get_gps_preset("thesis")
    if sigma_vel is not None:
        g = dataclasses.replace(g, sigma_vel=(sigma_vel,) * 3)
    m = dataclasses.replace(gnss.get_mag_preset("thesis"), rate=min(rate, 100.0)) if mag else None
    return generate(scenario("circle", duration=duration), imu_rate=rate, imu_spec=spec, preset_name=preset,
                    gps_spec=g, gps_preset="thesis", mag_spec=m, seed=seed)


THESIS_TEST = [30.0, -20.0, 120.0]     # deg: --preset thesis's [ogg] initial_attitude_error (128 deg)


def _cfg(log, user=None):
    doc, _ = config.resolve(None, user or {}, None, physical_tuning(log.meta, log.imu))
    cfg = config.to_si(doc)
    return cfg, initial_state(log, cfg, None)


def _ogg(log, variant=None, **ogg):
    ogg.setdefault("initial_attitude_error", THESIS_TEST)      # the thesis's observer test (SPEC §6.5)
    cfg, init = _cfg(log, {"ogg": ogg})
    r = run_ogg(log.with_(truth=None), cfg, init, "ogg", _variant=variant)   # the observer never sees the truth
    r.extra["q_tilde"] = truth_error(r, log.truth)
    return r, attitude_error_deg(r)


def _at(r, e, t):
    return float(e[min(int(np.searchsorted(r.t, t)), len(r.t) - 1)])


@pytest.fixture(scope="module")
def ideal():
    # ideal IMU, noise-free magnetometer and GPS velocity (1 Hz, linearly interpolated), 100 Hz
    return _log("ideal", 90.0, 100.0)


def test_registered_and_defaults():
    assert "ogg" in names()
    oc = config.to_si(config.resolve(None, {}, None, None)[0]).ogg
    assert (oc.earth_model, oc.normalization, oc.k1, oc.gamma1, oc.gamma2) == ("paper", "unit", 1.0, 10.0, 10.0)
    assert np.all(oc.initial_attitude_error == 0.0)      # real logs: start from the --init attitude
    assert np.allclose(oc.mag_reference, [18e-6, 0, 45e-6])
    # --preset thesis's initial error is the 128 deg rotation of SPEC §6.5
    from insgps_cli import rotation
    th = config.to_si(config.resolve("thesis", {}, None, None)[0]).ogg
    assert np.allclose(np.degrees(th.initial_attitude_error), THESIS_TEST)
    q = rotation.euler_to_quat(*th.initial_attitude_error)
    assert math.degrees(2 * math.acos(q[0])) == pytest.approx(128.0, abs=0.5)


@pytest.mark.parametrize("key, val", [("earth_model", "flat"), ("normalization", "l2"), ("k1", 0.0),
                                      ("saturation", -1.0), ("mag_reference", "meta"), ("mag_reference", [0, 0, 0]),
                                      ("velocity_interpolation", "cubic"), ("initial_velocity", "zero")])
def test_bad_ogg_config_names_the_key(key, val):
    with pytest.raises(config.ConfigError, match=f"ogg.{key}"):
        config.validate({"ogg": {key: val}})


def test_paper_mode_converges_from_128_deg(ideal):
    """SPEC §6.6: 0.44° at 10 s; here: below 0.5° within 60 s and staying there, η̃ → 1. The paper
    (flat-Earth) model leaves a heading-dependent bias of a few tenths of a degree on this data."""
    r, e = _ogg(ideal, earth_model="paper")
    assert e[0] == pytest.approx(128.0, abs=1.0)
    assert r.extra["q_tilde"][0, 0] == pytest.approx(math.cos(math.radians(64.0)), abs=0.01)
    t, eta = r.t, r.extra["q_tilde"][:, 0]
    first, stays = metrics._stays_below(t[t <= 60.0], e[t <= 60.0], 0.5)
    assert stays is not None and stays <= 60.0, (first, stays)
    assert _at(r, e, 10.0) == pytest.approx(0.44, abs=0.05)            # SPEC §6.6's 0.44° at 10 s
    assert eta[t >= 60.0].min() > math.cos(math.radians(0.6) / 2)
    assert 0.2 < e[t >= 60.0].max() < 0.6                               # the paper model's bias, not zero
    assert r.meta["position_estimated"] is False and r.sigma is None


def test_ned_mode_is_exact_to_hundredths(ideal):
    """SPEC §6.7: with the earth-rate / transport / Coriolis terms the steady error is ~0.003°."""
    r, e = _ogg(ideal, earth_model="ned")
    t = r.t
    assert _at(r, e, 60.0) < 0.05
    assert e[t >= 30.0].max() < 0.05
    assert r.extra["q_tilde"][t >= 30.0, 0].min() > math.cos(math.radians(0.05) / 2)
    # ṽ → 0 and r̂₂ → r2 = R^T b2 = C_b^n f (≈ 2 m/s² centripetal + Coriolis horizontally, −g down)
    vt = r.extra["v_tilde"][t >= 30.0]
    assert np.abs(vt).max() < 0.01
    from insgps_cli import rotation
    r2_true = rotation.quat_to_dcm(ideal.truth.quat[-1]) @ ideal.imu.accel[-1]
    assert np.abs(r.extra["r2_hat"][-1] - r2_true).max() < 0.005
    assert np.hypot(*r2_true[:2]) == pytest.approx(2.0, abs=0.05)


def test_thesis_vhat0_and_saturation_converge(ideal):
    """[T]'s v̂(0) = [0, 1, 0] against 300 m/s: converges (with sub-steps), with or without saturation."""
    for kw in ({}, {"saturation": 20.0}):
        r, e = _ogg(ideal, initial_velocity="thesis", earth_model="ned", **kw)
        assert np.all(np.isfinite(e))
        assert _at(r, e, 60.0) < 0.05, kw
    r, _ = _ogg(ideal, initial_velocity="thesis", earth_model="ned")
    assert r.meta["max_substeps"] > 10                    # |σ| Δt > 0.05 at the start forced sub-steps


def test_hold_is_worse_than_linear_with_1hz_gps(ideal):
    """Zero-order hold of 1 Hz GPS velocity lags ~0.5 s: on the 2 m/s² circle that is a ~1 m/s ṽ bias,
    degrees of attitude error. This is why linear interpolation is the offline default."""
    r_l, e_l = _ogg(ideal, earth_model="ned")
    r_h, e_h = _ogg(ideal, earth_model="ned", velocity_interpolation="hold")
    t = r_l.t
    assert e_h[t >= 30].mean() > 1.0 > 0.05 > e_l[t >= 30].mean()


@pytest.fixture(scope="module")
def ideal_1khz():
    return _log("ideal", 6.0, 1000.0)


def _lyapunov_r1(log, variant=None):
    """The observer with the r1 correction alone (gamma2 ~ 0, earth model "ned": the plant of SPEC §6.2
    up to the known earth terms) from a large roll/pitch error; V = 1 - r1^T R~ r1 with R~ = R_hat^T R
    from the generator's truth attitude, and SPEC §6.1(b)'s rate gamma1 |R~ r1 x r1|^2."""
    from insgps_cli import rotation

    cfg, init = _cfg(log, {"ogg": {"earth_model": "ned", "gamma2": 1e-9, "initial_attitude_error": [60.0, -40.0, 0.0]}})
    r = run_ogg(log, cfg, init, "ogg", _variant=variant)
    r1 = np.array(r.meta["mag_reference_ned"])
    m, tr = metrics.truth_at(log.truth, r.t)
    a = rotation.quat_to_dcm(r.quat[m]) @ np.swapaxes(rotation.quat_to_dcm(tr["quat"]), 1, 2) @ r1   # R~ r1
    V = 1.0 - a @ r1
    rate = cfg.ogg.gamma1 * np.sum(np.cross(a, r1) ** 2, axis=1)
    return r.t[m], V, rate


def test_r1_correction_decreases_its_lyapunov_function(ideal_1khz):
    """SPEC §6.1(b): for the r1 term alone V = 1 - r1^T R~ r1 decreases at the rate gamma1 |R~ r1 x r1|^2,
    judged against the generator's truth (not against our own numbers): at every step, and at that rate
    (trapezoid of the rate over each step; the explicit step of §6.6 is first order, 0.5 % at 1 kHz)."""
    t, V, rate = _lyapunov_r1(ideal_1khz)
    assert V[0] > 0.4                                   # a large error in the direction r1 sees
    assert np.diff(V).max() <= 1e-12                    # never increases
    assert V[t.searchsorted(2.0)] < 1e-9
    dV = np.diff(V) / np.diff(t)
    mid = 0.5 * (rate[1:] + rate[:-1])
    big = mid > 1e-3 * mid.max()
    assert big.sum() > 100
    np.testing.assert_allclose(-dV[big], mid[big], rtol=0.02)
    # the wrong sign of sigma (SPEC §6.1(c)) makes the same function grow at the same rate
    t, V, rate = _lyapunov_r1(ideal_1khz, "flipped_sigma")
    dV = np.diff(V) / np.diff(t)
    mid = 0.5 * (rate[1:] + rate[:-1])
    big = mid > 1e-3 * mid.max()
    np.testing.assert_allclose(dV[big], mid[big], rtol=0.02)
    assert V[-1] > 1.99                                 # driven to the 180 deg error


def test_wrong_sign_or_printed_k1_vhat_diverges():
    """SPEC §6.1(c): flipping σ or keeping [T]'s printed k1 v̂ makes the observer diverge (to 180° and
    ~124°); the corrected one converges on the same data."""
    log = _log("ideal", 20.0, 50.0)
    r, e = _ogg(log)
    assert _at(r, e, 20.0) < 0.5
    r, e = _ogg(log, "flipped_sigma")
    assert _at(r, e, 20.0) > 150.0
    r, e = _ogg(log.with_(imu=_head(log.imu, 10.0)), "printed_k1_vhat")   # 10 s: v̂ ~ e^t needs ever more sub-steps
    assert _at(r, e, 10.0) > 60.0
    assert np.nanmax(np.abs(r.vel[-1])) > 1e3            # v̂ blows up: v̂̇ = k1 v̂ + ... is unstable


def _head(imu, t_end):
    m = imu.t <= t_end + 1e-9
    return dataclasses.replace(imu, t=imu.t[m], gyro=imu.gyro[m], accel=imu.accel[m],
                               dtheta=None if imu.dtheta is None else imu.dtheta[m],
                               dv=None if imu.dv is None else imu.dv[m])


@pytest.fixture(scope="module")
def thesis():
    log = _log("thesis", 120.0, 50.0, seed=1, sigma_vel=None)      # [T] biases, GPS σ_v = 0.1 m/s
    out = {}
    for em in ("paper", "ned"):
        r, _ = _ogg(log, earth_model=em)
        out[f"ogg-{em}"] = metrics.attitude_convergence(metrics.error_series(r, log.truth), 1.0, 60.0)
    cfg, init = _cfg(log)
    r = get("ekf-closed")(log, cfg, init, "ekf-closed")
    out["ekf-closed"] = metrics.attitude_convergence(metrics.error_series(r, log.truth), 1.0, 60.0)
    return out


def test_thesis_biases_observer_vs_ekf(thesis):
    """SPEC §6.8: the observer estimates no biases. From 128° it gets below 1° within 60 s, but stays
    biased (tenths of a degree in roll/pitch, about a degree in yaw with these draws); the EKF, which
    estimates the biases and starts from the truth, is better in yaw."""
    for k in ("ogg-paper", "ogg-ned"):
        c = thesis[k]
        assert c["first_below_s"] is not None and c["first_below_s"] < 60.0, (k, c)
        assert max(c["steady_rms_deg"][:2]) < 1.0, (k, c)
        assert 0.1 < np.linalg.norm(c["steady_rms_deg"]) < 3.0, (k, c)
    ekf = thesis["ekf-closed"]
    assert ekf["steady_rms_deg"][2] < min(thesis["ogg-paper"]["steady_rms_deg"][2],
                                          thesis["ogg-ned"]["steady_rms_deg"][2])


def test_no_magnetometer_or_no_gps_velocity_is_refused():
    log = _log("ideal", 5.0, 50.0, mag=False)
    cfg, init = _cfg(log)
    with pytest.raises(LogError, match="needs a magnetometer"):
        run_ogg(log, cfg, init, "ogg")
    log = _log("ideal", 5.0, 50.0)
    log = log.with_(gps=dataclasses.replace(log.gps, vel=None))
    with pytest.raises(LogError, match="needs GPS velocity"):
        run_ogg(log, cfg, init, "ogg")


def _cli(*args, cwd):
    env = dict(os.environ)
    env.pop("INSGPS_PROGRESS", None)
    p = subprocess.run([sys.executable, "-m", "insgps_cli.cli", *map(str, args)], cwd=cwd, capture_output=True,
                       text=True, timeout=180, env=env)
    return p.returncode, p.stdout, p.stderr


def test_cli_replay_ogg_and_ekf(tmp_path):
    from insgps_cli.recording import read_scalar_series

    short = ("--duration", "20", "--imu-rate", "50", "--preset", "ideal")
    assert _cli("generate", "circle", "-o", "log.mcap", *short, cwd=tmp_path)[0] == 0
    rc, out, err = _cli("replay", "log.mcap", "-e", "ogg", "-e", "ekf-closed", "-o", "x.rrd", "--summary-json",
                        "s.json", cwd=tmp_path)
    assert rc == 0, err
    assert "== ogg" in out and "== ekf-closed" in out
    s = read_scalar_series(str(tmp_path / "x.rrd"))
    for ent in ("/ogg/ogg/eta_tilde", "/ogg/ogg/q_tilde", "/ogg/ogg/v_tilde", "/ogg/ogg/r2_hat",
                "/attitude/yaw", "/attitude_error/roll"):
        assert ent in s, ent
    # truth, ogg, ekf-closed on one time base: one series each
    assert s["/attitude/yaw"][1].shape[1] == 3 and s["/attitude_error/roll"][1].shape[1] == 2
    assert s["/ogg/ogg/v_tilde"][1].shape[1] == 3
    assert s["/ogg/ogg/eta_tilde"][1][-1, 0] > 0.9999
    import json
    summ = json.loads((tmp_path / "s.json").read_text())
    o = next(e for e in summ["estimators"] if e["estimator"] == "ogg")
    assert o["position_estimated"] is False and "not estimated" in o["note"]
    # a log without a magnetometer: one line, exit 3
    assert _cli("generate", "circle", "-o", "nomag.mcap", *short, "--no-mag", cwd=tmp_path)[0] == 0
    rc, out, err = _cli("replay", "nomag.mcap", "-e", "ogg", "--no-recording", cwd=tmp_path)
    assert rc == 3
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("insgps: error: nomag.mcap: ") and "needs a magnetometer" in lines[0], err
    assert "Traceback" not in err


@pytest.mark.parametrize("earth_model", ["paper", "ned"])
@pytest.mark.parametrize("normalization", ["unit", "none"])
def test_compiled_equals_plain(earth_model, normalization):
    """The one loop (_ogg_kernel) compiled and as plain Python (numba's arithmetic is Python's), with sub-steps forced by [T]'s
    v̂(0) = [0, 1, 0] (and, for "none", by the stiff v̂ equation) and, in one case, saturation."""
    pytest.importorskip("numba")
    log = _log("thesis", 20.0, 50.0, seed=1, sigma_vel=None)
    user = {"earth_model": earth_model, "normalization": normalization, "initial_velocity": "thesis",
            "initial_attitude_error": THESIS_TEST}
    if normalization == "unit" and earth_model == "ned":
        user["saturation"] = 20.0
    cfg, init = _cfg(log, {"ogg": user})
    plain = run_ogg(log, cfg, init, "ogg", jit=False)
    comp = run_ogg(log, cfg, init, "ogg", jit=True)
    for r in (plain, comp):
        r.extra["q_tilde"] = truth_error(r, log.truth)
    assert plain.meta["kernel"] == "python" and comp.meta["kernel"] == "numba"
    assert plain.meta["max_substeps"] > 5 and plain.meta["substepped_epochs"] > 1
    for k in plain.meta:
        if k != "kernel":
            assert plain.meta[k] == comp.meta[k], k
    assert set(plain.extra) == set(comp.extra) == {"v_tilde", "r2_hat", "sigma_norm", "substeps", "q_tilde"}
    np.testing.assert_array_equal(plain.extra["substeps"], comp.extra["substeps"])
    pairs = [("quat", plain.quat, comp.quat), ("vel", plain.vel, comp.vel), ("lat", plain.lat, comp.lat)]
    pairs += [(k, plain.extra[k], comp.extra[k]) for k in ("v_tilde", "r2_hat", "sigma_norm", "q_tilde")]
    for name, a, b in pairs:
        a, b = a.reshape(len(a), -1), b.reshape(len(b), -1)
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b), err_msg=name)
        scale = np.nanmax(np.abs(a), axis=0) + 1e-300
        err = np.nanmax(np.abs(a - b), axis=0) / scale
        assert np.all(err <= 1e-9), f"{name}: relative difference {err.max():.2e}"


def test_no_jit_env_runs_plain(monkeypatch):
    pytest.importorskip("numba")
    log = _log("ideal", 3.0, 50.0)
    cfg, init = _cfg(log)
    assert run_ogg(log, cfg, init, "ogg").meta["kernel"] == "numba"
    assert run_ogg(log, cfg, init, "ogg", _variant="flipped_sigma").meta["kernel"] == "numba"   # an argument of the loop
    monkeypatch.setenv("INSGPS_NO_JIT", "1")
    assert run_ogg(log, cfg, init, "ogg").meta["kernel"] == "python"


def test_compiled_stops_like_plain_on_non_finite_input():
    """A NaN gyro sample makes the state non-finite: both loops stop there and fill the rest with NaN."""
    pytest.importorskip("numba")
    log = _log("ideal", 5.0, 50.0)
    imu = log.imu
    gyro = imu.gyro.copy()
    gyro[100] = np.nan
    dth = None if imu.dtheta is None else imu.dtheta.copy()
    if dth is not None:
        dth[100] = np.nan
    log = log.with_(imu=dataclasses.replace(imu, gyro=gyro, dtheta=dth))
    cfg, init = _cfg(log)
    plain = run_ogg(log, cfg, init, "ogg", jit=False)
    comp = run_ogg(log, cfg, init, "ogg", jit=True)
    assert plain.meta["diverged_at"] == comp.meta["diverged_at"] == pytest.approx(2.0)
    for a, b in [(plain.quat, comp.quat), (plain.vel, comp.vel)] + [(plain.extra[k], comp.extra[k]) for k in plain.extra]:
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)      # NaN in the same places (equal_nan)
