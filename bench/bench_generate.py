"""Benchmark: `insgps generate` of 1 h at 200 Hz IMU / 1 Hz GPS to MCAP (target <= 10 s on 2 cores).

Runs the real command in a subprocess and prints its wall time and peak RSS, plus the same for a
CSV folder and for a 10-minute log (to show the scaling). Usage: python bench/bench_generate.py
"""

from __future__ import annotations

import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _measure import run_insgps as run  # noqa: E402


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


if __name__ == "__main__":
    main()
