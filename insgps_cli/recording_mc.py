"""The Rerun recording of a Monte-Carlo campaign (``insgps montecarlo -o campaign.rrd``).

Entity layout (time index ``time`` = int64 ns since the log start; series sent with ``send_columns``,
styles static):

* ``/nees/<est>/<block>`` (block: total, position, velocity, attitude, accel_bias, gyro_bias, and with more
  states gyro_scale, accel_scale, misalignment, odometer_scale; the view titles give each block's dof):
  ``[run-averaged NEES, 2.5 % bound, 97.5 % bound]`` at the update epochs, the bounds of the N-run
  average (chi2.ppf(p, N·dof)/N);
* ``/nis/<est>``: ``[run-averaged NIS, 2.5 % bound, 97.5 % bound]`` at the fixes;
* ``/mc/<est>/<group>/<axis>/stats``: ``[RMS over runs, −RMS, mean σ, −mean σ]`` on the campaign grid
  (group position [m], velocity [m/s], attitude [deg] roll/pitch/yaw, bias_accel [m/s²], bias_gyro
  [deg/h]; axis n/e/d, roll/pitch/yaw or x/y/z), and ``/mc/<est>/<group>/<axis>/runs``: the signed
  error (estimate − truth) of the first few successful runs, faint, behind them.
"""

from __future__ import annotations

import os
import time as _time
from typing import Any

import numpy as np

from .montecarlo import GROUPS, NEES_BLOCKS
from .recording import BOUND_COLOR, PALETTE, SIGMA_COLOR, _clean_props, entity_name

RUN_COLOR = [170, 170, 170, 70]       # individual runs: faint grey


def _ns(t):
    return np.round(np.asarray(t, dtype=np.float64) * 1e9).astype(np.int64)


def _dof_label(dof):
    return "" if dof is None else f" ({dof:g} dof)"


def make_campaign_blueprint(names, has_nees, has_nis, nees_blocks=None):
    """``nees_blocks``: per estimator {block: dof} of the NEES blocks the campaign has (15, 16 with an
    odometer scale-factor state, 21 or 27 states: the dof are the campaign's, not assumed)."""
    nees_blocks = nees_blocks or {}
    import rerun as rr
    import rerun.blueprint as rrb

    full = rrb.TimeAxis(view_range=rr.TimeRange(start=rrb.TimeRangeBoundary.infinite(),
                                                end=rrb.TimeRangeBoundary.infinite()))

    def ts(origin, name, legend=True, contents="$origin/**"):
        return rrb.TimeSeriesView(origin=origin, contents=contents, name=name, axis_x=full,
                                  plot_legend=rrb.PlotLegend(corner="RightTop", visible=legend))

    tabs = []
    cons = []
    for n in names:
        en = entity_name(n)
        views = []
        blocks = nees_blocks.get(n) or {b: c - a for b, (a, c) in NEES_BLOCKS.items() if c <= 15}
        if n in has_nees:
            views.append(ts(f"/nees/{en}/total", f"{n}: NEES{_dof_label(blocks.get('total'))}, N-run mean and 95% band"))
        if n in has_nis:
            views.append(ts(f"/nis/{en}", f"{n}: NIS, N-run mean and 95% band"))
        if n in has_nees:
            views += [ts(f"/nees/{en}/{b}", f"{n}: NEES {b.replace('_', ' ')}{_dof_label(d)}", legend=False)
                      for b, d in blocks.items() if b != "total"]
        if views:
            cons.append(rrb.Grid(*views, grid_columns=2, name=n))
    if cons:
        tabs.append(rrb.Tabs(*cons, name="Consistency") if len(cons) > 1 else rrb.Vertical(*cons, name="Consistency"))
    for n in names:
        en = entity_name(n)
        views = []
        for g, unit, _, axes in GROUPS:
            for a in axes:
                views.append(ts(f"/mc/{en}/{g}/{a}", f"{g.replace('_', ' ')} {a} [{unit}]: ±RMS, ±mean σ, runs",
                                legend=False))
        tabs.append(rrb.Grid(*views, grid_columns=3, name=f"{n} RMS vs σ"))
    return rrb.Blueprint(rrb.Tabs(*tabs), rrb.TimePanel(state="collapsed"), collapse_panels=False)


def write_campaign_recording(path, summary: dict, series: dict, props: dict | None = None,
                             application_id="insgps-montecarlo") -> dict[str, Any]:
    """Write the campaign's aggregates (``series`` from montecarlo.aggregate) to ``path`` atomically
    (an existing file is replaced: the caller checks --force). Returns stats."""
    import rerun as rr

    from .io.atomic import atomic_output

    t0 = _time.perf_counter()
    names = [s["estimator"] for s in summary["estimators"]]
    colors = {n: PALETTE[i % len(PALETTE)] for i, n in enumerate(names)}
    sers = series["estimators"]
    has_nees = [n for n in names if sers.get(n, {}).get("nees")]
    has_nis = [n for n in names if sers.get(n, {}).get("nis") is not None]
    nees_blocks = {e["estimator"]: {b: st.get("dof") for b, st in (e.get("nees") or {}).items()}
                   for e in summary["estimators"]}
    bp = make_campaign_blueprint([n for n in names if sers.get(n)], has_nees, has_nis, nees_blocks)
    rows = [0]
    entities = set()

    prev = rr.strict_mode()
    rr.set_strict_mode(True)
    try:
        with atomic_output(path, force=True) as tmp:
            rec = rr.RecordingStream(application_id, send_properties=False)
            try:
                rec.set_log_time_enabled(False)
                rec.save(str(tmp), default_blueprint=bp)
                rec.send_recording_name(f"Monte Carlo: {summary.get('runs')} runs, {', '.join(names)}")
                p = _clean_props(props or {})
                if p:
                    rec.send_property("insgps", rr.AnyValues(**p))

                def send(ep, t, values, names_, colors_, widths):
                    v = np.ascontiguousarray(values, dtype=np.float64)
                    if v.ndim == 1:
                        v = v[:, None]
                    if not len(t):
                        return
                    rec.log(ep, rr.SeriesLines(colors=colors_, names=list(names_), widths=widths), static=True)
                    rec.send_columns(ep, indexes=[rr.TimeColumn("time", duration=_ns(t).astype("timedelta64[ns]"))],
                                     columns=rr.Scalars.columns(scalars=v))
                    rows[0] += len(t)
                    entities.add(ep)

                grid_t = np.asarray(series["grid_t"], dtype=float)
                for n in names:
                    s = sers.get(n) or {}
                    en, col = entity_name(n), colors[n]
                    for b, (t, avg, lo, hi) in (s.get("nees") or {}).items():
                        send(f"/nees/{en}/{b}", t, np.column_stack([avg, lo, hi]),
                             ["NEES, N-run mean", "2.5 %", "97.5 %"], [col, BOUND_COLOR, BOUND_COLOR], [1.5, 1.0, 1.0])
                    if s.get("nis") is not None:
                        t, avg, lo, hi = s["nis"]
                        send(f"/nis/{en}", t, np.column_stack([avg, lo, hi]), ["NIS, N-run mean", "2.5 %", "97.5 %"],
                             [col, BOUND_COLOR, BOUND_COLOR], [1.5, 1.0, 1.0])
                    if s.get("rms") is None:
                        continue
                    rms, msig, runs = s["rms"], s["mean_sigma"], s["runs"]
                    j = 0
                    for g, _, scale, axes in GROUPS:
                        for a in axes:
                            base = f"/mc/{en}/{g}/{a}"
                            ok = np.isfinite(rms[:, j])
                            if ok.any():
                                if runs is not None and len(runs):
                                    rv = runs[:, :, j].T[ok] * scale
                                    send(f"{base}/runs", grid_t[ok], rv,
                                         [f"seed {sd}" for sd in s.get("run_seeds", range(rv.shape[1]))],
                                         [RUN_COLOR] * rv.shape[1], [0.75] * rv.shape[1])
                                r = rms[ok, j] * scale
                                sg = msig[ok, j] * scale
                                send(f"{base}/stats", grid_t[ok], np.column_stack([r, -r, sg, -sg]),
                                     ["RMS over runs", "−RMS", "mean σ", "−mean σ"],
                                     [col, col, SIGMA_COLOR, SIGMA_COLOR], [1.75, 1.75, 1.0, 1.0])
                            j += 1
            finally:
                rec.disconnect()
        size = os.path.getsize(path)
    finally:
        rr.set_strict_mode(prev)
    return {"path": str(path), "entities": len(entities), "rows": rows[0], "bytes": int(size),
            "seconds": round(_time.perf_counter() - t0, 3)}
