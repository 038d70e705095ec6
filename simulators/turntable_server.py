"""A Modbus server around TurntableModel: any turntable profile's register map (drivers/profiles/, the
project's own ``mfns`` of HARDWARE.md by default) over Modbus TCP on 127.0.0.1 and, when asked, Modbus
RTU on a pseudo-terminal pair made by ``socat``. Same motion model, different wire.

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

from drivers.turntable_profile import BIT_TABLES, TurntableProfile, load_profile
from drivers.turntable_protocol import DEFAULT_BAUD, DEFAULT_UNIT, FaultCode
from simulators.turntable_model import AXES, CommandRefused, TargetRefused, TurntableModel

logger = logging.getLogger(__name__)

_TABLE_OF_FUNCTION = {1: "coil", 5: "coil", 15: "coil", 2: "discrete", 4: "input", 3: "holding", 6: "holding",
                      16: "holding", 22: "holding", 23: "holding"}
_PTY_WAIT_S = 5.0


def table_sizes(profile: TurntableProfile) -> dict[str, int]:
    """Registers (or bits, a multiple of 16) each table must hold to serve the profile's fields and coils."""
    ends = {"coil": 16, "discrete": 16, "holding": 1, "input": 1}
    for name, spec in profile.fields.items():
        end = spec.span.stop if not (name == "status" and spec.bit) else spec.address + profile.status_bit_count
        ends[spec.table] = max(ends[spec.table], end)
    for address in profile.commands.coils.values():
        ends["coil"] = max(ends["coil"], address + 1)
    return {t: (-(-n // 16) * 16 if t in BIT_TABLES else n) for t, n in ends.items()}


def _device(unit: int, action, sizes: dict[str, int]) -> SimDevice:
    """The four tables, sized to the profile; every request goes through ``action``."""
    return SimDevice(
        id=unit,
        simdata=(
            [SimData(0, values=[False] * sizes["coil"], datatype=DataType.BITS)],
            [SimData(0, values=[False] * sizes["discrete"], datatype=DataType.BITS)],
            [SimData(0, count=sizes["holding"], datatype=DataType.REGISTERS)],
            [SimData(0, count=sizes["input"], datatype=DataType.REGISTERS)],
        ),
        action=action,
    )


class TurntableServer:
    """Serve ``model`` over Modbus TCP (``tcp_port=0`` picks a free port) and optionally RTU on a pty.

    Use as ``async with TurntableServer(model, rtu=True) as server:``; ``server.tcp_url`` and
    ``server.rtu_url`` are the station-file URLs of the two ends.
    """

    def __init__(self, model: TurntableModel, *, profile: TurntableProfile | str | None = None,
                 host: str = "127.0.0.1", tcp_port: int = 0, rtu: bool = False,
                 unit: int = DEFAULT_UNIT, baudrate: int = DEFAULT_BAUD) -> None:
        self.model = model
        self.profile = load_profile(profile)
        self._sizes = table_sizes(self.profile)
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
        self._targets = list(model.targets())  # degrees, as last written (physical: any profile's codec)
        self._speeds = [model.config.max_speed_deg_s] * 2  # degree/s
        self._last_code: dict[str, int] = {}  # command register(s): the last accepted code
        self._raw_holding: dict[int, int] = {}  # holding registers no field maps: kept as written
        self.model_id_override: int | None = None  # a wrong model id, for commissioning tests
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
            self._tcp = ModbusTcpServer(_device(self.unit, self._action, self._sizes),
                                        address=(self.host, self._requested_port),
                                        trace_pdu=self._trace_pdu, trace_connect=self._trace_connect)
            await self._tcp.serve_forever(background=True)
            self.tcp_port = self._tcp.transport.sockets[0].getsockname()[1]
            if self._rtu_wanted:
                await self._start_rtu()
        except BaseException:
            await self.stop()
            raise
        logger.info("turntable simulator (profile %s) on %s%s", self.profile.name, self.tcp_url,
                    f" and {self.rtu_url}" if self.rtu_device else "")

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
        self._rtu = ModbusSerialServer(_device(self.unit, self._action, self._sizes), port=str(controller),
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

    @property
    def model_id(self) -> int:
        """What the identity register answers: the model's id if the profile names it, else the profile's first."""
        if self.model_id_override is not None:
            return self.model_id_override
        ids = self.profile.identity.model_ids
        return self.model.config.model_id if self.model.config.model_id in ids else ids[0]

    def _firmware(self) -> int:
        fw = self.model.config.firmware  # major*256 + minor
        return self.profile.firmware_number(fw >> 8, fw & 0xFF)

    def _field_values(self) -> dict[str, float | int]:
        """Every field's value now, physical (angles, speeds) or integer (codes, counts, bits)."""
        m, p = self.model, self.profile
        main, aux = m.readings()
        fault = FaultCode(m.fault_code)
        values: dict[str, float | int] = {
            "target_main": self._targets[0], "target_aux": self._targets[1],
            "speed_main": self._speeds[0], "speed_aux": self._speeds[1],
            "position_main": main, "position_aux": aux,
            "status": p.encode_status(m.status(), m.homed_axes),
            "fault_code": p.faults.none if fault == FaultCode.NONE else p.fault_code_of(fault),
            "model_id": self.model_id, "firmware": self._firmware(),
            "laser": int(m.laser_on), "estop": int(m.estop_latched), "sequence": m.sequence,
        }
        for name in ("command", "command_main", "command_aux"):
            values[name] = self._last_code.get(name, 0)
        return values

    def image(self, table: str) -> dict[int, int]:
        """What a client reads in ``table`` now: address -> register value (or bit 0/1)."""
        values = self._field_values()
        out: dict[int, int] = dict(self._raw_holding) if table == "holding" else {}
        for name, spec in self.profile.fields.items():
            if spec.table != table:
                continue
            value = values[name]
            if name == "status" and spec.bit:
                for i in range(self.profile.status_bit_count):
                    out[spec.address + i] = (int(value) >> i) & 1
            elif spec.bit:
                out[spec.address] = int(bool(value))
            elif spec.unit:
                out.update(zip(spec.span, spec.encode(float(value))))
            else:
                out.update(zip(spec.span, spec.encode_raw(int(value))))
        return out

    def holding_registers(self) -> list[int]:
        """The holding table as a client reads it (on mfns: registers 0-9)."""
        img = self.image("holding")
        return [img.get(a, 0) for a in range(self._sizes["holding"])]

    def _note_positions(self, table: str, img: dict[int, int]) -> None:
        pm, pa = self.profile.field("position_main"), self.profile.field("position_aux")
        if pm.table == table:
            self.served_positions.append((pm.decode([img[a] for a in pm.span]), pa.decode([img[a] for a in pa.span])))

    async def _action(self, function_code: int, _start: int, address: int, _count: int,
                      registers: list[int], values: list[int] | list[bool] | None) -> ExcCodes | None:
        if self._drop_pending:
            self._drop_pending -= 1
            self.drop_connections()
        if self._exception is not None:
            return self._exception
        table = _TABLE_OF_FUNCTION.get(function_code)
        if table is None:
            return ExcCodes.ILLEGAL_ADDRESS
        if values is not None:
            rc = (self._write_holding(address, [int(v) for v in values]) if table == "holding"
                  else self._write_coils(address, [bool(v) for v in values]))
            if rc:
                return rc
        img = self.image(table)
        if table in BIT_TABLES:
            for k in range(len(registers)):
                registers[k] = sum(img.get(16 * k + i, 0) << i for i in range(16))
        else:
            for k in range(len(registers)):
                registers[k] = img.get(k, 0)
            self._note_positions(table, img)
        return None

    # --- writes -----------------------------------------------------------------------------

    def _coil_actions(self) -> dict[int, str]:
        return {a: k for k, a in self.profile.commands.coils.items()} if self.profile.commands.scheme == "coils" else {}

    def _write_coils(self, address: int, bits: list[bool]) -> ExcCodes | None:
        f = self.profile.fields
        known = {spec.address: name for name, spec in f.items() if spec.table == "coil"}
        actions = self._coil_actions()
        if any(a not in known and a not in actions for a in range(address, address + len(bits))):
            return ExcCodes.ILLEGAL_ADDRESS
        for coil, on in enumerate(bits, start=address):
            name = known.get(coil)
            if name == "laser":
                self.model.set_laser(on)
            elif name == "estop" and on:
                self.model.latch_estop()  # writing 0 does not clear the latch; reset does
            elif coil in actions and on:  # the controller acts and clears the coil
                action = actions[coil]
                if action.startswith("home_"):
                    self._execute("home", (action[5:],))
                else:
                    self._execute(action)
        return None

    def _execute(self, action: str, axes: tuple[str, ...] = AXES) -> bool:
        """Carry out an action on the model with the targets and speeds as last written."""
        m = self.model
        if action == "move":
            if len(axes) == 2:
                accepted = m.move(self._targets[0], self._targets[1], self._speeds[0], self._speeds[1])
            else:
                i = AXES.index(axes[0])
                accepted = m.move_axis(axes[0], self._targets[i], self._speeds[i])
            if accepted:
                self._arm_mid_move()
            return accepted
        if action == "home":
            return m.home(axes)
        if action == "stop":
            return m.stop()
        return m.reset_fault()

    def _write_holding(self, address: int, values: list[int]) -> ExcCodes | None:
        p = self.profile
        span = set(range(address, address + len(values)))
        new = self.image("holding")
        new.update(zip(range(address, address + len(values)), values))
        touched = {name: spec for name, spec in p.fields.items() if spec.table == "holding" and span & set(spec.span)}
        decoded: dict[str, float | int] = {}
        for name, spec in touched.items():
            regs = [new.get(a, 0) for a in spec.span]
            decoded[name] = spec.decode(regs) if spec.unit else int(spec.decode_raw(regs))
        for axis in AXES:
            name = f"target_{axis}"
            if name in touched:
                self.written_targets.append((axis, float(decoded[name])))
                if set(touched[name].span) <= span:
                    try:
                        self.model.check_target(axis, float(decoded[name]))
                    except TargetRefused as exc:
                        logger.info("refused: %s", exc)
                        return ExcCodes.ILLEGAL_VALUE
        for axis in AXES:
            name = f"speed_{axis}"
            if name in touched and set(touched[name].span) <= span and float(decoded[name]) <= 0:
                return ExcCodes.ILLEGAL_VALUE
        # commit what was written
        mapped = {a for _, spec in p.fields.items() if spec.table == "holding" for a in spec.span}
        self._raw_holding.update({a: v for a, v in zip(range(address, address + len(values)), values)
                                  if a not in mapped})
        for i, axis in enumerate(AXES):
            if f"target_{axis}" in decoded:
                self._targets[i] = float(decoded[f"target_{axis}"])
            if f"speed_{axis}" in decoded:
                self._speeds[i] = float(decoded[f"speed_{axis}"])
        if "laser" in decoded:
            self.model.set_laser(bool(decoded["laser"]))
        if "estop" in decoded and decoded["estop"]:
            self.model.latch_estop()
        try:
            self._holding_commands(decoded)
        except CommandRefused as exc:
            logger.info("refused: %s", exc)
            return ExcCodes.ILLEGAL_VALUE
        if p.commands.move == "target_write" and any(f"target_{a}" in decoded for a in AXES):
            self._execute("move")
        return None

    def _holding_commands(self, decoded: dict[str, float | int]) -> None:
        """Command register writes (the sequence register is the controller's: writes are ignored)."""
        codes = self.profile.commands.codes
        action_of = {code: action for action, code in codes.items()}
        per_axis: dict[str, str] = {}
        for name in ("command", "command_main", "command_aux"):
            if name not in decoded:
                continue
            code = int(decoded[name])
            action = action_of.get(code)
            if action is None:
                self.model.commands.append((code, False))
                raise CommandRefused(f"unknown command {code} in {name}")
            if name == "command":
                if action.startswith("home_"):  # per-axis homing through the one register
                    accepted = self._execute("home", (action[len("home_"):],))
                else:
                    accepted = self._execute(action)
                if accepted:
                    self._last_code[name] = code
            else:
                per_axis[name[len("command_"):]] = action
        if not per_axis:
            return
        # both axes told the same thing in one request: one joint action (one move, one sequence step)
        if set(per_axis) == set(AXES) and per_axis["main"] == per_axis["aux"]:
            groups = [(per_axis["main"], AXES)]
        else:
            groups = [(action, (axis,)) for axis, action in per_axis.items()]
        for action, axes in groups:
            if self._execute(action, axes):
                for axis in axes:
                    self._last_code[f"command_{axis}"] = codes[action]
