"""``mfns render``: the simulated station's entry point, the one module outside tests that imports simulators."""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from simulators.capture import write_capture
from simulators.scene import SCENARIO_FILES, load_scenario


def render(
    out: Path = typer.Argument(..., help="folder to write the capture into (DATASET.md)"),
    scenario: str = typer.Option("paper", help=f"scenario: {', '.join(SCENARIO_FILES)} or random"),
    seed: int = typer.Option(1, help="seed of the capture's noise (and of the station, for random)"),
    workers: int = typer.Option(0, help="render processes (0: one per core)"),
) -> None:
    """Render a complete simulated CPC capture with the truth in the manifest."""
    try:
        station = load_scenario(scenario, seed)
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    if out.exists() and any(out.iterdir()):
        typer.echo(f"error: {out} exists and is not empty; choose a new folder", err=True)
        raise typer.Exit(2)

    def progress(done: int, total: int) -> None:
        sys.stderr.write(f"\rrendering {done}/{total} frames")
        if done == total:
            sys.stderr.write("\n")
        sys.stderr.flush()

    manifest = write_capture(station, out, seed=seed, workers=workers or None, progress=progress)
    typer.echo(f"wrote {manifest}")


def register(app: typer.Typer) -> None:
    app.command("render")(render)
