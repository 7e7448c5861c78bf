"""Static report of a replay or a Monte-Carlo campaign: ``DIR/index.html`` with PNG figures.

``insgps replay LOG --report DIR`` and ``insgps montecarlo ... --report DIR`` write, without a GPU,
a display or a network (matplotlib's Agg canvas, no pyplot state):

* ``DIR/index.html``: one self-contained page (the figures embedded as ``data:`` PNGs, inline CSS,
  no script, no external resource): the figures, the summary table and the provenance (command,
  tool version, input file and its SHA-256, the resolved tuning TOML);
* ``DIR/*.png``: the same figures as files (for a paper or a CI artifact).

Replay figures: the track (local North/East, metres from the reference point) with the GNSS
fixes, the outage windows and the held-back fixes; per estimator, the errors with their ±3σ per
axis (with a truth), the NIS with the χ² gate and the rejected fixes, the bias estimates with ±3σ;
the drift per outage window. Campaign figures: the run-averaged NEES and NIS with their N-run
bands, and the RMS error over the runs against the mean σ per component.

The writer is fed the pipeline's results at the display rate (the statistics were computed at the
full rate before); it computes nothing but what it draws. Every file is written to a temporary
name and renamed; ``index.html`` last.
"""

from __future__ import annotations

import base64
import html
import io
import math
import os
from pathlib import Path

import numpy as np

from . import __version__
from .local_frame import display_origin as _reference, to_local_ned as _ned

RAD2DEG = 180.0 / math.pi
RADS2DEGH = RAD2DEG * 3600.0
PALETTE = ["#1e78ff", "#ff961e", "#dc3cc8", "#00b4b4", "#9670ff", "#b4aa00", "#8c5a28", "#ff6e96"]
TRUTH = "#555555"
GPS = "#00a000"
HELD = "#ff6a00"
SIGMA = "#e05050"
OUTAGE = "#ffb060"
DPI = 100


#: the rows of one series (an estimator's epochs, the truth) the report keeps at most: a figure is
#: 1500 pixels wide, and the series are held until the end of the run (20 000 rows of an estimator
#: with its errors are ~8 MB, whatever the log's length)
REPORT_ROWS = 20_000


def report_stride(stride: int, n: int) -> int:
    """The stride of a series of ``n`` samples in the report: the display ``stride`` (the recording's),
    times the factor that keeps it to at most REPORT_ROWS rows."""
    stride = max(int(stride), 1)
    rows = math.ceil(int(n) / stride)
    return stride * max(1, math.ceil(rows / REPORT_ROWS))


class StridedTruth:
    """Every ``stride``-th truth sample from the first (the samples recording.decimate_log keeps of the
    whole truth at that stride), gathered from the truth parts of the chunks (which may overlap)."""

    def __init__(self, stride: int):
        self.s, self.n, self.last_t, self.parts = max(int(stride), 1), 0, -math.inf, []

    def add(self, tr) -> None:
        if tr is None or not len(tr.t):
            return
        k0 = int(np.searchsorted(tr.t, self.last_t, "right"))
        m = len(tr.t) - k0
        if m <= 0:
            return
        import dataclasses

        from .chunks import _sl
        from .recording import _strided_copy

        a = k0 + (-self.n) % self.s
        if a < len(tr.t):
            part = _sl(dataclasses.replace(tr, sensor_errors=None), a, len(tr.t))
            self.parts.append(_strided_copy(part, self.s, len(part.t)))
        self.n += m
        self.last_t = float(tr.t[-1])

    def truth(self):
        from .chunks import concat
        from .log import Truth

        return concat(self.parts, Truth)


# ------------------------------------------------------------------------------------------------
# output checks and files
def check_report_dir(report_dir, force: bool = False) -> Path:
    """Before a run: DIR's parent must exist, DIR must not be a file, DIR/index.html must not exist
    without ``force``; DIR is created when missing."""
    from .errors import OutputError

    d = Path(report_dir)
    parent = os.path.dirname(os.path.abspath(d))
    if not os.path.isdir(parent):
        raise OutputError(f"{report_dir}: folder {parent} does not exist")
    if d.exists() and not d.is_dir():
        raise OutputError(f"{report_dir} exists and is not a folder")
    if (d / "index.html").exists() and not force:
        raise OutputError(f"{d / 'index.html'} exists; use --force to overwrite")
    try:
        d.mkdir(exist_ok=True)
    except OSError as e:
        raise OutputError(f"cannot create {report_dir}: {e.strerror or e}") from None
    return d


def _write_bytes(path: Path, data: bytes) -> None:
    from .io.atomic import atomic_output

    with atomic_output(path, force=True) as tmp:
        Path(tmp).write_bytes(data)


def _figure(w_in, h_in):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w_in, h_in), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    return buf.getvalue()


class _Page:
    """The figures and sections of one report, written at the end."""

    def __init__(self, title):
        self.title = title
        self.sections: list[str] = []
        self.files: dict[str, bytes] = {}

    def figure(self, name: str, fig, caption: str, heading: str | None = None):
        data = _png(fig)
        self.files[name] = data
        b64 = base64.b64encode(data).decode("ascii")
        h = f"<h2>{html.escape(heading)}</h2>\n" if heading else ""
        self.sections.append(
            f'{h}<figure id="{html.escape(name.removesuffix(".png"))}"><img alt="{html.escape(caption)}" '
            f'src="data:image/png;base64,{b64}"><figcaption>{html.escape(caption)} '
            f'(<a href="{html.escape(name)}">{html.escape(name)}</a>)</figcaption></figure>')

    def raw(self, text: str):
        self.sections.append(text)

    def write(self, out_dir) -> Path:
        d = Path(out_dir)
        for name, data in self.files.items():
            _write_bytes(d / name, data)
        page = (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
                f"<title>{html.escape(self.title)}</title>\n<style>{CSS}</style></head>\n<body>\n"
                f"<h1>{html.escape(self.title)}</h1>\n" + "\n".join(self.sections) + "\n</body></html>\n")
        p = d / "index.html"
        _write_bytes(p, page.encode("utf-8"))
        return p


CSS = """body{font-family:sans-serif;margin:1.5em auto;max-width:1560px;color:#222}
h1{font-size:1.5em}h2{font-size:1.2em;margin-top:1.6em;border-bottom:1px solid #ccc}
figure{margin:0.8em 0}img{max-width:100%;height:auto;border:1px solid #ddd}
figcaption{font-size:0.85em;color:#555}
table{border-collapse:collapse;font-size:0.85em;margin:0.5em 0}
td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}th{background:#f2f2f2}
td.l,th.l{text-align:left}pre{background:#f6f6f6;padding:0.6em;overflow:auto;font-size:0.8em}
.verdict-bad{color:#b00}.verdict-ok{color:#070}"""


# ------------------------------------------------------------------------------------------------
def _shade(ax, windows, label=True):
    for i, (a, b) in enumerate(windows or ()):
        ax.axvspan(a, b, color=OUTAGE, alpha=0.25, lw=0, label="GNSS outage" if label and i == 0 else None)


def _band(ax, t, center, half, color, label):
    ok = np.isfinite(half)
    if ok.any():
        ax.fill_between(t, center - half, center + half, where=ok, color=color, alpha=0.18, lw=0, label=label)
        ax.plot(t, center + half, color=color, lw=0.6, alpha=0.8)
        ax.plot(t, center - half, color=color, lw=0.6, alpha=0.8)


def _fmt(v, p=3):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    v = float(v)
    return f"{v:.{p}f}" if abs(v) < 10 ** 6 else f"{v:.4g}"


def _table(header, rows, left_cols=1) -> str:
    th = "".join(f'<th class="l">{html.escape(h)}</th>' if i < left_cols else f"<th>{html.escape(h)}</th>"
                 for i, h in enumerate(header))
    body = []
    for r in rows:
        body.append("<tr>" + "".join(f'<td class="l">{c}</td>' if i < left_cols else f"<td>{c}</td>"
                                     for i, c in enumerate(r)) + "</tr>")
    return f"<table><tr>{th}</tr>\n" + "\n".join(body) + "</table>"


def _provenance(props: dict) -> str:
    rows = []
    for k, label in (("tool_version", "insgps"), ("command_line", "command"), ("input_file", "input"),
                     ("input_sha256", "input SHA-256"), ("preset", "tuning preset"), ("init", "initialisation"),
                     ("seed", "seed"), ("scenario", "scenario"), ("runs", "runs")):
        v = props.get(k)
        if v is not None:
            rows.append(f'<tr><th class="l">{label}</th><td class="l"><code>{html.escape(str(v))}</code></td></tr>')
    out = "<h2>Provenance</h2>\n<table>" + "\n".join(rows) + "</table>"
    if props.get("config_toml"):
        out += "\n<h3>Resolved configuration</h3>\n<pre>" + html.escape(str(props["config_toml"])) + "</pre>"
    return out


# ------------------------------------------------------------------------------------------------
# replay
def write_replay_report(out_dir, log, results, errors=None, summaries=(), props=None, passes=None,
                        gate_probability=None) -> Path:
    """Write ``out_dir/index.html`` and its figures for a replay.

    ``results``: the estimators' Results (display rate is enough; ``sigma`` kept for the bias
    envelopes); ``errors``: {name: metrics.ErrorSeries} with a truth; ``summaries``: the pipeline's
    per-estimator summaries; ``passes``: [{"names": [estimator names of the pass], "windows":
    [(start, end)], "held_back": Gps or None}] of --gnss-outage; ``gate_probability``: the filter's
    χ² gate ([gps] gate_probability; 0/None = no gate drawn). Returns the index path."""
    errors = dict(errors or {})
    props = dict(props or {})
    passes = list(passes or [])
    results = list(results)
    colors = {r.name: PALETTE[i % len(PALETTE)] for i, r in enumerate(results)}
    windows_of = {}
    for p in passes:
        for n in p.get("names", ()):
            windows_of[n] = p.get("windows") or []
    all_windows = passes[0].get("windows") if len(passes) == 1 else []
    src = os.path.basename(str(props.get("input_file") or (log.meta or {}).get("source") or "log"))
    page = _Page(f"insgps replay: {', '.join(r.name for r in results)} on {src}")
    page.raw(_replay_intro(log, results, summaries, passes))
    ref = _reference(log, results)

    page.raw("<h2>Summary</h2>\n" + _summary_tables(summaries))
    page.figure("track.png", _track_figure(log, results, colors, ref, passes),
                "Track, North/East metres from the reference point: truth, estimates, GNSS fixes (small dots), "
                "outage windows (orange) and the fixes held back by --gnss-outage (×)", heading="Track")
    if any(s.get("outages", {}).get("windows") for s in summaries):
        page.figure("outage_drift.png", _drift_figure(log, results, errors, summaries, passes, colors),
                    "Drift in each GNSS outage: horizontal error against the time since the outage began, and the "
                    "per-outage maximum (horizontal, height)", heading="GNSS outages")
        page.raw(_outage_tables(summaries))
    for r in results:
        es = errors.get(r.name)
        w = windows_of.get(r.name, all_windows)
        if es is not None and getattr(es, "t", None) is not None:
            page.figure(f"errors_{_slug(r.name)}.png", _error_figure(r.name, es, colors[r.name], w),
                        f"{r.name}: error against the truth with ±3σ, per axis (position, velocity, attitude)",
                        heading=f"{r.name}: errors")
        inn = getattr(r, "innovations", None)
        if inn is not None and len(inn.t) and np.isfinite(np.asarray(inn.nis, float)).any():
            page.figure(f"nis_{_slug(r.name)}.png", _nis_figure(r.name, inn, colors[r.name], w, gate_probability),
                        f"{r.name}: NIS per fix, the χ² gate and the 95 % single-fix band; rejected fixes ×",
                        heading=f"{r.name}: innovations")
        if getattr(r, "bias_accel", None) is not None or getattr(r, "bias_gyro", None) is not None:
            page.figure(f"biases_{_slug(r.name)}.png", _bias_figure(r, log, colors[r.name], w),
                        f"{r.name}: bias estimates with ±3σ" + (" and the truth" if log.truth is not None and
                                                               log.truth.bias_accel is not None else ""),
                        heading=f"{r.name}: biases")
    page.raw(_provenance(props))
    return page.write(out_dir)


def _slug(name):
    import re

    return re.sub(r"[^A-Za-z0-9_.\-]", "_", name)


def _replay_intro(log, results, summaries, passes):
    n_gps = 0 if log.gps is None else len(log.gps.t)
    dur = max((float(r.t[-1] - r.t[0]) for r in results if len(r.t)), default=0.0)
    items = [f"{len(results)} estimator{'s' if len(results) != 1 else ''} over {dur:.1f} s",
             f"{n_gps} GNSS fixes", "truth: " + ("yes" if log.truth is not None else "no (errors not available)")]
    held = sum(0 if p.get("held_back") is None else len(p["held_back"].t) for p in passes)
    wins = sum(len(p.get("windows") or ()) for p in passes)
    if wins:
        items.append(f"{wins} GNSS outage windows, {held} fixes held back")
    return "<p>" + "; ".join(html.escape(x) for x in items) + ".</p>"


def _track_figure(log, results, colors, ref, passes):
    fig = _figure(10, 7.5)
    ax = fig.add_subplot()
    gps = log.gps
    if gps is not None and len(gps.t):
        g = _ned(gps.lat, gps.lon, gps.h, ref)
        ax.scatter(g[:, 1], g[:, 0], s=3, color=GPS, alpha=0.6, lw=0, zorder=1, label=f"GNSS fixes ({len(gps.t)})")
    tr = log.truth
    if tr is not None and len(tr.t):
        p = _ned(tr.lat, tr.lon, tr.h, ref)
        ax.plot(p[:, 1], p[:, 0], color=TRUTH, lw=2.2, alpha=0.7, zorder=2, label="truth")
    base = None
    for r in results:
        p = _ned(r.lat, r.lon, r.h, ref)
        ax.plot(p[:, 1], p[:, 0], color=colors[r.name], lw=1.0, zorder=3, label=r.name)
        if base is None:
            base = (np.asarray(r.t, float), p)
    first_o, first_h = True, True
    for k, ps in enumerate(passes):
        if base is not None:
            t, p = base
            for a, b in ps.get("windows") or ():
                m = (t >= a) & (t < b)
                if m.any():
                    ax.plot(p[m, 1], p[m, 0], color=OUTAGE, lw=6, alpha=0.45, zorder=2.5, solid_capstyle="round",
                            label="GNSS outage" if first_o else None)
                    first_o = False
        hb = ps.get("held_back")
        if hb is not None and len(hb.t):
            q = _ned(hb.lat, hb.lon, hb.h, ref)
            ax.scatter(q[:, 1], q[:, 0], s=22, marker="x", color=HELD, lw=1.0, zorder=4,
                       label=f"held-back fixes ({sum(len(x['held_back'].t) for x in passes if x.get('held_back') is not None)})"
                       if first_h else None)
            first_h = False
    ax.set_xlabel("East [m]")
    ax.set_ylabel("North [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=9)
    return fig


ERROR_ROWS = (("position", "pos", "sigma_pos", 1.0, ("N", "E", "D"), "m"),
              ("velocity", "vel", "sigma_vel", 1.0, ("N", "E", "D"), "m/s"),
              ("attitude", "att", "sigma_att", RAD2DEG, ("roll", "pitch", "yaw"), "deg"))


def _error_figure(name, es, color, windows):
    fig = _figure(15, 9)
    axs = fig.subplots(3, 3, sharex=True)
    t = np.asarray(es.t, float)
    for i, (group, key, skey, sc, labels, unit) in enumerate(ERROR_ROWS):
        e = getattr(es, key, None)
        s = getattr(es, skey, None)
        for j in range(3):
            ax = axs[i, j]
            _shade(ax, windows, label=(i == 0 and j == 0))
            if e is not None:
                if s is not None:
                    _band(ax, t, np.zeros_like(t), 3 * np.asarray(s, float)[:, j] * sc, SIGMA, "±3σ" if i + j == 0 else None)
                ax.plot(t, np.asarray(e, float)[:, j] * sc, color=color, lw=0.9, label="error" if i + j == 0 else None)
            ax.set_title(f"{labels[j]} {group} error [{unit}]", fontsize=10)
            ax.grid(True, alpha=0.3)
            if i == 2:
                ax.set_xlabel("t [s]")
    axs[0, 0].legend(loc="upper right", fontsize=8)
    fig.suptitle(f"{name}: estimate − truth, ±3σ")
    return fig


def _nis_figure(name, inn, color, windows, gate_probability):
    from . import chisq

    fig = _figure(15, 4.5)
    ax = fig.add_subplot()
    t = np.asarray(inn.t, float)
    nis = np.asarray(inn.nis, float)
    dof = np.asarray(inn.dof, float)
    acc = np.asarray(inn.accepted, bool)
    ok = np.isfinite(nis) & (dof > 0)
    _shade(ax, windows)
    if ok.any():
        d = dof[ok].astype(int)
        lo, hi = chisq.ppf(0.025, d), chisq.ppf(0.975, d)
        ax.fill_between(t[ok], lo, hi, step="mid", color="#9ecae1", alpha=0.35, lw=0, label="95 % band of one fix")
        if gate_probability and 0 < gate_probability < 1:
            ax.step(t[ok], chisq.ppf(gate_probability, d), where="mid", color="#b00000", lw=1.0, ls="--",
                    label=f"χ² gate (p = {gate_probability:g})")
        good = ok & acc
        ax.plot(t[good], nis[good], ".", ms=2.5, color=color, label=f"NIS, used ({int(good.sum())})")
        rej = ok & ~acc
        if rej.any():
            ax.plot(t[rej], nis[rej], "x", ms=6, color="#d00000", label=f"rejected ({int(rej.sum())})")
        ax.set_yscale("log")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("NIS [-]")
    ax.grid(True, alpha=0.3, which="both")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"{name}: normalised innovation squared")
    return fig


def _bias_figure(r, log, color, windows):
    fig = _figure(15, 6.5)
    axs = fig.subplots(2, 3, sharex=True)
    t = np.asarray(r.t, float)
    sig = None if getattr(r, "sigma", None) is None else np.asarray(r.sigma, float)
    tr = log.truth
    for i, (key, sl, sc, unit, label) in enumerate((("bias_accel", slice(9, 12), 1.0, "m/s²", "accel"),
                                                     ("bias_gyro", slice(12, 15), RADS2DEGH, "deg/h", "gyro"))):
        b = getattr(r, key, None)
        for j, a in enumerate("xyz"):
            ax = axs[i, j]
            _shade(ax, windows, label=(i == 0 and j == 0))
            if tr is not None and getattr(tr, key, None) is not None:
                ax.plot(tr.t, np.asarray(getattr(tr, key), float)[:, j] * sc, color=TRUTH, lw=1.2,
                        label="truth" if i + j == 0 else None)
            if b is not None:
                v = np.asarray(b, float)[:, j] * sc
                if sig is not None and sig.shape[1] >= 15:
                    _band(ax, t, v, 3 * sig[:, sl][:, j] * sc, SIGMA, "±3σ" if i + j == 0 else None)
                ax.plot(t, v, color=color, lw=1.0, label="estimate" if i + j == 0 else None)
            ax.set_title(f"{label} bias {a} [{unit}]", fontsize=10)
            ax.grid(True, alpha=0.3)
            if i == 1:
                ax.set_xlabel("t [s]")
    axs[0, 0].legend(loc="upper right", fontsize=8)
    fig.suptitle(f"{r.name}: bias estimates")
    return fig


def _drift_figure(log, results, errors, summaries, passes, colors):
    fig = _figure(15, 5)
    ax1, ax2 = fig.subplots(1, 2, width_ratios=[3, 2])
    by_name = {r.name: r for r in results}
    win_of = {}
    for p in passes:
        for n in p.get("names", ()):
            win_of[n] = p
    ref = _reference(log, results)
    for s in summaries:
        n = s["estimator"]
        o = s.get("outages") or {}
        if not o.get("windows") or n not in by_name:
            continue
        r = by_name[n]
        p = win_of.get(n, passes[0] if passes else {})
        es = errors.get(n)
        first = True
        for w in o["windows"]:
            a, b = float(w["start"]), float(w["end"])
            if es is not None and getattr(es, "pos", None) is not None:
                t = np.asarray(es.t, float)
                m = (t >= a) & (t < b)
                e = np.hypot(es.pos[m, 0], es.pos[m, 1])
                tt = t[m] - a
            else:
                hb = p.get("held_back")
                if hb is None or not len(hb.t):
                    continue
                m = (hb.t >= a) & (hb.t < b)
                tt = np.asarray(hb.t[m], float)
                rt = np.asarray(r.t, float)
                lat, lon = np.interp(tt, rt, r.lat), np.interp(tt, rt, r.lon)
                q = _ned(lat, lon, np.interp(tt, rt, r.h), ref) - _ned(hb.lat[m], hb.lon[m], hb.h[m], ref)
                e = np.hypot(q[:, 0], q[:, 1])
                tt = tt - a
            ax1.plot(tt, e, color=colors.get(n, "k"), lw=1.0, alpha=0.8, label=n if first else None)
            first = False
    ax1.set_xlabel("time since the outage began [s]")
    ax1.set_ylabel("horizontal error [m]")
    ax1.set_title("drift in each outage (" + ("truth" if log.truth is not None else "held-back fixes") + ")")
    ax1.grid(True, alpha=0.3)
    ax1.legend(fontsize=8)
    shown = [s for s in summaries if (s.get("outages") or {}).get("windows")]
    width = 0.8 / max(len(shown), 1)
    for k, s in enumerate(shown):
        ws = s["outages"]["windows"]
        x = np.arange(len(ws)) + (k - (len(shown) - 1) / 2) * width
        col = colors.get(s["estimator"], PALETTE[k % len(PALETTE)])
        ax2.bar(x, [w.get("max_horizontal") or 0 for w in ws], width, color=col, label=f"{s['estimator']} horizontal")
        ax2.bar(x, [w.get("max_height") or 0 for w in ws], width * 0.45, color="none", edgecolor="k", hatch="//",
                label="height" if k == 0 else None)
    if shown:
        ws = shown[0]["outages"]["windows"]
        ax2.set_xticks(np.arange(len(ws)), [f"{w['start']:g}" for w in ws], rotation=45 if len(ws) > 8 else 0,
                       fontsize=8)
    ax2.set_xlabel("outage start [s]")
    ax2.set_ylabel("max |error| in the outage [m]")
    ax2.set_title("per-outage maximum")
    ax2.grid(True, alpha=0.3, axis="y")
    ax2.legend(fontsize=8)
    return fig


def _summary_tables(summaries) -> str:
    rows = []
    have_err = any(s.get("errors") for s in summaries)
    for s in summaries:
        e = s.get("errors") or {}
        pos, vel, att = e.get("position_m", {}), e.get("velocity_mps", {}), e.get("attitude_deg", {})
        g, nis, nees = s.get("gps") or {}, s.get("nis") or {}, s.get("nees") or {}
        row = [html.escape(s["estimator"]), str(s.get("epochs")), _fmt(s.get("duration_s"), 1)]
        if have_err:
            row += [_fmt(pos.get(a, {}).get("rms")) for a in "NED"]
            row += [_fmt(pos.get("horizontal", {}).get("rms")), _fmt(pos.get("3d", {}).get("max"))]
            row += [_fmt(vel.get(a, {}).get("rms")) for a in "NED"]
            row += [_fmt(att.get(a, {}).get("rms"), 4) for a in ("roll", "pitch", "yaw")]
        row += [f"{g.get('used', '–')} / {g.get('rejected', '–')} / {g.get('available', '–')}" if g else "–"]
        if nis:
            lo, hi = nis["band_time_mean"]
            cls = "verdict-ok" if nis.get("inside") else "verdict-bad"
            row.append(f'<span class="{cls}">{nis["mean"]:.2f}</span> [{lo:.2f}, {hi:.2f}]')
        else:
            row.append("–")
        if nees:
            lo, hi = nees["band_time_mean"]
            row.append(f"{nees['mean']:.2f} [{lo:.2f}, {hi:.2f}]")
        else:
            row.append("–")
        rows.append(row)
    head = ["estimator", "epochs", "span [s]"]
    if have_err:
        head += ["pos N RMS [m]", "E", "D", "horiz. RMS", "3-D max", "vel N RMS [m/s]", "E", "D",
                 "roll RMS [deg]", "pitch", "yaw"]
    head += ["GNSS used / rejected / of", "mean NIS [95 % band]", "mean NEES [band]"]
    return _table(head, rows)


def _outage_tables(summaries) -> str:
    out = []
    for s in summaries:
        o = s.get("outages") or {}
        if not o.get("windows"):
            continue
        att = any(w.get("max_roll") is not None for w in o["windows"])
        head = ["outage [s]", "N [m]", "E", "horiz.", "height", "3-D"] + (["roll [deg]", "pitch", "yaw"] if att else [])
        rows = []
        for w in o["windows"]:
            r = [f"{w['start']:.1f} – {w['end']:.1f}"] + [_fmt(w.get(k)) for k in
                                                          ("max_north", "max_east", "max_horizontal", "max_height",
                                                           "max_3d")]
            if att:
                r += [_fmt(w.get(k), 4) for k in ("max_roll", "max_pitch", "max_yaw")]
            rows.append(r)
        t = o.get("kfgins_table2") or {}
        if t.get("outages"):
            r = [f"KF-GINS Table 2 (RMS of {t['outages']} maxima)"] + [_fmt(t.get(k)) for k in
                                                                       ("north_m", "east_m", "horizontal_m",
                                                                        "height_m", "3d_m")]
            if att:
                r += [_fmt(t.get(k), 4) for k in ("roll_deg", "pitch_deg", "yaw_deg")]
            rows.append([f"<b>{c}</b>" for c in r])
        out.append(f"<h3>{html.escape(s['estimator'])}: max |error| per outage (against "
                   f"{html.escape(str(o.get('reference', '')))})</h3>\n" + _table(head, rows))
    return "\n".join(out)


# ------------------------------------------------------------------------------------------------
# Monte-Carlo campaign
def write_campaign_report(out_dir, summary: dict, series: dict, props=None) -> Path:
    """Write ``out_dir/index.html`` and its figures for a campaign (``summary``, ``series`` from
    montecarlo.aggregate). Returns the index path."""
    from .montecarlo import GROUPS

    props = dict(props or {})
    names = [s["estimator"] for s in summary["estimators"]]
    colors = {n: PALETTE[i % len(PALETTE)] for i, n in enumerate(names)}
    page = _Page(f"insgps montecarlo: {summary.get('runs')} runs of {summary.get('scenario', '')}, "
                 f"{', '.join(names)}")
    page.raw(_campaign_table(summary))
    sers = series.get("estimators", {})
    grid_t = np.asarray(series.get("grid_t", []), float)
    for n in names:
        s = sers.get(n) or {}
        if s.get("nees") or s.get("nis") is not None:
            page.figure(f"consistency_{_slug(n)}.png", _consistency_figure(n, s, colors[n], _nees_dof(summary, n)),
                        f"{n}: run-averaged NEES{_nees_dof(summary, n)} and NIS with their N-run 95 % bands",
                        heading=f"{n}: consistency")
        if s.get("rms") is not None:
            page.figure(f"rms_sigma_{_slug(n)}.png", _rms_figure(n, s, grid_t, colors[n], GROUPS),
                        f"{n}: RMS error over the runs (line) against the mean σ (band), per component",
                        heading=f"{n}: RMS error against σ")
    if summary.get("failed"):
        page.raw("<h2>Failed runs</h2>\n" + _table(["run", "seed", "estimator", "reason"],
                 [[str(f["run"]), str(f["seed"]), html.escape(f["estimator"]), html.escape(str(f["reason"]))]
                  for f in summary["failed"]], left_cols=4))
    page.raw(_provenance(props))
    return page.write(out_dir)


def _campaign_table(summary) -> str:
    rows = []
    for s in summary["estimators"]:
        nees = (s.get("nees") or {}).get("total") or {}
        nis = s.get("nis") or {}
        v = s.get("verdict", "")
        cls = "verdict-ok" if v == "consistent" else "verdict-bad"

        def band(st):
            if not st:
                return "–"
            b = st.get("band")
            txt = _fmt(st.get("time_mean"), 2)
            return txt + (f" [{b[0]:.2f}, {b[1]:.2f}]" if b else "") + (
                f", {100 * st['fraction_inside']:.0f} % of epochs inside" if st.get("fraction_inside") is not None
                else "")
        rows.append([html.escape(s["estimator"]), f"{s.get('runs_ok')}/{s.get('runs_ok', 0) + s.get('runs_failed', 0)}",
                     f'<span class="{cls}">{html.escape(v)}</span>', band(nees), band(nis),
                     html.escape(str(s.get("verdict_reason", "")))])
    out = "<h2>Verdicts</h2>\n" + _table(["estimator", "runs ok", "verdict", "mean NEES [band]", "mean NIS [band]",
                                          "reason"], rows)
    comp_rows = []
    for s in summary["estimators"]:
        for c, d in (s.get("components") or {}).items():
            comp_rows.append([html.escape(s["estimator"]), c, html.escape(d.get("unit", "")), _fmt(d.get("rms_error"), 4),
                              _fmt(d.get("mean_sigma"), 4), _fmt(d.get("ratio"), 2)])
    if comp_rows:
        out += "\n<h3>RMS error over the runs against the mean σ</h3>\n" + _table(
            ["estimator", "component", "unit", "RMS error", "mean σ", "RMS / σ"], comp_rows, left_cols=3)
    return out


def _nees_dof(summary, name):
    """' (D dof)' of the campaign's total NEES for estimator ``name`` (15, 16, 21, 27, ...), '' if unknown."""
    for e in summary.get("estimators", []):
        if e.get("estimator") == name:
            d = ((e.get("nees") or {}).get("total") or {}).get("dof")
            return "" if d is None else f" ({d:g} dof)"
    return ""


def _consistency_figure(n, s, color, dof_label=""):
    nees = s.get("nees") or {}
    k = (1 if nees.get("total") is not None else 0) + (1 if s.get("nis") is not None else 0)
    fig = _figure(15, 3.6 * max(k, 1))
    axs = np.atleast_1d(fig.subplots(max(k, 1), 1))
    i = 0
    for label, item in ((f"NEES{dof_label}", nees.get("total")), ("NIS", s.get("nis"))):
        if item is None:
            continue
        t, avg, lo, hi = (np.asarray(x, float) for x in item)
        ax = axs[i]
        ax.fill_between(t, lo, hi, color="#f0c040", alpha=0.3, lw=0, label="95 % band of the N-run mean")
        ax.plot(t, avg, color=color, lw=1.0, label=f"{label}, mean over the runs")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
        i += 1
    axs[-1].set_xlabel("t [s]")
    fig.suptitle(f"{n}: consistency")
    return fig


def _rms_figure(n, s, grid_t, color, groups):
    fig = _figure(15, 14)
    axs = fig.subplots(len(groups), 3, sharex=True)
    rms, msig = np.asarray(s["rms"], float), np.asarray(s["mean_sigma"], float)
    runs = s.get("runs")
    j = 0
    for gi, (g, unit, sc, axes) in enumerate(groups):
        for ai, a in enumerate(axes):
            ax = axs[gi, ai]
            if runs is not None and len(runs):
                for rr_ in np.asarray(runs, float)[:, :, j]:
                    ax.plot(grid_t, rr_ * sc, color="#999999", lw=0.5, alpha=0.5)
            sg = msig[:, j] * sc
            ok = np.isfinite(sg)
            if ok.any():
                ax.fill_between(grid_t, -sg, sg, where=ok, color=SIGMA, alpha=0.18, lw=0)
            ax.plot(grid_t, rms[:, j] * sc, color=color, lw=1.2)
            ax.plot(grid_t, -rms[:, j] * sc, color=color, lw=1.2)
            ax.set_title(f"{g.replace('_', ' ')} {a} [{unit}]", fontsize=9)
            ax.grid(True, alpha=0.3)
            j += 1
    for ax in axs[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle(f"{n}: ±RMS over the runs (line), ±mean σ (band), first runs (grey)")
    return fig
