"""Turntable profiles: a Modbus turntable controller's register map as data (``drivers/profiles/NAME.toml``).

A profile says, per quantity (targets, speeds, positions, status, fault code, commands, identity,
laser, emergency stop), which Modbus table holds it (``holding``, ``input``, ``coil``, ``discrete``),
at which 0-based address, as which type (``int16``/``uint16``/``int32``/``uint32``/``float32``), in
which word and byte order, with which scale and unit; how commands are given (a command register
with codes, a command register per axis, or coils; or writing the targets starts the move); what
each status bit means; joint or per-axis homing; the controller's limits. The project's own map
(HARDWARE.md) is the profile ``mfns``.

The driver (drivers/turntable.py) and the simulator (simulators/turntable_server.py) both speak
whatever profile they are given, through the codecs here. Types are converted by pymodbus's own
``ModbusClientMixin.convert_from_registers`` / ``convert_to_registers``; a byte order of
``little`` swaps the two bytes of every register first.

Physical values: angles in degrees, speeds in degree/s. ``raw * scale`` is the value in ``unit``
(angles: ``deg``, ``arcsec``, ``mdeg``, ``rad``; speeds: ``deg/s``, ``rpm``, ``rad/s``), so an int32
of encoder counts at 2**20 counts per turn is ``scale = 0.000343322753906``, ``unit = "deg"``.

Unknown keys and impossible combinations are refused by ``load_profile`` with a ProfileError that
names the file and the key.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from pymodbus.client.mixin import ModbusClientMixin

from drivers.errors import validation_message
from drivers.turntable_protocol import FaultCode, StatusBit

PROFILE_DIR = Path(__file__).resolve().parent / "profiles"
DEFAULT_PROFILE = "mfns"

Table = Literal["holding", "input", "coil", "discrete"]
ValueType = Literal["int16", "uint16", "int32", "uint32", "float32"]
Order = Literal["big", "little"]
REGISTER_TABLES = ("holding", "input")
BIT_TABLES = ("coil", "discrete")

_DT = ModbusClientMixin.DATATYPE
_DATATYPES = {"int16": _DT.INT16, "uint16": _DT.UINT16, "int32": _DT.INT32, "uint32": _DT.UINT32,
              "float32": _DT.FLOAT32}
_INT_RANGES = {"int16": (-(2**15), 2**15 - 1), "uint16": (0, 2**16 - 1), "int32": (-(2**31), 2**31 - 1),
               "uint32": (0, 2**32 - 1)}
ANGLE_UNITS = {"deg": 1.0, "mdeg": 1e-3, "arcsec": 1.0 / 3600.0, "rad": 180.0 / math.pi}
SPEED_UNITS = {"deg/s": 1.0, "rpm": 6.0, "rad/s": 180.0 / math.pi, "arcsec/s": 1.0 / 3600.0}

ACTIONS = ("move", "home", "stop", "reset_fault")
STATUS_FLAGS = {"homed": StatusBit.HOMED, "main_moving": StatusBit.MAIN_MOVING, "aux_moving": StatusBit.AUX_MOVING,
                "in_position": StatusBit.IN_POSITION, "fault": StatusBit.FAULT,
                "main_at_limit": StatusBit.MAIN_AT_LIMIT, "aux_at_limit": StatusBit.AUX_AT_LIMIT,
                "estop_latched": StatusBit.ESTOP_LATCHED}


class ProfileError(ValueError):
    """An invalid or unknown turntable profile; the message names the file and the key."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


class FieldSpec(_Strict):
    """Where and how one quantity lives on the wire."""

    table: Table
    address: Annotated[int, Field(ge=0, le=65535)]
    type: ValueType = "uint16"
    word_order: Order = "big"
    """Of a 32-bit value's two registers: ``big`` = high word first."""
    byte_order: Order = "big"
    """Within each register: ``little`` = the controller swaps the two bytes."""
    scale: Annotated[float, Field(gt=0)] = 1.0
    unit: str = ""

    @model_validator(mode="after")
    def _consistent(self) -> FieldSpec:
        if self.table in BIT_TABLES and (self.type != "uint16" or self.scale != 1.0 or self.unit):
            raise ValueError(f"a {self.table} is one bit: type, scale and unit do not apply")
        if self.type in ("int16", "uint16") and self.word_order != "big":
            raise ValueError("word_order applies to 32-bit types only")
        return self

    @property
    def bit(self) -> bool:
        return self.table in BIT_TABLES

    @property
    def count(self) -> int:
        """Registers (or bits) this field spans."""
        return 1 if self.bit else _DATATYPES[self.type].value[1]

    @property
    def span(self) -> range:
        return range(self.address, self.address + self.count)

    def _unit_factor(self) -> float:
        return ANGLE_UNITS.get(self.unit) or SPEED_UNITS.get(self.unit) or 1.0

    def _swap(self, registers: Iterable[int]) -> list[int]:
        regs = [int(r) & 0xFFFF for r in registers]
        return [((r & 0xFF) << 8) | (r >> 8) for r in regs] if self.byte_order == "little" else regs

    def decode_raw(self, registers: Sequence[int]) -> int | float:
        """The raw number the registers hold (before scale and unit)."""
        if len(registers) != self.count:
            raise ValueError(f"{self.type} is {self.count} register(s), got {len(registers)}")
        return ModbusClientMixin.convert_from_registers(self._swap(registers), _DATATYPES[self.type],
                                                        word_order=self.word_order)  # type: ignore[return-value]

    def encode_raw(self, raw: int | float) -> list[int]:
        if self.type != "float32":
            lo, hi = _INT_RANGES[self.type]
            if not (isinstance(raw, int) and lo <= raw <= hi):
                raise ValueError(f"{raw!r} does not fit {self.type}")
        return self._swap(ModbusClientMixin.convert_to_registers(raw, _DATATYPES[self.type],
                                                                 word_order=self.word_order))

    def _counts_per_unit(self) -> int | None:
        """1/scale when it is a whole number (1e-4 -> 10000): then dividing by it is exact in decimal."""
        inverse = 1.0 / self.scale
        whole = round(inverse)
        return whole if whole >= 1 and abs(inverse - whole) <= 1e-9 * inverse else None

    def decode(self, registers: Sequence[int]) -> float:
        """Registers -> physical value (degrees or degree/s for angle and speed fields)."""
        raw = float(self.decode_raw(registers))
        per = self._counts_per_unit()
        value = raw / per if per is not None else raw * self.scale
        factor = self._unit_factor()
        return value if factor == 1.0 else value * factor

    def encode(self, value: float) -> list[int]:
        """Physical value -> registers (integers rounded to the nearest count); ValueError if it does not fit."""
        if not math.isfinite(value):
            raise ValueError(f"{value!r} is not a finite number")
        factor = self._unit_factor()
        in_unit = value if factor == 1.0 else value / factor
        per = self._counts_per_unit()
        raw = in_unit * per if per is not None else in_unit / self.scale
        if self.type == "float32":
            return self.encode_raw(raw)
        return self.encode_raw(round(raw))

    @property
    def resolution(self) -> float:
        """One count, in degrees (or degree/s); 0 for float32 (resolution depends on the value)."""
        return 0.0 if self.type == "float32" else self.scale * self._unit_factor()


class Fields(_Strict):
    target_main: FieldSpec
    target_aux: FieldSpec
    speed_main: FieldSpec
    speed_aux: FieldSpec
    position_main: FieldSpec
    position_aux: FieldSpec
    status: FieldSpec
    """A register whose bits are ``[status]``'s, or the first coil/discrete input (bit n at address + n)."""
    fault_code: FieldSpec
    model_id: FieldSpec
    firmware: FieldSpec
    laser: FieldSpec
    estop: FieldSpec | None = None
    """Write 1 to latch the controller's emergency stop (a coil or a register)."""
    command: FieldSpec | None = None
    command_main: FieldSpec | None = None
    command_aux: FieldSpec | None = None
    sequence: FieldSpec | None = None
    """Incremented by the controller for every accepted command: the driver checks acceptance by it."""

    def items(self) -> list[tuple[str, FieldSpec]]:
        return [(name, getattr(self, name)) for name in type(self).model_fields if getattr(self, name) is not None]


class Commands(_Strict):
    scheme: Literal["register", "register_per_axis", "coils"] = "register"
    """``register``: one command register takes codes; ``register_per_axis``: command_main and
    command_aux each take codes for their axis; ``coils``: writing 1 to a coil triggers an action."""
    move: Literal["command", "target_write"] = "command"
    """``target_write``: writing the target registers starts the move (no move command)."""
    codes: dict[str, Annotated[int, Field(ge=0, le=65535)]] = Field(default_factory=dict)
    """Register schemes: action -> code (move, home, stop, reset_fault; home_main/home_aux for per-axis homing
    through one register)."""
    coils: dict[str, Annotated[int, Field(ge=0, le=65535)]] = Field(default_factory=dict)
    """Coil scheme: action -> coil address (home_main/home_aux for per-axis homing)."""


class StatusBits(_Strict):
    homed: Annotated[int, Field(ge=0, le=15)] | None = None
    homed_main: Annotated[int, Field(ge=0, le=15)] | None = None
    homed_aux: Annotated[int, Field(ge=0, le=15)] | None = None
    main_moving: Annotated[int, Field(ge=0, le=15)]
    aux_moving: Annotated[int, Field(ge=0, le=15)]
    in_position: Annotated[int, Field(ge=0, le=15)]
    fault: Annotated[int, Field(ge=0, le=15)]
    main_at_limit: Annotated[int, Field(ge=0, le=15)] | None = None
    aux_at_limit: Annotated[int, Field(ge=0, le=15)] | None = None
    estop_latched: Annotated[int, Field(ge=0, le=15)] | None = None

    @model_validator(mode="after")
    def _homed_one_way(self) -> StatusBits:
        per_axis = (self.homed_main is not None, self.homed_aux is not None)
        if self.homed is None and per_axis != (True, True):
            raise ValueError("give homed, or both homed_main and homed_aux")
        if self.homed is not None and any(per_axis):
            raise ValueError("give homed or homed_main/homed_aux, not both")
        used = [(k, v) for k, v in self.model_dump().items() if v is not None]
        seen: dict[int, str] = {}
        for name, bit in used:
            if bit in seen:
                raise ValueError(f"{name} and {seen[bit]} are both bit {bit}")
            seen[bit] = name
        return self

    def named_bits(self) -> dict[str, int]:
        return {k: v for k, v in self.model_dump().items() if v is not None}


class FaultCodes(_Strict):
    """The controller's fault code for each kind of fault the driver must tell apart (0 = none unless given)."""

    none: int = 0
    following_error: int | None = None
    soft_limit: int | None = None
    emergency_stop: int | None = None
    drive_fault: int | None = None
    not_homed: int | None = None

    @model_validator(mode="after")
    def _distinct(self) -> FaultCodes:
        used = {k: v for k, v in self.model_dump().items() if v is not None}
        if len(set(used.values())) != len(used):
            raise ValueError(f"two kinds share a code: {used}")
        return self


class Identity(_Strict):
    model_ids: Annotated[list[Annotated[int, Field(ge=0, le=0xFFFF_FFFF)]], Field(min_length=1)]
    """Model ids this profile is written for (the first is what the simulator answers)."""
    vendor: str = ""
    firmware_format: Literal["major_minor_bytes", "major_minor_hundreds"] = "major_minor_bytes"
    """``major_minor_bytes``: major*256 + minor; ``major_minor_hundreds``: major*100 + minor."""


class Limits(_Strict):
    """The controller's own limits (the station file's must lie within them)."""

    main_deg: tuple[float, float] = (-360.0, 360.0)
    aux_deg: tuple[float, float] = (-95.0, 95.0)
    max_speed_deg_s: Annotated[float, Field(gt=0)] = 20.0


class TurntableProfile(_Strict):
    name: str
    description: str = ""
    fields: Fields
    commands: Commands = Field(default_factory=Commands)
    status: StatusBits
    faults: FaultCodes = Field(default_factory=FaultCodes)
    homing: Literal["joint", "per_axis"] = "joint"
    identity: Identity
    limits: Limits = Field(default_factory=Limits)

    @model_validator(mode="after")
    def _combinations(self) -> TurntableProfile:
        f, c = self.fields, self.commands
        for name in ("target_main", "target_aux", "speed_main", "speed_aux", "command", "command_main",
                     "command_aux"):
            spec = getattr(f, name)
            if spec is not None and spec.table != "holding":
                raise ValueError(f"fields.{name}: must be a holding register (it is written), not {spec.table}")
        for name in ("position_main", "position_aux", "fault_code", "model_id", "firmware", "sequence"):
            spec = getattr(f, name)
            if spec is not None and spec.bit:
                raise ValueError(f"fields.{name}: a number needs a register (holding or input), not a {spec.table}")
        for name in ("laser", "estop"):
            spec = getattr(f, name)
            if spec is not None and spec.table in ("input", "discrete"):
                raise ValueError(f"fields.{name}: is written, so a coil or a holding register, not {spec.table}")
        for name in ("target_main", "target_aux", "position_main", "position_aux"):
            if getattr(f, name).unit not in ANGLE_UNITS:
                raise ValueError(f"fields.{name}.unit: an angle unit ({', '.join(ANGLE_UNITS)}), "
                                 f"not {getattr(f, name).unit!r}")
        for name in ("speed_main", "speed_aux"):
            if getattr(f, name).unit not in SPEED_UNITS:
                raise ValueError(f"fields.{name}.unit: a speed unit ({', '.join(SPEED_UNITS)}), "
                                 f"not {getattr(f, name).unit!r}")
        for name in ("status", "fault_code", "model_id", "firmware", "command", "command_main", "command_aux",
                     "sequence", "laser", "estop"):
            spec = getattr(f, name)
            if spec is not None and (spec.unit or spec.scale != 1.0 or spec.type == "float32"):
                raise ValueError(f"fields.{name}: a code or count, so an integer type without scale or unit")
        if f.status.table in REGISTER_TABLES and f.status.type not in ("uint16", "int16"):
            raise ValueError("fields.status.type: a status register is 16 bits")
        # no two fields of one table overlap
        spans: dict[str, list[tuple[str, range]]] = {}
        for name, spec in f.items():
            span = spec.span
            if name == "status" and spec.bit:
                span = range(spec.address, spec.address + max(self.status.named_bits().values()) + 1)
            for other, ospan in spans.get(spec.table, []):
                if set(span) & set(ospan):
                    raise ValueError(f"fields.{name}: overlaps fields.{other} in the {spec.table} table")
            spans.setdefault(spec.table, []).append((name, span))
        # the command scheme has what it needs, and nothing that would be ignored
        needed = [a for a in ACTIONS if not (a == "move" and c.move == "target_write")]
        if self.homing == "per_axis":
            needed = [a for a in needed if a != "home"] + ["home_main", "home_aux"]
        if c.scheme == "coils":
            if c.codes:
                raise ValueError("commands.codes: the coils scheme takes commands.coils, not codes")
            table, what = c.coils, "commands.coils"
            for name in ("command", "command_main", "command_aux"):
                if getattr(f, name) is not None:
                    raise ValueError(f"fields.{name}: the coils scheme has no command register")
        else:
            if c.coils:
                raise ValueError(f"commands.coils: the {c.scheme} scheme takes commands.codes, not coils")
            table, what = c.codes, "commands.codes"
            if c.scheme == "register":
                if f.command is None:
                    raise ValueError("fields.command: the register scheme needs a command register")
                if f.command_main is not None or f.command_aux is not None:
                    raise ValueError("fields.command_main: the register scheme has one command register")
            else:
                if f.command_main is None or f.command_aux is None:
                    raise ValueError("fields.command_main: the register_per_axis scheme needs command_main "
                                     "and command_aux")
                if f.command is not None:
                    raise ValueError("fields.command: the register_per_axis scheme has per-axis registers")
                needed = [a.replace("_main", "").replace("_aux", "") for a in needed]
                needed = list(dict.fromkeys(needed))
        missing = [a for a in needed if a not in table]
        if missing:
            raise ValueError(f"{what}.{missing[0]}: missing (this scheme needs {', '.join(needed)})")
        extra = [a for a in table if a not in needed]
        if extra:
            raise ValueError(f"{what}.{extra[0]}: not an action of this profile (it needs {', '.join(needed)})")
        if c.scheme != "coils" and len(set(table.values())) != len(table):
            raise ValueError(f"{what}: two actions share a code")
        if c.scheme == "coils":
            for action, address in c.coils.items():
                for name, spec in f.items():
                    if spec.table == "coil" and address in spec.span:
                        raise ValueError(f"commands.coils.{action}: coil {address} is fields.{name}")
            if len(set(c.coils.values())) != len(c.coils):
                raise ValueError("commands.coils: two actions share a coil")
        for name in ("main_deg", "aux_deg"):
            lo, hi = getattr(self.limits, name)
            if not lo < hi:
                raise ValueError(f"limits.{name}: the lower limit {lo} must be below the upper {hi}")
        for axis in ("main", "aux"):
            lo, hi = getattr(self.limits, f"{axis}_deg")
            for name in (f"target_{axis}", f"position_{axis}"):
                spec = getattr(f, name)
                for value in (lo, hi):
                    try:
                        spec.encode(value)
                    except ValueError:
                        raise ValueError(f"fields.{name}: the limit {value:g} deg does not fit {spec.type} at "
                                         f"scale {spec.scale:g} {spec.unit}") from None
        for name in ("speed_main", "speed_aux"):
            try:
                getattr(f, name).encode(self.limits.max_speed_deg_s)
            except ValueError:
                raise ValueError(f"fields.{name}: limits.max_speed_deg_s does not fit its type") from None
        return self

    # --- what the driver and the simulator need ----------------------------------------------

    def field(self, name: str) -> FieldSpec:
        spec = getattr(self.fields, name)
        if spec is None:
            raise KeyError(f"profile {self.name} has no field {name}")
        return spec

    def fault_kind(self, code: int) -> FaultCode | None:
        """The project's FaultCode for the controller's code (None: a code the profile does not name)."""
        for kind, value in self.faults.model_dump().items():
            if value is not None and value == code:
                return FaultCode[kind.upper()]
        return None

    def fault_code_of(self, kind: FaultCode) -> int:
        """The controller's code for a kind of fault (the simulator writes it); unnamed kinds: drive fault's,
        else 0xFF."""
        value = getattr(self.faults, kind.name.lower())
        if value is None:
            value = self.faults.drive_fault if self.faults.drive_fault is not None else 0xFF
        return value

    def decode_status(self, word: int) -> StatusBit:
        """The controller's status bits -> the project's StatusBit flags."""
        named = self.status.named_bits()
        bits = StatusBit(0)
        for name, bit in named.items():
            if name in STATUS_FLAGS and word >> bit & 1:
                bits |= STATUS_FLAGS[name]
        if "homed_main" in named and word >> named["homed_main"] & 1 and word >> named["homed_aux"] & 1:
            bits |= StatusBit.HOMED
        return bits

    def encode_status(self, bits: StatusBit, homed_axes: Iterable[str] = ()) -> int:
        """The project's flags -> the controller's status word (per-axis homed bits from ``homed_axes``)."""
        named = self.status.named_bits()
        word = 0
        for name, bit in named.items():
            if name in STATUS_FLAGS and STATUS_FLAGS[name] in bits:
                word |= 1 << bit
        axes = set(homed_axes) | ({"main", "aux"} if StatusBit.HOMED in bits else set())
        for axis in axes:
            if f"homed_{axis}" in named:
                word |= 1 << named[f"homed_{axis}"]
        return word

    @property
    def status_bit_count(self) -> int:
        """For a status in coils/discrete inputs: how many consecutive bits to read."""
        return max(self.status.named_bits().values()) + 1

    def firmware_text(self, firmware: int) -> str:
        if self.identity.firmware_format == "major_minor_hundreds":
            return f"{firmware // 100}.{firmware % 100}"
        return f"{firmware >> 8}.{firmware & 0xFF}"

    def firmware_number(self, major: int, minor: int) -> int:
        if self.identity.firmware_format == "major_minor_hundreds":
            return major * 100 + minor
        return major * 256 + minor


def read_plan(profile: TurntableProfile, names: Sequence[str], *, max_gap: int = 8) -> list[tuple[str, int, int]]:
    """Reads (table, address, count) that cover the named fields, neighbours merged within ``max_gap``."""
    by_table: dict[str, list[range]] = {}
    for name in names:
        spec = profile.field(name)
        span = spec.span
        if name == "status" and spec.bit:
            span = range(spec.address, spec.address + profile.status_bit_count)
        by_table.setdefault(spec.table, []).append(span)
    plan = []
    for table, spans in by_table.items():
        spans.sort(key=lambda r: r.start)
        start, stop = spans[0].start, spans[0].stop
        for s in spans[1:]:
            if s.start <= stop + max_gap:
                stop = max(stop, s.stop)
            else:
                plan.append((table, start, stop - start))
                start, stop = s.start, s.stop
        plan.append((table, start, stop - start))
    return plan


@dataclass(frozen=True)
class WriteChunk:
    """One write request: consecutive holding registers starting at ``address``."""

    address: int
    values: list[int]
    names: tuple[str, ...]


def write_plan(profile: TurntableProfile, values: dict[str, list[int]]) -> list[WriteChunk]:
    """Group encoded holding-register fields into as few writes as contiguity allows; chunks holding a target
    go last (with ``move = "target_write"`` writing the target starts the move, so speeds go first)."""
    items = sorted(((profile.field(n).address, n, regs) for n, regs in values.items()), key=lambda t: t[0])
    chunks: list[WriteChunk] = []
    for address, name, regs in items:
        if chunks and chunks[-1].address + len(chunks[-1].values) == address:
            last = chunks[-1]
            chunks[-1] = WriteChunk(last.address, last.values + list(regs), last.names + (name,))
        else:
            chunks.append(WriteChunk(address, list(regs), (name,)))
    return sorted(chunks, key=lambda ch: any(n.startswith("target_") for n in ch.names))


def profile_names() -> list[str]:
    """The profiles shipped in drivers/profiles/."""
    return sorted(p.stem for p in PROFILE_DIR.glob("*.toml"))


def _locate(name_or_path: str | Path, base_dir: Path | None) -> Path:
    text = str(name_or_path)
    if text.endswith(".toml") or "/" in text:
        p = Path(text)
        if not p.is_absolute() and base_dir is not None:
            p = base_dir / p
        return p
    p = PROFILE_DIR / f"{text}.toml"
    if not p.exists():
        raise ProfileError(f"turntable.profile: no profile {text!r}; shipped: {', '.join(profile_names())} "
                           "(or give a path to a .toml file)")
    return p


def parse_profile(data: dict, source: str = "profile") -> TurntableProfile:
    try:
        return TurntableProfile.model_validate(data)
    except ValidationError as exc:
        raise ProfileError(validation_message(exc, source)) from None


_CACHE: dict[tuple[Path, float], TurntableProfile] = {}


def load_profile(name_or_path: str | Path | TurntableProfile | None = None, *,
                 base_dir: Path | None = None) -> TurntableProfile:
    """A shipped profile by name (``mfns``, ...), or a TOML file by path (relative to ``base_dir``)."""
    if isinstance(name_or_path, TurntableProfile):
        return name_or_path
    path = _locate(name_or_path or DEFAULT_PROFILE, base_dir)
    try:
        key = (path.resolve(), path.stat().st_mtime)
    except FileNotFoundError:
        raise ProfileError(f"{path}: no such turntable profile") from None
    if key in _CACHE:
        return _CACHE[key]
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ProfileError(f"{path}: not a readable TOML file: {exc}") from None
    profile = parse_profile(data, str(path))
    _CACHE[key] = profile
    return profile


__all__ = ["TurntableProfile", "FieldSpec", "ProfileError", "load_profile", "parse_profile", "profile_names",
           "read_plan", "write_plan", "WriteChunk", "PROFILE_DIR", "DEFAULT_PROFILE"]
