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

``--mode``: instead of the campaigns, where the excess of the tail seeds lies (circle consumer, 15
states, ekf-closed, option off; seeds START+1 .. START+RUNS): per seed the NEES of the accelerometer-bias
error perpendicular to f (the steady turn's unobservable tilt / bias mode, 2 dof) at the first fix (the
P0 draw) and its time mean, the attitude / gyro-bias / total NEES, their correlations over the seeds, the
means per half of the seed range, and for the seeds with the largest mode NEES the late-run error along
f against the curvature |db_perp|^2 / (2 |f|) predicted from their true perpendicular error.

Usage: python bench/bench_curvature.py [--runs 20] [--start 0] [--only consumer,tactical,figure8,rts]
                                       [--markov] [--tail 5] [--mode]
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


def mode_run(setup, spec, seed):
    """(first-fix mode NEES, its time mean, att, bg, total NEES time means, late-half mean |db_perp| [m/s^2],
    late-half mean error along f [m/s^2], |f| [m/s^2]) of one seed."""
    import numpy as np

    from insgps_cli import estimators as est
    from insgps_cli import metrics
    from insgps_cli import montecarlo as mc
    from insgps_cli.estimators.init import initial_state, perturb_initial_state

    log = setup.generate(seed)
    cfg, _, _ = mc.resolve_config(spec, log)
    init = perturb_initial_state(initial_state(log, cfg, "truth"), seed)
    res = est.get("ekf-closed")(log, cfg, init, "ekf-closed")
    t, _, e, P = metrics.state_errors(metrics.error_series(res, log.truth), res, full_p=True)
    P = P[:, :15, :15]
    kr = np.searchsorted(res.t, t - 1e-9)
    _, dv = log.imu.increments()
    dv = dv[int(np.searchsorted(log.imu.t, init.t - 1e-9)):]
    perp, perp_err, along, fmag, perp_sig = (np.empty(len(t)) for _ in range(5))
    for j in range(len(t)):
        k = kr[j]
        lo = max(k - 50, 1)          # the compensated specific force over the last 0.5 s
        fb = dv[lo:k + 1].sum(axis=0) / (res.t[k] - res.t[lo - 1]) - res.bias_accel[k]
        fmag[j] = np.linalg.norm(fb)
        u = fb / fmag[j]
        e1 = np.cross(u, [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        B = np.stack([e1, np.cross(u, e1)])
        d = B @ e[j, 9:12]
        Pb = B @ P[j, 9:12, 9:12] @ B.T
        perp[j] = d @ np.linalg.solve(Pb, d)
        perp_err[j], perp_sig[j] = np.linalg.norm(d), np.sqrt(np.trace(Pb))
        along[j] = u @ e[j, 9:12]

    def nees(sl):
        return float(np.mean(np.einsum("ni,ni->n", e[:, sl], np.linalg.solve(P[:, sl, sl], e[:, sl, None])[..., 0])))

    h = len(t) // 2
    return (perp[0], perp.mean(), nees(slice(6, 9)), nees(slice(12, 15)), nees(slice(0, 15)),
            perp_err[h:].mean(), along[h:].mean(), fmag[h:].mean(), perp_err[0], perp_err[-1], perp_sig[0],
            perp_sig[-1], perp[-1])


def with_imu(setup, overrides):
    """The setup with [imu] generator overrides ``KEY=VALUE,...`` (sim.sensors.ImuErrorSpec fields; the
    physical tuning follows the log's sensor model, so the filter's tuning follows them)."""
    import dataclasses

    kw = {}
    for item in filter(None, (overrides or "").split(",")):
        k, v = item.split("=")
        kw[k.strip()] = float(v)
    return dataclasses.replace(setup, imu_spec=dataclasses.replace(setup.imu_spec, **kw)) if kw else setup


def mode_analysis(runs, start, tail, imu=None):
    import numpy as np

    from insgps_cli import montecarlo as mc
    from insgps_cli.sim.setup import build_generation

    setup = with_imu(build_generation("circle", preset="consumer", imu_rate=100.0, no_mag=True), imu)
    spec = mc.CampaignSpec(setup=setup, estimators=("ekf-closed",), base_seed=1, user_config={"filter": {"states": 15}})
    t0 = time.perf_counter()
    seeds = np.arange(start + 1, start + runs + 1)
    R = np.array([mode_run(setup, spec, int(s)) for s in seeds])
    print(f"circle consumer ekf-closed, seeds {seeds[0]}-{seeds[-1]}, {time.perf_counter() - t0:.0f} s, load "
          f"{os.getloadavg()[0]:.1f}{', imu ' + imu if imu else ''}: the accelerometer-bias error perpendicular to f "
          "(the tilt / bias mode, 2 dof)")
    mg, ug = 9.80665e-3, 9.80665e-6
    if runs < 4:
        tail = runs
    else:
        _mode_halves(R, seeds, runs)
    for i in np.argsort(-R[:, 1])[:tail]:
        r = R[i]
        print(f"    seed {seeds[i]}: mode NEES {r[0]:.1f} at the first fix, {r[1]:.1f} mean, {r[12]:.1f} at the end "
              f"(|db_perp| {r[8] / mg:.1f} -> {r[9] / mg:.1f} mg, sigma {r[10] / mg:.2f} -> {r[11] / mg:.2f} mg); "
              f"attitude {r[2]:.1f}, gyro bias {r[3]:.1f}, total {r[4]:.1f}; late |db_perp| {r[5] / mg:.1f} mg -> "
              f"curvature {r[5] ** 2 / (2 * r[7]) / ug:.0f} ug predicted, error along f {r[6] / ug:.0f} ug")


def _mode_halves(R, seeds, runs):
    import numpy as np

    c = np.corrcoef(R[:, :5].T)
    print(f"  correlation over seeds: mode NEES at the first fix vs its time mean {c[0, 1]:.3f}; mode vs attitude "
          f"{c[1, 2]:.3f}, vs gyro bias {c[1, 3]:.3f}, vs total {c[1, 4]:.3f}")
    half = runs // 2
    for a, b in ((0, half), (half, runs)):
        m = slice(a, b)
        big = R[m, 1] > 6
        line = (f"  seeds {seeds[a]}-{seeds[b - 1]}: mode NEES at the first fix {R[m, 0].mean():.2f}/2, time mean "
                f"{R[m, 1].mean():.2f}/2; attitude {R[m, 2].mean():.2f}, gyro bias {R[m, 3].mean():.2f}, total "
                f"{R[m, 4].mean():.2f}; {int(big.sum())} seeds with mode NEES > 6")
        if big.any() and not big.all():
            line += (f" (attitude {R[m, 2][big].mean():.2f}, total {R[m, 4][big].mean():.2f}); the others: attitude "
                     f"{R[m, 2][~big].mean():.2f}, gyro bias {R[m, 3][~big].mean():.2f}, total {R[m, 4][~big].mean():.2f}")
        print(line)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--start", type=int, default=0, help="first run index (seed = index + 1)")
    ap.add_argument("--only", default="consumer,tactical,figure8")
    ap.add_argument("--markov", action="store_true", help='[filter] bias_model = "markov"')
    ap.add_argument("--tail", type=int, default=5, help="runs with the largest NEES to list")
    ap.add_argument("--mode", action="store_true", help="the tail seeds' steady-turn mode analysis (see above)")
    ap.add_argument("--imu", default="", help="--mode: generator overrides KEY=VALUE,... (sim.sensors.ImuErrorSpec), "
                    "e.g. gyro_bias_instability=0,accel_bias_instability=0")
    a = ap.parse_args()
    if a.mode:
        mode_analysis(a.runs, a.start, a.tail, a.imu)
        return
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
