"""Headless Chromium for the report tests, driven over the DevTools protocol on a pipe.

``--remote-debugging-pipe`` makes Chromium read protocol commands from fd 3 and write replies and
events to fd 4, each message JSON ending in a NUL byte: no websocket, no port, no extra package.
:func:`inspect_page` opens a file, waits for it (and its videos) to load, and returns what a
test asserts on: every image's natural size, every video's ready state, console errors and
exceptions, the numbers in the tables, and screenshots.
"""

from __future__ import annotations

import base64
import fcntl
import json
import os
import select
import shutil
import subprocess
import time
from pathlib import Path

CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-dev-shm-usage", "--mute-audio", "--remote-debugging-pipe")
SKIP_REASON = ("headless Chromium not found (Debian: apt-get install chromium; .ci/run installs it), "
               "so the HTML report is not checked in a browser")


def find_chromium() -> str | None:
    """The Chromium executable: ``$UNDEEPVO_CHROMIUM``, else the first of :data:`CANDIDATES` on PATH."""
    explicit = os.environ.get("UNDEEPVO_CHROMIUM")
    if explicit:
        return explicit
    return next((found for name in CANDIDATES if (found := shutil.which(name))), None)


class Browser:
    """One headless Chromium process; :meth:`send` runs a protocol command and returns its result."""

    def __init__(self, executable: str, user_data_dir, timeout_s: float = 60.0):
        self.timeout_s = timeout_s
        self.events: list[dict] = []
        self._buffer = b""
        self._next_id = 0
        commands_r, self._commands_w = os.pipe()
        self._replies_r, replies_w = os.pipe()

        def as_fd_3_and_4():  # in the child, before exec: its fd 3 reads our commands, fd 4 answers
            a = fcntl.fcntl(commands_r, fcntl.F_DUPFD, 10)
            b = fcntl.fcntl(replies_w, fcntl.F_DUPFD, 10)
            os.dup2(a, 3)
            os.dup2(b, 4)

        self._stderr = Path(user_data_dir) / "chromium.stderr"
        Path(user_data_dir).mkdir(parents=True, exist_ok=True)
        with open(self._stderr, "wb") as err:
            self.process = subprocess.Popen(
                [executable, *FLAGS, f"--user-data-dir={user_data_dir}", "about:blank"],
                preexec_fn=as_fd_3_and_4, close_fds=False, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                stderr=err,
            )
        os.close(commands_r)
        os.close(replies_w)

    def _fail(self, what: str):
        tail = self._stderr.read_text(errors="replace")[-2000:] if self._stderr.is_file() else ""
        return RuntimeError(f"chromium: {what}; its stderr ends with:\n{tail}")

    def _receive(self, wanted, timeout_s: float | None = None) -> dict:
        deadline = time.monotonic() + (timeout_s or self.timeout_s)
        while True:
            while b"\0" in self._buffer:
                raw, self._buffer = self._buffer.split(b"\0", 1)
                message = json.loads(raw)
                if wanted(message):
                    return message
                self.events.append(message)
            left = deadline - time.monotonic()
            if left <= 0:
                raise self._fail("no answer in time")
            ready, _, _ = select.select([self._replies_r], [], [], min(left, 0.5))
            if ready:
                chunk = os.read(self._replies_r, 1 << 20)
                if not chunk:
                    raise self._fail("closed the pipe (crashed?)")
                self._buffer += chunk

    def send(self, method: str, params: dict | None = None, session: str | None = None,
             timeout_s: float | None = None) -> dict:
        self._next_id += 1
        message = {"id": self._next_id, "method": method, "params": params or {}}
        if session:
            message["sessionId"] = session
        os.write(self._commands_w, json.dumps(message).encode() + b"\0")
        reply = self._receive(lambda m, i=self._next_id: m.get("id") == i, timeout_s)
        if "error" in reply:
            raise RuntimeError(f"chromium: {method} failed: {reply['error']}")
        return reply.get("result", {})

    def wait_for_event(self, method: str, session: str, timeout_s: float | None = None) -> dict:
        for i, event in enumerate(self.events):
            if event.get("method") == method and event.get("sessionId") == session:
                return self.events.pop(i)
        return self._receive(lambda m: m.get("method") == method and m.get("sessionId") == session, timeout_s)

    def close(self) -> None:
        if self.process.poll() is None:
            try:
                self.send("Browser.close", timeout_s=10)
                self.process.wait(10)
            except (RuntimeError, OSError, subprocess.TimeoutExpired):
                self.process.kill()
                self.process.wait(10)
        for fd in (self._commands_w, self._replies_r):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# Runs in the page once it has loaded: waits for every video to have data (or fail), then
# reports what the tests check. Cells are the table cells that say which JSON value they show.
INSPECT_JS = """
new Promise((resolve) => {
  const videos = [...document.querySelectorAll('video')];
  const settled = (v) => v.readyState >= 2 || v.error;
  const finish = () => resolve(JSON.stringify({
    title: document.title,
    images: [...document.images].map((i) => ({src: i.currentSrc.slice(0, 40), complete: i.complete,
      naturalWidth: i.naturalWidth, naturalHeight: i.naturalHeight})),
    videos: videos.map((v) => ({src: v.currentSrc.slice(0, 40), readyState: v.readyState,
      error: v.error && v.error.code, videoWidth: v.videoWidth, duration: v.duration})),
    cells: [...document.querySelectorAll('td[data-value]')].map((td) => ({source: td.dataset.source || '',
      path: td.dataset.path || '', value: td.dataset.value, text: td.textContent, table: td.closest('table').id})),
    tables: [...document.querySelectorAll('table')].map((t) => t.id),
    external: [...document.querySelectorAll('[src],[href]')].map((e) => e.getAttribute('src') || e.getAttribute('href'))
      .filter((u) => /^(https?:)?\\/\\//.test(u)),
    height: document.documentElement.scrollHeight,
  }));
  let waited = 0;
  const poll = () => { if (videos.every(settled) || waited > 20000) finish(); else { waited += 100; setTimeout(poll, 100); } };
  poll();
})
"""


def _screenshot(browser: Browser, session: str, path: Path, width: int, height: int | None) -> None:
    params = {"format": "png"}
    if height is not None:  # the whole page, not just the first screen
        params.update(captureBeyondViewport=True, clip={"x": 0, "y": 0, "width": width, "height": height, "scale": 1})
    shot = browser.send("Page.captureScreenshot", params, session, timeout_s=60)
    path.write_bytes(base64.b64decode(shot["data"]))


def inspect_page(page: Path, work_dir: Path, script: str | None = None, width: int = 1280, height: int = 900) -> dict:
    """Open ``page`` in headless Chromium and report on it.

    Args:
        page: the HTML file. work_dir: for the browser profile and the screenshots.
        script: optional JavaScript expression evaluated after loading; its value (JSON-able) is
            returned as ``"script"`` (e.g. to move a slider and read the result).

    Returns:
        :data:`INSPECT_JS`'s report plus ``console_errors`` (console.error/assert calls, uncaught
        exceptions, browser log errors such as a blocked fetch), ``screenshot`` (the first
        ``width x height`` screen) and ``full_screenshot`` (the whole page), both PNG paths.
    """
    executable = find_chromium()
    if executable is None:
        raise RuntimeError(SKIP_REASON)
    work_dir.mkdir(parents=True, exist_ok=True)
    with Browser(executable, work_dir / "profile") as browser:
        target = browser.send("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = browser.send("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        for domain in ("Page", "Runtime", "Log"):
            browser.send(f"{domain}.enable", session=session)
        browser.send("Emulation.setDeviceMetricsOverride",
                     {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False}, session)
        browser.send("Page.navigate", {"url": page.resolve().as_uri()}, session)
        browser.wait_for_event("Page.loadEventFired", session, timeout_s=60)
        report = json.loads(browser.send("Runtime.evaluate", {"expression": INSPECT_JS, "awaitPromise": True,
                                                              "returnByValue": True}, session, timeout_s=60)["result"]["value"])
        if script is not None:
            result = browser.send("Runtime.evaluate", {"expression": script, "awaitPromise": True,
                                                       "returnByValue": True}, session)
            report["script"] = result["result"].get("value")
        report["screenshot"] = work_dir / "screenshot.png"
        _screenshot(browser, session, report["screenshot"], width, None)
        report["full_screenshot"] = work_dir / "screenshot_full.png"
        _screenshot(browser, session, report["full_screenshot"], width, report["height"])
        errors = []
        for event in browser.events:
            method, params = event.get("method"), event.get("params", {})
            if method == "Runtime.consoleAPICalled" and params.get("type") in ("error", "assert"):
                errors.append("console: " + " ".join(str(a.get("value", a.get("description", ""))) for a in params["args"]))
            elif method == "Runtime.exceptionThrown":
                details = params["exceptionDetails"]
                errors.append("exception: " + details.get("exception", {}).get("description", details.get("text", "")))
            elif method == "Log.entryAdded" and params["entry"].get("level") == "error":
                errors.append(f"log ({params['entry'].get('source')}): {params['entry'].get('text')}")
        report["console_errors"] = errors
    return report


# ---------------------------------------------------------------------------------------------
# What every report page must satisfy
# ---------------------------------------------------------------------------------------------


def check_cells(cells: list[dict], page_dir: Path, embedded: dict | None = None) -> int:
    """Every table cell that names its JSON value shows that value: ``data-value`` exactly, the text
    rounded to its own digits. Returns how many cells were checked; raises AssertionError otherwise."""
    from undeepvo.evaluation.html import EMBEDDED, lookup

    documents: dict[str, dict] = {}
    checked = 0
    for c in cells:
        if not c["source"]:
            continue
        if c["source"] == EMBEDDED:
            document = embedded
        else:
            document = documents.setdefault(c["source"], json.loads((page_dir / c["source"]).read_text()))
        expected = lookup(document, c["path"])
        where = f"{c['table']}: {c['source']} {c['path']}"
        if expected is None:
            assert c["value"] == "null" and c["text"] == "n/a", f"{where}: {c} for null"
        else:
            assert float(c["value"]) == float(expected), f"{where}: page {c['value']} != JSON {expected}"
            digits = len(c["text"].split(".")[1]) if "." in c["text"] else 0
            assert abs(float(c["text"]) - expected) <= 0.5 * 10.0**-digits * (1 + 1e-9) + 1e-12, (
                f"{where}: shows {c['text']} for {expected}")
        checked += 1
    return checked


def check_loaded(report: dict, images: int, videos: int) -> None:
    """No console error, every image decoded (naturalWidth > 0), every video has data (readyState >= 2)."""
    assert report["console_errors"] == [], report["console_errors"]
    assert report["external"] == [], f"the page fetches from the network: {report['external']}"
    assert len(report["images"]) == images, report["images"]
    for image in report["images"]:
        assert image["complete"] and image["naturalWidth"] > 0 and image["naturalHeight"] > 0, image
    assert len(report["videos"]) == videos, report["videos"]
    for video in report["videos"]:
        assert video["error"] is None and video["readyState"] >= 2 and video["videoWidth"] > 0, video
    assert Path(report["screenshot"]).stat().st_size > 5000  # a picture, not an empty canvas
