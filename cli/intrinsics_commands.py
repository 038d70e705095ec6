"""``mfns intrinsics``: calibrate one plain camera from checkerboard images (Zhang's method).

Detects the board in every image (in parallel, progress on stderr), calibrates, and prints a
summary or, with ``--json``, exactly one JSON object on stdout. Exit codes: 0 done, 1 calibration
impossible (too few usable images, degenerate views), 2 bad arguments or an unreadable image.
"""

from __future__ import annotations

import json
import sys
from enum import Enum
from pathlib import Path

import cv2
import numpy as np
import typer

from solver.dataset import CheckerboardSpec
from solver.detection import DEFAULT_MIN_SHARPNESS, detect_many, require_orientable
from solver.intrinsics import (
    CLUSTER_TEST_LEVEL, SIGMA_NAMES, CalibrationError, calibrate_intrinsics, intrinsics_covariance,
)
from solver.uncertainty import DEFAULT_THRESHOLD_PX, ProjectionUncertainty, mean_frames_projection_uncertainty


class Method(str, Enum):
    classic = "classic"
    sb = "sb"


class OriginSquare(str, Enum):
    black = "black"
    white = "white"


class UnreadableImage(Exception):
    def __init__(self, path: Path, why: str) -> None:
        super().__init__(f"{path}: {why}")
        self.path = path


def parse_board(text: str) -> tuple[int, int]:
    """'9x6' -> (9, 6): inner corners, columns x rows."""
    parts = text.lower().replace("×", "x").split("x")
    try:
        cols, rows = (int(p) for p in parts)
    except ValueError:
        raise typer.BadParameter(f"{text!r}: want inner corners as COLUMNSxROWS, e.g. 9x6") from None
    if cols < 2 or rows < 2:
        raise typer.BadParameter(f"{text!r}: need at least 2 x 2 inner corners")
    return cols, rows


def read_image(path: Path) -> np.ndarray:
    """An image file as an array (grey, colour or 16-bit as stored); UnreadableImage names the file."""
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise UnreadableImage(path, f"cannot read: {exc.strerror or exc}") from None
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None:
        raise UnreadableImage(path, "not a decodable image")
    return image


def _names(paths: list[Path]) -> list[str]:
    """File names as the keys of the report; the paths as given where two names clash."""
    names = [p.name for p in paths]
    return [p.name if names.count(p.name) == 1 else str(p) for p in paths]


def _fail(message: str, code: int) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def intrinsics(
    images: list[Path] = typer.Argument(..., help="checkerboard images of one camera"),
    board: str = typer.Option(..., "--board", help="inner corners COLUMNSxROWS, e.g. 9x6"),
    square: float = typer.Option(..., "--square", help="square side, mm"),
    fix_aspect_ratio: bool = typer.Option(False, "--fix-aspect-ratio", help="keep fx = fy (CALIB_FIX_ASPECT_RATIO)"),
    method: Method = typer.Option(Method.classic, "--method", help="corner detector"),
    origin_square: OriginSquare = typer.Option(OriginSquare.black, "--origin-square",
                                               help="colour of the square diagonal to corner (0, 0)"),
    min_sharpness: float = typer.Option(DEFAULT_MIN_SHARPNESS, "--min-sharpness",
                                        help="reject images whose sharpness (1 / edge width, 1/px) is lower"),
    workers: int = typer.Option(0, "--workers", help="detection threads (0: one per core)"),
    distance: float = typer.Option(0.0, "--distance", help="depth (mm) of the projection uncertainty; "
                                                           "0: the boards' median depth"),
    valid_threshold: float = typer.Option(DEFAULT_THRESHOLD_PX, "--valid-threshold",
                                          help="valid-intrinsics region: projection 1σ at most this, px"),
    systematic_check: bool = typer.Option(True, "--systematic-check/--no-systematic-check",
                                          help="view-clustered check that inflates a σ the views disagree beyond"),
    board_sag: bool = typer.Option(False, "--board-sag", help="estimate the board's sag (two-parameter paraboloid, mm)"),
    per_view_noise: bool = typer.Option(False, "--per-view-noise", help="weight each view by its own corner σ"),
    as_json: bool = typer.Option(False, "--json", help="print one JSON object on stdout"),
) -> None:
    """Calibrate a plain camera's intrinsics (fx, fy, cx, cy, k1, k2, p1, p2, k3) from board images."""
    cols, rows = parse_board(board)
    if not square > 0:
        _fail(f"--square must be a positive length in mm, got {square}", 2)
    spec = CheckerboardSpec(inner_corners=(cols, rows), square_mm=square, origin_square=origin_square.value)
    try:
        require_orientable(spec)
    except ValueError as exc:
        _fail(str(exc), 2)
    for path in images:
        if not path.is_file():
            _fail(f"{path}: no such image file", 2)

    names = _names(images)
    sizes: dict[str, tuple[int, int]] = {}

    def loader(name: str, path: Path):
        def load() -> np.ndarray:
            image = read_image(path)
            sizes[name] = (image.shape[1], image.shape[0])
            return image
        return load

    def progress(done: int, total: int) -> None:
        sys.stderr.write(f"\rdetecting {done}/{total} images")
        if done == total:
            sys.stderr.write("\n")
        sys.stderr.flush()

    try:
        detections = detect_many([(n, loader(n, p)) for n, p in zip(names, images)], spec,
                                 workers=workers or None, progress=progress,
                                 method=method.value, min_sharpness=min_sharpness)
    except UnreadableImage as exc:
        sys.stderr.write("\n")
        _fail(str(exc), 2)

    distinct = sorted(set(sizes.values()))
    if len(distinct) > 1:
        listing = ", ".join(f"{n} {w}x{h}" for n, (w, h) in sizes.items())
        _fail(f"images differ in size ({listing}); calibrate one camera at a time", 2)
    width, height = distinct[0]
    rejected = {n: d.reason for n, d in detections.items() if not d.ok}
    views = {n: (d.object_points, d.image_points) for n, d in detections.items() if d.ok}
    try:
        result = calibrate_intrinsics(views, (width, height), fix_aspect_ratio=fix_aspect_ratio,
                                      systematic_check=systematic_check, board_sag=board_sag,
                                      per_view_noise=per_view_noise)
    except CalibrationError as exc:
        message = f"{exc} ({len(views)} of {len(images)} images usable)"
        if as_json:
            typer.echo(json.dumps({"error": message, "rejected": rejected}))
        typer.echo(f"error: {message}", err=True)
        for n, why in rejected.items():
            typer.echo(f"  rejected {n}: {why}", err=True)
        raise typer.Exit(1) from None

    try:
        covariance, projection = projection_uncertainty(result, views, distance, valid_threshold)
    except (np.linalg.LinAlgError, ValueError) as exc:  # singular normal matrix: say so, claim nothing
        covariance, projection = None, None
        typer.echo(f"warning: no covariance or projection uncertainty: {exc}", err=True)
    if as_json:
        typer.echo(json.dumps({
            "fx": result.fx, "fy": result.fy, "cx": result.cx, "cy": result.cy,
            "dist": [float(v) for v in result.dist], "rms_px": result.rms_px,
            "per_view_rms_px": result.per_view_rms_px, "rejected": rejected,
            "image_size": [width, height], "sigma": result.sigma,
            "covariance": covariance, "projection_uncertainty": projection.to_json() if projection else None,
            "systematic_check": {"jackknife_ratios": result.jackknife_ratios, "view_test_z": result.view_test_z,
                                 "view_cluster_ratios": result.view_cluster_ratios,
                                 "view_cluster_dof": result.view_cluster_dof, "sigma_scales": result.sigma_scales},
            "board_sag_mm": _sag_json(result), "view_sigma_px": result.view_sigma_px,
        }, allow_nan=False))
        return
    typer.echo(_summary(result, spec, method.value, len(images), rejected))
    inflated = {k: f for k, f in (result.sigma_scales or {}).items() if f > 1.0}
    if inflated:
        typer.echo("σ inflated by the view-clustered check (the views disagree beyond the corners' scatter, "
                   f"χ² test at {100 * CLUSTER_TEST_LEVEL:g} %): " + ", ".join(f"{k} x{f:.2f}" for k, f in inflated.items()))
    if result.board_sag_mm is not None:
        (sx, sy), (ux, uy) = result.board_sag_mm, result.board_sag_sigma_mm
        typer.echo(f"board sag at the centre (mm, along the board's +Z): s_x {sx:+.3f} ± {ux:.3f}, "
                   f"s_y {sy:+.3f} ± {uy:.3f}")
    p = projection.summary() if projection else None
    if p is not None and p["median_observed_px"] is not None:
        typer.echo(f"projection 1σ at {p['distance_mm']:.0f} mm depth: median {p['median_observed_px']:.3f} px, "
                   f"max {p['max_observed_px']:.3f} px where the boards were; valid-intrinsics region "
                   f"(1σ <= {p['threshold_px']:g} px): {100 * p['valid_fraction']:.0f} % of the image")


def projection_uncertainty(result, views, distance_mm: float, threshold_px: float  # noqa: ANN001
                           ) -> tuple[dict, ProjectionUncertainty]:
    """The estimated intrinsics' covariance (fixed terms left out) and the projection uncertainty
    over the image, mrcal's mean-frames reference (solver/uncertainty.py)."""
    cov, names = intrinsics_covariance(result, views)
    w, h = result.image_size
    depth = distance_mm if distance_mm > 0 else float(np.median([result.tvecs[n][2] for n in names]))
    intr = np.r_[result.fx, result.fy, result.cx, result.cy, result.dist]
    projection = mean_frames_projection_uncertainty(
        intr, [result.rvecs[n] for n in names], [result.tvecs[n] for n in names], cov, w, h, depth,
        [views[n][1] for n in names], threshold_px)
    free = [i for i in range(9) if cov[i, i] > 0]
    return {"parameters": [SIGMA_NAMES[i] for i in free], "units": ["px" if i < 4 else "1" for i in free],
            "matrix": cov[np.ix_(free, free)].tolist()}, projection


def _sag_json(result) -> dict | None:  # noqa: ANN001
    """The board's estimated sag (solver/board_shape.py) for --json; None when not estimated."""
    if result.board_sag_mm is None:
        return None
    return {"s_x": result.board_sag_mm[0], "s_y": result.board_sag_mm[1],
            "sigma_s_x": result.board_sag_sigma_mm[0], "sigma_s_y": result.board_sag_sigma_mm[1],
            "extent_mm": list(result.board_extent)}


def _summary(result, spec: CheckerboardSpec, method: str, n_images: int, rejected: dict[str, str]) -> str:
    s = result.sigma or {}

    def pm(key: str, digits: int = 3) -> str:
        return f" ± {s[key]:.{digits}f}" if s.get(key) is not None else ""  # None: not estimated

    w, h = result.image_size
    lines = [
        f"{n_images} images, {len(result.per_view_rms_px)} used, {len(rejected)} rejected "
        f"(board {spec.columns}x{spec.rows} inner corners, {spec.square_mm:g} mm squares, {method} detector)",
        f"image size  {w} x {h} px",
        f"fx  {result.fx:10.3f}{pm('fx')} px",
        f"fy  {result.fy:10.3f}{pm('fy')} px",
        f"cx  {result.cx:10.3f}{pm('cx')} px",
        f"cy  {result.cy:10.3f}{pm('cy')} px",
        "dist  " + "  ".join(f"{k} {v:+.6f}" for k, v in zip(("k1", "k2", "p1", "p2", "k3"), result.dist)),
        f"RMS  {result.rms_px:.4f} px",
        "per-view RMS (px):",
    ]
    worst = max(result.per_view_rms_px.values())
    for name, err in result.per_view_rms_px.items():
        lines.append(f"  {name:<24} {err:.4f}{'  <- worst' if err == worst else ''}")
    if rejected:
        lines.append("rejected:")
        lines += [f"  {name:<24} {why}" for name, why in rejected.items()]
    return "\n".join(lines)


def register(app: typer.Typer) -> None:
    app.command("intrinsics")(intrinsics)
