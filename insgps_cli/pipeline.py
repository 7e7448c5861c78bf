"""The replay pipeline: read the log, resolve the tuning, run each estimator, its statistics and
its writers (export, recording). The CLI (``insgps replay``) parses the command line into a
:class:`ReplayJob`, calls :func:`run_replay` and reports through a :class:`Report`; nothing here
prints or knows about click.

Stages, in order: ``source.open_source`` (the log as a LogSource: an MCAP file streamed, checked
block by block, or any log read whole + load-time checks) -> configuration and initial state -> for
each estimator, chunk by chunk: run, error series and summary (statistics), export, cut to the
display rate -> recording.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from . import __version__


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
    report_dir: str | None = None          # --report: DIR/index.html and its figures (insgps_cli.report_html)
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
    """Run ``job``; returns the summary (what --summary-json writes), None after --print-config. On any
    error the recording being written (opened before the first chunk) is removed: no partial file."""
    state: dict = {}
    try:
        return _run_replay(job, report, state)
    except BaseException:
        w = state.pop("writer", None)
        if w is not None:
            w.abort()
        raise
    finally:
        src = state.pop("source", None)
        if src is not None:
            src.close()              # a streamed log's temporary file


def _run_replay(job: ReplayJob, report: Report, state: dict) -> dict | None:
    from . import config as cfgmod
    from . import estimators as est
    from .errors import UsageError

    log_path, names, rrd = job.log_path, job.names, job.rrd
    config_path, preset, print_config, init_method = job.config_path, job.preset, job.print_config, job.init_method
    gnss_outage, mechanization, max_plot_rate = job.gnss_outage, job.mechanization, job.max_plot_rate
    export_dir, export_format, force = job.export_dir, job.export_format, job.force
    warming = _InBackground(_warm_kernels, names)
    t_read = time.monotonic()
    from .source import open_source

    log = state["source"] = open_source(log_path, job.read, report.warning, job.accept)
    warming.result()
    # the provenance hash overlaps the estimators (one core is free beside their kernels; beside
    # the read, which keeps both busy, it cost 0.4-0.9 s on 1 h, measured)
    input_hash = _InBackground(_file_sha256, log_path) if (rrd or job.report_dir) else None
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
    rms = []

    def physical(states, bias_model="single"):       # the RMS specific force and rate of the log (source.imu_rms)
        rms[:] = rms or log.imu_rms()
        return physical_tuning(log.meta, None, f_rms=rms[0], w_rms=rms[1], states=states, bias_model=bias_model)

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
    if cfg.gps_time_offset and log.gps is not None:
        # the fixes moved onto the IMU's clock ([gps] time_offset) before anything else: the simulated outages
        # are then windows on that clock, and the velocity is retimed relative to the moved stamps
        from .gnss_model import shift_fixes

        log = log.with_(gps=shift_fixes(log.gps, cfg.gps_time_offset))
    full_log = log
    results, errs, summaries = [], {}, []
    pooled = {n: [] for n in names}
    state["writer"] = _open_recording(job, full_log, names, passes) if rrd else None
    report_passes = []             # recording, --report: each pass's estimators, outage windows, held-back fixes
    init = None
    for k in range(passes):
        held_back = None
        windows = []
        log = full_log
        if gnss_outage is not None:
            from .outages import outage_windows, remove_gps

            start = pass_starts(gnss_outage, passes)[k]
            windows = outage_windows(start, gnss_outage[1], gnss_outage[2] if len(gnss_outage) == 3 else None,
                                     float(log.imu_t[-1]))
            log, held_back = remove_gps(log, windows)
        if cfg.velocity_delay and log.gps is not None:
            # the receiver's velocity moved to its fixes' stamps ([gps] velocity_delay), after the outages
            # are cut out (a fix before an outage does not take its velocity from a held-back one)
            from .gnss_model import retime_velocity

            log = log.with_(gps=retime_velocity(log.gps, cfg.velocity_delay))
        if log.gps is None or not len(log.gps.t):
            if any(n != "ins" for n in names):
                raise UsageError(f"{log_path}: the log has no GPS fixes{' left after --gnss-outage' if held_back else ''}"
                                 "; only -e ins can run")
        first = init is None
        init = _initial_state(log, cfg, init_method)
        init, init_error = _initial_error(init, full_log, job.init_error)
        if first:
            shown = full_log if passes > 1 else log
            report.line(f"log: {log_path}  ({len(log.imu_t)} IMU samples over {log.imu_t[-1] - log.imu_t[0]:.1f} s, "
                        f"{0 if shown.gps is None else len(shown.gps.t)} GPS fixes"
                        f"{', truth' if log.has_truth else ''})")
            report.line(f"tuning: preset {preset_name}{' + ' + config_path if config_path else ''}{lever_note}; "
                        f"init: {init.method} ({init.note})")
        if passes > 1:
            report.line(f"pass {k + 1} of {passes}: {len(windows)} outages of {gnss_outage[1]:g} s every "
                        f"{gnss_outage[2]:g} s from {windows[0][0] if windows else start:g} s, "
                        f"{log.meta.get('gnss_outage', {}).get('removed_fixes', 0)} fixes removed")
        _run_pass(k, passes, names, log, held_back, windows, cfg, init, job, report, timing, results, errs,
                  summaries, pooled, state)
        if (rrd or job.report_dir) and gnss_outage is not None:
            report_passes.append({"names": [n if passes == 1 else f"{n}.pass{k + 1}" for n in names],
                                  "windows": [(float(a), float(b)) for a, b in windows], "held_back": held_back})
    log = full_log if passes > 1 else log
    summary = {"insgps": __version__, "log": log_path, "preset": preset_name, "init": init.method,
               "init_note": init.note, "init_error": init_error, "estimators": summaries}
    from .health import check_results

    summary["diverged"] = check_results(summaries, job.accept, lambda m: report.warning(f"{log_path}: {m}"))
    if passes > 1:
        from .metrics import kfgins_table2

        summary["outage_passes"] = {"passes": passes, "starts_s": pass_starts(gnss_outage, passes),
                                    "length_s": float(gnss_outage[1]), "period_s": float(gnss_outage[2]),
                                    "pooled": {n: kfgins_table2(rows) for n, rows in pooled.items() if rows}}
    report.summaries(summaries)
    if passes > 1:
        report.pooled(summary["outage_passes"])
    if rrd or job.report_dir:
        seed = log.meta.get("seed")
        props = {"tool_version": __version__, "command_line": job.command_line, "config_toml": toml_text,
                 "input_file": os.path.abspath(log_path), "input_sha256": input_hash.result(),
                 "preset": preset_name, "init": init.method}
        if seed is not None:
            props["seed"] = int(seed)
    if job.report_dir:
        from .log import Log
        from .report_html import write_replay_report

        t1 = time.monotonic()
        rt = state.get("report_truth")       # the truth at the report's stride, gathered chunk by chunk
        shown = Log(imu=None, gps=log.gps, truth=None if rt is None else rt.truth(), t0_ns=log.t0_ns,
                    time_base=log.time_base, meta=log.meta, path=log.name, odometer=log.odometer)
        p = write_replay_report(job.report_dir, shown, results, errors=errs, summaries=summaries, props=props,
                                passes=report_passes, gate_probability=float(getattr(cfg, "gate_probability", 0)))
        timing["report_s"] = time.monotonic() - t1
        report.line(f"wrote {p}")
    if rrd:
        t1 = time.monotonic()
        stats = state.pop("writer").close(log.gps, props=props)
        timing["recording_s"] += time.monotonic() - t1
        report.line(f"wrote {rrd}  ({recording_size_note(stats.get('bytes', 0), max_plot_rate)}; "
                    f"open it with: rerun {rrd})")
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


def recording_size_note(nbytes: int, max_plot_rate: float) -> str:
    """'123.4 MB, plots at <= 50 Hz: --max-plot-rate 10 makes it smaller': the option that shrinks it
    (300 s tactical circle, ekf-closed + ins: 26.7 MB at 50 Hz, 7.1 MB at 10 Hz)."""
    mb = nbytes / 1e6
    if max_plot_rate == 0:
        return f"{mb:.1f} MB, plots at the full rate: --max-plot-rate 50 makes it smaller"
    smaller = 10 if max_plot_rate > 10 else max(max_plot_rate / 5, 0.1)
    return f"{mb:.1f} MB, plots at <= {max_plot_rate:g} Hz: --max-plot-rate {smaller:g} makes it smaller"


def _initial_state(src, cfg, method):
    """estimators.init.initial_state of the log: of the first seconds of a streamed log
    (source.head) when the state found there lies well inside them (every method looks only at the
    samples up to its initial epoch, and the GPS, which the head holds whole), else of the whole log."""
    from .errors import InsgpsError
    from .estimators.init import initial_state
    from .source import HEAD_S

    if not src.streamed:
        return initial_state(src.whole(), cfg, method)
    head = src.head(max(HEAD_S, 2.0 * float(getattr(cfg, "align_duration", 0.0) or 0.0) + 10.0))
    try:
        st = initial_state(head, cfg, method)
        if src.head_covers(head, st.t):
            return st
    except InsgpsError:
        pass
    return initial_state(src.whole(), cfg, method)


def sensor_errors_of(meta):
    """The generator's drawn scale factors and misalignments from a log's metadata (see
    with_sensor_truth), None when it has none."""
    keys = ("scale_gyro", "scale_accel", "misalign_gyro", "misalign_accel")
    meta = meta or {}
    if not all(k in meta for k in keys):
        return None
    try:
        se = {k: np.asarray(meta[k], dtype=float) for k in keys}
    except (TypeError, ValueError):
        return None
    if any(se[k].shape != (3,) for k in keys[:2]) or any(se[k].shape != (3, 3) for k in keys[2:]):
        return None
    return se


def with_sensor_truth(log):
    """The log with its truth's drawn scale factors and misalignments (Truth.sensor_errors) taken from
    the metadata of a generated log read back from a file (``insgps generate`` writes them there): the
    21/27-state filters' NEES needs them. Unchanged otherwise."""
    tr = log.truth
    if tr is None or getattr(tr, "sensor_errors", None) is not None:
        return log
    se = sensor_errors_of(log.meta)
    if se is None:
        return log
    import dataclasses

    return log.with_(truth=dataclasses.replace(tr, sensor_errors=se))


def _run_pass(k, passes, names, log, held_back, windows, cfg, init, job, report, timing, results, errs, summaries,
              pooled, rrd_state):
    """The estimators of one outage pass (all of them when there is no --outage-passes), streamed: the
    log in chunks (insgps_cli.chunks) -> each estimator's run, its state carried from chunk to chunk
    -> per chunk its error series against the truth (the estimator never sees it) -> the running
    statistics (insgps_cli.statistics), the export writer and the display series (cut to the
    recording's rate) -> at the end the summary and what the recording shows."""
    rrd, export_dir = job.rrd, job.export_dir
    rate = None if job.max_plot_rate == 0 else job.max_plot_rate
    info = log.info
    if log.has_truth:
        log = log.with_(truth_sensor_errors=sensor_errors_of(log.meta))
    writer = rrd_state.get("writer")
    if writer is not None and windows:
        writer.outages.append({"names": pass_names(names, passes)[k * len(names):(k + 1) * len(names)] if passes > 1
                               else list(names), "windows": [(float(a), float(b)) for a, b in windows],
                               "held_back": held_back})
    truth_stride = None
    if writer is not None and k == 0 and log.has_truth and len(log.truth_t):
        from .recording import _stride

        truth_stride = _stride(log.truth_t, rate)
    report_truth = None
    if job.report_dir and k == 0 and log.has_truth and len(log.truth_t):
        from .recording import _stride
        from .report_html import StridedTruth, report_stride

        report_truth = rrd_state["report_truth"] = StridedTruth(report_stride(_stride(log.truth_t, rate),
                                                                              len(log.truth_t)))
    stages = []
    for n in names:
        name = n if passes == 1 else f"{n}.pass{k + 1}"
        stages.append(_Stage(n, name, log, info, cfg, init, windows, job, report, rate, writer))
    pool = None
    if sum(st.concurrent for st in stages):
        from concurrent.futures import ThreadPoolExecutor

        pool = ThreadPoolExecutor(max_workers=sum(st.concurrent for st in stages), thread_name_prefix="insgps-run")
    try:
        for chunk, truth in log.chunks():
            for st in stages:
                st.submit(chunk, pool)      # the concurrent runs' chunk starts now, beside what follows
            if truth_stride is not None and truth is not None:
                t1 = time.monotonic()
                writer.truth(truth, stride=truth_stride)
                timing["recording_s"] += time.monotonic() - t1
            if report_truth is not None:
                t1 = time.monotonic()
                report_truth.add(truth)
                timing["display_s"] += time.monotonic() - t1
            for st in stages:
                st.feed(chunk, truth, log.whole_truth, timing)
        for st in stages:
            t1 = time.monotonic()
            s, shown, es_shown, fwd = st.finish(log, held_back)
            _report_reanchors(st.name, st.reanchors, report.warning)
            if passes > 1:
                s["pass"] = k + 1
            if "outages" in s:
                pooled[st.base] += s["outages"]["windows"]
            summaries.append(s)
            timing["statistics_s"] += time.monotonic() - t1
            for p in st.close_export(timing):
                report.line(f"wrote {p}")
            if job.report_dir:
                if fwd is not None and fwd[1] is not None:
                    errs[fwd[0].name] = fwd[1]
                results.append(shown)
                if es_shown is not None:
                    errs[st.name] = es_shown
                if fwd is not None:
                    results.append(fwd[0])
    except BaseException:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)     # no run left writing its state
        for st in stages:
            st.abort()
        if writer is not None:
            writer.abort()
            rrd_state["writer"] = None
        raise
    finally:
        if pool is not None:
            pool.shutdown(wait=True)


#: the EKF runs (ekf.FilterRun without --aiding: one nogil numba kernel call per chunk; nothing but the
#: chunk's arrays read, its own state, fresh output arrays and its own innovation spill written) each run
#: a chunk in a worker thread of their own while the main thread runs the other estimators and the
#: statistics, export and recording of the chunk, the stages taken in order as before (the same numbers:
#: each run's chunks one after the other, its state touched by nobody else). Measured: docs/pipeline.md
#: "Concurrent runs". False: one after the other.
CONCURRENT_RUNS = True

#: the EKF with --aiding chunk by chunk (ekf.FilterRun); False: over the whole log at its last chunk
#: (run_filter), the reference tests/test_aiding_stream.py compares the streamed replay with
STREAM_AIDING = True

#: ekf-rts chunk by chunk (rts.RtsRun); False: over the whole log at its last chunk (run_rts), the
#: reference tests/test_rts_stream.py compares the streamed replay with
STREAM_SMOOTHER = True


class _Stage:
    """One estimator of a pass: its run (chunked: ekf.FilterRun, ogg.ObserverRun, rts.RtsRun, each
    restarted after IMU gaps as the pieces of a gaps.SegmentedRun; over the whole log at its last chunk
    only when a STREAM_* switch is off: the reference), its running statistics, its export writer and
    its display series."""

    def __init__(self, base, name, src, info, cfg, init, windows, job, report, rate, writer=None):
        from . import estimators as est
        from .statistics import RunningSummary

        self.base, self.name, self.src, self.job, self.rate = base, name, src, job, rate
        self.progress = report.progress(name)
        self.n_total = max(info.n_imu - int(np.searchsorted(src.imu_t, init.t - 1e-9)), 1)
        mode = {"ins": "none", "ekf-closed": "closed", "ekf-open": "open"}.get(base)
        aiding = getattr(getattr(cfg, "aiding", None), "sources", None)
        from .estimators.gaps import find_gaps

        gaps = len(find_gaps(src.imu_t, float(getattr(cfg, "max_imu_gap", 0.0) or 0.0), init.t))

        def sensors():              # the whole log without its truth: O(log) for a streamed one
            return src.whole().with_(truth=None)

        make = None
        # the EKF with --aiding: chunked (ekf.FilterRun with its aiding schedule), over the whole log (run_filter
        # at the last chunk) when STREAM_AIDING is off
        aided = bool(aiding) and mode is not None and mode != "none"
        if aided and not STREAM_AIDING:
            mode = None
        # rts.RtsRun: chunked, spilled (--aiding without STREAM_AIDING, or STREAM_SMOOTHER off: run_rts /
        # run_segmented over the whole log)
        self.smoother = STREAM_SMOOTHER and base == "ekf-rts" and (not aiding or STREAM_AIDING)
        if self.smoother:
            from .estimators.rts import RtsRun

            def make(info_, cfg_, init_, gps, mag, odometer=None):
                # --aiding: the run's (piece's) GPS and odometer whole (the detector, the odometer updates)
                return RtsRun(info_, cfg_, init_, name, aiding_input=(gps, odometer) if aiding else None)
        elif mode is not None:
            from .estimators.ekf import FilterRun

            def make(info_, cfg_, init_, gps, mag, odometer=None):
                return FilterRun(info_, cfg_, init_, mode, name, aiding_input=(gps, odometer) if aided else None)
        elif base == "ogg":
            from .estimators.ogg import ObserverRun

            def make(info_, cfg_, init_, gps, mag, odometer=None):
                return ObserverRun(info_, cfg_, init_, name, gps, mag, src.name)
        if make is not None and gaps:
            from .estimators.gaps import SegmentedRun

            # restarted after each IMU gap (O(chunk)); each piece's fixes, magnetometer, odometer windowed
            self.run = SegmentedRun(make, src, cfg, init, name, odometer=True)
        elif make is not None:
            self.run = make(info, cfg, init, src.gps, src.mag, odometer=src.odometer)
        else:
            self.run = _WholeLog(est.get(base), sensors, cfg, init, name, self.progress)
        self.segmented = self.smoother and gaps > 0     # the smoother's pieces deliver their rows as they end
        from .estimators.ekf import FilterRun

        self.concurrent = CONCURRENT_RUNS and isinstance(self.run, FilterRun) and self.run.aid is None
        self.pending = None        # the chunk's run in a worker thread (concurrent): its future
        self.acc = RunningSummary(name, windows)
        self.windows = windows
        self.lever_arm = cfg.lever_arm
        self.wall = 0.0
        self.meta: dict = {}
        self.writer = None
        if job.export_dir:
            from .export import SolutionWriter

            self.writer = SolutionWriter(job.export_dir, name, job.export_format, info, force=job.force)
        self.writer_rrd = writer
        self.stride = None
        self.show_stride = None            # the report's (_show)
        if writer is not None:
            from .recording import _stride

            from .stamps import view

            t = src.imu_t
            k0 = int(np.searchsorted(t, init.t - 1e-9))
            self.stride = _stride(view(t, k0), rate)
            end = len(t)
            if isinstance(self.run, _WholeLog) and gaps or type(self.run).__name__ == "SegmentedRun":
                clock = ("pieces", name)            # restarted after IMU gaps: its own stamps
            else:
                if hasattr(self.run, "t_last"):     # the observer ends at the last fix
                    end = max(int(np.searchsorted(t, self.run.t_last + 1e-9)), k0 + 1)
                clock = ("imu", k0, end, self.stride)
            biases = base != "ogg"
            # the chunked smoother delivers its rows after the last chunk: on a clock of its own, so that
            # the value plots it would share do not hold the other sources' rows until then (its forward
            # pass comes with the chunks and stays on the shared clock)
            writer.declare(name, ("smoothed", name) if self.smoother else clock, biases)
            if base == "ekf-rts":
                writer.declare(f"{name}.forward", clock, True)
        self.n_out = self.n_err = 0
        self.n_done = 0            # epochs delivered (the progress)
        self.shown, self.err_shown = [], []
        self.held_rows = []        # without truth, in the outage windows: (t, lat, lon, h) for the drift
        self.forward = None
        self.truth_prev = None
        self.fwd_shown = {"n_out": 0, "n_err": 0, "shown": [], "err_shown": []}   # the smoother's forward pass

    def submit(self, chunk, pool):
        """A concurrent run's chunk started in a worker thread (feed takes its result)."""
        if self.concurrent:
            self.pending = pool.submit(self._timed_feed, chunk)

    def _timed_feed(self, chunk):
        t1 = time.monotonic()
        rc = self.run.feed(chunk)
        return rc, time.monotonic() - t1

    def feed(self, chunk, truth_chunk, truth, timing):
        t1 = time.monotonic()
        if self.pending is not None:
            fut, self.pending = self.pending, None
            rc, dt_run = fut.result()
        else:
            rc, dt_run = self._timed_feed(chunk)
        self.wall += dt_run                               # the run's own time
        timing["estimators_s"] += time.monotonic() - t1   # what the pipeline waited for it
        if self.smoother:
            # rc: the forward pass's rows of the chunk; the smoothed rows after the last chunk (restarted
            # after IMU gaps: after each piece's last sample), in time order
            if rc is not None and len(rc.t):
                if self.progress is not None and not chunk.last:
                    self.progress(self.run.n, self.n_total)
                self._forward_rows(rc, self._truth_for(rc, truth_chunk, truth), timing)
            if chunk.last or self.segmented:
                parts = self.run.smoothed()
                while True:
                    t1 = time.monotonic()
                    rs = next(parts, None)
                    dt = time.monotonic() - t1
                    self.wall += dt
                    timing["estimators_s"] += dt
                    if rs is None:
                        break
                    self._take(rs, _truth_around(self.src, truth, rs.t), timing)
            return
        if rc is None or not len(rc.t):
            return
        self.n_done += len(rc.t)
        if self.progress is not None and not chunk.last:
            # the epochs done so far (n_out counts only what --report keeps: the progress said 2 % all run)
            self.progress(self.n_done, self.n_total)
        if getattr(rc, "forward", None) is not None:
            self.forward = rc.forward
        self._take(rc, self._truth_for(rc, truth_chunk, truth), timing)

    def _forward_rows(self, rc, tr, timing):
        """A chunk of the smoother's forward pass: to the recording (NAME.forward) and the report."""
        from . import metrics

        t1 = time.monotonic()
        es = metrics.error_series(rc, tr) if tr is not None else None
        timing["statistics_s"] += time.monotonic() - t1
        if self.writer_rrd is not None:
            t1 = time.monotonic()
            if self.stride is None:
                self.stride = self._run_stride(rc)
            self.writer_rrd.estimate(rc, stride=self.stride)
            if es is not None:
                self.writer_rrd.errors(rc.name, es, stride=self.stride)
            timing["recording_s"] += time.monotonic() - t1
        if self.job.report_dir:
            t1 = time.monotonic()
            self._show(rc, es, self.fwd_shown)
            timing["display_s"] += time.monotonic() - t1

    def _take(self, rc, tr, timing):
        """One Result of the estimator's epochs (with the truth around them, or None): statistics, export,
        recording, report."""
        from . import metrics

        t1 = time.monotonic()
        es = metrics.error_series(rc, tr) if tr is not None else None
        if tr is not None and rc.extra is not None and "v_tilde" in rc.extra:
            from .estimators.ogg import truth_error

            rc = dataclasses_replace(rc, extra={**rc.extra, "q_tilde": truth_error(rc, tr)})
        self.acc.add(rc, es)
        if self.windows and es is None:
            m = np.zeros(len(rc.t), dtype=bool)
            for a, b in self.windows:
                m |= (rc.t >= a - 1.0) & (rc.t <= b + 1.0)
            if m.any():
                self.held_rows.append((rc.t[m], rc.lat[m], rc.lon[m], rc.h[m], rc.quat[m]))
        timing["statistics_s"] += time.monotonic() - t1
        if self.writer is not None:
            t1 = time.monotonic()
            self.writer.write(rc)
            timing["export_s"] += time.monotonic() - t1
        if self.writer_rrd is not None:
            t1 = time.monotonic()
            if self.stride is None:
                self.stride = self._run_stride(rc)
            self.writer_rrd.estimate(rc, stride=self.stride)
            if es is not None:
                self.writer_rrd.errors(self.name, es, stride=self.stride)
            timing["recording_s"] += time.monotonic() - t1
        if self.job.report_dir:
            t1 = time.monotonic()
            self._show(rc, es)
            timing["display_s"] += time.monotonic() - t1

    def _truth_for(self, rc, truth_chunk, truth):
        """The truth around the epochs of ``rc``: the chunk's, with the previous chunk's before it for an
        estimator whose epochs lag the chunk (the observer waits for the samples after an epoch), else
        the whole log's (``truth()``)."""
        prev, self.truth_prev = self.truth_prev, truth_chunk
        if truth_chunk is None or not len(truth_chunk.t):
            return truth()
        if truth_chunk.t[0] <= rc.t[0]:
            return truth_chunk
        if prev is not None and len(prev.t) and prev.t[0] <= rc.t[0]:
            from .chunks import _sl, concat
            from .log import Truth

            k = int(np.searchsorted(prev.t, truth_chunk.t[0], "left"))
            return concat([_sl(prev, 0, k), truth_chunk], Truth)
        return truth()

    def _show(self, rc, es, sink=None):
        """Keep what the recording shows of the chunk: every stride-th epoch of the run (counted from its
        first epoch, as recording.decimate_result strides the whole run), no sigma / P. ``sink``: the
        counters and lists to keep them in (the stage's own, or the smoother's forward pass's)."""
        import dataclasses

        if sink is None:
            sink = self.__dict__
        if self.stride is None:
            self.stride = self._run_stride(rc)
        if self.show_stride is None:         # the report holds at most report_html.REPORT_ROWS rows a series
            from .report_html import report_stride

            self.show_stride = report_stride(self.stride, self.n_total)
        s = self.show_stride
        a = (-sink["n_out"]) % s
        sink["n_out"] += len(rc.t)
        n = len(rc.t)

        def st(v):
            return np.ascontiguousarray(v[a::s]) if isinstance(v, np.ndarray) and v.ndim >= 1 and len(v) == n else v

        sink["shown"].append(dataclasses.replace(
            rc, t=st(rc.t), lat=st(rc.lat), lon=st(rc.lon), h=st(rc.h), vel=st(rc.vel), quat=st(rc.quat),
            bias_accel=st(rc.bias_accel), bias_gyro=st(rc.bias_gyro), sigma=st(rc.sigma), cov_att=None, p_update=None,
            p_update_t=None, extra=None if rc.extra is None else {k: st(x) for k, x in rc.extra.items()},
            forward=None))
        if es is not None:
            m = len(es.t)
            b = (-sink["n_err"]) % s
            sink["n_err"] += m
            kw = {f.name: (np.ascontiguousarray(v[b::s]) if isinstance(v, np.ndarray) and v.ndim >= 1 and len(v) == m
                           else v)
                  for f in dataclasses.fields(es) if not f.name.startswith(("nees", "display"))
                  for v in [getattr(es, f.name)]}
            sink["err_shown"].append(dataclasses.replace(es, **kw, display_strided=True))

    def _run_stride(self, rc):
        """The display stride of the whole run (recording._stride of its epochs: the IMU epochs from the
        run's first one)."""
        from .recording import _stride
        from .stamps import view

        t = self.src.imu_t
        k0 = int(np.searchsorted(t, rc.t[0] - 1e-12))
        return _stride(view(t, k0), self.rate)

    def finish(self, log, held_back):
        """(summary, the display Result, the display ErrorSeries, (forward display Result, its errors) or None)."""
        from . import metrics
        from .chunks import concat
        from .estimators.base import Result
        from .metrics import ErrorSeries

        fwd_end = self.run.forward_finish() if self.smoother else None     # (innovations, meta) of NAME.forward
        inn, meta = self.run.finish()
        self.meta = meta
        fwd_meta = self.forward.meta if self.forward is not None else (fwd_end[1] if fwd_end else {})
        self.reanchors = meta.get("reanchors") or fwd_meta.get("reanchors") or []
        if self.progress is not None:
            self.progress(self.n_total, self.n_total)
        s = self.acc.summary(meta, inn)
        if (meta.get("aiding") or {}).get("summary"):
            from .aiding.runner import against_truth

            s["aiding"] = against_truth(meta["aiding"]["summary"], log.meta)
        s["wall_time_s"] = round(self.wall, 3)
        if meta.get("imu_gaps"):
            s["imu_gaps"] = meta["imu_gaps"]       # where the run was split and restarted (estimators/gaps.py)
        if self.windows:
            if log.has_truth:
                s["outages"] = self.acc.outages()
                s["outages"]["reference"] = "truth"
            elif held_back is not None and len(held_back.t) and self.held_rows:
                t, lat, lon, h, quat = (np.concatenate(x) for x in zip(*self.held_rows))
                near = Result(name=self.name, t=t, lat=lat, lon=lon, h=h, vel=None, quat=quat)
                s["outages"] = metrics.outage_drift(near, self.windows, held_back.t, held_back.lat, held_back.lon,
                                                    held_back.h, lever_arm=self.lever_arm, t_end=self.acc.t_last)
                s["outages"]["reference"] = "held-back GPS fixes"
        if self.writer_rrd is not None:
            if fwd_end is not None:
                self.writer_rrd.finish_estimator(self.name, None, meta)
                self.writer_rrd.finish_estimator(f"{self.name}.forward", *fwd_end)
            else:
                self._record_end(log, inn, meta)
        shown = es_shown = fwd = None
        if self.job.report_dir:
            shown = concat(self.shown, Result)
            shown = dataclasses_replace(shown, innovations=inn, meta={**shown.meta, **meta})
            if self.forward is not None or fwd_end is not None:
                shown = dataclasses_replace(shown, innovations=None)   # the forward pass's, shown with it
            es_shown = concat(self.err_shown, ErrorSeries)
            if fwd_end is not None:
                fs = self.fwd_shown
                fwd = None
                if fs["shown"]:
                    fr = dataclasses_replace(concat(fs["shown"], Result), innovations=fwd_end[0],
                                             meta={**fs["shown"][0].meta, **fwd_end[1]})
                    fwd = (fr, concat(fs["err_shown"], ErrorSeries) if fs["err_shown"] else None)
            else:
                fwd = self._forward_shown(log)
            self.fwd_shown = None
        self.shown = self.err_shown = None
        return s, shown, es_shown, fwd

    def _record_end(self, log, inn, meta):
        """The recording at the run's end: its innovations and meta; a two-pass estimator's forward pass
        (ekf-rts), recorded beside it with its innovations (the smoother has none of its own)."""
        from . import metrics

        w, fwd = self.writer_rrd, self.forward
        if fwd is not None:
            w.estimate(fwd)
            if log.has_truth:
                w.errors(fwd.name, metrics.error_series(fwd, log.whole_truth()))
            w.finish_estimator(self.name, None, meta)
            w.finish_estimator(fwd.name, fwd.innovations, fwd.meta)
        else:
            w.finish_estimator(self.name, inn, meta)

    def _forward_shown(self, log):
        """A two-pass estimator's forward pass (ekf-rts), recorded beside it: cut to the display rate."""
        from . import metrics
        from .recording import decimate_errors, decimate_result

        fwd = self.forward
        self.forward = None
        if fwd is None:
            return None
        e = decimate_errors(metrics.error_series(fwd, log.whole_truth()), self.rate) if log.has_truth else None
        import dataclasses

        fwd = dataclasses.replace(fwd, sigma=None, cov_att=None, p_update=None, p_update_t=None)
        return decimate_result(fwd, self.rate), e

    def close_export(self, timing):
        if self.writer is None:
            return []
        t1 = time.monotonic()
        out = self.writer.close()
        self.writer = None
        timing["export_s"] += time.monotonic() - t1
        return out

    def abort(self):
        if self.smoother:
            self.run.close()          # its temporary files
        if self.writer is not None:
            self.writer.abort()
            self.writer = None


def _open_recording(job, log, names, passes):
    """The recording writer (insgps_cli.recording.RecordingWriter) of the replay, opened before the first
    chunk: every estimator (a smoother's forward pass beside it) in order, the clock of each source's
    display stamps (sources on the same clock share the value plots' entities), the log's span."""
    from .local_frame import display_origin
    from .recording import RecordingWriter

    rate = None if job.max_plot_rate == 0 else job.max_plot_rate
    order = []
    for n in pass_names(names, passes):
        order.append(n)
        if n.split(".pass")[0] == "ekf-rts":
            order.append(f"{n}.forward")
    t = log.imu_t
    sources = {}
    tt = log.truth_t
    if tt is not None and len(tt):
        from .recording import _stride
        from .stamps import same_from

        k = int(np.searchsorted(t, tt[0]))
        same = same_from(tt, t, k)

        sources["truth"] = {"clock": ("imu", k, len(t), _stride(tt, rate)) if same else ("truth",),
                            "biases": log.truth_biases}
    ref = None
    if tt is not None and len(tt):
        ref = log.truth_first()          # local_frame.display_origin: the first truth sample, else the first fix
    elif log.gps is not None and len(log.gps.t):
        ref = display_origin(log.with_(truth=None), [])
    return RecordingWriter(job.rrd, order, ref=ref, sources=sources, max_rate_hz=rate,
                           source=(log.meta or {}).get("source"), time_base=log.time_base, t0_ns=int(log.t0_ns or 0),
                           span=(float(t[0]), float(t[-1])), error_names=order if log.has_truth else [])


def dataclasses_replace(obj, **kw):
    import dataclasses

    return dataclasses.replace(obj, **kw)


def _truth_around(src, truth, t):
    """The truth samples from the last one at or before t[0] to the first one at or after t[-1] (those
    chunks() gives beside a chunk): for the smoother's rows, delivered after the last chunk. Read back
    by rows from a streamed source (its truth spill), sliced from the truth in memory otherwise."""
    tt = getattr(src, "truth_t", None)
    if tt is None or not len(tt):
        return None
    r0 = max(0, int(np.searchsorted(tt, float(t[0]), "right")) - 1)
    r1 = min(len(tt), int(np.searchsorted(tt, float(t[-1]), "left")) + 1)
    rows = getattr(src, "truth_rows", None)       # McapSource (source.py): rows of its truth spill
    if rows is not None:
        return rows(r0, r1)
    from .chunks import _sl

    return _sl(truth(), r0, r1)


class _WholeLog:
    """An estimator that runs over the whole log at once (its last chunk): the smoother's backward
    pass needs the whole forward pass (it spills it to a temporary file), the observer interpolates
    its aiding across chunks."""

    def __init__(self, runner, log, cfg, init, name, progress):
        """``log()``: the whole log (without its truth), materialised at the last chunk."""
        self.runner, self.log, self.cfg, self.init, self.name, self.progress = runner, log, cfg, init, name, progress
        self.res = None

    def feed(self, chunk):
        if not chunk.last:
            return None
        res = self.runner(self.log(), self.cfg, self.init, self.name, progress=self.progress)
        self.res = res
        return res

    def finish(self):
        res, self.res = self.res, None
        return res.innovations, res.meta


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


def _warm_kernels(names):
    """Compile the numba kernels the estimators and statistics will call (or load them from numba's
    cache) in a thread beside the read: on the first run after an install the compilation overlaps
    the read instead of following it (bench/bench_coldstart.py). Nothing without numba or with
    INSGPS_NO_JIT."""
    from .estimators.ekf import use_jit

    if not use_jit():
        return
    try:
        if any(n.startswith("ekf") or n == "ins" for n in names):
            from .estimators.ekf import warm

            warm()
        from ._metrics_kernel import warm as warm_errors

        warm_errors()
    except Exception:  # noqa: BLE001 - the real call later reports it where it matters
        return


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
