"""One worker per station: a thread with its own event loop that owns the station's hardware.

The API never touches a device itself: it asks the worker (:meth:`StationWorker.call`) and
waits at most ``device_timeout_s``, so a slow or hung device delays one answer, never the API.
In the worker's loop:

- the scheduler starts the station's next queued run (queue order, ``scheduled_for`` honoured)
  whenever the station is free: one run owns the hardware at a time, a second is queued,
  never interleaved;
- while no run executes, an idle session keeps the devices open for the device panel, jog and
  camera preview (opened on demand, closed after ``idle_close_s`` without demand and before a
  run starts, since a serial line or a GigE camera has one owner);
- the monitor reads the turntable (position, flags, laser) every ``monitor_interval_s`` from
  whichever session is open, and the accelerometer while idle, into :attr:`snapshot`.

On start the worker marks the station's unfinished runs interrupted (they were running when
the service stopped); :meth:`resume` runs one again on request.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import threading
import time
from concurrent.futures import Future
from contextlib import AsyncExitStack, asynccontextmanager
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, AsyncIterator, Awaitable, Callable, TypeVar

from drivers.accelerometer import tilt
from drivers.errors import DeviceError, DeviceTimeout
from drivers.station_file import StationFile
from procedures.cpc import cpc_sequence
from drivers.turntable import Turntable
from procedures.devices import (
    StationDevices, go_home, make_safe, open_devices, pose_error, pose_tolerance_deg, turntable_limits,
)
from procedures.engine import Engine, Step
from procedures.store import RunState, RunStore

log = logging.getLogger(__name__)
T = TypeVar("T")


class StationBusy(Exception):
    """The station is executing a run; the request needs it free."""


class DeviceUnavailable(Exception):
    """The devices could not be opened or did not answer; the message says which and why."""


def _now_iso() -> str:
    return datetime.now(timezone.utc).isoformat()


class StationWorker:
    def __init__(self, station: StationFile, store: RunStore, runs_root: Path, *,
                 sequence: Callable[[dict], list[Step]] = cpc_sequence,
                 devices: Callable[[StationFile], Any] = open_devices,
                 scheduler_interval_s: float = 0.5, monitor_interval_s: float = 0.5,
                 accelerometer_interval_s: float = 2.0, idle_close_s: float = 30.0,
                 commission_checks: Callable[..., Awaitable[list]] | None = None) -> None:
        """``commission_checks``: what POST .../commission runs (procedures.commissioning.commission by default)."""
        self.station = station
        self.name = station.name
        self.store = store
        self.runs_root = Path(runs_root)
        self._open_devices = devices
        self.scheduler_interval_s, self.monitor_interval_s = scheduler_interval_s, monitor_interval_s
        self.accelerometer_interval_s, self.idle_close_s = accelerometer_interval_s, idle_close_s
        self.engine = Engine(store, sequence, devices=self._run_devices, runs_root=self.runs_root, cleanup=make_safe)
        self.loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._stop: asyncio.Event | None = None
        self._wake: asyncio.Event | None = None
        self._run_task: asyncio.Task | None = None
        self._running_id: str | None = None
        self._resume_id: str | None = None
        self._devices: StationDevices | None = None  # the open session: the run's or the idle one
        self._idle: AsyncExitStack | None = None
        self._idle_lock: asyncio.Lock | None = None
        self._hardware: asyncio.Lock | None = None  # held by a technician's action on the idle devices
        self._demand = 0.0  # monotonic time of the last request that wanted the devices open
        self._open_error: tuple[float, str] | None = None
        self._last_accel = 0.0
        self.interrupted_at_start: list[str] = []
        self._last_frames: dict[str, Any] = {}  # camera id -> the latest frame taken of it, run or preview
        self._jog: Any = None  # the jog's MoveStatus while one moves
        self._jog_stopped = False
        #: per executing run: the operator prompt waiting for an answer and the last progress event
        self.prompts: dict[str, dict] = {}
        self.progress: dict[str, dict] = {}
        #: the station's live figures, replaced (never mutated) by the monitor; read from any thread
        self.snapshot: dict[str, Any] = {"station": self.name, "session": "closed", "time": _now_iso()}
        #: the commissioning check: its report (replaced, never mutated), kept in commission_path
        self.commission_path = self.runs_root.parent / "commissioning" / f"{self.name}.json"
        self.commission_report: dict[str, Any] | None = None
        self._commission_task: asyncio.Task | None = None
        self._commission_stop = threading.Event()  # set when the worker stops: the check ends at the next frame
        self._commission_checks = commission_checks

    # --- life cycle (from the API's thread) ------------------------------------------------

    def start(self) -> None:
        self.commission_report = self._load_commission_report()
        self.interrupted_at_start = self.store.mark_interrupted(station=self.name)
        for run_id in self.interrupted_at_start:
            log.warning("station %s: run %s was interrupted (the service stopped); resume it or abort it",
                        self.name, run_id)
        self._thread = threading.Thread(target=self._thread_main, name=f"station {self.name}", daemon=True)
        self._thread.start()
        if not self._ready.wait(10):
            raise RuntimeError(f"station {self.name}: the worker did not start")

    def stop(self, timeout_s: float = 60.0) -> None:
        """Stop: a run executing now is cancelled (it ends interrupted, after its cleanup)."""
        if self.loop is None or self._thread is None:
            return
        self._commission_stop.set()
        with contextlib.suppress(RuntimeError):
            self.loop.call_soon_threadsafe(self._stop.set)  # type: ignore[union-attr]
        self._thread.join(timeout_s)

    def _thread_main(self) -> None:
        asyncio.run(self._main())

    async def _main(self) -> None:
        self.loop = asyncio.get_running_loop()
        self._stop, self._wake, self._idle_lock = asyncio.Event(), asyncio.Event(), asyncio.Lock()
        self._hardware = asyncio.Lock()
        self._ready.set()
        tasks = [asyncio.create_task(self._scheduler(), name=f"{self.name}: scheduler"),
                 asyncio.create_task(self._monitor(), name=f"{self.name}: monitor"),
                 asyncio.create_task(self._track(), name=f"{self.name}: prompts")]
        try:
            await self._stop.wait()
        finally:
            for t in tasks:
                t.cancel()
            if self._run_task is not None:
                self._run_task.cancel()
                with contextlib.suppress(BaseException):
                    await self._run_task
            await asyncio.gather(*tasks, return_exceptions=True)
            await self._close_idle()

    # --- calling into the worker (from any thread) -----------------------------------------

    def submit(self, coro: Awaitable[T]) -> Future[T]:
        if self.loop is None:
            raise RuntimeError(f"station {self.name}: the worker is not running")
        return asyncio.run_coroutine_threadsafe(coro, self.loop)  # type: ignore[arg-type]

    async def call(self, fn: Callable[[], Awaitable[T]], timeout_s: float) -> T:
        """Await ``fn()`` in the worker's loop from another loop, for at most ``timeout_s``."""
        future = self.submit(fn())
        try:
            return await asyncio.wait_for(asyncio.wrap_future(future), timeout_s)
        except TimeoutError:
            future.cancel()
            raise TimeoutError(f"station {self.name}: no answer from the devices within {timeout_s:g} s") from None

    def wake(self) -> None:
        """Look at the queue now (after a run was created, reordered or resumed)."""
        if self.loop is not None:
            with contextlib.suppress(RuntimeError):
                self.loop.call_soon_threadsafe(self._wake.set)  # type: ignore[union-attr]

    @property
    def running_run(self) -> str | None:
        return self._running_id

    # --- scheduling (worker loop) ----------------------------------------------------------

    async def _scheduler(self) -> None:
        while True:
            if self._run_task is None:
                run_id = self._resume_id
                self._resume_id = None
                if run_id is None:
                    record = await asyncio.to_thread(self.store.next_queued, self.name)
                    run_id = record.id if record is not None else None
                if run_id is not None:
                    self._running_id = run_id
                    self._run_task = asyncio.create_task(self._execute(run_id), name=f"run {run_id}")
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._wake.wait(), self.scheduler_interval_s)  # type: ignore[union-attr]
            self._wake.clear()  # type: ignore[union-attr]

    async def _track(self) -> None:
        """Keep the waiting prompt and the last progress of each run, for the run's detail page."""
        async with self.engine.subscribe(None, maxsize=10_000) as events:
            async for ev in events:
                if ev.type == "operator_prompt":
                    self.prompts[ev.run_id] = {"step": ev.payload.get("step"), "prompt": ev.payload.get("prompt", ""),
                                               "schema": ev.payload.get("schema"), "seq": ev.seq,
                                               "kind": ev.payload.get("kind"), "camera": ev.payload.get("camera")}
                elif ev.type in ("operator_confirmed", "step_finished", "step_failed") or (
                        ev.type == "state" and ev.payload.get("state") != "waiting_for_operator"):
                    self.prompts.pop(ev.run_id, None)
                if ev.type == "progress":
                    self.progress[ev.run_id] = {**ev.payload, "seq": ev.seq}
                elif ev.type == "step_started":
                    self.progress.pop(ev.run_id, None)

    async def _execute(self, run_id: str) -> None:
        try:
            state = await self.engine.run(run_id)
            log.info("station %s: run %s ended %s", self.name, run_id, getattr(state, "value", state))
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # noqa: BLE001 - the scheduler goes on with the next run
            log.exception("station %s: run %s could not be executed", self.name, run_id)
            # a run that could not even start (its folder cannot be made, ...) would be picked again at
            # once, forever, holding up the queue behind it: it ends aborted, with the reason
            with contextlib.suppress(Exception):
                record = await asyncio.to_thread(self.store.get_run, run_id)
                if record.state in (RunState.queued, RunState.interrupted):
                    await asyncio.to_thread(self.store.set_state, run_id, RunState.aborted,
                                            f"could not be started: {type(exc).__name__}: {exc}")
        finally:
            self._run_task = None
            self._running_id = None
            self.prompts.pop(run_id, None)
            self.progress.pop(run_id, None)
            self._wake.set()  # type: ignore[union-attr]

    async def _request_resume(self, run_id: str) -> str:
        """Resume a paused run, or run an interrupted one again; StationBusy if another run executes."""
        record = await asyncio.to_thread(self.store.get_run, run_id)
        if record.station != self.name:
            raise ValueError(f"run {run_id} belongs to station {record.station!r}, not {self.name!r}")
        if run_id in self.engine.active():
            self.engine.resume(run_id)
            return "resumed"
        if record.state is not RunState.interrupted:
            raise ValueError(f"run {run_id} is {record.state.value}: only a paused or interrupted run can be resumed")
        if self._run_task is not None or self._resume_id is not None:
            raise StationBusy(f"station {self.name} is executing run {self._running_id or self._resume_id}; "
                              f"resume run {run_id} when it has ended")
        self._resume_id = run_id
        self._wake.set()  # type: ignore[union-attr]
        return "restarting"

    def resume(self, run_id: str, timeout_s: float = 10.0) -> str:
        return self.submit(self._request_resume(run_id)).result(timeout_s)

    # --- the devices (worker loop) ---------------------------------------------------------

    @asynccontextmanager
    async def _run_devices(self, _config: dict) -> AsyncIterator[StationDevices]:
        """The engine's devices for a run: a technician's action under way (a jog, a preview) ends
        first, then the idle session is closed (one owner of the hardware at a time)."""
        async with self._hardware:  # type: ignore[union-attr]
            await self._close_idle()
        async with self._open_devices(self.station) as devices:
            self._devices = devices
            try:
                yield devices
            finally:
                self._devices = None
                self._last_frames.update(getattr(devices, "last_frames", {}))

    async def _open_idle(self) -> StationDevices:
        async with self._idle_lock:  # type: ignore[union-attr]
            if self._devices is not None:
                return self._devices
            if self._run_task is not None:  # between two runs' sessions: the run's opens next
                raise StationBusy(f"station {self.name} is starting run {self._running_id}")
            if self.commissioning:  # the check opens the devices itself
                raise StationBusy(f"station {self.name} is being commissioned; its devices are free when the "
                                  "check ends")
            if self._open_error and time.monotonic() - self._open_error[0] < 5.0:
                raise DeviceUnavailable(self._open_error[1])
            stack = AsyncExitStack()
            try:
                devices = await stack.enter_async_context(self._open_devices(self.station))
            except Exception as exc:
                await stack.aclose()
                message = f"the station's devices could not be opened: {type(exc).__name__}: {exc}"
                self._open_error = (time.monotonic(), message)
                raise DeviceUnavailable(message) from exc
            self._open_error = None
            self._idle, self._devices = stack, devices
            log.info("station %s: devices opened for the device panel", self.name)
            return devices

    async def _close_idle(self) -> None:
        async with self._idle_lock:  # type: ignore[union-attr]
            stack, self._idle = self._idle, None
            if stack is None:
                return
            self._devices = None
            try:
                await stack.aclose()
                log.info("station %s: idle devices closed", self.name)
            except Exception:  # noqa: BLE001
                log.exception("station %s: closing the idle devices", self.name)

    async def devices(self) -> StationDevices:
        """The open devices (the run's during a run), opening an idle session if needed."""
        self._demand = time.monotonic()
        if self._devices is not None:
            return self._devices
        return await self._open_idle()

    def want_devices(self) -> None:
        """Note that someone is looking (the device panel): the monitor keeps a session open."""
        self._demand = time.monotonic()

    # --- monitoring (worker loop) ----------------------------------------------------------

    async def _monitor(self) -> None:
        while True:
            try:
                await self._monitor_once()
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # noqa: BLE001 - reported in the snapshot, tried again
                self._publish(session="error", error=f"{type(exc).__name__}: {exc}")
            await asyncio.sleep(self.monitor_interval_s)

    async def _monitor_once(self) -> None:
        wanted = time.monotonic() - self._demand < self.idle_close_s
        if self._devices is None and self._idle is None:
            if wanted and self._run_task is None:
                try:
                    await self._open_idle()
                except (DeviceUnavailable, StationBusy) as exc:
                    self._publish(session="error", error=str(exc))
                    return
            else:
                self._publish(session="closed", error=None, turntable=None, accelerometer=None)
                return
        if self._idle is not None and not wanted and not self._hardware.locked():  # type: ignore[union-attr]
            await self._close_idle()
            self._publish(session="closed", error=None, turntable=None, accelerometer=None)
            return
        devices = self._devices
        if devices is None:
            return
        in_run = self._run_task is not None
        update: dict[str, Any] = {"session": "run" if in_run else "idle", "error": None,
                                  "identities": devices.identities}
        try:
            status = await asyncio.wait_for(devices.turntable.read_status(), 5.0)
            laser = await asyncio.wait_for(devices.turntable.laser_on(), 5.0)
            update["turntable"] = {
                "main_deg": status.main_deg, "aux_deg": status.aux_deg, "moving": status.moving,
                "homed": status.homed, "in_position": status.in_position, "fault": status.fault,
                "fault_code": status.fault_code, "fault_text": status.fault_text if status.fault_code else None,
                "estop_latched": status.estop_latched, "laser_on": laser,
                "limits": {"main_deg": list(devices.limits.main_deg), "aux_deg": list(devices.limits.aux_deg)},
            }
        except (DeviceError, TimeoutError) as exc:
            update["turntable"] = None
            update["error"] = f"turntable: {exc}"
            if not in_run and not self._hardware.locked():  # type: ignore[union-attr]
                await self._close_idle()  # a fresh session next time (the run's own is the run's business)
        if (not in_run and devices.accelerometer is not None
                and time.monotonic() - self._last_accel >= self.accelerometer_interval_s):
            self._last_accel = time.monotonic()
            try:
                force = await asyncio.wait_for(devices.measure(), 10.0)
                t = tilt(force)
                update["accelerometer"] = {"ax": force.ax, "ay": force.ay, "az": force.az,
                                           "tilt_x_deg": t.about_x_deg, "tilt_y_deg": t.about_y_deg}
            except (DeviceError, TimeoutError) as exc:
                update["accelerometer"] = None
                update["error"] = f"accelerometer: {exc}"
        self._publish(**update)

    def _publish(self, **changes: Any) -> None:
        self.snapshot = {**self.snapshot, **changes, "run": self._running_id, "time": _now_iso()}

    # --- technician actions (worker loop) --------------------------------------------------

    @asynccontextmanager
    async def _idle_action(self, what: str) -> AsyncIterator[StationDevices]:
        """The idle devices for one technician action, with the hardware held until it ends, so a
        run that is due waits for it (and the monitor does not close the devices under it)."""
        if self.commissioning:
            raise StationBusy(f"station {self.name} is being commissioned: {what} is refused until the check ends")
        async with self._hardware:  # type: ignore[union-attr]
            if self._run_task is not None:
                run_id, state = self._running_id, "starting"
                with contextlib.suppress(Exception):
                    state = (await asyncio.to_thread(self.store.get_run, run_id)).state.value
                raise StationBusy(f"station {self.name} is executing run {run_id} ({state}): {what} is refused "
                                  "during a run, paused or not (the run owns the hardware until it ends); abort it "
                                  "or wait for it to end")
            yield await self.devices()

    async def jog(self, main_deg: float, aux_deg: float, speed_deg_s: float | None) -> dict:
        """Move the table to (main, aux) degrees (the driver checks the limits before sending);
        refused while a run owns the station. Answers when the move ends: ``in_position`` when the
        reading is within procedures.devices.pose_tolerance_deg of the target (also if the controller
        was slow to say so), ``stopped`` when a Stop ended it (the table is free for the next move at
        once)."""
        async with self._idle_action("jog") as devices:
            motion = devices.turntable.move_to(main_deg, aux_deg, speed_deg_s)
            self._jog, self._jog_stopped = motion, False
            stopped = False
            try:
                status = await motion
            except asyncio.CancelledError:
                if not self._jog_stopped:
                    raise
                stopped = True
            except DeviceTimeout:
                status = None  # judged by the reading below
            finally:
                self._jog = None
            status = await devices.turntable.read_status()
        reading = (status.main_deg, status.aux_deg)
        close = pose_error(reading, (main_deg, aux_deg)) <= pose_tolerance_deg(self.station)
        if not stopped and not close:
            raise DeviceTimeout(devices.turntable.name, f"jog to main {main_deg:g}°, aux {aux_deg:g}° ended at main "
                                f"{reading[0]:.4f}°, aux {reading[1]:.4f}° ({status.describe()})")
        return {"main_deg": status.main_deg, "aux_deg": status.aux_deg, "in_position": close and not status.moving,
                "stopped": stopped, "done": True}

    async def home(self) -> dict:
        """Home and end at the home pose (procedures.devices.go_home), from whatever state."""
        async with self._idle_action("homing") as devices:
            status = await go_home(devices)
        return {"main_deg": status.main_deg, "aux_deg": status.aux_deg, "homed": status.homed,
                "in_position": status.in_position, "done": True}

    async def stop_table(self) -> None:
        """Stop the table now, run or no run: through the open turntable if there is one, else over
        a connection of its own (no camera or accelerometer needed, no busy state in the way)."""
        devices = self._devices
        if devices is not None:
            jog = self._jog
            if jog is not None and not jog.done:  # the driver stops the table as it abandons the jog
                self._jog_stopped = True
                jog.cancel()
            await devices.turntable.stop()
            return
        turntable = Turntable.from_url(self.station.turntable.url, turntable_limits(self.station),
                                       profile=self.station.turntable.profile, expected_models=tuple(self.station.turntable.expected_models))
        try:
            await turntable.connect()
            await turntable.stop()
        finally:
            await turntable.close()

    async def reset_fault(self) -> dict:
        """Clear a latched fault or e-stop: with no run, or while the run is paused (the technician
        clears the cause, resets, then resumes); refused while a run may be moving the table."""
        if self._run_task is not None:
            state = (await asyncio.to_thread(self.store.get_run, self._running_id)).state if self._running_id else None
            if state is not RunState.paused or self._devices is None:
                raise StationBusy(f"station {self.name} is executing run {self._running_id}: pause it (or wait for "
                                  "it to pause on the fault) before resetting the fault")
            status = await self._devices.turntable.reset_fault()
        else:
            async with self._idle_action("reset fault") as devices:
                status = await devices.turntable.reset_fault()
        return {"fault_code": status.fault_code, "estop_latched": status.estop_latched}

    async def capture(self, camera_id: str) -> Any:
        """A preview frame (see :meth:`preview`)."""
        return (await self.preview(camera_id))[0]

    async def preview(self, camera_id: str) -> tuple[Any, str]:
        """A preview frame and where it comes from: ``live`` (grabbed now: through the run's devices
        during a run, the driver taking one capture at a time per camera; else through the idle
        session with the hardware held) or ``last`` (the latest frame of the camera, while a run is
        opening or closing its devices, so a preview inside its own run is never refused).
        DeviceUnavailable with the reason when there is neither."""
        if camera_id not in self.station.cameras:
            raise KeyError(camera_id)
        if self._run_task is None:
            try:
                async with self._idle_action("preview") as devices:
                    frame = await devices.capture(camera_id)
                self._last_frames[camera_id] = frame
                return frame, "live"
            except StationBusy:
                pass  # a run has just started: its devices (or its last frame) below
        devices = self._devices
        if devices is not None:
            try:
                frame = await devices.capture(camera_id)
                self._last_frames[camera_id] = frame
                return frame, "live"
            except DeviceError:
                raise
            except Exception as exc:  # the run ended under the preview and closed the camera
                last = devices.last_frames.get(camera_id) or self._last_frames.get(camera_id)
                if last is not None:
                    return last, "last"
                raise DeviceUnavailable(f"camera {camera_id}: the run closed the camera during the preview "
                                        f"({type(exc).__name__}); ask again") from exc
        last = self._last_frames.get(camera_id)
        if last is not None:
            return last, "last"
        raise DeviceUnavailable(f"camera {camera_id}: run {self._running_id} is opening or closing the devices and "
                                "no frame of this camera was taken yet; ask again in a moment")

    # --- commissioning (worker loop) -------------------------------------------------------

    @property
    def commissioning(self) -> bool:
        """A commissioning check owns the devices now."""
        return self._commission_task is not None

    def _load_commission_report(self) -> dict[str, Any] | None:
        """The last report kept; one the service stopped during is ``interrupted``."""
        try:
            report = json.loads(self.commission_path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as exc:
            log.warning("station %s: the commissioning report %s cannot be read: %s", self.name,
                        self.commission_path, exc)
            return None
        if report.get("state") == "running":
            report = {**report, "state": "interrupted", "finished": None,
                      "error": "the service stopped during the check; run it again"}
        return report

    def _keep_commission_report(self, report: dict[str, Any]) -> None:
        self.commission_report = report
        try:
            self.commission_path.parent.mkdir(parents=True, exist_ok=True)
            tmp = self.commission_path.with_suffix(".tmp")
            tmp.write_text(json.dumps(report, indent=1, allow_nan=False), encoding="utf-8")
            tmp.replace(self.commission_path)
        except (OSError, ValueError) as exc:
            log.error("station %s: the commissioning report could not be kept: %s", self.name, exc)

    async def start_commission(self, options: dict[str, Any], requested_by: str,
                               station_path: Path | None = None) -> dict[str, Any]:
        """Start the doctor's checks (procedures.commissioning.commission) on this station: refused
        (StationBusy) while a run executes or another check runs. Returns the report as it starts; it
        grows a check at a time in :attr:`commission_report`. ``options``: frames, move, setup_cameras,
        write_station_file (the station file at ``station_path``)."""
        if self._run_task is not None:
            raise StationBusy(f"station {self.name} is executing run {self._running_id}: commissioning needs the "
                              "devices free; abort the run or wait for it to end")
        if self._commission_task is not None:
            raise StationBusy(f"station {self.name} is being commissioned already (started "
                              f"{(self.commission_report or {}).get('started')}); wait for it to end")
        if options.get("write_station_file") and station_path is None:
            raise ValueError(f"the service does not know station {self.name}'s file (it was not given as a file, "
                             "or is a simulated station started in-process): camera set-up can propose, not write")
        report = {"station": self.name, "state": "running", "requested_by": requested_by, "started": _now_iso(),
                  "finished": None, "options": dict(options), "checks": [], "verdict": None, "summary": {},
                  "camera_setup": None, "error": None}
        self._keep_commission_report(report)
        self._commission_task = asyncio.create_task(self._commission(options, station_path), name=f"{self.name}: commission")
        return report

    async def _commission(self, options: dict[str, Any], station_path: Path | None) -> None:
        from procedures.commissioning import ORDER, check_dict, commission, plain, propose_camera_setup, \
            setup_cameras_in_file, worst

        checks_of = self._commission_checks or commission

        def add(check: Any) -> None:  # called in this loop as each check completes
            report = self.commission_report or {}
            self._keep_commission_report({**report, "checks": [*report.get("checks", []), check_dict(check)]})

        outcome: dict[str, Any] = {}
        try:
            async with self._hardware:  # type: ignore[union-attr] - a jog or a preview under way ends first
                await self._close_idle()  # the check opens every device itself: one owner at a time
                checks = await checks_of(self.station, frames=int(options.get("frames", 10)),
                                         move=bool(options.get("move", True)), progress=add,
                                         stop=self._commission_stop)
                if self._commission_stop.is_set():
                    raise asyncio.CancelledError
                outcome = {"verdict": worst(checks), "summary": {k: sum(c.status == k for c in checks) for k in ORDER}}
                if options.get("setup_cameras"):
                    if options.get("write_station_file"):
                        found = await asyncio.to_thread(setup_cameras_in_file, station_path)
                    else:
                        found = await asyncio.to_thread(propose_camera_setup, self.station)
                    written = bool(options.get("write_station_file") and found["proposals"])
                    if written:  # used from now on, as the file now says
                        cameras = {cid: self.station.cameras[cid].model_copy(update={
                            "exposure_us": found["station"].cameras[cid].exposure_us,
                            "gain_db": found["station"].cameras[cid].gain_db}) for cid in found["proposals"]}
                        self.station = self.station.model_copy(update={"cameras": {**self.station.cameras, **cameras}})
                    outcome["camera_setup"] = {"proposals": plain(found["proposals"]), "lines": found["lines"],
                                               "written": written}
            outcome["state"] = "done"
        except asyncio.CancelledError:
            outcome = {"state": "interrupted", "error": "the service stopped during the check"}
            raise
        except Exception as exc:  # noqa: BLE001 - said in the report, never raised into the loop
            log.exception("station %s: commissioning failed", self.name)
            outcome = {"state": "failed", "error": f"{type(exc).__name__}: {exc}"}
        finally:
            self._keep_commission_report({**(self.commission_report or {}), **outcome, "finished": _now_iso()})
            self._commission_task = None
            self._wake.set()  # type: ignore[union-attr]
