"""Monte-Carlo campaigns (insgps_cli.montecarlo, `insgps montecarlo`): chi-square bands, verdict rules,
P0-sampled initial errors, identical results on every executor (in-process, process pool, embedded Dask
cluster), failed runs recorded with their seed and reason, a consistent tactical campaign (and mis-tuned
controls that are not), the CLI table / JSON / recording."""

from __future__ import annotations

import json
import math
import os
import pickle
import subprocess
import sys

import numpy as np
import pytest
from scipy.stats import chi2

from insgps_cli import earth, montecarlo as mc, rotation
from insgps_cli.estimators.base import InitialState
from insgps_cli.sim.setup import build_generation


def _setup(duration=30.0, preset="tactical", imu_rate=50.0):
    return build_generation("circle", preset=preset, duration=duration, imu_rate=imu_rate, no_mag=True)


# --------------------------------------------------------------------------------------------
def test_chi2_band_matches_spec_table():
    # SPEC §8 table: [chi2_0.025(N n)/N, chi2_0.975(N n)/N]
    for dof, n, lo, hi in ((15, 25, 12.93, 17.22), (6, 25, 4.72, 7.43), (3, 10, 1.68, 4.70), (15, 1, 6.26, 27.49),
                           (6, 100, 5.34, 6.70)):
        b = mc.chi2_band(dof, n)
        assert b[0] == pytest.approx(lo, abs=0.006) and b[1] == pytest.approx(hi, abs=0.006)


def _stat(mean, lo, hi, inside, above, below, runs=25):
    return {"time_mean": mean, "band": [lo, hi], "runs": runs, "fraction_inside": inside, "fraction_above": above,
            "fraction_below": below, "mean_inside_band": lo <= mean <= hi}


def test_verdict_rules():
    ok = _stat(15.0, 12.93, 17.22, 0.95, 0.03, 0.02)
    nis_ok = _stat(6.0, 4.72, 7.43, 0.95, 0.02, 0.03)
    assert mc.verdict(ok, nis_ok)[0] == "consistent"
    assert mc.verdict(_stat(30.0, 12.93, 17.22, 0.1, 0.9, 0.0), nis_ok)[0] == "optimistic"
    assert mc.verdict(_stat(9.0, 12.93, 17.22, 0.1, 0.0, 0.9), nis_ok)[0] == "conservative"
    # mean inside but too few epochs inside: the side with clearly more epochs out decides
    assert mc.verdict(_stat(14.0, 12.93, 17.22, 0.8, 0.0, 0.2), nis_ok)[0] == "conservative"
    assert mc.verdict(_stat(14.0, 12.93, 17.22, 0.3, 0.3, 0.4), nis_ok)[0] == "inconsistent"
    assert mc.verdict(_stat(30.0, 12.93, 17.22, 0.1, 0.9, 0.0), _stat(3.0, 4.72, 7.43, 0.0, 0.0, 1.0))[0] == \
        "inconsistent"
    # the NIS alone can make a filter inconsistent
    assert mc.verdict(ok, _stat(3.0, 4.72, 7.43, 0.0, 0.0, 1.0))[0] == "conservative"
    assert mc.verdict(None, None)[0] == "n/a"
    v, why = mc.verdict(ok, nis_ok)
    assert "NEES 15" in why and "[12.93, 17.22]" in why and "NIS 6" in why


def test_consistency_of_true_chi2_samples():
    """Run averages of exact chi2(dof) draws are judged inside; scaled draws are not."""
    rng = np.random.default_rng(3)
    v = rng.chisquare(15, size=(25, 400))
    st, keep, (avg, lo, hi) = mc._consistency(v, 15)
    assert keep.all() and st["runs"] == 25 and st["epochs"] == 400
    assert st["band"] == pytest.approx([12.93, 17.22], abs=0.006)
    assert 0.9 <= st["fraction_inside"] <= 0.99 and st["mean_inside_band"]
    assert mc._side(st) == "in"
    assert mc._side(mc._consistency(2.0 * v, 15)[0]) == "high"
    assert mc._side(mc._consistency(0.5 * v, 15)[0]) == "low"
    # an epoch that some runs lack gets the band of the runs that have it
    v[:5, 0] = np.nan
    _, _, (avg, lo, hi) = mc._consistency(v, 15)
    assert lo[0] == pytest.approx(chi2.ppf(0.025, 15 * 20) / 20) and lo[1] == pytest.approx(chi2.ppf(0.025, 375) / 25)


def test_perturb_initial_state_draws_from_p0_in_the_state_convention():
    lat, lon, h = math.radians(36.5), math.radians(2.9), 3000.0
    q = rotation.euler_to_quat(0.1, -0.05, 1.0)
    sigma = np.array([1.0, 2.0, 3.0, 0.1, 0.2, 0.3, 0.01, 0.02, 0.03] + [1e-3] * 6)
    init = InitialState(0.0, lat, lon, h, np.array([300.0, 0.0, 0.0]), q, np.zeros(3), np.zeros(3), sigma, "truth")
    errs = []
    for seed in range(400):
        p = mc.perturb_initial_state(init, seed)
        dr = mc_position_error(p, init)
        dv = p.vel - init.vel
        phi = rotation.attitude_error_phi(p.quat[None], np.asarray(q)[None])[0]
        errs.append(np.concatenate([dr, dv, phi]))
        if seed == 0:   # exactly the documented draw, in the SPEC §5.1 convention
            d = np.random.default_rng(np.random.SeedSequence(0).spawn(4)[3]).standard_normal(9) * sigma[:9]
            np.testing.assert_allclose(errs[0], d, rtol=1e-6, atol=1e-9)
            assert p.method == "truth" and np.array_equal(p.sigma, sigma)
    e = np.array(errs)
    np.testing.assert_allclose(e.std(axis=0) / sigma[:9], 1.0, atol=0.12)
    assert np.all(np.abs(e.mean(axis=0)) < 0.2 * sigma[:9])
    # deterministic per seed
    a, b = mc.perturb_initial_state(init, 7), mc.perturb_initial_state(init, 7)
    assert a.lat == b.lat and np.array_equal(a.quat, b.quat)


def mc_position_error(p, ref):
    from insgps_cli.metrics import position_error_ned

    return position_error_ned(np.array([p.lat]), np.array([p.lon]), np.array([p.h]), np.array([ref.lat]),
                              np.array([ref.lon]), np.array([ref.h]))[0]


def test_generation_setup_pickles_and_is_deterministic():
    s = _setup(duration=5.0)
    s2 = pickle.loads(pickle.dumps(s))
    a, b = s.generate(3), s2.generate(3)
    assert np.array_equal(a.imu.gyro, b.imu.gyro) and np.array_equal(a.gps.lat, b.gps.lat)
    assert not np.array_equal(a.imu.gyro, s.generate(4).imu.gyro)
    assert earth.radii(a.truth.lat[0])[0] > 6e6


# --------------------------------------------------------------------------------------------
def _same(a, b, path=""):
    """Exact equality of nested run results (NaN == NaN), ignoring wall times."""
    if isinstance(a, dict):
        assert set(a) == set(b), path
        for k in a:
            if k != "wall_s":
                _same(a[k], b[k], f"{path}/{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f"{path}[{i}]")
    elif isinstance(a, np.ndarray):
        assert a.shape == b.shape and np.array_equal(a, b, equal_nan=True), path
    elif isinstance(a, float) and math.isnan(a):
        assert isinstance(b, float) and math.isnan(b), path
    else:
        assert a == b, (path, a, b)


@pytest.fixture(scope="module")
def executor_runs():
    """4 runs of 30 s (ekf-closed, ekf-open) on each executor; seed 12 has a NaN IMU sample injected and
    seed 13 raises before the estimators."""
    spec = mc.CampaignSpec(setup=_setup(), estimators=("ekf-closed", "ekf-open"), base_seed=10,
                           faults=((12, "nan"), (13, "raise")))
    out = {}
    for label, kw in (("in-process", {"workers": 1}), ("pool", {"workers": 2}),
                      ("dask", {"workers": 2, "scheduler": "local"})):
        info = {}
        out[label] = (mc.run_campaign(spec, 4, info=info, **kw), info)
    return spec, out


def test_results_identical_on_every_executor(executor_runs):
    spec, out = executor_runs
    assert out["pool"][1]["executor"].startswith("process pool")
    assert out["dask"][1]["executor"].startswith("dask LocalCluster")
    ref = out["in-process"][0]
    assert [r["seed"] for r in ref] == [10, 11, 12, 13]
    for label in ("pool", "dask"):
        _same(ref, out[label][0], label)
    s_ref, _ = mc.aggregate(spec, ref)
    for label in ("pool", "dask"):
        s, _ = mc.aggregate(spec, out[label][0])
        _same(s_ref, s, label)
    # the successful runs carry real series
    e = ref[0]["estimators"]["ekf-closed"]
    assert e["ok"] and e["err"].shape == (len(mc.grid_times(spec)), 15) and np.isfinite(e["nees"]["total"]).all()


def test_failed_runs_are_recorded_and_the_campaign_completes(executor_runs):
    spec, out = executor_runs
    res = out["dask"][0]
    summary, _ = mc.aggregate(spec, res)
    failed = {(f["seed"], f["estimator"]): f["reason"] for f in summary["failed"]}
    assert set(failed) == {(12, "ekf-closed"), (12, "ekf-open"), (13, "ekf-closed"), (13, "ekf-open")}
    assert failed[(12, "ekf-closed")].startswith("NaN/inf in the navigation solution from t = 15.0")
    assert "injected failure" in failed[(13, "ekf-open")]
    for s in summary["estimators"]:
        assert s["runs_ok"] == 2 and s["runs_failed"] == 2
        assert s["nees"]["total"]["runs"] == 2 and s["verdict"] in ("consistent", "optimistic", "conservative",
                                                                    "inconsistent")


def test_a_diverging_filter_is_recorded_as_diverged():
    """The thesis's open loop diverges (SPEC §5.5): recorded as failed with the reason, not lost; before
    it diverges (the first 100 s) it is already judged optimistic."""
    spec = mc.CampaignSpec(setup=_setup(duration=300.0, preset="thesis"), estimators=("ekf-open", "ekf-closed"),
                           base_seed=1)
    summary, _ = mc.aggregate(spec, mc.run_campaign(spec, 2, workers=1))
    s_open, s_closed = summary["estimators"]
    assert s_open["runs_ok"] == 0 and s_open["diverged"] == 2 and s_open["verdict"] == "no successful run"
    assert all(f["reason"].startswith("diverged: position error") for f in summary["failed"]), summary["failed"]
    assert s_closed["runs_ok"] == 2
    spec100 = mc.CampaignSpec(setup=_setup(duration=100.0, preset="thesis"), estimators=("ekf-open",), base_seed=1)
    s100, _ = mc.aggregate(spec100, mc.run_campaign(spec100, 2, workers=1))
    s100 = s100["estimators"][0]
    assert s100["runs_ok"] == 2 and s100["verdict"] == "optimistic"
    assert s100["nees"]["total"]["time_mean"] > 1e3 and s100["nis"]["time_mean"] > 100


# --------------------------------------------------------------------------------------------
def _campaign(runs, duration, user_config=None, imu_rate=25.0, **kw):
    spec = mc.CampaignSpec(setup=_setup(duration=duration, imu_rate=imu_rate), estimators=("ekf-closed",), base_seed=1,
                           user_config=user_config or {}, **kw)
    summary, series = mc.aggregate(spec, mc.run_campaign(spec, runs, workers=2))
    return summary["estimators"][0], series


def test_tactical_campaign_closed_loop_is_consistent():
    """25 runs of the tactical circle (3 min at 25 Hz, realistic GPS at 1 Hz, physical tuning): the
    closed-loop EKF's run-averaged NEES and NIS are inside their 95 % bands at >= 90 % of the epochs,
    and so is their time mean; RMS errors match the filter's sigma. (The 25-run, 5-min, 100 Hz campaign
    of the report gives the same verdict.)"""
    s, series = _campaign(25, 180.0)
    assert s["runs_ok"] == 25
    assert s["verdict"] == "consistent", s["verdict_reason"]
    nees, nis = s["nees"]["total"], s["nis"]
    assert nees["band"] == pytest.approx([12.93, 17.22], abs=0.006) and nis["band"] == pytest.approx([4.72, 7.43],
                                                                                                    abs=0.006)
    assert nees["fraction_inside"] >= 0.9 and nis["fraction_inside"] >= 0.9
    assert 12.93 <= nees["time_mean"] <= 17.22 and 4.72 <= nis["time_mean"] <= 7.43
    for c in ("pos_n", "pos_e", "pos_d", "vel_n", "vel_e", "vel_d"):
        assert 0.7 < s["components"][c]["ratio"] < 1.3, c
    # each run's own single-run NEES test (replay's, band from the effective sample size of its
    # correlated epochs): a consistent campaign's runs mostly pass it; the band that counted every
    # epoch as independent held 8 of 50 runs of such a campaign (issue 16 §4)
    own = s["nees_runs_inside_own_band"]
    assert own["runs"] == 25 and own["inside"] >= 20, own
    naive = sum(chi2.ppf(0.025, 15 * r["nees_epochs"]) / r["nees_epochs"] <= r["nees_mean"] <= chi2.ppf(0.975, 15 * r["nees_epochs"]) / r["nees_epochs"]
                for r in s["per_run"])
    assert naive < own["inside"] - 5, (naive, own)
    ser = series["estimators"]["ekf-closed"]
    assert ser["runs"].shape[0] == 5 and ser["rms"].shape == (len(series["grid_t"]), 15)


@pytest.mark.parametrize("sigma_pos, expected, side", [((6.0, 6.0, 12.0), "conservative", "below"),
                                                       ((0.7, 0.7, 1.4), "optimistic", "above")])
def test_mistuned_gps_noise_is_caught(sigma_pos, expected, side):
    """Controls: the filter told that the GPS is 3x noisier (or 3x better) than it is."""
    s, _ = _campaign(10, 60.0, {"gps": {"sigma_pos": list(sigma_pos), "use_receiver_covariance": False}})
    assert s["verdict"] == expected, s["verdict_reason"]
    assert s["nis"][f"fraction_{side}"] > 0.75
    if expected == "optimistic":
        # the single-run NEES test has the power to see a filter 3x too sure of its GPS (9 of 10 out)
        assert s["nees_runs_inside_own_band"]["inside"] <= 3, s["nees_runs_inside_own_band"]


def test_starting_exactly_at_the_truth_looks_conservative():
    """--init-error none: zero initial error against a P0 of 1 m, 0.1 m/s, 1 deg: the attitude NEES
    stays low while the filter has not forgotten P0 (why the campaign samples the initial error)."""
    s_none, _ = _campaign(10, 60.0, init_error="none")
    s_sample, _ = _campaign(10, 60.0)
    assert s_none["nees"]["attitude"]["time_mean"] < 0.7 * s_sample["nees"]["attitude"]["time_mean"]
    assert s_none["nees"]["attitude"]["fraction_below"] > 0.5


# --------------------------------------------------------------------------------------------
def _insgps(*args, cwd, env=None):
    return subprocess.run([sys.executable, "-m", "insgps_cli.cli", *args], capture_output=True, text=True, cwd=cwd,
                          env={**os.environ, **(env or {})})


def test_cli_montecarlo_table_json_recording(tmp_path):
    from insgps_cli.recording import read_properties, read_scalar_series

    rrd, js = tmp_path / "c.rrd", tmp_path / "c.json"
    args = ["montecarlo", "circle", "--runs", "4", "--duration", "20", "--imu-rate", "50", "-e", "ekf-closed",
            "-e", "ins", "--base-seed", "5", "--workers", "2", "-o", str(rrd), "--summary-json", str(js),
            "--inject-fault", "7:nan"]
    p = _insgps(*args, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    out = p.stdout
    assert "== ekf-closed:" in out and "NEES total" in out and "NIS" in out and "position N [m]" in out
    assert "run 2 (seed 7) ekf-closed: NaN/inf" in out
    d = json.loads(js.read_text())
    assert d["runs"] == 4 and d["base_seed"] == 5
    assert {(f["seed"], f["estimator"]) for f in d["failed"]} == {(7, "ekf-closed"), (7, "ins")}
    ek = next(e for e in d["estimators"] if e["estimator"] == "ekf-closed")
    assert ek["runs_ok"] == 3 and f"== ekf-closed: {ek['verdict'].upper()}" in out
    assert [r["seed"] for r in ek["per_run"]] == [5, 6, 8]
    ins = next(e for e in d["estimators"] if e["estimator"] == "ins")
    assert ins["verdict"] == "n/a" and "nees" not in ins
    # the recording: NEES with its band, RMS against sigma, faint runs
    s = read_scalar_series(rrd)
    t, v = s["/nees/ekf-closed/total"]
    assert v.shape[1] == 3 and np.mean(v[:, 0]) == pytest.approx(ek["nees"]["total"]["time_mean"], rel=1e-9)
    assert np.allclose(v[:, 1:], ek["nees"]["total"]["band"], atol=1e-9)   # all runs at every epoch: one band
    assert s["/nis/ekf-closed"][1].shape[1] == 3
    assert s["/mc/ekf-closed/position/n/stats"][1].shape[1] == 4
    assert s["/mc/ekf-closed/position/n/runs"][1].shape[1] == 3
    assert "/nees/ins/total" not in s and "/mc/ins/position/n/stats" in s
    props = read_properties(rrd)
    assert props["runs"] == 4 and props["verdict_ekf_closed"] == ek["verdict"]
    # existing outputs are not replaced without --force; nothing is run
    p = _insgps(*args, cwd=tmp_path)
    assert p.returncode != 0 and "exists" in p.stderr and "Traceback" not in p.stderr


def test_cli_montecarlo_usage_errors(tmp_path):
    p = _insgps("montecarlo", "circle", "--runs", "2", "--scheduler", "nowhere", cwd=tmp_path)
    assert p.returncode == 2 and "--scheduler" in p.stderr and "Traceback" not in p.stderr
    p = _insgps("montecarlo", "circle", "--runs", "0", cwd=tmp_path)
    assert p.returncode == 2 and "--runs" in p.stderr
    p = _insgps("montecarlo", "circle", "--runs", "2", "-e", "nope", cwd=tmp_path)
    assert p.returncode == 2 and "unknown estimator" in p.stderr
    p = _insgps("montecarlo", "circle", "--runs", "1", "--scheduler", "tcp://127.0.0.1:9", "--duration", "5",
                cwd=tmp_path, env={"DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT": "2s"})
    assert p.returncode == 2 and "cannot connect" in p.stderr and "Traceback" not in p.stderr


def test_campaign_views_name_the_campaigns_own_dof():
    """The Consistency views are titled with each NEES block's dof as the campaign computed it (16 with an
    odometer scale-factor state, 27 with the misalignment states), and list exactly the blocks it has."""
    from insgps_cli.recording_mc import make_campaign_blueprint
    from insgps_cli.report_html import _nees_dof

    def views(x):
        if type(x).__name__ == "TimeSeriesView":
            yield x.name
        for c in getattr(x, "contents", None) or []:
            if not isinstance(c, str):
                yield from views(c)

    blocks = {"total": 16.0, "position": 3.0, "velocity": 3.0, "odometer_scale": 1.0}
    names = list(views(make_campaign_blueprint(["ekf-closed"], ["ekf-closed"], [], {"ekf-closed": blocks})
                       .root_container))
    nees = [v for v in names if "NEES" in v]
    assert nees[0] == "ekf-closed: NEES (16 dof), N-run mean and 95% band"
    assert nees[1:] == ["ekf-closed: NEES position (3 dof)", "ekf-closed: NEES velocity (3 dof)",
                        "ekf-closed: NEES odometer scale (1 dof)"]
    summary = {"estimators": [{"estimator": "ekf-closed", "nees": {"total": {"dof": 27.0}}}, {"estimator": "ins"}]}
    assert _nees_dof(summary, "ekf-closed") == " (27 dof)" and _nees_dof(summary, "ins") == ""
