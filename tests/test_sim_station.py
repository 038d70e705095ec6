"""The whole simulated station over real transports: drivers pointed at it by its station file."""

from __future__ import annotations

import asyncio
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import httpx

from drivers.accelerometer import Accelerometer, tilt
from drivers.cameras import camera_from_url
from drivers.errors import DeviceFault
from drivers.station_file import dump_station, load_station
from drivers.turntable import Turntable, TurntableLimits
from simulators.scene import load_scenario
from simulators.station import StationThread
from solver.detection import detect_board
from solver.frames import rotation_error_body_deg, rvec_tvec_to_pose

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def station():
    with StationThread(load_scenario("paper"), 1) as st:
        yield st


@pytest.fixture(scope="module")
def station_file(station, tmp_path_factory):
    path = tmp_path_factory.mktemp("station") / "station.toml"
    path.write_text(dump_station(station.station_file()))
    return load_station(path)


def turntable_of(sf) -> Turntable:
    t = sf.turntable
    limits = TurntableLimits(main_deg=t.main_limits_deg, aux_deg=t.aux_limits_deg, max_speed_deg_s=t.max_speed_deg_s,
                             accel_deg_s2=t.accel_deg_s2, settle_s=t.settle_s)
    return Turntable.from_url(t.url, limits, expected_models=tuple(t.expected_models))


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 60))


def mbpoll(port: int, *options: str, write: tuple[int, ...] = ()) -> str:
    """One mbpoll call over TCP (1-based references: -r 1 is register 0); writes ``write`` if given."""
    out = subprocess.run(["mbpoll", "-m", "tcp", "-a", "1", "-p", str(port), "-1", *options, "127.0.0.1",
                          *map(str, write)], capture_output=True, text=True, timeout=20)
    assert out.returncode == 0, out.stderr
    return out.stdout


def status_register(port: int) -> int:
    return int(mbpoll(port, "-t", "3", "-r", "5").split("[5]:")[1].split()[0])


def test_the_station_file_points_every_driver_at_the_station(station, station_file):
    async def turntable_identity():
        tt = turntable_of(station_file)
        try:
            return await tt.connect()
        finally:
            await tt.close()

    assert run(turntable_identity()).model_id == 0x5153
    with Accelerometer.from_url(station_file.accelerometer.url) as acc:
        assert acc.identify().vendor == "SimSensors"
    for cid, cam in station_file.cameras.items():
        with camera_from_url(cam.url) as c:
            assert c.info.serial == cam.serial and (c.info.width, c.info.height) == (1280, 1024)


def test_a_move_commanded_with_mbpoll_shows_in_the_next_frame(station, station_file):
    port = station.turntable_server.tcp_port
    mbpoll(port, "-t", "4", "-r", "9", write=(2,))                  # command 2: home
    for _ in range(200):
        if status_register(port) & 0b1001 == 0b1001:                # homed and in position
            break
        time.sleep(0.05)
    mbpoll(port, "-t", "4:int", "-B", "-r", "1", write=(200000, 0))  # targets: main 20.0000°, aux 0
    mbpoll(port, "-t", "4", "-r", "9", write=(1,))                  # command 1: move
    for _ in range(400):                                            # 20° at 20°/s with 10°/s² ramps + settle
        status = status_register(port)
        if status & 0b1000 and not status & 0b0110:
            break
        time.sleep(0.05)
    else:
        pytest.fail("the table never reported in position")
    main, aux = station.true_angles()
    assert abs(main - 20.0) < 0.01 and abs(aux) < 0.01
    sc = station.scenario
    with camera_from_url(station_file.cameras["z"].url) as cam:
        frame = cam.capture(timeout_s=5.0)
    det = detect_board(frame.image, sc.board.spec)
    assert det.ok, det.reason
    z = sc.camera("z")
    ok, rvec, tvec = cv2.solvePnP(det.object_points, det.image_points, z.pinhole.K, z.pinhole.dist)
    C_k_w, _ = rvec_tvec_to_pose(rvec.ravel(), tvec.ravel())
    C_true, _ = station.lab.camera_pose("z", main, aux)
    assert np.linalg.norm(rotation_error_body_deg(C_k_w, C_true)) < 0.05
    C_zero, _ = station.lab.camera_pose("z", 0.0, 0.0)
    assert abs(np.linalg.norm(rotation_error_body_deg(C_k_w, C_zero)) - 20.0) < 0.1


def test_turning_the_board_shows_on_the_accelerometer(station, station_file):
    api = httpx.Client(base_url=station.control_url, timeout=10)
    api.post("/accelerometer/place", json={"on": "board"}).raise_for_status()
    with Accelerometer.from_url(station_file.accelerometer.url) as acc:
        acc.set_averaging(100)
        before = tilt(acc.measure())
        api.post("/board/turn", json={"rotation_deg": [0.5, 0.0, 0.0]}).raise_for_status()
        after = tilt(acc.measure())
        api.post("/board/turn", json={"rotation_deg": [-0.5, 0.0, 0.0]}).raise_for_status()
    api.post("/accelerometer/place", json={"on": "turntable"}).raise_for_status()
    assert abs((after.about_x_deg - before.about_x_deg) - 0.5) < 0.02


def test_an_injected_emergency_stop_reaches_the_driver(station, station_file):
    api = httpx.Client(base_url=station.control_url, timeout=10)

    async def move_and_stop():
        tt = turntable_of(station_file)
        await tt.connect()
        try:
            await tt.home()
            move = tt.move_to(-40.0, 0.0)
            await asyncio.sleep(0.5)
            await asyncio.to_thread(lambda: api.post("/faults", json={"fault": "estop"}).raise_for_status())
            with pytest.raises(DeviceFault, match="emergency stop"):
                await move
            await tt.reset_fault()
        finally:
            await tt.close()

    run(move_and_stop())


def test_camera_faults_from_the_control_api(station, station_file):
    api = httpx.Client(base_url=station.control_url, timeout=10)
    api.post("/faults", json={"fault": "camera_drop", "camera": "x"}).raise_for_status()
    with camera_from_url(station_file.cameras["x"].url) as cam:
        first = cam.capture(timeout_s=5.0)     # the dropped frame is retried once
        assert first.image.shape == (1024, 1280)
    assert api.post("/faults", json={"fault": "camera_drop"}).status_code == 422


def test_mfns_sim_runs_writes_its_station_file_and_stops(tmp_path):
    path = tmp_path / "sim.toml"
    proc = subprocess.Popen([str(ROOT / ".venv/bin/mfns"), "sim", "--scenario", "paper", "--modbus-port", "0",
                             "--control-port", "0", "--station-file", str(path)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            lines.append(line)
            if line.startswith("station file:") or not line:
                break
        assert any(line.startswith("turntable (Modbus TCP): modbus-tcp://127.0.0.1:") for line in lines), lines
        sf = load_station(path)
        assert sf.simulator and sf.simulator.startswith("http://127.0.0.1:")
        assert httpx.get(sf.simulator + "/state", timeout=10).json()["scenario"] == "paper"
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0
