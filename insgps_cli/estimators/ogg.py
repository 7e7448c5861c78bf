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

import dataclasses
import math
from dataclasses import dataclass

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
    """Run the observer over ``log``: :class:`ObserverRun` fed the whole log in chunks (progress between
    them). ``_variant`` ("flipped_sigma" | "printed_k1_vhat") is for tests only: it deliberately
    breaks the observer the way SPEC §6.1(c) says makes it diverge. ``jit``: None = the loop of
    :mod:`._ogg_kernel` compiled when numba is available (see :func:`.ekf.use_jit`: ``INSGPS_NO_JIT=1``
    runs it as plain Python), False = the same loop as plain Python (slow; debugging), True = compiled
    (fails without numba)."""
    from ..chunks import concat, iter_chunks, log_info

    run = ObserverRun(log_info(log), cfg, init, name, log.gps, log.mag, log.name, _variant=_variant, jit=jit)
    parts = []
    for chunk, _ in iter_chunks(log.with_(truth=None)):
        r = run.feed(chunk)
        if r is not None:
            parts.append(r)
        if progress is not None and not chunk.last and parts:
            progress(run.epochs, max(run.n_run, run.epochs))
    _, meta = run.finish()
    if progress is not None:
        progress(run.epochs, run.epochs)
    res = concat(parts, Result)
    return dataclasses.replace(res, meta={**res.meta, **meta})


def _unwrap_from(p, carry):
    """np.unwrap of a sequence continued from ``carry`` = (last raw value, the correction added to it)
    or None (its start): the same numbers as np.unwrap over the whole sequence (the corrections are
    accumulated in the same order). Returns (unwrapped, carry)."""
    p = np.asarray(p, dtype=float)
    if not len(p):
        return p, carry
    if carry is None:
        up = np.unwrap(p)
        return up, (float(p[-1]), float(up[-1] - p[-1]) if len(p) > 1 else 0.0)
    # np.unwrap's own steps on [last raw, p...]: its corrections, accumulated after the carried one
    q = np.concatenate([[carry[0]], p])
    dd = np.diff(q)
    ddmod = np.mod(dd + np.pi, 2 * np.pi) - np.pi
    np.copyto(ddmod, np.pi, where=(ddmod == -np.pi) & (dd > 0))
    ph = ddmod - dd
    np.copyto(ph, 0, where=np.abs(dd) < np.pi)
    corr = np.cumsum(np.concatenate([[carry[1]], ph]))[1:]
    up = p + corr
    return up, (float(p[-1]), float(corr[-1]))


class _Samples:
    """A time-ordered rolling window of samples (t and value arrays) of one aiding source: appended
    chunk by chunk, trimmed to the last sample at or before the next epoch still to be computed
    (what an interpolation or a hold at later epochs can need)."""

    def __init__(self):
        self.t = np.empty(0)
        self.x: dict = {}
        self.seen = 0

    def add(self, t, **cols):
        if not len(t):
            return
        self.seen += len(t)
        self.t = np.concatenate([self.t, t])
        for k, v in cols.items():
            v = np.asarray(v, dtype=float)
            self.x[k] = np.concatenate([self.x[k], v]) if k in self.x else v

    @property
    def last(self):
        return float(self.t[-1]) if len(self.t) else -math.inf

    def trim(self, t_next):
        i = max(int(np.searchsorted(self.t, t_next - 1e-3, "right")) - 1, 0)
        if i:
            self.t = self.t[i:]
            self.x = {k: v[i:] for k, v in self.x.items()}


class ObserverRun:
    """The observer over the log chunk by chunk (``insgps_cli.chunks``), with the numbers of one run
    over the whole log: an epoch's inputs are the GPS velocity, the magnetometer and the GPS position
    interpolated (or held) there, so an epoch is computed once the samples after it have arrived (or
    at the last chunk); the epochs before are held (at most until the next chunk, or until the
    first GPS position fix). Carried from chunk to chunk: Q_hat, v_hat, the inputs of the last epoch
    (step k-1 -> k uses them), the samples still needed for the interpolation, the longitude's
    unwrapping. ``gps``, ``mag``: the log's (the checks and the run's last epoch, the last fix, need
    the whole record); the chunks' own samples drive the run. :meth:`feed` returns the Result of the
    epochs done (None: none yet), :meth:`finish` (None, meta)."""

    def __init__(self, info, cfg, init: InitialState, name: str, gps, mag, src: str = "log", _variant=None,
                 jit: bool | None = None):
        oc = cfg.ogg
        if _variant not in VARIANTS:
            raise ValueError(f"unknown observer variant {_variant!r}")
        self.variant, self._variant = VARIANTS[_variant], _variant
        if mag is None or not len(mag.t):
            raise LogError(src, None, "the observer 'ogg' needs a magnetometer (its reference vector r1 is the magnetic "
                           "field) and this log has none; generate the log with a magnetometer (without --no-mag) "
                           "or run another estimator")
        vok = None if gps is None or gps.vel is None else np.all(np.isfinite(gps.vel), axis=1)
        if vok is None or not np.any(vok):
            raise LogError(src, None, "the observer 'ogg' needs GPS velocity (it is the aiding signal of v_hat) and "
                           "this log has none; use a log with GPS velocity or run another estimator")
        # in blocks: the whole record's temporaries (a copy and three norms) would be O(log)
        if not any(np.any(self._mag_ok(mag.field[a:a + 65536])) for a in range(0, len(mag.t), 65536)):
            raise LogError(src, None, "the observer 'ogg' needs a magnetometer: every sample is empty or NaN")
        r1 = mag_reference(oc.mag_reference, _MetaOnly(info.meta, src))
        r1n = float(np.linalg.norm(r1))
        if not r1n > 0:
            raise UsageError("[ogg] mag_reference must be a non-zero vector")
        self.r1 = tuple(float(x) for x in r1 / r1n)
        # the solution ends at the last GPS fix (with a velocity): beyond it the aiding and the
        # position would only be held (145 m of "error" in the last 0.47 s of the circle)
        t_last = float(gps.t[vok][-1])
        pok = np.isfinite(gps.lat) & np.isfinite(gps.lon)
        if pok.any():
            t_last = min(t_last, float(gps.t[pok][-1]))
        self.t_last = t_last
        self.info, self.oc, self.init, self.name = info, oc, init, name
        if jit is None:
            from .ekf import use_jit

            jit = use_jit()
        from .. import _jit
        from . import _ogg_kernel as kn

        if jit and not _jit.kernel_compiler_available():
            raise RuntimeError("jit=True but numba is not importable")
        self.jit = bool(jit)
        self.run_chunk = kn.run_chunk if jit else _jit.pure(kn.run_chunk)
        self.unit = oc.normalization == "unit"
        self.ned = oc.earth_model == "ned"
        self.interp = oc.velocity_interpolation
        # the initial state: the --init attitude with the configured error (Euler angles added)
        r0, p0, y0 = rotation.quat_to_euler(np.asarray(init.quat, float))
        ae = oc.initial_attitude_error
        self.qs = np.array(rotation.euler_to_quat(r0 + ae[0], p0 + ae[1], y0 + ae[2]), dtype=float)
        self.vs = None                  # v_hat: the GPS velocity at the first epoch, or the thesis' value
        self.vel_fix, self.pos_fix, self.mag_s = _Samples(), _Samples(), _Samples()
        self.lon_carry = None
        self.t_first_pos = None         # the first GPS position fix (NaN position before it)
        self.lat0 = None                # (lat, h) of the earth quantities before the first fix
        self.pend = None                # epochs not yet computed: t, w, f, dts
        self.prev_in = None             # the inputs of the last epoch computed (row 0 of the next call)
        self.imu_prev = None            # (t, gyro, accel) of the last IMU sample seen (increments)
        self.t_prev = None              # the last epoch taken into the run (its step's dt)
        self.started = self.done = False
        self.epochs = 0
        self.n_run = max(info.n_imu - 1, 1)
        self.max_sub, self.n_subbed = 1, 0
        self.diverged_at = None
        self.t_end = None

    @staticmethod
    def _mag_ok(field):
        return np.all(np.isfinite(field), axis=1) & (np.linalg.norm(np.nan_to_num(field), axis=1) > 0)

    def _take(self, chunk):
        gps, mag = chunk.gps, chunk.mag
        if gps is not None and len(gps.t):
            if gps.vel is not None:
                vok = np.all(np.isfinite(gps.vel), axis=1)
                self.vel_fix.add(gps.t[vok], vel=gps.vel[vok])
            ok = np.isfinite(gps.lat) & np.isfinite(gps.lon) & np.isfinite(gps.h)
            if ok.any():
                lon, self.lon_carry = _unwrap_from(gps.lon[ok], self.lon_carry)
                if self.t_first_pos is None:
                    self.t_first_pos = float(gps.t[ok][0])
                self.pos_fix.add(gps.t[ok], lat=gps.lat[ok], lon=lon, h=gps.h[ok])
        if mag is not None and len(mag.t):
            mok = self._mag_ok(mag.field)
            self.mag_s.add(mag.t[mok], field=mag.field[mok])

    def feed(self, chunk) -> Result | None:
        from ..chunks import increments

        imu = chunk.imu
        self._take(chunk)
        if self.done:                    # past the last fix: the held epochs only
            return self._compute(final=chunk.last)
        own = imu.dtheta is not None and imu.dv is not None
        dth, dvv = increments(imu, self.imu_prev, self.info.dt_nominal)
        self.imu_prev = (float(imu.t[-1]), imu.gyro[-1].copy(), imu.accel[-1].copy())
        a = 0 if self.started else int(np.searchsorted(imu.t, self.init.t - 1e-9))
        b = int(np.searchsorted(imu.t, self.t_last + 1e-9))
        if not self.started and a < len(imu.t):
            b = max(b, a + 1)            # the run has at least its first epoch
        if b > a:
            t = imu.t[a:b]
            t0 = (t[0] - self.info.dt_nominal) if self.t_prev is None else self.t_prev
            dts = np.diff(t, prepend=t0)
            bad = ~(dts > 0)
            rates = []
            for inc in (dth[a:b], dvv[a:b]):
                # rate = increment / dt (0 where dt <= 0)
                out = np.empty_like(inc) if own else inc
                with np.errstate(invalid="ignore", divide="ignore"):
                    np.divide(inc, dts[:, None], out=out)
                out[bad] = 0.0
                rates.append(out)
            self.started = True
            self.t_prev = float(t[-1])
            new = {"t": np.asarray(t, dtype=float), "w": rates[0], "f": rates[1], "dts": dts}
            self.pend = new if self.pend is None else {k: np.concatenate([self.pend[k], v]) for k, v in new.items()}
        if self.started and b < len(imu.t):
            self.done = True             # past the last fix: no epoch after this chunk's
        return self._compute(final=chunk.last)

    def _ready(self, final):
        """How many of the pending epochs can be computed now."""
        pend = self.pend
        if pend is None or not len(pend["t"]):
            return 0
        if final:
            return len(pend["t"])
        lim = min(self.vel_fix.last, self.mag_s.last, self.pos_fix.last) - 1e-6
        p = int(np.searchsorted(pend["t"], lim, "left"))
        if p and self.lat0 is None:
            # the earth quantities before the first fix use the position at the first epoch after it
            if self.t_first_pos is None or not np.any(pend["t"][:p] >= self.t_first_pos - 1e-9):
                return 0
        return p

    def _compute(self, final):
        p = self._ready(final)
        if not p:
            return None
        pend = self.pend
        t, w_rate, f_rate, dts = (pend[k][:p] for k in ("t", "w", "f", "dts"))
        self.pend = {k: v[p:] for k, v in pend.items()}
        n = len(t)
        interp = self.interp
        vf, ms, pf = self.vel_fix, self.mag_s, self.pos_fix
        v_gps = _to_epochs(vf.t, vf.x["vel"], t, interp)
        b1 = _unit_rows(_to_epochs(ms.t, ms.x["field"], t, interp))
        if len(pf.t):
            lat = np.interp(t, pf.t, pf.x["lat"])
            lon = np.interp(t, pf.t, pf.x["lon"])
            h = np.interp(t, pf.t, pf.x["h"])
            out = (t < self.t_first_pos - 1e-9) | (t > pf.last + 1e-9)
            lat[out] = lon[out] = h[out] = np.nan
        else:
            lat, lon, h = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
        if self.lat0 is None:
            first = np.flatnonzero(np.isfinite(lat))
            self.lat0 = (float(lat[first[0]]), float(h[first[0]])) if len(first) else (self.init.lat, self.init.h)
        lat0, h0 = self.lat0
        lat_e = np.where(np.isfinite(lat), lat, lat0)
        h_e = np.where(np.isfinite(h), h, h0)
        gmag = earth.gravity(lat_e, h_e)
        if self.ned:
            wie = earth.earth_rate_ned(lat_e)
            wen = earth.transport_rate_ned(lat_e, h_e, v_gps)
            w_in = wie + wen
            g_eff = earth.gravity_ned(lat_e, h_e) - np.cross(2.0 * wie + wen, v_gps)
        else:
            w_in = np.zeros((n, 3))
            g_eff = np.zeros((n, 3))
            g_eff[:, 2] = gmag
        oc = self.oc
        if self.vs is None:
            self.vs = np.array((0.0, 1.0, 0.0) if oc.initial_velocity == "thesis" else v_gps[0], dtype=float)
        inputs = {"w": w_rate, "f": f_rate, "b1": b1, "v": v_gps, "ge": g_eff, "wi": w_in, "gm": gmag, "dts": dts}
        first = self.prev_in is None
        if not first:
            inputs = {k: np.concatenate([self.prev_in[k], v]) for k, v in inputs.items()}
        self.prev_in = {k: v[-1:].copy() for k, v in inputs.items()}
        L = n + (0 if first else 1)
        quat, vel, vt_out, r2_out = (np.empty((L, 4)), np.empty((L, 3)), np.empty((L, 3)), np.empty((L, 3)))
        sig_out = np.zeros(L)
        nsub = np.ones(L, dtype=np.int64)
        k_beg = 0 if first else 1
        if self.diverged_at is None:
            c = np.ascontiguousarray
            bad = self.run_chunk(k_beg, L, *(c(inputs[k], dtype=float) for k in ("w", "f", "b1", "v", "ge", "wi",
                                                                                  "gm", "dts")),
                                 np.array(self.r1, dtype=float), float(oc.k1), float(oc.gamma1), float(oc.gamma2),
                                 bool(self.unit), float(oc.saturation), int(self.variant), self.qs, self.vs,
                                 quat, vel, vt_out, r2_out, sig_out, nsub)
        else:
            bad = k_beg
        if bad >= 0:
            for x in (quat, vel, vt_out, r2_out, sig_out):
                x[bad:] = np.nan
            if self.diverged_at is None:
                self.diverged_at = float(t[bad - k_beg])
        keep = slice(k_beg, L)
        nsub = nsub[keep]
        self.max_sub = max(self.max_sub, int(nsub.max()))
        self.n_subbed += int((nsub > 1).sum())
        self.epochs += n
        self.t_end = float(t[-1])
        for s in (vf, ms, pf):
            s.trim(float(self.pend["t"][0]) if len(self.pend["t"]) else self.t_end)
        extra = {"v_tilde": vt_out[keep], "r2_hat": r2_out[keep], "sigma_norm": sig_out[keep], "substeps": nsub}
        return Result(name=self.name, t=t, lat=lat, lon=lon, h=h, vel=vel[keep], quat=quat[keep], extra=extra,
                      meta={"init": self.init.method})

    def finish(self):
        """(None, meta): the observer has no innovations."""
        if self.pend is not None and len(self.pend["t"]):
            raise RuntimeError("ObserverRun.finish before the last chunk")
        oc, init = self.oc, self.init
        ae = oc.initial_attitude_error
        note = (f"{init.note}; observer Q(0) = that attitude + error (roll, pitch, yaw) "
                f"{np.round(np.degrees(ae), 3).tolist()} deg, v_hat(0) = "
                f"{'[0, 1, 0] m/s (thesis)' if oc.initial_velocity == 'thesis' else 'GPS velocity'}")
        meta = {"init": init.method, "init_note": note, "earth_model": oc.earth_model,
                "normalization": oc.normalization, "k1": oc.k1, "gamma1": oc.gamma1, "gamma2": oc.gamma2,
                "saturation": oc.saturation, "velocity_interpolation": self.interp,
                "mag_reference_ned": [float(x) for x in self.r1], "initial_velocity": oc.initial_velocity,
                "initial_attitude_error_deg": np.degrees(ae).tolist(),
                "max_substeps": self.max_sub, "substepped_epochs": self.n_subbed,
                "diverged_at": self.diverged_at, "variant": self._variant or "correct",
                "position_estimated": False,
                "position_source": "GPS position interpolated to the IMU epochs (the observer estimates attitude only)",
                "velocity_source": "v_hat, the observer's auxiliary velocity (it tracks the GPS velocity)",
                "biases_estimated": False, "kernel": "numba" if self.jit else "python",
                "ends_at_last_fix_s": self.t_end}
        return None, meta


@dataclass(frozen=True)
class _MetaOnly:
    """What mag_reference reads of a log: its metadata and name."""

    meta: dict
    name: str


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
