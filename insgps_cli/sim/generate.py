"""`insgps generate`'s specs (odometer, vehicle motion), setup steps and metadata, the whole-log entry point
(:func:`generate`, one piece of :mod:`.stream`'s generator) and the physical filter tuning of a generated log."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .. import __version__
from ..errors import UsageError
from ..log import Log
from . import gnss, sensors
from .trajectory import Trajectory

IMU_SAMPLINGS = ("average", "instantaneous")


@dataclasses.dataclass(frozen=True)
class OdometerSpec:
    """Simulated wheel odometer: the forward speed of the vehicle at the IMU (body x; the car
    scenario has no sideslip), measured = (1 + s) true + white noise, s drawn once per seed from
    N(scale_mean, scale_sigma^2)."""

    rate: float = 10.0            # Hz
    sigma: float = 0.05           # m/s white noise
    scale_mean: float = 0.0       # fraction
    scale_sigma: float = 0.01     # fraction (1 %)


@dataclasses.dataclass(frozen=True)
class VehicleMotionSpec:
    """The car's small motion off its path: a lateral (sideslip) and vertical (suspension) velocity
    of the vehicle at the IMU with these sigmas while it drives (faded out below ``fade_speed``: a
    parked car stands still), band-limited white up to ``bandwidth`` (white at 2 x bandwidth, the
    NHC rate), drawn per seed (:class:`insgps_cli.sim.trajectory.Wander`). Zero sigmas: the
    non-holonomic constraint holds exactly. ``sigma_standstill``: a velocity jitter on every NED
    axis while parked (engine idle; the same band-limited white, faded in below ``fade_speed``),
    the ZUPT's noise; 0: a parked car stands exactly still."""

    sigma_lateral: float = 0.0    # m/s
    sigma_vertical: float = 0.0   # m/s
    bandwidth: float = 5.0        # Hz
    components: int = 16          # sinusoids per axis
    fade_speed: float = 0.5       # m/s
    sigma_standstill: float = 0.0  # m/s per NED axis while parked (engine idle; 0: a parked car is still)

    @property
    def active(self) -> bool:
        return self.sigma_lateral > 0 or self.sigma_vertical > 0 or self.sigma_standstill > 0


def forward_speed(vel_ned, quat):
    """The true speed along body x, (C_n^b v^n)_x, of each row."""
    from ..rotation import quat_to_dcm

    cnb = np.swapaxes(quat_to_dcm(quat), -1, -2)
    return np.einsum("nij,nj->ni", cnb, vel_ned)[:, 0]


def generate(traj: Trajectory, *, imu_rate=100.0, imu_spec: sensors.ImuErrorSpec, preset_name: str,
             gps_spec: gnss.GpsSpec, gps_preset: str, mag_spec: gnss.MagSpec | None, seed: int = 0,
             imu_sampling="average", truth_rate=None, t0_ns=0, odometer_spec: OdometerSpec | None = None,
             motion_spec: VehicleMotionSpec | None = None) -> Log:
    """The log of ``traj`` in memory; an odometer stream when ``odometer_spec`` is given or the scenario
    asks for one (the car); ``motion_spec``: the vehicle's sideslip / suspension motion off the path.
    It is :mod:`insgps_cli.sim.stream`'s generator run as one piece of the whole length (the one
    implementation; ``insgps generate`` writes the same log in pieces)."""
    from .stream import generate_stream

    _dt, n = imu_grid(traj, imu_rate, imu_sampling)
    return generate_stream(traj, imu_rate=imu_rate, imu_spec=imu_spec, preset_name=preset_name, gps_spec=gps_spec,
                           gps_preset=gps_preset, mag_spec=mag_spec, seed=seed, imu_sampling=imu_sampling,
                           truth_rate=truth_rate, t0_ns=t0_ns, odometer_spec=odometer_spec, motion_spec=motion_spec,
                           chunk=n + 1).whole()


def imu_grid(traj: Trajectory, imu_rate, imu_sampling) -> tuple[float, int]:
    """(dt, n): the IMU step and the number of steps (n + 1 samples at k dt, k = 0..n); UsageError
    for a rate, sampling or duration that cannot make a log."""
    if not imu_rate > 0:
        raise UsageError(f"--imu-rate must be positive, not {imu_rate}")
    if imu_sampling not in IMU_SAMPLINGS:
        raise UsageError(f"--imu-sampling must be one of {', '.join(IMU_SAMPLINGS)}")
    dt = 1.0 / imu_rate
    n = int(math.floor(traj.duration * imu_rate + 1e-9))
    if n < 2:
        raise UsageError(f"duration {traj.duration} s gives fewer than 2 IMU samples at {imu_rate} Hz")
    return dt, n


def streams(seed: int):
    """The five random streams of a seed: IMU errors, GPS, magnetometer, odometer, vehicle motion."""
    seq = np.random.SeedSequence(seed)
    return tuple(np.random.default_rng(s) for s in seq.spawn(5))


def draw_wander(motion_spec: VehicleMotionSpec | None, rng):
    """The vehicle's drawn motion off the path (None when ``motion_spec`` asks for none)."""
    if motion_spec is None or not motion_spec.active:
        return None
    from .trajectory import Wander

    return Wander.draw(motion_spec.sigma_lateral, motion_spec.sigma_vertical, motion_spec.bandwidth,
                       motion_spec.components, motion_spec.fade_speed, rng, sigma_still=motion_spec.sigma_standstill)


def odometer_of(traj: Trajectory, odometer_spec: OdometerSpec | None) -> OdometerSpec | None:
    """The odometer to simulate: the given one, else the scenario's default (the car), else None."""
    if odometer_spec is None and traj.params.get("odometer"):
        return OdometerSpec()
    return odometer_spec


def log_meta(traj: Trajectory, *, imu_rate, imu_spec, preset_name, gps_spec, gps_preset, mag_spec, seed, imu_sampling,
             sensor_errors: dict, odometer_spec=None, odo_scale=None, motion_spec=None) -> dict:
    """Log.meta of a generated log (``odometer_spec`` / ``motion_spec`` only when the log has that
    odometer / motion; ``sensor_errors``: the drawn S and M as in Truth.sensor_errors)."""
    meta = {
        "source": "insgps generate", "generator": f"insgps {__version__}", "scenario": traj.name,
        "scenario_params": _jsonable(traj.params), "preset": preset_name, "gps_preset": gps_preset, "seed": int(seed),
        "imu_rate": float(imu_rate), "imu_sampling": imu_sampling,
        "imu_error_spec": _jsonable(dataclasses.asdict(imu_spec)),
        "gps_spec": _gps_spec_meta(gps_spec),
        "mag_spec": None if mag_spec is None else _jsonable(dataclasses.asdict(mag_spec)),
        "lever_arm": list(map(float, gps_spec.lever_arm)),
        "mag_reference_ned": None if mag_spec is None else list(map(float, mag_spec.reference_ned)),
        "start": {"lat_deg": math.degrees(traj.lat0), "lon_deg": math.degrees(traj.lon0), "h_m": traj.h0,
                  "heading_deg": math.degrees(traj.heading0), "speed_mps": traj.speed0},
        "scale_gyro": sensor_errors["scale_gyro"].tolist(), "scale_accel": sensor_errors["scale_accel"].tolist(),
        "misalign_gyro": sensor_errors["misalign_gyro"].tolist(),
        "misalign_accel": sensor_errors["misalign_accel"].tolist(),
        "conversions": [],
    }
    if odometer_spec is not None:
        meta["odometer_spec"] = _jsonable(dataclasses.asdict(odometer_spec))
        meta["odometer_scale"] = odo_scale
    if motion_spec is not None:
        meta["vehicle_motion_spec"] = _jsonable(dataclasses.asdict(motion_spec))
    return meta


def _gps_spec_meta(gps_spec) -> dict:
    """The GPS spec for the log's metadata: without the Gauss-Markov keys while it is off (the metadata
    of before, bit for bit)."""
    d = _jsonable(dataclasses.asdict(gps_spec))
    if not gps_spec.markov:
        d.pop("markov_sigma", None)
        d.pop("markov_tau", None)
    return d


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if math.isfinite(v) else str(v)
    if isinstance(x, (np.integer,)):
        return int(x)
    return x


def physical_tuning(meta: dict, imu_data=None, f_rms: float | None = None, w_rms: float | None = None,
                    states: int = 15, bias_model: str = "single") -> dict | None:
    """The 'physical' filter tuning (config tables, datasheet units) derived from a generated log's
    sensor model: the noise the filter assumes is the noise that was injected (SPEC §7.5).
    ``f_rms`` [m/s^2], ``w_rms`` [rad/s]: the RMS specific force and rate of the scale-factor terms
    (default: those of ``imu_data``, else g and 0.1 rad/s); `insgps datasheet` uses the same conversion.
    ``states`` ([filter] states): the scale factors (21, 27) and the gyro misalignment (27) that the
    filter estimates get their own P0 (the generator's sigmas; random constants) instead of being
    folded into the bias sigmas; what the filter does not estimate (the accelerometer misalignment,
    and with 15 states everything) is folded as before. ``bias_model`` ([filter] bias_model): "single"
    maps the Gauss-Markov instability onto a random walk of the one bias state per axis (below);
    "markov" keeps it (sigma and tau) for the filter's Gauss-Markov states, exact (the table then says
    bias_model = "markov"; UsageError when the log's model has no instability on some axis)."""
    spec = meta.get("imu_error_spec")
    if not isinstance(spec, dict):
        return None

    def f(key, default=0.0):
        v = spec.get(key, default)
        v = [float(x) for x in v] if isinstance(v, (list, tuple)) else float(v)
        return v

    imu = {"arw": f("gyro_arw"), "vrw": f("accel_vrw"),
           "gyro_bias_instability": f("gyro_bias_instability"), "gyro_bias_tau": f("gyro_bias_tau", 3600.0),
           "gyro_bias_rw": f("gyro_rrw"),
           "accel_bias_instability": f("accel_bias_instability"), "accel_bias_tau": f("accel_bias_tau", 3600.0),
           "accel_bias_rw": f("accel_bias_random_walk"),
           "gyro_turn_on_bias": f("gyro_turn_on_bias"), "accel_turn_on_bias": f("accel_turn_on_bias")}
    mode = spec.get("thesis_bias_mode")
    if mode in ("constant", "per_sample"):
        ba, bg = float(spec.get("thesis_accel_bound", 0.1)), float(spec.get("thesis_gyro_bound", 0.01))
        mg, degh = sensors.MG, sensors.DEG_PER_H
        imu["accel_bias_init"] = [ba / 2 / mg] * 3
        imu["gyro_bias_init"] = [bg / 2 / degh] * 3
        if mode == "constant":
            imu["accel_turn_on_bias"] = np.hypot(np.asarray(imu["accel_turn_on_bias"]), ba / math.sqrt(12) / mg).tolist()
            imu["gyro_turn_on_bias"] = np.hypot(np.asarray(imu["gyro_turn_on_bias"]), bg / math.sqrt(12) / degh).tolist()
        else:   # zero-mean part is white noise of sigma bound/sqrt(12) per sample: PSD = sigma^2 dt
            dt = 1.0 / float(meta.get("imu_rate", 100.0))
            q_a = (ba / math.sqrt(12)) ** 2 * dt + (np.asarray(imu["vrw"]) / 60.0) ** 2
            q_g = (bg / math.sqrt(12)) ** 2 * dt + (np.asarray(imu["arw"]) * math.pi / 180 / 60) ** 2
            imu["accel_psd"] = np.broadcast_to(q_a, (3,)).tolist()
            imu["gyro_psd"] = np.broadcast_to(q_g, (3,)).tolist()
    # scale factor and misalignment act, for a 15-state filter, as extra bias of about (s, m) * |x|,
    # with |x| the RMS specific force / rate of the log (g and 0.1 rad/s when no IMU data is given)
    if f_rms is None or w_rms is None:
        f0, w0 = 9.80665, 0.1
        if imu_data is not None and len(imu_data.t):
            f0 = float(np.sqrt(np.mean(np.sum(imu_data.accel ** 2, axis=1))))
            w0 = float(np.sqrt(np.mean(np.sum(imu_data.gyro ** 2, axis=1))))
        f_rms = f0 if f_rms is None else f_rms
        w_rms = w0 if w_rms is None else w_rms
    from ..estimators.error_model import MISALIGN_ENTRIES

    zero = np.zeros(3)
    s_a = zero if states >= 21 else np.asarray(f("accel_scale_factor")) * 1e-6
    s_g = zero if states >= 21 else np.asarray(f("gyro_scale_factor")) * 1e-6
    # the misalignment entries not estimated (all with states < 27): of the two off-diagonal entries
    # of each row, the fraction left out, folded into the bias as the whole row's sigma times its root
    m_g = np.asarray(f("gyro_misalignment")) * 1e-3
    m_a = np.asarray(f("accel_misalignment")) * 1e-3
    if states >= 27:
        left = np.full((2, 3), 2.0)
        for sen, row, _ in MISALIGN_ENTRIES:
            left[sen, row] -= 1.0
        m_g = m_g * np.sqrt(left[0] / 2.0)
        m_a = m_a * np.sqrt(left[1] / 2.0)
    sf_a = np.hypot(s_a, m_a) * f_rms
    sf_g = np.hypot(s_g, m_g) * w_rms
    if states >= 21:        # sigmas of the estimated states (a floor keeps P0 positive definite)
        for key, floor in (("gyro_scale_factor", 1.0), ("accel_scale_factor", 1.0)):
            imu[key] = np.maximum(np.asarray(f(key), dtype=float), floor).tolist()
    if states >= 27:
        for key in ("gyro_misalignment", "accel_misalignment"):
            imu[key] = np.maximum(np.asarray(f(key), dtype=float), 1e-3).tolist()
    imu["accel_turn_on_bias"] = np.hypot(np.asarray(imu["accel_turn_on_bias"]), sf_a / sensors.MG).tolist()
    imu["gyro_turn_on_bias"] = np.hypot(np.asarray(imu["gyro_turn_on_bias"]), sf_g / sensors.DEG_PER_H).tolist()
    # P0 needs positive bias sigmas even for ideal sensors
    for k, floor in (("gyro_turn_on_bias", 0.01), ("accel_turn_on_bias", 0.01)):
        v = np.maximum(np.asarray(imu[k], dtype=float), floor)
        imu[k] = v.tolist() if v.ndim else float(v)
    # One bias state carries both the turn-on bias (a random constant) and the Gauss-Markov
    # instability. As a first-order Markov state with the instability's tau it would let P of the
    # turn-on part decay as exp(-2t/tau) while the true bias does not (measured in Monte Carlo, 100 x
    # 600 s tactical: 80 % of the NEES epochs inside the band, the bias blocks rising late). So: tau =
    # inf (random constant + random walk) with the instability's PSD 2 BI^2 / tau as extra random walk,
    # exact for t << tau and conservative by at most 2.3x in the instability's variance at t = tau.
    # With bias_model = "markov" the filter carries the instability as a Gauss-Markov state of its own
    # beside the turn-on part (error_model.fill_bias_markov): sigma and tau as the generator's.
    if bias_model == "markov":
        for kind in ("gyro", "accel"):
            bi = np.broadcast_to(np.asarray(imu[f"{kind}_bias_instability"], dtype=float), (3,))
            tau = np.broadcast_to(np.asarray(imu[f"{kind}_bias_tau"], dtype=float), (3,))
            if not (np.all(bi > 0) and np.all(np.isfinite(tau))):
                raise UsageError(f'[filter] bias_model = "markov": this log\'s sensor model has no Gauss-Markov {kind} '
                                 f"bias instability on every axis (sigma {bi.tolist()}, tau {tau.tolist()} s); use "
                                 'bias_model = "single"')
    for kind, to_rw in (() if bias_model == "markov" else
                        (("gyro", math.sqrt(2.0) * 60.0), ("accel", math.sqrt(2.0) * 60.0 * 3600.0 * sensors.MG))):
        bi = np.asarray(imu[f"{kind}_bias_instability"], dtype=float)
        tau = np.asarray(imu[f"{kind}_bias_tau"], dtype=float)
        finite = np.isfinite(tau) & (tau > 0)
        rw_gm = np.where(finite, bi * to_rw / np.sqrt(np.where(finite, tau, 1.0)), 0.0)
        rw = np.hypot(np.asarray(imu[f"{kind}_bias_rw"], dtype=float), rw_gm)
        imu[f"{kind}_bias_rw"] = rw.tolist() if rw.ndim else float(rw)
        imu[f"{kind}_bias_instability"] = 0.0
        imu[f"{kind}_bias_tau"] = math.inf
    gps = {}
    g = meta.get("gps_spec")
    if isinstance(g, dict):
        gps = {"sigma_pos": [float(x) for x in g["sigma_pos"]], "sigma_vel": [float(x) for x in g["sigma_vel"]],
               "lever_arm": [float(x) for x in g["lever_arm"]]}
        if any(float(x) > 0 for x in g.get("markov_sigma", ())):
            # the receiver's Gauss-Markov position error: the filter's three error states of the same model
            # (a zero-sigma axis gets a negligible one: the states need P0 > 0)
            gps.update(error_model="markov", markov_sigma=[max(float(x), 1e-6) for x in g["markov_sigma"]],
                       markov_tau=[float(x) if float(x) > 0 else 1.0 for x in g["markov_tau"]])
    # A log with no white noise at all (ideal, thesis) would give a filter with Q ~ 0 that trusts its
    # linearised model blindly: with the thesis's 0.01 rad/s gyro biases the first minute's degrees of
    # attitude error then leave it overconfident (measured: NIS 456, NEES 5e5 over the circle). A
    # model-error floor of 0.5 deg/sqrt(h) and 0.1 m/s/sqrt(h) keeps it consistent (NEES 14.1, NIS 5.86);
    # otherwise tiny floors only keep P positive definite.
    no_noise = not np.any(np.asarray(imu["arw"], dtype=float) > 0) and not np.any(np.asarray(imu["vrw"], dtype=float) > 0)
    for k, floor in (("arw", 0.5 if no_noise else 1e-4), ("vrw", 0.1 if no_noise else 1e-4)):
        v = np.maximum(np.asarray(imu[k], dtype=float), floor)
        imu[k] = v.tolist() if v.ndim else float(v)
    out = {"imu": imu, "gps": gps}
    if bias_model != "single":
        out["filter"] = {"bias_model": bias_model}
    # the aiding sources' noise is what the generator put in: the odometer's white noise and scale
    # factor (a random constant: no random walk), the vehicle's lateral / vertical velocity for the NHC
    # and the parked car's idle jitter for the ZUPT (only when the log has such motion: an exact
    # constraint keeps the [aiding] default)
    aiding = {}
    o = meta.get("odometer_spec")
    if isinstance(o, dict):
        aiding.update(odometer_sigma=float(o["sigma"]), odometer_scale_init=100.0 * float(o["scale_mean"]),
                      odometer_scale_sigma=100.0 * float(o["scale_sigma"]), odometer_scale_rw=0.0)
    m = meta.get("vehicle_motion_spec")
    if isinstance(m, dict):
        for axis in ("lateral", "vertical"):
            if float(m[f"sigma_{axis}"]) > 0:
                aiding[f"nhc_sigma_{axis}"] = float(m[f"sigma_{axis}"])
        if float(m.get("sigma_standstill", 0.0)) > 0:       # the parked car's jitter: the ZUPT's noise
            aiding["zupt_sigma"] = float(m["sigma_standstill"])
    if aiding:
        out["aiding"] = aiding
    return out
