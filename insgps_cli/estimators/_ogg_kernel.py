"""The observer's per-sample loop (private; see :mod:`.ogg`), compiled by numba.

One entry point, :func:`run_chunk`, runs a chunk of IMU samples with the kernels of :mod:`.ogg`
(``ogg_step``, ``ogg_outputs``, ``ogg_sigma``; written once, see :mod:`insgps_cli._jit`) on
preallocated arrays; the observer state (Q_hat, v_hat) lives in two small arrays carried from one
chunk to the next, so the caller can report progress between chunks. ``variant`` selects the
test-only wrong observers of :data:`.ogg.VARIANTS` (0 = the correct one).
"""

from __future__ import annotations

import math

from .._jit import entry
from .ogg import _cbn, ogg_outputs, ogg_sigma, ogg_step, saturate


@entry(nogil=True)
def run_chunk(k_beg, k_end, w, f, b1, v, ge, wi, gm, dts, r1, k1, gam1, gam2, unit, a_max, variant, qs, vs,
              o_quat, o_vel, o_vt, o_r2, o_sig, o_nsub):
    """Samples k_beg .. k_end-1 of ogg.run_ogg (k = 0 only records the initial state). qs (4,), vs (3,):
    the observer state, in/out. Returns the index of the first non-finite step (-1 if none): the caller
    fills the outputs from there on with NaN and stops."""
    r1t = (r1[0], r1[1], r1[2])
    q = (qs[0], qs[1], qs[2], qs[3])
    vh = (vs[0], vs[1], vs[2])
    for k in range(k_beg, k_end):
        dt = dts[k]
        if k > 0 and dt > 0:
            j = k - 1
            q, vh, m = ogg_step(q, vh, (w[k, 0], w[k, 1], w[k, 2]), (f[k, 0], f[k, 1], f[k, 2]),
                                (b1[j, 0], b1[j, 1], b1[j, 2]), r1t, (v[j, 0], v[j, 1], v[j, 2]),
                                (ge[j, 0], ge[j, 1], ge[j, 2]), (wi[j, 0], wi[j, 1], wi[j, 2]), gm[j], dt,
                                k1, gam1, gam2, unit, a_max, variant)
            o_nsub[k] = m
            if not (math.isfinite(q[0]) and math.isfinite(q[1]) and math.isfinite(q[2]) and math.isfinite(q[3])
                    and math.isfinite(vh[0]) and math.isfinite(vh[1]) and math.isfinite(vh[2])):
                qs[0], qs[1], qs[2], qs[3] = q[0], q[1], q[2], q[3]
                vs[0], vs[1], vs[2] = vh[0], vh[1], vh[2]
                return k
        # --- record(k): Q_hat, v_hat, v~, r2_hat, |sigma| at epoch k
        fk = (f[k, 0], f[k, 1], f[k, 2])
        vt, r2 = ogg_outputs(q, vh, fk, (v[k, 0], v[k, 1], v[k, 2]), k1, a_max)
        sg = ogg_sigma(_cbn(q), (b1[k, 0], b1[k, 1], b1[k, 2]), r1t, fk, saturate(k1, vt, a_max), gm[k],
                       k1, gam1, gam2, unit)
        o_quat[k, 0], o_quat[k, 1], o_quat[k, 2], o_quat[k, 3] = q[0], q[1], q[2], q[3]
        o_vel[k, 0], o_vel[k, 1], o_vel[k, 2] = vh[0], vh[1], vh[2]
        o_vt[k, 0], o_vt[k, 1], o_vt[k, 2] = vt[0], vt[1], vt[2]
        o_r2[k, 0], o_r2[k, 1], o_r2[k, 2] = r2[0], r2[1], r2[2]
        o_sig[k] = math.sqrt(sg[0] * sg[0] + sg[1] * sg[1] + sg[2] * sg[2])
    qs[0], qs[1], qs[2], qs[3] = q[0], q[1], q[2], q[3]
    vs[0], vs[1], vs[2] = vh[0], vh[1], vh[2]
    return -1
