"""Benchmark: `insgps replay` of this checkout against an earlier revision, in the same run.

Each version generates its own log (tactical circle at 200 Hz, so a file-format change counts
for what it is) and replays it with ins + ekf-closed (+ ogg when registered) to .rrd, warm JIT
cache; the runs are interleaved so that a change of the host's speed hits both alike. Prints the
wall time, peak RSS and phases of every run and the ratio of the medians.

Usage: python bench/bench_replay_vs.py REV [DURATION_S] [ROUNDS]   (default 3600 s, 3 rounds)
REV is any git revision of this repository (checked out into a temporary worktree).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
from _measure import host_speed, run_insgps  # noqa: E402


def _run(src: str, args: list[str]) -> tuple[float, float]:
    """Wall time [s] and peak RSS [MB] of `insgps ARGS` importing insgps_cli from ``src``."""
    return run_insgps(args, env={"PYTHONPATH": src}, cwd=src)


def main():
    if len(sys.argv) < 2:
        raise SystemExit(__doc__)
    rev = sys.argv[1]
    dur = float(sys.argv[2]) if len(sys.argv) > 2 else 3600.0
    rounds = int(sys.argv[3]) if len(sys.argv) > 3 else 3
    with tempfile.TemporaryDirectory() as tmp:
        old = os.path.join(tmp, "old")
        subprocess.run(["git", "-C", ROOT, "worktree", "add", "--detach", "-f", old, rev], check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            versions = {rev: old, "HEAD (this checkout)": ROOT}
            logs, sj = {}, os.path.join(tmp, "s.json")
            for name, src in versions.items():
                logs[name] = os.path.join(tmp, f"{len(logs)}.mcap")
                w, m = _run(src, ["generate", "circle", "--duration", str(dur), "--imu-rate", "200", "-o", logs[name]])
                print(f"{name}: generate {dur:g} s: {w:.1f} s, peak RSS {m:.0f} MB, "
                      f"{os.path.getsize(logs[name]) / 1e6:.0f} MB")
            from insgps_cli import estimators

            est = ["ins", "ekf-closed"] + (["ogg"] if "ogg" in estimators.names() else [])
            args = [a for n in est for a in ("-e", n)]
            for name, src in versions.items():       # warm each version's JIT cache
                _run(src, ["replay", logs[name], *args, "-o", os.path.join(tmp, "w.rrd"), "--force"])
            print(f"machine: {os.cpu_count()} cores; host speed: spin {host_speed():.2f} s; estimators {', '.join(est)}")
            walls = {n: [] for n in versions}
            for _ in range(rounds):
                for name, src in versions.items():
                    if os.path.exists(sj):
                        os.remove(sj)
                    w, m = _run(src, ["replay", logs[name], *args, "-o", os.path.join(tmp, "r.rrd"), "--force",
                                      "--summary-json", sj])
                    ph = json.load(open(sj)).get("timing", {}) if os.path.exists(sj) else {}
                    phases = ", ".join(f"{k[:-2]} {v:.1f}" for k, v in ph.items() if v)
                    walls[name].append(w)
                    print(f"  {name:22s} {w:6.1f} s  peak RSS {m:5.0f} MB  {phases}")
            print(f"host speed after: spin {host_speed():.2f} s")
            a, b = (statistics.median(walls[n]) for n in versions)
            print(f"median wall: {rev} {a:.1f} s, HEAD {b:.1f} s; ratio HEAD / {rev} = {b / a:.2f}")
        finally:
            subprocess.run(["git", "-C", ROOT, "worktree", "remove", "--force", old], check=False,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


if __name__ == "__main__":
    main()
