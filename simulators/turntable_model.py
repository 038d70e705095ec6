"""Physical model of the two-axis turntable and its controller: pure Python, no I/O, injectable clock.

What HARDWARE.md promises of the controller, as behaviour over time: per axis a trapezoidal velocity
profile (speed limit from the written speed, capped at the controller's maximum, fixed acceleration),
a settle time after motion before "in position", an encoder reading equal to the true angle plus a
reading error (Gaussian, drawn anew for each commanded motion, so constant while the axis rests),
soft limits, homing, stop, the emergency-stop latch, injectable faults and the laser. Every target
the controller was asked to move to is recorded (``move_requests``), accepted or not.

Angles in degrees (``main`` about Z_t, ``aux`` about X_t), speeds in degree/s, time in seconds of
``clock`` (a callable; tests pass a fake or a sped-up clock instead of sleeping). The model is lazy:
nothing runs between calls, every query evaluates the planned profiles at ``clock()``.
"""

from __future__ import annotations

import math
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

from drivers.turntable_protocol import (
    MODEL_SIMULATOR,
    Command,
    FaultCode,
    InputImage,
    StatusBit,
)

AXES = ("main", "aux")
ARCSEC_PER_DEG = 3600.0


@dataclass(frozen=True)
class TurntableConfig:
    """The controller's limits (HARDWARE.md defaults). A limit of None means unlimited (continuous)."""

    main_limits_deg: tuple[float, float] | None = (-360.0, 360.0)
    aux_limits_deg: tuple[float, float] | None = (-95.0, 95.0)
    max_speed_deg_s: float = 20.0
    accel_deg_s2: float = 10.0
    settle_s: float = 0.3  # math.inf: the axes never settle (for timeout tests)
    reading_sigma_arcsec: float = 8.0
    home_speed_deg_s: float | None = None  # None: the maximum speed
    model_id: int = MODEL_SIMULATOR
    firmware: int = 0x0102  # 1.2

    def limits(self, axis: str) -> tuple[float, float] | None:
        return self.main_limits_deg if axis == "main" else self.aux_limits_deg


class CommandRefused(ValueError):
    """A command or value the controller refuses outright (the server answers ILLEGAL DATA VALUE)."""


class TargetRefused(CommandRefused):
    """A target beyond a soft limit: refused, no motion."""

    def __init__(self, axis: str, value: float, limits: tuple[float, float]) -> None:
        self.axis, self.value, self.limits = axis, value, limits
        super().__init__(f"{axis} target {value:g} deg is outside the soft limits [{limits[0]:g}, {limits[1]:g}] deg")


@dataclass(frozen=True)
class _Segment:
    """A piece of constant acceleration starting at t0 from (x0, v0)."""

    t0: float
    x0: float
    v0: float
    a: float
    dur: float

    def at(self, t: float) -> tuple[float, float]:
        dt = min(max(t - self.t0, 0.0), self.dur)
        return self.x0 + self.v0 * dt + 0.5 * self.a * dt * dt, self.v0 + self.a * dt


def trapezoid_pieces(x0: float, v0: float, x1: float, vmax: float, accel: float) -> list[tuple[float, float]]:
    """(acceleration, duration) pieces from (x0, v0) to rest at x1 under |v| <= vmax, |a| = accel.

    Moving away from the target, or too fast to stop before it, brakes to rest first. A start faster
    than vmax (a speed lowered mid-move) cruises at that start speed: the model does not brake to
    the new limit first.
    """
    pieces: list[tuple[float, float]] = []
    d = x1 - x0
    if v0 != 0.0:
        stop_dist = v0 * abs(v0) / (2 * accel)
        if d == 0.0 or math.copysign(1.0, d) != math.copysign(1.0, v0) or abs(stop_dist) > abs(d):
            pieces.append((-math.copysign(accel, v0), abs(v0) / accel))
            x0, v0 = x0 + stop_dist, 0.0
            d = x1 - x0
    if d == 0.0:
        return pieces
    s, dist, u = math.copysign(1.0, d), abs(d), abs(v0)
    vmax = max(vmax, u)
    v_peak = math.sqrt((2 * accel * dist + u * u) / 2)
    if v_peak <= vmax:
        t_acc, t_cruise, t_dec = (v_peak - u) / accel, 0.0, v_peak / accel
    else:
        t_acc, t_dec = (vmax - u) / accel, vmax / accel
        t_cruise = (dist - (vmax * vmax - u * u) / (2 * accel) - vmax * vmax / (2 * accel)) / vmax
    pieces += [(s * accel, t_acc), (0.0, t_cruise), (-s * accel, t_dec)]
    return [p for p in pieces if p[1] > 0.0]


class _Axis:
    """One axis: a planned motion (segments), the target it ends at, and its encoder's reading error."""

    def __init__(self, position: float, t: float) -> None:
        self.segments: list[_Segment] = []
        self.rest_x = position  # where the current plan ends
        self.t_end = -math.inf  # when the current plan ends (the axis has rested since then)
        self.target = position
        self.reached = True  # the plan ends at the target (False after a stop or a fault)
        self.error_deg = 0.0

    def state(self, t: float) -> tuple[float, float]:
        if t >= self.t_end or not self.segments:
            return self.rest_x, 0.0
        for seg in self.segments:
            if t < seg.t0 + seg.dur:
                return seg.at(t)
        return self.rest_x, 0.0

    def moving(self, t: float) -> bool:
        return bool(self.segments) and t < self.t_end

    def _follow(self, t: float, x0: float, v0: float, pieces: list[tuple[float, float]]) -> float:
        self.segments = []
        for a, dur in pieces:
            seg = _Segment(t, x0, v0, a, dur)
            self.segments.append(seg)
            x0, v0 = seg.at(t + dur)
            t += dur
        self.t_end = t
        return x0

    def plan(self, t: float, target: float, vmax: float, accel: float) -> None:
        x0, v0 = self.state(t)
        self._follow(t, x0, v0, trapezoid_pieces(x0, v0, target, vmax, accel))
        self.rest_x, self.target, self.reached = target, target, True

    def decelerate(self, t: float, accel: float) -> None:
        x0, v0 = self.state(t)
        if v0 == 0.0 and not self.moving(t):
            return
        self.rest_x = self._follow(t, x0, v0, [(-math.copysign(accel, v0), abs(v0) / accel)] if v0 else [])
        self.reached = False

    def halt(self, t: float) -> None:
        x0, _ = self.state(t)
        if self.moving(t):
            self.reached = False
            self.segments, self.rest_x, self.t_end = [], x0, t


class TurntableModel:
    """The controller and its two axes. Commands return True when accepted (and bump ``sequence``).

    ``TurntableModel(config)`` or ``TurntableModel(main_limits_deg=..., settle_s=..., ...)``: keyword
    arguments named like TurntableConfig's fields override ``config``'s.
    """

    def __init__(self, config: TurntableConfig | None = None, *, clock: Callable[[], float] = time.monotonic,
                 seed: int = 0, initial_deg: tuple[float, float] = (0.0, 0.0), homed: bool = False,
                 **overrides: Any) -> None:
        self.config = replace(config or TurntableConfig(), **overrides)
        self.clock = clock
        self._rng = random.Random(seed)
        t = self.clock()
        self._axes = {name: _Axis(float(x), t) for name, x in zip(AXES, initial_deg)}
        for axis in self._axes.values():
            axis.error_deg = self._draw_error()
        self.encoder_frozen: tuple[float, float] | None = None  # an encoder that no longer follows the axes
        self.homed_axes: set[str] = set(AXES) if homed else set()
        self._homing_axes: set[str] = set()
        self.fault_code = FaultCode.NONE
        self.estop_latched = False
        self.laser_on = False
        self.sequence = 0  # uint16, wraps
        self.last_command = 0
        self.move_requests: list[tuple[float, float]] = []  # every target a MOVE asked for
        self.commands: list[tuple[int, bool]] = []  # every command received, and whether accepted

    # --- time and state ---------------------------------------------------------------------

    @property
    def homed(self) -> bool:
        """Both axes homed."""
        return self.homed_axes == set(AXES)

    @homed.setter
    def homed(self, value: bool) -> None:
        self.homed_axes = set(AXES) if value else set()

    @property
    def _homing(self) -> bool:
        return bool(self._homing_axes)

    def _now(self) -> float:
        t = self.clock()
        for name in list(self._homing_axes):
            if not self._axes[name].moving(t):
                self._homing_axes.discard(name)
                self.homed_axes.add(name)
        return t

    def _draw_error(self) -> float:
        return self._rng.gauss(0.0, self.config.reading_sigma_arcsec / ARCSEC_PER_DEG)

    def true_angles(self) -> tuple[float, float]:
        """The axes' true angles (degrees), for the simulated station: what the encoder reads minus its error."""
        t = self._now()
        return tuple(self._axes[n].state(t)[0] for n in AXES)  # type: ignore[return-value]

    def readings(self) -> tuple[float, float]:
        """The encoder readings (degrees): true angle plus reading error (frozen by ``freeze_encoder``)."""
        if self.encoder_frozen is not None:
            return self.encoder_frozen
        t = self._now()
        return tuple(self._axes[n].state(t)[0] + self._axes[n].error_deg for n in AXES)  # type: ignore[return-value]

    def velocities(self) -> tuple[float, float]:
        t = self._now()
        return tuple(self._axes[n].state(t)[1] for n in AXES)  # type: ignore[return-value]

    def moving(self) -> bool:
        t = self._now()
        return any(a.moving(t) for a in self._axes.values())

    def motion_remaining_s(self) -> float:
        """Seconds until both axes' current plans end (0 at rest)."""
        t = self._now()
        return max(0.0, *(a.t_end - t for a in self._axes.values() if a.moving(t)))

    def targets(self) -> tuple[float, float]:
        return self._axes["main"].target, self._axes["aux"].target

    def status(self) -> StatusBit:
        t = self._now()
        bits = StatusBit(0)
        if self.homed:
            bits |= StatusBit.HOMED
        main, aux = self._axes["main"], self._axes["aux"]
        if main.moving(t):
            bits |= StatusBit.MAIN_MOVING
        if aux.moving(t):
            bits |= StatusBit.AUX_MOVING
        settled = all(not a.moving(t) and a.reached and t - a.t_end >= self.config.settle_s
                      for a in (main, aux))
        if settled and not self._homing and self.fault_code == FaultCode.NONE:
            bits |= StatusBit.IN_POSITION
        if self.fault_code != FaultCode.NONE:
            bits |= StatusBit.FAULT
        for name, bit in (("main", StatusBit.MAIN_AT_LIMIT), ("aux", StatusBit.AUX_AT_LIMIT)):
            lim = self.config.limits(name)
            x = self._axes[name].state(t)[0]
            if lim is not None and (x <= lim[0] + 1e-9 or x >= lim[1] - 1e-9):
                bits |= bit
        if self.estop_latched:
            bits |= StatusBit.ESTOP_LATCHED
        return bits

    def inputs(self) -> InputImage:
        """What the input registers show now."""
        main, aux = self.readings()
        return InputImage(main, aux, self.status(), int(self.fault_code), self.config.model_id, self.config.firmware)

    # --- commands ---------------------------------------------------------------------------

    def check_target(self, axis: str, deg: float) -> None:
        """Raise TargetRefused for a target beyond the axis's soft limits."""
        lim = self.config.limits(axis)
        if not math.isfinite(deg) or (lim is not None and not lim[0] <= deg <= lim[1]):
            raise TargetRefused(axis, deg, lim or (-math.inf, math.inf))

    def _accept(self, code: int) -> bool:
        self.sequence = (self.sequence + 1) & 0xFFFF
        self.last_command = code
        self.commands.append((code, True))
        return True

    def _refuse(self, code: int, fault: FaultCode | None = None) -> bool:
        if fault is not None:
            self.fault_code = fault
        self.commands.append((code, False))
        return False

    def _speed(self, requested: float | None) -> float:
        if requested is None:
            return self.config.max_speed_deg_s
        if not math.isfinite(requested) or requested <= 0:
            raise CommandRefused(f"speed {requested!r} deg/s must be positive")
        return min(requested, self.config.max_speed_deg_s)

    def command(self, code: int, *, target: tuple[float, float] = (0.0, 0.0),
                speed: tuple[float | None, float | None] = (None, None)) -> bool:
        """Execute a command register write. CommandRefused for an unknown code or a bad value."""
        if code == Command.MOVE:
            return self.move(target[0], target[1], speed[0], speed[1])
        if code == Command.HOME:
            return self.home()
        if code == Command.STOP:
            return self.stop()
        if code == Command.RESET_FAULT:
            return self.reset_fault()
        self.commands.append((code, False))
        raise CommandRefused(f"unknown command {code}")

    def move(self, main: float, aux: float, speed_main: float | None = None, speed_aux: float | None = None) -> bool:
        """Move both axes. TargetRefused beyond a soft limit (no motion); refused (False) while an
        e-stop or a fault is latched, or before homing (then fault 5, not homed)."""
        self.move_requests.append((main, aux))
        t = self._now()
        try:
            self.check_target("main", main)
            self.check_target("aux", aux)
            v_main, v_aux = self._speed(speed_main), self._speed(speed_aux)
        except CommandRefused:
            self.commands.append((Command.MOVE, False))
            raise
        if self.estop_latched or self.fault_code != FaultCode.NONE:
            return self._refuse(Command.MOVE)
        if not self.homed or self._homing:
            return self._refuse(Command.MOVE, FaultCode.NOT_HOMED)
        for name, x, v in (("main", main, v_main), ("aux", aux, v_aux)):
            self._axes[name].plan(t, x, v, self.config.accel_deg_s2)
            self._axes[name].error_deg = self._draw_error()
        return self._accept(Command.MOVE)

    def move_axis(self, axis: str, target: float, speed: float | None = None) -> bool:
        """Move one axis (a controller with a command register per axis); the other keeps its plan.
        Recorded in ``move_requests`` with the other axis's current target."""
        t = self._now()
        other = "aux" if axis == "main" else "main"
        self.move_requests.append((target, self._axes[other].target) if axis == "main"
                                  else (self._axes[other].target, target))
        try:
            self.check_target(axis, target)
            v = self._speed(speed)
        except CommandRefused:
            self.commands.append((Command.MOVE, False))
            raise
        if self.estop_latched or self.fault_code != FaultCode.NONE:
            return self._refuse(Command.MOVE)
        if axis not in self.homed_axes or axis in self._homing_axes:
            return self._refuse(Command.MOVE, FaultCode.NOT_HOMED)
        self._axes[axis].plan(t, target, v, self.config.accel_deg_s2)
        self._axes[axis].error_deg = self._draw_error()
        return self._accept(Command.MOVE)

    def home(self, axes: tuple[str, ...] = AXES) -> bool:
        """Move the axes (both by default) to 0 and set each homed when it gets there. Refused while an
        e-stop or a fault other than 'not homed' is latched; clears 'not homed'."""
        t = self._now()
        if self.estop_latched or self.fault_code not in (FaultCode.NONE, FaultCode.NOT_HOMED):
            return self._refuse(Command.HOME)
        self.fault_code = FaultCode.NONE
        speed = self.config.home_speed_deg_s or self.config.max_speed_deg_s
        for name in axes:
            axis = self._axes[name]
            axis.plan(t, 0.0, speed, self.config.accel_deg_s2)
            axis.error_deg = self._draw_error()
            self.homed_axes.discard(name)
            self._homing_axes.add(name)
        return self._accept(Command.HOME)

    def stop(self) -> bool:
        """Decelerate both axes to rest (always accepted)."""
        t = self._now()
        for axis in self._axes.values():
            axis.decelerate(t, self.config.accel_deg_s2)
        self._homing_axes.clear()
        return self._accept(Command.STOP)

    def reset_fault(self) -> bool:
        """Clear the fault and the e-stop latch (always accepted)."""
        self._now()
        self.fault_code, self.estop_latched = FaultCode.NONE, False
        return self._accept(Command.RESET_FAULT)

    # --- injected events --------------------------------------------------------------------

    def _halt(self, fault: FaultCode) -> None:
        t = self._now()
        for axis in self._axes.values():
            axis.halt(t)
        self._homing_axes.clear()
        self.fault_code = fault

    def latch_estop(self) -> None:
        """Emergency stop (coil 1 or the button): motion stops at once, fault 3, latched until reset."""
        self.estop_latched = True
        self._halt(FaultCode.EMERGENCY_STOP)

    def inject_following_error(self) -> None:
        """A following error now: motion stops at once, fault 1."""
        self._halt(FaultCode.FOLLOWING_ERROR)

    def inject_drive_fault(self) -> None:
        """A drive fault now: motion stops at once, fault 4."""
        self._halt(FaultCode.DRIVE_FAULT)

    def inject_fault(self, code: FaultCode) -> None:
        """Any controller fault now (motion stops at once)."""
        if code == FaultCode.EMERGENCY_STOP:
            self.latch_estop()
        else:
            self._halt(FaultCode(code))

    def freeze_encoder(self, frozen: bool = True) -> None:
        """An injected fault: the encoder readings stop following the axes (a slipping coupling, a dead
        encoder); the axes still move and the status still says so."""
        self.encoder_frozen = None
        if frozen:
            self.encoder_frozen = self.readings()

    def set_laser(self, on: bool) -> None:
        self.laser_on = bool(on)
