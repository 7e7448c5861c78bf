"""Benchmark: `insgps generate` of 1 h at 200 Hz IMU / 1 Hz GPS to MCAP (target <= 10 s on 2 cores).

Runs the real command in a subprocess and prints its wall time and peak RSS, plus the same for a
CSV folder and for a 10-minute log (to show the scaling); then, in process, the IMU error model alone
(sim.sensors.apply_imu_errors, consumer preset) on 1 h at 200 Hz of non-trivial rates (~0.5 s on an
idle 2-core box; a per-sample Python loop takes > 10 s). Usage: python bench/bench_generate.py
"""

from __future__ import annotations

import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _measure import host_speed, run_insgps as run  # noqa: E402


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


def main():
    print(f"machine: {os.cpu_count()} cores, python {sys.version.split()[0]}")
    with tempfile.TemporaryDirectory() as d:
        cases = [
            ("10 min @ 200 Hz -> MCAP", ["circle", "--duration", "600", "--imu-rate", "200", "-o", f"{d}/a.mcap"]),
            ("1 h @ 200 Hz -> MCAP", ["circle", "--duration", "3600", "--imu-rate", "200", "-o", f"{d}/b.mcap"]),
            ("1 h @ 200 Hz -> MCAP, truth 10 Hz", ["circle", "--duration", "3600", "--imu-rate", "200",
                                                  "--truth-rate", "10", "-o", f"{d}/c.mcap"]),
            ("1 h @ 200 Hz -> CSV folder", ["circle", "--duration", "3600", "--imu-rate", "200", "-o", f"{d}/csv"]),
        ]
        print(f"{'case':<36}{'wall [s]':>10}{'peak RSS [MB]':>15}{'size [MB]':>11}")
        for label, args in cases:
            wall, peak = run(["generate", *args])
            out = args[-1]
            size = (sum(os.path.getsize(os.path.join(out, f)) for f in os.listdir(out))
                    if os.path.isdir(out) else os.path.getsize(out)) / 1e6
            print(f"{label:<36}{wall:>10.2f}{peak:>15.0f}{size:>11.1f}")
        print("(target: 1 h MCAP <= 10 s on 2 cores)")
    print(f"IMU error model alone, 1 h at 200 Hz in process: {imu_errors_1h():.2f} s (best of 3); "
          f"host speed {host_speed():.2f} s for 2e7 Python additions")


if __name__ == "__main__":
    main()
