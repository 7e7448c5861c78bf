"""Benchmark (accuracy): `insgps tune` against the generator's noise on generated 600 s logs, and
against the hand tuning on the rtklibexplorer drive (issue 20's targets).

Generated (tactical and consumer, circle and figure8, seed 1; base = the default preset with the
data sheet's turn-on biases, i.e. not the log's physical preset): ratio tuned / injected of ARW,
VRW, GNSS position and velocity sigma, and of the bias instability as the filter carries it (the
tuned bias random walk against the physical preset's, which is sqrt(2 sigma^2 / Tc) of the
generator's Gauss–Markov: the same ratio as the GM sigma at the generator's Tc).

Drive: `insgps tune` over the hand tuning (formats/examples/rtklibexplorer-drive-tuning.toml: its
[init], lever arm and turn-on biases are the base, its noise keys the start), then both replayed
with --gnss-outage 80:15:60: KF-GINS Table 2 horizontal RMS of the per-outage max drift, and the
mean NIS against its band.

Usage: python bench/bench_tune.py [MAX_EVALS [--no-drive]]   (default: 80)
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
DATA = "/work/shared/data/rtklibexplorer-gnss-imu/drive_0708"
MAPPING = os.path.join(ROOT, "formats", "examples", "rtklibexplorer-drive.toml")
HAND = os.path.join(ROOT, "formats", "examples", "rtklibexplorer-drive-tuning.toml")


def generated(max_evals):
    import numpy as np

    from insgps_cli import config as cfgmod
    from insgps_cli import tune
    from insgps_cli.sim.generate import physical_tuning
    from insgps_cli.sim.setup import build_generation

    for preset in ("tactical", "consumer"):
        for scen in ("circle", "figure8"):
            log = build_generation(scen, preset=preset, duration=600.0, no_mag=True).generate(1)
            phys = physical_tuning(log.meta, log.imu)
            user = {"imu": {k: phys["imu"][k] for k in ("gyro_turn_on_bias", "accel_turn_on_bias")}}
            base = cfgmod.resolve("default", user, None, phys)[0]
            t0 = time.perf_counter()
            r = tune.tune(log, base, max_evals=max_evals)
            el = time.perf_counter() - t0
            spec, gps = log.meta["imu_error_spec"], log.meta["gps_spec"]
            imu, g = r.doc["imu"], r.doc["gps"]
            rat = lambda a, b: np.asarray(a, float) / np.asarray(b, float)  # noqa: E731
            f = lambda x: ", ".join(f"{v:.2f}" for v in np.ravel(x))  # noqa: E731
            print(f"{preset} {scen} 600 s: ARW {f(rat(imu['arw'], spec['gyro_arw']))}; VRW {f(rat(imu['vrw'], spec['accel_vrw']))}; "
                  f"GNSS pos {f(rat(g.get('sigma_pos', g.get('min_sigma_pos')), gps['sigma_pos']))}, vel "
                  f"{f(rat(g.get('sigma_vel', g.get('min_sigma_vel')), gps['sigma_vel']))}; bias instability (as the "
                  f"filter's random walk) gyro {f(rat(imu['gyro_bias_rw'], phys['imu']['gyro_bias_rw'])[:1])}, accel "
                  f"{f(rat(imu['accel_bias_rw'], phys['imu']['accel_bias_rw'])[:1])}; -2 ln L {r.neg2ll_start:.1f} -> "
                  f"{r.neg2ll:.1f}, mean NIS {r.nis:.2f}; {r.evals} runs, {el:.0f} s", flush=True)


def drive(max_evals):
    env = {**os.environ, "PYTHONPATH": ROOT}
    with tempfile.TemporaryDirectory() as d:
        tuned = os.path.join(d, "tuned.toml")
        cmd = [sys.executable, "-m", "insgps_cli.cli"]
        p = subprocess.run(cmd + ["tune", DATA, "--mapping", MAPPING, "--config", HAND, "-o", tuned, "--max-evals",
                                  str(max_evals), "--progress", "never"], capture_output=True, text=True, env=env)
        if p.returncode:
            sys.exit(p.stderr)
        print("drive tune:", " | ".join(p.stdout.strip().splitlines()[:3]))
        for label, c in (("hand tuning", HAND), ("tuned", tuned)):
            js = os.path.join(d, "s.json")
            p = subprocess.run(cmd + ["replay", DATA, "--mapping", MAPPING, "--config", c, "-e", "ekf-closed",
                                      "--gnss-outage", "80:15:60", "--no-recording", "--summary-json", js, "--force"],
                               capture_output=True, text=True, env=env)
            if p.returncode:
                sys.exit(p.stderr)
            s = json.load(open(js))["estimators"][0]
            t2, nis = s["outages"]["kfgins_table2"], s["nis"]
            print(f"drive, {label}: Table 2 horizontal {t2['horizontal_m']:.2f} m over {t2['outages']} outages; mean "
                  f"NIS {nis['mean']:.2f} over {nis['fixes']} fixes (band {nis['band_time_mean'][0]:.2f}.."
                  f"{nis['band_time_mean'][1]:.2f}: {'inside' if nis['inside'] else 'outside'})", flush=True)


def main():
    me = int(sys.argv[1]) if len(sys.argv) > 1 and sys.argv[1].isdigit() else 80
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}; at most {me} filter runs per tuning")
    generated(me)
    if "--no-drive" not in sys.argv:
        drive(me)


if __name__ == "__main__":
    main()
