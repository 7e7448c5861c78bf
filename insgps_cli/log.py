"""The canonical in-memory log every reader produces and every estimator consumes.

Conventions (fixed, whatever the source file used):
* time: float64 seconds relative to ``Log.t0_ns`` (absolute epoch in integer nanoseconds,
  ``Log.time_base`` says which scale: "unix", "gps" or "relative");
* navigation frame NED, body frame FRD, positions geodetic (lat, lon in rad, h in m, WGS-84);
* SI units (rad/s, m/s^2, m/s, tesla, m^2 covariances).
The reader that meets another convention converts at load and appends a line to
``Log.meta["conversions"]`` so that ``inspect`` can tell the user what was done.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

IMU_SAMPLING = ("instantaneous", "average")


@dataclass(frozen=True)
class Imu:
    """IMU samples. ``gyro``/``accel`` are rates; with ``sampling == "average"`` each row is the mean
    rate over the interval (t[k-1], t[k]] (an integrate-and-dump IMU; increment = rate * dt), with
    ``"instantaneous"`` the rate at t[k]. ``dtheta``/``dv`` are the interval increments when the
    source has them (else None)."""

    t: np.ndarray            # (N,) s
    gyro: np.ndarray         # (N, 3) rad/s, FRD
    accel: np.ndarray        # (N, 3) m/s^2 specific force, FRD
    sampling: str = "average"
    dtheta: np.ndarray | None = None   # (N, 3) rad
    dv: np.ndarray | None = None       # (N, 3) m/s

    def __post_init__(self):
        if self.sampling not in IMU_SAMPLING:
            raise ValueError(f"IMU sampling must be one of {IMU_SAMPLING}, not {self.sampling!r}")

    def __len__(self):
        return len(self.t)

    @property
    def dt_nominal(self) -> float:
        return float(np.median(np.diff(self.t))) if len(self.t) > 1 else float("nan")

    def increments(self):
        """(dtheta, dv) per interval (t[k-1], t[k]]; row 0 uses the nominal step."""
        if self.dtheta is not None and self.dv is not None:
            return self.dtheta, self.dv
        dt = np.diff(self.t, prepend=self.t[0] - self.dt_nominal)[:, None]
        if self.sampling == "average":
            return self.gyro * dt, self.accel * dt
        # instantaneous rates: trapezoidal rule between consecutive samples
        g = np.vstack([self.gyro[:1], self.gyro])
        a = np.vstack([self.accel[:1], self.accel])
        return 0.5 * (g[1:] + g[:-1]) * dt, 0.5 * (a[1:] + a[:-1]) * dt


@dataclass(frozen=True)
class Gps:
    """GNSS antenna fixes (position, optionally velocity) with covariances in NED."""

    t: np.ndarray                      # (M,) s
    lat: np.ndarray                    # (M,) rad
    lon: np.ndarray                    # (M,) rad
    h: np.ndarray                      # (M,) m, ellipsoidal
    pos_cov: np.ndarray | None = None  # (M, 3, 3) m^2 NED, None = unknown (config sigma used)
    vel: np.ndarray | None = None      # (M, 3) m/s NED, rows may be NaN where absent
    vel_cov: np.ndarray | None = None  # (M, 3, 3) (m/s)^2 NED

    def __len__(self):
        return len(self.t)


@dataclass(frozen=True)
class Mag:
    t: np.ndarray          # (K,) s
    field: np.ndarray      # (K, 3) tesla, FRD


@dataclass(frozen=True)
class Odometer:
    """Wheel odometry: the vehicle's speed along its forward axis (body/vehicle x) [m/s], as the
    odometer measures it (its scale-factor error included). A ROS twist in the body frame gives
    ``speed`` = twist.linear.x."""

    t: np.ndarray          # (K,) s
    speed: np.ndarray      # (K,) m/s, forward positive

    def __len__(self):
        return len(self.t)


@dataclass(frozen=True)
class Truth:
    t: np.ndarray                       # (L,) s
    lat: np.ndarray                     # rad
    lon: np.ndarray                     # rad
    h: np.ndarray                       # m
    vel: np.ndarray                     # (L, 3) m/s NED
    quat: np.ndarray                    # (L, 4) q_b^n, Hamilton, scalar first
    bias_accel: np.ndarray | None = None  # (L, 3) m/s^2, total injected accel bias
    bias_gyro: np.ndarray | None = None   # (L, 3) rad/s, total injected gyro bias
    # the generator's drawn constant sensor errors (insgps generate; None elsewhere): "scale_gyro",
    # "scale_accel" (3,) [-] and "misalign_gyro", "misalign_accel" (3, 3) [rad], the S and M of
    # sim/sensors.py; the 21/27-state filters' NEES takes its truth from them
    sensor_errors: dict | None = None

    def __len__(self):
        return len(self.t)


@dataclass(frozen=True)
class Log:
    imu: Imu
    gps: Gps | None = None
    mag: Mag | None = None
    truth: Truth | None = None
    t0_ns: int = 0
    time_base: str = "relative"
    meta: dict[str, Any] = field(default_factory=dict)
    path: str = ""           # the file or folder it was read from (set by io.read_log; not written)
    odometer: Odometer | None = None

    def with_(self, **kw) -> "Log":
        return replace(self, **kw)

    @property
    def name(self) -> str:
        """What messages call this log: the path it was read from (set by :func:`.io.read_log`),
        else its declared source (e.g. "insgps generate"), else "log"."""
        return self.path or str(self.meta.get("source") or "log")
