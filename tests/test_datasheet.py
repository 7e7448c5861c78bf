"""`insgps datasheet`: a data sheet's ARW/VRW, bias instability, turn-on bias, scale factor and
misalignment -> the filter's [imu] keys, against conversions computed by hand; the Gauss–Markov
Allan-deviation peak against the Allan deviation of a simulated Gauss–Markov sequence."""

from __future__ import annotations

import math
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from insgps_cli import config
from insgps_cli.datasheet import datasheet_tuning, gm_allan_variance, gm_peak, read_sheet
from insgps_cli.errors import ConfigError

G0 = 9.80665
DEG_H = math.pi / 180 / 3600          # rad/s per deg/h


def _adev(y, dt, m):
    """Overlapping Allan deviation of rate samples y at averaging time m*dt (IEEE 952), by hand."""
    c = np.concatenate([[0.0], np.cumsum(y)]) * dt        # the integral
    n = len(c)
    d = c[2 * m:] - 2 * c[m:n - m] + c[:n - 2 * m]
    return math.sqrt(np.mean(d ** 2) / (2 * (m * dt) ** 2))


def test_gm_allan_closed_form_and_peak_against_a_simulated_sequence():
    x, ratio = gm_peak()
    assert x == pytest.approx(1.893, abs=2e-3) and ratio == pytest.approx(0.6174, abs=2e-4)
    # a long first-order Gauss-Markov sequence: sigma 1, Tc 20 samples
    rng = np.random.default_rng(7)
    tc, dt, n = 20.0, 1.0, 2_000_000
    a = math.exp(-dt / tc)
    w = rng.standard_normal(n) * math.sqrt(1 - a * a)
    from scipy.signal import lfilter

    y = lfilter([1.0], [1.0, -a], w)
    for m in (5, 20, 38, 100):
        assert _adev(y, dt, m) == pytest.approx(math.sqrt(gm_allan_variance(m * dt, 1.0, tc)), rel=0.03), m
    peak = max(_adev(y, dt, m) for m in range(30, 46))
    assert peak == pytest.approx(ratio, rel=0.03)


def test_conversions_by_hand():
    sheet = read_sheet({"gyro": {"arw": "0.15 deg/sqrt(h)", "bias_instability": "0.5 deg/h",
                                 "bias_instability_tau": "200 s", "turn_on_bias": "5 deg/h", "scale_factor": "500 ppm",
                                 "misalignment": "0.2 mrad", "rrw": "0.01 deg/h/sqrt(h)"},
                        "accel": {"vrw": "60 ug/rtHz", "bias_instability": "20 ug", "bias_tau": "1 h",
                                  "turn_on_bias": "2 mg", "scale_factor": 1000, "misalignment": 0.0}})
    tab, notes = datasheet_tuning(sheet, rms_rate=0.2, rms_force=G0)
    imu = tab["imu"]
    x, r = 1.8926, 0.61736         # peak of a GM's Allan deviation: tau / Tc and ADEV / sigma
    # white noise: ARW as it is; VRW 60 ug/sqrt(Hz) = 60e-6 g m/s^2/sqrt(Hz) = * 60 m/s/sqrt(h)
    assert imu["arw"] == pytest.approx(0.15)
    assert imu["vrw"] == pytest.approx(60e-6 * G0 * 60)
    # gyro: GM sigma = BI / 0.6174, Tc = 200 s / 1.893, carried as a random walk of PSD 2 sigma^2 / Tc;
    # in deg/h/sqrt(h): sqrt(2 sigma^2 / Tc) [deg/h/sqrt(s)] * 60 [sqrt(s)/sqrt(h)], with the sheet's RRW
    sig_g, tc_g = 0.5 / r, 200.0 / x
    assert imu["gyro_bias_rw"] == pytest.approx(math.hypot(0.01, math.sqrt(2 * sig_g ** 2 / tc_g) * 60), rel=2e-4)
    assert imu["gyro_bias_instability"] == 0.0 and math.isinf(imu["gyro_bias_tau"])
    # accel: sigma = 0.020 mg / 0.6174, Tc = 3600 s given; mg -> m/s^2, /s -> /h, 1/sqrt(s) -> 1/sqrt(h)
    sig_a = 0.020 / r * G0 * 1e-3
    assert imu["accel_bias_rw"] == pytest.approx(math.sqrt(2 * sig_a ** 2 / 3600.0) * 3600 * 60, rel=2e-4)
    # turn-on bias widened by scale factor and misalignment at the RMS rate / specific force
    sf_g = math.hypot(500e-6, 0.2e-3) * 0.2 / DEG_H                # deg/h
    assert imu["gyro_turn_on_bias"] == pytest.approx(math.hypot(5.0, sf_g))
    assert imu["accel_turn_on_bias"] == pytest.approx(math.hypot(2.0, 1000e-6 * G0 / (G0 * 1e-3)))
    assert any("Gauss-Markov sigma" in n for n in notes)
    # the table is a valid tuning and reaches the filter's SI model
    c = config.to_si(config.resolve("default", tab)[0])
    np.testing.assert_allclose(c.q_gyro, (0.15 * math.pi / 180 / 60) ** 2)
    np.testing.assert_allclose(c.q_bias_gyro, (0.01 * DEG_H / 60) ** 2 + 2 * (sig_g * DEG_H) ** 2 / tc_g, rtol=5e-4)
    np.testing.assert_allclose(c.sigma0[12:15], math.hypot(5.0, sf_g) * DEG_H)


def test_sigma_already_gauss_markov():
    sheet = read_sheet({"gyro": {"arw": 0.003, "bias_instability": 0.027, "bias_tau": "4 h"}})
    tab, notes = datasheet_tuning(sheet, sigma=True)
    assert not notes
    # KF-GINS's gbstd 0.027 deg/h, corrtime 4 h: sigma as it is
    assert tab["imu"]["gyro_bias_rw"] == pytest.approx(math.sqrt(2 * 0.027 ** 2 / (4 * 3600.0)) * 60)


@pytest.mark.parametrize("doc, key", [({"gyro": {"arw": "0.1 deg/h"}}, "gyro.arw"),
                                      ({"gyro": {"nonsense": 1}}, "gyro.nonsense"),
                                      ({"compass": {}}, "compass"),
                                      ({"accel": {"bias_tau": 10, "bias_instability_tau": 20}}, "accel.bias_tau"),
                                      ({"accel": {"vrw": -1}}, "accel.vrw")])
def test_bad_sheet_names_the_key(doc, key):
    with pytest.raises(ConfigError) as e:
        read_sheet(doc, "sheet.toml")
    assert e.value.key == key and "\n" not in str(e.value)


def test_cli(tmp_path):
    (tmp_path / "sheet.toml").write_text('[gyro]\narw = "0.15 deg/sqrt(h)"\nbias_instability = "0.5 deg/h"\n'
                                         '[accel]\nvrw = "0.05 m/s/sqrt(h)"\nturn_on_bias = "2 mg"\n')
    run = lambda *a: subprocess.run([sys.executable, "-m", "insgps_cli.cli", "datasheet", *a], cwd=tmp_path,  # noqa
                                    capture_output=True, text=True)
    p = run("sheet.toml", "--gyro-arw", "0.2", "-o", "t.toml")
    assert p.returncode == 0, p.stderr
    doc = tomllib.loads((tmp_path / "t.toml").read_text())
    assert doc["imu"]["arw"] == 0.2 and doc["imu"]["vrw"] == pytest.approx(0.05)     # the option overrides the file
    assert config.validate(doc)
    p = run("sheet.toml", "-o", "t.toml")
    assert p.returncode != 0 and "exists" in p.stderr
    p = run("--accel-turn-on-bias", "2 deg")
    assert p.returncode == 2 and "accel.turn_on_bias" in p.stderr and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
