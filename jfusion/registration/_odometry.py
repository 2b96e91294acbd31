"""Scan matching by name, and laser odometry over whole logs: batched pairs or keyframe-sequential.

* :func:`match_scans` — one entry point for every 2D matcher (``"pl-icp"``: :func:`plicp` on the
  scans; ``"hausdorff"``: :func:`match_hausdorff` on the segments :func:`jfusion.lines.extract_lines`
  finds), all returning :class:`RegistrationResult2D`; batched scans (a leading axis) are matched
  pair by pair with ``vmap``.
* :func:`pairwise_odometry` — every consecutive pair (i, i + 1) of a log, vmapped in chunks of
  ``chunk_size`` pairs (one compilation, bounded memory), with a progress bar.
* :func:`sequential_odometry` — each scan matched against the current *keyframe* (a past scan),
  with the odometry composed onto the last estimate as the initial guess; a new keyframe starts
  when the motion since the keyframe exceeds ``keyframe_distance``/``keyframe_angle`` or the match
  degrades. Errors then accumulate only from keyframe to keyframe, not at every scan. With
  ``map_radius`` each scan is matched to a *map* instead: a virtual scan of the last keyframes
  (the local map), and of the keyframes of an earlier visit where the robot comes back, which
  removes the drift accumulated since (scan matching alone, no pose graph), for the best accuracy.

Poses are ``T_world_laser`` as (x, y, θ) rows (m, rad), the first scan at the origin.

Based on: the incremental scan-matching front ends of CSM (Censi) and kiss-icp (keyframe/local
map registration with the motion prediction as initial guess); Hector SLAM (Kohlbrecher et al.,
SSRR 2011: scan-to-map matching without a graph).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import geometry
from ..errors import InputError
from ..scan import LaserScan
from ._plicp import PLICPConfig, plicp, plicp_batch
from ._result import RESULTS, RegistrationResult2D

__all__ = [
    "MATCHERS",
    "match_scans",
    "pairwise_odometry",
    "sequential_odometry",
    "SequentialOdometry",
    "compose_poses",
    "relative_poses",
    "render_scan",
]

MATCHERS = ("pl-icp", "hausdorff")
"""Names accepted by ``method=``."""


def _xyt(T: geometry.SE2) -> np.ndarray:
    uc = np.asarray(T.unit_complex_xy, dtype=np.float64)
    return np.concatenate([uc[..., 2:4], np.arctan2(uc[..., 1], uc[..., 0])[..., None]], axis=-1)


def compose_poses(relative, *, start=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Chain relative motions T_{i,i+1} into poses T_world_i (host-side, float64).

    Args:
        relative: (N−1, 3) ``(x, y, θ)`` of T_{i,i+1}, or a batched SE2.
        start: pose of the first frame.

    Returns:
        (N, 3) poses ``(x, y, θ)``, θ wrapped to (−π, π].
    """
    d = _xyt(relative) if isinstance(relative, geometry.SE2) else np.asarray(relative, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] != 3:
        raise InputError(f"relative: expected (N-1, 3) motions, got shape {d.shape}")
    out = np.empty((d.shape[0] + 1, 3))
    out[0] = start
    x, y, th = (float(v) for v in start)
    for k, (dx, dy, dt) in enumerate(d):
        c, s = np.cos(th), np.sin(th)
        x, y, th = x + c * dx - s * dy, y + s * dx + c * dy, th + dt
        th = float(np.arctan2(np.sin(th), np.cos(th)))
        out[k + 1] = (x, y, th)
    return out


def relative_poses(poses_a, poses_b=None) -> np.ndarray:
    """T_a⁻¹ T_b row by row (host-side, float64); with one argument, consecutive motions T_i⁻¹ T_{i+1}.

    Args:
        poses_a: (N, 3) poses ``(x, y, θ)``.
        poses_b: (N, 3) poses; ``None`` for the consecutive motions of ``poses_a``.

    Returns:
        (N, 3) relative poses, or (N−1, 3) consecutive motions.
    """
    a = np.asarray(poses_a, dtype=np.float64)
    if poses_b is None:
        a, b = a[:-1], a[1:]
    else:
        b = np.asarray(poses_b, dtype=np.float64)
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    dth = np.arctan2(np.sin(b[:, 2] - a[:, 2]), np.cos(b[:, 2] - a[:, 2]))
    return np.stack([c * dx + s * dy, -s * dx + c * dy, dth], axis=-1)


def _check_method(method: str) -> None:
    if method not in MATCHERS:
        raise InputError(f"method: unknown matcher {method!r}; available: {list(MATCHERS)}")


def _plicp_config(options: dict) -> PLICPConfig:
    cfg = options.pop("config", None)
    if cfg is not None and options:
        raise InputError(f"config: pass either config= or PLICPConfig fields, not both (got {sorted(options)})")
    if cfg is None:
        names = {f.name for f in dataclasses.fields(PLICPConfig)}
        unknown = sorted(set(options) - names)
        if unknown:
            raise InputError(f"options: {unknown} are not pl-icp options; known: {sorted(names)}")
        cfg = PLICPConfig(**options)
    return cfg


@functools.lru_cache(maxsize=16)
def _plicp_one_fn(static: PLICPConfig):
    def one(dynamic, scan1, scan2, x0):
        cfg = eqx.combine(dynamic, static)
        return plicp(scan1, scan2, init=geometry.se2(x0[0], x0[1], x0[2]), config=cfg)

    return jax.jit(one)


def _plicp_one(scan1: LaserScan, scan2: LaserScan, x0, cfg: PLICPConfig) -> RegistrationResult2D:
    """One jitted PL-ICP call with little dispatch overhead (the config's arrays are arguments)."""
    dynamic, static = eqx.partition(cfg, eqx.is_array)
    return _plicp_one_fn(static)(dynamic, scan1, scan2, x0)


@eqx.filter_jit
def _hausdorff_vmapped(segments1, segments2, x0, options: dict) -> RegistrationResult2D:
    """:func:`match_hausdorff` vmapped over pairs; one module-level jit, so that a sequence of
    calls (scan to keyframe runs one per scan) compiles once per shape and option values."""
    from ._hausdorff import match_hausdorff

    def one(a, b, x):
        return match_hausdorff(a, b, init=geometry.se2(x[0], x[1], x[2]), **options)

    return jax.vmap(one)(segments1, segments2, x0)


def _hausdorff_batch(scans1, scans2, x0, options) -> RegistrationResult2D:
    from ..lines import LineParams, extract_lines

    params = options.pop("line_params", None)
    if params is None:
        params = LineParams(capacity=64 if scans1.ranges.shape[-1] > 360 else 32)
    return _hausdorff_vmapped(extract_lines(scans1, params), extract_lines(scans2, params), x0, options)


def _init_params(init, batch: tuple[int, ...], dtype) -> jnp.ndarray:
    if init is None:
        return jnp.zeros(batch + (3,), dtype)
    if isinstance(init, geometry.SE2):
        x = geometry.se2_xytheta(init)
    else:
        x = jnp.asarray(init)
    if tuple(x.shape) != batch + (3,):
        raise InputError(f"init: expected {batch + (3,)} (x, y, θ) or a matching SE2, got shape {tuple(x.shape)}")
    return x.astype(dtype)


def match_scans(
    scan1: LaserScan,
    scan2: LaserScan,
    *,
    method: str = "pl-icp",
    init: geometry.SE2 | None = None,
    **options,
) -> RegistrationResult2D:
    """Register scan 2 to scan 1 with the matcher named ``method``: ``T_1_2`` with p1 = T @ p2.

    Args:
        scan1: the reference scan; a batch (leading axis B) matches B pairs.
        scan2: the moving scan, batched like ``scan1``.
        method: ``"pl-icp"`` (point-to-line ICP on the points, :func:`plicp`) or ``"hausdorff"``
            (smoothed Hausdorff matching of extracted line segments, :func:`match_hausdorff`;
            segments are extracted on the host, so this one does not run under ``jit``).
        init: initial guess of ``T_1_2`` (batched like the scans); identity when ``None``.
        **options: for ``"pl-icp"`` the fields of :class:`PLICPConfig` (or ``config=``); for
            ``"hausdorff"`` the keyword options of :func:`match_hausdorff` plus ``line_params=``
            (a :class:`jfusion.lines.LineParams`).

    Returns:
        :class:`RegistrationResult2D` (batched like the scans).

    Raises:
        InputError: an unknown method or option, or scans of different batch shapes.

    Example:
        >>> res = match_scans(scan_a, scan_b, method="hausdorff", init=T_odom)   # doctest: +SKIP
    """
    _check_method(method)
    if not isinstance(scan1, LaserScan) or not isinstance(scan2, LaserScan):
        raise InputError("scan1/scan2: expected jfusion LaserScan objects")
    b1, b2 = scan1.ranges.shape[:-1], scan2.ranges.shape[:-1]
    if b1 != b2 or len(b1) > 1:
        raise InputError(f"scan1/scan2: expected single scans or one batch axis of equal size, got {b1} and {b2}")
    opts = dict(options)
    dtype = jnp.result_type(scan1.ranges.dtype, scan2.ranges.dtype)
    if method == "pl-icp":
        cfg = _plicp_config(opts)
        if not b1:
            return _plicp_one(scan1, scan2, _init_params(init, (), dtype), cfg)
        return plicp_batch(scan1, scan2, init=_init_params(init, b1, dtype), config=cfg)
    if not b1:
        add = jax.tree.map(lambda v: v[None], (scan1, scan2))
        x0 = _init_params(None if init is None else init, (), dtype)[None]
        res = _hausdorff_batch(add[0], add[1], x0, opts)
        return jax.tree.map(lambda v: v[0], res)
    return _hausdorff_batch(scan1, scan2, _init_params(init, b1, dtype), opts)


def _take(scans: LaserScan, idx) -> LaserScan:
    return jax.tree.map(lambda v: v[idx], scans)


def _progress(total: int, enabled: bool, desc: str):
    from tqdm.auto import tqdm

    return tqdm(total=total, disable=not enabled, desc=desc, unit="scan", leave=False)


def pairwise_odometry(
    scans: LaserScan,
    *,
    init=None,
    method: str = "pl-icp",
    chunk_size: int = 256,
    progress: bool = False,
    **options,
) -> RegistrationResult2D:
    """Match every consecutive pair (i, i + 1) of a log, vmapped over chunks of pairs.

    Each chunk of ``chunk_size`` pairs is one call of one compiled function (the last chunk is
    padded), so memory stays bounded whatever the log's length.

    Args:
        scans: (N, B) a batch of N scans of B beams in time order.
        init: (N−1, 3) initial guesses ``(x, y, θ)`` of T_{i,i+1} (e.g. odometry increments, see
            :func:`relative_poses`), or a batched SE2; identity when ``None``.
        method: a name of :data:`MATCHERS`.
        chunk_size: pairs per compiled call.
        progress: show a tqdm progress bar.
        **options: matcher options, as for :func:`match_scans`.

    Returns:
        :class:`RegistrationResult2D` with a leading axis of N − 1 pairs; chain ``T`` with
        :func:`compose_poses` for a trajectory.

    Raises:
        InputError: fewer than 2 scans, a bad ``chunk_size`` or ``init`` shape.
    """
    _check_method(method)
    if not isinstance(scans, LaserScan) or scans.ranges.ndim != 2:
        raise InputError("scans: expected a batched LaserScan of shape (N, B)")
    n = scans.ranges.shape[0]
    if n < 2:
        raise InputError(f"scans: need at least 2 scans, got {n}")
    if not (isinstance(chunk_size, int) and chunk_size >= 1):
        raise InputError(f"chunk_size: must be a positive int, got {chunk_size!r}")
    dtype = scans.ranges.dtype
    x0 = np.asarray(_init_params(init, (n - 1,), dtype))
    opts = dict(options)
    cfg = _plicp_config(opts) if method == "pl-icp" else None
    size = min(chunk_size, n - 1)
    out = []
    with _progress(n - 1, progress, f"{method} pairs") as bar:
        for lo in range(0, n - 1, size):
            hi = min(lo + size, n - 1)
            idx = np.minimum(np.arange(lo, lo + size), n - 2)
            a, b = _take(scans, idx), _take(scans, idx + 1)
            x = jnp.asarray(x0[idx])
            if method == "pl-icp":
                res = plicp_batch(a, b, init=x, config=cfg)
            else:
                res = _hausdorff_batch(a, b, x, dict(opts))
            out.append(jax.tree.map(lambda v: np.asarray(v)[: hi - lo], res))
            bar.update(hi - lo)
    res = jax.tree.map(lambda *v: jnp.asarray(np.concatenate(v)), *out)
    return res


class SequentialOdometry(eqx.Module):
    """The result of :func:`sequential_odometry` (host-side arrays).

    Attributes:
        poses: (N, 3) ``T_world_laser`` of every scan, ``(x, y, θ)``, the first at the origin.
        keyframes: (K,) indices of the keyframe scans (the first is 0).
        keyframe_of: (N,) index (into ``keyframes``) of the keyframe each scan was matched to; a
            keyframe refers to the keyframe before it (itself for scan 0).
        relative: (N, 3) T_keyframe_scan of each scan (identity for scan 0).
        covariance: (N, 3, 3) covariance of ``relative`` (from the matcher; scan to map: of the
            map match, the map taken as exact).
        fitness: (N,) fitness of each match (1 for scan 0).
        result: (N,) :class:`RESULTS` code of each match.
        matched: (N,) the match was used (``False``: the initial guess was kept).
        revisited: (N,) scan-to-map mode: the pose was taken from the map of an earlier visit
            (always ``False`` scan to keyframe).
    """

    poses: np.ndarray
    keyframes: np.ndarray
    keyframe_of: np.ndarray
    relative: np.ndarray
    covariance: np.ndarray
    fitness: np.ndarray
    result: np.ndarray
    matched: np.ndarray
    revisited: np.ndarray


def _compose1(a, b):
    c, s = np.cos(a[2]), np.sin(a[2])
    th = a[2] + b[2]
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], np.arctan2(np.sin(th), np.cos(th))])


def render_scan(
    points, pose, *, n_beams: int, max_range: float = math.inf, depth_tolerance: float = 0.0, dtype=None
) -> LaserScan:
    """A virtual full-circle scan of a 2D point map seen from ``pose`` (host side, NumPy).

    Each map point p (world frame) is moved into the frame of ``pose`` = T_world_v,
    q = T⁻¹ p, and binned by its bearing into ``n_beams`` bins of 2π/``n_beams`` starting at −π.
    A bin sees its nearest point first (a z-buffer): its range is r_min, or with
    ``depth_tolerance`` δ > 0 the mean of the ranges in [r_min, r_min + δ] — the same surface
    seen by several scans of a map, averaged instead of biased towards the sensor by their
    noise. The range is placed at the bin's centre bearing; bins without a point are invalid.

    Args:
        points: (M, 2) map points (m, world frame).
        pose: ``(x, y, θ)`` of the virtual scanner in the world frame.
        n_beams: bins over the full circle.
        max_range: points farther than this are left out (m).
        depth_tolerance: δ (m, ≥ 0); 0 keeps the nearest point only.
        dtype: float dtype of the scan (default float32 unless JAX runs in x64).

    Returns:
        a single :class:`LaserScan` with ``angle_min = −π + π/n_beams``.

    Raises:
        InputError: bad shapes, ``n_beams < 8`` or a negative ``depth_tolerance``.
    """
    P = np.asarray(points, np.float64).reshape(-1, 2) if np.size(points) else np.zeros((0, 2))
    if not (isinstance(n_beams, int) and n_beams >= 8):
        raise InputError(f"n_beams: expected an int >= 8, got {n_beams!r}")
    if not depth_tolerance >= 0:
        raise InputError(f"depth_tolerance: must be >= 0, got {depth_tolerance!r}")
    x, y, th = (float(v) for v in np.asarray(pose, np.float64).reshape(3))
    c, s = math.cos(th), math.sin(th)
    dx, dy = P[:, 0] - x, P[:, 1] - y
    qx, qy = c * dx + s * dy, -s * dx + c * dy
    r = np.hypot(qx, qy)
    inc = 2.0 * math.pi / n_beams
    k = np.floor((np.arctan2(qy, qx) + math.pi) / inc).astype(np.int64) % n_beams
    use = (r > 1e-3) & (r <= max_range)
    k, r = k[use], r[use]
    ranges = np.full(n_beams, np.inf)
    np.minimum.at(ranges, k, r)
    if depth_tolerance > 0 and r.size:
        near = r <= ranges[k] + depth_tolerance
        total = np.bincount(k[near], r[near], minlength=n_beams)
        count = np.bincount(k[near], minlength=n_beams)
        ranges = np.where(count > 0, total / np.maximum(count, 1), np.inf)
    valid = np.isfinite(ranges)
    dt = jnp.result_type(float) if dtype is None else dtype
    return LaserScan(
        ranges=jnp.asarray(np.where(valid, ranges, 0.0), dt),
        valid=jnp.asarray(valid),
        angle_min=jnp.asarray(-math.pi + 0.5 * inc, dt),
        angle_increment=jnp.asarray(inc, dt),
        timestamp=jnp.asarray(0.0, dt),
    )


def _world_points(scan: LaserScan, pose) -> np.ndarray:
    pts = np.asarray(scan.points(), np.float64)[np.asarray(scan.valid)]
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return np.stack([pose[0] + c * pts[:, 0] - s * pts[:, 1], pose[1] + s * pts[:, 0] + c * pts[:, 1]], axis=-1)


_FAILED = (RESULTS.empty_input, RESULTS.no_overlap)
_MAP_DEPTH_TOLERANCE = 0.05  # m: map points this close behind the nearest are the same surface
_REVISIT_MIN_KEYFRAMES = 3  # an earlier visit must cover the view with at least this many keyframes
_RESTART_CORRECTION = (0.05, 0.01)  # (m, rad): a revisit correction beyond this restarts the local map


def _within(T: np.ndarray, limit: tuple[float, float] | None) -> bool:
    return limit is None or bool(np.hypot(T[0], T[1]) <= limit[0] and abs(T[2]) <= limit[1])


def sequential_odometry(
    scans: LaserScan,
    *,
    init=None,
    method: str = "pl-icp",
    keyframe_distance: float = 0.3,
    keyframe_angle: float = 0.25,
    min_fitness: float = 0.5,
    map_radius: float | None = None,
    map_keyframes: int = 16,
    map_beams: int | None = None,
    map_min_fitness: float = 0.7,
    revisit_age: int | None = 100,
    max_correction: tuple[float, float] = (0.03, 0.15),
    max_revisit_correction: tuple[float, float] = (1.0, 0.15),
    confirm_revisits: bool = True,
    progress: bool = False,
    **options,
) -> SequentialOdometry:
    """Laser odometry by scan-to-keyframe or scan-to-map matching, the motion prediction as the guess.

    **Scan to keyframe** (``map_radius=None``): scan i is matched to the current keyframe k with
    the guess T_k,i−1 · Δ_{i−1,i} (Δ from ``init``, e.g. wheel odometry; identity otherwise). Scan i
    becomes the next keyframe when |t| > ``keyframe_distance`` or |θ| > ``keyframe_angle`` for the
    match T_k,i or the prediction, or when its match fitness falls below ``min_fitness`` (the
    keyframe no longer covers the view). A match that fails (``empty_input``/``no_overlap``, or
    fitness below ``min_fitness`` against a fresh keyframe) keeps the prediction.

    **Scan to map** (``map_radius`` in m, PL-ICP only; Hector-style matching to the map, no
    pose graph). Scan i is predicted at P_i⁻ = P_{i−1} · Δ_{i−1,i}.

    1. *Local map*: the last ``map_keyframes`` keyframes' points at their estimated poses are
       rendered into a virtual full-circle scan at P_i⁻ (:func:`render_scan`, ``map_beams`` bins,
       default twice the scan's angular resolution; one surface seen by several keyframes is
       averaged) and scan i is matched to it from the identity: P_i = P_i⁻ · T. Errors then
       grow from window to window rather than from scan to scan. A failed match, fitness below
       ``min_fitness`` or a correction T beyond ``max_correction`` = (m, rad) falls back to the
       scan-to-keyframe match (same gate), then to P_i⁻. The gate is tight in translation (3 cm:
       wheel odometry is that good over one step) because in a corridor the map's few features
       along it can hold the pose back scan after scan, a few cm each time, while the odometry
       moves on; not in heading (8.6°), where the odometry of a fast turn can lag by 5°.
    2. *Revisit*: the keyframes at least ``revisit_age`` keyframes old within ``map_radius`` of
       P_i (the nearest ``map_keyframes``) — the map of an earlier visit — are rendered at P_i and
       scan i is matched to them with twice the correspondence distance. When that match is as
       good as the local one (fitness ≥ max(``map_min_fitness``, local − 0.05)) and its
       correction is within ``max_revisit_correction``, the pose is taken from the old map: the
       drift accumulated since the earlier visit is removed at once. The local map then restarts
       with the keyframes made from there on (the latest keyframe alone until the next one), so
       that the drifted keyframes do not pull the pose back. While the robot stays on the old
       map the revisit match is tried first from P_i⁻ (one match per scan; ``max_correction``
       gates it there).
       A correction beyond 5 cm / 0.57° is taken only when the scan before found the same
       one (within that; ``confirm_revisits``): on Intel, in a log glitch (scans 0.001 s
       apart) a scan whose predecessor had failed to match snapped afresh by 4° on top of a
       5.6° step on the old map and left a 7° heading error to the end of the log (relations
       0.119 m; 0.026 m with the confirmation).
       ``revisit_age=None`` turns revisits off (local map only).

    New keyframes follow the scan-to-keyframe rule; ``relative`` is then T_k⁻¹ P_i for the
    latest keyframe k.

    Args:
        scans: (N, B) scans in time order.
        init: (N−1, 3) motion guesses ``(x, y, θ)`` of T_{i,i+1} or a batched SE2; ``None`` for
            a constant-position prediction.
        method: a name of :data:`MATCHERS`.
        keyframe_distance: keyframe spacing in translation (m, > 0).
        keyframe_angle: keyframe spacing in heading (rad, > 0).
        min_fitness: match quality below which a new keyframe starts (0–1).
        map_radius: scan-to-map mode: radius (m) within which earlier keyframes count as a
            revisit; ``None`` for scan-to-keyframe.
        map_keyframes: keyframes in the local map, and at most this many in a revisit view (≥ 1).
        map_beams: bins of the virtual map scan over 360° (≥ 8).
        map_min_fitness: least fitness of a revisit match (0–1).
        revisit_age: keyframes between a visit and the earliest revisit (≥ 1), ``None``: off.
        max_correction: (m, rad) largest disagreement of a map or keyframe match with the
            one-step prediction (only with an ``init``).
        max_revisit_correction: (m, rad) largest correction of a revisit match.
        confirm_revisits: take a large revisit correction only when the scan before agrees.
        progress: show a tqdm progress bar.
        **options: matcher options, as for :func:`match_scans`.

    Returns:
        :class:`SequentialOdometry` (``matched`` is False where the prediction was kept).

    Raises:
        InputError: fewer than 2 scans or bad thresholds.
    """
    _check_method(method)
    if not isinstance(scans, LaserScan) or scans.ranges.ndim != 2:
        raise InputError("scans: expected a batched LaserScan of shape (N, B)")
    n = scans.ranges.shape[0]
    if n < 2:
        raise InputError(f"scans: need at least 2 scans, got {n}")
    if not (keyframe_distance > 0 and keyframe_angle > 0 and 0 <= min_fitness <= 1):
        raise InputError("keyframe_distance/keyframe_angle must be > 0 and min_fitness in [0, 1]")
    if map_radius is not None:
        if method != "pl-icp":
            raise InputError(f"map_radius: scan-to-map matching needs method='pl-icp', got {method!r}")
        if not (map_radius > 0 and map_keyframes >= 1 and 0 <= map_min_fitness <= 1):
            raise InputError("map_radius must be > 0, map_keyframes >= 1 and map_min_fitness in [0, 1]")
        if revisit_age is not None and not (isinstance(revisit_age, int) and revisit_age >= 1):
            raise InputError(f"revisit_age: expected an int >= 1 or None, got {revisit_age!r}")
        if not (min(max_correction) > 0 and min(max_revisit_correction) > 0):
            raise InputError("max_correction/max_revisit_correction: expected (m > 0, rad > 0)")
    dtype = scans.ranges.dtype
    delta = np.asarray(_init_params(init, (n - 1,), dtype), dtype=np.float64)
    opts = dict(options)
    cfg = _plicp_config(opts) if method == "pl-icp" else None
    host = jax.tree.map(np.asarray, scans)
    if method == "pl-icp":

        def match(k: int, i: int, guess: np.ndarray) -> RegistrationResult2D:
            res = _plicp_one(_take(host, k), _take(host, i), np.asarray(guess, dtype), cfg)
            return jax.device_get(res)
    else:

        def match(k: int, i: int, guess: np.ndarray) -> RegistrationResult2D:
            a = _take(scans, np.array([k]))
            b = _take(scans, np.array([i]))
            res = _hausdorff_batch(a, b, jnp.asarray(guess[None], dtype), dict(opts))
            return jax.device_get(jax.tree.map(lambda v: v[0], res))

    poses = np.zeros((n, 3))
    rel = np.zeros((n, 3))
    cov = np.zeros((n, 3, 3))
    fit = np.ones(n)
    code = np.zeros(n, np.int32)
    matched = np.ones(n, bool)
    revisited = np.zeros(n, bool)
    kf_of = np.zeros(n, np.int64)
    keyframes = [0]
    kf_points: list[np.ndarray] = []

    def add_keyframe(i: int) -> None:
        keyframes.append(i)
        if map_radius is not None:
            kf_points.append(_world_points(_take(host, i), poses[i]))

    def keyframe_match(k: int, i: int, guess: np.ndarray, gate: tuple[float, float] | None):
        """Match scan i to scan k from ``guess``: (T_k_i, result, accepted)."""
        res = match(k, i, guess)
        T = _xyt(res.T)
        ok = int(res.result) not in _FAILED and float(res.fitness) >= min_fitness
        if ok:
            ok = _within(relative_poses(guess[None], T[None])[0], gate)
        return T, res, ok

    if map_radius is not None:
        inc = abs(float(np.asarray(host.angle_increment).reshape(-1)[0]))
        nb = int(map_beams) if map_beams is not None else int(round(4.0 * math.pi / inc))
        # the map view has its own (finer, full-circle) geometry: scale the beam windows to it
        ratio = max(1.0, inc / (2.0 * math.pi / nb))
        cfg_map = dataclasses.replace(
            cfg, window=int(math.ceil(cfg.window * ratio)), normal_window=int(math.ceil(cfg.normal_window * ratio))
        )
        # a revisit's map spans an earlier visit: its weak features along a corridor are what
        # removes the drift there (remapping to the drifted prediction kept 3 m of it on Intel)
        cfg_revisit = dataclasses.replace(
            cfg_map, max_correspondence_distance=2.0 * cfg.max_correspondence_distance, remap_degenerate=False
        )
        zero = np.zeros(3, dtype)
        kf_points.append(_world_points(_take(host, 0), poses[0]))
        local_start = 0  # first keyframe of the local map
        pending = None  # (scan, correction) of the last large fresh revisit correction

        def map_match(ids, pose: np.ndarray, i: int, config: PLICPConfig):
            view = render_scan(
                np.concatenate([kf_points[q] for q in ids]), pose, n_beams=nb, depth_tolerance=_MAP_DEPTH_TOLERANCE, dtype=dtype
            )
            return jax.device_get(_plicp_one(view, _take(host, i), zero, config))

        def revisit(pose: np.ndarray, i: int, least: float, limit: tuple[float, float]):
            """The pose of scan i on the map of an earlier visit near ``pose``, or None."""
            if revisit_age is None or len(keyframes) <= revisit_age:
                return None
            kp = poses[np.asarray(keyframes[: len(keyframes) - revisit_age])]
            d = np.hypot(kp[:, 0] - pose[0], kp[:, 1] - pose[1])
            old = np.flatnonzero(d <= map_radius)
            if old.size < _REVISIT_MIN_KEYFRAMES:
                return None
            res = map_match(old[np.argsort(d[old])[:map_keyframes]], pose, i, cfg_revisit)
            T = _xyt(res.T)
            if int(res.result) in _FAILED or float(res.fitness) < max(map_min_fitness, least):
                return None
            if not _within(T, limit):
                return None
            return _compose1(pose, T), T, res

    gate = max_correction if init is not None else None  # a constant-position guess is no prediction
    k = 0
    T_k_prev = np.zeros(3)
    desc = f"{method} {'map' if map_radius is not None else 'keyframes'}"
    with _progress(n - 1, progress, desc) as bar:
        for i in range(1, n):
            guess = _compose1(T_k_prev, delta[i - 1])
            restart = False
            if map_radius is not None:
                pred = _compose1(poses[i - 1], delta[i - 1])
                hit = revisit(pred, i, map_min_fitness, gate) if revisited[i - 1] else None
                if hit is None:
                    ids = range(max(local_start, len(keyframes) - map_keyframes), len(keyframes)) or [len(keyframes) - 1]
                    res = map_match(ids, pred, i, cfg_map)
                    T = _xyt(res.T)
                    ok = int(res.result) not in _FAILED and float(res.fitness) >= min_fitness and _within(T, gate)
                    if ok:
                        P_i = _compose1(pred, T)
                    else:
                        T, res, ok = keyframe_match(k, i, guess, gate)
                        P_i = _compose1(poses[k], T if ok else guess)
                    matched[i] = ok
                    if ok:
                        hit = revisit(P_i, i, float(res.fitness) - 0.05, max_revisit_correction)
                    if confirm_revisits and hit is not None and not _within(hit[1], _RESTART_CORRECTION):
                        # a large correction is taken only when the scan before found the same one
                        confirmed = pending is not None and pending[0] == i - 1 and _within(
                            relative_poses(pending[1][None], hit[1][None])[0], _RESTART_CORRECTION
                        )
                        pending = (i, hit[1])
                        if not confirmed:
                            hit = None
                if hit is not None:
                    P_i, T_fix, res = hit
                    revisited[i] = True
                    restart = not _within(T_fix, _RESTART_CORRECTION)
                T = relative_poses(poses[k][None], P_i[None])[0]
            else:
                T, res, ok = keyframe_match(k, i, guess, None)
                if not ok and k != i - 1:
                    # the keyframe no longer covers the view: restart from the previous scan
                    add_keyframe(i - 1)
                    k = i - 1
                    guess = delta[i - 1]
                    T, res, ok = keyframe_match(k, i, guess, None)
                if not ok:
                    T = guess
                    matched[i] = False
            kf_of[i] = len(keyframes) - 1
            rel[i] = T
            cov[i] = np.asarray(res.covariance)
            fit[i] = float(res.fitness)
            code[i] = int(res.result)
            poses[i] = _compose1(poses[k], T)
            T_k_prev = T
            moved = max(np.hypot(T[0], T[1]), np.hypot(guess[0], guess[1]))
            turned = max(abs(T[2]), abs(guess[2]))
            if restart:  # the local map restarts with the keyframes made from here on
                local_start = len(keyframes)
            if moved > keyframe_distance or turned > keyframe_angle:
                add_keyframe(i)
                k = i
                T_k_prev = np.zeros(3)
            bar.update(1)
    return SequentialOdometry(
        poses=poses,
        keyframes=np.asarray(keyframes),
        keyframe_of=kf_of,
        relative=rel,
        covariance=cov,
        fitness=fit,
        result=code,
        matched=matched,
        revisited=revisited,
    )
