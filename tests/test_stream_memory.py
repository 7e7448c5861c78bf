"""What a streamed replay holds (issue 22, "memory O(chunk)"): the pieces that used to grow with the
log's length and are now freed or read in blocks, checked by spies (what is built, what stays alive)
and against the whole read (the same numbers)."""

from __future__ import annotations

import gc
import weakref

import numpy as np
import pytest

from insgps_cli import source as source_mod
from insgps_cli.io import write_log
from insgps_cli.io.mcap import stream as stream_mod
from insgps_cli.pipeline import load_checked_log
from insgps_cli.sim import gnss, sensors
from insgps_cli.sim.generate import generate
from insgps_cli.sim.trajectory import scenario
from insgps_cli.source import McapSource


@pytest.fixture(scope="module")
def mag_mcap(tmp_path_factory):
    """40 s circle at 100 Hz with a 50 Hz magnetometer (~2000 samples) and GPS velocity."""
    lg = generate(scenario("circle", duration=40.0), imu_rate=100.0, imu_spec=sensors.get_preset("tactical"),
                  preset_name="tactical", gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic",
                  mag_spec=gnss.MagSpec(rate=50.0, noise=(1e-7,) * 3), seed=11)
    p = tmp_path_factory.mktemp("mem") / "log.mcap"
    write_log(lg, p, force=True)
    return p


def test_the_streamed_magnetometer_arrays_die_with_the_read(mag_mcap, monkeypatch):
    """The scan's closures and the scan referred to each other: the magnetometer's whole arrays
    (filled by the scan, checked whole, then spilled) lived until the cyclic collector ran, i.e. for
    most of the replay (44 MB at 4 h of 100 Hz). With the collector off they must die when the source
    is open."""
    refs = []
    real = stream_mod.stream_mcap

    def spy(*a, **k):
        log = real(*a, **k)
        refs.extend([weakref.ref(log.mag.t), weakref.ref(log.mag.field)])
        return log

    monkeypatch.setattr(stream_mod, "stream_mcap", spy)
    gc.collect()
    gc.disable()
    try:
        src, _ = McapSource.open(mag_mcap, {})
        try:
            assert len(refs) == 2 and len(src.mag.t) > 1900
            assert [r() for r in refs] == [None, None]
        finally:
            src.close()
    finally:
        gc.enable()


@pytest.mark.parametrize("rows", [7, 1000, 1 << 16])
def test_the_magnetometer_spilled_in_blocks_is_the_whole_reads(mag_mcap, monkeypatch, rows):
    """Spilled CHECK_ROWS samples at a time (one (n, 4) copy was the 4 h read's peak): every sample in
    place, the whole read's numbers bit for bit, read back whole and by ranges."""
    monkeypatch.setattr(McapSource, "CHECK_ROWS", rows)
    log = load_checked_log(mag_mcap, {}, lambda w: None)
    src, _ = McapSource.open(mag_mcap, {})
    try:
        m = src.whole().mag
        assert np.array_equal(m.t, log.mag.t) and np.array_equal(m.field, log.mag.field)
        part = src.mag_range(995, 1013)
        assert np.array_equal(part.t[0:18], log.mag.t[995:1013])
        assert np.array_equal(part.field[0:18], log.mag.field[995:1013])
    finally:
        src.close()


def test_the_progress_counts_the_epochs_done(mag_mcap, monkeypatch):
    """The progress of each estimator is the epochs delivered so far (it counted only what --report
    keeps, so without --report it said the first chunk's share all run)."""
    from insgps_cli import chunks as chunks_mod
    from insgps_cli.pipeline import ReplayJob, run_replay
    from streamcases import ListReport

    calls: dict = {}

    class Rep(ListReport):
        def progress(self, name):
            return lambda k, n: calls.setdefault(name, []).append((k, n))

    monkeypatch.setattr(chunks_mod, "CHUNK_ROWS", 1000)
    s = run_replay(ReplayJob(log_path=str(mag_mcap), names=["ins", "ekf-closed"]), Rep())
    for e in s["estimators"]:
        ks = [k for k, _ in calls[e["estimator"]]]
        n = calls[e["estimator"]][-1][1]
        assert ks[-1] == n == e["epochs"]                       # "done" at the end
        assert ks[:-1] == list(range(1000, e["epochs"], 1000))    # after each chunk but the last


@pytest.mark.parametrize("parts", [1, 3, 17])
def test_the_recordings_range_bins_are_the_per_sample_maxima(parts):
    """RecordingWriter's error-view ranges from its running bins (one preallocated array per group
    now, a dict of small arrays before, which left small blocks among each chunk's temporaries: the
    heap kept growing) against the maxima taken sample by sample: over the samples whose bin is at or
    after the bin of the run's first 5 %, max(3 sigma, |error|) per axis (NaN ignored), any chunking."""
    from types import SimpleNamespace

    from insgps_cli import recording as R

    rng = np.random.default_rng(5)
    n = 5000
    t = np.sort(rng.uniform(0.0, 1000.0, n))
    es = {"t": t}
    for _g, f, sf, _s in R.ERROR_GROUPS[:2]:
        es[f] = rng.normal(size=(n, 3)) * rng.uniform(0.1, 3.0, (n, 1))
        es[sf] = np.abs(rng.normal(size=(n, 3)))
    es["pos"][rng.integers(0, n, 40), 1] = np.nan
    w = SimpleNamespace(span=(0.0, 1000.0), RANGE_BINS=R.RecordingWriter.RANGE_BINS)
    width = 1000.0 / w.RANGE_BINS
    b = np.clip((t / width).astype(np.int64), 0, w.RANGE_BINS)
    # chunk boundaries inside a bin, the largest error of each axis just before one (it must survive the
    # next chunk's rows of the same bin), larger ones inside the first 5 % (left out)
    inside = np.flatnonzero(b[1:] == b[:-1]) + 1
    cuts = list(inside[np.linspace(len(inside) // 3, len(inside) - 1, parts - 1).astype(int)]) if parts > 1 else []
    j = cuts[0] - 1 if cuts else n // 2
    es["pos"][j] = [40.0, -50.0, 60.0]
    es["vel"][j] = [-7.0, 8.0, 9.0]
    es["pos"][3] = [900.0, 900.0, 900.0]
    es["sigma_vel"][4] = [300.0, 300.0, 300.0]
    e = {"bins": {}}
    present = {"position": True, "velocity": True}
    for idx in np.split(np.arange(n), cuts):
        part = SimpleNamespace(**{k: v[idx] for k, v in es.items()}, att=None, sigma_att=None, bias_accel=None,
                               sigma_bias_accel=None, bias_gyro=None, sigma_bias_gyro=None)
        R.RecordingWriter._range_bins(w, e, part, present)
    got = R.RecordingWriter._error_ranges(w, e)
    cut = int(np.clip((t[0] + 0.05 * (t[-1] - t[0])) // width, 0, w.RANGE_BINS))
    m = b >= cut
    assert got["position"] == [R.nice_half_range(x) for x in (40.0, 50.0, 60.0)]
    for g, f, sf, _s in R.ERROR_GROUPS[:2]:
        lim = np.nanmax(np.fmax(3.0 * np.abs(es[sf][m]), np.abs(es[f][m])), axis=0)
        assert got[g] == [R.nice_half_range(float(x)) for x in lim], g


def test_the_recordings_range_bins_take_a_bin_met_twice_in_one_call():
    """A chunk whose rows are not in time order (a bin's rows in two separate runs of one call): both
    runs count (the larger error first, a smaller one of the same bin later must not replace it)."""
    from types import SimpleNamespace

    from insgps_cli import recording as R

    t = np.array([0.0, 100.1, 300.0, 100.2, 999.9])
    pos = np.array([[0.1] * 3, [40.0, -50.0, 60.0], [0.2] * 3, [0.3] * 3, [0.1] * 3])
    part = SimpleNamespace(t=t, pos=pos, sigma_pos=np.full((5, 3), 0.01), vel=None, sigma_vel=None, att=None,
                           sigma_att=None, bias_accel=None, sigma_bias_accel=None, bias_gyro=None,
                           sigma_bias_gyro=None)
    w = SimpleNamespace(span=(0.0, 1000.0), RANGE_BINS=R.RecordingWriter.RANGE_BINS)
    e = {"bins": {}}
    R.RecordingWriter._range_bins(w, e, part, {"position": True})
    got = R.RecordingWriter._error_ranges(w, e)
    assert got["position"] == [R.nice_half_range(x) for x in (40.0, 50.0, 60.0)]


def _small_filter_case():
    from test_stream import _cfg

    lg = generate(scenario("figure8", duration=60.0), imu_rate=50.0, imu_spec=sensors.get_preset("consumer"),
                  preset_name="consumer", gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic",
                  mag_spec=None, seed=4)
    cfg, init = _cfg(lg)
    return lg, cfg, init


def test_the_filters_chunk_innovations_do_not_stay_alive():
    """ekf.FilterRun kept every chunk's innovation rows as arrays until the end of the run (~130 B a
    fix: 19 MB at 4 h of 10 Hz GNSS, in small blocks between the chunks' large temporaries); they go to
    a temporary file now: with the collector off, a chunk's arrays die when the next chunk's come.
    The run's innovations are still run_filter's, bit for bit and with their dtypes."""
    from insgps_cli.chunks import iter_chunks, log_info
    from insgps_cli.estimators.ekf import FilterRun, run_filter

    lg, cfg, init = _small_filter_case()
    run = FilterRun(log_info(lg), cfg, init, "closed", "x")
    refs = []
    gc.disable()
    try:
        for c, _ in iter_chunks(lg.with_(truth=None), 400):
            run.feed(c)
            part = run.inn_last
            if part is not None and len(part["t"]):
                refs.append([weakref.ref(v) for v in part.values()])
            part = None
        assert len(refs) > 3
        assert not [r for rs in refs[:-1] for r in rs if r() is not None]
    finally:
        gc.enable()
    inn, _meta = run.finish()
    ref = run_filter(lg, cfg, init, "closed", "x").innovations
    for f in ("t", "nu", "s_diag", "nis", "dof", "accepted", "reanchor"):
        a, b = getattr(ref, f), getattr(inn, f)
        assert a.dtype == b.dtype and a.shape == b.shape, f
        assert np.array_equal(a, b, equal_nan=True), f


@pytest.mark.parametrize("block", [1, 7, None])
def test_the_innovation_rows_read_back_in_blocks_are_the_rows_written(monkeypatch, block):
    from insgps_cli.estimators import ekf

    if block is not None:
        monkeypatch.setattr(ekf._InnovationRows, "BLOCK", block)
    rng = np.random.default_rng(3)
    parts = []
    for m in (5, 0, 1, 23, 9):
        nu = rng.normal(size=(m, 6))
        nu[rng.random((m, 6)) < 0.3] = np.nan
        parts.append({"t": rng.random(m) * 100, "nu": nu, "s": rng.random((m, 6)), "nis": rng.random(m) * 9,
                      "dof": rng.integers(0, 7, m), "ok": rng.random(m) < 0.5, "re": rng.integers(0, 3, m)})
    rows = ekf._InnovationRows()
    for p in parts:
        rows.append(p)
    got = rows.read()
    assert rows.spill is None                      # the file is closed
    for k in parts[0]:
        want = np.concatenate([p[k] for p in parts])
        assert got[k].dtype == want.dtype and got[k].shape == want.shape, k
        assert np.array_equal(got[k].view(np.uint8), want.view(np.uint8)), k          # bit for bit (NaN too)
    empty = ekf._InnovationRows().read()
    assert empty["nu"].shape == (0, 6) and empty["ok"].dtype == bool


@pytest.mark.parametrize("block", [1, 7, 1 << 20])
def test_the_gps_covariance_checks_in_blocks_are_the_whole_checks(monkeypatch, block):
    """validate's covariance checks (zero, negative variance, asymmetric, not positive definite) run in
    blocks of fixes (their (n, 3, 3) temporaries were ~0.4 kB a fix at once): the same findings and
    covariances at any block size."""
    import dataclasses

    from insgps_cli import validate as V
    from insgps_cli.log import Gps

    rng = np.random.default_rng(5)
    m = 50
    a = rng.normal(size=(m, 3, 3))
    pc = a @ a.transpose(0, 2, 1) + 0.1 * np.eye(3)
    pc[3] = 0.0                                      # all zero: unknown
    pc[8, 1, 1] = -1.0                               # negative variance
    pc[20, 0, 2] += 0.5                              # not symmetric
    pc[33] = np.eye(3) + 2.0 * (1 - np.eye(3))      # symmetric, positive diagonal, not PD (eigenvalue -1)
    pc[40, 2, 2] = np.nan
    vc = pc[::-1].copy() * 0.01
    g = Gps(t=np.arange(m, dtype=float), lat=np.full(m, 0.8), lon=np.full(m, 0.1), h=np.zeros(m), pos_cov=pc,
            vel=np.zeros((m, 3)), vel_cov=vc)

    def check(rows):
        monkeypatch.setattr(V, "COV_CHECK_ROWS", rows)
        rep = V.Validation(log=None)
        out = V._check_gps_cov_values(dataclasses.replace(g), "gps", rep)
        return out, [(f.level, f.code, f.message) for f in rep.findings]

    ref, ref_f = check(1 << 30)
    out, f = check(block)
    assert f == ref_f and {c for _l, c, _m in f} == {"gps-cov-zero", "gps-cov-invalid"}
    assert any("3 of 50 fixes have an invalid position covariance (first at fix 9" in x[2] for x in f)
    for k in ("pos_cov", "vel_cov"):
        assert np.array_equal(getattr(out, k), getattr(ref, k), equal_nan=True)
    assert np.isnan(out.pos_cov[[3, 8, 20, 33]]).all() and not np.isnan(out.pos_cov[[0, 1, 49]]).any()


@pytest.mark.parametrize("send_rows,rate", [(7, None), (16384, None), (5, 4.0)])
def test_the_recordings_innovation_series_built_in_blocks(monkeypatch, send_rows, rate):
    """recording._write_innovations builds each series SEND_ROWS rows at a time: the values sent are
    the definition's (nu, +-3 sqrt(S) where the component exists; NIS with scipy's chi-square 2.5 / 97.5 %
    bounds where considered; the gate's rejected fixes), every call at most SEND_ROWS rows."""
    from scipy.stats import chi2

    from insgps_cli import recording as R
    from insgps_cli.estimators.base import Innovations

    monkeypatch.setattr(R, "SEND_ROWS", send_rows)
    rng = np.random.default_rng(8)
    m = 103
    t = np.arange(m) * 0.1
    nu = rng.normal(size=(m, 6))
    nu[rng.random((m, 6)) < 0.2] = np.nan
    nu[:, 5] = np.nan                                   # a component never present
    sd = rng.random((m, 6)) + 0.01
    nis = rng.random(m) * 12
    nis[rng.random(m) < 0.1] = np.nan
    dof = rng.integers(0, 7, m)
    acc = rng.random(m) < 0.8
    inn = Innovations(t=t, nu=nu, s_diag=sd, nis=nis, dof=dof, accepted=acc)

    class W:
        max_rate_hz = rate

        def __init__(self):
            self.sent = {}

        def lines(self, *a, **k):
            pass

        points = lines

        def scalars_(self, path, t_ns, v):
            v = np.asarray(v, float)
            assert len(t_ns) == len(v) <= send_rows
            self.sent.setdefault(path, []).append((np.asarray(t_ns), v.reshape(len(v), -1)))

    w = W()
    R._write_innovations(w, "e", "e", [1, 2, 3], inn)
    got = {p: (np.concatenate([a for a, _ in x]), np.concatenate([b for _, b in x])) for p, x in w.sent.items()}
    idx = np.arange(m)[::1 if rate is None else 3]      # 10 Hz -> at most 4 Hz: every third fix
    want = {}
    for j, comp in enumerate(R.INNOV_NAMES):
        k = idx[np.isfinite(nu[idx, j])]
        if len(k):
            b = 3 * np.sqrt(sd[k, j])
            want[f"/innovation/e/{comp}"] = (np.round(t[k] * 1e9).astype(np.int64), np.column_stack([nu[k, j], b, -b]))
    k = idx[np.isfinite(nis[idx]) & (dof[idx] > 0)]
    want["/innovation/e/nis"] = (np.round(t[k] * 1e9).astype(np.int64),
                                 np.column_stack([nis[k], chi2.ppf(0.025, dof[k]), chi2.ppf(0.975, dof[k])]))
    k = k[~acc[k]]
    want["/innovation/e/rejected"] = (np.round(t[k] * 1e9).astype(np.int64), nis[k][:, None])
    assert set(got) == set(want) and "/innovation/e/vel_d" not in got
    for p in want:
        assert np.array_equal(got[p][0], want[p][0]), p
        np.testing.assert_allclose(got[p][1], want[p][1], rtol=1e-12, atol=0, err_msg=p)
