"""The validation stage (insgps_cli.validate, issue 16 §1), IMU-gap restarts, outputs that are
inputs, rosbag2 folders (§5) and the inspect / exit-code rules (§4), end to end through the CLI on
damaged copies of a log we generate (tests/damaged.py builds each one)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

import damaged as D
from insgps_cli.errors import plain
from insgps_cli.io import read_log
from insgps_cli.validate import CHECKS, NOT_ACCEPTABLE, check_log, validate
from test_cli import EXIT_DATA, EXIT_USAGE, assert_fails, run, run_many


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A 150 s consumer-grade figure-eight with GPS velocity, covariances, magnetometer and truth,
    written by `insgps generate` as a CSV folder, and the log as the CSV reader gives it back."""
    root = tmp_path_factory.mktemp("valid")
    rc, _out, err = run("generate", "figure8", "--preset", "consumer", "--duration", "150", "-o", "base/", cwd=root)
    assert rc == 0, err
    return root, read_log(root / "base")


RP = ("replay", "--no-recording", "-e", "ekf-closed")

#: (case id, builder(log, dir) -> path, check id, evidence that must be in the one error line)
ERROR_CASES = [
    ("accel-g-csv", lambda lg, d: D.case_accel_g(lg, d), "accel-units", "units of g"),
    ("accel-g-mcap", lambda lg, d: D.case_accel_g(lg, d, "mcap"), "accel-units", "units of g"),
    ("gyro-deg-csv", lambda lg, d: D.case_gyro_deg(lg, d), "gyro-deg", "deg/s"),
    ("gyro-deg-mcap", lambda lg, d: D.case_gyro_deg(lg, d, "mcap"), "gyro-deg", "deg/s"),
    ("increments-deg-kfgins", lambda lg, d: D.case_kfgins(lg, d, D.R2D, "kfgins_deg"), "gyro-deg", "deg/s"),
    ("rates-vs-increments", lambda lg, d: D.case_increments_deg(lg, d), "imu-increments", "57.3x"),
    ("mapping-g-for-ms2", lambda lg, d: D.case_mapping(lg, d, accel="g", name="map_g"), "accel-units", "9.81x"),
    ("mapping-degs-for-rads", lambda lg, d: D.case_mapping(lg, d, gyro="deg/s", name="map_degs"), "gyro-scale",
     "57x too small"),
    ("mapping-flu-for-frd", lambda lg, d: D.case_mapping(lg, d, frame="FLU", name="map_flu"), "accel-z-up", "FLU"),
    ("latlon-swapped-csv", lambda lg, d: D.case_latlon_swapped(lg, d), "gps-latlon-swapped", "exchanged"),
    ("latlon-swapped-mcap", lambda lg, d: D.case_latlon_swapped(lg, d, "mcap"), "gps-latlon-swapped", "exchanged"),
    ("latlon-radians", lambda lg, d: D.case_latlon_radians(lg, d), "gps-latlon-radians", "radians"),
    ("imu-time-ms", lambda lg, d: D.case_imu_time_ms(lg, d), "imu-time-units", "looks like ms"),
    ("impossible-5pct-mcap", lambda lg, d: D.case_impossible(lg, d, "mcap", rows=range(100, 15000, 20)),
     "imu-impossible", "1.732e+30"),
    ("gps-cov-negative", lambda lg, d: D.case_gps_cov(lg, d, "negative"), "gps-cov-invalid", "negative"),
    ("gps-cov-not-pd", lambda lg, d: D.case_gps_cov(lg, d, "not-pd"), "gps-cov-invalid", "not positive definite"),
    ("truth-zero-quat", lambda lg, d: D.case_truth_quat(lg, d, "zero"), "truth-quat", "zero quaternion"),
]


@pytest.fixture(scope="module")
def error_runs(base):
    root, log = base
    d = root / "cases"
    d.mkdir(exist_ok=True)
    paths = {cid: build(log, d) for cid, build, _c, _e in ERROR_CASES}
    res = run_many([((*RP, paths[cid]), root) for cid, *_ in ERROR_CASES])
    return {cid: r for (cid, *_), r in zip(ERROR_CASES, res)}, paths


@pytest.mark.parametrize("cid,check,evidence", [(c, k, e) for c, _b, k, e in ERROR_CASES])
def test_confident_diagnosis_is_one_line_error(error_runs, base, cid, check, evidence):
    """Each damaged or mis-declared input stops replay with exit 3 and one line naming the file, the
    stream, the evidence, the fix and the check id to --accept; no plain numpy reprs."""
    res, paths = error_runs
    line = assert_fails(res[cid], EXIT_DATA, str(paths[cid]), evidence, f"[check {check}; to run anyway: "
                        f"--accept {check}]", root=base[0])
    assert "np.float" not in line and "np.int" not in line
    assert any(s in line for s in ("IMU (", "GPS (", "truth (")), line      # the stream and its source


@pytest.mark.parametrize("cid,check", [("accel-g-csv", "accel-units"), ("gps-cov-not-pd", "gps-cov-invalid"),
                                       ("truth-zero-quat", "truth-quat")])
def test_accept_names_one_check(error_runs, base, cid, check):
    """--accept ID lets that one check's error go on as a warning that says so; another id does not."""
    root = base[0]
    path = error_runs[1][cid]
    other = "gps-jumps" if check != "gps-jumps" else "accel-units"
    ok, wrong = run_many([((*RP, "--accept", check, path), root), ((*RP, "--accept", other, path), root)])
    assert f"(accepted with --accept {check})" in ok[2]
    if check == "accel-units":
        # run on an accelerometer in g the filter cannot follow the fixes: past the accepted input check,
        # the result check (insgps_cli/health.py) says so once every output is written (exit 3, not 0)
        assert ok[0] == EXIT_DATA and "ekf-closed diverged:" in ok[2] and "--accept estimator-diverged" in ok[2], ok[2]
        assert ok[2].strip().splitlines()[-1].startswith("insgps: error:"), ok[2]
    else:
        assert ok[0] == 0, ok[2]
    assert wrong[0] == EXIT_DATA and f"--accept {check}" in wrong[2]
    if check == "truth-quat":          # the zero rows dropped: NEES is a number again
        assert "mean NEES nan" not in ok[1].lower() and "mean NEES" in ok[1]


def test_accept_unknown_or_unacceptable_id_is_a_usage_error(base):
    root, _log = base
    r1, r2 = run_many([((*RP, "--accept", "no-such-check", root / "base"), root),
                       ((*RP, "--accept", "imu-too-short", root / "base"), root)])
    assert_fails(r1, EXIT_USAGE, "--accept no-such-check: unknown check id", "accel-units", root=root)
    assert_fails(r2, EXIT_USAGE, "--accept imu-too-short: this check cannot be accepted", root=root)


def test_clean_log_every_check_ok(base):
    """Our own log passes: every check that ran is "ok", and the ids are those of CHECKS."""
    _root, log = base
    rep = validate(log, "x")
    assert rep.findings == []
    st = rep.status()
    assert set(st) <= set(CHECKS) and set(st.values()) == {"ok"}
    for must in ("accel-units", "gyro-deg", "imu-increments", "imu-time-units", "gps-cov-invalid", "truth-quat",
                 "gps-latlon-swapped", "imu-impossible", "imu-gaps"):
        assert must in st
    assert NOT_ACCEPTABLE <= set(CHECKS)


def test_warnings_stay_warnings(base):
    """What leaves the result sound stays a warning: one corrupt row (dropped), a truth quaternion
    scaled by 2 (normalised), an all-zero covariance (unknown) - with numbers that prove it."""
    _root, log = base
    a = log.imu.accel.copy()
    a[500] = 1e30
    rep = validate(D.imu_with(log, accel=a), "x")
    assert [(f.level, f.code) for f in rep.findings] == [("warning", "imu-impossible")]
    assert len(rep.log.imu.t) == len(log.imu.t) - 1
    rep = validate(D.truth_with(log, quat=log.truth.quat * 2.0), "x")
    assert [(f.level, f.code) for f in rep.findings] == [("warning", "truth-quat")]
    np.testing.assert_allclose(np.linalg.norm(rep.log.truth.quat, axis=1), 1.0, rtol=1e-12)
    c = np.array(log.gps.pos_cov)
    c[3] = 0.0
    rep = validate(D.gps_with(log, pos_cov=c), "x")
    assert ("warning", "gps-cov-zero") in [(f.level, f.code) for f in rep.findings]
    assert np.isnan(rep.log.gps.pos_cov[3]).all() and np.isfinite(rep.log.gps.pos_cov[4]).all()


def test_quaternion_norms_that_vary_are_an_error(base):
    _root, log = base
    q = log.truth.quat * np.linspace(0.5, 1.5, len(log.truth.t))[:, None]
    f = [x for x in validate(D.truth_with(log, quat=q), "x").findings if x.code == "truth-quat"]
    assert f and f[0].level == "error" and "vary" in f[0].message


def test_increments_cross_check_concludes_only_on_a_fit(base):
    """Rates and increments disagreeing by 2x are caught at rest too (the consumer gyro's bias and
    gravity are signal enough); a tactical IMU driving straight with instantaneous rates, whose
    per-sample rates and exact increments differ mostly by sampling noise, agrees over 1-s sums
    (a per-sample comparison, sum |dtheta| / sum |omega dt|, gave 1.4 on such a log)."""
    from insgps_cli.sim import gnss, sensors
    from insgps_cli.sim.generate import generate
    from insgps_cli.sim.trajectory import scenario

    def make(sc, preset, sampling):
        return generate(scenario(sc, duration=30.0), imu_rate=100.0, imu_spec=sensors.get_preset(preset),
                        preset_name=preset, gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic",
                        mag_spec=None, seed=3, imu_sampling=sampling)

    st = make("static", "consumer", "average")
    for k in ("dtheta", "dv"):
        rep = validate(D.imu_with(st, **{k: getattr(st.imu, k) * 2.0}), "x")
        f = [x for x in rep.findings if x.code == "imu-increments"]
        assert f and f[0].level == "error" and f"({k}) are 2" in f[0].message, [x.message for x in rep.findings]
        assert rep.facts["increments_ratio"][k]["ratio"] == pytest.approx(2.0, rel=0.02)
    clean = make("straight", "tactical", "instantaneous")
    rep = validate(clean, "x")
    assert "imu-increments" not in rep.codes()
    assert rep.facts["increments_ratio"]["dtheta"]["ratio"] == pytest.approx(1.0, abs=0.05)
    t = clean.imu.t
    dt = np.diff(t, prepend=t[0] - 0.01)[:, None]
    g = np.vstack([clean.imu.gyro[:1], clean.imu.gyro])
    per_sample = np.linalg.norm(clean.imu.dtheta, axis=1).sum() / np.linalg.norm(0.5 * (g[1:] + g[:-1]) * dt, axis=1).sum()
    assert abs(per_sample - 1) > 0.3        # what a per-sample test would have called a disagreement
    assert rep.facts["increments_ratio"]["dv"]["ratio"] == pytest.approx(1.0, abs=0.01)


def test_one_impossible_row_is_dropped_and_the_result_is_sound(base):
    root, log = base
    (root / "cases1").mkdir()
    p = D.case_impossible(log, root / "cases1", rows=(500,))
    rc, out, err = run(*RP, p, cwd=root)
    assert rc == 0, err
    assert "1 of 15001 rows with values no IMU produces" in err
    hrms = float(out.split("horizontal position RMS")[1].split("m,")[0])
    assert hrms < 2.0          # clean log: 0.59 m; before the fix the row was integrated: 1e8 m


# ------------------------------------------------------------------------------------------------ readers
def test_csv_reader_bom_crlf_and_zero_covariance(base):
    """Our CSV with a UTF-8 BOM and CRLF line ends reads as the original; an all-zero covariance
    is unknown (NaN) with a reader warning, and replay runs (it raised a traceback in metrics)."""
    root, log = base
    d = root / "cases2"
    d.mkdir()
    back = read_log(D.case_bom_crlf(log, d))
    plain_ = read_log(D.write(log, d / "plain"))
    for k in ("t", "gyro", "accel", "dtheta", "dv"):
        np.testing.assert_array_equal(getattr(back.imu, k), getattr(plain_.imu, k))
    for k in ("lat", "lon", "h", "pos_cov", "vel"):
        np.testing.assert_array_equal(getattr(back.gps, k), getattr(plain_.gps, k))
    np.testing.assert_array_equal(back.truth.quat, plain_.truth.quat)
    p = D.case_gps_cov(log, d, "zero")
    z = read_log(p)
    assert np.isnan(z.gps.pos_cov).all() and any("all-zero cov covariance" in w for w in z.meta["warnings"])
    rc, out, err = run(*RP, "--summary-json", "s.json", p, cwd=d)
    assert rc == 0 and "Traceback" not in err, err
    assert "read as unknown" in err


def test_messages_print_plain_numbers(tmp_path):
    """A value read by numpy is printed as a number (numpy >= 2 reprs it as np.float64(700000.0))."""
    from insgps_cli.errors import LogError
    from insgps_cli.io.kfgins import read_imu_file

    p = tmp_path / "imu.txt"
    p.write_text("\n".join("%r 0 0 0 0 0 0" % (700000.0 + k * 0.01) for k in range(5)) + "\n")
    with pytest.raises(LogError) as e:
        read_imu_file(p)
    assert "700000.0 is not GPS seconds of week" in str(e.value) and "np." not in str(e.value)
    assert plain("x np.float64(38.0) y np.int64(2)") == "x 38.0 y 2"


# ------------------------------------------------------------------------------------------------ IMU gaps
@pytest.fixture(scope="module")
def gap_runs(base):
    root, log = base
    d = root / "gaps"
    d.mkdir()
    gap = D.case_imu_gap(log, d)
    chunks = D.case_mcap_lost_chunks(log, d)
    (d / "never.toml").write_text("[filter]\nmax_imu_gap = 0\n")
    calls = [(("replay", "--no-recording", "-e", "ekf-closed", "-e", "ins", "-e", "ogg", "-e", "ekf-rts", "-e",
               "ekf-open", "--summary-json", "g.json", gap), d),
             ((*RP, "--config", d / "never.toml", "--summary-json", "n.json", gap), d),
             (("replay", "-e", "ekf-closed", "--summary-json", "c.json", "-o", "c.rrd", "--max-plot-rate", "10",
               chunks), d)]
    return d, run_many(calls)


def test_gap_is_not_integrated_across(gap_runs):
    """A 30 s hole: every estimator restarts at the first fix after it (the summary lists the gap),
    and the EKF error stays near the clean log's (0.59 m; 201 m integrating the hole as one step,
    which max_imu_gap = 0 still does: the same log, the same filter, 100x the error)."""
    d, (g, never, _c) = gap_runs
    assert g[0] == 0, g[2]
    s = json.loads((d / "g.json").read_text())
    for e in s["estimators"]:
        gaps = e.get("imu_gaps")
        assert gaps and len(gaps) == 1, e["estimator"]
        assert gaps[0]["start"] == pytest.approx(59.99, abs=0.02) and gaps[0]["end"] == pytest.approx(90.0, abs=0.02)
        assert gaps[0]["restart_t"] == pytest.approx(90.0, abs=1.01)
    ekf = next(e for e in s["estimators"] if e["estimator"] == "ekf-closed")
    assert ekf["errors"]["position_m"]["horizontal"]["rms"] < 2.0
    assert "IMU gaps longer than [filter] max_imu_gap: 1" in g[1]
    assert never[0] == 0, never[2]
    n = json.loads((d / "n.json").read_text())["estimators"][0]
    assert "imu_gaps" not in n and n["errors"]["position_m"]["horizontal"]["rms"] > 50.0


def test_lost_mcap_chunks_are_a_gap_marked_in_the_recording(gap_runs):
    from rerun.chunk import RrdReader

    d, (_g, _n, c) = gap_runs
    assert c[0] == 0, c[2]
    assert "chunks skipped" in c[2]
    e = json.loads((d / "c.json").read_text())["estimators"][0]
    assert e["imu_gaps"] and e["imu_gaps"][0]["length_s"] > 1.0
    texts = []
    for ch in RrdReader(str(d / "c.rrd")).stream().filter(content="/events/imu_gaps"):
        rb = ch.to_record_batch()
        for name in rb.schema.names:
            if name.startswith("TextLog:text"):
                texts += [str(x) for x in rb.column(name).to_pylist()]
    assert any("IMU gap" in t and "restarted at the GPS fix" in t for t in texts), texts


def test_every_estimator_respects_the_gap_in_process(base):
    """The registry's runners (EKF closed/open, ins, ogg) never hold an epoch inside the gap and
    restart from a GPS fix after it; the unsegmented runner does integrate across it."""
    from insgps_cli import config
    from insgps_cli.estimators import get
    from insgps_cli.estimators.base import get_unsegmented
    from insgps_cli.estimators.init import initial_state
    from insgps_cli.sim.generate import physical_tuning

    _root, log = base
    t = log.imu.t
    keep = ~((t >= 60.0) & (t < 90.0))
    g = D.imu_with(log, **{k: getattr(log.imu, k)[keep] for k in ("t", "gyro", "accel", "dtheta", "dv")})
    cfg = config.to_si(config.resolve(None, {}, None, physical_tuning(g.meta, g.imu))[0])
    init = initial_state(g, cfg, "truth")
    for name in ("ekf-closed", "ekf-open", "ins", "ogg", "ekf-rts"):
        r = get(name)(g, cfg, init, name)
        assert not np.any((r.t > 60.0) & (r.t < 90.0)), name
        gaps = r.meta["imu_gaps"]
        assert len(gaps) == 1 and gaps[0]["restart_t"] >= 90.0 - 1e-6, name
        assert r.t[np.searchsorted(r.t, 89.0)] == pytest.approx(gaps[0]["restart_t"], abs=0.011), name
        assert r.meta.get("segments") == 2, name
        if name == "ekf-rts":           # its forward pass is split and joined the same way
            assert r.forward is not None and len(r.forward.t) == len(r.t)
            np.testing.assert_array_equal(r.forward.t, r.t)
        if name.startswith("ekf"):
            assert isinstance(r.meta["reanchors"], list)
            # after the restart the solution is near the truth again (the hole is not integrated)
            k = np.searchsorted(r.t, 100.0)
            tl = np.interp(r.t[k], g.truth.t, g.truth.lat)
            assert abs(r.lat[k] - tl) * 6.37e6 < 10.0, name
    r = get_unsegmented("ekf-closed")(g, cfg, init, "ekf-closed")
    assert "imu_gaps" not in r.meta and len(r.t) == keep.sum()


# ------------------------------------------------------------------------------------------------ outputs
def _digest(p: Path) -> str:
    files = sorted(x for x in p.rglob("*") if x.is_file()) if p.is_dir() else [p]
    h = hashlib.sha256()
    for f in files:
        h.update(f.name.encode() + f.read_bytes())
    return h.hexdigest()


def test_outputs_that_are_inputs_are_refused_even_with_force(base):
    root, log = base
    d = root / "victims"
    d.mkdir()
    v1, v2, v3 = D.victim(log, d, "v1"), D.victim(log, d, "v2.mcap"), D.victim(log, d, "v3")
    before = {p: _digest(p) for p in (v1, v2, v3)}
    res = run_many([((*RP, "--force", "--summary-json", v1 / "gps.csv", v1), d),
                    (("replay", "-e", "ekf-closed", "--force", "-o", v2, v2), d),
                    ((*RP, "--force", "--export", v3, v3), d),
                    (("score", v1 / "truth.csv", "-r", v1, "--force", "--summary-json", v1 / "truth.csv"), d)])
    assert_fails(res[0], EXIT_USAGE, "--summary-json is an input of this run; refused even with --force", root=d)
    assert_fails(res[1], EXIT_USAGE, "the recording (-o) is an input of this run", root=d)
    assert_fails(res[2], EXIT_USAGE, "--export is the input log folder", root=d)
    assert_fails(res[3], EXIT_USAGE, "--summary-json is an input of this run", root=d)
    assert {p: _digest(p) for p in (v1, v2, v3)} == before


# ------------------------------------------------------------------------------------------------ §4 bullet
def test_inspect_describes_an_mcap_without_imu_and_exit_codes_agree(base, tmp_path):
    root, _log = base
    p = D.mcap_without_imu(tmp_path)
    nope = tmp_path / "nope.mcap"
    res = run_many([(("inspect", p), tmp_path), (("inspect", "--json", p), tmp_path), (("replay", p), tmp_path),
                    (("replay", nope), tmp_path), (("inspect", nope), tmp_path),
                    (("score", nope, "-r", root / "base"), tmp_path), ((), tmp_path)])
    rc, out, err = res[0]
    assert rc == 0 and err == "", err
    assert "/status" in out and "replay needs an IMU" in out and "no IMU channel" in out
    rep = json.loads(res[1][1])
    assert rep["usable"] is False and rep["streams"][0]["source"] == "/status" and rep["streams"][0]["count"] == 50
    assert_fails(res[2], EXIT_DATA, "no IMU channel", root=tmp_path)
    for r in res[3:6]:                     # the same error, the same code, in every command
        assert_fails(r, EXIT_DATA, "nope.mcap: no such file or folder", root=tmp_path)
    rc, out, err = res[6]
    assert rc == 0 and "error" not in err and "Usage: insgps" in out and "replay" in out


# ------------------------------------------------------------------------------------------------ rosbag2
@pytest.fixture(scope="module")
def bags(base):
    root, log = base
    d = root / "bags"
    d.mkdir()
    # a unix time origin, as ros2 bag record writes (our generated logs are relative)
    ulog = log.with_(t0_ns=1_700_000_000_000_000_000, time_base="unix")
    return d, ulog, D.case_rosbag2(ulog, d, "bag")


def test_rosbag2_split_bag_reads_as_one_log(bags):
    from insgps_cli.io.mcap_log import write_mcap

    d, ulog, bag = bags
    assert sorted(p.name for p in bag.iterdir()) == ["bag_0.mcap", "bag_1.mcap", "bag_2.mcap", "metadata.yaml"]
    one = read_log(write_mcap(ulog, d / "one.mcap", force=True))
    b = read_log(bag)
    assert b.meta["format"] == "rosbag2" and b.meta["rosbag2"]["files"] == ["bag_0.mcap", "bag_1.mcap", "bag_2.mcap"]
    assert b.t0_ns == one.t0_ns and b.time_base == "unix"
    for stream in ("imu", "gps", "mag", "truth"):
        x, y = getattr(b, stream), getattr(one, stream)
        for f in dataclasses.fields(y):
            v = getattr(y, f.name)
            if isinstance(v, np.ndarray):
                np.testing.assert_array_equal(getattr(x, f.name), v, err_msg=f"{stream}.{f.name}")
    counts = {s["source"]: s["count"] for s in b.meta["streams"]}
    assert counts["/imu/data"] == len(ulog.imu.t)
    log2, warnings = check_log(b, bag)
    assert warnings == []


def test_rosbag2_replay_inspect_score_and_damage(bags, base):
    d, ulog, bag = bags
    miss = D.case_rosbag2(ulog, d, "bag_missing", "missing")
    extra = D.case_rosbag2(ulog, d, "bag_extra", "extra")
    order = D.case_rosbag2(ulog, d, "bag_order")
    meta = (order / "metadata.yaml").read_text()
    lines = meta.splitlines()
    i = lines.index("  files:")
    files = lines[i + 1:]
    blocks = [files[k:k + 6] for k in range(0, len(files), 6)]
    blocks[0], blocks[1] = blocks[1], blocks[0]
    rel = lines.index("  relative_file_paths:")
    lines[rel + 1], lines[rel + 2] = lines[rel + 2], lines[rel + 1]
    (order / "metadata.yaml").write_text("\n".join(lines[:i + 1] + sum(blocks, [])) + "\n")
    sql = D.case_rosbag2(ulog, d, "bag_sql")
    (sql / "metadata.yaml").write_text((sql / "metadata.yaml").read_text().replace("storage_identifier: mcap",
                                                                                   "storage_identifier: sqlite3"))
    export = d / "exp"
    res = run_many([((*RP, "--summary-json", "b.json", "--export", export, "--export-format", "csv", bag), d),
                    (("inspect", bag), d), ((*RP, miss), d), (("inspect", extra), d), (("inspect", order), d),
                    (("inspect", sql), d)])
    assert res[0][0] == 0, res[0][2]
    s = json.loads((d / "b.json").read_text())["estimators"][0]
    assert s["errors"]["position_m"]["horizontal"]["rms"] < 2.0
    assert res[1][0] == 0 and "(rosbag2," in res[1][1] and "/imu/data" in res[1][1]
    assert_fails(res[2], EXIT_DATA, "the bag is incomplete: bag_missing_1.mcap listed in metadata.yaml is missing",
                 root=d)
    assert res[3][0] == 0 and "stray.mcap: in the bag folder but not listed in metadata.yaml: ignored" in res[3][1]
    assert_fails(res[4], EXIT_DATA, "starts before", root=d)
    assert_fails(res[5], EXIT_DATA, "storage 'sqlite3': only MCAP bags are read", root=d)
    rc, out, err = run("score", export / "ekf-closed.csv", "-r", bag, cwd=d)
    assert rc == 0, err
    assert "truth of the rosbag2 log" in out


def test_score_passes_on_the_reference_readers_warnings(base, tmp_path):
    root, log = base
    ref = D.case_mcap_lost_chunks(log, tmp_path)
    exp = tmp_path / "exp"
    rc, _o, err = run(*RP, "--export", exp, "--export-format", "csv", root / "base", cwd=tmp_path)
    assert rc == 0, err
    rc, out, err = run("score", exp / "ekf-closed.csv", "-r", ref, cwd=tmp_path)
    assert rc == 0, err
    assert "note:      reference: MCAP file damaged: 2 chunks skipped" in out
