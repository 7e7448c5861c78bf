"""The Rerun recording of ``insgps allan -r allan.rrd``: the Allan deviation curves and their fits.

Rerun's time-series views have no logarithmic axes, so the curves are drawn in log-log form: the
sequence timeline ``log10_tau_x1000`` holds round(1000 · log10(τ / s)) and every value is
log10 of the deviation in data sheet units (gyro deg/h, accelerometer mg). Entities, per sensor
(gyro, accel) and axis (x, y, z):

* ``/allan/<sensor>/<axis>``: [measured, fitted model, white −1/2 line, GM, random walk +1/2 line,
  quantisation −1 line] (a term the fit left at 0 is absent);
* ``/allan/<sensor>/all``: the three measured curves together;
* ``/allan/table``: the fitted values as a Markdown table (what the command prints).
"""

from __future__ import annotations

import math

import numpy as np

from .recording import BOUND_COLOR, PALETTE, SIGMA_COLOR

SENSORS = (("gyro", "deg/h", math.pi / 180.0 / 3600.0), ("accel", "mg", 9.80665e-3))
AXES = ("x", "y", "z")
TIMELINE = "log10_tau_x1000"


def _curves(tau, adev, fit, unit_si):
    """[(name, log10 values or None)] of one axis, the lines only where they are defined."""
    from .allan import _gm_basis

    out = [("measured", adev / unit_si), ("fit", np.sqrt(fit.avar(tau)) / unit_si)]
    q2, n2, s2, k2 = fit.coef
    out.append(("white (-1/2)", np.sqrt(n2 / tau) / unit_si if n2 > 0 else None))
    out.append(("Gauss-Markov", np.sqrt(s2 * _gm_basis(tau, fit.tc)) / unit_si if s2 > 0 else None))
    out.append(("random walk (+1/2)", np.sqrt(k2 * tau / 3.0) / unit_si if k2 > 0 else None))
    out.append(("quantization (-1)", np.sqrt(3.0 * q2) / tau / unit_si if q2 > 0 else None))
    return out


def write_allan_recording(path, res, table_md: str, title: str, force: bool = False) -> dict:
    """Write ``res`` (an allan.AllanResult) to ``path`` atomically; returns {"path", "entities"}."""
    import rerun as rr
    import rerun.blueprint as rrb

    from .io.atomic import atomic_output

    tau = np.asarray(res.tau, dtype=float)
    idx = np.round(1000.0 * np.log10(tau)).astype(np.int64)
    colors = [PALETTE[0], [230, 230, 230], SIGMA_COLOR, BOUND_COLOR, PALETTE[2 % len(PALETTE)],
              PALETTE[3 % len(PALETTE)]]
    views = []
    for sensor, unit, _ in SENSORS:
        for a in AXES:
            views.append(rrb.TimeSeriesView(origin=f"/allan/{sensor}/{a}",
                                            name=f"{sensor} {a}: log10 Allan deviation [{unit}] vs log10 tau [s] x1000",
                                            plot_legend=rrb.PlotLegend(corner="RightTop", visible=True)))
    overview = [rrb.TimeSeriesView(origin=f"/allan/{s}/all", name=f"{s} x, y, z: log10 Allan deviation [{u}]")
                for s, u, _ in SENSORS]
    bp = rrb.Blueprint(rrb.Tabs(rrb.Grid(*views, grid_columns=3, name="Allan deviation and fits"),
                                rrb.Vertical(*overview, rrb.TextDocumentView(origin="/allan/table", name="fit"),
                                             name="overview")),
                       rrb.TimePanel(state="collapsed"), collapse_panels=False)
    entities = 0
    prev = rr.strict_mode()
    rr.set_strict_mode(True)
    try:
        with atomic_output(path, force=force) as tmp:
            rec = rr.RecordingStream("insgps-allan", send_properties=False)
            try:
                rec.set_log_time_enabled(False)
                rec.save(str(tmp), default_blueprint=bp)
                rec.send_recording_name(title)
                rec.log("/allan/table", rr.TextDocument(table_md, media_type=rr.MediaType.MARKDOWN), static=True)

                def send(ep, names, cols, colors_):
                    nonlocal entities
                    v = np.log10(np.column_stack(cols))
                    rec.log(ep, rr.SeriesLines(colors=colors_, names=names, widths=[1.5] * len(names)), static=True)
                    rec.send_columns(ep, indexes=[rr.TimeColumn(TIMELINE, sequence=idx)],
                                     columns=rr.Scalars.columns(scalars=np.ascontiguousarray(v)))
                    entities += 1

                for sensor, unit, si in SENSORS:
                    adev = res.gyro_adev if sensor == "gyro" else res.accel_adev
                    fits = res.gyro_fit if sensor == "gyro" else res.accel_fit
                    for i, a in enumerate(AXES):
                        cur = [(n, v, c) for (n, v), c in zip(_curves(tau, adev[:, i], fits[i], si), colors)
                               if v is not None and np.all(v > 0)]
                        send(f"/allan/{sensor}/{a}", [f"{n} [{unit}]" for n, _, _ in cur], [v for _, v, _ in cur],
                             [c for _, _, c in cur])
                    send(f"/allan/{sensor}/all", [f"{a} [{unit}]" for a in AXES], [adev[:, i] / si for i in range(3)],
                         [PALETTE[i % len(PALETTE)] for i in range(3)])
            finally:
                rec.disconnect()
    finally:
        rr.set_strict_mode(prev)
    return {"path": str(path), "entities": entities}
