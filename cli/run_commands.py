"""``mfns run``: the CPC sequence on a station, real or simulated, from the command line."""

from __future__ import annotations

import asyncio
import contextlib
import sys
from pathlib import Path

import typer

from drivers.station_file import StationFile, StationFileError
from procedures.cpc import cpc_sequence
from procedures.devices import make_safe, open_devices
from procedures.engine import Engine
from procedures.store import SqliteRunStore


def _echo_event(ev) -> None:  # noqa: ANN001
    p = ev.payload
    if ev.type in ("step_started", "step_finished", "step_failed"):
        typer.echo(f"[{ev.type}] {p.get('step')}" + (f": {p.get('message')}" if p.get("message") else ""), err=True)
    elif ev.type == "operator_prompt":
        typer.echo(f"[operator] {p.get('prompt')}", err=True)
    elif ev.type == "progress":
        sys.stderr.write(f"\r[{p.get('done')}/{p.get('total')}] {p.get('message', '')[:70]:70}")
        if p.get("done") == p.get("total"):
            sys.stderr.write("\n")
    elif ev.type == "state":
        typer.echo(f"[state] {p.get('state')}" + (f": {p.get('message')}" if p.get("message") else ""), err=True)
        if p.get("state") == "paused":
            typer.echo(f"[paused] fix the cause, then Ctrl-C and `mfns run --station FILE --resume {ev.run_id}`",
                       err=True)


async def run_sequence(station: StationFile, store: SqliteRunStore, runs_root: Path, run_id: str,
                       technician_factory=None) -> str:  # noqa: ANN001
    """Run (or resume) run ``run_id`` on ``station``; returns its final state."""
    engine = Engine(store, cpc_sequence, devices=lambda _config: open_devices(station), runs_root=runs_root,
                    cleanup=make_safe)

    async def log_events() -> None:
        async for ev in engine.subscribe(run_id):
            _echo_event(ev)

    tasks = [asyncio.create_task(log_events())]
    if technician_factory is not None:
        technician = technician_factory(lambda step, inputs: engine.confirm(run_id, step, inputs))
        follow = asyncio.create_task(technician.follow(engine.subscribe(run_id)))

        def technician_gone(task: asyncio.Task) -> None:
            # Nobody would answer the next prompt: end the run rather than wait forever.
            if not task.cancelled() and task.exception() is not None:
                typer.echo(f"the simulated technician stopped: {task.exception()!r}; aborting the run", err=True)
                with contextlib.suppress(ValueError):
                    engine.abort(run_id)

        follow.add_done_callback(technician_gone)
        tasks.append(follow)
    try:
        state = await engine.run(run_id)
    finally:
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
    return str(getattr(state, "value", state))


def run(
    station: str = typer.Option("sim", help="a station file, or 'sim' to start the simulated station in-process"),
    scenario: str = typer.Option("paper", help="scenario of the in-process simulated station"),
    seed: int = typer.Option(1, help="seed of the in-process simulated station"),
    auto: bool = typer.Option(False, help="a simulated technician answers the operator steps (simulated stations)"),
    out: Path = typer.Option(None, help="the run's folder (default: var/runs/<run id>); it gets dataset/, result.json, exports, run.log"),
    db: Path = typer.Option(Path("var/runs.sqlite"), help="the run store (SQLite)"),
    resume: str = typer.Option(None, help="resume an interrupted or paused run by its id"),
    skip: str = typer.Option("", help="steps to leave out, comma-separated (e.g. levelling,laser_alignment)"),
    no_free_frames: bool = typer.Option(False, "--no-free-frames",
                                        help="hands-free: no hand-held frames; the turntable poses come from the "
                                             "information planner (`mfns plan --no-free-frames` shows them)"),
) -> None:
    """Run the CPC sequence; prints the run id first, and the result's path at the end."""
    from cli.sim_commands import simulated_run_context

    if resume and station == "sim":
        typer.echo("error: an in-process simulated station starts afresh (its board back where the scenario "
                   "puts it); resume on a persistent one: `mfns sim --station-file F` and `--station F`", err=True)
        raise typer.Exit(2)
    db.parent.mkdir(parents=True, exist_ok=True)
    store = SqliteRunStore(db)

    async def main() -> str:
        async with simulated_run_context(station, scenario, seed, auto) as (station_file, technician_factory):
            # Only this station's unfinished runs: another process may own other stations' runs.
            store.mark_interrupted(station=station_file.name)
            run_id = resume
            if run_id is None:
                config = {"station": station_file.name, "scenario": scenario if station == "sim" else None,
                          "skip": [s for s in skip.split(",") if s]}
                if no_free_frames:
                    config["free_frames"] = False
                if out is not None:
                    config["folder"] = str(out.resolve())
                run_id = store.create_run(config, station=station_file.name, requested_by="mfns run")
            typer.echo(run_id)
            engine_root = Path("var/runs")
            state = await run_sequence(station_file, store, engine_root, run_id, technician_factory)
            config = store.get_run(run_id).config
            typer.echo(f"run {run_id}: {state}; folder {config.get('folder') or engine_root / run_id}")
            return state

    try:
        state = asyncio.run(main())
    except StationFileError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    raise typer.Exit(0 if state == "done" else 1)


def register(app: typer.Typer) -> None:
    app.command("run")(run)


__all__ = ["register", "run_sequence"]
