"""Closed-form normal equations of the pinhole calibration problem and an optimistix
Levenberg–Marquardt solver that consumes them, built to run cheaply under ``jax.vmap``.

For unknowns θ = (fx/s, fy/s, cx/s, cy/s, k1, k2, p1, p2, k3) and board poses p_v = (w_v, t_v)
(rotation vector, translation / L), a board point X (Z = 0) projects through

    P = R(w) X + t,  (x, y) = (P₀, P₁)/P₂,  r² = x² + y²,  ρ = 1 + k1 r² + k2 r⁴ + k3 r⁶,
    x_d = x ρ + 2 p1 x y + p2 (r² + 2x²),  y_d = y ρ + p1 (r² + 2y²) + 2 p2 x y,
    u = fx x_d + cx,  v = fy y_d + cy.

The Jacobian is written out by hand: ∂u/∂θ = (s x_d, 0, s, 0, fx ∂x_d/∂k), ∂u/∂P = fx (∂x_d/∂(x, y))
∂(x, y)/∂P (and alike for v), ∂P/∂t = I and ∂P/∂w = −[R X]× J_l(w) with the left Jacobian of SO(3)
J_l(w) = I + (1 − cos θ)/θ² [w]× + (θ − sin θ)/θ³ [w]×². Per view, the 2N × 16 matrix
[J_θ | J_p,local | r] gives every block of the normal equations in one small Gram product
(``U = Σ_v J_θᵀJ_θ``, ``W_v = J_θᵀJ_p``, ``V_v = J_pᵀJ_p``, ``g = Jᵀr``, ``Σ r²``); the rotation
columns are mapped through J_l afterwards (a 3 × 3 product per view, not per point).

:class:`ArrowLevenbergMarquardt` is an ``optimistix.AbstractLeastSquaresSolver``: each step solves
(JᵀJ + λ diag JᵀJ) δ = −Jᵀr by eliminating the 6 × 6 pose blocks (Schur complement, 9 × 9 reduced
system), with the small SPD systems solved by unrolled Gauss–Jordan elimination written as array
operations (no LAPACK call per tiny matrix, which dominates batched solves on XLA CPU), then
evaluates the normal equations at the candidate once and accepts or rejects it with Nielsen's
damping update. It runs through ``optx.least_squares``, so ``throw``, ``max_steps``, the result
codes and implicit differentiation of the solution (``ImplicitAdjoint`` on the residual function)
are optimistix's.

Based on: Z. Zhang 2000 and OpenCV ``calibrateCamera`` (camera model); Triggs et al., "Bundle
Adjustment — A Modern Synthesis" 2000 (reduced camera system); H. B. Nielsen, "Damping parameter in
Marquardt's method", IMM-REP-1999-05 (damping update); Solà et al. 2018 (SO(3) left Jacobian).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, Bool, Float

from .._smallops import matmul as _mm

__all__ = ["ArrowSystem", "ArrowLevenbergMarquardt", "arrow_covariance", "PinholeNormalEquations", "pinhole_point_residuals", "spd_solve"]


class ArrowSystem(eqx.Module):
    """Normal equations JᵀJ δ = −Jᵀr of an arrow-shaped problem at one point y.

    Attributes:
        cost: ½ Σ r².
        view_sq: (V,) Σ r² per view.
        U: (G, G) = Σ_v J_θ,vᵀ J_θ,v;  W: (V, G, P) = J_θ,vᵀ J_p,v;  Vb: (V, P, P) = J_p,vᵀ J_p,v.
        gt: (G,) = J_θᵀ r;  gp: (V, P) = J_p,vᵀ r_v.
    """

    cost: Float[Array, ""]
    view_sq: Float[Array, " v"]
    U: Float[Array, "g g"]
    W: Float[Array, "v g p"]
    Vb: Float[Array, "v p p"]
    gt: Float[Array, " g"]
    gp: Float[Array, "v p"]


def _cross(a, b):
    return jnp.stack(
        [a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1], a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2], a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]],
        axis=-1,
    )


def _rotation_and_left_jacobian(w: Float[Array, "v 3"], *, jacobian: bool = True):
    """R = I + a [w]× + b [w]×² and (if ``jacobian``) J_l = I + b [w]× + c [w]×², with
    a = sin θ/θ, b = (1 − cos θ)/θ², c = (θ − sin θ)/θ³ (Taylor branches for θ → 0, double-``where``)
    and [w]×² = w wᵀ − θ² I."""
    th2 = jnp.sum(w * w, axis=-1)
    small = th2 < 1e-8
    th2s = jnp.where(small, 1.0, th2)
    t = jnp.sqrt(th2s)
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(t) / t)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(t)) / th2s)
    z = jnp.zeros_like(th2)
    K = jnp.stack(
        [jnp.stack([z, -w[..., 2], w[..., 1]], -1), jnp.stack([w[..., 2], z, -w[..., 0]], -1), jnp.stack([-w[..., 1], w[..., 0], z], -1)],
        axis=-2,
    )
    eye = jnp.eye(3, dtype=w.dtype)
    K2 = w[..., :, None] * w[..., None, :] - th2[..., None, None] * eye
    R = eye + a[..., None, None] * K + b[..., None, None] * K2
    if not jacobian:
        return R, None
    c = jnp.where(small, 1.0 / 6.0 - th2 / 120.0, (1.0 - a) / th2s)
    return R, eye + b[..., None, None] * K + c[..., None, None] * K2


def _project(theta, poses, obj2, s: float, *, jacobian: bool):
    """Board points in the camera (q = R X, P = q + t), normalised and distorted coordinates."""
    R, Jl = _rotation_and_left_jacobian(poses[:, :3], jacobian=jacobian)
    q = obj2[None, :, 0, None] * R[:, None, :, 0] + obj2[None, :, 1, None] * R[:, None, :, 1]  # (V, N, 3)
    P = q + poses[:, None, 3:]
    z = P[..., 2]
    iz = 1.0 / jnp.where(z > 1e-6, z, 1e-6)
    x, y = P[..., 0] * iz, P[..., 1] * iz
    k1, k2, p1, p2, k3 = theta[4], theta[5], theta[6], theta[7], theta[8]
    xx, yy, xy = x * x, y * y, x * y
    r2 = xx + yy
    rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * rad + 2.0 * p1 * xy + p2 * (r2 + 2.0 * xx)
    yd = y * rad + p1 * (r2 + 2.0 * yy) + 2.0 * p2 * xy
    return dict(Jl=Jl, q=q, iz=iz, x=x, y=y, xx=xx, yy=yy, xy=xy, r2=r2, rad=rad, xd=xd, yd=yd)


def _residual_jacobian(theta, poses, obj2, img, m, s: float):
    """Rows [J_θ (9) | J_p with local rotation columns (6) | r] for the u and the v coordinate of every
    point, (V, 2N, 16), and J_l (V, 3, 3). Masked points (m = 0) give zero rows."""
    g = _project(theta, poses, obj2, s, jacobian=True)
    q, iz, x, y, xx, yy, xy, r2, rad, xd, yd = (g[k] for k in ("q", "iz", "x", "y", "xx", "yy", "xy", "r2", "rad", "xd", "yd"))
    k1, k2, p1, p2, k3 = theta[4], theta[5], theta[6], theta[7], theta[8]
    fx, fy = s * theta[0], s * theta[1]
    r4 = r2 * r2
    r6 = r4 * r2
    drad = k1 + 2.0 * k2 * r2 + 3.0 * k3 * r4  # dρ/d(r²)
    ru = (fx * xd + s * theta[2] - img[..., 0]) * m
    rv = (fy * yd + s * theta[3] - img[..., 1]) * m
    dxx = rad + 2.0 * xx * drad + 2.0 * p1 * y + 6.0 * p2 * x  # ∂x_d/∂x
    dxy = 2.0 * xy * drad + 2.0 * p1 * x + 2.0 * p2 * y  # ∂x_d/∂y = ∂y_d/∂x
    dyy = rad + 2.0 * yy * drad + 6.0 * p1 * y + 2.0 * p2 * x  # ∂y_d/∂y
    fm, gm = fx * m * iz, fy * m * iz
    au = jnp.stack([fm * dxx, fm * dxy, -fm * (dxx * x + dxy * y)], axis=-1)  # ∂u/∂P
    av = jnp.stack([gm * dxy, gm * dyy, -gm * (dxy * x + dyy * y)], axis=-1)  # ∂v/∂P
    zero = jnp.zeros_like(x)
    sm, fxm, fym = s * m, fx * m, fy * m
    tu = jnp.stack([sm * xd, zero, sm, zero, fxm * x * r2, fxm * x * r4, 2.0 * fxm * xy, fxm * (r2 + 2.0 * xx), fxm * x * r6], axis=-1)
    tv = jnp.stack([zero, sm * yd, zero, sm, fym * y * r2, fym * y * r4, fym * (r2 + 2.0 * yy), 2.0 * fym * xy, fym * y * r6], axis=-1)
    Ju = jnp.concatenate([tu, _cross(q, au), au, ru[..., None]], axis=-1)
    Jv = jnp.concatenate([tv, _cross(q, av), av, rv[..., None]], axis=-1)
    return jnp.concatenate([Ju, Jv], axis=1), g["Jl"]


def pinhole_point_residuals(y, args, *, scale: float) -> Float[Array, "v m"]:
    """Reprojection residuals (V, 2N) (all u, then all v, per view) in pixels, masked points zero;
    ``y = (theta (9,), poses (V, 6))``, ``args = (obj3 (N, 3), img (V, N, 2), mask (V, N))``."""
    theta, poses = y
    obj3, img, mask = args
    g = _project(theta, poses, obj3[:, :2], scale, jacobian=False)
    m = mask.astype(img.dtype)
    ru = (scale * (theta[0] * g["xd"] + theta[2]) - img[..., 0]) * m
    rv = (scale * (theta[1] * g["yd"] + theta[3]) - img[..., 1]) * m
    return jnp.concatenate([ru, rv], axis=1)


class PinholeNormalEquations(eqx.Module):
    """``(y, args) -> ArrowSystem`` of the pinhole reprojection problem (module docstring), with
    ``y``/``args`` as for :func:`pinhole_point_residuals`."""

    scale: float = eqx.field(static=True)

    def __call__(self, y, args) -> ArrowSystem:
        theta, poses = y
        obj3, img, mask = args
        J, Jl = _residual_jacobian(theta, poses, obj3[:, :2], img, mask.astype(img.dtype), self.scale)
        G = jnp.einsum("vmi,vmj->vij", J, J)  # (V, 16, 16)
        Wl, Vl, gl = G[:, :9, 9:15], G[:, 9:15, 9:15], G[:, 9:15, 15]
        JlT = jnp.swapaxes(Jl, -1, -2)
        W = jnp.concatenate([_mm(Wl[:, :, :3], Jl), Wl[:, :, 3:]], axis=-1)
        Vrr = _mm(_mm(JlT, Vl[:, :3, :3]), Jl)
        Vrt = _mm(JlT, Vl[:, :3, 3:])
        Vb = jnp.concatenate(
            [jnp.concatenate([Vrr, Vrt], axis=-1), jnp.concatenate([jnp.swapaxes(Vrt, -1, -2), Vl[:, 3:, 3:]], axis=-1)], axis=-2
        )
        gp = jnp.concatenate([jnp.sum(JlT * gl[:, None, :3], axis=-1), gl[:, 3:]], axis=-1)
        view_sq = G[:, 15, 15]
        return ArrowSystem(
            cost=0.5 * jnp.sum(view_sq), view_sq=view_sq, U=jnp.sum(G[:, :9, :9], axis=0), W=W, Vb=Vb, gt=jnp.sum(G[:, :9, 15], axis=0), gp=gp
        )


def spd_solve(A: Float[Array, "*b n n"], B: Float[Array, "*b n k"]) -> Float[Array, "*b n k"]:
    """X = A⁻¹ B for small symmetric positive (semi-)definite A, Jacobi-scaled (D A D with
    D = diag(A)^(−1/2), plus a 100 ε jitter, so that an all-zero block gives X = 0), by Gauss–Jordan
    elimination without pivoting unrolled over n, each step one broadcast over the batch axes."""
    n = A.shape[-1]
    eps = 100 * jnp.finfo(A.dtype).eps
    d = jnp.diagonal(A, axis1=-2, axis2=-1)
    ok = d > 0
    sc = jnp.where(ok, 1.0 / jnp.sqrt(jnp.where(ok, d, 1.0)), 0.0)
    An = A * sc[..., :, None] * sc[..., None, :] + eps * jnp.eye(n, dtype=A.dtype)
    M = jnp.concatenate([An, B * sc[..., :, None]], axis=-1)
    rows = jnp.arange(n)[:, None]
    for k in range(n):
        row = M[..., k : k + 1, :] / M[..., k : k + 1, k : k + 1]
        M = jnp.where(rows == k, row, M - M[..., :, k : k + 1] * row)
    return M[..., n:] * sc[..., :, None]


def arrow_covariance(sys: ArrowSystem, sigma2) -> tuple[Float[Array, "g g"], Float[Array, "v p p"]]:
    """σ² (JᵀJ)⁻¹ in blocks: θ block σ² S⁻¹ with S = U − Σ_v W_v V_v⁻¹ W_vᵀ, pose blocks
    σ² (V_v⁻¹ + V_v⁻¹ W_vᵀ S⁻¹ W_v V_v⁻¹)."""
    G, P = sys.U.shape[0], sys.Vb.shape[-1]
    eye_p = jnp.broadcast_to(jnp.eye(P, dtype=sys.U.dtype), sys.Vb.shape)
    X = spd_solve(sys.Vb, jnp.concatenate([jnp.swapaxes(sys.W, -1, -2), eye_p], axis=-1))  # (V, P, G + P)
    Xw, Vinv = X[..., :G], X[..., G:]
    S = sys.U - jnp.sum(sys.W[:, :, :, None] * Xw[:, None, :, :], axis=(0, 2))
    Sinv = spd_solve(0.5 * (S + S.T), jnp.eye(G, dtype=S.dtype))
    Sinv = 0.5 * (Sinv + Sinv.T)
    XS = jnp.sum(Xw[:, :, :, None] * Sinv[None, None, :, :], axis=2)  # (V, P, G)
    pose = Vinv + jnp.sum(XS[:, :, None, :] * Xw[:, None, :, :], axis=-1)
    pose = 0.5 * (pose + jnp.swapaxes(pose, -1, -2))
    return sigma2 * Sinv, sigma2 * pose


def _damped_step(sys: ArrowSystem, lam):
    """δ solving (JᵀJ + λ diag JᵀJ) δ = −Jᵀr by the Schur complement of the pose blocks."""
    dU = jnp.diagonal(sys.U)
    dV = jnp.diagonal(sys.Vb, axis1=-2, axis2=-1)
    Ud = sys.U + lam * jnp.diag(dU)
    Vd = sys.Vb + lam * dV[:, :, None] * jnp.eye(dV.shape[-1], dtype=dV.dtype)
    X = spd_solve(Vd, jnp.concatenate([jnp.swapaxes(sys.W, -1, -2), sys.gp[:, :, None]], axis=-1))  # (V, P, G + 1)
    Xw, xg = X[..., :-1], X[..., -1]
    S = Ud - jnp.sum(sys.W[:, :, :, None] * Xw[:, None, :, :], axis=(0, 2))
    rhs = jnp.sum(sys.W * xg[:, None, :], axis=(0, 2)) - sys.gt
    dt = spd_solve(0.5 * (S + S.T), rhs[:, None])[:, 0]
    dp = -xg - jnp.sum(Xw * dt[None, None, :], axis=-1)
    scaled = jnp.sum(dU * dt * dt) + jnp.sum(dV * dp * dp)
    return dt, dp, scaled


class _LMState(eqx.Module):
    system: ArrowSystem  # at the accepted point y (cost +inf before the first evaluation)
    candidate: Any  # y + δ, evaluated by the next step
    predicted: Float[Array, ""]  # the model's cost decrease for δ
    step_ratio: Float[Array, ""]  # max |δ_i| / (atol + rtol |y_i|)
    lam: Float[Array, ""]
    nu: Float[Array, ""]
    done: Bool[Array, ""]


class ArrowLevenbergMarquardt(optx.AbstractLeastSquaresSolver):
    """Levenberg–Marquardt for unknowns ``(theta (G,), poses (V, P))`` whose normal equations come in
    closed form from ``normal_equations(y, args) -> ArrowSystem`` (module docstring). Use through
    ``optx.least_squares(residual_fn, solver, y0, args)``: ``residual_fn`` (the same residuals as
    ``normal_equations``) is used only for shapes and for differentiating the solution.

    Each step evaluates the normal equations once, at the candidate y + δ proposed by the previous
    step (the first step evaluates y0), accepts it if the cost decreased, updates the damping
    (Nielsen) and proposes the next δ. It terminates when a step changes the cost by at most
    τ = atol + rtol · cost and either the model predicted a decrease of at most τ or
    max |δ_i| / (atol + rtol |y_i|) < 1; or when a rejected step is that small.

    Attributes:
        rtol, atol: tolerances on the step and the cost change.
        normal_equations: the closed-form system, e.g. :class:`PinholeNormalEquations`.
        lambda0: initial damping (Marquardt's, relative to diag JᵀJ).
    """

    rtol: float
    atol: float
    normal_equations: Callable[[Any, Any], ArrowSystem]
    norm: Callable = eqx.field(static=True, default=optx.max_norm)
    lambda0: float = 1e-5

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        del fn, args, options, f_struct, aux_struct, tags
        theta, poses = y
        dt = theta.dtype
        (G,), (V, P) = theta.shape, poses.shape
        z = lambda *sh: jnp.zeros(sh, dt)  # noqa: E731
        empty = ArrowSystem(cost=jnp.asarray(jnp.inf, dt), view_sq=z(V), U=z(G, G), W=z(V, G, P), Vb=z(V, P, P), gt=z(G), gp=z(V, P))
        inf = jnp.asarray(jnp.inf, dt)
        return _LMState(
            system=empty, candidate=y, predicted=inf, step_ratio=inf, lam=jnp.asarray(self.lambda0, dt), nu=jnp.asarray(2.0, dt),
            done=jnp.asarray(False),
        )

    def step(self, fn, y, args, options, state: _LMState, tags):
        del fn, options, tags
        sys = state.system
        new = self.normal_equations(state.candidate, args)
        actual = sys.cost - new.cost
        accept = (actual > 0) & jnp.isfinite(new.cost)
        first = ~jnp.isfinite(sys.cost)
        rho = jnp.where(first, 1.0, actual / jnp.where(state.predicted > 0, state.predicted, 1.0))
        shrink = jnp.where(first, 1.0, jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3))
        lam = jnp.where(accept, state.lam * shrink, state.lam * state.nu).astype(state.lam.dtype)
        nu = jnp.where(accept, 2.0, 2.0 * state.nu).astype(state.nu.dtype)
        f_tol = self.atol + self.rtol * sys.cost
        small_f = jnp.abs(actual) <= f_tol
        done = ~first & (((state.step_ratio < 1) & (small_f | ~accept)) | (small_f & (state.predicted <= f_tol)))
        pick = lambda a, b: jnp.where(accept, a, b)  # noqa: E731
        y = jax.tree.map(pick, state.candidate, y)
        sys = jax.tree.map(pick, new, sys)
        # the next proposal, from the accepted point
        theta, poses = y
        dt, dp, scaled = _damped_step(sys, lam)
        predicted = 0.5 * (lam * scaled - jnp.sum(sys.gt * dt) - jnp.sum(sys.gp * dp))
        step_ratio = jnp.maximum(
            self.norm(dt / (self.atol + self.rtol * jnp.abs(theta))), self.norm(dp / (self.atol + self.rtol * jnp.abs(poses)))
        )
        state = _LMState(
            system=sys, candidate=(theta + dt, poses + dp), predicted=predicted, step_ratio=step_ratio, lam=lam, nu=nu, done=done
        )
        return y, state, None

    def terminate(self, fn, y, args, options, state: _LMState, tags):
        del fn, y, args, options, tags
        return state.done, optx.RESULTS.successful

    def postprocess(self, fn, y, aux, args, options, state: _LMState, tags, result):
        del fn, args, options, state, tags, result
        return y, aux, {}
