"""From `insgps generate`'s options to what :func:`insgps_cli.sim.generate.generate` needs.

:func:`build_generation` turns the scenario and sensor options (in the CLI's units: degrees, the
--sensors TOML in datasheet units) into a :class:`GenerationSetup`: the trajectory, the IMU error
spec, the GPS and magnetometer specs and the sampling options. ``insgps generate`` writes one log
from it; ``insgps montecarlo`` generates one log per seed from the same setup. The setup is a
frozen dataclass of plain dataclasses (picklable: it is sent to worker processes as it is).
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass

from ..errors import UsageError
from . import gnss, sensors
from .trajectory import SCENARIOS, Trajectory


@dataclass(frozen=True)
class GenerationSetup:
    traj: Trajectory
    imu_spec: sensors.ImuErrorSpec
    preset_label: str
    gps_spec: gnss.GpsSpec
    gps_preset: str
    mag_spec: gnss.MagSpec | None
    imu_rate: float = 100.0
    imu_sampling: str = "average"
    truth_rate: float | None = None
    odometer_spec: object | None = None   # generate.OdometerSpec (None: the scenario's default)
    motion_spec: object | None = None     # generate.VehicleMotionSpec (None: on the path exactly)

    def generate(self, seed: int):
        """The log of this setup for ``seed`` (same seed -> same data)."""
        from .generate import generate

        return generate(self.traj, imu_rate=self.imu_rate, imu_spec=self.imu_spec, preset_name=self.preset_label,
                        gps_spec=self.gps_spec, gps_preset=self.gps_preset, mag_spec=self.mag_spec, seed=int(seed),
                        imu_sampling=self.imu_sampling, truth_rate=self.truth_rate, odometer_spec=self.odometer_spec,
                        motion_spec=self.motion_spec)

    def stream(self, seed: int, chunk: int | None = None):
        """The same log as :meth:`generate`, as a :class:`~insgps_cli.sim.stream.GeneratedLog` of
        pieces of ``chunk`` IMU samples (memory O(chunk); ``insgps generate`` writes it so)."""
        from .stream import CHUNK, generate_stream

        return generate_stream(self.traj, imu_rate=self.imu_rate, imu_spec=self.imu_spec,
                               preset_name=self.preset_label, gps_spec=self.gps_spec, gps_preset=self.gps_preset,
                               mag_spec=self.mag_spec, seed=int(seed), imu_sampling=self.imu_sampling,
                               truth_rate=self.truth_rate, odometer_spec=self.odometer_spec,
                               motion_spec=self.motion_spec, chunk=CHUNK if chunk is None else int(chunk))


#: [odometer] and [vehicle] keys of the --sensors file: (field, unit factor to SI, lower bound, bound included)
_ODOMETER_KEYS = {"rate": ("rate", 1.0, 0.0, False), "sigma": ("sigma", 1.0, 0.0, True),
                  "scale_mean": ("scale_mean", 0.01, -math.inf, True), "scale_sigma": ("scale_sigma", 0.01, 0.0, True)}
_VEHICLE_KEYS = {"sigma_lateral": ("sigma_lateral", 1.0, 0.0, True), "sigma_vertical": ("sigma_vertical", 1.0, 0.0, True),
                 "bandwidth": ("bandwidth", 1.0, 0.0, False), "components": ("components", 1.0, 1.0, True),
                 "fade_speed": ("fade_speed", 1.0, 0.0, False),
                 "sigma_standstill": ("sigma_standstill", 1.0, 0.0, True)}


def _small_table(path, name, table, keys, cls):
    from ..errors import ConfigError

    if not isinstance(table, dict):
        raise ConfigError(path, name, "must be a table")
    kw = {}
    for k, v in table.items():
        if k not in keys:
            raise ConfigError(path, f"{name}.{k}", f"unknown key (known: {', '.join(keys)})")
        fld, factor, lo, incl = keys[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                or (v < lo if incl else v <= lo):
            raise ConfigError(path, f"{name}.{k}", f"must be a number {'>=' if incl else '>'} {lo}, not {v!r}")
        if fld == "components":
            if int(v) != v:
                raise ConfigError(path, f"{name}.{k}", f"must be a whole number, not {v!r}")
            kw[fld] = int(v)
        else:
            kw[fld] = float(v) * factor
    return cls(**kw)


def build_generation(scenario: str, profile_file=None, *, preset: str = "tactical", sensors_path=None,
                     thesis_bias_mode=None, no_scale_misalignment: bool = False, gps_preset=None, gps_sigma_pos=None,
                     gps_sigma_vel=None, lever_arm=None, outages=(), duration=None, imu_rate: float = 100.0,
                     gps_rate: float = 1.0, gps_rate_given: bool = False, mag_rate=None, mag_noise=None,
                     no_mag: bool = False, truth_rate=None, imu_sampling: str = "average", lat=None, lon=None,
                     height=None, heading=None, speed=None) -> GenerationSetup:
    """The generation setup from `insgps generate`'s option values (angles in degrees, ``mag_noise``
    in µT, None = not given). ``gps_rate_given``: --gps-rate was on the command line (it then
    overrides a rate in the --sensors file; otherwise the file's rate wins over the default)."""
    from .trajectory import scenario as make_scenario

    if scenario not in SCENARIOS:
        raise UsageError(f"unknown scenario '{scenario}' (choose from: {', '.join(SCENARIOS)})")
    if profile_file is not None and scenario != "profile":
        raise UsageError(f"unexpected argument '{profile_file}' (only 'profile' takes a file)")
    rad = lambda x: None if x is None else math.radians(x)  # noqa: E731
    traj = make_scenario(scenario, lat=rad(lat), lon=rad(lon), h=height, heading=rad(heading), speed=speed,
                         duration=duration, profile_path=profile_file)
    spec = sensors.get_preset(preset)
    preset_label = preset
    tables = {}
    if sensors_path is not None:
        from ..config import load_toml
        from ..errors import ConfigError

        tables = load_toml(sensors_path)
        for k in tables:
            if k not in ("imu", "gps", "mag", "odometer", "vehicle"):
                raise ConfigError(sensors_path, k, "unknown table (expected [imu], [gps], [mag], [odometer], [vehicle])")
        if "imu" in tables:
            spec = sensors.spec_from_mapping({"preset": preset, **tables["imu"]}, sensors_path, section="imu")
            preset_label = f"{tables['imu'].get('preset', preset)}+{os.path.basename(sensors_path)}"
    if thesis_bias_mode is not None:
        if preset != "thesis":
            raise UsageError("--thesis-bias-mode applies to --preset thesis only")
        spec = dataclasses.replace(spec, thesis_bias_mode=thesis_bias_mode)
    if no_scale_misalignment:
        spec = dataclasses.replace(spec, gyro_scale_factor=0.0, accel_scale_factor=0.0, gyro_misalignment=0.0,
                                   accel_misalignment=0.0)
    gps_name = gps_preset or ("thesis" if preset in ("thesis", "ideal") else "realistic")
    gspec = gnss.get_gps_preset(gps_name)
    if "gps" in tables:
        gspec = gnss.gps_spec_from_mapping({"preset": gps_name, **tables["gps"]}, sensors_path, section="gps")
    over = {"rate": gps_rate} if (gps_rate_given or "rate" not in tables.get("gps", {})) else {}
    if gps_sigma_pos:
        over["sigma_pos"] = gps_sigma_pos
    if gps_sigma_vel:
        over["sigma_vel"] = gps_sigma_vel
    if lever_arm:
        over["lever_arm"] = lever_arm
    if outages:
        over["outages"] = outages
    gspec = dataclasses.replace(gspec, **over)
    mspec = None
    if not no_mag:
        mag_name = "thesis" if preset in ("thesis", "ideal") else "realistic"
        mspec = gnss.get_mag_preset(mag_name)
        mover = {"rate": mag_rate or imu_rate / math.ceil(imu_rate / 100.0 - 1e-9)}
        if "mag" in tables:
            mspec = gnss.mag_spec_from_mapping({"preset": mag_name, **tables["mag"]}, sensors_path, section="mag")
            if mag_rate is None and "rate" in tables["mag"]:
                mover = {}
        if mag_noise is not None:
            mover["noise"] = (mag_noise * 1e-6,) * 3
        mspec = dataclasses.replace(mspec, **mover)
    from .generate import OdometerSpec, VehicleMotionSpec

    ospec = _small_table(sensors_path, "odometer", tables["odometer"], _ODOMETER_KEYS, OdometerSpec) \
        if "odometer" in tables else None
    vspec = _small_table(sensors_path, "vehicle", tables["vehicle"], _VEHICLE_KEYS, VehicleMotionSpec) \
        if "vehicle" in tables else None
    return GenerationSetup(traj=traj, imu_spec=spec, preset_label=preset_label, gps_spec=gspec, gps_preset=gps_name,
                           mag_spec=mspec, imu_rate=float(imu_rate), imu_sampling=imu_sampling,
                           truth_rate=truth_rate, odometer_spec=ospec, motion_spec=vspec)
