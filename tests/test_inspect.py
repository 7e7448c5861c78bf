"""`insgps inspect LOG`: text and --json reports on generated MCAP / CSV logs, a faulty log (check
errors listed, exit 0), damaged and missing files (one-line error, exit 3)."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from insgps_cli.cli import main
from insgps_cli.io.csv_log import write_csv
from insgps_cli.sim import gnss, sensors
from insgps_cli.sim.generate import generate
from insgps_cli.sim.trajectory import scenario


def run(*args):
    r = CliRunner().invoke(main, [str(a) for a in args])
    assert "Traceback" not in r.output
    return r


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("inspect")
    for out in ("x.mcap", "x"):
        r = run("generate", "circle", "--duration", "30", "-o", d / out)
        assert r.exit_code == 0, r.output
    return d


def _faulty(folder):
    """A CSV log with accel in g, FLU axes, NaN rows, no GPS covariance and a latitude out of range."""
    log = generate(scenario("figure8", duration=60.0), imu_rate=100.0, imu_spec=sensors.get_preset("tactical"),
                   preset_name="tactical", gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic",
                   mag_spec=None, seed=4)
    i = log.imu
    flu = np.array([1.0, -1.0, -1.0])
    acc = i.accel / 9.80665 * flu
    acc[200:230] = np.nan
    imu = dataclasses.replace(i, accel=acc, gyro=i.gyro * flu, dtheta=None, dv=None)
    lat = log.gps.lat.copy()
    lat[12] = math.radians(123.0)
    gps = dataclasses.replace(log.gps, lat=lat, pos_cov=None)
    write_csv(log.with_(imu=imu, gps=gps, truth=None, t0_ns=1_400_000_000_000_000_000, time_base="gps"), folder)
    return folder


def test_inspect_mcap_text(logs):
    r = run("inspect", logs / "x.mcap")
    assert r.exit_code == 0, r.output
    out = r.stdout
    for needle in ("x.mcap  (mcap", "time", "relative", "channels", "replay uses", "3001 samples", "100.0 Hz",
                   "31 fixes", "covariance: all 31; velocity: all 31", "FLU -> FRD", "gravity", "warnings (0)",
                   "errors (0)"):
        assert needle in out, (needle, out)
    # aligned columns: the channel table's rows have the count column end at the same place
    lines = out.splitlines()
    k = lines.index(next(ln for ln in lines if ln.startswith("channels")))
    header = lines[k + 1]
    end = header.index("count") + len("count")
    rows = lines[k + 2:lines.index("", k)]
    assert len(rows) >= 4
    for row in rows:
        if not row.startswith("    "):                 # not a note line
            assert (row[end - 1].isdigit() or row[end - 1] == "-") and row[end] == " ", (header, row)


def test_inspect_csv_json(logs):
    r = run("inspect", logs / "x", "--json")
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout)
    assert rep["format"] == "csv" and rep["streams_from"] == "reader"
    assert [s["source"] for s in rep["streams"]] == ["imu.csv", "gps.csv", "mag.csv", "truth.csv"]
    imu = rep["streams"][0]
    assert imu["count"] == 3001 and imu["role"] == "imu" and abs(imu["rate_hz"] - 100.0) < 1e-9
    assert imu["t_first"] == 0.0 and imu["t_last"] == 30.0 and imu["gaps"] == 0
    rp = rep["replay"]
    assert rp["imu"]["count"] == 3001 and rp["imu"]["sampling"] == "average" and rp["imu"]["increments"]
    assert rp["gps"]["count"] == 31 and rp["gps"]["position_covariance_rows"] == 31 and rp["gps"]["velocity_rows"] == 31
    assert rp["truth"]["count"] == 3001 and rp["mag"]["count"] == 3001
    assert rep["time"]["base"] == "relative" and rep["time"]["start_utc"] is None
    assert rep["warnings"] == [] and rep["errors"] == [] and rep["usable"] is True
    assert abs(rep["checks"]["gravity"]["ratio"] - 1) < 0.05
    assert rep["conversions"] == ["CSV: lat/lon deg -> rad"]
    # the text report says the same
    t = run("inspect", logs / "x").stdout
    assert "imu.csv" in t and "insgps-csv imu" in t and "3001" in t


def test_inspect_faulty_log_lists_errors_and_exits_0(tmp_path):
    folder = _faulty(tmp_path / "bad")
    r = run("inspect", folder, "--json")
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout)
    # confident diagnoses are errors (issue 16): units of g, z up, the latitude; the rest warnings
    assert rep["usable"] is False and rep["error_codes"] == ["accel-units", "accel-z-up", "gps-lat-range"]
    assert "latitude 123 deg out of range" in rep["errors"][2]
    assert {"imu-nan", "gps-no-cov"} <= set(rep["warning_codes"])
    assert rep["check_status"]["accel-units"] == "error" and rep["check_status"]["imu-nan"] == "warning"
    assert rep["check_status"]["gps-jumps"] == "ok"
    t = rep["time"]
    assert t["base"] == "gps" and t["gps_week"] == 2314 and t["start_gpst"] == "2024-05-17 16:53:20.000 GPST"
    assert t["start_utc"] == "2024-05-17 16:53:02.000 UTC"           # GPST - UTC = 18 s in 2024
    r = run("inspect", folder)
    assert r.exit_code == 0
    assert "errors (3): replay would stop here" in r.stdout and "units of g" in r.stdout
    assert "accel-units (error)" in r.stdout
    assert "2024-05-17 16:53:02.000 UTC = 2024-05-17 16:53:20.000 GPST" in r.stdout
    # replay stops at the first error, one line, exit 3; accepting the IMU checks reaches the GPS one
    r = run("replay", folder, "--no-recording", "-e", "ins")
    assert r.exit_code == 3
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"insgps: error: {folder}: IMU (imu.csv): mean |specific force|"), lines
    assert "--accept accel-units]" in lines[0]
    r = run("replay", folder, "--no-recording", "-e", "ins", "--accept", "accel-units", "--accept", "accel-z-up")
    assert r.exit_code == 3
    lines = [x for x in r.stderr.strip().splitlines() if "error:" in x]
    assert len(lines) == 1 and lines[0].startswith(f"insgps: error: {folder} (GPS fix 13, t = 12.000 s): GPS (gps.csv): "
                                                   "latitude 123 deg out of range"), lines


def test_inspect_damaged_and_missing_files(tmp_path, logs):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an MCAP file\n")
    for path, needle in ((junk, "not an MCAP file"), (tmp_path / "missing.mcap", "no such file")):
        r = run("inspect", path)
        assert r.exit_code == 3, r.output
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("insgps: error: ") and needle in lines[0]
        assert r.stdout == ""
    # a truncated MCAP: recovered with a warning (exit 0) or refused in one line (exit 3)
    data = (logs / "x.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    r = run("inspect", cut, "--json")
    if r.exit_code == 0:
        rep = json.loads(r.stdout)
        assert rep["warnings"] and rep["replay"]["imu"]["count"] > 0
    else:
        assert r.exit_code == 3 and len(r.stderr.strip().splitlines()) == 1


def test_inspect_unix_time_base(tmp_path):
    log = generate(scenario("static", duration=5.0), imu_rate=50.0, imu_spec=sensors.get_preset("tactical"),
                   preset_name="tactical", gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic",
                   mag_spec=None, seed=1, t0_ns=1_700_000_000_123_000_000)
    write_csv(log.with_(time_base="unix"), tmp_path / "u")
    rep = json.loads(run("inspect", tmp_path / "u", "--json").stdout)
    t = rep["time"]
    assert t["start_utc"] == "2023-11-14 22:13:20.123 UTC" and t["start_gpst"] == "2023-11-14 22:13:38.123 GPST"
    assert t["gps_week"] == 2288 and abs(t["gps_sow"] - 252818.123) < 1e-6


def test_inspect_reader_option_not_applicable(logs):
    r = run("inspect", logs / "x", "--imu-frame", "flu")
    assert r.exit_code == 2 and "--imu-frame does not apply to csv logs" in r.stderr


def test_inspect_help_is_cheap():
    """The inspect module imports click only at module level (insgps --help stays fast)."""
    code = ("import sys; import insgps_cli.cli_inspect; "
            "print(any(m in sys.modules for m in ('numpy', 'scipy', 'mcap', 'rerun')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"
