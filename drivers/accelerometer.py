"""Accelerometer driver: the levelling sensor of the paper's Appendix A.3 Step 1 (f_tz = f_wz).

The sensor is placed on the turntable's mounting surface, then on the back of the board; the
board is adjusted until both read the same tilt. Wire protocol (../shared/design/HARDWARE.md):
ASCII over a serial line, 115200 8N1, every line ends with "\\n".

    *IDN?    -> vendor,model,serial,firmware
    MEAS?    -> ax,ay,az          specific force, m/s^2, sensor axes, 6 decimals
    AVG n    -> OK                average n internal samples per MEAS? (1..1000)
    other    -> ERR <reason>

That is the dialect ``mfns``; another device's line protocol (its command strings, reply patterns,
unit, axis signs and line ending) is a dialect file in drivers/profiles/accelerometer/
(drivers/accelerometer_dialect.py), given as ``dialect=`` (the station file's
``accelerometer.dialect``). Whatever the dialect, the driver returns specific force in m/s^2 in
the sensor axes below.

Conventions
-----------
* Specific force, not gravity: a resting accelerometer measures f = -g_vector, i.e. +9.81 m/s^2
  along the axis that points *up*. Lying flat with its z axis up it reads (0, 0, +g).
* Tilt (see :func:`tilt`): ``about_x = atan2(ay, az)``, ``about_y = atan2(-ax, hypot(ay, az))``,
  degrees. They are the angles of the sensor's attitude relative to a level frame (z up)
  written as ``R = Ry(about_y) @ Rx(about_x)`` (right-handed rotations, yaw irrelevant), so that
  ``f = R.T @ (0, 0, g)``. Positive about_x: the sensor's +Y edge is raised; positive about_y:
  the sensor's +X edge is lowered. For small angles they are the tilts of the surface under the
  sensor about the sensor's X and Y axes.

Robustness: one answer per command, in order, and never a wrong number. Input is flushed before
each command; a line is read against a deadline (a partial line at the deadline is a
ProtocolError, not a value); each answer is parsed strictly against the shape THIS command
expects. A timeout or an unusable answer is retried up to ``retries`` times (each retry is
logged). Because the protocol has no tags, a failed command may still answer late, and a late
``MEAS?`` answer would look exactly like the next ``MEAS?``'s. So after any failure the link is
*dirty*, and before the next command the driver sends a fence: a command whose answer has a
shape none of the possibly-late answers can have (``*IDN?`` when no ``*IDN?`` is outstanding,
else ``MEAS?``), and discards every line until the fence's answer. The device answers in order,
so nothing older can arrive after it. (If answers of both shapes are outstanding, it first waits
for the line to fall quiet for ``timeout_s`` and takes them as lost.) The protocol has no
checksum: corruption that turns one digit into another valid digit cannot be detected here. ``ERR <reason>`` is a deliberate answer: it raises
DeviceFault with the device's reason at once, without a retry (repeating a refused command
would only be refused again).
"""

from __future__ import annotations

import logging
import math
import re
import time
from dataclasses import dataclass
from typing import Literal

import serial

from drivers.accelerometer_dialect import AccelerometerDialect, load_dialect
from drivers.errors import (
    ConnectionLost,
    DeviceError,
    DeviceFault,
    DeviceTimeout,
    IdentityError,
    LimitError,
    ProtocolError,
)
from drivers.urls import parse_device_url

log = logging.getLogger(__name__)

# --- protocol constants (the simulator speaks the same) ---------------------------------------
G0 = 9.80665  # standard gravity, m/s^2
BAUD = 115200
EOL = b"\n"
CMD_IDN = "*IDN?"
CMD_MEAS = "MEAS?"
CMD_AVG = "AVG"
REPLY_OK = "OK"
REPLY_ERR = "ERR"
AVG_MIN, AVG_MAX = 1, 1000
MEAS_DECIMALS = 6
MAX_LINE = 256  # bytes; a longer line is garbage
NORM_MIN, NORM_MAX = 0.5 * G0, 1.5 * G0  # a plausible specific-force norm for a resting sensor, m/s^2
ARCSEC_PER_DEG = 3600.0

_POLL_S = 0.01  # the serial read's own timeout; the real deadline is kept by the driver
_MAX_FENCE_LINES = 64

Kind = Literal["idn", "meas", "ok"]


# --- data ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Identity:
    """The answer to ``*IDN?``."""

    vendor: str
    model: str
    serial: str
    firmware: str


@dataclass(frozen=True)
class SpecificForce:
    """Specific force in the sensor's axes, m/s^2 (+g along the axis pointing up)."""

    ax: float
    ay: float
    az: float

    @property
    def norm(self) -> float:
        return math.sqrt(self.ax**2 + self.ay**2 + self.az**2)


@dataclass(frozen=True)
class Tilt:
    """Tilt of the sensor (and of the surface it rests on) about the sensor's X and Y axes, degrees."""

    about_x_deg: float
    about_y_deg: float


@dataclass(frozen=True)
class TiltDifference:
    """Turntable surface minus board back, about the sensor's X and Y axes (degrees and arcsec)."""

    about_x_deg: float
    about_y_deg: float
    about_x_arcsec: float
    about_y_arcsec: float


# --- pure functions: tilt and parsing ----------------------------------------------------------
def tilt(force: SpecificForce) -> Tilt:
    """The tilt a specific force (sensor axes, m/s^2) shows, in degrees.

    ``about_x = atan2(ay, az)`` and ``about_y = atan2(-ax, hypot(ay, az))``: for a sensor lying
    flat, z up, reading +g on z, both are 0. They are exact for the attitude
    ``R = Ry(about_y) @ Rx(about_x)`` relative to level (f = R.T @ (0, 0, g)), valid for
    |about_x| < 90 deg, and for small angles they are the tilts about the sensor's X and Y axes.
    Positive about_x: the +Y edge is up; positive about_y: the +X edge is down.
    """
    return Tilt(
        about_x_deg=math.degrees(math.atan2(force.ay, force.az)),
        about_y_deg=math.degrees(math.atan2(-force.ax, math.hypot(force.ay, force.az))),
    )


def tilt_difference(surface: Tilt | SpecificForce, board: Tilt | SpecificForce) -> TiltDifference:
    """The levelling figure: tilt on the turntable's mounting surface minus tilt on the board's back.

    The paper's condition f_tz = f_wz is met when both are equal. Compare the tilts rather than
    f_z: f_z = g cos(tilt) changes only to second order. The per-axis difference means "board
    relative to surface" only if the sensor is laid down with the same heading on both.
    """
    a = surface if isinstance(surface, Tilt) else tilt(surface)
    b = board if isinstance(board, Tilt) else tilt(board)
    dx, dy = a.about_x_deg - b.about_x_deg, a.about_y_deg - b.about_y_deg
    return TiltDifference(dx, dy, dx * ARCSEC_PER_DEG, dy * ARCSEC_PER_DEG)


class _BadReply(ValueError):
    """An answer that does not have the shape the command expects."""


MFNS_DIALECT = load_dialect("mfns")


def parse_meas_reply(text: str, dialect: AccelerometerDialect = MFNS_DIALECT) -> SpecificForce:
    """A measurement exactly as the dialect's pattern says (mfns: ``ax,ay,az``, three decimals with six
    decimals each), finite, norm 0.5 g..1.5 g once in m/s^2 and sensor axes."""
    match = dialect.replies.measure.match(text)
    if match is None:
        raise _BadReply(f"{text!r} is not a measurement ({dialect.replies.measure.pattern})")
    try:
        device = tuple(float(match.group(k)) for k in "xyz")
    except ValueError:
        raise _BadReply(f"{text!r}: a field is not a number") from None
    if not all(math.isfinite(v) for v in device):
        raise _BadReply(f"{text!r}: a field is not finite")
    ax, ay, az = dialect.to_sensor(device)  # type: ignore[arg-type]
    force = SpecificForce(ax, ay, az)
    if not all(math.isfinite(v) for v in (ax, ay, az)) or not NORM_MIN <= force.norm <= NORM_MAX:
        raise _BadReply(f"implausible specific force, norm {force.norm:.6f} m/s^2 (0.5 g..1.5 g expected)")
    return force


def parse_idn_reply(text: str, dialect: AccelerometerDialect = MFNS_DIALECT) -> Identity:
    """The identity (mfns: ``vendor,model,serial,firmware``): four non-empty fields."""
    match = dialect.replies.identify.match(text)
    fields = [match.group(k).strip() for k in ("vendor", "model", "serial", "firmware")] if match else []
    if not fields or not all(fields):
        raise _BadReply(f"expected an identity ({dialect.replies.identify.pattern}), got {text!r}")
    return Identity(*fields)


def parse_ok_reply(text: str, dialect: AccelerometerDialect = MFNS_DIALECT) -> None:
    if not dialect.replies.ok.match(text):
        raise _BadReply(f"expected {dialect.replies.ok.format!r}, got {text!r}")


_PARSERS = {"idn": parse_idn_reply, "meas": parse_meas_reply, "ok": parse_ok_reply}


def _decode(line: bytes) -> str:
    """A received line (without its "\\n") as text: printable ASCII only."""
    if not all(0x20 <= c <= 0x7E for c in line):
        raise _BadReply(f"non-printable or non-ASCII bytes in {line!r}")
    return line.decode("ascii")


def _device_reason(text: str, dialect: AccelerometerDialect = MFNS_DIALECT) -> str | None:
    """The reason of a refusal (mfns: ``ERR <reason>``), or None if the answer is not one."""
    match = dialect.replies.error.match(text)
    if match is None:
        return None
    return match.group("reason") or ""


# --- the driver ---------------------------------------------------------------------------------
class Accelerometer:
    """One accelerometer on a serial line (synchronous, pyserial).

    ``timeout_s`` is the time allowed for an answer to arrive (for ``MEAS?`` it is extended by
    the averaging time, ``n * sample_period_s``; the worst case, 1000 samples, while the
    averaging is unknown). ``retries`` is how many times a timed-out or unusable exchange is
    repeated before the error is raised. ``sample_period_s`` is the device's internal sample
    period (HARDWARE.md gives none; 1 kHz is assumed, as the simulator).

    Wall time: an answer comes as soon as it arrives; a call that fails takes at most
    ``(retries + 1) * (6 * timeout_s + 2 * averaging time)`` (each attempt: a fence, with its
    quiet-line wait in the worst case, then the command), typically ``(retries + 1) * timeout_s``
    plus a fence per retry.
    """

    def __init__(self, port: str, *, baud: int = BAUD, timeout_s: float = 1.0, retries: int = 2,
                 sample_period_s: float | None = None, dialect: AccelerometerDialect | str | None = None,
                 name: str = "accelerometer") -> None:
        self.dialect = load_dialect(dialect)
        if sample_period_s is None:
            sample_period_s = 1.0 / self.dialect.sample_rate_hz
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        if retries < 0:
            raise ValueError(f"retries must be >= 0, got {retries}")
        if not sample_period_s >= 0:
            raise ValueError(f"sample_period_s must be >= 0, got {sample_period_s}")
        self.port, self.baud, self.name = port, baud, name
        self.timeout_s, self.retries, self.sample_period_s = timeout_s, retries, sample_period_s
        self._serial: serial.Serial | None = None
        self._rx = bytearray()
        self._averaging: int | None = None  # None: unknown (power-on default, or an AVG that failed)
        self._outstanding: set[Kind] = set()  # kinds of answers that may still arrive late

    @classmethod
    def from_url(cls, url: str, *, timeout_s: float = 1.0, retries: int = 2, **kwargs) -> Accelerometer:
        """From a station-file URL: ``serial:///dev/ttyACM0?baud=115200``; ``dialect=`` names the line
        protocol (default ``mfns``)."""
        dev = parse_device_url(url)
        if dev.scheme != "serial":
            raise ValueError(f"{url!r}: the accelerometer needs a serial:// URL")
        unknown = set(dev.query) - {"baud"}
        if unknown:
            raise ValueError(f"{url!r}: unknown parameter(s) {', '.join(sorted(unknown))}; known: baud")
        return cls(dev.path, baud=dev.int_param("baud", BAUD), timeout_s=timeout_s, retries=retries, **kwargs)

    # --- lifecycle ---
    @property
    def is_open(self) -> bool:
        return self._serial is not None

    def open(self) -> None:
        """Open the port (8N1, no flow control) and discard whatever is waiting. Idempotent."""
        if self._serial is not None:
            return
        try:
            self._serial = serial.Serial(self.port, self.baud, bytesize=serial.EIGHTBITS, parity=serial.PARITY_NONE,
                                         stopbits=serial.STOPBITS_ONE, timeout=_POLL_S,
                                         write_timeout=self.timeout_s, exclusive=True)
        except (serial.SerialException, OSError) as exc:
            raise ConnectionLost(self.name, f"cannot open {self.port}: {exc}") from exc
        self._rx.clear()
        self._outstanding.clear()
        self._averaging = None
        self._flush()
        log.info("%s: opened %s at %d baud", self.name, self.port, self.baud)

    def close(self) -> None:
        """Close the port. Idempotent."""
        port, self._serial = self._serial, None
        if port is not None:
            port.close()
            log.info("%s: closed %s", self.name, self.port)

    def __enter__(self) -> Accelerometer:
        self.open()
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    # --- operations ---
    def identify(self, *, expect_model: str | None = None, expect_serial: str | None = None) -> Identity:
        """``*IDN?``; IdentityError if the model or serial differs from the one expected."""
        identity: Identity = self._transact("idn", self.dialect.commands.identify)
        for what, want, got in (("model", expect_model, identity.model), ("serial", expect_serial, identity.serial)):
            if want is not None and got != want:
                raise IdentityError(self.name, f"{what} is {got!r}, the station file names {want!r}")
        return identity

    @property
    def averaging(self) -> int | None:
        """The averaging last accepted by the device (None while unknown)."""
        return self._averaging

    def set_averaging(self, n: int) -> None:
        """``AVG n``: n internal samples per ``MEAS?`` (mfns 1..1000, the dialect's ``averaging_range``;
        LimitError before sending otherwise)."""
        lo, hi = self.dialect.averaging_range
        if isinstance(n, bool) or not isinstance(n, int) or not lo <= n <= hi:
            raise LimitError(self.name, f"averaging {n!r} outside {lo}..{hi}")
        self._averaging = None
        self._transact("ok", self.dialect.averaging_command(n))
        self._averaging = n

    def measure(self) -> SpecificForce:
        """``MEAS?``: the specific force in m/s^2, sensor axes (+g up)."""
        return self._transact("meas", self.dialect.commands.measure)

    tilt = staticmethod(tilt)
    tilt_difference = staticmethod(tilt_difference)

    # --- exchange ---
    def _transact(self, kind: Kind, command: str):
        attempts = self.retries + 1
        last: DeviceError | None = None
        for attempt in range(1, attempts + 1):
            if last is not None:
                log.warning("%s: %r failed (%s); retry %d of %d", self.name, command, last.text, attempt - 1, self.retries)
            try:
                if self._outstanding:
                    self._fence()
                return self._exchange(kind, command)
            except (DeviceTimeout, ProtocolError) as exc:
                last = exc
        assert last is not None
        raise type(last)(self.name, f"{command!r}: no valid answer in {attempts} attempt(s); last: {last.text}") from last

    def _exchange(self, kind: Kind, command: str):
        """Send one command, read one line, return it parsed as ``kind``."""
        self._flush()
        self._outstanding.add(kind)  # before sending: even a half-written command may be answered
        self._send(command)
        line = self._read_line(self._deadline(kind))
        try:
            text = _decode(line)
            reason = _device_reason(text, self.dialect)
            if reason is not None:
                self._outstanding.clear()  # a complete answer, in order: the link is clean
                raise DeviceFault(self.name, reason or "(no reason given)")
            value = _PARSERS[kind](text, self.dialect)
        except _BadReply as exc:
            # A garbled answer, or possibly a late one to something earlier: stay dirty.
            raise ProtocolError(self.name, f"{command!r}: {exc}") from None
        self._outstanding.clear()
        return value

    def _fence(self) -> None:
        """Resynchronise a dirty link: send a command whose answer no outstanding answer can be
        mistaken for, and discard every line up to that answer."""
        kind: Kind | None = next((k for k in ("idn", "meas") if k not in self._outstanding), None)
        if kind is None:
            self._drain_until_quiet()
            kind = "idn"
        command = self.dialect.commands.identify if kind == "idn" else self.dialect.commands.measure
        self._flush()
        self._outstanding.add(kind)
        self._send(command)
        deadline = self._deadline(kind)
        discarded: list[bytes] = []
        for _ in range(_MAX_FENCE_LINES):
            try:
                line = self._read_line(deadline)
            except DeviceTimeout:
                if discarded:  # say what did come: the fence's own answer may have been garbled
                    raise ProtocolError(self.name, f"no answer to the {command!r} fence; discarded {discarded!r}") from None
                raise
            try:
                _PARSERS[kind](_decode(line), self.dialect)
            except _BadReply:
                log.warning("%s: discarding a late or garbled line %r while resynchronising", self.name, line)
                discarded.append(line)
                continue
            self._outstanding.clear()
            log.info("%s: link resynchronised with %r", self.name, command)
            return
        raise ProtocolError(self.name, f"more than {_MAX_FENCE_LINES} unexpected lines while resynchronising")

    def _drain_until_quiet(self) -> None:
        """Both fence shapes may still arrive late: discard input until the line has been quiet
        for timeout_s (at most 4 * timeout_s), then take the outstanding answers as lost."""
        log.warning("%s: answers of both shapes outstanding; waiting for a quiet line", self.name)
        end = time.monotonic() + 4 * self.timeout_s
        quiet_until = time.monotonic() + self.timeout_s
        port = self._port()
        while (now := time.monotonic()) < min(quiet_until, end):
            try:
                if port.read(max(1, port.in_waiting)):
                    quiet_until = now + self.timeout_s
            except (serial.SerialException, OSError) as exc:
                raise ConnectionLost(self.name, f"{self.port}: {exc}") from exc
        self._rx.clear()
        self._outstanding.clear()

    def _deadline(self, kind: Kind) -> float:
        extra = 0.0
        if kind == "meas":
            extra = (self._averaging or self.dialect.averaging_range[1]) * self.sample_period_s
        return time.monotonic() + self.timeout_s + extra

    # --- bytes ---
    def _port(self) -> serial.Serial:
        if self._serial is None:
            raise DeviceError(self.name, "not open")
        return self._serial

    def _flush(self) -> None:
        try:
            self._port().reset_input_buffer()
        except (serial.SerialException, OSError) as exc:
            raise ConnectionLost(self.name, f"{self.port}: {exc}") from exc
        if self._rx:
            log.debug("%s: flushed %r", self.name, bytes(self._rx))
        self._rx.clear()

    def _send(self, command: str) -> None:
        log.debug("%s: -> %r", self.name, command)
        try:
            self._port().write(command.encode("ascii") + self.dialect.line_ending.encode("ascii"))
        except serial.SerialTimeoutException as exc:
            raise DeviceTimeout(self.name, f"{command!r}: could not be written within {self.timeout_s} s") from exc
        except (serial.SerialException, OSError) as exc:
            raise ConnectionLost(self.name, f"{self.port}: {exc}") from exc

    def _read_line(self, deadline: float) -> bytes:
        """One line without its "\\n". DeviceTimeout if nothing came by the deadline, ProtocolError
        if only part of a line did (or a line longer than MAX_LINE)."""
        port = self._port()
        eol = self.dialect.line_ending.encode("ascii")
        while True:  # bounded by the deadline: each read waits at most _POLL_S
            end = self._rx.find(eol)
            if end >= 0:
                line = bytes(self._rx[:end])
                del self._rx[: end + len(eol)]
                log.debug("%s: <- %r", self.name, line)
                return line
            if len(self._rx) > MAX_LINE:
                junk = bytes(self._rx[:40])
                self._rx.clear()
                raise ProtocolError(self.name, f"a line longer than {MAX_LINE} bytes: {junk!r}...")
            if time.monotonic() >= deadline:
                if self._rx:
                    partial = bytes(self._rx)
                    self._rx.clear()
                    raise ProtocolError(self.name, f"partial answer without newline at the deadline: {partial!r}")
                raise DeviceTimeout(self.name, "no answer by the deadline")
            try:
                self._rx += port.read(max(1, port.in_waiting))
            except (serial.SerialException, OSError) as exc:
                raise ConnectionLost(self.name, f"{self.port}: {exc}") from exc
