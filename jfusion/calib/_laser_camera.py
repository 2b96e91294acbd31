"""Laser–camera extrinsic calibration from a planar board seen by both sensors.

For board pose i in the camera frame, (R_i, t_i), the board plane is n_iᵀ X = d_i with n_i = R_i,3
(its third column) and d_i = n_iᵀ t_i, i.e. N_i = R_i,3 (R_i,3ᵀ t_i) = d_i n_i (the corridor paper's
notation). Every laser point P_L,ij that hits board i satisfies, with P_C = R P_L + t,

    N_i/|N_i| · (R P_L,ij + t) − |N_i| = 0,

and (R, t) = T_camera_laser minimises Σ_ij of its square (Levenberg–Marquardt, optimistix).

* **Closed form** (Zhang & Pless 2004): with laser points (x, y, 0), R P_L = x r₁ + y r₂, so
  n_iᵀ (x r₁ + y r₂ + t) = d_i is linear in (r₁, r₂, t); the rotation is then the closest one to
  [r₁ r₂ r₁×r₂] (SVD).
* **Selection of the laser points on the board**: each scan is cut into runs of neighbouring
  returns and those into straight segments (iterative end-point fit); the segment whose range
  matches the board's distance from the camera (the rig's baseline is small) starts the estimate;
  then, alternately, the extrinsic is solved and every view's points re-selected as the run of
  returns within a few σ of the board plane and inside the board's outline. Views where no such
  points are found are rejected with the reason.
* **Planar mode** (vertical boards, horizontal scan plane): when every board normal is horizontal,
  n_iᵀ g = 0 for the vertical g, the height of the laser along g and the scan plane's tilt
  (roll/pitch) are unobservable to first order (n_iᵀ(a × p) = 0 for horizontal a and p). The
  vertical is then taken as the smallest right singular vector u of the stacked normals (signed to
  the camera's image-up side, −y), the scan plane is assumed ⟂ u (laser z = u, as in the ACFR
  tool), and only the SE(2) pose (yaw, x, y) of the laser in the level camera frame
  R₀ = [f l u] (f: the optical axis made horizontal, l = u × f) is solved:
  R = R₀ R_z(yaw), t = R₀ (x, y, z₀) with z₀ a given prior. The closed form is linear in
  (cos yaw, sin yaw, x, y): m_iᵀ(R_z p + t) = d_i − m_i,z z₀ with m_i = R₀ᵀ n_i.
* **Board poses** from images with a known camera (pinhole or omnidirectional,
  :func:`estimate_board_pose`): a DLT on the back-projected rays (b × H (X, Y, 1) = 0), then LM
  on the reprojection error through the camera model.

Based on: the seed report "LRF + omnidirectional camera corridor colour model" (System 2 of
DESIGN.md); Q. Zhang, R. Pless, "Extrinsic calibration of a camera and laser range finder", IROS
2004.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import jaxlie
import lineax as lx
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from ..cameras import AbstractCamera
from ..errors import DegenerateError, InputError, check_array
from ..scan import SensorProfile, URG_04LX
from ._covariance import dense_covariance
from ..losses import AbstractLoss, apply_loss
from ._pinhole import rodrigues

__all__ = [
    "FULL_PARAMS",
    "PLANAR_PARAMS",
    "LaserCameraCalibration",
    "calibrate_laser_camera",
    "laser_camera_closed_form",
    "laser_camera_planar_closed_form",
    "level_frame",
    "vertical_from_normals",
    "board_planes",
    "estimate_board_pose",
    "select_board_points",
]


# ----------------------------------------------------------------------------------------------
# board poses from a calibrated camera


def _pose_dlt(rays, obj2, w):
    X, Y = obj2[:, 0], obj2[:, 1]
    o = jnp.ones_like(X)
    x = jnp.stack([X, Y, o], axis=1)
    z = jnp.zeros_like(x)
    b1, b2, b3 = rays[:, 0:1], rays[:, 1:2], rays[:, 2:3]
    r1 = jnp.concatenate([z, -b3 * x, b2 * x], axis=1)
    r2 = jnp.concatenate([b3 * x, z, -b1 * x], axis=1)
    r3 = jnp.concatenate([-b2 * x, b1 * x, z], axis=1)
    A = jnp.concatenate([r1, r2, r3]) * jnp.concatenate([w, w, w])[:, None]
    _, vecs = jnp.linalg.eigh(A.T @ A)
    H = vecs[:, 0].reshape(3, 3)
    lam = 2.0 / (jnp.linalg.norm(H[:, 0]) + jnp.linalg.norm(H[:, 1]))
    q = x @ H.T
    lam = jnp.where(jnp.sum(jnp.sum(q * rays, axis=1) * w) < 0, -lam, lam)
    H = lam * H
    R = jnp.stack([H[:, 0], H[:, 1], jnp.cross(H[:, 0], H[:, 1])], axis=1)
    u, _, vt = jnp.linalg.svd(R)
    u = u.at[:, 2].multiply(jnp.sign(jnp.linalg.det(u @ vt)))
    return jnp.concatenate([jaxlie.SO3.from_matrix(u @ vt).log(), H[:, 2]])


@eqx.filter_jit
def _board_pose_core(camera, uv, obj3, w):
    rays = camera.unproject(uv)
    p0 = _pose_dlt(rays, obj3[:, :2], w)

    def res(p, _):
        P = obj3 @ rodrigues(p[:3]).T + p[3:]
        uvp, _v = camera.project(P)
        return (uvp - uv) * w[:, None]

    tol = 1e-10 if uv.dtype == jnp.float64 else 1e-6
    sol = optx.least_squares(res, optx.LevenbergMarquardt(tol, tol, linear_solver=lx.Normal(lx.Cholesky())), p0, max_steps=100, throw=False)
    r = res(sol.value, None)
    rms = jnp.sqrt(jnp.sum(r * r) / jnp.maximum(jnp.sum(w), 1))
    return sol.value, rms


def estimate_board_pose(camera: AbstractCamera, image_points, object_points, *, mask=None) -> tuple[jaxlie.SE3, Float[Array, " v"]]:
    """Board poses T_camera_board of V views with a calibrated camera (pinhole or omni).

    Args:
        camera: a :class:`jfusion.PinholeCamera` or :class:`jfusion.OmniCamera`.
        image_points: (V, N, 2) or (N, 2) pixels; object_points: (N, 3) board points (m), Z = 0.
        mask: (V, N) observed points.

    Returns:
        ``(T_camera_board (V,), rms_px (V,))``.
    """
    obj = np.asarray(check_array(object_points, "object_points", shape=(None, 3)), dtype=np.float64)
    uv = np.asarray(check_array(image_points, "image_points", shape=(..., obj.shape[0], 2)), dtype=np.float64)
    single = uv.ndim == 2
    uv = uv[None] if single else uv
    mask = np.ones(uv.shape[:2], bool) if mask is None else np.asarray(mask, bool).reshape(uv.shape[:2])
    dt = jnp.asarray(0.0).dtype
    f = jax.vmap(lambda u, m: _board_pose_core(camera, u, jnp.asarray(obj, dt), m.astype(dt)))
    p, rms = f(jnp.asarray(np.where(mask[..., None], uv, 0.0), dt), jnp.asarray(mask))
    T = jaxlie.SE3.from_rotation_and_translation(jaxlie.SO3.exp(p[:, :3]), p[:, 3:])
    return (jax.tree.map(lambda x: x[0], T), rms[0]) if single else (T, rms)


def board_planes(T_camera_board: jaxlie.SE3) -> tuple[Float[Array, "v 3"], Float[Array, " v"]]:
    """Unit normals n_i (camera frame, pointing away from the camera) and distances d_i > 0 (m) of
    the board planes n_iᵀ X = d_i; N_i = d_i n_i."""
    R = T_camera_board.rotation().as_matrix()
    n = R[..., :, 2]
    d = jnp.sum(n * T_camera_board.translation(), axis=-1)
    sgn = jnp.where(d < 0, -1.0, 1.0)
    return n * sgn[..., None], d * sgn


# ----------------------------------------------------------------------------------------------
# the extrinsic


def laser_camera_closed_form(normals, distances, points, mask) -> jaxlie.SE3:
    """Linear estimate of T_camera_laser from n_iᵀ (x r₁ + y r₂ + t) = d_i over all selected points.

    Args:
        normals: (V, 3); distances: (V,); points: (V, B, 3) laser points (z = 0); mask: (V, B).
    """
    n = jnp.asarray(normals)
    x, y = points[..., 0], points[..., 1]
    w = mask.astype(n.dtype)
    rows = jnp.concatenate([x[..., None] * n[:, None, :], y[..., None] * n[:, None, :], jnp.broadcast_to(n[:, None, :], x.shape + (3,))], axis=-1)
    rows = (rows * w[..., None]).reshape(-1, 9)
    rhs = (jnp.broadcast_to(distances[:, None], x.shape) * w).reshape(-1)
    sol = jnp.linalg.solve(rows.T @ rows + 1e-12 * jnp.eye(9, dtype=n.dtype), rows.T @ rhs)
    r1, r2, t = sol[0:3], sol[3:6], sol[6:9]
    R = jnp.stack([r1, r2, jnp.cross(r1, r2)], axis=1)
    u, _, vt = jnp.linalg.svd(R)
    u = u.at[:, 2].multiply(jnp.sign(jnp.linalg.det(u @ vt)))
    return jaxlie.SE3.from_rotation_and_translation(jaxlie.SO3.from_matrix(u @ vt), t)


FULL_PARAMS = ("rx", "ry", "rz", "tx", "ty", "tz")
"""Parameters of the full extrinsic: rotation vector (rad) and translation (m) of T_camera_laser."""
PLANAR_PARAMS = ("yaw", "x", "y")
"""Parameters of the planar mode: the laser's SE(2) pose in the level camera frame (rad, m, m)."""


def _plane_distances(R, t, n, d, pts, w):
    """w · (n_iᵀ (R P_L,ij + t) − d_i): (V, B) weighted signed distances to the board planes (m)."""
    Pc = pts @ R.T + t
    return (jnp.einsum("vbk,vk->vb", Pc, n) - d[:, None]) * w


def _plane_residuals(p, args, loss=None):
    n, d, pts, w = args
    return apply_loss(loss, _plane_distances(rodrigues(p[:3]), p[3:], n, d, pts, w))


def _planar_pose(q, R0, z0):
    """R = R₀ R_z(yaw), t = R₀ (x, y, z₀) for q = (yaw, x, y)."""
    c, s = jnp.cos(q[0]), jnp.sin(q[0])
    o, z = jnp.ones_like(c), jnp.zeros_like(c)
    Rz = jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])
    return R0 @ Rz, R0 @ jnp.stack([q[1], q[2], z0 * o])


def _planar_residuals(q, args, loss=None):
    R0, z0, n, d, pts, w = args
    R, t = _planar_pose(q, R0, z0)
    return apply_loss(loss, _plane_distances(R, t, n, d, pts, w))


@eqx.filter_jit
def _refine(residuals, p0, args, count, loss):
    """LM on ``residuals(p, args, loss)``; covariance σ² (JᵀJ)⁻¹ of p at the solution."""
    tol = 1e-12 if p0.dtype == jnp.float64 else 1e-7
    solver = optx.LevenbergMarquardt(tol, tol, linear_solver=lx.Normal(lx.Cholesky()))
    fn = lambda p, a: residuals(p, a, loss)  # noqa: E731
    sol = optx.least_squares(fn, solver, p0, args=args, max_steps=200, throw=False)
    p = sol.value
    J = jax.jacfwd(lambda q: fn(q, args).reshape(-1))(p)
    cov = dense_covariance(J, fn(p, args).reshape(-1), count)
    return p, cov, sol.stats["num_steps"], sol.result == optx.RESULTS.successful


def vertical_from_normals(normals) -> tuple[np.ndarray, float]:
    """The direction u ⟂ to all board normals (camera frame), and how far they are from ⟂ u.

    u is the right singular vector of the stacked normals (V, 3) with the smallest singular value,
    signed towards the camera's image-up side (u_y < 0, OpenCV camera frame).

    Returns:
        ``(u (3,), tilt_rms_deg)``, tilt_rms_deg = RMS of asin(|n_iᵀ u|) (0 for exactly vertical boards).
    """
    n = np.asarray(normals, dtype=np.float64)
    u = np.linalg.svd(n)[2][-1]
    u = -u if u[1] > 0 else u
    tilt = np.degrees(np.arcsin(np.clip(np.abs(n @ u), 0.0, 1.0)))
    return u, float(np.sqrt(np.mean(tilt**2)))


def level_frame(up) -> np.ndarray:
    """R₀ = [f l u] (camera frame columns): u up, f the camera's optical axis made ⟂ u (forward),
    l = u × f (left): the ground-plane frame of the planar mode (x forward, y left, z up)."""
    u = np.asarray(up, dtype=np.float64)
    u = u / np.linalg.norm(u)
    f = np.array([0.0, 0.0, 1.0]) - u[2] * u
    if np.linalg.norm(f) < 0.1:
        raise DegenerateError("laser-camera planar mode: the camera looks along the vertical; no forward direction")
    f /= np.linalg.norm(f)
    return np.stack([f, np.cross(u, f), u], axis=1)


def laser_camera_planar_closed_form(normals, distances, points, mask, R_camera_level, *, z0: float = 0.0) -> Float[Array, "3"]:
    """Linear estimate of the planar extrinsic q = (yaw, x, y) (rad, m, m) in the level frame R₀.

    With m_i = R₀ᵀ n_i and laser points (x, y, 0),
    c (m₁x + m₂y) + s (m₂x − m₁y) + m₁ t_x + m₂ t_y = d_i − m_i,z z₀ is linear in (c, s, t_x, t_y);
    yaw = atan2(s, c), then (t_x, t_y) are solved again with the yaw fixed.

    Args:
        normals: (V, 3); distances: (V,); points: (V, B, 3) laser points (z = 0); mask: (V, B)
            weights; R_camera_level: (3, 3) :func:`level_frame`; z0: laser height along u (m).
    """
    m = jnp.asarray(normals) @ jnp.asarray(R_camera_level, jnp.asarray(normals).dtype)
    a1, a2 = m[:, None, 0], m[:, None, 1]
    x, y = points[..., 0], points[..., 1]
    w = mask.astype(m.dtype)
    rhs = (distances[:, None] - m[:, None, 2] * z0) * w
    cols = [a1 * x + a2 * y, a2 * x - a1 * y, jnp.broadcast_to(a1, x.shape), jnp.broadcast_to(a2, x.shape)]
    A = (jnp.stack(cols, axis=-1) * w[..., None]).reshape(-1, 4)
    sol = jnp.linalg.solve(A.T @ A + 1e-12 * jnp.eye(4, dtype=m.dtype), A.T @ rhs.reshape(-1))
    yaw = jnp.arctan2(sol[1], sol[0])
    At = A[:, 2:]
    bt = rhs.reshape(-1) - A[:, :2] @ jnp.stack([jnp.cos(yaw), jnp.sin(yaw)])
    t = jnp.linalg.solve(At.T @ At + 1e-12 * jnp.eye(2, dtype=m.dtype), At.T @ bt)
    return jnp.concatenate([yaw[None], t])


def _segments(pts2, valid, *, sigma_fn, min_points: int):
    """Straight segments (index arrays) of one scan: runs of neighbouring returns split by
    iterative end-point fit."""
    idx = np.flatnonzero(valid)
    if idx.size == 0:
        return []
    p = pts2[idx]
    r = np.linalg.norm(p, axis=1)
    gap = np.linalg.norm(np.diff(p, axis=0), axis=1)
    thr = 0.08 + 0.05 * r[1:]
    cuts = np.flatnonzero((gap > thr) | (np.diff(idx) > 3)) + 1
    out = []
    stack = [s for s in np.split(np.arange(idx.size), cuts) if s.size >= min_points]
    while stack:
        s = stack.pop()
        a, b = p[s[0]], p[s[-1]]
        dvec = b - a
        L = np.linalg.norm(dvec)
        if L < 1e-9:
            continue
        dist = np.abs((p[s, 0] - a[0]) * dvec[1] - (p[s, 1] - a[1]) * dvec[0]) / L
        k = int(np.argmax(dist))
        if dist[k] > 4.0 * sigma_fn(r[s[k]]) and 0 < k < s.size - 1:
            for part in (s[: k + 1], s[k:]):
                if part.size >= min_points:
                    stack.append(part)
        else:
            out.append(idx[s])
    return out


def _scan_order(pts2, valid) -> np.ndarray:
    """Beam order of one scan as a permutation (B,): the identity, except for a full 360° scan whose
    last and first returns are neighbours; that one is rotated to start after its widest gap
    between consecutive returns (so that no object straddles the ends of the beam order), with any
    invalid tail (padding) kept at the end."""
    B = valid.shape[0]
    idx = np.flatnonzero(valid)
    if idx.size < 3:
        return np.arange(B)
    ang = np.arctan2(pts2[idx, 1], pts2[idx, 0])
    wrap = lambda a: (a + np.pi) % (2 * np.pi) - np.pi  # noqa: E731
    step = float(np.median(wrap(np.diff(ang)) / np.diff(idx)))
    closing = float(wrap(ang[0] - ang[-1])) / step if step != 0 else -1.0  # beams from the last return to the first
    if abs(step) * (idx[-1] - idx[0]) < 1.8 * np.pi or not 0 < closing < 4.5:
        return np.arange(B)
    nxt = np.roll(idx, -1)
    start = int(nxt[int(np.argmax(np.linalg.norm(pts2[nxt] - pts2[idx], axis=1)))])
    body = np.arange(idx[-1] + 1)
    return np.concatenate([body[start:], body[:start], np.arange(idx[-1] + 1, B)])


def _horizontal_axis(R_board, up) -> np.ndarray:
    """(2,) unit direction, in board (X, Y) coordinates, of the board's horizontal line n × u."""
    a = R_board.T @ np.cross(R_board[:, 2], up)
    return a[:2] / max(float(np.linalg.norm(a[:2])), 1e-12)


def select_board_points(
    points,
    valid,
    T_camera_board,
    board_outline,
    *,
    T_camera_laser=None,
    up=None,
    profile: SensorProfile = URG_04LX,
    min_points: int = 5,
    max_baseline: float = 0.5,
    k_sigma: float = 3.0,
) -> tuple[np.ndarray, list[str | None]]:
    """Select, per view, the laser returns that lie on the board (host side).

    Without ``T_camera_laser``: the straight scan segment whose length fits the board (15–115 % of
    its diagonal; planar mode: 50–115 % of its horizontal width) and whose range best matches the
    board's distance from the camera (within ``max_baseline``). With it: the returns within ``k_sigma`` σ(r) (plus 1 cm for the board pose) of the board plane and inside the
    board outline grown by 5 cm, longest contiguous run. A full 360° scan is treated as circular
    (a run may cross the ends of the beam order).

    Args:
        points: (V, B, 3) laser points; valid: (V, B).
        T_camera_board: (V,) board poses; board_outline: (4, 2) board rectangle corners (m).
        up: (3,) the vertical in the camera frame for the planar mode: the height at which the scan
            crosses the board is then unknown, so the segment length is compared with the board's
            horizontal width and the outline is tested along the board's horizontal direction only.

    Returns:
        ``(on_board (V, B) bool, reasons)``: reasons[v] is ``None`` for a usable view, else why it was
        rejected.
    """
    pts = np.asarray(points, dtype=np.float64)
    valid = np.asarray(valid, bool)
    V, B = valid.shape
    outline = np.asarray(board_outline, dtype=np.float64)
    lo, hi = outline.min(axis=0), outline.max(axis=0)
    diag = float(np.linalg.norm(hi - lo))
    sig = lambda r: np.maximum(np.asarray(profile.noise_std(r)), 0.005)  # noqa: E731
    Rb = np.asarray(T_camera_board.rotation().as_matrix())
    tb = np.asarray(T_camera_board.translation())
    centre_b = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.0])
    on = np.zeros((V, B), bool)
    reasons: list[str | None] = []
    for v in range(V):
        order = _scan_order(pts[v, :, :2], valid[v])
        pv, ok_v = pts[v, order], valid[v, order]
        if up is not None:
            a = _horizontal_axis(Rb[v], np.asarray(up, dtype=np.float64))
            s_lo, s_hi = float(np.min(outline @ a)), float(np.max(outline @ a))
        if T_camera_laser is None:
            # a vertical board is cut along its whole horizontal width (half of it for a board turned in its plane)
            size, shortest = (diag, 0.15) if up is None else (s_hi - s_lo, 0.5)
            segs = _segments(pv[:, :2], ok_v, sigma_fn=sig, min_points=min_points)
            dist_cam = float(np.linalg.norm(Rb[v] @ centre_b + tb[v]))
            best, best_err = None, np.inf
            for s in segs:
                q = pv[s, :2]
                length = float(np.linalg.norm(q[-1] - q[0]))
                if length > 1.15 * size or length < shortest * size:
                    continue
                err = abs(float(np.linalg.norm(q.mean(axis=0))) - dist_cam)
                if err < best_err and err <= max_baseline:
                    best, best_err = s, err
            if best is None:
                reasons.append(
                    f"no scan segment of board size within {max_baseline} m of the board's distance "
                    "(the board outline should cover the surface the scan hits)"
                )
                continue
            on[v, order[best]] = True
        else:
            Tb = jaxlie.SE3(np.asarray(T_camera_board.wxyz_xyz)[v])
            T_bl = Tb.inverse() @ T_camera_laser
            q = np.asarray(T_bl.apply(jnp.asarray(pv)))
            r = np.linalg.norm(pv[:, :2], axis=1)
            ok = ok_v & (np.abs(q[:, 2]) < k_sigma * sig(r) + 0.01)
            if up is None:
                ok &= np.all((q[:, :2] >= lo - 0.05) & (q[:, :2] <= hi + 0.05), axis=1)
            else:
                ok &= (q[:, :2] @ a >= s_lo - 0.05) & (q[:, :2] @ a <= s_hi + 0.05)
            # longest contiguous run (beams may skip invalid readings)
            idx = np.flatnonzero(ok)
            if idx.size < min_points:
                reasons.append(f"only {idx.size} laser returns on the board plane (need {min_points})")
                continue
            runs = np.split(idx, np.flatnonzero(np.diff(idx) > 3) + 1)
            run = max(runs, key=len)
            if run.size < min_points:
                reasons.append(f"only {run.size} contiguous laser returns on the board (need {min_points})")
                continue
            on[v, order[run]] = True
        reasons.append(None)
    return on, reasons


class LaserCameraCalibration(eqx.Module):
    """Result of :func:`calibrate_laser_camera`.

    Attributes:
        T_camera_laser: the extrinsic, p_camera = T_camera_laser @ p_laser.
        params: the estimated parameters, named by ``parameter_names``: full mode
            (rotation vector (rad), translation (m)) of T_camera_laser; planar mode (yaw (rad), x, y
            (m)) of the laser in the level camera frame (:func:`level_frame`).
        covariance: (P, P) covariance of ``params``, σ² (JᵀJ)⁻¹ at the solution (P = 6 or 3).
        plane_rms_m: RMS point-to-board-plane distance (m) over the used points.
        view_rms_m: (V,) per-view RMS (NaN for rejected views).
        on_board: (V, B) the laser returns used.
        views_used: (V,) bool.
        num_steps: LM steps; converged: solver status.
        mode: ``"full"`` or ``"planar"`` (the one solved, also under ``mode="auto"``).
        parameter_names: names of ``params`` (:data:`FULL_PARAMS` or :data:`PLANAR_PARAMS`).
        fixed: (name, value, reason) of every parameter not estimated (planar mode: roll and
            pitch of the scan plane against the vertical, and its height z along the vertical).
        rejected: (name, reason) of the views not used.
    """

    T_camera_laser: jaxlie.SE3
    params: Float[Array, " p"]
    covariance: Float[Array, "p p"]
    plane_rms_m: Float[Array, ""]
    view_rms_m: Float[Array, " v"]
    on_board: Bool[Array, "v b"]
    views_used: Bool[Array, " v"]
    num_steps: Int[Array, ""]
    converged: Bool[Array, ""]
    mode: str = eqx.field(static=True)
    parameter_names: tuple = eqx.field(static=True)
    fixed: tuple = eqx.field(static=True)
    rejected: tuple = eqx.field(static=True, default=())

    @property
    def stddev(self) -> Float[Array, " p"]:
        """1-sigma uncertainty of :attr:`params`."""
        return jnp.sqrt(jnp.diagonal(self.covariance))


_MAX_PLANAR_TILT_DEG = 5.0


def calibrate_laser_camera(
    T_camera_board: jaxlie.SE3,
    laser_points,
    laser_valid=None,
    *,
    board_outline,
    on_board=None,
    init: jaxlie.SE3 | None = None,
    profile: SensorProfile = URG_04LX,
    loss: AbstractLoss | None = None,
    names=None,
    iterations: int = 3,
    min_views: int = 5,
    mode: str = "full",
    vertical_offset: float = 0.0,
) -> LaserCameraCalibration:
    """Estimate T_camera_laser from board poses and laser scans of the boards (the plane constraint).

    Args:
        T_camera_board: (V,) board poses in the camera frame (e.g. :func:`estimate_board_pose`).
        laser_points: (V, B, 2|3) laser-frame points of each scan (m); laser_valid: (V, B) mask.
        board_outline: (4, 2) board rectangle (m, board frame), e.g. ``Board.outline(margin)``;
            it should cover the surface the scan hits (e.g. a white border around the pattern).
        on_board: (V, B) the returns on the board, when known; by default they are selected
            automatically (:func:`select_board_points`).
        init: an initial extrinsic for the selection (default: closed form from the automatic
            first selection).
        profile: the laser's noise model (for the selection thresholds).
        loss: robust loss on the plane distances (m).
        names: view names for the rejection report.
        iterations: select–solve rounds.
        min_views: fewest usable views.
        mode: ``"full"`` (6 DoF), ``"planar"`` (vertical boards and a horizontal scan plane: yaw,
            x, y only; see the module docstring) or ``"auto"`` (planar exactly when the board
            normals leave the full problem degenerate and their common perpendicular is within 30°
            of the camera's −y, i.e. vertical boards seen by an upright camera; ``result.mode``
            tells which).
        vertical_offset: planar mode: the height z₀ (m) of the laser origin above the camera
            centre along the vertical, which the data cannot determine (default 0); reported in
            ``result.fixed``.

    Returns:
        a :class:`LaserCameraCalibration`; ``rejected`` lists (name, reason) of the views not used.

    Raises:
        DegenerateError: fewer than ``min_views`` usable views, or (full mode) board normals that do
            not constrain all six degrees of freedom (e.g. every board vertical: use ``mode="planar"``).
        InputError: planar mode with boards that are not all vertical (normals more than 5° RMS
            from one plane).
    """
    if mode not in ("full", "planar", "auto"):
        raise InputError(f"mode: expected 'full', 'planar' or 'auto', got {mode!r}")
    pts = np.asarray(check_array(laser_points, "laser_points", shape=(None, None, None)), dtype=np.float64)
    if pts.shape[-1] == 2:
        pts = np.concatenate([pts, np.zeros(pts.shape[:-1] + (1,))], axis=-1)
    if pts.shape[-1] != 3:
        raise InputError(f"laser_points: expected (V, B, 2) or (V, B, 3), got {pts.shape}")
    V = pts.shape[0]
    valid = np.ones(pts.shape[:2], bool) if laser_valid is None else np.asarray(check_array(laser_valid, "laser_valid", shape=pts.shape[:2], dtype="bool"))
    if T_camera_board.wxyz_xyz.shape != (V, 7):
        raise InputError(f"T_camera_board: expected {V} poses (one per scan), got shape {T_camera_board.wxyz_xyz.shape[:-1]}")
    names = [f"view{i}" for i in range(V)] if names is None else [str(n) for n in names]
    dt = jnp.asarray(0.0).dtype
    n, d = board_planes(T_camera_board)
    n, d = jnp.asarray(n, dt), jnp.asarray(d, dt)
    pj = jnp.asarray(pts, dt)
    z0 = float(vertical_offset)

    def usable(reasons):
        return np.array([r is None for r in reasons])

    def vertical(use):
        u, tilt = vertical_from_normals(np.asarray(n)[use])
        if tilt > _MAX_PLANAR_TILT_DEG:
            raise InputError(
                f"laser-camera planar mode: the board normals are {tilt:.1f}° RMS from one plane, so the boards "
                "are not all vertical; use mode='full' (tilted boards observe all six degrees of freedom)"
            )
        return u, tilt

    up = None
    if mode == "planar":
        up = vertical(np.ones(V, bool))[0]
    if on_board is not None:
        sel = np.asarray(check_array(on_board, "on_board", shape=pts.shape[:2], dtype="bool")) & valid
        reasons = [None if sel[v].sum() >= 3 else "fewer than 3 laser returns marked on the board" for v in range(V)]
        rounds = 1
    else:
        sel, reasons = select_board_points(pts, valid, T_camera_board, board_outline, T_camera_laser=init, up=up, profile=profile)
        rounds = max(1, int(iterations))
    T = init
    for it in range(rounds):
        use = usable(reasons)
        if use.sum() < min_views:
            bad = "; ".join(f"{names[v]}: {reasons[v]}" for v in range(V) if reasons[v])
            raise DegenerateError(f"laser-camera: {int(use.sum())} usable views, need {min_views} ({bad})")
        sv = np.linalg.svd(np.asarray(n)[use], compute_uv=False)
        if mode != "planar" and sv[-1] < 0.05 * sv[0]:
            if mode == "full":
                raise DegenerateError(
                    "laser-camera: the board normals span less than three directions (e.g. all boards vertical), "
                    "so part of the extrinsic is unobservable; tilt the board about different axes, or, for vertical "
                    "boards and a horizontal scan plane, use the planar mode (mode='planar', CLI --planar): yaw and "
                    "horizontal translation only"
                )
            u_auto = vertical_from_normals(np.asarray(n)[use])[0]
            if -u_auto[1] < np.cos(np.radians(30.0)):
                raise DegenerateError(
                    "laser-camera: the board normals span less than three directions, and their common "
                    f"perpendicular {np.round(u_auto, 3).tolist()} is not the vertical of an upright camera, so the "
                    "planar mode does not apply either; tilt the board about different axes"
                )
            mode = "planar"
        # weights 1/σ(r): the range noise grows with range (maximum likelihood under the profile's model)
        rng = np.linalg.norm(pts[..., :2], axis=-1)
        w = jnp.asarray((sel & use[:, None]) / np.maximum(np.asarray(profile.noise_std(rng)), 1e-3), dt)
        count = jnp.asarray(int((sel & use[:, None]).sum()))
        if mode == "planar":
            up, tilt = vertical(use)
            R0 = jnp.asarray(level_frame(up), dt)
            if T is None:
                q = laser_camera_planar_closed_form(n, d, pj, w, R0, z0=z0)
            else:
                Rl = R0.T @ T.rotation().as_matrix()
                q = jnp.concatenate([jnp.arctan2(Rl[1, 0], Rl[0, 0])[None], (R0.T @ T.translation())[:2]])
            args = (R0, jnp.asarray(z0, dt), n, d, pj, w)
            p, cov, steps, conv = _refine(_planar_residuals, q, args, count, loss)
            R, t = _planar_pose(p, R0, jnp.asarray(z0, dt))
            T = jaxlie.SE3.from_rotation_and_translation(jaxlie.SO3.from_matrix(R), t)
        else:
            if it == 0 and init is None:
                T = laser_camera_closed_form(n, d, pj, w)
            p0 = jnp.concatenate([T.rotation().log(), T.translation()])
            p, cov, steps, conv = _refine(_plane_residuals, p0, (n, d, pj, w), count, loss)
            T = jaxlie.SE3.from_rotation_and_translation(jaxlie.SO3.exp(p[:3]), p[3:])
        if on_board is None and it < rounds - 1:
            sel, reasons = select_board_points(pts, valid, T_camera_board, board_outline, T_camera_laser=T, up=up, profile=profile)
    use = usable(reasons)
    w = np.asarray(sel & use[:, None])
    R, t = T.rotation().as_matrix(), T.translation()
    r = np.asarray(_plane_distances(R, t, n, d, pj, jnp.asarray(w, dt)))
    cnt = w.sum(axis=1)
    view_rms = np.where(cnt > 0, np.sqrt((r**2 * w).sum(axis=1) / np.maximum(cnt, 1)), np.nan)
    rms = float(np.sqrt((r**2 * w).sum() / max(w.sum(), 1)))
    rejected = tuple((names[v], reasons[v]) for v in range(V) if reasons[v])
    if mode == "planar":
        why = f"scan plane taken ⟂ to the vertical of the board normals (they are {tilt:.2f}° RMS from horizontal); unobservable"
        fixed = (("roll", 0.0, why), ("pitch", 0.0, why), ("z", z0, "height along the vertical: unobservable with vertical boards; from vertical_offset"))
    else:
        fixed = ()
    return LaserCameraCalibration(
        T_camera_laser=T,
        params=p,
        covariance=cov,
        plane_rms_m=jnp.asarray(rms, dt),
        view_rms_m=jnp.asarray(view_rms, dt),
        on_board=jnp.asarray(w),
        views_used=jnp.asarray(use),
        num_steps=steps,
        converged=conv,
        mode=mode,
        parameter_names=PLANAR_PARAMS if mode == "planar" else FULL_PARAMS,
        fixed=fixed,
        rejected=rejected,
    )
