"""Cameras of the simulated station, over its HTTP control API: ``sim://HOST:PORT/<camera id>``.

The contract this backend speaks (the station implements it):

    GET  /cameras/<id>              200 {"id", "serial", "vendor", "model", "width", "height",
                                         "pixel_formats": [...], "features": {exposure, gain,
                                         pixel_format, software_trigger, temperature, frame_counter}}
                                    404 {"detail": ...} for an unknown camera
    POST /cameras/<id>/capture      body {"exposure_us": float|null, "gain_db": float|null, "timeout_s": float}
                                    200 image/png (8- or 16-bit grey), headers X-Frame-Counter,
                                        X-Timestamp (s), X-Exposure-Us
                                    504 {"detail"}: the frame stalled past its timeout -> DeviceTimeout
                                    503 {"detail"}: the frame was dropped -> retried once, then DeviceError
    GET  /cameras/<id>/temperature  200 {"celsius": float}

The description may carry ``"nodes"``, the camera's GigE Vision stream-channel nodes
(GevSCPSPacketSize, GevSCPD, GevTimestampTickFrequency, AcquisitionFrameRate, PayloadSize):
``link()`` reads them afresh, as a node map is read on a real camera.

Exposure and gain are kept by the driver and sent with every capture (the contract has no
separate settings call, nor a pixel format field: a pixel format other than the camera's one is
refused as unavailable). Standard library HTTP only; every request has a socket timeout.
"""

from __future__ import annotations

import json
import logging
import math
import socket
import urllib.error
import urllib.request
from typing import Any

import cv2
import numpy as np

from drivers.cameras.base import (
    SUPPORTED_PIXEL_FORMATS, Camera, CameraInfo, Deadline, Frame, FrameCounter, LinkSettings, host_time,
)
from drivers.errors import ConnectionLost, DeviceError, DeviceTimeout, IdentityError, ProtocolError

log = logging.getLogger(__name__)

MARGIN_S = 0.5  # socket timeout beyond the frame's own timeout
# The station is reached directly, never through a proxy named by the environment.
_OPENER = urllib.request.build_opener(urllib.request.ProxyHandler({}))
CONTROL_TIMEOUT_S = 5.0  # for the description and the temperature


class SimCamera(Camera):
    """Camera ``camera_id`` of the station at ``base_url`` (``http://127.0.0.1:8765``).

    ``serial``: refuse the camera unless the station gives it this serial. ``retries``: how many
    times a dropped frame (503) is asked for again (1, as the contract says).
    """

    def __init__(self, base_url: str, camera_id: str, *, name: str | None = None, serial: str | None = None,
                 retries: int = 1, control_timeout_s: float = CONTROL_TIMEOUT_S) -> None:
        super().__init__(name or camera_id)
        if not camera_id:
            raise ValueError("a sim camera needs a camera id")
        self.base_url = base_url.rstrip("/")
        self.camera_id = camera_id
        self.expected_serial = serial
        self.retries = max(int(retries), 0)
        self.control_timeout_s = float(control_timeout_s)
        self._description: dict[str, Any] = {}
        self._exposure_us: float | None = None
        self._gain_db: float | None = None
        self._counter = FrameCounter()

    @property
    def _url(self) -> str:
        return f"{self.base_url}/cameras/{urllib.request.quote(self.camera_id, safe='')}"

    # --- HTTP ------------------------------------------------------------------------------------

    def _request(self, method: str, url: str, timeout_s: float, body: dict[str, Any] | None = None,
                 ) -> tuple[int, dict[str, str], bytes]:
        """(status, headers, body) of one request; HTTP error statuses are returned, not raised."""
        data = json.dumps(body).encode() if body is not None else None
        request = urllib.request.Request(url, data=data, method=method, headers={
            "Accept": "image/png, application/json", **({"Content-Type": "application/json"} if data else {})})
        try:
            with _OPENER.open(request, timeout=timeout_s) as response:
                return response.status, dict(response.headers.items()), response.read()
        except urllib.error.HTTPError as exc:
            with exc:
                return exc.code, dict(exc.headers.items()) if exc.headers else {}, exc.read()
        except (TimeoutError, socket.timeout):
            raise DeviceTimeout(self.device, f"{method} {url}: no answer within {timeout_s:g} s") from None
        except urllib.error.URLError as exc:
            if isinstance(exc.reason, (TimeoutError, socket.timeout)):
                raise DeviceTimeout(self.device, f"{method} {url}: no answer within {timeout_s:g} s") from None
            raise ConnectionLost(self.device, f"{method} {url}: {exc.reason}") from None
        except (ConnectionError, OSError) as exc:
            raise ConnectionLost(self.device, f"{method} {url}: {exc}") from None

    @staticmethod
    def _detail(body: bytes) -> str:
        try:
            detail = json.loads(body).get("detail")
        except (ValueError, AttributeError):
            detail = None
        return str(detail) if detail else body[:200].decode("utf-8", "replace") or "(no detail)"

    def _json(self, status: int, body: bytes, what: str) -> dict[str, Any]:
        if status != 200:
            raise DeviceError(self.device, f"{what}: HTTP {status}: {self._detail(body)}", code=status)
        try:
            value = json.loads(body)
        except ValueError:
            raise ProtocolError(self.device, f"{what}: not JSON: {body[:100]!r}") from None
        if not isinstance(value, dict):
            raise ProtocolError(self.device, f"{what}: expected a JSON object, got {type(value).__name__}")
        return value

    # --- Camera ----------------------------------------------------------------------------------

    def _open(self) -> None:
        status, _, body = self._request("GET", self._url, self.control_timeout_s)
        if status == 404:
            raise IdentityError(self.device, f"the station at {self.base_url} has no camera "
                                f"{self.camera_id!r}: {self._detail(body)}", code=404)
        description = self._json(status, body, f"GET {self._url}")
        try:
            width, height = int(description["width"]), int(description["height"])
            features = description["features"]
            if not isinstance(features, dict):
                raise TypeError("features is not an object")
            formats = [str(f) for f in description.get("pixel_formats", [])]
        except (KeyError, TypeError, ValueError) as exc:
            raise ProtocolError(self.device, f"camera description incomplete or malformed: {exc}") from None
        serial = str(description.get("serial", ""))
        if self.expected_serial is not None and serial != self.expected_serial:
            raise IdentityError(self.device, f"camera {self.camera_id!r} has serial {serial!r}, "
                                f"not {self.expected_serial!r}")
        self._description = {**description, "width": width, "height": height, "features": features,
                             "pixel_formats": formats, "serial": serial}
        self._exposure_us = self._gain_db = None
        log.info("%s: sim camera %r of %s, serial %s", self.device, self.camera_id, self.base_url, serial)

    def _close(self) -> None:
        self._description = {}

    def _info(self) -> CameraInfo:
        d = self._description
        return CameraInfo(vendor=str(d.get("vendor", "")), model=str(d.get("model", "")), serial=d["serial"],
                          user_id=str(d["id"]) if d.get("id") is not None else None,
                          width=d["width"], height=d["height"],
                          pixel_formats=tuple(f for f in d["pixel_formats"] if f in SUPPORTED_PIXEL_FORMATS))

    def _features(self) -> dict[str, bool]:
        features = dict(self._description["features"])
        # The contract carries no pixel format: only the camera's single format can be "set".
        features["pixel_format"] = bool(features.get("pixel_format")) and len(self._description["pixel_formats"]) == 1
        return features

    def _apply_settings(self, *, exposure_us: float | None, gain_db: float | None,
                        pixel_format: str | None) -> None:
        if exposure_us is not None:
            self._exposure_us = float(exposure_us)
        if gain_db is not None:
            self._gain_db = float(gain_db)

    def _temperature_c(self) -> float | None:
        url = f"{self._url}/temperature"
        status, _, body = self._request("GET", url, self.control_timeout_s)
        value = self._json(status, body, f"GET {url}").get("celsius")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ProtocolError(self.device, f"temperature {value!r} is not a number")
        return float(value)

    def _link(self) -> LinkSettings | None:
        status, _, body = self._request("GET", self._url, self.control_timeout_s)
        nodes = self._json(status, body, f"GET {self._url}").get("nodes")
        if not isinstance(nodes, dict):
            return None

        def checked(name: str) -> float:
            v = nodes[name]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ProtocolError(self.device, f"node {name} = {v!r} is not a number")
            return v
        names = {"packet_size": "GevSCPSPacketSize", "packet_delay": "GevSCPD", "tick_frequency": "GevTimestampTickFrequency",
                 "frame_rate": "AcquisitionFrameRate", "payload": "PayloadSize"}
        return LinkSettings.from_nodes({k: (n, checked(n)) for k, n in names.items() if nodes.get(n) is not None})

    def _capture(self, timeout_s: float) -> Frame:
        deadline = Deadline(timeout_s)
        url = f"{self._url}/capture"
        dropped = 0
        while True:
            frame_timeout = max(deadline.remaining(), 1e-3)
            body = {"exposure_us": self._exposure_us, "gain_db": self._gain_db, "timeout_s": frame_timeout}
            status, headers, payload = self._request("POST", url, frame_timeout + MARGIN_S, body)
            if status == 200:
                return self._frame_from(headers, payload, dropped)
            if status == 504:
                raise DeviceTimeout(self.device, f"no frame within {timeout_s:g} s: {self._detail(payload)}",
                                    code=504)
            if status == 503:
                dropped += 1
                if dropped <= self.retries and not deadline.expired():
                    log.info("%s: frame dropped (%s), asking again", self.device, self._detail(payload))
                    continue
                raise DeviceError(self.device, f"frame dropped {dropped} times: {self._detail(payload)}", code=503)
            if status == 404:
                raise IdentityError(self.device, f"the station has no camera {self.camera_id!r} any more: "
                                    f"{self._detail(payload)}", code=404)
            raise DeviceError(self.device, f"capture: HTTP {status}: {self._detail(payload)}", code=status)

    def _frame_from(self, headers: dict[str, str], payload: bytes, dropped: int) -> Frame:
        host_s = host_time()
        lower = {k.lower(): v for k, v in headers.items()}
        image = cv2.imdecode(np.frombuffer(payload, dtype=np.uint8), cv2.IMREAD_UNCHANGED) if payload else None
        if image is None:
            raise ProtocolError(self.device, f"capture answered {len(payload)} bytes that are no PNG image")
        meta: dict[str, Any] = {"host_time_s": host_s, "dropped_retried": dropped, "station": self.base_url}
        if image.ndim == 3:  # the contract says grey; a colour PNG is made grey, and says so
            code = cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
            meta["converted_from"] = "BGRA8" if image.shape[2] == 4 else "BGR8"
            image = cv2.cvtColor(image, code)
        if image.dtype not in (np.uint8, np.uint16):
            raise ProtocolError(self.device, f"PNG of {image.dtype} pixels, expected 8 or 16 bit")
        width, height = self._description["width"], self._description["height"]
        if image.shape != (height, width):
            raise ProtocolError(self.device, f"frame is {image.shape[1]} x {image.shape[0]}, "
                                f"the camera says {width} x {height}")
        device_counter = self._number(lower, "x-frame-counter", int)
        counter, counter_source = self._counter.next(device_counter)
        timestamp = self._number(lower, "x-timestamp", float)
        exposure = self._number(lower, "x-exposure-us", float)
        formats = self._description["pixel_formats"]
        pixel_format = formats[0] if len(formats) == 1 else ("Mono8" if image.dtype == np.uint8 else "Mono16")
        meta["device_frame_id"] = device_counter
        meta["significant_bits"] = 8 if image.dtype == np.uint8 else 16
        return Frame(
            image=np.ascontiguousarray(image), frame_counter=counter, counter_source=counter_source,
            timestamp_s=timestamp if timestamp is not None else host_s,
            timestamp_source="device" if timestamp is not None else "host",
            camera_serial=self._description["serial"], pixel_format=pixel_format,
            exposure_us=exposure if exposure is not None else self._exposure_us,
            gain_db=self._gain_db if self._description["features"].get("gain") else None, metadata=meta,
        )

    def _number(self, headers: dict[str, str], name: str, kind: type) -> Any:
        text = headers.get(name)
        if text is None or text.strip() == "":
            return None
        try:
            value = kind(text.strip())
        except ValueError:
            raise ProtocolError(self.device, f"header {name}: {text!r} is not a number") from None
        if isinstance(value, float) and not math.isfinite(value):
            raise ProtocolError(self.device, f"header {name}: {text!r} is not a finite number")
        return value
