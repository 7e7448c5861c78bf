"""Recovery after GNSS outages on a real drive (issue 16 §2): how fast the closed-loop EKF is back
on the GNSS after each outage, and how many fixes its gate refuses meanwhile.

    python bench/bench_recovery.py [--data DIR] [--outage 60:30:90] [--baseline-src CHECKOUT]

Runs ``insgps replay DATA --mapping formats/examples/rtklibexplorer-drive.toml --config
formats/examples/rtklibexplorer-drive-tuning.toml -e ekf-closed --gnss-outage SCHEDULE --export``
(this checkout, and with ``--baseline-src`` a second checkout, e.g. a ``git worktree`` of main, in
the same run) and measures, against the log's own RTK fixes (the held-back ones inside the
outages, the used ones between them) at the antenna (the solution moved by C_b^n · lever arm):

* horizontal RMS error in each stretch between two outages, from 2 s after the outage end to the
  next outage start, at every IMU epoch (the fixes interpolated linearly between consecutive
  fixes at most 0.3 s apart), and over all stretches pooled;
* fixes rejected by the gate (the summary's count);
* the maximum horizontal drift in each outage (held-back fixes, plus the solution just before the
  first returning fix is applied) and the RMS of these maxima (windows cut short by the end of
  the log left out);
* the recovery time after each outage: from the outage end until the horizontal error is within
  the filter's settled level for 1 s, the level being the 95th percentile of the error 10 s or
  more after the outages (the GNSS noise as this filter on this car reaches it; at least 3 sigma_h
  of the fixes, sigma_h = RMS of their N and E sigmas after the tuning's floors).

Computed here from the exported solution, not from the summary's own outage figures, so that a
change of the metric code does not change the benchmark. The host is shared: figures of time are
not taken; host_speed is printed for reference.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
sys.path.insert(0, ROOT)

from _measure import host_speed, run_insgps  # noqa: E402

DATA = "/work/shared/data/rtklibexplorer-gnss-imu/drive_0708"
MAPPING = os.path.join(ROOT, "formats", "examples", "rtklibexplorer-drive.toml")
TUNING = os.path.join(ROOT, "formats", "examples", "rtklibexplorer-drive-tuning.toml")


def _replay(data, schedule, src, workdir, tag):
    out = os.path.join(workdir, tag)
    summ = os.path.join(workdir, tag + ".json")
    env = {"NUMBA_CACHE_DIR": os.environ.get("NUMBA_CACHE_DIR", "") + ("-" + tag if src else "")} \
        if os.environ.get("NUMBA_CACHE_DIR") else None
    run_insgps(["replay", data, "--mapping", MAPPING, "--config", TUNING, "-e", "ekf-closed",
                "--gnss-outage", schedule, "--no-recording", "--export", out, "--export-format", "csv",
                "--summary-json", summ],
               env=env, cwd=src)
    with open(summ) as f:
        summary = json.load(f)
    return os.path.join(out, "ekf-closed.csv"), summary


def _read_export(path):
    with open(path) as f:
        head = json.loads(f.readline().split(":", 1)[1])
        lines = [ln for ln in f if not ln.startswith("#")]
    arr = np.genfromtxt(lines, delimiter=",", names=True)
    t = arr["time"] - head["t0_ns"] / 1e9
    q = np.column_stack([arr["qw"], arr["qx"], arr["qy"], arr["qz"]])
    return t, np.radians(arr["lat"]), np.radians(arr["lon"]), arr["h"], q, head["t0_ns"]


def _measure(export, summary, gps, windows, lever, floor):
    from insgps_cli import earth, rotation

    t, lat, lon, h, q, _ = export
    c = rotation.quat_to_dcm(q)
    la = np.einsum("nij,j->ni", c, lever)                  # antenna offset, NED [m]
    rm, rn = earth.radii(lat)
    lat_a = lat + la[:, 0] / (rm + h)
    lon_a = lon + la[:, 1] / ((rn + h) * np.cos(lat))

    def err_at(tq, glat, glon, side="right"):
        """horizontal error of the solution at times tq; side='left': the last epoch before tq (the
        solution before a fix at tq is applied)"""
        if side == "left":
            k = np.clip(np.searchsorted(t, tq - 1e-9) - 1, 0, len(t) - 1)
            sl, so, sh = lat_a[k], lon_a[k], h[k]
        else:
            sl, so, sh = np.interp(tq, t, lat_a), np.interp(tq, t, lon_a), np.interp(tq, t, h)
        rmq, rnq = earth.radii(glat)
        return np.hypot((sl - glat) * (rmq + sh), (so - glon) * (rnq + sh) * np.cos(glat))

    gt, glat, glon = gps.t, gps.lat, gps.lon
    sig = np.sqrt(np.maximum(np.diagonal(gps.pos_cov, axis1=1, axis2=2)[:, :2], np.asarray(floor[:2]) ** 2))
    sig_h = np.sqrt(np.mean(sig ** 2, axis=1))
    # the reference at every IMU epoch: fixes interpolated between neighbours <= 0.3 s apart
    k = np.searchsorted(gt, t) - 1
    ok = (k >= 0) & (k < len(gt) - 1)
    kk = np.clip(k, 0, len(gt) - 2)
    ok &= (gt[kk + 1] - gt[kk]) <= 0.3
    w = np.where(ok, (t - gt[kk]) / np.maximum(gt[kk + 1] - gt[kk], 1e-9), 0.0)
    rlat = glat[kk] + w * (glat[kk + 1] - glat[kk])
    rlon = glon[kk] + w * (glon[kk + 1] - glon[kk])
    rs = sig_h[kk] + w * (sig_h[kk + 1] - sig_h[kk])
    rmr, rnr = earth.radii(rlat)
    e_h = np.hypot((lat_a - rlat) * (rmr + h), (lon_a - rlon) * (rnr + h) * np.cos(rlat))
    e_h[~ok] = np.nan

    t_end = float(t[-1])
    stretches, drifts, cut = [], [], []
    settled = np.zeros(len(t), dtype=bool)
    for i, (a, b) in enumerate(windows):
        nxt = windows[i + 1][0] if i + 1 < len(windows) else t_end
        inw = (gt >= a) & (gt < b)
        d = list(err_at(gt[inw], glat[inw], glon[inw]))
        after = np.flatnonzero(gt >= b)
        if len(after) and b < t_end:
            j = after[0]
            d.append(float(err_at(np.array([gt[j]]), glat[j:j + 1], glon[j:j + 1], side="left")[0]))
        drifts.append(max(d) if d else np.nan)
        cut.append(b >= t_end - 1e-6 or not len(after))
        if i + 1 < len(windows):
            m = (t >= b + 2.0) & (t < nxt) & np.isfinite(e_h)
            stretches.append(e_h[m])
        settled |= (t >= b + 10.0) & (t < nxt) & np.isfinite(e_h)
    # the filter's own settled level: 95th percentile of the error 10 s or more after an outage
    level = max(float(np.percentile(e_h[settled], 95)), 3.0 * float(np.median(sig_h)))
    recov = []
    for i, (a, b) in enumerate(windows):
        nxt = windows[i + 1][0] if i + 1 < len(windows) else t_end
        m = np.flatnonzero((t >= b) & (t < nxt) & np.isfinite(e_h))
        if not len(m):
            recov.append(np.nan)
            continue
        above = e_h[m] > level
        # first epoch from which the error stays within the level for 1 s
        r = np.nan
        for k0 in np.flatnonzero(~above):
            k1 = np.searchsorted(t[m], t[m][k0] + 1.0)
            if not above[k0:k1].any():
                r = float(t[m][k0] - b)
                break
        recov.append(r)
    est = summary["estimators"][0]
    keep = [x for x, c_ in zip(drifts, cut) if not c_]
    return {
        "stretch_rms_m": [float(np.sqrt(np.mean(s ** 2))) for s in stretches],
        "between_rms_m": float(np.sqrt(np.mean(np.concatenate(stretches) ** 2))),
        "fixes_rejected": est["gps"]["rejected"], "fixes_considered": est["gps"]["available"],
        "max_drift_m": drifts, "cut_short": cut,
        "rms_max_drift_m": float(np.sqrt(np.mean(np.square(keep)))),
        "recovery_s": recov, "settled_level_m": level,
        "warnings": [w for w in est.get("warnings", [])],
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default=DATA)
    ap.add_argument("--outage", default="60:30:90", help="START:LENGTH:PERIOD [s]")
    ap.add_argument("--baseline-src", default=None, help="a second checkout to measure in the same run")
    a = ap.parse_args()
    if not os.path.isdir(a.data):
        sys.exit(f"{a.data}: not found (the rtklibexplorer drive_0708 folder)")
    from insgps_cli import config as cfgmod
    from insgps_cli.io import read_log
    from insgps_cli.outages import outage_windows

    log = read_log(a.data, mapping=MAPPING)
    doc, _ = cfgmod.resolve(None, cfgmod.load_toml(TUNING), TUNING, None)
    lever = np.asarray(doc["gps"]["lever_arm"], dtype=float)
    floor = np.asarray(doc["gps"].get("min_sigma_pos", [0.0, 0.0, 0.0]), dtype=float)
    s, ln, per = (float(x) for x in a.outage.split(":"))
    windows = outage_windows(s, ln, per, float(log.imu.t[-1]))
    print(f"host_speed {host_speed():.2f} s (shared host)")
    print(f"log {a.data}: {len(log.gps.t)} fixes; outages {a.outage} -> {len(windows)} windows")
    runs = [("this", None)] + ([("baseline", os.path.abspath(a.baseline_src))] if a.baseline_src else [])
    with tempfile.TemporaryDirectory() as wd:
        for tag, src in runs:
            exp, summ = _replay(a.data, a.outage, src, wd, tag)
            r = _measure(_read_export(exp), summ, log.gps, windows, lever, floor)
            print(f"== {tag}{' (' + src + ')' if src else ''}")
            print("   horizontal RMS between outages (from 2 s after each end): "
                  + ", ".join(f"{x:.3f}" for x in r["stretch_rms_m"]) + f" m; pooled {r['between_rms_m']:.3f} m")
            print(f"   fixes rejected by the gate: {r['fixes_rejected']} of {r['fixes_considered']}")
            print("   max horizontal drift per outage: " + ", ".join(
                f"{x:.2f}{' (cut short)' if c else ''}" for x, c in zip(r["max_drift_m"], r["cut_short"]))
                + f" m; RMS of the maxima {r['rms_max_drift_m']:.2f} m")
            print(f"   recovery after each outage end (error within {r['settled_level_m']:.3f} m for 1 s): "
                  + ", ".join(f"{x:.2f}" for x in r["recovery_s"]) + " s")


if __name__ == "__main__":
    main()
