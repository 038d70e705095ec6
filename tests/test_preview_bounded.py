"""Live views cost a bounded amount of work, whatever the clients do: concurrent requests for one view
share one frame (one grab, one board search), and a view of a board cut by the image edge is searched
at half scale only (detection's ``quick`` method), never with the seconds-long full-resolution search."""

from __future__ import annotations

import asyncio

import httpx
import numpy as np
import pytest

from service.auth import Role
from service_helpers import ServiceThread, headers
from simulators.scene import load_scenario
from simulators.station import SimulatedStation, StationThread
from solver.dataset import CheckerboardSpec
from solver.detection import detect_board


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    with StationThread(load_scenario("paper").with_brisk_turntable(), 6) as st, \
            ServiceThread(tmp_path_factory.mktemp("previews"), [st.station_file()]) as svc:
        yield svc, st


def test_concurrent_requests_for_one_view_share_one_frame(service):
    svc, st = service
    name = next(iter(svc.hub.workers))

    async def burst(n: int) -> list[httpx.Response]:
        async with httpx.AsyncClient(base_url=svc.url, headers=headers(Role.technician), timeout=120) as c:
            return await asyncio.gather(*(c.get(f"/api/stations/{name}/cameras/z/preview.jpg",
                                                params={"corners": True, "width": 480}) for _ in range(n)))

    before = len(st.capture_truth["z"])
    replies = asyncio.run(burst(30))
    assert all(r.status_code == 200 for r in replies), [r.text for r in replies if r.status_code != 200][:3]
    grabbed = len(st.capture_truth["z"]) - before
    counters = {r.headers["X-Frame-Counter"] for r in replies}
    assert {r.headers["X-Corners-Found"] for r in replies} == {"88"}  # the board in view, found in each reply
    # 30 requests at once: a handful of grabs (one at a time, each shared by all that came meanwhile), not 30
    assert grabbed == len(counters) and grabbed <= 5, (grabbed, counters)


def test_the_quick_search_gives_the_classic_corners_and_skips_the_full_resolution_search():
    scenario = load_scenario("paper-misaligned")
    station = SimulatedStation(scenario, 1)
    board = CheckerboardSpec(**{k: v for k, v in scenario.board.model_dump().items() if k in CheckerboardSpec.model_fields})
    rng = np.random.default_rng(1)
    whole = station.renderer.render("z", *station.lab.camera_pose("z", 0.0, 0.0), rng)
    classic, quick = detect_board(whole, board), detect_board(whole, board, method="quick")
    assert classic.ok and quick.ok and np.array_equal(classic.image_points, quick.image_points)
    cut = station.renderer.render("z", *station.lab.camera_pose("z", 30.0, 10.0), rng)  # the board cut by the edge
    assert not detect_board(cut, board, method="quick").ok and not detect_board(cut, board).ok
    with pytest.raises(ValueError, match="quick"):
        detect_board(whole, board, method="fast")  # the error lists the methods there are
