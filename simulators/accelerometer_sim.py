"""A simulated levelling accelerometer on a pseudo-terminal, speaking HARDWARE.md's ASCII protocol or any
accelerometer dialect (drivers/profiles/accelerometer/: command strings, reply formats, unit, axis signs,
line ending).

The simulator owns the master side of an ``os.openpty()`` pair and serves it from one background
thread (a bounded ``select`` loop with a stop event); the driver opens the slave path
(``.device_path`` / ``.url``) exactly as it would open /dev/ttyACM0.

Device model
------------
* The true specific force (m/s^2, sensor axes) comes from a callable the owner sets with
  :meth:`SimulatedAccelerometer.set_gravity_source`, called once per ``MEAS?`` when the command
  arrives. Sign: a resting accelerometer measures specific force = -gravity, i.e. +g along the
  axis pointing up; lying flat with z up it reads (0, 0, +9.80665), the default.
  :func:`tilted_force` gives the reading for a tilt, the inverse of the driver's ``tilt()``.
* White noise per internal sample from the noise density: sigma = density * g0 * sqrt(fs / 2)
  (20 ug/sqrt(Hz) at fs = 1 kHz: 4.39e-3 m/s^2 per axis). ``AVG n`` averages n samples, so a
  ``MEAS?`` has sigma / sqrt(n) and takes n / fs seconds to answer (``integration_delay``).
* One answer per command, in order: the device is busy while it integrates or while an answer
  is held back, and later commands wait behind it.

Fault injection applies to the next answers, whatever command they answer, in the order asked
(a FIFO of one fault per answer): :meth:`garble_next`, :meth:`truncate_next`,
:meth:`silence_next`, :meth:`error_next`, :meth:`delay_next`.
"""

from __future__ import annotations

import logging
import math
import os
import select
import threading
import time
import tty
from collections import deque
from collections.abc import Callable, Sequence

import numpy as np

from drivers.accelerometer import G0, MAX_LINE
from drivers.accelerometer_dialect import AccelerometerDialect, load_dialect

log = logging.getLogger(__name__)

GravitySource = Callable[[], Sequence[float]]
DEFAULT_IDENTITY = "SimSensors,ACC-1,SIM0001,1.2"
_POLL_S = 0.02
_JUNK = (b"\x00", b"\x1b", b"\x7f", b"\xff")  # what line noise leaves behind: never printable ASCII


def tilted_force(about_x_deg: float, about_y_deg: float, g: float = G0) -> tuple[float, float, float]:
    """The specific force (sensor axes, m/s^2) of a resting sensor tilted by these angles (deg).

    The attitude relative to level (z up) is R = Ry(about_y) @ Rx(about_x), and f = R.T @ (0, 0, g)
    = g * (-sin by, cos by sin bx, cos by cos bx): the inverse of the driver's ``tilt()``
    (about_x = atan2(ay, az), about_y = atan2(-ax, hypot(ay, az))).
    """
    bx, by = math.radians(about_x_deg), math.radians(about_y_deg)
    return (-g * math.sin(by), g * math.cos(by) * math.sin(bx), g * math.cos(by) * math.cos(bx))


class SimulatedAccelerometer:
    """The device model and its server on a pty. Use as a context manager (start / stop)."""

    def __init__(self, *, identity: str = DEFAULT_IDENTITY, sample_rate_hz: float | None = None,
                 noise_density_ug: float | None = None, integration_delay: bool = True, seed: int | None = None,
                 dialect: AccelerometerDialect | str | None = None) -> None:
        self.dialect = load_dialect(dialect)
        self.identity = identity
        """``vendor,model,serial,firmware`` (answered in the dialect's format)."""
        self.sample_rate_hz = self.dialect.sample_rate_hz if sample_rate_hz is None else sample_rate_hz
        self.noise_density_ug = self.dialect.noise_density_ug if noise_density_ug is None else noise_density_ug
        self.integration_delay = integration_delay
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self._source: GravitySource = lambda: (0.0, 0.0, G0)
        self._averaging = 1
        self._faults: deque[tuple[str, object]] = deque()
        self._received: list[str] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._master: int | None = None
        self._slave: int | None = None
        self.device_path = ""

    # --- model ---------------------------------------------------------------------------------
    @property
    def sample_sigma(self) -> float:
        """Noise per internal sample and axis, m/s^2: density * g0 * sqrt(fs / 2)."""
        return self.noise_density_ug * 1e-6 * G0 * math.sqrt(self.sample_rate_hz / 2)

    def sigma(self, n: int | None = None) -> float:
        """Noise of one ``MEAS?`` answer per axis (m/s^2) with n-sample averaging (default: current)."""
        return self.sample_sigma / math.sqrt(n or self.averaging)

    @property
    def averaging(self) -> int:
        with self._lock:
            return self._averaging

    @property
    def received(self) -> list[str]:
        """Every command line received so far, in order (a copy)."""
        with self._lock:
            return list(self._received)

    def set_gravity_source(self, fn: GravitySource) -> None:
        """``fn()`` -> the true specific force (fx, fy, fz) in sensor axes, m/s^2 (+g up)."""
        with self._lock:
            self._source = fn

    def set_tilt(self, about_x_deg: float, about_y_deg: float) -> None:
        """Rest the sensor at a fixed tilt (see :func:`tilted_force`)."""
        f = tilted_force(about_x_deg, about_y_deg)
        self.set_gravity_source(lambda: f)

    # --- faults --------------------------------------------------------------------------------
    def _queue(self, kind: str, k: int, arg: object = None) -> None:
        if k < 0:
            raise ValueError(f"k must be >= 0, got {k}")
        with self._lock:
            self._faults.extend([(kind, arg)] * k)

    def garble_next(self, k: int = 1) -> None:
        """The next k answers are corrupted (a digit replaced by a junk byte, or a comma dropped)."""
        self._queue("garble", k)

    def truncate_next(self, k: int = 1) -> None:
        """The next k answers are cut short, without their newline."""
        self._queue("truncate", k)

    def silence_next(self, k: int = 1) -> None:
        """The next k commands get no answer."""
        self._queue("silence", k)

    def error_next(self, k: int = 1, reason: str = "simulated fault") -> None:
        """The next k answers are ``ERR <reason>``."""
        self._queue("error", k, reason)

    def clear_faults(self) -> None:
        """Answer normally again: every queued fault is dropped."""
        with self._lock:
            self._faults.clear()

    def delay_next(self, seconds: float, k: int = 1) -> None:
        """The next k answers are held back by ``seconds`` (later answers queue behind them)."""
        self._queue("delay", k, float(seconds))

    # --- lifecycle -----------------------------------------------------------------------------
    @property
    def url(self) -> str:
        return f"serial://{self.device_path}?baud=115200"

    def start(self) -> SimulatedAccelerometer:
        if self._thread is not None:
            return self
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no "\n" translation, no echo
        os.set_blocking(self._master, False)
        self.device_path = os.ttyname(self._slave)
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name=f"sim-accelerometer {self.device_path}", daemon=True)
        self._thread.start()
        log.info("simulated accelerometer on %s", self.device_path)
        return self

    def stop(self) -> None:
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stop.set()
            thread.join(timeout=2.0)
            if thread.is_alive():
                raise RuntimeError("simulated accelerometer: the server thread did not stop")
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        self._master = self._slave = None

    def __enter__(self) -> SimulatedAccelerometer:
        return self.start()

    def __exit__(self, *exc_info) -> None:
        self.stop()

    # --- server --------------------------------------------------------------------------------
    def _serve(self) -> None:
        assert self._master is not None
        inbox = bytearray()
        terminator = self.dialect.line_ending.encode("ascii")[-1:]
        outbox: deque[tuple[float, bytes]] = deque()  # (release time, bytes), in order
        busy_until = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            while outbox and outbox[0][0] <= now:
                self._write(outbox.popleft()[1])
            wait = _POLL_S if not outbox else min(_POLL_S, max(0.0, outbox[0][0] - now))
            readable, _, _ = select.select([self._master], [], [], wait)
            if not readable:
                continue
            try:
                chunk = os.read(self._master, 4096)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:  # EIO: no slave open (cannot happen while we hold it); keep polling
                self._stop.wait(_POLL_S)
                continue
            inbox += chunk
            while (end := inbox.find(terminator)) >= 0:
                line = bytes(inbox[:end])
                del inbox[: end + 1]
                busy_until = self._answer(line, outbox, busy_until)
            if len(inbox) > MAX_LINE:
                inbox.clear()
                busy_until = self._answer(b"\xff", outbox, busy_until)

    def _answer(self, line: bytes, outbox: deque[tuple[float, bytes]], busy_until: float) -> float:
        """Handle one command line; queue its answer; return when the device is free again."""
        now = time.monotonic()
        start = max(now, busy_until)
        text, duration = self._respond(line)
        with self._lock:
            fault = self._faults.popleft() if self._faults else None
        eol = self.dialect.line_ending.encode("ascii")
        out = text.encode("ascii") + eol
        if fault is not None:
            kind, arg = fault
            log.info("simulated accelerometer: %s on the answer %r", kind, text)
            if kind == "garble":
                out = self._garble(text.encode("ascii")) + eol
            elif kind == "truncate":
                body = text.encode("ascii")
                out = body[: int(self._rng.integers(1, len(body)))] if len(body) > 1 else b""
            elif kind == "silence":
                out = b""
            elif kind == "error":
                out = self._error(str(arg)).encode("ascii") + eol
            elif kind == "delay":
                duration += float(arg)
        release = start + duration
        if out:
            outbox.append((release, out))
        return release

    def _error(self, reason: str) -> str:
        return self.dialect.replies.error.format.format(reason=reason)

    def _respond(self, line: bytes) -> tuple[str, float]:
        """The device's answer to one line, and how long it takes to produce it (s)."""
        d = self.dialect
        try:
            command = line.decode("ascii").strip()
        except UnicodeDecodeError:
            return self._error("unreadable command"), 0.0
        with self._lock:
            self._received.append(command)
        if command == d.commands.identify:
            fields = dict(zip(("vendor", "model", "serial", "firmware"), self.identity.split(",")))
            return d.replies.identify.format.format(**fields), 0.0
        if command == d.commands.measure:
            return self._measure()
        verb = d.commands.averaging.partition("{n}")[0].strip()
        if command.split(" ")[0] == verb:
            n = d.averaging_count(command)
            if n is None:
                return self._error(f"{verb} needs one whole number"), 0.0
            lo, hi = d.averaging_range
            if not lo <= n <= hi:
                return self._error(f"{verb} {n} out of range {lo}..{hi}"), 0.0
            with self._lock:
                self._averaging = n
            return d.replies.ok.format, 0.0
        return self._error(f"unknown command {command[:32]!r}"), 0.0

    def _measure(self) -> tuple[str, float]:
        with self._lock:
            source, n = self._source, self._averaging
        try:
            truth = np.asarray(source(), dtype=float).reshape(3)
        except Exception as exc:  # the owner's model failed: answer as a device would, keep serving
            log.exception("simulated accelerometer: the gravity source failed")
            return self._error(f"sensor fault ({type(exc).__name__})"), 0.0
        samples = truth + self._rng.normal(0.0, self.sample_sigma, size=(n, 3))
        x, y, z = self.dialect.to_device(tuple(float(v) for v in samples.mean(axis=0)))
        duration = n / self.sample_rate_hz if self.integration_delay else 0.0
        return self.dialect.replies.measure.format.format(x=x, y=y, z=z), duration

    def _garble(self, body: bytes) -> bytes:
        """Corrupt an answer so that no parser can take it: drop a comma or put junk on a digit."""
        commas = [i for i, c in enumerate(body) if c == ord(",")]
        digits = [i for i, c in enumerate(body) if chr(c).isdigit()]
        junk = _JUNK[int(self._rng.integers(len(_JUNK)))]
        if commas and (not digits or self._rng.random() < 0.5):
            i = commas[int(self._rng.integers(len(commas)))]
            return body[:i] + body[i + 1 :]
        i = digits[int(self._rng.integers(len(digits)))] if digits else 0
        return body[:i] + junk + body[i + 1 :]

    def _write(self, data: bytes) -> None:
        assert self._master is not None
        try:
            os.write(self._master, data)
        except (BlockingIOError, OSError) as exc:  # nobody reading: a real line would lose it too
            log.warning("simulated accelerometer: answer %r lost (%s)", data, exc)
