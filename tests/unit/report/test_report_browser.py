"""The report opens in headless Chromium with no console errors and every image loaded.

Chromium is driven over the DevTools protocol: console messages, uncaught exceptions and log entries
(e.g. a resource that failed to load) are collected while the page loads, then every image's
``complete`` and ``naturalWidth`` are read. CI (CI=true) must have chromium; elsewhere the test is
skipped when it is absent.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
import urllib.request
from pathlib import Path

import pytest

from wamival.cli import main

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync")


def _chromium() -> str:
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    # under CI=true the suite's conftest turns this skip into a failure
    pytest.skip("chromium is not installed (apt-get install chromium); CI runs this test")


class Browser:
    """One headless Chromium with a DevTools websocket to its first page."""

    def __init__(self, binary: str, profile: Path) -> None:
        import websocket

        self.process = subprocess.Popen(
            [binary, *FLAGS, f"--user-data-dir={profile}", "--remote-debugging-port=0", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )
        port_file = profile / "DevToolsActivePort"
        deadline = time.monotonic() + 60
        while not (port_file.exists() and port_file.read_text().strip()):
            if time.monotonic() > deadline or self.process.poll() is not None:
                self.close()
                raise RuntimeError("chromium did not open its DevTools port")
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        pages = []
        while not pages:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as response:
                pages = [t for t in json.load(response) if t["type"] == "page"]
            if not pages:
                time.sleep(0.1)
        self.socket = websocket.create_connection(pages[0]["webSocketDebuggerUrl"], timeout=30,
                                                  suppress_origin=True)
        self.next_id = 0
        self.events: list[dict] = []

    def send(self, method: str, **params) -> dict:
        self.next_id += 1
        self.socket.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            message = json.loads(self.socket.recv())
            if message.get("id") == self.next_id:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message["result"]
            self.events.append(message)

    def wait_for(self, event: str, timeout: float = 30.0) -> None:
        if any(e.get("method") == event for e in self.events):
            return
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            message = json.loads(self.socket.recv())
            self.events.append(message)
            if message.get("method") == event:
                return
        raise TimeoutError(f"no {event} within {timeout} s")

    def open(self, url: str) -> dict:
        """Load ``url``; return its console errors and the load state of its images."""
        self.events.clear()
        for domain in ("Page", "Runtime", "Log"):
            self.send(f"{domain}.enable")
        self.send("Page.navigate", url=url)
        self.wait_for("Page.loadEventFired")
        state = self.send(
            "Runtime.evaluate", returnByValue=True,
            expression="JSON.stringify(Array.from(document.images).map("
                       "i => ({src: i.src.slice(0, 40), ok: i.complete && i.naturalWidth > 0})))",
        )
        images = json.loads(state["result"]["value"])
        self.send("Runtime.evaluate", expression="0")  # flush events queued behind the load
        errors = []
        for e in self.events:
            method, params = e.get("method"), e.get("params", {})
            if method == "Runtime.consoleAPICalled" and params.get("type") in ("error", "assert"):
                errors.append(str(params.get("args")))
            elif method == "Runtime.exceptionThrown":
                errors.append(str(params.get("exceptionDetails")))
            elif method == "Log.entryAdded" and params["entry"].get("level") == "error":
                errors.append(params["entry"].get("text", "") + " " + params["entry"].get("url", ""))
        return {"errors": errors, "images": images}

    def close(self) -> None:
        if getattr(self, "socket", None) is not None:
            self.socket.close()
        self.process.terminate()
        try:
            self.process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()


@pytest.fixture
def browser(tmp_path):
    binary = _chromium()
    pytest.importorskip("websocket", reason="websocket-client (the dev extra) drives chromium")
    profile = tmp_path / "chromium-profile"
    profile.mkdir()
    b = Browser(binary, profile)
    yield b
    b.close()


@pytest.mark.slow
def test_report_opens_without_console_errors_and_with_every_image(campaign_dir, browser):
    assert main(["report", str(campaign_dir)]) == 0
    index = campaign_dir / "report" / "index.html"
    result = browser.open(index.resolve().as_uri())
    assert result["errors"] == []
    assert len(result["images"]) == 9
    assert all(image["ok"] for image in result["images"]), result["images"]

    # the harness sees what it is meant to catch: a missing image and a script error
    broken = index.parent / "broken.html"
    broken.write_text('<!DOCTYPE html><html><head><meta charset="utf-8"><link rel="icon" href="data:,">'
                      '</head><body><img src="missing.png"><script>console.error("boom")</script>'
                      "</body></html>", encoding="utf-8")
    bad = browser.open(broken.resolve().as_uri())
    assert [image["ok"] for image in bad["images"]] == [False]
    assert any("boom" in e for e in bad["errors"])
    assert any("missing.png" in e for e in bad["errors"])
