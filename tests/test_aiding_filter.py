"""Aiding in the EKF's loop, against the generator's truth: the simulated car (consumer IMU,
odometer with a drawn scale factor) through 60 s GNSS outages, with and without NHC + odometer;
ZUPT at the car's stops; the recorded innovations and the summary's counts."""

from __future__ import annotations

import numpy as np
import pytest

from insgps_cli import config as C
from insgps_cli import metrics
from insgps_cli.errors import UsageError
from insgps_cli.estimators.ekf import run_filter
from insgps_cli.estimators.init import initial_state
from insgps_cli.outages import outage_windows, remove_gps
from insgps_cli.sim.generate import physical_tuning
from insgps_cli.sim.setup import build_generation


@pytest.fixture(scope="module")
def car():
    log = build_generation("car", preset="consumer").generate(1)        # 600 s
    win = outage_windows(90.0, 60.0, 120.0, float(log.imu.t[-1]))
    cut, _ = remove_gps(log, win)
    doc, _ = C.resolve(None, {}, None, physical_tuning(log.meta, log.imu))
    return log, cut, win, doc


def _run(car, sources, mode="closed", **aiding):
    log, cut, win, doc = car
    doc = {k: dict(v) for k, v in doc.items()}
    doc["aiding"].update(sources=sources, **aiding)
    cfg = C.to_si(doc)
    res = run_filter(cut, cfg, initial_state(cut, cfg, None), mode, "ekf")
    od = metrics.outage_drift(res, win, log.truth.t, log.truth.lat, log.truth.lon, log.truth.h)
    return res, od["kfgins_table2"]["rms_max_3d_norm_m"]


def test_nhc_odometer_shrinks_the_outage_drift(car):
    _, free = _run(car, "")
    res, aided = _run(car, "nhc,odometer")
    assert free / aided >= 5.0, (free, aided)
    s = res.meta["aiding"]["summary"]
    # 10 Hz over 600 s while the car moves (above nhc_min_speed): parked 30 s, stops of 10 s per 120 s block
    assert s["nhc"]["updates"] == s["nhc"]["accepted"] > 4500
    assert s["odometer"]["updates"] > 5900
    # the odometer's innovations against its S (1 dof), and its scale factor found; this IMU has scale-factor
    # and misalignment errors the 15 IMU states do not model: the forward accelerometer's scale error makes
    # the INS speed look scaled and the odometer scale state takes it (measured -2.322 % against -2.230 %,
    # 7 sigma; test_odometer_scale_state_against_truth is the consistency check, on an IMU without them)
    assert 0.8 < s["odometer"]["mean_nis"] < 1.2
    true_scale = car[0].meta["odometer_scale"]
    assert abs(s["odometer"]["scale_factor"] - true_scale) < 1.5e-3
    i = res.meta["aiding"]["states"]["odometer_scale"]
    assert i == 15 and res.sigma.shape[1] == 16 and res.p_update.shape[1:] == (16, 16)
    rec = res.meta["aiding"]["records"]["odometer"]
    assert rec["nu"].shape == (s["odometer"]["updates"], 1) and np.all(rec["s"] > 0)


def test_zupt_holds_the_velocity_at_the_stops(car):
    log = car[0]
    res, _ = _run(car, "zupt,zaru")
    s = res.meta["aiding"]["summary"]
    assert s["zupt"]["accepted"] > 100 and s["still"]["epochs"] > 1000
    iv = res.meta["aiding"]["still"]                                  # intervals [start, end]
    still = np.zeros(len(res.t), dtype=bool)
    for a, b in iv:
        still |= (res.t >= a) & (res.t <= b)
    assert still.sum() == s["still"]["epochs"]
    tv = np.column_stack([np.interp(res.t, log.truth.t, log.truth.vel[:, i]) for i in range(3)])
    assert np.abs(np.linalg.norm(tv[still], axis=1)).max() < 0.05      # the detector's still epochs are stops
    err = np.abs(res.vel[still] - tv[still])
    assert np.percentile(err, 99) < 0.03 and err.max() < 0.2          # (the first ZUPT after an outage corrects)


def test_open_loop_aiding_agrees_with_the_closed_loop_on_a_good_imu():
    """Open loop (aiding predicted at the corrected solution) and closed loop are the same filter
    while the errors stay small (SPEC §5.5): on a tactical IMU their aided solutions agree."""
    log = build_generation("car", preset="tactical", duration=300.0).generate(3)
    win = outage_windows(120.0, 60.0, 120.0, float(log.imu.t[-1]))
    cut, _ = remove_gps(log, win)
    doc, _ = C.resolve(None, {}, None, physical_tuning(log.meta, log.imu))
    tac = (log, cut, win, doc)
    rc, dc = _run(tac, "nhc,odometer")
    ro, do = _run(tac, "nhc,odometer", mode="open")
    _, free = _run(tac, "", mode="open")
    assert do < 0.5 * free and abs(do - dc) < 0.1 * dc, (dc, do, free)
    assert np.abs(ro.vel - rc.vel).max() < 0.05


def test_aiding_errors(car):
    log, cut, win, doc = car
    d = {k: dict(v) for k, v in doc.items()}
    d["aiding"]["sources"] = "odometer"
    cfg = C.to_si(d)
    with pytest.raises(UsageError, match="no odometer"):
        run_filter(cut.with_(odometer=None), cfg, initial_state(cut, cfg, None), "closed", "ekf")


def test_recording_has_every_aiding_source(car, tmp_path):
    pytest.importorskip("rerun")
    from insgps_cli import recording

    res, _ = _run(car, "nhc,zupt,odometer")
    p = tmp_path / "aid.rrd"
    recording.write_recording(p, car[1], [recording.decimate_result(res, 20.0)], errors={}, props={}, max_rate_hz=20.0)
    series = recording.read_scalar_series(p)
    want = ["/aiding/ekf/nhc/v_lateral", "/aiding/ekf/nhc/v_vertical", "/aiding/ekf/nhc/nis", "/aiding/ekf/zupt/v_n",
            "/aiding/ekf/zupt/nis", "/aiding/ekf/odometer/speed", "/aiding/ekf/odometer/nis",
            "/aiding/ekf/odometer/scale", "/aiding/ekf/still"]
    missing = [e for e in want if e not in series]
    assert not missing, missing
    rec = res.meta["aiding"]["records"]["odometer"]
    t_ns, vals = series["/aiding/ekf/odometer/speed"]            # 10 Hz records under 20 Hz: all of them
    np.testing.assert_allclose(vals[:, 0], rec["nu"][:, 0])
    np.testing.assert_allclose(vals[:, 1], 3 * np.sqrt(rec["s"][:, 0]))
    t_ns, still = series["/aiding/ekf/still"]
    assert set(np.unique(still[:, 0])) == {0.0, 1.0}


def test_zupt_gives_way_when_the_velocity_drifted_beyond_p(car, monkeypatch):
    """Parked, no GNSS for the first 30 s, the initial velocity 0.5 m/s off with a sigma of 1 mm/s:
    the first ZUPTs put the error into the tilt, the velocity then drifts beyond P and the gate
    refuses the ZUPTs; after ZUPT_REANCHOR_AFTER refusals the velocity and attitude covariance give
    way and the standstill holds. Without that the velocity runs away (measured 4.1 m/s at 10 s)."""
    from insgps_cli.aiding import runner

    log, cut, win, doc = car
    parked, _ = remove_gps(log, [(0.0, 30.0)])
    d = {k: dict(v) for k, v in doc.items()}
    d["aiding"]["sources"] = "zupt"
    cfg = C.to_si(d)
    init = initial_state(parked, cfg, "truth")
    init.vel = np.asarray(init.vel, float) + np.array([0.5, 0.0, 0.0])
    init.sigma = np.asarray(init.sigma, float).copy()
    init.sigma[3:6] = 0.001

    def run():
        res = run_filter(parked, cfg, init, "closed", "ekf")
        return res, np.abs(res.vel[np.searchsorted(res.t, 10.0)]).max(), res.meta["aiding"]["summary"]["zupt"]

    res, err, s = run()
    assert s["reanchors"] >= 1 and err < 0.01, (err, s)
    monkeypatch.setattr(runner, "ZUPT_REANCHOR_AFTER", 1 << 40)
    _, err_never, s_never = run()
    assert s_never["reanchors"] == 0 and err_never > 1.0, (err_never, s_never)


def _all_aiding_epochs(res, accepted_only=False):
    rec = res.meta["aiding"]["records"]
    ts = [r["t"][r["accepted"]] if accepted_only else r["t"] for r in rec.values()]
    return np.searchsorted(res.t, np.unique(np.concatenate(ts)))


@pytest.mark.parametrize("sources", ["nhc,odometer", "zupt,zaru"])
def test_coarse_covariance_step_propagates_before_each_aiding_update(car, sources):
    """[filter] covariance_step > 0: P is propagated with the accumulated transition once per step and
    before every update, the aiding ones included. At the aiding epochs its sigma then equals the
    per-sample propagation's (covariance_step = 0, the reference) to the accumulated transition's
    second-order difference; a step of 0.3 s is no multiple of the 0.1 s update interval (without the
    propagation before the update: measured 0.1-0.3 relative)."""
    log, cut, win, doc = car
    res = {}
    for cs in (0.0, 0.3):
        d = {k: dict(v) for k, v in doc.items()}
        d["aiding"]["sources"] = sources
        d["filter"]["covariance_step"] = cs
        cfg = C.to_si(d)
        res[cs] = run_filter(cut, cfg, initial_state(cut, cfg, None), "closed", "ekf")
    a, b = res[0.0], res[0.3]
    ka = _all_aiding_epochs(a)
    np.testing.assert_array_equal(ka, _all_aiding_epochs(b))
    assert len(ka) > 300
    np.testing.assert_allclose(b.sigma[ka], a.sigma[ka], rtol=1e-3)
    for s in sources.split(","):
        sa, sb = a.meta["aiding"]["summary"][s], b.meta["aiding"]["summary"][s]
        assert sa["accepted"] == sb["accepted"] and abs(sa["mean_nis"] - sb["mean_nis"]) < 1e-3 * sa["mean_nis"]
    assert np.abs(b.lat - a.lat).max() * 6.4e6 < 0.01


def test_rts_smoother_takes_the_aiding_updates(car):
    """ekf-rts with --aiding: the backward pass goes through each epoch's aiding updates as it goes
    through the fixes (docs/rts.md). Against the generator's truth: the smoothed solution through the
    60 s outages drifts less than the aided forward filter and than the smoother without aiding, its
    sigma is never above the forward sigma, its errors lie within it."""
    from insgps_cli.estimators.rts import run_rts

    log, cut, win, doc = car
    ref = (log.truth.t, log.truth.lat, log.truth.lon, log.truth.h)
    out = {}
    for src in ("", "nhc,odometer"):
        d = {k: dict(v) for k, v in doc.items()}
        d["aiding"]["sources"] = src
        cfg = C.to_si(d)
        init = initial_state(cut, cfg, None)
        sm = run_rts(cut, cfg, init, "ekf-rts")
        fwd = run_filter(cut, cfg, init, "closed", "ekf")
        out[src] = (sm, fwd, metrics.outage_drift(sm, win, *ref)["kfgins_table2"]["rms_max_3d_norm_m"],
                    metrics.outage_drift(fwd, win, *ref)["kfgins_table2"]["rms_max_3d_norm_m"])
    sm, fwd, d_s, d_f = out["nhc,odometer"]
    d_s_free = out[""][2]
    # no gate recovery on this log: the smoother's forward pass is the aided ekf-closed, bit for bit
    np.testing.assert_array_equal(sm.forward.lat, fwd.lat)
    assert sm.meta["aiding"]["summary"] == fwd.meta["aiding"]["summary"]
    assert np.all(sm.sigma <= sm.forward.sigma * (1 + 1e-9) + 1e-15)
    np.testing.assert_allclose(sm.sigma[-1], sm.forward.sigma[-1], rtol=1e-12)
    assert d_s < 0.75 * d_f and d_s < 0.85 * d_s_free, (d_s, d_f, d_s_free)
    es = metrics.error_series(sm, log.truth)
    z = es.pos / es.sigma_pos
    assert 0.3 < np.sqrt(np.mean(z ** 2)) < 2.0
    # the smoothed velocity between the aiding epochs inside an outage: the aiding information reached
    # them (the smoothed sigma well below the forward one there, not only at the fixes)
    t0, t1 = win[0]
    inside = (sm.t > t0 + 5) & (sm.t < t1 - 5)
    assert np.median(sm.sigma[inside, 4] / sm.forward.sigma[inside, 4]) < 0.9


def test_compose_reset_is_the_sequence_of_resets():
    """Two closed-loop resets with dx1 then dx2 (SPEC §5.6: C <- Exp(phi) C, the rest additive) equal one
    with the composed correction; against scipy's rotation composition."""
    from scipy.spatial.transform import Rotation

    from insgps_cli.aiding.runner import _compose_reset

    rng = np.random.default_rng(5)
    for _ in range(5):
        d1, d2 = rng.normal(0, 0.05, 16), rng.normal(0, 0.05, 16)
        acc = np.zeros(16)
        _compose_reset(acc, d1)
        _compose_reset(acc, d2)
        want = (Rotation.from_rotvec(d2[6:9]) * Rotation.from_rotvec(d1[6:9])).as_rotvec()
        np.testing.assert_allclose(acc[6:9], want, atol=1e-12)
        keep = np.r_[0:6, 9:16]
        np.testing.assert_allclose(acc[keep], (d1 + d2)[keep], atol=1e-15)


def test_rts_smoother_with_a_zupt_re_anchoring(car):
    """The parked start of test_zupt_gives_way_when_the_velocity_drifted_beyond_p under ekf-rts: in the
    smoother's forward pass the re-anchoring ZUPT is used with its prior P (no inflation: the model stays
    linear-Gaussian, docs/rts.md), the backward pass goes through, and the smoothed velocity at the
    stop is right."""
    from insgps_cli.estimators.rts import run_rts

    log, cut, win, doc = car
    parked, _ = remove_gps(log, [(0.0, 30.0)])
    d = {k: dict(v) for k, v in doc.items()}
    d["aiding"]["sources"] = "zupt"
    cfg = C.to_si(d)
    init = initial_state(parked, cfg, "truth")
    init.vel = np.asarray(init.vel, float) + np.array([0.5, 0.0, 0.0])
    init.sigma = np.asarray(init.sigma, float).copy()
    init.sigma[3:6] = 0.001
    sm = run_rts(parked, cfg, init, "ekf-rts")
    s = sm.meta["aiding"]["summary"]["zupt"]
    assert s["reanchors"] >= 1
    assert np.all(sm.sigma <= sm.forward.sigma * (1 + 1e-9) + 1e-15)
    k = np.searchsorted(sm.t, 10.0)
    assert np.abs(sm.vel[k]).max() < 0.01


def test_nhc_gives_no_yaw_at_a_standstill(car):
    """Parked (the first 30 s of the car, GNSS on), the yaw is unobservable: no measurement may shrink its
    sigma below the free growth (gyro bias and ARW). The NHC's attitude Jacobian -C^T [v_hat x] is taken
    at the estimated velocity, which at a standstill is noise: applied there (nhc_min_speed = 0) it
    pretends to see the yaw. Measured by Monte Carlo (car, 10 runs, NHC sigma 5 mm/s): yaw RMS/sigma at
    the stops 1.93 (consumer) and 1.81 (tactical) with it, 1.14 and 1.06 above 0.5 m/s only."""
    log, cut, win, doc = car
    k = int(np.searchsorted(log.imu.t, 29.0))
    sig = {}
    for src, ms in (("", 0.5), ("nhc", 0.5), ("nhc", 0.0)):
        d = {k_: dict(v) for k_, v in doc.items()}
        d["aiding"].update(sources=src, nhc_min_speed=ms, nhc_sigma_lateral=0.005, nhc_sigma_vertical=0.005)
        cfg = C.to_si(d)
        res = run_filter(log, cfg, initial_state(log, cfg, None), "closed", "ekf")
        sig[(src, ms)] = res.sigma[np.searchsorted(res.t, log.imu.t[k]), 8]
    assert abs(sig[("nhc", 0.5)] / sig[("", 0.5)] - 1) < 1e-9
    assert sig[("nhc", 0.0)] < 0.97 * sig[("", 0.5)], sig


def test_nees_covariance_at_a_fix_epoch_is_after_its_aiding_updates(car):
    """At a fix epoch that also has aiding updates (NHC and odometer at 10 Hz fall on the 1 Hz fixes) the
    output is the state after all of them, so the P the NEES takes there (p_update) is P after them: its
    diagonal is the output sigma of that epoch (with P after the fix alone it was larger: the NEES of
    the aided filter looked conservative)."""
    res, _ = _run(car, "nhc,odometer")
    k = np.searchsorted(res.t, res.p_update_t)
    assert np.all(res.t[k] == res.p_update_t)
    aided = np.isin(k, _all_aiding_epochs(res, accepted_only=True))
    assert aided.sum() > 200
    np.testing.assert_allclose(np.sqrt(np.diagonal(res.p_update, axis1=1, axis2=2)), res.sigma[k], rtol=1e-12)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_odometer_scale_state_against_truth(seed):
    """The odometer scale factor as an error state (index 15), against the generator's drawn one, on a car
    whose IMU errors are those the 15 IMU states model (no scale factor / misalignment): the estimate
    within 3 sigma at the end and over the run (its error normalised by its sigma, RMS over the epochs
    after the first minute, near 1; measured 0.5-1.5 over seeds 1-6), sigma well below the drawn 1 %."""
    log = build_generation("car", preset="consumer", no_scale_misalignment=True).generate(seed)
    win = outage_windows(90.0, 60.0, 120.0, float(log.imu.t[-1]))
    cut, _ = remove_gps(log, win)
    doc, _ = C.resolve(None, {}, None, physical_tuning(log.meta, log.imu))
    res, _ = _run((log, cut, win, doc), "nhc,odometer")
    truth = log.meta["odometer_scale"]
    est = res.extra["odometer_scale"]
    sig = res.sigma[:, res.meta["aiding"]["states"]["odometer_scale"]]
    assert abs(est[-1] - truth) < 3 * sig[-1] and sig[-1] < 5e-4
    late = res.t > 60.0
    assert np.sqrt(np.mean(((est[late] - truth) / sig[late]) ** 2)) < 2.0
    s = res.meta["aiding"]["summary"]["odometer"]
    assert s["scale_factor"] == est[-1] and abs(s["scale_factor_sigma"] - sig[-1]) < 1e-12


def test_odometer_scale_random_walk(car):
    """[aiding] odometer_scale_rw: the scale factor's variance grows by rw^2 dt between its updates (added
    before each odometer update): its sigma after the outages' first update is larger than without it,
    and the final sigma no smaller."""
    a, _ = _run(car, "nhc,odometer")
    b, _ = _run(car, "nhc,odometer", odometer_scale_rw=0.1)      # %/sqrt(h)
    i = a.meta["aiding"]["states"]["odometer_scale"]
    assert b.sigma[-1, i] > 1.5 * a.sigma[-1, i], (a.sigma[-1, i], b.sigma[-1, i])


@pytest.mark.parametrize("seed", [1, 2])
def test_nhc_noise_does_not_drive_the_vertical_accelerometer_states(seed):
    """The 27-state filter with NHC + ZUPT + odometer on the consumer car with the [vehicle] motion
    (5 mm/s lateral / vertical / parked, whose acceleration the accelerometers measure; GNSS outage
    120-180 s): with the accelerometer states' F columns at the measured specific force the NHC's noise
    (that motion's velocity) is correlated with the gain on the z scale factor, which ends ~6 sigma off
    and the z bias ~4 sigma (through g; the same sign on every seed); at the constrained motion's specific
    force (the default, docs/aiding.md) both end within their sigma's reach (measured, seeds 1-3:
    b_az -0.61 / -0.43 / -0.76 sigma, s_az 1.15 / 1.47 / 0.90; measured force 4.3 / 4.3 / 4.0 and
    6.0 / 6.2 / 5.7). Truth: the generator's bias and drawn scale factor."""
    import dataclasses

    from insgps_cli.sim.generate import VehicleMotionSpec

    g = build_generation("car", preset="consumer", duration=300.0)
    g = dataclasses.replace(g, motion_spec=VehicleMotionSpec(sigma_lateral=0.005, sigma_vertical=0.005,
                                                             sigma_standstill=0.005))
    log = g.generate(seed)
    cut, _ = remove_gps(log, outage_windows(120.0, 60.0, 1e9, float(log.imu.t[-1])))
    out = {}
    for force in ("constrained", "measured"):
        doc, _ = C.resolve(None, {"filter": {"states": 27}, "aiding": {"sources": "nhc,zupt,odometer",
                                                                      "nhc_specific_force": force}},
                           None, physical_tuning(log.meta, log.imu, states=27))
        cfg = C.to_si(doc)
        res = run_filter(cut, cfg, initial_state(cut, cfg, None), "closed", "x")
        e_b = (res.bias_accel[-1, 2] - log.truth.bias_accel[-1, 2]) / res.sigma[-1, 11]
        e_s = (res.extra["imu_errors"][-1, 5] - log.truth.sensor_errors["scale_accel"][2]) / res.sigma[-1, 20]
        out[force] = (e_b, e_s)
    assert abs(out["constrained"][0]) < 2.0 and abs(out["constrained"][1]) < 2.5, out
    assert out["measured"][0] > 3.0 and out["measured"][1] > 4.0, out
