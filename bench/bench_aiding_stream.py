"""Benchmark: the replay's memory and time with --aiding against the log's length (issue 22).

Generated car logs (consumer IMU with its scale factors and misalignments, odometer, stops) at 200 Hz
(MCAP, written to $INSGPS_BENCH_DIR, default a temporary folder, and reused from there), replayed with
ekf-closed --aiding nhc,zupt,odometer and the recording: wall time and peak RSS (the child's
RUSAGE_CHILDREN maxrss) per duration, one warm run (the JIT cache filled by a first short replay), and
the peak RSS of the longest log over that of 1 h. With --base DIR the same runs are made with the
checkout in DIR (``python -m insgps_cli.cli`` from there), one after the other per duration, for a
before/after in one run.

Usage: python bench/bench_aiding_stream.py [--base DIR] [--estimators A,B] [--aiding LIST] [DURATION_S ...]
(default 3600 14400; estimators default ekf-closed; aiding default nhc,zupt,odometer)
"""

from __future__ import annotations

import os
import shutil
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _measure import run_insgps as run, stream_bench_setup  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _opt(args, name, default):
    if name in args:
        i = args.index(name)
        v = args[i + 1]
        del args[i:i + 2]
        return v
    return default


def main():
    args = sys.argv[1:]
    base = _opt(args, "--base", None)
    base = os.path.abspath(base) if base else None
    names = _opt(args, "--estimators", "ekf-closed").split(",")
    aiding = _opt(args, "--aiding", "nhc,zupt,odometer")
    durs = [float(x) for x in args] or [3600.0, 14400.0]
    rate = 200.0
    print(f"machine: {os.cpu_count()} cores; logs: car at {rate:g} Hz, consumer; estimators: {', '.join(names)}, "
          f"--aiding {aiding}, with the recording")
    d, out = stream_bench_setup()
    checkouts = [("this", ROOT)] + ([("base", base)] if base else [])
    est = [a for n in names for a in ("-e", n)] + ["--aiding", aiding]

    def log_of(dur):
        log = os.path.join(d, f"car_{int(dur)}s_{int(rate)}hz.mcap")
        if not os.path.exists(log):
            usage = shutil.disk_usage(d)
            if usage.free < dur / 3600.0 * 300e6 + 5e9:
                sys.exit(f"not enough disk in {d} for {dur:g} s ({usage.free / 1e9:.1f} GB free)")
            w, m = run(["generate", "car", "--preset", "consumer", "--duration", str(dur), "--imu-rate", str(rate),
                        "-o", log], cwd=ROOT)
            print(f"generate {dur:g} s: {w:.1f} s, peak RSS {m:.0f} MB, {os.path.getsize(log) / 1e6:.0f} MB")
        return log

    warm = log_of(60.0)
    for label, cwd in checkouts:
        run(["replay", warm, *est, "-o", os.path.join(out, "w.rrd"), "--force"], cwd=cwd)
    rows = {}
    for dur in durs:
        log = log_of(dur)
        for label, cwd in checkouts:
            rrd = os.path.join(out, f"{label}.rrd")
            w, m = run(["replay", log, *est, "-o", rrd, "--force"], cwd=cwd)
            rows[(label, dur)] = (w, m)
            print(f"{label:>5} replay {dur / 3600:5.2f} h: {w:6.1f} s wall, peak RSS {m:6.0f} MB, "
                  f".rrd {os.path.getsize(rrd) / 1e6:.0f} MB  (load average {os.getloadavg()[0]:.1f})", flush=True)
            os.remove(rrd)
    shutil.rmtree(out, ignore_errors=True)
    if 3600.0 in durs:
        for label, _ in checkouts:
            w1, m1 = rows[(label, 3600.0)]
            for dur in durs:
                if dur > 3600.0:
                    w, m = rows[(label, dur)]
                    print(f"{label:>5}: peak RSS {dur / 3600:g} h / 1 h = {m / m1:.2f}, wall {w / w1:.2f}x")


if __name__ == "__main__":
    main()
