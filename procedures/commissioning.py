"""Commissioning: a check of every device of a station that exercises it without risk, and camera set-up
from the board's own image.

``await commission(station)`` returns one :class:`Check` per finding, each ``pass``, ``warn`` or ``fail``
with what was measured and, when not a pass, what to do:

* turntable: reachable, identity and firmware (the profile's model ids or the station file's
  ``expected_models``), status (faults, homed), and a small move inside the limits (``move_deg``, 1 deg
  by default, on both axes and back) that must be seen in the encoder;
* accelerometer: reachable in its dialect, identity, and the noise of ``noise_samples`` readings against
  the dialect's noise density (its datasheet figure);
* each camera: reachable, identity (serial), pixel format, frames: ``frames`` captures with the station
  file's exposure and gain, counting those dropped or incomplete and measuring the frame rate; and, with
  the board in view, its histogram (no saturated white squares, black-to-white contrast above
  ``MIN_CONTRAST``, temporal noise) and focus (the corners' edge width); its stream channel (packet size
  GevSCPSPacketSize and inter-packet delay GevSCPD from the node map, :func:`packet_check`: jumbo frames
  wanted above ``JUMBO_NEEDED_BYTES_PER_S``);
* the cameras together: their bandwidth on one gigabit link, packet overhead included (:func:`link_check`).

:func:`propose_exposure` brings a camera to a passing histogram (exposure first, gain only when the
exposure would exceed ``max_exposure_us``) and :func:`camera_setup` writes what it found to the station
file. Angles in degrees, times in seconds, exposure in microseconds, gain in dB, grey levels in DN.
"""

from __future__ import annotations

import asyncio
import logging
import math
import statistics
import threading
import time
from pathlib import Path
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import cv2
import numpy as np

from drivers.accelerometer import Accelerometer
from drivers.accelerometer_dialect import G0
from drivers.cameras import camera_from_url
from drivers.cameras.base import ETHERNET_FRAMING_BYTES, GIGABIT_WIRE_BYTES_PER_S, Camera, Frame, LinkSettings
from drivers.errors import (
    ConnectionLost,
    DeviceError,
    DeviceFault,
    DeviceTimeout,
    IdentityError,
    LimitError,
    ProtocolError,
)
from drivers.station_file import StationFile
from drivers.turntable import ModbusExceptionReply, Turntable, TurntableLimits
from solver.detection import detect_board

log = logging.getLogger(__name__)

Status = Literal["pass", "warn", "fail"]
ORDER: dict[str, int] = {"pass": 0, "warn": 1, "fail": 2}

MIN_CONTRAST = 0.30
"""Black-to-white contrast (white median - black median) / full scale below which corners are weak."""
MAX_SATURATED = 0.001
"""Fraction of the white squares' pixels at full scale above which the board is saturated."""
TARGET_WHITE = 0.80
"""Where camera set-up puts the white squares' median, as a fraction of full scale."""
MAX_EDGE_WIDTH_PX = 3.5
"""A 10-90 % edge width beyond this is out of focus (a sharp lens on these boards gives 1-2 px)."""


@dataclass
class Check:
    """One finding: ``device`` (``turntable``, ``accelerometer``, ``camera x``), ``check`` (what was tried),
    ``status``, ``detail`` (what was measured) and ``advice`` (what to do; empty on a pass)."""

    device: str
    check: str
    status: Status
    detail: str
    advice: str = ""
    values: dict[str, Any] = field(default_factory=dict)


def worst(checks: list[Check]) -> Status:
    return max((c.status for c in checks), key=ORDER.__getitem__, default="pass")


def plain(value: Any) -> Any:
    """``value`` as strict JSON data: numpy scalars and arrays as numbers and lists, tuples as lists,
    NaN and infinities as None."""
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return plain(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)


def check_dict(check: Check) -> dict[str, Any]:
    """A check as strict JSON data (``values`` through :func:`plain`)."""
    return {"device": check.device, "check": check.check, "status": check.status, "detail": check.detail,
            "advice": check.advice, "values": plain(check.values)}


# --- the turntable -------------------------------------------------------------------------------

def _limits(station: StationFile) -> TurntableLimits:
    t = station.turntable
    return TurntableLimits(main_deg=t.main_limits_deg, aux_deg=t.aux_limits_deg, max_speed_deg_s=t.max_speed_deg_s,
                           accel_deg_s2=t.accel_deg_s2, settle_s=t.settle_s)


def _link_advice(url: str) -> str:
    return (f"nothing answers on {url}: check the controller is powered, the cable (RS-485 A/B, termination) "
            "or the network, the URL's port and unit id, and that no other program holds the line")


def _small_target(position: float, limits: tuple[float, float], step: float) -> float:
    """position + step if inside the limits, else position - step."""
    return position + step if limits[0] <= position + step <= limits[1] else position - step


Viewer = Callable[[], "dict[int, np.ndarray] | None"]
"""Board corners (id -> pixel) seen by a camera now, or None when it does not see the board."""


def board_viewer(camera: Camera, board, timeout_s: float) -> Viewer:  # noqa: ANN001
    """A Viewer on an open camera: one frame, the board's corners by id."""
    def look() -> dict[int, np.ndarray] | None:
        detection = detect_board(camera.capture(timeout_s).image, board)
        if not detection.ok:
            return None
        return {int(i): p for i, p in zip(detection.ids, detection.image_points)}
    return look


def image_shift_px(before: dict[int, np.ndarray] | None, after: dict[int, np.ndarray] | None) -> float | None:
    """Median displacement (px) of the corners seen in both views, None unless both saw the board."""
    if not before or not after:
        return None
    common = sorted(set(before) & set(after))
    if not common:
        return None
    return float(np.median([np.linalg.norm(after[i] - before[i]) for i in common]))


MIN_IMAGE_SHIFT_PX = 2.0
"""A small move the camera that sees the board should see: 1 deg at 1600 px focal length is about 28 px."""


async def check_turntable(station: StationFile, *, move_deg: float = 1.0, move: bool = True,
                          request_timeout_s: float = 0.5, retries: int = 1,
                          viewer: tuple[str, Viewer] | None = None) -> list[Check]:
    """The turntable's checks; ``viewer`` (camera name, Viewer) also looks for the small move in the image."""
    t = station.turntable
    dev = "turntable"
    out: list[Check] = []
    table = Turntable.from_url(t.url, _limits(station), profile=t.profile, expected_models=t.expected_models,
                               request_timeout_s=request_timeout_s, retries=retries, retry_budget_s=2.0)
    try:
        try:
            ident = await table.connect()
        except (ConnectionLost, DeviceTimeout) as exc:
            return [Check(dev, "reachable", "fail", exc.text, _link_advice(t.url))]
        except IdentityError as exc:
            return [Check(dev, "reachable", "pass", f"{t.url} answers"),
                    Check(dev, "identity", "fail", exc.text,
                          f"another controller (or another map) answers: check turntable.profile "
                          f"({t.profile}) matches the controller, or add its model id to turntable.expected_models "
                          "if it is a compatible model")]
        except ModbusExceptionReply as exc:
            return [Check(dev, "reachable", "pass", f"{t.url} answers"),
                    Check(dev, "identity", "fail", exc.text,
                          f"the controller refuses the identity registers of profile {t.profile}: the profile does "
                          "not describe this controller (choose or write the right one)")]
        out.append(Check(dev, "reachable", "pass", f"{t.url} answers (profile {t.profile})"))
        out.append(Check(dev, "identity", "pass", f"model 0x{ident.model_id:04X}, firmware {ident.firmware_version}",
                         values={"model_id": ident.model_id, "firmware": ident.firmware_version}))
        status = await table.read_status()
        values = {"main_deg": status.main_deg, "aux_deg": status.aux_deg, "fault_code": status.fault_code}
        if status.estop_latched or status.fault:
            out.append(Check(dev, "status", "fail", status.describe(),
                             "clear the cause, then reset the fault (the UI's device panel, or the controller's "
                             "own panel); an emergency stop needs its button released first", values))
            return out
        if not status.homed:
            out.append(Check(dev, "status", "warn", status.describe(),
                             "home the table (it moves both axes to their zero), then run the doctor again for "
                             "the move check", values))
            return out
        out.append(Check(dev, "status", "pass", status.describe(), values=values))
        if not move:
            return out
        out.append(await _small_move(table, station, status.main_deg, status.aux_deg, move_deg, viewer))
    finally:
        await table.close()
    return out


async def _small_move(table: Turntable, station: StationFile, main0: float, aux0: float, step: float,
                      viewer: tuple[str, Viewer] | None = None) -> Check:
    t = station.turntable
    look = None if viewer is None else viewer[1]
    before = await asyncio.to_thread(look) if look else None
    shift: list[float | None] = [None]

    async def seen_in_image() -> None:
        if look is not None and before is not None:
            shift[0] = image_shift_px(before, await asyncio.to_thread(look))

    def image_text() -> str:
        if viewer is None or before is None:
            return ""
        return (f"; camera {viewer[0]} saw the board move {shift[0]:.1f} px" if shift[0] is not None
                else f"; camera {viewer[0]} lost the board")
    dev = "turntable"
    res = max(table.profile.field("position_main").resolution, table.profile.field("position_aux").resolution)
    tol = 5 * t.accuracy_arcsec / 3600.0 + 2 * res + 1e-4
    main1 = _small_target(main0, t.main_limits_deg, step)
    aux1 = _small_target(aux0, t.aux_limits_deg, step)
    speed = min(5.0, t.max_speed_deg_s)
    try:
        try:
            await table.move_to(main1, aux1, speed)
        finally:
            await seen_in_image()
        seen = await table.read_position()
        await table.move_to(main0, aux0, speed)
        back = await table.read_position()
    except DeviceFault as exc:
        text = exc.text
        if "was not made" in text:
            return Check(dev, "small move", "fail", f"asked for {step:g} deg on each axis: {text}{image_text()}",
                         "the encoder does not follow the axes: check the encoder cable and coupling (a "
                         "slipping coupling, an encoder unplugged), then the profile's position registers "
                         "and scale")
        return Check(dev, "small move", "fail", f"the controller faulted during a {step:g} deg move: {text}",
                     "clear the cause (see the fault text) and reset the fault")
    except DeviceTimeout as exc:
        return Check(dev, "small move", "fail", exc.text,
                     "the table did not reach the target in time: check the drive is enabled, the speed and "
                     "acceleration limits, and the in-position window of the controller")
    except LimitError as exc:
        return Check(dev, "small move", "fail", exc.text, "the controller refused a target inside the station's "
                                                          "limits: the station file's limits exceed the controller's")
    moved = (seen[0] - main0, seen[1] - aux0)
    want = (main1 - main0, aux1 - aux0)
    err = max(abs(moved[0] - want[0]), abs(moved[1] - want[1]))
    back_err = max(abs(back[0] - main0), abs(back[1] - aux0))
    detail = (f"asked ({want[0]:+.4f}, {want[1]:+.4f}) deg, the encoder saw ({moved[0]:+.4f}, {moved[1]:+.4f}); "
              f"back within {back_err * 3600:.1f} arcsec{image_text()}")
    values = {"asked_deg": want, "seen_deg": moved, "error_deg": err, "return_error_deg": back_err, "tolerance_deg": tol,
              "image_shift_px": shift[0]}
    if err > tol or back_err > tol:
        scale = [m / w for m, w in zip(moved, want) if abs(w) > 0]
        return Check(dev, "small move", "fail", detail,
                     f"the encoder moved {', '.join(f'{s:.3f}' for s in scale)} x what was asked: check the "
                     "profile's position scale and unit, and the encoder's resolution setting", values)
    if viewer is not None and before is not None and (shift[0] is None or shift[0] < MIN_IMAGE_SHIFT_PX):
        return Check(dev, "small move", "fail", detail,
                     f"the encoder says the table moved but camera {viewer[0]} saw the board move "
                     f"{'out of view' if shift[0] is None else f'{shift[0]:.1f} px'}: the axes may not be turning "
                     "(a decoupled motor, a simulated axis) or the camera is not on the turntable", values)
    return Check(dev, "small move", "pass", detail, values=values)


# --- the accelerometer ---------------------------------------------------------------------------

def check_accelerometer(station: StationFile, *, samples: int = 20, averaging: int = 16,
                        timeout_s: float = 0.5) -> list[Check]:
    cfg = station.accelerometer
    dev = "accelerometer"
    if cfg is None:
        return [Check(dev, "configured", "warn", "the station file names no accelerometer",
                      "add [accelerometer] with its url (and dialect) for levelling")]
    acc = Accelerometer.from_url(cfg.url, dialect=cfg.dialect, timeout_s=timeout_s, retries=1)
    out: list[Check] = []
    try:
        try:
            acc.open()
            ident = acc.identify()
        except ConnectionLost as exc:
            return [Check(dev, "reachable", "fail", exc.text,
                          f"cannot open {cfg.url}: check the device path (a USB adapter may have moved, "
                          "ls /dev/serial/by-id), permissions (group dialout) and that nothing else holds it")]
        except DeviceTimeout as exc:
            return [Check(dev, "reachable", "fail", exc.text,
                          "the line is open but nothing answers: check the sensor's power, the baud rate in the "
                          "URL, TX/RX wiring")]
        except (ProtocolError, DeviceFault) as exc:
            return [Check(dev, "reachable", "pass", f"{cfg.url} answers"),
                    Check(dev, "identity", "fail", exc.text,
                          f"the sensor answers in another dialect than {cfg.dialect!r}: set accelerometer.dialect "
                          "to the sensor's (or write a dialect file for it)")]
        out.append(Check(dev, "reachable", "pass", f"{cfg.url} answers (dialect {cfg.dialect})"))
        out.append(Check(dev, "identity", "pass", f"{ident.vendor} {ident.model}, serial {ident.serial}, "
                                                  f"firmware {ident.firmware}", values=asdict(ident)))
        d = acc.dialect
        n = max(d.averaging_range[0], min(averaging, d.averaging_range[1]))
        try:
            acc.set_averaging(n)
            readings = [acc.measure() for _ in range(samples)]
        except DeviceError as exc:
            out.append(Check(dev, "noise", "fail", exc.text, "the sensor stopped answering measurements properly: "
                                                             "check the line (noise, ground) and the sensor"))
            return out
        spec = d.noise_density_ug * 1e-6 * G0 * math.sqrt(d.sample_rate_hz / 2) / math.sqrt(n)
        sd = max(statistics.stdev([getattr(r, a) for r in readings]) for a in ("ax", "ay", "az"))
        norm = statistics.fmean(r.norm for r in readings)
        ratio = sd / spec
        detail = (f"{samples} readings at averaging {n}: largest axis sigma {sd * 1e3:.3f} mm/s^2, "
                  f"spec {spec * 1e3:.3f} ({ratio:.2f} x); |f| {norm:.4f} m/s^2")
        values = {"sigma_m_s2": sd, "spec_m_s2": spec, "ratio": ratio, "norm_m_s2": norm}
        if abs(norm - G0) > 0.05 * G0:
            out.append(Check(dev, "noise", "fail", detail, "the sensor does not read 1 g at rest: wrong unit in the "
                                                           "dialect, or a faulty sensor", values))
        elif ratio > 4.0:
            out.append(Check(dev, "noise", "fail", detail, "far noisier than its datasheet: vibration (pumps, doors), "
                                                           "a loose mount, or a faulty sensor", values))
        elif ratio > 2.0:
            out.append(Check(dev, "noise", "warn", detail, "noisier than its datasheet: check for vibration; "
                                                           "levelling will take more averaging", values))
        else:
            out.append(Check(dev, "noise", "pass", detail, values=values))
    finally:
        acc.close()
    return out


# --- cameras: the board's image ---------------------------------------------------------------

@dataclass(frozen=True)
class BoardImage:
    """What one frame (and a second for the noise) says about the board: grey levels in DN."""

    seen: bool
    full_scale: int
    white_dn: float | None = None
    black_dn: float | None = None
    saturated_fraction: float = 0.0
    """Of the white squares' pixels (or, board not found, of the whole image) at full scale."""
    contrast: float | None = None
    noise_dn: float | None = None
    edge_width_px: float | None = None
    reason: str | None = None

    @property
    def saturated(self) -> bool:
        return self.saturated_fraction > MAX_SATURATED

    def problems(self) -> list[str]:
        out = []
        if not self.seen:
            out.append(f"board not found ({self.reason})")
        if self.saturated:
            out.append(f"{self.saturated_fraction:.1%} of the white at full scale")
        if self.contrast is not None and self.contrast < MIN_CONTRAST:
            out.append(f"contrast {self.contrast:.2f} below {MIN_CONTRAST:.2f}")
        return out

    @property
    def passing(self) -> bool:
        return self.seen and not self.problems()


def _full_scale(frame: Frame) -> int:
    bits = frame.metadata.get("significant_bits") or (8 if frame.image.dtype == np.uint8 else 16)
    return (1 << int(bits)) - 1


def analyse_board_image(frame: Frame, board, second: Frame | None = None) -> BoardImage:  # noqa: ANN001
    """The board's histogram in ``frame``: white and black squares split by Otsu inside the corners' hull,
    the fraction of white at full scale, contrast, temporal noise (from ``second``, the same view again)
    and the corners' edge width."""
    image = frame.image
    full = _full_scale(frame)
    if image.ndim != 2:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    detection = detect_board(image, board)
    if not detection.ok:
        at_max = float(np.mean(image >= full))
        return BoardImage(False, full, saturated_fraction=at_max, reason=detection.reason)
    hull = cv2.convexHull(detection.image_points.astype(np.float32)).astype(np.int32)
    mask = np.zeros(image.shape, np.uint8)
    cv2.fillConvexPoly(mask, hull, 1)
    mask = cv2.erode(mask, np.ones((3, 3), np.uint8)) > 0
    pixels = image[mask].astype(np.float64)
    scaled = np.clip(pixels * (255.0 / full), 0, 255).astype(np.uint8).reshape(-1, 1)
    threshold, _ = cv2.threshold(scaled, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    white = pixels[scaled.ravel() > threshold]
    black = pixels[scaled.ravel() <= threshold]
    if len(white) == 0 or len(black) == 0:
        return BoardImage(True, full, reason="no black/white split inside the board")
    white_dn, black_dn = float(np.median(white)), float(np.median(black))
    noise = None
    if second is not None and second.image.shape == image.shape:
        diff = image.astype(np.float64) - second.image.astype(np.float64)
        usable = mask & (image < full) & (second.image < full)
        if usable.sum() > 100:
            noise = float(np.std(diff[usable]) / math.sqrt(2.0))
    return BoardImage(True, full, white_dn, black_dn, float(np.mean(white >= full)),
                      (white_dn - black_dn) / full, noise, detection.edge_width_px)


def _grab(camera: Camera, timeout_s: float) -> Frame:
    return camera.capture(timeout_s)


@dataclass
class ExposureProposal:
    exposure_us: float
    gain_db: float
    image: BoardImage
    steps: list[dict] = field(default_factory=list)


def propose_exposure(camera: Camera, board, *, exposure_us: float, gain_db: float = 0.0,  # noqa: ANN001
                     max_exposure_us: float = 100_000.0, min_exposure_us: float = 10.0, max_gain_db: float = 24.0,
                     timeout_s: float = 5.0, max_steps: int = 10) -> ExposureProposal:
    """Exposure (then gain) that puts the white squares' median at ``TARGET_WHITE`` of full scale with none
    saturated. From a saturated image (the median is clipped, so unknown) the exposure is divided by 4 and
    tried again; from an unsaturated one it is scaled to the target in one step and checked. Raises
    DeviceError if the board is never seen unsaturated within ``max_steps``."""
    steps: list[dict] = []
    exposure, gain = exposure_us, gain_db
    for _ in range(max_steps):
        camera.configure(exposure_us=exposure, gain_db=gain, strict=False)
        first, second = _grab(camera, timeout_s), _grab(camera, timeout_s)
        seen = analyse_board_image(first, board, second)
        steps.append({"exposure_us": exposure, "gain_db": gain, "white_dn": seen.white_dn,
                      "saturated_fraction": seen.saturated_fraction, "seen": seen.seen})
        if seen.passing and seen.white_dn is not None and abs(seen.white_dn / seen.full_scale - TARGET_WHITE) < 0.1:
            return ExposureProposal(exposure, gain, seen, steps)
        if seen.saturated or (not seen.seen and seen.saturated_fraction > 0.05):
            exposure = max(min_exposure_us, exposure / 4.0)
            if exposure == min_exposure_us and gain > 0:
                gain = max(0.0, gain - 12.0)
            continue
        if not seen.seen or seen.white_dn is None or seen.white_dn <= 0:
            raise DeviceError(camera.device, f"the board is not in view ({seen.reason}): put it in front of the "
                                             "camera, then run the set-up again")
        factor = TARGET_WHITE * seen.full_scale / seen.white_dn
        total = exposure * 10 ** (gain / 20.0) * factor
        exposure = min(max_exposure_us, max(min_exposure_us, total))
        gain = min(max_gain_db, max(0.0, 20.0 * math.log10(total / exposure))) if total > exposure else 0.0
    raise DeviceError(camera.device, f"no passing histogram in {max_steps} steps (last: "
                                     f"{', '.join(steps and [str(steps[-1])])})")


# --- cameras: the checks --------------------------------------------------------------------

def check_camera(station: StationFile, camera_id: str, *, frames: int = 10,
                 stop: threading.Event | None = None) -> list[Check]:
    """The camera's checks; ``stop``, once set, ends the frame loop early (the checks so far are returned)."""
    cfg = station.cameras[camera_id]
    dev = f"camera {camera_id}"
    out: list[Check] = []
    try:
        camera = camera_from_url(cfg.url, name=camera_id)
    except ValueError as exc:
        return [Check(dev, "reachable", "fail", str(exc), "fix the camera's url in the station file")]
    try:
        try:
            camera.open()
        except DeviceError as exc:
            return [Check(dev, "reachable", "fail", exc.text,
                          "the camera is not found: check its power (PoE), cable and network (same subnet as the "
                          "NIC, `mfns cameras --cti FILE` lists what the GenTL producer sees)")]
        info = camera.info
        out.append(Check(dev, "reachable", "pass", f"{info.vendor} {info.model}", values={"model": info.model}))
        if cfg.serial and info.serial != cfg.serial:
            out.append(Check(dev, "identity", "fail", f"serial {info.serial!r}, the station file says {cfg.serial!r}",
                             "another camera answers at this address: bind cameras by serial in the station file "
                             "(`mfns cameras --cti FILE` lists them)"))
            return out
        out.append(Check(dev, "identity", "pass", f"serial {info.serial}", values={"serial": info.serial}))
        mono = [p for p in info.pixel_formats if p.startswith("Mono")]
        if not mono:
            out.append(Check(dev, "pixel format", "warn", f"offers {', '.join(info.pixel_formats) or 'nothing usable'}",
                             "a colour format is converted to grey: a mono camera (or Mono8/Mono12) gives sharper "
                             "corners"))
        else:
            out.append(Check(dev, "pixel format", "pass", f"offers {', '.join(info.pixel_formats)}"))
        if (info.width, info.height) != (cfg.width, cfg.height):
            out.append(Check(dev, "size", "fail", f"{info.width} x {info.height}, the station file says "
                                                  f"{cfg.width} x {cfg.height}",
                             "set the camera's region of interest to the full sensor or correct width/height"))
        camera.configure(exposure_us=cfg.exposure_us, gain_db=cfg.gain_db, strict=False)
        got: list[Frame] = []
        arrived: list[float] = []  # host monotonic s, when each good frame came
        failed: list[str] = []
        dropped = 0
        t0 = time.monotonic()
        for _ in range(frames):
            if stop is not None and stop.is_set():
                frames = len(got) + len(failed)
                break
            try:
                frame = camera.capture(cfg.frame_timeout_s)
            except DeviceError as exc:
                failed.append(exc.text)
                continue
            dropped += int(frame.metadata.get("dropped_retried", 0)) + int(frame.metadata.get("incomplete_discarded", 0))
            got.append(frame)
            arrived.append(time.monotonic())
        elapsed = time.monotonic() - t0
        rate = frame_rate_hz(got, arrived)
        counters = [f.frame_counter for f in got]
        gaps = sum(1 for a, b in zip(counters, counters[1:]) if b != a + 1)
        detail = (f"{len(got)} of {frames} frames in {elapsed:.2f} s ({rate:.1f} frames/s); "
                  f"{dropped} dropped or incomplete and retried, {len(failed)} failed")
        values = {"frames": frames, "good": len(got), "failed": len(failed), "retried": dropped,
                  "frames_per_s": rate, "counter_gaps": gaps}
        link_advice = ("frames are lost on the link: use jumbo frames (GevSCPSPacketSize 9000 and MTU 9000 on the "
                       "NIC), a dedicated NIC or switch port per camera, an inter-packet delay when three cameras "
                       "share a link, and check the cable")
        if failed:
            out.append(Check(dev, "frames", "fail", detail + f" (last: {failed[-1]})", link_advice, values))
        elif dropped:
            out.append(Check(dev, "frames", "warn", detail, link_advice, values))
        else:
            out.append(Check(dev, "frames", "pass", detail, values=values))
        if got:
            try:
                link = camera.link()
            except DeviceError as exc:
                out.append(Check(dev, "packet size", "warn", f"the node map's stream channel could not be read: "
                                 f"{exc.text}", "check GevSCPSPacketSize and GevSCPD in the vendor's tool"))
            else:
                out.append(packet_check(dev, link, frame_bytes=got[-1].image.nbytes, measured_rate_hz=rate))
        if len(got) >= 2:
            out.extend(_board_checks(dev, analyse_board_image(got[-2], station.board, got[-1]), cfg.exposure_us))
    finally:
        camera.close()
    return out


STANDARD_PACKET_BYTES = 1500
"""The largest packet without jumbo frames (Ethernet's standard MTU)."""
JUMBO_PACKET_BYTES = 9000
JUMBO_NEEDED_BYTES_PER_S = 0.25 * GIGABIT_WIRE_BYTES_PER_S
"""This project's rule: a camera streaming more than a quarter of a gigabit link (31 MB/s, over 21 000 packets
a second at 1500 bytes) gets jumbo frames, so the host handles six times fewer packets."""


def frame_rate_hz(frames: list[Frame], arrived_s: list[float]) -> float:
    """Frames per second from the intervals between frames: N frames at r frames/s span (N-1)/r s, and
    a frame already buffered comes back at once, so N over the elapsed time overstates r (11.7 for the
    simulator's 10 over 3 frames). The device's timestamps where every frame has one and they increase,
    else the host's arrival times (``arrived_s``, monotonic s); 0 with fewer than two frames."""
    if len(frames) < 2:
        return 0.0
    stamps = [f.timestamp_s for f in frames]
    device = (all(f.timestamp_source == "device" for f in frames)
              and all(b > a for a, b in zip(stamps, stamps[1:])))
    times = stamps if device else arrived_s
    span = times[-1] - times[0]
    return (len(frames) - 1) / span if span > 0 else 0.0


def packet_check(dev: str, link: LinkSettings | None, *, frame_bytes: int, measured_rate_hz: float) -> Check:
    """The camera's stream channel: packet size (GevSCPSPacketSize) and inter-packet delay (GevSCPD) against
    what it streams, ``frame_bytes`` (PayloadSize where the node map has it) times its frame rate (the larger
    of AcquisitionFrameRate and ``measured_rate_hz``). Values in bytes, bytes/s, frames/s."""
    payload = (link.payload_bytes if link is not None and link.payload_bytes else None) or frame_bytes
    rate = max(measured_rate_hz, (link.frame_rate_hz or 0.0) if link is not None else 0.0)
    stream = payload * rate
    values: dict[str, Any] = {"frame_bytes": payload, "frame_rate_hz": rate, "stream_bytes_per_s": stream,
                              "wire_bytes_per_s": stream, "packet_size_bytes": None, "packet_delay_ticks": None}
    if rate <= 0:  # none measured (Preparation takes one frame) and none in the node map: nothing to judge it on
        values.update(frame_rate_hz=None, stream_bytes_per_s=None, wire_bytes_per_s=None)
        if link is not None:
            values.update(packet_size_bytes=link.packet_size_bytes, packet_delay_ticks=link.packet_delay_ticks,
                          nodes=dict(link.nodes))
        size = "" if link is None else f"GevSCPSPacketSize {link.packet_size_bytes} bytes; "
        return Check(dev, "packet size", "pass", f"{size}frame rate unknown (no AcquisitionFrameRate in the node "
                                                 "map, none measured): the bandwidth is not judged", values=values)
    if link is None:
        return Check(dev, "packet size", "pass", f"no GigE Vision stream channel in the node map (not a GigE camera); "
                                                 f"{stream / 1e6:.1f} MB/s at {rate:.1f} frames/s", values=values)
    wire = stream * (link.wire_factor() or 1.0)
    ceiling = link.ceiling_bytes_per_s()
    packets = stream / link.packet_payload_bytes if link.packet_payload_bytes else None
    values.update(wire_bytes_per_s=wire, packet_size_bytes=link.packet_size_bytes,
                  packet_delay_ticks=link.packet_delay_ticks, packet_delay_s=link.packet_delay_s,
                  tick_frequency_hz=link.tick_frequency_hz, ceiling_bytes_per_s=ceiling, packets_per_s=packets,
                  nodes=dict(link.nodes))
    delay = ("" if link.packet_delay_ticks is None else f", GevSCPD {link.packet_delay_ticks} ticks"
             + (f" ({link.packet_delay_s * 1e6:.1f} us)" if link.packet_delay_s else ""))
    detail = (f"GevSCPSPacketSize {link.packet_size_bytes} bytes{delay}; {stream / 1e6:.1f} MB/s at {rate:.1f} "
              f"frames/s" + (f" ({packets:,.0f} packets/s)" if packets else ""))
    if link.packet_size_bytes is not None and link.packet_size_bytes <= STANDARD_PACKET_BYTES \
            and stream > JUMBO_NEEDED_BYTES_PER_S:
        return Check(dev, "packet size", "warn", detail,
                     f"this camera streams {stream / 1e6:.1f} MB/s, over the {JUMBO_NEEDED_BYTES_PER_S / 1e6:.0f} MB/s "
                     f"that want jumbo frames: set GevSCPSPacketSize to {JUMBO_PACKET_BYTES} (or the largest the camera "
                     f"takes) and the NIC's MTU to {JUMBO_PACKET_BYTES} (`ip link set <nic> mtu {JUMBO_PACKET_BYTES}`; "
                     "a switch between them must pass jumbo frames too), then run the doctor again", values)
    if ceiling is not None and stream > ceiling:
        return Check(dev, "packet size", "warn", detail + f"; the delay caps it at {ceiling / 1e6:.1f} MB/s",
                     f"GevSCPD holds this camera below what it streams, so frames arrive late or incomplete: lower "
                     f"GevSCPD, or the frame rate to {ceiling / payload:.1f} frames/s", values)
    return Check(dev, "packet size", "pass", detail, values=values)


def _board_checks(dev: str, seen: BoardImage, exposure_us: float | None) -> list[Check]:
    values = {k: v for k, v in asdict(seen).items()}
    if not seen.seen:
        if seen.saturated_fraction > 0.05:
            return [Check(dev, "histogram", "fail", f"board not found, {seen.saturated_fraction:.0%} of the image "
                                                    "at full scale: saturated",
                          "far too much light or exposure: run `mfns doctor --setup-cameras` (it proposes the "
                          "exposure from the board) or lower exposure_us", values)]
        return [Check(dev, "histogram", "warn", f"no board in view ({seen.reason}): image checks skipped",
                      "put the board in this camera's view to check exposure and focus", values)]
    out = []
    detail = (f"white {seen.white_dn:.0f} / black {seen.black_dn:.0f} of {seen.full_scale} DN, contrast "
              f"{seen.contrast:.2f}, {seen.saturated_fraction:.2%} of the white saturated"
              + (f", noise {seen.noise_dn:.2f} DN" if seen.noise_dn is not None else ""))
    if seen.saturated:
        out.append(Check(dev, "histogram", "fail", "saturated board: " + detail,
                         f"the white squares clip, so corners shift: lower the exposure (now {exposure_us} us) or "
                         "the light; `mfns doctor --setup-cameras` proposes a value and writes it", values))
    elif seen.contrast is not None and seen.contrast < MIN_CONTRAST:
        out.append(Check(dev, "histogram", "warn", "low contrast: " + detail,
                         "raise the exposure or the light (`mfns doctor --setup-cameras`), or reduce glare on "
                         "the board", values))
    else:
        out.append(Check(dev, "histogram", "pass", detail, values=values))
    if seen.edge_width_px is None:
        out.append(Check(dev, "focus", "warn", "edge width not measurable", "check the focus by eye", values))
    elif seen.edge_width_px > MAX_EDGE_WIDTH_PX:
        out.append(Check(dev, "focus", "warn", f"corner edges {seen.edge_width_px:.2f} px wide (sharp: below "
                                               f"{MAX_EDGE_WIDTH_PX} px)",
                         "refocus on the board at its working distance, then lock the focus ring", values))
    else:
        out.append(Check(dev, "focus", "pass", f"corner edges {seen.edge_width_px:.2f} px wide", values=values))
    return out


def propose_camera_setup(sf: StationFile) -> dict:
    """Each camera's exposure and gain proposed from the board's histogram (:func:`propose_exposure`),
    nothing written. Returns ``{"proposals": {camera: {...}}, "lines": [one line per camera], "station": the
    station file with the proposals in it}``."""
    proposals: dict[str, dict] = {}
    lines: list[str] = []
    updated = dict(sf.cameras)
    for cid, cfg in sf.cameras.items():
        camera = camera_from_url(cfg.url, name=cid)
        try:
            camera.open()
            found = propose_exposure(camera, sf.board, exposure_us=cfg.exposure_us or 10_000.0,
                                     gain_db=cfg.gain_db or 0.0, timeout_s=cfg.frame_timeout_s)
        except DeviceError as exc:
            lines.append(f"camera {cid}: no proposal: {exc.text}")
            continue
        finally:
            camera.close()
        seen = found.image
        proposals[cid] = {"exposure_us": found.exposure_us, "gain_db": found.gain_db, "white_dn": seen.white_dn,
                          "black_dn": seen.black_dn, "contrast": seen.contrast, "noise_dn": seen.noise_dn,
                          "saturated_fraction": seen.saturated_fraction, "edge_width_px": seen.edge_width_px,
                          "steps": found.steps}
        lines.append(f"camera {cid}: exposure {cfg.exposure_us} -> {found.exposure_us:.0f} us, gain "
                     f"{found.gain_db:.1f} dB: white {seen.white_dn:.0f}, black {seen.black_dn:.0f} of "
                     f"{seen.full_scale} DN, {seen.saturated_fraction:.2%} saturated, contrast {seen.contrast:.2f}"
                     + (f", focus: edges {seen.edge_width_px:.2f} px" if seen.edge_width_px else ""))
        updated[cid] = cfg.model_copy(update={"exposure_us": round(found.exposure_us, 1),
                                              "gain_db": round(found.gain_db, 2)})
    return {"proposals": proposals, "lines": lines, "station": sf.model_copy(update={"cameras": updated})}


def setup_cameras_in_file(path) -> dict:  # noqa: ANN001 - a str or Path
    """Propose each camera's exposure and gain (:func:`propose_camera_setup`) and write them to the station
    file at ``path`` (the previous file kept as ``path.bak``). Returns ``{"proposals": {camera: {...}},
    "lines": [what was done, one line per camera], "station": the station file written}``."""
    import shutil

    from drivers.station_file import load_station, with_camera_settings

    path = Path(path)
    found = propose_camera_setup(load_station(path))
    if found["proposals"]:
        proposed = found["station"].cameras
        # only these keys change: the lab's comments, layout and relative paths stay as written
        text = with_camera_settings(path.read_text(encoding="utf-8"), {
            cid: {"exposure_us": proposed[cid].exposure_us, "gain_db": proposed[cid].gain_db}
            for cid in found["proposals"]})
        shutil.copyfile(path, path.with_name(path.name + ".bak"))
        # written beside it, then renamed over it: a write that fails half way (a full disk) leaves the file
        # as it was, never a truncated station file the next start cannot read
        tmp = path.with_name(path.name + ".tmp")
        try:
            tmp.write_text(text, encoding="utf-8")
            load_station(tmp)  # what is written must load, before it replaces the file
            tmp.replace(path)
        finally:
            tmp.unlink(missing_ok=True)
        found["station"] = load_station(path)
        found["lines"].append(f"wrote {path} (previous file: {path.name}.bak)")
    return found


# --- all of it ---------------------------------------------------------------------------------

async def _opened_in_thread(open_fn: Callable[[StationFile], "tuple[str, Camera] | None"],
                            station: StationFile) -> "tuple[str, Camera] | None":
    """``open_fn(station)`` in a thread; if the caller is abandoned meanwhile, the camera the thread still
    opens is closed when it returns (nobody else would)."""
    found = asyncio.ensure_future(asyncio.to_thread(open_fn, station))

    def close_unclaimed(f: asyncio.Future) -> None:
        if not f.cancelled() and f.exception() is None and f.result() is not None:
            f.result()[1].close()
    try:
        return await asyncio.shield(found)
    except asyncio.CancelledError:
        found.add_done_callback(close_unclaimed)
        raise


async def commission(station: StationFile, *, frames: int = 10, move_deg: float = 1.0, move: bool = True,
                     noise_samples: int = 20, progress: Callable[[Check], None] | None = None,
                     stop: threading.Event | None = None) -> list[Check]:
    """Every device's checks, turntable first (its move is the only motion, small and inside the limits).
    ``progress(check)`` is called as each check completes; ``stop``, once set, ends the checks early at the
    next device or frame (those done are returned)."""
    checks: list[Check] = []

    def add(found: list[Check]) -> None:
        for c in found:
            checks.append(c)
            if progress is not None:
                progress(c)

    viewer_camera = await _opened_in_thread(_camera_seeing_the_board, station) if move else None
    try:
        viewer = None
        if viewer_camera is not None:
            cid, cam = viewer_camera
            viewer = (cid, board_viewer(cam, station.board, station.cameras[cid].frame_timeout_s))
        add(await check_turntable(station, move_deg=move_deg, move=move, viewer=viewer))
    finally:
        if viewer_camera is not None:
            await asyncio.to_thread(viewer_camera[1].close)
    if stop is not None and stop.is_set():
        return checks
    add(await asyncio.to_thread(check_accelerometer, station, samples=noise_samples))
    links: dict[str, dict[str, Any]] = {}
    for cid in station.cameras:
        if stop is not None and stop.is_set():
            return checks
        found = await asyncio.to_thread(check_camera, station, cid, frames=frames, stop=stop)
        add(found)
        links.update({cid: c.values for c in found
                      if c.check == "packet size" and c.values.get("wire_bytes_per_s") is not None})
    if links:
        add([link_check(links)])
    return checks


async def preparation_checks(devices, *, readings: int = 5) -> list[Check]:  # noqa: ANN001 - StationDevices
    """The doctor's fast subset on a run's open devices (no motion): the turntable's status, the
    accelerometer's noise over ``readings`` readings, one frame per camera, its packet size against its
    frame rate (:func:`packet_check`) and its histogram when the board is in view. Failures are reported, never raised: the run's own steps refuse what they cannot use."""
    station = devices.station
    out: list[Check] = []
    try:
        status = await devices.turntable.read_status()
        out.append(Check("turntable", "status", "fail" if status.fault or status.estop_latched else "pass",
                         status.describe(), "clear the fault and reset it" if status.fault else ""))
    except DeviceError as exc:
        out.append(Check("turntable", "status", "fail", exc.text, _link_advice(station.turntable.url)))
    if devices.accelerometer is not None:
        try:
            forces = [await devices.measure() for _ in range(readings)]
            d, n = devices.accelerometer.dialect, devices.accelerometer.averaging or 1
            spec = d.noise_density_ug * 1e-6 * G0 * math.sqrt(d.sample_rate_hz / 2) / math.sqrt(n)
            sd = max(statistics.stdev([getattr(f, a) for f in forces]) for a in ("ax", "ay", "az"))
            out.append(Check("accelerometer", "noise", "warn" if sd > 4 * spec else "pass",
                             f"{readings} readings: sigma {sd * 1e3:.3f} mm/s^2, spec {spec * 1e3:.3f}",
                             "vibration or a loose mount: levelling will be slow" if sd > 4 * spec else ""))
        except DeviceError as exc:
            out.append(Check("accelerometer", "noise", "fail", exc.text, "check the sensor's line"))
    for cid, camera in devices.cameras.items():
        try:
            frame = await devices.capture(cid)
        except DeviceError as exc:
            out.append(Check(f"camera {cid}", "frames", "fail", exc.text, "check the camera's link"))
            continue
        try:
            link = await devices.link(cid)  # one driver call at a time per camera
        except DeviceError as exc:
            log.warning("camera %s: the stream channel could not be read: %s", cid, exc)
        else:
            out.append(packet_check(f"camera {cid}", link, frame_bytes=frame.image.nbytes, measured_rate_hz=0.0))
        seen = await asyncio.to_thread(analyse_board_image, frame, station.board)
        if seen.seen or seen.saturated_fraction > 0.05:
            out += [c for c in _board_checks(f"camera {cid}", seen, station.cameras[cid].exposure_us)
                    if c.check == "histogram"]
    return out


async def commissioning_warnings(ctx) -> list[dict]:  # noqa: ANN001 - a procedures.engine StepContext
    """For a run's Preparation: :func:`preparation_checks` on the run's devices, each one not passing emitted
    as a ``warning`` event with what to do; returns the checks as dicts (the step's output)."""
    try:
        checks = await preparation_checks(ctx.devices)
    except Exception as exc:  # noqa: BLE001 - a check that breaks must not stop the run it only advises
        log.exception("commissioning checks failed")
        ctx.emit("warning", message=f"the commissioning checks could not run: {exc!r}")
        return []
    for c in checks:
        if c.status != "pass":
            ctx.emit("warning", message=f"{c.device}: {c.check} {c.status}: {c.detail}"
                                        + (f"; {c.advice}" if c.advice else ""))
    return [{"device": c.device, "check": c.check, "status": c.status, "detail": c.detail} for c in checks]


def link_check(cameras: dict[str, dict[str, Any]]) -> Check:
    """The cameras together on one gigabit link: ``cameras`` maps a camera id to its packet check's values
    (``wire_bytes_per_s``: what it streams with its packets' overhead; ``packet_size_bytes``,
    ``tick_frequency_hz``). Warns above 90 % of the link, with the GevSCPD that lets them share it."""
    cameras = {c: v for c, v in cameras.items() if v.get("wire_bytes_per_s") is not None}  # a stream known
    total = sum(v["wire_bytes_per_s"] for v in cameras.values())
    share = total / GIGABIT_WIRE_BYTES_PER_S
    per = {c: v["wire_bytes_per_s"] for c, v in cameras.items()}
    detail = (f"{len(cameras)} cameras together {total / 1e6:.1f} MB/s on the wire at their frame rates "
              f"({share:.1%} of one gigabit link); " + ", ".join(f"{c} {r / 1e6:.1f}" for c, r in per.items()))
    values: dict[str, Any] = {"bytes_per_s": total, "share_of_gige": share, "per_camera": per}
    if share <= 0.9:
        return Check("cameras", "link", "pass", detail, values=values)
    n = len(cameras)
    size = max((v.get("packet_size_bytes") or STANDARD_PACKET_BYTES) for v in cameras.values())
    packet_s = (size + ETHERNET_FRAMING_BYTES) / GIGABIT_WIRE_BYTES_PER_S
    ticks = {c: round((n - 1) * packet_s * v["tick_frequency_hz"]) for c, v in cameras.items() if v.get("tick_frequency_hz")}
    values["suggested_packet_delay_ticks"] = ticks
    share_advice = (f"; on one shared link set GevSCPD to about {(n - 1) * packet_s * 1e6:.0f} us on each camera "
                    f"({', '.join(f'{c} {t} ticks' for c, t in ticks.items())}) so their packets interleave" if n > 1 else "")
    return Check("cameras", "link", "warn", detail,
                 f"the cameras would saturate one GigE link: give each its own NIC port, or lower the frame rates by "
                 f"{share / 0.9:.1f} x{share_advice}", values)


def _camera_seeing_the_board(station: StationFile) -> tuple[str, Camera] | None:
    """The first camera that sees the board now, opened (the caller closes it), or None."""
    for cid, cfg in station.cameras.items():
        try:
            camera = camera_from_url(cfg.url, name=cid)
            camera.open()
        except (DeviceError, ValueError):
            continue
        try:
            camera.configure(exposure_us=cfg.exposure_us, gain_db=cfg.gain_db, strict=False)
            if board_viewer(camera, station.board, cfg.frame_timeout_s)() is not None:
                return cid, camera
        except DeviceError:
            pass
        camera.close()
    return None


def format_table(checks: list[Check]) -> str:
    """A plain-text table: device, check, status, what was measured, what to do."""
    rows = [("device", "check", "status", "measured", "what to do")]
    rows += [(c.device, c.check, c.status.upper(), c.detail, c.advice) for c in checks]
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    lines = []
    for r in rows:
        lines.append("  ".join(r[i].ljust(widths[i]) for i in range(3)) + "  " + r[3]
                     + (f"\n{'':{sum(widths) + 6}}-> {r[4]}" if r[4] and r is not rows[0] else ""))
    summary = {s: sum(c.status == s for c in checks) for s in ORDER}
    lines.append(f"\n{summary['pass']} pass, {summary['warn']} warn, {summary['fail']} fail")
    return "\n".join(lines)


__all__ = ["Check", "check_dict", "plain", "commission", "check_turntable", "check_accelerometer", "check_camera", "format_table", "worst",
           "analyse_board_image", "propose_exposure", "propose_camera_setup", "packet_check", "link_check", "setup_cameras_in_file", "preparation_checks", "commissioning_warnings",
           "BoardImage",
           "ExposureProposal"]
