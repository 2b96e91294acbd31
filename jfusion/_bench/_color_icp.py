"""Bench: colour-constrained ICP (System 2) against Open3D's ``registration_colored_icp`` on the same
synthetic corridor pairs (when ``import open3d`` works).

Pairs: a 6 m corridor (two walls 1.8 m apart, 2.5 m high, and the floor), every surface textured
with its own smooth, non-repeating colour texture (sums of plane waves of incommensurate
wavelengths 0.1–0.8 m); source and target sample the surfaces independently (uniform random points, 2 mm range
noise, 1 % colour noise; optionally an end wall seen by both); the true motion slides 0.3 m along the corridor (with 2 cm sideways and
0.6° of yaw), the initial guess is the truth with 6 cm of along-corridor error (an odometry-like
guess). Geometry alone cannot see the along-corridor error (the walls repeat); colour can.

``jfusion_ms``: one jitted :func:`jfusion.registration.color_icp` call (compile excluded; defaults
plus ``color_gradient_weight=0.03``, the continuous colour term for these dense clouds),
nearest neighbours included. Open3D's time is ``estimate_normals`` (target, hybrid radius 0.1 m /
30 neighbours, which colored ICP needs) plus ``registration_colored_icp`` (same 0.1 m
correspondence distance, up to 50 iterations). ``error``: jfusion's final translation error (mm);
Open3D's error is in the notes. The batch row registers 16 pairs of 10k points in one vmapped call
(inside, the ICP loop runs pair after pair: ``color_icp``'s sequential batching rule) against a
loop of Open3D.
"""

from __future__ import annotations

import time

import numpy as np

from . import Row, time_ms

__all__ = ["corridor_cloud", "corridor_pair", "open3d_colored_icp", "run"]


def _texture(uv: np.ndarray, seed: int, scale: float = 0.4) -> np.ndarray:
    """RGB in [0, 1] of a smooth, non-repeating colour texture at surface coordinates ``uv`` (m):
    per channel a sum of 16 plane waves with random directions, phases and incommensurate
    wavelengths in [scale/4, 2 scale] (amplitude ∝ wavelength), scaled to ±0.35 around 0.5."""
    rng = np.random.default_rng(1000 + seed)
    out = []
    for _ in range(3):
        lam = scale * np.exp(rng.uniform(np.log(0.25), np.log(2.0), 16))
        th = rng.uniform(0, 2 * np.pi, 16)
        ph = rng.uniform(0, 2 * np.pi, 16)
        k = 2 * np.pi / lam
        arg = uv[:, :1] * (k * np.cos(th)) + uv[:, 1:2] * (k * np.sin(th)) + ph
        n = np.sin(arg) @ lam / np.sum(lam) * 2.0
        out.append(0.5 + 0.35 * np.tanh(n))
    return np.clip(np.stack(out, -1), 0.0, 1.0)


def corridor_cloud(n: int, rng: np.random.Generator, x0: float, x1: float, *, width: float = 1.8,
                   height: float = 2.5, end_wall: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points (world frame, m) sampled uniformly on a corridor's walls y = ±width/2 and floor
    z = 0 for x ∈ [x0, x1] (and on the end wall at x = ``end_wall`` when given), with their RGB
    texture."""
    area = [(x1 - x0) * height, (x1 - x0) * height, (x1 - x0) * width] + ([width * height] if end_wall is not None else [])
    area = np.asarray(area)
    k = rng.choice(len(area), size=n, p=area / area.sum())
    x = rng.uniform(x0, x1, n)
    y = rng.uniform(-width / 2, width / 2, n)
    z = rng.uniform(0.0, height, n)
    P = np.empty((n, 3))
    P[k == 0] = np.c_[x, np.full(n, -width / 2), z][k == 0]
    P[k == 1] = np.c_[x, np.full(n, width / 2), z][k == 1]
    P[k == 2] = np.c_[x, y, np.zeros(n)][k == 2]
    P[k == 3] = np.c_[np.full(n, x1 if end_wall is None else end_wall), y, z][k == 3]
    rgb = np.zeros((n, 3))
    for s in range(len(area)):
        m = k == s
        uv = [np.c_[P[m, 0], P[m, 2]], np.c_[P[m, 0], P[m, 2]], np.c_[P[m, 0], P[m, 1]], np.c_[P[m, 1], P[m, 2]]][s]
        rgb[m] = _texture(uv, s + 1)
    return P, rgb


def corridor_pair(n: int, *, slide: float = 0.3, side: float = 0.02, yaw: float = 0.01, length: float = 6.0,
                  noise: float = 0.002, color_noise: float = 0.01, end_wall: bool = False, seed: int = 0):
    """A source/target pair in the textured corridor (module docstring).

    Returns:
        dict with ``source_xyz`` (source frame), ``source_rgb``, ``target_xyz``, ``target_rgb``
        (NumPy, float64) and ``T`` (4 × 4 NumPy), the true ``T_target_source``.
    """
    rng = np.random.default_rng(seed)
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [slide, side, 0.0]
    wall = length + slide if end_wall else None
    Pt, ct = corridor_cloud(n, rng, 0.0, length, end_wall=wall)
    Pw, cs = corridor_cloud(n, rng, slide, length + slide, end_wall=wall)
    Ps = (Pw - T[:3, 3]) @ T[:3, :3]
    Pt = Pt + noise * rng.standard_normal(Pt.shape)
    Ps = Ps + noise * rng.standard_normal(Ps.shape)
    ct = np.clip(ct + color_noise * rng.standard_normal(ct.shape), 0.0, 1.0)
    cs = np.clip(cs + color_noise * rng.standard_normal(cs.shape), 0.0, 1.0)
    return {"source_xyz": Ps, "source_rgb": cs, "target_xyz": Pt, "target_rgb": ct, "T": T}


def open3d_colored_icp(pair: dict, init: np.ndarray, *, max_distance: float = 0.1, max_iteration: int = 50):
    """Open3D's colored ICP (Park et al. 2017) on ``pair`` from ``init`` (4 × 4), target normals
    estimated first (hybrid search, radius 0.1 m, 30 neighbours). Returns (T 4 × 4, seconds)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pair["source_xyz"]))
    src.colors = o3d.utility.Vector3dVector(pair["source_rgb"])
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pair["target_xyz"]))
    tgt.colors = o3d.utility.Vector3dVector(pair["target_rgb"])
    t0 = time.perf_counter()
    tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.1, max_nn=30))
    out = reg.registration_colored_icp(
        src, tgt, max_distance, init, reg.TransformationEstimationForColoredICP(),
        reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=max_iteration),
    )
    return np.asarray(out.transformation), time.perf_counter() - t0


def _init(pair: dict, along: float = 0.06) -> np.ndarray:
    T0 = pair["T"].copy()
    T0[0, 3] -= along
    return T0


def _terr(T, T_true) -> float:
    return float(np.linalg.norm(np.asarray(T)[:3, 3] - T_true[:3, 3])) * 1e3


def run(*, quick: bool) -> list[Row]:
    import jax
    import jax.numpy as jnp

    from ..color import rgb_to_yiq
    from ..geometry import se3_from_matrix
    from ..registration import ColorICPConfig, color_icp

    try:
        import open3d  # noqa: F401

        have_o3d = True
    except ImportError:
        have_o3d = False
    cfg = ColorICPConfig(color_gradient_weight=0.03)
    fn = jax.jit(lambda a, b, c, d, T0: color_icp(a, b, c, d, init=T0, config=cfg))
    rows = []
    sizes = (10_000, 50_000) if quick else (10_000, 50_000, 200_000)
    for n in sizes:
        pair = corridor_pair(n, seed=n)
        args = (jnp.asarray(pair["source_xyz"], jnp.float32), rgb_to_yiq(jnp.asarray(pair["source_rgb"], jnp.float32)),
                jnp.asarray(pair["target_xyz"], jnp.float32), rgb_to_yiq(jnp.asarray(pair["target_rgb"], jnp.float32)))
        T0 = _init(pair)
        init = se3_from_matrix(jnp.asarray(T0, jnp.float32))
        t0 = time.perf_counter()
        res = jax.block_until_ready(fn(*args, init))
        compile_s = time.perf_counter() - t0
        ms = time_ms(lambda: fn(*args, init), repeats=3 if quick or n > 50_000 else 5)
        err = _terr(res.T.as_matrix(), pair["T"])
        notes = f"iterations {int(res.iterations)}, {res.message}; first call {compile_s:.1f} s"
        ref_ms = None
        if have_o3d:
            reps = [open3d_colored_icp(pair, T0) for _ in range(1 if n > 50_000 else 3)]
            ref_ms = float(np.median([r[1] for r in reps])) * 1e3
            notes += f"; Open3D error {_terr(reps[0][0], pair['T']):.2f} mm (normals + colored ICP)"
        else:
            notes += "; Open3D not importable (pip install open3d; apt-get install libusb-1.0-0)"
        rows.append(Row(name="colour ICP vs Open3D colored ICP", size=f"{n} points", jfusion_ms=ms,
                        reference="Open3D estimate_normals + registration_colored_icp", reference_ms=ref_ms,
                        error=err, notes=notes))
    # batch: 16 pairs of 10k points, one vmapped call
    B, n = (8, 10_000) if quick else (16, 10_000)
    pairs = [corridor_pair(n, seed=100 + i) for i in range(B)]
    stack = lambda key: jnp.asarray(np.stack([p[key] for p in pairs]), jnp.float32)
    bargs = (stack("source_xyz"), rgb_to_yiq(stack("source_rgb")), stack("target_xyz"), rgb_to_yiq(stack("target_rgb")))
    T0s = [_init(p) for p in pairs]
    binit = se3_from_matrix(jnp.asarray(np.stack(T0s), jnp.float32))
    bfn = jax.jit(jax.vmap(lambda a, b, c, d, T0: color_icp(a, b, c, d, init=T0, config=cfg)))
    res = jax.block_until_ready(bfn(*bargs, binit))
    ms = time_ms(lambda: bfn(*bargs, binit), repeats=3) / B
    Tm = np.asarray(res.T.as_matrix())
    err = float(np.median([_terr(Tm[i], p["T"]) for i, p in enumerate(pairs)]))
    ref_ms, notes = None, "Open3D not importable"
    if have_o3d:
        # the median of 3 loops, like jfusion's 3 repeats (one loop swung up to 3.5x between runs on a shared machine)
        loops = [[open3d_colored_icp(p, T0) for p, T0 in zip(pairs, T0s)] for _ in range(3)]
        outs = loops[0]
        ref_ms = float(np.median([sum(o[1] for o in loop) for loop in loops])) * 1e3 / B
        notes = f"Open3D median error {np.median([_terr(o[0], p['T']) for o, p in zip(outs, pairs)]):.2f} mm"
    rows.append(Row(name="colour ICP batched (vmap) vs Open3D loop", size=f"{B} pairs x {n} points", jfusion_ms=ms,
                    reference="Open3D normals + colored ICP, loop", reference_ms=ref_ms, error=err,
                    notes=notes + "; per-pair times"))
    return rows
