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
  estimators, for every source on the same display clock as the first (truth when there is one:
  the same epochs and stride; an estimator that ends earlier, the observer at the last fix, has
  NaN there); a source on other stamps is its own entity ``<plot>/<source>`` (GPS fixes always:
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
* ``/scale_factor/{gyro,accel}/{x,y,z}/<est>`` (ppm) and ``/misalignment/gyro/{xy,xz,yz}/<est>``,
  ``/misalignment/accel/{yx,zx,zy}/<est>`` (mrad): the 21/27-state filters' estimates, ``.../truth`` the
  generator's drawn values, ``/imu_sigma/<group>/<axis>/<est>`` their ±3σ (tab "Scale factors");
* ``/legend``: a Markdown TextDocument naming the colours of the map and 3-D views.

Written chunk by chunk (:class:`RecordingWriter`: the replay feeds it each chunk's series and
closes it at the end; :func:`write_recording` feeds it whole series), the blueprint last.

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

from . import earth, rotation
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
    from .stamps import median_step        # a streamed log's stamps are not in memory

    dt = median_step(t)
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
        self._sent = False                 # a part was sent and not waited for (part_sent)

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
        self._sent = True
        self.entities.add(path)
        self.rows += len(t_ns)
        self.scalars += v.size
        self.series[path] = v.shape[1]
        return len(t_ns)

    def flush(self):
        """Wait until what was sent is encoded and written: bounds the SDK's queue (on 1 h at
        200 Hz the queued chunks otherwise add ~400 MB to the peak memory)."""
        self.rec.flush()
        self._sent = False

    def part_sent(self):
        """A part (one call of RecordingWriter.truth / estimate / errors) is sent: the SDK's threads
        encode and write it while the caller goes on (the replay runs the next estimator's chunk);
        :meth:`part_start` waits for it before the next part is built and sent, so the queue holds
        at most one part, as a flush after each part did, without leaving the other core idle."""
        self._sent = True

    def part_start(self):
        if self._sent:
            self.flush()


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


#: the 21/27-state filters' IMU error groups (states 15.. in threes, estimators/error_model.py): (group,
#: axis labels, unit, factor from SI); each estimator and the truth are entities /<group>/<axis>/<source>
IMU_GROUPS = (("scale_factor/gyro", XYZ, "ppm", 1e6), ("scale_factor/accel", XYZ, "ppm", 1e6),
              ("misalignment/gyro", ("xy", "xz", "yz"), "mrad", 1e3),
              ("misalignment/accel", ("yx", "zx", "zy"), "mrad", 1e3))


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
    """{group: has ±3σ} of the error entities :meth:`RecordingWriter.errors` writes for ``es``."""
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


def _write_innovations(w, en, name, color, inn):
    """The innovation series of one estimator, built SEND_ROWS rows at a time (the rows and calls of
    one whole build: every series at 10 Hz GNSS is ~0.3 MB an hour of log per column, and the
    temporaries of a whole build were several of them at once)."""
    from . import chisq

    t = np.asarray(inn.t, float)
    s = _stride(t, w.max_rate_hz)
    idx = np.arange(len(t))[::s]
    nu = _arr(getattr(inn, "nu", None), 6)
    sd = _arr(getattr(inn, "s_diag", None), 6)
    blocks = lambda rows: (rows[a:a + SEND_ROWS] for a in range(0, len(rows), SEND_ROWS))  # noqa: E731
    if nu is not None:
        for j, comp in enumerate(INNOV_NAMES):
            rows = idx[np.isfinite(nu[idx, j])]
            if not len(rows):
                continue
            path = f"/innovation/{en}/{comp}"
            if sd is not None:
                w.lines(path, ["innovation", "+3√S", "−3√S"], [color, SIGMA_COLOR, SIGMA_COLOR], [1.5, 1.0, 1.0])
                for r in blocks(rows):
                    bound = 3.0 * np.sqrt(np.clip(sd[r, j], 0.0, None))
                    w.scalars_(path, _ns(t[r]), np.column_stack([nu[r, j], bound, -bound]))
            else:
                w.lines(path, ["innovation"], [color])
                for r in blocks(rows):
                    w.scalars_(path, _ns(t[r]), nu[r, j])
    nis = getattr(inn, "nis", None)
    if nis is None:
        return
    nis = np.asarray(nis, float)
    dof = getattr(inn, "dof", None)
    dof = np.full(len(t), 6, int) if dof is None else np.asarray(dof).astype(int)
    ok = np.isfinite(nis[idx]) & (dof[idx] > 0)
    rows = idx[ok]
    if len(rows):
        path = f"/innovation/{en}/nis"
        w.lines(path, ["NIS", "χ² 2.5%", "χ² 97.5%"], [color, BOUND_COLOR, BOUND_COLOR], [1.5, 1.0, 1.0])
        for r in blocks(rows):
            w.scalars_(path, _ns(t[r]), np.column_stack([nis[r], chisq.ppf(0.025, dof[r]), chisq.ppf(0.975, dof[r])]))
    acc = getattr(inn, "accepted", None)
    if acc is not None:
        rej = idx[ok & ~np.asarray(acc, bool)[idx]]
        if len(rej):
            path = f"/innovation/{en}/rejected"
            w.points(path, ["rejected"], [REJECT_COLOR], markers="cross", sizes=6.0)
            for r in blocks(rej):
                w.scalars_(path, _ns(t[r]), nis[r])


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
                   error_ranges=None, innov_ranges=None, imu_groups=()):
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
    if imu_groups:      # the 21/27-state filters' scale factors and misalignments, ±3σ
        tabs.append(rrb.Grid(*[ts(f"/{g}/{ax}", f"{g.replace('/', ' ').replace('_', ' ')} {ax} [{unit}] ±3σ",
                                  contents=with_extra(None, [f"/imu_sigma/{g}/{ax}/**"]))
                               for g, axes, unit, _ in IMU_GROUPS if g in imu_groups for ax in axes],
                             grid_columns=3, name="Scale factors"))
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
    """Write the .rrd for ``log`` and the estimator ``results`` to ``path`` (atomically): a
    :class:`RecordingWriter` fed each series whole.

    ``errors``: optional {estimator name: metrics.ErrorSeries} (full rate, decimated here for display,
    or already strided by :func:`decimate_errors`).
    ``props``: recording properties (strings/numbers) stored under ``/__properties/insgps``.
    ``max_rate_hz``: display rate limit of the plotted series (index striding); None = full rate.
    ``outages``: [{"names": [estimators of the pass], "windows": [(start, end)], "held_back": Gps}]
    of --gnss-outage: the held-back fixes and the drift per outage are plotted.
    An existing file at ``path`` is replaced (the caller checks --force). Returns stats.
    """
    results = [r for r in (results or [])]
    errors = {n: es for n, es in dict(errors or {}).items() if es is not None}
    truth = getattr(log, "truth", None)

    def clock(t, strided=False):
        t = np.asarray(t, float)
        return _ns(t[:: (1 if strided else _stride(t, max_rate_hz))]).tobytes() if len(t) else None

    sources = {}
    if truth is not None and len(truth.t):
        sources["truth"] = {"clock": clock(truth.t),
                            "biases": truth.bias_accel is not None or truth.bias_gyro is not None}
    for r in results:
        if not len(r.t):
            continue
        sources[r.name] = {"clock": clock(r.t), "biases": r.bias_accel is not None or r.bias_gyro is not None}
    for n, es in errors.items():
        if _get(es, "t") is not None and len(es.t):
            sources.setdefault(n, {})
            sources[n]["errors"] = _arr(_get(es, "att"), 3) is not None
            sources[n]["error_clock"] = clock(es.t, getattr(es, "display_strided", False))
    src = (getattr(log, "meta", None) or {}).get("source")
    wr = RecordingWriter(path, [r.name for r in results if len(r.t)], ref=_reference(log, results), sources=sources,
                         max_rate_hz=max_rate_hz, props=props, source=src,
                         time_base=getattr(log, "time_base", "relative"), t0_ns=int(getattr(log, "t0_ns", 0) or 0),
                         outages=outages, error_names=list(errors), application_id=application_id,
                         recording_id=recording_id)
    try:
        if truth is not None and len(truth.t):
            wr.truth(truth)
        for r in results:
            wr.estimate(r)
        for n, es in errors.items():
            wr.errors(n, es, stride=1 if getattr(es, "display_strided", False) else None)
        for r in results:
            wr.finish_estimator(r.name, getattr(r, "innovations", None), getattr(r, "meta", None))
        wr.error_ranges = {n: error_view_ranges(es) for n, es in errors.items()}   # the whole series: exact
    except BaseException:
        wr.abort()
        raise
    return wr.close(getattr(log, "gps", None))


# --------------------------------------------------------------------------------------------
# the writer, fed chunk by chunk
class _Track:
    """A static track (map, 3-D path) of a whole run with a bounded number of vertices: every k-th
    sample counted over the run, k doubled (every other vertex dropped) whenever more than
    2 x ``max_vertices`` are kept; the run's last sample is added at the end."""

    def __init__(self, max_vertices=5000):
        self.max, self.k, self.n, self.parts, self.kept, self.last = int(max_vertices), 1, 0, [], 0, None

    def add(self, lat, lon, h):
        n = len(lat)
        if not n:
            return
        a = (-self.n) % self.k
        self.parts.append(np.column_stack([np.asarray(x, float)[a::self.k] for x in (lat, lon, h)]))
        self.kept += len(self.parts[-1])
        self.n += n
        self.last = (float(lat[-1]), float(lon[-1]), float(h[-1]), (self.n - 1) % self.k == 0)
        while self.kept > 2 * self.max:
            v = np.concatenate(self.parts)          # samples 0, k, 2k, ... -> 0, 2k, 4k, ...
            self.parts = [v[::2]]
            self.kept = len(self.parts[0])
            self.k *= 2
            self.last = (*self.last[:3], (self.n - 1) % self.k == 0)

    def vertices(self):
        if not self.parts:
            return np.empty(0), np.empty(0), np.empty(0)
        v = np.concatenate(self.parts)
        if self.last is not None and not self.last[3]:
            v = np.vstack([v, np.array(self.last[:3])[None]])
        return v[:, 0], v[:, 1], v[:, 2]


class _Stride:
    """The samples of ``x[::s]`` of a whole series delivered in parts (counted from its first
    sample); ``s`` given, or that of the first part with two samples (:func:`_stride`)."""

    def __init__(self, max_rate_hz, s=None):
        self.rate, self.s, self.n = max_rate_hz, s, 0

    def idx(self, t):
        n = len(t)
        if self.s is None:
            if n < 2:
                self.n += n
                return np.arange(n) if self.n == n else np.arange(0)
            self.s = _stride(t, self.rate)
        a = (-self.n) % self.s
        self.n += n
        return np.arange(a, n, self.s)


class _Plot:
    """The sources of one value group (``position`` ...) in their order. The first is the base; the
    sources declared on its display clock share the plot's entity (one series each, NaN where one
    has no value), sent as far as every one of them has delivered; any other source is its own
    entity ``<plot>/<source>``, sent as it comes."""

    def __init__(self, group):
        self.group, self.members, self.yaw_first, self.declared = group, [], None, set()

    def add_member(self, src, label, color, width, clock, points=False):
        m = {"src": src, "label": label, "color": color, "width": width, "clock": clock, "points": points,
             "parts": [], "last": None, "yaw": None, "offset": None, "done": False}
        self.members.append(m)
        if len(self.members) > 1 and not points:
            base = next(x for x in self.members if not x["points"])
            m["shared"] = m is not base and clock is not None and clock == base["clock"]
        else:
            m["shared"] = False
        return m

    def get(self, src):
        return next((m for m in self.members if m["src"] == src), None)

    def reclock(self):
        base = self.base()
        for m in self.members:
            m["shared"] = (not m["points"] and m is not base and m["clock"] is not None
                           and m["clock"] == base["clock"])

    def base(self):
        return next((m for m in self.members if not m["points"]), None)


class RecordingWriter:
    """The .rrd written as the replay goes. :meth:`truth`, :meth:`estimate` and :meth:`errors` take
    each chunk's full-rate series, stride them for display (counted across chunks: the samples of
    ``x[::stride]`` of the whole run), send what can be sent (a shared value plot once every one of
    its sources has delivered the rows) and keep what the end needs: bounded tracks for the map and
    3-D views, extents, the error views' range bins, the last rows. :meth:`close` writes the
    innovations, the aiding records, the GPS fixes, the outage series, the legend and the
    blueprint, and renames the file into place; :meth:`abort` removes it.

    ``sources``: {name: {"clock": c, "biases": bool}} of the estimators in order, and "truth" when
    there is one; a source whose clock equals the first one's (display stamps the same) shares
    the value plots' entities with it. ``span``: (t_first, t_last) of the run [s] (the bins of the
    error views' ranges)."""

    def __init__(self, path, names, *, ref, sources, max_rate_hz=50.0, props=None, source=None,
                 time_base="relative", t0_ns=0, span=None, outages=None, error_names=None,
                 application_id="insgps", recording_id=None):
        import contextlib
        import sys

        import rerun as rr
        from .io.atomic import atomic_output

        self.rr, self.path, self.names, self.ref, self.rate = rr, path, list(names), ref, max_rate_hz
        self.colors = estimator_colors(self.names)
        self.span, self.outages = span, list(outages or [])
        self.t_start = _time.perf_counter()
        self.prev_strict = rr.strict_mode()
        rr.set_strict_mode(True)
        self.stack = contextlib.ExitStack()
        try:
            tmp = self.stack.enter_context(atomic_output(path, force=True))
            rec = rr.RecordingStream(application_id, recording_id=recording_id, send_properties=False)
            self.stack.callback(rec.disconnect)
            rec.set_log_time_enabled(False)
            rec.save(str(tmp))
            label = ", ".join(self.names) if self.names else "log"
            rec.send_recording_name(f"{label} on {Path(str(source)).name}" if source else label)
            if time_base == "unix" and int(t0_ns or 0) > 0:
                rec.send_recording_start_time_nanos(int(t0_ns))
            p = _clean_props(props)
            if p:
                rec.send_property("insgps", rr.AnyValues(**p))
        except BaseException:
            self._exit(*sys.exc_info())
            raise
        self.rec, self.w = rec, _Writer(rec, None)     # the series arrive strided here: no second stride
        self.w.static("/world", rr.ViewCoordinates.FRD)
        self.plots = {g: _Plot(g) for g in AXIS_PATHS}
        self.sources = dict(sources)
        tr = self.sources.get("truth")
        self.has_truth = tr is not None
        for g in ("position", "velocity", "attitude", "bias/accel", "bias/gyro"):
            if tr is not None and (not g.startswith("bias") or tr.get("biases")):
                self.plots[g].add_member("truth", "truth", TRUTH_COLOR, 1.0, tr.get("clock"))
            for n in self.names:
                s = self.sources.get(n, {})
                if not g.startswith("bias") or s.get("biases", True):
                    self.plots[g].add_member(entity_name(n), n, self.colors[n], 1.5, s.get("clock"))
        for n in error_names if error_names is not None else self.names:
            s = self.sources.get(n, {})
            self.colors.setdefault(n, PALETTE[len(self.colors) % len(PALETTE)])
            if s.get("errors", error_names is not None):
                self.plots["attitude_error"].add_member(entity_name(n), n, self.colors[n], 1.5,
                                                        s.get("error_clock", s.get("clock")))
        self.state: dict = {}
        self.truth_last_t = -math.inf
        self.zoom = None                 # [lat min, lat max, lon min, lon max, lat sum, count] (rad)
        self.tracks = {"truth": _Track()}
        self.extent_tracks = {}
        self.err: dict = {}              # per estimator: what the blueprint needs of its errors
        self.metas: dict = {}
        self.innovations: dict = {}
        self.has_biases = False
        self.bias_sigma = False
        self.observer_names, self.observer_truth = [], []
        self.imu_groups: list = []        # the IMU error groups some estimator has (IMU_GROUPS)
        self.imu_span = None              # (t first, t last) of those estimates [s]
        self.sensor_truth = None          # the truth's drawn scale factors / misalignments
        self.plots_declared: set = set()
        self.error_ranges = None          # exact ranges, when the caller has the whole series
        self.outage_names: set = set()

    def declare(self, name, clock, biases=True):
        """An estimator's display clock (before its first part; equal clocks share the value plots'
        entities) and whether it estimates biases (else it has no place in the bias plots)."""
        en = entity_name(name)
        for g, p in self.plots.items():
            m = p.get(en)
            if m is None:
                continue
            if g.startswith("bias") and not biases:
                p.members.remove(m)
            else:
                m["clock"] = clock
            p.reclock()

    # -- plumbing -----------------------------------------------------------------------------
    def _exit(self, *exc):
        try:
            self.stack.__exit__(*exc)
        finally:
            self.rr.set_strict_mode(self.prev_strict)

    def _st(self, key, stride=None):
        s = self.state.get(key)
        if s is None:
            s = self.state[key] = {"stride": _Stride(self.rate, stride)}
        return s

    def _queue(self, group, src, t_ns, v3):
        p = self.plots[group]
        m = p.get(src)
        if m is None or not len(t_ns):
            return
        v3 = np.asarray(v3, float)
        if group == "attitude":
            v3 = self._unwrap_yaw(p, m, v3)
        m["parts"].append((np.asarray(t_ns, np.int64), v3))
        m["last"] = int(t_ns[-1])
        self._emit(p)

    @staticmethod
    def _unwrap_yaw(p, m, v3):
        """Yaw [deg] continuous across ±180 (the unwrapping carried from part to part), each source
        shifted by whole turns to start within 180 deg of the first source's first yaw."""
        from .estimators.ogg import _unwrap_from

        v = np.array(v3, dtype=float)
        y = v[:, 2]
        ok = np.isfinite(y)
        if ok.any():
            up, m["yaw"] = _unwrap_from(np.radians(y[ok]), m["yaw"])
            y[ok] = np.degrees(up)
            if m["offset"] is None:
                y0 = float(y[ok][0])
                if p.yaw_first is None:
                    p.yaw_first, m["offset"] = y0, 0.0
                else:
                    m["offset"] = 360.0 * round((y0 - p.yaw_first) / 360.0)
            if m["offset"]:
                y[ok] -= m["offset"]
        return v

    def _declare(self, path, kind, *args, **kw):
        if path in self.plots_declared:
            return
        self.plots_declared.add(path)
        (self.w.points if kind == "points" else self.w.lines)(path, *args, **kw)

    def _emit(self, p, final=False):
        base = p.base()
        for m in p.members:
            if m is not base and not m["shared"] and m["parts"]:
                self._emit_alone(p, m)
        if base is None or not base["parts"]:
            return
        shared = [base] + [m for m in p.members if m["shared"]]
        lim = None
        if not final:
            lasts = [m["last"] for m in shared if not m["done"]]
            if any(x is None for x in lasts):
                return
            lim = min(lasts) if lasts else None
        bt = np.concatenate([x[0] for x in base["parts"]])
        n = len(bt) if lim is None else int(np.searchsorted(bt, lim, "right"))
        if not n:
            return
        tb = bt[:n]
        cols = []
        for m in shared:
            if not m["parts"]:
                cols.append((None, None))
                continue
            mt = np.concatenate([x[0] for x in m["parts"]])
            mv = np.concatenate([x[1] for x in m["parts"]])
            k = np.minimum(np.searchsorted(mt, tb), len(mt) - 1)
            hit = mt[k] == tb
            cols.append((hit, mv[k[hit]]))
            rest = int(np.searchsorted(mt, tb[-1], "right"))
            m["parts"] = [(mt[rest:], mv[rest:])] if rest < len(mt) else []
        for j, ax in enumerate(AXIS_PATHS[p.group]):
            plot = f"/{p.group}/{ax}"
            v = np.full((n, len(shared)), np.nan)
            for i, (hit, vals) in enumerate(cols):
                if hit is not None:
                    v[hit, i] = vals[:, j]
            self._declare(plot, "lines", [m["label"] for m in shared], [m["color"] for m in shared],
                          [m["width"] for m in shared])
            self.w.scalars_(plot, tb, v)

    def _emit_alone(self, p, m):
        for tn, v3 in m["parts"]:
            for j, ax in enumerate(AXIS_PATHS[p.group]):
                path = f"/{p.group}/{ax}/{m['src']}"
                col = v3[:, j]
                if m["points"]:
                    ok = np.isfinite(col)
                    if not ok.any():
                        continue
                    self._declare(path, "points", [m["label"]], [m["color"]], sizes=GPS_MARKER)
                    self.w.scalars_(path, tn[ok], col[ok])
                else:
                    self._declare(path, "lines", [m["label"]], [m["color"]], [m["width"]])
                    self.w.scalars_(path, tn, col)
        m["parts"] = []

    # -- the series ---------------------------------------------------------------------------
    def truth(self, tr, stride=None):
        """A part of the truth (samples after the last one taken; the parts may overlap)."""
        if tr is None or not len(tr.t):
            return
        self.w.part_start()
        k0 = int(np.searchsorted(tr.t, self.truth_last_t, "right"))
        if k0 >= len(tr.t):
            return
        self.truth_last_t = float(tr.t[-1])
        t = np.asarray(tr.t[k0:], float)
        lat, lon, h = tr.lat[k0:], tr.lon[k0:], tr.h[k0:]
        zl, zo = np.degrees(lat), np.degrees(lon)
        ok = np.isfinite(zl) & np.isfinite(zo)
        if ok.any():
            z = [float(zl[ok].min()), float(zl[ok].max()), float(zo[ok].min()), float(zo[ok].max()),
                 float(zl[ok].sum()), int(ok.sum())]
            self.zoom = z if self.zoom is None else [min(self.zoom[0], z[0]), max(self.zoom[1], z[1]),
                                                     min(self.zoom[2], z[2]), max(self.zoom[3], z[3]),
                                                     self.zoom[4] + z[4], self.zoom[5] + z[5]]
        self.tracks["truth"].add(lat, lon, h)
        if getattr(tr, "sensor_errors", None) is not None:
            self.sensor_truth = tr.sensor_errors
        i = self._st("truth", stride)["stride"].idx(t)
        if not len(i):
            return
        t_ns = _ns(t[i])
        self._queue("position", "truth", t_ns, _ned(lat[i], lon[i], h[i], self.ref))
        self._queue("velocity", "truth", t_ns, np.asarray(tr.vel[k0:], float)[i])
        self._queue("attitude", "truth", t_ns, _euler_deg(np.asarray(tr.quat[k0:], float)[i]))
        for kind, field, scale in (("accel", "bias_accel", 1.0), ("gyro", "bias_gyro", RADS2DEGH)):
            b = _arr(getattr(tr, field, None), 3)
            if b is not None:
                self.has_biases = True
                self._queue(f"bias/{kind}", "truth", t_ns, b[k0:][i] * scale)

    def estimate(self, r, stride=None):
        """A part of an estimator's Result (its epochs in order, chunk after chunk)."""
        if r is None or not len(r.t):
            return
        self.w.part_start()
        name, en = r.name, entity_name(r.name)
        if self.ref is None:                       # neither truth nor GPS: the first estimate
            self.ref = (float(r.lat[0]), float(r.lon[0]), float(r.h[0]))
        c = self.colors[name]
        st = self._st(name, stride)
        if "track" not in st:
            st["track"] = _Track()
            st["extent"] = _Track(500)
            mrate = MARKER_RATE_HZ if self.rate is None else min(MARKER_RATE_HZ, self.rate)
            st["marker"] = _Stride(mrate)
        st["track"].add(r.lat, r.lon, r.h)
        st["extent"].add(r.lat, r.lon, r.h)
        i = st["stride"].idx(r.t)
        if not len(i):
            return
        t = np.asarray(r.t, float)[i]
        t_ns = _ns(t)
        st.setdefault("t_first", float(t[0]))
        st["t_last"] = float(t[-1])
        lat, lon, h = r.lat[i], r.lon[i], r.h[i]
        self._queue("position", en, t_ns, _ned(lat, lon, h, self.ref))
        self._queue("velocity", en, t_ns, np.asarray(r.vel, float)[i])
        self._queue("attitude", en, t_ns, _euler_deg(np.asarray(r.quat, float)[i]))
        sig = _arr(getattr(r, "sigma", None))
        for (kind, field, scale), sl in zip((("accel", "bias_accel", 1.0), ("gyro", "bias_gyro", RADS2DEGH)),
                                            (slice(9, 12), slice(12, 15))):
            b = _arr(getattr(r, field, None), 3)
            if b is None:
                continue
            self.has_biases = True
            bs = b[i] * scale
            self._queue(f"bias/{kind}", en, t_ns, bs)
            if sig is not None and sig.ndim == 2 and sig.shape[1] >= 15 and len(sig) == len(r.t):
                self.bias_sigma = True
                sg = sig[i, sl] * (3.0 * scale)
                for j, ax in enumerate(XYZ):
                    path = f"/bias_sigma/{kind}/{ax}/{en}"
                    self._declare(path, "lines", [f"{name} +3σ", f"{name} −3σ"], [c + [110], c + [110]], [0.75, 0.75])
                    self.w.scalars_(path, t_ns, np.column_stack([bs[:, j] + sg[:, j], bs[:, j] - sg[:, j]]))
        # moving markers (map, 3-D body) at <= MARKER_RATE_HZ of the run's epochs
        ms = st["marker"].idx(r.t)
        if len(ms):
            rr = self.rr
            tm_ns = _ns(np.asarray(r.t, float)[ms])
            ll = _latlon_deg(r.lat[ms], r.lon[ms])
            self.rec.send_columns(f"/map/{en}/marker", indexes=[self.w.time_column(tm_ns)],
                                  columns=rr.GeoPoints.columns(positions=ll, radii=np.full(len(ll), -5.0, np.float32),
                                                               colors=np.tile(np.asarray(c, np.uint8), (len(ll), 1))))
            self.w.entities.add(f"/map/{en}/marker")
            qn = rotation.quat_normalize(np.asarray(r.quat, float)[ms])
            ned_m = _ned(r.lat[ms], r.lon[ms], r.h[ms], self.ref)
            self.rec.send_columns(f"/world/{en}/body", indexes=[self.w.time_column(tm_ns)],
                                  columns=rr.Transform3D.columns(translation=ned_m.astype(np.float32),
                                                                 quaternion=rotation.quat_to_xyzw(qn).astype(np.float32)))
            self.w.entities.add(f"/world/{en}/body")
            self.w.rows += 2 * len(tm_ns)
        ex = getattr(r, "extra", None)
        x = _arr((ex or {}).get("imu_errors"))
        if x is not None and x.ndim == 2 and len(x) == len(r.t):
            self._imu_errors(name, en, c, t, t_ns, x[i], None if sig is None or len(sig) != len(r.t) else sig[i])
        if ex and "v_tilde" in ex:        # the observer's series (not a 21/27-state EKF's IMU errors)
            if name not in self.observer_names:
                self.observer_names.append(name)
            if ex.get("q_tilde") is not None and name not in self.observer_truth:
                self.observer_truth.append(name)
            _write_observer(self.w, en, name, c, t, {k: np.asarray(v)[i] for k, v in ex.items()
                                                      if isinstance(v, np.ndarray) and len(v) == len(r.t)})
        self._held_back_drift(name, t, lat, lon, h)
        self.w.part_sent()

    def _imu_errors(self, name, en, c, t, t_ns, x, sig):
        """The 21/27-state filter's scale factors / misalignments (x: the strided rows, states 15..) and
        their ±3σ (sig: the strided sigma rows, all states)."""
        for j, (g, axes, _unit, f) in enumerate(IMU_GROUPS):
            if x.shape[1] < 3 * (j + 1):
                break
            if g not in self.imu_groups:
                self.imu_groups.append(g)
            xs = x[:, 3 * j:3 * j + 3] * f
            for a, ax in enumerate(axes):
                path = f"/{g}/{ax}/{en}"
                self._declare(path, "lines", [name], [c], [1.5])
                self.w.scalars_(path, t_ns, xs[:, a])
                if sig is not None and sig.ndim == 2 and sig.shape[1] >= 18 + 3 * j:
                    sg = sig[:, 15 + 3 * j + a] * (3.0 * f)
                    path = f"/imu_sigma/{g}/{ax}/{en}"
                    self._declare(path, "lines", [f"{name} +3σ", f"{name} −3σ"], [c + [110], c + [110]], [0.75, 0.75])
                    self.w.scalars_(path, t_ns, np.column_stack([xs[:, a] + sg, xs[:, a] - sg]))
        a, b = float(t[0]), float(t[-1])
        self.imu_span = (a, b) if self.imu_span is None else (min(self.imu_span[0], a), max(self.imu_span[1], b))

    def _imu_truth(self):
        """The generator's drawn scale factors / misalignments as constant lines over the estimates' span."""
        if not self.imu_groups or self.sensor_truth is None or self.imu_span is None:
            return
        from .metrics import imu_state_truth

        xt = imu_state_truth(self.sensor_truth, 27)
        t_ns = _ns(np.array(self.imu_span, float))
        for j, (g, axes, _unit, f) in enumerate(IMU_GROUPS):
            if g not in self.imu_groups:
                continue
            for a, ax in enumerate(axes):
                path = f"/{g}/{ax}/truth"
                self._declare(path, "lines", ["truth"], [TRUTH_COLOR], [1.0])
                self.w.scalars_(path, t_ns, np.full(2, xt[3 * j + a] * f))

    def errors(self, name, es, stride=None):
        """A part of an estimator's error series (metrics.ErrorSeries) against the truth."""
        if es is None or _get(es, "t") is None or not len(es.t):
            return
        self.w.part_start()
        self.colors.setdefault(name, PALETTE[len(self.colors) % len(PALETTE)])
        en, c = entity_name(name), self.colors[name]
        e = self.err.setdefault(name, {"groups": {}, "bins": {}, "nees": False, "att": False,
                                       "nees_stride": _Stride(self.rate)})
        present = error_groups(es)
        for g, has in present.items():
            e["groups"][g] = e["groups"].get(g, False) or has
        st = self._st(("errors", name), stride)
        i = st["stride"].idx(es.t)
        self._range_bins(e, es, present)
        if len(i):
            t = np.asarray(es.t, float)[i]
            t_ns = _ns(t)
            for group, field, sfield, scale in ERROR_GROUPS:
                if group not in present:
                    continue
                x = _arr(_get(es, field), 3)[i] * scale
                if field == "att":
                    x = _wrapped(x / RAD2DEG) * RAD2DEG
                sg = _arr(_get(es, sfield), 3)[i] * scale if present[group] else None
                path = f"/error/{en}/{group}"
                if path not in self.plots_declared:
                    self.plots_declared.add(path)
                    _envelope(self.w, path, f"{name} error", c, t_ns, x, sg, AXIS_LABELS[group])
                else:
                    self._envelope_rows(path, t_ns, x, sg)
            att = _arr(_get(es, "att"), 3)
            if att is not None and len(att) == len(es.t):
                e["att"] = True
                self._queue("attitude_error", en, t_ns, _wrapped(att[i]) * RAD2DEG)
            self._outage_rows(name, t, _arr(_get(es, "pos"), 3), i)
        nees, nt = _get(es, "nees"), _get(es, "nees_t")
        if nees is not None and nt is not None and len(nees) == len(nt) and len(nt):
            e["nees"] = True
            k = e["nees_stride"].idx(nt)
            if len(k):
                tn = _ns(np.asarray(nt, float)[k])
                v = np.asarray(nees, float)[k]
                b = _get(es, "nees_bounds")
                path = f"/nees/{en}"
                if b is not None and len(b) == 2:
                    self._declare(path, "lines", ["NEES", "lower 95%", "upper 95%"], [c, BOUND_COLOR, BOUND_COLOR],
                                  [1.5, 1.0, 1.0])
                    self.w.scalars_(path, tn, np.column_stack([v, np.full_like(v, float(b[0])),
                                                               np.full_like(v, float(b[1]))]))
                else:
                    self._declare(path, "lines", ["NEES"], [c])
                    self.w.scalars_(path, tn, v)
        self.w.part_sent()

    def _envelope_rows(self, path, t_ns, err, sig):
        if sig is not None:
            v = np.empty((len(err), 9))
            v[:, 0::3] = err
            np.multiply(sig, 3.0, out=v[:, 1::3])
            np.multiply(sig, -3.0, out=v[:, 2::3])
            self.w.scalars_(path, t_ns, v)
        else:
            self.w.scalars_(path, t_ns, err)

    #: bins of the error views' ranges over the run's span
    RANGE_BINS = 2000

    def _range_bins(self, e, es, present):
        """Per error group with σ, per bin of the run's span, the largest of 3σ and |error| per axis:
        the ranges of :func:`error_view_ranges` at the end, counting the bin that holds its cut (the
        first 5 % of the run) after it."""
        t = np.asarray(es.t, float)
        t0, t1 = self.span if self.span is not None else (float(t[0]), float(t[-1]))
        width = max((t1 - t0) / self.RANGE_BINS, 1e-9)
        b = np.clip(((t - t0) / width).astype(np.int64), 0, self.RANGE_BINS)
        for group, field, sfield, scale in ERROR_GROUPS:
            if not present.get(group):
                continue
            x, sg = _arr(_get(es, field), 3), _arr(_get(es, sfield), 3)
            if field == "att":
                x = _wrapped(x)
            with np.errstate(all="ignore"):
                lim = np.fmax(3.0 * np.abs(sg), np.abs(x)) * scale
            bins = e["bins"].get(group)
            if bins is None:         # allocated once: (a dict of (3,) arrays, filled as the run went, left
                # small blocks among each chunk's large temporaries: the heap kept growing, ~2 MB a chunk)
                bins = e["bins"][group] = (np.full((self.RANGE_BINS + 1, 3), np.nan),
                                           np.zeros(self.RANGE_BINS + 1, dtype=bool))
            starts = np.flatnonzero(np.concatenate([[True], b[1:] != b[:-1]]))   # t in order: runs of a bin
            mx = np.fmax.reduceat(lim, starts, axis=0)
            k = b[starts]                     # one run per bin when t is in order; fmax.at also takes repeats
            arr, seen = bins
            np.fmax.at(arr, k, mx)            # arr starts NaN: fmax(NaN, x) = x
            seen[k] = True
        e.setdefault("t_first", float(t[0]))
        e["t_last"] = float(t[-1])

    def _error_ranges(self, e):
        t0, t1 = e.get("t_first"), e.get("t_last")
        if t0 is None or t1 is None or not t1 > t0:
            return {}
        s0, s1 = self.span if self.span is not None else (t0, t1)
        width = max((s1 - s0) / self.RANGE_BINS, 1e-9)
        cut_bin = int(np.clip(((t0 + 0.05 * (t1 - t0)) - s0) // width, 0, self.RANGE_BINS))
        out = {}
        for group, (arr, seen) in e["bins"].items():
            sel = seen.copy()
            sel[:cut_bin] = False
            if not sel.any():
                continue
            with np.errstate(all="ignore"):
                lim = np.nanmax(arr[sel], axis=0)
            out[group] = [nice_half_range(float(x)) for x in lim]
        return out

    def _windows_of(self, name):
        return [(o.get("windows") or [], o.get("held_back")) for o in self.outages if name in o.get("names", ())]

    def _outage_rows(self, name, t, pos, i):
        """The error in each outage window against the truth (``/outage/<est>/...``), as it comes."""
        if pos is None:
            return
        for windows, _ in self._windows_of(name):
            if not windows:
                continue
            m = _in_windows(t, windows)
            if m.any():
                d = np.asarray(pos, float)[i][m]
                self._outage_send(name, t[m], d)

    def _outage_send(self, name, t, d):
        en, c = entity_name(name), self.colors.get(name, PALETTE[0])
        tn = _ns(t)
        self._declare(f"/outage/{en}/horizontal", "points", [f"{name} horizontal"], [c], markers="circle", sizes=2.0)
        self.w.scalars_(f"/outage/{en}/horizontal", tn, np.hypot(d[:, 0], d[:, 1]))
        self._declare(f"/outage/{en}/height", "points", [f"{name} |height|"], [c], markers="circle", sizes=2.0)
        self.w.scalars_(f"/outage/{en}/height", tn, np.abs(d[:, 2]))
        self.outage_names.add(name)

    def _held_back_drift(self, name, t, lat, lon, h):
        """Without a truth: the estimate at the held-back fixes inside the windows (interpolated
        between the display epochs, the last one of the part before included) against them."""
        if self.has_truth:
            return
        st = self.state[name]
        prev = st.get("held_prev")
        st["held_prev"] = (t[-1:], lat[-1:], lon[-1:], h[-1:])
        for windows, held in self._windows_of(name):
            if not windows or held is None or not len(held.t):
                continue
            ht = np.asarray(held.t, float)
            lo = prev[0][0] if prev is not None else -math.inf
            m = _in_windows(ht, windows) & (ht > lo) & (ht <= t[-1])
            if not m.any():
                continue
            if prev is not None:
                tt, la, lo_, hh = (np.concatenate([a, b]) for a, b in zip(prev, (t, lat, lon, h)))
            else:
                tt, la, lo_, hh = t, lat, lon, h
            self._held_pending(name, ht[m], tt, la, lo_, hh, held, m)

    def _held_pending(self, name, ht, tt, la, lo_, hh, held, m):
        est = _ned(np.interp(ht, tt, la), np.interp(ht, tt, lo_), np.interp(ht, tt, hh), self.ref)
        d = est - _ned(np.asarray(held.lat)[m], np.asarray(held.lon)[m], np.asarray(held.h)[m], self.ref)
        self._outage_send(name, ht, d)

    # -- the end ------------------------------------------------------------------------------
    def finish_estimator(self, name, innovations=None, meta=None):
        """What the estimator's run gives at its end: its innovations and meta (aiding records, IMU gaps)."""
        self.innovations[name] = innovations
        self.metas[name] = meta or {}
        for p in self.plots.values():
            m = p.get(entity_name(name))
            if m is not None:
                m["done"] = True
                self._emit(p)

    def close(self, gps=None, props=None):
        """The rest (see the class) and the file renamed into place; ``props``: recording properties
        known only at the end (the input's hash). Returns the stats."""
        import sys

        rr, w = self.rr, self.w
        try:
            p = _clean_props(props)
            if p:
                self.rec.send_property("insgps", rr.AnyValues(**p))
            for p in self.plots.values():
                for m in p.members:
                    m["done"] = True
            self._imu_truth()
            # GPS fixes: points on their own entities
            if gps is not None and len(gps.t):
                gs = _stride(gps.t, self.rate)
                t_ns = _ns(np.asarray(gps.t, float)[::gs])
                ned = _ned(gps.lat[::gs], gps.lon[::gs], gps.h[::gs], self.ref)
                for g, v in (("position", ned), ("velocity", _arr(getattr(gps, "vel", None), 3))):
                    if v is None:
                        continue
                    p = self.plots[g]
                    m = p.add_member("gps", "GPS", GPS_COLOR, 1.5, None, points=True)
                    m["parts"].append((t_ns, v if g == "position" else v[::gs]))
                k = _track_stride(len(gps.t), 20000)
                w.static("/map/gps", rr.GeoPoints(lat_lon=_latlon_deg(gps.lat[::k], gps.lon[::k]),
                                                  radii=rr.Radius.ui_points(1.5), colors=[GPS_COLOR]))
                w.static("/world/gps", rr.Points3D(_ned(gps.lat[::k], gps.lon[::k], gps.h[::k], self.ref)
                                                   .astype(np.float32), colors=[GPS_COLOR],
                                                   radii=rr.Radius.ui_points(1.5)))
            for p in self.plots.values():
                self._emit(p, final=True)
            w.flush()
            # static tracks
            if self.has_truth and self.tracks["truth"].n:
                lat, lon, h = self.tracks["truth"].vertices()
                w.static("/map/truth", rr.GeoLineStrings(lat_lon=[_latlon_deg(lat, lon)],
                                                         radii=rr.Radius.ui_points(1.5), colors=[TRUTH_COLOR]))
                w.static("/world/truth_path", rr.LineStrips3D([_ned(lat, lon, h, self.ref).astype(np.float32)],
                                                              colors=[TRUTH_COLOR], radii=rr.Radius.ui_points(1.0)))
            extent = 0.0
            for n in self.names:
                st = self.state.get(n)
                if st and "extent" in st and st["extent"].n:
                    e = _ned(*st["extent"].vertices(), self.ref)
                    extent = max(extent, float(np.max(np.ptp(e, axis=0))))
            for n in self.names:
                st = self.state.get(n)
                if not st or "track" not in st or not st["track"].n:
                    continue
                en, c = entity_name(n), self.colors[n]
                lat, lon, h = st["track"].vertices()
                w.static(f"/map/{en}", rr.GeoLineStrings(lat_lon=[_latlon_deg(lat, lon)], radii=rr.Radius.ui_points(2.0),
                                                         colors=[c]))
                w.static(f"/world/{en}/path", rr.LineStrips3D([_ned(lat, lon, h, self.ref).astype(np.float32)],
                                                              colors=[c], radii=rr.Radius.ui_points(1.0)))
                hs = _body_scale(extent) * np.array([2.0, 1.0, 0.5])
                w.static(f"/world/{en}/body/box", rr.Boxes3D(half_sizes=[hs], colors=[c + [140]], fill_mode="solid"))
                w.static(f"/world/{en}/body/axes", rr.Arrows3D(vectors=np.diag([2.0 * hs[0]] * 3),
                                                               colors=[[255, 0, 0], [0, 255, 0], [0, 0, 255]]))
            # innovations, aiding, the held-back fixes, the legend
            w.max_rate_hz = self.rate
            for n in self.names:
                inn = self.innovations.get(n)
                en, c = entity_name(n), self.colors[n]
                if inn is not None and len(getattr(inn, "t", ())):
                    _write_innovations(w, en, n, c, inn)
                aid = (self.metas.get(n) or {}).get("aiding")
                if aid:
                    st = self.state.get(n, {})
                    t_res = np.array([st["t_first"], st["t_last"]]) if "t_first" in st else np.empty(0)
                    _write_aiding(w, en, c, t_res, aid)
            self._held_back_tail()
            held_extent = self._write_held_back()
            results = [SimpleResult(n) for n in self.names if self.state.get(n, {}).get("track") is not None]
            _write_legend(w, _Presence(self.has_truth, gps), results, self.colors, self.ref,
                          max(extent, held_extent), bool(held_extent))
            _write_gap_events(w, [SimpleResult(n, self.metas.get(n) or {}) for n in self.names])
            w.flush()
            self.rec.send_blueprint(self._blueprint(gps), make_active=False, make_default=True)
        except BaseException:
            self._exit(*sys.exc_info())
            raise
        self._exit(None, None, None)
        size = os.path.getsize(self.path)
        return {"path": str(self.path), "entities": len(w.entities), "rows": int(w.rows), "scalars": int(w.scalars),
                "bytes": int(size), "seconds": round(_time.perf_counter() - self.t_start, 3),
                "max_rate_hz": self.rate}

    def abort(self):
        import sys

        try:
            raise RuntimeError("recording aborted")
        except RuntimeError:
            self._exit(*sys.exc_info())

    def _held_back_tail(self):
        """Without a truth: held-back fixes after an estimator's last display epoch (held at it)."""
        if self.has_truth:
            return
        for n in self.names:
            st = self.state.get(n) or {}
            prev = st.get("held_prev")
            if prev is None:
                continue
            for windows, held in self._windows_of(n):
                if not windows or held is None or not len(held.t):
                    continue
                ht = np.asarray(held.t, float)
                m = _in_windows(ht, windows) & (ht > prev[0][0])
                if m.any():
                    self._held_pending(n, ht[m], *prev, held, m)

    def _write_held_back(self) -> float:
        rr, w = self.rr, self.w
        hb = _held_back(self.outages)
        if hb is None:
            return 0.0
        t, lat, lon, h = hb
        ned = _ned(lat, lon, h, self.ref)
        extent = float(np.max(np.ptp(ned, axis=0))) if len(ned) > 1 else 0.0
        for j, (ax, _) in enumerate(NED_AXES):
            path = f"/held_back/position/{ax}"
            w.points(path, ["held-back GPS"], [HELD_COLOR], markers="cross", sizes=3.0)
            w.scalars_(path, _ns(t), ned[:, j])
        w.static("/map/held_back", rr.GeoPoints(lat_lon=_latlon_deg(lat, lon), radii=rr.Radius.ui_points(2.5),
                                                colors=[HELD_COLOR]))
        w.static("/world/held_back", rr.Points3D(ned.astype(np.float32), colors=[HELD_COLOR],
                                                 radii=rr.Radius.ui_points(2.0)))
        return extent

    def _blueprint(self, gps):
        names = [n for n in self.names if self.state.get(n, {}).get("track") is not None]
        errs = {n: e for n, e in self.err.items()}
        if self.zoom is not None:
            z = self.zoom
            zoom = _zoom_of(z[0], z[1], z[2], z[3], z[4] / z[5])
        elif gps is not None and len(gps.t):
            zoom = map_zoom(gps.lat, gps.lon)
        elif names:
            zoom = map_zoom(*self.state[names[0]]["track"].vertices()[:2])
        else:
            zoom = 15.0
        aiding = {}
        for n in names:
            r = SimpleResult(n, self.metas.get(n) or {})
            if aiding_sources(r):
                aiding[n] = {k: r.meta["aiding"]["records"][k]["components"] for k in aiding_sources(r)}
        return make_blueprint(
            names, has_truth=self.has_truth, has_gps=gps is not None, has_biases=self.has_biases,
            error_names=list(errs), innov_names=[n for n in names if self.innovations.get(n) is not None
                                                 and len(self.innovations[n].t)],
            error_sigma={n: e["groups"] for n, e in errs.items()},
            nees_names=[n for n, e in errs.items() if e["nees"]], zoom=zoom,
            compare_names=[n for n, e in errs.items() if e["att"]], observer_names=self.observer_names,
            observer_truth=self.observer_truth, aiding=aiding,
            outage_names=[n for o in self.outages if o.get("windows") for n in o.get("names", ())
                          if n in names and (n in errs or (o.get("held_back") is not None and len(o["held_back"].t)))],
            has_held_back=_held_back(self.outages) is not None, bias_sigma=self.bias_sigma,
            imu_groups=list(self.imu_groups),
            error_ranges=self.error_ranges if self.error_ranges is not None else
            {n: self._error_ranges(e) for n, e in errs.items()},
            innov_ranges={n: innovation_view_ranges(self.innovations[n]) for n in names
                          if self.innovations.get(n) is not None})


def _zoom_of(lat_min, lat_max, lon_min, lon_max, lat_mean, view_px=1000.0):
    """:func:`map_zoom` from the extremes and the mean latitude of a track [deg]."""
    span = max(lat_max - lat_min, (lon_max - lon_min) * math.cos(math.radians(lat_mean)), 1e-6)
    return float(np.clip(math.log2(360.0 * view_px / (256.0 * 1.5 * span)), 1.0, 18.0))


class SimpleResult:
    """An estimator's name and meta, for the legend and the gap events at the end."""

    def __init__(self, name, meta=None):
        self.name, self.meta = name, meta or {}


class _Presence:
    """What the legend asks of the log."""

    def __init__(self, has_truth, gps):
        self.truth = True if has_truth else None
        self.gps = gps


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
