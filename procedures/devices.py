"""The devices of one station for one run, opened from its station file, and their cleanup.

The turntable driver is async; the accelerometer and camera drivers are blocking and run in
worker threads, so a slow device never blocks the engine's event loop. Identities are checked
on opening (model and firmware, camera serials), and cleanup always stops the table and turns
the laser off.

Poses are enforced, not assumed: ``go_to_pose`` commands a pose and reads it back within
``pose_tolerance_deg``, and ``go_home`` always ends homed at the home pose (0, 0), whatever
state the table was left in (the controller's home command alone is a no-op once it is homed).
"""

from __future__ import annotations

import asyncio
import logging
import threading
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from typing import AsyncIterator, Callable, TypeVar

from drivers.accelerometer import Accelerometer, SpecificForce
from drivers.cameras import camera_from_url
from drivers.cameras.base import Camera, Frame, LinkSettings
from drivers.errors import ConnectionLost, DeviceError, DeviceFault, IdentityError
from drivers.sim_lab import SimulatedLab
from drivers.station_file import StationFile
from drivers.turntable import Turntable, TurntableLimits, TurntableStatus

log = logging.getLogger(__name__)
T = TypeVar("T")


@dataclass
class StationDevices:
    """Open devices of a station. Blocking drivers are called through the async helpers below."""

    station: StationFile
    turntable: Turntable
    cameras: dict[str, Camera]
    accelerometer: Accelerometer | None = None
    identities: dict[str, dict] = field(default_factory=dict)
    last_frames: dict[str, Frame] = field(default_factory=dict)
    """The latest frame taken of each camera (by the run or a preview), for a preview that cannot grab."""
    _locks: dict[str, threading.Lock] = field(default_factory=dict)

    async def _blocking(self, device: str, fn: Callable[..., T], *args: object) -> T:
        """Run a blocking driver call in a worker thread, one at a time per device.

        The lock is taken inside the worker thread, not in the event loop: a live-guidance task
        cancelled mid-call leaves its thread running until the driver returns, and an asyncio lock
        would already be free then, letting a second thread onto the same serial line.
        """
        lock = self._locks.setdefault(device, threading.Lock())

        def locked() -> T:
            with lock:
                return fn(*args)

        return await asyncio.to_thread(locked)

    @property
    def limits(self) -> TurntableLimits:
        return self.turntable.limits

    async def capture(self, camera_id: str, timeout_s: float | None = None) -> Frame:
        """One frame; ``timeout_s`` defaults to the station file's ``frame_timeout_s`` for the camera."""
        if timeout_s is None:
            timeout_s = self.station.cameras[camera_id].frame_timeout_s
        frame = await self._blocking(f"camera {camera_id}", self.cameras[camera_id].capture, timeout_s)
        self.last_frames[camera_id] = frame
        return frame

    async def link(self, camera_id: str) -> LinkSettings | None:
        """Camera ``camera_id``'s GigE stream channel from its node map (drivers.cameras.base.Camera.link)."""
        return await self._blocking(f"camera {camera_id}", self.cameras[camera_id].link)

    async def measure(self) -> SpecificForce:
        if self.accelerometer is None:
            raise DeviceError("accelerometer", "this station file names no accelerometer")
        return await self._blocking("accelerometer", self.accelerometer.measure)

    async def reset_simulated_lab(self) -> list[str] | None:
        """On a simulated station, put its lab back to the scenario's start (drivers.sim_lab) and
        return what was found otherwise, in words; None on a real station. A control API that does
        not answer is a lost link (ConnectionLost): the run pauses with the reason."""
        if not self.station.simulator:
            return None
        try:
            return await asyncio.to_thread(SimulatedLab(self.station.simulator, timeout_s=30).reset_for_run)
        except DeviceError as exc:
            raise ConnectionLost(exc.device, exc.text) from exc

    async def simulator_truth(self) -> dict | None:
        """The simulated station's truth (simulator-only API), or None for a real station.

        In a worker thread: the simulator may be serving from this very event loop."""
        if not self.station.simulator:
            return None
        return await asyncio.to_thread(SimulatedLab(self.station.simulator, timeout_s=30).truth)


HOME_POSE_DEG = (0.0, 0.0)
"""The home pose (main, aux) in degrees: the zero pose of CONVENTIONS.md (C_b^t = I)."""


class PoseNotReached(DeviceFault):
    """The table reports in position, but its reading is farther from the commanded pose than the
    tolerance: the pose a measurement needs was not reached, so nothing is measured there."""


def pose_tolerance_deg(station: StationFile) -> float:
    """How far (deg, per axis) a reading may be from a commanded pose: five times the turntable's
    stated accuracy (8 arcsec: 0.011 deg), at least 0.005 deg. The reading error of the encoders is
    of the order of the accuracy, so a settled table is within this; a stopped or stalled one is not."""
    return max(0.005, 5.0 * station.turntable.accuracy_arcsec / 3600.0)


def pose_error(reading: tuple[float, float], target: tuple[float, float]) -> float:
    """The larger per-axis distance (deg) between a reading and a target."""
    return max(abs(reading[0] - target[0]), abs(reading[1] - target[1]))


def check_pose(devices: "StationDevices", reading: tuple[float, float], target: tuple[float, float],
               what: str) -> tuple[float, float]:
    """``reading`` if within the tolerance of ``target``; PoseNotReached naming both otherwise."""
    tol = pose_tolerance_deg(devices.station)
    err = pose_error(reading, target)
    if err > tol:
        raise PoseNotReached(devices.turntable.name,
                             f"{what}: commanded main {target[0]:.4f}°, aux {target[1]:.4f}° but the table reads "
                             f"main {reading[0]:.4f}°, aux {reading[1]:.4f}° ({err:.4f}° off, tolerance {tol:.4f}°)")
    return reading


async def go_to_pose(devices: "StationDevices", main_deg: float, aux_deg: float, what: str) -> tuple[float, float]:
    """Command (main, aux) degrees (homing first if the controller has lost its reference), wait
    until in position and read the pose back; returns the reading (deg). PoseNotReached if it is outside ``pose_tolerance_deg``; the driver's errors pass."""
    status = await devices.turntable.wait_idle()  # a table left moving (a jog, a crash mid-move) ends its motion first
    if not status.homed:  # a controller without its reference refuses moves: home it first
        await go_home(devices)
    await devices.turntable.move_to(main_deg, aux_deg)
    reading = await devices.turntable.read_position()
    return check_pose(devices, reading, (main_deg, aux_deg), what)


async def go_home(devices: "StationDevices") -> TurntableStatus:
    """End homed at the home pose, from whatever state: the controller homes if it has lost its
    reference (its home command moves to 0 and sets the flag), and a table already homed but
    elsewhere is moved to the home pose. Idempotent: at home already, nothing moves. Returns the
    status read at the end; PoseNotReached if it is not homed at the home pose then."""
    await devices.turntable.wait_idle()
    status = await devices.turntable.home()
    tol = pose_tolerance_deg(devices.station)
    if not status.homed or pose_error(status.position, HOME_POSE_DEG) > tol or status.moving:
        await devices.turntable.move_to(*HOME_POSE_DEG)
        status = await devices.turntable.read_status()
    if not status.homed:
        raise PoseNotReached(devices.turntable.name, f"home: not homed after homing ({status.describe()})")
    check_pose(devices, status.position, HOME_POSE_DEG, "home")
    return status


def turntable_limits(station: StationFile) -> TurntableLimits:
    t = station.turntable
    return TurntableLimits(main_deg=t.main_limits_deg, aux_deg=t.aux_limits_deg, max_speed_deg_s=t.max_speed_deg_s,
                           accel_deg_s2=t.accel_deg_s2, settle_s=t.settle_s)


@asynccontextmanager
async def open_devices(station: StationFile) -> AsyncIterator[StationDevices]:
    """Open and identify every device of the station; close them all on the way out, whatever happened."""
    turntable = Turntable.from_url(station.turntable.url, turntable_limits(station), profile=station.turntable.profile,
                                   expected_models=tuple(station.turntable.expected_models))
    cameras: dict[str, Camera] = {}
    accelerometer = None
    identities: dict[str, dict] = {}
    try:
        ident = await turntable.connect()
        identities["turntable"] = {"model_id": ident.model_id, "firmware": ident.firmware}
        for cid, cfg in station.cameras.items():
            cam = camera_from_url(cfg.url, name=cid)
            cameras[cid] = cam  # before open(): a half-opened camera is closed too
            await asyncio.to_thread(cam.open)
            info = cam.info
            if cfg.serial and info.serial != cfg.serial:
                raise IdentityError(f"camera {cid}", f"serial {info.serial!r}, the station file says {cfg.serial!r}")
            skipped = await asyncio.to_thread(cam.configure, cfg.exposure_us, cfg.gain_db, None, strict=False)
            identities[f"camera {cid}"] = {"serial": info.serial, "model": info.model, "skipped_settings": skipped}
        if station.accelerometer is not None:
            accelerometer = Accelerometer.from_url(station.accelerometer.url, dialect=station.accelerometer.dialect)
            await asyncio.to_thread(accelerometer.open)
            acc = await asyncio.to_thread(accelerometer.identify)
            await asyncio.to_thread(accelerometer.set_averaging, station.accelerometer.averaging)
            identities["accelerometer"] = {"vendor": acc.vendor, "model": acc.model, "serial": acc.serial,
                                           "firmware": acc.firmware}
        yield StationDevices(station, turntable, cameras, accelerometer, identities)
    finally:
        for cid, cam in cameras.items():
            try:
                await asyncio.to_thread(cam.close)
            except Exception:  # noqa: BLE001 - closing the rest matters more
                log.exception("closing camera %s", cid)
        try:
            if accelerometer is not None:
                await asyncio.to_thread(accelerometer.close)
        finally:
            await turntable.close()


async def make_safe(devices: StationDevices) -> None:
    """The cleanup contract: stop the turntable and turn the laser off; never raises."""
    for what, action in (("stop", devices.turntable.stop), ("laser off", lambda: devices.turntable.set_laser(False))):
        try:
            await asyncio.wait_for(action(), 5.0)
        except Exception:  # noqa: BLE001 - report and carry on with the rest of the cleanup
            log.exception("cleanup: %s failed", what)
