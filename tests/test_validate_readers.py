"""Every class of issue 16 §1 in every reader where it can occur (our CSV, a text log through a
--mapping, KF-GINS, MCAP): a log we generate, damaged (or mis-declared), written for that reader,
read back and put through the validation stage; the expected check must give the expected
severity. Classes a reader cannot carry are listed in NOT_APPLICABLE with the reason."""

from __future__ import annotations

import numpy as np
import pytest

import damaged as D
from insgps_cli.errors import LogError
from insgps_cli.io import read_log
from insgps_cli.validate import CHECKS, ValidationError, check_log, validate
from test_cli import run


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    root = tmp_path_factory.mktemp("readers")
    rc, _out, err = run("generate", "figure8", "--preset", "consumer", "--duration", "150", "-o", "base/", cwd=root)
    assert rc == 0, err
    return root, read_log(root / "base")


ALL = D.KINDS
E, W = "error", "warning"

#: (class, damage on the log or None, mapped options, readers, severity, check ids (any of them))
#: severity "reader": the reader itself refuses the file with a one-line LogError containing the text;
#: "reader-warning": the reader reads it with a one-line warning containing the text, and no check errs
MATRIX = [
    ("accelerometer in g", D.dmg_accel_g, {}, ALL, E, {"accel-units"}),
    ("gyro in deg/s (KF-GINS: increments in degrees)", D.dmg_gyro_deg, {}, ALL, E, {"gyro-deg"}),
    ("mapping declares g for m/s^2", None, {"accel": "g"}, ("mapped",), E, {"accel-units"}),
    ("mapping declares deg/s for rad/s", None, {"gyro": "deg/s"}, ("mapped",), E, {"gyro-scale"}),
    ("mapping declares FLU for FRD", None, {"frame": "FLU"}, ("mapped",), E, {"accel-z-up"}),
    ("FLU data read as FRD", D.dmg_flu, {}, ("csv", "kfgins", "mcap"), E, {"accel-z-up"}),
    ("lat/lon swapped", D.dmg_swapped, {}, ("csv", "kfgins", "mcap"), E, {"gps-latlon-swapped"}),
    ("lat/lon swapped (mapping columns)", None, {"swap_latlon_columns": True}, ("mapped",), E, {"gps-latlon-swapped"}),
    ("lat/lon in radians", D.dmg_radians, {}, ALL, E, {"gps-latlon-radians"}),
    ("IMU time in ms, GNSS in s", D.dmg_imu_ms, {}, ("csv", "mapped", "mcap"), E, {"imu-time-units"}),
    ("IMU time in ms, GNSS in s", None, {"imu_time_scale": 1000.0}, ("kfgins",), "reader", "in ms?"),
    ("rates and increments disagree", lambda lg: D.imu_with(lg, dtheta=lg.imu.dtheta * D.R2D), {}, ("csv",), E,
     {"imu-increments"}),
    ("values no sensor produces (5 % of the rows)", D.dmg_impossible, {}, ("csv", "mapped", "mcap"), E,
     {"imu-impossible"}),
    ("values no sensor produces (one row)", lambda lg: D.dmg_impossible(lg, every=10 ** 9), {},
     ("csv", "mapped", "mcap"), W, {"imu-impossible"}),
    # the KF-GINS reader judges increments beyond 10 rad or 10 m/s itself: one isolated line is repaired
    # (a warning of the reader), many refuse the file naming the first line
    ("values no sensor produces (one row)", lambda lg: D.dmg_impossible(lg, every=10 ** 9), {}, ("kfgins",),
     "reader-warning", "replaced by the mean of its neighbours"),
    ("values no sensor produces (5 % of the rows)", D.dmg_impossible, {}, ("kfgins",), "reader",
     "increments larger than 10 rad or 10 m/s"),
    ("GPS covariance zero", lambda lg: D.dmg_cov(lg, "zero"), {}, ALL, W, {"gps-cov-zero", "gps-no-cov"}),
    ("GPS covariance negative", lambda lg: D.dmg_cov(lg, "negative"), {}, ("csv", "mapped", "mcap"), E,
     {"gps-cov-invalid"}),
    ("GPS covariance negative", lambda lg: D.dmg_cov(lg, "negative"), {}, ("kfgins",), "reader", "negative"),
    ("GPS covariance not positive definite", lambda lg: D.dmg_cov(lg, "not-pd"), {}, ("csv", "mcap"), E,
     {"gps-cov-invalid"}),
    ("truth with zero quaternions", lambda lg: D.dmg_quat(lg, "zero"), {}, ("csv", "mapped", "mcap"), E,
     {"truth-quat"}),
    ("truth quaternion norms that vary", lambda lg: D.dmg_quat(lg, "vary"), {}, ("csv", "mcap"), E,
     {"truth-quat"}),
    ("a 30 s gap in the IMU record", D.dmg_gap, {}, ALL, W, {"imu-gaps"}),
]

#: what a reader cannot carry, and why (the report's table lists these too)
NOT_APPLICABLE = {
    ("rates and increments disagree", "mapped"): "a mapping maps rates or increments, not both",
    ("rates and increments disagree", "kfgins"): "KF-GINS IMU files hold increments only",
    ("rates and increments disagree", "mcap"): "sensor_msgs/Imu carries rates only",
    ("GPS covariance not positive definite", "mapped"): "a mapping gives sigmas (a diagonal covariance)",
    ("GPS covariance not positive definite", "kfgins"): "KF-GINS gives sigmas (a diagonal covariance)",
    ("truth with zero quaternions", "kfgins"): "KF-GINS truth is Euler angles",
    ("truth quaternion norms that vary", "kfgins"): "KF-GINS truth is Euler angles",
    ("truth quaternion norms that vary", "mapped"): "the mapped reader normalises each quaternion row "
                                                   "(a documented conversion); a zero one stays an error",
}

CASES = [(cls, kind, dmg, opts, sev, want) for cls, dmg, opts, kinds, sev, want in MATRIX for kind in kinds]


def _build(log, d, i, kind, dmg, opts):
    bad = dmg(log) if dmg is not None else log
    return D.write_kind(bad, d, f"c{i}", kind, **opts)


@pytest.mark.parametrize("i", range(len(CASES)), ids=[f"{c[0]} / {c[1]}" for c in CASES])
def test_class_in_reader(base, tmp_path, i):
    cls, kind, dmg, opts, sev, want = CASES[i]
    _root, log = base
    p = _build(log, tmp_path, i, kind, dmg, opts)
    if sev == "reader":
        with pytest.raises(LogError) as e:
            read_log(p)
        msg = str(e.value)
        assert want in msg and "\n" not in msg and str(p.name) in msg, msg
        return
    got = read_log(p)
    if sev == "reader-warning":
        w = [x for x in got.meta["warnings"] if want in x]
        assert len(w) == 1 and "\n" not in w[0], got.meta["warnings"]
        assert not validate(got, p).errors
        return
    rep = validate(got, p)
    found = [f for f in rep.findings if f.code in want]
    assert found, f"{cls} / {kind}: expected {want}, got {[(f.level, f.code, f.message) for f in rep.findings]}"
    assert all(c in CHECKS for c in want)
    assert found[0].level == sev, (found[0].level, found[0].message)
    assert "np.float" not in found[0].message and "\n" not in found[0].message
    if sev == E:
        assert rep.status()[found[0].code] == "error"
        with pytest.raises(ValidationError) as e:
            check_log(got, p)
        line = str(e.value)
        assert str(p) in line and "\n" not in line and f"--accept {e.value.finding.code}" in line, line
    else:
        assert not rep.errors, [(f.code, f.message) for f in rep.errors]


@pytest.mark.parametrize("kind", ALL)
def test_clean_log_in_every_reader_passes(base, tmp_path, kind):
    """No finding on the undamaged log in any reader (the checks do not fire on sound data)."""
    _root, log = base
    p = D.write_kind(log, tmp_path, "clean", kind)
    rep = validate(read_log(p), p)
    assert rep.findings == [], [(f.level, f.code, f.message) for f in rep.findings]
    assert set(rep.status().values()) == {"ok"}


@pytest.mark.parametrize("kind", ["mapped", "kfgins"])
def test_text_readers_take_bom_and_crlf(base, tmp_path, kind):
    """The text readers read a file with a UTF-8 BOM / CRLF line ends as the plain one."""
    _root, log = base
    opts = {"bom_crlf": True} if kind == "mapped" else {"crlf": True}
    a = read_log(D.write_kind(log, tmp_path, "plain", kind))
    b = read_log(D.write_kind(log, tmp_path, "crlf", kind, **opts))
    for stream in ("imu", "gps"):
        for k in ("t", "lat", "lon", "h", "gyro", "accel", "dtheta", "dv"):
            x = getattr(getattr(a, stream), k, None)
            if isinstance(x, np.ndarray):
                np.testing.assert_array_equal(getattr(getattr(b, stream), k), x, err_msg=f"{stream}.{k}")


def test_radians_without_truth_or_velocity_is_flagged(base, tmp_path):
    """A KF-GINS GNSS file in radians (no velocity) and no truth: the fixes sit in the ocean box
    |lat| <= pi/2 deg, |lon| <= pi deg (the Gulf of Guinea): not conclusive alone, a warning."""
    _root, log = base
    p = D.write_kfgins(D.dmg_radians(log), tmp_path / "rad_nt", truth=False)
    rep = validate(read_log(p), p)
    f = [x for x in rep.findings if x.code == "gps-latlon-radians"]
    assert f and f[0].level == W, [(x.level, x.code, x.message) for x in rep.findings]
    clean = validate(read_log(D.write_kfgins(log, tmp_path / "clean_nt", truth=False)), "x")
    assert "gps-latlon-radians" not in clean.codes()


@pytest.mark.parametrize("how,check", [("swapped", "gps-latlon-swapped"), ("lon-sign", "gps-latlon-swapped"),
                                       ("gyro-sign", "gyro-sign"), ("clean", None)])
def test_mirrored_track_without_truth_or_velocity(base, tmp_path, how, check):
    """A KF-GINS log without truth and GNSS velocity: the course of the fixes against the gyro, the
    accelerometer's centripetal force deciding which of the two is at fault (swapped lat/lon or a
    wrong E/W sign mirror the track; a reversed gyro disagrees with its own accelerometer)."""
    _root, log = base
    dm = {"swapped": D.dmg_swapped, "lon-sign": lambda lg: D.gps_with(lg, lon=-lg.gps.lon),
          "gyro-sign": lambda lg: D.imu_with(lg, gyro=-lg.imu.gyro, dtheta=-lg.imu.dtheta),
          "clean": lambda lg: lg}[how]
    p = D.write_kfgins(dm(log), tmp_path / how, truth=False)
    rep = validate(read_log(p), p)
    if check is None:
        assert rep.findings == [], [(f.code, f.message) for f in rep.findings]
        assert rep.facts["track_turn"]["ratio"] > 0.5
    else:
        f = [x for x in rep.findings if x.level == E]
        assert f and f[0].code == check, [(x.level, x.code, x.message) for x in rep.findings]
