"""Benchmark: the KF-GINS-format synthetic hour (the peer comparison of /work/shared/bench/kfgins-hour,
made by its gen_synth.py: imu.txt 720 001 rows at 200 Hz, gnss.txt 3 600 fixes) through
`insgps replay -e ekf-closed --init truth --export DIR --no-recording`, as in that README (the
truth file holds 2 rows: the perturbed initial state of meta.json).

Prints, with the host speed:
1. the read of the dataset in this process: the block parse (text_common.numeric_block) against
   the per-line path it replaced, interleaved, and that both give the same Log bit for bit;
2. end to end, interleaved rounds: this checkout with the default export (Parquet) and with
   ``--export-format csv``, and (``--base SRC``) another checkout with its default, e.g. a worktree
   of the revision before (``git worktree add /tmp/base REV``); wall time, peak RSS and the read /
   estimator / export phases of the summary; ratios of the medians;
3. KF-GINS's own figures from that README (13.0 s quiet, 14.8 s at load ~2.5 on this machine class;
   not rerun here) for the end-to-end target (at most half of KF-GINS's time).

Usage: python bench/bench_kfgins_hour.py DATASET_DIR [--base SRC] [--rounds N]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
from _measure import host_speed, run_insgps  # noqa: E402

KFGINS_S = {"quiet": 13.0, "load ~2.5": 14.8}     # /work/shared/bench/kfgins-hour/README.md


def make_run_folder(dataset: str, out: str) -> str:
    meta = json.load(open(os.path.join(dataset, "meta.json")))
    st = meta["initial_state"]
    os.makedirs(out, exist_ok=True)
    for f in ("imu.txt", "gnss.txt"):
        dst = os.path.join(out, f)
        if not os.path.exists(dst):
            os.symlink(os.path.abspath(os.path.join(dataset, f)), dst)
    lat, lon, h = st["pos_deg_deg_m"]
    v, a = st["vel_ned"], st["att_rpy_deg"]
    week, t0 = meta["gps_week"], st["time"]
    dt = 1.0 / meta["imu_rate_hz"]
    rows = [f"{week} {t:.3f} {lat:.12f} {lon:.12f} {h:.6f} {v[0]:.9f} {v[1]:.9f} {v[2]:.9f} {a[0]:.9f} {a[1]:.9f} "
            f"{a[2]:.9f}" for t in (t0, t0 + dt)]
    with open(os.path.join(out, "truth.nav"), "w") as f:
        f.write("\n".join(rows) + "\n")
    return out


def bench_read(folder: str, rounds: int) -> None:
    import numpy as np

    from insgps_cli.io import read_log, text_common as tc

    block = tc.numeric_block
    times: dict[str, list] = {"block": [], "per-line": []}
    logs = {}
    for _ in range(rounds):
        for label in ("per-line", "block"):
            tc.numeric_block = block if label == "block" else (lambda p: None)
            try:
                t = time.perf_counter()
                logs[label] = read_log(folder)
                times[label].append(time.perf_counter() - t)
            finally:
                tc.numeric_block = block
    a, b = logs["block"], logs["per-line"]
    same = all(np.array_equal(getattr(a.imu, k), getattr(b.imu, k)) for k in ("t", "dtheta", "dv", "gyro", "accel")) \
        and all(np.array_equal(getattr(a.gps, k), getattr(b.gps, k), equal_nan=True) for k in ("t", "lat", "lon", "h",
                                                                                               "pos_cov"))
    mb, ml = statistics.median(times["block"]), statistics.median(times["per-line"])
    print(f"read in process ({len(a.imu.t)} IMU rows, {rounds} interleaved rounds): per-line "
          f"{', '.join(f'{x:.2f}' for x in times['per-line'])} s, block {', '.join(f'{x:.2f}' for x in times['block'])} s; "
          f"median ratio {ml / mb:.1f}x; same Log: {same}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("--base", default=None, help="another checkout (its insgps_cli is imported from there)")
    ap.add_argument("--rounds", type=int, default=2)
    a = ap.parse_args()
    print(f"machine: {os.cpu_count()} cores; host speed now: a pure-Python loop of 2e7 additions takes "
          f"{host_speed():.2f} s; load average {os.getloadavg()[0]:.1f}")
    tmp = tempfile.TemporaryDirectory()
    folder = make_run_folder(a.dataset, os.path.join(tmp.name, "run"))
    bench_read(folder, a.rounds)
    configs = [("this, default export (parquet)", ROOT, []), ("this, --export-format csv", ROOT, ["--export-format", "csv"])]
    if a.base:
        configs.insert(0, ("base, its default export", os.path.abspath(a.base), []))
    res: dict[str, list] = {c[0]: [] for c in configs}
    sj = os.path.join(tmp.name, "s.json")
    for _ in range(a.rounds):
        for label, src, extra in configs:
            out = os.path.join(tmp.name, "out")
            args = ["replay", folder, "-e", "ekf-closed", "--init", "truth", "--no-recording", "--export", out,
                    "--summary-json", sj, "--force", *extra]
            w, m = run_insgps(args, env={"PYTHONPATH": src}, cwd=src)
            ph = json.load(open(sj)).get("timing", {})
            size = sum(os.path.getsize(os.path.join(out, f)) for f in os.listdir(out)) / 1e6
            res[label].append(w)
            print(f"{label}: {w:.1f} s wall, peak RSS {m:.0f} MB, export {size:.0f} MB; phases [s]: "
                  + ", ".join(f"{k[:-2]} {v:.2f}" for k, v in ph.items() if v))
            for f in os.listdir(out):
                os.remove(os.path.join(out, f))
    print("medians [s]: " + ", ".join(f"{k} {statistics.median(v):.1f}" for k, v in res.items()))
    best = statistics.median(res[configs[-2][0]])
    if a.base:
        print(f"base / this (default export): {statistics.median(res[configs[0][0]]) / best:.2f}x")
    for k, v in KFGINS_S.items():
        print(f"against KF-GINS's {v:.1f} s ({k}, its README; not rerun here): {best / v:.2f} of its time")


if __name__ == "__main__":
    main()
