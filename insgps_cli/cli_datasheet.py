"""`insgps datasheet`: an IMU data sheet's numbers -> the filter's [imu] tuning table.

Only click at module level; the conversion is insgps_cli.datasheet.
"""

from __future__ import annotations

import click

EPILOG = """Values take their unit ("0.15 deg/sqrt(h)", "60 ug/rtHz", "0.5 deg/h", "2 mg", "500 ppm",
"0.1 mrad"); a bare number is in the unit shown in each option's help. The bias instability is the
data sheet's Allan deviation floor: it becomes the Gauss-Markov process whose Allan deviation peaks
there (sigma = BI / 0.6174, Tc = averaging time / 1.893; --bias-instability-is-sigma when the number is
already a Gauss-Markov sigma, as KF-GINS's gbstd/abstd). Scale factor and misalignment widen the
turn-on bias at --rms-rate / --rms-specific-force. The conversions: formats/sensors.md. Use the output
with `insgps replay LOG --config OUT.toml`."""


def _g(v):
    return "[" + ", ".join(f"{x:.6g}" for x in v) + "]" if isinstance(v, list) else f"{v:.6g}"


def _opt(sensor, key, unit, meaning):
    return click.option(f"--{sensor}-{key.replace('_', '-')}", f"{sensor}_{key}", default=None, metavar="VALUE",
                        help=f"{sensor} {meaning} [{unit}].")


def _sheet_options(f):
    from .datasheet import SHEET_KEYS

    for sensor in reversed(list(SHEET_KEYS)):
        for key, (unit, meaning) in reversed(list(SHEET_KEYS[sensor].items())):
            f = _opt(sensor, key, unit, meaning)(f)
    return f


@click.command(epilog=EPILOG)
@click.argument("sheet_file", required=False, type=click.Path(dir_okay=False))
@_sheet_options
@click.option("--bias-instability-is-sigma", is_flag=True,
              help="The bias instabilities are Gauss-Markov sigmas already (not Allan deviation floors).")
@click.option("--rms-rate", default="0.1 rad/s", show_default=True, metavar="VALUE",
              help="Expected RMS angular rate for the gyro scale-factor and misalignment terms [rad/s].")
@click.option("--rms-specific-force", default="1 g", show_default=True, metavar="VALUE",
              help="Expected RMS specific force for the accelerometer scale-factor and misalignment terms [m/s^2].")
@click.option("-o", "--output", type=click.Path(dir_okay=False), default=None,
              help="Tuning TOML to write (default: print it).")
@click.option("--force", is_flag=True, help="Overwrite an existing output.")
def datasheet(sheet_file, bias_instability_is_sigma, rms_rate, rms_specific_force, output, force, **values):
    """Turn an IMU data sheet (ARW, VRW, in-run bias instability, turn-on bias, scale factor,
    misalignment) into the filter's [imu] tuning keys.

    SHEET_FILE (optional) is a TOML with [gyro] and [accel] tables of the same keys as the options
    (arw, bias_instability, bias_instability_tau, bias_tau, rrw, turn_on_bias, scale_factor,
    misalignment; vrw, bias_random_walk for [accel]); options override it."""
    from . import __version__, config, units
    from .datasheet import SHEET_KEYS, datasheet_tuning, read_sheet
    from .errors import UsageError

    doc = config.load_toml(sheet_file) if sheet_file else {}
    if "imu" in doc and isinstance(doc["imu"], dict):
        doc = doc["imu"]
    doc = {k: dict(v) if isinstance(v, dict) else v for k, v in doc.items()}
    for sensor in SHEET_KEYS:
        for key in SHEET_KEYS[sensor]:
            v = values.get(f"{sensor}_{key}")
            if v is not None:
                doc.setdefault(sensor, {})
                if not isinstance(doc[sensor], dict):
                    break
                doc[sensor][key] = v
    sheet = read_sheet(doc, sheet_file)
    if not any(sheet.values()):
        raise UsageError("no data sheet value given (a SHEET_FILE or options such as --gyro-arw, --accel-vrw)")
    try:
        w = units.convert(rms_rate, "rad/s")
        f = units.convert(rms_specific_force, "m/s^2")
    except units.UnitError as e:
        raise UsageError(f"--rms-rate/--rms-specific-force: {e}") from None
    if not (w >= 0 and f >= 0):
        raise UsageError("--rms-rate and --rms-specific-force must not be negative")
    tab, notes = datasheet_tuning(sheet, sigma=bias_instability_is_sigma, rms_rate=w, rms_force=f)
    config.validate(tab)
    given = "; ".join(f"{s}.{k} = {_g(v)}" for s in ("gyro", "accel") for k, v in sheet[s].items())
    header = "\n".join([f"insgps {__version__} datasheet: [imu] tuning from the data sheet values (in the units of "
                        "`insgps datasheet --help`)", given,
                        f"scale factor / misalignment at RMS rate {w:g} rad/s, specific force {f:g} m/s^2", *notes,
                        "use with: insgps replay LOG --config THIS.toml (formats/sensors.md, formats/config.md)"])
    text = config.to_toml(tab, header=header)
    if output is None:
        click.echo(text, nl=False)
        return
    from .io.atomic import atomic_output

    with atomic_output(output, force=force) as tmp:
        with open(tmp, "w") as fh:
            fh.write(text)
    click.echo(f"wrote {output}")
