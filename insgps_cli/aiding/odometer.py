"""Wheel odometer: the measured speed along the vehicle's forward axis, at the odometer's point
(``[aiding] odometer_lever_arm`` from the IMU, body axes), with a scale-factor error:
y = (1 + s) u_x + noise, u = C_b^v (C_n^b v^n + omega_nb^b x l) (:func:`.base.body_velocity_at`).

The scale factor is an error state of the filter, appended after the IMU error states (index
``scale_index``; s = s_hat + ds, a random constant with the random walk ``[aiding]
odometer_scale_rw``, initial ``odometer_scale_init`` +- ``odometer_scale_sigma``): the EKF learns it
from the odometer against its own velocity, which the GNSS and the other aiding hold, and keeps it,
with its correlations, through the outages.

z = (1 + s_hat) u_hat_x - y; H = (1 + s_hat) J[0] for the navigation states and -u_hat_x for the
scale factor (each column tested against finite differences of y(x) in tests/test_aiding_models.py).
"""

from __future__ import annotations

import numpy as np

from .base import NavPoint, body_velocity_at

NAME = "odometer"
COMPONENTS = ("speed",)     # m/s


def measurement(nav: NavPoint, speed: float, c_bv: np.ndarray, lever: np.ndarray, sigma: float, scale: float,
                scale_index: int):
    """(z (1,), H (1, n), R (1, 1), u_hat_x) for one odometer speed [m/s]; ``scale`` = s_hat."""
    u, J = body_velocity_at(nav, c_bv, lever)
    z = np.array([(1.0 + scale) * u[0] - float(speed)])
    H = (1.0 + scale) * J[0:1].copy()
    H[0, scale_index] = -u[0]
    return z, H, np.array([[float(sigma) ** 2]]), float(u[0])
