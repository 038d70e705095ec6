"""``mfns render``: the simulated station's entry point, the one module outside tests that imports simulators."""

from __future__ import annotations

import sys
from contextlib import asynccontextmanager, contextmanager
from pathlib import Path

import typer

from cli.errors import check_port_free, one_line_errors
from simulators.capture import write_capture
from simulators.scene import SCENARIO_FILES, load_scenario


def scenario_or_exit(name: str, seed: int):  # noqa: ANN201
    """The scenario, or exit 2 with the reason (an unknown name lists the known ones)."""
    try:
        return load_scenario(name, seed)
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None


@one_line_errors
def render(
    out: Path = typer.Argument(..., help="folder to write the capture into (DATASET.md)"),
    scenario: str = typer.Option("paper", help=f"scenario: {', '.join(SCENARIO_FILES)} or random"),
    seed: int = typer.Option(1, help="seed of the capture's noise (and of the station, for random)"),
    workers: int = typer.Option(0, help="render processes (0: one per core)"),
) -> None:
    """Render a complete simulated CPC capture with the truth in the manifest."""
    station = scenario_or_exit(scenario, seed)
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


@one_line_errors
def sim(
    scenario: str = typer.Option("paper", help=f"scenario: {', '.join(SCENARIO_FILES)} or random"),
    seed: int = typer.Option(1, help="seed of the station's noise (and of the station, for random)"),
    station_file: Path = typer.Option(Path("var/sim-station.toml"), "--station-file",
                                      help="where to write the station file that points the drivers here"),
    modbus_port: int = typer.Option(5020, help="Modbus TCP port on 127.0.0.1 (0: any free port)"),
    control_port: int = typer.Option(8765, help="the simulator's HTTP port on 127.0.0.1 (0: any free port)"),
    rtu: bool = typer.Option(False, help="also serve the turntable as Modbus RTU on a pseudo-terminal"),
    turntable_profile: str = typer.Option("mfns", "--turntable-profile",
                                          help="the turntable's register map: a profile in drivers/profiles/ "
                                               "(mfns, float-coils, counts-per-axis, target-write) or a path"),
    accelerometer_dialect: str = typer.Option("mfns", "--accelerometer-dialect",
                                              help="the accelerometer's line protocol: a dialect in "
                                                   "drivers/profiles/accelerometer/ (mfns, inclino-g) or a path"),
) -> None:
    """Run the simulated station (turntable, accelerometer, cameras) on 127.0.0.1 until interrupted."""
    import asyncio
    import signal

    from drivers.station_file import dump_station
    from simulators.station import SimulatedStation

    from drivers.accelerometer_dialect import DialectError, load_dialect
    from drivers.turntable_profile import ProfileError, load_profile

    station_truth = scenario_or_exit(scenario, seed)
    try:
        load_profile(turntable_profile)
        load_dialect(accelerometer_dialect)
    except (ProfileError, DialectError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    check_port_free("127.0.0.1", modbus_port, "--modbus-port")
    check_port_free("127.0.0.1", control_port, "--control-port")

    async def serve() -> None:
        async with SimulatedStation(station_truth, seed, modbus_port=modbus_port, control_port=control_port,
                                    rtu=rtu, turntable_profile=turntable_profile,
                                    accelerometer_dialect=accelerometer_dialect) as station:
            station_file.parent.mkdir(parents=True, exist_ok=True)
            station_file.write_text(dump_station(stable_name(station.station_file(), station_truth.name)),
                                    encoding="utf-8")
            typer.echo(f"simulated station {station_truth.name!r} running")
            typer.echo(f"turntable (Modbus TCP): {station.modbus_tcp_url}")
            typer.echo(f"turntable profile: {turntable_profile}")
            typer.echo(f"accelerometer dialect: {accelerometer_dialect}")
            if station.modbus_rtu_url:
                typer.echo(f"turntable (Modbus RTU): {station.modbus_rtu_url}")
            typer.echo(f"accelerometer (serial): {station.accelerometer.url}")
            typer.echo(f"cameras and controls (HTTP): {station.control_url}")
            typer.echo(f"station file: {station_file}")
            stop = asyncio.Event()
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, stop.set)
            await stop.wait()
        typer.echo("stopped")

    asyncio.run(serve())


@asynccontextmanager
async def simulated_run_context(station: str, scenario: str, seed: int, auto: bool):  # noqa: ANN201
    """For ``mfns run``: the station file to run on, and (with ``auto``) a factory of the simulated
    technician. ``station == "sim"`` starts the simulated station in this process; otherwise
    ``station`` is a station file, and ``auto`` needs it to be a simulated one (its ``simulator`` key)."""
    import json
    import urllib.request

    from drivers.station_file import load_station
    from simulators.station import SimulatedStation
    from simulators.technician import SimulatedTechnician

    if station == "sim":
        async with SimulatedStation(load_scenario(scenario, seed), seed) as st:
            factory = (lambda confirm: SimulatedTechnician(st.control_url, st.scenario, confirm, seed)) if auto else None
            yield st.station_file(), factory
        return
    station_file = load_station(station)
    factory = None
    if auto:
        if not station_file.simulator:
            raise typer.BadParameter("--auto needs a simulated station: its station file has no 'simulator' key")
        with urllib.request.urlopen(station_file.simulator + "/state", timeout=10) as r:
            name = json.loads(r.read())["scenario"]
        truth = load_scenario("random", int(name.split("-")[1])) if name.startswith("random-") else load_scenario(name)
        factory = lambda confirm: SimulatedTechnician(station_file.simulator, truth, confirm, seed)  # noqa: E731
    yield station_file, factory


def stable_name(station_file, scenario_name: str):  # noqa: ANN001, ANN201 - StationFile in, StationFile out
    """The station file named after its scenario (``sim-paper``), never after a port: the name is
    the station's identity in the run store, so it must not change from one start to the next
    (with ``--control-port 0`` the port does)."""
    return station_file.model_copy(update={"name": f"sim-{scenario_name}"})


@contextmanager
def simulated_station(scenario: str, seed: int, station_file: Path, *, modbus_port: int = 5020,
                      control_port: int = 8765, brisk: bool = False):  # noqa: ANN201
    """For ``mfns serve``: a simulated station on 127.0.0.1 in a background thread; yields its
    station file (also written to ``station_file``), named after the scenario (``sim-paper``)
    whatever its ports, so its runs' history stays its own from one start to the next. ``brisk``: a turntable at 90 deg/s
    that settles in 0.05 s instead of the scenario's (for tests and demonstrations)."""
    from drivers.station_file import dump_station
    from simulators.station import StationThread

    truth = scenario_or_exit(scenario, seed)
    if brisk:
        truth = truth.with_brisk_turntable()
    with StationThread(truth, seed, modbus_port=modbus_port,
                       control_port=control_port) as st:
        sf = stable_name(st.station_file(), truth.name)
        station_file.parent.mkdir(parents=True, exist_ok=True)
        station_file.write_text(dump_station(sf), encoding="utf-8")
        yield sf


def register(app: typer.Typer) -> None:
    app.command("render")(render)
    app.command("sim")(sim)
