"""Write/read speed of the MCAP log format: 1 h at 200 Hz IMU (720,000 sensor_msgs/Imu), 1 Hz GPS
fix + velocity, 50 Hz magnetometer and 200 Hz truth (720,000 JSON messages).

    /work/venv/bin/python bench/bench_io.py [--minutes 60] [--truth-hz 200] [--engine fast|mcap]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

from insgps_cli.io.mcap_log import read_mcap, write_mcap
from insgps_cli.log import Gps, Imu, Log, Mag, Truth


def make_log(minutes: float, imu_hz=200, gps_hz=1, mag_hz=50, truth_hz=200, seed=0) -> Log:
    rng = np.random.default_rng(seed)
    dur = minutes * 60.0
    t = np.arange(int(dur * imu_hz)) / imu_hz
    n = len(t)
    imu = Imu(t=t, gyro=rng.normal(0, 0.01, (n, 3)), accel=np.array([0, 0, -9.8]) + rng.normal(0, 0.05, (n, 3)))
    tg = np.arange(int(dur * gps_hz)) / gps_hz
    m = len(tg)
    cov = np.tile(np.diag([1.0, 1.5, 4.0]), (m, 1, 1))
    gps = Gps(t=tg, lat=np.radians(47) + rng.normal(0, 1e-6, m), lon=np.radians(8) + rng.normal(0, 1e-6, m),
              h=400 + rng.normal(size=m), pos_cov=cov, vel=rng.normal(size=(m, 3)), vel_cov=cov * 0.01)
    tm = np.arange(int(dur * mag_hz)) / mag_hz
    mag = Mag(t=tm, field=rng.normal(0, 5e-5, (len(tm), 3)))
    tt = np.arange(int(dur * truth_hz)) / truth_hz
    L = len(tt)
    q = rng.normal(size=(L, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    truth = Truth(t=tt, lat=np.radians(47) + rng.normal(0, 1e-6, L), lon=np.radians(8) + rng.normal(0, 1e-6, L),
                  h=400 + rng.normal(size=L), vel=rng.normal(size=(L, 3)), quat=q,
                  bias_accel=rng.normal(0, 1e-3, (L, 3)), bias_gyro=rng.normal(0, 1e-5, (L, 3)))
    return Log(imu=imu, gps=gps, mag=mag, truth=truth, t0_ns=1_700_000_000_000_000_000, time_base="unix",
               meta={"scenario": "bench", "seed": seed})


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--truth-hz", type=float, default=200.0)
    ap.add_argument("--engine", default="fast", choices=["fast", "mcap"])
    ap.add_argument("--ros2-subset", type=int, default=20000, help="messages for the mcap_ros2 comparison")
    a = ap.parse_args()
    log = make_log(a.minutes, truth_hz=a.truth_hz)
    n_msgs = len(log.imu.t) + 2 * len(log.gps.t) + len(log.mag.t) + len(log.truth.t)
    with tempfile.TemporaryDirectory() as d:
        p = os.path.join(d, "bench.mcap")
        t = time.perf_counter()
        write_mcap(log, p, engine=a.engine)
        tw = time.perf_counter() - t
        size = os.path.getsize(p)
        print(f"write ({a.engine}): {n_msgs} msgs ({len(log.imu.t)} Imu, {len(log.truth.t)} truth JSON) "
              f"in {tw:.2f} s = {n_msgs / tw:,.0f} msg/s, {size / 1e6:.1f} MB")
        t = time.perf_counter()
        back = read_mcap(p)
        tr = time.perf_counter() - t
        print(f"read : {n_msgs} msgs in {tr:.2f} s = {n_msgs / tr:,.0f} msg/s "
              f"(imu {len(back.imu.t)}, truth {len(back.truth.t)}, warnings {back.meta.get('warnings')})")
        assert np.array_equal(back.imu.gyro, log.imu.gyro) and np.array_equal(back.truth.quat, log.truth.quat)

        # mcap_ros2's per-message decoder on the first raw Imu payloads, for comparison
        from mcap.reader import make_reader
        from mcap_ros2.decoder import DecoderFactory
        with open(p, "rb") as f:
            r = make_reader(f, validate_crcs=True)
            sc = next(s for s in r.get_summary().schemas.values() if s.name == "sensor_msgs/msg/Imu")
            raw = []
            for _s, _c, m in r.iter_messages(topics=["/imu/data"]):
                raw.append(m.data)
                if len(raw) >= a.ros2_subset:
                    break
        dec = DecoderFactory().decoder_for("cdr", sc)
        t = time.perf_counter()
        for d in raw:
            msg = dec(d)
            _ = (msg.angular_velocity.x, msg.linear_acceleration.z)
        tr2 = time.perf_counter() - t
        k = len(raw)
        print(f"mcap_ros2 decode only (comparison): {k} Imu msgs in {tr2:.2f} s = {k / tr2:,.0f} msg/s "
              f"(=> {len(log.imu.t) / (k / tr2):.0f} s for all IMU messages, before container reading)")


if __name__ == "__main__":
    main()
