"""`insgps tune LOG -o tuned.toml`: the filter's noise tuning estimated from the log itself.

Only click at module level; the method is insgps_cli.tune.
"""

from __future__ import annotations

import click

from .cli import progress_option, reader_kwargs, reader_options

EPILOG = """Stage 1: ARW and VRW from the IMU samples (robust Hadamard variance at 1-8 sample clusters, where
the motion is smooth). Stage 2: the closed-loop EKF's innovation log-likelihood over the fixes,
maximised (Nelder-Mead, with log-normal priors: MAP) over scales of those white noises, of the bias
random walks (gyro, accelerometer) and of the GNSS position and velocity sigmas; one filter run per
evaluation. The base tuning (P0 from the turn-on biases, lever arm, gate) is --config over --preset
(default: the default preset, never the physical one: a generated log's physical preset is its
truth). Writes the whole resolved configuration, tuned keys marked, for `insgps replay LOG --config
OUT`. Deterministic. The method and its limits: insgps_cli/tune.py, formats/config.md."""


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
@click.option("--force", is_flag=True, help="Overwrite an existing output.")
@progress_option
@reader_options
def tune(log_path, output, config_path, preset, init_method, max_evals, force, progress_mode, **reader_values):
    """Estimate the process and measurement noise (ARW, VRW, bias random walks, GNSS sigmas) from
    LOG itself and write a tuning that `insgps replay --config` takes."""
    import math

    from . import __version__, config as cfgmod
    from .cli import _check_output
    from .pipeline import load_checked_log
    from .progress import Progress, resolve_mode
    from .sim.generate import physical_tuning
    from .tune import PARAMS, tune as run_tune

    _check_output(output, force)
    log = load_checked_log(log_path, reader_kwargs(**reader_values), lambda w: click.echo(f"warning: {w}", err=True))
    user = cfgmod.load_toml(config_path) if config_path else {}
    base, name = cfgmod.resolve(preset, user, config_path,
                               lambda states: physical_tuning(log.meta, log.imu, states=states))
    if log.meta.get("lever_arm") is not None and "lever_arm" not in user.get("gps", {}):
        base["gps"]["lever_arm"] = [float(x) for x in log.meta["lever_arm"]]
    mode = resolve_mode(progress_mode)
    bar = Progress("tune", mode, unit=" runs")
    best = [math.inf]

    def progress(k, n, text):
        v = float(text.split("-2 ln L ", 1)[1].split(",", 1)[0])
        if mode != "never" and (v < best[0] or k % 10 == 0 or k == 1):
            click.echo(f"tune: run {k}/{n}: {text}" + (" (best)" if v < best[0] else ""), err=True)
        best[0] = min(best[0], v)
        bar(k, n)

    res = run_tune(log, base, init_method=init_method, max_evals=max_evals, progress=progress)
    bar(max_evals, max_evals)
    doc = {k: dict(v) for k, v in base.items()}
    for k in ("gyro_psd", "accel_psd", "gyro_bias_psd", "accel_bias_psd"):
        doc["imu"].pop(k, None)
    for sec, tab in res.doc.items():
        doc[sec].update(tab)
    cfgmod.validate(doc)
    g = lambda v: "[" + ", ".join(f"{x:.4g}" for x in v) + "]" if isinstance(v, list) else f"{v:.4g}"  # noqa: E731
    lines = [f"insgps {__version__} tune {log_path}: base preset {name}" + (f" + {config_path}" if config_path else ""),
             f"stage 1 (IMU samples, Hadamard variance at 1-8 samples): arw {g(res.white[0])} deg/sqrt(h), "
             f"vrw {g(res.white[1])} m/s/sqrt(h)",
             f"stage 2 (innovation log-likelihood of ekf-closed over {res.fixes} fixes, MAP, {res.evals} filter runs, "
             f"{res.seconds:.0f} s): -2 ln L {res.neg2ll_start:.1f} -> {res.neg2ll:.1f}, mean NIS {res.nis_start:.2f} -> "
             f"{res.nis:.2f}",
             "scales found: " + ", ".join(f"{p} x{math.exp(t):.3g} (from {g(res.start[p])})" for p, t in zip(PARAMS, res.theta)),
             "tuned keys: imu." + ", imu.".join(res.doc["imu"]) + ", gps." + ", gps.".join(res.doc["gps"])
             + "; the rest is the base tuning",
             "use with: insgps replay LOG --config THIS.toml (the whole configuration: any preset under it is replaced)"]
    text = cfgmod.to_toml(doc, header="\n".join(lines))
    from .io.atomic import atomic_output

    with atomic_output(output, force=force) as tmp:
        with open(tmp, "w") as fh:
            fh.write(text)
    for ln in lines[1:4]:
        click.echo(ln)
    click.echo(f"wrote {output}")
