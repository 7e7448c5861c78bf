"""MCAP files written by other people's tools: ROS 2 (mcap_ros2's CDR encoder and Writer),
Foxglove JSON, every mcap Writer layout (chunked or not, lz4/zstd/none, with or without summary,
indexes, statistics, schema/channel records in the summary), frames and units, time stamps,
duplicates, topic selection, damaged and truncated files, the numpy CDR fast path against
mcap_ros2, and a foreign-style file replayed end to end."""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as McapWriter
from mcap_ros2._dynamic import serialize_dynamic
from mcap_ros2.decoder import DecoderFactory
from scipy.spatial.transform import Rotation

from insgps_cli.earth import dcm_ned_to_ecef, geodetic_to_ecef, local_ned_to_geodetic
from insgps_cli.errors import LogError, UsageError
from insgps_cli.io import read_log
from insgps_cli.io import mcap as R
from insgps_cli.io.mcap import cdr, channels, decoder, foxglove, inflate
from insgps_cli.io.formats import formats_dir
from insgps_cli.rotation import quat_to_euler, quat_to_xyzw

T0 = 1_700_000_000_000_000_000
IMU, FIX, TWC, TW, MAG, ODOM = R.S_IMU, R.S_FIX, R.S_TWC, R.S_TW, R.S_MAG, R.S_ODOM
T_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
F_FLU = np.diag([1.0, -1.0, -1.0])


# ------------------------------------------------------------------------------------------------
# writing foreign-style files
def msgdef(name: str) -> str:
    return (formats_dir() / "ros2" / f"{name}.msg").read_text()


NO_SUMMARY = dict(index_types=IndexType.NONE, use_statistics=False, use_summary_offsets=False,
                  repeat_channels=False, repeat_schemas=False)


class Foreign:
    """ROS 2 messages encoded by mcap_ros2's CDR encoder (what its Writer uses), written by mcap's
    Writer with any of its options (the layouts of the C++/Go/rosbag2 writers)."""

    def __init__(self, f, profile="ros2", **opts):
        self.w = McapWriter(f, **opts)
        self.w.start(profile=profile, library="foreign-test")
        self.sids, self.cids, self.enc = {}, {}, {}

    def channel(self, topic, name, metadata=None, encoding="cdr", schema_encoding="ros2msg", schema_data=None):
        if name not in self.sids:
            data = schema_data if schema_data is not None else msgdef(name).encode()
            self.sids[name] = self.w.register_schema(name, schema_encoding, data)
            if schema_encoding == "ros2msg":
                self.enc[name] = serialize_dynamic(name, data.decode())[name]
        key = (topic, name)
        if key not in self.cids:
            self.cids[key] = self.w.register_channel(topic, encoding, self.sids[name], metadata or {})
        return self.cids[key]

    def write(self, topic, name, msg, log_time, publish_time=None):
        cid = self.channel(topic, name)
        data = self.enc[name](msg) if not isinstance(msg, bytes) else msg
        self.w.add_message(cid, log_time=int(log_time),
                           publish_time=int(publish_time if publish_time is not None else log_time), data=data)

    def finish(self):
        self.w.finish()


def stamp(ns):
    ns = int(ns)
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def v3(v):
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def imu_msg(ns, gyro, accel, frame="imu_link"):
    return {"header": {"stamp": stamp(ns), "frame_id": frame}, "orientation": {"w": 1.0},
            "orientation_covariance": [-1.0] + [0.0] * 8, "angular_velocity": v3(gyro),
            "angular_velocity_covariance": [0.0] * 9, "linear_acceleration": v3(accel),
            "linear_acceleration_covariance": [0.0] * 9}


def fix_msg(ns, lat, lon, alt, cov=None, ctype=0, status=0, frame="gps"):
    return {"header": {"stamp": stamp(ns), "frame_id": frame}, "status": {"status": status, "service": 1},
            "latitude": float(lat), "longitude": float(lon), "altitude": float(alt),
            "position_covariance": [float(x) for x in (np.zeros(9) if cov is None else np.ravel(cov))],
            "position_covariance_type": ctype}


def twc_msg(ns, v, cov3=None, frame="gps"):
    cov = np.zeros((6, 6))
    if cov3 is not None:
        cov[:3, :3] = cov3
    return {"header": {"stamp": stamp(ns), "frame_id": frame},
            "twist": {"twist": {"linear": v3(v), "angular": v3([0, 0, 0])}, "covariance": cov.ravel().tolist()}}


def tw_msg(ns, v, frame="gps"):
    return {"header": {"stamp": stamp(ns), "frame_id": frame}, "twist": {"linear": v3(v), "angular": v3([0, 0, 0])}}


def mag_msg(ns, b, frame="imu_link"):
    return {"header": {"stamp": stamp(ns), "frame_id": frame}, "magnetic_field": v3(b),
            "magnetic_field_covariance": [0.0] * 9}


def odom_msg(ns, pos, q_xyzw, lin, ang=(0, 0, 0), frame="odom", child="base_link"):
    q = [float(x) for x in q_xyzw]
    return {"header": {"stamp": stamp(ns), "frame_id": frame}, "child_frame_id": child,
            "pose": {"pose": {"position": v3(pos), "orientation": dict(zip("xyzw", q))}, "covariance": [0.0] * 36},
            "twist": {"twist": {"linear": v3(lin), "angular": v3(ang)}, "covariance": [0.0] * 36}}


def small_log_messages(n_imu=400, seed=0):
    """(topic, schema, message dict, log_time) of a 2 s drive: 200 Hz IMU, 5 Hz fix + velocity,
    50 Hz magnetometer; plus the values written (ROS frames)."""
    rng = np.random.default_rng(seed)
    t = T0 + np.arange(n_imu) * 5_000_000
    gyro = rng.normal(0, 0.1, (n_imu, 3))
    accel = rng.normal([0, 0, 9.8], 0.2, (n_imu, 3))
    out = [("/sensors/imu", IMU, imu_msg(t[k], gyro[k], accel[k]), t[k] + 1_000_000) for k in range(n_imu)]
    tg = t[::40]
    m = len(tg)
    lat = 47.0 + rng.normal(0, 1e-5, m)
    lon = 8.0 + rng.normal(0, 1e-5, m)
    alt = 400 + rng.normal(0, 1, m)
    a = rng.normal(size=(m, 3, 3))
    cov = a @ a.transpose(0, 2, 1) + np.eye(3)
    venu = rng.normal(0, 3, (m, 3))
    out += [("/gnss/fix", FIX, fix_msg(tg[k], lat[k], lon[k], alt[k], cov[k], 3), tg[k] + 60_000_000) for k in range(m)]
    out += [("/gnss/vel", TWC, twc_msg(tg[k], venu[k], cov[k] * 0.01), tg[k] + 60_000_000) for k in range(m)]
    tm = t[::4]
    b = rng.normal(0, 3e-5, (len(tm), 3))
    out += [("/sensors/mag", MAG, mag_msg(tm[k], b[k]), tm[k] + 2_000_000) for k in range(len(tm))]
    out.sort(key=lambda x: x[3])
    vals = dict(t=t, gyro=gyro, accel=accel, tg=tg, lat=lat, lon=lon, alt=alt, cov=cov, venu=venu, tm=tm, b=b)
    return out, vals


def write(path, messages, **opts) -> None:
    with open(path, "wb") as f:
        w = Foreign(f, **opts)
        for topic, name, msg, lt in messages:
            w.write(topic, name, msg, lt)
        w.finish()


@pytest.fixture(scope="module")
def drive():
    return small_log_messages()


@pytest.fixture(scope="module")
def ref_path(tmp_path_factory, drive):
    p = tmp_path_factory.mktemp("foreign") / "ref.mcap"
    write(p, drive[0], chunk_size=8192)
    return p


# ------------------------------------------------------------------------------------------------
# frames and units
def test_frames_and_units(ref_path, drive):
    _msgs, v = drive
    log = read_log(ref_path)
    flip = np.array([1.0, -1.0, -1.0])
    np.testing.assert_array_equal(log.imu.gyro, v["gyro"] * flip)          # FLU -> FRD, exact
    np.testing.assert_array_equal(log.imu.accel, v["accel"] * flip)
    np.testing.assert_array_equal(log.imu.t, (v["t"] - T0) / 1e9)          # header stamps, not log times
    assert log.t0_ns == T0 and log.time_base == "unix" and log.imu.sampling == "instantaneous"
    np.testing.assert_allclose(np.degrees(log.gps.lat), v["lat"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.degrees(log.gps.lon), v["lon"], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(log.gps.h, v["alt"])
    # ENU -> NED: P_ned = T P_enu T^T, v_ned = (v_n, v_e, -v_u)
    np.testing.assert_allclose(log.gps.pos_cov, T_ENU_NED @ v["cov"] @ T_ENU_NED.T, rtol=0, atol=1e-15)
    assert log.gps.pos_cov[0, 0, 0] == v["cov"][0, 1, 1] and log.gps.pos_cov[0, 0, 2] == -v["cov"][0, 1, 2]
    np.testing.assert_array_equal(log.gps.vel, np.column_stack([v["venu"][:, 1], v["venu"][:, 0], -v["venu"][:, 2]]))
    np.testing.assert_allclose(log.gps.vel_cov, T_ENU_NED @ (v["cov"] * 0.01) @ T_ENU_NED.T, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(log.mag.field, v["b"] * flip)
    conv = " | ".join(log.meta["conversions"])
    assert "FLU -> FRD" in conv and "ENU -> NED" in conv
    assert log.meta["format"] == "mcap" and "warnings" not in log.meta
    roles = {s["source"]: (s["role"], s["count"], s["schema"]) for s in log.meta["streams"]}
    assert roles == {"/sensors/imu": ("imu", 400, IMU), "/gnss/fix": ("gps", 10, FIX), "/gnss/vel": ("vel", 10, TWC),
                     "/sensors/mag": ("mag", 100, MAG)}
    s = next(s for s in log.meta["streams"] if s["role"] == "imu")
    assert s["t_first"] == 0.0 and abs(s["t_last"] - 1.995) < 1e-12 and "FLU -> FRD" in s["frame"]


def test_imu_frame_frd_means_no_flip(ref_path, drive):
    _msgs, v = drive
    log = read_log(ref_path, imu_frame="frd")
    np.testing.assert_array_equal(log.imu.gyro, v["gyro"])
    np.testing.assert_array_equal(log.mag.field, v["b"])
    assert any("--imu-frame frd" in c for c in log.meta["conversions"])
    with pytest.raises(UsageError, match="imu-frame"):
        read_log(ref_path, imu_frame="nwu")


def test_navsatfix_status_and_covariance_types(tmp_path):
    """status < 0 dropped and counted; type 0 -> unknown (NaN); type 2 keeps only the diagonal;
    a 'known' covariance that is zero or NaN is treated as unknown with a warning."""
    t = T0 + np.arange(200) * 5_000_000
    msgs = [("/imu", IMU, imu_msg(t[k], [0, 0, 0], [0, 0, 9.8]), t[k]) for k in range(200)]
    full = np.array([[4.0, 0.5, 0.1], [0.5, 1.0, 0.2], [0.1, 0.2, 9.0]])        # ENU
    rows = [(0, full, 3), (-1, full, 3), (0, full, 2), (0, full, 0), (0, full, 1), (0, np.zeros((3, 3)), 2),
            (0, np.full((3, 3), np.nan), 3), (-2, full, 3), (0, full, 3)]
    for k, (status, cov, ctype) in enumerate(rows):
        msgs.append(("/fix", FIX, fix_msg(t[20 * k], 47.0, 8.0, 400.0, cov, ctype, status), t[20 * k]))
    msgs.sort(key=lambda x: x[3])
    p = tmp_path / "fix.mcap"
    write(p, msgs)
    log = read_log(p)
    assert len(log.gps.t) == 7 and log.meta["gps_dropped_no_fix"] == 2
    assert any("2 NavSatFix messages" in w and "no fix" in w for w in log.meta["warnings"])
    ned = T_ENU_NED @ full @ T_ENU_NED.T
    pc = log.gps.pos_cov
    np.testing.assert_array_equal(pc[0], ned)
    np.testing.assert_array_equal(pc[1], np.diag(np.diag(ned)))                # diagonal known
    assert np.isnan(pc[2]).all()                                              # unknown
    np.testing.assert_array_equal(pc[3], ned)                                 # approximated: used
    assert np.isnan(pc[4]).all() and np.isnan(pc[5]).all()                    # zero / NaN "known" ones
    assert any("2 fixes with a covariance type but no usable covariance" in w for w in log.meta["warnings"])
    assert log.gps.vel is None


def test_all_unknown_covariance_gives_none(tmp_path):
    t = T0 + np.arange(40) * 5_000_000
    msgs = [("/imu", IMU, imu_msg(x, [0, 0, 0], [0, 0, 9.8]), x) for x in t]
    msgs += [("/fix", FIX, fix_msg(x, 47.0, 8.0, 400.0), x) for x in t[::10]]
    p = tmp_path / "nocov.mcap"
    write(p, sorted(msgs, key=lambda m: m[3]))
    assert read_log(p).gps.pos_cov is None


@pytest.mark.parametrize("schema", [TWC, TW])
def test_velocity_attached_to_nearest_fix(tmp_path, schema):
    """5 Hz fixes; velocity stamps 30 ms early / 40 ms late (within half the 200 ms period) are
    attached; one 150 ms away is not, and counted."""
    t = T0 + np.arange(400) * 5_000_000
    msgs = [("/imu", IMU, imu_msg(x, [0, 0, 0], [0, 0, 9.8]), x) for x in t]
    tg = t[::40]
    msgs += [("/fix", FIX, fix_msg(x, 47.0, 8.0, 400.0), x) for x in tg]
    offs = [-30, 40, 0, 0, 150, 0, 0, -99, 0, 0]
    vels = []
    for k, x in enumerate(tg):
        v = [k + 1.0, 10.0 * (k + 1), -0.5]
        vels.append(v)
        ns = x + offs[k] * 1_000_000
        m = twc_msg(ns, v, np.eye(3) * 0.04) if schema == TWC else tw_msg(ns, v)
        msgs.append(("/gps/vel", schema, m, ns))
    p = tmp_path / "vel.mcap"
    write(p, sorted(msgs, key=lambda m: m[3]))
    log = read_log(p)
    vel = log.gps.vel
    for k, v in enumerate(vels):
        if k == 4:
            assert np.isnan(vel[k]).all()
        else:
            np.testing.assert_array_equal(vel[k], [v[1], v[0], -v[2]])
    assert any("1 GPS velocity messages" in w and "not used" in w for w in log.meta["warnings"])
    if schema == TWC:
        np.testing.assert_array_equal(log.gps.vel_cov[0], np.eye(3) * 0.04)
    else:
        assert np.isnan(log.gps.vel_cov).all()
    assert any("largest offset 99.0 ms" in c for c in log.meta["conversions"])


def test_command_velocity_topic_is_not_used_automatically(tmp_path):
    t = T0 + np.arange(100) * 10_000_000
    msgs = [("/imu", IMU, imu_msg(x, [0, 0, 0], [0, 0, 9.8]), x) for x in t]
    msgs += [("/fix", FIX, fix_msg(x, 47.0, 8.0, 400.0), x) for x in t[::10]]
    msgs += [("/cmd_vel", TW, tw_msg(x, [1, 0, 0], "base_link"), x) for x in t[::10]]
    p = tmp_path / "cmd.mcap"
    write(p, sorted(msgs, key=lambda m: m[3]))
    log = read_log(p)
    assert log.gps.vel is None
    s = next(s for s in log.meta["streams"] if s["source"] == "/cmd_vel")
    assert s["role"] is None and "command topic" in s["note"] and "--vel-topic" in s["note"]
    assert np.isfinite(read_log(p, topics={"vel": "/cmd_vel"}).gps.vel).all()


# ------------------------------------------------------------------------------------------------
# Odometry as truth
def _trajectory(n=101, dt_ns=100_000_000, seed=3):
    rng = np.random.default_rng(seed)
    t = T0 + np.arange(n) * dt_ns
    s = (t - T0) / 1e9
    p_enu = np.column_stack([40 * np.cos(0.1 * s) - 40, 25 * np.sin(0.1 * s), 0.5 * s])
    rot = Rotation.random(n, random_state=seed)                 # base_link (FLU) -> parent (ENU)
    v_flu = rng.normal(0, 5, (n, 3))
    return t, p_enu, rot, v_flu


def test_odometry_local_enu_truth(tmp_path):
    lat0, lon0, h0 = np.radians(47.3), np.radians(8.5), 500.0
    t, p_enu, rot, v_flu = _trajectory()
    ned = p_enu @ T_ENU_NED.T
    glat, glon, gh = local_ned_to_geodetic(ned, lat0, lon0, h0)
    msgs = [("/imu", IMU, imu_msg(x, [0, 0, 0], [0, 0, 9.8]), x) for x in t]
    msgs += [("/fix", FIX, fix_msg(t[k], np.degrees(glat[k]), np.degrees(glon[k]), gh[k]), t[k])
             for k in range(5, len(t), 10)]
    q = rot.as_quat()
    msgs += [("/odom", ODOM, odom_msg(t[k], p_enu[k], q[k], v_flu[k], frame="map"), t[k]) for k in range(len(t))]
    p = tmp_path / "odom.mcap"
    write(p, sorted(msgs, key=lambda m: m[3]))
    log = read_log(p)
    tr = log.truth
    assert len(tr.t) == len(t)
    # origin recovered from the GPS fix: positions match the geodetic truth to well below a mm
    np.testing.assert_allclose(tr.lat, glat, rtol=0, atol=1e-11)
    np.testing.assert_allclose(tr.lon, glon, rtol=0, atol=1e-11)
    np.testing.assert_allclose(tr.h, gh, rtol=0, atol=1e-5)
    # q_b^n: body FRD -> NED = T_enu->ned * R(base_link FLU -> ENU) * F_frd->flu, against scipy
    expect = Rotation.from_matrix(T_ENU_NED @ rot.as_matrix() @ F_FLU)
    got = Rotation.from_quat(quat_to_xyzw(tr.quat))
    assert (expect.inv() * got).magnitude().max() < 1e-9
    # twist in the child frame -> NED
    np.testing.assert_allclose(tr.vel, np.einsum("ij,njk,nk->ni", T_ENU_NED, rot.as_matrix(), v_flu), atol=1e-12)
    assert any("local frame 'map'" in w and "GPS fix" in w for w in log.meta["warnings"])
    s = next(s for s in log.meta["streams"] if s["source"] == "/odom")
    assert s["role"] == "truth" and s["count"] == len(t)


def test_odometry_identity_faces_east():
    """base_link aligned with ENU (x forward = east, z up): yaw +90 deg, level."""
    cbn = T_ENU_NED @ np.eye(3) @ F_FLU
    from insgps_cli.rotation import dcm_to_quat
    roll, pitch, yaw = quat_to_euler(dcm_to_quat(cbn))
    assert abs(roll) < 1e-12 and abs(pitch) < 1e-12 and abs(np.degrees(yaw) - 90) < 1e-9


def test_odometry_ecef_truth(tmp_path):
    rng = np.random.default_rng(5)
    n = 50
    t = T0 + np.arange(n) * 100_000_000
    lat = np.radians(-33.9 + rng.normal(0, 1e-3, n))
    lon = np.radians(151.2 + rng.normal(0, 1e-3, n))
    h = 50 + rng.normal(0, 5, n)
    xyz = geodetic_to_ecef(lat, lon, h)
    cbn = Rotation.random(n, random_state=7).as_matrix()          # body FRD -> NED
    cne = dcm_ned_to_ecef(lat, lon)
    r_flu_ecef = cne @ cbn @ F_FLU                                 # base_link FLU -> ECEF
    v_ned = rng.normal(0, 10, (n, 3))
    v_flu = np.einsum("ij,nkj,nk->ni", F_FLU, cbn, v_ned)          # child frame velocity
    q = Rotation.from_matrix(r_flu_ecef).as_quat()
    msgs = [("/imu", IMU, imu_msg(x, [0, 0, 0], [0, 0, 9.8]), x) for x in t]
    msgs += [("/truth/odom", ODOM, odom_msg(t[k], xyz[k], q[k], v_flu[k], frame="earth"), t[k]) for k in range(n)]
    p = tmp_path / "ecef.mcap"
    write(p, sorted(msgs, key=lambda m: m[3]))
    log = read_log(p)
    tr = log.truth
    np.testing.assert_allclose(tr.lat, lat, rtol=0, atol=1e-12)
    np.testing.assert_allclose(tr.lon, lon, rtol=0, atol=1e-12)
    np.testing.assert_allclose(tr.h, h, rtol=0, atol=1e-6)
    got = Rotation.from_quat(quat_to_xyzw(tr.quat))
    assert (Rotation.from_matrix(cbn).inv() * got).magnitude().max() < 1e-9
    np.testing.assert_allclose(tr.vel, v_ned, atol=1e-9)
    assert any("ECEF" in c for c in log.meta["conversions"])
    assert "warnings" not in log.meta


def test_odometry_local_frame_without_gps_is_not_used(tmp_path):
    t, p_enu, rot, v_flu = _trajectory(n=20)
    msgs = [("/imu", IMU, imu_msg(x, [0, 0, 0], [0, 0, 9.8]), x) for x in t]
    msgs += [("/odom", ODOM, odom_msg(t[k], p_enu[k], rot.as_quat()[k], v_flu[k]), t[k]) for k in range(len(t))]
    p = tmp_path / "odom_nogps.mcap"
    write(p, sorted(msgs, key=lambda m: m[3]))
    log = read_log(p)
    assert log.truth is None
    assert any("not used" in w and "origin" in w for w in log.meta["warnings"])


# ------------------------------------------------------------------------------------------------
# time, order, duplicates
def test_time_header_vs_log(tmp_path):
    rng = np.random.default_rng(1)
    t = T0 + np.arange(300) * 10_000_000
    lt_imu = t + rng.integers(1_000_000, 20_000_000, len(t))
    msgs = [("/imu", IMU, imu_msg(t[k], [k, 0, 0], [0, 0, 9.8]), lt_imu[k]) for k in range(len(t))]
    tg = t[::50]
    msgs += [("/fix", FIX, fix_msg(x, 47.0, 8.0, 400.0), x + 80_000_000) for x in tg]
    p = tmp_path / "time.mcap"
    write(p, sorted(msgs, key=lambda m: m[3]))          # recorder order: log time
    hdr = read_log(p)
    np.testing.assert_array_equal(hdr.imu.t, (t - T0) / 1e9)
    np.testing.assert_array_equal(hdr.gps.t, (tg - T0) / 1e9)
    lg = read_log(p, time="log")
    order = np.argsort(lt_imu, kind="stable")
    t0 = int(lt_imu.min())
    assert lg.t0_ns == t0
    np.testing.assert_array_equal(lg.imu.t, (np.sort(lt_imu) - t0) / 1e9)
    np.testing.assert_array_equal(lg.imu.gyro[:, 0], order.astype(float))   # sorted by log time
    np.testing.assert_array_equal(lg.gps.t, (tg + 80_000_000 - t0) / 1e9)
    assert any("--time log" in c for c in lg.meta["conversions"])
    with pytest.raises(UsageError, match="--time"):
        read_log(p, time="publish")


def test_sorting_duplicates_conflicts_and_zero_stamps(tmp_path):
    rng = np.random.default_rng(2)
    n = 500
    t = T0 + np.arange(n) * 10_000_000
    gyro = rng.normal(size=(n, 3))
    perm = rng.permutation(n)
    msgs = [("/imu", IMU, imu_msg(t[k], gyro[k], [0, 0, 9.8]), t[k] + 1000) for k in perm]
    msgs += [("/imu", IMU, imu_msg(t[k], gyro[k], [0, 0, 9.8]), t[k] + 2000) for k in (10, 20, 30)]  # exact
    msgs += [("/imu", IMU, imu_msg(t[k], gyro[k] + 1, [0, 0, 9.8]), t[k] + 3000) for k in (40, 50)]  # conflict
    zl = [t[100] + 5_000_000, t[200] + 5_000_000]
    msgs += [("/imu", IMU, imu_msg(0, [9, 9, 9], [0, 0, 9.8]), x) for x in zl]                   # unset stamps
    p = tmp_path / "dups.mcap"
    write(p, msgs)                                    # file order = this order (not sorted)
    log = read_log(p)
    assert len(log.imu.t) == n + 2 and (np.diff(log.imu.t) > 0).all()
    ns = np.sort(np.concatenate([t, zl]))
    np.testing.assert_array_equal(log.imu.t, (ns - T0) / 1e9)
    keep = np.searchsorted(ns, t)
    np.testing.assert_array_equal(log.imu.gyro[keep], gyro * [1, -1, -1])     # the first of each stamp
    np.testing.assert_array_equal(log.imu.gyro[np.searchsorted(ns, zl)], [[9, -9, -9]] * 2)
    w = " | ".join(log.meta["warnings"])
    assert "3 exact duplicate IMU messages on /imu dropped" in w
    assert "2 IMU messages on /imu repeat an earlier time stamp with different content" in w
    assert "2 IMU messages on /imu have header.stamp 0" in w


def test_relative_time_zero_stamp_is_not_unset(tmp_path):
    """Stamps starting at 0 (simulation / relative time, log time the same clock): no fallback."""
    t = np.arange(50) * 10_000_000
    msgs = [("/imu", IMU, imu_msg(x, [0, 0, 0], [0, 0, 9.8]), x) for x in t]
    p = tmp_path / "rel.mcap"
    write(p, msgs)
    log = read_log(p)
    assert log.time_base == "relative" and log.imu.t[0] == 0.0 and "warnings" not in log.meta


# ------------------------------------------------------------------------------------------------
# topic selection
def _two_imus(tmp_path, **opts):
    t = T0 + np.arange(100) * 10_000_000
    msgs = [("/imu/a", IMU, imu_msg(x, [1, 0, 0], [0, 0, 9.8]), x) for x in t]
    msgs += [("/imu/b", IMU, imu_msg(x, [2, 0, 0], [0, 0, 9.8]), x + 1) for x in t[::2]]
    msgs += [("/fix", FIX, fix_msg(x, 47.0, 8.0, 400.0), x) for x in t[::10]]
    msgs += [("/fix2", FIX, fix_msg(x, 47.0, 8.0, 400.0), x) for x in t[::20]]
    p = tmp_path / f"two{len(opts)}.mcap"
    write(p, sorted(msgs, key=lambda m: m[3]), **opts)
    return p


@pytest.mark.parametrize("opts", [{}, NO_SUMMARY], ids=["summary", "no-summary"])
def test_ambiguous_choice_lists_candidates(tmp_path, opts):
    p = _two_imus(tmp_path, **opts)
    with pytest.raises(UsageError) as e:
        read_log(p)
    msg = str(e.value)
    assert "2 IMU topics found" in msg and "--imu-topic" in msg and str(p) in msg
    assert "/imu/a (sensor_msgs/msg/Imu) 100 msgs" in msg and "/imu/b (sensor_msgs/msg/Imu) 50 msgs" in msg
    with pytest.raises(UsageError) as e:
        read_log(p, topics={"imu": "/imu/b"})
    msg = str(e.value)
    assert "2 GPS fix topics found" in msg and "--gps-topic" in msg
    assert "/fix2 (sensor_msgs/msg/NavSatFix) 5 msgs" in msg
    log = read_log(p, topics={"imu": "/imu/b", "gps": "/fix2"})
    assert len(log.imu.t) == 50 and (log.imu.gyro[:, 0] == 2).all() and len(log.gps.t) == 5
    st = {s["source"]: s for s in log.meta["streams"]}
    assert st["/imu/a"]["role"] is None and st["/imu/a"]["count"] == 100 and "another topic" in st["/imu/a"]["note"]
    assert st["/imu/b"]["role"] == "imu" and st["/fix"]["role"] is None
    assert read_log(p, topics={"imu": "/imu/a", "gps": "none"}).gps is None


def test_topic_override_errors(tmp_path):
    p = _two_imus(tmp_path)
    with pytest.raises(UsageError) as e:
        read_log(p, topics={"imu": "/nosuch"})
    msg = str(e.value)
    assert "--imu-topic /nosuch: no such topic" in msg and "/imu/a (sensor_msgs/msg/Imu) 100 msgs" in msg
    with pytest.raises(UsageError) as e:
        read_log(p, topics={"imu": "/fix"})
    assert "its schema is sensor_msgs/msg/NavSatFix" in str(e.value) and "/imu/b" in str(e.value)
    with pytest.raises(UsageError, match="IMU is required"):
        read_log(p, topics={"imu": "none"})
    with pytest.raises(UsageError, match="unknown topic role"):
        read_log(p, topics={"lidar": "/x"})


def test_no_imu_lists_channels(tmp_path):
    t = T0 + np.arange(10) * 10_000_000
    p = tmp_path / "noimu.mcap"
    write(p, [("/fix", FIX, fix_msg(x, 47.0, 8.0, 400.0), x) for x in t])
    with pytest.raises(LogError, match=r"no IMU channel .*/fix \(sensor_msgs/msg/NavSatFix\) 10 msgs"):
        read_log(p)


# ------------------------------------------------------------------------------------------------
# other writers' layouts
VARIANTS = {
    "unchunked": dict(use_chunking=False),
    "lz4": dict(compression=CompressionType.LZ4, chunk_size=4096),
    "uncompressed": dict(compression=CompressionType.NONE, chunk_size=4096),
    "no-summary": dict(NO_SUMMARY, chunk_size=4096),
    "no-summary-unchunked": dict(NO_SUMMARY, use_chunking=False),
    "summary-without-schemas": dict(repeat_schemas=False, chunk_size=4096),
    "summary-without-channels": dict(repeat_channels=False, chunk_size=4096),
    "no-message-index": dict(index_types=IndexType.CHUNK, chunk_size=4096),
    "no-chunk-index": dict(index_types=IndexType.MESSAGE, chunk_size=4096),
    "no-statistics": dict(use_statistics=False, use_summary_offsets=False),
    "no-crcs": dict(enable_crcs=False, chunk_size=4096),
    "data-crc": dict(enable_data_crcs=True, chunk_size=4096),
    "one-big-chunk": dict(chunk_size=1 << 26),
}


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_writer_variants_read_the_same(tmp_path, drive, ref_path, variant):
    p = tmp_path / f"{variant}.mcap"
    write(p, drive[0], **VARIANTS[variant])
    a, b = read_log(ref_path), read_log(p)
    for part in ("imu", "gps", "mag"):
        for k, v in vars(getattr(a, part)).items():
            if isinstance(v, np.ndarray):
                assert np.array_equal(v, getattr(getattr(b, part), k), equal_nan=True), (part, k)
    assert a.t0_ns == b.t0_ns and "warnings" not in b.meta
    assert [(s["source"], s["count"], s["role"]) for s in a.meta["streams"]] == \
        [(s["source"], s["count"], s["role"]) for s in b.meta["streams"]]


def test_summary_without_schemas_breaks_mcap_seeking_reader(tmp_path, drive):
    """The case the fallback exists for: mcap 1.6's seeking reader raises KeyError on it."""
    p = tmp_path / "noschemas.mcap"
    write(p, drive[0], repeat_schemas=False)
    with open(p, "rb") as f, pytest.raises(KeyError):
        list(make_reader(f).iter_messages())
    assert len(read_log(p).imu.t) == 400


def test_mcap_ros2_writer_file(tmp_path, drive):
    """A file written by mcap_ros2's own Writer (lz4, small chunks)."""
    from mcap_ros2.writer import Writer as Ros2Writer
    p = tmp_path / "ros2w.mcap"
    with open(p, "wb") as f:
        w = Ros2Writer(f, compression=CompressionType.LZ4, chunk_size=4096)
        sch = {n: w.register_msgdef(n, msgdef(n)) for n in (IMU, FIX, TWC, MAG)}
        for topic, name, msg, lt in drive[0]:
            w.write_message(topic, sch[name], msg, log_time=int(lt), publish_time=int(lt))
        w.finish()
    b = read_log(p)
    _m, v = drive
    np.testing.assert_array_equal(b.imu.gyro, v["gyro"] * [1, -1, -1])
    assert len(b.gps.t) == 10 and np.isfinite(b.gps.vel).all()


def test_big_endian_and_padded_payloads_decode(tmp_path):
    """Big-endian CDR (encapsulation 00 00) and payloads padded to 4 bytes (as Fast-DDS writes
    NavSatFix) go through the fast path; a payload with unexplained trailing bytes goes
    through mcap_ros2."""
    enc_fix = serialize_dynamic(FIX, msgdef(FIX))[FIX]
    enc_imu = serialize_dynamic(IMU, msgdef(IMU))[IMU]
    t = T0 + np.arange(60) * 10_000_000
    p = tmp_path / "odd.mcap"
    with open(p, "wb") as f:
        w = Foreign(f)
        for k, x in enumerate(t):
            le = enc_imu(imu_msg(x, [k, 1, 2], [0, 0, 9.8]))
            data = _to_big_endian(IMU, le) if k % 2 else le
            if k % 7 == 3:
                data = le + b"\x00" * 20                       # does not fit: mcap_ros2 decodes it
            w.write("/imu", IMU, data, x)
            if k % 10 == 0:
                d = enc_fix(fix_msg(x, 40.0 + 0.1 * k, 8.0, 400.0, np.eye(3), 2))
                pad = (-len(d)) % 4
                d = d[:3] + bytes([pad]) + d[4:] + b"\x00" * pad       # options field = padding count
                w.write("/fix", FIX, d, x)
        w.finish()
    log = read_log(p)
    np.testing.assert_array_equal(log.imu.gyro[:, 0], np.arange(60.0))
    np.testing.assert_array_equal(log.imu.gyro[:, 1], -np.ones(60))
    np.testing.assert_allclose(np.degrees(log.gps.lat), 40.0 + 0.1 * np.arange(0, 60, 10), rtol=0, atol=1e-12)
    assert "warnings" not in log.meta


def _to_big_endian(name, le: bytes) -> bytes:
    """The same message as big-endian CDR (field by field, through the layout)."""
    mat = np.frombuffer(le, np.uint8)[None]
    n1 = int(np.frombuffer(le[12:16], "<u4")[0])
    lens = (n1,)
    if cdr._n_strings(name) == 2:
        names, fmts, offs, _s, nxt = R.cdr_fields(name, lens)
        lens = (n1, int(np.frombuffer(le[nxt:nxt + 4], "<u4")[0]))
    out = []
    for big in (False, True):
        names, fmts, offs, size, _ = R.cdr_fields(name, lens, big)
        out.append(np.dtype({"names": names, "formats": fmts, "offsets": offs, "itemsize": size}))
    rec = mat.view(out[0])
    be = rec.astype(out[1]).view(np.uint8).copy()
    be[0, :4] = 0
    return be.tobytes()


def test_foxglove_location_fix_protobuf_as_the_foxglove_sdk_encodes_it(tmp_path):
    """foxglove.LocationFix in protobuf, the encoding the Foxglove SDK logs it in: messages and
    schema made by the SDK itself (the reference encoder), the IMU as ROS 2 CDR beside it. Fields
    left at their proto3 default (0, no covariance) are omitted on the wire and read as such;
    fields we do not use (heading, colour) are skipped; velocity (ENU) is found through the
    schema's descriptor."""
    fx = pytest.importorskip("foxglove.messages")
    sch = fx.LocationFix.get_schema()
    t = T0 + np.arange(100) * 10_000_000
    cov = np.array([4.0, 0.3, 0, 0.3, 1.0, 0, 0, 0, 9.0])
    p = tmp_path / "foxpb.mcap"
    with open(p, "wb") as f:
        w = Foreign(f, profile="")
        for x in t:
            w.write("/imu", IMU, imu_msg(x, [0, 0, 0], [0, 0, 9.8]), x)
        w.channel("/gnss", sch.name, encoding="protobuf", schema_encoding=sch.encoding, schema_data=bytes(sch.data))
        for k, x in enumerate(t[::10]):
            kw = dict(position_covariance=cov.tolist(),
                      position_covariance_type=fx.LocationFixPositionCovarianceType.Known) if k % 3 else {}
            if k % 2:
                kw["velocity"] = fx.Vector3(x=1.0, y=2.0, z=3.0)       # ENU
            m = fx.LocationFix(timestamp=fx.Timestamp(sec=int(x // 10 ** 9), nsec=int(x % 10 ** 9)), frame_id="gps",
                               latitude=47.0 + k * 1e-5, longitude=-8.0 if k != 4 else 0.0, altitude=400.0 + k,
                               heading=1.0, color=fx.Color(r=1.0, g=0.5, b=0.0, a=1.0), **kw)
            w.write("/gnss", sch.name, bytes(m.encode()), x + 50_000_000)
        w.finish()
    assert foxglove._pb_message_fields(sch.data, "foxglove.LocationFix") == {           # as google.protobuf reads it
        "timestamp": 6, "frame_id": 7, "latitude": 1, "longitude": 2, "altitude": 3, "position_covariance": 4,
        "position_covariance_type": 5, "heading": 10, "velocity": 11, "color": 8, "metadata": 9}
    log = read_log(p)
    assert "warnings" not in log.meta, log.meta.get("warnings")
    np.testing.assert_array_equal(log.gps.t, (t[::10] - T0) / 1e9)                   # header stamps
    np.testing.assert_allclose(np.degrees(log.gps.lat), 47.0 + np.arange(10) * 1e-5, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(np.degrees(log.gps.lon), [-8.0] * 4 + [0.0] + [-8.0] * 5)
    np.testing.assert_array_equal(log.gps.h, 400.0 + np.arange(10))
    np.testing.assert_array_equal(log.gps.pos_cov[1], T_ENU_NED @ cov.reshape(3, 3) @ T_ENU_NED.T)
    np.testing.assert_array_equal(log.gps.vel[1::2], np.tile([2.0, 1.0, -3.0], (5, 1)))     # ENU -> NED
    assert np.isnan(log.gps.vel[0::2]).all()
    streams = {s["source"]: s for s in log.meta["streams"]}
    assert streams["/gnss"]["role"] == "gps" and streams["/gnss"]["count"] == 10


def test_protobuf_garbage_and_unknown_schemas_are_reported_not_crashed(tmp_path):
    """A LocationFix payload that is not valid protobuf is dropped and counted; a protobuf channel
    of a schema we cannot decode is named with the reason; nothing raises but LogError."""
    t = T0 + np.arange(40) * 10_000_000
    p = tmp_path / "pb.mcap"
    good = b"\x09" + np.float64(47.0).tobytes() + b"\x11" + np.float64(8.0).tobytes()   # latitude, longitude
    bad = [b"\x09\x00", b"\xff" * 12, b"\x0a\x05ab", b"\x22\x10" + b"\x00" * 16, b"\x0b"]
    with open(p, "wb") as f:
        w = Foreign(f)
        for x in t:
            w.write("/imu", IMU, imu_msg(x, [0, 0, 0], [0, 0, 9.8]), x)
        w.channel("/gnss", "foxglove.LocationFix", encoding="protobuf", schema_encoding="protobuf",
                  schema_data=b"\x0a\x00")
        w.channel("/pbimu", IMU, encoding="protobuf", schema_encoding="protobuf", schema_data=b"\x0a\x00")
        for k, x in enumerate(t[::4]):
            w.write("/gnss", "foxglove.LocationFix", good if k % 2 else bad[k // 2 % len(bad)], x)
            w.write("/pbimu", IMU, b"\x09" + b"\x00" * 8, x)
        w.finish()
    log = read_log(p)
    np.testing.assert_array_equal(np.degrees(log.gps.lat), [47.0] * 5)
    ws = log.meta["warnings"]
    assert any("/gnss" in x and "5" in x and "protobuf" in x for x in ws), ws
    assert any("/pbimu" in x and "protobuf" in x for x in ws), ws
    with pytest.raises(LogError, match="/pbimu.*protobuf"):
        read_log(p, topics={"imu": "/pbimu"})


FOXFIX_OLD = """builtin_interfaces/Time timestamp
string frame_id
float64 latitude
float64 longitude
float64 altitude
float64[9] position_covariance
uint8 position_covariance_type
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""


@pytest.mark.parametrize("version", ["current", "first"])
def test_foxglove_msgs_location_fix_cdr(tmp_path, version):
    """foxglove_msgs/msg/LocationFix in ROS 2 (CDR, encoded by mcap_ros2): the fields we use are a
    prefix of the message, so the current definition (heading, speed, course, colour and a
    metadata sequence of varying length after them) and the first one (without) both read."""
    name = R.S_LOCFIX_ROS
    text = msgdef(name) if version == "current" else FOXFIX_OLD
    enc = serialize_dynamic(name, text)[name]
    t = T0 + np.arange(100) * 10_000_000
    cov = np.array([4.0, 0.3, 0, 0.3, 1.0, 0, 0, 0, 9.0])
    p = tmp_path / "foxros.mcap"
    with open(p, "wb") as f:
        w = Foreign(f)
        for x in t:
            w.write("/imu", IMU, imu_msg(x, [0, 0, 0], [0, 0, 9.8]), x)
        w.channel("/gnss", name, schema_data=text.encode())
        for k, x in enumerate(t[::10]):
            m = {"timestamp": stamp(x), "frame_id": "gps" * (1 + k % 3), "latitude": 47.0 + k * 1e-5,
                 "longitude": 8.0, "altitude": 400.0 + k, "position_covariance": cov.tolist(),
                 "position_covariance_type": 3}
            if version == "current":
                m.update(heading=1.0, heading_variance=0.1, speed=3.0, course=0.5,
                         color={"r": 1.0, "g": 0.0, "b": 0.0, "a": 1.0},
                         metadata=[{"key": f"k{j}", "value": "v" * j} for j in range(k % 4)])
            w.write("/gnss", name, enc(m), x + 50_000_000)
        w.finish()
    log = read_log(p)
    assert "warnings" not in log.meta, log.meta.get("warnings")
    np.testing.assert_array_equal(log.gps.t, (t[::10] - T0) / 1e9)                  # the timestamp field
    np.testing.assert_allclose(np.degrees(log.gps.lat), 47.0 + np.arange(10) * 1e-5, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(log.gps.h, 400.0 + np.arange(10))
    np.testing.assert_array_equal(log.gps.pos_cov[3], T_ENU_NED @ cov.reshape(3, 3) @ T_ENU_NED.T)
    streams = {s["source"]: s for s in log.meta["streams"]}
    assert streams["/gnss"]["role"] == "gps" and streams["/gnss"]["schema"] == name


def test_foxglove_location_fix_json(tmp_path):
    schema = (formats_dir() / "jsonschema" / "foxglove.LocationFix.json").read_bytes()
    assert json.loads(schema)["title"] == "foxglove.LocationFix"
    t = T0 + np.arange(100) * 10_000_000
    p = tmp_path / "fox.mcap"
    cov = np.array([4.0, 0.3, 0, 0.3, 1.0, 0, 0, 0, 9.0])
    with open(p, "wb") as f:
        w = Foreign(f, profile="")
        for x in t:
            w.write("/imu", IMU, imu_msg(x, [0, 0, 0], [0, 0, 9.8]), x)
        w.channel("/gnss", "foxglove.LocationFix", encoding="json", schema_encoding="jsonschema", schema_data=schema)
        for k, x in enumerate(t[::10]):
            fix = {"timestamp": {"sec": int(x // 10 ** 9), "nsec": int(x % 10 ** 9)}, "frame_id": "gps",
                   "latitude": 47.0 + k * 1e-5, "longitude": 8.0, "altitude": 400.0 + k,
                   "position_covariance": cov.tolist(), "position_covariance_type": 3}
            if k % 2:
                fix["velocity"] = {"x": 1.0, "y": 2.0, "z": 3.0}
            w.write("/gnss", "foxglove.LocationFix", json.dumps(fix).encode(), x + 50_000_000)
        w.finish()
    log = read_log(p)
    np.testing.assert_array_equal(log.gps.t, (t[::10] - T0) / 1e9)
    np.testing.assert_allclose(np.degrees(log.gps.lat), 47.0 + np.arange(10) * 1e-5, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(log.gps.h, 400.0 + np.arange(10))
    np.testing.assert_array_equal(log.gps.pos_cov[0], T_ENU_NED @ cov.reshape(3, 3) @ T_ENU_NED.T)
    np.testing.assert_array_equal(log.gps.vel[1], [2.0, 1.0, -3.0])
    assert np.isnan(log.gps.vel[0]).all()


# ------------------------------------------------------------------------------------------------
# damaged, truncated, not MCAP
@pytest.mark.parametrize("opts", [dict(chunk_size=2048), dict(use_chunking=False), dict(NO_SUMMARY, chunk_size=2048)],
                         ids=["chunked", "unchunked", "chunked-no-summary"])
def test_truncated_at_many_cut_points(tmp_path, drive, opts):
    """Every cut gives either a Log whose messages are a prefix of the original, with one warning
    line saying what was lost, or a LogError; nothing else."""
    full = tmp_path / "full.mcap"
    write(full, drive[0], **opts)
    data = full.read_bytes()
    ref = read_log(full)
    outcomes = set()
    cuts = sorted(set(np.linspace(0, len(data) - 1, 45).astype(int).tolist()) | {len(data) - 1, len(data) - 9})
    for cut in cuts:
        p = tmp_path / "cut.mcap"
        p.write_bytes(data[:cut])
        try:
            log = read_log(p)
        except LogError as e:
            assert "\n" not in str(e)
            outcomes.add("error")
            continue
        n = len(log.imu.t)
        assert 0 < n <= len(ref.imu.t)
        np.testing.assert_array_equal(log.imu.gyro, ref.imu.gyro[:n])
        ws = log.meta.get("warnings", [])
        lost = [w for w in ws if "truncated" in w]
        assert len(lost) == 1, (cut, ws)
        assert "messages" in lost[0]
        outcomes.add("partial" if n < len(ref.imu.t) else "complete")
    assert {"error", "partial"} <= outcomes


def test_truncated_warning_says_what_was_lost(tmp_path, drive):
    full = tmp_path / "full.mcap"
    write(full, drive[0], chunk_size=4096)
    data = full.read_bytes()
    with open(full, "rb") as f:
        cis = make_reader(f).get_summary().chunk_indexes
    ci = cis[len(cis) // 2]
    cut = ci.chunk_start_offset + ci.chunk_length // 2                  # inside a chunk
    p = tmp_path / "cut.mcap"
    p.write_bytes(data[:cut])
    log = read_log(p)
    (w,) = log.meta["warnings"]
    kept = sum(1 for m in drive[0] if m[3] <= cis[len(cis) // 2 - 1].message_end_time)
    assert w.startswith("MCAP file truncated (no summary or footer): ")
    assert f"kept {kept} messages from {len(cis) // 2} complete chunks" in w
    assert f"the last {cut - ci.chunk_start_offset} bytes (an incomplete chunk holding " in w
    span = (ci.message_end_time - ci.message_start_time) / 1e9
    assert f"{span:.3f} s of log time" in w


def test_corrupted_chunk_is_skipped_with_one_warning(tmp_path, drive):
    full = tmp_path / "full.mcap"
    write(full, drive[0], chunk_size=4096)
    with open(full, "rb") as f:
        cis = make_reader(f).get_summary().chunk_indexes
    data = bytearray(full.read_bytes())
    k = len(cis) // 2
    data[cis[k].chunk_start_offset + cis[k].chunk_length - 10] ^= 0x55
    p = tmp_path / "bad.mcap"
    p.write_bytes(bytes(data))
    log = read_log(p)
    (w,) = log.meta["warnings"]
    assert w.startswith("MCAP file damaged: 1 chunk skipped, ")
    assert f"chunk {k + 1} at byte {cis[k].chunk_start_offset} (" in w
    lost = int(w.split("/sensors/imu ")[1].split(",")[0].rstrip(")"))
    assert 0 < lost and len(log.imu.t) == 400 - lost            # only that chunk's messages are missing


def test_summary_damaged_data_complete(tmp_path, drive):
    full = tmp_path / "full.mcap"
    write(full, drive[0], chunk_size=4096)
    data = bytearray(full.read_bytes())
    data[-40] ^= 0xFF                                          # inside the summary section
    p = tmp_path / "badsummary.mcap"
    p.write_bytes(bytes(data))
    log = read_log(p)
    assert len(log.imu.t) == 400
    (w,) = log.meta["warnings"]
    assert "summary" in w and "read in full" in w


@pytest.mark.parametrize("content, needle", [(b"", "empty"), (b"PK\x03\x04 zip file" * 10, "not an MCAP"),
                                             (b"\x89MCAP0\r\n", "no records"),
                                             (b"\x89MCAP0\r\n" + b"\x01" * 64, "")])
def test_not_mcap_is_one_line_error(tmp_path, content, needle):
    p = tmp_path / "x.mcap"
    p.write_bytes(content)
    with pytest.raises(LogError) as e:
        read_log(p)
    assert "\n" not in str(e.value) and str(p) in str(e.value) and needle in str(e.value)


# ------------------------------------------------------------------------------------------------
# the numpy fast path, message for message against mcap_ros2
def _rand_float(rng, n):
    x = rng.standard_normal(n) * 10.0 ** rng.integers(-300, 300, n)
    special = rng.random(n)
    x[special < 0.05] = np.nan
    x[(special >= 0.05) & (special < 0.08)] = np.inf
    x[(special >= 0.08) & (special < 0.11)] = -np.inf
    x[(special >= 0.11) & (special < 0.14)] = -0.0
    x[(special >= 0.14) & (special < 0.16)] = 5e-324
    return x


def _rand_frame(rng):
    return "".join(rng.choice(list("abcdefgh_/0123"), int(rng.integers(0, 13))))


def _random_msg(name, rng, k):
    f = lambda n=1: _rand_float(rng, n).tolist()  # noqa: E731
    hdr = {"stamp": {"sec": int(rng.integers(-2 ** 31, 2 ** 31)), "nanosec": int(rng.integers(0, 10 ** 9))},
           "frame_id": _rand_frame(rng)}
    vec = lambda: dict(zip("xyz", f(3)))  # noqa: E731
    if name == IMU:
        return {"header": hdr, "orientation": dict(zip("xyzw", f(4))), "orientation_covariance": f(9),
                "angular_velocity": vec(), "angular_velocity_covariance": f(9), "linear_acceleration": vec(),
                "linear_acceleration_covariance": f(9)}
    if name == FIX:
        status = {"status": int(rng.integers(-128, 128)), "service": int(rng.integers(0, 65536))}
        return {"header": hdr, "status": status,
                "latitude": f()[0], "longitude": f()[0], "altitude": f()[0], "position_covariance": f(9),
                "position_covariance_type": int(rng.integers(0, 256))}
    if name == TWC:
        return {"header": hdr, "twist": {"twist": {"linear": vec(), "angular": vec()}, "covariance": f(36)}}
    if name == TW:
        return {"header": hdr, "twist": {"linear": vec(), "angular": vec()}}
    if name == MAG:
        return {"header": hdr, "magnetic_field": vec(), "magnetic_field_covariance": f(9)}
    return {"header": hdr, "child_frame_id": _rand_frame(rng),
            "pose": {"pose": {"position": vec(), "orientation": dict(zip("xyzw", f(4)))}, "covariance": f(36)},
            "twist": {"twist": {"linear": vec(), "angular": vec()}, "covariance": f(36)}}


def _same(a, b):
    a, b = np.asarray(a, float).ravel(), np.asarray(b, float).ravel()
    return a.shape == b.shape and np.array_equal(a.view(np.uint64), b.view(np.uint64))   # bit for bit


@pytest.mark.parametrize("name", [IMU, FIX, TWC, TW, MAG, ODOM])
def test_fast_path_equals_mcap_ros2_message_for_message(tmp_path, name):
    from mcap_ros2.writer import Writer as Ros2Writer
    rng = np.random.default_rng(abs(hash(name)) % 2 ** 32)
    p = tmp_path / "rand.mcap"
    with open(p, "wb") as f:
        w = Ros2Writer(f, chunk_size=4096)
        sch = w.register_msgdef(name, msgdef(name))
        for k in range(300):
            w.write_message("/x", sch, _random_msg(name, rng, k), log_time=k + 1, publish_time=k + 1)
        w.finish()
    with open(p, "rb") as f:
        items = [(m.data, d) for _s, _c, m, d in make_reader(f, decoder_factories=[DecoderFactory()])
                 .iter_decoded_messages()]
    lens = {len(d) for d, _ in items}
    assert len({len(m.header.frame_id) for _d, m in items}) > 8 and len(lens) > 1   # frame ids of many lengths
    get = cdr.ROS2_GET[name]
    for L in sorted(lens):
        group = [(d, m) for d, m in items if len(d) == L]
        mat = np.frombuffer(b"".join(d for d, _ in group), np.uint8).reshape(len(group), L)
        for big in (False, True):
            if big:
                be = b"".join(_to_big_endian(name, d) for d, _ in group)
                mat = np.frombuffer(be, np.uint8).reshape(len(group), L)
            ok, cols, strings = R.cdr_decode_rows(name, mat)
            assert ok.all(), (name, L, big)
            for i, (_d, m) in enumerate(group):
                ref = DecoderFactory().decoder_for("cdr", _schema(name))(mat[i].tobytes()) if big else m
                assert (cols["sec"][i], cols["nanosec"][i]) == (ref.header.stamp.sec, ref.header.stamp.nanosec)
                for (fname, _dt, _c), v in zip(R.CDR_OUT[name], get(ref)):
                    assert _same(cols[fname][i], v), (name, fname, i, big)
            for i, (_d, m) in enumerate(group):             # the strings, message by message
                _ok, _c, one = R.cdr_decode_rows(name, mat[i:i + 1])
                assert one["frame_id"] == {m.header.frame_id}
                if name == ODOM:
                    assert one["child_frame_id"] == {m.child_frame_id}
    # and through the reader (stamps sorted, FLU -> FRD): the numbers mcap_ros2 gives
    if name == IMU:
        log = read_log(p)
        st = np.array([m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec for _d, m in items])
        o = np.argsort(st, kind="stable")
        assert len(np.unique(st)) == len(st) == len(log.imu.t)
        np.testing.assert_array_equal(log.imu.t, (st[o] - log.t0_ns) / 1e9)
        gyro = np.array([[m.angular_velocity.x, -m.angular_velocity.y, -m.angular_velocity.z] for _d, m in items])
        assert np.array_equal(log.imu.gyro, gyro[o], equal_nan=True)


def _schema(name):
    from mcap.records import Schema
    return Schema(id=1, name=name, encoding="ros2msg", data=msgdef(name).encode())


def test_chunk_and_raw_decoding_agree(tmp_path, drive, monkeypatch):
    """Block-by-block decoding (bounded memory) equals decoding every channel at once."""
    p = tmp_path / "small.mcap"
    write(p, drive[0], chunk_size=1024, compression=CompressionType.NONE)
    a = read_log(p)

    def irregular(*_a, **_k):
        raise decoder._Irregular

    monkeypatch.setattr(channels._DecodedChannels, "add_block", irregular)
    b = read_log(p)
    for part in ("imu", "gps", "mag"):
        for k, v in vars(getattr(a, part)).items():
            if isinstance(v, np.ndarray):
                assert np.array_equal(v, getattr(getattr(b, part), k), equal_nan=True), (part, k)
    assert a.meta == b.meta


# ------------------------------------------------------------------------------------------------
# end to end: a foreign-style copy of a generated log replays to the same numbers
def _cli(*args, cwd):
    env = {k: v for k, v in os.environ.items() if k != "INSGPS_PROGRESS"}
    return subprocess.run([sys.executable, "-m", "insgps_cli.cli", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, timeout=300, env=env)


def test_replay_foreign_copy_gives_same_summary(tmp_path):
    """`insgps generate circle`, re-written as another recorder would (mcap_ros2 CDR, other topic
    names, lz4, no summary or indexes, log time 2-60 ms after the stamp, truth as nav_msgs/Odometry
    in ECEF): `insgps replay -e ekf-closed --init gps` prints the same error summary."""
    r = _cli("generate", "circle", "--duration", "120", "--imu-sampling", "instantaneous", "--lever-arm", "0,0,0",
             "-o", "c.mcap", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    src = tmp_path / "c.mcap"
    orig = read_log(src)
    topics = {"/imu/data": ("/sensors/imu/data_raw", 2), "/gps/fix": ("/ublox/fix", 60),
              "/gps/vel": ("/ublox/fix_velocity", 60), "/imu/mag": ("/sensors/imu/mag", 2)}
    p = tmp_path / "foreign.mcap"
    with open(src, "rb") as f, open(p, "wb") as g:
        w = Foreign(g, compression=CompressionType.LZ4, **NO_SUMMARY)
        for sc, ch, msg, dec in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                topics=list(topics)):
            topic, delay_ms = topics[ch.topic]
            w.channel(topic, sc.name)
            st = dec.header.stamp.sec * 10 ** 9 + dec.header.stamp.nanosec
            w.write(topic, sc.name, dec, st + delay_ms * 1_000_000)
        tr = orig.truth
        xyz = geodetic_to_ecef(tr.lat, tr.lon, tr.h)
        from insgps_cli.rotation import quat_to_dcm
        cbn = quat_to_dcm(tr.quat)
        r_ecef = dcm_ned_to_ecef(tr.lat, tr.lon) @ cbn @ F_FLU
        q = Rotation.from_matrix(r_ecef).as_quat()
        v_flu = np.einsum("ij,nkj,nk->ni", F_FLU, cbn, tr.vel)
        ts = orig.t0_ns + np.rint(tr.t * 1e9).astype(np.int64)
        for k in range(len(ts)):
            w.write("/ground_truth/odometry", ODOM, odom_msg(ts[k], xyz[k], q[k], v_flu[k], frame="earth"),
                    ts[k] + 3_000_000)
        w.finish()
    foreign = read_log(p)
    assert foreign.meta.get("warnings") is None
    np.testing.assert_array_equal(foreign.imu.gyro, orig.imu.gyro)
    np.testing.assert_allclose(foreign.truth.lat, orig.truth.lat, rtol=0, atol=1e-13)
    args = ("-e", "ekf-closed", "--init", "gps", "--no-recording", "--preset", "default")
    a = _cli("replay", "c.mcap", *args, cwd=tmp_path)
    b = _cli("replay", "foreign.mcap", *args, cwd=tmp_path)
    assert a.returncode == 0 and b.returncode == 0, (a.stderr, b.stderr)
    assert "Traceback" not in b.stderr and b.stderr.strip() == ""

    def numbers(out):
        lines = out.split("== ekf-closed")[1].splitlines()[1:]
        # the bias error and the 15-state NEES need the true biases, which Odometry does not carry
        return [ln for ln in lines if "bias" not in ln and "NEES" not in ln]
    assert numbers(a.stdout) == numbers(b.stdout)
    assert len(numbers(a.stdout)) >= 8


def test_ros2idl_schema_decodes_through_the_fast_path(tmp_path):
    """rosbag2 may store IDL schemas (ros2idl), which mcap_ros2 cannot parse; the fixed layout is
    known from the type name."""
    idl = b"module sensor_msgs { module msg { struct Imu { std_msgs::msg::Header header; }; }; };"
    t = T0 + np.arange(50) * 10_000_000
    p = tmp_path / "idl.mcap"
    with open(p, "wb") as f:
        w = Foreign(f)
        w.channel("/imu", IMU, schema_encoding="ros2idl", schema_data=idl)
        enc = serialize_dynamic(IMU, msgdef(IMU))[IMU]
        for k, x in enumerate(t):
            w.write("/imu", IMU, enc(imu_msg(x, [k, 0, 0], [0, 0, 9.8])), x)
        w.finish()
    log = read_log(p)
    np.testing.assert_array_equal(log.imu.gyro[:, 0], np.arange(50.0))
    assert "warnings" not in log.meta


def _top_level_ops(data: bytes) -> list[int]:
    pos, ops = 8, []
    while pos + 9 <= len(data):
        op, ln = struct.unpack_from("<BQ", data, pos)
        ops.append(op)
        pos += 9 + ln
    return ops


@pytest.mark.parametrize("opts, skipped", [({}, True), (NO_SUMMARY, False)], ids=["summary", "no-summary"])
def test_chunks_of_unwanted_channels_are_not_decompressed(tmp_path, monkeypatch, opts, skipped):
    """Camera images (20 kB each, a chunk of their own) are counted from the message indexes and
    not decompressed when the summary lists every channel; without a summary every chunk must be
    opened to find the channel records."""
    t = T0 + np.arange(400) * 5_000_000
    image = np.random.default_rng(0).integers(0, 255, 20000, dtype=np.uint8).tobytes()
    p = tmp_path / "cam.mcap"
    with open(p, "wb") as f:
        w = Foreign(f, chunk_size=4096, **opts)
        w.channel("/camera/image_raw", "sensor_msgs/msg/Image", schema_data=b"uint8[] data")
        for k, x in enumerate(t):
            w.write("/imu", IMU, imu_msg(x, [k, 0, 0], [0, 0, 9.8]), x)
            if k == 100:                                  # a burst: chunks with images only
                for j in range(20):
                    w.write("/camera/image_raw", "sensor_msgs/msg/Image", image, x + j)
        w.finish()
    n_chunks = _top_level_ops(p.read_bytes()).count(6)
    calls = []
    real = inflate._decompress
    monkeypatch.setattr(inflate, "_decompress", lambda *a: calls.append(1) or real(*a))
    log = read_log(p)
    np.testing.assert_array_equal(log.imu.gyro[:, 0], np.arange(400.0))
    st = {s["source"]: s for s in log.meta["streams"]}
    assert st["/camera/image_raw"]["count"] == 20 and st["/camera/image_raw"]["role"] is None
    if skipped:
        assert len(calls) <= n_chunks - 15, (len(calls), n_chunks)
    else:
        assert len(calls) == n_chunks
