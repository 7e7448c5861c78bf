"""Zero-velocity (ZUPT) and zero angular-rate (ZARU) updates while the vehicle stands still (the
epochs come from :mod:`.stillness`).

* ZUPT: y = 0 (3, NED m/s), z = v_hat^n, H = [0 I 0 0 0] (SPEC §5.1: v = v_hat - dv).
* ZARU: at rest the gyros measure the Earth rate plus their bias: y = mean of the raw gyro over the
  detector's window, h(x) = C_n^b w_ie^n + b_g, z = h(x_hat) - y,
  H = [0, 0, -C_n^b [w_ie^n x], 0, -I] (C_b^n = Exp(phi) C_hat, b_g = b_hat_g + dbg); with the gyro's
  scale factor and misalignment states h(x) = (I + S_g + M_g) C_n^b w_ie + b_g and their columns
  -diag(w) / -w_col (S = S^ + dS, M = M^ + dM).
"""

from __future__ import annotations

import numpy as np

from .. import earth
from .base import NavPoint, gyro_error_columns, gyro_gain, skew

NAME = "zupt"
COMPONENTS = ("v_n", "v_e", "v_d")           # m/s
ZARU_COMPONENTS = ("w_x", "w_y", "w_z")      # rad/s, body


def zupt_measurement(nav: NavPoint, sigma: float):
    H = np.zeros((3, nav.n))
    H[:, 3:6] = np.eye(3)
    return np.array(nav.vel, dtype=float), H, np.eye(3) * float(sigma) ** 2


def zaru_measurement(nav: NavPoint, gyro_raw_mean: np.ndarray, sigma: float):
    """gyro_raw_mean: the uncompensated gyro (rad/s, body) averaged over the still window. With scale
    factor / misalignment states (21 / 27) the prediction is (I + S^ + M^) C_n^b w_ie + b^_g."""
    cnb = nav.cbn.T
    w_ie = earth.earth_rate_ned(nav.lat)
    A = gyro_gain(nav)
    w_b = cnb @ w_ie
    z = A @ w_b + nav.bias_gyro - np.asarray(gyro_raw_mean, dtype=float)
    H = np.zeros((3, nav.n))
    H[:, 6:9] = -A @ cnb @ skew(w_ie)
    H[:, 12:] = -gyro_error_columns(w_b, nav.n, nav.n_imu)[:, 12:]
    return z, H, np.eye(3) * float(sigma) ** 2
