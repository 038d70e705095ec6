"""Load while a run captures (issue 8): 50 SSE subscribers and 20 API reads a second, on
127.0.0.1, until the run ends. Every subscriber gets every event once and in order, and every read
is answered. The timing figures (p99 latency, capture time against an unloaded run) are
bench/service_load.py's: they are printed here, never asserted."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest

from load_client import load
from service.settings import Role
from service_helpers import TOKENS, ServiceThread, brisk
from simulators.station import StationThread

FAST = {"skip": ["levelling", "laser_alignment", "free_frames"], "turntable_frames_per_camera": 8}


@pytest.fixture(scope="module")
def station():
    with StationThread(brisk("paper", 7), 7) as st:
        yield st


def test_fifty_subscribers_and_twenty_reads_a_second_lose_and_reorder_nothing(station, tmp_path):
    with ServiceThread(tmp_path, [station.station_file()]) as svc, svc.client(Role.technician) as c:
        name = station.station_file().name
        run_id = c.post("/api/runs", json={"config": FAST}).json()["id"]
        reads = [f"/api/runs/{run_id}", f"/api/stations/{name}/devices", "/api/runs?limit=20",
                 f"/api/runs/{run_id}/events?after=0&limit=50", f"/api/stations/{name}"]
        result = {}
        started = asyncio.Event()

        def run_load() -> None:
            result["figures"] = asyncio.run(load(svc.url, TOKENS[Role.viewer].token, run_id, reads,
                                                 subscribers=50, rate_per_s=20, duration_s=600, timeout_s=600,
                                                 started=started))

        loader = threading.Thread(target=run_load, daemon=True)
        loader.start()
        deadline = time.monotonic() + 60
        while not c.get(f"/api/runs/{run_id}").json()["prompt"] and time.monotonic() < deadline:
            time.sleep(0.2)
        c.post(f"/api/runs/{run_id}/confirm", json={"step": "preparation", "inputs": {}})
        loader.join(700)
        assert not loader.is_alive()
        run = c.get(f"/api/runs/{run_id}").json()
        stored = [e["seq"] for e in c.get(f"/api/runs/{run_id}/events", params={"limit": 10000}).json()]
    figures = result["figures"]
    assert run["state"] == "done", run["message"]
    assert not figures.errors, figures.errors[:5]
    assert stored == list(range(1, len(stored) + 1))
    for seqs in figures.sequences:  # every event, once, in order, for every subscriber
        assert seqs == stored
    assert len(figures.statuses) >= 100 and set(figures.statuses) == {200}
    print(f"load: {len(figures.sequences)} subscribers x {len(stored)} events; {len(figures.statuses)} reads, "
          f"p50 {figures.percentile_ms(50):.1f} ms, p99 {figures.percentile_ms(99):.1f} ms")
