"""The Aravis backend against Aravis's fake GigE Vision camera, started here on 127.0.0.1 and opened by address.

The fake camera (``arv-fake-gv-camera-0.8 -i 127.0.0.1``, Debian's aravis-tools) listens on the
fixed GVCP port 3956, so one runs at a time on the machine: ``fake_camera()`` holds a file lock
(in the temp folder) from start to kill, which also serialises the two xdist workers. It is known
to answer when a unicast GVCP discovery to 127.0.0.1 is acknowledged; nothing here broadcasts
(no discovery without an address, so no network namespace is needed).

Shutdown. ``Aravis.shutdown()`` is process-wide. Each test closes its cameras (``with``); the
module's last fixture teardown calls ``aravis_backend.shutdown()``, which closes any camera
still open and then shuts Aravis down; the backend also registers it with atexit. That the
process then exits cleanly (no abort, no GLib criticals) is checked in child processes,
one that closes its camera and one that leaves it acquiring for atexit.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import textwrap
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from drivers.cameras import open_camera

REPO = Path(__file__).resolve().parents[1]
FAKE = "arv-fake-gv-camera-0.8"
ADDRESS = "127.0.0.1"
GVCP_PORT = 3956
LOCK = Path(tempfile.gettempdir()) / "mfns-arv-fake-gv-camera.lock"
SERIAL = "MFNS-FAKE-1"


def gvcp_discover(address: str = ADDRESS, timeout_s: float = 0.2) -> str | None:
    """The serial number a GigE Vision device at ``address`` gives to a unicast discovery, or None."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind((ADDRESS, 0))
        sock.settimeout(timeout_s)
        # GVCP header: key 0x42, flags 0x01 (acknowledge, to the sender only), DISCOVERY_CMD, length 0, req id 1.
        sock.sendto(struct.pack(">BBHHH", 0x42, 0x01, 0x0002, 0, 1), (address, GVCP_PORT))
        try:
            data, _ = sock.recvfrom(1024)
        except (TimeoutError, socket.timeout, ConnectionRefusedError):
            return None
    if len(data) < 8 + 0xE8 or data[2:4] != b"\x00\x03":  # DISCOVERY_ACK
        return None
    return data[8 + 0xD8: 8 + 0xE8].split(b"\0", 1)[0].decode("ascii", "replace")


def _port_is_free() -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        try:
            sock.bind((ADDRESS, GVCP_PORT))
        except OSError:
            return False
    return True


@contextmanager
def fake_camera_lock(timeout_s: float = 60.0) -> Iterator[None]:
    """Exclusive use of the GVCP port on 127.0.0.1 on this machine, for at most ``timeout_s`` of waiting."""
    with open(LOCK, "w") as lock:
        end = time.monotonic() + timeout_s
        while True:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > end:
                    raise TimeoutError(f"{LOCK} stayed locked for {timeout_s:g} s") from None
                time.sleep(0.05)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


@contextmanager
def fake_camera(serial: str = SERIAL, loss_per_thousand: int = 0) -> Iterator[subprocess.Popen]:
    """Aravis's fake GigE Vision camera on 127.0.0.1, answering when this yields, killed after."""
    exe = shutil.which(FAKE)
    assert exe, f"{FAKE} is missing: apt-get install aravis-tools (and gir1.2-aravis-0.8, PyGObject<3.51)"
    with fake_camera_lock():
        deadline = time.monotonic() + 5.0
        while not _port_is_free():  # a fake camera of ours being killed lets go of it at once
            assert time.monotonic() < deadline, f"UDP {ADDRESS}:{GVCP_PORT} is held by another program"
            time.sleep(0.05)
        args = [exe, "-i", ADDRESS, "-s", serial] + (["-r", str(loss_per_thousand)] if loss_per_thousand else [])
        proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        try:
            while gvcp_discover(timeout_s=0.1) != serial:
                assert proc.poll() is None, f"{FAKE} exited with {proc.returncode}"
                assert time.monotonic() < deadline, f"{FAKE} did not answer on {ADDRESS} within 5 s"
            yield proc
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=3)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=3)


@pytest.fixture(scope="module", autouse=True)
def aravis_shut_down_at_the_end():
    yield
    from drivers.cameras import aravis_backend

    aravis_backend.shutdown()


@pytest.fixture
def fake():
    with fake_camera() as proc:
        yield proc


URL = f"aravis://{ADDRESS}"


def test_open_by_address_reads_what_the_camera_is(fake):
    with open_camera(URL, name="z") as cam:
        info = cam.info
        assert (info.vendor, info.model, info.serial, info.user_id) == ("Aravis", "Fake", SERIAL, None)
        assert (info.width, info.height) == (512, 512)
        assert {"Mono8", "Mono16", "RGB8"} <= set(info.pixel_formats)
        assert not any(f.startswith("Bayer") for f in info.pixel_formats)  # not delivered by this driver
        assert cam.features == {"exposure": True, "gain": True, "pixel_format": True,
                                "software_trigger": True, "temperature": False, "frame_counter": True}
        assert cam.temperature_c() is None
        dev = cam.arv_device
        assert dev.get_string_feature_value("TriggerMode") == "On"
        assert dev.get_string_feature_value("TriggerSource") == "Software"


def test_exposure_and_gain_map_to_exposure_time_abs_and_gain_raw(fake):
    from drivers.errors import LimitError

    with open_camera(URL, name="z") as cam:
        assert cam.configure(exposure_us=2000.0, gain_db=4.0) == []
        assert cam.arv_device.get_float_feature_value("ExposureTimeAbs") == 2000.0
        assert cam.arv_device.get_integer_feature_value("GainRaw") == 4
        frame = cam.capture(2.0)
        assert (frame.exposure_us, frame.gain_db, frame.metadata["gain_raw"]) == (2000.0, 4.0, 4)
        with pytest.raises(LimitError, match="camera z: ExposureTimeAbs"):
            cam.configure(exposure_us=1e9)
        with pytest.raises(LimitError, match="GainRaw = 50 raw steps"):
            cam.configure(exposure_us=3000.0, gain_db=50.0)
        assert cam.arv_device.get_float_feature_value("ExposureTimeAbs") == 2000.0  # refused before writing
    with open_camera(URL + "?gain_raw_per_db=2") as cam:
        cam.configure(gain_db=2.5)
        assert cam.arv_device.get_integer_feature_value("GainRaw") == 5
        assert cam.capture(2.0).gain_db == 2.5


def test_the_packet_size_and_delay_come_from_the_node_map_and_the_doctor_judges_them(fake):
    from procedures.commissioning import JUMBO_NEEDED_BYTES_PER_S, packet_check

    with open_camera(URL, name="z") as cam:
        link = cam.link()  # the fake camera as it starts: 1400-byte packets, no delay, 512 x 512 Mono8 at 25/s
        assert (link.packet_size_bytes, link.packet_delay_ticks, link.frame_rate_hz, link.payload_bytes) == \
            (1400, 0, 25.0, 512 * 512)
        assert link.nodes["packet_size"] == "GevSCPSPacketSize" and link.nodes["packet_delay"] == "GevSCPD"
        small = packet_check("camera z", link, frame_bytes=512 * 512, measured_rate_hz=20.0)
        assert small.status == "pass" and small.values["stream_bytes_per_s"] == 512 * 512 * 25.0
        assert "GevSCPSPacketSize 1400 bytes" in small.detail
        # 2048 x 2048 Mono16 at 25/s is 210 MB/s: at 1400-byte packets it wants jumbo frames
        dev = cam.arv_device
        dev.set_integer_feature_value("Width", 2048)
        dev.set_integer_feature_value("Height", 2048)
        cam.configure(pixel_format="Mono16")
        big = packet_check("camera z", cam.link(), frame_bytes=512 * 512, measured_rate_hz=20.0)
        assert big.values["frame_bytes"] == 2048 * 2048 * 2 and big.values["stream_bytes_per_s"] > JUMBO_NEEDED_BYTES_PER_S
        assert big.status == "warn" and "GevSCPSPacketSize to 9000" in big.advice and "MTU" in big.advice
        dev.set_integer_feature_value("GevSCPSPacketSize", 8000)
        dev.set_integer_feature_value("GevSCPD", 120)
        jumbo = cam.link()
        assert (jumbo.packet_size_bytes, jumbo.packet_delay_ticks) == (8000, 120)
        assert packet_check("camera z", jumbo, frame_bytes=0, measured_rate_hz=1.0).status == "pass"
        frame = cam.capture(5.0)  # and it still streams whole frames at that packet size
        assert frame.image.shape == (2048, 2048) and frame.metadata["incomplete_discarded"] == 0


def test_software_triggered_frames_count_up_and_are_copies(fake):
    with open_camera(URL, name="z") as cam:
        frames, kept = [], []
        for _ in range(10):
            frame = cam.capture(timeout_s=2.0)
            if frames:
                assert np.array_equal(frames[-1].image, kept[-1])
            frames.append(frame)
            kept.append(frame.image.copy())
    counters = [f.frame_counter for f in frames]
    assert all(b > a for a, b in zip(counters, counters[1:])), counters
    for frame, copy in zip(frames, kept):
        assert frame.image.shape == (512, 512) and frame.image.dtype == np.uint8
        assert frame.image.flags.owndata and np.array_equal(frame.image, copy)
        assert (frame.counter_source, frame.timestamp_source, frame.camera_serial) == ("device", "device", SERIAL)
        assert frame.metadata["incomplete_discarded"] == 0
    stamps = [f.timestamp_s for f in frames]
    assert all(b > a for a, b in zip(stamps, stamps[1:]))


def test_free_running_takes_the_next_frame(fake):
    with open_camera(URL + "?free_run=true", name="z") as cam:
        assert cam.arv_device.get_string_feature_value("TriggerMode") == "Off"
        assert cam.features["software_trigger"] is True  # what the device has, though unused
        frames = [cam.capture(timeout_s=2.0) for _ in range(5)]
    counters = [f.frame_counter for f in frames]
    assert all(b > a for a, b in zip(counters, counters[1:])), counters


def test_16_bit_and_colour_formats(fake):
    with open_camera(URL, name="z", pixel_format="Mono16") as cam:
        deep = cam.capture(2.0)
        assert cam.configure(pixel_format="RGB8") == []
        colour = cam.capture(2.0)
    assert deep.image.dtype == np.uint16 and deep.image.shape == (512, 512) and deep.pixel_format == "Mono16"
    assert colour.image.dtype == np.uint8 and colour.image.ndim == 2
    assert colour.metadata["converted_from"] == "RGB8"
    assert colour.frame_counter > deep.frame_counter


def test_no_frame_within_the_timeout_is_a_device_timeout(fake):
    from drivers.errors import DeviceTimeout

    with open_camera(URL, name="z") as cam:
        cam.arv_device.set_string_feature_value("TriggerSource", "Line0")  # a line nothing drives
        started = time.monotonic()
        with pytest.raises(DeviceTimeout, match="camera z: no complete frame after a software trigger within 0.3 s"):
            cam.capture(timeout_s=0.3)
        assert time.monotonic() - started < 2.0
        cam.arv_device.set_string_feature_value("TriggerSource", "Software")
        assert cam.capture(2.0).image.shape == (512, 512)


def test_a_wrong_serial_is_an_identity_error(fake):
    from drivers.errors import IdentityError

    with pytest.raises(IdentityError, match=f"camera z: .*serial '{SERIAL}', not 'OTHER'"):
        open_camera(URL + "?serial=OTHER", name="z")


def test_no_camera_at_the_address_is_a_lost_connection():
    from drivers.errors import ConnectionLost

    with fake_camera_lock():
        assert _port_is_free()
        with pytest.raises(ConnectionLost, match="camera z: no GigE Vision camera answered at 127.0.0.1"):
            open_camera(URL, name="z")


def test_incomplete_frames_are_never_returned():
    from drivers.errors import DeviceError

    with fake_camera(loss_per_thousand=500), open_camera(URL, name="z", max_incomplete=2) as cam:
        with pytest.raises(DeviceError, match="camera z: 3 incomplete frames in a row, none stored"):
            cam.capture(timeout_s=5.0)
        assert cam.incomplete_discarded == 3


def test_incomplete_frames_are_retried():
    # 0.3 % of packets lost: about 40 % of 512 x 512 frames arrive incomplete.
    with fake_camera(loss_per_thousand=3), open_camera(URL, name="z", max_incomplete=40) as cam:
        frames = []
        while cam.incomplete_discarded == 0 and len(frames) < 40:
            frames.append(cam.capture(timeout_s=10.0))
        assert cam.incomplete_discarded > 0
    assert any(f.metadata["incomplete_discarded"] > 0 for f in frames)
    assert all(f.image.shape == (512, 512) for f in frames)


def test_shutdown_closes_open_cameras_and_aravis_starts_again(fake):
    from drivers.cameras import aravis_backend

    cam = open_camera(URL, name="z")
    cam.capture(2.0)
    aravis_backend.shutdown()
    assert not cam.is_open
    with open_camera(URL, name="z") as again:
        assert again.capture(2.0).image.shape == (512, 512)


CHILD = textwrap.dedent("""
    import sys
    from drivers.cameras import open_camera, aravis_backend
    cam = open_camera("aravis://127.0.0.1", name="child")
    frame = cam.capture(timeout_s=2.0)
    assert frame.image.shape == (512, 512)
    if sys.argv[1] == "tidy":
        cam.close()
        aravis_backend.shutdown()
    print("captured", frame.frame_counter, flush=True)
    # "careless" leaves the camera open and acquiring: the backend's atexit handler tears down.
""")


def test_processes_using_aravis_exit_cleanly(fake):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    for mode in ("tidy", "careless"):  # one after the other: a GigE Vision camera has one controller
        child = subprocess.run([sys.executable, "-c", CHILD, mode], cwd=REPO, env=env, text=True,
                               capture_output=True, timeout=30)
        assert child.returncode == 0, f"{mode}: exit {child.returncode} (negative: killed by a signal)\n{child.stderr}"
        assert "captured" in child.stdout, (mode, child.stdout, child.stderr)
        assert "CRITICAL" not in child.stderr and "abort" not in child.stderr.lower(), (mode, child.stderr)
