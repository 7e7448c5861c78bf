"""Benchmark: what ending the process with os._exit (cli.entry) saves after a replay, the only
process-level trick left in cli.py.

Runs ``insgps replay LOG -e ins -e ekf-closed -e ogg -o OUT.rrd`` in a fresh process, ROUNDS times
each way, interleaved: through cli.entry (flush, atexit, os._exit) and through cli.main followed by
the interpreter's normal exit. The child writes the monotonic time at which main returned; the
parent takes the time at which the process was gone: their difference is the exit's cost
(interpreter finalization: numba/LLVM, Rerun's runtime, module teardown), measured apart from the
replay's own time, so a loaded machine moves it little.

Usage: python bench/bench_exit.py LOG [ROUNDS]   (default 5)
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time

def one(log, out, fast):
    stamp = tempfile.mktemp(prefix="insgps-exit-")
    code = ("import sys, time, atexit\n"
            "from insgps_cli import cli\n"
            f"sys.argv = ['insgps', 'replay', {log!r}, '-e', 'ins', '-e', 'ekf-closed', '-e', 'ogg', '-o', {out!r}, "
            "'--force']\n"
            f"fast = {fast!r}\n"
            "orig = cli.main\n"
            "def main(*a, **k):\n"
            "    try:\n"
            "        orig(*a, **k)\n"
            "    finally:\n"
            f"        open({stamp!r}, 'w').write(repr(time.monotonic()))\n"
            "cli.main = main\n"
            "if fast:\n"
            "    cli.entry()\n"
            "else:\n"
            "    try:\n"
            "        main()\n"
            "    except SystemExit as e:\n"
            "        code = e.code\n"
            "    sys.exit(0)\n")
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    _, err = p.communicate()
    gone = time.monotonic()
    if p.returncode:
        sys.exit(f"replay failed:\n{err}")
    ret = float(open(stamp).read())
    os.remove(stamp)
    return gone - ret


def main():
    log = sys.argv[1]
    rounds = int(sys.argv[2]) if len(sys.argv) > 2 else 5
    out = tempfile.mktemp(suffix=".rrd")
    one(log, out, True)                      # warm the JIT cache
    fast, slow = [], []
    for _ in range(rounds):
        fast.append(one(log, out, True))
        slow.append(one(log, out, False))
    os.remove(out)
    print(f"load average {os.getloadavg()[0]:.1f}; {rounds} interleaved rounds, replay {os.path.basename(log)}")
    print(f"exit after main returned: os._exit {statistics.median(fast):.3f} s (median; {min(fast):.3f}-{max(fast):.3f}), "
          f"normal interpreter exit {statistics.median(slow):.3f} s ({min(slow):.3f}-{max(slow):.3f})")


if __name__ == "__main__":
    main()
