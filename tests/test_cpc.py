"""The CPC sequence on the simulated station: a full auto run, pause, abort, e-stop, a crash, a refusal."""

from __future__ import annotations

import asyncio
import hashlib
import os
import signal
import sqlite3
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from cli.run_commands import run_sequence
from drivers.station_file import dump_station
from procedures.cpc import cpc_sequence, planned_turntable_frames
from procedures.devices import make_safe, open_devices
from procedures.engine import Engine
from procedures.store import RunState, SqliteRunStore
from simulators.scene import load_scenario
from simulators.station import StationThread
from simulators.technician import SimulatedTechnician
from solver.dataset import load_dataset, load_result
from solver.frames import rotation_error_body_deg

ROOT = Path(__file__).resolve().parents[1]
CAPTURE_ONLY = ["levelling", "laser_alignment", "free_frames", "solve", "verify", "report"]


def fast(name: str):
    """The scenario with a brisk turntable, so tests do not wait on 20 deg/s moves."""
    return load_scenario(name).with_brisk_turntable()


@pytest.fixture(scope="module")
def station():
    with StationThread(fast("paper-misaligned"), 3) as st:
        yield st


def technician(station):
    return lambda confirm: SimulatedTechnician(station.control_url, station.scenario, confirm, seed=3)


def new_run(tmp_path, station, **config):
    store = SqliteRunStore(tmp_path / "runs.sqlite")
    sf = station.station_file()
    return store, sf, store.create_run({"station": sf.name, **config}, station=sf.name, requested_by="test")


async def run_with(engine_hook, store, sf, run_id, runs_root, station, technician_class=SimulatedTechnician):
    """Run with the simulated technician; ``engine_hook(engine, event)`` sees every event."""
    engine = Engine(store, cpc_sequence, devices=lambda _c: open_devices(sf), runs_root=runs_root, cleanup=make_safe)
    tech = technician_class(station.control_url, station.scenario,
                            lambda step, inputs: engine.confirm(run_id, step, inputs), seed=3)
    tasks = [asyncio.create_task(tech.follow(engine.subscribe(run_id)))]

    async def watch():
        async for ev in engine.subscribe(run_id):
            await engine_hook(engine, ev)

    tasks.append(asyncio.create_task(watch()))
    try:
        return await asyncio.wait_for(engine.run(run_id), 600)
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)


def test_a_full_auto_run_on_the_misaligned_station_agrees_with_the_truth(tmp_path, station):
    """paper-misaligned starts 2-4.5 deg off: levelling and laser alignment must fix it, then calibrate."""
    store, sf, run_id = new_run(tmp_path, station)
    state = asyncio.run(asyncio.wait_for(run_sequence(sf, store, tmp_path, run_id, technician(station)), 600))
    assert state == "done", store.get_run(run_id).message
    outputs = store.step_outputs(run_id)
    assert outputs["levelling"]["within_tolerance"] and outputs["laser_alignment"]["within_tolerance"]
    tol = 5 * sf.turntable.accuracy_arcsec / 3600  # every measurement at its commanded pose, as read back
    assert np.allclose(outputs["levelling"]["pose_deg"], (0, 0), atol=tol)
    laser = outputs["laser_alignment"]
    assert len(laser["sweep_pose_deg"]) == len(laser["sweep_aux_deg"]) >= 3
    assert np.allclose([p[1] for p in laser["sweep_pose_deg"]], laser["sweep_aux_deg"], atol=tol)
    folder = tmp_path / run_id
    ds = load_dataset(folder / "dataset")
    truth, result = ds.truth_result(), load_result(folder / "result.json")
    # The board was levelled and aligned: its true C_t^w is now close to the identity.
    assert np.all(np.abs(truth.turntable.euler_213_deg) < 0.05)
    # The levelling figure agrees with the truth: the angle between Z_w and Z_t, from C_t^w's third column.
    C_t_w = np.array(truth.turntable.rotation_tt_to_world)
    true_tilt_arcsec = np.degrees(np.arccos(np.clip(C_t_w[2, 2], -1, 1))) * 3600
    assert abs(outputs["levelling"]["tilt_arcsec"] - true_tilt_arcsec) < 20, (outputs["levelling"], true_tilt_arcsec)
    for cid, cam in result.cameras.items():
        t = truth.cameras[cid]
        rot = rotation_error_body_deg(np.array(cam.rotation_cam_to_body), np.array(t.rotation_cam_to_body))
        pos = np.array(cam.position_in_body_mm) - np.array(t.position_in_body_mm)
        assert np.all(np.abs(rot) < 4 * np.array(cam.sigma.rotation_body_deg)), (cid, rot)
        assert np.all(np.abs(pos) < 4 * np.array(cam.sigma.position_in_body_mm)), (cid, pos)
    assert outputs["verify"]["max_rms_px"] < 0.3
    assert (folder / "result-paper.json").exists() and (folder / "camchain.yaml").exists()


def test_pause_and_resume_mid_capture(tmp_path, station):
    store, sf, run_id = new_run(tmp_path, station, skip=CAPTURE_ONLY, turntable_frames_per_camera=4)
    seen = {"frames": 0, "paused": False}

    async def hook(engine, ev):
        if ev.type == "frame_captured":
            seen["frames"] += 1
            if seen["frames"] == 3:
                engine.pause(run_id)
        if ev.type == "state" and ev.payload["state"] == "paused" and not seen["paused"]:
            seen["paused"] = True
            await asyncio.sleep(0.3)
            engine.resume(run_id)

    state = asyncio.run(run_with(hook, store, sf, run_id, tmp_path, station))
    assert state == RunState.done and seen["paused"]
    frames = store.frames(run_id)
    assert len(frames) == len(planned_turntable_frames(sf, 4)) == len({f.frame_id for f in frames})


def test_abort_mid_move_stops_the_table_and_turns_the_laser_off(tmp_path, station):
    store, sf, run_id = new_run(tmp_path, station, skip=CAPTURE_ONLY, turntable_frames_per_camera=4)

    async def hook(engine, ev):
        if ev.type == "frame_captured" and ev.payload["frame_id"]:
            station.turntable_server  # noqa: B018 - the station is alive
            await asyncio.sleep(0.05)   # the next move is under way
            engine.abort(run_id)

    state = asyncio.run(run_with(hook, store, sf, run_id, tmp_path, station))
    assert state == RunState.aborted
    a = station.true_angles()
    time.sleep(0.5)
    assert station.true_angles() == a, "the table still moves after the abort"
    assert not station.laser_on()


def test_an_emergency_stop_during_a_move_pauses_the_run_with_the_reason(tmp_path, station):
    import httpx
    store, sf, run_id = new_run(tmp_path, station, skip=CAPTURE_ONLY, turntable_frames_per_camera=4)
    seen = {}

    async def hook(engine, ev):
        if ev.type == "frame_captured" and "estop" not in seen:
            seen["estop"] = True
            await asyncio.sleep(0.02)
            await asyncio.to_thread(lambda: httpx.post(station.control_url + "/faults", json={"fault": "estop"}, timeout=10))
        if ev.type == "state" and ev.payload["state"] == "paused":
            seen["message"] = ev.payload.get("message")
            engine.abort(run_id)

    try:
        state = asyncio.run(run_with(hook, store, sf, run_id, tmp_path, station))
    finally:
        asyncio.run(reset_fault(sf))  # the technician clears the e-stop (command 4) for the next run
    assert "emergency stop" in (seen.get("message") or ""), seen
    assert state == RunState.aborted
    # A paused frame was never recorded for the pose the table did not reach.
    for f in store.frames(run_id):
        assert f.reading_main_deg is not None


async def reset_fault(sf):
    from drivers.turntable import Turntable
    from procedures.devices import turntable_limits
    tt = Turntable.from_url(sf.turntable.url, turntable_limits(sf), expected_models=tuple(sf.turntable.expected_models))
    await tt.connect()
    try:
        await tt.reset_fault()
    finally:
        await tt.close()


def test_a_refused_solve_pauses_the_run_with_the_solvers_message_and_offers_a_redo(tmp_path, station):
    store, sf, run_id = new_run(tmp_path, station, skip=["levelling", "laser_alignment", "free_frames"],
                                turntable_frames_per_camera=3)
    seen = {}

    async def hook(engine, ev):
        if ev.type == "redo_offered":
            seen["offer"] = ev.payload
        if ev.type == "state" and ev.payload["state"] == "paused" and "offer" in seen:
            seen["message"] = ev.payload["message"]
            seen["detail_offer"] = engine.redo_offer(run_id)
            engine.abort(run_id)

    state = asyncio.run(run_with(hook, store, sf, run_id, tmp_path, station))
    assert state == RunState.aborted
    offer = seen["offer"]
    assert offer["step"] == "solve" and "solver refused" in offer["message"] and "need at least 4" in offer["message"]
    assert offer["redoable"] == ["preparation", "turntable_capture", "solve"]
    assert "Redo the step" in seen["message"] and seen["detail_offer"]["step"] == "solve"
    # nothing taken before is lost: every planned frame is still recorded
    assert len(store.frames(run_id)) == len(planned_turntable_frames(sf, 3))


def test_kill_9_mid_capture_then_resume_loses_and_repeats_nothing(tmp_path, station):
    sf_path = tmp_path / "station.toml"
    sf_path.write_text(dump_station(station.station_file()))
    db, out = tmp_path / "runs.sqlite", tmp_path / "run-folder"
    args = [str(ROOT / ".venv/bin/mfns"), "run", "--station", str(sf_path), "--auto", "--out", str(out), "--db", str(db),
            "--skip", ",".join(CAPTURE_ONLY)]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    run_id = proc.stdout.readline().strip()
    deadline = time.monotonic() + 120
    n = 0
    while time.monotonic() < deadline and n < 8:
        time.sleep(0.2)
        with sqlite3.connect(db) as con:
            n = con.execute("select count(*) from frames where run_id = ?", (run_id,)).fetchone()[0]
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(10)
    assert n >= 8
    resumed = subprocess.run(args + ["--resume", run_id], capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    store = SqliteRunStore(db)
    assert store.get_run(run_id).state == RunState.done
    frames = store.frames(run_id)
    planned = planned_turntable_frames(station.station_file())
    assert sorted(f.frame_id for f in frames) == sorted(p[0] for p in planned)
    for f in frames:  # every recorded frame is the file it says it is
        assert hashlib.sha256((out / "dataset" / f.file).read_bytes()).hexdigest() == f.sha256
    events = store.events(run_id, limit=100000)
    assert any(e.type == "state" and e.payload.get("state") == "interrupted" for e in events)


# --- physical preconditions, from dirty states ------------------------------------------------

ONLY_LEVELLING = ["preparation", "laser_alignment", "free_frames", "turntable_capture", "solve", "verify", "report"]


async def move_table(sf, main, aux):
    """Leave the table where an earlier run or a jog left it."""
    from drivers.turntable import Turntable
    from procedures.devices import turntable_limits
    tt = Turntable.from_url(sf.turntable.url, turntable_limits(sf), expected_models=tuple(sf.turntable.expected_models))
    await tt.connect()
    try:
        await tt.home()
        await tt.move_to(main, aux)
    finally:
        await tt.close()


class ForgetfulTechnician(SimulatedTechnician):
    """Confirms the first 'accelerometer on the board' without moving it (the issue's trap)."""

    forgot = False

    async def on_prompt(self, step, kind, camera=None):
        if kind == "place_accelerometer_board" and not self.forgot:
            self.forgot = True
            self._confirm(step, {})
            return
        await super().on_prompt(step, kind, camera)


def true_board_tilt_arcsec(station) -> float:
    """The angle between Z_w and Z_t (the board's true tilt against the turntable), arcsec."""
    C_t_w, _ = station.lab.board_placement()
    return float(np.degrees(np.arccos(np.clip(C_t_w[2, 2], -1, 1))) * 3600)


@pytest.mark.parametrize("left_at", [(30.0, 10.0), (0.0, 5.5)])
def test_levelling_is_measured_at_the_zero_pose_whatever_the_table_was_left_at(tmp_path, station, left_at):
    """Preparation is skipped, so nothing but the levelling step itself brings the table to the zero pose."""
    import httpx
    sf = station.station_file()
    asyncio.run(move_table(sf, *left_at))
    assert np.allclose(station.true_angles(), left_at, atol=0.01)
    httpx.post(station.control_url + "/board/turn", json={"rotation_deg": [0.6, -0.4, 0.0]}, timeout=10)
    assert true_board_tilt_arcsec(station) > 1000  # the board is off level, as on a new station
    store, sf, run_id = new_run(tmp_path, station, skip=ONLY_LEVELLING)
    events = []

    async def hook(engine, ev):
        events.append(ev)

    forgetful = left_at == (30.0, 10.0)
    state = asyncio.run(run_with(hook, store, sf, run_id, tmp_path, station,
                                 ForgetfulTechnician if forgetful else SimulatedTechnician))
    assert state == RunState.done, store.get_run(run_id).message
    out = store.step_outputs(run_id)["levelling"]
    tol = 5 * sf.turntable.accuracy_arcsec / 3600
    for key in ("pose_deg", "surface_pose_deg"):  # the pose each measurement was taken at, as read back
        assert np.allclose(out[key], (0.0, 0.0), atol=tol), (key, out[key])
    guidance = [e.payload for e in events if e.type == "guidance" and e.payload.get("step") == "levelling"]
    assert guidance and all(np.allclose(g["pose_deg"], (0.0, 0.0), atol=tol) for g in guidance)
    # levelled against the surface at the zero pose: the board is truly level, and the figure says so
    true_tilt = true_board_tilt_arcsec(station)
    assert true_tilt < sf.tolerances.levelling_arcsec + 5, true_tilt
    assert abs(out["tilt_arcsec"] - true_tilt) < 20, (out["tilt_arcsec"], true_tilt)
    board_prompts = [e for e in events if e.type == "operator_prompt" and e.payload.get("kind") == "place_accelerometer_board"]
    if forgetful:  # the unmoved accelerometer was noticed and asked for again, with the reason
        warnings = [e.payload["message"] for e in events if e.type == "warning"]
        assert any("has not been moved to the board" in w for w in warnings), warnings
        assert len(board_prompts) == 2 and "has not been moved" in board_prompts[1].payload["prompt"]
        assert out["placement_override"] is None
    else:
        assert len(board_prompts) == 1


def test_an_upside_down_or_unmoved_accelerometer_is_told_from_a_moved_one():
    from drivers.accelerometer import SpecificForce
    from procedures.cpc import Placement, same_placement
    g, s = 9.80665, 4.4e-4  # one reading's noise per axis on the simulated sensor (100-sample averaging)
    surface = Placement(SpecificForce(0.0, 0.0, g), (s, s, s))
    unmoved = Placement(SpecificForce(2e-4, -3e-4, g + 1e-4), (s, s, s))
    tilted_board = Placement(SpecificForce(g * np.sin(np.radians(0.5)), 0.0, g * np.cos(np.radians(0.5))), (s, s, s))
    assert same_placement(surface, unmoved) and not same_placement(surface, tilted_board)
    assert Placement(SpecificForce(0.0, 0.0, -g), (s, s, s)).upside_down and not surface.upside_down


def test_laser_alignment_measures_at_its_sweep_poses_whatever_the_table_was_left_at(tmp_path, station):
    from procedures.cpc import reference_camera
    from solver.planning import plan_camera
    sf = station.station_file()
    asyncio.run(move_table(sf, 30.0, 10.0))
    skip = ["preparation", "levelling", "free_frames", "turntable_capture", "solve", "verify", "report"]
    store, sf, run_id = new_run(tmp_path, station, skip=skip)
    events = []

    async def hook(engine, ev):
        events.append(ev)

    state = asyncio.run(run_with(hook, store, sf, run_id, tmp_path, station))
    assert state == RunState.done, store.get_run(run_id).message
    out = store.step_outputs(run_id)["laser_alignment"]
    plan = plan_camera(sf.geometry(), reference_camera(sf), 11, sf.tolerances.capture_margin_px)
    tol = 5 * sf.turntable.accuracy_arcsec / 3600
    assert len(out["sweep_pose_deg"]) >= 3
    for (main, aux), planned_aux in zip(out["sweep_pose_deg"], out["sweep_aux_deg"]):
        assert abs(main - plan.facing_deg[0]) <= tol and abs(aux - planned_aux) <= tol
    # each sweep's guidance carries the poses it was measured at, and says which sweep it is
    sweeps = [e.payload for e in events if e.type == "guidance" and e.payload.get("step") == "laser_alignment"]
    assert sweeps and [g["sweep"] for g in sweeps] == list(range(1, len(sweeps) + 1))
    assert all(len(g["pose_deg"]) == len(g["trace_mm"]) for g in sweeps)
    started = [e.payload["sweep"] for e in events if e.type == "sweep_started"]
    assert started == [g["sweep"] for g in sweeps]  # each sweep announced before its guidance
