"""replay --gnss-outage START:LENGTH:PERIOD --outage-passes N: N passes with the starts shifted by
PERIOD/N, every outage pooled in the KF-GINS Table 2 statistic, each pass kept apart in the
recording and the export; end to end on a generated log."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest


def _insgps(*args, cwd):
    return subprocess.run([sys.executable, "-m", "insgps_cli.cli", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True)


@pytest.fixture(scope="module")
def passes_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("passes")
    p = _insgps("generate", "circle", "--duration", "200", "--imu-rate", "50", "--seed", "4", "-o", "c.mcap", cwd=d)
    assert p.returncode == 0, p.stderr
    p = _insgps("replay", "c.mcap", "-e", "ekf-closed", "-e", "ins", "--gnss-outage", "40:15:45", "--outage-passes", "3",
                "--export", "out", "--export-format", "csv", "--summary-json", "s.json", "-o", "c.rrd", cwd=d)
    assert p.returncode == 0, p.stderr
    # the second pass on its own: --gnss-outage with the start shifted by PERIOD / 3
    q = _insgps("replay", "c.mcap", "-e", "ekf-closed", "--gnss-outage", "55:15:45", "--no-recording",
                "--summary-json", "one.json", cwd=d)
    assert q.returncode == 0, q.stderr
    return d, p.stdout, json.loads((d / "s.json").read_text()), json.loads((d / "one.json").read_text())


def test_three_passes_shifted_by_a_third_of_the_period(passes_run):
    d, out, s, _ = passes_run
    op = s["outage_passes"]
    assert op["passes"] == 3 and op["starts_s"] == [40.0, 55.0, 70.0]
    names = [e["estimator"] for e in s["estimators"]]
    assert names == ["ekf-closed.pass1", "ins.pass1", "ekf-closed.pass2", "ins.pass2", "ekf-closed.pass3", "ins.pass3"]
    starts = {e["estimator"]: [w["start"] for w in e["outages"]["windows"]] for e in s["estimators"]}
    assert starts["ekf-closed.pass1"] == [40.0, 85.0, 130.0, 175.0]
    assert starts["ekf-closed.pass2"] == [55.0, 100.0, 145.0, 190.0]
    assert starts["ekf-closed.pass3"] == [70.0, 115.0, 160.0]
    assert [e["pass"] for e in s["estimators"]] == [1, 1, 2, 2, 3, 3]
    assert "pass 2 of 3" in out and "== pooled over 3 outage passes" in out


def test_pooled_statistic_is_over_every_outage_of_every_pass(passes_run):
    _, _, s, _ = passes_run
    for n in ("ekf-closed", "ins"):
        rows = [w for e in s["estimators"] if e["estimator"].startswith(n + ".") for w in e["outages"]["windows"]]
        assert len(rows) == 4 + 4 + 3
        t = s["outage_passes"]["pooled"][n]
        # the window that reaches the end of the log is cut short: flagged and left out of the RMS
        assert [r["start"] for r in rows if r["cut_short"]] == [190.0]
        assert t["outages"] == 10 and t["cut_short"] == 1
        rows = [r for r in rows if not r["cut_short"]]
        rms = {k: math.sqrt(sum(r[k] ** 2 for r in rows) / len(rows))
               for k in ("max_north", "max_east", "max_horizontal", "max_height", "max_yaw")}
        assert t["north_m"] == pytest.approx(rms["max_north"], rel=1e-12)
        assert t["east_m"] == pytest.approx(rms["max_east"], rel=1e-12)
        assert t["horizontal_m"] == pytest.approx(rms["max_horizontal"], rel=1e-12)
        assert t["height_m"] == pytest.approx(rms["max_height"], rel=1e-12)
        assert t["yaw_deg"] == pytest.approx(rms["max_yaw"], rel=1e-12)
        assert t["3d_m"] == pytest.approx(math.hypot(rms["max_horizontal"], rms["max_height"]), rel=1e-12)


def test_a_pass_equals_its_schedule_run_alone(passes_run):
    _, _, s, one = passes_run
    p2 = next(e for e in s["estimators"] if e["estimator"] == "ekf-closed.pass2")
    alone = one["estimators"][0]
    assert p2["outages"]["windows"] == alone["outages"]["windows"]
    assert p2["errors"]["position_m"]["N"]["rms"] == alone["errors"]["position_m"]["N"]["rms"]
    assert p2["gps"] == alone["gps"]


def test_recording_and_export_keep_the_passes_apart(passes_run):
    from insgps_cli.recording import read_scalar_series

    d, _, s, _ = passes_run
    files = sorted(p.name for p in (d / "out").iterdir())
    assert files == [f"{n}.pass{k}.csv" for n in ("ekf-closed", "ins") for k in (1, 2, 3)]
    series = read_scalar_series(str(d / "c.rrd"))
    for k in (1, 2, 3):
        assert any(e.startswith(f"/error/ekf-closed.pass{k}/position") for e in series), sorted(series)[:20]
    # the exports differ where the passes' outages differ: pass 1 coasts over [40, 55), pass 2 does not
    import csv

    def pos_at(path, t_want):
        with open(path) as f:
            rows = [r for r in csv.reader(f) if r and not r[0].startswith("#")]
        rows = rows[1:]                                   # after the header line
        t = np.array([float(r[0]) for r in rows])
        k = int(np.argmin(np.abs(t - t_want)))
        return rows[k]

    a = pos_at(d / "out" / "ekf-closed.pass1.csv", 54.0)
    b = pos_at(d / "out" / "ekf-closed.pass2.csv", 54.0)
    assert a != b


def test_passes_need_a_period(tmp_path):
    p = _insgps("replay", "nothing.mcap", "--gnss-outage", "40:15", "--outage-passes", "3", cwd=tmp_path)
    assert p.returncode == 2 and "--outage-passes" in p.stderr and "Traceback" not in p.stderr
    p = _insgps("replay", "nothing.mcap", "--outage-passes", "0", cwd=tmp_path)
    assert p.returncode == 2 and "--outage-passes" in p.stderr
