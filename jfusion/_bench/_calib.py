"""Calibration benchmark: a 20-view 9×6 pinhole problem, jfusion (default: optimistix
``ArrowLevenbergMarquardt`` on closed-form normal equations; also optimistix LM with the
Schur-complement linear solver on autodiff Jacobians, and a dense optimistix LM) against
``cv2.calibrateCamera`` (default flags) and ``scipy.optimize.least_squares(method="lm")`` on the same
residuals; single problem and a batch of 64 independent problems (one compiled call, ``vmap`` or
``lax.map`` over the problems, against a Python loop of cv2.calibrateCamera), reporting the time after
compile, LM steps and the final RMS against cv2's per problem."""

from __future__ import annotations

import time

import numpy as np

from . import Row, time_ms


def _cv2_calibrate(obj, img, size):
    import cv2

    o = [obj.astype(np.float32)] * img.shape[0]
    i = [v.astype(np.float32) for v in img]
    return cv2.calibrateCamera(o, i, size, None, None)


def run(*, quick: bool) -> list[Row]:
    import jax
    import jax.numpy as jnp
    import lineax as lx
    import optimistix as optx
    from scipy.optimize import least_squares

    from ..calib import _pinhole as P
    from ..calib import synthetic_pinhole_problem

    repeats = 5 if quick else 20
    size = (640, 480)
    _, views = synthetic_pinhole_problem(jax.random.PRNGKey(0))
    obj, img = np.asarray(views.object_points), np.asarray(views.image_points)
    obj3, img_j, mask, W, H, L, solver = P._prepare(obj, img, None, size, None, False)
    rows: list[Row] = []

    # reference: OpenCV
    rms_cv = _cv2_calibrate(obj, img, size)[0]
    t_cv = time_ms(lambda: _cv2_calibrate(obj, img, size), repeats=repeats)

    # jfusion default: optimistix solver on closed-form normal equations (compile timed separately)
    t0 = time.perf_counter()
    raw = jax.block_until_ready(P._core_jit(obj3, img_j, mask, W, H, None, solver, 100))
    compile_ms = (time.perf_counter() - t0) * 1e3
    t_j = time_ms(lambda: P._core_jit(obj3, img_j, mask, W, H, None, solver, 100), repeats=repeats)
    rows.append(Row("calib pinhole (optx closed-form LM + Schur)", "20 views × 54 corners", t_j, "cv2.calibrateCamera", t_cv,
                    error=float(raw["rms"]) - rms_cv,
                    notes=f"RMS {float(raw['rms']):.4f} px vs cv2 {rms_cv:.4f}; {int(raw['steps'])} LM steps; {img_j.dtype}; compile {compile_ms:.0f} ms"))

    # optimistix LM + Schur-complement linear solver on autodiff Jacobians (the generic path)
    generic = P.default_solver(img_j.dtype)
    raw_g = jax.block_until_ready(P._core_jit(obj3, img_j, mask, W, H, None, generic, 100))
    t_g = time_ms(lambda: P._core_jit(obj3, img_j, mask, W, H, None, generic, 100), repeats=repeats)
    rows.append(Row("calib pinhole (optx LM + SchurLeastSquares, autodiff)", "20 views × 54 corners", t_g, "cv2.calibrateCamera", t_cv,
                    error=float(raw_g["rms"]) - rms_cv, notes=f"{int(raw_g['steps'])} LM steps"))

    # dense optimistix LM on the same residuals
    dense = optx.LevenbergMarquardt(1e-7, 1e-7, linear_solver=lx.Normal(lx.Cholesky()))
    raw_d = jax.block_until_ready(P._core_jit(obj3, img_j, mask, W, H, None, dense, 100))
    t_d = time_ms(lambda: P._core_jit(obj3, img_j, mask, W, H, None, dense, 100), repeats=max(3, repeats // 4))
    rows.append(Row("calib pinhole (optx LM dense Cholesky)", "20 views × 54 corners", t_d, "cv2.calibrateCamera", t_cv,
                    error=float(raw_d["rms"]) - rms_cv, notes=f"{int(raw_d['steps'])} LM steps"))

    # scipy MINPACK LM on the same residuals and Jacobian (jitted JAX callables), from the same init
    k0, p0, _ = jax.jit(lambda o, i, m: P.zhang_init(o[:, :2], i, m, width=W, height=H))(obj3, img_j, mask)
    x0 = np.concatenate([np.asarray(k0), np.zeros(5), np.asarray(p0).ravel()])
    V = img.shape[0]

    f_res = jax.jit(lambda x: P.pinhole_residuals((x[:9], x[9:].reshape(V, 6)), (obj3, img_j, mask), width=W, height=H).reshape(-1))
    f_jac = jax.jit(jax.jacfwd(lambda x: P.pinhole_residuals((x[:9], x[9:].reshape(V, 6)), (obj3, img_j, mask), width=W, height=H).reshape(-1)))
    fun = lambda x: np.asarray(f_res(jnp.asarray(x)))  # noqa: E731
    jac = lambda x: np.asarray(f_jac(jnp.asarray(x)))  # noqa: E731
    out = least_squares(fun, x0, jac=jac, method="lm")
    rms_sp = float(np.sqrt(np.sum(out.fun**2) / (V * obj.shape[0])))
    t_sp = time_ms(lambda: least_squares(fun, x0, jac=jac, method="lm"), repeats=max(3, repeats // 4))
    rows.append(Row("calib pinhole scipy lm (same residuals)", "20 views × 54 corners", t_j, "scipy least_squares lm", t_sp,
                    error=rms_sp - float(raw["rms"]), notes=f"scipy RMS {rms_sp:.4f} px, {out.nfev} evaluations"))

    # batch of 64: one compiled call (vmap or lax.map over the problems) vs a Python loop of cv2.calibrateCamera
    B = 64
    noisy = np.asarray(views.clean_points)[None] + 0.3 * np.asarray(jax.random.normal(jax.random.PRNGKey(1), (B,) + img.shape))
    obj3b, img_b, mask_b, *_ = P._prepare(obj, noisy, None, size, None, True)
    rms_loop = np.array([_cv2_calibrate(obj, noisy[b], size)[0] for b in range(B)])
    t_loop = time_ms(lambda: [_cv2_calibrate(obj, noisy[b], size) for b in range(B)], repeats=max(3, repeats // 4))
    for mode in ("vmap", "map"):
        t0 = time.perf_counter()
        raw_b = jax.block_until_ready(P._core_batch_jit(obj3b, img_b, mask_b, W, H, None, solver, 100, mode))
        compile_b = (time.perf_counter() - t0) * 1e3
        t_b = time_ms(lambda: P._core_batch_jit(obj3b, img_b, mask_b, W, H, None, solver, 100, mode), repeats=max(3, repeats // 4))
        steps = np.asarray(raw_b["steps"])
        d_rms = np.asarray(raw_b["rms"]) - rms_loop
        rows.append(Row(f"calib pinhole batch of {B} ({'lax.map' if mode == 'map' else 'vmap'})", f"{B} × 20 views × 54 corners", t_b,
                        f"loop of {B} cv2.calibrateCamera", t_loop, error=float(np.max(np.abs(d_rms))),
                        notes=f"{t_b / B:.2f} ms per problem; LM steps mean {steps.mean():.1f}, max {steps.max()}; "
                              f"RMS mean {np.asarray(raw_b['rms']).mean():.4f} px (cv2 {rms_loop.mean():.4f}), max |ΔRMS| {np.max(np.abs(d_rms)):.1e}; "
                              f"compile {compile_b:.0f} ms"))
    return rows
