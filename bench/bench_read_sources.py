"""Read stage of the replay (source.open_source: the read + the load-time checks) for the two log kinds
streamed by issue 22's readers work, streamed against the whole read (INSGPS_READ_WHOLE=1), in the
same run, each measurement in a fresh process (bench/_measure.py's wrapper: peak RSS of that process
alone), rounds interleaved:

* a mapped CSV log (``--mapping``): our generator's CSV folder (``insgps generate circle --imu-rate 200
  --duration 3600 -o DIR``) read through a column mapping written for it (rates, GPS with velocity,
  magnetometer, truth with its quaternion): source_text._scan_mapped;
* a split rosbag2 folder: the same log written by ``io.rosbag2.write_rosbag2`` as 3 MCAP files +
  metadata.yaml: source_bag.scan_rosbag2.

    python bench/bench_read_sources.py [--duration 3600] [--rate 200] [--rounds 2] [--work DIR]

Prints, per kind and path, the wall time and peak RSS of each round, the medians, the source class
that was used, and the load average beside each measurement (the host is shared: compare within a run).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = str(Path(__file__).resolve().parent.parent)
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _measure import _WRAP, host_speed  # noqa: E402

MAPPING = """version = 1
name = "insgps CSV through a column mapping (bench_read_sources)"
[imu]
file = "imu.csv"
frame = "FRD"
sampling = "average"
columns = { gyro = ["gyro_x", "gyro_y", "gyro_z"], accel = ["accel_x", "accel_y", "accel_z"] }
units = { gyro = "rad/s", accel = "m/s^2" }
time = { column = "t", base = "relative" }
[gps]
file = "gps.csv"
frame = "NED"
columns = { lat = "lat", lon = "lon", h = "h", vel = ["vel_n", "vel_e", "vel_d"] }
time = { column = "t", base = "relative" }
[mag]
file = "mag.csv"
columns = { field = ["mag_x", "mag_y", "mag_z"] }
units = { field = "T" }
time = { column = "t", base = "relative" }
[truth]
file = "truth.csv"
frame = "NED"
quat_order = "wxyz"
columns = { lat = "lat", lon = "lon", h = "h", vel = ["vel_n", "vel_e", "vel_d"], quat = ["qw", "qx", "qy", "qz"] }
time = { column = "t", base = "relative" }
"""

_READ_STAGE = ("import json, sys, time; t = time.perf_counter(); from insgps_cli.source import open_source; "
               "s = open_source(sys.argv[1], json.loads(sys.argv[2]), lambda w: None); n = len(s.imu_t); s.close(); "
               "print(type(s).__name__, n, time.perf_counter() - t, file=sys.stderr)")


def make_logs(work: Path, duration: float, rate: float) -> dict:
    """{kind: (path, read options)}: the generated CSV folder with its mapping, and the split bag."""
    csv = work / f"circle_{int(duration)}s_{int(rate)}hz_csv"
    bag = work / f"circle_{int(duration)}s_{int(rate)}hz_bag"
    if not (csv / "imu.csv").is_file():
        t = time.perf_counter()
        subprocess.run([sys.executable, "-m", "insgps_cli.cli", "generate", "circle", "--imu-rate", str(rate),
                        "--duration", str(duration), "-o", str(csv), "--force"], check=True, cwd=ROOT,
                       env={**os.environ, "PYTHONPATH": ROOT})
        print(f"generated {csv.name} in {time.perf_counter() - t:.1f} s")
    (csv / "mapping.toml").write_text(MAPPING)
    if not (bag / "metadata.yaml").is_file():
        sys.path.insert(0, ROOT)
        from insgps_cli.io import read_log
        from insgps_cli.io.rosbag2 import write_rosbag2

        t = time.perf_counter()
        write_rosbag2(read_log(csv), bag, 3, force=True)
        print(f"wrote {bag.name} (3 MCAP files) in {time.perf_counter() - t:.1f} s")
    return {"mapped CSV": (str(csv), {"mapping": str(csv / "mapping.toml")}), "rosbag2 (3 files)": (str(bag), {})}


def measure(path: str, opts: dict, whole: bool) -> tuple[float, float, str, int, float]:
    """(wall [s], peak RSS [MB], source class, IMU samples, load average) of one read stage."""
    env = {k: v for k, v in os.environ.items() if k != "INSGPS_READ_WHOLE"}
    if whole:
        env["INSGPS_READ_WHOLE"] = "1"
    load = os.getloadavg()[0]
    p = subprocess.run([sys.executable, "-c", _WRAP, sys.executable, "-c", _READ_STAGE, path, json.dumps(opts)],
                       capture_output=True, text=True, env={**env, "PYTHONPATH": ROOT}, cwd=ROOT)
    rc, _w, peak = p.stdout.split()[-3:]
    kind, n, wall = p.stderr.split()[-3:]
    if p.returncode or int(rc):
        sys.exit(f"read stage failed: {p.stdout[-500:]} {p.stderr[-2000:]}")
    return float(wall), int(peak) / 1024.0, kind, int(n), load


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=3600.0)
    ap.add_argument("--rate", type=float, default=200.0)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--work", default=None, help="folder for the generated logs (kept; default: a temporary one)")
    a = ap.parse_args()
    print(f"machine: {os.cpu_count()} cores; host speed: a pure-Python loop of 2e7 additions takes "
          f"{host_speed():.2f} s; load average {os.getloadavg()[0]:.1f}")
    tmp = None
    if a.work is None:
        tmp = tempfile.TemporaryDirectory()
        work = Path(tmp.name)
    else:
        work = Path(a.work)
        work.mkdir(parents=True, exist_ok=True)
    logs = make_logs(work, a.duration, a.rate)
    res: dict = {(k, w): [] for k in logs for w in ("whole", "streamed")}
    for r in range(a.rounds):
        for kind, (path, opts) in logs.items():
            for label in (("whole", "streamed") if r % 2 == 0 else ("streamed", "whole")):
                m = measure(path, opts, label == "whole")
                res[(kind, label)].append(m)
                print(f"round {r + 1} {kind:18s} {label:8s}: {m[0]:7.2f} s  {m[1]:6.0f} MB peak  ({m[2]}, {m[3]} IMU "
                      f"samples; load {m[4]:.1f})", flush=True)
    print(f"\nread stage ({a.duration:.0f} s at {a.rate:.0f} Hz), medians of {a.rounds} rounds (fresh process each):")
    for kind in logs:
        s, w = res[(kind, "streamed")], res[(kind, "whole")]
        ms, mw = statistics.median(x[1] for x in s), statistics.median(x[1] for x in w)
        ts, tw = statistics.median(x[0] for x in s), statistics.median(x[0] for x in w)
        print(f"  {kind:18s} streamed ({s[0][2]}) {ts:.2f} s / {ms:.0f} MB, whole ({w[0][2]}) {tw:.2f} s / "
              f"{mw:.0f} MB: peak RSS {ms / mw:.2f}x, time {ts / tw:.2f}x")
    print(f"load average at the end {os.getloadavg()[0]:.1f}")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
