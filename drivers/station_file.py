"""The station file (../shared/design/HARDWARE.md): every device by URL, the turntable's kinematics
and limits, the mount height h, the board, the station's nominal geometry and its tolerances.

TOML. Unknown or misspelled keys are refused, and every error names the file and the key, so
a station never starts on a file that says something other than what was meant. Degrees and
millimetres throughout.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, model_validator

from drivers.errors import validation_message
from drivers.accelerometer_dialect import DEFAULT_DIALECT, DialectError, load_dialect
from drivers.turntable_profile import DEFAULT_PROFILE, ProfileError, load_profile
from drivers.urls import parse_device_url
from solver.camera import PinholeCamera
from solver.dataset import BoardSpec, Intrinsics
from solver.frames import Kinematics, euler213_to_matrix
from solver.planning import MountedCamera, StationGeometry

Triple = tuple[float, float, float]


class StationFileError(ValueError):
    """An invalid station file; the message names the file and the key."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


def _url(value: str) -> str:
    parse_device_url(value)
    return value


DeviceUrlText = Annotated[str, AfterValidator(_url)]
"""A device URL, checked by drivers.urls.parse_device_url."""


def _profile(value: str) -> str:
    try:
        load_profile(value)
    except ProfileError as exc:
        raise ValueError(str(exc)) from None
    return value


ProfileText = Annotated[str, AfterValidator(_profile)]
"""A turntable profile: a shipped profile's name (drivers/profiles/NAME.toml) or a path to a .toml file."""


def _dialect(value: str) -> str:
    try:
        load_dialect(value)
    except DialectError as exc:
        raise ValueError(str(exc)) from None
    return value


DialectText = Annotated[str, AfterValidator(_dialect)]
"""An accelerometer dialect: a shipped one's name (drivers/profiles/accelerometer/NAME.toml) or a path."""

MAX_IMAGE_SIDE_PX = 65535
"""A camera's width and height at most (DATASET.md's limit: a PNG of the capture must fit it)."""

STATION_NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
"""A station's name: 1 to 64 letters, digits, '_', '.' or '-', starting with a letter or digit, so
it can never name a path outside a folder ('../../evil') or hide in a URL."""

MAIN_LIMIT_DEG = 3600.0
"""The main axis's limits may span ten turns at most (DATASET.md's readings stop there)."""


class TurntableConfig(_Strict):
    url: DeviceUrlText
    profile: ProfileText = DEFAULT_PROFILE
    """The controller's register map (drivers/turntable_profile.py): ``mfns`` (HARDWARE.md), another
    shipped profile's name, or a path to a profile file (relative to the station file)."""
    kinematics: Kinematics = Kinematics.OUTER_AUX_X
    mount_height_mm: Annotated[float, Field(gt=0, lt=1000)]
    accuracy_arcsec: Annotated[float, Field(gt=0, le=3600)] = 8.0
    main_limits_deg: tuple[float, float] = (-360.0, 360.0)
    aux_limits_deg: tuple[float, float] = (-95.0, 95.0)
    max_speed_deg_s: Annotated[float, Field(gt=0, le=100)] = 20.0
    accel_deg_s2: Annotated[float, Field(gt=0, le=1000)] = 10.0
    settle_s: Annotated[float, Field(ge=0, le=60)] = 0.3
    expected_models: list[int] = Field(default_factory=list)
    """Model ids accepted on connecting; empty: the profile's (``mfns``: 0x0902, a 902E-class table)."""

    @model_validator(mode="after")
    def _limits_ordered(self) -> "TurntableConfig":
        for name in ("main_limits_deg", "aux_limits_deg"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ValueError(f"{name}: the lower limit {lo} must be below the upper {hi}")
        if not (-180.0 <= self.aux_limits_deg[0] and self.aux_limits_deg[1] <= 180.0):
            raise ValueError("aux_limits_deg must lie within -180..180")
        if not (-MAIN_LIMIT_DEG <= self.main_limits_deg[0] and self.main_limits_deg[1] <= MAIN_LIMIT_DEG):
            raise ValueError(f"main_limits_deg must lie within -{MAIN_LIMIT_DEG:g}..{MAIN_LIMIT_DEG:g} "
                             "(ten turns; a reading beyond is no dataset's)")
        profile = load_profile(self.profile)
        if not self.expected_models:
            self.expected_models = [0x0902] if profile.name == DEFAULT_PROFILE else list(profile.identity.model_ids)
        own = profile.limits
        for name, (lo, hi) in (("main_limits_deg", own.main_deg), ("aux_limits_deg", own.aux_deg)):
            mine = getattr(self, name)
            if not (lo <= mine[0] and mine[1] <= hi):
                raise ValueError(f"{name}: {list(mine)} exceeds the controller's limits [{lo:g}, {hi:g}] "
                                 f"(profile {self.profile})")
        if self.max_speed_deg_s > own.max_speed_deg_s:
            raise ValueError(f"max_speed_deg_s: {self.max_speed_deg_s:g} exceeds the controller's "
                             f"{own.max_speed_deg_s:g} deg/s (profile {self.profile})")
        return self


class AccelerometerConfig(_Strict):
    url: DeviceUrlText
    dialect: DialectText = DEFAULT_DIALECT
    """The line protocol: ``mfns`` (HARDWARE.md), another shipped dialect's name, or a path."""
    averaging: Annotated[int, Field(ge=1, le=1000)] = 100


class CameraConfig(_Strict):
    url: DeviceUrlText
    serial: str | None = None
    width: Annotated[int, Field(gt=0, le=MAX_IMAGE_SIDE_PX)] = 1280
    height: Annotated[int, Field(gt=0, le=MAX_IMAGE_SIDE_PX)] = 1024
    exposure_us: Annotated[float, Field(gt=0)] | None = None
    gain_db: float | None = None
    frame_timeout_s: Annotated[float, Field(gt=0, le=600)] = 5.0
    """How long one frame may take to arrive (HARDWARE.md: frame acquisition has a timeout)."""
    # Nominal geometry, for capture planning and the Euler branch (design values, not results).
    nominal_intrinsics: Intrinsics
    nominal_euler_213_deg: Triple
    nominal_position_mm: Triple


class BoardPlacement(_Strict):
    """The fixed board's nominal place: C_t^w and r_wt^w as designed (the calibration measures them)."""

    euler_213_deg: Triple = (0.0, 0.0, 0.0)
    r_wt_w_mm: Triple


class Tolerances(_Strict):
    levelling_arcsec: Annotated[float, Field(gt=0)] = 30.0
    """Largest accepted tilt difference between turntable surface and board back, about either axis."""
    laser_trace_deg: Annotated[float, Field(gt=0)] = 0.05
    """Largest accepted angle between the laser trace and the board's grid lines."""
    capture_margin_px: Annotated[float, Field(ge=0)] = 40.0


class StationFile(_Strict):
    name: Annotated[str, Field(pattern=STATION_NAME_PATTERN)]
    """The station's identity in the run store and in paths: letters, digits, '_', '.', '-'."""
    turntable: TurntableConfig
    accelerometer: AccelerometerConfig | None = None
    cameras: Annotated[dict[str, CameraConfig], Field(min_length=1)]
    board: BoardSpec
    board_placement: BoardPlacement
    tolerances: Tolerances = Field(default_factory=Tolerances)
    simulator: str | None = None
    """Base URL of a simulated station's control API (``http://127.0.0.1:PORT``), if simulated."""

    def geometry(self) -> StationGeometry:
        """The nominal station for the capture planner."""
        tt = self.turntable
        return StationGeometry(
            cameras={cid: MountedCamera(PinholeCamera.from_intrinsics(c.nominal_intrinsics, c.width, c.height),
                                        euler213_to_matrix(c.nominal_euler_213_deg),
                                        np.asarray(c.nominal_position_mm, dtype=float))
                     for cid, c in self.cameras.items()},
            C_t_w=euler213_to_matrix(self.board_placement.euler_213_deg),
            r_wt_w=np.asarray(self.board_placement.r_wt_w_mm, dtype=float),
            mount_height_mm=tt.mount_height_mm,
            board_outline_w=self.board.outline_w(),
            kinematics=tt.kinematics, main_limits_deg=tt.main_limits_deg, aux_limits_deg=tt.aux_limits_deg,
        )


def parse_station(data: dict, source: str = "station file") -> StationFile:
    try:
        return StationFile.model_validate(data)
    except ValidationError as exc:
        raise StationFileError(validation_message(exc, source)) from None


def load_station(path: str | Path) -> StationFile:
    """Read and validate a station file; a StationFileError names the file and the key."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise StationFileError(f"{p}: no such station file") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise StationFileError(f"{p}: not a readable TOML file: {exc}") from None
    turntable = data.get("turntable")
    profile = turntable.get("profile") if isinstance(turntable, dict) else None
    if isinstance(profile, str) and (profile.endswith(".toml") or "/" in profile) and not Path(profile).is_absolute():
        turntable["profile"] = str((p.parent / profile).resolve())  # a profile path is relative to the station file
    accelerometer = data.get("accelerometer")
    dialect = accelerometer.get("dialect") if isinstance(accelerometer, dict) else None
    if isinstance(dialect, str) and (dialect.endswith(".toml") or "/" in dialect) and not Path(dialect).is_absolute():
        accelerometer["dialect"] = str((p.parent / dialect).resolve())
    return parse_station(data, str(p))


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


def dump_station(station: StationFile) -> str:
    """The station file as TOML text (tables for nested models)."""
    data = station.model_dump(mode="json", exclude_none=True)

    def table(prefix: str, d: dict) -> list[str]:
        plain = [f"{k} = {_toml_value(v)}" for k, v in d.items() if not isinstance(v, dict)]
        out = ([f"[{prefix}]"] if prefix else []) + plain
        for k, v in d.items():
            if isinstance(v, dict):
                out += [""] + table(f"{prefix}.{k}" if prefix else k, v)
        return out

    return "\n".join(table("", data)) + "\n"


def with_camera_settings(text: str, settings: dict[str, dict[str, float]]) -> str:
    """The station file's TOML ``text`` with each named camera's keys set (``{camera: {"exposure_us":
    ..., "gain_db": ...}}``; a None leaves the key as it is) and everything else as the lab wrote it: comments, order, layout,
    relative paths (tomlkit edits the document in place; dump_station would write it anew)."""
    import tomlkit

    doc = tomlkit.parse(text)
    cameras = doc.get("cameras")
    for cid, values in settings.items():
        if cameras is None or cid not in cameras:
            raise StationFileError(f"station file: no [cameras.{cid}] to write {', '.join(values)} to")
        for key, value in values.items():
            if value is not None:  # None: not set, the file's own value (or its absence) stays
                cameras[cid][key] = value
    return tomlkit.dumps(doc)


__all__ = ["StationFile", "StationFileError", "load_station", "parse_station", "dump_station", "with_camera_settings"]
