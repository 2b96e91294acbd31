"""jit-compiled JAX kernels, each written for one item and vmapped by callers.

* :func:`raycast` / :func:`raycast_image`: first hit of camera rays with the local model;
* :func:`warp`: image 2 resampled into image 1's pixels through the model, with validity;
  :func:`remap` is the bare bilinear resampler (``cv2.remap``-like);
* :func:`ncc`: windowed normalised cross-correlation with "no evidence" for flat windows;
  :func:`ncc_batch` runs it over N pairs into a reusable output buffer;
* :func:`epipolar_vote`: depth search along epipolar lines for inconsistent pixels, voted into a
  floor-plane occupancy grid.
"""

from ._epipolar import GridSpec as GridSpec, VoteResult as VoteResult, epipolar_vote as epipolar_vote
from ._ncc import NO_EVIDENCE as NO_EVIDENCE, NCCResult as NCCResult, ncc as ncc, ncc_batch as ncc_batch
from ._raycast import RayHit as RayHit, camera_rays as camera_rays, raycast as raycast, raycast_image as raycast_image
from ._sample import bilinear as bilinear, remap as remap
from ._warp import WarpResult as WarpResult, camera2_pose as camera2_pose, warp as warp, warp_map as warp_map
from ._shepard import FilledGrid as FilledGrid, shepard_fill as shepard_fill, shepard_offsets as shepard_offsets
from ._voxel import VoxelCloud as VoxelCloud, voxel_downsample as voxel_downsample

__all__ = [
    "RayHit",
    "raycast",
    "raycast_image",
    "camera_rays",
    "bilinear",
    "remap",
    "WarpResult",
    "warp",
    "warp_map",
    "camera2_pose",
    "NCCResult",
    "NO_EVIDENCE",
    "ncc",
    "ncc_batch",
    "GridSpec",
    "VoteResult",
    "epipolar_vote",
    "FilledGrid",
    "shepard_fill",
    "shepard_offsets",
    "VoxelCloud",
    "voxel_downsample",
]
