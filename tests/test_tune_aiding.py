"""`insgps tune --aiding`: the aiding updates' likelihood against its formula written out, and the
tuning of the [aiding] sigmas on a generated car whose sideslip, suspension and odometer noise are known
(the generator's VehicleMotionSpec / OdometerSpec)."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from insgps_cli import config as cfgmod
from insgps_cli import tune


def test_aiding_likelihood_is_its_formula():
    from scipy.stats import chi2

    rec = {"nhc": {"nu": np.array([[0.01, -0.02], [0.5, 0.0]]), "s": np.array([[1e-4, 4e-4], [1e-4, 4e-4]]),
                   "accepted": np.array([True, False]), "dof": 2},
           "odometer": {"nu": np.array([[0.03]]), "s": np.array([[0.0025]]), "accepted": np.array([True]), "dof": 1}}
    v, n = tune.aiding_neg2_loglik(rec)
    want = 0.0
    for r in rec.values():
        for nu, s in zip(r["nu"], r["s"]):
            want += min(float(np.sum(nu ** 2 / s)), chi2.ppf(tune.GATE_CAP, len(nu))) + float(np.sum(np.log(s))) \
                + len(nu) * math.log(2 * math.pi)
    assert v == pytest.approx(want, rel=1e-12) and n == 3
    assert tune.aiding_params({"aiding": {"sources": "odometer,nhc"}}) == ("nhc_sigma_lateral", "nhc_sigma_vertical",
                                                                          "odometer_sigma")
    assert tune.aiding_params({"aiding": {"sources": ""}}) == ()


def _car(duration):
    from insgps_cli.sim.generate import VehicleMotionSpec
    from insgps_cli.sim.setup import build_generation

    setup = build_generation("car", preset="consumer", duration=duration, no_mag=True)
    setup = dataclasses.replace(setup, motion_spec=VehicleMotionSpec(sigma_lateral=0.05, sigma_vertical=0.03))
    return setup.generate(1)


def test_tune_recovers_the_generated_cars_aiding_noise():
    """Sideslip 0.05 m/s and suspension 0.03 m/s (white at the NHC rate), odometer 0.05 m/s: from a start
    of 0.2 / 0.2 / 0.2 m/s the tuned sigmas land within 25 % of them (measured on 120 s: 0.0497, 0.0300,
    0.0495; the 600 s figures: bench/bench_tune.py --aiding)."""
    from insgps_cli.sim.generate import physical_tuning

    log = _car(120.0)
    phys = physical_tuning(log.meta, log.imu)
    truth = phys["aiding"]
    assert truth["nhc_sigma_lateral"] == 0.05 and truth["odometer_sigma"] == 0.05
    user = {"imu": {k: phys["imu"][k] for k in ("gyro_turn_on_bias", "accel_turn_on_bias")},
            "aiding": {"sources": "nhc,odometer", "nhc_sigma_lateral": 0.2, "nhc_sigma_vertical": 0.2,
                       "odometer_sigma": 0.2}}
    base = cfgmod.resolve("default", user, None, phys)[0]
    res = tune.tune(log, base, max_evals=60, scan=False)
    got = res.doc["aiding"]
    assert res.params[-3:] == ("nhc_sigma_lateral", "nhc_sigma_vertical", "odometer_sigma")
    for k in ("nhc_sigma_lateral", "nhc_sigma_vertical", "odometer_sigma"):
        assert got[k] == pytest.approx(truth[k], rel=0.25), (k, got, truth)
    assert res.neg2ll < res.neg2ll_start


def test_command_tunes_the_aiding_sigmas(tmp_path):
    from insgps_cli.io import write_log

    path = str(tmp_path / "car")
    write_log(_car(60.0), path)
    out = tmp_path / "t.toml"
    p = subprocess.run([sys.executable, "-m", "insgps_cli.cli", "tune", path, "-o", str(out), "--aiding", "nhc,zupt",
                        "--max-evals", "4", "--no-scan", "--progress", "never"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    doc = tomllib.loads(out.read_text())
    assert doc["aiding"]["sources"] == "nhc,zupt" and doc["filter"]["states"] == 15
    text = out.read_text()
    assert "aiding.nhc_sigma_lateral" in text and "aiding.zupt_sigma" in text and "nhc_sigma_vertical x" in p.stdout
    assert "NIS as the replay reports it" in p.stdout and "GNSS velocity delay 0" in p.stdout
    p = subprocess.run([sys.executable, "-m", "insgps_cli.cli", "replay", path, "--config", str(out), "--no-recording",
                        "-e", "ekf-closed"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    p = subprocess.run([sys.executable, "-m", "insgps_cli.cli", "tune", path, "-o", str(out), "--aiding", "nhc",
                        "--states", "21", "--force"], capture_output=True, text=True)
    assert p.returncode != 0 and "15-state" in p.stderr and "Traceback" not in p.stderr
