"""Tests of the IMU error model (insgps_cli.sim.sensors): SPEC §5.2, §7.4."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from insgps_cli.errors import ConfigError, UsageError
from insgps_cli.sim import sensors as S


def _static(n, dt):
    """Ideal static record: zero rotation rate, 1 g up on body z, increments = rate·dt."""
    t = np.arange(n) * dt
    gyro = np.zeros((n, 3))
    accel = np.zeros((n, 3))
    accel[:, 2] = -9.80665
    return t, gyro, accel, gyro * dt, accel * dt


def _moving(n, dt, seed=0):
    """Ideal non-trivial rates (constant per sample) with increments exactly rate·dt."""
    r = np.random.default_rng(seed)
    t = np.arange(n) * dt
    gyro = r.normal(0.0, 0.5, (n, 3))
    accel = r.normal(0.0, 3.0, (n, 3)) + [0.0, 0.0, -9.8]
    return t, gyro, accel, gyro * dt, accel * dt


def _run(spec, data, seed=1):
    return S.apply_imu_errors(*data, spec.to_si(), np.random.default_rng(seed))


# --- units -----------------------------------------------------------------------------------
def test_unit_conversions():
    assert S.DEG_PER_SQRT_H == pytest.approx(2.9088821e-4, rel=1e-7)
    assert S.MG == pytest.approx(9.80665e-3, rel=1e-15)
    assert S.DEG_PER_H == pytest.approx(4.8481368e-6, rel=1e-7)
    m = S.ImuErrorSpec(gyro_arw=1.0, gyro_bias_instability=1.0, gyro_rrw=1.0, gyro_turn_on_bias=1.0,
                       gyro_scale_factor=1.0, gyro_misalignment=1.0, accel_vrw=1.0, accel_bias_instability=1.0,
                       accel_bias_random_walk=1.0, accel_turn_on_bias=1.0, accel_scale_factor=1.0,
                       accel_misalignment=1.0).to_si()
    np.testing.assert_allclose(np.sqrt(m.gyro_psd), 2.9088821e-4, rtol=1e-7)          # rad/√s
    np.testing.assert_allclose(m.gyro_gm_sigma, math.radians(1) / 3600, rtol=1e-12)   # rad/s
    np.testing.assert_allclose(m.gyro_turn_on_sigma, 4.8481368e-6, rtol=1e-7)
    np.testing.assert_allclose(np.sqrt(m.gyro_rw_psd), math.radians(1) / 3600 / 60, rtol=1e-12)
    np.testing.assert_allclose(np.sqrt(m.accel_psd), 1 / 60, rtol=1e-12)              # m/s/√s
    np.testing.assert_allclose(m.accel_gm_sigma, 9.80665e-3, rtol=1e-15)
    np.testing.assert_allclose(m.accel_turn_on_sigma, 9.80665e-3, rtol=1e-15)
    np.testing.assert_allclose(np.sqrt(m.accel_rw_psd), 1 / 216000, rtol=1e-12)
    np.testing.assert_allclose(m.gyro_scale_sigma, 1e-6)
    np.testing.assert_allclose(m.accel_misalign_sigma, 1e-3)


def test_per_axis_values_are_kept_per_axis():
    m = S.ImuErrorSpec(gyro_arw=[1.0, 2.0, 3.0], accel_bias_tau=(10, 20, 30)).to_si()
    np.testing.assert_allclose(np.sqrt(m.gyro_psd) / S.DEG_PER_SQRT_H, [1, 2, 3])
    np.testing.assert_allclose(m.accel_gm_tau, [10, 20, 30])


# --- ideal -----------------------------------------------------------------------------------
def test_ideal_is_bit_exact_and_advances_rng_by_one_draw():
    data = _moving(1000, 0.01)
    rng = np.random.default_rng(5)
    r = S.apply_imu_errors(*data, S.get_preset("ideal").to_si(), rng)
    for got, want in zip((r.gyro, r.accel, r.dtheta, r.dv), data[1:]):
        assert got.tobytes() == want.tobytes()
        assert got is not want
    assert not r.bias_gyro.any() and not r.bias_accel.any()
    assert not r.misalign_gyro.any() and not r.scale_accel.any()
    ref = np.random.default_rng(5)
    ref.integers(0, 2 ** 63 - 1)
    assert rng.random() == ref.random()


# --- white noise -----------------------------------------------------------------------------
def test_white_noise_rate_and_increment_sigma():
    dt = 1 / 200
    n = 200 * 7200                                # 2 h at 200 Hz
    data = _static(n, dt)
    spec = S.ImuErrorSpec(gyro_arw=0.3, accel_vrw=0.1)
    r = _run(spec, data)
    q_g = (0.3 * math.pi / 180 / 60) ** 2
    q_a = (0.1 / 60) ** 2
    eg = r.gyro - data[1]
    ea = r.accel - data[2]
    np.testing.assert_allclose(eg.std(axis=0), math.sqrt(q_g / dt), rtol=0.01)
    np.testing.assert_allclose(ea.std(axis=0), math.sqrt(q_a / dt), rtol=0.01)
    np.testing.assert_allclose((r.dtheta - data[3]).std(axis=0), math.sqrt(q_g * dt), rtol=0.01)
    np.testing.assert_allclose((r.dv - data[4]).std(axis=0), math.sqrt(q_a * dt), rtol=0.01)
    # same realisation on rates and increments
    np.testing.assert_allclose(r.dtheta - data[3], eg * dt, rtol=1e-9, atol=1e-18)
    # Allan-type check: 1-s averages of the rate noise have σ = sqrt(q / 1 s) = ARW in rad/√s
    m1 = eg.reshape(-1, 200, 3).mean(axis=1)
    np.testing.assert_allclose(m1.std(axis=0), math.sqrt(q_g), rtol=0.05)
    assert not r.bias_gyro.any()                  # white noise is not bias


# --- Gauss-Markov ----------------------------------------------------------------------------
@pytest.mark.parametrize("jitter", [False, True])
def test_gauss_markov_sigma_and_correlation_time(jitter):
    dt, tau, n = 0.01, 1.0, 600_000                # 6000 correlation times
    t = np.arange(n) * dt
    if jitter:                                     # non-uniform steps take the block-wise path
        t = np.cumsum(np.random.default_rng(3).uniform(0.5 * dt, 1.5 * dt, n))
    z = np.zeros((n, 3))
    spec = S.ImuErrorSpec(gyro_bias_instability=100.0, gyro_bias_tau=tau,
                          accel_bias_instability=2.0, accel_bias_tau=tau)
    r = S.apply_imu_errors(t, z, z, z, z, spec.to_si(), np.random.default_rng(11))
    sig_g = 100.0 * math.pi / 180 / 3600
    np.testing.assert_allclose(r.bias_gyro.std(axis=0), sig_g, rtol=0.05)
    np.testing.assert_allclose(r.bias_accel.std(axis=0), 2.0 * 9.80665e-3, rtol=0.05)
    lag = int(round(tau / dt))
    for b in (r.bias_gyro, r.bias_accel):
        b = b - b.mean(axis=0)
        rho = (b[lag:] * b[:-lag]).mean(axis=0) / (b * b).mean(axis=0)
        np.testing.assert_allclose(rho, math.exp(-1.0), atol=0.03)
    np.testing.assert_array_equal(r.gyro, r.bias_gyro)   # rates get exactly the bias here


def test_gauss_markov_numerical_stability_long_block_path():
    # τ much shorter than the record and non-uniform steps: many blocks, no overflow, stationary σ
    n = 200_000
    t = np.cumsum(np.random.default_rng(0).uniform(0.004, 0.006, n))
    z = np.zeros((n, 3))
    spec = S.ImuErrorSpec(gyro_bias_instability=10.0, gyro_bias_tau=0.05)
    r = S.apply_imu_errors(t, z, z, z, z, spec.to_si(), np.random.default_rng(2))
    assert np.all(np.isfinite(r.bias_gyro))
    np.testing.assert_allclose(r.bias_gyro.std(axis=0), 10.0 * S.DEG_PER_H, rtol=0.05)


def test_bias_random_walk_step_sigma():
    dt, n = 0.01, 400_000
    data = _static(n, dt)
    r = _run(S.ImuErrorSpec(gyro_rrw=50.0, accel_bias_random_walk=2.0), data)
    q = (50.0 * S.DEG_PER_H_PER_SQRT_H) ** 2
    np.testing.assert_allclose(np.diff(r.bias_gyro, axis=0).std(axis=0), math.sqrt(q * dt), rtol=0.02)
    qa = (2.0 * S.MPS_PER_H_PER_SQRT_H) ** 2
    np.testing.assert_allclose(np.diff(r.bias_accel, axis=0).std(axis=0), math.sqrt(qa * dt), rtol=0.02)


def test_turn_on_bias_is_constant_and_has_the_right_spread():
    data = _static(3, 0.01)
    spec = S.ImuErrorSpec(gyro_turn_on_bias=360.0, accel_turn_on_bias=5.0).to_si()
    draws = []
    for seed in range(1500):
        r = S.apply_imu_errors(*data, spec, np.random.default_rng(seed))
        assert np.all(r.bias_gyro == r.bias_gyro[0])
        draws.append(np.concatenate([r.bias_gyro[0] / (360 * S.DEG_PER_H), r.bias_accel[0] / (5 * S.MG)]))
    draws = np.array(draws)
    np.testing.assert_allclose(draws.std(axis=0), 1.0, rtol=0.07)
    np.testing.assert_allclose(draws.mean(axis=0), 0.0, atol=0.1)


# --- [T] biases ------------------------------------------------------------------------------
def test_thesis_constant_mode():
    spec = S.get_preset("thesis")
    assert spec.thesis_bias_mode == "constant"
    m = spec.to_si()
    assert not m.gyro_psd.any() and not m.accel_psd.any()          # no white noise in [T]
    data = _moving(500, 0.01)
    r = S.apply_imu_errors(*data, m, np.random.default_rng(4))
    assert np.all(r.bias_accel == r.bias_accel[0]) and np.all(r.bias_gyro == r.bias_gyro[0])
    assert np.all((r.bias_accel >= 0) & (r.bias_accel < 0.1))
    assert np.all((r.bias_gyro >= 0) & (r.bias_gyro < 0.01))
    np.testing.assert_allclose(r.accel - data[2], r.bias_accel, atol=1e-12)
    np.testing.assert_allclose(r.dtheta - data[3], r.bias_gyro * 0.01, atol=1e-15)
    # across runs: U[0, bound)
    b = np.array([S.apply_imu_errors(*_static(2, 0.01), m, np.random.default_rng(s)).bias_accel[0]
                  for s in range(3000)])
    np.testing.assert_allclose(b.mean(axis=0), 0.05, atol=0.003)
    np.testing.assert_allclose(b.std(axis=0), 0.1 / math.sqrt(12), rtol=0.05)


def test_thesis_per_sample_mode():
    spec = dataclasses.replace(S.get_preset("thesis"), thesis_bias_mode="per_sample")
    dt = 0.01
    data = _static(200_000, dt)
    r = _run(spec, data, seed=8)
    ea = r.accel - data[2]
    eg = r.gyro - data[1]
    np.testing.assert_allclose(ea.mean(axis=0), 0.05, atol=0.001)
    np.testing.assert_allclose(ea.std(axis=0), 0.1 / math.sqrt(12), rtol=0.02)
    np.testing.assert_allclose(eg.mean(axis=0), 0.005, atol=0.0001)
    np.testing.assert_allclose(eg.std(axis=0), 0.01 / math.sqrt(12), rtol=0.02)
    assert ea.min() >= 0 and ea.max() < 0.1
    # the bias series is the mean the filter can estimate; increments get the same draws · dt
    np.testing.assert_allclose(r.bias_accel, 0.05)
    np.testing.assert_allclose(r.dv - data[4], ea * dt, rtol=1e-9, atol=1e-15)
    # and it is really white (no correlation between neighbours)
    e = ea - ea.mean(axis=0)
    rho1 = (e[1:] * e[:-1]).mean(axis=0) / (e * e).mean(axis=0)
    assert np.all(np.abs(rho1) < 0.01)


# --- determinism, consistency, scale / misalignment ------------------------------------------
def test_same_seed_identical_and_different_seed_different():
    data = _moving(2000, 0.01)
    spec = S.get_preset("consumer")
    a, b, c = _run(spec, data, 7), _run(spec, data, 7), _run(spec, data, 8)
    for f in ("gyro", "accel", "dtheta", "dv", "bias_gyro", "bias_accel", "scale_gyro", "misalign_accel"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
        assert not np.array_equal(getattr(a, f), getattr(c, f))


def test_sources_have_independent_streams():
    data = _static(5000, 0.01)
    base = S.ImuErrorSpec(gyro_bias_instability=10.0, gyro_bias_tau=100.0)
    a = _run(base, data, 3)
    b = _run(dataclasses.replace(base, gyro_arw=0.5, accel_vrw=0.1), data, 3)
    np.testing.assert_array_equal(a.bias_gyro, b.bias_gyro)     # adding white noise keeps the bias draw
    assert not np.array_equal(a.gyro, b.gyro)


def test_rates_and_increments_get_consistent_errors():
    dt = 0.005
    data = _moving(100_000, dt)
    r = _run(S.get_preset("tactical"), data, seed=21)
    # remove the deterministic gain, the remaining additive error of increments is rate error · dt
    e_rate = r.gyro - data[1] @ r.gain_gyro.T
    e_inc = r.dtheta - data[3] @ r.gain_gyro.T
    # they differ only by (interval-average bias − end-point bias), a GM step: tiny vs the bias
    diff = e_inc / dt - e_rate
    assert np.max(np.abs(diff)) < 1e-3 * np.max(np.abs(r.bias_gyro))
    np.testing.assert_allclose(np.mean(e_rate, axis=0), np.mean(r.bias_gyro, axis=0),
                               atol=4 * math.sqrt((0.1 * S.DEG_PER_SQRT_H) ** 2 / dt / len(data[0])))
    ea_rate = r.accel - data[2] @ r.gain_accel.T
    ea_inc = r.dv - data[4] @ r.gain_accel.T
    assert np.max(np.abs(ea_inc / dt - ea_rate)) < 1e-3 * np.max(np.abs(r.bias_accel))


def test_scale_factor_and_misalignment_form():
    data = _moving(1000, 0.01)
    spec = S.ImuErrorSpec(gyro_scale_factor=1000.0, gyro_misalignment=2.0,
                          accel_scale_factor=[100.0, 200.0, 300.0], accel_misalignment=1.0)
    r = _run(spec, data, 9)
    assert np.all(np.diag(r.misalign_gyro) == 0) and np.count_nonzero(r.misalign_gyro) == 6
    np.testing.assert_allclose(r.gyro, data[1] @ r.gain_gyro.T, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(r.dtheta, data[3] @ r.gain_gyro.T, rtol=1e-12, atol=1e-17)
    np.testing.assert_allclose(r.dv, data[4] @ r.gain_accel.T, rtol=1e-12, atol=1e-15)
    assert not r.bias_gyro.any()
    # the drawn values have the configured spread (many runs)
    m = spec.to_si()
    m = dataclasses.replace(spec, accel_misalignment=[1.0, 2.0, 3.0]).to_si()
    sg, ma, mg = [], [], []
    for s in range(1500):
        rr = S.apply_imu_errors(*_static(2, 0.01), m, np.random.default_rng(s))
        sg.append(rr.scale_accel)
        ma.append(rr.misalign_accel[[0, 0, 1, 1, 2, 2], [1, 2, 0, 2, 0, 1]])
        mg.append(rr.misalign_gyro[[0, 0, 1, 1, 2, 2], [1, 2, 0, 2, 0, 1]])
    np.testing.assert_allclose(np.std(sg, axis=0), [100e-6, 200e-6, 300e-6], rtol=0.07)
    np.testing.assert_allclose(np.std(mg, axis=0), 2e-3, rtol=0.07)
    # row i (sensing axis i) uses the misalignment σ of axis i
    np.testing.assert_allclose(np.std(ma, axis=0), [1e-3, 1e-3, 2e-3, 2e-3, 3e-3, 3e-3], rtol=0.07)


def test_first_interval_uses_nominal_step_or_dt0():
    data = _static(10, 0.01)
    spec = S.ImuErrorSpec(accel_vrw=0.1).to_si()
    r = S.apply_imu_errors(*data, spec, np.random.default_rng(0))
    e = r.dv - data[4]
    np.testing.assert_allclose(e, (r.accel - data[2]) * 0.01, atol=1e-15)
    with pytest.raises(ValueError):
        S.apply_imu_errors(*_static(1, 0.01), spec, np.random.default_rng(0))
    one = S.apply_imu_errors(*_static(1, 0.01), spec, np.random.default_rng(0), dt0=0.01)
    assert one.gyro.shape == (1, 3)


def test_bad_inputs():
    t, g, a, dth, dv = _static(10, 0.01)
    m = S.get_preset("consumer").to_si()
    with pytest.raises(ValueError):
        S.apply_imu_errors(t, g[:5], a, dth, dv, m, np.random.default_rng(0))
    with pytest.raises(ValueError):
        S.apply_imu_errors(t[::-1], g, a, dth, dv, m, np.random.default_rng(0))


# --- presets and configuration ---------------------------------------------------------------
def test_presets_exist_and_are_ordered_by_grade():
    assert set(S.PRESETS) == {"ideal", "thesis", "consumer", "tactical", "navigation"}
    assert S.get_preset("ideal").to_si().is_ideal
    assert not S.get_preset("thesis").to_si().is_ideal
    arw = [S.get_preset(n).to_si().gyro_psd[0] for n in ("consumer", "tactical", "navigation")]
    bi = [S.get_preset(n).to_si().accel_gm_sigma[0] for n in ("consumer", "tactical", "navigation")]
    assert arw[0] > arw[1] > arw[2] > 0
    assert bi[0] > bi[1] > bi[2] > 0
    t = S.get_preset("tactical")
    assert t.gyro_arw == 0.1 and t.gyro_bias_instability == 1.0 and t.accel_turn_on_bias == 1.0


def test_unknown_preset_lists_names():
    with pytest.raises(UsageError) as exc:
        S.get_preset("hg1700")
    msg = str(exc.value)
    for name in S.PRESETS:
        assert name in msg


def test_spec_from_mapping_nested_flat_and_preset():
    spec = S.spec_from_mapping({"preset": "tactical", "gyro": {"arw": 0.2, "bias_instability": [1, 2, 3]},
                                "accel_vrw": 0.06, "thesis_bias_mode": "none"})
    assert spec.gyro_arw == 0.2 and spec.gyro_bias_instability == (1.0, 2.0, 3.0)
    assert spec.accel_vrw == 0.06
    assert spec.accel_turn_on_bias == S.PRESETS["tactical"].accel_turn_on_bias   # kept from the preset
    assert spec.thesis_bias_mode is None
    assert S.spec_from_mapping({"preset": "thesis", "thesis_bias_mode": "per_sample"}).thesis_bias_mode == "per_sample"
    assert S.spec_from_mapping({}) == S.ImuErrorSpec()


@pytest.mark.parametrize("mapping, key", [
    ({"gyro": {"arw_typo": 1.0}}, "imu.gyro.arw_typo"),
    ({"gyroscope": {}}, "imu.gyroscope"),
    ({"gyro": {"arw": -0.1}}, "imu.gyro.arw"),
    ({"accel_vrw": "0.1"}, "imu.accel_vrw"),
    ({"accel": {"bias_instability": True}}, "imu.accel.bias_instability"),
    ({"accel": {"bias_tau": 0.0}}, "imu.accel.bias_tau"),
    ({"gyro": {"scale_factor": [1, 2]}}, "imu.gyro.scale_factor"),
    ({"gyro": {"misalignment": float("inf")}}, "imu.gyro.misalignment"),
    ({"thesis_bias_mode": "sometimes"}, "imu.thesis_bias_mode"),
    ({"preset": "nope"}, "imu.preset"),
])
def test_spec_from_mapping_errors_name_the_key(mapping, key):
    with pytest.raises(ConfigError) as exc:
        S.spec_from_mapping(mapping, "sim.toml", section="imu")
    assert exc.value.key == key
    assert "sim.toml" in str(exc.value) and key in str(exc.value)


def test_spec_validation_on_direct_construction():
    with pytest.raises(ValueError):
        S.ImuErrorSpec(gyro_arw=-1.0)
    with pytest.raises(ValueError):
        S.ImuErrorSpec(thesis_bias_mode="always")
    assert S.ImuErrorSpec(gyro_bias_tau=math.inf).gyro_bias_tau == math.inf
