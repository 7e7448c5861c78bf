"""Mapped text logs (``--mapping M.toml``, io/mapped.py) streamed (source_text._scan_mapped, issue 22)
against the whole read: the [imu] and [truth] files parsed in blocks give the chunks of
``iter_chunks(read_log + check_log)`` bit for bit, with the same metadata and warnings, at several
block and chunk sizes, for the layouts, units, frames, rotations and time bases the block path
takes; everything else (comments in the data, bad or empty values, duplicates, stamps going back,
other delimiters, .tag time, week rollovers, a stream sharing the IMU's file, ...) falls back to the
whole read, whose warnings and one-line errors are unchanged; and the replay is the same."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from test_source_text import _compare, _falls_back, _whole_error, gen_log  # noqa: F401 - gen_log: a fixture

from insgps_cli import chunks as chunks_mod
from insgps_cli import source as source_mod
from insgps_cli import source_text
from insgps_cli.errors import ConfigError, LogError
from insgps_cli.io import text_common as tc
from insgps_cli.rotation import quat_to_euler
from insgps_cli.source import MemorySource, open_source
from insgps_cli.source_text import TextSource
from streamcases import assert_same_replay

D2R = np.pi / 180.0
G0 = 9.80665
WEEK = 2303
SOW0 = 403_575.25
GROVES = "rotation = { euler_deg = [180.0, 0.0, 180.0], convention = \"groves\" }"


@pytest.fixture
def small_blocks(monkeypatch):
    """Blocks of a few hundred lines (and Checker blocks of 1000 rows): many block boundaries."""
    monkeypatch.setattr(tc, "BLOCK_BYTES", 40_000)
    monkeypatch.setattr(TextSource, "CHECK_ROWS", 1000)


def _fmt(x) -> str:
    return repr(float(x))


def _table(path, cols, header=None, delim=",", pre=(), post=(), eol="\n", bom=False, edit=None):
    """A delimited text file: the columns (1-D arrays) side by side, every number as repr (exact)."""
    m = len(cols[0])
    rows = [delim.join(_fmt(c[k]) for c in cols) for k in range(m)]
    if edit is not None:
        rows = edit(rows)
    lines = list(pre) + ([delim.join(header)] if header else []) + rows + list(post)
    text = eol.join(lines) + (eol if not post else "")
    Path(path).write_bytes((b"\xef\xbb\xbf" if bom else b"") + text.encode())


def _split(a):
    a = np.asarray(a)
    return [a[:, j] for j in range(a.shape[1])] if a.ndim == 2 else [a]


def _files(log, d: Path, imu="rates", imu_edit=None, truth_edit=None, **kw):
    """The generated log as a folder of someone else's files (see each mapping below)."""
    d.mkdir(parents=True, exist_ok=True)
    t, imu_ = log.imu.t, log.imu
    dt = np.diff(t, prepend=t[0] - log.imu.dt_nominal)
    if imu == "rates":
        _table(d / "imu.csv", [t, *_split(imu_.gyro), *_split(imu_.accel)],
               header=["t", "wx", "wy", "wz", "fx", "fy", "fz"], edit=imu_edit, **kw)
    elif imu == "raw":          # whitespace, no header, deg/s and g in a rotated sensor frame, ms
        c = np.array([[-1.0, 0, 0], [0, 1.0, 0], [0, 0, -1.0]])       # FRD -> the [180, 0, 180] sensor axes
        _table(d / "imu.txt", [*_split(imu_.accel @ c / G0), *_split(imu_.gyro @ c / D2R), t * 1000.0],
               delim=" ", pre=["0.1 0.2 0.3 0.4", "IMU raw log, cut first line"], post=["0.118 0.03"],
               eol="\r\n", bom=True, edit=imu_edit)
    elif imu == "incr-week":
        sow = SOW0 + t
        _table(d / "imu.csv", [np.full(len(t), WEEK), sow, *_split(imu_.gyro * dt[:, None]),
                               *_split(imu_.accel * dt[:, None] * 1000.0)],
               header=["week", "sow", "dthx", "dthy", "dthz", "dvx", "dvy", "dvz"], edit=imu_edit,
               pre=["# exported by some tool", "", "# units: rad, mm/s"])
    elif imu == "incr-dt":
        _table(d / "imu.csv", [SOW0 + t, dt, *_split(imu_.gyro * dt[:, None]), *_split(imu_.accel * dt[:, None])],
               header=["sow", "dt", "dthx", "dthy", "dthz", "dvx", "dvy", "dvz"], edit=imu_edit)
    g = log.gps
    _table(d / "gps.csv", [g.t, g.lat / D2R, g.lon / D2R, g.h, *_split(g.vel)],
           header=["t", "lat", "lon", "h", "vn", "ve", "vd"])
    tr = log.truth
    e = np.column_stack(quat_to_euler(tr.quat)) / D2R
    q = tr.quat
    _table(d / "truth.csv", [tr.t, tr.lat / D2R, tr.lon / D2R, tr.h, tr.vel[:, 1], tr.vel[:, 0], -tr.vel[:, 2],
                             *_split(e), q[:, 1], q[:, 2], q[:, 3], q[:, 0]],
           header=["t", "lat", "lon", "h", "ve", "vn", "vu", "roll", "pitch", "yaw", "qx", "qy", "qz", "qw"],
           edit=truth_edit)
    m = log.mag
    _table(d / "mag.csv", [m.t, *_split(m.field * 1e9)], header=["t", "mx", "my", "mz"])
    return d


def _mapping(d: Path, imu: str, truth: str = "euler", time="relative", extra="") -> Path:
    tt = {"relative": 'time = { column = "t", base = "relative" }',
          "sow": 'time = { column = "t", base = "relative", offset = 403575.25 }'}[time]
    imu_tab = {
        "rates": f'[imu]\nfile = "imu.csv"\nframe = "FRD"\nsampling = "average"\n'
                 'columns = { gyro = ["wx", "wy", "wz"], accel = ["fx", "fy", "fz"] }\n'
                 'units = { gyro = "rad/s", accel = "m/s^2" }\n' + tt + "\n",
        "raw": f'[imu]\nfile = "imu.txt"\ndelimiter = "whitespace"\nheader = false\nskip_rows = 2\nskip_footer = 1\n'
               f'sampling = "average"\n{GROVES}\ncolumns = {{ accel = [0, 1, 2], gyro = [3, 4, 5] }}\n'
               'units = { accel = "g", gyro = "deg/s" }\ntime = { column = 6, unit = "ms", base = "relative", '
               'offset = -0.125 }\n',
        "incr-week": '[imu]\nfile = "imu.csv"\nframe = "FRD"\ncomment = "#"\n'
                     'columns = { dtheta = ["dthx", "dthy", "dthz"], dv = ["dvx", "dvy", "dvz"] }\n'
                     'units = { dtheta = "rad", dv = "mm/s" }\n'
                     'time = { column = "sow", week = "week", base = "gps" }\n',
        "incr-dt": '[imu]\nfile = "imu.csv"\nframe = "FRD"\nsampling = "average"\n'
                   'columns = { dtheta = ["dthx", "dthy", "dthz"], dv = ["dvx", "dvy", "dvz"], dt = "dt" }\n'
                   'units = { dtheta = "rad", dv = "m/s" }\ntime = { column = "sow", base = "gps_sow" }\n',
    }[imu]
    gps_time = {"rates": tt, "raw": 'time = { column = "t", base = "relative", offset = -0.125 }',
                "incr-week": f'time = {{ column = "t", base = "gps", offset = {WEEK * 604800 + SOW0} }}',
                "incr-dt": 'time = { column = "t", base = "gps_sow", offset = 403575.25 }'}[imu]
    truth_cols = {"euler": 'euler = ["roll", "pitch", "yaw"] }\nunits = { euler = "deg" }',
                  "quat": 'quat = ["qx", "qy", "qz", "qw"] }\nquat_order = "xyzw"'}[truth]
    text = (f'version = 1\nname = "generated"\n{imu_tab}\n'
            f'[gps]\nfile = "gps.csv"\nframe = "NED"\ncolumns = {{ lat = "lat", lon = "lon", h = "h", '
            f'vel = ["vn", "ve", "vd"] }}\n{gps_time}\n\n'
            f'[mag]\nfile = "mag.csv"\nframe = "FRD"\ncolumns = {{ field = ["mx", "my", "mz"] }}\n'
            f'units = {{ field = "nT" }}\n{gps_time}\n\n'
            f'[truth]\nfile = "truth.csv"\nframe = "ENU"\ncolumns = {{ lat = "lat", lon = "lon", h = "h", '
            f'vel = ["ve", "vn", "vu"], {truth_cols}\n{gps_time}\n{extra}')
    p = d / "m.toml"
    p.write_text(text)
    return p


CASES = [("rates", "euler", {}), ("raw", "quat", {}), ("incr-week", "euler", {}), ("incr-dt", "quat", {})]


@pytest.mark.parametrize("imu,truth,kw", CASES, ids=[c[0] for c in CASES])
def test_mapped_streamed_is_the_whole_read(gen_log, tmp_path, small_blocks, imu, truth, kw):  # noqa: F811
    d = _files(gen_log, tmp_path / imu, imu, **kw)
    mp = _mapping(d, imu, truth)
    src, log = _compare(d, mapping=str(mp))
    assert len(log.imu.t) == len(gen_log.imu.t) and log.truth is not None and len(log.truth.t)
    if imu.startswith("incr"):
        assert log.imu.dtheta is not None
    # and the mapping itself as LOG (its files relative to it)
    _compare(mp, (1000,), mapping=str(mp))


def test_mapped_large_blocks_and_imu_frame_option(gen_log, tmp_path):  # noqa: F811
    d = _files(gen_log, tmp_path / "r", "rates")
    mp = _mapping(d, "rates")
    _compare(d, (1 << 16,), mapping=str(mp))
    _compare(d, (5000,), mapping=str(mp), imu_frame="frd")


def test_mapped_rotation_is_row_by_row(gen_log, tmp_path, small_blocks):  # noqa: F811
    """The rotation of the rows (the drive's Groves misalignment) gives each row the same floats in
    any block (mapped._rotate, elementwise): a BLAS matrix product of the blocks does not."""
    from insgps_cli.io.mapped import _rotate

    rng = np.random.default_rng(3)
    a = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    x = rng.normal(size=(100_003, 3)) * 0.0174
    whole = _rotate(x, a)
    ranges = [(0, 7), (5, 1000), (1000, 66536), (99_990, 100_003)] + [(k, k + 1) for k in range(0, 100_003, 997)]
    for lo, hi in ranges:      # one row: numpy's matrix-vector product rounds some rows otherwise
        assert np.array_equal(_rotate(np.ascontiguousarray(x[lo:hi]), a), whole[lo:hi])
    assert np.allclose(whole, x @ a.T, rtol=0, atol=1e-15)


def _tag(path, start_s: float, last_tick_ms: int):
    hdr = b"TIMETAG RTKLIB demo5".ljust(60, b" ")
    body = struct.pack("<IId", 0, int(start_s), start_s - int(start_s)) + struct.pack("<II", 0, 0) + \
        struct.pack("<II", last_tick_ms, 100)
    Path(path).write_bytes(hdr + body)


def _k_line(rows, k, fn):
    rows = list(rows)
    rows[k] = fn(rows[k])
    return rows


ODD = {
    # (imu layout, rows edit of imu, mapping extra / edit, what the whole read says: None = a log)
    "comment-in-data": ("incr-week", lambda r: _k_line(r, 2500, lambda s: "# a note: " + s), None),
    "empty-field": ("rates", lambda r: _k_line(r, 2500, lambda s: ",".join(s.split(",")[:2] + [""] + s.split(",")[3:])),
                    None),
    "nan-value": ("rates", lambda r: _k_line(r, 2500, lambda s: s.replace(s.split(",")[3], "nan", 1)), None),
    "duplicate-stamp": ("rates", lambda r: _k_line(r, 2501, lambda s: r[2500].split(",")[0] + s[s.index(","):]), None),
    "backwards": ("rates", lambda r: r[:2500] + [r[2501], r[2500]] + r[2502:], "line"),
    "word": ("rates", lambda r: _k_line(r, 2500, lambda s: s.replace(",", ",abc", 1)), "line"),
    "blank-inside-field": ("rates", lambda r: _k_line(r, 2500, lambda s: s[:1] + " " + s[1:]), "line"),  # "2 5.0"
    "ragged": ("rates", lambda r: _k_line(r, 2500, lambda s: s.rsplit(",", 1)[0]), "line"),
    "text-column": ("rates", lambda r: [s + ",abc" for s in r], None),
    "sow-rollover": ("incr-dt", None, None),
    "tag-repeated-tick": ("raw", lambda r: _k_line(r, 2501, lambda s: " ".join(s.split(" ")[:6] + [r[2500].split(" ")[6]])),
                          "line"),
    # [mag] in the IMU's file on its own time column, with a duplicate stamp (the whole read's warning names the line)
    "shared-mag-duplicate-stamp": ("rates", lambda r: [s + "," + (r[2500] if k == 2501 else s).split(",")[0] for k, s in enumerate(r)],
                                   None),
    "tag-last-line-word": ("raw", lambda r: r[:-1] + [r[-1] + " end"], None),
    "mag-own-layout": ("rates", None, None),
    "bad-row-dropped": ("rates", lambda r: _k_line(r, 2500, lambda s: s.replace(",", ",abc", 1)), None),
}


@pytest.mark.parametrize("how", list(ODD))
def test_mapped_odd_files_fall_back(gen_log, tmp_path, small_blocks, how):  # noqa: F811
    imu, edit, says = ODD[how]
    d = tmp_path / how
    if how in ("text-column", "shared-mag-duplicate-stamp"):
        _files(gen_log, d, imu, imu_edit=edit)
        p = d / "imu.csv"
        lines = p.read_text().split("\n")
        lines[0] += ",label" if how == "text-column" else ",tm"
        p.write_text("\n".join(lines))
    else:
        _files(gen_log, d, imu, imu_edit=edit)
    mp = _mapping(d, imu)
    text = mp.read_text()
    if how == "sow-rollover":       # the week ends in the record: 604799.x -> 0.x
        p = d / "imu.csv"
        lines = p.read_text().split("\n")
        out = [lines[0]]
        for ln in lines[1:]:
            if ln:
                f = ln.split(",")
                v = 604_780.0 + (float(f[0]) - SOW0)
                f[0] = repr(v - 604_800.0 if v >= 604_800.0 else v)
                ln = ",".join(f)
            out.append(ln)
        p.write_text("\n".join(out))
        text = text.replace("offset = 403575.25", "offset = 604780.0")
    elif how.startswith("tag-"):
        text = _tag_time(gen_log, d, text)
    elif how == "shared-mag-duplicate-stamp":
        text = _mag_in_imu_file(text).replace('[mag]\n', '[mag]\ntime = { column = "tm", base = "relative" }\n')
    elif how == "mag-own-layout":    # the IMU's file named by [mag] itself, with a layout of its own
        text = _mag_in_imu_file(text).replace('[mag]\n', '[mag]\nfile = "imu.csv"\ncomment = "%"\n'
                                              'time = { column = "t", base = "relative" }\n')
    elif how == "bad-row-dropped":
        text = text.replace('[imu]\n', '[imu]\non_bad_row = "drop"\n', 1)
    mp.write_text(text)
    opened = []
    real = source_text._scan_mapped

    def spy(*a):
        opened.append(1)
        return real(*a)

    import unittest.mock as um
    with um.patch.object(source_text, "_scan_mapped", spy):
        out = _falls_back(d, mapping=str(mp))
    assert opened                          # the streamed read was tried, and gave way to the whole read
    if says == "line":
        assert isinstance(out, str) and ("imu.csv" in out or "imu.txt" in out) and "line 25" in out, out
    else:
        assert isinstance(out, list), out
    if how in ("empty-field", "nan-value", "bad-row-dropped"):
        assert any("line 2502" in w for w in out), out       # the whole read's warning names the line
    if how in ("duplicate-stamp", "shared-mag-duplicate-stamp"):
        assert any("line 2503" in w for w in out), out


def _tag_time(log, d: Path, text: str, last_ms=None, trailing=b"") -> str:
    """The "raw" layout's IMU ticks [ms] spread over an RTKLIB .tag file's span (its GPS and truth on
    GPST), as the rtklibexplorer logs are read (formats/examples/rtklibexplorer-*.toml)."""
    _tag(d / "imu.txt.tag", 1_751_996_000.5, int(round(log.imu.t[-1] * 1000)) if last_ms is None else last_ms)
    if trailing:
        with open(d / "imu.txt.tag", "ab") as f:
            f.write(trailing)
    text = text.replace('time = { column = 6, unit = "ms", base = "relative", offset = -0.125 }',
                        'time = { column = 6, unit = "ms", base = "rtklib_tag", offset = -0.125 }')
    return text.replace('time = { column = "t", base = "relative", offset = -0.125 }',
                        'time = { column = "t", base = "gpst_1970", offset = 1751996000.375 }')


def _mag_in_imu_file(text: str) -> str:
    """[mag] without a file of its own: the IMU's file (its gyro columns as the field), layout and time."""
    text = text.replace('[mag]\nfile = "mag.csv"', '[mag]')
    text = text.replace('columns = { field = ["mx", "my", "mz"] }', 'columns = { field = ["wx", "wy", "wz"] }')
    return text.replace('units = { field = "nT" }\ntime = { column = "t", base = "relative" }', 'units = { field = "T" }')


@pytest.fixture(scope="module")
def short_log():
    """14 s circle at 100 Hz with a 50 Hz magnetometer (long enough for _compare's 10 s head)."""
    from insgps_cli.sim import gnss, sensors
    from insgps_cli.sim.generate import generate
    from insgps_cli.sim.trajectory import scenario

    return generate(scenario("circle", duration=14.0), imu_rate=100.0, imu_spec=sensors.get_preset("tactical"),
                    preset_name="tactical", gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic",
                    mag_spec=gnss.MagSpec(rate=50.0, noise=(1e-7,) * 3), seed=12)


def _vn_like(log, d: Path) -> Path:
    """A VN-310E-like file (instinct-vn310e.toml): GPS week + seconds of week, increments over a dt
    column, the magnetometer in the same file ("nan" on the rows between its samples: dropped), a
    header with [unit] suffixes and columns nobody reads."""
    t, imu_ = log.imu.t, log.imu
    dt = np.diff(t, prepend=t[0] - imu_.dt_nominal)
    k = np.searchsorted(log.mag.t, t)
    hit = (k < len(log.mag.t)) & (np.abs(log.mag.t[np.minimum(k, len(log.mag.t) - 1)] - t) < 1e-9)
    fld = np.full((len(t), 3), np.nan)
    fld[hit] = log.mag.field[k[hit]] * 1e4
    _table(d / "imu.csv", [t, np.full(len(t), WEEK), SOW0 + t, dt, *_split(imu_.gyro * dt[:, None] / D2R),
                           *_split(imu_.accel * dt[:, None]), *_split(fld), np.full(len(t), 34.86)],
           header=["Time [s]", "Time::GpsWeek", "GpsTow [s]", "IMU::DeltaTime [s]", "IMU::DeltaTheta::X [deg]",
                   "IMU::DeltaTheta::Y [deg]", "IMU::DeltaTheta::Z [deg]", "IMU::DeltaVel::X [m/s]",
                   "IMU::DeltaVel::Y [m/s]", "IMU::DeltaVel::Z [m/s]", "IMU::Mag::X [Gauss]", "IMU::Mag::Y [Gauss]",
                   "IMU::Mag::Z [Gauss]", "IMU::Temp [Celsius]"])
    g = log.gps
    _table(d / "gps.csv", [np.full(len(g.t), WEEK), SOW0 + g.t, g.lat / D2R, g.lon / D2R, g.h, *_split(g.vel)],
           header=["week", "sow", "lat", "lon", "h", "vn", "ve", "vd"])
    text = ('version = 1\n[imu]\nfile = "imu.csv"\nheader = true\nframe = "FRD"\n'
            'columns = { dtheta = ["IMU::DeltaTheta::X", "IMU::DeltaTheta::Y", "IMU::DeltaTheta::Z"], '
            'dv = ["IMU::DeltaVel::X [m/s]", "IMU::DeltaVel::Y [m/s]", "IMU::DeltaVel::Z [m/s]"], '
            'dt = "IMU::DeltaTime [s]" }\nunits = { dtheta = "deg", dv = "m/s", dt = "s" }\n'
            'time = { column = "GpsTow [s]", week = "Time::GpsWeek", base = "gps" }\n'
            '[mag]\ncolumns = { field = ["IMU::Mag::X [Gauss]", "IMU::Mag::Y [Gauss]", "IMU::Mag::Z [Gauss]"] }\n'
            'units = { field = "gauss" }\n'
            '[gps]\nfile = "gps.csv"\nframe = "NED"\ncolumns = { lat = "lat", lon = "lon", h = "h", '
            'vel = ["vn", "ve", "vd"] }\ntime = { column = "sow", week = "week", base = "gps" }\n')
    (d / "m.toml").write_text(text)
    return d / "m.toml"


def _streamed_case(log, d: Path, how: str) -> Path:
    """The layouts that were read whole before: a .tag time (rates, increments without dt, a span
    that warns, a cut tag record), other delimiters, a magnetometer in the IMU's file."""
    if how == "vn-like":
        d.mkdir(parents=True)
        return _vn_like(log, d)
    imu = {"tag": "raw", "tag-warn": "raw", "tag-incr": "incr-week", "vn-like": None}.get(how, "rates")
    _files(log, d, imu)
    mp = _mapping(d, imu)
    text = mp.read_text()
    if how in ("tag", "tag-warn"):        # -warn: the tag's span 2 % off the ticks', a cut record at its end
        text = _tag_time(log, d, text, *((int(round(log.imu.t[-1] * 1020)), b"\x01\x02\x03") if how == "tag-warn"
                                         else ()))
    elif how == "tag-incr":              # increments with their intervals from the scaled ticks
        p = d / "imu.csv"
        lines = p.read_text().split("\n")
        out = []
        for ln in lines:
            f = ln.split(",")
            if len(f) == 8 and not ln.startswith("week"):
                f[1] = repr(round((float(f[1]) - SOW0) * 1000.0, 3))
                ln = ",".join(f)
            out.append(ln)
        p.write_text("\n".join(out))
        _tag(d / "imu.csv.tag", 1_751_996_000.5, int(round(log.imu.t[-1] * 1000)))
        text = text.replace('time = { column = "sow", week = "week", base = "gps" }',
                            'time = { column = "sow", unit = "ms", base = "rtklib_tag" }')
        text = text.replace(f'time = {{ column = "t", base = "gps", offset = {WEEK * 604800 + SOW0} }}',
                            'time = { column = "t", base = "gpst_1970", offset = 1751996000.5 }')
    elif how in ("semicolon", "tab", "pipe"):
        sep = {"semicolon": ";", "tab": "\t", "pipe": "|"}[how]
        for name in ("imu.csv", "truth.csv"):
            p = d / name
            p.write_text(p.read_text().replace(",", sep))
        text = text.replace('[imu]\n', f'[imu]\ndelimiter = "{sep!s}"\n'.replace("\t", "\\t"), 1)
        text = text.replace('[truth]\n', f'[truth]\ndelimiter = "{sep!s}"\n'.replace("\t", "\\t"), 1)
    elif how == "mag-in-imu-file":
        text = _mag_in_imu_file(text)
    mp.write_text(text)
    return mp


STREAMED = ["tag", "tag-warn", "tag-incr", "semicolon", "tab", "pipe", "mag-in-imu-file", "vn-like"]


@pytest.mark.parametrize("how", STREAMED)
@pytest.mark.parametrize("block", [1, 7, 333, 40_000])
def test_mapped_tag_delimiters_shared_file_stream(short_log, tmp_path, monkeypatch, how, block):
    """Read in blocks (of 1 byte: every line its own block; 7 and 333: block ends inside a line) ==
    the whole read: rows, stamps, metadata, warnings (the .tag file's in the whole read's order)."""
    monkeypatch.setattr(tc, "BLOCK_BYTES", block)
    monkeypatch.setattr(TextSource, "CHECK_ROWS", 1000)
    mp = _streamed_case(short_log, tmp_path / how, how)
    src, log = _compare(mp.parent, (250, 1000), mapping=str(mp))
    assert len(log.imu.t) == len(short_log.imu.t)
    if how.startswith("tag"):
        assert "RTKLIB .tag" in str(log.meta["streams"])
    if how == "tag-warn":
        w = []
        open_source(mp.parent, {"mapping": str(mp)}, w.append).close()
        assert [x for x in w if "trailing bytes" in x or "differ by a factor 1.020" in x] == w[:2], w
    if how in ("mag-in-imu-file", "vn-like"):
        assert log.mag is not None and len(log.mag.t) == (len(short_log.mag.t) if how == "vn-like" else len(log.imu.t))
        assert src.mag is not None


def test_mapped_tag_time_tail_in_doubt_reads_whole(short_log, tmp_path, monkeypatch):
    """The last tick read from the tail is checked against the last block's: when they differ (here a
    tail parse made wrong on purpose) the log is read whole, with the whole read's rows."""
    monkeypatch.setattr(tc, "BLOCK_BYTES", 333)
    mp = _streamed_case(short_log, tmp_path / "tag", "tag")
    real = source_text._last_row
    monkeypatch.setattr(source_text, "_last_row", lambda *a: real(*a) + 1.0)
    assert isinstance(_falls_back(mp.parent, mapping=str(mp)), list)


def test_mapped_tag_time_is_the_authors_conversion(short_log, tmp_path):
    """The streamed .tag time against the rtklibexplorer author's own formula (convert_imu_file.py,
    data README): ts = start + (t_ms - t_ms[0]) (end - start) / (t_ms[-1] - t_ms[0]), plus the offset."""
    mp = _streamed_case(short_log, tmp_path / "tag", "tag")
    src = open_source(mp.parent, {"mapping": str(mp)}, lambda w: None)
    try:
        assert isinstance(src, TextSource)
        ms = short_log.imu.t * 1000.0
        last = int(round(short_log.imu.t[-1] * 1000))
        ts = (ms - ms[0]) * (last / 1000.0) / (ms[-1] - ms[0]) - 0.125
        t = np.asarray(src.imu_rows(0, len(ms)).t)
        assert np.allclose(t, ts - ts[0], rtol=0, atol=1e-9)
        start_gpst = 1_751_996_000.5 - 315_964_800           # GPST seconds since the GPS epoch
        assert abs(src.t0_ns / 1e9 - (start_gpst - 0.125)) < 1e-6
    finally:
        src.close()


def test_mapped_config_error_is_the_whole_reads(gen_log, tmp_path):  # noqa: F811
    d = _files(gen_log, tmp_path / "c", "rates")
    mp = _mapping(d, "rates")
    mp.write_text(mp.read_text().replace('gyro = ["wx", "wy", "wz"]', 'gyro = ["wx", "wy", "wq"]'))
    with pytest.raises(ConfigError) as e1:
        open_source(d, {"mapping": str(mp)}, lambda w: None)
    import os
    os.environ["INSGPS_READ_WHOLE"] = "1"
    try:
        with pytest.raises(ConfigError) as e2:
            open_source(d, {"mapping": str(mp)}, lambda w: None)
    finally:
        del os.environ["INSGPS_READ_WHOLE"]
    assert str(e1.value) == str(e2.value) and "wq" in str(e1.value)


def test_mapped_validation_error_is_the_whole_reads(gen_log, tmp_path, small_blocks):  # noqa: F811
    """accel in g read as m/s^2: the validation's accel-units error, the same line both ways."""
    d = _files(gen_log, tmp_path / "u", "rates")
    mp = _mapping(d, "rates")
    mp.write_text(mp.read_text().replace('accel = "m/s^2"', 'accel = "mg"'))
    with pytest.raises(LogError) as e:
        open_source(d, {"mapping": str(mp)}, lambda w: None)
    assert str(e.value) == _whole_error(d, mapping=str(mp))


# ---------------------------------------------------------------------------------------- replay
def test_replay_mapped_streamed_is_the_whole_reads(gen_log, tmp_path, monkeypatch):  # noqa: F811
    from test_source import _replay

    monkeypatch.setattr(chunks_mod, "CHUNK_ROWS", 1000)
    monkeypatch.setattr(source_mod, "HEAD_S", 15.0)
    monkeypatch.setattr(tc, "BLOCK_BYTES", 50_000)
    d = _files(gen_log, tmp_path / "log", "raw")
    mp = _mapping(d, "raw", "quat")
    opened = []
    real = source_text.TextSource.open.__func__

    def spy(cls, *a, **k):
        src = real(cls, *a, **k)
        opened.append(type(src[0]))
        return src

    monkeypatch.setattr(source_text.TextSource, "open", classmethod(spy))
    kw = {"names": ["ins", "ekf-closed"], "read": {"mapping": str(mp)}}
    a = _replay(d, tmp_path / "a", False, monkeypatch, **kw)
    assert opened == [TextSource]
    b = _replay(d, tmp_path / "b", True, monkeypatch, **kw)
    assert_same_replay(a, b)
    assert MemorySource is not None


# ---------------------------------------------------------------------------------------- damaged corpus
def same_as_whole(path, rows=(700,), **kw):
    """open_source == load_checked_log (the whole read): the same one-line error, or the same warnings
    and chunks (IMU, GPS, magnetometer, truth bit for bit). Returns the source's class name or the error."""
    from insgps_cli.chunks import iter_chunks
    from insgps_cli.pipeline import load_checked_log
    from test_source import _same

    w1, w2 = [], []
    err1 = err2 = None
    src = log = None
    try:
        src = open_source(path, kw, w1.append)
    except LogError as e:
        err1 = str(e)
    try:
        log = load_checked_log(path, kw, w2.append)
    except LogError as e:
        err2 = str(e)
    try:
        assert err1 == err2, (err1, err2)
        if err1 is not None:
            assert "\n" not in err1
            return err1
        assert w1 == w2 and src.meta == log.meta and src.t0_ns == log.t0_ns
        for r in rows:
            for (c1, t1), (c2, t2) in zip(src.chunks(r), iter_chunks(log, r), strict=True):
                _same(c1.imu, c2.imu, "imu")
                _same(c1.gps, c2.gps, "gps")
                _same(c1.mag, c2.mag, "mag")
                _same(t1, t2, "truth")
        return type(src).__name__
    finally:
        if src is not None:
            src.close()


def damaged_logs(log):
    """(name, damaged Log) of tests/damaged.py's damages (what a reader sees in a mis-declared or
    damaged file), the gap moved into this 40 s log."""
    import damaged as D

    out = [("accel-g", D.dmg_accel_g(log)), ("gyro-deg", D.dmg_gyro_deg(log)), ("flu", D.dmg_flu(log)),
           ("latlon-swapped", D.dmg_swapped(log)), ("latlon-radians", D.dmg_radians(log)),
           ("imu-ms", D.dmg_imu_ms(log)), ("impossible", D.dmg_impossible(log)),
           ("gap", D.dmg_gap(log, start=12.0, length=5.0))]
    out += [(f"cov-{h}", D.dmg_cov(log, h)) for h in ("zero", "negative", "not-pd")]
    out += [(f"quat-{h}", D.dmg_quat(log, h)) for h in ("zero", "vary", "scaled")]
    return out


@pytest.fixture(scope="module")
def damaged(gen_log):  # noqa: F811
    return damaged_logs(gen_log)


def test_damaged_mapped_logs_streamed_are_the_whole_read(damaged, tmp_path, small_blocks):
    """tests/damaged.py's mapped logs (write_mapped: header CSV, sigmas, truth quaternions) with each
    damage: the streamed read gives what the whole read gives (the error, or the warnings and chunks)."""
    import damaged as D

    kinds = {}
    for name, lg in damaged:
        mp = D.write_mapped(lg, tmp_path / name)
        kinds[name] = same_as_whole(mp.parent, mapping=str(mp))
    streamed = [k for k, v in kinds.items() if v == "TextSource"]
    assert len(streamed) >= 5, kinds            # (the others: the whole read's validation error, or read whole)
