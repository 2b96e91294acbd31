"""Scan matching of line-segment sets by a smoothed directional Hausdorff distance (System 1).

Given the segments L₁ of scan 1 (fixed) and L₂ of scan 2 (moving), find T = (dx, dy, dθ) such that
T(L₂) is as close as possible to L₁ under the directional Hausdorff distance

    H(A, B) = max_{a ∈ A} min_{b ∈ B} |a − b|,        A = T(L₂), B = L₁.

The hard max/min is not differentiable and its gradient only sees the single worst point, so the
solve uses a smoothed version, on points aⱼ sampled along the segments of A:

* **soft-min over segments**: δⱼ² = Σₖ wⱼₖ dⱼₖ², wⱼₖ = softmaxₖ(−dⱼₖ²/τ²) — the softmax of the
  log-sum-exp soft-min at temperature τ (m), with dⱼₖ the point-to-segment distance. This
  Boltzmann form of the soft-min is bounded below by the true min, so it is a valid residual; the
  plain log-sum-exp value −τ² log Σₖ exp(−dⱼₖ²/τ²) is biased low by up to τ² log K and goes
  negative;
* **power mean over sample points**: H_{τ,p} = (Σⱼ ωⱼ δⱼᵖ / Σⱼ ωⱼ)^{1/p} (ωⱼ the segment length each
  sample stands for), which tends to the max as p → ∞ and to H as τ → 0, p → ∞
  (:func:`soft_hausdorff`). The least-squares solve uses p = 2 with a robust loss ρ on δⱼ²: the
  maximum-likelihood choice for Gaussian residuals that lets the parts of L₂ that scan 1 did not
  see (a larger p would weight exactly those) drop out;
* **annealing**: a sequence of stages with decreasing temperature and robust scale, each a
  Levenberg–Marquardt solve (optimistix) warm-started from the previous one: wide basins first
  (a large τ averages over nearby walls), sharp assignment last.

The residual vector is rⱼ = √(ω̄ⱼ φ(δⱼ²)) δⱼ, one per sample, with φ(s) = ρ(s)/s (the robust
rewrite of ``jfusion.calib``'s losses) and ω̄ⱼ = ωⱼ/Σω, so that ½ Σ r² = ½ Σⱼ ω̄ⱼ ρ(δⱼ²) — the
smoothed objective. With sharp weights ∂δⱼ/∂T is the normal of the nearest segment, so
Gauss–Newton sees point-to-line geometry inside a segment and point-to-point beyond its ends. The parameters are the plain (x, y, θ) of T.

After convergence the result carries the true directional Hausdorff distance (hard max/min on
samples including the end points), the length-weighted inlier share and RMS, and a Gauss–Newton
covariance from point-to-line residuals of the inlier samples (segment end points of laser scans
are not features: a corridor has no information along its axis and is flagged ``degenerate``).

Based on: the seed paper, "Fusion of range and visual data for the extraction of scene structure
information" (the Hausdorff scan matcher on line segments, refs. [1, 7] there: Huttenlocher et
al., "Comparing images using the Hausdorff distance", PAMI 1993); soft-min annealing as in
Gold et al., "New algorithms for 2D and 3D point matching" (1998).
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx
from jaxtyping import Array, Bool, Float

from ..losses import AbstractLoss, CauchyLoss
from ..errors import InputError
from ..geometry import SE2
from ..lines import Segments
from ._result import RESULTS, RegistrationResult2D, gauss_newton_covariance

__all__ = [
    "AnnealSchedule",
    "sample_segments",
    "point_segment_sqdist",
    "hausdorff_distance",
    "soft_hausdorff",
    "match_hausdorff",
]


@dataclasses.dataclass(frozen=True, kw_only=True)
class AnnealSchedule:
    """Stages of the annealed solve: temperature τ and robust-loss scale c per stage (m).

    The defaults go from a 0.4 m soft assignment (captures ±0.2 m / ±5° guesses in rooms) to
    5 mm, with the robust scale from 1 m down to 5 cm (a few σ of the SICK PLS's segment noise).
    """

    temperatures: tuple[float, ...] = (0.4, 0.15, 0.05, 0.02)
    loss_scales: tuple[float, ...] = (1.0, 0.4, 0.15, 0.05)
    steps_per_stage: int = 30

    def __post_init__(self):
        t, c = tuple(self.temperatures), tuple(self.loss_scales)
        if not t or len(t) != len(c):
            raise InputError(f"AnnealSchedule: need as many temperatures as loss scales (≥ 1), got {len(t)}, {len(c)}")
        if not all(math.isfinite(v) and v > 0 for v in t + c):
            raise InputError("AnnealSchedule: temperatures and loss scales must be finite and > 0")
        if not (isinstance(self.steps_per_stage, int) and self.steps_per_stage >= 1):
            raise InputError(f"AnnealSchedule.steps_per_stage: must be an int >= 1, got {self.steps_per_stage!r}")


# --------------------------------------------------------------------------------------------------
# Geometry kernels (broadcasting over leading axes)


def sample_segments(
    segments: Segments, n: int, *, include_ends: bool = False
) -> tuple[Float[Array, "m 2"], Float[Array, " m"], Bool[Array, " m"]]:
    """``n`` points on each segment slot: (K·n, 2) points, (K·n,) length weights, (K·n,) mask.

    ``include_ends=False`` uses the midpoints of n equal pieces (tᵢ = (i + ½)/n, each standing for
    length/n); ``True`` uses tᵢ = i/(n − 1), end points included (for the hard Hausdorff).
    """
    if include_ends:
        t = jnp.linspace(0.0, 1.0, n, dtype=segments.endpoints.dtype)
    else:
        t = (jnp.arange(n, dtype=segments.endpoints.dtype) + 0.5) / n
    a = segments.endpoints[:, 0, :]
    b = segments.endpoints[:, 1, :]
    pts = a[:, None, :] + t[None, :, None] * (b - a)[:, None, :]
    w = jnp.broadcast_to((segments.lengths() / n)[:, None], (segments.capacity, n))
    m = jnp.broadcast_to(segments.valid[:, None], (segments.capacity, n))
    return pts.reshape(-1, 2), jnp.where(m, w, 0.0).reshape(-1), m.reshape(-1)


def sample_by_length(segments: Segments, n: int) -> tuple[Float[Array, "n 2"], Float[Array, " n"], Bool[Array, " n"]]:
    """``n`` points spread evenly over the total length L of the valid segments (midpoint rule).

    Sample j sits at arc length sⱼ = (j + ½) L/n along the valid segments laid end to end, and
    stands for L/n of length: a fixed count per unit length that spends no samples on padding
    slots. Returns (n, 2) points, (n,) weights L/n, and an (n,) mask (all False when L = 0).
    """
    pts, w, m, _ = _arc_samples(segments, n)
    return pts, w, m


def _arc_samples(segments: Segments, n: int):
    """:func:`sample_by_length` plus the slot index of each sample."""
    lengths = segments.lengths()
    cum = jnp.cumsum(lengths)
    total = cum[-1]
    s = (jnp.arange(n, dtype=lengths.dtype) + 0.5) * (total / n)
    k = jnp.clip(jnp.searchsorted(cum, s, side="right"), 0, segments.capacity - 1)
    start = cum[k] - lengths[k]
    lk = lengths[k]
    t = jnp.clip((s - start) / jnp.where(lk > 0, lk, 1.0), 0.0, 1.0)
    a = segments.endpoints[k, 0, :]
    b = segments.endpoints[k, 1, :]
    pts = a + t[:, None] * (b - a)
    m = jnp.broadcast_to(total > 0, (n,)) & segments.valid[k]
    return pts, jnp.where(m, total / n, 0.0), m, k


def _closest_xy(px, py, ax, ay, bx, by):
    """Nearest point (qx, qy) to p on the segment a–b, by components (arrays broadcast); a when a = b.

    q = a + t (b − a), t = clip((p − a)·(b − a)/|b − a|², 0, 1), with the division guarded
    (double ``where``) so that degenerate segments have finite gradients. Written by components:
    XLA on CPU runs reductions over a trailing axis of size 2 as slow separate loops.
    """
    ex, ey = bx - ax, by - ay
    ee = ex * ex + ey * ey
    ok = ee > jnp.finfo(ee.dtype).tiny
    t = jnp.clip(((px - ax) * ex + (py - ay) * ey) / jnp.where(ok, ee, 1.0), 0.0, 1.0)
    t = jnp.where(ok, t, 0.0)
    return ax + t * ex, ay + t * ey


def point_segment_sqdist(p: Float[Array, "*b 2"], a: Float[Array, "*b 2"], b: Float[Array, "*b 2"]) -> Float[Array, "*b"]:
    """Squared distance from p to the segment a–b (m²), broadcasting over leading axes.

    d² = |p − (a + t (b − a))|², t = clip((p − a)·(b − a)/|b − a|², 0, 1): continuously
    differentiable in p, a, b (the squared distance to a convex set), also for a = b.
    """
    qx, qy = _closest_xy(p[..., 0], p[..., 1], a[..., 0], a[..., 1], b[..., 0], b[..., 1])
    dx, dy = p[..., 0] - qx, p[..., 1] - qy
    return dx * dx + dy * dy


def _pairwise_sqdist(px: Float[Array, " m"], py: Float[Array, " m"], segments: Segments) -> Float[Array, "m k"]:
    """(M, K) squared distances of every point to every segment slot (inf for padding slots)."""
    e = segments.endpoints
    qx, qy = _closest_xy(px[:, None], py[:, None], e[None, :, 0, 0], e[None, :, 0, 1], e[None, :, 1, 0], e[None, :, 1, 1])
    dx, dy = px[:, None] - qx, py[:, None] - qy
    return jnp.where(segments.valid[None, :], dx * dx + dy * dy, jnp.inf)


def _apply(y: Float[Array, "3"], px: Float[Array, " m"], py: Float[Array, " m"]):
    """T(x, y, θ) applied to points by components: R(θ) p + (x, y)."""
    c, s = jnp.cos(y[2]), jnp.sin(y[2])
    return c * px - s * py + y[0], s * px + c * py + y[1]


def _check_segments(s, name: str) -> None:
    if not isinstance(s, Segments):
        raise InputError(f"{name}: expected jfusion.lines.Segments, got {type(s).__name__}")
    if s.endpoints.ndim != 3:
        raise InputError(
            f"{name}: expected one segment set (K, 2, 2), got endpoints of shape {s.endpoints.shape}; "
            "vmap over batches"
        )


# --------------------------------------------------------------------------------------------------
# Distances


@eqx.filter_jit
def hausdorff_distance(
    A: Segments, B: Segments, *, T: SE2 | None = None, samples_per_segment: int = 64
) -> Float[Array, ""]:
    """True directional Hausdorff distance H(T(A), B) = max_{a ∈ T(A)} min_{b ∈ B} |a − b| (m).

    The max runs over ``samples_per_segment`` points per segment of A, end points included; since
    the distance to B is 1-Lipschitz in a, the result is within half a sample spacing,
    max length / (2 (n − 1)), below the continuous value. The min over B is exact (point to
    segment). 0 when A has no valid segment, ``inf`` when A has one but B none.

    Args:
        A: the moving set (frame 2).
        B: the fixed set (frame 1).
        T: ``T_1_2`` applied to A first; identity when ``None``.
        samples_per_segment: n ≥ 2.
    """
    _check_segments(A, "A")
    _check_segments(B, "B")
    if samples_per_segment < 2:
        raise InputError(f"samples_per_segment: must be >= 2, got {samples_per_segment}")
    pts, _, m = sample_segments(A, samples_per_segment, include_ends=True)
    if T is not None:
        pts = T.apply(pts)
    dmin2 = jnp.min(_pairwise_sqdist(pts[:, 0], pts[:, 1], B), axis=1)
    dmax2 = jnp.max(jnp.where(m, dmin2, -jnp.inf))
    dmax2 = jnp.where(jnp.any(m), dmax2, 0.0)  # max over an empty A: 0; an empty B leaves inf
    ok = jnp.isfinite(dmax2) & (dmax2 > 0)
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, dmax2, 1.0)), jnp.where(jnp.isfinite(dmax2), 0.0, jnp.inf))


def _soft_sq(px, py, ax, ay, bx, by, valid, tau):
    """Boltzmann soft-min of squared distances of points (px, py) (M,) to candidate segments.

    ax … by: (M, C) or (1, C) candidate end points by component; valid: matching mask. Returns √w
    (M, C), the vectors p − q to the nearest points as (dx, dy) (M, C) each, and δ² = Σ w d² (M,).
    """
    qx, qy = _closest_xy(px[:, None], py[:, None], ax, ay, bx, by)
    dx, dy = px[:, None] - qx, py[:, None] - qy
    d2 = dx * dx + dy * dy
    any_valid = jnp.any(valid, axis=-1, keepdims=True)
    logits = jnp.where(valid, -d2 / (tau * tau), -jnp.inf)
    logits = jnp.where(any_valid, logits, 0.0)  # nothing to match: uniform weights, masked below
    logw = jax.nn.log_softmax(logits, axis=-1)
    w = jnp.where(valid, jnp.exp(logw), 0.0)
    sw = jnp.where(valid, jnp.exp(0.5 * logw), 0.0)  # √w, smooth where w → 0
    delta2 = jnp.sum(w * jnp.where(valid, d2, 0.0), axis=-1)
    return sw, jnp.where(valid, dx, 0.0), jnp.where(valid, dy, 0.0), delta2


@eqx.filter_jit
def soft_hausdorff(
    A: Segments,
    B: Segments,
    y,
    *,
    temperature: float,
    power: float = 2.0,
    n_samples: int = 256,
) -> Float[Array, ""]:
    """Smoothed directional Hausdorff H_{τ,p}(T(A), B) (m), differentiable in y = (x, y, θ).

    H_{τ,p} = (Σⱼ ωⱼ δⱼᵖ / Σⱼ ωⱼ)^{1/p}, δⱼ² = Σₖ softmaxₖ(−dⱼₖ²/τ²) dⱼₖ² over all valid
    segments k of B, for ``n_samples`` points aⱼ of T(A) spread evenly along its segments
    (:func:`sample_by_length`). Tends to the true H as τ → 0 and p → ∞. 0 for an empty A or B.

    Args:
        A, B: moving and fixed segment sets.
        y: (3,) (x, y, θ) of ``T_1_2`` (m, m, rad).
        temperature: τ (m), > 0 (a float or a traced scalar).
        power: p ≥ 1 (a float or a traced scalar).
        n_samples: points sampled along A.
    """
    _check_segments(A, "A")
    _check_segments(B, "B")
    pts, om, m = sample_by_length(A, n_samples)
    y = jnp.asarray(y, pts.dtype)
    temperature = jnp.asarray(temperature, pts.dtype)
    power = jnp.asarray(power, pts.dtype)
    e = B.endpoints[None]
    px, py = _apply(y, pts[:, 0], pts[:, 1])
    *_, delta2 = _soft_sq(px, py, e[..., 0, 0], e[..., 0, 1], e[..., 1, 0], e[..., 1, 1], B.valid[None, :], temperature)
    ok = m & jnp.any(B.valid) & (delta2 > 0)
    dp = jnp.where(ok, jnp.where(ok, delta2, 1.0) ** (power / 2.0), 0.0)
    total = jnp.sum(om)
    mean = jnp.sum(om * dp) / jnp.where(total > 0, total, 1.0)
    pos = mean > 0
    return jnp.where(pos, jnp.where(pos, mean, 1.0) ** (1.0 / power), 0.0)


# --------------------------------------------------------------------------------------------------
# The matcher


def _residuals(y, args):
    """(M, 2C) residuals rⱼ = √ω̄ⱼ · c · loss((√wⱼₖ (T aⱼ − qⱼₖ))ₖ / c): ½Σr² = ½Σ ω̄ⱼ c² ρ(δⱼ²/c²)."""
    px, py, sw_bar, ax, ay, bx, by, cvalid, tau, scale, loss = args
    sw, dx, dy, _ = _soft_sq(*_apply(y, px, py), ax, ay, bx, by, cvalid, tau)
    e = jnp.concatenate([sw * dx, sw * dy], axis=-1)  # |eⱼ|² = δⱼ²
    if loss is not None:
        e = scale * loss(e / scale, axis=-1)
    return sw_bar[:, None] * e


def match_hausdorff(
    segments1: Segments,
    segments2: Segments,
    *,
    init: SE2 | None = None,
    schedule: AnnealSchedule = AnnealSchedule(),
    loss: AbstractLoss | None = CauchyLoss(delta=1.0),
    n_samples: int = 256,
    candidates: int = 4,
    max_correspondence_distance: float = 0.1,
    rtol: float = 1e-6,
    atol: float = 1e-6,
    degeneracy_ratio: float = 1e-3,
) -> RegistrationResult2D:
    """Register two segment sets by annealed, smoothed directional-Hausdorff least squares.

    Finds ``T = T_1_2`` (p1 = T @ p2) minimising the smoothed H(T(L₂), L₁) of the module
    docstring: Levenberg–Marquardt (optimistix) per annealing stage over the plain (x, y, θ) of T.
    Each stage's soft-min runs over the ``candidates`` segments of L₁ nearest to each sample at
    the start of the stage (the others carry weights e^{−d²/τ²} ≈ 0). Compiles once per segment
    capacity (and option values); ``vmap`` it over batches of pairs.

    Args:
        segments1: L₁, the fixed (reference) set, in frame 1.
        segments2: L₂, the moving set, in frame 2.
        init: initial ``T_1_2`` (e.g. from odometry); identity when ``None``.
        schedule: temperatures, robust scales and steps of the stages.
        loss: robust loss on the squared soft distance δⱼ² (a ``jfusion.calib`` loss: Cauchy by
            default, Huber, or ``None`` for plain least squares), applied at the stage's scale c
            as c² ρ(δⱼ²/c²): its ``delta`` is in units of ``schedule.loss_scales``.
        n_samples: points sampled along L₂, evenly per unit length (:func:`sample_by_length`).
        candidates: segments of L₁ in each sample's soft-min (≤ capacity of L₁).
        max_correspondence_distance: a sample of T(L₂) is an inlier when its distance to L₁ is at
            most this (m); used for ``fitness``, ``inlier_rmse`` and the covariance.
        rtol, atol: optimistix tolerances on (x, y, θ) (m, rad) and the cost.
        degeneracy_ratio: see :func:`gauss_newton_covariance`.

    Returns:
        :class:`RegistrationResult2D`, in the inputs' precision (float32 inputs are solved and
        returned in float64 when x64 is enabled); ``result`` is ``empty_input`` when either set has no valid
        segment, ``no_overlap`` when no sample ends within ``max_correspondence_distance``,
        ``degenerate`` for an unobservable direction (corridor), ``max_steps`` when the last stage
        hit its step limit.

    Example:
        >>> res = match_hausdorff(extract_lines(scan1), extract_lines(scan2), init=T_odom)
        >>> p1 = res.T @ p2
    """
    _check_segments(segments1, "segments1")
    _check_segments(segments2, "segments2")
    if init is None:
        init = SE2.identity()
    elif not isinstance(init, SE2):
        raise InputError(f"init: expected a jaxlie SE2 (T_1_2), got {type(init).__name__}")
    # one compiled version whatever the guess's dtype or weak type
    init = SE2(jnp.asarray(init.parameters()).astype(jnp.result_type(float)))
    if not isinstance(schedule, AnnealSchedule):
        raise InputError(f"schedule: expected an AnnealSchedule, got {type(schedule).__name__}")
    if not (isinstance(n_samples, int) and n_samples >= 3):
        raise InputError(f"n_samples: must be an int >= 3, got {n_samples!r}")
    if not (isinstance(candidates, int) and candidates >= 1):
        raise InputError(f"candidates: must be an int >= 1, got {candidates!r}")
    if not max_correspondence_distance > 0:
        raise InputError(f"max_correspondence_distance: must be > 0, got {max_correspondence_distance}")
    return _match(
        segments1,
        segments2,
        init,
        schedule=schedule,
        loss=loss,
        n_samples=n_samples,
        candidates=candidates,
        # traced, so that changing them does not recompile
        max_correspondence_distance=jnp.asarray(max_correspondence_distance, jnp.result_type(float)),
        rtol=float(rtol),
        atol=float(atol),
        degeneracy_ratio=jnp.asarray(degeneracy_ratio, jnp.result_type(float)),
    )


@eqx.filter_jit
def _match(
    segments1: Segments,
    segments2: Segments,
    init: SE2,
    *,
    schedule: AnnealSchedule,
    loss: AbstractLoss | None,
    n_samples: int,
    candidates: int,
    max_correspondence_distance: Float[Array, ""],
    rtol: float,
    atol: float,
    degeneracy_ratio: Float[Array, ""],
) -> RegistrationResult2D:
    # float32 inputs with x64 on are solved in float64: optimistix 0.1.0's LM mixes dtypes there.
    dtype = jnp.promote_types(
        jnp.result_type(segments1.endpoints.dtype, segments2.endpoints.dtype), jnp.result_type(float)
    )
    B = segments1
    n_cand = min(candidates, B.capacity)
    pts, om, m, slot = _arc_samples(segments2, n_samples)
    pts = pts.astype(dtype)
    total = jnp.sum(om)
    sw_bar = jnp.sqrt(om / jnp.where(total > 0, total, 1.0)).astype(dtype)
    y0 = jnp.concatenate([init.translation(), init.rotation().as_radians()[None]]).astype(dtype)

    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol, linear_solver=lx.Normal(lx.Cholesky()))
    stages = (jnp.asarray(schedule.temperatures, dtype), jnp.asarray(schedule.loss_scales, dtype))
    ends = B.endpoints.astype(dtype)

    px, py = pts[:, 0], pts[:, 1]

    def stage(carry, tc):
        y, steps, _ = carry
        tau, scale = tc
        d2 = _pairwise_sqdist(*_apply(y, px, py), B)
        neg, idx = jax.lax.top_k(-d2, n_cand)
        cvalid = m[:, None] & jnp.isfinite(neg)
        args = (px, py, sw_bar, ends[idx, 0, 0], ends[idx, 0, 1], ends[idx, 1, 0], ends[idx, 1, 1], cvalid, tau, scale, loss)
        sol = optx.least_squares(
            _residuals, solver, y, args=args, max_steps=schedule.steps_per_stage, throw=False
        )
        ok = sol.result == optx.RESULTS.successful
        return (sol.value, steps + sol.stats["num_steps"], ok), None

    (y, steps, ok_last), _ = jax.lax.scan(stage, (y0, jnp.zeros((), jnp.int32), jnp.zeros((), bool)), stages)

    # Diagnostics with hard assignment at the solution.
    mx, my = _apply(y, px, py)
    d2 = _pairwise_sqdist(mx, my, B)
    k = jnp.argmin(d2, axis=1)
    dmin2 = jnp.take_along_axis(d2, k[:, None], axis=1)[:, 0]
    inl = m & (dmin2 <= max_correspondence_distance**2)
    w_in = jnp.where(inl, om, 0.0)
    fitness = jnp.sum(w_in) / jnp.where(total > 0, total, 1.0)
    n_in = jnp.sum(w_in)
    inlier_rmse = jnp.sqrt(jnp.sum(w_in * jnp.where(inl, dmin2, 0.0)) / jnp.where(n_in > 0, n_in, 1.0))

    # Point-to-line residuals of the inliers against their nearest segment's line.
    nx, ny = B.normals[k, 0].astype(dtype), B.normals[k, 1].astype(dtype)
    r_pl = nx * (mx - ends[k, 0, 0]) + ny * (my - ends[k, 0, 1])
    c, s = jnp.cos(y[2]), jnp.sin(y[2])
    J = jnp.stack([nx, ny, nx * (-s * px - c * py) + ny * (c * px - s * py)], axis=-1)
    wcov = inl.astype(dtype)
    cnt = jnp.maximum(jnp.sum(wcov), 1.0)
    cx, cy = jnp.sum(mx * wcov) / cnt, jnp.sum(my * wcov) / cnt
    spread = jnp.sqrt(jnp.sum(wcov * ((mx - cx) ** 2 + (my - cy) ** 2)) / cnt)
    # Samples along one fitted segment share its two line errors (offset, angle): each segment
    # with inliers counts as two independent observations.
    per_seg = jnp.sum(jax.nn.one_hot(slot, segments2.capacity, dtype=dtype) * wcov[:, None], axis=0)
    cov, degenerate = gauss_newton_covariance(
        J,
        jnp.where(inl, r_pl, 0.0),
        wcov,
        length_scale=spread,
        n_independent=2.0 * jnp.sum(per_seg > 0),
        degeneracy_ratio=degeneracy_ratio,
    )
    T = SE2.from_xy_theta(y[0], y[1], y[2])
    H = hausdorff_distance(segments2, segments1, T=T)

    empty = (jnp.sum(segments1.valid) == 0) | (jnp.sum(segments2.valid) == 0) | ~jnp.any(m)
    no_overlap = ~empty & ~jnp.any(inl)
    code = RESULTS.where(
        empty,
        RESULTS.empty_input,
        RESULTS.where(
            no_overlap,
            RESULTS.no_overlap,
            RESULTS.where(degenerate, RESULTS.degenerate, RESULTS.where(ok_last, RESULTS.success, RESULTS.max_steps)),
        ),
    )
    y = jnp.where(empty, y0, y)
    eye = jnp.eye(3, dtype=dtype)
    cov = jnp.where(empty | no_overlap, jnp.where(eye > 0, jnp.inf, 0.0), cov)
    return RegistrationResult2D(
        T=SE2.from_xy_theta(y[0], y[1], y[2]),
        fitness=jnp.where(empty, 0.0, fitness),
        inlier_rmse=jnp.where(empty | no_overlap, 0.0, inlier_rmse),
        covariance=cov,
        hausdorff=H,
        converged=ok_last & ~empty & ~no_overlap,
        result=code,
        steps=jnp.where(empty, 0, steps).astype(jnp.int32),
    )

