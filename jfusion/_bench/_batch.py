"""Batch benchmarks: :mod:`jfusion.batch` over many frames against a Python loop of the single-item
jitted call, and against the reference tool run frame by frame.

* ``batch consistency``: ray-cast + warp + 9×9 NCC of B frame pairs at 640×480 (the kernels
  suite's room: 16-wall model with occlusion, a different robot motion per frame), one
  :func:`jfusion.batch.consistency` call, with its default grouping (on a CPU one pair after the
  other, ``vmap_size=1``) and (full run only) every chunk vmapped, the faster one reported; against
  a loop of one jitted warp + NCC per pair returning the same three fields, and
  against NumPy ray casting + ``cv2.remap`` + the OpenCV box-filter NCC per pair (OpenCV on one
  thread). ``error`` = max |ΔNCC| between the batch and the loop over windows whose valid pixels
  agree (the warp map compiled inside the batch's loop differs by float rounding, ~1e-4 px, which
  can flip a pixel at the edge of the valid region; the notes count them), and between the batch
  and OpenCV over pixels whose whole window is valid in both.
* ``batch PL-ICP``: :func:`jfusion.batch.plicp_pairs` over B scan pairs (360 beams, the
  registration suite's scenes) in groups of ``vmap_size=8`` (full run: also the whole batch vmapped
  and a ``lax.map``, ``vmap_size=1``; the fastest reported) against a loop of the single-pair jitted call
  (:func:`jfusion.registration.match_scans`) and a loop of Open3D point-to-plane ICP (z = 0,
  in-plane normals). ``error`` = largest |Δx|, |Δy| (mm) between batch and loop, and the median
  translation error (mm) against ground truth for the Open3D row.

All times are per frame pair (ms), compile excluded (reported in the notes). The notes give the
device count: on one device :func:`batch_map` is ``jit(vmap)`` in chunks; with several devices it
shards the batch, and the same rows measure that.
"""

from __future__ import annotations

import math
import time

import numpy as np

from . import Row, time_ms

__all__ = ["run"]


def _frames(n: int):
    import jax.numpy as jnp

    from .. import geometry as g
    from ._kernels import _room, _textures

    model, cam, rig, T12, segs = _room()
    rng = np.random.default_rng(7)
    xyt = np.array([0.3, 0.03, math.radians(3.0)]) + rng.normal(0.0, [0.05, 0.02, math.radians(1.0)], (n, 3))
    Ts = g.lift_se2(g.se2(jnp.asarray(xyt[:, 0], jnp.float32), jnp.asarray(xyt[:, 1], jnp.float32), jnp.asarray(xyt[:, 2], jnp.float32)))
    a, b = _textures(n, seed=11)
    return model, cam, rig, segs, Ts, a, b


def _consistency_rows(quick: bool) -> list[Row]:
    import cv2
    import jax

    from .. import batch
    from ..kernels import camera_rays, ncc, warp
    from ._kernels import _CvNCC, _numpy_warp

    n = 8 if quick else 32
    chunk = 8
    reps = 2 if quick else 5
    k = 9
    model, cam, rig, segs, Ts, im1, im2 = _frames(n)
    j1, j2 = jax.device_put(im1), jax.device_put(im2)
    rays = jax.block_until_ready(camera_rays(cam))

    def run_batch(vmap_size):
        return batch.consistency(j1, j2, model, Ts, camera1=cam, rig=rig, window=k, chunk_size=chunk, vmap_size=vmap_size)

    timings, compile_s = {}, {}
    for label, vs in (("default", None),) if quick else (("default", None), ("vmap", chunk)):
        t0 = time.perf_counter()
        jax.block_until_ready(run_batch(vs))
        compile_s[label] = time.perf_counter() - t0
        timings[label] = time_ms(lambda vs=vs: run_batch(vs), repeats=reps, warmup=0) / n
    how = min(timings, key=timings.get)
    t_batch = timings[how]
    res = run_batch(None if how == "default" else chunk)
    got, got_valid = np.asarray(res.score), np.asarray(res.valid)

    @jax.jit
    def one(a, b, T):
        # the fields batch.consistency returns (it writes all three out)
        w = warp(b, model, cam, cam, rig, T, rays1=rays)
        return w.warped, w.valid, ncc(a, w.warped, window=k, valid=w.valid).score

    Ti = [jax.tree.map(lambda v, i=i: v[i], Ts) for i in range(n)]
    jax.block_until_ready(one(j1[0], j2[0], Ti[0]))
    t_loop = time_ms(lambda: [one(j1[i], j2[i], Ti[i]) for i in range(n)], repeats=reps, warmup=0) / n
    outs = [one(j1[i], j2[i], Ti[i]) for i in range(n)]
    loop, loop_valid = np.stack([np.asarray(o[2]) for o in outs]), np.stack([np.asarray(o[1]) for o in outs])
    # compiled inside the batch's loop, the warp map differs from the single call's by float
    # rounding (~1e-4 px), which can flip a pixel at the edge of the valid region: compare the
    # scores whose whole window has the same valid pixels in both
    box = np.ones((k, k), np.uint8)
    same = np.stack([cv2.erode((got_valid[i] == loop_valid[i]).astype(np.uint8), box, borderType=cv2.BORDER_CONSTANT,
                               borderValue=1) > 0 for i in range(n)])
    err_loop = float(np.max(np.abs(got[same] - loop[same])))
    notes = f"{jax.device_count()} device(s), chunks of {chunk}; " + ", ".join(
        f"{label} {timings[label]:.1f} ms/pair (compile {compile_s[label]:.1f} s)" for label in timings) + (
        f"; valid masks differ at {int(np.sum(got_valid != loop_valid))} of {got_valid.size} pixels, error over "
        f"windows without such a pixel")
    rows = [Row(f"batch consistency (raycast+warp+NCC {k}x{k})", f"{n} pairs 640x480", t_batch,
                "loop of the jitted single-pair call", t_loop, err_loop, notes=notes)]

    ref_ncc = _CvNCC(k)
    T_l_c = rig.T_camera_laser.inverse()
    M1 = np.asarray(T_l_c.as_matrix(), np.float64)
    K = np.asarray(cam.K, np.float64)
    rays_np = np.asarray(rays, np.float64)
    n_ref = 2 if quick else 8
    M2 = [np.asarray((Ti[i] @ T_l_c).as_matrix(), np.float64) for i in range(n_ref)]
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        def reference(i):
            warped, valid, _, _ = _numpy_warp(im2[i], rays_np, segs, -0.35, M1, M2[i], K)
            score, ok = ref_ncc(im1[i], warped)
            return score, ok, valid

        t0 = time.perf_counter()
        refs = [reference(i) for i in range(n_ref)]
        t_ref = (time.perf_counter() - t0) * 1e3 / n_ref
    finally:
        cv2.setNumThreads(threads)
    errs = []
    for i, (score, ok, valid) in enumerate(refs):
        full = cv2.erode((valid & (got[i] >= -1.0)).astype(np.uint8), box, borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0
        full &= ok
        errs.append(float(np.max(np.abs(got[i][full] - score[full]))) if full.any() else 0.0)
    rows.append(Row(f"batch consistency (raycast+warp+NCC {k}x{k})", f"{n} pairs 640x480", t_batch,
                    "NumPy ray casting + cv2.remap + OpenCV NCC, loop", t_ref, max(errs),
                    notes=f"reference on {n_ref} pairs; error over pixels whose {k}x{k} window is valid in both"))
    return rows


def _plicp_rows(quick: bool) -> list[Row]:
    import jax

    from .. import batch, geometry
    from ..registration import match_scans
    from ..scan import SensorProfile
    from ._registration import _err, _pairs, _points, _stack, open3d_plane_icp

    profile = SensorProfile(
        name="lidar360", n_beams=360, angle_min=-math.pi, angle_increment=2 * math.pi / 360,
        range_min=0.05, range_max=20.0, noise_abs=0.01,
    )
    n = 64 if quick else 512
    n_loop = 16 if quick else 64
    reps = 2 if quick else 5
    r1, r2, gt = _pairs(profile, n, 3)
    s1, s2 = _stack(profile, r1), _stack(profile, r2)
    timings, compile_s = {}, {}
    for vs in (8,) if quick else (8, None, 1):
        t0 = time.perf_counter()
        jax.block_until_ready(batch.plicp_pairs(s1, s2, vmap_size=vs))
        compile_s[vs] = time.perf_counter() - t0
        timings[vs] = time_ms(lambda vs=vs: batch.plicp_pairs(s1, s2, vmap_size=vs).T.parameters(), repeats=reps, warmup=0) / n
    best = min(timings, key=timings.get)
    t_batch = timings[best]
    res = batch.plicp_pairs(s1, s2, vmap_size=best)
    est = np.asarray(geometry.se2_xytheta(res.T))
    variants = ", ".join(f"vmap_size={vs} {timings[vs]:.2f} ms/pair (compile {compile_s[vs]:.1f} s)" for vs in timings)

    items = [(jax.tree.map(lambda v, i=i: v[i], s1), jax.tree.map(lambda v, i=i: v[i], s2)) for i in range(n_loop)]
    jax.block_until_ready(match_scans(*items[0]).T.parameters())
    t_loop = time_ms(lambda: [match_scans(a, b).T.parameters() for a, b in items], repeats=reps, warmup=0) / n_loop
    loop = np.stack([np.asarray(geometry.se2_xytheta(match_scans(a, b).T)) for a, b in items])
    err_loop = float(np.max(np.abs(loop[:, :2] - est[:n_loop, :2]))) * 1e3
    size = f"{n} pairs x {profile.n_beams} beams"
    rows = [Row("batch PL-ICP (plicp_pairs)", size, t_batch, "loop of the jitted single-pair call", t_loop, err_loop,
                notes=f"{jax.device_count()} device(s); {variants}; median error {_err(est, gt):.2f} mm; loop on {n_loop} pairs")]
    try:
        import open3d as o3d
    except ImportError:
        return rows
    pts = [(_points(profile, a), _points(profile, b)) for a, b in zip(r1[:n_loop], r2[:n_loop])]
    t0 = time.perf_counter()
    o3 = np.array([open3d_plane_icp(o3d, a, b) for a, b in pts])
    t_o3 = (time.perf_counter() - t0) * 1e3 / n_loop
    rows.append(Row("batch PL-ICP (plicp_pairs)", size, t_batch, "Open3D point-to-plane (z=0, in-plane normals), loop", t_o3,
                    _err(est, gt), notes=f"error = jfusion median error (mm); Open3D's {_err(o3, gt[:n_loop]):.2f} mm on {n_loop} pairs"))
    return rows


def run(*, quick: bool = False) -> list[Row]:
    """The batch rows (see the module docstring). ``quick`` uses fewer frames and repeats."""
    return _consistency_rows(quick) + _plicp_rows(quick)
