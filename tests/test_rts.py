"""ekf-rts: the backward pass against an independent batch least-squares solution of the same
linear-Gaussian model (where the RTS smoother is exact), and the smoother on a generated log."""

import math

import numpy as np
import pytest
import scipy.linalg as sla

pytest.importorskip("numba")

from insgps_cli.estimators import _rts_kernel as kn  # noqa: E402
from insgps_cli.estimators._ekf_kernel import F_COL, F_PTR  # noqa: E402
from insgps_cli.estimators.error_model import noise_gqg, system_matrix  # noqa: E402
from insgps_cli.rotation import euler_to_dcm  # noqa: E402


def _linear_model(n, dt, rng):
    """F_k (the INS error model's pattern, at a manoeuvring state) and G Qc G^T dt, with noise PSDs large
    enough that the smoothed and filtered answers differ clearly."""
    F_all = np.zeros((n, 15, 15))
    Sg_all = np.zeros((n, 15, 15))
    tau = np.array([300.0, 300.0, 300.0])
    for k in range(1, n):
        yaw = 0.3 * k * dt
        c = euler_to_dcm(0.1 * math.sin(k * dt), 0.05, yaw)
        vel = np.array([50.0 * math.cos(yaw), 50.0 * math.sin(yaw), 0.5])
        f_n = np.array([-3.0 * math.sin(yaw), 3.0 * math.cos(yaw), -9.8]) + rng.normal(0, 0.5, 3)
        F_all[k] = system_matrix(0.6, 500.0, *vel, c, f_n, tau, tau)
        Sg_all[k] = noise_gqg(c, np.full(3, 1e-2), np.full(3, 1e-7), np.full(3, 1e-6), np.full(3, 1e-10)) * dt
    return F_all, Sg_all


def _prop(P, F, dt, Sg):
    """The trapezoidal propagation of the forward filter (SPEC §5.3): Phi (P + Sg/2) Phi^T + Sg/2."""
    phi = np.eye(15) + F * dt
    return phi @ (P + 0.5 * Sg) @ phi.T + 0.5 * Sg, phi, 0.5 * (phi @ Sg @ phi.T + Sg)


def _reset_g(dx, reset):
    """What the forward reset does to the error coordinates ([filter] attitude_reset), from scipy's
    rotations: the identity but the attitude block, Exp(dx[6:9]) (rotate) or I + [dx x]/2 (jacobian)."""
    from scipy.spatial.transform import Rotation

    G = np.eye(15)
    a = dx[6:9]
    if reset == "rotate":
        G[6:9, 6:9] = Rotation.from_rotvec(a).as_matrix()
    elif reset == "jacobian":
        G[6:9, 6:9] += 0.5 * np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return G


@pytest.mark.parametrize("reset", ["none", "rotate", "jacobian"])
def test_backward_pass_equals_batch_least_squares(reset):
    """Also when the forward reset transforms the error coordinates at each fix (P <- G P G^T, the
    nominal's error G (e - dx): [filter] attitude_reset): the batch model then carries the same G."""
    from insgps_cli.estimators import _ekf_kernel as ek

    rng = np.random.default_rng(7)
    n, dt, L = 70, 0.1, 8
    t = np.arange(n) * dt
    F_all, Sg_all = _linear_model(n, dt, rng)
    H = np.zeros((6, 15))
    H[:, :6] = np.eye(6)
    R = np.diag([0.5, 0.6, 0.8, 0.05, 0.05, 0.08]) ** 2
    # fixes: every 5 epochs, an outage 25..50, two fixes at epoch 55, one on a block boundary (k = 16)
    fix_k = [k for k in range(5, n, 5) if not 25 <= k <= 50] + [16, 55]
    fix_k.sort()
    P0 = np.diag(np.r_[np.full(3, 2.0), np.full(3, 0.3), np.full(3, 0.01), np.full(3, 0.05), np.full(3, 1e-4)]) ** 2
    y = {i: rng.normal(0, 3.0, 6) for i in range(len(fix_k))}     # any data: the smoother is linear in it

    # --- forward: the closed-loop error-state filter of ekf-closed on this linear model (nominal x_nom,
    # error = x_nom - x; a fix measures y = H x + v; its correction dx is fed back: x_nom -= dx)
    nom = np.zeros((n, 15))
    x = np.zeros(15)
    P = P0.copy()
    ck = np.zeros((n // L + 1, 15, 15))
    ck[0] = P
    r_pm, r_dx, p_upd, ev_k, gs = [], [], [], [], []
    for k in range(1, n):
        P, phi, _ = _prop(P, F_all[k], dt, Sg_all[k])
        x = phi @ x
        for i, kk in enumerate(fix_k):
            if kk != k:
                continue
            S = H @ P @ H.T + R
            K = P @ H.T @ np.linalg.inv(S)
            dx = K @ (H @ x - y[i])
            r_pm.append(P.copy())
            r_dx.append(dx)
            ikh = np.eye(15) - K @ H
            P = ikh @ P @ ikh.T + K @ R @ K.T
            G = _reset_g(dx, reset)
            gs.append(G)
            P = G @ P @ G.T
            p_upd.append(P.copy())
            ev_k.append(k)
            x = G @ (x - dx)
        nom[k] = x
        if k % L == 0:
            ck[k // L] = P
    m = len(ev_k)
    assert reset == "none" or max(np.abs(g - np.eye(15)).max() for g in gs) > 0.05     # the resets matter
    sig_f = np.zeros((n, 15))   # (only for the ratio output)
    zeros = np.zeros(n)
    quat = np.tile([1.0, 0, 0, 0], (n, 1))
    out = {k: np.zeros(s) for k, s in (("lat", n), ("lon", n), ("h", n), ("vel", (n, 3)), ("quat", (n, 4)),
                                        ("ba", (n, 3)), ("bg", (n, 3)), ("sig", (n, 15)), ("catt", (n, 3, 3)))}
    pk_k = np.array(sorted(set(ev_k)), dtype=np.int64)
    s_pk = np.zeros((len(pk_k), 15, 15))
    s_err = np.zeros((n, 15))
    bad = kn.smooth(L, ck, zeros, zeros, zeros, np.zeros((n, 3)), quat, np.zeros((n, 3)), np.zeros((n, 3)), sig_f,
                    t, np.zeros((n, 3)), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3),
                    True, F_PTR, F_COL, np.array(ev_k, dtype=np.int64), np.arange(m, dtype=np.int64),
                    np.array(p_upd), np.array(r_pm), np.array(r_dx), pk_k,
                    out["lat"], out["lon"], out["h"], out["vel"], out["quat"], out["ba"], out["bg"], out["sig"],
                    out["catt"], s_pk, np.zeros(15), np.zeros((L, 15, 15)), np.zeros((L, 15, 15)), np.zeros(L),
                    F_all, Sg_all, s_err, m, {"none": ek.RESET_NONE, "rotate": ek.RESET_ROTATE,
                                              "jacobian": ek.RESET_JACOBIAN}[reset],
                    0, n, 0, (n - 1) // L, np.zeros(15), np.zeros((15, 15)), -1, np.zeros(6))
    assert bad == -1

    # --- batch least squares over theta = [x_0, u_1 .. u_{n-1}], x_k = Phi_k x_{k-1} + G_k u_k, u ~ N(0, I)
    # (Q_k = G_k G_k^T from its eigen-decomposition; Q_k is singular in position)
    Gs = [None]
    for k in range(1, n):
        _, _, Q = _prop(np.zeros((15, 15)), F_all[k], dt, Sg_all[k])
        w, V = np.linalg.eigh(Q)
        keep = w > 1e-12 * w.max()
        Gs.append(V[:, keep] * np.sqrt(w[keep]))
    dims = [15] + [g.shape[1] for g in Gs[1:]]
    off = np.cumsum([0] + dims)
    T = [np.zeros((15, off[-1]))]      # x_k = T_k theta (after the epoch's fixes and their resets)
    T[0][:, :15] = np.eye(15)
    rows, rhs = [], []
    w0 = np.linalg.inv(np.linalg.cholesky(P0))
    rows.append(w0 @ T[0])
    rhs.append(np.zeros(15))
    rows.append(np.hstack([np.zeros((off[-1] - 15, 15)), np.eye(off[-1] - 15)]))
    rhs.append(np.zeros(off[-1] - 15))
    wr = np.linalg.inv(np.linalg.cholesky(R))
    ig = 0
    for k in range(1, n):
        phi = np.eye(15) + F_all[k] * dt
        Tk = phi @ T[-1]
        Tk[:, off[k]:off[k + 1]] += Gs[k]
        for i, kk in enumerate(fix_k):
            if kk == k:        # the fix measures the state in the coordinates before its reset
                rows.append(wr @ H @ Tk)
                rhs.append(wr @ y[i])
                Tk = gs[ig] @ Tk
                ig += 1
        T.append(Tk)
    A = np.vstack(rows)
    b = np.concatenate(rhs)
    theta, *_ = sla.lstsq(A, b)
    cov_theta = sla.inv(A.T @ A)
    for k in range(n):
        xs = T[k] @ theta
        cs = T[k] @ cov_theta @ T[k].T
        sig = np.sqrt(np.diag(cs))
        # the smoother's e_k is the error of the forward nominal: nom_k - x_k
        np.testing.assert_allclose(s_err[k] / sig, (nom[k] - xs) / sig, rtol=0, atol=1e-6)
        np.testing.assert_allclose(out["sig"][k], sig, rtol=1e-6)
        np.testing.assert_allclose(out["catt"][k], cs[6:9, 6:9], rtol=1e-6, atol=1e-9 * cs[6, 6])
        if k in pk_k:
            ps = s_pk[int(np.searchsorted(pk_k, k))]
            np.testing.assert_allclose(ps, cs, rtol=1e-6, atol=1e-9 * np.sqrt(np.outer(np.diag(cs), np.diag(cs))).max())
    # and the smoothing mattered: inside the outage the smoothed sigma is well below the filter's
    k = 40
    P_f = ck[k // L]
    for kk in range(k // L * L + 1, k + 1):
        P_f, _, _ = _prop(P_f, F_all[kk], dt, Sg_all[kk])
    assert out["sig"][k, 0] < 0.7 * math.sqrt(P_f[0, 0])


@pytest.fixture(scope="module")
def circle_run():
    from insgps_cli import config
    from insgps_cli.estimators import get
    from insgps_cli.estimators.init import initial_state
    from insgps_cli.outages import outage_windows, remove_gps
    from insgps_cli.sim import gnss, sensors
    from insgps_cli.sim.generate import generate, physical_tuning
    from insgps_cli.sim.trajectory import scenario

    log = generate(scenario("circle", duration=240.0), imu_rate=50, imu_spec=sensors.get_preset("tactical"),
                   preset_name="tactical", gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic",
                   mag_spec=None, seed=3)
    cfg = config.to_si(config.resolve(None, {}, None, physical_tuning(log.meta, log.imu))[0])
    windows = outage_windows(100.0, 60.0, None, float(log.imu.t[-1]))
    log, _ = remove_gps(log, windows)
    init = initial_state(log, cfg, "truth")
    fwd = get("ekf-closed")(log, cfg, init, "ekf-closed")
    sm = get("ekf-rts")(log, cfg, init, "ekf-rts")
    return log, windows, fwd, sm


def test_smoother_on_generated_circle(circle_run):
    from insgps_cli import metrics

    log, windows, fwd, sm = circle_run
    assert sm.forward is not None and np.array_equal(sm.t, fwd.t)
    # no gate recovery on this log: the smoother's forward pass is ekf-closed
    np.testing.assert_array_equal(sm.forward.lat, fwd.lat)
    # smoothed sigma never above the forward sigma (P^s = P - P Lambda P, Lambda <= 0)
    assert np.all(sm.sigma <= fwd.sigma * (1 + 1e-9) + 1e-15)
    assert max(sm.meta["sigma_ratio_max"]) <= 1 + 1e-9
    # at the last epoch the smoother is the filter
    np.testing.assert_allclose(sm.sigma[-1], fwd.sigma[-1], rtol=1e-12)
    ref = (log.truth.t, log.truth.lat, log.truth.lon, log.truth.h)
    d_f = metrics.outage_drift(fwd, windows, *ref)
    d_s = metrics.outage_drift(sm, windows, *ref)
    assert d_s["kfgins_table2"]["rms_max_3d_norm_m"] < d_f["kfgins_table2"]["rms_max_3d_norm_m"] / 3
    # the smoothed error lies within its smoothed sigma (not just smaller): RMS(err / sigma) near 1
    es = metrics.error_series(sm, log.truth)
    z = es.pos / es.sigma_pos
    assert 0.3 < np.sqrt(np.mean(z ** 2)) < 2.0


def test_spill_to_temporary_file(circle_run, monkeypatch):
    from insgps_cli.estimators import get
    from insgps_cli.estimators.init import initial_state
    from insgps_cli import config
    from insgps_cli.sim.generate import physical_tuning

    log, _, _, sm = circle_run
    monkeypatch.setenv("INSGPS_RTS_SPILL_MB", "0.001")
    cfg = config.to_si(config.resolve(None, {}, None, physical_tuning(log.meta, log.imu))[0])
    sp = get("ekf-rts")(log, cfg, initial_state(log, cfg, "truth"), "ekf-rts")
    assert sp.meta["spilled_bytes"] > 0 and sm.meta["spilled_bytes"] == 0
    np.testing.assert_array_equal(sp.lat, sm.lat)
    np.testing.assert_array_equal(sp.sigma, sm.sigma)


def test_covariance_step_refused(circle_run):
    import dataclasses

    from insgps_cli import config
    from insgps_cli.errors import UsageError
    from insgps_cli.estimators import get
    from insgps_cli.estimators.init import initial_state
    from insgps_cli.sim.generate import physical_tuning

    log = circle_run[0]
    cfg = config.to_si(config.resolve(None, {}, None, physical_tuning(log.meta, log.imu))[0])
    cfg = dataclasses.replace(cfg, covariance_step=1.0)
    with pytest.raises(UsageError, match="covariance_step"):
        get("ekf-rts")(log, cfg, initial_state(log, cfg, "truth"), "ekf-rts")


def test_backward_pass_through_aiding_events_equals_batch_least_squares():
    """The aiding updates of one epoch enter the backward pass as one event (aiding.runner keep_events):
    the prior P before the first, the sum of their corrections (the composed reset; additive in this
    linear model) and the P after the last, beside the epoch's fix (taken first). Against the batch
    least-squares solution with every measurement a row block of its own."""
    from insgps_cli.aiding.update import kalman_update

    rng = np.random.default_rng(11)
    n, dt, L = 64, 0.1, 8
    t = np.arange(n) * dt
    F_all, Sg_all = _linear_model(n, dt, rng)
    Hg = np.zeros((6, 15))
    Hg[:, :6] = np.eye(6)
    Rg = np.diag([0.5, 0.6, 0.8, 0.05, 0.05, 0.08]) ** 2
    fix_k = [k for k in range(6, n, 6) if not 20 <= k <= 45]
    # aiding: NHC-like (2 rows on velocity and attitude), odometer-like (1 row), ZUPT-like (3 rows); one to
    # three of them at an epoch, on epochs with and without a fix, in the outage, on a block boundary
    aid_k = sorted(set(list(range(3, n, 4)) + [16, 24, 48]))
    meas = {}          # epoch -> list of (kind, H, R, y), in the forward filter's order (fix first)
    for i, k in enumerate(fix_k):
        meas.setdefault(k, []).append(("fix", Hg, Rg, rng.normal(0, 3.0, 6)))
    for k in aid_k:
        for q in range(1 + k % 3):
            m = (2, 1, 3)[(k + q) % 3]
            H = rng.normal(0, 1.0, (m, 15)) * (np.arange(15) >= 3)    # no position columns, as the models
            R = np.diag(rng.uniform(0.02, 0.2, m)) ** 2
            meas.setdefault(k, []).append(("aid", H, R, rng.normal(0, 0.5, m)))
    P0 = np.diag(np.r_[np.full(3, 2.0), np.full(3, 0.3), np.full(3, 0.01), np.full(3, 0.05), np.full(3, 1e-4)]) ** 2

    nom = np.zeros((n, 15))
    x = np.zeros(15)
    P = P0.copy()
    ck = np.zeros((n // L + 1, 15, 15))
    ck[0] = P
    r_pm, r_dx, p_upd, ev_k = [], [], [], []
    for k in range(1, n):
        P, phi, _ = _prop(P, F_all[k], dt, Sg_all[k])
        x = phi @ x
        ev = None
        for kind, H, R, y in meas.get(k, []):
            if kind == "fix":
                S = H @ P @ H.T + R
                K = P @ H.T @ np.linalg.inv(S)
                dx = K @ (H @ x - y)
                r_pm.append(P.copy())
                r_dx.append(dx)
                ikh = np.eye(15) - K @ H
                P = ikh @ P @ ikh.T + K @ R @ K.T
                p_upd.append(P.copy())
                ev_k.append(k)
            else:                      # the aiding update kernel itself (dx = 0 before: closed loop)
                if ev is None:
                    ev = [P.copy(), np.zeros(15)]
                dx = np.zeros(15)
                _, _, _, ok = kalman_update(P, dx, H @ x - y, H, R, np.inf)
                assert ok
                ev[1] += dx
            x = x - dx
        if ev is not None:
            r_pm.append(ev[0])
            r_dx.append(ev[1])
            p_upd.append(P.copy())
            ev_k.append(k)
        nom[k] = x
        if k % L == 0:
            ck[k // L] = P
    m = len(ev_k)
    quat = np.tile([1.0, 0, 0, 0], (n, 1))
    zeros = np.zeros(n)
    out = {k: np.zeros(s) for k, s in (("lat", n), ("lon", n), ("h", n), ("vel", (n, 3)), ("quat", (n, 4)),
                                        ("ba", (n, 3)), ("bg", (n, 3)), ("sig", (n, 15)), ("catt", (n, 3, 3)))}
    pk_k = np.array(sorted(set(ev_k)), dtype=np.int64)
    s_pk = np.zeros((len(pk_k), 15, 15))
    s_err = np.zeros((n, 15))
    bad = kn.smooth(L, ck, zeros, zeros, zeros, np.zeros((n, 3)), quat, np.zeros((n, 3)), np.zeros((n, 3)),
                    np.zeros((n, 15)), t, np.zeros((n, 3)), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3),
                    np.zeros(3), np.zeros(3), True, F_PTR, F_COL, np.array(ev_k, dtype=np.int64),
                    np.arange(m, dtype=np.int64), np.array(p_upd), np.array(r_pm), np.array(r_dx), pk_k,
                    out["lat"], out["lon"], out["h"], out["vel"], out["quat"], out["ba"], out["bg"], out["sig"],
                    out["catt"], s_pk, np.zeros(15), np.zeros((L, 15, 15)), np.zeros((L, 15, 15)), np.zeros(L),
                    F_all, Sg_all, s_err, m, 0, 0, n, 0, (n - 1) // L, np.zeros(15), np.zeros((15, 15)),
                    -1, np.zeros(6))
    assert bad == -1

    Gs = [None]
    for k in range(1, n):
        _, _, Q = _prop(np.zeros((15, 15)), F_all[k], dt, Sg_all[k])
        w, V = np.linalg.eigh(Q)
        keep = w > 1e-12 * w.max()
        Gs.append(V[:, keep] * np.sqrt(w[keep]))
    dims = [15] + [g.shape[1] for g in Gs[1:]]
    off = np.cumsum([0] + dims)
    T = [np.zeros((15, off[-1]))]
    T[0][:, :15] = np.eye(15)
    for k in range(1, n):
        Tk = (np.eye(15) + F_all[k] * dt) @ T[-1]
        Tk[:, off[k]:off[k + 1]] += Gs[k]
        T.append(Tk)
    rows = [np.linalg.inv(np.linalg.cholesky(P0)) @ T[0], np.hstack([np.zeros((off[-1] - 15, 15)),
                                                                     np.eye(off[-1] - 15)])]
    rhs = [np.zeros(15), np.zeros(off[-1] - 15)]
    for k, lst in meas.items():
        for _, H, R, y in lst:
            w = np.linalg.inv(np.linalg.cholesky(R))
            rows.append(w @ H @ T[k])
            rhs.append(w @ y)
    A = np.vstack(rows)
    theta, *_ = sla.lstsq(A, np.concatenate(rhs))
    cov_theta = sla.inv(A.T @ A)
    for k in range(n):
        xs = T[k] @ theta
        cs = T[k] @ cov_theta @ T[k].T
        sig = np.sqrt(np.diag(cs))
        np.testing.assert_allclose(s_err[k] / sig, (nom[k] - xs) / sig, rtol=0, atol=1e-6)
        np.testing.assert_allclose(out["sig"][k], sig, rtol=1e-6)
        if k in pk_k:
            ps = s_pk[int(np.searchsorted(pk_k, k))]
            np.testing.assert_allclose(ps, cs, rtol=1e-6, atol=1e-9 * np.sqrt(np.outer(np.diag(cs), np.diag(cs))).max())
