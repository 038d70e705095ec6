"""``mfns doctor``: commission a station from its file (every device checked without risk).

Thin: the checks are procedures/commissioning.py's; heavy imports stay inside the commands.
"""

from __future__ import annotations

import json
from pathlib import Path

import typer


def doctor(
    station: Path = typer.Option(..., "--station", help="the station file (TOML) to check"),
    as_json: bool = typer.Option(False, "--json", help="print the checks as JSON instead of a table"),
    frames: int = typer.Option(10, min=2, max=1000, help="frames to take from each camera"),
    move: bool = typer.Option(True, help="make the turntable's small move (1 deg each axis and back)"),
    move_deg: float = typer.Option(1.0, min=0.01, max=10.0, help="the small move's size, degrees"),
    setup_cameras: bool = typer.Option(False, "--setup-cameras",
                                       help="first propose each camera's exposure and gain from the board's "
                                            "histogram and write them to the station file (a .bak is kept)"),
) -> None:
    """Check every device of a station without risk; exit 1 if any check fails."""
    import asyncio

    from drivers.station_file import StationFileError, load_station
    from procedures.commissioning import check_dict, commission, format_table, plain, setup_cameras_in_file, worst

    try:
        sf = load_station(station)
    except StationFileError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    setup = None
    if setup_cameras:
        setup = setup_cameras_in_file(station)
        for line in setup["lines"]:
            typer.echo(line, err=as_json)
        sf = load_station(station)
    checks = asyncio.run(commission(sf, frames=frames, move=move, move_deg=move_deg))
    if as_json:
        doc = {"station": sf.name, "result": worst(checks), "checks": [check_dict(c) for c in checks]}
        if setup is not None:
            doc["camera_setup"] = plain(setup["proposals"])
        typer.echo(json.dumps(doc, indent=2, allow_nan=False))
    else:
        typer.echo(f"station {sf.name} ({station})")
        typer.echo(format_table(checks))
    if worst(checks) == "fail":
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    app.command("doctor")(doctor)
