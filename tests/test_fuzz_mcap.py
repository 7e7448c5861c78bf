"""Property tests: the MCAP reader fed random and mutated bytes (bit flips, truncations,
overwritten ranges, spliced / dropped / repeated chunks) of small valid files returns a Log or
raises an insgps error (InsgpsError), never anything else; a Log it returns is well formed."""

from __future__ import annotations

import io

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as McapWriter
from mcap_ros2._dynamic import serialize_dynamic

from insgps_cli.errors import InsgpsError
from insgps_cli.io import read_log
from insgps_cli.io.formats import formats_dir
from insgps_cli.log import Log

IMU, FIX = "sensor_msgs/msg/Imu", "sensor_msgs/msg/NavSatFix"
MAGIC = b"\x89MCAP0\r\n"


def _msgdef(name):
    return (formats_dir() / "ros2" / f"{name}.msg").read_text()


def _valid(**opts) -> bytes:
    """A small valid MCAP: 60 Imu (two frame ids), 6 NavSatFix, written by mcap's Writer."""
    enc = {n: serialize_dynamic(n, _msgdef(n))[n] for n in (IMU, FIX)}
    b = io.BytesIO()
    w = McapWriter(b, **opts)
    w.start(profile="ros2", library="fuzz")
    sid = {n: w.register_schema(n, "ros2msg", _msgdef(n).encode()) for n in (IMU, FIX)}
    cimu = w.register_channel("/imu", "cdr", sid[IMU])
    cfix = w.register_channel("/fix", "cdr", sid[FIX])
    t0 = 1_700_000_000_000_000_000
    for k in range(60):
        t = t0 + k * 10_000_000
        st_ = {"sec": t // 10 ** 9, "nanosec": t % 10 ** 9}
        w.add_message(cimu, log_time=t, publish_time=t, data=enc[IMU]({
            "header": {"stamp": st_, "frame_id": "imu" if k % 3 else "imu_link"},
            "angular_velocity": {"x": 0.01 * k, "y": 0.0, "z": 0.0},
            "linear_acceleration": {"x": 0.0, "y": 0.0, "z": 9.8}}))
        if k % 10 == 0:
            w.add_message(cfix, log_time=t + 5, publish_time=t, data=enc[FIX]({
                "header": {"stamp": st_, "frame_id": "gps"}, "status": {"status": 0, "service": 1},
                "latitude": 47.0, "longitude": 8.0, "altitude": 400.0,
                "position_covariance": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 4.0], "position_covariance_type": 2}))
    w.finish()
    return b.getvalue()


FILES = {
    "chunked": _valid(chunk_size=600),
    "lz4": _valid(chunk_size=600, compression=CompressionType.LZ4),
    "uncompressed": _valid(chunk_size=600, compression=CompressionType.NONE),
    "unchunked": _valid(use_chunking=False),
    "no-summary": _valid(chunk_size=600, index_types=IndexType.NONE, use_statistics=False,
                         use_summary_offsets=False, repeat_channels=False, repeat_schemas=False),
}


def _chunks(data: bytes) -> list[tuple[int, int]]:
    try:
        s = make_reader(io.BytesIO(data)).get_summary()
    except Exception:  # noqa: BLE001
        return []
    return [(c.chunk_start_offset, c.chunk_start_offset + c.chunk_length) for c in (s.chunk_indexes if s else [])]


CHUNKS = {k: _chunks(v) for k, v in FILES.items()}


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz") / "f.mcap"


def check(path, data: bytes) -> None:
    path.write_bytes(data)
    try:
        log = read_log(path)
    except InsgpsError as e:
        assert "\n" not in str(e)
        return
    assert isinstance(log, Log)
    n = len(log.imu.t)
    assert n > 0 and log.imu.gyro.shape == (n, 3) and log.imu.accel.shape == (n, 3)
    assert (np.diff(log.imu.t) > 0).all()                      # sorted, duplicates removed
    if log.gps is not None:
        assert (np.diff(log.gps.t) > 0).all() and log.gps.lat.shape == log.gps.t.shape
    for s in log.meta["streams"]:
        assert set(s) == {"source", "schema", "count", "role", "frame", "units", "t_first", "t_last", "note"}
    assert all(isinstance(w, str) and "\n" not in w for w in log.meta.get("warnings", []))


def test_valid_files_read(scratch):
    for name, data in FILES.items():
        scratch.write_bytes(data)
        log = read_log(scratch)
        assert len(log.imu.t) == 60 and len(log.gps.t) == 6 and "warnings" not in log.meta, name


SETTINGS = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                            HealthCheck.too_slow])
kinds = st.sampled_from(sorted(FILES))


@SETTINGS
@given(data=st.binary(max_size=3000), magic=st.booleans())
def test_random_bytes(scratch, data, magic):
    check(scratch, (MAGIC + data) if magic else data)


@SETTINGS
@given(kind=kinds, flips=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(0, 7)), min_size=1,
                                  max_size=4))
def test_bit_flips(scratch, kind, flips):
    b = bytearray(FILES[kind])
    for f, bit in flips:
        b[int(f * len(b))] ^= 1 << bit
    check(scratch, bytes(b))


@SETTINGS
@given(kind=kinds, cut=st.floats(0, 1), tail=st.binary(max_size=40))
def test_truncations(scratch, kind, cut, tail):
    b = FILES[kind]
    check(scratch, b[:int(cut * len(b))] + tail)


@SETTINGS
@given(kind=kinds, at=st.floats(0, 1, exclude_max=True), junk=st.binary(min_size=1, max_size=64),
       replace=st.booleans())
def test_overwritten_or_inserted_bytes(scratch, kind, at, junk, replace):
    b = FILES[kind]
    i = int(at * len(b))
    check(scratch, b[:i] + junk + b[i + (len(junk) if replace else 0):])


@SETTINGS
@given(kind=st.sampled_from([k for k in sorted(FILES) if len(CHUNKS[k]) > 2]),
       ops=st.lists(st.tuples(st.sampled_from(["drop", "repeat", "swap", "move"]), st.integers(0, 50),
                              st.integers(0, 50)), min_size=1, max_size=3))
def test_spliced_chunks(scratch, kind, ops):
    """Whole chunk records dropped, repeated, swapped or moved (the summary then points at the
    wrong places; message order and duplicates change)."""
    data = FILES[kind]
    spans = CHUNKS[kind]
    head, tail = data[:spans[0][0]], data[spans[-1][1]:]
    pieces = [data[a:b] for a, b in spans]
    for op, i, j in ops:
        i, j = i % len(pieces), j % len(pieces)
        if op == "drop" and len(pieces) > 1:
            pieces.pop(i)
        elif op == "repeat":
            pieces.insert(j, pieces[i])
        elif op == "swap":
            pieces[i], pieces[j] = pieces[j], pieces[i]
        else:
            pieces.insert(j, pieces.pop(i))
    check(scratch, head + b"".join(pieces) + tail)
