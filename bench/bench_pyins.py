"""Benchmark: insgps' closed-loop EKF against pyins' feedback filter (pyins.filters.run_feedback_filter,
python-ins 1.0.1, NOT a project dependency: `pip install python-ins==1.0.1`; skipped if missing), on
the same data: the IMU increments and GPS fixes of one generated log (tactical circle), the same
initial state (truth), covariance steps 0.1 s and 1 s in both. Prints wall time per filter, the speed
ratio measured in this run, and both filters' position RMS against the truth.

Usage: python bench/bench_pyins.py [DURATION_S=900] [IMU_RATE_HZ=200]
(pyins runs at ~10-40x real time: one hour takes 2-6 min per step size, hence the shorter default.)
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time

import numpy as np


def main():
    dur = float(sys.argv[1]) if len(sys.argv) > 1 else 900.0
    rate = float(sys.argv[2]) if len(sys.argv) > 2 else 200.0
    print(f"machine: {os.cpu_count()} cores; log: circle, {dur:g} s at {rate:g} Hz, tactical, seed 1")
    try:
        import pandas as pd
        from pyins import filters, inertial_sensor, measurements, transform
    except ImportError:
        print("pyins is not installed (pip install python-ins==1.0.1): comparison skipped")
        return

    from insgps_cli import config, earth, rotation
    from insgps_cli.estimators.ekf import run_filter
    from insgps_cli.estimators.init import initial_state
    from insgps_cli.sim import gnss, sensors
    from insgps_cli.sim.generate import generate, physical_tuning
    from insgps_cli.sim.trajectory import scenario

    log = generate(scenario("circle", duration=dur), imu_rate=rate, imu_spec=sensors.get_preset("tactical"),
                   preset_name="tactical", gps_spec=gnss.get_gps_preset("realistic"), gps_preset="",
                   mag_spec=None, seed=1)
    doc, _ = config.resolve(None, {"gps": {"use_receiver_covariance": False}}, None,
                            physical_tuning(log.meta, log.imu))
    cfg = config.to_si(doc)
    init = initial_state(log, cfg, "truth")
    tr = log.truth

    def pos_rms(t, lat, lon, h):
        tl, tn, th = (np.interp(t, tr.t, x) for x in (tr.lat, tr.lon, tr.h))
        rm, rn = earth.radii(tl)
        dn, de, dd = (lat - tl) * (rm + th), (lon - tn) * (rn + th) * np.cos(tl), -(h - th)
        return float(np.sqrt(np.mean(dn ** 2 + de ** 2))), float(np.sqrt(np.mean(dd ** 2)))

    # --- pyins inputs: the same increments, fixes and initial state
    imu = log.imu
    dth, dv = imu.increments()
    k0 = int(np.searchsorted(imu.t, init.t - 1e-9))
    inc = pd.DataFrame({"dt": np.diff(imu.t[k0:]), "theta_x": dth[k0 + 1:, 0], "theta_y": dth[k0 + 1:, 1],
                        "theta_z": dth[k0 + 1:, 2], "dv_x": dv[k0 + 1:, 0], "dv_y": dv[k0 + 1:, 1],
                        "dv_z": dv[k0 + 1:, 2]}, index=pd.Index(imu.t[k0 + 1:], name="time"))
    c = np.array(rotation.quat_to_dcm_s(*map(float, init.quat))).reshape(3, 3)
    rph = transform.mat_to_rph(c)
    pva0 = pd.Series({"lat": math.degrees(init.lat), "lon": math.degrees(init.lon), "alt": init.h,
                      "VN": init.vel[0], "VE": init.vel[1], "VD": init.vel[2],
                      "roll": rph[0], "pitch": rph[1], "heading": rph[2]}, name=float(imu.t[k0]))
    g = log.gps
    gm = g.t > init.t + 1e-9
    gt = g.t[gm]
    pos = pd.DataFrame({"lat": np.degrees(g.lat[gm]), "lon": np.degrees(g.lon[gm]), "alt": g.h[gm]},
                       index=pd.Index(gt, name="time"))
    vel = pd.DataFrame(g.vel[gm], columns=["VN", "VE", "VD"], index=pd.Index(gt, name="time"))
    sp, sv = float(np.mean(cfg.gps_sigma_pos)), float(np.mean(cfg.gps_sigma_vel))
    meas = [measurements.Position(pos, sp), measurements.NedVelocity(vel, sv)]
    s0 = cfg.sigma0
    gyro_model = inertial_sensor.EstimationModel(bias_sd=s0[12:15], noise=np.sqrt(cfg.q_gyro),
                                                 bias_walk=np.sqrt(cfg.q_bias_gyro))
    accel_model = inertial_sensor.EstimationModel(bias_sd=s0[9:12], noise=np.sqrt(cfg.q_accel),
                                                  bias_walk=np.sqrt(cfg.q_bias_accel))

    # warm the insgps JIT (cache) on a short slice so that compile time is not counted
    short = log.with_(imu=dataclasses.replace(imu, t=imu.t[:200], gyro=imu.gyro[:200], accel=imu.accel[:200],
                                               dtheta=None if imu.dtheta is None else imu.dtheta[:200],
                                               dv=None if imu.dv is None else imu.dv[:200]))
    run_filter(short, cfg, init, "closed", "w")
    # and pyins' own numba kernels (compiled at first use) on the first 10 s
    filters.run_feedback_filter(pva0, float(s0[0]), float(s0[3]), math.degrees(s0[6]), math.degrees(s0[8]),
                                inc.iloc[:int(10 * rate)], gyro_model=gyro_model, accel_model=accel_model,
                                measurements=meas, time_step=1.0)
    n = len(inc)
    print(f"{n} IMU samples, {len(gt)} GPS fixes (position sd {sp:g} m, velocity sd {sv:g} m/s in both filters)")
    print(f"{'step':>6} {'pyins s':>9} {'insgps s':>9} {'ratio':>7} {'pyins xRT':>10} {'insgps xRT':>10}   "
          f"{'pos RMS h/v [m] pyins':>22} {'insgps':>14}")
    for step in (0.1, 1.0):
        t0 = time.perf_counter()
        res = filters.run_feedback_filter(pva0, float(s0[0]), float(s0[3]), math.degrees(s0[6]), math.degrees(s0[8]),
                                          inc, gyro_model=gyro_model, accel_model=accel_model, measurements=meas,
                                          time_step=step)
        w_py = time.perf_counter() - t0
        trj = res.trajectory
        rp = pos_rms(np.asarray(trj.index, dtype=float), np.radians(trj["lat"].to_numpy()),
                     np.radians(trj["lon"].to_numpy()), trj["alt"].to_numpy())
        c2 = dataclasses.replace(cfg, covariance_step=step)
        t0 = time.perf_counter()
        r = run_filter(log, c2, init, "closed", "insgps")
        w_in = time.perf_counter() - t0
        ri = pos_rms(r.t, r.lat, r.lon, r.h)
        print(f"{step:6g} {w_py:9.2f} {w_in:9.3f} {w_py / w_in:6.0f}x {dur / w_py:9.0f}x {dur / w_in:9.0f}x   "
              f"{rp[0]:10.3f} / {rp[1]:7.3f}  {ri[0]:6.3f} / {ri[1]:6.3f}")
    t0 = time.perf_counter()
    r = run_filter(log, cfg, init, "closed", "insgps")
    w = time.perf_counter() - t0
    ri = pos_rms(r.t, r.lat, r.lon, r.h)
    print(f"insgps at the IMU rate (covariance_step 0, the default): {w:.3f} s ({n / w / 1e3:.0f} k samples/s), "
          f"pos RMS {ri[0]:.3f} / {ri[1]:.3f} m")


if __name__ == "__main__":
    main()
