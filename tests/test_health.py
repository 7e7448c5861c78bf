"""The result check estimator-diverged (insgps_cli/health.py): a replay whose estimator no longer
follows the GNSS ends with exit 3 and one line, after every output is written; --accept
estimator-diverged makes it a warning; a healthy run is untouched."""

from __future__ import annotations

import json

import numpy as np
import pytest

from insgps_cli.estimators.base import Innovations
from insgps_cli.health import MAX_FINAL_REJECTED_S, diverged, final_rejected_run

from test_cli import run, run_many


def _inn(t, accepted, nis=None):
    t = np.asarray(t, float)
    m = len(t)
    nis = np.full(m, 5.0) if nis is None else np.asarray(nis, float)
    return Innovations(t=t, nu=np.zeros((m, 6)), s_diag=np.ones((m, 6)), nis=nis, dof=np.full(m, 6),
                       accepted=np.asarray(accepted, bool))


def test_final_rejected_run():
    acc = [True] * 5 + [False, True] + [False] * 4
    r = final_rejected_run(_inn(np.arange(11.0), acc))
    assert r == {"fixes": 4, "from_t": 7.0, "to_t": 10.0}
    assert final_rejected_run(_inn(np.arange(3.0), [False, False, True])) is None
    # a fix without a NIS (not considered) is skipped, not counted as used
    nis = [5.0, 5.0, np.nan, 99.0]
    assert final_rejected_run(_inn(np.arange(4.0), [True, False, True, False], nis)) == \
        {"fixes": 2, "from_t": 1.0, "to_t": 3.0}
    assert final_rejected_run(_inn([], [])) is None


def _summary(used, rejected, tail=None, name="ekf-open"):
    return {"estimator": name, "gps": {"used": used, "rejected": rejected, "final_rejected": tail},
            "nis": {"excluded_mean": 123.0}}


def test_thresholds():
    assert diverged(_summary(40, 60)) is not None                       # most fixes rejected
    assert diverged(_summary(60, 40)) is None                           # 40 %: not by the fraction
    assert diverged(_summary(2, 9)) is None                             # fewer than 10 rejected: not judged
    tail = {"fixes": 30, "from_t": 100.0, "to_t": 100.0 + MAX_FINAL_REJECTED_S}
    m = diverged(_summary(900, 30, tail, "ekf-closed"))                 # 3 %, but the whole last minute
    assert m is not None and "every fix from t=100.0 s" in m and "ekf-open" not in m
    short = dict(tail, to_t=100.0 + MAX_FINAL_REJECTED_S - 1)
    assert diverged(_summary(900, 30, short, "ekf-closed")) is None
    assert diverged({"estimator": "ins"}) is None                       # no GNSS updates: nothing to judge
    assert "use ekf-closed" in diverged(_summary(10, 90, name="ekf-open.pass2"))


@pytest.fixture(scope="module")
def thesis(tmp_path_factory):
    """The thesis circle (SPEC §7.4 biases), 200 s: its open loop diverges (117 of 200 fixes rejected on
    seed 1), its closed loop does not (0 rejected)."""
    d = tmp_path_factory.mktemp("health")
    code, _out, err = run("generate", "circle", "--preset", "thesis", "--duration", "200", "-o", str(d / "th.mcap"),
                          cwd=d)
    assert code == 0, err
    return d


def test_diverged_run_exits_3_after_writing_its_outputs(thesis):
    d = thesis
    (bad, acc, good) = run_many([
        (("replay", "th.mcap", "--preset", "thesis", "-e", "ekf-closed", "-e", "ekf-open", "-o", "a.rrd",
          "--summary-json", "a.json"), d),
        (("replay", "th.mcap", "--preset", "thesis", "-e", "ekf-open", "--accept", "estimator-diverged",
          "--no-recording"), d),
        (("replay", "th.mcap", "--preset", "thesis", "-e", "ekf-closed", "--no-recording"), d)])
    code, out, err = bad
    assert code == 3, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("insgps: error: th.mcap: ekf-open diverged: ") and "rejected by the χ² gate" in last
    assert last.endswith("[check estimator-diverged; to exit 0 anyway: --accept estimator-diverged]")
    assert "Traceback" not in err and "ekf-closed diverged" not in err
    # everything was written before the error: the recording, the summary (which names it), the table
    assert (d / "a.rrd").stat().st_size > 0 and "== ekf-open" in out and "== ekf-closed" in out
    s = json.loads((d / "a.json").read_text())
    assert len(s["diverged"]) == 1 and s["diverged"][0].startswith("ekf-open diverged")
    g = next(e for e in s["estimators"] if e["estimator"] == "ekf-open")["gps"]
    assert g["rejected"] > g["used"] and g["final_rejected"]["fixes"] >= 10
    code, out, err = acc
    assert code == 0, err
    assert "insgps: warning: th.mcap: ekf-open diverged" in err and "(accepted with --accept estimator-diverged)" in err
    code, out, err = good
    assert code == 0 and "diverged" not in err, err
