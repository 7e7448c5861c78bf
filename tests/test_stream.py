"""The streaming replay's pieces against their whole-log counterparts: an estimator run chunk by
chunk gives the numbers of one run over the whole log (bit for bit), the running statistics those
of metrics.summarize, the chunked export the same files."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from insgps_cli import config, metrics
from insgps_cli.chunks import concat, iter_chunks, log_info
from insgps_cli.estimators.base import Result
from insgps_cli.estimators.ekf import FilterRun, run_filter
from insgps_cli.estimators.init import initial_state
from insgps_cli.outages import outage_windows, remove_gps
from insgps_cli.sim import gnss, sensors
from insgps_cli.sim.generate import generate, physical_tuning
from insgps_cli.sim.trajectory import scenario
from insgps_cli.statistics import RunningSummary

from streamcases import assert_close_tree, gate_recovery_case


@pytest.fixture(scope="module")
def log():
    lg = generate(scenario("figure8", duration=60.0), imu_rate=50.0, imu_spec=sensors.get_preset("consumer"),
                  preset_name="consumer", gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic",
                  mag_spec=None, seed=4)
    lg, _ = remove_gps(lg, outage_windows(20.0, 8.0, 25.0, float(lg.imu.t[-1])))
    return lg


def _cfg(log, **filt):
    doc, _ = config.resolve(None, {"filter": filt} if filt else {}, None, physical_tuning(log.meta, log.imu))
    cfg = config.to_si(doc)
    return cfg, initial_state(log, cfg, None)


def _chunked(log, cfg, init, mode, rows):
    run = FilterRun(log_info(log), cfg, init, mode, "x")
    parts = [run.feed(c) for c, _ in iter_chunks(log.with_(truth=None), rows)]
    inn, meta = run.finish()
    return concat(parts, Result), inn, meta


RESULT_FIELDS = ("t", "lat", "lon", "h", "vel", "quat", "bias_accel", "bias_gyro", "sigma", "cov_att", "p_update_t",
                 "p_update")


@pytest.mark.parametrize("cov_step", [0.0, 0.1])
@pytest.mark.parametrize("mode", ["closed", "open", "none"])
def test_filter_run_in_chunks_is_run_filter(log, mode, cov_step):
    cfg, init = _cfg(log, covariance_step=cov_step)
    ref = run_filter(log, cfg, init, mode, "x")
    for rows in (333, 1024, len(log.imu.t)):      # boundaries inside and around the outage, one chunk
        r, inn, meta = _chunked(log, cfg, init, mode, rows)
        for f in RESULT_FIELDS:
            assert np.array_equal(getattr(ref, f), getattr(r, f)), (rows, f)
        if mode == "none":
            assert inn is None and ref.innovations is None
        else:
            for f in ("t", "nu", "s_diag", "nis", "dof", "accepted", "reanchor"):
                assert np.array_equal(getattr(ref.innovations, f), getattr(inn, f), equal_nan=True), (rows, f)
        assert meta == ref.meta


def test_gate_recovery_across_a_chunk_boundary():
    """The re-anchoring after an outage looks back at the rejected fixes and the last accepted one:
    with a chunk boundary between the first returning fix and the one that re-anchors, the same."""
    lg, cfg, init, k80 = gate_recovery_case()
    ref = run_filter(lg, cfg, init, "closed", "ekf-closed")
    assert ref.meta["reanchors"]
    r, inn, meta = _chunked(lg, cfg, init, "closed", k80)
    assert meta["reanchors"] == ref.meta["reanchors"]
    for f in RESULT_FIELDS:
        assert np.array_equal(getattr(ref, f), getattr(r, f)), f


def _close(a, b):
    assert_close_tree(a, b, 1e-12, 1e-15)


def test_running_statistics_are_summarize(log):
    """Fed chunk by chunk (the error series of each chunk against its truth), the statistics are those
    of metrics.summarize over the whole run, outage windows (metrics.outage_drift) included."""
    cfg, init = _cfg(log)
    ref = run_filter(log, cfg, init, "closed", "x")
    es = metrics.error_series(ref, log.truth)
    want = metrics.summarize(ref, es)
    windows = outage_windows(20.0, 8.0, 25.0, float(log.imu.t[-1]))
    want_out = metrics.outage_drift(ref, windows, None, None, None, None, es=es)
    run = FilterRun(log_info(log), cfg, init, "closed", "x")
    acc = RunningSummary("x", windows)
    for chunk, truth in iter_chunks(log, 500):
        rc = run.feed(chunk)
        acc.add(rc, metrics.error_series(rc, truth))
    inn, meta = run.finish()
    got = acc.summary(meta, inn)
    assert want["nees"]["epochs"] > 10 and len(want_out["windows"]) == 2
    _close(want, got)
    _close(want_out, acc.outages())


def test_chunked_export_writes_the_same_files(log, tmp_path):
    from insgps_cli.export import SolutionWriter, export_result

    pq = pytest.importorskip("pyarrow.parquet")
    cfg, init = _cfg(log)
    ref = run_filter(log, cfg, init, "closed", "x")
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    export_result(ref, log, tmp_path / "a", "csv,parquet,kml,gpx,pos")
    w = SolutionWriter(tmp_path / "b", "x", "csv,parquet,kml,gpx,pos", log_info(log))
    run = FilterRun(log_info(log), cfg, init, "closed", "x")
    for chunk, _ in iter_chunks(log.with_(truth=None), 700):
        w.write(dataclasses.replace(run.feed(chunk), meta=ref.meta))
    paths = w.close()
    assert sorted(p.name for p in paths) == sorted(p.name for p in (tmp_path / "a").iterdir())
    for ext in ("csv", "kml", "gpx", "pos"):
        assert (tmp_path / "a" / f"x.{ext}").read_text() == (tmp_path / "b" / f"x.{ext}").read_text(), ext
    ta, tb = pq.read_table(tmp_path / "a" / "x.parquet"), pq.read_table(tmp_path / "b" / "x.parquet")
    assert ta.equals(tb) and ta.schema.metadata == tb.schema.metadata


@pytest.fixture(scope="module")
def mag_log():
    """A log with a magnetometer at a fifth of the IMU rate (its samples interpolated across the chunk
    boundaries) and GPS outages; one gyro sample infinite near the end in a copy (the divergence)."""
    lg = generate(scenario("figure8", duration=60.0), imu_rate=50.0, imu_spec=sensors.get_preset("consumer"),
                  preset_name="consumer", gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic",
                  mag_spec=gnss.MagSpec(rate=10.0, noise=(1e-7,) * 3), seed=4)
    lg, _ = remove_gps(lg, outage_windows(20.0, 8.0, 25.0, float(lg.imu.t[-1])))
    return lg


@pytest.mark.parametrize("diverge", [False, True])
@pytest.mark.parametrize("earth_model,interp", [("paper", "linear"), ("ned", "hold"), ("ned", "linear")])
def test_observer_run_in_chunks_is_one_run(mag_log, earth_model, interp, diverge):
    """ObserverRun (ogg) chunk by chunk: the numbers of one run over the whole log (run_ogg: one
    chunk here) bit for bit, at chunk boundaries between magnetometer samples and fixes and inside
    an outage; after a divergence (an infinite gyro sample) NaN from there on, in every chunking."""
    from insgps_cli.estimators.ogg import ObserverRun, run_ogg

    lg = mag_log
    if diverge:
        kw = {}
        for f in ("gyro", "dtheta"):
            if getattr(lg.imu, f) is not None:
                kw[f] = getattr(lg.imu, f).copy()
                kw[f][2500, 1] = np.inf
        lg = lg.with_(imu=dataclasses.replace(lg.imu, **kw))
    doc, _ = config.resolve(None, {"ogg": {"earth_model": earth_model, "velocity_interpolation": interp}}, None,
                            physical_tuning(lg.meta, lg.imu))
    cfg = config.to_si(doc)
    init = initial_state(lg, cfg, None)
    ref = run_ogg(lg.with_(truth=None), cfg, init, "o")
    assert (ref.meta["diverged_at"] is not None) == diverge
    if diverge:
        assert np.isnan(ref.quat[-1]).all() and np.isfinite(ref.quat[0]).all()
    for rows in (333, 1024, 2999):
        run = ObserverRun(log_info(lg), cfg, init, "o", lg.gps, lg.mag)
        parts = [run.feed(c) for c, _ in iter_chunks(lg.with_(truth=None), rows)]
        assert parts[0] is not None and len(parts[0].t) < rows          # the epochs after the last sample wait
        _, meta = run.finish()
        r = concat(parts, Result)
        for f in ("t", "lat", "lon", "h", "vel", "quat"):
            assert np.array_equal(getattr(ref, f), getattr(r, f), equal_nan=True), (rows, f)
        for k in ("v_tilde", "r2_hat", "sigma_norm", "substeps"):
            assert np.array_equal(ref.extra[k], r.extra[k], equal_nan=True), (rows, k)
        assert meta == ref.meta


def test_unwrap_continued_across_chunks():
    """The GPS longitude unwrapped chunk by chunk (ObserverRun's position across the antimeridian):
    np.unwrap of the whole sequence, bit for bit."""
    from insgps_cli.estimators.ogg import _unwrap_from

    rng = np.random.default_rng(5)
    lon = np.angle(np.exp(1j * np.cumsum(rng.normal(0.4, 1.5, 500))))     # wraps many times
    ref = np.unwrap(lon)
    for cut in (1, 7, 100):
        carry, parts = None, []
        for a in range(0, len(lon), cut):
            up, carry = _unwrap_from(lon[a:a + cut], carry)
            parts.append(up)
        assert np.array_equal(np.concatenate(parts), ref), cut


def _gap_log(log):
    """``log`` with two holes in the IMU record (4 s and 2.5 s, longer than max_imu_gap = 1 s); the fixes go
    on through them."""
    t = log.imu.t
    keep = ~(((t > 21.0) & (t < 25.0)) | ((t > 40.3) & (t < 42.8)))
    imu = dataclasses.replace(log.imu, **{f.name: getattr(log.imu, f.name)[keep] for f in dataclasses.fields(log.imu)
                                           if isinstance(getattr(log.imu, f.name), np.ndarray)})
    return log.with_(imu=imu)


@pytest.mark.parametrize("head_s", [60.0, 1.0])
@pytest.mark.parametrize("base", ["ekf-closed", "ins", "ogg"])
def test_segmented_run_in_chunks_is_run_segmented(mag_log, base, head_s, monkeypatch):
    """The estimators restarted after IMU gaps (estimators/gaps.py), chunk by chunk: the numbers of
    run_segmented over the whole log bit for bit, with chunk boundaries before, inside and after
    the pieces (and a chunk holding a whole piece); the restarts' attitude from the first head_s
    seconds after the restart fix only (the whole piece in run_segmented; with 0 s the runs differ:
    the restart takes its attitude from the piece)."""
    from insgps_cli.estimators import gaps, get
    from insgps_cli.estimators.gaps import SegmentedRun
    from insgps_cli.estimators.ogg import ObserverRun

    monkeypatch.setattr(gaps, "RESTART_HEAD_S", head_s)

    lg = _gap_log(mag_log)
    cfg, init = _cfg(lg)
    ref = get(base)(lg.with_(truth=None), cfg, init, "x")
    assert len(ref.meta["imu_gaps"]) == 2 and ref.meta.get("segments", 1) >= 2
    mode = {"ins": "none", "ekf-closed": "closed"}.get(base)

    def make(info, c, i, gps, mag):
        if mode is None:
            return ObserverRun(info, c, i, "x", gps, mag)
        return FilterRun(info, c, i, mode, "x")

    for rows in (97, 700, len(lg.imu.t)):
        run = SegmentedRun(make, lg.with_(truth=None), cfg, init, "x")
        parts = [run.feed(c) for c, _ in iter_chunks(lg.with_(truth=None), rows)]
        inn, meta = run.finish()
        r = concat([p for p in parts if p is not None], Result)
        fields = RESULT_FIELDS if mode else ("t", "lat", "lon", "h", "vel", "quat")
        for f in fields:
            assert np.array_equal(getattr(ref, f), getattr(r, f), equal_nan=True), (rows, f)
        if mode is None:
            for k in ref.extra:
                assert np.array_equal(ref.extra[k], r.extra[k], equal_nan=True), (rows, k)
        if mode == "closed":
            for f in ("t", "nu", "s_diag", "nis", "dof", "accepted", "reanchor"):
                assert np.array_equal(getattr(ref.innovations, f), getattr(inn, f), equal_nan=True), (rows, f)
        else:
            assert inn is None
        assert meta == ref.meta, rows
