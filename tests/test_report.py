"""`replay --report DIR` and `montecarlo --report DIR` (insgps_cli/report_html.py): a self-contained
index.html with PNG figures, rendered in a headless Chromium (Playwright, the system's browser):
every figure decoded by the browser, no request leaves the page, the sections and numbers a user
reads are there. Without Playwright or a Chromium the browser checks skip with the reason; the
files are still checked (PNG decoded by Pillow, HTML parsed by the standard library)."""

from __future__ import annotations

import html.parser
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from test_export import _make_log  # noqa: E402  (the small generated circle)

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def _insgps(*args, cwd):
    env = {**os.environ, "INSGPS_PROGRESS": "0"}
    return subprocess.run([sys.executable, "-m", "insgps_cli.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env=env, timeout=900)


class _Page(html.parser.HTMLParser):
    def __init__(self):
        super().__init__()
        self.imgs, self.links, self.h2, self._in_h2, self.scripts = [], [], [], False, 0

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.imgs.append(a.get("src", ""))
        if tag in ("link", "script"):
            self.scripts += 1
        if tag == "a":
            self.links.append(a.get("href", ""))
        self._in_h2 = tag == "h2"

    def handle_endtag(self, tag):
        if tag == "h2":
            self._in_h2 = False

    def handle_data(self, data):
        if self._in_h2:
            self.h2.append(data.strip())


def _parse(index: Path) -> _Page:
    p = _Page()
    p.feed(index.read_text(encoding="utf-8"))
    return p


def _check_files(d: Path, page: _Page):
    from PIL import Image

    assert page.scripts == 0                           # no script, no stylesheet link: nothing to fetch
    assert page.imgs and all(s.startswith("data:image/png;base64,") for s in page.imgs)
    for href in page.links:                            # the PNGs beside it, each a real picture
        with Image.open(d / href) as im:
            im.verify()
        with Image.open(d / href) as im:
            w, h = im.size
            assert w >= 800 and h >= 400
            assert len(np.unique(np.asarray(im.convert("L")))) > 10      # not a blank canvas


def _browser():
    pw = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install playwright)")
    exe = next((shutil.which(n) for n in CHROMIUM_NAMES if shutil.which(n)), None)
    if exe is None:
        pytest.skip("no Chromium on this machine (Debian: apt-get install chromium); the files were checked")
    return pw, exe


def _render(index: Path, shot: Path) -> dict:
    """Open the page in headless Chromium: the state of every image, every request made, console
    errors, the text; a full-page screenshot."""
    pw, exe = _browser()
    with pw.sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, args=[
            "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
            "--disable-component-update", "--disable-sync"])
        try:
            page = b.new_page(viewport={"width": 1600, "height": 900})
            requests, errors = [], []
            page.on("request", lambda r: requests.append(r.url))
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(index.resolve().as_uri(), wait_until="load")
            imgs = page.evaluate("Array.from(document.images).map(i => [i.complete, i.naturalWidth, i.naturalHeight,"
                                 " i.getBoundingClientRect().width])")
            text = page.inner_text("body")
            page.screenshot(path=str(shot), full_page=True)
        finally:
            b.close()
    return {"imgs": imgs, "requests": requests, "errors": errors, "text": text}


def _check_rendered(r: dict, n_figures: int):
    assert len(r["imgs"]) == n_figures
    for complete, w, h, shown in r["imgs"]:
        assert complete and w >= 800 and h >= 400      # decoded by the browser
        assert 0 < shown <= 1600                        # laid out inside the page
    assert not r["errors"], r["errors"]
    assert all(u.startswith(("file:", "data:")) for u in r["requests"]), r["requests"]


@pytest.fixture(scope="module")
def replay_report(tmp_path_factory):
    from insgps_cli.io import write_log

    d = tmp_path_factory.mktemp("report")
    write_log(_make_log(duration=40.0), d / "log.mcap")
    p = _insgps("replay", d / "log.mcap", "-e", "ekf-closed", "-e", "ins", "--gnss-outage", "10:6:15",
                "--no-recording", "--report", d / "rep", "--summary-json", d / "s.json", cwd=d)
    assert p.returncode == 0, p.stderr
    return d, p


def test_replay_report_files(replay_report):
    d, p = replay_report
    index = d / "rep" / "index.html"
    assert f"wrote {index}" in p.stdout
    page = _parse(index)
    _check_files(d / "rep", page)
    assert page.h2[:3] == ["Summary", "Track", "GNSS outages"] and page.h2[-1] == "Provenance"
    for n in ("ekf-closed", "ins"):
        assert f"{n}: errors" in page.h2 and f"{n}: biases" in page.h2
    assert "ekf-closed: innovations" in page.h2
    names = {Path(x).name for x in page.links}
    assert {"track.png", "outage_drift.png", "errors_ekf-closed.png", "nis_ekf-closed.png",
            "biases_ekf-closed.png"} <= names
    txt = index.read_text()
    s = json.loads((d / "s.json").read_text())
    ek = next(e for e in s["estimators"] if e["estimator"] == "ekf-closed")
    # the numbers of the summary table and of the outage table are the summary's
    assert f"{ek['errors']['position_m']['horizontal']['rms']:.3f}" in txt
    assert f"{ek['outages']['kfgins_table2']['horizontal_m']:.3f}" in txt
    assert "--gnss-outage 10:6:15" in txt and "[gps]" in txt          # provenance: command and tuning
    import hashlib

    assert hashlib.sha256((d / "log.mcap").read_bytes()).hexdigest() in txt
    # refused without --force before anything runs
    p2 = _insgps("replay", d / "log.mcap", "-e", "ekf-closed", "--no-recording", "--report", d / "rep", cwd=d)
    assert p2.returncode != 0 and "index.html exists; use --force" in p2.stderr and "log:" not in p2.stdout


def test_replay_report_in_browser(replay_report, tmp_path):
    d, _ = replay_report
    index = d / "rep" / "index.html"
    r = _render(index, tmp_path / "page.png")
    _check_rendered(r, len(_parse(index).imgs))
    assert "KF-GINS Table 2" in r["text"] and "Provenance" in r["text"]
    assert (tmp_path / "page.png").stat().st_size > 50_000


def test_replay_report_without_truth(tmp_path):
    """A real log has no truth: no error figures, the drift against the held-back fixes, NIS kept."""
    from insgps_cli.io import write_log

    log = _make_log(duration=40.0)
    write_log(log.with_(truth=None), tmp_path / "log.mcap")
    p = _insgps("replay", tmp_path / "log.mcap", "-e", "ekf-closed", "--init", "gps", "--gnss-outage", "15:6",
                "--no-recording", "--report", tmp_path / "rep", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    page = _parse(tmp_path / "rep" / "index.html")
    _check_files(tmp_path / "rep", page)
    assert "ekf-closed: errors" not in page.h2 and "ekf-closed: innovations" in page.h2
    txt = (tmp_path / "rep" / "index.html").read_text()
    assert "held-back GPS fixes" in txt and "truth: no" in txt


def test_montecarlo_report(tmp_path):
    p = _insgps("montecarlo", "circle", "--runs", "2", "--duration", "20", "--imu-rate", "50", "-e", "ekf-closed",
                "--workers", "1", "--report", tmp_path / "mc", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    index = tmp_path / "mc" / "index.html"
    page = _parse(index)
    _check_files(tmp_path / "mc", page)
    assert page.h2[0] == "Verdicts" and "ekf-closed: consistency" in page.h2 and page.h2[-1] == "Provenance"
    try:
        r = _render(index, tmp_path / "mc.png")
    except pytest.skip.Exception:
        return
    _check_rendered(r, len(page.imgs))
    assert "RMS / σ" in r["text"]
