"""numba's cache is keyed on every source a compiled kernel depends on (insgps_cli/_jit.py).

A copy of the package in a temporary folder, its own NUMBA_CACHE_DIR, and a kernel run in fresh
processes: loaded from the cache when nothing changed, compiled again (with the new numbers) after
an edit of earth.py, a module the kernel's own file does not contain."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("numba")

import insgps_cli  # noqa: E402
from insgps_cli import _jit  # noqa: E402

PKG = Path(insgps_cli.__file__).resolve().parent

# one strapdown step (the compiled loop of mechanization.mechanize, whose kernels live in
# mechanization.py, earth.py and rotation.py) from a state at 40 deg N moving north; prints the new
# latitude (which goes through the meridian radius of earth.py) and the dispatcher's cache counts
PROGRAM = r"""
import json, numpy as np
from insgps_cli import mechanization as m
out = m.mechanize([0.7, 0.1, 100.0, 10.0, 5.0, 0.0, 1.0, 0.0, 0.0, 0.0], np.array([0.01]),
                  dtheta=np.zeros((1, 3)), dv=np.array([[0.0, 0.0, -0.098]]))
st = m._mechanize.stats
print(json.dumps({"lat": float(out[0, 0]), "hits": sum(st.cache_hits.values()), "misses": sum(st.cache_misses.values())}))
"""

RADIUS = "return A * (1.0 - E2) / (w * sw), A / sw"


def _run(root, cache):
    env = {**os.environ, "PYTHONPATH": str(root), "NUMBA_CACHE_DIR": str(cache)}
    env.pop("INSGPS_NO_JIT", None)
    p = subprocess.run([sys.executable, "-c", PROGRAM], capture_output=True, text=True, env=env, cwd=root,
                       timeout=900)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_edit_of_a_dependency_invalidates_the_cache(tmp_path):
    root = tmp_path / "src"
    shutil.copytree(PKG, root / "insgps_cli", ignore=shutil.ignore_patterns("__pycache__"))
    cache = tmp_path / "cache"
    first = _run(root, cache)
    assert first["misses"] == 1 and first["hits"] == 0              # compiled
    again = _run(root, cache)
    assert again == {**first, "hits": 1, "misses": 0}               # the cache is used when nothing changed
    earth = root / "insgps_cli" / "earth.py"
    src = earth.read_text()
    assert RADIUS in src
    earth.write_text(src.replace(RADIUS, "return A * (1.0 - E2) / (w * sw) * 1.01, A / sw"))   # R_M + 1 %
    edited = _run(root, cache)
    assert edited["misses"] == 1 and edited["hits"] == 0            # compiled again, not the old cache entry
    assert edited["lat"] != first["lat"]
    fresh = _run(root, tmp_path / "fresh-cache")                    # what an empty cache gives for the edit
    assert edited["lat"] == fresh["lat"]
    # the latitude increment scales with 1 / R_M
    ratio = (first["lat"] - 0.7) / (edited["lat"] - 0.7)
    assert ratio == pytest.approx(1.01, rel=1e-6)


def test_source_closure_follows_top_level_imports():
    files = {p.relative_to(PKG).as_posix() for p in _jit.source_closure(PKG / "estimators" / "_ekf_kernel.py")}
    assert {"earth.py", "rotation.py", "estimators/_ekf_kernel.py", "estimators/error_model.py",
            "estimators/__init__.py", "__init__.py"} <= files
    assert "cli.py" not in files                                    # not imported by the kernel
    d0 = _jit.sources_digest(PKG / "estimators" / "_ekf_kernel.py")
    assert d0 == _jit.sources_digest(PKG / "estimators" / "_ekf_kernel.py")
    assert d0 != _jit.sources_digest(PKG / "_metrics_kernel.py")
