"""Interoperability: the simulator answers a third-party Modbus master (``mbpoll``, Debian package
mbpoll) exactly per HARDWARE.md's map, over TCP and over RTU on a pty, and per every shipped turntable
profile; and the driver reads a plain pymodbus server (not the simulator) holding a recorded register
image of a real 902E-class table and of two foreign maps.

mbpoll addresses are 1-based references (``-r 1`` is register 0); ``-t 3:int -B`` reads a 32-bit
integer high word first; ``-1`` polls once; RTU needs ``-P none`` (mbpoll defaults to even parity).
"""

from __future__ import annotations

import asyncio
import contextlib
import re
import shutil
import struct
import subprocess
import tempfile
import time
from pathlib import Path

import pytest
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from leakcheck import run
from drivers.errors import DeviceFault
from drivers.turntable import Turntable, TurntableLimits
from drivers.turntable_profile import write_plan
from drivers.turntable_protocol import (
    MODEL_902E,
    MODEL_SIMULATOR,
    FaultCode,
    InputImage,
    StatusBit,
    encode_motion_setpoint,
)
from simulators.turntable_model import TurntableConfig, TurntableModel
from simulators.turntable_server import TurntableServer

FAST = 10.0  # simulated seconds per wall-clock second
READ_TOL_DEG = 5 * 8.0 / 3600.0 + 1e-4  # 5 sigma of the simulator's reading error plus one count
LIMITS = TurntableLimits(main_deg=(-360.0, 360.0), aux_deg=(-95.0, 95.0), max_speed_deg_s=20.0,
                         accel_deg_s2=10.0, settle_s=0.3)
TRANSPORTS = ["tcp", "rtu"]


_VALUE = re.compile(r"^\[(\d+)\]:\s+(-?\d+)", re.MULTILINE)


def _need(program: str) -> str:
    path = shutil.which(program)
    assert path, f"{program} is missing: apt-get install {program}"
    return path


async def mbpoll(endpoint: list[str], *options: str, write: tuple[int, ...] = (),
                 timeout_s: float = 10.0) -> tuple[int, dict[int, int], str]:
    """Run mbpoll once, reading or (``write``) writing: (exit code, {reference: value}, stderr)."""
    values = ["--", *map(str, write)] if write else []
    proc = await asyncio.create_subprocess_exec(_need("mbpoll"), *endpoint[:-1], *options, "-1", endpoint[-1],
                                                *values, stdout=asyncio.subprocess.PIPE,
                                                stderr=asyncio.subprocess.PIPE)
    try:
        out, err = await asyncio.wait_for(proc.communicate(), timeout_s)
    except asyncio.TimeoutError:
        proc.kill()
        await proc.wait()
        raise
    return proc.returncode, {int(k): int(v) for k, v in _VALUE.findall(out.decode())}, err.decode()


def _endpoint(server: TurntableServer, transport: str) -> list[str]:
    if transport == "tcp":
        return ["-m", "tcp", "-a", "1", "-p", str(server.tcp_port), "127.0.0.1"]
    return ["-m", "rtu", "-a", "1", "-b", "115200", "-P", "none", server.rtu_device]


async def _poll_status(ep: list[str], wanted: StatusBit, timeout_s: float = 10.0) -> int:
    deadline = time.monotonic() + timeout_s
    while True:
        rc, values, err = await mbpoll(ep, "-t", "3", "-r", "5")
        assert rc == 0, err
        if values[5] & wanted == wanted and not values[5] & (StatusBit.MAIN_MOVING | StatusBit.AUX_MOVING):
            return values[5]
        assert time.monotonic() < deadline, f"status {values[5]:#x} never showed {wanted!r}"
        await asyncio.sleep(0.05)


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_mbpoll_drives_the_simulator_per_the_register_map(transport):
    async def scenario():
        model = TurntableModel(TurntableConfig(), clock=lambda: FAST * time.monotonic(), seed=5,
                               initial_deg=(7.5, -2.25))
        async with TurntableServer(model, rtu=transport == "rtu") as server:
            ep = _endpoint(server, transport)
            # input registers 0-7, 16-bit
            rc, regs, err = await mbpoll(ep, "-t", "3", "-r", "1", "-c", "8")
            assert rc == 0, err
            expected = model.inputs().to_registers()
            assert [regs[i] for i in range(1, 9)] == expected
            assert regs[7] == MODEL_SIMULATOR and regs[8] == 0x0102 and not regs[5] & StatusBit.HOMED
            # the positions as int32, high word first, 1e-4 degree
            rc, pos, err = await mbpoll(ep, "-t", "3:int", "-B", "-r", "1", "-c", "2")
            main, aux = model.readings()
            assert pos == {1: round(main * 1e4), 3: round(aux * 1e4)}
            # home: command register 8 (reference 9); it reads back with the sequence (register 9)
            rc, _, err = await mbpoll(ep, "-t", "4", "-r", "9", write=(2,))
            assert rc == 0, err
            rc, regs, err = await mbpoll(ep, "-t", "4", "-r", "9", "-c", "2")
            assert regs == {9: 2, 10: 1}
            await _poll_status(ep, StatusBit.HOMED | StatusBit.IN_POSITION)
            # targets (registers 0-3) and speeds (4-7) as int32, then command 1
            rc, _, err = await mbpoll(ep, "-t", "4:int", "-B", "-r", "1", write=(150000, -50000))
            assert rc == 0, err
            rc, _, err = await mbpoll(ep, "-t", "4:int", "-B", "-r", "5", write=(20000, 10000))
            assert rc == 0, err
            rc, regs, err = await mbpoll(ep, "-t", "4", "-r", "1", "-c", "8")
            assert [regs[i] for i in range(1, 9)] == encode_motion_setpoint(15.0, -5.0, 20.0, 10.0)
            rc, _, err = await mbpoll(ep, "-t", "4", "-r", "9", write=(1,))
            assert rc == 0, err
            status = await _poll_status(ep, StatusBit.HOMED | StatusBit.IN_POSITION)
            assert status == StatusBit.HOMED | StatusBit.IN_POSITION
            rc, pos, err = await mbpoll(ep, "-t", "3:int", "-B", "-r", "1", "-c", "2")
            assert abs(pos[1] - 150000) <= READ_TOL_DEG * 1e4 and abs(pos[3] + 50000) <= READ_TOL_DEG * 1e4
            assert model.true_angles() == (15.0, -5.0)
            # a target beyond the soft limit (aux 100 > 95): ILLEGAL DATA VALUE, no motion
            rc, _, err = await mbpoll(ep, "-t", "4:int", "-B", "-r", "3", write=(1000000,))
            assert rc != 0 and "Illegal data value" in err
            assert server.written_targets[-1] == ("aux", 100.0) and model.targets() == (15.0, -5.0)
            # coils: laser (0) on, e-stop (1) off
            rc, _, err = await mbpoll(ep, "-t", "0", "-r", "1", write=(1,))
            assert rc == 0, err
            rc, coils, err = await mbpoll(ep, "-t", "0", "-r", "1", "-c", "2")
            assert coils == {1: 1, 2: 0} and model.laser_on
    run(scenario, timeout_s=60.0)


@contextlib.asynccontextmanager
async def plain_server(transport: str, device: SimDevice):
    """A plain pymodbus 3.16 server (no simulator) for ``device``, over TCP on 127.0.0.1 or RTU on a
    socat pty pair; yields the driver's URL for it."""
    if transport == "tcp":
        server = ModbusTcpServer(device, address=("127.0.0.1", 0))
        await server.serve_forever(background=True)
        try:
            yield f"modbus-tcp://127.0.0.1:{server.transport.sockets[0].getsockname()[1]}?unit=1"
        finally:
            await server.shutdown()
        return
    with tempfile.TemporaryDirectory(prefix="recorded-pty-") as tmp:
        a, b = Path(tmp, "controller"), Path(tmp, "client")
        socat = subprocess.Popen([_need("socat"), f"pty,raw,echo=0,link={a}", f"pty,raw,echo=0,link={b}"],
                                 stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            deadline = time.monotonic() + 5.0
            while not (a.exists() and b.exists()):
                assert socat.poll() is None and time.monotonic() < deadline, "socat made no pty pair"
                await asyncio.sleep(0.01)
            server = ModbusSerialServer(device, port=str(a), baudrate=115200)
            await server.serve_forever(background=True)
            try:
                yield f"modbus-rtu://{b}?baud=115200&unit=1"
            finally:
                await server.shutdown()
        finally:
            socat.terminate()
            socat.wait(timeout=5)


@contextlib.asynccontextmanager
async def recorded_controller(transport: str, inputs: list[int], holding: list[int], coils: list[bool]):
    """A plain pymodbus 3.16 server (no simulator) serving a fixed register image; yields its URL."""
    device = SimDevice(id=1, simdata=(
        [SimData(0, values=coils + [False] * (16 - len(coils)), datatype=DataType.BITS)],
        [SimData(0, values=[False] * 16, datatype=DataType.BITS)],
        [SimData(0, values=holding, datatype=DataType.REGISTERS)],
        [SimData(0, values=inputs, datatype=DataType.REGISTERS)],
    ))
    async with plain_server(transport, device) as url:
        yield url


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_driver_reads_a_recorded_902e_image_exactly(transport):
    image = InputImage(123.4567, -45.0001, StatusBit.HOMED | StatusBit.IN_POSITION, 0, MODEL_902E, 0x0103)
    holding = [*encode_motion_setpoint(123.4567, -45.0001, 5.0, 5.0), 1, 42]

    async def scenario():
        async with recorded_controller(transport, image.to_registers(), holding, [True, False]) as url:
            async with Turntable.from_url(url, LIMITS, request_timeout_s=1.0) as table:
                assert table.identity.model_id == MODEL_902E and table.identity.firmware_version == "1.3"
                assert await table.read_position() == (123.4567, -45.0001)
                status = await table.read_status()
                assert status.position == (123.4567, -45.0001)
                assert status.bits == StatusBit.HOMED | StatusBit.IN_POSITION
                assert status.homed and status.in_position and not status.moving and not status.fault
                assert not (status.main_at_limit or status.aux_at_limit or status.estop_latched)
                assert status.fault_code == 0 and status.fault_text == "none"
                assert await table.laser_on() is True
                assert (await table.home()).homed  # already homed: nothing written
                assert await table.read_input_registers(0, 8) == image.to_registers()
    run(scenario, timeout_s=30.0)


def test_driver_decodes_a_recorded_estop_image_and_sends_nothing():
    image = InputImage(-0.0001, 95.0, StatusBit.HOMED | StatusBit.FAULT | StatusBit.AUX_AT_LIMIT |
                       StatusBit.ESTOP_LATCHED, FaultCode.EMERGENCY_STOP, MODEL_902E, 0x0103)
    limits = TurntableLimits((-180.0, 180.0), (-95.0, 95.0), 10.0, 5.0, 0.5)

    async def scenario():
        async with recorded_controller("tcp", image.to_registers(), [0] * 10, [False, True]) as url:
            async with Turntable.from_url(url, limits) as table:
                status = await table.read_status()
                assert status.position == (-0.0001, 95.0)
                assert status.estop_latched and status.fault and status.aux_at_limit and status.homed
                assert not status.main_at_limit and not status.in_position
                assert status.fault_code == 3 and status.fault_text == "emergency stop"
                with pytest.raises(DeviceFault) as info:
                    await table.move_to(1.0, 1.0)
                assert info.value.code == 3 and info.value.text == "emergency stop"
                holding = await table._read_holding("check", 0, 10)
                assert holding == [0] * 10  # the refused move wrote nothing
    run(scenario, timeout_s=30.0)


# --- every profile: mbpoll speaks each foreign map, a plain server holds a recorded foreign image ------------

PROFILES = ["mfns", "float-coils", "counts-per-axis", "target-write"]
MBPOLL_TABLE = {"coil": "0", "discrete": "1", "input": "3", "holding": "4"}


async def mb_read(ep: list[str], table: str, address: int, count: int) -> list[int]:
    """Raw 16-bit registers (or bits) with mbpoll (1-based references)."""
    rc, values, err = await mbpoll(ep, "-t", MBPOLL_TABLE[table], "-r", str(address + 1), "-c", str(count))
    assert rc == 0, err
    return [values[address + 1 + i] for i in range(count)]


async def mb_write(ep: list[str], table: str, address: int, values: list[int]) -> tuple[int, str]:
    rc, _, err = await mbpoll(ep, "-t", MBPOLL_TABLE[table], "-r", str(address + 1), write=tuple(values))
    return rc, err


def action_writes(profile, action: str) -> list[tuple[str, int, int]]:
    """(table, address, raw value) that give ``action``, read from the profile's data (not the driver)."""
    c = profile.commands
    keys = ["home_main", "home_aux"] if action == "home" and profile.homing == "per_axis" else [action]
    if c.scheme == "coils":
        return [("coil", c.coils[k], 1) for k in keys]
    if c.scheme == "register":
        spec = profile.field("command")
        return [("holding", spec.address, spec.encode_raw(c.codes[k])[0]) for k in keys]
    return [("holding", profile.field(f"command_{axis}").address,
             profile.field(f"command_{axis}").encode_raw(c.codes[action])[0]) for axis in ("main", "aux")]


async def mb_status(ep: list[str], profile) -> StatusBit:
    spec = profile.field("status")
    count = profile.status_bit_count if spec.bit else 1
    regs = await mb_read(ep, spec.table, spec.address, count)
    word = sum(b << i for i, b in enumerate(regs)) if spec.bit else spec.decode_raw(regs)
    return profile.decode_status(int(word))


async def mb_wait(ep: list[str], profile, wanted: StatusBit, timeout_s: float = 10.0) -> StatusBit:
    deadline = time.monotonic() + timeout_s
    while True:
        status = await mb_status(ep, profile)
        if wanted in status and not status & (StatusBit.MAIN_MOVING | StatusBit.AUX_MOVING):
            return status
        assert time.monotonic() < deadline, f"status {status!r} never showed {wanted!r}"
        await asyncio.sleep(0.05)


@pytest.mark.parametrize("profile_name", PROFILES)
def test_mbpoll_drives_the_simulator_on_every_profile(profile_name):
    async def scenario():
        model = TurntableModel(TurntableConfig(), clock=lambda: FAST * time.monotonic(), seed=5,
                               initial_deg=(7.5, -2.25))
        async with TurntableServer(model, profile=profile_name) as server:
            p, ep = server.profile, _endpoint(server, "tcp")
            f = p.fields
            assert await mb_read(ep, f.model_id.table, f.model_id.address, 1) == f.model_id.encode_raw(server.model_id)
            for axis, truth in zip(("main", "aux"), model.readings()):
                spec = p.field(f"position_{axis}")
                regs = await mb_read(ep, spec.table, spec.address, spec.count)
                assert spec.decode(regs) == pytest.approx(truth, abs=max(spec.resolution, 1e-4))
            assert StatusBit.HOMED not in await mb_status(ep, p)
            for table, address, value in action_writes(p, "home"):
                rc, err = await mb_write(ep, table, address, [value])
                assert rc == 0, err
            await mb_wait(ep, p, StatusBit.HOMED | StatusBit.IN_POSITION)
            assert model.homed and model.true_angles() == (0.0, 0.0)
            # speeds, then targets (on target-write, the target write is the move), then the move command
            values = {"speed_main": f.speed_main.encode(20.0), "speed_aux": f.speed_aux.encode(10.0),
                      "target_main": f.target_main.encode(15.0), "target_aux": f.target_aux.encode(-5.0)}
            for chunk in write_plan(p, values):
                rc, err = await mb_write(ep, "holding", chunk.address, chunk.values)
                assert rc == 0, err
            if p.commands.move == "command":
                for table, address, value in action_writes(p, "move"):
                    rc, err = await mb_write(ep, table, address, [value])
                    assert rc == 0, err
            await mb_wait(ep, p, StatusBit.HOMED | StatusBit.IN_POSITION)
            res = max(f.target_main.resolution, 1e-9)
            assert model.true_angles() == pytest.approx((15.0, -5.0), abs=res)
            for axis, target in (("main", 15.0), ("aux", -5.0)):
                spec = p.field(f"position_{axis}")
                regs = await mb_read(ep, spec.table, spec.address, spec.count)
                assert spec.decode(regs) == pytest.approx(target, abs=READ_TOL_DEG + spec.resolution)
            # a target beyond the controller's soft limit (aux 100 > 95): ILLEGAL DATA VALUE, no motion
            rc, err = await mb_write(ep, "holding", f.target_aux.address, f.target_aux.encode(100.0))
            assert rc != 0 and "Illegal data value" in err
            assert model.true_angles() == pytest.approx((15.0, -5.0), abs=res)
            # the laser, on its own table
            rc, err = await mb_write(ep, f.laser.table, f.laser.address, [1])
            assert rc == 0, err
            assert model.laser_on and await mb_read(ep, f.laser.table, f.laser.address, 1) == [1]
    run(scenario, timeout_s=60.0)


@contextlib.asynccontextmanager
async def recorded_image(transport: str, tables: dict[str, dict[int, int]]):
    """A plain pymodbus 3.16 server (no simulator, no profile code) holding a fixed image: per table
    (coil, discrete, holding, input) address -> raw value (bits 0/1). Yields its URL."""
    def block(table: str) -> list:
        image = tables.get(table, {})
        size = max(image, default=0) + 1
        if table in ("coil", "discrete"):
            size = -(-size // 16) * 16
            return [SimData(0, values=[bool(image.get(a, 0)) for a in range(size)], datatype=DataType.BITS)]
        return [SimData(0, values=[image.get(a, 0) for a in range(size)], datatype=DataType.REGISTERS)]

    device = SimDevice(id=1, simdata=(block("coil"), block("discrete"), block("holding"), block("input")))
    async with plain_server(transport, device) as url:
        yield url


def _float_low_word_first(value: float) -> list[int]:
    hi, lo = struct.unpack(">HH", struct.pack(">f", value))
    return [lo, hi]


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_driver_reads_a_recorded_float_coils_image_exactly(transport):
    # a float-coils controller (drivers/profiles/float-coils.toml) at rest, homed, laser on; written out by
    # hand: float32 low word first at input 200/202, status 0x0101 (bit 8 homed, bit 0 in position) at 210
    tables = {"input": {**dict(zip((200, 201), _float_low_word_first(123.25))),
                        **dict(zip((202, 203), _float_low_word_first(-45.5))),
                        210: 0x0101, 211: 0, 300: 0x0A17, 301: 104},
              "coil": {20: 1}}

    async def scenario():
        async with recorded_image(transport, tables) as url:
            async with Turntable.from_url(url, LIMITS, profile="float-coils", request_timeout_s=1.0) as table:
                assert table.identity.model_id == 0x0A17 and table.identity.firmware_version == "1.4"
                assert await table.read_position() == (123.25, -45.5)
                status = await table.read_status()
                assert status.bits == StatusBit.HOMED | StatusBit.IN_POSITION and status.fault_code == 0
                assert await table.laser_on() is True
                assert (await table.home()).homed  # already homed: nothing written
    run(scenario, timeout_s=30.0)


def test_driver_decodes_a_recorded_counts_image_with_a_fault_and_sends_nothing():
    # a counts-per-axis controller: int32 counts (2**20 a turn) with each register's bytes swapped, main
    # homed but aux not, fault 105 (its code for 'not homed') with the fault bit (7)
    swap = lambda r: ((r & 0xFF) << 8) | (r >> 8)  # noqa: E731
    main_counts, aux_counts = 2**18, -(2**16)  # 90 deg and -22.5 deg
    regs = [swap(r) for r in struct.unpack(">HHHH", struct.pack(">ii", main_counts, aux_counts))]
    tables = {"holding": {0: regs[0], 1: regs[1], 2: regs[2], 3: regs[3], 4: swap(0b1000_0001), 5: swap(105),
                          40: swap(0x00C3), 41: swap(0x0201), 30: swap(7)}}
    limits = TurntableLimits((-180.0, 180.0), (-95.0, 95.0), 10.0, 5.0, 0.5)

    async def scenario():
        async with recorded_image("tcp", tables) as url:
            async with Turntable.from_url(url, limits, profile="counts-per-axis") as table:
                assert table.identity.model_id == 0x00C3 and table.identity.firmware_version == "2.1"
                status = await table.read_status()
                assert status.position == (90.0, -22.5)
                assert not status.homed and status.fault and status.fault_code == FaultCode.NOT_HOMED
                assert status.raw_fault_code == 105 and status.fault_text == "not homed"
                with pytest.raises(DeviceFault) as info:
                    await table.move_to(1.0, 1.0)
                assert info.value.code == FaultCode.NOT_HOMED
                before = await table._read_holding("check", 0, 42)
                assert before[10:26] == [0] * 16  # the refused move wrote no target, speed or command
    run(scenario, timeout_s=30.0)
