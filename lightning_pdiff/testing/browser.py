"""Headless Chromium driven through its DevTools protocol, for tests of the pages this project writes.

:class:`Browser` starts Debian's ``chromium`` (``apt-get install -y chromium``) headless, with a fresh profile, no
background networking and every host name but 127.0.0.1 unresolvable, and talks to it over the DevTools websocket
(``websockets``' synchronous client). It records what a test needs to check a page: console errors, uncaught
exceptions, and every URL the page asked for.
"""

from __future__ import annotations

import base64
import itertools
import json
import os
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

#: The line that installs the browser where it is missing.
INSTALL = "apt-get update && apt-get install -y chromium"

_FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--disable-quic", "--disable-extensions",
    "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1", "--remote-debugging-port=0", "--hide-scrollbars",
)


def chromium_path() -> str | None:
    """The Chromium executable (``$CHROMIUM``, else ``chromium`` or ``chromium-browser`` on ``PATH``)."""
    for name in (os.environ.get("CHROMIUM"), "chromium", "chromium-browser"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


class Browser:
    """One headless Chromium with one page (a context manager).

    Args:
        width: Viewport width, CSS pixels.
        height: Viewport height.
        timeout: Seconds to wait for the browser to start and for each answer.

    Attributes:
        errors: Console errors and uncaught exceptions, as text.
        requests: Every URL the page requested.
    """

    def __init__(self, width: int = 1000, height: int = 620, timeout: float = 120.0) -> None:
        from websockets.sync.client import connect

        exe = chromium_path()
        if exe is None:
            raise FileNotFoundError(f"chromium is not installed ({INSTALL})")
        self.timeout = timeout
        self._profile = tempfile.mkdtemp(prefix="pdiff-chromium-")
        self._proc = subprocess.Popen([exe, *_FLAGS, f"--user-data-dir={self._profile}", "about:blank"],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        url = self._devtools_url()
        self._ws = connect(url, max_size=None, open_timeout=timeout)
        self._ids = itertools.count(1)
        self.errors: list[str] = []
        self.requests: list[str] = []
        target = self._call("Target.createTarget", {"url": "about:blank"})["targetId"]
        self._session = self._call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        for domain in ("Page", "Runtime", "Log", "Network"):
            self.call(f"{domain}.enable")
        self.call("Emulation.setDeviceMetricsOverride",
                  {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False})

    def _devtools_url(self) -> str:
        deadline = time.monotonic() + self.timeout
        assert self._proc.stderr is not None
        while time.monotonic() < deadline:
            line = self._proc.stderr.readline()
            if not line and self._proc.poll() is not None:
                raise RuntimeError(f"chromium exited with {self._proc.returncode} before it listened")
            m = re.search(r"DevTools listening on (ws://\S+)", line)
            if m:
                return m.group(1)
        raise TimeoutError("chromium did not open its DevTools port")

    # ------------------------------------------------------------------------------------------- protocol
    def _note(self, message: dict[str, Any]) -> None:
        method, params = message.get("method"), message.get("params", {})
        if method == "Runtime.consoleAPICalled" and params.get("type") in ("error", "assert"):
            self.errors.append(" ".join(str(a.get("value", a.get("description", ""))) for a in params["args"]))
        elif method == "Runtime.exceptionThrown":
            details = params["exceptionDetails"]
            self.errors.append(details.get("exception", {}).get("description") or details.get("text", ""))
        elif method == "Log.entryAdded" and params["entry"].get("level") == "error":
            self.errors.append(params["entry"].get("text", ""))
        elif method == "Network.requestWillBeSent":
            self.requests.append(params["request"]["url"])

    def _call(self, method: str, params: dict[str, Any] | None = None, session: str | None = None) -> dict[str, Any]:
        i = next(self._ids)
        message: dict[str, Any] = {"id": i, "method": method, "params": params or {}}
        if session:
            message["sessionId"] = session
        self._ws.send(json.dumps(message))
        deadline = time.monotonic() + self.timeout
        while True:
            reply = json.loads(self._ws.recv(timeout=max(0.1, deadline - time.monotonic())))
            if reply.get("id") == i:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})
            self._note(reply)

    def call(self, method: str, params: dict[str, Any] | None = None) -> dict[str, Any]:
        """One DevTools command on the page."""
        return self._call(method, params, self._session)

    def pump(self, seconds: float) -> None:
        """Read events for ``seconds`` (console messages, requests)."""
        deadline = time.monotonic() + seconds
        while (left := deadline - time.monotonic()) > 0:
            try:
                self._note(json.loads(self._ws.recv(timeout=left)))
            except TimeoutError:
                return

    # ----------------------------------------------------------------------------------------------- page
    def evaluate(self, expression: str) -> Any:
        """The value of a JavaScript expression in the page (promises awaited)."""
        out = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True, "awaitPromise": True})
        if "exceptionDetails" in out:
            raise RuntimeError(f"{expression!r}: {out['exceptionDetails'].get('text')}")
        return out["result"].get("value")

    def open(self, url: str) -> None:
        """Navigate and wait until the document has loaded."""
        self.call("Page.navigate", {"url": url})
        self.wait_for("document.readyState === 'complete'")

    def wait_for(self, expression: str, timeout: float | None = None) -> Any:
        """Poll ``expression`` until it is truthy; its value."""
        deadline = time.monotonic() + (timeout or self.timeout)
        while time.monotonic() < deadline:
            value = self.evaluate(expression)
            if value:
                return value
            self.pump(0.1)
        raise TimeoutError(f"{expression!r} stayed false")

    def click(self, x: float, y: float) -> None:
        """A left click at viewport coordinates."""
        for kind in ("mousePressed", "mouseReleased"):
            self.call("Input.dispatchMouseEvent", {"type": kind, "x": x, "y": y, "button": "left", "clickCount": 1})

    def screenshot(self, clip: dict[str, float] | None = None) -> bytes:
        """A PNG of the viewport, or of ``clip`` (``x, y, width, height``)."""
        params: dict[str, Any] = {"format": "png"}
        if clip is not None:
            params["clip"] = {**clip, "scale": 1}
        return base64.b64decode(self.call("Page.captureScreenshot", params)["data"])

    def close(self) -> None:
        try:
            self._ws.close()
        finally:
            self._proc.terminate()
            try:
                self._proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
            shutil.rmtree(self._profile, ignore_errors=True)

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def file_url(path: str | os.PathLike) -> str:
    return Path(path).resolve().as_uri()


#: Counts the distinct colours of the explorer's heatmap canvas (every fourth pixel).
_CANVAS_COLOURS = """(() => { const c = document.getElementById('map');
  const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; const s = new Set();
  for (let i = 0; i < d.length; i += 16) s.add((d[i] << 16) | (d[i + 1] << 8) | d[i + 2]); return s.size; })()"""

#: Viewport coordinates of the centre of the first cell with a precomputed replay, and the cell.
_FIRST_ENTRY = """(() => { const k = +Object.keys(D.entries)[0]; const [x, y] = cellXY(k);
  const r = canvas.getBoundingClientRect(); return [r.left + x + CW / 2, r.top + y + CH / 2, k]; })()"""

_IMAGES_READY = """(() => { const im = [...document.querySelectorAll('#pair img')];
  return im.length > 0 && im.every(i => i.complete && i.naturalWidth > 0) ? im.length : 0; })()"""

_FIRST_IMAGE = """(() => { const r = document.querySelector('#pair img').getBoundingClientRect();
  return {x: r.left, y: r.top, width: r.width, height: r.height}; })()"""


def distinct_colours(png: bytes) -> int:
    """Distinct colours of a PNG (a blank screenshot has one or two)."""
    import io

    from PIL import Image

    colours = Image.open(io.BytesIO(png)).convert("RGB").getcolors(maxcolors=1 << 20)
    return len(colours or [])


def explorer_walkthrough(browser: Browser, page: str | os.PathLike, timeout: float = 120.0) -> dict[str, Any]:
    """Open an explorer page, click its first precomputed cell and film the replay.

    Returns:
        ``heatmap_colours`` (distinct colours on the canvas), ``cell`` (the cell clicked), ``images`` (replays
        shown), ``first``/``second`` (PNG screenshots of the first replay, the second taken once it differs from
        the first, or at ``timeout``), ``page`` (a PNG of the whole viewport after the click).
    """
    browser.open(file_url(page))
    colours = browser.evaluate(_CANVAS_COLOURS)
    x, y, cell = browser.evaluate(_FIRST_ENTRY)
    browser.click(x, y)
    images = browser.wait_for(_IMAGES_READY, timeout)
    clip = browser.evaluate(_FIRST_IMAGE)
    first = browser.screenshot(clip)
    second = first
    deadline = time.monotonic() + timeout
    while second == first and time.monotonic() < deadline:
        browser.pump(0.25)
        second = browser.screenshot(clip)
    browser.pump(0.2)
    return {"heatmap_colours": colours, "cell": cell, "images": images, "first": first, "second": second,
            "page": browser.screenshot()}


#: Viewport coordinates of the first occupied cell without a precomputed replay, and the cell.
_FIRST_WITHOUT_ENTRY = """(() => { const c = D.objective.findIndex((v, i) => v !== null && !D.entries[String(i)]);
  if (c < 0) return null; const [x, y] = cellXY(c); const r = canvas.getBoundingClientRect();
  return [r.left + x + CW / 2, r.top + y + CH / 2, c]; })()"""


def served_walkthrough(browser: Browser, url: str, timeout: float = 300.0) -> dict[str, Any]:
    """Open a served explorer page (``pdiff explore --serve``), click an occupied cell that has no precomputed
    replay, and wait for the server's replay.

    Returns:
        ``cell`` (clicked), ``images`` (replays shown), ``screenshot`` (PNG of the first replay).
    """
    browser.open(url)
    x, y, cell = browser.evaluate(_FIRST_WITHOUT_ENTRY)
    browser.click(x, y)
    images = browser.wait_for(_IMAGES_READY, timeout)
    return {"cell": cell, "images": images, "screenshot": browser.screenshot(browser.evaluate(_FIRST_IMAGE))}
