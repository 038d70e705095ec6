"""The turntable driver against its simulator over real transports (Modbus TCP on 127.0.0.1 and Modbus
RTU on a socat pty pair), the simulator's physics with a fake clock, and the register codecs.

Every driver test runs against every shipped profile (drivers/profiles/): the project's map ``mfns``
and three foreign maps that differ in table, address, type, word and byte order, scale and unit,
command scheme, status bits, fault codes and homing. The simulator serves the profile under test.

No mocks: every test speaks Modbus to drivers/turntable.py through pymodbus. The simulated clock runs
FAST times faster than the wall clock so that moves take a fraction of a second; the driver's timeouts
stay in wall-clock seconds (so they are generous). Each async scenario runs in its own event loop and
must leave no task, thread or child process behind.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time

import pytest

from leakcheck import run
from drivers.errors import ConnectionLost, DeviceError, DeviceFault, DeviceTimeout, IdentityError, LimitError
from drivers.turntable import (
    ModbusExceptionReply,
    ModbusRtuLink,
    ModbusTcpLink,
    Turntable,
    TurntableLimits,
    link_from_url,
    profile_time,
)
from drivers.turntable_profile import Limits, load_profile, read_plan, write_plan
from drivers.turntable_protocol import (
    MODEL_902E,
    Command,
    FaultCode,
    InputImage,
    StatusBit,
    decode_angle,
    decode_inputs,
    decode_speed,
    encode_angle,
    encode_motion_setpoint,
    encode_speed,
    fault_text,
    int32_to_registers,
    registers_to_int32,
)
from simulators.turntable_model import (
    CommandRefused,
    TargetRefused,
    TurntableConfig,
    TurntableModel,
    trapezoid_pieces,
)
from simulators.turntable_server import TurntableServer

FAST = 10.0  # simulated seconds per wall-clock second
SIGMA_DEG = 8.0 / 3600.0  # the simulator's reading error, 1 sigma
LIMITS = TurntableLimits(main_deg=(-360.0, 360.0), aux_deg=(-95.0, 95.0), max_speed_deg_s=20.0,
                         accel_deg_s2=10.0, settle_s=0.3)
TRANSPORTS = ["tcp", "rtu"]
PROFILES = ["mfns", "float-coils", "counts-per-axis", "target-write"]


def read_tol(profile: str) -> float:
    """5 sigma of the reading error plus one count of the profile's position register."""
    return 5 * SIGMA_DEG + max(1e-4, load_profile(profile).field("position_main").resolution)


def target_resolution(profile: str) -> float:
    """One count of the target registers (targets are rounded to it on the wire)."""
    return max(1e-9, load_profile(profile).field("target_main").resolution)


def moves_per_move(table: Turntable) -> int:
    """How many times one move_to tells the model to move (a command register per axis: one per axis)."""
    return 1 if table.profile.commands.move == "target_write" else len(table._action_writes("move"))


def fast_clock() -> float:
    return FAST * time.monotonic()


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt




@contextlib.asynccontextmanager
async def station(transport: str = "tcp", *, profile="mfns", config: TurntableConfig | None = None,
                  homed: bool = True, initial_deg=(0.0, 0.0), limits: TurntableLimits = LIMITS, connect: bool = True,
                  driver_profile=None, **options):
    """A simulated controller serving ``profile`` behind a TurntableServer and a Turntable driver connected
    to it (speaking ``driver_profile``, by default the same)."""
    model = TurntableModel(config or TurntableConfig(), clock=fast_clock, seed=7, initial_deg=initial_deg,
                           homed=homed)
    async with TurntableServer(model, profile=profile, rtu=transport == "rtu") as server:
        url = server.rtu_url if transport == "rtu" else server.tcp_url
        table = Turntable.from_url(url, limits, profile=driver_profile or profile, **options)
        try:
            if connect:
                await table.connect()
            yield model, server, table
        finally:
            await table.close()


async def _wait_for(predicate, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "condition not met in time"
        await asyncio.sleep(0.005)


# --- the register map ---------------------------------------------------------------------------

def test_int32_is_two_registers_high_word_first_signed():
    assert int32_to_registers(1234567) == [0x0012, 0xD687]
    assert int32_to_registers(-1) == [0xFFFF, 0xFFFF]
    assert int32_to_registers(-(2**31)) == [0x8000, 0x0000]
    for value in (0, 1, -1, 65535, 65536, -65536, 2**31 - 1, -(2**31)):
        assert registers_to_int32(int32_to_registers(value)) == value
    with pytest.raises(ValueError):
        int32_to_registers(2**31)
    with pytest.raises(ValueError):
        registers_to_int32([1])


def test_units_are_1e4_degree_and_1e3_degree_per_second():
    assert encode_angle(123.4567) == [0x0012, 0xD687]
    assert decode_angle(encode_angle(123.4567)) == 123.4567
    assert decode_angle(encode_angle(-0.0001)) == -0.0001
    assert encode_speed(20.0) == [0, 20000]
    assert decode_speed(encode_speed(-1.5)) == -1.5
    assert encode_motion_setpoint(1.0, -2.0, 3.0, 4.0) == [0, 10000, 0xFFFF, 0x10000 - 20000, 0, 3000, 0, 4000]
    with pytest.raises(ValueError):
        encode_angle(math.nan)


def test_input_image_round_trip_and_fault_texts():
    image = InputImage(-12.3456, 95.0, StatusBit.HOMED | StatusBit.FAULT, 1, 0x0902, 0x0103)
    assert decode_inputs(image.to_registers()) == image
    short = decode_inputs(image.to_registers()[:6])
    assert short.model_id is None and short.status == image.status
    assert [fault_text(c) for c in range(6)] == ["none", "following error", "soft limit", "emergency stop",
                                                 "drive fault", "not homed"]
    assert fault_text(9) == "unknown fault 9"


def test_urls_choose_the_transport():
    assert link_from_url("modbus-tcp://127.0.0.1:5020?unit=3") == (ModbusTcpLink("127.0.0.1", 5020), 3)
    link, unit = link_from_url("modbus-rtu:///dev/ttyUSB0?baud=57600&unit=2&parity=E")
    assert link == ModbusRtuLink("/dev/ttyUSB0", baudrate=57600, parity="E") and unit == 2
    assert link_from_url("modbus-rtu:///dev/ttyUSB0")[0] == ModbusRtuLink("/dev/ttyUSB0", 115200)
    for bad in ("serial:///dev/ttyACM0", "modbus-tcp://127.0.0.1:5020?unti=1", "modbus-tcp://127.0.0.1:5020?unit=300",
                "modbus-rtu:///dev/ttyUSB0?parity=X"):
        with pytest.raises(ValueError):
            link_from_url(bad)


def test_limits_are_checked_and_name_axis_value_and_limit():
    with pytest.raises(LimitError, match=r"aux target 100 deg is outside the limit \[-95, 95\] deg"):
        LIMITS.check("turntable", 0.0, 100.0, 10.0)
    with pytest.raises(LimitError, match="main target"):
        LIMITS.check("turntable", math.nan, 0.0, 10.0)
    with pytest.raises(LimitError, match="speed 25"):
        LIMITS.check("turntable", 0.0, 0.0, 25.0)
    with pytest.raises(ValueError):
        TurntableLimits((1.0, -1.0), (-1.0, 1.0), 1.0, 1.0, 0.1)


def test_profile_time_is_trapezoidal():
    assert profile_time(100.0, 20.0, 10.0) == pytest.approx(100 / 20 + 20 / 10)  # cruises
    assert profile_time(10.0, 20.0, 10.0) == pytest.approx(2 * math.sqrt(1.0))  # triangular
    assert profile_time(0.0, 20.0, 10.0) == 0.0


# --- the model, with a fake clock -----------------------------------------------------------------

def _model(clock: FakeClock, **kw) -> TurntableModel:
    kw.setdefault("homed", True)
    return TurntableModel(TurntableConfig(), clock=clock, seed=3, **kw)


def test_model_follows_a_trapezoid_then_settles():
    clock = FakeClock()
    m = _model(clock)
    assert m.move(100.0, -10.0, 20.0, 5.0)
    clock.advance(1.0)  # accelerating at 10 deg/s^2
    assert m.velocities()[0] == pytest.approx(10.0) and m.true_angles()[0] == pytest.approx(5.0)
    clock.advance(2.0)  # cruising at 20 deg/s since t = 2 s
    assert m.velocities()[0] == pytest.approx(20.0) and m.true_angles()[0] == pytest.approx(20 + 20)
    assert m.velocities()[1] == pytest.approx(0.0)  # aux: 10 deg at 5 deg/s, done at 2.5 s
    status = m.status()
    assert StatusBit.MAIN_MOVING in status and StatusBit.AUX_MOVING not in status
    clock.advance(4.0 - 1e-6)  # main done at 100/20 + 20/10 = 7 s
    assert StatusBit.MAIN_MOVING in m.status()
    clock.advance(2e-6)
    assert m.true_angles() == (100.0, -10.0)
    assert StatusBit.MAIN_MOVING not in m.status() and StatusBit.IN_POSITION not in m.status()
    clock.advance(0.3)
    assert m.status() == StatusBit.HOMED | StatusBit.IN_POSITION


def test_trapezoid_pieces_brake_first_when_moving_away():
    pieces = trapezoid_pieces(0.0, -10.0, 10.0, 20.0, 10.0)
    assert pieces[0] == (10.0, 1.0)  # brake from -10 deg/s to rest: 1 s, 5 deg the wrong way
    x, v = 0.0, -10.0
    for a, dur in pieces:
        x, v = x + v * dur + 0.5 * a * dur * dur, v + a * dur
    assert x == pytest.approx(10.0) and v == pytest.approx(0.0, abs=1e-12)


def test_model_retarget_mid_move_is_continuous():
    clock = FakeClock()
    m = _model(clock)
    m.move(50.0, 0.0)
    clock.advance(1.5)
    before, v_before = m.true_angles()[0], m.velocities()[0]
    m.move(-20.0, 0.0)
    assert m.true_angles()[0] == pytest.approx(before) and m.velocities()[0] == pytest.approx(v_before)
    clock.advance(30.0)
    assert m.true_angles()[0] == -20.0


def test_model_reading_error_is_gaussian_per_settled_position():
    clock = FakeClock()
    m = _model(clock)
    errors = []
    for i in range(400):
        m.move(float(i % 7), 0.0)
        clock.advance(10.0)
        first, again = m.readings(), m.readings()
        assert first == again  # constant while the axis rests
        assert m.true_angles()[0] == float(i % 7)
        errors.append(first[0] - m.true_angles()[0])
    mean = sum(errors) / len(errors)
    sigma = math.sqrt(sum((e - mean) ** 2 for e in errors) / (len(errors) - 1))
    assert abs(mean) < 4 * SIGMA_DEG / math.sqrt(len(errors))
    assert sigma == pytest.approx(SIGMA_DEG, rel=0.15)


def test_model_soft_limits_refuse_and_record_targets():
    clock = FakeClock()
    m = _model(clock)
    with pytest.raises(TargetRefused, match="aux target 96"):
        m.move(0.0, 96.0)
    with pytest.raises(TargetRefused):
        m.move(-360.5, 0.0)
    with pytest.raises(CommandRefused):
        m.move(0.0, 0.0, speed_main=0.0)
    assert m.move_requests == [(0.0, 96.0), (-360.5, 0.0), (0.0, 0.0)]
    assert m.sequence == 0 and not any(m.velocities())
    assert m.move(360.0, -95.0)  # the limits themselves are allowed
    clock.advance(60.0)
    assert StatusBit.MAIN_AT_LIMIT in m.status() and StatusBit.AUX_AT_LIMIT in m.status()
    unlimited = TurntableModel(TurntableConfig(main_limits_deg=None), clock=clock, homed=True)
    assert unlimited.move(720.0, 0.0)


def test_model_refuses_moves_before_homing_then_homes():
    clock = FakeClock()
    m = _model(clock, homed=False, initial_deg=(12.0, -4.0))
    assert not m.move(1.0, 1.0)
    assert m.fault_code == FaultCode.NOT_HOMED and StatusBit.FAULT in m.status() and m.sequence == 0
    assert m.home()  # homing clears 'not homed'
    assert m.fault_code == 0 and StatusBit.HOMED not in m.status()
    clock.advance(5.0)
    assert m.true_angles() == (0.0, 0.0)
    clock.advance(0.3)
    assert m.status() == StatusBit.HOMED | StatusBit.IN_POSITION
    assert m.move(1.0, 1.0) and m.sequence == 2 and m.last_command == Command.MOVE


def test_model_stop_decelerates():
    clock = FakeClock()
    m = _model(clock)
    m.move(100.0, 0.0)
    clock.advance(3.0)  # cruising at 20 deg/s at x = 40
    assert m.stop()
    clock.advance(10.0)
    assert m.true_angles()[0] == pytest.approx(40.0 + 20.0**2 / (2 * 10.0))
    assert StatusBit.IN_POSITION not in m.status() and StatusBit.MAIN_MOVING not in m.status()


def test_model_estop_stops_at_once_and_latches_until_reset():
    clock = FakeClock()
    m = _model(clock)
    m.move(100.0, 20.0)
    clock.advance(2.0)
    where = m.true_angles()
    m.latch_estop()
    clock.advance(5.0)
    assert m.true_angles() == where
    assert m.fault_code == FaultCode.EMERGENCY_STOP and StatusBit.ESTOP_LATCHED in m.status()
    assert not m.move(0.0, 0.0) and not m.home()
    assert m.true_angles() == where
    assert m.reset_fault() and m.status() & (StatusBit.ESTOP_LATCHED | StatusBit.FAULT) == 0
    assert m.move(0.0, 0.0)


@pytest.mark.parametrize("inject, code", [("inject_following_error", FaultCode.FOLLOWING_ERROR),
                                          ("inject_drive_fault", FaultCode.DRIVE_FAULT)])
def test_model_injected_faults_stop_motion(inject, code):
    clock = FakeClock()
    m = _model(clock)
    m.move(50.0, 0.0)
    clock.advance(1.0)
    getattr(m, inject)()
    where = m.true_angles()
    clock.advance(5.0)
    assert m.true_angles() == where and m.fault_code == code
    assert not m.move(0.0, 0.0)
    m.reset_fault()
    assert m.move(0.0, 0.0)


def test_model_unknown_command_is_refused():
    m = _model(FakeClock())
    with pytest.raises(CommandRefused):
        m.command(9)
    assert m.commands == [(9, False)]


# --- driver and server over real transports --------------------------------------------------------

@pytest.mark.parametrize("transport", TRANSPORTS)
@pytest.mark.parametrize("profile", PROFILES)
def test_connect_checks_identity(profile, transport):
    TOL, RES = read_tol(profile), target_resolution(profile)

    async def scenario():
        async with station(transport, profile=profile) as (_, server, table):
            assert table.identity.model_id == server.model_id and table.identity.firmware_version == "1.2"
            assert server.model_id in load_profile(profile).identity.model_ids
            main, aux = await table.read_position()
            assert abs(main) < TOL and abs(aux) < TOL
        async with station(transport, profile=profile, connect=False, expected_models=(MODEL_902E,)) as (_, server, table):
            with pytest.raises(IdentityError, match=f"0x{server.model_id:04X}"):
                await table.connect()
            with pytest.raises(ConnectionLost, match="not connected"):
                await table.read_position()
        async with station(transport, profile=profile, connect=False, min_firmware=(1, 3)) as (_, server, table):
            with pytest.raises(IdentityError, match="firmware 1.2"):
                await table.connect()
    run(scenario)


@pytest.mark.parametrize("transport", TRANSPORTS)
@pytest.mark.parametrize("profile", PROFILES)
def test_home_is_idempotent(profile, transport):
    TOL, RES = read_tol(profile), target_resolution(profile)

    async def scenario():
        async with station(transport, profile=profile, homed=False, initial_deg=(5.0, -3.0)) as (model, server, table):
            assert not (await table.read_status()).homed
            status = await table.home()
            assert status.homed and status.in_position and not status.moving
            homes = len(table._action_writes("home"))  # per-axis homing: one command per axis
            assert model.true_angles() == pytest.approx((0.0, 0.0), abs=RES) and model.sequence == homes
            assert model.commands == [(Command.HOME, True)] * homes
            commands = list(model.commands)
            again = await table.home()
            assert again.homed
            assert model.sequence == homes and model.commands == commands  # nothing was sent
            if table.profile.fields.sequence is not None:
                assert (await table._read_fields("check", ["sequence"]))["sequence"] == homes
    run(scenario)


@pytest.mark.parametrize("transport", TRANSPORTS)
@pytest.mark.parametrize("profile", PROFILES)
def test_move_completes_at_the_target(profile, transport):
    TOL, RES = read_tol(profile), target_resolution(profile)

    async def scenario():
        async with station(transport, profile=profile) as (model, server, table):
            status = table.move_to(20.0, -10.0, 20.0)
            seen = []
            status.add_callback(seen.append)
            watched = [update async for update in status.watch()]
            final = await status
            assert final.in_position and not final.moving and final.fault_code == 0
            assert abs(final.main_deg - 20.0) < TOL and abs(final.aux_deg + 10.0) < TOL
            assert model.true_angles() == pytest.approx((20.0, -10.0), abs=RES)
            assert status.last_position == final.position
            assert status.timeout_s == pytest.approx((2 * math.sqrt(2.0) + 0.3) * 1.5 + 2.0, rel=0.01)
            assert watched == seen and len(seen) >= 2 and any(u.status.moving for u in seen)
            # every position the driver reported is one the controller served
            served = set(server.served_positions)
            assert all(u.position in served for u in seen)
            assert await table.read_position() == final.position
            assert model.move_requests[-1] == pytest.approx((20.0, -10.0), abs=RES) and len(model.move_requests) == moves_per_move(table)
    run(scenario)


@pytest.mark.parametrize("transport", TRANSPORTS)
@pytest.mark.parametrize("profile", PROFILES)
def test_limits_are_refused_before_anything_is_sent(profile, transport):
    TOL, RES = read_tol(profile), target_resolution(profile)

    async def scenario():
        async with station(transport, profile=profile) as (model, server, table):
            requests = server.request_count
            with pytest.raises(LimitError, match=r"aux target 100 deg is outside the limit \[-95, 95\]"):
                table.move_to(0.0, 100.0)
            with pytest.raises(LimitError, match="main target -361"):
                table.move_to(-361.0, 0.0)
            with pytest.raises(LimitError, match="speed 30"):
                table.move_to(0.0, 0.0, speed_deg_s=30.0)
            assert server.request_count == requests
            assert server.written_targets == [] and model.move_requests == []
    run(scenario)


@pytest.mark.parametrize("profile", PROFILES)
def test_the_controllers_soft_limit_exception_is_a_limit_error_not_retried(profile):
    wide = TurntableLimits((-400.0, 400.0), (-120.0, 120.0), 20.0, 10.0, 0.3)

    TOL, RES = read_tol(profile), target_resolution(profile)

    # a driver told the controller's limits are wider than they are: the controller itself refuses
    trusting = load_profile(profile).model_copy(update={"limits": Limits(main_deg=(-400.0, 400.0),
                                                                         aux_deg=(-120.0, 120.0))})

    async def scenario():
        async with station(profile=profile, driver_profile=trusting, limits=wide) as (model, server, table):
            requests = server.request_count
            with pytest.raises(LimitError, match="ILLEGAL DATA VALUE") as info:
                await table.move_to(0.0, 100.0)
            assert info.value.code == 3
            # the status read, then the writes up to the refused target write (targets go last)
            p = table.profile
            writes = write_plan(p, {n: p.field(n).encode(v) for n, v in
                                    (("speed_main", 20.0), ("speed_aux", 20.0), ("target_main", 0.0),
                                     ("target_aux", 100.0))})
            status_reads = read_plan(p, ["position_main", "position_aux", "status", "fault_code"])
            assert server.request_count - requests == len(status_reads) + len(writes)
            axis, deg = server.written_targets[-1]
            assert axis == "aux" and deg == pytest.approx(100.0, abs=p.field("target_aux").resolution)
            assert model.commands == [] and model.true_angles() == pytest.approx((0.0, 0.0), abs=RES)
    run(scenario)


@pytest.mark.parametrize("in_flight", [False, True])
@pytest.mark.parametrize("profile", PROFILES)
def test_dropped_tcp_connection_mid_move_reconnects_and_completes(profile, in_flight):
    TOL, RES = read_tol(profile), target_resolution(profile)

    async def scenario():
        # a request timeout longer than the move: only a reconnect on the drop itself lets it finish in time
        async with station(profile=profile, request_timeout_s=5.0) as (model, server, table):
            status = table.move_to(30.0, 5.0)
            dropped = []

            def drop_once(update):
                if update.status.moving and not dropped:
                    dropped.append(update.elapsed_s)
                    server.drop_connections(during_next_request=in_flight)
            status.add_callback(drop_once)
            t0 = time.monotonic()
            final = await status
            assert time.monotonic() - t0 < 4.0  # never waited out the 5 s request timeout
            assert dropped and server.connections_made == 2
            assert abs(final.main_deg - 30.0) < TOL and model.true_angles() == pytest.approx((30.0, 5.0), abs=RES)
            assert [c for c, _ in model.commands] == [Command.MOVE] * moves_per_move(table)
    run(scenario)


@pytest.mark.parametrize("transport", TRANSPORTS)
@pytest.mark.parametrize("profile", PROFILES)
def test_silent_controller_fails_within_the_retry_budget(profile, transport):
    TOL, RES = read_tol(profile), target_resolution(profile)

    async def scenario():
        async with station(transport, profile=profile, request_timeout_s=0.2, retries=2, retry_budget_s=1.5,
                           backoff_s=0.05) as (model, server, table):
            server.set_silent(True)
            t0 = time.monotonic()
            with pytest.raises((DeviceTimeout, ConnectionLost)):
                await table.read_position()  # never a cached or guessed value
            assert time.monotonic() - t0 < 1.5 + 0.2 + 2.0  # the budget plus one attempt, plus slack
            requests = server.request_count
            with pytest.raises((DeviceTimeout, ConnectionLost)):
                await table.move_to(1.0, 1.0)
            assert server.request_count - requests <= 3 and model.commands == []
            server.set_silent(False)
            assert abs((await table.read_position())[0]) < TOL  # and it recovers
    run(scenario)


@pytest.mark.parametrize("transport", TRANSPORTS)
@pytest.mark.parametrize("profile", PROFILES)
def test_exception_replies_are_typed_and_not_retried(profile, transport):
    TOL, RES = read_tol(profile), target_resolution(profile)

    async def scenario():
        async with station(transport, profile=profile) as (model, server, table):
            for code in (2, 4, 6):
                server.set_exception_reply(code)
                requests = server.request_count
                with pytest.raises(ModbusExceptionReply) as info:
                    await table.read_status()
                assert isinstance(info.value, DeviceFault) and info.value.code == code
                assert server.request_count - requests == 1
            with pytest.raises(ModbusExceptionReply):
                await table.move_to(1.0, 1.0)
            server.set_exception_reply(None)
            assert model.commands == []
            await table.move_to(1.0, 1.0)
    run(scenario)


@pytest.mark.parametrize("how", ["button", "driver"])
@pytest.mark.parametrize("profile", PROFILES)
def test_estop_mid_move_is_a_fault_and_moves_are_refused_until_reset(profile, how):
    TOL, RES = read_tol(profile), target_resolution(profile)

    async def scenario():
        async with station(profile=profile) as (model, server, table):
            status = table.move_to(100.0, 0.0)
            await _wait_for(lambda: status.last_status is not None and status.last_status.moving)
            if how == "button":
                server.latch_estop()
            else:
                await table.emergency_stop()
            with pytest.raises(DeviceFault) as info:
                await status
            assert info.value.code == 3 and info.value.text == "emergency stop"
            where = model.true_angles()
            assert 0.0 < where[0] < 100.0
            commands = list(model.commands)
            with pytest.raises(DeviceFault, match="emergency stop"):
                await table.move_to(0.0, 0.0)
            assert model.commands == commands and model.true_angles() == where
            cleared = await table.reset_fault()
            assert not cleared.estop_latched and not cleared.fault
            final = await table.move_to(0.0, 0.0)
            assert final.in_position and model.true_angles() == pytest.approx((0.0, 0.0), abs=RES)
    run(scenario)


@pytest.mark.parametrize("transport", TRANSPORTS)
@pytest.mark.parametrize("inject, code, text", [("inject_following_error", 1, "following error"),
                                                ("inject_drive_fault", 4, "drive fault")])
@pytest.mark.parametrize("profile", PROFILES)
def test_faults_mid_move_raise_the_controllers_code_and_text(profile, transport, inject, code, text):
    TOL, RES = read_tol(profile), target_resolution(profile)

    async def scenario():
        async with station(transport, profile=profile) as (model, server, table):
            status = table.move_to(60.0, 10.0)
            await _wait_for(lambda: status.last_status is not None and status.last_status.moving)
            getattr(server, inject)()
            with pytest.raises(DeviceFault) as info:
                await status
            assert info.value.code == code and info.value.text == text
            await table.reset_fault()
            await table.move_to(0.0, 0.0)
    run(scenario)


@pytest.mark.parametrize("profile", PROFILES)
def test_a_move_before_homing_is_refused_by_the_controller(profile):
    TOL, RES = read_tol(profile), target_resolution(profile)

    async def scenario():
        async with station(profile=profile, homed=False) as (model, server, table):
            with pytest.raises(DeviceFault) as info:
                await table.move_to(1.0, 1.0)
            assert info.value.code == 5 and info.value.text == "not homed"
            assert model.commands and set(model.commands) == {(Command.MOVE, False)} and model.sequence == 0
            await table.home()  # homing clears it
            await table.move_to(1.0, 1.0)
    run(scenario)


@pytest.mark.parametrize("profile", PROFILES)
def test_the_move_timeout_always_fires_and_stops_the_table(profile):
    TOL, RES = read_tol(profile), target_resolution(profile)

    async def scenario():
        never_settles = TurntableConfig(settle_s=math.inf)
        async with station(profile=profile, config=never_settles, timeout_factor=1.0, timeout_margin_s=0.2) as (model, _, table):
            t0 = time.monotonic()
            status = table.move_to(2.0, 0.0)
            with pytest.raises(DeviceTimeout, match="did not complete"):
                await status
            elapsed = time.monotonic() - t0
            # from the position read at the start (0 plus the reading error) to the target
            assert status.timeout_s == pytest.approx(profile_time(2.0, 20.0, 10.0) + 0.3 + 0.2, rel=1e-3)
            assert status.timeout_s <= elapsed < status.timeout_s + 3.0
            assert model.commands[-1] == (Command.STOP, True)
    run(scenario)


@pytest.mark.parametrize("profile", PROFILES)
def test_an_abandoned_move_stops_the_table(profile):
    TOL, RES = read_tol(profile), target_resolution(profile)

    async def scenario():
        async with station(profile=profile) as (model, server, table):
            status = table.move_to(200.0, 0.0)
            await _wait_for(lambda: status.last_status is not None and status.last_status.moving)
            status.cancel()
            with pytest.raises(asyncio.CancelledError):
                await status
            assert model.commands[-1] == (Command.STOP, True)
            idle = await table.wait_idle(timeout_s=5.0)
            assert not idle.moving and idle.main_deg < 200.0
            running = table.move_to(-200.0, 0.0)  # closing the driver mid-move stops the table too
            await _wait_for(lambda: running.last_status is not None and running.last_status.moving)
        assert running.done and model.commands[-1] == (Command.STOP, True)
    run(scenario)


@pytest.mark.parametrize("transport", TRANSPORTS)
@pytest.mark.parametrize("profile", PROFILES)
def test_laser_and_stop(profile, transport):
    TOL, RES = read_tol(profile), target_resolution(profile)

    async def scenario():
        async with station(transport, profile=profile) as (model, server, table):
            assert not await table.laser_on()
            await table.set_laser(True)
            assert model.laser_on and await table.laser_on()
            await table.set_laser(False)
            assert not await table.laser_on()
            status = table.move_to(100.0, 0.0)
            await _wait_for(lambda: status.last_status is not None and status.last_status.moving)
            await table.stop()
            idle = await table.wait_idle(timeout_s=5.0)
            assert not idle.moving and not idle.in_position and 0.0 < idle.main_deg < 100.0
            assert model.commands[-1] == (Command.STOP, True)
            status.cancel()  # stopped short, the move would only end by its timeout
            with pytest.raises(asyncio.CancelledError):
                await status
    run(scenario)


@pytest.mark.parametrize("profile", PROFILES)
def test_a_controller_gone_is_connection_lost_within_the_budget(profile):
    TOL, RES = read_tol(profile), target_resolution(profile)

    async def scenario():
        async with station(profile=profile, request_timeout_s=0.2, connect_timeout_s=0.2, retries=3, retry_budget_s=1.0,
                           backoff_s=0.05) as (model, server, table):
            await server.stop()  # the port closes: every reconnect is refused
            t0 = time.monotonic()
            with pytest.raises(ConnectionLost, match="link down"):
                await table.read_status()
            assert time.monotonic() - t0 < 1.0 + 0.2 + 2.0
    run(scenario)


@pytest.mark.parametrize("profile", PROFILES)
def test_one_motion_at_a_time(profile):
    TOL, RES = read_tol(profile), target_resolution(profile)

    async def scenario():
        async with station(profile=profile) as (model, server, table):
            first = table.move_to(40.0, 0.0)
            with pytest.raises(DeviceError, match="in progress"):
                table.move_to(0.0, 0.0)
            with pytest.raises(DeviceError, match="in progress"):
                await table.home()
            await first
            await table.move_to(0.0, 0.0)
            assert [c for c, _ in model.commands] == [Command.MOVE] * (2 * moves_per_move(table))
    run(scenario)


def test_model_config_overrides_by_keyword():
    m = TurntableModel(TurntableConfig(settle_s=0.1), aux_limits_deg=(-30.0, 30.0), seed=1, homed=True,
                       clock=FakeClock())
    assert m.config.settle_s == 0.1 and m.config.aux_limits_deg == (-30.0, 30.0)
    with pytest.raises(TargetRefused):
        m.move(0.0, 31.0)
    with pytest.raises(TypeError):
        TurntableModel(no_such_limit=1.0)
