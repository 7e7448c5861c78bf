"""The velocity-aided nonlinear attitude observer of [T] chapter IV ("OGG"), corrected (SPEC §6).

Roberts & Tayebi's observer as rebuilt in SPEC §6.3, with R = C_n^b = C(Q)^T (NED -> body):

    v~    = v - v_hat
    sigma = g1 (b1 x R_hat r1) + g2 k1 (b2 x R_hat v~)          (normalization "none", printed)
          = g1 (b1 x R_hat r1) + g2 (b2/g) x R_hat (k1 v~/g)    (normalization "unit", the default)
    Q_hat' = 1/2 Q_hat (x) [0, w + sigma]
    v_hat' = k1 v~ + g e3 + R_hat^T b2 + (1/k1) R_hat^T (sigma x b2)   (k1 v~, not [T]'s printed k1 v_hat)

b1 is the magnetometer direction (normalised), r1 the reference field direction in NED, b2 the
accelerometer specific force, w the gyro rate, v the GPS velocity. The observer does not estimate
sensor biases: it takes the raw IMU rates (increment / dt of each interval).

Discrete recipe (SPEC §6.6): explicit steps at the IMU rate, Q_hat through the exponential map,
split into n sub-steps whenever |sigma| dt > 0.05 or k1 dt > 0.1. Step k-1 -> k uses the interval
average rates of (t[k-1], t[k]] and the magnetometer / GPS velocity at t[k-1]. A third bound,
(k1 + s2 |b2|^2) dt <= 0.25 on the stiffness of the v_hat equation, is added (see LAMBDA_DT_MAX).

``earth_model = "ned"`` (SPEC §6.7, a deviation from the paper): w -> w - R_hat w_in^n and
g e3 -> g^n - (2 w_ie^n + w_en^n) x v, with w_in^n, Coriolis and transport computed from the GPS
position and velocity. The default is "paper" (fidelity to [T]); "ned" removes the ~0.1-0.5 deg
steady bias the flat-Earth model leaves on a rotating Earth.

Outputs (Result): ``quat`` = Q_hat, ``vel`` = v_hat (the observer's auxiliary velocity; it tracks
the GPS velocity), ``lat/lon/h`` = the GPS position interpolated to the IMU epochs (the observer
estimates NO position; NaN before the first fix, held after the last; ``meta["position_estimated"]``
is False), ``extra`` = {"v_tilde", "r2_hat", "sigma_norm", "substeps"}. The observer never reads the
log's truth: :func:`truth_error` (called by the replay's statistics stage) gives "q_tilde" =
Q_true (x) Q_hat^-1 with its scalar part eta~ >= 0 (q and -q are the same rotation).

The kernels below work on floats and tuples only and are written once (:mod:`insgps_cli._jit`): the
loop of :mod:`._ogg_kernel` calls them, compiled by numba with it by default or run as plain Python
(``INSGPS_NO_JIT=1``, ``jit=False``; the test-only ``_variant`` switches are arguments of the same
loop). ``meta["kernel"]`` says which one ran.
"""

from __future__ import annotations

import math

import numpy as np

from .. import earth, rotation
from .._jit import kernel
from ..errors import LogError, UsageError
from ..mechanization import cross
from ..log import Log
from .base import InitialState, Result

# explicit-step stability bounds of SPEC §6.6
SIGMA_DT_MAX = 0.05
K1_DT_MAX = 0.1
# ... and one SPEC §6.6 lacks: the v_hat equation's own stiffness. Its (1/k1) R_hat^T (sigma x b2) term
# contains s2 |b2|^2 v~_perp (s2 = gamma2 / g^2 "unit", gamma2 "none"), a restoring rate of
# lambda = k1 + s2 |b2|^2: ~11 1/s for the unit form but ~960 1/s for the printed form with gamma2 = 10.
# |sigma| dt is small whenever v~ is, so the first bound alone lets the explicit step go unstable and
# settle into a limit cycle (measured: 2-3 deg error with "none" at 50 Hz). Keep lambda dt <= 0.25.
LAMBDA_DT_MAX = 0.25
MAX_SUBSTEPS = 10000

VARIANTS = {None: 0, "correct": 0, "flipped_sigma": 1, "printed_k1_vhat": 2}   # 1, 2: test-only, wrong on purpose


# --- kernels ----------------------------------------------------------------------------------
@kernel
def _cbn(q):
    """C_b^n = C(Q) as a flat row-major 9-tuple; R_hat = C^T."""
    return rotation.quat_to_dcm_s(q[0], q[1], q[2], q[3])


@kernel
def _rt(c, x):
    """R_hat x = C^T x (NED -> body)."""
    return (c[0] * x[0] + c[3] * x[1] + c[6] * x[2],
            c[1] * x[0] + c[4] * x[1] + c[7] * x[2],
            c[2] * x[0] + c[5] * x[1] + c[8] * x[2])


@kernel
def _r(c, y):
    """R_hat^T y = C y (body -> NED)."""
    return (c[0] * y[0] + c[1] * y[1] + c[2] * y[2],
            c[3] * y[0] + c[4] * y[1] + c[5] * y[2],
            c[6] * y[0] + c[7] * y[1] + c[8] * y[2])


@kernel
def _cross(a, b):
    return cross(a[0], a[1], a[2], b[0], b[1], b[2])


@kernel
def saturate(k1, vt, a_max):
    """u = k1 v~, with |u| <= a_max when a_max > 0 (SPEC §6.6 step 3)."""
    u = (k1 * vt[0], k1 * vt[1], k1 * vt[2])
    if a_max > 0.0:
        nu = math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
        if nu > a_max:
            s = a_max / nu
            u = (u[0] * s, u[1] * s, u[2] * s)
    return u


@kernel
def ogg_sigma(c, b1, r1, f, u, g, k1, gam1, gam2, unit):
    """Correction rate sigma (rad/s) of SPEC §6.3 / §6.4; u = k1 v~ (saturated)."""
    e1 = _cross(b1, _rt(c, r1))
    ru = _rt(c, u)
    if unit:   # gamma2 (b2/g) x R_hat (k1 v~ / g)
        e2 = _cross(f, ru)
        s2 = gam2 / (g * g)
    else:      # gamma2 k1 (b2 x R_hat v~) = gamma2 (b2 x R_hat u)
        e2 = _cross(f, ru)
        s2 = gam2
    return (gam1 * e1[0] + s2 * e2[0], gam1 * e1[1] + s2 * e2[1], gam1 * e1[2] + s2 * e2[2])


@kernel
def ogg_substep(q, vh, w, f, b1, r1, v, ge, w_in, g, dt, k1, gam1, gam2, unit, a_max, variant):
    """One explicit step of length dt (SPEC §6.6 steps 2-5). Returns (q, v_hat, |sigma|)."""
    c = _cbn(q)
    vt = (v[0] - vh[0], v[1] - vh[1], v[2] - vh[2])
    u = saturate(k1, vt, a_max)
    sg = ogg_sigma(c, b1, r1, f, u, g, k1, gam1, gam2, unit)
    if variant == 1:
        sg = (-sg[0], -sg[1], -sg[2])
    # gyro: the paper integrates w_ib; "ned" integrates w_nb = w_ib - R_hat w_in^n (w_in = 0 in "paper")
    wi = _rt(c, w_in)
    wx, wy, wz = (w[0] - wi[0] + sg[0]) * dt, (w[1] - wi[1] + sg[1]) * dt, (w[2] - wi[2] + sg[2]) * dt
    dq = rotation.rotvec_to_quat_s(wx, wy, wz)
    qn = rotation.quat_mul_s(q[0], q[1], q[2], q[3], dq[0], dq[1], dq[2], dq[3])
    nq = math.sqrt(qn[0] * qn[0] + qn[1] * qn[1] + qn[2] * qn[2] + qn[3] * qn[3])
    qn = (qn[0] / nq, qn[1] / nq, qn[2] / nq, qn[3] / nq)
    # velocity, with R_hat from the start of the step
    fn = _r(c, f)
    sxf = _r(c, _cross(sg, f))
    if variant == 2:   # [T]'s printed IV-3: k1 v_hat instead of k1 v~ (diverges)
        u = (k1 * vh[0], k1 * vh[1], k1 * vh[2])
    ik = 1.0 / k1
    vn = (vh[0] + dt * (u[0] + ge[0] + fn[0] + ik * sxf[0]),
          vh[1] + dt * (u[1] + ge[1] + fn[1] + ik * sxf[1]),
          vh[2] + dt * (u[2] + ge[2] + fn[2] + ik * sxf[2]))
    return qn, vn, math.sqrt(sg[0] * sg[0] + sg[1] * sg[1] + sg[2] * sg[2])


@kernel
def ogg_step(q, vh, w, f, b1, r1, v, ge, w_in, g, dt, k1, gam1, gam2, unit, a_max, variant):
    """One IMU step, split into n equal sub-steps when |sigma| dt > 0.05 or k1 dt > 0.1 (SPEC §6.6) or
    lambda dt > 0.25 (the v_hat stiffness, see LAMBDA_DT_MAX); inputs held. Returns (q, v_hat, n)."""
    c = _cbn(q)
    vt = (v[0] - vh[0], v[1] - vh[1], v[2] - vh[2])
    sg = ogg_sigma(c, b1, r1, f, saturate(k1, vt, a_max), g, k1, gam1, gam2, unit)
    smag = math.sqrt(sg[0] * sg[0] + sg[1] * sg[1] + sg[2] * sg[2])
    lam = k1 + (gam2 / (g * g) if unit else gam2) * (f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
    n = 1
    if smag * dt > SIGMA_DT_MAX or k1 * dt > K1_DT_MAX or lam * dt > LAMBDA_DT_MAX:
        n = int(math.ceil(max(smag * dt / SIGMA_DT_MAX, k1 * dt / K1_DT_MAX, lam * dt / LAMBDA_DT_MAX)))
        n = min(max(n, 1), MAX_SUBSTEPS)
    h = dt / n
    for _ in range(n):
        q, vh, smag = ogg_substep(q, vh, w, f, b1, r1, v, ge, w_in, g, h, k1, gam1, gam2, unit, a_max, variant)
        if not (smag < 1e12):     # NaN / overflow: stop splitting, the output shows the divergence
            break
    return q, vh, n


@kernel
def ogg_outputs(q, vh, f, v, k1, a_max):
    """(v~, r2_hat = k1 v~ + R_hat^T b2, |sigma| is computed by the caller) at one epoch."""
    c = _cbn(q)
    vt = (v[0] - vh[0], v[1] - vh[1], v[2] - vh[2])
    u = saturate(k1, vt, a_max)
    fn = _r(c, f)
    return vt, (u[0] + fn[0], u[1] + fn[1], u[2] + fn[2])


# --- input preparation ------------------------------------------------------------------------
def _to_epochs(ts, x, t, mode):
    """Samples x (M, k) at ts resampled to t: linear interpolation or zero-order hold. Before the
    first sample the first value is used (hold backwards), after the last the last value."""
    x = np.asarray(x, dtype=float)
    if len(ts) == 1:
        return np.repeat(x[:1], len(t), axis=0)
    if mode == "linear":
        return np.stack([np.interp(t, ts, x[:, j]) for j in range(x.shape[1])], axis=1)
    i = np.clip(np.searchsorted(ts, t + 1e-9, side="right") - 1, 0, len(ts) - 1)
    return x[i]


def _gps_position(gps, t):
    """GPS position at the IMU epochs: linear between fixes, NaN before the first fix and after the last."""
    ok = np.isfinite(gps.lat) & np.isfinite(gps.lon) & np.isfinite(gps.h)
    ts = gps.t[ok]
    if not len(ts):
        return np.full(len(t), np.nan), np.full(len(t), np.nan), np.full(len(t), np.nan)
    lat = np.interp(t, ts, gps.lat[ok])
    lon = np.interp(t, ts, np.unwrap(gps.lon[ok]))
    h = np.interp(t, ts, gps.h[ok])
    before = (t < ts[0] - 1e-9) | (t > ts[-1] + 1e-9)
    lat[before] = lon[before] = h[before] = np.nan
    return lat, lon, h


def mag_reference(cfg_ref, log: Log):
    """r1 (3,) in tesla from the config: 3 numbers, or "log" = the log's metadata."""
    if isinstance(cfg_ref, str):
        ref = log.meta.get("mag_reference_ned")
        if ref is None:
            raise UsageError(f"{log.name}: [ogg] mag_reference = \"log\" but the log has no "
                             "mag_reference_ned metadata; give the NED field in tesla, e.g. "
                             "mag_reference = [18e-6, 0.0, 45e-6]")
        return np.asarray(ref, dtype=float)
    return np.asarray(cfg_ref, dtype=float)


def _unit_rows(x):
    n = np.linalg.norm(x, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return x / n


def error_quaternion(q_true, q_hat):
    """Q~ = Q_true (x) Q_hat^-1 (SPEC §6.3), with eta~ >= 0."""
    return rotation.quat_canonical(rotation.quat_multiply(q_true, rotation.quat_conjugate(q_hat)))


# --- runner -----------------------------------------------------------------------------------
def run_ogg(log: Log, cfg, init: InitialState, name: str, progress=None, _variant=None,
            jit: bool | None = None) -> Result:
    """Run the observer over ``log``. ``_variant`` ("flipped_sigma" | "printed_k1_vhat") is for tests
    only: it deliberately breaks the observer the way SPEC §6.1(c) says makes it diverge. ``jit``:
    None = the loop of :mod:`._ogg_kernel` compiled when numba is available (see :func:`.ekf.use_jit`:
    ``INSGPS_NO_JIT=1`` runs it as plain Python), False = the same loop as plain Python (slow;
    debugging), True = compiled (fails without numba)."""
    oc = cfg.ogg
    src = log.name
    if _variant not in VARIANTS:
        raise ValueError(f"unknown observer variant {_variant!r}")
    variant = VARIANTS[_variant]
    if log.mag is None or not len(log.mag.t):
        raise LogError(src, None, "the observer 'ogg' needs a magnetometer (its reference vector r1 is the magnetic "
                       "field) and this log has none; generate the log with a magnetometer (without --no-mag) "
                       "or run another estimator")
    gps = log.gps
    vok = None if gps is None or gps.vel is None else np.all(np.isfinite(gps.vel), axis=1)
    if vok is None or not np.any(vok):
        raise LogError(src, None, "the observer 'ogg' needs GPS velocity (it is the aiding signal of v_hat) and "
                       "this log has none; use a log with GPS velocity or run another estimator")
    mok = np.all(np.isfinite(log.mag.field), axis=1) & (np.linalg.norm(np.nan_to_num(log.mag.field), axis=1) > 0)
    if not np.any(mok):
        raise LogError(src, None, "the observer 'ogg' needs a magnetometer: every sample is empty or NaN")
    r1 = mag_reference(oc.mag_reference, log)
    r1n = float(np.linalg.norm(r1))
    if not r1n > 0:
        raise UsageError("[ogg] mag_reference must be a non-zero vector")
    r1 = tuple(float(x) for x in r1 / r1n)

    imu = log.imu
    dth_all, dv_all = imu.increments()
    k0 = int(np.searchsorted(imu.t, init.t - 1e-9))
    # the solution ends at the last GPS fix (with a velocity): beyond it the aiding and the
    # position would only be held (145 m of "error" in the last 0.47 s of the circle)
    t_last = float(gps.t[vok][-1])
    pok = np.isfinite(gps.lat) & np.isfinite(gps.lon)
    if pok.any():
        t_last = min(t_last, float(gps.t[pok][-1]))
    k1 = max(int(np.searchsorted(imu.t, t_last + 1e-9)), k0 + 1)
    t = imu.t[k0:k1]
    n = len(t)
    dts = np.diff(t, prepend=t[0] - imu.dt_nominal)
    own = imu.dtheta is not None and imu.dv is not None      # increments() returned the log's arrays
    bad = ~(dts > 0)
    rates = []
    for inc in (dth_all, dv_all):
        x = inc[k0:k1]
        # rate = increment / dt (0 where dt <= 0), into the temporary increments when they are ours:
        # no (N, 3) temporaries beside them (1 h: the observer's peak 822 -> 798 MB, measured)
        out = np.empty_like(x) if own else x
        with np.errstate(invalid="ignore", divide="ignore"):
            np.divide(x, dts[:, None], out=out)
        out[bad] = 0.0
        rates.append(out)
    w_rate, f_rate = rates
    del dth_all, dv_all, rates, inc, x, out

    interp = oc.velocity_interpolation
    v_gps = _to_epochs(gps.t[vok], gps.vel[vok], t, interp)
    b1 = _unit_rows(_to_epochs(log.mag.t[mok], log.mag.field[mok], t, interp))
    lat, lon, h = _gps_position(gps, t)
    # earth quantities along the GPS track (before the first fix: the first fix's)
    first = np.flatnonzero(np.isfinite(lat))
    lat0, h0 = (float(lat[first[0]]), float(h[first[0]])) if len(first) else (init.lat, init.h)
    lat_e = np.where(np.isfinite(lat), lat, lat0)
    h_e = np.where(np.isfinite(h), h, h0)
    gmag = earth.gravity(lat_e, h_e)
    ned = oc.earth_model == "ned"
    if ned:
        wie = earth.earth_rate_ned(lat_e)
        wen = earth.transport_rate_ned(lat_e, h_e, v_gps)
        w_in = wie + wen
        g_eff = earth.gravity_ned(lat_e, h_e) - np.cross(2.0 * wie + wen, v_gps)
        del wie, wen
    else:
        w_in = np.zeros((n, 3))
        g_eff = np.zeros((n, 3))
        g_eff[:, 2] = gmag

    # initial state: the --init attitude with the configured error (Euler angles added), v_hat(0)
    r0, p0, y0 = rotation.quat_to_euler(np.asarray(init.quat, float))
    ae = oc.initial_attitude_error
    q = tuple(float(x) for x in rotation.euler_to_quat(r0 + ae[0], p0 + ae[1], y0 + ae[2]))
    if oc.initial_velocity == "thesis":
        vh = (0.0, 1.0, 0.0)
    else:
        vh = tuple(float(x) for x in v_gps[0])

    quat = np.empty((n, 4))
    vel = np.empty((n, 3))
    vt_out = np.empty((n, 3))
    r2_out = np.empty((n, 3))
    sig_out = np.zeros(n)
    nsub = np.ones(n, dtype=np.int64)
    k1, g1, g2, a_max = oc.k1, oc.gamma1, oc.gamma2, oc.saturation
    unit = oc.normalization == "unit"
    if jit is None:
        from .ekf import use_jit

        jit = use_jit()
    diverged_at = _run(t, w_rate, f_rate, b1, v_gps, g_eff, w_in, gmag, dts, r1, k1, g1, g2, unit,
                       a_max, variant, q, vh, quat, vel, vt_out, r2_out, sig_out, nsub, progress, jit)
    if progress is not None:
        progress(n, n)
    del w_rate, f_rate, b1, v_gps, g_eff, w_in, gmag, lat_e, h_e

    extra = {"v_tilde": vt_out, "r2_hat": r2_out, "sigma_norm": sig_out, "substeps": nsub}
    note = (f"{init.note}; observer Q(0) = that attitude + error (roll, pitch, yaw) "
            f"{np.round(np.degrees(ae), 3).tolist()} deg, v_hat(0) = "
            f"{'[0, 1, 0] m/s (thesis)' if oc.initial_velocity == 'thesis' else 'GPS velocity'}")
    meta = {"init": init.method, "init_note": note, "earth_model": oc.earth_model, "normalization": oc.normalization,
            "k1": k1, "gamma1": g1, "gamma2": g2, "saturation": a_max, "velocity_interpolation": interp,
            "mag_reference_ned": [float(x) for x in r1], "initial_velocity": oc.initial_velocity,
            "initial_attitude_error_deg": np.degrees(ae).tolist(),
            "max_substeps": int(nsub.max()), "substepped_epochs": int((nsub > 1).sum()),
            "diverged_at": diverged_at, "variant": _variant or "correct",
            "position_estimated": False,
            "position_source": "GPS position interpolated to the IMU epochs (the observer estimates attitude only)",
            "velocity_source": "v_hat, the observer's auxiliary velocity (it tracks the GPS velocity)",
            "biases_estimated": False, "kernel": "numba" if jit else "python",
            "ends_at_last_fix_s": float(t[-1])}
    return Result(name=name, t=t, lat=lat, lon=lon, h=h, vel=vel, quat=quat, extra=extra, meta=meta)


_CHUNK = 1 << 16


def _run(t, w_rate, f_rate, b1, v_gps, g_eff, w_in, gmag, dts, r1, k1, g1, g2, unit, a_max, variant,
         q, vh, quat, vel, vt_out, r2_out, sig_out, nsub, progress, jit):
    """The loop of :mod:`._ogg_kernel` in chunks (progress between them), compiled or as plain Python.
    Writes the outputs in place and returns the time of the first non-finite step (None if none)."""
    from .. import _jit
    from . import _ogg_kernel as kn

    if jit and not _jit.kernel_compiler_available():
        raise RuntimeError("jit=True but numba is not importable")
    run_chunk = kn.run_chunk if jit else _jit.pure(kn.run_chunk)

    n = len(t)
    c = np.ascontiguousarray
    args = (c(w_rate, dtype=float), c(f_rate, dtype=float), c(b1, dtype=float), c(v_gps, dtype=float),
            c(g_eff, dtype=float), c(w_in, dtype=float), c(gmag, dtype=float), c(dts, dtype=float),
            np.array(r1, dtype=float), float(k1), float(g1), float(g2), bool(unit), float(a_max), int(variant))
    qs = np.array(q, dtype=float)
    vs = np.array(vh, dtype=float)
    k = 0
    while k < n:
        k_end = min(n, k + _CHUNK)
        bad = run_chunk(k, k_end, *args, qs, vs, quat, vel, vt_out, r2_out, sig_out, nsub)
        if bad >= 0:
            for a in (quat, vel, vt_out, r2_out, sig_out):
                a[bad:] = np.nan
            return float(t[bad])
        k = k_end
        if progress is not None and k < n:
            progress(k, n)
    return None


def truth_error(res: Result, truth) -> np.ndarray:
    """Q~ = Q_true (x) Q_hat^-1 (N, 4) at the observer's epochs against a truth (NaN outside its span):
    computed by the statistics stage, never by the observer (which does not see the truth)."""
    from ..metrics import truth_at

    m, tv = truth_at(truth, res.t)
    qt = np.full((len(res.t), 4), np.nan)
    if np.any(m):
        qt[m] = error_quaternion(tv["quat"], res.quat[m])
    return qt


def attitude_error_deg(res: Result) -> np.ndarray:
    """Rotation angle of Q~ [deg] per epoch (NaN without truth)."""
    qt = (res.extra or {}).get("q_tilde")
    if qt is None:
        return np.full(len(res.t), np.nan)
    return np.degrees(2.0 * np.arccos(np.clip(np.abs(qt[:, 0]), 0.0, 1.0)))
