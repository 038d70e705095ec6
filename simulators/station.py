"""One process that stands in for the whole station, over the devices' own wire protocols.

- the turntable: a Modbus server on TCP 127.0.0.1 (and, when asked, RTU on a pseudo-terminal),
  per HARDWARE.md's register map or any turntable profile (simulators/turntable_server.py around
  turntable_model.py);
- the accelerometer: its ASCII protocol on a pseudo-terminal (simulators/accelerometer_sim.py),
  reading where the simulated technician put it;
- the cameras: rendered from the lab's truth at the turntable's true angles, served with the
  simulator-only controls over local HTTP (simulators/control_api.py).
All state that a technician can change lives in :class:`simulators.lab.Lab`.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
import uvicorn

from drivers.station_file import (
    AccelerometerConfig, BoardPlacement, CameraConfig, StationFile, TurntableConfig,
)
from drivers.turntable_profile import DEFAULT_PROFILE, load_profile
from simulators.accelerometer_sim import SimulatedAccelerometer
from simulators.control_api import create_app
from simulators.lab import Lab
from simulators.render import Renderer
from simulators.scene import Scenario
from simulators.turntable_model import TurntableModel
from simulators.turntable_server import TurntableServer
from solver.dataset import Intrinsics, encode_png
from solver.frames import matrix_to_euler213, pose_to_rvec_tvec

log = logging.getLogger(__name__)

NOMINAL_EXPOSURE_US = 10_000.0
"""The exposure at which the renderer's settings give their nominal grey levels."""


@dataclass(frozen=True)
class Shot:
    png: bytes
    counter: int
    timestamp_s: float
    exposure_us: float


class SimulatedStation:
    """The simulated station; use as ``async with SimulatedStation(scenario) as station: ...``."""

    def __init__(self, scenario: Scenario, seed: int = 1, *, host: str = "127.0.0.1", modbus_port: int = 0,
                 control_port: int = 0, rtu: bool = False, turntable_profile: str = DEFAULT_PROFILE,
                 accelerometer_dialect: str = "mfns") -> None:
        if host != "127.0.0.1":
            raise ValueError("the simulated station serves on 127.0.0.1 only")
        self.scenario, self.host = scenario, host
        self.lab = Lab(scenario)
        self.renderer = Renderer(scenario)
        self._rng = np.random.default_rng(seed)
        self._rng_lock = threading.Lock()
        lit = scenario.beacons and scenario.navigation.beacons_lit
        self._true_beacons_n = scenario.true_beacons_w(seed) if lit else None
        tt = scenario.turntable
        self.turntable_profile = turntable_profile
        own = load_profile(turntable_profile).limits
        # the controller's limits: the scenario's within the profile's
        self.main_limits_deg = (max(tt.main_limits_deg[0], own.main_deg[0]), min(tt.main_limits_deg[1], own.main_deg[1]))
        self.aux_limits_deg = (max(tt.aux_limits_deg[0], own.aux_deg[0]), min(tt.aux_limits_deg[1], own.aux_deg[1]))
        self.max_speed_deg_s = min(tt.max_speed_deg_s, own.max_speed_deg_s)
        self.turntable = TurntableModel(
            main_limits_deg=self.main_limits_deg, aux_limits_deg=self.aux_limits_deg,
            max_speed_deg_s=self.max_speed_deg_s,
            accel_deg_s2=tt.accel_deg_s2, settle_s=tt.settle_s, reading_sigma_arcsec=tt.accuracy_arcsec, seed=seed)
        self.turntable_server = TurntableServer(self.turntable, profile=turntable_profile, host=host,
                                                tcp_port=modbus_port, rtu=rtu)
        self.accelerometer = SimulatedAccelerometer(seed=seed, dialect=accelerometer_dialect)
        self.accelerometer.set_gravity_source(lambda: self.lab.specific_force(*self.true_angles()))
        self._control_port = control_port
        self._http: uvicorn.Server | None = None
        self._http_task: asyncio.Task | None = None
        self._counters = {c: 0 for c in scenario.camera_ids}
        self.capture_truth: dict[str, dict[int, dict]] = {c: {} for c in scenario.camera_ids}
        """Per camera and frame counter: the true turntable angles and the camera's true pose (simulator-only)."""
        self._camera_faults: dict[str, deque[str]] = {c: deque() for c in scenario.camera_ids}
        self._camera_light: dict[str, float] = {c: 1.0 for c in scenario.camera_ids}
        """Per camera, a factor on the light it gets (an injected fault: a lamp on the board, a sunlit window)."""
        self.camera_nodes: dict[str, dict[str, float]] = {c: self.default_camera_nodes(c) for c in scenario.camera_ids}
        """Per camera, its GigE Vision stream channel's node map (GevSCPSPacketSize, GevSCPD, ...): what it
        reports, writable through the control API (as a vendor's tool would); the rendering ignores it."""
        self._t0 = time.monotonic()

    # --- lifecycle ---------------------------------------------------------------------------
    async def __aenter__(self) -> "SimulatedStation":
        await self.turntable_server.__aenter__()
        self.accelerometer.__enter__()
        config = uvicorn.Config(create_app(self), host=self.host, port=self._control_port, log_level="warning",
                                lifespan="off", access_log=False)
        self._http = uvicorn.Server(config)
        self._http_task = asyncio.create_task(self._http.serve())
        for _ in range(500):
            if self._http.started:
                break
            if self._http_task.done():
                self._http_task.result()
            await asyncio.sleep(0.01)
        else:
            raise RuntimeError("the control API did not start within 5 s")
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self._http is not None:
            self._http.should_exit = True
            if self._http_task is not None:
                await asyncio.wait_for(self._http_task, 10)
        self.accelerometer.__exit__(None, None, None)
        await self.turntable_server.__aexit__(None, None, None)

    # --- addresses ---------------------------------------------------------------------------
    @property
    def control_url(self) -> str:
        assert self._http is not None and self._http.servers, "station not started"
        port = self._http.servers[0].sockets[0].getsockname()[1]
        return f"http://{self.host}:{port}"

    @property
    def modbus_tcp_url(self) -> str:
        return f"modbus-tcp://{self.host}:{self.turntable_server.tcp_port}?unit=1"

    @property
    def modbus_rtu_url(self) -> str | None:
        path = self.turntable_server.rtu_device
        return None if path is None else f"modbus-rtu://{path}?baud=115200&unit=1"

    def camera_serial(self, camera_id: str) -> str:
        return f"SIM-{self.scenario.name.upper()}-{camera_id.upper()}"

    # --- the truth the devices read ----------------------------------------------------------
    def true_angles(self) -> tuple[float, float]:
        main, aux = self.turntable.true_angles()
        return float(main), float(aux)

    def laser_on(self) -> bool:
        return bool(self.turntable.laser_on)

    def beacons_in_board_frame(self) -> np.ndarray | None:
        """The LED beacons where they truly are (listed positions plus the survey error of this
        station's seed), in the board frame w the renderer draws in: they are fixed in the lab, in
        the turntable-centred beacon frame n (origin O_b at the zero pose), so P_w = r_wt^w +
        C_t^w (P_n + (0, 0, h)) with the board where the technician has put it now."""
        if self._true_beacons_n is None:
            return None
        C_t_w, r_wt_w = self.lab.board_placement()
        h = self.scenario.turntable.mount_height_mm
        return r_wt_w + (self._true_beacons_n + np.array([0.0, 0.0, h])) @ C_t_w.T

    def capture(self, camera_id: str, exposure_us: float | None, gain_db: float | None) -> Shot:
        """Render camera ``camera_id``'s view now: the board it sees, at the table's true angles, with
        the laser's spot when the laser is on. Its timestamp is the exposure's start, as a GigE camera's
        is, not the end of the rendering (which takes longer for a scene not yet cached)."""
        exposed_at = time.monotonic() - self._t0
        main, aux = self.true_angles()
        C_k_w, r_wk_w = self.lab.camera_pose(camera_id, main, aux)
        spot = (self.lab.laser_spot_w(main, aux)
                if self.laser_on() and camera_id not in self.lab.held and self.lab.board_mounted else None)
        exposure = exposure_us or NOMINAL_EXPOSURE_US
        gain = 10.0 ** ((gain_db or 0.0) / 20.0) * self._camera_light[camera_id]
        with self._rng_lock:
            rng = np.random.default_rng(self._rng.integers(2**63))
            self._counters[camera_id] += 1
            counter = self._counters[camera_id]
        image = self.renderer.render(camera_id, C_k_w, r_wk_w, rng, exposure=exposure / NOMINAL_EXPOSURE_US * gain,
                                     laser_spot_w=spot,
                                     beacons_w=None if camera_id in self.lab.held else self.beacons_in_board_frame(),
                                     board=self.lab.board_mounted or camera_id in self.lab.held)
        rvec, tvec = pose_to_rvec_tvec(C_k_w, r_wk_w)
        held = camera_id in self.lab.held
        self.capture_truth[camera_id][counter] = {
            "turntable_deg": None if held else {"main": main, "aux": aux},
            "rvec": rvec.tolist(), "tvec_mm": tvec.tolist(), "held_board": held}
        return Shot(encode_png(image), counter, exposed_at, exposure)

    def truth_result(self) -> dict:
        """The scenario's truth as a result document, with the board where the technician has put it now."""
        C_t_w, r_wt_w = self.lab.board_placement()
        truth = self.scenario.model_copy(update={"turntable": self.scenario.turntable.model_copy(update={
            "euler_213_deg": tuple(matrix_to_euler213(C_t_w).tolist()), "r_wt_w_mm": tuple(r_wt_w.tolist())})})
        return truth.truth_result().model_dump(mode="json", exclude_none=True)

    def camera_temperature(self, camera_id: str) -> float:
        return 35.0 + 0.5 * self.scenario.camera_ids.index(camera_id)

    CAMERA_NODE_NAMES = ("GevSCPSPacketSize", "GevSCPD", "GevTimestampTickFrequency", "AcquisitionFrameRate",
                         "PayloadSize")

    def default_camera_nodes(self, camera_id: str) -> dict[str, float]:
        """A camera as unboxed: standard 1500-byte packets, no inter-packet delay, a 1 GHz timestamp, 10 frames/s."""
        cam = self.scenario.camera(camera_id)
        depth = 1 if self.scenario.render.bit_depth == 8 else 2
        return {"GevSCPSPacketSize": 1500, "GevSCPD": 0, "GevTimestampTickFrequency": 1_000_000_000,
                "AcquisitionFrameRate": 10.0, "PayloadSize": cam.width * cam.height * depth}

    def camera_fault(self, camera_id: str) -> str | None:
        queue = self._camera_faults[camera_id]
        return queue.popleft() if queue else None

    TURNTABLE_FAULTS = ("modbus_drop", "modbus_exception", "modbus_silent", "estop", "following_error", "drive_fault",
                        "encoder_stuck")
    WRONG_MODEL_ID = 0x0BAD

    async def inject_fault(self, fault: str, *, camera: str | None = None, count: int = 1, code: int | None = None,
                           when: str = "now") -> None:
        """Inject a fault (simulator-only): Modbus, turntable, serial line or camera.

        ``modbus_drop`` closes every Modbus connection now and, with ``count`` > 1, drops the next
        ``count - 1`` requests unanswered too (each closing its connection), so a client's retries fail
        as well. ``modbus_ok`` clears every Modbus fault (exception replies, silence, pending drops,
        armed injections) and a wrong model id. ``turntable_model_id`` makes the controller answer
        model ``code`` (default 0x0BAD); ``encoder_stuck`` freezes the encoder readings while the axes
        still move; ``camera_saturate`` puts ``count`` x 8 times the light on a camera's view (a lamp on the
        board), ``camera_ok`` takes it off. ``when="mid_move"`` (turntable faults only) arms the fault
        for halfway through the next move the controller accepts.
        """
        server, acc = self.turntable_server, self.accelerometer

        def drop() -> None:
            server.drop_connections()
            if count > 1:
                server.drop_connections(during_next_request=True, count=count - 1)

        actions = {
            "modbus_drop": drop,
            "modbus_exception": lambda: server.set_exception_reply(code or 4),
            "modbus_silent": lambda: server.set_silent(True),
            "modbus_ok": lambda: (server.clear_faults(), setattr(server, "model_id_override", None),
                                  self.turntable.freeze_encoder(False)),
            "turntable_model_id": lambda: setattr(server, "model_id_override", code or self.WRONG_MODEL_ID),
            "encoder_stuck": lambda: self.turntable.freeze_encoder(),
            "camera_saturate": lambda: self._camera_light.__setitem__(camera, 8.0 * count),
            "camera_ok": lambda: (self._camera_light.__setitem__(camera, 1.0), self._camera_faults[camera].clear(),
                                  self.camera_nodes.__setitem__(camera, self.default_camera_nodes(camera))),
            "estop": lambda: server.latch_estop(),
            "following_error": lambda: server.inject_following_error(),
            "drive_fault": lambda: server.inject_drive_fault(),
            "serial_garble": lambda: acc.garble_next(count),
            "serial_silence": lambda: acc.silence_next(count),
            "serial_error": lambda: acc.error_next(count, "simulated fault"),
            "serial_ok": lambda: acc.clear_faults(),
            "camera_drop": lambda: self._camera_faults[camera].extend(["drop"] * count),
            "camera_stall": lambda: self._camera_faults[camera].extend(["stall"] * count),
        }
        if when not in ("now", "mid_move"):
            raise ValueError(f"when must be 'now' or 'mid_move', not {when!r}")
        if when == "mid_move":
            if fault not in self.TURNTABLE_FAULTS:
                raise ValueError(f"{fault} cannot be armed mid-move; only {', '.join(self.TURNTABLE_FAULTS)}")
            server.at_mid_move(actions[fault])
            log.info("armed %s for the next move", fault)
            return
        result = actions[fault]()
        if asyncio.iscoroutine(result):
            await result
        log.info("injected %s", fault)

    # --- the station file that points the drivers here ------------------------------------------
    def station_file(self) -> StationFile:
        """A station file for this station: device URLs, limits, and the nominal (design) geometry:
        intrinsics and installation rounded as a designer would state them, never the truth."""
        sc, tt = self.scenario, self.scenario.turntable
        cameras = {}
        for c in sc.cameras:
            f = round(c.fx, -1)
            cameras[c.id] = CameraConfig(
                url=f"sim://{self.control_url.removeprefix('http://')}/{c.id}", serial=self.camera_serial(c.id),
                width=c.width, height=c.height, exposure_us=NOMINAL_EXPOSURE_US,
                nominal_intrinsics=Intrinsics(fx=f, fy=f, cx=c.width / 2 - 0.5, cy=c.height / 2 - 0.5),
                nominal_euler_213_deg=tuple(float(90.0 * round(a / 90.0)) for a in c.euler_213_deg),
                nominal_position_mm=tuple(float(round(v)) for v in c.r_bk_b_mm))
        port = self.control_url.rsplit(":", 1)[1]
        return StationFile(
            name=f"sim-{sc.name}-{port}",  # unique per running simulator: runs of two never mix in a store
            simulator=self.control_url,
            turntable=TurntableConfig(
                url=self.modbus_tcp_url, profile=self.turntable_profile, kinematics=tt.kinematics,
                mount_height_mm=tt.mount_height_mm, accuracy_arcsec=tt.accuracy_arcsec,
                main_limits_deg=self.main_limits_deg, aux_limits_deg=self.aux_limits_deg,
                max_speed_deg_s=self.max_speed_deg_s, accel_deg_s2=tt.accel_deg_s2, settle_s=tt.settle_s,
                expected_models=[self.turntable_server.model_id]),
            accelerometer=AccelerometerConfig(url=self.accelerometer.url, dialect=self.accelerometer.dialect.name),
            cameras=cameras,
            board=sc.board.spec,
            board_placement=BoardPlacement(r_wt_w_mm=tuple(float(round(v, -1)) for v in tt.r_wt_w_mm)),
        )


class StationThread:
    """A :class:`SimulatedStation` on its own event loop in a background thread, for synchronous callers
    (tests, a notebook): ``with StationThread(scenario) as station: ...``."""

    def __init__(self, scenario: Scenario, seed: int = 1, **options: object) -> None:
        self._args = (scenario, seed, options)
        self._ready = threading.Event()
        self._stop: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._error: BaseException | None = None
        self.station: SimulatedStation | None = None
        self._thread = threading.Thread(target=self._run, name="simulated-station", daemon=True)

    def _run(self) -> None:
        scenario, seed, options = self._args

        async def main() -> None:
            self._loop = asyncio.get_running_loop()
            self._stop = asyncio.Event()
            async with SimulatedStation(scenario, seed, **options) as station:  # type: ignore[arg-type]
                self.station = station
                self._ready.set()
                await self._stop.wait()

        try:
            asyncio.run(main())
        except BaseException as exc:  # noqa: BLE001 - handed to the caller
            self._error = exc
        finally:
            self._ready.set()

    def __enter__(self) -> SimulatedStation:
        self._thread.start()
        if not self._ready.wait(30) or self.station is None:
            raise RuntimeError(f"the simulated station did not start: {self._error!r}")
        return self.station

    def __exit__(self, *exc: object) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(30)
        if self._thread.is_alive():
            raise RuntimeError("the simulated station did not stop within 30 s")
