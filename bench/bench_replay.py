"""Benchmark: `insgps replay` end to end (read the MCAP, run the estimators, write the .rrd) on
generated logs (tactical circle at 200 Hz), with ins + ekf-closed (+ ogg when registered): wall time
with a cold JIT cache (fresh NUMBA_CACHE_DIR: compile included) and warm, peak RSS, and the
per-estimator kernel time from the summary; then time and memory per hour of log.

Usage: python bench/bench_replay.py [DURATION_S ...]   (default: 3600; e.g. 900 3600 14400 for scaling)
Logs are generated once into $INSGPS_BENCH_DIR (default: a temporary folder) and reused from there.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _measure import host_speed, run_insgps as run  # noqa: E402


def main():
    durs = [float(x) for x in sys.argv[1:]] or [3600.0]
    rate = 200.0
    from insgps_cli import estimators

    names = ["ins", "ekf-closed"] + (["ogg"] if "ogg" in estimators.names() else [])
    print(f"machine: {os.cpu_count()} cores; logs: circle at {rate:g} Hz, tactical; estimators: {', '.join(names)}")
    print(f"host speed now: a pure-Python loop of 2e7 additions takes {host_speed():.2f} s (compare runs by it; "
          "this shared host has varied by 3x)")
    keep = os.environ.get("INSGPS_BENCH_DIR")
    tmp = tempfile.TemporaryDirectory()
    d = keep or tmp.name
    os.makedirs(d, exist_ok=True)
    rows = []
    for dur in durs:
        log = os.path.join(d, f"circle_{int(dur)}s_{int(rate)}hz.mcap")
        if not os.path.exists(log):
            w, m = run(["generate", "circle", "--duration", str(dur), "--imu-rate", str(rate), "-o", log])
            print(f"generate {dur:g} s: {w:.1f} s, peak RSS {m:.0f} MB, {os.path.getsize(log) / 1e6:.1f} MB")
        est = [a for n in names for a in ("-e", n)]
        rrd, sj = os.path.join(tmp.name, "run.rrd"), os.path.join(tmp.name, "s.json")
        res = {}
        with tempfile.TemporaryDirectory() as cache:
            for label, env in (("cold JIT cache", {"NUMBA_CACHE_DIR": cache}), ("warm JIT cache", {"NUMBA_CACHE_DIR": cache})):
                w, m = run(["replay", log, *est, "-o", rrd, "--summary-json", sj, "--force"], env=env)
                res[label] = (w, m)
                s = json.load(open(sj))
                kern = ", ".join(f"{e['estimator']} {e['wall_time_s']:.2f} s" for e in s["estimators"])
                ph = s.get("timing", {})
                phases = ", ".join(f"{k[:-2]} {v:.1f}" for k, v in ph.items() if v)
                rest = w - sum(ph.values())
                print(f"replay {dur:g} s, {label}: {w:.1f} s wall, peak RSS {m:.0f} MB, .rrd "
                      f"{os.path.getsize(rrd) / 1e6:.1f} MB; estimators: {kern}; phases [s]: {phases}, "
                      f"start-up and the rest {rest:.1f}")
        w, m = res["warm JIT cache"]
        rows.append((dur, w, m))
    if len(rows) > 1:
        print(f"{'log [h]':>8} {'wall [s]':>9} {'s per h':>8} {'peak RSS [MB]':>14} {'MB per h':>9}")
        for dur, w, m in rows:
            h = dur / 3600.0
            print(f"{h:8.2f} {w:9.1f} {w / h:8.1f} {m:14.0f} {m / h:9.0f}")


if __name__ == "__main__":
    main()
