"""ROS frame conventions (REP-103): NED <-> ENU of vectors and covariances (shared by the writer and the reader)."""

from __future__ import annotations


import numpy as np


#: NED <-> ENU permutation matrix T (its own inverse): v_enu = T v_ned, P_enu = T P_ned T^T
_T_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def ned_to_enu(v):
    """(..., 3) NED -> ENU (E, N, -D); also ENU -> NED."""
    v = np.asarray(v, dtype=float)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def cov_ned_to_enu(p):
    """(..., 3, 3) covariance NED -> ENU (T P T^T, T the NED/ENU permutation); also ENU -> NED."""
    p = np.asarray(p, dtype=float)
    return _T_NED_ENU @ p @ _T_NED_ENU.T
