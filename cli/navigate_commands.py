"""``mfns navigate``: the body's pose in the beacon frame from one synchronised capture of LED beacons."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import typer

from solver.beacons import BlobSettings, detect_blobs
from solver.dataset import DatasetError, decode_png, load_result
from solver.navigation import (
    PRIOR_GATE_SIGMA, PRIOR_SIGMA_DEG, PRIOR_SIGMA_MM, NavigationError, NavigationRefused, Pose, Rig, load_beacons_csv,
    navigate,
)

JSON_KEYS = ("euler_213_deg", "position_mm", "sigma", "beacons", "rms_px", "source")
"""``--json`` prints exactly these (issue 7's, and ``source``); rejected, missing and unidentified blobs go to stderr."""
EXIT_BAD_INPUT = 2
"""Exit status for unreadable or invalid input (result, beacons CSV, images, options)."""
EXIT_REFUSED = 3
"""Exit status when no pose can be given (too few beacons, ambiguous, or beyond the prior's gate)."""


def _triple(text: str | None, what: str) -> list[float] | None:
    if text is None:
        return None
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 3:
        raise typer.BadParameter(f"{what} wants three comma-separated numbers, got {text!r}")
    return values


def _frames(frames: list[str]) -> dict[str, Path]:
    out: dict[str, Path] = {}
    for item in frames:
        cid, sep, path = item.partition("=")
        if not sep or not cid or not path:
            raise typer.BadParameter(f"--frame wants CAMERA=IMAGE, got {item!r}", param_hint="--frame")
        if cid in out:
            raise typer.BadParameter(f"camera {cid!r} given twice", param_hint="--frame")
        out[cid] = Path(path)
    return out


def human(result) -> str:  # noqa: ANN001 - NavigationResult
    e, s = result.euler_213_deg, result.sigma_euler_213_deg
    p, sp = result.position_mm, result.sigma_position_mm
    sr = result.sigma_rotation_deg
    lines = [f"pose of the body in the beacon frame ({result.source}; matching: {result.matching})",
             "attitude C_w^b, Euler 2-1-3 (deg):  " + "   ".join(
                 f"{n} {v:9.4f} ± {d:.4f}" for n, v, d in zip("φθψ", e, s)),
             "rotation 1σ about body X, Y, Z (deg): " + "  ".join(f"{d:.4f}" for d in sr),
             "position O_b (mm):                  " + "   ".join(
                 f"{n} {v:9.3f} ± {d:.3f}" for n, v, d in zip("xyz", p, sp)),
             f"beacons: " + "; ".join(f"{k}: {', '.join(v) or '-'}" for k, v in result.beacons.items())
             + f"   reprojection RMS {result.rms_px:.3f} px"]
    for r in result.rejected:
        lines.append(f"rejected: camera {r['camera']} blob at ({r['uv'][0]:.1f}, {r['uv'][1]:.1f}) px, nearest beacon "
                     f"{r['beacon']}, {r['mahalanobis']:.1f}σ off ({r['reason']})")
    for m in result.missing:
        lines.append(f"missing: beacon {m['beacon']} predicted in camera {m['camera']} at "
                     f"({m['uv'][0]:.1f}, {m['uv'][1]:.1f}) px, not seen")
    for u in result.unidentified:
        lines.append(f"unidentified blob: camera {u['camera']} at ({u['uv'][0]:.1f}, {u['uv'][1]:.1f}) px")
    return "\n".join(lines)


def _fail(message: str) -> None:
    """One line on stderr, exit EXIT_BAD_INPUT: no traceback, no usage box."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(EXIT_BAD_INPUT)


def navigate_command(
    result: Path = typer.Option(..., "--result", help="Calibration result.json (DATASET.md)."),
    beacons: Path = typer.Option(..., "--beacons", help="CSV with header id,x_mm,y_mm,z_mm and optional sigma_mm."),
    frame: list[str] = typer.Option(..., "--frame", help="CAMERA=IMAGE, one per camera of the capture (any subset)."),
    as_json: bool = typer.Option(False, "--json", help="Print the pose as JSON."),
    beacon_sigma: float = typer.Option(0.0, "--beacon-sigma", min=0.0,
                                       help="Survey 1σ (mm per axis) for beacons the CSV gives none."),
    centroid_sigma: float = typer.Option(0.05, "--centroid-sigma", min=1e-6, help="Centroid 1σ, px per coordinate."),
    prior_euler: str | None = typer.Option(None, "--prior-euler", help="Prior attitude: Euler 2-1-3 of C_w^b, deg, 'φ,θ,ψ'."),
    prior_position: str | None = typer.Option(None, "--prior-position", help="Prior O_b, mm, 'x,y,z' (default 0,0,0 with --prior-euler)."),
    prior_sigma_deg: float = typer.Option(
        PRIOR_SIGMA_DEG, "--prior-sigma-deg", min=1e-6, max=180.0,
        help=f"1σ of the prior attitude about each body axis, deg (default {PRIOR_SIGMA_DEG:g}: a turntable whose "
             f"zero is not the beacon frame's). A pose beyond {PRIOR_GATE_SIGMA:g}σ of the prior is never returned."),
    prior_sigma_mm: float = typer.Option(PRIOR_SIGMA_MM, "--prior-sigma-mm", min=1e-6,
                                         help=f"1σ of the prior position per axis, mm (default {PRIOR_SIGMA_MM:g})."),
    max_tilt_deg: float | None = typer.Option(
        None, "--max-tilt-deg", min=0.0, max=180.0,
        help="Only poses whose body Z is within this angle of the beacon frame's Z (a body known to sit near "
             "level): without a prior, resolves three beacons where one candidate alone is inside the bound."),
    no_calibration_sigma: bool = typer.Option(False, "--no-calibration-sigma",
                                              help="Leave the result's calibration 1σ out of the pose's 1σ."),
) -> None:
    """Pose of the body (Euler 2-1-3 of C_w^b, O_b in mm) and its 1σ, beacons identified automatically.

    With --json, stdout holds one strict JSON object (no NaN or Infinity: unknown values are null): euler_213_deg, position_mm, sigma {euler_213_deg, rotation_deg, position_mm}, beacons (camera -> beacon ids), rms_px, and source: "beacons" (a fix) or "prior" (fewer than three beacons: the prior echoed, its sigma and rms_px null). Rejected, missing and unidentified blobs go to stderr.

    Exit status: 0 a pose (source "prior" with a note on stderr); 2 bad input, one line on stderr ("error: FILE: row N: ..."); 3 no pose, stderr "no pose: ...": too few beacons without a prior, ambiguous (both poses named), or a prior mismatch (no pose within the prior's gate explains the blobs).
    """  # one paragraph per line: the rich help keeps line breaks
    try:
        doc = load_result(result)
    except DatasetError as exc:
        _fail(" ".join(str(exc).split()))
    except (UnicodeDecodeError, ValueError) as exc:   # a binary file where result.json was expected
        _fail(f"{result}: cannot read result: not UTF-8 JSON ({type(exc).__name__})")
    try:
        beacon_map = load_beacons_csv(beacons, default_sigma_mm=beacon_sigma)
    except NavigationError as exc:
        _fail(str(exc))
    paths = _frames(frame)
    unknown = sorted(set(paths) - set(doc.cameras))
    if unknown:
        raise typer.BadParameter(f"cameras {unknown} are not in {result} (it has {sorted(doc.cameras)})",
                                 param_hint="--frame")
    detections, sizes = {}, {}
    t0 = time.perf_counter()
    for cid, path in paths.items():
        try:
            image = decode_png(path.read_bytes())
        except (OSError, ValueError) as exc:
            raise typer.BadParameter(f"{path}: cannot read the image: {exc}", param_hint="--frame") from None
        if image.ndim != 2:
            raise typer.BadParameter(f"{path}: want a grey image, got shape {image.shape}", param_hint="--frame")
        sizes[cid] = (image.shape[1], image.shape[0])
        detections[cid] = np.array([b.uv for b in detect_blobs(image, BlobSettings())]).reshape(-1, 2)
    t1 = time.perf_counter()
    rig = Rig.from_result(doc, sizes)
    rig = Rig({cid: rig.cameras[cid] for cid in doc.cameras})
    prior = None
    if prior_euler is not None or prior_position is not None:
        prior = Pose.from_euler(_triple(prior_euler, "--prior-euler") or [0.0, 0.0, 0.0],
                                _triple(prior_position, "--prior-position") or [0.0, 0.0, 0.0])
    try:
        nav = navigate(detections, rig, beacon_map, prior=prior, prior_sigma_deg=prior_sigma_deg,
                       prior_sigma_mm=prior_sigma_mm, centroid_sigma_px=centroid_sigma,
                       include_calibration=not no_calibration_sigma, fallback_to_prior=prior is not None,
                       max_tilt_deg=max_tilt_deg)
    except NavigationRefused as exc:
        typer.echo(f"no pose: {exc}", err=True)
        raise typer.Exit(EXIT_REFUSED) from None
    except NavigationError as exc:
        _fail(str(exc))
    t2 = time.perf_counter()
    if as_json:
        # stdout holds exactly the keys; what a reader must also know goes to stderr
        full = nav.to_json()
        typer.echo(json.dumps({k: full[k] for k in JSON_KEYS}, indent=2, allow_nan=False))
        for line in human(nav).splitlines()[5:]:
            typer.echo(line, err=True)
        if nav.source != "beacons":
            typer.echo("pose from the supplied prior, not from beacons (fewer than three identified)", err=True)
    else:
        typer.echo(human(nav))
        if nav.source != "beacons":
            typer.echo("pose from the supplied prior, not from beacons (fewer than three identified)")
        typer.echo(f"detection {1e3 * (t1 - t0):.1f} ms, pose {1e3 * (t2 - t1):.1f} ms")


def register(app: typer.Typer) -> None:
    """Add ``navigate`` to the ``mfns`` app."""
    app.command("navigate")(navigate_command)
