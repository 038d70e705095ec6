"""``mfns solve`` and ``mfns crlb``: calibrate a capture folder, and the bound any estimator can reach.

The solver is imported inside the commands, not here: ``mfns solve`` first starts reading and
decoding the frames (solver/image_prefetch.py: the standard library, NumPy and OpenCV, which
releases the GIL while it decodes), and imports pydantic and the solver (pure Python, about half
of its start-up) while those threads decode on the other core; once the manifest is loaded the
prefetch starts no more frames and the detection threads decode the rest where they detect them
(less CPU and peak memory: solver/image_prefetch.py).
"""

from __future__ import annotations

import contextlib
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from cli.errors import one_line_errors

if TYPE_CHECKING:
    from solver.dataset import ResultDocument


def _detection_progress(done: int, total: int) -> None:
    sys.stderr.write(f"\rdetecting the board: {done}/{total} frames")
    if done == total:
        sys.stderr.write("\n")
    sys.stderr.flush()


def summary_table(result: ResultDocument) -> str:
    """Euler angles (deg) and positions (mm) with 1σ per camera, and the turntable, as text."""

    def fmt(values, sigmas) -> str:  # noqa: ANN001
        if sigmas is None:  # not estimated (null in result.json)
            return "  ".join(f"{v:10.4f}" for v in values)
        return "  ".join(f"{v:10.4f}" + ("" if s is None else f" ±{s:7.4f}") for v, s in zip(values, sigmas))

    lines = [f"method={result.method}   corner RMS {result.residuals.rms_px:.4f} px per coordinate"]
    lines.append(f"{'':10}{'Euler 2-1-3 phi, theta, psi (deg)':^62}   {'position in body (mm)':^62}")
    for cid, cam in result.cameras.items():
        s = cam.sigma
        lines.append(f"camera {cid:3} {fmt(cam.euler_213_deg, s.euler_213_deg if s else None)}   "
                     f"{fmt(cam.position_in_body_mm, s.position_in_body_mm if s else None)}")
    tt = result.turntable
    ts = tt.sigma
    lines.append(f"C_t^w      {fmt(tt.euler_213_deg, ts.euler_213_deg if ts else None)}   "
                 f"{fmt(tt.origin_in_world_mm, ts.origin_in_world_mm if ts else None)}  (r_wt^w)")
    for cid, cam in result.cameras.items():
        i = cam.intrinsics
        lines.append(f"camera {cid}: fx {i.fx:.3f} fy {i.fy:.3f} cx {i.cx:.3f} cy {i.cy:.3f} "
                     f"dist [{', '.join(f'{d:.5f}' for d in i.dist)}]")
    if result.rejected_frames:
        lines.append(f"rejected frames: {len(result.rejected_frames)}")
        lines += [f"  {fid}: {why}" for fid, why in result.rejected_frames.items()]
    lines += [f"warning: {w}" for w in result.warnings]
    return "\n".join(lines)


@one_line_errors
def solve(
    dataset: Path = typer.Argument(..., help="capture folder (DATASET.md)"),
    method: str = typer.Option("joint", help="joint (default) or paper"),
    out: Path = typer.Option(..., "--out", help="folder for result.json and the exports"),
    detector: str = typer.Option("classic", help="classic (findChessboardCorners + cornerSubPix) or sb"),
    nonorthogonality: bool = typer.Option(False, help="also estimate the turntable axes' non-orthogonality"),
) -> None:
    """Calibrate a capture folder: result.json, one OpenCV YAML per camera, and a Kalibr camchain."""
    from solver.image_prefetch import ImagePrefetch

    with ImagePrefetch.for_folder(dataset) or contextlib.nullcontext() as prefetch:   # decoding starts now
        from solver.dataset import DatasetError, load_dataset, to_json, write_atomic
        from solver.exports import kalibr_camchain, opencv_yaml
        from solver.initial import ObservabilityError
        from solver.intrinsics import CalibrationError
        from solver.paper_method import PaperMethodError
        from solver.pipeline import solve_dataset
        from solver.uncertainty import write_covariance_beside

        try:
            ds = load_dataset(dataset, prefetch=prefetch)
            if prefetch is not None:
                prefetch.stop_starting()
            result = solve_dataset(ds, method, detector=detector, estimate_nonorthogonality=nonorthogonality,
                                   progress=lambda m: typer.echo(m, err=True), detection_progress=_detection_progress)
        except (DatasetError, ObservabilityError, PaperMethodError, CalibrationError, ValueError) as exc:
            typer.echo(f"refused: {exc}", err=True)
            raise typer.Exit(1) from None
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / "result.json", to_json(result))
    sizes = {c.id: (c.width, c.height) for c in ds.manifest.cameras}
    for cid, (w, h) in sizes.items():
        write_atomic(out / f"camera-{cid}.yml", opencv_yaml(result, cid, w, h).encode())
    write_atomic(out / "camchain.yaml", kalibr_camchain(result, sizes).encode())
    sidecar = write_covariance_beside(out, result, sizes)
    typer.echo(summary_table(result))
    typer.echo(f"wrote {out / 'result.json'}, camera-*.yml, camchain.yaml" + (", covariance.json" if sidecar else ""))


@one_line_errors
def crlb(
    dataset: Path = typer.Argument(..., help="simulated capture folder with truth"),
    noise: float = typer.Option(0.1, help="corner noise, px (1σ per coordinate)"),
) -> None:
    """The Cramér-Rao bound of the joint problem at the dataset's truth, per camera and turntable."""
    import numpy as np

    from solver.crlb import cramer_rao
    from solver.dataset import DatasetError, load_dataset

    try:
        bound = cramer_rao(load_dataset(dataset, check_images=False), noise)
    except (DatasetError, ValueError, np.linalg.LinAlgError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    typer.echo(f"Cramér-Rao 1σ at the truth, corner noise {noise} px per coordinate")
    typer.echo(f"{'':10}{'rotation about body X, Y, Z (deg)':^36} {'position in body (mm)':^30} {'fx, fy (px)':^18}")
    for cid in bound.layout.camera_ids:
        b = bound.camera_bounds(cid)
        rot = "  ".join(f"{v:9.5f}" for v in b["rotation_body_deg"])
        pos = "  ".join(f"{v:8.4f}" for v in b["position_in_body_mm"])
        typer.echo(f"camera {cid:3} {rot}   {pos}   {b['intrinsics'][0]:7.3f} {b['intrinsics'][1]:7.3f}")
    t = bound.turntable_bounds()
    typer.echo(f"C_t^w      {'  '.join(f'{v:9.5f}' for v in t['rotation_deg'])}   "
               f"{'  '.join(f'{v:8.4f}' for v in t['origin_in_world_mm'])}  (r_wt^w)")


def register(app: typer.Typer) -> None:
    app.command("solve")(solve)
    app.command("crlb")(crlb)
