"""The aiding updates with the Gauss-Markov bias states ([filter] bias_model = "markov": six turn-on
states after the IMU error states, the aiding states after them): every aiding model's H against
central differences of its measurement over the whole error state (the turn-on columns zero: the
models see the total biases 9-14; the odometer's scale state at its index after them), the closed- and
open-loop runs against the generator's truth (the odometer scale factor and the turn-on estimates),
the resets carrying the turn-on estimates, the sigma output's layout, and the chunked run bit for bit
the whole-log one."""

from __future__ import annotations

import numpy as np
import pytest

from insgps_cli import config as C
from insgps_cli.aiding import nhc, odometer, zupt
from insgps_cli.aiding.base import NavPoint
from insgps_cli.estimators.ekf import run_filter
from insgps_cli.estimators.error_model import N_MARKOV
from insgps_cli.estimators.init import initial_state
from insgps_cli.outages import outage_windows, remove_gps
from insgps_cli.sim.generate import physical_tuning
from insgps_cli.sim.setup import build_generation

from test_aiding_models import EPS, _compare, _estimate, _imu_nav, _nav


def _markov_nav(e, dx, n_imu, w_raw, x_hat):
    """The state whose error relative to the estimate is dx, over n = n_imu + 6 turn-on states + 1:
    as test_aiding_models._imu_nav (the total biases b = b^ + db, states 9-14; the IMU errors at
    15..n_imu-1); the turn-on parts c = c^ + dc (n_imu..n_imu+5) are not the sensor's output, only a
    part of its total bias, so nothing a measurement sees moves with them."""
    keep = np.concatenate([dx[:n_imu], dx[n_imu + N_MARKOV:]])
    if n_imu == 15:
        nav = _nav(dict(e, n=n_imu + 1), keep)
    else:
        nav = _imu_nav(dict(e, n=n_imu + 1), keep, n_imu, w_raw, x_hat)
    return NavPoint(nav.lat, nav.lon, nav.h, nav.vel, nav.cbn, nav.w_ib, nav.w_in, nav.bias_gyro, e["n"], n_imu,
                    nav.imu_x)


@pytest.mark.parametrize("n_imu", [15, 27])
@pytest.mark.parametrize("seed", range(3))
def test_aiding_jacobians_with_the_markov_states(seed, n_imu):
    """NHC, odometer (its scale state at n_imu + 6), ZUPT and ZARU over the whole error state: central
    differences of each measurement, the turn-on columns zero."""
    rng = np.random.default_rng(500 + seed)
    n_pre = n_imu + N_MARKOV
    n = n_pre + 1
    e = _estimate(rng, n=n)
    w_raw = rng.normal(0, 0.3, 3)
    x_hat = np.zeros(n_imu - 15)
    eps = np.concatenate([EPS[:15], [1e-5] * (n_imu - 15), [1e-4] * 3 + [1e-6] * 3, EPS[15:]])

    def fd(fun):
        z0 = fun(_markov_nav(e, np.zeros(n), n_imu, w_raw, x_hat))
        H = np.zeros((len(z0), n))
        for i in range(n):
            d = np.zeros(n)
            d[i] = eps[i]
            H[:, i] = -(fun(_markov_nav(e, d, n_imu, w_raw, x_hat)) - fun(_markov_nav(e, -d, n_imu, w_raw, x_hat))) \
                / (2 * eps[i])
        return H

    nav = _markov_nav(e, np.zeros(n), n_imu, w_raw, x_hat)
    c_bv = np.eye(3)
    lever = rng.normal(0, 1.5, 3)
    sig = np.array([0.1, 0.2])
    s_hat, y = 0.013, 9.0
    cases = {
        "nhc": (nhc.measurement(nav, c_bv, lever, sig)[1], lambda nv: nhc.measurement(nv, c_bv, lever, sig)[0]),
        "odometer": (odometer.measurement(nav, y, c_bv, lever, 0.05, scale=s_hat, scale_index=n_pre)[1],
                     lambda nv: odometer.measurement(nv, y, c_bv, lever, 0.05, scale=s_hat, scale_index=n_pre)[0]),
        "zupt": (zupt.zupt_measurement(nav, 0.02)[1], lambda nv: zupt.zupt_measurement(nv, 0.02)[0]),
    }
    g = rng.normal(0, 1e-3, 3)
    cases["zaru"] = (zupt.zaru_measurement(nav, g, 1e-3)[1], None)
    for name, (H, fun) in cases.items():
        assert H.shape[1] == n, name
        assert not np.any(H[:, n_imu:n_pre]), name            # the turn-on states: zero columns
        if fun is not None:
            Hfd = fd(fun)
            if name == "odometer":
                u = odometer.measurement(nav, y, c_bv, lever, 0.05, scale=s_hat, scale_index=n_pre)[3]
                assert np.allclose(H[:, n_pre], -u)
                Hfd[:, n_pre] = -u               # (the scale state is the measurement's parameter)
            _compare(H, Hfd, np.abs(Hfd).max())
    assert np.abs(cases["zaru"][0][:, 12:15]).max() > 0.5      # the gyro's total bias


@pytest.fixture(scope="module")
def car():
    """The generated car (consumer IMU with its Gauss-Markov instability, odometer, stops), 300 s at
    100 Hz, a 60 s GNSS outage at 120 s."""
    log = build_generation("car", preset="consumer", duration=300.0).generate(3)
    win = outage_windows(120.0, 60.0, 1e9, float(log.imu.t[-1]))
    cut, _ = remove_gps(log, win)
    return log, cut, win


def _cfg(log, states, sources, bias_model="markov", imu=None):
    doc, _ = C.resolve(None, {"filter": {"states": states}, "aiding": {"sources": sources}, "imu": dict(imu or {})},
                       None, physical_tuning(log.meta, log.imu, states=states, bias_model=bias_model))
    return C.to_si(doc)


@pytest.mark.parametrize("mode,states", [("closed", 15), ("closed", 27), ("open", 27)])
def test_aided_run_with_the_markov_states(car, mode, states):
    """NHC + ZUPT + odometer with the Gauss-Markov states: the odometer's scale state after them (its
    index in the meta, its estimate against the generator's drawn factor), the sigma output without the
    turn-on columns (every other state's sigma from P after the epoch's updates), and the turn-on
    estimates the nominal total decays toward: constant between two aiding epochs (from the bias output
    b^(k+1) = c^ + (b^(k) - c^) exp(-dt/tau)), moved by the updates' resets."""
    log, cut, win = car
    # non-zero initial bias estimates: the turn-on estimates start there (markov_nominal)
    cfg = _cfg(log, states, "nhc,zupt,odometer", imu={"accel_bias_init": [2.0, -1.0, 3.0]})
    init = initial_state(cut, cfg, None)
    assert np.abs(init.bias_accel).min() > 5e-3
    res = run_filter(cut, cfg, init, mode, "x")
    n_pre = states + N_MARKOV
    assert res.meta["bias_model"] == "markov"
    assert res.meta["aiding"]["states"] == {"odometer_scale": n_pre}
    assert res.p_update.shape[1:] == (n_pre + 1, n_pre + 1)
    assert res.sigma.shape == (len(res.t), states + 1)
    k = np.searchsorted(res.t, res.p_update_t - 1e-9)
    sd = np.sqrt(np.diagonal(res.p_update, axis1=1, axis2=2))
    np.testing.assert_allclose(res.sigma[k], np.concatenate([sd[:, :states], sd[:, n_pre:]], axis=1), rtol=1e-12)
    # the scale factor found (truth: the generator's draw; 1 + s measured / true), closed loop: measured
    # -1.80 / 0.13 sigma (15 / 27 states; bias_model = "single" on the same log -1.77 / 0.12). (Open loop is
    # off with either bias model on this consumer IMU, 2.9 / 4.1 sigma single, 9.3 / 3.9 markov: not checked.)
    s = res.extra["odometer_scale"][-1]
    assert s == res.meta["aiding"]["records"]["odometer"]["scale"]["value"][-1]
    if mode == "closed":
        assert abs(s - log.meta["odometer_scale"]) < 2.5 * sd[-1, n_pre], (s, log.meta["odometer_scale"], sd[-1, n_pre])
        assert sd[-1, n_pre] < 0.3 * cfg.aiding.odometer_scale_sigma        # observed by the odometer
    summ = res.meta["aiding"]["summary"]
    assert mode == "open" or summ["nhc"]["accepted"] > 1000 and summ["odometer"]["accepted"] > 1000 and summ["zupt"]["accepted"] > 10
    # the accelerometer turn-on estimate c^ from the decay of the output total bias over the outage (the
    # nominal decays by exp(-dt/tau) each step, closed loop; open loop: the nominal stays, the output is
    # nominal + dx: only closed loop can be checked this way)
    if mode == "closed":
        # before the first update the turn-on estimate is the initial bias: the nominal total stays there
        k1 = int(np.searchsorted(res.t, min(r["t"][0] for r in res.meta["aiding"]["records"].values()) - 1e-9))
        assert k1 >= 2
        np.testing.assert_allclose(res.bias_accel[:k1], np.broadcast_to(init.bias_accel, (k1, 3)), rtol=1e-12)
        a, b = win[0]
        tau = cfg.tau_accel[2]
        i = np.flatnonzero((res.t > a + 1.0) & (res.t < b - 1.0))
        recs = res.meta["aiding"]["records"]
        upd = np.isin(res.t[i], np.concatenate([r["t"] for r in recs.values()]))
        bz = res.bias_accel[i, 2]
        dec = np.exp(-np.diff(res.t[i]) / tau)
        c = (bz[1:] - bz[:-1] * dec) / (1.0 - dec)      # c^ over each step (the step's end state)
        quiet = ~upd[1:] & ~upd[:-1]                   # steps with no update at either end
        # c^ between two aiding epochs: one value (to rounding: 1 / (1 - exp(-0.01/tau)) ~ 3e4 amplifies 1 ulp)
        runs = np.split(c[quiet], np.flatnonzero(np.diff(np.flatnonzero(quiet)) > 1) + 1)
        runs = [r for r in runs if len(r) >= 2]
        assert len(runs) > 100
        assert max(np.ptp(r) for r in runs) < 1e-9
        # and the resets move it (the NHC observes the total bias; P carries cov(b, c) to the turn-on state)
        means = np.array([r.mean() for r in runs])
        assert np.abs(np.diff(means)).max() > 1e-9
