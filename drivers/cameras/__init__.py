"""Cameras: one interface (``Camera``, ``Frame``, ``CameraInfo``) and three backends chosen by URL.

    gentl://<serial or user id>?cti=/path/x.cti   harvesters and a GenTL producer (production)
    aravis://127.0.0.1                            a GigE Vision camera by address, through Aravis
    sim://127.0.0.1:8765/x                        camera x of the simulated station, over HTTP

``open_camera(url, **options)`` builds the backend's camera and opens it; use it in ``with``.
Backends are imported on demand, so the harvesters and sim backends work without PyGObject.
"""

from __future__ import annotations

from typing import Any

from drivers.cameras.base import FEATURES, Camera, CameraInfo, Frame
from drivers.urls import parse_device_url

__all__ = ["FEATURES", "Camera", "CameraInfo", "Frame", "camera_from_url", "open_camera"]

def _flag(text: str) -> bool:
    lowered = text.strip().lower()
    if lowered in ("1", "true", "yes", "on"):
        return True
    if lowered in ("0", "false", "no", "off", ""):
        return False
    raise ValueError(text)


_flag.__name__ = "flag (true/false)"

_QUERY_OPTIONS = {  # station-file query parameters each backend understands, with their types
    "gentl": {"num_buffers": int, "max_incomplete": int, "gain_raw_per_db": float, "pixel_format": str,
              "free_run": _flag},
    "aravis": {"serial": str, "n_buffers": int, "max_incomplete": int, "gain_raw_per_db": float,
               "pixel_format": str, "free_run": _flag},
    "sim": {"serial": str, "retries": int},
}


def camera_from_url(url: str, **options: Any) -> Camera:
    """The camera a URL names, not yet opened. ``options`` (e.g. ``name="x"``) override the URL's query."""
    dev = parse_device_url(url)
    query = dict(dev.query)
    known = _QUERY_OPTIONS.get(dev.scheme)
    if known is None:
        raise ValueError(f"{url!r}: {dev.scheme}:// is not a camera URL (gentl://, aravis:// or sim://)")
    cti = query.pop("cti", None) if dev.scheme == "gentl" else None
    merged: dict[str, Any] = {}
    for key, value in query.items():
        if key not in known:
            raise ValueError(f"{url!r}: unknown parameter {key!r} (known: {', '.join(sorted(known)) or 'none'})")
        try:
            merged[key] = known[key](value)
        except ValueError:
            raise ValueError(f"{url!r}: {key}={value!r} is not a {known[key].__name__}") from None
    merged.update(options)
    if dev.scheme == "gentl":
        from drivers.cameras.harvesters_backend import HarvestersCamera

        return HarvestersCamera(dev.host, merged.pop("cti", cti), **merged)
    if dev.scheme == "aravis":
        from drivers.cameras.aravis_backend import AravisCamera

        return AravisCamera(dev.host, **merged)
    from drivers.cameras.sim_backend import SimCamera

    camera_id = dev.path.strip("/")
    if not camera_id or dev.port is None:
        raise ValueError(f"{url!r}: sim needs host:port and a camera id, e.g. sim://127.0.0.1:8765/x")
    host = f"[{dev.host}]" if ":" in dev.host else dev.host
    return SimCamera(f"http://{host}:{dev.port}", camera_id, **merged)


def open_camera(url: str, **options: Any) -> Camera:
    """Build the camera a URL names and open it (close it, or use ``with``)."""
    camera = camera_from_url(url, **options)
    camera.open()
    return camera
