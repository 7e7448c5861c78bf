"""What every estimator returns, and the registry (name -> runner).

A new estimator is one module with a ``run(log, config, init) -> Result`` function plus one
``register(...)`` line in ``estimators/__init__.py``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

# error-state layout (SPEC §5.1)
POS, VEL, ATT, BA, BG = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15)
STATE_NAMES = ("pos_n", "pos_e", "pos_d", "vel_n", "vel_e", "vel_d", "att_n", "att_e", "att_d",
               "ba_x", "ba_y", "ba_z", "bg_x", "bg_y", "bg_z")


@dataclass
class InitialState:
    """Initial navigation state and its uncertainty (all SI, NED/FRD)."""

    t: float
    lat: float
    lon: float
    h: float
    vel: np.ndarray        # (3,)
    quat: np.ndarray       # (4,) q_b^n
    bias_accel: np.ndarray  # (3,) initial estimate
    bias_gyro: np.ndarray   # (3,)
    sigma: np.ndarray      # (15,) 1-sigma of the initial error state
    method: str            # "truth" | "align" | "gps"
    note: str = ""

    def nav_tuple(self):
        return (self.lat, self.lon, self.h, *map(float, self.vel), *map(float, self.quat))


@dataclass
class Innovations:
    """GPS updates: one row per fix considered."""

    t: np.ndarray          # (M,) fix time
    nu: np.ndarray         # (M, 6) innovation INS - GPS [m, m/s], NaN where a component was absent
    s_diag: np.ndarray     # (M, 6) diagonal of S
    nis: np.ndarray        # (M,) normalised innovation squared
    dof: np.ndarray        # (M,) number of components used
    accepted: np.ndarray   # (M,) bool: used (passed the chi-square gate, or re-anchored the filter)
    # (M,) int: 0, or 1 where the fix re-anchored the filter after rejections (the INS had drifted),
    # 2 where it re-anchored it on a GNSS jump (further than the INS can drift); None = no gating
    reanchor: np.ndarray | None = None


@dataclass
class Result:
    """An estimator's output at every IMU epoch (arrays preallocated once, no per-sample objects)."""

    name: str
    t: np.ndarray                  # (N,) s
    lat: np.ndarray
    lon: np.ndarray
    h: np.ndarray
    vel: np.ndarray                # (N, 3)
    quat: np.ndarray               # (N, 4)
    bias_accel: np.ndarray | None = None   # (N, 3) estimated
    bias_gyro: np.ndarray | None = None
    sigma: np.ndarray | None = None        # (N, 15) sqrt(diag P) of the output error
    cov_att: np.ndarray | None = None      # (N, 3, 3) attitude block of P (Euler envelopes)
    innovations: Innovations | None = None
    p_update_t: np.ndarray | None = None   # (M,) epochs at which the full P is kept
    p_update: np.ndarray | None = None     # (M, 15, 15) P after each update (NEES)
    # estimator-specific series at the same epochs, e.g. the observer's {"v_tilde": (N, 3),
    # "r2_hat": (N, 3), "q_tilde": (N, 4)}; None for estimators that have none
    extra: dict[str, np.ndarray] | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    # a two-pass estimator's forward pass (e.g. ekf-rts's closed-loop EKF), recorded beside it
    forward: "Result | None" = None


Runner = Callable[..., Result]
_REGISTRY: dict[str, tuple[Runner, str]] = {}


def register(name: str, runner: Runner, description: str) -> None:
    _REGISTRY[name] = (runner, description)


def names() -> list[str]:
    return list(_REGISTRY)


def get(name: str) -> Runner:
    """The runner of ``name``, wrapped so that it never integrates across an IMU gap longer than
    ``[filter] max_imu_gap`` (:func:`.gaps.run_segmented`: the run is split there and restarted)."""
    runner = _REGISTRY[name][0]

    def run(log, cfg, init, name_, progress=None):
        from .gaps import run_segmented

        return run_segmented(runner, log, cfg, init, name_, progress=progress)

    return run


def get_unsegmented(name: str) -> Runner:
    """The registered runner itself (integrates across every gap; for tests and comparisons)."""
    return _REGISTRY[name][0]


def describe() -> dict[str, str]:
    return {k: v[1] for k, v in _REGISTRY.items()}
