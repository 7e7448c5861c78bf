"""Strapdown mechanization (SPEC §3) on exact ideal IMU data (SPEC §7).

The acceptance test of the foundation: Algorithm B reproduces the noise-free circle over one full
period (300π s at 100 Hz) to 0.13 mm / 2e-11 rad; Algorithm A (first order on rate samples) is
off by about 8 m.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from insgps_cli import earth, mechanization as mech, rotation
from insgps_cli.sim import trajectory as tr

RATE = 100.0

PROFILE = """
[initial]
speed = 60.0
heading = 30.0

[[segment]]
duration = 20.0
climb_rate = 4.0
pitch = 4.0
ramp = 3.0

[[segment]]
duration = 40.0
turn_rate = 2.0
roll = 15.0
accel = 0.5

[[segment]]
duration = 30.0
climb_rate = 0.0
pitch = 0.0
roll = -10.0
turn_rate = -1.5
"""


def _run(traj, algorithm="B", rate=RATE):
    m = tr.TrajectoryModel(traj)
    T = traj.duration
    n = int(round(T * rate))
    t = np.linspace(0.0, T, n + 1)
    s = m.state(t)
    s0 = (s["lat"][0], s["lon"][0], s["h"][0], *s["vel"][0], *s["quat"][0])
    dt = np.diff(t)
    if algorithm == "B":
        dth, dv = m.imu_increments(t)
        out = mech.mechanize(s0, dt, dtheta=dth, dv=dv, algorithm="B")
    else:
        f, w = m.imu_rates(t[:-1])
        out = mech.mechanize(s0, dt, gyro=w, accel=f, algorithm="A")
    assert out.shape == (n, 10)
    pos = np.linalg.norm(earth.geodetic_to_ecef(out[:, 0], out[:, 1], out[:, 2])
                         - earth.geodetic_to_ecef(s["lat"][1:], s["lon"][1:], s["h"][1:]), axis=-1)
    vel = np.linalg.norm(out[:, 3:6] - s["vel"][1:], axis=-1)
    att = np.linalg.norm(rotation.attitude_error_phi(out[:, 6:], s["quat"][1:]), axis=-1)
    return {"pos": pos, "vel": vel, "att": att, "out": out}


@pytest.fixture(scope="module")
def circle_b():
    return _run(tr.scenario("circle"), "B")


@pytest.fixture(scope="module")
def circle_a():
    return _run(tr.scenario("circle"), "A")


def test_acceptance_circle_algorithm_b(circle_b):
    e = circle_b
    assert len(e["pos"]) == int(round(300 * math.pi * RATE))
    # the acceptance bounds of the issue
    assert e["pos"][-1] <= 0.01
    assert e["att"][-1] <= 1e-6
    assert e["vel"][-1] <= 1e-5
    # tighter, so that a regression shows (measured: 0.13 mm, 1.8e-7 m/s, 2.0e-11 rad; SPEC §3.4)
    assert e["pos"].max() <= 1e-3
    assert e["vel"].max() <= 2e-6
    assert e["att"].max() <= 1e-9
    q = e["out"][:, 6:]
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-14)


def test_circle_algorithm_a_is_first_order(circle_a, circle_b):
    a = circle_a
    # SPEC §3.3: about 8 m, 6 mm/s and 1e-4 deg (measured 7.9 m, 6.7 mm/s, 1.5e-6 rad)
    assert 5.0 <= a["pos"][-1] <= 12.0
    assert a["vel"][-1] <= 0.03
    assert a["att"][-1] <= 1e-5
    assert a["pos"][-1] > 1e3 * circle_b["pos"][-1]


def test_algorithm_a_converges_at_first_order():
    """Halving the step halves Algorithm A's error (and B stays at the sub-mm level)."""
    traj = tr.scenario("circle", duration=120.0)
    e50 = _run(traj, "A", rate=50.0)["pos"][-1]
    e100 = _run(traj, "A", rate=100.0)["pos"][-1]
    assert e50 / e100 == pytest.approx(2.0, rel=0.15)


@pytest.mark.parametrize("name,duration,bound_pos,bound_vel,bound_att", [
    # measured: figure8 240 s 5.4e-4 m / 4.5e-6 m/s / 4.2e-11 rad; straight 240 s 7e-8 m / 6e-10 m/s / 8e-15 rad
    ("figure8", 240.0, 2.5e-3, 2e-5, 2e-10),
    ("straight", 240.0, 5e-7, 5e-9, 1e-13),
])
def test_algorithm_b_other_scenarios(name, duration, bound_pos, bound_vel, bound_att):
    e = _run(tr.scenario(name, duration=duration), "B")
    assert e["pos"].max() < bound_pos
    assert e["vel"].max() < bound_vel
    assert e["att"].max() < bound_att


# measured over the 90 s profile at 100 Hz: B 1.07e-3 m / 4.7e-5 m/s / 1.2e-7 rad (the increments
# integrate w_ib^b componentwise, which is not the exact rotation vector while roll/pitch ramp during a
# turn, SPEC §7.2); A 2.0 m
PROFILE_BOUNDS = (5e-3, 2e-4, 5e-7)


def test_algorithm_b_profile(tmp_path):
    p = tmp_path / "p.toml"
    p.write_text(PROFILE)
    e = _run(tr.scenario("profile", profile_path=p), "B")
    a = _run(tr.scenario("profile", profile_path=p), "A")
    assert e["pos"].max() < PROFILE_BOUNDS[0]
    assert e["vel"].max() < PROFILE_BOUNDS[1]
    assert e["att"].max() < PROFILE_BOUNDS[2]
    assert a["pos"].max() > 10 * e["pos"].max()


@pytest.mark.parametrize("algorithm", ["B", "A"])
def test_static_stays_put(algorithm):
    e = _run(tr.scenario("static", duration=60.0, heading=0.7), algorithm)
    assert e["pos"].max() < 1e-6
    assert e["vel"].max() < 1e-9
    assert e["att"].max() < 1e-12


def test_step_b_at_rest_with_earth_rate_increments():
    """One step at rest: the increments of an ideal stationary IMU leave the state unchanged."""
    lat, h, dt = 0.6, 100.0, 0.01
    q = rotation.euler_to_quat(0.1, -0.2, 1.0)
    cbn = rotation.quat_to_dcm(q)
    g = earth.gravity(lat, h)
    dth = (cbn.T @ earth.earth_rate_ned(lat) * dt).tolist()
    dv = (cbn.T @ np.array([0.0, 0.0, -g]) * dt).tolist()
    s0 = (lat, 0.2, h, 0.0, 0.0, 0.0, *q.tolist())
    s = np.array(s0)
    for _ in range(100):
        mech.step_b(s, *dth, *dv, *dth, *dv, dt)      # in place
    np.testing.assert_allclose(s[:2], s0[:2], rtol=0, atol=1e-15)
    assert s[2] == pytest.approx(h, abs=1e-9)
    np.testing.assert_allclose(s[3:6], 0.0, atol=1e-12)
    rotation_err = rotation.attitude_error_phi(np.array(s[6:]), q)
    assert np.linalg.norm(rotation_err) < 1e-13


def test_step_b_free_fall_without_increments():
    """No specific force: the body falls with gravity (plus Coriolis) and does not rotate relative to
    inertial space, so it turns relative to NED at -omega_ie."""
    lat, h, dt = 0.6, 1000.0, 0.01
    q = np.array([1.0, 0.0, 0.0, 0.0])
    s = np.array((lat, 0.0, h, 0.0, 0.0, 0.0, *q.tolist()))
    z = [0.0, 0.0, 0.0]
    for _ in range(100):
        mech.step_b(s, *z, *z, *z, *z, dt)            # in place
    g = earth.gravity(lat, h)
    assert s[5] == pytest.approx(g * 1.0, rel=1e-5)
    assert s[2] == pytest.approx(h - 0.5 * g * 1.0, abs=1e-3)
    phi = rotation.attitude_error_phi(np.array(s[6:]), q)
    # C_est = Exp(-zeta) C_true, zeta ~ omega_ie^n * 1 s
    np.testing.assert_allclose(phi, earth.earth_rate_ned(lat) * 1.0, rtol=0, atol=1e-9)


def test_mechanize_rejects_unknown_algorithm():
    with pytest.raises(ValueError):
        mech.mechanize((0.0,) * 6 + (1.0, 0, 0, 0), np.ones(1), dtheta=np.zeros((1, 3)), dv=np.zeros((1, 3)),
                       algorithm="C")
