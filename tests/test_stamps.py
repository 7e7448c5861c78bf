"""The lazy stamps of a streamed log (insgps_cli.stamps) against numpy on the whole array: every
question the replay asks (len, items, slices, searchsorted, the median step, the gaps, views, same
stamps) gives numpy's answer, bit for bit, through the exact distinct-step counts and through the
radix selection (more distinct steps than counted), on ranges starting and ending inside and on
the blocks of the index."""

from __future__ import annotations

import numpy as np
import pytest

from insgps_cli import stamps as st
from insgps_cli.estimators.gaps import find_gaps
from insgps_cli.source import _Spill


def _write(t, pieces=(1, 1000, 4095, 4096, 4097, 7000)):
    sp = _Spill(1)
    w = st.StampsWriter(sp)
    i = k = 0
    while i < len(t):
        m = pieces[k % len(pieces)]
        w.append(t[i:i + m])
        i += m
        k += 1
    return w.done(), sp


def _logs():
    rng = np.random.default_rng(3)
    n = 30_000
    clean = np.arange(n) * 0.005 + 0.001               # 200 Hz: a few distinct float steps
    jitter = np.cumsum(0.005 + rng.normal(0, 1e-5, n))  # every step distinct
    gappy = clean.copy()
    gappy[9000:] += 2.5                                 # a 2.5 s hole inside a block
    gappy[4096 * 5:] += 0.7                             # a hole on a block boundary
    gappy[-3:] += 10.0                                  # and near the end
    return {"clean": clean, "jitter": jitter, "gappy": gappy}


LOGS = _logs()
RANGES = [(0, None), (0, 2), (1, None), (7, None), (4095, 4097), (4096, 8192), (100, 29_000), (12_345, 12_347),
          (29_998, None), (0, 1), (5, 5)]


@pytest.mark.parametrize("name", sorted(LOGS))
@pytest.mark.parametrize("max_distinct", [st.MAX_DISTINCT, 3])
def test_median_step_is_numpys(name, max_distinct, monkeypatch):
    monkeypatch.setattr(st, "MAX_DISTINCT", max_distinct)
    t = LOGS[name]
    s, sp = _write(t)
    try:
        if max_distinct == 3:
            assert s._d.counts is None             # the radix selection
        elif name != "jitter":
            assert s._d.counts is not None
        for a, b in RANGES:
            ref = float(np.median(np.diff(t[a:b]))) if len(t[a:b]) > 1 else float("nan")
            got = st.median_step(s.view(a, b))
            assert got == ref or (np.isnan(ref) and np.isnan(got)), (a, b, got, ref)
        assert st.median_step(s) == st.median_step(t)
    finally:
        sp.close()


def test_radix_select_is_sorting():
    rng = np.random.default_rng(5)
    x = np.concatenate([rng.normal(0, 1, 5000), [0.0, -0.0, 1e-300, -1e300, 7.0, 7.0]])
    for r in (0, 1, 2500, len(x) - 1):
        got = st._radix_select(lambda: iter(np.array_split(x, 7)), [r])[0]
        assert got == np.sort(x)[r]


@pytest.mark.parametrize("name", sorted(LOGS))
def test_items_slices_searchsorted(name):
    t = LOGS[name]
    s, sp = _write(t)
    try:
        assert len(s) == len(t)
        for i in (0, 1, 4095, 4096, len(t) - 1, -1, -4097):
            assert s[i] == t[i]
        for a, b in ((0, 10), (4090, 8200), (29_990, 40_000), (5, 5), (-5, None)):
            assert np.array_equal(s[a:b], t[a:b])
        assert np.array_equal(np.asarray(s), t)
        probes = np.concatenate([t[[0, 1, 4095, 4096, 4097, 8191, 8192, len(t) - 1]], t[::997] + 1e-7,
                                 [t[0] - 1, t[-1] + 1], t[::1501] - 1e-9])
        v = s.view(4000, 20_000)
        for side in ("left", "right"):
            for x in probes:
                assert s.searchsorted(x, side) == np.searchsorted(t, x, side), (side, x)
                assert np.searchsorted(s, x, side) == np.searchsorted(t, x, side)
                assert v.searchsorted(x, side) == np.searchsorted(t[4000:20_000], x, side), (side, x)
    finally:
        sp.close()


@pytest.mark.parametrize("name", sorted(LOGS))
def test_gaps_are_find_gaps(name):
    t = LOGS[name]
    s, sp = _write(t)
    try:
        for max_gap, t_start in ((0.5, -np.inf), (0.006, -np.inf), (1.0, t[9000]), (1.0, t[9000] - 1), (0.0051, 30.0),
                                 (20.0, -np.inf)):
            ref = find_gaps(t, max_gap, t_start)
            assert np.array_equal(find_gaps(s, max_gap, t_start), ref), (max_gap, t_start)
            a, b = 8000, 25_000
            assert np.array_equal(find_gaps(s.view(a, b), max_gap, t_start), find_gaps(t[a:b], max_gap, t_start))
        if name == "gappy":
            assert len(find_gaps(s, 0.5)) == 3
    finally:
        sp.close()


def test_same_from():
    t = LOGS["clean"]
    s, sp = _write(t)
    s2, sp2 = _write(t[100:])
    s3, sp3 = _write(np.concatenate([t[100:-1], [t[-1] + 1e-9]]))
    try:
        assert st.same_from(s.view(100), s, 100)
        assert not st.same_from(s.view(100), s, 99)
        assert st.same_from(s2, s, 100) and st.same_from(t[100:], s, 100) and st.same_from(s2, t, 100)
        assert not st.same_from(s3, s, 100)
        assert not st.same_from(s2.view(0, 10), s, 100)
    finally:
        for p in (sp, sp2, sp3):
            p.close()
