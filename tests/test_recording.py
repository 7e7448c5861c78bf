"""Tests of the Rerun writer: decoded data, time base, decimation, quaternion order, properties, atomicity."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

pytest.importorskip("rerun")

from insgps_cli import earth, recording, rotation  # noqa: E402
from insgps_cli.estimators.base import Innovations, Result  # noqa: E402
from insgps_cli.log import Gps, Imu, Log, Truth  # noqa: E402

DT = 0.01          # 100 Hz
T_END = 60.0
LAT0, LON0, H0 = np.deg2rad(47.4), np.deg2rad(8.5), 500.0


def _straight_line(rng):
    """60 s at 100 Hz: 10 m/s heading 30°, slow roll/pitch wobble, with truth biases."""
    t = np.arange(0.0, T_END, DT)
    n = len(t)
    yaw = np.deg2rad(30.0)
    vel = np.tile([10.0 * np.cos(yaw), 10.0 * np.sin(yaw), 0.0], (n, 1))
    ned = vel * t[:, None]
    rm, rn = earth.radii(LAT0)
    lat = LAT0 + ned[:, 0] / (rm + H0)
    lon = LON0 + ned[:, 1] / ((rn + H0) * np.cos(LAT0))
    h = H0 - ned[:, 2]
    roll = 0.02 * np.sin(0.3 * t)
    pitch = 0.01 * np.cos(0.2 * t)
    q = rotation.euler_to_quat(roll, pitch, np.full(n, yaw))
    truth = Truth(t=t, lat=lat, lon=lon, h=h, vel=vel, quat=q,
                  bias_accel=np.tile([0.01, -0.02, 0.03], (n, 1)),
                  bias_gyro=np.tile([1e-5, -2e-5, 3e-5], (n, 1)))
    imu = Imu(t=t, gyro=rng.normal(0, 1e-3, (n, 3)), accel=rng.normal(0, 1e-2, (n, 3)) + [0, 0, -9.81])
    tg = t[::100]                                   # 1 Hz, 60 fixes
    ig = np.arange(0, n, 100)
    gvel = vel[ig] + rng.normal(0, 0.05, (len(ig), 3))
    gvel[5] = np.nan                                # one fix without velocity
    gps = Gps(t=tg, lat=lat[ig] + rng.normal(0, 1e-7, len(ig)), lon=lon[ig] + rng.normal(0, 1e-7, len(ig)),
              h=h[ig] + rng.normal(0, 1.0, len(ig)), vel=gvel)
    return Log(imu=imu, gps=gps, truth=truth, t0_ns=1_700_000_000_000_000_000, time_base="unix",
               meta={"source": "synthetic.mcap"})


def _fake_result(name, log, rng, scale):
    tr = log.truth
    n = len(tr.t)
    drift = scale * rng.normal(0, 1.0, (n, 3)).cumsum(axis=0) * 1e-3
    rm, rn = earth.radii(tr.lat)
    lat = tr.lat + drift[:, 0] / (rm + tr.h)
    lon = tr.lon + drift[:, 1] / ((rn + tr.h) * np.cos(tr.lat))
    h = tr.h - drift[:, 2]
    dq = rotation.rotvec_to_quat(rng.normal(0, 1e-3 * scale, (n, 3)))
    q = rotation.quat_normalize(rotation.quat_multiply(dq, tr.quat))
    sigma = np.abs(rng.normal(1.0, 0.1, (n, 15))) * scale + 0.01
    m = len(log.gps.t)
    nu = rng.normal(0, 1.0, (m, 6))
    nu[5, 3:] = np.nan
    s_diag = np.abs(rng.normal(2.0, 0.2, (m, 6)))
    dof = np.where(np.isnan(nu).any(axis=1), 3, 6)
    nis = np.nansum(nu ** 2 / s_diag, axis=1)
    accepted = np.ones(m, bool)
    accepted[[7, 21]] = False
    inn = Innovations(t=log.gps.t.copy(), nu=nu, s_diag=s_diag, nis=nis, dof=dof, accepted=accepted)
    return Result(name=name, t=tr.t.copy(), lat=lat, lon=lon, h=h, vel=tr.vel + drift * 0.1, quat=q,
                  bias_accel=tr.bias_accel + rng.normal(0, 1e-3, (n, 3)),
                  bias_gyro=tr.bias_gyro + rng.normal(0, 1e-6, (n, 3)),
                  sigma=sigma, innovations=inn)


def _errors(res, log):
    tr = log.truth
    ned_e = earth.geodetic_to_local_ned(res.lat, res.lon, res.h, LAT0, LON0, H0)
    ned_t = earth.geodetic_to_local_ned(tr.lat, tr.lon, tr.h, LAT0, LON0, H0)
    er = np.column_stack(rotation.quat_to_euler(res.quat))
    et = np.column_stack(rotation.quat_to_euler(tr.quat))
    nees_t = log.gps.t
    return SimpleNamespace(  # duck-typed like metrics.ErrorSeries; sigma_bias_gyro deliberately absent
        t=res.t, pos=ned_e - ned_t, vel=res.vel - tr.vel, att=rotation.wrap_angle(er - et),
        sigma_pos=res.sigma[:, 0:3], sigma_vel=res.sigma[:, 3:6], sigma_att=res.sigma[:, 6:9] * 1e-3,
        bias_accel=res.bias_accel - tr.bias_accel, sigma_bias_accel=res.sigma[:, 9:12] * 1e-2,
        bias_gyro=res.bias_gyro - tr.bias_gyro,
        nees=np.linspace(5, 25, len(nees_t)), nees_t=nees_t, nees_bounds=(6.26, 27.49))


@pytest.fixture(scope="module")
def scenario():
    rng = np.random.default_rng(7)
    log = _straight_line(rng)
    results = [_fake_result("ekf-closed", log, rng, 1.0), _fake_result("ins", log, rng, 3.0)]
    errors = {r.name: _errors(r, log) for r in results}
    return log, results, errors


PROPS = {"tool_version": "0.1.0", "command": "insgps run x.mcap -o out.rrd", "seed": 42,
         "config_toml": "[ekf]\nsigma_pos = 1.5\n", "input_sha256": "ab" * 32, "dt": 0.01}


@pytest.fixture(scope="module")
def written(scenario, tmp_path_factory):
    log, results, errors = scenario
    p = tmp_path_factory.mktemp("rrd") / "run.rrd"
    stats = recording.write_recording(p, log, results, errors=errors, props=PROPS, max_rate_hz=30.0,
                                      recording_id="test-run")
    return p, stats, recording.read_scalar_series(p)


def test_entities_exist(written):
    p, stats, series = written
    assert p.exists() and stats["bytes"] == p.stat().st_size > 0
    expected = ["/position/north", "/position/north/gps", "/velocity/down", "/velocity/down/gps",
                "/attitude/yaw", "/bias/accel/x", "/bias/gyro/z",
                "/error/ekf-closed/position", "/error/ins/attitude", "/error/ins/bias/accel",
                "/error/ins/bias/gyro", "/attitude_error/pitch",
                "/innovation/ins/pos_n", "/innovation/ins/vel_d", "/innovation/ins/nis",
                "/innovation/ins/rejected", "/nees/ekf-closed"]
    missing = [e for e in expected if e not in series]
    assert not missing, missing
    assert stats["entities"] >= len(expected)
    assert not any(k.startswith("/log_time") for k in series)


def test_values_roundtrip(written, scenario):
    p, _, series = written
    log, results, errors = scenario
    r = results[0]
    stride = 4                                  # 100 Hz -> <= 30 Hz: ceil(100/30) = 4
    # truth and both estimators share the stamps: one entity per plot, series [truth, ekf-closed, ins]
    t_ns, v = series["/position/north"]
    assert v.shape[1] == 3
    ned = earth.geodetic_to_local_ned(r.lat, r.lon, r.h, log.truth.lat[0], log.truth.lon[0], log.truth.h[0])
    np.testing.assert_allclose(v[:, 1], ned[::stride, 0], rtol=0, atol=1e-9)
    ned_ins = earth.geodetic_to_local_ned(results[1].lat, results[1].lon, results[1].h, log.truth.lat[0],
                                          log.truth.lon[0], log.truth.h[0])
    np.testing.assert_allclose(v[:, 2], ned_ins[::stride, 0], rtol=0, atol=1e-9)
    # truth starts at the reference point
    assert series["/position/east"][1][0, 0] == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(series["/velocity/down"][1][:, 0], log.truth.vel[::stride, 2], rtol=0, atol=0)
    # errors: per axis j the series [error, +3σ, −3σ] at 3j, 3j+1, 3j+2
    t_e, e = series["/error/ekf-closed/position"]
    es = errors["ekf-closed"]
    assert e.shape[1] == 9
    np.testing.assert_array_equal(t_e, t_ns)
    for j in range(3):
        np.testing.assert_allclose(e[:, 3 * j], es.pos[::stride, j], rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(e[:, 3 * j + 1], 3.0 * es.sigma_pos[::stride, j])
        np.testing.assert_array_equal(e[:, 3 * j + 2], -3.0 * es.sigma_pos[::stride, j])
    # attitude in degrees
    _, a = series["/attitude/roll"]
    roll = rotation.quat_to_euler(results[1].quat)[0]
    np.testing.assert_allclose(a[:, 2], np.rad2deg(roll[::stride]), atol=1e-9)
    # the attitude comparison: every estimator's error of that angle, in estimator order
    _, ae = series["/attitude_error/yaw"]
    np.testing.assert_allclose(ae[:, 1], np.rad2deg(errors["ins"].att[::stride, 2]), rtol=1e-12, atol=1e-12)
    # gyro bias in deg/h; no σ for it -> the error entity has the three errors alone
    _, bg = series["/bias/gyro/y"]
    np.testing.assert_allclose(bg[:, 0], -2e-5 * 180 / np.pi * 3600, rtol=1e-12)
    assert series["/error/ins/bias/gyro"][1].shape[1] == 3
    np.testing.assert_allclose(series["/error/ins/bias/gyro"][1][:, 1],
                               errors["ins"].bias_gyro[::stride, 1] * 180 / np.pi * 3600, rtol=1e-12)
    assert series["/error/ins/bias/accel"][1].shape[1] == 9


def test_time_base_and_decimation(written):
    _, _, series = written
    t_ns, _ = series["/position/north"]
    assert t_ns.dtype == np.int64
    assert t_ns[0] == 0
    d = np.diff(t_ns)
    assert np.all(d == 4 * 10_000_000)          # decimation x dt, exact integer ns
    assert len(t_ns) == len(range(0, 6000, 4))
    for ent in ("/error/ins/velocity", "/attitude/pitch", "/bias/accel/z"):
        t, _ = series[ent]
        assert np.median(np.diff(t)) * 1e-9 >= 1.0 / 30.0 - 1e-12
    # GPS at 1 Hz is below the limit: all 60 fixes kept, at whole seconds
    tg, _ = series["/position/down/gps"]
    np.testing.assert_array_equal(tg, np.arange(60) * 1_000_000_000)
    # the fix without velocity is skipped in the velocity plot and the innovation plot
    assert len(series["/velocity/north/gps"][0]) == 59
    assert len(series["/innovation/ins/vel_e"][0]) == 59
    assert len(series["/innovation/ins/pos_e"][0]) == 60


def test_innovation_nis_and_rejected(written, scenario):
    from scipy.stats import chi2

    _, _, series = written
    inn = scenario[1][1].innovations
    t, v = series["/innovation/ins/nis"]
    assert v.shape == (60, 3)
    np.testing.assert_allclose(v[:, 0], inn.nis)
    np.testing.assert_allclose(v[:, 1], chi2.ppf(0.025, inn.dof))
    np.testing.assert_allclose(v[:, 2], chi2.ppf(0.975, inn.dof))
    assert v[5, 2] == pytest.approx(chi2.ppf(0.975, 3))       # the 3-dof fix
    tr, vr = series["/innovation/ins/rejected"]
    np.testing.assert_array_equal(tr, [7_000_000_000, 21_000_000_000])
    np.testing.assert_allclose(vr[:, 0], inn.nis[[7, 21]])
    _, ip = series["/innovation/ins/pos_d"]
    np.testing.assert_allclose(ip[:, 1], 3 * np.sqrt(inn.s_diag[:, 2]))
    _, nees = series["/nees/ekf-closed"]
    assert nees.shape[1] == 3 and np.all(nees[:, 1] == 6.26) and np.all(nees[:, 2] == 27.49)


def test_full_rate(scenario, tmp_path):
    log, results, errors = scenario
    p = tmp_path / "full.rrd"
    recording.write_recording(p, log, results[:1], errors=None, max_rate_hz=None)
    series = recording.read_scalar_series(p, contents="/position/**")
    assert all(k.startswith("/position/") for k in series)
    t, v = series["/position/north"]
    assert len(t) == 6000 and v.shape[1] == 2                  # truth, ekf-closed
    np.testing.assert_array_equal(t, np.round(log.truth.t * 1e9).astype(np.int64))
    assert not any(k.startswith("/error") for k in recording.read_scalar_series(p))


def test_series_sent_in_blocks_read_back_whole(scenario, tmp_path, monkeypatch):
    """A series longer than SEND_ROWS goes out in several send_columns calls (several chunks):
    read back, every series has the same stamps and values as when sent in one call."""
    log, results, errors = scenario
    out = []
    for rows, name in ((10 ** 9, "one.rrd"), (1000, "blocks.rrd")):
        monkeypatch.setattr(recording, "SEND_ROWS", rows)
        p = tmp_path / name
        recording.write_recording(p, log, results, errors=errors, max_rate_hz=None)
        out.append(recording.read_scalar_series(p))
    one, blocks = out
    assert one.keys() == blocks.keys() and len(one["/position/north"][0]) == 6000
    for k in one:
        np.testing.assert_array_equal(blocks[k][0], one[k][0], err_msg=k)
        np.testing.assert_array_equal(blocks[k][1], one[k][1], err_msg=k)


def test_quaternion_xyzw(written, scenario):
    p, _, _ = written
    r = scenario[1][0]
    t, qx = recording.read_component(p, "/world/ekf-closed/body", "Transform3D:quaternion")
    ms = 10                                     # moving markers at <= 10 Hz
    assert qx.shape == (len(range(0, 6000, ms)), 4)
    np.testing.assert_array_equal(t, np.arange(0, 6000, ms) * 10_000_000)
    expect = rotation.quat_to_xyzw(r.quat[::ms])
    np.testing.assert_allclose(qx, expect, atol=1e-6)
    # the stored quaternion (xyzw) rotates body -> NED: scipy gives our C_b^n
    c = Rotation.from_quat(qx[:50]).as_matrix()
    np.testing.assert_allclose(c, rotation.quat_to_dcm(r.quat[:500:ms]), atol=1e-6)
    # not the scalar-first array read as xyzw
    assert not np.allclose(qx, r.quat[::ms], atol=1e-3)
    _, tr = recording.read_component(p, "/world/ekf-closed/body", "Transform3D:translation")
    _, north = recording.read_scalar_series(p, "/position/north")["/position/north"]
    np.testing.assert_allclose(tr[::2, 0], north[::5, 1], atol=1e-3)  # float32; common samples: every 20th


def test_properties(written):
    p, _, _ = written
    props = recording.read_properties(p)
    for k, v in PROPS.items():
        assert props[k] == v, k


def test_map_marker_degrees(written, scenario):
    p, _, _ = written
    r = scenario[1][1]
    _, ll = recording.read_component(p, "/map/ins/marker", "GeoPoints:positions")
    np.testing.assert_allclose(ll[:, 0], np.rad2deg(r.lat[::10]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(ll[:, 1], np.rad2deg(r.lon[::10]), rtol=0, atol=1e-12)


def test_failed_write_leaves_no_file(scenario, tmp_path, monkeypatch):
    log, results, errors = scenario
    calls = {"n": 0}
    real = recording._Writer.scalars_

    def boom(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == 10:
            raise RuntimeError("disk on fire")
        return real(self, *a, **k)

    monkeypatch.setattr(recording._Writer, "scalars_", boom)
    out = tmp_path / "bad.rrd"
    with pytest.raises(RuntimeError, match="disk on fire"):
        recording.write_recording(out, log, results, errors=errors)
    assert calls["n"] == 10
    assert list(tmp_path.iterdir()) == []


def test_replaces_existing_atomically(scenario, tmp_path):
    log, results, _ = scenario
    out = tmp_path / "r.rrd"
    out.write_bytes(b"old")
    recording.write_recording(out, log, results[:1], max_rate_hz=5.0)
    assert out.read_bytes()[:4] == b"RRF2"
    assert [x.name for x in tmp_path.iterdir()] == ["r.rrd"]


def test_no_truth_no_gps(scenario, tmp_path):
    log, results, _ = scenario
    bare = log.with_(truth=None, gps=None)
    r = results[0]
    out = tmp_path / "bare.rrd"
    recording.write_recording(out, bare, [r], max_rate_hz=10.0)
    series = recording.read_scalar_series(out)
    assert "/position/north/gps" not in series
    _, v = series["/position/north"]
    assert v.shape[1] == 1 and v[0, 0] == pytest.approx(0.0, abs=1e-9)      # reference = first estimator epoch


def test_map_zoom_fits_the_track():
    from insgps_cli.recording import map_zoom

    lat0 = np.radians(36.5)
    # a 90 km track (the thesis circle) needs zoom ~10 to be seen whole; a 100 m one the closest zoom
    z_big = map_zoom(lat0 + np.radians([0.0, 0.8]), np.radians([2.9, 3.9]))
    assert 9.0 <= z_big <= 10.5
    assert map_zoom(lat0 + np.array([0.0, 1e-5]), np.radians([2.9, 2.9])) == 18.0
    assert map_zoom(np.array([np.nan]), np.array([np.nan])) == 15.0


def test_decimated_errors_give_the_same_recording(scenario, tmp_path):
    """replay drops the full-rate error series once its statistics are computed and hands the
    recording a copy strided for display (decimate_errors): the recording is the same."""
    from insgps_cli import metrics

    log, results, _ = scenario
    es = metrics.error_series(results[0], log.truth)
    dec = recording.decimate_errors(es, 30.0)
    assert dec.display_strided and len(dec.t) < len(es.t) and dec.nees_t is es.nees_t
    assert recording.decimate_errors(es, None) is es
    out = []
    for k, e in enumerate((es, dec)):
        p = tmp_path / f"r{k}.rrd"
        recording.write_recording(p, log, results[:1], errors={results[0].name: e}, max_rate_hz=30.0,
                                  recording_id="same")
        out.append(recording.read_scalar_series(p))
    assert out[0].keys() == out[1].keys() and any(k.startswith("/error/") for k in out[0])
    for k in out[0]:
        np.testing.assert_array_equal(out[0][k][0], out[1][k][0])
        np.testing.assert_array_equal(out[0][k][1], out[1][k][1])


def test_source_on_other_stamps_is_its_own_entity(scenario, tmp_path):
    """An estimator that starts later (after an alignment) does not share the truth's display
    stamps: it keeps its own entity in the same plot, nothing is resampled."""
    import dataclasses

    log, results, _ = scenario
    late = results[1]
    k = 7                                            # not a multiple of the display stride 4
    late = dataclasses.replace(late, name="late", t=late.t[k:], lat=late.lat[k:], lon=late.lon[k:],
                               h=late.h[k:], vel=late.vel[k:], quat=late.quat[k:],
                               bias_accel=late.bias_accel[k:], bias_gyro=late.bias_gyro[k:],
                               sigma=late.sigma[k:])
    out = tmp_path / "late.rrd"
    recording.write_recording(out, log, [results[0], late], max_rate_hz=30.0)
    series = recording.read_scalar_series(out)
    t, v = series["/position/north"]
    assert v.shape[1] == 2                           # truth, ekf-closed
    tl, vl = series["/position/north/late"]
    assert vl.shape[1] == 1 and tl[0] == round(late.t[0] * 1e9)
    np.testing.assert_array_equal(tl, np.round(late.t[::4] * 1e9).astype(np.int64))
    assert "/bias/gyro/x/late" in series and "/attitude/yaw/late" in series


def test_series_mask():
    assert recording.series_mask(3, 1) == [False, True, False]
    assert recording.series_mask(9, 2, 3) == [False] * 6 + [True] * 3
    assert recording.series_mask(9, 0, 3) == [True] * 3 + [False] * 6


def test_decimated_log_gives_the_same_series(scenario, tmp_path):
    """replay hands the recording decimate_log(log): truth strided for display, no IMU or
    magnetometer samples. Every plotted series is the same as with the full log."""
    log, results, errors = scenario
    small = recording.decimate_log(log, 30.0)
    assert small.imu is None and small.mag is None and len(small.truth.t) == len(range(0, 6000, 4))
    assert recording.decimate_log(log, None).truth is log.truth
    out = []
    for k, lg in enumerate((log, small)):
        p = tmp_path / f"l{k}.rrd"
        recording.write_recording(p, lg, results, errors=errors, max_rate_hz=30.0, recording_id="same")
        out.append(recording.read_scalar_series(p))
    assert out[0].keys() == out[1].keys()
    for k in out[0]:
        np.testing.assert_array_equal(out[0][k][0], out[1][k][0], err_msg=k)
        np.testing.assert_array_equal(out[0][k][1], out[1][k][1], err_msg=k)


def _cut(obj, a, b, n):
    """A copy of a Result / error series with every per-epoch array cut to rows [a, b) (the NEES series
    to the fixes stamped in those epochs), for feeding a RecordingWriter in chunks."""
    import dataclasses

    kw = {k: (v[a:b] if isinstance(v, np.ndarray) and v.ndim >= 1 and len(v) == n else v)
          for k, v in (vars(obj).items() if not dataclasses.is_dataclass(obj)
                       else ((f.name, getattr(obj, f.name)) for f in dataclasses.fields(obj)))}
    if getattr(obj, "nees_t", None) is not None:
        t = obj.t
        lo = t[a]
        hi = t[b] if b < n else np.inf
        m = (obj.nees_t >= lo) & (obj.nees_t < hi)
        kw["nees_t"], kw["nees"] = obj.nees_t[m], obj.nees[m]
    if dataclasses.is_dataclass(obj):
        if "innovations" in kw:
            kw["innovations"] = None           # given at the end (finish_estimator)
        return dataclasses.replace(obj, **kw)
    return SimpleNamespace(**kw)


def test_written_chunk_by_chunk_is_written_whole(scenario, tmp_path):
    """RecordingWriter fed the series in chunks (a boundary every 333 samples, the truth's parts
    overlapping by a sample at each end as chunks.iter_chunks cuts them, the second estimator and
    its errors a chunk late as the observer's are): every scalar series, times and values, equals
    that of write_recording over the whole series (shared entities, display strides counted across
    chunks, the yaw unwrapping carried across a crossing of ±180 deg, NEES at its own stride)."""
    from insgps_cli.local_frame import display_origin

    import dataclasses

    log, results, errors = scenario
    # every attitude turned about the down axis by 140 + t deg: the heading crosses ±180 at 10 s
    tq = log.truth.t
    turn = rotation.euler_to_quat(np.zeros(len(tq)), np.zeros(len(tq)), np.radians(140.0 + tq))
    log = log.with_(truth=dataclasses.replace(log.truth, quat=rotation.quat_multiply(turn, log.truth.quat)))
    results = [dataclasses.replace(r, quat=rotation.quat_multiply(turn, r.quat)) for r in results]
    whole = tmp_path / "whole.rrd"
    recording.write_recording(whole, log, results, errors=errors, max_rate_hz=30.0)
    tr, n, rows = log.truth, len(log.truth.t), 333
    names = [r.name for r in results]
    w = recording.RecordingWriter(tmp_path / "chunks.rrd", names, ref=display_origin(log, results),
                                  sources={"truth": {"clock": "c", "biases": True}}, max_rate_hz=30.0,
                                  source=log.meta["source"], time_base=log.time_base, t0_ns=log.t0_ns,
                                  span=(float(tr.t[0]), float(tr.t[-1])), error_names=names)
    for nm in names:
        w.declare(nm, "c", True)
    s = recording._stride(tr.t, 30.0)
    late = []
    for a in range(0, n, rows):
        b = min(n, a + rows)
        w.truth(_cut(tr, max(a - 1, 0), min(b + 1, n), n), stride=s)
        w.estimate(_cut(results[0], a, b, n), stride=s)
        w.errors(names[0], _cut(errors[names[0]], a, b, n), stride=s)
        late.append((_cut(results[1], a, b, n), _cut(errors[names[1]], a, b, n)))
        if len(late) > 1:
            r1, e1 = late.pop(0)
            w.estimate(r1, stride=s)
            w.errors(names[1], e1, stride=s)
    for r1, e1 in late:
        w.estimate(r1, stride=s)
        w.errors(names[1], e1, stride=s)
    for r in results:
        w.finish_estimator(r.name, r.innovations, r.meta)
    w.close(log.gps)
    a_, b_ = recording.read_scalar_series(whole), recording.read_scalar_series(tmp_path / "chunks.rrd")
    assert a_.keys() == b_.keys() and len(a_) > 40
    for k in a_:
        np.testing.assert_array_equal(a_[k][0], b_[k][0], err_msg=k)
        np.testing.assert_array_equal(a_[k][1], b_[k][1], err_msg=k)
