"""MCAP sensor_msgs/Imu decode speed: insgps's reader (numpy over the chunk bytes) against
mcap_ros2's DecoderFactory (target: >= 500k Imu msg/s for the reader).

Writes 1 h of 200 Hz sensor_msgs/msg/Imu (720,000 messages) with insgps's fast writer, times
``read_mcap`` on it (container walk, CRCs, decompression, decode, FLU -> FRD, sort, duplicate
test: the whole read) and mcap_ros2's decoding of the first ``--ros2-subset`` messages (written to a file of their
own; ``iter_decoded_messages`` + attribute access, scaled to the whole file). ``--variants`` also
times files laid out as other writers do (mcap's Writer: lz4 with and without message indexes,
unchunked, frame ids of three lengths).

    /work/venv/bin/python bench/bench_mcap_decode.py [--minutes 60] [--ros2-subset 20000] [--variants]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

from insgps_cli.io.mcap_log import SCHEMA_IMU, encode_log, write_mcap
from insgps_cli.io.mcap import read_mcap
from insgps_cli.log import Imu, Log


def make_log(minutes: float, hz: float = 200.0, seed: int = 0) -> Log:
    rng = np.random.default_rng(seed)
    n = int(minutes * 60 * hz)
    t = np.arange(n) / hz
    imu = Imu(t=t, gyro=rng.normal(0, 0.01, (n, 3)), accel=np.array([0, 0, -9.8]) + rng.normal(0, 0.05, (n, 3)),
              sampling="instantaneous")
    return Log(imu=imu, t0_ns=1_700_000_000_000_000_000, time_base="unix")


def best_of(fn, k=3):
    best, out = float("inf"), None
    for _ in range(k):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def time_reader(path, n, label):
    dt, log = best_of(lambda: read_mcap(path))
    assert len(log.imu.t) == n, (len(log.imu.t), n)
    print(f"  {label:<44s} {dt:6.3f} s = {n / dt:>11,.0f} msg/s   ({os.path.getsize(path) / 1e6:.1f} MB)")
    return dt, log


def time_mcap_ros2(path, n):
    """Decode every message of ``path`` with mcap_ros2 (a file of the first messages only: mcap's
    seeking reader splits up every chunk before it yields anything, so stopping early does not
    save the time)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    def run():
        g = np.empty((n, 3))
        st = np.empty(n, np.int64)
        k = 0
        with open(path, "rb") as f:
            r = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
            for _s, _c, _m, d in r.iter_decoded_messages():
                av = d.angular_velocity
                g[k] = (av.x, av.y, av.z)
                st[k] = d.header.stamp.sec * 1_000_000_000 + d.header.stamp.nanosec
                k += 1
        assert k == n
        return g
    return best_of(run, 2)


def write_with_mcap_writer(path, log, frames=("imu_link",), **opts):
    """The same Imu messages through mcap's Writer (other writers' layouts); payloads built by
    our CDR encoder (cross-checked against mcap_ros2 in the tests)."""
    from mcap.writer import Writer

    from insgps_cli.io.formats import ros2_msgdef
    from insgps_cli.io.mcap_log import new_payloads

    n = len(log.imu.t)
    ns = log.t0_ns + np.rint(log.imu.t * 1e9).astype(np.int64)
    blocks = []
    for i, fr in enumerate(frames):
        sel = np.arange(i, n, len(frames))
        rec = new_payloads(SCHEMA_IMU, fr, len(sel), ns[sel])
        rec["orientation"][:, 3] = 1.0
        rec["orientation_covariance"][:, 0] = -1.0
        rec["angular_velocity"] = log.imu.gyro[sel] * [1, -1, -1]
        rec["linear_acceleration"] = log.imu.accel[sel] * [1, -1, -1]
        blocks.append((sel, rec.view(np.uint8).reshape(len(sel), -1)))
    payload = [None] * n
    for sel, mat in blocks:
        for k, row in zip(sel.tolist(), mat):
            payload[k] = row.tobytes()
    with open(path, "wb") as f:
        w = Writer(f, **opts)
        w.start(profile="ros2", library="bench")
        sid = w.register_schema(SCHEMA_IMU, "ros2msg", ros2_msgdef(SCHEMA_IMU).encode())
        cid = w.register_channel("/imu/data", "cdr", sid)
        add = w.add_message
        for k in range(n):
            t = int(ns[k])
            add(cid, log_time=t, publish_time=t, data=payload[k], sequence=k)
        w.finish()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--ros2-subset", type=int, default=20000, help="messages decoded by mcap_ros2 (scaled)")
    ap.add_argument("--variants", action="store_true", help="also time other writers' layouts")
    a = ap.parse_args()
    log = make_log(a.minutes)
    n = len(log.imu.t)
    assert encode_log(log)[0][0][0] == SCHEMA_IMU
    with tempfile.TemporaryDirectory() as d:
        p = os.path.join(d, "imu.mcap")
        t = time.perf_counter()
        write_mcap(log, p)
        print(f"{n} sensor_msgs/msg/Imu ({a.minutes:g} min at 200 Hz) written by insgps in "
              f"{time.perf_counter() - t:.2f} s, {os.path.getsize(p) / 1e6:.1f} MB (zstd, 1 MiB chunks)")
        ours, back = time_reader(p, n, "insgps read_mcap (numpy fast path)")
        np.testing.assert_array_equal(back.imu.gyro, log.imu.gyro)
        sub = min(a.ros2_subset, n)
        ps = os.path.join(d, "subset.mcap")
        write_mcap(log.with_(imu=Imu(t=log.imu.t[:sub], gyro=log.imu.gyro[:sub], accel=log.imu.accel[:sub],
                                     sampling=log.imu.sampling)), ps)
        dt, g = time_mcap_ros2(ps, sub)
        np.testing.assert_array_equal(g * [1, -1, -1], log.imu.gyro[:sub])
        rate = sub / dt
        print(f"  {'mcap_ros2 DecoderFactory (' + str(sub) + ' msgs)':<44s} {dt:6.3f} s = {rate:>11,.0f} msg/s   "
              f"-> {n} msgs in ~{n / rate:.1f} s")
        print(f"  ratio: insgps fast path {n / ours / rate:.1f}x faster than mcap_ros2")
        if a.variants:
            from mcap.writer import CompressionType, IndexType
            cases = [("mcap Writer, lz4, message indexes", dict(compression=CompressionType.LZ4), ("imu_link",)),
                     ("mcap Writer, zstd, 3 frame_id lengths", dict(), ("imu", "imu_link", "imu_link_front")),
                     ("mcap Writer, zstd, no message indexes", dict(index_types=IndexType.CHUNK), ("imu_link",)),
                     ("mcap Writer, unchunked", dict(use_chunking=False), ("imu_link",))]
            for label, opts, frames in cases:
                q = os.path.join(d, "v.mcap")
                write_with_mcap_writer(q, log, frames, **opts)
                _dt, back = time_reader(q, n, label)
                np.testing.assert_array_equal(back.imu.gyro, log.imu.gyro)
                os.remove(q)


if __name__ == "__main__":
    main()
