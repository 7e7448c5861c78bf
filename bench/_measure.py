"""Shared by the benchmarks: run one `insgps` command in a fresh wrapper process and return its
wall time [s] and peak RSS [MB] (the wrapper's RUSAGE_CHILDREN sees only that command)."""

from __future__ import annotations

import os
import subprocess
import sys

_WRAP = ("import resource, subprocess, sys, time; t0 = time.perf_counter(); "
         "p = subprocess.run(sys.argv[1:], capture_output=True, text=True); w = time.perf_counter() - t0; "
         "sys.stderr.write(p.stderr); "
         "print(p.returncode, w, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)")


def run_insgps(args, env=None, cwd=None, stderr=False):
    """env: extra environment variables for the command (e.g. NUMBA_CACHE_DIR for a cold JIT cache);
    cwd: folder to run in (``python -m`` then imports insgps_cli from there first); stderr: also
    return what the command wrote on stderr."""
    p = subprocess.run([sys.executable, "-c", _WRAP, sys.executable, "-m", "insgps_cli.cli", *args],
                       capture_output=True, text=True, env={**os.environ, **(env or {})}, cwd=cwd)
    rc, wall, peak = p.stdout.split()
    if int(rc):
        sys.exit(f"failed: insgps {' '.join(args)}\n{p.stderr}")
    if stderr:
        return float(wall), int(peak) / 1024.0, p.stderr
    return float(wall), int(peak) / 1024.0


def host_speed() -> float:
    """Seconds for a pure-Python loop of 2e7 additions: printed by the benchmarks so that runs on
    this shared host (whose speed varies by up to 3x) can be compared."""
    import time

    t = time.perf_counter()
    x = 0
    for i in range(20_000_000):
        x += i
    return time.perf_counter() - t


def stream_bench_setup():
    """What the streaming benchmarks (bench_stream, bench_aiding_stream, bench_gaps_stream) print and
    make first: the host-speed line, the folder of the generated logs ($INSGPS_BENCH_DIR, default a
    temporary folder; kept there for reuse) and a temporary folder for the outputs: (logs, outputs)."""
    import tempfile

    print(f"host speed now: a pure-Python loop of 2e7 additions takes {host_speed():.2f} s; load average "
          f"{os.getloadavg()[0]:.1f} (wall times are comparable only within one run; peak RSS does not depend on it)")
    d = os.environ.get("INSGPS_BENCH_DIR") or tempfile.mkdtemp(prefix="insgps-bench-")
    os.makedirs(d, exist_ok=True)
    return d, tempfile.mkdtemp(prefix="insgps-bench-out-")
