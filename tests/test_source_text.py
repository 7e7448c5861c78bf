"""Text logs streamed (insgps_cli/source_text.py, issue 22) against the whole read: a KF-GINS dataset
and our CSV folder read in byte blocks give the chunks of ``iter_chunks(read_log + check_log)`` bit
for bit (IMU with its increments, GPS, magnetometer, truth) at several block and chunk sizes, the
same metadata and warnings, the same replay (summary, export, recording); anything odd falls back to
the whole read, whose errors (one line naming the file, the line and the problem) and warnings are
unchanged."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import pytest
from test_io_text import SOW0, write_kfgins
from test_source import _replay, _same

from insgps_cli import chunks as chunks_mod
from insgps_cli import source as source_mod
from insgps_cli import source_text
from insgps_cli.chunks import iter_chunks
from insgps_cli.errors import LogError
from insgps_cli.io import text_common as tc
from insgps_cli.io import write_log
from insgps_cli.pipeline import load_checked_log
from insgps_cli.sim import gnss, sensors
from insgps_cli.sim.generate import generate
from insgps_cli.sim.trajectory import scenario
from streamcases import assert_same_replay
from insgps_cli.source import MemorySource, open_source
from insgps_cli.source_text import TextSource

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def gen_log():
    """40 s circle at 100 Hz with a 50 Hz magnetometer, GPS velocity and the truth's biases."""
    return generate(scenario("circle", duration=40.0), imu_rate=100.0, imu_spec=sensors.get_preset("tactical"),
                    preset_name="tactical", gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic",
                    mag_spec=gnss.MagSpec(rate=50.0, noise=(1e-7,) * 3), seed=11)


@pytest.fixture(scope="module")
def kf_dir(gen_log, tmp_path_factory):
    return write_kfgins(tmp_path_factory.mktemp("kf") / "ds", gen_log)


@pytest.fixture(scope="module")
def csv_dir(gen_log, tmp_path_factory):
    p = tmp_path_factory.mktemp("csv") / "log"
    write_log(gen_log, p, force=True)
    return p


@pytest.fixture
def small_blocks(monkeypatch):
    """Blocks of a few hundred lines (and Checker blocks of 1000 rows): many block boundaries."""
    monkeypatch.setattr(tc, "BLOCK_BYTES", 40_000)
    monkeypatch.setattr(TextSource, "CHECK_ROWS", 1000)


def _compare(path, rows_list=(333, 1000, 1 << 16), accept=(), **kw):
    w_stream, w_whole = [], []
    src = open_source(path, kw, w_stream.append, accept)
    src._warnings = w_stream
    try:
        assert isinstance(src, TextSource)
        log = load_checked_log(path, kw, w_whole.append, accept)
        assert w_stream == w_whole
        assert src.meta == log.meta and (src.t0_ns, src.time_base, src.name) == (log.t0_ns, log.time_base, log.name)
        assert np.array_equal(src.imu_t, log.imu.t) and src.dt_nominal == log.imu.dt_nominal
        for rows in rows_list:
            n = 0
            for (c1, t1), (c2, t2) in zip(src.chunks(rows), iter_chunks(log, rows), strict=True):
                assert (c1.index, c1.start, c1.last) == (c2.index, c2.start, c2.last)
                _same(c1.imu, c2.imu, "imu")
                _same(c1.gps, c2.gps, "gps")
                _same(c1.mag, c2.mag, "mag")
                _same(t1, t2, "truth")
                n += 1
            assert n == -(-len(log.imu.t) // rows)
        whole = src.whole()
        for k in ("imu", "gps", "mag", "truth", "odometer"):
            _same(getattr(whole, k), getattr(log, k), k)
        assert src.imu_rms() == MemorySource(log).imu_rms()
        head = src.head(10.0)
        k = len(head.imu.t)
        assert 0 < k < len(log.imu.t)
        for f in ("t", "gyro", "accel", "dtheta", "dv"):
            x, y = getattr(head.imu, f), getattr(log.imu, f)
            assert (x is None and y is None) or np.array_equal(x, y[:k]), f
        assert head.imu.dt_nominal == log.imu.dt_nominal
        return src, log
    finally:
        src.close()


def _whole_error(path, **kw):
    os.environ["INSGPS_READ_WHOLE"] = "1"
    try:
        with pytest.raises(LogError) as e:
            open_source(path, kw, lambda w: None)
    finally:
        del os.environ["INSGPS_READ_WHOLE"]
    return str(e.value)


def _falls_back(path, **kw):
    """An odd log: the whole read's source, warnings, or error (the same one line)."""
    w1, w2 = [], []
    try:
        src = open_source(path, kw, w1.append)
    except LogError as e:
        assert str(e) == _whole_error(path, **kw)
        assert "\n" not in str(e)
        return str(e)
    assert isinstance(src, MemorySource)
    log = load_checked_log(path, kw, w2.append)
    assert w1 == w2
    _same(src.whole().imu, log.imu, "imu")
    return w1


# ---------------------------------------------------------------------------------------- blocks
@pytest.mark.parametrize("text", [
    b"1 2 3\n4 5 6\n",
    b"1 2 3\r\n4 5 6\r\n\r\n7 8 9",
    b"\xef\xbb\xbf  1\t2   3 \n\n\n4 5 6\n  \n7 8 9\n",
    b"1,2,3\n4, 5 ,6\n\n7,8,9\n",
    b"0.1 -2.5e-3 nan\n1e10 -0 7\n" * 50,
])
@pytest.mark.parametrize("block", [3, 7, 16, 1 << 20])
def test_numeric_blocks_are_numeric_block(tmp_path, text, block):
    p = tmp_path / "x.txt"
    p.write_bytes(text)
    whole, _lines = tc.numeric_block(p)
    got = np.concatenate(list(tc.numeric_blocks(p, block_bytes=block)))
    assert got.shape == whole.shape and got.tobytes() == whole.tobytes()


@pytest.mark.parametrize("block", [3, 16, 1 << 20])
def test_numeric_blocks_of_a_byte_range(tmp_path, block):
    """start / stop (the mapped reader's header and footer lines): the numbers of those bytes only."""
    body = b"".join(b"%d.5,%d,-%d\n" % (k, 2 * k, k) for k in range(40))
    text = b"\xef\xbb\xbfname,a,b\n" + body + b"cut,li"
    p = tmp_path / "x.csv"
    p.write_bytes(text)
    q = tmp_path / "y.csv"
    q.write_bytes(body)
    start = text.index(b"\n") + 1
    got = np.concatenate(list(tc.numeric_blocks(p, block_bytes=block, start=start, stop=len(text) - 6)))
    assert got.tobytes() == tc.numeric_block(q)[0].tobytes() and got.shape == (40, 3)


@pytest.mark.parametrize("text", [b"1 2 3\n# c\n4 5 6\n", b"1 2 3\n4 5\n", b"1 2 3\n4 x 6\n", b"1,2,3\n4,,6\n",
                                  b"1 2 3\n4 5 6 7\n", b"1,2,3\n4,5 0,6\n", b"1,2,3\n4,5\t0,6\n"])
def test_numeric_blocks_refuse_what_numeric_block_refuses(tmp_path, text):
    """(the last two: a blank inside a comma-separated field is not dropped: "5 0" is not 50)"""
    p = tmp_path / "x.txt"
    p.write_bytes(text)
    assert tc.numeric_block(p) is None
    with pytest.raises(tc.NotPlain):
        list(tc.numeric_blocks(p, block_bytes=8))
    with pytest.raises(tc.NotPlain):
        list(tc.numeric_blocks(p))


def _per_line(text: bytes, sep):
    """The mapped whole read's numbers of a text (mapped._Table + text_common.parse_numeric's per-line
    path: blank lines dropped, fields split at the delimiter and stripped, float() of each)."""
    rows = [(k + 1, ln) for k, ln in enumerate(text.decode().splitlines()) if ln.strip()]
    d = tc.DELIMITERS[sep]
    n = len(tc.split_fields(rows[0][1], d))
    data, _lines, dropped, _f = tc.parse_numeric("x", rows, d, list(range(n)), [str(j) for j in range(n)])
    assert not dropped
    return data


@pytest.mark.parametrize("sep", [";", "|", "\t", ",", " "])
@pytest.mark.parametrize("block", [1, 5, 1 << 20])
def test_numeric_blocks_with_a_separator(tmp_path, sep, block):
    """The mapping's delimiters: the numbers of the per-line whole read, with blanks around the fields,
    a blank (or whitespace-only) line inside, CRLF, a last line without its end."""
    rows = [[1.5, -2e-3, 7.0], [0.25, 3.0, -0.0], [1e10, 4.125, 9.0], [2.0, 1.0, 0.5]]
    fmt = [" %r%s%r %s %r", "%r%s%r%s%r  ", "%r %s %r%s%r", "%r%s%r%s%r"]
    lines = [(f % (a, sep, b, sep, c)).encode() for f, (a, b, c) in zip(fmt, rows)]
    if sep == "\t":
        lines = [ln.lstrip() for ln in lines]                  # a leading tab would be an empty first field
    text = lines[0] + b"\r\n" + lines[1] + b"\n   \n" + lines[2] + b"\n\n" + lines[3]
    p = tmp_path / "x.txt"
    p.write_bytes(text)
    got = np.concatenate(list(tc.numeric_blocks(p, block_bytes=block, comma=sep)))
    want = _per_line(text, sep)
    assert got.shape == (4, 3) and got.tobytes() == want.tobytes() == np.array(rows).tobytes()


@pytest.mark.parametrize("block", [1, 3, 1 << 20])
def test_numeric_blocks_tab_keeps_a_leading_empty_field(tmp_path, block):
    """Tab-separated: a line starting with a tab has an empty first field (the whole read's NaN, or a
    bad line): not plain, never the numbers shifted one column left."""
    p = tmp_path / "x.tsv"
    p.write_bytes(b"\t1\t2\n\t3\t4\n")
    with pytest.raises(tc.NotPlain):
        list(tc.numeric_blocks(p, block_bytes=block, comma="\t"))


# ---------------------------------------------------------------------------------------- KF-GINS
def test_kfgins_streamed_is_the_whole_read(kf_dir, small_blocks):
    src, log = _compare(kf_dir)
    assert log.imu.dtheta is not None and log.truth is not None and len(log.truth.t) > 3000


def test_kfgins_large_blocks(kf_dir):
    _compare(kf_dir, (1 << 16,))


def _variant(kf_dir, dst, edit=None, files=None):
    dst.mkdir()
    for f in kf_dir.iterdir():
        data = f.read_bytes()
        if edit is not None and (files is None or f.name in files):
            data = edit(f.name, data)
        (dst / f.name).write_bytes(data)
    return dst


@pytest.mark.parametrize("how", ["tabs-runs-crlf", "comma", "8-columns", "week-0-nav", "nav-later", "no-nav",
                                 "yaml-window"])
def test_kfgins_variants_stream(kf_dir, tmp_path, small_blocks, how):
    if how == "tabs-runs-crlf":
        d = _variant(kf_dir, tmp_path / how, lambda n, b: b.replace(b" ", b" \t  ").replace(b"\n", b" \r\n"))
    elif how == "comma":
        d = _variant(kf_dir, tmp_path / how, lambda n, b: b.replace(b" ", b","), files=("IMU-A15.txt",))
    elif how == "8-columns":
        d = _variant(kf_dir, tmp_path / how, lambda n, b: b.replace(b"\n", b" 0.5\n"), files=("IMU-A15.txt",))
    elif how == "week-0-nav":
        d = _variant(kf_dir, tmp_path / how, lambda n, b: b"\n".join(b"0" + ln[4:] if ln else ln
                                                                     for ln in b.split(b"\n")), files=("truth.nav",))
    elif how == "nav-later":          # the truth from 3.37 s on: shifted onto the IMU's clock
        d = _variant(kf_dir, tmp_path / how, lambda n, b: b"\n".join(b.split(b"\n")[337:]), files=("truth.nav",))
    elif how == "no-nav":
        d = _variant(kf_dir, tmp_path / how)
        (d / "truth.nav").unlink()
    else:
        d = _variant(kf_dir, tmp_path / how)
        (d / "run.yaml").write_text(f'imupath: "IMU-A15.txt"\ngnsspath: "GNSS-RTK.txt"\nstarttime: {SOW0 + 5.0}\n'
                                    f"endtime: {SOW0 + 31.0}\nantlever: [0.1, 0.2, -0.3]\n"
                                    "initposstd: [2, 2, 3]\nimunoise:\n  arw: [0.1, 0.1, 0.1]\n")
    src, log = _compare(d, (1000,))
    if how == "8-columns":
        assert any("8th column" in w for w in log.meta["warnings"])
    if how == "yaml-window":
        assert any("cut to starttime/endtime" in c for c in log.meta["conversions"])
        assert log.meta["lever_arm"] == [0.1, 0.2, -0.3] and "tuning" in log.meta
    if how == "week-0-nav":
        assert log.truth is not None
    if how == "nav-later":
        assert log.truth.t[0] == pytest.approx(3.37, abs=1e-6)


def _edit_line(name, k, new):
    def edit(n, b):
        lines = b.split(b"\n")
        lines[k] = new(lines[k])
        return b"\n".join(lines)
    return edit


@pytest.mark.parametrize("how", ["comment", "duplicate-stamp", "backwards", "word", "nan", "ragged", "big-increment",
                                 "bad-sow", "nav-duplicate", "nav-lat", "nav-week-mix"])
def test_kfgins_odd_files_fall_back(kf_dir, tmp_path, small_blocks, how):
    imu, nav = "IMU-A15.txt", "truth.nav"
    k = 2500                      # in a later block than the first
    edits = {
        "comment": (imu, lambda ln: b"# a comment\n" + ln),
        "duplicate-stamp": (imu, lambda ln: ln + b"\n" + ln),
        "backwards": (imu, lambda ln: b" ".join([repr(float(ln.split()[0]) - 1.0).encode()] + ln.split()[1:])),
        "word": (imu, lambda ln: ln.replace(b" ", b" x", 1)),
        "nan": (imu, lambda ln: b" ".join(ln.split()[:3] + [b"nan"] + ln.split()[4:])),
        "ragged": (imu, lambda ln: b" ".join(ln.split()[:5])),
        "big-increment": (imu, lambda ln: b" ".join(ln.split()[:2] + [b"11.0"] + ln.split()[3:])),
        "bad-sow": (imu, lambda ln: b" ".join([b"704800.0"] + ln.split()[1:])),
        "nav-duplicate": (nav, lambda ln: ln + b"\n" + ln),
        "nav-lat": (nav, lambda ln: b" ".join(ln.split()[:2] + [b"95.0"] + ln.split()[3:])),
        "nav-week-mix": (nav, lambda ln: b" ".join([b"0"] + ln.split()[1:])),
    }
    f, fn = edits[how]
    d = _variant(kf_dir, tmp_path / how, _edit_line(f, k, fn), files=(f,))
    out = _falls_back(d)
    if how in ("word", "ragged", "bad-sow", "nav-lat", "nav-week-mix", "backwards"):
        assert isinstance(out, str) and f in out and "line" in out, out      # one line naming file and line
    if how == "big-increment":                    # one such line: repaired by the whole read, with its warning
        assert any("beyond 10 rad or 10 m/s" in w and f"line {k + 1}," in w for w in out), out
    if how == "duplicate-stamp":
        assert any("duplicate" in w for w in out)


def test_kfgins_bin_imu_falls_back(gen_log, tmp_path):
    d = write_kfgins(tmp_path / "bin", gen_log)
    imu = d / "IMU-A15.txt"
    rows = np.loadtxt(imu)
    imu.unlink()
    (d / "imu.bin").write_bytes(rows.astype("<f8").tobytes())
    _falls_back(d)


def test_kfgins_validation_error_and_accept_are_the_whole_reads(gen_log, tmp_path, small_blocks):
    """A load-time check's error raised by the streamed read (the accelerometer in g) is the whole read's
    one line; with --accept it is the whole read's warning and the log streams."""
    imu = gen_log.imu
    d = write_kfgins(tmp_path / "g", gen_log.with_(imu=dataclasses.replace(imu, dv=imu.dv / 9.80665)))
    with pytest.raises(LogError) as e:
        open_source(d, {}, lambda w: None)
    assert e.value.finding.code == "accel-units" and str(e.value) == _whole_error(d)
    src, log = _compare(d, (1000,), accept=("accel-units",))
    assert any("accepted with --accept accel-units" in w for w in src._warnings)


# ---------------------------------------------------------------------------------------- CSV
def test_csv_fixture_streams(small_blocks):
    src, log = _compare(ROOT / "fixtures" / "figure8_consumer_csv", (500, 1 << 16))


def test_csv_streamed_is_the_whole_read(csv_dir, small_blocks):
    src, log = _compare(csv_dir)
    assert log.mag is not None and log.truth.bias_accel is not None


def test_csv_with_increments(gen_log, tmp_path, small_blocks):
    imu = gen_log.imu
    dth, dv = imu.increments()
    p = tmp_path / "incr"
    write_log(gen_log.with_(imu=dataclasses.replace(imu, dtheta=dth, dv=dv)), p, force=True)
    src, log = _compare(p, (1000,))
    assert log.imu.dtheta is not None


def test_csv_bad_rows_are_dropped_as_the_whole_read_drops_them(gen_log, tmp_path, small_blocks):
    """NaN IMU rows, a duplicate stamp and a NaN truth row: dropped block by block by the Checker as
    check_log drops them over the whole log (the kept rows go to a second file)."""
    imu = gen_log.imu
    g = imu.gyro.copy()
    g[[10, 2000, 2001]] = np.nan
    idx = np.insert(np.arange(len(imu.t)), 3000, 3000)
    q = gen_log.truth.quat.copy()
    q[2500] = np.nan
    p = tmp_path / "nan"
    inc = {k: getattr(imu, k)[idx] for k in ("dtheta", "dv") if getattr(imu, k) is not None}
    write_log(gen_log.with_(imu=dataclasses.replace(imu, t=imu.t[idx], gyro=g[idx], accel=imu.accel[idx], **inc),
                            truth=dataclasses.replace(gen_log.truth, quat=q)), p, force=True)
    src, log = _compare(p, (1000,))
    assert len(log.imu.t) == len(imu.t) - 3


def test_csv_truth_normalised_as_the_whole_read_normalises_it(gen_log, tmp_path, small_blocks):
    """Truth quaternions 1 % off norm: the Checker returns every row, normalised (the same count, other
    bits): the kept rows go to a second file, as check_log's."""
    p = tmp_path / "qnorm"
    write_log(gen_log.with_(truth=dataclasses.replace(gen_log.truth, quat=gen_log.truth.quat * 1.01)), p, force=True)
    src, log = _compare(p, (1000,))
    assert np.allclose(np.linalg.norm(log.truth.quat, axis=1), 1.0)


@pytest.mark.parametrize("how", ["unsorted", "empty-field", "word", "ragged", "bad-header", "no-rows"])
def test_csv_odd_files_fall_back(csv_dir, tmp_path, small_blocks, how):
    d = tmp_path / how
    d.mkdir()
    for f in csv_dir.iterdir():
        (d / f.name).write_bytes(f.read_bytes())
    p = d / "imu.csv"
    lines = p.read_bytes().split(b"\n")
    k = 2500
    if how == "unsorted":
        lines[k], lines[k + 1] = lines[k + 1], lines[k]
    elif how == "empty-field":
        f = lines[k].split(b",")
        lines[k] = b",".join(f[:2] + [b""] + f[3:])
    elif how == "word":
        lines[k] = lines[k].replace(b",", b",abc", 1)
    elif how == "ragged":
        lines[k] = lines[k].rsplit(b",", 1)[0]
    elif how == "bad-header":
        lines[0] = lines[0].replace(b"gyro_x", b"gyro_q")
    else:
        lines = lines[:1]
    p.write_bytes(b"\n".join(lines))
    out = _falls_back(d)
    if how in ("word", "ragged", "bad-header"):
        assert isinstance(out, str) and "imu.csv" in out and "line" in out, out


# ---------------------------------------------------------------------------------------- replay
@pytest.mark.parametrize("fmt", ["kfgins", "csv"])
def test_replay_streamed_is_the_whole_reads(kf_dir, csv_dir, tmp_path, monkeypatch, fmt):
    """The replay of a streamed text log (several chunks, the initial state from the first seconds)
    writes the summary, export and recording of the whole read."""
    monkeypatch.setattr(chunks_mod, "CHUNK_ROWS", 1000)
    monkeypatch.setattr(source_mod, "HEAD_S", 15.0)
    monkeypatch.setattr(tc, "BLOCK_BYTES", 50_000)
    path = kf_dir if fmt == "kfgins" else csv_dir
    kw = {"names": ["ins", "ekf-closed", "ogg"] if fmt == "csv" else ["ekf-closed", "ins"]}
    opened = []
    real = source_text.TextSource.open.__func__

    def spy(cls, *a, **k):
        opened.append(1)
        return real(cls, *a, **k)

    monkeypatch.setattr(source_text.TextSource, "open", classmethod(spy))
    a = _replay(path, tmp_path / "a", False, monkeypatch, **kw)
    assert opened                 # the streamed source was used
    b = _replay(path, tmp_path / "b", True, monkeypatch, **kw)
    assert_same_replay(a, b)
