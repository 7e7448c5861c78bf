"""Issue 16 §4: honest statistics and defaults. The single-run NEES band from the effective sample
size of correlated epochs (checked against AR(1) series whose autocorrelation is known in closed
form, and against scipy.stats), outage windows cut short by the end of the log, the drift at the
antenna the held-back fixes measure (generator truth), the observer ending at the last GPS fix,
the thesis's 128 deg observer test only under --preset thesis, and the truth initialisation's
initial error drawn from P0 with the log's seed."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from click.testing import CliRunner
from scipy import signal, stats

from insgps_cli import config, metrics, rotation
from insgps_cli.cli import main
from insgps_cli.estimators import get
from insgps_cli.estimators.base import Result
from insgps_cli.estimators.init import initial_state
from insgps_cli.outages import remove_gps
from insgps_cli.sim import gnss, sensors
from insgps_cli.sim.generate import generate, physical_tuning
from insgps_cli.sim.trajectory import scenario


def _ar1_nees(rng, n, rho, dof=15):
    """NEES-like series: |x_k|^2 of a dof-dimensional stationary AR(1) Gaussian process of
    coefficient rho (unit variance), so NEES_k ~ chi2(dof) with autocorrelation rho^(2|j|)."""
    w = rng.standard_normal((n, dof)) * math.sqrt(1.0 - rho * rho)
    x0 = rng.standard_normal(dof)
    x, _ = signal.lfilter([1.0], [1.0, -rho], w, axis=0, zi=(rho * x0)[None, :])
    return np.einsum("ij,ij->i", x, x)


def test_effective_sample_size_of_ar1_series():
    rng = np.random.default_rng(7)
    n = 4000
    for rho in (0.0, 0.9, 0.97):
        # NEES autocorrelation rho^(2j): tau = (1 + rho^2) / (1 - rho^2)
        expect = n * (1 - rho ** 2) / (1 + rho ** 2)
        got = np.median([metrics.effective_sample_size(_ar1_nees(rng, n, rho)) for _ in range(20)])
        assert got == pytest.approx(expect, rel=0.25), rho
        known = np.median([metrics.effective_sample_size(_ar1_nees(rng, n, rho), mean=15.0) for _ in range(20)])
        assert known == pytest.approx(expect, rel=0.25), rho


def test_single_run_nees_band_covers_the_mean_of_correlated_epochs():
    """Over 300 AR(1) runs the band holds the time mean ~95 % of the time; the band that counts every
    epoch as independent (the old one) holds it under half of the time."""
    rng = np.random.default_rng(11)
    n, rho, runs = 3000, 0.95, 300
    new = old = 0
    for _ in range(runs):
        x = _ar1_nees(rng, n, rho)
        lo, hi, ne = metrics.time_mean_band(x, 15)
        new += lo <= x.mean() <= hi
        old += stats.chi2.ppf(0.025, 15 * n) / n <= x.mean() <= stats.chi2.ppf(0.975, 15 * n) / n
    assert 0.88 <= new / runs <= 0.995, new / runs
    assert old / runs < 0.5, old / runs
    # and a filter twice optimistic (NEES twice its dof) is outside
    out = sum(not (lambda b, m: b[0] <= m <= b[1])(metrics.time_mean_band(x, 15), x.mean())
              for x in (2.0 * _ar1_nees(rng, n, rho) for _ in range(50)))
    assert out >= 45, out
    # the band itself is scipy's chi-square of the time average with n_eff samples
    x = _ar1_nees(rng, n, rho)
    lo, hi, ne = metrics.time_mean_band(x, 15)
    assert ne == metrics.effective_sample_size(x, mean=15.0)
    assert lo == pytest.approx(stats.chi2.ppf(0.025, 15 * ne) / ne, rel=1e-6)
    assert hi == pytest.approx(stats.chi2.ppf(0.975, 15 * ne) / ne, rel=1e-6)


def _gen(tmp_path, name="log", args=()):
    out = tmp_path / f"{name}.mcap"
    r = CliRunner().invoke(main, ["generate", "circle", "--duration", "60", "--seed", "4", "-o", str(out), *args])
    assert r.exit_code == 0, r.output
    return out


def _replay(log, tmp_path, *args):
    sj = tmp_path / "s.json"
    r = CliRunner().invoke(main, ["replay", str(log), "--no-recording", "--summary-json", str(sj), "--force", *args])
    assert r.exit_code == 0, r.output
    return json.loads(sj.read_text()), r


def test_replay_nees_line_says_inside_or_outside(tmp_path):
    s, r = _replay(_gen(tmp_path), tmp_path, "-e", "ekf-closed")
    n = s["estimators"][0]["nees"]
    assert 1 <= n["effective_samples"] < n["epochs"]
    assert isinstance(n["inside"], bool) and n["inside"] == (n["band_time_mean"][0] <= n["mean"] <= n["band_time_mean"][1])
    assert "effective samples" in r.stdout and ("inside" in r.stdout or "OUTSIDE" in r.stdout)


def test_outage_cut_short_by_the_end_of_the_log_is_flagged_and_left_out(tmp_path):
    s, r = _replay(_gen(tmp_path), tmp_path, "-e", "ekf-closed", "--gnss-outage", "10:10:40")
    o = s["estimators"][0]["outages"]
    assert [w["cut_short"] for w in o["windows"]] == [False, True]     # 10-20 s, then 50-60 s hits the end
    t2 = o["kfgins_table2"]
    assert t2["outages"] == 1 and t2["cut_short"] == 1
    assert t2["horizontal_m"] == pytest.approx(o["windows"][0]["max_horizontal"])
    assert "cut short by the end of the log" in r.stdout


def test_drift_against_held_back_fixes_is_measured_at_the_antenna():
    """A solution exactly at the truth's IMU position, against the generator's antenna fixes (noise
    1 mm): no drift once the lever arm is applied, |C l| without it."""
    lever = (1.0, 0.5, -1.2)
    g = dataclasses.replace(gnss.get_gps_preset("realistic"), sigma_pos=(1e-3,) * 3, lever_arm=lever)
    log = generate(scenario("circle", duration=40.0), imu_rate=50, imu_spec=sensors.get_preset("ideal"),
                   preset_name="ideal", gps_spec=g, gps_preset="realistic", mag_spec=None, seed=2)
    tr = log.truth
    res = Result(name="x", t=tr.t, lat=tr.lat, lon=tr.lon, h=tr.h, vel=tr.vel, quat=tr.quat)
    windows = [(10.0, 20.0), (25.0, 35.0)]
    _, held = remove_gps(log, windows)
    with_arm = metrics.outage_drift(res, windows, held.t, held.lat, held.lon, held.h, lever_arm=lever)
    without = metrics.outage_drift(res, windows, held.t, held.lat, held.lon, held.h)
    assert max(w["max_3d"] for w in with_arm["windows"]) < 0.01
    assert min(w["max_3d"] for w in without["windows"]) == pytest.approx(np.linalg.norm(lever), abs=0.01)


def _mag_log(duration=30.0, gps_until=None):
    m = dataclasses.replace(gnss.get_mag_preset("thesis"), rate=50.0)
    log = generate(scenario("circle", duration=duration), imu_rate=50, imu_spec=sensors.get_preset("tactical"),
                   preset_name="tactical", gps_spec=gnss.get_gps_preset("thesis"), gps_preset="thesis", mag_spec=m,
                   seed=1)
    if gps_until is not None:
        k = log.gps.t <= gps_until
        g = log.gps
        log = log.with_(gps=dataclasses.replace(g, t=g.t[k], lat=g.lat[k], lon=g.lon[k], h=g.h[k],
                                                pos_cov=None if g.pos_cov is None else g.pos_cov[k],
                                                vel=g.vel[k], vel_cov=None if g.vel_cov is None else g.vel_cov[k]))
    return log


def test_observer_ends_at_the_last_gps_fix():
    log = _mag_log(30.0, gps_until=20.0)
    cfg = config.to_si(config.resolve(None, {}, None, physical_tuning(log.meta, log.imu))[0])
    r = get("ogg")(log, cfg, initial_state(log, cfg, "truth"), "ogg")
    assert r.t[-1] == pytest.approx(20.0, abs=0.03) and np.all(np.isfinite(r.lat))
    es = metrics.error_series(r, log.truth)
    assert metrics.summarize(r, es)["errors"]["position_m"]["3d"]["max"] < 1.0     # no held position


def test_thesis_observer_test_only_under_preset_thesis():
    default = config.to_si(config.resolve(None, {}, None, None)[0]).ogg
    thesis = config.to_si(config.resolve("thesis", {}, None, None)[0]).ogg
    assert np.all(default.initial_attitude_error == 0.0)
    assert np.allclose(np.degrees(thesis.initial_attitude_error), [30, -20, 120])
    log = _mag_log(20.0)
    cfg = config.to_si(config.resolve(None, {}, None, physical_tuning(log.meta, log.imu))[0])
    r = get("ogg")(log.with_(truth=None), cfg, initial_state(log, cfg, "truth"), "ogg")
    from insgps_cli.estimators.ogg import attitude_error_deg, truth_error

    r.extra["q_tilde"] = truth_error(r, log.truth)     # the observer never sees the truth
    assert attitude_error_deg(r)[0] < 0.01          # starts at the --init attitude


def test_truth_init_draws_the_initial_error_from_p0_with_the_logs_seed(tmp_path):
    log = _gen(tmp_path)
    s1, r = _replay(log, tmp_path, "-e", "ins")
    assert s1["init"] == "truth" and s1["init_error"] == "sample"
    assert "initial error drawn from P0 with seed 4" in s1["init_note"] and "seed 4" in r.stdout
    s2, _ = _replay(log, tmp_path, "-e", "ins")
    assert s2["init_note"] == s1["init_note"]                   # the log's seed: reproducible
    s0, _ = _replay(log, tmp_path, "-e", "ins", "--init-error", "none")
    assert s0["init_error"] == "none" and "exactly at the truth" in s0["init_note"]
    # the free INS's first error is the drawn one, of the size P0 claims
    from insgps_cli.io import read_log
    from insgps_cli.pipeline import _initial_error

    lg = read_log(str(log))
    cfg = config.to_si(config.resolve(None, {}, None, physical_tuning(lg.meta, lg.imu))[0])
    init = initial_state(lg, cfg, "truth")
    st, how = _initial_error(initial_state(lg, cfg, "truth"), lg, None)
    assert how == "sample"
    dpos = metrics.position_error_ned(st.lat, st.lon, st.h, init.lat, init.lon, init.h)
    assert 0 < np.linalg.norm(dpos) < 5 * np.linalg.norm(init.sigma[0:3])
    ang = np.linalg.norm(rotation.attitude_error_phi(st.quat[None], init.quat[None])[0])
    assert 0 < ang < 5 * np.linalg.norm(init.sigma[6:9])
    st0, how0 = _initial_error(initial_state(lg, cfg, "truth"), lg, "none")
    assert how0 == "none" and st0.lat == init.lat and np.array_equal(st0.quat, init.quat)
