"""Colour-constrained ICP in 3D (System 2, item 5): Euclidean closest points, YIQ colour rejection
with Z. Zhang's adaptive threshold, the pose step as an optimistix least-squares problem.

One iteration at the pose T (``T_target_source``), for every valid source point p with x = T p:

1. **Correspondence** (under ``stop_gradient``): among the K Euclidean nearest target points of x
   within ``max_distance`` (the candidate list, see below) take the closest one,
   j* = argmin_j ‖x − q_j‖² (``use_color=False``: the paper's pure Euclidean rule). With
   ``use_color`` the K Euclidean neighbours are ranked by ‖x − q_j‖² + κ² d_c(p, q_j)², κ =
   ``color_scale`` (m per unit of colour distance), so that of the geometrically close points the
   one whose colour agrees wins (Johnson & Kang's colour ICP restricted to the Euclidean
   neighbourhood); this is what lets colour pull the pose *along* a flat wall, where the closest
   point alone gives no tangential residual.
2. **Rejection** (Z. Zhang's statistics): with the colour distance
   d_c = sqrt(λ1 ΔY² + λ2 ΔI² + λ3 ΔQ²), λ = ``color_weights`` = (0.1, 1, 1), a pair survives when
   d_c ≤ μ_c + k σ_c (mean and standard deviation over the current pairs, k = ``k_sigma``), and,
   with ``distance_k_sigma`` = k_d, when ‖x − q‖ ≤ max(μ_d + k_d σ_d, ``min_distance``).
3. **Pose step**: the robust (IRLS) weighted cost Σ w_i ρ_i with e_i = Δ(x_i − c) − (q_i − c),
   ρ_i = ‖e_i‖² (point-to-point, the paper's) or, by default, ρ_i = (1 − β)(n_iᵀe_i)² + β‖e_i‖²
   (point-to-plane with a small point-to-point share β = ``tangential_weight``: plane precision
   across surfaces, while the colour-ranked pairs still pull along them), n_i the target's normal
   near x_i (closed-form smallest principal axis of its K candidates), c the pairs' centroid,
   Δ = exp(δ) ∈ SE(3), δ ∈ R⁶ the jaxlie tangent (translation, rotation). The cost is exactly
   zᵀ M z with z = (vec R_Δ, t_Δ, 1) and a 13 × 13 moment matrix M, so optimistix Gauss–Newton
   minimises the 13-vector residual Lᵀ z(δ), L Lᵀ = M: independent of the number of points. Each
   pair's cost is a quadratic yᵀ P y + 2 vᵀ y + s in its moved, centred point y = Δ(x − c), with
   b = q − c: P = w[(1 − β) n nᵀ + β I], v = −P b, s = bᵀ P b; so M is one (10 × n)(n × 10)
   product of the coefficients (P, v, s) with the monomials (a_j a_l, a_j, 1) of a = x − c.
   Then T ← (c) Δ (−c) T. With ``color_gradient_weight`` γ > 0 the cost gains
   γ Σ_ch λ_ch (c̄_ch + g_chᵀ(x − μ) − c_ch(p))² (colour gradient g fitted on the target's tangent
   plane over the candidates, Park et al. 2017), linear in x, so it adds to P, v and s.

Weights w = ρ′(‖e‖²/σ̂²) of the robust ``loss`` (in units of the inlier σ̂, the RMS of the current
pairs' distances). Iteration stops when the step is below the tolerances.

**Nearest neighbours** (measured, see ``jfusion bench color_icp`` and the module
``jfusion._bench._color_icp``): a scipy ``cKDTree`` query outside ``jit`` (through
``jax.pure_callback``, so the whole solve stays one jitted, vmappable function) builds a Verlet
candidate list: the K nearest targets of every source point within 1.5 ``max_distance``, their
coordinates, colours, colour distances and PCA normal gathered once. The iterations then only
re-rank those K candidates (streaming, no random access); the list is rebuilt when a bound on the
largest source-point displacement since the build exceeds half the mean K-th neighbour distance.
Closest points within that distance of the list's centre are exactly the Euclidean closest
points. Both clouds are first put in a spatially coherent order (points grouped by cells of side
``max_distance``; sums over pairs do not depend on the order) and the tree uses sliding-midpoint
splits (``balanced_tree=False``): measured at 200k points, a K = 8 query 2× faster than on the
random order with a median-split tree. Under ``vmap`` the loop runs pair after pair
(``jax.custom_batching.sequential_vmap``, a ``lax.map``; the final differentiable solve is
vmapped as usual): a vmapped loop ran every pair in lockstep until the slowest had finished, on
batched gathers, and took 1.5–2× longer per pair (8 pairs × 10k points). (An in-jit sorted
grid with a fixed neighbour window was not built: it would need 27 cells × window candidates per
point per build, several times the K = 8 list's gathers.)

**Differentiability**: after the loop, the pairs and weights are frozen (``stop_gradient``) and one
optimistix Gauss–Newton solve on the full per-pair residuals, started at the loop's pose, gives the
returned pose; its implicit adjoint makes ``T`` (and ``rmse``) differentiable with respect to the
point coordinates. The derivative with respect to ``init`` is the exact local one, zero: for fixed
pairs the minimiser does not depend on the starting point.

Based on: the corridor colour-model report (seeds/lrf-omnicam-corridor-color-model.txt,
§VI.L, eq. 7); Z. Zhang, "Iterative point matching for registration of free-form curves and
surfaces", IJCV 13(2), 1994 (adaptive thresholds from the mean and deviation of pair distances);
A. Johnson and S. B. Kang, "Registration and integration of textured 3-D data", 1997 (colour ICP);
J. Park, Q.-Y. Zhou and V. Koltun, "Colored point cloud registration revisited", ICCV 2017;
P. Besl and N. McKay, 1992 (ICP); Y. Chen and G. Medioni, 1992 (point-to-plane).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from .._smallops import dot as _dot
from ..color import yiq_distance
from ..errors import InputError, ShapeError, check_array
from ..geometry import SE3
from ..losses import AbstractLoss, HuberLoss
from ._result import RESULTS

__all__ = ["ColorICPConfig", "ColorICPResult", "color_icp", "knn_candidates"]


class ColorICPConfig(eqx.Module):
    """Options of :func:`color_icp` (all static; keyword-only).

    Attributes:
        use_color: rank the Euclidean neighbours by colour too and reject pairs by colour
            (``False``: plain geometric ICP with the same machinery).
        color_weights: λ of the YIQ distance d_c = sqrt(Σ λ_k Δ_k²).
        k_sigma: k of the colour rejection d_c ≤ μ_c + k σ_c (Zhang's rule).
        color_scale: κ (m per unit of d_c) of the neighbour ranking ‖Δx‖² + κ² d_c².
        min_color_threshold: floor of the colour threshold (a perfectly matching cloud has σ_c = 0).
        max_distance: pairs farther than this (m) are never formed.
        distance_k_sigma: k_d of the adaptive distance rule ‖Δx‖ ≤ max(μ_d + k_d σ_d, min_distance);
            ``None`` turns it off.
        min_distance: floor (m) of the adaptive distance threshold (about the noise level).
        point_to_plane: minimise (1 − β)(nᵀe)² + β‖e‖² instead of ‖e‖² (target normals n from PCA
            of K target neighbours): point-to-plane precision across surfaces, while the small
            point-to-point share β keeps the colour-ranked pairs' pull along them.
        tangential_weight: β ∈ [0, 1] above (β = 0: pure point-to-plane, colour then acts only
            through the choice and rejection of pairs).
        color_gradient_weight: γ (m² per unit² of colour) of an extra continuous colour term
            γ Σ_ch λ_ch (c̄_ch + g_chᵀ(x − μ) − c_ch(p))², g_ch the colour gradient fitted on the
            target's tangent plane over the K candidates (Park et al. 2017's idea, in YIQ with λ):
            a sub-sample-spacing pull along surfaces that the discrete colour ranking lacks when
            neighbouring samples differ less in colour than the noise (dense clouds: 0.03 took the
            bench's 10k–200k corridors from 1–50 mm to ≤ 1 mm; on sparse 1.5k-point clouds it
            hurt, so it is off by default); 0 turns it off. The fitted
            gradients are constants for differentiation (exact gradients need γ = 0).
        n_candidates: K, the size of the Verlet candidate list of each source point.
        max_iterations: ICP iterations (pose updates) at most.
        translation_tolerance: stop when the step moves the pairs' centroid less than this (m) …
        rotation_tolerance: … and rotates less than this (rad).
        solver_steps: optimistix Gauss–Newton steps per ICP iteration.
        min_correspondences: fewer surviving pairs than this is a failure (``no_overlap``).
        degeneracy_ratio: λ_min/λ_max of the (length-normalised) 6 × 6 information below which the
            result is flagged ``degenerate``.
        loss: robust loss in units of the inlier σ̂ (``None``: plain least squares).
    """

    use_color: bool = eqx.field(static=True, kw_only=True, default=True)
    color_weights: tuple[float, float, float] = eqx.field(static=True, kw_only=True, default=(0.1, 1.0, 1.0))
    k_sigma: float = eqx.field(static=True, kw_only=True, default=2.0)
    color_scale: float = eqx.field(static=True, kw_only=True, default=1.0)
    min_color_threshold: float = eqx.field(static=True, kw_only=True, default=1e-3)
    max_distance: float = eqx.field(static=True, kw_only=True, default=0.1)
    distance_k_sigma: float | None = eqx.field(static=True, kw_only=True, default=3.0)
    min_distance: float = eqx.field(static=True, kw_only=True, default=0.01)
    point_to_plane: bool = eqx.field(static=True, kw_only=True, default=True)
    tangential_weight: float = eqx.field(static=True, kw_only=True, default=0.05)
    color_gradient_weight: float = eqx.field(static=True, kw_only=True, default=0.0)
    n_candidates: int = eqx.field(static=True, kw_only=True, default=8)
    max_iterations: int = eqx.field(static=True, kw_only=True, default=60)
    translation_tolerance: float = eqx.field(static=True, kw_only=True, default=1e-5)
    rotation_tolerance: float = eqx.field(static=True, kw_only=True, default=1e-5)
    solver_steps: int = eqx.field(static=True, kw_only=True, default=3)
    min_correspondences: int = eqx.field(static=True, kw_only=True, default=6)
    degeneracy_ratio: float = eqx.field(static=True, kw_only=True, default=1e-6)
    loss: AbstractLoss | None = eqx.field(kw_only=True, default=HuberLoss(delta=1.345))

    def __check_init__(self):
        if len(self.color_weights) != 3 or not all(w >= 0 for w in self.color_weights):
            raise InputError(f"color_weights: need three non-negative weights, got {self.color_weights}")
        if not self.max_distance > 0:
            raise InputError(f"max_distance: must be > 0, got {self.max_distance}")
        if not 0 < self.min_distance <= self.max_distance:
            raise InputError(f"min_distance: must lie in (0, max_distance], got {self.min_distance}")
        if not self.k_sigma >= 0 or (self.distance_k_sigma is not None and not self.distance_k_sigma >= 0):
            raise InputError("k_sigma/distance_k_sigma: must be >= 0")
        if not self.color_scale >= 0 or not self.min_color_threshold >= 0:
            raise InputError("color_scale/min_color_threshold: must be >= 0")
        if not 0.0 <= self.tangential_weight <= 1.0:
            raise InputError(f"tangential_weight: must lie in [0, 1], got {self.tangential_weight}")
        if self.n_candidates < 1 or (self.point_to_plane and self.n_candidates < 3):
            raise InputError(f"n_candidates: need >= 1 (>= 3 for point_to_plane), got {self.n_candidates}")
        if self.max_iterations < 1 or self.solver_steps < 1:
            raise InputError("max_iterations/solver_steps: must be >= 1")
        if self.min_correspondences < 3:
            raise InputError(f"min_correspondences: need at least 3 to fix a 3D pose, got {self.min_correspondences}")


class ColorICPResult(eqx.Module):
    """The result of :func:`color_icp` (batched like the inputs under ``vmap``).

    Attributes:
        T: ``T_target_source``: ``x_target = T @ x_source``; ``init`` where the registration failed.
        rmse: RMS distance (m) of the surviving pairs at ``T`` (0 on failure).
        fitness: share of the valid source points that are paired at ``T``.
        n_pairs: number of surviving pairs.
        iterations: ICP iterations taken.
        converged: the step fell below the tolerances (on a non-failed registration).
        code: a :class:`~jfusion.registration.RESULTS` code: ``success``, ``max_steps``,
            ``degenerate``, ``empty_input`` (fewer valid points than ``min_correspondences`` in a
            cloud) or ``no_overlap`` (too few pairs survive).
    """

    T: SE3
    rmse: Float[Array, "*batch"]
    fitness: Float[Array, "*batch"]
    n_pairs: Int[Array, "*batch"]
    iterations: Int[Array, "*batch"]
    converged: Bool[Array, "*batch"]
    code: Int[Array, "*batch"]

    @property
    def message(self) -> str:
        """The code's name (concrete, unbatched results only)."""
        return RESULTS.name(self.code)


# ----------------------------------------------------------------------------------------------
# nearest neighbours: scipy cKDTree outside jit, callable from inside (pure_callback)


def _knn_numpy(queries, qmask, points, pmask, k: int, radius: float):
    from scipy.spatial import cKDTree

    queries, qmask, points, pmask = (np.asarray(a) for a in (queries, qmask, points, pmask))
    batch = np.broadcast_shapes(queries.shape[:-2], qmask.shape[:-1], points.shape[:-2], pmask.shape[:-1])
    n, m = queries.shape[-2], points.shape[-2]
    idx = np.full(batch + (n, k), m, np.int32)
    dist = np.full(batch + (n, k), np.inf, queries.dtype)
    qb = np.broadcast_to(queries, batch + queries.shape[-2:])
    qmb = np.broadcast_to(qmask, batch + qmask.shape[-1:])
    pb = np.broadcast_to(points, batch + points.shape[-2:])
    pmb = np.broadcast_to(pmask, batch + pmask.shape[-1:])
    for b in np.ndindex(*batch):
        keep = np.flatnonzero(pmb[b])
        rows = np.flatnonzero(qmb[b])
        if keep.size == 0 or rows.size == 0:
            continue
        # sliding-midpoint splits (no median search): faster to build and to query on surfaces
        tree = cKDTree(pb[b][keep], balanced_tree=False, compact_nodes=False)
        d, i = tree.query(qb[b][rows], k=list(range(1, k + 1)), distance_upper_bound=radius, workers=-1)
        found = i < keep.size
        idx[b][rows] = np.where(found, keep[np.minimum(i, keep.size - 1)], m)
        dist[b][rows] = np.where(found, d, np.inf)
    return idx, dist


def knn_candidates(
    queries: Float[Array, "*b n 3"],
    points: Float[Array, "*b m 3"],
    *,
    k: int,
    radius: float,
    query_mask: Bool[Array, "*b n"] | None = None,
    point_mask: Bool[Array, "*b m"] | None = None,
) -> tuple[Int[Array, "*b n k"], Float[Array, "*b n k"]]:
    """The k nearest valid ``points`` of each valid query within ``radius`` (m), sorted by distance.

    Runs scipy's ``cKDTree`` on the host through ``jax.pure_callback``: usable inside ``jit`` and
    ``vmap`` (a batch is looped on the host), never differentiated (integer output; distances
    are returned under ``stop_gradient``).

    Returns:
        (indices (…, n, k) int32, ``m`` where no neighbour was found; distances (…, n, k), ``inf``
        there).
    """
    n = queries.shape[-2]
    qm = jnp.ones(queries.shape[:-1], bool) if query_mask is None else query_mask
    pm = jnp.ones(points.shape[:-1], bool) if point_mask is None else point_mask
    batch = jnp.broadcast_shapes(queries.shape[:-2], points.shape[:-2], qm.shape[:-1], pm.shape[:-1])
    out = (
        jax.ShapeDtypeStruct(batch + (n, k), jnp.int32),
        jax.ShapeDtypeStruct(batch + (n, k), queries.dtype),
    )
    q, p = jax.lax.stop_gradient(queries), jax.lax.stop_gradient(points)
    return jax.pure_callback(
        lambda a, b, c, d: _knn_numpy(a, b, c, d, k, radius), out, q, qm, p, pm, vmap_method="expand_dims"
    )


# ----------------------------------------------------------------------------------------------
# moment form of the pose step


def _skew(v):
    z = jnp.zeros_like(v[..., 0])
    return jnp.stack(
        [
            jnp.stack([z, -v[..., 2], v[..., 1]], -1),
            jnp.stack([v[..., 2], z, -v[..., 0]], -1),
            jnp.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def _z(delta):
    D = SE3.exp(delta)
    return jnp.concatenate([D.rotation().as_matrix().reshape(-1), D.translation(), jnp.ones((1,), delta.dtype)])


# the six unique entries (i ≤ k) of a symmetric 3 × 3 matrix, in this order
_SYM = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def _sym(i: int, k: int) -> int:
    return _SYM.index((min(i, k), max(i, k)))


def _moment_index() -> np.ndarray:
    """Where each entry of the 13 × 13 M sits in the 10 × 10 product C of :func:`_moment_matrix`.

    z = (vec R row-major, t, 1); entry p of z is (i, j) = R_ij, (i, −) = t_i or (−, −) = 1, so
    M_pr = Σ coefficient(i, k) · monomial(j, l) with coefficient P_ik, v_i or q and monomial
    a_j a_l, a_j or 1 by which of the indices exist."""
    ent = [(p // 3, p % 3) for p in range(9)] + [(i, None) for i in range(3)] + [(None, None)]

    def pick(x, y):
        if x is not None and y is not None:
            return _sym(x, y)
        if x is None and y is None:
            return 9
        return 6 + (x if x is not None else y)

    idx = np.empty((13, 13), np.int32)
    for p, (i, j) in enumerate(ent):
        for r, (k, l) in enumerate(ent):
            idx[p, r] = 10 * pick(i, k) + pick(j, l)
    return idx


_M_INDEX = _moment_index()


def _quadratics(b, nrm, w, cfg: ColorICPConfig, colour=None):
    """Each pair's cost as a quadratic in its moved, centred source point y = R a + t:
    w [(1 − β)(nᵀ(y − b))² + β ‖y − b‖²] (+ Σ_ch wc_ch (g_chᵀ y + o_ch)² with ``colour`` =
    (g, o, wc)) = yᵀ P y + 2 vᵀ y + q (β = 1: point-to-point). Returns (P as its six unique
    entries, ``_SYM`` order, v as three, q), each of shape (n,)."""
    beta = cfg.tangential_weight if cfg.point_to_plane else 1.0
    wq = beta * w
    zero = jnp.zeros_like(w)
    P = [wq if i == k else zero for i, k in _SYM]
    v = [-wq * b[:, i] for i in range(3)]
    q = wq * _dot(b, b)
    rows = []
    if cfg.point_to_plane:
        rows.append((nrm, -_dot(nrm, b), (1.0 - beta) * w))
    if colour is not None:
        g, o, wc = colour
        rows += [(g[:, ch], o[:, ch], wc[:, ch]) for ch in range(3)]
    for u, s, wr in rows:  # a row r = uᵀ y + s with weight wr
        P = [P[m] + wr * u[:, i] * u[:, k] for m, (i, k) in enumerate(_SYM)]
        v = [v[i] + wr * s * u[:, i] for i in range(3)]
        q = q + wr * s * s
    return P, v, q


def _moment_matrix(a, P, v, q):
    """M (13 × 13) of Σ_n (yᵀ P_n y + 2 v_nᵀ y + q_n), y = R a_n + t, so that the cost is zᵀ M z
    with z = (vec R row-major, t, 1): one (10 × n)(n × 10) product C of the coefficients
    (P, v, q) with the monomials (a_j a_l, a_j, 1), then M_pr = C[``_M_INDEX``]."""
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    coef = jnp.stack([*P, *v, q])
    mono = jnp.stack([a0 * a0, a0 * a1, a0 * a2, a1 * a1, a1 * a2, a2 * a2, a0, a1, a2, jnp.ones_like(a0)])
    return (coef @ mono.T).reshape(-1)[_M_INDEX]


def _information(a, P):
    """The 6 × 6 Gauss–Newton information Σ_n Jᵀ P_n J of the quadratics at δ = 0, J = ∂y/∂δ =
    [I, −[a]×] (jaxlie tangent: translation, rotation)."""
    Pm = jnp.stack([jnp.stack([P[_sym(i, k)] for k in range(3)], -1) for i in range(3)], -2)
    S = _skew(a)
    Htt = jnp.sum(Pm, 0)
    Htr = -jnp.einsum("nij,njk->ik", Pm, S)
    Hrr = -jnp.einsum("nij,njk,nkl->il", S, Pm, S)
    return jnp.block([[Htt, Htr], [Htr.T, Hrr]])


def _moment_residuals(delta, L):
    return L.T @ _z(delta)


def _sqrt_psd(M):
    lam, V = jnp.linalg.eigh(M)
    return V * jnp.sqrt(jnp.maximum(lam, 0.0))[None, :]


# ----------------------------------------------------------------------------------------------
# the solver


class _Lists(eqx.Module):
    """Verlet candidate lists, gathered once per rebuild."""

    idx: Int[Array, "n k"]
    xyz: Float[Array, "n k 3"]
    nrm: Float[Array, "n 3"]
    dc: Float[Array, "n k"]
    ok: Bool[Array, "n k"]
    T_build: SE3
    skin: Float[Array, ""]
    centre: Float[Array, "3"]
    radius: Float[Array, ""]
    mu: Float[Array, "n 3"]
    cbar: Float[Array, "n 3"]
    grad: Float[Array, "n 3 3"]


class _Pairs(eqx.Module):
    j: Int[Array, " n"]
    q: Float[Array, "n 3"]
    nrm: Float[Array, "n 3"]
    d: Float[Array, " n"]
    inl: Bool[Array, " n"]
    w: Float[Array, " n"]
    count: Float[Array, ""]
    rms: Float[Array, ""]


def _mean_std(x, m):
    c = jnp.maximum(jnp.sum(m.astype(x.dtype)), 1.0)
    mu = jnp.sum(jnp.where(m, x, 0.0)) / c
    var = jnp.sum(jnp.where(m, (x - mu) ** 2, 0.0)) / c
    return mu, jnp.sqrt(jnp.maximum(var, 0.0))


def _apply(T: SE3, p):
    return p @ T.rotation().as_matrix().T + T.translation()


def _smallest_eigvec(C):
    """Unit eigenvector of the smallest eigenvalue of symmetric 3 × 3 matrices C (…, 3, 3), in
    closed form: λ_min from the trigonometric solution of the characteristic cubic (Smith 1961),
    then the largest cross product of two rows of C − λ_min I. Elementwise (no batched LAPACK call,
    ~100× faster than ``eigh`` on CPU) and differentiable away from repeated λ_min."""
    dt = C.dtype
    tiny = jnp.finfo(dt).tiny
    q = (C[..., 0, 0] + C[..., 1, 1] + C[..., 2, 2]) / 3.0
    off = C[..., 0, 1] ** 2 + C[..., 0, 2] ** 2 + C[..., 1, 2] ** 2
    diag = (C[..., 0, 0] - q) ** 2 + (C[..., 1, 1] - q) ** 2 + (C[..., 2, 2] - q) ** 2
    p2 = (diag + 2.0 * off) / 6.0
    pos = p2 > tiny
    p = jnp.sqrt(jnp.where(pos, p2, 1.0))
    B = (C - q[..., None, None] * jnp.eye(3, dtype=dt)) / p[..., None, None]
    r = jnp.clip(jnp.linalg.det(B) / 2.0, -1.0 + 1e-6, 1.0 - 1e-6)
    phi = jnp.arccos(r) / 3.0
    lam = jnp.where(pos, q + 2.0 * p * jnp.cos(phi + 2.0 * jnp.pi / 3.0), q)
    A = C - lam[..., None, None] * jnp.eye(3, dtype=dt)
    v = jnp.cross(A[..., 0, :], A[..., 1, :])
    vn2 = _dot(v, v)
    for u in (jnp.cross(A[..., 0, :], A[..., 2, :]), jnp.cross(A[..., 1, :], A[..., 2, :])):
        un2 = _dot(u, u)
        longer = un2 > vn2  # the first longest (argmax order)
        v, vn2 = jnp.where(longer[..., None], u, v), jnp.where(longer, un2, vn2)
    ok = vn2 > tiny
    return jnp.where(ok[..., None], v / jnp.sqrt(jnp.where(ok, vn2, 1.0))[..., None], 0.0)


def _pca_normals(xyz, ok):
    """Unit normals (smallest principal axis) of point sets ``xyz`` (…, k, 3) with masks ``ok``
    (…, k); zero where fewer than 3 points are valid. Differentiable."""
    dt = xyz.dtype
    cnt = jnp.sum(ok, -1)
    c = jnp.maximum(cnt.astype(dt), 1.0)
    nb = jnp.where(ok[..., None], xyz, 0.0)
    mu = jnp.sum(nb, -2) / c[..., None]
    dv = jnp.where(ok[..., None], nb - mu[..., None, :], 0.0)
    C = jnp.einsum("...ki,...kj->...ij", dv, dv) / c[..., None, None]
    return jnp.where((cnt >= 3)[..., None], _smallest_eigvec(C), 0.0)


def _spatial_order(x, mask, cell: float):
    """A permutation of the points ``x`` (n, 3) that groups them by cubic cells of side ``cell``
    (cell index order, x major; masked-out points last): memory locality for the KD-tree queries
    and the candidate gathers (measured: 2× faster K = 8 queries at 200k points). The argsort of
    the integer cell keys runs in NumPy (``pure_callback``; XLA's CPU sort is ~5× slower)."""
    lo = jnp.min(jnp.where(mask[:, None], x, jnp.inf), 0)
    lo = jnp.where(jnp.isfinite(lo), lo, 0.0)
    ijk = jnp.clip(jnp.floor((x - lo) / cell), 0, 1023).astype(jnp.int32)
    key = jnp.where(mask, jnp.sum(ijk * jnp.asarray([1 << 20, 1 << 10, 1], jnp.int32), -1), 1 << 30)
    out = jax.ShapeDtypeStruct(key.shape, jnp.int32)
    return jax.pure_callback(lambda k: np.argsort(np.asarray(k), axis=-1, kind="stable").astype(np.int32), out, key,
                             vmap_method="expand_dims")


class _Fit(eqx.Module):
    """What the (non-differentiable) ICP loop hands to the differentiable final solve."""

    order_src: Int[Array, " n"]
    order_tgt: Int[Array, " m"]
    T: SE3
    pairs: _Pairs
    idx: Int[Array, "n k"]
    ok: Bool[Array, "n k"]
    mu: Float[Array, "n 3"]
    cbar: Float[Array, "n 3"]
    grad: Float[Array, "n 3 3"]
    iterations: Int[Array, ""]
    converged: Bool[Array, ""]
    failed: Bool[Array, ""]


def _iterate(src_ng, src_c, tgt_ng, tgt_c, smask, tmask, init: SE3, cfg: ColorICPConfig) -> _Fit:
    """The ICP loop on constant inputs (spatial order, candidate lists, pairs, pose steps) and the
    final pairs at its pose, in the spatially sorted point order."""
    # spatially coherent order of both clouds (results are sums over pairs: order-independent)
    order_src = _spatial_order(src_ng, smask, cfg.max_distance)
    src_ng, src_c, smask = src_ng[order_src], src_c[order_src], smask[order_src]
    order_tgt = _spatial_order(tgt_ng, tmask, cfg.max_distance)
    tgt_ng, tgt_c, tmask = tgt_ng[order_tgt], tgt_c[order_tgt], tmask[order_tgt]
    dt = src_ng.dtype
    m_tgt = tgt_ng.shape[0]
    K = cfg.n_candidates
    init = jax.tree.map(lambda x: x.astype(dt), init)
    n_valid_src = jnp.sum(smask.astype(dt))
    empty = (n_valid_src < cfg.min_correspondences) | (jnp.sum(tmask.astype(dt)) < cfg.min_correspondences)
    pad3 = jnp.zeros((1, 3), dt)
    tgt_pad = jnp.concatenate([tgt_ng, pad3])
    tgtc_pad = jnp.concatenate([tgt_c, pad3])
    lam = cfg.color_weights
    maxd2 = cfg.max_distance**2
    kappa2 = cfg.color_scale**2

    def build(T: SE3) -> _Lists:
        x = _apply(T, src_ng)
        idx, dist = knn_candidates(x, tgt_ng, k=K, radius=1.5 * cfg.max_distance, query_mask=smask, point_mask=tmask)
        ok = idx < m_tgt
        dc = yiq_distance(src_c[:, None, :], tgtc_pad[idx], weights=lam)
        dk = dist[:, -1]
        fin = jnp.isfinite(dk) & smask
        # half the typical K-th neighbour distance (mean over points with a full list)
        typ = jnp.sum(jnp.where(fin, dk, 0.0)) / jnp.maximum(jnp.sum(fin.astype(dt)), 1.0)
        skin = jnp.where(jnp.any(fin), 0.5 * typ, 0.5 * cfg.max_distance)
        xyz = tgt_pad[idx]
        ctr = jnp.sum(jnp.where(smask[:, None], x, 0.0), 0) / jnp.maximum(jnp.sum(smask.astype(dt)), 1.0)
        rad = jnp.max(jnp.where(smask, jnp.linalg.norm(x - ctr, axis=-1), 0.0))
        # the target surface's normal near the source point: PCA of its K candidates
        nrm = _pca_normals(xyz, ok) if cfg.point_to_plane else jnp.zeros_like(x)
        mu, cbar, grad = _color_gradients(xyz, tgtc_pad[idx], ok, nrm)
        return _Lists(idx=idx, xyz=xyz, nrm=nrm, dc=jnp.where(ok, dc, 0.0), ok=ok, mu=mu, cbar=cbar, grad=grad,
                      T_build=T, skin=skin.astype(dt), centre=ctr, radius=rad)

    def associate(T: SE3, lists: _Lists) -> tuple[_Pairs, Float[Array, "n 3"]]:
        x = _apply(T, src_ng)
        # the first best-scoring valid candidate by a running minimum over the K columns
        # (elementwise, one fusion; argmin + take_along_axis cost several times more on CPU)
        best = jnp.full(x.shape[:1], jnp.inf, dt)
        q, d2_best, dc_best = jnp.zeros_like(x), jnp.zeros_like(best), jnp.zeros_like(best)
        j = jnp.full(x.shape[:1], m_tgt, jnp.int32)
        for col in range(K):
            xyz = lists.xyz[:, col]
            d2 = _dot(x - xyz, x - xyz)
            score = d2 + kappa2 * lists.dc[:, col] ** 2 if cfg.use_color else d2
            better = lists.ok[:, col] & (d2 <= maxd2) & (score < best)
            best = jnp.where(better, score, best)
            q = jnp.where(better[:, None], xyz, q)
            d2_best = jnp.where(better, d2, d2_best)
            dc_best = jnp.where(better, lists.dc[:, col], dc_best)
            j = jnp.where(better, lists.idx[:, col], j)
        found = smask & jnp.isfinite(best)
        nq = lists.nrm
        d = jnp.sqrt(jnp.maximum(d2_best, 0.0))
        keep = found & (_dot(nq, nq) > 0.5) if cfg.point_to_plane else found
        if cfg.use_color:
            dc = dc_best
            mu, sd = _mean_std(dc, keep)
            keep = keep & (dc <= jnp.maximum(mu + cfg.k_sigma * sd, cfg.min_color_threshold))
        if cfg.distance_k_sigma is not None:
            mu, sd = _mean_std(d, keep)
            keep = keep & (d <= jnp.maximum(mu + cfg.distance_k_sigma * sd, cfg.min_distance))
        if cfg.point_to_plane:
            beta = cfg.tangential_weight
            r = jnp.sqrt(jnp.maximum((1.0 - beta) * _dot(nq, x - q) ** 2 + beta * d * d, 0.0))
        else:
            r = d
        cnt = jnp.sum(keep.astype(dt))
        rms = jnp.sqrt(jnp.sum(jnp.where(keep, r * r, 0.0)) / jnp.maximum(cnt, 1.0))
        sigma = jnp.maximum(rms, cfg.min_distance / 3.0)
        w = keep.astype(dt)
        if cfg.loss is not None:
            w = w * cfg.loss.weight(r / sigma)
        pairs = _Pairs(j=j, q=q, nrm=nq, d=d, inl=keep, w=w, count=cnt, rms=rms)
        return jax.lax.stop_gradient(pairs), x

    use_grad = cfg.use_color and cfg.color_gradient_weight > 0
    lam_g = cfg.color_gradient_weight * jnp.asarray(lam, dt)

    def _color_gradients(xyz, col, ok, nrm):
        if not use_grad:
            z = jnp.zeros(xyz.shape[:1] + (3,), dt)
            return z, z, jnp.zeros(xyz.shape[:1] + (3, 3), dt)
        cnt = jnp.maximum(jnp.sum(ok, -1).astype(dt), 1.0)[:, None]
        mu = jnp.sum(jnp.where(ok[..., None], xyz, 0.0), 1) / cnt
        cbar = jnp.sum(jnp.where(ok[..., None], col, 0.0), 1) / cnt
        d = jnp.where(ok[..., None], xyz - mu[:, None], 0.0)
        d = d - _dot(d, nrm[:, None])[..., None] * nrm[:, None]
        dcol = jnp.where(ok[..., None], col - cbar[:, None], 0.0)
        G = jnp.einsum("nki,nkj->nij", d, d)
        tr = G[:, 0, 0] + G[:, 1, 1] + G[:, 2, 2]
        G = G + (1e-3 * tr / 3.0 + jnp.finfo(dt).tiny)[:, None, None] * jnp.eye(3, dtype=dt)
        b = jnp.einsum("nki,nkc->nci", d, dcol)  # (n, channel, 3)
        # G⁻¹ by the adjugate (symmetric 3 × 3)
        adj = jnp.stack([jnp.cross(G[:, 1], G[:, 2]), jnp.cross(G[:, 2], G[:, 0]), jnp.cross(G[:, 0], G[:, 1])], 1)
        det = _dot(G[:, 0], adj[:, 0])
        grad = jnp.einsum("nij,ncj->nci", adj, b) / jnp.where(jnp.abs(det) > 0, det, 1.0)[:, None, None]
        grad = grad - _dot(grad, nrm[:, None])[..., None] * nrm[:, None]  # in the plane
        good = (jnp.sum(ok, -1) >= 3) & (_dot(nrm, nrm) > 0.5)
        return mu, cbar, jnp.where(good[:, None, None], grad, 0.0)

    def step(T: SE3, pairs: _Pairs, x, lists: _Lists):
        w = pairs.w
        sw = jnp.maximum(jnp.sum(w), jnp.finfo(dt).tiny)
        c = jnp.sum(w[:, None] * x, 0) / sw
        a, b = x - c, pairs.q - c
        wn = w / sw
        colour = None
        if use_grad:
            # γ λ_ch (g_chᵀ(y + c − μ) + c̄_ch − c_s,ch)², y = R a + t
            g = lists.grad
            off = [_dot(g[:, ch], c[None] - lists.mu) + lists.cbar[:, ch] - src_c[:, ch] for ch in range(3)]
            colour = (g, jnp.stack(off, -1), wn[:, None] * lam_g[None])
        L = _sqrt_psd(_moment_matrix(a, *_quadratics(b, pairs.nrm, wn, cfg, colour)))
        sol = optx.least_squares(_moment_residuals, optx.GaussNewton(rtol=1e-12, atol=1e-12), jnp.zeros(6, dt),
                                 args=L, max_steps=cfg.solver_steps, throw=False)
        delta = sol.value
        C = SE3.from_translation(c)
        T_new = jax.tree.map(lambda v: v.astype(dt), C @ SE3.exp(delta) @ C.inverse() @ T)
        return T_new, delta

    def inner_cond(s):
        T, lists, it, conv, moved, fail = s
        return (it < cfg.max_iterations) & ~conv & ~moved & ~fail

    def inner_body(s):
        T, lists, it, _, _, _ = s
        pairs, x = associate(T, lists)
        T_new, delta = step(T, pairs, x, lists)
        fail = (pairs.count < cfg.min_correspondences) | ~jnp.all(jnp.isfinite(delta))
        T_new = jax.tree.map(lambda u, v: jnp.where(fail, u, v), T, T_new)
        conv = (jnp.linalg.norm(delta[:3]) < cfg.translation_tolerance) & (
            jnp.linalg.norm(delta[3:]) < cfg.rotation_tolerance)
        # bound on the largest point displacement since the build: D = T_new T_build⁻¹ moves
        # y = c + r (‖r‖ ≤ ρ) by ‖D c − c‖ + ‖R_D − I‖ ρ, ‖R_D − I‖ ≤ θ_D
        D = T_new @ lists.T_build.inverse()
        theta = jnp.linalg.norm(D.rotation().log())
        disp = jnp.linalg.norm(_apply(D, lists.centre[None])[0] - lists.centre) + theta * lists.radius
        return T_new, lists, it + 1, conv & ~fail, disp > lists.skin, fail

    def outer_cond(s):
        T, lists, it, conv, fail = s
        return (it < cfg.max_iterations) & ~conv & ~fail

    def outer_body(s):
        T, _, it, _, _ = s
        lists = build(T)
        T, lists, it, conv, _, fail = jax.lax.while_loop(
            inner_cond, inner_body, (T, lists, it, jnp.asarray(False), jnp.asarray(False), jnp.asarray(False)))
        return T, lists, it, conv, fail

    lists0 = jax.tree.map(jnp.zeros_like, jax.eval_shape(build, init))
    lists0 = eqx.tree_at(lambda l: l.T_build, lists0, init)
    T, lists, iters, conv, fail = jax.lax.while_loop(
        outer_cond, outer_body, (init, lists0, jnp.asarray(0, jnp.int32), jnp.asarray(False), empty))
    pairs, _ = associate(T, lists)
    return _Fit(order_src=order_src, order_tgt=order_tgt, T=T, pairs=pairs, idx=lists.idx, ok=lists.ok, mu=lists.mu,
                cbar=lists.cbar, grad=lists.grad, iterations=iters, converged=conv, failed=fail)


def _core(src, src_c, tgt, tgt_c, smask, tmask, init: SE3, cfg: ColorICPConfig) -> ColorICPResult:
    ng = jax.lax.stop_gradient
    dt = src.dtype

    # under vmap the loop runs pair after pair (lax.map): a vmapped loop would run every pair in
    # lockstep as long as the slowest, on batched gathers that leave the cache
    @jax.custom_batching.sequential_vmap
    def iterate(s, sc, t, tc, sm, tm, T0):
        return _iterate(s, sc, t, tc, sm, tm, T0, cfg)

    fit = iterate(ng(src), ng(src_c), ng(tgt), ng(tgt_c), smask, tmask, jax.tree.map(ng, init))
    fit = jax.lax.stop_gradient(fit)
    src, src_c, smask = src[fit.order_src], src_c[fit.order_src], smask[fit.order_src]
    tgt, tmask = tgt[fit.order_tgt], tmask[fit.order_tgt]
    init = jax.tree.map(lambda x: ng(x).astype(dt), init)
    n_valid_src = jnp.sum(smask.astype(dt))
    empty = (n_valid_src < cfg.min_correspondences) | (jnp.sum(tmask.astype(dt)) < cfg.min_correspondences)
    pad3 = jnp.zeros((1, 3), dt)
    lam = cfg.color_weights
    use_grad = cfg.use_color and cfg.color_gradient_weight > 0
    lam_g = cfg.color_gradient_weight * jnp.asarray(lam, dt)
    T, pairs, conv, fail, iters = fit.T, fit.pairs, fit.converged, fit.failed, fit.iterations

    # the differentiable polish on the full residuals, pairs frozen
    x = _apply(T, ng(src))
    c = jnp.sum(pairs.w[:, None] * x, 0) / jnp.maximum(jnp.sum(pairs.w), jnp.finfo(dt).tiny)
    C = SE3.from_translation(c)
    base = C.inverse() @ T

    def full_residuals(delta, args):
        s_xyz, t_xyz = args
        xx = _apply(base, s_xyz)
        qq = jnp.concatenate([t_xyz, pad3])[pairs.j] - c
        xd = _apply(SE3.exp(delta), xx)
        e = xd - qq
        sw = jnp.sqrt(pairs.w)
        if use_grad:
            rc = jnp.einsum("nci,ni->nc", fit.grad, xd + c - fit.mu) + fit.cbar - src_c
            rc = rc * jnp.sqrt(lam_g)[None] * sw[:, None]
            return jnp.concatenate([geometric(e, sw, t_xyz), rc], -1)
        return geometric(e, sw, t_xyz)

    def geometric(e, sw, t_xyz):
        if cfg.point_to_plane:
            # the normals again, differentiably, from the same target neighbours
            nn = _pca_normals(jnp.concatenate([t_xyz, pad3])[fit.idx], fit.ok)
            nn = nn * jnp.where(jnp.sum(nn * pairs.nrm, -1) < 0, -1.0, 1.0)[:, None]
            beta = cfg.tangential_weight
            rp = (jnp.sqrt(1.0 - beta) * sw * jnp.sum(nn * e, -1))[:, None]
            return jnp.concatenate([rp, jnp.sqrt(beta) * sw[:, None] * e], -1)
        return sw[:, None] * e

    # normal equations + Cholesky (fast); lineax's Normal fails on float32 while x64 is enabled: QR then
    lin = lx.Normal(lx.Cholesky()) if (dt == jnp.float64 or not jax.config.jax_enable_x64) else lx.QR()
    solver = optx.GaussNewton(rtol=1e-12, atol=1e-12, linear_solver=lin)
    sol = optx.least_squares(full_residuals, solver, jnp.zeros(6, dt), args=(src, tgt), max_steps=2, throw=False)
    T_fin = C @ SE3.exp(sol.value) @ base
    x_fin = _apply(T_fin, src)
    q_fin = jnp.concatenate([tgt, pad3])[pairs.j]
    dvec = x_fin - q_fin
    r2 = jnp.sum(dvec * dvec, -1)
    cnt = pairs.count
    fail = fail | empty | (cnt < cfg.min_correspondences) | ~jnp.all(jnp.isfinite(sol.value))
    rmse = jnp.sqrt(jnp.sum(jnp.where(pairs.inl, r2, 0.0)) / jnp.maximum(cnt, 1.0))
    # degeneracy of the geometric information at the solution (rotation scaled by the spread ℓ)
    xs = jax.lax.stop_gradient(x_fin) - c
    wn = pairs.w / jnp.maximum(jnp.sum(pairs.w), jnp.finfo(dt).tiny)
    H = _information(xs, _quadratics(xs, pairs.nrm, wn, cfg)[0])
    ell = jnp.sqrt(jnp.maximum(jnp.sum(wn * jnp.sum(xs * xs, -1)), 1e-12))
    S = jnp.concatenate([jnp.ones(3, dt), jnp.full((3,), 1.0, dt) / ell])
    lam_h = jnp.linalg.eigvalsh(H * S[:, None] * S[None, :])
    degenerate = lam_h[0] < cfg.degeneracy_ratio * jnp.maximum(lam_h[-1], jnp.finfo(dt).tiny)
    code = RESULTS.where(
        empty, RESULTS.empty_input,
        RESULTS.where(fail, RESULTS.no_overlap,
                      RESULTS.where(degenerate, RESULTS.degenerate,
                                    RESULTS.where(conv, RESULTS.success, RESULTS.max_steps))))
    T_out = jax.tree.map(lambda u, v: jnp.where(fail, u, v).astype(dt), init, T_fin)
    return ColorICPResult(
        T=T_out,
        rmse=jnp.where(fail, 0.0, rmse).astype(dt),
        fitness=jnp.where(fail, 0.0, cnt / jnp.maximum(n_valid_src, 1.0)).astype(dt),
        n_pairs=jnp.where(fail, 0, cnt).astype(jnp.int32),
        iterations=iters,
        converged=conv & ~fail,
        code=code,
    )


_core_jit = eqx.filter_jit(_core)


def _check_cloud(xyz, yiq, mask, name: str):
    xyz = check_array(xyz, f"{name}_xyz", shape=(None, 3), finite=False, allow_empty=False)
    yiq = check_array(yiq, f"{name}_yiq", shape=(None, 3), finite=False)
    if yiq.shape[0] != xyz.shape[0]:
        raise ShapeError(f"{name}_yiq: expected shape ({xyz.shape[0]}, 3) like {name}_xyz, got {tuple(yiq.shape)}")
    if mask is not None:
        mask = check_array(mask, f"{name}_mask", shape=(xyz.shape[0],), dtype="bool")
    concrete = not any(isinstance(a, jax.core.Tracer) for a in (xyz, yiq, mask) if a is not None)
    if concrete:
        fin = np.all(np.isfinite(np.asarray(xyz)), -1) & np.all(np.isfinite(np.asarray(yiq)), -1)
        m = np.ones(xyz.shape[0], bool) if mask is None else np.asarray(mask)
        bad = int(np.count_nonzero(m & ~fin))
        if bad:
            from ..errors import NonFiniteError

            raise NonFiniteError(
                f"{name}_xyz/{name}_yiq: {bad} valid point(s) hold NaN or inf; mask them out with {name}_mask"
            )
    return xyz, yiq, mask


def color_icp(
    source_xyz: Float[Array, "n 3"],
    source_yiq: Float[Array, "n 3"],
    target_xyz: Float[Array, "m 3"],
    target_yiq: Float[Array, "m 3"],
    *,
    init: SE3 | None = None,
    source_mask: Bool[Array, " n"] | None = None,
    target_mask: Bool[Array, " m"] | None = None,
    config: ColorICPConfig = ColorICPConfig(),
) -> ColorICPResult:
    """Register a coloured source cloud to a coloured target cloud (module docstring).

    Minimises Σ_i w_i ‖T p_i − q_{j(i)}‖² (or the point-to-plane form) over T ∈ SE(3), with the
    pairs (i, j(i)) from Euclidean closest points, colour-ranked and rejected by Zhang's
    mean + k·std rule on the YIQ distance d_c = sqrt(λ1 ΔY² + λ2 ΔI² + λ3 ΔQ²).

    Jit- and vmap-able (same-shape pairs; under ``vmap`` the ICP loop runs pair after pair, the
    final solve batched). Differentiable in the point coordinates (implicit adjoint of the final solve).

    Args:
        source_xyz: (N, 3) source points (m), source frame.
        source_yiq: (N, 3) their colours in YIQ (:func:`jfusion.color.rgb_to_yiq`).
        target_xyz: (M, 3) target points (m), target frame.
        target_yiq: (M, 3) their colours in YIQ.
        init: initial ``T_target_source`` (identity when ``None``).
        source_mask: (N,) valid source points (``None``: all). Invalid rows may hold NaN.
        target_mask: (M,) valid target points.
        config: :class:`ColorICPConfig`.

    Returns:
        a :class:`ColorICPResult`; on failure (``empty_input``, ``no_overlap``) ``T`` is ``init``.

    Raises:
        ShapeError: arrays not (N, 3)/(M, 3), empty clouds, masks of the wrong length.
        DTypeError: non-numeric arrays, non-bool masks.
        NonFiniteError: NaN/inf in a valid point (concrete inputs only).
    """
    source_xyz, source_yiq, source_mask = _check_cloud(source_xyz, source_yiq, source_mask, "source")
    target_xyz, target_yiq, target_mask = _check_cloud(target_xyz, target_yiq, target_mask, "target")
    if not isinstance(config, ColorICPConfig):
        raise InputError(f"config: expected a ColorICPConfig, got {type(config).__name__}")
    dt = jnp.result_type(source_xyz, target_xyz, source_yiq, target_yiq, jnp.float32)
    src = jnp.asarray(source_xyz, dt)
    tgt = jnp.asarray(target_xyz, dt)
    sc = jnp.asarray(source_yiq, dt)
    tc = jnp.asarray(target_yiq, dt)
    smask = jnp.ones(src.shape[0], bool) if source_mask is None else jnp.asarray(source_mask, bool)
    tmask = jnp.ones(tgt.shape[0], bool) if target_mask is None else jnp.asarray(target_mask, bool)
    fin_s = jnp.all(jnp.isfinite(src), -1) & jnp.all(jnp.isfinite(sc), -1)
    fin_t = jnp.all(jnp.isfinite(tgt), -1) & jnp.all(jnp.isfinite(tc), -1)
    smask, tmask = smask & fin_s, tmask & fin_t
    src = jnp.where(smask[:, None], src, 0.0)
    sc = jnp.where(smask[:, None], sc, 0.0)
    tgt = jnp.where(tmask[:, None], tgt, 0.0)
    tc = jnp.where(tmask[:, None], tc, 0.0)
    if init is None:
        init = SE3.identity(dtype=dt)
    elif not isinstance(init, SE3):
        raise InputError(f"init: expected a jaxlie.SE3 or None, got {type(init).__name__}")
    elif init.wxyz_xyz.shape != (7,):
        raise ShapeError(f"init: expected one SE3 (wxyz_xyz shape (7,)), got {init.wxyz_xyz.shape}")
    return _core_jit(src, sc, tgt, tc, smask, tmask, init, config)
