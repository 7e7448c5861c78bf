"""`insgps montecarlo`: a Monte-Carlo campaign of generated runs and the filter-consistency verdicts.

Only click (and the light helpers of cli.py) at module level: numpy, scipy, numba, dask and rerun are
imported inside the command.
"""

from __future__ import annotations

import math
import sys

import click

from .cli import (REPORT_HELP, SCENARIO_HELP, _check_output, _parse_triple, _parse_windows, _positive, _Progress, progress_option,
                  write_summary_json)

EPILOG = """Each run i generates SCENARIO with seed BASE_SEED + i (the options of `insgps generate`), runs the
estimators (tuning: the physical preset derived from the sensor model unless --tuning-preset/--config say
otherwise; initialisation from the truth, with an initial position/velocity/attitude error drawn from the
filter's P0 unless --init-error none) and keeps per-run error, σ, NEES and NIS series. The verdict per
estimator (SPEC §8): consistent when the time mean of the run-averaged NEES lies inside the two-sided 95 %
chi-square band of an N-run average, chi2.ppf([.025, .975], N·dof)/N, and at least 90 % of the epochs are
inside it, and the same for the NIS; optimistic (P too small) when above, conservative when below,
inconsistent when both. A run that fails (exception, NaN/inf, position error above --divergence-m) is
listed with its seed and reason; the campaign completes.

Executors: a local process pool (default, --workers processes), an embedded Dask LocalCluster
(--scheduler local) or an existing Dask cluster (--scheduler tcp://HOST:PORT; its workers need insgps
installed). Every executor gives the same numbers for the same seeds. """ + SCENARIO_HELP


@click.command(epilog=EPILOG)
@click.argument("scenario")
@click.argument("profile_file", required=False, type=click.Path(dir_okay=False))
@click.option("-n", "--runs", type=int, required=True, help="Number of runs.")
@click.option("-e", "--estimator", "estimators", multiple=True,
              help="Estimator (repeatable): ekf-closed, ekf-open, ekf-rts (NEES with the smoothed P at the fixes, NIS of its forward pass), ins, ogg. Default: ekf-closed.")
@click.option("--preset", default="tactical", show_default=True,
              help="IMU error preset: ideal, thesis, consumer, tactical, navigation.")
@click.option("--sensors", "sensors_path", type=click.Path(dir_okay=False), default=None,
              help="Sensor TOML ([imu], [gps], [mag]) as for `insgps generate`.")
@click.option("--thesis-bias-mode", type=click.Choice(["constant", "per_sample"]), default=None,
              help="With --preset thesis: bias drawn once per run (constant, default) or at every sample.")
@click.option("--no-scale-misalignment", is_flag=True, help="Leave out the preset's scale-factor and misalignment errors.")
@click.option("--gps-preset", default=None, help="GPS noise preset: thesis or realistic (default: thesis for the "
              "thesis and ideal presets, else realistic).")
@click.option("--gps-sigma-pos", callback=_parse_triple, help="GPS position sigma N,E,D [m].")
@click.option("--gps-sigma-vel", callback=_parse_triple, help="GPS velocity sigma N,E,D [m/s].")
@click.option("--lever-arm", callback=_parse_triple, help="IMU->antenna lever arm F,R,D [m] in body axes.")
@click.option("--outage", "outages", multiple=True, callback=_parse_windows, help="GPS outage START:LENGTH [s]; repeatable.")
@click.option("--duration", type=float, callback=_positive, help="Duration of each run [s] (default per scenario).")
@click.option("--imu-rate", type=float, default=100.0, show_default=True, callback=_positive, help="IMU rate [Hz].")
@click.option("--gps-rate", type=float, default=1.0, show_default=True, callback=_positive, help="GPS rate [Hz].")
@click.option("--imu-sampling", type=click.Choice(["average", "instantaneous"]), default="average", show_default=True,
              help="What the IMU rate columns hold (see generate).")
@click.option("--mag-noise", type=float, default=None, help="Magnetometer noise sigma [µT] (generated only for -e ogg).")
@click.option("--lat", type=float, help="Start latitude [deg].")
@click.option("--lon", type=float, help="Start longitude [deg].")
@click.option("--height", type=float, help="Start ellipsoidal height [m].")
@click.option("--heading", type=float, help="Start heading [deg].")
@click.option("--speed", type=float, help="Start ground speed [m/s].")
@click.option("--config", "config_path", type=click.Path(), default=None, help="Tuning TOML (formats/config.md).")
@click.option("--aiding", default=None, metavar="SOURCES",
              help="Aiding sources for the EKFs (nhc, zupt, zaru, odometer, comma-separated); overrides [aiding] sources.")
@click.option("--tuning-preset", type=click.Choice(["default", "thesis", "physical"]), default=None,
              help="Tuning preset under the config file (default: physical, from the generated sensor model).")
@click.option("--init", "init_method", type=click.Choice(["truth", "align", "gps"]), default="truth", show_default=True,
              help="Initialisation of the estimators.")
@click.option("--init-error", type=click.Choice(["sample", "none"]), default="sample", show_default=True,
              help="With --init truth: draw each run's initial position/velocity/attitude error from the filter's "
              "P0 (sample: the Monte-Carlo convention), or start exactly at the truth (none: the filter then "
              "looks conservative until it has forgotten P0).")
@click.option("--base-seed", type=int, default=1, show_default=True, help="Seed of run 0 (run i: BASE_SEED + i).")
@click.option("--grid-rate", type=float, default=1.0, show_default=True, callback=_positive,
              help="Rate [Hz] of the common time grid of the per-run error and σ series (RMS vs σ). NEES and NIS "
              "use every update epoch, the full-rate statistics every IMU epoch.")
@click.option("--divergence-m", type=float, default=1000.0, show_default=True,
              help="An aided estimator whose position error exceeds this [m] is recorded as diverged (failed); 0 = off.")
@click.option("-o", "--output", type=click.Path(), default=None, help="Campaign recording (.rrd) to write.")
@click.option("--summary-json", type=click.Path(), default=None, help="Write the aggregates and verdicts as JSON.")
@click.option("--workers", type=int, default=None, help="Worker processes (default: the number of cores; 1 = in this process).")
@click.option("--scheduler", default=None, metavar="local|tcp://HOST:PORT",
              help="Run on Dask: 'local' starts an embedded LocalCluster of --workers processes; an address "
              "connects to an existing cluster. Default: a local process pool.")
@click.option("--inject-fault", "faults", multiple=True, hidden=True, metavar="SEED:KIND",
              help="Test hook: corrupt run SEED (KIND nan: a NaN IMU sample; raise: an exception).")
@click.option("--report", "report_dir", type=click.Path(file_okay=False), default=None, metavar="DIR",
              help=REPORT_HELP.replace("track, errors with ±3σ, NIS with the gate, outage drift, biases, summary table",
                                       "verdicts, run-averaged NEES/NIS with their bands, RMS error against the mean σ"))
@progress_option
@click.option("--force", is_flag=True, help="Overwrite existing outputs.")
def montecarlo(scenario, profile_file, runs, estimators, preset, sensors_path, thesis_bias_mode, no_scale_misalignment,
               gps_preset, gps_sigma_pos, gps_sigma_vel, lever_arm, outages, duration, imu_rate, gps_rate, imu_sampling,
               mag_noise, lat, lon, height, heading, speed, config_path, aiding, tuning_preset, init_method, init_error,
               base_seed, grid_rate, divergence_m, output, summary_json, workers, scheduler, faults, report_dir,
               progress_mode, force):
    """Run a Monte-Carlo campaign of SCENARIO and judge each estimator's consistency (NEES, NIS, RMS
    error against the filter's σ)."""
    from . import __version__
    from . import estimators as est
    from .errors import UsageError

    names = list(dict.fromkeys(estimators or ["ekf-closed"]))
    for n in names:
        if n not in est.names():
            raise UsageError(f"unknown estimator '{n}' (choose from: {', '.join(est.names())})")
    if runs < 1:
        raise UsageError(f"--runs must be at least 1, not {runs}")
    if workers is not None and workers < 1:
        raise UsageError(f"--workers must be at least 1, not {workers}")
    if scheduler is not None and scheduler != "local" and "://" not in scheduler:
        raise UsageError(f"--scheduler: '{scheduler}' is neither 'local' nor an address like tcp://HOST:PORT")
    if not (divergence_m >= 0 and math.isfinite(divergence_m)):
        raise UsageError(f"--divergence-m must be >= 0, not {divergence_m}")
    fault_list = []
    for f in faults:
        try:
            s, kind = f.split(":")
            fault_list.append((int(s), kind))
        except ValueError:
            raise UsageError(f"--inject-fault: '{f}' is not SEED:KIND") from None
    if output:
        _check_output(output, force)
    if summary_json:
        _check_output(summary_json, force)
    if report_dir:
        from .report_html import check_report_dir

        check_report_dir(report_dir, force)

    from . import config as cfgmod
    from .montecarlo import CampaignSpec, FAULT_KINDS, aggregate, run_campaign
    from .sim.setup import build_generation

    for _, kind in fault_list:
        if kind not in FAULT_KINDS:
            raise UsageError(f"--inject-fault: unknown kind '{kind}' (known: {', '.join(FAULT_KINDS)})")
    src = click.get_current_context().get_parameter_source("gps_rate")
    setup = build_generation(
        scenario, profile_file, preset=preset, sensors_path=sensors_path, thesis_bias_mode=thesis_bias_mode,
        no_scale_misalignment=no_scale_misalignment, gps_preset=gps_preset, gps_sigma_pos=gps_sigma_pos,
        gps_sigma_vel=gps_sigma_vel, lever_arm=lever_arm, outages=outages, duration=duration, imu_rate=imu_rate,
        gps_rate=gps_rate, gps_rate_given=src == click.core.ParameterSource.COMMANDLINE, mag_noise=mag_noise,
        no_mag="ogg" not in names, imu_sampling=imu_sampling, lat=lat, lon=lon, height=height, heading=heading,
        speed=speed)
    user = cfgmod.load_toml(config_path) if config_path else {}
    if aiding is not None:
        from .aiding import parse_list

        user = {**user, "aiding": {**user.get("aiding", {}), "sources": ",".join(parse_list(aiding))}}
    cfgmod.validate(user, config_path)        # a bad key is an error now, not N failed runs
    spec = CampaignSpec(setup=setup, estimators=tuple(names), tuning_preset=tuning_preset, user_config=user,
                        config_path=config_path, init_method=init_method, base_seed=base_seed, grid_rate=grid_rate,
                        divergence_m=divergence_m, init_error=init_error, faults=tuple(fault_list))
    # the tuning of seed BASE_SEED, printed once (the physical preset depends on the generated log only
    # through the RMS specific force and rate: the same for every seed of a scenario up to noise)
    dur = setup.traj.duration
    click.echo(f"campaign: {setup.traj.name}, {runs} runs of {dur:.1f} s at {imu_rate:g} Hz, IMU {setup.preset_label}, "
               f"GPS {setup.gps_preset}, seeds {base_seed}..{base_seed + runs - 1}; estimators {', '.join(names)}; "
               f"tuning {tuning_preset or 'physical'}{' + ' + config_path if config_path else ''}; init {init_method}"
               f"{' + initial error drawn from P0' if init_method == 'truth' and init_error == 'sample' else ''}")
    info = {}
    results = run_campaign(spec, runs, workers=workers, scheduler=scheduler, progress=_Progress("runs", progress_mode, unit=" runs"),
                           info=info)
    summary, series = aggregate(spec, results)
    summary.update({"insgps": __version__, "scenario": setup.traj.name, "duration_s": dur, "imu_rate_hz": imu_rate,
                    "imu_preset": setup.preset_label, "gps_preset": setup.gps_preset,
                    "tuning": tuning_preset or "physical", "config": config_path, "init": init_method,
                    "init_error": init_error, "grid_rate_hz": grid_rate, "divergence_m": divergence_m,
                    "executor": info.get("executor"), "wall_time_s": round(info.get("run_s", 0.0), 3),
                    "jit_warm_s": round(info.get("warm_s", 0.0), 3),
                    "run_wall_time_s_mean": _mean([r.get("wall_s") for r in results])})
    click.echo(f"executor: {info.get('executor')}: {info.get('run_s', 0):.1f} s for {runs} runs "
               f"(kernel warm-up {info.get('warm_s', 0):.1f} s)")
    print_campaign(summary)
    if output:
        from .recording_mc import write_campaign_recording

        props = {"tool_version": __version__, "command_line": " ".join(sys.argv), "runs": runs,
                 "base_seed": base_seed, "scenario": setup.traj.name, "imu_preset": setup.preset_label,
                 "estimators": ",".join(names), "failed": len(summary["failed"]),
                 **{f"verdict_{e['estimator']}": e["verdict"] for e in summary["estimators"]}}
        write_campaign_recording(output, summary, series, props=props)
        click.echo(f"wrote {output}  (open it with: rerun {output})")
    if report_dir:
        from .report_html import write_campaign_report

        props = {"tool_version": __version__, "command_line": " ".join(sys.argv), "runs": runs,
                 "seed": f"{base_seed}..{base_seed + runs - 1}", "scenario": setup.traj.name,
                 "preset": tuning_preset or "physical", "init": init_method}
        click.echo(f"wrote {write_campaign_report(report_dir, summary, series, props=props)}")
    if summary_json:
        write_summary_json(summary_json, summary)


def _mean(xs):
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return round(sum(xs) / len(xs), 4) if xs else None


def _num(v, w=10, p=3):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-".rjust(w)
    a = abs(v)
    txt = f"{v:.{p}f}" if (a == 0 or 10 ** -p <= a < 10 ** (w - p - 3)) else f"{v:.3g}"
    return txt.rjust(w)


_COMP_LABEL = {"pos_n": "position N", "pos_e": "position E", "pos_d": "position D", "vel_n": "velocity N",
               "vel_e": "velocity E", "vel_d": "velocity D", "roll": "roll", "pitch": "pitch", "yaw": "yaw",
               "ba_x": "accel bias x", "ba_y": "accel bias y", "ba_z": "accel bias z", "bg_x": "gyro bias x",
               "bg_y": "gyro bias y", "bg_z": "gyro bias z"}


def print_campaign(summary):
    for s in summary["estimators"]:
        click.echo("")
        click.echo(f"== {s['estimator']}: {s['verdict'].upper()}   ({s['runs_ok']}/{summary['runs']} runs ok"
                   f"{', %d diverged' % s['diverged'] if s.get('diverged') else ''})")
        rows = [(f"NEES {b.replace('_', ' ')}", st) for b, st in (s.get("nees") or {}).items()]
        if s.get("nis"):
            rows.append(("NIS", s["nis"]))
        if rows:
            click.echo(f"   {'statistic':<18}{'dof':>4}{'time mean':>11}   {'95% band (N runs)':<22}{'inside':>8}"
                       f"{'above':>8}{'below':>8}")
            for label, st in rows:
                band = f"[{st['band'][0]:.2f}, {st['band'][1]:.2f}] N={st['runs']}"
                click.echo(f"   {label:<18}{st['dof']:>4.0f}{_num(st['time_mean'], 11, 2)}   {band:<22}"
                           f"{100 * st['fraction_inside']:>7.1f}%{100 * st['fraction_above']:>7.1f}%"
                           f"{100 * st['fraction_below']:>7.1f}%")
        own = s.get("nees_runs_inside_own_band")
        if own:
            click.echo(f"   single-run NEES test (replay's, band from each run's effective sample size): "
                       f"{own['inside']} of {own['runs']} runs inside")
        comps = s.get("components") or {}
        if comps:
            click.echo(f"   {'component':<22}{'RMS error':>11}{'mean σ':>11}{'RMS/σ':>8}   (grid epochs, time mean)")
            for c, v in comps.items():
                label = f"{_COMP_LABEL[c]} [{v['unit']}]"
                click.echo(f"   {label:<22}{_num(v['rms_error'], 11, 4)}{_num(v['mean_sigma'], 11, 4)}"
                           f"{_num(v['ratio'], 8, 2)}")
        fb = s.get("final_bias_error") or {}
        if fb:
            click.echo(f"   {'final bias error':<22}{'RMS':>11}{'mean σ':>11}{'RMS/σ':>8}{'mean':>11}   (last epoch, over runs)")
            for c, v in fb.items():
                label = f"{_COMP_LABEL[c]} [{v['unit']}]"
                click.echo(f"   {label:<22}{_num(v['rms_error'], 11, 4)}{_num(v['mean_sigma'], 11, 4)}"
                           f"{_num(v['ratio'], 8, 2)}{_num(v['mean_error'], 11, 4)}")
        t2 = s.get("outages")
        if t2 and t2.get("outages"):
            click.echo(f"   GNSS outages, KF-GINS Table 2 (RMS over {t2['outages']} outages of all runs of each "
                       f"outage's max |error|): horizontal {t2['horizontal_m']:.3f} m, height {t2['height_m']:.3f} m, "
                       f"3D {t2['3d_m']:.3f} m; roll {t2['roll_deg']:.4f}, pitch {t2['pitch_deg']:.4f}, "
                       f"yaw {t2['yaw_deg']:.4f} deg")
        if s.get("sigma_ratio_max") is not None:
            click.echo(f"   smoothed σ / forward σ: at most {s['sigma_ratio_max']:.6f} (every epoch, state and run)")
        click.echo(f"   verdict: {s['verdict']}: {s['verdict_reason']}")
    if summary["failed"]:
        click.echo("")
        click.echo(f"failed ({len(summary['failed'])}):")
        for f in summary["failed"]:
            click.echo(f"   run {f['run']} (seed {f['seed']}) {f['estimator']}: {f['reason']}")
