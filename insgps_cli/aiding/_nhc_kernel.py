"""The specific force of the motion the non-holonomic constraint assumes (private; the EKF's loop,
estimators/_ekf_kernel.py, calls it at each IMU step when the NHC is on and the filter estimates the
accelerometer scale factors, see docs/aiding.md "The NHC and the accelerometer error states").

The NHC says: the vehicle's velocity in its own frame has no lateral (y) and vertical (z) component.
Its noise is the vehicle's real lateral / vertical velocity (sideslip, suspension: the generator's
``[vehicle]`` wander), whose acceleration the accelerometers measure. The accelerometer scale-factor
and misalignment columns of F (error_model.fill_imu_states) multiply the specific force; taken as the
measured one, they carry that acceleration, so the filter's cross-covariance of velocity and scale
factor follows the integral of it, the NHC's own noise: the noise is then correlated with the gain,
which the Kalman filter assumes it is not, and the NHC drives the scale factor (and through g, the
bias) by a systematic amount while P shrinks (issue 20). Here those columns get the specific force of
the constrained motion instead: the measured one minus the rate of the vehicle-frame lateral /
vertical velocity, f_c = f - Pc vdot_b, with Pc = C_v^b diag(0, 1, 1) C_b^v and vdot_b (the
mechanisation, NED: vdot^n = C f - (2 w_ie + w_en) x v + g)
    vdot_b = d(C_n^b v^n)/dt = f - w_nb x v_b - C_n^b ((2 w_ie + w_en) x v^n - g^n),
so f_c keeps gravity, the centripetal w_nb x v_b (a turn's lateral, a crest's vertical specific
force), Coriolis and the forward acceleration; it drops the vehicle's own lateral / vertical
acceleration. Written once (:mod:`insgps_cli._jit`)."""

from __future__ import annotations

from .._jit import kernel
from ..earth import gravity_s, rates_s


@kernel
def constrained_specific_force(pc, fb0, fb1, fb2, wb0, wb1, wb2, c, lat, h, vn, ve, vd):
    """(f_c0, f_c1, f_c2): the body specific force fb* minus pc (9,) (row-major 3x3 projector onto the
    constrained axes, body frame) times the body-frame velocity rate; wb* the compensated body rate
    w_ib^b, c = C_b^n flat (9,), (lat, h, vn, ve, vd) the navigation state (see the module)."""
    wie_n, wie_d, wen_n, wen_e, wen_d = rates_s(lat, h, vn, ve)
    win0, win1, win2 = wie_n + wen_n, wen_e, wie_d + wen_d          # w_in^n
    om0, om1, om2 = 2.0 * wie_n + wen_n, wen_e, 2.0 * wie_d + wen_d   # 2 w_ie + w_en
    r0 = om1 * vd - om2 * ve                                         # (2 w_ie + w_en) x v - g^n
    r1 = om2 * vn - om0 * vd
    r2 = om0 * ve - om1 * vn - gravity_s(lat, h)
    vb0 = c[0] * vn + c[3] * ve + c[6] * vd                          # v_b = C_n^b v^n (C_n^b = c^T)
    vb1 = c[1] * vn + c[4] * ve + c[7] * vd
    vb2 = c[2] * vn + c[5] * ve + c[8] * vd
    wn0 = wb0 - (c[0] * win0 + c[3] * win1 + c[6] * win2)            # w_nb^b = w_ib^b - C_n^b w_in^n
    wn1 = wb1 - (c[1] * win0 + c[4] * win1 + c[7] * win2)
    wn2 = wb2 - (c[2] * win0 + c[5] * win1 + c[8] * win2)
    a0 = fb0 - (wn1 * vb2 - wn2 * vb1) - (c[0] * r0 + c[3] * r1 + c[6] * r2)
    a1 = fb1 - (wn2 * vb0 - wn0 * vb2) - (c[1] * r0 + c[4] * r1 + c[7] * r2)
    a2 = fb2 - (wn0 * vb1 - wn1 * vb0) - (c[2] * r0 + c[5] * r1 + c[8] * r2)
    return (fb0 - (pc[0] * a0 + pc[1] * a1 + pc[2] * a2),
            fb1 - (pc[3] * a0 + pc[4] * a1 + pc[5] * a2),
            fb2 - (pc[6] * a0 + pc[7] * a1 + pc[8] * a2))
