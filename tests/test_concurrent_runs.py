"""pipeline.CONCURRENT_RUNS: the EKF runs (ins, ekf-closed, ekf-open without --aiding) each take their
chunk in a worker thread while the main thread runs the other stages; the replay's numbers, exports,
warnings and recording are those of the runs one after the other, and an error in a worker ends the
replay as one in the main thread does (no recording left behind)."""

from __future__ import annotations

import dataclasses
import threading

import numpy as np
import pytest

from insgps_cli import pipeline
from insgps_cli.estimators.ekf import FilterRun
from insgps_cli.outages import outage_windows, remove_gps
from insgps_cli.sim import gnss, sensors
from insgps_cli.sim.generate import generate
from insgps_cli.sim.trajectory import scenario

from streamcases import ListReport, assert_same_replay, drop_times

NAMES = ["ins", "ekf-closed", "ogg", "ekf-open"]
_FEED = FilterRun.feed         # the unpatched one (each replay below wraps it afresh)


@pytest.fixture(scope="module")
def log_path(tmp_path_factory):
    from insgps_cli.io import write_log

    lg = generate(scenario("figure8", duration=60.0), imu_rate=50.0, imu_spec=sensors.get_preset("consumer"),
                  preset_name="consumer", gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic",
                  mag_spec=dataclasses.replace(gnss.get_mag_preset("thesis"), rate=25.0), seed=7)
    lg, _ = remove_gps(lg, outage_windows(20.0, 8.0, 25.0, float(lg.imu.t[-1])))
    p = tmp_path_factory.mktemp("conc") / "log.mcap"
    write_log(lg, p)
    return p


def _replay(monkeypatch, path, out, concurrent, names=NAMES, aiding=None):
    from insgps_cli.recording import read_scalar_series

    monkeypatch.setattr(pipeline, "CONCURRENT_RUNS", concurrent)
    monkeypatch.setattr("insgps_cli.chunks.CHUNK_ROWS", 700)        # several chunks on the 60 s log
    threads = {}

    def spy(self, chunk):
        threads.setdefault(self.name, set()).add(threading.current_thread() is threading.main_thread())
        return _FEED(self, chunk)

    monkeypatch.setattr(FilterRun, "feed", spy)
    (out / "exp").mkdir(parents=True)
    job = pipeline.ReplayJob(str(path), list(names), str(out / "r.rrd"), init_method="truth",
                             export_dir=str(out / "exp"), export_format="parquet,csv", aiding=aiding)
    rep = ListReport()
    summary = pipeline.run_replay(job, rep)
    exports = {f.name: f.read_bytes() for f in sorted((out / "exp").iterdir()) if f.suffix == ".csv"}
    lines = [x.replace(str(out), "OUT") for x in rep.lines]
    return (drop_times(summary), exports, rep.warnings, lines, read_scalar_series(out / "r.rrd")), threads


def test_concurrent_runs_give_the_numbers_of_the_runs_in_turn(log_path, tmp_path, monkeypatch):
    ref, t_ref = _replay(monkeypatch, log_path, tmp_path / "serial", False)
    got, t_got = _replay(monkeypatch, log_path, tmp_path / "conc", True)
    # the spy saw where each EKF run's chunks ran: the main thread only, then worker threads only
    assert t_ref == {"ins": {True}, "ekf-closed": {True}, "ekf-open": {True}}
    assert t_got == {"ins": {False}, "ekf-closed": {False}, "ekf-open": {False}}
    assert_same_replay(ref, got)
    assert len(got[0]["estimators"]) == 4 and all(np.isfinite(s["position"]["horizontal_rms_m"])
                                                  for s in got[0]["estimators"] if "position" in s)


def test_aided_runs_stay_in_the_main_thread(log_path, tmp_path, monkeypatch):
    """--aiding's schedule and detector go with the run: not a concurrent one (ins still is)."""
    got, threads = _replay(monkeypatch, log_path, tmp_path / "aid", True, names=["ins", "ekf-closed"], aiding="nhc")
    assert threads == {"ins": {False}, "ekf-closed": {True}}
    assert got[0]["estimators"][1]["aiding"]


def test_an_error_in_a_worker_ends_the_replay_without_a_recording(log_path, tmp_path, monkeypatch):
    from insgps_cli.errors import LogError

    monkeypatch.setattr(pipeline, "CONCURRENT_RUNS", True)
    monkeypatch.setattr("insgps_cli.chunks.CHUNK_ROWS", 700)
    seen = {}

    def failing(self, chunk):
        seen[self.name] = seen.get(self.name, 0) + 1
        if self.name == "ekf-closed" and seen[self.name] == 2:
            raise LogError(str(log_path), "IMU record 700", "made up for the test")
        return _FEED(self, chunk)

    monkeypatch.setattr(FilterRun, "feed", failing)
    rrd = tmp_path / "r.rrd"
    job = pipeline.ReplayJob(str(log_path), ["ins", "ekf-closed", "ogg"], str(rrd), init_method="truth")
    with pytest.raises(LogError, match="made up for the test"):
        pipeline.run_replay(job, ListReport())
    assert not rrd.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".r.rrd")]
    assert threading.active_count() < 20 and not [t for t in threading.enumerate() if t.name.startswith("insgps-run")]
