"""Benchmark: `insgps replay` of a generated log (default 1 h at 200 Hz, tactical circle) with the
default estimators (ekf-closed + ins) to a .rrd: wall time, peak RSS, recording size, and the
per-estimator kernel time the summary reports. Plain-Python kernels for now (the speed issue
compiles them). Usage: python bench/bench_replay.py [DURATION_S] [IMU_RATE_HZ]
"""

from __future__ import annotations

import json
import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _measure import run_insgps as run  # noqa: E402

def main():
    dur = float(sys.argv[1]) if len(sys.argv) > 1 else 3600.0
    rate = float(sys.argv[2]) if len(sys.argv) > 2 else 200.0
    print(f"machine: {os.cpu_count()} cores; log: circle, {dur:g} s at {rate:g} Hz, tactical")
    with tempfile.TemporaryDirectory() as d:
        log = os.path.join(d, "log.mcap")
        w, m = run(["generate", "circle", "--duration", str(dur), "--imu-rate", str(rate), "-o", log])
        print(f"generate: {w:.1f} s, peak RSS {m:.0f} MB, {os.path.getsize(log) / 1e6:.1f} MB")
        rrd, sj = os.path.join(d, "run.rrd"), os.path.join(d, "s.json")
        w, m = run(["replay", log, "-o", rrd, "--summary-json", sj])
        s = json.load(open(sj))
        kern = ", ".join(f"{e['estimator']} {e['wall_time_s']:.1f} s ({len_ / e['wall_time_s'] / 1e3:.1f} k samples/s)"
                         for e in s["estimators"] for len_ in [e["epochs"]])
        print(f"replay (ekf-closed + ins -> .rrd at 50 Hz display): {w:.1f} s wall, peak RSS {m:.0f} MB, "
              f".rrd {os.path.getsize(rrd) / 1e6:.1f} MB")
        print(f"  estimator kernels: {kern}")
        for e in s["estimators"]:
            er = e.get("errors", {}).get("position_m", {})
            if er:
                print(f"  {e['estimator']}: horizontal RMS {er['horizontal']['rms']:.3f} m, 3-D max {er['3d']['max']:.3f} m")


if __name__ == "__main__":
    main()
