"""The hands of a simulated station: an HTTP client of its simulator-only control API.

A real station has a technician who places the accelerometer, turns the board and holds a
board in front of a camera. A simulated one has these calls instead (simulators/control_api.py);
the service offers them to the UI for simulated stations only, so that a person can
calibrate a simulated station from the UI alone.
"""

from __future__ import annotations

import json
import urllib.error
import urllib.parse
import urllib.request
from typing import Any

from drivers.errors import DeviceError

DEVICE = "simulator"


class SimulatedLab:
    def __init__(self, base_url: str, timeout_s: float = 10.0) -> None:
        host = urllib.parse.urlsplit(base_url).hostname
        if host != "127.0.0.1":
            raise ValueError(f"a simulated station's control API is on 127.0.0.1, not {host!r}")
        self.base_url, self.timeout_s = base_url.rstrip("/"), timeout_s

    def _call(self, method: str, path: str, body: dict | None = None) -> Any:
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.base_url + path, data=data, method=method,
                                     headers={"Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=self.timeout_s) as r:
                return json.loads(r.read() or b"null")
        except urllib.error.HTTPError as exc:
            raise DeviceError(DEVICE, f"{method} {path}: HTTP {exc.code}: {exc.read()[:300].decode(errors='replace')}") from None
        except (urllib.error.URLError, OSError) as exc:
            raise DeviceError(DEVICE, f"{method} {path}: {exc}") from None

    def state(self) -> dict:
        return self._call("GET", "/state")

    def truth(self) -> dict:
        return self._call("GET", "/truth")

    def reset_for_run(self, placement: bool = False) -> list[str]:
        """The lab as the scenario starts (no board held, accelerometer on the turntable, board
        mounted); returns what was found otherwise, in words."""
        return list(self._call("POST", "/lab/reset", {"placement": bool(placement)})["found"])

    def place_accelerometer(self, on: str) -> dict:
        return self._call("POST", "/accelerometer/place", {"on": on})

    def turn_board(self, rotation_deg: tuple[float, float, float]) -> dict:
        return self._call("POST", "/board/turn", {"rotation_deg": list(rotation_deg), "about": "board"})

    def mount_board(self, mounted: bool) -> dict:
        return self._call("POST", "/board/mount", {"mounted": bool(mounted)})

    def turn_laser(self, rotation_deg: tuple[float, float, float]) -> dict:
        return self._call("POST", "/laser/turn", {"rotation_deg": list(rotation_deg)})

    def hold_board(self, camera: str) -> dict:
        return self._call("POST", f"/held-board/{urllib.parse.quote(camera, safe='')}/next")

    def put_board_down(self, camera: str) -> dict:
        return self._call("DELETE", f"/held-board/{urllib.parse.quote(camera, safe='')}")
