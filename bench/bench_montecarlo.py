"""Benchmark: a Monte-Carlo campaign of RUNS runs of a DURATION-s tactical circle at 100 Hz (generate,
ekf-closed and ekf-open, statistics), on the local process pool and on an embedded Dask LocalCluster,
both with WORKERS processes (default: the number of cores). Prints the wall time of each executor
(JIT warm-up and, for Dask, the cluster start included in the total, shown apart), the in-process
time of one run, the machine's load average before and after (the machine may be shared), and checks
that both executors gave identical results.

Usage: python bench/bench_montecarlo.py [RUNS [DURATION_S [WORKERS]]]   (default: 100 600)
"""

from __future__ import annotations

import os
import sys
import time


def main():
    import numpy as np

    from insgps_cli import montecarlo as mc
    from insgps_cli.sim.setup import build_generation

    runs = int(sys.argv[1]) if len(sys.argv) > 1 else 100
    dur = float(sys.argv[2]) if len(sys.argv) > 2 else 600.0
    workers = int(sys.argv[3]) if len(sys.argv) > 3 else (os.cpu_count() or 1)
    setup = build_generation("circle", preset="tactical", duration=dur, imu_rate=100.0, no_mag=True)
    spec = mc.CampaignSpec(setup=setup, estimators=("ekf-closed", "ekf-open"), base_seed=1)
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} (1 min) before; campaign: "
          f"{runs} runs x {dur:g} s tactical circle at 100 Hz, ekf-closed + ekf-open, {workers} workers")
    t0 = time.perf_counter()
    mc.warm_jit(spec)
    print(f"JIT warm-up (numba cache load or compile): {time.perf_counter() - t0:.1f} s")
    t0 = time.perf_counter()
    one = mc.run_one(spec, 0)
    print(f"one run in this process: {time.perf_counter() - t0:.2f} s")
    out = {}
    for label, kw in (("process pool", {}), ("dask LocalCluster", {"scheduler": "local"})):
        info = {}
        t0 = time.perf_counter()
        res = mc.run_campaign(spec, runs, workers=workers, info=info, **kw)
        wall = time.perf_counter() - t0
        out[label] = res
        ok = sum(all(e.get("ok") for e in r["estimators"].values()) for r in res)
        per = np.nanmean([r["wall_s"] for r in res])
        print(f"{label:>18}: {wall:7.1f} s wall for {runs} runs ({runs / wall:.2f} runs/s; executor '{info['executor']}', "
              f"runs {info['run_s']:.1f} s incl. start-up, warm-up {info['warm_s']:.1f} s); mean in-worker run "
              f"{per:.2f} s; {ok}/{runs} runs ok; load average now {os.getloadavg()[0]:.2f}")
    a, b = (mc.aggregate(spec, r)[0] for r in out.values())
    same = all(np.array_equal(x["estimators"][n]["err"], y["estimators"][n]["err"], equal_nan=True)
               for x, y in zip(*out.values()) for n in spec.estimators if x["estimators"][n].get("ok"))
    print(f"identical per-run series on both executors: {same}; ekf-closed NEES time mean "
          f"{a['estimators'][0]['nees']['total']['time_mean']:.3f} / {b['estimators'][0]['nees']['total']['time_mean']:.3f}"
          f"; verdicts {[e['verdict'] for e in a['estimators']]}")
    del one


if __name__ == "__main__":      # the Dask workers and spawned pool workers import this file
    main()
