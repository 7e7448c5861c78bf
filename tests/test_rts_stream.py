"""The chunked smoother (rts.RtsRun: forward pass per chunk, spilled; backward pass per super-block from
the end) gives run_rts's numbers bit for bit: smoothed rows, sigma, attitude block, the smoothed P at the
fixes, the forward pass, innovations and meta, at chunk sizes that put boundaries inside and around an
outage, on checkpoint blocks, on a fix epoch and right after one, and across a gate recovery."""

from __future__ import annotations

import numpy as np
import pytest

from insgps_cli import config
from insgps_cli.chunks import concat, iter_chunks, log_info
from insgps_cli.estimators.base import Result
from insgps_cli.estimators.init import initial_state
from insgps_cli.estimators.rts import CHECKPOINT_EVERY, RtsRun, run_rts
from insgps_cli.outages import outage_windows, remove_gps
from insgps_cli.sim import gnss, sensors
from insgps_cli.sim.generate import generate, physical_tuning
from insgps_cli.sim.trajectory import scenario

from streamcases import ListReport, drop_times, gate_recovery_case

FIELDS = ("t", "lat", "lon", "h", "vel", "quat", "bias_accel", "bias_gyro", "sigma", "cov_att", "p_update_t",
          "p_update")


@pytest.fixture(scope="module")
def log():
    lg = generate(scenario("figure8", duration=60.0), imu_rate=50.0, imu_spec=sensors.get_preset("consumer"),
                  preset_name="consumer", gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic",
                  mag_spec=None, seed=4)
    lg, _ = remove_gps(lg, outage_windows(20.0, 8.0, 25.0, float(lg.imu.t[-1])))
    return lg


def _cfg(log, init="truth"):
    doc, _ = config.resolve(None, {}, None, physical_tuning(log.meta, log.imu))
    cfg = config.to_si(doc)
    return cfg, initial_state(log, cfg, init)


def _chunked(log, cfg, init, rows, block=None, out_rows=None):
    run = RtsRun(log_info(log), cfg, init, "ekf-rts", rows=block)
    fwd = [run.feed(c) for c, _ in iter_chunks(log.with_(truth=None), rows)]
    fwd = [r for r in fwd if r is not None]
    sm = list(run.smoothed(out_rows))
    f_inn, f_meta = run.forward_finish()
    inn, meta = run.finish()
    return concat(fwd, Result), concat(sm, Result), f_inn, f_meta, inn, meta, sm


def _same(ref, log, cfg, init, rows, block=None, out_rows=None):
    fwd, sm, f_inn, f_meta, inn, meta, parts = _chunked(log, cfg, init, rows, block, out_rows)
    for f in FIELDS:
        assert np.array_equal(getattr(ref, f), getattr(sm, f)), (rows, block, f)
        assert np.array_equal(getattr(ref.forward, f), getattr(fwd, f)), (rows, block, "forward", f)
    for f in ("t", "nu", "s_diag", "nis", "dof", "accepted", "reanchor"):
        assert np.array_equal(getattr(ref.innovations, f), getattr(inn, f), equal_nan=True), (rows, f)
    assert f_inn is inn
    want = {k: v for k, v in ref.meta.items() if k != "spilled_bytes"}
    assert {k: v for k, v in meta.items() if k != "spilled_bytes"} == want
    assert meta["spilled_bytes"] > 0
    assert f_meta == ref.forward.meta
    return parts


def test_chunked_smoother_is_run_rts(log):
    cfg, init = _cfg(log)
    ref = run_rts(log, cfg, init, "ekf-rts")
    n = len(ref.t)
    assert ref.meta["fixes_used"] > 20 and np.any(np.diff(ref.innovations.t) > 5.0)     # fixes and outages
    k0 = int(np.searchsorted(log.imu.t, init.t - 1e-9))
    # a fix epoch (as an index of the log's IMU samples) inside the log
    fix_k = k0 + int(np.searchsorted(ref.t, ref.p_update_t[len(ref.p_update_t) // 2]))
    assert log.imu.t[fix_k] == ref.p_update_t[len(ref.p_update_t) // 2]
    L = CHECKPOINT_EVERY
    for rows, block, out_rows in ((333, None, None),            # boundaries inside and around the outage
                                  (3 * L, L, None),             # on checkpoint blocks; one block per super-block
                                  (1000, 2 * L, 777),           # super-blocks of 2 blocks, output in 777 rows
                                  (fix_k + 1, None, None),      # a chunk ending on a fix epoch
                                  (fix_k, 3 * L, None),         # the fix epoch the first of the next chunk
                                  (len(log.imu.t), None, n)):   # one chunk
        parts = _same(ref, log, cfg, init, rows, block, out_rows)
        if out_rows:
            assert all(len(p.t) == out_rows for p in parts[:-1])
    assert n > 4 * L


def test_chunked_smoother_through_a_gate_recovery():
    """A run of rejected fixes after an outage and the re-anchoring (the smoother's forward pass takes the
    recovered fix with its prior P), with a chunk boundary between the returning fixes."""
    lg, cfg, init, k80 = gate_recovery_case()
    ref = run_rts(lg, cfg, init, "ekf-rts")
    inn = ref.innovations
    assert ref.meta["reanchors"] and np.any(~inn.accepted & np.isfinite(inn.nis))     # rejected, re-anchored
    for rows, block in ((k80, None), (k80, 4 * CHECKPOINT_EVERY)):
        _same(ref, lg, cfg, init, rows, block)


def test_chunked_smoother_refuses_what_run_rts_refuses(log):
    from insgps_cli.errors import UsageError

    cfg, init = _cfg(log)
    import dataclasses

    with pytest.raises(UsageError, match="covariance_step"):
        RtsRun(log_info(log), dataclasses.replace(cfg, covariance_step=0.1), init, "x")


def test_spill_files_are_removed(log):
    cfg, init = _cfg(log)
    run = RtsRun(log_info(log), cfg, init, "ekf-rts")
    for c, _ in iter_chunks(log.with_(truth=None), 1000):
        run.feed(c)
    files = [*run.sp_fwd.files(), run.sp_ck.f, run.sp_ev.f]
    assert len(files) == 12 and all(not f.closed for f in files)
    list(run.smoothed())
    out = run.sp_out.files()
    assert out and all(not f.closed for f in out)
    run.finish()
    assert all(f.closed for f in files + out) and run.sp_out.closed


def _replay(monkeypatch, path, out, stream):
    from insgps_cli import pipeline

    monkeypatch.setattr(pipeline, "STREAM_SMOOTHER", stream)
    monkeypatch.setattr("insgps_cli.chunks.CHUNK_ROWS", 700)        # several chunks on the 60 s log
    (out / "exp").mkdir(parents=True)
    (out / "rep").mkdir()
    job = pipeline.ReplayJob(str(path), ["ekf-closed", "ekf-rts"], str(out / "r.rrd"), init_method="truth",
                             gnss_outage=(20.0, 8.0, 25.0), export_dir=str(out / "exp"),
                             export_format="parquet,csv", report_dir=str(out / "rep"))
    rep = ListReport()
    summary = pipeline.run_replay(job, rep)
    return summary, rep




def test_replay_streams_the_smoother_as_the_whole_log_run(log, tmp_path, monkeypatch):
    """The replay with ekf-rts chunk by chunk (the forward pass recorded per chunk, the smoothed rows
    after the last chunk) gives the summary (to the last bits of the running sums), the exported rows
    and the report of the whole-log smoother (run_rts at the last chunk)."""
    import math

    from insgps_cli.io import write_log

    pq = pytest.importorskip("pyarrow.parquet")
    path = tmp_path / "log.mcap"
    write_log(log, path)
    ref, ref_rep = _replay(monkeypatch, path, tmp_path / "whole", False)
    got, got_rep = _replay(monkeypatch, path, tmp_path / "stream", True)

    def close(a, b, p=""):
        if isinstance(a, dict):
            assert a.keys() == b.keys(), p
            for k in a:
                close(a[k], b[k], f"{p}.{k}")
        elif isinstance(a, list):
            assert len(a) == len(b), p
            for i, (x, y) in enumerate(zip(a, b)):
                close(x, y, f"{p}[{i}]")
        elif isinstance(a, float) and isinstance(b, float):
            assert (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b, rel=1e-12, abs=1e-15), p
        else:
            assert a == b, p

    close(drop_times(ref), drop_times(got))
    rts = [s for s in got["estimators"] if s["estimator"] == "ekf-rts"][0]
    assert rts["outages"]["windows"] and rts["nees"]["epochs"] > 10
    for name in ("ekf-rts", "ekf-closed"):
        a = pq.read_table(tmp_path / "whole" / "exp" / f"{name}.parquet")
        b = pq.read_table(tmp_path / "stream" / "exp" / f"{name}.parquet")
        assert a.num_rows == len(log.imu.t) and a.equals(b), name
        assert ((tmp_path / "whole" / "exp" / f"{name}.csv").read_text()
                == (tmp_path / "stream" / "exp" / f"{name}.csv").read_text()), name
    assert (tmp_path / "stream" / "r.rrd").stat().st_size > 0 and (tmp_path / "stream" / "rep" / "index.html").exists()
    assert got_rep.warnings == ref_rep.warnings
