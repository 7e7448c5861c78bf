"""Benchmark: `insgps replay` end to end (read the MCAP, run the estimators, write the .rrd) on
generated logs (tactical circle at 200 Hz), with ins + ekf-closed (+ ogg when registered): wall time
with a cold JIT cache (fresh NUMBA_CACHE_DIR: compile included) and warm, CPU time (user + system of
the replay process and its threads: on a loaded shared host the honest measure of the work, since
wall time there depends on the other processes), peak RSS, the per-estimator kernel time and the
phases from the summary; then time and memory per hour of log.

With ``--base DIR`` the warm runs are made ``--rounds`` times (default 3) alternating this checkout
and the one in DIR (``python -m insgps_cli.cli`` from there, each with a JIT cache of its own,
filled by a first run), and the medians and the ratios this / base are printed: a before/after in
one run on the same host load. ``--base DIR=PYTHON`` runs that checkout with its own interpreter
(its own venv, e.g. an old tree whose dependencies differ); ``--base`` may be given several times
(each base alternated with this checkout in every round; the host speed is printed before each
round). ``--estimators A,B`` replaces the estimator list (e.g. ekf-rts).

Usage: python bench/bench_replay.py [--base DIR[=PYTHON]]... [--rounds N] [--estimators A,B] [DURATION_S ...]
(default: 3600; e.g. 900 3600 14400 for scaling). Logs are generated once into $INSGPS_BENCH_DIR
(default: a temporary folder) and reused from there; $INSGPS_BENCH_JIT keeps the JIT caches (then the
"cold" run is cold only the first time).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _measure import host_speed, run_insgps  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

_WRAP = ("import resource, subprocess, sys, time; t0 = time.perf_counter(); "
         "p = subprocess.run(sys.argv[1:], capture_output=True, text=True); w = time.perf_counter() - t0; "
         "sys.stderr.write(p.stderr); r = resource.getrusage(resource.RUSAGE_CHILDREN); "
         "print(p.returncode, w, r.ru_utime + r.ru_stime, r.ru_maxrss)")


def run(args, env=None, cwd=None, python=None):
    """(wall [s], CPU [s], peak RSS [MB]) of one `insgps` command in a fresh wrapper process
    (``python``: the interpreter that runs it, default this one)."""
    p = subprocess.run([sys.executable, "-c", _WRAP, python or sys.executable, "-m", "insgps_cli.cli", *args],
                       capture_output=True, text=True, env={**os.environ, **(env or {})}, cwd=cwd)
    rc, wall, cpu, peak = p.stdout.split()
    if int(rc):
        sys.exit(f"failed: insgps {' '.join(args)}\n{p.stderr}")
    return float(wall), float(cpu), int(peak) / 1024.0


def _phases(sj):
    s = json.load(open(sj))
    kern = ", ".join(f"{e['estimator']} {e['wall_time_s']:.2f} s" for e in s["estimators"])
    ph = s.get("timing", {})
    return kern, ph


def main():
    args = sys.argv[1:]
    bases, rounds = [], 3
    while "--base" in args:
        i = args.index("--base")
        d, _, py = args[i + 1].partition("=")
        bases.append((os.path.abspath(d), py or None))
        del args[i:i + 2]
    base = bool(bases)
    if "--rounds" in args:
        i = args.index("--rounds")
        rounds = int(args[i + 1])
        del args[i:i + 2]
    from insgps_cli import estimators

    names = ["ins", "ekf-closed"] + (["ogg"] if "ogg" in estimators.names() else [])
    if "--estimators" in args:
        i = args.index("--estimators")
        names = args[i + 1].split(",")
        del args[i:i + 2]
    durs = [float(x) for x in args] or [3600.0]
    rate = 200.0
    print(f"machine: {os.cpu_count()} cores; logs: circle at {rate:g} Hz, tactical; estimators: {', '.join(names)}")
    print(f"host speed now: a pure-Python loop of 2e7 additions takes {host_speed():.2f} s; load average "
          f"{os.getloadavg()[0]:.1f} (compare runs by it; this shared host has varied by 3x; CPU times vary less "
          "with the load than wall times)")
    keep = os.environ.get("INSGPS_BENCH_DIR")
    tmp = tempfile.TemporaryDirectory()
    d = keep or tmp.name
    os.makedirs(d, exist_ok=True)
    rows = []
    est = [a for n in names for a in ("-e", n)]
    rrd, sj = os.path.join(tmp.name, "run.rrd"), os.path.join(tmp.name, "s.json")
    jit = os.environ.get("INSGPS_BENCH_JIT") or tmp.name      # JIT caches kept there between bench runs
    labels = ["base"] if len(bases) == 1 else [f"base:{os.path.basename(b)}" for b, _ in bases]
    checkouts = [("this", ROOT, None)] + [(lb, b, py) for lb, (b, py) in zip(labels, bases)]
    for lb, b, py in checkouts[1:]:
        print(f"{lb} = {b}" + (f" (run by {py})" if py else ""))
    caches = {lb: os.path.join(jit, "jit-this" if lb == "this" else "jit-" + lb.replace(":", "-"))
              for lb, _, _ in checkouts}
    for dur in durs:
        log = os.path.join(d, f"circle_{int(dur)}s_{int(rate)}hz.mcap")
        if not os.path.exists(log):
            w, m = run_insgps(["generate", "circle", "--duration", str(dur), "--imu-rate", str(rate), "-o", log])
            print(f"generate {dur:g} s: {w:.1f} s, peak RSS {m:.0f} MB, {os.path.getsize(log) / 1e6:.1f} MB")
        cmd = ["replay", log, *est, "-o", rrd, "--summary-json", sj, "--force", "--progress", "never"]
        res = {}
        for label, cwd, py in checkouts:
            cold = not os.path.exists(caches[label])
            w, c, m = run(cmd, env={"NUMBA_CACHE_DIR": caches[label]}, cwd=cwd, python=py)
            if cold:
                kern, ph = _phases(sj)
                print(f"{label}: replay {dur:g} s, cold JIT cache: {w:.1f} s wall, {c:.1f} s CPU, peak RSS {m:.0f} MB; "
                      f"estimators: {kern}")
        for r in range(rounds if base else 1):
            if base:
                print(f"round {r + 1}: host speed {host_speed():.2f} s (2e7 additions), load {os.getloadavg()[0]:.1f}")
            for label, cwd, py in checkouts:
                w, c, m = run(cmd, env={"NUMBA_CACHE_DIR": caches[label]}, cwd=cwd, python=py)
                kern, ph = _phases(sj)
                res.setdefault(label, []).append((w, c, m))
                phases = ", ".join(f"{k[:-2]} {v:.1f}" for k, v in ph.items() if v)
                print(f"{label}: replay {dur:g} s, warm JIT cache (round {r + 1}): {w:.1f} s wall, {c:.1f} s CPU, "
                      f"peak RSS {m:.0f} MB, .rrd {os.path.getsize(rrd) / 1e6:.1f} MB; estimators: {kern}; "
                      f"phases (wall) [s]: {phases}, start-up and the rest {w - sum(ph.values()):.1f}; "
                      f"load {os.getloadavg()[0]:.1f}")
        med = {k: tuple(statistics.median(x[i] for x in v) for i in range(3)) for k, v in res.items()}
        for k, (w, c, m) in med.items():
            print(f"{k}: median of {len(res[k])} warm runs: {w:.1f} s wall, {c:.1f} s CPU, peak RSS {m:.0f} MB")
        for lb in labels if base else []:
            (w1, c1, m1), (w0, c0, m0) = med["this"], med[lb]
            rw = statistics.median(a[0] / b[0] for a, b in zip(res["this"], res[lb]))
            print(f"this / {lb}: wall {w1 / w0:.2f}, CPU {c1 / c0:.2f}, peak RSS {m1 / m0:.2f} (ratio of the medians; "
                  f"median of the rounds' wall ratios {rw:.2f})")
        rows.append((dur, *med["this"]))
    if len(rows) > 1:
        print(f"{'log [h]':>8} {'wall [s]':>9} {'CPU [s]':>8} {'s per h':>8} {'peak RSS [MB]':>14} {'MB per h':>9}")
        for dur, w, c, m in rows:
            h = dur / 3600.0
            print(f"{h:8.2f} {w:9.1f} {c:8.1f} {w / h:8.1f} {m:14.0f} {m / h:9.0f}")


if __name__ == "__main__":
    main()
