"""What every aiding model works on, and the registry (name -> module)."""

from __future__ import annotations

import importlib
from dataclasses import dataclass

import numpy as np

from ..errors import UsageError

_REGISTRY: dict[str, tuple[str, str]] = {}
AIDING_NAMES = ("nhc", "zupt", "zaru", "odometer")


def register(name: str, module: str, description: str) -> None:
    _REGISTRY[name] = (module, description)


def names() -> list[str]:
    return list(_REGISTRY)


def get(name: str):
    """The module of aiding source ``name`` (imported on first use)."""
    if name not in _REGISTRY:
        raise UsageError(f"unknown aiding source '{name}' (choose from: {', '.join(_REGISTRY)})")
    return importlib.import_module(_REGISTRY[name][0])


def describe() -> dict[str, str]:
    return {k: v[1] for k, v in _REGISTRY.items()}


def parse_list(text) -> tuple[str, ...]:
    """'nhc,zupt' (or a list of such strings) -> ('nhc', 'zupt'), checked, in the registry's order;
    '' or 'none' = no aiding."""
    items = []
    for part in ([text] if isinstance(text, str) else list(text or ())):
        items += [p.strip().lower() for p in str(part).split(",") if p.strip()]
    items = [p for p in items if p != "none"]
    for p in items:
        if p not in _REGISTRY:
            raise UsageError(f"unknown aiding source '{p}' in --aiding (choose from: {', '.join(_REGISTRY)}, "
                             "comma-separated)")
    return tuple(n for n in _REGISTRY if n in items)


@dataclass(frozen=True)
class NavPoint:
    """The filter's estimate at one epoch, what a measurement model needs (SI, NED/FRD).

    ``w_ib``: the compensated body rate of the last IMU step (rad/s); ``w_in``: omega_in^n at the
    estimate; ``n``: the error-state dimension (15, or more when the filter carries extra states;
    a model fills only its columns); ``n_imu``: the IMU error states among them (15, 21, 27:
    estimators/error_model.py), ``imu_x`` their estimates (the scale factors and misalignments of
    states 15..n_imu-1; None for 15)."""

    lat: float
    lon: float
    h: float
    vel: np.ndarray       # (3,) v^n
    cbn: np.ndarray       # (3, 3) C_b^n
    w_ib: np.ndarray      # (3,)
    w_in: np.ndarray      # (3,)
    bias_gyro: np.ndarray  # (3,) estimate
    n: int = 15
    n_imu: int = 15
    imu_x: np.ndarray | None = None


def gyro_error_columns(w, n: int, n_imu: int) -> np.ndarray:
    """(3, n): the compensated rate's error w_hat - w as a function of the error state, to first order
    (estimators/error_model.py): db_g (columns 12-14) + diag(w) ds_g (15-17, n_imu >= 21) + dM_g w
    (the gyro's misalignment entries among 21-26, n_imu = 27); zero elsewhere."""
    from ..estimators.error_model import I_MG, I_SG, MISALIGN_ENTRIES

    D = np.zeros((3, n))
    D[:, 12:15] = np.eye(3)
    if n_imu >= 21:
        D[:, I_SG:I_SG + 3] = np.diag(w)
    if n_imu >= 27:
        for k, (sensor, row, col) in enumerate(MISALIGN_ENTRIES):
            if sensor == 0:
                D[row, I_MG + k] = w[col]
    return D


def gyro_gain(nav: NavPoint) -> np.ndarray:
    """(I + S^_g + M^_g) (3, 3) of the estimated gyro errors (identity for 15 states): raw = it @ rate + bias."""
    from ..estimators.error_model import compensation

    if nav.n_imu <= 15 or nav.imu_x is None:
        return np.eye(3)
    x = np.asarray(nav.imu_x, dtype=float)
    return np.linalg.inv(compensation(x[0:3], x[6:12] if nav.n_imu >= 27 else None, 0))


def skew(u) -> np.ndarray:
    return np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])


def body_velocity_at(nav: NavPoint, c_bv: np.ndarray, lever: np.ndarray):
    """Velocity of a point fixed to the vehicle (``lever`` from the IMU, body axes) resolved in the
    vehicle frame, u = C_b^v (C_n^b v^n + omega_nb^b x lever), omega_nb^b = w_ib - C_n^b w_in, and
    its Jacobian (3 x n) with respect to the error state (SPEC §5.1: v = v_hat - dv,
    C_b^n = Exp(phi) C_hat, w_ib = w_hat - dbg): u_hat - u ~= J dx."""
    cnb = nav.cbn.T
    w_nb = nav.w_ib - cnb @ nav.w_in
    sl = skew(lever)
    u = c_bv @ (cnb @ nav.vel - sl @ w_nb)          # omega x l = -[l x] omega
    J = np.zeros((3, nav.n))
    J[:, 3:6] = c_bv @ cnb
    J[:, 6:9] = -c_bv @ (cnb @ skew(nav.vel) + sl @ cnb @ skew(nav.w_in))
    # through the compensated rate: the gyro bias, and scale factor / misalignment when estimated
    Dw = gyro_error_columns(nav.w_ib, nav.n, nav.n_imu)
    J[:, 12:] = -c_bv @ sl @ Dw[:, 12:]
    return u, J
