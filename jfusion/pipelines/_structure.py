"""System 1: scene structure from range + vision.

Two laser scans and two images of a robot at times t₁ and t₂ → line segments → floor + wall model of
scan 1 → robot motion by Hausdorff-smoothed scan matching, refined photometrically through the
model → image 2 warped into image 1 through the model → per-pixel NCC marks where the model is wrong
(what the laser cannot see) → epipolar search votes those pixels into a 2D occupancy grid.

The photometric refinement is this library's addition to the paper's pipeline. Matching two noisy
segment sets is limited by the line fits of both scans: on two_cubes (SICK PLS, σ = 1.7 cm) the
matcher's translation error is 0.42 cm RMS over 32 noise seeds, at the Cramér–Rao bound of the two
scans (0.29 cm for one scan against a perfect map, × √2), and 0.7–0.9 cm in the tail. Near the
camera the floor moves by f·|Δt|/Z ≈ 3 px per centimetre there, enough for the 9 × 9 NCC to flag
correctly modelled floor (false alarms 2.6 % at 0.9 cm, 0.5 % at the true motion). The model already
predicts image 2 from image 1 for every motion, so the three motion parameters are refined by robust
photometric least squares over a sparse pixel grid (:func:`refine_motion`), which brings the error
to ~0.1 mm, and the image stage runs with that motion; ``match`` keeps the laser-only estimate.

Line extraction is host-side NumPy (discrete split-and-merge); the matcher and the whole image stage
(ray-cast, warp, NCC, threshold, epipolar voting) are jit-compiled JAX, compiled once per image size
and model capacity.

Based on: the range + vision scene-structure paper (``shared/seeds/range-visual-fusion-scene-structure.txt``).
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float

from ..cameras import AbstractCamera
from ..errors import InputError, ShapeError
from ..geometry import SE2, SE3, lift_se2, se2_xytheta
from ..kernels import GridSpec, VoteResult, bilinear, camera_rays, epipolar_vote, ncc, raycast, warp
from ..lines import LineParams, Segments, extract_lines
from ..model import LocalModel
from ..registration import AnnealSchedule, RegistrationResult2D, SmallNormal, match_hausdorff
from ..scan import SICK_PLS, LaserScan, Rig

__all__ = ["StructureConfig", "StructureResult", "scene_structure", "image_stage", "refine_motion"]


@dataclasses.dataclass(frozen=True, kw_only=True)
class StructureConfig:
    """Options of the System 1 pipeline.

    Attributes:
        lines: line-extraction thresholds; ``None`` → ``LineParams.for_profile(SICK_PLS)``, the
            noise model of System 1's scanner (σ = 1.7 cm; the bare ``LineParams()`` assumes
            σ = 5 cm, which lets IEPF keep a 0.45 m box face's corner unsplit when it lies near
            the end of an SOI cluster, and then drops the face).
        match_schedule: annealing stages of the scan matcher (:func:`jfusion.registration.match_hausdorff`).
            The default, three stages (τ = 0.4, 0.1, 0.02 m), needs ~28 Levenberg–Marquardt steps
            where the matcher's own four-stage default needs ~52, with the same poses on two_cubes
            (seeds 0–15 within 0.003 mm; seeds 0–7 converge from guesses up to ±0.4 m / ±10° off).
        match_tol: ``rtol`` = ``atol`` of each stage's solve (m, rad).
        refine_motion: refine the scan match's motion photometrically (:func:`refine_motion`).
        refine_stride: pixels of image 1 whose row and column are multiples of this take part.
        refine_scale: intensity scale c of the refinement's robust (Geman–McClure) loss.
        refine_steps: most Gauss–Newton steps of the refinement.
        refine_tol: ``rtol`` = ``atol`` of the refinement (m, rad).
        refine_max_shift, refine_max_turn: the refined motion is accepted only within this
            distance (m) and angle (rad) of the scan match (several σ of the matcher's error);
            otherwise the scan match is kept.
        ncc_window: odd NCC window side (px).
        ncc_threshold: a pixel with evidence is inconsistent when NCC < this.
        var_floor: window variance floor of the NCC (intensities in [0, 1]).
        min_votes_region: inconsistent pixels whose 3×3 neighbourhood holds fewer inconsistent
            pixels than this are dropped (isolated speckle, not an obstacle).
        grid_x, grid_y: occupancy grid extent in the laser-1 frame (m).
        cell_size: occupancy grid cell (m).
        majority_fill: also mark evidence pixels whose 3×3 neighbourhood is mostly (≥ 5 of 9)
            inconsistent (fills one-pixel holes, see ``_despeckle``).
        vote_capacity: most inconsistent pixels searched along their epipolar lines.
        vote_stride: search only pixels whose row and column are multiples of this.
        n_depths: depth candidates per searched pixel (uniform in inverse depth from ``near`` to
            15 m; only matches in front of the model are voted, see :func:`jfusion.kernels.epipolar_vote`).
        near: nearest depth searched (m).
        vote_threshold: smallest NCC accepted as a match in the epipolar search.
        vote_margin: the match must beat the model depth's NCC by this much.
        occlusion_tol: tolerance of the occlusion test from camera 2 (m).
        vote_extent: expected depth of an obstacle behind its visible surface (m): each match's
            vote is spread over that much of its ray behind the matched point, up to the model
            (``extent`` of :func:`jfusion.kernels.epipolar_vote`), so the grid's peak sits on the
            obstacle's footprint rather than on its visible faces. 0 votes the surface point only.
            The default, 0.2 m, is the mean chord behind the visible faces of a ~0.3 m box seen
            corner-on (half its diagonal): the scale of obstacle System 1 is meant to find.
        vote_extent_samples: points voted along that extent (spacing ``vote_extent`` / (n − 1)).
    """

    lines: LineParams | None = None
    match_schedule: AnnealSchedule = AnnealSchedule(temperatures=(0.4, 0.1, 0.02), loss_scales=(1.0, 0.3, 0.05))
    match_tol: float = 1e-5
    refine_motion: bool = True
    refine_stride: int = 8
    refine_scale: float = 0.05
    refine_steps: int = 15
    refine_tol: float = 1e-4
    refine_max_shift: float = 0.05
    refine_max_turn: float = math.radians(1.0)
    ncc_window: int = 9
    ncc_threshold: float = 0.5
    var_floor: float = 1e-4
    min_votes_region: int = 4
    majority_fill: bool = True
    grid_x: tuple[float, float] = (0.0, 6.0)
    grid_y: tuple[float, float] = (-3.0, 3.0)
    cell_size: float = 0.05
    vote_capacity: int = 1024
    vote_stride: int = 3
    n_depths: int = 64
    near: float = 0.5
    vote_threshold: float = 0.8
    vote_margin: float = 0.1
    occlusion_tol: float = 0.02
    vote_extent: float = 0.2
    vote_extent_samples: int = 5

    def grid(self) -> GridSpec:
        """The occupancy grid's :class:`GridSpec`."""
        return GridSpec.from_extent(self.grid_x, self.grid_y, self.cell_size)


class StructureResult(eqx.Module):
    """Everything System 1 computes for one frame pair.

    Attributes:
        segments1, segments2: line segments of scans 1 and 2 (laser frames).
        model: floor + walls of scan 1 (laser-1 frame).
        match: the scan match (laser only); ``match.T`` is its ``T_laser1_laser2`` in SE(2).
        motion: the ``T_laser1_laser2`` in SE(2) the image stage used: ``match.T`` refined
            photometrically when ``motion_refined``, else ``match.T``.
        motion_refined: whether the photometric refinement was run and accepted.
        T_laser1_laser2: ``motion`` lifted to SE(3).
        warped: (H, W) image 2 resampled into image 1's pixels through the model.
        warp_valid: (H, W) pixels whose warp is defined (hit, in image 2, not occluded).
        model_depth: (H, W) distance along camera 1's ray to the model (m, inf on a miss).
        consistency: (H, W) NCC of image 1 against the warped image 2 (0 without evidence).
        evidence: (H, W) pixels where a decision was possible (valid warp, texture in both).
        inconsistent: (H, W) pixels marked inconsistent (evidence & NCC < threshold, despeckled).
        votes: the epipolar search and its occupancy grid (laser-1 x, y).
    """

    segments1: Segments
    segments2: Segments
    model: LocalModel
    match: RegistrationResult2D
    motion: SE2
    motion_refined: Bool[Array, ""]
    T_laser1_laser2: SE3
    warped: Float[Array, "h w"]
    warp_valid: Bool[Array, "h w"]
    model_depth: Float[Array, "h w"]
    consistency: Float[Array, "h w"]
    evidence: Bool[Array, "h w"]
    inconsistent: Bool[Array, "h w"]
    votes: VoteResult

    @property
    def occupancy(self) -> Float[Array, "ny nx"]:
        """The occupancy grid (sum of accepted matches' NCC per cell)."""
        return self.votes.grid


def _despeckle(
    mask: Bool[Array, "h w"], min_count: int, evidence: Bool[Array, "h w"] | None = None
) -> Bool[Array, "h w"]:
    """Clean the inconsistency mask with 3×3 counts c(p) = Σ_{q ∈ N₃(p)} mask(q) (p included).

    Keeps pixels of ``mask`` with c ≥ ``min_count`` (drops isolated speckle) and, when
    ``evidence`` is given, also sets evidence pixels where the 3×3 majority is inconsistent
    (c ≥ 5 of 9: the binary median filter's fill, closing one-pixel holes inside an obstacle's
    region, never touching pixels without evidence).
    """
    if min_count <= 1 and evidence is None:
        return mask
    m = mask.astype(jnp.int32)
    p = jnp.pad(m, 1)
    rows = p[:-2] + p[1:-1] + p[2:]
    count = rows[:, :-2] + rows[:, 1:-1] + rows[:, 2:]
    out = mask & (count >= min_count)
    if evidence is not None:
        out = out | (evidence & (count >= 5))
    return out


@eqx.filter_jit
def image_stage(
    image1: Float[Array, "h w"],
    image2: Float[Array, "h w"],
    model: LocalModel,
    camera1: AbstractCamera,
    camera2: AbstractCamera,
    rig: Rig,
    T_laser1_laser2: SE3,
    rays1: Float[Array, "h w 3"],
    config: StructureConfig,
):
    """The jit-compiled image part of System 1: warp → NCC → inconsistency → epipolar voting.

    Returns (warp result, NCC result, inconsistent mask, votes). ``config`` is static (hashable).
    """
    return _image_stage(image1, image2, model, camera1, camera2, rig, T_laser1_laser2, rays1, config)


@eqx.filter_jit
def _device_part(seg1, seg2, odometry, image1, image2, camera1, camera2, rig, rays1, config):
    """Everything after line extraction as one compiled program (one dispatch, no eager ops):
    scan match, model, then :func:`image_stage`'s work, returning what :class:`StructureResult`
    keeps (XLA drops the other warp outputs: hit points, the surface ids' loop)."""
    match = match_hausdorff(
        seg1, seg2, init=odometry, schedule=config.match_schedule, rtol=config.match_tol, atol=config.match_tol
    )
    model = LocalModel.from_lines(seg1, laser_height=rig.laser_height)
    if config.refine_motion:
        motion, refined = _refine_motion(match.T, model, image1, image2, camera1, camera2, rig, rays1, config)
    else:
        motion, refined = match.T, jnp.zeros((), bool)
    T = lift_se2(motion)
    wr, nc, inconsistent, votes = _image_stage(image1, image2, model, camera1, camera2, rig, T, rays1, config)
    return match, motion, refined, T, model, wr.warped, wr.valid, wr.hit.depth, nc.ncc, nc.evidence, inconsistent, votes


def _photometric_residuals(y, args):
    """rᵢ = ψ(I₂(π₂(T_camera2_laser1(y) Pᵢ)) − I₁(pᵢ)), ψ(r) = r / √(1 + r²/c²); 0 where invalid.

    T_camera2_laser1(y) = T_camera_laser · T_laser1_laser2(y)⁻¹ is applied as
    R_cl Rz(θ)ᵀ (P − (x, y, 0)) + t_cl, written out per point on component-major P (3, N) with the
    rig's R_cl, t_cl fixed: composing jaxlie poses inside the solve costs ~20 scalar kernels per
    evaluation and its per-point quaternion product a gather and a 4 × 4 contraction on XLA CPU.
    """
    P, valid, i1, image2, camera2, R, t, c = args
    cs, sn = jnp.cos(y[2]), jnp.sin(y[2])
    dx, dy = P[0] - y[0], P[1] - y[1]
    q = (cs * dx + sn * dy, cs * dy - sn * dx, P[2])
    uv, ok = camera2.project(jnp.stack([R[i, 0] * q[0] + R[i, 1] * q[1] + R[i, 2] * q[2] + t[i] for i in range(3)], -1))
    r = bilinear(image2, uv[:, 0], uv[:, 1]) - i1
    r = jnp.where(valid & ok, r, 0.0)
    return r / jnp.sqrt(1.0 + (r / c) ** 2)


def _refine_motion(T0: SE2, model, image1, image2, camera1, camera2, rig, rays1, config):
    """:func:`refine_motion` inside a trace: (refined or start motion, accepted)."""
    s = config.refine_stride
    T_l1_c1 = rig.T_camera_laser.inverse()
    R1, c1 = T_l1_c1.rotation().as_matrix(), T_l1_c1.translation()
    d = rays1[::s, ::s].reshape(-1, 3) @ R1.T
    hit = jax.vmap(lambda di: raycast(model, c1, di))(d)
    i1 = image1[::s, ::s].reshape(-1)
    y0 = se2_xytheta(T0)
    dtype = jnp.result_type(y0.dtype, image1.dtype)
    y0 = y0.astype(dtype)
    T_cl = rig.T_camera_laser
    args = (hit.point.T.astype(dtype), hit.valid, i1.astype(dtype), image2.astype(dtype), camera2,
            T_cl.rotation().as_matrix().astype(dtype), T_cl.translation().astype(dtype),
            jnp.asarray(config.refine_scale, dtype))
    solver = optx.GaussNewton(rtol=config.refine_tol, atol=config.refine_tol, linear_solver=SmallNormal())
    sol = optx.least_squares(
        _photometric_residuals, solver, y0, args=args, max_steps=config.refine_steps, throw=False
    )
    y = sol.value
    dy = y - y0
    r0, r1 = _photometric_residuals(y0, args), _photometric_residuals(y, args)
    ok = (
        ((sol.result == optx.RESULTS.successful) | (sol.result == optx.RESULTS.max_steps_reached))
        & jnp.all(jnp.isfinite(y))
        & (jnp.sum(r1 * r1) <= jnp.sum(r0 * r0))
        & (jnp.hypot(dy[0], dy[1]) <= config.refine_max_shift)
        & (jnp.abs(dy[2]) <= config.refine_max_turn)
    )
    y = jnp.where(ok, y, y0)
    return SE2.from_xy_theta(y[0], y[1], y[2]), ok


def refine_motion(
    T_laser1_laser2: SE2,
    model: LocalModel,
    image1,
    image2,
    *,
    rig: Rig,
    camera1: AbstractCamera,
    camera2: AbstractCamera | None = None,
    config: StructureConfig = StructureConfig(),
) -> tuple[SE2, Bool[Array, ""]]:
    """Refine a planar motion by robust photometric least squares through the local model.

    For the pixels pᵢ of image 1 on a grid of stride ``config.refine_stride`` whose ray hits the
    model at Pᵢ (laser-1 frame, independent of the motion), minimise over y = (x, y, θ)

        ½ Σᵢ ρ(I₂(π₂(T_camera2_laser1(y) Pᵢ)) − I₁(pᵢ)),   ρ(r) = r² / (1 + r²/c²)

    (Geman–McClure at intensity scale c = ``config.refine_scale``: pixels where the model is
    wrong — an obstacle the laser missed, occlusion from camera 2 — stop pulling once their
    residual exceeds a few c), with optimistix Gauss–Newton (closed-form 3 × 3 normal equations)
    from the given motion. Bilinear sampling gives a basin of a few pixels of image motion; the
    scan match starts within ~3 px. The refined motion is returned only when the solve converged
    (or used all its steps) to a finite motion with a cost no higher than the start's, within
    ``refine_max_shift`` / ``refine_max_turn`` of it; otherwise the start.

    Args:
        T_laser1_laser2: the starting motion (the scan match), SE(2).
        model: local model of scan 1 (laser-1 frame).
        image1, image2: (H, W) grey images in [0, 1] at t₁ and t₂.
        rig: the laser–camera rig.
        camera1, camera2: the cameras at t₁ and t₂ (``camera2`` defaults to ``camera1``).
        config: the ``refine_*`` options.

    Returns:
        (motion, accepted): the refined ``T_laser1_laser2`` in SE(2) and whether it was accepted.
    """
    camera2 = camera1 if camera2 is None else camera2
    im1 = _gray(image1, "image1", camera1)
    im2 = _gray(image2, "image2", camera2)
    return _refine_motion_jit(T_laser1_laser2, model, im1, im2, camera1, camera2, rig, _rays(camera1), config)


_refine_motion_jit = eqx.filter_jit(_refine_motion)


def _image_stage(image1, image2, model, camera1, camera2, rig, T_laser1_laser2, rays1, config):
    wr = warp(image2, model, camera1, camera2, rig, T_laser1_laser2, rays1=rays1, occlusion_tol=config.occlusion_tol)
    nc = ncc(image1, wr.warped, window=config.ncc_window, valid=wr.valid, var_floor=config.var_floor)
    inconsistent = _despeckle(
        nc.evidence & (nc.ncc < config.ncc_threshold), config.min_votes_region,
        nc.evidence if config.majority_fill else None,
    )
    votes = epipolar_vote(
        image1, image2, inconsistent, model, camera1, camera2, rig, T_laser1_laser2,
        grid=config.grid(), capacity=config.vote_capacity, n_depths=config.n_depths, near=config.near,
        window=config.ncc_window, threshold=config.vote_threshold, margin=config.vote_margin,
        var_floor=config.var_floor, stride=config.vote_stride, extent=config.vote_extent,
        extent_samples=config.vote_extent_samples,
    )
    return wr, nc, inconsistent, votes


def _gray(image, name: str, camera: AbstractCamera):
    img = jnp.asarray(image)
    if img.ndim == 3 and img.shape[-1] == 3:
        img = img @ jnp.asarray([0.299, 0.587, 0.114], dtype=img.dtype if jnp.issubdtype(img.dtype, jnp.floating) else float)
    if img.ndim != 2:
        raise ShapeError(f"{name}: expected an (H, W) or (H, W, 3) image, got shape {tuple(jnp.shape(image))}")
    if tuple(img.shape) != (camera.height, camera.width):
        raise ShapeError(f"{name}: expected the camera's size ({camera.height}, {camera.width}), got {tuple(img.shape)}")
    if not jnp.issubdtype(img.dtype, jnp.floating):
        img = img.astype(float) / 255.0
    return img


def scene_structure(
    scan1: LaserScan,
    image1,
    scan2: LaserScan,
    image2,
    *,
    rig: Rig,
    camera1: AbstractCamera,
    camera2: AbstractCamera | None = None,
    odometry: SE2 | None = None,
    config: StructureConfig = StructureConfig(),
) -> StructureResult:
    """Run System 1 on one frame pair.

    Args:
        scan1, scan2: laser scans at t₁ and t₂.
        image1, image2: (H, W) grey or (H, W, 3) RGB images at t₁ and t₂ (float in [0, 1], or
            uint8), from ``camera1`` and ``camera2``.
        rig: laser–camera rig (``T_camera_laser``, laser height).
        camera1: the camera model (pinhole or omnidirectional).
        camera2: the camera at t₂ (default: ``camera1``).
        odometry: initial guess of ``T_laser1_laser2`` in SE(2) for the scan matcher (identity when
            ``None``).
        config: pipeline options.

    Returns:
        :class:`StructureResult`.

    Raises:
        ShapeError: images that do not match the cameras.
        InputError: a scan without any line segment (the model would be the floor only and
            the motion unobservable).
    """
    camera2 = camera1 if camera2 is None else camera2
    im1 = _gray(image1, "image1", camera1)
    im2 = _gray(image2, "image2", camera2)
    params = LineParams.for_profile(SICK_PLS) if config.lines is None else config.lines
    seg1 = extract_lines(scan1, params)
    seg2 = extract_lines(scan2, params)
    found1, found2 = bool(np.any(np.asarray(seg1.valid))), bool(np.any(np.asarray(seg2.valid)))
    if not (found1 and found2):
        which = "scan1" if not found1 else "scan2"
        raise InputError(f"{which}: no line segment found (empty or all-invalid scan?); cannot build the model")
    h = np.asarray(rig.laser_height)
    if not np.all(h > 0):
        raise InputError(f"rig.laser_height: must be > 0, got {h}")
    (match, motion, refined, T, model, warped, warp_valid, model_depth, consistency, evidence, inconsistent,
     votes) = _device_part(seg1, seg2, odometry, im1, im2, camera1, camera2, rig, _rays(camera1), config)
    return StructureResult(
        segments1=seg1,
        segments2=seg2,
        model=model,
        match=match,
        motion=motion,
        motion_refined=refined,
        T_laser1_laser2=T,
        warped=warped,
        warp_valid=warp_valid,
        model_depth=model_depth,
        consistency=consistency,
        evidence=evidence,
        inconsistent=inconsistent,
        votes=votes,
    )


_RAYS: dict = {}


def _rays(camera: AbstractCamera):
    """Camera-1 rays, cached per camera (they depend only on the intrinsics)."""
    leaves = tuple(v for x in jax.tree.leaves(camera) for v in np.asarray(x).ravel().tolist())
    key = (type(camera).__name__, camera.width, camera.height, leaves)
    if key not in _RAYS:
        if len(_RAYS) > 8:
            _RAYS.clear()
        _RAYS[key] = camera_rays(camera)
    return _RAYS[key]
