"""Runs restarted after IMU gaps chunk by chunk (estimators/gaps.SegmentedRun) for what stayed whole-log
until now: the smoother (each piece an rts.RtsRun, its smoothed rows delivered after the piece's last
sample) and --aiding (each piece an aided ekf.FilterRun / rts.RtsRun with the piece's GPS and odometer,
as _sub_log windows them). Reference: run_segmented over the whole log (estimators.get), bit for bit, at
chunk sizes that put a boundary on each side of a gap, inside a ZUPT window after a restart, and one
chunk; the replay of an MCAP log with IMU gaps, streamed with McapSource.whole raising, against the
whole-log stages (pipeline.STREAM_SMOOTHER / STREAM_AIDING off)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from insgps_cli import config as C
from insgps_cli.chunks import concat, iter_chunks
from insgps_cli.estimators import get
from insgps_cli.estimators.base import Result
from insgps_cli.estimators.ekf import FilterRun
from insgps_cli.estimators.gaps import SegmentedRun
from insgps_cli.estimators.init import initial_state
from insgps_cli.estimators.rts import RtsRun
from insgps_cli.outages import outage_windows, remove_gps
from insgps_cli.sim.generate import physical_tuning
from insgps_cli.sim.setup import build_generation

from streamcases import ListReport, assert_close_tree, drop_times

FIELDS = ("t", "lat", "lon", "h", "vel", "quat", "bias_accel", "bias_gyro", "sigma", "cov_att", "p_update_t",
          "p_update")
INN = ("t", "nu", "s_diag", "nis", "dof", "accepted", "reanchor")
#: the IMU holes cut (s): after the first standstills, mid-run, and inside the standstill at 217-219 s
HOLES = ((60.0, 63.0), (150.0, 152.5), (217.6, 218.9))


def cut_imu(log, holes=HOLES):
    """``log`` without its IMU samples strictly inside each (a, b) (longer than max_imu_gap = 1 s); the
    fixes, magnetometer, odometer and truth go on through them."""
    t = log.imu.t
    drop = np.zeros(len(t), dtype=bool)
    for a, b in holes:
        drop |= (t > a) & (t < b)
    imu = dataclasses.replace(log.imu, **{f.name: getattr(log.imu, f.name)[~drop] for f in dataclasses.fields(log.imu)
                                           if isinstance(getattr(log.imu, f.name), np.ndarray)})
    return log.with_(imu=imu)


@pytest.fixture(scope="module")
def car():
    """The generated car (consumer IMU, odometer, stops) over 240 s at 100 Hz with three IMU holes and a
    GNSS outage 100-130 s."""
    log = build_generation("car", preset="consumer", duration=240.0).generate(2)
    doc, _ = C.resolve(None, {}, None, physical_tuning(log.meta, log.imu))
    cut, _ = remove_gps(cut_imu(log), outage_windows(100.0, 30.0, 1000.0, float(log.imu.t[-1])))
    return cut, doc


def _cfg(doc, sources=""):
    d = {k: dict(v) for k, v in doc.items()}
    d["aiding"]["sources"] = sources
    return C.to_si(d)


def _same_tree(a, b, path=""):
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), (path, set(a) ^ set(b))
        for k in a:
            _same_tree(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, (list, tuple)):
        assert isinstance(b, (list, tuple)) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _same_tree(x, y, f"{path}[{i}]")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.shape == b.shape and np.array_equal(a, b, equal_nan=True), path
    elif isinstance(a, float) and math.isnan(a):
        assert math.isnan(b), path
    else:
        assert a == b, (path, a, b)


def _no_spill(meta):
    return {k: v for k, v in meta.items() if k != "spilled_bytes"}


def _sizes(log, ref):
    """Chunk sizes: boundaries just before / at each side of the first gap (the chunk ending on the last
    sample before it; the first sample after it ending a chunk), inside the standstill 222-224 s (after
    the third restart: ZUPT decisions wait across the boundary), 777 rows, one chunk."""
    t = log.imu.t
    k_gap = int(np.flatnonzero(np.diff(t) > 1.0)[0]) + 1          # first sample after the first gap
    k_still = int(np.searchsorted(t, 223.1))
    assert t[k_gap] - t[k_gap - 1] > 1.0 and len(ref.meta["imu_gaps"]) == 3
    return (k_gap, k_gap + 1, k_still, 777, len(t))


def _aided_case(car, sources):
    log, doc = car
    cfg = _cfg(doc, sources)
    return log, cfg, initial_state(log, cfg, "truth")


@pytest.mark.parametrize("mode,sources", [("closed", "nhc,zupt,odometer"), ("open", "nhc,zupt,zaru,odometer")])
def test_segmented_aided_filter_is_run_segmented(car, mode, sources):
    """ekf-closed / ekf-open with --aiding restarted after IMU gaps, chunk by chunk: run_segmented(run_filter)
    over the whole log bit for bit (rows, sigma, P at the fixes, the odometer scale per row, innovations,
    the whole meta with every piece's gaps and the first piece's aiding records, as _concat keeps them)."""
    log, cfg, init = _aided_case(car, sources)
    ref = get(f"ekf-{mode}")(log.with_(truth=None), cfg, init, "x")
    assert ref.meta["segments"] == 4 and all(g["restart_t"] is not None for g in ref.meta["imu_gaps"])
    assert ref.meta["aiding"]["summary"]["zupt"]["accepted"] > 5

    def make(info, c, i, gps, mag, odometer=None):
        return FilterRun(info, c, i, mode, "x", aiding_input=(gps, odometer))

    for rows in _sizes(log, ref):
        run = SegmentedRun(make, log.with_(truth=None), cfg, init, "x", odometer=True)
        parts = [run.feed(c) for c, _ in iter_chunks(log.with_(truth=None), rows)]
        inn, meta = run.finish()
        r = concat([p for p in parts if p is not None], Result)
        for f in FIELDS:
            assert np.array_equal(getattr(ref, f), getattr(r, f)), (rows, f)
        assert np.array_equal(ref.extra["odometer_scale"], r.extra["odometer_scale"]), rows
        for f in INN:
            assert np.array_equal(getattr(ref.innovations, f), getattr(inn, f), equal_nan=True), (rows, f)
        _same_tree(ref.meta, meta)


def _segmented_rts(log, cfg, init, rows, aided, block=None):
    def make(info, c, i, gps, mag, odometer=None):
        return RtsRun(info, c, i, "x", rows=block, aiding_input=(gps, odometer) if aided else None)

    run = SegmentedRun(make, log.with_(truth=None), cfg, init, "x", odometer=True)
    fwd, sm, when = [], [], []
    for c, _ in iter_chunks(log.with_(truth=None), rows):
        fwd.append(run.feed(c))
        for r in run.smoothed():
            sm.append(r)
            when.append(c.last)
    f_inn, f_meta = run.forward_finish()
    inn, meta = run.finish()
    return (concat([p for p in fwd if p is not None], Result), concat(sm, Result), sm, when, f_inn, f_meta,
            inn, meta)


def _same_rts(ref, got, rows):
    fwd, sm, parts, when, f_inn, f_meta, inn, meta = got
    for f in FIELDS:
        assert np.array_equal(getattr(ref, f), getattr(sm, f)), (rows, f)
        assert np.array_equal(getattr(ref.forward, f), getattr(fwd, f)), (rows, "forward", f)
    for f in INN:
        assert np.array_equal(getattr(ref.innovations, f), getattr(inn, f), equal_nan=True), (rows, f)
        assert np.array_equal(getattr(ref.forward.innovations, f), getattr(f_inn, f), equal_nan=True), (rows, f)
    _same_tree(_no_spill(ref.meta), _no_spill(meta))
    _same_tree(ref.forward.meta, f_meta)
    # each piece's smoothed rows come after its last sample, not after the log's: all but the last
    # piece's before the last chunk (unless the log is one chunk)
    if rows < len(ref.t) // 2:
        early = [p for p, w in zip(parts, when) if not w]
        assert early and float(early[-1].t[-1]) < ref.meta["imu_gaps"][-1]["start"] + 1e-9, rows


@pytest.mark.parametrize("sources", ["", "nhc,zupt,odometer"])
def test_segmented_smoother_is_run_segmented(car, sources):
    """ekf-rts restarted after IMU gaps (with and without --aiding), chunk by chunk: each piece an RtsRun,
    its backward pass at the piece's last sample, the next piece restarted from its last smoothed epoch:
    run_segmented(run_rts) over the whole log bit for bit (smoothed and forward rows, P at the fixes,
    innovations, both metas), super-blocks of 2 checkpoint blocks and of the chunk size."""
    log, cfg, init = _aided_case(car, sources)
    ref = get("ekf-rts")(log.with_(truth=None), cfg, init, "x")
    assert ref.meta["segments"] == 4 and ref.forward.meta["segments"] == 4
    for i, rows in enumerate(_sizes(log, ref)):
        _same_rts(ref, _segmented_rts(log, cfg, init, rows, bool(sources), block=512 if i % 2 else None), rows)


def test_segmented_smoother_with_one_piece_solved(car):
    """No fix after the first gap: the later pieces have no solution (noted in their gaps), the smoother's
    and its forward pass's metas as run_segmented's single part leaves them (the forward's without the
    gaps)."""
    log, cfg, init = _aided_case(car, "")
    blind, _ = remove_gps(log, [(55.0, 1000.0)])
    ref = get("ekf-rts")(blind.with_(truth=None), cfg, init, "x")
    assert "segments" not in ref.meta and all(g["restart_t"] is None for g in ref.meta["imu_gaps"])
    assert "imu_gaps" not in ref.forward.meta
    for rows in (777, len(blind.imu.t)):
        _same_rts(ref, _segmented_rts(blind, cfg, init, rows, False), rows)


def test_each_piece_ends_on_its_filtered_epoch(car):
    """The RTS boundary condition at each piece's last epoch (smoothed = filtered: nothing after it) holds
    bit for bit for every field the restart carries, so the next piece's restart (from the smoothed
    Result, as run_segmented's parts[-1]) is the one the forward pass would give."""
    log, cfg, init = _aided_case(car, "")
    ref = get("ekf-rts")(log.with_(truth=None), cfg, init, "x")
    ends = [int(np.searchsorted(ref.t, g["start"])) for g in ref.meta["imu_gaps"]]
    assert len(ends) == 3
    for k in ends:
        assert ref.t[k] == ref.forward.t[k]
        for f in ("lat", "lon", "h", "vel", "quat", "bias_accel", "bias_gyro", "sigma"):
            assert np.array_equal(getattr(ref, f)[k], getattr(ref.forward, f)[k]), (k, f)
        assert not np.array_equal(ref.sigma[k - 500], ref.forward.sigma[k - 500])      # before it: smoothed


def test_segmented_run_close_removes_the_pieces_files(car):
    """An aborted replay (pipeline._Stage.abort -> close) removes the spill files of the piece being run
    and of the pieces whose smoothed rows were not taken yet."""
    log, cfg, init = _aided_case(car, "")
    made = []

    def make(info, c, i, gps, mag, odometer=None):
        made.append(RtsRun(info, c, i, "x"))
        return made[-1]

    run = SegmentedRun(make, log.with_(truth=None), cfg, init, "x", odometer=True)
    t = log.imu.t
    k = int(np.searchsorted(t, 155.0))           # into the third piece: two pieces ended, not delivered
    for c, _ in iter_chunks(log.with_(truth=None), k):
        run.feed(c)
        break
    assert len(made) == 3 and len(run.ready) == 2
    files = [r.sp_ck.f for r in made]
    assert all(not f.closed for f in files)
    run.close()
    assert all(f is None or f.closed for f in files) and all(r.sp_ck.f is None for r in made)


def _windows_of_run_segmented(log, cfg, init):
    """The GPS and odometer stamps of each piece run_segmented hands its runner (_sub_log's windows)."""
    from insgps_cli.estimators.gaps import run_segmented

    seen = []

    from insgps_cli.estimators.ekf import run_filter

    seen = []

    def spy(sub, c, i, name, progress=None):
        seen.append((sub.gps.t.copy(), sub.odometer.t.copy()))
        return run_filter(sub, c, i, "closed", name)

    run_segmented(spy, log.with_(truth=None), cfg, init, "x")
    return seen


def test_each_piece_gets_the_windows_of_run_segmented(car):
    """Each piece's run gets the fixes and odometer samples run_segmented's _sub_log gives its piece (the
    first piece from the log's start, the last to its end, the others over their own span): the aiding
    detector's GNSS speed and the odometer updates see the piece's samples only."""
    log, cfg, init = _aided_case(car, "nhc,zupt,odometer")
    ref = _windows_of_run_segmented(log, cfg, init)
    got = []

    def make(info, c, i, gps, mag, odometer=None):
        got.append((gps.t.copy(), odometer.t.copy()))
        return FilterRun(info, c, i, "closed", "x", aiding_input=(gps, odometer))

    run = SegmentedRun(make, log.with_(truth=None), cfg, init, "x", odometer=True)
    for c, _ in iter_chunks(log.with_(truth=None), 3000):
        run.feed(c)
    run.finish()
    assert len(ref) == len(got) == 4
    for (ga, oa), (gb, ob) in zip(ref, got):
        assert np.array_equal(ga, gb) and np.array_equal(oa, ob)
    assert ref[1][1][0] >= HOLES[0][1] and ref[1][1][-1] <= HOLES[1][0]       # a middle piece's own span


# -- the replay ------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def car_mcap(tmp_path_factory):
    """The generated car (240 s, 100 Hz) with the three IMU holes, written to MCAP (a streamed source)."""
    from insgps_cli.io import write_log

    log = cut_imu(build_generation("car", preset="consumer", duration=240.0).generate(2))
    p = tmp_path_factory.mktemp("gapcar") / "car.mcap"
    write_log(log, p, force=True)
    return p, log


def no_whole(monkeypatch):
    """McapSource.whole raises: the replay must never materialise the log."""
    from insgps_cli.source import McapSource

    def whole(self):
        raise AssertionError("the replay read the whole log")

    monkeypatch.setattr(McapSource, "whole", whole)




def _replay(monkeypatch, path, out, stream, names, **kw):
    from insgps_cli import pipeline
    from insgps_cli.recording import read_scalar_series

    monkeypatch.setattr(pipeline, "STREAM_AIDING", stream)
    monkeypatch.setattr(pipeline, "STREAM_SMOOTHER", stream)
    monkeypatch.setattr("insgps_cli.chunks.CHUNK_ROWS", 3000)        # several chunks, boundaries near the gaps
    (out / "exp").mkdir(parents=True)
    job = pipeline.ReplayJob(str(path), names, str(out / "r.rrd"), init_method="truth", export_dir=str(out / "exp"),
                             export_format="parquet", **kw)
    rep = ListReport()
    return pipeline.run_replay(job, rep), rep, read_scalar_series(str(out / "r.rrd"))


@pytest.mark.parametrize("aiding", [None, "nhc,zupt,odometer"])
def test_replay_streams_restarted_smoother_and_aiding(car_mcap, tmp_path, monkeypatch, aiding):
    """The replay of an MCAP log with IMU gaps (ekf-closed, ekf-open, ekf-rts; with and without --aiding),
    streamed with McapSource.whole raising: the summary (to the last bits of the running sums), the
    exported rows, the warnings and every recorded series of the whole-log stages (run_segmented over the
    whole log at its last chunk)."""
    pq = pytest.importorskip("pyarrow.parquet")
    path, log = car_mcap
    names = ["ekf-closed", "ekf-open", "ekf-rts"]
    kw = {"aiding": aiding} if aiding else {}
    ref, ref_rep, ref_rr = _replay(monkeypatch, path, tmp_path / "whole", False, names, **kw)
    no_whole(monkeypatch)
    # what each piece's filter (ekf-closed / ekf-open / ekf-rts's forward pass) is given for its aiding,
    # and when the smoother's pieces deliver their rows (after the piece's end, not the log's)
    given, fed, delivered = {}, [0], []
    init0, feed0, sm0 = FilterRun.__init__, SegmentedRun.feed, SegmentedRun.smoothed

    def init_spy(self, info, cfg, init, mode, name, *a, aiding_input=None, **k):
        if aiding_input is not None:
            given.setdefault(name, []).append((aiding_input[0].t.copy(), aiding_input[1].t.copy()))
        init0(self, info, cfg, init, mode, name, *a, aiding_input=aiding_input, **k)

    def feed_spy(self, chunk):
        fed[0] += 1
        return feed0(self, chunk)

    def smoothed_spy(self, rows=None):
        for r in sm0(self, rows):
            delivered.append((fed[0], float(r.t[-1])))
            yield r

    monkeypatch.setattr(FilterRun, "__init__", init_spy)
    monkeypatch.setattr(SegmentedRun, "feed", feed_spy)
    monkeypatch.setattr(SegmentedRun, "smoothed", smoothed_spy)
    got, got_rep, got_rr = _replay(monkeypatch, path, tmp_path / "stream", True, names, **kw)
    n_chunks = fed[0] // len(names)
    assert n_chunks > 5 and delivered and delivered[0][0] < len(names) * n_chunks // 2     # well before the end
    if aiding:
        from insgps_cli.pipeline import load_checked_log

        read = load_checked_log(str(path), {}, lambda w: None)       # the file's stamps, read whole
        cfg = _cfg(C.resolve(None, {}, None, physical_tuning(read.meta, read.imu))[0], aiding)
        ref_win = _windows_of_run_segmented(read, cfg, initial_state(read, cfg, "truth"))
        assert set(given) == {"ekf-closed", "ekf-open", "ekf-rts.forward"}
        for name, wins in given.items():
            assert len(wins) == len(ref_win) == 4, name
            for (ga, oa), (gb, ob) in zip(ref_win, wins):
                assert np.array_equal(ga, gb) and np.array_equal(oa, ob), name
    assert_close_tree(drop_times(ref), drop_times(got), 1e-12, 1e-15)
    for s in got["estimators"]:
        assert len(s["imu_gaps"]) == 3 and all(g["restart_t"] is not None for g in s["imu_gaps"]), s["estimator"]
        if aiding:
            assert s["aiding"]["zupt"]["accepted"] > 5, s["aiding"]
    for name in names:
        a = pq.read_table(tmp_path / "whole" / "exp" / f"{name}.parquet")
        b = pq.read_table(tmp_path / "stream" / "exp" / f"{name}.parquet")
        assert a.num_rows > 0.9 * len(log.imu.t) and a.equals(b), name
    assert got_rep.warnings == ref_rep.warnings
    assert sorted(ref_rr) == sorted(got_rr)
    for k in ref_rr:
        assert np.array_equal(np.asarray(ref_rr[k][0]), np.asarray(got_rr[k][0])), k
        assert np.array_equal(np.asarray(ref_rr[k][1]), np.asarray(got_rr[k][1]), equal_nan=True), k


# -- nothing in a replay holds the whole log ----------------------------------------------------------

@pytest.fixture(scope="module")
def small_cars(tmp_path_factory):
    """A 90 s car at 100 Hz (odometer, magnetometer, stops, truth) as MCAP, without and with IMU holes."""
    from insgps_cli.io import write_log

    log = build_generation("car", preset="consumer", duration=90.0).generate(3)
    d = tmp_path_factory.mktemp("cars")
    paths = {}
    for gaps, lg in ((False, log), (True, cut_imu(log, ((30.0, 32.5), (61.2, 63.0))))):
        paths[gaps] = d / f"car_{'gaps' if gaps else 'plain'}.mcap"
        write_log(lg, paths[gaps], force=True)
        if gaps:                    # our CSV folder: a streamed text source (source_text.TextSource)
            paths["csv"] = d / "car_gaps_csv"
            write_log(lg, paths["csv"], force=True)
    return paths


@pytest.mark.parametrize("output", ["report", "export"])
@pytest.mark.parametrize("aiding", [None, "nhc,zupt,odometer"])
@pytest.mark.parametrize("gaps", [False, True])
def test_no_replay_reads_the_whole_log(small_cars, tmp_path, monkeypatch, gaps, aiding, output):
    """Every estimator (ins, ekf-closed, ekf-open, ekf-rts, ogg) x IMU gaps or none x --aiding or none x
    --report or --export (each with the recording), on a streamed MCAP log, with McapSource.whole and
    McapSource.whole_truth raising: the replay never materialises the log or its truth, and runs every
    estimator to its end (restarted after each gap)."""
    _replay_without_whole(small_cars[gaps], tmp_path, monkeypatch, gaps, aiding, output)


@pytest.mark.parametrize("output", ["report", "export"])
def test_no_replay_of_a_text_log_reads_the_whole_log(small_cars, tmp_path, monkeypatch, output):
    """The same on our CSV folder (streamed by source_text.TextSource, a McapSource) with IMU gaps and
    --aiding."""
    from insgps_cli.source import open_source

    src = open_source(str(small_cars["csv"]), {}, lambda w: None)
    assert type(src).__name__ == "TextSource"
    src.close()
    _replay_without_whole(small_cars["csv"], tmp_path, monkeypatch, True, "nhc,zupt,odometer", output)


def _replay_without_whole(path, tmp_path, monkeypatch, gaps, aiding, output):
    from insgps_cli import pipeline
    from insgps_cli.source import McapSource

    no_whole(monkeypatch)

    def whole_truth(self):
        raise AssertionError("the replay read the whole truth")

    monkeypatch.setattr(McapSource, "whole_truth", whole_truth)
    monkeypatch.setattr("insgps_cli.chunks.CHUNK_ROWS", 2000)
    names = ["ins", "ekf-closed", "ekf-open", "ekf-rts", "ogg"]
    kw = {"aiding": aiding} if aiding else {}
    if output == "report":
        (tmp_path / "rep").mkdir()
        kw["report_dir"] = str(tmp_path / "rep")
    else:
        (tmp_path / "exp").mkdir()
        kw.update(export_dir=str(tmp_path / "exp"), export_format="parquet")
    job = pipeline.ReplayJob(str(path), names, str(tmp_path / "r.rrd"), **kw)
    rep = ListReport()
    s = pipeline.run_replay(job, rep)
    assert [e["estimator"] for e in s["estimators"]] == names
    for e in s["estimators"]:
        assert len(e.get("imu_gaps") or []) == (2 if gaps else 0), e["estimator"]
        if aiding and e["estimator"].startswith("ekf"):
            assert e["aiding"]["odometer"]["accepted"] > 10, e["estimator"]
    assert (tmp_path / "r.rrd").stat().st_size > 0
    if output == "report":
        assert (tmp_path / "rep" / "index.html").exists()
    else:
        assert len(list((tmp_path / "exp").glob("*.parquet"))) == len(names)


def test_aiding_summary_counts_every_piece(car):
    """With IMU gaps the aiding meta joins every piece's (gaps.join_aiding): the summary's updates,
    accepted and rejected per source are the sums of each piece's own run (run_filter on the piece, as
    run_segmented hands it), its mean NIS that of all their accepted updates, the still fraction that of
    all their epochs, the records and standstill intervals every piece's; the chunked run's the same."""
    from insgps_cli.estimators.ekf import run_filter
    from insgps_cli.estimators.gaps import run_segmented

    log, cfg, init = _aided_case(car, "nhc,zupt,odometer")
    pieces = []

    def spy(sub, c, i, name, progress=None):
        pieces.append(run_filter(sub, c, i, "closed", name))
        return pieces[-1]

    ref = run_segmented(spy, log.with_(truth=None), cfg, init, "x")
    assert len(pieces) == 4
    got = ref.meta["aiding"]["summary"]
    for src in ("nhc", "zupt", "odometer"):
        each = [p.meta["aiding"]["summary"][src] for p in pieces]
        for k in ("updates", "accepted", "rejected"):
            assert got[src][k] == sum(e[k] for e in each) > 0 or k == "rejected", (src, k)
        nis = np.concatenate([p.meta["aiding"]["records"][src]["nis"][p.meta["aiding"]["records"][src]["accepted"]]
                              for p in pieces])
        assert got[src]["mean_nis"] == pytest.approx(float(np.mean(nis)), rel=1e-12), src
    assert got["odometer"]["scale_factor"] == pieces[-1].meta["aiding"]["summary"]["odometer"]["scale_factor"]
    still = sum(p.meta["aiding"]["summary"]["still"]["epochs"] for p in pieces)
    assert got["still"]["epochs"] == still and got["still"]["fraction"] == pytest.approx(
        still / sum(len(p.t) for p in pieces), rel=1e-15)
    rec_t = ref.meta["aiding"]["records"]["odometer"]["t"]
    assert rec_t[-1] > HOLES[-1][1] and np.all(np.diff(rec_t) > 0)
    assert len(ref.meta["aiding"]["still"]) == sum(len(p.meta["aiding"]["still"]) for p in pieces)

    def make(info, c, i, gps, mag, odometer=None):
        return FilterRun(info, c, i, "closed", "x", aiding_input=(gps, odometer))

    run = SegmentedRun(make, log.with_(truth=None), cfg, init, "x", odometer=True)
    for c, _ in iter_chunks(log.with_(truth=None), 3000):
        run.feed(c)
    _same_tree(ref.meta["aiding"], run.finish()[1]["aiding"])
