"""The Rerun viewer itself opens our recordings and renders every view name (headless, software
rendering). The headless viewer panics on a glyph its font lacks: "⊗" in the observer tab's
title did that, with every recording that had the attitude observer."""

from __future__ import annotations

import subprocess
import time

import pytest

from insgps_cli import viewer_shot as V


def _viewer():
    try:
        exe = V._rerun_binary()
        from rerun.experimental import ViewerClient
    except (ImportError, FileNotFoundError) as e:
        pytest.skip(f"no rerun viewer: {e}")
    port = V._free_port()
    proc = subprocess.Popen([exe, "--headless", "--bind", "127.0.0.1", "--port", str(port), "--hide-welcome-screen",
                             "--window-size", "1600x900"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.skip("the headless viewer does not start here (no software Vulkan?)")
        try:
            c = ViewerClient.connect(f"rerun+http://127.0.0.1:{port}/proxy")
            c.get_state()
            return proc, c
        except Exception:  # noqa: BLE001 - not up yet
            time.sleep(0.5)
    proc.kill()
    pytest.skip("the headless viewer did not come up in 60 s")


def test_viewer_opens_a_recording_with_every_estimator(tmp_path):
    from click.testing import CliRunner

    from insgps_cli.cli import main

    log, rrd = tmp_path / "c.mcap", tmp_path / "c.rrd"
    r = CliRunner()
    assert r.invoke(main, ["generate", "circle", "--duration", "20", "-o", str(log)]).exit_code == 0
    res = r.invoke(main, ["replay", str(log), "-e", "ins", "-e", "ekf-closed", "-e", "ekf-open", "-e", "ogg",
                          "-o", str(rrd)])
    assert res.exit_code == 0, res.output
    proc, client = _viewer()
    try:
        try:
            client.open(str(rrd))
            time.sleep(5.0)               # the blueprint panel lists every view name at once
        except ConnectionError:
            time.sleep(1.0)               # the viewer went away: its stderr says why
        alive = proc.poll() is None
        err = "" if alive else proc.stderr.read().decode(errors="replace")
        assert alive, [ln for ln in err.splitlines() if "panicked" in ln] or err[-2000:]
    finally:
        proc.kill()
        proc.wait()
