"""A Modbus server around TurntableModel: the register map of HARDWARE.md over Modbus TCP on 127.0.0.1
and, when asked, Modbus RTU on a pseudo-terminal pair made by ``socat``.

pymodbus 3.16 (``ModbusTcpServer`` / ``ModbusSerialServer`` with a ``pymodbus.simulator.SimDevice``):
each server builds its own copy of the device's registers, so the registers are not the truth here.
The SimDevice ``action`` hook, called on every request with the addressed block, refreshes that block
from the model (input registers, coils) or from this object's holding image, and applies writes to
the model; a refused write answers a Modbus exception. TCP and RTU therefore show one controller.

Fault injection: ``drop_connections()``, ``set_exception_reply(code)``, ``set_silent(True)``,
``latch_estop()``, ``inject_following_error()``, ``inject_drive_fault()``; ``at_mid_move(action)`` runs
an injection halfway through the next accepted move (so a test can hit a motion deterministically).
What the controller was asked and answered is kept for tests: ``written_targets`` (every target
register write, refused or not), ``served_positions`` (every position answered), ``log()``.

The RTU line: ``socat pty,raw,echo=0,link=DIR/controller pty,raw,echo=0,link=DIR/client``; the
server opens DIR/controller, a client opens ``rtu_device`` (DIR/client). A pty ignores baud and parity.
"""

from __future__ import annotations

import asyncio
import logging
import shutil
import subprocess
import tempfile
from collections import deque
from pathlib import Path

from pymodbus.constants import ExcCodes
from pymodbus.pdu import ModbusPDU
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from drivers.turntable_protocol import (
    COIL_COUNT,
    DEFAULT_BAUD,
    DEFAULT_UNIT,
    HOLDING_COUNT,
    INPUT_COUNT,
    Coil,
    Command,
    Holding,
    decode_angle,
    decode_speed,
    encode_angle,
    encode_speed,
)
from simulators.turntable_model import CommandRefused, TargetRefused, TurntableModel

logger = logging.getLogger(__name__)

_BLOCK_OF_FUNCTION = {1: "c", 5: "c", 15: "c", 2: "d", 4: "i", 3: "h", 6: "h", 16: "h", 22: "h", 23: "h"}
_PTY_WAIT_S = 5.0


def _device(unit: int, action) -> SimDevice:
    """Coils 0-15 (0-1 used), no discrete inputs worth reading, holding 0-9, input 0-7."""
    return SimDevice(
        id=unit,
        simdata=(
            [SimData(0, values=[False] * 16, datatype=DataType.BITS)],
            [SimData(0, values=[False] * 16, datatype=DataType.BITS)],
            [SimData(0, count=HOLDING_COUNT, datatype=DataType.REGISTERS)],
            [SimData(0, count=INPUT_COUNT, datatype=DataType.REGISTERS)],
        ),
        action=action,
    )


class TurntableServer:
    """Serve ``model`` over Modbus TCP (``tcp_port=0`` picks a free port) and optionally RTU on a pty.

    Use as ``async with TurntableServer(model, rtu=True) as server:``; ``server.tcp_url`` and
    ``server.rtu_url`` are the station-file URLs of the two ends.
    """

    def __init__(self, model: TurntableModel, *, host: str = "127.0.0.1", tcp_port: int = 0, rtu: bool = False,
                 unit: int = DEFAULT_UNIT, baudrate: int = DEFAULT_BAUD) -> None:
        self.model = model
        self.host, self.unit, self.baudrate = host, unit, baudrate
        self._requested_port, self._rtu_wanted = tcp_port, rtu
        self.tcp_port: int | None = None
        self.rtu_device: str | None = None
        self._tcp: ModbusTcpServer | None = None
        self._rtu: ModbusSerialServer | None = None
        self._socat: subprocess.Popen | None = None
        self._pty_dir: Path | None = None
        self._exception: ExcCodes | None = None
        self._silent = False
        self._drop_pending = 0  # requests still to be dropped unanswered (their connection closed)
        self._mid_move: list = []  # injections armed for the next accepted move
        self._mid_move_handles: list[asyncio.TimerHandle] = []
        main, aux = model.targets()
        speed = encode_speed(model.config.max_speed_deg_s)
        self._holding = [*encode_angle(main), *encode_angle(aux), *speed, *speed]  # registers 0-7
        self.request_count = 0  # every request PDU received, answered or not
        self.written_targets: list[tuple[str, float]] = []  # every target register write, refused or not
        self.served_positions: deque[tuple[float, float]] = deque(maxlen=100_000)  # every position answered
        self.connections_made = 0  # TCP connections accepted (and the RTU line opened)

    # --- life cycle -------------------------------------------------------------------------

    async def __aenter__(self) -> TurntableServer:
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.stop()

    async def start(self) -> None:
        try:
            self._tcp = ModbusTcpServer(_device(self.unit, self._action), address=(self.host, self._requested_port),
                                        trace_pdu=self._trace_pdu, trace_connect=self._trace_connect)
            await self._tcp.serve_forever(background=True)
            self.tcp_port = self._tcp.transport.sockets[0].getsockname()[1]
            if self._rtu_wanted:
                await self._start_rtu()
        except BaseException:
            await self.stop()
            raise
        logger.info("turntable simulator on %s%s", self.tcp_url, f" and {self.rtu_url}" if self.rtu_device else "")

    async def _start_rtu(self) -> None:
        if shutil.which("socat") is None:
            raise RuntimeError("the RTU simulator needs socat (Debian package socat)")
        self._pty_dir = Path(tempfile.mkdtemp(prefix="turntable-pty-"))
        controller, client = self._pty_dir / "controller", self._pty_dir / "client"
        with open(self._pty_dir / "socat.log", "wb") as log:
            self._socat = subprocess.Popen(
                ["socat", "-d", "-d", f"pty,raw,echo=0,link={controller}", f"pty,raw,echo=0,link={client}"],
                stdin=subprocess.DEVNULL, stdout=log, stderr=log)
        loop = asyncio.get_running_loop()
        deadline = loop.time() + _PTY_WAIT_S
        while not (controller.exists() and client.exists()):
            if self._socat.poll() is not None or loop.time() > deadline:
                raise RuntimeError(f"socat did not make the pty pair: {(self._pty_dir / 'socat.log').read_text()}")
            await asyncio.sleep(0.01)
        self._rtu = ModbusSerialServer(_device(self.unit, self._action), port=str(controller),
                                       baudrate=self.baudrate, trace_pdu=self._trace_pdu,
                                       trace_connect=self._trace_connect)
        await self._rtu.serve_forever(background=True)
        self.rtu_device = str(client)

    async def stop(self) -> None:
        for handle in self._mid_move_handles:
            handle.cancel()
        for server in (self._rtu, self._tcp):
            if server is not None:
                await server.shutdown()
        self._rtu = self._tcp = None
        if self._socat is not None:
            self._socat.terminate()
            try:
                self._socat.wait(timeout=2)
            except subprocess.TimeoutExpired:
                self._socat.kill()
                self._socat.wait(timeout=2)
            self._socat = None
        if self._pty_dir is not None:
            shutil.rmtree(self._pty_dir, ignore_errors=True)
            self._pty_dir = None

    @property
    def tcp_url(self) -> str:
        return f"modbus-tcp://{self.host}:{self.tcp_port}?unit={self.unit}"

    @property
    def rtu_url(self) -> str:
        if self.rtu_device is None:
            raise RuntimeError("this server was started without rtu=True")
        return f"modbus-rtu://{self.rtu_device}?baud={self.baudrate}&unit={self.unit}"

    # --- fault injection --------------------------------------------------------------------

    def drop_connections(self, *, during_next_request: bool = False, count: int = 1) -> None:
        """Close every open TCP client connection once (the listener stays; clients may reconnect).

        ``during_next_request``: instead, close them while handling each of the next ``count``
        requests, which then go unanswered (the client sees its connection drop with a request in
        flight, and again on each of its next ``count - 1`` attempts).
        """
        if during_next_request:
            self._drop_pending += max(1, int(count))
        elif self._tcp is not None:
            for handler in list(self._tcp.active_connections.values()):
                handler.close()

    def clear_faults(self) -> None:
        """Answer normally again: no exception replies, not silent, no drops pending or armed."""
        self._exception, self._silent, self._drop_pending = None, False, 0
        self._mid_move.clear()

    def at_mid_move(self, action) -> None:  # noqa: ANN001 - a callable of no arguments
        """Run ``action()`` halfway through the next move the controller accepts (on the server's loop)."""
        self._mid_move.append(action)

    def _arm_mid_move(self) -> None:
        if not self._mid_move:
            return
        actions, self._mid_move = list(self._mid_move), []
        remaining = self.model.motion_remaining_s()
        loop = asyncio.get_running_loop()

        def fire() -> None:
            for action in actions:
                logger.info("injecting %r mid-move", action)
                action()

        self._mid_move_handles.append(loop.call_later(max(0.0, remaining / 2), fire))

    def log(self) -> dict:
        """What the controller saw and answered, for tests: targets written, moves asked, positions
        served, commands, connections."""
        return {"written_targets": [list(t) for t in self.written_targets],
                "move_requests": [list(t) for t in self.model.move_requests],
                "served_positions": [list(p) for p in self.served_positions],
                "commands": [list(c) for c in self.model.commands],
                "connections_made": self.connections_made, "request_count": self.request_count,
                "moving": any(self.model.velocities()) or self.model.moving(),
                "fault_code": int(self.model.fault_code), "estop_latched": bool(self.model.estop_latched)}

    def set_exception_reply(self, code: int | None) -> None:
        """Answer every request with this Modbus exception code (None: answer normally)."""
        self._exception = None if code is None else ExcCodes(code)

    def set_silent(self, silent: bool) -> None:
        """Stop answering (requests are read and ignored) or answer again."""
        self._silent = bool(silent)

    def latch_estop(self) -> None:
        self.model.latch_estop()

    def inject_following_error(self) -> None:
        self.model.inject_following_error()

    def inject_drive_fault(self) -> None:
        self.model.inject_drive_fault()

    # --- the register map -------------------------------------------------------------------

    def _trace_connect(self, connected: bool) -> None:
        self.connections_made += int(connected)

    def _trace_pdu(self, sending: bool, pdu: ModbusPDU) -> ModbusPDU | None:
        if sending:
            return pdu
        self.request_count += 1
        return None if self._silent else pdu  # None: the handler drops the request unanswered

    def holding_registers(self) -> list[int]:
        """Holding registers 0-9 as a client reads them."""
        return [*self._holding, self.model.last_command, self.model.sequence]

    async def _action(self, function_code: int, _start: int, address: int, _count: int,
                      registers: list[int], values: list[int] | list[bool] | None) -> ExcCodes | None:
        if self._drop_pending:
            self._drop_pending -= 1
            self.drop_connections()
        if self._exception is not None:
            return self._exception
        block = _BLOCK_OF_FUNCTION.get(function_code)
        if block == "h":
            if values is not None and (rc := self._write_holding(address, [int(v) for v in values])):
                return rc
            registers[0:HOLDING_COUNT] = self.holding_registers()
        elif block == "i":
            registers[0:INPUT_COUNT] = self.model.inputs().to_registers()
            self.served_positions.append((decode_angle(registers[0:2]), decode_angle(registers[2:4])))
        elif block == "c":
            if values is not None:
                if address + len(values) > COIL_COUNT:
                    return ExcCodes.ILLEGAL_ADDRESS
                self._write_coils(address, [bool(v) for v in values])
            registers[0] = int(self.model.laser_on) | int(self.model.estop_latched) << 1
        else:
            return ExcCodes.ILLEGAL_ADDRESS
        return None

    def _write_coils(self, address: int, bits: list[bool]) -> None:
        for coil, on in enumerate(bits, start=address):
            if coil == Coil.LASER:
                self.model.set_laser(on)
            elif coil == Coil.EMERGENCY_STOP and on:
                self.model.latch_estop()  # writing 0 does not clear the latch; command 4 does

    def _write_holding(self, address: int, values: list[int]) -> ExcCodes | None:
        span = range(address, address + len(values))
        new = self.holding_registers()
        for reg, value in zip(span, values):
            new[reg] = value
        for axis, reg in (("main", Holding.TARGET_MAIN), ("aux", Holding.TARGET_AUX)):
            if reg in span or reg + 1 in span:
                deg = decode_angle(new[reg:reg + 2])
                self.written_targets.append((axis, deg))
                if reg in span and reg + 1 in span:
                    try:
                        self.model.check_target(axis, deg)
                    except TargetRefused as exc:
                        logger.info("refused: %s", exc)
                        return ExcCodes.ILLEGAL_VALUE
        for reg in (Holding.SPEED_MAIN, Holding.SPEED_AUX):
            if reg in span and reg + 1 in span and decode_speed(new[reg:reg + 2]) <= 0:
                return ExcCodes.ILLEGAL_VALUE
        self._holding[0:8] = new[0:8]
        if Holding.COMMAND in span:  # the sequence register (9) is the controller's: writes are ignored
            try:
                accepted = self.model.command(new[Holding.COMMAND],
                                              target=(decode_angle(new[0:2]), decode_angle(new[2:4])),
                                              speed=(decode_speed(new[4:6]), decode_speed(new[6:8])))
            except CommandRefused as exc:
                logger.info("refused: %s", exc)
                return ExcCodes.ILLEGAL_VALUE
            if accepted and new[Holding.COMMAND] == Command.MOVE:
                self._arm_mid_move()
        return None
