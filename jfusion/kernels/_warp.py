"""Model-based view warping: resample image 2 into image 1's pixel grid through the local model.

For every pixel p₁ of camera 1 (at time t₁), the ray from its centre C₁ hits the model at P (laser-1
frame, :func:`raycast`); P is moved into camera 2's frame (time t₂),

    P_c2 = T_camera_laser · T_laser1_laser2⁻¹ · P,

projected to p₂ = π₂(P_c2), and image 2 is sampled there bilinearly: Ĩ₂(p₁) = I₂(p₂). Where the model
is right, Ĩ₂ ≈ I₁. A pixel is valid when its ray hits the model, p₂ is a valid projection on image
2, and P is not occluded from camera 2: the ray from C₂ towards P must not hit the model more than
``occlusion_tol`` before P.

Based on: Baltzakis, Argyros, Trahanias, "Fusion of range and visual data for the extraction of
scene structure information" (ICPR 2002), §2.3.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from ..cameras import AbstractCamera
from ..errors import ShapeError
from ..geometry import SE3
from ..model import LocalModel
from ..scan import Rig
from ._fusion import fusion_barrier
from ._raycast import RayHit, _cast_components, _nearest_distance, _norm3, _rotate_planar, camera_rays
from ._sample import _check_image, bilinear

__all__ = ["WarpResult", "warp", "warp_map", "camera2_pose"]


class WarpResult(eqx.Module):
    """Image 2 resampled into camera 1's pixels, with the geometry that produced it.

    Attributes:
        warped: (H1, W1[, C]) Ĩ₂; 0 where ``valid`` is False.
        valid: (H1, W1) hit & in view of camera 2 & not occluded.
        map_xy: (H1, W1, 2) pixel p₂ = (x, y) of every pixel of image 1 in image 2 (px; meaningless
            where the ray missed).
        hit: :class:`RayHit` of camera 1's rays, (H1, W1) fields, laser-1 frame.
        in_view: (H1, W1) P projects validly onto image 2 (in front, on the image).
        occluded: (H1, W1) the model hides P from camera 2.
    """

    warped: Float[Array, "h w *c"]
    valid: Bool[Array, "h w"]
    map_xy: Float[Array, "h w 2"]
    hit: RayHit
    in_view: Bool[Array, "h w"]
    occluded: Bool[Array, "h w"]


def camera2_pose(rig: Rig, T_laser1_laser2: SE3) -> tuple[SE3, SE3]:
    """(T_laser1_camera1, T_laser1_camera2): both camera poses in the laser-1 frame.

    T_laser1_camera2 = T_laser1_laser2 · T_laser_camera (the camera rides on the robot).
    """
    T_laser_camera = rig.T_camera_laser.inverse()
    return T_laser_camera, T_laser1_laser2 @ T_laser_camera


def _map_and_masks(model, camera1, camera2, rig, T_laser1_laser2, rays1, occlusion_tol):
    """Camera-1 cast, projection into camera 2 and the occlusion test, as three fused passes.

    Each stage's outputs are materialised (:func:`fusion_barrier`) before the next reads them:
    left to itself XLA fuses the cast into every consumer of the hit (the projection, the
    occlusion cast, the bilinear gathers, the NCC's window sums) and recomputes it there.
    """
    if rays1 is None:
        rays1 = camera_rays(camera1)
    if tuple(rays1.shape) != (camera1.height, camera1.width, 3):
        raise ShapeError(f"rays1: expected shape ({camera1.height}, {camera1.width}, 3), got {tuple(rays1.shape)}")
    h, w = camera1.height, camera1.width
    T_l1_c1, T_l1_c2 = camera2_pose(rig, T_laser1_laser2)
    c1 = T_l1_c1.translation()
    depth, surface, hit_valid, d = _cast_components(model, c1, _rotate_planar(T_l1_c1.rotation().as_matrix(), rays1))
    P = c1[:, None] + jnp.where(hit_valid, depth, 0.0) * d  # (3, N) laser-1 frame
    depth, hit_valid, P = fusion_barrier(depth, hit_valid, P)
    # into camera 2 and onto its image
    T_c2_l1 = T_l1_c2.inverse()
    R, t = T_c2_l1.rotation().as_matrix(), T_c2_l1.translation()
    P_c2 = jnp.stack([R[i, 0] * P[0] + R[i, 1] * P[1] + R[i, 2] * P[2] + t[i] for i in range(3)], axis=-1)
    uv, ok2 = camera2.project(P_c2)
    # occlusion: cast from C2 towards P, occluded if the model is hit clearly before P
    c2 = T_l1_c2.translation()
    v = P - c2[:, None]
    dist = _norm3(v)
    t2 = _nearest_distance(model, c2, v / jnp.where(dist > 0, dist, 1.0))
    occluded = hit_valid & (t2 < dist - occlusion_tol)
    in_view = hit_valid & ok2
    valid = in_view & ~occluded
    uv, valid, in_view, occluded = fusion_barrier(uv, valid, in_view, occluded)
    hit = RayHit(depth=depth, point=P.T, surface=surface, valid=hit_valid)
    hit = jax.tree.map(lambda x: x.reshape((h, w) + x.shape[1:]), hit)
    return uv.reshape(h, w, 2), valid.reshape(h, w), in_view.reshape(h, w), occluded.reshape(h, w), hit


@jax.jit
def warp_map(
    model: LocalModel,
    camera1: AbstractCamera,
    camera2: AbstractCamera,
    rig: Rig,
    T_laser1_laser2: SE3,
    *,
    rays1: Float[Array, "h w 3"] | None = None,
    occlusion_tol: float = 0.02,
) -> tuple[Float[Array, "h w 2"], Bool[Array, "h w"]]:
    """The per-pixel map p₁ → p₂ of :func:`warp` and its validity, without sampling an image.

    Returns:
        (map_xy (H1, W1, 2), valid (H1, W1)); feed ``map_xy[..., 0], map_xy[..., 1]`` to
        :func:`remap` (or ``cv2.remap``) to resample any image of camera 2.
    """
    uv, valid, _, _, _ = _map_and_masks(model, camera1, camera2, rig, T_laser1_laser2, rays1, occlusion_tol)
    return uv, valid


@jax.jit
def warp(
    image2: Float[Array, "h2 w2 *c"],
    model: LocalModel,
    camera1: AbstractCamera,
    camera2: AbstractCamera,
    rig: Rig,
    T_laser1_laser2: SE3,
    *,
    rays1: Float[Array, "h w 3"] | None = None,
    occlusion_tol: float = 0.02,
) -> WarpResult:
    """Resample image 2 into camera 1's pixel grid through the model (one fused, jitted kernel).

    Args:
        image2: (H2, W2) or (H2, W2, C) image of camera 2 (time t₂), H2 × W2 = camera2's size.
        model: local model in the laser-1 frame (built from scan 1).
        camera1: camera at time t₁ (pinhole or omnidirectional).
        camera2: camera at time t₂ (usually the same camera).
        rig: laser–camera rig (``T_camera_laser``), shared by both times.
        T_laser1_laser2: robot motion, mapping laser-2 points into the laser-1 frame
            (``lift_se2`` of the planar motion).
        rays1: optional precomputed camera-1 rays (:func:`camera_rays`), (H1, W1, 3).
        occlusion_tol: how far (m) before P a hit from camera 2 must be to count as occluding.

    Returns:
        :class:`WarpResult`. Differentiable in the motion, the rig, the model and the cameras'
        parameters (through the hit distances, the projection and the bilinear weights).

    Raises:
        ShapeError: ``image2`` does not match camera 2's size, or ``rays1`` camera 1's.
    """
    image2 = _check_image(image2, "image2")
    if tuple(image2.shape[:2]) != (camera2.height, camera2.width):
        raise ShapeError(
            f"image2: expected camera 2's size ({camera2.height}, {camera2.width}), got {tuple(image2.shape[:2])}"
        )
    uv, valid, in_view, occluded, hit = _map_and_masks(
        model, camera1, camera2, rig, T_laser1_laser2, rays1, occlusion_tol
    )
    sampled = bilinear(image2, uv[..., 0], uv[..., 1])
    mask = valid if sampled.ndim == 2 else valid[..., None]
    (warped,) = fusion_barrier(jnp.where(mask, sampled, 0.0))  # not recomputed by its consumers
    return WarpResult(warped=warped, valid=valid, map_xy=uv, hit=hit, in_view=in_view, occluded=occluded)
