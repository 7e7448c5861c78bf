"""The odometer stream end to end: the generator's car (against its truth), our MCAP and CSV
folder round trips, ROS 2 odometers (nav_msgs/Odometry, geometry_msgs/TwistStamped) picked by
--odom-topic, the [aiding] table of the tuning, and the standstill detector."""

from __future__ import annotations

import numpy as np
import pytest

from insgps_cli import config as C
from insgps_cli import rotation
from insgps_cli.aiding import stillness
from insgps_cli.errors import ConfigError, UsageError
from insgps_cli.io import read_log
from insgps_cli.io.csv_log import write_csv
from insgps_cli.io.mcap_log import write_mcap
from insgps_cli.sim.generate import OdometerSpec
from insgps_cli.sim.setup import build_generation

from test_io_mcap_foreign import IMU, ODOM, T0, TW, imu_msg, odom_msg, tw_msg, write


@pytest.fixture(scope="module")
def car():
    return build_generation("car", preset="consumer", duration=300.0).generate(4)


def test_car_has_no_sideslip_and_stops(car):
    tr = car.truth
    cnb = np.swapaxes(rotation.quat_to_dcm(tr.quat), -1, -2)
    vb = np.einsum("nij,nj->ni", cnb, tr.vel)
    assert np.abs(vb[:, 1:]).max() < 1e-9           # no lateral or vertical body velocity: NHC holds exactly
    speed = np.linalg.norm(tr.vel, axis=1)
    assert speed.max() > 14.0 and (speed < 1e-9).mean() > 0.1     # drives and stands still
    assert np.ptp(np.unwrap(rotation.quat_to_euler(tr.quat)[2])) > 1.0    # turns


def test_car_odometer_errors_against_truth(car):
    odo, tr = car.odometer, car.truth
    assert len(odo.t) == 3001 and np.allclose(np.diff(odo.t), 0.1)
    i = np.searchsorted(tr.t, odo.t)
    cnb = np.swapaxes(rotation.quat_to_dcm(tr.quat[i]), -1, -2)
    u = np.einsum("nij,nj->ni", cnb, tr.vel[i])[:, 0]
    s = car.meta["odometer_scale"]
    res = odo.speed - (1 + s) * u
    spec = OdometerSpec()
    assert abs(res.std() - spec.sigma) < 0.1 * spec.sigma and abs(res.mean()) < 4 * spec.sigma / np.sqrt(len(res))
    moving = u > 5
    fit = np.sum(odo.speed[moving] * u[moving]) / np.sum(u[moving] ** 2) - 1       # least squares scale
    assert abs(fit - s) < 1e-3


def test_odometer_round_trips_through_mcap_and_csv(car, tmp_path):
    p = tmp_path / "car.mcap"
    write_mcap(car, p)
    back = read_log(p)
    np.testing.assert_array_equal(back.odometer.speed, car.odometer.speed)
    np.testing.assert_allclose(back.odometer.t, car.odometer.t, atol=1e-9)
    assert back.gps.vel is not None                  # the odometer is not taken for the GNSS velocity
    assert any(s["role"] == "odometer" for s in back.meta["streams"])
    d = tmp_path / "car_csv"
    write_csv(car, d)
    back = read_log(d)
    np.testing.assert_array_equal(back.odometer.speed, car.odometer.speed)
    np.testing.assert_array_equal(back.odometer.t, car.odometer.t)


@pytest.mark.parametrize("schema", [ODOM, TW])
def test_ros2_odometer_by_topic(tmp_path, schema):
    t = T0 + np.arange(200) * 10_000_000
    msgs = [("/imu", IMU, imu_msg(x, [0, 0, 0], [0, 0, 9.8]), x) for x in t]
    speed = 3.0 + 0.01 * np.arange(len(t[::5]))
    for k, x in enumerate(t[::5]):
        if schema == ODOM:
            msgs.append(("/wheel/odom", ODOM, odom_msg(x, [0, 0, 0], [0, 0, 0, 1], [speed[k], 0.1, 0]), x))
        else:
            msgs.append(("/wheel/twist", TW, tw_msg(x, [speed[k], 0.1, 0], "base_link"), x))
    p = tmp_path / "odo.mcap"
    write(p, sorted(msgs, key=lambda m: m[3]))
    topic = "/wheel/odom" if schema == ODOM else "/wheel/twist"
    plain = read_log(p)
    assert plain.odometer is None                    # never taken without --odom-topic
    log = read_log(p, topics={"odom": topic})
    np.testing.assert_allclose(log.odometer.speed, speed)
    np.testing.assert_allclose(log.odometer.t, (t[::5] - t[0]) / 1e9)
    assert log.truth is None and (log.gps is None or log.gps.vel is None)   # not also truth / GNSS velocity
    with pytest.raises(UsageError, match="--odom-topic"):
        read_log(p, topics={"odom": "/imu"})


def test_aiding_table_units_and_errors():
    doc, _ = C.resolve(None, {"aiding": {"sources": "nhc, zupt", "zaru_sigma": "0.1 deg/s", "nhc_rate": "20 Hz",
                                         "mounting": [0, "1 deg", 2], "odometer_scale_sigma": "0.5 %"}})
    a = C.to_si(doc).aiding
    assert a.sources == ("nhc", "zupt")
    assert np.isclose(a.zaru_sigma, np.radians(0.1)) and a.nhc_rate == 20.0 and np.isclose(a.odometer_scale_sigma, 0.005)
    np.testing.assert_allclose(a.c_bv, rotation.euler_to_dcm(0.0, np.radians(1.0), np.radians(2.0)))
    assert "[aiding]" in C.to_toml(doc) and "nhc_sigma_lateral" in C.to_toml(doc)
    with pytest.raises(ConfigError, match="aiding.sources"):
        C.resolve(None, {"aiding": {"sources": "nhc,wings"}})
    with pytest.raises(ConfigError, match="aiding.zupt_sigma"):
        C.resolve(None, {"aiding": {"zupt_sigma": 0}})
    with pytest.raises(ConfigError, match="aiding.nhc_sigma_lateral"):
        C.resolve(None, {"aiding": {"nhc_sigma_lateral": "1 deg"}})
    with pytest.raises(ConfigError, match="unknown key"):
        C.resolve(None, {"aiding": {"nhc_sigma": 1}})


def test_stillness_detector():
    rng = np.random.default_rng(0)
    t = np.arange(0, 60, 0.01)
    still_true = (t < 20) | ((t >= 40) & (t < 50))
    accel = np.tile([0.0, 0.0, -9.81], (len(t), 1)) + rng.normal(0, 0.02, (len(t), 3))
    gyro = rng.normal(0, 0.005, (len(t), 3)) + np.radians(0.1)
    moving = ~still_true
    accel[moving] += rng.normal(0, 0.5, (moving.sum(), 3))       # road vibration
    gyro[moving, 2] += 0.1 * np.sin(t[moving])
    det, gm = stillness.detect(t, gyro, accel, window=1.0, accel_std=0.15, gyro_rate=np.radians(0.5))
    far = (np.abs(t - 20) > 1) & (np.abs(t - 40) > 1) & (np.abs(t - 50) > 1)     # away from the transitions
    assert det[still_true & far].all()
    assert not det[moving & far].any()
    np.testing.assert_allclose(gm[1000], gyro[950:1051].mean(axis=0))
    # a GNSS or odometer speed vetoes a still-looking smooth drive
    smooth_acc = np.tile([0.0, 0.0, -9.81], (len(t), 1))
    smooth_gyr = np.zeros((len(t), 3))
    det2, _ = stillness.detect(t, smooth_gyr, smooth_acc, window=1.0, accel_std=0.15, gyro_rate=0.01,
                               odo_t=t[::10], odo_speed=np.where(still_true[::10], 0.0, 10.0))
    assert not det2[moving & far].any() and det2[still_true & far].all()
    gv = np.zeros((len(t[::25]), 3))
    gv[:, 0] = np.where(still_true[::25], 0.0, 10.0)
    det3, _ = stillness.detect(t, smooth_gyr, smooth_acc, window=1.0, accel_std=0.15, gyro_rate=0.01,
                               gps_t=t[::25], gps_vel=gv)
    assert det3[still_true & far].all() and not det3[moving & far].any()


def test_mapped_csv_odometer_column(tmp_path):
    from test_io_text import body_signals
    from test_io_text import write_csv as write_text_csv

    n = 200
    t = 100.0 + 0.01 * np.arange(n)
    f, w = body_signals(n)
    write_text_csv(tmp_path / "imu.csv", [t, f, w], header=["t", "fx", "fy", "fz", "wx", "wy", "wz"])
    to = 100.0 + 0.1 * np.arange(20)
    kmh = 36.0 + np.arange(20)
    write_text_csv(tmp_path / "wheel.csv", [to, kmh], header=["time", "v_kmh"])
    mapping = """
version = 1
[imu]
file = "imu.csv"
frame = "FRD"
columns = { accel = ["fx", "fy", "fz"], gyro = ["wx", "wy", "wz"] }
units = { accel = "m/s^2", gyro = "rad/s" }
time = { column = "t", base = "relative" }
[odometer]
file = "wheel.csv"
columns = { speed = "v_kmh" }
units = { speed = "km/h" }
time = { column = "time", base = "relative" }
"""
    (tmp_path / "m.toml").write_text(mapping)
    log = read_log(tmp_path, mapping=tmp_path / "m.toml")
    np.testing.assert_allclose(log.odometer.speed, kmh / 3.6)
    np.testing.assert_allclose(log.odometer.t, to - 100.0, atol=1e-9)
    assert any(s["role"] == "odometer" for s in log.meta["streams"])
    (tmp_path / "m.toml").write_text(mapping.replace('columns = { speed = "v_kmh" }', 'columns = { rpm = "v_kmh" }'))
    with pytest.raises(ConfigError, match="odometer.columns"):
        read_log(tmp_path, mapping=tmp_path / "m.toml")
    (tmp_path / "m.toml").write_text(mapping.replace('units = { speed = "km/h" }', 'units = { speed = "deg" }'))
    with pytest.raises(ConfigError, match="odometer.units.speed"):
        read_log(tmp_path, mapping=tmp_path / "m.toml")
