"""The full-rate error series of :func:`.metrics.error_series` (one compiled pass) and the reductions
of :func:`.metrics.summarize` (vectorised numpy) (private).

Per sample: the NED position error (SPEC §5.1), the velocity error, the wrapped roll/pitch/yaw
errors, the φ-angle attitude error and the Euler-angle σ (sqrt diag M P_φφ Mᵀ, SPEC §5.8). One pass
instead of about forty (N, 3, 3) and (N, 3) temporaries: on one hour at 200 Hz, about 0.3 s against
1.3 s per estimator (profiled). Written once (:mod:`._jit`): compiled by numba at its first call, or
run as plain Python (``INSGPS_NO_JIT=1``); tests/test_metrics_kernel.py checks it against vectorised
numpy and scipy references.
"""

from __future__ import annotations

import math

import numpy as np
from . import rotation
from ._jit import entry, kernel
from .earth import radii_s

_TWO_PI = 2.0 * math.pi
_SING = 1.0 - 1e-9       # rotation.dcm_to_euler's singular_tol


@kernel
def _wrap(a):
    # wrap to (-pi, pi]: pi - mod(pi - a, 2 pi), Python/numpy modulo (sign of the divisor)
    return math.pi - ((math.pi - a) % _TWO_PI)


@kernel
def _euler(q0, q1, q2, q3):
    # ZYX Euler angles of C(q), with the KF-GINS handling of pitch = ±90° (roll := 0)
    c11 = q0 * q0 + q1 * q1 - q2 * q2 - q3 * q3
    c12 = 2 * (q1 * q2 - q0 * q3)
    c13 = 2 * (q1 * q3 + q0 * q2)
    c21 = 2 * (q1 * q2 + q0 * q3)
    c22 = q0 * q0 - q1 * q1 + q2 * q2 - q3 * q3
    c23 = 2 * (q2 * q3 - q0 * q1)
    c31 = 2 * (q1 * q3 - q0 * q2)
    c32 = 2 * (q2 * q3 + q0 * q1)
    c33 = q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3
    c31 = min(max(c31, -1.0), 1.0)
    pitch = -math.asin(c31)
    roll = math.atan2(c32, c33)
    yaw = math.atan2(c21, c11)
    if abs(c31) > _SING:
        if c31 <= -_SING:
            yaw = math.atan2(c23 - c12, c13 + c22)
        else:
            yaw = _wrap(math.pi + math.atan2(c23 + c12, c13 - c22))
        roll = 0.0
    return roll, pitch, yaw


@entry(nogil=True)
def error_rows(lat, lon, h, vel, quat, tlat, tlon, th, tvel, tquat, cov_att, pos, dvel, att, phi, sig_att):
    """Rows i of the inputs (estimate, truth at the same epochs) -> pos, dvel, att, phi (N, 3);
    sig_att (N, 3) when cov_att has N rows (else untouched)."""
    n = len(lat)
    with_cov = cov_att.shape[0] == n
    for i in range(n):
        # D_R (p_est - p_ref) with the radii at the truth's latitude (SPEC §5.1)
        lr = tlat[i]
        rm, rn = radii_s(lr)
        hr = th[i]
        pos[i, 0] = (lat[i] - lr) * (rm + hr)
        pos[i, 1] = _wrap(lon[i] - tlon[i]) * (rn + hr) * math.cos(lr)
        pos[i, 2] = -(h[i] - hr)
        for k in range(3):
            dvel[i, k] = vel[i, k] - tvel[i, k]
        e0, e1, e2, e3 = quat[i, 0], quat[i, 1], quat[i, 2], quat[i, 3]
        t0, t1, t2, t3 = tquat[i, 0], -tquat[i, 1], -tquat[i, 2], -tquat[i, 3]
        re, pe, ye = _euler(e0, e1, e2, e3)
        rt, pt, yt = _euler(tquat[i, 0], tquat[i, 1], tquat[i, 2], tquat[i, 3])
        att[i, 0] = _wrap(re - rt)
        att[i, 1] = _wrap(pe - pt)
        att[i, 2] = _wrap(ye - yt)
        # phi = -Log(q_est ⊗ conj(q_true)), canonical (scalar >= 0) (SPEC §5.1)
        d0 = e0 * t0 - e1 * t1 - e2 * t2 - e3 * t3
        d1 = e0 * t1 + e1 * t0 + e2 * t3 - e3 * t2
        d2 = e0 * t2 - e1 * t3 + e2 * t0 + e3 * t1
        d3 = e0 * t3 + e1 * t2 - e2 * t1 + e3 * t0
        if d0 < 0:
            d0, d1, d2, d3 = -d0, -d1, -d2, -d3
        sv = math.sqrt(d1 * d1 + d2 * d2 + d3 * d3)
        if sv < 1e-12:
            kk = 2.0 / d0
        else:
            kk = 2.0 * math.atan2(sv, d0) / sv
        phi[i, 0] = -(kk * d1)
        phi[i, 1] = -(kk * d2)
        phi[i, 2] = -(kk * d3)
        if with_cov:
            # sqrt(diag(M P M^T)), M of SPEC §5.8 (rotation.phi_to_euler_error_matrix; its sign drops out)
            cy, sy, cp, tp = math.cos(ye), math.sin(ye), math.cos(pe), math.tan(pe)
            m00, m01 = cy / cp, sy / cp
            m10, m11 = -sy, cy
            m20, m21 = cy * tp, sy * tp
            P = cov_att[i]
            v0 = (m00 * (m00 * P[0, 0] + m01 * P[1, 0]) + m01 * (m00 * P[0, 1] + m01 * P[1, 1]))
            v1 = (m10 * (m10 * P[0, 0] + m11 * P[1, 0]) + m11 * (m10 * P[0, 1] + m11 * P[1, 1]))
            a0 = m20 * P[0, 0] + m21 * P[1, 0] + P[2, 0]
            a1 = m20 * P[0, 1] + m21 * P[1, 1] + P[2, 1]
            a2 = m20 * P[0, 2] + m21 * P[1, 2] + P[2, 2]
            v2 = m20 * a0 + m21 * a1 + a2
            sig_att[i, 0] = math.sqrt(max(v0, 0.0))
            sig_att[i, 1] = math.sqrt(max(v1, 0.0))
            sig_att[i, 2] = math.sqrt(max(v2, 0.0))


def warm() -> None:
    """Compile (or load from the cache) for the dtypes error_series passes."""
    z1 = np.zeros(1)
    z3 = np.zeros((1, 3))
    q = np.array([[1.0, 0.0, 0.0, 0.0]])
    error_rows(z1, z1, z1, z3, q, z1, z1, z1, z3, q, np.zeros((1, 3, 3)), z3.copy(), z3.copy(), z3.copy(),
               z3.copy(), z3.copy())


def euler_rows(quat, out):
    """Roll, pitch, yaw of every row of quat (N, 4) into out (N, 3) [rad]; yaw wrapped. Vectorised numpy
    (rotation.quat_to_euler): called on the recording's display rows, where compiling it cost more
    than it saved."""
    r, p, y = rotation.quat_to_euler(quat)
    out[:, 0] = r
    out[:, 1] = p
    out[:, 2] = rotation.wrap_angle(y)


# ------------------------------------------------------------------------------------------------
# Reductions of metrics.summarize, vectorised numpy over one chunk of rows at a time (the running
# statistics merge the chunks): a handful of passes over (N, 3) arrays, cheaper than compiling them on
# the first run (about 1 s of the cold start); numpy's pairwise sums keep the rounding error small.
def abs_stats(x, scale, out):
    """Per column j of x (N, k), over the finite values v = x[i, j] * scale: out[j] = (sum of v²,
    max |v| (0 when none), count) (as metrics._stats of x[:, j] * scale)."""
    v = np.ascontiguousarray(np.asarray(x, dtype=float).T) * scale      # columns contiguous: pairwise sums
    fin = np.isfinite(v)
    v = np.where(fin, v, 0.0)
    out[:, 0] = (v * v).sum(axis=1)
    out[:, 1] = np.abs(v).max(axis=1) if v.shape[1] else 0.0
    out[:, 2] = fin.sum(axis=1)


def norm_stats(pos, out):
    """The horizontal (hypot of columns 0, 1) and 3-D (sqrt of the sum of squares, in
    np.linalg.norm's order) norms of pos (N, 3): out[0], out[1] as in :func:`abs_stats`."""
    pos = np.asarray(pos, dtype=float)
    x0, x1, x2 = pos[:, 0], pos[:, 1], pos[:, 2]
    norms = np.column_stack([np.hypot(x0, x1), np.sqrt(x0 * x0 + x1 * x1 + x2 * x2)])
    abs_stats(norms, 1.0, out)


def ratio_stats(e, s, out):
    """Per column j of e, s (N, k), over the ratios r = e/s that are not NaN (inf kept, 0/0
    dropped): out[j] = (sum of r², count) (sqrt(nanmean((e/s)^2)) with inf kept)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.ascontiguousarray((np.asarray(e, dtype=float) / np.asarray(s, dtype=float)).T)
    keep = ~np.isnan(r)
    r = np.where(keep, r, 0.0)
    out[:, 0] = (r * r).sum(axis=1)
    out[:, 1] = keep.sum(axis=1)
