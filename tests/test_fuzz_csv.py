"""Property tests of our own CSV folder reader (insgps_cli/io/csv_log.py): mutated lines and bytes
of imu.csv / gps.csv / mag.csv / truth.csv / meta.json give either a Log or an InsgpsError (a
one-line message for the CLI), never another exception; the load-time checks and the inspect
report on whatever was read likewise."""

from __future__ import annotations

import dataclasses
import json
import tempfile
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from insgps_cli.errors import InsgpsError
from insgps_cli.inspect import build_report
from insgps_cli.io import read_log
from insgps_cli.io.csv_log import log_to_tables
from insgps_cli.log import Log
from insgps_cli.sanity import check_log, run_checks
from insgps_cli.sim import gnss, sensors
from insgps_cli.sim.generate import generate
from insgps_cli.sim.trajectory import scenario

SETTINGS = settings(max_examples=120, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def _base_tables() -> dict[str, str]:
    log = generate(scenario("figure8", duration=4.0), imu_rate=20.0, imu_spec=sensors.get_preset("consumer"),
                   preset_name="consumer", gps_spec=gnss.get_gps_preset("realistic"), gps_preset="realistic",
                   mag_spec=dataclasses.replace(gnss.get_mag_preset("thesis"), rate=10.0), seed=2)
    return log_to_tables(log)


BASE = _base_tables()
FILES = sorted(BASE)
TOKENS = ["nan", "NaN", "inf", "-inf", "", " ", "abc", "1e999", "-1e999", "0x10", "1_0", "1e-400", "--1", "1,2",
          "\x00", "é", "\ufeff", "9" * 400, "1e308", "-0", "+5", ".", "e5", "True", "null", "\"1\""]
JSON_VALUES = st.recursive(st.none() | st.booleans() | st.integers(-10 ** 30, 10 ** 30)
                           | st.floats(allow_nan=False) | st.text(max_size=8),
                           lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner, max_size=3),
                           max_leaves=6)


def _consume(folder: Path) -> None:
    """The property: read + checks + report raise nothing but InsgpsError."""
    try:
        log = read_log(folder)
    except InsgpsError as e:
        assert str(e) and "\n" not in str(e)
        return
    assert isinstance(log, Log)
    build_report(folder, log, run_checks(log, folder))
    try:
        clean, warnings = check_log(log, folder)
    except InsgpsError as e:
        assert str(e) and "\n" not in str(e)
        return
    assert all(isinstance(w, str) for w in warnings)
    assert len(clean.imu.t) >= 2


def _write_and_consume(files: dict[str, bytes]) -> None:
    with tempfile.TemporaryDirectory() as d:
        folder = Path(d) / "log"
        folder.mkdir()
        for name, data in files.items():
            if data is not None:
                (folder / name).write_bytes(data)
        _consume(folder)


def _files() -> dict[str, bytes]:
    return {k: v.encode() for k, v in BASE.items()}


# ------------------------------------------------------------------------------------------------
@st.composite
def line_mutation(draw):
    name = draw(st.sampled_from(FILES))
    lines = BASE[name].splitlines()
    kind = draw(st.sampled_from(["field", "junk", "delete", "duplicate", "swap_cols", "drop_header", "swap_lines",
                                 "extra_col", "short_row"]))
    i = draw(st.integers(0, len(lines) - 1))
    if kind == "field":
        f = lines[i].split(",")
        j = draw(st.integers(0, len(f) - 1))
        f[j] = draw(st.sampled_from(TOKENS) | st.text(max_size=6))
        lines[i] = ",".join(f)
    elif kind == "junk":
        lines[i] = draw(st.text(max_size=40))
    elif kind == "delete":
        k = draw(st.integers(1, 5))
        del lines[i:i + k]
    elif kind == "duplicate":
        lines.insert(i, lines[i])
    elif kind == "swap_cols":
        rows = [ln.split(",") for ln in lines]
        n = min(len(r) for r in rows)
        a, b = draw(st.integers(0, n - 1)), draw(st.integers(0, n - 1))
        only_data = draw(st.booleans())
        for r in rows[1 if only_data else 0:]:
            r[a], r[b] = r[b], r[a]
        lines = [",".join(r) for r in rows]
    elif kind == "drop_header":
        lines = lines[1:]
    elif kind == "swap_lines":
        j = draw(st.integers(0, len(lines) - 1))
        lines[i], lines[j] = lines[j], lines[i]
    elif kind == "extra_col":
        lines[i] += "," + draw(st.sampled_from(TOKENS))
    elif kind == "short_row":
        lines[i] = ",".join(lines[i].split(",")[:-1])
    files = _files()
    files[name] = ("\n".join(lines) + draw(st.sampled_from(["\n", "", "\r\n"]))).encode("utf-8", "surrogatepass")
    return files


@st.composite
def byte_mutation(draw):
    name = draw(st.sampled_from(FILES))
    data = bytearray(BASE[name].encode())
    kind = draw(st.sampled_from(["truncate", "insert", "overwrite", "empty", "remove"]))
    pos = draw(st.integers(0, len(data)))
    if kind == "truncate":
        data = data[:pos]
    elif kind == "insert":
        data[pos:pos] = draw(st.binary(min_size=1, max_size=16))
    elif kind == "overwrite":
        junk = draw(st.binary(min_size=1, max_size=16))
        data[pos:pos + len(junk)] = junk
    elif kind == "empty":
        data = bytearray()
    files = _files()
    files[name] = None if kind == "remove" else bytes(data)
    return files


@st.composite
def meta_mutation(draw):
    meta = json.loads(BASE["meta.json"])
    keys = ["t0_ns", "time_base", "imu_sampling", "meta", "format", "version"]
    for _ in range(draw(st.integers(1, 3))):
        k = draw(st.sampled_from(keys))
        if draw(st.booleans()):
            meta.pop(k, None)
        else:
            meta[k] = draw(JSON_VALUES | st.sampled_from(["unix", "gps", "gps_sow", "relative", "average",
                                                          "instantaneous", 10 ** 19, -5, 1e30]))
    if draw(st.booleans()):       # the inner meta: conversions / warnings / streams of any shape
        inner = meta.get("meta") if isinstance(meta.get("meta"), dict) else {}
        inner[draw(st.sampled_from(["conversions", "warnings", "streams", "seed", "lever_arm"]))] = draw(JSON_VALUES)
        meta["meta"] = inner
    files = _files()
    files["meta.json"] = json.dumps(meta).encode()
    return files


@SETTINGS
@given(line_mutation())
def test_mutated_lines(files):
    _write_and_consume(files)


@SETTINGS
@given(byte_mutation())
def test_mutated_bytes(files):
    _write_and_consume(files)


@SETTINGS
@given(meta_mutation())
def test_mutated_meta(files):
    _write_and_consume(files)


def test_base_folder_reads_clean():
    files = _files()
    with tempfile.TemporaryDirectory() as d:
        folder = Path(d) / "log"
        folder.mkdir()
        for name, data in files.items():
            (folder / name).write_bytes(data)
        log = read_log(folder)
        clean, warnings = check_log(log, folder)
        assert warnings == [] and len(clean.imu.t) == 81
        assert log.meta["format"] == "csv" and [s["source"] for s in log.meta["streams"]] == \
            ["imu.csv", "gps.csv", "mag.csv", "truth.csv"]
