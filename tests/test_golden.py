"""Golden-file tests: fixture logs made by our own command, their replay summaries and decoded
recording series (compare decoded values, never .rrd bytes: those are not deterministic).
Regenerate on purpose with `python tests/make_goldens.py`."""

from __future__ import annotations

import filecmp
import json

import numpy as np
import pytest
from click.testing import CliRunner

from goldens import ATOL, CASES, GOLDEN, RTOL, log_path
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
    """Our generator is deterministic: the same command rebuilds the committed fixture byte for byte."""
    gen_args, _ = CASES[name]
    fx = log_path(name)
    out = tmp_path / fx.name
    _run(["generate", *gen_args, "-o", str(out)])
    if fx.is_dir():
        cmp = filecmp.dircmp(fx, out)
        assert not cmp.left_only and not cmp.right_only
        for f in cmp.common_files:
            assert filecmp.cmp(fx / f, out / f, shallow=False), f
    else:
        assert fx.read_bytes() == out.read_bytes()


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
