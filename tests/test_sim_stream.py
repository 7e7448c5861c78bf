"""The generator's carrying logic (insgps_cli/sim/stream.py, sensors.ImuErrorStream): the log in
pieces of several chunk sizes is, to the last bit, the log in one piece (sim.generate.generate) for
every scenario and option, and the writers fed piece by piece write the same MCAP / CSV bytes as the
whole-log writers. The physics (ideal IMU against the truth, error statistics against the spec) is
tested against independent references in test_sim_trajectory.py, test_sim_sensors.py, test_sim_gnss.py."""

from __future__ import annotations

import dataclasses
import filecmp
import os

import numpy as np
import pytest
from click.testing import CliRunner

from insgps_cli.cli import main
from insgps_cli.io import write_log
from insgps_cli.io.csv_log import write_csv, write_csv_stream
from insgps_cli.io.mcap_log import _ContainerWriter, log_channels, write_mcap, write_mcap_stream
from insgps_cli.sim import sensors, stream
from insgps_cli.sim.setup import build_generation

SENSORS = """\
[imu]
preset = "consumer"
[imu.gyro]
bias_tau = [0.7, 2.0, 1e9]          # Gauss-Markov blocks of 30 tau end inside and between chunks
rrw = [1.0, 2.0, 3.0]
bias_instability = [5.0, 0.0, 3.0]
[imu.accel]
bias_tau = 0.33
bias_random_walk = 0.5
[odometer]
rate = 20
sigma = 0.03
scale_sigma = 0.5
[vehicle]
sigma_lateral = 0.005
sigma_vertical = 0.01
sigma_standstill = 0.005
[gps]
rate = 5
lever_arm = [0.3, 0.1, -0.8]
"""

PROFILE = """\
[initial]
speed = 10
[[segment]]
duration = 10.3
accel = 0.5
climb_rate = 2
pitch = 5
ramp = 1.37
[[segment]]
duration = 7.77
turn_rate = 9
roll = 20
[[segment]]
duration = 13
climb_rate = -1
roll = 0
pitch = -3
"""


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("stream")
    (d / "sensors.toml").write_text(SENSORS)
    (d / "profile.toml").write_text(PROFILE)
    return d


def _cases(d):
    s, p = str(d / "sensors.toml"), str(d / "profile.toml")
    return {
        "circle-tactical": dict(scenario="circle", duration=60.0),
        "circle-consumer-200hz": dict(scenario="circle", duration=30.0, preset="consumer", imu_rate=200.0),
        "car-default": dict(scenario="car", duration=60.0),
        "car-consumer-sensors": dict(scenario="car", duration=70.0, preset="consumer", sensors_path=s),
        "car-no-gps": dict(scenario="car", duration=40.0, no_scale_misalignment=True, imu_rate=200.0,
                           outages=((0.0, 1000.0),)),
        "figure8-lever-outage-truth10": dict(scenario="figure8", duration=60.0, preset="navigation",
                                             lever_arm=(0.5, -0.2, -1.0), outages=((10.0, 20.0),), truth_rate=10.0),
        "straight-thesis-per-sample-inst": dict(scenario="straight", duration=50.0, preset="thesis",
                                                thesis_bias_mode="per_sample", imu_sampling="instantaneous"),
        "static-ideal-no-mag": dict(scenario="static", duration=40.0, preset="ideal", no_mag=True),
        "profile-consumer-outages": dict(scenario="profile", profile_file=p, preset="consumer",
                                         outages=((3.0, 5.0), (20.0, 1.0))),
        "profile-8hz": dict(scenario="profile", profile_file=p, imu_rate=8.0, gps_rate=2.0, gps_rate_given=True,
                            mag_rate=4.0),   # steps > 0.05 s: the increments' ODE path
        "circle-20hz-sensors": dict(scenario="circle", duration=90.0, sensors_path=s, imu_rate=20.0, gps_rate=1.0,
                                    gps_rate_given=True, mag_rate=2.0),
    }


CASES = ["circle-tactical", "circle-consumer-200hz", "car-default", "car-consumer-sensors", "car-no-gps",
         "figure8-lever-outage-truth10", "straight-thesis-per-sample-inst", "static-ideal-no-mag",
         "profile-consumer-outages", "profile-8hz", "circle-20hz-sensors"]


def assert_same(a, b, path="log"):
    """Exactly equal, to the bit (NaN where NaN, the sign of zeros too)."""
    if dataclasses.is_dataclass(a):
        assert type(a) is type(b), path
        for f in dataclasses.fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            assert_same(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, np.ndarray):
        b = np.asarray(b)
        assert a.shape == b.shape and a.dtype == b.dtype, (path, a.shape, b.shape, a.dtype, b.dtype)
        assert a.tobytes() == b.tobytes(), (path, np.flatnonzero((a != b).ravel())[:5])
    else:
        assert a == b, (path, a, b)


@pytest.mark.parametrize("case", CASES)
def test_pieces_do_not_depend_on_the_chunk_size(files, case):
    setup = build_generation(**_cases(files)[case])
    ref = setup.generate(7)           # one piece of the whole length
    n = len(ref.imu.t)
    for chunk in (7, 1000, 4097, n - 1):      # n - 1: a last piece of one row
        gen = setup.stream(7, chunk=chunk)
        pieces = list(gen.pieces())
        assert len(pieces) == -(-n // chunk)
        assert_same(ref, stream.concat_pieces(pieces))
        assert gen.counts == {"imu": n, "gps": len(ref.gps.t), "mag": None if ref.mag is None else len(ref.mag.t),
                              "odometer": None if ref.odometer is None else len(ref.odometer.t),
                              "truth": len(ref.truth.t)}
        assert gen.channels() == log_channels(ref)
        assert gen.t_end == ref.imu.t[-1]
    # pieces() starts again from the seed
    assert_same(ref, gen.whole())
    # generate() is the one piece, not a concatenation
    assert_same(ref, setup.stream(7, chunk=n).whole())


@pytest.mark.parametrize("case", ["car-consumer-sensors", "figure8-lever-outage-truth10", "car-no-gps",
                                  "straight-thesis-per-sample-inst"])
def test_writers_fed_piece_by_piece_write_the_same_files(files, tmp_path, case):
    setup = build_generation(**_cases(files)[case])
    ref = setup.generate(3)
    gen = setup.stream(3, chunk=777)
    for cs, enc in ((4096, "cdr"), (1 << 20, "cdr"), (64 * 1024, "json")):
        write_mcap(ref, tmp_path / "whole.mcap", force=True, chunk_size=cs, truth_encoding=enc)
        write_mcap_stream(gen.pieces(), tmp_path / "piece.mcap", gen.channels(), force=True, chunk_size=cs,
                          truth_encoding=enc)
        assert (tmp_path / "whole.mcap").read_bytes() == (tmp_path / "piece.mcap").read_bytes(), (cs, enc)
    write_csv(ref, tmp_path / "whole")
    write_csv_stream(gen.pieces(), tmp_path / "piece")
    names = sorted(os.listdir(tmp_path / "whole"))
    assert names == sorted(os.listdir(tmp_path / "piece"))
    _match, mismatch, errors = filecmp.cmpfiles(tmp_path / "whole", tmp_path / "piece", names, shallow=False)
    assert not mismatch and not errors


def test_generate_command_writes_the_file_of_the_whole_log(files, tmp_path):
    """The command (pieces of CHUNK samples) == write_log(generate()) (one piece, whole-log writers)."""
    args = ["car", "--duration", "90", "--preset", "consumer", "--sensors", str(files / "sensors.toml"),
            "--imu-rate", "200", "--outage", "20:15", "--truth-rate", "50", "--seed", "4"]
    setup = build_generation("car", duration=90.0, preset="consumer", sensors_path=str(files / "sensors.toml"),
                             imu_rate=200.0, outages=((20.0, 15.0),), truth_rate=50.0)
    ref = setup.generate(4)
    for out in ("x.mcap", "x_csv"):
        r = CliRunner().invoke(main, ["generate", *args, "-o", str(tmp_path / out)])
        assert r.exit_code == 0, r.output
        assert f"{len(ref.gps.t)} GPS fixes" in r.output and f"{len(ref.odometer.t)} odometer samples" in r.output
        write_log(ref, tmp_path / ("ref_" + out))
    assert (tmp_path / "x.mcap").read_bytes() == (tmp_path / "ref_x.mcap").read_bytes()
    names = sorted(os.listdir(tmp_path / "x_csv"))
    assert names == sorted(os.listdir(tmp_path / "ref_x_csv"))
    _m, mismatch, errors = filecmp.cmpfiles(tmp_path / "x_csv", tmp_path / "ref_x_csv", names, shallow=False)
    assert not mismatch and not errors


def test_generate_command_bad_rate_writes_nothing(tmp_path):
    r = CliRunner().invoke(main, ["generate", "circle", "--duration", "10", "--gps-rate", "3",
                                  "-o", str(tmp_path / "x.mcap")])
    assert r.exit_code != 0 and "does not divide the IMU rate" in r.output
    assert not os.listdir(tmp_path)


def test_existing_output_is_refused_before_generating(tmp_path):
    """Without --force an existing output stops the command before the first piece is generated."""
    from insgps_cli.errors import OutputError

    def pieces():
        raise AssertionError("generated although the output exists")
        yield

    (tmp_path / "x.mcap").write_bytes(b"mine")
    (tmp_path / "csv").mkdir()
    with pytest.raises(OutputError, match="exists"):
        write_mcap_stream(pieces(), tmp_path / "x.mcap", ["imu"])
    with pytest.raises(OutputError, match="exists"):
        write_csv_stream(pieces(), tmp_path / "csv")
    assert (tmp_path / "x.mcap").read_bytes() == b"mine"


def test_imu_errors_in_chunks_on_a_non_uniform_grid():
    """The per-interval dt path of the IMU errors (steps that are not uniform): chunks of 1 and 333
    rows and a last chunk of one row == apply_imu_errors (one chunk of all rows)."""
    r = np.random.default_rng(5)
    n = 5000
    t = np.cumsum(r.uniform(0.004, 0.006, n))
    gyro, accel = r.normal(0, 0.3, (n, 3)), r.normal(0, 2.0, (n, 3)) + [0, 0, -9.8]
    dth, dv = gyro * 0.005, accel * 0.005
    spec = dataclasses.replace(sensors.get_preset("consumer"), gyro_bias_tau=0.5, gyro_rrw=2.0,
                               accel_bias_tau=(0.2, 1.0, 50.0), accel_bias_random_walk=0.3)
    ref = sensors.apply_imu_errors(t, gyro, accel, dth, dv, spec.to_si(), np.random.default_rng(9), dt0=0.005)
    steps = np.diff(t, prepend=t[0] - 0.005)
    assert not np.ptp(steps) <= sensors._UNIFORM_TOL * steps.mean()
    for chunk in (1, 333, n - 1):
        es = sensors.ImuErrorStream(spec.to_si(), np.random.default_rng(9), float(steps.mean()), uniform=False)
        got = [es.chunk(gyro[k:k + chunk], accel[k:k + chunk], dth[k:k + chunk], dv[k:k + chunk], steps[k:k + chunk])
               for k in range(0, n, chunk)]
        for i, name in enumerate(("gyro", "accel", "dtheta", "dv", "bias_gyro", "bias_accel")):
            assert_same(getattr(ref, name), np.concatenate([g[i] for g in got]), name)


def test_pairwise_sum_is_numpys(monkeypatch):
    r = np.random.default_rng(2)
    monkeypatch.setattr(stream, "_PW_LEAF", 200)     # recurse down to blocks numpy sums itself
    for n in (1, 7, 8, 129, 200, 201, 1000, 4099, 70001):
        a = r.standard_normal(n) * 10.0 ** r.uniform(-3, 3, n)
        assert stream._pairwise_sum(lambda i, j: a[i:j], 0, n) == np.add.reduce(a), n


@pytest.mark.parametrize("size, rate", [(10, 100.0), (1_000_003, 200.0), (250_001, 3.0), (300_000, 7.0),
                                        (2_000_001, 1000.0)])
def test_time_grid_facts_are_the_whole_grid_reductions(monkeypatch, size, rate):
    monkeypatch.setattr(stream, "_GRID_BLOCK", 65536)
    monkeypatch.setattr(stream, "_PW_LEAF", 100_000)
    g = stream.TimeGrid(size, 1.0 / rate)
    t = np.arange(size) * g.dt
    steps = np.diff(t, prepend=t[0] - g.dt)
    mean, spread, median, largest = g.facts()
    assert mean == float(steps.mean()) and spread == float(np.ptp(steps))
    assert median == float(np.median(np.diff(t))) and largest == float(np.max(np.diff(np.concatenate([[-g.dt], t]))))
    assert_same(g.steps(size // 3, size // 2), steps[size // 3:size // 2])


def test_median_of_counts():
    r = np.random.default_rng(3)
    for n in (1, 2, 3, 10, 11):
        x = r.choice([0.1, 0.1 + 1e-17, 0.2, 0.30000000000000004], n)
        v, c = np.unique(x, return_counts=True)
        assert stream._median(dict(zip(v.tolist(), c.tolist()))) == float(np.median(x))


def test_container_pieces_must_follow_in_time(tmp_path):
    lt = np.array([10, 20], np.int64)
    pay = np.zeros((2, 5), np.uint8)
    with open(tmp_path / "x.mcap", "wb") as f:
        w = _ContainerWriter(f, [("s", "ros2msg", b"")], [(1, "/a", "cdr", {})], [])
        w.add([(lt, pay)])
        with pytest.raises(ValueError, match="follow each other"):
            w.add([(lt, pay)])
        w.close()
