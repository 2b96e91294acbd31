"""Laser odometry (and pose-graph SLAM) on a CARMEN log, evaluated with the relations metric.

The pipeline of ``jfusion odometry``: read the log's front-laser messages (``FLASER`` or
``ROBOTLASER1``, whichever the log has more of), take the odometry stored with each scan as the
motion prediction, match scan to keyframe (:func:`jfusion.registration.sequential_odometry`),
scan to map (``mode="map"``: a local map of the last keyframes, and the map of an earlier visit
where the robot comes back) or every consecutive pair (``mode="pairwise"``), optionally add loop
closures and optimise the pose graph (:func:`jfusion.registration.pose_graph_slam`), and write

* ``trajectory.txt`` — TUM format, ``t x y z qx qy qz qw`` (robot poses, z = 0, yaw quaternion);
* ``trajectory.png`` — top view of the odometry and the estimate;
* ``map.png`` — every scan's points drawn at its estimated pose;
* ``report.json`` — ``scans``, ``pairs_per_s``, and with a relations file ``relations`` (the
  Kümmerle et al. metric of the estimate: ``trans_mean_m``, ``trans_std_m``, ``rot_mean_deg``,
  ``rot_std_deg``, ...) next to ``odometry_relations`` (the same for the raw odometry).

The laser may sit off the robot's origin: the log's laser and robot poses give T_robot_laser;
matching estimates laser motion, reported poses are the robot's (the relations are robot poses).
"""

from __future__ import annotations

import collections
import math
import pathlib
import time

import numpy as np

from ..errors import DegenerateError, FormatError, InputError

__all__ = ["run_odometry", "write_tum"]


def _compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    th = a[..., 2] + b[..., 2]
    return np.stack(
        [a[..., 0] + c * b[..., 0] - s * b[..., 1], a[..., 1] + s * b[..., 0] + c * b[..., 1], np.arctan2(np.sin(th), np.cos(th))],
        axis=-1,
    )


def _inverse(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack([-(c * a[..., 0] + s * a[..., 1]), s * a[..., 0] - c * a[..., 1], -a[..., 2]], axis=-1)


def write_tum(path, times, poses) -> None:
    """Write planar poses as a TUM trajectory, ``t x y z qx qy qz qw`` per line (atomically).

    Args:
        path: destination file.
        times: (N,) timestamps (s).
        poses: (N, 3) ``(x, y, θ)`` (m, rad); z = 0 and the quaternion is the rotation θ about z.
    """
    from ..io import atomic_write

    t = np.asarray(times, np.float64)
    P = np.asarray(poses, np.float64)
    if P.shape != (t.shape[0], 3):
        raise InputError(f"poses: expected ({t.shape[0]}, 3), got {P.shape}")
    with atomic_write(path) as fh:
        for ti, (x, y, th) in zip(t, P):
            fh.write(f"{ti:.6f} {x:.6f} {y:.6f} 0.000000 0.000000 0.000000 {math.sin(th / 2):.9f} {math.cos(th / 2):.9f}\n")


def _read(log_path, max_scans):
    from ..io import read_carmen

    log = read_carmen(log_path)
    recs = collections.defaultdict(list)
    for rec in log.lasers():
        if rec.message in ("FLASER", "ROBOTLASER1"):
            recs[rec.message].append(rec)
            if max_scans and sum(len(v) for v in recs.values()) >= max_scans and len(recs) == 1:
                break
    if not recs:
        raise FormatError("no FLASER or ROBOTLASER1 messages in the log", path=log_path)
    msg = max(recs, key=lambda k: len(recs[k]))
    chosen = recs[msg][:max_scans] if max_scans else recs[msg]
    counts = collections.Counter(r.n_beams for r in chosen)
    if len(counts) > 1:
        raise FormatError(f"{msg} messages with different beam counts {dict(counts)}; jfusion odometry needs one", path=log_path)
    if len(chosen) < 2:
        raise FormatError(f"only {len(chosen)} {msg} message(s): need at least 2 scans", path=log_path)
    return msg, chosen


def _figures(out: pathlib.Path, odo, est, scans, laser_poses, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..io import write_figure

    fig, ax = plt.subplots(figsize=(7, 7))
    ax.plot(odo[:, 0], odo[:, 1], lw=0.6, color="0.6", label="odometry")
    ax.plot(est[:, 0], est[:, 1], lw=0.8, color="C0", label=title)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="best")
    ax.set_title("trajectory (top view)")
    write_figure(out / "trajectory.png", fig)
    plt.close(fig)

    pts = np.asarray(scans.points())
    valid = np.asarray(scans.valid)
    n = pts.shape[0]
    step = max(1, n // 3000)
    xs, ys = [], []
    for i in range(0, n, step):
        p = pts[i][valid[i]]
        c, s = math.cos(laser_poses[i, 2]), math.sin(laser_poses[i, 2])
        xs.append(laser_poses[i, 0] + c * p[:, 0] - s * p[:, 1])
        ys.append(laser_poses[i, 1] + s * p[:, 0] + c * p[:, 1])
    fig, ax = plt.subplots(figsize=(8, 8))
    ax.scatter(np.concatenate(xs), np.concatenate(ys), s=0.05, c="k", marker=".", linewidths=0)
    ax.plot(est[:, 0], est[:, 1], lw=0.5, color="C3")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"map: {n} scans on the {title} trajectory")
    write_figure(out / "map.png", fig, dpi=200)
    plt.close(fig)


def _matcher_options(matcher: str, sensor: str | None, inc: float, n_beams: int, have_odo: bool) -> dict:
    """The matcher's options for a log of ``n_beams`` beams ``inc`` rad apart: PL-ICP's normals
    from about ±3° of neighbours, an odometry prior when the log has odometry, the ``sensor``
    profile's noise model (PL-ICP's covariance, the Hausdorff matcher's line thresholds)."""
    from ..lines import LineParams
    from ..registration import PLICPConfig

    if matcher == "hausdorff":
        if sensor is None:
            return {}
        return {"line_params": LineParams.for_profile(sensor, capacity=64 if n_beams > 360 else 32)}
    opts = dict(normal_window=int(np.clip(round(math.radians(3.0) / inc), 2, 6)), window=4)
    if have_odo:
        opts["prior_sigma"] = (0.05, 0.05)
    if sensor is not None:
        opts["range_noise"] = PLICPConfig.for_profile(sensor).range_noise
    return opts


def _metric_dict(m) -> dict:
    return {
        "trans_mean_m": m.trans_mean,
        "trans_std_m": m.trans_std,
        "rot_mean_deg": m.rot_mean,
        "rot_std_deg": m.rot_std,
        "trans_sq_mean_m2": m.trans_sq_mean,
        "trans_sq_std_m2": m.trans_sq_std,
        "rot_sq_mean_deg2": m.rot_sq_mean,
        "rot_sq_std_deg2": m.rot_sq_std,
        "trans_median_m": float(np.median(m.trans_errors)),
        "count": m.count,
        "missing": int(m.missing.shape[0]),
    }


def run_odometry(
    log,
    *,
    out,
    relations=None,
    matcher: str = "pl-icp",
    graph: bool = False,
    mode: str = "sequential",
    max_scans: int | None = None,
    map_radius: float | None = None,
    sensor: str | None = None,
    progress: bool = True,
) -> dict:
    """Run laser odometry (and optionally pose-graph SLAM) on a CARMEN log and write the outputs.

    Args:
        log: the CARMEN log (plain or compressed).
        out: output folder (created if missing).
        relations: a relations file (Kümmerle et al.) for the metric, or ``None``.
        matcher: ``"pl-icp"`` or ``"hausdorff"``.
        graph: add loop closures and optimise the pose graph (PL-ICP keyframes; sequential mode).
        mode: ``"sequential"`` (scan to keyframe), ``"map"`` (scan to map, PL-ICP; drift
            removed where the robot comes back) or ``"pairwise"`` (consecutive pairs, vmapped).
        max_scans: use only the first scans of the log.
        map_radius: scan-to-map mode: keyframes of an earlier visit within this radius (m) of a
            scan are its map (default 3 m, see :func:`jfusion.registration.sequential_odometry`);
            giving it selects ``mode="map"``.
        sensor: a :data:`jfusion.scan.PROFILES` name whose range-noise model the matcher uses
            (CARMEN logs carry one accuracy figure at most): PL-ICP's covariance shapes each
            reading's noise by it (``PLICPConfig.for_profile``; the poses do not change), the
            Hausdorff matcher extracts lines with ``LineParams.for_profile``. ``None``: one noise
            level for every reading, the line defaults.
        progress: progress bars.

    Returns:
        the report (also written to ``out/report.json``).

    Raises:
        FormatError: no usable laser messages; InputError: bad options; DegenerateError: no
        relation falls within the scans used (the trajectory, the figures and the report without
        the metric are written first).
    """
    from ..io import read_relations, relations_metric, stack_scans, write_json
    from ..registration import (
        MATCHERS,
        compose_poses,
        pairwise_odometry,
        pose_graph_slam,
        relative_poses,
        sequential_odometry,
    )
    from ..scan import profile_named

    if matcher not in MATCHERS:
        raise InputError(f"matcher: expected one of {list(MATCHERS)}, got {matcher!r}")
    if map_radius is not None and mode == "sequential":
        mode = "map"
    if mode not in ("sequential", "map", "pairwise"):
        raise InputError(f"mode: expected 'sequential', 'map' or 'pairwise', got {mode!r}")
    if mode == "map" and matcher != "pl-icp":
        raise InputError(f"mode 'map' (scan to map) needs the pl-icp matcher, got {matcher!r}")
    if map_radius is not None and not (mode == "map" and map_radius > 0):
        raise InputError(f"map_radius: a radius > 0 (m) of the scan-to-map mode, got {map_radius!r} with mode {mode!r}")
    if graph and (mode != "sequential" or matcher != "pl-icp"):
        raise InputError("--graph needs the sequential mode and the pl-icp matcher (loop closures are verified by PL-ICP)")
    if sensor is not None:
        profile_named(sensor, what="sensor")
    if max_scans is not None and max_scans < 2:
        raise InputError(f"max_scans: need at least 2, got {max_scans}")
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rel = read_relations(relations) if relations is not None else None

    t_start = time.perf_counter()
    msg, recs = _read(log, max_scans)
    scans, times = stack_scans(recs)
    have_odo = all(r.odom_pose is not None for r in recs)
    odo = np.stack([r.odom_pose for r in recs]) if have_odo else np.zeros((len(recs), 3))
    if have_odo and all(r.laser_pose is not None for r in recs):
        off = _compose(_inverse(odo), np.stack([r.laser_pose for r in recs]))
        T_rl = np.median(off, axis=0)
    else:
        T_rl = np.zeros(3)
    odo_laser = _compose(odo, np.broadcast_to(T_rl, odo.shape))
    init = relative_poses(odo_laser) if have_odo else None
    opts = _matcher_options(matcher, sensor, abs(float(recs[0].angle_increment)), recs[0].n_beams, have_odo)
    t_read = time.perf_counter() - t_start

    t0 = time.perf_counter()
    extra: dict = {}
    if mode == "pairwise":
        res = pairwise_odometry(scans, init=init, method=matcher, progress=progress, **opts)
        laser_poses = compose_poses(res.T)
        codes = np.asarray(res.result)
    else:
        kw = {"map_radius": 3.0 if map_radius is None else map_radius} if mode == "map" else {}
        seq = sequential_odometry(scans, init=init, method=matcher, progress=progress, **kw, **opts)
        laser_poses = seq.poses
        codes = seq.result
        extra["keyframes"] = int(seq.keyframes.shape[0])
        extra["unmatched_scans"] = int(np.sum(~seq.matched))
        if mode == "map":
            extra["revisited_scans"] = int(np.sum(seq.revisited))
    t_match = time.perf_counter() - t0
    title = f"{matcher} {mode}"
    pairs_per_s = (len(recs) - 1) / t_match if t_match > 0 else None
    laser_match = laser_poses
    if graph:
        t1 = time.perf_counter()
        loop_opts = {k: v for k, v in opts.items() if k != "prior_sigma"}
        slam = pose_graph_slam(scans, seq, progress=progress, **loop_opts)
        laser_poses = slam.poses
        extra["loop_closures"] = int(slam.loops.shape[0])
        extra["graph_s"] = time.perf_counter() - t1
        title += " + pose graph"
    # laser poses → robot poses (T_world_robot = T_world_laser · T_laser_robot), start at the odometry's
    T_lr = _inverse(T_rl)

    def robot(lp):
        anchored = _compose(np.broadcast_to(odo_laser[0], lp.shape), lp)
        return _compose(anchored, np.broadcast_to(T_lr, lp.shape))

    est = robot(laser_poses)
    write_tum(out / "trajectory.txt", times, est)
    world_laser = _compose(np.broadcast_to(odo_laser[0], laser_poses.shape), laser_poses)
    _figures(out, odo, est, scans, world_laser, title)

    report = {
        "log": str(log),
        "message": msg,
        "beams": int(recs[0].n_beams),
        "scans": len(recs),
        "matcher": matcher,
        "mode": mode,
        "graph": bool(graph),
        "sensor": sensor,
        "pairs_per_s": pairs_per_s,
        "match_s": t_match,
        "read_s": t_read,
        "results": {name: int(np.sum(codes == k)) for k, name in enumerate(("success", "max_steps", "degenerate", "empty_input", "no_overlap"))},
        **extra,
    }
    if rel is not None:
        try:
            report["relations"] = _metric_dict(relations_metric(times, est, rel))
        except DegenerateError:  # no relation within the scans used: keep what was measured
            write_json(out / "report.json", report)
            raise
        if have_odo:
            report["odometry_relations"] = _metric_dict(relations_metric(times, odo, rel))
        if graph:
            report["matching_relations"] = _metric_dict(relations_metric(times, robot(laser_match), rel))
    write_json(out / "report.json", report)
    return report
