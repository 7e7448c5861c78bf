"""Benchmark: the KF-GINS-format synthetic hour (the peer comparison of /work/shared/bench/kfgins-hour,
made by its gen_synth.py: imu.txt 720 001 rows at 200 Hz, gnss.txt 3 600 fixes) through
`insgps replay -e ekf-closed --init truth --export DIR --no-recording`, as in that README (the
truth file holds 2 rows: the perturbed initial state of meta.json).

Prints, with the host speed:
1. the read of the dataset in this process: the block parse (text_common.numeric_block) against
   the per-line path it replaced (the reader of the issue's 4.3 s), interleaved, and that both give
   the same Log bit for bit;
2. the replay's read stage (read + load-time checks), each in a fresh process (wall, peak RSS):
   the streamed text source (source.open_source: source_text.TextSource) against the whole read
   (INSGPS_READ_WHOLE=1: read_log + check_log), interleaved;
3. end to end, interleaved rounds: this checkout with the default export (Parquet), with
   ``--export-format csv`` and with the whole read (INSGPS_READ_WHOLE=1), and (``--base SRC``)
   another checkout with its default, e.g. a worktree of the revision before (``git worktree add
   /tmp/base REV``); wall time, peak RSS and the read / estimator / export phases of the summary;
   ratios of the medians;
4. KF-GINS's own figures from that README (13.0 s quiet, 14.8 s at load ~2.5 on this machine class)
   for the end-to-end target (at most half of KF-GINS's time), and with ``--kfgins BIN`` KF-GINS
   itself run in the same rounds (a Release build of github.com/i2Nav-WHU/KF-GINS, built outside
   this checkout: ``cmake -DCMAKE_BUILD_TYPE=Release .. && make KF-GINS``), on a YAML written here
   from meta.json (its initial state and sigmas; ARW/VRW 0.1, bias sigmas 20 deg/h / 100 mGal, scale
   factors 1 ppm: the dataset has constant biases and no scale factor), its accuracy checked by
   the dataset's eval_nav.py when that is beside the data or given by ``--eval``.

Usage: python bench/bench_kfgins_hour.py DATASET_DIR [--base SRC] [--rounds N] [--kfgins BIN] [--eval EVAL_NAV]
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
from _measure import _WRAP, host_speed, run_insgps  # noqa: E402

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


def kfgins_yaml(dataset: str, out_dir: str, path: str) -> str:
    """A KF-GINS configuration for the hour (see the module docstring)."""
    meta = json.load(open(os.path.join(dataset, "meta.json")))
    st = meta["initial_state"]
    p, v, a = st["pos_deg_deg_m"], st["vel_ned"], st["att_rpy_deg"]
    sp, sv, sa = st["std_pos_ned_m"], st["std_vel_ned"], st["std_att_rpy_deg"]
    f = lambda x: ", ".join(repr(float(y)) for y in x)  # noqa: E731
    text = (f'imupath: "{os.path.abspath(os.path.join(dataset, "imu.txt"))}"\n'
            f'gnsspath: "{os.path.abspath(os.path.join(dataset, "gnss.txt"))}"\n'
            f'outputpath: "{out_dir}"\nimudatalen: 7\nimudatarate: {meta["imu_rate_hz"]}\n'
            f"starttime: {st['time']}\nendtime: -1\n"
            f"initpos: [ {f(p)} ]\ninitvel: [ {f(v)} ]\ninitatt: [ {f(a)} ]\n"
            "initgyrbias: [ 0, 0, 0 ]\ninitaccbias: [ 0, 0, 0 ]\ninitgyrscale: [ 0, 0, 0 ]\ninitaccscale: [ 0, 0, 0 ]\n"
            f"initposstd: [ {f(sp)} ]\ninitvelstd: [ {f(sv)} ]\ninitattstd: [ {f(sa)} ]\n"
            "initbgstd: [ 20, 20, 20 ]\ninitbastd: [ 100, 100, 100 ]\ninitsgstd: [ 1, 1, 1 ]\ninitsastd: [ 1, 1, 1 ]\n"
            "imunoise:\n  arw: [0.1, 0.1, 0.1]\n  vrw: [0.1, 0.1, 0.1]\n  gbstd: [0.1, 0.1, 0.1]\n"
            "  abstd: [1.0, 1.0, 1.0]\n  gsstd: [1.0, 1.0, 1.0]\n  asstd: [1.0, 1.0, 1.0]\n  corrtime: 1.0\n"
            "antlever: [ 0.0, 0.0, 0.0 ]\n")
    with open(path, "w") as fh:
        fh.write(text)
    return path


def run_kfgins(binary: str, yaml_path: str):
    """(wall [s], peak RSS [MB]) of one KF-GINS run in a fresh wrapper process."""
    import subprocess

    from _measure import _WRAP

    p = subprocess.run([sys.executable, "-c", _WRAP, binary, yaml_path], capture_output=True, text=True)
    rc, wall, peak = p.stdout.split()[-3:]
    if int(rc):
        sys.exit(f"KF-GINS failed: {p.stderr}")
    return float(wall), int(peak) / 1024.0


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


_READ_STAGE = ("import sys, time; t = time.perf_counter(); from insgps_cli.source import open_source; "
               "s = open_source(sys.argv[1], {}, lambda w: None); n = len(s.imu_t); s.close(); "
               "print(type(s).__name__, n, time.perf_counter() - t, file=sys.stderr)")


def bench_read_stage(folder: str, rounds: int) -> None:
    """The replay's read stage (source.open_source) streamed and whole, each in a fresh process."""
    import subprocess

    res: dict[str, list] = {"streamed": [], "whole": []}
    for _ in range(rounds):
        for label in ("whole", "streamed"):
            env = {k: v for k, v in os.environ.items() if k != "INSGPS_READ_WHOLE"}
            if label == "whole":
                env["INSGPS_READ_WHOLE"] = "1"
            # through the wrapper (bench/_measure.py): a process forked from this one would inherit its
            # peak RSS (Linux keeps ru_maxrss across exec), the wrapper's child starts small
            p = subprocess.run([sys.executable, "-c", _WRAP, sys.executable, "-c", _READ_STAGE, folder],
                               capture_output=True, text=True, env={**env, "PYTHONPATH": ROOT}, cwd=ROOT)
            rc, _w, peak = p.stdout.split()[-3:]
            kind, n, wall = p.stderr.split()[-3:]
            if p.returncode or int(rc):
                sys.exit(f"read stage failed: {p.stdout[-500:]} {p.stderr[-2000:]}")
            res[label].append((float(wall), int(peak) / 1024.0, kind))
    for label, v in res.items():
        print(f"read stage ({label}, {v[0][2]}, read + load-time checks, fresh process): "
              + ", ".join(f"{w:.2f} s / {m:.0f} MB" for w, m, _k in v))
    med = {k: (statistics.median(w for w, _m, _k in v), statistics.median(m for _w, m, _k in v)) for k, v in res.items()}
    print(f"read stage medians: streamed {med['streamed'][0]:.2f} s / {med['streamed'][1]:.0f} MB peak, whole "
          f"{med['whole'][0]:.2f} s / {med['whole'][1]:.0f} MB peak (load average {os.getloadavg()[0]:.1f})")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("--base", default=None, help="another checkout (its insgps_cli is imported from there)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--kfgins", default=None, help="a KF-GINS binary, run in the same rounds")
    ap.add_argument("--eval", default=None, help="the dataset's eval_nav.py (default: beside the data)")
    a = ap.parse_args()
    print(f"machine: {os.cpu_count()} cores; host speed now: a pure-Python loop of 2e7 additions takes "
          f"{host_speed():.2f} s; load average {os.getloadavg()[0]:.1f}")
    tmp = tempfile.TemporaryDirectory()
    folder = make_run_folder(a.dataset, os.path.join(tmp.name, "run"))
    bench_read(folder, a.rounds)
    bench_read_stage(folder, a.rounds)
    configs = [("this, whole read (INSGPS_READ_WHOLE=1)", ROOT, [], {"INSGPS_READ_WHOLE": "1"}),
               ("this, --export-format csv", ROOT, ["--export-format", "csv"], {}),
               ("this, default export (parquet)", ROOT, [], {})]
    if a.base:
        configs.insert(0, ("base, its default export", os.path.abspath(a.base), [], {}))
    res: dict[str, list] = {c[0]: [] for c in configs}
    sj = os.path.join(tmp.name, "s.json")
    kf_out = os.path.join(tmp.name, "kfgins")
    if a.kfgins:
        os.makedirs(kf_out, exist_ok=True)
        kf_yaml = kfgins_yaml(a.dataset, kf_out, os.path.join(tmp.name, "kfgins.yaml"))
        res["KF-GINS"] = []
    for _ in range(a.rounds):
        if a.kfgins:
            w, m = run_kfgins(a.kfgins, kf_yaml)
            res["KF-GINS"].append(w)
            print(f"KF-GINS: {w:.1f} s wall, peak RSS {m:.1f} MB (load average {os.getloadavg()[0]:.1f})")
        for label, src, extra, env in configs:
            out = os.path.join(tmp.name, "out")
            args = ["replay", folder, "-e", "ekf-closed", "--init", "truth", "--no-recording", "--export", out,
                    "--summary-json", sj, "--force", *extra]
            w, m = run_insgps(args, env={"PYTHONPATH": src, **env}, cwd=src)
            ph = json.load(open(sj)).get("timing", {})
            size = sum(os.path.getsize(os.path.join(out, f)) for f in os.listdir(out)) / 1e6
            res[label].append(w)
            print(f"{label}: {w:.1f} s wall, peak RSS {m:.0f} MB, export {size:.0f} MB (load average "
                  f"{os.getloadavg()[0]:.1f}); phases [s]: "
                  + ", ".join(f"{k[:-2]} {v:.2f}" for k, v in ph.items() if v))
            for f in os.listdir(out):
                os.remove(os.path.join(out, f))
    print("medians [s]: " + ", ".join(f"{k} {statistics.median(v):.1f}" for k, v in res.items()))
    best = statistics.median(res[configs[-1][0]])
    if a.base:
        print(f"base / this (default export): {statistics.median(res[configs[0][0]]) / best:.2f}x")
    csv = statistics.median(res["this, --export-format csv"])
    print(f"CSV export on request: {csv:.1f} s end to end, {csv - best:+.1f} s against the default Parquet export")
    if a.kfgins:
        kf = statistics.median(res["KF-GINS"])
        print(f"this (default export) / KF-GINS, same rounds: {best / kf:.2f} of its time (target <= 0.5)")
        ev = a.eval or os.path.join(os.path.dirname(os.path.abspath(a.dataset)), "eval_nav.py")
        nav = os.path.join(kf_out, "KF_GINS_Navresult.nav")
        if os.path.exists(ev) and os.path.exists(nav):
            import subprocess

            p = subprocess.run([sys.executable, ev, nav, "--truth", os.path.join(a.dataset, "truth.nav")],
                               capture_output=True, text=True)
            try:
                r = json.loads(p.stdout)["skip_0s"]
                print(f"KF-GINS accuracy (eval_nav.py): horizontal {r['horiz_rms_m']:.3f} m, vertical "
                      f"{r['vert_rms_m']:.3f} m, velocity {r['vel_rms_mps']:.4f} m/s, heading {r['heading_rms_deg']:.3f} deg")
            except (ValueError, KeyError):
                print(f"eval_nav.py: {p.stdout[-300:]} {p.stderr[-300:]}")
    for k, v in KFGINS_S.items():
        print(f"against KF-GINS's {v:.1f} s ({k}, its README; not rerun here): {best / v:.2f} of its time")


if __name__ == "__main__":
    main()
