"""The streamed log source (insgps_cli.source, issue 22) against the whole read: an MCAP file read in
one streamed pass gives the chunks of ``iter_chunks(read_log + check_log)`` bit for bit (IMU, GPS,
magnetometer, truth) at several chunk sizes, the same warnings, the same replay (summary, export,
recording); odd files fall back to the whole read with its warnings and errors unchanged."""

from __future__ import annotations

import dataclasses
import json
import os
import re
from pathlib import Path

import numpy as np
import pytest

from insgps_cli import chunks as chunks_mod
from insgps_cli import source as source_mod
from insgps_cli.chunks import iter_chunks
from insgps_cli.errors import LogError
from insgps_cli.io import write_log
from insgps_cli.pipeline import ReplayJob, load_checked_log, run_replay
from insgps_cli.sim import gnss, sensors
from insgps_cli.sim.generate import generate
from insgps_cli.sim.trajectory import scenario
from insgps_cli.source import McapSource, MemorySource, open_source, pairwise_sum
from streamcases import assert_same_replay

ROOT = Path(__file__).resolve().parent.parent
FIXTURES = [ROOT / "fixtures" / "circle_tactical.mcap", ROOT / "fixtures" / "circle_thesis.mcap"]


def _same(a, b, what):
    if a is None or b is None:
        assert a is None and b is None, what
        return
    assert type(a) is type(b) or what == "imu", what
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            assert isinstance(x, np.ndarray) and isinstance(y, np.ndarray), (what, f.name)
            assert x.shape == y.shape and x.dtype == y.dtype, (what, f.name)
            assert np.array_equal(x, y, equal_nan=True), (what, f.name)
        elif isinstance(x, dict) or isinstance(y, dict):
            assert (x is None) == (y is None) and all(np.array_equal(x[k], y[k]) for k in (x or {})), (what, f.name)
        else:
            assert x == y, (what, f.name)


def _compare(path, rows_list=(1000, 4099, 1 << 16)):
    w_stream, w_whole = [], []
    src = open_source(path, {}, w_stream.append)
    try:
        assert isinstance(src, McapSource)
        log = load_checked_log(path, {}, w_whole.append)
        assert w_stream == w_whole
        assert src.meta == log.meta and (src.t0_ns, src.time_base, src.name) == (log.t0_ns, log.time_base, log.name)
        assert np.array_equal(src.imu_t, log.imu.t)
        for rows in rows_list:
            n = 0
            for (c1, t1), (c2, t2) in zip(src.chunks(rows), iter_chunks(log, rows), strict=True):
                assert (c1.index, c1.start, c1.last) == (c2.index, c2.start, c2.last)
                _same(c1.imu, c2.imu, "imu")
                assert c1.imu.gyro.flags.c_contiguous and c1.imu.accel.flags.c_contiguous
                _same(c1.gps, c2.gps, "gps")
                _same(c1.mag, c2.mag, "mag")
                _same(t1, t2, "truth")
                n += 1
            assert n == -(-len(log.imu.t) // rows)
        whole = src.whole()
        for k in ("imu", "gps", "mag", "truth", "odometer"):
            _same(getattr(whole, k), getattr(log, k), k)
        f_rms = float(np.sqrt(np.mean(np.sum(log.imu.accel ** 2, axis=1))))
        w_rms = float(np.sqrt(np.mean(np.sum(log.imu.gyro ** 2, axis=1))))
        assert src.imu_rms() == (f_rms, w_rms)
        return src, log
    finally:
        src.close()


@pytest.mark.parametrize("path", FIXTURES, ids=lambda p: p.name)
def test_streamed_chunks_are_the_whole_reads(path):
    src, log = _compare(path)
    assert log.truth is not None and log.gps is not None


@pytest.fixture(scope="module")
def gen_log():
    """60 s circle at 100 Hz with a 50 Hz magnetometer and GPS velocity."""
    return generate(scenario("circle", duration=60.0), imu_rate=100.0, imu_spec=sensors.get_preset("tactical"),
                    preset_name="tactical", gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic",
                    mag_spec=gnss.MagSpec(rate=50.0, noise=(1e-7,) * 3), seed=7)


@pytest.fixture(scope="module")
def gen_mcap(gen_log, tmp_path_factory):
    p = tmp_path_factory.mktemp("src") / "log.mcap"
    write_log(gen_log, p, force=True)
    return p


def test_streamed_chunks_with_magnetometer(gen_mcap):
    src, log = _compare(gen_mcap, (333, 1000, 6001, 10 ** 6))
    assert log.mag is not None and len(log.mag.t) > 1000


def _fallback(path, **kw):
    """The source of an odd file is the whole read, with the whole read's warnings."""
    w1, w2 = [], []
    src = open_source(path, kw, w1.append)
    assert isinstance(src, MemorySource)
    log = load_checked_log(path, kw, w2.append)
    assert w1 == w2
    _same(src.whole().imu, log.imu, "imu")
    return w1


def _rewrite(src, dst, edit):
    """Copy the MCAP file ``src`` to ``dst`` with the mcap library (schemas, channels, metadata,
    messages in order), the payloads of each topic passed through ``edit(topic, payloads)``."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as f:
        r = make_reader(f)
        summ = r.get_summary()
        msgs = list(r.iter_messages())
        meta = list(r.iter_metadata())
    by: dict = {}
    for sc, ch, m in msgs:
        by.setdefault(ch.topic, []).append(m.data)
    by = {k: edit(k, v) for k, v in by.items()}
    with open(dst, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="test")
        sids = {sid: w.register_schema(sc.name, sc.encoding, sc.data) for sid, sc in summ.schemas.items()}
        cids = {cid: w.register_channel(ch.topic, ch.message_encoding, sids.get(ch.schema_id, 0), ch.metadata)
                for cid, ch in summ.channels.items()}
        for md in meta:
            w.add_metadata(md.name, md.metadata)
        k = {}
        for sc, ch, m in msgs:
            i = k[ch.topic] = k.get(ch.topic, -1) + 1
            w.add_message(cids[ch.id], m.log_time, by[ch.topic][i], m.publish_time, m.sequence)
        w.finish()


def test_stamps_going_backwards_fall_back(gen_mcap, tmp_path):
    """Two IMU payloads swapped (their header stamps go backwards, the log times do not): the whole
    read, which sorts them."""
    def edit(topic, data):
        if topic == "/imu/data":
            data[500], data[501] = data[501], data[500]
        return data

    p = tmp_path / "back.mcap"
    _rewrite(gen_mcap, p, edit)
    _fallback(p)
    src = open_source(p, {"time": "log"}, lambda w: None)        # the log times are in order: streamed
    assert isinstance(src, McapSource)
    src.close()


def test_rewritten_file_streams(gen_mcap, tmp_path):
    """The same file written by the mcap library streams and gives the whole read's chunks."""
    p = tmp_path / "copy.mcap"
    _rewrite(gen_mcap, p, lambda topic, data: data)
    _compare(p, (1000,))


def test_duplicate_messages_fall_back(gen_log, tmp_path):
    imu = gen_log.imu
    idx = np.insert(np.arange(len(imu.t)), 300, 300)
    p = tmp_path / "dup.mcap"
    write_log(gen_log.with_(imu=dataclasses.replace(imu, t=imu.t[idx], gyro=imu.gyro[idx], accel=imu.accel[idx])),
              p, force=True)
    w = _fallback(p)
    assert any("duplicate" in x for x in w)


def test_truncated_file_falls_back(gen_mcap, tmp_path):
    data = gen_mcap.read_bytes()
    p = tmp_path / "cut.mcap"
    p.write_bytes(data[:len(data) * 2 // 3])
    w = _fallback(p)
    assert any("truncated" in x for x in w)


@pytest.mark.parametrize("check_rows", [None, 7])
def test_bad_rows_are_dropped_as_the_whole_read_drops_them(gen_log, tmp_path, monkeypatch, check_rows):
    """NaN IMU rows and a NaN truth row are dropped block by block by validate.Checker: the same
    chunks and warnings as check_log over the whole log (with 7-row check blocks the first IMU row
    dropped is in the second block and the truth row in the 572nd: the kept rows before them are
    copied from the raw spill, which the source uses as it is while nothing is dropped)."""
    if check_rows:
        monkeypatch.setattr(McapSource, "CHECK_ROWS", check_rows)
    g = gen_log.imu.gyro.copy()
    g[[10, 2000, 2001]] = np.nan
    q = gen_log.truth.quat.copy()
    q[4000] = np.nan
    p = tmp_path / "nan.mcap"
    write_log(gen_log.with_(imu=dataclasses.replace(gen_log.imu, gyro=g),
                            truth=dataclasses.replace(gen_log.truth, quat=q)), p, force=True)
    src, log = _compare(p, (1000, 4099))
    assert len(log.imu.t) == len(gen_log.imu.t) - 3


def test_the_checker_is_fed_the_gps_first(gen_mcap):
    """The scan spills the raw rows; the Checker gets the GPS fixes before the IMU and truth (its turn
    and truth checks look the IMU sums and the truth up at the fix stamps as they pass them): nothing
    of the validation is interpolated (facts['checker_inexact'] empty), the facts are the whole read's."""
    from insgps_cli.validate import validate
    from insgps_cli.io import read_log

    src = open_source(gen_mcap, {}, lambda w: None)
    try:
        assert isinstance(src, McapSource)
        assert not src.facts.get("checker_inexact")
        ref = validate(read_log(gen_mcap), str(gen_mcap)).facts
        assert sorted(src.facts) == sorted(ref)
        for k, v in ref.items():
            if isinstance(v, float):
                assert src.facts[k] == pytest.approx(v, rel=1e-9, abs=1e-12), k
    finally:
        src.close()


def test_a_validation_error_is_the_whole_reads(gen_log, tmp_path):
    """An error of the load-time checks raised by the streamed read is the whole read's."""
    g = gen_log.imu.gyro.copy()
    g[: len(g) * 2 // 3] = np.nan             # most rows unusable: imu-mostly-bad
    p = tmp_path / "bad.mcap"
    write_log(gen_log.with_(imu=dataclasses.replace(gen_log.imu, gyro=g)), p, force=True)
    with pytest.raises(LogError) as e1:
        open_source(p, {}, lambda w: None)
    os.environ["INSGPS_READ_WHOLE"] = "1"
    try:
        with pytest.raises(LogError) as e2:
            open_source(p, {}, lambda w: None)
    finally:
        del os.environ["INSGPS_READ_WHOLE"]
    assert str(e1.value) == str(e2.value) and e1.value.finding.code == "imu-mostly-bad"


@pytest.mark.parametrize("n", [1, 7, 8, 129, 1000, 8193, 65537, 300_001])
def test_pairwise_sum_is_numpys(n, monkeypatch):
    rng = np.random.default_rng(n)
    for x in (rng.random(n) * 1e3, rng.random(n) * 10.0 ** rng.uniform(-8, 8, n)):
        ref = np.add.reduce(x)
        for leaf in (16, 200, 1 << 18):
            monkeypatch.setattr(source_mod, "_PAIRWISE_LEAF", leaf)
            assert pairwise_sum(lambda a, b: x[a:b], n) == ref, leaf
    # the per-row sums of squares of a block are those of the whole array
    m = np.random.default_rng(0).normal(size=(n, 3))
    whole = np.sum(m ** 2, axis=1)
    assert np.array_equal(np.concatenate([np.sum(m[a:a + 97] ** 2, axis=1) for a in range(0, n, 97)]), whole)


class _Report:
    def __init__(self):
        self.lines, self.warnings, self.summ = [], [], None

    def line(self, text):
        self.lines.append(text)

    def warning(self, text):
        self.warnings.append(text)

    def config(self, text):
        pass

    def summaries(self, s):
        self.summ = s

    def pooled(self, p):
        pass

    def progress(self, name):
        return None


def _replay(path, out, whole, monkeypatch, **kw):
    from insgps_cli.recording import read_scalar_series

    if whole:
        monkeypatch.setenv("INSGPS_READ_WHOLE", "1")
    else:
        monkeypatch.delenv("INSGPS_READ_WHOLE", raising=False)
    (out / "exp").mkdir(parents=True)
    job = ReplayJob(log_path=str(path), rrd=str(out / "r.rrd"), export_dir=str(out / "exp"), force=True, **kw)
    rep = _Report()
    s = run_replay(job, rep)
    s.pop("timing")
    for e in s["estimators"]:
        e.pop("wall_time_s", None)
    files = {f.name: f.read_bytes() for f in sorted((out / "exp").iterdir())}
    # the .rrd's size varies by a few kB from run to run (rerun stores the recording id and wall-clock
    # times): compared by its series below, not by the size in the 'wrote' line
    lines = [re.sub(r"\(\d+\.\d MB", "(N MB", x.replace(str(out), "OUT")) for x in rep.lines]
    return s, files, lines, rep.warnings, read_scalar_series(str(out / "r.rrd"))


@pytest.mark.parametrize("kw", [
    {"names": ["ins", "ekf-closed", "ogg"]},
    {"names": ["ekf-closed", "ins"], "gnss_outage": (20.0, 10.0, 25.0), "outage_passes": 2},
    {"names": ["ekf-closed", "ogg"], "init_method": "gps"},
], ids=["three", "outage-passes", "gps-init"])
def test_replay_streamed_is_the_whole_reads(gen_mcap, tmp_path, monkeypatch, kw):
    """The replay of a streamed MCAP file (several chunks, the initial state from the first seconds)
    writes the summary, export and recording of the whole read."""
    monkeypatch.setattr(chunks_mod, "CHUNK_ROWS", 1000)
    monkeypatch.setattr(source_mod, "HEAD_S", 25.0)
    a = _replay(gen_mcap, tmp_path / "a", False, monkeypatch, **kw)
    b = _replay(gen_mcap, tmp_path / "b", True, monkeypatch, **kw)
    assert_same_replay(a, b)


@pytest.fixture(scope="module")
def gap_mcap(gen_log, tmp_path_factory):
    """gen_log with two holes in the IMU record (4 s and 2.5 s > max_imu_gap = 1 s; the fixes and the
    magnetometer go on through them), written to MCAP."""
    t = gen_log.imu.t
    keep = ~(((t > 21.0) & (t < 25.0)) | ((t > 40.3) & (t < 42.8)))
    imu = dataclasses.replace(gen_log.imu, **{f.name: getattr(gen_log.imu, f.name)[keep]
                                              for f in dataclasses.fields(gen_log.imu)
                                              if isinstance(getattr(gen_log.imu, f.name), np.ndarray)})
    p = tmp_path_factory.mktemp("gap") / "gap.mcap"
    write_log(gen_log.with_(imu=imu), p, force=True)
    return p


def _no_whole(monkeypatch):
    """The streamed source's whole() raises: what is guarded is that the replay never materialises the log."""
    def whole(self):
        raise AssertionError("the replay read the whole log")

    monkeypatch.setattr(McapSource, "whole", whole)


@pytest.mark.parametrize("head_s", [60.0, 1.0])
def test_replay_restarted_after_imu_gaps_streams(gap_mcap, tmp_path, monkeypatch, head_s):
    """Runs restarted after IMU gaps (estimators/gaps.SegmentedRun) on a streamed log: the summary,
    export and recording of the whole read (INSGPS_READ_WHOLE=1: the Log in memory), without the
    whole log (whole() raises), with the chunk boundaries around the gaps and the restarts' attitude
    from the first head_s seconds after the restart fix."""
    from insgps_cli.estimators import gaps

    monkeypatch.setattr(chunks_mod, "CHUNK_ROWS", 1000)
    monkeypatch.setattr(source_mod, "HEAD_S", 25.0)
    monkeypatch.setattr(gaps, "RESTART_HEAD_S", head_s)
    kw = {"names": ["ins", "ekf-closed", "ogg"]}
    b = _replay(gap_mcap, tmp_path / "b", True, monkeypatch, **kw)
    _no_whole(monkeypatch)
    a = _replay(gap_mcap, tmp_path / "a", False, monkeypatch, **kw)
    for e in a[0]["estimators"]:
        assert len(e["imu_gaps"]) == 2 and e["imu_gaps"][0]["restart_t"] is not None, e["estimator"]
    assert_same_replay(a, b)


def test_rows_by_range_are_the_whole_reads(gap_mcap):
    """imu_rows, mag_count, mag_range of a streamed source and the pieces' magnetometer windows of a
    restarted run (SegmentedRun._mag_in) are the slices and masks of the whole read's arrays."""
    from insgps_cli.chunks import _sl
    from insgps_cli.estimators.gaps import SegmentedRun

    src = open_source(gap_mcap, {}, lambda w: None)
    log = load_checked_log(gap_mcap, {}, lambda w: None)
    try:
        assert isinstance(src, McapSource)
        n, mt = len(log.imu.t), log.mag.t
        for a, b in ((0, 7), (4095, 4100), (n - 3, n), (5, 5)):
            _same(src.imu_rows(a, b), _sl(log.imu, a, b), "imu")
        for x in (mt[0], mt[17], mt[17] + 1e-6, mt[-1], -1.0):
            assert src.mag_count(x) == np.searchsorted(mt, x, "right")
        for a, b in ((0, 3), (17, 400), (len(mt) - 2, len(mt))):
            m = src.mag_range(a, b)
            assert np.array_equal(m.t[0:b - a], mt[a:b]) and np.array_equal(m.field[0:b - a], log.mag.field[a:b])
            assert len(m.t) == b - a
        seg = SegmentedRun(lambda *a: None, src, _gap_cfg(), _Init(), "x")
        for lo, hi in ((mt[17], mt[40]), (mt[17] - 1e-10, mt[40] + 1e-10), (mt[17] + 5e-10, mt[40] - 5e-10), (-np.inf, mt[5]), (mt[-5], np.inf)):
            w = seg._mag_in(lo, hi)
            keep = (mt >= lo - 1e-9) & (mt <= hi + 1e-9)
            assert np.array_equal(w.t[0:len(w.t)], mt[keep]) and np.array_equal(w.field[0:len(w.t)], log.mag.field[keep])
    finally:
        src.close()


class _Init:
    t = 0.0


def _gap_cfg():
    class C:
        max_imu_gap = 1.0
    return C()


from insgps_cli.report_html import write_replay_report as _WRITE_REPORT  # noqa: E402


def _report_args(path, out, whole, monkeypatch, **kw):
    """The replay with --report: what it hands report_html.write_replay_report (and the page written)."""
    from insgps_cli import report_html

    got = {}
    real = _WRITE_REPORT

    def capture(out_dir, log, results, **k):
        got.update(log=log, results=list(results), **k)
        return real(out_dir, log, results, **k)

    monkeypatch.setattr(report_html, "write_replay_report", capture)
    if whole:
        monkeypatch.setenv("INSGPS_READ_WHOLE", "1")
    else:
        monkeypatch.delenv("INSGPS_READ_WHOLE", raising=False)
    out.mkdir(parents=True)
    job = ReplayJob(log_path=str(path), report_dir=str(out), force=True, **kw)
    run_replay(job, _Report())
    assert (out / "index.html").exists()
    return got


def _strided(obj, s):
    n = len(obj.t)
    return {f.name: getattr(obj, f.name)[::s] for f in dataclasses.fields(obj)
            if isinstance(getattr(obj, f.name), np.ndarray) and getattr(obj, f.name).shape[:1] == (n,)}


@pytest.mark.parametrize("kw", [{"names": ["ins", "ekf-closed", "ogg"]},
                                {"names": ["ekf-closed", "ins"], "gnss_outage": (20.0, 10.0, 25.0), "outage_passes": 2}],
                         ids=["three", "outage-passes"])
def test_report_streams(gen_mcap, tmp_path, monkeypatch, kw):
    """--report on a streamed log: the truth, GPS, results and errors the report draws are those of the
    whole read (INSGPS_READ_WHOLE=1), the truth is recording.decimate_log's of the whole truth, and the
    log is never materialised (whole() raises); with a report bound of R rows a series every series is
    the unbounded one strided by the factor that keeps it to <= R rows."""
    from insgps_cli import report_html
    from insgps_cli.recording import _stride, decimate_log

    monkeypatch.setattr(chunks_mod, "CHUNK_ROWS", 1000)
    monkeypatch.setattr(source_mod, "HEAD_S", 25.0)
    b = _report_args(gen_mcap, tmp_path / "b", True, monkeypatch, **kw)
    _no_whole(monkeypatch)
    a = _report_args(gen_mcap, tmp_path / "a", False, monkeypatch, **kw)
    ref_log = load_checked_log(gen_mcap, {}, lambda w: None)
    ref_truth = decimate_log(ref_log, 50.0).truth
    assert len(ref_truth.t) < len(ref_log.truth.t)
    for x in (a, b):
        _same(x["log"].truth, dataclasses.replace(ref_truth, sensor_errors=None), "truth")
        _same(x["log"].gps, a["log"].gps, "gps")
    assert [r.name for r in a["results"]] == [r.name for r in b["results"]]
    for r1, r2 in zip(a["results"], b["results"], strict=True):
        _same(dataclasses.replace(r1, meta={}, innovations=None), dataclasses.replace(r2, meta={}, innovations=None),
              r1.name)
        _same(r1.innovations, r2.innovations, r1.name)
        assert json.dumps(r1.meta, sort_keys=True, default=str) == json.dumps(r2.meta, sort_keys=True, default=str)
    assert sorted(a["errors"]) == sorted(b["errors"])
    for k in a["errors"]:
        _same(a["errors"][k], b["errors"][k], k)
    # bounded: 300 rows a series
    assert all(len(r.t) > 1000 for r in a["results"]), [len(r.t) for r in a["results"]]
    monkeypatch.setattr(report_html, "REPORT_ROWS", 300)
    c = _report_args(gen_mcap, tmp_path / "c", False, monkeypatch, **kw)
    s_t = _stride(ref_log.truth.t, 50.0)
    m = report_html.report_stride(s_t, len(ref_log.truth.t)) // s_t
    assert m > 1 and len(c["log"].truth.t) <= 300
    full = _strided(ref_log.truth, s_t * m)
    for f, v in full.items():
        assert np.array_equal(getattr(c["log"].truth, f), v), f
    for r1, r2 in zip(c["results"], a["results"], strict=True):
        assert 0 < len(r1.t) <= 300
        k = round((r1.t[1] - r1.t[0]) / (r2.t[1] - r2.t[0]))
        assert k > 1, (r1.name, r1.t[:3], r2.t[:3], len(r1.t), len(r2.t))
        for f, v in _strided(r2, k).items():
            if f != "innovations":
                assert np.array_equal(getattr(r1, f), v, equal_nan=True), (r1.name, f)
    for n in c["errors"]:
        e1, e2 = c["errors"][n], a["errors"][n]
        k = round((e1.t[1] - e1.t[0]) / (e2.t[1] - e2.t[0]))
        for f, v in _strided(e2, k).items():
            assert np.array_equal(getattr(e1, f), v, equal_nan=True), (n, f)


@pytest.mark.parametrize("s", [1, 3, 7])
def test_strided_truth_of_overlapping_parts(gen_log, s):
    """report_html.StridedTruth of overlapping truth parts (a truth at its own epochs: each chunk's truth
    begins at the last sample at or before the chunk) is every s-th sample of the whole truth."""
    from insgps_cli.report_html import StridedTruth

    tr = gen_log.truth
    n = len(tr.t)
    acc = StridedTruth(s)
    for a in range(0, n, 997):
        acc.add(chunks_mod._sl(tr, max(0, a - 2), min(n, a + 997 + 1)))
    got = acc.truth()
    for f, v in _strided(tr, s).items():
        assert np.array_equal(getattr(got, f), v), (s, f)
