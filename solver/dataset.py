"""The capture folder and the result document of ../shared/design/DATASET.md, as pydantic models.

A capture folder is ``manifest.json`` plus ``images/<camera-id>/<frame-id>.png``. This module
reads and validates one (every error names the file and the field), loads its images, and
writes one atomically with the sha256 of every image. Lengths in mm, angles in degrees.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path, PurePosixPath
from typing import Annotated, Any, Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, field_validator, model_validator

from solver.frames import Kinematics
from solver.image_prefetch import PNG_HEADER_BYTES, ImagePrefetch, decode_frame, png_header

DATASET_FORMAT = "mfns-dataset/1"
RESULT_FORMAT = "mfns-result/1"


class DatasetError(ValueError):
    """A capture folder or result document that cannot be used; the message names file and field."""


class _Model(BaseModel):
    # A reader ignores keys it does not know, and a writer may add keys: keep them.
    # JSON as Python reads it allows NaN and Infinity; no number in these documents may be either.
    model_config = ConfigDict(extra="allow", allow_inf_nan=False)


# --- manifest -------------------------------------------------------------------------

def _rectangle(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], dtype=float)


class CheckerboardSpec(_Model):
    """Checkerboard: inner corner (i, j) at (i·s, j·s, 0); the square diagonal to (0, 0) has ``origin_square``."""

    type: Literal["checkerboard"] = "checkerboard"
    inner_corners: tuple[Annotated[int, Field(ge=2, le=1000)], Annotated[int, Field(ge=2, le=1000)]]
    square_mm: Annotated[float, Field(gt=0, le=10_000)]
    origin_square: Literal["black", "white"] = "black"

    @property
    def columns(self) -> int:
        return self.inner_corners[0]

    @property
    def rows(self) -> int:
        return self.inner_corners[1]

    def outline_w(self) -> np.ndarray:
        """The squares' four outer corners (not the white margin), (4, 3) mm: they start one square
        before inner corner (0, 0)."""
        s, (cols, rows) = self.square_mm, self.inner_corners
        return _rectangle(-s, cols * s, -s, rows * s)

    def object_points(self) -> np.ndarray:
        """Inner corners in the physical board frame, (N, 3) mm, row-major: index j·columns + i."""
        i, j = np.meshgrid(np.arange(self.columns), np.arange(self.rows))
        pts = np.stack([i.ravel(), j.ravel(), np.zeros(i.size)], axis=1)
        return pts * self.square_mm


class CharucoSpec(_Model):
    """ChArUco board; the board frame is OpenCV's for that board."""

    type: Literal["charuco"]
    squares: tuple[Annotated[int, Field(ge=3, le=1000)], Annotated[int, Field(ge=3, le=1000)]]
    square_mm: Annotated[float, Field(gt=0, le=10_000)]
    marker_mm: Annotated[float, Field(gt=0, le=10_000)]
    dictionary: str = "DICT_5X5_100"

    @model_validator(mode="after")
    def _marker_fits(self) -> "CharucoSpec":
        if self.marker_mm >= self.square_mm:
            raise ValueError("marker_mm must be smaller than square_mm")
        if not (self.dictionary.startswith("DICT_") and isinstance(getattr(cv2.aruco, self.dictionary, None), int)):
            raise ValueError(f"unknown ArUco dictionary {self.dictionary!r}; use a predefined one such as DICT_5X5_100")
        available = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary)).bytesList.shape[0]
        needed = self.squares[0] * self.squares[1] // 2
        if needed > available:
            raise ValueError(f"a {self.squares[0]} x {self.squares[1]} ChArUco board needs {needed} markers; "
                             f"{self.dictionary} has {available}")
        return self

    @property
    def inner_corners(self) -> tuple[int, int]:
        return self.squares[0] - 1, self.squares[1] - 1

    def outline_w(self) -> np.ndarray:
        """The squares' four outer corners, (4, 3) mm, in OpenCV's ChArUco board frame."""
        s, (cols, rows) = self.square_mm, self.squares
        return _rectangle(0.0, cols * s, 0.0, rows * s)

    def object_points(self) -> np.ndarray:
        """ChArUco corner ids 0..N-1 in OpenCV's board frame, (N, 3) mm."""
        cols, rows = self.inner_corners
        i, j = np.meshgrid(np.arange(cols), np.arange(rows))
        pts = np.stack([(i.ravel() + 1), (j.ravel() + 1), np.zeros(i.size)], axis=1)
        return pts * self.square_mm


BoardSpec = Annotated[CheckerboardSpec | CharucoSpec, Field(discriminator="type")]


class CameraSpec(_Model):
    id: Annotated[str, Field(min_length=1, max_length=32, pattern=r"^[A-Za-z0-9_-]+$")]
    width: Annotated[int, Field(gt=0, le=65535)]
    height: Annotated[int, Field(gt=0, le=65535)]


class TurntableSpec(_Model):
    kinematics: Kinematics = Kinematics.OUTER_AUX_X
    accuracy_arcsec: Annotated[float, Field(ge=0, le=3600)] = 8.0


class Gauge(_Model):
    """The one outside number that splits r_tb^b + r_bk^b (CONVENTIONS.md, Gauge)."""

    mount_height_mm: Annotated[float, Field(ge=-1e5, le=1e5)] | None = None
    body_origin_world_z_mm: Annotated[float, Field(ge=-1e5, le=1e5)] | None = None

    @model_validator(mode="after")
    def _exactly_one(self) -> "Gauge":
        given = [k for k in ("mount_height_mm", "body_origin_world_z_mm") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(
                "give exactly one of mount_height_mm (turntable datum h) or body_origin_world_z_mm "
                f"(caliper); got {given or 'none'}"
            )
        return self


class TurntableReading(_Model):
    main: Annotated[float, Field(allow_inf_nan=False, ge=-3600, le=3600)]
    aux: Annotated[float, Field(allow_inf_nan=False, ge=-360, le=360)]


class Frame(_Model):
    id: Annotated[str, Field(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9_.-]+$")]
    camera: str
    file: str
    kind: Literal["free", "turntable"]
    turntable_deg: TurntableReading | None = None
    exposure_us: Annotated[float, Field(gt=0, le=1e9)] | None = None
    gain_db: Annotated[float, Field(ge=-100, le=100)] | None = None
    timestamp: str | None = None
    sha256: Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")] | None = None
    note: str | None = None

    @field_validator("file")
    @classmethod
    def _relative_inside(cls, value: str) -> str:
        path = PurePosixPath(value)
        if path.is_absolute() or ".." in path.parts or "\\" in value or not value or not path.parts:
            raise ValueError(f"{value!r} must be a relative path inside the capture folder")
        if len(value) > 1024 or not value.isprintable() or any(0xD800 <= ord(c) <= 0xDFFF for c in value):
            raise ValueError(f"{value[:80]!r}: a file name of printable characters, at most 1024 of them")
        return value

    @model_validator(mode="after")
    def _readings_for_turntable(self) -> "Frame":
        if self.kind == "turntable" and self.turntable_deg is None:
            raise ValueError("a turntable frame needs turntable_deg {main, aux}")
        return self


class Manifest(_Model):
    format: str
    created: str = Field(default_factory=lambda: datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"))
    station: dict[str, Any] = Field(default_factory=dict)
    board: BoardSpec
    cameras: Annotated[list[CameraSpec], Field(min_length=1)]
    turntable: TurntableSpec = Field(default_factory=TurntableSpec)
    gauge: Gauge
    frames: list[Frame]
    truth: dict[str, Any] | None = None

    @field_validator("format")
    @classmethod
    def _supported(cls, value: str) -> str:
        if value != DATASET_FORMAT:
            raise ValueError(f"unsupported format {value!r}; this reader knows {DATASET_FORMAT!r}")
        return value

    @model_validator(mode="after")
    def _consistent(self) -> "Manifest":
        ids = [c.id for c in self.cameras]
        if len(set(ids)) != len(ids):
            raise ValueError(f"camera ids must be unique, got {ids}")
        seen: set[str] = set()
        for n, frame in enumerate(self.frames):
            if frame.camera not in ids:
                raise ValueError(f"frames[{n}] ({frame.id}): unknown camera id {frame.camera!r}; cameras are {ids}")
            if frame.id in seen:
                raise ValueError(f"frames[{n}]: duplicate frame id {frame.id!r}")
            seen.add(frame.id)
        return self

    def camera(self, camera_id: str) -> CameraSpec:
        return next(c for c in self.cameras if c.id == camera_id)

    def frames_of(self, camera_id: str, kind: str | None = None) -> list[Frame]:
        return [f for f in self.frames if f.camera == camera_id and (kind is None or f.kind == kind)]


# --- result ---------------------------------------------------------------------------

Vector3 = tuple[float, float, float]
Matrix3 = tuple[Vector3, Vector3, Vector3]


class Intrinsics(_Model):
    fx: float
    fy: float
    cx: float
    cy: float
    skew: float = 0.0
    dist: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    rms_px: float | None = None

    def camera_matrix(self) -> np.ndarray:
        return np.array([[self.fx, self.skew, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def dist_coeffs(self) -> np.ndarray:
        return np.asarray(self.dist, dtype=float)


OptionalVector3 = tuple[float | None, float | None, float | None] | None


class CameraSigma(_Model):
    """1σ of a camera's parameters, in their units (px, unitless, deg, mm).

    A σ that was not estimated (a fixed term, or a method that gives none, as method=paper for
    the extrinsics) is null, never 0: 0 would claim perfect knowledge. Result files written before
    this rule may hold 0 for such terms; readers take 0 and null alike as "unknown".
    """

    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    dist: tuple[float | None, float | None, float | None, float | None, float | None] | None = None
    euler_213_deg: OptionalVector3 = None
    rotation_body_deg: OptionalVector3 = None
    position_in_body_mm: OptionalVector3 = None

    def vector(self) -> np.ndarray:
        """(15,) fx, fy, cx, cy, k1, k2, p1, p2, k3 (px, unitless), rotation about body X, Y, Z (rad),
        position (mm): navigation's CALIBRATION_BLOCK order; NaN where not estimated."""
        def part(values: Any, n: int, scale: float = 1.0) -> list[float]:
            if values is None:
                return [np.nan] * n
            return [np.nan if v is None else float(v) * scale for v in values]
        return np.array(part([self.fx, self.fy, self.cx, self.cy], 4) + part(self.dist, 5)
                        + part(self.rotation_body_deg, 3, np.pi / 180.0) + part(self.position_in_body_mm, 3))


class CameraResult(_Model):
    intrinsics: Intrinsics
    rotation_cam_to_body: Matrix3
    euler_213_deg: Vector3
    position_in_body_mm: Vector3
    sigma: CameraSigma | None = None


class TurntableSigma(_Model):
    """1σ of C_t^w (deg) and r_wt^w (mm); null where not estimated."""

    euler_213_deg: OptionalVector3 = None
    origin_in_world_mm: OptionalVector3 = None


class TurntableResult(_Model):
    rotation_tt_to_world: Matrix3
    euler_213_deg: Vector3
    origin_in_world_mm: Vector3
    sigma: TurntableSigma | None = None


class Residuals(_Model):
    rms_px: float | None = None
    per_frame: dict[str, float] = Field(default_factory=dict)


class ResultDocument(_Model):
    format: Literal["mfns-result/1"] = RESULT_FORMAT
    method: str
    dataset: dict[str, Any] = Field(default_factory=dict)
    cameras: dict[str, CameraResult]
    turntable: TurntableResult
    body_origin_in_world_mm: Vector3
    gauge: Gauge
    residuals: Residuals = Field(default_factory=Residuals)
    rejected_frames: dict[str, str] = Field(default_factory=dict)
    warnings: list[str] = Field(default_factory=list)
    # The estimator's solution behind a freshly solved document (never serialised): what the
    # covariance sidecar (solver/uncertainty.py) is computed from. None for a document read from disk.
    _solution: Any = PrivateAttr(default=None)


class TruthFrame(_Model):
    """Per-frame truth of simulated data: the true readings and the camera's world-to-camera pose."""

    turntable_deg: TurntableReading | None = None
    rvec: Vector3
    tvec_mm: Vector3


# --- reading --------------------------------------------------------------------------

def _describe(error: ValidationError, source: str) -> str:
    lines = []
    for item in error.errors():
        where = ".".join(str(p) for p in item["loc"]) or "(top level)"
        lines.append(f"{source}: {where}: {item['msg']}")
    return "\n".join(lines)


def inside(root: Path, path: Path, what: str) -> Path:
    """``path`` resolved (symlinks followed); DatasetError naming ``what`` unless it stays inside ``root``."""
    try:
        resolved, resolved_root = path.resolve(), root.resolve()
    except (OSError, RuntimeError, ValueError) as exc:  # a symlink loop, an over-long name, a NUL byte
        raise DatasetError(f"{root / 'manifest.json'}: {what}: cannot be resolved: {exc}") from None
    if not resolved.is_relative_to(resolved_root):
        raise DatasetError(f"{root / 'manifest.json'}: {what} points outside the folder")
    return resolved


@dataclass(frozen=True)
class Dataset:
    """A validated capture folder: its root and its manifest."""

    root: Path
    manifest: Manifest
    prefetch: ImagePrefetch | None = field(default=None, compare=False, repr=False)
    """Frames read and decoded ahead (solver/image_prefetch.py); their bytes are checked here all the same."""

    def image_path(self, frame: Frame) -> Path:
        return self.root / frame.file

    def load_image(self, frame: Frame, verify_hash: bool = True) -> np.ndarray:
        """The frame's image as a 2-D grey array (uint8 or uint16). Raises DatasetError if unreadable.

        The PNG header is read and checked against the camera's declared size (and grey) before
        any pixel is decoded, so a small file whose header claims a huge image costs nothing;
        decoding is then bounded by the declared size."""
        path = self.image_path(frame)
        inside(self.root, path, f"frames[{frame.id}].file {frame.file!r}")  # again: the folder may have changed
        ahead = self.prefetch.take(path) if self.prefetch is not None else None
        if ahead is not None:
            data, decoded = ahead
        else:
            decoded = None
            try:
                data = path.read_bytes()
            except OSError as exc:
                raise DatasetError(f"{path}: cannot read image of frame {frame.id!r}: {exc.strerror}") from exc
        if verify_hash and frame.sha256 and hashlib.sha256(data).hexdigest() != frame.sha256:
            raise DatasetError(f"{path}: sha256 does not match frames[{frame.id}].sha256 in manifest.json")
        header = png_header(data)
        if header is None:
            raise DatasetError(f"{path}: not a decodable image (no PNG header; frame {frame.id!r}, {len(data)} bytes)")
        width, height, _depth, color_type = header
        if color_type != 0:
            channels = _PNG_CHANNELS.get(color_type, color_type)
            raise DatasetError(f"{path}: image has {channels} channels; DATASET.md wants grey")
        camera = next((c for c in self.manifest.cameras if c.id == frame.camera), None)
        if camera is not None and (height, width) != (camera.height, camera.width):
            raise DatasetError(f"{path}: image is {width} x {height}, camera {camera.id} is "
                               f"{camera.width} x {camera.height} (frame {frame.id!r})")
        image = decoded if decoded is not None else decode_frame(data)
        if image is None:
            raise DatasetError(f"{path}: not a decodable image (frame {frame.id!r}, {len(data)} bytes)")
        if image.shape != (height, width):  # pragma: no cover - the decoder keeps to the header
            raise DatasetError(f"{path}: decoded {image.shape[1]} x {image.shape[0]}, its header says "
                               f"{width} x {height} (frame {frame.id!r})")
        return image

    def check_image_sizes(self) -> None:
        """DatasetError when every image of a camera has a PNG header of another size than the
        camera's declared one: the manifest, not the frames, is wrong (reads 33 bytes per image)."""
        for camera in self.manifest.cameras:
            sizes = []
            for frame in self.manifest.frames_of(camera.id):
                try:
                    with open(self.image_path(frame), "rb") as fh:
                        header = png_header(fh.read(PNG_HEADER_BYTES))
                except OSError:
                    return  # unreadable images are rejected one by one, with the reason
                if header is None:
                    return
                sizes.append(header[:2])
            if sizes and all(size != (camera.width, camera.height) for size in sizes):
                w, h = max(set(sizes), key=sizes.count)
                raise DatasetError(f"{self.root / 'manifest.json'}: cameras: camera {camera.id} is declared "
                                   f"{camera.width} x {camera.height} but none of its {len(sizes)} images is that "
                                   f"size (most are {w} x {h})")

    def truth_frames(self) -> dict[str, TruthFrame]:
        """Per-frame truth (simulated data only; a solver never reads it)."""
        frames = (self.manifest.truth or {}).get("frames", {})
        return {k: TruthFrame.model_validate(v) for k, v in frames.items()}

    def truth_result(self) -> ResultDocument | None:
        truth = self.manifest.truth
        if not truth:
            return None
        return ResultDocument.model_validate({k: v for k, v in truth.items() if k != "frames"})


_PNG_CHANNELS = {2: 3, 3: 3, 4: 2, 6: 4}  # colour type -> channels once decoded


def _json_text(text: str, source: str) -> Any:
    """JSON text parsed; DatasetError naming ``source`` for bad or too deeply nested JSON."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{source}: not valid JSON: {exc}") from None
    except RecursionError:
        raise DatasetError(f"{source}: not valid JSON: nested too deeply") from None


def parse_manifest(data: Any, source: str = "manifest.json") -> Manifest:
    """Validate a manifest already parsed from JSON; errors name ``source`` and the field."""
    if not isinstance(data, dict):
        raise DatasetError(f"{source}: top level must be a JSON object")
    try:
        return Manifest.model_validate(data)
    except ValidationError as exc:
        raise DatasetError(_describe(exc, source)) from None


def load_dataset(folder: str | os.PathLike[str], check_images: bool = True,
                 prefetch: ImagePrefetch | None = None) -> Dataset:
    """Read and validate a capture folder. With ``check_images`` every listed image must exist inside it.

    ``prefetch``: an ``ImagePrefetch`` of this folder started earlier; ``load_image`` takes its frames
    from it (and checks their bytes as its own)."""
    root = Path(folder)
    manifest_path = root / "manifest.json"
    if manifest_path.is_symlink():
        inside(root, manifest_path, "manifest.json")  # a link to a file elsewhere is not this folder's
    try:
        text = manifest_path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DatasetError(f"{manifest_path}: missing; a capture folder holds manifest.json and images/") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{manifest_path}: cannot read: {exc}") from None
    data = _json_text(text, str(manifest_path))
    try:
        manifest = parse_manifest(data, str(manifest_path))
    except RecursionError:  # pragma: no cover - json.loads refuses such nesting first
        raise DatasetError(f"{manifest_path}: nested too deeply") from None
    dataset = Dataset(root=root, manifest=manifest, prefetch=prefetch)
    if check_images:
        for n, frame in enumerate(manifest.frames):
            path = inside(root, dataset.image_path(frame), f"frames[{n}].file {frame.file!r}")
            try:
                is_file = path.is_file()
            except OSError as exc:  # e.g. a name too long for the file system
                raise DatasetError(f"{manifest_path}: frames[{n}].file {frame.file!r}: {exc.strerror}") from None
            if not is_file:
                raise DatasetError(f"{manifest_path}: frames[{n}].file: missing image {frame.file!r} (frame {frame.id!r})")
        dataset.check_image_sizes()
    return dataset


def load_result(path: str | os.PathLike[str]) -> ResultDocument:
    """Read a result.json; errors name the file and the field."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{p}: cannot read result: {exc}") from None
    data = _json_text(text, str(p))
    try:
        return ResultDocument.model_validate(data)
    except ValidationError as exc:
        raise DatasetError(_describe(exc, str(p))) from None


# --- writing --------------------------------------------------------------------------

def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file, fsync'd, then renamed: never half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def encode_png(image: np.ndarray) -> bytes:
    """Lossless PNG of an 8- or 16-bit grey image."""
    if image.ndim != 2 or image.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"want a 2-D uint8 or uint16 image, got {image.dtype} {image.shape}")
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def decode_png(data: bytes) -> np.ndarray:
    """The grey image (uint8 or uint16) of PNG bytes; ValueError if they are not a PNG."""
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError("not a decodable image")
    return image


def to_json(model: BaseModel) -> bytes:
    """JSON of a manifest or result, keys without a value left out; but a result's σ blocks keep
    their nulls, so a σ not estimated reads as null (DATASET.md), not as a missing key."""
    data = model.model_dump(mode="json", exclude_none=True)
    if isinstance(model, ResultDocument):
        for cid, cam in model.cameras.items():
            if cam.sigma is not None:
                data["cameras"][cid]["sigma"] = cam.sigma.model_dump(mode="json")
        if model.turntable.sigma is not None:
            data["turntable"]["sigma"] = model.turntable.sigma.model_dump(mode="json")
    return (json.dumps(data, indent=2, ensure_ascii=False, allow_nan=False) + "\n").encode()


class DatasetWriter:
    """Writes a capture folder frame by frame; each image is written, fsync'd and hashed before it is listed."""

    def __init__(self, folder: str | os.PathLike[str], manifest: Manifest) -> None:
        self.root = Path(folder)
        self.manifest = manifest
        self.root.mkdir(parents=True, exist_ok=True)

    def add_frame(self, frame: Frame, image: np.ndarray) -> Frame:
        """Write ``image`` as the frame's PNG and list the frame with its sha256."""
        return self.add_encoded(frame, encode_png(image))

    def add_encoded(self, frame: Frame, data: bytes) -> Frame:
        """Write already encoded image bytes as the frame's file and list the frame with its sha256."""
        write_atomic(self.root / frame.file, data)
        stored = frame.model_copy(update={"sha256": hashlib.sha256(data).hexdigest()})
        self.manifest.frames.append(stored)
        return stored

    def finish(self) -> Path:
        """Validate and write manifest.json; returns its path."""
        parse_manifest(self.manifest.model_dump(mode="json", exclude_none=True), str(self.root / "manifest.json"))
        path = self.root / "manifest.json"
        write_atomic(path, to_json(self.manifest))
        return path


def frame_file(camera_id: str, frame_id: str) -> str:
    """DATASET.md's image path for a frame."""
    return f"images/{camera_id}/{frame_id}.png"
