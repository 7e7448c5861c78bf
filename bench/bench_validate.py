"""Benchmark: the load-time validation's own memory and time, whole-log against the streamed
Checker (issue 22).

For each log (default the 1 h and 4 h 200 Hz circle MCAPs of bench_stream.py in
$INSGPS_BENCH_DIR, default /work/bench-stream) one child process reads it once with the current
reader, then validates it
  - whole:   validate._validate_whole(log) (today's whole-log checks; what unsorted logs still get);
  - checker: validate.Checker fed the IMU and the truth in 65 536-row blocks interleaved by time
             (views of the log read: no copy), the GPS stamps first, then finish(gps, mag, odometer);
each twice: once timed (wall, perf_counter), once under tracemalloc for the peak of the memory the
validation allocates beyond what was live before it (numpy's buffers included). The findings of
the two must be the same (codes, levels, messages); the script says so. ``--truth-vel``: the
GPS velocity removed, so that the truth (as large as the IMU) is the velocity source.

Usage: python bench/bench_validate.py [--truth-vel] [LOG ...]
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BLOCK = 65536


def _checker(log, V):
    ck = V.Checker(log.path, meta=log.meta)
    if log.gps is not None:
        ck.gps(log.gps)
    imu, tr = log.imu, log.truth
    n, L, j = len(imu.t), (0 if tr is None else len(tr.t)), 0
    for a in range(0, n, BLOCK):
        b = min(a + BLOCK, n)
        ck.imu(V._take(imu, slice(a, b)))
        while j < L and (b >= n or tr.t[min(j + BLOCK, L) - 1] <= imu.t[b - 1]):
            ck.truth(V._take(tr, slice(j, min(j + BLOCK, L))))
            j = min(j + BLOCK, L)
    while j < L:
        ck.truth(V._take(tr, slice(j, min(j + BLOCK, L))))
        j = min(j + BLOCK, L)
    assert not ck.unsorted
    return ck.finish(log.gps, log.mag, log.odometer)


def child(path, truth_vel):
    import gc
    import tracemalloc

    sys.path.insert(0, ROOT)
    from insgps_cli import validate as V
    from insgps_cli.io import read_log

    t = time.perf_counter()
    log = read_log(path)
    read_s = time.perf_counter() - t
    if truth_vel:
        log = log.with_(gps=dataclasses.replace(log.gps, vel=None, vel_cov=None))
    out = {"rows": len(log.imu.t), "truth_rows": 0 if log.truth is None else len(log.truth.t), "read_s": read_s}
    runs = {"whole": lambda: V._validate_whole(log, log.path), "checker": lambda: _checker(log, V)}
    found = {}
    for name, fn in runs.items():
        gc.collect()
        t = time.perf_counter()
        rep = fn()
        out[f"{name}_s"] = time.perf_counter() - t
        found[name] = [(f.level, f.code, f.message) for f in rep.findings]
        out[f"{name}_inexact"] = rep.facts.get("checker_inexact")
        del rep
        gc.collect()
        tracemalloc.start()
        base = tracemalloc.get_traced_memory()[0]
        rep = fn()
        out[f"{name}_peak_mb"] = (tracemalloc.get_traced_memory()[1] - base) / 2 ** 20
        tracemalloc.stop()
        del rep
    out["same_findings"] = found["whole"] == found["checker"]
    out["findings"] = [c for _l, c, _m in found["checker"]]
    print(json.dumps(out))


def main():
    args = sys.argv[1:]
    if args and args[0] == "--child":
        child(args[1], args[2] == "1")
        return
    truth_vel = "--truth-vel" in args
    args = [a for a in args if a != "--truth-vel"]
    d = os.environ.get("INSGPS_BENCH_DIR", "/work/bench-stream")
    logs = args or [os.path.join(d, "circle_3600s_200hz.mcap"), os.path.join(d, "circle_14400s_200hz.mcap")]
    print(f"validation of 200 Hz logs, Checker fed in {BLOCK}-row blocks vs whole-log; velocity source: "
          f"{'truth (GPS velocity removed)' if truth_vel else 'GPS velocity'}; load average {os.getloadavg()[0]:.1f}")
    print(f"{'log':<28} {'IMU rows':>9} {'whole s':>8} {'whole MB':>9} {'checker s':>9} {'checker MB':>10}  same findings")
    res = []
    for p in logs:
        r = subprocess.run([sys.executable, __file__, "--child", p, "1" if truth_vel else "0"], capture_output=True,
                           text=True)
        if r.returncode:
            sys.exit(f"failed on {p}:\n{r.stderr}")
        o = json.loads(r.stdout.strip().splitlines()[-1])
        res.append(o)
        print(f"{os.path.basename(p):<28} {o['rows']:>9} {o['whole_s']:>8.2f} {o['whole_peak_mb']:>9.1f} "
              f"{o['checker_s']:>9.2f} {o['checker_peak_mb']:>10.1f}  {o['same_findings']} {o['findings']}"
              + (f" inexact: {o['checker_inexact']}" if o["checker_inexact"] else ""))
    if len(res) >= 2:
        a, b = res[0], res[-1]
        print(f"peak ratio last/first log: whole {b['whole_peak_mb'] / a['whole_peak_mb']:.2f}, checker "
              f"{b['checker_peak_mb'] / a['checker_peak_mb']:.2f} (rows x{b['rows'] / a['rows']:.2f})")


if __name__ == "__main__":
    main()
