"""The error series and summary passes (insgps_cli/_metrics_kernel.py, written once) against
vectorised numpy references built here from rotation.py / earth.py (tested against scipy and
tables in their own tests)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from insgps_cli import metrics, rotation
from insgps_cli.estimators.base import Result
from insgps_cli.log import Truth

pytest.importorskip("numba")


def _random_case(n, rng, t_res=None):
    t = np.arange(n) * 0.01
    eul_t = np.stack([rng.uniform(-np.pi, np.pi, n), rng.uniform(-1.5, 1.5, n), rng.uniform(-np.pi, np.pi, n)])
    eul_t[1, :6] = [np.pi / 2, -np.pi / 2, np.pi / 2 - 1e-10, -np.pi / 2 + 1e-11, 0.0, 1e-300]   # singular pitch
    qt = rotation.euler_to_quat(*eul_t)
    qt[::7] *= -1                                        # both signs of the same attitude
    dq = rotation.rotvec_to_quat(rng.standard_normal((n, 3)) * 10.0 ** rng.uniform(-14, 0.5, (n, 1)))
    dq[3] = [1.0, 0.0, 0.0, 0.0]                         # no error at all
    qe = rotation.quat_multiply(dq, qt)
    qe[::5] *= -1
    lat_t = rng.uniform(-1.4, 1.4, n)
    lon_t = rng.uniform(-np.pi, np.pi, n)
    lon_t[:4] = [np.pi - 1e-9, -np.pi + 1e-9, np.pi, -np.pi]
    h_t = rng.uniform(-100, 1e4, n)
    truth = Truth(t=t, lat=lat_t, lon=lon_t, h=h_t, vel=rng.standard_normal((n, 3)) * 100, quat=qt,
                  bias_accel=rng.standard_normal((n, 3)) * 1e-3, bias_gyro=rng.standard_normal((n, 3)) * 1e-5)
    tr = t if t_res is None else t_res
    lon_e = rotation.wrap_angle(lon_t + rng.standard_normal(n) * 1e-5)
    A = rng.standard_normal((n, 3, 3)) * 1e-3
    cov_att = A @ np.swapaxes(A, 1, 2)
    cov_att[1] = -1e-20 * np.eye(3)                       # a slightly negative variance -> sigma 0
    res = Result(name="x", t=tr, lat=lat_t + rng.standard_normal(n) * 1e-6, lon=lon_e, h=h_t + rng.standard_normal(n),
                 vel=truth.vel + rng.standard_normal((n, 3)), quat=qe,
                 bias_accel=rng.standard_normal((n, 3)) * 1e-3, bias_gyro=rng.standard_normal((n, 3)) * 1e-5,
                 sigma=np.abs(rng.standard_normal((n, 15))), cov_att=cov_att)
    return res, truth


def _numpy_reference(res, truth):
    """The error series by whole-array numpy operations (an independent implementation)."""
    m, tr = metrics.truth_at(truth, res.t)
    pos = metrics.position_error_ned(res.lat[m], res.lon[m], res.h[m], tr["lat"], tr["lon"], tr["h"])
    r_e, p_e, y_e = rotation.quat_to_euler(res.quat[m])
    r_t, p_t, y_t = rotation.quat_to_euler(tr["quat"])
    w = rotation.wrap_angle
    att = np.stack([w(r_e - r_t), w(p_e - p_t), w(y_e - y_t)], -1)
    sig = res.sigma[m]
    return metrics.ErrorSeries(
        t=res.t[m], pos=pos, vel=res.vel[m] - tr["vel"], att=att,
        phi=rotation.attitude_error_phi(res.quat[m], tr["quat"]), sigma_pos=sig[:, 0:3], sigma_vel=sig[:, 3:6],
        sigma_att=None if res.cov_att is None else metrics._sigma_euler(p_e, y_e, res.cov_att, m),
        bias_accel=res.bias_accel[m] - tr["bias_accel"], bias_gyro=res.bias_gyro[m] - tr["bias_gyro"],
        sigma_bias_accel=sig[:, 9:12], sigma_bias_gyro=sig[:, 12:15])


def _compare(a, b):
    for f in ("t", "pos", "vel", "att", "phi", "sigma_pos", "sigma_vel", "sigma_att", "bias_accel", "bias_gyro",
              "sigma_bias_accel", "sigma_bias_gyro"):
        x, y = getattr(a, f), getattr(b, f)
        assert (x is None) == (y is None), f
        if x is not None:
            assert x.shape == y.shape, f
            np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12, err_msg=f)


def test_compiled_error_series_equals_numpy():
    rng = np.random.default_rng(5)
    res, truth = _random_case(4000, rng)
    fast = metrics.error_series(res, truth, jit=True)
    ref = _numpy_reference(res, truth)
    _compare(fast, ref)
    _compare(metrics.error_series(res, truth, jit=False), ref)      # the same pass as plain Python
    # the singular-pitch rows and the sign flips really were exercised, with finite output
    assert np.isfinite(fast.att).all() and np.isfinite(fast.phi).all() and np.isfinite(fast.sigma_att[6:]).all()
    assert np.array_equal(fast.sigma_att[1], [0.0, 0.0, 0.0])


def test_compiled_error_series_partial_span_and_interpolated_truth():
    """Estimate epochs between truth epochs (slerp path) and partly outside the truth's span."""
    rng = np.random.default_rng(6)
    n = 3000
    t_res = np.arange(n) * 0.01 + 0.0037 - 1.0           # the first 100 epochs precede the truth
    res, truth = _random_case(n, rng, t_res=t_res)
    # smooth truth, so that interpolation is meaningful
    truth = dataclasses.replace(truth, quat=rotation.euler_to_quat(np.linspace(0, 1, n), np.linspace(-0.5, 0.5, n), np.linspace(-3, 3, n)))
    fast = metrics.error_series(res, truth, jit=True)
    ref = _numpy_reference(res, truth)
    assert len(fast.t) < n
    _compare(fast, ref)


def test_default_follows_insgps_no_jit(monkeypatch):
    monkeypatch.setenv("INSGPS_NO_JIT", "1")
    assert not metrics._kernels().compiled
    monkeypatch.delenv("INSGPS_NO_JIT")
    assert metrics._kernels().compiled


def test_compiled_euler_rows_equal_numpy():
    from insgps_cli import _metrics_kernel as K

    rng = np.random.default_rng(9)
    q = rotation.euler_to_quat(rng.uniform(-4, 4, 5000), rng.uniform(-1.6, 1.6, 5000), rng.uniform(-7, 7, 5000))
    q[:4] = rotation.euler_to_quat(np.array([0.3, -1.0, 2.0, 0.0]), np.array([np.pi / 2, -np.pi / 2, 0.0, 0.0]),
                                   np.array([1.0, -2.0, np.pi, -np.pi]))
    q[::3] *= -1
    out = np.empty((len(q), 3))
    K.euler_rows(q, out)
    r, p, y = rotation.quat_to_euler(q)
    np.testing.assert_allclose(out, np.column_stack([r, p, rotation.wrap_angle(y)]), rtol=0, atol=1e-13)


def test_summary_reductions_equal_their_definitions():
    rng = np.random.default_rng(2)
    x = rng.standard_normal(999) * 5
    x[[3, 50]] = [np.nan, np.inf]
    fin = x[np.isfinite(x)]
    st = metrics._stats(x)
    np.testing.assert_allclose(st["rms"], np.sqrt(np.mean(fin ** 2)), rtol=1e-13)
    assert st["max"] == np.max(np.abs(fin))
    assert np.isnan(metrics._stats(np.array([np.nan]))["rms"])


def test_threaded_error_rows_equal_one_call(monkeypatch):
    """Above THREAD_MIN_ROWS the compiled pass runs on two threads: the same bits as one call."""
    rng = np.random.default_rng(8)
    res, truth = _random_case(3001, rng)
    one = metrics.error_series(res, truth, jit=True)
    monkeypatch.setattr(metrics, "THREAD_MIN_ROWS", 10)
    two = metrics.error_series(res, truth, jit=True)
    for f in ("pos", "vel", "att", "phi", "sigma_att"):
        assert np.array_equal(getattr(one, f), getattr(two, f)), f
    res.cov_att = None
    a = metrics.error_series(res, truth, jit=True)
    monkeypatch.setattr(metrics, "THREAD_MIN_ROWS", 10 ** 9)
    b = metrics.error_series(res, truth, jit=True)
    assert a.sigma_att is None and b.sigma_att is None and np.array_equal(a.phi, b.phi)


def _assert_same_tables(a, b, path=""):
    assert type(a) is type(b) or (isinstance(a, float) and isinstance(b, float)), path
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            _assert_same_tables(a[k], b[k], f"{path}/{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_same_tables(x, y, f"{path}[{i}]")
    elif isinstance(a, float):
        assert (np.isnan(a) and np.isnan(b)) or a == pytest.approx(b, rel=1e-12, abs=0.0), (path, a, b)
    else:
        assert a == b, path


def _numpy_tables(es):
    """summarize's "errors" and "rms_error_over_sigma" tables by whole-array numpy."""
    errors = {}
    for key, arr, names, scale in (("position_m", es.pos, "NED", 1.0), ("velocity_mps", es.vel, "NED", 1.0),
                                   ("attitude_deg", es.att, ("roll", "pitch", "yaw"), np.degrees(1.0))):
        errors[key] = {n: metrics._stats(arr[:, i] * scale) for i, n in enumerate(names)}
    errors["position_m"]["horizontal"] = metrics._stats(np.hypot(es.pos[:, 0], es.pos[:, 1]))
    errors["position_m"]["3d"] = metrics._stats(np.linalg.norm(es.pos, axis=1))
    ratios = {}
    import warnings
    for key, e, s in (("position", es.pos, es.sigma_pos), ("velocity", es.vel, es.sigma_vel),
                      ("attitude", es.att, es.sigma_att), ("bias_accel", es.bias_accel, es.sigma_bias_accel),
                      ("bias_gyro", es.bias_gyro, es.sigma_bias_gyro)):
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            ratios[key] = np.sqrt(np.nanmean((e / s) ** 2, axis=0)).round(4).tolist()
    return {"errors": errors, "rms_error_over_sigma": ratios}


@pytest.mark.parametrize("damage", [False, True])
def test_compiled_summary_reductions_equal_numpy(damage):
    """summarize's compiled reductions (errors table, rms error over sigma) against the numpy ones,
    on 10^5 rows (several summation blocks); damaged: NaN and inf errors, zero and NaN sigmas, and
    an axis with no finite value at all."""
    rng = np.random.default_rng(11)
    res, truth = _random_case(100_000, rng)
    es = metrics.error_series(res, truth, jit=True)
    if damage:
        es.pos[[3, 70_000], 0] = np.nan
        es.pos[9, 1] = np.inf
        es.vel[:, 2] = np.nan                              # no finite value on this axis
        es.att[123, 1] = -np.inf
        es.sigma_vel[[5, 6]] = 0.0                         # e/0: inf (kept); 0/0: dropped
        es.vel[6, 0] = 0.0
        es.bias_accel[10] = np.nan
        es.sigma_att[[11, 12], 2] = np.nan
    fast = metrics.summarize(res, es, jit=True)
    ref = _numpy_tables(es)
    _assert_same_tables({k: fast[k] for k in ref}, ref)
    if damage:
        assert np.isnan(fast["errors"]["velocity_mps"]["D"]["rms"]) and np.isnan(fast["errors"]["velocity_mps"]["D"]["max"])
        assert np.isinf(fast["rms_error_over_sigma"]["velocity"][1])
        assert np.isfinite(fast["errors"]["position_m"]["horizontal"]["max"])    # the inf east error is left out
    else:
        # the blocks really add up: the RMS of the north error is that of the whole column
        n = es.pos[:, 0]
        assert fast["errors"]["position_m"]["N"]["rms"] == pytest.approx(np.sqrt(np.mean(n ** 2)), rel=1e-13)


def test_summary_follows_insgps_no_jit(monkeypatch):
    monkeypatch.setenv("INSGPS_NO_JIT", "1")
    assert not metrics._kernels().compiled
    monkeypatch.delenv("INSGPS_NO_JIT")
    assert metrics._kernels().compiled
