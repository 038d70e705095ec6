"""Accelerometer line protocols as data (``drivers/profiles/accelerometer/NAME.toml``).

A dialect says what to send (command strings, ``{n}`` for the averaging count), what comes back
(one regular expression per reply, with named groups: ``vendor``/``model``/``serial``/``firmware``
for the identity, ``x``/``y``/``z`` for a measurement, ``reason`` for a refusal), in which unit the
device reports (``m/s2``, ``g``, ``mg``), how the device's axes map onto the sensor axes of
drivers/accelerometer.py (``x = "-y"``: the sensor's x is minus the device's y), and the line
ending. The project's own dialect (HARDWARE.md) is ``mfns``.

Each reply also has a ``format`` (Python format string): the device's own way of writing it, used
by the simulator and checked here against the pattern, so a dialect whose pattern would refuse
its own device's answers is refused when loaded. Unknown keys are refused naming the key.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from drivers.errors import validation_message

DIALECT_DIR = Path(__file__).resolve().parent / "profiles" / "accelerometer"
DEFAULT_DIALECT = "mfns"
G0 = 9.80665  # standard gravity, m/s^2 (the driver's too)
UNITS = {"m/s2": 1.0, "g": G0, "mg": G0 / 1000.0}
AxisSource = Literal["+x", "-x", "+y", "-y", "+z", "-z"]


class DialectError(ValueError):
    """An invalid or unknown accelerometer dialect; the message names the file and the key."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Reply(_Strict):
    pattern: str
    format: str

    @field_validator("pattern")
    @classmethod
    def _compiles(cls, value: str) -> str:
        try:
            re.compile(value)
        except re.error as exc:
            raise ValueError(f"not a regular expression: {exc}") from None
        return value

    def match(self, text: str) -> re.Match[str] | None:
        return re.fullmatch(self.pattern, text)


class Commands(_Strict):
    identify: Annotated[str, Field(min_length=1)]
    measure: Annotated[str, Field(min_length=1)]
    averaging: Annotated[str, Field(min_length=1)]
    """With ``{n}`` where the count goes, e.g. ``AVG {n}``."""


class Replies(_Strict):
    identify: Reply
    measure: Reply
    ok: Reply
    error: Reply


class Axes(_Strict):
    """Sensor axis = sign and device axis (the device may be mounted turned or flipped)."""

    x: AxisSource = "+x"
    y: AxisSource = "+y"
    z: AxisSource = "+z"

    @model_validator(mode="after")
    def _a_permutation(self) -> Axes:
        used = [self.x[1], self.y[1], self.z[1]]
        if sorted(used) != ["x", "y", "z"]:
            raise ValueError(f"each device axis once: x = {self.x!r}, y = {self.y!r}, z = {self.z!r}")
        return self


class AccelerometerDialect(_Strict):
    name: str
    description: str = ""
    line_ending: Literal["\n", "\r\n", "\r"] = "\n"
    commands: Commands
    replies: Replies
    unit: Literal["m/s2", "g", "mg"] = "m/s2"
    axes: Axes = Field(default_factory=Axes)
    averaging_range: tuple[Annotated[int, Field(ge=1)], Annotated[int, Field(ge=1)]] = (1, 1000)
    noise_density_ug: Annotated[float, Field(gt=0)] = 20.0
    """The datasheet's noise density, micro-g per sqrt(Hz): the commissioning check's spec."""
    sample_rate_hz: Annotated[float, Field(gt=0)] = 1000.0

    @model_validator(mode="after")
    def _consistent(self) -> AccelerometerDialect:
        if "{n}" not in self.commands.averaging:
            raise ValueError("commands.averaging: must contain {n} where the count goes")
        lo, hi = self.averaging_range
        if not lo <= hi:
            raise ValueError(f"averaging_range: {lo} > {hi}")
        groups = {"identify": {"vendor", "model", "serial", "firmware"}, "measure": {"x", "y", "z"}, "ok": set(),
                  "error": {"reason"}}
        samples = {"identify": dict(vendor="Vendor", model="M-1", serial="SN1", firmware="1.0"),
                   "measure": dict(x=-0.0123456, y=0.5, z=9.80665 / UNITS[self.unit]), "ok": {},
                   "error": dict(reason="bad command")}
        for kind, needed in groups.items():
            reply: Reply = getattr(self.replies, kind)
            have = set(re.compile(reply.pattern).groupindex)
            if needed - have:
                raise ValueError(f"replies.{kind}.pattern: needs the named group(s) {', '.join(sorted(needed - have))}")
            try:
                text = reply.format.format(**samples[kind])
            except (KeyError, IndexError, ValueError) as exc:
                raise ValueError(f"replies.{kind}.format: cannot be filled: {exc}") from None
            if not reply.match(text):
                raise ValueError(f"replies.{kind}.format: its own answer {text!r} does not match the pattern")
        # the driver tells answers apart by their shape: no reply may match another's pattern
        for kind in groups:
            text = getattr(self.replies, kind).format.format(**samples[kind])
            for other in groups:
                if other != kind and getattr(self.replies, other).match(text):
                    raise ValueError(f"replies.{other}.pattern: also matches the {kind} answer {text!r}")
        return self

    # --- what the driver and the simulator need ----------------------------------------------

    def averaging_command(self, n: int) -> str:
        return self.commands.averaging.replace("{n}", str(n))

    def averaging_count(self, command: str) -> int | None:
        """The count of an averaging command (the simulator's parse), or None if it is not one."""
        prefix, _, suffix = self.commands.averaging.partition("{n}")
        if command.startswith(prefix) and command.endswith(suffix):
            middle = command[len(prefix):len(command) - len(suffix) if suffix else None]
            return int(middle) if middle.isdigit() else None
        return None

    def to_sensor(self, device: tuple[float, float, float]) -> tuple[float, float, float]:
        """Device axes in the device's unit -> sensor axes in m/s^2."""
        k = UNITS[self.unit]
        value = dict(zip("xyz", device))
        return tuple(k * (-1.0 if s[0] == "-" else 1.0) * value[s[1]]  # type: ignore[return-value]
                     for s in (self.axes.x, self.axes.y, self.axes.z))

    def to_device(self, sensor: tuple[float, float, float]) -> tuple[float, float, float]:
        """Sensor axes in m/s^2 -> device axes in the device's unit (the simulator's side)."""
        k = UNITS[self.unit]
        out = {}
        for value, s in zip(sensor, (self.axes.x, self.axes.y, self.axes.z)):
            out[s[1]] = (-1.0 if s[0] == "-" else 1.0) * value / k
        return out["x"], out["y"], out["z"]


def dialect_names() -> list[str]:
    return sorted(p.stem for p in DIALECT_DIR.glob("*.toml"))


def parse_dialect(data: dict, source: str = "dialect") -> AccelerometerDialect:
    try:
        return AccelerometerDialect.model_validate(data)
    except ValidationError as exc:
        raise DialectError(validation_message(exc, source)) from None


def load_dialect(name_or_path: str | Path | AccelerometerDialect | None = None) -> AccelerometerDialect:
    """A shipped dialect by name (``mfns``, ...) or a TOML file by path."""
    if isinstance(name_or_path, AccelerometerDialect):
        return name_or_path
    text = str(name_or_path or DEFAULT_DIALECT)
    path = Path(text) if text.endswith(".toml") or "/" in text else DIALECT_DIR / f"{text}.toml"
    if not path.exists():
        raise DialectError(f"accelerometer.dialect: no dialect {text!r}; shipped: {', '.join(dialect_names())} "
                           "(or give a path to a .toml file)")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise DialectError(f"{path}: not a readable TOML file: {exc}") from None
    return parse_dialect(data, str(path))


__all__ = ["AccelerometerDialect", "DialectError", "load_dialect", "parse_dialect", "dialect_names", "DIALECT_DIR",
           "DEFAULT_DIALECT", "UNITS"]
