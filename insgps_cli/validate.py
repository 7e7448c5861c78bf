"""The validation stage between the readers and the estimators (issue 4, issue 16 §1).

Every reader hands over a Log in our conventions (NED/FRD, SI, lat/lon rad). :func:`validate`
looks for the mistakes that silently ruin an INS/GPS result (a wrong unit, frame, sign or time
base, damaged rows, impossible values) and returns a :class:`Validation`: the cleaned log, the
findings, each with a severity and a stable check id, the status of every check that ran, and the
numbers measured (for ``insgps inspect``).

Severities
    ``ok``       the check ran and found nothing (:meth:`Validation.status`);
    ``warning``  something is off but the result is still sound (rows dropped and counted, a
                 stream partly outside the IMU span, no receiver covariance...);
    ``error``    the result would be meaningless: a confident diagnosis (accelerometer in g,
                 gyro in deg/s, FLU axes read as FRD, lat/lon swapped or in radians, IMU time in
                 ms, rates and increments that disagree, values no sensor produces, an invalid
                 GPS covariance or truth quaternion). ``replay`` stops with one line naming the
                 file, the stream, the evidence and the fix, exit code 3 (errors.EXIT_DATA).

Overrides. The user overrides an error only by declaring the truth: the unit or frame in a
``--mapping`` file (``[imu] units.accel = "g"``, ``frame = "FLU"``), ``--imu-frame`` for MCAP, or
``--accept CHECK`` naming the one check id (repeatable; never a blanket flag). An accepted error is
reported as a warning saying so, and the run goes on with what the check's cleaning did (e.g. the
fixes with an invalid covariance use the configured sigma). A few errors cannot be accepted because
nothing could run (:data:`NOT_ACCEPTABLE`). :data:`CHECKS` lists every id (formats/README.md
"Load-time checks" is the user's table).

Cleaning (all readers)
    Rows with NaN/Inf in a required field are dropped and counted per stream (IMU: time, gyro,
    accel and, when present, the increments; GPS: time, lat, lon, h - velocity and covariance may
    be NaN, meaning "absent"; magnetometer: time and field; truth: time, position, velocity,
    quaternion). More than half of the IMU rows bad is an error. Rows with values no sensor
    produces (|f| > 1e5 m/s^2, |omega| > 1e4 rad/s, increments beyond those rates x dt, |h| beyond
    -2e4 .. 1e8 m, |v| > 1e5 m/s) are dropped the same way; more than 1 % of a stream's rows is an
    error (a wrong unit or a damaged file). Out-of-order stamps are sorted (stable) and
    exact-duplicate stamps dropped (the first row kept), both counted. Gaps: IMU intervals longer
    than 2.5x the median IMU step, GPS intervals longer than 2.5x the median GPS period (an isolated
    missing fix, 2x, is not a gap) are counted with the largest and its time; the estimators never
    integrate across an IMU gap longer than ``[filter] max_imu_gap`` (they restart after it, see
    estimators/gaps.py).

Time base
    An IMU whose median step is longer than 1 s (no IMU samples that slowly), or an IMU and GPS
    whose spans differ by a factor near 1e3, 1e6 or 1e9 (one clock in ms, us or ns), is an error.

Rates and increments
    When a source gives both (gyro/accel and dtheta/dv), the increments are what the strapdown
    integrates and the rates what the other checks judge: over 1-s windows (sums, so that the
    sampling noise of either averages out) the increments are fitted as r x rates x dt; when the
    fit explains them (R^2 >= 0.9) r must be within 10 % of 1 for dv and 30 % for dtheta (57.3
    says increments in degrees). Without rotation the gyro fit explains nothing and no conclusion
    is drawn.

GPS covariance
    A fix whose covariance is all zero has none (the configured sigma is used, warning; the
    MCAP/RTKLIB/KF-GINS/mapped readers already read 0 as unknown); a negative variance or a matrix
    that is not positive definite is an error (``--accept gps-cov-invalid``: those fixes use the
    configured sigma).

Truth quaternion
    A zero or non-finite quaternion is an error (``--accept truth-quat`` drops those rows); norms
    that differ from 1 by one common factor (within 5 %) are normalised with a warning; norms that
    vary from row to row are an error (the columns do not hold a quaternion).

Accelerometer (gravity)
    The IMU is cut into 1-s windows. A window is *unaccelerated* when the accelerometer is steady
    (per-axis standard deviation below 5 % of the window's mean |f|: unit-free) and a velocity
    source (GPS velocity, else the truth) shows less than 0.3 m/s^2 of kinematic acceleration;
    *static* when, in addition, the speed is below 0.5 m/s. With at least 3 unaccelerated
    windows, the mean |f| over them must be within 5 % of normal gravity at the log's latitude
    and height (earth.gravity); otherwise the median of the window means over the whole log is
    used with a looser 25 % tolerance (turns add v*omega to |f|: the 300 m/s circle gives +2 %).
    A ratio |f|/gamma near 1/9.80665 says "units of g", near 102 "mg (or cm/s^2)", near 3.28
    "ft/s^2", near the IMU step dt "velocity increments per sample, not rates" (errors). Outside
    the tolerance without a unit explanation: a warning, an error beyond twice the tolerance. The
    mean direction of f over the same windows: a level FRD IMU at rest measures (0, 0, -g); a z
    component above +0.7 |f| says z points up (FLU/ENU axes, or the accelerometer sign
    reversed: error); gravity along body x or y (|component| > 0.9 |f|) says the body axes are
    not FRD as mounted (pitch or roll near 90 deg: a warning, a vehicle may stand that way).

Gyro units (deg/s vs rad/s). The rule must not fire on real rad/s data, so it rests on
    evidence that does not depend on the sensor's bias, in this order:

    1. Turns (decisive when available, errors): over consecutive velocity samples (GPS velocity, else
       the truth; not a GPS velocity the GPS checks found inconsistent with the track) with
       horizontal speed >= 3 m/s, the course change dchi is compared with the
       gyro's rotation about the apparent vertical, dpsi = (sum omega dt) . d, d = -mean f / |f|
       over the same interval (unit-free, and consistent for FLU-flipped data since gyro and
       accel flip together). Needs >= 10 intervals, sum |dchi| >= 30 deg and R^2 >= 0.8. When
       the turn rate varies (figure-eights, real drives) the fit is dpsi = r dchi + b dt (b
       absorbs bias and earth rate); over a steady turn bias and turn are confounded, the fit
       dpsi = r dchi gives r = 1 + bias / rate, and it is used only when the turn rate is at
       least 2 x 0.02 rad/s (0.02 rad/s: above any residual bias expected, the thesis preset's
       reach 0.017), with every tolerance below widened by 0.02 / rate. r = 1 (+-25 %) is fine;
       57.3 (+-35 %) means deg/s; 1/57.3 means rates 57x too small (rad/s declared as deg/s);
       -1 (+-25 %) means gyro and accelerometer axes disagree (one of them FLU); any other
       well-determined r (varying turns only) a scale error. Without turning or with a poor fit
       (a drone flying sideways: heading and course uncoupled), nothing is concluded.
    2. Range (error): more than 0.1 % (and at least 3) of the samples above 35 rad/s (2000 deg/s, the
       full scale of nearly every MEMS gyro) or a median 1-s |mean omega| above 2 pi rad/s (a
       sustained turn per second) means deg/s.
    3. Earth rate at rest (a warning: "may be"): over the longest static run (>= 10 s, GPS/truth speed < 0.5 m/s, the
       run mean known to better than 5 % of 57.3 Omega) the mean gyro vector's component along
       the vertical and its horizontal magnitude are compared with 57.3 x the earth rate
       (-Omega sin lat, Omega cos lat). A match within 10 % of 57.3 Omega suggests deg/s (the
       message says "may be"). Measured by a Monte Carlo over random headings and Gaussian
       biases (2e6 draws per case, latitudes 0, 36.5, 60 deg): detection of deg/s data 99 % for
       gyro biases of 0.5 deg/h per axis, 68 % for 1 deg/h, 12 % for 3 deg/h (navigation and
       good tactical grades only); false alarms on rad/s data 0 for biases of 100 deg/h or
       less, 0.5-1.0 % for 0.1 deg/s per axis (consumer MEMS; the rtklibexplorer walk log, a
       consumer IMU in rad/s after its mapping, matches at rest within 16 %: outside the 10 %,
       and its 18-s run is too noisy anyway). Consumer gyros are caught by rule 1 instead as
       soon as the vehicle turns.

GPS
    |lat| > 90 deg or |lon| > 180 deg is an error naming the first bad fix (with a hint when the
    other column would be in range: swapped columns). Swapped lat/lon within range is detected
    (a) against the truth when present (fixes > 1 km from the truth, < 1 km once swapped) and
    (b) against the GPS velocity: the central-difference velocity of the fixes is compared with
    the reported velocity (>= 10 fixes at >= 3 m/s, checked only when they disagree by more than
    50 % of the speed); swapped columns give north <- east / cos(true lat) and east <- north x
    cos(true lon), a velocity in ENU order north <- east and east <- north: the two are told
    apart when those cosines differ from 1 by more than 10 %, else the message names both; a
    speed ratio near 1/57 says lat/lon in radians read as degrees. All of these are errors, as is
    a velocity that disagrees with the track for no known reason. A fix-to-fix speed above
    1000 m/s is a jump (warning). No covariance: warning with what the EKF then uses (the [gps]
    sigma_pos / sigma_vel of the tuning). GPS times that do not overlap the IMU: error (with a
    hint when the offset is a leap-second count, a week, or a whole epoch); more than 10 % of
    the fixes outside the IMU span: warning. Magnetometer and truth not overlapping: warning.

Magnetometer: a median |B| outside 2 uT..2 mT is not tesla (gauss, uT or nT are suggested; a
warning: only the observer uses it).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import earth
from .errors import LogError, UsageError
from .log import Gps, Imu, Log, Mag, Truth

GAP_FACTOR = 2.5
WINDOW_S = 1.0
STATIC_SPEED = 0.5            # m/s
UNACCEL = 0.3                 # m/s^2 kinematic acceleration
ACCEL_STEADY = 0.05           # per-axis std / |mean f| within a window
GRAVITY_TOL_STATIC = 0.05
GRAVITY_TOL_LOOSE = 0.25
MIN_TURN_SPEED = 3.0          # m/s
JUMP_SPEED = 1000.0           # m/s
GYRO_FULL_SCALE = 35.0        # rad/s (2000 deg/s)
EARTH_RATE_MATCH = 0.10       # rule 3 tolerance, relative to 57.3 x earth rate
GYRO_BIAS_MAX = 0.02          # rad/s: larger than any residual gyro bias we expect (thesis: <= 0.017)
R2D = 180.0 / math.pi
GYRO_DEG_FIX = 'declare it ([imu] units.gyro = "deg/s" in a --mapping file) or convert'

#: what the EKF uses when the receiver gives no covariance (config.py _BASE / THESIS [gps] tables)
NO_COV_NOTE = ("the [gps] sigma_pos of the tuning is used instead (default tuning 2, 2, 4 m N/E/D; "
               "--preset thesis 0.1 m; set [gps] sigma_pos in --config to match the receiver)")
NO_VEL_COV_NOTE = "the [gps] sigma_vel of the tuning is used (0.1 m/s in the default and thesis tunings)"


#: values no sensor produces (in SI after the reader's conversions): a wrong unit or a damaged row
ACCEL_IMPOSSIBLE = 1e5        # m/s^2 (10 000 g)
GYRO_IMPOSSIBLE = 1e4         # rad/s
H_RANGE = (-2e4, 1e8)         # m
VEL_IMPOSSIBLE = 1e5          # m/s
IMPOSSIBLE_ERROR_FRACTION = 0.01
IMU_STEP_MAX = 1.0            # s: no IMU samples more slowly
INCR_TOL_ACCEL = 0.10         # sum |dv| / sum |f dt| within 10 %
INCR_TOL_GYRO = 0.30          # sum |dtheta| / sum |omega dt| within 30 % (noise-dominated at rest)
QUAT_NORM_TOL = 1e-3          # |q| within this of 1: read as unit
QUAT_SCALE_SPREAD = 0.05      # a common non-unit scale: normalised when the norms agree within 5 %

#: every check id: (stream, what it looks at). Errors can be overridden with --accept ID.
CHECKS = {
    "imu-nan": ("imu", "rows with NaN/Inf dropped"),
    "imu-mostly-bad": ("imu", "more than half of the IMU rows unusable"),
    "imu-too-short": ("imu", "fewer than 2 usable IMU samples"),
    "imu-impossible": ("imu", "values no sensor produces (|f| > 1e5 m/s^2, |omega| > 1e4 rad/s)"),
    "imu-unsorted": ("imu", "time stamps going backwards (sorted)"),
    "imu-duplicates": ("imu", "duplicate time stamps (dropped)"),
    "imu-gaps": ("imu", "gaps in the IMU record (the estimators restart after those longer than "
                        "[filter] max_imu_gap)"),
    "imu-time-units": ("imu", "IMU step longer than 1 s, or IMU and GPS clocks in units 1e3/1e6/1e9 apart"),
    "imu-increments": ("imu", "rates and increments of the same IMU that disagree"),
    "accel-units": ("imu", "accelerometer in g, mg, ft/s^2 or increments instead of m/s^2"),
    "accel-gravity": ("imu", "|specific force| at rest far from normal gravity"),
    "accel-z-up": ("imu", "specific force along +z at rest: FLU/ENU axes read as FRD"),
    "accel-tilted": ("imu", "gravity along body x or y"),
    "gyro-deg": ("imu", "gyro in deg/s instead of rad/s"),
    "gyro-scale": ("imu", "gyro rates scaled (rad/s declared as deg/s, or another factor)"),
    "gyro-sign": ("imu", "gyro turning against the course (gyro and accelerometer in different frames)"),
    "gps-nan": ("gps", "fixes with NaN/Inf dropped"),
    "gps-impossible": ("gps", "heights or velocities no receiver reports"),
    "gps-unsorted": ("gps", "time stamps going backwards (sorted)"),
    "gps-duplicates": ("gps", "duplicate time stamps (dropped)"),
    "gps-lat-range": ("gps", "|latitude| > 90 deg"),
    "gps-lon-range": ("gps", "|longitude| > 180 deg"),
    "gps-gaps": ("gps", "gaps between fixes"),
    "gps-no-overlap": ("gps", "GPS times not overlapping the IMU"),
    "gps-partial-overlap": ("gps", "more than 10 % of the fixes outside the IMU span"),
    "gps-no-cov": ("gps", "no receiver covariance (configured sigma used)"),
    "gps-partial-cov": ("gps", "some fixes without covariance"),
    "gps-cov-zero": ("gps", "all-zero covariance, read as unknown"),
    "gps-cov-invalid": ("gps", "negative variance or covariance not positive definite"),
    "gps-vel-no-cov": ("gps", "velocities without covariance"),
    "gps-jumps": ("gps", "fix-to-fix speed above 1000 m/s"),
    "gps-latlon-swapped": ("gps", "latitude and longitude exchanged"),
    "gps-latlon-radians": ("gps", "latitude/longitude in radians read as degrees"),
    "gps-vel-enu": ("gps", "velocity in ENU order given as NED"),
    "gps-vel-mismatch": ("gps", "GPS velocity disagreeing with the motion of the fixes"),
    "gps-truth-distance": ("gps", "fixes far from the truth trajectory"),
    "mag-nan": ("mag", "rows with NaN/Inf dropped"),
    "mag-unsorted": ("mag", "time stamps going backwards (sorted)"),
    "mag-duplicates": ("mag", "duplicate time stamps (dropped)"),
    "mag-no-overlap": ("mag", "magnetometer times not overlapping the IMU"),
    "mag-partial-overlap": ("mag", "magnetometer partly outside the IMU span"),
    "mag-units": ("mag", "median |B| not in tesla"),
    "truth-nan": ("truth", "rows with NaN/Inf dropped"),
    "truth-impossible": ("truth", "heights or velocities no vehicle has"),
    "truth-unsorted": ("truth", "time stamps going backwards (sorted)"),
    "truth-duplicates": ("truth", "duplicate time stamps (dropped)"),
    "truth-range": ("truth", "latitude/longitude out of range"),
    "truth-quat": ("truth", "zero, non-finite or non-unit quaternions"),
    "truth-no-overlap": ("truth", "truth times not overlapping the IMU"),
    "truth-partial-overlap": ("truth", "truth partly outside the IMU span"),
}
#: errors nothing could run after, whatever the user declares
NOT_ACCEPTABLE = {"imu-mostly-bad", "imu-too-short", "gps-no-overlap"}
SEVERITIES = ("ok", "warning", "error")


@dataclass
class Finding:
    level: str          # "warning" | "error" (a check that found nothing is "ok": Validation.status)
    stream: str         # "imu" | "gps" | "mag" | "truth" | "log"
    code: str           # the check id (CHECKS; --accept ID)
    message: str        # one line, names the stream, gives the evidence and suggests the fix
    record: str | None = None   # for LogError: the record / row / time
    accepted: bool = False      # an error turned into a warning by --accept

    def __str__(self):
        return self.message


@dataclass
class Validation:
    log: Log
    findings: list[Finding] = field(default_factory=list)
    facts: dict[str, Any] = field(default_factory=dict)
    ran: set[str] = field(default_factory=set)       # check ids evaluated

    @property
    def warnings(self) -> list[Finding]:
        return [f for f in self.findings if f.level == "warning"]

    @property
    def errors(self) -> list[Finding]:
        return [f for f in self.findings if f.level == "error"]

    def codes(self) -> set[str]:
        return {f.code for f in self.findings}

    def status(self) -> dict[str, str]:
        """{check id: "ok" | "warning" | "error"} for every check that ran (the worst finding)."""
        out = {c: "ok" for c in sorted(self.ran)}
        for f in self.findings:
            if out.get(f.code) != "error":
                out[f.code] = f.level
        return out


SanityReport = Validation       # the former name


class ValidationError(LogError):
    """A check error: one line naming the file, the stream, the evidence and the fix."""

    def __init__(self, path, finding: Finding):
        self.finding = finding
        msg = finding.message
        if finding.code not in NOT_ACCEPTABLE:
            msg += f" [check {finding.code}; to run anyway: --accept {finding.code}]"
        super().__init__(path, finding.record, msg)


def check_accept_ids(accept) -> tuple[str, ...]:
    """The --accept values, checked against :data:`CHECKS` (UsageError naming the known ids)."""
    out = []
    for a in accept or ():
        for c in str(a).split(","):
            c = c.strip()
            if not c:
                continue
            from .health import RESULT_CHECKS

            if c not in CHECKS and c not in RESULT_CHECKS:
                raise UsageError(f"--accept {c}: unknown check id (known: {', '.join([*CHECKS, *RESULT_CHECKS])})")
            if c in NOT_ACCEPTABLE:
                raise UsageError(f"--accept {c}: this check cannot be accepted (nothing can run without "
                                 f"what it found missing: {CHECKS[c][1]})")
            out.append(c)
    return tuple(dict.fromkeys(out))


def validate(log: Log, path=None, accept=()) -> Validation:
    """All checks, then the --accept overrides: an accepted error becomes a warning that says so.
    Never raises for bad data."""
    acc = set(check_accept_ids(accept))
    rep = run_checks(log, path)
    for f in rep.findings:
        if f.level == "error" and f.code in acc:
            f.level, f.accepted = "warning", True
            f.message += f" (accepted with --accept {f.code})"
    return rep


def _validate_whole(log: Log, path=None, accept=()) -> Validation:
    """The whole-log validation (the reference the streamed :class:`Checker` is tested against)."""
    return validate(log, path, accept)


def check_log(log: Log, path, accept=()) -> tuple[Log, list[str]]:
    """(cleaned log, warning lines: the reader's then ours); raises :class:`ValidationError` (a
    LogError, exit 3) for the first error that was not accepted."""
    rep = validate(log, path, accept)
    if rep.errors:
        raise ValidationError(path, rep.errors[0])
    return rep.log, [str(w) for w in reader_warnings(log)] + [f.message for f in rep.warnings]


def reader_warnings(log: Log) -> list[str]:
    w = log.meta.get("warnings") if isinstance(log.meta, dict) else None
    if isinstance(w, (list, tuple)):
        return [str(x) for x in w]
    return [str(w)] if w else []


# ------------------------------------------------------------------------------------------------
def _labels(log: Log) -> dict[str, str]:
    """Role -> "IMU (/imu/data)" using the reader's stream list when there is one."""
    names = {"imu": "IMU", "gps": "GPS", "vel": "GPS velocity", "mag": "magnetometer", "truth": "truth"}
    out = dict(names)
    streams = log.meta.get("streams") if isinstance(log.meta, dict) else None
    if isinstance(streams, list):
        for s in streams:
            if isinstance(s, dict) and s.get("role") in names and s.get("source"):
                out[s["role"]] = f"{names[s['role']]} ({s['source']})"
    return out


def _fmt_t(t) -> str:
    return f"t = {float(t):.3f} s"


def _array_fields(obj) -> list[str]:
    n = len(obj.t)
    return [f.name for f in dataclasses.fields(obj)
            if isinstance(getattr(obj, f.name), np.ndarray) and getattr(obj, f.name).shape[:1] == (n,)]


def _take(obj, idx):
    return dataclasses.replace(obj, **{k: getattr(obj, k)[idx] for k in _array_fields(obj)})


def _finite_rows(*arrays) -> np.ndarray:
    ok = None
    for a in arrays:
        if a is None:
            continue
        a = np.asarray(a, dtype=float)
        a = a.reshape(len(a), -1)
        # column by column: 4 ms for (720k, 3) against 23 ms for isfinite(a).all(axis=1)
        m = np.isfinite(a[:, 0]) if a.shape[1] else np.ones(len(a), bool)
        for j in range(1, a.shape[1]):
            m &= np.isfinite(a[:, j])
        ok = m if ok is None else ok & m
    return ok


def _clean_stream(obj, required: list[str], key: str, label: str, rep: SanityReport):
    """Drop non-finite rows, sort, drop duplicate stamps. Returns the cleaned object (or None when
    nothing is left) and the number of bad rows."""
    obj = dataclasses.replace(obj, t=np.asarray(obj.t, dtype=float))
    n = len(obj.t)
    if n == 0:
        return obj, 0
    ok = _finite_rows(obj.t, *[getattr(obj, k) for k in required])
    nbad = int(n - ok.sum())
    if nbad:
        first = int(np.flatnonzero(~ok)[0])
        what = ", ".join(k for k in ["t", *required] if getattr(obj, k) is not None)
        rep.findings.append(Finding(
            "warning", key, f"{key}-nan",
            f"{label}: {nbad} of {n} rows with NaN/Inf in {what} dropped (first: row {first + 1}"
            + (f", {_fmt_t(obj.t[first])})" if np.isfinite(obj.t[first]) else ")")))
        obj = _take(obj, ok)
    t = obj.t
    if len(t) > 1 and (np.diff(t) < 0).any():
        nback = int((np.diff(t) < 0).sum())
        first = int(np.flatnonzero(np.diff(t) < 0)[0]) + 1
        rep.findings.append(Finding(
            "warning", key, f"{key}-unsorted",
            f"{label}: {nback} time stamp{'s go' if nback > 1 else ' goes'} backwards (first at row {first + 1}, "
            f"{_fmt_t(t[first])}); "
            "rows sorted by time"))
        obj = _take(obj, np.argsort(t, kind="stable"))
        t = obj.t
    if len(t) > 1 and (np.diff(t) == 0).any():
        dup = np.concatenate([[False], np.diff(t) == 0])
        ndup = int(dup.sum())
        rep.findings.append(Finding(
            "warning", key, f"{key}-duplicates",
            f"{label}: {ndup} rows with a duplicate time stamp dropped (first at {_fmt_t(t[dup][0])}; "
            "the first row of each stamp kept)"))
        obj = _take(obj, ~dup)
    return obj, nbad


def _gaps(t: np.ndarray) -> dict | None:
    if len(t) < 3:
        return None
    dt = np.diff(t)
    med = float(np.median(dt))
    if not med > 0:
        return None
    big = dt > GAP_FACTOR * med
    out = {"median_step_s": med, "count": int(big.sum()), "largest_s": None, "largest_at_s": None,
           "missing_s": float((dt[big] - med).sum())}
    if big.any():
        k = int(np.argmax(dt))
        out["largest_s"] = float(dt[k])
        out["largest_at_s"] = float(t[k])
    return out


def _gap_finding(key, label, g, what):
    return Finding("warning", key, f"{key}-gaps",
                   f"{label}: {g['count']} gap{'s' if g['count'] != 1 else ''} longer than {GAP_FACTOR:g}x the median "
                   f"{what} ({g['median_step_s']:.4g} s); largest {g['largest_s']:.3f} s at {_fmt_t(g['largest_at_s'])}, "
                   f"{g['missing_s']:.1f} s missing in total")


def _ned_delta(lat, lon, h):
    """Consecutive displacements [m] (north, east, down) between geodetic points (rad, m)."""
    rm, rn = earth.radii(lat[:-1])
    dn = np.diff(lat) * (rm + h[:-1])
    dlon = (np.diff(lon) + np.pi) % (2 * np.pi) - np.pi
    de = dlon * (rn + h[:-1]) * np.cos(lat[:-1])
    dd = -np.diff(h)
    return np.column_stack([dn, de, dd])


def _horizontal_distance(lat1, lon1, lat2, lon2):
    """Great-circle distance [m] on a sphere of the mean radius (only used for km-scale checks)."""
    s = np.sin((lat2 - lat1) / 2) ** 2 + np.cos(lat1) * np.cos(lat2) * np.sin((lon2 - lon1) / 2) ** 2
    return 2 * 6371000.0 * np.arcsin(np.sqrt(np.clip(s, 0, 1)))


# ------------------------------------------------------------------------------------------------
def run_checks(log: Log, path=None) -> SanityReport:
    """All checks; never raises for bad data (errors are findings of level "error")."""
    with np.errstate(all="ignore"):     # absurd values are findings, not numpy warnings on stderr
        return _run_checks(log, path)


def _run_checks(log: Log, path) -> SanityReport:
    rep = SanityReport(log=log)
    lab = _labels(log)
    facts = rep.facts

    # ---- IMU cleaning
    imu = log.imu
    n_imu = len(imu.t)
    req = ["gyro", "accel"] + [k for k in ("dtheta", "dv") if getattr(imu, k) is not None]
    rep.ran.update({"imu-nan", "imu-mostly-bad", "imu-too-short", "imu-unsorted", "imu-duplicates", "imu-impossible"})
    imu, nbad = _clean_stream(imu, req, "imu", lab["imu"], rep)
    if n_imu and nbad > 0.5 * n_imu:
        rep.findings.append(Finding("error", "imu", "imu-mostly-bad",
                                    f"{lab['imu']}: {nbad} of {n_imu} rows have NaN/Inf values; the IMU data is "
                                    "unusable (check the columns/fields and units of the source)"))
        return rep
    imu = _drop_impossible_imu(imu, lab["imu"], rep)
    if len(imu.t) < 2:
        rep.findings.append(Finding("error", "imu", "imu-too-short",
                                    f"{lab['imu']}: {len(imu.t)} usable samples; at least 2 are needed"))
        return rep

    # ---- GPS range (on the rows as read, so that the row number is the reader's)
    gps = log.gps
    if gps is not None and len(gps.t):
        rep.ran.update({"gps-lat-range", "gps-lon-range"})
        gps = _check_gps_range(gps, lab["gps"], rep)
    if gps is not None and len(gps.t):
        rep.ran.update({"gps-nan", "gps-unsorted", "gps-duplicates", "gps-impossible"})
        gps, _ = _clean_stream(gps, ["lat", "lon", "h"], "gps", lab["gps"], rep)
        gps = _drop_impossible_nav(gps, "gps", lab["gps"], rep)
    mag = log.mag
    if mag is not None and len(mag.t):
        rep.ran.update({"mag-nan", "mag-unsorted", "mag-duplicates"})
        mag, _ = _clean_stream(mag, ["field"], "mag", lab["mag"], rep)
    truth = log.truth
    if truth is not None and len(truth.t):
        rep.ran.update({"truth-range", "truth-nan", "truth-unsorted", "truth-duplicates", "truth-impossible",
                        "truth-quat"})
        truth = _check_truth_range(truth, lab["truth"], rep)
        if truth is not None:
            truth, _ = _clean_stream(truth, ["lat", "lon", "h", "vel", "quat"], "truth", lab["truth"], rep)
            truth = _drop_impossible_nav(truth, "truth", lab["truth"], rep)
            truth = _check_truth_quat(truth, lab["truth"], rep)
    if gps is not None and len(gps.t):
        rep.ran.update({"gps-cov-zero", "gps-cov-invalid"})
        gps = _check_gps_cov_values(gps, lab["gps"], rep)
    clean = log.with_(imu=imu, gps=gps, mag=mag, truth=truth)
    rep.log = clean

    # ---- time: base, gaps and overlap
    rep.ran.update({"imu-gaps", "imu-time-units"})
    time_ok = _check_time_units(imu, gps, lab, rep)
    g = _gaps(imu.t)
    facts["imu_gaps"] = g
    if g and g["count"] and time_ok:
        rep.findings.append(_gap_finding("imu", lab["imu"], g, "IMU step"))
    t_imu = (float(imu.t[0]), float(imu.t[-1]))
    if gps is not None and len(gps.t):
        rep.ran.update({"gps-gaps", "gps-no-overlap", "gps-partial-overlap"})
        g = _gaps(gps.t)
        facts["gps_gaps"] = g
        if g and g["count"]:
            rep.findings.append(_gap_finding("gps", lab["gps"], g, "GPS period"))
        _check_overlap(gps.t, t_imu, "gps", lab["gps"], rep, error=True)
    if mag is not None and len(mag.t):
        rep.ran.update({"mag-no-overlap", "mag-partial-overlap"})
        _check_overlap(mag.t, t_imu, "mag", lab["mag"], rep, error=False)
    if truth is not None and len(truth.t):
        rep.ran.update({"truth-no-overlap", "truth-partial-overlap"})
        _check_overlap(truth.t, t_imu, "truth", lab["truth"], rep, error=False)

    lat_ref, h_ref = _reference_position(clean)
    facts["reference_lat_deg"] = None if lat_ref is None else math.degrees(lat_ref)

    # ---- GPS content
    if gps is not None and len(gps.t):
        rep.ran.update({"gps-no-cov", "gps-partial-cov", "gps-vel-no-cov", "gps-jumps"})
        _check_gps_cov(gps, lab["gps"], rep)
        _check_gps_jumps(gps, lab["gps"], rep)
        if truth is not None:
            rep.ran.update({"gps-latlon-swapped", "gps-latlon-radians", "gps-truth-distance"})
        _check_gps_truth(gps, truth, lab["gps"], rep)
        if not {"gps-latlon-swapped", "gps-latlon-radians"} & rep.codes():
            if gps.vel is not None:
                rep.ran.update({"gps-latlon-swapped", "gps-latlon-radians", "gps-vel-enu", "gps-vel-mismatch"})
            _check_gps_vel_consistency(gps, lab["gps"], rep)
        if not {"gps-latlon-swapped", "gps-latlon-radians"} & rep.codes():
            rep.ran.add("gps-latlon-radians")
            _check_radians_box(gps, lab["gps"], rep)

    # ---- IMU physics
    rep.ran.update({"imu-increments", "accel-units", "accel-gravity", "accel-z-up", "accel-tilted", "gyro-deg",
                    "gyro-scale", "gyro-sign"})
    if time_ok:
        _check_increments(imu, lab["imu"], rep)
    # a GPS velocity that disagrees with the track (wrong frame or order) must not judge the gyro
    suspect = {"gps-vel-enu", "gps-latlon-swapped", "gps-vel-mismatch", "gps-latlon-radians"} & rep.codes()
    vel_src = _velocity_source(None if suspect else gps, truth)
    if time_ok:
        win = _windows(imu, vel_src)
        _check_gravity(imu, win, lat_ref, h_ref, lab["imu"], rep)
        _check_gyro(imu, win, vel_src, lat_ref, lab["imu"], rep)
        if vel_src is None and gps is not None and not rep.errors:
            rep.ran.add("gps-latlon-swapped")
            _check_track_mirror(imu, gps, win, lab, rep)

    if mag is not None and len(mag.t):
        rep.ran.add("mag-units")
        _check_mag(mag, lab["mag"], rep)
    rank = {"log": 0, "imu": 1, "gps": 2, "mag": 3, "truth": 4}
    rep.findings.sort(key=lambda f: (f.level != "error", rank.get(f.stream, 9)))
    return rep


def _fraction_error(nbad: int, n: int) -> bool:
    return nbad > IMPOSSIBLE_ERROR_FRACTION * n


def _drop_impossible_imu(imu: Imu, label: str, rep: SanityReport) -> Imu:
    """Rows with values no IMU produces dropped; more than 1 % of them an error."""
    n = len(imu.t)
    if n == 0:
        return imu
    a = np.linalg.norm(np.asarray(imu.accel, float), axis=1)
    w = np.linalg.norm(np.asarray(imu.gyro, float), axis=1)
    bad = (a > ACCEL_IMPOSSIBLE) | (w > GYRO_IMPOSSIBLE)
    if imu.dv is not None and imu.dtheta is not None and n > 1:
        step = max(float(np.median(np.diff(imu.t))), 0.0)
        if step > 0:
            bad |= (np.linalg.norm(np.asarray(imu.dv, float), axis=1) > ACCEL_IMPOSSIBLE * 10 * step)
            bad |= (np.linalg.norm(np.asarray(imu.dtheta, float), axis=1) > GYRO_IMPOSSIBLE * 10 * step)
    nb = int(bad.sum())
    if not nb:
        return imu
    k = int(np.flatnonzero(bad)[0])
    worst_a, worst_w = float(a[bad].max()), float(w[bad].max())
    ev = (f"{nb} of {n} rows with values no IMU produces (|f| up to {worst_a:.4g} m/s^2, |omega| up to "
          f"{worst_w:.4g} rad/s, limits {ACCEL_IMPOSSIBLE:g} and {GYRO_IMPOSSIBLE:g}; first at row {k + 1}, "
          f"{_fmt_t(imu.t[k])})")
    if _fraction_error(nb, n):
        rep.findings.append(Finding("error", "imu", "imu-impossible",
                                    f"{label}: {ev}: more than {100 * IMPOSSIBLE_ERROR_FRACTION:g} % of the rows, a "
                                    "wrong unit or a damaged file (check the units of the source; they are "
                                    "dropped with --accept imu-impossible)", f"IMU row {k + 1}"))
    else:
        rep.findings.append(Finding("warning", "imu", "imu-impossible", f"{label}: {ev}: dropped as damaged rows"))
    return _take(imu, ~bad)


def _drop_impossible_nav(obj, key: str, label: str, rep: SanityReport):
    """GPS/truth rows whose height no receiver reports dropped; impossible velocities: the GPS's set
    to NaN (position kept), the truth's rows dropped. More than 1 % an error."""
    n = len(obj.t)
    if n == 0:
        return obj
    h = np.asarray(obj.h, float)
    bad_h = (h < H_RANGE[0]) | (h > H_RANGE[1])
    bad_v = np.zeros(n, bool)
    if obj.vel is not None:
        with np.errstate(invalid="ignore"):
            bad_v = np.linalg.norm(np.asarray(obj.vel, float), axis=1) > VEL_IMPOSSIBLE
    nb = int((bad_h | bad_v).sum())
    if not nb:
        return obj
    k = int(np.flatnonzero(bad_h | bad_v)[0])
    what = "fixes" if key == "gps" else "rows"
    parts = []
    if bad_h.any():
        parts.append(f"heights up to {float(np.abs(h[bad_h]).max()):.4g} m (range {H_RANGE[0]:g} .. {H_RANGE[1]:g})")
    if bad_v.any():
        parts.append(f"speeds up to {float(np.linalg.norm(obj.vel[bad_v], axis=1).max()):.4g} m/s "
                     f"(limit {VEL_IMPOSSIBLE:g})")
    ev = f"{nb} of {n} {what} with values no {'receiver' if key == 'gps' else 'vehicle'} reports: {', '.join(parts)}; " \
         f"first at row {k + 1}, {_fmt_t(obj.t[k])}"
    if _fraction_error(nb, n):
        rep.findings.append(Finding("error", key, f"{key}-impossible",
                                    f"{label}: {ev}: a wrong unit or a damaged file (with --accept {key}-impossible they are dropped)",
                                    f"{key} row {k + 1}"))
    else:
        rep.findings.append(Finding("warning", key, f"{key}-impossible", f"{label}: {ev}: dropped as damaged rows"))
    if key == "gps" and obj.vel is not None:
        vel = np.array(obj.vel, float)
        vel[bad_v] = np.nan
        obj = dataclasses.replace(obj, vel=vel)
        return _take(obj, ~bad_h)
    return _take(obj, ~(bad_h | bad_v))


def _check_truth_quat(tr: Truth, label: str, rep: SanityReport) -> Truth | None:
    q = np.asarray(tr.quat, float)
    n = len(q)
    if n == 0:
        return tr
    nq = np.linalg.norm(q, axis=1)
    zero = ~(nq > 1e-6)
    if zero.any():
        k = int(np.flatnonzero(zero)[0])
        rep.findings.append(Finding(
            "error", "truth", "truth-quat",
            f"{label}: {int(zero.sum())} of {n} rows have a zero quaternion (first at row {k + 1}, {_fmt_t(tr.t[k])}): "
            "no attitude, so the attitude errors and NEES would be undefined; fix the truth's qw, qx, qy, qz "
            "columns (with --accept truth-quat those rows are dropped)", f"truth row {k + 1}"))
        tr = _take(tr, ~zero)
        nq = nq[~zero]
        if not len(tr.t):
            return None
    off = np.abs(nq - 1.0) > QUAT_NORM_TOL
    if off.any():
        med = float(np.median(nq))
        spread = float(np.max(np.abs(nq / med - 1.0)))
        if spread <= QUAT_SCALE_SPREAD:
            rep.findings.append(Finding(
                "warning", "truth", "truth-quat",
                f"{label}: the quaternions have norm {med:.4g} (not 1; {int(off.sum())} of {len(nq)} rows off by more "
                f"than {QUAT_NORM_TOL:g}): normalised"))
        else:
            k = int(np.flatnonzero(off)[0])
            rep.findings.append(Finding(
                "error", "truth", "truth-quat",
                f"{label}: quaternion norms vary from {float(nq.min()):.4g} to {float(nq.max()):.4g} ({int(off.sum())} "
                f"of {len(nq)} rows not unit; first at row {k + 1}, {_fmt_t(tr.t[k])}): these columns do not hold a "
                "unit quaternion (check the qw, qx, qy, qz order and content; with --accept truth-quat they are normalised)",
                f"truth row {k + 1}"))
        tr = dataclasses.replace(tr, quat=q[~zero] / nq[:, None] if zero.any() else q / nq[:, None])
    return tr


def _check_gps_cov_values(gps: Gps, label: str, rep: SanityReport) -> Gps:
    """All-zero covariances read as unknown (warning); negative or not positive definite ones an
    error, replaced by unknown (NaN) when accepted."""
    out = {}
    for key, what in (("pos_cov", "position"), ("vel_cov", "velocity")):
        c = getattr(gps, key)
        if c is None:
            continue
        c = np.array(c, float).reshape(len(gps.t), 3, 3)
        fin = np.isfinite(c.reshape(len(c), 9)).all(axis=1)
        zero = fin & np.all(c.reshape(len(c), 9) == 0.0, axis=1)
        if zero.any():
            c[zero] = np.nan
            rep.findings.append(Finding(
                "warning", "gps", "gps-cov-zero",
                f"{label}: {int(zero.sum())} of {len(c)} fixes have an all-zero {what} covariance, read as unknown "
                f"(as every reader does): " + (NO_COV_NOTE if key == "pos_cov" else NO_VEL_COV_NOTE)))
        test = fin & ~zero
        bad = np.zeros(len(c), bool)
        if test.any():
            ct = c[test]
            sym = 0.5 * (ct + np.swapaxes(ct, 1, 2))
            asym = np.abs(ct - np.swapaxes(ct, 1, 2)).max(axis=(1, 2)) > 1e-6 * np.abs(ct).max(axis=(1, 2))
            diag = np.diagonal(ct, axis1=1, axis2=2)
            eig = np.linalg.eigvalsh(sym)
            b = (diag <= 0).any(axis=1) | (eig[:, 0] <= 0) | asym
            bad[np.flatnonzero(test)[b]] = True
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            ck = c[k]
            dk = np.diagonal(ck)
            ev = ("a negative or zero variance" if (dk <= 0).any() else
                  "not symmetric" if np.abs(ck - ck.T).max() > 1e-6 * np.abs(ck).max() else "not positive definite")
            rep.findings.append(Finding(
                "error", "gps", "gps-cov-invalid",
                f"{label}: {int(bad.sum())} of {len(c)} fixes have an invalid {what} covariance (first at fix {k + 1}, "
                f"{_fmt_t(gps.t[k])}: {ev}, diagonal {', '.join(f'{float(x):.4g}' for x in dk)} m^2"
                f"{'' if key == 'pos_cov' else '/s^2'}); check the covariance columns/fields and their units "
                "(with --accept gps-cov-invalid those fixes use the configured [gps] sigma)", f"GPS fix {k + 1}"))
            c[bad] = np.nan
        out[key] = c
    return dataclasses.replace(gps, **out) if out else gps


def _check_time_units(imu: Imu, gps: Gps | None, lab, rep: SanityReport) -> bool:
    """IMU step longer than a second, or IMU and GPS clocks 1e3/1e6/1e9 apart: error. False when the
    IMU time is not in seconds (the physics checks would judge nonsense)."""
    t = imu.t
    step = float(np.median(np.diff(t)))
    span_i = float(t[-1] - t[0])
    rep.facts["imu_step_s"] = step
    if gps is not None and len(gps.t) >= 3 and span_i > 0:
        span_g = float(gps.t[-1] - gps.t[0])
        if span_g > 0:
            r = span_i / span_g
            e = math.log10(r)
            for unit, p in (("ms", 3), ("us", 6), ("ns", 9)):
                for sign, who, other in ((1, "IMU", "GPS"), (-1, "GPS", "IMU")):
                    if abs(e - sign * p) < 0.35:
                        rep.findings.append(Finding(
                            "error", "imu", "imu-time-units",
                            f"{lab['imu']}: the {who} spans {max(span_i, span_g) if sign > 0 else min(span_i, span_g):.6g} "
                            f"time units and the {other} {min(span_i, span_g) if sign > 0 else max(span_i, span_g):.6g}"
                            f" (ratio {r if sign > 0 else 1 / r:.4g}, near 10^{p}): the {who} time looks like {unit} "
                            f"while the {other}'s is in seconds (declare the time unit, e.g. [imu.time] unit = "
                            f"\"{unit}\" in a --mapping file, or convert)"))
                        return sign < 0
    if step > IMU_STEP_MAX:
        rep.findings.append(Finding(
            "error", "imu", "imu-time-units",
            f"{lab['imu']}: median step {step:.4g} s ({1 / step:.3g} Hz): no IMU samples this slowly; the time is "
            "probably in ms or another unit, not seconds (declare the time unit in a --mapping file, or convert)"))
        return False
    return True


def _check_increments(imu: Imu, label: str, rep: SanityReport):
    """Both rates and increments given: they must agree (the increments are integrated, the rates judged)."""
    if imu.dtheta is None or imu.dv is None or len(imu.t) < 3:
        return
    t = imu.t
    dt = np.diff(t, prepend=t[0] - float(np.median(np.diff(t))))
    if imu.sampling == "average":
        eg, ea = np.asarray(imu.gyro, float) * dt[:, None], np.asarray(imu.accel, float) * dt[:, None]
    else:
        g = np.vstack([imu.gyro[:1], imu.gyro])
        a = np.vstack([imu.accel[:1], imu.accel])
        eg, ea = 0.5 * (g[1:] + g[:-1]) * dt[:, None], 0.5 * (a[1:] + a[:-1]) * dt[:, None]
    res = {}
    med = float(np.median(dt))
    regular = (dt > 0) & (dt <= GAP_FACTOR * med)      # across a gap the rate x dt is no increment
    regular[0] = False
    k = max(4, int(round(WINDOW_S / med))) if med > 0 else 4
    nw = len(t) // k
    if nw < 3:
        return
    for name, inc, exp, tol in (("dv", imu.dv, ea, INCR_TOL_ACCEL), ("dtheta", imu.dtheta, eg, INCR_TOL_GYRO)):
        # 1-s sums (the signal adds up, the sampling noise of rates and increments averages out),
        # fit Y = r X over windows and axes; concluded only when the fit explains the increments
        y = np.where(regular[:, None], np.asarray(inc, float), 0.0)[: nw * k].reshape(nw, k, 3).sum(axis=1).ravel()
        x = np.where(regular[:, None], exp, 0.0)[: nw * k].reshape(nw, k, 3).sum(axis=1).ravel()
        xx, yy = float(x @ x), float(y @ y)
        if not (xx > 0 and yy > 0):
            continue
        r = float(x @ y) / xx
        r2 = 1.0 - float((y - r * x) @ (y - r * x)) / yy
        res[name] = {"ratio": r, "r2": r2}
        if r2 < 0.9 or not r > 0:
            continue
        if abs(math.log(r)) > math.log(1 + tol):
            hint = ""
            if name == "dtheta" and abs(r / R2D - 1) < 0.35:
                hint = ": the angle increments look like degrees (declare [imu] units.dtheta = \"deg\" in a --mapping " \
                       "file, or convert)"
            elif name == "dtheta" and abs(r * R2D - 1) < 0.35:
                hint = ": the rates look like deg/s or the increments are 57x too small"
            elif name == "dv" and abs(r * 9.80665 - 1) < 0.15:
                hint = ": the velocity increments look like g x s, or the rates like m/s^2 x 9.81"
            rep.findings.append(Finding(
                "error", "imu", "imu-increments",
                f"{label}: the {'angle' if name == 'dtheta' else 'velocity'} increments ({name}) are {r:.4g}x the "
                f"{'gyro' if name == 'dtheta' else 'accelerometer'} rates x dt (fit over {nw} windows of "
                f"{k * med:.3g} s, R^2 {r2:.3f}; they must agree within {100 * tol:g} %)"
                f"{hint or ': one of the two has the wrong unit or scale'}"
                "; the strapdown integrates the increments (drop one of the two from the source, or fix its unit)"))
    rep.facts["increments_ratio"] = res


# ------------------------------------------------------------------------------------------------
def _check_gps_range(gps: Gps, label: str, rep: SanityReport) -> Gps | None:
    lat_d = np.degrees(np.asarray(gps.lat, dtype=float))
    lon_d = np.degrees(np.asarray(gps.lon, dtype=float))
    with np.errstate(invalid="ignore"):
        bad_lat = np.abs(lat_d) > 90.0 + 1e-9
        bad_lon = np.abs(lon_d) > 180.0 + 1e-9
    for bad, what, other, lim in ((bad_lat, lat_d, lon_d, 90), (bad_lon, lon_d, lat_d, 180)):
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            name = "latitude" if lim == 90 else "longitude"
            hint = ""
            most = bad.sum() > 0.5 * np.isfinite(what).sum()
            if lim == 90 and most and np.nanmax(np.abs(other), initial=0) <= 90:
                hint = "; the longitude column is within +-90 deg: are latitude and longitude swapped?"
            elif most:
                hint = "; are the values in another unit (e.g. degrees x 1e7, radians x 1e8, or minutes)?"
            else:
                hint = "; a corrupt fix? (remove it from the source)"
            rec = f"GPS fix {k + 1}, {_fmt_t(gps.t[k])}"
            rep.findings.append(Finding(
                "error", "gps", f"gps-{'lat' if lim == 90 else 'lon'}-range",
                f"{label}: {name} {what[k]:.6g} deg out of range (|{name}| <= {lim} deg) at fix {k + 1} "
                f"({_fmt_t(gps.t[k])}; {int(bad.sum())} of {len(bad)} fixes){hint}", rec))
    if bad_lat.any() or bad_lon.any():     # an error; the other checks look at the rows in range
        return _take(gps, ~(bad_lat | bad_lon))
    return gps


def _check_truth_range(tr: Truth, label: str, rep: SanityReport) -> Truth | None:
    with np.errstate(invalid="ignore"):
        bad = (np.abs(np.asarray(tr.lat, float)) > math.pi / 2 + 1e-12) | \
              (np.abs(np.asarray(tr.lon, float)) > math.pi + 1e-12)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        rep.findings.append(Finding(
            "error", "truth", "truth-range",
            f"{label}: latitude/longitude {math.degrees(tr.lat[k]):.6g}, {math.degrees(tr.lon[k]):.6g} deg out of "
            f"range at row {k + 1} ({_fmt_t(tr.t[k])}; {int(bad.sum())} of {len(bad)} rows): swapped columns or "
            "another unit?",
            f"truth row {k + 1}"))
        return None
    return tr


def _check_overlap(t, t_imu, key, label, rep, error):
    a, b = float(t[0]), float(t[-1])
    if b < t_imu[0] or a > t_imu[1]:
        off = a - t_imu[0]
        hint = _offset_hint(off)
        msg = (f"{label}: times {a:.3f} .. {b:.3f} s do not overlap the IMU's {t_imu[0]:.3f} .. {t_imu[1]:.3f} s "
               f"(offset {off:+.3f} s){hint}")
        if error:
            rep.findings.append(Finding("error", key, f"{key}-no-overlap",
                                        msg + "; the GPS cannot aid this IMU (check the time bases, or --time)"))
        else:
            rep.findings.append(Finding("warning", key, f"{key}-no-overlap", msg + "; the stream is not used"))
        return
    outside = int(((t < t_imu[0]) | (t > t_imu[1])).sum())
    if outside > 0.1 * len(t):
        rep.findings.append(Finding("warning", key, f"{key}-partial-overlap",
                                    f"{label}: {outside} of {len(t)} rows fall outside the IMU's time span "
                                    f"{t_imu[0]:.3f} .. {t_imu[1]:.3f} s and are not used"))


def _offset_hint(off: float) -> str:
    a = abs(off)
    for n in range(10, 19):
        if abs(a - n) < 0.05:
            return f"; {n} s is the GPST - UTC leap-second count of some epoch: one stream in UTC, the other in GPST?"
    week = 604800.0
    if a > 0.5 * week and abs(a / week - round(a / week)) < 0.01:
        return "; the offset is a whole number of GPS weeks: seconds of week vs full GPS time?"
    if a > 3e8:
        return "; one stream looks like absolute time (Unix or GPS epoch) and the other relative or seconds of week"
    return ""


def _reference_position(log: Log):
    for src in (log.truth, log.gps):
        if src is not None and len(src.t):
            lat = float(np.median(src.lat))
            h = float(np.median(src.h))
            if math.isfinite(lat) and abs(lat) <= math.pi / 2 and math.isfinite(h):
                return lat, h
    return None, None


def _check_gps_cov(gps: Gps, label: str, rep: SanityReport):
    m = len(gps.t)
    have = 0 if gps.pos_cov is None else int(np.isfinite(np.asarray(gps.pos_cov, float).reshape(m, -1)).all(axis=1).sum())
    rep.facts["gps_pos_cov_rows"] = have
    if have == 0:
        rep.findings.append(Finding("warning", "gps", "gps-no-cov", f"{label}: GPS has no covariance: {NO_COV_NOTE}"))
    elif have < m:
        rep.findings.append(Finding("warning", "gps", "gps-partial-cov",
                                    f"{label}: {m - have} of {m} fixes have no covariance: for those {NO_COV_NOTE}"))
    if gps.vel is not None:
        vrows = int(np.isfinite(np.asarray(gps.vel, float)).all(axis=1).sum())
        rep.facts["gps_vel_rows"] = vrows
        vc = 0 if gps.vel_cov is None else int(
            (np.isfinite(np.asarray(gps.vel_cov, float).reshape(m, -1)).all(axis=1)
             & np.isfinite(np.asarray(gps.vel, float)).all(axis=1)).sum())
        rep.facts["gps_vel_cov_rows"] = vc
        if vrows and vc < vrows:
            rep.findings.append(Finding("warning", "gps", "gps-vel-no-cov",
                                        f"{label}: {vrows - vc} of {vrows} GPS velocities have no covariance: "
                                        f"{NO_VEL_COV_NOTE}"))
    else:
        rep.facts["gps_vel_rows"] = 0


def _check_gps_jumps(gps: Gps, label: str, rep: SanityReport):
    if len(gps.t) < 2:
        return
    d = _ned_delta(np.asarray(gps.lat, float), np.asarray(gps.lon, float), np.asarray(gps.h, float))
    dt = np.diff(gps.t)
    med = float(np.median(dt))
    ok = dt >= 0.5 * med
    v = np.linalg.norm(d, axis=1)[ok] / dt[ok]
    big = v > JUMP_SPEED
    if big.any():
        idx = np.flatnonzero(ok)[big]
        k = int(idx[np.argmax(v[big])])
        rep.findings.append(Finding(
            "warning", "gps", "gps-jumps",
            f"{label}: {int(big.sum())} jumps between consecutive fixes imply more than {JUMP_SPEED:g} m/s "
            f"(largest {float(v[big].max()):.4g} m/s after {_fmt_t(gps.t[k])}): outliers, or wrong lat/lon units; "
            "the EKF's chi-square gate rejects such fixes"))


def _check_gps_truth(gps: Gps, truth: Truth | None, label: str, rep: SanityReport):
    if truth is None or len(truth.t) < 2:
        return
    m = (gps.t >= truth.t[0]) & (gps.t <= truth.t[-1])
    if m.sum() < 3:
        return
    tl = np.interp(gps.t[m], truth.t, truth.lat)
    tn = np.interp(gps.t[m], truth.t, np.unwrap(truth.lon))
    d = float(np.median(_horizontal_distance(gps.lat[m], gps.lon[m], tl, tn)))
    rep.facts["gps_truth_median_m"] = d
    if d <= 1000.0:
        return
    ds = float(np.median(_horizontal_distance(gps.lon[m], gps.lat[m], tl, tn)))
    # radians written where degrees belong: the values read as degrees are 57.3x too small
    dr = float(np.median(_horizontal_distance(gps.lat[m] * R2D, gps.lon[m] * R2D, tl, tn))) \
        if np.all(np.abs(gps.lat[m] * R2D) <= math.pi / 2) else math.inf
    if dr < 1000.0:
        rep.findings.append(Finding("error", "gps", "gps-latlon-radians",
                                    f"{label}: the fixes are {d / 1000:.4g} km from the truth but {dr:.4g} m once "
                                    "multiplied by 57.3: latitude/longitude in radians read as degrees (declare "
                                    "[gps] units.lat/lon = \"rad\" in a --mapping file, or convert)"))
    elif ds < 1000.0:
        rep.findings.append(Finding("error", "gps", "gps-latlon-swapped",
                                    f"{label}: the fixes are {d / 1000:.4g} km from the truth but {ds:.4g} m with "
                                    "latitude and longitude exchanged: the lat/lon columns are swapped (exchange them, e.g. in "
                                    "the [gps.columns] of a --mapping file)"))
    else:
        rep.findings.append(Finding("warning", "gps", "gps-truth-distance",
                                    f"{label}: the fixes are {d / 1000:.4g} km (median) from the truth trajectory: "
                                    "a different datum, unit or recording?"))


def _fix_velocity(gps: Gps):
    """(t, NED velocity) from central differences of regularly spaced fixes, or None."""
    if len(gps.t) < 12:
        return None
    d = _ned_delta(np.asarray(gps.lat, float), np.asarray(gps.lon, float), np.asarray(gps.h, float))
    dt = np.diff(gps.t)
    med = float(np.median(dt))
    # over +-2 fixes (the course of 1-m noise over one fix period scatters by several degrees)
    c = np.vstack([np.zeros(3), np.cumsum(d, axis=0)])
    k = np.arange(2, len(gps.t) - 2)
    span = gps.t[k + 2] - gps.t[k - 2]
    reg = (span > 0) & (span <= 4 * 1.5 * med)
    v = (c[k + 2] - c[k - 2]) / np.where(span > 0, span, 1.0)[:, None]
    return (gps.t[k][reg], v[reg], "course of the fixes") if reg.sum() >= 12 else None


def _check_track_mirror(imu: Imu, gps: Gps, win, lab, rep: SanityReport):
    """No GPS velocity and no truth: the course of the fixes against the gyro. A track that turns the
    other way (ratio near -1) while the accelerometer's centripetal force agrees with the gyro (f_y
    = v omega_z in FRD: same sign) is mirrored: latitude and longitude swapped, or a sign (E/W, N/S)
    wrong. When the accelerometer disagrees with the gyro instead, the IMU axes are at fault."""
    src = _fix_velocity(gps)
    if src is None:
        return
    turn = _turn_ratio(imu, src)
    rep.facts["track_turn"] = turn
    # the course of noisy fixes scatters (its fit is attenuated towards 0: 0.56 on a clean consumer
    # drive): only the sign is judged here, on a fit that still explains a third of the rotation
    if turn is None or "ratio" not in turn or turn.get("r2", 0.0) < 0.3 or turn["turned_deg"] < 90 \
            or not turn["ratio"] < -0.3:
        return
    agree = None
    if win is not None and len(win.w) >= 3:
        wz, fy = win.w[:, 2], win.f[:, 1]
        m = np.abs(wz) > 0.05          # turning windows (rad/s)
        if m.sum() >= 5:
            agree = float(np.mean(np.sign(fy[m]) == np.sign(wz[m])))
    rep.facts["track_turn"]["centripetal_agreement"] = agree
    base = (f"the course of the fixes turns against the gyro (rotation about the vertical {turn['ratio']:.3g}x the "
            f"course change over {turn['intervals']} intervals, {turn['turned_deg']:.0f} deg of turns, R^2 "
            f"{turn['r2']:.2f})")
    if agree is not None and agree >= 0.8:
        rep.findings.append(Finding(
            "error", "gps", "gps-latlon-swapped",
            f"{lab['gps']}: {base}, while the accelerometer's centripetal force agrees with the gyro in "
            f"{100 * agree:.0f} % of the turning seconds: the track is mirrored: latitude and longitude swapped "
            "(exchange them, e.g. in the [gps.columns] of a --mapping file) or the sign of the longitude (E/W) or "
            "latitude (N/S) wrong"))
    elif agree is not None and agree <= 0.2:
        rep.findings.append(Finding(
            "error", "imu", "gyro-sign",
            f"{lab['imu']}: {base}, and the accelerometer's centripetal force disagrees with the gyro in "
            f"{100 * (1 - agree):.0f} % of the turning seconds: gyro and accelerometer axes in different frames "
            "(one of them FLU?) or the gyro sign reversed"))


def _check_radians_box(gps: Gps, label: str, rep: SanityReport):
    """Every fix within |lat| <= pi/2 deg and |lon| <= pi deg: radians read as degrees put any place
    on earth there, and that box is open sea (the Gulf of Guinea, south of 4.5 N). Without a truth or
    a velocity that confirms the track (checked before) this is a warning, not a diagnosis."""
    lat_d, lon_d = np.degrees(np.asarray(gps.lat, float)), np.degrees(np.asarray(gps.lon, float))
    if not len(lat_d) or not (np.all(np.abs(lat_d) <= math.pi / 2) and np.all(np.abs(lon_d) <= math.pi)):
        return
    if rep.facts.get("gps_truth_median_m", math.inf) <= 1000.0 or rep.facts.get("gps_vel_mismatch", 1.0) < 0.5:
        return          # the truth or the GPS velocity agrees with the fixes as they are
    rep.findings.append(Finding(
        "warning", "gps", "gps-latlon-radians",
        f"{label}: every fix lies within {math.pi / 2:.4g} deg of the equator and {math.pi:.4g} deg of Greenwich "
        f"(median {float(np.median(lat_d)):.5g}, {float(np.median(lon_d)):.5g} deg: open sea in the Gulf of Guinea), "
        f"where latitude/longitude in radians read as degrees would put them ({float(np.median(lat_d)) * R2D:.5g}, "
        f"{float(np.median(lon_d)) * R2D:.5g} deg if so): if they are radians, declare [gps] units.lat/lon = "
        "\"rad\" in a --mapping file, or convert"))


def _check_gps_vel_consistency(gps: Gps, label: str, rep: SanityReport):
    if gps.vel is None or len(gps.t) < 12:
        return
    t, lat, lon, h = gps.t, np.asarray(gps.lat, float), np.asarray(gps.lon, float), np.asarray(gps.h, float)
    vel = np.asarray(gps.vel, float)
    dt = np.diff(t)
    med = float(np.median(dt))
    d = _ned_delta(lat, lon, h)
    # central differences at fixes 1..M-2 with regular spacing on both sides
    reg = (dt[:-1] <= 1.5 * med) & (dt[1:] <= 1.5 * med) & (dt[:-1] > 0) & (dt[1:] > 0)
    pd = (d[:-1, :2] + d[1:, :2]) / (dt[:-1] + dt[1:])[:, None]
    v = vel[1:-1, :2]
    ok = reg & np.isfinite(v).all(axis=1) & (np.linalg.norm(v, axis=1) >= MIN_TURN_SPEED)
    if ok.sum() < 10:
        return
    pd, v = pd[ok], v[ok]
    la, lo = lat[1:-1][ok], lon[1:-1][ok]
    speed = float(np.median(np.linalg.norm(v, axis=1)))

    def resid(pred):
        return float(np.median(np.linalg.norm(pd - pred, axis=1))) / speed

    r0 = resid(v)
    rep.facts["gps_vel_mismatch"] = r0
    if r0 < 0.5:
        return
    r_swap = resid(np.column_stack([v[:, 1] / np.cos(lo), v[:, 0] * np.cos(la)]))
    r_enu = resid(v[:, ::-1])
    ratio = float(np.median(np.linalg.norm(pd, axis=1) / np.linalg.norm(v, axis=1)))
    # the two explanations differ by the factors 1/cos(lon) and cos(lat) of the swapped reading
    distinct = max(abs(1 / math.cos(float(np.median(lo))) - 1), abs(math.cos(float(np.median(la))) - 1)) > 0.1
    if min(r_swap, r_enu) < 0.3:
        if distinct and r_swap < 0.5 * r_enu:
            msg = ("latitude and longitude look swapped (the track's north follows the velocity's east / cos(lat), "
                   "its east the velocity's north x cos(lon)); "
                   "exchange them (e.g. in the [gps.columns] of a --mapping file)")
            code = "gps-latlon-swapped"
        elif distinct and r_enu < 0.5 * r_swap:
            msg = ("the velocity looks like east, north (ENU order) given as north, east: declare the velocity "
                   "frame ENU ([gps] frame = \"ENU\" in a --mapping file)")
            code = "gps-vel-enu"
        else:
            msg = ("the track's north follows the velocity's east and vice versa: latitude and longitude swapped, "
                   "or the velocity given in ENU order as NED")
            code = "gps-latlon-swapped"
        rep.findings.append(Finding("error", "gps", code, f"{label}: {msg}"))
    elif 1 / 80 < ratio < 1 / 40:
        rep.findings.append(Finding("error", "gps", "gps-latlon-radians",
                                    f"{label}: the fixes move {1 / ratio:.3g}x slower than the GPS velocity says: "
                                    "latitude/longitude in radians read as degrees (declare [gps] units.lat/lon = "
                                    "\"rad\" in a --mapping file, or convert)"))
    else:
        rep.findings.append(Finding("error", "gps", "gps-vel-mismatch",
                                    f"{label}: the GPS velocity disagrees with the motion of the fixes (median "
                                    f"mismatch {100 * r0:.0f} % of the speed, speed ratio {ratio:.3g}): check the "
                                    "velocity frame (NED vs ENU) and units, or set [gps] use_velocity = false in "
                                    "--config"))


# ------------------------------------------------------------------------------------------------
def _velocity_source(gps: Gps | None, truth: Truth | None):
    """(t, vel NED (K, 3), name) from the GPS velocity, else the truth; None when neither."""
    if gps is not None and gps.vel is not None and len(gps.t):
        v = np.asarray(gps.vel, float)
        ok = np.isfinite(v).all(axis=1)
        if ok.sum() >= 3:
            return gps.t[ok], v[ok], "GPS velocity"
    if truth is not None and len(truth.t) >= 3:
        return truth.t, np.asarray(truth.vel, float), "truth velocity"
    return None


@dataclass
class _Windows:
    t: np.ndarray        # (W,) window mid times
    f: np.ndarray        # (W, 3) mean specific force
    fn: np.ndarray       # (W,) |mean f|
    w: np.ndarray        # (W, 3) mean rate
    steady: np.ndarray   # (W,) accel steady
    speed: np.ndarray | None      # (W,) speed [m/s] (NaN where unknown)
    acc: np.ndarray | None        # (W,) kinematic acceleration [m/s^2]
    dt: float


def _windows(imu: Imu, vel_src) -> _Windows | None:
    t = imu.t
    dt = float(np.median(np.diff(t)))
    if not dt > 0:
        return None
    k = max(4, int(round(WINDOW_S / dt)))
    nw = len(t) // k
    if nw < 1:
        k, nw = len(t), 1
    a = np.asarray(imu.accel[: nw * k], float).reshape(nw, k, 3)
    g = np.asarray(imu.gyro[: nw * k], float).reshape(nw, k, 3)
    fm = a.mean(axis=1)
    fn = np.linalg.norm(fm, axis=1)
    fs = a.std(axis=1).max(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        steady = fs < ACCEL_STEADY * fn
    tm = t[: nw * k].reshape(nw, k).mean(axis=1)
    speed = acc = None
    if vel_src is not None:
        tv, v, _ = vel_src
        sp = np.linalg.norm(v, axis=1)
        if len(tv) >= 3:
            ac = np.full(len(tv), np.nan)
            dtv = tv[2:] - tv[:-2]
            with np.errstate(invalid="ignore", divide="ignore"):
                ac[1:-1] = np.linalg.norm(v[2:] - v[:-2], axis=1) / dtv
            ac[0], ac[-1] = ac[1], ac[-2]
            period = float(np.median(np.diff(tv)))
            j = np.clip(np.searchsorted(tv, tm), 1, len(tv) - 1)
            j = np.where(np.abs(tv[j - 1] - tm) < np.abs(tv[j] - tm), j - 1, j)
            near = np.abs(tv[j] - tm) <= max(1.5 * period, WINDOW_S)
            speed = np.where(near, sp[j], np.nan)
            acc = np.where(near, ac[j], np.nan)
    return _Windows(tm, fm, fn, g.mean(axis=1), steady, speed, acc, dt)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) index ranges of consecutive True."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(m)
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def _check_gravity(imu: Imu, win: _Windows | None, lat, h, label: str, rep: SanityReport):
    if win is None:
        return
    gamma = float(earth.gravity(lat if lat is not None else math.radians(45.0), h if h is not None else 0.0))
    unacc = win.steady.copy()
    if win.speed is not None:
        with np.errstate(invalid="ignore"):
            unacc &= np.isfinite(win.acc) & (win.acc < UNACCEL)
            static = unacc & (win.speed < STATIC_SPEED)
    else:
        unacc[:] = False
        static = unacc
    if unacc.sum() >= 3:
        sel, tol = unacc, GRAVITY_TOL_STATIC
        source = f"{int(unacc.sum())} s unaccelerated ({int(static.sum())} s static)"
        fmag = float(np.linalg.norm(win.f[sel], axis=1).mean())
    else:
        sel, tol = np.isfinite(win.fn), GRAVITY_TOL_LOOSE
        source = f"whole log ({int(sel.sum())} windows of {WINDOW_S:g} s)"
        fmag = float(np.median(win.fn[sel])) if sel.any() else float("nan")
    u = win.f[sel] / np.maximum(win.fn[sel], 1e-300)[:, None]
    umean = u.mean(axis=0) if len(u) else np.full(3, np.nan)
    ratio = fmag / gamma
    rep.facts["gravity"] = {"source": source, "f_mps2": fmag, "normal_gravity_mps2": gamma, "ratio": ratio,
                            "direction_frd": umean.tolist(), "tolerance": tol,
                            "latitude_known": lat is not None}
    if not math.isfinite(ratio):
        return
    base = (f"{label}: mean |specific force| {fmag:.4g} m/s^2 over the {source} while normal gravity is {gamma:.4f} m/s^2"
            + ("" if lat is not None else " (latitude unknown: 45 deg assumed)"))
    dtn = win.dt
    unit = None
    if abs(ratio * dtn ** -1 - 1) < 0.15:
        unit = ("velocity increments per sample (m/s, the IMU step is %.4g s) rather than m/s^2: map the "
                "columns as increments (dtheta, dv in the [imu.columns] of a --mapping file)" % dtn)
        if abs(ratio * 9.80665 - 1) < 0.15:
            unit += ", or units of g"
    elif abs(ratio * 9.80665 - 1) < 0.15:
        unit = ("units of g (1 g = 9.80665 m/s^2): declare it ([imu] units.accel = \"g\" in a --mapping file) "
                "or convert")
    elif abs(ratio / (1000 / 9.80665) - 1) < 0.15:
        unit = "milli-g (or cm/s^2): declare it ([imu] units.accel = \"mg\" in a --mapping file) or convert"
    elif abs(ratio / 3.28084 - 1) < 0.1:
        unit = "ft/s^2: convert the accelerometer to m/s^2"
    elif abs(ratio / 9.80665 - 1) < 0.15:
        unit = ("9.81x too large: m/s^2 declared or converted as g (declare [imu] units.accel = \"m/s^2\" in the "
                "--mapping file)")
    if unit is not None:
        rep.findings.append(Finding("error", "imu", "accel-units", f"{base}: the accelerometer looks like {unit}"))
    elif abs(ratio - 1) > tol:
        rep.findings.append(Finding("error" if abs(ratio - 1) > 2 * tol else "warning", "imu", "accel-gravity",
                                    f"{base} ({100 * (ratio - 1):+.1f} %): check the accelerometer units and scale"))
    # direction
    if np.isfinite(umean).all():
        if umean[2] > 0.7:
            rep.findings.append(Finding("error", "imu", "accel-z-up",
                                        f"{label}: the specific force points along body +z (f_z/|f| = {umean[2]:+.2f}), "
                                        "while a level FRD IMU at rest measures (0, 0, -g): the axes look like FLU/ENU "
                                        "(z up; use --imu-frame flu for MCAP, or [imu] frame = \"FLU\" in a --mapping file) or the "
                                        "accelerometer "
                                        "sign is reversed"))
        elif max(abs(umean[0]), abs(umean[1])) > 0.9:
            ax = "x" if abs(umean[0]) > abs(umean[1]) else "y"
            val = umean[0] if ax == "x" else umean[1]
            rep.findings.append(Finding("warning", "imu", "accel-tilted",
                                        f"{label}: gravity is mostly along body {'+' if val > 0 else '-'}{ax} "
                                        f"({val:+.2f} of |f|): the body axes are not forward-right-down as mounted "
                                        "(pitch or roll near 90 deg); check the IMU frame"))


def _check_gyro(imu: Imu, win: _Windows | None, vel_src, lat, label: str, rep: SanityReport):
    gy = np.asarray(imu.gyro, float)
    facts = rep.facts.setdefault("gyro", {})
    # --- 1. turns against the course
    turn = _turn_ratio(imu, vel_src)
    facts["turn"] = turn
    if turn is not None and turn["used"]:
        r = turn["ratio"]
        src = turn["source"]
        base = (f"{label}: the rotation about the vertical is {r:.3g}x the course change of the {src} "
                f"(fit over {turn['intervals']} intervals, {turn['turned_deg']:.0f} deg of turns, R^2 {turn['r2']:.2f})")
        extra = turn.get("bias_tolerance", 0.0)
        match = {h: abs(r / rh - 1) <= tol + extra for h, rh, tol in
                 (("ok", 1.0, 0.25), ("deg", R2D, 0.35), ("small", 1 / R2D, 0.35), ("sign", -1.0, 0.25))}
        turn["verdict"] = next((h for h in ("ok", "deg", "small", "sign") if match[h]), "other")
        if match["ok"]:
            return                           # rad/s and FRD confirmed by the turns
        if match["deg"]:
            rep.findings.append(Finding("error", "imu", "gyro-deg",
                                        f"{base}: the gyro looks like deg/s, not rad/s: {GYRO_DEG_FIX}"))
            return
        if match["small"]:
            rep.findings.append(Finding("error", "imu", "gyro-scale",
                                        f"{base}: the rates are 57x too small: rad/s declared as deg/s? (declare "
                                        "[imu] units.gyro = \"rad/s\" in the --mapping file)"))
            return
        if match["sign"]:
            rep.findings.append(Finding("error", "imu", "gyro-sign",
                                        f"{base}: the gyro turns the wrong way: gyro and accelerometer axes in different "
                                        "frames (one of them FLU?) or the gyro sign reversed"))
            return
        if not extra:
            rep.findings.append(Finding("error", "imu", "gyro-scale", f"{base}: check the gyro units and scale"))
            return
    # --- 2. range
    wn = np.linalg.norm(gy, axis=1)
    nbig = int((wn > GYRO_FULL_SCALE).sum())
    if nbig >= 3 and nbig > 1e-3 * len(wn):
        rep.findings.append(Finding("error", "imu", "gyro-deg",
                                    f"{label}: {nbig} gyro samples exceed {GYRO_FULL_SCALE:g} rad/s (2000 deg/s, beyond "
                                    f"the range of nearly every gyro; max {float(wn.max()):.4g}): the gyro looks like "
                                    f"deg/s: {GYRO_DEG_FIX}"))
        return
    if win is not None and len(win.w) >= 3:
        med = float(np.median(np.linalg.norm(win.w, axis=1)))
        facts["median_window_rate"] = med
        if med > 2 * math.pi:
            rep.findings.append(Finding("error", "imu", "gyro-deg",
                                        f"{label}: the median rate over {WINDOW_S:g}-s windows is {med:.3g} rad/s (more "
                                        f"than a turn per second, sustained): the gyro looks like deg/s: {GYRO_DEG_FIX}"))
            return
    # --- 3. earth rate at rest
    st = _static_earth_rate(win, lat)
    facts["static"] = st
    if st is not None and st["steady"] and st["deg_match"] < EARTH_RATE_MATCH:
        rep.findings.append(Finding("warning", "imu", "gyro-deg",
                                    f"{label}: at rest ({st['duration_s']:.0f} s) the gyro reads {st['vertical']:.3g} "
                                    f"about the vertical and {st['horizontal']:.3g} horizontally, 57.3x the earth rate "
                                    f"({-math.sin(lat) * earth.OMEGA_IE:.3g}, {math.cos(lat) * earth.OMEGA_IE:.3g} rad/s "
                                    f"at this latitude): the gyro may be in deg/s (if so, {GYRO_DEG_FIX}; this test "
                                    "is reliable only for gyros whose bias is well below the earth rate)"))


def _turn_ratio(imu: Imu, vel_src) -> dict | None:
    if vel_src is None:
        return None
    tv, v, name = vel_src
    m = (tv > imu.t[0]) & (tv <= imu.t[-1])
    tv, v = tv[m], v[m]
    if len(tv) < 12:
        return None
    sp = np.hypot(v[:, 0], v[:, 1])
    chi = np.arctan2(v[:, 1], v[:, 0])
    dtv = np.diff(tv)
    med = float(np.median(dtv))
    dchi = (np.diff(chi) + np.pi) % (2 * np.pi) - np.pi
    ok = (sp[:-1] >= MIN_TURN_SPEED) & (sp[1:] >= MIN_TURN_SPEED) & (dtv <= 1.5 * med) & (dtv > 0) & \
         (np.abs(dchi) < math.pi / 2)
    if ok.sum() < 10:
        return {"used": False, "source": name, "intervals": int(ok.sum()), "reason": "too little motion"}
    t = imu.t
    dt = np.diff(t, prepend=t[0] - float(np.median(np.diff(t))))
    rot = np.asarray(imu.gyro, float) * dt[:, None]     # the rates (what the other checks see)
    cw = np.vstack([np.zeros(3), np.cumsum(rot, axis=0)])
    cf = np.vstack([np.zeros(3), np.cumsum(np.asarray(imu.accel, float), axis=0)])
    # IMU samples in (tv[k-1], tv[k]]: rows i0..i1-1 with i = searchsorted(side="right")
    i = np.searchsorted(t, tv, side="right")
    i0, i1 = i[:-1], i[1:]
    n = (i1 - i0).astype(float)
    ok &= n > 0
    wsum = cw[i1] - cw[i0]
    fmean = (cf[i1] - cf[i0]) / np.maximum(n, 1)[:, None]
    fnorm = np.linalg.norm(fmean, axis=1)
    ok &= fnorm > 0
    d = -fmean / np.maximum(fnorm, 1e-300)[:, None]
    dpsi = np.einsum("ij,ij->i", wsum, d)
    x, y, tt = dchi[ok], dpsi[ok], dtv[ok]
    turned = float(np.abs(x).sum())
    out = {"used": False, "source": name, "intervals": int(ok.sum()), "turned_deg": math.degrees(turned)}
    if len(x) < 10 or turned < math.radians(30):
        out["reason"] = "too little turning"
        return out
    # (A) dpsi = r dchi + b dt: needs a turn rate that varies (else turns and bias are confounded)
    x_perp = x - tt * (float(tt @ x) / float(tt @ tt))
    if float(x_perp @ x_perp) >= 0.1 * float(x @ x):
        A = np.column_stack([x, tt])
        coef, *_ = np.linalg.lstsq(A, y, rcond=None)
        res = y - A @ coef
        b_only = y - tt * (float(tt @ y) / float(tt @ tt))
        ss = float(b_only @ b_only)
        r2 = 1.0 - float(res @ res) / ss if ss > 0 else 0.0
        out.update(method="with bias", ratio=float(coef[0]), r2=r2)
        if r2 >= 0.8:
            out["used"] = True
            return out
        out["reason"] = "poor fit (heading and course not coupled?)"
        return out
    # (B) steady turning: dpsi = r dchi (r = 1 + bias / turn rate), decisive only for a 57x ratio
    rate = abs(float(x.sum())) / float(tt.sum())
    r = float(x @ y) / float(x @ x)
    res = y - r * x
    r2 = 1.0 - float(res @ res) / float(y @ y) if float(y @ y) > 0 else 0.0
    out.update(method="steady turn", ratio=r, r2=r2, turn_rate=rate)
    if rate >= 2 * GYRO_BIAS_MAX and r2 >= 0.8:
        out["used"] = True
        out["bias_tolerance"] = GYRO_BIAS_MAX / rate    # r = 1 + bias / rate, |bias| <= GYRO_BIAS_MAX
    else:
        out["reason"] = "turn rate too steady or too slow to separate from a bias"
    return out


def _static_earth_rate(win: _Windows | None, lat) -> dict | None:
    if win is None or win.speed is None or lat is None:
        return None
    with np.errstate(invalid="ignore"):
        static = win.steady & (win.speed < STATIC_SPEED) & np.isfinite(win.speed)
    runs = _runs(static)
    if not runs:
        return None
    a, b = max(runs, key=lambda r: r[1] - r[0])
    if (b - a) * WINDOW_S < 10:
        return None
    w = win.w[a:b]
    wm = w.mean(axis=0)
    wn = float(np.linalg.norm(wm))
    if not wn > 0:
        return None
    sem = float(np.linalg.norm(w.std(axis=0))) / math.sqrt(len(w))
    fm = win.f[a:b].mean(axis=0)
    d = -fm / max(float(np.linalg.norm(fm)), 1e-300)
    vert = float(wm @ d)
    horiz = float(np.linalg.norm(wm - vert * d))
    om = earth.OMEGA_IE
    k = R2D
    e_deg = math.hypot(vert - k * (-om * math.sin(lat)), horiz - k * om * math.cos(lat)) / (k * om)
    out = {"duration_s": (b - a) * WINDOW_S, "vertical": vert, "horizontal": horiz, "deg_match": e_deg,
           "steady": sem < 0.05 * k * om}
    return out


def _check_mag(mag: Mag, label: str, rep: SanityReport):
    b = float(np.median(np.linalg.norm(np.asarray(mag.field, float), axis=1)))
    rep.facts["mag_median_T"] = b
    if not math.isfinite(b) or 2e-6 <= b <= 2e-3:
        return
    guess = ""
    for unit, scale in (("gauss", 1e-4), ("uT", 1e-6), ("nT", 1e-9), ("mgauss", 1e-7)):
        if 20e-6 <= b * scale <= 70e-6:
            guess = (f": it looks like {unit} (x {scale:g} gives {b * scale * 1e6:.1f} uT); declare it "
                     f"([mag] units.field = \"{unit}\" in a --mapping file) or convert")
            break
    rep.findings.append(Finding("warning", "mag", "mag-units",
                                f"{label}: median |B| {b:.4g} T is far from the earth's 25-65 uT{guess}"))


# ------------------------------------------------------------------------------------------------
# The validation fed block by block (issue 22): a streamed reader hands the IMU and the truth in
# consecutive blocks as read; the small streams (GPS, magnetometer, odometer) whole at the end.
def _concat(blocks: list):
    """One stream object from consecutive blocks (the array fields concatenated)."""
    if not blocks:
        return None
    if len(blocks) == 1:
        return blocks[0]
    first = blocks[0]
    out = {}
    for k in _array_fields(first):
        parts = [getattr(b, k) for b in blocks]
        if any(p is None for p in parts):
            continue
        out[k] = np.concatenate([np.asarray(p) for p in parts])
    return dataclasses.replace(first, **out)


class _RowCleaner:
    """The row cleaning of :func:`_clean_stream` for a sorted stream fed in blocks: rows with
    NaN/Inf in a required field dropped, then rows whose stamp equals the previous (finite) row's
    stamp dropped (the first row of each stamp kept). A stamp going backwards sets ``unsorted``
    (the caller then validates the whole log, which sorts)."""

    def __init__(self, required: list[str]):
        self.required = required
        self.n = 0                  # raw rows seen
        self.nbad = 0               # rows with NaN/Inf
        self.first_bad = None       # (raw row index, t)
        self.last_t = None          # the last finite row's stamp
        self.ndup = 0
        self.first_dup_t = None
        self.unsorted = False
        self.n_clean = 0            # rows after the NaN and duplicate drops (the impossible check's numbering)

    def __call__(self, obj):
        """(kept rows of obj, their mask over obj's rows)."""
        t = np.asarray(obj.t, dtype=float)
        n = len(t)
        ok = _finite_rows(t, *[getattr(obj, k) for k in self.required]) if n else np.ones(0, bool)
        nb = int(n - ok.sum())
        if nb:
            if self.first_bad is None:
                k = int(np.flatnonzero(~ok)[0])
                self.first_bad = (self.n + k, float(t[k]))
            self.nbad += nb
        self.n += n
        idx = np.flatnonzero(ok)
        tt = t[idx]
        if len(tt):
            prev = np.concatenate([[self.last_t if self.last_t is not None else -np.inf], tt[:-1]])
            d = tt - prev
            if (d < 0).any():
                self.unsorted = True
            dup = d == 0
            if dup.any():
                if self.first_dup_t is None:
                    self.first_dup_t = float(tt[dup][0])
                self.ndup += int(dup.sum())
                idx = idx[~dup]
            self.last_t = float(tt[-1])
        keep = np.zeros(n, bool)
        keep[idx] = True
        self.n_clean += len(idx)
        return keep


class Checker:
    """The load-time validation fed the log block by block, in the order read (pass 1 of a
    streamed read; see docs/pipeline.md).

    ``imu(block)`` / ``truth(block)`` take consecutive raw rows as read (row numbers in messages
    are counted across blocks) and return the rows to keep (NaN/Inf, impossible, duplicate-stamp
    rows dropped; never reordered), or None when none is kept. ``unsorted`` tells that a stamp
    went backwards (within or across blocks): the caller must then validate the whole log with
    :func:`validate`, which sorts. ``finish(gps, mag, odometer)`` gives the :class:`Validation`
    (the same findings as :func:`validate` on the same log, --accept applied); its log holds the
    cleaned gps/mag/odometer and ``imu=None``, ``truth=None`` (the caller streams those). Never
    raises for bad data.

    This version keeps the raw blocks and runs the whole-log checks at finish (O(log) memory)."""

    def __init__(self, path=None, labels: dict | None = None, accept=(), meta: dict | None = None):
        self.path = path
        self.meta = dict(meta or {})
        self.accept = check_accept_ids(accept)
        self._labels = labels
        self._imu_raw: list[Imu] = []
        self._truth_raw: list[Truth] = []
        self._imu_rows: _RowCleaner | None = None
        self._truth_rows: _RowCleaner | None = None
        self._imu_step = _StepEstimate()
        self._truth_off = False          # a truth quaternion norm off by more than QUAT_NORM_TOL seen
        self._truth_dropped = False      # a latitude/longitude out of range: the truth is not used

    # -- the streams fed in blocks
    @property
    def unsorted(self) -> bool:
        return bool((self._imu_rows is not None and self._imu_rows.unsorted)
                    or (self._truth_rows is not None and self._truth_rows.unsorted))

    @property
    def truth_dropped(self) -> bool:
        """The truth has a latitude/longitude out of range (check truth-range): it is not used at all,
        whatever blocks were returned before."""
        return self._truth_dropped

    def imu(self, block: Imu) -> Imu | None:
        with np.errstate(all="ignore"):
            self._imu_raw.append(block)
            if self._imu_rows is None:
                req = ["gyro", "accel"] + [k for k in ("dtheta", "dv") if getattr(block, k) is not None]
                self._imu_rows = _RowCleaner(req)
            keep = self._imu_rows(block)
            t = np.asarray(block.t, float)
            self._imu_step.add(t[keep])
            if block.dv is not None and block.dtheta is not None:
                step = self._imu_step.median()
            else:
                step = None
            keep &= ~_impossible_imu_rows(block, step)
            return _take(dataclasses.replace(block, t=t), keep) if keep.any() else None

    def truth(self, block: Truth) -> Truth | None:
        with np.errstate(all="ignore"):
            self._truth_raw.append(block)
            if self._truth_rows is None:
                self._truth_rows = _RowCleaner(["lat", "lon", "h", "vel", "quat"])
            bad_range = (np.abs(np.asarray(block.lat, float)) > math.pi / 2 + 1e-12) | \
                        (np.abs(np.asarray(block.lon, float)) > math.pi + 1e-12)
            if bad_range.any():
                self._truth_dropped = True
            keep = self._truth_rows(block)
            if self._truth_dropped:
                return None
            h = np.asarray(block.h, float)
            keep &= ~((h < H_RANGE[0]) | (h > H_RANGE[1]))
            keep &= ~(np.linalg.norm(np.asarray(block.vel, float), axis=1) > VEL_IMPOSSIBLE)
            q = np.asarray(block.quat, float)
            nq = np.linalg.norm(q, axis=1)
            keep &= nq > 1e-6
            if not keep.any():
                return None
            if (np.abs(nq[keep] - 1.0) > QUAT_NORM_TOL).any():
                self._truth_off = True
            out = _take(dataclasses.replace(block, t=np.asarray(block.t, float)), keep)
            if self._truth_off:
                out = dataclasses.replace(out, quat=q[keep] / nq[keep][:, None])
            return out

    def finish(self, gps: Gps | None = None, mag: Mag | None = None, odometer=None) -> Validation:
        imu = _concat(self._imu_raw)
        if imu is None:
            imu = Imu(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)))
        meta = dict(self.meta)
        if self._labels:
            meta["streams"] = [{"role": r, "source": s} for r, s in self._labels.items()]
        log = Log(imu=imu, gps=gps, mag=mag, truth=_concat(self._truth_raw), meta=meta, odometer=odometer)
        rep = validate(log, self.path, self.accept)
        rep.log = rep.log.with_(imu=None, truth=None)
        return rep


class _StepEstimate:
    """The median IMU step so far (the impossible-increment limit is 10x the rate limits x step)."""

    def __init__(self):
        self.last = None
        self.dts: list[np.ndarray] = []

    def add(self, t: np.ndarray):
        if not len(t):
            return
        if self.last is not None:
            t = np.concatenate([[self.last], t])
        if len(t) > 1:
            self.dts.append(np.diff(t))
        self.last = float(t[-1])

    def median(self) -> float | None:
        if not self.dts:
            return None
        return float(np.median(np.concatenate(self.dts)))


def _impossible_imu_rows(imu: Imu, step: float | None) -> np.ndarray:
    """Per row: values no IMU produces (rates; increments against the median step when known)."""
    a = np.linalg.norm(np.asarray(imu.accel, float), axis=1)
    w = np.linalg.norm(np.asarray(imu.gyro, float), axis=1)
    bad = (a > ACCEL_IMPOSSIBLE) | (w > GYRO_IMPOSSIBLE)
    if imu.dv is not None and imu.dtheta is not None and step is not None:
        step = max(step, 0.0)
        if step > 0:
            bad |= (np.linalg.norm(np.asarray(imu.dv, float), axis=1) > ACCEL_IMPOSSIBLE * 10 * step)
            bad |= (np.linalg.norm(np.asarray(imu.dtheta, float), axis=1) > GYRO_IMPOSSIBLE * 10 * step)
    return bad
