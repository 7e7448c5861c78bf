"""Attitude kernels (SPEC §1.7).

One convention for the whole tool: Hamilton quaternions, scalar first, q = q_b^n (body FRD -> NED);
C_b^n = quat_to_dcm(q) maps body coordinates to NED; Euler angles are aerospace ZYX
(C_b^n = Rz(yaw) Ry(pitch) Rx(roll)). Batch functions take arrays of shape (..., 4), (..., 3, 3),
(..., 3); the ``_s`` variants work on Python floats for the per-sample loops.

Rerun and scipy want scalar-last quaternions: convert with :func:`quat_to_xyzw` /
:func:`quat_from_xyzw` at that edge only.
"""

from __future__ import annotations

import math

import numpy as np

from ._jit import kernel


def skew(u):
    """[u x]: skew matrices of shape (..., 3, 3)."""
    u = np.asarray(u, dtype=float)
    z = np.zeros_like(u[..., 0])
    return np.stack([
        np.stack([z, -u[..., 2], u[..., 1]], axis=-1),
        np.stack([u[..., 2], z, -u[..., 0]], axis=-1),
        np.stack([-u[..., 1], u[..., 0], z], axis=-1),
    ], axis=-2)


def quat_multiply(p, q):
    """Hamilton product p ⊗ q (scalar first)."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    p0, p1, p2, p3 = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    q0, q1, q2, q3 = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        p0 * q0 - p1 * q1 - p2 * q2 - p3 * q3,
        p0 * q1 + p1 * q0 + p2 * q3 - p3 * q2,
        p0 * q2 - p1 * q3 + p2 * q0 + p3 * q1,
        p0 * q3 + p1 * q2 - p2 * q1 + p3 * q0,
    ], axis=-1)


def quat_conjugate(q):
    q = np.asarray(q, dtype=float)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_normalize(q):
    q = np.asarray(q, dtype=float)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_canonical(q):
    """Same rotation with a non-negative scalar part (q and -q are the same attitude)."""
    q = np.asarray(q, dtype=float)
    return np.where(q[..., :1] < 0, -q, q)


def quat_to_dcm(q):
    """C_b^n = C(q) for q = q_b^n (SPEC §1.7)."""
    q = np.asarray(q, dtype=float)
    q0, q1, q2, q3 = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        np.stack([q0 * q0 + q1 * q1 - q2 * q2 - q3 * q3, 2 * (q1 * q2 - q0 * q3), 2 * (q1 * q3 + q0 * q2)], axis=-1),
        np.stack([2 * (q1 * q2 + q0 * q3), q0 * q0 - q1 * q1 + q2 * q2 - q3 * q3, 2 * (q2 * q3 - q0 * q1)], axis=-1),
        np.stack([2 * (q1 * q3 - q0 * q2), 2 * (q2 * q3 + q0 * q1), q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3], axis=-1),
    ], axis=-2)


def dcm_to_quat(c):
    """q_b^n from C_b^n (Shepperd's method, numerically safe), scalar part >= 0."""
    c = np.asarray(c, dtype=float)
    shape = c.shape[:-2]
    c = c.reshape(-1, 3, 3)
    tr = c[:, 0, 0] + c[:, 1, 1] + c[:, 2, 2]
    cand = np.stack([tr, c[:, 0, 0], c[:, 1, 1], c[:, 2, 2]], axis=-1)
    k = np.argmax(cand, axis=-1)
    q = np.empty((c.shape[0], 4))
    for i in range(4):
        m = k == i
        if not np.any(m):
            continue
        cc = c[m]
        if i == 0:
            s = 2.0 * np.sqrt(1.0 + tr[m])
            q[m] = np.stack([0.25 * s, (cc[:, 2, 1] - cc[:, 1, 2]) / s, (cc[:, 0, 2] - cc[:, 2, 0]) / s,
                             (cc[:, 1, 0] - cc[:, 0, 1]) / s], axis=-1)
        elif i == 1:
            s = 2.0 * np.sqrt(1.0 + cc[:, 0, 0] - cc[:, 1, 1] - cc[:, 2, 2])
            q[m] = np.stack([(cc[:, 2, 1] - cc[:, 1, 2]) / s, 0.25 * s, (cc[:, 0, 1] + cc[:, 1, 0]) / s,
                             (cc[:, 0, 2] + cc[:, 2, 0]) / s], axis=-1)
        elif i == 2:
            s = 2.0 * np.sqrt(1.0 - cc[:, 0, 0] + cc[:, 1, 1] - cc[:, 2, 2])
            q[m] = np.stack([(cc[:, 0, 2] - cc[:, 2, 0]) / s, (cc[:, 0, 1] + cc[:, 1, 0]) / s, 0.25 * s,
                             (cc[:, 1, 2] + cc[:, 2, 1]) / s], axis=-1)
        else:
            s = 2.0 * np.sqrt(1.0 - cc[:, 0, 0] - cc[:, 1, 1] + cc[:, 2, 2])
            q[m] = np.stack([(cc[:, 1, 0] - cc[:, 0, 1]) / s, (cc[:, 0, 2] + cc[:, 2, 0]) / s,
                             (cc[:, 1, 2] + cc[:, 2, 1]) / s, 0.25 * s], axis=-1)
    q = quat_canonical(quat_normalize(q))
    return q.reshape(shape + (4,))


def euler_to_dcm(roll, pitch, yaw):
    """C_b^n = Rz(yaw) Ry(pitch) Rx(roll)."""
    roll, pitch, yaw = (np.asarray(a, dtype=float) for a in (roll, pitch, yaw))
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    return np.stack([
        np.stack([cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy], axis=-1),
        np.stack([cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy], axis=-1),
        np.stack([-sp, sr * cp, cr * cp], axis=-1),
    ], axis=-2)


def dcm_to_euler(c, singular_tol=1e-9):
    """(roll, pitch, yaw) from C_b^n, with the KF-GINS handling of pitch = ±90° (roll := 0)."""
    c = np.asarray(c, dtype=float)
    c31 = np.clip(c[..., 2, 0], -1.0, 1.0)
    pitch = -np.arcsin(c31)
    roll = np.arctan2(c[..., 2, 1], c[..., 2, 2])
    yaw = np.arctan2(c[..., 1, 0], c[..., 0, 0])
    sing = np.abs(c31) > 1.0 - singular_tol
    if np.any(sing):
        up = c31 <= -(1.0 - singular_tol)  # pitch -> +90
        yaw_up = np.arctan2(c[..., 1, 2] - c[..., 0, 1], c[..., 0, 2] + c[..., 1, 1])
        yaw_dn = np.pi + np.arctan2(c[..., 1, 2] + c[..., 0, 1], c[..., 0, 2] - c[..., 1, 1])
        yaw = np.where(sing, np.where(up, yaw_up, wrap_angle(yaw_dn)), yaw)
        roll = np.where(sing, 0.0, roll)
    return roll, pitch, yaw


def euler_to_quat(roll, pitch, yaw):
    """q_b^n from ZYX Euler angles (SPEC §1.7), scalar first."""
    roll, pitch, yaw = (np.asarray(a, dtype=float) for a in (roll, pitch, yaw))
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return np.stack([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ], axis=-1)


def quat_to_euler(q):
    """(roll, pitch, yaw) from q_b^n."""
    return dcm_to_euler(quat_to_dcm(q))


def rotvec_to_quat(theta):
    """Exp map: q(θ) = [cos(|θ|/2), sin(|θ|/2) θ/|θ|]; [1, θ/2] normalized below 1e-12."""
    theta = np.asarray(theta, dtype=float)
    a = np.linalg.norm(theta, axis=-1, keepdims=True)
    small = a < 1e-12
    safe = np.where(small, 1.0, a)
    k = np.where(small, 0.5, np.sin(safe / 2.0) / safe)
    w = np.where(small, 1.0, np.cos(safe / 2.0))
    q = np.concatenate([w, k * theta], axis=-1)
    return quat_normalize(q)


def quat_to_rotvec(q):
    """Log map of a unit quaternion: rotation vector with angle in [0, π]."""
    q = quat_canonical(np.asarray(q, dtype=float))
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    ang = 2.0 * np.arctan2(s, q[..., :1])
    small = s < 1e-12
    k = np.where(small, 2.0 / np.where(small, q[..., :1], 1.0), ang / np.where(small, 1.0, s))
    return k * v


def rotvec_to_dcm(theta):
    """Exp(θ) = I + sin|θ|/|θ| [θ×] + (1 - cos|θ|)/|θ|² [θ×]²."""
    return quat_to_dcm(rotvec_to_quat(theta))


def dcm_to_rotvec(c):
    """Log of a rotation matrix."""
    return quat_to_rotvec(dcm_to_quat(c))


def wrap_angle(a):
    """Wrap angles to (-π, π]."""
    a = np.asarray(a, dtype=float)
    return np.pi - np.mod(np.pi - a, 2.0 * np.pi)


def quat_to_xyzw(q):
    """Scalar-first (ours) -> scalar-last (Rerun, scipy)."""
    q = np.asarray(q, dtype=float)
    return q[..., [1, 2, 3, 0]]


def quat_from_xyzw(q):
    """Scalar-last (Rerun, scipy) -> scalar-first (ours)."""
    q = np.asarray(q, dtype=float)
    return q[..., [3, 0, 1, 2]]


def attitude_error_phi(q_est, q_true):
    """phi-angle attitude error of SPEC §5.1: C_est = Exp(-phi) C_true, i.e. phi = -Log(C_est C_true^T)."""
    dq = quat_multiply(q_est, quat_conjugate(q_true))
    return -quat_to_rotvec(dq)


def phi_to_euler_error_matrix(pitch, yaw):
    """M with δ[roll, pitch, yaw] = M φ (SPEC §5.8), shape (..., 3, 3)."""
    pitch = np.asarray(pitch, dtype=float)
    yaw = np.asarray(yaw, dtype=float)
    cy, sy, cp, tp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.tan(pitch)
    z, o = np.zeros_like(cy), np.ones_like(cy)
    m = np.stack([
        np.stack([cy / cp, sy / cp, z], axis=-1),
        np.stack([-sy, cy, z], axis=-1),
        np.stack([cy * tp, sy * tp, o], axis=-1),
    ], axis=-2)
    return -m


# --- scalar kernels of the per-sample loops (compiled into them, see insgps_cli._jit) -------------
@kernel
def quat_mul_s(a0, a1, a2, a3, b0, b1, b2, b3):
    return (a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3,
            a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
            a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1,
            a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0)


@kernel
def rotvec_to_quat_s(x, y, z):
    a = math.sqrt(x * x + y * y + z * z)
    if a < 1e-12:
        n = math.sqrt(1.0 + 0.25 * a * a)
        return 1.0 / n, 0.5 * x / n, 0.5 * y / n, 0.5 * z / n
    k = math.sin(0.5 * a) / a
    return math.cos(0.5 * a), k * x, k * y, k * z


@kernel
def quat_to_dcm_s(q0, q1, q2, q3):
    """C_b^n as a flat 9-tuple, row-major."""
    return (q0 * q0 + q1 * q1 - q2 * q2 - q3 * q3, 2 * (q1 * q2 - q0 * q3), 2 * (q1 * q3 + q0 * q2),
            2 * (q1 * q2 + q0 * q3), q0 * q0 - q1 * q1 + q2 * q2 - q3 * q3, 2 * (q2 * q3 - q0 * q1),
            2 * (q1 * q3 - q0 * q2), 2 * (q2 * q3 + q0 * q1), q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3)
