"""The exact Gaussian likelihood of an IMU axis's bin means under the Allan noise model (private).

One numeric kernel (numba via _jit.entry): a Kalman filter over the bin means z_j whose state-space
model (F, Qd, H, r) insgps_cli/allan_ml.py builds from the noise parameters; it returns −2 ln L
(without the n ln 2π constant). Plain loops over preallocated arrays, no allocation per step.
"""

from __future__ import annotations

import math

from ._jit import entry


@entry(nogil=True)
def kalman_neg2ll(z, f, qd, h, r, x0, p0, work):
    """−2 ln L − n ln 2π of the scalar measurements ``z`` (n,) of the linear Gaussian model
    x_{j+1} = F x_j + w (cov Qd), z_j = H x_{j+1} + v (var r), i.e. each step predicts then updates;
    ``x0``, ``p0``: the state and covariance before the first prediction; ``work`` (3, d, d) scratch."""
    d = f.shape[0]
    x = x0.copy()
    p = p0.copy()
    fp = work[0]
    xn = work[1, 0]
    ph = work[1, 1]
    acc = 0.0
    for j in range(z.shape[0]):
        # predict: x = F x, P = F P F' + Qd
        for a in range(d):
            s = 0.0
            for b in range(d):
                s += f[a, b] * x[b]
            xn[a] = s
        for a in range(d):
            x[a] = xn[a]
        for a in range(d):
            for b in range(d):
                s = 0.0
                for c in range(d):
                    s += f[a, c] * p[c, b]
                fp[a, b] = s
        for a in range(d):
            for b in range(a, d):
                s = qd[a, b]
                for c in range(d):
                    s += fp[a, c] * f[b, c]
                p[a, b] = s
                p[b, a] = s
        # update with z_j
        zp = 0.0
        for a in range(d):
            zp += h[a] * x[a]
            s = 0.0
            for b in range(d):
                s += p[a, b] * h[b]
            ph[a] = s
        sv = r
        for a in range(d):
            sv += h[a] * ph[a]
        if not sv > 0.0:
            return math.inf
        nu = z[j] - zp
        acc += math.log(sv) + nu * nu / sv
        for a in range(d):
            x[a] += ph[a] * nu / sv
        for a in range(d):
            for b in range(a, d):
                v = p[a, b] - ph[a] * ph[b] / sv
                p[a, b] = v
                p[b, a] = v
    return acc

