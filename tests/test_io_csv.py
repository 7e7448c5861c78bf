from __future__ import annotations

import json

import numpy as np
import pytest

from insgps_cli.errors import LogError, OutputError
from insgps_cli.io import output_kind, read_log, write_log
from insgps_cli.io.csv_log import read_csv, write_csv
from insgps_cli.io.formats import csv_columns, json_schema
from insgps_cli.log import Gps, Imu, Log, Mag, Truth


def make_log(seed=1, increments=True) -> Log:
    rng = np.random.default_rng(seed)
    t = np.arange(1000) / 100.0
    n = len(t)
    gyro = rng.normal(0, 0.01, (n, 3))
    accel = np.array([0, 0, -9.8]) + rng.normal(0, 0.05, (n, 3))
    imu = Imu(t=t, gyro=gyro, accel=accel, sampling="instantaneous",
              dtheta=gyro * 0.01 if increments else None, dv=accel * 0.01 if increments else None)
    tg = np.arange(10) * 1.0
    a = rng.normal(size=(10, 3, 3))
    cov = a @ a.transpose(0, 2, 1)
    vel = rng.normal(size=(10, 3))
    vel[4] = np.nan
    gps = Gps(t=tg, lat=np.radians(47.0) + rng.normal(0, 1e-6, 10), lon=np.radians(8.0) + rng.normal(0, 1e-6, 10),
              h=400 + rng.normal(size=10), pos_cov=cov, vel=vel, vel_cov=cov * 0.01)
    mag = Mag(t=t[::4], field=rng.normal(0, 5e-5, (len(t[::4]), 3)))
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    truth = Truth(t=t, lat=np.radians(47.0) + rng.normal(0, 1e-6, n), lon=np.radians(8) + rng.normal(0, 1e-6, n),
                  h=400 + rng.normal(size=n), vel=rng.normal(size=(n, 3)), quat=q,
                  bias_accel=rng.normal(0, 1e-3, (n, 3)), bias_gyro=None)
    return Log(imu=imu, gps=gps, mag=mag, truth=truth, t0_ns=1_234_567_890_123_456_789, time_base="gps",
               meta={"scenario": "circle", "seed": 7, "lever_arm": [0.0, 0.1, -0.2]})


def _eq(a, b, tol=0.0):
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert a.shape == b.shape
    np.testing.assert_allclose(a, b, rtol=0, atol=tol, equal_nan=True)


def test_round_trip(tmp_path):
    log = make_log()
    out = tmp_path / "run"
    write_log(log, out)
    assert sorted(p.name for p in out.iterdir()) == ["gps.csv", "imu.csv", "mag.csv", "meta.json", "truth.csv"]
    back = read_log(out)
    assert back.t0_ns == log.t0_ns and back.time_base == "gps" and back.imu.sampling == "instantaneous"
    for k in ("t", "gyro", "accel", "dtheta", "dv"):
        _eq(getattr(back.imu, k), getattr(log.imu, k))         # exact: repr round trip
    for k in ("t", "h", "pos_cov", "vel", "vel_cov"):
        _eq(getattr(back.gps, k), getattr(log.gps, k))
    for k in ("lat", "lon"):
        _eq(getattr(back.gps, k), getattr(log.gps, k), 1e-15)
        _eq(getattr(back.truth, k), getattr(log.truth, k), 1e-15)
    _eq(back.mag.field, log.mag.field)
    for k in ("t", "h", "vel", "quat", "bias_accel"):
        _eq(getattr(back.truth, k), getattr(log.truth, k))
    assert back.truth.bias_gyro is None
    assert {k: v for k, v in back.meta.items() if k not in ("conversions", "streams", "format")} == log.meta


def test_header_matches_spec_and_meta_schema(tmp_path):
    out = tmp_path / "run"
    write_csv(make_log(increments=False), out)
    header = (out / "imu.csv").read_text().splitlines()[0].split(",")
    assert header == [c["name"] for c in csv_columns("imu") if c["required"]]
    gps_header = (out / "gps.csv").read_text().splitlines()[0].split(",")
    assert gps_header[:4] == ["t", "lat", "lon", "h"] and "cov_ne" in gps_header and "vel_cov_dd" in gps_header
    meta = json.loads((out / "meta.json").read_text())
    schema = json_schema("insgps.CsvMeta")
    assert set(schema["required"]) <= set(meta) and set(meta) <= set(schema["properties"])


def test_bad_value_names_file_and_line(tmp_path):
    out = tmp_path / "run"
    write_csv(make_log(), out)
    p = out / "imu.csv"
    lines = p.read_text().splitlines()
    f = lines[16].split(",")
    f[2] = "abc"                                  # gyro_y of the 16th data row = file line 17
    lines[16] = ",".join(f)
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(LogError) as ei:
        read_csv(out)
    e = ei.value
    assert e.path == str(p) and e.record == "line 17"
    assert "column gyro_y: 'abc' is not a number" in str(e)


def test_bad_header_and_missing_column(tmp_path):
    out = tmp_path / "run"
    write_csv(make_log(), out)
    p = out / "mag.csv"
    text = p.read_text()
    p.write_text(text.replace("mag_z", "mag_q", 1))
    with pytest.raises(LogError, match=r"mag.csv \(line 1\): unknown column 'mag_q'"):
        read_csv(out)
    p.write_text("t,mag_x,mag_y\n0,1,2\n")
    with pytest.raises(LogError, match="missing required column"):
        read_csv(out)
    p.write_text("t,mag_x,mag_y,mag_z\n0,1,2\n")
    with pytest.raises(LogError, match=r"line 2.*expected 4 values"):
        read_csv(out)


def test_existing_folder_needs_force(tmp_path):
    out = tmp_path / "run"
    write_csv(make_log(), out)
    with pytest.raises(OutputError, match="exists"):
        write_csv(make_log(), out)
    write_csv(make_log(seed=5), out, force=True)
    assert np.allclose(read_csv(out).imu.gyro, make_log(seed=5).imu.gyro)


def test_output_kind():
    assert output_kind("a.mcap") == "mcap"
    assert output_kind("dir/") == "csv" and output_kind("dir") == "csv" and output_kind("x.csv") == "csv"
    with pytest.raises(OutputError):
        output_kind("x.txt")


def test_read_log_unknown(tmp_path):
    (tmp_path / "d").mkdir()
    with pytest.raises(LogError, match="unrecognised"):
        read_log(tmp_path / "d")
    with pytest.raises(LogError, match="no such"):
        read_log(tmp_path / "missing.mcap")


@pytest.mark.parametrize("ext", ["", ".mcap"])
def test_log_name_is_the_path_read_and_not_written_back(tmp_path, ext):
    """Log.name (what estimator errors call the file) is the path read_log was given; a log read
    and written again does not carry the old path into the new file's metadata."""
    log = make_log()
    assert log.name == "log" and Log(imu=log.imu, meta={"source": "insgps generate"}).name == "insgps generate"
    first = write_log(log, tmp_path / f"a{ext}")
    back = read_log(first)
    assert back.name == str(first)
    second = write_log(back, tmp_path / f"b{ext}")
    files = sorted(second.iterdir()) if second.is_dir() else [second]
    assert not any(str(first).encode() in f.read_bytes() for f in files)
    assert read_log(second).name == str(second)
