"""Driver of the two-axis turntable controller (HARDWARE.md): one async class over Modbus TCP or RTU.

    limits = TurntableLimits(main_deg=(-180, 180), aux_deg=(-90, 90), max_speed_deg_s=20,
                             accel_deg_s2=10, settle_s=0.3)
    async with Turntable.from_url("modbus-rtu:///dev/ttyUSB0?baud=115200&unit=1", limits) as table:
        await table.home()
        final = await table.move_to(30.0, -10.0)       # a MoveStatus: awaitable, with progress

Angles in degrees (``main`` about Z_t, ``aux`` about X_t, CONVENTIONS.md), speeds in degree/s, times
in seconds. Every position this driver returns was read from the controller's input registers in
the same call; nothing is cached or guessed.

Robustness: each request has its own timeout. A dropped link or a missing reply closes the
transport, reconnects with exponential backoff and retries, within ``retries`` and
``retry_budget_s``; then DeviceTimeout (the controller stayed silent) or ConnectionLost (the link
could not be made). pymodbus's own retries are off. A Modbus exception reply is not retried: it
becomes LimitError (ILLEGAL DATA VALUE to a target or a move) or ModbusExceptionReply (a
DeviceFault carrying the exception code).
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import AsyncIterator, Awaitable, Callable, Coroutine, Iterable
from dataclasses import dataclass
from typing import Any

from pymodbus.client import AsyncModbusSerialClient, AsyncModbusTcpClient
from pymodbus.exceptions import ConnectionException, ModbusException, ModbusIOException

from drivers.errors import (
    ConnectionLost,
    DeviceError,
    DeviceFault,
    DeviceTimeout,
    IdentityError,
    LimitError,
    ProtocolError,
)
from drivers.turntable_profile import TurntableProfile, load_profile, read_plan, write_plan
from drivers.turntable_protocol import (
    DEFAULT_BAUD,
    DEFAULT_UNIT,
    FaultCode,
    InputImage,
    StatusBit,
    fault_text,
    firmware_text,
    model_name,
)
from drivers.urls import parse_device_url

logger = logging.getLogger(__name__)

ILLEGAL_DATA_VALUE = 3
MODBUS_EXCEPTION_NAMES = {
    1: "ILLEGAL FUNCTION", 2: "ILLEGAL DATA ADDRESS", 3: "ILLEGAL DATA VALUE", 4: "SERVER DEVICE FAILURE",
    5: "ACKNOWLEDGE", 6: "SERVER DEVICE BUSY", 8: "MEMORY PARITY ERROR", 10: "GATEWAY PATH UNAVAILABLE",
    11: "GATEWAY TARGET DEVICE FAILED TO RESPOND",
}


class ModbusExceptionReply(DeviceFault):
    """The controller answered with a Modbus exception; ``code`` is the exception code (not a fault code)."""


class _Dropped(Exception):
    """The link dropped while a request waited for its reply."""


class _Garbled(Exception):
    """An answer of the wrong kind or size (e.g. a late reply on a serial line): retried, then ProtocolError."""


# --- configuration and results -----------------------------------------------------------------

@dataclass(frozen=True)
class TurntableLimits:
    """The station's limits for the table (from the station file); checked before anything is sent."""

    main_deg: tuple[float, float]
    aux_deg: tuple[float, float]
    max_speed_deg_s: float
    accel_deg_s2: float
    settle_s: float

    def __post_init__(self) -> None:
        for name, (lo, hi) in (("main_deg", self.main_deg), ("aux_deg", self.aux_deg)):
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"{name} must be (low, high) with low < high, got {(lo, hi)!r}")
        for name in ("max_speed_deg_s", "accel_deg_s2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive, got {value!r}")
        if not (math.isfinite(self.settle_s) and self.settle_s >= 0):
            raise ValueError(f"settle_s must be >= 0, got {self.settle_s!r}")

    def check(self, device: str, main: float, aux: float, speed_deg_s: float) -> None:
        """LimitError naming the axis, the value and the limit."""
        for axis, value, (lo, hi) in (("main", main, self.main_deg), ("aux", aux, self.aux_deg)):
            if not (math.isfinite(value) and lo <= value <= hi):
                raise LimitError(device, f"{axis} target {value:g} deg is outside the limit [{lo:g}, {hi:g}] deg")
        if not (math.isfinite(speed_deg_s) and 0 < speed_deg_s <= self.max_speed_deg_s):
            raise LimitError(device, f"speed {speed_deg_s:g} deg/s is outside the limit "
                                     f"(0, {self.max_speed_deg_s:g}] deg/s")


def profile_time(distance_deg: float, speed_deg_s: float, accel_deg_s2: float) -> float:
    """Duration (s) of a trapezoidal (or triangular) move over ``distance_deg`` from rest to rest."""
    d = abs(distance_deg)
    if d >= speed_deg_s * speed_deg_s / accel_deg_s2:
        return d / speed_deg_s + speed_deg_s / accel_deg_s2
    return 2.0 * math.sqrt(d / accel_deg_s2)


@dataclass(frozen=True)
class TurntableIdentity:
    model_id: int
    firmware: int
    profile: str = "mfns"
    firmware_format: str = "major_minor_bytes"

    @property
    def model_name(self) -> str:
        return model_name(self.model_id)

    @property
    def firmware_version(self) -> str:
        if self.firmware_format == "major_minor_hundreds":
            return f"{self.firmware // 100}.{self.firmware % 100}"
        return firmware_text(self.firmware)


@dataclass(frozen=True)
class TurntableStatus:
    """One read of positions, status and fault code: the project's flags (StatusBit) and fault codes
    (FaultCode) whatever the controller's profile; ``raw_fault_code`` is the controller's own number."""

    main_deg: float
    aux_deg: float
    bits: StatusBit
    fault_code: int
    raw_fault_code: int | None = None

    @classmethod
    def from_image(cls, image: InputImage) -> TurntableStatus:
        return cls(image.position_main_deg, image.position_aux_deg, image.status, image.fault_code)

    homed = property(lambda self: StatusBit.HOMED in self.bits)
    main_moving = property(lambda self: StatusBit.MAIN_MOVING in self.bits)
    aux_moving = property(lambda self: StatusBit.AUX_MOVING in self.bits)
    in_position = property(lambda self: StatusBit.IN_POSITION in self.bits)
    fault = property(lambda self: StatusBit.FAULT in self.bits)
    main_at_limit = property(lambda self: StatusBit.MAIN_AT_LIMIT in self.bits)
    aux_at_limit = property(lambda self: StatusBit.AUX_AT_LIMIT in self.bits)
    estop_latched = property(lambda self: StatusBit.ESTOP_LATCHED in self.bits)

    @property
    def moving(self) -> bool:
        return self.main_moving or self.aux_moving

    @property
    def fault_text(self) -> str:
        return fault_text(self.fault_code)

    @property
    def position(self) -> tuple[float, float]:
        return self.main_deg, self.aux_deg

    def describe(self) -> str:
        flags = [f.name.lower() for f in StatusBit if f in self.bits] or ["idle"]
        return f"main {self.main_deg:.4f} aux {self.aux_deg:.4f} deg, {'|'.join(flags)}" + (
            f", fault {self.fault_code} ({self.fault_text})" if self.fault_code else "")


@dataclass(frozen=True)
class MoveUpdate:
    """A progress report of a motion: what was read, where it goes, how long it has taken."""

    status: TurntableStatus
    target: tuple[float, float]
    elapsed_s: float

    @property
    def position(self) -> tuple[float, float]:
        return self.status.position


class MoveStatus:
    """A motion in progress (ophyd-async WatchableAsyncStatus, kept simple).

    ``await status`` returns the final TurntableStatus or raises (DeviceFault, DeviceTimeout, ...).
    ``last_status`` / ``last_position`` are the last reads; ``add_callback(fn)`` calls ``fn(update)``
    on every poll; ``async for update in status.watch()`` iterates the updates until the end.
    ``timeout_s`` is the computed timeout once the controller accepted the move.
    """

    def __init__(self, target: tuple[float, float]) -> None:
        self.target = target
        self.timeout_s: float | None = None
        self.last_status: TurntableStatus | None = None
        self._callbacks: list[Callable[[MoveUpdate], None]] = []
        self._queues: list[asyncio.Queue[MoveUpdate | None]] = []
        self._task: asyncio.Task[TurntableStatus] | None = None

    def _start(self, coro: Coroutine[Any, Any, TurntableStatus]) -> None:
        self._task = asyncio.get_running_loop().create_task(coro)
        self._task.add_done_callback(self._finished)

    def _finished(self, _task: asyncio.Task) -> None:
        for q in self._queues:
            q.put_nowait(None)

    def _publish(self, update: MoveUpdate) -> None:
        self.last_status = update.status
        for q in self._queues:
            q.put_nowait(update)
        for fn in list(self._callbacks):
            try:
                fn(update)
            except Exception:  # a progress callback must not break the motion
                logger.exception("turntable progress callback %r failed", fn)

    @property
    def last_position(self) -> tuple[float, float] | None:
        return None if self.last_status is None else self.last_status.position

    def add_callback(self, fn: Callable[[MoveUpdate], None]) -> None:
        self._callbacks.append(fn)

    async def watch(self) -> AsyncIterator[MoveUpdate]:
        queue: asyncio.Queue[MoveUpdate | None] = asyncio.Queue()
        if self.done:
            return
        self._queues.append(queue)
        try:
            while (update := await queue.get()) is not None:
                yield update
        finally:
            self._queues.remove(queue)

    @property
    def done(self) -> bool:
        return self._task is not None and self._task.done()

    def cancel(self) -> None:
        """Abandon the motion: the driver stops the table (command 3) before the status ends."""
        if self._task is not None:
            self._task.cancel()

    def __await__(self):
        assert self._task is not None
        return self._task.__await__()


# --- transports --------------------------------------------------------------------------------

@dataclass(frozen=True)
class ModbusTcpLink:
    host: str
    port: int

    def make_client(self, timeout_s: float, on_connect: Callable[[bool], None] | None = None) -> AsyncModbusTcpClient:
        return AsyncModbusTcpClient(self.host, port=self.port, timeout=timeout_s, retries=0, reconnect_delay=0,
                                    trace_connect=on_connect)

    def __str__(self) -> str:
        return f"modbus-tcp://{self.host}:{self.port}"


@dataclass(frozen=True)
class ModbusRtuLink:
    device: str
    baudrate: int = DEFAULT_BAUD
    parity: str = "N"
    stopbits: int = 1
    bytesize: int = 8

    def make_client(self, timeout_s: float,
                    on_connect: Callable[[bool], None] | None = None) -> AsyncModbusSerialClient:
        return AsyncModbusSerialClient(self.device, baudrate=self.baudrate, parity=self.parity, stopbits=self.stopbits,
                                       bytesize=self.bytesize, timeout=timeout_s, retries=0, reconnect_delay=0,
                                       trace_connect=on_connect)

    def __str__(self) -> str:
        return f"modbus-rtu://{self.device}?baud={self.baudrate}"


ModbusLink = ModbusTcpLink | ModbusRtuLink
_URL_PARAMS = {"modbus-tcp": {"unit"}, "modbus-rtu": {"unit", "baud", "parity", "stopbits", "bytesize"}}


def link_from_url(url: str) -> tuple[ModbusLink, int]:
    """The transport and unit id a station-file URL names (ValueError says what is wrong)."""
    dev = parse_device_url(url)
    if dev.scheme not in _URL_PARAMS:
        raise ValueError(f"{url!r}: a turntable is reached by modbus-tcp:// or modbus-rtu://, not {dev.scheme}://")
    unknown = set(dev.query) - _URL_PARAMS[dev.scheme]
    if unknown:
        raise ValueError(f"{url!r}: unknown parameter(s) {', '.join(sorted(unknown))}; "
                         f"known: {', '.join(sorted(_URL_PARAMS[dev.scheme]))}")
    unit = dev.int_param("unit", DEFAULT_UNIT)
    if not 0 <= unit <= 247:
        raise ValueError(f"{url!r}: unit={unit} is not a Modbus unit id (0..247)")
    if dev.scheme == "modbus-tcp":
        return ModbusTcpLink(dev.host, int(dev.port)), unit  # type: ignore[arg-type]
    parity = dev.query.get("parity", "N").upper()[:1]
    if parity not in ("N", "E", "O"):
        raise ValueError(f"{url!r}: parity must be N, E or O")
    return ModbusRtuLink(dev.path, baudrate=dev.int_param("baud", DEFAULT_BAUD), parity=parity,
                         stopbits=dev.int_param("stopbits", 1), bytesize=dev.int_param("bytesize", 8)), unit


# --- the driver --------------------------------------------------------------------------------

class Turntable:
    """The two-axis turntable controller. Construct with ``from_url``; ``await connect()`` first."""

    def __init__(self, link: ModbusLink, limits: TurntableLimits, *, unit: int = DEFAULT_UNIT,
                 profile: TurntableProfile | str | None = None,
                 expected_models: Iterable[int] | None = None,
                 min_firmware: int | tuple[int, int] | None = None,
                 request_timeout_s: float = 0.5, connect_timeout_s: float = 2.0,
                 retries: int = 3, retry_budget_s: float = 5.0, backoff_s: float = 0.05, backoff_max_s: float = 1.0,
                 poll_interval_s: float = 0.02, timeout_factor: float = 1.5, timeout_margin_s: float = 2.0,
                 position_tolerance_deg: float = 0.05, name: str = "turntable") -> None:
        self.link, self.limits, self.unit, self.name = link, limits, unit, name
        self.profile = load_profile(profile)
        self.expected_models = tuple(self.profile.identity.model_ids if expected_models is None else expected_models)
        self.position_tolerance_deg = position_tolerance_deg
        if isinstance(min_firmware, tuple):
            min_firmware = self.profile.firmware_number(*min_firmware)
        self.min_firmware = min_firmware
        self.request_timeout_s, self.connect_timeout_s = request_timeout_s, connect_timeout_s
        self.retries, self.retry_budget_s = retries, retry_budget_s
        self.backoff_s, self.backoff_max_s = backoff_s, backoff_max_s
        self.poll_interval_s = poll_interval_s
        self.timeout_factor, self.timeout_margin_s = timeout_factor, timeout_margin_s
        self.identity: TurntableIdentity | None = None
        self._client: AsyncModbusTcpClient | AsyncModbusSerialClient | None = None
        self._open = False
        self._lock = asyncio.Lock()
        self._motions: set[asyncio.Task] = set()
        self._in_flight: asyncio.Task | None = None  # the request on the wire, failed at once if the link drops

    @classmethod
    def from_url(cls, url: str, limits: TurntableLimits, *, profile: TurntableProfile | str | None = None,
                 expected_models: Iterable[int] | None = None,
                 min_firmware: int | tuple[int, int] | None = None, **options: Any) -> Turntable:
        """``modbus-tcp://HOST:PORT?unit=1`` or ``modbus-rtu:///dev/ttyUSB0?baud=115200&unit=1`` (8N1 unless
        ``parity``/``stopbits``/``bytesize`` say otherwise). ``profile``: a TurntableProfile, a shipped
        profile's name or a path (default ``mfns``); ``expected_models`` defaults to the profile's model ids.
        ``options`` are the constructor's."""
        link, unit = link_from_url(url)
        return cls(link, limits, unit=unit, profile=profile, expected_models=expected_models,
                   min_firmware=min_firmware, **options)

    def __repr__(self) -> str:
        return f"Turntable({self.link}, unit={self.unit}, profile={self.profile.name})"

    async def __aenter__(self) -> Turntable:
        await self.connect()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # --- connection -------------------------------------------------------------------------

    async def connect(self) -> TurntableIdentity:
        """Open the transport and check the model id (and firmware): IdentityError if not expected."""
        self._open = True
        try:
            values = await self._read_fields("read identity", ("model_id", "firmware"))
            model_id, firmware = int(values["model_id"]), int(values["firmware"])
            identity = TurntableIdentity(model_id, firmware, self.profile.name, self.profile.identity.firmware_format)
            if model_id not in self.expected_models:
                expected = ", ".join(f"0x{m:04X}" for m in self.expected_models)
                raise IdentityError(self.name, f"{self.link} answers model 0x{model_id:04X} ({model_name(model_id)}), "
                                               f"expected one of {expected} (profile {self.profile.name})",
                                    code=model_id)
            if self.min_firmware is not None and firmware < self.min_firmware:
                minimum = TurntableIdentity(0, self.min_firmware, firmware_format=identity.firmware_format)
                raise IdentityError(self.name, f"firmware {identity.firmware_version} is older than the required "
                                               f"{minimum.firmware_version}", code=firmware)
        except BaseException:
            await self.close()
            raise
        self.identity = identity
        logger.info("%s: %s, firmware %s, on %s unit %d", self.name, self.identity.model_name,
                    self.identity.firmware_version, self.link, self.unit)
        return self.identity

    async def close(self) -> None:
        """Abandon running motions (each stops the table on its way out), then close the transport."""
        motions = [t for t in self._motions if not t.done()]
        for task in motions:
            task.cancel()
        if motions:
            await asyncio.wait(motions, timeout=self.request_timeout_s + self.connect_timeout_s + 1.0)
        self._open = False
        self._discard_client()

    def _discard_client(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None

    async def _ensure_client(self, deadline: float) -> AsyncModbusTcpClient | AsyncModbusSerialClient:
        if self._client is not None and self._client.connected:
            return self._client
        if self._client is not None:
            logger.info("%s: the link to %s dropped, reconnecting", self.name, self.link)
        self._discard_client()
        loop = asyncio.get_running_loop()
        # pymodbus's own response timeout is left longer than ours: the driver's wait_for decides.
        client = self.link.make_client(self.request_timeout_s + self.connect_timeout_s, self._on_connect)
        try:
            ok = await asyncio.wait_for(client.connect(),
                                        timeout=max(0.01, min(self.connect_timeout_s, deadline - loop.time())))
        except asyncio.TimeoutError:
            client.close()
            raise ConnectionException(f"connecting to {self.link} timed out") from None
        except BaseException:
            client.close()
            raise
        if not ok:
            client.close()
            raise ConnectionException(f"cannot connect to {self.link}")
        self._client = client
        return client

    # --- one request, with timeout, reconnect and retries ------------------------------------

    async def _call(self, what: str, request: Callable[[Any], Awaitable[Any]], *, function_code: int,
                    count: int | None = None, limit_check: bool = False, retries: int | None = None) -> Any:
        """Send one request (``request(client)``) and check its reply, retrying on transport failures.

        No attempt starts after ``retry_budget_s``, so a call ends within the budget plus one attempt
        (connect timeout + request timeout). Exception replies raise at once, never retried.
        """
        if not self._open:
            raise ConnectionLost(self.name, f"{what}: not connected (call connect() first)")
        loop = asyncio.get_running_loop()
        start = loop.time()
        deadline = start + self.retry_budget_s
        attempts = 1 + (self.retries if retries is None else retries)
        delay = self.backoff_s
        kind, last = "link", None
        for attempt in range(1, attempts + 1):
            try:
                async with self._lock:
                    client = await self._ensure_client(deadline)
                    reply = await self._send(client, request)
                return self._check_reply(what, reply, function_code, count, limit_check)
            except asyncio.CancelledError:
                self._discard_client()  # a reply may still be on its way: never let it answer the next request
                raise
            except _Dropped as exc:
                kind, last = "link", exc
            except _Garbled as exc:
                kind, last = "garbled", exc
            except (asyncio.TimeoutError, ModbusIOException) as exc:
                kind = "timeout"
                last = exc if str(exc) else TimeoutError(f"no reply within {self.request_timeout_s} s")
            except (ModbusException, OSError) as exc:  # ConnectionException, a serial port gone, ...
                kind, last = "link", exc
            self._discard_client()
            logger.warning("%s: %s: attempt %d of %d failed (%s: %s)", self.name, what, attempt, attempts,
                           type(last).__name__, last)
            if attempt == attempts or loop.time() + delay >= deadline:
                break
            await asyncio.sleep(delay)
            delay = min(2 * delay, self.backoff_max_s)
        message = f"{what}: {attempt} attempt(s) in {loop.time() - start:.2f} s on {self.link} failed, last: {last}"
        if kind == "timeout":
            raise DeviceTimeout(self.name, f"no answer; {message}") from last
        if kind == "garbled":
            raise ProtocolError(self.name, f"unexpected answer; {message}") from last
        raise ConnectionLost(self.name, f"link down; {message}") from last

    async def _send(self, client: Any, request: Callable[[Any], Awaitable[Any]]) -> Any:
        """One request with its timeout; _Dropped if the link drops while it waits for the reply."""
        self._in_flight = asyncio.ensure_future(request(client))
        try:
            return await asyncio.wait_for(self._in_flight, timeout=self.request_timeout_s)
        except asyncio.CancelledError:
            task = asyncio.current_task()
            if task is not None and task.cancelling():
                raise  # we are being cancelled
            raise _Dropped(f"the link to {self.link} dropped during the request") from None
        finally:
            self._in_flight = None

    def _on_connect(self, connected: bool) -> None:
        """pymodbus's trace_connect: on a drop, fail the request in flight now instead of at its timeout."""
        if not connected and self._in_flight is not None and not self._in_flight.done():
            self._in_flight.cancel()

    def _check_reply(self, what: str, reply: Any, function_code: int, count: int | None, limit_check: bool) -> Any:
        if reply is None:
            raise _Garbled("no reply object")
        if reply.isError():
            code = getattr(reply, "exception_code", None)
            text = f"Modbus exception {code} ({MODBUS_EXCEPTION_NAMES.get(code, 'unknown')})"
            if limit_check and code == ILLEGAL_DATA_VALUE:
                raise LimitError(self.name, f"controller refused {what}: a value beyond its limits ({text})", code=code)
            raise ModbusExceptionReply(self.name, f"{what}: {text}", code=code)
        if reply.function_code != function_code:
            raise _Garbled(f"function code {reply.function_code} in reply to {function_code}")
        if count is not None:
            got = len(reply.registers) if function_code in (3, 4) else len(reply.bits)
            if got < count or (function_code in (3, 4) and got != count):
                raise _Garbled(f"{got} values in reply, expected {count}")
        return reply

    async def _read_input(self, what: str, address: int, count: int) -> list[int]:
        reply = await self._call(what, lambda c: c.read_input_registers(address, count=count, device_id=self.unit),
                                 function_code=4, count=count)
        return list(reply.registers)

    async def _read_holding(self, what: str, address: int, count: int) -> list[int]:
        reply = await self._call(what, lambda c: c.read_holding_registers(address, count=count, device_id=self.unit),
                                 function_code=3, count=count)
        return list(reply.registers)

    async def _write_registers(self, what: str, address: int, values: list[int], *, limit_check: bool = False) -> None:
        await self._call(what, lambda c: c.write_registers(address, values, device_id=self.unit),
                         function_code=16, limit_check=limit_check)

    async def _write_register(self, what: str, address: int, value: int, *, limit_check: bool = False,
                              retries: int | None = None) -> None:
        await self._call(what, lambda c: c.write_register(address, value, device_id=self.unit),
                         function_code=6, limit_check=limit_check, retries=retries)

    async def _write_coil(self, what: str, address: int, value: bool) -> None:
        await self._call(what, lambda c: c.write_coil(address, value, device_id=self.unit), function_code=5)

    async def _read_coils(self, what: str, address: int, count: int) -> list[bool]:
        reply = await self._call(what, lambda c: c.read_coils(address, count=count, device_id=self.unit),
                                 function_code=1, count=count)
        return list(reply.bits[:count])

    async def _read_discrete(self, what: str, address: int, count: int) -> list[bool]:
        reply = await self._call(what, lambda c: c.read_discrete_inputs(address, count=count, device_id=self.unit),
                                 function_code=2, count=count)
        return list(reply.bits[:count])

    async def _read_table(self, what: str, table: str, address: int, count: int) -> list[int]:
        """One read of ``count`` registers (or bits, as 0/1) of a Modbus table."""
        if table == "input":
            return await self._read_input(what, address, count)
        if table == "holding":
            return await self._read_holding(what, address, count)
        if table == "coil":
            return [int(b) for b in await self._read_coils(what, address, count)]
        return [int(b) for b in await self._read_discrete(what, address, count)]

    async def _read_fields(self, what: str, names: Iterable[str]) -> dict[str, Any]:
        """Read the named fields of the profile in as few requests as the map allows.

        Numbers come back decoded (degrees, degree/s, or the raw integer of a code); ``status`` as the
        controller's status word (bits of a coil/discrete status packed as bit n = address + n)."""
        names = tuple(names)
        got: dict[tuple[str, int], int] = {}
        for table, address, count in read_plan(self.profile, names):
            values = await self._read_table(what, table, address, count)
            got.update({(table, address + i): v for i, v in enumerate(values)})
        out: dict[str, Any] = {}
        for name in names:
            spec = self.profile.field(name)
            if name == "status" and spec.bit:
                out[name] = sum(got[(spec.table, spec.address + i)] << i for i in range(self.profile.status_bit_count))
                continue
            regs = [got[(spec.table, a)] for a in spec.span]
            if spec.bit:
                out[name] = regs[0]
            elif spec.unit:
                out[name] = spec.decode(regs)
            else:
                out[name] = int(spec.decode_raw(regs))
        return out

    async def _write_field(self, what: str, name: str, value: int, *, retries: int | None = None) -> None:
        """Write an integer (or a bit) to one field: a coil, or one or two holding registers."""
        spec = self.profile.field(name)
        if spec.table == "coil":
            await self._call(what, lambda c: c.write_coil(spec.address, bool(value), device_id=self.unit),
                             function_code=5, retries=retries)
            return
        regs = spec.encode_raw(int(value))
        if len(regs) == 1:
            await self._write_register(what, spec.address, regs[0], retries=retries)
        else:
            await self._write_registers(what, spec.address, regs)

    # --- reads ------------------------------------------------------------------------------

    async def read_position(self) -> tuple[float, float]:
        """(main_deg, aux_deg): the encoder readings, read now (raises if the read fails)."""
        values = await self._read_fields("read position", ("position_main", "position_aux"))
        return values["position_main"], values["position_aux"]

    async def read_status(self) -> TurntableStatus:
        """Flags, fault code and positions, read now (one request on the mfns map)."""
        values = await self._read_fields("read status", ("position_main", "position_aux", "status", "fault_code"))
        raw_fault = int(values["fault_code"])
        kind = self.profile.fault_kind(raw_fault)
        return TurntableStatus(values["position_main"], values["position_aux"],
                               self.profile.decode_status(int(values["status"])),
                               int(kind) if kind is not None else raw_fault, raw_fault)

    async def read_input_registers(self, address: int, count: int = 1) -> list[int]:
        """Raw input registers (diagnostics, benchmarks): the same request path as every other read."""
        return await self._read_input(f"read input registers {address}..{address + count - 1}", address, count)

    async def laser_on(self) -> bool:
        """The laser output (the profile's ``laser`` field, coil 0 on mfns), read back."""
        return bool((await self._read_fields("read laser", ("laser",)))["laser"])

    # --- commands ---------------------------------------------------------------------------

    async def set_laser(self, on: bool) -> None:
        await self._write_field("laser " + ("on" if on else "off"), "laser", int(bool(on)))

    async def emergency_stop(self) -> None:
        """Latch the controller's emergency stop (the profile's ``estop`` field, coil 1 on mfns); only
        reset_fault() clears it."""
        logger.warning("%s: emergency stop", self.name)
        if self.profile.fields.estop is None:
            raise DeviceError(self.name, f"profile {self.profile.name} names no emergency-stop output: "
                                         "use the controller's button")
        await self._write_field("emergency stop", "estop", 1)

    async def stop(self) -> None:
        """Decelerate both axes to rest."""
        await self._command("stop")

    async def reset_fault(self) -> TurntableStatus:
        """Clear the fault and the e-stop latch; DeviceFault if the controller still reports one."""
        await self._command("reset_fault")
        status = await self.read_status()
        self._raise_if_faulted(status, "reset fault")
        return status

    def _action_writes(self, action: str) -> list[tuple[str, int, str]]:
        """(field or ``coil``, value or coil address, label) writes that give ``action`` per the profile."""
        c = self.profile.commands
        per_axis_home = action == "home" and self.profile.homing == "per_axis"
        if c.scheme == "coils":
            keys = ["home_main", "home_aux"] if per_axis_home else [action]
            return [("coil", c.coils[k], k) for k in keys]
        if c.scheme == "register":
            keys = ["home_main", "home_aux"] if per_axis_home else [action]
            return [("command", c.codes[k], k) for k in keys]
        return [(f"command_{axis}", c.codes[action], f"{action} {axis}") for axis in ("main", "aux")]

    async def _send_action(self, action: str, *, limit_check: bool = False, retries: int | None = None) -> None:
        for target, value, label in self._action_writes(action):
            if target == "coil":
                await self._call(f"command {label}", lambda cl, a=value: cl.write_coil(a, True, device_id=self.unit),
                                 function_code=5, retries=retries)
            else:
                spec = self.profile.field(target)
                (reg,) = spec.encode_raw(value)
                await self._write_register(f"command {label}", spec.address, reg, limit_check=limit_check,
                                           retries=retries)

    async def _command(self, action: str) -> None:
        """Give a command (move, home, stop, reset_fault) per the profile's scheme; with a sequence register,
        check the controller accepted it (the sequence moved and the command registers read back)."""
        has_sequence = self.profile.fields.sequence is not None
        seq_before = (await self._read_fields("read sequence", ("sequence",)))["sequence"] if has_sequence else None
        await self._send_action(action, limit_check=action == "move")
        if not has_sequence:
            return
        writes = self._action_writes(action)
        readback = [t for t, _, _ in writes if t != "coil"]
        values = await self._read_fields("read command and sequence", (*dict.fromkeys(readback), "sequence"))
        seq_after = values["sequence"]
        last = {t: v for t, v, _ in writes}  # the last value written to each register
        if seq_after != seq_before and all(values[t] == v for t, v in last.items() if t != "coil"):
            return
        status = await self.read_status()
        self._raise_if_faulted(status, f"command {action} refused")
        shown = ", ".join(f"{t} {values[t]}" for t in dict.fromkeys(readback))
        raise DeviceFault(self.name, f"the controller did not accept command {action}: "
                                     f"sequence {seq_before} -> {seq_after}" + (f", {shown}" if shown else ""))

    def _raise_if_faulted(self, status: TurntableStatus, what: str, *, allow: tuple[int, ...] = ()) -> None:
        if status.estop_latched:
            exc = DeviceFault(self.name, fault_text(FaultCode.EMERGENCY_STOP), code=FaultCode.EMERGENCY_STOP)
        elif status.fault and status.fault_code not in allow:
            exc = DeviceFault(self.name, status.fault_text, code=status.fault_code)
        else:
            return
        exc.add_note(f"{what}; {status.describe()}")
        raise exc

    # --- motions ----------------------------------------------------------------------------

    def _motion_timeout(self, distance_main: float, distance_aux: float, speed: float) -> float:
        t = max(profile_time(distance_main, speed, self.limits.accel_deg_s2),
                profile_time(distance_aux, speed, self.limits.accel_deg_s2))
        return (t + self.limits.settle_s) * self.timeout_factor + self.timeout_margin_s

    def move_to(self, main: float, aux: float, speed_deg_s: float | None = None, *,
                timeout_s: float | None = None) -> MoveStatus:
        """Move both axes (degrees) at ``speed_deg_s`` (default: the limits' maximum).

        The limits (the station's and the profile's) are checked here, before anything is sent
        (LimitError). The returned MoveStatus writes speeds and targets and gives the move command (unless
        the profile's target write starts the move), checks the controller accepted it (with a sequence
        register), then completes when the controller reports in position with both axes at rest, within
        ``position_tolerance_deg`` of the target (else DeviceFault: the move was not made). Its timeout (unless given) is the
        longer axis's trapezoidal time plus settle, times ``timeout_factor``, plus ``timeout_margin_s``;
        when it fires the table is stopped and DeviceTimeout raised. A fault raises DeviceFault.
        """
        speed = self.limits.max_speed_deg_s if speed_deg_s is None else speed_deg_s
        self.limits.check(self.name, main, aux, speed)
        own = self.profile.limits
        for axis, value, (lo, hi) in (("main", main, own.main_deg), ("aux", aux, own.aux_deg)):
            if not lo <= value <= hi:
                raise LimitError(self.name, f"{axis} target {value:g} deg is outside the controller's limit "
                                            f"[{lo:g}, {hi:g}] deg (profile {self.profile.name})")
        if speed > own.max_speed_deg_s:
            raise LimitError(self.name, f"speed {speed:g} deg/s is above the controller's "
                                        f"{own.max_speed_deg_s:g} deg/s (profile {self.profile.name})")
        return self._launch("move", (main, aux), lambda status: self._move(status, main, aux, speed, timeout_s))

    def _launch(self, what: str, target: tuple[float, float],
                motion: Callable[[MoveStatus], Coroutine[Any, Any, TurntableStatus]]) -> MoveStatus:
        """Run a motion in its own task. One at a time: a second would leave the first waiting on the
        second's target."""
        if not self._open:
            raise ConnectionLost(self.name, f"{what}: not connected (call connect() first)")
        if any(not t.done() for t in self._motions):
            raise DeviceError(self.name, f"{what}: a motion is in progress; await it or cancel it first")
        status = MoveStatus(target)
        status._start(motion(status))
        self._motions.add(status._task)  # type: ignore[arg-type]
        status._task.add_done_callback(self._motions.discard)  # type: ignore[union-attr]
        return status

    async def _start_motion(self, start: Callable[[], Awaitable[None]], what: str) -> None:
        """Send what starts a motion; if the link fails once it may have been accepted, stop the table."""
        try:
            await start()
        except (DeviceFault, LimitError):
            raise  # refused by the controller: nothing moves
        except BaseException:
            await self._stop_after_failure(what)
            raise

    async def _move(self, status: MoveStatus, main: float, aux: float, speed: float,
                    timeout_s: float | None) -> TurntableStatus:
        start = await self.read_status()
        self._raise_if_faulted(start, f"move to ({main:g}, {aux:g}) refused")
        await self._write_setpoint(main, aux, speed)
        if self.profile.commands.move == "command":
            await self._start_motion(lambda: self._command("move"), "move")
        status.timeout_s = timeout_s if timeout_s is not None else self._motion_timeout(
            main - start.main_deg, aux - start.aux_deg, speed)
        logger.info("%s: move to main %.4f aux %.4f deg at %g deg/s (timeout %.1f s)", self.name, main, aux, speed,
                    status.timeout_s)
        final = await self._follow(status, status.timeout_s, "move", lambda s: s.in_position and not s.moving)
        off = max(abs(final.main_deg - main), abs(final.aux_deg - aux))
        if off > self.position_tolerance_deg:
            raise DeviceFault(self.name, f"the controller reports in position at ({final.main_deg:.4f}, "
                                         f"{final.aux_deg:.4f}) deg, {off:.4f} deg from the target ({main:g}, {aux:g}): "
                                         "the move was not made")
        return final

    async def _write_setpoint(self, main: float, aux: float, speed: float) -> None:
        """Speeds then targets, in as few writes as the map allows. With ``move = "target_write"`` the
        target write starts the move, so it is guarded like a command."""
        p = self.profile
        try:
            values = {"speed_main": p.field("speed_main").encode(speed), "speed_aux": p.field("speed_aux").encode(speed),
                      "target_main": p.field("target_main").encode(main), "target_aux": p.field("target_aux").encode(aux)}
        except ValueError as exc:
            raise LimitError(self.name, f"move to ({main:g}, {aux:g}) at {speed:g} deg/s: {exc}") from None
        for chunk in write_plan(p, values):
            has_target = any(n.startswith("target_") for n in chunk.names)
            write = (lambda ch=chunk, t=has_target: self._write_registers(
                "write " + " and ".join(n.replace("_", " ") for n in ch.names), ch.address, ch.values,
                limit_check=t))
            if has_target and p.commands.move == "target_write":
                await self._start_motion(write, "move")
            else:
                await write()

    async def home(self) -> TurntableStatus:
        """Home both axes and wait until homed and in position. Already homed: nothing is sent."""
        return await self._launch("home", (0.0, 0.0), self._home)

    async def _home(self, motion: MoveStatus) -> TurntableStatus:
        status = await self.read_status()
        if status.homed:
            logger.debug("%s: already homed", self.name)
            return status
        self._raise_if_faulted(status, "home refused", allow=(FaultCode.NOT_HOMED,))
        await self._start_motion(lambda: self._command("home"), "home")
        motion.timeout_s = self._full_range_timeout()
        logger.info("%s: homing (timeout %.1f s)", self.name, motion.timeout_s)
        return await self._follow(motion, motion.timeout_s, "home",
                                  lambda s: s.homed and s.in_position and not s.moving)

    def _full_range_timeout(self) -> float:
        """Worst case: each axis across its whole range at the maximum speed."""
        (lo_m, hi_m), (lo_a, hi_a) = self.limits.main_deg, self.limits.aux_deg
        return self._motion_timeout(hi_m - lo_m, hi_a - lo_a, self.limits.max_speed_deg_s)

    async def wait_idle(self, timeout_s: float | None = None) -> TurntableStatus:
        """Wait until both axes are at rest (does not raise on a fault: a fault stops the axes)."""
        timeout = self._full_range_timeout() if timeout_s is None else timeout_s
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while True:
            status = await self.read_status()
            if not status.moving:
                return status
            if loop.time() >= deadline:
                raise DeviceTimeout(self.name, f"still moving after {timeout:.2f} s ({status.describe()})")
            await asyncio.sleep(self.poll_interval_s)

    async def _follow(self, motion: MoveStatus, timeout: float, what: str,
                      done: Callable[[TurntableStatus], bool]) -> TurntableStatus:
        """Poll until ``done``; DeviceFault on a fault; stop the table on a timeout, an error or a cancel.

        Completion also needs evidence that the controller has started on this motion (a poll showing
        it moving or not yet in position) or the settle time elapsed, so that a status left over from
        before the command cannot end the motion at once.
        """
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        deadline = t0 + timeout
        seen_motion = False
        try:
            while True:
                status = await self.read_status()
                motion._publish(MoveUpdate(status, motion.target, loop.time() - t0))
                self._raise_if_faulted(status, f"{what} to ({motion.target[0]:g}, {motion.target[1]:g})")
                seen_motion = seen_motion or status.moving or not status.in_position
                if done(status) and (seen_motion or loop.time() - t0 >= self.limits.settle_s):
                    logger.info("%s: %s done: %s", self.name, what, status.describe())
                    return status
                if loop.time() >= deadline:
                    raise DeviceTimeout(self.name, f"{what} to ({motion.target[0]:g}, {motion.target[1]:g}) did not "
                                                   f"complete within {timeout:.2f} s ({status.describe()})")
                await asyncio.sleep(min(self.poll_interval_s, max(0.0, deadline - loop.time())))
        except ModbusExceptionReply:
            await self._stop_after_failure(what)  # an answer refused, not a fault: the axes may still move
            raise
        except DeviceFault:
            raise  # the controller has stopped the axes itself
        except BaseException:
            await self._stop_after_failure(what)
            raise

    async def _stop_after_failure(self, what: str) -> None:
        """Best effort, one attempt: the stop command after a motion failed or was abandoned."""
        try:
            writes = len(self._action_writes("stop"))
            await asyncio.wait_for(self._send_action("stop", retries=0),
                                   timeout=writes * (self.request_timeout_s + self.connect_timeout_s))
            logger.warning("%s: %s abandoned, table stopped", self.name, what)
        except (Exception, asyncio.CancelledError) as exc:
            logger.error("%s: %s abandoned and the stop command failed: %s", self.name, what, exc)
