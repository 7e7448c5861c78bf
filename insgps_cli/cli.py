"""The `insgps` command line: parse, wire, report. No math here.

Heavy modules (numpy, scipy, rerun, mcap) are imported inside the commands so that
``insgps --help`` stays fast.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time

import click

from . import __version__
from .errors import InsgpsError

SCENARIO_HELP = """Scenarios: circle (the thesis's level circle: 300 m/s, period 300π s, 36.5°N 2.9°E 3000 m),
straight (cruise, +1 m/s² acceleration, cruise, deceleration, cruise), figure8 (two 120 s loops of
opposite turn), static (at rest), profile FILE (a TOML list of segments, see formats/profile.md)."""


#: commands defined in their own modules, imported only when listed or run (each module imports
#: click only at module level, so ``insgps --help`` stays fast)
_LAZY = {
    "inspect": "insgps_cli.cli_inspect:inspect",
    "score": "insgps_cli.cli_score:score",
    "montecarlo": "insgps_cli.cli_montecarlo:montecarlo",
    "datasheet": "insgps_cli.cli_datasheet:datasheet",
    "allan": "insgps_cli.cli_allan:allan",
    "tune": "insgps_cli.cli_tune:tune",
}


class _Group(click.Group):
    """Every user-facing failure is one line on stderr and an exit code, never a traceback."""

    def list_commands(self, ctx):
        return sorted(set(super().list_commands(ctx)) | set(_LAZY))

    def get_command(self, ctx, name):
        cmd = super().get_command(ctx, name)
        if cmd is None and name in _LAZY:
            import importlib

            mod, attr = _LAZY[name].split(":")
            try:
                cmd = getattr(importlib.import_module(mod), attr)
            except (ImportError, AttributeError):   # a command module not installed in this build
                return None
            self.add_command(cmd, name)
        return cmd

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        try:
            rv = super().main(args=args, prog_name=prog_name or "insgps", complete_var=complete_var,
                              standalone_mode=False, **extra)
        except click.exceptions.Exit as e:
            sys.exit(e.exit_code)
        except click.exceptions.NoArgsIsHelpError as e:
            # bare `insgps` (or a group without its command): the help, not an error
            click.echo(e.ctx.get_help())
            sys.exit(0)
        except click.ClickException as e:
            click.echo(f"insgps: error: {e.format_message()}", err=True)
            sys.exit(e.exit_code)
        except click.Abort:
            click.echo("insgps: aborted", err=True)
            sys.exit(1)
        except BrokenPipeError:
            sys.exit(1)
        sys.exit(rv if isinstance(rv, int) else 0)

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except InsgpsError as e:
            from .errors import plain

            click.echo(f"insgps: error: {plain(e)}", err=True)
            ctx.exit(e.exit_code)
        except KeyboardInterrupt:
            click.echo("insgps: interrupted", err=True)
            ctx.exit(130)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, "--version", prog_name="insgps")
def main():
    """insgps: offline INS/GPS analysis.

    Simulate a trajectory with exact IMU data and realistic sensor errors (generate), replay
    estimators over a log (replay: free strapdown, a 15-state error-state EKF in closed and open
    loop), and open the resulting Rerun recording to see truth, estimates, ±3σ envelopes,
    innovations and error statistics side by side.

    Frames: NED navigation, FRD body; SI units; Hamilton quaternions body->NED.
    """


# --------------------------------------------------------------------------------------------
def _parse_triple(ctx, param, value):
    if value is None:
        return None
    try:
        parts = [float(x) for x in value.split(",")]
    except ValueError:
        raise click.BadParameter(f"'{value}' is not a comma-separated list of numbers") from None
    if len(parts) == 1:
        parts = parts * 3
    if len(parts) != 3 or not all(math.isfinite(x) for x in parts):
        raise click.BadParameter(f"'{value}' must be 1 or 3 finite numbers")
    return tuple(parts)


def _parse_windows(ctx, param, value):
    out = []
    for v in value or ():
        try:
            a, b = (float(x) for x in v.split(":"))
        except ValueError:
            raise click.BadParameter(f"'{v}' is not START:LENGTH in seconds") from None
        if not (b > 0 and a >= 0):
            raise click.BadParameter(f"'{v}': START must be >= 0 and LENGTH > 0")
        out.append((a, b))
    return tuple(out)


def _positive(ctx, param, value):
    if value is not None and not value > 0:
        raise click.BadParameter(f"must be positive, not {value}")
    return value


@main.command(epilog=SCENARIO_HELP)
@click.argument("scenario")
@click.argument("profile_file", required=False, type=click.Path(dir_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(),
              help="Output log: FILE.mcap (ROS 2 messages, REP-103/145 frames) or a folder (CSV files in NED/FRD).")
@click.option("--preset", default="tactical", show_default=True,
              help="IMU error preset: ideal, thesis, consumer, tactical, navigation.")
@click.option("--sensors", "sensors_path", type=click.Path(dir_okay=False), default=None,
              help="TOML with [imu], [gps] and [mag] tables in datasheet units (deg/√h, m/s/√h, deg/h, mg, ppm, "
              "mrad; see formats/sensors.md); each table starts from --preset / --gps-preset unless it names "
              "its own preset. Options given on the command line override the file.")
@click.option("--thesis-bias-mode", type=click.Choice(["constant", "per_sample"]), default=None,
              help="With --preset thesis: bias drawn once per run (constant, default) or at every sample.")
@click.option("--no-scale-misalignment", is_flag=True,
              help="Leave out the preset's scale-factor and misalignment errors: the injected errors are then purely "
              "additive biases and noise (a 15-state filter absorbs scale and misalignment into its biases).")
@click.option("--gps-preset", default=None, help="GPS noise preset: thesis (0.1 m, 0.1 m/s) or realistic "
              "(2/2/4 m, 0.1 m/s). Default: thesis for --preset thesis, else realistic.")
@click.option("--gps-sigma-pos", callback=_parse_triple, help="GPS position sigma N,E,D [m] (overrides the preset).")
@click.option("--gps-sigma-vel", callback=_parse_triple, help="GPS velocity sigma N,E,D [m/s].")
@click.option("--lever-arm", callback=_parse_triple, help="IMU->antenna lever arm F,R,D [m] in body axes.")
@click.option("--outage", "outages", multiple=True, callback=_parse_windows,
              help="GPS outage START:LENGTH [s]; repeatable.")
@click.option("--seed", type=int, default=1, show_default=True, help="Random seed (same seed -> same bytes).")
@click.option("--duration", type=float, callback=_positive, help="Duration [s] (default per scenario; circle: 300π).")
@click.option("--imu-rate", type=float, default=100.0, show_default=True, callback=_positive, help="IMU rate [Hz].")
@click.option("--gps-rate", type=float, default=1.0, show_default=True, callback=_positive,
              help="GPS rate [Hz]; must divide the IMU rate.")
@click.option("--mag-rate", type=float, default=None, callback=_positive,
              help="Magnetometer rate [Hz] (default: the IMU rate up to 100 Hz, else the largest divisor of it below 100 Hz).")
@click.option("--mag-noise", type=float, default=None, help="Magnetometer white noise sigma [µT] (default 0 for "
              "thesis, 0.1 otherwise).")
@click.option("--no-mag", is_flag=True, help="Do not write a magnetometer stream.")
@click.option("--truth-rate", type=float, default=None, callback=_positive,
              help="Truth rate [Hz] (default: the IMU rate).")
@click.option("--imu-sampling", type=click.Choice(["average", "instantaneous"]), default="average", show_default=True,
              help="What the IMU rate columns hold: the mean rate over each interval (increment/dt, an "
              "integrating IMU) or the instantaneous rate at the stamp.")
@click.option("--lat", type=float, help="Start latitude [deg] (default 36.5).")
@click.option("--lon", type=float, help="Start longitude [deg] (default 2.9).")
@click.option("--height", type=float, help="Start ellipsoidal height [m] (default 3000).")
@click.option("--heading", type=float, help="Start heading [deg from north] (default 0).")
@click.option("--speed", type=float, help="Start ground speed [m/s] (default per scenario).")
@click.option("--force", is_flag=True, help="Overwrite an existing output.")
def generate(scenario, profile_file, output, preset, sensors_path, thesis_bias_mode, no_scale_misalignment, gps_preset, gps_sigma_pos, gps_sigma_vel,
             lever_arm, outages, seed, duration, imu_rate, gps_rate, mag_rate, mag_noise, no_mag, truth_rate,
             imu_sampling, lat, lon, height, heading, speed, force):
    """Simulate SCENARIO and write a log with exact ideal IMU data, sensor errors, GPS fixes,
    magnetometer and the truth alongside.

    The ideal IMU follows SPEC §7.2 (earth rate, transport rate, normal gravity), integrated to
    increments with Gauss-Legendre quadrature; sensor errors (bias, Gauss-Markov instability,
    ARW/VRW, rate random walk, scale factor, misalignment) are seeded by --seed. The log is
    generated and written in time chunks: memory does not grow with --duration (10 h at 200 Hz
    fits in a few hundred MB).
    """
    from .sim.setup import build_generation
    from .sim.stream import write_stream

    src = click.get_current_context().get_parameter_source("gps_rate")
    setup = build_generation(
        scenario, profile_file, preset=preset, sensors_path=sensors_path, thesis_bias_mode=thesis_bias_mode,
        no_scale_misalignment=no_scale_misalignment, gps_preset=gps_preset, gps_sigma_pos=gps_sigma_pos,
        gps_sigma_vel=gps_sigma_vel, lever_arm=lever_arm, outages=outages, duration=duration, imu_rate=imu_rate,
        gps_rate=gps_rate, gps_rate_given=src == click.core.ParameterSource.COMMANDLINE, mag_rate=mag_rate,
        mag_noise=mag_noise, no_mag=no_mag, truth_rate=truth_rate, imu_sampling=imu_sampling, lat=lat, lon=lon,
        height=height, heading=heading, speed=speed)
    traj, preset_label = setup.traj, setup.preset_label
    t_start = time.monotonic()
    gen = setup.stream(seed)       # generated and written in time chunks: memory O(chunk)
    write_stream(gen, output, force=force)
    el = time.monotonic() - t_start
    n = gen.counts
    click.echo(f"wrote {output}: {traj.name}, {gen.t_end:.1f} s, {n['imu']} IMU samples at {imu_rate:g} Hz, "
               f"{n['gps']} GPS fixes, {n['mag'] or 0} magnetometer samples, "
               + (f"{n['odometer']} odometer samples (scale factor {100 * gen.meta['odometer_scale']:+.3f} %), "
                  if n["odometer"] is not None else "")
               + f"preset {preset_label}, seed {seed} ({el:.1f} s)")


# --------------------------------------------------------------------------------------------
def _parse_outage_schedule(ctx, param, value):
    if value is None:
        return None
    parts = value.split(":")
    try:
        nums = [float(x) for x in parts]
    except ValueError:
        raise click.BadParameter(f"'{value}' is not START:LENGTH[:PERIOD] in seconds") from None
    if len(nums) not in (2, 3) or nums[0] < 0 or nums[1] <= 0 or (len(nums) == 3 and nums[2] <= nums[1]):
        raise click.BadParameter(f"'{value}': need START >= 0, LENGTH > 0 and PERIOD > LENGTH")
    return tuple(nums)


def _Progress(label, mode=None, unit=""):
    """A progress(k, n) callback on stderr (insgps_cli.progress: a bar on a terminal, periodic
    lines elsewhere, per --progress)."""
    from .progress import Progress

    return Progress(label, mode, unit=unit)


PROGRESS_HELP = ("Progress on stderr: auto = a bar on a terminal and a line every 10 s elsewhere (a pipe, CI, "
                 "nohup) for work longer than that; always = from the start (lines every 2 s); never = none. "
                 "Default: auto, or INSGPS_PROGRESS (1 = always, 0 = never).")


REPORT_HELP = ("Write a static report DIR/index.html (self-contained: figures embedded; the PNGs also in DIR): "
               "track, errors with ±3σ, NIS with the gate, outage drift, biases, summary table, provenance. "
               "Drawn headless with matplotlib; no viewer needed.")


def progress_option(f):
    return click.option("--progress", "progress_mode", type=click.Choice(["auto", "always", "never"]), default=None,
                        help=PROGRESS_HELP)(f)


def reader_options(f):
    """The options that tell the readers how to read a log (shared by replay, inspect, score)."""
    opts = [
        click.option("--format", "log_format", default=None,
                     help="Force the input reader (mcap, csv, rtklib-pos, kfgins, mapped; default: detected)."),
        click.option("--mapping", type=click.Path(dir_okay=False), default=None,
                     help="TOML column mapping for generic CSV/text logs (formats/mapping.md)."),
        click.option("--imu-frame", type=click.Choice(["flu", "frd"]), default=None,
                     help="Body frame of the log's IMU axes (ROS REP-145 default: flu)."),
        click.option("--imu-topic", default=None, help="MCAP topic of the IMU (default: chosen by schema)."),
        click.option("--gps-topic", default=None, help="MCAP topic of the GNSS fixes."),
        click.option("--vel-topic", default=None, help="MCAP topic of the GNSS velocity (Twist[WithCovariance]Stamped)."),
        click.option("--mag-topic", default=None, help="MCAP topic of the magnetometer."),
        click.option("--truth-topic", default=None, help="MCAP topic of the reference (truth) trajectory."),
        click.option("--odom-topic", default=None,
                     help="MCAP topic of a wheel odometer: nav_msgs/Odometry or geometry_msgs/TwistStamped "
                     "(TwistWithCovarianceStamped) with the twist in the body frame; its linear.x is the speed "
                     "for --aiding odometer (our own logs mark theirs; default: none)."),
        click.option("--time", "time_source", type=click.Choice(["header", "log"]), default=None,
                     help="MCAP message time: header.stamp (default) or the log time."),
        click.option("--gps-quality", default=None, metavar="Q[,Q...]",
                     help="Accepted solution quality flags of RTKLIB .pos fixes (default: 1,2 = fix, float)."),
    ]
    for o in reversed(opts):
        f = o(f)
    return f


def reader_kwargs(log_format=None, mapping=None, imu_frame=None, imu_topic=None, gps_topic=None, vel_topic=None,
                  mag_topic=None, truth_topic=None, odom_topic=None, time_source=None, gps_quality=None) -> dict:
    """The read_log keyword options from the values of :func:`reader_options` (None = not given)."""
    from .errors import UsageError

    topics = {k: v for k, v in (("imu", imu_topic), ("gps", gps_topic), ("vel", vel_topic), ("mag", mag_topic),
                                ("truth", truth_topic), ("odom", odom_topic)) if v}
    q = None
    if gps_quality:
        try:
            q = tuple(int(x) for x in gps_quality.split(","))
        except ValueError:
            raise UsageError(f"--gps-quality: '{gps_quality}' is not a comma-separated list of integers") from None
    return {"format": log_format, "mapping": mapping, "imu_frame": imu_frame, "topics": topics or None,
            "time": time_source, "gps_quality": q}


READER_KEYS = ("log_format", "mapping", "imu_frame", "imu_topic", "gps_topic", "vel_topic", "mag_topic",
               "truth_topic", "odom_topic", "time_source", "gps_quality")


def accept_option(f):
    """--accept CHECK (repeatable): run on past that one check's error (insgps_cli.validate)."""
    return click.option("--accept", "accept", multiple=True, metavar="CHECK",
                        help="Go on past the error of this one load-time check (its id, e.g. accel-units, "
                        "gps-cov-invalid; repeatable; list: formats/README.md \"Load-time checks\"), or exit 0 "
                        "after the result check estimator-diverged (replay). Declaring the truth (the unit or frame "
                        "in a --mapping file, --imu-frame) is the better fix.")(f)


REPLAY_EPILOG = """Estimators: ins (free strapdown with its covariance propagated: the ±3σ envelopes show the
drift), ekf-closed (15-state error-state EKF, errors fed back after each fix), ekf-open (the same
filter in open loop: the INS is never corrected and the output is INS minus the estimated error),
ogg (the thesis's velocity-aided attitude observer, SPEC §6, corrected: attitude only, no bias
estimation, position = the GPS fixes; needs a magnetometer and GPS velocity; [ogg] earth_model =
paper by default for fidelity to the thesis, ned recommended for real use).
Tuning keys and presets: formats/config.md."""


@main.command(epilog=REPLAY_EPILOG)
@click.argument("log_path", metavar="LOG", type=click.Path())
@click.option("-e", "--estimator", "estimators", multiple=True,
              help="Estimator to run (repeatable): ins, ekf-closed, ekf-open, ogg. Default: ekf-closed and ins.")
@click.option("-o", "--output", type=click.Path(), default=None,
              help="Rerun recording to write (default: LOG's name with .rrd, in the current folder).")
@click.option("--no-recording", is_flag=True, help="Do not write a recording (summary only).")
@click.option("--config", "config_path", type=click.Path(), default=None, help="Tuning TOML (see formats/config.md).")
@click.option("--preset", type=click.Choice(["default", "thesis", "physical"]), default=None,
              help="Tuning preset under the config file. Default: physical when the log carries its sensor "
              "model (logs from insgps generate), else default.")
@click.option("--print-config", is_flag=True, help="Print the resolved configuration as TOML and exit.")
@click.option("--init", "init_method", type=click.Choice(["truth", "align", "gps", "config"]), default=None,
              help="Initialisation: from the log's truth, by coarse alignment over a static start (the heading "
              "from the GPS course once moving when nothing else gives it), from GPS position and course (GPS "
              "velocity, or the course over ground of the fixes), or the state [init] gives. Default: config when "
              "[init] (or a KF-GINS YAML) gives a position, else truth when the log has it, else gps when moving, "
              "else align.")
@click.option("--init-error", type=click.Choice(["sample", "none"]), default=None,
              help="With --init truth: draw the initial position/velocity/attitude error from the filter's P0 with "
              "the log's seed (sample; the default on simulated logs, which carry their seed) or start exactly at "
              "the truth (none; the default on other logs). The summary says which.")
@click.option("--gnss-outage", callback=_parse_outage_schedule, default=None, metavar="START:LENGTH[:PERIOD]",
              help="Remove GPS fixes in windows [START, START+LENGTH) (repeated every PERIOD s); the summary "
              "reports the drift in each window and the KF-GINS Table 2 statistic.")
@click.option("--outage-passes", type=click.IntRange(min=1), default=1, show_default=True, metavar="N",
              help="Run the --gnss-outage schedule N times, the starts shifted by PERIOD/N each (900:60:180 with 3 "
              "passes: outages from 900, 960 and 1020 s, as the KF-GINS paper), and pool every outage in the "
              "statistic; the recording and the export keep each pass apart (ESTIMATOR.passK).")
@click.option("--mechanization", type=click.Choice(["B", "A"], case_sensitive=False), default=None,
              help="Strapdown algorithm for every estimator: B (increments with coning/sculling, the default) or "
              "A (first order on rates, the thesis's); overrides [filter] mechanization.")
@click.option("--aiding", default=None, metavar="SOURCES",
              help="Aiding beside the GNSS for the EKFs, comma-separated: nhc (non-holonomic constraint), zupt "
              "(zero velocity while still), zaru (zero angular rate while still), odometer (the log's wheel speed); "
              "'none' = off. Overrides [aiding] sources; tuned in [aiding] (formats/config.md).")
@click.option("--summary-json", type=click.Path(), default=None, help="Write the summary numbers as JSON.")
@click.option("--max-plot-rate", type=float, default=50.0, show_default=True,
              help="Decimate plotted series to at most this rate [Hz]; 0 = full rate. Statistics use all samples.")
@click.option("--export", "export_dir", type=click.Path(file_okay=False), default=None,
              help="Write each estimator's solution (time, position, velocity, attitude, their sigmas, biases) "
              "to DIR/ESTIMATOR.parquet (or .csv, see --export-format; formats/export.md).")
@click.option("--export-format", default="parquet", show_default=True, metavar="FORMAT[,FORMAT...]",
              help="File formats of --export, comma separated: parquet (binary float64 columns, lossless; about "
              "13x faster to write than the CSV of 1 h at 200 Hz), csv (shortest round-trip decimals, ~550 MB per "
              "hour at 200 Hz), both (csv,parquet), and tracks for other tools at most 10 epochs a second: kml "
              "(Google Earth), gpx, pos (RTKLIB, for rtkplot). E.g. parquet,kml,gpx,pos.")
@click.option("--report", "report_dir", type=click.Path(file_okay=False), default=None, metavar="DIR",
              help=REPORT_HELP)
@reader_options
@progress_option
@accept_option
@click.option("--force", is_flag=True, help="Overwrite existing outputs (never an input of the run).")
def replay(log_path, estimators, output, no_recording, config_path, preset, print_config, init_method, init_error,
           gnss_outage, outage_passes, mechanization, aiding, summary_json, max_plot_rate, export_dir, export_format,
           report_dir, force, progress_mode, accept,
           **reader_values):
    """Run estimators over LOG offline and write a Rerun recording and an error summary.

    LOG is any log the readers know: MCAP (ours, ROS 2 / rosbag2, Foxglove), our CSV folder, a
    KF-GINS dataset, or any CSV/text log with --mapping FILE.toml (formats/mapping.md); see
    `insgps inspect LOG`. Open the recording with `rerun RUN.rrd`.
    """
    from . import estimators as est
    from .errors import UsageError
    from .pipeline import ReplayJob, pass_names, run_replay

    names = list(estimators) or ["ekf-closed", "ins"]
    for n in names:
        if n not in est.names():
            raise UsageError(f"unknown estimator '{n}' (choose from: {', '.join(est.names())})")
    names = list(dict.fromkeys(names))
    if aiding is not None:
        from .aiding import parse_list

        aiding = ",".join(parse_list(aiding))
    if outage_passes > 1 and (gnss_outage is None or len(gnss_outage) != 3):
        raise UsageError("--outage-passes needs --gnss-outage START:LENGTH:PERIOD (the passes shift the starts by "
                         "PERIOD / passes)")
    if not os.path.exists(log_path):
        from .errors import LogError

        raise LogError(log_path, None, "no such file or folder")     # as read_log says it in every command
    from .validate import check_accept_ids

    accept = check_accept_ids(accept)
    inputs = input_files(log_path, config_path, reader_values.get("mapping"))
    rrd = None
    if not no_recording and not print_config:
        rrd = output or (os.path.splitext(os.path.basename(os.path.normpath(log_path)))[0] + ".rrd")
        _check_output(rrd, force, inputs, "the recording (-o)")
    if summary_json and not print_config:
        _check_output(summary_json, force, inputs, "--summary-json")

    if export_dir and not print_config:
        from .errors import OutputError
        from .export import check_export_dir

        if os.path.isdir(log_path) and os.path.realpath(export_dir) == os.path.realpath(log_path):
            raise OutputError(f"{export_dir}: --export is the input log folder; refused even with --force "
                              "(choose another folder)")
        for p in check_export_dir(export_dir, pass_names(names, outage_passes), export_format, force):
            _check_output(p, True, inputs, "--export")
    if report_dir and not print_config:
        from .errors import OutputError
        from .report_html import check_report_dir

        if os.path.isdir(log_path) and os.path.realpath(report_dir) == os.path.realpath(log_path):
            raise OutputError(f"{report_dir}: --report is the input log folder; refused even with --force "
                              "(choose another folder)")
        check_report_dir(report_dir, force)
        _check_output(os.path.join(report_dir, "index.html"), True, inputs, "--report")
    job = ReplayJob(log_path, names, rrd, config_path=config_path, preset=preset, print_config=print_config,
                    init_method=init_method, init_error=init_error, gnss_outage=gnss_outage,
                    outage_passes=outage_passes, mechanization=mechanization, aiding=aiding,
                    max_plot_rate=max_plot_rate, export_dir=export_dir, export_format=export_format, force=force,
                    report_dir=report_dir,
                    read=reader_kwargs(**reader_values), command_line=" ".join(sys.argv), accept=accept)
    from .estimators.ekf import on_first_compile

    on_first_compile(lambda: click.echo(COMPILE_NOTICE, err=True))
    report = _EchoReport(progress_mode)
    summary = run_replay(job, report)
    if summary is not None and summary_json:
        write_summary_json(summary_json, summary)
    if summary is not None:
        from .health import raise_diverged

        raise_diverged(log_path, summary["diverged"], report.warning)   # exit 3 once every output is written


#: said once on stderr when a replay compiles the numba kernels (a cache miss: first run after an
#: install or a change; bench/bench_coldstart.py measures that run against a warm one)
COMPILE_NOTICE = ("insgps: compiling the numba kernels for this machine (first run after an install or an "
                  "update; cached for later runs)")


class _EchoReport:
    """The pipeline's report on stdout (warnings on stderr), progress on stderr (--progress)."""

    line = staticmethod(click.echo)

    def __init__(self, progress_mode=None):
        self.progress_mode = progress_mode

    def warning(self, text):
        from .errors import plain

        click.echo(f"insgps: warning: {plain(text)}", err=True)

    def config(self, toml_text):
        click.echo(toml_text, nl=False)

    def summaries(self, summaries):
        _print_summary(summaries)

    def pooled(self, passes):
        _print_pooled(passes)

    def progress(self, name):
        return _Progress(name, self.progress_mode, unit=" epochs")


def write_summary_json(path, summary: dict) -> None:
    """--summary-json: the summary as JSON (NaN/inf as null), written atomically (the caller has
    checked --force before the run)."""
    from .io.atomic import atomic_output

    with atomic_output(path, force=True) as tmp:
        with open(tmp, "w") as f:
            json.dump(_clean(summary), f, indent=2)
    click.echo(f"wrote {path}")


def input_files(*paths) -> set[str]:
    """The real paths of the input files of a run (a folder: every file in it and its sub-folders,
    two levels deep), for :func:`_check_output`."""
    out = set()
    for p in paths:
        if not p or not os.path.exists(p):
            continue
        out.add(os.path.realpath(p))
        if os.path.isdir(p):
            for root, dirs, files in os.walk(p):
                if root.count(os.sep) - str(p).rstrip(os.sep).count(os.sep) >= 2:
                    dirs[:] = []
                out.update(os.path.realpath(os.path.join(root, f)) for f in files)
    return out


def _check_output(path, force, inputs=(), what=None):
    """An output path: its folder must exist, an existing file needs --force, and an input of this
    run (``inputs``: real paths, see :func:`input_files`) is refused even with --force."""
    from .errors import OutputError

    if inputs and os.path.realpath(path) in inputs:
        raise OutputError(f"{path}: {what or 'the output'} is an input of this run; refused even with --force "
                          "(choose another path)")
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        raise OutputError(f"{path}: folder {parent} does not exist")
    if os.path.exists(path) and not force:
        raise OutputError(f"{path} exists; use --force to overwrite")


def _clean(x):
    import numpy as np

    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if math.isfinite(v) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def _fmt(v, w=9, p=3):
    """A right-aligned number that never runs into its neighbour."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-".rjust(w)
    txt = f"{v:.{p}f}" if abs(v) < 10 ** (w - p - 3) else f"{v:.4g}"
    return " " + txt.rjust(w - 1)


def _print_summary(summaries):
    for s in summaries:
        click.echo("")
        click.echo(f"== {s['estimator']}  ({s['epochs']} epochs, {s['duration_s']:.1f} s, {s.get('wall_time_s', 0):.1f} s wall)")
        e = s.get("errors")
        if e:
            click.echo(f"   {'':14}{'N':>9}{'E':>9}{'D':>9}   (RMS / max)")
            for key, label in (("position_m", "position [m]"), ("velocity_mps", "velocity [m/s]")):
                c = e[key]
                click.echo(f"   {label:<14}" + "".join(_fmt(c[a]['rms']) for a in "NED") + "   RMS")
                click.echo(f"   {'':<14}" + "".join(_fmt(c[a]['max']) for a in "NED") + "   max")
            c = e["attitude_deg"]
            click.echo(f"   {'':14}{'roll':>9}{'pitch':>9}{'yaw':>9}")
            click.echo(f"   {'attitude [deg]':<14}" + "".join(_fmt(c[a]['rms'], p=4) for a in ("roll", "pitch", "yaw"))
                       + "   RMS")
            click.echo(f"   {'':<14}" + "".join(_fmt(c[a]['max'], p=4) for a in ("roll", "pitch", "yaw")) + "   max")
            click.echo(f"   horizontal position RMS {e['position_m']['horizontal']['rms']:.3f} m, "
                       f"3-D max {e['position_m']['3d']['max']:.3f} m")
        fb = s.get("final_bias_error")
        if fb and fb.get("accel_sigma_mps2") is not None:
            click.echo("   final bias error: accel " + ", ".join(f"{x:+.2e}" for x in fb["accel_mps2"]) + " m/s² (σ "
                       + ", ".join(f"{x:.1e}" for x in fb["accel_sigma_mps2"]) + "); gyro "
                       + ", ".join(f"{x:+.3f}" for x in fb["gyro_degph"]) + " deg/h (σ "
                       + ", ".join(f"{x:.3f}" for x in fb["gyro_sigma_degph"]) + ")")
        ie = s.get("imu_errors")
        if ie:
            groups = {}
            for key, v in ie.items():
                groups.setdefault(key.rsplit("/", 1)[0], []).append((key.rsplit("/", 1)[1], v))
            for grp, items in groups.items():
                unit = items[0][1]["unit"]
                p = 1 if unit == "ppm" else 3
                click.echo(f"   {grp.replace('/', ' ').replace('_', '-')} [{unit}]: " + ", ".join(
                    f"{ax} {v['estimate']:+.{p}f}" + (f" ± {v['sigma']:.{p}f}" if v["sigma"] is not None else "")
                    + (f" (error {v['error']:+.{p}f})" if v["error"] is not None else "") for ax, v in items))
        g = s.get("gps")
        if g:
            re = g.get("reanchored", 0)
            click.echo(f"   GPS fixes: {g['used']} used{f' ({re} of them re-anchoring the filter)' if re else ''}, "
                       f"{g['rejected']} rejected by the χ² gate, of {g['available']}")
        nis = s.get("nis")
        if nis:
            ex = nis.get("excluded") or 0
            click.echo(f"   mean NIS {nis['mean']:.2f} over the {nis['fixes']} fixes inside the gate (dof {nis['dof']:.0f}, "
                       f"95% band for the mean [{nis['band_time_mean'][0]:.2f}, {nis['band_time_mean'][1]:.2f}]: "
                       f"{'inside' if nis['inside'] else 'OUTSIDE'})"
                       + (f"; the {ex} outside it (rejected or re-anchoring) have mean NIS {nis['excluded_mean']:.4g}"
                          if ex else ""))
            w = nis.get("whiteness")
            if w and w["white"]:
                click.echo(f"   innovations white: lag-1 autocorrelation of every component within its 95% bound "
                           f"(|rho| <= {max(w['bound'].values()):.3f})")
            elif w:
                off = sorted((k for k in w["lag1"] if abs(w["lag1"][k]) > w["bound"][k]), key=lambda k: -abs(w["lag1"][k]))
                lo, hi = w["band_correlated"]
                click.echo("   innovations NOT white: lag-1 autocorrelation " + ", ".join(
                    f"{k.replace('_', ' ')} {w['lag1'][k]:+.2f}" for k in off[:3]) + (f" and {len(off) - 3} more" if len(off) > 3
                    else "") + f" (95% bound ±{max(w['bound'][k] for k in off):.3f}); the NIS band above assumes white "
                    f"innovations: with their correlation ({w['nis_effective_fixes']:.0f} effective of {nis['fixes']} fixes) "
                    f"it is [{lo:.2f}, {hi:.2f}]: {'inside' if w['inside_correlated'] else 'OUTSIDE'}")
        for src, a in (s.get("aiding") or {}).items():
            if src == "still":
                click.echo(f"   standstill detector: still at {a['epochs']} IMU epochs ({100 * a['fraction']:.1f} %)")
                continue
            mn = a.get("mean_nis")
            re = f" ({a['reanchors']} of them re-anchoring velocity and attitude after gate refusals)" if a.get("reanchors") else ""
            click.echo(f"   aiding {src}: {a['accepted']} updates used{re}, {a['rejected']} rejected by the χ² gate, of "
                       f"{a['updates']}; mean NIS {'-' if mn is None else f'{mn:.2f}'} (dof {a['dof']})"
                       + (f"; scale factor {100 * a['scale_factor']:+.3f} % (σ {100 * a['scale_factor_sigma']:.3f} %)"
                          if "scale_factor" in a else "")
                       + (f", truth {100 * a['scale_factor_truth']:+.3f} % ({a['scale_factor_error_sigmas']:+.1f} σ)"
                          if "scale_factor_error_sigmas" in a else ""))
        nees = s.get("nees")
        if nees:
            ne = nees.get("effective_samples")
            click.echo(f"   mean NEES {nees['mean']:.2f} ({nees.get('dof', 15)} dof, 95% band for the mean [{nees['band_time_mean'][0]:.2f}, "
                       f"{nees['band_time_mean'][1]:.2f}]"
                       + (f" from {ne:.0f} effective samples of {nees['epochs']} correlated epochs: "
                          f"{'inside' if nees['inside'] else 'OUTSIDE'}" if ne is not None else "")
                       + f"); {100 * nees['fraction_in_single_epoch_band']:.0f}% of update epochs inside the "
                       "single-epoch band")
        gaps = s.get("imu_gaps")
        if gaps:
            click.echo(f"   IMU gaps longer than [filter] max_imu_gap: {len(gaps)}, not integrated across:")
            for g in gaps:
                rt = g.get("restart_t")
                click.echo(f"     {g['start']:8.1f}–{g['end']:8.1f} s ({g['length_s']:.2f} s): "
                           + (f"restarted at the GPS fix of {rt:.1f} s" if rt is not None else
                              "no GPS fix to restart from: no solution until the next gap"))
        o = s.get("outages")
        if o and o.get("windows"):
            click.echo(f"   GNSS outages (drift against {o['reference']}):")
            print_outage_table(o["windows"], o["kfgins_table2"])


def _print_pooled(p):
    """--outage-passes: the KF-GINS Table 2 statistic over the outages of every pass."""
    click.echo("")
    click.echo(f"== pooled over {p['passes']} outage passes ({p['length_s']:g} s every {p['period_s']:g} s, starts "
               + ", ".join(f"{x:g}" for x in p["starts_s"]) + " s): KF-GINS Table 2")
    click.echo(f"   {'estimator':<14}{'outages':>8}{'N':>9}{'E':>9}{'horiz.':>9}{'height':>9}{'3D':>9}"
               f"{'roll':>9}{'pitch':>9}{'yaw':>9}   RMS of the per-outage max [m, deg]")
    for n, t in p["pooled"].items():
        click.echo(f"   {n:<14}{t['outages']:>8}" + "".join(_fmt(t.get(k), 9) for k in
                   ("north_m", "east_m", "horizontal_m", "height_m", "3d_m"))
                   + "".join(_fmt(t.get(k), 9, 4) for k in ("roll_deg", "pitch_deg", "yaw_deg")))


def print_outage_table(rows, table2, indent="     "):
    """The per-outage maxima and the KF-GINS Table 2 line (replay, score, montecarlo)."""
    att = any(r.get("max_roll") is not None for r in rows)
    click.echo(f"{indent}{'outage [s]':^19}{'N':>9}{'E':>9}{'horiz.':>9}{'height':>9}{'3-D':>9}"
               + (f"{'roll':>9}{'pitch':>9}{'yaw':>9}" if att else "") + "   max |error| [m" + (", deg]" if att else "]"))
    for w in rows:
        click.echo(f"{indent}{w['start']:>8.1f} – {w['end']:<8.1f}" + "".join(
            _fmt(w.get(k), 9) for k in ("max_north", "max_east", "max_horizontal", "max_height", "max_3d"))
            + ("".join(_fmt(w.get(k), 9, 4) for k in ("max_roll", "max_pitch", "max_yaw")) if att else "")
            + ("   cut short by the end of the log: not in the RMS" if w.get("cut_short") else ""))
    t = table2
    if t.get("outages"):
        click.echo(f"{indent}KF-GINS Table 2 (RMS over {t['outages']} outages of each outage's max): horizontal "
                   f"{t['horizontal_m']:.3f} m, height {t['height_m']:.3f} m, 3D {t['3d_m']:.3f} m "
                   f"(N {t['north_m']:.3f}, E {t['east_m']:.3f} m)")
        if t.get("yaw_deg") is not None:
            click.echo(f"{indent}  attitude: roll {t['roll_deg']:.4f}, pitch {t['pitch_deg']:.4f}, "
                       f"yaw {t['yaw_deg']:.4f} deg")
        click.echo(f"{indent}  RMS of the max 3-D error norm (not Table 2's 3D): {t['rms_max_3d_norm_m']:.3f} m")


def entry():
    """The ``insgps`` console script: :func:`main`, then a fast exit.

    The interpreter's own finalization after a replay (tearing down numba's LLVM and Rerun's
    runtime, freeing every module) costs about a second: bench/bench_exit.py, 60 s log with three
    estimators and the recording, 3 interleaved rounds at load 8.9: 1.065 s after main returned with
    the normal exit against 0.055 s with this one (0.5-0.6 s on a quiet machine). By the time main
    returns every output is written, closed and renamed, so the standard streams are flushed, the
    atexit handlers run, and the process ends with os._exit. The only process-level trick left:
    the allocator settings and heap trims that were here cost more than they saved on a long log
    (bench_stream.py: 1 h 579 vs 634 MB, 4 h 1702 vs 1625 MB peak RSS with them vs without).
    In-process callers (tests, CliRunner) use ``main`` and are unaffected."""
    import atexit

    try:
        main()
        code = 0
    except SystemExit as e:
        code = e.code
    if code is None:
        code = 0
    elif not isinstance(code, int):
        print(code, file=sys.stderr)
        code = 1
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):      # a closed pipe: nothing more can be said there
            pass
    atexit._run_exitfuncs()               # CPython's own; what normal interpreter exit runs first
    os._exit(code)


if __name__ == "__main__":  # pragma: no cover
    entry()
