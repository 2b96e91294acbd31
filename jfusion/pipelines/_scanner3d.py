"""System 3: a 3D scanner from a 2D laser on a tilt unit — acquisition, processing, report.

**Acquisition** (:func:`acquire`) drives a SCIP 2.0 laser (:class:`jfusion.io.ScipSensor`) and a
PTU-D46 (:class:`jfusion.io.PtuD46`), both opened by URL (a serial device, ``socket://host:port``, a
pty), in one of two strategies:

* ``"stop"`` (the seed's stop-scan): for every tilt, move, await completion, settle, read the tilt
  back from the unit and take one scan (``GD``);
* ``"sweep"`` (continuous): stream scans (``MD``) while the tilt moves at a constant speed from the
  first to the last tilt, polling the unit's position after every scan (a poll whose round trip
  exceeds a quarter scan period is repeated: its time is too uncertain); each beam's tilt is
  interpolated linearly in time between the polled positions (plus the departure and arrival
  implied by the unit's speed, :func:`_with_ends`), at the scan's (TM-synchronised)
  time plus ``beam_time_step`` × its index — the mirror measures step AMIN + i at
  t₀ + i · period / ARES (66.6 ms from the first to the last beam of a URG-04LX scan, during which a
  sweep at one 0.5° step per scan turns the laser by 0.33°). Scans are read until one starts after
  the poll that first saw the unit at the last tilt, so scans still in transit are not cut off.

Timing is on the clocks given: the laser driver's (``ScipSensor(clock=...)``) and ``timer``. Against
emulators in fast mode, whose virtual clock runs ahead of real time, pass the emulators' shared
:class:`~jfusion.sim.EmulatorClock` to both (the sweep is then as exact as in real time); a host
in another process cannot observe that clock (the PTU protocol carries no timestamps and the laser's
are virtual), so there a sweep needs the emulators' real-time mode.

Before the tilt range, ``repeats`` scans are streamed at the first tilt for the error analysis. A
scan that never arrives (timeout, corrupt frame, disconnect) is counted in ``lost_scans``, never
replaced: its row is simply absent from the grid. The recording (:class:`Sweep`) is written to
``raw.npz`` (everything, including per-beam tilts, for offline re-processing with
:func:`load_sweep`) and ``raw.carmen`` (one ``ROBOTLASER1`` per scan; ``PARAM jfusion_tilt_rad``
lists the per-scan tilts).

**Processing** (:func:`process_sweep`): the (scan, beam) range grid → anisotropic Shepard filling
(:func:`jfusion.kernels.shepard_fill`) → 3D points by the tilt transform
(:func:`jfusion.tilt.tilt_points`) → voxel downsampling (:func:`jfusion.kernels.voxel_downsample`)
→ an organised-grid mesh (:func:`grid_mesh`); every step a jitted kernel with static shapes.

**Error analysis** (:func:`repeat_statistics`): per beam over n repeated scans of a static scene,
the single-measurement std s = sqrt(1/n Σ (x_i − x̄)²) and the standard error of the mean s/√n.

Based on: D. Klimentjew, M. Arli, J. Zhang, "3D Scene Reconstruction Based on a Moving 2D Laser
Range Finder for Service-Robots", ROBIO 2009 (§III–V).
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import time
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ..errors import DeviceError, FormatError, InputError, ProtocolError, check_array
from ..kernels._shepard import FilledGrid, shepard_fill
from ..kernels._voxel import VoxelCloud, voxel_downsample
from ..scan import URG_04LX
from ..tilt import TiltMount, tilt_points

__all__ = [
    "GridMesh",
    "grid_mesh",
    "delaunay_grid_mesh",
    "distance_to_scene",
    "RepeatStats",
    "repeat_statistics",
    "Sweep",
    "save_sweep",
    "load_sweep",
    "acquire",
    "Scan3D",
    "process_sweep",
    "scan3d_report",
    "write_scan3d",
]


# ----------------------------------------------------------------------------------------------
# Organised-grid mesh
# ----------------------------------------------------------------------------------------------


class GridMesh(eqx.Module):
    """Triangles of an organised (T, N) grid: two candidates per grid cell, static shape.

    Attributes:
        faces: (T−1, N−1, 2, 3) int32 vertex indices (t·N + b) of the two triangles of each cell.
        valid: (T−1, N−1, 2) bool: the triangle passed the tests.
    """

    faces: Int[Array, "t1 n1 2 3"]
    valid: Bool[Array, "t1 n1 2"]

    def compact(self) -> np.ndarray:
        """The valid faces, (F, 3) int64, in grid order (host side)."""
        f = np.asarray(self.faces).reshape(-1, 3)
        return f[np.asarray(self.valid).reshape(-1)].astype(np.int64)


@jax.jit
def _grid_mesh(points, valid, ranges, max_edge, max_edge_per_m):
    T, N = valid.shape
    idx = jnp.arange(T * N, dtype=jnp.int32).reshape(T, N)
    a, b, c, d = points[:-1, :-1], points[:-1, 1:], points[1:, 1:], points[1:, :-1]
    va, vb, vc, vd = valid[:-1, :-1], valid[:-1, 1:], valid[1:, 1:], valid[1:, :-1]
    ra, rb, rc, rd = ranges[:-1, :-1], ranges[:-1, 1:], ranges[1:, 1:], ranges[1:, :-1]
    ia, ib, ic, id_ = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]

    def sq(x, y):
        return jnp.sum((x - y) ** 2, axis=-1)

    def ok(x, y, rx, ry):
        lim = max_edge + max_edge_per_m * jnp.minimum(rx, ry)
        return sq(x, y) <= lim * lim

    ab, bc, cd, da = ok(a, b, ra, rb), ok(b, c, rb, rc), ok(c, d, rc, rd), ok(d, a, rd, ra)
    ac, bd = ok(a, c, ra, rc), ok(b, d, rb, rd)
    # Split each cell along its shorter diagonal (fewer slivers across depth edges).
    use_ac = sq(a, c) <= sq(b, d)
    t1_ac = va & vb & vc & ab & bc & ac  # (a, b, c)
    t2_ac = va & vc & vd & ac & cd & da  # (a, c, d)
    t1_bd = va & vb & vd & ab & bd & da  # (a, b, d)
    t2_bd = vb & vc & vd & bc & cd & bd  # (b, c, d)
    f1 = jnp.where(use_ac[..., None], jnp.stack([ia, ib, ic], -1), jnp.stack([ia, ib, id_], -1))
    f2 = jnp.where(use_ac[..., None], jnp.stack([ia, ic, id_], -1), jnp.stack([ib, ic, id_], -1))
    v1 = jnp.where(use_ac, t1_ac, t1_bd)
    v2 = jnp.where(use_ac, t2_ac, t2_bd)
    return GridMesh(faces=jnp.stack([f1, f2], axis=2), valid=jnp.stack([v1, v2], axis=2))


def grid_mesh(
    points: Float[Array, "t n 3"],
    valid: Bool[Array, "t n"],
    *,
    ranges: Float[Array, "t n"] | None = None,
    max_edge: float = 0.05,
    max_edge_per_m: float = 0.05,
) -> GridMesh:
    """Triangulate an organised grid: two triangles per cell (split along the shorter diagonal).

    A triangle is kept when its three vertices are valid and each edge is no longer than
    ``max_edge + max_edge_per_m · min(r_i, r_j)`` (a depth jump makes a long edge). With rows
    ordered by increasing tilt and columns by increasing beam angle, the triangles are
    counter-clockwise seen from the sensor.

    Args:
        points: (T, N, 3) grid points (m).
        valid: (T, N) bool.
        ranges: (T, N) ranges (m) for the range-proportional edge limit; default ‖points‖.
        max_edge: constant part of the edge limit (m).
        max_edge_per_m: range-proportional part (m per m of range).

    Returns:
        a :class:`GridMesh`; ``.compact()`` gives the (F, 3) faces.
    """
    points = check_array(points, "points", shape=(None, None, 3), finite=False)
    valid = check_array(valid, "valid", shape=tuple(points.shape[:2]), dtype="bool")
    if points.shape[0] < 2 or points.shape[1] < 2:
        raise InputError(f"points: the grid needs at least 2×2 points, got {tuple(points.shape[:2])}")
    if not (max_edge >= 0 and max_edge_per_m >= 0):
        raise InputError("max_edge/max_edge_per_m: must be >= 0")
    p = jnp.where(jnp.asarray(valid)[..., None], jnp.asarray(points), 0.0)
    r = jnp.linalg.norm(p, axis=-1) if ranges is None else jnp.asarray(check_array(ranges, "ranges", shape=tuple(points.shape[:2]), finite=False))
    return _grid_mesh(p, jnp.asarray(valid), r.astype(p.dtype), jnp.asarray(max_edge, p.dtype), jnp.asarray(max_edge_per_m, p.dtype))


def delaunay_grid_mesh(valid: np.ndarray) -> np.ndarray:
    """Reference: 2.5D Delaunay triangulation (scipy/qhull) of the valid cells of a (T, N) grid in
    its (beam, tilt) parameter space — what a user would run on the unorganised points.

    Returns:
        (F, 3) int64 faces indexing the flattened grid (t·N + b), counter-clockwise in (b, t).
    """
    from scipy.spatial import Delaunay

    v = np.asarray(valid, dtype=bool)
    t, b = np.nonzero(v)
    tri = Delaunay(np.stack([b, t], axis=1).astype(np.float64)).simplices
    return (t * v.shape[1] + b)[tri].astype(np.int64)


# ----------------------------------------------------------------------------------------------
# Ground truth
# ----------------------------------------------------------------------------------------------


@jax.jit
def _scene_distance(points, center, u, v, half):
    def one(p):
        q = p[None, :] - center
        a = jnp.clip(jnp.sum(q * u, -1), -half[:, 0], half[:, 0])
        b = jnp.clip(jnp.sum(q * v, -1), -half[:, 1], half[:, 1])
        e = q - a[:, None] * u - b[:, None] * v
        return jnp.sqrt(jnp.min(jnp.sum(e * e, -1)))

    return jax.lax.map(one, points, batch_size=4096)


def distance_to_scene(points: Float[Array, "m 3"], scene) -> Float[Array, " m"]:
    """Distance from each point to the nearest rectangle of a :class:`jfusion.sim.Scene` (m).

    dist(p) = min_r ‖p − (c_r + clamp((p − c_r)·u_r, ±h_u) u_r + clamp((p − c_r)·v_r, ±h_v) v_r)‖.

    Args:
        points: (M, 3) points in the scene's world frame (m).
        scene: the scene.
    """
    points = check_array(points, "points", shape=(None, 3))
    p = jnp.asarray(points, dtype=scene.center.dtype)
    return _scene_distance(p, scene.center, scene.axis_u, scene.axis_v, scene.half_extent)


# ----------------------------------------------------------------------------------------------
# Error analysis
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, kw_only=True)
class RepeatStats:
    """Per-beam statistics of n repeated scans of a static scene (host side; mm).

    Attributes:
        count: (N,) valid readings per beam.
        mean_mm: (N,) x̄ (NaN where count < 2).
        std_mm: (N,) s = sqrt(1/n Σ (x_i − x̄)²), the single-measurement error.
        sem_mm: (N,) s/√n, the standard error of the mean.
        std_single_mm: median of ``std_mm`` over the beams with count ≥ 2.
        std_mean_mm: median of ``sem_mm`` over those beams.
    """

    count: np.ndarray
    mean_mm: np.ndarray
    std_mm: np.ndarray
    sem_mm: np.ndarray
    std_single_mm: float
    std_mean_mm: float


def repeat_statistics(ranges, valid) -> RepeatStats:
    """s = sqrt(1/n Σ_i (x_i − x̄)²) and s/√n per beam over repeated scans (Bevington, as in the seed).

    Args:
        ranges: (n, N) ranges (m) of n scans of a static scene.
        valid: (n, N) bool; invalid readings are left out of their beam's statistics.

    Returns:
        a :class:`RepeatStats` (the seed: n = 100 readings at 1908.69 mm gave s = 2.736 mm,
        s/√n = 0.274 mm).
    """
    r = np.asarray(check_array(ranges, "ranges", shape=(None, None), finite=False), dtype=np.float64) * 1000.0
    v = np.asarray(check_array(valid, "valid", shape=r.shape, dtype="bool"))
    n = v.sum(axis=0)
    ok = n >= 2
    safe = np.maximum(n, 1)
    mean = np.where(v, r, 0.0).sum(axis=0) / safe
    var = np.where(v, (r - mean) ** 2, 0.0).sum(axis=0) / safe
    std = np.sqrt(var)
    sem = std / np.sqrt(safe)
    nan = np.full(r.shape[1], np.nan)
    return RepeatStats(
        count=n,
        mean_mm=np.where(ok, mean, nan),
        std_mm=np.where(ok, std, nan),
        sem_mm=np.where(ok, sem, nan),
        std_single_mm=float(np.median(std[ok])) if ok.any() else math.nan,
        std_mean_mm=float(np.median(sem[ok])) if ok.any() else math.nan,
    )


# ----------------------------------------------------------------------------------------------
# Recording
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, kw_only=True, eq=False)
class Sweep:
    """A recorded tilt scan (host side): the delivered scans as rows of a (S, N) grid.

    Attributes:
        ranges: (S, N) ranges (m), 0 where invalid.
        valid: (S, N) bool.
        raw: (S, N) int64 values as the sensor sent them (mm or error codes 0–19).
        tilt: (S, N) tilt of every beam (rad, positive = nose down); constant along a row in
            ``"stop"`` mode.
        angles: (N,) beam angles (rad).
        time: (S,) scan times (s, host clock).
        sensor_time_ms: (S,) the sensor's (unwrapped) timestamps (ms).
        counter: (S,) the driver's scan counters.
        mode: ``"stop"`` or ``"sweep"``.
        lost_scans: scans requested (stop) or streamed (sweep, repeats) that never arrived.
        requested_scans: scan slots of the run (delivered + lost), repeats included.
        repeat_ranges, repeat_valid: (R, N) repeated scans at the first tilt (error analysis).
        mount_offset: (3,) the laser mount used (m).
        meta: free-form run information (URLs, tilts, durations).
    """

    ranges: np.ndarray
    valid: np.ndarray
    raw: np.ndarray
    tilt: np.ndarray
    angles: np.ndarray
    time: np.ndarray
    sensor_time_ms: np.ndarray
    counter: np.ndarray
    mode: str
    lost_scans: int
    requested_scans: int
    repeat_ranges: np.ndarray
    repeat_valid: np.ndarray
    mount_offset: np.ndarray
    meta: dict = dataclasses.field(default_factory=dict)

    @property
    def n_scans(self) -> int:
        return int(self.ranges.shape[0])

    @property
    def invalid_fraction(self) -> float:
        """Share of invalid readings among the delivered scans' readings."""
        return float(1.0 - self.valid.mean()) if self.valid.size else math.nan


_SWEEP_ARRAYS = ("ranges", "valid", "raw", "tilt", "angles", "time", "sensor_time_ms", "counter", "repeat_ranges", "repeat_valid", "mount_offset")


def save_sweep(path, sweep: Sweep, *, carmen: str | pathlib.Path | None = None) -> None:
    """Write a :class:`Sweep` to ``path`` (``.npz``, complete) and optionally a CARMEN log.

    The CARMEN log has one ``ROBOTLASER1`` per delivered scan (invalid readings written as the
    no-return code) and ``PARAM`` lines ``jfusion_tilt_rad`` (the per-scan mean tilts, comma
    separated), ``jfusion_mode`` and ``jfusion_mount_offset``.
    """
    from ..io import atomic_write, write_carmen
    from ..io._carmen import CarmenLaser
    from ..scan import LaserScan

    arrays = {k: np.asarray(getattr(sweep, k)) for k in _SWEEP_ARRAYS}
    header = np.array(
        [sweep.mode, str(sweep.lost_scans), str(sweep.requested_scans), repr(sweep.meta)], dtype=np.str_
    )
    with atomic_write(path, mode="wb") as fh:
        np.savez_compressed(fh, header=header, **arrays)
    if carmen is None:
        return
    inc = float(np.median(np.diff(sweep.angles))) if sweep.angles.size > 1 else URG_04LX.angle_increment
    records = []
    for k in range(sweep.n_scans):
        scan = LaserScan(
            ranges=jnp.asarray(sweep.ranges[k], dtype=jnp.float64 if jax.config.jax_enable_x64 else jnp.float32),
            valid=jnp.asarray(sweep.valid[k]),
            angle_min=jnp.asarray(float(sweep.angles[0])),
            angle_increment=jnp.asarray(inc),
            timestamp=jnp.asarray(0.0),
        )
        records.append(CarmenLaser.from_scan(scan, ipc_timestamp=float(sweep.time[k]), logger_timestamp=float(sweep.time[k] - sweep.time[0])))
    tilts = ",".join(repr(float(t)) for t in sweep.tilt.mean(axis=1)) if sweep.n_scans else "none"
    params = {
        "jfusion_mode": sweep.mode,
        "jfusion_mount_offset": ",".join(repr(float(x)) for x in sweep.mount_offset),
        "jfusion_lost_scans": str(sweep.lost_scans),
        "jfusion_tilt_rad": tilts,
    }
    write_carmen(carmen, records, params=params)


def load_sweep(path) -> Sweep:
    """Read a :class:`Sweep` written by :func:`save_sweep` (``.npz``).

    Raises:
        FormatError: not a jfusion sweep recording.
    """
    import ast

    p = pathlib.Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"sweep recording not found: {p}")
    try:
        with np.load(p, allow_pickle=False) as z:
            header = [str(x) for x in z["header"]]
            arrays = {k: np.asarray(z[k]) for k in _SWEEP_ARRAYS}
    except (KeyError, ValueError, OSError) as exc:
        raise FormatError(f"not a jfusion sweep recording ({exc})", path=p) from None
    try:
        meta = ast.literal_eval(header[3])
    except (ValueError, SyntaxError):
        raise FormatError("unreadable metadata", path=p) from None
    return Sweep(mode=header[0], lost_scans=int(header[1]), requested_scans=int(header[2]), meta=meta, **arrays)


# ----------------------------------------------------------------------------------------------
# Acquisition
# ----------------------------------------------------------------------------------------------


def _progress(total: int, enabled: bool, desc: str):
    from tqdm import tqdm

    return tqdm(total=total, disable=not enabled, desc=desc, unit="scan", leave=False)


def _repeats(lrf, n: int) -> tuple[list, int]:
    """``n`` streamed scans at rest and the number lost (the driver ends a finite stream with
    delivered + lost = n)."""
    if n <= 0:
        return [], 0
    lost0 = lrf.stats.lost
    scans = list(lrf.stream(n))
    return scans, lrf.stats.lost - lost0


def _with_ends(ts: np.ndarray, ph: np.ndarray, speed: float, still: float) -> tuple[np.ndarray, np.ndarray]:
    """Polled (time, tilt) samples of a sweep with its departure and arrival added.

    The unit rests at the first tilt until it departs, moves at a constant speed (measured
    between the first and last moving samples, else the commanded ``speed``, rad/s; its ramps
    are short against a scan), and rests at the last tilt from its arrival on. When
    polls around either end were rejected, linear interpolation between the resting sample and
    the first moving one would spread the motion over the whole gap (up to a scan's worth of
    tilt wrong); the departure t_b − |φ_b − φ_0|/v and the arrival t_a + |φ_N − φ_a|/v of the
    neighbouring moving samples a, b are added as samples instead (within their gaps)."""
    moving = np.flatnonzero((np.abs(ph - ph[0]) > still) & (np.abs(ph - ph[-1]) > still))
    if moving.size == 0 or speed <= 0:
        return ts, ph
    b, a = moving[0], moving[-1]
    if a > b and ts[a] > ts[b]:  # the speed the unit did move at, where two moving samples show it
        speed = abs(ph[a] - ph[b]) / (ts[a] - ts[b])
    t_dep = ts[b] - abs(ph[b] - ph[0]) / speed
    t_arr = ts[a] + abs(ph[-1] - ph[a]) / speed
    extra = [(t_dep, ph[0])] if b > 0 and ts[b - 1] < t_dep < ts[b] else []
    extra += [(t_arr, ph[-1])] if a + 1 < ts.size and ts[a] < t_arr < ts[a + 1] else []
    if not extra:
        return ts, ph
    t_all = np.concatenate([ts, [t for t, _ in extra]])
    order = np.argsort(t_all, kind="stable")  # the added times lie strictly inside their gaps
    return t_all[order], np.concatenate([ph, [p for _, p in extra]])[order]


def acquire(
    lrf,
    ptu,
    tilts_deg: Sequence[float],
    *,
    mode: str = "stop",
    mount: TiltMount,
    settle: float = 0.15,
    repeats: int = 10,
    beam_time_step: float | None = None,
    clock: str = "sensor",
    progress: bool = False,
    timer: Callable[[], float] = time.time,
) -> Sweep:
    """Record a tilt scan with an open laser and tilt unit.

    Args:
        lrf: an open :class:`jfusion.io.ScipSensor`.
        ptu: an open :class:`jfusion.io.PtuD46`.
        tilts_deg: the tilts (deg, positive = nose down), increasing; ``"stop"`` visits each one,
            ``"sweep"`` moves from the first to the last at one step per scan period.
        mode: ``"stop"`` or ``"sweep"``.
        mount: the laser mount (stored with the recording).
        settle: seconds to wait after a stop-scan move before scanning (the URG answers ``GD`` with
            its latest revolution: allow one scan period).
        repeats: scans streamed at the first tilt for :func:`repeat_statistics` (0: none).
        beam_time_step: seconds between consecutive beams within a scan (sweep mode); default
            period / ARES from the laser's PP parameters (97.66 µs per step on a URG-04LX, as the
            emulator measures too); 0 treats each scan as one instant.
        clock: scan times from the ``"sensor"`` clock (TM-synchronised; real devices and a
            real-time emulator) or the ``"host"`` arrival time (an emulator in fast mode).
        progress: show a tqdm progress bar.
        timer: host clock, the same as the laser driver's ``clock`` (``time.time``; an emulator's
            :class:`~jfusion.sim.EmulatorClock` in fast mode).

    Returns:
        the :class:`Sweep`.

    Raises:
        InputError: bad tilts or options; tilts outside the unit's limits.
        DeviceError: a device failed beyond its drivers' bounded retries.
    """
    t = np.asarray(check_array(np.asarray(tilts_deg, dtype=float), "tilts_deg", shape=(None,)), dtype=float)
    if t.size < 2 or np.any(np.diff(t) <= 0):
        raise InputError(f"tilts_deg: need at least 2 increasing tilts, got {t.size}")
    if mode not in ("stop", "sweep"):
        raise InputError(f"mode: expected 'stop' or 'sweep', got {mode!r}")
    if clock not in ("sensor", "host"):
        raise InputError(f"clock: expected 'sensor' or 'host', got {clock!r}")
    lo, hi = ptu.limits_deg("tilt")
    if t[0] < lo - 1e-9 or t[-1] > hi + 1e-9:
        raise InputError(f"tilts_deg: {t[0]:.4f}…{t[-1]:.4f}° exceeds the unit's tilt limits {lo:.4f}…{hi:.4f}°")
    params = lrf.parameters
    if beam_time_step is None:
        beam_time_step = params.scan_period_s / params.ares
    if not beam_time_step >= 0:
        raise InputError(f"beam_time_step: must be >= 0 (s), got {beam_time_step}")
    t_start = timer()
    ptu.move_tilt_deg(float(t[0]), wait=True)
    time.sleep(settle)
    rep, rep_lost = _repeats(lrf, int(repeats))

    def stamp(s):
        return s.host_time if clock == "sensor" else s.received_time

    rows, tilt_rows, times = [], [], []
    lost = 0
    if mode == "stop":
        bar = _progress(t.size, progress, "stop-scan")
        for target in t:
            ptu.move_tilt_deg(float(target), wait=True)
            if settle:
                time.sleep(settle)
            phi = math.radians(ptu.tilt_deg())
            try:
                s = lrf.get_scan()
            except (DeviceError, ProtocolError):
                lost += 1
                bar.update(1)
                continue
            rows.append(s)
            tilt_rows.append(np.full(s.raw.shape[0], phi))
            times.append(stamp(s))
            bar.update(1)
        bar.close()
        requested = int(t.size)
    else:
        period = params.scan_period_s
        step = float(np.median(np.diff(t)))
        ptu.set_speed_deg("tilt", step / period)
        max_rtt = 0.25 * period

        def poll():
            """(time, tilt rad) of the position query with the shortest round trip of up to three
            (stopping at one under 2 % of a period), or None when none was under ``max_rtt``."""
            best = None
            for _ in range(3):
                a = timer()
                phi = math.radians(ptu.tilt_deg())
                b = timer()
                if b - a <= max_rtt and (best is None or b - a < best[0]):
                    best = (b - a, 0.5 * (a + b), phi)
                if best is not None and best[0] <= 0.02 * period:
                    break
            return None if best is None else best[1:]

        samples = []
        target = ptu.to_positions(float(t[-1]), "tilt")
        end_rad = math.radians(target * ptu.resolution_deg("tilt"))
        res = math.radians(ptu.resolution_deg("tilt"))
        bar = _progress(int(round((t[-1] - t[0]) / step)) + 1, progress, "sweep")
        lost0, delivered0 = lrf.stats.lost, lrf.stats.delivered
        # The move takes (range / speed) plus the acceleration ramps; give up well after that.
        deadline = time.monotonic() + 3.0 * (t[-1] - t[0]) / (step / period) + 10.0
        stream = lrf.stream(0)
        scans = []
        t_end = None  # time of the first poll that saw the unit at the last tilt

        def add_sample():
            sample = poll()
            if sample is not None:
                samples.append(sample)
            return sample

        try:
            # The stream runs before the move starts, so the polls just before and just after the
            # move command bracket its start (scans measured before it are at the first tilt).
            scans.append(next(stream))
            bar.update(1)
            add_sample()
            ptu.move("tilt", target, wait=False)
            add_sample()
            for s in stream:
                scans.append(s)
                bar.update(1)
                if time.monotonic() > deadline:
                    at = math.degrees(samples[-1][1]) if samples else math.nan
                    raise DeviceError(f"tilt sweep: the unit did not reach {t[-1]:.4f}° in time (at {at:.4f}°)")
                if t_end is not None:
                    if stamp(s) > t_end:
                        break  # measured after the unit stopped: the sweep is complete
                    continue
                sample = add_sample()
                if sample is not None and abs(sample[1] - end_rad) < 0.5 * res:
                    t_end = sample[0]
        finally:
            stream.close()
            bar.close()
        lost = lrf.stats.lost - lost0
        requested = (lrf.stats.delivered - delivered0) + lost
        if len(samples) < 2:
            raise DeviceError("tilt sweep: fewer than 2 position polls of the unit had a short round trip")
        ts, ph = _with_ends(np.array([p[0] for p in samples]), np.array([p[1] for p in samples]),
                            math.radians(step / period), 0.5 * res)
        beam_dt = beam_time_step * np.arange(params.amax - params.amin + 1)
        last = -math.inf
        for s in scans:
            tb = stamp(s) + beam_dt[: s.raw.shape[0]]
            tilt_b = np.interp(tb, ts, ph)  # the unit is at rest before the first / after the last sample
            if float(tilt_b.mean()) - last < 0.1 * math.radians(step):
                continue  # at rest at an end of the sweep: one row per tilt is kept
            last = float(tilt_b.mean())
            rows.append(s)
            tilt_rows.append(tilt_b)
            times.append(stamp(s))
    n_beams = params.amax - params.amin + 1
    angles = np.array([params.step_angle(params.amin + i) for i in range(n_beams)])

    def grid(scans, attr):
        if not scans:
            return np.zeros((0, n_beams))
        return np.stack([np.asarray(getattr(s.scan, attr)) for s in scans])

    return Sweep(
        ranges=grid(rows, "ranges").astype(np.float64),
        valid=grid(rows, "valid").astype(bool),
        raw=np.stack([s.raw for s in rows]).astype(np.int64) if rows else np.zeros((0, n_beams), np.int64),
        tilt=np.stack(tilt_rows) if rows else np.zeros((0, n_beams)),
        angles=angles,
        time=np.asarray(times, dtype=np.float64),
        sensor_time_ms=np.asarray([s.sensor_time_ms for s in rows], dtype=np.int64),
        counter=np.asarray([s.counter for s in rows], dtype=np.int64),
        mode=mode,
        lost_scans=int(lost + rep_lost),
        requested_scans=int(requested + max(0, int(repeats))),
        repeat_ranges=grid(rep, "ranges").astype(np.float64),
        repeat_valid=grid(rep, "valid").astype(bool),
        mount_offset=np.asarray(mount.offset, dtype=np.float64),
        meta={
            "tilts_deg": [float(t[0]), float(t[-1]), float(np.median(np.diff(t)))],
            "duration_s": timer() - t_start,
            "model": params.model,
            "clock": clock,
            "beam_time_step": float(beam_time_step),
        },
    )


# ----------------------------------------------------------------------------------------------
# Processing
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, kw_only=True, eq=False)
class Scan3D:
    """The result of :func:`process_sweep` (host side).

    Attributes:
        filled: the :class:`~jfusion.kernels.FilledGrid` (S, N).
        points: (S, N, 3) points in the PTU base frame (m); meaningful where ``filled.valid``.
        voxels: the :class:`~jfusion.kernels.VoxelCloud` of the valid points.
        mesh: the :class:`GridMesh` of the grid.
        timings_ms: per stage and ``total`` (warm, compile excluded), and ``compile``.
    """

    filled: FilledGrid
    points: np.ndarray
    voxels: VoxelCloud
    mesh: GridMesh
    timings_ms: dict

    @property
    def n_points(self) -> int:
        """Grid points with a reading (measured or filled)."""
        return int(np.asarray(self.filled.valid).sum())

    def cloud(self) -> np.ndarray:
        """(K, 3) the voxel centroids (m)."""
        return np.asarray(self.voxels.centroids)[np.asarray(self.voxels.valid)]


@jax.jit
def _bounds(points, valid):
    big = jnp.asarray(jnp.finfo(points.dtype).max, points.dtype)
    lo = jnp.min(jnp.where(valid[:, None], points, big), axis=0)
    hi = jnp.max(jnp.where(valid[:, None], points, -big), axis=0)
    return lo, hi


@jax.jit
def _to_points(ranges, angles, tilt, offset):
    return tilt_points(ranges, angles[None, :], tilt, mount=TiltMount(offset))


def process_sweep(
    sweep: Sweep,
    *,
    mount: TiltMount | None = None,
    voxel_size: float = 0.01,
    voxel_capacity: int | None = None,
    window: int = 5,
    neighbors: int = 8,
    power: float = 2.0,
    max_spread: float | None = 0.1,
    max_edge: float = 0.05,
    max_edge_per_m: float = 0.05,
    max_grid_cells: int = 8_000_000,
    repeat_timing: bool = True,
) -> Scan3D:
    """Shepard filling → tilt transform → voxels → organised mesh for a recorded sweep.

    Args:
        sweep: the recording (at least 2 scans).
        mount: the laser mount; default the one recorded.
        voxel_size: voxel edge (m).
        voxel_capacity: voxel slots; default the number of grid points.
        window, neighbors, power, max_spread: :func:`jfusion.kernels.shepard_fill` options (the
            tilt step is the median row spacing of the sweep).
        max_edge, max_edge_per_m: :func:`grid_mesh` options.
        max_grid_cells: voxelise by scatter into a dense grid over the cloud's bounding box when it
            has at most this many voxels (an order of magnitude faster on a CPU), else by sorting.
        repeat_timing: run the stages a second time to time them warm (compile excluded).

    Raises:
        InputError: fewer than 2 scans.
    """
    if sweep.n_scans < 2:
        raise InputError(f"sweep: needs at least 2 delivered scans to make a grid, got {sweep.n_scans}")
    mount = TiltMount(sweep.mount_offset) if mount is None else mount
    row_tilt = sweep.tilt.mean(axis=1)
    tilt_step = float(np.median(np.abs(np.diff(row_tilt))))
    if not tilt_step > 0:
        raise InputError("sweep: the scans' tilts do not change (tilt step 0)")
    beam_step = float(np.median(np.diff(sweep.angles)))
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    r = jnp.asarray(sweep.ranges, dtype)
    v = jnp.asarray(sweep.valid)
    tilt = jnp.asarray(sweep.tilt, dtype)
    ang = jnp.asarray(sweep.angles, dtype)
    off = jnp.asarray(mount.offset, dtype)
    cap = int(voxel_capacity or sweep.ranges.size)

    def run():
        times = {}
        t0 = time.perf_counter()
        filled = shepard_fill(r, v, tilt_step=tilt_step, beam_step=beam_step, window=window, neighbors=neighbors,
                              power=power, max_spread=max_spread)
        jax.block_until_ready(filled)
        t1 = time.perf_counter()
        pts = jax.block_until_ready(_to_points(filled.ranges, ang, tilt, off))
        t2 = time.perf_counter()
        flat, fv = pts.reshape(-1, 3), filled.valid.reshape(-1)
        lo, hi = (np.asarray(x) for x in _bounds(flat, fv))
        shape = tuple(int(g) for g in np.floor(hi / voxel_size) - np.floor(lo / voxel_size) + 1)
        if np.all(hi >= lo) and math.prod(shape) <= max_grid_cells:
            # a dense grid over the cloud's box: scatter-add instead of a sort
            vox = voxel_downsample(flat, valid=fv, voxel_size=voxel_size, capacity=cap, method="grid", origin=lo, grid_shape=shape)
        else:
            vox = voxel_downsample(flat, valid=fv, voxel_size=voxel_size, capacity=cap)
        vox = jax.block_until_ready(vox)
        t3 = time.perf_counter()
        mesh = grid_mesh(pts, filled.valid, ranges=filled.ranges, max_edge=max_edge, max_edge_per_m=max_edge_per_m)
        faces = mesh.compact()
        t4 = time.perf_counter()
        times.update(shepard=(t1 - t0) * 1e3, transform=(t2 - t1) * 1e3, voxels=(t3 - t2) * 1e3,
                     mesh=(t4 - t3) * 1e3, total=(t4 - t0) * 1e3)
        return filled, pts, vox, mesh, faces, times

    t0 = time.perf_counter()
    out = run()
    first = (time.perf_counter() - t0) * 1e3
    if repeat_timing:
        out = run()
    filled, pts, vox, mesh, _, times = out
    times["compile"] = max(0.0, first - times["total"]) if repeat_timing else math.nan
    return Scan3D(filled=filled, points=np.asarray(pts), voxels=vox, mesh=mesh, timings_ms=times)


def scan3d_report(sweep: Sweep, result: Scan3D, *, truth=None, T_world_base=None) -> dict:
    """The ``report.json`` content of a scan.

    Keys: ``points`` (grid points with a reading), ``points_per_s`` (processing throughput, warm),
    ``invalid_fraction`` (of the delivered readings), ``filled``, ``holes`` (invalid after
    filling), ``lost_scans``, ``requested_scans``, ``scans``, ``voxels``, ``faces``,
    ``std_single_mm``/``std_mean_mm`` (:func:`repeat_statistics` medians over beams, NaN without
    repeats), ``repeats``, ``timings_ms``, and with ``truth`` (a scene): ``truth.median_error_m``,
    ``truth.p90_error_m``, ``truth.max_error_m`` (distance of the measured, unfilled, points to the
    scene's surfaces) and ``truth.filled_median_error_m``.

    Args:
        sweep, result: the recording and its processing.
        truth: a :class:`jfusion.sim.Scene` to compare with, or ``None``.
        T_world_base: pose of the PTU base frame in the scene's world (jaxlie SE3).
    """
    filled = result.filled
    valid = np.asarray(filled.valid)
    stats = repeat_statistics(sweep.repeat_ranges, sweep.repeat_valid) if sweep.repeat_ranges.shape[0] >= 2 else None
    total_ms = result.timings_ms["total"]
    rep = {
        "mode": sweep.mode,
        "scans": sweep.n_scans,
        "beams": int(sweep.ranges.shape[1]),
        "points": result.n_points,
        "points_per_s": float(sweep.ranges.size / (total_ms / 1e3)) if total_ms > 0 else math.nan,
        "invalid_fraction": sweep.invalid_fraction,
        "filled": int(np.asarray(filled.filled).sum()),
        "holes": int((~valid).sum()),
        "lost_scans": int(sweep.lost_scans),
        "requested_scans": int(sweep.requested_scans),
        "voxels": int(min(int(result.voxels.n_voxels), result.voxels.valid.shape[0])),
        "voxel_overflow": bool(result.voxels.overflow),
        "faces": int(np.asarray(result.mesh.valid).sum()),
        "repeats": int(sweep.repeat_ranges.shape[0]),
        "std_single_mm": math.nan if stats is None else stats.std_single_mm,
        "std_mean_mm": math.nan if stats is None else stats.std_mean_mm,
        "timings_ms": dict(result.timings_ms),
        "meta": dict(sweep.meta),
    }
    if truth is not None:
        from ..geometry import SE3

        T = SE3.identity() if T_world_base is None else T_world_base
        pts = np.asarray(result.points)
        measured = np.asarray(sweep.valid)
        fill = np.asarray(filled.filled)
        world = np.asarray(T.apply(jnp.asarray(pts.reshape(-1, 3), dtype=T.wxyz_xyz.dtype))).reshape(pts.shape)
        d_meas = np.asarray(distance_to_scene(world[measured], truth)) if measured.any() else np.zeros(0)
        d_fill = np.asarray(distance_to_scene(world[fill], truth)) if fill.any() else np.zeros(0)
        rep["truth"] = {
            "median_error_m": float(np.median(d_meas)) if d_meas.size else math.nan,
            "p90_error_m": float(np.percentile(d_meas, 90)) if d_meas.size else math.nan,
            "max_error_m": float(d_meas.max()) if d_meas.size else math.nan,
            "filled_median_error_m": float(np.median(d_fill)) if d_fill.size else math.nan,
            "points": int(d_meas.size),
        }
    return rep


def write_scan3d(out_dir, sweep: Sweep, result: Scan3D, report: dict, *, mesh_format: str = "ply") -> dict[str, pathlib.Path]:
    """Write ``cloud.ply`` (voxel centroids), ``mesh.ply``/``mesh.glb``, ``raw.npz``, ``raw.carmen``
    and ``report.json`` into ``out_dir`` (created if needed), each atomically.

    Returns:
        the paths written, by name.
    """
    from ..io import write_cloud, write_json, write_mesh

    if mesh_format not in ("ply", "glb"):
        raise InputError(f"mesh_format: expected 'ply' or 'glb', got {mesh_format!r}")
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "cloud": out / "cloud.ply",
        "mesh": out / f"mesh.{mesh_format}",
        "raw": out / "raw.npz",
        "carmen": out / "raw.carmen",
        "report": out / "report.json",
    }
    cloud = result.cloud()
    write_cloud(paths["cloud"], cloud if cloud.size else np.zeros((0, 3)))
    faces = result.mesh.compact()
    pts = result.points.reshape(-1, 3)
    used = np.unique(faces)
    remap = np.full(pts.shape[0], -1, dtype=np.int64)
    remap[used] = np.arange(used.size)
    write_mesh(paths["mesh"], pts[used], remap[faces])
    save_sweep(paths["raw"], sweep, carmen=paths["carmen"])
    write_json(paths["report"], report)
    return paths
