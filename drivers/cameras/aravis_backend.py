"""GigE Vision cameras without a vendor SDK, through Aravis 0.8 (PyGObject): ``aravis://<address>``.

Opened by address only (``Aravis.Camera.new("127.0.0.1")``): this module never runs Aravis's
discovery, which broadcasts through every interface. GenICam features: Width, Height,
PixelFormat, ExposureTime or (older GigE Vision) ExposureTimeAbs in µs, Gain in dB or GainRaw
in device steps (``gain_raw_per_db`` steps a dB, 1 by default), TriggerMode/TriggerSource =
On/Software with TriggerSoftware (free-running where absent), DeviceTemperature. Frames come
from an ``ArvStream`` with a few buffers; a buffer whose status is not SUCCESS (missing packets,
frame timeout, size mismatch) is given back and the frame retried, a bounded number of times.

Teardown. ``close()`` stops acquisition, drops the stream and then the camera. Aravis's own
``Aravis.shutdown()`` is process-wide: it releases the library's interfaces and must come after
every camera and stream is gone, or the process may abort at exit. ``shutdown()`` here closes any
camera of this module still open and then calls it; it is registered with ``atexit`` the first
time Aravis is loaded, so a program that forgets still exits cleanly, and Aravis starts again by
itself if a camera is opened after it. ``gi`` is imported here only, on first use.
"""

from __future__ import annotations

import atexit
import logging
import threading
import weakref
from typing import Any

from drivers.cameras.base import (
    setting_writes,
    EXPOSURE_NODES,
    GAIN_NODES,
    PFNC_CODES,
    SUPPORTED_PIXEL_FORMATS,
    Camera,
    CameraInfo,
    Deadline,
    Frame,
    FrameCounter,
    LinkSettings,
    bytes_to_grey,
    host_time,
)
from drivers.errors import ConnectionLost, DeviceError, DeviceTimeout, IdentityError, LimitError

log = logging.getLogger(__name__)

_lib_lock = threading.Lock()
_lib: dict[str, Any] = {}  # "Aravis", "GLib" once loaded
_open_cameras: weakref.WeakSet[AravisCamera] = weakref.WeakSet()


def _aravis() -> tuple[Any, Any]:
    """The Aravis and GLib modules (imported on first use; atexit shutdown registered then)."""
    with _lib_lock:
        if not _lib:
            try:
                import gi

                gi.require_version("Aravis", "0.8")
                from gi.repository import Aravis, GLib
            except (ImportError, ValueError) as exc:
                raise DeviceError("aravis", f"Aravis 0.8 is not available from Python ({exc}); install the "
                                  "Debian packages gir1.2-aravis-0.8 and the pip package PyGObject<3.51") from None
            _lib.update(Aravis=Aravis, GLib=GLib)
            atexit.register(shutdown)
        return _lib["Aravis"], _lib["GLib"]


def shutdown() -> None:
    """Close every Aravis camera still open in this process, then ``Aravis.shutdown()``.

    Process-wide: call it when no other code of the process uses Aravis (at the end of a program
    or a test module); idempotent, and a no-op when Aravis was never loaded.
    """
    for camera in list(_open_cameras):
        camera.close()
    with _lib_lock:
        aravis = _lib.get("Aravis")
    if aravis is not None:
        import gc

        gc.collect()  # wrappers of streams/buffers kept alive by reference cycles go before the library
        aravis.shutdown()


class AravisCamera(Camera):
    """A GigE Vision camera at ``address``. ``serial``: refuse the camera unless it has this serial.

    ``n_buffers``: stream buffers. ``max_incomplete``: incomplete frames retried per capture.
    ``gain_raw_per_db``: GainRaw steps per dB for a camera without a Gain feature in dB.
    ``pixel_format``: set at open when given. ``free_run``: run free and take the next frame even
    where the camera has a software trigger (``features`` still says what the device has).
    """

    def __init__(self, address: str, *, name: str | None = None, serial: str | None = None,
                 n_buffers: int = 4, max_incomplete: int = 3, gain_raw_per_db: float = 1.0,
                 pixel_format: str | None = None, free_run: bool = False) -> None:
        super().__init__(name or address)
        if not address:
            raise ValueError("an Aravis camera needs an address")
        self.address = address
        self.expected_serial = serial
        self.n_buffers = max(int(n_buffers), 1)
        self.max_incomplete = int(max_incomplete)
        self.gain_raw_per_db = float(gain_raw_per_db)
        self._initial_pixel_format = pixel_format
        self.free_run = bool(free_run)
        self._triggered = False
        self._camera: Any = None
        self._stream: Any = None
        self._acquiring = False
        self._counter = FrameCounter()
        self._feature_cache: dict[str, bool] = {}
        self._nodes: dict[str, str | None] = {}
        self._identity: dict[str, str | None] = {}
        self.incomplete_discarded = 0  # over the camera's life, for tests and diagnostics

    # --- open / close ----------------------------------------------------------------------------

    def _open(self) -> None:
        aravis, glib = _aravis()
        try:
            self._camera = aravis.Camera.new(self.address)
        except glib.Error as exc:
            raise ConnectionLost(self.device, f"no GigE Vision camera answered at {self.address}: {exc.message}") \
                from None
        _open_cameras.add(self)
        try:
            self._identity = {
                "vendor": self._call(self._camera.get_vendor_name),
                "model": self._call(self._camera.get_model_name),
                "serial": self._call(self._camera.get_device_serial_number),
                "user_id": self._string("DeviceUserID"),
            }
            if self.expected_serial is not None and self._identity["serial"] != self.expected_serial:
                raise IdentityError(self.device, f"the camera at {self.address} has serial "
                                    f"{self._identity['serial']!r}, not {self.expected_serial!r}")
            self._inspect()
            self._triggered = self._feature_cache["software_trigger"] and not self.free_run
            if self._triggered:
                self._call(self._camera.set_trigger, "Software")
            else:
                self._call(self._camera.clear_triggers)
                self._call(self._camera.set_acquisition_mode, aravis.AcquisitionMode.CONTINUOUS)
            if self._initial_pixel_format:
                self._set_pixel_format(self._initial_pixel_format)
        except BaseException:
            self._release()
            raise
        log.info("%s: opened %s %s serial %s at %s", self.device, self._identity["vendor"],
                 self._identity["model"], self._identity["serial"], self.address)

    def _close(self) -> None:
        self._release()

    def _release(self) -> None:
        self._stop()
        self._camera = None  # the stream went first, in _stop
        _open_cameras.discard(self)

    def _start(self) -> None:
        if self._acquiring:
            return
        aravis, _ = _aravis()
        stream = self._call(self._camera.create_stream, None, None)
        payload = self._call(self._camera.get_payload)
        for _ in range(self.n_buffers):
            stream.push_buffer(aravis.Buffer.new_allocate(payload))
        self._stream = stream
        self._call(self._camera.start_acquisition)
        self._acquiring = True
        self._counter.restart()

    def _stop(self) -> None:
        if self._acquiring and self._camera is not None:
            try:
                self._camera.stop_acquisition()
            except Exception as exc:
                log.warning("%s: stopping the acquisition failed: %s", self.device, exc)
        self._acquiring = False
        self._stream = None  # drops the stream and its buffers before anything else goes

    # --- features --------------------------------------------------------------------------------

    @property
    def arv_device(self) -> Any:
        """The ``ArvDevice``, for features this interface does not cover (keep no node references)."""
        self._require_open()
        return self._camera.get_device()

    def _call(self, method: Any, *args: Any) -> Any:
        _, glib = _aravis()
        try:
            return method(*args)
        except glib.Error as exc:
            name = getattr(method, "__name__", "call")
            if "timeout" in exc.message.lower():
                raise DeviceTimeout(self.device, f"{name}: {exc.message}") from None
            raise DeviceError(self.device, f"{name}: {exc.message}") from None

    def _available(self, feature: str) -> bool:
        _, glib = _aravis()
        try:
            return bool(self._camera.get_device().is_feature_available(feature))
        except glib.Error:
            return False

    def _string(self, feature: str) -> str | None:
        if not self._available(feature):
            return None
        _, glib = _aravis()
        try:
            return self._camera.get_device().get_string_feature_value(feature) or None
        except glib.Error:
            return None

    def _inspect(self) -> None:
        self._nodes = {
            "exposure": next((n for n in EXPOSURE_NODES if self._available(n)), None),
            "gain": next((n for n in GAIN_NODES if self._available(n)), None),
        }
        self._feature_cache = {
            "exposure": self._nodes["exposure"] is not None,
            "gain": self._nodes["gain"] is not None,
            "pixel_format": self._available("PixelFormat"),
            "software_trigger": bool(self._call(self._camera.is_software_trigger_supported)),
            "temperature": self._available("DeviceTemperature"),
            "frame_counter": True,  # GigE Vision numbers every block (frame) it streams
        }

    def _info(self) -> CameraInfo:
        offered = self._call(self._camera.dup_available_pixel_formats_as_strings) or []
        return CameraInfo(
            vendor=self._identity.get("vendor") or "", model=self._identity.get("model") or "",
            serial=self._identity.get("serial") or "", user_id=self._identity.get("user_id"),
            width=int(self._int("Width")), height=int(self._int("Height")),
            pixel_formats=tuple(f for f in offered if f in SUPPORTED_PIXEL_FORMATS),
        )

    def _int(self, feature: str) -> int:
        return int(self._call(self._camera.get_device().get_integer_feature_value, feature))

    def _features(self) -> dict[str, bool]:
        return dict(self._feature_cache)

    def _apply_settings(self, *, exposure_us: float | None, gain_db: float | None,
                        pixel_format: str | None) -> None:
        dev = self._camera.get_device()
        # every range is checked before anything is written
        writes = setting_writes(self._nodes, self.gain_raw_per_db, exposure_us, gain_db)
        for node, value, unit in writes:
            bounds = dev.get_integer_feature_bounds if isinstance(value, int) else dev.get_float_feature_bounds
            low, high = self._call(bounds, node)
            if not low <= value <= high:
                raise LimitError(self.device, f"{node} = {value} {unit} is outside {low:g}..{high:g}")
        if pixel_format is not None:
            self._set_pixel_format(pixel_format)
        for node, value, _ in writes:
            setter = dev.set_integer_feature_value if isinstance(value, int) else dev.set_float_feature_value
            self._call(setter, node, value)

    def _set_pixel_format(self, pixel_format: str) -> None:
        if self._call(self._camera.get_pixel_format_as_string) == pixel_format:
            return
        self._stop()  # the payload size follows the format: new stream and buffers on the next capture
        self._call(self._camera.set_pixel_format_from_string, pixel_format)

    def _settings(self) -> dict[str, Any]:
        dev = self._camera.get_device()
        out: dict[str, Any] = {"exposure_us": None, "gain_db": None, "meta": {}}
        if self._nodes.get("exposure"):
            out["exposure_us"] = float(self._call(dev.get_float_feature_value, self._nodes["exposure"]))
        node = self._nodes.get("gain")
        if node == "GainRaw":
            raw = int(self._call(dev.get_integer_feature_value, node))
            out["gain_db"] = raw / self.gain_raw_per_db
            out["meta"] = {"gain_raw": raw, "gain_raw_per_db": self.gain_raw_per_db}
        elif node:
            out["gain_db"] = float(self._call(dev.get_float_feature_value, node))
        return out

    def _temperature_c(self) -> float | None:
        return float(self._call(self._camera.get_device().get_float_feature_value, "DeviceTemperature"))

    # GenICam (SFNC) names first; Aravis's own Arv* nodes (its GigE Vision bootstrap registers) where the
    # camera's XML lacks them.
    LINK_NODES = {"packet_size": ("GevSCPSPacketSize", "ArvGevSCPSPacketSize"), "packet_delay": ("GevSCPD", "ArvGevSCPD"),
                  "tick_frequency": ("GevTimestampTickFrequency",), "payload": ("PayloadSize",),
                  "frame_rate": ("AcquisitionFrameRate", "AcquisitionFrameRateAbs")}

    def _link(self) -> LinkSettings | None:
        dev = self._camera.get_device()
        _, glib = _aravis()
        found: dict[str, tuple[str, float]] = {}
        for key, names in self.LINK_NODES.items():
            for name in names:
                if not self._available(name):
                    continue
                getter = dev.get_float_feature_value if key == "frame_rate" else dev.get_integer_feature_value
                try:
                    found[key] = (name, getter(name))
                    break
                except glib.Error:
                    continue
        return LinkSettings.from_nodes(found)

    # --- capture ---------------------------------------------------------------------------------

    def _capture(self, timeout_s: float) -> Frame:
        aravis, _ = _aravis()
        deadline = Deadline(timeout_s)
        settings = self._settings()
        pixel_format = self._call(self._camera.get_pixel_format_as_string)
        self._start()
        stream = self._stream
        stale = self._drain(stream)
        triggered = self._triggered
        if triggered:
            self._call(self._camera.software_trigger)
        incomplete = 0
        while not deadline.expired():
            buffer = stream.timeout_pop_buffer(max(int(deadline.remaining() * 1e6), 1000))
            if buffer is None:
                continue
            try:
                status = buffer.get_status()
                frame = None
                if status == aravis.BufferStatus.SUCCESS:
                    frame = self._frame_from(buffer, pixel_format, settings, incomplete, stale)
            finally:
                stream.push_buffer(buffer)  # the frame holds a copy; the buffer goes back to the stream
            if frame is not None:
                return frame
            incomplete += 1
            self.incomplete_discarded += 1
            log.info("%s: incomplete frame discarded (%s)", self.device, getattr(status, "value_nick", status))
            if incomplete > self.max_incomplete:
                raise DeviceError(self.device, f"{incomplete} incomplete frames in a row, none stored "
                                  f"(last status {getattr(status, 'value_nick', status)})")
            if triggered:
                self._call(self._camera.software_trigger)
        extra = f" ({incomplete} incomplete discarded)" if incomplete else ""
        mode = "after a software trigger" if triggered else "from the free-running stream"
        raise DeviceTimeout(self.device, f"no complete frame {mode} within {timeout_s:g} s{extra}")

    def _drain(self, stream: Any) -> int:
        """Give back frames already waiting, so the one returned is taken after the call."""
        drained = 0
        for _ in range(self.n_buffers * 2 + 2):
            buffer = stream.try_pop_buffer()
            if buffer is None:
                break
            stream.push_buffer(buffer)
            drained += 1
        return drained

    def _frame_from(self, buffer: Any, pixel_format: str, settings: dict[str, Any], incomplete: int,
                    stale: int) -> Frame | None:
        host_s = host_time()
        code = buffer.get_image_pixel_format()
        fmt = PFNC_CODES.get(code, pixel_format)
        width, height = buffer.get_image_width(), buffer.get_image_height()
        try:
            x_padding, _ = buffer.get_image_padding()
        except (AttributeError, TypeError):
            x_padding = 0
        data = buffer.get_image_data() if hasattr(buffer, "get_image_data") else buffer.get_data()
        try:
            image, meta = bytes_to_grey(data, width, height, fmt, row_padding_bytes=int(x_padding))
        except ValueError as exc:
            log.warning("%s: frame discarded: %s", self.device, exc)
            return None
        device_id = int(buffer.get_frame_id())
        counter, counter_source = self._counter.next(device_id)
        ts_ns = int(buffer.get_timestamp())
        meta.update(settings["meta"], host_time_s=host_s, incomplete_discarded=incomplete,
                    stale_discarded=stale, device_frame_id=device_id, address=self.address)
        return Frame(
            image=image, frame_counter=counter, counter_source=counter_source,
            timestamp_s=ts_ns / 1e9 if ts_ns else host_s, timestamp_source="device" if ts_ns else "host",
            camera_serial=self._identity.get("serial") or "", pixel_format=fmt,
            exposure_us=settings["exposure_us"], gain_db=settings["gain_db"], metadata=meta,
        )
