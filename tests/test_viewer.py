"""The Rerun viewer itself opens our recordings and renders every view name (headless, software
rendering). The headless viewer panics on a glyph its font lacks: "⊗" in the observer tab's
title did that, with every recording that had the attitude observer.

It needs a Vulkan adapter (a GPU, or Mesa's software lavapipe: ``apt-get install mesa-vulkan-drivers``
on Debian/Ubuntu; .ci/run installs it where it can). Without one the viewer panics with "Failed to get
render context" (at start or when the recording opens); that one condition skips the test, any other
exit of the viewer fails it."""

from __future__ import annotations

import subprocess
import time

import pytest

from insgps_cli import viewer_shot as V

NO_RENDER_CONTEXT = "Failed to get render context"
SKIP_REASON = ("no Vulkan adapter for the headless Rerun viewer (it panicked: 'Failed to get render context'); "
               "install a GPU driver or Mesa's software Vulkan (Debian/Ubuntu: apt-get install mesa-vulkan-drivers)")


def _died(proc, err_file) -> str:
    """The viewer's stderr after it exited; skips when it exited for want of a render context."""
    err = err_file.read_text(errors="replace")
    if NO_RENDER_CONTEXT in err:
        pytest.skip(SKIP_REASON)
    return err


def _viewer(err_file):
    try:
        exe = V._rerun_binary()
        from rerun.experimental import ViewerClient
    except (ImportError, FileNotFoundError) as e:
        pytest.skip(f"no rerun viewer: {e}")
    port = V._free_port()
    with open(err_file, "wb") as err:
        proc = subprocess.Popen([exe, "--headless", "--bind", "127.0.0.1", "--port", str(port), "--hide-welcome-screen",
                                 "--window-size", "1600x900"], stdout=subprocess.DEVNULL, stderr=err)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            err = _died(proc, err_file)
            pytest.fail(f"the headless viewer exited with {proc.returncode} at start: {err[-2000:]}")
        try:
            c = ViewerClient.connect(f"rerun+http://127.0.0.1:{port}/proxy")
            c.get_state()
            return proc, c
        except Exception:  # noqa: BLE001 - not up yet
            time.sleep(0.5)
    proc.kill()
    proc.wait()
    pytest.fail(f"the headless viewer did not come up in 120 s: {err_file.read_text(errors='replace')[-2000:]}")


def test_viewer_opens_a_recording_with_every_estimator(tmp_path):
    from click.testing import CliRunner

    from insgps_cli.cli import main

    log, rrd = tmp_path / "c.mcap", tmp_path / "c.rrd"
    r = CliRunner()
    assert r.invoke(main, ["generate", "circle", "--duration", "20", "-o", str(log)]).exit_code == 0
    res = r.invoke(main, ["replay", str(log), "-e", "ins", "-e", "ekf-closed", "-e", "ekf-open", "-e", "ogg",
                          "-o", str(rrd)])
    assert res.exit_code == 0, res.output
    err_file = tmp_path / "viewer.stderr"
    proc, client = _viewer(err_file)
    try:
        try:
            client.open(str(rrd))
            time.sleep(5.0)               # the blueprint panel lists every view name at once
        except ConnectionError:
            time.sleep(1.0)               # the viewer went away: its stderr says why
        if proc.poll() is not None:
            err = _died(proc, err_file)
            pytest.fail("; ".join(ln for ln in err.splitlines() if "panicked" in ln) or err[-2000:])
    finally:
        proc.kill()
        proc.wait()
