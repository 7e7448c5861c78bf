"""The IMU-GNSS time offset ([gps] time_offset): the fixes moved onto the IMU's clock in the replay, and
estimated by `insgps tune --time-offset auto`; and the NIS constraint of the likelihood search (--nis-band
without --criterion drift). References: a generated log (the generator's truth: fixes valid at their
stamps) whose fix stamps are moved by a known offset."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from insgps_cli import config as cfgmod
from insgps_cli import tune
from insgps_cli.gnss_model import shift_fixes

OFFSET = 0.06       # s: the fixes below are stamped this long before their time of validity


def _log(duration=150.0, seed=1):
    from insgps_cli.sim.setup import build_generation

    # an RTK-like receiver (2 cm, 4 Hz) at 15 m/s: a 60 ms misalignment is a 0.9 m position error; a figure
    # eight, not a circle (a circle at constant speed shifted in time is the same circle rotated)
    return build_generation("figure8", preset="tactical", duration=duration, no_mag=True, gps_sigma_pos=0.02,
                            gps_sigma_vel=0.02, gps_rate=4.0, gps_rate_given=True, speed=15.0).generate(seed)


def _late(log, d=OFFSET):
    """The log with every fix stamped ``d`` s early: valid d after its stamp (time_offset = +d undoes it)."""
    return log.with_(gps=dataclasses.replace(log.gps, t=log.gps.t - d))


def _base(log):
    from insgps_cli.sim.generate import physical_tuning

    phys = physical_tuning(log.meta, log.imu)
    user = {"imu": {k: phys["imu"][k] for k in ("gyro_turn_on_bias", "accel_turn_on_bias")}}
    return cfgmod.resolve("default", user, None, phys)[0]


def test_shift_fixes_moves_the_stamps_only():
    g = _log(20.0).gps
    assert shift_fixes(g, 0.0) is g and shift_fixes(None, 0.1) is None
    s = shift_fixes(g, 0.25)
    assert np.array_equal(s.t, g.t + 0.25)
    for f in ("lat", "lon", "h", "pos_cov", "vel", "vel_cov"):
        a, b = getattr(s, f), getattr(g, f)
        assert (a is None and b is None) or np.array_equal(a, b), f


def test_config_key():
    doc = cfgmod.resolve("default", {}, None, None)[0]
    assert cfgmod.to_si(doc).gps_time_offset == 0.0          # absent: 0, every default run unchanged
    doc["gps"]["time_offset"] = -0.125
    cfgmod.validate(doc)
    assert cfgmod.to_si(doc).gps_time_offset == -0.125
    for bad in (1.5, float("nan")):
        doc["gps"]["time_offset"] = bad
        with pytest.raises(cfgmod.ConfigError, match="time_offset"):
            cfgmod.validate(doc)
    assert "time_offset" in cfgmod.SCHEMA["gps"]


def _replay(tmp_path, path, name, cfg_doc):
    cfg = tmp_path / f"{name}.toml"
    cfg.write_text(cfgmod.to_toml(cfg_doc))
    js = tmp_path / f"{name}.json"
    p = subprocess.run([sys.executable, "-m", "insgps_cli.cli", "replay", path, "--config", str(cfg), "-e", "ekf-closed",
                        "--gnss-outage", "60:10:40", "--no-recording", "--summary-json", str(js)],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    return json.loads(js.read_text())["estimators"][0]


def test_replay_with_the_offset_undoes_a_clock_offset(tmp_path):
    """A log whose fixes are stamped 60 ms early, replayed with time_offset = +60 ms, gives the original log's
    run: the same NIS and the same drift over the simulated outages against the held-back fixes (a log without
    truth: so the held-back fixes must be moved too); without the offset both are far off. The outage windows
    are on the IMU's clock: the same fixes held back in both."""
    from insgps_cli.io import write_log

    log = _log().with_(truth=None)
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    write_log(log, a)
    write_log(_late(log), b)
    doc = _base(log)
    ref = _replay(tmp_path, a, "ref", doc)
    off = _replay(tmp_path, b, "off", {**doc, "gps": {**doc["gps"], "time_offset": OFFSET}})
    raw = _replay(tmp_path, b, "raw", doc)
    d_ref, d_off, d_raw = (s["outages"]["kfgins_table2"]["horizontal_m"] for s in (ref, off, raw))
    assert ref["outages"]["kfgins_table2"]["outages"] == off["outages"]["kfgins_table2"]["outages"] >= 2
    assert d_off == pytest.approx(d_ref, rel=0.02, abs=0.005), (d_ref, d_off, d_raw)
    assert off["nis"]["mean"] == pytest.approx(ref["nis"]["mean"], rel=0.01)
    # without the offset the replay is another run (measured: NIS 6.21 against 5.82; the filter takes up much
    # of the misalignment in its attitude and velocity, so the NIS rises less than 0.9 m / 2 cm would say)
    assert raw["nis"]["mean"] > ref["nis"]["mean"] + 0.2, (raw["nis"], ref["nis"])
    assert abs(d_raw - d_ref) > 0.05 * d_ref, (d_ref, d_raw)


def test_tune_recovers_the_clock_offset():
    """--time-offset auto on a log stamped 60 ms early finds +60 ms (within 3 ms; measured 58.9 ms, with 30 runs
    and with 80: a single line search from the start found 49.7 ms, -2 ln L being rough on the IMU step's
    scale), and a likelihood far above the tuning without it; the tuned tables carry gps.time_offset."""
    log = _late(_log())
    base = _base(log)
    kw = dict(max_evals=30, scan=False, velocity_delay=0.0)
    r = tune.tune(log, base, time_offset="auto", **kw)
    assert r.time_offset == pytest.approx(OFFSET, abs=0.003), r.time_offset
    assert r.doc["gps"]["time_offset"] == r.time_offset and r.time_offset_start == 0.0
    assert tune.TIME_PARAM in r.params
    # the log as generated (fixes valid at their stamps): about 0 (measured -1.1 ms, as the late log's 58.9 ms)
    assert abs(tune.tune(_log(), base, time_offset="auto", **kw).time_offset) < 0.003
    r0 = tune.tune(log, base, **kw)
    assert r0.time_offset == 0.0 and "time_offset" not in r0.doc["gps"] and r0.time_offset_start is None
    assert r.neg2ll < r0.neg2ll - 100.0, (r.neg2ll, r0.neg2ll)
    # a fixed offset is written as given, not tuned
    r1 = tune.tune(log, base, time_offset=OFFSET, **{**kw, "max_evals": 4})
    assert r1.doc["gps"]["time_offset"] == OFFSET and tune.TIME_PARAM not in r1.params


def test_nis_band_constrains_the_likelihood_over_the_gnss_sigmas(monkeypatch):
    """--nis-band with the likelihood criterion: from the free optimum, only the GNSS white sigmas move, until the
    replay NIS lies inside the (here narrowed) inner band; the rest stays at the free optimum, and the likelihood
    does not rise above the free one."""
    log = _log(120.0, seed=3)
    base = _base(log)
    monkeypatch.setattr(tune, "NIS_INNER", 0.05)
    kw = dict(max_evals=20, scan=False, velocity_delay=0.0)
    free = tune.tune(log, base, **kw)
    assert free.nis_constrained is None
    assert tune.nis_penalty(free.nis_replay) > 0.0, free.nis_replay     # outside the narrowed inner band
    r = tune.tune(log, base, nis_band=True, **kw)
    c = r.nis_constrained
    assert c is not None and c["runs"] > 0
    assert c["neg2ll_free"] == pytest.approx(free.neg2ll) and c["nis_free"] == pytest.approx(free.nis_replay["mean"])
    i_r = [r.params.index(k) for k in tune.NIS_PARAMS]
    rest = [i for i in range(len(r.params)) if i not in i_r]
    assert np.array_equal(r.theta[rest], free.theta[rest])
    assert not np.allclose(r.theta[i_r], free.theta[i_r])
    assert tune.nis_penalty(r.nis_replay) < 0.1 * tune.nis_penalty(free.nis_replay), (r.nis_replay, free.nis_replay)
    assert r.neg2ll >= free.neg2ll - 1e-6


def test_command_option(tmp_path):
    from insgps_cli.io import write_log

    path = str(tmp_path / "c")
    write_log(_log(30.0), path)
    p = subprocess.run([sys.executable, "-m", "insgps_cli.cli", "tune", path, "-o", str(tmp_path / "x.toml"),
                        "--time-offset", "soon"], capture_output=True, text=True)
    assert p.returncode != 0 and "--time-offset must be auto or a number" in p.stderr and "Traceback" not in p.stderr
    p = subprocess.run([sys.executable, "-m", "insgps_cli.cli", "tune", path, "-o", str(tmp_path / "x.toml"),
                        "--time-offset", "2"], capture_output=True, text=True)
    assert p.returncode != 0 and "within [-1, 1] s" in p.stderr and "Traceback" not in p.stderr
