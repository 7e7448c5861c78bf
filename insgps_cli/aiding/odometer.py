"""Wheel odometer: the measured speed along the vehicle's forward axis, at the odometer's point
(``[aiding] odometer_lever_arm`` from the IMU, body axes), with a scale-factor error:
y = (1 + s) u_x + noise, u = C_b^v (C_n^b v^n + omega_nb^b x l) (:func:`.base.body_velocity_at`).

z = (1 + s_hat) u_hat_x - y; H = (1 + s_hat) J[0] for the navigation states, and -u_hat_x for the
scale factor when the error state carries it (``scale_index``; s = s_hat + ds). When it does not
(the 15-state kernel), the scale factor is estimated apart by :func:`scale_history`: a scalar
Kalman filter of the odometer speed against the GNSS speed (independent of the EKF, so the EKF's
own odometer-aided speed cannot confirm a wrong scale), causal (at time t only the fixes up to t;
none during an outage), and its uncertainty enters R as k (u_x sigma_s)^2 for the k-th update that
uses the same estimate (the error is one constant for all of them: as white noise of a fixed
variance, N updates would shrink it N-fold). Measured by Monte Carlo (car, consumer IMU, 10 runs,
60 s outages, nhc + odometer): NEES 14.99 for 15 dof (89.6 % of epochs in the band), where a
plain (u_x sigma_s)^2 gave 18.1 with the position block above its band (5.13 for 3).
"""

from __future__ import annotations

import math

import numpy as np

from .base import NavPoint, body_velocity_at

NAME = "odometer"
COMPONENTS = ("speed",)     # m/s


def measurement(nav: NavPoint, speed: float, c_bv: np.ndarray, lever: np.ndarray, sigma: float,
                scale: float = 0.0, scale_var: float = 0.0, scale_index: int | None = None):
    """(z (1,), H (1, n), R (1, 1)) for one odometer speed [m/s]; ``scale`` = s_hat."""
    u, J = body_velocity_at(nav, c_bv, lever)
    z = np.array([(1.0 + scale) * u[0] - float(speed)])
    H = (1.0 + scale) * J[0:1].copy()
    r = float(sigma) ** 2
    if scale_index is not None:
        H[0, scale_index] = -u[0]
    else:
        r += u[0] * u[0] * scale_var
    return z, H, np.array([[r]]), float(u[0])


class ScaleFactor:
    """Scalar Kalman filter of the odometer scale factor s (y = (1 + s) u): a random walk of PSD
    ``q`` [1/s], updated with y against the EKF's forward speed u_hat (variance var_u) while GNSS
    aids the EKF: y - (1 + s_hat) u_hat = u_hat ds + n, R = sigma^2 + (1 + s_hat)^2 var_u."""

    def __init__(self, s0: float, sigma0: float, q: float):
        self.s, self.var, self.q, self.t = float(s0), float(sigma0) ** 2, float(q), None

    def predict(self, t: float):
        if self.t is not None and t > self.t:
            self.var += self.q * (t - self.t)
        self.t = t

    def update(self, y: float, u_hat: float, var_u: float, sigma: float, min_speed: float = 1.0) -> bool:
        if not abs(u_hat) > min_speed:
            return False
        r = sigma * sigma + (1.0 + self.s) ** 2 * var_u
        s_inn = u_hat * u_hat * self.var + r
        nu = y - (1.0 + self.s) * u_hat
        if nu * nu / s_inn > 16.0:     # a 4-sigma outlier (a wheel slip, a GNSS glitch): not learned from
            return False
        k = self.var * u_hat / s_inn
        self.s += k * nu
        self.var = (1.0 - k * u_hat) ** 2 * self.var + k * k * r
        return True

    @property
    def sigma(self) -> float:
        return math.sqrt(max(self.var, 0.0))


def scale_history(odo_t, odo_speed, gps_t, gps_vel, gps_speed_var, s0: float, sigma0: float, q: float,
                  sigma: float, min_speed: float = 1.0, max_gap: float = 0.3):
    """The scale factor's causal estimate at the GNSS velocity epochs: (t (M,), s (M,), sigma (M,)),
    starting from (s0, sigma0) before the first. The odometer speed is interpolated linearly to each
    GNSS epoch (neighbours at most ``max_gap`` s apart) and compared with the GNSS speed |v|
    (variance ``gps_speed_var``), which is the forward speed of a car without sideslip; fixes below
    ``min_speed`` carry no scale information and are skipped."""
    sf = ScaleFactor(s0, sigma0, q)
    out_t, out_s, out_sig = [], [], []
    odo_t = np.asarray(odo_t, dtype=float)
    if len(odo_t) < 2 or gps_vel is None:
        return np.array(out_t), np.array(out_s), np.array(out_sig)
    i = np.clip(np.searchsorted(odo_t, gps_t), 1, len(odo_t) - 1)
    t0, t1 = odo_t[i - 1], odo_t[i]
    ok = (t1 - t0 <= max_gap) & (gps_t >= t0) & (gps_t <= t1) & np.all(np.isfinite(gps_vel), axis=1)
    w = np.where(t1 > t0, (gps_t - t0) / np.where(t1 > t0, t1 - t0, 1.0), 0.0)
    y_all = (1 - w) * odo_speed[i - 1] + w * odo_speed[i]
    speed = np.linalg.norm(np.where(np.isfinite(gps_vel), gps_vel, 0.0), axis=1)
    for k in np.flatnonzero(ok):
        sf.predict(float(gps_t[k]))
        if sf.update(float(y_all[k]), float(speed[k]), float(gps_speed_var[k]), sigma, min_speed):
            out_t.append(float(gps_t[k]))
            out_s.append(sf.s)
            out_sig.append(sf.sigma)
    return np.array(out_t), np.array(out_s), np.array(out_sig)
