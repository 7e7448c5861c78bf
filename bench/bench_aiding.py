"""Aiding (issue 19): GNSS-outage drift with and without the land-vehicle constraints, in one run.

    python bench/bench_aiding.py [--skip-car] [--skip-walk]

1. rtklibexplorer drive (a real car, consumer MEMS, RTK fixes as reference), 30 s outages every
   90 s from 60 s (``--gnss-outage 60:30:90``), ekf-closed with the example tuning
   (formats/examples/rtklibexplorer-drive-tuning.toml): no aiding, ``--aiding nhc``, ``--aiding
   nhc,zupt``: RMS over the outages of the per-outage max 3-D drift against the held-back fixes
   (``rms_max_3d_norm_m``, the figure of issue 19: 75.6 m on main without aiding; target <= 15 m,
   goal 10 m), the KF-GINS Table 2 horizontal figure and the per-outage maxima.
2. Simulated car (``insgps generate car``: flat roads, no sideslip, an odometer at 10 Hz with a
   drawn 1 % scale factor and 0.05 m/s noise), 60 s outages every 120 s from 90 s, against truth:
   no aiding against ``--aiding nhc,odometer`` (target: drift at least 5x smaller) and
   ``nhc,zupt,odometer``.
3. The walk (rtklibexplorer walk_0827, handheld, RTKLIB fix/float), 15 s outages every 30 s from
   30 s: no aiding against ``--aiding zupt`` (bounded? the per-outage maxima).

Figures come from each replay's --summary-json (computed by metrics.outage_drift against the
held-back fixes or the truth). Wall times are printed for reference only (shared host).
"""

from __future__ import annotations

import json
import os
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
sys.path.insert(0, ROOT)

from _measure import host_speed, run_insgps  # noqa: E402

DATA = "/work/shared/data/rtklibexplorer-gnss-imu"
EX = os.path.join(ROOT, "formats", "examples")


def _run(args, tmp, tag, aiding):
    sj = os.path.join(tmp, f"{tag}.json")
    extra = ["--aiding", aiding] if aiding else ["--aiding", "none"]
    wall, _ = run_insgps(["replay", *args, "-e", "ekf-closed", "--no-recording", "--summary-json", sj, "--force",
                          *extra])
    with open(sj) as f:
        e = json.load(f)["estimators"][0]
    t2 = e["outages"]["kfgins_table2"]
    return {"rms3d": t2["rms_max_3d_norm_m"], "horiz": t2["horizontal_m"],
            "per": [round(w["max_3d"], 2) for w in e["outages"]["windows"]], "wall": wall, "aiding": e.get("aiding"),
            "nees": (e.get("nees") or {}).get("mean")}


def _table(label, args, tmp, variants, base=None):
    rows = {}
    for v in variants:
        r = rows[v] = _run(args, tmp, f"{label}-{v or 'none'}".replace(",", "+").replace(" ", "_"), v)
        print(f"{label}, aiding {v or 'none':<20}: RMS of per-outage max 3-D drift {r['rms3d']:8.3f} m, Table 2 "
              f"horizontal {r['horiz']:8.3f} m, wall {r['wall']:.1f} s" + (f", mean NEES {r['nees']:.2f}"
                                                                            if r["nees"] is not None else ""))
        print(f"      per outage [m]: {r['per']}")
        for src, a in (r["aiding"] or {}).items():
            if src != "still":
                print(f"      {src}: {a['accepted']}/{a['updates']} used, mean NIS {a['mean_nis']} (dof {a['dof']})"
                      + (f", scale {100 * a['scale_factor']:+.3f} %" if "scale_factor" in a else "")
                      + (f" (truth {100 * a['scale_factor_truth']:+.3f} %, {a['scale_factor_error_sigmas']:+.1f} sigma)"
                         if "scale_factor_error_sigmas" in a else ""))
    if base is not None:
        b = rows[base[0]]["rms3d"]
        for v in base[1:]:
            print(f"   {label}: drift ratio none / {v} = {b / rows[v]['rms3d']:.2f}")
    return rows


def main():
    print(f"host speed: a pure-Python loop of 2e7 additions takes {host_speed():.2f} s")
    with tempfile.TemporaryDirectory() as tmp:
        drive = os.path.join(DATA, "drive_0708")
        if os.path.isdir(drive):
            args = [drive, "--mapping", os.path.join(EX, "rtklibexplorer-drive.toml"), "--config",
                    os.path.join(EX, "rtklibexplorer-drive-tuning.toml"), "--gnss-outage", "60:30:90"]
            rows = _table("drive 60:30:90", args, tmp, ["", "nhc", "nhc,zupt"], base=["", "nhc", "nhc,zupt"])
            r = rows["nhc,zupt"]["rms3d"]
            print(f"   drive target (nhc,zupt): {r:.2f} m against <= 15 m (goal 10 m): "
                  f"{'met' if r <= 15 else 'NOT met'}{', goal met' if r <= 10 else ''}")
        else:
            print(f"drive: skipped ({drive} not found)")
        if "--skip-car" not in sys.argv:
            car = os.path.join(tmp, "car.mcap")
            run_insgps(["generate", "car", "--preset", "consumer", "-o", car, "--seed", "1"])
            _table("car 90:60:120", [car, "--gnss-outage", "90:60:120"], tmp, ["", "nhc,odometer", "nhc,zupt,odometer"],
                   base=["", "nhc,odometer", "nhc,zupt,odometer"])
        walk = os.path.join(DATA, "walk_0827")
        if "--skip-walk" not in sys.argv and os.path.isdir(walk) and os.path.exists(os.path.join(EX, "rtklibexplorer-walk.toml")):
            args = [walk, "--mapping", os.path.join(EX, "rtklibexplorer-walk.toml"), "--gnss-outage", "30:15:30"]
            if os.path.exists(os.path.join(EX, "rtklibexplorer-walk-tuning.toml")):
                args += ["--config", os.path.join(EX, "rtklibexplorer-walk-tuning.toml")]
            _table("walk 30:15:30", args, tmp, ["", "zupt"], base=["", "zupt"])


if __name__ == "__main__":
    main()
