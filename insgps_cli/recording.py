"""The Rerun recording (.rrd) writer, its default blueprint, and read-back helpers for tests.

Entity layout (time index ``time`` = int64 ns since the log start, i.e. round(t * 1e9) of the Log's
float seconds; only ``send_columns`` is used for time series, styles are static). Series that share
a plot and a time base share one entity (one row per epoch holds all of them): Rerun stores about
28 bytes per row besides the values, so on one hour this halves the file against one entity per
line.

* ``/position/{north,east,down}``, ``/velocity/{north,east,down}`` (NED m relative to the reference
  point: first truth sample, else first GPS fix, else the first epoch of the first estimator; m/s),
  ``/attitude/{roll,pitch,yaw}`` (deg, yaw wrapped to (-180, 180]), ``/bias/accel/{x,y,z}`` (m/s^2)
  and ``/bias/gyro/{x,y,z}`` (deg/h): one series per source, in the order truth, then the
  estimators, for every source on the same time stamps as the first (truth when there is one);
  a source on other stamps is its own entity ``<plot>/<source>`` (GPS fixes always:
  ``/position/north/gps`` ..., as points, the fixes without that component left out);
* ``/error/<est>/{position,velocity,attitude,bias/accel,bias/gyro}``: one entity per estimator and
  group; for axis j the series 3j, 3j+1, 3j+2 are ``[error, +3σ, −3σ]`` (m, m/s, deg, m/s^2,
  deg/h), without a σ series j is the error alone. Each error view shows one axis through a
  ``visible_series`` override (:func:`series_mask`);
* ``/innovation/<est>/{pos_n,pos_e,pos_d,vel_n,vel_e,vel_d}``: ``[ν, +3√S, −3√S]`` at the fixes
  where the component exists; ``/innovation/<est>/nis``: ``[NIS, χ²(2.5 %, dof), χ²(97.5 %, dof)]``;
  ``/innovation/<est>/rejected``: NIS of the fixes the gate rejected (points);
* ``/aiding/<est>/<source>/{component,nis,rejected}`` for every aiding source (nhc, zupt, zaru,
  odometer; :func:`_write_aiding`), ``/aiding/<est>/odometer/scale``, ``/aiding/<est>/still``;
* ``/nees/<est>``: ``[NEES, lower, upper]`` (or NEES alone without bounds);
* ``/attitude_error/{roll,pitch,yaw}``: the Euler-angle error of every estimator (deg), one series
  each, grouped like the value plots (an estimator on other stamps: ``/attitude_error/<angle>/<est>``),
  for the "Attitude comparison" tab;
* ``/ogg/<est>/v_tilde`` ``[n, e, d]`` (m/s), ``/ogg/<est>/r2_hat`` ``[n, e, d]`` (m/s², apparent
  acceleration), ``/ogg/<est>/sigma`` (|σ|, rad/s), and with truth ``/ogg/<est>/eta_tilde`` (η̃ of
  Q̃ = Q·Q̂⁻¹, η̃ ≥ 0) and ``/ogg/<est>/q_tilde`` ``[q̃1, q̃2, q̃3]``: the attitude observer's series;
* ``/map/truth``, ``/map/gps``, ``/map/<est>`` static tracks (GeoLineStrings / GeoPoints, degrees),
  ``/map/<est>/marker`` a moving GeoPoints marker;
* ``/world`` (ViewCoordinates.FRD: X north, Y east, Z down), ``/world/truth_path``, ``/world/gps``,
  ``/world/<est>/path`` static, ``/world/<est>/body`` Transform3D columns (translation NED,
  quaternion xyzw of C_b^n) with ``/world/<est>/body/{box,axes}`` static. The two moving markers
  (``/map/<est>/marker``, ``/world/<est>/body``) are written at <= min(10 Hz, max_rate_hz).

* ``/held_back/position/{north,east,down}``, ``/map/held_back``, ``/world/held_back``: the GPS fixes
  ``--gnss-outage`` held back (points), shown in the position, map and 3-D views;
  ``/outage/<est>/{horizontal,height}``: the estimator's error in each outage window against the
  truth (or, without one, against the held-back fixes), points at the epochs inside the windows;
* ``/bias_sigma/{accel,gyro}/{x,y,z}/<est>``: ``[estimate + 3σ, estimate − 3σ]`` of each bias
  estimate, shown in the bias views;
* ``/legend``: a Markdown TextDocument naming the colours of the map and 3-D views.

Display only: yaw in ``/attitude/yaw`` is unwrapped (continuous across ±180 deg, each source
shifted by whole turns to start within 180 deg of the first source); the errors stay wrapped.

Grouping by plot, not by source, keeps each plot's legend to one entry per source; a view that
hides series of an entity still lists them (dimmed) in its legend, so that is used only where the
legend is off (errors, observer).
"""

from __future__ import annotations

import math
import os
import re
import time as _time
from pathlib import Path
from typing import Any

import numpy as np

from . import earth, heap, rotation
from .local_frame import display_origin as _reference, to_local_ned as _ned

__all__ = ["write_recording", "make_blueprint", "read_scalar_series", "read_component",
           "read_properties", "estimator_colors", "entity_name"]

RAD2DEG = 180.0 / math.pi
RADS2DEGH = RAD2DEG * 3600.0          # rad/s -> deg/h

TRUTH_COLOR = [200, 200, 200]
GPS_COLOR = [0, 170, 0]
SIGMA_COLOR = [255, 90, 90, 150]      # ±3σ / ±3√S lines: semi-transparent red
BOUND_COLOR = [255, 200, 40, 170]     # χ² bounds: semi-transparent amber
REJECT_COLOR = [255, 40, 40]
HELD_COLOR = [255, 50, 50]            # fixes held back by --gnss-outage (red: not the palette's orange)
#: what the legend calls the palette colours (plain words: the viewer's only font, Inter, has no
#: emoji, and a glyph it lacks makes the viewer panic, "No glyph for U+1F7E9", seen headless)
PALETTE_NAMES = ["blue", "orange", "magenta", "cyan", "violet", "yellow", "brown", "pink"]
PALETTE = [
    [30, 120, 255],    # blue
    [255, 150, 30],    # orange
    [220, 60, 200],    # magenta
    [0, 200, 200],     # cyan
    [150, 110, 255],   # violet
    [230, 220, 50],    # yellow
    [140, 90, 40],     # brown
    [255, 110, 150],   # pink
]

NED_AXES = (("north", "n"), ("east", "e"), ("down", "d"))
ATT_AXES = ("roll", "pitch", "yaw")
XYZ = ("x", "y", "z")
MARKER_RATE_HZ = 10.0                 # moving map marker and 3D body pose (display only)
#: rows per send_columns call of a time series: the SDK encodes (and LZ4-compresses) smaller chunks
#: faster; on 1 h (180k display rows per entity) 16k-row blocks wrote the same file in 2.7-3.0 s
#: against 3.1-3.3 s for one call per entity (4 interleaved runs each; 32k: 2.6-3.5 s, 4k: 3.1 s)
SEND_ROWS = 16384
#: marker size of the GPS fixes in the value plots: small, so that the lines stay visible under them
GPS_MARKER = 1.5
INNOV_NAMES = ("pos_n", "pos_e", "pos_d", "vel_n", "vel_e", "vel_d")


def entity_name(name: str) -> str:
    """An estimator name as one entity path part (letters, digits, '_', '-', '.')."""
    s = re.sub(r"[^A-Za-z0-9_.\-]", "_", str(name))
    return s or "_"


def estimator_colors(names) -> dict[str, list[int]]:
    return {n: PALETTE[i % len(PALETTE)] for i, n in enumerate(names)}


def _ns(t) -> np.ndarray:
    return np.round(np.asarray(t, dtype=np.float64) * 1e9).astype(np.int64)


def _stride(t, max_rate_hz) -> int:
    """Index stride that brings the series' median rate down to <= max_rate_hz (None: 1)."""
    if max_rate_hz is None or t is None or len(t) < 2:
        return 1
    if max_rate_hz <= 0:
        raise ValueError(f"max_rate_hz must be positive, not {max_rate_hz}")
    dt = float(np.median(np.diff(np.asarray(t, dtype=float))))
    if not np.isfinite(dt) or dt <= 0:
        return 1
    return max(1, int(math.ceil((1.0 / dt) / max_rate_hz - 1e-9)))


def _get(obj, name):
    v = getattr(obj, name, None)
    return None if v is None else v


def _arr(v, ncols=None):
    if v is None:
        return None
    a = np.asarray(v, dtype=np.float64)
    if ncols is not None and (a.ndim != 2 or a.shape[1] < ncols):
        return None
    return a


class _Writer:
    def __init__(self, rec, max_rate_hz):
        import rerun as rr
        self.rr = rr
        self.rec = rec
        self.max_rate_hz = max_rate_hz
        self.entities: set[str] = set()
        self.rows = 0
        self.scalars = 0
        self.series: dict[str, int] = {}
        self._time_columns: dict = {}
        self.pending: dict[str, list] = {}

    # -- static ------------------------------------------------------------------------------
    def static(self, path, *archetypes):
        for a in archetypes:
            self.rec.log(path, a, static=True)
        self.entities.add(path)

    def lines(self, path, names, colors, widths=None):
        names = list(names)
        if widths is None:
            widths = [1.5] * len(names)
        self.static(path, self.rr.SeriesLines(colors=colors, names=names, widths=widths))

    def points(self, path, names, colors, markers="cross", sizes=4.0):
        self.static(path, self.rr.SeriesPoints(colors=colors, names=list(names), markers=markers,
                                               marker_sizes=sizes))

    # -- temporal ----------------------------------------------------------------------------
    def time_column(self, t_ns):
        """The "time" index column; the same stamps (truth, every estimator and its errors share
        them) are converted to Arrow once."""
        t_ns = np.ascontiguousarray(t_ns, np.int64)
        key = (len(t_ns), int(t_ns[0]), int(t_ns[-1])) if len(t_ns) else (0, 0, 0)
        hit = self._time_columns.get(key)
        if hit is not None and np.array_equal(hit[0], t_ns):
            return hit[1]
        if len(self._time_columns) >= 128:
            self._time_columns.clear()
        col = self.rr.TimeColumn("time", duration=t_ns.astype("timedelta64[ns]"))
        self._time_columns[key] = (t_ns, col)
        return col

    def scalars_(self, path, t_ns, values):
        """send_columns of Scalars; values (N,) or (N, k). Returns the number of rows."""
        v = np.ascontiguousarray(values, dtype=np.float64)
        if v.ndim == 1:
            v = v[:, None]
        if len(t_ns) == 0:
            return 0
        for a in range(0, len(t_ns), SEND_ROWS):
            self.rec.send_columns(path, indexes=[self.time_column(t_ns[a:a + SEND_ROWS])],
                                  columns=self.rr.Scalars.columns(scalars=v[a:a + SEND_ROWS]))
        self.entities.add(path)
        self.rows += len(t_ns)
        self.scalars += v.size
        self.series[path] = v.shape[1]
        return len(t_ns)

    def flush(self):
        """Wait until what was sent is encoded and written: bounds the SDK's queue (on 1 h at
        200 Hz the queued chunks otherwise add ~400 MB to the peak memory)."""
        self.rec.flush()
        heap.trim()

    def decimate(self, t, *arrays):
        """(t_ns, *arrays) strided for display; arrays may be None."""
        s = _stride(t, self.max_rate_hz)
        t = np.asarray(t, dtype=float)
        out = [_ns(t[::s])]
        for a in arrays:
            out.append(None if a is None else np.asarray(a)[::s])
        return out


def _strided_copy(obj, s: int, n: int, skip=(), **extra_fields):
    """dataclasses.replace of ``obj`` with every ndarray field of length n strided by s (``skip``:
    field-name prefixes kept as they are); a dict field's arrays of length n are strided too."""
    import dataclasses

    def st(v):
        return np.ascontiguousarray(v[::s]) if isinstance(v, np.ndarray) and v.ndim >= 1 and len(v) == n else v

    kw = {}
    for f in dataclasses.fields(obj):
        if f.name.startswith(tuple(skip)):
            continue
        v = getattr(obj, f.name)
        if isinstance(v, dict):
            kw[f.name] = {k: st(x) for k, x in v.items()}
        else:
            c = st(v)                      # once: the copy is the work (a second call copied again)
            if c is not v:
                kw[f.name] = c
    return dataclasses.replace(obj, **kw, **extra_fields)


def decimate_errors(es, max_rate_hz):
    """A copy of the error series ``es`` (metrics.ErrorSeries) with its full-rate series strided
    exactly as :func:`write_recording` strides them for display, so that the caller can drop the
    full-rate series once its statistics are computed. The NEES series (at the update epochs) are
    kept as they are (they have their own stride). ``es`` itself when nothing would be strided."""
    import dataclasses

    t = None if es is None else _get(es, "t")
    if t is None or not len(t) or getattr(es, "display_strided", False) or not dataclasses.is_dataclass(es):
        return es
    s = _stride(t, max_rate_hz)
    if s == 1:
        return es
    return _strided_copy(es, s, len(t), skip=("nees",), display_strided=True)


def decimate_result(res, max_rate_hz):
    """A copy of an estimator Result with its per-epoch series strided for display exactly as
    :func:`write_recording` would stride them (``extra`` series too; innovations, at the fix
    epochs, kept), so that the caller keeps only what the recording shows once the full-rate
    statistics are done. The recording then finds nothing left to stride."""
    import dataclasses

    t = getattr(res, "t", None)
    if t is None or len(t) < 2 or not dataclasses.is_dataclass(res):
        return res
    s = _stride(t, max_rate_hz)
    if s == 1:
        return res
    return _strided_copy(res, s, len(t))


def decimate_log(log, max_rate_hz):
    """What the recording needs of ``log``, for the caller to drop the rest once the estimators
    and their statistics are done: the truth strided for display exactly as
    :func:`write_recording` strides it (the recording then finds nothing left to stride), GPS
    and metadata as they are, no IMU or magnetometer samples (the recording shows neither). On
    1 h at 200 Hz this frees 125 MB before the recording's own peak."""
    import dataclasses

    truth = getattr(log, "truth", None)
    if truth is not None and len(truth.t) >= 2 and dataclasses.is_dataclass(truth):
        s = _stride(truth.t, max_rate_hz)
        if s > 1:
            truth = _strided_copy(truth, s, len(truth.t))
    return log.with_(imu=None, mag=None, truth=truth)


def _err_stride(es, max_rate_hz) -> int:
    return 1 if getattr(es, "display_strided", False) else _stride(es.t, max_rate_hz)


# --------------------------------------------------------------------------------------------
def _euler_deg(q):
    q = np.ascontiguousarray(q, dtype=float)
    from .estimators.ekf import use_jit

    if use_jit() and q.ndim == 2 and q.shape[1] == 4:
        from ._metrics_kernel import euler_rows

        out = np.empty((len(q), 3))
        euler_rows(q, out)
        out *= RAD2DEG
        return out
    r, p, y = rotation.quat_to_euler(q)
    return np.column_stack([r, p, rotation.wrap_angle(y)]) * RAD2DEG


def _wrapped(a):
    """rotation.wrap_angle, skipped when every angle is already inside (-π, π] (the error series
    of metrics are)."""
    a = np.asarray(a, dtype=float)
    if a.size and np.nanmax(a) <= np.pi and np.nanmin(a) > -np.pi:
        return a
    return rotation.wrap_angle(a)


def _latlon_deg(lat, lon):
    return np.column_stack([np.asarray(lat, float) * RAD2DEG,
                            np.asarray(rotation.wrap_angle(np.asarray(lon, float)), float) * RAD2DEG])


def _body_scale(extent_m):
    """Display scale of the vehicle box: life-size (4 x 2 x 1 m) up to a 200 m run, then 1% of it."""
    return float(np.clip(extent_m / 200.0, 1.0, 200.0))


def _track_stride(n, max_vertices=5000):
    return max(1, int(math.ceil(n / max_vertices)))


#: axis labels of the three series of each grouped entity (series names and view titles)
AXIS_LABELS = {"position": ("N", "E", "D"), "velocity": ("N", "E", "D"), "attitude": ATT_AXES,
               "bias/accel": XYZ, "bias/gyro": XYZ}
#: axis parts of the per-axis value plots (``/position/north`` ...)
AXIS_PATHS = {"position": tuple(a for a, _ in NED_AXES), "velocity": tuple(a for a, _ in NED_AXES),
              "attitude": ATT_AXES, "bias/accel": XYZ, "bias/gyro": XYZ, "attitude_error": ATT_AXES}


def _values(w, group, src, label, color, t_ns, v3, width=1.5, points=False):
    """Queue one source's three axes of a value group for :func:`_emit_values`."""
    w.pending.setdefault(group, []).append((src, label, color, width, points, t_ns, np.asarray(v3, float)))


def _emit_values(w):
    """One plot per group and axis (``/position/north``, ...). The sources on the same time stamps
    as the first line source (truth when there is one) are one entity at the plot's path with one
    series per source, in the order queued; every other source (GPS, always as points; an
    estimator on other stamps) is its own entity ``<plot>/<source>``. Non-finite values of a
    points source are left out per axis."""
    for group, srcs in w.pending.items():
        if group == "attitude":
            srcs = _unwrap_yaw(srcs)
        lines = [x for x in srcs if not x[4]]
        base = lines[0][5] if lines else None
        shared = [x for x in lines if x[5] is base or np.array_equal(x[5], base)]
        alone = [x for x in srcs if not any(x is y for y in shared)]
        for j, ax in enumerate(AXIS_PATHS[group]):
            plot = f"/{group}/{ax}"
            if shared:
                w.lines(plot, [x[1] for x in shared], [x[2] for x in shared], [x[3] for x in shared])
                v = np.empty((len(base), len(shared)))
                for i, x in enumerate(shared):
                    v[:, i] = x[6][:, j]
                w.scalars_(plot, base, v)
            for src, label, color, width, points, t_ns, v3 in alone:
                path = f"{plot}/{src}"
                col = v3[:, j]
                if points:
                    ok = np.isfinite(col)
                    if not ok.any():
                        continue
                    w.points(path, [label], [color], sizes=GPS_MARKER)
                    w.scalars_(path, t_ns[ok], col[ok])
                else:
                    w.lines(path, [label], [color], [width])
                    w.scalars_(path, t_ns, col)
    w.pending.clear()


def _unwrap_yaw(srcs):
    """The attitude sources with yaw (column 2, deg) unwrapped for display: continuous across ±180,
    each source shifted by whole turns so that it starts within 180 deg of the first source."""
    out, first = [], None
    for src, label, color, width, points, t_ns, v3 in srcs:
        v = np.array(v3, dtype=float)
        y = v[:, 2]
        ok = np.isfinite(y)
        if ok.any():
            y[ok] = np.degrees(np.unwrap(np.radians(y[ok])))
            y0 = float(y[ok][0])
            if first is None:
                first = y0
            else:
                y[ok] -= 360.0 * round((y0 - first) / 360.0)
        out.append((src, label, color, width, points, t_ns, v))
    return out


def series_mask(n_series: int, j: int, per_axis: int = 1) -> list[bool]:
    """visible_series of a grouped entity in the view of axis ``j``: the ``per_axis`` series
    j*per_axis ... (j+1)*per_axis - 1 (values: 1 of 3; error with ±3σ: 3 of 9)."""
    return [j * per_axis <= i < (j + 1) * per_axis for i in range(n_series)]


def _write_gap_events(w: _Writer, results):
    """The IMU gaps the estimators restarted after (Result.meta["imu_gaps"], estimators/gaps.py):
    one text event per gap and estimator at the gap's start on /events/imu_gaps."""
    rows = []
    for r in results:
        for g in (getattr(r, "meta", None) or {}).get("imu_gaps") or ():
            rt = g.get("restart_t")
            rows.append((float(g["start"]), f"{r.name}: IMU gap {g['start']:.3f}-{g['end']:.3f} s "
                         f"({g['length_s']:.3f} s, longer than [filter] max_imu_gap): "
                         + (f"restarted at the GPS fix of t={rt:.3f} s" if rt is not None else
                            "no fix to restart from in the next piece")))
    if not rows:
        return
    rows.sort()
    t_ns = np.array([round(t * 1e9) for t, _ in rows], dtype=np.int64)
    w.rec.send_columns("/events/imu_gaps", indexes=[w.time_column(t_ns)],
                       columns=w.rr.TextLog.columns(text=[x for _, x in rows], level=["WARN"] * len(rows)))
    w.entities.add("/events/imu_gaps")


def _write_all(w: _Writer, log, results, errors, colors, outages=None):
    rr = w.rr
    ref = _reference(log, results)
    truth = getattr(log, "truth", None)
    gps = getattr(log, "gps", None)
    est = [(entity_name(r.name), r) for r in results]

    # ---- truth ---------------------------------------------------------------------------------
    if truth is not None and len(truth.t):
        t_ns, lat, lon, h, vel, q = w.decimate(truth.t, truth.lat, truth.lon, truth.h, truth.vel, truth.quat)
        ned = _ned(lat, lon, h, ref)
        _values(w, "position", "truth", "truth", TRUTH_COLOR, t_ns, ned, 1.0)
        _values(w, "velocity", "truth", "truth", TRUTH_COLOR, t_ns, vel, 1.0)
        _values(w, "attitude", "truth", "truth", TRUTH_COLOR, t_ns, _euler_deg(q), 1.0)
        for kind, field, scale in (("accel", "bias_accel", 1.0), ("gyro", "bias_gyro", RADS2DEGH)):
            b = _arr(getattr(truth, field, None), 3)
            if b is None:
                continue
            b = b[:: _stride(truth.t, w.max_rate_hz)] * scale
            _values(w, f"bias/{kind}", "truth", "truth", TRUTH_COLOR, t_ns, b, 1.0)
        # map + 3D (static, decimated to a bounded vertex count)
        k = _track_stride(len(truth.t))
        w.static("/map/truth", rr.GeoLineStrings(lat_lon=[_latlon_deg(truth.lat[::k], truth.lon[::k])],
                                                 radii=rr.Radius.ui_points(1.5), colors=[TRUTH_COLOR]))
        ned_full = _ned(truth.lat[::k], truth.lon[::k], truth.h[::k], ref)
        w.static("/world/truth_path", rr.LineStrips3D([ned_full.astype(np.float32)], colors=[TRUTH_COLOR],
                                                      radii=rr.Radius.ui_points(1.0)))

    # ---- GPS -------------------------------------------------------------------------------------
    if gps is not None and len(gps.t):
        t_ns, lat, lon, h = w.decimate(gps.t, gps.lat, gps.lon, gps.h)
        ned = _ned(lat, lon, h, ref)
        _values(w, "position", "gps", "GPS", GPS_COLOR, t_ns, ned, points=True)   # small markers (GPS_MARKER)
        gv = _arr(getattr(gps, "vel", None), 3)
        if gv is not None:
            gv = gv[:: _stride(gps.t, w.max_rate_hz)]
            _values(w, "velocity", "gps", "GPS", GPS_COLOR, t_ns, gv, points=True)
        k = _track_stride(len(gps.t), 20000)
        w.static("/map/gps", rr.GeoPoints(lat_lon=_latlon_deg(gps.lat[::k], gps.lon[::k]),
                                          radii=rr.Radius.ui_points(1.5), colors=[GPS_COLOR]))
        ned_all = _ned(gps.lat[::k], gps.lon[::k], gps.h[::k], ref)
        w.static("/world/gps", rr.Points3D(ned_all.astype(np.float32), colors=[GPS_COLOR],
                                           radii=rr.Radius.ui_points(1.5)))

    # ---- estimators ----------------------------------------------------------------------------
    w.static("/world", rr.ViewCoordinates.FRD)
    ned_extent = 0.0
    for r in results:
        if len(r.t):
            k = _track_stride(len(r.t), 500)
            e = _ned(r.lat[::k], r.lon[::k], r.h[::k], ref)
            ned_extent = max(ned_extent, float(np.max(np.ptp(e, axis=0))))
    for en, r in est:
        c = colors[r.name]
        if len(r.t) == 0:
            continue
        t_ns, lat, lon, h, vel, q = w.decimate(r.t, r.lat, r.lon, r.h, r.vel, r.quat)
        ned = _ned(lat, lon, h, ref)
        _values(w, "position", en, r.name, c, t_ns, ned)
        _values(w, "velocity", en, r.name, c, t_ns, vel)
        _values(w, "attitude", en, r.name, c, t_ns, _euler_deg(q))
        s = _stride(r.t, w.max_rate_hz)
        sig = _arr(getattr(r, "sigma", None))
        for (kind, field, scale), sl in zip((("accel", "bias_accel", 1.0), ("gyro", "bias_gyro", RADS2DEGH)),
                                            (slice(9, 12), slice(12, 15))):
            b = _arr(getattr(r, field, None), 3)
            if b is None:
                continue
            bs = b[::s] * scale
            _values(w, f"bias/{kind}", en, r.name, c, t_ns, bs)
            if sig is not None and sig.ndim == 2 and sig.shape[1] >= 15 and len(sig) == len(r.t):
                sg = sig[::s, sl] * (3.0 * scale)
                for j, ax in enumerate(XYZ):
                    path = f"/bias_sigma/{kind}/{ax}/{en}"
                    w.lines(path, [f"{r.name} +3σ", f"{r.name} −3σ"], [c + [110], c + [110]], [0.75, 0.75])
                    w.scalars_(path, t_ns, np.column_stack([bs[:, j] + sg[:, j], bs[:, j] - sg[:, j]]))
        # map: static track + moving marker
        k = _track_stride(len(r.t))
        w.static(f"/map/{en}", rr.GeoLineStrings(lat_lon=[_latlon_deg(r.lat[::k], r.lon[::k])],
                                                 radii=rr.Radius.ui_points(2.0), colors=[c]))
        # moving markers (map, 3D body) at <= MARKER_RATE_HZ: they only follow the time cursor
        mrate = MARKER_RATE_HZ if w.max_rate_hz is None else min(MARKER_RATE_HZ, w.max_rate_hz)
        ms = _stride(r.t, mrate)
        tm_ns = _ns(np.asarray(r.t, float)[::ms])
        ll = _latlon_deg(r.lat[::ms], r.lon[::ms])
        w.rec.send_columns(f"/map/{en}/marker", indexes=[w.time_column(tm_ns)],
                           columns=rr.GeoPoints.columns(positions=ll, radii=np.full(len(ll), -5.0, np.float32),
                                                        colors=np.tile(np.asarray(c, np.uint8), (len(ll), 1))))
        w.entities.add(f"/map/{en}/marker")
        w.rows += len(ll)
        # 3D: static path + moving body
        w.static(f"/world/{en}/path", rr.LineStrips3D([_ned(r.lat[::k], r.lon[::k], r.h[::k], ref).astype(np.float32)],
                                                      colors=[c], radii=rr.Radius.ui_points(1.0)))
        qn = rotation.quat_normalize(np.asarray(r.quat, float)[::ms])
        ned_m = _ned(r.lat[::ms], r.lon[::ms], r.h[::ms], ref)
        w.rec.send_columns(f"/world/{en}/body", indexes=[w.time_column(tm_ns)],
                           columns=rr.Transform3D.columns(translation=ned_m.astype(np.float32),
                                                          quaternion=rotation.quat_to_xyzw(qn).astype(np.float32)))
        w.entities.add(f"/world/{en}/body")
        w.rows += len(tm_ns)
        hs = _body_scale(ned_extent) * np.array([2.0, 1.0, 0.5])
        w.static(f"/world/{en}/body/box", rr.Boxes3D(half_sizes=[hs], colors=[c + [140]], fill_mode="solid"))
        w.static(f"/world/{en}/body/axes", rr.Arrows3D(vectors=np.diag([2.0 * hs[0]] * 3),
                                                       colors=[[255, 0, 0], [0, 255, 0], [0, 0, 255]]))

        # ---- innovations ----------------------------------------------------------------------
        inn = getattr(r, "innovations", None)
        if inn is not None and len(getattr(inn, "t", ())):
            _write_innovations(w, en, r.name, c, inn)
        aid = (getattr(r, "meta", None) or {}).get("aiding")
        if aid:
            _write_aiding(w, en, c, r.t, aid)

    _emit_values(w)
    w.flush()
    extent = _write_outages(w, log, results, errors, outages or [], colors, ref)
    _write_legend(w, log, results, colors, ref, max(ned_extent, extent), bool(extent))
    w.flush()

    # ---- observer series (ṽ, r̂₂, |σ|, Q̃) -----------------------------------------------------
    for en, r in est:
        ex = getattr(r, "extra", None)
        if ex and len(r.t):
            _write_observer(w, en, r.name, colors[r.name], r.t, ex)

    # ---- errors vs truth (computed by metrics at full rate) ----------------------------------
    if errors:
        for name, es in errors.items():
            if es is None:
                continue
            c = colors.get(name, PALETTE[0])
            _write_errors(w, entity_name(name), name, c, es)
            w.flush()
        # the Euler-angle errors of every estimator, for the "Attitude comparison" tab
        for name, es in errors.items():
            att = None if es is None else _arr(_get(es, "att"), 3)
            if att is None or _get(es, "t") is None or len(att) != len(es.t) or not len(es.t):
                continue
            s = _err_stride(es, w.max_rate_hz)
            t_ns = _ns(np.asarray(es.t, float)[::s])
            e = _wrapped(att[::s]) * RAD2DEG
            _values(w, "attitude_error", entity_name(name), name, colors.get(name, PALETTE[0]), t_ns, e)
        _emit_values(w)


def _held_back(outages):
    """The fixes held back by every pass, once each, in time order (t, lat, lon, h) or None."""
    hs = [o["held_back"] for o in outages if o.get("held_back") is not None and len(o["held_back"].t)]
    if not hs:
        return None
    t = np.concatenate([np.asarray(h.t, float) for h in hs])
    t, idx = np.unique(t, return_index=True)
    cat = [np.concatenate([np.asarray(getattr(h, f), float) for h in hs])[idx] for f in ("lat", "lon", "h")]
    return (t, *cat)


def _in_windows(t, windows):
    m = np.zeros(len(t), dtype=bool)
    for a, b in windows:
        m |= (t >= a) & (t < b)
    return m


def _write_outages(w, log, results, errors, outages, colors, ref) -> float:
    """The held-back fixes (position plots, map, 3-D) and each estimator's drift in its outage
    windows (``/outage/<est>/{horizontal,height}``). Returns the NED extent of the held-back fixes."""
    rr = w.rr
    hb = _held_back(outages)
    extent = 0.0
    if hb is not None:
        t, lat, lon, h = hb
        ned = _ned(lat, lon, h, ref)
        extent = float(np.max(np.ptp(ned, axis=0))) if len(ned) > 1 else 0.0
        for j, (ax, _) in enumerate(NED_AXES):
            path = f"/held_back/position/{ax}"
            w.points(path, ["held-back GPS"], [HELD_COLOR], markers="cross", sizes=3.0)
            w.scalars_(path, _ns(t), ned[:, j])
        w.static("/map/held_back", rr.GeoPoints(lat_lon=_latlon_deg(lat, lon), radii=rr.Radius.ui_points(2.5),
                                                colors=[HELD_COLOR]))
        w.static("/world/held_back", rr.Points3D(ned.astype(np.float32), colors=[HELD_COLOR],
                                                 radii=rr.Radius.ui_points(2.0)))
    by_name = {r.name: r for r in results}
    for o in outages:
        windows = o.get("windows") or []
        if not windows:
            continue
        for name in o.get("names", ()):
            r = by_name.get(name)
            if r is None or not len(r.t):
                continue
            es = (errors or {}).get(name)
            if es is not None and _get(es, "pos") is not None:
                st = _err_stride(es, w.max_rate_hz)
                t = np.asarray(es.t, float)[::st]
                pos = np.asarray(es.pos, float)[::st]
                m = _in_windows(t, windows)
                t, d = t[m], pos[m]
            else:
                held = o.get("held_back")
                if held is None or not len(held.t):
                    continue
                ht = np.asarray(held.t, float)
                m = _in_windows(ht, windows)
                if not m.any():
                    continue
                t = ht[m]
                rt = np.asarray(r.t, float)
                est = _ned(np.interp(t, rt, r.lat), np.interp(t, rt, r.lon), np.interp(t, rt, r.h), ref)
                d = est - _ned(np.asarray(held.lat)[m], np.asarray(held.lon)[m], np.asarray(held.h)[m], ref)
            if not len(t):
                continue
            en, c = entity_name(name), colors.get(name, PALETTE[0])
            tn = _ns(t)
            w.points(f"/outage/{en}/horizontal", [f"{name} horizontal"], [c], markers="circle", sizes=2.0)
            w.scalars_(f"/outage/{en}/horizontal", tn, np.hypot(d[:, 0], d[:, 1]))
            w.points(f"/outage/{en}/height", [f"{name} |height|"], [c], markers="circle", sizes=2.0)
            w.scalars_(f"/outage/{en}/height", tn, np.abs(d[:, 2]))
    return extent


def _scale_length(extent_m: float) -> float:
    """A round length (1, 2 or 5 x 10^k m) near a fifth of the extent, for the 3-D scale bar."""
    x = max(float(extent_m) / 5.0, 1.0)
    k = 10.0 ** math.floor(math.log10(x))
    return float(max(m * k for m in (1.0, 2.0, 5.0) if m * k <= x))


def _write_legend(w, log, results, colors, ref, extent, held):
    """``/legend``: what the colours of the map and the 3-D view are; a scale bar in the 3-D view."""
    rr = w.rr
    lines = ["**Legend** (map and 3-D view)", ""]
    if getattr(log, "truth", None) is not None:
        lines.append("- grey line: truth")
    if getattr(log, "gps", None) is not None and len(log.gps.t):
        lines.append("- green dots: GPS fixes")
    if held:
        lines.append("- red dots: GPS fixes held back by --gnss-outage")
    for r in results:
        c = colors.get(r.name, PALETTE[0])
        i = next((k for k, p in enumerate(PALETTE) if list(p[:3]) == list(c[:3])), None)
        cname = PALETTE_NAMES[i] if i is not None else f"rgb{tuple(c[:3])}"
        lines.append(f"- {cname} line: {r.name}")
    lines += ["", "3-D view: North-East-Down metres from the reference point "
              f"({math.degrees(ref[0]):.6f}°, {math.degrees(ref[1]):.6f}°, {ref[2]:.1f} m); "
              "box and arrows: body attitude (x forward red, y right green, z down blue)."]
    if extent > 0:
        L = _scale_length(extent)
        txt = f"{L / 1000:g} km" if L >= 1000 else f"{L:g} m"
        lines.append(f"White bar at the origin: {txt} along North (scale).")
        w.static("/world/scale", rr.LineStrips3D([np.array([[0, 0, 0], [L, 0, 0]], np.float32)],
                                                 colors=[[255, 255, 255]], radii=rr.Radius.ui_points(2.5),
                                                 labels=[txt], show_labels=True))
    w.static("/legend", rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN))


OBSERVER_VECTORS = (("v_tilde", "ṽ"), ("r2_hat", "r̂₂"))


def _write_observer(w, en, name, color, t, ex):
    s = _stride(t, w.max_rate_hz)
    t = np.asarray(t, float)
    for key, label in OBSERVER_VECTORS:
        v = _arr(ex.get(key), 3)
        if v is None or len(v) != len(t):
            continue
        v = v[::s]
        ok = np.all(np.isfinite(v), axis=1)
        path = f"/ogg/{en}/{key}"
        w.lines(path, [f"{name} {label} {a.upper()}" for _, a in NED_AXES], [color] * 3)
        w.scalars_(path, _ns(t[::s][ok]), v[ok])
    sg = ex.get("sigma_norm")
    if sg is not None and len(sg) == len(t):
        v = np.asarray(sg, float)[::s]
        ok = np.isfinite(v)
        w.lines(f"/ogg/{en}/sigma", [f"{name} |σ|"], [color])
        w.scalars_(f"/ogg/{en}/sigma", _ns(t[::s][ok]), v[ok])
    qt = _arr(ex.get("q_tilde"), 4)
    if qt is not None and len(qt) == len(t):
        qt = qt[::s]
        ok = np.all(np.isfinite(qt), axis=1)
        tn = _ns(t[::s][ok])
        w.lines(f"/ogg/{en}/eta_tilde", [f"{name} η̃"], [color])
        w.scalars_(f"/ogg/{en}/eta_tilde", tn, qt[ok, 0])
        w.lines(f"/ogg/{en}/q_tilde", ["q̃1", "q̃2", "q̃3"], [[230, 60, 60], [60, 180, 60], [60, 110, 230]])
        w.scalars_(f"/ogg/{en}/q_tilde", tn, qt[ok, 1:])


def _envelope(w, path, label, color, t_ns, err, sig, axes):
    """One entity per estimator and error group: per axis j the series 3j, 3j+1, 3j+2 are
    [error, +3σ, −3σ] (without σ: series j is the error); see :func:`series_mask`."""
    if sig is not None:
        names, cols, widths = [], [], []
        for a in axes:
            names += [f"{label} {a}", f"+3σ {a}", f"−3σ {a}"]
            cols += [color, SIGMA_COLOR, SIGMA_COLOR]
            widths += [1.5, 1.0, 1.0]
        v = np.empty((len(err), 9))
        v[:, 0::3] = err
        np.multiply(sig, 3.0, out=v[:, 1::3])
        np.multiply(sig, -3.0, out=v[:, 2::3])
        w.lines(path, names, cols, widths)
        w.scalars_(path, t_ns, v)
    else:
        w.lines(path, [f"{label} {a}" for a in axes], [color] * len(axes), [1.5] * len(axes))
        w.scalars_(path, t_ns, err)


#: error entity groups: (group, ErrorSeries field, its σ field, display scale)
ERROR_GROUPS = (("position", "pos", "sigma_pos", 1.0), ("velocity", "vel", "sigma_vel", 1.0),
                ("attitude", "att", "sigma_att", RAD2DEG), ("bias/accel", "bias_accel", "sigma_bias_accel", 1.0),
                ("bias/gyro", "bias_gyro", "sigma_bias_gyro", RADS2DEGH))


def error_groups(es) -> dict[str, bool]:
    """{group: has ±3σ} of the error entities :func:`_write_errors` writes for ``es``."""
    t = _get(es, "t")
    out = {}
    if t is None or len(t) == 0:
        return out
    for group, field, sfield, _ in ERROR_GROUPS:
        e = _arr(_get(es, field), 3)
        if e is None or len(e) != len(t):
            continue
        sg = _arr(_get(es, sfield), 3)
        out[group] = sg is not None and len(sg) == len(t)
    return out


def _write_errors(w, en, name, color, es):
    t = _get(es, "t")
    if t is None or len(t) == 0:
        return
    s = _err_stride(es, w.max_rate_hz)
    t_ns = _ns(np.asarray(t, float)[::s])
    present = error_groups(es)          # the same groups (and σ) the blueprint was built for
    for group, field, sfield, scale in ERROR_GROUPS:
        if group not in present:
            continue
        e = _arr(_get(es, field), 3)[::s] * scale
        if field == "att":
            e = _wrapped(e / RAD2DEG) * RAD2DEG
        sg = _arr(_get(es, sfield), 3)[::s] * scale if present[group] else None
        _envelope(w, f"/error/{en}/{group}", f"{name} error", color, t_ns, e, sg, AXIS_LABELS[group])

    nees, nt = _get(es, "nees"), _get(es, "nees_t")
    if nees is not None and nt is not None and len(nees) == len(nt) and len(nt):
        s = _stride(nt, w.max_rate_hz)
        tn = _ns(np.asarray(nt, float)[::s])
        v = np.asarray(nees, float)[::s]
        b = _get(es, "nees_bounds")
        path = f"/nees/{en}"
        if b is not None and len(b) == 2:
            w.lines(path, ["NEES", "lower 95%", "upper 95%"], [color, BOUND_COLOR, BOUND_COLOR], [1.5, 1.0, 1.0])
            w.scalars_(path, tn, np.column_stack([v, np.full_like(v, float(b[0])), np.full_like(v, float(b[1]))]))
        else:
            w.lines(path, ["NEES"], [color])
            w.scalars_(path, tn, v)


def _write_innovations(w, en, name, color, inn):
    from . import chisq

    t = np.asarray(inn.t, float)
    s = _stride(t, w.max_rate_hz)
    idx = np.arange(len(t))[::s]
    nu = _arr(getattr(inn, "nu", None), 6)
    sd = _arr(getattr(inn, "s_diag", None), 6)
    if nu is not None:
        for j, comp in enumerate(INNOV_NAMES):
            v = nu[idx, j]
            ok = np.isfinite(v)
            if not ok.any():
                continue
            path = f"/innovation/{en}/{comp}"
            if sd is not None:
                bound = 3.0 * np.sqrt(np.clip(sd[idx, j], 0.0, None))
                w.lines(path, ["innovation", "+3√S", "−3√S"], [color, SIGMA_COLOR, SIGMA_COLOR], [1.5, 1.0, 1.0])
                w.scalars_(path, _ns(t[idx][ok]), np.column_stack([v[ok], bound[ok], -bound[ok]]))
            else:
                w.lines(path, ["innovation"], [color])
                w.scalars_(path, _ns(t[idx][ok]), v[ok])
    nis = getattr(inn, "nis", None)
    if nis is None:
        return
    nis = np.asarray(nis, float)[idx]
    dof = getattr(inn, "dof", None)
    dof = np.full(len(idx), 6, int) if dof is None else np.asarray(dof)[idx].astype(int)
    ok = np.isfinite(nis) & (dof > 0)
    if ok.any():
        lo = chisq.ppf(0.025, dof[ok])
        hi = chisq.ppf(0.975, dof[ok])
        path = f"/innovation/{en}/nis"
        w.lines(path, ["NIS", "χ² 2.5%", "χ² 97.5%"], [color, BOUND_COLOR, BOUND_COLOR], [1.5, 1.0, 1.0])
        w.scalars_(path, _ns(t[idx][ok]), np.column_stack([nis[ok], lo, hi]))
    acc = getattr(inn, "accepted", None)
    if acc is not None:
        rej = ok & ~np.asarray(acc, bool)[idx]
        if rej.any():
            path = f"/innovation/{en}/rejected"
            w.points(path, ["rejected"], [REJECT_COLOR], markers="cross", sizes=6.0)
            w.scalars_(path, _ns(t[idx][rej]), nis[rej])


# --------------------------------------------------------------------------------------------
def map_zoom(lat, lon, view_px=1000.0):
    """Web-map zoom level that shows a track of these lat/lon [rad] with some margin: at zoom z the
    world is 256·2^z px wide for 360 deg, so z = log2(360 view_px / (256 · 1.5 · span_deg))."""
    lat = np.asarray(lat, dtype=float)
    lon = np.asarray(lon, dtype=float)
    ok = np.isfinite(lat) & np.isfinite(lon)
    if not np.any(ok):
        return 15.0
    lat, lon = np.degrees(lat[ok]), np.degrees(lon[ok])
    span = max(float(np.ptp(lat)), float(np.ptp(lon)) * math.cos(math.radians(float(np.mean(lat)))), 1e-6)
    return float(np.clip(math.log2(360.0 * view_px / (256.0 * 1.5 * span)), 1.0, 18.0))


def _track_zoom(log, results):
    truth = getattr(log, "truth", None)
    if truth is not None and len(truth.t):
        return map_zoom(truth.lat, truth.lon)
    gps = getattr(log, "gps", None)
    if gps is not None and len(gps.t):
        return map_zoom(gps.lat, gps.lon)
    if results:
        return map_zoom(results[0].lat, results[0].lon)
    return 15.0


def aiding_sources(res) -> list:
    """The aiding sources an estimator result recorded (meta["aiding"]), in order."""
    aid = (getattr(res, "meta", None) or {}).get("aiding") or {}
    return [k for k, r in (aid.get("records") or {}).items() if len(r["t"])]


def _write_aiding(w, en, color, t_res, aid):
    """Per aiding source: ``/aiding/<est>/<source>/<component>`` = [nu, +3 sqrt S, -3 sqrt S],
    ``.../nis`` = [NIS, chi2 2.5 %, 97.5 %], ``.../rejected`` (points); the odometer's scale factor
    ``/aiding/<est>/odometer/scale`` = [s, +3 sigma, -3 sigma] in %; the standstill detector's
    decisions ``/aiding/<est>/still`` (1 = still) at the estimator's epochs."""
    from . import chisq

    for src, r in (aid.get("records") or {}).items():
        t = np.asarray(r["t"], float)
        if not len(t):
            continue
        s = _stride(t, w.max_rate_hz)
        idx = np.arange(len(t))[::s]
        for j, comp in enumerate(r["components"]):
            v = r["nu"][idx, j]
            ok = np.isfinite(v)
            if not ok.any():
                continue
            bound = 3.0 * np.sqrt(np.clip(r["s"][idx, j], 0.0, None))
            path = f"/aiding/{en}/{src}/{comp}"
            w.lines(path, ["innovation", "+3√S", "−3√S"], [color, SIGMA_COLOR, SIGMA_COLOR], [1.5, 1.0, 1.0])
            w.scalars_(path, _ns(t[idx][ok]), np.column_stack([v[ok], bound[ok], -bound[ok]]))
        nis = r["nis"][idx]
        ok = np.isfinite(nis)
        if ok.any():
            dof = int(r["dof"])
            path = f"/aiding/{en}/{src}/nis"
            w.lines(path, ["NIS", "χ² 2.5%", "χ² 97.5%"], [color, BOUND_COLOR, BOUND_COLOR], [1.5, 1.0, 1.0])
            w.scalars_(path, _ns(t[idx][ok]), np.column_stack([nis[ok], np.full(ok.sum(), chisq.ppf(0.025, dof)),
                                                               np.full(ok.sum(), chisq.ppf(0.975, dof))]))
            rej = ok & ~np.asarray(r["accepted"], bool)[idx]
            if rej.any():
                path = f"/aiding/{en}/{src}/rejected"
                w.points(path, ["rejected"], [REJECT_COLOR], markers="cross", sizes=6.0)
                w.scalars_(path, _ns(t[idx][rej]), nis[rej])
        sc = r.get("scale")
        if sc is not None and len(sc["t"]):
            k = _stride(sc["t"], w.max_rate_hz)
            path = f"/aiding/{en}/{src}/scale"
            w.lines(path, ["scale factor", "+3σ", "−3σ"], [color, SIGMA_COLOR, SIGMA_COLOR], [1.5, 1.0, 1.0])
            v, sg = 100.0 * sc["value"][::k], 300.0 * sc["sigma"][::k]
            w.scalars_(path, _ns(sc["t"][::k]), np.column_stack([v, v + sg, v - sg]))
    still = aid.get("still")             # intervals (K, 2) [start, end] s
    if still is not None and len(t_res):
        t0, t1 = float(t_res[0]), float(t_res[-1])
        tt, vv = [t0], [0.0]
        for a, b in np.asarray(still, float).reshape(-1, 2):
            tt += [a - 1e-6, a, b, b + 1e-6]
            vv += [0.0, 1.0, 1.0, 0.0]
        tt.append(t1)
        vv.append(0.0)
        tt, vv = np.array(tt), np.array(vv)
        keep = np.concatenate([[True], np.diff(tt) > 0])
        path = f"/aiding/{en}/still"
        w.lines(path, ["still"], [color])
        w.scalars_(path, _ns(tt[keep]), vv[keep])


def make_blueprint(names, *, has_truth=True, has_gps=True, has_biases=True, error_names=(), innov_names=(),
                   error_sigma=None, nees_names=(), zoom=15.0, compare_names=(), observer_names=(),
                   observer_truth=(), aiding=None, outage_names=(), has_held_back=False, bias_sigma=False,
                   error_ranges=None, innov_ranges=None):
    """The default blueprint: one tab per topic, every time-series view showing the whole run.

    The error and observer entities of one estimator hold three axes (× [error, ±3σ]); each view
    shows one axis of them through a ``visible_series`` override. ``error_sigma``:
    {estimator: {error group: has ±3σ}} (:func:`error_groups`); groups absent are not shown
    (the bias groups) and, when the argument is None, every group is assumed with its σ.

    Opens on the tab that answers "how good is it": Errors when there is a truth, else
    Innovations, else Position. Each estimator's errors are sub-tabs of three panels (position,
    velocity, attitude, biases, NEES), readable at 1600x900; ``error_ranges`` {estimator: {group:
    [half range of each axis]}} (:func:`error_view_ranges`) fixes their y axes to ±L.
    """
    import rerun as rr
    import rerun.blueprint as rrb

    full = rrb.TimeAxis(view_range=rr.TimeRange(start=rrb.TimeRangeBoundary.infinite(),
                                                end=rrb.TimeRangeBoundary.infinite()))
    legend = rrb.PlotLegend(corner="RightTop", visible=True)

    def ts(origin, name, contents="$origin/**", legend_on=True, show=None, half_range=None):
        """``show``: {entity: visible_series} of SeriesLines entities; ``half_range``: y axis ±L."""
        over = {e: rr.SeriesLines.from_fields(visible_series=m) for e, m in show.items()} if show else None
        kw = {}
        if half_range is not None and math.isfinite(half_range) and half_range > 0:
            # 4 % beyond ±L so that the ±L tick labels are drawn inside the panel
            kw["axis_y"] = rrb.ScalarAxis(range=(-1.04 * float(half_range), 1.04 * float(half_range)), zoom_lock=False)
        return rrb.TimeSeriesView(origin=origin, contents=contents, name=name, axis_x=full,
                                  plot_legend=legend if legend_on else rrb.PlotLegend(visible=False),
                                  overrides=over, **kw)

    def legend_view():
        return rrb.TextDocumentView(origin="/legend", name="Legend")

    def with_extra(origin, extra):
        return ["$origin/**", *extra] if extra else "$origin/**"

    tabs = [
        rrb.Horizontal(rrb.MapView(origin="/map", name="Map", zoom=zoom), legend_view(), column_shares=[4, 1],
                       name="Map"),
        rrb.Horizontal(rrb.Spatial3DView(origin="/world", name="3D (NED)"), legend_view(), column_shares=[4, 1],
                       name="3D (NED)"),
        rrb.Vertical(*[ts(f"/position/{ax}", f"{ax.capitalize()} [m]",
                          contents=with_extra(None, [f"/held_back/position/{ax}"] if has_held_back else []))
                       for ax, _ in NED_AXES], name="Position"),
        rrb.Vertical(*[ts(f"/velocity/{ax}", f"v {ax} [m/s]") for ax, _ in NED_AXES], name="Velocity"),
        rrb.Vertical(*[ts(f"/attitude/{ax}", f"{ax.capitalize()} [deg]" + (" (unwrapped)" if ax == "yaw" else ""))
                       for ax in ATT_AXES], name="Attitude"),
    ]
    if has_biases:
        env = " ±3σ" if bias_sigma else ""
        tabs.append(rrb.Grid(*[ts(f"/bias/accel/{ax}", f"accel bias {ax} [m/s²]{env}",
                                  contents=with_extra(None, [f"/bias_sigma/accel/{ax}/**"] if bias_sigma else []))
                               for ax in XYZ],
                             *[ts(f"/bias/gyro/{ax}", f"gyro bias {ax} [deg/h]{env}",
                                  contents=with_extra(None, [f"/bias_sigma/gyro/{ax}/**"] if bias_sigma else []))
                               for ax in XYZ],
                             grid_columns=3, name="Biases"))
    titles = {"position": ("{a} error [m] ±3σ", "N", "E", "D"), "velocity": ("v{a} error [m/s] ±3σ", "N", "E", "D"),
              "attitude": ("{a} error [deg] ±3σ",) + ATT_AXES,
              "bias/accel": ("accel bias {a} error [m/s²] ±3σ",) + XYZ,
              "bias/gyro": ("gyro bias {a} error [deg/h] ±3σ",) + XYZ}
    if error_names:
        per = []
        for n in error_names:
            en = entity_name(n)
            groups = (error_sigma.get(n) or {}) if error_sigma is not None else \
                {"position": True, "velocity": True, "attitude": True}
            sub = []
            bias_views = []
            for group in ("position", "velocity", "attitude", "bias/accel", "bias/gyro"):
                if group not in groups:
                    continue
                sig = groups[group]
                fmt, *axes = titles[group]
                path = f"/error/{en}/{group}"
                views = []
                hr = ((error_ranges or {}).get(n) or {}).get(group)
                for j, a in enumerate(axes):
                    mask = series_mask(9, j, 3) if sig else series_mask(3, j)
                    title = f"{n}: " + (fmt if sig else fmt.removesuffix(" ±3σ")).format(a=a)
                    views.append(ts(path, title, legend_on=False, show={path: mask},
                                    half_range=None if hr is None else hr[j]))
                if group.startswith("bias/"):
                    bias_views += views
                else:
                    sub.append(rrb.Vertical(*views, name=group.capitalize()))
            if bias_views:
                sub.append(rrb.Grid(*bias_views, grid_columns=3, name="Biases"))
            if n in nees_names:
                sub.append(rrb.Vertical(ts(f"/nees/{en}", f"{n}: NEES [-] with 95% bounds"), name="NEES"))
            per.append(rrb.Tabs(*sub, name=n))
        tabs.append(rrb.Tabs(*per, name="Errors") if len(per) > 1 else rrb.Vertical(*per, name="Errors"))
    if innov_names:
        per = []
        for n in innov_names:
            en = entity_name(n)
            ir = (innov_ranges or {}).get(n) or {}
            views = [ts(f"/innovation/{en}/{c}", f"{n}: {c} innovation [{'m' if c.startswith('pos') else 'm/s'}] ±3√S",
                        legend_on=False, half_range=ir.get(c)) for c in INNOV_NAMES]
            grid = rrb.Grid(*views, grid_columns=3)
            nis = ts(f"/innovation/{en}", f"{n}: NIS [-] with 95% χ² bounds, rejected fixes ×",
                     contents=["$origin/nis", "$origin/rejected"])
            per.append(rrb.Vertical(grid, nis, row_shares=[2, 1], name=n))
        tabs.append(rrb.Tabs(*per, name="Innovations") if len(per) > 1 else rrb.Vertical(*per, name="Innovations"))
    if aiding:
        per = []
        for n, srcs in aiding.items():
            en = entity_name(n)
            rows = []
            for src, comps in srcs.items():
                unit = "rad/s" if src == "zaru" else "m/s"
                views = [ts(f"/aiding/{en}/{src}/{c}", f"{n}: {src} {c} innovation [{unit}] ±3√S", legend_on=False)
                         for c in comps]
                views.append(ts(f"/aiding/{en}/{src}", f"{n}: {src} NIS [-], 95% χ² bounds, rejected ×",
                                contents=[f"$origin/nis", f"$origin/rejected"]))
                if src == "odometer":
                    views.append(ts(f"/aiding/{en}/odometer/scale", f"{n}: odometer scale factor [%] ±3σ",
                                    legend_on=False))
                if src in ("zupt", "zaru"):
                    views.append(ts(f"/aiding/{en}/still", f"{n}: standstill detector (1 = still)", legend_on=False))
                rows.append(rrb.Horizontal(*views, name=src))
            per.append(rrb.Vertical(*rows, name=n))
        tabs.append(rrb.Tabs(*per, name="Aiding") if len(per) > 1 else rrb.Vertical(*per, name="Aiding"))
    if outage_names:
        per = [rrb.Vertical(ts(f"/outage/{entity_name(n)}/horizontal", f"{n}: horizontal error in the GNSS outages [m]"),
                            ts(f"/outage/{entity_name(n)}/height", f"{n}: |height error| in the GNSS outages [m]"),
                            name=n) for n in outage_names]
        tabs.append(rrb.Tabs(*per, name="Outages") if len(per) > 1 else rrb.Vertical(*per, name="Outages"))
    if compare_names:
        tabs.append(rrb.Vertical(*[ts(f"/attitude_error/{ax}", f"{ax} error [deg], every estimator")
                                   for ax in ATT_AXES], name="Attitude comparison"))
    if observer_names:
        per = []
        for n in observer_names:
            en = entity_name(n)
            views = []
            for key, fmt in (("v_tilde", "ṽ {a} = v_GPS − v̂ [m/s]"), ("r2_hat", "r̂₂ {a} (apparent acceleration) [m/s²]")):
                path = f"/ogg/{en}/{key}"
                views += [ts(path, f"{n}: " + fmt.format(a=a.upper()), legend_on=False, show={path: series_mask(3, j)})
                          for j, (_, a) in enumerate(NED_AXES)]
            views.append(ts(f"/ogg/{en}/sigma", f"{n}: |σ| [rad/s]", legend_on=False))
            if n in observer_truth:
                views.append(ts(f"/ogg/{en}/eta_tilde", f"{n}: η̃ (scalar part of Q̃ = Q·Q̂⁻¹) [-]",
                                legend_on=False))
                views.append(ts(f"/ogg/{en}/q_tilde", f"{n}: q̃ (vector part of Q̃) [-]"))
            per.append(rrb.Grid(*views, grid_columns=3, name=n))
        tabs.append(rrb.Tabs(*per, name="Observer") if len(per) > 1 else rrb.Vertical(*per, name="Observer"))
    # open on the answer to "how good is it" (by index: by name only works for views)
    first = "Errors" if error_names else ("Innovations" if innov_names else "Position")
    active = next((i for i, t in enumerate(tabs) if _container_name(t) == first), 2)
    return rrb.Blueprint(rrb.Tabs(*tabs, active_tab=active), rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(state="collapsed"), collapse_panels=False)


def nice_half_range(x: float) -> float:
    """The smallest of 1, 2, 5 x 10^k at or above x: a y range ±L over which the viewer's grid
    (egui_plot: labelled ticks only at powers of ten, hidden when closer than ~20 px) labels 3 to
    11 ticks in a third of a 900 px window. Measured in the headless viewer at 1600x900, three
    panels stacked (~215 px each): ±5 labelled every 1, ±6 and ±8 showed only "0", as did the
    ±6.5 m of an EKF position error with the viewer's own range."""
    if not (x > 0 and math.isfinite(x)):
        return float("nan")
    k = math.floor(math.log10(x))
    for m in (1.0, 2.0, 5.0, 10.0):
        if m * 10.0 ** k >= x * (1 - 1e-12):
            return m * 10.0 ** k
    return 10.0 ** (k + 1)


def innovation_view_ranges(inn, skip_fraction: float = 0.05) -> dict:
    """{component: L} of the innovation views: ±L covers ±3√S and the innovation after the first
    ``skip_fraction`` of the fixes' span, rounded up by :func:`nice_half_range`."""
    t = np.asarray(getattr(inn, "t", ()), float)
    nu, sd = _arr(getattr(inn, "nu", None), 6), _arr(getattr(inn, "s_diag", None), 6)
    if len(t) < 2 or nu is None or sd is None:
        return {}
    m = t >= t[0] + skip_fraction * (t[-1] - t[0])
    out = {}
    with np.errstate(all="ignore"):
        for j, c in enumerate(INNOV_NAMES):
            v = np.concatenate([np.abs(nu[m, j]), 3.0 * np.sqrt(np.clip(sd[m, j], 0.0, None))])
            v = v[np.isfinite(v)]
            if len(v):
                out[c] = nice_half_range(float(v.max()))
    return out


def error_view_ranges(es, skip_fraction: float = 0.05) -> dict:
    """{group: [L per axis]} of the error views of ``es``: ±L covers the ±3σ envelope and the error
    after the first ``skip_fraction`` of the run (the initial convergence, where σ is the prior's),
    rounded up by :func:`nice_half_range`. Groups without σ are left to the viewer's auto range."""
    t = _get(es, "t")
    out = {}
    if t is None or len(t) < 2:
        return out
    t = np.asarray(t, float)
    m = t >= t[0] + skip_fraction * (t[-1] - t[0])
    for group, field, sfield, scale in ERROR_GROUPS:
        e, sg = _arr(_get(es, field), 3), _arr(_get(es, sfield), 3)
        if e is None or sg is None or len(e) != len(t) or len(sg) != len(t):
            continue
        if field == "att":
            e = _wrapped(e)
        with np.errstate(all="ignore"):
            lim = np.maximum(np.nanmax(3.0 * np.abs(sg[m]), axis=0), np.nanmax(np.abs(e[m]), axis=0)) * scale
        out[group] = [nice_half_range(float(x)) for x in lim]
    return out


def _container_name(c):
    """The name given to a blueprint container or view (a str in rerun-sdk 0.41)."""
    v = getattr(c, "name", None)
    return None if v is None else str(v)


def _clean_props(props: dict) -> dict:
    out = {}
    for k, v in (props or {}).items():
        key = re.sub(r"[^A-Za-z0-9_]", "_", str(k))
        if v is None:
            continue
        if isinstance(v, (bool, np.bool_)):
            out[key] = bool(v)
        elif isinstance(v, (int, np.integer)):
            out[key] = int(v)
        elif isinstance(v, (float, np.floating)):
            out[key] = float(v)
        else:
            out[key] = str(v)
    return out


def preload() -> None:
    """Import what :func:`write_recording` needs (rerun, its blueprint classes, and whatever
    pyarrow loads on its first conversion of a Python list: pandas when it is installed), so that
    a caller can do it in a thread while something else keeps the main thread busy."""
    import pyarrow as pa
    import rerun  # noqa: F401
    import rerun.blueprint  # noqa: F401

    pa.array(["insgps"])


def write_recording(path, log, results, errors=None, props=None, max_rate_hz=50.0,
                    application_id="insgps", recording_id=None, outages=None) -> dict[str, Any]:
    """Write the .rrd for ``log`` and the estimator ``results`` to ``path`` (atomically).

    ``errors``: optional {estimator name: metrics.ErrorSeries} (full rate, decimated here for display,
    or already strided by :func:`decimate_errors`).
    ``props``: recording properties (strings/numbers) stored under ``/__properties/insgps``.
    ``max_rate_hz``: display rate limit of the plotted series (index striding); None = full rate.
    ``outages``: [{"names": [estimators of the pass], "windows": [(start, end)], "held_back": Gps}]
    of --gnss-outage: the held-back fixes and the drift per outage are plotted.
    An existing file at ``path`` is replaced (the caller checks --force). Returns stats.
    """
    import rerun as rr
    from .io.atomic import atomic_output

    t_start = _time.perf_counter()
    results = list(results or [])
    errors = dict(errors or {})
    names = [r.name for r in results]
    colors = estimator_colors(names)
    for n in errors:
        colors.setdefault(n, PALETTE[len(colors) % len(PALETTE)])

    error_sigma = {n: error_groups(es) for n, es in errors.items() if es is not None}
    truth = getattr(log, "truth", None)
    has_biases = any(getattr(r, "bias_accel", None) is not None or getattr(r, "bias_gyro", None) is not None
                     for r in results) or (truth is not None and (truth.bias_accel is not None
                                                                  or truth.bias_gyro is not None))
    bp = make_blueprint(
        names, has_truth=truth is not None, has_gps=getattr(log, "gps", None) is not None,
        has_biases=has_biases,
        error_names=[n for n, es in errors.items() if es is not None and _get(es, "t") is not None],
        innov_names=[r.name for r in results if getattr(r, "innovations", None) is not None
                     and len(r.innovations.t)],
        error_sigma=error_sigma,
        nees_names=[n for n, es in errors.items() if es is not None and _get(es, "nees") is not None],
        zoom=_track_zoom(log, results),
        compare_names=[n for n, es in errors.items() if es is not None and _get(es, "att") is not None],
        observer_names=[r.name for r in results if getattr(r, "extra", None)],
        observer_truth=[r.name for r in results if (getattr(r, "extra", None) or {}).get("q_tilde") is not None],
        aiding={r.name: {k: r.meta["aiding"]["records"][k]["components"] for k in aiding_sources(r)}
                for r in results if aiding_sources(r)},
        outage_names=[n for o in (outages or []) if o.get("windows") for n in o.get("names", ())
                      if n in names and (n in errors or (o.get("held_back") is not None and len(o["held_back"].t)))],
        has_held_back=_held_back(outages or []) is not None,
        bias_sigma=any(getattr(r, "sigma", None) is not None and getattr(r, "bias_accel", None) is not None
                       for r in results),
        error_ranges={n: error_view_ranges(es) for n, es in errors.items() if es is not None},
        innov_ranges={r.name: innovation_view_ranges(r.innovations) for r in results
                      if getattr(r, "innovations", None) is not None},
    )

    prev_strict = rr.strict_mode()
    rr.set_strict_mode(True)
    try:
        with atomic_output(path, force=True) as tmp:
            rec = rr.RecordingStream(application_id, recording_id=recording_id, send_properties=False)
            try:
                rec.set_log_time_enabled(False)
                rec.save(str(tmp), default_blueprint=bp)
                src = (getattr(log, "meta", None) or {}).get("source")
                label = ", ".join(names) if names else "log"
                rec.send_recording_name(f"{label} on {Path(str(src)).name}" if src else label)
                if getattr(log, "time_base", "relative") == "unix" and int(getattr(log, "t0_ns", 0) or 0) > 0:
                    rec.send_recording_start_time_nanos(int(log.t0_ns))
                p = _clean_props(props)
                if p:
                    rec.send_property("insgps", rr.AnyValues(**p))
                w = _Writer(rec, max_rate_hz)
                _write_all(w, log, results, errors, colors, outages)
                _write_gap_events(w, results)
            finally:
                rec.disconnect()
        size = os.path.getsize(path)
    finally:
        rr.set_strict_mode(prev_strict)
    return {"path": str(path), "entities": len(w.entities), "rows": int(w.rows), "scalars": int(w.scalars),
            "bytes": int(size), "seconds": round(_time.perf_counter() - t_start, 3),
            "max_rate_hz": max_rate_hz}


# --------------------------------------------------------------------------------------------
# read-back (golden tests)
def _list_values(col) -> np.ndarray:
    """A list<...> arrow column (one list per row) -> (rows, k) float64."""
    import pyarrow as pa

    col = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    lens = col.value_lengths().to_numpy(zero_copy_only=False)
    flat = col.flatten()
    while pa.types.is_fixed_size_list(flat.type) or pa.types.is_list(flat.type):
        inner = flat.type.list_size if pa.types.is_fixed_size_list(flat.type) else None
        flat = flat.flatten()
        if inner is not None:
            lens = lens * inner
    vals = flat.to_numpy(zero_copy_only=False).astype(np.float64)
    if len(lens) == 0:
        return np.zeros((0, 0))
    k = int(lens.max()) if len(lens) else 0
    if np.all(lens == k):
        return vals.reshape(len(lens), k)
    out = np.full((len(lens), k), np.nan)
    off = np.concatenate([[0], np.cumsum(lens)])
    for i in range(len(lens)):
        out[i, : lens[i]] = vals[off[i]:off[i + 1]]
    return out


def read_component(path, entity_path=None, component="Scalars:scalars", contents="/**", timeline="time"):
    """{entity: (t_ns int64 (N,), values (N, k) float64)} for one temporal component, sorted by time.

    Nested components (e.g. ``Transform3D:quaternion``, a list of fixed-size 4-vectors) come out
    as (N, 4). With ``entity_path`` only that entity is returned, as a tuple (KeyError if absent).
    """
    from rerun.chunk import RrdReader

    parts: dict[str, list] = {}
    flt = RrdReader(str(path)).stream().filter(content=entity_path if entity_path else contents,
                                                  is_static=False, components=component)
    for ch in flt:
        rb = ch.to_record_batch()
        names = rb.schema.names
        if component not in names or timeline not in names:
            continue
        t = rb.column(names.index(timeline)).cast("int64").to_numpy(zero_copy_only=False)
        v = _list_values(rb.column(names.index(component)))
        parts.setdefault(str(ch.entity_path), []).append((t, v))
    out = {}
    for ep, lst in parts.items():
        t = np.concatenate([a for a, _ in lst]).astype(np.int64)
        k = max(v.shape[1] for _, v in lst)
        v = np.concatenate([np.pad(v, ((0, 0), (0, k - v.shape[1])), constant_values=np.nan) for _, v in lst])
        o = np.argsort(t, kind="stable")
        out[ep] = (t[o], v[o])
    if entity_path is not None:
        key = entity_path if entity_path.startswith("/") else "/" + entity_path
        return out[key]
    return out


def read_scalar_series(path, contents="/**") -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{entity_path: (t_ns int64 (N,), values (N, k) float64)} of every Scalars entity (time-sorted)."""
    return read_component(path, None, "Scalars:scalars", contents=contents)


def read_properties(path, name="insgps") -> dict[str, Any]:
    """The recording properties written under ``/__properties/<name>`` (scalars unwrapped)."""
    from rerun.chunk import RrdReader

    out: dict[str, Any] = {}
    for ch in RrdReader(str(path)).stream().filter(content=f"/__properties/{name}"):
        d = ch.to_record_batch().to_pydict()
        for k, v in d.items():
            if k.startswith("rerun.controls"):
                continue
            x = v[-1] if v else None
            if isinstance(x, list) and len(x) == 1:
                x = x[0]
            out[k] = x
    return out
