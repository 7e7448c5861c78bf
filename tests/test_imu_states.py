"""The 21/27-state filters ([filter] states) against the generator's truth and their plumbing: the
estimated scale factors / misalignments explained by their sigma, a large scale factor found, the
NEES with 21/27 dof, the physical preset's mapping, the key's validation, the streamed run bit for
bit, refusals. (F, G Q G^T and H of every state count are checked against finite differences of the
nonlinear model in test_error_model.py.)"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from insgps_cli import config, metrics
from insgps_cli.chunks import concat, iter_chunks, log_info
from insgps_cli.errors import ConfigError, UsageError
from insgps_cli.estimators.base import Result
from insgps_cli.estimators.ekf import FilterRun, run_filter
from insgps_cli.estimators.init import initial_state
from insgps_cli.sim import gnss, sensors
from insgps_cli.sim.generate import generate, physical_tuning
from insgps_cli.sim.trajectory import scenario


def _log(preset="tactical", seed=5, duration=240.0, rate=100.0, spec=None, scen="figure8"):
    spec = spec or sensors.get_preset(preset)
    return generate(scenario(scen, duration=duration), imu_rate=rate, imu_spec=spec, preset_name=preset,
                    gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic", mag_spec=None, seed=seed)


def _cfg(log, states, **filt):
    doc, _ = config.resolve(None, {"filter": {"states": states, **filt}}, None,
                            lambda st: physical_tuning(log.meta, log.imu, states=st))
    return config.to_si(doc)


@pytest.fixture(scope="module")
def f8():
    return _log()


@pytest.mark.parametrize("states", [21, 27])
def test_estimates_are_explained_by_their_sigma(f8, states):
    """Closed loop on a tactical figure-8: every estimated scale factor / misalignment within 3 sigma
    of the generator's drawn value at every fix after the first minute, the normalised errors of the
    whole set not far from 1 in RMS, and the NEES with every state (21 or 27 dof) near its dof."""
    cfg = _cfg(f8, states)
    res = run_filter(f8, cfg, initial_state(f8, cfg, None), "closed", "x")
    assert res.sigma.shape[1] == states and res.p_update.shape[1:] == (states, states)
    assert res.extra["imu_errors"].shape == (len(res.t), states - 15)
    es = metrics.error_series(res, f8.truth)
    assert es.nees_dof == states and es.imu_errors.shape[1] == states - 15
    late = es.t > es.t[0] + 60.0
    z = es.imu_errors[late] / es.sigma_imu_errors[late]
    assert np.all(np.abs(z) < 3.0), np.abs(z).max(axis=0)
    assert 0.2 < np.sqrt(np.mean(z ** 2)) < 1.5
    assert states * 0.6 < np.mean(es.nees) < states * 1.5, np.mean(es.nees)
    # the truth is really the generator's: the estimate-minus-truth plus the truth is the estimate
    xt = metrics.imu_state_truth(f8.truth.sensor_errors, states)
    np.testing.assert_allclose(es.imu_errors[-1] + xt, res.extra["imu_errors"][-1], rtol=0, atol=1e-15)


def test_a_large_gyro_scale_factor_is_found():
    """A 3000 ppm z-gyro scale factor (every other error small): the 21-state filter finds it within
    3 sigma with a sigma far below its prior and is consistent, where the 15-state filter, which sees
    the scale factor as a gyro bias that flips with the turn, is not."""
    spec = dataclasses.replace(sensors.get_preset("tactical"), gyro_scale_factor=(0.0, 0.0, 3000.0),
                               accel_scale_factor=0.0, gyro_misalignment=0.0, accel_misalignment=0.0)
    lg = _log(spec=spec, seed=8)
    assert lg.truth.sensor_errors["scale_gyro"][2] != 0.0
    out = {}
    for states in (15, 21):
        cfg = _cfg(lg, states)
        if states == 21:     # the prior sigma of the z scale factor: what the data sheet would say
            cfg = dataclasses.replace(cfg, sigma_imu0=np.where(np.arange(12) == 2, 3000e-6, cfg.sigma_imu0))
        res = run_filter(lg, cfg, initial_state(lg, cfg, None), "closed", "x")
        out[states] = (res, metrics.error_series(res, lg.truth))
    res, es = out[21]
    s_true = lg.truth.sensor_errors["scale_gyro"][2]
    est, sig = res.extra["imu_errors"][-1, 2], res.sigma[-1, 17]
    assert abs(est - s_true) < 3.0 * sig, (est, s_true, sig)
    assert sig < 0.2 * 3000e-6
    # the z gyro bias against its truth and sigma (for 15 states the truth is the total b + S w, which
    # flips with the turn; measured 7.4 against 0.37), and the NEES (measured 217 / 15 dof, 19.6 / 21)
    zb, nees = {}, {}
    for k, (_, e) in out.items():
        late = e.t > e.t[0] + 60.0
        zb[k] = np.sqrt(np.mean((e.bias_gyro[late, 2] / e.sigma_bias_gyro[late, 2]) ** 2))
        nees[k] = np.mean(e.nees) / e.nees_dof
    assert zb[15] > 3.0 and zb[21] < 1.5, zb
    assert nees[15] > 3.0 and nees[21] < 1.5, nees


def test_open_loop_carries_the_imu_states(f8):
    """Open loop (27 states): the corrected scale factors / misalignments are the filter's dx on top
    of the fixed initial compensation (zero), explained by their sigma against the truth."""
    cfg = _cfg(f8, 27)
    res = run_filter(f8, cfg, initial_state(f8, cfg, None), "open", "x")
    es = metrics.error_series(res, f8.truth)
    late = es.t > es.t[0] + 60.0
    z = es.imu_errors[late] / es.sigma_imu_errors[late]
    assert np.sqrt(np.mean(z ** 2)) < 1.5 and np.all(np.abs(z) < 4.0)
    assert np.abs(res.extra["imu_errors"][-1]).max() > 0.0


def test_streamed_run_is_run_filter_bit_for_bit():
    lg = _log(preset="consumer", duration=60.0, rate=50.0, seed=2)
    cfg = _cfg(lg, 27)
    init = initial_state(lg, cfg, None)
    for mode in ("closed", "open"):
        ref = run_filter(lg, cfg, init, mode, "x")
        run = FilterRun(log_info(lg), cfg, init, mode, "x")
        parts = [run.feed(c) for c, _ in iter_chunks(lg.with_(truth=None), 777)]
        r = concat(parts, Result)
        for f in ("lat", "vel", "quat", "bias_gyro", "sigma", "p_update"):
            assert np.array_equal(getattr(ref, f), getattr(r, f)), (mode, f)
        for k in ("imu_errors", "imu_rates"):
            assert np.array_equal(ref.extra[k], r.extra[k]), (mode, k)


def test_fifteen_states_unchanged_by_the_key(f8):
    """states = 15 (the default) is the filter of before: the same numbers with and without the key,
    and the physical preset's tables are the same."""
    a = physical_tuning(f8.meta, f8.imu)
    assert physical_tuning(f8.meta, f8.imu, states=15) == a
    doc0, _ = config.resolve(None, {}, None, a)
    cfg0 = config.to_si(doc0)
    cfg1 = _cfg(f8, 15)
    r0 = run_filter(f8, cfg0, initial_state(f8, cfg0, None), "closed", "x")
    r1 = run_filter(f8, cfg1, initial_state(f8, cfg1, None), "closed", "x")
    assert np.array_equal(r0.lat, r1.lat) and np.array_equal(r0.sigma, r1.sigma) and r1.extra is None


def test_physical_preset_maps_the_sensor_model(f8):
    spec = f8.meta["imu_error_spec"]
    t15 = physical_tuning(f8.meta, f8.imu, states=15)["imu"]
    t21 = physical_tuning(f8.meta, f8.imu, states=21)["imu"]
    t27 = physical_tuning(f8.meta, f8.imu, states=27)["imu"]
    assert "gyro_scale_factor" not in t15
    assert np.allclose(t21["gyro_scale_factor"], spec["gyro_scale_factor"])
    assert np.allclose(t27["accel_misalignment"], spec["accel_misalignment"])
    # what is estimated is no longer folded into the bias sigmas: they shrink from 15 to 21 to 27
    # (with 27 on the gyro x and y axes only: the z gyro's row of M_g is not estimated)
    g = [np.asarray(t["gyro_turn_on_bias"], float) for t in (t15, t21, t27)]
    assert np.all(g[0] > g[1]) and np.all(g[1][:2] > g[2][:2]) and g[1][2] == g[2][2]
    cfg = _cfg(f8, 27)
    assert cfg.states == 27
    np.testing.assert_allclose(cfg.sigma_imu0[:3], np.asarray(spec["gyro_scale_factor"]) * 1e-6)


def test_states_key_is_validated():
    with pytest.raises(ConfigError, match="filter.states"):
        config.resolve(None, {"filter": {"states": 18}})
    with pytest.raises(ConfigError, match="imu.gyro_scale_factor"):
        config.to_si(config.resolve(None, {"filter": {"states": 21}, "imu": {"gyro_scale_factor": 0.0}})[0])
    doc, _ = config.resolve(None, {"filter": {"states": 27}})
    assert "states = 27" in config.to_toml(doc)


def test_smoother_refuses_more_states_aiding_takes_them(f8):
    cfg = _cfg(f8, 21)
    init = initial_state(f8, cfg, None)
    with pytest.raises(UsageError, match="states = 21"):
        run_filter(f8, cfg, init, "closed", "x", store={"ck_every": 10, "alloc": np.zeros})
    # the aiding updates take the scale-factor states (their H columns: tests/test_aiding_models.py)
    acfg = dataclasses.replace(cfg.aiding, sources=("zupt",))
    res = run_filter(f8, dataclasses.replace(cfg, aiding=acfg), init, "closed", "x")
    assert res.meta["states"] == 21 and res.extra["imu_errors"].shape == (len(res.t), 6)
    assert res.meta["aiding"]["summary"]["zupt"]["updates"] >= 0


def test_export_has_the_imu_states(f8, tmp_path):
    """The 27-state filter's export: every column of the spec, the scale factors in ppm and the
    misalignments in mrad with their sigmas, as the result holds them."""
    from insgps_cli import export as ex

    cfg = _cfg(f8, 27)
    res = run_filter(f8, cfg, initial_state(f8, cfg, None), "closed", "ekf-closed")
    _, cols = ex.solution_columns(res, f8)
    assert set(cols) == set(ex.column_names()) - {"time"}
    np.testing.assert_allclose(cols["scale_gyro_z"], res.extra["imu_errors"][:, 2] * 1e6, rtol=1e-15)
    np.testing.assert_allclose(cols["sigma_misalign_accel_zy"], res.sigma[:, 26] * 1e3, rtol=1e-15)


def test_attitude_reset_key_changes_the_closed_loop_only(f8):
    """[filter] attitude_reset = rotate (default) | jacobian | none moves ekf-closed's covariance (the
    reset's effect on P, checked against scipy's rotations in test_error_model.py) and nothing of
    ekf-open; the replaced key reset_jacobian says what replaces it; a bad value names the choices."""
    out = {}
    for mode in ("rotate", "jacobian", "none"):
        doc, _ = config.resolve(None, {"filter": {"attitude_reset": mode}}, None, physical_tuning(f8.meta, f8.imu))
        cfg = config.to_si(doc)
        assert cfg.attitude_reset == mode
        init = initial_state(f8, cfg, None)
        out[mode] = [run_filter(f8, cfg, init, m, "x") for m in ("closed", "open")]
    for a, b in (("rotate", "jacobian"), ("rotate", "none"), ("jacobian", "none")):
        assert not np.array_equal(out[a][0].sigma, out[b][0].sigma)
        assert np.array_equal(out[a][1].sigma, out[b][1].sigma)
    assert config.to_si(config.resolve(None)[0]).attitude_reset == "rotate"
    with pytest.raises(ConfigError, match='attitude_reset: "jacobian"'):
        config.resolve(None, {"filter": {"reset_jacobian": True}}, None, None)
    with pytest.raises(ConfigError, match="rotate, jacobian, none"):
        config.resolve(None, {"filter": {"attitude_reset": "half"}}, None, None)