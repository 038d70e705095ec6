"""``mfns error-analysis``: paper Section 3 (Figures 4-6) by Monte Carlo, written as CSV and SVG; with
``--beacons``/``--design``/``--propagation`` the navigation error analysis of issue 7 (layouts, survey and
calibration accuracy needed, propagation of calibration and beacon uncertainty into the pose)."""

from __future__ import annotations

import time
from pathlib import Path

import typer

import json

import numpy as np

from solver.dataset import DatasetError, load_result
from solver.error_analysis import (
    GROUPS, TITLES, BeaconDistribution, calibration_needed, calibration_sigma_vector, design_layout, evaluate_layout,
    format_layouts, heading_pose, layout_summary, paper_beacons, paper_rig, paper_claim, propagate_linear,
    propagate_monte_carlo, section3_curves, survey_sigma_needed, to_csv, to_svg, with_calibration_sigma,
)
from solver.navigation import NavigationError, Rig, beacons_csv, load_beacons_csv, visible_beacons


def _claim_line(name: str, claim: dict[str, float]) -> str:
    return (f"{name:28} 1 mm -> {claim['position_mc_px']:7.3f} px (first order {claim['position_linear_px']:7.3f})"
            f"   0.17 deg -> {claim['attitude_mc_px']:7.3f} px (first order {claim['attitude_linear_px']:7.3f})")


def error_analysis(
    out: Path = typer.Option(..., "--out", help="Directory for <group>.csv and <group>.svg."),
    trials: int = typer.Option(10_000, "--trials", min=10, help="Monte Carlo trials per error level."),
    seed: int = typer.Option(0, "--seed", help="Random seed."),
    in_image: bool = typer.Option(False, "--in-image", help="Keep only beacons whose nominal u is inside the 1280 px image."),
    y_uniform: bool = typer.Option(False, "--y-uniform", help="Draw Y_w uniformly in 0..1000 mm instead of Y_w = 0."),
    beacons: Path | None = typer.Option(None, "--beacons", help="Evaluate this beacon layout (CSV id,x_mm,y_mm,z_mm"
                                        "[,sigma_mm]) over a full turn, beside the paper's Table 4."),
    design: bool = typer.Option(False, "--design", help="Design a layout for the paper's frame (every heading >= 4 "
                                "beacons over >= 2 cameras, σ <= 0.5 mm and 0.05° at 0.4 mm); writes proposed-beacons.csv."),
    propagation: bool = typer.Option(False, "--propagation", help="Propagate calibration + beacon uncertainty into "
                                     "the pose, linearised and Monte Carlo, and the calibration a target needs."),
    result: Path | None = typer.Option(None, "--result", help="Calibration result.json for the rig and its 1σ "
                                       "(default: the paper's Tables 2-3, calibration 1σ 0.1° and 0.6 mm)."),
    beacon_sigma: float = typer.Option(0.4, "--beacon-sigma", min=0.0, help="Beacon survey 1σ, mm per axis, for layouts."),
    target_mm: float = typer.Option(0.5, "--target-mm", min=0.0, help="Navigation target, 1σ mm per axis."),
    target_deg: float = typer.Option(0.05, "--target-deg", min=0.0, help="Navigation target, 1σ deg per axis."),
    step_deg: float = typer.Option(1.0, "--step-deg", min=0.1, max=90.0, help="Heading step of the full turn, deg."),
) -> None:
    """Pixel error of u against beacon, camera-position and camera-attitude error (paper Section 3, Table 1);
    with --beacons, --design or --propagation, the navigation error analysis."""
    if beacons is not None or design or propagation:
        _navigation_analysis(out, beacons, design, propagation, result, beacon_sigma, target_mm, target_deg, trials, seed,
                             step_deg)
        return
    beacons = BeaconDistribution(y_range=(0.0, 1000.0) if y_uniform else (0.0, 0.0), in_image=in_image)
    t0 = time.perf_counter()
    curves = section3_curves(trials=trials, seed=seed, beacons=beacons)
    elapsed = time.perf_counter() - t0
    out.mkdir(parents=True, exist_ok=True)
    for g, c in curves.items():
        (out / f"{g}.csv").write_text(to_csv(c))
        (out / f"{g}.svg").write_text(to_svg(c, TITLES[g]))
    typer.echo(f"beacons: X_w U{beacons.x_range} mm, Y_w U{beacons.y_range} mm, Z_w U{beacons.z_range} mm"
               f"{', in image only' if in_image else ''}; perturbation N(0, level^2) per axis; {trials} trials/level")
    for g in GROUPS:
        c = curves[g]
        typer.echo(f"\n{g} error ({c.unit})   RMS px   first order px")
        for x, y in zip(c.levels, c.rms_px):
            typer.echo(f"  {x:8.3f}   {y:9.4f}   {c.slope_linear * x:9.4f}")
        typer.echo(f"  slope: fit {c.slope_fit():.4f}, first order {c.slope_linear:.4f} px/{c.unit}; "
                   f"R^2 {c.r_squared():.5f}; MC {c.seconds * 1000:.1f} ms")
    typer.echo("\npaper: '<1 mm and <0.17 deg if the observation error is expected to be at several pixels'")
    typer.echo(_claim_line("this distribution:", paper_claim(curves)))
    other = BeaconDistribution(y_range=beacons.y_range, in_image=not in_image)
    typer.echo(_claim_line("in image only:" if not in_image else "whole Table 1 range:",
                           paper_claim(section3_curves(trials=trials, seed=seed, beacons=other))))
    typer.echo(f"\nwrote {len(curves) * 2} files to {out}; sweep took {elapsed:.3f} s")


def _rig(result: Path | None) -> Rig:
    if result is None:
        return with_calibration_sigma(paper_rig(), calibration_sigma_vector(0.1, 0.6))
    try:
        return Rig.from_result(load_result(result))
    except DatasetError as exc:
        raise typer.BadParameter(str(exc), param_hint="--result") from None


def _fmt3(v, f: str = "{:.3f}") -> str:  # noqa: ANN001
    return ", ".join(f.format(x) for x in v)


def _navigation_analysis(out: Path, beacons_file: Path | None, design: bool, propagation: bool, result: Path | None,
                         beacon_sigma: float, target_mm: float, target_deg: float, trials: int, seed: int,
                         step_deg: float = 1.0) -> None:
    """Layouts (paper's, the given one, the designed one), accuracy needed, propagation; JSON and CSV into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    hs = np.arange(0.0, 360.0, step_deg)
    hs_cal = np.arange(0.0, 360.0, max(step_deg, 5.0))
    rig = _rig(result)
    exact = with_calibration_sigma(rig, np.zeros(15))
    layouts = {"paper Table 4": paper_beacons()}
    if beacons_file is not None:
        try:
            layouts[beacons_file.name] = load_beacons_csv(beacons_file, default_sigma_mm=beacon_sigma)
        except NavigationError as exc:
            raise typer.BadParameter(str(exc), param_hint="--beacons") from None
    doc: dict = {"layouts": {}, "beacon_sigma_mm": beacon_sigma}
    if design:
        d = design_layout(exact, beacon_sigma, target_mm, target_deg)   # screened at 5°, verified at every degree
        layouts["proposed"] = d.beacons
        (out / "proposed-beacons.csv").write_text(beacons_csv(d.beacons))
        doc["design"] = {"parameters": d.parameters, "layouts_tried": len(d.tried)}
        typer.echo(f"proposed: {len(d.beacons)} beacons: {d.parameters['n_ring']} per ring on the frame's sides at "
                   f"z = {', '.join(f'{h:g}' for h in d.parameters['ring_heights_mm'])} mm, {d.parameters['n_top']} "
                   f"on the top face on a {d.parameters['top_radius_mm']:g} mm circle ({len(d.tried)} layouts tried); "
                   f"written to {out / 'proposed-beacons.csv'}")
    reports = [evaluate_layout(exact, b, name, hs, beacon_sigma) for name, b in layouts.items()]
    typer.echo(f"\nlayouts over a full turn ({step_deg:g}° steps), exact calibration, beacons {beacon_sigma:g} mm:")
    typer.echo(format_layouts(reports))
    for rep in reports:
        doc["layouts"][rep.name] = layout_summary(rep)
        b = rep.beacons
        need = {f"{p}mm_{r}deg": survey_sigma_needed(exact, b, p, r, hs) for p, r in ((0.1, 0.01), (target_mm, target_deg))}
        need_med = survey_sigma_needed(exact, b, 0.1, 0.01, hs, worst=False)
        doc["layouts"][rep.name]["survey_sigma_needed_mm"] = {**need, "0.1mm_0.01deg_median_heading": need_med}
        typer.echo(f"{rep.name}: beacon survey 1σ needed for 0.1 mm and 0.01° on every heading with a pose: "
                   f"{need['0.1mm_0.01deg']:.4f} mm (median heading {need_med:.4f} mm); for {target_mm:g} mm and "
                   f"{target_deg:g}°: {need[f'{target_mm}mm_{target_deg}deg']:.4f} mm")
    if propagation:
        typer.echo(f"\npropagation of calibration (1σ per camera: {_fmt3(np.degrees(rig.cameras[rig.ids[0]].sigma[9:12]))}° "
                   f"about the body axes, {_fmt3(rig.cameras[rig.ids[0]].sigma[12:15], '{:.2f}')} mm) and beacon "
                   f"uncertainty into the pose, linearised against Monte Carlo ({trials} trials):")
        doc["propagation"] = []
        for rep in reports:
            b = rep.beacons
            for psi in [h.heading_deg for h in rep.headings if h.n_beacons >= 3][::max(1, int(round(30 / step_deg)))]:
                pose = heading_pose(psi)
                vis = visible_beacons(rig, b, pose, 20.0)
                lin = propagate_linear(rig, b, pose, vis)
                mc = propagate_monte_carlo(rig, b, pose, vis, trials=trials, seed=seed)
                ratio = np.r_[mc.sigma_rotation_deg / lin.sigma_rotation_deg, mc.sigma_position_mm / lin.sigma_position_mm]
                doc["propagation"].append({"layout": rep.name, "heading_deg": psi,
                                           "linear": {"rotation_deg": lin.sigma_rotation_deg.tolist(),
                                                      "position_mm": lin.sigma_position_mm.tolist()},
                                           "monte_carlo": {"rotation_deg": mc.sigma_rotation_deg.tolist(),
                                                           "position_mm": mc.sigma_position_mm.tolist()},
                                           "ratio_mc_to_linear": ratio.tolist()})
                typer.echo(f"  {rep.name:>14} ψ {psi:5.0f}°  linear {_fmt3(lin.sigma_rotation_deg)}° "
                           f"{_fmt3(lin.sigma_position_mm, '{:.2f}')} mm   MC {_fmt3(mc.sigma_rotation_deg)}° "
                           f"{_fmt3(mc.sigma_position_mm, '{:.2f}')} mm   MC/linear {ratio.min():.3f}..{ratio.max():.3f}"
                           f" ({mc.seconds * 1e3:.0f} ms)")
        typer.echo("\ncalibration accuracy needed (per camera, σ_pos = 6 mm/deg x σ_rot, as the paper's 0.6 mm / 0.1°; "
                   f"headings in {hs_cal[1] - hs_cal[0]:g}° steps):")
        doc["calibration_needed"] = {}
        for rep in reports:
            for label, (p, r, worst) in {f"{target_mm:g} mm / {target_deg:g}° worst heading": (target_mm, target_deg, True),
                                         "paper's achieved 1.83 mm / 0.173° median heading": (1.83, 0.173, False)}.items():
                c = calibration_needed(exact, rep.beacons, p, r, hs_cal, worst=worst)
                doc["calibration_needed"].setdefault(rep.name, {})[label] = {
                    k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in c.items()}
                verdict = (f"σ_rot <= {c['rotation_deg']:.4f}° and σ_pos <= {c['position_mm']:.3f} mm"
                           if c["rotation_deg"] > 0 else "not reachable: the beacons alone exceed it")
                typer.echo(f"  {rep.name:>14}, {label}: {verdict}")
            typer.echo(f"  {rep.name:>14}: with the paper's requirement (1 mm, 0.17°) as 1σ the pose σ would be "
                       f"{_fmt3(c['paper_requirement_rotation_deg'])}° and "
                       f"{_fmt3(c['paper_requirement_position_mm'], '{:.2f}')} mm (median heading); with exact "
                       f"calibration {_fmt3(c['floor_rotation_deg'])}° and {_fmt3(c['floor_position_mm'], '{:.2f}')} mm")
    (out / "navigation-analysis.json").write_text(json.dumps(doc, indent=2, default=float) + "\n")
    typer.echo(f"\nwrote {out / 'navigation-analysis.json'}")


def register(app: typer.Typer) -> None:
    """Add ``error-analysis`` to the ``mfns`` app."""
    app.command("error-analysis")(error_analysis)
