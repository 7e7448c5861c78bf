"""Seeded statistical tests of the error-state EKF, and the thesis's chapter V claims (SPEC §5.5-5.6)."""

from __future__ import annotations

import numpy as np
import pytest

from insgps_cli import config, metrics
from insgps_cli.estimators import get
from insgps_cli.estimators.init import initial_state
from insgps_cli.sim import gnss, sensors
from insgps_cli.sim.generate import generate, physical_tuning
from insgps_cli.sim.trajectory import scenario


def _run(preset, duration, seed, tuning, names, user=None):
    spec = sensors.get_preset(preset)
    log = generate(scenario("circle", duration=duration), imu_rate=50, imu_spec=spec, preset_name=preset,
                   gps_spec=gnss.get_gps_preset("thesis" if preset == "thesis" else "realistic"), gps_preset="",
                   mag_spec=None, seed=seed)
    doc, _ = config.resolve(tuning, user or {}, None, physical_tuning(log.meta, log.imu))
    cfg = config.to_si(doc)
    init = initial_state(log, cfg, None)
    out = {}
    for n in names:
        r = get(n)(log, cfg, init, n)
        es = metrics.error_series(r, log.truth)
        out[n] = (r, es, metrics.summarize(r, es))
    return log, out


@pytest.fixture(scope="module")
def tactical():
    return _run("tactical", 300.0, 1, "physical", ["ekf-closed"])


def test_closed_loop_tactical_is_consistent(tactical):
    """Physical tuning on a tactical log (scale factor and misalignment included: the truth bias is the
    total systematic error, which is what the 15 states can estimate): RMS(error/sigma) per state in [0.5, 1.5] where the state is observable on a level circle, mean NIS
    inside its chi-square band, final bias errors within 3 sigma."""
    _, out = tactical
    _, es, s = out["ekf-closed"]
    z = s["rms_error_over_sigma"]
    for key in ("position", "velocity"):
        assert all(0.5 <= v <= 1.5 for v in z[key]), (key, z[key])
    # attitude: roll from the lateral (centripetal) force, pitch/yaw envelopes somewhat conservative
    assert all(0.3 <= v <= 1.5 for v in z["attitude"]), z["attitude"]
    # accel y, z and gyro x, y biases are observable; accel x is not on a circle whose body x axis
    # always points along the track (it is indistinguishable from pitch), gyro z only weakly
    assert all(0.5 <= z["bias_accel"][i] <= 1.5 for i in (1, 2)), z["bias_accel"]
    assert all(0.5 <= z["bias_gyro"][i] <= 1.5 for i in (0, 1)), z["bias_gyro"]
    assert z["bias_accel"][0] <= 1.5 and z["bias_gyro"][2] <= 1.5
    nis = s["nis"]
    assert nis["inside"], nis
    fb = s["final_bias_error"]
    assert np.all(np.abs(fb["accel_mps2"]) <= 3 * np.asarray(fb["accel_sigma_mps2"]))
    assert np.all(np.abs(fb["gyro_degph"]) <= 3 * np.asarray(fb["gyro_sigma_degph"]))
    # NEES over the update epochs: consistent to slightly conservative (SPEC §5.6)
    assert 6.0 < s["nees"]["mean"] < s["nees"]["band_time_mean"][1], s["nees"]


def test_closed_loop_tactical_sigma_shrinks(tactical):
    """The GPS updates must shrink the position envelope below the fix sigma and keep it there."""
    _, out = tactical
    r, es, _ = out["ekf-closed"]
    assert np.all(es.sigma_pos[-1] < np.array([2.0, 2.0, 4.0]))
    assert r.sigma[-1, 12] < r.sigma[0, 12]  # gyro x bias learned


@pytest.fixture(scope="module")
def thesis():
    return _run("thesis", 300.0, 1, "thesis", ["ekf-closed", "ekf-open"])


@pytest.fixture(scope="module")
def thesis_physical():
    # the thesis's sensor errors with the physical tuning (which, for a log without white noise, puts a
    # model-error floor of 0.5 deg/sqrt(h) and 0.1 m/s/sqrt(h) under the filter: see physical_tuning)
    return _run("thesis", 300.0, 1, "physical", ["ekf-closed"])


def test_thesis_open_loop_diverges(thesis):
    """[T] V.4.1.1: with the thesis biases (0.1 m/s², 0.01 rad/s) the open loop diverges: the INS errors
    outgrow the linearisation, and the corrected output drifts without bound (SPEC §5.5)."""
    _, out = thesis
    _, es, s = out["ekf-open"]
    p = np.linalg.norm(es.pos, axis=1)
    k = len(p) // 3
    assert p[-k:].max() > 1000.0                 # kilometres by the end
    assert p[-k:].max() > 50 * p[:k].max()       # and growing
    # innovations far outside what the filter expects: most fixes rejected by the gate, and those are
    # reported apart from the mean NIS (which covers the fixes inside the gate only)
    assert s["gps"]["rejected"] > 0.5 * s["gps"]["available"]
    assert s["nis"]["excluded"] == s["gps"]["rejected"] and s["nis"]["excluded_mean"] > 100.0


def test_thesis_tuning_closed_loop_bounded(thesis):
    """[T]'s own tuning (SPEC §7.5) in closed loop: the position stays bounded at the level of the fixes,
    while the open loop on the same data ends kilometres off."""
    _, out = thesis
    _, es, _ = out["ekf-closed"]
    p = np.linalg.norm(es.pos, axis=1)
    k = len(p) // 3
    assert p[-k:].max() < 2.0
    p_open = np.linalg.norm(out["ekf-open"][1].pos, axis=1)
    assert p_open[-1] > 100 * p[-1]
    # attitude stays bounded but is poorly determined with [T]'s inflated PSDs (q_a = 0.1 m^2/s^3 ~
    # 19 m/s/sqrt(h), q_g = 1e-3 rad^2/s ~ 109 deg/sqrt(h)): measured ~18 deg of tilt error
    assert np.degrees(np.abs(es.att[-k:, :2])).max() < 45.0


def test_thesis_closed_loop_learns_biases(thesis_physical):
    log, out = thesis_physical
    _, es, s = out["ekf-closed"]
    p = np.linalg.norm(es.pos, axis=1)
    k = len(p) // 3
    assert p[-k:].max() < 1.0
    assert np.degrees(np.abs(es.att[-k:])).max() < 1.0
    bg_true = log.truth.bias_gyro[-1]
    assert np.all(np.abs(es.bias_gyro[-1]) < 0.05 * np.abs(bg_true).max())      # learned to < 5 %
    # vertical accel bias: better than the initial estimate B/2 and within 20 % (measured 13 % at 300 s)
    assert abs(es.bias_accel[-1, 2]) < min(abs(log.truth.bias_accel[-1, 2] - 0.05), 0.2 * abs(log.truth.bias_accel[-1, 2]))
    assert s["nis"]["inside"]
