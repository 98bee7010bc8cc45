"""The experiment report as a person sees it: opened in a real headless Chromium (Debian's
`chromium`), driven over the DevTools protocol: every section renders, every image and video
decodes, the console stays free of errors, and a full-page screenshot is a non-blank PNG."""

from __future__ import annotations

import base64
import io
import json
import re
import shutil
import subprocess
import time
import urllib.request

import numpy as np
import pytest
from experiment_fixtures import tiny_experiment

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = [pytest.mark.slow,  # a real browser: the full suite, not the edit loop
              pytest.mark.skipif(CHROMIUM is None, reason="Chromium is not installed (Debian: apt-get install chromium)")]

SECTIONS = ["Claims", "Success per policy and task", "Success per task", "Data efficiency", "Ablations",
            "Paraphrase robustness", "Scene variations", "Control rate and latency", "First episodes", "Configuration",
            "Machine and cost"]


class DevTools:
    """A minimal DevTools-protocol client for one page (websockets' sync client)."""

    def __init__(self, ws):
        self.ws = ws
        self.next_id, self.events = 0, []

    def call(self, method: str, timeout: float = 60, **params) -> dict:
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        deadline = time.time() + timeout
        while True:
            msg = json.loads(self.ws.recv(timeout=max(0.1, deadline - time.time())))
            if msg.get("id") == self.next_id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg["result"]
            self.events.append(msg)

    def wait_event(self, method: str, timeout: float = 60) -> dict:
        deadline = time.time() + timeout
        for ev in self.events:
            if ev.get("method") == method:
                return ev
        while True:
            msg = json.loads(self.ws.recv(timeout=max(0.1, deadline - time.time())))
            self.events.append(msg)
            if msg.get("method") == method:
                return msg

    def evaluate(self, expression: str):
        res = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in res:
            raise RuntimeError(f"{expression}: {res['exceptionDetails']}")
        return res["result"]["value"]


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    profile = tmp_path_factory.mktemp("chromium-profile")
    proc = subprocess.Popen(
        [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-extensions", f"--user-data-dir={profile}", "--remote-debugging-address=127.0.0.1",
         "--remote-debugging-port=0", "--window-size=1280,900", "about:blank"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        port, deadline = None, time.time() + 60
        while port is None and time.time() < deadline:
            line = proc.stderr.readline()
            if not line and proc.poll() is not None:
                break
            m = re.search(r"DevTools listening on ws://127\.0\.0\.1:(\d+)/", line)
            port = int(m.group(1)) if m else None
        if port is None:
            pytest.skip("Chromium did not start its DevTools endpoint")
        proc.stderr.close()  # the rest of its logging is not needed
        yield port
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _page_url(port: int) -> str:
    targets = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=20).read())
    return next(t for t in targets if t["type"] == "page")["webSocketDebuggerUrl"]


def test_the_report_renders_in_chromium(tmp_path_factory, browser):
    _, root, _ = tiny_experiment(tmp_path_factory)
    report = root / "report.html"
    from websockets.sync.client import connect

    with connect(_page_url(browser), max_size=None, open_timeout=30) as ws:
        dt = DevTools(ws)
        for domain in ("Page", "Runtime", "Log"):
            dt.call(f"{domain}.enable")
        dt.call("Emulation.setDeviceMetricsOverride", width=1280, height=900, deviceScaleFactor=1, mobile=False)
        dt.events.clear()
        dt.call("Page.navigate", url=report.resolve().as_uri())
        dt.wait_event("Page.loadEventFired")
        assert dt.evaluate("document.readyState") == "complete"
        assert dt.evaluate("Promise.all([...document.images].map(i => i.decode().then(() => true, () => false)))"
                           ".then(ok => ok.every(Boolean))")
        images = dt.evaluate("[...document.images].map(i => [i.alt, i.complete, i.naturalWidth, i.naturalHeight])")
        assert len(images) >= 3  # the plots
        bad = [i for i in images if not (i[1] and i[2] > 0 and i[3] > 0)]
        assert not bad, f"images that did not decode: {bad}"
        # every episode video decodes its first frames (readyState HAVE_CURRENT_DATA) at its size
        videos = dt.evaluate(
            "Promise.all([...document.querySelectorAll('video')].map(v => new Promise(done => {"
            " const r = () => done([v.title, v.readyState, v.videoWidth, v.videoHeight, v.error && v.error.code]);"
            " if (v.readyState >= 2 || v.error) r(); else { v.addEventListener('loadeddata', r);"
            " v.addEventListener('error', r); setTimeout(r, 20000); } })))")
        assert len(videos) == 4, videos  # the largest size's policies x tasks
        bad = [v for v in videos if not (v[1] >= 2 and v[2] > 0 and v[3] > 0 and v[4] is None)]
        assert not bad, f"videos that did not decode: {bad}"
        headings = dt.evaluate("[...document.querySelectorAll('h2')].map(h => h.textContent)")
        assert headings == SECTIONS
        tables = dt.evaluate("[...document.querySelectorAll('section')].map(s => s.querySelectorAll('table').length)")
        assert all(n >= 1 for h, n in zip(headings, tables) if h not in ("Success per task", "Data efficiency",
                                                                         "Configuration")), tables
        # every section has visible content (height) and the claims table lists C1-C4
        heights = dt.evaluate("[...document.querySelectorAll('section')].map(s => s.getBoundingClientRect().height)")
        assert all(h > 40 for h in heights), heights
        # nothing widens the page: a wide table scrolls inside its own box
        assert dt.evaluate("document.documentElement.scrollWidth <= window.innerWidth")
        assert dt.evaluate("[...document.querySelectorAll('div.scroll')].every(d => getComputedStyle(d).overflowX"
                           " === 'auto')")
        claims = dt.evaluate("[...document.querySelectorAll('#s0 tbody tr td:first-child')].map(td => td.textContent)")
        assert claims == ["C1", "C2", "C3", "C4"]
        shot = dt.call("Page.captureScreenshot", format="png", captureBeyondViewport=True)
        png = base64.b64decode(shot["data"])
        errors = [e for e in dt.events if e.get("method") == "Runtime.exceptionThrown"
                  or (e.get("method") == "Runtime.consoleAPICalled" and e["params"]["type"] in ("error", "assert"))
                  or (e.get("method") == "Log.entryAdded" and e["params"]["entry"]["level"] == "error")]
        assert not errors, errors
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    import imageio.v3 as iio

    img = iio.imread(io.BytesIO(png))
    assert img.shape[1] >= 1200 and img.shape[0] > 2000  # the whole page, every section
    (tmp_path_factory.getbasetemp() / "report_screenshot.png").write_bytes(png)
    rgb = img[..., :3].reshape(-1, 3)
    assert rgb.std() > 10 and len(np.unique(rgb[:: max(1, len(rgb) // 200_000)], axis=0)) > 50  # not blank
