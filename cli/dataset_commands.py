"""``mfns validate``: check a capture folder against DATASET.md."""

from __future__ import annotations

from pathlib import Path

import typer

from cli.errors import one_line_errors
from solver.dataset import DatasetError, load_dataset


@one_line_errors
def validate(folder: Path = typer.Argument(..., help="capture folder holding manifest.json")) -> None:
    """Check a capture folder (manifest, images, hashes) and print what is wrong."""
    try:
        dataset = load_dataset(folder)
        problems = []
        for frame in dataset.manifest.frames:
            try:
                image = dataset.load_image(frame)
            except DatasetError as exc:
                problems.append(str(exc))
                continue
            cam = dataset.manifest.camera(frame.camera)
            if image.shape != (cam.height, cam.width):
                problems.append(f"{dataset.image_path(frame)}: size {image.shape[1]}x{image.shape[0]}, "
                                f"camera {cam.id} is {cam.width}x{cam.height}")
    except DatasetError as exc:
        problems = [str(exc)]
    if problems:
        for p in problems:
            typer.echo(p, err=True)
        raise typer.Exit(1)
    m = dataset.manifest
    kinds = {k: sum(f.kind == k for f in m.frames) for k in ("turntable", "free")}
    typer.echo(f"{folder}: valid {m.format}; {len(m.cameras)} cameras, {kinds['turntable']} turntable "
               f"and {kinds['free']} free frames{', truth included' if m.truth else ''}")


def register(app: typer.Typer) -> None:
    app.command("validate")(validate)
