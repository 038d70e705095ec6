"""``mfns doctor`` (procedures/commissioning.py) on the simulated station: it passes on the station as it
comes, and names the fault on each one injected through the simulator's fault controls (a dead line, a
wrong model id, an encoder that does not follow, a camera dropping frames, a saturated board, a silent
accelerometer); the same on a station with a foreign turntable profile and accelerometer dialect; and
camera set-up brings an over-exposed camera to a passing histogram and writes it to the station file.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
from pathlib import Path

import httpx
import pytest

from drivers.station_file import dump_station, load_station
from drivers.turntable import Turntable
from procedures.commissioning import (
    MAX_SATURATED,
    _camera_seeing_the_board,
    board_viewer,
    MIN_CONTRAST,
    analyse_board_image,
    check_accelerometer,
    check_camera,
    check_turntable,
    commission,
    format_table,
    propose_exposure,
    setup_cameras_in_file,
    worst,
)
from procedures.devices import turntable_limits
from drivers.cameras import camera_from_url
from simulators.scene import load_scenario
from simulators.station import StationThread

pytestmark = pytest.mark.xdist_group("test_doctor")  # one simulated station for the module, with --dist loadgroup

ROOT = Path(__file__).resolve().parents[1]
BOARD_CAMERA = "z"  # the camera that sees the board at the table's zero pose on the paper station


def by_check(checks):
    return {(c.device, c.check): c for c in checks}


def home(sf) -> None:
    async def go():
        async with Turntable.from_url(sf.turntable.url, turntable_limits(sf), profile=sf.turntable.profile,
                                      expected_models=sf.turntable.expected_models) as table:
            await table.home()
    asyncio.run(asyncio.wait_for(go(), 60))


def fault(sim, name: str, **extra) -> None:
    httpx.post(sim.control_url + "/faults", json={"fault": name, **extra}, timeout=10).raise_for_status()


@pytest.fixture(scope="module")
def sim():
    with StationThread(load_scenario("paper").with_brisk_turntable(), 5) as st:
        yield st


@pytest.fixture(scope="module")
def station_path(sim, tmp_path_factory):
    path = tmp_path_factory.mktemp("doctor") / "station.toml"
    path.write_text(dump_station(sim.station_file()))
    home(load_station(path))
    return path


@pytest.fixture
def sf(station_path, sim):
    yield load_station(station_path)
    for name in ("modbus_ok", "serial_ok"):
        fault(sim, name)
    fault(sim, "camera_ok", camera=BOARD_CAMERA)


def test_the_doctor_passes_on_the_simulated_station(sf, sim):
    checks = asyncio.run(commission(sf, frames=3))
    found = by_check(checks)
    assert worst(checks) != "fail", format_table(checks)
    move = found[("turntable", "small move")]
    assert move.status == "pass" and move.values["error_deg"] < move.values["tolerance_deg"]
    assert max(abs(a) for a in move.values["seen_deg"]) == pytest.approx(1.0, abs=0.01)
    # and the camera that sees the board saw it move (1 deg on both axes: tens of pixels)
    assert f"camera {BOARD_CAMERA} saw the board move" in move.detail and move.values["image_shift_px"] > 10
    link = found[("cameras", "link")]
    assert link.status == "pass" and set(link.values["per_camera"]) == set(sf.cameras)
    for cid in sf.cameras:  # each camera's stream channel from its node map: 1500-byte packets at 10 frames/s
        packets = found[(f"camera {cid}", "packet size")]
        assert packets.status == "pass" and packets.values["packet_size_bytes"] == 1500
        assert packets.values["stream_bytes_per_s"] == 1280 * 1024 * 10.0
        assert link.values["per_camera"][cid] == pytest.approx(1280 * 1024 * 10.0 * 1538 / 1464)
    assert found[("turntable", "identity")].values["model_id"] == 0x5153
    noise = found[("accelerometer", "noise")]
    assert noise.status == "pass" and 0.5 < noise.values["ratio"] < 2.0
    for cid in sf.cameras:
        assert found[(f"camera {cid}", "frames")].status == "pass"
        assert found[(f"camera {cid}", "frames")].values["good"] == 3
    hist = found[(f"camera {BOARD_CAMERA}", "histogram")]
    assert hist.status == "pass" and hist.values["saturated_fraction"] <= MAX_SATURATED
    assert hist.values["contrast"] > MIN_CONTRAST and hist.values["noise_dn"] > 0
    assert found[(f"camera {BOARD_CAMERA}", "focus")].status == "pass"
    # the cameras that do not see the board say so, and are not failed for it
    assert {found[(f"camera {c}", "histogram")].status for c in sf.cameras if c != BOARD_CAMERA} == {"warn"}


def test_a_dead_turntable_line_is_named(sf, sim):
    fault(sim, "modbus_silent")
    checks = asyncio.run(check_turntable(sf))
    assert [(c.check, c.status) for c in checks] == [("reachable", "fail")]
    assert "nothing answers" in checks[0].advice and "no answer" in checks[0].detail


def test_a_wrong_model_id_is_named(sf, sim):
    fault(sim, "turntable_model_id")
    checks = by_check(asyncio.run(check_turntable(sf)))
    assert checks[("turntable", "reachable")].status == "pass"
    ident = checks[("turntable", "identity")]
    assert ident.status == "fail" and "0x0BAD" in ident.detail and "turntable.profile" in ident.advice


def test_an_encoder_that_does_not_follow_is_named(sf, sim):
    fault(sim, "encoder_stuck")
    seeing = _camera_seeing_the_board(sf)
    assert seeing is not None and seeing[0] == BOARD_CAMERA
    try:
        viewer = (seeing[0], board_viewer(seeing[1], sf.board, 5.0))
        checks = by_check(asyncio.run(check_turntable(sf, viewer=viewer)))
    finally:
        seeing[1].close()
    move = checks[("turntable", "small move")]
    assert move.status == "fail" and "was not made" in move.detail and "encoder does not follow" in move.advice
    assert move.detail.endswith("px") and f"camera {BOARD_CAMERA} saw the board move" in move.detail  # it did turn
    fault(sim, "modbus_ok")
    home(sf)  # the axes moved while the encoder was stuck: back to zero for the next checks


def test_a_camera_dropping_frames_is_named(sf, sim):
    fault(sim, "camera_drop", camera=BOARD_CAMERA, count=4)  # two frames lost, each after one retry
    checks = by_check(check_camera(sf, BOARD_CAMERA, frames=4))
    frames = checks[(f"camera {BOARD_CAMERA}", "frames")]
    assert frames.status == "fail" and frames.values["failed"] == 2 and frames.values["good"] == 2
    assert "frame dropped" in frames.detail and "jumbo frames" in frames.advice


def test_a_camera_that_needs_jumbo_frames_is_named(sf, sim):
    from procedures.commissioning import packet_check

    # set to 60 frames/s in the vendor's tool, packets left at 1500 bytes: 78.6 MB/s, 53 700 packets a second
    httpx.put(f"{sim.control_url}/cameras/{BOARD_CAMERA}/nodes", json={"AcquisitionFrameRate": 60},
              timeout=10).raise_for_status()
    checks = by_check(check_camera(sf, BOARD_CAMERA, frames=2))
    packets = checks[(f"camera {BOARD_CAMERA}", "packet size")]
    assert packets.status == "warn" and packets.values["stream_bytes_per_s"] == 1280 * 1024 * 60.0
    assert "GevSCPSPacketSize 1500 bytes" in packets.detail and "GevSCPSPacketSize to 9000" in packets.advice
    assert checks[(f"camera {BOARD_CAMERA}", "frames")].status == "pass"
    httpx.put(f"{sim.control_url}/cameras/{BOARD_CAMERA}/nodes", json={"GevSCPSPacketSize": 9000},
              timeout=10).raise_for_status()
    with camera_from_url(sf.cameras[BOARD_CAMERA].url, name=BOARD_CAMERA) as cam:
        assert packet_check("camera z", cam.link(), frame_bytes=0, measured_rate_hz=1.0).status == "pass"


def test_three_cameras_that_would_saturate_one_link_get_the_delay_that_interleaves_them():
    from procedures.commissioning import link_check

    one = {"wire_bytes_per_s": 1280 * 1024 * 60.0 * 1538 / 1464, "packet_size_bytes": 1500,
           "tick_frequency_hz": 1e9}
    check = link_check({"x": one, "y": one, "z": one})
    assert check.status == "warn" and check.values["share_of_gige"] == pytest.approx(3 * one["wire_bytes_per_s"] / 125e6)
    # each camera waits for the other two's packets: 2 x 1538 bytes at 125 MB/s = 24.6 us
    assert check.values["suggested_packet_delay_ticks"] == {"x": 24608, "y": 24608, "z": 24608}
    assert "GevSCPD" in check.advice and "own NIC port" in check.advice
    assert link_check({"z": one}).status == "pass"


def test_a_saturated_board_is_named(sf, sim):
    fault(sim, "camera_saturate", camera=BOARD_CAMERA)
    checks = by_check(check_camera(sf, BOARD_CAMERA, frames=2))
    hist = checks[(f"camera {BOARD_CAMERA}", "histogram")]
    assert hist.status == "fail" and "saturated" in hist.detail and "exposure" in hist.advice
    assert checks[(f"camera {BOARD_CAMERA}", "frames")].status == "pass"


def test_a_silent_accelerometer_is_named(sf, sim):
    fault(sim, "serial_silence", count=100)
    checks = check_accelerometer(sf)
    assert [(c.check, c.status) for c in checks] == [("reachable", "fail")]
    assert "nothing answers" in checks[0].advice


def test_the_cli_prints_json_and_exits_non_zero_on_a_fail(sf, sim, station_path):
    fault(sim, "turntable_model_id")
    out = subprocess.run([str(ROOT / ".venv/bin/mfns"), "doctor", "--station", str(station_path), "--json",
                          "--frames", "2"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 1, out.stderr
    doc = json.loads(out.stdout)
    assert doc["result"] == "fail" and doc["station"] == sf.name
    failed = [(c["device"], c["check"]) for c in doc["checks"] if c["status"] == "fail"]
    assert failed == [("turntable", "identity")]


def test_camera_setup_brings_an_over_exposed_camera_to_a_passing_histogram(sf, sim, station_path, tmp_path):
    fault(sim, "camera_saturate", camera=BOARD_CAMERA)
    cfg = sf.cameras[BOARD_CAMERA]
    with camera_from_url(cfg.url, name=BOARD_CAMERA) as cam:
        cam.configure(exposure_us=cfg.exposure_us)
        before = analyse_board_image(cam.capture(5.0), sf.board)
        assert before.saturated and not before.passing
        proposal = propose_exposure(cam, sf.board, exposure_us=cfg.exposure_us)
    after = proposal.image
    assert after.passing and after.saturated_fraction <= MAX_SATURATED and after.contrast > MIN_CONTRAST
    assert after.white_dn / after.full_scale == pytest.approx(0.8, abs=0.1)
    assert proposal.exposure_us < cfg.exposure_us / 4  # 8x the light: about an eighth of the exposure
    assert proposal.gain_db == 0.0 and after.noise_dn > 0 and after.edge_width_px < 3.5
    # written to a station file, the doctor then passes this camera's histogram under the same light
    path = tmp_path / "station.toml"
    path.write_text(station_path.read_text())
    done = setup_cameras_in_file(path)
    assert BOARD_CAMERA in done["proposals"] and (tmp_path / "station.toml.bak").exists()
    written = load_station(path).cameras[BOARD_CAMERA]
    assert written.exposure_us == pytest.approx(done["proposals"][BOARD_CAMERA]["exposure_us"], rel=1e-3)
    hist = by_check(check_camera(load_station(path), BOARD_CAMERA, frames=2))[(f"camera {BOARD_CAMERA}", "histogram")]
    assert hist.status == "pass", hist


def test_the_doctor_on_a_foreign_turntable_profile_and_accelerometer_dialect():
    with StationThread(load_scenario("paper").with_brisk_turntable(), 6, turntable_profile="target-write",
                       accelerometer_dialect="inclino-g") as st:
        sf = st.station_file()
        assert sf.turntable.profile == "target-write" and sf.accelerometer.dialect == "inclino-g"
        home(sf)
        checks = by_check(asyncio.run(check_turntable(sf)) + check_accelerometer(sf))
        assert checks[("turntable", "identity")].values["model_id"] == 0x7D01
        assert checks[("turntable", "small move")].status == "pass"
        assert checks[("accelerometer", "noise")].status == "pass"
        assert checks[("accelerometer", "identity")].values["serial"] == "SIM0001"


def test_mfns_cameras_lists_the_gentl_devices_with_their_serials():
    import genicam

    viky = Path(genicam.__file__).parent / "viky.cti"
    out = subprocess.run([str(ROOT / ".venv/bin/mfns"), "cameras", "--cti", str(viky), "--json"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    devices = json.loads(out.stdout)
    assert sorted(d["serial"] for d in devices) == ["0", "1", "2"]
    assert all(d["model"] == "Viky" and d["url"] == f"gentl://{d['serial']}?cti={viky.resolve()}" for d in devices)
    # each URL opens that very camera
    with camera_from_url(devices[1]["url"], name="y") as cam:
        assert cam.info.serial == "1"
    missing = subprocess.run([str(ROOT / ".venv/bin/mfns"), "cameras", "--cti", "/nonexistent/x.cti"],
                             capture_output=True, text=True, timeout=120)
    assert missing.returncode == 2 and "does not exist" in missing.stderr


def test_the_fast_subset_on_a_runs_open_devices_names_a_saturated_board(sf, sim):
    from procedures.commissioning import preparation_checks
    from procedures.devices import open_devices

    async def go():
        async with open_devices(sf) as devices:
            clean = by_check(await preparation_checks(devices))
            fault(sim, "camera_saturate", camera=BOARD_CAMERA)
            bright = by_check(await preparation_checks(devices))
        return clean, bright
    clean, bright = asyncio.run(asyncio.wait_for(go(), 120))
    assert clean[("turntable", "status")].status == "pass" and clean[("accelerometer", "noise")].status == "pass"
    assert clean[(f"camera {BOARD_CAMERA}", "histogram")].status == "pass"
    assert {clean[(f"camera {c}", "packet size")].values["packet_size_bytes"] for c in sf.cameras} == {1500}
    assert bright[(f"camera {BOARD_CAMERA}", "histogram")].status == "fail"
    assert "saturated" in bright[(f"camera {BOARD_CAMERA}", "histogram")].detail


def test_a_station_file_write_that_fails_half_way_leaves_the_file_as_it_was(station_path, tmp_path, monkeypatch):
    """Camera set-up rewrites the station file: a write that fails half way (a full disk) must leave the
    file the station was started from readable and unchanged, never a truncated TOML. The proposal is
    canned (no camera is needed to test the write)."""
    import procedures.commissioning as commissioning

    path = tmp_path / "station.toml"
    path.write_text(station_path.read_text())
    original = path.read_text()
    sf = load_station(path)
    cameras = {**sf.cameras, BOARD_CAMERA: sf.cameras[BOARD_CAMERA].model_copy(update={"exposure_us": 1234.5})}
    monkeypatch.setattr(commissioning, "propose_camera_setup", lambda s: {
        "proposals": {BOARD_CAMERA: {"exposure_us": 1234.5, "gain_db": 0.0}}, "lines": [],
        "station": s.model_copy(update={"cameras": cameras})})
    real_write = Path.write_text

    def half_then_full_disk(self, text, *args, **kwargs):
        real_write(self, text[: len(text) // 2], *args, **kwargs)
        raise OSError(28, "No space left on device")
    with monkeypatch.context() as disk_full:
        disk_full.setattr(Path, "write_text", half_then_full_disk)
        with pytest.raises(OSError):
            setup_cameras_in_file(path)
    assert path.read_text() == original and load_station(path).cameras[BOARD_CAMERA].exposure_us != 1234.5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["station.toml", "station.toml.bak"]  # no partial file left
    # and when the disk has room, the proposal is written
    setup_cameras_in_file(path)
    assert load_station(path).cameras[BOARD_CAMERA].exposure_us == 1234.5


def test_camera_setup_keeps_the_station_files_relative_profile_path(station_path, tmp_path, monkeypatch):
    """A station file names its turntable profile relative to itself (so the folder can move): camera set-up's
    rewrite keeps it relative, instead of the absolute path load_station resolved it to."""
    import shutil

    import procedures.commissioning as commissioning

    folder = tmp_path / "lab"
    folder.mkdir()
    shutil.copyfile(ROOT / "drivers" / "profiles" / "mfns.toml", folder / "our-table.toml")
    text = station_path.read_text()
    assert text.count('profile = "mfns"') == 1  # the turntable's (the accelerometer's is its dialect)
    path = folder / "station.toml"
    path.write_text(text.replace('profile = "mfns"', 'profile = "our-table.toml"'))
    assert load_station(path).turntable.profile == str((folder / "our-table.toml").resolve())
    monkeypatch.setattr(commissioning, "propose_camera_setup", lambda s: {
        "proposals": {BOARD_CAMERA: {"exposure_us": 1234.5, "gain_db": 0.0}}, "lines": [], "station": s})
    setup_cameras_in_file(path)
    import tomllib

    assert tomllib.loads(path.read_text())["turntable"]["profile"] == "our-table.toml"
    moved = shutil.move(folder, tmp_path / "lab-moved")  # the folder moves: its station file still loads
    assert load_station(Path(moved) / "station.toml").turntable.profile.endswith("lab-moved/our-table.toml")


def test_the_packet_check_claims_no_bandwidth_it_could_not_know():
    """Preparation's packet check measures no frame rate (one frame per camera): for a camera whose node map
    has no AcquisitionFrameRate it said "0.0 MB/s at 0.0 frames/s" and passed, a figure nobody measured. It
    now says the bandwidth is not judged; with the node map's rate it is judged (a 1.3 MB frame at 30
    frames/s is 39.3 MB/s: jumbo frames wanted)."""
    from drivers.cameras.base import LinkSettings
    from procedures.commissioning import link_check, packet_check

    unknown = packet_check("camera x", LinkSettings(packet_size_bytes=1500), frame_bytes=1280 * 1024,
                           measured_rate_hz=0.0)
    assert "MB/s" not in unknown.detail and "frame rate unknown" in unknown.detail, unknown.detail
    assert unknown.values["stream_bytes_per_s"] is None and unknown.values["wire_bytes_per_s"] is None
    no_gige = packet_check("camera x", None, frame_bytes=1280 * 1024, measured_rate_hz=0.0)
    assert "MB/s" not in no_gige.detail and no_gige.values["stream_bytes_per_s"] is None
    known = packet_check("camera x", LinkSettings(packet_size_bytes=1500, frame_rate_hz=30.0), frame_bytes=1280 * 1024,
                         measured_rate_hz=0.0)
    assert known.status == "warn" and known.values["stream_bytes_per_s"] == 1280 * 1024 * 30.0
    assert "39.3 MB/s" in known.detail
    # the link check counts only the cameras whose stream is known
    assert link_check({"x": unknown.values, "z": known.values}).values["per_camera"].keys() == {"z"}


def test_a_check_abandoned_while_it_looks_for_the_board_closes_the_camera_it_opened(sf, monkeypatch):
    """The check is abandoned (the Stop button, the service stopping) while a thread opens the camera that
    sees the board: the camera that thread returns is closed, not left open with no owner (a GigE camera
    held open refuses the next one to open it). A stand-in camera, so no device is needed."""
    import threading

    import procedures.commissioning as commissioning

    entered, release, closed = threading.Event(), threading.Event(), threading.Event()

    class Opened:
        def close(self):
            closed.set()

    def slow_to_find(station):
        entered.set()
        release.wait(10)
        return BOARD_CAMERA, Opened()
    monkeypatch.setattr(commissioning, "_camera_seeing_the_board", slow_to_find)

    async def abandon():
        task = asyncio.create_task(commission(sf, frames=2))
        assert await asyncio.to_thread(entered.wait, 10)  # the thread is opening the camera
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        release.set()
        await asyncio.to_thread(closed.wait, 10)
    asyncio.run(abandon())
    assert closed.is_set()


def test_camera_setup_keeps_the_station_files_comments_and_layout(station_path, tmp_path, monkeypatch):
    """The lab's comments and layout survive camera set-up: only the proposed camera's exposure_us and
    gain_db lines change, everything else is the file as written (it used to be rewritten from the model,
    comments gone, and only the .bak kept them)."""
    import procedures.commissioning as commissioning

    text = station_path.read_text()
    head = f"[cameras.{BOARD_CAMERA}]"
    assert head in text
    commented = ("# Lab 3, bench B: the MFNS station. Ask Dana before changing the turntable section.\n"
                 + text.replace(head, f"# camera {BOARD_CAMERA}: lens 16 mm, focus locked 2026-12-01\n{head}"))
    path = tmp_path / "station.toml"
    path.write_text(commented)
    sf = load_station(path)
    cameras = {**sf.cameras, BOARD_CAMERA: sf.cameras[BOARD_CAMERA].model_copy(update={"exposure_us": 4321.5,
                                                                                         "gain_db": 1.25})}
    monkeypatch.setattr(commissioning, "propose_camera_setup", lambda s: {
        "proposals": {BOARD_CAMERA: {"exposure_us": 4321.5, "gain_db": 1.25}}, "lines": [],
        "station": s.model_copy(update={"cameras": cameras})})
    done = setup_cameras_in_file(path)
    after = path.read_text()
    assert after.startswith("# Lab 3, bench B") and f"# camera {BOARD_CAMERA}: lens 16 mm" in after
    import difflib

    diff = [d for d in difflib.ndiff(commented.splitlines(), after.splitlines()) if d[:2] in ("- ", "+ ")]
    assert diff and all(d[2:].split("=")[0].strip() in ("exposure_us", "gain_db") for d in diff), diff
    assert "+ exposure_us = 4321.5" in diff and "+ gain_db = 1.25" in diff
    reread = load_station(path)
    assert reread.cameras[BOARD_CAMERA].exposure_us == 4321.5 and reread.cameras[BOARD_CAMERA].gain_db == 1.25
    assert reread.model_dump(exclude={"cameras"}) == sf.model_dump(exclude={"cameras"})
    assert done["station"].cameras[BOARD_CAMERA].exposure_us == 4321.5


def test_the_frame_rate_is_read_from_the_intervals_and_survives_a_clock_that_jumps():
    """10 frames/s: the device's clock where it increases; a clock reset mid-burst (a camera rebooted,
    a 32-bit tick counter wrapped) or host-stamped frames fall back to the host's arrival times; a
    first frame that was already buffered does not make the camera look faster."""
    import numpy as np

    from drivers.cameras.base import Frame
    from procedures.commissioning import frame_rate_hz

    def frames(stamps, source="device"):
        return [Frame(np.zeros((2, 2), np.uint8), n, "device", t, source, "S", "Mono8") for n, t in enumerate(stamps)]

    arrived = [100.0, 100.02, 100.12, 100.22, 100.32]      # the first came at once, from the buffer
    assert frame_rate_hz(frames([5.0, 5.1, 5.2, 5.3, 5.4]), arrived) == pytest.approx(10.0)
    assert frame_rate_hz(frames([5.0, 5.1, 0.0, 0.1, 0.2]), arrived) == pytest.approx(4 / 0.32)
    assert frame_rate_hz(frames([1e9, 1e9 + 0.1, 1e9 + 0.2, 1e9 + 0.3, 1e9 + 0.4], "host"), arrived) == pytest.approx(4 / 0.32)
    assert frame_rate_hz(frames([5.0]), [100.0]) == 0.0
