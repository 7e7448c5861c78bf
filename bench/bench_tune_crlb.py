"""Benchmark (identifiability): can `insgps tune` recover the tactical preset's bias instability
within a factor 2 from 600 s? The Cramér–Rao bound of its parameter, two ways.

tune carries the bias instability as a random walk and tunes its log-scale θ = ln(q / q_true), q the
random-walk strength (the generator's Gauss–Markov σ = 1 deg/h, Tc = 3600 s for the gyro, 0.05 mg
for the accelerometer, as √(2σ²/Tc); at a known Tc, ln q = ln σ + const). Any unbiased estimator of θ
has a standard deviation of at least 1/√I(θ), I the Fisher information; "within a factor 2" for 95 %
of logs needs that to be below ln 2 / 1.96 = 0.354 (an efficient, unbiased, normal estimate lands
within a factor 2 with probability 2Φ(ln 2 / s) − 1).

A. **From the IMU errors themselves** (allan_ml.fisher_information: exact covariance of bin means of
   the white noise + GM + turn-on bias the generator injects; N and the turn-on σ known, Tc known
   or not). This bounds every
   method on any data of that duration: the GNSS fixes are the trajectory plus noise independent of
   θ, so knowing the true trajectory (which makes the IMU errors observed directly; a constant bias,
   scale factor and misalignment are then regressors on known inputs, which only lower the
   information) can only add information: I(θ; IMU, GNSS) ≤ I(θ; IMU errors). Printed against the
   log's duration, with the duration at which the bound reaches 0.354.

B. **From tune's own criterion**: −2 ln L of the innovations (tune.innovation_neg2_loglik over the
   closed-loop 15-state filter run as tune runs it), on generated tactical logs, at the generator's
   values of every tuned scale (the base tuning as bench_tune.py's: the default preset with the
   data sheet's turn-on biases) and θ of one bias random walk at 0, ±ln 2 / 2, ±ln 2: a parabola
   per seed gives the observed information c = ½ ∂²(−2 ln L)/∂θ² and the score −½ ∂(−2 ln L)/∂θ;
   their mean and variance over the seeds both estimate I(θ) (the other scales held at the truth:
   the conditional information, an upper bound on what tune has when it tunes all six).

Usage: python bench/bench_tune_crlb.py [SEEDS] [--durations 600,1800] [--scenarios circle,figure8]
                                       [--no-filter]
"""

from __future__ import annotations

import math
import os
import sys
import time

LN2 = math.log(2.0)
TARGET = LN2 / 1.959963984540054


def _norm_cdf(x):
    return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))


def p_factor2(s):
    """Probability that a normal, unbiased estimate of ln q with std ``s`` lies within ln 2 of the truth."""
    return 2.0 * _norm_cdf(LN2 / s) - 1.0 if s > 0 and math.isfinite(s) else 0.0


def imu_bound(n_white, sigma, tc, duration, t_bin=None, level_var=0.0):
    """(std of ln q with Tc known, std of ln q with Tc unknown, std of ln σ with Tc unknown) from
    ``duration`` s of direct IMU errors (N known), q = √(2σ²/Tc) the random-walk strength; the
    errors also hold a random constant of variance ``level_var`` (the turn-on bias)."""
    import numpy as np

    from insgps_cli import allan_ml

    t_bin = t_bin or max(0.5, duration / 1200.0)
    fim = allan_ml.fisher_information(duration, t_bin, n_white ** 2, 0.0, sigma ** 2, tc, params=("s2", "tc"),
                                      level_var=level_var)
    cov = np.linalg.inv(fim)
    g = np.array([0.5, -0.5])            # ln q = ½ ln σ² − ½ ln Tc + const
    return 0.5 / math.sqrt(fim[0, 0]), math.sqrt(float(g @ cov @ g)), 0.5 * math.sqrt(float(cov[0, 0]))


def part_a():
    from insgps_cli.allan import DEG_H, MG
    from insgps_cli.sim.sensors import get_preset

    sp = get_preset("tactical")
    sensors = {"gyro": (sp.gyro_arw * math.pi / 180.0 / 60.0, sp.gyro_bias_instability * DEG_H, sp.gyro_bias_tau,
                        (sp.gyro_turn_on_bias * DEG_H) ** 2),
               "accel": (sp.accel_vrw / 60.0, sp.accel_bias_instability * MG, sp.accel_bias_tau,
                         (sp.accel_turn_on_bias * MG) ** 2)}
    print("A. Cramer-Rao bound from the IMU errors observed directly (tactical preset: gyro ARW "
          f"{sp.gyro_arw} deg/sqrt(h), GM {sp.gyro_bias_instability} deg/h, Tc {sp.gyro_bias_tau:g} s; accel VRW "
          f"{sp.accel_vrw} m/s/sqrt(h), GM {sp.accel_bias_instability} mg, Tc {sp.accel_bias_tau:g} s; the turn-on biases "
          f"{sp.gyro_turn_on_bias} deg/h, {sp.accel_turn_on_bias} mg as random constants, as generated)", flush=True)
    durs = [300, 600, 1200, 1800, 3600, 7200, 14400, 28800, 57600]
    for name, (nw, sg, tc, lv) in sensors.items():
        t0 = time.perf_counter()
        a = imu_bound(nw, sg, tc, 600.0, 0.5, lv)
        a2 = imu_bound(nw, sg, tc, 600.0, 0.25, lv)
        a0 = imu_bound(nw, sg, tc, 600.0, 0.5, 0.0)
        print(f"  {name}, 600 s, a known zero turn-on bias instead (the GM's level then informs): std ln q >= "
              f"{a0[0]:.3f} (Tc known)", flush=True)
        print(f"  {name}, 600 s, bins 0.5 s / 0.25 s (convergence): std ln q >= {a[0]:.3f} / {a2[0]:.3f} (Tc known), "
              f"{a[1]:.3f} / {a2[1]:.3f} (Tc unknown)  [{time.perf_counter() - t0:.0f} s]", flush=True)
        rows = []
        for d in durs:
            a = imu_bound(nw, sg, tc, float(d), None, lv)
            rows.append((d, *a))
            print(f"  {name} {d:6d} s: std ln q >= {a[0]:.3f} (Tc known; P(within x2) <= {p_factor2(a[0]):.1%}), "
                  f"{a[1]:.3f} (Tc unknown; {p_factor2(a[1]):.1%}); std ln sigma_GM >= {a[2]:.3f} (Tc unknown; "
                  f"{p_factor2(a[2]):.1%})", flush=True)
        for k, what in ((1, "q, Tc known"), (2, "q, Tc unknown"), (3, "sigma_GM, Tc unknown")):
            need = None
            for r0, r1 in zip(rows, rows[1:]):
                if r0[k] > TARGET >= r1[k]:      # interpolate in log-log
                    f = math.log(r0[k] / TARGET) / math.log(r0[k] / r1[k])
                    need = r0[0] * (r1[0] / r0[0]) ** f
                    break
            print(f"  {name}: the bound reaches {TARGET:.3f} (95 % within a factor 2) at "
                  + (f"~{need:.0f} s ({what})" if need else f"no duration up to {durs[-1]} s ({what})"), flush=True)


def part_b(seeds, durations, scenarios):
    import numpy as np

    from insgps_cli import config as cfgmod
    from insgps_cli import tune
    from insgps_cli.estimators.ekf import run_filter
    from insgps_cli.estimators.init import initial_state
    from insgps_cli.sim.generate import physical_tuning
    from insgps_cli.sim.setup import build_generation

    steps = np.array([-LN2, -LN2 / 2, 0.0, LN2 / 2, LN2])
    print("B. Fisher information of tune's criterion (innovation -2 ln L of the closed-loop 15-state filter) at the "
          f"generator's values, theta = {', '.join(f'{s:+.3f}' for s in steps)}, {seeds} seeds", flush=True)
    for dur in durations:
        for scen in scenarios:
            st = build_generation(scen, preset="tactical", duration=float(dur), no_mag=True)
            obs = {"gyro_bias_rw": [], "accel_bias_rw": []}
            score = {k: [] for k in obs}
            t_start = time.perf_counter()
            for seed in range(1, seeds + 1):
                log = st.generate(seed)
                phys = physical_tuning(log.meta, log.imu)
                user = {"imu": {k: phys["imu"][k] for k in ("gyro_turn_on_bias", "accel_turn_on_bias")}}
                base = cfgmod.resolve("default", user, None, phys)[0]
                gs = log.meta["gps_spec"]
                truth = {"arw": phys["imu"]["arw"], "vrw": phys["imu"]["vrw"],
                         "gyro_bias_rw": tune._rw_from(phys["imu"], "gyro").tolist(),
                         "accel_bias_rw": tune._rw_from(phys["imu"], "accel").tolist()}

                def neg2ll(key, th):
                    doc = {k: dict(v) for k, v in base.items()}
                    imu = {"arw": truth["arw"], "vrw": truth["vrw"], "gyro_bias_instability": 0.0,
                           "gyro_bias_tau": math.inf, "accel_bias_instability": 0.0, "accel_bias_tau": math.inf,
                           "gyro_bias_rw": truth["gyro_bias_rw"], "accel_bias_rw": truth["accel_bias_rw"]}
                    imu[key] = (np.asarray(truth[key]) * math.exp(th)).tolist()
                    doc["imu"].update(imu)
                    for k in ("gyro_psd", "accel_psd", "gyro_bias_psd", "accel_bias_psd"):
                        doc["imu"].pop(k, None)
                    doc["gps"].update({"sigma_pos": list(gs["sigma_pos"]), "sigma_vel": list(gs["sigma_vel"]),
                                       "use_receiver_covariance": False})
                    cfg = cfgmod.to_si(doc)
                    res = run_filter(log, cfg, initial_state(log, cfg, None), "closed", "tune")
                    return tune.innovation_neg2_loglik(res.innovations)[0]

                center = None
                line = []
                for key in obs:
                    vals = []
                    for s in steps:
                        if s == 0.0 and center is not None:
                            vals.append(center)
                            continue
                        vals.append(neg2ll(key, float(s)))
                        if s == 0.0:
                            center = vals[-1]
                    c2, c1, _ = np.polyfit(steps, np.array(vals), 2)   # -2 ln L ~ c2 th^2 + c1 th + c0
                    obs[key].append(c2)                 # observed information: 1/2 d2(-2 ln L)/dth2
                    score[key].append(-0.5 * c1)
                    line.append(f"{key} -2lnL-min {', '.join(f'{v - min(vals):.2f}' for v in vals)} "
                                f"(info {c2:.2f}, score {-0.5 * c1:+.2f})")
                print(f"  {scen} {dur:g} s seed {seed}: " + "; ".join(line), flush=True)
            print(f"  {scen} {dur:g} s ({seeds} seeds, {time.perf_counter() - t_start:.0f} s):", flush=True)
            for key in obs:
                o, sc = np.array(obs[key]), np.array(score[key])
                info = float(np.mean(o))
                se = float(np.std(o, ddof=1) / math.sqrt(len(o))) if len(o) > 1 else math.nan
                vs = float(np.mean(sc ** 2)) if len(sc) else math.nan     # E[score^2] at the truth
                s = 1.0 / math.sqrt(info) if info > 0 else math.inf
                print(f"    {key}: Fisher information {info:.2f} +- {se:.2f} (mean observed), E[score^2] {vs:.2f} -> "
                      f"std of theta >= {s:.3f} (target {TARGET:.3f}); an efficient unbiased estimate within a factor 2 "
                      f"with probability <= {p_factor2(s):.1%}", flush=True)


def main():
    args = sys.argv[1:]
    seeds = int(args[0]) if args and args[0].isdigit() else 8
    durs = [float(x) for x in args[args.index("--durations") + 1].split(",")] if "--durations" in args else [600.0]
    scen = args[args.index("--scenarios") + 1].split(",") if "--scenarios" in args else ["circle", "figure8"]
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}", flush=True)
    part_a()
    if "--no-filter" not in args:
        part_b(seeds, durs, scen)


if __name__ == "__main__":
    main()
