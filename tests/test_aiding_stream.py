"""The EKF with --aiding chunk by chunk (ekf.FilterRun with aiding.runner.Schedule.streamed) against
the whole-log run (run_filter): the standstill detector fed in blocks gives the decisions of
stillness.detect over the whole record, the chunked filter the numbers of run_filter bit for bit
with chunk boundaries inside a ZUPT window, between odometer samples and inside a GNSS outage; the
smoother (rts.RtsRun) with the aiding events the numbers of run_rts; the replay streams both with
the summary and exports of the whole-log run."""

from __future__ import annotations

import math

import numpy as np
import pytest

from insgps_cli import config as C
from insgps_cli.aiding import stillness
from insgps_cli.chunks import concat, iter_chunks, log_info
from insgps_cli.estimators.base import Result
from insgps_cli.estimators.ekf import FilterRun, run_filter
from insgps_cli.estimators.init import initial_state
from insgps_cli.outages import outage_windows, remove_gps
from insgps_cli.sim.generate import physical_tuning
from insgps_cli.sim.setup import build_generation

from streamcases import ListReport, assert_close_tree, drop_times

RESULT_FIELDS = ("t", "lat", "lon", "h", "vel", "quat", "bias_accel", "bias_gyro", "sigma", "cov_att", "p_update_t",
                 "p_update")


@pytest.fixture(scope="module")
def car():
    """The generated car (consumer IMU, odometer, stops) over 240 s at 100 Hz, 40 s outages every 100 s."""
    log = build_generation("car", preset="consumer", duration=240.0).generate(2)
    win = outage_windows(60.0, 40.0, 100.0, float(log.imu.t[-1]))
    cut, _ = remove_gps(log, win)
    doc, _ = C.resolve(None, {}, None, physical_tuning(log.meta, log.imu))
    return cut, win, doc


def _cfg(doc, sources, **filt):
    d = {k: dict(v) for k, v in doc.items()}
    d["aiding"]["sources"] = sources
    d["filter"].update(filt)
    return C.to_si(d)


def _detector_args(log, a):
    return dict(window=a.still_window, accel_std=a.still_accel_std, gyro_rate=a.still_gyro, gps_t=log.gps.t,
                gps_vel=log.gps.vel, gnss_speed=a.still_gnss_speed, odo_t=log.odometer.t,
                odo_speed=log.odometer.speed, odo_speed_max=a.still_odometer_speed)


@pytest.mark.parametrize("rows,n", [(1, 1500), (7, 6000), (333, None), (4096, None), (None, None)])
def test_still_stream_is_detect(car, rows, n):
    """Block by block (1 sample to the whole record, the record's end clipping the windows) the same
    decisions and gyro means as the whole-record detector, each as soon as its window is complete."""
    log, _, doc = car
    a = _cfg(doc, "zupt,zaru").aiding
    imu = log.imu
    n = n or len(imu.t)
    t, gy, ac = imu.t[:n], imu.gyro[:n], imu.accel[:n]
    ref, ref_g = stillness.detect(t, gy, ac, **_detector_args(log, a))
    assert 0.02 < ref.mean() < 0.5 or n < len(imu.t)
    det = stillness.StillStream(float(np.median(np.diff(t))), **_detector_args(log, a))
    rows = rows or n
    got, got_g, nxt = [], [], 0
    for i in range(0, n, rows):
        j = min(i + rows, n)
        lo, s, g = det.push(t[i:j], gy[i:j], ac[i:j], j == n)
        assert lo == nxt and (j == n or lo + len(s) == max(j - det.lag, 0))
        nxt += len(s)
        got.append(s)
        got_g.append(g)
    assert nxt == n
    assert np.array_equal(np.concatenate(got), ref) and np.array_equal(np.concatenate(got_g), ref_g)


def _chunked(log, cfg, init, mode, rows):
    run = FilterRun(log_info(log), cfg, init, mode, "x", aiding_input=(log.gps, log.odometer))
    parts = [run.feed(c) for c, _ in iter_chunks(log.with_(truth=None), rows)]
    inn, meta = run.finish()
    return concat([p for p in parts if p is not None and len(p.t)], Result), inn, meta, parts


def _same_tree(a, b, path=""):
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            _same_tree(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.shape == b.shape and np.array_equal(a, b, equal_nan=True), path
    elif isinstance(a, float) and math.isnan(a):
        assert math.isnan(b), path
    else:
        assert a == b, path


def _boundaries(rows, n):
    return np.arange(rows, n, rows)


@pytest.mark.parametrize("mode,sources,cov_step,init,states,bias", [
    ("closed", "nhc,zupt,odometer", 0.0, None, 15, "single"), ("open", "nhc,zupt,zaru,odometer", 0.0, "align", 15, "single"),
    ("closed", "zupt,odometer", 0.1, "align", 15, "single"), ("closed", "nhc,zupt,odometer", 0.0, None, 27, "single"),
    ("open", "nhc,zupt,zaru,odometer", 0.0, "align", 21, "single"), ("closed", "nhc,zupt,odometer", 0.0, None, 15, "markov"),
    ("open", "nhc,zupt,zaru,odometer", 0.0, None, 27, "markov")])
def test_filter_run_with_aiding_in_chunks_is_run_filter(car, mode, sources, cov_step, init, states, bias):
    """Closed and open loop, the coarse covariance step, a run starting at the first sample (truth) or
    30 s into the record (static alignment: the detector's first decisions are not the run's); 21 / 27
    IMU states (the NHC's constrained specific force in F, docs/aiding.md); the Gauss-Markov bias states
    (bias_model = "markov": the odometer's scale state after them)."""
    log, win, doc = car
    if bias == "markov":
        doc, _ = C.resolve(None, {}, None, physical_tuning(log.meta, log.imu, states=states, bias_model="markov"))
    cfg = _cfg(doc, sources, covariance_step=cov_step, states=states)
    assert cfg.bias_model == bias
    init = initial_state(log, cfg, init)
    assert (init.t > 10.0) == (init.method == "align")
    ref = run_filter(log, cfg, init, mode, "x")
    t = log.imu.t
    still = ref.meta["aiding"]["still"]
    assert len(still) >= 2
    # a boundary inside a standstill (a ZUPT window) and one between two odometer samples inside an outage
    k_still = int(np.searchsorted(t, 0.5 * (still[0, 0] + still[0, 1])))
    odo_t = log.odometer.t
    a, b = win[0]
    i = int(np.searchsorted(odo_t, 0.5 * (a + b)))
    k_odo = int(np.searchsorted(t, 0.5 * (odo_t[i] + odo_t[i + 1])))
    assert t[k_odo - 1] > odo_t[i] and t[k_odo] < odo_t[i + 1] and a < t[k_odo] < b
    for rows in (k_still, k_odo, 777, len(t)):
        r, inn, meta, parts = _chunked(log, cfg, init, mode, rows)
        for f in RESULT_FIELDS:
            assert np.array_equal(getattr(ref, f), getattr(r, f)), (rows, f)
        assert ref.extra.keys() == r.extra.keys() == ({"odometer_scale"} if states == 15 else
                                                      {"odometer_scale", "imu_errors", "imu_rates"})
        for key in ref.extra:
            assert np.array_equal(ref.extra[key], r.extra[key]), (rows, key)
        for f in ("t", "nu", "s_diag", "nis", "dof", "accepted", "reanchor"):
            assert np.array_equal(getattr(ref.innovations, f), getattr(inn, f), equal_nan=True), (rows, f)
        _same_tree(ref.meta, meta)
        if rows == 777:
            # the epochs near a chunk's end wait for the detector's window (ZUPT): the chunk's Result
            # ends before it, at most a window and a half after
            lag = 2 * max(int(round(0.5 * cfg.aiding.still_window / log.imu.dt_nominal)), 1)
            ends = [(int(np.searchsorted(t, p.t[-1])), k - 1) for p, k in zip(parts, _boundaries(rows, len(t)))
                    if p is not None and len(p.t)]
            assert len(ends) > 10 and all(0 < c - e <= lag for e, c in ends), (lag, ends)
    assert meta["aiding"]["summary"]["odometer"]["accepted"] > 100
    assert meta["aiding"]["summary"]["zupt"]["accepted"] > 10


def test_without_a_detector_nothing_waits(car):
    """NHC + odometer only: no standstill decision to wait for, every chunk's epochs are run."""
    log, _, doc = car
    cfg = _cfg(doc, "nhc,odometer")
    init = initial_state(log, cfg, None)
    ref = run_filter(log, cfg, init, "closed", "x")
    r, inn, meta, parts = _chunked(log, cfg, init, "closed", 1000)
    assert all(p is not None and float(p.t[-1]) == float(c.imu.t[-1])
               for p, (c, _) in zip(parts, iter_chunks(log.with_(truth=None), 1000)))
    for f in RESULT_FIELDS:
        assert np.array_equal(getattr(ref, f), getattr(r, f)), f
    _same_tree(ref.meta, meta)


def _rts_chunked(log, cfg, init, rows, block):
    from insgps_cli.estimators.rts import RtsRun

    run = RtsRun(log_info(log), cfg, init, "x", rows=block, aiding_input=(log.gps, log.odometer))
    fwd = [run.feed(c) for c, _ in iter_chunks(log.with_(truth=None), rows)]
    sm = concat(list(run.smoothed()), Result)
    inn, meta = run.finish()
    return sm, concat([p for p in fwd if p is not None and len(p.t)], Result), inn, meta


def _same_rts(ref, log, cfg, init, rows, block):
    sm, fwd, inn, meta = _rts_chunked(log, cfg, init, rows, block)
    for f in RESULT_FIELDS:
        assert np.array_equal(getattr(ref, f), getattr(sm, f)), (rows, block, f)
        assert np.array_equal(getattr(ref.forward, f), getattr(fwd, f)), (rows, block, "forward", f)
    for f in ("t", "nu", "s_diag", "nis", "dof", "accepted", "reanchor"):
        assert np.array_equal(getattr(ref.innovations, f), getattr(inn, f), equal_nan=True), (rows, f)
    _same_tree({k: v for k, v in ref.meta.items() if k != "spilled_bytes"},
               {k: v for k, v in meta.items() if k != "spilled_bytes"})


def test_chunked_smoother_with_aiding_is_run_rts(car):
    """ekf-rts with nhc,zupt,odometer chunk by chunk (forward pass = FilterRun with the smoother's
    aiding events, spilled beside the fixes): smoothed and forward rows, P at the fixes, innovations
    and meta of run_rts bit for bit, with boundaries inside a standstill and inside an outage and
    super-blocks of 2 to many checkpoint blocks."""
    from insgps_cli.estimators.rts import run_rts

    log, win, doc = car
    cfg = _cfg(doc, "nhc,zupt,odometer")
    init = initial_state(log, cfg, "truth")
    ref = run_rts(log, cfg, init, "x")
    t = log.imu.t
    still = ref.forward.meta["aiding"]["still"]
    k_still = int(np.searchsorted(t, 0.5 * (still[0, 0] + still[0, 1])))
    for rows, block in ((k_still, 512), (777, 2048), (len(t), None)):
        _same_rts(ref, log, cfg, init, rows, block)


def test_chunked_smoother_through_a_zupt_re_anchoring(car):
    """Parked without GNSS for 30 s, the initial velocity 0.5 m/s off under a 1 mm/s sigma: the
    forward pass's ZUPTs re-anchor (the smoother's diagonal noise, carried in the event's prior);
    chunk boundaries inside that standstill give run_rts's numbers."""
    from insgps_cli.estimators.rts import run_rts

    log, _, doc = car
    parked, _ = remove_gps(log, [(0.0, 30.0)])
    cfg = _cfg(doc, "zupt")
    init = initial_state(parked, cfg, "truth")
    init.vel = np.asarray(init.vel, float) + np.array([0.5, 0.0, 0.0])
    init.sigma = np.asarray(init.sigma, float).copy()
    init.sigma[3:6] = 0.001
    ref = run_rts(parked, cfg, init, "x")
    assert ref.meta["aiding"]["summary"]["zupt"]["reanchors"] >= 1
    _same_rts(ref, parked, cfg, init, 333, 1024)


def test_filter_run_needs_the_aiding_input(car):
    log, _, doc = car
    cfg = _cfg(doc, "nhc")
    with pytest.raises(ValueError, match="aiding_input"):
        FilterRun(log_info(log), cfg, initial_state(log, cfg, None), "closed", "x")


def _replay(monkeypatch, path, out, stream):
    from insgps_cli import pipeline

    monkeypatch.setattr(pipeline, "STREAM_AIDING", stream)      # (the smoother with --aiding follows it)
    monkeypatch.setattr("insgps_cli.chunks.CHUNK_ROWS", 3000)        # several chunks on the log
    (out / "exp").mkdir(parents=True)
    job = pipeline.ReplayJob(str(path), ["ekf-closed", "ekf-open", "ekf-rts"], str(out / "r.rrd"), init_method="truth", gnss_outage=(60.0, 40.0, 100.0),
                             aiding="nhc,zupt,odometer", export_dir=str(out / "exp"), export_format="parquet")
    rep = ListReport()
    return pipeline.run_replay(job, rep), rep




def test_replay_streams_the_aided_filter_as_the_whole_log_run(tmp_path, monkeypatch):
    """The replay of an MCAP log (streamed source) with --aiding: the summary (to the last bits of the
    running sums), the exported rows and the warnings of the whole-log run (run_filter at the last chunk)."""
    from insgps_cli.io import write_log

    pq = pytest.importorskip("pyarrow.parquet")
    log = build_generation("car", preset="consumer", duration=240.0).generate(2)
    path = tmp_path / "car.mcap"
    write_log(log, path)
    ref, ref_rep = _replay(monkeypatch, path, tmp_path / "whole", False)
    got, got_rep = _replay(monkeypatch, path, tmp_path / "stream", True)

    assert_close_tree(drop_times(ref), drop_times(got), 1e-12, 1e-15)
    for s in got["estimators"]:
        assert s["aiding"]["zupt"]["accepted"] > 10 and s["aiding"]["odometer"]["accepted"] > 100, s["aiding"]
    for name in ("ekf-closed", "ekf-open", "ekf-rts"):
        a = pq.read_table(tmp_path / "whole" / "exp" / f"{name}.parquet")
        b = pq.read_table(tmp_path / "stream" / "exp" / f"{name}.parquet")
        assert a.num_rows == len(log.imu.t) and a.equals(b), name
    assert got_rep.warnings == ref_rep.warnings
    assert (tmp_path / "stream" / "r.rrd").stat().st_size > 0
