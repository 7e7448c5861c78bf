"""Numeric kernels of ``insgps score``: time alignment, interpolation, lever arm, error statistics.

Definitions are those of :mod:`insgps_cli.metrics` (so that scoring an export against the log's
truth gives replay's own summary): position error = D_R (p_solution - p_reference) in NED metres
at the reference point, velocity error = v_solution - v_reference (NED), attitude error = the
wrapped differences of the ZYX Euler angles of q_b^n; RMS and max(|e|) over the finite values.
Added here: the signed mean and the 50 % / 95 % percentiles of |e|.

Interpolation (between the two samples that bracket an epoch): position linear in the local NED
frame of the bracket's first sample with the D_R linearisation, which is exactly linear in lat,
lon (unwrapped) and h — the neglected curvature term is below d^2/R (1e-6 m for a 3 m step);
velocity linear; attitude by slerp (scipy Slerp). Epochs that coincide with a sample (within
1 ns) take the sample itself; brackets longer than ``max_gap`` are not interpolated across.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

from . import earth, rotation
from .errors import EXIT_DATA, InsgpsError, UsageError
from .io.reference import Reference, drop_nonfinite
from .metrics import kfgins_table2, position_error_ned, window_drift
from .timebase import WEEK_S, NS, common_base, convert_t0

#: epochs closer than this to a sample take the sample itself [s]
EXACT_TOL = 1e-9
#: default --max-gap: this many times the median step of the series being interpolated
GAP_FACTOR = 3.0


class ScoreError(InsgpsError):
    """Inputs that cannot be compared (no overlap, incompatible time scales, empty windows)."""

    exit_code = EXIT_DATA


# ------------------------------------------------------------------------------------------------
def clock_offset(sol: Reference, ref: Reference) -> tuple[str, float]:
    """(common time scale, seconds to add to the solution's clock to get the reference's clock)."""
    base = common_base(sol.time_base, ref.time_base)
    if base is None:
        raise ScoreError(f"{sol.source} is on the {sol.time_base!r} time scale and {ref.source} on the "
                         f"{ref.time_base!r} scale: their times cannot be compared")
    try:
        ts = convert_t0(sol.t0_ns, sol.time_base, base)
        tr = convert_t0(ref.t0_ns, ref.time_base, base)
    except ValueError as e:
        raise ScoreError(f"{sol.source} vs {ref.source}: {e}") from None
    d = int(ts) - int(tr)
    if base == "gps_sow":            # seconds of week: the nearest alignment modulo a week
        w = WEEK_S * NS
        d = (d + w // 2) % w - w // 2
    return base, d / NS


def median_step(t) -> float:
    d = np.diff(np.asarray(t, float))
    d = d[d > 0]
    return float(np.median(d)) if len(d) else float("nan")


def _with_lever_arm(sol: Reference, lever) -> Reference:
    """The solution moved from its point to the reference's point: p + C_b^n l, v + C_b^n (w_nb x l),
    w_nb^b from finite differences of the solution's attitude."""
    from dataclasses import replace

    if sol.quat is None:
        raise UsageError(f"--lever-arm needs the solution's attitude, and {sol.source} has none")
    l = np.asarray(lever, float)
    C = rotation.quat_to_dcm(sol.quat)
    dn = C @ l
    dlat, dlon, dh = earth.ned_increment_to_geodetic(sol.lat, sol.h, dn)
    out = replace(sol, lat=sol.lat + dlat, lon=sol.lon + dlon, h=sol.h + dh, notes=list(sol.notes))
    if sol.vel is not None:
        n = len(sol.t)
        w = np.zeros((n, 3))
        if n > 1:
            dq = rotation.quat_multiply(rotation.quat_conjugate(sol.quat[:-1]), sol.quat[1:])
            dt = np.diff(sol.t)
            with np.errstate(divide="ignore", invalid="ignore"):
                wi = rotation.quat_to_rotvec(dq) / dt[:, None]          # rate over each interval
            w[0], w[-1] = wi[0], wi[-1]
            if n > 2:
                w[1:-1] = 0.5 * (wi[:-1] + wi[1:])
        out.vel = sol.vel + np.einsum("nij,nj->ni", C, np.cross(w, l))
    return out


def interpolate(src: Reference, t, max_gap: float | None = None):
    """``src`` at times ``t`` (on src's clock). Returns (mask of usable t, {lat, lon, h, vel, quat,
    sigma_pos, sigma_vel, sigma_att} for t[mask], None where src has no such group)."""
    from scipy.spatial.transform import Rotation, Slerp

    st = src.t
    t = np.asarray(t, float)
    n = len(st)
    m = (t >= st[0] - EXACT_TOL) & (t <= st[-1] + EXACT_TOL)
    idx = np.flatnonzero(m)
    tt = np.clip(t[idx], st[0], st[-1])
    if n == 1:
        i = np.zeros(len(tt), dtype=np.int64)
        j = i
        frac = np.zeros(len(tt))
    else:
        i = np.clip(np.searchsorted(st, tt, side="right") - 1, 0, n - 2)
        j = i + 1
        step = st[j] - st[i]
        frac = (tt - st[i]) / step
        at_i = np.abs(tt - st[i]) <= EXACT_TOL
        at_j = np.abs(tt - st[j]) <= EXACT_TOL
        i = np.where(at_j & ~at_i, j, i)
        exact = at_i | at_j
        frac = np.where(exact, 0.0, frac)
        if max_gap is not None:
            ok = exact | (step <= max_gap)
            m[idx[~ok]] = False
            i, j, frac, tt = i[ok], j[ok], frac[ok], tt[ok]
    out = {}

    def lin(y):
        if y is None:
            return None
        y = np.asarray(y, float)
        f = frac if y.ndim == 1 else frac[:, None]
        return y[i] + f * (y[j] - y[i]) if len(i) else y[:0]

    out["lat"] = lin(src.lat)
    out["h"] = lin(src.h)
    dlon = rotation.wrap_angle(src.lon[j] - src.lon[i])
    out["lon"] = src.lon[i] + frac * dlon
    out["vel"] = lin(src.vel)
    for k in ("sigma_pos", "sigma_vel", "sigma_att"):
        out[k] = lin(getattr(src, k))
    q = None
    if src.quat is not None:
        q = src.quat[i].copy()
        mid = frac != 0.0
        if mid.any():
            slerp = Slerp(st, Rotation.from_quat(rotation.quat_to_xyzw(src.quat)))
            q[mid] = rotation.quat_from_xyzw(slerp(tt[mid]).as_quat())
    out["quat"] = q
    return m, out


@dataclass
class Comparison:
    """Errors (solution - reference) at the compared epochs, on the solution's clock."""

    t: np.ndarray                          # (n,) s, solution clock
    pos: np.ndarray                        # (n, 3) NED m
    vel: np.ndarray | None                 # (n, 3) m/s
    att: np.ndarray | None                 # (n, 3) rad, roll/pitch/yaw, wrapped
    sigma_pos: np.ndarray | None = None    # the solution's sigmas at those epochs
    sigma_vel: np.ndarray | None = None
    sigma_att: np.ndarray | None = None
    at: str = "solution"                   # whose epochs: "solution" | "reference"
    time_base: str = "relative"
    clock_offset_s: float = 0.0            # reference clock - solution clock (time offset included)
    max_gap_s: float | None = None
    overlap: tuple = ()                    # (first, last) compared epoch, solution clock
    notes: list = field(default_factory=list)


def compare(sol: Reference, ref: Reference, time_offset: float = 0.0, lever_arm=None, at: str = "auto",
            max_gap: float | None = None) -> Comparison:
    """Align ``sol`` and ``ref`` in time (common scale + ``time_offset`` added to the solution's
    times) and compute the errors on the overlap."""
    notes = []
    if lever_arm is not None and sol.quat is None:
        raise UsageError(f"--lever-arm needs the solution's attitude, and {sol.source} has none")
    base, d = clock_offset(sol, ref)
    shift = d + float(time_offset)          # u (reference clock) = s (solution clock) + shift
    ref = drop_nonfinite(ref, f"reference {ref.source}", strict=True)
    notes += [f"reference: {x}" for x in ref.notes]
    if lever_arm is not None and any(x != 0 for x in lever_arm):
        sol = _with_lever_arm(sol, lever_arm)
    if at == "auto":
        ms, mr = median_step(sol.t), median_step(ref.t)
        at = "reference" if (np.isfinite(ms) and np.isfinite(mr) and mr > 1.5 * ms) else "solution"
    if at == "solution":
        bad = ~(np.isfinite(sol.lat) & np.isfinite(sol.lon) & np.isfinite(sol.h))
        if bad.all():
            raise ScoreError(f"{sol.source}: no epoch with a finite position")
        if bad.any():
            notes.append(f"solution: {int(bad.sum())} of {len(sol.t)} epochs without a finite position (left out)")
        notes += [f"solution: {x}" for x in sol.notes]
        gap = max_gap if max_gap is not None else GAP_FACTOR * median_step(ref.t)
        m, r = interpolate(ref, sol.t + shift, gap if np.isfinite(gap) else None)
        s = {"lat": sol.lat[m], "lon": sol.lon[m], "h": sol.h[m], "vel": None if sol.vel is None else sol.vel[m],
             "quat": None if sol.quat is None else sol.quat[m]}
        for k in ("sigma_pos", "sigma_vel", "sigma_att"):
            v = getattr(sol, k)
            s[k] = None if v is None else v[m]
        t = sol.t[m]
    elif at == "reference":
        sol = drop_nonfinite(sol, f"solution {sol.source}", strict=True)
        notes += [f"solution: {x}" for x in sol.notes]
        gap = max_gap if max_gap is not None else GAP_FACTOR * median_step(sol.t)
        m, s = interpolate(sol, ref.t - shift, gap if np.isfinite(gap) else None)
        r = {"lat": ref.lat[m], "lon": ref.lon[m], "h": ref.h[m], "vel": None if ref.vel is None else ref.vel[m],
             "quat": None if ref.quat is None else ref.quat[m]}
        t = ref.t[m] - shift
    else:
        raise UsageError(f"--at: {at!r} is not one of auto, solution, reference")
    if not len(t):
        a, b = sol.t + shift, ref.t
        spans_meet = a[0] <= b[-1] and b[0] <= a[-1]
        what = "no overlap in time" if not spans_meet else "no comparable epoch"
        raise ScoreError(
            f"{what} between {sol.source} ({_span(a)}) and {ref.source} ({_span(b)}) on the {base} scale"
            f"{' (reference clock)' if base != 'relative' else ''}"
            + (f" with --time-offset {time_offset:g}" if time_offset else "")
            + (f": gaps longer than {gap:g} s are not interpolated across (--max-gap)" if spans_meet else ""))
    pos = position_error_ned(s["lat"], s["lon"], s["h"], r["lat"], r["lon"], r["h"])
    vel = s["vel"] - r["vel"] if (s["vel"] is not None and r["vel"] is not None) else None
    att = None
    if s["quat"] is not None and r["quat"] is not None:
        r_e, p_e, y_e = rotation.quat_to_euler(s["quat"])
        r_t, p_t, y_t = rotation.quat_to_euler(r["quat"])
        att = np.stack([rotation.wrap_angle(r_e - r_t), rotation.wrap_angle(p_e - p_t),
                        rotation.wrap_angle(y_e - y_t)], -1)
    if vel is None:
        notes.append(f"velocity not scored ({'solution' if s['vel'] is None else 'reference'} has none)")
    if att is None:
        notes.append(f"attitude not scored ({'solution' if s['quat'] is None else 'reference'} has none)")
    return Comparison(t=t, pos=pos, vel=vel, att=att, sigma_pos=s.get("sigma_pos"), sigma_vel=s.get("sigma_vel"),
                      sigma_att=s.get("sigma_att"), at=at, time_base=base, clock_offset_s=shift,
                      max_gap_s=float(gap) if np.isfinite(gap) else None, overlap=(float(t[0]), float(t[-1])),
                      notes=notes)


def _span(t) -> str:
    return f"{t[0]:.3f} to {t[-1]:.3f} s" if len(t) else "empty"


# ------------------------------------------------------------------------------------------------
def window_mask(t, t_from=None, t_to=None, windows=None) -> np.ndarray:
    """Epochs in [t_from, t_to] and, when ``windows`` is given, inside one of the [start, end) windows."""
    t = np.asarray(t, float)
    m = np.ones(len(t), dtype=bool)
    if t_from is not None:
        m &= t >= t_from
    if t_to is not None:
        m &= t <= t_to
    if windows is not None:
        w = np.zeros(len(t), dtype=bool)
        for a, b in windows:
            w |= (t >= a) & (t < b)
        m &= w
    return m


def stats(x) -> dict:
    """RMS, signed mean, max |x|, 50 % and 95 % percentiles of |x|, count, over the finite values
    (RMS and max exactly as :func:`insgps_cli.metrics._stats`)."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if not len(x):
        nan = float("nan")
        return {"rms": nan, "mean": nan, "max": nan, "p50": nan, "p95": nan, "n": 0}
    a = np.abs(x)
    p50, p95 = np.percentile(a, [50.0, 95.0])
    return {"rms": float(np.sqrt(np.mean(x ** 2))), "mean": float(np.mean(x)), "max": float(np.max(a)),
            "p50": float(p50), "p95": float(p95), "n": int(len(x))}


def error_stats(c: Comparison, mask=None) -> dict:
    """The ``errors`` block: position_m {N, E, D, horizontal, 3d}, velocity_mps {N, E, D},
    attitude_deg {roll, pitch, yaw} (keys as in replay's summary)."""
    sel = (lambda a: a) if mask is None else (lambda a: a[mask])  # noqa: E731
    pos = sel(c.pos)
    out = {"position_m": {a: stats(pos[:, i]) for i, a in enumerate("NED")}}
    out["position_m"]["horizontal"] = stats(np.hypot(pos[:, 0], pos[:, 1]))
    out["position_m"]["3d"] = stats(np.linalg.norm(pos, axis=1))
    if c.vel is not None:
        v = sel(c.vel)
        out["velocity_mps"] = {a: stats(v[:, i]) for i, a in enumerate("NED")}
        out["velocity_mps"]["horizontal"] = stats(np.hypot(v[:, 0], v[:, 1]))
        out["velocity_mps"]["3d"] = stats(np.linalg.norm(v, axis=1))
    if c.att is not None:
        att = sel(c.att) * np.degrees(1.0)
        out["attitude_deg"] = {a: stats(att[:, i]) for i, a in enumerate(("roll", "pitch", "yaw"))}
    return out


def error_over_sigma(c: Comparison, mask=None) -> dict:
    """sqrt(mean((e / sigma)^2)) per axis, where the solution has sigmas (as replay's rms_error_over_sigma)."""
    sel = (lambda a: a) if mask is None else (lambda a: a[mask])  # noqa: E731
    z = {}
    for key, e, s in (("position", c.pos, c.sigma_pos), ("velocity", c.vel, c.sigma_vel),
                      ("attitude", c.att, c.sigma_att)):
        if e is not None and s is not None:
            with np.errstate(divide="ignore", invalid="ignore"):
                r = (sel(e) / sel(s)) ** 2
            r = np.where(np.isfinite(r), r, np.nan)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)     # an axis without any finite ratio
                z[key] = np.sqrt(np.nanmean(r, axis=0)).round(4).tolist()
    return z


def outage_table(c: Comparison, windows) -> dict:
    """Per outage window [a, b) (:func:`metrics.window_drift`): epochs, max |N|, |E|, horizontal,
    height, 3-D (and attitude) error, the RMS horizontal error inside it; and the KF-GINS Table 2
    statistic over the windows (:func:`metrics.kfgins_table2`)."""
    rows = window_drift(c.t, c.pos, windows, c.att)
    hor = np.hypot(c.pos[:, 0], c.pos[:, 1])
    for r in rows:
        i0, i1 = np.searchsorted(c.t, r["start"], "left"), np.searchsorted(c.t, r["end"], "left")
        h = hor[i0:i1]
        h = h[np.isfinite(h)]
        r["rms_horizontal"] = float(np.sqrt(np.mean(h ** 2)))
    return {"windows": rows, "kfgins_table2": kfgins_table2(rows)}
