"""Property-based robustness of the text readers: mutated lines and bytes of small valid files give
either a clean result or an insgps error (InsgpsError: LogError, ConfigError, UsageError), never
another exception."""

from __future__ import annotations

import atexit
import os
import shutil
import struct
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from insgps_cli.errors import InsgpsError
from insgps_cli.io import read_log
from insgps_cli.io.kfgins import read_nav
from insgps_cli.io.rtklib_pos import read_pos
from insgps_cli.log import Log

# INSGPS_FUZZ_EXAMPLES=N runs N random examples per test (default: 120 fixed ones, a few seconds in all)
_N = int(os.environ.get("INSGPS_FUZZ_EXAMPLES", "0") or 0)
SETTINGS = settings(max_examples=_N or 120, deadline=None, suppress_health_check=[HealthCheck.too_slow],
                    derandomize=not _N, database=None)

_TEXT = st.text(alphabet="0123456789.-+eE ,;/:%\t\nnaNIinf[]|\"'x_#", max_size=60)


@st.composite
def mutated(draw, base: bytes) -> bytes:
    data = bytearray(base)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "insert", "delete", "truncate", "line_replace", "line_dup", "line_del",
                                   "line_swap", "token"]))
        if not data and op not in ("insert", "line_replace"):
            continue
        if op == "flip":
            i = draw(st.integers(0, len(data) - 1))
            data[i] = draw(st.integers(0, 255))
        elif op == "insert":
            i = draw(st.integers(0, len(data)))
            data[i:i] = draw(st.one_of(st.binary(max_size=12), _TEXT.map(str.encode)))
        elif op == "delete":
            i = draw(st.integers(0, len(data) - 1))
            del data[i:i + draw(st.integers(1, 20))]
        elif op == "truncate":
            del data[draw(st.integers(0, len(data))):]
        else:
            lines = bytes(data).split(b"\n")
            i = draw(st.integers(0, len(lines) - 1))
            if op == "line_replace":
                lines[i] = draw(_TEXT).encode()
            elif op == "line_dup":
                lines.insert(i, lines[i])
            elif op == "line_del":
                del lines[i]
            elif op == "line_swap":
                j = draw(st.integers(0, len(lines) - 1))
                lines[i], lines[j] = lines[j], lines[i]
            else:        # replace one token of a line
                toks = lines[i].split(b" ") if b"," not in lines[i] else lines[i].split(b",")
                if toks:
                    k = draw(st.integers(0, len(toks) - 1))
                    toks[k] = draw(st.sampled_from([b"", b"nan", b"inf", b"-1e400", b"1e308", b"x", b"-0", b"0",
                                                    b"99999999999999999999", b"1_0", b"2025/02/30", b"25:61:61.5"]))
                    lines[i] = (b" " if b"," not in lines[i] else b",").join(toks)
            data = bytearray(b"\n".join(lines))
    return bytes(data)


def _check(fn):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            return fn()
        except InsgpsError as e:
            s = str(e)
            assert s and "\n" not in s.strip(), s
            return e


# --- base files -----------------------------------------------------------------------------------
POS = ("%  GPST                  latitude(deg) longitude(deg)  height(m)   Q  ns   sdn(m)   sde(m)   sdu(m)  "
       "sdne(m)  sdeu(m)  sdun(m) age(s)  ratio    vn(m/s)    ve(m/s)    vu(m/s)      sdvn     sdve     sdvu    "
       "sdvne    sdveu    sdvun\n"
       + "".join(f"2025/07/08 19:34:{18 + i}.499 40.0966268 -105.1474483 1601.4740 {1 + (i % 2)} 21 0.0099 0.0099 "
                 f"0.0100 -0.0010 0.0020 0.0000 0.00 0.0 0.010 -0.002 0.009 0.0587 0.0587 0.0587 0.0 0.0 0.0\n"
                 for i in range(4))).encode()

IMU_TXT = "".join(f"{456300 + 0.005 * i:.3f} 1.0e-5 -2.0e-5 3.0e-6 1.0e-3 -2.0e-3 -4.9e-2\n" for i in range(25)).encode()
GNSS_TXT = "".join(f"{456300 + 0.05 * i:.3f} 30.4447858 114.4718661 21.095 0.010 0.009 0.019\n" for i in range(3)).encode()
NAV = "".join(f"2200 {456300 + 0.005 * i:.3f} 30.4447873701 114.4718632047 20.899 0.0 0.0 0.0 0.854 -2.034 185.702\n"
              for i in range(5)).encode()
CSV = ("t,ax,ay,az,gx,gy,gz,lat,lon,h\n"
       + "".join(f"{0.01 * i:.2f},0.01,-0.02,1.0,0.1,-0.2,0.3,{47 if i % 5 == 0 else ''},{8 if i % 5 == 0 else ''},"
                 f"{400 if i % 5 == 0 else ''}\n" for i in range(20))).encode()
MAPPING = b"""
version = 1
[imu]
file = "imu.csv"
header = true
frame = "FLU"
columns = { accel = ["ax", "ay", "az"], gyro = ["gx", "gy", "gz"] }
units = { accel = "g", gyro = "deg/s" }
[imu.time]
column = "t"
base = "relative"
[gps]
columns = { lat = "lat", lon = "lon", h = "h" }
"""
TAG_MAPPING = b"""
[imu]
file = "imu.csv"
header = true
skip_footer = 1
rotation = { euler_deg = [180.0, -6.79, 185.35], convention = "groves" }
columns = { accel = [1, 2, 3], gyro = [4, 5, 6] }
units = { accel = "g", gyro = "deg/s" }
time = { column = 0, unit = "ms", base = "rtklib_tag", offset = -0.125 }
"""


def _tag() -> bytes:
    head = b"TIMETAG RTKLIB demo5".ljust(60, b"\0")
    return head + struct.pack("<IId", 1, 1752003261, 0.854) + b"".join(struct.pack("<II", 10 * i, 64 * i) for i in range(20))


def test_base_files_are_valid():
    """The fuzzers start from files that read cleanly."""
    gps, _t0, base, q = read_pos(_write1("a.pos", POS))
    assert len(gps.t) == 4 and base == "gps"
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "imu.txt").write_bytes(IMU_TXT)
        (Path(d) / "gnss.txt").write_bytes(GNSS_TXT)
        (Path(d) / "truth.nav").write_bytes(NAV)
        assert isinstance(read_log(d), Log)
        (Path(d) / "imu.csv").write_bytes(CSV)
        (Path(d) / "m.toml").write_bytes(MAPPING)
        log = read_log(d, mapping=Path(d) / "m.toml")
        assert len(log.gps.t) == 4
        (Path(d) / "t.toml").write_bytes(TAG_MAPPING)
        (Path(d) / "imu.csv.tag").write_bytes(_tag())
        assert isinstance(read_log(d, mapping=Path(d) / "t.toml"), Log)


_TMP = tempfile.mkdtemp(prefix="insgps-fuzz-")
atexit.register(shutil.rmtree, _TMP, ignore_errors=True)


def _write1(name, data: bytes) -> Path:
    p = Path(_TMP) / name
    p.write_bytes(data)
    return p


@SETTINGS
@given(mutated(POS), st.sampled_from([None, (1,), (2, 5)]))
def test_fuzz_rtklib_pos(data, quality):
    p = _write1("f.pos", data)
    r = _check(lambda: read_pos(p, quality))
    if not isinstance(r, InsgpsError):
        gps, t0, base, q = r
        assert base in ("gps", "unix") and isinstance(t0, int) and len(q) == len(gps.t) > 0
        assert np.all(np.diff(gps.t) > 0)


@SETTINGS
@given(mutated(NAV))
def test_fuzz_kfgins_nav(data):
    p = _write1("f.nav", data)
    r = _check(lambda: read_nav(p))
    if not isinstance(r, InsgpsError):
        assert r[2] in ("gps", "gps_sow")


@SETTINGS
@given(st.sampled_from(["imu", "gnss"]), st.data())
def test_fuzz_kfgins_folder(which, data):
    folder = Path(_TMP) / "kf"
    folder.mkdir(exist_ok=True)
    imu = IMU_TXT if which != "imu" else data.draw(mutated(IMU_TXT))
    gnss = GNSS_TXT if which != "gnss" else data.draw(mutated(GNSS_TXT))
    (folder / "imu.txt").write_bytes(imu)
    (folder / "gnss.txt").write_bytes(gnss)
    r = _check(lambda: read_log(folder, format="kfgins"))
    if not isinstance(r, InsgpsError):
        assert isinstance(r, Log) and r.time_base == "gps_sow" and len(r.imu.t) >= 2


@SETTINGS
@given(mutated(CSV), st.sampled_from([None, "frd"]))
def test_fuzz_mapped_csv(data, frame):
    folder = Path(_TMP) / "mc"
    folder.mkdir(exist_ok=True)
    (folder / "imu.csv").write_bytes(data)
    (folder / "m.toml").write_bytes(MAPPING)
    r = _check(lambda: read_log(folder, mapping=folder / "m.toml", imu_frame=frame))
    if not isinstance(r, InsgpsError):
        assert isinstance(r, Log) and np.all(np.diff(r.imu.t) > 0)


@SETTINGS
@given(mutated(MAPPING))
def test_fuzz_mapping_toml(data):
    folder = Path(_TMP) / "mt"
    folder.mkdir(exist_ok=True)
    (folder / "imu.csv").write_bytes(CSV)
    (folder / "m.toml").write_bytes(data)
    r = _check(lambda: read_log(folder, mapping=folder / "m.toml"))
    assert isinstance(r, (Log, InsgpsError))


@SETTINGS
@given(mutated(_tag()), st.booleans())
def test_fuzz_rtklib_tag(tag, mutate_csv):
    folder = Path(_TMP) / "tg"
    folder.mkdir(exist_ok=True)
    csv = "t,ax,ay,az,gx,gy,gz\n" + "".join(f"{261906 + 10 * i},0.118,0.031,1.005,0.1,0.2,0.3\n" for i in range(30))
    (folder / "imu.csv").write_text(csv)
    (folder / "imu.csv.tag").write_bytes(tag)
    (folder / "t.toml").write_bytes(TAG_MAPPING)
    r = _check(lambda: read_log(folder, mapping=folder / "t.toml"))
    assert isinstance(r, (Log, InsgpsError))


@pytest.mark.parametrize("blob", [b"", b"\x00" * 64, b"\xff\xfe garbage", b"%\n%\n", "é".encode("latin-1") * 50])
def test_garbage_inputs(blob):
    p = _write1("g.pos", blob)
    assert isinstance(_check(lambda: read_pos(p)), InsgpsError)
    folder = Path(_TMP) / "gb"
    folder.mkdir(exist_ok=True)
    (folder / "imu.csv").write_bytes(blob)
    (folder / "m.toml").write_bytes(MAPPING)
    assert isinstance(_check(lambda: read_log(folder, mapping=folder / "m.toml")), InsgpsError)
    assert isinstance(_check(lambda: read_log(_write1("g.txt", blob))), InsgpsError)
