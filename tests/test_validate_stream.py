"""validate.Checker (issue 22): the load-time validation fed the IMU and the truth block by block
must give what the whole-log validation gives on the same log - the same findings (level, code,
stream, message, record), the same checks run, the same facts, and the same cleaned rows - at any
block size (1 row, odd sizes, windows and increments straddling blocks), on generated logs with
injected faults. The reference is the whole-log implementation (validate._validate_whole)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import damaged as D
from insgps_cli import validate as V
from insgps_cli.log import Imu, Truth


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


def _rows(obj, a, b):
    return V._take(obj, slice(a, b))


def feed(log, block, accept=(), truth_block=None):
    """(Validation, kept IMU rows, kept truth rows, checker) with the IMU and truth fed in blocks,
    interleaved by time as a streamed reader would."""
    ck = V.Checker(path="x", accept=accept, meta=log.meta)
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
    rep = ck.finish(log.gps, log.mag, log.odometer)
    return rep, V._concat(kept_i), V._concat(kept_t), ck


def _close(a, b, path="facts"):
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), (path, a, b)
        for k in a:
            _close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _close(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b, rel=1e-9, abs=1e-12), (path, a, b)
    else:
        assert a == b, (path, a, b)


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
    if not stopped:
        for name, got, want in (("imu", ki, ref.log.imu), ("truth", kt, ref.log.truth)):
            if want is None or ck.truth_dropped and name == "truth":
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
}


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("block", [1, 7, 333, 65536])
def test_checker_equals_whole_log(fig8, case, block):
    if block == 1 and case not in ("clean", "nan-dup-impossible", "gyro-deg", "gap"):
        pytest.skip("1-row blocks: a few cases (slow)")
    same(CASES[case](fig8), block, truth_block=block if block > 1 else 5)


@pytest.mark.parametrize("block", [1, 199, 4096])
def test_checker_static_log(static, block):
    """At rest: gravity from static windows, the earth-rate rule over the longest static run."""
    same(static, block)
    same(D.dmg_gyro_deg(static), block)
    same(D.dmg_flu(static), block)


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
            "truth-range": {"truth-range"}, "mostly-nan": {"imu-mostly-bad"}, "cov-negative": {"gps-cov-invalid"}}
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
