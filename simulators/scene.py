"""The simulated station's ground truth: body, cameras, turntable, fixed board, beacons, laser.

A scenario is a data file in ``simulators/scenarios/`` (``paper``, ``paper-misaligned``) or is
drawn by :func:`random_scenario`. Frames and symbols as ../shared/design/CONVENTIONS.md:
C_k^b and r_bk^b per camera, C_t^w and r_wt^w of the turntable, the mount height h.
Degrees and millimetres throughout.
"""

from __future__ import annotations

import tomllib
from importlib import resources
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from solver.camera import PinholeCamera
from solver.dataset import (
    CameraResult, CameraSpec, CheckerboardSpec, Gauge, Intrinsics, ResultDocument, TurntableResult, TurntableSpec,
)
from solver.frames import (
    C_b_t, Kinematics, Mat3, Vec3, body_origin_in_world, camera_pose_in_world, euler213_to_matrix, matrix_to_euler213,
)
from solver.planning import MountedCamera, StationGeometry

Triple = tuple[float, float, float]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class OpticsSettings(_Strict):
    """One camera's optics and sensor beyond the scenario's RenderSettings (all neutral by default).

    Applied by the renderer in this order: the board's reflectance times the light on it
    (``illumination_gradient``: a linear ramp over the board plane, ±g at the board's ends along
    ``illumination_direction_deg``, measured from the board's X_w towards Y_w), the lens blur
    (``blur_sigma_px``, Gaussian σ px; None: the RenderSettings' value), veiling glare
    (``contrast``: grey levels pulled towards the mid level (black + white) / 2 by this factor,
    1 = none), ``vignetting`` (brightness times 1 - v (r / r_corner)², r the distance from the
    principal point, r_corner the farthest image corner's: a fraction v lost in the corners),
    the exposure, then shot noise (Poisson in electrons at ``electrons_per_dn`` e-/DN on the 8-bit
    scale; None: none) and read noise (``read_noise_dn``; None: the RenderSettings' value).
    """

    blur_sigma_px: float | None = Field(default=None, ge=0.0)
    illumination_gradient: float = Field(default=0.0, ge=0.0, lt=1.0)
    illumination_direction_deg: float = 30.0
    contrast: float = Field(default=1.0, gt=0.0, le=1.0)
    vignetting: float = Field(default=0.0, ge=0.0, lt=1.0)
    electrons_per_dn: float | None = Field(default=None, gt=0.0)
    read_noise_dn: float | None = Field(default=None, ge=0.0)

    @property
    def neutral(self) -> bool:
        """True when these optics change nothing the RenderSettings give (the default render)."""
        return self == OpticsSettings()


OPTICS_PRESETS: dict[str, OpticsSettings] = {
    "sharp": OpticsSettings(),
    "harsh": OpticsSettings(blur_sigma_px=1.3, illumination_gradient=0.15, contrast=0.5, vignetting=0.35,
                            electrons_per_dn=16.0, read_noise_dn=1.5),
}
"""Named optics: ``sharp`` (the RenderSettings alone) and ``harsh`` (defocus blur σ 1.3 px, ±15 %
light across the board, half the contrast, 35 % vignetting, shot noise at 16 e-/DN, 1.5 DN read noise)."""


class CameraTruth(_Strict):
    id: str
    width: int = 1280
    height: int = 1024
    fx: float
    fy: float
    cx: float
    cy: float
    skew: float = 0.0
    dist: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    euler_213_deg: Triple
    """C_k^b as Euler 2-1-3."""
    r_bk_b_mm: Triple
    optics: Literal["sharp", "harsh"] | OpticsSettings = "sharp"
    """The camera's optics: a preset name of OPTICS_PRESETS or explicit OpticsSettings."""

    @property
    def optics_settings(self) -> OpticsSettings:
        return OPTICS_PRESETS[self.optics] if isinstance(self.optics, str) else self.optics

    @property
    def C_k_b(self) -> Mat3:
        return euler213_to_matrix(self.euler_213_deg)

    @property
    def r_bk_b(self) -> Vec3:
        return np.asarray(self.r_bk_b_mm, dtype=float)

    @property
    def intrinsics(self) -> Intrinsics:
        return Intrinsics(fx=self.fx, fy=self.fy, cx=self.cx, cy=self.cy, skew=self.skew, dist=self.dist)

    @property
    def pinhole(self) -> PinholeCamera:
        return PinholeCamera.from_intrinsics(self.intrinsics, self.width, self.height)


class TurntableTruth(_Strict):
    euler_213_deg: Triple
    """C_t^w as Euler 2-1-3 (alpha, beta, gamma)."""
    r_wt_w_mm: Triple
    """Turntable origin in the board frame, after any board shift."""
    mount_height_mm: float
    accuracy_arcsec: float = 8.0
    kinematics: Kinematics = Kinematics.OUTER_AUX_X
    main_limits_deg: tuple[float, float] = (-360.0, 360.0)
    aux_limits_deg: tuple[float, float] = (-95.0, 95.0)
    max_speed_deg_s: float = 20.0
    accel_deg_s2: float = 10.0
    settle_s: float = 0.3
    axis_nonorthogonality_deg: float = 0.0
    """ε: the main axis leans by this much from 90° to the auxiliary axis (0 for an ideal table)."""

    @property
    def C_t_w(self) -> Mat3:
        return euler213_to_matrix(self.euler_213_deg)

    @property
    def r_wt_w(self) -> Vec3:
        return np.asarray(self.r_wt_w_mm, dtype=float)


class BoardTruth(_Strict):
    """The calibration board: a checkerboard or a ChArUco board, with a white margin around its squares.

    Checkerboard: ``inner_corners`` (columns, rows), frame of DATASET.md (inner corner (i, j) at
    (i·s, j·s, 0); squares over [-s, cols·s] x [-s, rows·s]; the square diagonal to (0, 0) is
    ``origin_square``). ChArUco (``type="charuco"``): ``squares`` (columns, rows of squares),
    ``marker_mm`` and ``dictionary``; the frame is OpenCV's for that board (squares over
    [0, cols·s] x [0, rows·s], the square at the origin black, chessboard corner id k at
    ((k % (cols-1) + 1)·s, (k // (cols-1) + 1)·s, 0)); ``inner_corners`` is then squares - 1,
    filled in when not given (set ``squares`` through the constructor, not ``model_copy``).
    """

    type: Literal["checkerboard", "charuco"] = "checkerboard"
    inner_corners: tuple[int, int] = (11, 8)
    square_mm: float = 15.0
    origin_square: Literal["black", "white"] = "black"
    border_squares: float = 1.0
    """White margin around the outer squares, in squares."""
    squares: tuple[int, int] | None = None
    """ChArUco only: columns, rows of squares."""
    marker_mm: float | None = None
    """ChArUco only: side of a marker (black border included), centred in its white square."""
    dictionary: str | None = None
    """ChArUco only: OpenCV predefined dictionary name; DICT_5X5_100 when not given."""

    def model_post_init(self, __context) -> None:  # checks and fills (no decorator imports needed)
        if self.square_mm <= 0:
            raise ValueError(f"square_mm must be > 0, got {self.square_mm}")
        if self.type == "checkerboard":
            extra = [k for k in ("squares", "marker_mm", "dictionary") if getattr(self, k) is not None]
            if extra:
                raise ValueError(f"{', '.join(extra)}: ChArUco fields, not for a checkerboard (type='charuco')")
            return
        import cv2  # local: keeps this class self-contained
        if self.squares is None or self.marker_mm is None:
            raise ValueError("a ChArUco board needs squares (columns, rows) and marker_mm")
        cols, rows = self.squares
        if cols < 3 or rows < 3:
            raise ValueError(f"a ChArUco board needs at least 3 x 3 squares, got {cols} x {rows}")
        if not 0 < self.marker_mm < self.square_mm:
            raise ValueError(f"marker_mm must lie in (0, square_mm = {self.square_mm}), got {self.marker_mm}")
        if self.dictionary is None:
            self.dictionary = "DICT_5X5_100"
        code = getattr(cv2.aruco, self.dictionary, None) if self.dictionary.startswith("DICT_") else None
        if not isinstance(code, int):
            raise ValueError(f"unknown ArUco dictionary {self.dictionary!r}; use a predefined one such as DICT_5X5_100")
        available = cv2.aruco.getPredefinedDictionary(code).bytesList.shape[0]
        needed = cols * rows // 2
        if needed > available:
            raise ValueError(f"{cols} x {rows} squares need {needed} markers; {self.dictionary} has {available}")
        if self.origin_square != "black":
            raise ValueError("a ChArUco board's origin square is black (OpenCV's layout); origin_square must be 'black'")
        if "inner_corners" not in self.model_fields_set:
            self.inner_corners = (cols - 1, rows - 1)
        elif tuple(self.inner_corners) != (cols - 1, rows - 1):
            raise ValueError(f"inner_corners {tuple(self.inner_corners)} disagree with squares {cols} x {rows}")

    @property
    def spec(self) -> "CheckerboardSpec | CharucoSpec":
        if self.type == "charuco":
            from solver.dataset import CharucoSpec
            return CharucoSpec(type="charuco", squares=self.squares, square_mm=self.square_mm,
                               marker_mm=self.marker_mm, dictionary=self.dictionary)
        return CheckerboardSpec(inner_corners=self.inner_corners, square_mm=self.square_mm,
                                origin_square=self.origin_square)

    def outline_w(self) -> np.ndarray:
        """The four outer corners of the squares (not the white margin), (4, 3) mm in the board frame."""
        return self.spec.outline_w()


class LaserTruth(_Strict):
    """A point laser on the turntable platform (paper Appendix A.3), in body coordinates."""

    origin_b_mm: Triple = (20.0, 30.0, 20.0)
    direction_b: Triple = (0.0, 0.0, 1.0)
    """Beam direction (m, n, 1) in the body frame; m = 0 gives a trace parallel to Y_t."""


class Beacon(_Strict):
    id: int
    position_mm: Triple
    """In the navigation world frame (turntable-centred, SCENARIO.md)."""


class NavigationSettings(_Strict):
    """The Section 5 experiment (scenario ``paper-navigation``): the body turns about Z_t at aux 0.

    The beacon frame n is the turntable frame moved up to O_b at the zero pose (the platform
    centre): axes parallel to the turntable's, so at main angle Ω the body's pose in it is
    C_b^n = Rz(Ω), O_b = (0, 0, 0), and C_w^b (the paper's) has Euler 2-1-3 (0, 0, Ω).
    """

    headings_deg: list[float] = Field(default_factory=lambda: [10.0 * k for k in range(36)])
    beacons_lit: bool = False
    """Whether the simulated station's cameras see the beacons (lit LEDs) in every frame."""
    exposure: float = 1.0
    """Exposure factor of the navigation frames (1: the renderer's nominal levels)."""


class CaptureSettings(_Strict):
    turntable_frames: int = 11
    free_frames: int = 10
    margin_px: float = 40.0
    free_distance_mm: tuple[float, float] = (300.0, 600.0)
    free_tilt_deg: float = 35.0


class RenderSettings(_Strict):
    black_dn: float = 30.0
    white_dn: float = 210.0
    background_dn: float = 90.0
    read_noise_dn: float = 1.0
    blur_sigma_px: float = 0.6
    bit_depth: Literal[8, 16] = 8


class Scenario(_Strict):
    name: str
    note: str = ""
    cameras: Annotated[list[CameraTruth], Field(min_length=1)]
    turntable: TurntableTruth
    board: BoardTruth = Field(default_factory=BoardTruth)
    laser: LaserTruth = Field(default_factory=LaserTruth)
    beacons: list[Beacon] = Field(default_factory=list)
    beacon_sigma_mm: float = 0.0
    corner_noise_px: float = 0.1
    capture: CaptureSettings = Field(default_factory=CaptureSettings)
    render: RenderSettings = Field(default_factory=RenderSettings)
    navigation: NavigationSettings = Field(default_factory=NavigationSettings)

    def camera(self, camera_id: str) -> CameraTruth:
        return next(c for c in self.cameras if c.id == camera_id)

    @property
    def camera_ids(self) -> list[str]:
        return [c.id for c in self.cameras]

    def geometry(self) -> StationGeometry:
        """The station as the capture planner sees it (here: the truth)."""
        tt = self.turntable
        return StationGeometry(
            cameras={c.id: MountedCamera(c.pinhole, c.C_k_b, c.r_bk_b) for c in self.cameras},
            C_t_w=tt.C_t_w, r_wt_w=tt.r_wt_w, mount_height_mm=tt.mount_height_mm,
            board_outline_w=self.board.outline_w(), kinematics=tt.kinematics,
            main_limits_deg=tt.main_limits_deg, aux_limits_deg=tt.aux_limits_deg,
        )

    def camera_pose(self, camera_id: str, main_deg: float, aux_deg: float) -> tuple[Mat3, Vec3]:
        """True (C_k^w, r_wk^w) at true turntable angles."""
        tt, cam = self.turntable, self.camera(camera_id)
        return camera_pose_in_world(tt.C_t_w, tt.r_wt_w,
                                    C_b_t(main_deg, aux_deg, tt.kinematics, tt.axis_nonorthogonality_deg),
                                    tt.mount_height_mm, cam.C_k_b, cam.r_bk_b)

    @property
    def beacons_w(self) -> np.ndarray:
        """The beacons' listed (surveyed) positions (N, 3) mm in the beacon frame."""
        return np.array([b.position_mm for b in self.beacons], dtype=float).reshape(-1, 3)

    def true_beacons_w(self, seed: int) -> np.ndarray:
        """Where the beacons truly are (N, 3) mm: the listed positions plus the survey error,
        N(0, beacon_sigma_mm²) per axis, drawn from ``seed``."""
        rng = np.random.default_rng([seed, 7])
        return self.beacons_w + self.beacon_sigma_mm * rng.standard_normal(self.beacons_w.shape)

    def navigation_camera_pose(self, camera_id: str, main_deg: float) -> tuple[Mat3, Vec3]:
        """Camera k's true pose (C_k^n, r_nk^n mm) in the beacon frame with the main axis at ``main_deg``
        (aux 0): C_k^n = Rz(main) C_k^b, r_nk^n = Rz(main) r_bk^b (NavigationSettings)."""
        cam = self.camera(camera_id)
        C_b_n = C_b_t(main_deg, 0.0, self.turntable.kinematics)
        return C_b_n @ cam.C_k_b, C_b_n @ cam.r_bk_b

    def with_optics(self, optics: "str | OpticsSettings") -> "Scenario":
        """This station with every camera's optics set to ``optics`` (a preset name or OpticsSettings)."""
        return self.model_copy(update={"cameras": [
            CameraTruth.model_validate({**c.model_dump(), "optics": optics}) for c in self.cameras]})

    def with_brisk_turntable(self) -> "Scenario":
        """This station with a turntable at 90 deg/s, 400 deg/s² that settles in 0.05 s, for tests and
        demonstrations that should not wait on the real table's 20 deg/s (the geometry is unchanged)."""
        return self.model_copy(update={"turntable": self.turntable.model_copy(
            update={"max_speed_deg_s": 90.0, "accel_deg_s2": 400.0, "settle_s": 0.05})})

    def truth_result(self) -> ResultDocument:
        """The scenario's truth as a DATASET.md result document (method ``truth``)."""
        tt = self.turntable
        cameras = {
            c.id: CameraResult(
                intrinsics=c.intrinsics,
                rotation_cam_to_body=tuple(map(tuple, c.C_k_b.tolist())),
                euler_213_deg=c.euler_213_deg,
                position_in_body_mm=c.r_bk_b_mm,
            )
            for c in self.cameras
        }
        return ResultDocument(
            method="truth",
            cameras=cameras,
            turntable=TurntableResult(
                rotation_tt_to_world=tuple(map(tuple, tt.C_t_w.tolist())),
                euler_213_deg=tt.euler_213_deg,
                origin_in_world_mm=tt.r_wt_w_mm,
            ),
            body_origin_in_world_mm=tuple(body_origin_in_world(tt.C_t_w, tt.r_wt_w, tt.mount_height_mm).tolist()),
            gauge=Gauge(mount_height_mm=tt.mount_height_mm),
        )

    def camera_specs(self) -> list[CameraSpec]:
        """Manifest camera entries; each carries its nominal installation (angles rounded to 90°)
        for the Euler branch choice, as a real station's file would."""
        return [CameraSpec(id=c.id, width=c.width, height=c.height,
                           nominal_euler_213_deg=[float(90.0 * round(a / 90.0)) for a in c.euler_213_deg])
                for c in self.cameras]

    def turntable_spec(self) -> TurntableSpec:
        return TurntableSpec(kinematics=self.turntable.kinematics, accuracy_arcsec=self.turntable.accuracy_arcsec)


# --- loading --------------------------------------------------------------------------

SCENARIO_FILES = ("paper", "paper-misaligned", "paper-navigation")


def load_scenario(name: str, seed: int = 0) -> Scenario:
    """A scenario by name: a data file in simulators/scenarios/, or ``random`` (drawn from ``seed``)."""
    if name == "random":
        return random_scenario(seed)
    if name not in SCENARIO_FILES:
        raise ValueError(f"unknown scenario {name!r}; known: {', '.join(SCENARIO_FILES + ('random',))}")
    text = resources.files("simulators").joinpath("scenarios", f"{name}.toml").read_text(encoding="utf-8")
    return Scenario.model_validate(tomllib.loads(text))


def random_scenario(seed: int) -> Scenario:
    """A plausible station drawn from ``seed``: the paper's layout with every number perturbed.

    Intrinsics within a few per cent, installation angles within ±2° of the nominal axes,
    camera positions within ±15 mm, C_t^w within ±0.5° (an aligned table), board offset
    within ±20 mm, mount height 80..140 mm.
    """
    rng = np.random.default_rng(seed)
    base = load_scenario("paper")
    cams = []
    for c in base.cameras:
        f = c.fx * rng.uniform(0.95, 1.05)
        cams.append(c.model_copy(update={
            "fx": f, "fy": f * rng.uniform(0.998, 1.002),
            "cx": c.width / 2 + rng.uniform(-20, 20), "cy": c.height / 2 + rng.uniform(-20, 20),
            "dist": (float(rng.uniform(-0.2, -0.05)), float(rng.uniform(0.0, 0.2)),
                     float(rng.normal(0, 5e-4)), float(rng.normal(0, 5e-4)), 0.0),
            "euler_213_deg": tuple(float(x) for x in np.asarray(c.euler_213_deg) + rng.uniform(-2, 2, 3)),
            "r_bk_b_mm": tuple(float(x) for x in np.asarray(c.r_bk_b_mm) + rng.uniform(-15, 15, 3)),
        }))
    tt = base.turntable
    turntable = tt.model_copy(update={
        "euler_213_deg": tuple(float(x) for x in rng.uniform(-0.5, 0.5, 3)),
        "r_wt_w_mm": tuple(float(x) for x in np.asarray(tt.r_wt_w_mm) + np.r_[rng.uniform(-20, 20, 2), rng.uniform(-30, 30)]),
        "mount_height_mm": float(rng.uniform(80, 140)),
    })
    return base.model_copy(update={
        "name": f"random-{seed}", "note": f"drawn by random_scenario({seed}) around the paper station",
        "cameras": cams, "turntable": turntable,
    })


def nominal_euler(C: Mat3, nominal: Triple) -> Triple:
    """Euler 2-1-3 of C on the branch nearest a nominal installation."""
    return tuple(float(x) for x in matrix_to_euler213(C, nominal))
