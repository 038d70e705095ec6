"""GenICam cameras through a GenTL producer (.cti) with harvesters: the production backend.

``gentl://<serial or user id>?cti=/path/producer.cti`` (a vendor's producer, e.g. Daheng's, or
the software producer ``viky.cti`` that the genicam wheel ships). Without ``cti`` the producers
named by ``GENICAM_GENTL64_PATH`` are loaded.

GenICam features used: Width, Height, PixelFormat, ExposureTime (or ExposureTimeAbs), Gain
(or GainRaw), TriggerSelector/TriggerMode/TriggerSource = FrameStart/On/Software with
TriggerSoftware, DeviceSerialNumber / DeviceUserID / DeviceVendorName / DeviceModelName (the
GenTL device info where absent), DeviceTemperature. A device without a software trigger runs
free and ``capture`` takes the next frame; one without exposure or gain says so in
``features`` and ``configure`` refuses (or, with ``strict=False``, skips) those settings.

One producer can be opened only once in a process (a second ``Harvester`` on the same .cti sees
no devices), so cameras of one .cti share one ``Harvester``, counted by its users and reset
when the last camera closes. Its device list is refreshed only while no camera of it is open
(``Harvester.update()`` invalidates every open acquirer).
"""

from __future__ import annotations

import logging
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from genicam.genapi import GenericException as GenApiError
from genicam.genapi import OutOfRangeException, is_readable, is_writable
from genicam.gentl import GenericException as GenTLError
from genicam.gentl import ResourceInUseException
from harvesters.core import Callback, Harvester, ImageAcquirer

from drivers.cameras.base import (
    setting_writes,
    EXPOSURE_NODES,
    GAIN_NODES,
    SUPPORTED_PIXEL_FORMATS,
    Camera,
    CameraInfo,
    Deadline,
    Frame,
    FrameCounter,
    LinkSettings,
    host_time,
    to_grey,
)
from drivers.errors import ConnectionLost, DeviceError, DeviceTimeout, IdentityError, LimitError

log = logging.getLogger(__name__)

DRAIN_PROBE_S = 1e-4  # how long one look for an already queued frame waits


@dataclass(frozen=True)
class DeviceSummary:
    """One device a producer offers (from its GenTL device info)."""

    serial: str | None
    user_id: str | None
    vendor: str | None
    model: str | None
    device_id: str | None

    def describe(self) -> str:
        parts = [f"serial {self.serial!r}"]
        if self.user_id:
            parts.append(f"user id {self.user_id!r}")
        parts.append(" ".join(p for p in (self.vendor, self.model) if p) or "?")
        if self.device_id:
            parts.append(self.device_id)
        return ", ".join(parts)


def producer_files(cti: str | os.PathLike[str] | None) -> list[str]:
    """The .cti file(s) to load: ``cti`` itself, or every .cti in GENICAM_GENTL64_PATH's folders."""
    if cti:
        path = Path(cti)
        if not path.is_file():
            raise FileNotFoundError(f"GenTL producer {str(path)!r} does not exist")
        return [str(path.resolve())]
    folders = [f for f in os.environ.get("GENICAM_GENTL64_PATH", "").split(os.pathsep) if f]
    found = sorted(str(p.resolve()) for f in folders if Path(f).is_dir() for p in Path(f).glob("*.cti"))
    if not found:
        raise FileNotFoundError("no GenTL producer: give cti=/path/x.cti or set GENICAM_GENTL64_PATH")
    return found


class _Producer:
    """A Harvester on one set of .cti files, shared by the cameras of this process that use it."""

    _registry: dict[tuple[str, ...], _Producer] = {}
    _lock = threading.Lock()

    def __init__(self, files: tuple[str, ...]) -> None:
        self.files = files
        self.harvester = Harvester()
        for f in files:
            self.harvester.add_file(f, check_existence=True)
        self.harvester.update()
        self.users = 0

    @classmethod
    def acquire(cls, files: list[str]) -> _Producer:
        key = tuple(files)
        with cls._lock:
            producer = cls._registry.get(key)
            if producer is None:
                producer = cls._registry[key] = _Producer(key)
            producer.users += 1
            return producer

    def release(self) -> None:
        with self._lock:
            self.users -= 1
            if self.users > 0:
                return
            self._registry.pop(self.files, None)
        try:
            self.harvester.reset()
        except Exception:  # a producer that fails to close must not stop ours
            log.warning("GenTL producer %s did not reset cleanly", self.files, exc_info=True)

    def refresh(self) -> bool:
        """Rescan the devices, if no camera of this producer is open (the caller's own not counted)."""
        with self._lock:
            if self.users > 1:
                return False
            self.harvester.update()
            return True

    def devices(self) -> list[tuple[Any, DeviceSummary]]:
        out = []
        for info in self.harvester.device_info_list:
            props = info.property_dict
            out.append((info, DeviceSummary(
                serial=_text(props.get("serial_number")), user_id=_text(props.get("user_defined_name")),
                vendor=_text(props.get("vendor")), model=_text(props.get("model")), device_id=_text(props.get("id_")))))
        return out


def list_devices(cti: str | os.PathLike[str] | None = None) -> list[DeviceSummary]:
    """The devices a producer offers (a fresh scan when none of them is open in this process)."""
    producer = _Producer.acquire(producer_files(cti))
    try:
        producer.refresh()
        return [summary for _, summary in producer.devices()]
    finally:
        producer.release()


def _text(value: Any) -> str | None:
    if value is None:
        return None
    text = str(value).strip()
    return text or None


class _CountIncomplete(Callback):
    """Counts the buffers harvesters discards as incomplete."""

    def __init__(self) -> None:
        self.count = 0

    def emit(self, context: object = None) -> None:
        self.count += 1


class HarvestersCamera(Camera):
    """A GenTL device picked by serial number or user id.

    ``ident``: the serial number (tried first) or user id. ``cti``: the producer file (None:
    GENICAM_GENTL64_PATH). ``max_incomplete``: incomplete frames retried per capture before giving
    up. ``gain_raw_per_db``: raw steps per dB for a device with GainRaw only. ``pixel_format``:
    set at open when given. ``free_run``: run free and take the next frame even where the device
    has a software trigger (``features`` still says what the device has).
    """

    def __init__(self, ident: str, cti: str | os.PathLike[str] | None = None, *, name: str | None = None,
                 num_buffers: int = 4, max_incomplete: int = 3, gain_raw_per_db: float = 1.0,
                 pixel_format: str | None = None, free_run: bool = False) -> None:
        super().__init__(name or ident)
        if not ident:
            raise ValueError("a GenTL camera needs a serial number or user id")
        self.ident = ident
        self.cti = cti
        self.num_buffers = int(num_buffers)
        self.max_incomplete = int(max_incomplete)
        self.gain_raw_per_db = float(gain_raw_per_db)
        self._initial_pixel_format = pixel_format
        self.free_run = bool(free_run)
        self._triggered = False
        self._producer: _Producer | None = None
        self._ia: ImageAcquirer | None = None
        self._summary: DeviceSummary | None = None
        self._incomplete = _CountIncomplete()
        self._counter = FrameCounter()
        self._feature_cache: dict[str, bool] = {}
        self._nodes: dict[str, str | None] = {}
        self._device_counter_seen: bool | None = None

    # --- open / close ----------------------------------------------------------------------------

    def _open(self) -> None:
        self._producer = _Producer.acquire(producer_files(self.cti))
        try:
            info, self._summary = self._find_device()
            try:
                self._ia = self._producer.harvester.create(info)
            except ResourceInUseException:
                raise DeviceError(self.device, f"{self._summary.describe()} is already in use") from None
            except GenTLError as exc:
                raise ConnectionLost(self.device, f"cannot open {self._summary.describe()}: {exc}") from None
            self._ia.num_buffers = max(self.num_buffers, 1)
            self._ia.add_callback(ImageAcquirer.Events.INCOMPLETE_BUFFER, self._incomplete)
            self._inspect()
            self._triggered = self._feature_cache["software_trigger"] and not self.free_run
            if self._triggered:
                self._enable_software_trigger()
            elif self._writable("TriggerMode"):
                self._write("TriggerMode", "Off")
            if self._initial_pixel_format:
                self._set_pixel_format(self._initial_pixel_format)
        except BaseException:
            self._release()
            raise
        log.info("%s: opened %s (%s)", self.device, self._summary.describe(), ", ".join(
            k for k, v in self._feature_cache.items() if v) or "no optional features")

    def _find_device(self) -> tuple[Any, DeviceSummary]:
        assert self._producer is not None
        for attempt in range(2):
            devices = self._producer.devices()
            for key in ("serial", "user_id"):
                hits = [(info, s) for info, s in devices if getattr(s, key) == self.ident]
                if len(hits) == 1:
                    return hits[0]
                if len(hits) > 1:
                    raise IdentityError(self.device, f"{len(hits)} devices have {key} {self.ident!r}: "
                                        + "; ".join(s.describe() for _, s in hits))
            if attempt == 0 and not self._producer.refresh():
                break
        listing = "; ".join(s.describe() for _, s in devices) or "none"
        raise IdentityError(self.device, f"no device with serial or user id {self.ident!r} "
                            f"on {', '.join(self._producer.files)}; available: {listing}")

    def _close(self) -> None:
        self._release()

    def _release(self) -> None:
        ia, self._ia = self._ia, None
        if ia is not None:
            try:
                ia.stop()
            except Exception:
                log.warning("%s: stopping the acquisition failed", self.device, exc_info=True)
            try:
                ia.destroy()
            except Exception:
                log.warning("%s: releasing the device failed", self.device, exc_info=True)
        producer, self._producer = self._producer, None
        if producer is not None:
            producer.release()

    # --- nodes -----------------------------------------------------------------------------------

    @property
    def node_map(self) -> Any:
        """The device's GenICam node map, for features this interface does not cover."""
        self._require_open()
        assert self._ia is not None
        return self._ia.remote_device.node_map

    def _node(self, name: str) -> Any | None:
        nm = self._ia.remote_device.node_map  # type: ignore[union-attr]
        try:
            return nm.get_node(name) if nm.has_node(name) else None
        except GenApiError:
            return None

    def _readable(self, name: str) -> bool:
        node = self._node(name)
        try:
            return node is not None and is_readable(node)
        except GenApiError:
            return False

    def _writable(self, name: str) -> bool:
        node = self._node(name)
        try:
            return node is not None and is_writable(node)
        except GenApiError:
            return False

    def _read(self, name: str, default: Any = None) -> Any:
        if not self._readable(name):
            return default
        try:
            return self._node(name).value
        except GenApiError:
            return default

    def _symbolics(self, name: str) -> tuple[str, ...]:
        node = self._node(name)
        try:
            return tuple(node.symbolics) if node is not None else ()
        except (GenApiError, AttributeError):
            return ()

    def _write(self, name: str, value: Any) -> None:
        try:
            self._node(name).value = value
        except OutOfRangeException as exc:
            raise LimitError(self.device, f"{name} = {value!r} refused: {exc}") from None
        except GenApiError as exc:
            raise DeviceError(self.device, f"{name} = {value!r} failed: {exc}") from None

    def _inspect(self) -> None:
        self._nodes = {
            "exposure": next((n for n in EXPOSURE_NODES if self._writable(n)), None),
            "gain": next((n for n in GAIN_NODES if self._writable(n)), None),
        }
        trigger = (self._writable("TriggerMode") and "Software" in self._symbolics("TriggerSource")
                   and self._node("TriggerSoftware") is not None)
        self._feature_cache = {
            "exposure": self._nodes["exposure"] is not None,
            "gain": self._nodes["gain"] is not None,
            "pixel_format": self._writable("PixelFormat"),
            "software_trigger": bool(trigger),
            "temperature": self._readable("DeviceTemperature"),
        }

    def _enable_software_trigger(self) -> None:
        if "FrameStart" in self._symbolics("TriggerSelector") and self._writable("TriggerSelector"):
            self._write("TriggerSelector", "FrameStart")
        self._write("TriggerSource", "Software")
        self._write("TriggerMode", "On")

    # --- Camera ----------------------------------------------------------------------------------

    def _info(self) -> CameraInfo:
        s = self._summary
        assert s is not None
        offered = self._symbolics("PixelFormat") or ((self._read("PixelFormat"),) if self._read("PixelFormat") else ())
        return CameraInfo(
            vendor=_text(self._read("DeviceVendorName")) or s.vendor or "",
            model=_text(self._read("DeviceModelName")) or s.model or "",
            serial=_text(self._read("DeviceSerialNumber")) or s.serial or "",
            user_id=_text(self._read("DeviceUserID")) or s.user_id,
            width=int(self._read("Width", 0)), height=int(self._read("Height", 0)),
            pixel_formats=tuple(f for f in offered if f in SUPPORTED_PIXEL_FORMATS),
        )

    def _features(self) -> dict[str, bool]:
        # Whether the producer numbers its frames is learnt from the first frame (assumed until then).
        return {**self._feature_cache, "frame_counter": self._device_counter_seen is not False}

    def _apply_settings(self, *, exposure_us: float | None, gain_db: float | None,
                        pixel_format: str | None) -> None:
        # every range is checked before anything is written
        writes = setting_writes(self._nodes, self.gain_raw_per_db, exposure_us, gain_db)
        for node, value, unit in writes:
            self._check_range(node, value, unit)
        if pixel_format is not None:
            self._set_pixel_format(pixel_format)
        for node, value, _ in writes:
            self._write(node, value)

    def _check_range(self, node_name: str, value: float, unit: str) -> None:
        node = self._node(node_name)
        try:
            low, high = node.min, node.max
        except (GenApiError, AttributeError):
            return
        if not low <= value <= high:
            raise LimitError(self.device, f"{node_name} = {value} {unit} is outside {low}..{high}")

    def _set_pixel_format(self, pixel_format: str) -> None:
        if self._read("PixelFormat") == pixel_format:
            return
        assert self._ia is not None
        if self._ia.is_acquiring():  # the payload size follows the format: re-arm the stream after
            self._ia.stop()
        self._write("PixelFormat", pixel_format)

    def _exposure_us(self) -> float | None:
        node = self._nodes.get("exposure")
        value = self._read(node) if node else None
        return float(value) if value is not None else None

    def _gain_db(self) -> float | None:
        node = self._nodes.get("gain")
        value = self._read(node) if node else None
        if value is None:
            return None
        return float(value) / self.gain_raw_per_db if node == "GainRaw" else float(value)

    def _temperature_c(self) -> float | None:
        value = self._read("DeviceTemperature")
        return float(value) if value is not None else None

    LINK_NODES = {"packet_size": ("GevSCPSPacketSize",), "packet_delay": ("GevSCPD",),
                  "tick_frequency": ("GevTimestampTickFrequency",), "payload": ("PayloadSize",),
                  "frame_rate": ("AcquisitionFrameRate", "AcquisitionFrameRateAbs")}

    def _link(self) -> LinkSettings | None:
        """From the remote device's node map; None without GevSCPSPacketSize (not a GigE Vision device)."""
        found: dict[str, tuple[str, Any]] = {}
        for key, names in self.LINK_NODES.items():
            for name in names:
                value = self._read(name)
                if value is not None:
                    found[key] = (name, value)
                    break
        return LinkSettings.from_nodes(found)

    # --- capture ---------------------------------------------------------------------------------

    def _capture(self, timeout_s: float) -> Frame:
        ia = self._ia
        assert ia is not None
        deadline = Deadline(timeout_s)
        settings = {"exposure_us": self._exposure_us(), "gain_db": self._gain_db()}
        try:
            if not ia.is_acquiring():
                ia.start()
                self._counter.restart()
            stale = self._drain(ia)
            triggered = self._triggered
            if triggered:
                self._node("TriggerSoftware").execute()
            incomplete = 0
            while not deadline.expired():
                seen = self._incomplete.count
                buffer = ia.try_fetch(timeout=max(deadline.remaining(), 1e-3))
                discarded = self._incomplete.count - seen  # harvesters gives back incomplete ones itself
                if buffer is not None:
                    with buffer:  # queued back on leaving: the image is copied inside
                        frame = self._frame_from(buffer, settings, incomplete, stale)
                    if frame is not None:
                        return frame
                    discarded += 1
                if discarded:
                    incomplete += discarded
                    if incomplete > self.max_incomplete:
                        raise DeviceError(self.device, f"{incomplete} incomplete frames in a row, none stored")
                    if triggered:
                        self._node("TriggerSoftware").execute()
        except (GenTLError, GenApiError) as exc:
            raise DeviceError(self.device, f"acquisition failed: {exc}") from None
        extra = f" ({incomplete} incomplete discarded)" if incomplete else ""
        mode = "after a software trigger" if self._triggered else "from the free-running stream"
        raise DeviceTimeout(self.device, f"no complete frame {mode} within {timeout_s:g} s{extra}")

    def _drain(self, ia: ImageAcquirer) -> int:
        """Give back frames that were already waiting, so the one returned is taken after the call."""
        drained = 0
        for _ in range(max(self.num_buffers, 1) * 2 + 2):
            buffer = ia.try_fetch(timeout=DRAIN_PROBE_S)
            if buffer is None:
                break
            buffer.queue()
            drained += 1
        return drained

    def _frame_from(self, buffer: Any, settings: dict[str, float | None], incomplete: int,
                    stale: int) -> Frame | None:
        """The frame in ``buffer`` (copied), or None when it does not hold a whole image."""
        host_s = host_time()
        try:
            if not buffer.module.is_complete():
                return None
            component = buffer.payload.components[0]
            width, height = int(component.width), int(component.height)
            pixel_format = str(component.data_format)
            channels = int(component.num_components_per_pixel) or 1
            try:
                pad = int(component.x_padding) // max(component.data.itemsize, 1)
            except (GenTLError, AttributeError):
                pad = 0
            image, meta = to_grey(component.data, width, height, pixel_format,
                                  row_stride=width * channels + pad)
        except (IndexError, AttributeError, ValueError) as exc:
            log.warning("%s: frame discarded: %s", self.device, exc)
            return None
        device_id = _optional(lambda: buffer.module.frame_id)
        self._device_counter_seen = device_id is not None
        counter, counter_source = self._counter.next(device_id)
        timestamp_s = _device_seconds(buffer)
        meta.update(host_time_s=host_s, incomplete_discarded=incomplete, stale_discarded=stale,
                    device_frame_id=device_id, producer=self._producer.files if self._producer else None)
        return Frame(
            image=image, frame_counter=counter, counter_source=counter_source,
            timestamp_s=timestamp_s if timestamp_s is not None else host_s,
            timestamp_source="device" if timestamp_s is not None else "host",
            camera_serial=(self._summary.serial or "") if self._summary else "", pixel_format=pixel_format,
            exposure_us=settings["exposure_us"], gain_db=settings["gain_db"], metadata=meta,
        )


def _optional(read: Any) -> Any:
    try:
        return read()
    except (GenTLError, GenApiError, AttributeError):
        return None


def _device_seconds(buffer: Any) -> float | None:
    """The buffer's device timestamp in seconds, or None where the producer gives none."""
    ns = _optional(lambda: buffer.module.timestamp_ns)
    if ns:
        return ns / 1e9
    ticks = _optional(lambda: buffer.module.timestamp)
    frequency = _optional(lambda: buffer.timestamp_frequency)
    if ticks and frequency:
        return ticks / frequency
    return None
