from __future__ import annotations

import pytest

from insgps_cli.errors import OutputError
from insgps_cli.io.atomic import atomic_output


def _leftovers(folder, name):
    return [p.name for p in folder.iterdir() if p.name.startswith(f".{name}.")]


def test_writes_file_on_success(tmp_path):
    out = tmp_path / "a.bin"
    with atomic_output(out) as tmp:
        assert tmp.parent == tmp_path and not tmp.exists()
        tmp.write_bytes(b"hello")
        assert not out.exists()          # nothing visible before success
    assert out.read_bytes() == b"hello"
    assert _leftovers(tmp_path, "a.bin") == []


def test_existing_file_not_overwritten_without_force(tmp_path):
    out = tmp_path / "a.bin"
    out.write_bytes(b"old")
    with pytest.raises(OutputError, match="exists; use --force to overwrite"):
        with atomic_output(out) as tmp:
            tmp.write_bytes(b"new")
    assert out.read_bytes() == b"old"
    with atomic_output(out, force=True) as tmp:
        tmp.write_bytes(b"new")
    assert out.read_bytes() == b"new"


def test_missing_parent_folder(tmp_path):
    out = tmp_path / "nope" / "a.bin"
    with pytest.raises(OutputError, match="nope"):
        with atomic_output(out) as tmp:
            tmp.write_bytes(b"x")
    assert not (tmp_path / "nope").exists()


def test_exception_leaves_nothing_behind(tmp_path):
    out = tmp_path / "a.bin"
    with pytest.raises(RuntimeError):
        with atomic_output(out) as tmp:
            tmp.write_bytes(b"partial")
            raise RuntimeError("boom")
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_exception_keeps_existing_file_with_force(tmp_path):
    out = tmp_path / "a.bin"
    out.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with atomic_output(out, force=True) as tmp:
            tmp.write_bytes(b"partial")
            raise RuntimeError("boom")
    assert out.read_bytes() == b"old"
    assert _leftovers(tmp_path, "a.bin") == []


def test_folder_output_and_replace(tmp_path):
    out = tmp_path / "logdir"
    with atomic_output(out, directory=True) as tmp:
        assert tmp.is_dir()
        (tmp / "imu.csv").write_text("t\n")
    assert (out / "imu.csv").read_text() == "t\n"
    with pytest.raises(OutputError):
        with atomic_output(out, directory=True):
            pass
    with atomic_output(out, force=True, directory=True) as tmp:
        (tmp / "other.csv").write_text("x\n")
    assert sorted(p.name for p in out.iterdir()) == ["other.csv"]
    with pytest.raises(ValueError):
        with atomic_output(out, force=True, directory=True) as tmp:
            (tmp / "half.csv").write_text("x\n")
            raise ValueError("fail")
    assert sorted(p.name for p in out.iterdir()) == ["other.csv"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["logdir"]
