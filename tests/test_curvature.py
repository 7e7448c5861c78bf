"""[filter] curvature_consider (estimators/curvature.py, docs/curvature.md): the second-order consider
covariance of the reported accelerometer-bias block.

References: the moment formula against Monte Carlo samples of the EXACT nonlinear specific-force error
(scipy rotations, the filter's own conventions: C^ = Exp(-phi) C, db = b - b^), its linear part taken by
finite differences (no shared algebra); the wiring against the filter with the option off (the same
solution and filter P bit for bit; only the reported accelerometer-bias block changes, by the module's
term evaluated independently at each fix); chunked == whole bit for bit (EKF closed / open, the
smoother, runs restarted after IMU gaps)."""

from __future__ import annotations


import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from insgps_cli import config
from insgps_cli import rotation
from insgps_cli.chunks import concat, iter_chunks, log_info
from insgps_cli.estimators import curvature as cv
from insgps_cli.estimators import get
from insgps_cli.estimators.base import Result
from insgps_cli.estimators.ekf import FilterRun, run_filter
from insgps_cli.estimators.gaps import SegmentedRun
from insgps_cli.estimators.init import initial_state
from insgps_cli.estimators.rts import RtsRun, run_rts
from insgps_cli.sim import gnss, sensors
from insgps_cli.sim.generate import generate, physical_tuning
from insgps_cli.sim.trajectory import scenario

NAV = ("t", "lat", "lon", "h", "vel", "quat", "bias_accel", "bias_gyro", "cov_att", "p_update_t")
FIELDS = NAV + ("sigma", "p_update")
MG = 9.80665e-3


# -- the maths ------------------------------------------------------------------------------------

def _exact_remainder(x, q_hat, fb_hat):
    """The exact error of the computed navigation-frame specific force minus its linear part, for
    error states x (N, 6) = (phi, db): truth C = Exp(phi) C^, b = b^ + db, so f^n_est - f^n =
    C^ f^_b - C (f^_b - db); the linear part by central differences at x = 0."""
    Ch = rotation.quat_to_dcm(q_hat)

    def err(xx):
        C = Rotation.from_rotvec(xx[:, :3]).as_matrix() @ Ch
        return (Ch @ fb_hat)[None] - np.einsum("nij,nj->ni", C, fb_hat[None] - xx[:, 3:])

    h = 1e-6
    J = np.empty((3, 6))
    for i in range(6):
        d = np.zeros((2, 6))
        d[0, i], d[1, i] = h, -h
        e = err(d)
        J[:, i] = (e[0] - e[1]) / (2 * h)
    return err(x) - x @ J.T


def _case(kind, rng):
    q_hat = rotation.dcm_to_quat(Rotation.from_euler("ZYX", [40.0, 5.0, -8.0], degrees=True).as_matrix())
    fb = np.array([0.3, 2.0, -9.8])         # the 2 m/s^2 turn of the benchmark circle
    if kind == "random":
        L = rng.normal(size=(6, 6)) * np.r_[np.full(3, 0.01), np.full(3, 0.05)][:, None]   # ~1.4 deg, 12 mg
        S = L @ L.T
    else:
        # the unobservable mode of a steady turn: a bias error perpendicular to f_b and the body-fixed tilt
        # that hides it (C^ (phi x f^n)-equivalent), plus a small independent part
        C = rotation.quat_to_dcm(q_hat)
        u = fb / np.linalg.norm(fb)
        e1 = np.cross(u, [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(u, e1)
        B = np.column_stack([e1, e2]) * 10 * MG          # db = B z, z ~ N(0, I)
        f_n = C @ fb
        # phi with -phi x f^n + C db = 0 on the mode: phi = (f^n x C db) / |f|^2
        Phi = np.stack([np.cross(f_n, C @ B[:, j]) for j in range(2)], axis=1) / (f_n @ f_n)
        M = np.vstack([Phi, B])                          # (6, 2)
        S = M @ M.T + np.diag(np.r_[np.full(3, 1e-4), np.full(3, 1e-3)] ** 2)
    return q_hat, fb, S


@pytest.mark.parametrize("kind", ["random", "mode"])
@pytest.mark.parametrize("with_mean", [False, True])
def test_moment_formula_against_samples_of_the_exact_remainder(kind, with_mean):
    rng = np.random.default_rng(11)
    q_hat, fb, S = _case(kind, rng)
    # a mean of about one sigma per component (the open loop's estimated INS error)
    mean = np.array([1.0, -0.8, 0.6, 0.9, -1.0, 0.7]) * np.sqrt(np.diag(S)) if with_mean else np.zeros(6)
    x = rng.multivariate_normal(mean, S, size=200_000)
    r = _exact_remainder(x, q_hat, fb)
    Ch = rotation.quat_to_dcm(q_hat)
    ref = Ch.T @ np.cov(r.T) @ Ch                   # body axes, as the bias block
    P = np.zeros((1, 15, 15))
    P[0, 6:12, 6:12] = S
    dx = np.r_[np.zeros(6), mean, np.zeros(3)][None] if with_mean else None
    got = cv.ba_consider(P, q_hat[None], fb[None], dx)[0]
    scale = np.abs(ref).max()
    # sampling error of the 200k-sample covariance ~1 %; the mutations below are all >= 10 % off
    assert np.abs(got - ref).max() < 0.03 * scale, (got, ref)
    # and the mean (not reported; the same algebra): E q = tr(A S) + m^T A m. Expanded about the estimate
    # (as here: C = Exp(phi) C^, f_b = f^_b - db) the second-order remainder is -q (q: about the truth,
    # Exp(-phi) (f^n + beta) - f^n): the same covariance, the mean of the opposite sign
    m_got, _ = cv.remainder_moments(_blk(Ch) @ S @ _blk(Ch).T, Ch @ fb, _blk(Ch) @ mean if with_mean else None)
    m_ref = -r.mean(axis=0)
    assert np.abs(m_got - m_ref).max() < 0.03 * np.abs(m_ref).max() + 4 * r.std(axis=0).max() / np.sqrt(len(r))


def _blk(C):
    T = np.zeros((6, 6))
    T[:3, :3] = np.eye(3)
    T[3:, 3:] = C
    return T


def test_the_tolerance_catches_a_wrong_factor():
    """The comparison above fails for the plausible wrong forms: a dropped factor 2 of the Gaussian
    fourth moment, the attitude-attitude term without its 1/2, the cross term with the wrong sign."""
    rng = np.random.default_rng(11)
    for kind in ("random", "mode"):
        q_hat, fb, S = _case(kind, rng)
        x = rng.multivariate_normal(np.zeros(6), S, size=200_000)
        Ch = rotation.quat_to_dcm(q_hat)
        ref = Ch.T @ np.cov(_exact_remainder(x, q_hat, fb).T) @ Ch
        T = _blk(Ch)
        Sn = T @ S @ T.T
        f_n = Ch @ fb
        A = cv.quad_forms(f_n)
        wrong = []
        for mut in ("factor", "half", "sign"):
            B = A.copy()
            if mut == "half":
                B[:, :3, :3] *= 2.0
            if mut == "sign":
                B[:, :3, 3:] *= -1.0
                B[:, 3:, :3] *= -1.0
            BS = B @ Sn
            cov = (1.0 if mut == "factor" else 2.0) * np.einsum("aij,bji->ab", BS, BS)
            wrong.append(np.abs(Ch.T @ cov @ Ch - ref).max() / np.abs(ref).max())
        # the sign of the cross term matters only where attitude and bias errors are correlated
        assert min(wrong[:2]) > 0.1 and (kind == "random" or wrong[2] > 0.1), (kind, wrong)


def test_quad_forms_are_the_second_order_term():
    rng = np.random.default_rng(3)
    f = rng.normal(size=(5, 3)) * 5
    x = rng.normal(size=(5, 6))
    phi, beta = x[:, :3], x[:, 3:]
    q = -np.cross(phi, beta) + 0.5 * np.cross(phi, np.cross(phi, f))
    A = cv.quad_forms(f)
    assert np.allclose(np.einsum("ni,naij,nj->na", x, A, x), q, rtol=1e-13, atol=1e-13)
    assert np.array_equal(A, np.swapaxes(A, -1, -2))


# -- the filters ----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def circle():
    lg = generate(scenario("circle", duration=120.0), imu_rate=50.0, imu_spec=sensors.get_preset("consumer"),
                  preset_name="consumer", gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic",
                  mag_spec=None, seed=5)
    return lg


def _cfg(log, on, **flt):
    doc, _ = config.resolve(None, {"filter": {"curvature_consider": on, **flt}}, None, physical_tuning(log.meta, log.imu))
    return config.to_si(doc)


def _expected_sigma(log, init, off, mode):
    """The reported accelerometer-bias sigma with the consider term, from the option-off run by a plain
    loop: at each considered fix the term from that fix's P, the mean specific force since the previous
    fix (the IMU increments of the log), held until the next fix."""
    _, dv = log.imu.increments()
    k0 = int(np.searchsorted(log.imu.t, init.t - 1e-9))
    dv = dv[k0:]
    t = off.t
    sig = off.sigma.copy()
    k_prev = 0
    rows = np.searchsorted(t, off.p_update_t - 1e-9)
    dPs = []
    for j, k in enumerate(rows):
        T = t[k] - t[k_prev]
        f_b = dv[k_prev + 1:k + 1].sum(axis=0) / T - off.bias_accel[k]
        dP = cv.ba_consider(off.p_update[j][None], off.quat[k][None], f_b[None])[0]
        dPs.append(dP)
        held_next = np.diag(dP)
        end = rows[j + 1] if j + 1 < len(rows) else len(t)
        sig[k:end, 9:12] = np.sqrt(off.sigma[k:end, 9:12] ** 2 + held_next)
        k_prev = k
    return sig, np.array(dPs)


def test_the_solution_and_filter_p_are_unchanged_and_the_bias_sigma_is_the_term(circle):
    init = initial_state(circle, _cfg(circle, False), "truth")
    off = run_filter(circle, _cfg(circle, False), init, "closed", "x")
    on = run_filter(circle, _cfg(circle, True), init, "closed", "x")
    for f in NAV:
        assert np.array_equal(getattr(off, f), getattr(on, f)), f
    assert on.meta["curvature_consider"] is True and "curvature_consider" not in off.meta
    assert np.array_equal(np.delete(off.sigma, [9, 10, 11], axis=1), np.delete(on.sigma, [9, 10, 11], axis=1))
    sig, dPs = _expected_sigma(circle, init, off, "closed")
    assert np.allclose(on.sigma, sig, rtol=1e-9, atol=0)
    dp = on.p_update - off.p_update
    assert np.allclose(dp[:, 9:12, 9:12], dPs, rtol=1e-9, atol=1e-30)
    dp[:, 9:12, 9:12] = 0
    assert not dp.any()
    # rows before the first fix: the filter's own; the term is material for a consumer IMU on the turn
    k1 = int(np.searchsorted(off.t, off.p_update_t[0] - 1e-9))
    assert np.array_equal(on.sigma[:k1], off.sigma[:k1])
    assert np.all(on.sigma[k1:, 9:12] >= off.sigma[k1:, 9:12]) and np.any(on.sigma[-1, 9:12] > off.sigma[-1, 9:12])
    assert on.meta["sigma_filter_last"] == off.sigma[-1].tolist()


def test_open_loop_takes_the_estimated_ins_error_as_the_mean(circle):
    c0, c1 = _cfg(circle, False), _cfg(circle, True)
    init = initial_state(circle, c0, "truth")
    off = run_filter(circle, c0, init, "open", "x")
    on = run_filter(circle, c1, init, "open", "x")
    for f in NAV:
        assert np.array_equal(getattr(off, f), getattr(on, f)), f
    assert np.all(on.sigma[:, 9:12] >= off.sigma[:, 9:12])
    assert np.array_equal(np.delete(off.sigma, [9, 10, 11], axis=1), np.delete(on.sigma, [9, 10, 11], axis=1))


def test_free_ins_has_no_term(circle):
    c1 = _cfg(circle, True)
    init = initial_state(circle, c1, "truth")
    a = run_filter(circle, _cfg(circle, False), init, "none", "x")
    b = run_filter(circle, c1, init, "none", "x")
    assert np.array_equal(a.sigma, b.sigma) and "curvature_consider" not in b.meta


@pytest.mark.parametrize("mode", ["closed", "open"])
def test_chunked_filter_is_the_whole_run_bit_for_bit(circle, mode):
    cfg = _cfg(circle, True)
    init = initial_state(circle, cfg, "truth")
    ref = run_filter(circle, cfg, init, mode, "x")
    k0 = int(np.searchsorted(circle.imu.t, init.t - 1e-9))
    fix_k = k0 + int(np.searchsorted(ref.t, ref.p_update_t[len(ref.p_update_t) // 2] - 1e-9))
    for rows in (333, fix_k, fix_k + 1, len(circle.imu.t)):
        run = FilterRun(log_info(circle), cfg, init, mode, "x")
        parts = [run.feed(c) for c, _ in iter_chunks(circle.with_(truth=None), rows)]
        got = concat([p for p in parts if p is not None], Result)
        for f in FIELDS:
            assert np.array_equal(getattr(ref, f), getattr(got, f)), (rows, f)
        assert run.finish()[1]["curvature_consider"] is True


def test_smoother_reports_the_term_and_streams_bit_for_bit(circle):
    c0, c1 = _cfg(circle, False), _cfg(circle, True)
    init = initial_state(circle, c0, "truth")
    off = run_rts(circle, c0, init, "r")
    on = run_rts(circle, c1, init, "r")
    for f in NAV:
        assert np.array_equal(getattr(off, f), getattr(on, f)), f
        assert np.array_equal(getattr(off.forward, f), getattr(on.forward, f)), ("forward", f)
    assert off.meta["sigma_ratio_max"] == on.meta["sigma_ratio_max"]       # the backward pass took the filter's own
    sig, _ = _expected_sigma(circle, init, off, "closed")
    assert np.allclose(on.sigma, sig, rtol=1e-9, atol=0)
    f_sig, _ = _expected_sigma(circle, init, off.forward, "closed")
    assert np.allclose(on.forward.sigma, f_sig, rtol=1e-9, atol=0)
    fwd_ekf = run_filter(circle, c1, init, "closed", "r.forward")       # the forward pass is ekf-closed
    assert np.array_equal(fwd_ekf.sigma, on.forward.sigma)
    for rows in (333, 1000):
        run = RtsRun(log_info(circle), c1, init, "r")
        fwd = [r for r in (run.feed(c) for c, _ in iter_chunks(circle.with_(truth=None), rows)) if r is not None]
        sm = concat(list(run.smoothed(700)), Result)
        fw = concat(fwd, Result)
        for f in FIELDS:
            assert np.array_equal(getattr(on, f), getattr(sm, f)), (rows, f)
            assert np.array_equal(getattr(on.forward, f), getattr(fw, f)), (rows, "forward", f)
        f_inn, f_meta = run.forward_finish()
        inn, meta = run.finish()
        assert meta["curvature_consider"] is True and f_meta["curvature_consider"] is True


@pytest.mark.parametrize("base", ["ekf-closed", "ekf-rts"])
def test_restart_after_an_imu_gap_carries_the_filters_own_sigma(circle, base):
    """A run restarted after an IMU gap starts from the filter's own bias sigma: the same solution with
    the option on and off, whole and chunked."""
    from test_gaps_stream import cut_imu

    log = cut_imu(circle, ((60.0, 63.0),))
    c0, c1 = _cfg(log, False), _cfg(log, True)
    init = initial_state(log, c0, "truth")
    off = get(base)(log, c0, init, base)
    on = get(base)(log, c1, init, base)
    assert on.meta.get("segments") == 2
    for f in NAV:
        assert np.array_equal(getattr(off, f), getattr(on, f)), f
    assert np.any(on.sigma[:, 9:12] > off.sigma[:, 9:12])

    def make(info_, cfg_, init_, gps, mag, odometer=None):
        return FilterRun(info_, cfg_, init_, "closed", base) if base == "ekf-closed" else RtsRun(info_, cfg_, init_, base)

    for rows in (700, int(np.searchsorted(log.imu.t, 60.0))):
        run = SegmentedRun(make, log.with_(truth=None), c1, init, base, odometer=True)
        parts = []
        for c, _ in iter_chunks(log.with_(truth=None), rows):
            r = run.feed(c)
            if base == "ekf-closed":
                parts.append(r)
            else:
                parts.extend(run.smoothed())
        got = concat([p for p in parts if p is not None], Result)
        for f in FIELDS:
            assert np.array_equal(getattr(on, f), getattr(got, f)), (rows, f)


def test_config_key():
    assert config.to_si(config.resolve(None)[0]).curvature_consider is False
    with pytest.raises(config.ConfigError, match="curvature_consider"):
        config.validate({"filter": {"curvature_consider": "yes"}})
    assert "curvature_consider" in config.to_toml(config.resolve(None)[0])


# -- the replay ------------------------------------------------------------------------------------

def _replay(tmp, log_path, on, stream, monkeypatch):
    from insgps_cli import pipeline

    from streamcases import ListReport

    monkeypatch.setattr(pipeline, "STREAM_SMOOTHER", stream)
    monkeypatch.setattr("insgps_cli.chunks.CHUNK_ROWS", 700)        # several chunks
    tmp.mkdir(parents=True)
    (tmp / "exp").mkdir()
    cfg = tmp / "c.toml"
    cfg.write_text(f"[filter]\ncurvature_consider = {'true' if on else 'false'}\n")
    job = pipeline.ReplayJob(str(log_path), ["ekf-closed", "ekf-open", "ekf-rts"], None, init_method="truth",
                             config_path=str(cfg), export_dir=str(tmp / "exp"), export_format="csv")
    return pipeline.run_replay(job, ListReport())


def test_replay_reports_it_everywhere_and_streams_as_the_whole_run(circle, tmp_path, monkeypatch):
    """The replay's export (every navigation column the same, the accelerometer-bias sigma columns with the
    term), the summary's final-bias sigma and NEES, the NIS unchanged; the smoother streamed == whole."""
    import csv

    from insgps_cli.io import write_log

    from streamcases import assert_close_tree, drop_times

    path = tmp_path / "log.mcap"
    write_log(circle, path)
    off = _replay(tmp_path / "off", path, False, True, monkeypatch)
    on = _replay(tmp_path / "on", path, True, True, monkeypatch)
    whole = _replay(tmp_path / "whole", path, True, False, monkeypatch)
    # (the summary's running sums to their last bits, as tests/test_rts_stream.py)
    assert_close_tree(drop_times(on), drop_times(whole), 1e-12, 1e-15)
    for name in ("ekf-closed", "ekf-open", "ekf-rts"):
        assert (tmp_path / "on" / "exp" / f"{name}.csv").read_text() == (tmp_path / "whole" / "exp" / f"{name}.csv").read_text()
        rows = [list(csv.DictReader(line for line in (tmp_path / d / "exp" / f"{name}.csv").read_text().splitlines()
                                    if not line.startswith("#"))) for d in ("off", "on")]
        assert len(rows[0]) == len(rows[1]) > 1000
        cols = rows[0][0].keys()
        ba = {f"sigma_bias_accel_{a}" for a in "xyz"}
        assert ba <= set(cols)
        for c in cols:
            a, b = [r[c] for r in rows[0]], [r[c] for r in rows[1]]
            if c in ba:
                assert all(float(y) >= float(x) for x, y in zip(a, b)) and a != b, (name, c)
            else:
                assert a == b, (name, c)
    s_off = {s["estimator"]: s for s in off["estimators"]}
    s_on = {s["estimator"]: s for s in on["estimators"]}
    for name in ("ekf-closed", "ekf-rts"):
        assert s_on[name]["gps"] == s_off[name]["gps"] and s_on[name]["nis"] == s_off[name]["nis"]  # the filter's P
        assert s_on[name]["nees"]["mean"] != s_off[name]["nees"]["mean"]
        fb_on, fb_off = s_on[name]["final_bias_error"], s_off[name]["final_bias_error"]
        assert fb_on["accel_mps2"] == fb_off["accel_mps2"] and fb_on["gyro_sigma_degph"] == fb_off["gyro_sigma_degph"]
        assert all(b > a for a, b in zip(fb_off["accel_sigma_mps2"], fb_on["accel_sigma_mps2"]))
