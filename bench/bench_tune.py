"""Benchmark (accuracy): `insgps tune` against the generator's noise on generated 600 s logs, and
against the hand tuning on the rtklibexplorer drive (issue 20's targets).

Generated (tactical and consumer, circle and figure8, seed 1; base = the default preset with the
data sheet's turn-on biases, i.e. not the log's physical preset): ratio tuned / injected of ARW,
VRW, GNSS position and velocity sigma, and of the bias instability as the filter carries it (the
tuned bias random walk against the physical preset's, which is sqrt(2 sigma^2 / Tc) of the
generator's Gauss–Markov: the same ratio as the GM sigma at the generator's Tc). Where the tuning
reports them (``TuneResult.intervals``), the conditional 95 % likelihood interval of each bias
random walk in the same ratio units ("<" / ">": the innovations do not bound it within the scan).

Drive: `insgps tune` over the hand tuning (formats/examples/rtklibexplorer-drive-tuning.toml: its
[init], lever arm and turn-on biases are the base, its noise keys the start), then both replayed
with --gnss-outage 80:15:60: KF-GINS Table 2 horizontal RMS of the per-outage max drift, and the
mean NIS against its band. The tunings: the defaults (innovation likelihood), and (this checkout)
`--outages 50:15:60 --criterion drift`, whose simulated outages lie between the judged ones
(cross-validation in time), and the same with `--drift-outages 40:15:60 --drift-outages 60:15:60
--nis-band` (the NIS kept in its band over three schedules of tuning outages). One more `tune` variant for the drive: --drive-args "...".

``--base SRC``: the same measurements with the code of another checkout first (e.g. an export of
main: `git -C /work/main archive main | tar -x -C /tmp/base`), in the same run.

``--aiding``: also the [aiding] sigmas tuned on a generated car with known sideslip, suspension,
parked jitter and odometer noise (:func:`car_aiding`), and on the drive `tune --aiding nhc,zupt` replayed
with its aiding against the hand tuning's (formats/examples/rtklibexplorer-drive-tuning.toml [aiding]).

Usage: python bench/bench_tune.py [MAX_EVALS] [--no-drive] [--no-generated] [--aiding] [--base SRC]
                                  [--drive-args "ARGS"]
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
DATA = "/work/shared/data/rtklibexplorer-gnss-imu/drive_0708"
MAPPING = os.path.join(ROOT, "formats", "examples", "rtklibexplorer-drive.toml")
HAND = os.path.join(ROOT, "formats", "examples", "rtklibexplorer-drive-tuning.toml")
# the cross-validated drift tuning: its simulated outages (50, 110, ... s) are not the judged ones (80, 140, ... s)
DRIVE_CV = ["--outages", "50:15:60", "--criterion", "drift"]
# the same with the NIS constraint, over three schedules of tuning outages (all apart from the judged ones): the
# NIS of one tuning moves with the outages' placement by more than its band (sd 0.43 over starts 40..90 s)
DRIVE_NIS = DRIVE_CV + ["--drift-outages", "40:15:60", "--drift-outages", "60:15:60", "--nis-band"]
# the aiding the drive has what it needs for (a car: no odometer stream in the data)
DRIVE_AIDING = "nhc,zupt"


def generated(max_evals, label):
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
            if hasattr(tune, "tune_states"):      # [filter] states chosen by the likelihood, as `insgps tune` does
                r = tune.tune_states(log, base, max_evals=max_evals)
            else:
                r = tune.tune(log, base, max_evals=max_evals)
            el = time.perf_counter() - t0
            spec, gps = log.meta["imu_error_spec"], log.meta["gps_spec"]
            imu, g = r.doc["imu"], r.doc["gps"]
            rat = lambda a, b: np.asarray(a, float) / np.asarray(b, float)  # noqa: E731
            f = lambda x: ", ".join(f"{v:.2f}" for v in np.ravel(x))  # noqa: E731
            bias = []
            for kind in ("gyro", "accel"):
                ratio = float(rat(imu[f"{kind}_bias_rw"], phys["imu"][f"{kind}_bias_rw"])[0] if np.ndim(
                    imu[f"{kind}_bias_rw"]) else rat(imu[f"{kind}_bias_rw"], phys["imu"][f"{kind}_bias_rw"]))
                txt = f"{kind} {ratio:.2f}"
                iv = getattr(r, "intervals", None)
                if iv is not None:
                    lo, hi = iv[tune.PARAMS.index(f"{kind}_bias_rw")]
                    span = tune.SCAN_STEP * tune.SCAN_STEPS
                    lo_t = f"{ratio * lo:.2f}" if lo is not None else f"<{ratio * np.exp(-span):.2f}"
                    hi_t = f"{ratio * hi:.2f}" if hi is not None else f">{ratio * np.exp(span):.2f}"
                    txt += f" (95 % cond. {lo_t}..{hi_t})"
                bias.append(txt)
            print(f"[{label}] {preset} {scen} 600 s: ARW {f(rat(imu['arw'], spec['gyro_arw']))}; VRW "
                  f"{f(rat(imu['vrw'], spec['accel_vrw']))}; GNSS pos "
                  f"{f(rat(g.get('sigma_pos', g.get('min_sigma_pos')), gps['sigma_pos']))}, vel "
                  f"{f(rat(g.get('sigma_vel', g.get('min_sigma_vel')), gps['sigma_vel']))}; bias instability (as the "
                  f"filter's random walk) {'; '.join(bias)}; -2 ln L {r.neg2ll_start:.1f} -> {r.neg2ll:.1f}, mean NIS "
                  f"{r.nis:.2f}; states {getattr(r, 'states', 15)}"
                  + (" (-2 ln L " + ", ".join(f"{k}: {v[0]:.1f}" for k, v in r.candidates.items()) + ")"
                     if getattr(r, "candidates", None) else "")
                  + f"; {r.evals} + {getattr(r, 'scan_runs', 0)} runs, {el:.0f} s", flush=True)


def car_aiding(max_evals, label):
    """The [aiding] sigmas tuned on a generated consumer car (600 s, seed 1) whose sideslip (0.05 m/s),
    suspension (0.03 m/s), parked jitter (0.01 m/s) and odometer noise (0.05 m/s) are known; start 0.2 m/s
    (ZUPT 0.1 m/s) each. Ratio tuned / generator's."""
    import dataclasses

    from insgps_cli import config as cfgmod
    from insgps_cli import tune
    from insgps_cli.sim.generate import VehicleMotionSpec, physical_tuning
    from insgps_cli.sim.setup import build_generation

    if not hasattr(tune, "aiding_params"):
        print(f"[{label}] car aiding: this checkout does not tune aiding sigmas", flush=True)
        return
    setup = build_generation("car", preset="consumer", duration=600.0, no_mag=True)
    setup = dataclasses.replace(setup, motion_spec=VehicleMotionSpec(sigma_lateral=0.05, sigma_vertical=0.03,
                                                                     sigma_standstill=0.01))
    log = setup.generate(1)
    phys = physical_tuning(log.meta, log.imu)
    start = {"nhc_sigma_lateral": 0.2, "nhc_sigma_vertical": 0.2, "zupt_sigma": 0.1, "odometer_sigma": 0.2}
    user = {"imu": {k: phys["imu"][k] for k in ("gyro_turn_on_bias", "accel_turn_on_bias")},
            "aiding": {"sources": "nhc,zupt,odometer", **start}}
    base = cfgmod.resolve("default", user, None, phys)[0]
    t0 = time.perf_counter()
    r = tune.tune(log, base, max_evals=max_evals)
    el = time.perf_counter() - t0
    got = r.doc["aiding"]
    parts = []
    for k in start:
        txt = f"{k} {got[k] / phys['aiding'][k]:.2f}"
        if r.intervals is not None:
            lo, hi = r.intervals[r.params.index(k)]
            txt += f" ({'<' if lo is None else ''}{got[k] * (lo or 0.25) / phys['aiding'][k]:.2f}.." \
                   f"{'>' if hi is None else ''}{got[k] * (hi or 4.0) / phys['aiding'][k]:.2f})"
        parts.append(txt)
    spec = log.meta["imu_error_spec"]
    import numpy as np

    print(f"[{label}] consumer car 600 s, --aiding nhc,zupt,odometer (start {start}): ratio tuned / generator "
          + "; ".join(parts) + f"; ARW {np.mean(np.asarray(r.doc['imu']['arw']) / spec['gyro_arw']):.2f}, VRW "
          f"{np.mean(np.asarray(r.doc['imu']['vrw']) / spec['accel_vrw']):.2f}; -2 ln L {r.neg2ll_start:.1f} -> "
          f"{r.neg2ll:.1f}; {r.evals} + {r.scan_runs} runs, {el:.0f} s", flush=True)


def replay_score(cmd, env, config, d, extra=()):
    js = os.path.join(d, "s.json")
    p = subprocess.run(cmd + ["replay", DATA, "--mapping", MAPPING, "--config", config, "-e", "ekf-closed",
                              "--gnss-outage", "80:15:60", "--no-recording", "--summary-json", js, "--force", *extra],
                       capture_output=True, text=True, env=env)
    if p.returncode:
        sys.exit(p.stderr)
    s = json.load(open(js))["estimators"][0]
    t2, nis = s["outages"]["kfgins_table2"], s["nis"]
    return (f"Table 2 horizontal {t2['horizontal_m']:.2f} m over {t2['outages']} outages; mean NIS {nis['mean']:.2f} "
            f"over {nis['fixes']} fixes (band {nis['band_time_mean'][0]:.2f}..{nis['band_time_mean'][1]:.2f}: "
            f"{'inside' if nis['inside'] else 'outside'})")


def drive(max_evals, label, src, variants, hand_too, aiding=False):
    env = {**os.environ, "PYTHONPATH": src}
    with tempfile.TemporaryDirectory() as d:
        cmd = [sys.executable, "-m", "insgps_cli.cli"]
        if hand_too:
            print(f"[{label}] drive, hand tuning: {replay_score(cmd, env, HAND, d)}", flush=True)
            if aiding:
                print(f"[{label}] drive, hand tuning --aiding {DRIVE_AIDING}: "
                      f"{replay_score(cmd, env, HAND, d, ('--aiding', DRIVE_AIDING))}", flush=True)
        for args in variants:
            tuned = os.path.join(d, "tuned.toml")
            t0 = time.perf_counter()
            p = subprocess.run(cmd + ["tune", DATA, "--mapping", MAPPING, "--config", HAND, "-o", tuned, "--max-evals",
                                      str(max_evals), "--progress", "never", "--force", *args], capture_output=True,
                               text=True, env=env)
            if p.returncode:
                sys.exit(p.stderr)
            what = " ".join(args) or "defaults"
            print(f"[{label}] drive tune ({what}; {time.perf_counter() - t0:.0f} s):",
                  " | ".join(p.stdout.strip().splitlines()[:-1]))
            print(f"[{label}] drive, tuned ({what}): {replay_score(cmd, env, tuned, d)}", flush=True)


def main():
    args = sys.argv[1:]
    me = int(args[0]) if args and args[0].isdigit() else 80
    if "--worker" in args:      # one checkout's measurements (PYTHONPATH names it)
        label, src = args[args.index("--worker") + 1], args[args.index("--worker") + 2]
        dargs = shlex.split(args[args.index("--drive-args") + 1]) if "--drive-args" in args else []
        if "--no-generated" not in args:
            generated(me, label)
        if "--aiding" in args:
            car_aiding(me, label)
        if "--no-drive" not in args:
            variants = [[]] + ([DRIVE_CV, DRIVE_NIS] + ([dargs] if dargs else []) if label == "this" else [])
            if "--aiding" in args and label == "this":
                variants.append(["--aiding", DRIVE_AIDING, "--states", "15"])
            drive(me, label, src, variants, hand_too=True, aiding="--aiding" in args)
        return
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}; at most {me} filter runs per "
          f"tuning (+ the interval scan where the checkout has it)", flush=True)
    srcs = []
    if "--base" in args:
        srcs.append(("base", os.path.abspath(args[args.index("--base") + 1])))
    srcs.append(("this", ROOT))
    rest = [a for a in args if a in ("--no-drive", "--no-generated", "--aiding")]
    if "--drive-args" in args:
        rest += ["--drive-args", args[args.index("--drive-args") + 1]]
    for label, src in srcs:
        env = {**os.environ, "PYTHONPATH": src}
        p = subprocess.run([sys.executable, os.path.abspath(__file__), str(me), "--worker", label, src, *rest], env=env,
                           cwd=src)
        if p.returncode:
            sys.exit(p.returncode)


if __name__ == "__main__":
    main()
