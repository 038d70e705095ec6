"""method=joint: one nonlinear least squares over raw corner pixels for every parameter at once.

Intrinsics of all cameras, C_k^b and r_bk^b, C_t^w and r_wt^w, a reading correction per
turntable frame under the turntable's accuracy prior, and a free pose per free frame
(solver/model.py). Exact sparse Jacobian by the chain rule (``ParameterLayout.jacobian``; the
grouped finite differences here remain for checking it), Levenberg-Marquardt on the normal
equations with a Huber loss (as iteratively reweighted least squares), outlier corners reported, σ of the corners estimated per camera from the residuals, 1σ of every parameter
from the covariance at the optimum, checked against the frames' own scatter (a frame-clustered
sandwich covariance; the cameras' rotation σ inflated where the frames disagree beyond chance), and
an observability check at the start point that names what the frames leave undetermined.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

import numpy as np

from solver.initial import ObservabilityError
from solver.model import ARCSEC, CAMERA_BLOCK, Array, ParameterLayout

if TYPE_CHECKING:  # loaded only by the finite differences (checks and the bound), not by a solve
    from scipy.sparse import csr_matrix

OUTLIER_SIGMA = 5.0
"""A corner whose misfit exceeds this many σ is reported as an outlier and left out of the covariance."""


def column_groups(layout: ParameterLayout) -> Array:
    """Columns that share no residual row, grouped so one model evaluation perturbs them all."""
    groups = np.empty(layout.size, dtype=int)
    for k in range(len(layout.camera_ids)):
        o = layout.camera_offset(k)
        groups[o:o + CAMERA_BLOCK] = np.arange(CAMERA_BLOCK)          # cameras never share a row
    g = CAMERA_BLOCK
    groups[layout.o_turntable:layout.o_readings] = g + np.arange(layout.o_readings - layout.o_turntable)
    g += layout.o_readings - layout.o_turntable
    groups[layout.o_readings:layout.o_free] = g + np.arange(layout.o_free - layout.o_readings) % 2
    g += 2
    groups[layout.o_free:layout.size] = g + np.arange(layout.size - layout.o_free) % 6
    return groups


def finite_difference_steps(layout: ParameterLayout, x: Array) -> Array:
    steps = 1e-6 * np.maximum(1.0, np.abs(x))
    steps[layout.o_readings:layout.o_free] = 1e-3  # arcsec
    return steps


class SparseJacobian:
    """Finite-difference Jacobian of ``fun`` with a known sparsity, one evaluation (pair) per column group.

    ``central`` differences (error O(h²)) serve the covariance and the bound; forward ones (O(h),
    half the evaluations) are enough for the solver's steps.
    """

    def __init__(self, fun: Callable[[Array], Array], sparsity: csr_matrix, groups: Array,
                 steps: Callable[[Array], Array], central: bool = True) -> None:
        coo = sparsity.tocoo()
        self.fun, self.rows, self.cols = fun, coo.row, coo.col
        self.groups, self.steps, self.shape = groups, steps, sparsity.shape
        self.n_groups = int(groups.max()) + 1
        self.central = central

    def __call__(self, x: Array, *_: object) -> csr_matrix:
        from scipy.sparse import csr_matrix

        h = self.steps(x)
        diffs = np.empty((self.n_groups, self.shape[0]))
        f0 = None if self.central else self.fun(x)
        for g in range(self.n_groups):
            dx = np.where(self.groups == g, h, 0.0)
            if self.central:
                diffs[g] = (self.fun(x + dx) - self.fun(x - dx)) / 2.0
            else:
                diffs[g] = self.fun(x + dx) - f0
        values = diffs[self.groups[self.cols], self.rows] / h[self.cols]
        return csr_matrix((values, (self.rows, self.cols)), shape=self.shape)


FIRST_DAMPING = 1e-5
"""Starting λ of the first pass, from the closed-form start (close: Gauss-Newton steps mostly succeed)."""
WARM_DAMPING = 1e-6
"""Starting λ of the second pass, which starts at the first's optimum. Measured on the rendered paper
capture, paper-misaligned and a random station: 11 model evaluations in all instead of 21 with 1e-3
for both passes, solutions within 5e-6 σ of each other."""
class StructuredSolver:
    """Solves with the normal matrix by the Schur complement of its block-diagonal per-frame part.

    The shared parameters (the first ``n_shared``) couple with everything; each per-frame block
    (``blocks``: index arrays (n, k), see ``ParameterLayout.nuisance_blocks``) only with itself and
    the shared ones. Eliminating the blocks (n small k x k inverses) leaves an n_shared x
    n_shared system, so a step costs time linear in the frames instead of cubic in the parameters
    (the bundle adjusters' trick): on 201 frames, 849 parameters, 51 of them shared.
    """

    def __init__(self, A: Array, n_shared: int, blocks: list[Array]) -> None:
        s = n_shared
        self.s, self.blocks, self.size = s, blocks, len(A)
        self.A_sf = A[:s, s:]
        self.inv_blocks = [np.linalg.inv(A[idx[:, :, None], idx[:, None, :]]) for idx in blocks]
        # W = A_sf M^-1, block by block
        self.W = np.zeros_like(self.A_sf)
        for idx, inv in zip(blocks, self.inv_blocks):
            cols = idx - s
            self.W[:, cols] = np.einsum("snk,nkj->snj", self.A_sf[:, cols], inv)
        self.S = A[:s, :s] - self.W @ self.A_sf.T

    def _m_inv(self, v: Array) -> Array:
        out = np.zeros_like(v)
        for idx, inv in zip(self.blocks, self.inv_blocks):
            cols = idx - self.s
            out[cols] = np.einsum("nkj,nj...->nk...", inv, v[cols])
        return out

    def solve(self, b: Array) -> Array:
        """x with A x = b."""
        s = self.s
        x_s = np.linalg.solve(self.S, b[:s] - self.W @ b[s:])
        return np.concatenate([x_s, self._m_inv(b[s:] - self.A_sf.T @ x_s)])

    def inverse(self) -> Array:
        """A^-1, dense: [[S^-1, -S^-1 W], [-W^T S^-1, M^-1 + W^T S^-1 W]]."""
        s = self.s
        S_inv = np.linalg.inv(self.S)
        SW = S_inv @ self.W
        out = np.empty((self.size, self.size))
        out[:s, :s] = S_inv
        out[:s, s:] = -SW
        out[s:, :s] = -SW.T
        out[s:, s:] = self.W.T @ SW
        for idx, inv in zip(self.blocks, self.inv_blocks):
            cols = idx - s
            out[s + cols[:, :, None], s + cols[:, None, :]] += inv
        return out


HUBER_K = 3.0
"""Huber threshold in σ: a weighted residual beyond it counts linearly, not quadratically."""


@dataclass(frozen=True)
class Fit:
    x: Array
    iterations: int
    evaluations: int
    converged: bool
    message: str


def huber_weights(r: Array, k: float = HUBER_K) -> Array:
    """IRLS weights (square roots) of the Huber loss for weighted residuals ``r``."""
    a = np.abs(r)
    return np.where(a <= k, 1.0, np.sqrt(k / np.maximum(a, 1e-300)))


def huber_cost(r: Array, k: float = HUBER_K) -> float:
    a = np.abs(r)
    return float(np.sum(np.where(a <= k, 0.5 * a * a, k * a - 0.5 * k * k)))


def levenberg_marquardt(fun: Callable[[Array], Array],
                        normal: Callable[[Array, Array, Array], tuple[Array, Array]], x0: Array,
                        max_iterations: int = 50, rtol: float = 1e-10, damping: float = 1e-3,
                        solve: Callable[[Array, Array], Array] | None = None) -> Fit:
    """Robust Levenberg-Marquardt on the normal equations (J^T W J + λ diag) δ = -J^T W r.

    ``normal(x, w, r)`` returns (J^T W² J, J^T W² r) for residual weights ``w`` (the Huber loss's
    IRLS weights) and residuals ``r`` at ``x``. ``damping``: the starting λ (relative to diag(A)).
    ``solve(M, b)``: M^-1 b for the damped normal matrix (default: a dense solve).
    Why not scipy.optimize.least_squares: on the paper capture (297 parameters, 11,088
    corner residuals) its trf/lsmr did not converge in 100 evaluations and trf/exact spent
    a dense SVD per step (91 s measured); with J sparse and only a few hundred parameters
    the normal equations are small and dense, and each step costs one Jacobian.
    """
    x = np.asarray(x0, dtype=float).copy()
    r = fun(x)
    cost = huber_cost(r)
    lam, evaluations = damping, 1
    for it in range(1, max_iterations + 1):
        A, g = normal(x, huber_weights(r), r)
        diag = np.maximum(np.diag(A), 1e-12)
        while True:
            step = (solve or np.linalg.solve)(A + lam * np.diag(diag), -g)
            x_new = x + step
            r_new = fun(x_new)
            evaluations += 1
            cost_new = huber_cost(r_new)
            if cost_new <= cost:
                break
            lam *= 4.0
            if lam > 1e12:
                return Fit(x, it, evaluations, False, "no step lowers the cost (λ exhausted)")
        small_step = np.linalg.norm(step * np.sqrt(diag)) <= rtol * (1.0 + np.linalg.norm(x * np.sqrt(diag)))
        small_gain = cost - cost_new <= rtol * max(cost, 1e-300)
        x, r, cost = x_new, r_new, cost_new
        lam = max(lam / 3.0, 1e-9)
        if small_step or small_gain:
            return Fit(x, it, evaluations, True, f"converged after {it} iterations")
    return Fit(x, max_iterations, evaluations, False, f"not converged in {max_iterations} iterations")


@dataclass
class JointSolution:
    layout: ParameterLayout
    x: Array
    covariance: Array
    sigma_px: float
    """Estimated 1σ of a corner coordinate, px."""
    per_frame_rms_px: dict[str, float]
    outliers: dict[str, int]
    condition_number: float
    nfev: int
    message: str
    warnings: list[str] = field(default_factory=list)
    sigma_px_per_camera: dict[str, float] = field(default_factory=dict)
    """Estimated 1σ of a corner coordinate per camera, px: each camera's corners are weighed by their own."""
    covariance_formal: Array | None = None
    """(J^T J)^-1 at the corner σ, independent corners assumed; ``covariance`` is it after the
    systematic check's inflation (the same array when nothing was inflated or no check ran)."""
    systematic: SystematicCheck | None = None
    """The frame-level check of the formal σ, None when it was not run."""

    def sigma(self) -> Array:
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))


def check_observability(layout: ParameterLayout, J: csr_matrix, threshold: float = 1e-7) -> float:
    """``check_observability_of_normal`` with the normal matrix J^T J of the Jacobian ``J``."""
    return check_observability_of_normal(layout, (J.T @ J).toarray(), threshold)


def check_observability_of_normal(layout: ParameterLayout, A: Array, threshold: float = 1e-7) -> float:
    """Refuse when the Jacobian at the start point is rank deficient; returns its condition number.

    Columns are scaled to unit norm first, so the test is on geometry, not on units; the
    singular values come from the eigenvalues of the small normal matrix (a ratio below
    ``threshold`` is taken as rank deficient). The parameters that dominate the null
    direction are named.
    """
    norms = np.sqrt(np.diag(A))
    names = layout.names()
    dead = [names[i] for i in np.nonzero(norms == 0)[0]]
    if dead:
        raise ObservabilityError(f"unobservable: {', '.join(dead[:6])} (no frame constrains them)")
    scaled = A / np.outer(norms, norms)
    eig = np.linalg.eigvalsh(scaled)  # the eigenvectors only when refusing: 8.3 -> 3.6 ms at 297 parameters
    ratio = np.sqrt(max(eig[0], 0.0) / eig[-1])
    if ratio < threshold:
        null = np.abs(np.linalg.eigh(scaled)[1][:, 0])
        worst = [names[i] for i in np.argsort(null)[::-1][:4] if null[i] > 0.1]
        raise ObservabilityError(
            "unobservable with these frames: " + ", ".join(worst)
            + " move together without changing any image; add turntable frames that turn about both axes, "
              "more free frames for that camera, or give the gauge"
        )
    return float(1.0 / ratio)


def _per_frame_rms(layout: ParameterLayout, misfit_px: Array) -> dict[str, float]:
    sq = np.bincount(layout.corner_frame, weights=np.sum(misfit_px**2, axis=1), minlength=len(layout.frames))
    n = np.bincount(layout.corner_frame, minlength=len(layout.frames))
    return {f.frame_id: float(np.sqrt(sq[i] / max(n[i], 1) / 2.0)) for i, f in enumerate(layout.frames)}


def corner_row_scale(layout: ParameterLayout, sigma_px: float | Array) -> Array:
    """Per residual row, 1/σ of its corner's camera (``sigma_px``: one σ, or one per camera in the
    layout's camera order), px⁻¹; 1 for the reading priors' rows (already in units of their σ)."""
    per_camera = np.broadcast_to(np.asarray(sigma_px, dtype=float), (len(layout.camera_ids),))
    return np.concatenate([np.repeat(1.0 / per_camera[layout.corner_camera], 2), np.ones(2 * len(layout.tt_frames))])


def camera_dof(layout: ParameterLayout, inlier: Array) -> Array:
    """Degrees of freedom of each camera's inlier corner residuals (``inlier``: bool per corner).

    Camera k's 2 n_k coordinates less the parameters only its frames fix: its 15 (intrinsics,
    C_k^b, r_bk^b), 6 per free frame (a turntable frame's two reading corrections are matched by
    their two prior rows), and a share of the turntable's own (C_t^w, r_wt^w, [ε]) in proportion to
    its turntable-frame coordinates. The shares add up to the whole solve's 2N - P + 2T. (The exact
    split, each camera's rows less their leverage tr(A⁻¹ A_k), differed by 0.3 % in σ on a rendered
    station at 45 % more solve time.)
    """
    K = len(layout.camera_ids)
    cam = layout.corner_camera[inlier]
    rows = 2.0 * np.bincount(cam, minlength=K)
    tt = np.zeros(len(layout.frames), dtype=bool)
    tt[layout.tt_frames] = True
    tt_rows = 2.0 * np.bincount(cam[tt[layout.corner_frame[inlier]]], minlength=K)
    free = np.bincount([layout.camera_ids.index(layout.frames[i].camera_id) for i in layout.free_frames],
                       minlength=K)
    shared = layout.o_readings - layout.o_turntable
    dof = rows - CAMERA_BLOCK - 6.0 * free - shared * tt_rows / max(tt_rows.sum(), 1.0)
    return np.maximum(dof, 1.0)


def inlier_covariance(layout: ParameterLayout, x: Array, sigma_px: float | Array, inlier: Array) -> Array:
    """(J^T J)^-1 at ``x`` from the inlier corners and the reading priors, corners weighed at ``sigma_px``
    (one σ px, or one per camera in the layout's order).

    Built from the exact Jacobian frame by frame (``ParameterLayout.normal_equations``): only the
    small normal matrix (parameters x parameters) is dense, so memory grows with the parameters,
    not with the corners. Columns are scaled to unit
    norm before the inverse, so the units (px, rad, mm, arcsec) do not spoil its conditioning.
    """
    keep = np.concatenate([np.repeat(inlier, 2), np.ones(2 * len(layout.tt_frames), dtype=bool)])
    A, _ = layout.normal_equations(x, 1.0, keep * corner_row_scale(layout, sigma_px))
    norms = np.sqrt(np.diag(A))
    norms[norms == 0] = 1.0
    scaled = A / np.outer(norms, norms)
    return StructuredSolver(scaled, layout.o_readings, layout.nuisance_blocks()).inverse() / np.outer(norms, norms)


def frame_clustered_covariance(layout: ParameterLayout, x: Array, sigma_px: Array, inlier: Array,
                               covariance: Array, params: Array | None = None) -> Array:
    """The frame-clustered sandwich covariance (CR2, Bell and McCaffrey) of the parameters ``params``
    (indices; default all): Σ (Σ_f g_f g_fᵀ) Σ with g_f = V_fᵀ (I - H_f)^-½ r_f (:func:`frame_influences`
    with ``power`` ½). Frames, not corners, are the independent units, so corner errors correlated
    within a frame count. With independent corner errors its expectation is the formal covariance
    (the leverage correction (I - H_f)^-½ makes it so); the leave-one-frame-out jackknife (``power``
    1, (I - H_f)⁻¹) overstates it by the frames' leverage. On 20 simulated stations of independent
    Gaussian corner noise (bench/solver_accuracy.py, scenarios random and paper) the median ratio of
    the rotation blocks to the formal ones (SystematicCheck.ratio) was 0.98 and 1.02 with CR2,
    1.10 and 1.16 with the jackknife."""
    D = frame_influences(layout, x, sigma_px, inlier, covariance, params, power=0.5)
    return D.T @ D


def frame_influences(layout: ParameterLayout, x: Array, sigma_px: Array, inlier: Array, covariance: Array,
                     params: Array | None = None, power: float = 1.0) -> Array:
    """(F, P): per frame f, Σ_·f V_fᵀ (I - H_f)^-power r_f of the parameters ``params`` (default all).

    V_f and r_f: the frame's weighted Jacobian rows (its inlier corners and, for a turntable frame,
    its two reading priors; in the frame's W columns) and residuals (model - image), Σ =
    ``covariance`` (the formal one, at the corner σ ``sigma_px`` per camera), H_f = V_f Σ V_fᵀ its
    leverage. With ``power`` 1 this is d_f = θ_(f) - θ, what leaving the frame out would change in
    the estimate, to first order about the optimum (exact for a linear model), with no re-solve;
    ``power`` ½ gives the CR2 scores of :func:`frame_clustered_covariance`. Directions only the
    frame itself fixes (a free frame's own pose: H_f has eigenvalue 1 there and r_f no component)
    are dropped. Computed in the W columns: (I - B Bᵀ)^-p = I + B U diag(((1 - μ)^-p - 1)/μ) Uᵀ Bᵀ
    with B = V_f L, L Lᵀ = Σ_ff, U diag(μ) Uᵀ = Bᵀ B.
    """
    rows = np.arange(layout.size) if params is None else np.asarray(params)
    D = np.zeros((len(layout.frames), len(rows)))
    for f, cl, V, r, B, U, mu in _frame_blocks(layout, x, sigma_px, inlier, covariance):
        g = V.T @ r + V.T @ (B @ (U @ (_leverage_coef(mu, power) * (U.T @ (B.T @ r)))))
        D[f] = covariance[np.ix_(rows, cl)] @ g
    return D


def _leverage_coef(mu: Array, power: float) -> Array:
    """((1 - μ)^-power - 1)/μ of the leverage eigenvalues μ (0 where μ is 1: directions only the frame fixes)."""
    safe = np.clip(mu, 1e-12, 1.0 - 1e-6)
    return np.where(mu > 1.0 - 1e-6, 0.0, np.where(mu < 1e-12, power, np.expm1(-power * np.log1p(-safe)) / safe))


def _frame_blocks(layout: ParameterLayout, x: Array, sigma_px: Array, inlier: Array, covariance: Array):
    """Per frame f: (f, its columns cl, V_f, r_f, B = V_f L with L Lᵀ = Σ_ff, U and μ of Bᵀ B = U diag(μ) Uᵀ)
    (:func:`frame_influences`)."""
    scale = corner_row_scale(layout, sigma_px)
    keep = np.concatenate([np.repeat(inlier, 2), np.ones(2 * len(layout.tt_frames), dtype=bool)])
    r_all = layout.residuals(x, 1.0) * scale * keep
    n_pix = 2 * layout.n_corners
    r_pix = r_all[:n_pix].reshape(-1, 2)
    w_pix = (scale * keep)[:n_pix].reshape(-1, 2)
    tt_pos = np.full(len(layout.frames), -1)
    tt_pos[layout.tt_frames] = np.arange(len(layout.tt_frames))
    inv_sr = 1.0 / layout.options.reading_sigma_arcsec
    for c, cols, vals in layout.jacobian_blocks(x, 1.0):
        frame = layout.corner_frame[c]
        starts = np.r_[0, np.flatnonzero(np.diff(frame)) + 1]
        for s, e in zip(starts, np.r_[starts[1:], len(c)]):
            f, cl = frame[s], cols[s]
            V = (vals[s:e] * w_pix[c[s:e]][:, :, None]).reshape(-1, len(cl))
            r = r_pix[c[s:e]].ravel()
            if tt_pos[f] >= 0:                       # the frame's reading priors belong to it
                n = tt_pos[f]
                prior = np.zeros((2, len(cl)))
                for m in (0, 1):
                    prior[m, np.flatnonzero(cl == layout.o_readings + 2 * n + m)[0]] = inv_sr
                V = np.vstack([V, prior])
                r = np.r_[r, r_all[n_pix + 2 * n:n_pix + 2 * n + 2]]
            ev, Q = np.linalg.eigh(covariance[np.ix_(cl, cl)])
            B = V @ (Q * np.sqrt(np.clip(ev, 0.0, None)))
            mu, U = np.linalg.eigh(B.T @ B)
            yield f, cl, V, r, B, U, np.clip(mu, 0.0, 1.0)


def clustered_score_gram(layout: ParameterLayout, x: Array, sigma_px: Array, inlier: Array, covariance: Array,
                         params: Array) -> Array:
    """(F p, F p), p = len(``params``): E[g_f g_gᵀ] of the CR2 scores of :func:`frame_clustered_covariance`
    (g_f its frame f's row, restricted to ``params``) when the corner errors are independent at the formal
    σ, to first order (exact for a linear model with Gaussian errors), for :func:`systematic_check`'s
    effective degrees of freedom.

    With weighted errors e ~ N(0, I), r = (I - J Σ Jᵀ) e, so g_f = Σ_R· V_fᵀ (I - H_f)^-½ r_f is linear in e
    and E[g_f g_gᵀ] = δ_fg Z_fᵀ Z_f - L_fᵀ Σ L_g with Z_f = (I - H_f)^-½ V_f Σ_·R and L_f = V_fᵀ Z_f. Its
    diagonal blocks add up to the formal Σ_RR (what makes CR2 unbiased); their spread over the frames, and
    the off-diagonal blocks, say how far the clustered covariance scatters about it.
    """
    rows = np.asarray(params)
    p, F = len(rows), len(layout.frames)
    Z2 = np.zeros((F, p, p))
    Ls: list[tuple[int, Array, Array]] = []
    LS = np.zeros((F * p, layout.size))                  # rows f: L_fᵀ Σ_cl·
    for f, cl, V, _r, B, U, mu in _frame_blocks(layout, x, sigma_px, inlier, covariance):
        Y = V @ covariance[np.ix_(cl, rows)]
        Z = Y + B @ (U @ (_leverage_coef(mu, 0.5)[:, None] * (U.T @ (B.T @ Y))))
        Z2[f] += Z.T @ Z
        L = V.T @ Z
        Ls.append((f, cl, L))
        LS[f * p:(f + 1) * p] += L.T @ covariance[cl]
    gram = np.zeros((F * p, F * p))
    for f, cl, L in Ls:
        gram[:, f * p:(f + 1) * p] -= LS[:, cl] @ L
    for f in range(F):
        gram[f * p:(f + 1) * p, f * p:(f + 1) * p] += Z2[f]
    return 0.5 * (gram + gram.T)


SYSTEMATIC_LEVEL = 0.01
"""False-alarm rate of each frame-level test (:func:`systematic_check`): σ is inflated only when the
frames disagree beyond what the formal covariance allows with a chance below this."""
SYSTEMATIC_OFFSETS = (9, 10, 11)
"""Where in a camera's block the test looks: C_k^b's rotation about the body axes X_b, Y_b, Z_b."""


def chi2_upper_quantile(dof: float, level: float) -> float:
    """The χ² value with ``dof`` degrees of freedom exceeded with probability ``level``, by Wilson and
    Hilferty's cube-root normal approximation (within 0.22 % of SciPy's chdtri for dof >= 3 at level 0.01):
    the solve path stays free of SciPy (its start-up)."""
    from statistics import NormalDist

    z = NormalDist().inv_cdf(1.0 - level)
    a = 2.0 / (9.0 * dof)
    return float(dof * (1.0 - a + z * np.sqrt(a)) ** 3)


@dataclass(frozen=True)
class SystematicCheck:
    """The frame-level check of the formal σ (:func:`systematic_check`), per camera id."""

    ratio: dict[str, float]
    """√(tr(Σ_formal⁻¹ Σ_frames) / 3) over C_k^b's rotation, Σ_frames the frame-clustered covariance:
    about 1 when σ is honest at the level of frames."""
    dof: dict[str, float]
    """Effective degrees of freedom of the camera's test: Pearson's three-moment h of its null
    distribution (:func:`systematic_check`), 3 (n - 1) for n frames of equal information."""
    station_ratio: float
    """The same pooled over the cameras (each weighed by its dof)."""
    station_dof: float
    """The same of the station's pooled test."""
    factor: dict[str, tuple[float, float, float]]
    """Per camera, reported σ / formal σ of the rotation about X_b, Y_b, Z_b (1 where not inflated)."""
    level: float = SYSTEMATIC_LEVEL
    method: str = "frame-clustered sandwich (CR2)"

    def to_json(self) -> dict:
        """result.json's and covariance.json's ``systematic_check`` (docs/FORMATS.md)."""
        return {"method": self.method, "parameters": "C_k^b rotation about X_b, Y_b, Z_b", "level": self.level,
                "ratio": dict(self.ratio), "dof": dict(self.dof), "station_ratio": self.station_ratio,
                "station_dof": self.station_dof, "factor": {c: list(f) for c, f in self.factor.items()},
                "inflated": sorted(c for c, f in self.factor.items() if max(f) > 1.0)}


def _block_diag(blocks: list[Array]) -> Array:
    n = sum(len(b) for b in blocks)
    out, i = np.zeros((n, n)), 0
    for b in blocks:
        out[i:i + len(b), i:i + len(b)] = b
        i += len(b)
    return out


def _null_moments(gram: Array, whiten: Array, cols: list[int], p: int) -> tuple[float, float, float]:
    """(tr M, tr M², tr M³) of T = Σ_f g_fᵀ W g_f, W = whitenᵀ whiten and g_f the ``cols`` of frame f's p
    scores in ``gram`` (:func:`clustered_score_gram`): with Gaussian errors T is the quadratic form
    Σ_i λ_i z_i² over the eigenvalues λ of M, the whitened gram of those columns over all frames, so its
    mean, half its variance and an eighth of its third central moment are these traces."""
    F = gram.shape[0] // p
    sel = (np.arange(F)[:, None] * p + np.asarray(cols)[None, :]).ravel()
    c = len(cols)
    M = np.matmul(whiten, gram[np.ix_(sel, sel)].reshape(F, c, F * c)).reshape(F * c * F, c) @ whiten.T
    M = M.reshape(F * c, F * c)
    M3 = np.sum((M.astype(np.float32) @ M.astype(np.float32)) * M)     # single precision: half the time
    return float(np.trace(M)), float(np.sum(M * M)), max(float(M3), 1e-300)


def _pearson(moments: tuple[float, float, float]) -> tuple[float, float, float]:
    """(h, E[T], scale) of Pearson's three-moment fit T ≈ E[T] + scale (χ²_h - h), h = (tr M²)³ / (tr M³)²
    and scale = √(tr M² / h): it matches T's mean, variance and skewness. With all λ equal (frames of equal
    information) h is their number, 3F, and the test is the χ² one; unequal λ give a smaller h and a longer
    tail. (Satterthwaite's two-moment h = (tr M)² / tr M² has the right variance but too short a tail: on 40
    simulated stations its 1 % test rejected 1.5 % of the exact distribution Σ λ_i z_i², this one 1.03 %.)"""
    k1, k2, k3 = moments
    h = k2 ** 3 / k3 ** 2
    return h, k1, float(np.sqrt(k2 / h))


def systematic_check(layout: ParameterLayout, covariance: Array, clustered: Array, gram: Array,
                     level: float = SYSTEMATIC_LEVEL) -> tuple[Array, SystematicCheck]:
    """The covariance with the cameras' rotation σ raised to the frame-clustered one's where the
    frames disagree beyond chance (``clustered``: :func:`frame_clustered_covariance`; only its
    rotation blocks are read).

    Per camera k, over the rotation of C_k^b (``SYSTEMATIC_OFFSETS``), A and C the formal and the
    clustered 3x3 blocks: s_k² = tr(A⁻¹ C) / 3. If σ is honest, T_k = 3 s_k² is a quadratic form in the
    corner errors whose mean (3), variance and skewness ``gram`` (:func:`clustered_score_gram`) gives;
    T_k is tested as E + scale_k (χ²_h - h) with Pearson's three-moment h_k (``dof``, :func:`_pearson`):
    h = 3 (n - 1) for n frames of equal information, less when a few frames carry most of it (their
    scatter is then a sum of few terms, with a long tail). The nominal 3 (n_k - 1) over the camera's
    n_k turntable frames, the check's first form, ignored how unequal
    the frames are and raised false alarms: on 20 simulated stations of scenario paper with
    independent corner noise it inflated 4 of 60 cameras, Satterthwaite's two-moment dof 2, this 1
    (scenario random: 0 of 60 with each). Two tests at ``level``: the camera's own, and the station's,
    Σ_k T_k / scale_k, with its own three moments from ``gram`` (the cameras share the turntable's
    poses, so their T_k correlate): corner
    errors correlated within frames come from the detector, the optics and the board, which the
    cameras of a station share, and pooled the test has more degrees of freedom. A camera whose test
    or whose station's test rejects gets its block raised to the larger of the two in every
    direction, T = A^½ U max(M, 1) Uᵀ A^½ with U M Uᵀ = A^-½ C A^-½: only the directions the
    frames disagree on grow, by what they say, with no tuned multiplier. The inflated rotations R of
    all cameras are mapped at once, θ_R -> S θ_R with S_k A_k S_kᵀ = T_k, and every other parameter is
    carried along by its regression on them (solver.intrinsics.inflate_along with the map S). Else
    the formal covariance is kept.
    """
    ratio, dof, factor, stat = {}, {}, {}, {}
    blocks, whiten, pooled = {}, [], {}
    p = 3 * len(layout.camera_ids)
    for k, cam in enumerate(layout.camera_ids):
        idx = [layout.camera_offset(k) + o for o in SYSTEMATIC_OFFSETS]
        A, C = covariance[np.ix_(idx, idx)], clustered[np.ix_(idx, idx)]
        ev, Q = np.linalg.eigh(A)
        half, inv_half = (Q * np.sqrt(ev)) @ Q.T, (Q / np.sqrt(ev)) @ Q.T
        m, U = np.linalg.eigh(inv_half @ C @ inv_half)
        s2 = max(float(np.sum(m)) / len(idx), 0.0)
        ratio[cam] = float(np.sqrt(s2))
        h, mean, scale = _pearson(_null_moments(gram, inv_half, [3 * k + j for j in range(3)], p))
        dof[cam] = h
        stat[cam] = h + (s2 * len(idx) - mean) / scale      # about χ²_h, T = tr(A⁻¹ C) = 3 s²
        whiten.append(inv_half / np.sqrt(scale))
        pooled[cam] = s2 * len(idx) / scale
        factor[cam] = (1.0, 1.0, 1.0)
        blocks[cam] = (idx, A, half @ (U * np.sqrt(np.maximum(m, 1.0))) @ U.T @ inv_half)   # S A Sᵀ = T
    # Σ_k T_k / scale_k: the cameras share the turntable's poses, so their T_k correlate
    station_dof, mean, scale = _pearson(_null_moments(gram, _block_diag(whiten), list(range(p)), p))
    station_stat = station_dof + (sum(pooled.values()) - mean) / scale
    station = station_stat > chi2_upper_quantile(station_dof, level)
    rows: list[int] = []
    maps: list[Array] = []
    for cam in layout.camera_ids:
        if station or stat[cam] > chi2_upper_quantile(dof[cam], level):
            idx, A, S = blocks[cam]
            factor[cam] = tuple(float(v) for v in np.sqrt(np.diag(S @ A @ S.T) / np.diag(A)))
            rows += idx
            maps.append(S)
    check = SystematicCheck(ratio=ratio, dof=dof,
                            station_ratio=float(np.sqrt(sum(dof[c] * ratio[c] ** 2 for c in ratio) / sum(dof.values()))),
                            station_dof=station_dof, factor=factor, level=level)
    if not rows:
        return covariance, check
    # All inflated rotations at once, every other parameter carried along by its regression on them.
    from solver.intrinsics import inflate_along

    return inflate_along(covariance, rows, _block_diag(maps)), check


def solve_joint(layout: ParameterLayout, x0: Array, sigma_px0: float = 0.1,
                progress: Callable[[str], None] | None = None, systematic: bool = True) -> JointSolution:
    """Fit every parameter at once from the start ``x0`` (from solver/initial.py and Zhang).

    Two passes: the first with corner σ ``sigma_px0``, the second with σ re-estimated from the
    first's residuals, so the reading priors are weighed against the corners correctly. σ is
    estimated per camera (its inliers' misfits over its degrees of freedom, :func:`camera_dof`):
    cameras with different optics or focus have different corner noise, and each camera's corners
    are weighed, and its σ reported, by its own. ``sigma_px`` of the solution is the pooled value.
    ``systematic``: test the formal covariance against the frames' own scatter
    (:func:`frame_clustered_covariance`, :func:`systematic_check`) and inflate the cameras' rotation
    σ where they disagree beyond chance (said in the warnings; the formal covariance is kept beside
    it, ``covariance_formal``).
    """
    say = progress or (lambda _msg: None)
    condition = check_observability_of_normal(layout, layout.normal_equations(x0, sigma_px0)[0])
    warnings = []
    if condition > 1e7:
        warnings.append(f"poorly conditioned: the scaled Jacobian's condition number is {condition:.2g}")

    x, nfev, message = x0.copy(), 0, ""
    K = len(layout.camera_ids)
    sigma_cam = np.full(K, float(sigma_px0))
    blocks = layout.nuisance_blocks()
    structured = lambda M, b: StructuredSolver(M, layout.o_readings, blocks).solve(b)  # noqa: E731
    for pass_no in (1, 2):
        scale = corner_row_scale(layout, sigma_cam)
        fun = lambda p, sc=scale: layout.residuals(p, 1.0) * sc  # noqa: E731
        # rows weighed by sc: J^T W² J and J^T W² r of the scaled residuals from the unit-σ ones
        normal = lambda p, w, r, sc=scale: layout.normal_equations(p, 1.0, w * sc, r / sc)  # noqa: E731
        say(f"joint solve, pass {pass_no}: {layout.size} parameters, {2 * layout.n_corners} corner residuals")
        fit = levenberg_marquardt(fun, normal, x, damping=FIRST_DAMPING if pass_no == 1 else WARM_DAMPING,
                                  solve=structured)
        x, nfev, message = fit.x, nfev + fit.evaluations, fit.message
        if not fit.converged:
            warnings.append(f"joint solve pass {pass_no}: {fit.message}")
        misfit = layout.project(x) - layout.image_points
        norm = np.linalg.norm(misfit, axis=1)
        inlier = norm < OUTLIER_SIGMA * sigma_cam[layout.corner_camera] * np.sqrt(2.0)
        dof = camera_dof(layout, inlier)
        sq = np.bincount(layout.corner_camera[inlier], weights=np.sum(misfit[inlier] ** 2, axis=1), minlength=K)
        sigma_cam = np.sqrt(sq / dof)
    sigma_px = float(np.sqrt(sq.sum() / dof.sum()))

    covariance = formal = inlier_covariance(layout, x, sigma_cam, inlier)
    check = None
    if systematic:
        rot = [layout.camera_offset(k) + o for k in range(K) for o in SYSTEMATIC_OFFSETS]
        clustered = np.zeros_like(formal)
        clustered[np.ix_(rot, rot)] = frame_clustered_covariance(layout, x, sigma_cam, inlier, formal, rot)
        gram = clustered_score_gram(layout, x, sigma_cam, inlier, formal, rot)
        covariance, check = systematic_check(layout, formal, clustered, gram=gram)
        inflated = {c: f for c, f in check.factor.items() if max(f) > 1.0}
        if inflated:
            warnings.append("σ of C_k^b's rotation inflated by the frame-level check (its frames disagree "
                            "beyond the formal σ: corner errors correlated within frames): "
                            + "; ".join(f"camera {c} ×{'/'.join(f'{v:.2f}' for v in f)} about X_b/Y_b/Z_b"
                                        for c, f in inflated.items()))
    outliers: dict[str, int] = {}
    for c in np.nonzero(~inlier)[0]:
        fid = layout.frames[layout.corner_frame[c]].frame_id
        outliers[fid] = outliers.get(fid, 0) + 1
    if outliers:
        warnings.append(f"{int((~inlier).sum())} outlier corners (> {OUTLIER_SIGMA:g} σ) left out of the covariance")
    return JointSolution(layout=layout, x=x, covariance=covariance, sigma_px=sigma_px,
                         per_frame_rms_px=_per_frame_rms(layout, misfit), outliers=outliers,
                         condition_number=condition, nfev=nfev, message=str(message), warnings=warnings,
                         sigma_px_per_camera={c: float(v) for c, v in zip(layout.camera_ids, sigma_cam)},
                         covariance_formal=formal, systematic=check)


def reading_corrections_arcsec(solution: JointSolution) -> dict[str, tuple[float, float]]:
    """The estimated correction of each turntable frame's recorded readings, arcsec."""
    lay = solution.layout
    d = lay.reading_corrections_rad(solution.x) / ARCSEC
    return {lay.frames[i].frame_id: (float(d[n, 0]), float(d[n, 1])) for n, i in enumerate(lay.tt_frames)}


__all__ = ["JointSolution", "SystematicCheck", "frame_clustered_covariance", "frame_influences", "solve_joint",
           "systematic_check", "clustered_score_gram", "check_observability", "check_observability_of_normal",
           "inlier_covariance", "reading_corrections_arcsec"]

