"""The paper's Section 5 through the service on the simulated paper-navigation station: calibrate,
then turn the body about Z_t and navigate from the lit LED beacons at each heading; the table of
errors against the truth (position 0, attitude (0, 0, heading)) is the paper's Table 5 kind."""

from __future__ import annotations

import json

import pytest

from service.settings import Role
from service_helpers import ServiceThread, brisk, follow_run
from simulators.station import StationThread

HEADINGS = [30.0 * k for k in range(12)]


@pytest.fixture(scope="module")
def station():
    with StationThread(brisk("paper-navigation", 2), 2) as st:
        yield st


def test_calibrate_then_navigate_over_a_full_turn(station, tmp_path):
    beacons = [{"id": str(b.id), "x_mm": b.position_mm[0], "y_mm": b.position_mm[1], "z_mm": b.position_mm[2]}
               for b in station.scenario.beacons]
    config = {"skip": ["levelling", "laser_alignment", "free_frames"], "turntable_frames_per_camera": 8,
              "navigation": {"beacons": beacons, "beacon_sigma_mm": station.scenario.beacon_sigma_mm,
                             "headings_deg": HEADINGS}}
    with ServiceThread(tmp_path, [station.station_file()]) as svc, svc.client(Role.technician) as c:
        bad = c.post("/api/runs", json={"config": {**config, "navigation": {**config["navigation"],
                                                                           "headings_deg": [400.0]}}})
        assert bad.status_code == 422 and "limits" in bad.json()["message"]
        run_id = c.post("/api/runs", json={"config": config}).json()["id"]
        def answer(ev):  # the technician's hands, through the service, for the navigation step's prompt
            if ev["payload"].get("kind") == "remove_board":
                r = c.post(f"/api/stations/{station.station_file().name}/simulator", json={"action": "remove_board"})
                assert r.status_code == 200 and r.json()["state"]["board_mounted"] is False
            return {}

        events = follow_run(svc, run_id, answer=answer)
        run = c.get(f"/api/runs/{run_id}").json()
        assert run["state"] == "done", run["message"]
        nav = json.loads((tmp_path / "runs" / run_id / "navigation.json").read_text())
    poses = [e["payload"] for e in events if e["type"] == "navigation_pose"]
    assert [p["heading_deg"] for p in poses] == HEADINGS
    table, rows = nav["table"], nav["headings"]
    ok = [r for r in rows if r["status"] == "ok"]
    # a pose on every heading that sees three beacons or more; a refusal, with the reason, below that
    assert len(ok) == table["poses"] >= 4
    for r in rows:
        if r["status"] == "ok":
            assert sum(len(v) for v in r["beacons"].values()) >= 3
        else:
            assert r["status"] in ("too_few", "ambiguous", "prior_mismatch") and r["message"], r
    # against the truth: the paper's Table 5 level (its SDs: 0.15-0.17 deg, 1.6-1.8 mm)
    for axis in ("phi_deg", "theta_deg", "psi_deg"):
        assert abs(table["mean"][axis]) < 0.5 and all(abs(r["error"][axis]) < 1.0 for r in ok), axis
    for axis in ("x_mm", "y_mm", "z_mm"):
        assert abs(table["mean"][axis]) < 5.0 and all(abs(r["error"][axis]) < 10.0 for r in ok), axis
    print("navigation:", json.dumps({k: table[k] for k in ("poses", "refused", "mean", "sd")}))
