"""Pinhole intrinsics and OpenCV distortion from views of a planar target.

Pipeline (``calibrate_pinhole``):

1. **Closed-form initialisation** (Zhang 2000): per view, the homography H_v between the board plane
   (X, Y) and the image by the normalised DLT; each gives two linear constraints on the image of
   the absolute conic B = K⁻ᵀK⁻¹ (zero skew), h₁ᵀBh₂ = 0 and h₁ᵀBh₁ = h₂ᵀBh₂; K from B, then the
   board poses from [r₁ r₂ t] = λ K⁻¹ H_v (rotation made orthonormal by SVD). Where Zhang's
   principal point is implausible (few or weakly tilted views), the principal point is fixed at the
   image centre and only fx, fy are solved for (OpenCV's ``initIntrinsicParams2D``). Distortion
   starts at zero.
2. **Refinement** of all of θ = (fx, fy, cx, cy, k1, k2, p1, p2, k3) and every board pose (rotation
   vector, translation) as *one* least-squares problem over the reprojection errors

       r_vj = π(θ, R_v X_j + t_v) − u_vj,

   with an optimistix solver. By default (no robust loss) that is :class:`ArrowLevenbergMarquardt`
   on the closed-form normal equations (``_batched``: hand-derived Jacobians, the blocks
   U = Σ J_θᵀJ_θ, W_v = J_θᵀJ_p,v, V_v = J_p,vᵀJ_p,v from one 16 × 16 Gram product per view, a
   9 × 9 Schur-complement step, small solves as array operations), which stays cheap under
   ``vmap``; with a loss, or for any other solver passed in, ``optimistix.LevenbergMarquardt``
   (:func:`default_solver`) on autodiff Jacobians with :class:`SchurLeastSquares`, whose arrow
   structure [J_θ | blockdiag(J_p,v)] costs 9 + 6 forward Jacobian–vector products and a 9×9
   Schur-complement solve per step instead of a dense (9 + 6V)² one.
3. **Covariance** of θ and of the poses from the Gauss–Newton normal matrix at the solution scaled by
   the residual variance (``_covariance``).

Internally θ is scaled (focal lengths and principal point divided by s = max(width, height)) and
board coordinates divided by the board's extent L, so all unknowns are O(1) and the same code runs
in float32.

Based on: Z. Zhang, "A Flexible New Technique for Camera Calibration", IEEE TPAMI 22(11), 2000;
OpenCV ``calibrateCamera`` (camera model and the RMS definition
sqrt(Σ_vj |r_vj|² / Σ_v N_v)); Triggs et al. 2000 (reduced camera system).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from ..cameras import PinholeCamera
from ..errors import DegenerateError, InputError, ShapeError, check_array
from ._batched import ArrowLevenbergMarquardt, PinholeNormalEquations, arrow_covariance, pinhole_point_residuals
from ._covariance import SchurLeastSquares, arrow_residuals, normal_blocks, residual_variance, schur_covariance
from ..losses import AbstractLoss, apply_loss

__all__ = [
    "PinholeCalibration",
    "calibrate_pinhole",
    "calibrate_pinhole_batch",
    "zhang_init",
    "pinhole_residuals",
    "default_solver",
    "rodrigues",
    "project_opencv",
    "homography_dlt",
    "PINHOLE_PARAMS",
]

PINHOLE_PARAMS = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
"""Order of the intrinsic parameters in :attr:`PinholeCalibration.covariance`."""


def default_solver(dtype) -> optx.LevenbergMarquardt:
    """``optx.LevenbergMarquardt`` with the Schur-complement linear solver on autodiff Jacobians (the
    pinhole refinement with a robust loss; the omnidirectional and joint calibrations); tolerances
    1e-7 (float64) or 1e-5 (float32)
    (relative and absolute, on the parameters and residuals: well below the noise of any detector)."""
    tol = 1e-7 if jnp.dtype(dtype) == jnp.float64 else 1e-5
    return optx.LevenbergMarquardt(rtol=tol, atol=tol, linear_solver=SchurLeastSquares())


# ----------------------------------------------------------------------------------------------
# closed-form initialisation


def _normaliser(p, w):
    """Similarity T (3×3) moving the weighted centroid of 2D points to 0 and their RMS radius to √2."""
    sw = jnp.maximum(jnp.sum(w), 1.0)
    c = jnp.sum(p * w[:, None], axis=0) / sw
    d = jnp.sqrt(jnp.sum(jnp.sum((p - c) ** 2, axis=1) * w) / sw)
    s = jnp.sqrt(2.0) / jnp.where(d > 0, d, 1.0)
    z = jnp.zeros_like(s)
    o = jnp.ones_like(s)
    return jnp.stack([jnp.stack([s, z, -s * c[0]]), jnp.stack([z, s, -s * c[1]]), jnp.stack([z, z, o])])


def _apply_h(T, p):
    q = p @ T[:2, :2].T + T[:2, 2]
    return q


def homography_dlt(src: Float[Array, "n 2"], dst: Float[Array, "n 2"], w: Float[Array, " n"]) -> Float[Array, "3 3"]:
    """Homography H with dst ~ H src by the normalised DLT (Hartley), weights ``w`` (0 = unused point).

    The null vector of the stacked constraint matrix A (2n × 9) is the eigenvector of AᵀA with the
    smallest eigenvalue; H is returned with unit Frobenius norm.
    """
    Ts, Td = _normaliser(src, w), _normaliser(dst, w)
    s, d = _apply_h(Ts, src), _apply_h(Td, dst)
    o = jnp.ones_like(s[:, 0])
    z = jnp.zeros_like(o)
    X, Y, u, v = s[:, 0], s[:, 1], d[:, 0], d[:, 1]
    r1 = jnp.stack([X, Y, o, z, z, z, -u * X, -u * Y, -u], axis=1)
    r2 = jnp.stack([z, z, z, X, Y, o, -v * X, -v * Y, -v], axis=1)
    A = jnp.concatenate([r1 * w[:, None], r2 * w[:, None]], axis=0)
    _, vecs = jnp.linalg.eigh(A.T @ A)
    Hn = vecs[:, 0].reshape(3, 3)
    H = jnp.linalg.solve(Td, Hn @ Ts)
    return H / jnp.linalg.norm(H)


def _vij(hi, hj):
    return jnp.stack(
        [hi[0] * hj[0], hi[1] * hj[1], hi[0] * hj[2] + hi[2] * hj[0], hi[1] * hj[2] + hi[2] * hj[1], hi[2] * hj[2]]
    )


def _unit_rows(A):
    n = jnp.linalg.norm(A, axis=-1, keepdims=True)
    return A / jnp.where(n > 0, n, 1.0)


def _rotation_from_columns(r1, r2):
    R = jnp.stack([r1, r2, jnp.cross(r1, r2)], axis=1)
    u, _, vt = jnp.linalg.svd(R)
    dfix = jnp.sign(jnp.linalg.det(u @ vt))
    u = u.at[:, 2].multiply(dfix)
    return u @ vt


def zhang_init(
    obj: Float[Array, "n 2"], img: Float[Array, "v n 2"], mask: Bool[Array, "v n"], *, width: int, height: int
) -> tuple[Float[Array, "4"], Float[Array, "v 6"], Bool[Array, ""]]:
    """Closed-form intrinsics and poses (Zhang 2000, zero skew), in the normalised units of this module.

    Args:
        obj: board points (X, Y) divided by the board extent L.
        img: pixels (x, y) per view; mask: which points are observed.
        width, height: image size (px).

    Returns:
        ``(k, poses, used_zhang)``: k = (fx, fy, cx, cy)/s with s = max(width, height); poses (V, 6)
        = (rotation vector, t/L) of the board in the camera; ``used_zhang`` is False where the
        centred-principal-point fallback was taken.
    """
    s = float(max(width, height))
    dt = obj.dtype
    N = jnp.array([[1 / s, 0, -width / (2 * s)], [0, 1 / s, -height / (2 * s)], [0, 0, 1]], dtype=dt)
    w = mask.astype(dt)
    Hs = jax.vmap(lambda u, ww: N @ homography_dlt(obj, u, ww))(img, w)  # (V, 3, 3), normalised pixels
    vw = (jnp.sum(w, axis=1) >= 4).astype(dt)
    h1, h2 = Hs[:, :, 0], Hs[:, :, 1]
    rows = jnp.concatenate(
        [_unit_rows(jax.vmap(_vij)(h1, h2)), _unit_rows(jax.vmap(_vij)(h1, h1) - jax.vmap(_vij)(h2, h2))], axis=0
    ) * jnp.concatenate([vw, vw])[:, None]
    _, vecs = jnp.linalg.eigh(rows.T @ rows)
    b = vecs[:, 0]
    b = jnp.where(b[0] < 0, -b, b)
    B11, B22, B13, B23, B33 = b[0], b[1], b[2], b[3], b[4]
    ok = (B11 > 0) & (B22 > 0)
    B11s = jnp.where(ok, B11, 1.0)
    B22s = jnp.where(ok, B22, 1.0)
    cx0 = -B13 / B11s
    cy0 = -B23 / B22s
    lam = B33 - B13**2 / B11s - B23**2 / B22s
    ok = ok & (lam > 0)
    lams = jnp.where(ok, lam, 1.0)
    fx0 = jnp.sqrt(lams / B11s)
    fy0 = jnp.sqrt(lams / B22s)
    ok = ok & (jnp.abs(cx0) < 0.2) & (jnp.abs(cy0) < 0.2) & (fx0 > 0.05) & (fy0 > 0.05) & (fx0 < 50) & (fy0 < 50)
    ok = ok & (jnp.abs(jnp.log(fx0 / fy0)) < 0.5)
    # fallback: principal point at the centre, a = 1/fx², b = 1/fy² by linear least squares
    A2 = jnp.concatenate(
        [
            jnp.stack([h1[:, 0] * h2[:, 0], h1[:, 1] * h2[:, 1], h1[:, 2] * h2[:, 2]], axis=1),
            jnp.stack([h1[:, 0] ** 2 - h2[:, 0] ** 2, h1[:, 1] ** 2 - h2[:, 1] ** 2, h1[:, 2] ** 2 - h2[:, 2] ** 2], axis=1),
        ],
        axis=0,
    )
    A2 = _unit_rows(A2) * jnp.concatenate([vw, vw])[:, None]
    M = A2[:, :2].T @ A2[:, :2] + 1e-12 * jnp.eye(2, dtype=dt)
    ab = jnp.linalg.solve(M, -A2[:, :2].T @ A2[:, 2])
    a_ok = ab > 0
    fc = jnp.where(a_ok, 1.0 / jnp.sqrt(jnp.where(a_ok, ab, 1.0)), 1.0)
    fxc = jnp.where(a_ok[0], fc[0], jnp.where(a_ok[1], fc[1], 1.0))
    fyc = jnp.where(a_ok[1], fc[1], fxc)
    fx = jnp.where(ok, fx0, fxc)
    fy = jnp.where(ok, fy0, fyc)
    cx = jnp.where(ok, cx0, 0.0)
    cy = jnp.where(ok, cy0, 0.0)
    Kn = jnp.stack([jnp.stack([fx, 0 * fx, cx]), jnp.stack([0 * fx, fy, cy]), jnp.array([0, 0, 1], dt)])
    Kinv = jnp.linalg.inv(Kn)

    def pose(H):
        A = Kinv @ H
        lam_ = 2.0 / (jnp.linalg.norm(A[:, 0]) + jnp.linalg.norm(A[:, 1]))
        lam_ = jnp.where(A[2, 2] * lam_ < 0, -lam_, lam_)
        R = _rotation_from_columns(lam_ * A[:, 0], lam_ * A[:, 1])
        rvec = jaxlie.SO3.from_matrix(R).log()
        return jnp.concatenate([rvec, lam_ * A[:, 2]])

    poses = jax.vmap(pose)(Hs)
    # back to pixel units: K_pix = N⁻¹ K_n, i.e. f_pix = s f_n and c_pix = s c_n + size/2
    k = jnp.stack([fx, fy, cx + width / (2 * s), cy + height / (2 * s)])
    return k, poses, ok


# ----------------------------------------------------------------------------------------------
# residuals and the solve


def rodrigues(w: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """Rotation matrix exp([w]×) = I + (sin θ/θ) [w]× + ((1 − cos θ)/θ²) [w]×², θ = |w|, with Taylor
    branches at θ → 0 (double-``where``: finite value and gradient at w = 0)."""
    th2 = w @ w
    small = th2 < 1e-8
    th2s = jnp.where(small, 1.0, th2)
    t = jnp.sqrt(th2s)
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(t) / t)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(t)) / th2s)
    z = jnp.zeros_like(w[0])
    K = jnp.stack([jnp.stack([z, -w[2], w[1]]), jnp.stack([w[2], z, -w[0]]), jnp.stack([-w[1], w[0], z])])
    return jnp.eye(3, dtype=w.dtype) + a * K + b * (K @ K)


def project_opencv(k: Float[Array, "9"], P: Float[Array, "n 3"]) -> Float[Array, "n 2"]:
    """OpenCV projection of camera-frame points with k = (fx, fy, cx, cy, k1, k2, p1, p2, k3) (the model
    of :class:`jfusion.PinholeCamera`; points with Z ≤ 0 are divided by a safe 1e-6)."""
    z = P[:, 2]
    zs = jnp.where(z > 1e-6, z, 1e-6)
    x = P[:, 0] / zs
    y = P[:, 1] / zs
    k1, k2, p1, p2, k3 = k[4], k[5], k[6], k[7], k[8]
    r2 = x * x + y * y
    rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * rad + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * rad + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return jnp.stack([k[0] * xd + k[2], k[1] * yd + k[3]], axis=1)


def _make_view_fn(scale: float, loss):
    sc = np.array([scale, scale, scale, scale, 1.0, 1.0, 1.0, 1.0, 1.0])

    def view(theta, pose, obj3, data):
        uv, m = data
        P = obj3 @ rodrigues(pose[:3]).T + pose[3:]
        e = (project_opencv(theta * sc.astype(np.dtype(theta.dtype)), P) - uv) * m[:, None].astype(uv.dtype)
        return apply_loss(loss, e, axis=-1).reshape(-1)

    return view


def pinhole_residuals(y, args, *, width: int, height: int, loss: AbstractLoss | None = None):
    """Reprojection residuals (V, 2N) in pixels for unknowns ``y = (theta (9,), poses (V, 6))``.

    ``theta`` = (fx/s, fy/s, cx/s, cy/s, k1, k2, p1, p2, k3), s = max(width, height); a pose is the
    rotation vector and the translation divided by the board extent; ``args = (obj3 (N, 3) board
    points / L, img (V, N, 2), mask (V, N))``. Masked points give zero residuals. The Jacobian–vector
    products use per-view Jacobian blocks (:func:`arrow_residuals`).
    """
    theta, poses = y
    obj3, img, mask = args
    res = arrow_residuals(_make_view_fn(float(max(width, height)), loss))
    return res(theta, poses, obj3, (img, mask))


class PinholeCalibration(eqx.Module):
    """Result of :func:`calibrate_pinhole` (batched over a leading axis for ``calibrate_pinhole_batch``).

    Attributes:
        camera: the calibrated :class:`jfusion.PinholeCamera`.
        T_camera_board: (V,) SE(3) board poses in the camera frame (board frame: X, Y on the target,
            metres, Z = 0 on it).
        covariance: (9, 9) covariance of (fx, fy, cx, cy, k1, k2, p1, p2, k3) (px², unitless).
        pose_covariance: (V, 6, 6) covariance of each board pose (rotation vector rad, translation m).
        rms_px: RMS reprojection error sqrt(Σ|r|² / #points) (OpenCV's definition).
        view_rms_px: (V,) RMS reprojection error per view.
        sigma_px: residual standard deviation per coordinate, sqrt(Σr² / (2·#points − #params)).
        num_steps: LM steps taken.
        converged: whether the solver met its tolerances within ``max_steps``.
        used_zhang: whether Zhang's principal point was used by the initialisation (else the image
            centre).
    """

    camera: PinholeCamera
    T_camera_board: jaxlie.SE3
    covariance: Float[Array, "9 9"]
    pose_covariance: Float[Array, "v 6 6"]
    rms_px: Float[Array, ""]
    view_rms_px: Float[Array, " v"]
    sigma_px: Float[Array, ""]
    num_steps: Int[Array, ""]
    converged: Bool[Array, ""]
    used_zhang: Bool[Array, ""]

    @property
    def params(self) -> Float[Array, "9"]:
        """(fx, fy, cx, cy, k1, k2, p1, p2, k3)."""
        c = self.camera
        return jnp.concatenate([jnp.stack([c.fx, c.fy, c.cx, c.cy], axis=-1), c.dist], axis=-1)

    @property
    def stddev(self) -> Float[Array, "9"]:
        """1-sigma uncertainty of :attr:`params`."""
        return jnp.sqrt(jnp.diagonal(self.covariance, axis1=-2, axis2=-1))


def _closed_form_solver(dtype, *, width: int, height: int) -> ArrowLevenbergMarquardt:
    """The default refinement without a robust loss: :class:`ArrowLevenbergMarquardt` on the
    closed-form normal equations, tolerances 1e-7 (float64) or 1e-5 (float32)."""
    tol = 1e-7 if jnp.dtype(dtype) == jnp.float64 else 1e-5
    return ArrowLevenbergMarquardt(rtol=tol, atol=tol, normal_equations=PinholeNormalEquations(float(max(width, height))))


def _summary(r2_view, npts, sigma2, cov):
    rms = jnp.sqrt(jnp.sum(r2_view) / jnp.maximum(jnp.sum(npts), 1))
    view_rms = jnp.sqrt(r2_view / jnp.maximum(npts, 1))
    return dict(cov_t=cov[0], cov_p=cov[1], rms=rms, view_rms=view_rms, sigma=jnp.sqrt(sigma2))


def _core(obj3, img, mask, *, width, height, loss, solver, max_steps):
    """Traceable calibration of one problem (vmappable). With an :class:`ArrowLevenbergMarquardt`
    solver the refinement and the covariance use the closed-form normal equations (no robust loss);
    any other optimistix solver runs on the autodiff residuals :func:`pinhole_residuals`."""
    dt = img.dtype
    k, poses0, used_zhang = zhang_init(obj3[:, :2], img, mask, width=width, height=height)
    theta0 = jnp.concatenate([k, jnp.zeros(5, dt)])
    args = (obj3, img, mask)
    npts = jnp.sum(mask, axis=1)
    n_par = 9 + 6 * jnp.sum(npts > 0)
    m = 2 * jnp.sum(npts)
    if isinstance(solver, ArrowLevenbergMarquardt):
        if loss is not None:
            raise InputError("calibrate_pinhole: ArrowLevenbergMarquardt solves plain least squares; pass loss=None")
        s = float(max(width, height))
        fn = lambda y, a: pinhole_point_residuals(y, a, scale=s)  # noqa: E731
        sol = optx.least_squares(fn, solver, (theta0, poses0), args=args, max_steps=max_steps, throw=False)
        sys = PinholeNormalEquations(s)(sol.value, args)
        s2 = jnp.sum(sys.view_sq) / jnp.maximum(m - n_par, 1)
        out = _summary(sys.view_sq, npts, s2, arrow_covariance(sys, s2))
    else:
        fn = lambda y, a: pinhole_residuals(y, a, width=width, height=height, loss=loss)  # noqa: E731
        sol = optx.least_squares(fn, solver, (theta0, poses0), args=args, max_steps=max_steps, throw=False)
        r_plain = pinhole_residuals(sol.value, args, width=width, height=height, loss=None)
        s2 = residual_variance(fn(sol.value, args), n_par, m)
        out = _summary(jnp.sum(r_plain**2, axis=1), npts, s2, schur_covariance(normal_blocks(fn, sol.value, args), s2))
    theta, poses = sol.value
    return dict(
        theta=theta,
        poses=poses,
        steps=sol.stats["num_steps"],
        converged=sol.result == optx.RESULTS.successful,
        used_zhang=used_zhang,
        **out,
    )


def _check_inputs(object_points, image_points, mask, image_size, batched: bool):
    obj = check_array(object_points, "object_points", shape=(None, None))
    obj = np.asarray(obj, dtype=np.float64)
    if obj.shape[1] == 2:
        obj = np.concatenate([obj, np.zeros((obj.shape[0], 1))], axis=1)
    if obj.shape[1] != 3:
        raise ShapeError(f"object_points: expected shape (N, 2) or (N, 3), got {obj.shape}")
    if np.ptp(obj[:, 2]) > 1e-9 * max(1.0, np.abs(obj).max()) or abs(obj[0, 2]) > 1e-12:
        raise InputError("object_points: a planar target with Z = 0 on the board is required")
    spec = (None, None, obj.shape[0], 2) if batched else (None, obj.shape[0], 2)
    img = check_array(image_points, "image_points", shape=spec)
    img = np.asarray(img, dtype=np.float64)
    if mask is None:
        mask = np.ones(img.shape[:-1], dtype=bool)
    mask = np.asarray(check_array(mask, "mask", shape=img.shape[:-1], dtype="bool"))
    if image_size is None or len(image_size) != 2 or min(image_size) <= 0:
        raise InputError(f"image_size: expected (width, height) in pixels, got {image_size!r}")
    width, height = int(image_size[0]), int(image_size[1])
    # degeneracy of the target and of the views, checked before any solve
    c = obj[:, :2] - obj[:, :2].mean(axis=0)
    sv = np.linalg.svd(c, compute_uv=False) if obj.shape[0] >= 2 else np.zeros(2)
    if obj.shape[0] < 4 or sv[1] <= 1e-9 * max(sv[0], 1e-300):
        raise DegenerateError(
            f"object_points: the {obj.shape[0]} board points are collinear (or fewer than 4); "
            "a planar target needs points spanning two directions (check --board)"
        )
    views = mask.reshape(-1, mask.shape[-1])
    imgs = img.reshape(-1, img.shape[-2], 2)
    for v in range(views.shape[0]):
        n = int(views[v].sum())
        if n == 0:
            continue
        p = imgs[v][views[v]]
        q = obj[views[v], :2]
        svq = np.linalg.svd(q - q.mean(0), compute_uv=False) if n >= 2 else np.zeros(2)
        svp = np.linalg.svd(p - p.mean(0), compute_uv=False) if n >= 2 else np.zeros(2)
        if n < 4 or svq[1] <= 1e-6 * svq[0] or svp[1] <= 1e-6 * max(svp[0], 1e-300):
            raise DegenerateError(
                f"image_points: view {v % mask.shape[-2]} has {n} observed points that are collinear or fewer "
                "than 4; drop the view or mask it out"
            )
    n_views = (mask.sum(axis=-1) > 0).sum(axis=-1)
    if np.min(n_views) < 3:
        raise DegenerateError(
            f"image_points: need at least 3 views of the target, got {int(np.min(n_views))}; "
            "take more views, tilted in different directions"
        )
    L = float(np.max(np.linalg.norm(obj - obj.mean(axis=0), axis=1)))
    return obj, img, mask, width, height, L


_REL_STD_MAX = 0.2


def _check_observable(theta, cov_t):
    """Host-side check of the solution: intrinsics must be finite and the focal lengths observable."""
    theta = np.asarray(theta)
    cov = np.asarray(cov_t)
    std = np.sqrt(np.abs(np.diagonal(cov, axis1=-2, axis2=-1)))
    if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(std))):
        raise DegenerateError(
            "calibration: the solve gave non-finite intrinsics; the views do not constrain the camera "
            "(all boards parallel, or too few points) — tilt the board in different directions"
        )
    rel = std[..., :2] / np.abs(theta[..., :2])
    if np.max(rel) > _REL_STD_MAX:
        raise DegenerateError(
            f"calibration: the focal length is not observable (relative 1-sigma {np.max(rel):.2g}); the "
            "board poses are (nearly) parallel to each other — tilt the board about both axes, by "
            "20–45°, in different views"
        )


def _result(raw, *, width, height, L, batched: bool) -> PinholeCalibration:
    s = float(max(width, height))
    dt = raw["theta"].dtype
    theta = raw["theta"]
    scale_t = jnp.array([s, s, s, s, 1, 1, 1, 1, 1], dtype=dt)
    scale_p = jnp.array([1, 1, 1, L, L, L], dtype=dt)
    th = theta * scale_t
    mk = lambda t: PinholeCamera(t[0], t[1], t[2], t[3], t[4:9], width=width, height=height)  # noqa: E731
    cam = jax.vmap(mk)(th) if batched else mk(th)
    poses = raw["poses"] * scale_p
    T = jaxlie.SE3.from_rotation_and_translation(jaxlie.SO3.exp(poses[..., :3]), poses[..., 3:])
    cov_t = raw["cov_t"] * scale_t[:, None] * scale_t[None, :]
    cov_p = raw["cov_p"] * scale_p[:, None] * scale_p[None, :]
    return PinholeCalibration(
        camera=cam,
        T_camera_board=T,
        covariance=cov_t,
        pose_covariance=cov_p,
        rms_px=raw["rms"],
        view_rms_px=raw["view_rms"],
        sigma_px=raw["sigma"],
        num_steps=raw["steps"],
        converged=raw["converged"],
        used_zhang=raw["used_zhang"],
    )


@eqx.filter_jit
def _core_jit(obj3, img, mask, width, height, loss, solver, max_steps):
    return _core(obj3, img, mask, width=width, height=height, loss=loss, solver=solver, max_steps=max_steps)


@eqx.filter_jit
def _core_batch_jit(obj3, img, mask, width, height, loss, solver, max_steps, mode="vmap"):
    f = lambda i, m: _core(obj3, i, m, width=width, height=height, loss=loss, solver=solver, max_steps=max_steps)  # noqa: E731
    if mode == "vmap":
        return jax.vmap(f)(img, mask)
    return jax.lax.map(lambda a: f(*a), (img, mask))


def _prepare(object_points, image_points, mask, image_size, solver, batched, loss=None):
    obj, img, mask, width, height, L = _check_inputs(object_points, image_points, mask, image_size, batched)
    dt = jnp.asarray(0.0).dtype
    if solver is None:
        solver = _closed_form_solver(dt, width=width, height=height) if loss is None else default_solver(dt)
    obj3 = jnp.asarray(obj / L, dtype=dt)
    return obj3, jnp.asarray(img, dtype=dt), jnp.asarray(mask), width, height, L, solver


def calibrate_pinhole(
    object_points,
    image_points,
    *,
    image_size: tuple[int, int],
    mask=None,
    loss: AbstractLoss | None = None,
    solver: optx.AbstractLeastSquaresSolver | None = None,
    max_steps: int = 100,
    check: bool = True,
) -> PinholeCalibration:
    """Calibrate a pinhole camera with OpenCV distortion from views of a planar target.

    Args:
        object_points: (N, 3) or (N, 2) target points in the board frame (m), Z = 0.
        image_points: (V, N, 2) detected pixels (x = column, y = row) of each point in each view.
        image_size: (width, height) in pixels.
        mask: (V, N) bool, which points were observed (default: all).
        loss: robust loss applied to each point's 2D reprojection error (default: least squares).
        solver: an optimistix least-squares solver for the refinement; default
            :class:`ArrowLevenbergMarquardt` on the closed-form normal equations (tolerances 1e-7
            in float64, 1e-5 in float32), or :func:`default_solver` (LM with the
            Schur-complement linear solver on autodiff Jacobians) when ``loss`` is given. Any
            optimistix solver works on the same residuals, e.g. a dense
            ``optx.LevenbergMarquardt(..., linear_solver=lx.Normal(lx.Cholesky()))``.
        max_steps: LM step limit.
        check: raise :class:`DegenerateError` when the focal length is not observable.

    Returns:
        a :class:`PinholeCalibration` (camera, board poses, covariances, RMS, diagnostics).

    Raises:
        ShapeError, InputError: malformed arguments.
        DegenerateError: too few views (< 3), collinear board points or views with < 4 or collinear
            points, or (after the solve) boards so close to parallel that the focal length is not
            observable.

    Example:
        >>> res = calibrate_pinhole(board.object_points(), det.points, mask=det.mask,
        ...                         image_size=det.image_size)          # doctest: +SKIP
        >>> res.camera.K, res.rms_px, res.stddev                       # doctest: +SKIP
    """
    obj3, img, mask, width, height, L, solver = _prepare(object_points, image_points, mask, image_size, solver, False, loss)
    raw = _core_jit(obj3, img, mask, width, height, loss, solver, int(max_steps))
    if check:
        s = float(max(width, height))
        scale_t = np.array([s, s, s, s, 1, 1, 1, 1, 1])
        _check_observable(np.asarray(raw["theta"]) * scale_t, np.asarray(raw["cov_t"]) * np.outer(scale_t, scale_t))
    return _result(raw, width=width, height=height, L=L, batched=False)


def calibrate_pinhole_batch(
    object_points,
    image_points,
    *,
    image_size: tuple[int, int],
    mask=None,
    loss: AbstractLoss | None = None,
    solver: optx.AbstractLeastSquaresSolver | None = None,
    max_steps: int = 100,
    mode: str = "vmap",
) -> PinholeCalibration:
    """:func:`calibrate_pinhole` over B independent problems of the same shape, in one compiled call.

    Args:
        object_points: (N, 3) board points shared by all problems.
        image_points: (B, V, N, 2); mask: (B, V, N) (views of a problem may be padded with
            all-False masks).
        mode: ``"vmap"`` (default) vectorises the problems (``jax.vmap``): every problem runs as
            many LM steps as the slowest one (5–6 for the default solver from Zhang's start), and
            each step is one batched pass over all of them; ``"map"`` runs them one after another
            inside the compiled call (``lax.map``), each with its own step count. On XLA CPU a batch
            of 64 20-view problems took ~2 ms per problem with ``"vmap"`` and ~2× that with
            ``"map"`` (``jfusion bench --suite calib``).

    Returns:
        a :class:`PinholeCalibration` whose leaves carry a leading batch axis B. No observability
        check is made (inspect ``stddev``).
    """
    if mode not in ("map", "vmap"):
        raise InputError(f"mode: expected 'map' or 'vmap', got {mode!r}")
    obj3, img, mask, width, height, L, solver = _prepare(object_points, image_points, mask, image_size, solver, True, loss)
    raw = _core_batch_jit(obj3, img, mask, width, height, loss, solver, int(max_steps), mode)
    return _result(raw, width=width, height=height, L=L, batched=True)
