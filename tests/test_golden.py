"""Golden-file tests: fixture logs made by our own command, their replay summaries and decoded
recording series (compare decoded values, never .rrd bytes: those are not deterministic).
Regenerate on purpose with `python tests/make_goldens.py`."""

from __future__ import annotations

import json
import shutil
import struct

import numpy as np
import pytest
from click.testing import CliRunner

from goldens import ATOL, CASES, GOLDEN, RTOL, compare_logs, log_path
from insgps_cli.cli import main
from make_goldens import golden_series

SKIP_KEYS = {"wall_time_s", "log", "insgps", "timing"}


def _run(args):
    r = CliRunner().invoke(main, args, catch_exceptions=False)
    assert r.exit_code == 0, r.output
    return r.output


def _compare(a, b, path="", angle=False):
    """Recursive comparison with tolerances; a = produced, b = golden."""
    if isinstance(b, dict):
        assert isinstance(a, dict), path
        assert set(a) - SKIP_KEYS == set(b) - SKIP_KEYS, f"{path}: keys {sorted(set(a) ^ set(b))}"
        for k in b:
            if k not in SKIP_KEYS:
                _compare(a[k], b[k], f"{path}.{k}", angle or "attitude" in k)
    elif isinstance(b, list):
        assert isinstance(a, list) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _compare(x, y, f"{path}[{i}]", angle)
    elif isinstance(b, float) and not isinstance(b, bool):
        assert isinstance(a, (int, float)), path
        d = a - b
        if angle:  # attitude values in degrees: compare wrapped
            d = (d + 180.0) % 360.0 - 180.0
        assert abs(d) <= ATOL + RTOL * abs(b), f"{path}: {a} != golden {b}"
    else:
        assert a == b, f"{path}: {a!r} != golden {b!r}"


@pytest.mark.parametrize("name", sorted(CASES))
def test_fixture_is_reproducible(name, tmp_path):
    """Our generator is deterministic: the same command rebuilds the committed fixture, every value
    equal up to the last bits a different numpy/libm build changes (goldens.LOG_RTOL)."""
    gen_args, _ = CASES[name]
    fx = log_path(name)
    out = tmp_path / fx.name
    _run(["generate", *gen_args, "-o", str(out)])
    compare_logs(out, fx)


def _copy_mcap(src, dst, edit):
    """Copy the MCAP ``src`` record by record to ``dst``; ``edit(i, topic, data)`` returns the
    payload to write for message i."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as f, open(dst, "wb") as g:
        r = make_reader(f)
        s = r.get_summary()
        h = r.get_header()
        w = Writer(g)
        w.start(h.profile, h.library)
        sid = {i: w.register_schema(x.name, x.encoding, x.data) for i, x in s.schemas.items()}
        cid = {i: w.register_channel(c.topic, c.message_encoding, sid[c.schema_id], c.metadata)
               for i, c in s.channels.items()}
        for m in r.iter_metadata():
            w.add_metadata(m.name, m.metadata)
        for i, (_, ch, m) in enumerate(r.iter_messages()):
            w.add_message(cid[ch.id], m.log_time, edit(i, ch.topic, m.data), m.publish_time, m.sequence)
        w.finish()


def test_fixture_comparison_sees_a_small_change_of_one_imu_sample(tmp_path):
    """The tolerance still catches a real change: one gyro value changed by 1e-9 of itself, in the
    CSV fixture and in an MCAP fixture (the double patched inside its CDR message), fails; an exact
    copy passes."""
    fx = log_path("figure8_consumer_csv")
    csv_copy = tmp_path / fx.name
    shutil.copytree(fx, csv_copy)
    lines = (fx / "imu.csv").read_text().splitlines(keepends=True)
    cells = lines[500].split(",")
    cells[2] = repr(float(cells[2]) * (1 + 1e-9))           # gyro_y of one sample
    lines[500] = ",".join(cells)
    (csv_copy / "imu.csv").write_text("".join(lines))
    with pytest.raises(AssertionError, match="imu.csv line 501 gyro_y"):
        compare_logs(csv_copy, fx)

    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    mc = log_path("circle_tactical")
    with open(mc, "rb") as f:
        it = make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=["/imu/data"])
        for _ in range(3000):
            _, _, m, msg = next(it)
    old = struct.pack("<d", msg.angular_velocity.x)
    new = struct.pack("<d", msg.angular_velocity.x * (1 + 1e-9))
    assert old != new and m.data.count(old) == 1

    def edit(i, topic, data):
        return data.replace(old, new) if data == m.data else data

    same, changed = tmp_path / "same.mcap", tmp_path / "changed.mcap"
    _copy_mcap(mc, same, lambda i, topic, data: data)
    _copy_mcap(mc, changed, edit)
    assert compare_logs(same, mc) == 0.0
    with pytest.raises(AssertionError, match=r"\(/imu/data\)\.angular_velocity\.x"):
        compare_logs(changed, mc)


def test_fixture_comparison_sees_another_seed(tmp_path):
    """The same command with another seed is not the fixture, also when the seed's metadata entry is
    set back (the values themselves differ)."""
    gen_args, _ = CASES["figure8_consumer_csv"]
    fx = log_path("figure8_consumer_csv")
    out = tmp_path / fx.name
    args = list(gen_args)
    args[args.index("--seed") + 1] = "4"
    _run(["generate", *args, "-o", str(out)])
    with pytest.raises(AssertionError, match="seed"):
        compare_logs(out, fx)
    meta = json.loads((out / "meta.json").read_text())
    meta_fx = json.loads((fx / "meta.json").read_text())
    (out / "meta.json").write_text(json.dumps(meta_fx, indent=2))     # only the data files differ now
    assert meta != meta_fx
    with pytest.raises(AssertionError, match=r"\.csv line \d+ "):
        compare_logs(out, fx)


@pytest.mark.parametrize("name", sorted(CASES))
def test_replay_matches_golden(name, tmp_path):
    _, rep_args = CASES[name]
    rrd = tmp_path / "run.rrd"
    sj = tmp_path / "summary.json"
    _run(["replay", str(log_path(name)), *rep_args, "-o", str(rrd), "--summary-json", str(sj)])
    got = json.loads(sj.read_text())
    want = json.loads((GOLDEN / f"{name}.summary.json").read_text())
    _compare(got, want)
    series = golden_series(rrd)
    gold = json.loads((GOLDEN / f"{name}.series.json").read_text())
    assert set(series) == set(gold)
    for ent, g in gold.items():
        np.testing.assert_array_equal(np.asarray(series[ent]["t_ns"]), np.asarray(g["t_ns"]), err_msg=ent)
        a, b = np.asarray(series[ent]["values"], float), np.asarray(g["values"], float)
        if "attitude" in ent:
            d = (a - b + 180.0) % 360.0 - 180.0
            np.testing.assert_allclose(d, 0.0, atol=1e-6, err_msg=ent)
        else:
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9, err_msg=ent)
