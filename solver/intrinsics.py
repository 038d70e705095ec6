"""Zhang's planar calibration of one camera's intrinsics (the paper's first step), via OpenCV.

``calibrate_intrinsics`` takes per-view board correspondences (object points in mm on the board's
Z = 0 plane, image points in px, OpenCV pixel convention) and returns the camera matrix, the five
distortion terms k1, k2, p1, p2, k3 (OpenCV order = the paper's kc1..kc5), the reprojection RMS,
per-view RMS, each view's board-to-camera pose (OpenCV rvec, tvec in mm) and the 1σ of the
intrinsics from OpenCV's ``calibrateCameraExtended`` (residual-scaled covariance).

Skew is fixed at 0: OpenCV's model has none (``fix_skew=False`` is refused).

Options: ``board_sag`` / ``per_view_noise`` re-solve with the board's sag and per-view corner σ
(solver/board_shape.py); ``systematic_check`` tests the formal σ of every estimated intrinsic
against the views' disagreement (the view-clustered sandwich, :func:`view_cluster_ratios`,
:func:`cluster_test_scales`) and inflates where the test rejects it; the older leave-one-view-out
check (:func:`leave_one_view_out`) is still run beside it and reported, no longer applied.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import cv2
import numpy as np

from solver.dataset import Intrinsics

MIN_VIEWS = 3
MIN_POINTS_PER_VIEW = 6
MAX_REL_SIGMA_FOCAL = 0.05      # 1σ of fx or fy above 5 % of the value: the views do not constrain the camera
MAX_REL_SIGMA_CENTRE = 0.10     # 1σ of cx or cy above 10 % of the image size: likewise
SIGMA_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)


class CalibrationError(ValueError):
    """Input that cannot be calibrated (too few views or points, degenerate geometry) or a failed solve."""


@dataclass
class IntrinsicsResult:
    """One camera's intrinsics. Lengths in mm, pixels in OpenCV's convention."""

    K: np.ndarray                        # 3x3 camera matrix, skew 0
    dist: np.ndarray                     # (5,) k1, k2, p1, p2, k3
    rms_px: float                        # sqrt(sum |residual|^2 / number of points)
    per_view_rms_px: dict[str, float]    # the same per view
    rvecs: dict[str, np.ndarray]         # per view: OpenCV world(board)-to-camera rotation vector, rad
    tvecs: dict[str, np.ndarray]         # per view: translation, mm
    image_size: tuple[int, int]          # (width, height)
    sigma: dict[str, float | None] | None  # 1σ of fx, fy, cx, cy, k1, k2, p1, p2, k3 (None for a fixed term)
    flags: int = 0                       # the OpenCV flags used
    sigma_scales: dict[str, float] | None = None  # per estimated intrinsic, factor applied to ``sigma`` by the systematic check
    jackknife_ratios: dict[str, float] | None = None  # leave-one-view-out spread / formal σ of fx, fy, cx, cy, if checked
    view_test_z: dict[str, float] | None = None  # view-level RMS z of fx, fy, cx, cy (leave_one_view_out), if checked
    view_cluster_ratios: dict[str, float] | None = None  # view-clustered sandwich σ / formal σ per estimated intrinsic, if checked
    view_cluster_dof: dict[str, float] | None = None  # their degrees of freedom (Bell-McCaffrey), if checked
    board_sag_mm: tuple[float, float] | None = None        # s_x, s_y (solver/board_shape.py) when estimated, mm
    board_sag_sigma_mm: tuple[float, float] | None = None  # their 1σ, mm
    view_sigma_px: dict[str, float] | None = None  # per view corner 1σ per coordinate (per_view_noise), px
    board_extent: tuple[float, float, float, float] | None = None  # x_min, x_max, y_min, y_max (mm) of the sag basis
    covariance: np.ndarray | None = None  # of (9 intrinsics, per view rvec, tvec) from the refined solve, before any inflation

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    def to_intrinsics(self) -> Intrinsics:
        return Intrinsics(fx=self.fx, fy=self.fy, cx=self.cx, cy=self.cy, skew=0.0,
                          dist=tuple(float(v) for v in self.dist), rms_px=float(self.rms_px))


def _check_view(name: str, obj: np.ndarray, img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    obj = np.asarray(obj, dtype=np.float64)
    img = np.asarray(img, dtype=np.float64)
    if obj.ndim == 3 and obj.shape[1] == 1:
        obj = obj[:, 0]
    if img.ndim == 3 and img.shape[1] == 1:
        img = img[:, 0]
    if obj.ndim != 2 or obj.shape[1] not in (2, 3):
        raise CalibrationError(f"view {name!r}: object points must be (N, 3), got {obj.shape}")
    if obj.shape[1] == 2:
        obj = np.column_stack([obj, np.zeros(len(obj))])
    if img.ndim != 2 or img.shape[1] != 2:
        raise CalibrationError(f"view {name!r}: image points must be (N, 2), got {img.shape}")
    if len(obj) != len(img):
        raise CalibrationError(f"view {name!r}: {len(obj)} object points but {len(img)} image points")
    if len(obj) < MIN_POINTS_PER_VIEW:
        raise CalibrationError(f"view {name!r}: {len(obj)} points; need at least {MIN_POINTS_PER_VIEW}")
    if not (np.isfinite(obj).all() and np.isfinite(img).all()):
        raise CalibrationError(f"view {name!r}: non-finite coordinates")
    if np.abs(obj[:, 2]).max() > 1e-9 * max(1.0, float(np.abs(obj).max())):
        raise CalibrationError(f"view {name!r}: object points must lie on the board plane Z = 0")
    for what, pts in (("object", obj[:, :2]), ("image", img)):
        centred = pts - pts.mean(axis=0)
        sv = np.linalg.svd(centred, compute_uv=False)
        if sv[0] <= 0 or sv[1] < 1e-6 * sv[0]:
            raise CalibrationError(f"view {name!r}: {what} points are collinear or coincident (degenerate)")
    return obj, img


def _check_constrained(sigma: dict[str, float | None], K: np.ndarray, width: int, height: int) -> None:
    """Refuse a solution the views do not pin down (e.g. all views alike): its σ says so."""
    for key, value in (("fx", K[0, 0]), ("fy", K[1, 1])):
        if sigma[key] > MAX_REL_SIGMA_FOCAL * value:
            raise CalibrationError(
                f"views do not constrain the camera: 1σ of {key} is {sigma[key]:.1f} px "
                f"({100 * sigma[key] / value:.0f} % of {value:.1f}); add views with the board tilted "
                "differently (Zhang's method needs varied orientations)")
    for key in ("cx", "cy"):
        if sigma[key] > MAX_REL_SIGMA_CENTRE * max(width, height):
            raise CalibrationError(
                f"views do not constrain the camera: 1σ of {key} is {sigma[key]:.1f} px; add views with the "
                "board tilted differently and covering the image")


def calibrate_intrinsics(views: Mapping[str, tuple[np.ndarray, np.ndarray]], image_size: tuple[int, int], *,
                         fix_aspect_ratio: bool = False, fix_skew: bool = True, fix_k3: bool = False,
                         zero_tangent: bool = False, aspect_ratio: float = 1.0,
                         systematic_check: bool = False, board_sag: bool = False,
                         per_view_noise: bool = False) -> IntrinsicsResult:
    """Zhang's method (cv2.calibrateCameraExtended) on {view name: (object points (N,3) mm, image points (N,2) px)}.

    ``fix_aspect_ratio`` keeps fx/fy at ``aspect_ratio`` (OpenCV's CALIB_FIX_ASPECT_RATIO); ``fix_k3``
    and ``zero_tangent`` fix k3 = 0 and p1 = p2 = 0. ``board_sag`` / ``per_view_noise``: Zhang's
    solution is re-solved with the board's two-parameter sag and/or per-view corner σ
    (solver/board_shape.py); σ and the covariance then come from that solve. ``systematic_check``:
    see :func:`leave_one_view_out` and :func:`view_test_scales`.
    Raises CalibrationError on bad input or a failed solve.
    """
    if not fix_skew:
        raise CalibrationError("OpenCV's camera model has no skew; calibrate_intrinsics needs fix_skew=True")
    try:
        width, height = (int(v) for v in image_size)
    except (TypeError, ValueError):
        raise CalibrationError(f"image_size must be (width, height), got {image_size!r}") from None
    if width <= 0 or height <= 0:
        raise CalibrationError(f"image_size must be positive, got {width} x {height}")
    if len(views) < MIN_VIEWS:
        raise CalibrationError(f"{len(views)} views; Zhang's method needs at least {MIN_VIEWS} views of the board")
    names = list(views)
    objs, imgs = [], []
    for name in names:
        obj, img = _check_view(name, *views[name])
        objs.append(obj.astype(np.float32).reshape(-1, 1, 3))
        imgs.append(img.astype(np.float32).reshape(-1, 1, 2))

    flags = 0
    K0 = np.eye(3)
    if fix_aspect_ratio:
        flags |= cv2.CALIB_FIX_ASPECT_RATIO
        K0[0, 0] = float(aspect_ratio)
    if fix_k3:
        flags |= cv2.CALIB_FIX_K3
    if zero_tangent:
        flags |= cv2.CALIB_ZERO_TANGENT_DIST
    dist0 = np.zeros(5)
    try:
        rms, K, dist, rvecs, tvecs, std_intr, _std_extr, per_view = cv2.calibrateCameraExtended(
            objs, imgs, (width, height), K0, dist0, flags=flags, criteria=_CRITERIA)
    except cv2.error as exc:
        msg = str(exc).strip().splitlines()[-1] if str(exc).strip() else "OpenCV error"
        raise CalibrationError(f"calibration failed (degenerate views? vary the board's tilt): {msg}") from None
    K = np.asarray(K, dtype=np.float64)
    dist = np.asarray(dist, dtype=np.float64).ravel()[:5]
    if not (np.isfinite(rms) and np.isfinite(K).all() and np.isfinite(dist).all()) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CalibrationError("calibration diverged (non-finite or negative focal length); "
                               "the views are probably degenerate (all nearly parallel to the image)")
    std = np.asarray(std_intr, dtype=np.float64).ravel()
    sigma = None
    if std.size >= 9 and np.isfinite(std[:9]).all():
        sigma = {k: float(v) for k, v in zip(SIGMA_NAMES, std[:9])}
        if fix_aspect_ratio:            # fx = aspect·fy: OpenCV reports fy's σ only (fx's slot is 0)
            s_fy = max(sigma["fx"] * K[1, 1] / K[0, 0], sigma["fy"])
            sigma["fy"], sigma["fx"] = s_fy, s_fy * K[0, 0] / K[1, 1]
        if fix_k3:
            sigma["k3"] = None          # fixed, not estimated: no σ (0 would claim perfect knowledge)
        if zero_tangent:
            sigma["p1"] = sigma["p2"] = None
        _check_constrained(sigma, K, width, height)
    per_view = np.asarray(per_view, dtype=np.float64).ravel()
    result = IntrinsicsResult(
        K=K, dist=dist, rms_px=float(rms),
        per_view_rms_px={n: float(e) for n, e in zip(names, per_view)},
        rvecs={n: np.asarray(r, dtype=np.float64).ravel() for n, r in zip(names, rvecs)},
        tvecs={n: np.asarray(t, dtype=np.float64).ravel() for n, t in zip(names, tvecs)},
        image_size=(width, height), sigma=sigma, flags=flags)
    if (board_sag or per_view_noise) and sigma is not None:
        _refine(result, views, board_sag=board_sag, per_view_noise=per_view_noise)
        sigma = result.sigma
    if systematic_check and sigma is not None and len(views) > MIN_VIEWS:
        options = dict(fix_aspect_ratio=fix_aspect_ratio, fix_skew=fix_skew, fix_k3=fix_k3,
                       zero_tangent=zero_tangent, aspect_ratio=aspect_ratio, board_sag=board_sag,
                       per_view_noise=per_view_noise)
        check = leave_one_view_out(result, views, options)
        if check is not None:                         # kept beside the sandwich for comparison
            result.jackknife_ratios, result.view_test_z = check
        result.view_cluster_ratios, result.view_cluster_dof = view_cluster_ratios(result, views)
        result.sigma_scales = cluster_test_scales(result.view_cluster_ratios, result.view_cluster_dof)
        if any(f > 1.0 for f in result.sigma_scales.values()):
            cov, _ = intrinsics_covariance(result, views)
            scaled = np.sqrt(np.diag(cov)[:9])
            result.sigma = {k: (None if v is None else float(scaled[n])) for n, (k, v) in enumerate(sigma.items())}
    return result


def _refine(result: IntrinsicsResult, views: Mapping[str, tuple[np.ndarray, np.ndarray]], *,
            board_sag: bool, per_view_noise: bool) -> None:
    """Zhang's solution re-solved in place with the board's sag and/or per-view corner σ."""
    from solver.board_shape import refine_intrinsics

    names = list(result.rvecs)
    refined = refine_intrinsics({n: _check_view(n, *views[n]) for n in names}, result.K, result.dist,
                                result.rvecs, result.tvecs, flags=result.flags, board_sag=board_sag,
                                per_view_noise=per_view_noise)
    i = refined.intrinsics
    result.K = np.array([[i[0], 0.0, i[2]], [0.0, i[1], i[3]], [0.0, 0.0, 1.0]])
    result.dist = i[4:9].copy()
    result.rvecs, result.tvecs = refined.rvecs, refined.tvecs
    result.covariance = refined.intrinsics_and_poses_covariance()
    std = np.sqrt(np.diag(result.covariance)[:9])
    result.sigma = {k: (None if result.sigma[k] is None else float(std[n])) for n, k in enumerate(SIGMA_NAMES)}
    if refined.sag_mm is not None:
        e = refined.extent
        result.board_extent = (e.x_min, e.x_max, e.y_min, e.y_max)
        result.board_sag_mm = (float(refined.sag_mm[0]), float(refined.sag_mm[1]))
        result.board_sag_sigma_mm = tuple(float(v) for v in refined.sag_sigma_mm)
    if per_view_noise:
        result.view_sigma_px = refined.view_sigma_px
    res = reprojection_errors(result, views)
    result.per_view_rms_px = {n: float(np.sqrt(np.mean(np.sum(res[n] ** 2, axis=1)))) for n in names}
    result.rms_px = float(np.sqrt(np.mean(np.concatenate([np.sum(res[n] ** 2, axis=1) for n in names]))))


JACKKNIFE_KEYS = ("fx", "fy", "cx", "cy")
VIEW_TEST_LEVEL = 0.01
"""The leave-one-view-out test's false-alarm rate (:func:`view_test_scales`; the test is reported
beside the clustered one, which replaced it in ``systematic_check``): σ of a parameter was inflated
only when the views' disagreement on it has a chance below this under the formal σ.
Chosen on bench/cross_validation.py's opencv-left seeds 0-9 (0.2 and 0.05 left fx at 0.70 and 0.71,
0.01 brought fx, fy, cx, cy to 0.81-1.18); reported on seeds 10-29 and on zhang1998's
leave-one-image-out, which it was not chosen on."""


CLUSTER_TEST_LEVEL = 0.10
"""The systematic check's false-alarm rate per parameter (:func:`cluster_test_scales`). Chosen on
bench/cross_validation.py's opencv-left split halves at seeds 0-9 and 50-99 and on its synthetic
independent-noise views (``--data synthetic``, seeds 0-99), every estimated intrinsic tested: 0.05
left fy at 1.27 (seeds 0-9) and the projection ratio at 1.31 (50-99); 0.10 brought every ratio to
0.87-1.24 with RMS(err/σ) 0.94-0.96 on independent noise; 0.20 and 0.50 gave 0.80-1.24 and 0.79-1.24
with 0.93-0.94 and 0.91-0.92, inflating more often. Reported on seeds 10-49 and 100-199, which it
was not chosen on."""


def cluster_test_scales(ratios: dict[str, float], dof: dict[str, float],
                        level: float | None = None) -> dict[str, float]:
    """Per parameter the factor on σ: its view-clustered ratio (:func:`view_cluster_ratios`) where
    ν·ratio², about χ²_ν (ν = ``dof``, Bell and McCaffrey's) when σ is honest, exceeds its
    1 - ``level`` quantile, else 1: σ is inflated where the views disagree beyond chance, and then
    by the estimated factor itself (no tuned multiplier)."""
    from scipy.special import chdtri    # χ² quantile from its upper tail; scipy.stats takes seconds to import

    lv = CLUSTER_TEST_LEVEL if level is None else level
    return {k: (float(v) if v * v > float(chdtri(max(dof[k], 0.5), lv)) / max(dof[k], 0.5) else 1.0)
            for k, v in ratios.items()}


def view_test_scales(view_test_z: dict[str, float], n_views: int, level: float | None = None) -> dict[str, float]:
    """Per parameter the factor on σ: the view-level RMS z (:func:`leave_one_view_out`) when n_views·z²,
    χ² with n_views degrees of freedom if σ is honest, exceeds its 1 - ``level`` quantile, else 1.
    So σ is inflated by what the views say only where they say it beyond chance, and then by the
    estimated factor itself (no tuned multiplier)."""
    from scipy.special import chdtri    # χ² quantile from its upper tail; scipy.stats takes seconds to import

    limit = float(chdtri(n_views, VIEW_TEST_LEVEL if level is None else level)) / n_views
    return {k: (float(z) if z * z > limit else 1.0) for k, z in view_test_z.items()}


def leave_one_view_out(result: IntrinsicsResult, views: Mapping[str, tuple[np.ndarray, np.ndarray]],
                       options: dict) -> tuple[dict[str, float], dict[str, float]] | None:
    """Leave-one-view-out check of the formal σ of fx, fy, cx, cy, treating views (not corners) as
    the independent units, so errors correlated within a view (a board's non-flatness, lighting,
    the detector's bias at that pose) count. Returns (jackknife ratios, view-level RMS z), or None
    if a leave-one-out calibration fails:

    * jackknife ratio: √((n-1)/n Σ (θ_(i) - θ̄)²) / σ_formal (kept for comparison);
    * view-level z (Hausman's test of nested estimators): z_i = (θ_(i) - θ) / √(σ_(i)² - σ²), both
      variances at the full solve's corner σ, so σ_(i)² - σ² is the information view i added;
      RMS over the views; 1 if σ is honest at the level of views, whatever their leverage."""
    names = list(views)
    n = len(names)
    r_all = np.concatenate([e.ravel() for e in reprojection_errors(result, views).values()])
    n_free = sum(v is not None for v in result.sigma.values()) + 6 * n
    s_full = float(np.sqrt(r_all @ r_all / max(len(r_all) - n_free, 1)))
    var_full = _focal_centre_variances(result, views, s_full)
    full = np.array([getattr(result, k) for k in JACKKNIFE_KEYS])
    estimates, zs = [], []
    for left_out in names:
        subset = {k: v for k, v in views.items() if k != left_out}
        try:
            r = calibrate_intrinsics(subset, result.image_size, **options)
        except CalibrationError:
            return None
        estimates.append([getattr(r, k) for k in JACKKNIFE_KEYS])
        var_sub = _focal_centre_variances(r, subset, s_full)
        zs.append((estimates[-1] - full) / np.sqrt(np.maximum(var_sub - var_full, 1e-12 * var_full)))
    E = np.asarray(estimates)
    var_jack = (n - 1) / n * np.sum((E - E.mean(axis=0)) ** 2, axis=0)
    formal = np.array([result.sigma[k] for k in JACKKNIFE_KEYS], dtype=float)
    z_rms = np.sqrt(np.mean(np.square(zs), axis=0))
    return ({k: float(v) for k, v in zip(JACKKNIFE_KEYS, np.sqrt(var_jack) / formal)},
            {k: float(v) for k, v in zip(JACKKNIFE_KEYS, z_rms)})


def view_cluster_ratios(result: IntrinsicsResult, views: Mapping[str, tuple[np.ndarray, np.ndarray]]
                        ) -> tuple[dict[str, float], dict[str, float]]:
    """Per estimated intrinsic (fx, fy, cx, cy, k1, ...; with a fixed aspect ratio fx as fy)
    σ from the view-clustered sandwich over the formal σ, and its degrees of freedom: see
    :func:`view_clustered_covariance`."""
    names, C, formal, dof = view_clustered_covariance(result, views)
    ratio = np.sqrt(np.diag(C) / np.diag(formal))
    out = {k: (float(ratio[i]), float(dof[i])) for i, k in enumerate(names) if k in SIGMA_NAMES}
    if "fx" not in out:
        out = {"fx": out["fy"], **out}
    return {k: v[0] for k, v in out.items()}, {k: v[1] for k, v in out.items()}


def view_clustered_covariance(result: IntrinsicsResult, views: Mapping[str, tuple[np.ndarray, np.ndarray]]
                              ) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """(parameter names, view-clustered sandwich covariance, formal covariance at the residuals'
    corner σ, per parameter the sandwich variance's degrees of freedom) of the shared parameters
    (the estimated intrinsics, fy standing for fx with a fixed aspect ratio, then the board's sag
    when estimated), each view's pose profiled out. The ratio of the two variances is 1 in
    expectation when corner errors are independent, above 1 when errors shared within a view (a
    board's flex at that pose, the detector's bias at that blur and angle) move the intrinsics more
    than the corners' scatter says.

    The sandwich takes the views as the independent units: C = S⁻¹ (Σ_v g_v g_vᵀ) S⁻¹, S the
    intrinsics' normal matrix with each view's pose profiled out (the Schur complement of the
    block-arrow normal matrix, as :func:`_focal_centre_variances`), g_v = J̃_vᵀ r̃_v view v's share
    of the gradient, J̃_v its intrinsics Jacobian with its pose's directions removed. Fitted
    residuals are smaller than the errors, the more so for a view of high leverage (in a half of 6
    views each view carries a sixth of the fit), hence r̃_v = (I - H_vv)^(-1/2) r_v, H_vv =
    J̃_v S⁻¹ J̃_vᵀ (Bell and McCaffrey's CR2): unbiased for independent corner errors. Degrees of
    freedom: Bell and McCaffrey's, ν = (Σλ)²/Σλ² over the eigenvalues λ of the ratio² as a
    quadratic form in the corner errors, so ν·ratio² is about χ²_ν when σ is honest (ν at most the
    number of views, fewer when a few views carry a parameter). No calibration is repeated. Corners are weighted by
    their view's σ (``per_view_noise``); the board's sag, when estimated, is a shared parameter."""
    shared, fixed_aspect = _estimated_intrinsics(result)
    blocks = []
    for name, flat, Ji, jac, r in _view_jacobians(result, views):
        if result.board_sag_mm is not None:               # d pixel / d board Z (along the board's +Z) · basis
            from solver.board_shape import BoardExtent

            dq_dz = jac[:, 3:6] @ cv2.Rodrigues(result.rvecs[name])[0][:, 2]
            basis = BoardExtent(*result.board_extent).basis(flat)
            Ji = np.hstack([Ji, dq_dz[:, None] * np.repeat(basis, 2, axis=0)])
        w = 1.0 / result.view_sigma_px[name] if result.view_sigma_px else 1.0
        Jp = jac[:, 0:6]
        blocks.append(((Ji - Jp @ np.linalg.solve(Jp.T @ Jp, Jp.T @ Ji)) * w, r * w))
    S = sum(Jt.T @ Jt for Jt, _ in blocks)
    norms = np.sqrt(np.diag(S))
    S_inv = np.linalg.inv(S / np.outer(norms, norms)) / np.outer(norms, norms)
    S_inv = 0.5 * (S_inv + S_inv.T)
    L = np.linalg.cholesky(S_inv)
    P = S.shape[0]
    meat = np.zeros_like(S)
    W, B = [], []                                     # per view: w_v = A_v J̃_v S⁻¹ e_k and J̃_vᵀ w_v, all k
    for Jt, r in blocks:
        U, d, _ = np.linalg.svd(Jt @ L, full_matrices=False)    # H_vv = U diag(d²) Uᵀ
        h = np.clip(d * d, 0.0, 1.0 - 1e-9)
        a = 1.0 / np.sqrt(1.0 - h) - 1.0                       # A_v = (I - H_vv)^(-1/2) = I + U diag(a) Uᵀ
        g = Jt.T @ (r + U @ (a * (U.T @ r)))
        meat += np.outer(g, g)
        M = Jt @ S_inv
        Wv = M + U @ (a[:, None] * (U.T @ M))
        W.append(np.sum(Wv * Wv, axis=0))
        B.append(Jt.T @ Wv)
    n_res = sum(len(r) for _, r in blocks)
    s2 = sum(float(r @ r) for _, r in blocks) / max(n_res - P - 6 * len(blocks), 1)
    W, B = np.array(W), np.array(B)                   # (views, P), (views, P, P)
    dof = np.empty(P)
    for k in range(P):                                # the ratio² = eᵀ (I-H) Σ_v w_v w_vᵀ (I-H) e / (σ² e_kᵀ S⁻¹ e_k)
        G = np.diag(W[:, k]) - B[:, :, k] @ S_inv @ B[:, :, k].T
        lam = np.linalg.eigvalsh(0.5 * (G + G.T))
        dof[k] = float(lam.sum() ** 2 / max(np.sum(lam * lam), 1e-300))
    names = [SIGMA_NAMES[i] for i in shared][1 if fixed_aspect else 0:]
    if result.board_sag_mm is not None:
        names += ["sag_x", "sag_y"]
    return names, S_inv @ meat @ S_inv, s2 * S_inv, dof


def _focal_centre_variances(result: IntrinsicsResult, views: Mapping[str, tuple[np.ndarray, np.ndarray]],
                            sigma_px: float) -> np.ndarray:
    """Formal variances of fx, fy, cx, cy (px²) at corner σ ``sigma_px``: the diagonal of
    :func:`intrinsics_covariance`'s, without inflation, by the Schur complement of the views' 6x6
    pose blocks (the normal matrix is block-arrow shaped), so the check costs little besides its
    calibrations."""
    _, fixed_aspect = _estimated_intrinsics(result)
    S = sum(Ji.T @ Ji - Ji.T @ jac[:, 0:6] @ np.linalg.solve(jac[:, 0:6].T @ jac[:, 0:6], jac[:, 0:6].T @ Ji)
            for _, _, Ji, jac, _ in _view_jacobians(result, views))
    norms = np.sqrt(np.diag(S))
    var = np.diag(np.linalg.inv(S / np.outer(norms, norms)) / np.outer(norms, norms)) * sigma_px ** 2
    if fixed_aspect:                                      # the focal parameter is fy; fx = a·fy
        return np.r_[var[0] * (result.fx / result.fy) ** 2, var[:3]]
    return var[:4]


def _estimated_intrinsics(result: IntrinsicsResult) -> tuple[list[int], bool]:
    """(indices in SIGMA_NAMES of the estimated intrinsics, whether fx is tied to fy by a fixed aspect ratio)."""
    return ([i for i in range(9) if result.sigma[SIGMA_NAMES[i]] is not None or i < 4],
            bool(result.flags & cv2.CALIB_FIX_ASPECT_RATIO))


def _view_jacobians(result: IntrinsicsResult, views: Mapping[str, tuple[np.ndarray, np.ndarray]]):
    """Per view of ``result`` found in ``views``: (name, its object points (N, 3) mm as given, the
    reprojection Jacobian (2N, P) of the estimated intrinsics (:func:`_estimated_intrinsics`; with a
    fixed aspect ratio one focal parameter, fy, carrying fx = a·fy), OpenCV's full projectPoints
    Jacobian (2N, 15: rvec, tvec, fx, fy, cx, cy, k1..k3), the residuals image - model (2N) px)."""
    shared, fixed_aspect = _estimated_intrinsics(result)
    for name in result.rvecs:
        if name not in views:
            continue
        flat = np.asarray(views[name][0], np.float64).reshape(-1, 3)
        proj, jac = cv2.projectPoints(_board_points(result, flat), result.rvecs[name], result.tvecs[name],
                                      result.K, result.dist)
        r = (np.asarray(views[name][1], np.float64).reshape(-1, 2) - proj.reshape(-1, 2)).ravel()
        Ji = np.hstack([jac[:, 6:10], jac[:, 10:15]])[:, shared]
        if fixed_aspect:
            Ji[:, 1] += Ji[:, 0] * result.fx / result.fy
            Ji = Ji[:, 1:]
        yield name, flat, Ji, jac, r


def reprojection_errors(result: IntrinsicsResult, views: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> dict[str, np.ndarray]:
    """Per view (N, 2) residuals image - projection, px, for the views the result was solved on."""
    out = {}
    for name, (obj, img) in views.items():
        obj = _board_points(result, obj)
        proj, _ = cv2.projectPoints(obj, result.rvecs[name],
                                    result.tvecs[name], result.K, result.dist)
        out[name] = np.asarray(img, np.float64).reshape(-1, 2) - proj.reshape(-1, 2)
    return out


def _board_points(result: IntrinsicsResult, obj: np.ndarray) -> np.ndarray:
    """Object points (N, 3) mm as the result models the board: flat, or with its estimated sag."""
    obj = np.asarray(obj, np.float64).reshape(-1, 3)
    if result.board_sag_mm is None:
        return obj
    from solver.board_shape import BoardExtent, warp

    return warp(obj, np.asarray(result.board_sag_mm), BoardExtent(*result.board_extent))


def intrinsics_covariance(result: IntrinsicsResult, views: Mapping[str, tuple[np.ndarray, np.ndarray]],
                          sigma_px: float | None = None) -> tuple[np.ndarray, list[str]]:
    """Full covariance of (fx, fy, cx, cy, k1, k2, p1, p2, k3, then per view in ``result``'s order
    rvec (rad) and tvec (mm)), σ_corner² (JᵀJ)⁻¹ from the reprojection Jacobian at the solution.

    ``sigma_px``: the corner 1σ per coordinate; by default the residuals' (Σr² / (2N - P), as
    OpenCV's own σ); rows and columns of parameters the systematic check inflated are scaled by its
    factors (``result.sigma_scales``). Terms the flags fixed have zero rows and columns (not estimated); with a fixed
    aspect ratio fx and fy move together. Returns the matrix and the view names in order.
    """
    names = [n for n in result.rvecs if n in views]
    if result.covariance is not None and sigma_px is None and len(names) == len(result.rvecs):
        return _inflated(result, result.covariance.copy()), names
    V = len(names)
    blocks, residuals = [], []
    for v, name in enumerate(names):
        obj = _board_points(result, views[name][0])
        img = np.asarray(views[name][1], np.float64).reshape(-1, 2)
        proj, jac = cv2.projectPoints(obj, result.rvecs[name], result.tvecs[name], result.K, result.dist)
        residuals.append((img - proj.reshape(-1, 2)).ravel())
        J = np.zeros((2 * len(obj), 9 + 6 * V))
        J[:, 0:4] = jac[:, 6:10]                  # fx, fy, cx, cy
        J[:, 4:9] = jac[:, 10:15]                 # k1, k2, p1, p2, k3
        J[:, 9 + 6 * v:15 + 6 * v] = jac[:, 0:6]  # rvec, tvec
        blocks.append(J)
    J = np.vstack(blocks)
    r = np.concatenate(residuals)
    free = np.ones(9 + 6 * V, dtype=bool)
    T = np.eye(9 + 6 * V)                          # full parameters = T @ free parameters
    flags = result.flags
    if flags & cv2.CALIB_FIX_K3:
        free[8] = False
    if flags & cv2.CALIB_ZERO_TANGENT_DIST:
        free[6:8] = False
    if flags & cv2.CALIB_FIX_ASPECT_RATIO:        # fx = a·fy: fy is the parameter
        T[0, 1], T[0, 0] = result.fx / result.fy, 0.0
        free[0] = False
    Tf = T[:, free]
    Jf = J @ Tf
    if sigma_px is None:
        sigma_px = float(np.sqrt(r @ r / max(len(r) - Jf.shape[1], 1)))
    norms = np.linalg.norm(Jf, axis=0)
    norms[norms == 0] = 1.0
    A = (Jf / norms).T @ (Jf / norms)
    cov_free = np.linalg.inv(A) / np.outer(norms, norms) * sigma_px ** 2
    return _inflated(result, Tf @ cov_free @ Tf.T), names


def _inflated(result: IntrinsicsResult, cov: np.ndarray) -> np.ndarray:
    if result.sigma_scales and any(f > 1.0 for f in result.sigma_scales.values()):
        cov = inflate_along(cov, [SIGMA_NAMES.index(k) for k in result.sigma_scales],
                            np.array(list(result.sigma_scales.values())))
    return cov


def inflate_along(cov: np.ndarray, index: list[int], factors: np.ndarray) -> np.ndarray:
    """The covariance with parameters S = ``index`` given σ times ``factors`` while everything else
    keeps its distribution given S: Σ + Σ_·S Σ_SS⁻¹ (F Σ_SS Fᵀ - Σ_SS) Σ_SS⁻¹ Σ_S·. A systematic term
    in the directions of S that carries what is correlated with them (a cx error and the board
    rotations that compensate it move together), so projections stay consistent. ``factors``: one
    per parameter (F diagonal), or the map F itself, square (solver.joint.systematic_check's, which
    raises a rotation block direction by direction)."""
    S = np.asarray(index)
    A = cov[np.ix_(S, S)]
    F = np.asarray(factors, dtype=float)
    F = np.diag(F) if F.ndim == 1 else F
    G = cov[:, S] @ np.linalg.pinv(A, rcond=1e-12, hermitian=True)  # pinv: fx, fy tied by a fixed aspect ratio
    out = cov + G @ (F @ A @ F.T - A) @ G.T
    return 0.5 * (out + out.T)
