"""For tests/test_browser.py: `mfns serve` as a subprocess on 127.0.0.1 and Debian's Chromium under Playwright.

Never `playwright install` (it downloads): the browser is Debian's /usr/bin/chromium.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

ROOT = Path(__file__).resolve().parents[1]
SCREENSHOTS = ROOT / "tests" / "artifacts" / "screenshots"
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run", "--disable-quic"]
TOKENS = {"technician": "tech-token-0123456789", "admin": "admin-token-0123456789",
          "viewer": "viewer-token-0123456789"}
NAMES = {"technician": "tech", "admin": "boss", "viewer": "viewer"}


VIEWPORT = {"width": 1366, "height": 768}
SAFETY_MS = 120_000
"""ms, for one wait: only a hung service takes this long (a safety net, never an assertion about speed)."""


@contextlib.contextmanager
def chromium():  # noqa: ANN201 - a playwright Browser
    """Debian's Chromium driven by Playwright (the browser tests never `playwright install`)."""
    import playwright.sync_api as playwright_sync
    import pytest

    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} is missing: the browser tests use Debian's chromium (apt-get install chromium); "
                    "never `playwright install`")
    with playwright_sync.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        try:
            yield browser
        finally:
            browser.close()


@contextlib.contextmanager
def new_page(browser, base_url: str, *, safety_ms: int = SAFETY_MS):  # noqa: ANN001, ANN201 - a playwright Page
    """A page in a context of its own that reaches nothing but 127.0.0.1, with every wait bounded by
    ``safety_ms``; ``page.errors`` collects the page's errors and console errors."""
    import re

    import playwright.sync_api as playwright_sync

    context = browser.new_context(viewport=VIEWPORT, base_url=base_url)
    context.route(re.compile(r"^(?!https?://127\.0\.0\.1[:/]).*"), lambda route: route.abort())
    page = context.new_page()
    page.set_default_timeout(safety_ms)
    playwright_sync.expect.set_options(timeout=safety_ms)
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" and "Failed to load resource" not in m.text
            else None)
    page.errors = errors
    try:
        yield page
    finally:
        context.close()


@dataclass
class Service:
    url: str
    process: subprocess.Popen
    log: Path

    def api(self, path: str, token: str | None = TOKENS["technician"], body: object = None,
            method: str | None = None) -> tuple[int, object]:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        data = None
        if body is not None:
            data, headers["Content-Type"] = json.dumps(body).encode(), "application/json"
        req = urllib.request.Request(self.url + path, data=data, headers=headers, method=method)
        try:
            with urllib.request.urlopen(req, timeout=30) as r:
                return r.status, json.loads(r.read() or b"null")
        except urllib.error.HTTPError as exc:
            return exc.code, json.loads(exc.read() or b"null")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def mfns_command() -> list[str]:
    exe = Path(sys.executable).with_name("mfns")
    if exe.exists():
        return [str(exe)]
    found = shutil.which("mfns")
    return [found] if found else [sys.executable, "-m", "cli.main"]


@contextlib.contextmanager
def running_service(workdir: Path, *, scenario: str = "paper-misaligned", timeout_s: float = 60.0) -> Iterator[Service]:
    """`mfns serve` with its own simulated station (any free ports), a fast turntable, three tokens."""
    port = free_port()
    env = {**os.environ, "MFNS_TOKENS": json.dumps([{"name": NAMES[r], "role": r, "token": t} for r, t in TOKENS.items()])}
    log = workdir / "serve.log"
    cmd = mfns_command() + ["serve", "--host", "127.0.0.1", "--port", str(port), "--sim-modbus-port", "0",
                            "--sim-control-port", "0", "--sim-brisk", "--scenario", scenario, "--log-level", "info"]
    with open(log, "wb") as out:
        process = subprocess.Popen(cmd, cwd=workdir, env=env, stdout=out, stderr=subprocess.STDOUT)
    service = Service(f"http://127.0.0.1:{port}", process, log)
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            if process.poll() is not None:
                raise RuntimeError(f"mfns serve exited with {process.returncode}:\n{log.read_text(errors='replace')[-3000:]}")
            with contextlib.suppress(OSError):
                if service.api("/api/health", None)[0] == 200:
                    break
            if time.monotonic() > deadline:
                raise RuntimeError(f"mfns serve did not answer /api/health in {timeout_s:g} s:\n"
                                   f"{log.read_text(errors='replace')[-3000:]}")
            time.sleep(0.2)
        yield service
    finally:
        process.terminate()
        try:
            process.wait(30)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(10)
