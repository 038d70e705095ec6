"""The turntable controller's Modbus register map (../shared/design/HARDWARE.md), as constants and codecs.

Shared by the driver (drivers/turntable.py) and the simulator (simulators/turntable_*.py), so both
speak exactly one map. Pure Python, no I/O, no pymodbus.

Units on the wire: angles in 1e-4 degree, speeds in 1e-3 degree/s, each an int32 spread over two
registers, high word first, signed (two's complement). Angles here are degrees: ``main`` about Z_t,
``aux`` about X_t (CONVENTIONS.md). Addresses are 0-based PDU addresses (mbpoll's ``-r`` is 1-based).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum, IntFlag

DEFAULT_UNIT = 1
DEFAULT_BAUD = 115200  # RTU 8N1

ANGLE_COUNTS_PER_DEG = 10_000  # 1 count = 1e-4 degree (0.36 arcsec)
SPEED_COUNTS_PER_DEG_S = 1_000  # 1 count = 1e-3 degree/s
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1


class Holding(IntEnum):
    """Holding registers (read/write): first register of each field."""

    TARGET_MAIN = 0  # int32, 1e-4 deg
    TARGET_AUX = 2  # int32, 1e-4 deg
    SPEED_MAIN = 4  # int32, 1e-3 deg/s
    SPEED_AUX = 6  # int32, 1e-3 deg/s
    COMMAND = 8  # uint16, write a Command; reads back the last accepted one
    SEQUENCE = 9  # uint16, incremented by the controller for every accepted command


HOLDING_COUNT = 10


class Input(IntEnum):
    """Input registers (read-only): first register of each field."""

    POSITION_MAIN = 0  # int32, 1e-4 deg, encoder reading
    POSITION_AUX = 2  # int32, 1e-4 deg, encoder reading
    STATUS = 4  # StatusBit flags
    FAULT_CODE = 5  # FaultCode
    MODEL_ID = 6  # uint16
    FIRMWARE = 7  # uint16, major*256 + minor


INPUT_COUNT = 8
MOTION_INPUT_COUNT = 6  # positions, status and fault code: what one poll reads


class Coil(IntEnum):
    LASER = 0  # 1 = laser on
    EMERGENCY_STOP = 1  # write 1 to latch; only Command.RESET_FAULT clears it


COIL_COUNT = 2


class StatusBit(IntFlag):
    HOMED = 1 << 0
    MAIN_MOVING = 1 << 1
    AUX_MOVING = 1 << 2
    IN_POSITION = 1 << 3  # both axes settled at their targets
    FAULT = 1 << 4
    MAIN_AT_LIMIT = 1 << 5
    AUX_AT_LIMIT = 1 << 6
    ESTOP_LATCHED = 1 << 7


class FaultCode(IntEnum):
    NONE = 0
    FOLLOWING_ERROR = 1
    SOFT_LIMIT = 2
    EMERGENCY_STOP = 3
    DRIVE_FAULT = 4
    NOT_HOMED = 5


FAULT_TEXTS: dict[int, str] = {
    FaultCode.NONE: "none",
    FaultCode.FOLLOWING_ERROR: "following error",
    FaultCode.SOFT_LIMIT: "soft limit",
    FaultCode.EMERGENCY_STOP: "emergency stop",
    FaultCode.DRIVE_FAULT: "drive fault",
    FaultCode.NOT_HOMED: "not homed",
}


def fault_text(code: int) -> str:
    """The controller's text for a fault code (an unknown code says so, with its number)."""
    return FAULT_TEXTS.get(code, f"unknown fault {code}")


class Command(IntEnum):
    MOVE = 1  # move both axes to the target registers at the speed registers
    HOME = 2
    STOP = 3  # decelerate
    RESET_FAULT = 4  # clears a fault and the emergency-stop latch


MODEL_902E = 0x0902  # a real 902E-class table
MODEL_SIMULATOR = 0x5153  # simulators/turntable_model.py
SIMULATOR_MODEL_ID = MODEL_SIMULATOR  # the same, under the name simulators/station.py uses
MODEL_NAMES: dict[int, str] = {MODEL_902E: "902E-class turntable", MODEL_SIMULATOR: "turntable simulator"}


def model_name(model_id: int) -> str:
    return MODEL_NAMES.get(model_id, f"unknown model 0x{model_id:04X}")


def firmware_text(firmware: int) -> str:
    """``major.minor`` of a firmware register (major*256 + minor)."""
    return f"{firmware >> 8}.{firmware & 0xFF}"


# --- int32 over two registers, high word first, signed --------------------------------------

def int32_to_registers(value: int) -> list[int]:
    if not INT32_MIN <= value <= INT32_MAX:
        raise ValueError(f"{value} does not fit a signed 32-bit register pair")
    raw = value & 0xFFFF_FFFF
    return [raw >> 16, raw & 0xFFFF]


def registers_to_int32(registers: Sequence[int]) -> int:
    if len(registers) != 2 or not all(0 <= r <= 0xFFFF for r in registers):
        raise ValueError(f"an int32 is two 16-bit registers, got {list(registers)!r}")
    raw = (registers[0] << 16) | registers[1]
    return raw - (1 << 32) if raw & 0x8000_0000 else raw


def _to_counts(value: float, per_unit: int, what: str) -> int:
    if not math.isfinite(value):
        raise ValueError(f"{what} {value!r} is not a finite number")
    counts = round(value * per_unit)
    if not INT32_MIN <= counts <= INT32_MAX:
        raise ValueError(f"{what} {value!r} is out of the register's range")
    return counts


def encode_angle(deg: float) -> list[int]:
    """Degrees -> two registers of 1e-4 degree (rounded to the nearest count)."""
    return int32_to_registers(_to_counts(deg, ANGLE_COUNTS_PER_DEG, "angle"))


def decode_angle(registers: Sequence[int]) -> float:
    return registers_to_int32(registers) / ANGLE_COUNTS_PER_DEG


def encode_speed(deg_s: float) -> list[int]:
    """Degrees/s -> two registers of 1e-3 degree/s."""
    return int32_to_registers(_to_counts(deg_s, SPEED_COUNTS_PER_DEG_S, "speed"))


def decode_speed(registers: Sequence[int]) -> float:
    return registers_to_int32(registers) / SPEED_COUNTS_PER_DEG_S


def encode_motion_setpoint(main_deg: float, aux_deg: float, speed_main_deg_s: float,
                           speed_aux_deg_s: float) -> list[int]:
    """Holding registers 0-7: targets then speeds."""
    return [*encode_angle(main_deg), *encode_angle(aux_deg),
            *encode_speed(speed_main_deg_s), *encode_speed(speed_aux_deg_s)]


@dataclass(frozen=True)
class InputImage:
    """The input registers, decoded (a prefix read decodes to None for the fields it lacks)."""

    position_main_deg: float
    position_aux_deg: float
    status: StatusBit
    fault_code: int
    model_id: int | None = None
    firmware: int | None = None

    def to_registers(self) -> list[int]:
        regs = [*encode_angle(self.position_main_deg), *encode_angle(self.position_aux_deg),
                int(self.status) & 0xFFFF, self.fault_code & 0xFFFF]
        if self.model_id is not None:
            regs += [self.model_id & 0xFFFF, (self.firmware or 0) & 0xFFFF]
        return regs


def decode_inputs(registers: Sequence[int]) -> InputImage:
    """Decode input registers 0-5 (a motion poll) or 0-7 (everything)."""
    if len(registers) not in (MOTION_INPUT_COUNT, INPUT_COUNT):
        raise ValueError(f"expected {MOTION_INPUT_COUNT} or {INPUT_COUNT} input registers, got {len(registers)}")
    full = len(registers) == INPUT_COUNT
    return InputImage(
        position_main_deg=decode_angle(registers[0:2]),
        position_aux_deg=decode_angle(registers[2:4]),
        status=StatusBit(registers[Input.STATUS] & 0xFF),
        fault_code=registers[Input.FAULT_CODE],
        model_id=registers[Input.MODEL_ID] if full else None,
        firmware=registers[Input.FIRMWARE] if full else None,
    )
