"""Benchmark (issue 20): the consistency of the 15/21/27-state filters in Monte-Carlo campaigns, and
the 15-state filter's accuracy on the synthetic hour against another checkout in the same run.

Campaigns (`insgps montecarlo`'s code: physical tuning from each run's sensor model, truth
initialisation with an initial error drawn from P0, seeds 1..RUNS, ekf-closed), each printed with its
verdict, the time mean of the run-averaged NEES against its N-run band, the fraction of epochs inside
and the NEES per block:

1. figure8 tactical with states = 15, 21 and 27 (target: consistent with 27);
2. circle consumer with states = 15: [filter] bias_model = "markov" (the Gauss-Markov bias states;
   target: consistent), the default single bias state with attitude_reset = "rotate" (conservative by
   the epochs-inside criterion at 20 runs: the instability as a random walk) and with "jacobian" and
   "none" (the previous default) for comparison;
3. circle tactical with states = 15, single and markov (target: still consistent);
4. figure8 tactical with states = 27 and bias_model = "markov" (in "figure8": still consistent);
5. ("smoother", not in the default --only) ekf-rts on circle consumer and tactical, single and markov.

``--hour DATASET`` (the KF-GINS-format synthetic hour of /work/shared/bench/kfgins-hour, made by its
gen_synth.py) and ``--base SRC`` (another checkout, e.g. /work/main): `insgps replay -e ekf-closed
--init truth --export` of the hour with this checkout and with SRC, interleaved, scored by that
directory's eval_nav.py against truth.nav (horizontal / vertical / velocity / heading RMS), and
whether the two solutions are identical.

Usage: python bench/bench_models.py [--runs 20] [--only figure8,consumer,tactical,smoother] [--duration S]
                                    [--hour DATASET --base SRC]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
EVAL = "/work/shared/bench/kfgins-hour/eval_nav.py"

MARKOV = {"bias_model": "markov"}
CAMPAIGNS = {
    "figure8": [("figure8", "tactical", 15, {}), ("figure8", "tactical", 21, {}), ("figure8", "tactical", 27, {}),
                ("figure8", "tactical", 27, MARKOV)],
    "consumer": [("circle", "consumer", 15, MARKOV), ("circle", "consumer", 15, {}),
                 ("circle", "consumer", 15, {"attitude_reset": "jacobian"}),
                 ("circle", "consumer", 15, {"attitude_reset": "none"})],
    "tactical": [("circle", "tactical", 15, {}), ("circle", "tactical", 15, MARKOV)],
    # the RTS smoother (ekf-rts; its NEES with the smoothed P at the fixes), single and markov
    "smoother": [("circle", "consumer", 15, {}, "ekf-rts"), ("circle", "consumer", 15, MARKOV, "ekf-rts"),
                 ("circle", "tactical", 15, {}, "ekf-rts"), ("circle", "tactical", 15, MARKOV, "ekf-rts")],
}


def campaign(scen, preset, states, runs, duration=None, workers=None, extra=None, estimator="ekf-closed"):
    from insgps_cli import montecarlo as mc
    from insgps_cli.sim.setup import build_generation

    kw = {} if duration is None else {"duration": duration}
    setup = build_generation(scen, preset=preset, imu_rate=100.0, no_mag=True, **kw)
    spec = mc.CampaignSpec(setup=setup, estimators=(estimator,), base_seed=1,
                           user_config={"filter": {"states": states, **(extra or {})}})
    mc.warm_jit(spec)
    t0 = time.perf_counter()
    res = mc.run_campaign(spec, runs, workers=workers)
    wall = time.perf_counter() - t0
    s, _ = mc.aggregate(spec, res)
    return s["estimators"][0], wall


def print_campaign(scen, preset, states, e, wall, runs, extra=None, estimator="ekf-closed"):
    tot = e["nees"]["total"]
    opts = "".join(f", {k}={v}" for k, v in (extra or {}).items())
    print(f"{scen} {preset} states={states}{opts}{'' if estimator == 'ekf-closed' else ', ' + estimator}: "
          f"{e['verdict'].upper()}  NEES {tot['time_mean']:.2f} "
          f"(dof {tot['dof']:.0f}, band [{tot['band'][0]:.2f}, {tot['band'][1]:.2f}] for N={tot['runs']}), "
          f"{100 * tot['fraction_inside']:.0f}% of epochs inside; NIS {e['nis']['time_mean']:.2f} "
          f"({100 * e['nis']['fraction_inside']:.0f}% inside); {e['runs_ok']}/{runs} runs ok, {wall:.0f} s")
    print("    blocks: " + ", ".join(f"{b} {v['time_mean']:.2f}/{v['dof']:.0f} ({100 * v['fraction_inside']:.0f}%)"
                                    for b, v in e["nees"].items() if b != "total"))


def hour(dataset, base, rounds=1):
    """(this, base) scores of the hour, and whether the two .nav solutions are identical."""
    sys.path.insert(0, HERE)
    from _measure import run_insgps
    from bench_kfgins_hour import make_run_folder

    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        folder = make_run_folder(dataset, os.path.join(tmp, "run"))
        for r in range(rounds):
            for label, src in (("this", ROOT), ("base", base)):
                d = os.path.join(tmp, f"{label}{r}")
                wall, _ = run_insgps(["replay", folder, "-e", "ekf-closed", "--init", "truth", "--export", d,
                                      "--export-format", "csv", "--no-recording"], env={"PYTHONPATH": src}, cwd=src)
                nav = _to_nav(os.path.join(d, "ekf-closed.csv"), os.path.join(d, "ekf-closed.nav"))
                score = subprocess.run([sys.executable, EVAL, nav, "--truth", os.path.join(dataset, "truth.nav")],
                                       check=True, capture_output=True, text=True).stdout
                out.setdefault(label, []).append((wall, score, open(nav).read()))
    same = all(a[2] == b[2] for a, b in zip(out["this"], out["base"]))
    return out, same


def _to_nav(csv_path, nav_path):
    """The export CSV as an 11-column KF-GINS .nav (week, sow, lat, lon, h, vN, vE, vD, roll, pitch, yaw)."""
    import numpy as np

    with open(csv_path) as f:
        lines = [ln for ln in f if not ln.startswith("#")]
    names = lines[0].strip().split(",")
    data = np.loadtxt(lines[1:], delimiter=",", ndmin=2)
    col = {n: data[:, i] for i, n in enumerate(names)}
    t = col["time"]
    week = np.floor(t / 604800.0)
    sow = t - week * 604800.0
    cols = [week, sow] + [col[c] for c in ("lat", "lon", "h", "v_N", "v_E", "v_D", "roll", "pitch", "yaw")]
    np.savetxt(nav_path, np.column_stack(cols), fmt="%.9f")
    return nav_path


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--only", default="figure8,consumer,tactical")
    ap.add_argument("--duration", type=float, default=None, help="override each scenario's duration [s]")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--hour", default=None, help="the synthetic-hour dataset directory (gen_synth.py --out)")
    ap.add_argument("--base", default=None, help="the checkout to compare the hour against (e.g. /work/main)")
    a = ap.parse_args()
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}; {a.runs} runs per campaign")
    for key in [k for k in a.only.split(",") if k]:
        for scen, preset, states, extra, *est in CAMPAIGNS[key]:
            name = est[0] if est else "ekf-closed"
            e, wall = campaign(scen, preset, states, a.runs, a.duration, a.workers, extra, name)
            print_campaign(scen, preset, states, e, wall, a.runs, extra, name)
            sys.stdout.flush()
    if a.hour:
        if not a.base:
            sys.exit("--hour needs --base SRC (the checkout to compare against)")
        out, same = hour(a.hour, a.base)
        import json

        for label in ("this", "base"):
            wall, score, _ = out[label][0]
            sc = json.loads(score)["skip_0s"]
            print(f"hour, 15 states, {label} ({ROOT if label == 'this' else a.base}): {wall:.1f} s wall; horizontal "
                  f"{sc['horiz_rms_m']:.4f} m, vertical {sc['vert_rms_m']:.4f} m, velocity {sc['vel_rms_mps']:.5f} m/s, "
                  f"heading {sc['heading_rms_deg']:.4f} deg RMS; max horizontal {sc['max_horiz_m']:.3f} m")
        print(f"hour: the two solutions are {'identical' if same else 'DIFFERENT'}; load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
