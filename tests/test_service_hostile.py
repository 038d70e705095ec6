"""Issue 14: what a hostile or careless client sends gets a 4xx with a JSON reason, never a 5xx;
a finished run's stream ends; a link planted in a run folder is never followed; a dropped
stream lets go of what it held; a jog during a paused run says what to do."""

from __future__ import annotations

import logging
import os
import time
from collections import Counter

import httpx
import pytest

from service.settings import Role
from service_helpers import ServiceThread, brisk, headers, wait_for
from simulators.station import StationThread

FAST = {"skip": ["levelling", "laser_alignment", "free_frames"], "turntable_frames_per_camera": 8}


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    with StationThread(brisk("paper", 6), 6) as st, \
            ServiceThread(tmp_path_factory.mktemp("hostile"), [st.station_file()]) as s:
        yield s


def _state(c, run_id):
    return c.get(f"/api/runs/{run_id}").json()["state"]


@pytest.fixture(scope="module")
def finished_run(svc):
    """A run that started (its folder exists, it waited for the operator) and was aborted."""
    with svc.client(Role.technician) as c:
        run_id = c.post("/api/runs", json={"config": FAST}).json()["id"]
        wait_for(lambda: _state(c, run_id) == "waiting_for_operator", what="the preparation prompt")
        assert c.post(f"/api/runs/{run_id}/abort").status_code == 200
        wait_for(lambda: _state(c, run_id) == "aborted", what="the abort")
    return run_id


@pytest.mark.parametrize("when", ["9999-12-31T23:59:59-23:59", "0001-01-01T00:00:00+23:59"])
def test_a_schedule_outside_utc_years_is_422_and_creates_nothing(svc, when):
    with svc.client(Role.scheduler) as c:
        before = len(c.get("/api/runs").json())
        r = c.post("/api/runs", json={"config": FAST, "scheduled_for": when})
        assert r.status_code == 422 and "outside years 1..9999" in r.json()["message"], r.text
        assert len(c.get("/api/runs").json()) == before


@pytest.mark.parametrize("skip", [["preparation", "levelling", "laser_alignment", "free_frames", "turntable_capture",
                                   "solve", "verify", "report"], ["solve"], ["turntable_capture", "solve", "report"]])
def test_a_run_that_would_end_done_without_a_result_is_refused(svc, skip):
    with svc.client(Role.technician) as c:
        before = len(c.get("/api/runs").json())
        r = c.post("/api/runs", json={"config": {"skip": skip}})
        assert r.status_code == 422 and "without a result" in r.json()["message"], r.text
        assert len(c.get("/api/runs").json()) == before


def test_a_post_without_content_type_is_415_naming_json(svc):
    with svc.client(Role.technician) as c:
        r = c.post("/api/runs", content=b'{"config": {}}')
        assert r.status_code == 415 and "application/json" in r.json()["message"], r.text
        r = c.post("/api/runs", content=b'{"config": {}}', headers={"Content-Type": "text/plain"})
        assert r.status_code == 415 and "text/plain" in r.json()["message"]


def test_a_huge_run_id_is_not_echoed_in_the_404(svc):
    import http.client
    import json
    from urllib.parse import urlsplit

    huge = "r" * 100_000  # longer than httpx allows in a URL: sent with http.client
    where = urlsplit(svc.url)
    for path in (f"/api/runs/{huge}", f"/api/runs/{huge}/events", f"/api/runs/{huge}/files/run.log"):
        conn = http.client.HTTPConnection(where.hostname, where.port, timeout=30)
        try:
            conn.request("GET", path, headers=headers(Role.viewer))
            r = conn.getresponse()
            body = json.loads(r.read())
        finally:
            conn.close()
        assert r.status == 404 and len(body["message"]) < 300, (path, r.status, len(str(body)))
        assert "100000 characters" in body["message"]


def _stream(svc, run_id, **kw) -> list[str]:
    """The raw lines of the run's SSE stream until the server ends it (a 30 s read timeout if it never does)."""
    with httpx.stream("GET", f"{svc.url}/api/runs/{run_id}/events/stream", headers={**headers(Role.viewer), **kw},
                      timeout=httpx.Timeout(30, connect=10)) as r:
        assert r.status_code == 200
        return list(r.iter_lines())


def test_a_finished_runs_stream_resumed_at_its_last_event_ends_at_once(svc, finished_run):
    with svc.client(Role.viewer) as c:
        events = c.get(f"/api/runs/{finished_run}/events").json()
    last = events[-1]["seq"]
    assert events[-1]["type"] == "state" and events[-1]["payload"]["state"] == "aborted"
    assert not [line for line in _stream(svc, finished_run, **{"Last-Event-ID": str(last)}) if line.startswith("id:")]
    # resumed two events before its end: those two, then the end
    ids = [line for line in _stream(svc, finished_run, **{"Last-Event-ID": str(last - 2)}) if line.startswith("id:")]
    assert ids == [f"id: {last - 1}", f"id: {last}"]
    ids = [line for line in _stream(svc, finished_run) if line.startswith("id:")]
    assert ids == [f"id: {e['seq']}" for e in events]


def test_a_link_planted_in_a_run_folder_is_never_served(svc, finished_run, tmp_path):
    record = svc.hub.store.get_run(finished_run)
    folder = next(iter(svc.hub.workers.values())).engine.folder_of(record)
    secret = tmp_path / "secret.txt"
    secret.write_text("the server's own file\n")
    for name in ("result.json", "camera-evil.yml"):
        (folder / name).unlink(missing_ok=True)
        os.symlink(secret, folder / name)
    with svc.client(Role.viewer) as c:
        files = c.get(f"/api/runs/{finished_run}").json()["files"]
        assert "result.json" not in files and "camera-evil.yml" not in files
        for name in ("result.json", "camera-evil.yml"):
            r = c.get(f"/api/runs/{finished_run}/files/{name}")
            assert r.status_code == 404 and "server's own" not in r.text
        r = c.get(f"/api/runs/{finished_run}/result")
        assert "server's own" not in r.text


def test_a_jog_while_the_run_is_paused_says_the_run_owns_the_station_until_it_ends(svc):
    name = next(iter(svc.hub.workers))
    with svc.client(Role.technician) as c:
        run_id = c.post("/api/runs", json={"config": FAST}).json()["id"]
        wait_for(lambda: _state(c, run_id) == "waiting_for_operator", what="the preparation prompt")
        assert c.post(f"/api/runs/{run_id}/pause").status_code == 200
        wait_for(lambda: _state(c, run_id) == "paused", what="the pause")
        r = c.post(f"/api/stations/{name}/jog", json={"main_deg": 1, "aux_deg": 0})
        message = r.json()["message"]
        assert r.status_code == 409 and "(paused)" in message and "abort it or wait for it to end" in message
        assert "pause or abort it first" not in message
        c.post(f"/api/runs/{run_id}/abort")
        wait_for(lambda: _state(c, run_id) == "aborted", what="the abort")


def test_dropped_streams_let_go_of_their_subscriptions(svc):
    import asyncio

    worker = next(iter(svc.hub.workers.values()))
    with svc.client(Role.technician) as c:
        run_id = c.post("/api/runs", json={"config": FAST}).json()["id"]
        wait_for(lambda: _state(c, run_id) == "waiting_for_operator", what="the preparation prompt")
        before = len(worker.engine._subscriptions)

        async def open_and_drop(n: int) -> None:
            async with httpx.AsyncClient(base_url=svc.url, headers=headers(Role.viewer), timeout=30,
                                         limits=httpx.Limits(max_connections=n)) as client:
                async def one() -> None:
                    async with client.stream("GET", f"/api/runs/{run_id}/events/stream") as r:
                        async for _ in r.aiter_bytes():
                            break

                await asyncio.gather(*(one() for _ in range(n)))

        asyncio.run(open_and_drop(50))
        # the run waits for the operator: no event comes that would have woken a forgotten stream
        wait_for(lambda: len(worker.engine._subscriptions) <= before, timeout_s=30, what="the subscriptions to close")
        c.post(f"/api/runs/{run_id}/abort")
        wait_for(lambda: _state(c, run_id) == "aborted", what="the abort")


class _Records(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


def _open_and_drop(url: str, path: str, n: int) -> list[int]:
    """``n`` streams of ``path`` opened at once, each dropped after its first bytes; their statuses."""
    import asyncio

    async def main() -> list[int]:
        async with httpx.AsyncClient(base_url=url, headers=headers(Role.viewer), timeout=30,
                                     limits=httpx.Limits(max_connections=n, max_keepalive_connections=0)) as client:
            async def one() -> int:
                async with client.stream("GET", path) as r:
                    async for _ in r.aiter_bytes():
                        break
                    return r.status_code

            return await asyncio.gather(*(one() for _ in range(n)))

    return asyncio.run(main())


def test_dropped_streams_of_a_long_run_end_quietly(svc):
    """100 streams dropped while the run waits (live), 100 after it ended (stored only), its history
    600 events long (a capture's progress): no "socket.send() raised exception." in the log (there
    were 2.8 to 4.8 per dropped stream while a run captured), and the stream of a client that stays
    still brings every event, once, in order."""
    with svc.client(Role.technician) as c:
        run_id = c.post("/api/runs", json={"config": FAST}).json()["id"]
        wait_for(lambda: _state(c, run_id) == "waiting_for_operator", what="the preparation prompt")
        for i in range(600):  # what a long capture leaves in the store
            svc.hub.store.append_event(run_id, "progress", {"step": "turntable_capture", "done": i, "total": 600,
                                                            "message": f"frame {i} of camera a at {i * 0.6:.1f} deg"})
        records = _Records()
        logging.getLogger("asyncio").addHandler(records)
        try:
            live = _open_and_drop(svc.url, f"/api/runs/{run_id}/events/stream", 100)
            c.post(f"/api/runs/{run_id}/abort")
            wait_for(lambda: _state(c, run_id) == "aborted", what="the abort")
            stored = _open_and_drop(svc.url, f"/api/runs/{run_id}/events/stream", 100)
            time.sleep(1.0)  # what the server writes after the drops has been written
        finally:
            logging.getLogger("asyncio").removeHandler(records)
        events = c.get(f"/api/runs/{run_id}/events", params={"limit": 10_000}).json()
    assert live == [200] * 100 and stored == [200] * 100
    assert not [m for m in records.messages if "socket.send() raised exception" in m], records.messages[:3]
    ids = [line for line in _stream(svc, run_id) if line.startswith("id:")]
    assert ids == [f"id: {e['seq']}" for e in events] and len(ids) > 600


def test_a_burst_of_posts_and_actions_on_a_capturing_run_gives_no_5xx_and_a_consistent_run(svc):
    """300 POSTs at once, 50 at a time, while the run captures: pause and resume from many clients
    (every 50th an abort), runs scheduled for later, and bodies that must be refused. No 5xx; the run
    ends aborted through allowed transitions only, its events numbered without gap, no step left
    running; the scheduled runs are queued, and aborted afterwards."""
    import asyncio

    from procedures.store import ALLOWED, RunState

    with svc.client(Role.admin) as c:
        config = {**FAST, "turntable_frames_per_camera": 40}
        run_id = c.post("/api/runs", json={"config": config}).json()["id"]
        wait_for(lambda: c.get(f"/api/runs/{run_id}").json()["prompt"], what="the preparation prompt")
        assert c.post(f"/api/runs/{run_id}/confirm", json={"step": "preparation", "inputs": {}}).status_code == 200
        wait_for(lambda: any(s["name"] == "turntable_capture" and s["state"] == "running"
                             for s in c.get(f"/api/runs/{run_id}").json()["steps"]), what="the capture")

        def request(i: int) -> tuple[str, dict | None]:
            if i % 50 == 49:
                return f"/api/runs/{run_id}/abort", None
            kind = i % 5
            if kind in (0, 1):
                return f"/api/runs/{run_id}/{'pause' if kind == 0 else 'resume'}", None
            if kind == 2:
                return "/api/runs", {"config": FAST, "scheduled_for": "2999-01-01T00:00:00Z"}
            if kind == 3:
                return "/api/runs", {"config": {"turntable_frames_per_camera": -1}}
            return f"/api/runs/{run_id}/redo", {"step": "no-such-step"}

        async def burst() -> list[tuple[str, int, str]]:
            sem = asyncio.Semaphore(50)
            async with httpx.AsyncClient(base_url=svc.url, headers=headers(Role.admin), timeout=60,
                                         limits=httpx.Limits(max_connections=50, max_keepalive_connections=0)) as a:
                async def one(i: int) -> tuple[str, int, str]:
                    path, body = request(i)
                    async with sem:
                        r = await a.post(path, json=body) if body is not None else await a.post(path)
                    return path, r.status_code, r.text

                return await asyncio.gather(*(one(i) for i in range(300)))

        answers = asyncio.run(burst())
        wait_for(lambda: _state(c, run_id) in ("aborted", "failed"), what="the abort")
        run = c.get(f"/api/runs/{run_id}").json()
        events = c.get(f"/api/runs/{run_id}/events", params={"limit": 10_000}).json()
        scheduled = [r for r in c.get("/api/runs", params={"limit": 1000}).json()
                     if r["state"] == "queued" and r["scheduled_for"]]
        for r in scheduled:
            assert c.post(f"/api/runs/{r['id']}/abort").status_code == 200
    assert not [a for a in answers if a[1] >= 500], [a for a in answers if a[1] >= 500][:3]
    assert {code for _, code, _ in answers} <= {200, 201, 409, 422}, sorted({code for _, code, _ in answers})
    print(sorted(Counter((p.rsplit("/", 1)[-1], code) for p, code, _ in answers).items()))
    assert {code for path, code, _ in answers if path.endswith("/redo")} <= {409, 422}
    for action in ("pause", "resume", "abort"):  # each was carried out at least once, and refused when it could not be
        assert 200 in {code for path, code, _ in answers if path.endswith(f"/{action}")}, action
    assert sum(code == 201 for path, code, _ in answers if path == "/api/runs") == 60 == len(scheduled)
    assert run["state"] == "aborted", run["message"]
    assert [e["seq"] for e in events] == list(range(1, len(events) + 1))
    states = [RunState(e["payload"]["state"]) for e in events if e["type"] == "state"]
    for before, after in zip(states, states[1:]):
        assert after in ALLOWED[before], (before, after, states)
    assert states[-1] is RunState.aborted
    assert not [s for s in run["steps"] if s["state"] == "running"], run["steps"]
