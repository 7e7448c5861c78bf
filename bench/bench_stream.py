"""Benchmark: the replay pipeline's memory and time against the log's length (issue 22).

Generated tactical circles at 200 Hz (MCAP, written to $INSGPS_BENCH_DIR, default a temporary
folder, and reused from there), replayed with ins + ekf-closed + ogg and the recording: wall time
and peak RSS (the child's RUSAGE_CHILDREN maxrss) per duration, one warm run (the JIT cache filled
by a first short replay), and the ratios that the targets are about: peak RSS of the longest log over
that of 1 h, wall time of 1 h. With --base DIR the same runs are made with the checkout in DIR
(``python -m insgps_cli.cli`` from there), interleaved, for a before/after in one run.

Usage: python bench/bench_stream.py [--base DIR] [--keep] [--estimators A,B] [--gps-rate HZ] [DURATION_S ...]
(default 3600 14400; estimators default ins,ekf-closed,ogg; GPS 1 Hz). The GNSS fixes are held
whole (the Gps ~200 B a fix, the observer's copy and the NEES series ~100 B; the EKF's innovations are
spilled per chunk and read back at the end, ~130 B), and the read decodes, assembles and checks the
fixes whole (transient): --gps-rate 10 shows that part of the growth (docs/pipeline.md, "What is still
held"). Measured 2026-12-25 (load 4-9, the base 659c8f5 in the same run): 1 Hz 386 / 410 MB = 1.06
(base 390 / 441 = 1.13); 10 Hz 413 / 464 = 1.12 and 412 / 469 = 1.14 (base 1.20, 1.26).
Logs longer than 4 h are deleted after their run unless --keep (10 h at 200 Hz is ~2.4 GB).
"""

from __future__ import annotations

import os
import shutil
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _measure import run_insgps as run, stream_bench_setup  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def main():
    args = sys.argv[1:]
    base = keep = None
    if "--base" in args:
        i = args.index("--base")
        base = os.path.abspath(args[i + 1])
        del args[i:i + 2]
    if "--keep" in args:
        args.remove("--keep")
        keep = True
    names = ["ins", "ekf-closed", "ogg"]
    if "--estimators" in args:          # e.g. --estimators ekf-rts (the chunked smoother's figures)
        i = args.index("--estimators")
        names = args[i + 1].split(",")
        del args[i:i + 2]
    gps_rate = 1.0
    if "--gps-rate" in args:            # e.g. --gps-rate 10 (an RTK receiver's rate)
        i = args.index("--gps-rate")
        gps_rate = float(args[i + 1])
        del args[i:i + 2]
    durs = [float(x) for x in args] or [3600.0, 14400.0]
    rate = 200.0
    print(f"machine: {os.cpu_count()} cores; logs: circle at {rate:g} Hz, GPS {gps_rate:g} Hz, tactical; estimators: "
          f"{', '.join(names)}, with the recording")
    d, out = stream_bench_setup()
    checkouts = [("this", ROOT)] + ([("base", base)] if base else [])
    est = [a for n in names for a in ("-e", n)]
    # warm the JIT cache of each checkout on a short log
    warm = os.path.join(d, "circle_60s_200hz.mcap")
    if not os.path.exists(warm):
        run(["generate", "circle", "--duration", "60", "--imu-rate", str(rate), "-o", warm])
    for label, cwd in checkouts:
        run(["replay", warm, *est, "-o", os.path.join(out, "w.rrd"), "--force"], cwd=cwd)
    rows = {}
    for dur in durs:
        tag = "" if gps_rate == 1.0 else f"_gps{gps_rate:g}"
        log = os.path.join(d, f"circle_{int(dur)}s_{int(rate)}hz{tag}.mcap")
        made = False
        if not os.path.exists(log):
            usage = shutil.disk_usage(d)
            need = dur / 3600.0 * 250e6 * 1.3
            if usage.free < need + 5e9:
                sys.exit(f"not enough disk in {d} for {dur:g} s ({usage.free / 1e9:.1f} GB free)")
            w, m = run(["generate", "circle", "--duration", str(dur), "--imu-rate", str(rate), "--gps-rate", str(gps_rate),
                        "-o", log], cwd=ROOT)
            made = True
            print(f"generate {dur:g} s: {w:.1f} s, peak RSS {m:.0f} MB, {os.path.getsize(log) / 1e6:.0f} MB")
        for label, cwd in checkouts:
            rrd = os.path.join(out, f"{label}.rrd")
            w, m = run(["replay", log, *est, "-o", rrd, "--force"], cwd=cwd)
            rows[(label, dur)] = (w, m)
            print(f"{label:>5} replay {dur / 3600:5.2f} h: {w:6.1f} s wall, peak RSS {m:6.0f} MB, "
                  f".rrd {os.path.getsize(rrd) / 1e6:.0f} MB  (load average {os.getloadavg()[0]:.1f})", flush=True)
            os.remove(rrd)
        if made and dur > 14400 and not keep:
            os.remove(log)
    shutil.rmtree(out, ignore_errors=True)
    if 3600.0 in durs:
        for label, _ in checkouts:
            w1, m1 = rows[(label, 3600.0)]
            for dur in durs:
                if dur > 3600.0:
                    w, m = rows[(label, dur)]
                    print(f"{label:>5}: peak RSS {dur / 3600:g} h / 1 h = {m / m1:.2f} (target <= 1.15 at 4 h), "
                          f"wall {w / w1:.2f}x")
            print(f"{label:>5}: 1 h wall {w1:.1f} s (target <= 8 s warm)")


if __name__ == "__main__":
    main()
