"""`insgps tune` with the receiver's Gauss-Markov position error ([gps] error_model = "markov"): on a
log generated with a known error (sim/gnss.markov_position_error), the likelihood finds its sigma and
tau near the generator's, and the white part near the generator's white sigma; the command writes
the keys replay takes."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from insgps_cli import config as cfgmod
from insgps_cli import tune
from insgps_cli.sim import gnss, sensors
from insgps_cli.sim.generate import generate, physical_tuning
from insgps_cli.sim.trajectory import scenario

WHITE, SIG, TAU = (0.05, 0.05, 0.1), (0.3, 0.3, 0.5), (20.0, 20.0, 40.0)


def _log(duration=600.0, seed=3):
    spec = gnss.GpsSpec(rate=2.0, sigma_pos=WHITE, sigma_vel=(0.05,) * 3, markov_sigma=SIG, markov_tau=TAU)
    return generate(scenario("circle", duration=duration), imu_rate=50.0, imu_spec=sensors.get_preset("tactical"),
                    preset_name="tactical", gps_spec=spec, gps_preset="", mag_spec=None, seed=seed)


def _base(log, gps):
    phys = physical_tuning(log.meta, log.imu)
    user = {"imu": {k: phys["imu"][k] for k in ("gyro_turn_on_bias", "accel_turn_on_bias")}, "gps": gps}
    return cfgmod.resolve("default", user, None, phys)[0]


@pytest.fixture(scope="module")
def lg():
    return _log()


def _neg2ll(lg, doc):
    from insgps_cli.estimators.ekf import run_filter
    from insgps_cli.estimators.init import initial_state

    cfg = cfgmod.to_si(doc)
    return tune.innovation_neg2_loglik(run_filter(lg, cfg, initial_state(lg, cfg, None), "closed", "x").innovations)[0]


def test_tune_finds_the_generators_gauss_markov_error(lg):
    """What 10 minutes of fixes tell about the receiver's error: its driving PSD q = 2 sigma^2/tau (the
    variance of its change from fix to fix), not sigma and tau apart. With tau 20-40 s against a filter
    whose position state follows the slow part, the likelihood is flat along sigma^2/tau = const
    (measured: sigma 0.73 / 0.71 m, tau 136 / 85 s found, -2 ln L 0.5 below the generator's own
    values); q within 30 %, the white part within 10 %, the likelihood at least the generator's values'."""
    base = _base(lg, {"error_model": "markov"})
    res = tune.tune(lg, base, max_evals=150, scan=False, velocity_delay=0.0)
    assert res.params[-4:] == tune.GNSS_MARKOV_PARAMS
    gps = res.doc["gps"]
    assert gps["error_model"] == "markov" and gps["use_receiver_covariance"] is False
    q = 2 * np.asarray(gps["markov_sigma"]) ** 2 / np.asarray(gps["markov_tau"])
    np.testing.assert_allclose(q, 2 * np.asarray(SIG) ** 2 / np.asarray(TAU), rtol=0.3)
    np.testing.assert_allclose(gps["sigma_pos"], WHITE, rtol=0.1)
    doc = {k: dict(v) for k, v in base.items()}
    for sec, tab in res.doc.items():
        doc[sec].update(tab)
    cfgmod.validate(doc)
    truth = {k: dict(v) for k, v in doc.items()}
    truth["gps"].update(sigma_pos=list(WHITE), markov_sigma=list(SIG), markov_tau=list(TAU))
    assert _neg2ll(lg, doc) <= _neg2ll(lg, truth) + 4.0
    # against the white model's tuning of the same log: far more likely; the NIS in its band
    white = tune.tune(lg, _base(lg, {}), max_evals=80, scan=False, velocity_delay=0.0)
    assert res.neg2ll < white.neg2ll - 300, (res.neg2ll, white.neg2ll)
    lo, hi = res.nis_replay["band_time_mean"]
    assert lo < res.nis_replay["mean"] < hi, res.nis_replay
    assert cfgmod.to_si(doc).gnss_error_model == "markov"


def test_command_option_writes_the_keys(tmp_path):
    from insgps_cli.io import write_log

    path = str(tmp_path / "circle")
    write_log(_log(120.0), path)
    out = tmp_path / "tuned.toml"
    p = subprocess.run([sys.executable, "-m", "insgps_cli.cli", "tune", path, "-o", str(out), "--max-evals", "6",
                        "--states", "15", "--no-scan", "--progress", "never", "--gnss-error-model", "markov",
                        "--preset", "default"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    text = out.read_text()
    assert "gnss_markov_sigma_h x" in text and "gps.markov_sigma" in text
    doc = tomllib.loads(text)
    assert doc["gps"]["error_model"] == "markov" and len(doc["gps"]["markov_tau"]) == 3
    p = subprocess.run([sys.executable, "-m", "insgps_cli.cli", "replay", path, "--config", str(out), "--no-recording",
                        "-e", "ekf-closed"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    p = subprocess.run([sys.executable, "-m", "insgps_cli.cli", "replay", path, "--config", str(out), "--no-recording",
                        "-e", "ekf-rts"], capture_output=True, text=True)
    assert p.returncode != 0 and "error_model" in p.stderr and "Traceback" not in p.stderr


def test_white_tuning_is_unchanged_without_the_option(lg):
    """The white model's tuning does not see the new scales (the same parameters as before)."""
    short = dataclasses.replace(lg)
    res = tune.tune(short, _base(short, {}), max_evals=3, scan=False)
    assert res.params == tune.PARAMS
