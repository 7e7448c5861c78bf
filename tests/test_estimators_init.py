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
    # levelled at rest, heading from the GPS course once moving (test_static_start_then_motion_...)
    assert auto.method == "align" and "carried by the gyros" in auto.note, auto.note


# --- issue 16 §3: moving logs with position-only GNSS, static start then motion, explicit state -----
def _no_velocity(log):
    return log.with_(truth=None, gps=dataclasses.replace(log.gps, vel=None, vel_cov=None))


def _turn_log(preset="tactical", duration=100.0, seed=1):
    """figure8 at 50 m/s: a steady turn (constant gyro rate, read as a bias by the IMU's static tests)."""
    return _log("figure8", preset, duration, seed=seed, heading=math.radians(60.0))


def test_static_detection_checks_the_gnss_displacement():
    log = _turn_log()
    nov = _no_velocity(log)
    cfg = _cfg(log)
    with pytest.raises(LogError, match="GPS fixes moved"):
        initial_state(nov, cfg, "align")
    init = initial_state(nov, cfg, None)     # the default: gps (the log moves), not align
    assert init.method == "gps"
    assert "not aligned" not in init.note       # a moving start needs no excuse


@pytest.mark.parametrize("preset", ["tactical", "consumer"])
def test_init_gps_takes_the_heading_from_the_course_over_ground(preset):
    """No GPS velocity: the heading and velocity come from the course over ground of the fixes; the
    closed loop started there uses every fix (the dead end of issue 16: 19 of 20 fixes rejected)."""
    log = _turn_log(preset)
    nov = _no_velocity(log)
    cfg = _cfg(log)
    init = initial_state(nov, cfg, "gps")
    assert init.method == "gps" and "course over ground" in init.note
    k = int(np.searchsorted(log.truth.t, init.t - 1e-9))
    yt = rotation.quat_to_euler(log.truth.quat[k])[2]
    yaw_err = abs(rotation.wrap_angle(rotation.quat_to_euler(init.quat)[2] - yt))
    assert yaw_err < 3 * init.sigma[8] and yaw_err < math.radians(3.0)
    dv = init.vel - log.truth.vel[k]
    assert np.all(np.abs(dv) < 3 * init.sigma[3:6]) and np.linalg.norm(dv) < 2.0
    r, p, _ = rotation.quat_to_euler(init.quat)
    rt, pt, _ = rotation.quat_to_euler(log.truth.quat[k])
    assert abs(r - rt) < 3 * init.sigma[6] and abs(p - pt) < 3 * init.sigma[7]
    res = get("ekf-closed")(nov, cfg, init, "ekf-closed")
    s = metrics.summarize(res, None)
    assert s["gps"]["rejected"] <= 1, s["gps"]
    es = metrics.error_series(res, log.truth)
    assert np.degrees(np.abs(es.att[-1])).max() < 2.0
    assert np.hypot(*es.pos[-1, :2]) < 5.0


def _static_then_moving(tmp_path, preset="consumer", seed=3):
    prof = tmp_path / "p.toml"
    prof.write_text("[initial]\nspeed = 0.0\nheading = 45.0\n[[segment]]\nduration = 20.0\n"
                    "[[segment]]\nduration = 40.0\naccel = 1.0\nturn_rate = 1.0\n")
    tr = scenario("profile", profile_path=str(prof))
    return generate(tr, imu_rate=50, imu_spec=sensors.get_preset(preset), preset_name=preset,
                    gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic", mag_spec=None, seed=seed)


@pytest.mark.parametrize("velocity", [True, False])
def test_static_start_then_motion_levels_first_and_takes_the_heading_once_moving(tmp_path, velocity):
    """Consumer gyros (no gyrocompassing), no magnetometer, no [init] heading: levelled at rest, the
    tilt carried by the gyros to the first fix with a course, heading from that course."""
    log = _static_then_moving(tmp_path)
    run_log = log.with_(truth=None) if velocity else _no_velocity(log)
    cfg = _cfg(log)
    init = initial_state(run_log, cfg, "align")
    assert init.method == "align" and "carried by the gyros" in init.note
    assert init.t > 20.0
    k = int(np.searchsorted(log.truth.t, init.t - 1e-9))
    r, p, y = rotation.quat_to_euler(init.quat)
    rt, pt, yt = rotation.quat_to_euler(log.truth.quat[k])
    # the tilt from levelling (b_a/g), not from the noisy GPS acceleration
    assert abs(r - rt) < math.radians(0.5) and abs(p - pt) < math.radians(0.5)
    assert abs(rotation.wrap_angle(y - yt)) < min(3 * init.sigma[8], math.radians(5.0))
    # the gyro bias estimate is the mean rate at rest (truth: the generator's bias)
    assert np.all(np.abs(init.bias_gyro - log.truth.bias_gyro[0]) < 1e-3)
    res = get("ekf-closed")(run_log, cfg, init, "ekf-closed")
    assert metrics.summarize(res, None)["gps"]["rejected"] <= 1
    es = metrics.error_series(res, log.truth)
    assert np.degrees(np.abs(es.att[-1])).max() < 3.0


def test_init_note_is_one_sentence_without_contradictory_advice(tmp_path):
    log = _no_velocity(_turn_log())
    init = initial_state(log, _cfg(log), None)
    assert "use --init" not in init.note and "impossible" not in init.note
    log2 = _static_then_moving(tmp_path).with_(truth=None)
    init2 = initial_state(log2, _cfg(log2), None)
    assert "use --init" not in init2.note and "give [init]" not in init2.note


def test_explicit_initial_state_from_the_configuration():
    log = _log("circle", "tactical", 20.0)
    tr = log.truth
    lat, lon, h = math.degrees(tr.lat[100]), math.degrees(tr.lon[100]), float(tr.h[100])
    r, p, y = np.degrees(rotation.quat_to_euler(tr.quat[100]))
    user = {"init": {"latitude": lat, "longitude": f"{lon} deg", "height": h, "velocity": tr.vel[100].tolist(),
                     "attitude": [float(r), float(p), float(y)], "time": float(tr.t[100]),
                     "sigma_pos": "30 cm", "sigma_att": [0.1, 0.1, 0.5]}}
    cfg = _cfg(log, **user)
    init = initial_state(log, cfg, None)     # the default when [init] gives a position
    assert init.method == "config" and init.t == pytest.approx(tr.t[100])
    assert init.lat == pytest.approx(tr.lat[100], abs=1e-12) and init.h == pytest.approx(h)
    np.testing.assert_allclose(init.vel, tr.vel[100])
    assert abs(rotation.wrap_angle(rotation.quat_to_euler(init.quat)[2] - math.radians(float(y)))) < 1e-9
    np.testing.assert_allclose(init.sigma[0:3], 0.3)
    np.testing.assert_allclose(np.degrees(init.sigma[6:9]), [0.1, 0.1, 0.5])
    assert initial_state(log, cfg, "truth").method == "truth"     # still selectable
    from insgps_cli.errors import ConfigError

    with pytest.raises(ConfigError, match="init.height"):
        _cfg(log, init={"latitude": lat, "longitude": lon})
    with pytest.raises(ConfigError, match="init.attitude"):
        _cfg(log, init={"latitude": lat, "longitude": lon, "height": h})
    with pytest.raises(ConfigError, match="init.latitude"):
        _cfg(log, init={"latitude": 91.0, "longitude": lon, "height": h, "attitude": [0, 0, 0]})
