"""The observer-vs-EKF attitude table of issue 5 (SPEC §6.8): the thesis circle with [T]'s biases
(SPEC §7.4, constant mode), gains k1 = 1, gamma1 = gamma2 = 10, the observer from the 128 deg initial
error of SPEC §6.5, the closed-loop EKF with the replay default tuning for generated logs
(``physical_tuning``), all on the same log.

    /work/venv/bin/python bench/ogg_table.py [--duration 942.478] [--rate 100] [--seeds 1,2,3]

Columns: time at which the total attitude error (rotation angle) first drops below 1 deg, time after
which it stays below 1 deg ("never" if it does not), RMS and max of the roll / pitch / yaw errors
from --steady-from on. The EKF starts from the truth (its default --init) unless a row says
otherwise: it is a linearised filter and is not meant to start 128 deg off.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from insgps_cli import config, metrics
from insgps_cli.estimators import get
from insgps_cli.estimators.init import initial_state
from insgps_cli.sim import gnss, sensors
from insgps_cli.sim.generate import generate, physical_tuning
from insgps_cli.sim.trajectory import scenario


def make_log(duration, rate, seed, preset="thesis", gps_sigma_vel=None):
    spec = dataclasses.replace(sensors.get_preset(preset), thesis_bias_mode="constant") if preset == "thesis" \
        else sensors.get_preset(preset)
    g = gnss.get_gps_preset("thesis")
    if gps_sigma_vel is not None:
        g = dataclasses.replace(g, sigma_vel=(gps_sigma_vel,) * 3)
    mag = dataclasses.replace(gnss.get_mag_preset("thesis"), rate=min(rate, 100.0))
    return generate(scenario("circle", duration=duration), imu_rate=rate, imu_spec=spec, preset_name=preset,
                    gps_spec=g, gps_preset="thesis", mag_spec=mag, seed=seed)


def run(log, estimator, user, name=None):
    doc, _ = config.resolve(None, user, None, physical_tuning(log.meta, log.imu))
    cfg = config.to_si(doc)
    init = initial_state(log, cfg, None)
    t0 = time.perf_counter()
    r = get(estimator)(log, cfg, init, name or estimator)
    wall = time.perf_counter() - t0
    es = metrics.error_series(r, log.truth)
    return r, es, wall


ROWS = [
    ("ogg paper", "ogg", {"ogg": {"earth_model": "paper"}}),
    ("ogg ned", "ogg", {"ogg": {"earth_model": "ned"}}),
    ("ekf-closed (init truth)", "ekf-closed", {}),
    ("ekf-closed (init +5,-5,+10 deg, P0 1 deg)", "ekf-closed", {"init": {"attitude_error": [5.0, -5.0, 10.0]}}),
    ("ekf-closed (init +5,-5,+10 deg, P0 5,5,10 deg)", "ekf-closed",
     {"init": {"attitude_error": [5.0, -5.0, 10.0], "sigma_att": [5.0, 5.0, 10.0]}}),
]


def _t(x):
    return "never" if x is None else f"{x:.1f}"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=942.478)
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--seeds", default="1")
    ap.add_argument("--steady-from", type=float, default=100.0)
    ap.add_argument("--threshold", type=float, default=1.0)
    ap.add_argument("--gps-sigma-vel", type=float, default=None, help="override the thesis GPS 0.1 m/s")
    ap.add_argument("--no-ekf", action="store_true")
    a = ap.parse_args()
    print(f"circle {a.duration:g} s at {a.rate:g} Hz, thesis biases (constant), GPS 1 Hz "
          f"sigma_v {0.1 if a.gps_sigma_vel is None else a.gps_sigma_vel:g} m/s; steady = t >= {a.steady_from:g} s; "
          f"threshold {a.threshold:g} deg")
    print("| seed | estimator | first < 1° [s] | stays < 1° [s] | steady RMS roll / pitch / yaw [°] "
          "| steady max roll / pitch / yaw [°] | wall [s] |")
    print("|---|---|---|---|---|---|---|")
    for seed in [int(s) for s in a.seeds.split(",")]:
        log = make_log(a.duration, a.rate, seed, gps_sigma_vel=a.gps_sigma_vel)
        ba, bg = log.truth.bias_accel[0], log.truth.bias_gyro[0]
        print(f"| {seed} | *biases* | b_a = {np.round(ba, 4).tolist()} m/s² | b_g = {np.round(bg, 5).tolist()} rad/s "
              "| | | |")
        for label, est, user in ROWS:
            if a.no_ekf and est != "ogg":
                continue
            r, es, wall = run(log, est, user)
            c = metrics.attitude_convergence(es, a.threshold, a.steady_from)
            rms = " / ".join(f"{x:.3f}" for x in c["steady_rms_deg"])
            mx = " / ".join(f"{x:.3f}" for x in c["steady_max_deg"])
            print(f"| {seed} | {label} | {_t(c['first_below_s'])} | {_t(c['stays_below_s'])} | {rms} | {mx} "
                  f"| {wall:.1f} |", flush=True)


if __name__ == "__main__":
    main()
