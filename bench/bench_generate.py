"""Benchmark: `insgps generate` (issue 22: memory O(chunk), the log written chunk by chunk).

Runs the real command in a subprocess and prints its wall time and peak RSS (RUSAGE_CHILDREN of a
wrapper process) for circle logs at 200 Hz IMU / 1 Hz GPS to MCAP: 10 min, 1 h, 1 h to a CSV folder,
and the --hours list (default 1, 4; 10 h writes ~1.5 GB); the ratio of each peak to the 1 h peak
(target: 10 h <= 1.2 x 1 h, well under 1 GB). With --base DIR the same commands run from another
checkout (e.g. /work/main before the change) in the same run, for the durations in --base-hours
(default 1: the whole-log generator needs ~1.6 GB per hour), and the two outputs are compared byte
for byte. Then, in process, the IMU error model alone (sim.sensors.apply_imu_errors, consumer preset)
on 1 h at 200 Hz of non-trivial rates.

Usage: python bench/bench_generate.py [--hours 1,4,10] [--base DIR [--base-hours 1]] [--tmp DIR]
"""

from __future__ import annotations

import argparse
import filecmp
import os
import shutil
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _measure import host_speed, run_insgps as run  # noqa: E402

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def imu_errors_1h():
    """Wall time [s] of apply_imu_errors on 720 000 samples at 200 Hz (best of 3, after a warm-up)."""
    import time

    import numpy as np

    from insgps_cli.sim import sensors as S

    r = np.random.default_rng(0)
    n, dt = 720_000, 0.005
    t = np.arange(n) * dt
    gyro = r.normal(0.0, 0.5, (n, 3))
    accel = r.normal(0.0, 3.0, (n, 3)) + [0.0, 0.0, -9.8]
    m = S.get_preset("consumer").to_si()
    S.apply_imu_errors(t[:100], gyro[:100], accel[:100], gyro[:100] * dt, accel[:100] * dt, m, np.random.default_rng(0))
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        S.apply_imu_errors(t, gyro, accel, gyro * dt, accel * dt, m, np.random.default_rng(0))
        best = min(best, time.perf_counter() - t0)
    return best


def _size(out):
    return (sum(os.path.getsize(os.path.join(out, f)) for f in os.listdir(out))
            if os.path.isdir(out) else os.path.getsize(out)) / 1e6


def _same(a, b) -> bool:
    if os.path.isdir(a):
        names = sorted(os.listdir(a))
        if names != sorted(os.listdir(b)):
            return False
        _m, mismatch, errors = filecmp.cmpfiles(a, b, names, shallow=False)
        return not mismatch and not errors
    return filecmp.cmp(a, b, shallow=False)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--hours", default="1,4", help="MCAP durations [h] at 200 Hz (comma-separated; default 1,4)")
    ap.add_argument("--base", default=None, help="another checkout to run the same commands from (before/after)")
    ap.add_argument("--base-hours", default="1", help="durations [h] also run with --base (default 1)")
    ap.add_argument("--tmp", default=None, help="folder for the outputs (default: the system's temp folder)")
    a = ap.parse_args()
    hours = [float(h) for h in a.hours.split(",") if h]
    base_hours = {float(h) for h in a.base_hours.split(",") if h} if a.base else set()
    print(f"machine: {os.cpu_count()} cores, python {sys.version.split()[0]}; this checkout {HERE}"
          + (f", base {a.base}" if a.base else ""))
    with tempfile.TemporaryDirectory(dir=a.tmp) as d:
        cases = [("10 min -> MCAP", 600, "a.mcap", []), ("1 h -> CSV folder", 3600, "csv", [])]
        cases += [(f"{h:g} h -> MCAP", int(round(h * 3600)), f"h{h:g}.mcap", []) for h in hours]
        print(f"{'case (circle, 200 Hz)':<24}{'code':<6}{'wall [s]':>10}{'peak RSS [MB]':>15}{'vs 1 h':>8}"
              f"{'size [MB]':>11}  same bytes")
        peak_1h = {}
        for label, dur, name, _ in cases:
            args = ["generate", "circle", "--duration", str(dur), "--imu-rate", "200"]
            runs = [("new", HERE)] + ([("base", a.base)] if a.base and (dur / 3600 in base_hours or dur == 600)
                                      else [])
            outs = {}
            for who, cwd in runs:
                out = os.path.join(d, f"{who}_{name}")
                wall, peak = run([*args, "-o", out], cwd=cwd)
                outs[who] = out
                if dur == 3600 and name.endswith(".mcap"):
                    peak_1h[who] = peak
                ratio = f"{peak / peak_1h[who]:.2f}" if who in peak_1h and name.endswith(".mcap") else ""
                same = ""
                if who == "base":
                    same = "yes" if _same(outs["new"], out) else "NO"
                print(f"{label:<24}{who:<6}{wall:>10.2f}{peak:>15.0f}{ratio:>8}{_size(out):>11.1f}  {same}",
                      flush=True)
            for out in outs.values():
                shutil.rmtree(out) if os.path.isdir(out) else os.remove(out)
        print("(targets, issue 22: 10 h <= 1.2 x the 1 h peak and well under 1 GB; 1 h MCAP <= 10 s on 2 cores)")
    print(f"IMU error model alone, 1 h at 200 Hz in process: {imu_errors_1h():.2f} s (best of 3); "
          f"host speed {host_speed():.2f} s for 2e7 Python additions")


if __name__ == "__main__":
    main()
