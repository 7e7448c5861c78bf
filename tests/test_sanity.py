"""Load-time sanity checks (insgps_cli.sanity): no finding on our own generated logs, and for each
fault a generated log mutated to show it gives the specific warning or error."""

from __future__ import annotations

import dataclasses
import functools
import math
import re

import numpy as np
import pytest

from insgps_cli.errors import LogError
from insgps_cli.sanity import check_log, run_checks
from insgps_cli.sim import gnss, sensors
from insgps_cli.sim.generate import generate
from insgps_cli.sim.trajectory import scenario

SCENARIOS = ("circle", "straight", "figure8", "static")
PRESETS = ("ideal", "thesis", "consumer", "tactical", "navigation")
#: short durations; figure8 150 s covers both turn directions (the with-bias turn fit)
DURATION = {"circle": 60.0, "straight": 60.0, "figure8": 150.0, "static": 30.0}
FLU = np.array([1.0, -1.0, -1.0])
DEG = 180.0 / math.pi


@functools.lru_cache(maxsize=None)
def make(sc="figure8", preset="tactical", sampling="average", duration=None, seed=1, mag=True):
    gps_name = "thesis" if preset in ("thesis", "ideal") else "realistic"
    return generate(scenario(sc, duration=duration or DURATION[sc]), imu_rate=100.0,
                    imu_spec=sensors.get_preset(preset), preset_name=preset,
                    gps_spec=gnss.get_gps_preset(gps_name), gps_preset=gps_name,
                    mag_spec=dataclasses.replace(gnss.get_mag_preset("thesis"), rate=10.0) if mag else None,
                    seed=seed, imu_sampling=sampling)


def imu_with(log, **kw):
    return log.with_(imu=dataclasses.replace(log.imu, **kw))


def gps_with(log, **kw):
    return log.with_(gps=dataclasses.replace(log.gps, **kw))


def imu_rows(log, idx):
    i = log.imu
    return imu_with(log, **{k: getattr(i, k)[idx] for k in ("t", "gyro", "accel", "dtheta", "dv")})


def codes(log):
    return [f.code for f in run_checks(log, "x.log").findings]


def finding(log, code):
    rep = run_checks(log, "x.log")
    hits = [f for f in rep.findings if f.code == code]
    assert hits, f"expected {code}, got {[(f.code, f.message) for f in rep.findings]}"
    return hits[0]


# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("sampling", ["average", "instantaneous"])
@pytest.mark.parametrize("preset", PRESETS)
@pytest.mark.parametrize("sc", SCENARIOS)
def test_generated_logs_are_clean(sc, preset, sampling):
    log = make(sc, preset, sampling)
    rep = run_checks(log, "x.log")
    assert [f.message for f in rep.findings] == []
    out, warnings = check_log(log, "x.log")
    assert warnings == []
    np.testing.assert_array_equal(out.imu.gyro, log.imu.gyro)
    np.testing.assert_array_equal(out.gps.lat, log.gps.lat)
    g = rep.facts["gravity"]
    assert abs(g["ratio"] - 1) < 0.05                 # gravity magnitude measured, not skipped
    assert g["direction_frd"][2] < -0.9


def test_turn_fit_confirms_rad_s_on_figure8():
    turn = run_checks(make("figure8"), "x").facts["gyro"]["turn"]
    assert turn["used"] and turn["method"] == "with bias" and turn["verdict"] == "ok"
    assert abs(turn["ratio"] - 1) < 0.1 and turn["r2"] > 0.95


def test_check_log_puts_reader_warnings_first():
    log = make()
    log = log.with_(meta={**log.meta, "warnings": ["3 duplicate IMU messages dropped"]})
    acc = log.imu.accel.copy()
    acc[10] = np.nan
    _, w = check_log(imu_with(log, accel=acc), "x.log")
    assert w[0] == "3 duplicate IMU messages dropped"
    assert "1 of 15001 rows with NaN/Inf" in w[1]


# ------------------------------------------------------------------------------------------------ accelerometer
@pytest.mark.parametrize("sc", ["straight", "static", "circle", "figure8"])
def test_accel_in_g(sc):
    log = make(sc, "consumer")
    f = finding(imu_with(log, accel=log.imu.accel / 9.80665, dv=log.imu.dv / 9.80665), "accel-units")
    assert "units of g" in f.message and f.stream == "imu" and 'units.accel = "g"' in f.message
    assert codes(log) == []


def test_accel_as_increments_and_mg():
    log = make("straight")
    assert "velocity increments" in finding(imu_with(log, accel=log.imu.dv), "accel-units").message
    assert "milli-g" in finding(imu_with(log, accel=log.imu.accel * 1000 / 9.80665), "accel-units").message


def test_accel_scale_error_outside_tolerance():
    log = make("static")
    f = finding(imu_with(log, accel=log.imu.accel * 1.2), "accel-gravity")
    assert re.search(r"m/s\^2 \(\+(19\.[5-9]|20\.[0-4]) %\): check the accelerometer units", f.message), f.message


@pytest.mark.parametrize("sc", ["static", "straight", "circle", "figure8"])
def test_flu_axes(sc):
    log = make(sc)
    i = log.imu
    flipped = imu_with(log, accel=i.accel * FLU, gyro=i.gyro * FLU, dv=i.dv * FLU, dtheta=i.dtheta * FLU)
    f = finding(flipped, "accel-z-up")
    assert "--imu-frame flu" in f.message and "FLU" in f.message
    assert "gyro-sign" not in codes(flipped)        # gyro and accel flipped together: consistent


def test_imu_mounted_on_its_side():
    log = make("static")
    rot = np.array([[0, 0, 1.0], [0, 1, 0], [-1, 0, 0]])          # body z -> sensor x
    f = finding(imu_with(log, accel=log.imu.accel @ rot.T, gyro=log.imu.gyro @ rot.T), "accel-tilted")
    assert "body -x" in f.message


# ------------------------------------------------------------------------------------------------ gyro
def test_gyro_deg_s_by_turns():
    log = make("figure8", "consumer")
    f = finding(imu_with(log, gyro=log.imu.gyro * DEG, dtheta=log.imu.dtheta * DEG), "gyro-deg")
    assert "deg/s" in f.message and "course change" in f.message


def test_gyro_deg_s_by_turns_steady_turn():
    log = make("figure8", "tactical", duration=100.0)      # one loop direction only: steady-turn fit
    assert run_checks(log, "x").facts["gyro"]["turn"]["method"] == "steady turn"
    assert "gyro-deg" in codes(imu_with(log, gyro=log.imu.gyro * DEG))


def test_gyro_deg_s_at_rest_for_a_good_gyro():
    log = make("static", "navigation", duration=60.0)
    f = finding(imu_with(log, gyro=log.imu.gyro * DEG), "gyro-deg")
    assert "earth rate" in f.message
    assert codes(log) == []


def test_gyro_deg_s_by_range():
    log = make("static", "tactical")
    g = log.imu.gyro.copy()
    g[1000:1100, 2] = 90.0                         # a 90 deg/s turn given in deg/s = "90 rad/s"
    f = finding(imu_with(log, gyro=g), "gyro-deg")
    assert "exceed 35 rad/s" in f.message


def test_gyro_frame_differs_from_accel():
    log = make("figure8", "tactical")
    f = finding(imu_with(log, gyro=log.imu.gyro * FLU), "gyro-sign")
    assert "wrong way" in f.message


def test_gyro_rad_s_declared_as_deg_s():
    log = make("figure8", "tactical")
    assert "gyro-scale" in codes(imu_with(log, gyro=log.imu.gyro / DEG))


# ------------------------------------------------------------------------------------------------ GPS
@pytest.mark.parametrize("sc", ["circle", "straight", "figure8", "static"])
def test_lat_lon_swapped_against_truth(sc):
    log = make(sc)
    f = finding(gps_with(log, lat=log.gps.lon, lon=log.gps.lat), "gps-latlon-swapped")
    assert "truth" in f.message and "swapped" in f.message


def test_lat_lon_swapped_against_velocity():
    # start at 10 N 60 E: swapped, the "longitude" is 10 deg and the "latitude" 60 deg
    traj = scenario("figure8", lat=math.radians(10.0), lon=math.radians(60.0), duration=60.0)
    log = generate(traj, imu_rate=50.0, imu_spec=sensors.get_preset("tactical"), preset_name="tactical",
                   gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic", mag_spec=None, seed=3)
    assert codes(log) == []
    swapped = gps_with(log, lat=log.gps.lon, lon=log.gps.lat).with_(truth=None)
    f = finding(swapped, "gps-latlon-swapped")
    assert "cos(lat)" in f.message
    # the same motion with the velocity in ENU order is told apart (longitude far from 0)
    enu = gps_with(log, vel=log.gps.vel[:, [1, 0, 2]]).with_(truth=None)
    assert codes(enu) == ["gps-vel-enu"]
    # with the truth present the gyro is judged against the truth, not the suspect GPS velocity
    log = make("figure8")
    assert codes(gps_with(log, vel=log.gps.vel[:, [1, 0, 2]])) == ["gps-vel-enu"]


def test_lat_out_of_range_is_an_error():
    log = make()
    lat = log.gps.lat.copy()
    lat[7] = math.radians(95.0)
    bad = gps_with(log, lat=lat)
    with pytest.raises(LogError) as ei:
        check_log(bad, "run.mcap")
    msg = str(ei.value)
    assert msg.startswith("run.mcap (GPS fix 8, t = 7.000 s): GPS: latitude 95 deg out of range")
    assert "a corrupt fix?" in msg
    with pytest.raises(LogError, match=r"92\.9 deg out of range .*151 of 151 fixes.*are latitude and longitude swapped"):
        check_log(gps_with(log, lat=log.gps.lon + math.radians(90.0), lon=log.gps.lat), "run.mcap")
    lon = log.gps.lon.copy()
    lon[3] = math.radians(200.0)
    with pytest.raises(LogError, match="longitude 200 deg out of range"):
        check_log(gps_with(log, lon=lon), "run.mcap")


def test_gps_not_overlapping_imu_is_an_error():
    log = make()
    with pytest.raises(LogError, match=r"GPS: times 1000\.000 \.\. 1150\.000 s do not overlap the IMU's 0\.000"):
        check_log(gps_with(log, t=log.gps.t + 1000.0), "x")
    f = finding(gps_with(log, t=log.gps.t + 604800.0 * 3), "gps-no-overlap")
    assert "whole number of GPS weeks" in f.message and f.level == "error"


def test_gps_partly_outside_imu():
    log = make()
    assert "gps-partial-overlap" in codes(gps_with(log, t=log.gps.t + 50.0))


def test_gps_without_covariance():
    log = make()
    f = finding(gps_with(log, pos_cov=None), "gps-no-cov")
    assert f.message.startswith("GPS: GPS has no covariance: the [gps] sigma_pos of the tuning is used")
    assert "2, 2, 4 m" in f.message and "0.1 m" in f.message
    cov = log.gps.pos_cov.copy()
    cov[:10] = np.nan                              # e.g. NavSatFix covariance type 0 (unknown)
    assert "10 of 151 fixes have no covariance" in finding(gps_with(log, pos_cov=cov), "gps-partial-cov").message
    assert "gps-vel-no-cov" in codes(gps_with(log, vel_cov=None))


def test_gps_jump():
    log = make()
    lat = log.gps.lat.copy()
    lat[20] += 0.01                               # 64 km
    f = finding(gps_with(log, lat=lat), "gps-jumps")
    assert "2 jumps" in f.message and "t = 19.000 s" in f.message


def test_gps_in_radians_read_as_degrees():
    log = make("figure8")
    g = log.gps
    # the reader took radian values for degrees: lat/lon 57.3x too small
    f = finding(gps_with(log, lat=g.lat / DEG, lon=g.lon / DEG).with_(truth=None), "gps-latlon-radians")
    assert "radians" in f.message


# ------------------------------------------------------------------------------------------------ cleaning
def test_nan_rows_dropped_and_counted():
    log = make()
    acc = log.imu.accel.copy()
    acc[5:40] = np.nan
    acc[100, 1] = np.inf
    clean, w = check_log(imu_with(log, accel=acc), "x")
    assert len(clean.imu.t) == len(log.imu.t) - 36
    assert np.isfinite(clean.imu.accel).all()
    assert any("36 of 15001 rows with NaN/Inf" in x and "row 6" in x for x in w)
    lat = log.gps.lat.copy()
    lat[[3, 4]] = np.nan
    clean, w = check_log(gps_with(log, lat=lat), "x")
    assert len(clean.gps.t) == len(log.gps.t) - 2 and clean.gps.pos_cov.shape[0] == len(clean.gps.t)
    assert "gps-nan" in codes(gps_with(log, lat=lat))
    field = log.mag.field.copy()
    field[0] = np.nan
    assert "mag-nan" in codes(log.with_(mag=dataclasses.replace(log.mag, field=field)))


def test_mostly_nan_is_an_error():
    log = make()
    acc = log.imu.accel.copy()
    acc[: len(acc) * 2 // 3] = np.nan
    with pytest.raises(LogError, match=r"IMU: 10000 of 15001 rows have NaN/Inf values"):
        check_log(imu_with(log, accel=acc), "x")


def test_too_short_imu_is_an_error():
    log = imu_rows(make(), np.arange(1))
    with pytest.raises(LogError, match="1 usable samples"):
        check_log(log, "x")


def test_duplicates_and_unsorted_stamps():
    log = make()
    idx = np.r_[0:100, 50:60, 100:len(log.imu.t)]      # 10 rows repeated (a replayed block)
    clean, w = check_log(imu_rows(log, idx), "x")
    np.testing.assert_array_equal(clean.imu.t, log.imu.t)
    np.testing.assert_array_equal(clean.imu.gyro, log.imu.gyro)
    assert "imu-duplicates" in codes(imu_rows(log, idx)) and any("10 rows with a duplicate" in x for x in w)
    idx = np.arange(len(log.imu.t))
    idx[[10, 11]] = idx[[11, 10]]
    rep = run_checks(imu_rows(log, idx), "x")
    assert [f.code for f in rep.findings] == ["imu-unsorted"]
    np.testing.assert_array_equal(rep.log.imu.accel, log.imu.accel)


def test_imu_and_gps_gaps():
    log = make()
    idx = np.r_[0:1000, 1300:2000, 2005:len(log.imu.t)]
    f = finding(imu_rows(log, idx), "imu-gaps")
    assert "2 gaps" in f.message and "largest 3.010 s at t = 9.990 s" in f.message
    keep = np.r_[0:30, 40:len(log.gps.t)]
    g = log.gps
    gg = dataclasses.replace(g, **{k: getattr(g, k)[keep] for k in ("t", "lat", "lon", "h", "pos_cov", "vel", "vel_cov")})
    f = finding(log.with_(gps=gg), "gps-gaps")
    assert "1 gap" in f.message and "largest 11.000 s at t = 29.000 s" in f.message
    # one missing fix (2x the period) is not a gap
    keep = np.r_[0:30, 31:len(log.gps.t)]
    gg = dataclasses.replace(g, **{k: getattr(g, k)[keep] for k in ("t", "lat", "lon", "h", "pos_cov", "vel", "vel_cov")})
    assert codes(log.with_(gps=gg)) == []


def test_truth_out_of_range_is_an_error():
    log = make()
    tr = dataclasses.replace(log.truth, lat=log.truth.lon + 1.6)
    with pytest.raises(LogError, match="truth row 1"):
        check_log(log.with_(truth=tr), "x")


def test_mag_in_gauss():
    log = make()
    f = finding(log.with_(mag=dataclasses.replace(log.mag, field=log.mag.field * 1e4)), "mag-units")
    assert "gauss" in f.message
