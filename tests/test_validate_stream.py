"""validate.Checker (issue 22): the load-time validation fed the IMU and the truth block by block
must give what the whole-log validation gives on the same log - the same findings (level, code,
stream, message, record), the same checks run, the same facts, and the same cleaned rows - at any
block size (1 row, odd sizes, windows and increments straddling blocks), on generated logs with
injected faults. The reference is the whole-log implementation (validate._validate_whole)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import damaged as D
from streamcases import assert_close_tree
from insgps_cli import validate as V


def _gen(sc="figure8", preset="consumer", duration=60.0, rate=50.0, sampling="average", seed=3):
    from insgps_cli.sim import gnss, sensors
    from insgps_cli.sim.generate import generate
    from insgps_cli.sim.trajectory import scenario

    return generate(scenario(sc, duration=duration), imu_rate=rate, imu_spec=sensors.get_preset(preset),
                    preset_name=preset, gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic",
                    mag_spec=gnss.MagSpec(rate=10.0), seed=seed,
                    imu_sampling=sampling)


@pytest.fixture(scope="module")
def fig8():
    return _gen()


@pytest.fixture(scope="module")
def fig8_long():
    """150 s at 20 Hz: long enough for the course of 1 Hz fixes to judge the gyro (track mirror)."""
    return _gen(duration=150.0, rate=20.0)


@pytest.fixture(scope="module")
def static():
    return _gen("static", duration=40.0)


def _concat(blocks: list):
    """One stream object from consecutive kept blocks."""
    if not blocks:
        return None
    return dataclasses.replace(blocks[0], **{k: np.concatenate([getattr(b, k) for b in blocks])
                                             for k in V._array_fields(blocks[0])
                                             if all(getattr(b, k) is not None for b in blocks)})


def _rows(obj, a, b):
    return V._take(obj, slice(a, b))


def feed(log, block, accept=(), truth_block=None, gps_first=True):
    """(Validation, kept IMU rows, kept truth rows, checker) with the IMU and truth fed in blocks,
    interleaved by time as a streamed reader would."""
    ck = V.Checker(path="x", accept=accept, meta=log.meta)
    if gps_first and log.gps is not None:
        ck.gps(log.gps)
    kept_i, kept_t = [], []
    n = len(log.imu.t)
    tb = truth_block or block
    tr = log.truth
    j = 0
    for a in range(0, n, block):
        b = min(a + block, n)
        out = ck.imu(_rows(log.imu, a, b))
        if out is not None:
            kept_i.append(out)
        if tr is not None:
            t_end = log.imu.t[b - 1]
            while j < len(tr.t) and (tr.t[j] <= t_end or b == n or not np.isfinite(tr.t[j])):
                out = ck.truth(_rows(tr, j, min(j + tb, len(tr.t))))
                j = min(j + tb, len(tr.t))
                if out is not None:
                    kept_t.append(out)
    while tr is not None and j < len(tr.t):
        out = ck.truth(_rows(tr, j, min(j + tb, len(tr.t))))
        j = min(j + tb, len(tr.t))
        if out is not None:
            kept_t.append(out)
    if tr is not None and not len(tr.t):
        ck.truth(tr)
    rep = ck.finish(log.gps, log.mag, log.odometer)
    ki = _concat(kept_i)
    if ki is not None:
        ki = V.apply_imu_repairs(ki, ck.imu_repairs())
    return rep, ki, _concat(kept_t), ck


def _close(a, b, path="facts"):
    assert_close_tree(a, b, 1e-6, 1e-9, path)


def same(log, block, accept=(), truth_block=None):
    ref = V._validate_whole(log, "x", accept)
    rep, ki, kt, ck = feed(log, block, accept, truth_block)
    assert not ck.unsorted
    assert [dataclasses.astuple(f) for f in rep.findings] == [dataclasses.astuple(f) for f in ref.findings]
    assert rep.ran == ref.ran
    _close(ref.facts, rep.facts)
    assert rep.log.imu is None and rep.log.truth is None
    for k in ("gps", "mag", "odometer"):
        a, b = getattr(ref.log, k), getattr(rep.log, k)
        assert (a is None) == (b is None), k
        if a is not None:
            for f in V._array_fields(a):
                np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f"{k}.{f}")
    stopped = any(f.code in ("imu-mostly-bad", "imu-too-short") for f in ref.findings)
    # validate(log)'s own route: the Checker in blocks, the cleaned IMU/truth taken from the log
    via = V._validate_stream(log, "x", accept, block=block)
    assert [dataclasses.astuple(f) for f in via.findings] == [dataclasses.astuple(f) for f in ref.findings]
    for name in ("imu", "truth", "gps", "mag"):
        want, got = getattr(ref.log, name), getattr(via.log, name)
        assert (want is None) == (got is None), name
        if want is not None:
            for f in V._array_fields(want):
                np.testing.assert_array_equal(getattr(got, f), getattr(want, f), err_msg=f"{name}.{f}")
    if not stopped:
        for name, got, want in (("imu", ki, ref.log.imu), ("truth", kt, ref.log.truth)):
            if want is None or ck.truth_dropped and name == "truth":
                continue
            if not len(want.t):             # no row kept: every block returned None
                assert got is None, name
                continue
            assert got is not None, name
            for f in V._array_fields(want):
                np.testing.assert_array_equal(getattr(got, f), getattr(want, f), err_msg=f"{name}.{f}")
    return rep


def _nan_dup_impossible(log):
    i = log.imu
    t, g, a = i.t.copy(), i.gyro.copy(), i.accel.copy()
    dv = i.dv.copy()
    g[7] = np.nan                      # NaN rows
    a[300:303, 1] = np.inf
    t[401] = t[400]                    # duplicate stamps (one across a 1-row block boundary)
    t[1000] = t[999]
    a[555] = 1e30                      # impossible rows
    dv[777] = 1e9
    tr = log.truth
    tt, tq = tr.t.copy(), tr.quat.copy()
    tt[51] = tt[50]
    tq[90, 0] = np.nan
    h = tr.h.copy()
    h[120] = 1e12
    return log.with_(imu=dataclasses.replace(i, t=t, gyro=g, accel=a, dv=dv),
                     truth=dataclasses.replace(tr, t=tt, quat=tq, h=h))


CASES = {
    "clean": lambda lg: lg,
    "nan-dup-impossible": _nan_dup_impossible,
    "gyro-deg": D.dmg_gyro_deg,
    "accel-g": D.dmg_accel_g,
    "flu": D.dmg_flu,
    "imu-ms": D.dmg_imu_ms,
    "swapped": D.dmg_swapped,
    "radians": D.dmg_radians,
    "impossible-5pct": D.dmg_impossible,
    "gap": lambda lg: D.dmg_gap(lg, 20.0, 5.0),
    "quat-scaled": lambda lg: D.dmg_quat(lg, "scaled"),
    "quat-vary": lambda lg: D.dmg_quat(lg, "vary"),
    "quat-zero": lambda lg: D.dmg_quat(lg, "zero"),
    "increments-deg": lambda lg: D.imu_with(lg, dtheta=lg.imu.dtheta * D.R2D),
    "cov-negative": lambda lg: D.dmg_cov(lg, "negative"),
    "no-gps-vel": lambda lg: D.gps_with(lg, vel=None, vel_cov=None),
    "no-gps-vel-no-truth-swapped": lambda lg: D.dmg_swapped(D.gps_with(lg, vel=None, vel_cov=None)).with_(truth=None),
    "no-gps-vel-no-truth": lambda lg: D.gps_with(lg, vel=None, vel_cov=None).with_(truth=None),
    "gps-vel-enu": lambda lg: D.gps_with(lg, vel=lg.gps.vel[:, [1, 0, 2]]),
    "truth-range": lambda lg: D.truth_with(lg, lat=np.where(np.arange(len(lg.truth.t)) == 33, 3.0, lg.truth.lat)),
    "mostly-nan": lambda lg: D.imu_with(lg, gyro=np.where((np.arange(len(lg.imu.t)) % 3 > 0)[:, None], np.nan,
                                                          lg.imu.gyro)),
    "no-truth": lambda lg: lg.with_(truth=None),
    "no-gps": lambda lg: lg.with_(gps=None),
    "truth-empty": lambda lg: lg.with_(truth=V._take(lg.truth, slice(0, 0))),
    "truth-all-nan": lambda lg: D.truth_with(lg, h=np.full(len(lg.truth.t), np.nan)),
    "truth-all-zero-quat": lambda lg: D.truth_with(lg, quat=np.zeros_like(lg.truth.quat)),
    "truth-short": lambda lg: lg.with_(truth=V._take(lg.truth, slice(0, 2))),
    "imu-empty": lambda lg: lg.with_(imu=V._take(lg.imu, slice(0, 0))),
    "imu-one-row": lambda lg: lg.with_(imu=V._take(lg.imu, slice(0, 1))),
    "imu-half-second": lambda lg: lg.with_(imu=V._take(lg.imu, slice(0, 25))),
    "truth-ahead": lambda lg: D.truth_with(lg, t=lg.truth.t - 20.0),
    "mag-nan-dup": lambda lg: lg.with_(mag=dataclasses.replace(
        lg.mag, t=np.where(np.arange(len(lg.mag.t)) == 40, lg.mag.t[39], lg.mag.t),
        field=np.where((np.arange(len(lg.mag.t)) == 7)[:, None], np.nan, lg.mag.field))),
    "mag-gauss": lambda lg: lg.with_(mag=dataclasses.replace(lg.mag, field=lg.mag.field * 1e4)),
    "no-increments": lambda lg: D.imu_with(lg, dtheta=None, dv=None),
    "no-increments-gyro-deg": lambda lg: D.dmg_gyro_deg(D.imu_with(lg, dtheta=None, dv=None)),
    # isolated spikes (spikes.py): on 7- and 333-row block boundaries, the first and last rows, 2 apart,
    # next to dropped NaN/impossible rows, one gyro axis
    "spikes": lambda lg: D.dmg_spikes(D.dmg_spikes(_nan_dup_impossible(lg), [
        (0, 0, 50.0), (7, 1, 30.0), (333, 2, -40.0), (665, 0, 25.0), (1200, 1, 30.0), (1202, 1, -30.0),
        (554, 2, 60.0), (len(lg.imu.t) - 1, 1, 45.0)], "accel"), [(1500, 2, 8.0), (1501, 0, -5.0)], "gyro"),
}


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("block", [1, 7, 333, 65536])
def test_checker_equals_whole_log(fig8, case, block):
    if block == 1 and case not in ("clean", "nan-dup-impossible", "gyro-deg", "gap", "spikes"):
        pytest.skip("1-row blocks: a few cases (slow)")
    same(CASES[case](fig8), block, truth_block=block if block > 1 else 5)


@pytest.mark.parametrize("block", [1, 199, 4096])
def test_checker_static_log(static, block):
    """At rest: gravity from static windows, the earth-rate rule over the longest static run."""
    same(static, block)
    same(D.dmg_gyro_deg(static), block)
    same(D.dmg_flu(static), block)


@pytest.mark.parametrize("block", [7, 333])
def test_checker_instantaneous_rates(block):
    """Instantaneous rates (the increments' trapezoid carried across blocks), a tactical IMU driving
    straight; and its increments in degrees."""
    log = _gen("straight", "tactical", duration=30.0, rate=100.0, sampling="instantaneous")
    same(log, block)
    rep = same(D.imu_with(log, dtheta=log.imu.dtheta * D.R2D), block)
    assert "imu-increments" in rep.codes()


def test_checker_accept(fig8):
    rep = same(D.dmg_accel_g(fig8), 333, accept=("accel-units",))
    assert any(f.accepted for f in rep.findings)


def test_unsorted_input_sets_the_flag(fig8):
    i = fig8.imu
    t = i.t.copy()
    t[[200, 201]] = t[[201, 200]]          # within a block
    ck = V.Checker()
    ck.imu(dataclasses.replace(i, t=t))
    assert ck.unsorted
    ck = V.Checker()                       # across blocks
    ck.imu(_rows(i, 100, 200))
    assert not ck.unsorted
    ck.imu(_rows(i, 150, 300))
    assert ck.unsorted
    ck = V.Checker()                       # the truth
    ck.imu(i)
    ck.truth(_rows(fig8.truth, 100, 200))
    ck.truth(_rows(fig8.truth, 0, 50))
    assert ck.unsorted


def test_the_injected_faults_are_found(fig8):
    """The cases above are not vacuous: each damage gives its finding (on both paths)."""
    want = {"nan-dup-impossible": {"imu-nan", "imu-duplicates", "imu-impossible", "truth-nan", "truth-duplicates",
                                   "truth-impossible"},
            "gyro-deg": {"gyro-deg"}, "accel-g": {"accel-units"}, "flu": {"accel-z-up"}, "imu-ms": {"imu-time-units"},
            "swapped": {"gps-latlon-swapped"}, "radians": {"gps-latlon-radians"}, "gap": {"imu-gaps"},
            "impossible-5pct": {"imu-impossible"}, "quat-scaled": {"truth-quat"}, "increments-deg": {"imu-increments"},
            "gps-vel-enu": {"gps-vel-enu"},
            "truth-range": {"truth-range"}, "mostly-nan": {"imu-mostly-bad"}, "cov-negative": {"gps-cov-invalid"},
            "mag-nan-dup": {"mag-nan", "mag-duplicates"}, "mag-gauss": {"mag-units"}, "truth-ahead": {"truth-partial-overlap"},
            "truth-all-zero-quat": {"truth-quat"}, "imu-one-row": {"imu-too-short"},
            "no-increments-gyro-deg": {"gyro-deg"}}
    for case, codes in want.items():
        rep = feed(CASES[case](fig8), 333)[0]
        assert codes <= rep.codes(), (case, rep.codes())
    assert feed(fig8, 333)[0].findings == []


@pytest.mark.parametrize("block", [7, 333])
def test_checker_track_mirror(fig8_long, block):
    """No GPS velocity, no truth: the course of the fixes against the gyro (mirrored track found)."""
    rep = same(CASES["no-gps-vel-no-truth-swapped"](fig8_long), block)
    assert "gps-latlon-swapped" in rep.codes()
    same(CASES["no-gps-vel-no-truth"](fig8_long), block)


def test_gps_not_fed_first_is_interpolated_and_said(fig8):
    """Without gps() before the IMU passes the fixes, the IMU sums at the GPS stamps come from the
    once-per-second samples: the verdicts stay (a smooth trajectory) and the facts say so."""
    for case in ("clean", "gyro-deg"):
        log = CASES[case](fig8)
        ref = V._validate_whole(log, "x")
        rep = feed(log, 333, gps_first=False)[0]
        assert [(f.level, f.code) for f in rep.findings] == [(f.level, f.code) for f in ref.findings]
        assert any("GPS stamps" in w for w in rep.facts["checker_inexact"])
        assert rep.facts["gyro"]["turn"]["ratio"] == pytest.approx(ref.facts["gyro"]["turn"]["ratio"], rel=0.05)


def test_rate_change_is_said(fig8):
    """An IMU whose rate halves after the first rows: the windows use the first rows' step (50 Hz),
    the whole log's median is 25 Hz; the Checker says that its windows differ."""
    i = fig8.imu
    n = len(i.t)
    idx = np.concatenate([np.arange(0, 900), np.arange(900, n, 2)])
    log = fig8.with_(imu=V._take(i, idx))
    ref = V._validate_whole(log, "x")
    rep = feed(log, 333)[0]
    assert ref.facts["imu_step_s"] == pytest.approx(0.04) and rep.facts["imu_step_s"] == ref.facts["imu_step_s"]
    assert any("1-s windows" in w for w in rep.facts["checker_inexact"])
    assert [(f.level, f.code) for f in rep.findings] == [(f.level, f.code) for f in ref.findings]


def test_distinct_median_and_thresholds():
    """_Distinct: np.median and the counts/sums above a threshold exactly while the values have few
    distinct keys; beyond its cap within rel_error of np.median."""
    rng = np.random.default_rng(1)
    for n in (1, 2, 5, 6, 1001, 40000):
        v = rng.choice([0.005, 0.0050000001, 0.01, 0.0049999, 2.5], size=n, p=[0.5, 0.2, 0.1, 0.15, 0.05])
        D = V._Distinct(nsum=1)
        for part in np.array_split(v, 7):
            D.add(part, part[:, None] * 2)
        assert D.bits == 0 and D.median() == np.median(v)
        sel = D.above(0.006)
        assert D.counts[sel].sum() == (v > 0.006).sum()
        assert D.sums[sel, 0].sum() == pytest.approx(2 * v[v > 0.006].sum(), rel=1e-12)
    v = rng.normal(0.64, 1e-3, 200000)               # latitudes: all distinct
    D = V._Distinct(cap=1000)
    for part in np.array_split(v, 13):
        D.add(part)
    assert D.bits > 0 and len(D.keys) <= 1000 and D.n == len(v)
    assert abs(D.median() - np.median(v)) <= 2 * D.rel_error * abs(np.median(v))
