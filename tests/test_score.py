"""`insgps score` (insgps_cli/score.py, io/reference.py, cli_score.py): the round trip replay --export
-> score equals replay's own summary; KF-GINS .nav against itself is zero and against a shifted
copy the shift; RTKLIB .pos references; time scales and offsets; lever arm; windows; errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from insgps_cli import earth, metrics, rotation
from insgps_cli import score as sc
from insgps_cli.cli import main
from insgps_cli.io.reference import Reference, read_reference

EXIT_USAGE, EXIT_DATA = 2, 3


def cli(*args):
    res = CliRunner().invoke(main, [str(a) for a in args])
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exc_info
    return res


def ok(*args):
    res = cli(*args)
    assert res.exit_code == 0, res.output
    return res


def fails(code, *args, needles=()):
    res = cli(*args)
    assert res.exit_code == code, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("insgps: error: "), res.stderr
    assert "Traceback" not in res.output
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


# ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def roundtrip(tmp_path_factory):
    d = tmp_path_factory.mktemp("roundtrip")
    ok("generate", "circle", "--duration", "120", "-o", d / "log.mcap")
    ok("replay", d / "log.mcap", "-e", "ekf-closed", "-e", "ins", "--export", d / "out", "--export-format", "both",
       "--summary-json", d / "s.json", "--no-recording")
    return d


def _replay_errors(d, name):
    s = json.loads((d / "s.json").read_text())
    return next(e for e in s["estimators"] if e["estimator"] == name)


@pytest.mark.parametrize("name,ext", [("ekf-closed", "csv"), ("ins", "csv"), ("ekf-closed", "parquet")])
def test_roundtrip_equals_replay_summary(roundtrip, name, ext, tmp_path):
    d = roundtrip
    res = ok("score", d / "out" / f"{name}.{ext}", "--reference", d / "log.mcap", "--summary-json",
             tmp_path / "sc.json")
    sc_ = json.loads((tmp_path / "sc.json").read_text())
    rep = _replay_errors(d, name)
    assert sc_["alignment"]["at"] == "solution" and sc_["window"]["epochs"] == rep["epochs"] == 12001
    for key, axes in (("position_m", ("N", "E", "D", "horizontal", "3d")), ("velocity_mps", "NED"),
                      ("attitude_deg", ("roll", "pitch", "yaw"))):
        for a in axes:
            for stat in ("rms", "max"):
                x, y = sc_["errors"][key][a][stat], rep["errors"][key][a][stat]
                assert x == pytest.approx(y, rel=1e-9, abs=1e-12), (key, a, stat)
                assert f"{x:.4f}" == f"{y:.4f}"              # printing precision (replay prints 3-4)
    # the table prints the same numbers as replay's
    rms_n = f"{rep['errors']['position_m']['N']['rms']:.3f}"
    assert any(ln.split()[:2] == ["position", "[m]"] and rms_n in ln for ln in res.stdout.splitlines())
    # and the error/sigma consistency of replay's summary
    for k in ("position", "velocity", "attitude"):
        np.testing.assert_allclose(sc_["rms_error_over_sigma"][k], rep["rms_error_over_sigma"][k], atol=2e-4)


def test_roundtrip_windows_and_outages(roundtrip, tmp_path):
    d = roundtrip
    sol = read_reference(d / "out" / "ins.csv")
    ref = read_reference(d / "log.mcap")
    c = sc.compare(sol, ref)
    ok("score", d / "out" / "ins.csv", "-r", d / "log.mcap", "--from", "20", "--to", "50",
       "--summary-json", tmp_path / "w.json")
    w = json.loads((tmp_path / "w.json").read_text())
    m = (c.t >= 20) & (c.t <= 50)
    assert w["window"]["epochs"] == int(m.sum()) == 3001
    assert w["errors"]["position_m"]["E"]["rms"] == pytest.approx(float(np.sqrt(np.mean(c.pos[m, 1] ** 2))))
    res = ok("score", d / "out" / "ins.csv", "-r", d / "log.mcap", "--outages", "30:20:40", "--summary-json",
             tmp_path / "o.json")
    o = json.loads((tmp_path / "o.json").read_text())
    assert [r["start"] for r in o["outages"]["windows"]] == [30.0, 70.0, 110.0]
    assert o["window"]["epochs"] == 2000 + 2000 + 1000         # [30,50) [70,90) [110,120) at 100 Hz
    hor = np.hypot(c.pos[:, 0], c.pos[:, 1])
    m = (c.t >= 70) & (c.t < 90)
    assert o["outages"]["windows"][1]["max_horizontal"] == pytest.approx(float(hor[m].max()))
    assert o["outages"]["windows"][1]["max_height"] == pytest.approx(float(np.abs(c.pos[m, 2]).max()))
    assert o["outages"]["windows"][1]["max_yaw"] == pytest.approx(float(np.degrees(np.abs(c.att[m, 2]).max())))
    # the KF-GINS Table 2 statistic: RMS over the windows of each one's max, 3D = hypot(horizontal, height)
    t2 = o["outages"]["kfgins_table2"]
    rows = o["outages"]["windows"]
    # [110, 120) reaches the end of the log: cut short, flagged and left out of the RMS
    assert [r["cut_short"] for r in rows] == [False, False, True]
    assert t2["outages"] == 2 and t2["cut_short"] == 1
    rows = rows[:2]
    assert t2["horizontal_m"] == pytest.approx(float(np.sqrt(np.mean([r["max_horizontal"] ** 2 for r in rows]))))
    assert t2["3d_m"] == pytest.approx(float(np.hypot(t2["horizontal_m"], t2["height_m"])))
    assert "GNSS outage windows" in res.stdout and "KF-GINS Table 2" in res.stdout


# ------------------------------------------------------------------------------------------------
def _write_nav(path, truth, step=10, dn=(0.0, 0.0, 0.0), dyaw_deg=0.0, week=2200, sow0=100000.0, t_shift=0.0,
               nan_rows=()):
    k = slice(0, None, step)
    lat, lon, h = truth.lat[k], truth.lon[k], truth.h[k]
    r, p, y = rotation.quat_to_euler(truth.quat[k])
    rm, rn = earth.radii(lat)
    lat2 = lat + dn[0] / (rm + h)
    lon2 = lon + dn[1] / ((rn + h) * np.cos(lat))
    yaw = np.degrees(rotation.wrap_angle(y + math.radians(dyaw_deg)))
    rows = np.column_stack([np.full(len(lat), float(week)), sow0 + truth.t[k] + t_shift, np.degrees(lat2),
                            np.degrees(lon2), h - dn[2], truth.vel[k], np.degrees(r), np.degrees(p), yaw])
    with open(path, "w") as f:
        for i, row in enumerate(rows.tolist()):
            if i in nan_rows:
                row[4] = float("nan")
            f.write(" ".join(f"{v:.12f}" if j > 1 else repr(v) for j, v in enumerate(row)) + "\n")
    return path


@pytest.fixture(scope="module")
def truth(roundtrip):
    from insgps_cli.io import read_log

    return read_log(roundtrip / "log.mcap").truth


def test_nav_against_itself_is_zero(truth, tmp_path):
    p = _write_nav(tmp_path / "truth.nav", truth)
    ok("score", p, "--reference", p, "--summary-json", tmp_path / "z.json")
    z = json.loads((tmp_path / "z.json").read_text())
    assert z["solution"]["kind"] == "KF-GINS .nav" and z["alignment"]["time_base"] == "gps"
    assert z["window"]["epochs"] == 1201
    for key in ("position_m", "velocity_mps", "attitude_deg"):
        for a, st in z["errors"][key].items():
            assert st["rms"] == 0.0 and st["max"] == 0.0 and st["n"] == 1201, (key, a)


def test_nav_against_shifted_copy_is_the_shift(truth, tmp_path):
    ref = _write_nav(tmp_path / "truth.nav", truth)
    sol = _write_nav(tmp_path / "shift.nav", truth, dn=(1.5, -2.0, 0.5), dyaw_deg=2.0)
    res = ok("score", sol, "--reference", ref, "--summary-json", tmp_path / "s.json")
    e = json.loads((tmp_path / "s.json").read_text())["errors"]
    tol = 2e-5    # the 12-decimal degrees of the file (1e-12 deg = 0.1 µm) and the D_R linearisation
    for a, v in zip("NED", (1.5, -2.0, 0.5)):
        assert e["position_m"][a]["mean"] == pytest.approx(v, abs=tol)
        assert e["position_m"][a]["rms"] == pytest.approx(abs(v), abs=tol)
        assert e["position_m"][a]["max"] == pytest.approx(abs(v), abs=tol)
        assert e["position_m"][a]["p95"] == pytest.approx(abs(v), abs=tol)
    assert e["position_m"]["horizontal"]["rms"] == pytest.approx(2.5, abs=tol)
    assert e["position_m"]["3d"]["max"] == pytest.approx(math.sqrt(1.5 ** 2 + 2 ** 2 + 0.5 ** 2), abs=tol)
    assert e["attitude_deg"]["yaw"]["mean"] == pytest.approx(2.0, abs=1e-9)
    assert e["attitude_deg"]["roll"]["max"] < 1e-9 and e["velocity_mps"]["3d"]["max"] == 0.0
    assert "2.0000" in res.stdout and "1.500" in res.stdout
    # the other way round: minus the shift
    ok("score", ref, "--reference", sol, "--summary-json", tmp_path / "m.json")
    e = json.loads((tmp_path / "m.json").read_text())["errors"]
    assert e["position_m"]["E"]["mean"] == pytest.approx(2.0, abs=tol)
    assert e["attitude_deg"]["yaw"]["mean"] == pytest.approx(-2.0, abs=1e-9)


def test_time_offset_and_week_zero_nav(truth, tmp_path):
    """A KF-GINS result (week 0: gps_sow) 0.37 s late against a truth with its week: zero with
    --time-offset -0.37 (the reference interpolated between its 10 Hz samples)."""
    ref = _write_nav(tmp_path / "truth.nav", truth, step=1)
    sol = _write_nav(tmp_path / "late.nav", truth, step=10, week=0, t_shift=0.37)
    ok("score", sol, "-r", ref, "--time-offset", "-0.37", "--summary-json", tmp_path / "a.json")
    a = json.loads((tmp_path / "a.json").read_text())
    assert a["alignment"]["time_base"] == "gps_sow" and a["alignment"]["at"] == "solution"
    assert a["errors"]["position_m"]["3d"]["max"] < 0.01                 # linear interpolation over 0.01 s
    assert a["errors"]["attitude_deg"]["yaw"]["max"] < 1e-6
    ok("score", sol, "-r", ref, "--summary-json", tmp_path / "b.json")   # without it: 0.37 s x 300 m/s
    b = json.loads((tmp_path / "b.json").read_text())
    assert b["errors"]["position_m"]["horizontal"]["p50"] == pytest.approx(0.37 * 300, rel=1e-3)


def _write_pos(path, truth, step=100, week=2200, sow0=100000.0, q=1):
    k = slice(0, None, step)
    with open(path, "w") as f:
        f.write("% program   : RTKLIB ver.2.4.3 b34\n")
        f.write("% (lat/lon/height=WGS84/ellipsoidal,Q=1:fix,2:float,3:sbas,4:dgps,5:single,6:ppp,ns=# of satellites)\n")
        f.write("%  GPST                  latitude(deg) longitude(deg)  height(m)   Q  ns   sdn(m)   sde(m)   sdu(m)  "
                "sdne(m)  sdeu(m)  sdun(m) age(s)  ratio\n")
        for t, la, lo, h in zip(truth.t[k], truth.lat[k], truth.lon[k], truth.h[k]):
            f.write(f"{week} {sow0 + t:.3f} {math.degrees(la):.12f} {math.degrees(lo):.12f} {h:.6f} {q} 9 "
                    "0.0100 0.0100 0.0200 0.0000 0.0000 0.0000 0.00 0.0\n")
    return path


def test_pos_reference_at_its_epochs(truth, tmp_path):
    """A 1 Hz RTKLIB .pos against a 10 Hz .nav: compared at the .pos epochs (auto), position only."""
    nav = _write_nav(tmp_path / "truth.nav", truth)
    pos = _write_pos(tmp_path / "rtk.pos", truth)
    res = ok("score", nav, "-r", pos, "--summary-json", tmp_path / "p.json")
    p = json.loads((tmp_path / "p.json").read_text())
    assert p["reference"]["kind"] == "RTKLIB .pos" and p["alignment"]["at"] == "reference"
    assert p["window"]["epochs"] == 121
    assert p["errors"]["position_m"]["3d"]["max"] < 1e-5
    assert "velocity_mps" not in p["errors"] and "attitude_deg" not in p["errors"]
    assert "attitude not scored" in res.stdout
    # forced the other way: the reference interpolated across its 1 s steps (chord of the circle)
    ok("score", nav, "-r", pos, "--at", "solution", "--summary-json", tmp_path / "q.json")
    q = json.loads((tmp_path / "q.json").read_text())
    assert q["window"]["epochs"] == 1201
    chord = 300.0 ** 2 / (300 * 150) / 8        # a dt^2 / 8 at the mid-point, a = v^2 / r, r = v * 150 s
    assert q["errors"]["position_m"]["horizontal"]["max"] == pytest.approx(chord, rel=0.02)
    # quality filter (a reader option for REF): no Q=2 fix in the file -> nothing left
    fails(EXIT_DATA, "score", nav, "-r", pos, "--gps-quality", "2")


def test_export_against_nav_needs_a_common_scale(roundtrip, truth, tmp_path):
    nav = _write_nav(tmp_path / "truth.nav", truth)
    fails(EXIT_DATA, "score", roundtrip / "out" / "ins.csv", "-r", nav, needles=("relative", "gps", "cannot be compared"))


def test_absolute_export_against_nav(truth, tmp_path):
    """An export of a log on the gps scale scores against a .nav of the same instants."""
    from insgps_cli.io import write_log
    from insgps_cli.timebase import gps_ns_from_week_sow

    from test_export import _make_log, _run

    from insgps_cli import export as ex

    t0 = gps_ns_from_week_sow(2200, 100000.0)
    log = _make_log(duration=10.0, t0_ns=t0, time_base="gps")
    res = _run(log, "ins")
    ex.export_result(res, log, tmp_path, "csv")
    write_log(log, tmp_path / "log.mcap")
    nav = _write_nav(tmp_path / "t.nav", log.truth, step=5)
    ok("score", tmp_path / "ins.csv", "-r", nav, "--summary-json", tmp_path / "a.json")
    ok("score", tmp_path / "ins.csv", "-r", tmp_path / "log.mcap", "--summary-json", tmp_path / "b.json")
    a = json.loads((tmp_path / "a.json").read_text())["errors"]
    b = json.loads((tmp_path / "b.json").read_text())["errors"]
    assert a["position_m"]["3d"]["max"] == pytest.approx(b["position_m"]["3d"]["max"], rel=1e-3)
    rep = metrics.summarize(res, metrics.error_series(res, log.truth))["errors"]
    assert b["position_m"]["N"]["rms"] == pytest.approx(rep["position_m"]["N"]["rms"], rel=1e-9)
    assert b["attitude_deg"]["yaw"]["max"] == pytest.approx(rep["attitude_deg"]["yaw"]["max"], rel=1e-9)


def test_lever_arm(roundtrip, tmp_path):
    """The solution against itself with a lever arm: the error is C_b^n l (level circle: a forward
    1 m arm is a 1 m horizontal error, and ω x l a velocity error of yaw rate x 1 m)."""
    p = roundtrip / "out" / "ekf-closed.csv"
    ok("score", p, "-r", p, "--lever-arm", "1,0,0", "--summary-json", tmp_path / "f.json")
    f = json.loads((tmp_path / "f.json").read_text())
    assert f["alignment"]["lever_arm_m"] == [1.0, 0.0, 0.0]
    assert f["errors"]["position_m"]["horizontal"]["p50"] == pytest.approx(1.0, abs=0.02)
    assert f["errors"]["velocity_mps"]["horizontal"]["p50"] == pytest.approx(1 / 150, rel=0.1)
    ok("score", p, "-r", p, "--lever-arm", "0,0,-2", "--summary-json", tmp_path / "u.json")
    u = json.loads((tmp_path / "u.json").read_text())
    assert u["errors"]["position_m"]["D"]["mean"] == pytest.approx(-2.0, abs=0.02)
    assert u["errors"]["position_m"]["horizontal"]["max"] < 0.05


# ------------------------------------------------------------------------------------------------
def _ref(t, lat, lon, h, vel=None, quat=None, base="relative", t0=0):
    return Reference(t=np.asarray(t, float), t0_ns=t0, time_base=base, lat=np.asarray(lat, float),
                     lon=np.asarray(lon, float), h=np.asarray(h, float), vel=vel, quat=quat, source="x")


def test_interpolate_kernel_matches_scipy_slerp():
    from scipy.spatial.transform import Rotation, Slerp

    rng = np.random.default_rng(2)
    t = np.cumsum(rng.uniform(0.05, 0.2, 50))
    q = rotation.quat_from_xyzw(Rotation.random(50, random_state=4).as_quat())
    lat = 0.6 + 1e-6 * np.arange(50)
    lon = np.where(np.arange(50) < 25, np.pi - 1e-7 * (25 - np.arange(50)), -np.pi + 1e-7 * (np.arange(50) - 24))
    src = _ref(t, lat, lon, 100 + np.arange(50.0), vel=rng.standard_normal((50, 3)), quat=q)
    tt = np.concatenate([t[[0, 7, 49]], rng.uniform(t[0], t[-1], 200), [t[0] - 1, t[-1] + 1]])
    m, out = sc.interpolate(src, tt)
    assert m.sum() == 203 and not m[-2:].any()
    ref_q = rotation.quat_from_xyzw(Slerp(t, Rotation.from_quat(rotation.quat_to_xyzw(q)))(tt[m]).as_quat())
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", out["quat"], ref_q)), 1.0, atol=1e-12)
    np.testing.assert_array_equal(out["quat"][:3], q[[0, 7, 49]])          # sample epochs: the sample itself
    np.testing.assert_allclose(out["lat"], np.interp(tt[m], t, lat), rtol=0, atol=1e-15)
    np.testing.assert_allclose(rotation.wrap_angle(out["lon"] - np.interp(tt[m], t, np.unwrap(lon))), 0, atol=1e-12)
    np.testing.assert_allclose(out["vel"][:, 1], np.interp(tt[m], t, src.vel[:, 1]), atol=1e-12)
    # gaps longer than max_gap are not interpolated across
    m2, _ = sc.interpolate(src, tt, max_gap=0.1)
    steps = np.diff(t)
    i = np.clip(np.searchsorted(t, tt[m], side="right") - 1, 0, 48)
    exact = np.isin(tt[m], t)
    assert m2.sum() == int((exact | (steps[i] <= 0.1)).sum()) < 203


def test_stats_and_windows():
    x = np.array([1.0, -2.0, 3.0, np.nan, -4.0])
    s = sc.stats(x)
    assert s["rms"] == pytest.approx(math.sqrt(30 / 4)) and s["mean"] == -0.5 and s["max"] == 4.0 and s["n"] == 4
    assert s["p50"] == 2.5 and s["p95"] == pytest.approx(3.85)
    assert {k: s[k] for k in ("rms", "max")} == metrics._stats(x)
    t = np.arange(0, 10, 0.5)
    assert sc.window_mask(t, 2, 4).sum() == 5
    assert sc.window_mask(t, windows=[(1, 2), (5, 6)]).tolist() == [1 <= v < 2 or 5 <= v < 6 for v in t]


def test_clock_offset_between_time_bases():
    from insgps_cli.timebase import GPS_EPOCH_UNIX_S, NS, WEEK_S

    unix_t0 = 1_700_000_000 * NS            # 2023: GPST - UTC = 18 s
    gps_t0 = (1_700_000_000 - GPS_EPOCH_UNIX_S + 18) * NS + 250_000_000
    a = _ref([0.0], [0], [0], [0], base="unix", t0=unix_t0)
    b = _ref([0.0], [0], [0], [0], base="gps", t0=gps_t0)
    assert sc.clock_offset(a, b) == ("gps", -0.25)
    c = _ref([0.0], [0], [0], [0], base="gps_sow", t0=(gps_t0 % (WEEK_S * NS)) - 3 * NS)
    assert sc.clock_offset(b, c) == ("gps_sow", 3.0)
    c2 = _ref([0.0], [0], [0], [0], base="gps_sow", t0=WEEK_S * NS - NS)          # across the week's end
    b2 = _ref([0.0], [0], [0], [0], base="gps", t0=2200 * WEEK_S * NS + NS)
    assert sc.clock_offset(b2, c2) == ("gps_sow", 2.0)
    with pytest.raises(sc.ScoreError, match="cannot be compared"):
        sc.clock_offset(a, _ref([0.0], [0], [0], [0]))


# ------------------------------------------------------------------------------------------------
def _export_copy(src: Path, dst: Path, edit):
    lines = src.read_text().splitlines()
    dst.write_text("\n".join(edit(lines)) + "\n")
    return dst


def test_reference_with_nan_rows(roundtrip, tmp_path):
    src = roundtrip / "out" / "ekf-closed.csv"

    def some_nan(lines):
        out = list(lines)
        for k in (10, 20, 30):          # data rows (after 3 comment lines and the header)
            f = out[k].split(",")
            f[3] = "nan"
            out[k] = ",".join(f)
        return out

    ref = _export_copy(src, tmp_path / "nan.csv", some_nan)
    res = ok("score", src, "-r", ref, "--summary-json", tmp_path / "n.json")
    n = json.loads((tmp_path / "n.json").read_text())
    assert any("3 of 12001 rows with NaN" in x for x in n["notes"]) and "3 of 12001 rows with NaN" in res.stdout
    assert n["window"]["epochs"] == 12001           # the reference interpolated over the holes
    assert n["errors"]["position_m"]["3d"]["max"] < 0.05

    def all_nan(lines):
        return lines[:4] + [",".join(f if j != 1 else "nan" for j, f in enumerate(ln.split(","))) for ln in lines[4:]]

    ref = _export_copy(src, tmp_path / "allnan.csv", all_nan)
    fails(EXIT_DATA, "score", src, "-r", ref, needles=("allnan.csv", "NaN"))


def test_errors(roundtrip, tmp_path):
    d = roundtrip
    sol = d / "out" / "ins.csv"
    fails(EXIT_DATA, "score", sol, "-r", d / "log.mcap", "--time-offset", "1000",
          needles=("no overlap in time", "ins.csv", "log.mcap"))
    fails(EXIT_DATA, "score", sol, "-r", d / "log.mcap", "--outages", "500:10",
          needles=("no compared epoch inside the --outages",))
    fails(EXIT_USAGE, "score", sol, "-r", d / "log.mcap", "--from", "50", "--to", "20", needles=("--to",))
    fails(EXIT_USAGE, "score", sol, "-r", d / "out" / "ekf-closed.csv", "--gps-quality", "1",
          needles=("--gps-quality does not apply",))
    fails(EXIT_DATA, "score", tmp_path / "missing.csv", "-r", d / "log.mcap", needles=("missing.csv", "no such file"))
    # the folder replay --export wrote (one file per estimator) is named, with its files
    fails(EXIT_DATA, "score", d / "out", "-r", d / "log.mcap", needles=("a folder of replay exports", "ekf-closed.parquet"))
    # unknown column
    bad = _export_copy(sol, tmp_path / "badcol.csv",
                       lambda ls: ls[:3] + [ls[3].replace("v_E", "v_east")] + ls[4:])
    fails(EXIT_DATA, "score", bad, "-r", d / "log.mcap", needles=("badcol.csv", "line 4", "unknown column 'v_east'"))
    # a missing required column
    def drop_pitch(ls):
        j = ls[3].split(",").index("pitch")
        return ls[:3] + [",".join(f for k, f in enumerate(ln.split(",")) if k != j) for ln in ls[3:10]]

    bad = _export_copy(sol, tmp_path / "nopitch.csv", drop_pitch)
    fails(EXIT_DATA, "score", bad, "-r", d / "log.mcap", needles=("nopitch.csv", "missing required column(s) pitch"))
    # a bad number, a garbled header
    bad = _export_copy(sol, tmp_path / "num.csv", lambda ls: ls[:6] + [ls[6].replace(",", ",abc,", 1)] + ls[7:9])
    fails(EXIT_DATA, "score", bad, "-r", d / "log.mcap", needles=("num.csv", "line 7"))
    bad = _export_copy(sol, tmp_path / "hdr.csv", lambda ls: ["# insgps export: {not json"] + ls[1:10])
    fails(EXIT_DATA, "score", bad, "-r", d / "log.mcap", needles=("hdr.csv", "line 1", "JSON"))
    # unreadable: binary garbage, a damaged Parquet file
    (tmp_path / "junk.bin").write_bytes(b"\x00\x01\x02garbage" * 10)
    fails(EXIT_DATA, "score", sol, "-r", tmp_path / "junk.bin", needles=("junk.bin",))
    pq_bytes = (d / "out" / "ins.parquet").read_bytes()
    (tmp_path / "cut.parquet").write_bytes(pq_bytes[: len(pq_bytes) // 2])
    fails(EXIT_DATA, "score", tmp_path / "cut.parquet", "-r", d / "log.mcap", needles=("cut.parquet", "Parquet"))
    # no attitude in the solution: no lever arm
    pos = _write_pos(tmp_path / "r.pos", read_reference(d / "log.mcap"))
    fails(EXIT_USAGE, "score", pos, "-r", d / "log.mcap", "--lever-arm", "1,0,0", needles=("--lever-arm", "attitude"))
    # a log without truth is no reference
    from insgps_cli.io import read_log, write_log

    log = read_log(d / "log.mcap")
    write_log(log.with_(truth=None), tmp_path / "notruth.mcap")
    fails(EXIT_DATA, "score", sol, "-r", tmp_path / "notruth.mcap", needles=("no truth channel",))
    # an existing --summary-json needs --force (checked before reading anything)
    (tmp_path / "exists.json").write_text("{}")
    fails(EXIT_USAGE, "score", sol, "-r", d / "log.mcap", "--summary-json", tmp_path / "exists.json",
          needles=("exists; use --force",))
    assert (tmp_path / "exists.json").read_text() == "{}"
    assert not [p for p in tmp_path.iterdir() if ".tmp-" in p.name]


def test_help_lists_score():
    res = ok("--help")
    assert "score" in res.stdout
    res = ok("score", "--help")
    assert "--reference" in res.stdout and "--outages" in res.stdout and "--lever-arm" in res.stdout


_MAPPING = """version = 1
[imu]
file = "imu.csv"
frame = "FRD"
[imu.columns]
gyro = ["gyro_x", "gyro_y", "gyro_z"]
accel = ["accel_x", "accel_y", "accel_z"]
[imu.units]
gyro = "rad/s"
accel = "m/s^2"
[imu.time]
column = "t"
base = "relative"
"""
_TRUTH = """[truth]
file = "truth.csv"
frame = "NED"
quat_order = "wxyz"
[truth.columns]
lat = "lat"
lon = "lon"
h = "h"
vel = ["vel_n", "vel_e", "vel_d"]
quat = ["qw", "qx", "qy", "qz"]
[truth.time]
column = "t"
base = "relative"
"""
_GPS = """[gps]
file = "gps.csv"
[gps.columns]
lat = "lat"
lon = "lon"
h = "h"
[gps.time]
column = "t"
base = "relative"
"""


def test_generic_csv_through_a_mapping(roundtrip, tmp_path):
    """A generic CSV read through --mapping: its truth columns (or, without truth, its GNSS positions)."""
    from insgps_cli.io import read_log, write_log

    write_log(read_log(roundtrip / "log.mcap"), tmp_path / "csvlog")
    (tmp_path / "t.toml").write_text(_MAPPING + _TRUTH)
    (tmp_path / "g.toml").write_text(_MAPPING + _GPS)
    sol = roundtrip / "out" / "ekf-closed.csv"
    ok("score", sol, "-r", tmp_path / "csvlog", "--mapping", tmp_path / "t.toml", "--summary-json", tmp_path / "t.json")
    t = json.loads((tmp_path / "t.json").read_text())
    rep = _replay_errors(roundtrip, "ekf-closed")
    assert t["reference"]["kind"] == "truth of the mapped log"
    assert t["errors"]["position_m"]["3d"]["rms"] == pytest.approx(rep["errors"]["position_m"]["3d"]["rms"], rel=1e-9)
    assert t["errors"]["attitude_deg"]["yaw"]["max"] == pytest.approx(rep["errors"]["attitude_deg"]["yaw"]["max"],
                                                                      rel=1e-9)
    res = ok("score", sol, "-r", tmp_path / "csvlog", "--mapping", tmp_path / "g.toml", "--summary-json",
             tmp_path / "g.json")
    g = json.loads((tmp_path / "g.json").read_text())
    assert g["reference"]["kind"].startswith("GNSS positions") and g["alignment"]["at"] == "reference"
    assert g["window"]["epochs"] == 121 and "attitude_deg" not in g["errors"]
    assert 0.5 < g["errors"]["position_m"]["horizontal"]["rms"] < 10        # the simulated GNSS noise (2 m)
    assert "velocity not scored" in res.stdout or "velocity_mps" in g["errors"]


# ------------------------------------------------------------------------------------------------
# reference-only mappings (no [imu]): insgps_cli.io.mapped.read_reference_streams
def _export_table(path):
    """An export CSV as {column: float array} (comment lines skipped)."""
    lines = [ln for ln in Path(path).read_text().splitlines() if ln and not ln.startswith("#")]
    names = lines[0].split(",")
    data = np.array([[float(x) for x in ln.split(",")] for ln in lines[1:]])
    return {n: data[:, j] for j, n in enumerate(names)}


def _write_table(path, header, cols, delim=","):
    arr = np.column_stack(cols)
    path.write_text(delim.join(header) + "\n" + "\n".join(delim.join(repr(float(x)) for x in r) for r in arr) + "\n")
    return path


_REF_TRUTH = """version = 1
name = "reference only"
[truth]
{file}frame = "NED"
[truth.columns]
lat = "Latitude"
lon = "lon_deg"
h = "alt_m"
vel = ["vn", "ve", "vd"]
euler = ["roll", "pitch", "yaw"]
[truth.units]
euler = "deg"
[truth.time]
column = "t"
base = "relative"
"""


@pytest.fixture(scope="module")
def export_ref(roundtrip, tmp_path_factory):
    """ekf-closed.csv of the replay rewritten as a foreign CSV (other column names, a [unit] suffix)."""
    d = tmp_path_factory.mktemp("export_ref")
    x = _export_table(roundtrip / "out" / "ekf-closed.csv")
    (d / "data").mkdir()
    _write_table(d / "data" / "ref.csv", ["t", "Latitude [deg]", "lon_deg", "alt_m", "vn", "ve", "vd", "roll", "pitch",
                                          "yaw"],
                 [x[k] for k in ("time", "lat", "lon", "h", "v_N", "v_E", "v_D", "roll", "pitch", "yaw")])
    return d


def _all_max(errors):
    return {(k, a): v["max"] for k, g in errors.items() for a, v in g.items()}


@pytest.mark.parametrize("how", ["folder", "mapping-as-ref", "data-file"])
def test_reference_only_mapping_against_its_export_is_zero(roundtrip, export_ref, tmp_path, how):
    sol = roundtrip / "out" / "ekf-closed.csv"
    if how == "folder":          # file relative to the folder REF
        (tmp_path / "r.toml").write_text(_REF_TRUTH.format(file='file = "ref.csv"\n'))
        args = ("-r", export_ref / "data", "--mapping", tmp_path / "r.toml")
    elif how == "mapping-as-ref":   # REF is the mapping: file relative to it, recognised without --mapping
        (tmp_path / "r.toml").write_text(_REF_TRUTH.format(file=f'file = "{export_ref / "data" / "ref.csv"}"\n'))
        args = ("-r", tmp_path / "r.toml")
    else:                        # REF is the data file, the stream has no file
        (tmp_path / "r.toml").write_text(_REF_TRUTH.format(file=""))
        args = ("-r", export_ref / "data" / "ref.csv", "--mapping", tmp_path / "r.toml")
    ok("score", sol, *args, "--summary-json", tmp_path / "z.json")
    z = json.loads((tmp_path / "z.json").read_text())
    assert z["reference"]["kind"] == "truth of the mapped log"
    assert z["reference"]["has"] == ["velocity", "attitude"] and z["reference"]["epochs"] == 12001
    assert z["window"]["epochs"] == 12001 and z["alignment"]["at"] == "solution"
    mx = _all_max(z["errors"])
    assert {k for k, _a in mx} == {"position_m", "velocity_mps", "attitude_deg"}
    assert all(v < 1e-6 for v in mx.values()), mx
    assert not any("not scored" in n for n in z["notes"])
    # and a mapping that does have an [imu] table gives the same reference (its IMU is not read)
    if how == "folder":
        (tmp_path / "i.toml").write_text(_MAPPING.replace('file = "imu.csv"', 'file = "no-such-imu.csv"')
                                         + _REF_TRUTH.format(file='file = "ref.csv"\n').replace("version = 1\n", "")
                                         .replace('name = "reference only"\n', ""))
        ok("score", sol, "-r", export_ref / "data", "--mapping", tmp_path / "i.toml", "--summary-json",
           tmp_path / "i.json")
        assert _all_max(json.loads((tmp_path / "i.json").read_text())["errors"]) == mx


def test_position_only_truth_mapping(roundtrip, export_ref, tmp_path):
    sol = roundtrip / "out" / "ekf-closed.csv"
    text = _REF_TRUTH.format(file='file = "ref.csv"\n')
    text = text.replace('frame = "NED"\n', "").replace('vel = ["vn", "ve", "vd"]\n', "")
    text = text.replace('euler = ["roll", "pitch", "yaw"]\n', "").replace('[truth.units]\neuler = "deg"\n', "")
    (tmp_path / "p.toml").write_text(text)
    res = ok("score", sol, "-r", export_ref / "data", "--mapping", tmp_path / "p.toml", "--summary-json",
             tmp_path / "p.json")
    p = json.loads((tmp_path / "p.json").read_text())
    assert set(p["errors"]) == {"position_m"} and p["reference"]["has"] == []
    assert all(v < 1e-6 for v in _all_max(p["errors"]).values())
    assert "attitude not scored (reference has none)" in p["notes"]
    assert "velocity not scored (reference has none)" in p["notes"]
    assert "attitude not scored" in res.stdout
    assert any("[truth] has no attitude columns" in n for n in p["notes"])


def test_gps_only_mapping_with_sigmas(roundtrip, tmp_path):
    """[gps] only (lat/lon/h, 3 sigmas North-East-Up, whitespace-separated): the same position errors as
    the GNSS of the full CSV log read through a mapping with [imu], and the sigmas are used."""
    from insgps_cli.io import read_log, write_log

    write_log(read_log(roundtrip / "log.mcap"), tmp_path / "csvlog")
    lines = (tmp_path / "csvlog" / "gps.csv").read_text().splitlines()
    names = lines[0].split(",")
    arr = np.array([[float(x) for x in ln.split(",")] for ln in lines[1:]])
    g = {n: arr[:, j] for j, n in enumerate(names)}
    (tmp_path / "fixes").mkdir()
    _write_table(tmp_path / "fixes" / "fixes.txt", ["sec", "lat", "lon", "hgt", "sdn", "sde", "sdu"],
                 [g["t"], g["lat"], g["lon"], g["h"], np.sqrt(g["cov_nn"]), np.sqrt(g["cov_ee"]),
                  np.sqrt(g["cov_dd"])], delim=" ")
    (tmp_path / "gps.toml").write_text("""
[gps]
file = "fixes.txt"
delimiter = "whitespace"
frame = "NEU"
columns = { lat = "lat", lon = "lon", h = "hgt", sigma_pos = ["sdn", "sde", "sdu"] }
time = { column = "sec", base = "relative" }
""")
    (tmp_path / "g.toml").write_text(_MAPPING + _GPS)
    sol = roundtrip / "out" / "ekf-closed.csv"
    ok("score", sol, "-r", tmp_path / "fixes", "--mapping", tmp_path / "gps.toml", "--summary-json", tmp_path / "a.json")
    ok("score", sol, "-r", tmp_path / "csvlog", "--mapping", tmp_path / "g.toml", "--summary-json", tmp_path / "b.json")
    a, b = (json.loads((tmp_path / f).read_text()) for f in ("a.json", "b.json"))
    assert a["reference"]["kind"] == "GNSS positions of the mapped file" and a["alignment"]["at"] == "reference"
    assert a["reference"]["has"] == ["sigmas"] and a["window"]["epochs"] == b["window"]["epochs"] == 121
    for ax in ("N", "E", "D", "horizontal", "3d"):
        assert a["errors"]["position_m"][ax]["rms"] == pytest.approx(b["errors"]["position_m"][ax]["rms"], rel=1e-9)
    assert 0.5 < a["errors"]["position_m"]["horizontal"]["rms"] < 10
    assert "attitude_deg" not in a["errors"] and "velocity_mps" not in a["errors"]
    # the reference's sigmas (2, 2, 4 m) read in N-E-Up are NED sigmas of the same size
    from insgps_cli.io.reference import read_reference as rr

    ref = rr(tmp_path / "fixes", mapping=tmp_path / "gps.toml")
    np.testing.assert_allclose(ref.sigma_pos, np.tile([2.0, 2.0, 4.0], (121, 1)), rtol=1e-12)
    # --gps-quality needs a quality column; --imu-frame does not apply to a reference mapping
    fails(EXIT_USAGE, "score", sol, "-r", tmp_path / "fixes", "--mapping", tmp_path / "gps.toml", "--gps-quality", "1",
          needles=("--gps-quality does not apply", "maps no quality column"))
    fails(EXIT_USAGE, "score", sol, "-r", tmp_path / "fixes", "--mapping", tmp_path / "gps.toml", "--imu-frame", "flu",
          needles=("--imu-frame does not apply",))


def test_replay_on_a_mapping_without_imu_is_one_line(export_ref, tmp_path):
    (tmp_path / "r.toml").write_text(_REF_TRUTH.format(file=f'file = "{export_ref / "data" / "ref.csv"}"\n'))
    for args in (("replay", tmp_path / "r.toml", "-e", "ins", "--no-recording"),
                 ("replay", export_ref / "data", "--mapping", tmp_path / "r.toml", "-e", "ins", "--no-recording"),
                 ("inspect", tmp_path / "r.toml")):
        fails(EXIT_USAGE, *args, needles=("r.toml", "key 'imu'", "missing: a mapping needs an [imu] table"))
