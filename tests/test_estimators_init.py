"""Coarse alignment (SPEC §4), the three initialisations, and the selectable mechanization."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from insgps_cli import config, earth, metrics, rotation
from insgps_cli.alignment import alignment_dcm_triad, coarse_alignment
from insgps_cli.errors import LogError
from insgps_cli.estimators import get
from insgps_cli.estimators.init import initial_state
from insgps_cli.sim import gnss, sensors
from insgps_cli.sim.generate import generate, physical_tuning
from insgps_cli.sim.trajectory import scenario


@pytest.mark.parametrize("seed", range(5))
def test_coarse_alignment_recovers_attitude_from_ideal_data(seed):
    rng = np.random.default_rng(seed)
    roll, pitch, yaw = rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), rng.uniform(-math.pi, math.pi)
    lat = math.radians(36.5)
    cbn = rotation.euler_to_dcm(roll, pitch, yaw)
    f = -cbn.T @ earth.gravity_ned(lat, 0.0)           # accelerometers sense the reaction to gravity
    w = cbn.T @ earth.earth_rate_ned(lat)
    r, p, y = coarse_alignment(f, w, lat)
    assert abs(rotation.wrap_angle(r - roll)) < 1e-10 and abs(p - pitch) < 1e-10
    assert abs(rotation.wrap_angle(y - yaw)) < 1e-9
    np.testing.assert_allclose(alignment_dcm_triad(f, w, lat), cbn, atol=1e-10)


def _log(name, preset, duration, seed=1, **kw):
    return generate(scenario(name, duration=duration, **kw), imu_rate=50, imu_spec=sensors.get_preset(preset),
                    preset_name=preset, gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic",
                    mag_spec=None, seed=seed)


def _cfg(log, **user):
    return config.to_si(config.resolve(None, user, None, physical_tuning(log.meta, log.imu))[0])


def test_init_align_on_a_static_navigation_grade_log():
    log = _log("static", "navigation", 120.0, heading=math.radians(40.0))
    init = initial_state(log, _cfg(log), "align")
    assert init.method == "align"
    r, p, y = rotation.quat_to_euler(init.quat)
    rt, pt, yt = rotation.quat_to_euler(log.truth.quat[0])
    assert abs(r - rt) < math.radians(0.01) and abs(p - pt) < math.radians(0.01)   # tilt ~ b_a / g
    assert abs(rotation.wrap_angle(y - yt)) < math.radians(1.0)                    # gyrocompassing
    assert np.linalg.norm(init.vel) == 0.0


def test_closed_loop_from_align_keeps_the_gyrocompassed_heading():
    """The align P0 follows SPEC §4 (tilt ~ sigma_ba/g, heading ~ sigma_bg/(w_ie cos lat)): at rest,
    where the aiding cannot see heading, the filter must not wander off the aligned heading."""
    log = _log("static", "navigation", 120.0, heading=math.radians(40.0))
    cfg = _cfg(log)
    init = initial_state(log, cfg, "align")
    assert init.sigma[8] < math.radians(0.5)       # navigation grade: a sub-degree gyrocompass
    res = get("ekf-closed")(log, cfg, init, "ekf-closed")
    es = metrics.error_series(res, log.truth)
    assert np.degrees(np.abs(es.att[:, 2])).max() < 0.2
    assert np.degrees(np.abs(es.att[:, :2])).max() < 0.02


def test_init_align_refuses_a_moving_start():
    log = _log("circle", "tactical", 30.0)
    with pytest.raises(LogError, match="static start"):
        initial_state(log, _cfg(log), "align")


def test_init_gps_takes_heading_from_gps_velocity():
    log = _log("circle", "tactical", 30.0, heading=math.radians(75.0))
    init = initial_state(log, _cfg(log), "gps")
    assert init.method == "gps"
    k = int(np.searchsorted(log.truth.t, init.t - 1e-9))
    yt = rotation.quat_to_euler(log.truth.quat[k])[2]
    assert abs(rotation.wrap_angle(rotation.quat_to_euler(init.quat)[2] - yt)) < math.radians(0.5)
    # and the closed loop started that way converges: attitude error small after 30 s
    cfg = _cfg(log)
    res = get("ekf-closed")(log, cfg, init, "ekf-closed")
    es = metrics.error_series(res, log.truth)
    assert np.degrees(np.abs(es.att[-1])).max() < 1.0


def test_init_truth_applies_the_configured_attitude_error():
    log = _log("circle", "ideal", 5.0)
    init = initial_state(log, _cfg(log, init={"attitude_error": [1.0, -2.0, 3.0]}), "truth")
    d = np.degrees(np.array(rotation.quat_to_euler(init.quat)) - np.array(rotation.quat_to_euler(log.truth.quat[0])))
    np.testing.assert_allclose(d, [1.0, -2.0, 3.0], atol=1e-9)


def test_mechanization_is_selectable_and_b_beats_a():
    log = _log("circle", "ideal", 120.0)
    out = {}
    for alg in ("B", "A"):
        cfg = _cfg(log, filter={"mechanization": alg})
        res = get("ins")(log, cfg, initial_state(log, cfg, "truth"), "ins")
        assert res.meta["mechanization"] == alg
        out[alg] = np.linalg.norm(metrics.error_series(res, log.truth).pos[-1])
    assert out["B"] < 1e-3          # exact increments: sub-millimetre after 120 s
    assert out["A"] > 100 * out["B"]


# --- alignment when the gyros cannot gyrocompass (MEMS), static-interval detection ------------------
def _mag_log(preset, duration, seed=1, with_mag=True, **kw):
    return generate(scenario("static", duration=duration, **kw), imu_rate=50, imu_spec=sensors.get_preset(preset),
                    preset_name=preset, gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic",
                    mag_spec=dataclasses.replace(gnss.get_mag_preset("realistic"), rate=10.0) if with_mag else None,
                    seed=seed)


def test_align_takes_the_heading_from_the_magnetometer_when_gyrocompassing_is_meaningless():
    """Consumer gyros (bias sigma ~ deg/s) cannot see the earth rate: the heading must come from the
    magnetometer, levelled by the accelerometer tilt (the generator's field is declination-free)."""
    log = _mag_log("consumer", 60.0, heading=math.radians(-92.0))
    init = initial_state(log, _cfg(log), "align")
    _, _, y = rotation.quat_to_euler(init.quat)
    assert "magnetometer" in init.note
    assert abs(math.degrees(rotation.wrap_angle(y - math.radians(-92.0)))) < 2.0
    assert init.sigma[8] == pytest.approx(math.radians(5.0))
    # the declination is added
    init2 = initial_state(log, _cfg(log, init={"declination": 3.0}), "align")
    assert math.degrees(rotation.quat_to_euler(init2.quat)[2] - y) == pytest.approx(3.0, abs=1e-9)


def test_align_without_a_heading_source_says_what_to_give():
    log = _mag_log("consumer", 60.0, with_mag=False, heading=math.radians(30.0))
    with pytest.raises(LogError, match=r"\[init\] heading"):
        initial_state(log, _cfg(log), "align")
    init = initial_state(log, _cfg(log, init={"heading": 30.0, "heading_sigma": 2.0}), "align")
    assert math.degrees(rotation.quat_to_euler(init.quat)[2]) == pytest.approx(30.0, abs=1e-9)
    assert init.sigma[8] == pytest.approx(math.radians(2.0))


def test_align_uses_the_static_prefix_only(tmp_path):
    """Static 20 s, then driving off: the alignment must stop at the first motion (not average the
    acceleration into the tilt), and the automatic choice on a log whose static start cannot give a
    heading (consumer gyros, no magnetometer) falls back to the GPS course, saying why."""
    prof = tmp_path / "p.toml"
    prof.write_text("[initial]\nspeed = 0.0\nheading = 45.0\n[[segment]]\nduration = 20.0\n"
                    "[[segment]]\nduration = 40.0\naccel = 2.0\n")
    tr = scenario("profile", profile_path=str(prof))
    log = generate(tr, imu_rate=50, imu_spec=sensors.get_preset("navigation"), preset_name="navigation",
                   gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic", mag_spec=None, seed=3)
    init = initial_state(log, _cfg(log), "align")
    assert 15.0 <= init.t <= 21.0, init.note
    assert "motion at t=" in init.note
    r, p, _ = rotation.quat_to_euler(init.quat)
    assert abs(math.degrees(p)) < 0.05 and abs(math.degrees(r)) < 0.05   # no 2 m/s^2 averaged in (11 deg)
    log2 = generate(tr, imu_rate=50, imu_spec=sensors.get_preset("consumer"), preset_name="consumer",
                    gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic", mag_spec=None, seed=3)
    log2 = log2.with_(truth=None)
    auto = initial_state(log2, _cfg(log2), None)
    assert auto.method == "gps" and "align impossible" in auto.note
