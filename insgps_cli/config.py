"""Filter tuning: TOML files, presets, validation with key-named errors, conversion to SI.

The configuration is a two-level table in datasheet units (the units users read off a data
sheet); a value may carry its own unit ("15 mGal", converted to the key's unit at load by
:mod:`.units`); :func:`to_si` converts the table once. Every key, its unit and its meaning are in ``SCHEMA``;
``insgps replay --print-config`` prints the resolved table. See formats/config.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .errors import ConfigError, UsageError

DEG = math.pi / 180.0
MG = 9.80665e-3          # m/s^2 per milli-g
DEG_H = DEG / 3600.0     # rad/s per deg/h

# key -> (kind, unit, description); kind: "vec" (number or 3 numbers), "num", "bool", "str",
# "ref" (3 numbers or the string "log")
SCHEMA: dict[str, dict[str, tuple[str, str, str]]] = {
    "imu": {
        "arw": ("vec", "deg/sqrt(h)", "gyro angle random walk (white rate noise)"),
        "vrw": ("vec", "m/s/sqrt(h)", "accelerometer velocity random walk (white specific-force noise)"),
        "gyro_bias_instability": ("vec", "deg/h", "gyro bias Gauss-Markov steady-state sigma"),
        "gyro_bias_tau": ("vec", "s", "gyro bias Gauss-Markov correlation time (inf = random walk)"),
        "gyro_bias_rw": ("vec", "deg/h/sqrt(h)", "gyro rate random walk (bias random-walk PSD)"),
        "accel_bias_instability": ("vec", "mg", "accelerometer bias Gauss-Markov steady-state sigma"),
        "accel_bias_tau": ("vec", "s", "accelerometer bias correlation time (inf = random walk)"),
        "accel_bias_rw": ("vec", "m/s/h/sqrt(h)", "accelerometer bias random walk"),
        "gyro_turn_on_bias": ("vec", "deg/h", "initial gyro bias uncertainty (with the instability, gives P0)"),
        "accel_turn_on_bias": ("vec", "mg", "initial accelerometer bias uncertainty"),
        "gyro_bias_init": ("vec", "deg/h", "initial gyro bias estimate"),
        "accel_bias_init": ("vec", "mg", "initial accelerometer bias estimate"),
        "gyro_psd": ("vec", "rad^2/s", "SI override of arw: gyro white-noise PSD q_g"),
        "accel_psd": ("vec", "m^2/s^3", "SI override of vrw: accelerometer white-noise PSD q_a"),
        "gyro_bias_psd": ("vec", "rad^2/s^3", "SI override: gyro bias driving-noise PSD q_bg"),
        "accel_bias_psd": ("vec", "m^2/s^5", "SI override: accelerometer bias driving-noise PSD q_ba"),
        "gyro_scale_factor": ("vec", "ppm", "initial gyro scale-factor error sigma (states >= 21; P0 of states 15-17)"),
        "accel_scale_factor": ("vec", "ppm", "initial accelerometer scale-factor error sigma (states >= 21; P0 of "
                               "states 18-20)"),
        "gyro_misalignment": ("vec", "mrad", "initial gyro misalignment sigma per sensing axis x, y, z (states = 27: "
                              "P0 of the estimated entries of M_g in that row)"),
        "accel_misalignment": ("vec", "mrad", "initial accelerometer misalignment sigma per sensing axis (states = 27: "
                               "P0 of the estimated entries of M_a in that row)"),
        "gyro_scale_factor_rw": ("vec", "ppm/sqrt(h)", "gyro scale-factor random walk (states >= 21; 0 = random "
                                 "constant)"),
        "accel_scale_factor_rw": ("vec", "ppm/sqrt(h)", "accelerometer scale-factor random walk (states >= 21)"),
        "gyro_misalignment_rw": ("vec", "mrad/sqrt(h)", "gyro misalignment random walk per sensing axis (states = 27)"),
        "accel_misalignment_rw": ("vec", "mrad/sqrt(h)", "accelerometer misalignment random walk per sensing axis "
                                  "(states = 27)"),
    },
    "init": {
        "sigma_pos": ("vec", "m", "initial position sigma (N, E, D)"),
        "sigma_vel": ("vec", "m/s", "initial velocity sigma (N, E, D)"),
        "sigma_att": ("vec", "deg", "initial attitude sigma (phi N, E, D)"),
        "attitude_error": ("vec", "deg", "error (roll, pitch, yaw) added to a truth initialisation"),
        "align_duration": ("num", "s", "longest static interval used by --init align (it ends earlier at the "
                           "first motion)"),
        "heading": ("num", "deg", "heading for --init align when the gyros cannot gyrocompass and there is no "
                    "magnetometer (not set by default)"),
        "heading_sigma": ("num", "deg", "sigma of a heading from [init] heading or the magnetometer"),
        "declination": ("num", "deg", "magnetic declination added to the magnetometer heading (east positive)"),
        "latitude": ("num", "deg", "explicit initial state (--init config, the default when given): latitude of the "
                     "IMU (not set by default; latitude, longitude and height go together)"),
        "longitude": ("num", "deg", "explicit initial state: longitude of the IMU"),
        "height": ("num", "m", "explicit initial state: ellipsoidal height of the IMU"),
        "velocity": ("vec", "m/s", "explicit initial state: velocity (N, E, D)"),
        "attitude": ("vec", "deg", "explicit initial state: roll, pitch, yaw (ZYX Euler angles, body FRD -> NED)"),
        "time": ("num", "s", "explicit initial state: its time on the log's clock (not set: the first IMU sample)"),
    },
    "gps": {
        "sigma_pos": ("vec", "m", "fix position sigma (N, E, D) when the receiver gives none"),
        "sigma_vel": ("vec", "m/s", "fix velocity sigma (N, E, D) when the receiver gives none"),
        "use_receiver_covariance": ("bool", "", "use the covariance the log carries when it has one"),
        "lever_arm": ("vec", "m", "IMU -> antenna lever arm in body axes (F, R, D)"),
        "gate_probability": ("num", "", "chi-square gate probability (0 = no gating)"),
        "gate_reset_after": ("num", "", "closed loop: this many consecutive fixes rejected by the gate whose innovations "
                             "agree with each other re-anchor the filter on the last one (P of position, velocity and "
                             "attitude scaled by the innovation test ratio until its NIS is its expected value, with a "
                             "warning; position alone after a GNSS jump); 0 = never"),
        "reanchor_timeout": ("num", "s", "closed loop: a run of gate rejections lasting this long re-anchors the filter "
                             "even when the fixes disagree with each other; 0 = never"),
        "min_sigma_pos": ("vec", "m", "floor on the receiver's position sigma (N, E, D); 0 = none"),
        "min_sigma_vel": ("vec", "m/s", "floor on the receiver's velocity sigma (N, E, D); 0 = none"),
        "use_velocity": ("bool", "", "use the GPS velocity as well as the position"),
        "velocity_delay": ("num", "s", "the receiver's velocity is valid this long before its fix's stamp (RTKLIB's "
                           "mean over the epoch interval: half the step); each fix then gets the velocity at its stamp, "
                           "interpolated between the rows (insgps_cli/gnss_model.py; insgps tune measures it); 0 = as is"),
        "time_offset": ("num", "s", "the fixes are valid this long after their stamps on the IMU's clock (an IMU logging "
                        "delay the log's time stamps do not remove shows here): every fix's stamp moved by it before "
                        "the filter (insgps_cli/gnss_model.py; insgps tune --time-offset auto estimates it); 0 = as is"),
        "error_model": ("str", "", "the receiver's position error in the EKFs: white (the fix sigmas alone; default) or "
                        "markov (plus a first-order Gauss-Markov error per axis N, E, D of sigma markov_sigma and "
                        "correlation time markov_tau, three more error states: an RTK solution's time-correlated "
                        "errors; formats/config.md)"),
        "markov_sigma": ("vec", "m", "error_model = markov: steady-state sigma of the receiver's Gauss-Markov position "
                         "error (N, E, D; [h, h, v] for horizontal / vertical)"),
        "markov_tau": ("vec", "s", "error_model = markov: correlation time of the receiver's Gauss-Markov position "
                       "error (N, E, D)"),
    },
    "filter": {
        "q_discretization": ("str", "", "first (Q = G Qc G' dt) or trapezoid (KF-GINS)"),
        "mechanization": ("str", "", "strapdown algorithm: B (increments, coning/sculling; default) or A "
                          "(first order on rates, the thesis's)"),
        "covariance_step": ("num", "s", "covariance propagation step: 0 = every IMU sample (default, as KF-GINS); "
                            "> 0 = accumulate Phi and Q over steps of this length (always propagated before an update)"),
        "attitude_reset": ("str", "", "closed loop: what each feedback C <- Exp(phi^) C does to P: rotate (default; "
                           "P's attitude rows and columns rotated by Exp(phi^): the body-frame attitude error's "
                           "covariance is kept, consistent with large corrections such as a consumer IMU's turn-on "
                           "bias), jacobian (P <- G P G^T, G = I + [phi^ x]/2) or none (P unchanged, as KF-GINS)"),
        "bias_model": ("str", "", "bias states of the EKFs: single (one state per sensor axis, as KF-GINS: turn-on bias, "
                       "instability and random walk in it, the instability a Gauss-Markov process with [imu] *_bias_tau "
                       "on that state) or markov (a second state per axis: the total bias b = c + g of a turn-on part c "
                       "(random constant, plus the random walk) and a first-order Gauss-Markov instability g of sigma "
                       "*_bias_instability and tau *_bias_tau, 6 more states; exact for the generator's sensor model); "
                       "formats/config.md"),
        "states": ("num", "", "IMU error states of the EKFs: 15 (biases; scale factors and misalignments folded into "
                   "them), 21 (+ gyro and accelerometer scale factors, as KF-GINS) or 27 (+ the six off-diagonal gyro "
                   "misalignment / non-orthogonality entries); formats/config.md"),
        "curvature_consider": ("bool", "", "the EKFs' and the smoother's REPORTED accelerometer-bias covariance "
                               "(sigma, envelopes, export, NEES) includes the variance of the second-order "
                               "specific-force term the first-order filter drops (a consider covariance from the "
                               "filter's own P; the solution and the filter's P are unchanged): the unobservable "
                               "bias/tilt mode of a steady turn with a consumer IMU; docs/curvature.md"),
        "max_imu_gap": ("num", "s", "longest IMU gap integrated as one step; after a longer gap every estimator "
                        "restarts from the next GPS fix (position and velocity from the fix, attitude and biases "
                        "carried, P inflated) and the gap is marked in the summary and recording; 0 = never restart"),
    },
    "aiding": {
        "sources": ("str", "", "aiding sources beside the GNSS, comma-separated: nhc, zupt, zaru, odometer (\"\" = "
                    "none; --aiding overrides)"),
        "mounting": ("vec", "deg", "IMU body axes in the vehicle frame (roll, pitch, yaw): C_b^v = Rz(yaw) Ry(pitch) "
                     "Rx(roll); the vehicle frame is FRD with x along the car"),
        "gate_probability": ("num", "", "chi-square gate probability of every aiding update (0 = no gating)"),
        "nhc_rate": ("num", "Hz", "rate of the non-holonomic constraint updates"),
        "nhc_sigma_lateral": ("num", "m/s", "NHC noise sigma of the vehicle's lateral velocity"),
        "nhc_sigma_vertical": ("num", "m/s", "NHC noise sigma of the vehicle's vertical velocity"),
        "nhc_lever_arm": ("vec", "m", "IMU -> the vehicle point without sideslip (rear axle centre), body FRD"),
        "nhc_min_speed": ("num", "m/s", "NHC only while the estimated speed is above this (0 = always; at a "
                          "standstill its attitude Jacobian, taken at a velocity estimate that is noise, would make "
                          "the yaw look observable)"),
        "nhc_specific_force": ("str", "", "specific force in the accelerometer scale-factor / misalignment columns of F "
                               "while the NHC is on (states 21 / 27): constrained (default: that of the motion the NHC "
                               "assumes, without the vehicle's own lateral / vertical acceleration, whose velocity is the "
                               "NHC's noise; docs/aiding.md) or measured (as without the NHC)"),
        "zupt_rate": ("num", "Hz", "rate of the ZUPT / ZARU updates while still"),
        "zupt_sigma": ("num", "m/s", "ZUPT noise sigma per NED axis"),
        "zaru_sigma": ("num", "deg/s", "ZARU noise sigma per body axis (the gyro mean over still_window)"),
        "still_window": ("num", "s", "standstill detector window (centred)"),
        "still_accel_std": ("num", "m/s^2", "still when the specific-force norm's std over the window is below this"),
        "still_gyro": ("num", "deg/s", "... and the norm of the window's mean gyro rate below this"),
        "still_gnss_speed": ("num", "m/s", "... and a GNSS speed within 0.5 s, when there is one, below this"),
        "still_odometer_speed": ("num", "m/s", "... and the mean odometer speed over the window, when the log has one, below "
                                 "this"),
        "odometer_sigma": ("num", "m/s", "odometer speed noise sigma"),
        "odometer_lever_arm": ("vec", "m", "IMU -> the point whose forward speed the odometer measures, body FRD"),
        "odometer_scale_init": ("num", "%", "initial odometer scale-factor estimate s (measured = (1 + s) true)"),
        "odometer_scale_sigma": ("num", "%", "initial scale-factor sigma"),
        "odometer_scale_rw": ("num", "%/sqrt(h)", "scale-factor random walk"),
    },
    "ogg": {
        "earth_model": ("str", "", "paper (flat non-rotating Earth, as in the thesis; default, for fidelity) or ned "
                        "(earth rate, transport rate and Coriolis removed; recommended for real use, SPEC 6.7)"),
        "normalization": ("str", "", "unit (default: unit vectors and b2/g, k1 v~/g, so gamma1, gamma2 are in rad/s) "
                          "or none (the printed form, numerically stiff; SPEC 6.4)"),
        "k1": ("num", "1/s", "velocity-innovation gain k1"),
        "gamma1": ("num", "rad/s", "gain of the magnetometer (r1) correction"),
        "gamma2": ("num", "rad/s", "gain of the apparent-acceleration (r2) correction (s^3/m^2 with normalization none)"),
        "initial_attitude_error": ("vec", "deg", "error (roll, pitch, yaw) added to the --init attitude for the "
                                   "observer's Q(0) (0 by default; --preset thesis: the thesis test 30, -20, 120 = a "
                                   "128 deg rotation)"),
        "initial_velocity": ("str", "", "v_hat(0): gps (the GPS velocity at the start; default) or thesis ([0, 1, 0] m/s)"),
        "saturation": ("num", "m/s^2", "bound a_max on the norm of k1 v~ (0 = off)"),
        "velocity_interpolation": ("str", "", "GPS velocity and magnetometer at the IMU epochs: linear (offline "
                                   "interpolation between samples; default) or hold (zero-order hold, real-time-like)"),
        "mag_reference": ("ref", "T", "reference field r1 in NED (3 numbers, tesla; normalised) or \"log\" (the "
                          "log's mag_reference_ned metadata)"),
    },
}
Q_DISCRETIZATIONS = ("first", "trapezoid")
STATES = (15, 21, 27)     # [filter] states (estimators/error_model.py)
MECHANIZATIONS = ("B", "A")
ATTITUDE_RESETS = ("rotate", "jacobian", "none")
BIAS_MODELS = ("single", "markov")
GNSS_ERROR_MODELS = ("white", "markov")     # [gps] error_model (estimators/error_model.py gnss_markov_*)
NHC_SPECIFIC_FORCES = ("constrained", "measured")     # [aiding] nhc_specific_force (docs/aiding.md)
OGG_CHOICES = {"ogg.earth_model": ("paper", "ned"), "ogg.normalization": ("unit", "none"),
               "ogg.initial_velocity": ("gps", "thesis"), "ogg.velocity_interpolation": ("linear", "hold")}
THESIS_MAG_REFERENCE_T = [18e-6, 0.0, 45e-6]   # [T] r1 = [0.18, 0, 0.45] G in NED (SPEC 6.5)

_BASE = {
    "imu": {"arw": 0.2, "vrw": 0.1, "gyro_bias_instability": 10.0, "gyro_bias_tau": 1000.0, "gyro_bias_rw": 0.0,
            "accel_bias_instability": 0.5, "accel_bias_tau": 1000.0, "accel_bias_rw": 0.0,
            "gyro_turn_on_bias": 100.0, "accel_turn_on_bias": 10.0,
            "gyro_bias_init": [0.0, 0.0, 0.0], "accel_bias_init": [0.0, 0.0, 0.0],
            "gyro_scale_factor": 1000.0, "accel_scale_factor": 1000.0, "gyro_misalignment": 1.0,
            "accel_misalignment": 1.0, "gyro_scale_factor_rw": 0.0, "accel_scale_factor_rw": 0.0,
            "gyro_misalignment_rw": 0.0, "accel_misalignment_rw": 0.0},
    "init": {"sigma_pos": [1.0, 1.0, 1.0], "sigma_vel": [0.1, 0.1, 0.1], "sigma_att": [1.0, 1.0, 1.0],
             "attitude_error": [0.0, 0.0, 0.0], "align_duration": 60.0,
             "heading_sigma": 5.0, "declination": 0.0},     # init.heading: not set by default
    "gps": {"sigma_pos": [2.0, 2.0, 4.0], "sigma_vel": [0.1, 0.1, 0.1], "use_receiver_covariance": True,
            "lever_arm": [0.0, 0.0, 0.0], "gate_probability": 0.9999, "gate_reset_after": 2,
            "reanchor_timeout": 5.0,
            "min_sigma_pos": [0.0, 0.0, 0.0], "min_sigma_vel": [0.0, 0.0, 0.0], "use_velocity": True,
            "velocity_delay": 0.0},
    "filter": {"q_discretization": "trapezoid", "mechanization": "B", "covariance_step": 0.0, "max_imu_gap": 1.0,
               "states": 15, "attitude_reset": "rotate", "bias_model": "single", "curvature_consider": False},
    "aiding": {"sources": "", "mounting": [0.0, 0.0, 0.0], "gate_probability": 0.9999, "nhc_rate": 10.0,
               "nhc_sigma_lateral": 0.1, "nhc_sigma_vertical": 0.1, "nhc_lever_arm": [0.0, 0.0, 0.0],
               "nhc_min_speed": 0.5, "nhc_specific_force": "constrained", "zupt_rate": 10.0, "zupt_sigma": 0.02, "zaru_sigma": 0.05,
               "still_window": 1.0, "still_accel_std": 0.15, "still_gyro": 0.5, "still_gnss_speed": 0.2,
               "still_odometer_speed": 0.05, "odometer_sigma": 0.05, "odometer_lever_arm": [0.0, 0.0, 0.0], "odometer_scale_init": 0.0,
               "odometer_scale_sigma": 1.0, "odometer_scale_rw": 0.0},
    "ogg": {"earth_model": "paper", "normalization": "unit", "k1": 1.0, "gamma1": 10.0, "gamma2": 10.0,
            "initial_attitude_error": [0.0, 0.0, 0.0], "initial_velocity": "gps", "saturation": 0.0,
            "velocity_interpolation": "linear", "mag_reference": list(THESIS_MAG_REFERENCE_T)},
}

# [T] tuning (SPEC §7.5): Q_c = diag(q) at the IMU rate, GM rates 0.1 and 0.01 1/s, R = 1e-2 I;
# P0 from the injected bias distribution U[0, B) (SPEC §5.7): estimate B/2, sigma B/sqrt(12).
_THESIS_BA, _THESIS_BG = 0.1, 0.01
THESIS = {
    "imu": {"accel_psd": [1e-1, 1e-1, 1e-3], "gyro_psd": [1e-3, 1e-5, 1e-3],
            "accel_bias_psd": [1e-6, 1e-4, 1e-5], "gyro_bias_psd": [1e-5, 1e-4, 1e-6],
            "accel_bias_tau": 10.0, "gyro_bias_tau": 100.0,
            "accel_bias_instability": 0.0, "gyro_bias_instability": 0.0,
            "accel_turn_on_bias": _THESIS_BA / math.sqrt(12.0) / MG,
            "gyro_turn_on_bias": _THESIS_BG / math.sqrt(12.0) / DEG_H,
            "accel_bias_init": [_THESIS_BA / 2 / MG] * 3, "gyro_bias_init": [_THESIS_BG / 2 / DEG_H] * 3},
    "init": {"sigma_pos": [1.0, 1.0, 1.0], "sigma_vel": [0.1, 0.1, 0.1], "sigma_att": [0.5, 0.5, 0.5]},
    "gps": {"sigma_pos": [0.1, 0.1, 0.1], "sigma_vel": [0.1, 0.1, 0.1], "use_receiver_covariance": False,
            # no gate recovery: keeps the open loop's divergence with [T]'s biases visible (SPEC §5.5)
            "gate_reset_after": 0},
    # the thesis's observer test (SPEC §6.5): Q(0) 128 deg away from the --init attitude
    "ogg": {"initial_attitude_error": [30.0, -20.0, 120.0]},
}

PRESETS = ("default", "thesis", "physical")


def _merge(base, over):
    out = {k: dict(v) for k, v in base.items()}
    for sec, tab in over.items():
        out.setdefault(sec, {}).update(tab)
    return out


def validate(doc, path=None) -> dict:
    """Check sections, keys and value types; returns a normalised copy. Errors name the key."""
    if not isinstance(doc, dict):
        raise ConfigError(path, None, "the configuration must be a table")
    out = {}
    for sec, tab in doc.items():
        if sec == "preset":
            continue
        if sec not in SCHEMA:
            raise ConfigError(path, sec, f"unknown section (known: {', '.join(SCHEMA)})")
        if not isinstance(tab, dict):
            raise ConfigError(path, sec, "must be a table")
        out[sec] = {}
        for key, val in tab.items():
            full = f"{sec}.{key}"
            if full == "filter.reset_jacobian":
                raise ConfigError(path, full, 'replaced by [filter] attitude_reset: "jacobian" (was true), "none" '
                                  '(was false) or "rotate" (the default)')
            if key not in SCHEMA[sec]:
                raise ConfigError(path, full, f"unknown key (known in [{sec}]: {', '.join(SCHEMA[sec])})")
            kind, unit, _ = SCHEMA[sec][key]
            out[sec][key] = _check_value(path, full, kind, val, unit)
    return out


def _check_value(path, key, kind, val, unit=""):
    def num(v):
        if isinstance(v, str) and kind != "str":
            # a value with its unit ("15 mGal", "0.1 deg/sqrt(h)"): converted once, here, to the key's unit
            from .units import UnitError, convert

            try:
                v = convert(v, unit)
            except UnitError as e:
                raise ConfigError(path, key, f"{e} (the key's unit: {unit or 'none'})") from None
        if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v):
            raise ConfigError(path, key, f"must be a number, not {v!r}")
        return float(v)

    if kind == "bool":
        if not isinstance(val, bool):
            raise ConfigError(path, key, f"must be true or false, not {val!r}")
        return val
    if kind == "str":
        if not isinstance(val, str):
            raise ConfigError(path, key, f"must be a string, not {val!r}")
        if key == "filter.q_discretization" and val not in Q_DISCRETIZATIONS:
            raise ConfigError(path, key, f"must be one of {', '.join(Q_DISCRETIZATIONS)}, not {val!r}")
        if key == "filter.mechanization" and val not in MECHANIZATIONS:
            raise ConfigError(path, key, f"must be one of {', '.join(MECHANIZATIONS)}, not {val!r}")
        if key == "filter.attitude_reset" and val not in ATTITUDE_RESETS:
            raise ConfigError(path, key, f"must be one of {', '.join(ATTITUDE_RESETS)}, not {val!r}")
        if key == "filter.bias_model" and val not in BIAS_MODELS:
            raise ConfigError(path, key, f"must be one of {', '.join(BIAS_MODELS)}, not {val!r}")
        if key == "gps.error_model" and val not in GNSS_ERROR_MODELS:
            raise ConfigError(path, key, f"must be one of {', '.join(GNSS_ERROR_MODELS)}, not {val!r}")
        if key == "aiding.nhc_specific_force" and val not in NHC_SPECIFIC_FORCES:
            raise ConfigError(path, key, f"must be one of {', '.join(NHC_SPECIFIC_FORCES)}, not {val!r}")
        if key == "aiding.sources":
            from .aiding import parse_list

            try:
                parse_list(val)
            except UsageError as e:
                raise ConfigError(path, key, str(e).replace(" in --aiding", "")) from None
        if key in OGG_CHOICES and val not in OGG_CHOICES[key]:
            raise ConfigError(path, key, f"must be one of {', '.join(OGG_CHOICES[key])}, not {val!r}")
        return val
    if kind == "ref":
        if val == "log":
            return val
        if isinstance(val, list) and len(val) == 3:
            v = [num(x) for x in val]
            if not any(x != 0 for x in v) or not all(math.isfinite(x) for x in v):
                raise ConfigError(path, key, "must be a finite, non-zero field vector")
            return v
        raise ConfigError(path, key, f'must be 3 numbers (NED field, tesla) or "log", not {val!r}')
    if kind == "num":
        v = num(val)
        if key in ("ogg.k1", "ogg.gamma1", "ogg.gamma2") and not (v > 0 and math.isfinite(v)):
            raise ConfigError(path, key, f"must be a positive number, not {v}")
        if key == "ogg.saturation" and not (v >= 0 and math.isfinite(v)):
            raise ConfigError(path, key, f"must be >= 0 (0 = off), not {v}")
        if key == "gps.gate_probability" and not 0.0 <= v < 1.0:
            raise ConfigError(path, key, f"must be in [0, 1), not {v}")
        if key == "gps.gate_reset_after" and not (v >= 0 and v == int(v)):
            raise ConfigError(path, key, f"must be a whole number >= 0 (0 = never), not {v}")
        if key in ("gps.velocity_delay", "gps.time_offset") and not (math.isfinite(v) and abs(v) <= 1.0):
            raise ConfigError(path, key, f"must be within [-1, 1] s, not {v}")
        if key == "gps.reanchor_timeout" and not (v >= 0 and math.isfinite(v)):
            raise ConfigError(path, key, f"must be >= 0 s (0 = never), not {v}")
        if key == "filter.covariance_step" and not (v >= 0 and math.isfinite(v)):
            raise ConfigError(path, key, f"must be >= 0 (0 = every IMU sample), not {v}")
        if key == "aiding.gate_probability" and not 0.0 <= v < 1.0:
            raise ConfigError(path, key, f"must be in [0, 1), not {v}")
        if key in ("aiding.nhc_rate", "aiding.zupt_rate", "aiding.still_window", "aiding.nhc_sigma_lateral",
                   "aiding.nhc_sigma_vertical", "aiding.zupt_sigma", "aiding.zaru_sigma", "aiding.odometer_sigma",
                   "aiding.still_accel_std", "aiding.still_gyro") and not (v > 0 and math.isfinite(v)):
            raise ConfigError(path, key, f"must be a positive number, not {v}")
        if key in ("aiding.nhc_min_speed", "aiding.still_gnss_speed", "aiding.still_odometer_speed", "aiding.odometer_scale_sigma",
                   "aiding.odometer_scale_rw") and not (v >= 0 and math.isfinite(v)):
            raise ConfigError(path, key, f"must be >= 0, not {v}")
        if key == "filter.states" and v not in STATES:
            raise ConfigError(path, key, f"must be one of {', '.join(map(str, STATES))} (IMU error states), not {val!r}")
        if key == "filter.max_imu_gap" and not (v >= 0 and math.isfinite(v)):
            raise ConfigError(path, key, f"must be >= 0 s (0 = never restart), not {v}")
        if key == "init.align_duration" and not v > 0:
            raise ConfigError(path, key, f"must be positive, not {v}")
        if key == "init.latitude" and not -90.0 <= v <= 90.0:
            raise ConfigError(path, key, f"must be within [-90, 90] deg, not {v}")
        if key == "init.longitude" and not -360.0 <= v <= 360.0:
            raise ConfigError(path, key, f"must be within [-360, 360] deg, not {v}")
        if key in ("init.height", "init.time") and not math.isfinite(v):
            raise ConfigError(path, key, f"must be finite, not {v}")
        return v
    # vec
    if isinstance(val, list):
        if len(val) != 3:
            raise ConfigError(path, key, f"must be a number or a list of 3 numbers, not {len(val)} values")
        v = [num(x) for x in val]
    else:
        v = num(val)
    vals = v if isinstance(v, list) else [v]
    signed = key.endswith(("_init", "lever_arm", "attitude_error", "init.velocity", "init.attitude", "mounting"))
    if not signed and any(x < 0 for x in vals):
        raise ConfigError(path, key, f"must not be negative ({val!r})")
    if key.endswith("_tau") and any(x <= 0 for x in vals):
        raise ConfigError(path, key, f"must be positive (use inf for a random walk), not {val!r}")
    return v


def load_toml(path) -> dict:
    import tomllib

    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(path, None, "configuration file not found") from None
    except OSError as e:
        raise ConfigError(path, None, f"cannot read: {e.strerror}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(path, None, f"invalid TOML: {e}") from None


def resolve(preset: str | None, user: dict | None = None, user_path=None, physical: dict | None = None):
    """Merge: base <- preset <- user file. Returns (doc, preset_name). `physical` is the table derived
    from the log's sensor model (None when the log has none), or a function of the IMU error states
    ([filter] states of the user's table, else 15) that returns it, called with bias_model= too when
    the user's [filter] bias_model is not the default "single"."""
    user = validate(user or {}, user_path)
    if callable(physical):      # the physical table depends on the IMU error states the user chose
        flt = user.get("filter", {})
        states = int(flt.get("states", _BASE["filter"]["states"]))
        bias_model = flt.get("bias_model", _BASE["filter"]["bias_model"])
        # (a callable that knows one bias model only is asked only for the default one)
        if bias_model == "single":
            physical = physical(states)
        else:
            import inspect

            params = inspect.signature(physical).parameters
            if "bias_model" not in params and not any(p.kind == p.VAR_KEYWORD for p in params.values()):
                raise UsageError(f'[filter] bias_model = "{bias_model}": this command\'s physical tuning knows the '
                                 'single-state bias model only; give the [imu] keys in --config with --preset default')
            physical = physical(states, bias_model=bias_model)
    name = preset or (physical is not None and "physical") or "default"
    if name not in PRESETS:
        raise UsageError(f"unknown tuning preset '{name}' (choose from: {', '.join(PRESETS)})")
    doc = _merge(_BASE, {})
    if name == "thesis":
        doc = _merge(doc, THESIS)
    elif name == "physical":
        if physical is None:
            raise UsageError("preset 'physical' needs the sensor model that logs made by 'insgps generate' "
                             "carry; this log has none: give --config FILE or --preset default")
        doc = _merge(doc, physical)
    return _merge(doc, user), name


def to_toml(doc: dict, header: str = "") -> str:
    """Serialise a resolved configuration (numbers, lists, booleans, strings) as TOML with units."""
    lines = [f"# {line}" for line in header.splitlines()] if header else []
    lines.append("# each value in its key's unit (the comment; then the value in SI base units); a value may also be "
                 "written with a unit, e.g. \"15 mGal\" (formats/config.md)")
    for sec, tab in doc.items():
        lines.append(f"\n[{sec}]")
        for key, val in tab.items():
            unit = SCHEMA.get(sec, {}).get(key, ("", "", ""))
            lines.append(f"{key} = {_toml_value(val)}" + (f"    # {unit[1]}{_si_note(val, unit[1])}: {unit[2]}"
                                                          if unit[2] else ""))
    return "\n".join(lines).lstrip("\n") + "\n"


def _si_note(val, unit) -> str:
    """' = 5.818e-05 rad s^-1/2' (the value in SI base units) when ``unit`` is not SI itself."""
    from .units import to_si

    if not unit or isinstance(val, (str, bool)):
        return ""
    factor, si = to_si(1.0, unit)
    if factor == 1.0:
        return ""
    vals = val if isinstance(val, (list, tuple, np.ndarray)) else [val]
    txt = ", ".join(f"{float(x) * factor:.6g}" for x in vals)
    return f" = {'[' + txt + ']' if len(vals) > 1 else txt} {si}"


def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    x = float(v)
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return repr(x)


@dataclass(frozen=True)
class OggConfig:
    """The [ogg] section in SI (SPEC §6)."""

    earth_model: str = "paper"
    normalization: str = "unit"
    k1: float = 1.0
    gamma1: float = 10.0
    gamma2: float = 10.0
    initial_attitude_error: np.ndarray = field(default_factory=lambda: np.zeros(3))  # rad (thesis: 30, -20, 120 deg)
    initial_velocity: str = "gps"
    saturation: float = 0.0            # m/s^2, 0 = off
    velocity_interpolation: str = "linear"
    mag_reference: object = field(default_factory=lambda: np.array(THESIS_MAG_REFERENCE_T))  # (3,) T or "log"


def ogg_to_si(tab: dict | None) -> OggConfig:
    t = {**_BASE["ogg"], **(tab or {})}
    ref = t["mag_reference"]
    return OggConfig(earth_model=t["earth_model"], normalization=t["normalization"], k1=float(t["k1"]),
                     gamma1=float(t["gamma1"]), gamma2=float(t["gamma2"]),
                     initial_attitude_error=_v3(t["initial_attitude_error"]) * DEG,
                     initial_velocity=t["initial_velocity"], saturation=float(t["saturation"]),
                     velocity_interpolation=t["velocity_interpolation"],
                     mag_reference=ref if isinstance(ref, str) else np.asarray(ref, dtype=float))


@dataclass(frozen=True)
class AidingConfig:
    """The [aiding] section in SI (insgps_cli.aiding)."""

    sources: tuple = ()
    c_bv: np.ndarray = field(default_factory=lambda: np.eye(3))   # C_b^v from mounting
    mounting: np.ndarray = field(default_factory=lambda: np.zeros(3))  # rad roll, pitch, yaw
    gate_probability: float = 0.9999
    nhc_rate: float = 10.0                 # Hz
    nhc_sigma: np.ndarray = field(default_factory=lambda: np.array([0.1, 0.1]))   # m/s lateral, vertical
    nhc_lever_arm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    nhc_min_speed: float = 0.5             # m/s
    nhc_specific_force: str = "constrained"  # F's accelerometer-state columns with the NHC (NHC_SPECIFIC_FORCES)
    zupt_rate: float = 10.0
    zupt_sigma: float = 0.02               # m/s
    zaru_sigma: float = 0.05 * DEG         # rad/s
    still_window: float = 1.0
    still_accel_std: float = 0.15          # m/s^2
    still_gyro: float = 0.5 * DEG          # rad/s
    still_gnss_speed: float = 0.2          # m/s
    still_odometer_speed: float = 0.05     # m/s
    odometer_sigma: float = 0.05           # m/s
    odometer_lever_arm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    odometer_scale_init: float = 0.0       # fraction
    odometer_scale_sigma: float = 0.01     # fraction
    odometer_scale_rw: float = 0.0         # fraction / sqrt(s)


def aiding_to_si(tab: dict | None, sources=None) -> AidingConfig:
    """[aiding] -> AidingConfig; ``sources`` (from --aiding) replaces the table's sources."""
    from .aiding import parse_list
    from .rotation import euler_to_dcm

    t = {**_BASE["aiding"], **(tab or {})}
    m = _v3(t["mounting"]) * DEG
    return AidingConfig(
        sources=parse_list(t["sources"] if sources is None else sources), c_bv=euler_to_dcm(*m), mounting=m,
        gate_probability=float(t["gate_probability"]), nhc_rate=float(t["nhc_rate"]),
        nhc_sigma=np.array([float(t["nhc_sigma_lateral"]), float(t["nhc_sigma_vertical"])]),
        nhc_lever_arm=_v3(t["nhc_lever_arm"]), nhc_min_speed=float(t["nhc_min_speed"]),
        nhc_specific_force=str(t["nhc_specific_force"]),
        zupt_rate=float(t["zupt_rate"]), zupt_sigma=float(t["zupt_sigma"]), zaru_sigma=float(t["zaru_sigma"]) * DEG,
        still_window=float(t["still_window"]), still_accel_std=float(t["still_accel_std"]),
        still_gyro=float(t["still_gyro"]) * DEG, still_gnss_speed=float(t["still_gnss_speed"]),
        still_odometer_speed=float(t["still_odometer_speed"]),
        odometer_sigma=float(t["odometer_sigma"]), odometer_lever_arm=_v3(t["odometer_lever_arm"]),
        odometer_scale_init=float(t["odometer_scale_init"]) / 100.0,
        odometer_scale_sigma=float(t["odometer_scale_sigma"]) / 100.0,
        odometer_scale_rw=float(t["odometer_scale_rw"]) / 100.0 / 60.0)


@dataclass(frozen=True)
class FilterConfig:
    """The configuration in SI, per axis."""

    q_accel: np.ndarray        # (3,) m^2/s^3
    q_gyro: np.ndarray         # (3,) rad^2/s
    tau_accel: np.ndarray      # (3,) s (inf allowed)
    tau_gyro: np.ndarray
    q_bias_accel: np.ndarray   # (3,) (m/s^2)^2/s
    q_bias_gyro: np.ndarray    # (3,) (rad/s)^2/s
    bias_accel0: np.ndarray    # (3,) m/s^2
    bias_gyro0: np.ndarray     # (3,) rad/s
    sigma0: np.ndarray         # (15,) initial error-state sigma
    attitude_error0: np.ndarray  # (3,) rad roll, pitch, yaw
    align_duration: float
    gps_sigma_pos: np.ndarray  # (3,) m
    gps_sigma_vel: np.ndarray  # (3,) m/s
    use_receiver_cov: bool
    lever_arm: np.ndarray      # (3,) m
    gate_probability: float
    use_velocity: bool
    q_discretization: str
    mechanization: str = "B"
    covariance_step: float = 0.0   # s, 0 = propagate P at every IMU sample
    max_imu_gap: float = 1.0       # s, longer IMU gaps: the estimators restart (0 = never)
    init_heading: float = float("nan")      # rad, nan = not given
    init_heading_sigma: float = 0.08726646259971647  # rad
    declination: float = 0.0                # rad
    init_position: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))   # lat, lon [rad], h [m]
    init_velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))          # m/s NED
    init_attitude: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))   # roll, pitch, yaw [rad]
    init_time: float = float("nan")         # s on the log's clock, nan = the first IMU sample
    gate_reset_after: int = 2
    reanchor_timeout: float = 5.0           # s, 0 = never
    min_sigma_pos: np.ndarray = field(default_factory=lambda: np.zeros(3))
    min_sigma_vel: np.ndarray = field(default_factory=lambda: np.zeros(3))
    velocity_delay: float = 0.0             # s: the GNSS velocity rows lag their stamps (gnss_model.py)
    gps_time_offset: float = 0.0            # s: the fixes are valid this long after their stamps (gnss_model.py)
    ogg: OggConfig = field(default_factory=OggConfig)
    aiding: AidingConfig = field(default_factory=AidingConfig)
    attitude_reset: str = "rotate"  # closed-loop reset's effect on P: rotate | jacobian | none
    states: int = 15               # IMU error states (15, 21, 27; estimators/error_model.py)
    # the states beyond 15, in error_model's order (gyro scale factors, accelerometer scale factors, the
    # misalignment entries MISALIGN_ENTRIES): initial sigma [-] and random-walk PSD [1/s]
    sigma_imu0: np.ndarray = field(default_factory=lambda: np.zeros(12))
    q_imu: np.ndarray = field(default_factory=lambda: np.zeros(12))
    # [filter] bias_model = "markov" (error_model.fill_bias_markov): the turn-on parts' sigma (P0 of the
    # six extra states and their covariance with the totals) and the random-walk PSDs driving them,
    # accelerometer then gyro [m/s^2, rad/s; m^2/s^5, rad^2/s^3]
    bias_model: str = "single"
    curvature_consider: bool = False   # reported covariance: + the second-order consider term (curvature.py)
    sigma_turn_on: np.ndarray = field(default_factory=lambda: np.zeros(6))
    q_bias_rw: np.ndarray = field(default_factory=lambda: np.zeros(6))
    # [gps] error_model = "markov": the receiver's Gauss-Markov position error (N, E, D) [m, s]
    gnss_error_model: str = "white"
    gnss_markov_sigma: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gnss_markov_tau: np.ndarray = field(default_factory=lambda: np.full(3, np.inf))


def _v3(x):
    return np.broadcast_to(np.asarray(x, dtype=float), (3,)).copy()


def to_si(doc: dict) -> FilterConfig:
    imu, ini, gps, flt = doc["imu"], doc["init"], doc["gps"], doc["filter"]
    q_gyro = _v3(imu["gyro_psd"]) if "gyro_psd" in imu else (_v3(imu["arw"]) * DEG / 60.0) ** 2
    q_accel = _v3(imu["accel_psd"]) if "accel_psd" in imu else (_v3(imu["vrw"]) / 60.0) ** 2
    tau_g, tau_a = _v3(imu["gyro_bias_tau"]), _v3(imu["accel_bias_tau"])
    bi_g = _v3(imu["gyro_bias_instability"]) * DEG_H
    bi_a = _v3(imu["accel_bias_instability"]) * MG
    if "gyro_bias_psd" in imu:
        q_bg = _v3(imu["gyro_bias_psd"])
    else:
        q_bg = np.where(np.isinf(tau_g), 0.0, 2 * bi_g ** 2 / tau_g) + (_v3(imu["gyro_bias_rw"]) * DEG_H / 60.0) ** 2
    if "accel_bias_psd" in imu:
        q_ba = _v3(imu["accel_bias_psd"])
    else:
        q_ba = np.where(np.isinf(tau_a), 0.0, 2 * bi_a ** 2 / tau_a) + (_v3(imu["accel_bias_rw"]) / 3600.0 / 60.0) ** 2
    bias_model = str(flt.get("bias_model", "single"))
    q_rw = np.concatenate([(_v3(imu["accel_bias_rw"]) / 3600.0 / 60.0) ** 2, (_v3(imu["gyro_bias_rw"]) * DEG_H / 60.0) ** 2])
    if bias_model == "markov":
        _check_markov(imu, tau_a, tau_g, bi_a, bi_g)
    sig_ba = np.hypot(_v3(imu["accel_turn_on_bias"]) * MG, bi_a)
    sig_bg = np.hypot(_v3(imu["gyro_turn_on_bias"]) * DEG_H, bi_g)
    sigma0 = np.concatenate([_v3(ini["sigma_pos"]), _v3(ini["sigma_vel"]), _v3(ini["sigma_att"]) * DEG, sig_ba, sig_bg])
    if np.any(sigma0 <= 0):
        i = int(np.argmin(sigma0))
        raise ConfigError(None, ["init.sigma_pos", "init.sigma_vel", "init.sigma_att", "imu.accel_turn_on_bias",
                                 "imu.gyro_turn_on_bias"][i // 3],
                          "initial sigmas must be positive (P0 must be positive definite)")
    states = int(flt.get("states", 15))
    sigma_imu0, q_imu = _imu_error_states(imu, states)
    gnss_model, gm_sigma, gm_tau = _gnss_markov(gps)
    keys = [k for k in ("latitude", "longitude", "height") if k in ini]
    if keys and len(keys) < 3:
        missing = [k for k in ("latitude", "longitude", "height") if k not in ini]
        raise ConfigError(None, f"init.{missing[0]}", "the explicit initial position needs latitude, longitude and "
                          f"height together ({', '.join('init.' + k for k in keys)} given)")
    if keys and "attitude" not in ini:
        raise ConfigError(None, "init.attitude", "the explicit initial state needs the attitude (roll, pitch, yaw) "
                          "as well as the position")
    pos0 = (np.array([float(ini["latitude"]) * DEG, float(ini["longitude"]) * DEG, float(ini["height"])]) if keys
            else np.full(3, np.nan))
    return FilterConfig(
        init_position=pos0, init_velocity=_v3(ini.get("velocity", 0.0)),
        init_attitude=_v3(ini["attitude"]) * DEG if "attitude" in ini else np.full(3, np.nan),
        init_time=float(ini.get("time", float("nan"))),
        q_accel=q_accel, q_gyro=q_gyro, tau_accel=tau_a, tau_gyro=tau_g, q_bias_accel=q_ba, q_bias_gyro=q_bg,
        bias_accel0=_v3(imu["accel_bias_init"]) * MG, bias_gyro0=_v3(imu["gyro_bias_init"]) * DEG_H,
        sigma0=sigma0, attitude_error0=_v3(ini["attitude_error"]) * DEG, align_duration=float(ini["align_duration"]),
        gps_sigma_pos=_v3(gps["sigma_pos"]), gps_sigma_vel=_v3(gps["sigma_vel"]),
        use_receiver_cov=bool(gps["use_receiver_covariance"]), lever_arm=_v3(gps["lever_arm"]),
        gate_probability=float(gps["gate_probability"]), use_velocity=bool(gps["use_velocity"]),
        init_heading=float(ini.get("heading", float("nan"))) * DEG,
        init_heading_sigma=float(ini.get("heading_sigma", 5.0)) * DEG, declination=float(ini.get("declination", 0.0)) * DEG,
        gate_reset_after=int(gps.get("gate_reset_after", 2)),
        reanchor_timeout=float(gps.get("reanchor_timeout", 5.0)), min_sigma_pos=_v3(gps.get("min_sigma_pos", 0.0)),
        min_sigma_vel=_v3(gps.get("min_sigma_vel", 0.0)), velocity_delay=float(gps.get("velocity_delay", 0.0)),
        gps_time_offset=float(gps.get("time_offset", 0.0)),
        q_discretization=flt["q_discretization"], mechanization=flt.get("mechanization", "B"),
        covariance_step=float(flt.get("covariance_step", 0.0)),
        max_imu_gap=float(flt.get("max_imu_gap", 1.0)),
        ogg=ogg_to_si(doc.get("ogg")), aiding=aiding_to_si(doc.get("aiding")),
        states=states, sigma_imu0=sigma_imu0, q_imu=q_imu, attitude_reset=str(flt.get("attitude_reset", "rotate")),
        bias_model=bias_model, q_bias_rw=q_rw, curvature_consider=bool(flt.get("curvature_consider", False)),
        gnss_error_model=gnss_model, gnss_markov_sigma=gm_sigma, gnss_markov_tau=gm_tau,
        sigma_turn_on=np.concatenate([_v3(imu["accel_turn_on_bias"]) * MG, _v3(imu["gyro_turn_on_bias"]) * DEG_H]))


def _gnss_markov(gps: dict):
    """([gps] error_model, markov_sigma (3,) m, markov_tau (3,) s) in SI; with "markov" both must be given,
    sigma positive and tau finite (an infinite tau is a random constant, not a stationary error: P0 and
    the process would disagree)."""
    model = str(gps.get("error_model", "white"))
    sig = _v3(gps.get("markov_sigma", 0.0))
    tau = _v3(gps.get("markov_tau", float("inf")))
    if model != "markov":
        return model, sig, tau
    for key in ("markov_sigma", "markov_tau"):
        if key not in gps:
            raise ConfigError(None, f"gps.{key}", 'must be given with [gps] error_model = "markov"')
    if not np.all(sig > 0):
        raise ConfigError(None, "gps.markov_sigma", 'must be positive on every axis with [gps] error_model = "markov" '
                          '(the Gauss-Markov states\' P0; 0: error_model = "white")')
    if not np.all(np.isfinite(tau)):
        raise ConfigError(None, "gps.markov_tau", 'must be finite with [gps] error_model = "markov"')
    return model, sig, tau


def _check_markov(imu, tau_a, tau_g, bi_a, bi_g):
    """[filter] bias_model = "markov" needs the instability's Gauss-Markov model on every axis (a finite
    tau, a positive sigma; else the two states per axis are one, P0 singular) and the totals' PSDs from
    it (an SI override of the single state's PSD has no split into instability and random walk)."""
    for key in ("accel_bias_psd", "gyro_bias_psd"):
        if key in imu:
            raise ConfigError(None, f"imu.{key}", ("sets the single bias state's driving PSD; with [filter] bias_model = "
                              '"markov" give *_bias_instability, *_bias_tau and *_bias_rw instead'))
    for kind, tau, bi in (("accel", tau_a, bi_a), ("gyro", tau_g, bi_g)):
        if not np.all(np.isfinite(tau)):
            raise ConfigError(None, f"imu.{kind}_bias_tau", 'must be finite with [filter] bias_model = "markov" (the '
                              "instability's Gauss-Markov correlation time; inf is a random constant: bias_model = "
                              '"single")')
        if not np.all(bi > 0):
            raise ConfigError(None, f"imu.{kind}_bias_instability", ('must be positive with [filter] bias_model = '
                              '"markov" (the Gauss-Markov state\'s sigma; 0: bias_model = "single")'))


def _imu_error_states(imu: dict, states: int):
    """(sigma0 (12,), q (12,)) of the IMU error states beyond 15 in SI (ppm -> 1, mrad -> rad; random
    walks x/sqrt(h) -> PSD (x/60)^2 per s). The sigmas of the states in use must be positive."""
    from .estimators.error_model import MISALIGN_ENTRIES

    sg = _v3(imu.get("gyro_scale_factor", 1000.0)) * 1e-6
    sa = _v3(imu.get("accel_scale_factor", 1000.0)) * 1e-6
    mis = (_v3(imu.get("gyro_misalignment", 1.0)) * 1e-3, _v3(imu.get("accel_misalignment", 1.0)) * 1e-3)
    rw = lambda k, f: (_v3(imu.get(k, 0.0)) * f / 60.0) ** 2  # noqa: E731
    mis_q = (rw("gyro_misalignment_rw", 1e-3), rw("accel_misalignment_rw", 1e-3))
    q = np.concatenate([rw("gyro_scale_factor_rw", 1e-6), rw("accel_scale_factor_rw", 1e-6),
                        [mis_q[sen][row] for sen, row, _ in MISALIGN_ENTRIES]])
    sigma = np.concatenate([sg, sa, [mis[sen][row] for sen, row, _ in MISALIGN_ENTRIES]])
    for key, sl, need in (("imu.gyro_scale_factor", slice(0, 3), 21), ("imu.accel_scale_factor", slice(3, 6), 21),
                          ("imu.gyro_misalignment / imu.accel_misalignment", slice(6, 12), 27)):
        if states >= need and np.any(sigma[sl] <= 0):
            raise ConfigError(None, key, f"must be positive with [filter] states = {states} (P0 of its states must "
                              "be positive definite)")
    return sigma, q
