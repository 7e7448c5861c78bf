"""`insgps tune`: the white-noise estimate against noise of known PSD (with motion and a rate step
added), the innovation likelihood against its formula written out, and the whole tuning on a
generated log against the generator's own noise parameters."""

from __future__ import annotations

import math
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from insgps_cli import config as cfgmod
from insgps_cli import tune
from insgps_cli.estimators.base import Innovations


def test_hadamard_white_psd_recovers_the_psd_under_smooth_motion_and_a_step():
    rng = np.random.default_rng(2)
    q, tau0, n = np.array([2e-7, 5e-5]), 0.01, 200_000
    t = np.arange(n) * tau0
    y = rng.standard_normal((n, 2)) * np.sqrt(q / tau0)
    assert tune.hadamard_white_psd(y * tau0, tau0) == pytest.approx(q, rel=0.03)
    # a manoeuvre: a slow sinusoidal rate of 0.3 rad/s amplitude plus a rate reversal (figure8's)
    motion = 0.3 * np.sin(2 * np.pi * t / 40.0)[:, None] + np.where(t > 1000.0, -0.2, 0.2)[:, None]
    assert tune.hadamard_white_psd((y + motion) * tau0, tau0) == pytest.approx(q, rel=0.03)


def test_innovation_likelihood_is_its_formula():
    nu = np.array([[1.0, -2.0, 0.5, 0.1, 0.2, np.nan], [0.3, 0.1, -0.2, np.nan, np.nan, np.nan]])
    s = np.array([[4.0, 4.0, 9.0, 0.01, 0.01, 0.04], [4.0, 4.0, 9.0, 0.01, 0.01, 0.04]])
    ok = np.isfinite(nu)
    nis = np.nansum(nu ** 2 / s, axis=1)
    inn = Innovations(t=np.array([1.0, 2.0]), nu=nu, s_diag=s, nis=nis, dof=ok.sum(axis=1),
                      accepted=np.array([True, True]))
    v, k, mean = tune.innovation_neg2_loglik(inn)
    want = sum(np.sum(nu[i, ok[i]] ** 2 / s[i, ok[i]] + np.log(s[i, ok[i]]) + math.log(2 * math.pi)) for i in range(2))
    assert v == pytest.approx(want, rel=1e-12) and k == 2 and mean == pytest.approx(nis.mean())
    # an outlier costs its capped NIS, not more
    from scipy.stats import chi2

    nu2 = nu.copy()
    nu2[0, 0] = 1e3
    inn2 = Innovations(t=inn.t, nu=nu2, s_diag=s, nis=np.nansum(nu2 ** 2 / s, axis=1), dof=inn.dof, accepted=inn.accepted)
    v2 = tune.innovation_neg2_loglik(inn2)[0]
    assert v2 == pytest.approx(want - nis[0] + chi2.ppf(tune.GATE_CAP, 5), rel=1e-12)


def _log(duration=600.0, preset="tactical", scenario="circle"):
    from insgps_cli.sim.setup import build_generation

    return build_generation(scenario, preset=preset, duration=duration, no_mag=True).generate(1)


def _base(log):
    from insgps_cli.sim.generate import physical_tuning

    phys = physical_tuning(log.meta, log.imu)
    # what a user gives from the data sheet: the turn-on biases (P0); the noise starts at the default preset
    user = {"imu": {k: phys["imu"][k] for k in ("gyro_turn_on_bias", "accel_turn_on_bias")}}
    return cfgmod.resolve("default", user, None, phys)[0], phys


def test_tune_on_a_generated_tactical_circle():
    log = _log()
    base, phys = _base(log)
    res = tune.tune(log, base, max_evals=80)
    spec = log.meta["imu_error_spec"]
    imu, gps = res.doc["imu"], res.doc["gps"]
    # white noise: stage 1 within 2 % of the generator's; the likelihood hardly sees it, so with stage 1's
    # own prior it stays within 5 % (with a fixed ln 1.25 prior it went to 1.12 / 1.29 on this log)
    assert np.allclose(res.white[0], spec["gyro_arw"], rtol=0.02)
    assert np.allclose(res.white[1], spec["accel_vrw"], rtol=0.02)
    assert res.prior_sigma[0] < math.log(1.03) and res.prior_sigma[1] < math.log(1.03)
    assert np.allclose(imu["arw"], spec["gyro_arw"], rtol=0.05)
    assert np.allclose(imu["vrw"], spec["accel_vrw"], rtol=0.05)
    # what 10 minutes of a tactical IMU's innovations can tell: the GNSS sigmas to a few %, the white
    # noise only to tens of % (stage 1 has it to 2 %), the bias random walks from above only (measured:
    # arw x0.61..x1.60, vrw unbounded below..x2.71, bias random walks below x1/4..x2.3 / x3.0)
    iv = dict(zip(tune.PARAMS, res.intervals))
    for k in ("gnss_pos", "gnss_vel"):
        assert 0.9 < iv[k][0] < 1.0 < iv[k][1] < 1.1
    for k in ("arw", "vrw"):
        assert (iv[k][0] is None or iv[k][0] < 0.8) and (iv[k][1] is None or iv[k][1] > 1.25)
    for k in ("gyro_bias_rw", "accel_bias_rw"):
        assert iv[k][0] is None and iv[k][1] is not None
    assert res.scan_runs == 4 * len(tune.PARAMS)
    # the GNSS sigmas (the innovations' main term): within 10 %
    assert gps["use_receiver_covariance"] is False
    assert np.allclose(gps["sigma_pos"], log.meta["gps_spec"]["sigma_pos"], rtol=0.10)
    assert np.allclose(gps["sigma_vel"], log.meta["gps_spec"]["sigma_vel"], rtol=0.10)
    assert res.neg2ll <= res.neg2ll_start and res.fixes == 600 and res.evals <= 80 and res.states == 15 and res.unconverged is None
    doc = {k: dict(v) for k, v in base.items()}
    for sec, tab in res.doc.items():
        doc[sec].update(tab)
    cfgmod.validate(doc)
    cfgmod.to_si(doc)


def test_tune_is_deterministic():
    log = _log(120.0)
    base, _ = _base(log)
    a = tune.tune(log, base, max_evals=6)
    b = tune.tune(log, base, max_evals=6)
    assert np.array_equal(a.theta, b.theta) and a.neg2ll == b.neg2ll


def test_command_writes_a_configuration_replay_takes(tmp_path):
    from insgps_cli.io import write_log

    path = str(tmp_path / "circle")
    write_log(_log(120.0), path)
    out = tmp_path / "tuned.toml"
    p = subprocess.run([sys.executable, "-m", "insgps_cli.cli", "tune", path, "-o", str(out), "--max-evals", "5",
                        "--states", "15", "--no-scan", "--progress", "always"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert "tune: run 1/5" in p.stderr and "-2 ln L" in p.stdout and "wrote" in p.stdout
    assert "identifiability" not in p.stdout and "[filter] states 15: as given" in p.stdout
    doc = tomllib.loads(out.read_text())
    cfgmod.validate(doc)
    assert doc["imu"]["gyro_bias_tau"] == math.inf and "arw" in doc["imu"] and doc["filter"]["states"] == 15
    # simulated outages and the interval scan: both in the header, and replay takes the result
    p = subprocess.run([sys.executable, "-m", "insgps_cli.cli", "tune", path, "-o", str(out), "--max-evals", "4",
                        "--states", "21", "--outages", "40:10:40", "--force", "--progress", "never"],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    text = out.read_text()
    assert "held-back fixes of 2 simulated outages (40:10:40)" in text
    assert "# identifiability (conditional 95 %" in text and "#   gnss_pos x0." in text
    assert tomllib.loads(text)["filter"]["states"] == 21
    p = subprocess.run([sys.executable, "-m", "insgps_cli.cli", "replay", path, "--config", str(out), "--no-recording",
                        "-e", "ekf-closed"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    p = subprocess.run([sys.executable, "-m", "insgps_cli.cli", "tune", path, "-o", str(out)], capture_output=True,
                       text=True)
    assert p.returncode != 0 and "--force" in p.stderr and "Traceback" not in p.stderr


def test_white_prior_is_tight_for_white_noise_and_loose_for_coloured_noise():
    from scipy.signal import butter, lfilter

    rng = np.random.default_rng(5)
    tau0, n = 0.01, 120_000
    white = rng.standard_normal((n, 3)) * 1e-3
    q = tune.hadamard_white_psd_clusters(white * tau0, tau0)
    assert q.shape == (len(tune.WHITE_CLUSTERS), 3)
    # white: the same PSD at every cluster size (to the estimate's own error), so the prior is the floor
    assert tune.white_prior_sigma(q) < math.log(1.03)
    assert tune.white_prior_sigma(q) >= tune.WHITE_FLOOR
    # vibration-like noise: white plus a 10 Hz low-passed component 3x stronger, whose Hadamard PSD grows
    # with the cluster size (1 sample = 0.01 s sees little of it, 8 samples most)
    b, a = butter(2, 10.0, fs=1.0 / tau0)
    coloured = white + 3.0 * lfilter(b, a, rng.standard_normal((n, 3)) * 1e-3, axis=0)
    qc = tune.hadamard_white_psd_clusters(coloured * tau0, tau0)
    assert np.all(qc[-1] > 1.5 * qc[0])
    assert tune.white_prior_sigma(qc) > math.log(1.3)


def test_likelihood_interval_finds_where_the_likelihood_rises_by_the_chi2_point():
    # a V of slope 3.84 per unit of log-scale around the tuned value: the 3.84 rise is at -/+ 1, inside
    # a grid segment (ln 2 steps), where the linear interpolation is exact
    f = lambda th: tune.CHI2_1_95 * abs(th[1])  # noqa: E731
    theta = np.array([0.5, 0.0, -1.0])
    lo, hi = tune.likelihood_interval(f, theta, 1, f(theta))
    assert lo == pytest.approx(math.exp(-1.0), rel=1e-12)
    assert hi == pytest.approx(math.exp(1.0), rel=1e-12)
    # the tuned value off the likelihood's minimum (a prior pulled it): the interval is around the grid's
    # lowest point, still as factors on the tuned value; its lower end (x e^-1.69) lies past the scan's
    # x1/4 (e^-1.39): not bounded there
    f2 = lambda th: tune.CHI2_1_95 * abs(th[1] + math.log(2.0))  # noqa: E731
    lo, hi = tune.likelihood_interval(f2, theta, 1, f2(theta))
    assert lo is None
    assert hi == pytest.approx(math.exp(-math.log(2.0) + 1.0), rel=1e-12)
    # flat below, a parabola above crossing inside the first step: not bounded below, the upper end where
    # 20 th^2 = 3.84 (exact: the segment next to the minimum is interpolated as a parabola)
    g = lambda th: 20.0 * max(0.0, th[1]) ** 2  # noqa: E731
    lo, hi = tune.likelihood_interval(g, theta, 1, g(theta))
    assert lo is None and hi == pytest.approx(math.exp(math.sqrt(tune.CHI2_1_95 / 20.0)), rel=1e-12)
    # flat everywhere: neither
    assert tune.likelihood_interval(lambda th: 5.0, theta, 0, 5.0) == (None, None)


def _geodetic_offset(lat, h, dn, de, dd):
    """(dlat, dlon, dh) of a small NED offset (WGS-84 radii written out here, not the package's)."""
    a, f = 6378137.0, 1.0 / 298.257223563
    e2 = f * (2.0 - f)
    w = 1.0 - e2 * math.sin(lat) ** 2
    rn, rm = a / math.sqrt(w), a * (1.0 - e2) / w ** 1.5
    return dn / (rm + h), de / ((rn + h) * math.cos(lat)), -dd


def test_held_out_fixes_likelihood_is_its_formula():
    from types import SimpleNamespace

    from insgps_cli.estimators.base import Result
    from insgps_cli.log import Gps

    # a coasting solution standing still at lat0 with growing sigma; three held-back fixes off it by
    # known NED offsets, one with an unknown covariance (the configured sigma then)
    lat0, lon0, h0 = math.radians(40.0), math.radians(-105.0), 1600.0
    t = np.linspace(0.0, 20.0, 2001)
    sig = np.zeros((len(t), 15))
    sig[:, 0], sig[:, 1], sig[:, 2] = 0.1 + 0.1 * t, 0.2 + 0.05 * t, 0.3
    res = Result(name="x", t=t, lat=np.full_like(t, lat0), lon=np.full_like(t, lon0), h=np.full_like(t, h0),
                 vel=np.zeros((len(t), 3)), quat=np.tile([1.0, 0.0, 0.0, 0.0], (len(t), 1)), sigma=sig)
    off = np.array([[1.0, -0.5, 0.2], [-2.0, 1.5, -0.4], [0.3, 0.3, 0.3]])
    ft = np.array([5.0, 10.0, 15.0])
    geo = np.array([_geodetic_offset(lat0, h0, *o) for o in off])
    cov = np.array([np.diag([0.04, 0.09, 0.16]), np.diag([0.01, 0.01, 0.01]), np.full((3, 3), np.nan)])
    held = Gps(t=ft, lat=lat0 + geo[:, 0], lon=lon0 + geo[:, 1], h=h0 + geo[:, 2], pos_cov=cov)
    cfg = SimpleNamespace(lever_arm=np.zeros(3), use_receiver_cov=True, min_sigma_pos=np.array([0.0, 0.0, 0.25]),
                          gps_sigma_pos=np.array([2.0, 2.0, 3.0]))
    v, k = tune.held_neg2_loglik(res, held, cfg)
    want = 0.0
    for i in range(3):
        sp2 = np.array([(0.1 + 0.1 * ft[i]) ** 2, (0.2 + 0.05 * ft[i]) ** 2, 0.09])
        r2 = np.maximum(np.diag(cov[i]), [0.0, 0.0, 0.0625]) if i < 2 else np.array([4.0, 4.0, 9.0])
        s = sp2 + r2
        # the error is the solution minus the fix: -offset
        want += np.sum(off[i] ** 2 / s) + np.sum(np.log(s)) + 3 * math.log(2 * math.pi)
    assert k == 3
    assert v == pytest.approx(want, rel=1e-6)


def test_held_points_take_a_few_fixes_per_outage():
    from insgps_cli.log import Gps

    t = np.arange(0.0, 100.0, 0.25)
    g = Gps(t=t, lat=np.zeros_like(t), lon=np.zeros_like(t), h=np.zeros_like(t))
    windows = [(10.0, 25.0), (70.0, 82.0)]
    inside = (t >= 10) & (t < 25) | (t >= 70) & (t < 82)
    from insgps_cli.outages import _subset

    held = _subset(g, inside)
    p = tune.held_points(held, windows)
    # every 5 s of each window and its last fix: 15, 20, 24.75 | 75, 80, 81.75
    assert p.t.tolist() == [15.0, 20.0, 24.75, 75.0, 80.0, 81.75]


def test_tune_states_takes_a_larger_model_only_with_positive_evidence(monkeypatch):
    calls, kws = [], []

    def fake(log, doc, progress=None, **kw):
        s = doc["filter"]["states"]
        calls.append(s)
        kws.append(kw)
        v = {15: 100.0, 21: 98.5, 27: 97.0}[s]        # 21 within the margin of 15; 27 beyond it
        return tune.TuneResult(doc={"imu": {}, "gps": {}}, start={}, theta=np.zeros(6), neg2ll_start=v, neg2ll=v,
                               nis_start=6.0, nis=6.0, fixes=10, evals=1, seconds=1.0, white=([], []), gnss_keys=(),
                               states=s)

    monkeypatch.setattr(tune, "tune", fake)
    base = {"imu": {}, "gps": {}, "filter": {"states": 15}}
    r = tune.tune_states(None, base)
    assert calls == [15, 21, 27] and r.states == 27 and r.doc["filter"] == {"states": 27}
    assert r.candidates == {15: (100.0, 6.0), 21: (98.5, 6.0), 27: (97.0, 6.0)} and r.seconds == 3.0
    assert base["filter"]["states"] == 15            # the caller's table untouched
    # the drift criterion: the candidates by their likelihood searches (no drift search, no scan), then
    # the chosen count once more with the drift criterion
    calls.clear()
    kws.clear()
    r = tune.tune_states(None, base, criterion="drift", outages=[(1.0, 2.0)])
    assert calls == [15, 21, 27, 27] and r.states == 27
    assert [k["criterion"] for k in kws] == ["likelihood"] * 3 + ["drift"] and kws[0]["scan"] is False
    monkeypatch.setattr(tune, "EVIDENCE_MARGIN", 5.0)
    assert tune.tune_states(None, base).states == 15


def test_drift_criterion_minimises_the_replays_outage_statistic(tmp_path):
    """The drift `tune --criterion drift` reports for its simulated outages is the replay's own KF-GINS
    Table 2 horizontal figure for the same outages (a log without truth: both against the held-back
    fixes), and the search does not end above where it started."""
    import json

    from insgps_cli.io import write_log

    log = _log(150.0, "consumer", "figure8").with_(truth=None)
    path = str(tmp_path / "f8")
    write_log(log, path)
    out = tmp_path / "tuned.toml"
    p = subprocess.run([sys.executable, "-m", "insgps_cli.cli", "tune", path, "-o", str(out), "--states", "15",
                        "--max-evals", "12", "--no-scan", "--outages", "40:10:40", "--criterion", "drift",
                        "--progress", "never"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    line = next(ln for ln in p.stdout.splitlines() if ln.startswith("drift criterion"))
    rms_ml, rms = (float(x.split(" m")[0]) for x in line.split("horizontal drift ")[1].split(" -> "))
    assert rms <= rms_ml
    js = tmp_path / "s.json"
    p = subprocess.run([sys.executable, "-m", "insgps_cli.cli", "replay", path, "--config", str(out), "-e",
                        "ekf-closed", "--gnss-outage", "40:10:40", "--no-recording", "--summary-json", str(js)],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    t2 = json.loads(js.read_text())["estimators"][0]["outages"]["kfgins_table2"]
    assert f"over {t2['outages']} simulated outages" in line, (line, t2)
    assert t2["horizontal_m"] == pytest.approx(rms, abs=0.006), (line, t2)
    # without outages the criterion has nothing to score: a one-line usage error
    p = subprocess.run([sys.executable, "-m", "insgps_cli.cli", "tune", path, "-o", str(tmp_path / "x.toml"),
                        "--criterion", "drift"], capture_output=True, text=True)
    assert p.returncode != 0 and "--criterion drift needs --outages" in p.stderr and "Traceback" not in p.stderr
