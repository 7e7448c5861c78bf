"""Benchmark (accuracy): `insgps allan`'s fit on generated 2 h static logs against the generator's
own noise parameters, over SEEDS seeds per case, and against the statistical limit of the data.

Per case, the ratio fitted / injected of the white noise (ARW, VRW) and of the Gauss–Markov σ behind
the bias instability (the [imu] key the generator and `insgps datasheet` use; the Allan peak is
0.6174 σ), for three estimators on the same logs (same run):

* ``curve``: the weighted fit of the Allan curve (allan.fit_noise_model: the estimator before the
  maximum-likelihood step; its white noise is every estimator's);
* ``ml``: the maximum-likelihood fit of the bin means (allan_ml.fit_ml, what `insgps allan` reports);
* ``oracle``: the same likelihood told the true structure (a GM, no random walk): the spread of the
  best fit that knows the noise model.

For each: the fraction of axes within 30 % with its binomial standard error √(p(1−p)/n) (the axes
are independent draws), the median ratio and the spread (standard deviation) of ln ratio with its
standard error s/√(2(n−1)); and the Cramér–Rao bound of that spread from 2 h of data
(allan_ml.fisher_information: exact covariance of 4 s bin means, σ² and Tc unknown, N known; 2 s
bins give the same to 3 digits), with the fraction within 30 % an unbiased estimator with that
spread (log-normal) would reach. Paired counts (``ml`` in and ``curve`` out / the reverse) compare
the two on the same axes. For every case also the random-walk PSD the filter carries for the bias
(K² + 2σ²/Tc of the fit against 2σ²/Tc injected: the square root of their ratio).

Cases: consumer preset (GM Tc = 300 s: 24 correlation times in 2 h), consumer with Tc = 60 s,
tactical (Tc = 3600 s: the peak at 6800 s is beyond the longest cluster of a 2 h log).

Usage: python bench/bench_allan.py [SEEDS [DURATION_S [CASE]]]   (default: 20 7200, all cases; CASE: a word
of the label, e.g. tactical)
"""

from __future__ import annotations

import math
import os
import sys
import tempfile
import time


def _norm_cdf(x):
    return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))


def main():
    import numpy as np

    from insgps_cli import allan, allan_ml
    from insgps_cli.sim.setup import build_generation

    seeds = int(sys.argv[1]) if len(sys.argv) > 1 else 20
    dur = float(sys.argv[2]) if len(sys.argv) > 2 else 7200.0
    only = sys.argv[3] if len(sys.argv) > 3 else ""
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}; {seeds} seeds x {dur:g} s static "
          "at 100 Hz per case", flush=True)
    lo, hi = math.log(0.7), math.log(1.3)
    with tempfile.TemporaryDirectory() as d:
        tc60 = os.path.join(d, "tc60.toml")
        with open(tc60, "w") as f:
            f.write('[imu]\npreset = "consumer"\n[imu.gyro]\nbias_tau = 60.0\n[imu.accel]\nbias_tau = 60.0\n')
        cases = [("consumer (Tc 300 s)", dict(preset="consumer")), ("consumer, Tc 60 s", dict(sensors_path=tc60)),
                 ("tactical (Tc 3600 s)", dict(preset="tactical"))]
        for label, kw in cases:
            if only and only not in label:
                continue
            st = build_generation("static", duration=dur, no_mag=True, **kw)
            wn, ratio, rwq, unres, wall = [], {"curve": [], "ml": [], "oracle": []}, {"curve": [], "ml": []}, 0, []
            bound = None
            for seed in range(1, seeds + 1):
                log = st.generate(seed)
                spec = log.meta["imu_error_spec"]
                t0 = time.perf_counter()
                res, notes = allan.analyse_log(log)
                wall.append(time.perf_counter() - t0)
                dth, dv = log.imu.increments()
                dth, dv, tau0, _ = allan.uniform_increments(np.asarray(log.imu.t, float), dth, dv)
                sv = allan.sheet_values(res)
                wn += list(np.array(sv["gyro"]["arw"]) / spec["gyro_arw"])
                wn += list(np.array(sv["accel"]["vrw"]) / spec["accel_vrw"])
                unres += sum(f.coef[2] > 0 and not f.gm_resolved for f in res.gyro_fit + res.accel_fit)
                for sensor, inc, fits, curve, adev, sg, tc in (
                        ("gyro", dth, res.gyro_fit, res.gyro_curve_fit, res.gyro_adev,
                         spec["gyro_bias_instability"] * allan.DEG_H, spec["gyro_bias_tau"]),
                        ("accel", dv, res.accel_fit, res.accel_curve_fit, res.accel_adev,
                         spec["accel_bias_instability"] * allan.MG, spec["accel_bias_tau"])):
                    if bound is None or sensor not in bound:
                        n2 = fits[0].coef[1]
                        fim = allan_ml.fisher_information(dur, 4.0, n2, 0.0, sg ** 2, tc, params=("s2", "tc"))
                        bound = {**(bound or {}), sensor: 0.5 * math.sqrt(np.linalg.inv(fim)[0, 0])}
                    for i in range(3):
                        orc = allan_ml.fit_ml(inc[:, i], tau0, curve[i], res.tau, adev[:, i] ** 2, res.edf,
                                              structures=[(True, False)])
                        for name, f in (("curve", curve[i]), ("ml", fits[i]), ("oracle", orc)):
                            ratio[name].append(f.gm_sigma / sg)
                        for name, f in (("curve", curve[i]), ("ml", fits[i])):
                            # what a filter carries for the bias: a random walk of PSD K^2 + 2 sigma^2 / Tc
                            q = f.coef[3] + (2.0 * f.coef[2] / f.tc if f.coef[2] > 0 else 0.0)
                            rwq[name].append(math.sqrt(q / (2.0 * sg ** 2 / tc)))
                print(f"  {label} seed {seed}: " + ", ".join(f"{k} {np.round(v[-6:], 2).tolist()}" for k, v in
                                                           ratio.items()), flush=True)
            wn = np.array(wn)
            n = len(ratio["ml"])
            print(f"{label}: white noise ratio {wn.min():.3f}..{wn.max():.3f} (within 10 %: {np.mean(abs(wn - 1) < 0.1):.0%}); "
                  f"a GM peak beyond the log on {unres} of {n} axes; analysis {np.median(wall):.2f} s per log (median)")
            inside = {}
            for name, r in ratio.items():
                r = np.array(r)
                lr = np.log(np.where(r > 0, r, 1e-3))
                p = float(np.mean((lr > lo) & (lr < hi)))
                inside[name] = (lr > lo) & (lr < hi)
                s = float(np.std(lr, ddof=1))
                print(f"  GM sigma, {name:6s}: within 30 % {p:.1%} +- {math.sqrt(max(p * (1 - p), 0.25 / n) / n):.1%} "
                      f"(of {n} axes), median ratio {np.median(r):.3f}, {r.min():.2f}..{r.max():.2f}, std of ln ratio "
                      f"{s:.3f} +- {s / math.sqrt(2 * (n - 1)):.3f}, mean {np.mean(lr):+.3f}"
                      + (f"; RW PSD sqrt ratio median {np.median(rwq[name]):.2f}" if name in rwq else ""))
            for sensor, b in bound.items():
                pf = _norm_cdf(hi / b) - _norm_cdf(lo / b)
                print(f"  Cramer-Rao bound ({sensor}): std of ln sigma >= {b:.3f} -> an unbiased efficient estimator "
                      f"within 30 % on {pf:.1%} of axes")
            a, b = inside["ml"], inside["curve"]
            print(f"  paired: ml within and curve not on {int(np.sum(a & ~b))} axes, curve within and ml not on "
                  f"{int(np.sum(b & ~a))}", flush=True)


if __name__ == "__main__":
    main()
