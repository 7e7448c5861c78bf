"""`insgps tune LOG -o tuned.toml`: the filter's noise tuning estimated from the log itself.

Only click at module level; the method is insgps_cli.tune.
"""

from __future__ import annotations

import click

from .cli import _parse_outage_schedule, progress_option, reader_kwargs, reader_options

EPILOG = """Stage 1: ARW and VRW from the IMU samples (robust Hadamard variance at 1-8 sample clusters, where
the motion is smooth). Stage 2: the closed-loop EKF's innovation log-likelihood over the fixes,
maximised (Powell's method, with log-normal priors: MAP) over scales of those white noises (their prior as
tight as stage 1's agreement across the cluster sizes), of the bias random walks (gyro,
accelerometer) and of the GNSS position and velocity sigmas; one filter run per evaluation. Then
(--scan) each scale's conditional 95 % likelihood interval: what the log can and cannot tell. The base tuning (P0 from the turn-on biases, lever arm, gate) is --config over --preset
(default: the default preset, never the physical one: a generated log's physical preset is its
truth). Writes the whole resolved configuration, tuned keys marked, for `insgps replay LOG --config
OUT`. Deterministic. The method and its limits: insgps_cli/tune.py, formats/config.md."""


def outage_spec_text(spec):
    return ":".join(f"{float(x):g}" for x in spec)


def interval_text(name, iv, prior_sigma):
    """One scale's likelihood interval for the output: factors on its tuned value, or what the
    innovations do not bound (tune.likelihood_interval); the time offset's as milliseconds each way."""
    import math

    from .tune import SCAN_STEP, SCAN_STEPS, TIME_PARAM, TIME_UNIT

    span = math.exp(SCAN_STEP * SCAN_STEPS)
    lo, hi = iv
    if name == TIME_PARAM:
        ms = lambda f: f"{1000.0 * TIME_UNIT * math.log(f):+.1f} ms"  # noqa: E731
        far = 1000.0 * TIME_UNIT * SCAN_STEP * SCAN_STEPS
        return (f"{name} " + (ms(lo) if lo is not None else f"below -{far:.0f} ms (unbounded)") + ".."
                + (ms(hi) if hi is not None else f"above +{far:.0f} ms (unbounded)"))
    if lo is None and hi is None:
        what = f"not bounded within x1/{span:.0f}..x{span:.0f} (the innovations do not see it"
        what += f"; it stays at its prior, sigma x{math.exp(prior_sigma):.3g})" if prior_sigma < 0.5 else ")"
        return f"{name} {what}"
    lo_t = f"x{lo:.2f}" if lo is not None else f"below x1/{span:.0f} (unbounded)"
    hi_t = f"x{hi:.2f}" if hi is not None else f"above x{span:.0f} (unbounded)"
    return f"{name} {lo_t}..{hi_t}"


def delay_text(res):
    """The output line on [gps] velocity_delay."""
    e = res.delay_estimate
    if e is None:
        return f"GNSS velocity delay {res.velocity_delay:g} s (as given)" if res.velocity_delay else \
            "GNSS velocity delay 0 (as given, or no velocity to measure it from)"
    f3 = lambda v: "/".join(f"{x:.3f}" for x in v)  # noqa: E731
    what = (f"GNSS velocity delay {res.velocity_delay:.3f} s measured from the fixes alone (positions' central "
            f"difference against the velocity rows: RMS N/E/D {f3(e.rms0)} m/s at 0 -> {f3(e.rms)} m/s, "
            f"n ln(RSS0/RSS) = {e.statistic:.1f})")
    if not res.velocity_delay:
        what = (f"GNSS velocity delay 0: the fixes' best {e.best:+.3f} s is not significant (n ln(RSS0/RSS) = "
                f"{e.statistic:.1f} <= 10.8)")
    return what


def nis_text(res):
    """The output line on the replay's NIS statistic of the tuned filter's run."""
    n = res.nis_replay
    if not n:
        return "NIS: no fixes inside the gate"
    lo, hi = n["band_time_mean"]
    return (f"NIS as the replay reports it (the {n['fixes']} fixes inside the gate of the tuned run"
            + (", outside the simulated outages" if res.drift is not None or res.held_outages else "")
            + f"): mean {n['mean']:.2f}, 95 % band {lo:.2f}..{hi:.2f}: {'inside' if n['inside'] else 'OUTSIDE'}")


@click.command(epilog=EPILOG)
@click.argument("log_path", metavar="LOG", type=click.Path())
@click.option("-o", "--output", type=click.Path(dir_okay=False), required=True, help="Tuned configuration TOML to write.")
@click.option("--config", "config_path", type=click.Path(), default=None, help="Base tuning TOML (formats/config.md).")
@click.option("--preset", type=click.Choice(["default", "thesis", "physical"]), default="default", show_default=True,
              help="Base preset under --config.")
@click.option("--init", "init_method", type=click.Choice(["truth", "align", "gps", "config"]), default=None,
              help="Initial state (as replay's --init).")
@click.option("--max-evals", type=click.IntRange(2, 2000), default=80, show_default=True,
              help="Filter runs of the likelihood search at most.")
@click.option("--states", "states_opt", type=click.Choice(["auto", "15", "21", "27"]), default=None,
              help="[filter] states of the tuned filter; auto: tune 15, 21 and 27 and keep the largest likelihood "
                   "[default: the --config's [filter] states if it sets them, else auto].")
@click.option("--outages", "outage_spec", callback=_parse_outage_schedule, default=None,
              metavar="START:LENGTH[:PERIOD]",
              help="Simulated GNSS outages (replay's --gnss-outage syntax): the criterion adds the likelihood of the "
                   "held-back fixes as the coasting filter predicts them (every 5 s of each outage), i.e. scores the "
                   "drift. Place them apart from any outages you judge the result on.")
@click.option("--criterion", type=click.Choice(["likelihood", "drift"]), default="likelihood", show_default=True,
              help="drift (needs --outages): after the likelihood search, the IMU noise scales searched again for the "
                   "smallest drift over the simulated outages (RMS of each outage's largest horizontal error); the "
                   "GNSS sigmas stay the likelihood's.")
@click.option("--drift-outages", "drift_specs", multiple=True, metavar="START:LENGTH[:PERIOD]",
              callback=lambda ctx, param, value: tuple(_parse_outage_schedule(ctx, param, v) for v in value),
              help="With --criterion drift: another schedule of simulated outages (repeatable) that the drift search "
                   "pools with --outages, each in a run of its own (the drift over all their outages; with --nis-band "
                   "the mean NIS of the runs): the NIS and the drift of a tuning change with where the outages fall.")
@click.option("--nis-band", is_flag=True,
              help="The search keeps the tuned run's NIS (the statistic the replay reports: the mean over the fixes "
                   "inside the gate) inside its 95 % band, as a constraint: the drift search with --criterion drift, "
                   "the likelihood search with --criterion likelihood.")
@click.option("--velocity-delay", "velocity_delay", default=None, metavar="auto|SECONDS",
              help="[gps] velocity_delay of the tuned filter: the lag of the receiver's velocity behind its fix stamps; "
                   "auto: measured from the fixes alone (positions' central difference against the velocity rows; 0 "
                   "unless significant) [default: the --config's value if it sets one, else auto].")
@click.option("--aiding", "aiding_opt", default=None, metavar="SOURCES",
              help="Aiding sources of the tuned filter (replay's --aiding: nhc, zupt, zaru, odometer, comma-separated); "
                   "their [aiding] sigmas are tuned too, by the likelihood of their updates [default: the --config's "
                   "[aiding] sources]. The aiding updates take the 15-state model only: states auto means 15.")
@click.option("--gnss-error-model", "gnss_error_model", type=click.Choice(["white", "markov"]), default=None,
              help="The receiver's position error model of the tuned filter ([gps] error_model): markov adds a "
                   "Gauss-Markov error per axis whose sigma and correlation time are tuned too [default: the "
                   "--config's, else white].")
@click.option("--time-offset", "time_offset", default=None, metavar="auto|SECONDS",
              help="[gps] time_offset of the tuned filter: the fixes are valid this long after their stamps on the IMU's "
                   "clock (a logging delay the log's stamps do not remove); auto: tuned with the noise by the same "
                   "criterion (searched alone first within +-0.3 s) [default: the --config's value if it sets one, "
                   "else 0].")
@click.option("--scan/--no-scan", default=True, show_default=True,
              help="After the search, scan each scale (4 filter runs each) for its likelihood interval.")
@click.option("--force", is_flag=True, help="Overwrite an existing output.")
@progress_option
@reader_options
def tune(log_path, output, config_path, preset, init_method, max_evals, states_opt, outage_spec, criterion,
         drift_specs, nis_band, velocity_delay, aiding_opt, gnss_error_model, time_offset, scan, force, progress_mode,
         **reader_values):
    """Estimate the process and measurement noise (ARW, VRW, bias random walks, GNSS sigmas) from
    LOG itself and write a tuning that `insgps replay --config` takes."""
    import math

    from . import __version__, config as cfgmod
    from .cli import _check_output
    from .pipeline import load_checked_log
    from .progress import Progress, resolve_mode
    from .sim.generate import physical_tuning
    from .tune import TIME_PARAM, TIME_UNIT, tune as run_tune, tune_states

    _check_output(output, force)
    log = load_checked_log(log_path, reader_kwargs(**reader_values), lambda w: click.echo(f"warning: {w}", err=True))
    user = cfgmod.load_toml(config_path) if config_path else {}
    base, name = cfgmod.resolve(preset, user, config_path,
                               lambda states: physical_tuning(log.meta, log.imu, states=states))
    if log.meta.get("lever_arm") is not None and "lever_arm" not in user.get("gps", {}):
        base["gps"]["lever_arm"] = [float(x) for x in log.meta["lever_arm"]]
    mode = resolve_mode(progress_mode)
    bar = Progress("tune", mode, unit=" runs")
    best, group, last = [math.inf], [None], [1]

    def progress(k, n, text):
        v = float(text.split("-2 ln L ", 1)[1].split(",", 1)[0])
        head = text.split(":", 1)[0] if text.startswith("states ") else ""
        if head != group[0]:        # the next state count: its own best
            group[0], best[0] = head, math.inf
            first = True
        else:
            first = k == 1
        if mode != "never" and (v < best[0] or k % 10 == 0 or first):
            click.echo(f"tune: run {k}/{n}: {text}" + (" (best)" if v < best[0] else ""), err=True)
        best[0] = min(best[0], v)
        last[0] = k
        bar(k, n)

    if gnss_error_model is not None:
        base["gps"]["error_model"] = gnss_error_model
    if aiding_opt is not None:
        from .aiding.base import parse_list

        base["aiding"]["sources"] = ",".join(parse_list(aiding_opt))
    if states_opt is None:
        states_opt = str(user["filter"]["states"]) if "states" in user.get("filter", {}) else "auto"
    from .tune import aiding_sources

    if aiding_sources(base):
        if states_opt not in ("auto", "15"):
            from .errors import UsageError

            raise UsageError(f"--states {states_opt}: the aiding updates take the 15-state model only (tune --states 15 "
                             "with --aiding)")
        states_opt = "15"
    windows = None
    if criterion == "drift" and outage_spec is None:
        from .errors import UsageError

        raise UsageError("--criterion drift needs --outages START:LENGTH[:PERIOD] (the simulated outages it scores)")
    if outage_spec is not None:
        from .outages import outage_windows

        a, ln_, per = (list(outage_spec) + [None])[:3]
        windows = outage_windows(float(a), float(ln_), None if per is None else float(per), float(log.imu.t[-1]))
    if drift_specs and criterion != "drift":
        from .errors import UsageError

        raise UsageError("--drift-outages are pooled by the drift search: they need --criterion drift (and --outages)")
    more = []
    for spec in drift_specs:
        from .outages import outage_windows

        a, ln_, per = (list(spec) + [None])[:3]
        more.append(outage_windows(float(a), float(ln_), None if per is None else float(per), float(log.imu.t[-1])))
    if velocity_delay is None:
        velocity_delay = user["gps"]["velocity_delay"] if "velocity_delay" in user.get("gps", {}) else "auto"
    elif velocity_delay != "auto":
        from .errors import UsageError

        try:
            velocity_delay = float(velocity_delay)
        except ValueError:
            raise UsageError(f"--velocity-delay must be auto or a number of seconds, not {velocity_delay!r}") from None
        if not (math.isfinite(velocity_delay) and abs(velocity_delay) <= 1.0):
            raise UsageError(f"--velocity-delay must be within [-1, 1] s, not {velocity_delay}")
    if time_offset is not None and time_offset != "auto":
        from .errors import UsageError

        try:
            time_offset = float(time_offset)
        except ValueError:
            raise UsageError(f"--time-offset must be auto or a number of seconds, not {time_offset!r}") from None
        if not (math.isfinite(time_offset) and abs(time_offset) <= 1.0):
            raise UsageError(f"--time-offset must be within [-1, 1] s, not {time_offset}")
    kw = dict(init_method=init_method, max_evals=max_evals, progress=progress, scan=scan, outages=windows,
              criterion=criterion, velocity_delay=velocity_delay, nis_band=nis_band, drift_outages=more,
              time_offset=time_offset)
    if states_opt == "auto":
        res = tune_states(log, base, **kw)
    else:
        base.setdefault("filter", {})["states"] = int(states_opt)
        res = run_tune(log, base, **kw)
    bar(last[0], last[0])
    doc = {k: dict(v) for k, v in base.items()}
    for k in ("gyro_psd", "accel_psd", "gyro_bias_psd", "accel_bias_psd"):
        doc["imu"].pop(k, None)
    for sec, tab in res.doc.items():
        doc[sec].update(tab)
    cfgmod.validate(doc)
    g = lambda v: "[" + ", ".join(f"{x:.4g}" for x in v) + "]" if isinstance(v, list) else f"{v:.4g}"  # noqa: E731
    import shlex
    import sys

    argv = sys.argv[sys.argv.index("tune"):] if "tune" in sys.argv else None
    lines = [f"insgps {__version__} tune {log_path}: base preset {name}" + (f" + {config_path}" if config_path else ""),
             ] + ([f"command: insgps {shlex.join(argv)}"] if argv else []) + [
             f"stage 1 (IMU samples, Hadamard variance at 1-8 samples): arw {g(res.white[0])} deg/sqrt(h), "
             f"vrw {g(res.white[1])} m/s/sqrt(h); their prior sigma (the spread over the cluster sizes) "
             f"x{math.exp(res.prior_sigma[0]):.3g}, x{math.exp(res.prior_sigma[1]):.3g}",
             f"stage 2 (innovation log-likelihood of ekf-closed over {res.fixes} fixes"
             + (f" + held-back fixes of {len(windows)} simulated outages ({outage_spec_text(outage_spec)})" if windows else "")
             + f", MAP, {res.evals} filter runs, "
             f"{res.seconds:.0f} s): -2 ln L {res.neg2ll_start:.1f} -> {res.neg2ll:.1f}, mean NIS {res.nis_start:.2f} -> "
             f"{res.nis:.2f}",
             delay_text(res),
             nis_text(res),
             ] + ([] if not res.nis_constrained else [
             f"NIS constraint (--nis-band): the likelihood searched again from its free optimum (-2 ln L "
             f"{res.nis_constrained['neg2ll_free']:.1f}, NIS {res.nis_constrained['nis_free']:.2f}) with the NIS kept in "
             f"its band ({res.nis_constrained['runs']} filter runs): -2 ln L {res.neg2ll:.1f}"]) + [

             (f"[filter] states {res.states}: " + ("chosen by the likelihood, -2 ln L at each optimum: " + ", ".join(
                 f"{k} states {v[0]:.1f}" for k, v in res.candidates.items()) if res.candidates else "as given")
              + ("; states > 15 refuse ekf-rts (tune --states 15 for it)" if res.states > 15 else "")),
             ] + ([] if not res.drift else [
             f"drift criterion: the IMU scales searched again ({res.drift['runs']} filter runs) for the smallest drift over "
             f"{res.drift['windows']} simulated outages: RMS of the per-outage max horizontal drift "
             f"{res.drift['rms_ml']:.2f} m at the likelihood's optimum -> {res.drift['rms']:.2f} m"
             + (f" ({res.drift['schedules']} schedules of outages: {', '.join([outage_spec_text(outage_spec)] + [outage_spec_text(x) for x in drift_specs])})"
                if res.drift.get("schedules", 1) > 1 else "")
             + (f" with the NIS kept in its band (NIS {res.drift['nis_ml']:.2f} at the likelihood's optimum -> "
                f"{res.drift['nis_mean']:.2f}" + (", per schedule " + ", ".join(f"{x:.2f}" for x in res.drift["nis_runs"])
                                                  if len(res.drift.get("nis_runs") or []) > 1 else "") + ")"
                if res.drift.get("nis_band") and res.drift.get("nis_ml") is not None else "") + "; -2 ln L now "
             f"{res.neg2ll:.1f} (the intervals below are the likelihood's, around its optimum)"]) + [
             "scales found: " + ", ".join(f"{p} x{math.exp(t):.3g} (from {g(res.start[p])})" for p, t in zip(res.params, res.theta)
                                          if p != TIME_PARAM),
             ] + ([] if res.time_offset_start is None else [
             f"GNSS time offset {1000.0 * res.time_offset:+.1f} ms (the fixes valid that long after their stamps on the "
             f"IMU's clock; from {1000.0 * res.time_offset_start:+.1f} ms), tuned with the scales"]) + [
             ] + ([] if res.intervals is None else [
             "identifiability (conditional 95 % likelihood interval of each scale on its value at the "
             + ("NIS-constrained optimum (an interval that leaves out x1 is the likelihood's pull against the "
                "constraint)" if res.nis_constrained else "likelihood's optimum")
             + f", the others held; {res.scan_runs} filter runs):"] + [
             "  " + interval_text(p, iv, ps) for p, iv, ps in zip(res.params, res.intervals, res.prior_sigma)]) + [
             ] + ([] if not res.unconverged else [
             f"NOT CONVERGED: the scan found {res.unconverged[0][0]} "
             + (f"{1000.0 * TIME_UNIT * math.log(res.unconverged[0][1]):+.1f} ms" if res.unconverged[0][0] == TIME_PARAM
                else f"x{res.unconverged[0][1]:.3g}") + " better by "
             f"{res.unconverged[0][2]:.1f} in -2 ln(posterior); run again with a larger --max-evals"]) + [
             "tuned keys: imu." + ", imu.".join(res.doc["imu"]) + ", gps." + ", gps.".join(res.doc["gps"])
             + "".join(", aiding." + k for k in res.doc.get("aiding", {}))
             + (", filter.states" if "filter" in res.doc else "")
             + "; the rest is the base tuning",
             "use with: insgps replay LOG --config THIS.toml (the whole configuration: any preset under it is replaced)"]
    text = cfgmod.to_toml(doc, header="\n".join(lines))
    from .io.atomic import atomic_output

    with atomic_output(output, force=force) as tmp:
        with open(tmp, "w") as fh:
            fh.write(text)
    for ln in lines[1:-2]:
        click.echo(ln)
    click.echo(f"wrote {output}")
