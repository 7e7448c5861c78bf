"""`insgps inspect LOG`: the command (registered lazily by insgps_cli.cli; imports click only)."""

from __future__ import annotations

import click

from .cli import accept_option, reader_options


@click.command()
@click.argument("log_path", metavar="LOG", type=click.Path())
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON (same content as the text).")
@reader_options
@accept_option
def inspect(log_path, as_json, accept, **reader_values):
    """Show what LOG holds and what `replay` would make of it.

    Lists the channels/columns/files (source, schema, message count, rate, time span, gaps),
    which streams replay would use and in which frames and units (with the conversions the
    reader did), the time base and absolute start (UTC / GPST), GPS covariance and velocity
    availability, truth presence, and the load-time checks: gravity magnitude and sign,
    gyro units, lat/lon range and order, NaN/duplicate/unsorted rows, gaps, time overlap.
    Each check's status (ok / warning / error) is listed; errors (those replay would stop
    at, unless --accept names them) are listed too. The exit code is 0 whenever the file could
    be read, even when replay could not use it (e.g. an MCAP without an IMU channel), 3 when
    it cannot be read.
    """
    import json

    from .inspect import inspect_log, render_text

    report = inspect_log(log_path, accept=accept, **reader_values)
    if as_json:
        click.echo(json.dumps(report, indent=2, allow_nan=False))
    else:
        click.echo(render_text(report), nl=False)
