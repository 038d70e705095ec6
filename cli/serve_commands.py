"""``mfns serve``: the service (REST API, live events, the technician's UI) on one or more stations."""

from __future__ import annotations

import contextlib
import logging
from pathlib import Path

import typer

from cli.errors import check_port_free, one_line_errors
from drivers.station_file import StationFileError, load_station
from service.settings import SettingsError, generated_tokens, load_settings


@one_line_errors
def serve(
    host: str = typer.Option("127.0.0.1", help="address to listen on"),
    port: int = typer.Option(8000, help="port to listen on"),
    station: list[Path] = typer.Option(None, help="a station file (repeat for several); none: the simulated "
                                       "station starts in this process"),
    config: Path = typer.Option(None, help="the service's TOML configuration (db, runs_root, stations, tokens, "
                                "cors_origins); MFNS_* environment variables override it"),
    scenario: str = typer.Option("paper", help="scenario of the in-process simulated station"),
    seed: int = typer.Option(1, help="seed of the in-process simulated station"),
    sim_modbus_port: int = typer.Option(5020, help="the simulated turntable's Modbus TCP port (0: any free)"),
    sim_control_port: int = typer.Option(8765, help="the simulated cameras' HTTP port (0: any free)"),
    sim_brisk: bool = typer.Option(False, help="a simulated turntable at 90 deg/s (tests, demonstrations)"),
    log_level: str = typer.Option("info", help="debug, info, warning or error"),
) -> None:
    """Serve the API and the UI; prints the URL and, when it generated them, the tokens."""
    import uvicorn

    from service.app import create_app

    logging.basicConfig(level=log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        settings = load_settings(config, stations=list(station or []) or None)
        stations = [load_station(p) for p in settings.stations]
    except (SettingsError, StationFileError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    check_port_free(host, port, "--port")
    if not stations:
        check_port_free("127.0.0.1", sim_modbus_port, "--sim-modbus-port")
        check_port_free("127.0.0.1", sim_control_port, "--sim-control-port")
    tokens = settings.tokens or generated_tokens()
    with contextlib.ExitStack() as stack:
        if not stations:
            from cli.sim_commands import simulated_station

            sim_file = settings.db.parent / "sim-station.toml"
            stations = [stack.enter_context(simulated_station(scenario, seed, sim_file, modbus_port=sim_modbus_port,
                                                              control_port=sim_control_port, brisk=sim_brisk))]
            typer.echo(f"simulated station {stations[0].name!r} running (station file {sim_file})")
        app = create_app(settings, stations, tokens)
        server = uvicorn.Server(uvicorn.Config(app, host=host, port=port, log_level=log_level.lower(),
                                               access_log=False))
        typer.echo(f"MFNS service: http://{host}:{port}/  (API docs: http://{host}:{port}/docs)")
        if not settings.tokens:
            for t in tokens:
                typer.echo(f"{t.role.value} token: {t.token}")
        server.run()


def register(app: typer.Typer) -> None:
    app.command("serve")(serve)
