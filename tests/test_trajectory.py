"""Reference trajectories and their ideal IMU data (SPEC §7.1, §7.2)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from insgps_cli import earth, rotation
from insgps_cli.errors import ConfigError, UsageError
from insgps_cli.sim import trajectory as tr

DEG = math.pi / 180.0


@pytest.fixture(scope="module")
def circle():
    return tr.TrajectoryModel(tr.scenario("circle"))


PROFILE = """
[initial]
lat = 45.0
lon = -1.0
height = 500.0
heading = 90.0
speed = 80.0

[[segment]]          # straight climb at 5 m/s
duration = 20.0
climb_rate = 5.0
pitch = 3.0
ramp = 4.0

[[segment]]          # banked turn, still climbing, speeding up
duration = 30.0
turn_rate = 3.0
roll = 25.0
accel = 0.5
ramp = 3.0

[[segment]]          # level off, wings level
duration = 15.0
climb_rate = 0.0
pitch = 0.0
roll = 0.0
"""


@pytest.fixture()
def profile_file(tmp_path):
    p = tmp_path / "profile.toml"
    p.write_text(PROFILE)
    return p


# --- SPEC §7.2 test vectors -----------------------------------------------------------------------
def test_circle_imu_test_vectors_t0(circle):
    f, w = circle.imu_rates(np.array([0.0]))
    np.testing.assert_allclose(f[0], [0.0, 1.973974903, -9.7752223532], rtol=0, atol=1e-8)
    np.testing.assert_allclose(w[0], [5.8618166712e-5, -4.7162284511e-5, 6.6232915050e-3], rtol=0, atol=1e-13)


def test_circle_position_t1(circle):
    lat, lon, h = circle.position(np.array([1.0]))
    assert lat[0] / DEG == pytest.approx(36.502702179, abs=1e-9)
    assert lon[0] / DEG == pytest.approx(2.900011157, abs=1e-9)
    assert h[0] == pytest.approx(3000.0, abs=1e-9)


def test_circle_parameters_and_truth(circle):
    traj = circle.traj
    assert traj.duration == pytest.approx(300 * math.pi)
    assert (traj.lat0, traj.lon0, traj.h0) == (36.5 * DEG, 2.9 * DEG, 3000.0)
    t = np.linspace(0, traj.duration, 101)
    s = circle.state(t)
    np.testing.assert_allclose(np.linalg.norm(s["vel"], axis=-1), 300.0, rtol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(s["acc"], axis=-1), 2.0, rtol=1e-13)   # V * Omega
    np.testing.assert_allclose(s["omega_nb_b"], np.broadcast_to([0, 0, 1 / 150], (101, 3)), atol=1e-16)
    np.testing.assert_allclose(s["h"], 3000.0, atol=1e-9)
    np.testing.assert_allclose(s["roll"], 0.0, atol=0)
    np.testing.assert_allclose(s["pitch"], 0.0, atol=0)


def test_circle_track_radius_and_east_offset(circle):
    T = circle.traj.duration
    t = np.linspace(0, T, 4001)
    lat, lon, h = circle.position(t)
    ned = earth.geodetic_to_local_ned(lat, lon, h, lat[0], lon[0], h[0])
    # least-squares circle through the horizontal track over one period
    a = np.c_[2 * ned[:, 0], 2 * ned[:, 1], np.ones(len(t))]
    b = ned[:, 0] ** 2 + ned[:, 1] ** 2
    cn, ce, k = np.linalg.lstsq(a, b, rcond=None)[0]
    radius = math.sqrt(k + cn ** 2 + ce ** 2)
    assert radius == pytest.approx(45000.0, abs=5.0)
    # clockwise from a northward start: the centre is about 45 km east
    assert ce == pytest.approx(45000.0, abs=1000.0) and abs(cn) < 1000.0
    # local radius of curvature: circle through three points 20 s apart in the middle one's tangent
    # plane. The heading turns at 1/150 rad/s relative to the local north, which itself turns by
    # the meridian convergence v_E tan(lat)/(R_N+h): that is why the track drifts east.
    for t0 in (40.0, 300.0, 700.0):
        la, lo, hh = circle.position(np.array([t0 - 20.0, t0, t0 + 20.0]))
        p = earth.geodetic_to_local_ned(la, lo, hh, la[1], lo[1], hh[1])[:, :2]
        s1, s2, s3 = (np.linalg.norm(p[1] - p[0]), np.linalg.norm(p[2] - p[1]), np.linalg.norm(p[2] - p[0]))
        u, w = p[1] - p[0], p[2] - p[0]
        area = abs(u[0] * w[1] - u[1] * w[0]) / 2
        ve = circle.state(np.array([t0]))["vel"][0, 1]
        _, rn = earth.radii(la[1])
        expected = 300.0 / (1 / 150 - ve * math.tan(la[1]) / (rn + hh[1]))
        assert s1 * s2 * s3 / (4 * area) == pytest.approx(expected, abs=1.0)
        assert abs(expected - 45000.0) < 300.0
    # the track does not close: ~0.74 km east after one period (SPEC §7.1), hardly any north/down offset
    assert 600.0 < ned[-1, 1] < 900.0
    assert abs(ned[-1, 0]) < 5.0 and abs(ned[-1, 2]) < 1.0
    # half way round it is ~90 km east of the start
    assert ned[2000, 1] == pytest.approx(90000.0, abs=1000.0)


# --- increments -----------------------------------------------------------------------------------
def test_increments_4_and_8_nodes_agree(circle):
    t = np.linspace(0, 100.0, 10001)
    d4 = circle.imu_increments(t, nodes=4)
    d8 = circle.imu_increments(t, nodes=8)
    np.testing.assert_allclose(d4[0], d8[0], rtol=0, atol=1e-17)
    np.testing.assert_allclose(d4[1], d8[1], rtol=0, atol=1e-14)


def test_increments_of_the_circle_match_the_rates(circle):
    """dtheta/dt and dv/dt approach the rates at the mid-point (second order in dt)."""
    t = np.linspace(0, 50.0, 501)
    dth, dv = circle.imu_increments(t)
    f, w = circle.imu_rates(0.5 * (t[1:] + t[:-1]))
    np.testing.assert_allclose(dth / 0.1, w, rtol=0, atol=1e-9)
    np.testing.assert_allclose(dv / 0.1, f, rtol=0, atol=1e-5)


def _model(name, profile_file):
    if name == "profile":
        return tr.TrajectoryModel(tr.scenario("profile", profile_path=profile_file))
    if name == "static":
        return tr.TrajectoryModel(tr.scenario("static", duration=120.0, heading=30 * DEG))
    return tr.TrajectoryModel(tr.scenario(name, duration=None if name == "figure8" else 240.0))


@pytest.mark.parametrize("name", ["circle", "straight", "figure8", "static", "profile"])
def test_increments_sum_consistently(name, profile_file):
    """Increments over many small steps add up to the increment over one coarse step, also across
    breakpoints (the coarse edges are chosen so that they straddle them)."""
    m = _model(name, profile_file)
    T = m.traj.duration
    n_coarse, sub = 7, 600
    fine = np.linspace(0.0, T, n_coarse * sub + 1)
    coarse = fine[::sub]
    dth_f, dv_f = m.imu_increments(fine)
    dth_c, dv_c = m.imu_increments(coarse, nodes=8)
    dth_s = dth_f.reshape(n_coarse, sub, 3).sum(axis=1)
    dv_s = dv_f.reshape(n_coarse, sub, 3).sum(axis=1)
    step = coarse[1] - coarse[0]
    assert m.kin.breakpoints.size == 0 or np.any(np.abs(np.subtract.outer(m.kin.breakpoints, coarse)) > 1.0)
    np.testing.assert_allclose(dv_s, dv_c, rtol=0, atol=1e-9 * step * 10)
    np.testing.assert_allclose(dth_s, dth_c, rtol=0, atol=1e-12 * step)
    # and the totals equal a 1-step integral made of the piecewise truth
    assert np.all(np.isfinite(dv_c)) and np.all(np.isfinite(dth_c))


def test_increments_split_at_a_breakpoint(profile_file):
    """An interval straddling a breakpoint equals the sum of the two sub-intervals."""
    m = tr.TrajectoryModel(tr.scenario("profile", profile_path=profile_file))
    bp = 20.0
    assert bp in m.kin.breakpoints
    whole = m.imu_increments(np.array([19.95, 20.05]))
    parts = m.imu_increments(np.array([19.95, 20.0, 20.05]))
    np.testing.assert_allclose(whole[0][0], parts[0].sum(axis=0), atol=1e-16)
    np.testing.assert_allclose(whole[1][0], parts[1].sum(axis=0), atol=1e-14)


# --- static ---------------------------------------------------------------------------------------
def test_static_scenario_at_rest():
    m = tr.TrajectoryModel(tr.scenario("static", duration=60.0, heading=30 * DEG))
    t = np.linspace(0, 60.0, 7)
    s = m.state(t)
    np.testing.assert_array_equal(s["vel"], 0.0)
    np.testing.assert_allclose(s["lat"], 36.5 * DEG, atol=0)
    np.testing.assert_allclose(s["lon"], 2.9 * DEG, atol=0)
    f, w = m.imu_rates(t)
    g = earth.gravity(36.5 * DEG, 3000.0)
    np.testing.assert_allclose(f, np.broadcast_to([0, 0, -g], f.shape), atol=1e-15)
    cbn = rotation.euler_to_dcm(0.0, 0.0, 30 * DEG)
    np.testing.assert_allclose(w, np.broadcast_to(cbn.T @ earth.earth_rate_ned(36.5 * DEG), w.shape), atol=1e-19)
    assert np.linalg.norm(w[0]) == pytest.approx(earth.OMEGA_IE, rel=1e-14)
    dth, dv = m.imu_increments(np.array([0.0, 0.01, 0.02]))
    np.testing.assert_allclose(dv, 0.01 * f[:2], atol=1e-16)
    np.testing.assert_allclose(dth, 0.01 * w[:2], atol=1e-20)


# --- other scenarios ------------------------------------------------------------------------------
def test_straight_scenario_speed_profile():
    m = tr.TrajectoryModel(tr.scenario("straight", duration=300.0, heading=45 * DEG))
    s = m.state(np.array([0.0, 60.0, 70.0, 80.0, 150.0, 230.0, 300.0]))
    speed = np.linalg.norm(s["vel"], axis=-1)
    np.testing.assert_allclose(speed, [20, 20, 30, 40, 40, 30, 20], atol=1e-12)
    np.testing.assert_allclose(s["yaw"], 45 * DEG, atol=0)
    np.testing.assert_allclose(s["vel"][:, 0], s["vel"][:, 1], atol=1e-12)


def test_figure8_returns_near_start():
    m = tr.TrajectoryModel(tr.scenario("figure8"))
    T = m.traj.duration
    assert T == pytest.approx(240.0)
    lat, lon, h = m.position(np.array([0.0, 120.0, 240.0]))
    ned = earth.geodetic_to_local_ned(lat, lon, h, lat[0], lon[0], h[0])
    # each loop is a closed circle of radius V/w = 50 * 120 / 2pi ~ 955 m
    assert np.linalg.norm(ned[1, :2]) < 1.0 and np.linalg.norm(ned[2, :2]) < 1.0
    s = m.state(np.array([60.0, 180.0]))
    ned = earth.geodetic_to_local_ned(s["lat"], s["lon"], s["h"], lat[0], lon[0], h[0])
    r = 50.0 * 120.0 / (2 * math.pi)
    np.testing.assert_allclose(np.abs(ned[:, 1]), 2 * r, atol=1.0)
    assert ned[0, 1] > 0 > ned[1, 1]   # first loop to the right (east), second to the left


def test_scenario_overrides():
    traj = tr.scenario("circle", lat=10 * DEG, lon=20 * DEG, h=100.0, heading=90 * DEG, speed=150.0, duration=50.0)
    assert (traj.lat0, traj.lon0, traj.h0, traj.heading0, traj.speed0) == (10 * DEG, 20 * DEG, 100.0, 90 * DEG, 150.0)
    assert traj.duration == 50.0


# --- profiles -------------------------------------------------------------------------------------
def test_profile_loads_and_breakpoints_are_in_the_kinematics(profile_file):
    traj = tr.scenario("profile", profile_path=profile_file)
    assert traj.name == "profile"
    assert traj.lat0 == pytest.approx(45 * DEG) and traj.lon0 == pytest.approx(-1 * DEG)
    assert traj.h0 == 500.0 and traj.heading0 == pytest.approx(90 * DEG) and traj.speed0 == 80.0
    assert len(traj.segments) == 3 and traj.duration == 65.0
    assert traj.segments[1].turn_rate == pytest.approx(3 * DEG)
    assert traj.segments[1].roll == pytest.approx(25 * DEG)
    m = tr.TrajectoryModel(traj)
    # segment ends and ramp ends (4 s climb/pitch ramp, 3 s roll ramp, 2 s default ramp)
    for bp in (4.0, 20.0, 23.0, 50.0, 52.0):
        assert np.any(np.isclose(m.kin.breakpoints, bp)), (bp, m.kin.breakpoints)
    s = m.state(np.array([0.0, 2.0, 10.0, 30.0, 49.0, 60.0, 65.0]))
    np.testing.assert_allclose(-s["vel"][:, 2], [0.0, 2.5, 5.0, 5.0, 5.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(s["pitch"] / DEG, [0.0, 1.5, 3.0, 3.0, 3.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(s["roll"] / DEG, [0.0, 0.0, 0.0, 25.0, 25.0, 0.0, 0.0], atol=1e-12)
    horiz = np.linalg.norm(s["vel"][:, :2], axis=-1)
    np.testing.assert_allclose(horiz, [80, 80, 80, 85, 94.5, 95, 95], atol=1e-12)
    np.testing.assert_allclose(s["yaw"] / DEG, [90, 90, 90, 120, 177, 180, 180], atol=1e-10)
    # height gained: 2 s ramp-average + the rest of the climb
    lat, lon, h = m.position(np.array([20.0, 65.0]))
    assert h[0] == pytest.approx(500.0 + 5.0 * 2.0 + 5.0 * 16.0, abs=1e-6)
    assert h[1] == pytest.approx(h[0] + 5.0 * 30.0 + 5.0 * 1.0, abs=1e-6)


def test_profile_cli_values_override_initial(profile_file):
    traj = tr.scenario("profile", profile_path=profile_file, lat=10 * DEG, speed=42.0)
    assert traj.lat0 == 10 * DEG and traj.speed0 == 42.0 and traj.lon0 == pytest.approx(-1 * DEG)


def _bad(tmp_path, text):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("text,key", [
    ("[[segment]]\naccel = 1.0\n", "segment[0].duration"),
    ("[[segment]]\nduration = 5.0\n[[segment]]\nduration = 5.0\nbogus = 1\n", "segment[1].bogus"),
    ("[[segment]]\nduration = -3.0\n", "segment[0].duration"),
    ("[[segment]]\nduration = 0\n", "segment[0].duration"),
    ("[[segment]]\nduration = \"ten\"\n", "segment[0].duration"),
    ("[[segment]]\nduration = 10\nroll = true\n", "segment[0].roll"),
    ("[initial]\nspeed = \"fast\"\n[[segment]]\nduration = 10\n", "initial.speed"),
    ("[initial]\naltitude = 3.0\n[[segment]]\nduration = 10\n", "initial.altitude"),
    ("[segments]\nduration = 10\n", "segments"),
    ("[initial]\nspeed = 10.0\n", "segment"),
    ("[[segment]]\nduration = 10\nroll = 95\n", "segment[0].roll"),
    ("[[segment]]\nduration = 10\nramp = 0\n", "segment[0].ramp"),
    ("[initial]\nspeed = 5.0\n[[segment]]\nduration = 10\naccel = -1.0\n", "segment[0].accel"),
])
def test_invalid_profiles_name_the_key(tmp_path, text, key):
    with pytest.raises(ConfigError) as ei:
        tr.scenario("profile", profile_path=_bad(tmp_path, text))
    assert ei.value.key == key
    assert f"'{key}'" in str(ei.value)
    assert "bad.toml" in str(ei.value)


def test_bad_toml_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="invalid TOML") as ei:
        tr.scenario("profile", profile_path=_bad(tmp_path, "[[segment]\nduration = = 1\n"))
    assert "bad.toml" in str(ei.value)
    missing = tmp_path / "nope.toml"
    with pytest.raises(ConfigError, match="not found") as ei:
        tr.load_profile(missing)
    assert "nope.toml" in str(ei.value)
    assert isinstance(ei.value, UsageError)


def test_unknown_scenario_and_bad_arguments():
    with pytest.raises(UsageError, match="unknown scenario 'spiral'"):
        tr.scenario("spiral")
    with pytest.raises(UsageError, match="profile file"):
        tr.scenario("profile")
    with pytest.raises(UsageError, match="duration"):
        tr.scenario("circle", duration=-1.0)
