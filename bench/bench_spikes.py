"""Benchmark of the isolated-spike check (insgps_cli/spikes.py, check id ``imu-spikes``).

``fp``: the false-positive count on logs without corruption: the real datasets of /work/shared/data
(rtklibexplorer drive and walk through their mappings, the VN-310E static log as increments and as
rates) and generated logs (consumer / tactical, 100 / 200 Hz, figure8 and circle, with a car's
vibration: engine harmonics, road roughness, pothole shocks of 3-8 samples, quantisation;
tests/damaged.py vibrate). For each: the rows, the spikes the check finds, and the spikes it would
find with every threshold (K, RATIO, the floors) divided by 2 and by 4 (the margin).

``campaign``: random single-sample corruptions of a KF-GINS dataset's IMU file (one digit of one
dtheta or dv value changed, or a value's exponent; copies in a scratch folder), each replayed with
``-e ekf-closed --no-recording`` (this checkout: repaired) and with ``--accept imu-spikes`` (kept as
read: the behaviour before the check); prints per case the corrupted line, whether the check found
it at that row, the 3-D max and horizontal RMS error of both runs and of the clean dataset, and a
summary (found / missed, tracebacks, multi-line errors, the error figures' medians and maxima).

``implausible``: one KF-GINS IMU line's dv x set beyond the reader's 10 m/s plausibility limit (which
refused the whole file before): repaired by the reader vs the line dropped vs clean: the sum of dv
over the record against the clean one, the next row's accelerometer, the replay's h RMS / 3-D max.

Usage: python bench/bench_spikes.py fp [--data /work/shared/data]
       python bench/bench_spikes.py campaign DATASET [--cases N] [--seed S] [--work DIR]
       python bench/bench_spikes.py implausible DATASET [--line L] [--value V] [--outage S:L] [--work DIR]
"""

from __future__ import annotations

import argparse
import os
import random
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))


def _counts(imu) -> tuple[int, int, int]:
    """Spike rows found at the default thresholds and with every threshold / 2 and / 4."""
    from insgps_cli import spikes as S

    base = (S.K, S.RATIO, dict(S.FLOOR), dict(S.PAIR_FLOOR))
    out = []
    try:
        for f in (1.0, 2.0, 4.0):
            S.K, S.RATIO = base[0] / f, base[1] / f
            S.FLOOR = {k: v / f for k, v in base[2].items()}
            S.PAIR_FLOOR = {k: v / f for k, v in base[3].items()}
            cols = {k: getattr(imu, k) for k in S.FIELDS if getattr(imu, k, None) is not None}
            out.append(S.scan(cols, np.asarray(imu.t, float)).n_rows)
    finally:
        S.K, S.RATIO, S.FLOOR, S.PAIR_FLOOR = base
    return tuple(out)


def _real_logs(data: Path):
    ex = ROOT / "formats" / "examples"
    r = data / "rtklibexplorer-gnss-imu"
    vn = data / "instinct-vn310e-static" / "lckf"
    yield "rtklibexplorer drive (100 Hz, rates)", r / "drive_0708", {"mapping": str(ex / "rtklibexplorer-drive.toml")}
    yield "rtklibexplorer walk (167 Hz, rates)", r / "walk_0827", {"mapping": str(ex / "rtklibexplorer-walk.toml")}
    yield "VN-310E static (50 Hz, increments)", vn, {"mapping": str(ex / "instinct-vn310e.toml")}
    text = (ex / "instinct-vn310e.toml").read_text()
    text = re.sub(r"dtheta = \[.*\]\ndv = \[.*\]\ndt = .*\n",
                  'gyro = ["IMU::UncompGyro::X [rad/s]", "IMU::UncompGyro::Y [rad/s]", "IMU::UncompGyro::Z [rad/s]"]\n'
                  'accel = ["IMU::UncompAccel::X [m/s^2]", "IMU::UncompAccel::Y [m/s^2]", "IMU::UncompAccel::Z [m/s^2]"]\n',
                  text)
    text = re.sub(r'dtheta = "deg"\ndv = "m/s"\ndt = "s"\n', 'gyro = "rad/s"\naccel = "m/s^2"\n', text)
    p = Path(tempfile.mkdtemp(prefix="spikes-vn-")) / "vn-rates.toml"
    p.write_text(text)
    yield "VN-310E static (50 Hz, uncompensated rates)", vn, {"mapping": str(p)}


def _generated():
    import damaged as D
    from insgps_cli.sim import gnss, sensors
    from insgps_cli.sim.generate import generate
    from insgps_cli.sim.trajectory import scenario

    for sc, preset, rate, dur in (("figure8", "consumer", 100.0, 240.0), ("figure8", "consumer", 200.0, 240.0),
                                  ("figure8", "tactical", 200.0, 240.0), ("circle", "tactical", 100.0, 300.0),
                                  ("static", "consumer", 100.0, 120.0)):
        lg = generate(scenario(sc, duration=dur), imu_rate=rate, imu_spec=sensors.get_preset(preset), preset_name=preset,
                      gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic", mag_spec=None, seed=5)
        tag = f"{sc} {preset} {rate:g} Hz {dur:g} s"
        yield f"generated {tag}", lg.imu
        yield f"generated {tag} + car vibration", D.vibrate(lg, seed=1).imu
        yield f"generated {tag} + strong vibration, 2-6 g shocks, quantised", D.vibrate(
            lg, seed=2, engine=3.0, road=1.5, shock_every=1.0, shock_g=(2.0, 6.0), quantum=(0.0024, 0.0011)).imu


def fp(data: Path):
    from insgps_cli.io import read_log
    from insgps_cli.validate import validate

    print(f"{'log':66s} {'rows':>8s} {'found':>6s} {'thr/2':>6s} {'thr/4':>6s}")
    for name, path, opts in _real_logs(data):
        log = read_log(path, **opts)
        rep = validate(log, path)
        c = _counts(rep.log.imu) if not rep.facts["imu_spikes"]["rows"] else _counts(log.imu)
        print(f"{name:66s} {len(log.imu.t):8d} {rep.facts['imu_spikes']['rows']:6d} {c[1]:6d} {c[2]:6d}", flush=True)
    for name, imu in _generated():
        from insgps_cli.log import Log

        rep = validate(Log(imu=imu), "gen")
        c = _counts(imu)
        print(f"{name:66s} {len(imu.t):8d} {rep.facts['imu_spikes']['rows']:6d} {c[1]:6d} {c[2]:6d}", flush=True)


# ------------------------------------------------------------------------------------------ campaign
def _corrupt(line: str, rng: random.Random) -> tuple[str, str]:
    """One value of an IMU line (a dtheta or dv column) with one digit changed or its exponent moved."""
    parts = line.split()
    j = rng.randrange(1, 7)
    v = parts[j]
    kind = rng.choice(["first digit", "another digit", "exponent"])
    if kind == "exponent" and "e" in v.lower():
        m, e = re.split("[eE]", v)
        v2 = f"{m}e{int(e) + rng.choice([1, 2, 3])}"
    else:
        pos = [k for k, ch in enumerate(v.lower().split("e")[0]) if ch.isdigit()]
        k = pos[0] if kind == "first digit" else rng.choice(pos[1:6])
        v2 = v[:k] + str((int(v[k]) + rng.randrange(1, 10)) % 10) + v[k + 1:]
    parts[j] = v2
    return " ".join(parts), f"col {j} {v} -> {v2}"


def _replay(d, extra=()):
    ins = [sys.executable, "-m", "insgps_cli.cli"]
    r = subprocess.run([*ins, "replay", str(d), "-e", "ekf-closed", "--no-recording", *extra], capture_output=True,
                       text=True, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=900)
    out = r.stdout + r.stderr
    m = re.search(r"horizontal position RMS ([\d.]+) m, 3-D max ([\d.]+) m", out)
    rows = re.findall(r"spikes?.*?first: row (\d+)", out)
    # the outage table's rows: start - end, N, E, horizontal, height, 3-D drift
    outs = [tuple(float(x) for x in o) for o in
            re.findall(r"\n\s+[\d.]+ – [\d.]+\s+[\d.]+\s+[\d.]+\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)", out)]
    return {"rc": r.returncode, "tb": "Traceback" in out, "h_rms": float(m.group(1)) if m else None,
            "max": float(m.group(2)) if m else None, "row": int(rows[0]) if rows else None,
            "err": [x for x in r.stderr.splitlines() if "error" in x.lower()], "anchors": out.count("re-anchored"),
            "outages": outs}


def campaign(ds: Path, cases: int, seed: int, work: Path | None):
    rng = random.Random(seed)
    work = Path(work or tempfile.mkdtemp(prefix="spikes-campaign-"))
    imu_name = next(p.name for p in ds.iterdir() if p.name.lower().startswith("imu"))
    lines = (ds / imu_name).read_text().split("\n")
    clean = _replay(ds)
    print(f"clean: h RMS {clean['h_rms']} m, 3-D max {clean['max']} m, {clean['anchors']} re-anchor lines")
    res = []
    for c in range(cases):
        d = work / f"case{c}"
        shutil.rmtree(d, ignore_errors=True)
        shutil.copytree(ds, d)
        k = rng.randrange(2, len(lines) - 3)
        new, what = _corrupt(lines[k], rng)
        (d / imu_name).write_text("\n".join(lines[:k] + [new] + lines[k + 1:]))
        a, b = _replay(d), _replay(d, ["--accept", "imu-spikes"])
        found = a["row"] == k + 1
        res.append((a, b, found))
        print(f"case {c:3d} line {k + 1:6d} {what:52s} found={'yes' if found else ('row ' + str(a['row']) if a['row'] else 'no '):4s} "
              f"repaired: max {a['max']} RMS {a['h_rms']} ({a['anchors']} re-anchors) | kept: max {b['max']} RMS "
              f"{b['h_rms']} ({b['anchors']}) rc {a['rc']}/{b['rc']}{' TRACEBACK' if a['tb'] or b['tb'] else ''}",
              flush=True)
        shutil.rmtree(d, ignore_errors=True)
    tb = sum(a["tb"] or b["tb"] for a, b, _ in res)
    multi = sum((a["rc"] != 0 and len(a["err"]) != 1) or (b["rc"] != 0 and len(b["err"]) != 1) for a, b, _ in res)
    nf = sum(f for *_, f in res)
    ok = [(a, b) for a, b, _ in res if a["max"] is not None and b["max"] is not None]
    print(f"\n{len(res)} cases: found at the corrupted row {nf}, not found {len(res) - nf}; tracebacks {tb}, "
          f"failed runs without exactly one error line {multi}")
    if ok:
        for key in ("max", "h_rms"):
            x = np.array([a[key] for a, _ in ok])
            y = np.array([b[key] for _, b in ok])
            print(f"{key:6s} repaired: median {np.median(x):.3f} max {x.max():.3f} | kept as read: median "
                  f"{np.median(y):.3f} max {y.max():.3f} | clean {clean[key]}")


# ------------------------------------------------------------------------------------------ implausible
def implausible(ds: Path, line: int, value: float, work: Path | None, outage: str | None):
    """One KF-GINS IMU line's dv x set beyond the reader's 10 m/s plausibility limit: read (the reader
    repairs it from its neighbours), against the same line dropped and the clean dataset: the
    integrated specific force (the sum of dv over the record, body axes) and the replay's figures."""
    from insgps_cli.io import read_log

    work = Path(work or tempfile.mkdtemp(prefix="spikes-implausible-"))
    imu_name = next(p.name for p in ds.iterdir() if p.name.lower().startswith("imu"))
    lines = (ds / imu_name).read_text().split("\n")
    k = line - 1
    f = lines[k].split()
    print(f"line {line}: dv x {f[4]} -> {value!r} m/s" + (f"; GNSS outage {outage}" if outage else ""))
    f[4] = repr(value)
    variants = {"clean": lines, "repaired": lines[:k] + [" ".join(f)] + lines[k + 1:],
                "line dropped": lines[:k] + lines[k + 1:]}
    logs, res = {}, {}
    for name, text in variants.items():
        d = work / name.replace(" ", "_")
        shutil.rmtree(d, ignore_errors=True)
        shutil.copytree(ds, d)
        (d / imu_name).write_text("\n".join(text))
        logs[name] = read_log(d)
        res[name] = _replay(d, ["--gnss-outage", outage] if outage else [])
    c = logs["clean"].imu
    sc = np.sum(c.dv, axis=0)
    print(f"{'':14s} {'sum dv - clean [m/s] (x, y, z)':36s} {'accel z at the next row [m/s^2]':32s} h RMS / 3-D max [m]"
          + ("   outage drift horizontal / height / 3-D [m]" if outage else ""))
    for name, lg in logs.items():
        i = lg.imu
        dsum = np.sum(i.dv, axis=0) - sc
        j = int(np.searchsorted(i.t, c.t[k] + 1e-9))          # the row after the corrupted one
        print(f"{name:14s} {np.array2string(dsum, precision=6, floatmode='fixed'):36s} "
              f"{i.accel[j, 2]:10.4f} (clean {c.accel[k + 1, 2]:.4f})      {res[name]['h_rms']} / {res[name]['max']}"
              f"{'  rc ' + str(res[name]['rc']) if res[name]['rc'] else ''}"
              + ("   " + "; ".join(" / ".join(f"{x:.3f}" for x in o) for o in res[name]["outages"]) if outage else ""))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("fp")
    p.add_argument("--data", default="/work/shared/data")
    p = sub.add_parser("campaign")
    p.add_argument("dataset")
    p.add_argument("--cases", type=int, default=30)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--work")
    p = sub.add_parser("implausible")
    p.add_argument("dataset")
    p.add_argument("--line", type=int, default=8001)
    p.add_argument("--value", type=float, default=48.9)
    p.add_argument("--outage", help="a --gnss-outage START:LENGTH around the line (the drift it causes)")
    p.add_argument("--work")
    a = ap.parse_args()
    print(f"load {os.getloadavg()[0]:.1f}")
    if a.cmd == "fp":
        fp(Path(a.data))
    elif a.cmd == "implausible":
        implausible(Path(a.dataset), a.line, a.value, a.work, a.outage)
    else:
        campaign(Path(a.dataset), a.cases, a.seed, a.work)


if __name__ == "__main__":
    main()
