"""`insgps allan LOG`: Allan deviation of a static log, the fitted noise model, the [imu] keys.

Only click at module level; the analysis is insgps_cli.allan.
"""

from __future__ import annotations

import click

from .cli import reader_kwargs, reader_options

EPILOG = """The overlapping Allan deviation of the gyro and accelerometer increments, 10 cluster sizes to the
decade up to a quarter of the span, and per axis the fit of quantisation (slope -1), white noise
(ARW/VRW, slope -1/2, read at tau = 1 s), a first-order Gauss-Markov bias (its peak 0.6174 sigma at
tau = 1.893 Tc is the data sheets' bias instability) and a random walk (slope +1/2, read at tau = 3 s).
The [imu] keys (-o) come from these through `insgps datasheet`'s conversion (formats/sensors.md);
the turn-on bias is not measurable from one static log and is left to the preset. The log must be
static (--start/--end choose a static span). --fit ml (default) refines the curve's fit of the bias
terms (GM, random walk) by the exact likelihood of the data's bin means; --fit curve keeps the
curve's least-squares fit (faster, more scattered: bench/bench_allan.py). The method:
insgps_cli/allan.py, insgps_cli/allan_ml.py, formats/sensors.md."""


@click.command(epilog=EPILOG)
@click.argument("log_path", metavar="LOG", type=click.Path())
@click.option("-o", "--output", type=click.Path(dir_okay=False), default=None,
              help="Write the fitted [imu] tuning keys as TOML (for replay --config).")
@click.option("-r", "--recording", type=click.Path(dir_okay=False), default=None,
              help="Write the curves and fits as a Rerun recording (.rrd).")
@click.option("--start", type=float, default=None, help="Start of the static span [s, log time].")
@click.option("--end", type=float, default=None, help="End of the static span [s, log time].")
@click.option("--per-decade", type=click.IntRange(3, 50), default=10, show_default=True,
              help="Cluster sizes per decade of tau.")
@click.option("--fit", "fit", type=click.Choice(["ml", "curve"]), default="ml", show_default=True,
              help="Bias terms by maximum likelihood of the data (ml) or by the Allan curve's least squares (curve).")
@click.option("--allow-motion", is_flag=True, help="Analyse the span even when it does not look static.")
@click.option("--force", is_flag=True, help="Overwrite existing outputs.")
@reader_options
def allan(log_path, output, recording, start, end, per_decade, fit, allow_motion, force, **reader_values):
    """Allan deviation of a static LOG (gyro and accelerometer) and the fitted ARW / VRW / bias
    instability / rate random walk, printed, written as the filter's [imu] keys (-o) and drawn in a
    recording (-r)."""
    from . import __version__, config
    from .allan import allan_tuning, analyse_log, render_markdown, render_text, table_rows
    from .cli import _check_output
    from .pipeline import load_checked_log

    for p in (output, recording):
        if p:
            _check_output(p, force)
    log = load_checked_log(log_path, reader_kwargs(**reader_values), lambda w: click.echo(f"warning: {w}", err=True))
    res, notes = analyse_log(log, start, end, allow_motion, per_decade, fit)
    for n in notes:
        click.echo(f"note: {n}", err=True)
    rows = table_rows(res)
    click.echo(f"{log_path}: {res.n} IMU samples, {res.duration:.1f} s at {1.0 / res.tau0:g} Hz; tau "
               f"{res.tau[0]:.3g} to {res.tau[-1]:.4g} s ({len(res.tau)} cluster sizes); bias terms fitted by "
               + ("maximum likelihood" if fit == "ml" else "the curve's least squares"))
    click.echo(render_text(rows), nl=False)
    if output:
        tab = allan_tuning(res)
        config.validate(tab)
        header = "\n".join([
            f"insgps {__version__} allan {log_path}: [imu] noise keys fitted to the Allan deviation of "
            f"{res.duration:.0f} s of static data (tau {res.tau[0]:.3g} to {res.tau[-1]:.4g} s; bias terms by "
            + ("maximum likelihood)" if fit == "ml" else "the curve's least squares)"),
            *[", ".join(r) for r in rows],
            "bias instability = the fitted Gauss-Markov's Allan peak; -> sigma = BI / 0.6174, Tc = tau / 1.893 -> "
            "bias random walk of PSD 2 sigma^2 / Tc (insgps datasheet, formats/sensors.md)",
            "turn-on bias keys not written (one static log does not measure them): the preset's stay",
            *notes,
            "use with: insgps replay LOG --config THIS.toml"])
        text = config.to_toml(tab, header=header)
        from .io.atomic import atomic_output

        with atomic_output(output, force=force) as tmp:
            with open(tmp, "w") as fh:
                fh.write(text)
        click.echo(f"wrote {output}")
    if recording:
        from .recording_allan import write_allan_recording

        st = write_allan_recording(recording, res, render_markdown(rows),
                                   f"Allan deviation: {log_path} ({res.duration:.0f} s)", force=force)
        click.echo(f"wrote {recording} ({st['entities']} series)")
