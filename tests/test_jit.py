"""The EKF kernel compiled by numba and the same function run as plain Python (numba's semantics
against Python's, one copy of the code), the coarse covariance step option (SPEC §5.3), gate
recovery. Correctness against independent references is in test_error_model.py. Timing is not
tested here (see bench/)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from insgps_cli import config
from insgps_cli.estimators.ekf import run_filter
from insgps_cli.estimators.init import initial_state
from insgps_cli.sim import gnss, sensors
from insgps_cli.sim.generate import generate, physical_tuning
from insgps_cli.sim.trajectory import scenario

pytest.importorskip("numba")

FIELDS = ("lat", "lon", "h", "vel", "quat", "bias_accel", "bias_gyro", "sigma", "cov_att", "p_update", "p_update_t")
LEVER = [0.5, 0.2, -0.3]


def _log(scen="figure8", duration=30.0, rate=100.0, lever=(0.0, 0.0, 0.0), sampling="average", seed=7):
    spec = sensors.get_preset("consumer")
    gps = dataclasses.replace(gnss.get_gps_preset("realistic"), lever_arm=lever)
    return generate(scenario(scen, duration=duration), imu_rate=rate, imu_spec=spec, preset_name="consumer",
                    gps_spec=gps, gps_preset="", mag_spec=None, seed=seed, imu_sampling=sampling)


def _cfg(log, **filt):
    user = {}
    if filt:
        user["filter"] = filt
    doc, _ = config.resolve(None, user, None, physical_tuning(log.meta, log.imu))
    return config.to_si(doc)


def _close(a, b, rtol=1e-9):
    """Equal to rtol relative to each column's scale (the compiled loop may reorder float ops)."""
    for f in FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        assert x.shape == y.shape, f
        if not x.size:
            continue
        xs = x.reshape(len(x), -1)
        ys = y.reshape(len(y), -1)
        scale = np.max(np.abs(xs), axis=0) + 1e-300
        err = np.max(np.abs(xs - ys), axis=0) / scale
        assert np.all(err <= rtol), f"{f}: relative difference {err.max():.2e}"
    if a.innovations is not None:
        ia, ib = a.innovations, b.innovations
        assert np.array_equal(ia.accepted, ib.accepted)
        assert np.array_equal(ia.dof, ib.dof)
        np.testing.assert_array_equal(np.isnan(ia.nis), np.isnan(ib.nis))
        np.testing.assert_allclose(ia.nis, ib.nis, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(ia.nu, ib.nu, rtol=1e-7, atol=1e-9)
    for k in ("fixes_used", "fixes_rejected", "fixes_available"):
        assert a.meta[k] == b.meta[k], k


def _both(log, cfg, mode, monkeypatch=None):
    init = initial_state(log, cfg, None)
    plain = run_filter(log, cfg, init, mode, "x", jit=False)
    comp = run_filter(log, cfg, init, mode, "x", jit=True)
    assert plain.meta["kernel"] == "python" and comp.meta["kernel"] == "numba"
    return plain, comp


@pytest.fixture(scope="module")
def hard_log():
    """Lever arm, GPS velocity missing on some fixes, one fix far off (rejected by the gate)."""
    log = _log(duration=12.0, lever=tuple(LEVER))
    g = log.gps
    vel = g.vel.copy()
    vel[3::4] = np.nan
    lat = g.lat.copy()
    lat[len(lat) // 2] += 500.0 / 6.4e6          # 500 m north: far outside the gate
    return log.with_(gps=dataclasses.replace(g, vel=vel, lat=lat))


@pytest.mark.parametrize("mode", ["closed", "open"])
def test_compiled_equals_uncompiled(hard_log, mode):
    """The one kernel, compiled and as plain Python (INSGPS_NO_JIT): numba's arithmetic is Python's."""
    cfg = dataclasses.replace(_cfg(hard_log), lever_arm=np.array(LEVER))
    plain, comp = _both(hard_log, cfg, mode)
    _close(plain, comp)
    inn = plain.innovations
    assert (inn.dof == 3).any() and (inn.dof == 6).any()      # velocity missing on some fixes
    assert plain.meta["fixes_rejected"] >= 1                  # the far fix was gated out


@pytest.mark.parametrize("jit", [True])
def test_coarse_step_equal_to_imu_step_is_exact(jit):
    log = _log(duration=10.0)
    fine = _cfg(log)
    coarse = _cfg(log, covariance_step=0.01)     # the IMU step at 100 Hz
    init = initial_state(log, fine, None)
    a = run_filter(log, fine, init, "closed", "x", jit=jit)
    b = run_filter(log, coarse, init, "closed", "x", jit=jit)
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)


def test_coarse_step_close_on_smooth_log():
    """A 1 s covariance step on a smooth circle: position within centimetres, sigmas within a few %."""
    log = _log("circle", duration=120.0, rate=100.0)
    init_cfg = _cfg(log)
    init = initial_state(log, init_cfg, None)
    a = run_filter(log, init_cfg, init, "closed", "x")
    b = run_filter(log, _cfg(log, covariance_step=1.0), init, "closed", "x")
    dn = (a.lat - b.lat) * 6.37e6
    de = (a.lon - b.lon) * 6.37e6 * np.cos(a.lat)
    assert np.max(np.hypot(dn, de)) < 0.05
    assert np.max(np.abs(a.h - b.h)) < 0.05
    # sigmas right after each update (where both have just propagated P)
    np.testing.assert_allclose(b.p_update[:, range(15), range(15)], a.p_update[:, range(15), range(15)], rtol=0.05)
    assert a.meta["fixes_used"] == b.meta["fixes_used"]


def test_no_jit_env_forces_plain(monkeypatch):
    from insgps_cli.estimators import ekf

    monkeypatch.setenv("INSGPS_NO_JIT", "1")
    assert not ekf.use_jit()
    log = _log(duration=3.0)
    cfg = _cfg(log)
    r = run_filter(log, cfg, initial_state(log, cfg, None), "closed", "x")
    assert r.meta["kernel"] == "python"


def test_covariance_step_config_key():
    with pytest.raises(Exception, match="covariance_step"):
        config.validate({"filter": {"covariance_step": -1.0}})
    doc, _ = config.resolve("default", {"filter": {"covariance_step": 0.5}})
    assert config.to_si(doc).covariance_step == 0.5


# --- gate recovery and receiver-sigma floors ([gps] gate_reset_after, min_sigma_pos/vel) -----------
def _offset_start(log, cfg, north_m=200.0):
    """A start 200 m off with a 0.5 m position sigma: every fix fails the gate at first."""
    init = initial_state(log, cfg, "truth")
    init.lat += north_m / 6.37e6
    init.sigma[0:3] = 0.5
    return init


@pytest.mark.parametrize("jit", [True])
def test_gate_recovery_re_converges_instead_of_locking_out(jit):
    log = _log("figure8", duration=60.0, rate=50.0)
    locked = _cfg(log)
    locked = dataclasses.replace(locked, gate_reset_after=0)
    a = run_filter(log, locked, _offset_start(log, locked), "closed", "x", jit=jit)
    cfg = _cfg(log)
    assert cfg.gate_reset_after == 2
    b = run_filter(log, cfg, _offset_start(log, cfg), "closed", "x", jit=jit)
    assert a.meta["fixes_used"] == 0                            # locked out for good
    ib = b.innovations
    assert not ib.accepted[0] and ib.accepted[1]               # the 2nd agreeing rejected fix re-anchors ...
    assert ib.reanchor[1] == 1 and not ib.reanchor[2:].any()
    assert ib.nis[1] > 1e3                                     # ... and its recorded NIS is the honest one
    assert ib.accepted[-20:].all()                             # then it tracks again
    tr_lat = np.interp(b.t[-1], log.truth.t, log.truth.lat)
    assert abs(b.lat[-1] - tr_lat) * 6.37e6 < 5.0


def test_receiver_sigma_floor():
    from insgps_cli.estimators.ekf import floor_covariance

    c = np.array([[[1e-4, 5e-5, 0.0], [5e-5, 1e-4, 0.0], [0.0, 0.0, 4.0]]])
    f = floor_covariance(c, np.array([0.05, 0.0, 1.0]))
    sd = np.sqrt(np.diagonal(f[0]))
    np.testing.assert_allclose(sd, [0.05, 0.01, 2.0])
    corr = lambda m: m[0, 1] / np.sqrt(m[0, 0] * m[1, 1])  # noqa: E731
    assert corr(f[0]) == pytest.approx(corr(c[0]))             # correlations kept
    z = floor_covariance(np.zeros((1, 3, 3)), np.array([0.1, 0.1, 0.2]))
    np.testing.assert_allclose(np.diagonal(z[0]), [0.01, 0.01, 0.04])
    assert floor_covariance(c, np.zeros(3)) is c
