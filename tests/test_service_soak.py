"""Issue 14, done when: the service soaked. ``mfns serve`` in a subprocess under ``ulimit -n 256``
(RLIMIT_NOFILE in preexec_fn), a run capturing at the paper station's own speed, and 20 bursts
of 300 concurrent GETs (100 at a time, a connection each), each followed by 100 SSE streams
opened and dropped: no 5xx, and after each burst the service's file descriptors and RSS are
back within 10 % of their baseline (taken after two warm-up bursts); the dropped streams leave
no "socket.send() raised exception." in its log. The figures are printed; bench/service_soak.py
is the long version. Before the fix, the fourth such burst (with the idle pauses that let the
server's worker threads be replaced) answered 277 of 400 with 500.

RSS crept by about 1 MB a burst while a run captured (+16 % after 20 bursts): each of the 100
dropped streams replayed a page of the run's history as event records at once, and the
interpreter kept the arenas of that peak, which grew with the history. Pages are now built
into bytes in the (few) worker threads."""

from __future__ import annotations

import time

import httpx
import pytest

from drivers.station_file import dump_station
from service_helpers import free_port, wait_for
from simulators.scene import load_scenario
from simulators.station import StationThread
from soak_client import SOAK_TOKEN, fds_bound, soak, start_service, wait_up

CAPTURING = {"skip": ["levelling", "laser_alignment", "free_frames"], "turntable_frames_per_camera": 100}


@pytest.fixture(scope="module")
def station():
    with StationThread(load_scenario("paper", 9), 9) as st:  # 20 deg/s: the capture outlasts the soak
        yield st


def test_twenty_bursts_and_dropped_streams_while_a_run_captures_leave_nothing_behind(station, tmp_path):
    sf = tmp_path / "station.toml"
    sf.write_text(dump_station(station.station_file()))
    port = free_port()
    service = start_service(sf, tmp_path, port, nofile=256, log=tmp_path / "service.log")
    url = f"http://127.0.0.1:{port}"
    try:
        wait_up(url)
        with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {SOAK_TOKEN}"}, timeout=60) as c:
            name = c.get("/api/stations").json()[0]["name"]
            run_id = c.post("/api/runs", json={"config": CAPTURING}).json()["id"]
            wait_for(lambda: c.get(f"/api/runs/{run_id}").json()["prompt"], what="the preparation prompt")
            c.post(f"/api/runs/{run_id}/confirm", json={"step": "preparation", "inputs": {}})

            def capturing() -> bool:
                steps = c.get(f"/api/runs/{run_id}").json()["steps"]
                return any(s["name"] == "turntable_capture" and s["state"] == "running" for s in steps)

            wait_for(capturing, what="the capture to start")
            paths = ["/api/health", "/api/runs?limit=20", f"/api/runs/{run_id}", f"/api/stations/{name}",
                     f"/api/runs/{run_id}/events?after=0&limit=50", f"/api/runs/no-such-run-{'x' * 40}"]
            t0 = time.monotonic()
            figures = soak(url, service.pid, paths, f"/api/runs/{run_id}/events/stream", bursts=20, requests=300,
                           concurrency=100, streams=100, warmup=2)
            elapsed = time.monotonic() - t0
            run = c.get(f"/api/runs/{run_id}").json()
            frames = len(c.get(f"/api/runs/{run_id}/frames").json())
            assert service.poll() is None, "the service died"
            c.post(f"/api/runs/{run_id}/abort")
    finally:
        service.terminate()
        service.wait(60)
    log = (tmp_path / "service.log").read_text(errors="replace")
    print(f"soak: {len(figures.after)} bursts in {elapsed:.0f} s, {len(figures.statuses)} answers, "
          f"5xx {figures.server_errors}; baseline fds {figures.baseline_fds}, RSS "
          f"{figures.baseline_rss_kb / 1024:.1f} MB; worst fds {100 * figures.worst('fds'):+.1f} %, RSS "
          f"{100 * figures.worst('rss_kb'):+.1f} %; the run {run['state']} with {frames} frames; service log "
          f"{log.count(chr(10))} lines")
    assert figures.server_errors == 0 and not figures.errors, (figures.server_errors, figures.errors[:3])
    assert set(figures.statuses) <= {200, 404}
    for row in figures.after:
        assert row["fds"] <= fds_bound(figures.baseline_fds), row
        assert row["rss_kb"] <= 1.1 * figures.baseline_rss_kb, row
    assert run["state"] in ("running", "done"), run["message"]  # it captured all along, untroubled
    assert frames > 0
    assert "Too many open files" not in log and "Traceback" not in log, log[-3000:]
    assert "socket.send() raised exception" not in log, log[-3000:]  # 2.8 to 4.8 per dropped stream before
