"""What the recording shows a user (issue 21): opens on Errors (truth) or Innovations (none), held-back
fixes and the drift per outage, bias ±3σ envelopes, yaw unwrapped for display, legends, error-view
ranges the viewer labels, the size announced with the option that shrinks it. Values are checked
against what the pipeline's own export and summary hold (independent writers of the same run) and
against the log the fixes were held back from."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from test_export import _make_log  # noqa: E402

from insgps_cli import recording


def _insgps(*args, cwd):
    env = {**os.environ, "INSGPS_PROGRESS": "0"}
    return subprocess.run([sys.executable, "-m", "insgps_cli.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env=env, timeout=900)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    from insgps_cli.io import write_log

    d = tmp_path_factory.mktemp("rec")
    log = _make_log(duration=40.0)
    write_log(log, d / "log.mcap")
    p = _insgps("replay", d / "log.mcap", "-e", "ekf-closed", "--gnss-outage", "10:6:15", "-o", d / "r.rrd",
                "--export", d / "out", "--export-format", "csv", "--summary-json", d / "s.json",
                "--max-plot-rate", "0", cwd=d)
    assert p.returncode == 0, p.stderr
    return d, log, p, recording.read_scalar_series(d / "r.rrd")


def _static_text(path, entity):
    from rerun.chunk import RrdReader

    for ch in RrdReader(str(path)).stream().filter(content=entity, is_static=True):
        rb = ch.to_record_batch()
        if "TextDocument:text" in rb.schema.names:
            v = rb.column(rb.schema.names.index("TextDocument:text")).to_pylist()[0]
            return "".join(v) if isinstance(v, list) else v
    raise KeyError(entity)


def test_size_announced_with_the_option(run):
    d, _, p, _ = run
    mb = os.path.getsize(d / "r.rrd") / 1e6
    assert f"wrote {d / 'r.rrd'}  ({mb:.1f} MB, plots at the full rate: --max-plot-rate 50 makes it smaller" in p.stdout
    assert "plots at <= 50 Hz: --max-plot-rate 10" in recording_note(5e6, 50.0)


def recording_note(n, rate):
    from insgps_cli.pipeline import recording_size_note

    return recording_size_note(int(n), rate)


def test_held_back_fixes_are_the_removed_ones(run):
    d, log, _, s = run
    from insgps_cli.outages import outage_windows, remove_gps

    _, held = remove_gps(log, outage_windows(10.0, 6.0, 15.0, float(log.imu.t[-1])))
    t, north = s["/held_back/position/north"]
    np.testing.assert_array_equal(t, np.round(held.t * 1e9).astype(np.int64))
    # North of the held-back fix in the tangent plane at the reference point (first truth sample),
    # to second order (independent of the ECEF route of the recording): the meridian arc plus the
    # convergence of the meridians, E² tan(lat0) / (2 R_N)
    from insgps_cli.earth import radii

    lat0, lon0, h0 = (float(x[0]) for x in (log.truth.lat, log.truth.lon, log.truth.h))
    rm, rn = radii(lat0)
    east = (held.lon - lon0) * np.cos(lat0) * (rn + h0)
    approx = (held.lat - lat0) * (rm + h0) + east ** 2 * np.tan(lat0) / (2 * rn)
    np.testing.assert_allclose(north[:, 0], approx, atol=0.5)


def test_drift_per_outage_matches_the_summary(run):
    d, _, _, s = run
    summ = json.loads((d / "s.json").read_text())
    wins = summ["estimators"][0]["outages"]["windows"]
    t, hz = s["/outage/ekf-closed/horizontal"]
    tt = t / 1e9
    for w in wins:
        m = (tt >= w["start"]) & (tt < w["end"])
        assert m.any()
        assert float(np.max(hz[m, 0])) == pytest.approx(w["max_horizontal"], rel=1e-9, abs=1e-9)
    inside = np.zeros(len(tt), bool)
    for w in wins:
        inside |= (tt >= w["start"]) & (tt < w["end"])
    assert inside.all()                      # nothing outside the windows


def test_bias_sigma_envelope_is_the_exports(run):
    d, _, _, s = run
    from insgps_cli.io.reference import read_export_csv  # noqa: F401  (the column names below are the spec's)

    import csv

    rows = [r for r in csv.reader(ln for ln in open(d / "out" / "ekf-closed.csv") if not ln.startswith("#"))]
    head, body = rows[0], np.array(rows[1:], dtype=float)
    col = {n: body[:, i] for i, n in enumerate(head)}
    t, v = s["/bias_sigma/gyro/y/ekf-closed"]
    est, sig = col["bias_gyro_y"], col["sigma_bias_gyro_y"]              # deg/h
    np.testing.assert_allclose(v[:, 0], est + 3 * sig, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(v[:, 1], est - 3 * sig, rtol=1e-9, atol=1e-9)


def test_yaw_unwrapped_for_display():
    """A heading through ±180 deg: continuous in the display, equal to the wrapped one mod 360; the
    recording writer unwraps it chunk by chunk (the unwrapping carried across the parts)."""
    y = np.linspace(150.0, 560.0, 200)
    wrapped = (y + 180.0) % 360.0 - 180.0
    other = wrapped + 0.5 - 360.0 * (wrapped > 170)          # a second source starting a turn away
    plot = recording._Plot("attitude")
    out = {}
    for n, v in (("truth", wrapped), ("est", other)):
        m = plot.add_member(n, n, [0, 0, 0], 1.0, None)
        v3 = np.column_stack([np.zeros(200), np.zeros(200), v])
        out[n] = np.concatenate([recording.RecordingWriter._unwrap_yaw(plot, m, v3[a:a + 37])[:, 2]
                                 for a in range(0, 200, 37)])
    np.testing.assert_allclose(out["truth"], y, atol=1e-9)
    np.testing.assert_allclose(out["est"], y + 0.5, atol=1e-9)


def test_opens_on_the_answer():
    bp = recording.make_blueprint(["a"], error_names=["a"], innov_names=["a"])
    tabs = bp.root_container
    assert [c.name for c in tabs.contents][tabs.active_tab] == "Errors"
    bp = recording.make_blueprint(["a"], innov_names=["a"], has_truth=False)
    assert [c.name for c in bp.root_container.contents][bp.root_container.active_tab] == "Innovations"


def test_error_views_three_panels_with_labelled_ranges():
    bp = recording.make_blueprint(["a"], error_names=["a"], error_ranges={"a": {"position": [6.2, 0.3, 40.0]}})
    errors = next(c for c in bp.root_container.contents if c.name == "Errors")
    per = errors.contents[0]
    assert [c.name for c in per.contents] == ["Position", "Velocity", "Attitude"]
    assert all(len(c.contents) == 3 for c in per.contents)
    assert [recording.nice_half_range(x) for x in (6.2, 0.3, 40.0, 1.0, 0.0042)] == [10.0, 0.5, 50.0, 1.0, 0.005]


def test_legend_and_scale(run):
    d, *_ = run
    text = _static_text(d / "r.rrd", "/legend")
    assert "blue line: ekf-closed" in text and "held back" in text and "grey line: truth" in text
    # the viewer's font (Inter) has no emoji: a missing glyph panics the viewer
    assert all(ord(ch) < 0x2000 for ch in text), [ch for ch in text if ord(ch) >= 0x2000]
    assert recording._scale_length(900.0) == 100.0 and recording._scale_length(45000.0) == 5000.0


def test_no_truth_opens_on_innovations_and_drift_on_fixes(tmp_path):
    from insgps_cli.io import write_log

    write_log(_make_log(duration=40.0).with_(truth=None), tmp_path / "log.mcap")
    p = _insgps("replay", tmp_path / "log.mcap", "-e", "ekf-closed", "--init", "gps", "--gnss-outage", "15:6",
                "-o", tmp_path / "r.rrd", "--summary-json", tmp_path / "s.json", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    s = recording.read_scalar_series(tmp_path / "r.rrd")
    t, hz = s["/outage/ekf-closed/horizontal"]
    w = json.loads((tmp_path / "s.json").read_text())["estimators"][0]["outages"]
    assert w["reference"] == "held-back GPS fixes"
    # against the held-back fixes: one value per held-back fix in the window, the max near the summary's
    # (the recording interpolates the display-rate solution at the fixes)
    assert len(t) == len(s["/held_back/position/north"][0])
    assert float(hz[:, 0].max()) == pytest.approx(w["windows"][0]["max_horizontal"], rel=0.05, abs=0.05)
    assert not any(k.startswith("/error/") for k in s)
