"""Benchmark (accuracy): `insgps allan`'s fit on generated 2 h static logs against the generator's
own noise parameters, over SEEDS seeds per case. Prints per case the ratio fitted / injected of the
white noise (ARW, VRW), of the Gauss–Markov σ behind the bias instability (the [imu] key the
generator and `insgps datasheet` use; the Allan peak is 0.6174 σ) and the fraction of axes within
10 % / 30 %, with the wall time of the analysis (generation apart).

Cases: consumer preset (GM Tc = 300 s: 24 correlation times in 2 h, so one realisation's GM σ
spreads by ~15 % per axis on its own), consumer with Tc = 60 s, tactical (Tc = 3600 s: the peak at
6800 s is beyond the longest cluster of a 2 h log; only 2σ²/Tc is measurable and the fit says so);
for every case also the random-walk PSD the filter carries for the bias (K² + 2σ²/Tc of the fit
against 2σ²/Tc injected: the square root of their ratio).

Usage: python bench/bench_allan.py [SEEDS [DURATION_S [CASE]]]   (default: 5 7200, all cases; CASE: a word of
the label, e.g. tactical)
"""

from __future__ import annotations

import os
import sys
import tempfile
import time


def main():
    import numpy as np

    from insgps_cli import allan
    from insgps_cli.datasheet import gm_peak
    from insgps_cli.sim.setup import build_generation

    seeds = int(sys.argv[1]) if len(sys.argv) > 1 else 5
    dur = float(sys.argv[2]) if len(sys.argv) > 2 else 7200.0
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}; {seeds} seeds x {dur:g} s static "
          "at 100 Hz per case")
    peak = gm_peak()[1]
    with tempfile.TemporaryDirectory() as d:
        tc60 = os.path.join(d, "tc60.toml")
        with open(tc60, "w") as f:
            f.write('[imu]\npreset = "consumer"\n[imu.gyro]\nbias_tau = 60.0\n[imu.accel]\nbias_tau = 60.0\n')
        cases = [("consumer (Tc 300 s)", dict(preset="consumer")), ("consumer, Tc 60 s", dict(sensors_path=tc60)),
                 ("tactical (Tc 3600 s)", dict(preset="tactical"))]
        only = sys.argv[3] if len(sys.argv) > 3 else ""
        for label, kw in cases:
            if only and only not in label:
                continue
            st = build_generation("static", duration=dur, no_mag=True, **kw)
            wn, gm, rwq, unres, wall = [], [], [], 0, []
            for seed in range(1, seeds + 1):
                log = st.generate(seed)
                spec = log.meta["imu_error_spec"]
                t0 = time.perf_counter()
                res, notes = allan.analyse_log(log)
                wall.append(time.perf_counter() - t0)
                sv = allan.sheet_values(res)
                wn += list(np.array(sv["gyro"]["arw"]) / spec["gyro_arw"])
                wn += list(np.array(sv["accel"]["vrw"]) / spec["accel_vrw"])
                gm += list(np.array(sv["gyro"]["bias_instability"]) / peak / spec["gyro_bias_instability"])
                gm += list(np.array(sv["accel"]["bias_instability"]) / peak / spec["accel_bias_instability"])
                unres += sum(f.coef[2] > 0 and not f.gm_resolved for f in res.gyro_fit + res.accel_fit)
                # what a filter carries for the bias: a random walk of PSD K^2 + 2 sigma^2 / Tc
                for fits, sg, tc in ((res.gyro_fit, spec["gyro_bias_instability"] * allan.DEG_H, spec["gyro_bias_tau"]),
                                     (res.accel_fit, spec["accel_bias_instability"] * allan.MG, spec["accel_bias_tau"])):
                    for f in fits:
                        q = f.coef[3] + (2.0 * f.coef[2] / f.tc if f.coef[2] > 0 else 0.0)
                        rwq.append(np.sqrt(q / (2.0 * sg ** 2 / tc)))
            wn, gm, rwq = np.array(wn), np.array(gm), np.array(rwq)
            print(f"{label}: white noise ratio {wn.min():.3f}..{wn.max():.3f} (within 10 %: "
                  f"{np.mean(abs(wn - 1) < 0.1):.0%}); GM sigma ratio median {np.median(gm):.2f}, "
                  f"{gm.min():.2f}..{gm.max():.2f} (within 30 %: {np.mean(abs(gm - 1) < 0.3):.0%}, factor 2: "
                  f"{np.mean((gm > 0.5) & (gm < 2)):.0%}); sqrt of the random-walk PSD (K^2 + 2 sigma^2/Tc) ratio median "
                  f"{np.median(rwq):.2f}, {rwq.min():.2f}..{rwq.max():.2f}; a GM peak beyond the log on {unres} of "
                  f"{len(gm)} axes; "
                  f"analysis {np.median(wall):.2f} s per log")


if __name__ == "__main__":
    main()
