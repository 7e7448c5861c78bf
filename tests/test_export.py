"""Solution export (insgps_cli/export.py, formats/csv/export.json, formats/export.md): files valid
against the spec, lossless values, exact times on every time base, Parquet == CSV, and the
replay --export wiring (outputs checked before the run, --force)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from insgps_cli import export as ex
from insgps_cli import metrics, rotation
from insgps_cli.errors import OutputError
from insgps_cli.io.formats import csv_columns
from insgps_cli.io.reference import read_export_csv, read_export_parquet, read_reference

pa = pytest.importorskip("pyarrow")
import pyarrow.parquet as pq  # noqa: E402


# ------------------------------------------------------------------------------------------------
def _make_log(duration=20.0, t0_ns=0, time_base="relative", with_mag=False):
    import dataclasses

    from insgps_cli.sim import gnss, sensors
    from insgps_cli.sim.generate import generate
    from insgps_cli.sim.trajectory import scenario

    mag = dataclasses.replace(gnss.get_mag_preset("thesis"), rate=50.0) if with_mag else None
    log = generate(scenario("circle", duration=duration), imu_rate=50, imu_spec=sensors.get_preset("tactical"),
                   preset_name="tactical", gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic",
                   mag_spec=mag, seed=3)
    return log.with_(t0_ns=t0_ns, time_base=time_base)


def _run(log, name):
    from insgps_cli import config
    from insgps_cli.estimators import get
    from insgps_cli.estimators.init import initial_state
    from insgps_cli.sim.generate import physical_tuning

    cfg = config.to_si(config.resolve(None, {}, None, physical_tuning(log.meta, log.imu))[0])
    return get(name)(log, cfg, initial_state(log, cfg, "truth"), name)


@pytest.fixture(scope="module")
def run_relative():
    log = _make_log()
    return log, _run(log, "ekf-closed")


def _read_text(p: Path):
    lines = p.read_text().splitlines()
    comments = [ln for ln in lines if ln.startswith("#")]
    body = [ln for ln in lines if not ln.startswith("#")]
    return comments, body[0].split(","), [ln.split(",") for ln in body[1:]]


# ------------------------------------------------------------------------------------------------
def test_spec_is_well_formed():
    spec = ex.spec()
    names = [c["name"] for c in spec["columns"]]
    assert len(names) == len(set(names))
    assert names[0] == "time"
    for c in spec["columns"]:
        assert set(c) >= {"name", "unit", "description", "required", "group"} and c["unit"] and c["description"]
    # the generic loader of formats/csv/*.json reads it too
    assert [c["name"] for c in csv_columns("export")] == names
    # a group is required or optional as a whole
    for g, members in ex.groups().items():
        req = {c["required"] for c in spec["columns"] if c["group"] == g}
        assert len(req) == 1, g
    units = {c["name"]: c["unit"] for c in spec["columns"]}
    assert units["lat"] == "deg" and units["roll"] == "deg" and units["h"] == "m" and units["v_N"] == "m/s"
    assert units["bias_gyro_x"] == "deg/h" and units["sigma_yaw"] == "deg"


def test_csv_valid_against_spec_and_lossless(run_relative, tmp_path):
    log, res = run_relative
    ex.check_export_dir(tmp_path / "out", [res.name], "both", False)
    paths = ex.export_result(res, log, tmp_path / "out", "both")
    assert [p.name for p in paths] == ["ekf-closed.csv", "ekf-closed.parquet"]
    comments, header, rows = _read_text(paths[0])
    # header line: the JSON object with time base and origin
    assert comments[0].startswith(ex.HEADER_PREFIX)
    md = json.loads(comments[0][len(ex.HEADER_PREFIX):])
    assert md["format"] == "insgps-export" and md["estimator"] == "ekf-closed"
    assert md["time_base"] == "relative" and md["t0_ns"] == 0 and md["time_origin"]
    # columns: every one in the spec, in spec order, required ones present, groups whole
    spec = ex.spec()["columns"]
    order = [c["name"] for c in spec]
    assert header == [n for n in order if n in header]
    assert all(c["name"] in header for c in spec if c["required"])
    for g, members in ex.groups().items():
        assert all(m in header for m in members) or not any(m in header for m in members), g
    # the (15-state) EKF has every group but those of the 21/27-state filters (tests/test_imu_states.py)
    imu_groups = {"scale_factor", "sigma_scale_factor", "misalignment", "sigma_misalignment"}
    assert all(c["name"] in header for c in spec if c["group"] not in imu_groups)
    assert len(rows) == len(res.t) and all(len(r) == len(header) for r in rows)
    # values: the float64 of each field is exactly the Result's number (lossless text)
    col = {h: np.array([float(r[j]) for r in rows]) for j, h in enumerate(header)}
    np.testing.assert_array_equal(col["lat"], np.degrees(res.lat))
    np.testing.assert_array_equal(col["lon"], np.degrees(res.lon))
    np.testing.assert_array_equal(col["h"], res.h)
    np.testing.assert_array_equal(np.column_stack([col["v_N"], col["v_E"], col["v_D"]]), res.vel)
    np.testing.assert_array_equal(np.column_stack([col[f"q{a}"] for a in "wxyz"]), res.quat)
    r, p, y = rotation.quat_to_euler(res.quat)
    np.testing.assert_array_equal(col["yaw"], np.degrees(y))
    np.testing.assert_array_equal(col["sigma_N"], res.sigma[:, 0])
    np.testing.assert_array_equal(col["sigma_v_D"], res.sigma[:, 5])
    se = np.degrees(metrics._sigma_euler(p, y, res.cov_att, np.ones(len(res.t), bool)))
    np.testing.assert_array_equal(np.column_stack([col["sigma_roll"], col["sigma_pitch"], col["sigma_yaw"]]), se)
    np.testing.assert_array_equal(col["bias_accel_y"], res.bias_accel[:, 1])
    np.testing.assert_allclose(col["bias_gyro_z"], np.degrees(res.bias_gyro[:, 2]) * 3600, rtol=1e-15)
    np.testing.assert_allclose(col["sigma_bias_gyro_x"], np.degrees(res.sigma[:, 12]) * 3600, rtol=1e-15)
    # time: the exact decimal of the nanosecond count
    ns = np.rint(res.t * 1e9).astype(np.int64)
    assert [r[0] for r in rows[:3]] == ex.ns_to_decimal(ns[:3])
    assert rows[1][0] == "0.02"        # 50 Hz, relative origin 0


def test_parquet_reads_back_identically(run_relative, tmp_path):
    log, res = run_relative
    paths = ex.export_result(res, log, tmp_path, "both")
    a, b = read_export_csv(paths[0]), read_export_parquet(paths[1])
    for k in a.ARRAYS:
        va, vb = getattr(a, k), getattr(b, k)
        assert (va is None) == (vb is None), k
        if va is not None:
            np.testing.assert_array_equal(va, vb, err_msg=k)
    assert (a.t0_ns, a.time_base, a.kind) == (b.t0_ns, b.time_base, b.kind)
    np.testing.assert_array_equal(a.quat, res.quat)
    np.testing.assert_array_equal(a.vel, res.vel)
    np.testing.assert_allclose(a.t, res.t, rtol=0, atol=1e-12)
    # the Parquet file carries the same columns (float64) and the header JSON
    t = pq.read_table(paths[1])
    assert t.column_names == _read_text(paths[0])[1]
    assert all(f.type == pa.float64() for f in t.schema)
    md = json.loads(t.schema.metadata[ex.PARQUET_META_KEY])
    assert md["estimator"] == "ekf-closed" and md["time_base"] == "relative"


@pytest.mark.parametrize("base,t0", [("unix", 1_700_000_000_123_456_789), ("gps", 1_400_000_000_987_654_321),
                                     ("gps_sow", 345_600_000_000_001)])
def test_absolute_time_bases(base, t0, tmp_path):
    log = _make_log(duration=4.0, t0_ns=t0, time_base=base)
    res = _run(log, "ins")
    p_csv, p_pq = ex.export_result(res, log, tmp_path, "both")
    comments, header, rows = _read_text(p_csv)
    md = json.loads(comments[0][len(ex.HEADER_PREFIX):])
    assert md["time_base"] == base and md["t0_ns"] == t0
    ns = t0 + np.rint(res.t * 1e9).astype(np.int64)
    # CSV: exact to the nanosecond
    for k in (0, 1, len(rows) - 1):
        s = rows[k][0]
        whole, frac = s.split(".")
        assert int(whole) * 10**9 + int(frac.ljust(9, "0")) == int(ns[k])
    a = read_export_csv(p_csv)
    assert a.time_base == base and a.t0_ns == t0
    np.testing.assert_allclose(a.t, res.t, rtol=0, atol=1e-9)
    # Parquet: nearest float64 of the same instant (about 2e-7 s at 1.7e9 s)
    b = read_export_parquet(p_pq)
    np.testing.assert_allclose(b.t, res.t, rtol=0, atol=1e-6)
    assert pq.read_table(p_pq).column("time").to_numpy()[0] == float(rows[0][0])


def test_time_decimal_exact():
    ns = np.array([0, 1, -1, 10**9, -1_500_000_000, 1_700_000_000_123_456_789, 20_000_000], dtype=np.int64)
    assert ex.ns_to_decimal(ns) == ["0.0", "0.000000001", "-0.000000001", "1.0", "-1.5", "1700000000.123456789",
                                    "0.02"]
    assert ex.ns_to_seconds(ns).tolist() == [float(s) for s in ex.ns_to_decimal(ns)]
    # random instants against Python's exact decimals: the same value, trailing zeros trimmed
    from decimal import Decimal

    rng = np.random.default_rng(3)
    ns = np.concatenate([rng.integers(-2 ** 62, 2 ** 62, 3000), rng.integers(-10 ** 10, 10 ** 10, 3000),
                         rng.integers(0, 10 ** 6, 3000) * 10 ** 3])
    for n, txt in zip(ns.tolist(), ex.ns_to_decimal(ns)):
        assert Decimal(txt) == Decimal(n).scaleb(-9), (n, txt)
        frac = txt.split(".")[1]
        assert 1 <= len(frac) <= 9 and (frac == "0" or not frac.endswith("0")), txt


def test_float_text_lossless(tmp_path):
    rng = np.random.default_rng(5)
    n = 2000
    vals = np.concatenate([rng.standard_normal(n) * 10.0 ** rng.integers(-300, 300, n),
                           [0.1, 1 / 3, -0.0, 5e-324, 1.7976931348623157e308, np.nan, np.inf, -np.inf]])
    cols = {c: vals for c in ex.column_names()[1:]}
    ns = np.arange(len(vals), dtype=np.int64) * 10_000_000
    md = {"format": "insgps-export", "version": 1, "estimator": "x", "time_base": "relative", "t0_ns": 0}
    p = ex.write_csv_file(tmp_path / "x.csv", md, ns, cols)
    _c, header, rows = _read_text(p)
    back = np.array([[float(v) for v in r[1:]] for r in rows])
    np.testing.assert_array_equal(back, np.column_stack(list(cols.values())))     # NaN == NaN here
    assert np.signbit(back[n + 2, 0])
    # both readers of the export (pyarrow's and the plain-text fallback) give the same float64s
    from insgps_cli.io import reference as R

    fast = R._read_body_arrow(p, 3, header)
    slow = R._read_body_text(p, 3, header)
    assert fast is not None
    for j, h in enumerate(header):
        if h != "time":
            np.testing.assert_array_equal(fast[0][h], back[:, j - 1], err_msg=h)
            np.testing.assert_array_equal(slow[0][h], back[:, j - 1], err_msg=h)
    np.testing.assert_array_equal(R._exact_ns(fast[1]), ns)
    np.testing.assert_array_equal(R._exact_ns(slow[1]), ns)
    # the numpy fallback (no pyarrow) writes the same numbers
    txt = ex._csv_bytes_numpy(["time", *cols], ex.ns_to_decimal(ns), cols).splitlines()
    back2 = np.array([[float(v) for v in ln.split(",")[1:]] for ln in txt[1:]])
    np.testing.assert_array_equal(back2, back)


def test_observer_exports_required_groups_only(tmp_path):
    log = _make_log(duration=4.0, with_mag=True)
    res = _run(log, "ogg")
    (p,) = ex.export_result(res, log, tmp_path, "csv")
    comments, header, _rows = _read_text(p)
    assert header == [c["name"] for c in ex.spec()["columns"] if c["required"]]
    md = json.loads(comments[0][len(ex.HEADER_PREFIX):])
    assert md["position_estimated"] is False
    ref = read_reference(p)
    assert ref.sigma_pos is None and ref.bias_accel is None and ref.kind == "insgps export (ogg)"


def test_check_export_dir(tmp_path):
    with pytest.raises(OutputError, match="does not exist"):
        ex.check_export_dir(tmp_path / "nope" / "out", ["ins"], "csv", False)
    (tmp_path / "afile").write_text("x")
    with pytest.raises(OutputError, match="not a folder"):
        ex.check_export_dir(tmp_path / "afile", ["ins"], "csv", False)
    d = tmp_path / "out"
    targets = ex.check_export_dir(d, ["ins", "ekf-closed"], "both", False)
    assert d.is_dir() and [t.name for t in targets] == ["ins.csv", "ins.parquet", "ekf-closed.csv",
                                                         "ekf-closed.parquet"]
    (d / "ekf-closed.parquet").write_text("old")
    with pytest.raises(OutputError, match="ekf-closed.parquet exists; use --force"):
        ex.check_export_dir(d, ["ins", "ekf-closed"], "both", False)
    ex.check_export_dir(d, ["ins", "ekf-closed"], "csv", False)      # only the .csv targets count
    ex.check_export_dir(d, ["ins", "ekf-closed"], "both", True)


def test_replay_export_cli(tmp_path):
    from insgps_cli.cli import main
    from insgps_cli.io import write_log

    log = _make_log(duration=6.0)
    write_log(log, tmp_path / "log.mcap")
    r = CliRunner()
    args = ["replay", str(tmp_path / "log.mcap"), "-e", "ekf-closed", "-e", "ins", "--no-recording",
            "--export", str(tmp_path / "out"), "--export-format", "both"]
    res = r.invoke(main, args)
    assert res.exit_code == 0, res.output
    for n in ("ekf-closed", "ins"):
        for e in ("csv", "parquet"):
            assert f"wrote {tmp_path / 'out' / n}.{e}" in res.stdout
            assert (tmp_path / "out" / f"{n}.{e}").is_file()
    before = (tmp_path / "out" / "ins.csv").read_bytes()
    res = r.invoke(main, args)                      # outputs exist: refused before the run
    assert res.exit_code == 2 and "exists; use --force" in res.stderr and "log:" not in res.stdout
    assert (tmp_path / "out" / "ins.csv").read_bytes() == before
    res = r.invoke(main, args + ["--force"])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "out" / "ins.csv").read_bytes() == before      # deterministic
    res = r.invoke(main, args[:-4] + ["--export", str(tmp_path / "no" / "out")])
    assert res.exit_code == 2 and "does not exist" in res.stderr
    assert not [p for p in (tmp_path / "out").iterdir() if p.name.startswith(".")]     # no temporaries
    assert math.isfinite(float(_read_text(tmp_path / "out" / "ins.csv")[2][-1][1]))
