"""Tests of the GPS and magnetometer models (insgps_cli.sim.gnss): SPEC §5.4, §6.5, §7.3."""

from __future__ import annotations

import math

import numpy as np
import pytest

from insgps_cli import earth
from insgps_cli.errors import ConfigError, UsageError
from insgps_cli.rotation import euler_to_quat, quat_to_dcm
from insgps_cli.sim import gnss as G

LAT0, LON0, H0 = math.radians(36.5), math.radians(2.9), 3000.0


def _track(m, yaw=0.0, v=(0.0, 0.0, 0.0), yaw_rate=0.0):
    """m epochs at one place (positions are not integrated: only the measurement model is tested).

    omega_ib^b = C_n^b omega_in^n + [0, 0, yaw_rate] (body not rotating relative to NED but for yaw)."""
    t = np.arange(m, dtype=float)
    lat, lon, h = np.full(m, LAT0), np.full(m, LON0), np.full(m, H0)
    vel = np.tile(np.asarray(v, dtype=float), (m, 1))
    q = np.tile(euler_to_quat(0.0, 0.0, yaw), (m, 1))
    w_in = earth.earth_rate_ned(lat) + earth.transport_rate_ned(lat, h, vel)
    w_ib = np.einsum("kji,kj->ki", quat_to_dcm(q), w_in) + [0.0, 0.0, yaw_rate]
    return t, lat, lon, h, vel, q, w_ib


def _ned(gps):
    return earth.geodetic_to_local_ned(gps.lat, gps.lon, gps.h, LAT0, LON0, H0)


def test_noise_std_matches_sigma():
    m = 20_000
    spec = G.get_gps_preset("realistic")
    assert spec.sigma_pos == (2.0, 2.0, 4.0) and spec.sigma_vel == (0.1, 0.1, 0.1)
    gps = G.simulate_gps(*_track(m), spec, np.random.default_rng(1))
    d = _ned(gps)
    np.testing.assert_allclose(d.std(axis=0), [2.0, 2.0, 4.0], rtol=0.02)
    np.testing.assert_allclose(d.mean(axis=0), 0.0, atol=0.1)
    np.testing.assert_allclose(gps.vel.std(axis=0), 0.1, rtol=0.02)
    np.testing.assert_allclose(gps.pos_cov[0], np.diag([4.0, 4.0, 16.0]))
    np.testing.assert_allclose(gps.vel_cov[-1], np.diag([0.01, 0.01, 0.01]))
    assert gps.pos_cov.shape == (m, 3, 3) and gps.vel.shape == (m, 3)


def test_noise_is_applied_per_ned_axis():
    spec = G.GpsSpec(sigma_pos=(1.0, 3.0, 5.0), sigma_vel=(0.1, 0.2, 0.3))
    gps = G.simulate_gps(*_track(20_000, v=(200.0, -100.0, 5.0)), spec, np.random.default_rng(6))
    np.testing.assert_allclose(_ned(gps).std(axis=0), [1.0, 3.0, 5.0], rtol=0.02)
    np.testing.assert_allclose((gps.vel - [200.0, -100.0, 5.0]).std(axis=0), [0.1, 0.2, 0.3], rtol=0.02)
    np.testing.assert_allclose(np.diagonal(gps.pos_cov, axis1=1, axis2=2), np.tile([1.0, 9.0, 25.0], (20_000, 1)))


def test_thesis_preset_is_spec_default():
    s = G.get_gps_preset("thesis")
    assert s.sigma_pos == (0.1, 0.1, 0.1) and s.sigma_vel == (0.1, 0.1, 0.1) and s.rate == 1.0
    assert G.GpsSpec() == s
    gps = G.simulate_gps(*_track(20_000), s, np.random.default_rng(2))
    np.testing.assert_allclose(_ned(gps).std(axis=0), 0.1, rtol=0.02)


def test_outages_remove_the_right_epochs_and_keep_the_other_noise():
    track = _track(100)
    spec = G.GpsSpec(outages=[(10.0, 5.0), (50.0, 0.5)])
    gps = G.simulate_gps(*track, spec, np.random.default_rng(3))
    full = G.simulate_gps(*track, G.GpsSpec(), np.random.default_rng(3))
    expected = [k for k in range(100) if not (10 <= k < 15 or k == 50)]
    np.testing.assert_array_equal(gps.t, np.array(expected, dtype=float))
    np.testing.assert_array_equal(gps.lat, full.lat[expected])
    np.testing.assert_array_equal(gps.vel, full.vel[expected])
    assert len(gps.pos_cov) == len(gps.vel_cov) == len(expected)


def test_same_seed_same_fixes():
    track = _track(50)
    a = G.simulate_gps(*track, G.GpsSpec(), np.random.default_rng(4))
    b = G.simulate_gps(*track, G.GpsSpec(), np.random.default_rng(4))
    c = G.simulate_gps(*track, G.GpsSpec(), np.random.default_rng(5))
    np.testing.assert_array_equal(a.lat, b.lat)
    assert not np.array_equal(a.lat, c.lat)


@pytest.mark.parametrize("yaw, expected", [(0.0, [1.0, 0.0, 0.0]), (math.pi / 2, [0.0, 1.0, 0.0])])
def test_lever_arm_position(yaw, expected):
    spec = G.GpsSpec(sigma_pos=0.0, sigma_vel=0.0, lever_arm=(1.0, 0.0, 0.0))
    gps = G.simulate_gps(*_track(3, yaw=yaw, v=(100.0, 50.0, 0.0)), spec, np.random.default_rng(0))
    np.testing.assert_allclose(_ned(gps), np.tile(expected, (3, 1)), atol=1e-6)
    # body not rotating relative to NED: the antenna moves with the IMU
    np.testing.assert_allclose(gps.vel, np.tile([100.0, 50.0, 0.0], (3, 1)), atol=1e-12)


def test_lever_arm_velocity_from_yaw_rate():
    r = 0.2  # rad/s about body z (down): a 1 m forward antenna moves right (east when north-pointing)
    spec = G.GpsSpec(sigma_pos=0.0, sigma_vel=0.0, lever_arm=(1.0, 0.0, 0.0))
    gps = G.simulate_gps(*_track(3, v=(30.0, 0.0, 0.0), yaw_rate=r), spec, np.random.default_rng(0))
    np.testing.assert_allclose(gps.vel, np.tile([30.0, r, 0.0], (3, 1)), atol=1e-12)


def test_lever_arm_down_moves_antenna_down():
    spec = G.GpsSpec(sigma_pos=0.0, sigma_vel=0.0, lever_arm=(0.0, 0.0, -1.5))
    gps = G.simulate_gps(*_track(2), spec, np.random.default_rng(0))
    np.testing.assert_allclose(gps.h, H0 + 1.5, atol=1e-9)


def test_gps_epochs():
    t = np.arange(0, 10.0, 0.01)              # 100 Hz
    np.testing.assert_array_equal(G.gps_epochs(t, 1.0), np.arange(0, 1000, 100))
    np.testing.assert_array_equal(G.gps_epochs(t, 5.0)[:3], [0, 20, 40])
    np.testing.assert_array_equal(G.gps_epochs(t, 100.0), np.arange(1000))
    np.testing.assert_array_equal(G.gps_epochs(t + 0.01, 1.0)[:2], [99, 199])   # fixes on whole seconds
    with pytest.raises(UsageError):
        G.gps_epochs(t, 3.0)
    with pytest.raises(UsageError):
        G.gps_epochs(t, 200.0)


def test_mag_identity_and_yaw():
    spec = G.MagSpec()
    np.testing.assert_allclose(spec.reference_ned, [18e-6, 0.0, 45e-6])
    mag = G.simulate_mag(np.arange(4.0), np.tile([1.0, 0, 0, 0], (4, 1)), spec, np.random.default_rng(0))
    np.testing.assert_array_equal(mag.field, np.tile([18e-6, 0.0, 45e-6], (4, 1)))
    q = np.tile(euler_to_quat(0.0, 0.0, math.pi / 2), (2, 1))   # heading east: north is on the left (-y)
    mag = G.simulate_mag(np.arange(2.0), q, spec, np.random.default_rng(0))
    np.testing.assert_allclose(mag.field, np.tile([0.0, -18e-6, 45e-6], (2, 1)), atol=1e-18)


def test_mag_noise():
    spec = G.get_mag_preset("realistic")
    n = 50_000
    mag = G.simulate_mag(np.arange(float(n)), np.tile([1.0, 0, 0, 0], (n, 1)), spec, np.random.default_rng(1))
    np.testing.assert_allclose((mag.field - spec.reference_ned).std(axis=0), 0.1e-6, rtol=0.02)


def test_unknown_presets_list_names():
    with pytest.raises(UsageError, match="thesis, realistic"):
        G.get_gps_preset("rtk")
    with pytest.raises(UsageError, match="thesis, realistic"):
        G.get_mag_preset("x")


def test_spec_from_mapping():
    s = G.gps_spec_from_mapping({"preset": "realistic", "lever_arm": [0.5, 0, -1], "outages": [[100, 30]]})
    assert s.sigma_pos == (2.0, 2.0, 4.0) and s.lever_arm == (0.5, 0.0, -1.0) and s.outages == ((100.0, 30.0),)
    with pytest.raises(ConfigError) as exc:
        G.gps_spec_from_mapping({"sigma_pos": [1, -1, 1]}, "a.toml", section="gps")
    assert exc.value.key == "gps.sigma_pos"
    with pytest.raises(ConfigError) as exc:
        G.gps_spec_from_mapping({"outage": []}, "a.toml", section="gps")
    assert exc.value.key == "gps.outage"
    with pytest.raises(ConfigError) as exc:
        G.gps_spec_from_mapping({"outages": [[1, 2, 3]]}, "a.toml", section="gps")
    assert exc.value.key == "gps.outages"
    with pytest.raises(ConfigError) as exc:
        G.mag_spec_from_mapping({"rate": 0}, "a.toml", section="mag")
    assert exc.value.key == "mag.rate"
    assert G.mag_spec_from_mapping({"noise": 1e-7}).noise == (1e-7, 1e-7, 1e-7)
