"""Batch evaluation: run any pipeline stage over many frames at once, on one device or many.

:func:`batch_map` is ``jax.jit(jax.vmap(fn))`` made safe and scalable for evaluation runs:

* **One device** (a CPU, one GPU): the batch is vmapped, in chunks of ``chunk_size`` items so that
  memory stays bounded (one compilation for every chunk; the last one is padded).
* **Several devices**: the batch axis is sharded over a 1-D :class:`jax.sharding.Mesh` of the
  devices (axis name ``"batch"``). Every chunk is padded to a multiple of the device count, placed
  with ``jax.device_put`` and a ``NamedSharding(mesh, PartitionSpec("batch"))``, and the vmapped
  ``fn`` is compiled with batch-sharded inputs and outputs (``jax.jit(..., in_shardings=,
  out_shardings=)``): XLA's SPMD partitioner gives every device its own rows; unbatched arguments
  are replicated. The only communication is the "is any item still iterating?" flag of batched
  ``while`` loops (solvers), which keeps the devices' loops in step as ``vmap`` does on one device.
  The caller's code does not change between a CPU, one GPU or eight.

``jax.shard_map`` would be the other way to split the work, but optimistix/lineax solves fail
inside it with lineax 0.1.1 ("pytree does not match out_structure", lineax issue #185), so the
partitioner does it.

Padding repeats the last item of the batch (never zeros, which could be degenerate input for a
solver) and is dropped from the result. Items never interact: row i of the result is ``fn`` of
row i of the batched arguments, exactly as a Python loop over the items would give, up to the
floating-point reassociation XLA may apply when it vectorises.

Thin helpers run two common stages over many frames: :func:`consistency` (ray-cast + warp + NCC,
the consistency test of System 1) and :func:`plicp_pairs` (point-to-line ICP over scan pairs).
Any other stage — the whole image stage of System 1, a calibration residual, the Shepard filling
of many sweeps — is a ``batch_map`` call away.

Example:
    >>> from jfusion import batch, kernels
    >>> scores = batch.batch_map(lambda a, b: kernels.ncc(a, b).score, images1, images2)  # doctest: +SKIP
    >>> res = batch.batch_map(warp_one, images2, models, Ts, in_axes=(0, None, 0), chunk_size=32)  # doctest: +SKIP

Based on: the JAX sharding model (``jax.sharding``: "Distributed arrays and
automatic parallelization" in the JAX documentation); the chunked ``vmap`` of
:func:`jfusion.registration.pairwise_odometry`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec, SingleDeviceSharding
from jaxtyping import Array, Bool, Float

from . import geometry
from .cameras import AbstractCamera
from .errors import DTypeError, InputError, ShapeError
from .geometry import SE3
from .model import LocalModel
from .scan import LaserScan, Rig

if TYPE_CHECKING:
    from .registration import PLICPConfig, RegistrationResult2D

__all__ = ["BATCH_AXIS", "batch_map", "batch_mesh", "Consistency", "consistency", "plicp_pairs"]

BATCH_AXIS = "batch"
"""Name of the mesh axis the batch is sharded over."""


# --------------------------------------------------------------------------------------------------
# devices and mesh


def _resolve_devices(devices) -> tuple:
    if devices is None:
        return tuple(jax.devices())
    if isinstance(devices, bool):
        raise InputError(f"devices: expected None, a device count or a sequence of jax devices, got {devices!r}")
    if isinstance(devices, int):
        avail = jax.devices()
        if not 1 <= devices <= len(avail):
            raise InputError(f"devices: asked for {devices} device(s), {len(avail)} available ({avail[0].platform})")
        return tuple(avail[:devices])
    try:
        devs = tuple(devices)
    except TypeError:
        raise InputError(
            f"devices: expected None, a device count or a sequence of jax devices, got {type(devices).__name__}"
        ) from None
    if not devs:
        raise InputError("devices: the sequence of devices is empty")
    bad = [d for d in devs if not isinstance(d, jax.Device)]
    if bad:
        raise InputError(f"devices: expected jax devices (jax.devices()), got {type(bad[0]).__name__}")
    if len(set(devs)) != len(devs):
        raise InputError("devices: a device is listed twice")
    if len({d.platform for d in devs}) > 1:
        raise InputError(f"devices: all devices must share one platform, got {sorted({d.platform for d in devs})}")
    return devs


def batch_mesh(*, devices: Sequence[jax.Device] | int | None = None) -> Mesh:
    """The 1-D device mesh :func:`batch_map` shards the batch over (axis :data:`BATCH_AXIS`).

    Args:
        devices: ``None`` (every device of the default backend, ``jax.devices()``), a count (the
            first n of them) or a sequence of devices of one platform.

    Returns:
        ``jax.sharding.Mesh`` of shape (n_devices,), axis name ``"batch"``. Place your own arrays
        with ``NamedSharding(mesh, PartitionSpec("batch"))`` to hand them over without a copy.

    Raises:
        InputError: an empty or mixed-platform device list, or more devices than there are.
    """
    return Mesh(np.array(_resolve_devices(devices), dtype=object), (BATCH_AXIS,))


# --------------------------------------------------------------------------------------------------
# argument analysis


class _Spec(NamedTuple):
    """The structure of one argument without its arrays: the cache key of its compiled program."""

    treedef: Any
    is_array: tuple[bool, ...]
    static: tuple[Any, ...]
    batched: bool

    def rebuild(self, dynamic) -> Any:
        it = iter(dynamic)
        leaves = [next(it) if a else s[1] for a, s in zip(self.is_array, self.static)]
        return jax.tree_util.tree_unflatten(self.treedef, leaves)


class _Arg:
    """One positional argument split into array leaves (dynamic) and the rest (static)."""

    def __init__(self, index: int, value: Any, axis: int | None):
        self.index = index
        self.axis = axis
        flat, treedef = jax.tree_util.tree_flatten_with_path(value)
        paths = [f"args[{index}]" + jax.tree_util.keystr(p) for p, _ in flat]
        leaves = [leaf for _, leaf in flat]
        is_array = tuple(eqx.is_array(leaf) for leaf in leaves)
        self.dynamic = [leaf for leaf, a in zip(leaves, is_array) if a]
        self.dyn_paths = [p for p, a in zip(paths, is_array) if a]
        static = []
        for leaf, a, path in zip(leaves, is_array, paths):
            if a:
                static.append(None)
                continue
            if axis is not None:
                raise DTypeError(
                    f"{path}: batched arguments may hold only arrays, got {type(leaf).__name__} "
                    f"({leaf!r:.60}); pass it in an argument with in_axes None, or close over it"
                )
            try:
                hash(leaf)
            except TypeError:
                raise InputError(
                    f"{path}: non-array leaves of unbatched arguments are compile-time constants and must be "
                    f"hashable; got {type(leaf).__name__}"
                ) from None
            static.append((type(leaf), leaf))
        self.spec = _Spec(treedef, is_array, tuple(static), axis is not None)


def _axes(in_axes, n: int) -> tuple[int | None, ...]:
    def ok(a):
        return a is None or (isinstance(a, int) and not isinstance(a, bool))

    if ok(in_axes):
        axes = (in_axes,) * n
    elif isinstance(in_axes, (tuple, list)):
        if len(in_axes) != n:
            raise InputError(f"in_axes: got {len(in_axes)} entries for {n} positional argument(s)")
        if not all(ok(a) for a in in_axes):
            raise InputError(f"in_axes: entries must be ints (the batch axis) or None (unbatched), got {in_axes!r}")
        axes = tuple(in_axes)
    else:
        raise InputError(f"in_axes: expected an int, None or a tuple of them (one per argument), got {in_axes!r}")
    if all(a is None for a in axes):
        raise InputError("in_axes: no argument is batched (every entry is None)")
    return axes


def _batch_size(args: list[_Arg]) -> int:
    sizes: dict[int, list[str]] = {}
    for a in args:
        if a.axis is None:
            continue
        if not a.dynamic:
            raise InputError(f"args[{a.index}]: batched argument holds no arrays (in_axes {a.axis})")
        for leaf, path in zip(a.dynamic, a.dyn_paths):
            nd = np.ndim(leaf)
            if not -nd <= a.axis < nd:
                raise ShapeError(
                    f"{path}: batch axis {a.axis} does not exist in an array of shape {tuple(np.shape(leaf))}"
                )
            sizes.setdefault(int(np.shape(leaf)[a.axis]), []).append(path)
    if len(sizes) > 1:
        detail = "; ".join(f"{b} in {', '.join(p[:3])}{' ...' if len(p) > 3 else ''}" for b, p in sorted(sizes.items()))
        raise ShapeError(f"batched arguments disagree on the batch size: {detail}")
    (b,) = sizes
    if b == 0:
        raise ShapeError(f"empty batch: {next(iter(sizes.values()))[0]} has 0 items along the batch axis")
    return b


def _to_front(leaf, axis: int):
    if axis in (0, -np.ndim(leaf)):
        return leaf
    mod = np if isinstance(leaf, (np.ndarray, np.generic)) else jnp
    return mod.moveaxis(leaf, axis, 0)


# --------------------------------------------------------------------------------------------------
# the compiled program, one per (function, argument structure, devices, vmap_size)


@functools.lru_cache(maxsize=64)
def _program(fn, specs: tuple[_Spec, ...], devices: tuple, vmap_size: int | None):
    """jit(vmap(fn)) over the batched arguments' array leaves (``b_items``, in argument order) with
    the unbatched ones (``u_items``) shared; on several devices, compiled for batch-sharded inputs
    and outputs (XLA's partitioner gives each device its rows of the vmapped batch)."""
    n_dev = len(devices)
    mesh = None if n_dev == 1 else Mesh(np.array(devices, dtype=object), (BATCH_AXIS,))

    def call(b_items, u_items):
        bi, ui = iter(b_items), iter(u_items)
        return fn(*(s.rebuild(next(bi) if s.batched else next(ui)) for s in specs))

    def grouped(b_dyn, u_dyn):
        if n_dev == 1:  # no device axis: an outer vmap would batch the loops and gathers anyway
            return jax.lax.map(lambda b: call(b, u_dyn), b_dyn, batch_size=vmap_size)
        # (C, ...) → (D, C/D, ...): one row per device, mapped sequentially in groups of vmap_size
        split = jax.tree.map(lambda x: x.reshape((n_dev, x.shape[0] // n_dev) + x.shape[1:]), b_dyn)
        if mesh is not None:
            split = jax.lax.with_sharding_constraint(split, NamedSharding(mesh, PartitionSpec(BATCH_AXIS)))
        out = jax.vmap(lambda rows: jax.lax.map(lambda b: call(b, u_dyn), rows, batch_size=vmap_size))(split)
        return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), out)

    def per_call(b_dyn, u_dyn):
        if vmap_size is None:
            return jax.vmap(call, in_axes=(0, None))(b_dyn, u_dyn)
        return grouped(b_dyn, u_dyn)

    if mesh is None:
        return jax.jit(per_call), None
    b_shard, u_shard = NamedSharding(mesh, PartitionSpec(BATCH_AXIS)), NamedSharding(mesh, PartitionSpec())
    return jax.jit(per_call, in_shardings=(b_shard, u_shard), out_shardings=b_shard), mesh


@functools.lru_cache(maxsize=64)
def _assemble(n_parts: int, total: int, sharding):
    """Concatenate chunk outputs and drop the padding, in one jitted call."""

    def f(parts):
        return jax.tree.map(lambda *xs: (xs[0] if n_parts == 1 else jnp.concatenate(xs, axis=0))[:total], *parts)

    return jax.jit(f, out_shardings=sharding)


def _rows(leaf, idx: np.ndarray | None):
    if idx is None:
        return leaf
    if isinstance(leaf, (np.ndarray, np.generic)):
        return np.take(leaf, idx, axis=0)
    return jnp.take(leaf, jnp.asarray(idx), axis=0)


def batch_map(
    fn: Callable[..., Any],
    *args: Any,
    in_axes: int | None | Sequence[int | None] = 0,
    chunk_size: int | None = None,
    devices: Sequence[jax.Device] | int | None = None,
    vmap_size: int | None = None,
) -> Any:
    """``fn`` applied to every item of a batch: vmapped on one device, sharded over several.

    Row i of every output leaf is ``fn(*items_i)``, where ``items_i`` takes row i of each batched
    argument (along its ``in_axes`` axis) and the unbatched arguments whole. The batch of B items
    runs in ⌈B / C⌉ calls of one compiled program, C = ``chunk_size`` (default: B) rounded up to a
    multiple of the device count D; each call gives C / D items to every device.

    Args:
        fn: the per-item function, written for one frame (a jitted stage, a lambda closing over
            options...). It must be traceable: pure JAX on the item's arrays, returning a pytree
            of arrays. Keep the same function object between calls to reuse its compilation.
        *args: pytrees (arrays, ``LaserScan``, ``LocalModel``, SE2/SE3, tuples...). Batched ones
            carry the batch on axis ``in_axes`` of every array leaf and may hold only arrays;
            unbatched ones are shared by every item — their array leaves are replicated to every
            device, their other leaves (floats, configs, functions) are compile-time constants
            and must be hashable.
        in_axes: the batch axis of every argument (an int), or one entry per argument: an int,
            or ``None`` for an unbatched argument. Outputs always carry the batch on axis 0.
        chunk_size: items per compiled call (bounds memory: the vmapped intermediates of a chunk
            live at once); ``None`` runs the whole batch in one call.
        devices: ``None`` (all devices of the default backend), a count, or a sequence of jax
            devices; see :func:`batch_mesh`.
        vmap_size: items vectorised together on a device; ``None`` vmaps a device's whole share,
            smaller values run it as a ``lax.map`` over groups of ``vmap_size`` (on a CPU, image-
            sized items often run faster in small groups, which keep their intermediates in cache).

    Returns:
        the pytree ``fn`` returns, every leaf with a leading batch axis of B. On several devices
        with B a multiple of D, the leaves stay batch-sharded over the devices that computed them (``NamedSharding(mesh, PartitionSpec("batch"))``); otherwise the
        rows are gathered on the first device (a jax array cannot be split unevenly).

    Raises:
        InputError: ``fn`` not callable, no arguments or no batched argument, a bad ``in_axes``,
            ``chunk_size``, ``vmap_size`` or ``devices``, an unhashable constant.
        ShapeError: batched arguments of different batch sizes, an empty batch, or a batch axis
            an array does not have (each message names the argument, e.g. ``args[1].ranges``).
        DTypeError: a batched argument with a leaf that is not an array.

    Example:
        NCC of image 1 against image 2 warped through the model, for 500 frame pairs, over every
        GPU of the machine (or the CPU), 64 frames per call::

            def one(image1, image2, model, T):
                w = kernels.warp(image2, model, camera, camera, rig, T)
                return kernels.ncc(image1, w.warped, valid=w.valid).score

            scores = batch_map(one, images1, images2, models, Ts, chunk_size=64)   # (500, H, W)
    """
    if not callable(fn):
        raise InputError(f"fn: expected a callable, got {type(fn).__name__}")
    if not args:
        raise InputError("args: batch_map needs at least one (batched) argument")
    for name, v in (("chunk_size", chunk_size), ("vmap_size", vmap_size)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
            raise InputError(f"{name}: expected a positive int or None, got {v!r}")
    axes = _axes(in_axes, len(args))
    parsed = [_Arg(i, a, ax) for i, (a, ax) in enumerate(zip(args, axes))]
    total = _batch_size(parsed)
    devs = _resolve_devices(devices)
    n_dev = len(devs)

    step = total if chunk_size is None else min(chunk_size, total)
    step = -(-step // n_dev) * n_dev
    n_chunks = -(-total // step)
    padded = n_chunks * step

    prog, mesh = _program(fn, tuple(a.spec for a in parsed), devs, vmap_size)
    if mesh is None:
        b_shard = u_shard = SingleDeviceSharding(devs[0])
    else:
        b_shard, u_shard = NamedSharding(mesh, PartitionSpec(BATCH_AXIS)), NamedSharding(mesh, PartitionSpec())

    b_dyn = [[_to_front(leaf, a.axis) for leaf in a.dynamic] for a in parsed if a.axis is not None]
    u_dyn = jax.device_put([a.dynamic for a in parsed if a.axis is None], u_shard)

    outs = []
    for c in range(n_chunks):
        start = c * step
        idx = None if (n_chunks == 1 and padded == total) else np.minimum(np.arange(start, start + step), total - 1)
        chunk = jax.tree.map(lambda leaf: _rows(leaf, idx), b_dyn)
        outs.append(prog(jax.device_put(chunk, b_shard), u_dyn))
    if n_chunks == 1 and padded == total:
        return outs[0]
    if mesh is not None and total % n_dev == 0:
        return _assemble(len(outs), total, b_shard)(outs)
    # the rows cannot be split evenly over the devices: gather them on the first one
    return _assemble(len(outs), total, None)(jax.device_put(outs, SingleDeviceSharding(devs[0])))


# --------------------------------------------------------------------------------------------------
# helpers for common stages


class Consistency(eqx.Module):
    """The consistency test of many frame pairs: image 2 warped into image 1 through the model, and
    their windowed NCC (see :func:`jfusion.kernels.warp`, :func:`jfusion.kernels.ncc`).

    Attributes:
        warped: (B, H, W) image 2 resampled into image 1's pixels; 0 where ``valid`` is False.
        valid: (B, H, W) pixels whose warp is defined (hit, in view of camera 2, not occluded).
        score: (B, H, W) NCC ∈ [−1, 1] where there is evidence, ``kernels.NO_EVIDENCE`` (−2)
            elsewhere.
    """

    warped: Float[Array, "b h w"]
    valid: Bool[Array, "b h w"]
    score: Float[Array, "b h w"]

    @property
    def evidence(self) -> Bool[Array, "b h w"]:
        """Pixels with a valid warp and texture in both images."""
        return self.score >= -1.0

    @property
    def ncc(self) -> Float[Array, "b h w"]:
        """The NCC, 0 where there is no evidence."""
        return jnp.where(self.evidence, self.score, 0.0)

    @property
    def mean_ncc(self) -> Float[Array, " b"]:
        """Per frame, the mean NCC over the pixels with evidence (0 when none has any):
        the scalar consistency score of a frame pair, Σ_e NCC / max(1, |e|)."""
        e = self.evidence
        n = jnp.sum(e, axis=(-2, -1))
        return jnp.sum(self.ncc, axis=(-2, -1)) / jnp.maximum(n, 1).astype(self.score.dtype)


def _consistency_item(image1, image2, model, T, camera1, camera2, rig, rays1, window, var_floor, occlusion_tol):
    from .kernels import ncc, warp

    w = warp(image2, model, camera1, camera2, rig, T, rays1=rays1, occlusion_tol=occlusion_tol)
    res = ncc(image1, w.warped, window=window, valid=w.valid, var_floor=var_floor)
    return Consistency(warped=w.warped, valid=w.valid, score=res.score)


def consistency(
    images1,
    images2,
    models: LocalModel,
    T_laser1_laser2: SE3,
    *,
    camera1: AbstractCamera,
    rig: Rig,
    camera2: AbstractCamera | None = None,
    window: int = 9,
    var_floor: float = 1e-4,
    occlusion_tol: float = 0.02,
    chunk_size: int | None = None,
    devices: Sequence[jax.Device] | int | None = None,
    vmap_size: int | None = None,
) -> Consistency:
    """Ray-cast + warp + NCC of B frame pairs, batched with :func:`batch_map`.

    For frame pair i, image 2 is warped into camera 1's pixels through model i and motion i,
    Ĩ₂ = I₂ ∘ π₂ ∘ T_c2_l1 ∘ raycast₁, and compared with image 1 by the windowed NCC
    (System 1's consistency test, :func:`jfusion.pipelines.image_stage` without the voting).

    Args:
        images1: (B, H1, W1) grey images of camera 1 (float, intensities in [0, 1]).
        images2: (B, H2, W2) grey images of camera 2.
        models: a batched :class:`LocalModel` (leaves with a leading B, e.g. ``jax.vmap`` of
            ``LocalModel.from_lines``, or ``jax.tree.map(jnp.stack, ...)``), or one model shared
            by every pair (laser-1 frame).
        T_laser1_laser2: (B,) batched SE3 robot motions (``lift_se2`` of the planar ones), or one
            motion shared by every pair.
        camera1: camera at t₁; camera2: camera at t₂ (default ``camera1``); rig: the laser–camera
            rig. All three are shared by every pair.
        window, var_floor: NCC window side (odd, px) and variance floor, as in :func:`kernels.ncc`.
        occlusion_tol: occlusion tolerance of the warp (m).
        chunk_size, devices: as in :func:`batch_map`.
        vmap_size: as in :func:`batch_map`; ``None`` means 1 on CPU devices (pairs one after the
            other: vmapped, the pairs' 640×480 intermediates all live at once and ran 1.4× slower
            than a loop of single-pair calls) and the whole share on other devices.

    Returns:
        :class:`Consistency` with (B, H1, W1) fields and the per-frame ``mean_ncc``.

    Raises:
        InputError, ShapeError: as :func:`batch_map`, :func:`kernels.warp` and :func:`kernels.ncc`.

    Example:
        >>> c = consistency(ims1, ims2, models, Ts, camera1=cam, rig=rig, chunk_size=16)  # doctest: +SKIP
        >>> c.mean_ncc        # (B,) one consistency score per frame pair               # doctest: +SKIP
    """
    from .kernels import camera_rays

    if not isinstance(models, LocalModel):
        raise InputError(f"models: expected a jfusion LocalModel, got {type(models).__name__}")
    if not isinstance(T_laser1_laser2, SE3):
        raise InputError(f"T_laser1_laser2: expected a jaxlie SE3 (lift_se2 of the motion), got {type(T_laser1_laser2).__name__}")
    camera2 = camera1 if camera2 is None else camera2
    model_axis = 0 if np.ndim(models.floor_z) == 1 else None
    T_axis = 0 if T_laser1_laser2.wxyz_xyz.ndim == 2 else None
    rays1 = camera_rays(camera1)
    if vmap_size is None and all(d.platform == "cpu" for d in _resolve_devices(devices)):
        vmap_size = 1
    return batch_map(
        _consistency_item,
        images1, images2, models, T_laser1_laser2, camera1, camera2, rig, rays1,
        int(window), float(var_floor), float(occlusion_tol),
        in_axes=(0, 0, model_axis, T_axis, None, None, None, None, None, None, None),
        chunk_size=chunk_size, devices=devices, vmap_size=vmap_size,
    )  # fmt: skip


def _plicp_item(scan1, scan2, x0, config):
    from .registration import plicp

    return plicp(scan1, scan2, init=geometry.se2(x0[0], x0[1], x0[2]), config=config)


def plicp_pairs(
    scans1: LaserScan,
    scans2: LaserScan,
    *,
    init=None,
    config: PLICPConfig | None = None,
    chunk_size: int | None = None,
    devices: Sequence[jax.Device] | int | None = None,
    vmap_size: int | None = None,
) -> RegistrationResult2D:
    """Point-to-line ICP of B scan pairs (scan 2 of pair i onto scan 1 of pair i), batched with
    :func:`batch_map`: ``T_1_2`` of every pair, with p1 = T @ p2.

    Args:
        scans1: reference scans, a :class:`LaserScan` whose leaves carry a leading batch axis B
            (``jax.tree.map(lambda *a: jnp.stack(a), *scans)``).
        scans2: moving scans, batched like ``scans1`` (the beam counts may differ from scans1's).
        init: (B, 3) initial guesses (x, y, θ) of ``T_1_2`` (m, rad), or a batched SE2; identity
            when ``None``.
        config: :class:`jfusion.registration.PLICPConfig` shared by every pair.
        chunk_size, devices, vmap_size: as in :func:`batch_map`. Vmapped pairs iterate until the
            slowest of them converges, but a round of a vmapped group costs little more than a
            round of one pair: groups of ``vmap_size=8`` are the fastest on a CPU (see
            ``jfusion bench --suite batch``); on an accelerator vmap the whole batch. On one
            device :func:`jfusion.registration.plicp_batch` is faster still: its lanes take the
            next pair as soon as their match converges (no group waits for its slowest pair).

    Returns:
        :class:`jfusion.registration.RegistrationResult2D` with a leading batch axis B.

    Raises:
        InputError, ShapeError: not LaserScans, a bad ``init`` shape, or as :func:`batch_map`.

    Example:
        >>> res = plicp_pairs(scans[:-1], scans[1:], chunk_size=256)   # doctest: +SKIP
        >>> res.T.translation()   # (B, 2)                               # doctest: +SKIP
    """
    from .registration import PLICPConfig

    if not isinstance(scans1, LaserScan) or not isinstance(scans2, LaserScan):
        raise InputError("scans1/scans2: expected batched jfusion LaserScan objects")
    cfg = PLICPConfig() if config is None else config
    if not isinstance(cfg, PLICPConfig):
        raise InputError(f"config: expected a PLICPConfig, got {type(cfg).__name__}")
    if scans1.ranges.ndim != 2 or scans2.ranges.ndim != 2:
        raise ShapeError(
            f"scans1/scans2: expected batched scans with (B, N) ranges, got {tuple(scans1.ranges.shape)} and "
            f"{tuple(scans2.ranges.shape)}"
        )
    b = scans1.ranges.shape[0]
    dtype = jnp.result_type(scans1.ranges.dtype, scans2.ranges.dtype)
    if init is None:
        x0 = np.zeros((b, 3), dtype)
    else:
        x0 = geometry.se2_xytheta(init) if isinstance(init, geometry.SE2) else init
        if tuple(np.shape(x0)) != (b, 3):
            raise ShapeError(f"init: expected ({b}, 3) (x, y, θ) rows or a batched SE2, got shape {tuple(np.shape(x0))}")
    return batch_map(
        _plicp_item, scans1, scans2, x0, cfg, in_axes=(0, 0, 0, None), chunk_size=chunk_size, devices=devices, vmap_size=vmap_size
    )
