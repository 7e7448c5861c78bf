"""Recovery of the closed-loop EKF after GNSS outages and jumps (issue 16 §2): the re-anchoring of
[gps] gate_reset_after / reanchor_timeout (estimators/_ekf_kernel._reanchor_kind), measured against the
generator's truth on RTK-grade simulated fixes."""

from __future__ import annotations

import numpy as np
import pytest

from insgps_cli import config, earth
from insgps_cli.estimators.ekf import reanchor_events, reanchor_message, run_filter
from insgps_cli.estimators.init import initial_state
from insgps_cli.log import Gps
from insgps_cli.metrics import position_error_ned, truth_at
from insgps_cli.outages import remove_gps
from insgps_cli.pipeline import _report_reanchors
from insgps_cli.sim import gnss, sensors
from insgps_cli.sim.generate import generate, physical_tuning
from insgps_cli.sim.trajectory import scenario

SIG = (0.02, 0.02, 0.04)     # RTK-grade fixes [m]


@pytest.fixture(scope="module")
def rtk_log():
    return generate(scenario("figure8", duration=120.0), imu_rate=100.0, imu_spec=sensors.get_preset("consumer"),
                    preset_name="consumer", gps_spec=gnss.GpsSpec(rate=4.0, sigma_pos=SIG, sigma_vel=(0.02,) * 3),
                    gps_preset="", mag_spec=None, seed=3)


def _cfg(log, noise_scale=1.0, **gps):
    phys = physical_tuning(log.meta, log.imu)
    phys["gps"] = {**phys["gps"], "sigma_pos": list(SIG), "sigma_vel": [0.02] * 3}
    doc, _ = config.resolve(None, {"gps": gps} if gps else {}, None, phys)
    for k in ("arw", "vrw", "gyro_bias_rw", "accel_bias_rw"):
        doc["imu"][k] *= noise_scale            # < 1: a filter that believes in a better IMU than it has
    return config.to_si(doc)


def _herr(res, truth):
    m, tr = truth_at(truth, res.t)
    e = position_error_ned(res.lat[m], res.lon[m], res.h[m], tr["lat"], tr["lon"], tr["h"])
    return res.t[m], e


def test_outage_recovers_within_2_s_with_a_warning(rtk_log):
    """A filter 10x too confident in its IMU drifts 7x its sigma in a 30 s outage; the first
    returning fix is rejected, the second agrees with it and re-anchors: 2 s after the outage the
    error is back within the fixes' noise. Without re-anchoring it stays locked out."""
    log, _ = remove_gps(rtk_log, [(50.0, 80.0)])
    cfg = _cfg(log, 0.1)
    init = initial_state(log, cfg, "truth")
    r = run_filter(log, cfg, init, "closed", "ekf-closed")
    t, e = _herr(r, rtk_log.truth)
    eh = np.hypot(e[:, 0], e[:, 1])
    k_end = np.searchsorted(t, 80.0) - 1
    sig_h = np.hypot(r.sigma[k_end, 0], r.sigma[k_end, 1])
    assert eh[k_end] > 4 * sig_h                                   # the drift its sigma did not admit
    ev = [x for x in r.meta["reanchors"] if 80.0 <= x["t"] < 81.0]
    assert len(ev) == 1 and ev[0]["kind"] == "drift" and ev[0]["t"] <= 80.5
    assert ev[0]["since_accepted_s"] > 30.0
    after = (t >= 82.0) & (t <= 90.0)
    assert eh[after].max() < 3 * np.hypot(*SIG[:2])                # within the GNSS noise from 2 s on
    warned = []
    _report_reanchors("ekf-closed", r.meta["reanchors"], warned.append)
    assert any(f"re-anchored on the GNSS at t={ev[0]['t']:.2f} s" in w for w in warned)

    locked = run_filter(log, _cfg(log, 0.1, gate_reset_after=0), init, "closed", "ekf-closed")
    tl, el = _herr(locked, rtk_log.truth)
    assert np.hypot(el[:, 0], el[:, 1])[(tl >= 82.0) & (tl <= 90.0)].min() > 1.0
    assert not locked.meta["reanchors"]


def _jumped(log, t_jump=60.0, north=100.0):
    g = log.gps
    lat = g.lat.copy()
    rm, _ = earth.radii(g.lat)
    lat = np.where(g.t >= t_jump, lat + north / (rm + g.h), lat)
    return log.with_(gps=Gps(t=g.t, lat=lat, lon=g.lon, h=g.h, pos_cov=g.pos_cov, vel=g.vel, vel_cov=g.vel_cov))


@pytest.mark.parametrize("jit", [False, True])
def test_persistent_gnss_jump_is_followed_with_a_warning(rtk_log, jit):
    """A persistent 100 m jump of the fixes 0.25 s after an accepted one: no INS drifts that far in
    that time. The filter re-anchors on it (position only), says so, and velocity and attitude keep
    their accuracy."""
    if jit:
        pytest.importorskip("numba")
    log = _jumped(rtk_log)
    cfg = _cfg(log)
    r = run_filter(log, cfg, initial_state(log, cfg, "truth"), "closed", "ekf-closed", jit=jit)
    ev = r.meta["reanchors"]
    assert [x["kind"] for x in ev] == ["jump"]
    assert ev[0]["first_rejected_t"] == 60.0 and ev[0]["t"] == 60.25 and ev[0]["rejected_before"] == 1
    assert ev[0]["innovation_m"] == pytest.approx(100.0, abs=0.5)
    msg = reanchor_message("ekf-closed", ev[0])
    assert msg.startswith("ekf-closed: GNSS position jump at t=60.00 s") and "re-anchored on them" in msg
    t, e = _herr(r, log.truth)
    late = t > 62.0
    assert np.all(np.abs(e[late, 0] - 100.0) < 0.2)                # it follows the fixes, with a warning
    m, tr = truth_at(log.truth, r.t)
    dv = r.vel[m][late] - tr["vel"][late]
    assert np.abs(dv).max() < 0.1                                  # velocity untouched by the jump
    assert r.innovations.accepted[-40:].all()


def test_isolated_outliers_do_not_re_anchor(rtk_log):
    """Single outliers (every 10 s, 50 m off in alternating directions) are rejected and never
    re-anchor the filter: the next fix disagrees with them."""
    g = rtk_log.gps
    lat = g.lat.copy()
    bad = np.flatnonzero((np.round(g.t * 4) % 40 == 0) & (g.t > 5))
    lat[bad] += np.where(np.arange(len(bad)) % 2, 50.0, -50.0) / 6.3781e6
    log = rtk_log.with_(gps=Gps(t=g.t, lat=lat, lon=g.lon, h=g.h, pos_cov=g.pos_cov, vel=g.vel, vel_cov=g.vel_cov))
    cfg = _cfg(log)
    r = run_filter(log, cfg, initial_state(log, cfg, "truth"), "closed", "ekf-closed")
    assert not r.meta["reanchors"]
    assert r.meta["fixes_rejected"] == len(bad)
    assert not r.innovations.accepted[np.isin(r.innovations.t, g.t[bad])].any()


def test_reanchor_events_from_innovations():
    """reanchor_events reads the streak and the gap back from the innovation record."""
    from insgps_cli.estimators.base import Innovations

    t = np.arange(10) * 0.25
    acc = np.array([1, 1, 1, 0, 0, 1, 1, 0, 1, 1], dtype=bool)
    re = np.array([0, 0, 0, 0, 0, 1, 0, 0, 2, 0])
    nu = np.zeros((10, 6))
    nu[5, :2] = [3.0, 4.0]
    inn = Innovations(t=t, nu=nu, s_diag=np.ones((10, 6)), nis=np.ones(10), dof=np.full(10, 6), accepted=acc,
                      reanchor=re)
    ev = reanchor_events(inn)
    assert [(x["t"], x["kind"], x["rejected_before"], x["since_accepted_s"]) for x in ev] == \
        [(1.25, "drift", 2, 0.75), (2.0, "jump", 1, 0.5)]
    assert ev[0]["innovation_m"] == 5.0 and ev[0]["first_rejected_t"] == 0.75
