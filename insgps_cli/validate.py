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

Isolated spikes (``imu-spikes``, warning; insgps_cli/spikes.py)
    After that cleaning, a one-sample value far from both its neighbours while they agree with each
    other and the signal beyond them is smooth, above 8x the local robust spread (the MAD of the
    second differences over 32 samples each side) and above an absolute floor (10 m/s^2, 1 rad/s;
    for increments x their step), is a corrupted value (a damaged digit in a text log), judged per
    axis of the gyro, accelerometer and increments. It is repaired: replaced by the mean of its
    two neighbours (the first / last sample by its one neighbour), on that axis of that signal only
    (dropping the row would lose its interval's g dt of integrated specific force); the warning
    counts them and names the first (row as read, time, value, neighbours, local spread).
    ``--accept imu-spikes`` keeps them as read. Two corrupted samples in a row beyond any vehicle
    IMU's full scale (50 g, 40 rad/s) are found the same way against their outer neighbours and
    repaired to the line between them (a real shock of two samples stays below it). Real vibration,
    shocks lasting 3 samples or more, turns, steps and the real datasets give no finding
    (bench/bench_spikes.py fp). The checks below see the repaired values.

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

Streaming (issue 22)
    :class:`Checker` runs these checks on the IMU and truth fed block by block (a streamed reader's
    first pass), with memory O(block) + one row per 1-s window + one per GPS fix: the row cleaning
    per row, the rest from running summaries (steps as counts of distinct values, window means,
    running IMU sums looked up at the truth/GPS stamps, least-squares sums of the turn fit).
    :func:`validate` / :func:`run_checks` feed a sorted log through it in 65 536-row blocks (so that
    the whole-log and streamed results are one code path); an unsorted log gets the whole-log
    checks, which sort. What the summaries cannot give exactly is listed in Checker's docstring and,
    when it happens, in ``facts["checker_inexact"]``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import earth, spikes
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
    "imu-spikes": ("imu", "isolated spikes of one or two samples (repaired from their neighbours; --accept imu-spikes keeps "
                          "them as read)"),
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
    rep = run_checks(log, path, keep_spikes="imu-spikes" in acc)
    _apply_accept(rep, acc)
    return rep


def _validate_whole(log: Log, path=None, accept=()) -> Validation:
    """The whole-log validation (unsorted logs; the reference the :class:`Checker` is tested against)."""
    acc = set(check_accept_ids(accept))
    rep = _run_checks_whole(log, path, keep_spikes="imu-spikes" in acc)
    _apply_accept(rep, acc)
    return rep


def _apply_accept(rep: Validation, acc: set):
    for f in rep.findings:
        if f.level == "error" and f.code in acc:
            f.level, f.accepted = "warning", True
            f.message += f" (accepted with --accept {f.code})"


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
        rep.findings.append(_nan_finding(key, label, nbad, n, what, first, obj.t[first]))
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
        rep.findings.append(_dup_finding(key, label, ndup, t[dup][0]))
        obj = _take(obj, ~dup)
    return obj, nbad


def _nan_finding(key, label, nbad, n, what, first, t_first) -> Finding:
    return Finding("warning", key, f"{key}-nan",
                   f"{label}: {nbad} of {n} rows with NaN/Inf in {what} dropped (first: row {first + 1}"
                   + (f", {_fmt_t(t_first)})" if np.isfinite(t_first) else ")"))


def _dup_finding(key, label, ndup, t_first) -> Finding:
    return Finding("warning", key, f"{key}-duplicates",
                   f"{label}: {ndup} rows with a duplicate time stamp dropped (first at {_fmt_t(t_first)}; "
                   "the first row of each stamp kept)")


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
def run_checks(log: Log, path=None, keep_spikes: bool = False) -> SanityReport:
    """All checks; never raises for bad data (errors are findings of level "error"). A sorted log
    goes through the :class:`Checker` fed in blocks (what a streamed read does: the same findings),
    an unsorted one through the whole-log checks, which sort. ``keep_spikes``: the isolated spikes
    found are kept as read (--accept imu-spikes), not repaired."""
    rep = _validate_stream(log, path, ("imu-spikes",) if keep_spikes else ())
    return rep if rep is not None else _run_checks_whole(log, path, keep_spikes)


def _run_checks_whole(log: Log, path=None, keep_spikes: bool = False) -> SanityReport:
    with np.errstate(all="ignore"):     # absurd values are findings, not numpy warnings on stderr
        return _run_checks(log, path, keep_spikes)


def _run_checks(log: Log, path, keep_spikes: bool = False) -> SanityReport:
    rep = SanityReport(log=log)
    lab = _labels(log)
    facts = rep.facts

    # ---- IMU cleaning
    imu = log.imu
    n_imu = len(imu.t)
    req = ["gyro", "accel"] + [k for k in ("dtheta", "dv") if getattr(imu, k) is not None]
    rep.ran.update({"imu-nan", "imu-mostly-bad", "imu-too-short", "imu-unsorted", "imu-duplicates", "imu-impossible"})
    raw_rows = _kept_raw_rows(imu, req)
    imu, nbad = _clean_stream(imu, req, "imu", lab["imu"], rep)
    if n_imu and nbad > 0.5 * n_imu:
        rep.findings.append(Finding("error", "imu", "imu-mostly-bad",
                                    f"{lab['imu']}: {nbad} of {n_imu} rows have NaN/Inf values; the IMU data is "
                                    "unusable (check the columns/fields and units of the source)"))
        return rep
    imu, kept = _drop_impossible_imu(imu, lab["imu"], rep)
    rep.ran.add("imu-spikes")
    imu = _repair_spikes(imu, raw_rows[kept], lab["imu"], rep, keep_spikes)
    if len(imu.t) < 2:
        rep.findings.append(Finding("error", "imu", "imu-too-short",
                                    f"{lab['imu']}: {len(imu.t)} usable samples; at least 2 are needed"))
        return rep

    # ---- GPS range (on the rows as read, so that the row number is the reader's)
    gps = log.gps
    gps = _check_gps_rows(gps, lab, rep)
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
    _check_gps_mag_time(gps, mag, t_imu, lab, rep, facts)
    if truth is not None and len(truth.t):
        rep.ran.update({"truth-no-overlap", "truth-partial-overlap"})
        _check_overlap(truth.t, t_imu, "truth", lab["truth"], rep, error=False)

    lat_ref, h_ref = _reference_position(clean)
    facts["reference_lat_deg"] = None if lat_ref is None else math.degrees(lat_ref)

    # ---- GPS content
    if gps is not None and len(gps.t):
        _check_gps_content(gps, lab["gps"], rep, None if truth is None else
                           (lambda g, label, r: _check_gps_truth(g, truth, label, r)))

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


def _kept_raw_rows(imu: Imu, req: list[str]) -> np.ndarray:
    """The raw row index (as read) of each row :func:`_clean_stream` keeps, in its order."""
    t = np.asarray(imu.t, dtype=float)
    idx = np.flatnonzero(_finite_rows(t, *[getattr(imu, k) for k in req])) if len(t) else np.zeros(0, np.int64)
    tt = t[idx]
    if len(tt) > 1 and (np.diff(tt) < 0).any():
        o = np.argsort(tt, kind="stable")
        idx, tt = idx[o], tt[o]
    if len(tt) > 1 and (np.diff(tt) == 0).any():
        idx = idx[np.concatenate([[True], np.diff(tt) != 0])]
    return idx


_SPIKE_UNITS = {"gyro": "rad/s", "accel": "m/s^2", "dtheta": "rad", "dv": "m/s"}


def _spike_fields(imu) -> list[str]:
    return [k for k in spikes.FIELDS if getattr(imu, k, None) is not None]


def _repair_spikes(imu: Imu, raw_rows: np.ndarray, label: str, rep: SanityReport, keep: bool) -> Imu:
    """The isolated one-sample spikes of the cleaned IMU (insgps_cli/spikes.py) found, reported,
    and repaired from their neighbours unless ``keep``."""
    names = _spike_fields(imu)
    hits = spikes.scan({k: getattr(imu, k) for k in names}, np.asarray(imu.t, float), raw_rows)
    f = _spike_finding(label, hits, keep, rep.facts)
    if f is None:
        return imu
    rep.findings.append(f)
    if keep:
        return imu
    return _imu_with(imu, spikes.apply({k: getattr(imu, k) for k in names}, 0, *hits.repairs()))


def _imu_with(imu: Imu, cols: dict) -> Imu:
    """``imu`` with the signals of ``cols`` that :func:`spikes.apply` changed (copies) in place of its own."""
    return dataclasses.replace(imu, **{k: v for k, v in cols.items() if v is not getattr(imu, k)})


def _spike_finding(label, hits, keep: bool, facts: dict) -> Finding | None:
    facts["imu_spikes"] = {"rows": hits.n_rows, "values": hits.n_values, "repaired": bool(hits.n_rows and not keep)}
    if not hits.n_rows:
        return None
    (row, _, axis), name, t_k, val, left, right, spread, raw = hits.first
    u = _SPIKE_UNITS[name]
    nb = [f"{x:.6g}" for x in (left, right) if math.isfinite(x)]
    n = hits.n_rows
    raw += 1
    what = (f"{label}: {n} isolated spike{'s' if n > 1 else ''} of one or two samples ({hits.n_values} value"
            f"{'s' if hits.n_values > 1 else ''} far from both neighbours while the neighbours agree, above "
            f"{spikes.K:g}x the local spread and the floor of {spikes.FLOOR['accel']:g} m/s^2 / "
            f"{spikes.FLOOR['gyro']:g} rad/s; first: row {raw}, {_fmt_t(t_k)}, {name} {'xyz'[axis]} = {val:.6g} {u} "
            f"against its neighbour{'s' if len(nb) > 1 else ''} {' and '.join(nb)}, local spread {spread:.3g})")
    if keep:
        return Finding("warning", "imu", "imu-spikes", what + ": kept as read (--accept imu-spikes)",
                       f"IMU row {raw}", accepted=True)
    return Finding("warning", "imu", "imu-spikes",
                   what + ": each replaced from its neighbours (their mean; two in a row: the line between their outer "
                   "neighbours; to keep them as read: --accept imu-spikes)",
                   f"IMU row {raw}")


def _no_repairs():
    z = np.zeros(0, np.int64)
    return z, [], z, np.zeros(0)


def apply_imu_repairs(imu: Imu, repairs, offset: int = 0) -> Imu:
    """``imu`` (rows ``offset`` ... of the kept stream) with the repairs of :meth:`Checker.imu_repairs`
    that fall in it (the arrays that change copied)."""
    rows, names, axes, vals = repairs
    if not len(rows):
        return imu
    fld = np.array([spikes.FIELDS.index(k) for k in names], np.int64)
    return _imu_with(imu, spikes.apply({k: getattr(imu, k) for k in _spike_fields(imu)}, offset, rows, fld, axes, vals))


def _drop_impossible_imu(imu: Imu, label: str, rep: SanityReport) -> tuple[Imu, np.ndarray]:
    """Rows with values no IMU produces dropped; more than 1 % of them an error. Returns the IMU
    and the mask of the rows kept."""
    n = len(imu.t)
    if n == 0:
        return imu, np.ones(0, bool)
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
        return imu, ~bad
    k = int(np.flatnonzero(bad)[0])
    rep.findings.append(_impossible_imu_finding(label, nb, n, float(a[bad].max()), float(w[bad].max()), k, imu.t[k]))
    return _take(imu, ~bad), ~bad


def _impossible_imu_finding(label, nb, n, worst_a, worst_w, k, t_k) -> Finding:
    ev = (f"{nb} of {n} rows with values no IMU produces (|f| up to {worst_a:.4g} m/s^2, |omega| up to "
          f"{worst_w:.4g} rad/s, limits {ACCEL_IMPOSSIBLE:g} and {GYRO_IMPOSSIBLE:g}; first at row {k + 1}, "
          f"{_fmt_t(t_k)})")
    if _fraction_error(nb, n):
        return Finding("error", "imu", "imu-impossible",
                       f"{label}: {ev}: more than {100 * IMPOSSIBLE_ERROR_FRACTION:g} % of the rows, a "
                       "wrong unit or a damaged file (check the units of the source; they are "
                       "dropped with --accept imu-impossible)", f"IMU row {k + 1}")
    return Finding("warning", "imu", "imu-impossible", f"{label}: {ev}: dropped as damaged rows")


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
    rep.findings.append(_impossible_nav_finding(
        key, label, nb, n, k, obj.t[k], float(np.abs(h[bad_h]).max()) if bad_h.any() else None,
        float(np.linalg.norm(obj.vel[bad_v], axis=1).max()) if bad_v.any() else None))
    if key == "gps" and obj.vel is not None:
        vel = np.array(obj.vel, float)
        vel[bad_v] = np.nan
        obj = dataclasses.replace(obj, vel=vel)
        return _take(obj, ~bad_h)
    return _take(obj, ~(bad_h | bad_v))


def _impossible_nav_finding(key, label, nb, n, k, t_k, h_max, v_max) -> Finding:
    what = "fixes" if key == "gps" else "rows"
    parts = []
    if h_max is not None:
        parts.append(f"heights up to {h_max:.4g} m (range {H_RANGE[0]:g} .. {H_RANGE[1]:g})")
    if v_max is not None:
        parts.append(f"speeds up to {v_max:.4g} m/s (limit {VEL_IMPOSSIBLE:g})")
    ev = f"{nb} of {n} {what} with values no {'receiver' if key == 'gps' else 'vehicle'} reports: {', '.join(parts)}; " \
         f"first at row {k + 1}, {_fmt_t(t_k)}"
    if _fraction_error(nb, n):
        return Finding("error", key, f"{key}-impossible",
                       f"{label}: {ev}: a wrong unit or a damaged file (with --accept {key}-impossible they are dropped)",
                       f"{key} row {k + 1}")
    return Finding("warning", key, f"{key}-impossible", f"{label}: {ev}: dropped as damaged rows")


def _check_truth_quat(tr: Truth, label: str, rep: SanityReport) -> Truth | None:
    q = np.asarray(tr.quat, float)
    n = len(q)
    if n == 0:
        return tr
    nq = np.linalg.norm(q, axis=1)
    zero = ~(nq > 1e-6)
    if zero.any():
        k = int(np.flatnonzero(zero)[0])
        rep.findings.append(_quat_zero_finding(label, int(zero.sum()), n, k, tr.t[k]))
        tr = _take(tr, ~zero)
        nq = nq[~zero]
        if not len(tr.t):
            return None
    off = np.abs(nq - 1.0) > QUAT_NORM_TOL
    if off.any():
        med = float(np.median(nq))
        spread = float(np.max(np.abs(nq / med - 1.0)))
        k = int(np.flatnonzero(off)[0])
        rep.findings.append(_quat_off_finding(label, med, spread, int(off.sum()), len(nq), float(nq.min()),
                                              float(nq.max()), k, tr.t[k]))
        tr = dataclasses.replace(tr, quat=q[~zero] / nq[:, None] if zero.any() else q / nq[:, None])
    return tr


def _quat_zero_finding(label, nz, n, k, t_k) -> Finding:
    return Finding("error", "truth", "truth-quat",
                   f"{label}: {nz} of {n} rows have a zero quaternion (first at row {k + 1}, {_fmt_t(t_k)}): "
                   "no attitude, so the attitude errors and NEES would be undefined; fix the truth's qw, qx, qy, qz "
                   "columns (with --accept truth-quat those rows are dropped)", f"truth row {k + 1}")


def _quat_off_finding(label, med, spread, noff, n, qmin, qmax, k, t_k) -> Finding:
    """Norms off 1: one common factor (normalised, warning) or varying (error); k = the first off row."""
    if spread <= QUAT_SCALE_SPREAD:
        return Finding("warning", "truth", "truth-quat",
                       f"{label}: the quaternions have norm {med:.4g} (not 1; {noff} of {n} rows off by more "
                       f"than {QUAT_NORM_TOL:g}): normalised")
    return Finding("error", "truth", "truth-quat",
                   f"{label}: quaternion norms vary from {qmin:.4g} to {qmax:.4g} ({noff} "
                   f"of {n} rows not unit; first at row {k + 1}, {_fmt_t(t_k)}): these columns do not hold a "
                   "unit quaternion (check the qw, qx, qy, qz order and content; with --accept truth-quat they are normalised)",
                   f"truth row {k + 1}")


#: fixes per block of the covariance checks (bounds their temporaries)
COV_CHECK_ROWS = 1 << 14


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
        # in blocks of fixes: the symmetric part, the asymmetry and the eigenvalues are (n, 3, 3)
        # temporaries, five of them for the whole GPS at once (~0.4 kB a fix: 60 MB at 4 h of 10 Hz)
        for a in range(0, len(c), COV_CHECK_ROWS):
            sel = np.flatnonzero(test[a:a + COV_CHECK_ROWS]) + a
            if not len(sel):
                continue
            ct = c[sel]
            sym = 0.5 * (ct + np.swapaxes(ct, 1, 2))
            asym = np.abs(ct - np.swapaxes(ct, 1, 2)).max(axis=(1, 2)) > 1e-6 * np.abs(ct).max(axis=(1, 2))
            diag = np.diagonal(ct, axis1=1, axis2=2)
            eig = np.linalg.eigvalsh(sym)
            b = (diag <= 0).any(axis=1) | (eig[:, 0] <= 0) | asym
            bad[sel[b]] = True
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
    return _check_time_units_from(float(np.median(np.diff(t))), float(t[-1] - t[0]), gps, lab, rep)


def _check_time_units_from(step: float, span_i: float, gps: Gps | None, lab, rep: SanityReport) -> bool:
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
    med = float(np.median(dt))
    regular = (dt > 0) & (dt <= GAP_FACTOR * med)      # across a gap the rate x dt is no increment
    regular[0] = False
    k = max(4, int(round(WINDOW_S / med))) if med > 0 else 4
    nw = len(t) // k
    if nw < 3:
        return
    sums = {}
    for name, inc, exp in (("dv", imu.dv, ea), ("dtheta", imu.dtheta, eg)):
        # 1-s sums (the signal adds up, the sampling noise of rates and increments averages out)
        y = np.where(regular[:, None], np.asarray(inc, float), 0.0)[: nw * k].reshape(nw, k, 3).sum(axis=1)
        x = np.where(regular[:, None], exp, 0.0)[: nw * k].reshape(nw, k, 3).sum(axis=1)
        sums[name] = (x, y)
    _increments_from(sums, nw, k, med, label, rep)


def _increments_from(sums: dict, nw: int, k: int, med: float, label: str, rep: SanityReport):
    """Fit Y = r X over the 1-s window sums (nw, 3) of the increments Y and the rates x dt X, over
    windows and axes; concluded only when the fit explains the increments."""
    res = {}
    for name, tol in (("dv", INCR_TOL_ACCEL), ("dtheta", INCR_TOL_GYRO)):
        x, y = (np.asarray(a, float).ravel() for a in sums[name])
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
    bad = _truth_range_bad(tr.lat, tr.lon)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        rep.findings.append(_truth_range_finding(label, tr.lat[k], tr.lon[k], k, tr.t[k], int(bad.sum()), len(bad)))
        return None
    return tr


def _truth_range_bad(lat, lon) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return (np.abs(np.asarray(lat, float)) > math.pi / 2 + 1e-12) | (np.abs(np.asarray(lon, float)) > math.pi + 1e-12)


def _truth_range_finding(label, lat_k, lon_k, k, t_k, nbad, n) -> Finding:
    return Finding("error", "truth", "truth-range",
                   f"{label}: latitude/longitude {math.degrees(lat_k):.6g}, {math.degrees(lon_k):.6g} deg out of "
                   f"range at row {k + 1} ({_fmt_t(t_k)}; {nbad} of {n} rows): swapped columns or another unit?",
                   f"truth row {k + 1}")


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


def _check_gps_rows(gps, lab, rep):
    """The GPS rows' range, NaN, order, duplicate and impossible-value checks (on the rows as read, so
    that the row numbers are the reader's); the cleaned GPS. One sequence for both paths."""
    if gps is not None and len(gps.t):
        rep.ran.update({"gps-lat-range", "gps-lon-range"})
        gps = _check_gps_range(gps, lab["gps"], rep)
    if gps is not None and len(gps.t):
        rep.ran.update({"gps-nan", "gps-unsorted", "gps-duplicates", "gps-impossible"})
        gps, _ = _clean_stream(gps, ["lat", "lon", "h"], "gps", lab["gps"], rep)
        gps = _drop_impossible_nav(gps, "gps", lab["gps"], rep)
    return gps


def _check_gps_mag_time(gps, mag, t_imu, lab, rep, facts):
    """The GPS gaps and the GPS / magnetometer overlap with the IMU's span ``t_imu`` (first, last
    stamp): one sequence for the whole-log path and the Checker."""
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


def _check_gps_content(gps: Gps, label: str, rep: SanityReport, truth_check=None):
    """The GPS content checks in their order, for the whole-log path and the Checker alike: receiver
    covariance, jumps, against the truth (``truth_check(gps, label, rep)``; None when there is no
    truth), the velocity against the track and the radians box (unless the truth already found the
    fixes swapped or in radians)."""
    rep.ran.update({"gps-no-cov", "gps-partial-cov", "gps-vel-no-cov", "gps-jumps"})
    _check_gps_cov(gps, label, rep)
    _check_gps_jumps(gps, label, rep)
    if truth_check is not None:
        rep.ran.update({"gps-latlon-swapped", "gps-latlon-radians", "gps-truth-distance"})
        truth_check(gps, label, rep)
    if not {"gps-latlon-swapped", "gps-latlon-radians"} & rep.codes():
        if gps.vel is not None:
            rep.ran.update({"gps-latlon-swapped", "gps-latlon-radians", "gps-vel-enu", "gps-vel-mismatch"})
        _check_gps_vel_consistency(gps, label, rep)
    if not {"gps-latlon-swapped", "gps-latlon-radians"} & rep.codes():
        rep.ran.add("gps-latlon-radians")
        _check_radians_box(gps, label, rep)


def _check_gps_truth(gps: Gps, truth: Truth | None, label: str, rep: SanityReport):
    if truth is None or len(truth.t) < 2:
        return
    m = (gps.t >= truth.t[0]) & (gps.t <= truth.t[-1])
    if m.sum() < 3:
        return
    _check_gps_truth_from(gps, m, np.interp(gps.t[m], truth.t, truth.lat),
                          np.interp(gps.t[m], truth.t, np.unwrap(truth.lon)), label, rep)


def _check_gps_truth_from(gps: Gps, m, tl, tn, label: str, rep: SanityReport):
    """The fixes gps[m] against the truth position (tl, tn: the truth's latitude and unwrapped
    longitude interpolated at those fixes)."""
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
    _check_track_mirror_from(_turn_ratio(imu, src), win, lab, rep)


def _check_track_mirror_from(turn, win, lab, rep: SanityReport):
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
    speed, acc = _window_speed(tm, vel_src)
    return _Windows(tm, fm, fn, g.mean(axis=1), steady, speed, acc, dt)


def _window_speed(tm: np.ndarray, vel_src):
    """(speed, kinematic acceleration) at the window times from the nearest velocity sample (NaN where
    none is within 1.5 periods or a window length), or (None, None) without a velocity source."""
    if vel_src is None:
        return None, None
    tv, v, _ = vel_src
    sp = np.linalg.norm(v, axis=1)
    if len(tv) < 3:
        return None, None
    ac = np.full(len(tv), np.nan)
    dtv = tv[2:] - tv[:-2]
    with np.errstate(invalid="ignore", divide="ignore"):
        ac[1:-1] = np.linalg.norm(v[2:] - v[:-2], axis=1) / dtv
    ac[0], ac[-1] = ac[1], ac[-2]
    period = float(np.median(np.diff(tv)))
    j = np.clip(np.searchsorted(tv, tm), 1, len(tv) - 1)
    j = np.where(np.abs(tv[j - 1] - tm) < np.abs(tv[j] - tm), j - 1, j)
    near = np.abs(tv[j] - tm) <= max(1.5 * period, WINDOW_S)
    return np.where(near, sp[j], np.nan), np.where(near, ac[j], np.nan)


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
    turn = _turn_ratio(imu, vel_src)
    wn = np.linalg.norm(np.asarray(imu.gyro, float), axis=1)
    _check_gyro_from(turn, int((wn > GYRO_FULL_SCALE).sum()), len(wn), float(wn.max()), win, lat, label, rep)


def _check_gyro_from(turn, nbig: int, n: int, wmax: float, win: _Windows | None, lat, label: str, rep: SanityReport):
    """The gyro unit rules from the turn fit (:func:`_turn_fit`), the count of samples above full
    scale (nbig of n, the largest |omega| wmax) and the 1-s windows."""
    facts = rep.facts.setdefault("gyro", {})
    # --- 1. turns against the course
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
    if nbig >= 3 and nbig > 1e-3 * n:
        rep.findings.append(Finding("error", "imu", "gyro-deg",
                                    f"{label}: {nbig} gyro samples exceed {GYRO_FULL_SCALE:g} rad/s (2000 deg/s, beyond "
                                    f"the range of nearly every gyro; max {wmax:.4g}): the gyro looks like "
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
    return _turn_fit(name, _turn_sums(dchi[ok], dpsi[ok], dtv[ok]))


#: the sums of the turn fit over the intervals used: x = course change, y = rotation about the
#: vertical, t = interval length (every least-squares quantity of _turn_fit is one of them)
TURN_SUMS = ("n", "abs_x", "x", "t", "tt", "xx", "xy", "tx", "ty", "yy")


def _turn_sums(x, y, tt) -> np.ndarray:
    return np.array([len(x), np.abs(x).sum(), x.sum(), tt.sum(), tt @ tt, x @ x, x @ y, tt @ x, tt @ y, y @ y],
                    float)


def _turn_fit(name: str, S) -> dict:
    """The gyro's rotation about the vertical against the course change, from the sums
    (:data:`TURN_SUMS`) over the usable intervals (normal equations: the 2-parameter fit's
    least-squares solution, the same numbers as lstsq to rounding)."""
    n, abs_x, sx, st, stt, sxx, sxy, stx, sty, syy = (float(v) for v in S)
    turned = abs_x
    out = {"used": False, "source": name, "intervals": int(n), "turned_deg": math.degrees(turned)}
    if n < 10 or turned < math.radians(30):
        out["reason"] = "too little turning"
        return out
    # (A) dpsi = r dchi + b dt: needs a turn rate that varies (else turns and bias are confounded)
    perp = sxx - stx * stx / stt            # |x - t (t.x / t.t)|^2
    if perp >= 0.1 * sxx:
        det = sxx * stt - stx * stx
        r = (sxy * stt - stx * sty) / det
        b = (sxx * sty - stx * sxy) / det
        rss = syy - 2 * (r * sxy + b * sty) + r * r * sxx + 2 * r * b * stx + b * b * stt
        ss = syy - sty * sty / stt          # |y - t (t.y / t.t)|^2
        r2 = 1.0 - max(rss, 0.0) / ss if ss > 0 else 0.0
        out.update(method="with bias", ratio=float(r), r2=r2)
        if r2 >= 0.8:
            out["used"] = True
            return out
        out["reason"] = "poor fit (heading and course not coupled?)"
        return out
    # (B) steady turning: dpsi = r dchi (r = 1 + bias / turn rate), decisive only for a 57x ratio
    rate = abs(sx) / st
    r = sxy / sxx
    rss = syy - 2 * r * sxy + r * r * sxx
    r2 = 1.0 - max(rss, 0.0) / syy if syy > 0 else 0.0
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
    f = np.asarray(mag.field, float)
    nb = np.empty(len(f))
    for a in range(0, len(f), 65536):        # |B| in blocks: no (n, 3) temporaries (a 200 Hz magnetometer)
        nb[a:a + 65536] = np.linalg.norm(f[a:a + 65536], axis=1)
    b = float(np.median(nb, overwrite_input=True))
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
# The validation fed block by block (issue 22). A streamed reader hands the IMU and the truth in
# consecutive blocks as read, the small streams (GPS, magnetometer, odometer) whole at the end.
# What the whole-log checks take from the IMU and the truth is reduced as the rows go by:
#   - the row cleaning per row (NaN/Inf, a stamp equal to the previous one, impossible values),
#     counts and first rows for the messages, the fraction errors decided at the end;
#   - the steps between stamps as counts of their distinct values (_Distinct): the median step,
#     the gaps (count, largest, time missing) and the time-unit check exactly;
#   - the 1-s windows (means, stds; the increments' window sums) as rows of one per window;
#   - the running sums of gyro x dt, accel and samples (what the turn fit takes between two
#     velocity samples), looked up at each truth and GPS stamp as the IMU passes it;
#   - the turn fit's least-squares sums per velocity-interval length, the window speeds from the
#     nearest truth sample, the truth position at the GPS stamps.
# Memory: O(block) + one row per window (~1 s of log) + one row per GPS fix + the distinct steps
# (bounded: _DISTINCT_CAP). See Checker for what is exact and what is not.

_DISTINCT_CAP = 1 << 15       # distinct keys of a _Distinct before its keys are rounded
_N_START = 1000               # IMU rows buffered before the windows' length is fixed
_SUB = 16384                  # rows processed at a time (the temporaries of a block: ~40 B/row each)


class _Distinct:
    """Values as (sorted distinct key, count[, per-key sums]): the median, counts and sums above a
    threshold of all values added, exactly while there are at most ``cap`` distinct values (the
    steps of a sampled clock: a handful). Beyond it the keys are rounded towards zero to fewer
    mantissa bits until half the cap remain: then the median and thresholds are exact to a relative
    2^-(52 - bits) (``rel_error``)."""

    def __init__(self, nsum: int = 0, cap: int = _DISTINCT_CAP):
        self.keys = np.zeros(0)
        self.counts = np.zeros(0)
        self.sums = np.zeros((0, nsum))
        self.nsum, self.cap, self.bits = nsum, cap, 0

    @property
    def n(self) -> int:
        return int(self.counts.sum())

    @property
    def rel_error(self) -> float:
        return 0.0 if not self.bits else 2.0 ** -(52 - self.bits)

    def _round(self, v: np.ndarray) -> np.ndarray:
        if not self.bits:
            return v
        iv = np.ascontiguousarray(v, np.float64).view(np.int64) & np.int64(~((1 << self.bits) - 1))
        return iv.view(np.float64)

    def _merge(self, keys, counts, sums):
        u, inv = np.unique(keys, return_inverse=True)
        inv = inv.ravel()
        self.keys = u
        self.counts = np.bincount(inv, weights=counts, minlength=len(u))
        self.sums = np.column_stack([np.bincount(inv, weights=sums[:, j], minlength=len(u))
                                     for j in range(self.nsum)]) if self.nsum else np.zeros((len(u), 0))

    def add(self, v, w=None):
        v = self._round(np.asarray(v, float).ravel())
        if not len(v):
            return
        if self.nsum:
            order = np.argsort(v, kind="stable")
            vs = v[order]
            start = np.flatnonzero(np.concatenate([[True], vs[1:] != vs[:-1]]))
            u, c = vs[start], np.diff(np.append(start, len(vs))).astype(float)
            sm = np.add.reduceat(np.asarray(w, float).reshape(len(v), self.nsum)[order], start, axis=0)
        else:
            u, c = np.unique(v, return_counts=True)
            c = c.astype(float)
            sm = np.zeros((len(u), 0))
        # merge the block's distinct values into the sorted keys
        K = len(self.keys)
        pos = np.searchsorted(self.keys, u)
        hit = pos < K
        hit[hit] = self.keys[pos[hit]] == u[hit]
        if hit.any():
            np.add.at(self.counts, pos[hit], c[hit])
            if self.nsum:
                np.add.at(self.sums, pos[hit], sm[hit])
        new = ~hit
        if new.any():
            self.keys = np.insert(self.keys, pos[new], u[new])
            self.counts = np.insert(self.counts, pos[new], c[new])
            self.sums = np.insert(self.sums, pos[new], sm[new], axis=0)
        if len(self.keys) > self.cap:
            while len(self.keys) > self.cap // 2 and self.bits < 52:
                self.bits = min(self.bits + 4, 52)
                self._merge(self._round(self.keys), self.counts, self.sums)

    def median(self) -> float | None:
        """np.median of the values added (the mean of the two middle ones for an even count)."""
        n = self.n
        if not n:
            return None
        c = np.cumsum(self.counts)

        def at(p):                       # the p-th smallest value, 0-based
            return float(self.keys[int(np.searchsorted(c, p, side="right"))])

        if n % 2:
            return at(n // 2)
        return float(np.mean(np.array([at(n // 2 - 1), at(n // 2)])))

    def above(self, x: float) -> np.ndarray:
        return self.keys > x


class _RowCleaner:
    """The row cleaning of :func:`_clean_stream` for a sorted stream fed in blocks: rows with
    NaN/Inf in a required field dropped, then rows whose stamp equals the previous (finite) row's
    stamp (the first row of each stamp kept). A stamp going backwards sets ``unsorted`` (the caller
    then validates the whole log, which sorts)."""

    def __init__(self, required: list[str]):
        self.required = required
        self.n = 0                  # raw rows seen
        self.nbad = 0               # rows with NaN/Inf
        self.first_bad = None       # (raw row index, t)
        self.what = None
        self.last_t = None          # the last finite row's stamp
        self.ndup = 0
        self.first_dup_t = None
        self.unsorted = False

    def __call__(self, obj) -> np.ndarray:
        """The mask of obj's rows that survive."""
        t = np.asarray(obj.t, dtype=float)
        n = len(t)
        if self.what is None:
            self.what = ", ".join(k for k in ["t", *self.required] if getattr(obj, k) is not None)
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
        return keep

    def findings(self, key: str, label: str) -> list[Finding]:
        out = []
        if self.nbad:
            out.append(_nan_finding(key, label, self.nbad, self.n, self.what, *self.first_bad))
        if self.unsorted:           # not validated here: the caller validates the whole log instead
            out.append(Finding("warning", key, f"{key}-unsorted",
                               f"{label}: time stamps go backwards; the rows must be sorted (validate the whole log)"))
        if self.ndup:
            out.append(_dup_finding(key, label, self.ndup, self.first_dup_t))
        return out


def _rows(parts: list[np.ndarray], width: int | None = None) -> np.ndarray:
    if parts:
        return np.concatenate(parts)
    return np.zeros(0) if width is None else np.zeros((0, width))


def _clean_in_blocks(obj, required, key, label, rep):
    """:func:`_clean_stream` of a stream given whole (the magnetometer, at IMU rate in some logs)
    without its whole-stream temporaries: the row cleaning in blocks, one copy of the kept rows; an
    unsorted stream goes to _clean_stream (which sorts)."""
    rc = _RowCleaner(required)
    n = len(obj.t)
    keep = np.concatenate([rc(_take(obj, slice(a, a + 65536))) for a in range(0, n, 65536)])
    if rc.unsorted:
        return _clean_stream(obj, required, key, label, rep)[0]
    rep.findings.extend(rc.findings(key, label))
    out = obj if keep.all() else _take(obj, keep)
    return dataclasses.replace(out, t=np.asarray(out.t, dtype=float))


class _Table:
    """Rows keyed by a stamp, appended in pieces (numpy arrays, no Python object per row)."""

    def __init__(self, width: int):
        self.width = width
        self.k: list[np.ndarray] = []
        self.v: list[np.ndarray] = []
        self.sorted = True

    def add(self, keys, rows):
        keys = np.asarray(keys, float).ravel()
        if len(keys):
            self.k.append(keys)
            self.v.append(np.asarray(rows, float).reshape(len(keys), self.width))
            self.sorted = False

    def _arrays(self):
        if not self.sorted:
            K, V = np.concatenate(self.k), np.concatenate(self.v)
            o = np.argsort(K, kind="stable")
            self.k, self.v, self.sorted = [K[o]], [V[o]], True
        return (self.k[0], self.v[0]) if self.k else (np.zeros(0), np.zeros((0, self.width)))

    def get(self, s) -> tuple[np.ndarray, np.ndarray]:
        """(rows at the stamps s, found mask)."""
        K, V = self._arrays()
        s = np.asarray(s, float)
        if not len(K):
            return np.zeros((len(s), self.width)), np.zeros(len(s), bool)
        i = np.minimum(np.searchsorted(K, s), len(K) - 1)
        found = K[i] == s
        return np.where(found[:, None], V[i], 0.0), found


class _Cum:
    """Running sums over the IMU rows (gyro x dt, accel, count), looked up at stamps: C(s) = the sums
    over the rows with t <= s (the whole-log cumsum at searchsorted(t, s, "right")). The last two
    blocks are kept for stamps that come after the IMU passed them; older ones are interpolated
    between the sums at the first row of each second."""

    W = 7

    def __init__(self):
        self.carry = np.zeros(self.W)     # the sums over every row so far
        self.recent: list[tuple] = []     # the last blocks: (t, C after each row, C before, last t before)
        self.keep_rows = 0                # rows kept in recent (2 blocks as fed)
        self.t0 = None
        self.t_last = None
        self.coarse = _Table(self.W)       # C at the first row of each second

    def feed(self, t, rot, a):
        m = len(t)
        rows = np.empty((self.W, m + 1))         # one contiguous row per sum: a fast cumsum
        rows[:, 0] = self.carry
        rows[0:3, 1:] = rot.T
        rows[3:6, 1:] = a.T
        rows[6, 1:] = 1.0
        c = np.cumsum(rows, axis=1)[:, 1:].T     # sequential from the carry, as one cumsum over the log
        if self.t0 is None:
            self.t0 = float(t[0])
        prev = self.t_last
        first = np.flatnonzero(np.diff(np.concatenate([[np.floor(prev) if prev is not None else -np.inf],
                                                       np.floor(t)])) > 0)
        self.coarse.add(t[first], c[first])
        self.recent.append((np.asarray(t, float), c, self.carry.copy(), -np.inf if prev is None else prev))
        while len(self.recent) > 1 and sum(len(r[0]) for r in self.recent[1:]) >= self.keep_rows:
            self.recent.pop(0)
        self.t_last = float(t[-1])
        self.carry = c[-1].copy()

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(C at the stamps s <= t_last, mask of the exact ones)."""
        s = np.asarray(s, float)
        out = np.zeros((len(s), self.W))
        exact = np.zeros(len(s), bool)
        if self.t0 is None:
            return out, exact
        exact |= s < self.t0
        for t, c, before, prev_end in reversed(self.recent):     # newest first: each covers s >= prev_end
            m = ~exact & (s >= prev_end)
            if m.all():
                i = np.searchsorted(t, s, side="right")
                out = c[np.maximum(i - 1, 0)]
                if (i == 0).any():
                    out[i == 0] = before
                return out, np.ones(len(s), bool)
            if m.any():
                i = np.searchsorted(t, s[m], side="right")
                out[m] = np.where((i > 0)[:, None], c[np.maximum(i - 1, 0)], before)
                exact |= m
        rest = ~exact
        ct, cc = self.coarse._arrays()
        if rest.any() and len(ct):
            for j in range(self.W):
                out[rest, j] = np.interp(s[rest], ct, cc[:, j])
        return out, exact


def _turn_intervals(t, sp, chi, C):
    """Per interval between consecutive velocity samples (t, horizontal speed, course, IMU sums C at
    the samples): (length, ok before the median-step condition, usable, course change, rotation about
    the vertical) as :func:`_turn_ratio` computes them."""
    dtv = np.diff(t)
    dchi = (np.diff(chi) + np.pi) % (2 * np.pi) - np.pi
    ok1 = (sp[:-1] >= MIN_TURN_SPEED) & (sp[1:] >= MIN_TURN_SPEED) & (dtv > 0) & (np.abs(dchi) < math.pi / 2)
    dC = C[1:] - C[:-1]
    n = dC[:, 6]
    wsum = dC[:, 0:3]
    fmean = dC[:, 3:6] / np.maximum(n, 1)[:, None]
    fnorm = np.linalg.norm(fmean, axis=1)
    ok2 = ok1 & (n > 0) & (fnorm > 0)
    d = -fmean / np.maximum(fnorm, 1e-300)[:, None]
    dpsi = np.einsum("ij,ij->i", wsum, d)
    return dtv, ok1, ok2, dchi, dpsi


def _turn_weights(ok1, ok2, x, y, tt) -> np.ndarray:
    """Per interval: [ok1, then the TURN_SUMS terms of the usable ones]."""
    z = ok2.astype(float)
    x, y, tt = np.where(ok2, x, 0.0), np.where(ok2, y, 0.0), np.where(ok2, tt, 0.0)
    return np.column_stack([ok1.astype(float), z, np.abs(x), x, tt, tt * tt, x * x, x * y, tt * x, tt * y, y * y])


def _turn_from_intervals(name: str, n_samples: int, dist: _Distinct) -> dict | None:
    """:func:`_turn_ratio` from the per-interval-length sums (the median step known at the end)."""
    if n_samples < 12:
        return None
    med = dist.median()
    sel = (dist.keys <= 1.5 * med) & (dist.keys > 0)
    S = dist.sums[sel].sum(axis=0)
    if S[0] < 10:
        return {"used": False, "source": name, "intervals": int(S[0]), "reason": "too little motion"}
    return _turn_fit(name, S[1:])


class Checker:
    """The load-time validation fed the log block by block, in the order read (pass 1 of a
    streamed read; docs/pipeline.md).

    ``imu(block)`` / ``truth(block)`` take consecutive raw rows as read (row numbers in messages
    are counted across blocks) and return the rows to keep (NaN/Inf, impossible, duplicate-stamp
    rows dropped; never reordered), or None when none is kept. ``unsorted`` tells that a stamp went
    backwards (within or across blocks): the caller must then validate the whole log with
    :func:`validate`, which sorts. ``gps(block)`` (optional) takes the GPS rows as read, any time
    before finish: fed before the IMU and truth pass its stamps, the checks that compare the IMU and
    the truth with the GPS stamps are exact (else interpolated, see below). ``finish(gps, mag,
    odometer)`` gives the :class:`Validation`: the findings of :func:`validate` on the same log,
    --accept applied; its log holds the cleaned gps/mag/odometer and ``imu=None``, ``truth=None``
    (the caller streams those). ``truth_dropped``: the truth has a latitude/longitude out of range
    (truth-range): it is not used at all, including the blocks returned before. A truth stream
    without rows: call truth() once with the empty block (a truth was given: the checks against it
    are listed as run, as the whole-log path lists them). Never raises for bad data.

    Memory: O(block) + one small row per 1-s window + one per GPS fix + bounded samples, when the
    IMU and the truth are fed in step (interleaved by time, as a reader in log-time order does);
    truth rows fed ahead of the IMU are held until the IMU catches up.

    Exact (the same findings, facts and cleaned rows as the whole-log path; tests/test_validate_stream.py),
    except, each recorded in ``facts["checker_inexact"]`` when it happens:
      - the 1-s windows and the increments' regular steps use the median step of the first
        1000 rows (and >= 3 windows); when the whole log's median gives another window length
        or classifies a step differently (a rate that changes later in the log) the windows differ;
      - the impossible-increment limit (10x the rate limits x the median step) uses the median of
        the steps so far: when a row's verdict differs with the whole log's median it is recorded;
      - a quaternion norm off 1 first seen after some blocks: the blocks before were returned
        unnormalised (norms within 1e-3 of 1; the whole-log path normalises every row);
      - more than _DISTINCT_CAP distinct steps (a jittery clock) or truth latitudes/heights: the
        median step, the gap threshold, the turn fit's interval selection and the reference
        latitude/height are exact to the rounding of _Distinct.rel_error (2^-21 after one
        rounding: 0.5 ppm);
      - GPS stamps not fed with gps() before the IMU / truth passed them: the IMU sums and the
        truth position at those stamps are interpolated between once-per-second samples.
    The float sums of the turn fit are accumulated in another order than the whole-log arrays
    (facts equal to ~1e-12 relative)."""

    def __init__(self, path=None, labels: dict | None = None, accept=(), meta: dict | None = None):
        self.path = path
        self.meta = dict(meta or {})
        self.accept = check_accept_ids(accept)
        meta = dict(self.meta)
        if labels:
            meta["streams"] = [{"role": r, "source": s} for r, s in labels.items() if s]
        self.lab = _labels(Log(imu=None, meta=meta))
        self.inexact: list[str] = []
        # IMU
        self._irows: _RowCleaner | None = None
        self._incr = None                 # the IMU has dtheta and dv
        self._sampling = "average"
        self._dt_clean = _Distinct()      # steps of the NaN/duplicate-cleaned rows (impossible-increment limit)
        self._t_clean = None
        self._n_clean = 0
        self._imp = None                  # [count, first clean row, its t, worst |f|, worst |w|]
        self._kept_dv = self._kept_dth = 0.0     # largest increments kept (judged with the step so far)
        self._dropped_crit = math.inf            # smallest increment/limit-rate of rows dropped for increments only
        self._unjudged = False
        self._dt_fin = _Distinct()        # steps of the kept rows
        self._n_fin = 0
        self._t_first = self._t_last = None
        self._largest = (-math.inf, None)   # (largest step, stamp before it)
        self._nbig, self._wmax = 0, -math.inf
        self._cum = _Cum()
        self._start: list[tuple] = []     # kept rows until the window length is fixed
        self._med_w = self._k = None
        self._wrem = None                 # rows of the window in progress
        self._prev_row = None             # (t, gyro, accel) of the last kept row
        self._spk: spikes.Stage | None = None   # the spike check: kept rows held until judged
        self._keep_spikes = "imu-spikes" in self.accept
        self._wins: dict[str, list] = {k: [] for k in ("tm", "fm", "fs", "wm", "xdv", "ydv", "xdth", "ydth")}
        # truth
        self._trows: _RowCleaner | None = None
        self._truth_range = None          # [count, first raw row, lat, lon, t]
        self._n_truth_raw = 0
        self._timp = None                 # [count, first row, t, max |h|, max |v|]
        self._t_n_clean = 0
        self._quat = {"n": 0, "zero": 0, "zero_first": None, "n_nz": 0, "off": 0, "off_first": None,
                      "min": math.inf, "max": -math.inf}
        self._qnorm = _Distinct()
        self._truth_off = False
        self._truth_dropped = False
        self._L = 0
        self._tr_first = self._tr_last = None
        self._dt_truth = _Distinct()
        self._tr_prev_t = None
        self._lat_med, self._h_med = _Distinct(), _Distinct()
        self._tr_pending: list[np.ndarray] = []     # truth rows waiting for the IMU sums: (t, sp, chi)
        self._tr_outside_before = 0
        self._tr_outside_after = 0        # truth rows after the IMU's last stamp (counted at finish)
        self._tr_prev = None              # (t, sp, chi, C) of the last truth sample in the IMU span
        self._tr_span_n = 0
        self._tr_turn = _Distinct(nsum=11)
        self._tr_turn_inexact = False
        self._tw_t: list[np.ndarray] = []  # truth rows held for the windows' nearest sample
        self._tw_v: list[np.ndarray] = []
        self._tw_base = 0
        self._tw_pending: list[np.ndarray] = []
        self._tw_done = {"dist": [], "sp": [], "ac": []}
        self._unwrap_carry = 0.0
        self._lon_prev = None
        self._tr_last_row = None          # (t, lat, lon unwrapped) of the last truth row
        self._coarse_truth = _Table(2)    # (lat, lon unwrapped) at the first row of each second
        # GPS stamps fed early
        self._g_pending_imu = np.zeros(0)
        self._g_pending_truth = np.zeros(0)
        self._g_cum = _Table(_Cum.W)      # the IMU sums at the GPS stamps
        self._g_truth = _Table(2)         # the truth's lat, lon (unwrapped) at the GPS stamps
        self._g_fed = False

    # ---------------------------------------------------------------------------------- properties
    @property
    def unsorted(self) -> bool:
        return bool((self._irows is not None and self._irows.unsorted)
                    or (self._trows is not None and self._trows.unsorted))

    @property
    def truth_dropped(self) -> bool:
        return self._truth_dropped

    # ---------------------------------------------------------------------------------- GPS stamps
    def gps(self, block: Gps):
        """The GPS rows as read (optional; see the class doc): their stamps are looked up in the IMU
        sums and the truth as those pass them."""
        t = np.asarray(block.t, float)
        t = np.unique(t[np.isfinite(t)])
        if not len(t):
            return
        self._g_fed = True
        with np.errstate(all="ignore"):
            late_i = t <= self._cum.t_last if self._cum.t_last is not None else np.zeros(len(t), bool)
            if late_i.any():
                self._gps_cum(t[late_i])
            self._g_pending_imu = np.union1d(self._g_pending_imu, t[~late_i])
            late_t = t <= self._tr_last_row[0] if self._tr_last_row is not None else np.zeros(len(t), bool)
            if late_t.any():
                self._gps_truth_fallback(t[late_t])
            self._g_pending_truth = np.union1d(self._g_pending_truth, t[~late_t])

    def _gps_cum(self, s):
        c, ex = self._cum.at(s)
        if not ex.all():
            self._note("GPS stamps fed after the IMU passed them: the IMU sums there interpolated")
        self._g_cum.add(s, c)

    def _gps_truth_fallback(self, s):
        """The truth position at stamps the truth has passed: interpolated between once-per-second rows."""
        s = s[s >= self._tr_first]
        if not len(s):
            return
        self._note("GPS stamps fed after the truth passed them: the truth position there interpolated")
        K, V = self._coarse_truth._arrays()
        ct = np.append(K, self._tr_last_row[0])
        cl = np.append(V[:, 0], self._tr_last_row[1])
        cn = np.append(V[:, 1], self._tr_last_row[2])
        self._g_truth.add(s, np.column_stack([np.interp(s, ct, cl), np.interp(s, ct, cn)]))

    def _note(self, what: str):
        if what not in self.inexact:
            self.inexact.append(what)

    # ---------------------------------------------------------------------------------- IMU
    def imu(self, block: Imu) -> Imu | None:
        with np.errstate(all="ignore"):
            n = len(block.t)
            self._cum.keep_rows = max(self._cum.keep_rows, 2 * n)
            masks = [self._imu(_take(block, slice(a, a + _SUB))) for a in range(0, n, _SUB)]
            self.last_keep = keep = np.concatenate(masks) if masks else np.zeros(0, bool)
            if not keep.any():
                return None
            out = block if keep.all() else _take(block, keep)
            return dataclasses.replace(out, t=np.asarray(out.t, float))

    def _imu(self, block: Imu) -> Imu | None:
        if self._irows is None:
            self._incr = block.dtheta is not None and block.dv is not None
            self._sampling = block.sampling
            self._irows = _RowCleaner(["gyro", "accel"] + [k for k in ("dtheta", "dv") if getattr(block, k) is not None])
            self._spk = spikes.Stage(_spike_fields(block), keep=self._keep_spikes)
        raw0 = self._irows.n
        keep = self._irows(block)
        t = np.asarray(block.t, float)
        idx = np.flatnonzero(keep)
        if not len(idx):
            return keep
        tc = t[idx]
        self._dt_clean.add(np.diff(tc) if self._t_clean is None else np.diff(np.concatenate([[self._t_clean], tc])))
        self._t_clean = float(tc[-1])
        g = np.asarray(block.gyro, float)[idx]
        a = np.asarray(block.accel, float)[idx]
        an, wn = np.linalg.norm(a, axis=1), np.linalg.norm(g, axis=1)
        bad = (an > ACCEL_IMPOSSIBLE) | (wn > GYRO_IMPOSSIBLE)
        dth = dv = None
        if self._incr:
            dth = np.asarray(block.dtheta, float)[idx]
            dv = np.asarray(block.dv, float)[idx]
            dvn, dtn = np.linalg.norm(dv, axis=1), np.linalg.norm(dth, axis=1)
            step = self._dt_clean.median()
            step = None if step is None else max(step, 0.0)
            if step is not None and step > 0:
                binc = (dvn > ACCEL_IMPOSSIBLE * 10 * step) | (dtn > GYRO_IMPOSSIBLE * 10 * step)
            else:
                binc = np.zeros(len(idx), bool)
                self._unjudged = True
            only = binc & ~bad
            if only.any():
                crit = np.maximum(dvn[only] / (ACCEL_IMPOSSIBLE * 10), dtn[only] / (GYRO_IMPOSSIBLE * 10))
                self._dropped_crit = min(self._dropped_crit, float(crit.min()))
            kept = ~(bad | binc)
            if kept.any():
                self._kept_dv = max(self._kept_dv, float(dvn[kept].max()))
                self._kept_dth = max(self._kept_dth, float(dtn[kept].max()))
            bad = bad | binc
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            if self._imp is None:
                self._imp = [0, self._n_clean + k, float(tc[k]), -math.inf, -math.inf]
            self._imp[0] += int(bad.sum())
            self._imp[3] = max(self._imp[3], float(an[bad].max()))
            self._imp[4] = max(self._imp[4], float(wn[bad].max()))
        self._n_clean += len(idx)
        ok = ~bad
        keep[idx[bad]] = False
        if ok.any():
            cols = {"gyro": g[ok], "accel": a[ok]}
            if dth is not None:
                cols.update(dtheta=dth[ok], dv=dv[ok])
            self._spike_release(self._spk.feed(tc[ok], cols, raw0 + idx[ok]))
        return keep

    def _spike_release(self, rel):
        """Rows the spike check has judged (repaired unless --accept imu-spikes) to the other checks."""
        if rel is None:
            return
        t, c, _ = rel
        self._imu_final(t, c["gyro"], c["accel"], c.get("dtheta"), c.get("dv"), np.linalg.norm(c["gyro"], axis=1))

    def imu_repairs(self):
        """The repaired values of the kept IMU rows (after :meth:`finish`): (rows of the kept stream,
        signal names, axes, values), to apply to the rows returned by :meth:`imu`
        (:func:`apply_imu_repairs`); empty with --accept imu-spikes."""
        if self._spk is None or self._keep_spikes:
            return _no_repairs()
        r, f, a, v = self._spk.hits.repairs()
        return r, [spikes.FIELDS[j] for j in f], a, v

    def _imu_final(self, t, g, a, dth, dv, wn):
        m = len(t)
        if self._t_first is None:
            self._t_first = float(t[0])
        d = np.diff(t) if self._t_last is None else np.diff(np.concatenate([[self._t_last], t]))
        if len(d):
            self._dt_fin.add(d)
            j = int(np.argmax(d))
            if d[j] > self._largest[0]:
                self._largest = (float(d[j]), float(t[j] if self._t_last is None else np.concatenate([[self._t_last], t])[j]))
        # the step before each row (the log's first row: none, 0 in the running sums)
        dt_row = np.concatenate([[0.0], d]) if self._t_last is None else d
        self._t_last = float(t[-1])
        self._n_fin += m
        self._nbig += int((wn > GYRO_FULL_SCALE).sum())
        self._wmax = max(self._wmax, float(wn.max()))
        # IMU sums at the stamps waiting for them (truth samples, GPS fixes)
        self._cum.feed(t, g * dt_row[:, None], a)
        self._resolve_truth_turn()
        if len(self._g_pending_imu):
            due = self._g_pending_imu <= self._t_last
            if due.any():
                self._gps_cum(self._g_pending_imu[due])
                self._g_pending_imu = self._g_pending_imu[~due]
        # windows
        row = (t, g, a, dth, dv, dt_row)
        if self._k is None:
            self._start.append(row)
            n = sum(len(r[0]) for r in self._start)
            if n >= _N_START:
                med = self._dt_fin.median()
                if med is not None and med > 0:
                    k = max(4, int(round(WINDOW_S / med)))
                    if n >= 3 * k:
                        self._begin_windows(med, k)
        else:
            self._window_rows(*row)

    def _begin_windows(self, med, k):
        self._med_w, self._k = med, k
        rows, self._start = self._start, []
        for r in rows:
            self._window_rows(*r)

    def _window_rows(self, t, g, a, dth, dv, dt_row):
        """Rows into the 1-s windows (k rows from the first kept row on)."""
        first_global = self._prev_row is None
        if self._incr:
            regular = (dt_row > 0) & (dt_row <= GAP_FACTOR * self._med_w)
            if first_global:
                regular[0] = False
            dt = dt_row.copy()
            if first_global:
                dt[0] = self._med_w
            if self._sampling == "average":
                eg, ea = g * dt[:, None], a * dt[:, None]
            else:
                gp = np.vstack([g[:1] if first_global else self._prev_row[1][None], g])
                ap = np.vstack([a[:1] if first_global else self._prev_row[2][None], a])
                eg, ea = 0.5 * (gp[1:] + gp[:-1]) * dt[:, None], 0.5 * (ap[1:] + ap[:-1]) * dt[:, None]
            cols = [np.where(regular[:, None], ea, 0.0), np.where(regular[:, None], dv, 0.0),
                    np.where(regular[:, None], eg, 0.0), np.where(regular[:, None], dth, 0.0)]
        else:
            cols = []
        self._prev_row = (float(t[-1]), g[-1].copy(), a[-1].copy())
        cur = [t, g, a, *cols]
        if self._wrem is not None:
            cur = [np.concatenate([r, c]) for r, c in zip(self._wrem, cur)]
        k = self._k
        nw = len(cur[0]) // k
        if nw:
            self._emit_windows([c[: nw * k] for c in cur], nw, k)
        self._wrem = [c[nw * k:] for c in cur]

    def _emit_windows(self, cur, nw, k):
        t, g, a = cur[0], cur[1], cur[2]
        ar = a.reshape(nw, k, 3)
        W = self._wins
        tm = t.reshape(nw, k).mean(axis=1)
        W["tm"].append(tm)
        W["fm"].append(ar.mean(axis=1))
        W["fs"].append(ar.std(axis=1).max(axis=1))
        W["wm"].append(g.reshape(nw, k, 3).mean(axis=1))
        if self._incr:
            for name, c in zip(("xdv", "ydv", "xdth", "ydth"), cur[3:]):
                W[name].append(c.reshape(nw, k, 3).sum(axis=1))
        self._tw_pending.append(tm)
        self._resolve_windows(False)

    # ---------------------------------------------------------------------------------- truth
    def truth(self, block: Truth) -> Truth | None:
        with np.errstate(all="ignore"):
            n = len(block.t)
            if self._trows is None:
                self._trows = _RowCleaner(["lat", "lon", "h", "vel", "quat"])
            parts = [self._truth(_take(block, slice(a, a + _SUB))) for a in range(0, n, _SUB)]
            self.last_keep = keep = np.concatenate([m for m, _q in parts]) if parts else np.zeros(0, bool)
            if not keep.any():
                return None
            out = block if keep.all() else _take(block, keep)
            out = dataclasses.replace(out, t=np.asarray(out.t, float))
            if self._truth_off:
                out = dataclasses.replace(out, quat=np.concatenate([q for m, q in parts if m.any()]))
            return out

    def _truth(self, block: Truth) -> Truth | None:
        if self._trows is None:
            self._trows = _RowCleaner(["lat", "lon", "h", "vel", "quat"])
        n = len(block.t)
        bad = _truth_range_bad(block.lat, block.lon)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            if self._truth_range is None:
                self._truth_range = [0, self._n_truth_raw + k, float(block.lat[k]), float(block.lon[k]),
                                     float(block.t[k])]
            self._truth_range[0] += int(bad.sum())
            self._truth_dropped = True
        self._n_truth_raw += n
        keep = self._trows(block)
        none = (np.zeros(n, bool), None)
        if self._truth_dropped:
            return none
        idx = np.flatnonzero(keep)
        if not len(idx):
            return keep, None
        t = np.asarray(block.t, float)[idx]
        h = np.asarray(block.h, float)[idx]
        vel = np.asarray(block.vel, float)[idx]
        bad_h = (h < H_RANGE[0]) | (h > H_RANGE[1])
        vn = np.linalg.norm(vel, axis=1)
        bad_v = vn > VEL_IMPOSSIBLE
        badn = bad_h | bad_v
        if badn.any():
            k = int(np.flatnonzero(badn)[0])
            if self._timp is None:
                self._timp = [0, self._t_n_clean + k, float(t[k]), None, None]
            self._timp[0] += int(badn.sum())
            if bad_h.any():
                self._timp[3] = max(self._timp[3] or -math.inf, float(np.abs(h[bad_h]).max()))
            if bad_v.any():
                self._timp[4] = max(self._timp[4] or -math.inf, float(vn[bad_v].max()))
        self._t_n_clean += len(idx)
        keep[idx[badn]] = False
        idx, t = idx[~badn], t[~badn]
        if not len(idx):
            return keep, None
        q = np.asarray(block.quat, float)[idx]
        nq = np.linalg.norm(q, axis=1)
        Q = self._quat
        zero = ~(nq > 1e-6)
        if zero.any():
            if Q["zero_first"] is None:
                k = int(np.flatnonzero(zero)[0])
                Q["zero_first"] = (Q["n"] + k, float(t[k]))
            Q["zero"] += int(zero.sum())
        Q["n"] += len(idx)
        keep[idx[zero]] = False
        idx, t, q, nq = idx[~zero], t[~zero], q[~zero], nq[~zero]
        if not len(idx):
            return keep, None
        off = np.abs(nq - 1.0) > QUAT_NORM_TOL
        if off.any():
            if Q["off_first"] is None:
                k = int(np.flatnonzero(off)[0])
                Q["off_first"] = (Q["n_nz"] + k, float(t[k]))
                if self._L:
                    self._note("a truth quaternion norm off 1 first seen after some blocks: those were "
                               "returned unnormalised")
            Q["off"] += int(off.sum())
            self._truth_off = True
        Q["n_nz"] += len(idx)
        Q["min"], Q["max"] = min(Q["min"], float(nq.min())), max(Q["max"], float(nq.max()))
        self._qnorm.add(nq)
        self._truth_final(t, np.asarray(block.lat, float)[idx], np.asarray(block.lon, float)[idx],
                          np.asarray(block.h, float)[idx], vel[~badn][~zero])
        return keep, (q / nq[:, None] if self._truth_off else q)

    def _truth_final(self, t, lat, lon, h, vel):
        """The kept truth rows (stamps, lat, lon, h, NED velocity)."""
        m = len(t)
        if self._tr_first is None:
            self._tr_first = float(t[0])
        if self._tr_prev_t is not None:
            self._dt_truth.add(np.diff(np.concatenate([[self._tr_prev_t], t])))
        else:
            self._dt_truth.add(np.diff(t))
        self._tr_prev_t = self._tr_last = float(t[-1])
        self._L += m
        self._lat_med.add(lat)
        self._h_med.add(h)
        # longitude unwrapped as np.unwrap does over the whole truth, carried between blocks
        p = lon if self._lon_prev is None else np.concatenate([[self._lon_prev], lon])
        dd = np.diff(p)
        ddmod = np.mod(dd + np.pi, 2 * np.pi) - np.pi
        ddmod[(ddmod == -np.pi) & (dd > 0)] = np.pi
        corr = ddmod - dd
        corr[np.abs(dd) < np.pi] = 0
        cum = np.cumsum(np.concatenate([[self._unwrap_carry], corr]))
        if self._lon_prev is None:
            lon_u = lon.copy()
            lon_u[1:] = lon[1:] + cum[1:]
        else:
            lon_u = lon + cum[1:]
        self._unwrap_carry = float(cum[-1])
        self._lon_prev = float(lon[-1])
        # the truth position at GPS stamps fed before (np.interp on the segment holding each)
        if len(self._g_pending_truth):
            due = self._g_pending_truth <= t[-1]
            if due.any():
                s = self._g_pending_truth[due]
                self._g_pending_truth = self._g_pending_truth[~due]
                if self._tr_last_row is not None:
                    xt = np.concatenate([[self._tr_last_row[0]], t])
                    xl = np.concatenate([[self._tr_last_row[1]], lat])
                    xn = np.concatenate([[self._tr_last_row[2]], lon_u])
                else:
                    xt, xl, xn = t, lat, lon_u
                s = s[s >= self._tr_first]
                self._g_truth.add(s, np.column_stack([np.interp(s, xt, xl), np.interp(s, xt, xn)]))
        sec = np.floor(t)
        prev_sec = np.floor(self._tr_last_row[0]) if self._tr_last_row is not None else -np.inf
        first = np.flatnonzero(np.diff(np.concatenate([[prev_sec], sec])) > 0)
        self._coarse_truth.add(t[first], np.column_stack([lat[first], lon_u[first]]))
        self._tr_last_row = (float(t[-1]), float(lat[-1]), float(lon_u[-1]))
        # the turn fit against the truth velocity: waits for the IMU sums at each stamp
        sp = np.hypot(vel[:, 0], vel[:, 1])
        chi = np.arctan2(vel[:, 1], vel[:, 0])
        self._tr_pending.append(np.column_stack([t, sp, chi]))
        self._resolve_truth_turn()
        # the windows' nearest truth sample
        self._tw_t.append(t)
        self._tw_v.append(vel)
        self._resolve_windows(False)

    def _resolve_truth_turn(self, final=False):
        """Truth samples whose IMU sums are known (the IMU passed them) into the turn intervals."""
        if not self._tr_pending or self._cum.t0 is None:
            return
        P = np.vstack(self._tr_pending)
        due = P[:, 0] <= self._cum.t_last
        if final:
            self._tr_outside_after = int((~due).sum())
        if not due.any():
            self._tr_pending = [P]
            return
        D, self._tr_pending = P[due], ([P[~due]] if (~due).any() else [])
        before = D[:, 0] <= self._cum.t0
        self._tr_outside_before += int((D[:, 0] < self._cum.t0).sum())
        D = D[~before]
        if not len(D):
            return
        C, ex = self._cum.at(D[:, 0])
        if not ex.all():
            self._tr_turn_inexact = True
        self._tr_span_n += len(D)
        if self._tr_prev is not None:
            t = np.concatenate([[self._tr_prev[0]], D[:, 0]])
            sp = np.concatenate([[self._tr_prev[1]], D[:, 1]])
            chi = np.concatenate([[self._tr_prev[2]], D[:, 2]])
            C = np.vstack([self._tr_prev[3], C])
        else:
            t, sp, chi = D[:, 0], D[:, 1], D[:, 2]
        if len(t) > 1:
            dtv, ok1, ok2, x, y = _turn_intervals(t, sp, chi, C)
            self._tr_turn.add(dtv, _turn_weights(ok1, ok2, x, y, dtv))
        self._tr_prev = (float(t[-1]), float(sp[-1]), float(chi[-1]), C[-1].copy())

    def _resolve_windows(self, final: bool):
        """Window times whose nearest truth sample (and its neighbours) have been fed."""
        if not self._tw_pending or not self._tw_t:
            return
        if len(self._tw_pending) > 1:
            self._tw_pending = [np.concatenate(self._tw_pending)]
        tb = np.concatenate(self._tw_t)
        vb = np.concatenate(self._tw_v)
        self._tw_t, self._tw_v = [tb], [vb]
        base, Lb = self._tw_base, len(tb)
        L = base + Lb                      # truth rows so far (all of them when final)
        tm = self._tw_pending[0]
        j = np.searchsorted(tb, tm)        # local index of the first sample >= tm
        if final:
            if L < 3:
                return
            n_ok = len(tm)
        else:                              # j and the two samples after it fed (for ac at j - 1 .. j + 1)
            wait = j + 2 >= Lb
            n_ok = int(np.argmax(wait)) if wait.any() else len(tm)
        if not n_ok:
            return
        tm_all = tm
        tm, j = tm[:n_ok], j[:n_ok]
        jg = np.clip(j + base, 1, L - 1)          # as _window_speed: the nearest of j - 1 and j
        jl = jg - base
        jl = np.where(np.abs(tb[jl - 1] - tm) < np.abs(tb[jl] - tm), jl - 1, jl)
        jg = jl + base
        ia = np.where(jg == 0, 1, np.where(jg == L - 1, L - 2, jg)) - base if final else \
            np.where(jg == 0, 1, jg) - base
        with np.errstate(invalid="ignore", divide="ignore"):
            ac = np.linalg.norm(vb[ia + 1] - vb[ia - 1], axis=1) / (tb[ia + 1] - tb[ia - 1])
        self._tw_done["dist"].append(np.abs(tb[jl] - tm))
        self._tw_done["sp"].append(np.linalg.norm(vb[jl], axis=1))
        self._tw_done["ac"].append(ac)
        self._tw_pending = [tm_all[n_ok:]] if n_ok < len(tm_all) else []
        drop = max(0, int(jl[-1]) - 2)
        if drop:
            self._tw_t, self._tw_v = [tb[drop:]], [vb[drop:]]
            self._tw_base += drop

    # ---------------------------------------------------------------------------------- finish
    def finish(self, gps: Gps | None = None, mag: Mag | None = None, odometer=None) -> Validation:
        with np.errstate(all="ignore"):
            rep = self._finish(gps, mag, odometer)
        _apply_accept(rep, set(self.accept))
        return rep

    def _finish(self, gps, mag, odometer) -> Validation:
        lab = self.lab
        if self._spk is not None and not self.unsorted:
            self._spike_release(self._spk.flush())
        raw = Log(imu=None, gps=gps, mag=mag, truth=None, meta=self.meta, odometer=odometer)
        rep = Validation(log=raw)
        facts = rep.facts
        rows = self._irows or _RowCleaner([])
        rep.ran.update({"imu-nan", "imu-mostly-bad", "imu-too-short", "imu-unsorted", "imu-duplicates", "imu-impossible"})
        rep.findings.extend(rows.findings("imu", lab["imu"]))
        if rows.n and rows.nbad > 0.5 * rows.n:
            rep.findings.append(Finding("error", "imu", "imu-mostly-bad",
                                        f"{lab['imu']}: {rows.nbad} of {rows.n} rows have NaN/Inf values; the IMU data is "
                                        "unusable (check the columns/fields and units of the source)"))
            return rep
        if self._imp is not None:
            nb, k, tk, wa, ww = self._imp
            rep.findings.append(_impossible_imu_finding(lab["imu"], nb, self._n_clean, wa, ww, k, tk))
        rep.ran.add("imu-spikes")
        if self._spk is not None:
            f = _spike_finding(lab["imu"], self._spk.hits, self._keep_spikes, facts)
            if f is not None:
                rep.findings.append(f)
        else:
            facts["imu_spikes"] = {"rows": 0, "values": 0, "repaired": False}
        if self._incr:
            step = self._dt_clean.median()
            step = 0.0 if step is None else max(step, 0.0)
            if step > 0 and (self._kept_dv > ACCEL_IMPOSSIBLE * 10 * step or self._kept_dth > GYRO_IMPOSSIBLE * 10 * step
                             or self._dropped_crit <= step):
                self._note("an impossible-increment verdict judged with the median step so far differs with "
                           "the whole log's")
        if self._n_fin < 2:
            rep.findings.append(Finding("error", "imu", "imu-too-short",
                                        f"{lab['imu']}: {self._n_fin} usable samples; at least 2 are needed"))
            return rep

        # ---- GPS, magnetometer (whole), truth (reduced)
        gps = _check_gps_rows(gps, lab, rep)
        if mag is not None and len(mag.t):
            rep.ran.update({"mag-nan", "mag-unsorted", "mag-duplicates"})
            mag = _clean_in_blocks(mag, ["field"], "mag", lab["mag"], rep)
        # the truth as the whole-log path has it after its cleaning: None (range error, every
        # quaternion zero), else its rows (self._L, maybe 0)
        truth_none = self._truth_none()
        have_truth = not truth_none and self._L > 0
        if self._trows is not None and self._trows.n:
            rep.ran.update({"truth-range", "truth-nan", "truth-unsorted", "truth-duplicates", "truth-impossible",
                            "truth-quat"})
            if self._truth_range is not None:
                nb, k, la, lo, tk = self._truth_range
                rep.findings.append(_truth_range_finding(lab["truth"], la, lo, k, tk, nb, self._n_truth_raw))
            else:
                rep.findings.extend(self._trows.findings("truth", lab["truth"]))
                if self._timp is not None:
                    nb, k, tk, hm, vm = self._timp
                    rep.findings.append(_impossible_nav_finding("truth", lab["truth"], nb, self._t_n_clean, k, tk, hm, vm))
                Q = self._quat
                if Q["zero"]:
                    rep.findings.append(_quat_zero_finding(lab["truth"], Q["zero"], Q["n"], *Q["zero_first"]))
                if Q["off"]:
                    med = self._qnorm.median()
                    spread = max(abs(Q["min"] / med - 1.0), abs(Q["max"] / med - 1.0))
                    rep.findings.append(_quat_off_finding(lab["truth"], med, spread, Q["off"], Q["n_nz"], Q["min"],
                                                          Q["max"], *Q["off_first"]))
        if gps is not None and len(gps.t):
            rep.ran.update({"gps-cov-zero", "gps-cov-invalid"})
            gps = _check_gps_cov_values(gps, lab["gps"], rep)
        rep.log = raw.with_(gps=gps, mag=mag)

        # ---- time: base, gaps and overlap
        rep.ran.update({"imu-gaps", "imu-time-units"})
        med = self._dt_fin.median()
        time_ok = _check_time_units_from(med, self._t_last - self._t_first, gps, lab, rep)
        g = self._gaps(med)
        facts["imu_gaps"] = g
        if g and g["count"] and time_ok:
            rep.findings.append(_gap_finding("imu", lab["imu"], g, "IMU step"))
        t_imu = (self._t_first, self._t_last)
        _check_gps_mag_time(gps, mag, t_imu, lab, rep, facts)
        if have_truth:
            rep.ran.update({"truth-no-overlap", "truth-partial-overlap"})
            self._truth_overlap(t_imu, lab["truth"], rep)

        lat_ref, h_ref = None, None
        if have_truth:
            la, hh = self._lat_med.median(), self._h_med.median()
            if math.isfinite(la) and abs(la) <= math.pi / 2 and math.isfinite(hh):
                lat_ref, h_ref = la, hh
                if not (self._lat_med.bits == 0 and self._h_med.bits == 0):
                    self._note("more distinct truth latitudes/heights than _DISTINCT_CAP: the reference "
                               f"position is their median to a relative {max(self._lat_med.rel_error, self._h_med.rel_error):.2g}")
        if lat_ref is None and gps is not None and len(gps.t):
            lat_ref, h_ref = _reference_position(Log(imu=None, gps=gps))
        facts["reference_lat_deg"] = None if lat_ref is None else math.degrees(lat_ref)

        # ---- GPS content
        if gps is not None and len(gps.t):
            _check_gps_content(gps, lab["gps"], rep, None if truth_none else self._gps_truth)

        # ---- IMU physics
        rep.ran.update({"imu-increments", "accel-units", "accel-gravity", "accel-z-up", "accel-tilted", "gyro-deg",
                        "gyro-scale", "gyro-sign"})
        self._finish_windows(med)
        if time_ok and self._incr and self._n_fin >= 3:
            k = max(4, int(round(WINDOW_S / med))) if med > 0 else 4
            nw = self._n_fin // k
            if nw >= 3:
                W = self._wins
                _increments_from({"dv": (_rows(W["xdv"], 3), _rows(W["ydv"], 3)),
                                  "dtheta": (_rows(W["xdth"], 3), _rows(W["ydth"], 3))}, nw, k, med, lab["imu"], rep)
        suspect = {"gps-vel-enu", "gps-latlon-swapped", "gps-vel-mismatch", "gps-latlon-radians"} & rep.codes()
        gvel = None if suspect else _velocity_source(gps, None)
        truth_vel = have_truth and self._L >= 3
        if time_ok:
            win = self._windows_result(med, gvel, truth_vel)
            _check_gravity(None, win, lat_ref, h_ref, lab["imu"], rep)
            if gvel is not None:
                turn = self._turn_at_gps(gvel)
            elif truth_vel:
                turn = _turn_from_intervals("truth velocity", self._tr_span_n, self._tr_turn)
                if self._tr_turn_inexact:
                    self._note("truth samples fed after the IMU passed them: the IMU sums there interpolated")
                if not self._tr_turn.bits == 0:
                    self._note("more distinct truth steps than _DISTINCT_CAP: the turn fit's interval selection "
                               f"to a relative {self._tr_turn.rel_error:.2g}")
            else:
                turn = None
            _check_gyro_from(turn, self._nbig, self._n_fin, self._wmax, win, lat_ref, lab["imu"], rep)
            if gvel is None and not truth_vel and gps is not None and not rep.errors:
                rep.ran.add("gps-latlon-swapped")
                src = _fix_velocity(gps)
                if src is not None:
                    _check_track_mirror_from(self._turn_at_gps(src), win, lab, rep)

        if mag is not None and len(mag.t):
            rep.ran.add("mag-units")
            _check_mag(mag, lab["mag"], rep)
        if self.inexact:
            facts["checker_inexact"] = list(self.inexact)
        rank = {"log": 0, "imu": 1, "gps": 2, "mag": 3, "truth": 4}
        rep.findings.sort(key=lambda f: (f.level != "error", rank.get(f.stream, 9)))
        return rep

    def _truth_none(self) -> bool:
        return self._trows is None or self._truth_range is not None or \
            (self._quat["zero"] > 0 and self._quat["n_nz"] == 0)

    def _gaps(self, med) -> dict | None:
        D = self._dt_fin
        if self._n_fin < 3 or not med > 0:
            return None
        big = D.above(GAP_FACTOR * med)
        cnt = int(D.counts[big].sum())
        out = {"median_step_s": med, "count": cnt, "largest_s": None, "largest_at_s": None,
               "missing_s": float(((D.keys[big] - med) * D.counts[big]).sum())}
        if cnt:
            out["largest_s"], out["largest_at_s"] = self._largest
        if D.bits:
            self._note(f"more distinct IMU steps than _DISTINCT_CAP: the median step and gaps to a relative "
                       f"{D.rel_error:.2g}")
        return out

    def _truth_overlap(self, t_imu, label, rep):
        a, b = self._tr_first, self._tr_last
        if b < t_imu[0] or a > t_imu[1]:
            _check_overlap(np.array([a, b]), t_imu, "truth", label, rep, error=False)
            return
        self._resolve_truth_turn(final=True)
        outside = self._tr_outside_before + self._tr_outside_after
        if outside > 0.1 * self._L:
            rep.findings.append(Finding("warning", "truth", "truth-partial-overlap",
                                        f"{label}: {outside} of {self._L} rows fall outside the IMU's time span "
                                        f"{t_imu[0]:.3f} .. {t_imu[1]:.3f} s and are not used"))

    def _gps_truth(self, gps, label, rep):
        if self._L < 2:
            return
        m = (gps.t >= self._tr_first) & (gps.t <= self._tr_last)
        if m.sum() < 3:
            return
        s = gps.t[m]
        _r, found = self._g_truth.get(s)
        if not found.all():
            self._gps_truth_fallback(s[~found])
        rows, _f = self._g_truth.get(s)
        _check_gps_truth_from(gps, m, rows[:, 0], rows[:, 1], label, rep)

    def _cum_at_gps(self, s):
        _r, found = self._g_cum.get(s)
        if not found.all():
            self._note("GPS stamps not fed before the IMU passed them: the IMU sums there interpolated")
            self._gps_cum(np.unique(s[~found]))
        return self._g_cum.get(s)[0]

    def _turn_at_gps(self, src) -> dict | None:
        """_turn_ratio against a velocity source known at the end (GPS velocity, course of the fixes)."""
        tv, v, name = src
        m = (tv > self._t_first) & (tv <= self._t_last)
        tv, v = tv[m], v[m]
        if len(tv) < 12:
            return None
        sp = np.hypot(v[:, 0], v[:, 1])
        chi = np.arctan2(v[:, 1], v[:, 0])
        dtv, ok1, ok2, x, y = _turn_intervals(tv, sp, chi, self._cum_at_gps(tv))
        D = _Distinct(nsum=11)
        D.add(dtv, _turn_weights(ok1, ok2, x, y, dtv))
        return _turn_from_intervals(name, len(tv), D)

    def _finish_windows(self, med):
        """The windows still to form: the log was shorter than the start, or the last rows."""
        if self._k is None and med is not None and med > 0:
            k = max(4, int(round(WINDOW_S / med)))
            n = self._n_fin
            if n < k:                          # one window of every row (as _windows does)
                rows, self._start = self._start, []
                cols = [np.concatenate([r[i] for r in rows]) for i in range(3)]
                self._emit_windows(cols, 1, n)
                self._med_w, self._k = med, n
                return
            self._begin_windows(med, k)
        elif self._k is not None and med is not None and med > 0:
            k = max(4, int(round(WINDOW_S / med)))
            lo, hi = sorted((GAP_FACTOR * self._med_w, GAP_FACTOR * med))
            if k != self._k or (self._incr and lo != hi and
                                self._dt_fin.counts[(self._dt_fin.keys > lo) & (self._dt_fin.keys <= hi)].sum()):
                self._note(f"the 1-s windows use the median step of the first rows ({self._med_w:.6g} s, "
                           f"{self._k} rows) while the whole log's is {med:.6g} s ({k} rows)")

    def _windows_result(self, med, gvel, truth_vel) -> _Windows | None:
        if not (med is not None and med > 0):
            return None
        W = self._wins
        tm = _rows(W["tm"])
        fm = _rows(W["fm"], 3)
        fn = np.linalg.norm(fm, axis=1)
        fs = _rows(W["fs"])
        with np.errstate(invalid="ignore", divide="ignore"):
            steady = fs < ACCEL_STEADY * fn
        if gvel is not None:
            speed, acc = _window_speed(tm, gvel)
        elif truth_vel:
            self._resolve_windows(True)
            period = self._dt_truth.median()
            near = _rows(self._tw_done["dist"]) <= max(1.5 * period, WINDOW_S)
            speed = np.where(near, _rows(self._tw_done["sp"]), np.nan)
            acc = np.where(near, _rows(self._tw_done["ac"]), np.nan)
        else:
            speed = acc = None
        return _Windows(tm, fm, fn, _rows(W["wm"], 3), steady, speed, acc, med)


def _validate_stream(log: Log, path=None, accept=(), block: int = 65536) -> Validation | None:
    """:func:`validate` through the :class:`Checker`, the IMU and truth fed in blocks of ``block`` rows
    interleaved by time (the GPS stamps first); None when the log is not sorted (the caller then
    validates it whole). The cleaned IMU/truth are the log's own arrays when no row is dropped, else
    one copy of the kept rows (as the whole-log path)."""
    ck = Checker(path, accept=accept, meta=log.meta if isinstance(log.meta, dict) else None)
    if log.gps is not None and len(log.gps.t):
        ck.gps(log.gps)
    imu, tr = log.imu, log.truth
    n, L = len(imu.t), 0 if tr is None else len(tr.t)
    keep_i = np.zeros(n, bool)
    keep_t = np.zeros(L, bool)
    quats = []                            # the kept truth quaternions (normalised when the norms are off)
    j = 0

    def truth_block():
        nonlocal j
        b = min(j + block, L)
        out = ck.truth(_take(tr, slice(j, b)))
        keep_t[j:b] = ck.last_keep
        if out is not None:
            quats.append(out.quat)
        j = b

    for a in range(0, n, block):
        b = min(a + block, n)
        ck.imu(_take(imu, slice(a, b)))
        keep_i[a:b] = ck.last_keep
        while j < L and (b >= n or tr.t[min(j + block, L) - 1] <= imu.t[b - 1]):
            truth_block()
        if ck.unsorted:
            return None
    while j < L:
        truth_block()
    if tr is not None and not L:
        ck.truth(tr)                      # an empty truth is a truth (the whole-log path's checks that ran)
    if ck.unsorted:
        return None
    rep = ck.finish(log.gps, log.mag, log.odometer)
    if {"imu-mostly-bad", "imu-too-short"} & rep.codes():
        rep.log = log
        return rep
    imu_c = imu if keep_i.all() else _take(imu, keep_i)
    imu_c = apply_imu_repairs(dataclasses.replace(imu_c, t=np.asarray(imu_c.t, float)), ck.imu_repairs())
    truth_c = None
    if tr is not None and not ck._truth_none():
        truth_c = tr if keep_t.all() else _take(tr, keep_t)
        truth_c = dataclasses.replace(truth_c, t=np.asarray(truth_c.t, float))
        if ck._truth_off:
            truth_c = dataclasses.replace(truth_c, quat=np.concatenate(quats))
    rep.log = log.with_(imu=imu_c, truth=truth_c, gps=rep.log.gps, mag=rep.log.mag)
    return rep
