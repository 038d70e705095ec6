"""Typed device errors: every failure names the device and, where the device gave one, its own code and text."""

from __future__ import annotations


class DeviceError(Exception):
    """A device did not do what was asked. ``device`` names it (e.g. ``turntable``, ``camera x``)."""

    def __init__(self, device: str, message: str, code: int | None = None) -> None:
        self.device, self.code, self.text = device, code, message
        super().__init__(f"{device}: {message}" + (f" (code {code})" if code is not None else ""))


class DeviceTimeout(DeviceError):
    """No (complete) answer within the time allowed."""


class ConnectionLost(DeviceError):
    """The transport dropped and reconnecting within the retry budget failed."""


class LimitError(DeviceError):
    """A command outside the configured limits, refused before anything was sent."""


class IdentityError(DeviceError):
    """The device answered, but is not the one the station file names (model, firmware, serial)."""


class ProtocolError(DeviceError):
    """A garbled, partial or unexpected answer; never turned into a number."""


class DeviceFault(DeviceError):
    """The device reports a fault of its own (``code`` and ``text`` are the device's)."""


class FeatureUnavailable(DeviceError):
    """The device lacks a feature (e.g. ExposureTime on a GenTL producer that has none)."""


def validation_message(exc: object, source: str) -> str:
    """A pydantic ValidationError as one line per error, each naming ``source`` and the key:
    ``station.toml: turntable.profile: ...`` (the station file, profiles and dialects all say it so)."""
    return "\n".join(f"{source}: {'.'.join(str(p) for p in e['loc']) or '(top level)'}: {e['msg']}"
                     for e in exc.errors())  # type: ignore[attr-defined]
