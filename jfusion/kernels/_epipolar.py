"""Epipolar depth search for inconsistent pixels, voted into a floor-plane occupancy grid.

For an inconsistent pixel p₁ the true point P′ lies on its camera-1 ray C₁ + d·r (laser-1 frame),
so its image in camera 2 lies on the epipolar line of p₁. Candidate depths d_j, uniform in inverse
depth from ``near`` to ``max_depth`` (equal steps along the epipolar line for a pinhole camera;
candidates nearer than the model project between p₂ and the epipole, farther ones beyond p₂), are
projected into image 2; the NCC of the k × k window around p₁ in image 1 and the (bilinearly
sampled) window around each candidate's projection in image 2 scores it. The best candidate along
the whole ray is accepted when its NCC ≥ ``threshold``, beats the model depth's own NCC by
``margin`` and lies in front of the model (d* < ``far_factor`` × model depth: a best match behind
the model says the model's surface is missing, not that an obstacle stands there); its depth is
refined by a parabola through the neighbouring scores (in inverse depth), the point
P′ = C₁ + d* r is triangulated (on C₁'s ray, where C₂'s ray through the matched window meets it)
and its NCC is scatter-added into the cell of the floor grid under (x, y) of P′.

A matched point lies on the obstacle's *visible* surface; the obstacle occupies the ray behind it
for an unknown length (free space in front of P′, unknown behind it). With ``extent`` = L > 0 the
vote is spread evenly over S = ``extent_samples`` points of the occluded segment behind P′, the
expected obstacle depth, stopping at the model's surface (nothing stands behind a wall):

    grid[c] += Σ_{i<S} (s*/S) · [cell(x, y of C₁ + (d* + i L/(S − 1)) r) = c] · [d* + i L/(S − 1) < d_model],

so each ray's votes centre on d* + L/2 rather than on the visible face (for a cube seen corner-on,
with two faces visible, the mean chord behind the surface is half the diagonal, and the surface
votes alone sit that far in front of its footprint centre). L = 0 (the default) votes P′ only.

Pixels are processed with a fixed capacity (an even subsample of the inconsistent pixels when there
are more, plus a mask), so the kernel compiles once per shape and vmaps over frame pairs. Each
candidate window is one sliced gather of a (k + 1)² patch of image 2 (its bilinear samples are a
combination of four shifted slices of it), scored in cache-sized blocks of pixels.

Based on: Baltzakis, Argyros, Trahanias, "Fusion of range and visual data for the extraction of
scene structure information" (ICPR 2002), §3.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float, Int

from ..cameras import AbstractCamera
from ..errors import InputError, ShapeError
from ..geometry import SE3
from ..model import LocalModel
from ..scan import Rig
from ._fusion import fusion_barrier
from ._raycast import _cast_planar, _rotate_planar
from ._sample import _check_image, window_offsets
from ._warp import camera2_pose

__all__ = ["GridSpec", "VoteResult", "epipolar_vote"]


class GridSpec(eqx.Module):
    """A 2D grid over the floor plane (x, y of the laser-1 frame).

    Cell (i, j) (row i along y, column j along x) covers
    [x0 + j·s, x0 + (j+1)·s) × [y0 + i·s, y0 + (i+1)·s).

    Attributes:
        origin: (2,) (x0, y0), the outer corner of cell (0, 0) (m).
        cell_size: s, the side of a square cell (m, > 0).
        shape: (rows, cols) = (n_y, n_x), static.
    """

    origin: Float[Array, "2"]
    cell_size: Float[Array, ""]
    shape: tuple[int, int] = eqx.field(static=True)

    def __init__(self, origin, cell_size, shape):
        self.origin = jnp.asarray(origin, dtype=float)
        self.cell_size = jnp.asarray(cell_size, dtype=float)
        self.shape = (int(shape[0]), int(shape[1]))

    def __check_init__(self):
        if self.origin.shape != (2,):
            raise ShapeError(f"origin: expected (x0, y0), got shape {tuple(self.origin.shape)}")
        if self.shape[0] <= 0 or self.shape[1] <= 0:
            raise InputError(f"shape: must be positive, got {self.shape}")

    @classmethod
    def from_extent(cls, x_range, y_range, cell_size: float) -> "GridSpec":
        """The grid covering [x_min, x_max] × [y_min, y_max] with square cells of ``cell_size`` m."""
        cell_size = float(cell_size)
        if not cell_size > 0:
            raise InputError(f"cell_size: must be > 0, got {cell_size}")
        (x0, x1), (y0, y1) = (map(float, x_range)), (map(float, y_range))
        if not (x1 > x0 and y1 > y0):
            raise InputError(f"x_range/y_range: need min < max, got {x_range}, {y_range}")
        nx = int(round((x1 - x0) / cell_size))
        ny = int(round((y1 - y0) / cell_size))
        return cls((x0, y0), cell_size, (max(ny, 1), max(nx, 1)))

    def cell_of(self, xy: Float[Array, "*b 2"]) -> tuple[Int[Array, "*b"], Int[Array, "*b"], Bool[Array, "*b"]]:
        """(row, col, inside) of the cells holding points (x, y) (m)."""
        q = jnp.floor((xy - self.origin) / self.cell_size)
        col, row = q[..., 0], q[..., 1]
        inside = (col >= 0) & (col < self.shape[1]) & (row >= 0) & (row < self.shape[0]) & jnp.all(jnp.isfinite(xy), axis=-1)
        row = jnp.where(inside, row, 0).astype(jnp.int32)
        col = jnp.where(inside, col, 0).astype(jnp.int32)
        return row, col, inside

    def cell_centers(self) -> Float[Array, "ny nx 2"]:
        """(x, y) of every cell centre (m), shape (n_y, n_x, 2)."""
        xs = self.origin[0] + (jnp.arange(self.shape[1]) + 0.5) * self.cell_size
        ys = self.origin[1] + (jnp.arange(self.shape[0]) + 0.5) * self.cell_size
        X, Y = jnp.meshgrid(xs, ys)
        return jnp.stack([X, Y], axis=-1)


class VoteResult(eqx.Module):
    """Occupancy votes and the per-pixel matches behind them.

    Attributes:
        grid: (n_y, n_x) sum of the accepted matches' NCC per cell.
        pixels: (N, 2) (x, y) of the processed pixels of image 1 (px); N = capacity.
        valid: (N,) the slot holds an inconsistent pixel whose window lies inside image 1.
        accepted: (N,) the best candidate passed ``threshold`` and ``margin``.
        depth: (N,) refined depth of the best candidate along camera 1's ray (m).
        points: (N, 3) triangulated points P′ in the laser-1 frame (m).
        score: (N,) NCC of the best candidate (−2 where none had evidence).
        model_score: (N,) NCC at the model's depth (−2 where the ray missed or it had no evidence).
        model_depth: (N,) depth of the model along the ray (m, inf on a miss).
    """

    grid: Float[Array, "ny nx"]
    pixels: Int[Array, "n 2"]
    valid: Bool[Array, " n"]
    accepted: Bool[Array, " n"]
    depth: Float[Array, " n"]
    points: Float[Array, "n 3"]
    score: Float[Array, " n"]
    model_score: Float[Array, " n"]
    model_depth: Float[Array, " n"]


_NONE = -2.0


def _window_patches(image, uv, window: int):
    """The (k + 1)² integer-pixel patches under the bilinear k × k windows centred at ``uv``.

    For a centre (u, v) inside [r, W − 1 − r] × [r, H − 1 − r] the window sample at offset (dx, dy)
    is I(u + dx, v + dy); all k² samples share the fractional part, so they are the bilinear
    combination of four integer-shifted k × k slices of one (k + 1)² patch with corner
    (x_s − r, y_s − r), x_s = clip(⌊u⌋, r, W − 2 − r), f_x = u − x_s ∈ [0, 1] (likewise in y).
    One sliced gather per window replaces 4 k² single-pixel gathers.

    Returns (patches (..., k+1, k+1), f_x (...), f_y (...)).
    """
    h, w = image.shape
    r = window // 2
    u = jnp.clip(jnp.where(jnp.isfinite(uv[..., 0]), uv[..., 0], r), r, w - 1.0 - r)
    v = jnp.clip(jnp.where(jnp.isfinite(uv[..., 1]), uv[..., 1], r), r, h - 1.0 - r)
    xs = jnp.clip(jnp.floor(u), r, w - 2.0 - r)
    ys = jnp.clip(jnp.floor(v), r, h - 2.0 - r)
    x0 = (xs - r).astype(jnp.int32).ravel()
    y0 = (ys - r).astype(jnp.int32).ravel()
    size = (window + 1, window + 1)
    patches = jax.vmap(lambda yy, xx: lax.dynamic_slice(image, (yy, xx), size))(y0, x0)
    return patches.reshape(u.shape + size), u - xs, v - ys


def _candidate_scores(p1, image2, uv, ok, window: int, var_floor, chunk: int):
    """NCC of each pixel's window p1 (N, k²) with the bilinear windows of image 2 centred at its
    candidates uv (N, C, 2); −2 (no evidence) where ``ok`` (N, C) is False or a window is flat.

    NCC = Σ a'_o b_o / sqrt(Σ a'² (Σ b² − (Σ b)²/n)) with a' = a − mean(a), over the n = k² window
    samples. Pixels are processed in blocks of ``chunk`` (``lax.map``) so that each block's patches
    stay in cache.
    """
    k = window
    n = k * k
    a = p1 - jnp.mean(p1, axis=-1, keepdims=True)
    va = jnp.sum(a * a, axis=-1) / n  # (N,)
    a = a.reshape(a.shape[:-1] + (k, k))

    def block(args):
        a_b, uv_b = args
        P, fx, fy = _window_patches(image2, uv_b, k)  # (B, C, k+1, k+1), (B, C)
        fx, fy = fx[..., None, None], fy[..., None, None]
        top = P[..., :k, :k] + fx * (P[..., :k, 1:] - P[..., :k, :k])
        bot = P[..., 1:, :k] + fx * (P[..., 1:, 1:] - P[..., 1:, :k])
        b = top + fy * (bot - top)  # (B, C, k, k)
        sb = jnp.sum(b, axis=(-2, -1))
        sbb = jnp.sum(b * b, axis=(-2, -1))
        sab = jnp.sum(a_b[:, None] * b, axis=(-2, -1))
        return sab / n, sbb / n - (sb / n) ** 2

    N = p1.shape[0]
    nb = -(-N // chunk)
    pad = nb * chunk - N
    a_p = jnp.pad(a, ((0, pad), (0, 0), (0, 0))).reshape((nb, chunk) + a.shape[1:])
    uv_p = jnp.pad(uv, ((0, pad), (0, 0), (0, 0))).reshape((nb, chunk) + uv.shape[1:])
    cov, vb = lax.map(block, (a_p, uv_p))
    cov = cov.reshape((nb * chunk,) + cov.shape[2:])[:N]
    vb = vb.reshape((nb * chunk,) + vb.shape[2:])[:N]
    good = ok & (va[:, None] > var_floor) & (vb > var_floor)
    val = cov * lax.rsqrt(jnp.where(good, va[:, None] * vb, 1.0))
    return jnp.where(good, jnp.clip(val, -1.0, 1.0), _NONE)


def epipolar_vote(
    image1: Float[Array, "h w"],
    image2: Float[Array, "h2 w2"],
    inconsistent: Bool[Array, "h w"],
    model: LocalModel,
    camera1: AbstractCamera,
    camera2: AbstractCamera,
    rig: Rig,
    T_laser1_laser2: SE3,
    *,
    grid: GridSpec,
    capacity: int = 2048,
    n_depths: int = 32,
    near: float = 0.3,
    far_factor: float = 0.9,
    max_depth: float = 15.0,
    window: int = 7,
    threshold: float = 0.8,
    margin: float = 0.1,
    var_floor: float = 1e-4,
    stride: int = 1,
    chunk: int = 128,
    extent: float = 0.0,
    extent_samples: int = 1,
) -> VoteResult:
    """Locate what the model missed: epipolar NCC search per inconsistent pixel, voted on a grid.

    Args:
        image1: (H, W) image of camera 1 (time t₁).
        image2: (H2, W2) image of camera 2 (time t₂).
        inconsistent: (H, W) pixels of image 1 to search (e.g. evidence & NCC < τ).
        model: local model in the laser-1 frame.
        camera1, camera2: the cameras at t₁ and t₂.
        rig: laser–camera rig.
        T_laser1_laser2: robot motion (laser-2 points → laser-1 frame).
        grid: the occupancy grid over the floor (laser-1 x, y).
        capacity: most pixels processed (after ``stride`` subsampling; when more are inconsistent,
            ``capacity`` of them evenly spaced in raster order).
        n_depths: J, depth candidates per pixel, uniform in inverse depth on [near, max_depth].
        near: nearest candidate depth (m).
        far_factor: an accepted match must be nearer than far_factor × the model's depth (any
            depth where the ray misses the model).
        max_depth: farthest candidate depth (m).
        window: odd window side k (px).
        threshold: smallest NCC accepted as a match.
        margin: the match must beat the model depth's NCC by this much.
        var_floor: window variance floor (squared intensity units), as in :func:`ncc`.
        stride: only pixels with row and column divisible by ``stride`` are considered.
        chunk: pixels scored per block (blocks run one after another so that their image-2
            patches stay in cache); a performance knob, results do not depend on it.
        extent: L, expected depth of an obstacle behind its visible surface (m, ≥ 0): each
            accepted match's vote is spread over [d*, d* + L] along its ray (module docstring).
        extent_samples: S, points of that segment voted (≥ 1; ≥ 2 when ``extent`` > 0).

    Returns:
        :class:`VoteResult`.

    Raises:
        ShapeError: image/mask shapes do not match the cameras.
        InputError: bad window, stride, capacity or depth range.
    """
    for name, val in (("near", near), ("max_depth", max_depth)):
        if not isinstance(val, jax.core.Tracer) and not float(val) > 0:
            raise InputError(f"{name}: must be > 0 m, got {val}")
    if not isinstance(near, jax.core.Tracer) and not isinstance(max_depth, jax.core.Tracer) and not float(max_depth) > float(near):
        raise InputError(f"near/max_depth: need near < max_depth, got {near}, {max_depth}")
    if not isinstance(extent, jax.core.Tracer) and not float(extent) >= 0:
        raise InputError(f"extent: must be >= 0 m, got {extent}")
    if not (isinstance(extent_samples, int) and extent_samples >= 1):
        raise InputError(f"extent_samples: must be an int >= 1, got {extent_samples!r}")
    if not isinstance(extent, jax.core.Tracer) and float(extent) > 0 and extent_samples < 2:
        raise InputError(f"extent_samples: need >= 2 points to spread a vote over extent={extent} m")
    return _epipolar_vote(
        image1, image2, inconsistent, model, camera1, camera2, rig, T_laser1_laser2, grid=grid, capacity=capacity,
        n_depths=n_depths, near=near, far_factor=far_factor, max_depth=max_depth, window=window, threshold=threshold,
        margin=margin, var_floor=var_floor, stride=stride, chunk=chunk, extent=extent, extent_samples=extent_samples,
    )


@functools.partial(jax.jit, static_argnames=("capacity", "n_depths", "window", "stride", "chunk", "extent_samples"))
def _epipolar_vote(
    image1, image2, inconsistent, model, camera1, camera2, rig, T_laser1_laser2, *, grid, capacity, n_depths, near,
    far_factor, max_depth, window, threshold, margin, var_floor, stride, chunk, extent, extent_samples,
):
    image1 = _check_image(image1, "image1")
    image2 = _check_image(image2, "image2")
    if image1.ndim != 2 or image2.ndim != 2:
        raise ShapeError("image1/image2: epipolar_vote works on single-channel (H, W) images")
    h, w = camera1.height, camera1.width
    if tuple(image1.shape) != (h, w) or tuple(inconsistent.shape) != (h, w):
        raise ShapeError(
            f"image1/inconsistent: expected camera 1's size ({h}, {w}), got {tuple(image1.shape)} and {tuple(inconsistent.shape)}"
        )
    if tuple(image2.shape) != (camera2.height, camera2.width):
        raise ShapeError(f"image2: expected camera 2's size ({camera2.height}, {camera2.width}), got {tuple(image2.shape)}")
    if window < 3 or window % 2 == 0:
        raise InputError(f"window: must be an odd integer ≥ 3, got {window}")
    if stride < 1 or capacity < 1 or n_depths < 3:
        raise InputError(f"stride/capacity/n_depths: need stride ≥ 1, capacity ≥ 1, n_depths ≥ 3; got {stride}, {capacity}, {n_depths}")
    dtype = jnp.result_type(image1.dtype, image2.dtype)
    r = window // 2

    # --- fixed-capacity selection of pixels, spread evenly over the eligible ones
    rows = jnp.arange(0, h, stride)[:, None]
    cols = jnp.arange(0, w, stride)[None, :]
    inside1 = (rows >= r) & (rows < h - r) & (cols >= r) & (cols < w - r)
    sel = inconsistent.astype(bool)[::stride, ::stride] & inside1
    ws = cols.shape[1]
    m = sel.size
    (flat,) = jnp.nonzero(sel.ravel(), size=m, fill_value=0)
    count = jnp.sum(sel)
    slot = jnp.arange(capacity)
    pick = jnp.where(count > capacity, (slot * count) // capacity, slot)
    flat = flat[jnp.clip(pick, 0, m - 1)]
    valid = slot < count
    py, px = (flat // ws) * stride, (flat % ws) * stride
    pixels = jnp.stack([px, py], axis=-1).astype(jnp.int32)

    # --- rays, model depth, candidates uniform in inverse depth on [near, max_depth]
    T_l1_c1, T_l1_c2 = camera2_pose(rig, T_laser1_laser2)
    c1 = T_l1_c1.translation()
    rays_c = camera1.unproject(pixels.astype(dtype))
    d_planar = _rotate_planar(T_l1_c1.rotation().as_matrix(), rays_c)  # (3, N)
    hit = _cast_planar(model, c1, d_planar)
    model_depth = hit.depth
    q_near, q_far = 1.0 / near, 1.0 / max_depth
    j = jnp.arange(n_depths, dtype=dtype) / (n_depths - 1)
    depths = 1.0 / (q_near + (q_far - q_near) * j)  # (J,)
    cand = jnp.concatenate(
        [jnp.broadcast_to(depths, (capacity, n_depths)), jnp.where(hit.valid, model_depth, near)[:, None]], axis=1
    )  # (N, J+1)

    # --- candidates into camera 2
    d = d_planar.T  # (N, 3) unit rays, laser-1 frame
    P = c1 + cand[..., None] * d[:, None, :]  # (N, J+1, 3)
    T_c2_l1 = T_l1_c2.inverse()
    R2, t2 = T_c2_l1.rotation().as_matrix(), T_c2_l1.translation()
    # written out: a (N·(J+1), 3) × (3, 3) dot is a slow tiny matmul on XLA CPU
    P_c2 = jnp.stack([R2[i, 0] * P[..., 0] + R2[i, 1] * P[..., 1] + R2[i, 2] * P[..., 2] + t2[i] for i in range(3)], axis=-1)
    uv, ok2 = camera2.project(P_c2)
    h2, w2 = image2.shape
    in2 = (uv[..., 0] >= r) & (uv[..., 0] <= w2 - 1 - r) & (uv[..., 1] >= r) & (uv[..., 1] <= h2 - 1 - r)
    above_floor = P[..., 2] >= model.floor_z - 1e-6
    ok_c = ok2 & in2 & above_floor

    # --- windows and their NCC
    off = window_offsets(window, dtype)  # (k², 2)
    p1 = image1[py[:, None] + off[None, :, 1].astype(jnp.int32), px[:, None] + off[None, :, 0].astype(jnp.int32)]  # (N, k²)
    scores = _candidate_scores(p1, image2, uv, ok_c, window, var_floor, chunk)  # (N, J+1)
    s_cand, s_model = scores[:, :n_depths], jnp.where(hit.valid, scores[:, n_depths], _NONE)

    # --- best candidate (the first maximum: two plain reductions of the stored scores, not a
    # variadic argmax that recomputes them), parabolic refinement in inverse depth
    (s_cand,) = fusion_barrier(s_cand)
    best = jnp.max(s_cand, axis=1)
    jb = jnp.min(jnp.where(s_cand == best[:, None], jnp.arange(n_depths, dtype=jnp.int32), n_depths), axis=1)
    jm = jnp.clip(jb - 1, 0, n_depths - 1)
    jp = jnp.clip(jb + 1, 0, n_depths - 1)
    sm = jnp.take_along_axis(s_cand, jm[:, None], axis=1)[:, 0]
    sp = jnp.take_along_axis(s_cand, jp[:, None], axis=1)[:, 0]
    curv = sm - 2.0 * best + sp
    can_refine = (jb > 0) & (jb < n_depths - 1) & (sm > _NONE) & (sp > _NONE) & (curv < 0)
    delta = jnp.where(can_refine, 0.5 * (sm - sp) / jnp.where(can_refine, curv, -1.0), 0.0)
    delta = jnp.clip(delta, -0.5, 0.5)
    depth = 1.0 / (q_near + (q_far - q_near) * (jb.astype(dtype) + delta) / (n_depths - 1))
    points = c1 + depth[:, None] * d
    in_front = ~hit.valid | (depth < far_factor * model_depth)
    accepted = valid & (best >= threshold) & (best >= s_model + margin) & in_front

    # --- correlation-weighted votes on the floor grid, spread over the occluded extent [d*, d* + L]
    S = extent_samples
    t = jnp.asarray(extent, dtype) * jnp.arange(S, dtype=dtype) / max(S - 1, 1)  # (S,)
    d_ext = depth[:, None] + t[None, :]  # (N, S)
    P_ext = c1[:2] + d_ext[..., None] * d[:, None, :2]  # (N, S, 2)
    before_model = ~hit.valid[:, None] | (d_ext < model_depth[:, None])
    row, col, in_grid = grid.cell_of(P_ext)
    wgt = jnp.where(accepted[:, None] & in_grid & before_model, best[:, None] / S, 0.0)
    votes = jnp.zeros(grid.shape, dtype).at[row, col].add(wgt.astype(dtype))
    return VoteResult(
        grid=votes,
        pixels=pixels,
        valid=valid,
        accepted=accepted,
        depth=depth,
        points=points,
        score=best,
        model_score=s_model,
        model_depth=model_depth,
    )
