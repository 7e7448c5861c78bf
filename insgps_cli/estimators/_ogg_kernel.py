"""The observer's per-sample loop compiled with numba (private; see :mod:`.ogg`).

A transcription of the float kernels of :mod:`.ogg` (``_cbn``, ``_rt``, ``_r``, ``saturate``,
``ogg_sigma``, ``ogg_substep``, ``ogg_step``, ``ogg_outputs``; same formulas, same operation order)
and of the loop of ``run_ogg``, for the correct observer only: the test-only ``_variant`` switches
stay on the plain path, which is the reference (``tests/test_ogg.py`` runs both and compares them).
One ``@njit(cache=True)`` function runs a chunk of IMU samples on preallocated arrays; the observer
state (Q_hat, v_hat) lives in two small arrays carried from one chunk to the next, so the caller can
report progress between chunks. This module imports numba at import time; :mod:`.ogg` imports it lazily.
"""

from __future__ import annotations

import math

from .._jit import njit   # numba.njit, cache keyed on every source imported

from .. import rotation as _rotation
from .ogg import K1_DT_MAX, LAMBDA_DT_MAX, MAX_SUBSTEPS, SIGMA_DT_MAX


# C_b^n as a flat 9-tuple: the reference kernel of rotation.py, compiled
_cbn = njit(cache=True)(_rotation.quat_to_dcm_s)


@njit(cache=True)
def _rt(c, x0, x1, x2):
    """R_hat x = C^T x (NED -> body)."""
    return (c[0] * x0 + c[3] * x1 + c[6] * x2,
            c[1] * x0 + c[4] * x1 + c[7] * x2,
            c[2] * x0 + c[5] * x1 + c[8] * x2)


@njit(cache=True)
def _r(c, y0, y1, y2):
    """R_hat^T y = C y (body -> NED)."""
    return (c[0] * y0 + c[1] * y1 + c[2] * y2,
            c[3] * y0 + c[4] * y1 + c[5] * y2,
            c[6] * y0 + c[7] * y1 + c[8] * y2)


@njit(cache=True)
def _cross(a0, a1, a2, b0, b1, b2):
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@njit(cache=True)
def _saturate(k1, vt0, vt1, vt2, a_max):
    u0, u1, u2 = k1 * vt0, k1 * vt1, k1 * vt2
    if a_max > 0.0:
        nu = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
        if nu > a_max:
            s = a_max / nu
            u0, u1, u2 = u0 * s, u1 * s, u2 * s
    return u0, u1, u2


@njit(cache=True)
def _sigma(c, b1_0, b1_1, b1_2, r1_0, r1_1, r1_2, f0, f1, f2, u0, u1, u2, s2, gam1):
    """ogg.ogg_sigma with s2 = gamma2 / g^2 ("unit") or gamma2 ("none") precomputed."""
    a0, a1, a2 = _rt(c, r1_0, r1_1, r1_2)
    e10, e11, e12 = _cross(b1_0, b1_1, b1_2, a0, a1, a2)
    ru0, ru1, ru2 = _rt(c, u0, u1, u2)
    e20, e21, e22 = _cross(f0, f1, f2, ru0, ru1, ru2)
    return gam1 * e10 + s2 * e20, gam1 * e11 + s2 * e21, gam1 * e12 + s2 * e22


@njit(cache=True, nogil=True)
def run_chunk(k_beg, k_end, w, f, b1, v, ge, wi, gm, dts, r1, k1, gam1, gam2, unit, a_max, q, vh,
              o_quat, o_vel, o_vt, o_r2, o_sig, o_nsub):
    """Samples k_beg .. k_end-1 of ogg.run_ogg (k = 0 only records the initial state). q (4,), vh (3,):
    the observer state, in/out. Returns the index of the first non-finite step (-1 if none): the caller
    fills the outputs from there on with NaN and stops."""
    r10, r11, r12 = r1[0], r1[1], r1[2]
    q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
    v0, v1, v2 = vh[0], vh[1], vh[2]
    for k in range(k_beg, k_end):
        dt = dts[k]
        if k > 0 and dt > 0:
            j = k - 1
            w0, w1, w2 = w[k, 0], w[k, 1], w[k, 2]
            f0, f1, f2 = f[k, 0], f[k, 1], f[k, 2]
            b0, b1_, b2 = b1[j, 0], b1[j, 1], b1[j, 2]
            gv0, gv1, gv2 = v[j, 0], v[j, 1], v[j, 2]
            ge0, ge1, ge2 = ge[j, 0], ge[j, 1], ge[j, 2]
            wi0, wi1, wi2 = wi[j, 0], wi[j, 1], wi[j, 2]
            g = gm[j]
            s2 = gam2 / (g * g) if unit else gam2
            ff = f0 * f0 + f1 * f1 + f2 * f2
            # --- ogg_step: the number of sub-steps
            c = _cbn(q0, q1, q2, q3)
            u0, u1, u2 = _saturate(k1, gv0 - v0, gv1 - v1, gv2 - v2, a_max)
            sg0, sg1, sg2 = _sigma(c, b0, b1_, b2, r10, r11, r12, f0, f1, f2, u0, u1, u2, s2, gam1)
            smag = math.sqrt(sg0 * sg0 + sg1 * sg1 + sg2 * sg2)
            lam = k1 + s2 * ff
            m = 1
            if smag * dt > SIGMA_DT_MAX or k1 * dt > K1_DT_MAX or lam * dt > LAMBDA_DT_MAX:
                m = int(math.ceil(max(smag * dt / SIGMA_DT_MAX, k1 * dt / K1_DT_MAX, lam * dt / LAMBDA_DT_MAX)))
                m = min(max(m, 1), MAX_SUBSTEPS)
            h = dt / m
            ik = 1.0 / k1
            for _ in range(m):
                # --- ogg_substep
                c = _cbn(q0, q1, q2, q3)
                u0, u1, u2 = _saturate(k1, gv0 - v0, gv1 - v1, gv2 - v2, a_max)
                sg0, sg1, sg2 = _sigma(c, b0, b1_, b2, r10, r11, r12, f0, f1, f2, u0, u1, u2, s2, gam1)
                x0, x1, x2 = _rt(c, wi0, wi1, wi2)
                wx, wy, wz = (w0 - x0 + sg0) * h, (w1 - x1 + sg1) * h, (w2 - x2 + sg2) * h
                a = math.sqrt(wx * wx + wy * wy + wz * wz)
                if a < 1e-12:
                    nn = math.sqrt(1.0 + 0.25 * a * a)
                    d0, d1, d2, d3 = 1.0 / nn, 0.5 * wx / nn, 0.5 * wy / nn, 0.5 * wz / nn
                else:
                    sk = math.sin(0.5 * a) / a
                    d0, d1, d2, d3 = math.cos(0.5 * a), sk * wx, sk * wy, sk * wz
                p0 = q0 * d0 - q1 * d1 - q2 * d2 - q3 * d3
                p1 = q0 * d1 + q1 * d0 + q2 * d3 - q3 * d2
                p2 = q0 * d2 - q1 * d3 + q2 * d0 + q3 * d1
                p3 = q0 * d3 + q1 * d2 - q2 * d1 + q3 * d0
                nq = math.sqrt(p0 * p0 + p1 * p1 + p2 * p2 + p3 * p3)
                fn0, fn1, fn2 = _r(c, f0, f1, f2)
                y0, y1, y2 = _cross(sg0, sg1, sg2, f0, f1, f2)
                sx0, sx1, sx2 = _r(c, y0, y1, y2)
                v0 = v0 + h * (u0 + ge0 + fn0 + ik * sx0)
                v1 = v1 + h * (u1 + ge1 + fn1 + ik * sx1)
                v2 = v2 + h * (u2 + ge2 + fn2 + ik * sx2)
                q0, q1, q2, q3 = p0 / nq, p1 / nq, p2 / nq, p3 / nq
                smag = math.sqrt(sg0 * sg0 + sg1 * sg1 + sg2 * sg2)
                if not (smag < 1e12):
                    break
            o_nsub[k] = m
            if not (math.isfinite(q0) and math.isfinite(q1) and math.isfinite(q2) and math.isfinite(q3)
                    and math.isfinite(v0) and math.isfinite(v1) and math.isfinite(v2)):
                q[0], q[1], q[2], q[3] = q0, q1, q2, q3
                vh[0], vh[1], vh[2] = v0, v1, v2
                return k
        # --- record(k): Q_hat, v_hat, v~, r2_hat, |sigma| at epoch k
        f0, f1, f2 = f[k, 0], f[k, 1], f[k, 2]
        g = gm[k]
        s2 = gam2 / (g * g) if unit else gam2
        c = _cbn(q0, q1, q2, q3)
        vt0, vt1, vt2 = v[k, 0] - v0, v[k, 1] - v1, v[k, 2] - v2
        u0, u1, u2 = _saturate(k1, vt0, vt1, vt2, a_max)
        fn0, fn1, fn2 = _r(c, f0, f1, f2)
        sg0, sg1, sg2 = _sigma(c, b1[k, 0], b1[k, 1], b1[k, 2], r10, r11, r12, f0, f1, f2, u0, u1, u2, s2, gam1)
        o_quat[k, 0], o_quat[k, 1], o_quat[k, 2], o_quat[k, 3] = q0, q1, q2, q3
        o_vel[k, 0], o_vel[k, 1], o_vel[k, 2] = v0, v1, v2
        o_vt[k, 0], o_vt[k, 1], o_vt[k, 2] = vt0, vt1, vt2
        o_r2[k, 0], o_r2[k, 1], o_r2[k, 2] = u0 + fn0, u1 + fn1, u2 + fn2
        o_sig[k] = math.sqrt(sg0 * sg0 + sg1 * sg1 + sg2 * sg2)
    q[0], q[1], q[2], q[3] = q0, q1, q2, q3
    vh[0], vh[1], vh[2] = v0, v1, v2
    return -1
