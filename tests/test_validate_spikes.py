"""The isolated-spike check (insgps_cli/spikes.py, check id ``imu-spikes``): corrupted one-sample values
found at their rows in the whole-log validation and in the streamed validate.Checker at any block
size (a spike on a block boundary, the first and last sample, two spikes with one good sample between
them, a spike on one axis of one signal), repaired to the mean of their neighbours (checked against
the generator's uncorrupted value and against the neighbours' mean computed here), kept as read with
``--accept imu-spikes``; no finding on clean generated logs, on a car's vibration with pothole shocks
of 3-8 samples, turns, a quantised signal at rest, steps, near-Nyquist vibration; the streamed text
and MCAP sources give the repaired numbers of the whole read; and a replay of a KF-GINS log with a
corrupted increment gives the clean log's result."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_validate_stream import _gen, feed, same

import damaged as D
from insgps_cli import spikes as S
from insgps_cli import validate as V
from insgps_cli.log import Log


@pytest.fixture(scope="module")
def fig8():
    return _gen()                               # figure8, consumer, 60 s at 50 Hz, increments


@pytest.fixture(scope="module")
def car200():
    """A 200 Hz car-like log (figure8, consumer) with vibration and shocks."""
    return D.vibrate(_gen(rate=200.0, duration=60.0), seed=4)


def _hits(rep):
    return [f for f in rep.findings if f.code == "imu-spikes"]


def _repairs(log, block=None):
    """(rows, names, axes, values) of the Checker's repairs fed in ``block`` rows (whole: one block)."""
    rep, ki, kt, ck = feed(log, block or len(log.imu.t))
    return rep, ck.imu_repairs()


SPIKES = [(333, 1, 40.0),        # on a 333-row block boundary (the first row of the second block), accel y
          (665, 0, -25.0),       # the last row of the second 333-row block
          (1200, 2, 30.0), (1202, 2, -30.0),     # two spikes with one good sample between them
          (0, 0, 50.0),          # the first sample
          (2999, 1, 60.0)]       # the last sample (60 s at 50 Hz: rows 0..3000)


def _spiky(log):
    n = len(log.imu.t)
    sp = [(r if r != 2999 else n - 1, a, v) for r, a, v in SPIKES]
    lg = D.dmg_spikes(log, sp, "accel")
    return D.dmg_spikes(lg, [(1500, 2, 8.0)], "gyro"), sp   # one gyro axis


@pytest.mark.parametrize("block", [7, 333, 334, 65536])
def test_spikes_found_at_their_rows_in_both_paths(fig8, block):
    lg, sp = _spiky(fig8)
    rep = same(lg, block)                   # streamed == whole: findings, facts, kept (repaired) rows
    f = _hits(rep)
    assert len(f) == 1 and f[0].level == "warning"
    rows, names, axes, vals = feed(lg, block)[3].imu_repairs()
    want = sorted({(r, a) for r, a, _ in sp} | {(1500, 2)})
    # every spike in the rate AND in its increment (dv / dtheta), nothing else
    got = sorted(set(zip(rows.tolist(), axes.tolist())))
    assert got == want
    assert sorted(set(names)) == ["accel", "dtheta", "dv", "gyro"]
    assert {(r, a) for r, n, a in zip(rows, names, axes) if n == "gyro"} == {(1500, 2)}
    assert rep.facts["imu_spikes"] == {"rows": len(want), "values": 2 * len(want), "repaired": True}
    # the message: file/stream, the first row (as read, 1-based), its time, the value and the neighbours
    m = f[0].message
    assert f"{len(want)} isolated spikes of one or two samples" in m and "first: row 1," in m and "t = 0.000 s" in m
    assert f[0].record == "IMU row 1" and "--accept imu-spikes" in m and "\n" not in m


def test_repaired_values(fig8):
    """The repaired value is the mean of the as-read neighbours (computed here) and within the noise
    of the generator's uncorrupted value; rows, axes and signals not flagged are untouched."""
    lg, sp = _spiky(fig8)
    rep = V.validate(lg, "x")
    a0, a1 = np.asarray(fig8.imu.accel), np.asarray(rep.log.imu.accel)
    dv0, dv1 = np.asarray(fig8.imu.dv), np.asarray(rep.log.imu.dv)
    raw = np.asarray(lg.imu.accel)
    n = len(a0)
    changed = np.argwhere(a1 != raw)
    assert sorted(map(tuple, changed.tolist())) == sorted((r, a) for r, a, _ in sp)
    noise = float(np.std(np.diff(a0[:, 0])))            # the sample-to-sample spread of the clean signal
    for r, a, _ in sp:
        want = raw[r + 1, a] if r == 0 else raw[r - 1, a] if r == n - 1 else 0.5 * (raw[r - 1, a] + raw[r + 1, a])
        assert a1[r, a] == want
        assert abs(a1[r, a] - a0[r, a]) < 4 * noise      # the generator's value, to the noise
        assert abs(dv1[r, a] - dv0[r, a]) < 4 * noise * 0.02
    g0, g1 = np.asarray(fig8.imu.gyro), np.asarray(rep.log.imu.gyro)
    assert abs(g1[1500, 2] - g0[1500, 2]) < 4 * float(np.std(np.diff(g0[:, 2])))
    assert np.array_equal(np.delete(g1, 1500, axis=0), np.delete(g0, 1500, axis=0))


def test_accept_keeps_them_as_read(fig8):
    lg, sp = _spiky(fig8)
    for rep in (V.validate(lg, "x", accept=("imu-spikes",)), V._validate_whole(lg, "x", ("imu-spikes",))):
        f = _hits(rep)
        assert len(f) == 1 and "kept as read (--accept imu-spikes)" in f[0].message
        assert np.array_equal(rep.log.imu.accel, lg.imu.accel) and np.array_equal(rep.log.imu.dv, lg.imu.dv)
        assert rep.facts["imu_spikes"]["repaired"] is False
    rep, ki, kt, ck = feed(lg, 333, accept=("imu-spikes",))
    assert len(ck.imu_repairs()[0]) == 0


def test_unsorted_log_whole_path_finds_the_same(fig8):
    """An unsorted log goes to the whole-log checks (which sort): the same spikes, named by the row as read."""
    lg, _ = _spiky(fig8)
    sorted_rep = V.validate(lg, "x")
    i = lg.imu
    order = np.arange(len(i.t))
    order[[10, 11]] = [11, 10]                           # two rows swapped: time goes backwards once
    un = lg.with_(imu=V._take(i, order))
    rep = V.validate(un, "x")
    assert "imu-unsorted" in rep.codes()
    np.testing.assert_array_equal(rep.log.imu.accel, sorted_rep.log.imu.accel)
    np.testing.assert_array_equal(rep.log.imu.dv, sorted_rep.log.imu.dv)
    assert [f.message for f in _hits(rep)] == [f.message for f in _hits(sorted_rep)]


def test_rows_in_the_message_are_the_rows_as_read(fig8):
    """NaN rows dropped before a spike: the message names the row as read, not the kept index."""
    lg = D.dmg_spikes(fig8, [(900, 1, 40.0)], "accel")
    g = np.array(lg.imu.gyro)
    g[[5, 6, 7]] = np.nan
    lg = D.imu_with(lg, gyro=g)
    for rep in (V.validate(lg, "x"), V._validate_whole(lg, "x"), feed(lg, 333)[0], feed(lg, 7)[0]):
        (f,) = _hits(rep)
        assert "first: row 901," in f.message and f.record == "IMU row 901"
        assert f"t = {lg.imu.t[900]:.3f} s" in f.message


def _only(log, field, spikes_):
    return V.validate(D.dmg_spikes(log, spikes_, field), "x")


@pytest.mark.parametrize("block", [7, 65536])
def test_no_finding_on_clean_vibration_shocks_and_turns(fig8, car200, block):
    for lg in (fig8, car200, D.vibrate(fig8, seed=7, engine=3.0, road=1.5, shock_every=0.5, shock_g=(2.0, 6.0),
                                       quantum=(0.0024, 0.0011))):
        rep = same(lg, block)
        assert not _hits(rep), _hits(rep)[0].message


def _level(n=3000, rate=100.0, seed=0, sd_a=0.02, sd_g=0.002):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    a = np.array([0.0, 0.0, -9.8]) + rng.normal(0, sd_a, (n, 3))
    g = rng.normal(0, sd_g, (n, 3))
    return t, a, g


def _scan_rates(t, a, g):
    return S.scan({"accel": a, "gyro": g}, t)


def test_shapes_that_are_not_isolated_spikes():
    """Each guard of the detector has a case it alone rejects (mutations of it are caught here)."""
    t, a, g = _level()
    # a shock lasting 3 samples of 6 g (the neighbours off themselves): not isolated
    x = a.copy()
    x[1000:1003, 2] += [-30.0, -60.0, -30.0]
    assert _scan_rates(t, x, g).n_rows == 0
    # a step (the vehicle hits something and stays): far from one neighbour only
    x = a.copy()
    x[1500:, 0] += 40.0
    assert _scan_rates(t, x, g).n_rows == 0
    # near-Nyquist vibration: every sample far from both neighbours, which agree; the local spread says so
    x = a.copy()
    x[:, 1] += 15.0 * (-1.0) ** np.arange(len(t))
    assert _scan_rates(t, x, g).n_rows == 0
    # a quantised signal at rest (most second differences 0): one count off is below the floor
    q = np.round(a / 0.5) * 0.5
    q[700, 0] += 0.5 * 19                            # 9.5 m/s^2: just under the 10 m/s^2 floor
    assert _scan_rates(t, q, np.round(g / 0.01) * 0.01).n_rows == 0
    # ... one above it is found (quiet data: the floor decides)
    q[700, 0] += 1.0
    assert _scan_rates(t, q, np.round(g / 0.01) * 0.01).n_rows == 1
    # a burst of vibration around the sample, both sides rough beyond the first step on one side (the
    # rtklibexplorer drive's gyro y at t = 281.96 s, rad/s): not isolated
    y = g.copy()
    y[2000:2009, 1] = [0.43, 0.752, -0.654, -0.521, 0.919, -0.819, 0.343, 0.519, 0.519]
    assert _scan_rates(t, a, y).n_rows == 0
    # two corrupted samples in a row below the pair floor (a real 2-sample shock looks the same): left
    x = a.copy()
    x[2500:2502, 0] += [40.0, -40.0]
    assert _scan_rates(t, x, g).n_rows == 0


def test_found_against_the_local_spread_not_only_the_floor():
    """A 15 m/s^2 spike with calm neighbours (w samples each side, sd 0.01 m/s^2) inside a rough
    signal (a near-Nyquist vibration of +-3 m/s^2 beyond them: second differences of 12 m/s^2, 3 at the
    calm stretch's edges; none of its samples a spike, all below the floor): the window's second
    differences are offsets 2..32 on each side (62), 2(w - 2) of them calm. w = 17: 30 calm, the
    median is an edge's 3 m/s^2, the spike is within 8 x the local spread (17.8): not found; w = 18:
    32 calm, found. Same floor, same neighbours:
    the local robust spread and its window's definition decide."""
    rng = np.random.default_rng(3)
    for width, found in ((5, 0), (17, 0), (18, 1), (100, 1)):
        t, a, g = _level(sd_a=0.01)
        a[:, 1] = 3.0 * (-1.0) ** np.arange(len(t))
        a[1200 - width:1201 + width, 1] = rng.normal(0, 0.01, 2 * width + 1)
        a[1200, 1] += 15.0
        h = _scan_rates(t, a, g)
        assert h.n_rows == found, width
        if found:
            assert h.first[0] == (1200, S.FIELDS.index("accel"), 1)


def test_increment_floor_uses_the_step():
    """An increment's floor is the rate floor x its step: 0.1 m/s in a 5 ms step (20 m/s^2) is found,
    0.04 m/s (8 m/s^2) is not, whatever the unit-free tests say."""
    t, a, g = _level(rate=200.0, sd_a=0.005)
    dv = a * 0.005
    for amount, found in ((0.1, 1), (0.04, 0)):
        x = dv.copy()
        x[800, 0] += amount
        assert S.scan({"dv": x}, t).n_rows == found


def test_stage_equals_scan_at_any_block_size():
    rng = np.random.default_rng(9)
    t, a, g = _level(n=700, sd_a=0.05)
    rows = [0, 1, 2, 34, 35, 99, 101, 350, 697, 699]
    for r in rows:
        a[r, r % 3] += rng.choice([-1, 1]) * rng.uniform(20, 80)
    ref = S.scan({"accel": a, "gyro": g}, t, np.arange(len(t)))
    assert sorted(set(ref.repairs()[0].tolist())) == rows
    want = S.apply({"accel": a, "gyro": g}, 0, *ref.repairs())
    for block in (1, 2, 33, 34, 35, 100, 699, 700, 5000):
        st = S.Stage(["gyro", "accel"])
        out = []
        for i in range(0, len(t), block):
            r = st.feed(t[i:i + block], {"accel": a[i:i + block], "gyro": g[i:i + block]}, np.arange(i, min(i + block, len(t))))
            if r is not None:
                out.append(r)
        r = st.flush()
        if r is not None:
            out.append(r)
        assert np.array_equal(np.concatenate([o[0] for o in out]), t)
        assert np.array_equal(np.concatenate([o[2] for o in out]), np.arange(len(t)))
        for k in ("accel", "gyro"):
            assert np.array_equal(np.concatenate([o[1][k] for o in out]), want[k]), (block, k)
        for x, y in zip(st.hits.table(), ref.table()):      # rows, signals, axes, values, local spreads
            assert np.array_equal(x, y), block
        np.testing.assert_equal(st.hits.first, ref.first)


def test_short_records():
    """Records of 3 samples: the middle one is judged against its two neighbours (an end has one step
    beyond its neighbour: a step looks the same); 2 samples cannot tell which one is off."""
    for n in (0, 1, 2, 3, 4, 5):
        t = np.arange(n) * 0.01
        for k in range(n):
            a = np.full((n, 3), 0.01) + 0.001 * np.arange(n)[:, None]
            a[k, 0] = 100.0
            h = S.scan({"accel": a}, t)
            judged = n >= 4 or (n == 3 and k == 1)
            assert h.n_rows == (1 if judged else 0), (n, k)
            if judged:
                rows, _f, axes, vals = h.repairs()
                nb = [a[i, 0] for i in (k - 1, k + 1) if 0 <= i < n]
                assert rows.tolist() == [k] and axes.tolist() == [0] and vals[0] == pytest.approx(np.mean(nb) if len(nb) == 2 else nb[0])
        # no finding in a clean short record, nor a step
        c = np.full((n, 3), 0.01)
        assert S.scan({"accel": c}, t).n_rows == 0
        if n >= 2:
            c[n // 2:, 0] = 50.0
            assert S.scan({"accel": c}, t).n_rows == 0
    # the 3-sample middle: its neighbours must agree
    assert S.scan({"accel": np.array([[0.0] * 3, [100.0, 0, 0], [60.0, 0, 0]])}, np.arange(3) * 0.01).n_rows == 0


def _pair_case(rate=200.0, n=3000):
    """A level consumer-like record with two corrupted accel / dv samples in a row (a damaged text block
    across two lines), beyond the pair floor."""
    t, a, g = _level(n=n, sd_a=0.05)
    return t, a, g


@pytest.mark.parametrize("where", [1500, 1, 2996])
def test_two_corrupted_samples_in_a_row_are_found_and_repaired(where):
    t, a, g = _pair_case()
    x = a.copy()
    x[where, 2] = 2400.0                       # e.g. "-9.81" -> "2400" and "-9.79" -> "-880"
    x[where + 1, 2] = -880.0
    h = S.scan({"accel": x, "gyro": g}, t)
    rows, fld, axes, vals = h.repairs()
    assert rows.tolist() == [where, where + 1] and axes.tolist() == [2, 2]
    p, q = x[where - 1, 2], x[where + 2, 2]    # the line between the outer neighbours (as read)
    assert vals[0] == pytest.approx(p + (q - p) / 3) and vals[1] == pytest.approx(p + 2 * (q - p) / 3)
    assert np.abs(vals - a[where:where + 2, 2]).max() < 4 * 0.05 * 4
    # in blocks (a pair on a block boundary) == the whole record
    for block in (1, 2, where, where + 1, 700):
        st = S.Stage(["gyro", "accel"])
        for i in range(0, len(t), block):
            st.feed(t[i:i + block], {"accel": x[i:i + block], "gyro": g[i:i + block]}, np.arange(i, min(i + block, len(t))))
        st.flush()
        for u, v in zip(st.hits.table(), h.table()):
            assert np.array_equal(u, v), block


@pytest.mark.parametrize("calm,found", [((16, 16), True), ((16, 15), False)])
def test_pair_against_the_local_spread(calm, found):
    """A pair inside a calm stretch of L + R samples within a Nyquist vibration of +-100 m/s^2 (second
    differences 400): the spread's window holds 62 second differences (the 4 that contain a sample of
    the pair left out); 32 calm ones keep the median low and the pair is found, 31 let the vibration's
    decide and it is not (its excursions 2400 / 1800 below 8x that spread)."""
    t, a, _g = _pair_case()
    x = a.copy()
    L, R = calm
    keep = np.zeros(len(t), bool)
    keep[1500 - L:1502 + R] = True
    x[~keep, 2] += (100.0 * (-1.0) ** np.arange(len(t)))[~keep]
    x[1500:1502, 2] = [2400.0, 1800.0]
    assert S.scan({"accel": x}, t).repairs()[0].tolist() == ([1500, 1501] if found else [])


def test_pairs_that_are_real_or_not_isolated_are_left():
    t, a, g = _pair_case()
    # below the pair floor (a real 2-sample shock: a pothole at 50 Hz, here 40 g): not found
    x = a.copy()
    x[1500:1502, 2] += [-400.0, -380.0]
    assert S.scan({"accel": x}, t).n_rows == 0
    # three in a row beyond the pair floor: not found (a shock of 3 samples, or not isolated)
    x = a.copy()
    x[1500:1503, 2] = [-600.0, -620.0, -580.0]
    assert S.scan({"accel": x}, t).n_rows == 0
    # (values the one-sample test cannot take for one spike beside a good sample)
    x = a.copy()
    x[1500:1502, 2] = [2400.0, 1800.0]
    assert S.scan({"accel": x}, t).repairs()[0].tolist() == [1500, 1501]
    # rough beyond the pair on one side (a plateau right after it): not found
    x[1503:1506, 2] += [1000.0, 1000.0, 1000.0]
    assert S.scan({"accel": x}, t).n_rows == 0
    # the record's first / last two samples: no outer neighbour on one side
    for r in (0, len(t) - 2):
        x = a.copy()
        x[r:r + 2, 2] = [2400.0, 1800.0]
        assert S.scan({"accel": x}, t).n_rows == 0
    # a pair beside a one-sample spike: both found, each its own repair
    x = a.copy()
    x[1500:1502, 2] = [2400.0, -880.0]
    x[1510, 1] += 50.0
    rows, _f, axes, _v = S.scan({"accel": x}, t).repairs()
    assert list(zip(rows.tolist(), axes.tolist())) == [(1500, 2), (1501, 2), (1510, 1)]


# ------------------------------------------------------------------------------- sources and replay
def test_streamed_text_source_gives_the_repaired_numbers(fig8, tmp_path, monkeypatch):
    """A KF-GINS dataset with corrupted increments (one on a text block / Checker block boundary): the
    streamed TextSource holds the whole read's repaired rows bit for bit."""
    from test_source_text import _compare

    from insgps_cli import source_text
    from insgps_cli.io import text_common as tc

    monkeypatch.setattr(tc, "BLOCK_BYTES", 40_000)
    monkeypatch.setattr(source_text.TextSource, "CHECK_ROWS", 1000)
    lg = D.dmg_spikes(fig8, [(1000, 0, 300.0), (999 + 1000, 2, -200.0), (40, 1, 80.0)], "accel")
    d = D.write_kfgins(lg, tmp_path / "kf")
    src, log = _compare(d, (333, 1000))
    w = [x for x in src._warnings if "spike" in x]
    assert len(w) == 1 and "3 isolated spikes of one or two samples" in w[0] and "first: row 41," in w[0]
    raw = np.asarray(lg.imu.dv)
    assert log.imu.dv[1000, 0] == 0.5 * (raw[999, 0] + raw[1001, 0])
    src, log2 = _compare(d, (1000,), accept=("imu-spikes",))
    assert log2.imu.dv[1000, 0] == raw[1000, 0]


def test_streamed_mcap_source_gives_the_repaired_numbers(fig8, tmp_path):
    from insgps_cli.io import write_log
    from insgps_cli.pipeline import load_checked_log
    from insgps_cli.source import McapSource, open_source

    lg = D.dmg_spikes(D.imu_with(fig8, dtheta=None, dv=None), [(1000, 1, 90.0), (2500, 0, -70.0)], "accel")
    p = tmp_path / "s.mcap"
    write_log(lg, p, force=True)
    ws, ww = [], []
    src = open_source(p, {}, ws.append)
    try:
        assert isinstance(src, McapSource)
        log = load_checked_log(p, {}, ww.append)
        assert ws == ww and sum("spike" in w for w in ws) == 1
        imu = src.imu_rows(0, len(src.imu_t))
        np.testing.assert_array_equal(imu.accel, log.imu.accel)
        np.testing.assert_array_equal(imu.gyro, log.imu.gyro)
        assert src.imu_rms() == (float(np.sqrt(np.mean(np.sum(log.imu.accel ** 2, axis=1)))),
                                 float(np.sqrt(np.mean(np.sum(log.imu.gyro ** 2, axis=1)))))
    finally:
        src.close()


def test_replay_of_a_corrupted_kfgins_log_is_the_clean_one(tmp_path):
    """A corrupted dv (4.4 m/s for one 20 ms row, the measured case) replayed: the repaired run gives
    the clean log's error figures to the mm; kept as read (--accept imu-spikes) it does not."""
    import json
    import subprocess
    import sys

    lg = _gen(sc="figure8", duration=120.0, rate=50.0, preset="tactical")
    clean = D.write_kfgins(lg, tmp_path / "clean")
    n = len(lg.imu.t)
    bad = D.write_kfgins(D.dmg_spikes(lg, [(n // 2, 0, 4.4 / 0.02)], "accel"), tmp_path / "bad")

    def run(d, *extra):
        out = tmp_path / f"{d.name}{len(extra)}.json"
        r = subprocess.run([sys.executable, "-m", "insgps_cli.cli", "replay", str(d), "-e", "ekf-closed",
                            "--no-recording", "--summary-json", str(out), *extra], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        return json.loads(out.read_text()), r.stderr

    s0, _ = run(clean)
    s1, err1 = run(bad)
    s2, err2 = run(bad, "--accept", "imu-spikes")
    assert "1 isolated spike of one or two samples " in err1 and "kept as read" in err2
    e0, e1, e2 = (s["estimators"][0]["errors"]["position_m"]["3d"] for s in (s0, s1, s2))
    assert abs(e1["max"] - e0["max"]) < 0.01 and abs(e1["rms"] - e0["rms"]) < 0.01
    assert e2["max"] > e0["max"] + 0.5
