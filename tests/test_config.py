"""Tuning configuration: SI conversion, the thesis preset of SPEC §7.5, key-named errors, docs."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from insgps_cli import config
from insgps_cli.errors import ConfigError, UsageError

ROOT = Path(__file__).resolve().parents[1]


def test_datasheet_units_to_si():
    doc, _ = config.resolve("default", {"imu": {"arw": 0.1, "vrw": 0.06, "gyro_bias_instability": 1.0,
                                                "gyro_bias_tau": 3600.0, "accel_bias_instability": 0.05,
                                                "accel_bias_tau": 100.0, "gyro_turn_on_bias": 3.0,
                                                "accel_turn_on_bias": 1.0}})
    c = config.to_si(doc)
    np.testing.assert_allclose(c.q_gyro, (0.1 * math.pi / 180 / 60) ** 2)      # rad^2/s
    np.testing.assert_allclose(c.q_accel, (0.06 / 60) ** 2)                   # m^2/s^3
    np.testing.assert_allclose(c.q_bias_gyro, 2 * (math.pi / 180 / 3600) ** 2 / 3600.0)
    np.testing.assert_allclose(c.q_bias_accel, 2 * (0.05 * 9.80665e-3) ** 2 / 100.0)
    # P0 bias sigma combines turn-on and instability
    np.testing.assert_allclose(c.sigma0[12:15], math.hypot(3.0, 1.0) * math.pi / 180 / 3600)
    np.testing.assert_allclose(c.sigma0[9:12], math.hypot(1.0, 0.05) * 9.80665e-3)


def test_random_walk_bias_with_infinite_tau():
    doc, _ = config.resolve("default", {"imu": {"gyro_bias_tau": math.inf, "gyro_bias_rw": 0.1}})
    c = config.to_si(doc)
    assert np.all(np.isinf(c.tau_gyro))
    np.testing.assert_allclose(c.q_bias_gyro, (0.1 * math.pi / 180 / 3600 / 60) ** 2)


def test_thesis_preset_is_spec_7_5():
    c = config.to_si(config.resolve("thesis")[0])
    np.testing.assert_allclose(c.q_accel, [1e-1, 1e-1, 1e-3])
    np.testing.assert_allclose(c.q_gyro, [1e-3, 1e-5, 1e-3])
    np.testing.assert_allclose(c.q_bias_accel, [1e-6, 1e-4, 1e-5])
    np.testing.assert_allclose(c.q_bias_gyro, [1e-5, 1e-4, 1e-6])
    np.testing.assert_allclose(c.tau_accel, 10.0)
    np.testing.assert_allclose(c.tau_gyro, 100.0)
    np.testing.assert_allclose(c.gps_sigma_pos, 0.1)
    np.testing.assert_allclose(c.gps_sigma_vel, 0.1)
    # SPEC §5.7: biases drawn from U[0, B): estimate B/2, sigma B/sqrt(12)
    np.testing.assert_allclose(c.bias_accel0, 0.05, rtol=1e-12)
    np.testing.assert_allclose(c.bias_gyro0, 0.005, rtol=1e-12)
    np.testing.assert_allclose(c.sigma0[9:12], 0.1 / math.sqrt(12), rtol=1e-12)
    np.testing.assert_allclose(c.sigma0[12:15], 0.01 / math.sqrt(12), rtol=1e-12)
    assert not c.use_receiver_cov


@pytest.mark.parametrize("doc,key", [
    ({"imu": {"bogus": 1}}, "imu.bogus"),
    ({"nosection": {}}, "nosection"),
    ({"gps": {"gate_probability": 2.0}}, "gps.gate_probability"),
    ({"imu": {"arw": "abc"}}, "imu.arw"),
    ({"imu": {"arw": [1, 2]}}, "imu.arw"),
    ({"imu": {"vrw": -1.0}}, "imu.vrw"),
    ({"imu": {"gyro_bias_tau": 0.0}}, "imu.gyro_bias_tau"),
    ({"gps": {"use_velocity": 1}}, "gps.use_velocity"),
    ({"filter": {"q_discretization": "magic"}}, "filter.q_discretization"),
])
def test_bad_values_name_the_key(doc, key):
    with pytest.raises(ConfigError) as e:
        config.resolve("default", doc, "t.toml")
    assert e.value.key == key and key in str(e.value) and "t.toml" in str(e.value)


def test_physical_preset_needs_a_sensor_model():
    with pytest.raises(UsageError, match="physical"):
        config.resolve("physical", {}, None, None)
    with pytest.raises(UsageError, match="unknown tuning preset"):
        config.resolve("nosuch")


def test_toml_round_trip():
    import tomllib

    doc, _ = config.resolve("thesis", {"imu": {"gyro_bias_tau": math.inf}})
    back = tomllib.loads(config.to_toml(doc, "header"))
    assert config.validate(back) == config.validate(doc)


def test_config_doc_lists_every_key():
    text = (ROOT / "formats" / "config.md").read_text()
    for sec, tab in config.SCHEMA.items():
        for key in tab:
            assert f"`{sec}.{key}`" in text, f"formats/config.md does not document {sec}.{key}"
