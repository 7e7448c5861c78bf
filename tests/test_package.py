"""The built wheel is a complete package: every subpackage, every file of formats/ (the specs the code
loads at run time, their docs and the mapping examples) ships inside it as insgps_cli.formats, and the
code run from the unpacked wheel outside the checkout finds its specs through importlib.resources
(not the checkout's formats/) and writes a log with them."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from insgps_cli.io import formats as F

ROOT = Path(__file__).resolve().parents[1]


def _tree_files(d: Path) -> set[str]:
    return {p.relative_to(d).as_posix() for p in d.rglob("*")
            if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".pyc"}


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    """The wheel built (without network: the test extras carry setuptools) from a copy of the sources."""
    from importlib.metadata import version

    have = version("setuptools")
    if int(have.split(".")[0]) < 77:
        pytest.skip(f"setuptools {have} here, the build needs >= 77: reinstall the test extras (pip install -e '.[test]')")
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    src.mkdir()
    for f in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / f, src / f)
    for d in ("insgps_cli", "formats"):
        shutil.copytree(ROOT / d, src / d, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "--no-build-isolation",
                        "--no-index", "-v", "-w", str(tmp / "dist")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    (whl,) = (tmp / "dist").glob("insgps-*.whl")
    return whl, r.stdout + r.stderr


def test_wheel_ships_every_module_and_format_file(wheel):
    wheel, _ = wheel
    names = set(zipfile.ZipFile(wheel).namelist())
    code = {f"insgps_cli/{f}" for f in _tree_files(ROOT / "insgps_cli")}
    missing = sorted(code - names)
    assert not missing, f"modules missing from the wheel (pyproject.toml packages): {missing}"
    specs = {f"insgps_cli/formats/{f}" for f in _tree_files(ROOT / "formats")}
    missing = sorted(specs - names)
    assert not missing, f"formats/ files missing from the wheel (package-data): {missing}"
    loaded = {f"insgps_cli/formats/{f}" for f in F.resource_files()}
    assert loaded <= specs                      # the list of loaded files names files that exist
    assert any(n.endswith("entry_points.txt") for n in names)


_CHECK = """
import sys
from pathlib import Path
from insgps_cli.io import formats as F
root = F.formats_dir()
assert Path(str(root)).resolve().is_relative_to(Path(sys.argv[1]).resolve()), root
for f in F.resource_files():
    assert (root / f).read_bytes(), f
print("ok", root)
"""


def test_build_lists_every_importable_folder(wheel):
    """setuptools warns ("Package 'insgps_cli.formats.csv' is absent from the `packages` configuration")
    for a folder Python can import that pyproject.toml does not list, and says a future release will
    leave its files out: a new folder of formats/ must be added to [tool.setuptools] packages."""
    _, out = wheel
    absent = sorted(set(re.findall(r"Package '([\w.]+)' is absent from the `packages` configuration", out)))
    assert not absent, f"folders missing from [tool.setuptools] packages in pyproject.toml: {absent}"


def test_unpacked_wheel_loads_its_specs_outside_the_checkout(wheel, tmp_path):
    wheel, _ = wheel
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    run = tmp_path / "run"
    run.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "INSGPS_FORMATS_DIR"}
    env["PYTHONPATH"] = str(site)
    r = subprocess.run([sys.executable, "-c", _CHECK, str(site)], cwd=run, env=env, capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.startswith("ok"), r.stderr[-3000:]
    # a log written with the schemas and message definitions of the wheel, then read back
    for args in (["generate", "circle", "--duration", "5", "-o", "c.mcap"], ["inspect", "c.mcap"]):
        r = subprocess.run([sys.executable, "-m", "insgps_cli.cli", *args], cwd=run, env=env,
                           capture_output=True, text=True)
        assert r.returncode == 0, (args, r.stderr[-3000:])
