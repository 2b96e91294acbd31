"""Ray casting into System 1's local model: first hit with the floor or a wall rectangle.

One ray against one primitive, "no hit" as ``inf``, the nearest hit over primitives (STYLE.md §7);
a whole image is the same kernel vmapped over its pixels.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float, Int

from ..cameras import AbstractCamera
from ..errors import ShapeError
from ..geometry import SE3
from ._fusion import fusion_barrier
from ..model import FLOOR_ID, NO_SURFACE, LocalModel

__all__ = ["RayHit", "raycast", "raycast_image", "camera_rays"]

_T_MIN = 1e-6
"""Smallest accepted hit distance (m): hits at or behind the ray origin do not count."""
_EPS_PARALLEL = 1e-9
"""|sin| of the angle between a ray and a plane below which the ray counts as parallel to it."""


class RayHit(eqx.Module):
    """The first intersection of a ray (or of every pixel's ray) with the model.

    Attributes:
        depth: distance from the ray origin to the hit along the ray (m); ``inf`` where nothing is
            hit.
        point: the hit point in the model's (laser) frame (m); the ray origin where nothing is hit.
        surface: ``FLOOR_ID`` (0) for the floor, k + 1 for wall k, ``NO_SURFACE`` (−1) for a miss.
        valid: whether the ray hit the model.
    """

    depth: Float[Array, "*b"]
    point: Float[Array, "*b 3"]
    surface: Int[Array, "*b"]
    valid: Bool[Array, "*b"]


def _cross2(u, v):
    """u × v of 2-vectors stored along the leading axis (u[0], u[1] may be arrays)."""
    return u[0] * v[1] - u[1] * v[0]


def _norm3(v):
    """|v| of a 3-vector written out by components, zero (with zero gradient) at v = 0.

    Written without ``jnp.sum`` over the last axis: vmapped over pixels, a reduction over a size-3
    axis compiled ~40x slower on XLA CPU than the explicit sum of squares.
    """
    sq = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
    ok = sq > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


def _floor_distance(origin, d, floor_z):
    """Distance t > 0 with (origin + t d)_z = floor_z for a unit direction d, else inf.

    Double-``where``: rays parallel to the floor (|d_z| ≤ ε) divide by 1 instead of d_z, so both the
    value and the gradient stay finite at the singular configuration.
    """
    dz = d[2]
    ok = jnp.abs(dz) > _EPS_PARALLEL
    t = (floor_z - origin[2]) / jnp.where(ok, dz, 1.0)
    return jnp.where(ok & (t > _T_MIN), t, jnp.inf)


def _wall_distance(origin, d, a, b, valid):
    """Distance to the vertical wall through segment a → b (bounded by it, unbounded in z), else inf.

    In the xy plane, o + t d = a + s e with e = b − a, w = a − o gives (Cramer)
    t = (w × e) / (d × e) and s = (w × d) / (d × e); a hit needs t > 0 and 0 ≤ s ≤ 1. Rays
    parallel to the wall (|d × e| ≤ ε |e|), degenerate walls (e = 0) and padding slots never hit;
    the division is guarded by a double ``where``.
    """
    e = b - a
    w = a - origin[:2]
    den = _cross2(d[:2], e)
    ok = den * den > (_EPS_PARALLEL * _EPS_PARALLEL) * (e[0] * e[0] + e[1] * e[1])
    inv = 1.0 / jnp.where(ok, den, 1.0)
    t = _cross2(w, e) * inv
    s = _cross2(w, d[:2]) * inv
    hit = valid & ok & (t > _T_MIN) & (s >= 0.0) & (s <= 1.0)
    return jnp.where(hit, t, jnp.inf)


def _int_like(dtype):
    return jnp.int64 if jnp.dtype(dtype).itemsize == 8 else jnp.int32


@jax.jit
def raycast(model: LocalModel, origin: Float[Array, "3"], direction: Float[Array, "3"]) -> RayHit:
    """First hit of one ray with the model (floor z = floor_z, or a valid wall rectangle).

    The direction is normalised, so ``depth`` is a distance in metres whatever its length. Each
    primitive gives its hit distance or ``inf``; the hit is the minimum over primitives, with
    ``surface`` the index of the minimiser (floor 0, wall k → k + 1). Differentiable in the origin,
    the direction and the model, with finite gradients for rays parallel to the floor or a wall and
    for misses (vmap it for many rays; :func:`raycast_image` does so for a camera).

    Implementation: the minimum over primitives is one integer ``min`` per primitive over keys
    that hold the distance's bit pattern (monotonic for t ≥ 0) with the primitive index in the low
    bits, so a vmapped image cast is a single fused loop over pixels; the winning primitive's
    distance is then recomputed exactly (and differentiably) from its own parameters. Packing drops
    the distance's lowest ⌈log₂(W + 2)⌉ mantissa bits for the comparison only, i.e. hits closer
    than ~2⁻¹⁸ relative (≈ 20 µm at 5 m in float32) may resolve to either primitive.

    Args:
        model: the local model (laser frame), unbatched.
        origin: (3,) ray origin in the laser frame (m).
        direction: (3,) ray direction in the laser frame (any non-zero length).

    Returns:
        a :class:`RayHit` with scalar fields and a (3,) point.

    Raises:
        ShapeError: origin or direction is not a 3-vector.
    """
    origin = jnp.asarray(origin)
    direction = jnp.asarray(direction)
    if origin.shape != (3,) or direction.shape != (3,):
        raise ShapeError(
            f"origin/direction: expected (3,) each, got {tuple(origin.shape)} and {tuple(direction.shape)}; "
            "vmap raycast for several rays"
        )
    n = _norm3(direction)
    d = direction / jnp.where(n > 0, n, 1.0)
    cap = model.capacity
    itype = _int_like(d.dtype)
    nbits = max(1, int(cap + 1).bit_length())
    low = (1 << nbits) - 1

    def key(t, k):
        return (lax.bitcast_convert_type(t, itype) & ~itype(low)) | itype(k)

    t_floor = _floor_distance(origin, d, model.floor_z)
    best = key(t_floor, 0)
    for k in range(cap):
        t = _wall_distance(origin, d, model.wall_a[k], model.wall_b[k], model.wall_valid[k])
        best = jnp.minimum(best, key(t, k + 1))
    (best,) = fusion_barrier(best)  # one fused pass over the primitives, read by every output
    inf_key = key(jnp.asarray(jnp.inf, d.dtype), 0)
    valid = best < inf_key
    idx = (best & itype(low)).astype(jnp.int32)
    # exact, differentiable distance of the winning primitive
    w = jnp.clip(idx - 1, 0, cap - 1)
    t_wall = _wall_distance(origin, d, model.wall_a[w], model.wall_b[w], model.wall_valid[w])
    depth = jnp.where(valid, jnp.where(idx == FLOOR_ID, t_floor, t_wall), jnp.inf)
    valid = valid & jnp.isfinite(depth)
    point = origin + jnp.where(valid, depth, 0.0) * d
    surface = jnp.where(valid, idx, jnp.int32(NO_SURFACE))
    return RayHit(depth=depth, point=point, surface=surface, valid=valid)


@jax.jit
def camera_rays(camera: AbstractCamera) -> Float[Array, "h w 3"]:
    """Unit rays (camera frame) through the centre of every pixel, shape (H, W, 3).

    They depend on the intrinsics only: compute them once per camera and pass them as ``rays=`` to
    :func:`raycast_image` (and ``rays1=`` to ``warp``) when the intrinsics are fixed.
    """
    return camera.unproject(camera.pixel_grid())


@jax.jit
def raycast_image(
    model: LocalModel,
    camera: AbstractCamera,
    T_laser_camera: SE3,
    *,
    rays: Float[Array, "h w 3"] | None = None,
) -> RayHit:
    """Ray-cast every pixel of a camera into the model.

    The ray of pixel p starts at the camera centre c = T_laser_camera · 0 with direction
    R_laser_camera · unproject(p), both in the laser frame.

    Args:
        model: local model (laser frame).
        camera: the camera (pinhole or omnidirectional).
        T_laser_camera: the camera's pose in the laser frame (``rig.T_laser_camera``, composed with
            the robot motion for another time).
        rays: optional precomputed (H, W, 3) camera-frame unit rays (:func:`camera_rays`); computed
            from ``camera`` when omitted (then differentiable in the intrinsics too).

    Returns:
        a :class:`RayHit` with (H, W) fields and an (H, W, 3) point.

    Raises:
        ShapeError: ``rays`` does not have the camera's (H, W, 3) shape.
    """
    if rays is None:
        rays = camera_rays(camera)
    if tuple(rays.shape) != (camera.height, camera.width, 3):
        raise ShapeError(f"rays: expected shape ({camera.height}, {camera.width}, 3), got {tuple(rays.shape)}")
    origin = T_laser_camera.translation()
    R = T_laser_camera.rotation().as_matrix()
    hit = _cast_planar(model, origin, _rotate_planar(R, rays))
    return jax.tree.map(lambda x: x.reshape(rays.shape[:2] + x.shape[1:]), hit)


def _rotate_planar(R, v):
    """R v for an (..., 3) array of vectors, returned component-major as (3, N) (N = prod(...)).

    Component-major arrays keep the vmapped kernels' loads contiguous; the explicit 3×3 product
    avoids a tiny dot and a size-3 reduction, both slow on XLA CPU.
    """
    v = v.reshape(-1, 3)
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    return jnp.stack([R[i, 0] * x + R[i, 1] * y + R[i, 2] * z for i in range(3)])


_GROUP = 4
"""Walls tested per pass of the image cast's loop (one fused pass over the pixels per group)."""


def _pass_plan(wall_valid):
    """Valid walls first (stable order, padded to whole groups), which slots hold one, and the
    number of passes ⌈n_valid / 4⌉ of the image cast's loop."""
    cap = wall_valid.shape[0]
    n_groups = -(-cap // _GROUP)
    order = jnp.argsort(~wall_valid, stable=True).astype(jnp.int32)
    order = jnp.concatenate([order, jnp.zeros(n_groups * _GROUP - cap, jnp.int32)])
    n_valid = jnp.sum(wall_valid)
    slot_ok = jnp.arange(n_groups * _GROUP) < n_valid
    return order, slot_ok, (n_valid + _GROUP - 1) // _GROUP


def _min_distance(origin, d, wall_a, wall_b, wall_valid, floor_z):
    """t = min(t_floor, minₖ t_wall,k) of unit rays d (3, N) from one origin (inf on a miss).

    One fused pass over the rays per group of 4 valid walls, carrying only t (a loop with a
    dynamic trip count: not reverse-differentiable, see :func:`_depth`).
    """
    order, slot_ok, n_pass = _pass_plan(wall_valid)

    def one_pass(g, t_min):
        for i in range(_GROUP):
            k = order[g * _GROUP + i]
            t_min = jnp.minimum(t_min, _wall_distance(origin, d, wall_a[k], wall_b[k], slot_ok[g * _GROUP + i]))
        return t_min

    return lax.fori_loop(0, n_pass, one_pass, _floor_distance(origin, d, floor_z))


def _winner_index(origin, d, wall_a, wall_b, wall_valid, floor_z):
    """The primitive each ray hits first (floor 0, wall k → k + 1, ``NO_SURFACE`` on a miss).

    The loop carries one integer key per ray, the distance's bit pattern with the primitive index
    in its low bits (as :func:`raycast`): one ``min`` per wall, no second array.
    """
    cap = wall_a.shape[0]
    itype = _int_like(d.dtype)
    low = (1 << max(1, int(cap + 1).bit_length())) - 1

    def key(t, k):
        return (lax.bitcast_convert_type(t, itype) & ~itype(low)) | jnp.asarray(k).astype(itype)

    order, slot_ok, n_pass = _pass_plan(wall_valid)

    def one_pass(g, best):
        for i in range(_GROUP):
            k = order[g * _GROUP + i]
            best = jnp.minimum(best, key(_wall_distance(origin, d, wall_a[k], wall_b[k], slot_ok[g * _GROUP + i]), k + 1))
        return best

    best = lax.fori_loop(0, n_pass, one_pass, key(_floor_distance(origin, d, floor_z), 0))
    valid = best < key(jnp.asarray(jnp.inf, d.dtype), 0)
    return jnp.where(valid, (best & itype(low)).astype(jnp.int32), jnp.int32(NO_SURFACE))


def _exact_depth(origin, d, wall_a, wall_b, wall_valid, floor_z, idx):
    """Distance of each ray to its primitive ``idx``, from that primitive's own parameters."""
    cap = wall_a.shape[0]
    w = jnp.clip(idx - 1, 0, cap - 1)
    t_floor = _floor_distance(origin, d, floor_z)
    t_wall = _wall_distance(origin[:, None], d, wall_a[w].T, wall_b[w].T, wall_valid[w])
    return jnp.where(idx == FLOOR_ID, t_floor, t_wall)


@jax.custom_jvp
def _depth(origin, d, wall_a, wall_b, wall_valid, floor_z):
    """First-hit distance of unit rays d (3, N) from one origin: :func:`_min_distance`, with the
    derivative of the winning primitive's formula (:func:`_exact_depth`), 0 on a miss."""
    return _min_distance(origin, d, wall_a, wall_b, wall_valid, floor_z)


@_depth.defjvp
def _depth_jvp(primals, tangents):
    origin, d, wall_a, wall_b, wall_valid, floor_z = primals
    depth = _depth(*primals)
    idx = _winner_index(*primals)
    _, dt = jax.jvp(
        lambda o, dd, a, b, fz: _exact_depth(o, dd, a, b, wall_valid, fz, idx),
        (origin, d, wall_a, wall_b, floor_z),
        (tangents[0], tangents[1], tangents[2], tangents[3], tangents[5]),
    )
    return depth, jnp.where(jnp.isfinite(depth), dt, 0.0)


def _cast_components(model, origin, d_planar):
    """(depth (N,), surface (N,), valid (N,), unit directions (3, N)) of N rays from one origin.

    Depth is the exact minimum over the primitives; ``surface`` comes from a separate loop of
    packed keys (XLA drops it when unused), so in a near-tie (distances within 2⁻¹⁸ relative) it
    may name the other primitive.
    """
    n = _norm3(d_planar)
    d = d_planar / jnp.where(n > 0, n, 1.0)
    args = (origin, d, model.wall_a, model.wall_b, model.wall_valid, model.floor_z)
    depth = _depth(*args)
    surface = _winner_index(*jax.tree.map(lax.stop_gradient, args))
    return depth, surface, jnp.isfinite(depth), d


def _cast_planar(model, origin, d_planar):
    """:func:`raycast` of N rays from one origin, directions (3, N) component-major.

    Organised for images: the valid walls are compacted to the front and each loop over them runs
    only ⌈n_valid / 4⌉ passes of 4 walls, so padding slots of the model cost nothing (a model of
    capacity 32 with 8 walls costs 8 wall tests per pixel, not 32). Depth and point are
    differentiable as in :func:`raycast`; see :func:`_cast_components` for near-ties.
    """
    depth, surface, valid, d = _cast_components(model, origin, d_planar)
    point = origin + (jnp.where(valid, depth, 0.0) * d).T
    return RayHit(depth=depth, point=point, surface=surface, valid=valid)


def _nearest_distance(model, origin, d_planar):
    """Distance to the first hit of unit rays (3, N) from one origin, inf on a miss; not
    differentiated (for occlusion tests)."""
    args = (origin, d_planar, model.wall_a, model.wall_b, model.wall_valid, model.floor_z)
    return _min_distance(*jax.tree.map(lax.stop_gradient, args))
