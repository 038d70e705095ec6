"""The camera interface every backend implements, its data types, and helpers the backends share.

A ``Camera`` is one physical (or simulated) camera: ``open()`` / ``close()`` (or ``with``),
``info`` and ``features`` to see what it is and what it can do, ``configure()`` to set exposure
(µs), gain (dB) and pixel format where the device has them, ``capture(timeout_s)`` for one
complete frame, ``temperature_c()``, ``link()`` for the GigE Vision stream channel's settings
(packet size, inter-packet delay) as the node map gives them.

Errors are those of ``drivers.errors``, each naming the camera (``camera x``):
``FeatureUnavailable`` for a feature the device lacks, ``LimitError`` for a value outside the
device's range (refused before anything is written), ``DeviceTimeout`` when no complete frame
came within the timeout, ``IdentityError`` when the device is not the one asked for.
A camera object is used by one thread at a time.
"""

from __future__ import annotations

import logging
import math
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from drivers.errors import DeviceError, FeatureUnavailable

log = logging.getLogger(__name__)

FEATURES = ("exposure", "gain", "pixel_format", "software_trigger", "temperature", "frame_counter")
"""Keys of ``Camera.features``, each True when the device has it."""

# GenICam (SFNC) feature names first, the older GigE Vision names after.
EXPOSURE_NODES = ("ExposureTime", "ExposureTimeAbs")
GAIN_NODES = ("Gain", "GainRaw")

MONO8 = frozenset({"Mono8"})
MONO16 = frozenset({"Mono10", "Mono12", "Mono14", "Mono16"})  # unpacked: one little-endian uint16 a pixel
COLOUR = {"RGB8": (3, (0, 1, 2)), "RGBa8": (4, (0, 1, 2)), "BGR8": (3, (2, 1, 0)), "BGRa8": (4, (2, 1, 0))}
SUPPORTED_PIXEL_FORMATS = MONO8 | MONO16 | frozenset(COLOUR)
"""Pixel formats the driver turns into a 2-D grey image (colour ones are converted, and say so)."""

SIGNIFICANT_BITS = {"Mono8": 8, "Mono10": 10, "Mono12": 12, "Mono14": 14, "Mono16": 16}

# PFNC codes (as buffers report them) of the supported formats.
PFNC_CODES = {
    0x01080001: "Mono8", 0x01100003: "Mono10", 0x01100005: "Mono12", 0x01100025: "Mono14",
    0x01100007: "Mono16", 0x02180014: "RGB8", 0x02180015: "BGR8", 0x02200016: "RGBa8", 0x02200017: "BGRa8",
}


@dataclass(frozen=True)
class CameraInfo:
    """What the camera says it is. ``pixel_formats``: those it offers that this driver can deliver."""

    vendor: str
    model: str
    serial: str
    user_id: str | None
    width: int
    height: int
    pixel_formats: tuple[str, ...]


GVSP_HEADERS_BYTES = 20 + 8 + 8
"""IP, UDP and GVSP headers inside every stream packet: GevSCPSPacketSize counts them (GigE Vision 2.0)."""
ETHERNET_FRAMING_BYTES = 14 + 4 + 8 + 12
"""What each packet costs on the wire beyond its IP packet: Ethernet header, FCS, preamble, inter-frame gap."""
GIGABIT_WIRE_BYTES_PER_S = 125e6
"""One gigabit Ethernet link: 10^9 bits/s on the wire."""


@dataclass(frozen=True)
class LinkSettings:
    """A GigE Vision camera's stream channel as its node map says (None where it has no such node).

    ``packet_size_bytes``: GevSCPSPacketSize, the IP packet size of each stream packet, headers included
    (1500 or less without jumbo frames). ``packet_delay_ticks``: GevSCPD, the delay the camera inserts
    between stream packets, in its timestamp ticks; ``tick_frequency_hz``: GevTimestampTickFrequency.
    ``frame_rate_hz``: AcquisitionFrameRate (or ...Abs), the rate it streams at when free-running.
    ``payload_bytes``: PayloadSize, bytes of one frame. ``nodes``: the node names read, by quantity.
    """

    packet_size_bytes: int | None
    packet_delay_ticks: int | None = None
    tick_frequency_hz: float | None = None
    frame_rate_hz: float | None = None
    payload_bytes: int | None = None
    nodes: dict[str, str] = field(default_factory=dict)

    @classmethod
    def from_nodes(cls, found: dict[str, tuple[str, Any]]) -> "LinkSettings | None":
        """From the nodes a backend read, ``{quantity: (node name, value)}`` (quantities: packet_size,
        packet_delay, tick_frequency, frame_rate, payload); None without a packet size (not GigE Vision)."""
        if "packet_size" not in found:
            return None

        def value(key: str, kind: type) -> Any:
            return kind(found[key][1]) if key in found else None
        return cls(packet_size_bytes=value("packet_size", int), packet_delay_ticks=value("packet_delay", int),
                   tick_frequency_hz=value("tick_frequency", float), frame_rate_hz=value("frame_rate", float),
                   payload_bytes=value("payload", int), nodes={k: n for k, (n, _) in found.items()})

    @property
    def packet_delay_s(self) -> float | None:
        """GevSCPD in seconds, where the tick frequency is known (a delay of 0 is 0 s either way)."""
        if self.packet_delay_ticks is None:
            return None
        if self.packet_delay_ticks == 0:
            return 0.0
        return self.packet_delay_ticks / self.tick_frequency_hz if self.tick_frequency_hz else None

    @property
    def packet_payload_bytes(self) -> int | None:
        """Image bytes each stream packet carries (packet size less its IP, UDP and GVSP headers)."""
        if self.packet_size_bytes is None or self.packet_size_bytes <= GVSP_HEADERS_BYTES:
            return None
        return self.packet_size_bytes - GVSP_HEADERS_BYTES

    def wire_factor(self) -> float | None:
        """Wire bytes per image byte at this packet size (1.05 at 1500, 1.008 at 9000)."""
        payload = self.packet_payload_bytes
        if payload is None:
            return None
        return (self.packet_size_bytes + ETHERNET_FRAMING_BYTES) / payload  # type: ignore[operator]

    def ceiling_bytes_per_s(self, line_rate_bytes_per_s: float = GIGABIT_WIRE_BYTES_PER_S) -> float | None:
        """Image bytes a second this camera can send at most: one packet's wire time plus GevSCPD each."""
        payload, delay = self.packet_payload_bytes, self.packet_delay_s
        if payload is None or delay is None:
            return None
        wire_s = (self.packet_size_bytes + ETHERNET_FRAMING_BYTES) / line_rate_bytes_per_s  # type: ignore[operator]
        return payload / (wire_s + delay)


@dataclass(frozen=True)
class Frame:
    """One complete frame; ``image`` is a 2-D array owned by the frame (never a view of a driver buffer).

    ``image``: uint8 for Mono8 (and for colour formats converted to grey), uint16 for Mono10..16
    (values as the device gives them, ``metadata["significant_bits"]`` says how many count).
    ``frame_counter``: the device's frame number where it gives one (``counter_source="device"``;
    a 16-bit GigE Vision block id is unwrapped, and the count continues across acquisition restarts,
    so it keeps increasing; the device's own id is ``metadata["device_frame_id"]``), else the
    driver's own count of frames delivered by this camera object (``"driver"``).
    ``timestamp_s``: the device's clock in seconds where it gives one (``timestamp_source="device"``,
    its epoch is the device's), else the host's ``time.time()`` when the frame arrived (``"host"``).
    ``exposure_us`` / ``gain_db``: the settings in force, where the device has and reports them.
    ``metadata``: backend details, e.g. ``converted_from`` (the device's colour format),
    ``host_time_s``, ``incomplete_discarded`` (incomplete frames retried before this one).
    """

    image: np.ndarray
    frame_counter: int
    counter_source: Literal["device", "driver"]
    timestamp_s: float
    timestamp_source: Literal["device", "host"]
    camera_serial: str
    pixel_format: str
    exposure_us: float | None = None
    gain_db: float | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    @property
    def width(self) -> int:
        return int(self.image.shape[1])

    @property
    def height(self) -> int:
        return int(self.image.shape[0])


class Camera(ABC):
    """A camera. ``name`` is how errors and logs call it (the station's logical id where known)."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._is_open = False

    # --- life cycle ------------------------------------------------------------------------------

    @property
    def device(self) -> str:
        """The name errors carry: ``camera <name>``."""
        return f"camera {self.name}"

    @property
    def is_open(self) -> bool:
        return self._is_open

    def open(self) -> None:
        """Connect and read what the camera is. A second call while open does nothing."""
        if self._is_open:
            return
        self._open()
        self._is_open = True

    def close(self) -> None:
        """Stop acquiring and release the device. Idempotent; never raises for a device already gone."""
        if not self._is_open:
            return
        self._is_open = False
        self._close()

    def __enter__(self) -> Camera:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name!r} {'open' if self._is_open else 'closed'}>"

    # --- what it is and can do -------------------------------------------------------------------

    @property
    def info(self) -> CameraInfo:
        self._require_open()
        return self._info()

    @property
    def features(self) -> dict[str, bool]:
        """Which of ``FEATURES`` the device has (a fresh dict each call)."""
        self._require_open()
        found = self._features()
        return {key: bool(found.get(key, False)) for key in FEATURES}

    def configure(self, exposure_us: float | None = None, gain_db: float | None = None,
                  pixel_format: str | None = None, *, strict: bool = True) -> list[str]:
        """Apply the settings given (None leaves a setting as it is).

        A setting the device lacks (or a pixel format it does not offer, or that the driver cannot
        deliver) raises ``FeatureUnavailable`` naming it, before anything is written; with
        ``strict=False`` it is skipped instead, logged, and its name (``"exposure"``, ``"gain"``,
        ``"pixel_format"``) returned in the list of what was skipped. A value outside the
        device's range raises ``LimitError``. Returns the skipped names ([] when all applied).
        """
        self._require_open()
        _check_setting("exposure_us", exposure_us, minimum_exclusive=0.0)
        _check_setting("gain_db", gain_db)
        features = self.features
        offered = self.info.pixel_formats
        wanted = {"exposure": exposure_us, "gain": gain_db, "pixel_format": pixel_format}
        skipped: list[str] = []
        for key, value in wanted.items():
            if value is None:
                continue
            reason = None
            if not features[key]:
                reason = f"the device has no {key.replace('_', ' ')} control"
            elif key == "pixel_format" and value not in offered:
                reason = f"pixel format {value!r} is not offered (offered: {', '.join(offered) or 'none'})"
            if reason is None:
                continue
            if strict:
                raise FeatureUnavailable(self.device, f"{key}: {reason}")
            log.warning("%s: %s skipped: %s", self.device, key, reason)
            skipped.append(key)
        self._apply_settings(
            exposure_us=None if "exposure" in skipped else exposure_us,
            gain_db=None if "gain" in skipped else gain_db,
            pixel_format=None if "pixel_format" in skipped else pixel_format,
        )
        return skipped

    def capture(self, timeout_s: float) -> Frame:
        """One complete frame, taken after this call: software-triggered where the device can be,
        else the next frame of its free-running acquisition (frames already queued are discarded).

        Incomplete frames are discarded and retried (a bounded number of times). Raises
        ``DeviceTimeout`` naming the camera when no complete frame came within ``timeout_s``.
        """
        self._require_open()
        if not (isinstance(timeout_s, (int, float)) and math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"{self.device}: timeout_s must be a positive number of seconds, not {timeout_s!r}")
        return self._capture(float(timeout_s))

    def temperature_c(self) -> float | None:
        """The device's temperature in °C, or None when it has no such reading."""
        self._require_open()
        if not self._features().get("temperature"):
            return None
        return self._temperature_c()

    def link(self) -> LinkSettings | None:
        """The GigE Vision stream channel's settings read from the node map (GevSCPSPacketSize, GevSCPD,
        ...), or None for a camera without one (a USB3 or software camera)."""
        self._require_open()
        return self._link()

    def _link(self) -> LinkSettings | None:
        return None

    # --- for the backends ------------------------------------------------------------------------

    def _require_open(self) -> None:
        if not self._is_open:
            raise DeviceError(self.device, "not open")

    @abstractmethod
    def _open(self) -> None: ...

    @abstractmethod
    def _close(self) -> None: ...

    @abstractmethod
    def _info(self) -> CameraInfo: ...

    @abstractmethod
    def _features(self) -> dict[str, bool]: ...

    @abstractmethod
    def _apply_settings(self, *, exposure_us: float | None, gain_db: float | None,
                        pixel_format: str | None) -> None:
        """Write the settings that are not None; each is one the device has (checked before)."""

    @abstractmethod
    def _capture(self, timeout_s: float) -> Frame: ...

    @abstractmethod
    def _temperature_c(self) -> float | None: ...


# --- helpers shared by the backends --------------------------------------------------------------

def _check_setting(name: str, value: float | None, minimum_exclusive: float | None = None) -> None:
    if value is None:
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, not {value!r}")
    if minimum_exclusive is not None and value <= minimum_exclusive:
        raise ValueError(f"{name} must be greater than {minimum_exclusive}, not {value!r}")


class Deadline:
    """A point in time ``timeout_s`` from now (monotonic clock)."""

    def __init__(self, timeout_s: float) -> None:
        self.timeout_s = timeout_s
        self._end = time.monotonic() + timeout_s

    def remaining(self) -> float:
        return max(0.0, self._end - time.monotonic())

    def expired(self) -> bool:
        return time.monotonic() >= self._end


def to_grey(values: np.ndarray, width: int, height: int, pixel_format: str,
            row_stride: int | None = None) -> tuple[np.ndarray, dict[str, Any]]:
    """A 2-D image (a new array) from a 1-D array of pixel values, and metadata about it.

    ``values`` holds one element per channel value (uint8, or uint16 for Mono10..16), row after
    row, ``row_stride`` elements a row (default: no padding). Colour formats become grey by the
    ITU-R BT.601 luma weights, rounded, and say so in ``converted_from``. A ValueError when the
    array is too short for the image (an incomplete frame) or the format is not supported.
    """
    if pixel_format in MONO8 or pixel_format in MONO16:
        channels = 1
    elif pixel_format in COLOUR:
        channels = COLOUR[pixel_format][0]
    else:
        raise ValueError(f"pixel format {pixel_format!r} is not supported "
                         f"(supported: {', '.join(sorted(SUPPORTED_PIXEL_FORMATS))})")
    row = width * channels
    stride = row if row_stride is None else row_stride
    needed = stride * (height - 1) + row
    flat = np.ascontiguousarray(values).reshape(-1)
    if height <= 0 or width <= 0 or flat.size < needed:
        raise ValueError(f"{flat.size} values for a {width} x {height} {pixel_format} image that needs {needed}")
    rows = np.lib.stride_tricks.as_strided(flat, shape=(height, row), strides=(stride * flat.itemsize, flat.itemsize))
    meta: dict[str, Any] = {}
    if channels == 1:
        image = np.array(rows, dtype=np.uint8 if pixel_format in MONO8 else np.uint16, copy=True)
        meta["significant_bits"] = SIGNIFICANT_BITS[pixel_format]
        return image, meta
    _, (r, g, b) = COLOUR[pixel_format]
    pixels = rows.reshape(height, width, channels).astype(np.float32)
    grey = 0.299 * pixels[..., r] + 0.587 * pixels[..., g] + 0.114 * pixels[..., b]
    image = np.clip(np.rint(grey), 0, 255).astype(np.uint8)
    meta.update(converted_from=pixel_format, conversion="grey = 0.299 R + 0.587 G + 0.114 B (BT.601), rounded",
                significant_bits=8)
    return image, meta


def bytes_to_grey(raw: bytes | bytearray | memoryview | np.ndarray, width: int, height: int,
                  pixel_format: str, row_padding_bytes: int = 0) -> tuple[np.ndarray, dict[str, Any]]:
    """Like ``to_grey`` from a raw byte buffer (Mono10..16 as little-endian uint16)."""
    data = np.frombuffer(raw, dtype=np.uint8) if not isinstance(raw, np.ndarray) else raw.view(np.uint8).reshape(-1)
    if pixel_format in MONO16:
        usable = data.size - data.size % 2
        values = data[:usable].view("<u2")
        channels, item = 1, 2
    else:
        values = data
        channels, item = (COLOUR[pixel_format][0] if pixel_format in COLOUR else 1), 1
    if row_padding_bytes % item:
        raise ValueError(f"row padding of {row_padding_bytes} bytes does not fit {pixel_format}")
    stride = width * channels + row_padding_bytes // item
    return to_grey(values, width, height, pixel_format, row_stride=stride)


def host_time() -> float:
    """The host's clock, seconds since the epoch (the fallback timestamp)."""
    return time.time()


class FrameCounter:
    """Turns device frame ids into an increasing count; counts frames itself where the device gives none.

    A GigE Vision 1.x block id is 16 bits and runs 1..65535, then 1 again: each wrap adds 65535.
    Some devices number frames afresh when acquisition restarts (e.g. after a pixel format change),
    others go on: after ``restart()`` an id that does not go on from the last one continues the
    count from the last count given.
    """

    def __init__(self) -> None:
        self.delivered = 0
        self._last = 0
        self._base = 0
        self._last_raw: int | None = None
        self._wraps = 0
        self._restarted = False

    def restart(self) -> None:
        """Acquisition starts again; the device may or may not number its frames afresh."""
        self._restarted = True

    def next(self, device_id: int | None) -> tuple[int, Literal["device", "driver"]]:
        self.delivered += 1
        if device_id is None:
            self._last += 1
            return self._last, "driver"
        raw = int(device_id)
        if self._restarted and self._last_raw is not None and raw <= self._last_raw:
            self._base, self._wraps, self._last_raw = self._last, 0, None
        self._restarted = False
        if self._last_raw is not None and raw < self._last_raw and self._last_raw <= 0xFFFF \
                and self._last_raw - raw > 0x8000:
            self._wraps += 1
        self._last_raw = raw
        self._last = self._base + raw + self._wraps * 0xFFFF
        return self._last, "device"


def setting_writes(nodes: dict[str, str], gain_raw_per_db: float, exposure_us: float | None,
                   gain_db: float | None) -> list[tuple[str, float | int, str]]:
    """The GenICam feature writes (node, value, unit) for the requested exposure (µs) and gain (dB).

    ``nodes`` maps ``exposure``/``gain`` to the device's node names; a ``GainRaw`` node takes whole
    raw steps, ``gain_raw_per_db`` of them per dB.
    """
    writes: list[tuple[str, float | int, str]] = []
    if exposure_us is not None:
        writes.append((nodes["exposure"], float(exposure_us), "µs"))
    if gain_db is not None:
        node = nodes["gain"]
        if node == "GainRaw":
            writes.append((node, int(round(gain_db * gain_raw_per_db)), f"raw steps ({gain_db} dB)"))
        else:
            writes.append((node, float(gain_db), "dB"))
    return writes
