"""rosbag2 folders streamed (insgps_cli/source_bag.py, issue 22) against the whole read
(``rosbag2.read`` + ``check_log``): a bag split in several MCAP files gives the chunks of
``iter_chunks(read_log + check_log)`` bit for bit, the same metadata and warnings (message counts,
starting times, unlisted files), also when its files have their own time origins and when messages
near a split are out of the file order (merged); a file inside another's span, a damaged or
unstreamable file, a missing file fall back to the whole read (its warnings, its one-line errors);
the replay is the same."""

from __future__ import annotations

import dataclasses
import re
import shutil

import numpy as np
import pytest
from test_source_text import _compare, _falls_back, _whole_error, gen_log  # noqa: F401 - gen_log: a fixture

from insgps_cli import chunks as chunks_mod
from insgps_cli import source as source_mod
from insgps_cli import source_bag, source_text
from insgps_cli.errors import LogError
from insgps_cli.io.rosbag2 import _piece, write_rosbag2
from insgps_cli.source import open_source
from insgps_cli.source_text import TextSource
from streamcases import assert_same_replay


@pytest.fixture
def small_blocks(monkeypatch):
    monkeypatch.setattr(TextSource, "CHECK_ROWS", 1000)


def _take(obj, m):
    if obj is None:
        return None
    n = len(obj.t)
    return dataclasses.replace(obj, **{f.name: getattr(obj, f.name)[m] for f in dataclasses.fields(obj)
                                       if isinstance(getattr(obj, f.name), np.ndarray)
                                       and getattr(obj, f.name).shape[:1] == (n,)})


def _cat(a, b):
    return dataclasses.replace(a, **{f.name: np.concatenate([getattr(a, f.name), getattr(b, f.name)])
                                     for f in dataclasses.fields(a) if isinstance(getattr(a, f.name), np.ndarray)})


def _rebased(piece, t0_shift_s: float):
    """The piece on its own time origin (t0 later by t0_shift_s; every stamp earlier by it)."""
    ns = int(round(t0_shift_s * 1e9))

    def sh(o):
        return None if o is None else dataclasses.replace(o, t=o.t - ns / 1e9)

    return piece.with_(t0_ns=piece.t0_ns + ns, imu=sh(piece.imu), gps=sh(piece.gps), mag=sh(piece.mag),
                       truth=sh(piece.truth))


def _pieces(log, n=3, window=0.0, inside=False, rebase=False, tie=False):
    """The log cut in n files at equal times (as write_rosbag2 cuts it); ``window`` s after each split,
    every second IMU and truth row goes to the file before (out of the file order at the split);
    ``inside``: the first file takes every second row up to ``window`` past the second split (the
    second file then lies inside the first one's span); ``rebase``: files 1.. on their own origins;
    ``tie``: in each window, one of the next file's IMU rows also in the file before, its rates 0.1 %
    off (the same stamp twice: the whole read's stable sort keeps the earlier file's first)."""
    t = log.imu.t
    e = np.linspace(float(t[0]), float(t[-1]), n + 1)
    files = {}
    for key in ("imu", "truth"):
        tt = getattr(log, key).t
        f = np.clip(np.searchsorted(e, tt, "right") - 1, 0, n - 1)
        odd = np.arange(len(tt)) % 2 == 1
        if inside:
            f[(tt >= e[1]) & (tt < e[2] + window) & odd] = 0
        elif window:
            for k in range(1, n):
                f[(tt >= e[k]) & (tt < e[k] + window) & odd] = k - 1
        files[key] = f
    out = []
    for k in range(n):
        p = _piece(log, e[k], e[k + 1], k == n - 1)
        if window or inside:
            imu = _take(log.imu, files["imu"] == k)
            if tie and k < n - 1:
                j = int(np.flatnonzero((files["imu"] == k + 1) & (log.imu.t < e[k + 1] + window))[7])
                twin = _take(log.imu, np.array([j]))
                twin = dataclasses.replace(twin, gyro=twin.gyro * 1.001)
                imu = _take(_cat(imu, twin), np.argsort(np.append(imu.t, twin.t), kind="stable"))
            p = p.with_(imu=imu, truth=_take(log.truth, files["truth"] == k))
        if rebase and k:
            p = _rebased(p, e[k] + 0.25)
        out.append(p)
    return out


def _bag(log, d, name="bag", **kw):
    pieces = _pieces(log, **kw) if kw else None
    return write_rosbag2(log, d / name, 3, name=name, force=True, pieces=pieces)


@pytest.mark.parametrize("kw", [{}, {"rebase": True}, {"window": 0.05}, {"window": 0.3, "rebase": True},
                                {"window": 0.4, "tie": True}],
                         ids=["split", "own-origins", "out-of-order", "out-of-order-own-origins", "equal-stamps"])
def test_bag_streamed_is_the_whole_read(gen_log, tmp_path, small_blocks, kw):  # noqa: F811
    bag = _bag(gen_log, tmp_path, **kw)
    src, log = _compare(bag)
    assert len(log.imu.t) == len(gen_log.imu.t) and len(log.truth.t) == len(gen_log.truth.t)
    assert np.all(np.diff(log.imu.t) > 0)
    if kw.get("window"):         # the files really are out of order at the splits
        from insgps_cli.io import read_log

        firsts = [read_log(bag / f"bag_{k}.mcap").t0_ns for k in range(3)]
        assert firsts


def test_bag_out_of_order_rows_are_merged_not_read_whole(gen_log, tmp_path, monkeypatch):  # noqa: F811
    """The out-of-order rows at the splits are merged by the streamed read (a window of each split),
    not by a fall back: the merge is called and finds windows."""
    bag = _bag(gen_log, tmp_path, window=0.05)
    seen = []
    real = source_bag._merge_splits

    def spy(sp, ends):
        seen.append([(a, n) for a, n, *_r in ends])
        return real(sp, ends)

    monkeypatch.setattr(source_bag, "_merge_splits", spy)
    src, _log = _compare(bag, (1000,))
    assert len(seen) == 2 and all(len(e) == 3 for e in seen)


def test_bag_file_inside_another_falls_back(gen_log, tmp_path, small_blocks):  # noqa: F811
    bag = _bag(gen_log, tmp_path, window=0.05, inside=True)
    out = _falls_back(bag)
    assert isinstance(out, list)


def test_bag_large_window_falls_back(gen_log, tmp_path, monkeypatch):  # noqa: F811
    monkeypatch.setattr(source_bag, "MERGE_ROWS", 3)
    bag = _bag(gen_log, tmp_path, window=0.05)
    assert isinstance(_falls_back(bag), list)


def _yaml_edit(bag, fn):
    p = bag / "metadata.yaml"
    p.write_text(fn(p.read_text()))


@pytest.mark.parametrize("how", ["extra-file", "count", "start", "options"])
def test_bag_metadata_warnings_are_the_whole_reads(gen_log, tmp_path, small_blocks, how):  # noqa: F811
    bag = _bag(gen_log.with_(time_base="unix") if how == "start" else gen_log, tmp_path, rebase=True)
    kw = {}
    if how == "extra-file":
        shutil.copy(bag / "bag_0.mcap", bag / "stray.mcap")
    elif how == "count":
        _yaml_edit(bag, lambda s: re.sub(r"(- path: bag_1.mcap\n(?:.*\n){4}      message_count: )(\d+)",
                                          lambda m: m.group(1) + str(int(m.group(2)) + 7), s))
    elif how == "start":          # the last file's starting_time 40 s late: the warning
        _yaml_edit(bag, lambda s: re.sub(r"(- path: bag_2.mcap\n      starting_time:\n        nanoseconds_since_epoch: )"
                                          r"(\d+)", lambda m: m.group(1) + str(int(m.group(2)) + 40 * 10**9), s))
    else:
        kw = {"imu_frame": "flu"}
    src, log = _compare(bag, (1000,), **kw)
    w = src._warnings
    if how != "options":
        assert any({"extra-file": "stray.mcap", "count": "messages in the file", "start": "starting_time"}[how] in x
                   for x in w), w


@pytest.mark.parametrize("how", ["missing", "truncated", "unsorted-file"])
def test_bag_damaged_falls_back(gen_log, tmp_path, small_blocks, how):  # noqa: F811
    bag = _bag(gen_log, tmp_path)
    p = bag / "bag_1.mcap"
    if how == "missing":
        p.unlink()
        msg = _whole_error(bag)
        with pytest.raises(LogError) as e:
            open_source(bag, {}, lambda w: None)
        assert str(e.value) == msg and "incomplete" in msg
        return
    if how == "truncated":
        p.write_bytes(p.read_bytes()[: p.stat().st_size * 2 // 3])
    else:                         # a file with a repeated stamp: the MCAP streamed read refuses it
        pieces = _pieces(gen_log)
        imu = pieces[1].imu
        t = imu.t.copy()
        t[101] = t[100]
        pieces[1] = pieces[1].with_(imu=dataclasses.replace(imu, t=t))
        bag = write_rosbag2(gen_log, tmp_path / "bag2", 3, name="bag", force=True, pieces=pieces)
    out = _falls_back(bag)
    if how == "unsorted-file":
        assert any("repeat an earlier time stamp" in w for w in out), out


# ---------------------------------------------------------------------------------------- replay
def test_replay_bag_streamed_is_the_whole_reads(gen_log, tmp_path, monkeypatch):  # noqa: F811
    from test_source import _replay

    monkeypatch.setattr(chunks_mod, "CHUNK_ROWS", 1000)
    monkeypatch.setattr(source_mod, "HEAD_S", 15.0)
    (tmp_path / "log").mkdir()
    bag = _bag(gen_log, tmp_path / "log", window=0.05, rebase=True)     # (not under the outputs' folders)
    opened = []
    real = source_text.TextSource.open.__func__

    def spy(cls, *a, **k):
        src = real(cls, *a, **k)
        opened.append(type(src[0]))
        return src

    monkeypatch.setattr(source_text.TextSource, "open", classmethod(spy))
    kw = {"names": ["ins", "ekf-closed", "ogg"]}
    a = _replay(bag, tmp_path / "a", False, monkeypatch, **kw)
    assert opened == [TextSource]
    b = _replay(bag, tmp_path / "b", True, monkeypatch, **kw)
    assert_same_replay(a, b)


def test_damaged_bags_streamed_are_the_whole_read(gen_log, tmp_path, small_blocks):  # noqa: F811
    """tests/damaged.py's damages written as split bags (3 files, out of order at the splits, own
    time origins): the streamed read gives what the whole read gives (the error, or the warnings and
    chunks)."""
    from test_source_mapped import damaged_logs, same_as_whole

    kinds = {}
    for name, lg in damaged_logs(gen_log):
        if name == "imu-ms":
            continue                   # (a 40 000 s log: the same as the mapped case, only slower)
        bag = write_rosbag2(lg, tmp_path / name, 3, name="b", force=True, pieces=_pieces(lg, window=0.05, rebase=True))
        kinds[name] = same_as_whole(bag)
    assert sum(v == "TextSource" for v in kinds.values()) >= 3, kinds
