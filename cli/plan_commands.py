"""``mfns plan``: the information-based capture plan of a station (solver/info_planner.py).

Prints the chosen turntable poses in capture order with the bound after each, the motion
time, the predicted 1σ of every extrinsic beside today's plan, and, hands-free, what the
turntable alone cannot reach and the hand-held frames that would close the gap.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import typer

from cli.errors import one_line_errors


def _station_file(station: str, scenario: str, seed: int):  # noqa: ANN202 - a drivers.station_file.StationFile
    import asyncio

    from drivers.station_file import load_station

    if station != "sim":
        return load_station(Path(station))
    from cli.sim_commands import simulated_run_context

    async def nominal():  # noqa: ANN202
        async with simulated_run_context("sim", scenario, seed, False) as (station_file, _):
            return station_file

    return asyncio.run(nominal())


def _finite(v: float) -> float | None:
    return v if math.isfinite(v) else None


def plan_document(planning, plan) -> dict:  # noqa: ANN001 - solver.info_planner.Planning, InfoPlan
    """The plan as JSON values: poses, motion time, predicted σ beside today's, shortfall and requests."""
    base = planning.baseline
    today = base.prediction.extrinsics()
    return {
        "free_frames": len(plan.fixed_free),
        "poses": [{"camera": p.camera_id, "main_deg": p.reading_deg[0], "aux_deg": p.reading_deg[1],
                   "move_s": round(p.move_s, 3), "worst_ratio": round(p.worst_ratio, 4), "worst": p.worst}
                  for p in plan.poses],
        "motion_s": round(plan.motion_s, 2),
        "frames": len(plan.poses),
        "met": plan.met,
        "predicted_sigma": {k: _finite(v) for k, v in plan.prediction.extrinsics().items()},
        "projection_px": {k: _finite(v) for k, v in plan.prediction.projection_px.items()},
        "today": {"frames": len(base.readings), "free_frames": len(base.free), "motion_s": round(base.motion_s, 2),
                  "predicted_sigma": today, "projection_px": base.prediction.projection_px},
        "targets": {"projection_px": plan.targets.projection_px},
        "shortfall": plan.shortfall,
        "free_frame_requests": [{"camera": r.camera_id, "centre_px": [round(v, 1) for v in r.centre_px],
                                 "tilt_deg": round(r.tilt_deg, 1), "tilt_axis": r.tilt_axis,
                                 "distance_mm": round(r.distance_mm, 1)} for r in plan.free_requests],
        "with_requested_free_frames": None if plan.free_prediction is None else {
            "predicted_sigma": {k: _finite(v) for k, v in plan.free_prediction.extrinsics().items()},
            "projection_px": plan.free_prediction.projection_px},
    }


def _print(doc: dict) -> None:
    kind = "hands-free" if doc["free_frames"] == 0 else f"with {doc['free_frames']} hand-held frames"
    typer.echo(f"plan ({kind}): {doc['frames']} turntable frames, motion {doc['motion_s']:.1f} s; today's plan: "
               f"{doc['today']['frames']} turntable + {doc['today']['free_frames']} hand-held frames, "
               f"motion {doc['today']['motion_s']:.1f} s")
    typer.echo(f"{'#':>3} {'camera':>6} {'main°':>9} {'aux°':>8} {'move s':>7}  worst σ/target after it")
    for n, p in enumerate(doc["poses"], 1):
        typer.echo(f"{n:>3} {p['camera']:>6} {p['main_deg']:>9.3f} {p['aux_deg']:>8.3f} {p['move_s']:>7.2f}  "
                   f"{p['worst_ratio']:.3f} ({p['worst']})")
    typer.echo(f"{'extrinsic (° or mm)':<28} {'predicted σ':>12} {'today σ':>10}")
    for k, v in doc["predicted_sigma"].items():
        shown = "unconstrained" if v is None else f"{v:.4f}"
        typer.echo(f"{k:<28} {shown:>12} {doc['today']['predicted_sigma'][k]:>10.4f}")
    for c, v in doc["projection_px"].items():
        shown = "unconstrained" if v is None else f"{v:.3f}"
        typer.echo(f"projection uncertainty {c:<5} {shown:>12} px (target {doc['targets']['projection_px'][c]:.3f})")
    if doc["met"]:
        typer.echo("every target met (today's σ on each extrinsic, 1.5x today's projection uncertainty)")
        return
    typer.echo("the turntable alone does not reach these targets:")
    for s in doc["shortfall"]:
        typer.echo(f"  {s}")
    if doc["free_frame_requests"]:
        typer.echo(f"hold {len(doc['free_frame_requests'])} hand-held frame(s) to close the gap:")
        for r in doc["free_frame_requests"]:
            typer.echo(f"  camera {r['camera']}: board centre at ({r['centre_px'][0]:.0f}, {r['centre_px'][1]:.0f}) px, "
                       f"{r['distance_mm']:.0f} mm away, tilted {r['tilt_deg']:.0f}° about {r['tilt_axis']}")


@one_line_errors
def plan(
    station: str = typer.Option("sim", help="a station file, or 'sim' for the simulated station's nominal file"),
    scenario: str = typer.Option("paper", help="scenario of the simulated station (with --station sim)"),
    seed: int = typer.Option(1, help="seed of the simulated station (random scenario)"),
    no_free_frames: bool = typer.Option(False, "--no-free-frames", help="hands-free: the turntable alone"),
    as_json: bool = typer.Option(False, "--json", help="print the plan as JSON"),
    noise: float = typer.Option(0.1, help="corner noise, px (1σ per coordinate)"),
) -> None:
    """The turntable poses chosen by the information they add, the motion time, and the predicted σ."""
    from drivers.station_file import StationFileError
    from procedures.cpc import planner_station
    from solver.info_planner import plan_capture, prepare

    try:
        station_file = _station_file(station, scenario, seed)
        planning = prepare(planner_station(station_file, noise))
    except (StationFileError, ValueError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    doc = plan_document(planning, plan_capture(planning, free_frames=not no_free_frames))
    if as_json:
        typer.echo(json.dumps(doc, indent=1))
    else:
        _print(doc)


def register(app: typer.Typer) -> None:
    app.command("plan")(plan)


__all__ = ["register", "plan_document"]
