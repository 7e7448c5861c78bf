"""MCAP writer/reader: round trip, determinism, ROS conventions, mcap/mcap_ros2 compatibility,
damaged files."""

from __future__ import annotations

import json

import re

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from insgps_cli.errors import LogError
from insgps_cli.io import read_log, write_log
from insgps_cli.io import mcap_log as M
from insgps_cli.io.mcap import channels, decoder
from insgps_cli.log import Gps, Imu, Log, Mag, Truth

T0 = 1_700_000_000_123_456_789


def make_log(dur=10.0, seed=0, static=False) -> Log:
    rng = np.random.default_rng(seed)
    t = np.arange(int(dur * 200)) / 200.0
    n = len(t)
    if static:
        gyro, accel = np.zeros((n, 3)), np.tile([0.0, 0.0, -9.8], (n, 1))
    else:
        gyro = rng.normal(0, 0.01, (n, 3))
        accel = np.array([0.0, 0.0, -9.8]) + rng.normal(0, 0.05, (n, 3))
    imu = Imu(t=t, gyro=gyro, accel=accel, sampling="average")
    tg = np.arange(int(dur)) * 1.0 + 0.0025
    m = len(tg)
    a = rng.normal(size=(m, 3, 3))
    cov = a @ a.transpose(0, 2, 1) + np.eye(3)
    vel = rng.normal(size=(m, 3))
    vel[min(3, m - 1)] = np.nan
    gps = Gps(t=tg, lat=np.radians(47.0) + rng.normal(0, 1e-6, m), lon=np.radians(8.0) + rng.normal(0, 1e-6, m),
              h=400 + rng.normal(size=m), pos_cov=cov, vel=vel, vel_cov=cov * 0.01)
    tm = np.arange(int(dur * 50)) / 50.0
    mag = Mag(t=tm, field=rng.normal(0, 5e-5, (len(tm), 3)))
    tt = np.arange(int(dur * 100)) / 100.0
    q = rng.normal(size=(len(tt), 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    truth = Truth(t=tt, lat=np.radians(47.0) + rng.normal(0, 1e-6, len(tt)),
                  lon=np.radians(8.0) + rng.normal(0, 1e-6, len(tt)), h=400 + rng.normal(size=len(tt)),
                  vel=rng.normal(size=(len(tt), 3)) * 10.0 ** rng.integers(-8, 3, (len(tt), 3)), quat=q,
                  bias_accel=rng.normal(0, 1e-3, (len(tt), 3)), bias_gyro=rng.normal(0, 1e-5, (len(tt), 3)))
    return Log(imu=imu, gps=gps, mag=mag, truth=truth, t0_ns=T0, time_base="unix",
               meta={"scenario": "static", "preset": "tactical", "seed": 42, "lever_arm": [0.1, -0.2, 0.3],
                     "notes": {"a": 1, "b": "x"}})


def _close(a, b, tol=1e-12):
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert a.shape == b.shape
    np.testing.assert_allclose(a, b, rtol=0, atol=tol)


def assert_logs_equal(a: Log, b: Log, vel_rows=None):
    assert a.t0_ns == b.t0_ns and a.time_base == b.time_base
    _close(a.imu.t, b.imu.t, 1e-9)          # stamps are integer ns
    _close(a.imu.gyro, b.imu.gyro)
    _close(a.imu.accel, b.imu.accel)
    assert a.imu.sampling == b.imu.sampling
    _close(a.gps.t, b.gps.t, 1e-9)
    for k in ("lat", "lon", "h", "pos_cov"):
        _close(getattr(a.gps, k), getattr(b.gps, k))
    ok = np.isfinite(a.gps.vel).all(axis=1)
    assert np.isnan(b.gps.vel[~ok]).all()
    _close(a.gps.vel[ok], b.gps.vel[ok])
    _close(a.gps.vel_cov[ok], b.gps.vel_cov[ok])
    _close(a.mag.t, b.mag.t, 1e-9)
    _close(a.mag.field, b.mag.field)
    _close(a.truth.t, b.truth.t, 1e-9)
    for k in ("lat", "lon", "h", "vel", "quat", "bias_accel", "bias_gyro"):
        _close(getattr(a.truth, k), getattr(b.truth, k))
    ma = {k: v for k, v in a.meta.items() if k not in ("conversions", "warnings", "streams", "format")}
    mb = {k: v for k, v in b.meta.items() if k not in ("conversions", "warnings", "streams", "format")}
    assert ma == mb


@pytest.fixture(scope="module")
def log():
    return make_log()


@pytest.fixture(scope="module")
def mcap_path(tmp_path_factory, log):
    p = tmp_path_factory.mktemp("mcap") / "log.mcap"
    write_log(log, p)
    return p


def test_round_trip(log, mcap_path):
    back = read_log(mcap_path)
    assert_logs_equal(log, back)
    # values are not merely close: they are bit-exact (CDR float64, lossless JSON numbers);
    # only lat/lon go through deg <-> rad
    assert np.array_equal(back.imu.gyro, log.imu.gyro)
    assert np.array_equal(back.truth.vel, log.truth.vel)
    assert np.array_equal(back.truth.quat, log.truth.quat)
    assert np.abs(back.truth.lat - log.truth.lat).max() < 1e-15
    assert "warnings" not in back.meta
    assert any("FLU -> FRD" in c for c in back.meta["conversions"])


def test_byte_identical(log, mcap_path, tmp_path):
    p2 = tmp_path / "again.mcap"
    M.write_mcap(make_log(), p2)
    assert p2.read_bytes() == mcap_path.read_bytes()
    assert b"insgps " in mcap_path.read_bytes()[:64]


def _all_messages(path):
    with open(path, "rb") as f:
        r = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        out = []
        for schema, channel, message in r.iter_messages():
            out.append((channel.topic, schema.name, message.log_time, message.publish_time, message.data))
        return r.get_header(), r.get_summary(), out


def test_opens_with_mcap_and_decodes_with_mcap_ros2(log, mcap_path):
    header, summary, msgs = _all_messages(mcap_path)
    assert header.profile == "ros2" and header.library.startswith("insgps ")
    counts = {ch.topic: summary.statistics.channel_message_counts[cid] for cid, ch in summary.channels.items()}
    nvel = int(np.isfinite(log.gps.vel).all(axis=1).sum())
    assert counts == {"/imu/data": len(log.imu.t), "/gps/fix": len(log.gps.t), "/gps/vel": nvel,
                      "/imu/mag": len(log.mag.t), "/insgps/truth": len(log.truth.t)}
    assert summary.statistics.message_count == len(msgs) and len(summary.chunk_indexes) >= 1
    logs = [m[2] for m in msgs]
    assert logs == sorted(logs)
    factory = DecoderFactory()
    with open(mcap_path, "rb") as f:
        r = make_reader(f, validate_crcs=True, decoder_factories=[factory])
        n = 0
        truth = []
        for schema, channel, message, dec in r.iter_decoded_messages(
                topics=["/imu/data", "/gps/fix", "/gps/vel", "/imu/mag", "/insgps/truth"]):
            st = dec.header.stamp.sec * 1_000_000_000 + dec.header.stamp.nanosec
            assert st == message.log_time == message.publish_time
            if channel.topic == "/insgps/truth":
                assert schema.name == "insgps_msgs/msg/Truth" and dec.header.frame_id == "ned"
                truth.append([dec.latitude, dec.longitude, dec.altitude, *dec.velocity_ned, *dec.orientation,
                              *dec.bias_accel, *dec.bias_gyro])
            else:
                n += 1
    assert n == len(log.imu.t) + len(log.gps.t) + nvel + len(log.mag.t)
    tr = log.truth     # decoded by mcap_ros2 from our CDR: the log's numbers, bit for bit
    assert np.array_equal(np.array(truth), np.column_stack([np.degrees(tr.lat), np.degrees(tr.lon), tr.h, tr.vel,
                                                            tr.quat, tr.bias_accel, tr.bias_gyro]))
    md = {m.name: m.metadata for m in make_reader(open(mcap_path, "rb")).iter_metadata()}["insgps"]
    assert md["t0_ns"] == str(T0) and md["imu_sampling"] == "average" and md["scenario"] == "static"
    assert json.loads(md["lever_arm"]) == [0.1, -0.2, 0.3] and md["seed"] == "42"


def test_numpy_fast_path_agrees_with_mcap_ros2(mcap_path):
    """Every CDR message decoded by mcap_ros2 equals the numpy fast-path decoding, message for message."""
    with open(mcap_path, "rb") as f:
        r = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        per = {}
        for schema, channel, message, dec in r.iter_decoded_messages(
                topics=["/imu/data", "/gps/fix", "/gps/vel", "/imu/mag"]):
            per.setdefault(schema.name, []).append((message.data, dec))
    assert set(per) == {M.SCHEMA_IMU, M.SCHEMA_FIX, M.SCHEMA_VEL, M.SCHEMA_MAG}
    for name, items in per.items():
        mat = np.frombuffer(b"".join(d for d, _ in items), np.uint8).reshape(len(items), -1)
        rec = M.view_payloads(name, mat)
        assert rec is not None
        for k, (_d, dec) in enumerate(items):
            assert rec["sec"][k] == dec.header.stamp.sec and rec["nanosec"][k] == dec.header.stamp.nanosec
            assert rec["frame_id"][k].decode() == dec.header.frame_id
            if name == M.SCHEMA_IMU:
                o = dec.orientation
                assert list(rec["orientation"][k]) == [o.x, o.y, o.z, o.w]
                assert list(rec["orientation_covariance"][k]) == list(dec.orientation_covariance)
                assert list(rec["angular_velocity"][k]) == [dec.angular_velocity.x, dec.angular_velocity.y,
                                                            dec.angular_velocity.z]
                assert list(rec["linear_acceleration"][k]) == [dec.linear_acceleration.x,
                                                               dec.linear_acceleration.y, dec.linear_acceleration.z]
            elif name == M.SCHEMA_FIX:
                assert rec["status"][k] == dec.status.status and rec["service"][k] == dec.status.service
                assert [rec["latitude"][k], rec["longitude"][k], rec["altitude"][k]] == \
                    [dec.latitude, dec.longitude, dec.altitude]
                assert list(rec["position_covariance"][k]) == list(dec.position_covariance)
                assert rec["position_covariance_type"][k] == dec.position_covariance_type
            elif name == M.SCHEMA_VEL:
                li = dec.twist.twist.linear
                assert list(rec["linear"][k]) == [li.x, li.y, li.z]
                assert list(rec["covariance"][k]) == list(dec.twist.covariance)
            else:
                mf = dec.magnetic_field
                assert list(rec["magnetic_field"][k]) == [mf.x, mf.y, mf.z]
        # and the mcap_ros2-based fallback of the reader gives the same columns
        slow = M._decode_cdr(_schema(mcap_path, name), name, [d for d, _ in items])
        fast = M._decode_cdr(None, name, mat)
        for k in slow:
            assert np.array_equal(np.asarray(slow[k], float), np.asarray(fast[k], float).reshape(slow[k].shape))


def _schema(path, name):
    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
    return next(sc for sc in s.schemas.values() if sc.name == name)


def test_cdr_encoding_matches_mcap_ros2_encoder(log):
    """Our vectorised CDR bytes equal mcap_ros2's own serialisation of the same message."""
    from mcap_ros2._dynamic import serialize_dynamic
    schemas, _channels, _md, streams = M.encode_log(log)
    for (name, _enc, data), (_lt, pay) in zip(schemas, streams):
        if name == M.SCHEMA_TRUTH:
            continue
        enc = serialize_dynamic(name, data.decode())[name]
        dec = DecoderFactory().decoder_for("cdr", _schema_obj(name, data))
        for k in (0, len(pay) // 2, len(pay) - 1):
            obj = dec(pay[k].tobytes())
            assert enc(obj) == pay[k].tobytes(), name


def _schema_obj(name, data):
    from mcap.records import Schema
    return Schema(id=1, name=name, encoding="ros2msg", data=data)


def test_rep145_static_imu_reads_plus_g_on_ros_z(tmp_path):
    log = make_log(static=True)
    p = tmp_path / "static.mcap"
    M.write_mcap(log, p)
    with open(p, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        zs = [m.linear_acceleration.z for _s, _c, _m, m in r.iter_decoded_messages(topics="/imu/data")]
        first = next(r.iter_decoded_messages(topics="/imu/data"))[3]
    assert len(zs) == len(log.imu.t)
    assert np.allclose(zs, 9.8)
    assert first.orientation_covariance[0] == -1.0
    assert first.header.frame_id == "imu_link"
    back = M.read_mcap(p)
    assert np.allclose(back.imu.accel, [0.0, 0.0, -9.8])


def test_enu_covariance_and_frames(tmp_path):
    """A NED covariance with distinct N/E/D variances lands in the right ENU slots; velocity and
    magnetic field are converted too."""
    base = make_log(dur=5.0)
    m = len(base.gps.t)
    cov = np.zeros((m, 3, 3))
    cov[:] = [[1.0, 0.25, 0.5], [0.25, 4.0, -0.75], [0.5, -0.75, 9.0]]   # NN=1, EE=4, DD=9
    vel = np.tile([1.0, 2.0, 3.0], (m, 1))                               # N, E, D
    gps = Gps(t=base.gps.t, lat=base.gps.lat, lon=base.gps.lon, h=base.gps.h, pos_cov=cov, vel=vel,
              vel_cov=cov * 0.01)
    mag = Mag(t=base.mag.t, field=np.tile([2e-5, 1e-6, 4e-5], (len(base.mag.t), 1)))
    log = base.with_(gps=gps, mag=mag)
    p = tmp_path / "enu.mcap"
    M.write_mcap(log, p)
    with open(p, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        fix = next(r.iter_decoded_messages(topics="/gps/fix"))[3]
        tw = next(r.iter_decoded_messages(topics="/gps/vel"))[3]
        mg = next(r.iter_decoded_messages(topics="/imu/mag"))[3]
    c = np.array(fix.position_covariance).reshape(3, 3)
    assert c[0, 0] == 4.0 and c[1, 1] == 1.0 and c[2, 2] == 9.0       # E E, N N, U U
    assert c[0, 1] == 0.25 and c[0, 2] == 0.75 and c[1, 2] == -0.5   # EN = NE, EU = -ED, NU = -ND
    assert fix.position_covariance_type == 3 and fix.status.status == 0 and fix.status.service == 1
    assert abs(fix.latitude - np.degrees(log.gps.lat[0])) < 1e-12
    li = tw.twist.twist.linear
    assert (li.x, li.y, li.z) == (2.0, 1.0, -3.0)
    vc = np.array(tw.twist.covariance).reshape(6, 6)
    assert vc[0, 0] == 0.04 and vc[1, 1] == 0.01 and vc[2, 2] == 0.09 and not vc[3:, :].any()
    assert (mg.magnetic_field.x, mg.magnetic_field.y, mg.magnetic_field.z) == (2e-5, -1e-6, -4e-5)
    back = M.read_mcap(p)
    _close(back.gps.pos_cov, cov)
    _close(back.gps.vel, vel)


def test_diagonal_and_unknown_covariance(tmp_path):
    base = make_log(dur=4.0)
    m = len(base.gps.t)
    cov = np.tile(np.diag([1.0, 2.0, 3.0]), (m, 1, 1))
    cov[1] = np.nan
    log = base.with_(gps=Gps(t=base.gps.t, lat=base.gps.lat, lon=base.gps.lon, h=base.gps.h, pos_cov=cov))
    p = tmp_path / "d.mcap"
    M.write_mcap(log, p)
    with open(p, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        types = [m.position_covariance_type for *_x, m in r.iter_decoded_messages(topics="/gps/fix")]
    assert types == [2, 0, 2, 2]
    back = M.read_mcap(p)
    assert np.isnan(back.gps.pos_cov[1]).all() and np.allclose(back.gps.pos_cov[0], np.diag([1.0, 2.0, 3.0]))
    assert back.gps.vel is None


def test_engine_mcap_writer_gives_same_messages(log, mcap_path, tmp_path):
    p = tmp_path / "ref.mcap"
    M.write_mcap(log, p, engine="mcap")
    _h1, s1, a = _all_messages(mcap_path)
    _h2, s2, b = _all_messages(p)
    assert a == b
    assert s1.statistics.message_count == s2.statistics.message_count
    assert_logs_equal(M.read_mcap(p), M.read_mcap(mcap_path))


def test_truncated_file_keeps_complete_chunks(tmp_path):
    log = make_log(dur=60.0)
    p = tmp_path / "full.mcap"
    M.write_mcap(log, p, chunk_size=64 * 1024)
    data = p.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    back = M.read_mcap(cut)
    n = len(back.imu.t)
    assert 0 < n < len(log.imu.t)
    assert any("truncated" in w for w in back.meta["warnings"])
    np.testing.assert_array_equal(back.imu.gyro, log.imu.gyro[:n])
    assert back.t0_ns == T0 and back.meta["scenario"] == "static"     # metadata precedes the chunks


def test_corrupted_chunk_is_skipped_and_reading_goes_on(tmp_path, log):
    """A flipped byte inside a chunk (CRC or decompression failure): that chunk is skipped, with a
    warning naming it and what it held, and the chunks after it are read (a bad sector in an hour
    of log loses seconds, not the rest of the hour). The first chunk too."""
    p = tmp_path / "ok.mcap"
    M.write_mcap(log, p, chunk_size=32 * 1024)
    with open(p, "rb") as f:
        cis = make_reader(f).get_summary().chunk_indexes
    assert len(cis) > 4
    for k in (len(cis) // 2, 0):
        data = bytearray(p.read_bytes())
        data[cis[k].chunk_start_offset + cis[k].chunk_length // 2] ^= 0xFF
        bad = tmp_path / f"bad{k}.mcap"
        bad.write_bytes(bytes(data))
        back = M.read_mcap(bad)
        w = [x for x in back.meta["warnings"] if "skipped" in x]
        assert len(w) == 1 and f"chunk {k + 1} at byte {cis[k].chunk_start_offset}" in w[0], back.meta["warnings"]
        # exactly one contiguous block of IMU rows is missing, the rest is intact and in order
        t_ns = np.round(log.imu.t * 1e9).astype(np.int64)
        keep = np.isin(t_ns, np.round(back.imu.t * 1e9).astype(np.int64))
        lost = np.flatnonzero(~keep)
        assert len(lost) > 0 and np.all(np.diff(lost) == 1)
        assert f"/imu/data {len(lost)}" in w[0]
        np.testing.assert_array_equal(back.imu.gyro, log.imu.gyro[keep])
        assert back.imu.t[-1] == pytest.approx(log.imu.t[-1])
        assert (lost[0] == 0) == (k == 0)


def _without_summary(data: bytearray) -> bytearray:
    """The same file with its footer's summary offsets zeroed (a writer that wrote no summary)."""
    fp = len(data) - 8 - 29
    data[fp + 9:fp + 9 + 20] = bytes(20)
    return data


def test_damaged_chunk_with_wrong_length(tmp_path, log):
    """A damaged chunk whose record length is wrong too: where the next record starts is unknown
    from the chunk itself. With the summary's chunk index the reader goes on at the next chunk and
    says which chunk it skipped and what it held; without a summary it finds the next intact chunk
    by scanning (a chunk whose header fields add up to its record length, then its CRC) and reads
    on from there."""
    p = tmp_path / "ok.mcap"
    M.write_mcap(log, p, chunk_size=32 * 1024)
    with open(p, "rb") as f:
        cis = make_reader(f).get_summary().chunk_indexes
    k = len(cis) // 2
    data = bytearray(p.read_bytes())
    c0 = cis[k].chunk_start_offset
    data[c0 + cis[k].chunk_length // 2] ^= 0xFF
    data[c0 + 1] ^= 0x01                      # the record length's low byte: off by one
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    back = M.read_mcap(bad)
    w = [x for x in back.meta["warnings"] if "skipped" in x]
    assert len(w) == 1 and f"chunk {k + 1} at byte {c0}" in w[0] and "summary" in w[0], back.meta["warnings"]
    keep = np.isin(log.imu.t, back.imu.t)
    lost = np.flatnonzero(~keep)
    assert len(lost) > 0 and np.all(np.diff(lost) == 1) and keep[-1]       # one hole, the end read
    assert f"/imu/data {len(lost)}" in w[0]
    np.testing.assert_array_equal(back.imu.gyro, log.imu.gyro[keep])

    bare = tmp_path / "bare.mcap"
    bare.write_bytes(bytes(_without_summary(data)))
    back = M.read_mcap(bare)
    w = [x for x in back.meta["warnings"] if "skipped" in x]
    assert len(w) == 1 and f"chunk {k + 1} at byte {c0}" in w[0] and "found after it" in w[0], back.meta["warnings"]
    assert not any("damaged or truncated" in x for x in back.meta["warnings"])
    keep2 = np.isin(log.imu.t, back.imu.t)
    np.testing.assert_array_equal(keep2, keep)             # the same chunk lost, every other one read
    np.testing.assert_array_equal(back.imu.gyro, log.imu.gyro[keep])


@pytest.mark.parametrize("how", ["insert", "delete", "across", "garbage"])
def test_bytes_inserted_or_lost_go_on_at_the_next_intact_chunk(tmp_path, log, how):
    """Bytes inserted into or lost from the middle of the file (a chunk's data, or across the
    boundary of two chunks, or garbage between chunks) shift everything after them: the summary's
    offsets are then wrong too. The reader skips the unreadable part, finds the next intact chunk
    by scanning, reads every chunk after it, and says what it skipped and how much log time that
    covers; read_log gives the same warnings."""
    p = tmp_path / "ok.mcap"
    M.write_mcap(log, p, chunk_size=32 * 1024)
    with open(p, "rb") as f:
        cis = make_reader(f).get_summary().chunk_indexes
    k = len(cis) // 2
    raw = p.read_bytes()
    c0, c1 = cis[k].chunk_start_offset, cis[k + 1].chunk_start_offset
    mid = c0 + cis[k].chunk_length // 2
    data = {"insert": raw[:mid] + b"\x5a" * 777 + raw[mid:],
            "delete": raw[:mid] + raw[mid + 999:],
            "across": raw[:c1 - 40] + raw[c1 + 60:],            # chunk k's message indexes and chunk k+1's header
            "garbage": raw[:c1] + bytes(range(256)) * 3 + raw[c1:]}[how]
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(data)
    back = M.read_mcap(bad)
    w = [x for x in back.meta["warnings"] if "skipped" in x]
    assert len(w) == 1, back.meta["warnings"]
    assert not any("damaged or truncated" in x or "read in full" in x for x in back.meta["warnings"])
    keep = np.isin(log.imu.t, back.imu.t)
    lost = np.flatnonzero(~keep)
    assert keep[-1] and (how == "garbage") == (len(lost) == 0)        # read to the end; garbage alone loses nothing
    if len(lost):
        assert np.all(np.diff(lost) == 1)                             # one chunk's samples
        chunk = k + (2 if how == "across" else 1)
        pos = int(re.search(rf"chunk {chunk} at byte (\d+)", w[0]).group(1))
        assert (pos == c0) if how != "across" else (c1 - 40 <= pos < c1 + 200), (pos, c0, c1, w[0])
        # the log time between the chunks around the hole: the IMU samples' span, less up to one step
        # (the other streams' messages are stamped between the IMU's)
        t_gap = log.imu.t[lost[-1] + 1] - log.imu.t[lost[0] - 1]
        dt = log.imu.t[1] - log.imu.t[0]
        span = float(re.search(r"([0-9.]+) s of log time", w[0]).group(1))
        assert t_gap - 2 * dt - 1e-3 <= span <= t_gap + 1e-3, (t_gap, span)
    np.testing.assert_array_equal(back.imu.gyro, log.imu.gyro[keep])
    assert read_log(bad).meta["warnings"] == back.meta["warnings"]


@pytest.mark.parametrize("second", ["opcode", "length"])
def test_two_adjacent_damaged_chunks_located_by_the_summary(tmp_path, log, second):
    """A damaged chunk followed by one whose header is damaged too (its opcode or its length): the
    first one's successor is not an intact record, so only the summary's chunk index says where
    the chunks go on; both are skipped, every other message is read, the warning names both."""
    p = tmp_path / "ok.mcap"
    M.write_mcap(log, p, chunk_size=32 * 1024)
    with open(p, "rb") as f:
        cis = make_reader(f).get_summary().chunk_indexes
    k = len(cis) // 3
    data = bytearray(p.read_bytes())
    c0, c1 = cis[k].chunk_start_offset, cis[k + 1].chunk_start_offset
    data[c0 + cis[k].chunk_length // 2] ^= 0xFF
    data[c1 + (0 if second == "opcode" else 2)] ^= 0x10
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    back = M.read_mcap(bad)
    w = [x for x in back.meta["warnings"] if "skipped" in x]
    assert len(w) == 1 and "2 chunks skipped" in w[0], back.meta["warnings"]
    assert f"{k + 1} at byte {c0}" in w[0] and f"{k + 2} at byte {c1}" in w[0]
    keep = np.isin(log.imu.t, back.imu.t)
    lost = np.flatnonzero(~keep)
    assert len(lost) > 0 and np.all(np.diff(lost) == 1) and keep[-1]
    assert f"/imu/data {len(lost)}" in w[0]
    np.testing.assert_array_equal(back.imu.gyro, log.imu.gyro[keep])
    assert read_log(bad).meta["warnings"] == back.meta["warnings"]


def test_not_mcap_and_empty(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_bytes(b"this is not an mcap file at all")
    with pytest.raises(LogError, match="bad magic"):
        read_log(p)
    e = tmp_path / "empty.mcap"
    e.write_bytes(b"")
    with pytest.raises(LogError, match="empty"):
        read_log(e)


def test_no_imu_channel_names_channels(tmp_path):
    from mcap.writer import Writer
    p = tmp_path / "noimu.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("foo.Bar", "jsonschema", b"{}")
        cid = w.register_channel("/foo", "json", sid)
        w.add_message(cid, log_time=1, publish_time=1, data=b"{}")
        w.finish()
    with pytest.raises(LogError, match=r"/foo \(foo.Bar\)"):
        M.read_mcap(p)


def test_no_fix_rows_dropped_and_duplicates(tmp_path, log):
    """status < 0 rows are dropped; an exact duplicate IMU message is dropped; the mcap_ros2
    fallback is used for messages of unequal length (different frame_id)."""
    from mcap.writer import Writer
    schemas, channels, _md, streams = M.encode_log(log)
    imu_lt, imu_pay = streams[0]
    fix_lt, fix_pay = streams[1]
    fix_pay = fix_pay.copy()
    rec = fix_pay.view(M.layout(M.SCHEMA_FIX, 3))[:, 0]
    rec["status"][2] = -1
    p = tmp_path / "odd.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="test")
        for name, enc, data in schemas[:2]:
            w.register_schema(name, enc, data)
        w.register_channel("/imu", "cdr", 1)
        w.register_channel("/fix", "cdr", 2)
        for k in range(len(imu_lt)):
            w.add_message(1, log_time=int(imu_lt[k]), publish_time=0, data=imu_pay[k].tobytes())
            if k == 5:
                w.add_message(1, log_time=int(imu_lt[k]), publish_time=0, data=imu_pay[k].tobytes())
        other = M.new_payloads(M.SCHEMA_FIX, "antenna", 1, fix_lt[:1] + 500_000_000)
        other["latitude"] = 10.0
        for k in range(len(fix_lt)):
            w.add_message(2, log_time=int(fix_lt[k]), publish_time=0, data=fix_pay[k].tobytes())
        w.add_message(2, log_time=int(fix_lt[0]) + 1, publish_time=0, data=other.tobytes())
        w.finish()
    back = M.read_mcap(p)
    assert len(back.imu.t) == len(log.imu.t)
    assert back.meta["gps_dropped_no_fix"] == 1
    assert len(back.gps.t) == len(log.gps.t)        # one dropped, one extra
    assert np.isclose(np.degrees(back.gps.lat[1]), 10.0)
    assert back.t0_ns == int(imu_lt[0]) and back.time_base == "unix"   # no insgps metadata


def test_fixed_width_numbers_are_lossless_and_match_python():
    rng = np.random.default_rng(3)
    x = np.concatenate([rng.standard_normal(20000) * 10.0 ** rng.integers(-30, 30, 20000),
                        [0.0, -0.0, 0.5, 1e-5, 123.0, 2.0 ** -1074, 1.7976931348623157e308, 9.5, 0.1]])
    txt = M.format_e16(x)
    big = txt.shape[1] == 24
    assert [r.tobytes().decode() for r in txt] == [M._e16_text(v, big) for v in x.tolist()]
    back = M.parse_e16(txt)
    assert np.array_equal(back, x) and np.array_equal(np.signbit(back), np.signbit(x))
    assert [json.loads(r.tobytes()) for r in txt[:100]] == x[:100].tolist()
    y = np.array([1.5, np.nan, -np.inf])
    assert [r.tobytes().decode().strip() for r in M.format_e16(y)] == ["1.5000000000000000e+00", "null", "null"]


def test_truth_generic_json_fallback(log):
    """The json.loads path (for foreign JSON) and the vectorised path agree."""
    ns = np.rint(log.truth.t * 1e9).astype(np.int64) + T0
    mat = M.encode_truth_json(log.truth, ns)
    fast = M.decode_json_block(mat)
    slow = M._decode_json_list([r.tobytes() for r in mat])
    assert fast is not None and set(fast) == set(slow)
    for k in fast:
        assert np.array_equal(np.asarray(fast[k], float), np.asarray(slow[k], float))
    bad = mat.copy()
    bad[7, 30] = ord("x")
    assert M.decode_json_block(bad) is None


def test_chunk_by_chunk_decode_equals_whole_channel_decode(log, tmp_path, monkeypatch):
    """The reader decodes chunk by chunk (bounded memory); with many small chunks the Log is the
    same as when every channel is collected raw and decoded at once (the fallback)."""
    p = tmp_path / "small_chunks.mcap"
    M.write_mcap(log, p, chunk_size=4096)
    fast = M.read_mcap(p)

    def irregular(*a, **k):
        raise decoder._Irregular

    monkeypatch.setattr(channels._DecodedChannels, "add_block", irregular)
    raw = M.read_mcap(p)
    for part in ("imu", "gps", "mag", "truth"):
        a, b = getattr(fast, part), getattr(raw, part)
        for k, v in vars(a).items():
            if isinstance(v, np.ndarray):
                w = getattr(b, k)
                assert v.dtype == w.dtype and np.array_equal(v, w, equal_nan=True), (part, k)
            else:
                assert v == getattr(b, k)
    assert fast.meta == raw.meta and fast.t0_ns == raw.t0_ns
    assert_logs_equal(fast, log)


def _json_block_plain(mat, monkeypatch):
    monkeypatch.setenv("INSGPS_NO_JIT", "1")
    try:
        return M.decode_json_block(mat)
    finally:
        monkeypatch.delenv("INSGPS_NO_JIT")


def test_compiled_json_scan_equals_numpy_path(monkeypatch):
    """The compiled scan (io/_json_kernel.py) and the numpy path give the same bits on numbers of
    every magnitude, signs, -0, nulls and 3-digit exponents, and both refuse every damaged byte."""
    pytest.importorskip("numba")
    rng = np.random.default_rng(11)
    n = 3000
    x = rng.standard_normal((3, n)) * 10.0 ** rng.integers(-300, 300, (3, n))
    x[0, :5] = [0.0, -0.0, np.nan, np.inf, 5e-324]
    x[1, 10:20] = np.nan
    tr = Truth(t=np.arange(n) * 0.01, lat=np.radians(rng.uniform(-89, 89, n)), lon=np.radians(rng.uniform(-179, 179, n)),
               h=x[0], vel=x.T.copy(), quat=rng.standard_normal((n, 4)), bias_accel=x.T[:, ::-1].copy(),
               bias_gyro=None)
    mat = M.encode_truth_json(tr, T0 + np.arange(n, dtype=np.int64) * 10_000_000)
    assert M._json_scan_kernel() is not None
    fast = M.decode_json_block(mat)
    plain = _json_block_plain(mat, monkeypatch)
    assert fast is not None and plain is not None and list(fast) == list(plain)
    for k in fast:
        assert fast[k].dtype == plain[k].dtype
        assert np.array_equal(fast[k], plain[k], equal_nan=True), k
        assert np.array_equal(np.signbit(fast[k]), np.signbit(plain[k])), k
    assert np.array_equal(fast[("altitude",)], np.where(np.isfinite(x[0]), x[0], np.nan), equal_nan=True)
    # one damaged byte anywhere (literal, digit, sign, exponent, null): both refuse, or both accept
    # with the same numbers (e.g. a digit changed into another digit)
    for pos in rng.choice(mat.shape[1], 120, replace=False):
        for val in (ord("x"), ord(" "), ord("-"), ord("7"), ord("+"), ord("n")):
            bad = mat[:50].copy()
            bad[rng.integers(0, 50), pos] = val
            f, p = M.decode_json_block(bad, mat[0].tobytes()), _json_block_plain_first(bad, mat[0].tobytes(), monkeypatch)
            assert (f is None) == (p is None), (pos, chr(val))
            if f is not None:
                for k in f:
                    assert np.array_equal(f[k], p[k], equal_nan=True)


def _json_block_plain_first(mat, first, monkeypatch):
    monkeypatch.setenv("INSGPS_NO_JIT", "1")
    try:
        return M.decode_json_block(mat, first)
    finally:
        monkeypatch.delenv("INSGPS_NO_JIT")


def _read_or_error(p):
    try:
        return M.read_mcap(p), None
    except LogError as e:
        return None, str(e)


def test_chunk_prefetch_thread_changes_nothing(log, tmp_path, monkeypatch):
    """The next chunk is inflated in a worker thread while the current one is decoded: the Log,
    the warnings about a damaged chunk and the errors are the same as with the thread off."""
    from insgps_cli.io.mcap import container

    p = tmp_path / "small_chunks.mcap"
    M.write_mcap(log, p, chunk_size=4096)
    data = bytearray(p.read_bytes())
    cases = {"intact": bytes(data)}
    for frac in (0.3, 0.6):                       # a flipped byte inside a chunk (CRC or zstd fails)
        d = bytearray(data)
        d[int(len(d) * frac)] ^= 0xFF
        cases[f"flip{frac}"] = bytes(d)
    cases["cut"] = bytes(data[: int(len(data) * 0.7)])
    for name, blob in cases.items():
        q = tmp_path / f"{name}.mcap"
        q.write_bytes(blob)
        out = {}
        for on in (True, False):
            monkeypatch.setattr(container, "_PREFETCH", on)
            out[on] = _read_or_error(q)
        (a, ea), (b, eb) = out[True], out[False]
        assert ea == eb, name
        if a is not None:
            assert a.meta == b.meta, name
            assert_logs_equal(a, b)
    assert_logs_equal(_read_or_error(tmp_path / "intact.mcap")[0], log)


@pytest.mark.parametrize("encoding", ["cdr", "json"])
def test_truth_encodings_round_trip_bit_exact(tmp_path, encoding):
    """Truth is written as insgps_msgs/msg/Truth (CDR) by default; the JSON insgps.Truth of older
    logs is still read. Both give the log's numbers back bit for bit, biases absent stay absent."""
    import dataclasses

    log = make_log()
    for lg in (log, dataclasses.replace(log, truth=dataclasses.replace(log.truth, bias_accel=None, bias_gyro=None))):
        p = tmp_path / f"{encoding}.mcap"
        M.write_mcap(lg, p, force=True, truth_encoding=encoding)
        back = read_log(p)
        assert_logs_equal(back, lg)
        assert (back.truth.bias_accel is None) == (lg.truth.bias_accel is None)
        st = {s["source"]: s for s in back.meta["streams"]}["/insgps/truth"]
        assert st["schema"] == ("insgps_msgs/msg/Truth" if encoding == "cdr" else "insgps.Truth")
        assert st["role"] == "truth"


def test_resync_after_a_damaged_chunk_accepts_only_intact_records():
    """Where a damaged chunk's record says the file goes on, the reader goes on only if an intact
    record starts there: a chunk whose header adds up, a schema/channel/metadata record whose
    fields fill it, the data end, or the end of the file. One byte off, none of them is accepted."""
    import os
    import struct

    from insgps_cli.io.mcap import container as R

    data = open(os.path.join(os.path.dirname(__file__), "..", "fixtures", "circle_tactical.mcap"), "rb").read()
    scan = R._Scan(data, len(data), R._Summary(), sink=None, want=lambda ch, sc: True)
    pos, starts = 8, {}
    while True:
        op, ln = struct.unpack_from("<BQ", data, pos)
        starts.setdefault(op, []).append(pos)
        pos += 9 + ln
        if op == 15:
            break
    accepted = {3: "schema", 4: "channel", 6: "chunk", 12: "metadata", 15: "data end"}
    for op, name in accepted.items():
        assert op in starts, name
        for q in starts[op]:
            assert scan._next_is_intact(q), (name, q)
            assert not scan._next_is_intact(q + 1) and not scan._next_is_intact(q - 1), (name, q)
    for op in (1, 7):                      # the header, message indexes: not where a chunk's successor is
        assert not any(scan._next_is_intact(q) for q in starts[op])
    assert scan._next_is_intact(len(data)) and not scan._next_is_intact(len(data) - 5)


def test_twist_covariance_keeps_only_its_linear_block(tmp_path):
    """The velocity's 6x6 twist covariance is decoded to its linear 3x3 block only (72 of 288 B a
    message: at a 10 Hz receiver the read held the other 216 B for every fix), by the vectorised
    decoder and by the mcap_ros2 fallback, and the reader's vel_cov is that block in NED. Every
    element of the 6x6 differs, so a wrong pick of elements shows."""
    from mcap_ros2.writer import Writer as Ros2Writer

    from insgps_cli.io.mcap import cdr
    from tests.test_io_mcap_foreign import FIX, IMU, T0, T_ENU_NED, TWC, _schema, fix_msg, imu_msg, msgdef

    rng = np.random.default_rng(7)
    t = T0 + np.arange(400) * 5_000_000
    tg = t[::40]
    full = rng.normal(size=(len(tg), 6, 6))
    full = full @ full.transpose(0, 2, 1) + 6 * np.eye(6)        # positive definite, all 36 distinct
    p = tmp_path / "twc.mcap"
    with open(p, "wb") as f:
        w = Ros2Writer(f, chunk_size=4096)
        sch = {n: w.register_msgdef(n, msgdef(n)) for n in (IMU, FIX, TWC)}
        msgs = [(x, "/imu", IMU, imu_msg(x, [0, 0, 0], [0, 0, 9.8])) for x in t]
        msgs += [(x, "/fix", FIX, fix_msg(x, 47.0, 8.0, 400.0)) for x in tg]
        msgs += [(x, "/vel", TWC, {"header": {"stamp": {"sec": int(x // 10 ** 9), "nanosec": int(x % 10 ** 9)},
                                              "frame_id": "gps"},
                                   "twist": {"twist": {"linear": {"x": 1.0, "y": 2.0, "z": 3.0},
                                                       "angular": {"x": 0.0, "y": 0.0, "z": 0.0}},
                                             "covariance": full[k].ravel().tolist()}})
                 for k, x in enumerate(tg)]
        for x, topic, name, m in sorted(msgs, key=lambda r: r[0]):
            w.write_message(topic, sch[name], m, log_time=int(x), publish_time=int(x))
        w.finish()
    log = read_log(p)
    np.testing.assert_array_equal(log.gps.vel_cov, T_ENU_NED @ full[:, :3, :3] @ T_ENU_NED.T)
    # the decoded column: (k, 9), the block row-major; no 36-wide column
    with open(p, "rb") as f:
        pay = [m.data for _s, c, m in make_reader(f).iter_messages() if c.topic == "/vel"]
    mat = np.frombuffer(b"".join(pay), np.uint8).reshape(len(pay), -1)
    ok, cols, _s = cdr.cdr_decode_rows(TWC, mat)
    assert ok.all() and set(cols) == {"sec", "nanosec", "linear", "linear_covariance"}
    np.testing.assert_array_equal(cols["linear_covariance"], full[:, :3, :3].reshape(-1, 9))
    dec = cdr._CdrDecoder(TWC, _schema(TWC), "/vel")
    dec.slow = True                                              # message by message through mcap_ros2
    ok, slow = dec.decode_mat(mat)
    assert ok.all() and slow["linear_covariance"].shape == (len(tg), 9)
    np.testing.assert_array_equal(slow["linear_covariance"], full[:, :3, :3].reshape(-1, 9))
