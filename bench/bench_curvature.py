"""Benchmark (issue 20): [filter] curvature_consider, the second-order consider covariance of the reported
accelerometer-bias block (insgps_cli/estimators/curvature.py, docs/curvature.md), in Monte-Carlo campaigns.

On a steady turn an accelerometer-bias error perpendicular to the specific force trades against a
body-fixed tilt (unobservable); only |f + db| is observed, so along f the bias error carries the
second-order term |db_perp|^2 / (2 |f|) that the first-order filter neither models nor learns, and the
reported accelerometer-bias sigma is optimistic with a consumer IMU. The option adds the variance of the
dropped term (from the filter's own P) to the reported covariance; the solution is the same.

Each campaign is `insgps montecarlo`'s code (physical tuning from each run's sensor model, truth
initialisation with an initial error drawn from P0, seeds START+1 .. START+RUNS, 100 Hz, no
magnetometer), run twice in this process on the same seeds: the option off (the filter's P) and on.
Printed: the verdict, the time mean of the run-averaged NEES against its N-run band, the fraction of
epochs inside, the NIS (the same both ways: the filter's P), the NEES per block, and the runs with the
largest NEES (their attitude / accelerometer-bias / gyro-bias block means: the tail seeds).

Campaigns (``--only``): consumer = circle consumer 15 states (the issue's target); tactical = circle
tactical 15 states (must stay consistent); figure8 = figure8 tactical 27 states (must stay
consistent); rts = circle consumer and tactical with ekf-rts.

Usage: python bench/bench_curvature.py [--runs 20] [--start 0] [--only consumer,tactical,figure8,rts]
                                       [--markov] [--tail 5]
"""

from __future__ import annotations

import argparse
import os
import time

CAMPAIGNS = {
    "consumer": [("circle", "consumer", 15, "ekf-closed")],
    "tactical": [("circle", "tactical", 15, "ekf-closed")],
    "figure8": [("figure8", "tactical", 27, "ekf-closed")],
    "rts": [("circle", "consumer", 15, "ekf-rts"), ("circle", "tactical", 15, "ekf-rts")],
}


def campaign(scen, preset, states, estimator, runs, start, on, extra):
    from insgps_cli import montecarlo as mc
    from insgps_cli.sim.setup import build_generation

    setup = build_generation(scen, preset=preset, imu_rate=100.0, no_mag=True)
    spec = mc.CampaignSpec(setup=setup, estimators=(estimator,), base_seed=start + 1,
                           user_config={"filter": {"states": states, "curvature_consider": on, **extra}})
    mc.warm_jit(spec)
    t0 = time.perf_counter()
    res = mc.run_campaign(spec, runs, workers=1)
    wall = time.perf_counter() - t0
    s, _ = mc.aggregate(spec, res)
    return s["estimators"][0], res, wall


def _block_means(r, name):
    import numpy as np

    e = r["estimators"][name]
    return {b: float(np.mean(v)) for b, v in e["nees"].items()} if e.get("ok") and "nees" in e else {}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--start", type=int, default=0, help="first run index (seed = index + 1)")
    ap.add_argument("--only", default="consumer,tactical,figure8")
    ap.add_argument("--markov", action="store_true", help='[filter] bias_model = "markov"')
    ap.add_argument("--tail", type=int, default=5, help="runs with the largest NEES to list")
    a = ap.parse_args()
    extra = {"bias_model": "markov"} if a.markov else {}
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}; {a.runs} runs from seed "
          f"{a.start + 1}{', markov' if a.markov else ''}; [filter] curvature_consider off -> on, same seeds")
    for group in a.only.split(","):
        for scen, preset, states, est in CAMPAIGNS[group]:
            out = {}
            for on in (False, True):
                e, res, wall = campaign(scen, preset, states, est, a.runs, a.start, on, extra)
                out[on] = (e, res)
                tot = e["nees"]["total"]
                blocks = ", ".join(f"{b} {v['time_mean']:.2f}" for b, v in e["nees"].items() if b != "total")
                print(f"{scen} {preset} states={states} {est} consider={'on ' if on else 'off'}: "
                      f"{e['verdict'].upper()}  NEES {tot['time_mean']:.2f} (band [{tot['band'][0]:.2f}, "
                      f"{tot['band'][1]:.2f}] for N={tot['runs']}), {100 * tot['fraction_inside']:.0f}% inside "
                      f"({100 * tot['fraction_above']:.0f}% above, {100 * tot['fraction_below']:.0f}% below); "
                      f"NIS {e['nis']['time_mean']:.2f}; blocks {blocks}; {e['runs_ok']}/{a.runs} ok, {wall:.0f} s, "
                      f"load {os.getloadavg()[0]:.1f}")
                fb = e.get("final_bias_error", {})
                ba = [fb.get(c, {}) for c in ("ba_x", "ba_y", "ba_z")]
                if all(ba):
                    print("    final accel bias: RMS error / mean sigma " +
                          ", ".join(f"{c['rms_error']:.4g}/{c['mean_sigma']:.4g} {c['unit']}" for c in ba))
            if a.tail:
                e_off, r_off = out[False]
                _, r_on = out[True]
                by_seed = {r["seed"]: r for r in r_on}
                rows = sorted(((_block_means(r, est).get("total", float("nan")), r) for r in r_off),
                              key=lambda x: -x[0])[:a.tail]
                for tot, r in rows:
                    b0, b1 = _block_means(r, est), _block_means(by_seed[r["seed"]], est)
                    print(f"    seed {r['seed']}: NEES {tot:.1f} -> {b1.get('total', float('nan')):.1f}; "
                          + ", ".join(f"{b} {b0[b]:.1f} -> {b1[b]:.1f}" for b in b0 if b != "total"))


if __name__ == "__main__":
    main()
