"""The generator car's motion off its path (sideslip, suspension; [vehicle] of --sensors) against
its own truth: the body lateral / vertical velocity has the configured sigma and is white at the NHC
rate, a parked car stands still, the offsets' rates are their derivatives, the IMU data still
integrate to the truth, and the physical tuning maps the sigmas onto [aiding]."""

from __future__ import annotations

import numpy as np
import pytest

from insgps_cli import earth, mechanization as mech, rotation
from insgps_cli.errors import ConfigError
from insgps_cli.sim import trajectory as tr
from insgps_cli.sim.generate import OdometerSpec, physical_tuning
from insgps_cli.sim.setup import build_generation

SENSORS = """
[imu]
preset = "consumer"
[vehicle]
sigma_lateral = 0.02
sigma_vertical = 0.01
[odometer]
sigma = 0.03
scale_sigma = 0.5
"""


@pytest.fixture(scope="module")
def car(tmp_path_factory):
    p = tmp_path_factory.mktemp("veh") / "car.toml"
    p.write_text(SENSORS)
    return build_generation("car", preset="consumer", duration=300.0, sensors_path=str(p)).generate(4)


def _body_velocity(truth):
    cnb = np.swapaxes(rotation.quat_to_dcm(truth.quat), -1, -2)
    return np.einsum("nij,nj->ni", cnb, truth.vel)


def test_lateral_and_vertical_velocity_have_the_configured_sigma(car):
    vb = _body_velocity(car.truth)
    speed = np.linalg.norm(car.truth.vel, axis=1)
    moving = speed > 5.0
    assert moving.mean() > 0.5
    # a sum of 16 random-phase sinusoids per axis: its time RMS is sigma up to the beat of the
    # components over 300 s (measured 0.5-2 %)
    assert vb[moving, 1].std() == pytest.approx(0.02, rel=0.05)
    assert vb[moving, 2].std() == pytest.approx(0.01, rel=0.05)
    assert abs(vb[moving, 1].mean()) < 0.1 * 0.02
    # white at the NHC's 10 Hz: correlation at 0.1 s and 0.2 s lags (the truth is at 100 Hz)
    y = vb[moving, 1]
    for lag in (10, 20):
        assert abs(np.corrcoef(y[:-lag], y[lag:])[0, 1]) < 0.1
    # parked: exactly still (ZUPT's truth unchanged)
    assert (speed == 0.0).mean() > 0.1


def test_offsets_rates_are_their_derivatives():
    w = tr.Wander.draw(0.02, 0.01, 5.0, 16, 0.5, np.random.default_rng(7))
    t = np.linspace(1.0, 20.0, 400)
    V = 0.3 + 0.7 * t          # accelerating through the fade-out (Vd constant)
    Vd = np.full_like(t, 0.7)
    h = 1e-5
    r_p, v_p, _ = w(t + h, V + 0.7 * h, Vd)
    r_m, v_m, _ = w(t - h, V - 0.7 * h, Vd)
    _, v, a = w(t, V, Vd)
    np.testing.assert_allclose((r_p - r_m) / (2 * h), v, atol=1e-9)
    np.testing.assert_allclose((v_p - v_m) / (2 * h), a, atol=1e-7)
    assert np.abs(v).max() > 0.01
    r0, v0, a0 = w(t, np.zeros_like(t), np.zeros_like(t))
    assert not np.any(r0) and not np.any(v0) and not np.any(a0)
    # with the standstill jitter (weight 1 - e(V)) through the same fade-out
    ws = tr.Wander.draw(0.02, 0.01, 5.0, 16, 0.5, np.random.default_rng(7), sigma_still=0.01)
    r_p, v_p, _ = ws(t + h, V + 0.7 * h, Vd)
    r_m, v_m, _ = ws(t - h, V - 0.7 * h, Vd)
    _, v, a = ws(t, V, Vd)
    np.testing.assert_allclose((r_p - r_m) / (2 * h), v, atol=1e-9)
    np.testing.assert_allclose((v_p - v_m) / (2 * h), a, atol=1e-7)
    _, v0, _ = ws(t, np.zeros_like(t), np.zeros_like(t))
    assert np.abs(v0).max() > 0.005


def test_imu_data_integrate_to_the_truth_with_the_motion():
    w = tr.Wander.draw(0.02, 0.01, 5.0, 16, 0.5, np.random.default_rng(3), sigma_still=0.005)
    traj = tr.scenario("car", duration=150.0)
    errs = []
    for wander in (None, w):
        m = tr.TrajectoryModel(traj, wander)
        t = np.linspace(0.0, 150.0, 15001)
        s = m.state(t)
        s0 = (s["lat"][0], s["lon"][0], s["h"][0], *s["vel"][0], *s["quat"][0])
        dth, dv = m.imu_increments(t)
        out = mech.mechanize(s0, np.diff(t), dtheta=dth, dv=dv, algorithm="B")
        pos = np.linalg.norm(earth.geodetic_to_ecef(out[:, 0], out[:, 1], out[:, 2])
                             - earth.geodetic_to_ecef(s["lat"][1:], s["lon"][1:], s["h"][1:]), axis=-1)
        vel = np.linalg.norm(out[:, 3:6] - s["vel"][1:], axis=-1)
        errs.append((pos.max(), vel.max()))
        if wander is not None:     # the motion is there (centimetres per second off the path)
            cnb = np.swapaxes(rotation.quat_to_dcm(s["quat"]), -1, -2)
            assert np.abs(np.einsum("nij,nj->ni", cnb, s["vel"])[:, 1]).max() > 0.02
    # the strapdown of the exact increments follows the moved truth as closely as the plain path's
    # (measured over 300 s: 1.90 / 1.89 mm, 1.37e-5 m/s both)
    (p0, v0), (p1, v1) = errs
    assert p1 < 2 * p0 + 1e-4 and v1 < 2 * v0 + 1e-6


def test_odometer_table_and_physical_tuning(car):
    spec = OdometerSpec(sigma=0.03, scale_sigma=0.005)
    assert car.meta["odometer_spec"]["sigma"] == spec.sigma
    odo, truth = car.odometer, car.truth
    i = np.searchsorted(truth.t, odo.t)
    u = _body_velocity(truth)[i, 0]
    res = odo.speed - (1 + car.meta["odometer_scale"]) * u
    assert res.std() == pytest.approx(0.03, rel=0.1)
    aid = physical_tuning(car.meta, car.imu)["aiding"]
    assert aid == {"odometer_sigma": 0.03, "odometer_scale_init": 0.0, "odometer_scale_sigma": 0.5,
                   "odometer_scale_rw": 0.0, "nhc_sigma_lateral": 0.02, "nhc_sigma_vertical": 0.01}
    plain = build_generation("car", preset="consumer", duration=60.0).generate(1)
    assert "nhc_sigma_lateral" not in physical_tuning(plain.meta, plain.imu)["aiding"]     # exact NHC: default
    cfg = __import__("insgps_cli.config", fromlist=["x"])
    doc, name = cfg.resolve(None, {}, None, physical_tuning(car.meta, car.imu))
    assert name == "physical" and doc["aiding"]["nhc_sigma_lateral"] == 0.02


def test_standstill_jitter_against_the_truth_and_the_detector(tmp_path):
    from insgps_cli.aiding import stillness
    from insgps_cli.config import AidingConfig

    p = tmp_path / "s.toml"
    p.write_text('[imu]\npreset = "consumer"\n[vehicle]\nsigma_lateral = 0.005\nsigma_vertical = 0.005\n'
                 'sigma_standstill = 0.005\n')
    log = build_generation("car", preset="consumer", duration=300.0, sensors_path=str(p)).generate(4)
    path = build_generation("car", preset="consumer", duration=300.0).generate(4).truth
    parked = np.linalg.norm(path.vel, axis=1) == 0.0          # the path's stops
    assert parked.mean() > 0.1
    v = log.truth.vel[parked]
    # parked: a jitter of the configured sigma on every NED axis (measured 4.99 / 5.01 / 5.00 mm/s),
    # zero mean, white at the ZUPT's 10 Hz
    np.testing.assert_allclose(v.std(axis=0), 0.005, rtol=0.05)
    assert np.abs(v.mean(axis=0)).max() < 0.1 * 0.005
    both = parked[:-10] & parked[10:]
    assert abs(np.corrcoef(log.truth.vel[:-10, 0][both], log.truth.vel[10:, 0][both])[0, 1]) < 0.1
    # the physical tuning gives the ZUPT this noise
    assert physical_tuning(log.meta, log.imu)["aiding"]["zupt_sigma"] == 0.005
    # the detector still sees the stops: the IMU criterion on every parked epoch (accel norm std
    # 0.09 m/s^2 < 0.15), no false standstill while driving with the GNSS and odometer checks
    a = AidingConfig()
    imu, gps, odo = log.imu, log.gps, log.odometer
    ip = np.interp(imu.t, path.t, parked.astype(float)) > 0.5
    kw = dict(window=a.still_window, accel_std=a.still_accel_std, gyro_rate=a.still_gyro)
    st, _ = stillness.detect(imu.t, imu.gyro, imu.accel, **kw)
    assert st[ip].mean() > 0.99
    st, _ = stillness.detect(imu.t, imu.gyro, imu.accel, **kw, gps_t=gps.t, gps_vel=gps.vel,
                             gnss_speed=a.still_gnss_speed, odo_t=odo.t, odo_speed=odo.speed,
                             odo_speed_max=a.still_odometer_speed)
    # measured: 25.5 % of the parked epochs (30.2 % without the jitter: the noisy odometer's mean
    # |speed| criterion limits both), none while moving
    assert st[ip].mean() > 0.2 and not np.any(st & ~ip)


@pytest.mark.parametrize("text,key", [
    ("[vehicle]\nsigma_lateral = -1\n", "vehicle.sigma_lateral"),
    ("[vehicle]\nbandwidth = 0\n", "vehicle.bandwidth"),
    ("[vehicle]\nsigma_standstill = -0.1\n", "vehicle.sigma_standstill"),
    ("[vehicle]\ncomponents = 2.5\n", "vehicle.components"),
    ("[vehicle]\nsideslip = 1\n", "vehicle.sideslip"),
    ("[odometer]\nrate = 0\n", "odometer.rate"),
    ("[odometer]\nsigma = \"x\"\n", "odometer.sigma"),
    ("[tyres]\nx = 1\n", "tyres"),
])
def test_bad_vehicle_and_odometer_tables_name_the_key(tmp_path, text, key):
    p = tmp_path / "s.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        build_generation("car", sensors_path=str(p))
    assert key in str(e.value) and "s.toml" in str(e.value)
