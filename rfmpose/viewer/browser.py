"""Headless Chromium driven over the DevTools protocol: load the viewer's page, read its scene
tree, take a screenshot. Used by ``rfmpose view --screenshot`` and the viewer's tests.

The page's scene tree is what the browser received from the viser server (viser's client exposes
it as ``window.__viserSceneTree`` for end-to-end tests): node name → message type
(``PointCloudMessage``, ``LineSegmentsMessage``, ...).
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import signal
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any

from rfmpose.errors import UserError

#: Environment variable naming the Chromium binary (else the first of :data:`NAMES` on PATH).
CHROMIUM_ENV = "RFMPOSE_CHROMIUM"
NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")

#: JavaScript giving the page's scene tree as ``[[name, message type], ...]`` (null before the
#: viewer's client has started).
SCENE_TREE_JS = """(() => {
  const tree = window.__viserSceneTree;
  if (!tree) return null;
  return Object.entries(tree.getState()).map(([name, node]) =>
    [name, node && node.message ? node.message.type : null]);
})()"""

#: JavaScript that removes viser's pop-up notifications (e.g. "Software WebGL rendering
#: detected" in a headless browser) before a screenshot.
HIDE_NOTIFICATIONS_JS = """(() => {
  const found = document.querySelectorAll('[class*="Notification-root"], [class*="Notifications-root"]');
  found.forEach(el => el.remove());
  return found.length;
})()"""


#: JavaScript giving the number of label glyphs the page draws (instances of viser's glyph
#: meshes, the ones whose material samples a glyph atlas).
LABEL_GLYPHS_JS = """(() => {
  const scene = window.__viserMutable && window.__viserMutable.scene;
  if (!scene) return -1;
  let count = 0;
  scene.traverse(o => {
    const uniforms = o.material && o.material.uniforms;
    if (uniforms && uniforms.uAtlas && o.geometry && o.geometry.isInstancedBufferGeometry) {
      count += o.geometry.instanceCount || 0;
    }
  });
  return count;
})()"""


def find_chromium() -> str | None:
    """The Chromium binary: ``$RFMPOSE_CHROMIUM``, else the first of :data:`NAMES` on PATH."""
    named = os.environ.get(CHROMIUM_ENV)
    if named:
        return named if Path(named).is_file() else None
    for name in NAMES:
        found = shutil.which(name)
        if found:
            return found
    return None


def require_chromium() -> str:
    """The Chromium binary, or a one-line error saying how to install it.

    Raises:
        UserError: No Chromium.
    """
    found = find_chromium()
    if found is None:
        raise UserError(f"no Chromium found (tried ${CHROMIUM_ENV}, {', '.join(NAMES)}); install it "
                        f"(apt-get install chromium, as tools/setup.sh does) or set {CHROMIUM_ENV}=/path")
    return found


class BrowserError(RuntimeError):
    """Chromium did not start, or a DevTools call failed."""


class HeadlessBrowser:
    """A headless Chromium with one page, as a context manager.

    Args:
        width: Viewport width (px).
        height: Viewport height (px).
        binary: Chromium binary (default: :func:`find_chromium`).
        timeout: Seconds to wait for Chromium to start.

    Raises:
        UserError: No Chromium.
        BrowserError: It did not start.
    """

    def __init__(self, width: int = 1600, height: int = 1000, binary: str | None = None, timeout: float = 30.0) -> None:
        self.binary = binary or require_chromium()
        self.width, self.height, self.timeout = int(width), int(height), float(timeout)
        self.profile = tempfile.mkdtemp(prefix="rfmpose_chromium_")
        self.process: subprocess.Popen | None = None
        self.socket: Any = None
        self.next_id = 0

    def __enter__(self) -> "HeadlessBrowser":
        try:
            self._start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def _start(self) -> None:
        from websockets.sync.client import connect

        args = [self.binary, "--headless=new", "--remote-debugging-port=0", f"--user-data-dir={self.profile}",
                f"--window-size={self.width},{self.height}", "--hide-scrollbars", "--no-first-run",
                "--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--mute-audio", "about:blank"]
        if hasattr(os, "geteuid") and os.geteuid() == 0:
            args.insert(1, "--no-sandbox")  # Chromium refuses to run as root with its sandbox
        # A session of its own, so that closing ends its helper processes (renderer, GPU) too.
        self.process = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                        start_new_session=True)
        port_file = Path(self.profile) / "DevToolsActivePort"
        deadline = time.monotonic() + self.timeout
        while not (port_file.is_file() and len(port_file.read_text().splitlines()) >= 2):
            if self.process.poll() is not None or time.monotonic() > deadline:
                raise BrowserError(f"{self.binary} did not start (exit code {self.process.poll()})")
            time.sleep(0.05)
        port = port_file.read_text().splitlines()[0].strip()
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as response:
            pages = [t for t in json.load(response) if t.get("type") == "page"]
        if not pages:
            raise BrowserError(f"{self.binary} opened no page")
        self.socket = connect(pages[0]["webSocketDebuggerUrl"], max_size=None, open_timeout=10)
        self.call("Page.enable")
        self.call("Emulation.setDeviceMetricsOverride", width=self.width, height=self.height,
                  deviceScaleFactor=1, mobile=False)

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        """One DevTools call; returns its ``result``.

        Raises:
            BrowserError: The call failed.
        """
        self.next_id += 1
        self.socket.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:  # skip the events until the answer
            message = json.loads(self.socket.recv(timeout=60))
            if message.get("id") == self.next_id:
                if "error" in message:
                    raise BrowserError(f"{method}: {message['error'].get('message')}")
                return message.get("result", {})

    def open(self, url: str) -> None:
        """Load ``url`` in the page."""
        self.call("Page.navigate", url=url)

    def evaluate(self, expression: str) -> Any:
        """The value of a JavaScript expression in the page (promises awaited).

        Raises:
            BrowserError: It threw.
        """
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in result:
            raise BrowserError(f"JavaScript error: {result['exceptionDetails'].get('text')}")
        return result.get("result", {}).get("value")

    def scene_tree(self) -> dict[str, str | None] | None:
        """The page's scene tree: node name → message type (None before viser's client runs)."""
        nodes = self.evaluate(SCENE_TREE_JS)
        return None if nodes is None else {name: kind for name, kind in nodes}

    def wait_for_nodes(self, names: list[str], timeout: float = 60.0) -> dict[str, str | None]:
        """Wait until the page's scene tree holds every one of ``names``; returns the tree.

        Raises:
            BrowserError: Not within ``timeout`` seconds (naming what is missing).
        """
        deadline = time.monotonic() + timeout
        tree: dict[str, str | None] | None = None
        while time.monotonic() < deadline:
            tree = self.scene_tree()
            if tree is not None and all(name in tree for name in names):
                return tree
            time.sleep(0.2)
        missing = [n for n in names if tree is None or n not in tree]
        raise BrowserError(f"the page did not show {len(missing)} of {len(names)} scene nodes within "
                           f"{timeout:g} s (e.g. {missing[:3]})")

    def label_glyphs(self) -> int:
        """Glyphs of labels the page draws now (-1 before viser's client runs)."""
        return int(self.evaluate(LABEL_GLYPHS_JS))

    def redraw(self) -> None:
        """Make the page draw a frame: viser renders on demand, and a resize event is a demand."""
        self.evaluate("window.dispatchEvent(new Event('resize'))")
        self.evaluate("new Promise(r => requestAnimationFrame(() => requestAnimationFrame(() => r(true))))")

    def screenshot(self, glyphs: int = 0, timeout: float = 60.0) -> bytes:
        """A PNG of the page without pop-up notifications, once it draws ``glyphs`` label glyphs
        (viser rasterises them over several frames) and then one more frame.

        Raises:
            BrowserError: The labels did not appear within ``timeout`` seconds.
        """
        self.evaluate(HIDE_NOTIFICATIONS_JS)
        deadline = time.monotonic() + timeout
        self.redraw()
        while self.label_glyphs() < glyphs:
            if time.monotonic() > deadline:
                raise BrowserError(f"the page drew {self.label_glyphs()} of {glyphs} label glyphs within {timeout:g} s")
            self.redraw()
        self.redraw()
        return base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])

    def _signal(self, sig: int) -> None:
        """Send ``sig`` to Chromium's process group (its own session, see :meth:`_start`)."""
        try:
            os.killpg(self.process.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def close(self) -> None:
        """Close the connection, end Chromium, remove its profile folder."""
        if self.socket is not None:
            try:
                self.socket.close()
            except Exception:  # already gone
                pass
            self.socket = None
        if self.process is not None:
            self._signal(signal.SIGTERM)
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._signal(signal.SIGKILL)
                self.process.wait()
        self.process = None
        shutil.rmtree(self.profile, ignore_errors=True)
