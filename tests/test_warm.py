"""The kernels the replay compiles beside the read of the log (pipeline._warm_kernels, on a 3-sample
log of its own) are the specialisations the replay then calls: after the warm-up a replay of a
generated MCAP log (ekf-closed + ins, the README's job) adds no signature to any compiled entry point.
One argument type that differs (a read-only array, another layout) would compile a second
specialisation and make the first run after an install slower instead of faster. Run in a fresh
process, so that no other test's calls have added signatures before."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

pytest.importorskip("numba")

PROGRAM = r"""
import json, sys
from click.testing import CliRunner
from insgps_cli import _metrics_kernel, cli, pipeline
from insgps_cli.estimators import _ekf_kernel

entries = {"run_chunk": _ekf_kernel.run_chunk,
           "error_rows": _metrics_kernel.error_rows}
sigs = lambda: {n: [str(s) for s in e.dispatcher().signatures] for n, e in entries.items()}
log = sys.argv[1]
r = CliRunner()
assert r.invoke(cli.main, ["generate", "circle", "--duration", "20", "-o", log]).exit_code == 0
pipeline._warm_kernels(["ekf-closed", "ins"])
warmed = sigs()
res = r.invoke(cli.main, ["replay", log, "--no-recording"])
assert res.exit_code == 0, res.output
print(json.dumps({"warmed": warmed, "after": sigs()}))
"""


def test_warm_up_compiles_what_the_replay_calls(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "INSGPS_NO_JIT"}
    p = subprocess.run([sys.executable, "-c", PROGRAM, str(tmp_path / "c.mcap")], capture_output=True, text=True,
                       env=env, cwd=tmp_path, timeout=1200)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert len(out["warmed"]["run_chunk"]) == 1 and all(out["warmed"].values()), out["warmed"]
    assert out["after"] == out["warmed"]
