"""The service under test: the real app on uvicorn on 127.0.0.1 (a free port) in a thread, with
known tokens, and a client that follows a run's Server-Sent Events and answers its prompts."""

from __future__ import annotations

import json
import socket
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import httpx
import uvicorn

from drivers.station_file import StationFile
from service.app import create_app
from service.settings import Role, ServiceSettings, Token
from simulators.scene import load_scenario

TOKENS = {role: Token(name=f"{role.value}-user", role=role, token=f"{role.value}-token-0123456789abcdef")
          for role in Role}


def wait_for(predicate: Callable[[], Any], timeout_s: float = 120, what: str = "condition") -> Any:
    """Poll ``predicate`` every 0.1 s until it gives something true (returned); AssertionError after
    ``timeout_s`` (a safety net for a hung service, not a timing assertion)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now (for a server started as a subprocess)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def headers(role: Role | None) -> dict[str, str]:
    return {} if role is None else {"Authorization": f"Bearer {TOKENS[role].token}"}


def brisk(name: str, seed: int = 1):
    """The scenario with a turntable at 90 deg/s, so tests do not wait on 20 deg/s moves."""
    return load_scenario(name, seed).with_brisk_turntable()


class ServiceThread:
    """``with ServiceThread(tmp_path, [station_file]) as svc: svc.client(Role.admin).get(...)``."""

    def __init__(self, root: Path, stations: list[StationFile], *, worker_options: dict | None = None,
                 **settings: Any) -> None:
        self.settings = ServiceSettings(db=root / "runs.sqlite", runs_root=root / "runs",
                                        tokens=list(TOKENS.values()), **settings)
        self.app = create_app(self.settings, stations, worker_options=worker_options)
        self.hub = self.app.state.hub
        self.server = uvicorn.Server(uvicorn.Config(self.app, host="127.0.0.1", port=0, log_level="warning",
                                                    access_log=False))
        self._thread = threading.Thread(target=self.server.run, name="service", daemon=True)
        self.url = ""

    def __enter__(self) -> "ServiceThread":
        self._thread.start()
        deadline = time.monotonic() + 30
        while not self.server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("the service did not start")
            time.sleep(0.02)
        port = self.server.servers[0].sockets[0].getsockname()[1]
        self.url = f"http://127.0.0.1:{port}"
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self._thread.join(60)

    def client(self, role: Role | None = Role.admin, **kwargs: Any) -> httpx.Client:
        return httpx.Client(base_url=self.url, headers=headers(role), timeout=kwargs.pop("timeout", 60), **kwargs)


def sse_events(url: str, role: Role, *, after: int = 0, timeout_s: float = 600) -> Iterator[dict]:
    """The events of a Server-Sent Events stream, parsed, until the server ends it."""
    with httpx.stream("GET", url, params={"after": after}, headers=headers(role),
                      timeout=httpx.Timeout(timeout_s, connect=10)) as response:
        response.raise_for_status()
        event: dict[str, Any] = {}
        for line in response.iter_lines():
            if not line:
                if "data" in event:
                    yield {**json.loads(event["data"]), "id": event.get("id")}
                event = {}
            elif line.startswith(":"):
                continue
            else:
                key, _, value = line.partition(":")
                event[key] = value[1:] if value.startswith(" ") else value


def follow_run(svc: ServiceThread, run_id: str, *, on_event: Callable[[dict], None] | None = None,
               answer: Callable[[dict], dict | None] | None = None) -> list[dict]:
    """Follow a run to its end over SSE, answering each operator prompt through the REST API
    (``answer(event)`` gives the inputs; default {}); returns every event seen."""
    seen: list[dict] = []
    with svc.client(Role.technician) as tech:
        for ev in sse_events(f"{svc.url}/api/runs/{run_id}/events/stream", Role.viewer):
            seen.append(ev)
            if on_event is not None:
                on_event(ev)
            if ev["type"] == "operator_prompt":
                inputs = answer(ev) if answer is not None else {}
                if inputs is not None:
                    r = tech.post(f"/api/runs/{run_id}/confirm", json={"step": ev["payload"]["step"], "inputs": inputs})
                    assert r.status_code in (200, 409), r.text
    return seen
