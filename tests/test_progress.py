"""--progress auto|always|never (insgps_cli/progress.py): a bar on a terminal, periodic lines
elsewhere, nothing with never; driven by a fake clock so that the timing is exact."""

from __future__ import annotations

import io
import os
import subprocess
import sys

import pytest

from insgps_cli.progress import LINE_EVERY_ALWAYS_S, LINE_EVERY_S, Progress, resolve_mode


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def _drive(mode, tty, seconds=35.0, steps=350, env=None):
    clk, out = Clock(), io.StringIO()
    p = Progress("ekf", mode, stream=out, tty=tty, clock=clk)
    for i in range(1, steps + 1):
        clk.t = seconds * i / steps
        p(i, steps)
    return out.getvalue()


def test_pipe_auto_prints_a_line_every_10s():
    txt = _drive("auto", tty=False)
    lines = txt.splitlines()
    # 35 s of work: lines at 10, 20, 30 s and the closing one; no carriage returns
    assert len(lines) == 4 and "\r" not in txt
    assert lines[0].startswith("ekf: 29% (100 of 350), 10.0 s") and lines[-1].startswith("ekf: done, 350 of 350")


def test_pipe_auto_is_quiet_for_short_work():
    assert _drive("auto", tty=False, seconds=LINE_EVERY_S * 0.9) == ""


def test_pipe_always_starts_at_once():
    lines = _drive("always", tty=False, seconds=5.0, steps=50).splitlines()
    assert lines[0].startswith("ekf: 2% (1 of 50)")
    assert len(lines) == 1 + int(5.0 / LINE_EVERY_ALWAYS_S) + 1


def test_terminal_bar_redrawn_in_place():
    txt = _drive("auto", tty=True, seconds=3.0, steps=30)
    assert txt.startswith("\r") and txt.count("\n") == 1 and "100.0%" in txt.splitlines()[-1]
    assert _drive("auto", tty=True, seconds=1.0, steps=10) == ""       # finished before the bar was due


def test_never_is_silent():
    assert _drive("never", tty=True) == "" and _drive("never", tty=False) == ""


def test_env_switch(monkeypatch):
    monkeypatch.setenv("INSGPS_PROGRESS", "1")
    assert resolve_mode(None) == "always" and resolve_mode("never") == "never"
    monkeypatch.setenv("INSGPS_PROGRESS", "0")
    assert resolve_mode(None) == "never"
    monkeypatch.delenv("INSGPS_PROGRESS")
    assert resolve_mode(None) == "auto"


@pytest.mark.parametrize("mode,expect", [("always", True), ("never", False)])
def test_replay_progress_option(tmp_path, mode, expect):
    """The option reaches the estimators through the pipeline; stderr is a pipe here."""
    from test_export import _make_log

    from insgps_cli.io import write_log

    write_log(_make_log(duration=4.0), tmp_path / "log.mcap")
    env = {**os.environ}
    env.pop("INSGPS_PROGRESS", None)
    r = subprocess.run([sys.executable, "-m", "insgps_cli.cli", "replay", str(tmp_path / "log.mcap"), "-e",
                        "ekf-closed", "--no-recording", "--progress", mode], capture_output=True, text=True,
                       env=env, timeout=300)
    assert r.returncode == 0, r.stderr
    assert ("ekf-closed: done," in r.stderr) is expect
