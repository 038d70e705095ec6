"""``mfns error-analysis``: paper Section 3 (Figures 4-6) by Monte Carlo, written as CSV and SVG."""

from __future__ import annotations

import time
from pathlib import Path

import typer

from solver.error_analysis import GROUPS, TITLES, BeaconDistribution, paper_claim, section3_curves, to_csv, to_svg


def _claim_line(name: str, claim: dict[str, float]) -> str:
    return (f"{name:28} 1 mm -> {claim['position_mc_px']:7.3f} px (first order {claim['position_linear_px']:7.3f})"
            f"   0.17 deg -> {claim['attitude_mc_px']:7.3f} px (first order {claim['attitude_linear_px']:7.3f})")


def error_analysis(
    out: Path = typer.Option(..., "--out", help="Directory for <group>.csv and <group>.svg."),
    trials: int = typer.Option(10_000, "--trials", min=10, help="Monte Carlo trials per error level."),
    seed: int = typer.Option(0, "--seed", help="Random seed."),
    in_image: bool = typer.Option(False, "--in-image", help="Keep only beacons whose nominal u is inside the 1280 px image."),
    y_uniform: bool = typer.Option(False, "--y-uniform", help="Draw Y_w uniformly in 0..1000 mm instead of Y_w = 0."),
) -> None:
    """Pixel error of u against beacon, camera-position and camera-attitude error (paper Section 3, Table 1)."""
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


def register(app: typer.Typer) -> None:
    """Add ``error-analysis`` to the ``mfns`` app."""
    app.command("error-analysis")(error_analysis)
