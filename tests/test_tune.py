"""`insgps tune`: the white-noise estimate against noise of known PSD (with motion and a rate step
added), the innovation likelihood against its formula written out, and the whole tuning on a
generated log against the generator's own noise parameters."""

from __future__ import annotations

import math
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from insgps_cli import config as cfgmod
from insgps_cli import tune
from insgps_cli.estimators.base import Innovations


def test_hadamard_white_psd_recovers_the_psd_under_smooth_motion_and_a_step():
    rng = np.random.default_rng(2)
    q, tau0, n = np.array([2e-7, 5e-5]), 0.01, 200_000
    t = np.arange(n) * tau0
    y = rng.standard_normal((n, 2)) * np.sqrt(q / tau0)
    assert tune.hadamard_white_psd(y * tau0, tau0) == pytest.approx(q, rel=0.03)
    # a manoeuvre: a slow sinusoidal rate of 0.3 rad/s amplitude plus a rate reversal (figure8's)
    motion = 0.3 * np.sin(2 * np.pi * t / 40.0)[:, None] + np.where(t > 1000.0, -0.2, 0.2)[:, None]
    assert tune.hadamard_white_psd((y + motion) * tau0, tau0) == pytest.approx(q, rel=0.03)


def test_innovation_likelihood_is_its_formula():
    nu = np.array([[1.0, -2.0, 0.5, 0.1, 0.2, np.nan], [0.3, 0.1, -0.2, np.nan, np.nan, np.nan]])
    s = np.array([[4.0, 4.0, 9.0, 0.01, 0.01, 0.04], [4.0, 4.0, 9.0, 0.01, 0.01, 0.04]])
    ok = np.isfinite(nu)
    nis = np.nansum(nu ** 2 / s, axis=1)
    inn = Innovations(t=np.array([1.0, 2.0]), nu=nu, s_diag=s, nis=nis, dof=ok.sum(axis=1),
                      accepted=np.array([True, True]))
    v, k, mean = tune.innovation_neg2_loglik(inn)
    want = sum(np.sum(nu[i, ok[i]] ** 2 / s[i, ok[i]] + np.log(s[i, ok[i]]) + math.log(2 * math.pi)) for i in range(2))
    assert v == pytest.approx(want, rel=1e-12) and k == 2 and mean == pytest.approx(nis.mean())
    # an outlier costs its capped NIS, not more
    from scipy.stats import chi2

    nu2 = nu.copy()
    nu2[0, 0] = 1e3
    inn2 = Innovations(t=inn.t, nu=nu2, s_diag=s, nis=np.nansum(nu2 ** 2 / s, axis=1), dof=inn.dof, accepted=inn.accepted)
    v2 = tune.innovation_neg2_loglik(inn2)[0]
    assert v2 == pytest.approx(want - nis[0] + chi2.ppf(tune.GATE_CAP, 5), rel=1e-12)


def _log(duration=600.0, preset="tactical", scenario="circle"):
    from insgps_cli.sim.setup import build_generation

    return build_generation(scenario, preset=preset, duration=duration, no_mag=True).generate(1)


def _base(log):
    from insgps_cli.sim.generate import physical_tuning

    phys = physical_tuning(log.meta, log.imu)
    # what a user gives from the data sheet: the turn-on biases (P0); the noise starts at the default preset
    user = {"imu": {k: phys["imu"][k] for k in ("gyro_turn_on_bias", "accel_turn_on_bias")}}
    return cfgmod.resolve("default", user, None, phys)[0], phys


def test_tune_on_a_generated_tactical_circle():
    log = _log()
    base, phys = _base(log)
    res = tune.tune(log, base, max_evals=30)
    spec = log.meta["imu_error_spec"]
    imu, gps = res.doc["imu"], res.doc["gps"]
    # white noise: within 30 % of the generator's (stage 1 alone is within 1 %)
    assert np.allclose(res.white[0], spec["gyro_arw"], rtol=0.02)
    assert np.allclose(res.white[1], spec["accel_vrw"], rtol=0.02)
    assert np.allclose(imu["arw"], spec["gyro_arw"], rtol=0.30)
    assert np.allclose(imu["vrw"], spec["accel_vrw"], rtol=0.30)
    # the GNSS sigmas (the innovations' main term): within 10 %
    assert gps["use_receiver_covariance"] is False
    assert np.allclose(gps["sigma_pos"], log.meta["gps_spec"]["sigma_pos"], rtol=0.10)
    assert np.allclose(gps["sigma_vel"], log.meta["gps_spec"]["sigma_vel"], rtol=0.10)
    assert res.neg2ll <= res.neg2ll_start and res.fixes == 600 and res.evals <= 30
    doc = {k: dict(v) for k, v in base.items()}
    for sec, tab in res.doc.items():
        doc[sec].update(tab)
    cfgmod.validate(doc)
    cfgmod.to_si(doc)


def test_tune_is_deterministic():
    log = _log(120.0)
    base, _ = _base(log)
    a = tune.tune(log, base, max_evals=6)
    b = tune.tune(log, base, max_evals=6)
    assert np.array_equal(a.theta, b.theta) and a.neg2ll == b.neg2ll


def test_command_writes_a_configuration_replay_takes(tmp_path):
    from insgps_cli.io import write_log

    path = str(tmp_path / "circle")
    write_log(_log(120.0), path)
    out = tmp_path / "tuned.toml"
    p = subprocess.run([sys.executable, "-m", "insgps_cli.cli", "tune", path, "-o", str(out), "--max-evals", "5",
                        "--progress", "always"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert "tune: run 1/5" in p.stderr and "-2 ln L" in p.stdout and "wrote" in p.stdout
    doc = tomllib.loads(out.read_text())
    cfgmod.validate(doc)
    assert doc["imu"]["gyro_bias_tau"] == math.inf and "arw" in doc["imu"]
    p = subprocess.run([sys.executable, "-m", "insgps_cli.cli", "replay", path, "--config", str(out), "--no-recording",
                        "-e", "ekf-closed"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    p = subprocess.run([sys.executable, "-m", "insgps_cli.cli", "tune", path, "-o", str(out)], capture_output=True,
                       text=True)
    assert p.returncode != 0 and "--force" in p.stderr and "Traceback" not in p.stderr
