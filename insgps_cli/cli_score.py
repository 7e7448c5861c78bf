"""``insgps score``: a navigation solution against a reference (formats/export.md).

Only click is imported at module level (``insgps --help`` stays fast); numpy/scipy and the readers
are imported inside the command.
"""

from __future__ import annotations

import json

import click

from .cli import _check_output, _clean, _parse_outage_schedule, _parse_triple, _positive, print_outage_table, reader_options

SCORE_EPILOG = """SOLUTION and REF may each be: an export of `insgps replay --export` (CSV or Parquet), a
KF-GINS .nav result or truth file, an RTKLIB .pos solution, a generic CSV read through --mapping,
or a log with a truth channel (MCAP, CSV folder, ...). The reader options (--format, --mapping,
--gps-quality, topics...) apply to REF; --solution-format/--solution-mapping/--solution-gps-quality
to SOLUTION.

Times: both files are put on a common scale (unix and gps convert exactly; gps_sow is compared
modulo the week); --time-offset is added to the solution's times. Only the overlap is scored. By
default the reference is interpolated to the solution's epochs (position linearly in a local NED
frame, velocity linearly, attitude by slerp); a reference sparser than the solution (e.g. a 1 Hz
RTK .pos against a 100 Hz filter) is instead compared at its own epochs with the solution
interpolated to them (--at). --from/--to/--outages are seconds on the solution's clock: for an
export, the replayed log's clock (that of replay's --gnss-outage), else the origin its reader sets.

Errors are solution - reference: position in NED metres (N, E, D, horizontal, 3-D), velocity NED
m/s, roll/pitch/yaw in degrees (wrapped); RMS, signed mean, max |e| and the 50/95 % percentiles
of |e|."""


@click.command(epilog=SCORE_EPILOG)
@click.argument("solution", type=click.Path())
@click.option("-r", "--reference", "reference", required=True, type=click.Path(), metavar="REF",
              help="The reference to score against (see below).")
@click.option("--time-offset", type=float, default=0.0, show_default=True, metavar="S",
              help="Seconds added to the solution's times to put them on the reference's clock.")
@click.option("--lever-arm", callback=_parse_triple, metavar="F,R,D",
              help="Vector from the solution's point to the reference's point in body axes [m] (FRD; uses the "
              "solution's attitude; velocity corrected with its attitude rate).")
@click.option("--from", "t_from", type=float, default=None, metavar="T",
              help="Score only from T [s, solution clock].")
@click.option("--to", "t_to", type=float, default=None, metavar="T", help="Score only up to T [s, solution clock].")
@click.option("--outages", callback=_parse_outage_schedule, default=None, metavar="START:LENGTH[:PERIOD]",
              help="Score only inside these GNSS outage windows [START, START+LENGTH) repeated every PERIOD s "
              "(the same schedule as replay's --gnss-outage); also prints the drift per window.")
@click.option("--at", "at", type=click.Choice(["auto", "solution", "reference"]), default="auto", show_default=True,
              help="Whose epochs are compared: the solution's (reference interpolated), the reference's "
              "(solution interpolated), or auto (the solution's unless the reference is more than 1.5x sparser).")
@click.option("--max-gap", type=float, default=None, callback=_positive, metavar="S",
              help="Do not interpolate across gaps longer than S seconds (default: 3x the median step of the "
              "interpolated series).")
@click.option("--summary-json", type=click.Path(), default=None, help="Write the numbers as JSON.")
@click.option("--solution-format", default=None, help="Force the reader of SOLUTION (export, kfgins, rtklib-pos, "
              "mcap, csv, mapped).")
@click.option("--solution-mapping", type=click.Path(dir_okay=False), default=None,
              help="TOML column mapping for a generic CSV SOLUTION (formats/mapping.md).")
@click.option("--solution-gps-quality", default=None, metavar="Q[,Q...]",
              help="Accepted quality flags of an RTKLIB .pos SOLUTION.")
@reader_options
@click.option("--force", is_flag=True, help="Overwrite an existing --summary-json file (never an input).")
def score(solution, reference, time_offset, lever_arm, t_from, t_to, outages, at, max_gap, summary_json,
          solution_format, solution_mapping, solution_gps_quality, force, **reader_values):
    """Score the navigation SOLUTION against the reference REF: position, velocity and attitude
    errors over their common time span, as a table and optionally as JSON."""
    import math

    from . import __version__
    from . import score as sc
    from .cli import reader_kwargs
    from .errors import UsageError
    from .io.reference import read_reference

    if t_from is not None and t_to is not None and t_to <= t_from:
        raise UsageError(f"--to {t_to:g} must be after --from {t_from:g}")
    if not math.isfinite(time_offset):
        raise UsageError("--time-offset must be a finite number")
    if summary_json:
        from .cli import input_files

        _check_output(summary_json, force, input_files(solution, reference, solution_mapping, reader_values.get("mapping")),
                      "--summary-json")
    rk = reader_kwargs(**reader_values)
    ref = read_reference(reference, format=rk["format"], mapping=rk["mapping"], gps_quality=rk["gps_quality"],
                         imu_frame=rk["imu_frame"], topics=rk["topics"], time=rk["time"])
    sq = reader_kwargs(gps_quality=solution_gps_quality)["gps_quality"]
    sol = read_reference(solution, format=solution_format, mapping=solution_mapping, gps_quality=sq)

    comp = sc.compare(sol, ref, time_offset=time_offset, lever_arm=lever_arm, at=at, max_gap=max_gap)
    windows = None
    if outages is not None:
        from .outages import outage_windows

        windows = outage_windows(outages[0], outages[1], outages[2] if len(outages) == 3 else None,
                                 float(sol.t[-1]))
    mask = sc.window_mask(comp.t, t_from, t_to, windows)
    if not mask.any():
        what = " and ".join(x for x, v in (("--from/--to", t_from is not None or t_to is not None),
                                             ("--outages", windows is not None)) if v)
        raise sc.ScoreError(f"no compared epoch inside the {what} window(s) (compared epochs span "
                            f"{comp.t[0]:.3f} to {comp.t[-1]:.3f} s on the solution's clock)")
    errors = sc.error_stats(comp, mask)
    tm = comp.t[mask]
    summary = {
        "insgps": __version__,
        "solution": _describe(sol),
        "reference": _describe(ref),
        "alignment": {"time_base": comp.time_base, "time_offset_s": time_offset,
                      "reference_minus_solution_clock_s": comp.clock_offset_s, "at": comp.at,
                      "max_gap_s": comp.max_gap_s, "lever_arm_m": None if lever_arm is None else list(lever_arm),
                      "overlap_s": list(comp.overlap), "compared_epochs": int(len(comp.t))},
        "window": {"from_s": t_from, "to_s": t_to, "outages": None if windows is None else [list(w) for w in windows],
                   "epochs": int(mask.sum()), "span_s": [float(tm[0]), float(tm[-1])]},
        "notes": comp.notes,
        "errors": errors,
    }
    z = sc.error_over_sigma(comp, mask)
    if z:
        summary["rms_error_over_sigma"] = z
    if windows is not None:
        summary["outages"] = sc.outage_table(comp, windows)
    _print(summary)
    if summary_json:
        from .io.atomic import atomic_output

        with atomic_output(summary_json, force=True) as tmp:
            with open(tmp, "w") as f:
                json.dump(_clean(summary), f, indent=2)
        click.echo(f"wrote {summary_json}")


def _describe(r) -> dict:
    return {"path": r.source, "kind": r.kind, "epochs": int(len(r.t)), "time_base": r.time_base,
            "t0_ns": int(r.t0_ns), "span_s": [float(r.t[0]), float(r.t[-1])],
            "has": [k for k, v in (("velocity", r.vel), ("attitude", r.quat), ("sigmas", r.sigma_pos)) if v is not None]}


def _row(label, st, p):
    from .cli import _fmt

    return f"   {label:<22}" + "".join(_fmt(st[k], w=10, p=p) for k in ("rms", "mean", "max", "p50", "p95"))


def _print(s):
    so, re_, al, wi = s["solution"], s["reference"], s["alignment"], s["window"]
    click.echo(f"solution:  {so['path']}  ({so['kind']}, {so['epochs']} epochs, {so['span_s'][0]:.3f} to "
               f"{so['span_s'][1]:.3f} s)")
    click.echo(f"reference: {re_['path']}  ({re_['kind']}, {re_['epochs']} epochs)")
    at = ("the solution's epochs (reference interpolated)" if al["at"] == "solution"
          else "the reference's epochs (solution interpolated)")
    off = f", time offset {al['time_offset_s']:+g} s" if al["time_offset_s"] else ""
    lever = "" if al["lever_arm_m"] is None else f", lever arm {', '.join(f'{x:g}' for x in al['lever_arm_m'])} m"
    click.echo(f"time:      {al['time_base']} scale{off}{lever}; {al['compared_epochs']} epochs compared at {at}")
    if wi["from_s"] is not None or wi["to_s"] is not None or wi["outages"] is not None:
        parts = []
        if wi["from_s"] is not None or wi["to_s"] is not None:
            parts.append(f"from {wi['from_s'] if wi['from_s'] is not None else '-'} to "
                         f"{wi['to_s'] if wi['to_s'] is not None else '-'} s")
        if wi["outages"] is not None:
            parts.append(f"inside {len(wi['outages'])} GNSS outage window(s)")
        click.echo(f"window:    {', '.join(parts)}: {wi['epochs']} epochs, {wi['span_s'][0]:.3f} to "
                   f"{wi['span_s'][1]:.3f} s")
    for n in s["notes"]:
        click.echo(f"note:      {n}")
    e = s["errors"]
    click.echo("")
    click.echo(f"   {'error (sol - ref)':<22}{'RMS':>10}{'mean':>10}{'max':>10}{'|e| 50%':>10}{'|e| 95%':>10}")
    for key, label, axes, p in (("position_m", "position [m]", ("N", "E", "D", "horizontal", "3d"), 3),
                                ("velocity_mps", "velocity [m/s]", ("N", "E", "D"), 3),
                                ("attitude_deg", "attitude [deg]", ("roll", "pitch", "yaw"), 4)):
        if key not in e:
            continue
        for k, a in enumerate(axes):
            name = {"horizontal": "horiz.", "3d": "3-D"}.get(a, a)
            click.echo(_row(f"{label if k == 0 else '':<15}{name:>6}", e[key][a], p))
    o = s.get("outages")
    if o and o.get("windows"):
        click.echo("")
        click.echo("   GNSS outage windows (error inside each):")
        print_outage_table(o["windows"], o["kfgins_table2"])
