"""Headless screenshots of a recording (optional helper; not imported by the CLI at start-up).

Needs a Vulkan adapter; on a machine without GPU install Mesa lavapipe:
``apt-get install -y mesa-vulkan-drivers libvulkan1``. Launches the real ``rerun`` binary (not the
Python wrapper, whose termination leaves the viewer running) headless on a fresh port bound to
127.0.0.1, opens the file through ``rerun.experimental.ViewerClient``, waits for it to load,
optionally moves the time cursor, saves a PNG and terminates the viewer it started.
"""

from __future__ import annotations

import os
import socket
import subprocess
import time
from pathlib import Path


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rerun_binary() -> str:
    import rerun_cli

    exe = os.path.join(os.path.dirname(rerun_cli.__file__), "rerun")
    if not os.path.exists(exe):
        raise FileNotFoundError(f"rerun viewer binary not found at {exe}")
    return exe


def screenshot(rrd_path, png_path, time_s=None, tab=None, *, window_size="1600x900", settle_s=4.0,
               timeout_s=60.0, view_id=None) -> Path:
    """Render ``rrd_path`` in a headless viewer and save ``png_path``; returns the PNG path.

    ``time_s``: seconds on the ``time`` timeline to move the (paused) cursor to; None = as loaded.
    ``tab``: name of a tab to bring to front (e.g. "Errors"), or "Errors/ins" for a nested tab:
    the blueprint is read back from the viewer, the ``active_tab`` of every Tabs container that
    holds a child of that name is changed, and the blueprint is sent back. None = the default tab.
    ``view_id``: capture one view only.
    """
    from rerun.experimental import ViewerClient

    rrd_path = os.path.abspath(rrd_path)
    png_path = Path(os.path.abspath(png_path))
    port = _free_port()
    proc = subprocess.Popen([_rerun_binary(), "--headless", "--bind", "127.0.0.1", "--port", str(port),
                             "--hide-welcome-screen", "--window-size", window_size],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + timeout_s
        client = None
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                err = proc.stderr.read().decode(errors="replace")[-2000:] if proc.stderr else ""
                raise RuntimeError(f"rerun viewer exited with {proc.returncode}: {err}")
            try:
                client = ViewerClient.connect(f"rerun+http://127.0.0.1:{port}/proxy")
                client.get_state()
                break
            except Exception:  # noqa: BLE001 - not up yet
                client = None
                time.sleep(0.5)
        if client is None:
            raise TimeoutError("rerun viewer did not come up")
        client.open(rrd_path)
        time.sleep(1.0)
        while time.monotonic() < deadline:
            st = client.get_state()
            if not getattr(st, "loading", False):
                break
            time.sleep(0.5)
        if time_s is not None:
            client.set_time("time", duration=float(time_s), play_state="paused")
        time.sleep(settle_s)
        if tab is not None:
            _select_tab(client, tab)
            time.sleep(settle_s)
        client.save_screenshot(str(png_path), view_id=view_id)
        return png_path
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _select_tab(client, tab) -> None:
    names = [p for p in (tab.split("/") if isinstance(tab, str) else list(tab)) if p]
    bp = client.get_blueprint()
    d = bp.blueprint
    label = {}
    for path, comps in d.items():
        for arch in comps.values():
            if isinstance(arch, dict) and "display_name" in arch:
                label[path.lstrip("/")] = str(arch["display_name"])
    found = set()
    for path, comps in d.items():
        cb = comps.get("ContainerBlueprint")
        if not cb or cb.get("container_kind") != "Tabs":
            continue
        for child in cb.get("contents", []):
            nm = label.get(str(child).lstrip("/"))
            if nm in names:
                cb["active_tab"] = child
                found.add(nm)
    missing = [n for n in names if n not in found]
    if missing:
        raise KeyError(f"no tab named {missing} in the blueprint (tabs: {sorted(set(label.values()))})")
    client.set_blueprint(d, store_id=bp.store_id)
