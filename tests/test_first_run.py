"""The first run after an install compiles the numba kernels (tens of seconds, more under load):
replay says so in one line on stderr, only when numba's cache missed. The mechanism is checked with
a small cached kernel of its own in fresh processes (a cold compile of the real kernels takes
30-200 s: bench/bench_coldstart.py measures it); the replay's wiring with a stand-in compile."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from click.testing import CliRunner

from insgps_cli.estimators import ekf

pytest.importorskip("numba")

_KERNEL = '''
from numba import njit

@njit(cache=True)
def inner(x):
    return x + 1.0

@njit(cache=True)
def outer(x):
    return inner(x) * 2.0
'''

_PROBE = '''
import sys
sys.path.insert(0, sys.argv[1])
from insgps_cli.estimators.ekf import on_first_compile
on_first_compile(lambda: print("COMPILING", flush=True))
import probe_kernel
print(probe_kernel.outer(2.0), probe_kernel.inner(5.0))
'''


def _probe(mod_dir, cache, **env):
    e = {k: v for k, v in os.environ.items() if k != "INSGPS_NO_JIT"}
    e.update(NUMBA_CACHE_DIR=str(cache), **env)
    r = subprocess.run([sys.executable, "-c", _PROBE, str(mod_dir)], capture_output=True, text=True, env=e)
    assert r.returncode == 0, r.stderr
    return r.stdout.splitlines()


def test_one_notice_on_a_cache_miss_none_when_loaded_from_the_cache(tmp_path):
    (tmp_path / "probe_kernel.py").write_text(_KERNEL)
    cache = tmp_path / "cache"
    assert _probe(tmp_path, cache) == ["COMPILING", "6.0 6.0"]          # two functions compiled, one line
    assert _probe(tmp_path, cache) == ["6.0 6.0"]                       # both loaded from the cache
    (tmp_path / "probe_kernel.py").write_text(_KERNEL.replace("* 2.0", "* 3.0"))
    assert _probe(tmp_path, cache) == ["COMPILING", "9.0 6.0"]          # a changed kernel compiles again
    assert _probe(tmp_path, cache, INSGPS_NO_JIT="1") == ["9.0 6.0"]    # no kernels of ours: nothing said


def test_replay_says_it_in_one_stderr_line(tmp_path, monkeypatch):
    from insgps_cli import cli

    log = tmp_path / "c.mcap"
    r = CliRunner()
    assert r.invoke(cli.main, ["generate", "circle", "--duration", "5", "-o", str(log)]).exit_code == 0

    def compile_now(callback):               # stands in for numba missing its cache at once
        callback()

    for fake, said in ((compile_now, 1), (lambda callback: None, 0)):
        monkeypatch.setattr(ekf, "on_first_compile", fake)
        res = r.invoke(cli.main, ["replay", str(log), "-e", "ins", "--no-recording"])
        assert res.exit_code == 0, res.output
        assert res.stderr.splitlines().count(cli.COMPILE_NOTICE) == said, res.stderr
        assert cli.COMPILE_NOTICE not in res.stdout
