"""The sim camera backend against a stub of the station's camera API (sim_backend's contract), on 127.0.0.1.

``StubStation`` is also what bench/camera_fps.py measures the backend's own cost against.
"""

from __future__ import annotations

import json
import threading
import time
from collections import deque
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import cv2
import numpy as np
import pytest

from drivers.cameras import open_camera
from drivers.cameras.sim_backend import SimCamera
from drivers.errors import ConnectionLost, DeviceError, DeviceTimeout, FeatureUnavailable, IdentityError, ProtocolError

ALL_FEATURES = {"exposure": True, "gain": True, "pixel_format": False, "software_trigger": True,
                "temperature": True, "frame_counter": True}


def describe(camera_id: str, width: int = 64, height: int = 48, pixel_format: str = "Mono8",
             **features: bool) -> dict[str, Any]:
    return {"id": camera_id, "serial": f"SIM-{camera_id.upper()}", "vendor": "MFNS", "model": "SimCam",
            "width": width, "height": height, "pixel_formats": [pixel_format],
            "features": {**ALL_FEATURES, **features}}


class StubStation:
    """A small HTTP server speaking the station's camera contract, scriptable per test.

    ``script[camera_id]`` is a deque of what the next captures answer: ``"ok"`` (the default when
    empty), ``503``, ``504``, ``"stall"`` (no answer until the server stops) or ``"bad-header"``.
    ``requests`` records (method, path, JSON body) of every request.
    """

    def __init__(self, cameras: list[dict[str, Any]] | None = None) -> None:
        self.cameras = {c["id"]: c for c in (cameras or [describe("x"), describe("y", 80, 60, "Mono16")])}
        self.script: dict[str, deque[Any]] = {cid: deque() for cid in self.cameras}
        self.counters = {cid: 0 for cid in self.cameras}
        self.requests: list[tuple[str, str, Any]] = []
        self.stopping = threading.Event()
        self._lock = threading.Lock()
        self._png_cache: dict[tuple[str, int], bytes] = {}
        station = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args: Any) -> None:  # quiet
                pass

            def do_GET(self) -> None:
                station._record(self, None)
                parts = self.path.strip("/").split("/")
                if len(parts) == 2 and parts[0] == "cameras" and parts[1] in station.cameras:
                    return self._json(200, station.cameras[parts[1]])
                if len(parts) == 3 and parts[2] == "temperature" and parts[1] in station.cameras:
                    return self._json(200, {"celsius": 31.5})
                return self._json(404, {"detail": f"no camera {parts[1] if len(parts) > 1 else ''!r}"})

            def do_POST(self) -> None:
                length = int(self.headers.get("Content-Length", 0))
                body = json.loads(self.rfile.read(length) or b"null")
                station._record(self, body)
                parts = self.path.strip("/").split("/")
                if len(parts) != 3 or parts[2] != "capture" or parts[1] not in station.cameras:
                    return self._json(404, {"detail": "no such camera"})
                cid = parts[1]
                with station._lock:
                    action = station.script[cid].popleft() if station.script[cid] else "ok"
                if action == 503:
                    return self._json(503, {"detail": "frame dropped"})
                if action == 504:
                    return self._json(504, {"detail": "frame stalled past its timeout"})
                if action == "stall":
                    station.stopping.wait(10.0)
                    return None
                png, counter = station.render(cid, body.get("exposure_us"))
                self.send_response(200)
                self.send_header("Content-Type", "image/png")
                self.send_header("Content-Length", str(len(png)))
                self.send_header("X-Frame-Counter", "seven" if action == "bad-header" else str(counter))
                self.send_header("X-Timestamp", f"{1000.0 + counter / 25:.6f}")
                self.send_header("X-Exposure-Us", str(body.get("exposure_us") or 10000.0))
                self.end_headers()
                self.wfile.write(png)

            def _json(self, status: int, value: Any) -> None:
                data = json.dumps(value).encode()
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.server.block_on_close = False
        self.port = self.server.server_address[1]
        self.base_url = f"http://127.0.0.1:{self.port}"
        self._thread = threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.05},
                                        name="stub-station", daemon=True)

    def url(self, camera_id: str) -> str:
        return f"sim://127.0.0.1:{self.port}/{camera_id}"

    def render(self, camera_id: str, exposure_us: float | None) -> tuple[bytes, int]:
        """A PNG whose pixels encode the frame counter (a ramp shifted by it); cached per counter mod 256."""
        with self._lock:
            self.counters[camera_id] += 1
            counter = self.counters[camera_id]
        cam = self.cameras[camera_id]
        key = (camera_id, counter % 256)
        if key not in self._png_cache:
            w, h = cam["width"], cam["height"]
            ramp = (np.arange(w)[None, :] + np.arange(h)[:, None] + counter) % 256
            image = ramp.astype(np.uint8) if cam["pixel_formats"] == ["Mono8"] else (ramp * 256 + 7).astype(np.uint16)
            self._png_cache[key] = cv2.imencode(".png", image)[1].tobytes()
        return self._png_cache[key], counter

    def _record(self, handler: BaseHTTPRequestHandler, body: Any) -> None:
        with self._lock:
            self.requests.append((handler.command, handler.path, body))

    def captures(self, camera_id: str) -> list[Any]:
        with self._lock:
            return [b for m, p, b in self.requests if m == "POST" and p == f"/cameras/{camera_id}/capture"]

    def __enter__(self) -> StubStation:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stopping.set()
        self.server.shutdown()
        self.server.server_close()
        self._thread.join(timeout=5)


@pytest.fixture
def station():
    with StubStation([describe("x"), describe("y", 80, 60, "Mono16"),
                      describe("bare", exposure=False, gain=False, temperature=False)]) as stub:
        yield stub


def test_open_reads_what_the_camera_is(station):
    with open_camera(station.url("x"), name="x") as cam:
        info = cam.info
        assert (info.vendor, info.model, info.serial, info.user_id) == ("MFNS", "SimCam", "SIM-X", "x")
        assert (info.width, info.height, info.pixel_formats) == (64, 48, ("Mono8",))
        assert cam.features == {"exposure": True, "gain": True, "pixel_format": False,
                                "software_trigger": True, "temperature": True, "frame_counter": True}
        assert cam.temperature_c() == 31.5


def test_capture_counts_frames_and_sends_the_settings(station):
    with open_camera(station.url("x"), name="x") as cam:
        assert cam.configure(exposure_us=2500.0, gain_db=3.0) == []
        frames = [cam.capture(timeout_s=2.0) for _ in range(5)]
    counters = [f.frame_counter for f in frames]
    assert counters == sorted(counters) and len(set(counters)) == 5
    for f in frames:
        assert f.image.shape == (48, 64) and f.image.dtype == np.uint8
        assert (f.counter_source, f.timestamp_source) == ("device", "device")
        assert f.timestamp_s == pytest.approx(1000.0 + f.frame_counter / 25)
        assert (f.exposure_us, f.gain_db, f.camera_serial, f.pixel_format) == (2500.0, 3.0, "SIM-X", "Mono8")
        assert f.image[0, 0] == f.frame_counter % 256  # the stub's ramp starts at the counter
    sent = station.captures("x")
    assert [b["exposure_us"] for b in sent] == [2500.0] * 5 and [b["gain_db"] for b in sent] == [3.0] * 5
    assert all(0 < b["timeout_s"] <= 2.0 for b in sent)


def test_a_16_bit_camera_gives_uint16_frames(station):
    with SimCamera(station.base_url, "y") as cam:
        frame = cam.capture(2.0)
    assert frame.image.shape == (60, 80) and frame.image.dtype == np.uint16
    assert frame.image[0, 0] == (frame.frame_counter % 256) * 256 + 7


def test_a_stalled_frame_is_a_timeout_naming_the_camera(station):
    station.script["x"].append(504)
    with open_camera(station.url("x"), name="x") as cam:
        with pytest.raises(DeviceTimeout, match="camera x"):
            cam.capture(1.0)
        assert cam.capture(1.0).frame_counter == 1  # the camera is still usable


def test_a_server_that_never_answers_is_a_timeout(station):
    station.script["x"].append("stall")
    with open_camera(station.url("x"), name="x") as cam:
        started = time.monotonic()
        with pytest.raises(DeviceTimeout, match="camera x"):
            cam.capture(0.2)
        assert time.monotonic() - started < 5.0  # bounded by timeout_s + the socket margin


def test_a_dropped_frame_is_asked_for_again(station):
    station.script["x"].append(503)
    with open_camera(station.url("x"), name="x") as cam:
        frame = cam.capture(2.0)
    assert frame.frame_counter == 1 and frame.metadata["dropped_retried"] == 1
    assert len(station.captures("x")) == 2


def test_a_frame_dropped_twice_is_an_error_naming_the_camera(station):
    station.script["x"].extend([503, 503])
    with open_camera(station.url("x"), name="x") as cam:
        with pytest.raises(DeviceError, match="camera x.*dropped 2 times"):
            cam.capture(2.0)
    assert len(station.captures("x")) == 2  # once, and once again, never more


def test_an_unknown_camera_is_an_identity_error(station):
    with pytest.raises(IdentityError, match="camera q.*no camera 'q'"):
        open_camera(station.url("q"), name="q")


def test_a_wrong_serial_is_an_identity_error(station):
    with pytest.raises(IdentityError, match="SIM-X.*not 'OTHER'"):
        open_camera(station.url("x") + "?serial=OTHER")


def test_absent_features_are_refused_or_skipped_and_said(station):
    with open_camera(station.url("bare"), name="bare") as cam:
        assert cam.features["exposure"] is False and cam.features["gain"] is False
        with pytest.raises(FeatureUnavailable, match="camera bare: exposure"):
            cam.configure(exposure_us=1000.0)
        with pytest.raises(FeatureUnavailable, match="gain"):
            cam.configure(gain_db=1.0)
        assert cam.configure(exposure_us=1000.0, gain_db=1.0, strict=False) == ["exposure", "gain"]
        assert cam.temperature_c() is None
        frame = cam.capture(1.0)
    assert station.captures("bare")[-1]["exposure_us"] is None and frame.gain_db is None


def test_a_garbled_header_is_a_protocol_error(station):
    station.script["x"].append("bad-header")
    with open_camera(station.url("x")) as cam, pytest.raises(ProtocolError, match="x-frame-counter"):
        cam.capture(1.0)


def test_no_station_is_a_lost_connection():
    with StubStation() as stub:
        url = stub.url("x")
    with pytest.raises(ConnectionLost):
        open_camera(url, name="x")


def test_close_is_idempotent_and_a_closed_camera_refuses(station):
    cam = open_camera(station.url("x"))
    cam.close()
    cam.close()
    with pytest.raises(DeviceError, match="not open"):
        cam.capture(1.0)
    with pytest.raises(ValueError, match="timeout_s"):
        with open_camera(station.url("x")) as again:
            again.capture(0)


def test_unknown_url_parameters_are_refused(station):
    with pytest.raises(ValueError, match="unknown parameter 'bogus'"):
        open_camera(station.url("x") + "?bogus=1")
    with pytest.raises(ValueError, match="not a camera URL"):
        open_camera("modbus-tcp://127.0.0.1:5020?unit=1")


def test_the_sim_backend_needs_neither_pygobject_nor_harvesters():
    import subprocess
    import sys

    code = ("import sys, drivers.cameras, drivers.cameras.sim_backend; "
            "print(sorted(m for m in ('gi', 'harvesters', 'genicam') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "[]"


def test_the_link_comes_from_the_cameras_node_map_read_afresh():
    nodes = {"GevSCPSPacketSize": 1500, "GevSCPD": 2000, "GevTimestampTickFrequency": 1e9,
             "AcquisitionFrameRate": 30.0, "PayloadSize": 64 * 48}
    with StubStation([{**describe("x"), "nodes": nodes}, describe("usb")]) as stub:
        with open_camera(stub.url("x"), name="x") as cam:
            link = cam.link()
            assert (link.packet_size_bytes, link.packet_delay_ticks, link.frame_rate_hz, link.payload_bytes) == \
                (1500, 2000, 30.0, 64 * 48)
            assert link.packet_delay_s == pytest.approx(2e-6) and link.packet_payload_bytes == 1464
            # one packet on the wire takes (1500 + 38) bytes at 125 MB/s = 12.3 us, then 2 us of delay
            assert link.ceiling_bytes_per_s() == pytest.approx(1464 / (1538 / 125e6 + 2e-6))
            stub.cameras["x"]["nodes"] = {**nodes, "GevSCPSPacketSize": 9000}  # set in the vendor's tool
            assert cam.link().packet_size_bytes == 9000
            stub.cameras["x"]["nodes"] = {**nodes, "GevSCPD": "soon"}
            with pytest.raises(ProtocolError, match="camera x: node GevSCPD"):
                cam.link()
        with open_camera(stub.url("usb"), name="usb") as cam:
            assert cam.link() is None  # no GigE Vision stream channel: nothing to say about packets
