"""Bench: batched PL-ICP over synthetic scan pairs against a scipy cKDTree point-to-line ICP (and
Open3D point-to-plane ICP with z = 0 when ``import open3d`` works), on the same pairs.

Pairs: an L-shaped room with three boxes, exact ray casting (NumPy), range noise of the sensor,
motions of σ = (8 cm, 8 cm, 2.3°) with the identity as the initial guess. 360 beams: a full-circle
1° lidar (σ = 1 cm); 682 beams: the URG-04LX profile (σ = max(1 cm, 1 % r), 8 % invalid).
``jfusion_ms`` is the per-pair time of one :func:`jfusion.registration.plicp_batch` call over all
pairs (compile excluded): ``lanes`` = 8 matches run vmapped (a round of 8 costs little more than a
round of one pair: the rounds are short sequences of small kernels) and a lane whose match has
converged takes the next pair, so no pair waits for a slower one (a plain ``vmap`` of all pairs
runs every pair for the slowest pair's rounds: 1.65x slower per pair on the URG pairs); the
references run pair by pair (their natural use) and are timed on a subset in quick mode.
``error`` is the median translational error (mm) of jfusion's estimate.
"""

from __future__ import annotations

import math
import time

import numpy as np

from . import Row, time_ms


def _room() -> np.ndarray:
    P = np.array([[-4, -3], [5, -3], [5, 1], [3, 1], [3, 4], [-4, 4]], float)
    segs = [np.stack([P[i], P[(i + 1) % len(P)]]) for i in range(len(P))]
    for cx, cy, s in [(1.0, 1.5, 0.4), (-2.0, -1.0, 0.3), (3.5, -1.5, 0.5)]:
        Q = np.array([[cx - s, cy - s], [cx + s, cy - s], [cx + s, cy + s], [cx - s, cy + s]])
        segs += [np.stack([Q[i], Q[(i + 1) % 4]]) for i in range(4)]
    return np.array(segs)


def _cast(segs, pose, angles):
    x, y, th = pose
    d = np.stack([np.cos(th + angles), np.sin(th + angles)], -1)
    A, e = segs[:, 0], segs[:, 1] - segs[:, 0]
    w = A[None] - np.array([x, y])
    den = d[:, None, 0] * -e[None, :, 1] + d[:, None, 1] * e[None, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[..., 0] * -e[None, :, 1] + w[..., 1] * e[None, :, 0]) / den
        s = (d[:, None, 0] * w[..., 1] - d[:, None, 1] * w[..., 0]) / den
    t = np.where((den != 0) & (t > 1e-9) & (s >= 0) & (s <= 1), t, np.inf)
    return t.min(axis=1)


def _free(x, y, margin=0.4):
    inside = (-4 + margin < x < 5 - margin and -3 + margin < y < 1 - margin) or (
        -4 + margin < x < 3 - margin and -3 + margin < y < 4 - margin
    )
    boxes = [(1.0, 1.5, 0.4), (-2.0, -1.0, 0.3), (3.5, -1.5, 0.5)]
    return inside and all(max(abs(x - cx), abs(y - cy)) > s + margin for cx, cy, s in boxes)


def _pairs(profile, n, seed):
    rng = np.random.default_rng(seed)
    segs = _room()
    r1, r2, gt = [], [], []
    while len(gt) < n:
        p1 = np.array([rng.uniform(-3.5, 4.5), rng.uniform(-2.5, 3.5), rng.uniform(-math.pi, math.pi)])
        p2 = p1 + rng.normal(0.0, (0.08, 0.08, 0.04))
        if not (_free(*p1[:2]) and _free(*p2[:2])):
            continue
        for p, out in ((p1, r1), (p2, r2)):
            r = _cast(segs, p, profile.angles())
            sd = np.where(r <= profile.noise_knee, profile.noise_abs, profile.noise_rel * np.where(np.isfinite(r), r, 0))
            r = r + sd * rng.standard_normal(r.shape)
            r = np.where(rng.random(r.shape) < profile.invalid_fraction, np.nan, r)
            out.append(r)
        c, s = math.cos(p1[2]), math.sin(p1[2])
        d = p2[:2] - p1[:2]
        gt.append([c * d[0] + s * d[1], -s * d[0] + c * d[1], math.atan2(math.sin(p2[2] - p1[2]), math.cos(p2[2] - p1[2]))])
    return np.array(r1), np.array(r2), np.array(gt)


def _points(profile, r):
    th = profile.angles()
    ok = np.isfinite(r) & (r >= profile.range_min) & (r <= profile.range_max)
    return np.stack([r * np.cos(th), r * np.sin(th)], -1)[ok]


def ckdtree_plicp(p_ref, p_mov, *, iters=40, max_dist=0.5, tol=1e-6):
    """Point-to-line ICP with scipy's cKDTree (2 nearest reference points → line, Censi's rule),
    Gauss–Newton on (x, y, θ), 3σ-of-inliers trimming; stops when a step is below ``tol``."""
    from scipy.spatial import cKDTree

    tree = cKDTree(p_ref)
    x = np.zeros(3)
    tau = max_dist
    for _ in range(iters):
        c, s = math.cos(x[2]), math.sin(x[2])
        q = p_mov @ np.array([[c, s], [-s, c]]) + x[:2]
        d, idx = tree.query(q, k=2)
        a, b = p_ref[idx[:, 0]], p_ref[idx[:, 1]]
        t = b - a
        n = np.stack([-t[:, 1], t[:, 0]], -1) / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
        r = np.sum(n * (q - a), axis=1)
        inl = (d[:, 0] <= max_dist) & (np.abs(r) <= tau)
        if inl.sum() < 3:
            break
        dq = np.stack([-s * p_mov[:, 0] - c * p_mov[:, 1], c * p_mov[:, 0] - s * p_mov[:, 1]], -1)
        J = np.concatenate([n, np.sum(n * dq, axis=1, keepdims=True)], 1)[inl]
        step = np.linalg.lstsq(J, -r[inl], rcond=None)[0]
        x = x + step
        tau = max(3 * math.sqrt(float(np.mean(r[inl] ** 2))), 0.005)
        if np.max(np.abs(step)) < tol:
            break
    return x


def open3d_plane_icp(o3d, p_ref, p_mov, *, max_dist=0.5):
    """Open3D point-to-plane ICP of 2D points (z = 0): (x, y, θ) of T_ref_mov.

    The target normals are the in-plane minor axes of Open3D's 10-nearest-neighbour covariances:
    ``estimate_normals`` on a flat z = 0 cloud returns ±z normals (the covariance is singular along
    z), which leave point-to-plane ICP without any in-plane constraint (errors of ~80 mm)."""
    reg = o3d.pipelines.registration
    pa = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.c_[p_ref, np.zeros(len(p_ref))]))
    pb = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.c_[p_mov, np.zeros(len(p_mov))]))
    pa.estimate_covariances(o3d.geometry.KDTreeSearchParamKNN(10))
    n = np.linalg.eigh(np.asarray(pa.covariances)[:, :2, :2])[1][:, :, 0]
    pa.normals = o3d.utility.Vector3dVector(np.c_[n, np.zeros(len(n))])
    M = reg.registration_icp(pb, pa, max_dist, np.eye(4), reg.TransformationEstimationPointToPlane()).transformation
    return [M[0, 3], M[1, 3], math.atan2(M[1, 0], M[0, 0])]


def _err(est, gt):
    return float(np.median(np.hypot(est[:, 0] - gt[:, 0], est[:, 1] - gt[:, 1]))) * 1e3


def run(*, quick: bool) -> list[Row]:
    import jax

    from ..registration import plicp_batch
    from ..scan import URG_04LX, SensorProfile

    lidar360 = SensorProfile(
        name="lidar360", n_beams=360, angle_min=-math.pi, angle_increment=2 * math.pi / 360,
        range_min=0.05, range_max=20.0, noise_abs=0.01,
    )
    n = 200 if quick else 1000
    n_ref = 20 if quick else 200
    rows = []
    for profile in (lidar360, URG_04LX):
        r1, r2, gt = _pairs(profile, n, 0)
        s1 = _stack(profile, r1)
        s2 = _stack(profile, r2)
        t0 = time.perf_counter()
        jax.block_until_ready(plicp_batch(s1, s2))
        compile_s = time.perf_counter() - t0
        ms = time_ms(lambda: plicp_batch(s1, s2), repeats=3 if quick else 5) / n
        res = plicp_batch(s1, s2)
        uc = np.asarray(res.T.unit_complex_xy)
        est = np.concatenate([uc[:, 2:4], np.arctan2(uc[:, 1], uc[:, 0])[:, None]], axis=1)
        pts1 = [_points(profile, r) for r in r1[:n_ref]]
        pts2 = [_points(profile, r) for r in r2[:n_ref]]
        t0 = time.perf_counter()
        ref = np.array([ckdtree_plicp(a, b) for a, b in zip(pts1, pts2)])
        ref_ms = (time.perf_counter() - t0) * 1e3 / n_ref
        rows.append(Row(
            name="pl-icp batched vs cKDTree point-to-line", size=f"{n} pairs x {profile.n_beams} beams",
            jfusion_ms=ms, reference="scipy cKDTree PL-ICP", reference_ms=ref_ms, error=_err(est, gt),
            notes=f"pairs/s {1e3 / ms:.0f}; reference median error {_err(ref, gt[:n_ref]):.2f} mm; compile {compile_s:.1f} s",
        ))
        try:
            import open3d as o3d
        except ImportError:
            continue
        o3_est = []
        t0 = time.perf_counter()
        for a, b in zip(pts1, pts2):
            o3_est.append(open3d_plane_icp(o3d, a, b))
        o3_ms = (time.perf_counter() - t0) * 1e3 / n_ref
        rows.append(Row(
            name="pl-icp batched vs Open3D point-to-plane", size=f"{n} pairs x {profile.n_beams} beams",
            jfusion_ms=ms, reference="Open3D point-to-plane (z=0, in-plane normals)", reference_ms=o3_ms, error=_err(est, gt),
            notes=f"Open3D median error {_err(np.array(o3_est), gt[:n_ref]):.2f} mm",
        ))
    return rows


def _stack(profile, ranges):
    import jax
    import jax.numpy as jnp

    scans = [profile.scan(r) for r in ranges]
    return jax.tree.map(lambda *a: jnp.stack(a), *scans)
