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


# =====================================================================================
# Navigation error analysis (issue 7): beacon layout design and the propagation of beacon
# and calibration uncertainty into the pose, by linearisation and by Monte Carlo.
#
# Frames as CONVENTIONS.md and solver/navigation.py: the beacon frame is turntable-centred
# (the paper's Section 5 "world"), the body turns about its Z axis, the pose is C_w^b and
# O_b; attitude σ are about the body axes (deg), position σ along the beacon frame's (mm).
# =====================================================================================

from solver.camera import PinholeCamera  # noqa: E402 - the navigation part only
from solver.frames import euler213_to_matrix  # noqa: E402
from solver.navigation import (  # noqa: E402
    BeaconMap, Observations, Pose, Rig, RigCamera, calibration_terms, observation_covariance, predicted_covariance,
    project_observations, visible_beacons,
)

# Table 2 (fx, fy, cx, cy, dist) and Table 3 (Euler 2-1-3 of C_k^b in deg, r_bk^b in mm): SCENARIO.md.
PAPER_CAMERAS = {
    "x": ((1599.26136, 1599.93302, 632.61591, 522.17870), (-0.13013, 0.28701, -0.00040, -0.00004, 0.0),
          (-0.5788, -90.3523, 0.0395), (76.1319, -36.8373, 78.8949)),
    "y": ((1605.35286, 1603.54359, 619.71227, 505.99361), (-0.11276, 0.01776, -0.00031, 0.00057, 0.0),
          (90.1636, -0.5501, 0.1925), (-32.5004, 75.7149, 76.9967)),
    "z": ((1611.21596, 1610.79607, 649.51210, 531.29472), (-0.10481, 0.15881, -0.00137, 0.00184, 0.0),
          (-0.1076, -0.7211, 1.1690), (34.1604, 30.8251, 119.7096)),
}
PAPER_BEACONS_MM = np.array([  # Table 4, beacon frame
    [487.4734, -720.0265, 240.8359], [-51.2618, -737.6155, 164.7393], [-366.1525, -711.8317, 131.2681],
    [-458.8302, -215.2964, -69.2627], [-454.6380, 410.3959, -60.6549], [-117.4392, 296.0537, 83.0754],
    [182.4478, 279.1964, 143.2510], [481.8346, 252.9609, 217.5775], [647.3834, -127.6167, 178.7407],
    [-122.5798, -44.9064, 562.5394]])
PAPER_BEACON_SIGMA_MM = 0.3963
DESIGN_FRAME_MM = ((-500.0, 500.0), (-750.0, 750.0), (-150.0, 850.0))
"""The steel frame around the turntable for the layout design, mm in the beacon frame: about
1 x 1.5 x 1 m (the paper: "approximately 1 x 1 x 1.5 m"; Table 4's beacons span 1.1 x 1.15 x 0.63 m,
so the 1.5 m is taken along Y). Beacons go on its faces."""
CALIBRATION_ORDER = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "rot_x", "rot_y", "rot_z", "x", "y", "z")


def calibration_sigma_vector(rotation_deg: float = 0.0, position_mm: float = 0.0, focal_px: float = 0.0,
                             centre_px: float = 0.0) -> NDArray[np.float64]:
    """A camera's 1σ in solver/navigation.py's calibration order: rotation about the body axes (deg
    -> rad), position (mm), fx/fy and cx/cy (px); distortion 0."""
    return np.r_[focal_px, focal_px, centre_px, centre_px, np.zeros(5), np.full(3, np.radians(rotation_deg)),
                 np.full(3, position_mm)]


def paper_rig(calibration_sigma: NDArray[np.float64] | None = None, size: tuple[int, int] = (1280, 1024)) -> Rig:
    """The paper's three cameras (Tables 2 and 3) as a navigation rig, with an optional calibration 1σ (15,)."""
    sig = np.zeros(15) if calibration_sigma is None else np.asarray(calibration_sigma, float)
    cams = {}
    for cid, (f, dist, euler, r) in PAPER_CAMERAS.items():
        K = np.array([[f[0], 0.0, f[2]], [0.0, f[1], f[3]], [0.0, 0.0, 1.0]])
        cams[cid] = RigCamera(cid, PinholeCamera(K, np.asarray(dist, float), *size), euler213_to_matrix(euler),
                              np.asarray(r, float), sig.copy())
    return Rig(cams)


def with_calibration_sigma(rig: Rig, sigma: NDArray[np.float64]) -> Rig:
    """The same rig with every camera's calibration 1σ (15,) replaced."""
    return Rig({k: RigCamera(c.id, c.camera, c.C_k_b, c.r_bk_b, np.asarray(sigma, float).copy())
                for k, c in rig.cameras.items()})


def paper_beacons(sigma_mm: float = PAPER_BEACON_SIGMA_MM) -> BeaconMap:
    return BeaconMap.from_arrays(PAPER_BEACONS_MM, sigma_mm)


def heading_pose(psi_deg: float) -> Pose:
    """The body on the turntable at main angle ψ: C_w^b = R3(ψ), O_b = 0 (Section 5's truth)."""
    return Pose.from_euler([0.0, 0.0, psi_deg], [0.0, 0.0, 0.0])


@dataclass
class HeadingPrediction:
    heading_deg: float
    visible: dict[str, list[str]]
    sigma_rotation_deg: NDArray[np.float64]
    """1σ about the body axes, NaN when fewer than three beacons are seen."""
    sigma_position_mm: NDArray[np.float64]

    @property
    def n_beacons(self) -> int:
        return sum(len(v) for v in self.visible.values())

    @property
    def n_cameras(self) -> int:
        return sum(1 for v in self.visible.values() if v)


@dataclass
class LayoutReport:
    """A beacon layout over the headings of a full turn: what is seen and the predicted pose 1σ."""

    name: str
    beacons: BeaconMap
    headings: list[HeadingPrediction]
    beacon_sigma_mm: float

    @property
    def min_beacons(self) -> int:
        return min(h.n_beacons for h in self.headings)

    @property
    def min_cameras(self) -> int:
        return min(h.n_cameras for h in self.headings)

    def posable(self, need: int = 3) -> list[HeadingPrediction]:
        return [h for h in self.headings if h.n_beacons >= need]

    @property
    def worst_rotation_deg(self) -> NDArray[np.float64]:
        """Largest 1σ per body axis over the headings that give a pose (deg)."""
        p = self.posable()
        return np.max([h.sigma_rotation_deg for h in p], axis=0) if p else np.full(3, np.nan)

    @property
    def worst_position_mm(self) -> NDArray[np.float64]:
        p = self.posable()
        return np.max([h.sigma_position_mm for h in p], axis=0) if p else np.full(3, np.nan)

    @property
    def median_rotation_deg(self) -> NDArray[np.float64]:
        p = self.posable()
        return np.median([h.sigma_rotation_deg for h in p], axis=0) if p else np.full(3, np.nan)

    @property
    def median_position_mm(self) -> NDArray[np.float64]:
        p = self.posable()
        return np.median([h.sigma_position_mm for h in p], axis=0) if p else np.full(3, np.nan)

    def meets(self, min_beacons: int = 4, min_cameras: int = 2, position_mm: float = 0.5,
              rotation_deg: float = 0.05) -> bool:
        """Every heading sees ``min_beacons`` over ``min_cameras`` and the worst σ is within the targets."""
        return (self.min_beacons >= min_beacons and self.min_cameras >= min_cameras
                and bool(np.all(self.worst_position_mm <= position_mm))
                and bool(np.all(self.worst_rotation_deg <= rotation_deg)))


def evaluate_layout(rig: Rig, beacons: BeaconMap, name: str = "layout", headings_deg: ArrayLike | None = None,
                    beacon_sigma_mm: float | None = None, centroid_sigma_px: float = 0.05, margin_px: float = 20.0,
                    include_calibration: bool = False) -> LayoutReport:
    """Visibility and predicted pose 1σ of a layout at every heading (default 0..359° in 1° steps).

    ``beacon_sigma_mm`` overrides the map's survey σ; ``margin_px``: a beacon counts as seen
    when it projects this far inside the image (a blob must be whole to be measured).
    """
    hs = np.arange(0.0, 360.0, 1.0) if headings_deg is None else np.asarray(headings_deg, float)
    bm = beacons if beacon_sigma_mm is None else BeaconMap(beacons.ids, beacons.positions_mm,
                                                          np.full(len(beacons), float(beacon_sigma_mm)))
    out = []
    for psi in hs:
        pose = heading_pose(float(psi))
        vis = visible_beacons(rig, bm, pose, margin_px)
        if sum(len(v) for v in vis.values()) >= 3:
            cov = predicted_covariance(rig, bm, pose, vis, centroid_sigma_px, include_calibration)
            sr, sp = np.degrees(np.sqrt(np.diag(cov)[:3])), np.sqrt(np.diag(cov)[3:])
        else:
            sr = sp = np.full(3, np.nan)
        out.append(HeadingPrediction(float(psi), vis, sr, sp))
    return LayoutReport(name, bm, out, float(bm.sigma_mm.max()) if len(bm) else 0.0)


def _on_walls(azimuth_deg: NDArray[np.float64], z_mm: float, frame=DESIGN_FRAME_MM) -> NDArray[np.float64]:
    """Where horizontal rays from the Z axis at height z meet the frame's side faces, (n, 3) mm."""
    (x0, x1), (y0, y1), _ = frame
    a = np.radians(azimuth_deg)
    dx, dy = np.cos(a), np.sin(a)
    with np.errstate(divide="ignore"):
        tx = np.where(dx > 0, x1 / dx, np.where(dx < 0, x0 / dx, np.inf))
        ty = np.where(dy > 0, y1 / dy, np.where(dy < 0, y0 / dy, np.inf))
    t = np.minimum(tx, ty)
    return np.column_stack([t * dx, t * dy, np.full(len(a), z_mm)])


def ring_layout(n_ring: int, ring_heights_mm: tuple[float, ...], n_top: int, top_radius_mm: float,
                frame=DESIGN_FRAME_MM, stagger: bool = True) -> BeaconMap:
    """Beacons on the frame: ``n_ring`` per ring on the side faces at each height (equal azimuth
    steps, each ring turned by half a step from the one below when ``stagger``), and ``n_top`` on
    the top face on a circle of ``top_radius_mm`` about the turntable axis."""
    pts = []
    for j, z in enumerate(ring_heights_mm):
        az = np.arange(n_ring) * 360.0 / n_ring + (0.5 * 360.0 / n_ring * j if stagger else 0.0)
        pts.append(_on_walls(az, z, frame))
    if n_top:
        a = np.radians(np.arange(n_top) * 360.0 / n_top + 15.0)
        pts.append(np.column_stack([top_radius_mm * np.cos(a), top_radius_mm * np.sin(a), np.full(n_top, frame[2][1])]))
    return BeaconMap.from_arrays(np.vstack(pts), 0.4)


@dataclass
class LayoutDesign:
    beacons: BeaconMap
    report: LayoutReport
    parameters: dict
    tried: list[tuple[dict, bool, int]]
    """(parameters, meets the targets, beacon count) of every layout tried, in order."""


def design_layout(rig: Rig, beacon_sigma_mm: float = 0.4, position_mm: float = 0.5, rotation_deg: float = 0.05,
                  min_beacons: int = 4, min_cameras: int = 2, centroid_sigma_px: float = 0.05,
                  margin_px: float = 20.0, coarse_step_deg: float = 5.0) -> LayoutDesign:
    """The ring layout with the fewest beacons (then the smallest worst σ) meeting the targets at every heading.

    Searched: one or two rings of 8..16 beacons on the frame's sides near the height of cameras
    X and Y (which look horizontally from about 78 mm), and 0..6 on the top face for camera Z
    (which looks up along the turntable axis) on a circle of 150 or 250 mm. Each layout is
    screened at ``coarse_step_deg`` headings and a passing one verified at every degree.
    """
    options = []
    for n_ring in (8, 10, 12, 14, 16):
        for heights in ((80.0,), (-20.0, 180.0), (0.0, 160.0)):
            for n_top in (0, 3, 4, 6):
                for radius in ((150.0, 250.0) if n_top else (150.0,)):
                    options.append({"n_ring": n_ring, "ring_heights_mm": heights, "n_top": n_top,
                                    "top_radius_mm": radius})
    options.sort(key=lambda o: o["n_ring"] * len(o["ring_heights_mm"]) + o["n_top"])
    tried: list[tuple[dict, bool, int]] = []
    best: LayoutDesign | None = None
    coarse = np.arange(0.0, 360.0, coarse_step_deg)
    for o in options:
        count = o["n_ring"] * len(o["ring_heights_mm"]) + o["n_top"]
        if best is not None and count > len(best.beacons):
            break
        bm = ring_layout(**o)
        rep = evaluate_layout(rig, bm, "proposed", coarse, beacon_sigma_mm, centroid_sigma_px, margin_px)
        ok = rep.meets(min_beacons, min_cameras, position_mm, rotation_deg)
        if ok:
            rep = evaluate_layout(rig, bm, "proposed", None, beacon_sigma_mm, centroid_sigma_px, margin_px)
            ok = rep.meets(min_beacons, min_cameras, position_mm, rotation_deg)
        tried.append((o, ok, count))
        if ok and (best is None or np.max(rep.worst_position_mm) < np.max(best.report.worst_position_mm)):
            best = LayoutDesign(bm, rep, o, tried)
    if best is None:
        raise ValueError("no layout of the searched family meets the targets")
    best.tried = tried
    return best


@dataclass
class _HeadingModel:
    """One heading's linearised observation model: S = σc² I + s_b² B + s_c² H, pose covariance (Jᵀ S⁻¹ J)⁻¹."""

    J: NDArray[np.float64]
    B: NDArray[np.float64]
    """Beacon term per (mm)² of survey σ (or for the map's own σ when built with ``unit_beacons=False``)."""
    H: NDArray[np.float64]
    """Calibration term for the rig's calibration σ (scaled by s_c²)."""

    def sigmas(self, centroid_px: float, s_b: float, s_c: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        S = centroid_px**2 * np.eye(len(self.J)) + s_b**2 * self.B + s_c**2 * self.H
        info = self.J.T @ np.linalg.solve(S, self.J)
        if np.linalg.cond(info) > 1e14:
            return np.full(3, np.inf), np.full(3, np.inf)
        d = np.diag(np.linalg.inv(info))
        return np.degrees(np.sqrt(d[:3])), np.sqrt(d[3:])


def _heading_models(rig: Rig, beacons: BeaconMap, headings_deg: ArrayLike, margin_px: float,
                    unit_beacons: bool) -> list[_HeadingModel]:
    cams = list(rig.cameras.values())
    unit = BeaconMap(beacons.ids, beacons.positions_mm, np.ones(len(beacons)) if unit_beacons else beacons.sigma_mm)
    out = []
    for psi in np.asarray(headings_deg, float):
        pose = heading_pose(float(psi))
        vis = visible_beacons(rig, beacons, pose, margin_px)
        ci, bi = _observations(rig, beacons, vis)
        if len(ci) < 3:
            continue
        proj = project_observations(cams, ci, beacons.positions_mm[bi], pose)
        obs = Observations(ci, proj.uv, bi)
        B = observation_covariance(proj, obs, unit, 0.0, None)
        cal = calibration_terms(cams, obs, beacons.positions_mm[bi], pose)
        H = observation_covariance(proj, obs, unit, 0.0, cal) - B if cal is not None else np.zeros_like(B)
        out.append(_HeadingModel(proj.J_pose.reshape(-1, 6), B, H))
    return out


def _bisect(fits, lo: float, hi: float, geometric: bool, steps: int = 40) -> float:
    for _ in range(steps):
        mid = np.sqrt(lo * hi) if geometric else 0.5 * (lo + hi)
        lo, hi = (mid, hi) if fits(mid) else (lo, mid)
    return float(lo)


def survey_sigma_needed(rig: Rig, beacons: BeaconMap, position_mm: float = 0.1, rotation_deg: float = 0.01,
                        headings_deg: ArrayLike | None = None, centroid_sigma_px: float = 0.05,
                        margin_px: float = 20.0, worst: bool = True) -> float:
    """The largest beacon survey 1σ (mm per axis) at which the predicted pose σ (worst heading with
    >= 3 beacons when ``worst``, else the median) stays within ``position_mm`` and ``rotation_deg``
    per axis; 0 if even exact beacons do not reach it (the centroid noise alone is too much).
    Headings default to 0..359° in 1° steps; exact calibration."""
    hs = np.arange(0.0, 360.0, 1.0) if headings_deg is None else headings_deg
    models = _heading_models(rig, beacons, hs, margin_px, unit_beacons=True)
    if not models:
        return 0.0

    def fits(s: float) -> bool:
        sg = [m.sigmas(centroid_sigma_px, s, 0.0) for m in models]
        r = np.array([a for a, _ in sg])
        p = np.array([b for _, b in sg])
        r, p = (r.max(axis=0), p.max(axis=0)) if worst else (np.median(r, axis=0), np.median(p, axis=0))
        return bool(np.all(p <= position_mm) and np.all(r <= rotation_deg))

    return 0.0 if not fits(1e-9) else _bisect(fits, 1e-9, 20.0, geometric=True)


# --- propagation: linearisation and Monte Carlo -----------------------------------------------

@dataclass
class Propagation:
    """Pose error covariance (6, 6: δ rad about the body axes, O_b mm) and its 1σ, by one method."""

    covariance: NDArray[np.float64]
    method: str
    trials: int = 0
    seconds: float = 0.0

    @property
    def sigma_rotation_deg(self) -> NDArray[np.float64]:
        return np.degrees(np.sqrt(np.diag(self.covariance)[:3]))

    @property
    def sigma_position_mm(self) -> NDArray[np.float64]:
        return np.sqrt(np.diag(self.covariance)[3:])


def _observations(rig: Rig, beacons: BeaconMap, visible: dict[str, list[str]]) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    ci, bi = [], []
    for cid, ids in visible.items():
        for b in ids:
            ci.append(rig.ids.index(cid))
            bi.append(beacons.index(b))
    return np.array(ci, dtype=np.intp), np.array(bi, dtype=np.intp)


def propagate_linear(rig: Rig, beacons: BeaconMap, pose: Pose, visible: dict[str, list[str]],
                     centroid_sigma_px: float = 0.05, estimator_includes_calibration: bool = True) -> Propagation:
    """First-order pose covariance from centroid noise, the beacons' survey σ and each camera's
    calibration σ (rig.cameras[k].sigma, independent parameters).

    The estimator is solver/navigation.py's GLS, weighting by the covariance with the calibration
    when ``estimator_includes_calibration`` (as ``navigate`` does by default) or without it; the
    error is A e with A = (Jᵀ W J)⁻¹ Jᵀ W, so its covariance is A S Aᵀ with S the full residual
    covariance (a camera's calibration error is common to all its beacons).
    """
    t0 = time.perf_counter()
    cams = list(rig.cameras.values())
    ci, bi = _observations(rig, beacons, visible)
    P = beacons.positions_mm[bi]
    proj = project_observations(cams, ci, P, pose)
    obs = Observations(ci, proj.uv, bi)
    cal = calibration_terms(cams, obs, P, pose)
    S = observation_covariance(proj, obs, beacons, centroid_sigma_px, cal)
    Sw = S if estimator_includes_calibration else observation_covariance(proj, obs, beacons, centroid_sigma_px, None)
    J = proj.J_pose.reshape(-1, 6)
    W = np.linalg.inv(Sw)
    A = np.linalg.solve(J.T @ W @ J, J.T @ W)
    return Propagation(A @ S @ A.T, "linear", 0, time.perf_counter() - t0)


def _batch_project(base: NDArray[np.float64], dcal: NDArray[np.float64], C_k_b: NDArray[np.float64],
                   r_bk_b: NDArray[np.float64], ci: NDArray[np.intp], P: NDArray[np.float64], C: NDArray[np.float64],
                   r: NDArray[np.float64], jacobian: bool = True) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
    """Pixels (T, M, 2) and d uv / d pose (T, M, 2, 6) for T trials at once.

    ``base`` (K, 9) fx, fy, cx, cy, k1, k2, p1, p2, k3 per camera; ``dcal`` (T, K, 15) each
    trial's calibration offsets (CALIBRATION_ORDER); C_k_b (K, 3, 3), r_bk_b (K, 3); ci (M,);
    P (T, M, 3) beacons; C (T, 3, 3) C_w^b and r (T, 3) O_b.
    """
    T, M = P.shape[0], len(ci)
    d = dcal[:, ci]                                                       # (T, M, 15)
    prm = base[ci][None] + d[..., :9]
    rho = d[..., 9:12]
    th = np.linalg.norm(rho, axis=-1, keepdims=True)
    # C_k^b = exp([ρ]x) C_k^b,0 (Rodrigues)
    k = rho / np.where(th > 1e-15, th, 1.0)
    Kx = np.zeros(rho.shape + (3,))
    Kx[..., 0, 1], Kx[..., 0, 2], Kx[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    Kx[..., 1, 0], Kx[..., 2, 0], Kx[..., 2, 1] = k[..., 2], -k[..., 1], k[..., 0]
    s, c = np.sin(th)[..., None], np.cos(th)[..., None]
    E = np.eye(3) + s * Kx + (1 - c) * (Kx @ Kx)                           # (T, M, 3, 3)
    Ckb = E @ C_k_b[ci][None]
    rbk = r_bk_b[ci][None] + d[..., 12:15]
    q = np.einsum("tij,tmj->tmi", C, P - r[:, None, :])                   # body frame
    pk = np.einsum("tmji,tmj->tmi", Ckb, q - rbk)                         # C_b^k (q - r_bk)
    X, Y, Z = pk[..., 0], pk[..., 1], pk[..., 2]
    x, y = X / Z, Y / Z
    k1, k2, p1, p2, k3 = (prm[..., j] for j in range(4, 9))
    r2 = x * x + y * y
    rad = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    uv = np.stack([prm[..., 0] * xd + prm[..., 2], prm[..., 1] * yd + prm[..., 3]], axis=-1)
    if not jacobian:
        return uv, None
    drad = k1 + r2 * (2 * k2 + 3 * k3 * r2)
    D = np.empty(x.shape + (2, 2))
    D[..., 0, 0] = prm[..., 0] * (rad + 2 * x * x * drad + 2 * p1 * y + 6 * p2 * x)
    D[..., 0, 1] = prm[..., 0] * (2 * x * y * drad + 2 * p1 * x + 2 * p2 * y)
    D[..., 1, 0] = prm[..., 1] * (2 * x * y * drad + 2 * p1 * x + 2 * p2 * y)
    D[..., 1, 1] = prm[..., 1] * (rad + 2 * y * y * drad + 6 * p1 * y + 2 * p2 * x)
    dn = np.zeros(x.shape + (2, 3))
    dn[..., 0, 0] = 1 / Z
    dn[..., 0, 2] = -X / Z**2
    dn[..., 1, 1] = 1 / Z
    dn[..., 1, 2] = -Y / Z**2
    Dp = D @ dn @ np.swapaxes(Ckb, -1, -2)                                # d uv / d q  (T, M, 2, 3)
    qx = np.zeros(q.shape + (3,))
    qx[..., 0, 1], qx[..., 0, 2], qx[..., 1, 2] = -q[..., 2], q[..., 1], -q[..., 0]
    qx[..., 1, 0], qx[..., 2, 0], qx[..., 2, 1] = q[..., 2], -q[..., 1], q[..., 0]
    J = np.empty(x.shape + (2, 6))
    J[..., :3] = -Dp @ qx
    J[..., 3:] = -Dp @ C[:, None]
    return uv, J


def propagate_monte_carlo(rig: Rig, beacons: BeaconMap, pose: Pose, visible: dict[str, list[str]],
                          trials: int = 2000, seed: int = 0, centroid_sigma_px: float = 0.05,
                          estimator_includes_calibration: bool = True, iterations: int = 6) -> Propagation:
    """The pose error covariance by Monte Carlo, every trial solved by the nonlinear estimator.

    Each trial draws every camera's calibration error (rig σ), every beacon's survey error
    (beacon σ) and the centroid noise; the true rig sees the true beacons at ``pose``; the
    estimator uses the calibrated rig (truth + error) and the listed beacons and solves the
    pose by Gauss-Newton (batched over trials, the weight matrix of ``propagate_linear``).
    """
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    cams = list(rig.cameras.values())
    Kc = len(cams)
    ci, bi = _observations(rig, beacons, visible)
    M = len(ci)
    base = np.array([np.r_[c.camera.K[0, 0], c.camera.K[1, 1], c.camera.K[0, 2], c.camera.K[1, 2], c.camera.dist]
                     for c in cams])
    Ckb = np.stack([c.C_k_b for c in cams])
    rbk = np.stack([c.r_bk_b for c in cams])
    sig = np.stack([c.sigma for c in cams])                                # (K, 15)
    listed = beacons.positions_mm[bi]
    dP = rng.standard_normal((trials, len(beacons), 3)) * beacons.sigma_mm[None, :, None]
    true_P = beacons.positions_mm[None] + dP                               # where the beacons truly are
    dcal = rng.standard_normal((trials, Kc, 15)) * sig[None]
    noise = rng.standard_normal((trials, M, 2)) * centroid_sigma_px
    Ct = np.broadcast_to(pose.C_w_b, (trials, 3, 3))
    rt = np.broadcast_to(pose.r_wb_w, (trials, 3))
    uv_obs, _ = _batch_project(base, np.zeros((trials, Kc, 15)), Ckb, rbk, ci, true_P[:, bi], Ct, rt, jacobian=False)
    uv_obs = uv_obs + noise
    # weight: the linearised residual covariance at the truth (same for every trial)
    proj = project_observations(cams, ci, listed, pose)
    obs = Observations(ci, proj.uv, bi)
    cal = calibration_terms(cams, obs, listed, pose) if estimator_includes_calibration else None
    S = observation_covariance(proj, obs, beacons, centroid_sigma_px, cal)
    L = np.linalg.cholesky(S)
    Li = np.linalg.inv(L)
    C = np.array(Ct)
    r = np.array(rt)
    Pl = np.broadcast_to(listed, (trials, M, 3))
    for _ in range(iterations):
        uv, J = _batch_project(base, dcal, Ckb, rbk, ci, Pl, C, r)
        res = (uv_obs - uv).reshape(trials, 2 * M)
        Jw = np.einsum("ij,tjk->tik", Li, J.reshape(trials, 2 * M, 6))
        rw = res @ Li.T
        dx = np.linalg.solve(np.einsum("tji,tjk->tik", Jw, Jw), np.einsum("tji,tj->ti", Jw, rw)[..., None])[..., 0]
        th = np.linalg.norm(dx[:, :3], axis=1, keepdims=True)
        kk = dx[:, :3] / np.where(th > 1e-15, th, 1.0)
        Kx = np.zeros((trials, 3, 3))
        Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -kk[:, 2], kk[:, 1], -kk[:, 0]
        Kx[:, 1, 0], Kx[:, 2, 0], Kx[:, 2, 1] = kk[:, 2], -kk[:, 1], kk[:, 0]
        s_, c_ = np.sin(th)[..., None], np.cos(th)[..., None]
        C = (np.eye(3) + s_ * Kx + (1 - c_) * (Kx @ Kx)) @ C
        r = r + dx[:, 3:]
    # errors: δ with C = exp([δ]x) C_true, and O_b - truth
    R = C @ pose.C_w_b.T
    ang = np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1))
    v = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    delta = v * (ang / np.where(np.sin(ang) > 1e-15, 2 * np.sin(ang), 2.0))[:, None]
    err = np.c_[delta, r - pose.r_wb_w]
    cov = np.cov(err.T)
    return Propagation(cov, "monte-carlo", trials, time.perf_counter() - t0)


def calibration_needed(rig: Rig, beacons: BeaconMap, position_mm: float, rotation_deg: float,
                       headings_deg: ArrayLike | None = None, centroid_sigma_px: float = 0.05,
                       margin_px: float = 20.0, ratio_mm_per_deg: float = 6.0, worst: bool = True) -> dict:
    """What calibration accuracy a target navigation accuracy needs, for this beacon layout.

    Each camera's calibration error is modelled as σ_rot (deg, about each body axis) and
    σ_pos = ``ratio_mm_per_deg`` · σ_rot (mm per axis; 6 mm/deg is the paper's own 0.6 mm
    against 0.1°), intrinsics exact, cameras independent. Returns the largest σ_rot (and
    σ_pos) for which the predicted pose σ (the map's beacon survey σ included; worst heading
    with >= 3 beacons, or the median) stays within the targets, the pose σ with exact
    calibration (the beacons' floor) and with the paper's calibration requirement (< 1 mm,
    < 0.17°, taken as 1σ). Headings default to 0..355° in 5° steps.
    """
    hs = np.arange(0.0, 360.0, 5.0) if headings_deg is None else np.asarray(headings_deg, float)
    unit = with_calibration_sigma(rig, calibration_sigma_vector(1.0, ratio_mm_per_deg))   # σ_rot = 1°
    models = _heading_models(unit, beacons, hs, margin_px, unit_beacons=False)

    def sigmas(rot_deg: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        sg = [m.sigmas(centroid_sigma_px, 1.0, rot_deg) for m in models]
        r = np.array([a for a, _ in sg])
        p = np.array([b for _, b in sg])
        return (r.max(axis=0), p.max(axis=0)) if worst else (np.median(r, axis=0), np.median(p, axis=0))

    def fits(rot: float) -> bool:
        r, p = sigmas(rot)
        return bool(np.all(r <= rotation_deg) and np.all(p <= position_mm))

    floor_r, floor_p = sigmas(0.0)
    # the paper's requirement: 1 mm and 0.17°, a ratio other than the model's: its own terms
    paper = with_calibration_sigma(rig, calibration_sigma_vector(0.17, 1.0))
    pm = _heading_models(paper, beacons, hs, margin_px, unit_beacons=False)
    sg = [m.sigmas(centroid_sigma_px, 1.0, 1.0) for m in pm]
    pr, pp = np.array([a for a, _ in sg]), np.array([b for _, b in sg])
    paper_r, paper_p = (pr.max(axis=0), pp.max(axis=0)) if worst else (np.median(pr, axis=0), np.median(pp, axis=0))
    needed = 0.0 if not models or not fits(0.0) else _bisect(fits, 0.0, 5.0, geometric=False)
    return {"rotation_deg": needed, "position_mm": ratio_mm_per_deg * needed,
            "floor_rotation_deg": floor_r, "floor_position_mm": floor_p,
            "paper_requirement_rotation_deg": paper_r, "paper_requirement_position_mm": paper_p}


def layout_summary(rep: LayoutReport) -> dict:
    """The figures a layout is judged by (σ deg about the body axes, mm)."""
    counts = np.array([h.n_beacons for h in rep.headings])
    return {
        "name": rep.name, "beacons": len(rep.beacons), "headings": len(rep.headings),
        "headings_ge3": int(np.sum(counts >= 3)), "headings_ge4_2cams": int(sum(
            h.n_beacons >= 4 and h.n_cameras >= 2 for h in rep.headings)),
        "min_beacons": rep.min_beacons, "max_beacons": int(counts.max()), "min_cameras": rep.min_cameras,
        "worst_rotation_deg": rep.worst_rotation_deg.tolist(), "worst_position_mm": rep.worst_position_mm.tolist(),
        "median_rotation_deg": rep.median_rotation_deg.tolist(), "median_position_mm": rep.median_position_mm.tolist(),
        "beacon_sigma_mm": rep.beacon_sigma_mm,
    }


def format_layouts(reports: list[LayoutReport]) -> str:
    """Layouts side by side: coverage over the turn and the predicted pose 1σ (worst and median heading)."""
    sums = [layout_summary(r) for r in reports]
    w = 30
    rows = [("", [s["name"] for s in sums]),
            ("beacons", [str(s["beacons"]) for s in sums]),
            ("headings >= 3 beacons", [f"{s['headings_ge3']} of {s['headings']}" for s in sums]),
            (">= 4 beacons over >= 2 cameras", [f"{s['headings_ge4_2cams']} of {s['headings']}" for s in sums]),
            ("beacons seen, min..max", [f"{s['min_beacons']}..{s['max_beacons']}" for s in sums]),
            ("cameras seeing one, min", [str(s["min_cameras"]) for s in sums])]
    for key, label, fmt in (("worst_rotation_deg", "worst σ rotation X,Y,Z (deg)", "{:.3f}"),
                            ("median_rotation_deg", "median σ rotation (deg)", "{:.3f}"),
                            ("worst_position_mm", "worst σ position x,y,z (mm)", "{:.2f}"),
                            ("median_position_mm", "median σ position (mm)", "{:.2f}")):
        rows.append((label, [" ".join(fmt.format(v) for v in s[key]) for s in sums]))
    lines = [f"{label:34}" + "".join(f"{c:>{w}}" for c in cols) for label, cols in rows]
    lines.append(f"(beacon survey σ {sums[0]['beacon_sigma_mm']:g} mm per axis, centroid σ 0.05 px; σ over the "
                 "headings with >= 3 beacons)")
    return "\n".join(lines)
