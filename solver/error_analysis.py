"""Paper Section 3 "Error Analysis" (eqs. 4-10, Table 1, Figures 4-6) by vectorised Monte Carlo.

Model (Table 1): camera Z with alpha_x = alpha_y = 1600 px, (u0, v0) = (640, 512), extrinsics
zero (C_b^z = I from Euler 2-1-3 angles (0, 0, 0), t = 0), so a beacon at P_w has camera
coordinates P_c = R P_w + t = P_w and u = alpha_x X_c / Z_c + u0 (eq. 4). Only u is simulated.

Choices this module makes (Table 1 leaves them open):

* Beacons: X_w ~ U(0, 1000) mm and Z_w ~ U(100, 1000) mm (Table 1 says 0..1000; Z_w is kept
  >= 100 mm so the beacon stays well in front of the camera, otherwise u diverges). Y_w = 0 by
  default (Table 1 has "-": Y_w does not enter u for the beacon and position groups);
  ``y_range=(0, 1000)`` draws it uniformly instead. ``in_image=True`` keeps only beacons whose
  nominal u lies inside a 1280 px wide image (rejection sampling); Table 1 literally puts
  most beacons far outside the field of view (X_w/Z_w up to 10).
* Perturbations: isotropic Gaussian with sigma per axis = the error level, for all three groups:
  dP_w ~ N(0, level^2 I_3) mm (eq. 7), dT ~ N(0, level^2 I_3) mm (eq. 8),
  (dphi, dtheta, dpsi) ~ N(0, level^2 I_3) deg (eqs. 9-10, C = R3(psi) R1(phi) R2(theta)).
* Each trial draws its own beacon and its own unit-sigma perturbation n; level k uses
  level_k * n with the same draws (common random numbers), so a curve is smooth in the level.
  Each group uses its own random stream (seed, group index).

With R = I and t = 0, eqs. (7) and (8) are the same function of the perturbation, so the
beacon and the camera-position curves agree up to sampling noise: a property of the model.

First-order slope: du = J . n level with J the gradient of u w.r.t. the perturbation, so
RMS(du) ~= level sqrt(E_beacons |J|^2) for the isotropic Gaussian; ``linear_slope`` returns
that (px per mm or px per deg). At P_c = (X, Y, Z):
  beacon / position: J = alpha (1/Z, 0, -X/Z^2)
  attitude (per rad): J = alpha (X Y / Z^2, -(1 + X^2/Z^2), Y / Z)   [(dphi, dtheta, dpsi)]
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

ALPHA_X = 1600.0
ALPHA_Y = 1600.0
U0 = 640.0
V0 = 512.0
IMAGE_WIDTH = 1280

GROUPS = ("beacon", "position", "attitude")
UNITS = {"beacon": "mm", "position": "mm", "attitude": "deg"}
TITLES = {
    "beacon": "Pixel error of u caused by the beacon position error (paper Fig. 4)",
    "position": "Pixel error of u caused by the camera position error (paper Fig. 5)",
    "attitude": "Pixel error of u caused by the camera attitude error (paper Fig. 6)",
}
DEFAULT_LEVELS = {
    "beacon": np.linspace(0.0, 2.0, 11),
    "position": np.linspace(0.0, 2.0, 11),
    "attitude": np.linspace(0.0, 0.5, 11),
}


@dataclass(frozen=True)
class BeaconDistribution:
    """Where the beacons are drawn (mm), in the world = MFNS = camera Z frame."""

    x_range: tuple[float, float] = (0.0, 1000.0)
    y_range: tuple[float, float] = (0.0, 0.0)
    z_range: tuple[float, float] = (100.0, 1000.0)
    in_image: bool = False

    def sample(self, rng: np.random.Generator, n: int) -> NDArray[np.float64]:
        """(n, 3) beacon positions; with ``in_image`` only those with 0 <= u < image width."""
        out = np.empty((0, 3))
        while out.shape[0] < n:
            m = 2 * (n - out.shape[0]) + 16
            P = np.column_stack([rng.uniform(*self.x_range, m), rng.uniform(*self.y_range, m),
                                 rng.uniform(*self.z_range, m)])
            if self.in_image:
                u = ALPHA_X * P[:, 0] / P[:, 2] + U0
                P = P[(u >= 0.0) & (u < IMAGE_WIDTH)]
            out = np.vstack([out, P])
        return out[:n]


@dataclass
class Curve:
    """RMS pixel error of u against the error level of one group (one of Figures 4-6)."""

    levels: NDArray[np.float64]
    rms_px: NDArray[np.float64]
    unit: str
    group: str = ""
    slope_linear: float = float("nan")  # px per unit, first order (mean squared Jacobian)
    trials: int = 0
    seconds: float = 0.0
    extra: dict = field(default_factory=dict)

    def slope_fit(self) -> float:
        """Least-squares slope of a line through the origin (px per unit)."""
        x, y = np.asarray(self.levels), np.asarray(self.rms_px)
        return float(x @ y / (x @ x))

    def r_squared(self) -> float:
        """R^2 of the line through the origin (1 - SS_res / SS_tot, SS_tot about the mean)."""
        x, y = np.asarray(self.levels), np.asarray(self.rms_px)
        res = y - self.slope_fit() * x
        tot = y - y.mean()
        return float(1.0 - (res @ res) / (tot @ tot))

    def at(self, level: float) -> float:
        """RMS pixel error interpolated at ``level`` (linear between the swept levels)."""
        return float(np.interp(level, self.levels, self.rms_px))


# --- the model, vectorised --------------------------------------------------------------

def euler213_matrices(phi_rad: ArrayLike, theta_rad: ArrayLike, psi_rad: ArrayLike) -> NDArray[np.float64]:
    """(..., 3, 3) stack of C = R3(psi) R1(phi) R2(theta) (CONVENTIONS.md, paper eq. 9)."""
    phi, theta, psi = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (phi_rad, theta_rad, psi_rad)))
    cf, sf, ct, st, cp, sp = np.cos(phi), np.sin(phi), np.cos(theta), np.sin(theta), np.cos(psi), np.sin(psi)
    C = np.empty(phi.shape + (3, 3))
    C[..., 0, 0] = cp * ct + sp * st * sf
    C[..., 0, 1] = sp * cf
    C[..., 0, 2] = -cp * st + sp * ct * sf
    C[..., 1, 0] = -sp * ct + cp * st * sf
    C[..., 1, 1] = cp * cf
    C[..., 1, 2] = sp * st + cp * ct * sf
    C[..., 2, 0] = cf * st
    C[..., 2, 1] = -sf
    C[..., 2, 2] = ct * cf
    return C


def project_u(P_w: NDArray[np.float64], R: NDArray[np.float64], t: NDArray[np.float64]) -> NDArray[np.float64]:
    """u = alpha_x (r1 . P_w + t_x) / (r3 . P_w + t_z) + u0 (eq. 4); R (3,3) or (..., 3, 3)."""
    Pc = np.einsum("...ij,...j->...i", R, P_w) + t
    return ALPHA_X * Pc[..., 0] / Pc[..., 2] + U0


def pixel_errors(group: str, P_w: NDArray[np.float64], delta: NDArray[np.float64]) -> NDArray[np.float64]:
    """Exact du (px) for beacons P_w (..., 3) and perturbations delta (..., 3): eqs. (7), (8), (10).

    ``delta`` is mm for "beacon" and "position" and radians (dphi, dtheta, dpsi) for "attitude".
    The nominal extrinsics are Table 1's: Euler (0, 0, 0), t = 0.
    """
    R = euler213_matrices(0.0, 0.0, 0.0)
    t = np.zeros(3)
    u = project_u(P_w, R, t)
    if group == "beacon":
        return project_u(P_w + delta, R, t) - u
    if group == "position":
        return project_u(P_w, R, t + delta) - u
    if group == "attitude":
        Rp = euler213_matrices(delta[..., 0], delta[..., 1], delta[..., 2])
        return project_u(P_w, Rp, t) - u
    raise ValueError(f"unknown group {group!r}; expected one of {GROUPS}")


def jacobian_u(group: str, P_w: NDArray[np.float64]) -> NDArray[np.float64]:
    """(..., 3) analytic gradient of u w.r.t. the perturbation at zero extrinsics (px/mm or px/rad)."""
    X, Y, Z = P_w[..., 0], P_w[..., 1], P_w[..., 2]
    if group in ("beacon", "position"):
        return ALPHA_X * np.stack([1.0 / Z, np.zeros_like(Z), -X / Z**2], axis=-1)
    if group == "attitude":
        return ALPHA_X * np.stack([X * Y / Z**2, -(1.0 + X**2 / Z**2), Y / Z], axis=-1)
    raise ValueError(f"unknown group {group!r}; expected one of {GROUPS}")


def _to_model_units(group: str) -> float:
    """Factor from the level's unit (mm or deg) to the model's delta unit (mm or rad)."""
    return np.pi / 180.0 if group == "attitude" else 1.0


def linear_slope(group: str, beacons: BeaconDistribution | None = None, samples: int = 400_000,
                 seed: int = 12345, P_w: NDArray[np.float64] | None = None) -> float:
    """First-order RMS slope sqrt(E|J|^2) in px per mm (px per deg for "attitude")."""
    if P_w is None:
        P_w = (beacons or BeaconDistribution()).sample(np.random.default_rng(seed), samples)
    J = jacobian_u(group, P_w) * _to_model_units(group)
    return float(np.sqrt(np.mean(np.sum(J**2, axis=-1))))


def monte_carlo_pixel_error(group: str, levels: ArrayLike | None = None, trials: int = 10_000, seed: int = 0,
                            beacons: BeaconDistribution | None = None) -> Curve:
    """RMS du over ``trials`` MC trials at each error level, all levels in one numpy expression."""
    if group not in GROUPS:
        raise ValueError(f"unknown group {group!r}; expected one of {GROUPS}")
    lv = np.asarray(DEFAULT_LEVELS[group] if levels is None else levels, dtype=float)
    beacons = beacons or BeaconDistribution()
    t0 = time.perf_counter()
    rng = np.random.default_rng([seed, GROUPS.index(group)])
    P = beacons.sample(rng, trials)                      # (N, 3)
    n = rng.standard_normal((trials, 3))                 # unit-sigma perturbation directions
    delta = lv[:, None, None] * _to_model_units(group) * n[None, :, :]   # (L, N, 3)
    du = pixel_errors(group, np.broadcast_to(P, delta.shape), delta)      # (L, N)
    rms = np.sqrt(np.mean(du**2, axis=1))
    seconds = time.perf_counter() - t0
    return Curve(levels=lv, rms_px=rms, unit=UNITS[group], group=group,
                 slope_linear=linear_slope(group, beacons), trials=trials, seconds=seconds,
                 extra={"slope_linear_same_beacons": linear_slope(group, P_w=P)})


def section3_curves(trials: int = 10_000, seed: int = 0, levels: dict[str, ArrayLike] | None = None,
                    beacons: BeaconDistribution | None = None) -> dict[str, Curve]:
    """The three curves of Figures 4-6 keyed by group name."""
    levels = levels or {}
    return {g: monte_carlo_pixel_error(g, levels.get(g), trials=trials, seed=seed, beacons=beacons) for g in GROUPS}


def paper_claim(curves: dict[str, Curve], position_mm: float = 1.0, attitude_deg: float = 0.17) -> dict[str, float]:
    """RMS px at the paper's thresholds (<1 mm, <0.17 deg): from the MC curve and first order."""
    return {
        "position_mc_px": curves["position"].at(position_mm),
        "position_linear_px": curves["position"].slope_linear * position_mm,
        "attitude_mc_px": curves["attitude"].at(attitude_deg),
        "attitude_linear_px": curves["attitude"].slope_linear * attitude_deg,
    }


# --- output -----------------------------------------------------------------------------

def to_csv(curve: Curve) -> str:
    """CSV with the level, the MC RMS and the first-order prediction."""
    lines = [f"level_{curve.unit},rms_px,linear_px"]
    for x, y in zip(curve.levels, curve.rms_px):
        lines.append(f"{x:.6g},{y:.6g},{curve.slope_linear * x:.6g}")
    return "\n".join(lines) + "\n"


def _nice_ticks(vmax: float, count: int = 5) -> NDArray[np.float64]:
    if not np.isfinite(vmax) or vmax <= 0:
        return np.array([0.0, 1.0])
    raw = vmax / count
    mag = 10 ** np.floor(np.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw)
    return np.arange(0.0, vmax + step * 0.999, step)


def _esc(s: str) -> str:
    return s.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


def to_svg(curve: Curve, title: str | None = None, width: int = 640, height: int = 420) -> str:
    """A line plot of RMS px against the level: axes, ticks, labels, MC dots and the linear line."""
    title = title if title is not None else TITLES.get(curve.group, curve.group)
    ml, mr, mt, mb = 70, 20, 40, 55
    pw, ph = width - ml - mr, height - mt - mb
    x = np.asarray(curve.levels, float)
    y = np.asarray(curve.rms_px, float)
    xt = _nice_ticks(float(x.max()))
    yt = _nice_ticks(float(max(y.max(), np.nanmax(curve.slope_linear * x)) if np.isfinite(curve.slope_linear) else y.max()))
    xmax, ymax = float(xt[-1]), float(yt[-1])

    def X(v: float) -> float:
        return ml + pw * v / xmax

    def Y(v: float) -> float:
        return mt + ph * (1.0 - v / ymax)

    el = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
          f'viewBox="0 0 {width} {height}" font-family="sans-serif" font-size="12">',
          f'<rect width="{width}" height="{height}" fill="white"/>',
          f'<text x="{width / 2:.1f}" y="22" text-anchor="middle" font-size="14">{_esc(title)}</text>']
    for v in xt:
        el.append(f'<line x1="{X(v):.1f}" y1="{mt}" x2="{X(v):.1f}" y2="{mt + ph}" stroke="#eee"/>')
        el.append(f'<line x1="{X(v):.1f}" y1="{mt + ph}" x2="{X(v):.1f}" y2="{mt + ph + 5}" stroke="black"/>')
        el.append(f'<text x="{X(v):.1f}" y="{mt + ph + 18}" text-anchor="middle">{v:g}</text>')
    for v in yt:
        el.append(f'<line x1="{ml}" y1="{Y(v):.1f}" x2="{ml + pw}" y2="{Y(v):.1f}" stroke="#eee"/>')
        el.append(f'<line x1="{ml - 5}" y1="{Y(v):.1f}" x2="{ml}" y2="{Y(v):.1f}" stroke="black"/>')
        el.append(f'<text x="{ml - 8}" y="{Y(v) + 4:.1f}" text-anchor="end">{v:g}</text>')
    el.append(f'<line x1="{ml}" y1="{mt + ph}" x2="{ml + pw}" y2="{mt + ph}" stroke="black"/>')
    el.append(f'<line x1="{ml}" y1="{mt}" x2="{ml}" y2="{mt + ph}" stroke="black"/>')
    label = {"beacon": "beacon position error", "position": "camera position error",
             "attitude": "camera attitude error"}.get(curve.group, "error level")
    el.append(f'<text x="{ml + pw / 2:.1f}" y="{height - 12}" text-anchor="middle">'
              f'{_esc(label)} (σ per axis, {curve.unit})</text>')
    el.append(f'<text x="16" y="{mt + ph / 2:.1f}" text-anchor="middle" '
              f'transform="rotate(-90 16 {mt + ph / 2:.1f})">RMS pixel error of u (px)</text>')
    if np.isfinite(curve.slope_linear):
        el.append(f'<line class="linear" x1="{X(0):.1f}" y1="{Y(0):.1f}" x2="{X(x.max()):.1f}" '
                  f'y2="{Y(curve.slope_linear * x.max()):.1f}" stroke="#d62728" stroke-dasharray="6 4"/>')
    pts = " ".join(f"{X(a):.1f},{Y(b):.1f}" for a, b in zip(x, y))
    el.append(f'<polyline class="mc" points="{pts}" fill="none" stroke="#1f77b4" stroke-width="1.5"/>')
    el.extend(f'<circle cx="{X(a):.1f}" cy="{Y(b):.1f}" r="3" fill="#1f77b4"/>' for a, b in zip(x, y))
    el.append(f'<text x="{ml + 10}" y="{mt + 14}" fill="#1f77b4">● Monte Carlo RMS ({curve.trials} trials)</text>')
    el.append(f'<text x="{ml + 10}" y="{mt + 30}" fill="#d62728">- - first order: '
              f'{curve.slope_linear:.4g} px/{curve.unit}</text>')
    el.append("</svg>")
    return "\n".join(el) + "\n"
