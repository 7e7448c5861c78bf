"""The replay pipeline: read the log, resolve the tuning, run each estimator, its statistics and
its writers (export, recording). The CLI (``insgps replay``) parses the command line into a
:class:`ReplayJob`, calls :func:`run_replay` and reports through a :class:`Report`; nothing here
prints or knows about click.

Stages, in order: ``load_checked_log`` (reader + load-time checks) -> configuration and initial
state -> for each estimator: run, error series and summary (statistics), export, cut to the display
rate -> recording.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field
from typing import Callable, Protocol

from . import __version__, heap


@dataclass
class ReplayJob:
    """What ``insgps replay`` asks for, parsed and checked (outputs may be written)."""

    log_path: str
    names: list
    rrd: str | None = None                 # recording to write, None = no recording
    config_path: str | None = None
    preset: str | None = None
    print_config: bool = False
    init_method: str | None = None
    init_error: str | None = None          # --init truth: "sample" (from P0, the log's seed), "none"; None = auto
    gnss_outage: tuple | None = None       # (START, LENGTH[, PERIOD]) [s]
    outage_passes: int = 1                 # passes of the schedule, starts shifted by PERIOD / passes
    mechanization: str | None = None
    aiding: str | None = None              # --aiding: "nhc,zupt" ("" = none), None = the tuning's [aiding] sources
    max_plot_rate: float = 50.0            # 0 = full rate
    export_dir: str | None = None
    export_format: str = "parquet"
    force: bool = False
    read: dict = field(default_factory=dict)   # read_log keyword options
    command_line: str = ""                 # recorded in the recording's properties
    accept: tuple = ()                     # check ids whose errors go on as warnings (--accept)


class Report(Protocol):
    """Where the pipeline says what it does (the CLI: stdout/stderr)."""

    def line(self, text: str) -> None: ...                 # one line of the run's report
    def warning(self, text: str) -> None: ...              # a warning about the input
    def config(self, toml_text: str) -> None: ...          # --print-config
    def summaries(self, summaries: list) -> None: ...      # the per-estimator summaries
    def pooled(self, passes: dict) -> None: ...            # --outage-passes: the pooled outage statistic
    def progress(self, name: str) -> Callable | None: ...  # progress(k, n) callback of one estimator


def pass_names(names, passes: int) -> list:
    """The estimators' names per outage pass: NAME.passK (K = 1..passes) when there are several
    passes (the entity path in the recording, the file name of the export), else NAME."""
    if passes <= 1:
        return list(names)
    return [f"{n}.pass{k + 1}" for k in range(passes) for n in names]


def pass_starts(gnss_outage, passes: int) -> list:
    """Start of the outage schedule of each pass [s]: START + k PERIOD / passes (the KF-GINS paper's
    60 s outages every 180 s, repeated with the starts shifted by 60 and 120 s: 3 passes)."""
    if passes <= 1:
        return [float(gnss_outage[0])]
    return [float(gnss_outage[0]) + k * float(gnss_outage[2]) / passes for k in range(passes)]


def load_checked_log(log_path, read_kwargs: dict, warn: Callable[[str], None], accept=()):
    """read_log + the validation stage (insgps_cli.validate): each warning handed to ``warn``
    (text prefixed by the file), an error (a result that would be meaningless) raised as LogError
    unless ``accept`` names its check."""
    from .io import read_log
    from .validate import check_log

    log = read_log(log_path, **read_kwargs)
    log, findings = check_log(log, log_path, accept)
    for w in findings:
        warn(f"{log_path}: {w}")
    return log


def run_replay(job: ReplayJob, report: Report) -> dict | None:
    """Run ``job``; returns the summary (what --summary-json writes), None after --print-config."""
    from . import config as cfgmod
    from . import estimators as est
    from .errors import UsageError

    log_path, names, rrd = job.log_path, job.names, job.rrd
    config_path, preset, print_config, init_method = job.config_path, job.preset, job.print_config, job.init_method
    gnss_outage, mechanization, max_plot_rate = job.gnss_outage, job.mechanization, job.max_plot_rate
    export_dir, export_format, force = job.export_dir, job.export_format, job.force
    preload = _InBackground(_preload_modules, names)
    t_read = time.monotonic()
    log = load_checked_log(log_path, job.read, report.warning, job.accept)
    preload.result()
    heap.trim()
    # the provenance hash overlaps the estimators (one core is free beside their kernels; beside
    # the read, which keeps both busy, it cost 0.4-0.9 s on 1 h, measured)
    input_hash = _InBackground(_file_sha256, log_path) if rrd else None
    timing = {"read_s": time.monotonic() - t_read, "estimators_s": 0.0, "statistics_s": 0.0, "export_s": 0.0,
              "display_s": 0.0, "recording_s": 0.0}
    from .sim.generate import physical_tuning

    user = cfgmod.load_toml(config_path) if config_path else {}
    log_tuning = log.meta.get("tuning") or {}
    if log_tuning:
        # the tuning the log states (a KF-GINS YAML's initial state and IMU noise): under the user's file
        user = {sec: {**log_tuning.get(sec, {}), **user.get(sec, {})} for sec in {*log_tuning, *user}}
    if mechanization:
        user = {**user, "filter": {**user.get("filter", {}), "mechanization": mechanization.upper()}}
    physical = physical_tuning(log.meta, log.imu)
    doc, preset_name = cfgmod.resolve(preset, user, config_path, physical)
    if job.aiding is not None:
        doc["aiding"]["sources"] = job.aiding
    lever_note = ""
    if log.meta.get("lever_arm") is not None and "lever_arm" not in user.get("gps", {}):
        # the log states where its antenna is (a mapping, a KF-GINS config, our generator): use it
        # unless the user's configuration says otherwise
        la = [float(x) for x in log.meta["lever_arm"]]
        if la != [float(x) for x in doc["gps"]["lever_arm"]]:
            doc["gps"]["lever_arm"] = la
            lever_note = f"; lever arm {la} m (F, R, D) from the log"
    if log_tuning:
        lever_note += f"; initial state and IMU noise from {log.meta.get('tuning_source', 'the log')}"
    toml_text = cfgmod.to_toml(doc, header=f"insgps {__version__} resolved configuration: preset {preset_name}"
                               + (f" + {config_path}" if config_path else ""))
    if print_config:
        report.config(toml_text)
        return None
    cfg = cfgmod.to_si(doc)

    from .estimators.init import initial_state

    passes = max(int(job.outage_passes), 1) if gnss_outage is not None else 1
    if passes > 1 and (gnss_outage is None or len(gnss_outage) != 3):
        raise UsageError("--outage-passes needs --gnss-outage START:LENGTH:PERIOD (the passes shift the starts by "
                         "PERIOD / passes)")
    full_log = log
    results, errs, summaries = [], {}, []
    pooled = {n: [] for n in names}
    state = {"preload": None}      # the Rerun preload thread, started beside the last estimator
    init = None
    for k in range(passes):
        held_back = None
        windows = []
        log = full_log
        if gnss_outage is not None:
            from .outages import outage_windows, remove_gps

            start = pass_starts(gnss_outage, passes)[k]
            windows = outage_windows(start, gnss_outage[1], gnss_outage[2] if len(gnss_outage) == 3 else None,
                                     float(log.imu.t[-1]))
            log, held_back = remove_gps(log, windows)
        if log.gps is None or not len(log.gps.t):
            if any(n != "ins" for n in names):
                raise UsageError(f"{log_path}: the log has no GPS fixes{' left after --gnss-outage' if held_back else ''}"
                                 "; only -e ins can run")
        first = init is None
        init = initial_state(log, cfg, init_method)
        init, init_error = _initial_error(init, full_log, job.init_error)
        if first:
            shown = full_log if passes > 1 else log
            report.line(f"log: {log_path}  ({len(log.imu.t)} IMU samples over {log.imu.t[-1] - log.imu.t[0]:.1f} s, "
                        f"{0 if shown.gps is None else len(shown.gps.t)} GPS fixes"
                        f"{', truth' if log.truth is not None else ''})")
            report.line(f"tuning: preset {preset_name}{' + ' + config_path if config_path else ''}{lever_note}; "
                        f"init: {init.method} ({init.note})")
        if passes > 1:
            report.line(f"pass {k + 1} of {passes}: {len(windows)} outages of {gnss_outage[1]:g} s every "
                        f"{gnss_outage[2]:g} s from {windows[0][0] if windows else start:g} s, "
                        f"{log.meta.get('gnss_outage', {}).get('removed_fixes', 0)} fixes removed")
        _run_pass(k, passes, names, log, held_back, windows, cfg, init, job, report, timing, results, errs,
                  summaries, pooled, state)
    rec_preload = state["preload"]
    log = full_log if passes > 1 else log
    summary = {"insgps": __version__, "log": log_path, "preset": preset_name, "init": init.method,
               "init_note": init.note, "init_error": init_error, "estimators": summaries}
    if passes > 1:
        from .metrics import kfgins_table2

        summary["outage_passes"] = {"passes": passes, "starts_s": pass_starts(gnss_outage, passes),
                                    "length_s": float(gnss_outage[1]), "period_s": float(gnss_outage[2]),
                                    "pooled": {n: kfgins_table2(rows) for n, rows in pooled.items() if rows}}
    report.summaries(summaries)
    if passes > 1:
        report.pooled(summary["outage_passes"])
    if rrd:
        if rec_preload is not None:
            rec_preload.result()
        from .recording import decimate_log, write_recording

        seed = log.meta.get("seed")
        t1 = time.monotonic()
        log = decimate_log(log, None if max_plot_rate == 0 else max_plot_rate)   # frees the full-rate arrays
        timing["display_s"] += time.monotonic() - t1
        heap.trim()
        props = {"tool_version": __version__, "command_line": job.command_line, "config_toml": toml_text,
                 "input_file": os.path.abspath(log_path), "input_sha256": input_hash.result(),
                 "preset": preset_name, "init": init.method}
        if seed is not None:
            props["seed"] = int(seed)
        t1 = time.monotonic()
        write_recording(rrd, log, results, errors=errs, props=props,
                        max_rate_hz=None if max_plot_rate == 0 else max_plot_rate)
        timing["recording_s"] = time.monotonic() - t1
        report.line(f"wrote {rrd}  (open it with: rerun {rrd})")
    summary["timing"] = {k: round(v, 3) for k, v in timing.items()}
    return summary


def _initial_error(init, log, choice):
    """(init, "sample" | "none" | None): a truth initialisation with an initial error drawn from P0
    (the Monte-Carlo convention: the estimate's initial error is a random variable of covariance
    P0; starting exactly at the truth while P0 claims otherwise makes the filter look conservative),
    with the log's seed, by default on simulated logs (they carry their seed); ``choice`` "none":
    exactly at the truth. Other initialisations: unchanged, None."""
    if init.method != "truth":
        if choice == "sample":
            from .errors import UsageError

            raise UsageError(f"--init-error sample applies to --init truth, not --init {init.method}")
        return init, None
    seed = log.meta.get("seed")
    if choice is None:
        choice = "sample" if seed is not None else "none"
    if choice == "none":
        init.note += "; exactly at the truth (--init-error none)"
        return init, "none"
    from .estimators.init import perturb_initial_state

    st = perturb_initial_state(init, 0 if seed is None else int(seed))
    st.note = st.note.replace("initial error drawn from P0:", f"initial error drawn from P0 with seed "
                              f"{0 if seed is None else int(seed)}{' (the log has none)' if seed is None else ''}:")
    return st, "sample"


def _run_pass(k, passes, names, log, held_back, windows, cfg, init, job, report, timing, results, errs, summaries,
              pooled, rrd_state):
    """The estimators of one outage pass (all of them when there is no --outage-passes): run,
    statistics, export, cut to the display rate."""
    from . import estimators as est
    from . import metrics
    from .estimators.ekf import jit_compiled_here

    rrd, export_dir, export_format, force = job.rrd, job.export_dir, job.export_format, job.force
    max_plot_rate = job.max_plot_rate
    last = k == passes - 1
    for n in names:
        name = n if passes == 1 else f"{n}.pass{k + 1}"
        if rrd and last and n == names[-1] and not jit_compiled_here():
            # import Rerun beside the last estimator (its kernel releases the GIL); 1 h, 4 interleaved
            # triples: 12.4-13.1 s against 13.1-14.2 s without, peak +50-70 MB (the observer's
            # inputs are resident then). Not after a compile in this run, where LLVM already holds
            # ~150 MB: then only beside the last statistics (no memory cost, 0.1-0.3 s gained).
            rrd_state["preload"] = _InBackground(_preload_recording)
        t1 = time.monotonic()
        res = est.get(n)(log, cfg, init, name, progress=report.progress(name))
        if rrd and last and n == names[-1] and rrd_state["preload"] is None:
            rrd_state["preload"] = _InBackground(_preload_recording)
        res.meta["wall_time_s"] = time.monotonic() - t1
        timing["estimators_s"] += res.meta["wall_time_s"]
        fwd_meta = res.forward.meta if getattr(res, "forward", None) is not None else {}
        _report_reanchors(name, res.meta.get("reanchors") or fwd_meta.get("reanchors") or [], report.warning)
        # a two-pass estimator's forward pass (ekf-rts): recorded beside it (cut to the display rate
        # first, so that one full-rate error series is held at a time), else dropped
        fwd, res.forward, fwd_shown = res.forward, None, None
        if fwd is not None and rrd:
            from .recording import decimate_errors, decimate_result

            t1 = time.monotonic()
            if log.truth is not None:
                errs[fwd.name] = decimate_errors(metrics.error_series(fwd, log.truth),
                                                 None if max_plot_rate == 0 else max_plot_rate)
            fwd.sigma = fwd.cov_att = fwd.p_update = fwd.p_update_t = None
            fwd_shown = decimate_result(fwd, None if max_plot_rate == 0 else max_plot_rate)
            timing["display_s"] += time.monotonic() - t1
        del fwd
        t1 = time.monotonic()
        es = metrics.error_series(res, log.truth) if log.truth is not None else None
        if not export_dir:
            # the attitude block of P is only read by the error series (its Euler sigma) and the
            # export: freed here (1 h: the EKF statistics' peak 790 -> 741 MB)
            res.cov_att = None
        s = metrics.summarize(res, es)
        if (res.meta.get("aiding") or {}).get("summary"):
            s["aiding"] = res.meta["aiding"]["summary"]
        s["wall_time_s"] = round(res.meta["wall_time_s"], 3)
        if res.meta.get("imu_gaps"):
            s["imu_gaps"] = res.meta["imu_gaps"]       # where the run was split and restarted (estimators/gaps.py)
        if windows:
            if log.truth is not None:
                ref = (log.truth.t, log.truth.lat, log.truth.lon, log.truth.h)
            elif held_back is not None and len(held_back.t):
                ref = (held_back.t, held_back.lat, held_back.lon, held_back.h)
            else:
                ref = None
            if ref is not None:
                s["outages"] = metrics.outage_drift(res, windows, *ref, es=es, lever_arm=cfg.lever_arm)
                s["outages"]["reference"] = "truth" if log.truth is not None else "held-back GPS fixes"
                pooled[n] += s["outages"]["windows"]
        if passes > 1:
            s["pass"] = k + 1
        summaries.append(s)
        timing["statistics_s"] += time.monotonic() - t1
        if export_dir:
            from .export import export_result

            t1 = time.monotonic()
            for p in export_result(res, log, export_dir, export_format, force=force):
                report.line(f"wrote {p}")
            timing["export_s"] += time.monotonic() - t1
        # statistics done (full rate): keep only what the recording shows, so that memory holds
        # one estimator's full-rate error series at a time
        if rrd:
            from .recording import decimate_errors, decimate_result

            t1 = time.monotonic()
            if es is not None:
                errs[name] = decimate_errors(es, None if max_plot_rate == 0 else max_plot_rate)
            res.sigma = res.cov_att = res.p_update = res.p_update_t = None   # not plotted
            if fwd_shown is not None:
                res.innovations = None   # the forward pass's, shown with it
            results.append(decimate_result(res, None if max_plot_rate == 0 else max_plot_rate))
            if fwd_shown is not None:
                results.append(fwd_shown)
            timing["display_s"] += time.monotonic() - t1
        del es, res
        heap.trim()


#: re-anchorings after INS drift reported one by one up to this many (then counted); GNSS jumps always
MAX_DRIFT_WARNINGS = 5


def _report_reanchors(name, events, warn):
    """A warning per re-anchoring of the filter on the GNSS (ekf.reanchor_events)."""
    from .estimators.ekf import reanchor_message

    drift = [e for e in events if e["kind"] == "drift"]
    for e in events:
        if e["kind"] == "jump" or drift.index(e) < MAX_DRIFT_WARNINGS:
            warn(reanchor_message(name, e))
    if len(drift) > MAX_DRIFT_WARNINGS:
        warn(f"{name}: re-anchored on the GNSS after INS drift {len(drift) - MAX_DRIFT_WARNINGS} more times, at t="
             + ", ".join(f"{e['t']:.1f}" for e in drift[MAX_DRIFT_WARNINGS:]) + " s")


def _preload_modules(names):
    """Import what the estimators will need while the log is read (the reader spends much of its
    time outside the GIL: decompression, the compiled JSON scan, numpy)."""
    import importlib

    mods = ["insgps_cli.estimators.init", "insgps_cli.metrics", "insgps_cli._metrics_kernel"]
    if any(n.startswith("ekf") or n == "ins" for n in names):
        mods += ["insgps_cli.estimators.ekf", "insgps_cli.estimators._ekf_kernel"]
    if "ekf-rts" in names:
        mods += ["insgps_cli.estimators.rts", "insgps_cli.estimators._rts_kernel"]
    if "ogg" in names:
        mods += ["insgps_cli.estimators.ogg", "insgps_cli.estimators._ogg_kernel"]
    # not rerun: imported here it stays resident through the estimators, where the peak memory is
    # (+30-45 MB measured on 1 h); it is imported after the results are cut to the display rate
    for m in mods:
        try:
            importlib.import_module(m)
        except Exception:  # noqa: BLE001 - the real import later reports it where it matters
            return


def _preload_recording():
    """recording.preload in the background, beside the last estimator (whose kernels release the
    GIL); any failure is left to the recording's own import, which reports it."""
    si = sys.getswitchinterval()
    # hand the GIL back within 0.2 ms instead of 5: with the default the estimator's own Python
    # steps waited on the import (its phase 0.3-1.9 s slower in 4 interleaved pairs; with 0.2 ms,
    # -0.5..+1.0 s)
    sys.setswitchinterval(0.0002)
    try:
        from .recording import preload

        preload()
    except Exception:  # noqa: BLE001
        pass
    finally:
        sys.setswitchinterval(si)


def _file_sha256(path):
    from .io import file_sha256

    return file_sha256(path)


class _InBackground:
    """fn(*args) in a daemon thread (an error exit does not wait for it); result() joins and returns
    its value or raises its exception."""

    def __init__(self, fn, *args):
        import threading

        self._out = None
        self._err = None

        def run():
            try:
                self._out = fn(*args)
            except BaseException as e:  # noqa: BLE001 - handed to result()
                self._err = e

        self._thread = threading.Thread(target=run, daemon=True, name="insgps-background")
        self._thread.start()

    def result(self):
        self._thread.join()
        if self._err is not None:
            raise self._err
        return self._out
