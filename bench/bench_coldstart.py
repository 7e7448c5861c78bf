"""Benchmark: the first replay after a fresh install. The README's main job (`insgps generate circle
-o circle.mcap`, then `insgps replay circle.mcap -o circle.rrd`: the full tactical circle, ekf-closed +
ins) is replayed with an empty NUMBA_CACHE_DIR (cold: every kernel compiled) and again with the cache
that run filled (warm); each figure is the wall time of a fresh `python -m insgps_cli.cli` process.
Prints every run, the medians, their ratio (issue 17 asks cold <= 2x warm or 15 s) and host_speed
before and after (this shared host varies by up to 3x: compare runs by it). It also reports whether
the one-line compile notice appeared on stderr (it should on every cold run and never on a warm one).

Usage: python bench/bench_coldstart.py [ROUNDS=2] [--tree DIR]
  --tree DIR  run the code of another checkout (``python -m`` imports insgps_cli from DIR first),
              e.g. an export of an older commit for a before/after comparison.
The log is generated once into $INSGPS_BENCH_DIR (default: a temporary folder) and reused from there.
"""

from __future__ import annotations

import os
import statistics
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _measure import host_speed, run_insgps as run  # noqa: E402

NOTICE = "compiling the numba kernels"     # the start of the replay's one-line compile notice


def main(argv):
    tree = None
    if "--tree" in argv:
        i = argv.index("--tree")
        tree = os.path.abspath(argv[i + 1])
        argv = argv[:i] + argv[i + 2:]
    rounds = int(argv[0]) if argv else 2
    hs0 = host_speed()
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}; code: {tree or 'as installed'}")
    print(f"host speed at start: a pure-Python loop of 2e7 additions takes {hs0:.2f} s")
    keep = os.environ.get("INSGPS_BENCH_DIR")
    tmp = tempfile.TemporaryDirectory()
    d = keep or tmp.name
    os.makedirs(d, exist_ok=True)
    log = os.path.join(d, "circle.mcap")
    if not os.path.exists(log):
        w, m = run(["generate", "circle", "-o", log], cwd=tree)
        print(f"insgps generate circle: {w:.1f} s, peak RSS {m:.0f} MB")
    rrd = os.path.join(tmp.name, "circle.rrd")
    cold, warm = [], []
    for r in range(rounds):
        with tempfile.TemporaryDirectory(prefix="numba-cold-") as cache:
            for label, acc in (("cold", cold), ("warm", warm)):
                w, m, err = run(["replay", log, "-o", rrd, "--force"], env={"NUMBA_CACHE_DIR": cache},
                                cwd=tree, stderr=True)
                acc.append(w)
                said = [ln for ln in err.splitlines() if NOTICE in ln]
                print(f"round {r + 1} {label}: {w:.1f} s wall, peak RSS {m:.0f} MB; compile notice: "
                      f"{said[0].strip() if said else 'none'}" + (f" ({len(said)} lines)" if len(said) > 1 else ""))
    hs1 = host_speed()
    c, w = statistics.median(cold), statistics.median(warm)
    print(f"host speed at end: {hs1:.2f} s")
    print(f"first replay of the README example: cold {c:.1f} s, warm {w:.1f} s (medians of {rounds}), "
          f"cold/warm {c / w:.2f}x; host_speed {hs0:.2f} -> {hs1:.2f} s")


if __name__ == "__main__":
    main(sys.argv[1:])
