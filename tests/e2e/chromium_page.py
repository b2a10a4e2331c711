"""Open a local HTML file in headless Chromium (the Debian package, found on PATH) and
drive it over the DevTools protocol with websocket-client: console messages, uncaught
exceptions and failed loads are collected, so is the URL of every request the page makes,
JavaScript is evaluated in the page, and a full-page screenshot is taken. No network: only
``file://`` pages and the browser's own loopback DevTools port. WebGL draws in software
(SwiftShader: headless, no GPU)."""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "chrome")


def find_chromium() -> str | None:
    for name in CANDIDATES:
        path = shutil.which(name)
        if path:
            return path
    return None


class Page:
    """A headless Chromium with one page; use as a context manager."""

    def __init__(self, binary: str, timeout: float = 60.0, width: int = 1280, height: int = 900):
        self.binary, self.timeout = binary, timeout
        self.width, self.height = width, height
        self.errors: list[str] = []
        self.requests: list[str] = []
        self._id = 0

    def __enter__(self) -> "Page":
        import websocket

        self._profile = tempfile.mkdtemp(prefix="exutorso-chromium-")
        args = [self.binary, "--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader", "--no-first-run",
                "--disable-extensions", "--disable-background-networking", "--disable-sync",
                "--remote-debugging-port=0", "--remote-allow-origins=*", f"--user-data-dir={self._profile}",
                f"--window-size={self.width},{self.height}", "about:blank"]
        self._proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        port_file = Path(self._profile) / "DevToolsActivePort"
        t0 = time.monotonic()
        while not (port_file.is_file() and len(port_file.read_text().splitlines()) >= 2):
            if self._proc.poll() is not None:
                raise RuntimeError(f"{self.binary} exited with {self._proc.returncode} before opening DevTools")
            if time.monotonic() - t0 > self.timeout:
                raise TimeoutError(f"{self.binary}: no DevTools port after {self.timeout} s")
            time.sleep(0.1)
        port = int(port_file.read_text().splitlines()[0])
        self._ws = websocket.create_connection(f"ws://127.0.0.1:{port}" + port_file.read_text().splitlines()[1],
                                               timeout=self.timeout, suppress_origin=True)
        target = self.call("Target.createTarget", url="about:blank")["targetId"]
        self._session = self.call("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
        for domain in ("Page", "Runtime", "Log", "Network"):
            self.call(f"{domain}.enable", session=True)
        return self

    def __exit__(self, *exc) -> None:
        try:
            self._ws.close()
        finally:
            self._proc.terminate()
            try:
                self._proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._proc.kill()
            shutil.rmtree(self._profile, ignore_errors=True)

    # -------------------------------------------------------------- protocol
    def _event(self, msg: dict) -> None:
        m, p = msg.get("method"), msg.get("params", {})
        if m == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
            self.errors.append("console: " + " ".join(str(a.get("value", a.get("description", ""))) for a in p["args"]))
        elif m == "Runtime.exceptionThrown":
            d = p.get("exceptionDetails", {})
            self.errors.append("exception: " + str(d.get("exception", {}).get("description", d.get("text"))))
        elif m == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
            self.errors.append("log: " + p["entry"].get("text", ""))
        elif m == "Network.loadingFailed":
            self.errors.append(f"load failed: {p.get('errorText')} ({p.get('type')})")
        elif m == "Network.requestWillBeSent":
            self.requests.append(p.get("request", {}).get("url", ""))

    def call(self, method: str, session: bool = False, **params) -> dict:
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params}
        if session:
            msg["sessionId"] = self._session
        self._ws.send(json.dumps(msg))
        t0 = time.monotonic()
        while True:
            reply = json.loads(self._ws.recv())
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"DevTools {method}: {reply['error']}")
                return reply.get("result", {})
            self._event(reply)
            if time.monotonic() - t0 > self.timeout:
                raise TimeoutError(f"DevTools {method}: no reply in {self.timeout} s")

    def wait_event(self, method: str) -> dict:
        t0 = time.monotonic()
        while time.monotonic() - t0 < self.timeout:
            msg = json.loads(self._ws.recv())
            self._event(msg)
            if msg.get("method") == method:
                return msg.get("params", {})
        raise TimeoutError(f"DevTools: no {method} in {self.timeout} s")

    # -------------------------------------------------------------- page
    def open(self, path: str | os.PathLike) -> None:
        self.call("Page.navigate", session=True, url=Path(path).resolve().as_uri())
        self.wait_event("Page.loadEventFired")

    def evaluate(self, expression: str):
        r = self.call("Runtime.evaluate", session=True, expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"page script failed: {r['exceptionDetails']}")
        return r["result"].get("value")

    def wait_for(self, expression: str, timeout: float | None = None) -> None:
        """Evaluate ``expression`` until it is true (events are collected meanwhile)."""
        t0 = time.monotonic()
        while not self.evaluate(expression):
            if time.monotonic() - t0 > (timeout or self.timeout):
                raise TimeoutError(f"page: {expression} not true after {timeout or self.timeout} s")
            time.sleep(0.1)

    def screenshot(self, path: str | os.PathLike, full_page: bool = True) -> Path:
        params = {"format": "png"}
        if full_page:
            params["captureBeyondViewport"] = True
            m = self.call("Page.getLayoutMetrics", session=True)["cssContentSize"]
            params["clip"] = {"x": 0, "y": 0, "width": m["width"], "height": m["height"], "scale": 1}
        data = self.call("Page.captureScreenshot", session=True, **params)["data"]
        out = Path(path)
        out.write_bytes(base64.b64decode(data))
        return out
