"""``mfns cameras --cti FILE``: the GenTL devices a producer sees, with their serials, to fill the station file."""

from __future__ import annotations

import json
from pathlib import Path

import typer


def cameras(
    cti: list[Path] = typer.Option(..., "--cti", help="GenTL producer (.cti) file; repeatable"),
    as_json: bool = typer.Option(False, "--json", help="print JSON"),
) -> None:
    """List the GenTL devices each producer offers, with serial, user id, vendor and model, and the
    station-file URL that binds each by serial."""
    from dataclasses import asdict

    from drivers.cameras.harvesters_backend import list_devices

    found = []
    for path in cti:
        try:
            devices = list_devices(path)
        except (OSError, ValueError) as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from None
        cti_path = str(path.resolve())
        found += [{**asdict(d), "cti": cti_path, "url": f"gentl://{d.serial}?cti={cti_path}"} for d in devices]
    if as_json:
        typer.echo(json.dumps(found, indent=2))
        return
    if not found:
        typer.echo("no devices found")
        return
    for d in found:
        typer.echo(f"serial {d['serial']!s:<12} {d['vendor'] or '?'} {d['model'] or '?'}"
                   f"  user id {d['user_id'] or '-'}  url = \"{d['url']}\"")


def register(app: typer.Typer) -> None:
    app.command("cameras")(cameras)
