"""Non-holonomic constraint (NHC): a wheeled vehicle that does not slip moves along its forward
axis, so the velocity of its reference point (the rear axle, ``[aiding] nhc_lever_arm`` from the
IMU) resolved in the vehicle frame has zero lateral (y) and vertical (z) components.

Vehicle frame v (FRD, x forward along the car): ``u = C_b^v (C_n^b v^n + omega_nb^b x l)``, with
``C_b^v`` from ``[aiding] mounting`` (the IMU's roll, pitch, yaw in the vehicle frame). Measurement
y = [0, 0]; z = u_hat[1:3] - 0, H = rows 1 and 2 of the Jacobian of :func:`.base.body_velocity_at`.

Only above ``[aiding] nhc_min_speed`` (estimated speed; default 0.5 m/s): the attitude columns of H,
-C_b^v C_n^b [v_hat x], are taken at the estimated velocity, which at a standstill is noise, so there
the constraint would pretend to observe the yaw (Monte Carlo, generated car, NHC sigma 5 mm/s: yaw
RMS/sigma at the stops 1.93 consumer, 1.81 tactical when applied at every speed; 1.14 and 1.06 above
0.5 m/s). A standstill is the ZUPT's.
"""

from __future__ import annotations

import numpy as np

from .base import NavPoint, body_velocity_at

NAME = "nhc"
COMPONENTS = ("v_lateral", "v_vertical")   # m/s, vehicle frame y and z


def measurement(nav: NavPoint, c_bv: np.ndarray, lever: np.ndarray, sigma: np.ndarray):
    """(z (2,), H (2, n), R (2, 2)) of the constraint at ``nav``; sigma = (lateral, vertical) [m/s]."""
    u, J = body_velocity_at(nav, c_bv, lever)
    return u[1:3].copy(), J[1:3].copy(), np.diag(np.asarray(sigma, dtype=float) ** 2)
