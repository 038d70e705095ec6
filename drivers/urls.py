"""Device URLs of the station file (../shared/design/HARDWARE.md).

    modbus-tcp://127.0.0.1:5020?unit=1
    modbus-rtu:///dev/ttyUSB0?baud=115200&unit=1
    serial:///dev/ttyACM0?baud=115200
    gentl://<serial or user id>?cti=/opt/.../x.cti
    aravis://127.0.0.1            (a GigE Vision camera by address)
    sim://127.0.0.1:8765/x        (camera x of a simulated station's control API)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from urllib.parse import parse_qs, unquote, urlsplit

SCHEMES = ("modbus-tcp", "modbus-rtu", "serial", "gentl", "aravis", "sim")


@dataclass(frozen=True)
class DeviceURL:
    scheme: str
    host: str = ""
    port: int | None = None
    path: str = ""
    query: dict[str, str] = field(default_factory=dict)

    def int_param(self, name: str, default: int) -> int:
        value = self.query.get(name)
        if value is None:
            return default
        try:
            return int(value)
        except ValueError:
            raise ValueError(f"{self}: {name}={value!r} is not a whole number") from None

    def __str__(self) -> str:
        q = "&".join(f"{k}={v}" for k, v in self.query.items())
        netloc = self.host + (f":{self.port}" if self.port is not None else "")
        return f"{self.scheme}://{netloc}{self.path}" + (f"?{q}" if q else "")


def parse_device_url(url: str) -> DeviceURL:
    """Parse and check a device URL; a ValueError says what is wrong with it."""
    parts = urlsplit(url)
    if parts.scheme not in SCHEMES:
        raise ValueError(f"{url!r}: unknown scheme {parts.scheme!r}; known: {', '.join(SCHEMES)}")
    query = {k: v[-1] for k, v in parse_qs(parts.query, keep_blank_values=True).items()}
    try:
        port = parts.port
    except ValueError:
        raise ValueError(f"{url!r}: the port is not a number in 0..65535") from None
    # A GenTL id is a serial number or user id: keep its case (urlsplit lowercases host names).
    host = unquote(parts.netloc) if parts.scheme == "gentl" else unquote(parts.hostname or "")
    dev = DeviceURL(parts.scheme, host, None if parts.scheme == "gentl" else port, unquote(parts.path), query)
    if dev.scheme == "modbus-tcp" and (not dev.host or dev.port is None):
        raise ValueError(f"{url!r}: modbus-tcp needs host:port, e.g. modbus-tcp://127.0.0.1:5020?unit=1")
    if dev.scheme in ("modbus-rtu", "serial") and not dev.path:
        raise ValueError(f"{url!r}: {dev.scheme} needs a device path, e.g. {dev.scheme}:///dev/ttyUSB0")
    if dev.scheme == "gentl" and not dev.host:
        raise ValueError(f"{url!r}: gentl needs the camera's serial or user id, e.g. gentl://SN123?cti=/path/x.cti")
    if dev.scheme in ("aravis", "sim") and not dev.host:
        raise ValueError(f"{url!r}: {dev.scheme} needs an address")
    return dev
