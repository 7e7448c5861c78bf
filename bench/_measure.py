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


def run_insgps(args, env=None):
    """env: extra environment variables for the command (e.g. NUMBA_CACHE_DIR for a cold JIT cache)."""
    p = subprocess.run([sys.executable, "-c", _WRAP, sys.executable, "-m", "insgps_cli.cli", *args],
                       capture_output=True, text=True, env={**os.environ, **(env or {})})
    rc, wall, peak = p.stdout.split()
    if int(rc):
        sys.exit(f"failed: insgps {' '.join(args)}\n{p.stderr}")
    return float(wall), int(peak) / 1024.0
