"""Issue 8's fault matrix, on the simulated station over its real transports (Modbus TCP, a pty, HTTP).

Each row injects a fault through the simulator's control API (or the OS) into a CPC run driven by
the engine, and asserts what was measured: the run's state and message, the frames in the store,
the files on disk, and what the simulated controller saw (GET /turntable/log). Faults "mid-move"
are armed with ``when="mid_move"``: the simulator fires them halfway through the next move it
accepts, so no test depends on timing.

One module-scoped station with a brisk turntable; the runs skip every step a row does not need.
"""

from __future__ import annotations

import asyncio
import copy
import hashlib
import math
import os
import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import pytest

from drivers.accelerometer import Accelerometer, SpecificForce, tilt
from drivers.errors import LimitError, ProtocolError
from drivers.station_file import StationFile, StationFileError, parse_station
from drivers.turntable import Turntable
from procedures.cpc import cpc_sequence
from procedures.devices import make_safe, open_devices, turntable_limits
from procedures.engine import Engine
from procedures.store import FrameRecord, RunState, SqliteRunStore
from simulators.scene import load_scenario
from simulators.station import StationThread
from simulators.technician import SimulatedTechnician
from solver.dataset import encode_png, load_dataset, to_json
from solver.initial import ObservabilityError
from solver.pipeline import solve_dataset

ROOT = Path(__file__).resolve().parents[1]
STEPS = ["preparation", "levelling", "laser_alignment", "free_frames", "turntable_capture", "solve", "verify",
         "report"]
PER_CAMERA = 3  # 9 turntable frames a run


def only(*steps: str) -> list[str]:
    """The run config's skip list that leaves just ``steps``."""
    return [s for s in STEPS if s not in steps]


def fast(name: str):
    """The scenario with a brisk turntable, so runs do not wait on 20 deg/s moves."""
    sc = load_scenario(name)
    return sc.model_copy(update={"turntable": sc.turntable.model_copy(
        update={"max_speed_deg_s": 100.0, "accel_deg_s2": 1000.0, "settle_s": 0.05})})


@pytest.fixture(scope="module")
def station():
    with StationThread(fast("paper"), 8) as st:
        yield st


@pytest.fixture(scope="module")
def sf(station) -> StationFile:
    """The station file with camera z only (the one facing the board at the zero pose: short moves,
    three frames a run) and a 2 s frame timeout, so stalled frames do not cost 5 s each."""
    base = station.station_file()
    return base.model_copy(update={"cameras": {"z": base.cameras["z"].model_copy(update={"frame_timeout_s": 2.0})}})


# --- the simulator's control API ------------------------------------------------------------

def inject(station, fault: str, **options) -> None:
    r = httpx.post(station.control_url + "/faults", json={"fault": fault, **options}, timeout=30)
    r.raise_for_status()


def controller_log(station) -> dict:
    r = httpx.get(station.control_url + "/turntable/log", timeout=30)
    r.raise_for_status()
    return r.json()


async def reset_fault(sf: StationFile) -> None:
    """What the technician does after a fault: command 4, over its own connection."""
    tt = Turntable.from_url(sf.turntable.url, turntable_limits(sf), expected_models=tuple(sf.turntable.expected_models))
    await tt.connect()
    try:
        await tt.reset_fault()
    finally:
        await tt.close()


# --- one run ---------------------------------------------------------------------------------

@dataclass
class Pause:
    message: str
    frames: list[FrameRecord]
    last_move: list[float] | None  # the last target the controller was asked to move to


@dataclass
class Outcome:
    state: RunState
    message: str | None
    run_id: str
    store: SqliteRunStore
    folder: Path
    pauses: list[Pause] = field(default_factory=list)
    events: list = field(default_factory=list)

    @property
    def frames(self) -> list[FrameRecord]:
        return self.store.frames(self.run_id)


def run(tmp_path: Path, station, sf: StationFile, *, skip: list[str], on_pause=None, on_event=None,
        technician: bool = False, folder: Path | None = None, max_pauses: int = 3, **config) -> Outcome:
    """One CPC run on the engine. At each pause ``on_pause(engine, n)`` may fix the cause, then the run is
    resumed (without ``on_pause``, or after ``max_pauses``, it is aborted instead)."""
    store = SqliteRunStore(tmp_path / "runs.sqlite")
    cfg = {"station": sf.name, "skip": skip, "turntable_frames_per_camera": PER_CAMERA, **config}
    if folder is not None:
        cfg["folder"] = str(folder)
    run_id = store.create_run(cfg, station=sf.name, requested_by="test")
    out = Outcome(RunState.queued, None, run_id, store, folder or tmp_path / run_id)

    async def main() -> RunState:
        engine = Engine(store, cpc_sequence, devices=lambda _c: open_devices(sf), runs_root=tmp_path, cleanup=make_safe)
        sub = engine.subscribe(run_id)
        tasks = []
        if technician:
            tech = SimulatedTechnician(station.control_url, station.scenario,
                                       lambda step, inputs: engine.confirm(run_id, step, inputs), seed=8)
            tasks.append(asyncio.create_task(tech.follow(engine.subscribe(run_id))))

        async def watch() -> None:
            async for ev in sub:
                out.events.append(ev)
                if on_event is not None:
                    await on_event(engine, ev)
                if ev.type == "state" and ev.payload["state"] == "paused":
                    log = await asyncio.to_thread(controller_log, station)
                    out.pauses.append(Pause(ev.payload.get("message") or "", store.frames(run_id),
                                            (log["move_requests"] or [None])[-1]))
                    if on_pause is None or len(out.pauses) > max_pauses:
                        engine.abort(run_id)
                    else:
                        await on_pause(engine, len(out.pauses))
                        engine.resume(run_id)

        tasks.append(asyncio.create_task(watch()))
        try:
            return await asyncio.wait_for(engine.run(run_id), 180)
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

    try:
        out.state = asyncio.run(main())
    finally:
        inject(station, "modbus_ok")  # nothing armed or pending leaks into the next row
    out.message = store.get_run(run_id).message
    return out


def assert_frames_sound(out: Outcome, station) -> None:
    """Every recorded turntable frame: its reading is one the controller served, it was taken at its
    planned pose (not where a fault left the table), and its file is complete and hash-matching."""
    served = {tuple(p) for p in controller_log(station)["served_positions"]}
    for f in out.frames:
        data = (out.folder / "dataset" / f.file).read_bytes()
        assert hashlib.sha256(data).hexdigest() == f.sha256, f.frame_id
        if f.kind != "turntable":
            continue
        reading = (f.reading_main_deg, f.reading_aux_deg)
        assert reading in served, f"{f.frame_id}: reading {reading} was never served by the controller"
        planned = f.extra["planned_deg"]
        assert max(abs(reading[0] - planned[0]), abs(reading[1] - planned[1])) < 0.01, (f.frame_id, reading, planned)


def assert_not_taken_at(pause: Pause) -> None:
    """No frame was recorded for the pose the table was moving to when the fault hit."""
    assert pause.last_move is not None
    for f in pause.frames:
        planned = f.extra.get("planned_deg")
        assert planned is None or not np.allclose(planned, pause.last_move, atol=1e-3), (f.frame_id, pause.last_move)


def planned_count(sf: StationFile) -> int:
    from procedures.cpc import planned_turntable_frames
    return len(planned_turntable_frames(sf, PER_CAMERA))


# --- 1. Modbus TCP connection dropped mid-move ----------------------------------------------------

def test_modbus_drop_mid_move_reconnects_and_the_run_continues(tmp_path, station, sf):
    before = controller_log(station)["connections_made"]
    inject(station, "modbus_drop", when="mid_move")  # the run's first move
    armed = ["first move"]

    async def on_event(engine, ev):
        if ev.type == "frame_captured" and len(armed) < 2:  # and one of the later moves
            armed.append(ev.payload["frame_id"])
            await asyncio.to_thread(inject, station, "modbus_drop", when="mid_move")

    out = run(tmp_path, station, sf, skip=only("turntable_capture"), on_event=on_event)
    assert out.state is RunState.done, out.message
    assert not out.pauses
    assert len(out.frames) == planned_count(sf)
    # the run's own connection, plus one reconnection per drop
    assert controller_log(station)["connections_made"] >= before + 1 + len(armed)
    assert_frames_sound(out, station)


def test_modbus_drop_beyond_the_retry_budget_pauses_with_the_reason_then_resumes(tmp_path, station, sf):
    armed = []

    async def on_event(engine, ev):
        if ev.type == "frame_captured" and not armed:
            armed.append(True)  # every attempt of the driver's retry budget is dropped as well
            await asyncio.to_thread(inject, station, "modbus_drop", count=30, when="mid_move")

    async def on_pause(engine, n):
        await asyncio.to_thread(inject, station, "modbus_ok")

    out = run(tmp_path, station, sf, skip=only("turntable_capture"), on_event=on_event, on_pause=on_pause)
    assert out.state is RunState.done, out.message
    assert len(out.pauses) == 1
    assert "turntable" in out.pauses[0].message and "link down" in out.pauses[0].message, out.pauses[0].message
    assert "Traceback" not in out.pauses[0].message
    assert_not_taken_at(out.pauses[0])
    assert len(out.frames) == planned_count(sf)
    assert_frames_sound(out, station)


# --- 2. Modbus exception reply / no reply -----------------------------------------------------------

@pytest.mark.parametrize("fault, expected", [("modbus_exception", "Modbus exception 4 (SERVER DEVICE FAILURE)"),
                                             ("modbus_silent", "no answer")])
def test_modbus_exception_or_silence_mid_move_pauses_and_records_no_unread_position(tmp_path, station, sf,
                                                                                      fault, expected):
    armed = []

    async def on_event(engine, ev):
        if ev.type == "frame_captured" and len(armed) < 1:
            armed.append(True)
            await asyncio.to_thread(inject, station, fault, when="mid_move")

    async def on_pause(engine, n):
        await asyncio.to_thread(inject, station, "modbus_ok")

    out = run(tmp_path, station, sf, skip=only("turntable_capture"), on_event=on_event, on_pause=on_pause)
    assert out.state is RunState.done, out.message
    assert len(out.pauses) == 1, [p.message for p in out.pauses]
    assert expected in out.pauses[0].message and out.pauses[0].message.startswith("turntable:"), out.pauses[0].message
    assert_not_taken_at(out.pauses[0])
    assert len(out.frames) == planned_count(sf)
    assert_frames_sound(out, station)


# --- 3. following error mid-move ----------------------------------------------------------------------

def test_following_error_mid_move_pauses_and_the_frame_at_that_pose_is_not_taken(tmp_path, station, sf):
    armed = []

    async def on_event(engine, ev):
        if ev.type == "frame_captured" and not armed:
            armed.append(True)
            await asyncio.to_thread(inject, station, "following_error", when="mid_move")

    async def on_pause(engine, n):
        await reset_fault(sf)  # the technician clears the fault; the step re-runs from its start

    out = run(tmp_path, station, sf, skip=only("turntable_capture"), on_event=on_event, on_pause=on_pause)
    assert out.state is RunState.done, out.message
    assert len(out.pauses) == 1
    assert "following error" in out.pauses[0].message, out.pauses[0].message
    assert_not_taken_at(out.pauses[0])
    # the interrupted pose was taken after the reset, at its planned pose
    assert any(np.allclose(f.extra["planned_deg"], out.pauses[0].last_move, atol=1e-3) for f in out.frames)
    assert len(out.frames) == planned_count(sf)
    assert_frames_sound(out, station)


# --- 4. camera frame timeout / dropped frame ----------------------------------------------------------

@pytest.mark.parametrize("fault", ["camera_stall", "camera_drop"])
def test_a_camera_fault_once_is_retried_and_the_run_completes(tmp_path, station, sf, fault):
    inject(station, fault, camera="z", count=1)
    out = run(tmp_path, station, sf, skip=only("turntable_capture"))
    assert out.state is RunState.done, out.message
    assert len(out.frames) == planned_count(sf)
    if fault == "camera_stall":  # the procedure's retry, said as a warning
        assert any(e.type == "warning" and "camera z" in e.payload["message"] for e in out.events)
    assert_frames_sound(out, station)


@pytest.mark.parametrize("fault, expected", [("camera_stall", "retried once"), ("camera_drop", "dropped 2 times")])
def test_a_camera_fault_twice_fails_the_step_naming_the_camera(tmp_path, station, sf, fault, expected):
    inject(station, fault, camera="z", count=2)
    out = run(tmp_path, station, sf, skip=only("turntable_capture"))
    assert out.state is RunState.failed
    assert out.message.startswith("camera z:") and expected in out.message, out.message
    step = next(s for s in out.store.steps(out.run_id) if s.name == "turntable_capture")
    assert step.state == "failed" and "camera z" in (step.message or "")
    assert out.frames == []  # the first capture failed: nothing was recorded for it
    assert_frames_sound(out, station)


# --- 5. accelerometer garbled line ------------------------------------------------------------------

def true_tilt(station, on: str):
    lab = copy.copy(station.lab)  # the lab's truth, with the sensor put elsewhere
    lab.accelerometer_on = on
    return tilt(SpecificForce(*lab.specific_force(*station.true_angles())))


def test_garbled_accelerometer_lines_are_retried_and_never_give_a_wrong_tilt(station):
    """Driver on the station's pty: every garbled answer is retried; a reading is either right or an error."""
    httpx.post(station.control_url + "/accelerometer/place", json={"on": "board"}, timeout=30).raise_for_status()
    truth = true_tilt(station, "board")
    acc = Accelerometer.from_url(station.accelerometer.url, timeout_s=0.3)  # a lost fence answer costs 0.3 s
    sigma_deg = math.degrees(station.accelerometer.sigma(100) / 9.80665)
    with acc:
        acc.set_averaging(100)
        for k in range(10):
            inject(station, "serial_garble", count=1 + k % 2)  # within the driver's 2 retries
            t = acc.tilt(acc.measure())
            assert abs(t.about_x_deg - truth.about_x_deg) < 6 * sigma_deg, (k, t, truth)
            assert abs(t.about_y_deg - truth.about_y_deg) < 6 * sigma_deg, (k, t, truth)
        inject(station, "serial_garble", count=3)  # beyond the retries: a typed error, no number
        with pytest.raises(ProtocolError, match="no valid answer in 3 attempt"):
            acc.measure()
        t = acc.tilt(acc.measure())  # the link resynchronises
        assert abs(t.about_x_deg - truth.about_x_deg) < 6 * sigma_deg


def test_garbled_lines_during_levelling_leave_its_figures_true(tmp_path, station, sf):
    async def on_event(engine, ev):
        if ev.type == "operator_confirmed" and ev.payload["step"] == "levelling":
            await asyncio.to_thread(inject, station, "serial_garble", count=2)

    out = run(tmp_path, station, sf, skip=only("levelling"), on_event=on_event, technician=True)
    assert out.state is RunState.done, out.message
    levelling = out.store.step_outputs(out.run_id)["levelling"]
    surface = true_tilt(station, "turntable")
    assert np.allclose(levelling["surface_tilt_deg"], [surface.about_x_deg, surface.about_y_deg], atol=0.005)
    board = true_tilt(station, "board")
    d = np.array([surface.about_x_deg - board.about_x_deg, surface.about_y_deg - board.about_y_deg]) * 3600
    assert abs(levelling["tilt_arcsec"] - float(np.hypot(*d))) < 20, (levelling, d)


# --- 6. disk full while writing a frame -------------------------------------------------------------------

@pytest.fixture
def small_volume(tmp_path):
    """A 1.5 MB tmpfs, room for three frames of about 470 kB (we run as root); unmounted afterwards whatever happens."""
    mnt = tmp_path / "volume"
    mnt.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1500k", "tmpfs", str(mnt)], capture_output=True, text=True)
    if done.returncode != 0:
        pytest.fail(f"cannot mount a tmpfs here ({done.stderr.strip()}); this row needs root")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_disk_full_while_writing_a_frame_pauses_with_a_clear_message(tmp_path, station, sf, small_volume):
    folder = small_volume / "run"
    seen = {}

    async def on_pause(engine, n):
        seen["tmp_files"] = [p.name for p in folder.rglob("*.tmp")]
        seen["files"] = sorted(str(p.relative_to(folder)) for p in (folder / "dataset").rglob("*.png"))
        subprocess.run(["mount", "-o", "remount,size=64m", str(small_volume)], check=True)

    out = run(tmp_path, station, sf, skip=only("turntable_capture"), folder=folder, on_pause=on_pause,
              turntable_frames_per_camera=6)
    assert out.state is RunState.done, out.message
    assert len(out.pauses) == 1
    message = out.pauses[0].message
    assert message.startswith("disk full: cannot write") and "No space left on device" in message, message
    assert "Traceback" not in message
    # at the pause: no half-written file, and every frame recorded is complete and hash-matching
    assert seen["tmp_files"] == []
    recorded = out.pauses[0].frames
    assert 0 < len(recorded) < 6
    assert sorted(f"dataset/{f.file}" for f in recorded) == seen["files"]
    assert len(out.frames) == 6
    assert not list(folder.rglob("*.tmp"))
    assert_frames_sound(out, station)


# --- 7. turntable targets out of range -----------------------------------------------------------------

def controller_limits(station):
    tt = station.scenario.turntable
    return tt.main_limits_deg, tt.aux_limits_deg


def assert_controller_never_saw_out_of_range(station) -> None:
    (mlo, mhi), (alo, ahi) = controller_limits(station)
    log = controller_log(station)
    for axis, deg in log["written_targets"]:
        lo, hi = (mlo, mhi) if axis == "main" else (alo, ahi)
        assert lo <= deg <= hi, f"the controller was sent {axis} target {deg}"


@pytest.mark.parametrize("n", [0, -3, 10**6, "11", 2.5, True, None])
def test_absurd_run_config_is_refused_before_anything_reaches_the_controller(tmp_path, station, sf, n):
    before = controller_log(station)
    out = run(tmp_path, station, sf, skip=only("turntable_capture"), turntable_frames_per_camera=n)
    after = controller_log(station)
    assert out.state is RunState.failed
    assert "turntable_frames_per_camera" in out.message, out.message
    assert after["written_targets"] == before["written_targets"]
    assert after["move_requests"] == before["move_requests"]


def test_station_file_limits_narrower_than_the_controller_are_never_exceeded(tmp_path, station, sf):
    before = len(controller_log(station)["written_targets"])
    narrow = sf.model_copy(update={"turntable": sf.turntable.model_copy(
        update={"main_limits_deg": (-25.0, 25.0), "aux_limits_deg": (-12.0, 12.0)})})
    out = run(tmp_path, station, narrow, skip=only("turntable_capture"))
    written = controller_log(station)["written_targets"][before:]
    if out.state is RunState.failed:  # the planner could not fit the cameras' sweeps in these limits
        assert out.message.startswith("capture plan:"), out.message
    else:
        assert out.state is RunState.done, out.message
        assert written
    for axis, deg in written:
        lo, hi = narrow.turntable.main_limits_deg if axis == "main" else narrow.turntable.aux_limits_deg
        assert lo <= deg <= hi, (axis, deg)
    assert_controller_never_saw_out_of_range(station)


def test_out_of_range_targets_from_the_station_file_are_refused_before_the_wire(station, sf):
    data = sf.model_dump(mode="json")
    for key, value in [("main_limits_deg", [-1e7, 1e7]), ("main_limits_deg", [10.0, -10.0]),
                       ("aux_limits_deg", [-200.0, 200.0]), ("main_limits_deg", [float("nan"), 10.0]),
                       ("max_speed_deg_s", 1000.0)]:
        bad = copy.deepcopy(data)
        bad["turntable"][key] = value
        with pytest.raises(StationFileError, match=f"turntable.*{key}"):
            parse_station(bad, "station.toml")

    async def drive() -> None:
        tt = Turntable.from_url(sf.turntable.url, turntable_limits(sf), expected_models=tuple(sf.turntable.expected_models))
        await tt.connect()
        try:
            for main, aux in [(400.0, 0.0), (0.0, 96.0), (0.0, -1e9), (float("nan"), 0.0), (float("inf"), 0.0)]:
                with pytest.raises(LimitError):
                    await tt.move_to(main, aux)
        finally:
            await tt.close()

    before = controller_log(station)
    asyncio.run(drive())
    after = controller_log(station)
    assert after["written_targets"] == before["written_targets"]
    assert after["move_requests"] == before["move_requests"]
    assert_controller_never_saw_out_of_range(station)


# --- 8. corrupt image in a capture folder --------------------------------------------------------------

def corrupt_copy(src: Path, dst: Path) -> tuple[Path, dict[str, str]]:
    """A copy of a rendered capture with three corrupted images (hashes rewritten to match, so the
    reader's own checks must catch them) and one whose bytes no longer match its hash."""
    shutil.copytree(src, dst)
    manifest = load_dataset(dst).manifest
    frames = {f.id: f for f in manifest.frames}
    x_tt = [f for f in manifest.frames if f.camera == "x" and f.kind == "turntable"]
    y_free = [f for f in manifest.frames if f.camera == "y" and f.kind == "free"]
    victims = {x_tt[0].id: "truncated", x_tt[1].id: "garbage", y_free[0].id: "wrong size", y_free[1].id: "hash"}
    for fid, how in victims.items():
        path = dst / frames[fid].file
        data = path.read_bytes()
        if how == "truncated":
            data = data[: len(data) // 2]
        elif how == "garbage":
            data = os.urandom(len(data))
        elif how == "wrong size":
            data = encode_png(np.full((480, 640), 128, np.uint8))
        if how == "hash":
            path.write_bytes(data[:-10] + b"0123456789")
            continue
        path.write_bytes(data)
        frames[fid].sha256 = hashlib.sha256(data).hexdigest()
    (dst / "manifest.json").write_bytes(to_json(manifest))
    return dst, victims


def test_corrupt_images_are_rejected_with_the_reason_and_the_solve_goes_on(tmp_path, rendered_capture):
    folder, victims = corrupt_copy(rendered_capture("paper", 1), tmp_path / "corrupt")
    result = solve_dataset(load_dataset(folder), "joint")
    for fid, how in victims.items():
        reason = result.rejected_frames.get(fid, "")
        assert fid in reason or Path(reason.split(":")[0]).stem == fid, (fid, reason)
        want = {"truncated": "not a decodable image", "garbage": "not a decodable image",
                "wrong size": "640 x 480", "hash": "sha256 does not match"}[how]
        assert want in reason, (fid, how, reason)
    assert result.dataset["frames_used"] == len(load_dataset(folder).manifest.frames) - len(victims)
    assert set(result.cameras) == {"x", "y", "z"}

    res = tmp_path / "res"
    done = subprocess.run([str(ROOT / ".venv/bin/mfns"), "solve", str(folder), "--out", str(res)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert (res / "result.json").exists()
    for fid in victims:
        assert fid in done.stdout + done.stderr


def test_a_capture_too_corrupt_to_solve_is_refused_with_why(tmp_path, rendered_capture):
    folder = tmp_path / "hopeless"
    shutil.copytree(rendered_capture("paper", 1), folder)
    manifest = load_dataset(folder).manifest
    for f in manifest.frames:
        if f.camera == "z" and f.kind == "turntable":
            (folder / f.file).write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 100)
    done = subprocess.run([str(ROOT / ".venv/bin/mfns"), "solve", str(folder), "--out", str(tmp_path / "res")],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode != 0
    text = done.stdout + done.stderr
    assert "Traceback" not in text, text[-3000:]
    assert "camera z" in text or "'z'" in text, text[-2000:]
    with pytest.raises(ObservabilityError, match="camera 'z': no usable turntable frame"):
        solve_dataset(load_dataset(folder), "joint")
