"""``jfusion demo``: System 1 on the built-in ``two_cubes`` scene, scored against exact ground truth.

Report definitions (all pixels are image-1 pixels; "decided" = the NCC had evidence there):

* ``floating_obstacle.recall``: decided pixels of the floating cube marked inconsistent, over all
  decided pixels of the floating cube.
* ``false_alarm_rate``: decided pixels that the model represents correctly and that are marked
  inconsistent, over all decided correctly represented pixels. A pixel is represented correctly
  when the model's ray-cast distance equals the true one (within 5 cm or 2 %) and that true point is
  visible from camera 2 (so the warp compares the same surface point). Pixels above the standing
  cube, where the model's unbounded walls stand in for the room behind it, are not represented
  correctly and do not count.
* ``floor_obstacle.flagged_fraction``: decided pixels of the standing cube marked inconsistent, over
  all its decided pixels.
* ``occupancy.peak_error_m``: distance in the floor plane from the occupancy grid's strongest peak
  (maximum of the grid smoothed by a Gaussian of ``peak_sigma_m``, moved to the vote-weighted
  centroid of the cells within ``peak_radius_m``) to the centre of the floating cube's footprint.
* ``scan_match.*``: the scan matcher's (laser only) T_laser1_laser2 against the true motion.
* ``motion.*``: the T_laser1_laser2 the image stage used (the scan match refined photometrically,
  when ``motion.refined``) against the true motion.
"""

from __future__ import annotations

import json
import pathlib
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from .. import sim
from ..geometry import se2_xytheta, wrap_angle
from ._structure import StructureConfig, StructureResult, scene_structure

__all__ = ["run_demo", "evaluate_two_cubes", "simulate_two_cubes"]

PEAK_SIGMA_M = 0.1
PEAK_RADIUS_M = 0.3


def _two_cubes_scans(world, seed: int):
    """The two noisy SICK scans of two_cubes for a noise seed (the images do not depend on it)."""
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    scan1 = sim.simulate_scan(world.scene, world.T_world_laser(0), world.profile, key=k1, timestamp=0.0)
    scan2 = sim.simulate_scan(world.scene, world.T_world_laser(1), world.profile, key=k2, timestamp=1.0)
    return scan1, scan2


def simulate_two_cubes(*, seed: int = 0, supersample: int = 2):
    """The two_cubes world, its two noisy SICK scans and two rendered frames (with ground truth)."""
    world = sim.two_cubes()
    scan1, scan2 = _two_cubes_scans(world, seed)
    frame1 = sim.render(world.scene, world.camera, world.T_world_camera(0), supersample=supersample)
    frame2 = sim.render(world.scene, world.camera, world.T_world_camera(1), supersample=supersample)
    return world, scan1, scan2, frame1, frame2


def _visible_from_2(world, frame1, frame2) -> np.ndarray:
    """True points of image 1 that camera 2 sees (not occluded, in its image)."""
    cam = world.camera
    rays = np.asarray(cam.unproject(cam.pixel_grid()))
    rng1 = np.asarray(frame1.range_m)
    ok = np.isfinite(rng1)
    P_c1 = rays * np.where(ok, rng1, 0.0)[..., None]
    T_c2_c1 = world.T_world_camera(1).inverse() @ world.T_world_camera(0)
    P_c2 = np.asarray(T_c2_c1.apply(jnp.asarray(P_c1)))
    uv, valid = cam.project(jnp.asarray(P_c2))
    uv, valid = np.asarray(uv), np.asarray(valid) & ok
    col = np.clip(np.rint(uv[..., 0]).astype(int), 0, cam.width - 1)
    row = np.clip(np.rint(uv[..., 1]).astype(int), 0, cam.height - 1)
    seen = np.asarray(frame2.range_m)[row, col]
    dist = np.linalg.norm(P_c2, axis=-1)
    return valid & (np.abs(seen - dist) <= np.maximum(0.05, 0.02 * dist))


def _grid_peak(grid: np.ndarray, cell: float, origin: np.ndarray, sigma_m: float, radius_m: float) -> np.ndarray:
    """(x, y) of the occupancy grid's strongest peak: the maximum of the grid smoothed by a Gaussian
    of ``sigma_m``, then moved to the vote-weighted centroid of the cells within ``radius_m``
    (mean-shift steps until it settles), so the peak stands for the whole blob of votes rather than
    the single cell where two faces of the obstacle meet."""
    import cv2

    g = np.asarray(grid, dtype=np.float64)
    s = sigma_m / cell
    k = int(2 * np.ceil(3 * s) + 1)
    sm = cv2.GaussianBlur(g, (k, k), s, borderType=cv2.BORDER_CONSTANT)
    i, j = np.unravel_index(np.argmax(sm), sm.shape)
    centres = origin + cell * (np.stack(np.meshgrid(np.arange(g.shape[1]), np.arange(g.shape[0])), -1) + 0.5)
    peak = centres[i, j]
    for _ in range(10):
        near = np.linalg.norm(centres - peak, axis=-1) <= radius_m
        w = np.where(near, g, 0.0)
        new = (w[..., None] * centres).sum((0, 1)) / w.sum()
        if np.linalg.norm(new - peak) < 1e-4:
            break
        peak = new
    return peak


def evaluate_two_cubes(world, frame1, frame2, result: StructureResult, *, config: StructureConfig = StructureConfig()) -> dict:
    """Score a System 1 result on two_cubes against the renderer's ground truth (module docstring)."""
    names = world.object_names
    obj = np.asarray(frame1.object_id)
    decided = np.asarray(result.evidence)
    inc = np.asarray(result.inconsistent)
    floating = obj == names["floating_cube"]
    standing = obj == names["floor_cube"]
    true_rng = np.asarray(frame1.range_m)
    model_rng = np.asarray(result.model_depth)
    with np.errstate(invalid="ignore"):
        depth_ok = np.isfinite(true_rng) & (np.abs(model_rng - true_rng) <= np.maximum(0.05, 0.02 * true_rng))
    correct = depth_ok & _visible_from_2(world, frame1, frame2) & ~floating

    def share(num, den):
        d = int(den.sum())
        return float((num & den).sum() / d) if d else None

    T_true = world.T_world_robot(0).inverse() @ world.T_world_robot(1)
    truth = np.asarray(se2_xytheta(T_true))

    def errors(T):
        est = np.asarray(se2_xytheta(T))
        return est, float(np.hypot(*(est[:2] - truth[:2]))), float(np.degrees(abs(float(wrap_angle(est[2] - truth[2])))))

    est, trans_err, rot_err = errors(result.match.T)
    used, used_trans, used_rot = errors(result.motion)

    centre_w = np.asarray(world.cubes["floating_cube"][0], dtype=float)
    centre_l1 = np.asarray(world.T_world_laser(0).inverse().apply(jnp.asarray(centre_w)))[:2]
    grid = result.votes.grid
    spec = config.grid()
    votes = np.asarray(grid)
    if votes.max() > 0:
        peak = _grid_peak(votes, float(spec.cell_size), np.asarray(spec.origin), PEAK_SIGMA_M, PEAK_RADIUS_M)
        peak_err = float(np.linalg.norm(peak - centre_l1))
    else:
        peak, peak_err = None, None
    return {
        "floating_obstacle": {
            "recall": share(inc, decided & floating),
            "pixels": int(floating.sum()),
            "decided_pixels": int((decided & floating).sum()),
        },
        "false_alarm_rate": share(inc, decided & correct),
        "correct_pixels_decided": int((decided & correct).sum()),
        "floor_obstacle": {
            "flagged_fraction": share(inc, decided & standing),
            "decided_pixels": int((decided & standing).sum()),
        },
        "occupancy": {
            "peak_error_m": peak_err,
            "peak_xy_m": None if peak is None else peak.tolist(),
            "floating_cube_centre_xy_m": centre_l1.tolist(),
            "total_votes": float(votes.sum()),
            "accepted_matches": int(np.asarray(result.votes.accepted).sum()),
            "peak_sigma_m": PEAK_SIGMA_M,
            "peak_radius_m": PEAK_RADIUS_M,
            "cell_size_m": float(spec.cell_size),
        },
        "scan_match": {
            "trans_error_m": trans_err,
            "rot_error_deg": rot_err,
            "estimate_xytheta": est.tolist(),
            "truth_xytheta": truth.tolist(),
            "hausdorff_m": float(result.match.hausdorff),
            "converged": bool(result.match.converged),
            "result": result.match.message,
        },
        "motion": {
            "trans_error_m": used_trans,
            "rot_error_deg": used_rot,
            "estimate_xytheta": used.tolist(),
            "refined": bool(result.motion_refined),
        },
        "segments": {"scan1": int(result.segments1.n_valid), "scan2": int(result.segments2.n_valid)},
        "inconsistent_pixels": int(inc.sum()),
    }


def _time_pipeline(run, repeats: int = 5):
    t0 = time.perf_counter()
    out = run()
    jax.block_until_ready(out.votes.grid)
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(run().votes.grid)
        times.append((time.perf_counter() - t0) * 1e3)
    ms = statistics.median(times)
    return out, ms, max(first - ms / 1e3, 0.0)


def run_demo(*, out: str | None = None, seed: int = 0, as_json: bool = False) -> int:
    """Run System 1 on two_cubes, print a summary (or JSON), and write outputs to ``out``."""
    world, scan1, scan2, frame1, frame2 = simulate_two_cubes(seed=seed)
    config = StructureConfig()

    def run():
        return scene_structure(scan1, frame1.gray, scan2, frame2.gray, rig=world.rig, camera1=world.camera, config=config)

    result, pipeline_ms, compile_s = _time_pipeline(run)
    report = evaluate_two_cubes(world, frame1, frame2, result, config=config)
    report["timing"] = {"pipeline_ms": pipeline_ms, "compile_s": compile_s, "device": str(jax.devices()[0])}
    report["scene"] = "two_cubes"
    report["seed"] = seed
    if out is not None:
        from . import _figures

        outdir = pathlib.Path(out)
        outdir.mkdir(parents=True, exist_ok=True)
        from ..io import write_json

        _figures.write_structure_outputs(outdir, world.camera, world.rig, scan2, frame1.rgb, frame2.rgb, result, config=config)
        write_json(outdir / "report.json", report)
    if as_json:
        print(json.dumps(report, indent=2))
    else:
        fo, sm, oc, mo = report["floating_obstacle"], report["scan_match"], report["occupancy"], report["motion"]

        def f(x, spec):
            return "n/a" if x is None else format(x, spec)

        print("jfusion demo: System 1 on two_cubes (synthetic, exact ground truth)")
        print(f"  scan match     : {sm['trans_error_m'] * 100:.2f} cm, {sm['rot_error_deg']:.3f} deg ({sm['result']})")
        how = "photometric refinement" if mo["refined"] else "scan match, refinement not accepted"
        print(f"  motion used    : {mo['trans_error_m'] * 100:.3f} cm, {mo['rot_error_deg']:.4f} deg ({how})")
        print(f"  floating cube  : recall {f(fo['recall'], '.3f')} over {fo['decided_pixels']} decided pixels")
        print(f"  false alarms   : {f(report['false_alarm_rate'], '.4f')} of correctly modelled pixels")
        print(f"  standing cube  : {f(report['floor_obstacle']['flagged_fraction'], '.4f')} flagged")
        print(f"  occupancy peak : {f(oc['peak_error_m'], '.3f')} m from the floating cube's footprint centre")
        print(f"  timing         : {pipeline_ms:.1f} ms per frame pair after {compile_s:.1f} s compile")
        if out is not None:
            print(f"  wrote {out}/report.json, consistency.png, occupancy.png, model.glb", file=sys.stdout)
    return 0
