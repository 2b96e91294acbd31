"""Point-to-line ICP (PL-ICP) between two 2D laser scans, in SE(2).

Each valid point p of scan 2, moved into scan 1's frame by the current estimate T = (R(θ), t), is
paired with a line of the reference scan 1, and the pose minimises the robust sum of squared
point-to-line distances

    T* = argmin_T  Σ_j  ρ( r_j² ),    r_j = n_j · (R p_j + t − c_j),

where (c_j, n_j) is the line through the nearest reference point and its neighbours: the total
least-squares line (centroid c, unit normal n) of the reference points within ``normal_window``
beams that lie on the same surface (a distance gate; where the window spans a corner, its better
half: ``split_corners``) — Censi's segment through the nearest points, with the reference's range
noise averaged over a few beams.

**Correspondences.** Scans are ordered by bearing, so association is *projective*: the moved
point's bearing atan2(y, x) in scan 1's frame gives a beam index k, and the nearest valid reference
point among beams k − W … k + W (``window``) is its neighbour — one contiguous slice of a padded
table of complex numbers x + iy per point (a gather of 2W+1 elements), no k-d tree; a second
3-element gather fetches the chosen line. Invalid beams never take part; full-circle (360°) scans
wrap around.

**Outliers.** A pair is an inlier when the point-to-point distance is at most
``max_correspondence_distance`` and |r_j| ≤ τ, with τ adapted every round as
τ ← clip(3 · RMS of the inlier residuals, ``min_threshold``, ``max_correspondence_distance``)
(Zhang's statistics on the inliers), so it shrinks with the alignment. Inliers enter the robust
loss as IRLS weights w_j = ρ′((r_j/σ̂)²) recomputed at each association (σ̂ the inlier RMS; the loss
object is a ``jfusion.calib`` loss whose ``delta`` is in units of σ̂).

**Pose step.** With the correspondences and weights fixed (``stop_gradient``), the weighted cost is
an exact quadratic form in z(T) = (t_x, t_y, cos θ, sin θ, 1):

    Σ_j w_j r_j² = z(T)ᵀ M z(T),   M = Σ_j w_j φ_j φ_jᵀ,
    φ_j = (n_x, n_y, n·p_j, n_y p_x − n_x p_y, −n·c_j)_j,

so the solve sees 5 residuals L ᵀz(T) (M = L Lᵀ, an unrolled LDLᵀ) instead of one per point,
whatever the beam count: an optimistix least-squares solve (Gauss–Newton by default, whose 3×3
normal equations :class:`SmallNormal` solves in closed form; any ``AbstractLeastSquaresSolver``).
An outer ``lax.while_loop`` re-associates up to ``max_iterations`` times and stops when the pose
comes within ``tolerance`` of where it was one to six rounds before: it stopped moving, or ties
between neighbouring reference lines make the association cycle (with a period of 2–6 rounds and
an amplitude of ~10⁻⁵ m, seen on noisy scans). The whole match is a pure JAX function of static
shapes: it jits and vmaps over scan pairs (each round of a vmapped batch costs about as much as a
round of one pair on a CPU: the rounds are short sequences of small kernels). A vmapped batch runs
every pair for the slowest pair's rounds; :func:`plicp_batch` runs a few lanes at a time and
refills a lane with the next pair as soon as its match converges.

**Covariance.** Censi's closed form (ICRA 2007) in its Gauss–Newton form: with H = Σ J_jᵀ J_j
(J_j = ∂r_j/∂(x, y, θ)) and g_jk = ∂r_j/∂z_k the derivative of residual j with respect to every
range reading z_k of both scans (the moving point's own range, and the reference beams of its
line fit, in closed form: :func:`_line_jacobians`),

    Σ_T = H⁻¹ (Σ_k B_k B_kᵀ) H⁻¹ σ²,    B_k = Σ_j J_jᵀ g_jk,

which accounts for reference noise shared by neighbouring residuals (the plain σ² H⁻¹ is
over-confident by 2–5× on noisy scans). The range noise σ² is estimated from the inlier residuals,
σ̂² = Σ r_j² / Σ_j ‖g_j‖² · m/(m − 3); with ``range_noise`` each reading k weighs in with its
relative variance v_k = (σ(r_k)/σ_abs)² (Σ_k v_k B_k B_kᵀ, Σ_jk v_k g_jk²). The adaptive threshold
keeps residual j when |r_j| ≤ τ, a trim at τ/σ_j of its own noise; kept residuals are modelled as
truncated Gaussians (linear part and remainder by Stein's lemma, :func:`_censi_covariance`): NEES
medians on the test pairs 4.63 → 3.78 (URG-04LX, one σ), 2.74 → 2.56 (SICK geometry; χ²(3): 2.37),
2.90 with the URG-04LX's noise shape. **Degeneracy** (a corridor: one direction unobservable) is
judged on the information matrix with θ scaled by the RMS radius of the inliers (unitless):
λ_min < ``degeneracy_ratio`` · λ_max is flagged ``degenerate``; the covariance then stays finite
(``max_variance`` along directions without information), huge along the unobservable one, and
the pose keeps the initial guess's value along it (solution remapping: x ← x + n nᵀ(x₀ − x) in
the scaled coordinates, n the flagged direction), not wherever normal noise let the solve slide.

Based on: A. Censi, "An ICP variant using a point-to-line metric", ICRA 2008; A. Censi, "An
accurate closed-form estimate of ICP's covariance", ICRA 2007; J. Zhang, M. Kaess, S. Singh, "On
degeneracy of optimization-based state estimation problems", ICRA 2016 (remapping); Z. Zhang,
"Iterative point matching for registration of free-form curves", IJCV 13(2), 1994 (adaptive
threshold); the projective data association of KinectFusion (Newcombe et al., ISMAR 2011).
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import lineax as lx
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from .. import geometry
from .._fastmath import atan2 as _atan2
from .._smallops import dot as _dot
from .._smallops import gram as _gram
from ..losses import AbstractLoss, HuberLoss
from ..errors import InputError
from ..kernels._fusion import fusion_barrier
from ..scan import LaserScan, SensorProfile, profile_named
from ._result import RESULTS, RegistrationResult2D

__all__ = ["PLICPConfig", "ReferenceLines", "SmallNormal", "plicp", "plicp_batch", "reference_lines"]


def _ldl(M, tol: float):
    """M = L diag(d) Lᵀ for a small symmetric PSD M (n×n, unrolled: elementwise ops only).

    Returns the rows of the unit lower triangle L (nested lists of scalars) and the pivots d;
    a pivot below ``tol`` · M_jj (a direction without information) is dropped (d_j = 0), so the
    factor never holds a NaN."""
    n = M.shape[-1]
    L = [[None] * n for _ in range(n)]
    d, inv = [None] * n, [None] * n
    for j in range(n):
        dj = M[j, j] - sum(L[j][k] * L[j][k] * d[k] for k in range(j))
        keep = dj > tol * jnp.abs(M[j, j])
        d[j] = jnp.where(keep, dj, 0.0)
        inv[j] = jnp.where(keep, 1.0 / jnp.where(keep, dj, 1.0), 0.0)
        for i in range(j + 1, n):
            L[i][j] = (M[i, j] - sum(L[i][k] * L[j][k] * d[k] for k in range(j))) * inv[j]
    return L, d, inv


class SmallNormal(lx.AbstractLinearSolver):
    """Least-squares solve of a small tall system A δ = b by the normal equations AᵀA δ = Aᵀb,
    with an unrolled LDLᵀ of AᵀA (elementwise ops: no LAPACK call, cheap under ``vmap``).

    Directions without information (a dropped pivot) get a zero step, never a NaN. The transposed
    solve (Aᵀ y = b, minimum norm) is y = A (AᵀA)⁺ b from the same factors."""

    def init(self, operator, options):
        del options
        A = operator.as_matrix()
        if A.shape[0] < A.shape[1]:
            raise ValueError(f"SmallNormal: needs a tall system (m >= n), got {A.shape}")
        G = A.T @ A
        zeros_in = jax.tree.map(lambda t: jnp.zeros(t.shape, t.dtype), operator.in_structure())
        zeros_out = jax.tree.map(lambda t: jnp.zeros(t.shape, t.dtype), operator.out_structure())
        return A, _ldl(G, 16 * jnp.finfo(G.dtype).eps), (zeros_in, zeros_out), False

    def compute(self, state, vector, options):
        del options
        A, (L, _, inv), (zeros_in, zeros_out), transposed = state
        flat = jax.flatten_util.ravel_pytree(vector)[0]
        b = flat if transposed else A.T @ flat
        n = b.shape[0]
        y = [None] * n
        for i in range(n):
            y[i] = b[i] - sum(L[i][k] * y[k] for k in range(i))
        x = [None] * n
        for i in reversed(range(n)):
            x[i] = y[i] * inv[i] - sum(L[k][i] * x[k] for k in range(i + 1, n))
        x = jnp.stack(x)
        if transposed:
            return jax.flatten_util.ravel_pytree(zeros_out)[1](A @ x), lx.RESULTS.successful, {}
        return jax.flatten_util.ravel_pytree(zeros_in)[1](x), lx.RESULTS.successful, {}

    def transpose(self, state, options):
        A, factors, zeros, transposed = state
        return (A, factors, zeros, not transposed), options

    def conj(self, state, options):
        return state, options

    def assume_full_rank(self):
        return False


class PLICPConfig(eqx.Module):
    """Options of :func:`plicp` (close over them; the numbers are static: one compilation each).

    Attributes:
        max_correspondence_distance: largest point-to-point distance of a pair (m), and the first
            residual threshold τ.
        min_threshold: lower bound of the adaptive residual threshold τ (m).
        window: beams searched on each side of the projected bearing (W).
        normal_window: beams on each side used to fit each reference line (≥ 1).
        split_corners: fit a reference line on half its window where the full window spans a
            corner (see :func:`reference_lines`; removes a bias of up to 1 σ near corners).
        max_iterations: re-association rounds (outer loop).
        max_solver_steps: optimistix steps of each pose solve (the first only evaluates: 3 steps
            are 2 Gauss–Newton updates, plenty since every round starts from the last pose).
        tolerance: stop when the pose comes back within this (m, and rad) of the pose of this
            round or of one of the 5 before (a cycle). 0.1 mm / 0.006° is far below the noise
            floor of a match (1–3 mm on 1 cm scanners) and saves ~2 of ~9.5 rounds against 10⁻⁵.
        min_correspondences: fewer inliers than this → ``RESULTS.no_overlap`` (≥ 3); fewer valid
            points in either scan → ``RESULTS.empty_input``.
        degeneracy_ratio: λ_min/λ_max of the scaled structure information below which the
            geometry is flagged ``degenerate``.
        degeneracy_window: beams on each side of the wide line fits used for that test.
        max_variance: variance given to directions without information (m², rad²; finite, and
            small enough that float32 covariances keep the informative directions).
        remap_degenerate: on a ``degenerate`` result, keep the guess's value along the flagged
            direction (solution remapping) rather than the solve's, which there follows normal
            noise and the few features below the ``degeneracy_ratio`` (False keeps the solve's:
            for matches against a wide map, whose weak features along a corridor are real).
        range_noise: ``(σ_abs, σ_rel)`` or ``(σ_abs, σ_rel, knee)``: the shape of the range noise,
            σ(r) = σ_abs up to ``knee`` metres and σ_rel r beyond (knee σ_abs/σ_rel by default, i.e.
            max(σ_abs, σ_rel r); e.g. a URG-04LX: 1 cm, 1 % of range; :meth:`for_profile` takes
            it from a :class:`~jfusion.scan.SensorProfile`), for the covariance only (the estimate and its
            weights do not change): each reading's variance enters Censi's sandwich in proportion
            to σ(r)², the common scale still estimated from the residuals (the adaptive threshold,
            common to all readings, then cuts far URG-04LX readings at about one σ, which the trim
            model of the covariance accounts for). ``None``: the same noise for every reading (a
            SICK LMS).
        prior_sigma: ``(σ_t, σ_θ)`` (m, rad) of a Gaussian prior on T about ``init`` (e.g. the
            odometry's uncertainty), or ``None`` for no prior. The data term is scaled by 1/σ̂², so
            the prior only matters along directions the scans do not constrain (a corridor).
        loss: robust loss in units of the inlier σ̂ (``None``: plain least squares).
        solver: optimistix least-squares solver of the pose step.
    """

    max_correspondence_distance: float = eqx.field(static=True, kw_only=True, default=0.5)
    min_threshold: float = eqx.field(static=True, kw_only=True, default=0.005)
    window: int = eqx.field(static=True, kw_only=True, default=4)
    normal_window: int = eqx.field(static=True, kw_only=True, default=5)
    split_corners: bool = eqx.field(static=True, kw_only=True, default=True)
    max_iterations: int = eqx.field(static=True, kw_only=True, default=30)
    max_solver_steps: int = eqx.field(static=True, kw_only=True, default=3)
    tolerance: float = eqx.field(static=True, kw_only=True, default=1e-4)
    prior_sigma: tuple[float, float] | None = eqx.field(static=True, kw_only=True, default=None)
    range_noise: tuple[float, ...] | None = eqx.field(static=True, kw_only=True, default=None)
    min_correspondences: int = eqx.field(static=True, kw_only=True, default=10)
    degeneracy_ratio: float = eqx.field(static=True, kw_only=True, default=0.02)
    degeneracy_window: int = eqx.field(static=True, kw_only=True, default=15)
    max_variance: float = eqx.field(static=True, kw_only=True, default=1e2)
    remap_degenerate: bool = eqx.field(static=True, kw_only=True, default=True)
    loss: AbstractLoss | None = eqx.field(kw_only=True, default=HuberLoss(delta=1.345))
    solver: optx.AbstractLeastSquaresSolver = eqx.field(
        kw_only=True, default=optx.GaussNewton(rtol=1e-10, atol=1e-10, linear_solver=SmallNormal())
    )

    def __post_init__(self):
        # static fields are hashed by jit and by the compiled-function caches: tuples, not lists or arrays
        for name in ("prior_sigma", "range_noise"):
            value = getattr(self, name)
            if value is not None:
                try:
                    value = tuple(float(v) for v in value)
                except (TypeError, ValueError):
                    raise InputError(f"{name}: expected a tuple of numbers, got {value!r}") from None
                object.__setattr__(self, name, value)

    def __check_init__(self):
        if not self.max_correspondence_distance > 0:
            raise InputError(f"max_correspondence_distance: must be > 0, got {self.max_correspondence_distance}")
        if not 0 < self.min_threshold <= self.max_correspondence_distance:
            raise InputError(
                f"min_threshold: must lie in (0, max_correspondence_distance], got {self.min_threshold}"
            )
        if self.degeneracy_window < 1:
            raise InputError(f"degeneracy_window: must be >= 1, got {self.degeneracy_window}")
        if self.window < 0 or self.normal_window < 1:
            raise InputError(
                f"window/normal_window: need window >= 0 and normal_window >= 1, got {self.window}, {self.normal_window}"
            )
        if self.max_iterations < 1 or self.max_solver_steps < 1:
            raise InputError("max_iterations/max_solver_steps: must be >= 1")
        if self.min_correspondences < 3:
            raise InputError(f"min_correspondences: need at least 3 to fix a 2D pose, got {self.min_correspondences}")
        if self.prior_sigma is not None and not (len(self.prior_sigma) == 2 and min(self.prior_sigma) > 0):
            raise InputError(f"prior_sigma: expected (sigma_t > 0, sigma_theta > 0), got {self.prior_sigma!r}")
        if not (self.tolerance > 0 and self.degeneracy_ratio >= 0):
            raise InputError("tolerance/degeneracy_ratio: must be > 0 and >= 0")
        rn = self.range_noise
        if rn is not None and not (
            len(rn) in (2, 3) and rn[0] > 0 and rn[1] >= 0 and (len(rn) == 2 or (rn[1] > 0 and rn[2] > 0))
        ):
            raise InputError(
                f"range_noise: expected (sigma_abs > 0, sigma_rel >= 0) or (sigma_abs > 0, sigma_rel > 0, knee > 0), "
                f"got {self.range_noise!r}"
            )

    @classmethod
    def for_profile(cls, profile: SensorProfile | str, **overrides) -> "PLICPConfig":
        """The defaults with the sensor's noise model as ``range_noise`` (a
        :class:`~jfusion.scan.SensorProfile` or its name): σ(r) = ``noise_abs`` up to
        ``noise_knee``, ``noise_rel`` · r beyond, as the profile simulates it. Any field can be
        overridden by keyword.

        Raises:
            InputError: an unknown profile name, or a noiseless profile (``noise_abs`` = 0).
        """
        profile = profile_named(profile)
        if not profile.noise_abs > 0:
            raise InputError(f"profile {profile.name!r}: noise_abs must be > 0 for a noise model, got {profile.noise_abs}")
        if profile.noise_rel > 0 and math.isfinite(profile.noise_knee):
            noise = (profile.noise_abs, profile.noise_rel, profile.noise_knee)
        else:
            noise = (profile.noise_abs, 0.0)
        return cls(**{"range_noise": noise, **overrides})


class ReferenceLines(eqx.Module):
    """The local line of every beam of a reference scan (see :func:`reference_lines`).

    Attributes:
        points: (n, 2) the scan points (m).
        centres: (n, 2) centroid of the neighbours on the same surface (m).
        normals: (n, 2) unit normal of their TLS line.
        ok: (n,) the beam is valid and has at least one neighbour on its surface.
        weights: (n, 2h+1) which beams of the window i − h … i + h took part (0/1).
        extent: (n,) scatter of the fitted points along the line, Σ (t · (p − c))² (m²); the
            normal's angle has variance ≈ σ²/extent for range noise σ.
    """

    points: Float[Array, "n 2"]
    centres: Float[Array, "n 2"]
    normals: Float[Array, "n 2"]
    ok: Bool[Array, " n"]
    weights: Float[Array, "n k"]
    extent: Float[Array, " n"]


def _full_circle(n: int, inc) -> Bool[Array, ""]:
    return jnp.abs(inc) * n >= 2.0 * math.pi - 0.5 * jnp.abs(inc)


def _line_jacobians(scan: LaserScan, lines: ReferenceLines, full):
    """Derivatives of every reference line with respect to the ranges of its window.

    For the line of beam i (weights w_k, W = Σ w_k, centred points e_k = q_k − c, q_k = z_k u_k,
    a = 2 S_xy, b = S_xx − S_yy): ∂φ/∂z_k = ½ (b ∂a − a ∂b)/(a² + b²) with ∂a = 2 w_k (e_x u_y +
    e_y u_x), ∂b = 2 w_k (e_x u_x − e_y u_y) (the centroid terms cancel since Σ w e = 0), and
    n·∂c/∂z_k = w_k (n·u_k)/W. Returns (∂φ/∂z, n·∂c/∂z), each as the 2h + 1 (n,) columns of the
    window (column k: the beams i + k − h).
    """
    k_win = lines.weights.shape[1]
    h, n = k_win // 2, scan.ranges.shape[0]
    r, ux, uy, _ = _padded_beams(scan, full, h)
    cx, cy = lines.centres[:, 0], lines.centres[:, 1]
    (wt,) = fusion_barrier(lines.weights.T)  # (2h + 1, n): contiguous columns
    # column k of the window: (w_k, e_k, u_k) as (n,) vectors (contiguous slices; an (n, 2h + 1)
    # window table with reductions over its short rows took 2.5x longer)
    cols = [
        (wt[k], r[k : k + n] * ux[k : k + n] - cx, r[k : k + n] * uy[k : k + n] - cy, ux[k : k + n], uy[k : k + n])
        for k in range(k_win)
    ]

    def total(f):
        return functools.reduce(jnp.add, [f(*c) for c in cols])

    cnt, sxx, syy, sxy = fusion_barrier(
        jnp.maximum(total(lambda w, ex, ey, ux, uy: w), 1.0), total(lambda w, ex, ey, ux, uy: w * ex * ex),
        total(lambda w, ex, ey, ux, uy: w * ey * ey), total(lambda w, ex, ey, ux, uy: w * ex * ey),
    )
    a, b = 2.0 * sxy, sxx - syy
    rho2 = a * a + b * b
    spread = rho2 > 0
    inv = jnp.where(spread, 0.5 / jnp.where(spread, rho2, 1.0), 0.0)
    nx, ny = lines.normals[:, 0], lines.normals[:, 1]
    dphi = [2.0 * w * (b * (ex * uy + ey * ux) - a * (ex * ux - ey * uy)) * inv for w, ex, ey, ux, uy in cols]
    dcn = [w * (nx * ux + ny * uy) / cnt for w, ex, ey, ux, uy in cols]
    return dphi, dcn


def _beams(scan: LaserScan):
    """Per beam (range, 0 when invalid; cos θ; sin θ; valid as 0/1): four (n,) vectors."""
    th = scan.angles()
    r = jnp.where(scan.valid, scan.ranges, 0.0)
    return r, jnp.cos(th), jnp.sin(th), scan.valid.astype(r.dtype)


def _padded(v, full, h: int):
    """(n + 2h,) vector padded by h entries each side: wrapped on full circles, else zeros."""
    zeros = jnp.zeros((h,), v.dtype)
    return jnp.where(full, jnp.concatenate([v[-h:], v, v[:h]]), jnp.concatenate([zeros, v, zeros]))


def _padded_beams(scan: LaserScan, full, h: int):
    """:func:`_beams` padded by h beams each side (:func:`_padded`) and materialised: window
    column k of beam i is entry i + k of each, a contiguous slice (strided reads of an (n, 4)
    table did not vectorise on XLA CPU: the line fits took 2.4x longer)."""
    return fusion_barrier(*(_padded(v, full, h) for v in _beams(scan)))


def _window_columns(scan: LaserScan, full, h: int):
    """The windows i − h … i + h of every beam, by columns: p_i = (px, py), d_k = q_{i+k−h} − p_i
    as lists of 2h + 1 (n,) vectors, and the gate weights w_k (rows of a materialised (2h + 1, n)
    array: each moment sum would otherwise recompute them): w_k = 1 when beam i + k − h is valid
    and |d_k| ≤ 0.05 m + 4 r_i |Δθ| |k − h| (beam i valid)."""
    n = scan.ranges.shape[0]
    r, ux, uy, ok = _padded_beams(scan, full, h)
    qx, qy = r * ux, r * uy
    px, py = qx[h : h + n], qy[h : h + n]
    c4r = 4.0 * jnp.abs(scan.angle_increment) * r[h : h + n]
    dx = [qx[k : k + n] - px for k in range(2 * h + 1)]
    dy = [qy[k : k + n] - py for k in range(2 * h + 1)]
    (w,) = fusion_barrier(jnp.stack([
        ((ok[k : k + n] > 0.5) & scan.valid & (dx[k] * dx[k] + dy[k] * dy[k] <= (0.05 + c4r * abs(k - h)) ** 2)).astype(r.dtype)
        for k in range(2 * h + 1)
    ]))  # fmt: skip
    return px, py, dx, dy, w


def _column_sums(dx, dy, w, ks):
    """The six gated moment sums [Σ w, Σ w dx, Σ w dy, Σ w dx², Σ w dy², Σ w dx dy] over window
    columns ks (of :func:`_window_columns`)."""
    terms = [(w[k], w[k] * dx[k], w[k] * dy[k], w[k] * dx[k] ** 2, w[k] * dy[k] ** 2, w[k] * dx[k] * dy[k]) for k in ks]
    return [functools.reduce(jnp.add, t) for t in zip(*terms)]


def _window_moments(scan: LaserScan, full, h: int) -> tuple[Float[Array, " n"], ...]:
    """The gated moment sums of :func:`reference_lines` over ``h`` beams each side, about p_i:
    [Σ w, Σ w dx, Σ w dy, Σ w dx², Σ w dy², Σ w dx dy] with d_k = q_{i+k} − p_i.

    Each sum is a chain of 2h + 1 contiguous slices along the scan, elementwise work that XLA
    vectorises (reductions over the short rows of an (n, 2h + 1) window table cost ~2× more at
    h = 15). The six chains are materialised together, one pass through a fusion barrier (XLA
    would otherwise refit them inside every consumer; written into one (6, n) buffer they took
    1.3x longer)."""
    _, _, dx, dy, w = _window_columns(scan, full, h)
    return fusion_barrier(*_column_sums(dx, dy, w, range(2 * h + 1)))


def _wide_normals(scan: LaserScan, full, h: int) -> Float[Array, "n 2"]:
    """Normals of the :func:`reference_lines` fits over ``h`` beams each side (zero where a fit
    fails), from :func:`_window_moments`: for the degeneracy test only."""
    mom = _window_moments(scan, full, h)
    _, nrm, _, _, spread = _tls(*mom)
    ok = scan.valid & (mom[0] >= 2) & spread
    return jnp.where(ok[:, None], nrm, 0.0)


def _tls(s0, sx, sy, sxx, syy, sxy):
    """TLS line of weighted moments about p: (centroid offset, unit normal, RSS, major scatter,
    spread > 0).

    The normal is n = (−sin φ, cos φ), φ = ½ atan2(a, b), a = 2 S_xy, b = S_xx − S_yy, from the
    half-angle formulas with ρ = √(a² + b²): cos φ = √((ρ + b)/2ρ) and sin φ = a/(2ρ cos φ) for
    b ≥ 0, else sin φ = ±√((ρ − b)/2ρ) (the sign of a) and cos φ = |a|/(2ρ |sin φ|) — no
    trigonometry (XLA CPU evaluates it per element) and no cancellation. (0, 1) where ρ = 0.
    """
    cnt = jnp.maximum(s0, 1.0)
    mx, my = sx / cnt, sy / cnt
    sxx, syy, sxy = sxx - cnt * mx * mx, syy - cnt * my * my, sxy - cnt * mx * my
    a, b = 2.0 * sxy, sxx - syy
    rho2 = a * a + b * b
    spread = rho2 > 0
    rho = jnp.sqrt(jnp.where(spread, rho2, 1.0))
    a, b = jnp.where(spread, a, 0.0), jnp.where(spread, b, 1.0)
    pos = b >= 0
    big = jnp.sqrt((rho + jnp.abs(b)) / (2.0 * rho))  # |cos φ| for b ≥ 0, |sin φ| otherwise, ≥ √½
    small = jnp.abs(a) / (2.0 * rho * big)
    sign = jnp.where(a < 0, -1.0, 1.0)
    cos_phi = jnp.where(pos, big, small)
    sin_phi = sign * jnp.where(pos, small, big)
    root = 0.5 * jnp.where(spread, rho, 0.0)
    nrm = jnp.stack([-sin_phi, cos_phi], axis=-1)
    return jnp.stack([mx, my], axis=-1), nrm, 0.5 * (sxx + syy) - root, 0.5 * (sxx + syy) + root, spread


# split a window's fit when F = ((RSS − RSS_h)/(W − W_h)) / (RSS_h/(W_h − 2)) exceeds the 99th
# percentile of F(h, h − 1) (scipy.stats.f.ppf(0.99, h, h − 1)) for h = 3 … 15 beams each side;
# h ≤ 2 (halves of ≤ 3 beams) never splits, h > 15 uses the value of 15
_CORNER_F = (math.inf, math.inf, math.inf, 99.17, 28.71, 15.52, 10.67, 8.26, 6.84, 5.91, 5.26, 4.77, 4.40, 4.10, 3.86, 3.66)


def reference_lines(scan: LaserScan, *, normal_window: int = 3, split_corners: bool = True) -> ReferenceLines:
    """The local line of every beam of a reference scan: a TLS fit over neighbours on its surface.

    For beam i, neighbour i + k (|k| ≤ ``normal_window``) takes part when it is valid and within
    the gate 0.05 m + 4 · r_i · |Δθ| · |k| of p_i (the beam spacing at range r_i, allowing incidence
    up to ~75°). The line passes through their centroid c_i with normal n_i, the minor axis of their
    scatter: n = (−sin φ, cos φ), φ = ½ atan2(2 S_xy, S_xx − S_yy).

    **Corners.** Near a corner the gate also admits beams of the other wall (at grazing incidence
    the window spans a metre), and the blended line is wrong by centimetres: a noisy point matched to
    it passes the adaptive threshold, and the pose is biased by up to a standard deviation. With
    ``split_corners`` each window is also fitted on its halves i − h … i and i … i + h; when the
    full fit is significantly worse than the better half (an F test of the residual sums of
    squares at 1 %: F(h, h − 1), 15.5 at h = 5), the half's line is used: an edge-preserving
    choice (Kuwahara-style) that on straight walls keeps the full window.

    The moments are accumulated about p_i over the 2h + 1 columns of the window (contiguous
    slices of one padded copy of the scan: no gather), S = Σ w d dᵀ − (Σ w d)(Σ w d)ᵀ / Σ w with
    d = q_k − p_i: O(n h) elementwise work (:func:`_window_columns`).

    Args:
        scan: the reference scan (a single scan).
        normal_window: neighbours on each side (h ≥ 1).
        split_corners: use a half window's line where the full window spans a corner.

    Returns:
        :class:`ReferenceLines`.
    """
    n = scan.ranges.shape[0]
    h = normal_window
    full = _full_circle(n, scan.angle_increment)
    px, py, dx, dy, w = _window_columns(scan, full, h)

    def column_sum(ks):
        return _column_sums(dx, dy, w, ks)

    # the sums, written out over the columns and materialised together (separate outputs of one
    # pass: as a (6, n, 2h + 1) stack reduced over its short axis, or a (6, n) buffer, they took
    # longer; unmaterialised, they would be refitted inside every later gather)
    if split_corners:  # the halves i − h … i and i … i + h, and the whole window from them
        sums = fusion_barrier(*column_sum(range(h + 1)), *column_sum(range(h + 1, 2 * h + 1)))
        left, rest = jnp.stack(sums[:6]), jnp.stack(sums[6:])
        mom, right = left + rest, rest + jnp.stack(column_sum([h]))
    else:
        mom = jnp.stack(fusion_barrier(*column_sum(range(2 * h + 1))))
    w, p = w.T, jnp.stack([px, py], axis=-1)
    off, nrm, rss, major, spread = _tls(*mom)
    count = mom[0]
    if split_corners:
        off_l, nrm_l, rss_l, major_l, spread_l = _tls(*left)
        off_r, nrm_r, rss_r, major_r, spread_r = _tls(*right)
        big = jnp.finfo(px.dtype).max

        def mean_square(rss_h, n_h, spread_h):
            return jnp.where((n_h >= 3) & spread_h, rss_h / jnp.maximum(n_h - 2.0, 1.0), big)

        ms_l, ms_r = mean_square(rss_l, left[0], spread_l), mean_square(rss_r, right[0], spread_r)
        use_l = ms_l <= ms_r
        ms_h, n_h = jnp.minimum(ms_l, ms_r), jnp.where(use_l, left[0], right[0])
        rss_h = jnp.where(use_l, rss_l, rss_r)
        F = jnp.maximum(rss - rss_h, 0.0) / jnp.maximum(mom[0] - n_h, 1.0)
        split = (ms_h < big) & (mom[0] > n_h) & (F > _CORNER_F[min(h, 15)] * ms_h)
        k = jnp.arange(2 * h + 1)
        keep = jnp.where(use_l[:, None], k[None, :] <= h, k[None, :] >= h)
        w = jnp.where(split[:, None], w * keep, w)
        off = jnp.where(split[:, None], jnp.where(use_l[:, None], off_l, off_r), off)
        nrm = jnp.where(split[:, None], jnp.where(use_l[:, None], nrm_l, nrm_r), nrm)
        major = jnp.where(split, jnp.where(use_l, major_l, major_r), major)
        spread = jnp.where(split, jnp.where(use_l, spread_l, spread_r), spread)
        count = jnp.where(split, n_h, count)
    ok = scan.valid & (count >= 2) & spread
    return ReferenceLines(points=p, centres=p + off, normals=nrm, ok=ok, weights=w, extent=major)


_CYCLE = 6  # past poses remembered to stop association cycles (see plicp's loop)
_FAR = 1e6  # (m) stand-in position of reference beams without a line: never the nearest


def _point_table(lines: ReferenceLines, full, window: int):
    """(n + 2W,) reference points as complex numbers x + iy, padded by W each side (wrapped for
    full circles); beams without a line (and the padding of open scans) sit far away."""
    far = jnp.asarray(_FAR, lines.points.dtype)
    pts = jnp.where(lines.ok, jax.lax.complex(lines.points[:, 0], lines.points[:, 1]), jax.lax.complex(far, far))
    if window == 0:
        return pts
    pad = jnp.full((window,), jax.lax.complex(far, far))
    wrapped = jnp.concatenate([pts[-window:], pts, pts[:window]])
    return jnp.where(full, wrapped, jnp.concatenate([pad, pts, pad]))


class _Projection(eqx.Module):
    """Scan 2 moved by a pose, and where each point's bearing falls in scan 1."""

    q: Float[Array, "m 2"]  # moved points
    start: Int[Array, " m"]  # first candidate row of the padded point table
    near: Bool[Array, " m"]  # the bearing falls within the scan (± W beams)


def _project(x, p2, n: int, full, angle_min, inc, window: int) -> _Projection:
    """Move p2 by x = (t, θ); bearing index k = round((atan2(q_y, q_x) − θ_min)/Δθ) (wrapped)."""
    c, s = jnp.cos(x[2]), jnp.sin(x[2])
    q = jnp.stack([c * p2[:, 0] - s * p2[:, 1] + x[0], s * p2[:, 0] + c * p2[:, 1] + x[1]], axis=-1)
    period = 2.0 * math.pi / jnp.abs(inc)
    u = (_atan2(q[:, 1], q[:, 0]) - angle_min) / inc  # within 2e-6 rad: only the rounded index is kept
    u = u - period * jnp.round((u - 0.5 * (n - 1)) / period)
    k = jnp.round(u).astype(jnp.int32)
    k = jnp.where(full, jnp.mod(k, n), k)
    near = (k >= -window) & (k <= n - 1 + window)
    return _Projection(q=q, start=jnp.clip(k, 0, n - 1), near=near)


def _associate(pr: _Projection, points, n: int, full, window: int):
    """Projective association of the moved points: (beam j, squared distance, found).

    The candidates are one (2W+1)-slice of the complex point table per point: a single gather of
    2W+1 elements (one complex number carries both coordinates). The projection comes in
    computed (carried by the loop), so the fusion over the candidates does no trigonometry."""
    size = 2 * window + 1
    cand = points[pr.start[:, None] + jnp.arange(size, dtype=jnp.int32)[None, :]]  # one gather
    d = jax.lax.complex(pr.q[:, 0], pr.q[:, 1])[:, None] - cand
    d2 = jnp.real(d) ** 2 + jnp.imag(d) ** 2
    d2min = jnp.min(d2, axis=-1)
    a = jnp.min(jnp.where(d2 <= d2min[:, None], jnp.arange(size, dtype=jnp.int32), size), axis=-1)  # first nearest
    found = pr.near & (d2min < 0.25 * _FAR * _FAR)
    offset = pr.start + a - window
    j = jnp.where(full, jnp.mod(offset, n), jnp.clip(offset, 0, n - 1))
    return j, jnp.where(found, d2min, 0.0), found


def _z(x):
    return jnp.stack([x[0], x[1], jnp.cos(x[2]), jnp.sin(x[2]), jnp.ones_like(x[0])])


def _moment_residuals(x, args):
    L, x0, inv_sigma = args
    z = _z(x)
    r = L[0] * z[0] + L[1] * z[1] + L[2] * z[2] + L[3] * z[3] + L[4] * z[4]  # Lᵀz, no tiny dot
    if inv_sigma is None:
        return r
    d = jnp.concatenate([x[:2] - x0[:2], geometry.wrap_angle(x[2:] - x0[2:])])
    return jnp.concatenate([r, d * inv_sigma])


class _Association(eqx.Module):
    nrm: Float[Array, "m 2"]
    nc: Float[Array, " m"]
    r: Float[Array, " m"]
    inl: Bool[Array, " m"]
    j: Int[Array, " m"]
    d2: Float[Array, " m"]
    found: Bool[Array, " m"]
    count: Float[Array, ""]
    rms: Float[Array, ""]


def _associate_at(pr: _Projection, tau, v2, points, lines3, n1, full, cfg: PLICPConfig) -> _Association:
    q = pr.q
    j, d2, found = _associate(pr, points, n1, full, cfg.window)
    row = lines3[j]  # [n, n·c] of the chosen line: a 3-element gather
    nrm, nc = row[:, 0:2], row[:, 2]
    r = _dot(nrm, q) - nc
    maxd = cfg.max_correspondence_distance
    inl = v2 & found & (d2 <= maxd * maxd) & (jnp.abs(r) <= tau)
    m = jnp.sum(inl.astype(q.dtype))
    rms = jnp.sqrt(jnp.sum(jnp.where(inl, r * r, 0.0)) / jnp.maximum(m, 1.0))
    return _Association(nrm=nrm, nc=nc, r=r, inl=inl, j=j, d2=d2, found=found, count=m, rms=rms)


def _moment_factor(p2, a: _Association, w):
    """L with L Lᵀ = M = Σ w φ φᵀ (5×5), by an unrolled LDLᵀ (M is PSD, maybe singular)."""
    nx, ny = a.nrm[:, 0], a.nrm[:, 1]
    phi = [nx, ny, nx * p2[:, 0] + ny * p2[:, 1], ny * p2[:, 0] - nx * p2[:, 1], -a.nc]
    # the 15 distinct sums as reductions over the points (a (m, 5)ᵀ(m, 5) dot, batched under vmap,
    # took ~14 % of a URG-04LX match on XLA CPU)
    M = _gram(phi, w)
    L, d, _ = _ldl(M, 16 * jnp.finfo(M.dtype).eps)
    cols = []
    for j in range(5):
        s = jnp.sqrt(d[j])
        cols.append(jnp.stack([jnp.zeros_like(s) if i < j else (s if i == j else L[i][j] * s) for i in range(5)]))
    return jnp.stack(cols, axis=1)


def _truncation(c):
    """A unit Gaussian kept where |e| < c: P = P(|e| < c), κ' = P − 2 c φ(c) = E[e² 1[|e| < c]] and
    κ = κ'/P = Var(e | kept), with P and κ' floored at 1e-3 (a residual kept at c → 0 carries almost
    no information) and c capped at 40 (P = κ = 1 long before; c φ(c) stays finite for c = ∞)."""
    c = jnp.minimum(c, 40.0)
    P = jnp.maximum(jax.scipy.special.erf(c / math.sqrt(2.0)), 1e-3)
    kp = jnp.maximum(P - 2.0 * c * jnp.exp(-0.5 * c * c) / math.sqrt(2.0 * math.pi), 1e-3)
    return P, kp, kp / P


def _trim_factors(s2j, scale2, tau, steps: int = 4):
    """:func:`_truncation` of kept residuals cut at |r| ≤ τ (see :func:`_censi_covariance`) and σ_z²
    = ``scale2``(Σ κ_j s_j²), by fixed-point steps from the untruncated value."""
    sz2 = scale2(jnp.sum(s2j))
    for _ in range(steps):
        P, kp, kap = _truncation(tau / jnp.sqrt(jnp.maximum(sz2 * s2j, 1e-30)))
        sz2 = scale2(jnp.sum(s2j * kap))
    return kap, kp, P, sz2


def _relative_variance(z, range_noise):
    """v = (σ(z)/σ_abs)² of ``range_noise`` ``(σ_abs, σ_rel[, knee])``: 1 up to the knee, (σ_rel z/σ_abs)² beyond."""
    a = range_noise[1] / range_noise[0]
    knee = range_noise[2] if len(range_noise) == 3 else (1.0 / a if a > 0 else math.inf)
    return jnp.where(z <= knee, 1.0, (a * z) ** 2)


def _censi_covariance(
    x, scan1: LaserScan, scan2: LaserScan, lines: ReferenceLines, a: _Association, inv_prior, scale, floor_z2, null,
    max_variance, range_noise, tau,
):
    """Censi's closed-form covariance (GN form) and the information matrix H at pose x.

    Without a prior Σ = σ_z² H⁻¹ (Σ_k v_k B_k B_kᵀ) H⁻¹; with a prior of information Λ (data scaled
    by 1/s², s the inlier RMS), A = H/s² + Λ and Σ = A⁻¹ (σ_z² Σ_k v_k B_k B_kᵀ / s⁴ + Λ) A⁻¹. The
    relative variances v_k = (σ(r_k)/σ_abs)² of ``range_noise`` (1 without it) shape the noise of
    reading k; σ_z² = Σ r_j² / Σ_jk v_k g_jk² · m/(m − 3) is its scale at σ_abs.

    **Trimming**: the threshold |r| ≤ τ is common to residuals whose σ differ (σ_j holds the noise
    of residual j's reference line, which grows away from the line's centre, and with
    ``range_noise`` its readings' σ(r)), so it cuts residual j at c_j = τ/σ_j, σ_j² = σ_z² s_j², s_j² = Σ_k v_k g_jk². Kept residuals are
    then truncated Gaussians: with P_j = P(|e| < c_j) and κ'_j = P_j − 2 c_j φ(c_j), Stein's lemma
    gives ψ(e_j) = e_j 1[|e_j| < τ] ≈ κ'_j e_j plus an independent remainder of variance
    σ_j² (κ'_j − κ'_j²). Per kept residual (population sums estimated by 1/P_j): H = Σ κ_j J_j J_jᵀ
    and B_k = Σ_j κ_j J_j g_jk with κ_j = κ'_j/P_j, the current scan's own readings enter with
    κ_j² P_j v_j g_j², the remainders with s_j² (κ'_j − κ'_j²)/P_j, and σ_z² solves
    Σ r_j² = σ_z² Σ κ_j s_j² (E[e² | kept] = σ² κ), a few fixed-point steps. τ = ∞: no trim
    (κ = P = 1, no remainders: the plain sandwich with the noise shape).
    """
    dtype = x.dtype
    c, s = jnp.cos(x[2]), jnp.sin(x[2])
    z2, u2x, u2y, _ = _beams(scan2)
    n1 = scan1.ranges.shape[0]
    h = lines.weights.shape[1] // 2
    full = _full_circle(n1, scan1.angle_increment)
    dphi, dcn = _line_jacobians(scan1, lines, full)
    if range_noise is None:  # one noise level for every reading
        v1 = v2 = 1.0
        vw = [1.0] * (2 * h + 1)
    else:
        v1 = _relative_variance(jnp.where(scan1.valid, scan1.ranges, 0.0).astype(dtype), range_noise)
        v2 = _relative_variance(z2, range_noise)
        vpad = _padded(v1, full, h)
        vw = [vpad[k : k + n1] for k in range(2 * h + 1)]  # v of each line's beams, by window column

    def total(f):  # Σ_k f(v_k, ∂φ_k, n·∂c_k) over the window columns
        return functools.reduce(jnp.add, [f(v, p, q) for v, p, q in zip(vw, dphi, dcn)])

    # per reference beam [c, Σ_k v ∂φ², Σ_k v ∂φ n·∂c, Σ_k v (n·∂c)²], gathered once per point
    per_line = jnp.stack(
        [lines.centres[:, 0], lines.centres[:, 1],
         total(lambda v, p, q: v * p * p), total(lambda v, p, q: v * p * q), total(lambda v, p, q: v * q * q)], axis=-1,
    )  # fmt: skip
    row = per_line[a.j]
    p2 = jnp.stack([z2 * u2x, z2 * u2y], axis=-1)
    q = jnp.stack([c * p2[:, 0] - s * p2[:, 1] + x[0], s * p2[:, 0] + c * p2[:, 1] + x[1]], axis=-1)
    dq = jnp.stack([-s * p2[:, 0] - c * p2[:, 1], c * p2[:, 0] - s * p2[:, 1]], axis=-1)
    J = jnp.concatenate([a.nrm, _dot(a.nrm, dq)[:, None]], axis=-1)
    w = a.inl.astype(dtype)
    m = jnp.sum(w)
    J = J * w[:, None]
    # ∂r/∂z_k of the reference beams of the line: −(t·(q − c)) ∂φ/∂z_k − n·∂c/∂z_k
    tng = jnp.stack([-a.nrm[:, 1], a.nrm[:, 0]], axis=-1)
    alpha = _dot(tng, q - row[:, 0:2]) * w
    # Σ_k g1_jk² with g1_jk = α_j ∂φ_k − w_j n·∂c_k (the reference beams of residual j's line)
    g1sq = alpha * alpha * row[:, 2] - 2.0 * alpha * w * row[:, 3] + w * w * row[:, 4]
    g2 = _dot(a.nrm, jnp.stack([c * u2x - s * u2y, s * u2x + c * u2y], axis=-1)) * w
    rw = a.r * w
    rnorm = jnp.sum(rw * rw) * m / jnp.maximum(m - 3.0, 1.0)

    def scale2(gnorm):  # σ_z² = Σ r_j² / (the residuals' summed relative variances) · m/(m − 3)
        return rnorm / jnp.maximum(gnorm, 1e-12)

    s2j = g1sq + v2 * g2 * g2
    kap, kp, Pj, sigma2 = _trim_factors(s2j, scale2, tau)
    H = _gram([J[:, i] for i in range(3)], kap)
    # B_l = Σ_j J_jᵀ g_jl over the residuals whose line uses beam l: sum J α and J per line first
    # (one segment sum), then spread them over the line's beams (static pads of its window columns)
    Jk = J * kap[:, None]
    PQ = jax.ops.segment_sum(jnp.concatenate([Jk * alpha[:, None], Jk * w[:, None]], axis=-1), a.j, num_segments=n1)
    (PQ,) = fusion_barrier(PQ.T)  # (6, n1): contiguous rows

    def spread(c):  # component c of B1: column k of line i goes to beam i + k − h
        # entry i + k of an (n1 + 2h) accumulator, whose h entries beyond each end wrap around on
        # full circles and fall off open scans (static zero pads: one pass, no slices of slices)
        acc = functools.reduce(jnp.add, [
            jnp.pad(PQ[c] * dphi[k] - PQ[3 + c] * dcn[k], (k, 2 * h - k)) for k in range(2 * h + 1)
        ])  # fmt: skip
        wrap = jnp.pad(acc[n1 + h :], (0, n1 - h)) + jnp.pad(acc[:h], (n1 - h, 0))
        return acc[h : h + n1] + jnp.where(full, wrap, 0.0)

    B1 = fusion_barrier(*(spread(c) for c in range(3)))
    B2 = [J[:, i] * g2 for i in range(3)]
    # the trimmed residuals' linear parts, then their remainders
    mid = _gram(B1, v1) + _gram(B2, v2 * kap * kap * Pj) + _gram([J[:, i] for i in range(3)], s2j * (kp - kp * kp) / Pj)
    # Noise in the reference normals adds spurious information E[δφ²] j_t j_tᵀ along each line's
    # tangent (j_t = ∂J/∂φ); remove its expectation so that a direction the scene does not
    # constrain (a corridor's axis) keeps no information: H_c = H − Σ σ_φ² j_t j_tᵀ, PSD-clipped.
    sig_z2 = jnp.maximum(sigma2, floor_z2)
    jt = jnp.concatenate([tng, _dot(tng, dq)[:, None]], axis=-1) * w[:, None]
    # σ_φ² = σ_z² Σ_k v_k ∂φ_k² of each line (≈ σ_z²/extent of its TLS fit when v = 1)
    var_phi = sig_z2 * row[:, 2]
    Hc = H - _gram([jt[:, i] for i in range(3)], var_phi * kap)
    lam_c, V_c = jnp.linalg.eigh(Hc)
    Hc = (V_c * jnp.maximum(lam_c, 0.0)[None, :]) @ V_c.T
    # a flagged unobservable direction d (zero vector otherwise) keeps no information at all
    dn = null / jnp.maximum(jnp.linalg.norm(null), 1e-30)
    Pn = jnp.eye(3, dtype=dtype) - dn[:, None] * dn[None, :]
    Hc = Pn @ Hc @ Pn
    sigma2 = sig_z2
    mid = Pn @ mid @ Pn
    if inv_prior is None:
        A, mid_total = Hc, sigma2 * mid
    else:
        s2 = scale * scale
        prior = jnp.diag(inv_prior * inv_prior)
        A = Hc / s2 + prior
        mid_total = sigma2 * mid / (s2 * s2) + prior
    lam, V = jnp.linalg.eigh(A)
    # an eigenvalue within rounding of 0 (a projected-out null direction comes back as ~eps·λ_max)
    # is no information: inverting it gave float32 covariances with negative variances
    keep = lam > max(1e-9, 32 * float(jnp.finfo(dtype).eps)) * jnp.maximum(lam[-1], jnp.finfo(dtype).tiny)
    Ainv = (V * jnp.where(keep, 1.0 / jnp.where(keep, lam, 1.0), 0.0)[None, :]) @ V.T
    # directions without information: a huge (finite) variance
    unknown = (V * jnp.where(keep, 0.0, max_variance)[None, :]) @ V.T
    cov = Ainv @ mid_total @ Ainv
    return 0.5 * (cov + cov.T) + unknown, Hc, J


def plicp(
    scan1: LaserScan,
    scan2: LaserScan,
    *,
    init: geometry.SE2 | None = None,
    config: PLICPConfig | None = None,
) -> RegistrationResult2D:
    """Register scan 2 to scan 1 by point-to-line ICP: ``T = T_1_2`` with p1 = T @ p2.

    A pure JAX function of static shapes: ``jax.jit`` it, ``jax.vmap`` it over stacked scans (the
    scans of one batch share their beam counts, not their geometry). See the module docstring for
    the association, the outlier rule, the pose step and the covariance.

    Args:
        scan1: the reference scan (N1 beams, laser frame 1).
        scan2: the scan to move (N2 beams, laser frame 2).
        init: initial guess of ``T_1_2`` (e.g. from odometry); identity when ``None``.
        config: options (:class:`PLICPConfig`); the defaults suit 0.25°–1° indoor scanners.

    Returns:
        :class:`RegistrationResult2D`: ``T``; ``fitness`` (inliers / valid points of scan 2);
        ``inlier_rmse`` (m, point-to-line); ``covariance`` of (x, y, θ); ``hausdorff`` (the largest
        distance of a paired scan-2 point to its nearest reference point in the search window, m,
        an upper bound of the directional Hausdorff distance over the overlapping part); ``result``
        (``success``, ``max_steps``, ``degenerate``, ``empty_input`` — fewer than
        ``min_correspondences`` valid points in a scan — or ``no_overlap`` — fewer inliers than
        that); ``steps`` (re-association rounds). On ``empty_input``/``no_overlap`` ``T`` is
        ``init`` and the covariance has an infinite diagonal; nothing is ever NaN.

    Raises:
        InputError: not LaserScans, batched scans (vmap instead), ``init`` not an SE2, or a
            reference scan with no more beams than a line window's half-width.

    Example:
        >>> res = plicp(scan_a, scan_b, init=geometry.se2(0.1, 0.0, 0.0))   # doctest: +SKIP
        >>> res.T.translation(), res.fitness, RESULTS.name(res.result)      # doctest: +SKIP
    """
    cfg = _check_config(config)
    if not isinstance(scan1, LaserScan) or not isinstance(scan2, LaserScan):
        raise InputError("scan1/scan2: expected jfusion LaserScan objects")
    if scan1.ranges.ndim != 1 or scan2.ranges.ndim != 1:
        raise InputError(
            f"scan1/scan2: expected single scans, got ranges of shape {scan1.ranges.shape} and "
            f"{scan2.ranges.shape}; jax.vmap plicp over batches (or use plicp_batch)"
        )
    if init is not None and not isinstance(init, geometry.SE2):
        raise InputError(f"init: expected a jaxlie SE2 (T_1_2), got {type(init).__name__}")
    _check_beams(scan1, cfg)
    dtype = jnp.result_type(scan1.ranges.dtype, scan2.ranges.dtype)
    x0 = jnp.zeros(3, dtype) if init is None else geometry.se2_xytheta(init).astype(dtype)
    pair, state0 = _setup(scan1, scan2, x0, cfg)
    state = jax.lax.while_loop(lambda st: ~_finished(st, cfg), lambda st: _round(pair, st, cfg), state0)
    return _finish(scan1, scan2, pair, state, cfg)


def plicp_batch(
    scans1: LaserScan,
    scans2: LaserScan,
    *,
    init=None,
    config: PLICPConfig | None = None,
    lanes: int | None = None,
) -> RegistrationResult2D:
    """:func:`plicp` of B scan pairs, ``lanes`` matches at a time, each lane taking the next pair as
    soon as its match has converged.

    ``jax.vmap(plicp)`` runs every pair for as many rounds as the slowest pair of the batch needs
    (a vmapped ``while`` loop); here the rounds of ``lanes`` pairs are vmapped and a lane whose
    match has finished is refilled with the next pair, so the batch costs about Σ rounds / lanes
    vmapped rounds instead of max rounds. Each pair gets exactly the rounds and results of
    :func:`plicp` (its setup and its final association, degeneracy test and covariance are vmapped
    over the whole batch). On 200 URG-04LX pairs the rounds are 7.7 per pair on average, 11.7 for
    the slowest of 8 and up to 28 for the slowest of the batch.

    Args:
        scans1: reference scans, a :class:`LaserScan` with (B, N1) ranges.
        scans2: moving scans, (B, N2) ranges.
        init: (B, 3) initial guesses (x, y, θ) of ``T_1_2``, a batched SE2, or ``None`` (identity).
        config: :class:`PLICPConfig` shared by every pair.
        lanes: matches run at once; default 8 on a CPU (a vmapped round of 8 costs little more
            than a round of one), the whole batch elsewhere (accelerators want wide vmaps).

    Returns:
        :class:`RegistrationResult2D` with a leading batch axis B.

    Raises:
        InputError: not LaserScans, unbatched or empty batches, a bad ``init`` or ``lanes``, or
            reference scans with no more beams than a line window's half-width.
    """
    cfg = _check_config(config)
    if not isinstance(scans1, LaserScan) or not isinstance(scans2, LaserScan):
        raise InputError("scans1/scans2: expected batched jfusion LaserScan objects")
    if scans1.ranges.ndim != 2 or scans2.ranges.ndim != 2 or scans1.ranges.shape[0] != scans2.ranges.shape[0]:
        raise InputError(
            f"scans1/scans2: expected batches of scans with (B, N) ranges and one B, got {scans1.ranges.shape} and "
            f"{scans2.ranges.shape}"
        )
    b = scans1.ranges.shape[0]
    if b == 0:
        raise InputError("scans1/scans2: the batch is empty")
    _check_beams(scans1, cfg)
    dtype = jnp.result_type(scans1.ranges.dtype, scans2.ranges.dtype)
    if init is None:
        x0 = jnp.zeros((b, 3), dtype)
    else:
        x0 = geometry.se2_xytheta(init) if isinstance(init, geometry.SE2) else jnp.asarray(init)
        if tuple(x0.shape) != (b, 3):
            raise InputError(f"init: expected ({b}, 3) (x, y, θ) rows or a batched SE2, got shape {tuple(x0.shape)}")
        x0 = x0.astype(dtype)
    if lanes is None:
        lanes = 8 if jax.default_backend() == "cpu" else b
    if not (isinstance(lanes, int) and lanes >= 1):
        raise InputError(f"lanes: must be a positive int, got {lanes!r}")
    lanes = min(lanes, b)
    # a whole number of lane groups (the last pair repeated, its copies dropped): lax.map would
    # vmap a remainder group separately, a second copy of setup and finish (compile 11.7 -> 22.3 s
    # for 299 SICK pairs instead of 296)
    pad = -b % lanes
    if pad:
        scans1, scans2, x0 = jax.tree.map(lambda v: jnp.concatenate([v, jnp.repeat(v[-1:], pad, axis=0)]), (scans1, scans2, x0))
    out = _refill(scans1, scans2, x0, cfg, lanes, b)
    return jax.tree.map(lambda v: v[:b], out) if pad else out


@eqx.filter_jit
def _refill(scans1: LaserScan, scans2: LaserScan, x0, cfg: PLICPConfig, lanes: int, b: int) -> RegistrationResult2D:
    """The first b of the pairs (a whole number of ``lanes`` groups, the rest padding)."""
    # setup and finish in vmapped groups of ``lanes`` too: vmapped over a whole batch their window
    # tables fall out of cache (2x slower per pair for 200 URG-04LX pairs)
    pairs, states0 = jax.lax.map(lambda a: _setup(*a, cfg), (scans1, scans2, x0), batch_size=lanes)

    def take(tree, idx):
        return jax.tree.map(lambda v: v[idx], tree)

    def where(mask, new, old):
        return jax.tree.map(lambda n, o: jnp.where(mask.reshape(mask.shape + (1,) * (n.ndim - 1)), n, o), new, old)

    finished = jax.vmap(lambda st: _finished(st, cfg))
    one_round = jax.vmap(lambda p, st: _round(p, st, cfg))

    def body(carry):
        lane, state, nxt, out = carry  # lane: the pair each lane holds (b: none left)
        live = lane < b
        idx = jnp.minimum(lane, b - 1)
        # a pair loaded already finished (an empty scan) is written out without a round, as in plicp
        state = where(live & ~finished(state), one_round(take(pairs, idx), state), state)
        fin = live & finished(state)
        out = jax.tree.map(lambda o, v: o.at[jnp.where(fin, lane, b)].set(v, mode="drop"), out, state)
        nxt_lane = nxt + jnp.cumsum(fin, dtype=jnp.int32) - 1  # finished lanes take the next pairs in order
        lane = jnp.where(fin, jnp.minimum(nxt_lane, b), lane)
        state = where(fin, take(states0, jnp.minimum(lane, b - 1)), state)
        return lane, state, nxt + jnp.sum(fin, dtype=jnp.int32), out

    lane0 = jnp.arange(lanes, dtype=jnp.int32)
    carry0 = (lane0, take(states0, lane0), jnp.asarray(lanes, jnp.int32), states0)
    _, _, _, out = jax.lax.while_loop(lambda c: jnp.any(c[0] < b), body, carry0)
    return jax.lax.map(lambda a: _finish(*a, cfg), (scans1, scans2, pairs, out), batch_size=lanes)


def _check_config(config) -> PLICPConfig:
    cfg = PLICPConfig() if config is None else config
    if not isinstance(cfg, PLICPConfig):
        raise InputError(f"config: expected a PLICPConfig, got {type(cfg).__name__}")
    return cfg


def _check_beams(scan1: LaserScan, cfg: PLICPConfig) -> None:
    """The line windows (``normal_window``, ``degeneracy_window`` beams each side) must fit."""
    n1, h = scan1.ranges.shape[-1], max(cfg.normal_window, cfg.degeneracy_window)
    if n1 <= h:
        raise InputError(
            f"scan1: {n1} beams, too few for line windows of {h} beams each side (normal_window "
            f"{cfg.normal_window}, degeneracy_window {cfg.degeneracy_window}): lower them or use a denser scan"
        )


class _Pair(eqx.Module):
    """What the rounds of one match read: the reference lines and the scan-2 points."""

    lines: ReferenceLines
    full: Bool[Array, ""]
    points: Array  # (n1 + 2W,) complex reference points (:func:`_point_table`)
    lines3: Float[Array, "n1 3"]  # [n, n·c] per reference beam
    p2: Float[Array, "m 2"]
    v2: Bool[Array, " m"]
    x0: Float[Array, "3"]
    angle_min: Float[Array, ""]
    angle_increment: Float[Array, ""]
    empty: Bool[Array, ""]


class _State(eqx.Module):
    """The loop state of one match: pose, its projection, threshold, recent poses, round, done."""

    x: Float[Array, "3"]
    pr: _Projection
    tau: Float[Array, ""]
    seen: Float[Array, "c 3"]
    it: Int[Array, ""]
    done: Bool[Array, ""]


def _inv_prior(cfg: PLICPConfig, dtype):
    if cfg.prior_sigma is None:
        return None
    st, sr = cfg.prior_sigma
    return jnp.asarray([1.0 / st, 1.0 / st, 1.0 / sr], dtype)


def _setup(scan1: LaserScan, scan2: LaserScan, x0, cfg: PLICPConfig) -> tuple[_Pair, _State]:
    """Reference lines, point table and the state before the first round (x0 projected)."""
    dtype = x0.dtype
    n1 = scan1.ranges.shape[0]
    lines = jax.lax.stop_gradient(reference_lines(scan1, normal_window=cfg.normal_window, split_corners=cfg.split_corners))
    full = _full_circle(n1, scan1.angle_increment)
    p2 = jax.lax.stop_gradient(scan2.points().astype(dtype))
    n_valid2 = jnp.sum(scan2.valid.astype(dtype))
    pair = _Pair(
        lines=lines,
        full=full,
        points=_point_table(lines, full, cfg.window),
        lines3=jnp.concatenate([lines.normals, _dot(lines.normals, lines.centres)[:, None]], axis=-1),
        p2=p2,
        v2=scan2.valid,
        x0=x0,
        angle_min=scan1.angle_min,
        angle_increment=scan1.angle_increment,
        empty=(jnp.sum(lines.ok) < cfg.min_correspondences) | (n_valid2 < cfg.min_correspondences),
    )
    state = _State(
        x=x0, pr=_project_pair(pair, x0, cfg), tau=jnp.asarray(cfg.max_correspondence_distance, dtype),
        seen=jnp.broadcast_to(x0, (_CYCLE, 3)), it=jnp.asarray(0, jnp.int32), done=pair.empty,
    )
    return pair, state


def _project_pair(pair: _Pair, x, cfg: PLICPConfig) -> _Projection:
    n1 = pair.lines3.shape[0]
    return _project(x, pair.p2, n1, pair.full, pair.angle_min, pair.angle_increment, cfg.window)


def _assoc_pair(pair: _Pair, pr: _Projection, tau, cfg: PLICPConfig) -> _Association:
    return _associate_at(pr, tau, pair.v2, pair.points, pair.lines3, pair.lines3.shape[0], pair.full, cfg)


def _finished(state: _State, cfg: PLICPConfig) -> Bool[Array, ""]:
    return (state.it >= cfg.max_iterations) | state.done


def _round(pair: _Pair, state: _State, cfg: PLICPConfig) -> _State:
    """One re-association round: associate at the carried projection, solve the pose, project it."""
    dtype = state.x.dtype
    x = state.x
    a = jax.lax.stop_gradient(_assoc_pair(pair, state.pr, state.tau, cfg))
    sigma = jnp.maximum(a.rms, cfg.min_threshold / 3.0)
    w = a.inl.astype(dtype)
    if cfg.loss is not None:
        w = w * cfg.loss.weight(a.r / sigma)
    L = _moment_factor(pair.p2, a, w) / sigma
    sol = optx.least_squares(
        _moment_residuals, cfg.solver, x, args=(L, pair.x0, _inv_prior(cfg, dtype)), max_steps=cfg.max_solver_steps,
        throw=False,
    )
    ok = (a.count >= cfg.min_correspondences) & jnp.all(jnp.isfinite(sol.value))
    x_new = jnp.where(ok, sol.value, x)
    x_new = x_new.at[2].set(geometry.wrap_angle(x_new[2]))
    tau_new = jnp.clip(3.0 * a.rms, cfg.min_threshold, cfg.max_correspondence_distance).astype(dtype)
    # converged when the pose is back (within tolerance) at this one or one of the _CYCLE before it:
    # ties between neighbouring reference lines can make the association cycle for ever
    d = jnp.abs(x_new[None, :] - state.seen)
    d = jnp.maximum(jnp.max(d[:, :2], axis=1), jnp.abs(geometry.wrap_angle(d[:, 2])))
    small = jnp.min(d) < cfg.tolerance
    seen = jnp.concatenate([x_new[None, :], state.seen[:-1]], axis=0)
    # the next projection is computed here, so that it enters the next association as data
    return _State(x=x_new, pr=_project_pair(pair, x_new, cfg), tau=tau_new, seen=seen, it=state.it + 1, done=small | ~ok)


def _finish(scan1: LaserScan, scan2: LaserScan, pair: _Pair, state: _State, cfg: PLICPConfig) -> RegistrationResult2D:
    """Final association, degeneracy test, remapping, covariance and result code of a match."""
    dtype = state.x.dtype
    x0, p2 = pair.x0, pair.p2
    x = jax.lax.stop_gradient(state.x)
    a = _assoc_pair(pair, jax.lax.stop_gradient(state.pr), state.tau, cfg)
    m = a.count
    fail = pair.empty | (m < cfg.min_correspondences)
    sig_min = cfg.min_threshold / 3.0
    # degeneracy: information of the scene's structure, judged with wide-window normals (noise in
    # short-window normals fakes information along a corridor's axis)
    rad2 = jnp.sum(jnp.where(a.inl, _dot(p2, p2), 0.0)) / jnp.maximum(m, 1.0)
    S = jnp.asarray([1.0, 1.0, 0.0], dtype) + jnp.asarray([0.0, 0.0, 1.0], dtype) * jnp.sqrt(jnp.maximum(rad2, 1e-6))
    wide3 = _wide_normals(scan1, pair.full, cfg.degeneracy_window)[a.j]
    nw = jnp.where(a.inl[:, None], wide3, 0.0)
    c_, s_ = jnp.cos(x[2]), jnp.sin(x[2])
    dq = jnp.stack([-s_ * p2[:, 0] - c_ * p2[:, 1], c_ * p2[:, 0] - s_ * p2[:, 1]], axis=-1)
    Jw = jnp.concatenate([nw, _dot(nw, dq)[:, None]], axis=-1) / S[None, :]
    lam_s, V_s = jnp.linalg.eigh(_gram([Jw[:, i] for i in range(3)]))
    degenerate = lam_s[0] < cfg.degeneracy_ratio * jnp.maximum(lam_s[-1], jnp.finfo(dtype).tiny)
    null = jnp.where(degenerate, V_s[:, 0], 0.0)
    # solution remapping (Zhang, Kaess & Singh, ICRA 2016): along the flagged direction the scene
    # holds no information, so the pose keeps the guess's value there (a prediction such as wheel
    # odometry) instead of wherever noise in the short-window normals let the solve slide
    if cfg.remap_degenerate:
        dx0 = (x0 - x).at[2].set(geometry.wrap_angle(x0[2] - x[2]))
        x = x + (null / S) * jnp.sum(null * S * dx0)
        x = x.at[2].set(geometry.wrap_angle(x[2]))
    cov, H, _ = _censi_covariance(
        x, scan1, scan2, pair.lines, a, _inv_prior(cfg, dtype), jnp.maximum(a.rms, sig_min), sig_min * sig_min, null / S,
        cfg.max_variance, cfg.range_noise, state.tau,
    )
    eye = jnp.eye(3, dtype=dtype)
    cov = jnp.where(fail, jnp.where(eye > 0, jnp.inf, 0.0), cov)
    x = jnp.where(fail, x0, x)
    done = state.done
    result = RESULTS.where(
        pair.empty,
        RESULTS.empty_input,
        RESULTS.where(
            fail,
            RESULTS.no_overlap,
            RESULTS.where(degenerate, RESULTS.degenerate, RESULTS.where(done, RESULTS.success, RESULTS.max_steps)),
        ),
    )
    paired = pair.v2 & a.found
    hd = jnp.sqrt(jnp.max(jnp.where(paired, a.d2, 0.0)))
    n_valid2 = jnp.sum(pair.v2.astype(dtype))
    return RegistrationResult2D(
        T=geometry.se2(x[0], x[1], x[2]),
        fitness=jnp.where(fail, 0.0, m / jnp.maximum(n_valid2, 1.0)).astype(dtype),
        inlier_rmse=jnp.where(fail, 0.0, a.rms).astype(dtype),
        covariance=cov,
        hausdorff=jnp.where(pair.empty, jnp.inf, hd).astype(dtype),
        converged=done & ~fail,
        result=result,
        steps=state.it,
    )
