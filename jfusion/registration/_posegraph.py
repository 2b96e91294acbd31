"""2D pose graph: scan-matching and loop-closure edges, least squares with sparse direct or matrix-free CG steps.

Nodes are poses T_i = (x_i, y_i, θ_i) (``T_world_i``); an edge (i, j, z, Σ) says that the motion
T_i⁻¹ T_j was measured as z with covariance Σ. The residual of an edge is

    e_ij = [ R(z_θ)ᵀ (R(θ_i)ᵀ (t_j − t_i) − z_t) ;  wrap(θ_j − θ_i − z_θ) ],

whitened by a square root U of the information Σ⁻¹ = UᵀU (r = U e), and loop-closure
edges pass through a robust loss (Cauchy by default) on the whole whitened 3-vector, so a wrong
closure costs at most logarithmically. The first pose is held fixed (the gauge). Two solvers
minimise the same cost (:func:`optimize_pose_graph`): the default Levenberg–Marquardt with sparse
direct steps (the per-edge Jacobian blocks from one jitted JAX call, the sparse normal matrix
factorised by SuperLU on the host — a chain plus loops keeps its factor sparse, so thousands of
poses take seconds), and optimistix Gauss–Newton whose linear step is conjugate gradients on the
normal equations (``lx.Normal(lx.CG(...))``), block-Jacobi preconditioned by a change of variables
(pose k = y0_k + C_k u_k with C_kᵀ B_k C_k = I for the 3×3 diagonal blocks B_k of JᵀJ), fully
matrix-free (memory O(nodes + edges)) but needing ~N CG iterations per step on a chain of N poses.

Loop closures (:func:`find_loop_closures`): pairs of keyframes whose estimated poses come back
within ``radius`` (and ``max_angle`` of heading) after more than ``min_separation`` keyframes are
matched by PL-ICP from the estimated relative pose, in one vmapped batch; a match becomes an edge
when it converged, is not degenerate, and its fitness and inlier RMSE pass the thresholds; a
group test (:func:`consistent_loops`) then drops closures that disagree with their neighbours
about the drift (aliasing in corridors and rows of doors), and after each optimisation closures
the optimum still violates by more than a gate are removed and the round solved again.
:func:`pose_graph_slam` runs search → optimise rounds on the keyframes of a
:class:`SequentialOdometry` and carries every scan along with its keyframe.

Based on: Lu & Milios, "Globally consistent range scan alignment for environment mapping" (1997);
Grisetti et al., "A tutorial on graph-based SLAM" (2010); Kümmerle et al., "g2o" (ICRA 2011) for the
SE(2) edge error; Sünderhauf & Protzel (2012) for robust loop edges; Olson, "Recognizing places
using spectrally clustered local matches" (2009) for group-consistent loop acceptance.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from ..losses import AbstractLoss, CauchyLoss
from .. import geometry
from ..errors import InputError, check_array
from ..scan import LaserScan
from ._odometry import SequentialOdometry, _plicp_config, _progress, _take, relative_poses
from ._plicp import plicp_batch
from ._result import RESULTS

__all__ = [
    "PoseGraph",
    "PoseGraphResult",
    "make_pose_graph",
    "edge_residuals",
    "optimize_pose_graph",
    "find_loop_closures",
    "consistent_loops",
    "pose_graph_slam",
    "SlamResult",
]


class PoseGraph(eqx.Module):
    """Edges of a 2D pose graph (fixed capacity; padding edges have ``valid = False``).

    Attributes:
        i, j: (E,) node indices of each edge (the motion T_i⁻¹ T_j is measured).
        z: (E, 3) the measured motion ``(x, y, θ)`` (m, rad).
        sqrt_info: (E, 3, 3) a square root U of the information, UᵀU = Σ⁻¹.
        loop: (E,) the edge is a loop closure (robust loss).
        valid: (E,) the edge takes part.
    """

    i: Int[Array, " e"]
    j: Int[Array, " e"]
    z: Float[Array, "e 3"]
    sqrt_info: Float[Array, "e 3 3"]
    loop: Bool[Array, " e"]
    valid: Bool[Array, " e"]


def make_pose_graph(i, j, z, covariance, loop, *, covariance_floor=(1e-4, 1e-4, 1e-4)) -> PoseGraph:
    """Build a :class:`PoseGraph` from edge lists (host side).

    Args:
        i, j: (E,) node indices.
        z: (E, 3) measured motions T_i⁻¹ T_j.
        covariance: (E, 3, 3) their covariances; non-finite entries are replaced by the floor.
        loop: (E,) which edges are loop closures.
        covariance_floor: (3,) variances (m², m², rad²) added to every covariance's diagonal: the
            matcher's covariance reflects the sensor noise only, not model errors (a floor keeps
            a too-confident edge from dominating).

    Returns:
        :class:`PoseGraph` of host (NumPy, float64) arrays.
    """
    i = np.asarray(check_array(i, "i", shape=(None,), dtype="int"), np.int32)
    e = i.shape[0]
    j = np.asarray(check_array(j, "j", shape=(e,), dtype="int"), np.int32)
    z = np.asarray(check_array(z, "z", shape=(e, 3)), np.float64)
    cov = np.asarray(check_array(covariance, "covariance", shape=(e, 3, 3), finite=False), np.float64)
    loop = np.asarray(check_array(loop, "loop", shape=(e,), dtype="bool"), bool)
    floor = np.asarray(covariance_floor, np.float64)
    if floor.shape != (3,) or not np.all(floor > 0):
        raise InputError(f"covariance_floor: expected 3 positive variances, got {covariance_floor!r}")
    bad = ~np.all(np.isfinite(cov), axis=(1, 2))
    cov = np.where(bad[:, None, None], 0.0, cov)
    cov = 0.5 * (cov + np.swapaxes(cov, 1, 2)) + np.diag(floor)[None]
    # whitening from the eigen-decomposition (robust to matrices that rounding left slightly
    # indefinite): U = Λ^(−1/2) Vᵀ, so UᵀU = Σ⁻¹; eigenvalues below the floor are raised to it
    lam, V = np.linalg.eigh(cov)
    lam = np.maximum(lam, floor.min())
    U = np.swapaxes(V, 1, 2) / np.sqrt(lam)[:, :, None]
    return PoseGraph(i=i, j=j, z=z, sqrt_info=U, loop=loop, valid=np.ones(e, bool))


def _edge_error(pi, pj, z):
    """e_ij (module docstring) of one edge: poses pi, pj (3,), measured motion z (3,)."""
    c, s = jnp.cos(pi[2]), jnp.sin(pi[2])
    dx, dy = pj[0] - pi[0], pj[1] - pi[1]
    lx_, ly_ = c * dx + s * dy, -s * dx + c * dy
    cz, sz = jnp.cos(z[2]), jnp.sin(z[2])
    ex0, ey0 = lx_ - z[0], ly_ - z[1]
    et = pj[2] - pi[2] - z[2]
    return jnp.stack([cz * ex0 + sz * ey0, -sz * ex0 + cz * ey0, jnp.arctan2(jnp.sin(et), jnp.cos(et))])


def edge_residuals(poses: Float[Array, "n 3"], graph: PoseGraph) -> Float[Array, "e 3"]:
    """Whitened edge errors r = U e_ij (module docstring), no robust loss; zero for invalid edges."""
    e = jax.vmap(_edge_error)(poses[graph.i], poses[graph.j], graph.z)
    r = jnp.einsum("eab,eb->ea", graph.sqrt_info, e)
    return jnp.where(graph.valid[:, None], r, 0.0)


def _residuals(u, args):
    """Residuals in the preconditioned variables: pose k = y0_k + C_k u_k (first pose fixed)."""
    p0, y0, C, graph, loss, scale = args
    y = y0 + jnp.einsum("nab,nb->na", C, u)
    poses = jnp.concatenate([p0[None], y], axis=0)
    r = edge_residuals(poses, graph)
    if loss is not None:
        # the loss at scale c: c · ρ̃(r / c) (equals the loss with delta · c for Huber/Cauchy)
        r = jnp.where(graph.loop[:, None], scale * loss(r / scale, axis=-1), r)
    return r


def _block_jacobi(poses, graph: PoseGraph):
    """C_k with C_kᵀ B_k C_k = I, B_k = Σ_edges J_kᵀ J_k the 3×3 diagonal block of JᵀJ at node k.

    The change of variables y_k = y0_k + C_k u_k is block-Jacobi preconditioning of the CG steps
    (the normal matrix in u has identity diagonal blocks), done matrix-free.
    """
    n = poses.shape[0]

    def one(pi, pj, z, U):
        e = PoseGraph(i=jnp.zeros(1, jnp.int32), j=jnp.ones(1, jnp.int32), z=z[None], sqrt_info=U[None],
                      loop=jnp.zeros(1, bool), valid=jnp.ones(1, bool))
        return jax.jacfwd(lambda a, b: edge_residuals(jnp.stack([a, b]), e)[0], argnums=(0, 1))(pi, pj)

    Ji, Jj = jax.vmap(one)(poses[graph.i], poses[graph.j], graph.z, graph.sqrt_info)
    v = graph.valid[:, None, None]
    Bi = jnp.where(v, jnp.einsum("eab,eac->ebc", Ji, Ji), 0.0)
    Bj = jnp.where(v, jnp.einsum("eab,eac->ebc", Jj, Jj), 0.0)
    B = jnp.zeros((n, 3, 3), poses.dtype).at[graph.i].add(Bi).at[graph.j].add(Bj)
    lam, V = jnp.linalg.eigh(B)
    lam = jnp.maximum(lam, 1e-12 * jnp.maximum(lam[:, -1:], 1e-300))
    return (V / jnp.sqrt(lam)[:, None, :])[1:]


class PoseGraphResult(eqx.Module):
    """The optimised graph.

    Attributes:
        poses: (N, 3) optimised ``(x, y, θ)``, the first pose unchanged.
        cost_initial, cost_final: ½ Σ ‖r‖² (robustified at the first and last annealing scale)
            before and after.
        steps: Gauss–Newton steps (all annealing stages).
        successful: the last solve met its tolerance.
    """

    poses: Float[Array, "n 3"]
    cost_initial: Float[Array, ""]
    cost_final: Float[Array, ""]
    steps: Int[Array, ""]
    successful: Bool[Array, ""]


@eqx.filter_jit
def _solve(poses, graph, loss, scale, rtol, atol, max_steps, cg_steps, cg_rtol):
    C = _block_jacobi(poses, graph)
    args = (poses[0], poses[1:], C, graph, loss, scale)
    solver = optx.GaussNewton(
        rtol=rtol, atol=atol, linear_solver=lx.Normal(lx.CG(rtol=cg_rtol, atol=cg_rtol * 1e-3, max_steps=cg_steps))
    )
    u0 = jnp.zeros_like(poses[1:])
    sol = optx.least_squares(_residuals, solver, u0, args=args, max_steps=max_steps, throw=False)
    u = jnp.where(jnp.all(jnp.isfinite(sol.value)), sol.value, u0)
    cost0 = 0.5 * jnp.sum(_residuals(u0, args) ** 2)
    cost1 = 0.5 * jnp.sum(_residuals(u, args) ** 2)
    y = poses[1:] + jnp.einsum("nab,nb->na", C, u)
    out = jnp.concatenate([poses[:1], y], axis=0)
    return out, cost0, cost1, sol.stats["num_steps"], sol.result == optx.RESULTS.successful


def _robust_edge(pi, pj, z, U, loop, loss, scale):
    r = U @ _edge_error(pi, pj, z)
    if loss is None:
        return r
    return jnp.where(loop, scale * loss(r / scale, axis=-1), r)


@eqx.filter_jit
def _linearize(poses, graph, loss, scale):
    """Robustified residuals (E, 3) and their 3×3 Jacobian blocks w.r.t. pose i and pose j."""

    def one(pi, pj, z, U, loop):
        f = lambda a, b: _robust_edge(a, b, z, U, loop, loss, scale)
        return f(pi, pj), *jax.jacfwd(f, argnums=(0, 1))(pi, pj)

    r, Ji, Jj = jax.vmap(one)(poses[graph.i], poses[graph.j], graph.z, graph.sqrt_info, graph.loop)
    v = graph.valid
    return jnp.where(v[:, None], r, 0.0), jnp.where(v[:, None, None], Ji, 0.0), jnp.where(v[:, None, None], Jj, 0.0)


@eqx.filter_jit
def _cost(poses, graph, loss, scale):
    r = jax.vmap(lambda pi, pj, z, U, loop: _robust_edge(pi, pj, z, U, loop, loss, scale))(
        poses[graph.i], poses[graph.j], graph.z, graph.sqrt_info, graph.loop
    )
    return 0.5 * jnp.sum(jnp.where(graph.valid[:, None], r, 0.0) ** 2)


def _solve_sparse(P, graph, loss, scale, rtol, atol, max_steps):
    """Levenberg–Marquardt with sparse direct steps on the host (first pose fixed).

    Each step factorises the sparse normal matrix JᵀJ + λ diag(JᵀJ) (3×3 blocks on the edges'
    node pairs; a chain plus loops, so the factor stays sparse) with SuperLU; residuals and
    Jacobian blocks come from one jitted, vmapped JAX call.
    """
    import scipy.sparse as sp
    from scipy.sparse.linalg import splu

    n = P.shape[0]
    gi, gj = np.asarray(graph.i), np.asarray(graph.j)
    # block (a, b) → the 9 (row, col) entries of the 3N × 3N normal matrix
    ar = np.arange(3)
    rows_blk = lambda a: (3 * a[:, None, None] + ar[None, :, None]) + 0 * ar[None, None, :]
    cols_blk = lambda b: (3 * b[:, None, None] + ar[None, None, :]) + 0 * ar[None, :, None]
    rows = np.concatenate([rows_blk(gi), rows_blk(gi), rows_blk(gj), rows_blk(gj)]).ravel()
    cols = np.concatenate([cols_blk(gi), cols_blk(gj), cols_blk(gi), cols_blk(gj)]).ravel()
    keep = (rows >= 3) & (cols >= 3)
    lam, steps, ok = 1e-6, 0, False
    cost = float(_cost(P, graph, loss, scale))
    cost0 = cost
    for _ in range(max_steps):
        r, Ji, Jj = (np.asarray(v) for v in jax.device_get(_linearize(P, graph, loss, scale)))
        blocks = np.concatenate([
            np.einsum("eka,ekb->eab", Ji, Ji), np.einsum("eka,ekb->eab", Ji, Jj),
            np.einsum("eka,ekb->eab", Jj, Ji), np.einsum("eka,ekb->eab", Jj, Jj),
        ]).ravel()
        H = sp.coo_matrix((blocks[keep], (rows[keep] - 3, cols[keep] - 3)), shape=(3 * n - 3, 3 * n - 3)).tocsc()
        g = np.zeros(3 * n)
        np.add.at(g, (3 * gi[:, None] + ar[None, :]).ravel(), np.einsum("eka,ek->ea", Ji, r).ravel())
        np.add.at(g, (3 * gj[:, None] + ar[None, :]).ravel(), np.einsum("eka,ek->ea", Jj, r).ravel())
        g = g[3:]
        d = np.maximum(H.diagonal(), 1e-12)
        while True:
            steps += 1
            delta = splu((H + sp.diags(lam * d)).tocsc()).solve(-g)
            trial = P.at[1:].add(jnp.asarray(delta.reshape(-1, 3)))
            trial = trial.at[:, 2].set(jnp.arctan2(jnp.sin(trial[:, 2]), jnp.cos(trial[:, 2])))
            c_new = float(_cost(trial, graph, loss, scale))
            if np.isfinite(c_new) and c_new <= cost:
                lam = max(lam / 10.0, 1e-12)
                break
            lam *= 10.0
            if lam > 1e8:
                return P, cost0, cost, steps, ok
        P, decrease, cost = trial, cost - c_new, c_new
        if decrease <= rtol * cost + atol or np.max(np.abs(delta)) <= atol:
            ok = True
            break
    return P, cost0, cost, steps, ok


def optimize_pose_graph(
    poses,
    graph: PoseGraph,
    *,
    loss: AbstractLoss | None = CauchyLoss(delta=3.0),
    rtol: float = 1e-7,
    atol: float = 1e-7,
    max_steps: int = 20,
    cg_steps: int | None = None,
    cg_rtol: float | None = None,
    anneal: tuple[float, ...] = (30.0, 5.0, 1.0),
    linear_solver: str = "sparse",
) -> PoseGraphResult:
    """Optimise a pose graph (first pose fixed): sparse direct or matrix-free CG Gauss–Newton steps.

    ``linear_solver="cg"``: optimistix Gauss–Newton whose steps are lineax CG on the normal
    equations, block-Jacobi preconditioned, the Jacobian never formed (memory O(nodes + edges)).
    CG's iteration count grows with the graph's diameter (a chain of N poses has a normal matrix
    of condition ~N², so ~N iterations per step), which makes it impractical beyond a few hundred
    poses. ``linear_solver="sparse"`` (default): Levenberg–Marquardt on the same robustified
    residuals, the Jacobian blocks from one jitted JAX call, each step a SuperLU factorisation of
    the sparse normal matrix on the host (outside ``jit``): a pose graph is a chain plus a few
    loops, so the factor stays sparse and a step over thousands of poses takes milliseconds.
    Both minimise the same cost and reach the same optimum.

    Args:
        poses: (N, 3) initial ``(x, y, θ)`` of every node.
        graph: the edges (:class:`PoseGraph`).
        loss: robust loss on the whitened loop-closure residuals (units of σ); ``None`` for plain
            least squares. Non-loop edges are always plain.
        rtol, atol: tolerances (optimistix's on the poses and the cost for CG; for the sparse
            solver: stop when the cost falls by less than rtol · cost + atol, or a step is below atol).
        max_steps: Gauss–Newton steps (per annealing stage).
        cg_steps: conjugate-gradient iterations per step; default 50 · N.
        cg_rtol: relative tolerance of each CG solve (default 1e-4: inexact Gauss–Newton steps,
            the outer iteration converges to the same cost; a CG solve that cannot reach its
            tolerance within ``cg_steps`` ends the Gauss–Newton run).
        anneal: scale factors c of the robust loss, applied as c · ρ̃(r/c) (the loss with its
            ``delta`` times c, for Huber and Cauchy), one warm-started solve each: a loop that disagrees with drifted odometry by hundreds of σ
            would be discarded by the final scale from the start; a wide scale first lets the
            consistent closures pull the graph in, the final scale then down-weights the rest.
        linear_solver: ``"sparse"`` or ``"cg"`` (above).

    Returns:
        :class:`PoseGraphResult` (host float64 arrays; the solve runs in float64 whatever the JAX
        default). A solve that produced non-finite values returns the input poses.

    Raises:
        InputError: malformed poses, an edge index out of range or an unknown solver.
    """
    if linear_solver not in ("sparse", "cg"):
        raise InputError(f"linear_solver: expected 'sparse' or 'cg', got {linear_solver!r}")
    P = check_array(poses, "poses", shape=(None, 3))
    n = P.shape[0]
    if n < 2:
        raise InputError(f"poses: need at least 2 nodes, got {n}")
    if not isinstance(graph, PoseGraph):
        raise InputError(f"graph: expected a PoseGraph, got {type(graph).__name__}")
    gi, gj = np.asarray(graph.i), np.asarray(graph.j)
    if gi.size and (gi.min() < 0 or gj.min() < 0 or gi.max() >= n or gj.max() >= n):
        raise InputError(f"graph: edge node index out of range for {n} poses")
    steps_cg = 50 * n if cg_steps is None else int(cg_steps)
    # Solved in float64 whatever the JAX default: absolute coordinates over a building at mm
    # resolution, and CG on a chain of thousands of poses, do not converge in float32.
    with jax.enable_x64(True):
        g64 = jax.tree.map(lambda v: jnp.asarray(np.asarray(v)), graph)
        g64 = eqx.tree_at(lambda g: (g.z, g.sqrt_info), g64, (g64.z.astype(jnp.float64), g64.sqrt_info.astype(jnp.float64)))
        P64 = jnp.asarray(np.asarray(P, np.float64))
        tol = 1e-4 if cg_rtol is None else float(cg_rtol)
        scales = (1.0,) if loss is None else tuple(anneal)
        c0, steps = None, 0
        for scale in scales:
            sc = jnp.asarray(scale, jnp.float64)
            if linear_solver == "sparse":
                P64, c0_k, c1, st, ok = _solve_sparse(P64, g64, loss, sc, rtol, atol, int(max_steps))
            else:
                P64, c0_k, c1, st, ok = _solve(P64, g64, loss, sc, rtol, atol, int(max_steps), steps_cg, tol)
            c0 = c0_k if c0 is None else c0
            steps += int(st)
        out, c0, c1, ok = jax.device_get((P64, c0, c1, ok))
    return PoseGraphResult(poses=out, cost_initial=c0, cost_final=c1, steps=steps, successful=ok)


def find_loop_closures(
    scans: LaserScan,
    poses,
    *,
    radius: float = 3.0,
    max_angle: float = 1.0,
    min_separation: int = 3,
    max_candidates: int = 8,
    min_fitness: float = 0.6,
    max_rmse: float = 0.05,
    exclude=None,
    coarse_distance: float = 1.5,
    coarse_window: float = 0.2,
    chunk_size: int = 256,
    progress: bool = False,
    **options,
):
    """Loop-closure edges between scans whose estimated poses come back close in space.

    Candidates are pairs (a, b), b − a > ``min_separation``, with ‖t_a − t_b‖ ≤ ``radius`` and
    |θ_a − θ_b| ≤ ``max_angle`` (the nearest ``max_candidates`` per scan b). Each is verified by
    PL-ICP from the estimated relative pose (vmapped in chunks), coarse to fine: a first match with
    a wide basin (``coarse_distance``, a search window of ``coarse_window`` rad) absorbs the drift
    accumulated around the loop, a second with the given options refines it; it is kept when the result is
    ``success`` or ``max_steps`` (not degenerate, not failed), fitness ≥ ``min_fitness`` and inlier
    RMSE ≤ ``max_rmse``.

    Args:
        scans: (K, B) the scans (e.g. keyframes).
        poses: (K, 3) their estimated poses.
        radius: search radius (m). 3 m: the drift of the sequential odometry before a loop closes
            can exceed 1.5 m (Intel log: a 3 m offset at the end left the last revisit unfound
            with 1.5 m; graph error 0.0173–0.0185 m for 2.5–4 m).
        max_angle: largest heading difference (rad).
        min_separation: smallest index gap of a candidate pair.
        max_candidates: candidates kept per scan (nearest first).
        min_fitness, max_rmse: acceptance thresholds.
        exclude: optional set of (a, b) pairs not to try again.
        coarse_distance: max correspondence distance of the coarse stage (m).
        coarse_window: half-width of the coarse stage's bearing search window (rad).
        chunk_size: pairs per compiled call.
        progress: show a progress bar.
        **options: :class:`PLICPConfig` fields for the verification.

    Returns:
        ``(a, b, z, covariance, fitness, tried)``: host arrays of the accepted edges
        (z = T_a⁻¹ T_b), and ``tried`` (M, 2) every candidate pair that was verified.
    """
    P = np.asarray(check_array(poses, "poses", shape=(None, 3)), np.float64)
    k = P.shape[0]
    if scans.ranges.shape[0] != k:
        raise InputError(f"scans/poses: {scans.ranges.shape[0]} scans but {k} poses")
    cfg = _plicp_config(dict(options))
    done = set() if exclude is None else set(exclude)
    pa, pb = [], []
    for b in range(min_separation + 1, k):
        a = np.arange(0, b - min_separation)
        d = np.hypot(P[a, 0] - P[b, 0], P[a, 1] - P[b, 1])
        dth = np.abs(np.arctan2(np.sin(P[a, 2] - P[b, 2]), np.cos(P[a, 2] - P[b, 2])))
        sel = a[(d <= radius) & (dth <= max_angle)]
        if sel.size:
            order = np.argsort(np.hypot(P[sel, 0] - P[b, 0], P[sel, 1] - P[b, 1]))[:max_candidates]
            for ai in sel[order]:
                if (int(ai), b) not in done:
                    pa.append(int(ai))
                    pb.append(b)
    empty = (np.zeros(0, int), np.zeros(0, int), np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros(0), np.zeros((0, 2), int))
    if not pa:
        return empty
    pa_, pb_ = np.asarray(pa), np.asarray(pb)
    x0 = relative_poses(P[pa_], P[pb_])
    m = pa_.shape[0]
    size = min(chunk_size, m)
    outs = []
    inc = float(np.abs(np.asarray(scans.angle_increment).reshape(-1)[0]))
    coarse = dataclasses.replace(
        cfg,
        max_correspondence_distance=max(cfg.max_correspondence_distance, coarse_distance),
        window=max(cfg.window, int(math.ceil(coarse_window / inc))),
    )
    with _progress(m, progress, "loop closures") as bar:
        for lo in range(0, m, size):
            idx = np.minimum(np.arange(lo, lo + size), m - 1)
            a_, b_ = _take(scans, pa_[idx]), _take(scans, pb_[idx])
            first = plicp_batch(a_, b_, init=jnp.asarray(x0[idx], scans.ranges.dtype), config=coarse)
            res = plicp_batch(a_, b_, init=geometry.se2_xytheta(first.T), config=cfg)
            n_real = min(lo + size, m) - lo
            outs.append(jax.tree.map(lambda v: np.asarray(v)[:n_real], res))
            bar.update(n_real)
    res = jax.tree.map(lambda *v: np.concatenate(v), *outs)
    uc = np.asarray(res.T.unit_complex_xy, np.float64)
    T = np.concatenate([uc[:, 2:4], np.arctan2(uc[:, 1], uc[:, 0])[:, None]], axis=1)
    code = res.result
    ok = ((code == RESULTS.success) | (code == RESULTS.max_steps)) & (res.fitness >= min_fitness) & (res.inlier_rmse <= max_rmse)
    tried = np.stack([pa_, pb_], axis=-1)
    return pa_[ok], pb_[ok], T[ok], np.asarray(res.covariance)[ok], np.asarray(res.fitness)[ok], tried


def consistent_loops(a, b, z, poses, *, window: int = 8, tol_translation: float = 0.15, tol_angle: float = 0.05):
    """Which loop closures agree with their neighbours (a group test against repeated structure).

    With locally consistent odometry poses P (drift grows slowly along the path), a closure
    (a, b, z) implies the correction E = (P_b)⁻¹ P_a z of pose b (in b's frame); closures whose
    ends both lie within ``window`` nodes of each other see nearly the same drift, so their
    corrections agree when both are right. A closure is kept when at least half of its
    neighbours (itself included) agree with it within ``tol_translation`` (m) and ``tol_angle``
    (rad); a wrong match in a corridor or a row of identical doors disagrees with the rest of
    its group by the aliasing offset.

    Args:
        a, b: (L,) node indices of the closures.
        z: (L, 3) measured motions T_a⁻¹ T_b.
        poses: (K, 3) odometry-chained node poses (not optimised: locally consistent).
        window: neighbourhood in node indices, at both ends.
        tol_translation, tol_angle: agreement tolerances.

    Returns:
        (L,) bool mask of the closures to keep.
    """
    a = np.asarray(a, np.int64)
    b = np.asarray(b, np.int64)
    Z = np.asarray(z, np.float64).reshape(-1, 3)
    P = np.asarray(poses, np.float64)
    if a.size == 0:
        return np.zeros(0, bool)
    pa = P[a]
    c, s = np.cos(pa[:, 2]), np.sin(pa[:, 2])
    th = pa[:, 2] + Z[:, 2]
    pred_b = np.stack([pa[:, 0] + c * Z[:, 0] - s * Z[:, 1], pa[:, 1] + s * Z[:, 0] + c * Z[:, 1], th], axis=-1)
    E = relative_poses(P[b], pred_b)
    keep = np.ones(a.shape[0], bool)
    for k in range(a.shape[0]):
        nb = np.flatnonzero((np.abs(b - b[k]) <= window) & (np.abs(a - a[k]) <= window))
        d = E[nb] - E[k]
        agree = (np.hypot(d[:, 0], d[:, 1]) <= tol_translation) & (np.abs(np.arctan2(np.sin(d[:, 2]), np.cos(d[:, 2]))) <= tol_angle)
        keep[k] = 2 * int(agree.sum()) >= nb.size
    return keep


class SlamResult(eqx.Module):
    """The output of :func:`pose_graph_slam` (host-side arrays).

    Attributes:
        poses: (N, 3) optimised ``T_world_laser`` of every scan.
        keyframe_poses: (K, 3) optimised keyframe poses.
        loops: (L, 2) keyframe index pairs of the accepted loop closures.
        rounds: search → optimise rounds run.
    """

    poses: np.ndarray
    keyframe_poses: np.ndarray
    loops: np.ndarray
    rounds: int


def pose_graph_slam(
    scans: LaserScan,
    odometry: SequentialOdometry,
    *,
    rounds: int = 2,
    radius: float = 3.0,
    max_angle: float = 1.0,
    min_separation: int = 3,
    max_candidates: int = 8,
    min_fitness: float = 0.6,
    max_rmse: float = 0.05,
    covariance_floor=(1e-4, 1e-4, 3e-5),
    loss: AbstractLoss | None = CauchyLoss(delta=3.0),
    loop_gate: float | None = 10.0,
    group_window: int | None = 8,
    progress: bool = False,
    **options,
) -> SlamResult:
    """Pose-graph SLAM on the keyframes of a sequential odometry run.

    Nodes: the keyframes; edges: each keyframe's match to the keyframe before it (from
    ``odometry``), plus loop closures from :func:`find_loop_closures`, searched again with the
    optimised poses in each of ``rounds`` rounds (closures drift brought out of reach come back
    in reach as the map straightens). Every other scan keeps its matched pose relative to its
    keyframe: T_world_i = T_world_k(i) · T_k(i),i.

    Args:
        scans: (N, B) all scans of the run.
        odometry: the :func:`sequential_odometry` result for ``scans``.
        rounds: search → optimise rounds (≥ 1).
        radius, max_angle, min_separation, max_candidates, min_fitness, max_rmse: loop-closure
            search, see :func:`find_loop_closures`.
        covariance_floor: see :func:`make_pose_graph`.
        loss: robust loss on loop edges (units of σ).
        loop_gate: after each round's optimisation, loop edges whose whitened error ‖U e‖ still
            exceeds this (σ units) are removed for good and the round is solved again without
            them (the robust loss only down-weights a wrong closure; a cluster of consistent
            wrong closures from repeated structure can still bend the graph); ``None`` keeps all.
        group_window: closures are kept only when they agree with their neighbours within this
            many keyframes (:func:`consistent_loops`, on the odometry-chained keyframe poses),
            re-checked each round over all closures so far; ``None`` skips the test.
        progress: progress bars.
        **options: :class:`PLICPConfig` fields for the loop verification.

    Returns:
        :class:`SlamResult`.
    """
    if not isinstance(odometry, SequentialOdometry):
        raise InputError(f"odometry: expected a SequentialOdometry, got {type(odometry).__name__}")
    if rounds < 1:
        raise InputError(f"rounds: must be >= 1, got {rounds}")
    kf = np.asarray(odometry.keyframes)
    kpos = np.asarray(odometry.poses)[kf]
    kscans = _take(scans, kf)
    K = kf.shape[0]
    seq_i = np.asarray(odometry.keyframe_of)[kf[1:]]
    seq_j = np.arange(1, K)
    seq_z = np.asarray(odometry.relative)[kf[1:]]
    seq_c = np.asarray(odometry.covariance)[kf[1:]]
    la, lb = np.zeros(0, int), np.zeros(0, int)
    lz, lc = np.zeros((0, 3)), np.zeros((0, 3, 3))
    tried: set = set()
    poses = kpos
    done_rounds = 0
    n_seq = seq_i.shape[0]

    def build():
        return make_pose_graph(
            np.concatenate([seq_i, la]),
            np.concatenate([seq_j, lb]),
            np.concatenate([seq_z, lz]),
            np.concatenate([seq_c, lc]),
            np.concatenate([np.zeros(n_seq, bool), np.ones(la.shape[0], bool)]),
            covariance_floor=covariance_floor,
        )

    for _ in range(rounds):
        done_rounds += 1
        a, b, z, c, _f, cand = find_loop_closures(
            kscans,
            poses,
            radius=radius,
            max_angle=max_angle,
            min_separation=min_separation,
            max_candidates=max_candidates,
            min_fitness=min_fitness,
            max_rmse=max_rmse,
            exclude=tried,
            progress=progress,
            **options,
        )
        tried |= set(map(tuple, cand.tolist()))
        la, lb = np.concatenate([la, a]), np.concatenate([lb, b])
        lz, lc = np.concatenate([lz, z]), np.concatenate([lc, c])
        if group_window is not None and la.size:
            ok = consistent_loops(la, lb, lz, kpos, window=group_window)
            la, lb, lz, lc = la[ok], lb[ok], lz[ok], lc[ok]
        graph = build()
        res = optimize_pose_graph(poses, graph, loss=loss)
        if loop_gate is not None and la.size:
            with jax.enable_x64(True):
                g64 = jax.tree.map(lambda v: jnp.asarray(np.asarray(v)), graph)
                r = np.asarray(edge_residuals(jnp.asarray(np.asarray(res.poses, np.float64)), g64))[n_seq:]
            keep = np.linalg.norm(r, axis=-1) <= loop_gate
            if not keep.all():
                # closures the optimum disagrees with are wrong matches (repeated structure):
                # drop them for good and solve again from the odometry-chained poses
                la, lb, lz, lc = la[keep], lb[keep], lz[keep], lc[keep]
                res = optimize_pose_graph(poses, build(), loss=loss)
        poses = np.asarray(res.poses, np.float64)
        if a.size == 0:
            break
    # carry every scan along with its keyframe
    kf_of = np.asarray(odometry.keyframe_of)
    rel = np.asarray(odometry.relative)
    base = poses[kf_of]
    c, s = np.cos(base[:, 2]), np.sin(base[:, 2])
    th = base[:, 2] + rel[:, 2]
    carried = np.stack(
        [base[:, 0] + c * rel[:, 0] - s * rel[:, 1], base[:, 1] + s * rel[:, 0] + c * rel[:, 1], np.arctan2(np.sin(th), np.cos(th))],
        axis=-1,
    )
    all_poses = carried
    all_poses[kf] = poses
    return SlamResult(poses=all_poses, keyframe_poses=poses, loops=np.stack([la, lb], axis=-1), rounds=done_rounds)
