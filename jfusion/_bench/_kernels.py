"""Kernel benchmarks: NCC, warp-only and ray-cast + warp against OpenCV / NumPy, 640×480.

Rows (float32 throughout, OpenCV pinned to one thread as a plain user call would run it beside XLA):

* ``ncc WxW`` single pair (a top-level ``ncc`` call; the notes give the same NCC inside a caller's
  jit, where the 512-bit CPU build cannot apply) and ``ncc WxW batch64`` (lax.map, vmap and
  ``ncc_batch`` into the previous call's output measured, the fastest reported) against the
  OpenCV box-filter NCC (``cv2.sepFilter2D`` sums + cv2 arithmetic), error = max |ΔNCC| where both
  have evidence (same zero-border window statistics);
* ``warp only`` (same per-pixel map) against ``cv2.remap``;
* ``raycast + warp`` (the whole model-based warp, occlusion included) against vectorised NumPy ray
  casting + ``cv2.remap``;
* ``system 1 pipeline``: :func:`jfusion.pipelines.scene_structure` per two_cubes frame pair after
  compile, against the camera-rate budget of 30 ms (the issue's goal; there is no other tool).
"""

from __future__ import annotations

import math

import numpy as np

from . import Row, time_ms

__all__ = ["run"]

H, W = 480, 640


def _textures(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    rng = np.random.default_rng(seed)
    a = np.stack([cv2.GaussianBlur(rng.random((H, W), dtype=np.float32), (0, 0), 1.5) for _ in range(n)])
    b = (0.7 * a + 0.3 * np.stack([cv2.GaussianBlur(rng.random((H, W), dtype=np.float32), (0, 0), 1.5) for _ in range(n)])).astype(np.float32)
    return a, b


class _CvNCC:
    """OpenCV NCC with the same window statistics as jfusion's (zero border, per-pixel counts)."""

    def __init__(self, k: int, var_floor: float = 1e-4):
        import cv2

        self.cv2 = cv2
        self.k = k
        self.kernel = np.ones(k, np.float32)
        n = cv2.sepFilter2D(np.ones((H, W), np.float32), cv2.CV_32F, self.kernel, self.kernel, borderType=cv2.BORDER_CONSTANT)
        self.inv_n = (1.0 / n).astype(np.float32)
        self.need = (k * k + 1) // 2
        self.enough = n >= self.need - 0.5
        self.var_floor = var_floor

    def __call__(self, a, b):
        cv2 = self.cv2
        f = lambda x: cv2.sepFilter2D(x, cv2.CV_32F, self.kernel, self.kernel, borderType=cv2.BORDER_CONSTANT)  # noqa: E731
        a = cv2.subtract(a, float(a[::16, ::16].mean()))
        b = cv2.subtract(b, float(b[::16, ::16].mean()))
        mu_a = cv2.multiply(f(a), self.inv_n)
        mu_b = cv2.multiply(f(b), self.inv_n)
        va = cv2.subtract(cv2.multiply(f(cv2.multiply(a, a)), self.inv_n), cv2.multiply(mu_a, mu_a))
        vb = cv2.subtract(cv2.multiply(f(cv2.multiply(b, b)), self.inv_n), cv2.multiply(mu_b, mu_b))
        cov = cv2.subtract(cv2.multiply(f(cv2.multiply(a, b)), self.inv_n), cv2.multiply(mu_a, mu_b))
        den = cv2.sqrt(cv2.multiply(va, vb))
        out = cv2.divide(cov, den)
        ok = self.enough & (va > self.var_floor) & (vb > self.var_floor)
        return out, ok


def _minor_faults(fn) -> int:
    """Minor page faults of one call of ``fn`` (its result waited for): the first touch of a fresh
    output that the allocator mapped for it."""
    import resource

    import jax

    jax.block_until_ready(fn())
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    jax.block_until_ready(fn())
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before


def _ncc_rows(quick: bool) -> list[Row]:
    import jax
    from jax import lax

    from ..kernels import ncc, ncc_batch

    reps = 10 if quick else 30
    batch = 64
    A, B = _textures(batch)
    a, b = A[0], B[0]
    ja, jb = jax.device_put(a), jax.device_put(b)
    jA, jB = jax.device_put(A), jax.device_put(B)
    rows = []
    for k in (7, 11):
        ref = _CvNCC(k)
        # the call a notebook makes (top level: on a CPU the 512-bit build), and the same NCC
        # traced into a caller's jit (XLA's default build)
        single = lambda x, y, k=k: ncc(x, y, window=k).score  # noqa: E731
        in_jit = jax.jit(single)
        # sub-millisecond calls: the median of at least 0.3 s of calls each, not of a 10-30 ms burst
        t_j = time_ms(lambda: single(ja, jb), repeats=reps, warmup=2, min_time_s=0.3)
        t_jit = time_ms(lambda: in_jit(ja, jb), repeats=reps, warmup=2, min_time_s=0.3)
        t_c = time_ms(lambda: ref(a, b), repeats=reps, warmup=2, min_time_s=0.3)
        ours = np.asarray(single(ja, jb))
        cv, ok = ref(a, b)
        both = ok & (ours >= -1.0)
        err = float(np.max(np.abs(ours[both] - cv[both])))
        agree = float(np.mean(ok == (ours >= -1.0)))
        rows.append(Row(f"ncc {k}x{k}", f"{W}x{H}", t_j, "OpenCV sepFilter2D box-filter NCC", t_c, err,
                        notes=f"top-level ncc(); inside a caller's jit {t_jit:.3f} ms; evidence masks agree "
                              f"on {agree:.4%} of pixels"))

        by_map = jax.jit(lambda X, Y, k=k: lax.map(lambda xy: ncc(xy[0], xy[1], window=k).score, (X, Y)))
        by_vmap = jax.jit(lambda X, Y, k=k: jax.vmap(lambda x, y: ncc(x, y, window=k).score)(X, Y))
        br = 2 if quick else 5
        t_map = time_ms(lambda: by_map(jA, jB), repeats=br, warmup=1, min_time_s=0.5) / batch
        t_vmap = time_ms(lambda: by_vmap(jA, jB), repeats=br, warmup=1, min_time_s=0.5) / batch
        # ncc_batch into the previous call's buffer (the OpenCV loop writes into a preallocated array too)
        state = {"out": ncc_batch(jA, jB, window=k).score}

        def into(k=k):
            state["out"] = ncc_batch(jA, jB, window=k, out=state["out"]).score
            return state["out"]

        t_into = time_ms(into, repeats=br, warmup=1, min_time_s=0.5) / batch
        out = np.empty((batch, H, W), np.float32)

        def cv_batch():
            for i in range(batch):
                out[i] = ref(A[i], B[i])[0]
            return out

        t_cb = time_ms(cv_batch, repeats=br, warmup=1) / batch
        runs = {"lax.map": (t_map, lambda: by_map(jA, jB)), "vmap": (t_vmap, lambda: by_vmap(jA, jB)),
                "ncc_batch(out=)": (t_into, into)}
        how = min(runs, key=lambda name: runs[name][0])
        best, call = runs[how]
        faults = _minor_faults(call)
        res = np.asarray(call())
        okb = np.stack([ref(A[i], B[i])[1] for i in (0, batch - 1)])
        sel = np.stack([res[0], res[-1]])
        cvs = np.stack([ref(A[i], B[i])[0] for i in (0, batch - 1)])
        m = okb & (sel >= -1.0)
        errb = float(np.max(np.abs(sel[m] - cvs[m])))
        rows.append(Row(f"ncc {k}x{k} batch{batch}", f"{batch}x{W}x{H} (per pair)", best, "OpenCV box-filter NCC, loop", t_cb, errb,
                        notes=f"{how} fastest: lax.map {t_map:.3f} ms/pair, vmap {t_vmap:.3f}, ncc_batch into the "
                              f"previous output {t_into:.3f}; {faults} page faults per call of {how} "
                              f"({batch * H * W * 4 / 1e6:.0f} MB output; see README on large batch outputs)"))
    return rows


def _room():
    """A 6×5 m room with a free-standing panel, a pinhole camera and a small robot motion."""
    import jax.numpy as jnp

    from .. import geometry as g
    from ..cameras import PinholeCamera
    from ..model import LocalModel
    from ..scan import Rig

    lo, hi = (-1.5, -2.5), (4.5, 2.5)
    c = [(lo[0], lo[1]), (hi[0], lo[1]), (hi[0], hi[1]), (lo[0], hi[1])]
    segs = [[c[i], c[(i + 1) % 4]] for i in range(4)] + [[(2.0, 0.3), (2.4, 0.9)], [(2.6, -1.0), (3.0, -0.6)]]
    model = LocalModel.from_segments(np.asarray(segs, np.float32), laser_height=0.35, capacity=16)
    cam = PinholeCamera(525.0, 525.0, 319.5, 239.5, width=W, height=H)
    pitch = math.radians(3.0)
    fwd = np.array([math.cos(pitch), 0.0, -math.sin(pitch)])
    right = np.array([0.0, -1.0, 0.0])
    down = np.cross(fwd, right)
    R_lc = np.stack([right, down, fwd], axis=-1)
    T_lc = g.SE3.from_rotation_and_translation(g.SO3.from_matrix(jnp.asarray(R_lc, jnp.float32)), jnp.array([0.05, 0.0, 0.25], jnp.float32))
    rig = Rig(T_camera_laser=T_lc.inverse(), laser_height=0.35)
    T12 = g.lift_se2(g.se2(jnp.float32(0.3), jnp.float32(0.03), jnp.float32(math.radians(3.0))))
    return model, cam, rig, T12, np.asarray(segs, np.float64)


def _numpy_warp(image2, rays_c, segs, floor_z, M1, M2, K, tol=0.02):
    """What a user writes without jfusion: vectorised NumPy casting (loop over walls) + cv2.remap."""
    import cv2

    def cast(o, d):
        d = d / np.linalg.norm(d, axis=-1, keepdims=True)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (floor_z - o[..., 2]) / d[..., 2]
            t = np.where(t > 1e-6, t, np.inf)
            for a, b in segs:
                e = b - a
                w = a - o[..., :2]
                den = d[..., 0] * e[1] - d[..., 1] * e[0]
                tw = (w[..., 0] * e[1] - w[..., 1] * e[0]) / den
                s = (w[..., 0] * d[..., 1] - w[..., 1] * d[..., 0]) / den
                ok = (np.abs(den) > 1e-9) & (tw > 1e-6) & (s >= 0) & (s <= 1) & (tw < t)
                t = np.where(ok, tw, t)
        return t, d

    c1 = M1[:3, 3]
    t, d = cast(c1, rays_c @ M1[:3, :3].T)
    hit = np.isfinite(t)
    P = c1 + np.where(hit, t, 0.0)[..., None] * d
    M2inv = np.linalg.inv(M2)
    Pc = P @ M2inv[:3, :3].T + M2inv[:3, 3]
    Z = np.where(Pc[..., 2] > 1e-6, Pc[..., 2], 1.0)
    u = (K[0, 0] * Pc[..., 0] / Z + K[0, 2]).astype(np.float32)
    v = (K[1, 1] * Pc[..., 1] / Z + K[1, 2]).astype(np.float32)
    ok = hit & (Pc[..., 2] > 1e-6) & (u >= -0.5) & (u < image2.shape[1] - 0.5) & (v >= -0.5) & (v < image2.shape[0] - 0.5)
    c2 = M2[:3, 3]
    vec = P - c2
    t2, _ = cast(c2, vec)
    occluded = hit & (t2 < np.linalg.norm(vec, axis=-1) - tol)
    valid = ok & ~occluded
    warped = cv2.remap(image2, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.where(valid, warped, 0.0).astype(np.float32), valid, u, v


def _warp_rows(quick: bool) -> list[Row]:
    import cv2
    import jax

    from ..kernels import camera_rays, remap, warp

    reps = 10 if quick else 30
    model, cam, rig, T12, segs = _room()
    img2 = _textures(1, seed=3)[0][0]
    j_img2 = jax.device_put(img2)
    rays = jax.block_until_ready(camera_rays(cam))
    rays_np = np.asarray(rays, np.float64)

    run_warp = jax.jit(lambda im, m, T, r: warp(im, m, cam, cam, rig, T, rays1=r))
    res = run_warp(j_img2, model, T12, rays)
    mx = np.ascontiguousarray(np.asarray(res.map_xy[..., 0]), dtype=np.float32)
    my = np.ascontiguousarray(np.asarray(res.map_xy[..., 1]), dtype=np.float32)
    jmx, jmy = jax.device_put(mx), jax.device_put(my)
    t_j = time_ms(lambda: remap(j_img2, jmx, jmy), repeats=reps, warmup=2)
    t_c = time_ms(lambda: cv2.remap(img2, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE), repeats=reps, warmup=2)
    err = float(np.max(np.abs(np.asarray(remap(j_img2, jmx, jmy)) - cv2.remap(img2, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE))))
    rows = [Row("warp only (bilinear remap)", f"{W}x{H}", t_j, "cv2.remap INTER_LINEAR float maps", t_c, err)]

    T_l_c = rig.T_camera_laser.inverse()
    M1 = np.asarray(T_l_c.as_matrix(), np.float64)
    M2 = np.asarray((T12 @ T_l_c).as_matrix(), np.float64)
    K = np.asarray(cam.K, np.float64)
    t_step = time_ms(lambda: run_warp(j_img2, model, T12, rays).warped, repeats=reps, warmup=2)
    t_np = time_ms(lambda: _numpy_warp(img2, rays_np, segs, -0.35, M1, M2, K), repeats=max(3, reps // 5), warmup=1)
    ref, ref_valid, _, _ = _numpy_warp(img2, rays_np, segs, -0.35, M1, M2, K)
    ours = np.asarray(res.warped)
    ours_valid = np.asarray(res.valid)
    both = ours_valid & ref_valid
    err2 = float(np.max(np.abs(ours[both] - ref[both])))
    rows.append(Row("raycast + warp (16-wall model, occlusion)", f"{W}x{H}", t_step, "vectorised NumPy ray casting + cv2.remap", t_np, err2,
                    notes=f"validity masks agree on {np.mean(ours_valid == ref_valid):.4%} of pixels"))
    return rows


def _pipeline_rows(quick: bool) -> list[Row]:
    from ..pipelines import StructureConfig, scene_structure, simulate_two_cubes

    world, scan1, scan2, frame1, frame2 = simulate_two_cubes(seed=0, supersample=1)
    cfg = StructureConfig()

    def step():
        return scene_structure(scan1, frame1.gray, scan2, frame2.gray, rig=world.rig, camera1=world.camera, config=cfg).votes.grid

    t = time_ms(step, repeats=5 if quick else 15, warmup=1)
    return [Row("system 1 pipeline (lines, match, warp, NCC, vote)", f"{W}x{H} pair", t, "goal: camera rate", 30.0,
                notes="reference_ms is the 30 ms budget, not a tool")]


def run(*, quick: bool = False) -> list[Row]:
    """The kernel rows (see the module docstring). ``quick`` uses fewer repeats."""
    import cv2

    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        return _ncc_rows(quick) + _warp_rows(quick) + _pipeline_rows(quick)
    finally:
        cv2.setNumThreads(threads)
