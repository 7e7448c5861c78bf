"""Benchmark: the ekf-rts smoother against ekf-closed, the targets of issue 18, in one run.

1. rtklibexplorer drive (real car log, consumer MEMS, RTK fixes), 30 s outages every 90 s from 60 s
   (`--gnss-outage 60:30:90`), drift against the held-back RTK fixes: RMS over the outages of the
   max 3-D error, ekf-closed / ekf-rts (target >= 4). Skipped when ../shared/data is absent.
2. Tactical circle (`insgps generate circle`, 942 s), 60 s outages every 200 s from 200 s (each
   outage followed by fixes), against truth: the same ratio (target >= 5).
3. A 1 h tactical circle at 200 Hz, full replay with the recording: `-e ekf-closed` and `-e ekf-rts`
   in separate processes, interleaved (warm JIT cache): peak RSS ratio (target <= 1.5), replay wall
   time ratio and estimator wall time ratio (target <= 2).

Usage: python bench/bench_rts.py [--skip-1h]   (logs in $INSGPS_BENCH_DIR, default a temporary folder)
"""

from __future__ import annotations

import json
import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _measure import host_speed, run_insgps as run  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DRIVE = os.path.join(ROOT, "..", "shared", "data", "rtklibexplorer-gnss-imu", "drive_0708")
if not os.path.isdir(DRIVE):
    DRIVE = "/work/shared/data/rtklibexplorer-gnss-imu/drive_0708"


def _drift(summary, name):
    e = next(e for e in summary["estimators"] if e["estimator"] == name)
    t2 = e["outages"]["kfgins_table2"]
    return t2["rms_max_3d_norm_m"], t2["horizontal_m"], [round(w["max_3d"], 2) for w in e["outages"]["windows"]]


def _compare(label, args, tmp, target):
    sj = os.path.join(tmp, "s.json")
    w, m = run(["replay", *args, "-e", "ekf-closed", "-e", "ekf-rts", "--no-recording", "--summary-json", sj, "--force"])
    s = json.load(open(sj))
    fc, fh, fw = _drift(s, "ekf-closed")
    rc, rh, rw = _drift(s, "ekf-rts")
    print(f"{label}: RMS of the per-outage max 3-D drift: ekf-closed {fc:.3f} m, ekf-rts {rc:.3f} m, "
          f"ratio {fc / rc:.1f} (target >= {target}); horizontal (KF-GINS Table 2) {fh:.3f} / {rh:.3f} m")
    print(f"   per outage [m]: ekf-closed {fw}")
    print(f"                   ekf-rts    {rw}")
    est = {e["estimator"]: e for e in s["estimators"]}
    for n in ("ekf-closed", "ekf-rts"):
        nees = est[n].get("nees", {})
        if nees:
            print(f"   {n}: mean NEES {nees.get('mean', float('nan')):.2f} (15 dof)")
    return fc / rc


def main():
    skip_1h = "--skip-1h" in sys.argv
    print(f"machine: {os.cpu_count()} cores; host speed now: a pure-Python loop of 2e7 additions takes "
          f"{host_speed():.2f} s (this shared host has varied by 3x: compare runs by it)")
    keep = os.environ.get("INSGPS_BENCH_DIR")
    tmpd = tempfile.TemporaryDirectory()
    d = keep or tmpd.name
    os.makedirs(d, exist_ok=True)
    tmp = tmpd.name
    ex = os.path.join(ROOT, "formats", "examples")
    if os.path.isdir(DRIVE):
        _compare("drive 60:30:90", [DRIVE, "--mapping", os.path.join(ex, "rtklibexplorer-drive.toml"), "--config",
                                    os.path.join(ex, "rtklibexplorer-drive-tuning.toml"), "--gnss-outage", "60:30:90"],
                 tmp, 4)
    else:
        print(f"drive: skipped ({DRIVE} not found)")
    circle = os.path.join(d, "circle_tactical.mcap")
    if not os.path.exists(circle):
        run(["generate", "circle", "-o", circle])
    _compare("tactical circle 200:60:200", [circle, "--gnss-outage", "200:60:200"], tmp, 5)
    if skip_1h:
        return
    log = os.path.join(d, "circle_3600s_200hz.mcap")
    if not os.path.exists(log):
        run(["generate", "circle", "--duration", "3600", "--imu-rate", "200", "-o", log])
    rrd, sj = os.path.join(tmp, "run.rrd"), os.path.join(tmp, "s.json")
    run(["replay", log, "-e", "ekf-rts", "-o", rrd, "--force"])          # JIT cache warm for both
    rows = {"ekf-closed": [], "ekf-rts": []}
    for _ in range(2):
        for n in ("ekf-closed", "ekf-rts"):
            w, m = run(["replay", log, "-e", n, "-o", rrd, "--summary-json", sj, "--force"])
            est = json.load(open(sj))["estimators"][0]["wall_time_s"]
            rows[n].append((w, m, est))
            print(f"1 h replay -e {n}: {w:.1f} s wall, peak RSS {m:.0f} MB, estimator {est:.2f} s")
    best = {n: tuple(min(r[i] for r in v) for i in range(3)) for n, v in rows.items()}
    c, r = best["ekf-closed"], best["ekf-rts"]
    print(f"1 h, best of 2 each: peak RSS ekf-rts / ekf-closed = {r[1]:.0f} / {c[1]:.0f} MB = {r[1] / c[1]:.2f} "
          f"(target <= 1.5); replay wall {r[0]:.1f} / {c[0]:.1f} s = {r[0] / c[0]:.2f}; estimator "
          f"{r[2]:.2f} / {c[2]:.2f} s = {r[2] / c[2]:.2f} (target <= 2)")


if __name__ == "__main__":
    main()
