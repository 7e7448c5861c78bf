"""The NIS `insgps tune` reports and constrains: the replay's own statistic (statistics.gps_summary) of the
tuned run, and the drift criterion's penalty outside the inner half of its band (the likelihood search's
constraint, --nis-band without --criterion drift: tests/test_tune_time_offset.py)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from insgps_cli import tune
from insgps_cli.estimators.base import Innovations
from insgps_cli.statistics import gps_summary


def test_replay_nis_is_the_replays_statistic():
    rng = np.random.default_rng(5)
    n = 400
    nu = rng.standard_normal((n, 6))
    nis = np.sum(nu ** 2, axis=1)
    acc = nis < 20.0
    re = np.zeros(n, dtype=np.int64)
    re[:3] = 1                                 # re-anchoring fixes are left out, as the replay does
    inn = Innovations(t=np.arange(n, dtype=float), nu=nu, s_diag=np.ones((n, 6)), nis=nis,
                      dof=np.full(n, 6), accepted=acc | (re > 0), reanchor=re)
    got = tune.replay_nis(inn)
    assert got == gps_summary(inn, {})["nis"]
    keep = acc & (re == 0)
    assert got["mean"] == pytest.approx(nis[keep].mean()) and got["fixes"] == int(keep.sum())
    assert tune.replay_nis(None) is None


def test_nis_penalty_is_zero_in_the_inner_half_of_the_band():
    band = {"dof": 6.0, "band_time_mean": (5.8, 6.2)}
    for x in (5.9, 6.0, 6.1):
        assert tune.nis_penalty({**band, "mean": x}) == 0.0
    # one half band (0.2) below the inner part's edge 5.9: NIS_WEIGHT
    assert tune.nis_penalty({**band, "mean": 5.7}) == pytest.approx(tune.NIS_WEIGHT)
    assert tune.nis_penalty({**band, "mean": 6.5}) == pytest.approx(tune.NIS_WEIGHT * (0.4 / 0.2) ** 2)
    assert tune.nis_penalty({**band, "mean": 3.0}) > tune.nis_penalty({**band, "mean": 5.0}) > 0
    assert tune.nis_penalty(None) == tune.NIS_WEIGHT


def test_drift_search_pools_the_schedules_as_the_replays_do(tmp_path):
    """--drift-outages: the drift the search reports is the RMS over every outage of both schedules, each the
    replay's own Table 2 figure for its schedule (pooled: the RMS of the maxima of all windows), and the NIS it
    reports is the mean of the two replays' NIS."""
    import json
    import math

    from insgps_cli.io import write_log
    from insgps_cli.sim.setup import build_generation

    log = build_generation("figure8", preset="consumer", duration=150.0, no_mag=True).generate(1).with_(truth=None)
    path = str(tmp_path / "f8")
    write_log(log, path)
    out = tmp_path / "tuned.toml"
    p = subprocess.run([sys.executable, "-m", "insgps_cli.cli", "tune", path, "-o", str(out), "--states", "15",
                        "--max-evals", "6", "--no-scan", "--outages", "40:10:50", "--drift-outages", "65:10:50",
                        "--criterion", "drift", "--nis-band", "--progress", "never"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    line = next(ln for ln in p.stdout.splitlines() if ln.startswith("drift criterion"))
    assert "2 schedules of outages: 40:10:50, 65:10:50" in line, line
    rms = float(line.split(" -> ")[1].split(" m")[0])
    nis_runs = [float(x) for x in line.split("per schedule ")[1].split(")")[0].split(", ")]
    sq, n, nis = 0.0, 0, []
    for sched in ("40:10:50", "65:10:50"):
        js = tmp_path / f"s{sched.split(':')[0]}.json"
        p = subprocess.run([sys.executable, "-m", "insgps_cli.cli", "replay", path, "--config", str(out), "-e",
                            "ekf-closed", "--gnss-outage", sched, "--no-recording", "--summary-json", str(js)],
                           capture_output=True, text=True)
        assert p.returncode == 0, p.stderr
        s = json.loads(js.read_text())["estimators"][0]
        t2 = s["outages"]["kfgins_table2"]
        sq += t2["horizontal_m"] ** 2 * t2["outages"]
        n += t2["outages"]
        nis.append(s["nis"]["mean"])
    assert f"over {n} simulated outages" in line
    assert rms == pytest.approx(math.sqrt(sq / n), abs=0.006)
    assert nis_runs == pytest.approx(nis, abs=0.006)
