"""Analysis benchmark (issue 20): how much of the 15-state filter's optimism on the circle with the consumer
IMU is the second-order (curvature) term of the specific-force error that the first-order model drops.

On a steady turn the body specific force f_b is constant, so an accelerometer-bias error perpendicular to it
is unobservable (traded against a body-fixed tilt); the data pin the navigation-frame specific force, whose
error is, to second order,

    d f^n = -phi x f^n + C db + q,   q = -phi x (C db) + 1/2 phi x (phi x f^n)

(phi the attitude error, db the bias error, truth minus estimate, C = C_b^n). The first-order filter folds
the unmodelled q into its bias estimate along the well-observed directions (along f: |db_perp|^2 / (2|f|),
~80 ug for the 12.75 mg perpendicular error of seed 19, whose sigma there is 6 ug). This script runs the
campaign of `insgps montecarlo` (truth init with an error drawn from P0, seeds 1.., ekf-closed) and prints
the time mean of the run-averaged NEES and the fraction of epochs in the N-run band for the filter's own P
and with a Schmidt "consider" covariance of q added to the accelerometer-bias block, from the filter's own P
(x = (phi, C db) ~ N(0, S): Cov(q_i, q_j) = 2 tr(A_i S A_j S) with q_i = x^T A_i x):

* ``f-direction``: only along f_est, Var(|db_perp|^2 / (2|f|)) = tr(P_perp^2) / (2|f|^2);
* ``general``: P_ba += C^T Cov(q) C (every direction).

Nothing here changes the filter: it measures what a reported covariance with the curvature would give. First
it checks the moment formula against sampling of the exact nonlinear error (rotations by scipy).

Usage: python bench/bench_curvature.py [--runs 20] [--start 0] [--bias-instability-off] [--markov]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import numpy as np

MG = 9.80665e-3


def quad_forms(f_n):
    """A (3, 6, 6): q_i = x^T A_i x for x = (phi, beta), q = -phi x beta + 1/2 phi x (phi x f_n)."""
    A = np.zeros((3, 6, 6))
    eps = np.zeros((3, 3, 3))
    eps[0, 1, 2] = eps[1, 2, 0] = eps[2, 0, 1] = 1.0
    eps[0, 2, 1] = eps[2, 1, 0] = eps[1, 0, 2] = -1.0
    for i in range(3):
        A[i, :3, 3:] = -0.5 * eps[i]
        A[i, 3:, :3] = -0.5 * eps[i].T
        e = np.eye(3)[i]
        A[i, :3, :3] = 0.5 * (0.5 * (np.outer(e, f_n) + np.outer(f_n, e)) - f_n[i] * np.eye(3))
    return A


def q_cov(S, f_n):
    """Cov(q) (3, 3) for x ~ N(0, S) (6, 6)."""
    AS = quad_forms(f_n) @ S
    return np.array([[2.0 * np.trace(AS[a] @ AS[b]) for b in range(3)] for a in range(3)])


def self_check(rng):
    """The moment formula against the sample covariance of the exact second-order remainder,
    Exp(-phi)(f + beta) - f - (-phi x f + beta), for degree-level attitude and mg-level bias errors."""
    from scipy.spatial.transform import Rotation

    f = np.array([0.3, 2.0, -9.8])
    L = rng.normal(size=(6, 6)) * np.r_[np.full(3, 0.01), np.full(3, 0.05)][:, None]
    S = L @ L.T
    x = rng.multivariate_normal(np.zeros(6), S, size=200_000)
    phi, beta = x[:, :3], x[:, 3:]
    q = Rotation.from_rotvec(-phi).apply(f + beta) - f - (-np.cross(phi, f) + beta)
    ref = np.cov(q.T)
    got = q_cov(S, f)
    mean_ref, mean_got = q.mean(axis=0), np.einsum("kij,ji->k", quad_forms(f), S)
    return (np.abs(got - ref).max() / np.abs(ref).max(), np.abs(mean_got - mean_ref).max() / np.abs(mean_ref).max())


def run_one(spec, i):
    from insgps_cli import estimators as est
    from insgps_cli import metrics
    from insgps_cli import montecarlo as mc
    from insgps_cli.estimators.init import initial_state, perturb_initial_state
    from insgps_cli.rotation import quat_to_dcm

    seed = spec.seed(i)
    log = spec.setup.generate(seed)
    cfg, _, _ = mc.resolve_config(spec, log)
    init = perturb_initial_state(initial_state(log, cfg, "truth"), seed)
    res = est.get("ekf-closed")(log, cfg, init, "ekf-closed")
    t, _, e, P = metrics.state_errors(metrics.error_series(res, log.truth), res, full_p=True)
    P = P[:, :15, :15]                         # (markov: the 15 states' marginal, as the NEES)
    k_res = np.searchsorted(res.t, t - 1e-9)
    k_imu = np.minimum(np.searchsorted(log.imu.t, t - 1e-9), len(log.imu.t) - 1)
    _, dv = log.imu.increments()
    dt = np.diff(log.imu.t, prepend=log.imu.t[0] - (log.imu.t[1] - log.imu.t[0]))
    f_b = dv[k_imu] / dt[k_imu, None] - res.bias_accel[k_res]     # the compensated specific force
    out = {k: np.empty(len(t)) for k in ("raw", "fdir", "general", "ba_raw", "ba_fdir", "ba_general")}
    for k in range(len(t)):
        Pk, ek = P[k], e[k]
        Pb, eb = Pk[9:12, 9:12], ek[9:12]
        fn = np.linalg.norm(f_b[k])
        u = f_b[k] / fn
        Pp = Pb - np.outer(Pb @ u, Pb @ u) / (u @ Pb @ u)
        P1 = Pk.copy()
        P1[9:12, 9:12] += np.trace(Pp @ Pp) / (2 * fn * fn) * np.outer(u, u)
        C = quat_to_dcm(res.quat[k_res[k]])
        S = np.zeros((6, 6))
        S[:3, :3] = Pk[6:9, 6:9]
        S[:3, 3:] = Pk[6:9, 9:12] @ C.T
        S[3:, :3] = S[:3, 3:].T
        S[3:, 3:] = C @ Pb @ C.T
        P2 = Pk.copy()
        P2[9:12, 9:12] += C.T @ q_cov(S, C @ f_b[k]) @ C
        for name, Pm in (("raw", Pk), ("fdir", P1), ("general", P2)):
            out[name][k] = ek @ np.linalg.solve(Pm, ek)
            out["ba_" + name][k] = eb @ np.linalg.solve(Pm[9:12, 9:12], eb)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--start", type=int, default=0, help="first run index (seed = index + 1)")
    ap.add_argument("--bias-instability-off", action="store_true",
                    help="the generator's bias instabilities off (biases are random constants)")
    ap.add_argument("--markov", action="store_true", help='[filter] bias_model = "markov"')
    a = ap.parse_args()
    from scipy.stats import chi2

    from insgps_cli import montecarlo as mc
    from insgps_cli.sim.setup import build_generation

    rel_cov, rel_mean = self_check(np.random.default_rng(1))
    print(f"moment formula vs 200k samples of the exact remainder: covariance {rel_cov:.3f}, mean {rel_mean:.3f} "
          "(max relative difference; sampling error ~0.01)")
    setup = build_generation("circle", preset="consumer", imu_rate=100.0, no_mag=True)
    if a.bias_instability_off:
        setup = dataclasses.replace(setup, imu_spec=dataclasses.replace(
            setup.imu_spec, gyro_bias_instability=0.0, accel_bias_instability=0.0))
    filt = {"states": 15, **({"bias_model": "markov"} if a.markov else {})}
    spec = mc.CampaignSpec(setup=setup, estimators=("ekf-closed",), base_seed=1, user_config={"filter": filt})
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}; circle consumer, {a.runs} runs "
          f"from seed {a.start + 1}{', bias instability off' if a.bias_instability_off else ''}"
          f"{', markov' if a.markov else ''}")
    t0 = time.perf_counter()
    runs = [run_one(spec, i) for i in range(a.start, a.start + a.runs)]
    n = min(len(r["raw"]) for r in runs)
    lo, hi = chi2.ppf(0.025, a.runs * 15) / a.runs, chi2.ppf(0.975, a.runs * 15) / a.runs
    for name, label in (("raw", "the filter's P"), ("fdir", "+ consider along f"), ("general", "+ consider, general")):
        m = np.mean([r[name][:n] for r in runs], axis=0)
        mb = np.mean([r["ba_" + name][:n] for r in runs], axis=0)
        print(f"{label:>22}: NEES {m.mean():.2f} (band [{lo:.2f}, {hi:.2f}]), {100 * np.mean((m >= lo) & (m <= hi)):.0f}% "
              f"of epochs inside; accel-bias block {mb.mean():.2f}/3")
    print(f"{time.perf_counter() - t0:.0f} s, load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
