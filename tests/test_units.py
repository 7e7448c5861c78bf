"""Values with their unit in the tuning TOML (insgps_cli/units.py, config.validate): conversions
against values computed by hand from the unit definitions, wrong dimensions refused naming the key."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from insgps_cli import config, units
from insgps_cli.errors import ConfigError

G0 = 9.80665
DEG = math.pi / 180


@pytest.mark.parametrize("text, unit, expected", [
    ("15 mGal", "mg", 15e-5 / (G0 * 1e-3)),               # 1 Gal = 1 cm/s^2; mg = milli-g
    ("50 ug", "mg", 0.05),
    ("50 µg", "m/s^2", 50e-6 * G0),
    ("0.1 deg/sqrt(h)", "deg/sqrt(h)", 0.1),
    ("0.1 deg/sqrt(h)", "rad/sqrt(s)", 0.1 * DEG / 60),        # sqrt(3600 s) = 60 sqrt(s)
    ("0.1 °/√h", "deg/sqrt(h)", 0.1),
    ("6 deg/h/sqrt(Hz)", "deg/sqrt(h)", 0.1),                 # deg/h/sqrt(Hz) = deg/sqrt(h) / 60
    ("0.003 m/s/sqrt(h)", "m/s/sqrt(h)", 0.003),
    ("0.003 m/s/sqrt(h)", "m/s^1.5", 0.003 / 60),
    ("100 ug/rtHz", "m/s/sqrt(h)", 100e-6 * G0 * 60),
    ("1 mrad", "deg", 1e-3 / DEG),
    ("1 mrad", "rad", 1e-3),
    ("3600 deg/h", "rad/s", DEG),
    ("1 deg/h/sqrt(h)", "rad/s^1.5", DEG / 3600 / 60),
    ("2 m/s/h/sqrt(h)", "m/s^2.5", 2 / 3600 / 60),
    ("45 uT", "T", 45e-6),
    ("0.45 G", "T", 0.45e-4),                                 # gauss, not gravity: symbols are case-sensitive
    ("300 ppm", "", 300e-6),
    ("99.99 %", "", 0.9999),
    ("2 h^-1", "1/s", 2 / 3600),
    ("1e-6 rad^2/s", "deg^2/h", 1e-6 / DEG ** 2 * 3600),
    ("inf s", "s", math.inf),
    ("0.25", "mg", 0.25),                                     # a bare number is already in the key's unit
])
def test_conversions_by_hand(text, unit, expected):
    assert units.convert(text, unit) == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("text, unit", [("1 m", "mg"), ("0.1 deg/h", "deg/sqrt(h)"), ("1 mg", "T"),
                                         ("1 mG", "mg"), ("1 Hz", "rad/s"), ("1 furlong", "m"), ("abc", "m"),
                                         ("1 sqrt(h", "s"), ("1 m^x", "m")])
def test_refused_with_one_line(text, unit):
    with pytest.raises(units.UnitError) as e:
        units.convert(text, unit)
    assert "\n" not in str(e.value)


def test_every_schema_unit_parses():
    for sec, tab in config.SCHEMA.items():
        for key, (kind, unit, _) in tab.items():
            units.parse_unit(unit)
            if unit and kind in ("vec", "num"):
                # a value written in the key's own unit converts to itself
                assert units.convert(f"2.5 {unit}", unit) == pytest.approx(2.5), f"{sec}.{key}"


def test_config_values_with_units_reach_si_once():
    user = {"imu": {"arw": "0.1 deg/sqrt(h)", "vrw": "0.003 m/s/sqrt(h)", "accel_bias_instability": "15 mGal",
                    "accel_bias_init": ["50 ug", 0.0, "-50 ug"], "gyro_bias_instability": "1 deg/h",
                    "gyro_bias_tau": "1 h", "gyro_turn_on_bias": "3 deg/h", "accel_turn_on_bias": "1 mg"},
            "init": {"sigma_att": "1 mrad", "sigma_pos": ["50 cm", "0.5 m", "500 mm"]},
            "ogg": {"mag_reference": ["18 uT", 0, "0.45 G"]}}
    doc, _ = config.resolve("default", user)
    assert doc["imu"]["accel_bias_instability"] == pytest.approx(15e-5 / (G0 * 1e-3))
    assert doc["imu"]["gyro_bias_tau"] == 3600.0
    c = config.to_si(doc)
    np.testing.assert_allclose(c.q_gyro, (0.1 * DEG / 60) ** 2)
    np.testing.assert_allclose(c.q_accel, (0.003 / 60) ** 2)
    np.testing.assert_allclose(c.bias_accel0, [50e-6 * G0, 0.0, -50e-6 * G0])
    np.testing.assert_allclose(c.q_bias_accel, 2 * 15e-5 ** 2 / 1000.0)       # default tau 1000 s
    np.testing.assert_allclose(c.q_bias_gyro, 2 * (DEG / 3600) ** 2 / 3600.0)
    np.testing.assert_allclose(c.sigma0[0:3], 0.5)
    np.testing.assert_allclose(c.sigma0[6:9], 1e-3)
    np.testing.assert_allclose(c.sigma0[9:12], math.hypot(G0 * 1e-3, 15e-5))
    np.testing.assert_allclose(c.ogg.mag_reference, [18e-6, 0.0, 45e-6])
    # bare numbers keep their meaning: the same table written without units
    bare = {"imu": {"arw": 0.1, "vrw": 0.003, "accel_bias_instability": 15e-5 / (G0 * 1e-3),
                    "accel_bias_init": [0.05, 0.0, -0.05], "gyro_bias_instability": 1.0, "gyro_bias_tau": 3600.0,
                    "gyro_turn_on_bias": 3.0, "accel_turn_on_bias": 1.0},
            "init": {"sigma_att": 1e-3 / DEG, "sigma_pos": 0.5}, "ogg": {"mag_reference": [18e-6, 0, 45e-6]}}
    c2 = config.to_si(config.resolve("default", bare)[0])
    for f in ("q_gyro", "q_accel", "bias_accel0", "q_bias_accel", "q_bias_gyro", "sigma0"):
        np.testing.assert_allclose(getattr(c, f), getattr(c2, f), rtol=1e-12, err_msg=f)


@pytest.mark.parametrize("doc, key, needle", [
    ({"imu": {"accel_bias_instability": "15 m"}}, "imu.accel_bias_instability", "mg"),
    ({"imu": {"arw": "0.1 deg/h"}}, "imu.arw", "deg/sqrt(h)"),
    ({"init": {"sigma_att": ["1 mrad", "1 m", 0]}}, "init.sigma_att", "deg"),
    ({"gps": {"gate_probability": "0.5 m"}}, "gps.gate_probability", "none"),
    ({"imu": {"vrw": "0.1 parsec"}}, "imu.vrw", "parsec"),
    ({"imu": {"vrw": "-0.1 m/s/sqrt(h)"}}, "imu.vrw", "negative"),
])
def test_wrong_units_name_the_key(doc, key, needle):
    with pytest.raises(ConfigError) as e:
        config.resolve("default", doc, "t.toml")
    msg = str(e.value)
    assert e.value.key == key and key in msg and "t.toml" in msg and needle in msg and "\n" not in msg


def test_print_config_states_units_and_si(tmp_path):
    import tomllib

    doc, _ = config.resolve("default", {"imu": {"arw": "0.1 deg/sqrt(h)", "accel_bias_instability": "15 mGal"}})
    text = config.to_toml(doc, "h")
    line = next(ln for ln in text.splitlines() if ln.startswith("arw ="))
    assert line.startswith("arw = 0.1 ") and "# deg/sqrt(h) = " in line and "rad s^-1/2" in line
    si = float(line.split("= ")[2].split()[0])
    assert si == pytest.approx(0.1 * DEG / 60, rel=1e-5)
    line = next(ln for ln in text.splitlines() if ln.startswith("accel_bias_instability ="))
    assert "# mg = 0.00015 m s^-2" in line
    assert config.validate(tomllib.loads(text)) == config.validate(doc)


def test_cli_unit_error_is_one_line(tmp_path):
    from insgps_cli.sim.setup import build_generation
    from insgps_cli.io import write_log

    log = build_generation("circle", preset="tactical", duration=3.0, imu_rate=50.0, no_mag=True).generate(1)
    write_log(log, str(tmp_path / "l.mcap"))
    (tmp_path / "bad.toml").write_text('[imu]\naccel_bias_instability = "15 deg"\n')
    p = subprocess.run([sys.executable, "-m", "insgps_cli.cli", "replay", "l.mcap", "--config", "bad.toml",
                        "--no-recording"], cwd=tmp_path, capture_output=True, text=True)
    assert p.returncode != 0 and "Traceback" not in p.stderr
    err = p.stderr.strip().splitlines()
    assert len(err) == 1 and "bad.toml" in err[0] and "imu.accel_bias_instability" in err[0], p.stderr
    (tmp_path / "ok.toml").write_text('[imu]\naccel_bias_instability = "15 mGal"\n')
    p = subprocess.run([sys.executable, "-m", "insgps_cli.cli", "replay", "l.mcap", "--config", "ok.toml",
                        "--print-config"], cwd=tmp_path, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert "accel_bias_instability = 0.01529574" in p.stdout and "# mg = 0.00015 m s^-2" in p.stdout
