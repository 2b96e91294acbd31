"""Closed-form pinhole normal equations of ``ArrowLevenbergMarquardt``: blocks and covariance against
autodiff, the small SPD solves, and the gradient of the solution with respect to the observed points
(the batch against cv2 and the autodiff solver are in ``test_calib_pinhole.py``)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jfusion.calib import normal_blocks, pinhole_residuals, synthetic_pinhole_problem, zhang_init
from jfusion.calib import _pinhole
from jfusion.calib._batched import PinholeNormalEquations, arrow_covariance, pinhole_point_residuals, spd_solve
from jfusion.calib._covariance import schur_covariance

SIZE = (640, 480)


@pytest.fixture(scope="module")
def problem():
    _, views = synthetic_pinhole_problem(jax.random.PRNGKey(0))
    return np.asarray(views.object_points), np.asarray(views.image_points), np.asarray(views.clean_points)


@pytest.fixture(scope="module")
def point(problem):
    """A point away from the optimum (distortion and poses perturbed), in the module's scaled units."""
    obj, img, _ = problem
    mask = np.ones(img.shape[:2], bool)
    mask[3, :10] = False  # a partly observed view
    obj3, img_j, mask_j, W, H, L, _ = _pinhole._prepare(obj, img, mask, SIZE, None, False)
    k, poses, _ = jax.jit(lambda o, i, m: zhang_init(o[:, :2], i, m, width=W, height=H))(obj3, img_j, mask_j)
    theta = jnp.concatenate([k, jnp.array([-0.2, 0.07, 1e-3, -5e-4, -0.01])])
    poses = poses + 0.01 * jax.random.normal(jax.random.PRNGKey(2), poses.shape)
    return (theta, poses), (obj3, img_j, mask_j), float(max(W, H))


def test_normal_equations_match_autodiff(point):
    y, args, s = point
    fn = lambda yy, a: pinhole_residuals(yy, a, width=SIZE[0], height=SIZE[1])  # noqa: E731

    @jax.jit
    def both(y, args):
        sys = PinholeNormalEquations(s)(y, args)
        ref = normal_blocks(fn, y, args)
        grads = jax.grad(lambda yy: 0.5 * jnp.sum(fn(yy, args) ** 2))(y)
        covs = (arrow_covariance(sys, 0.09), schur_covariance(ref, 0.09))
        return sys, ref, grads, fn(y, args), pinhole_point_residuals(y, args, scale=s), covs

    sys, ref, (gt, gp), r, rp, (cov, cov_ref) = both(y, args)
    for a, b in ((sys.U, ref.U), (sys.W, ref.W), (sys.Vb, ref.Vb)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=1e-9 * float(jnp.max(jnp.abs(b))))
    np.testing.assert_allclose(np.asarray(sys.gt), np.asarray(gt), rtol=1e-9, atol=1e-9 * float(jnp.max(jnp.abs(gt))))
    np.testing.assert_allclose(np.asarray(sys.gp), np.asarray(gp), rtol=1e-9, atol=1e-9 * float(jnp.max(jnp.abs(gp))))
    np.testing.assert_allclose(np.asarray(sys.view_sq), np.asarray(jnp.sum(r**2, axis=1)), rtol=1e-12)
    np.testing.assert_allclose(np.sort(np.abs(np.asarray(rp)), axis=1), np.sort(np.abs(np.asarray(r)), axis=1), atol=1e-9)
    # covariance blocks as from the generic Schur routine
    for a, b in zip(cov, cov_ref):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-9 * float(jnp.max(jnp.abs(b))))


def test_spd_solve_matches_numpy_and_zero_block():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(5, 6, 8))
    A = A @ np.swapaxes(A, -1, -2) + 1e-3 * np.eye(6)
    A[:, 0] *= 1e3  # badly scaled rows and columns: the Jacobi scaling takes them out
    A[:, :, 0] *= 1e3
    B = rng.normal(size=(5, 6, 3))
    X = np.asarray(spd_solve(jnp.asarray(A), jnp.asarray(B)))
    np.testing.assert_allclose(X, np.linalg.solve(A, B), rtol=1e-8, atol=1e-12)
    Z = np.asarray(spd_solve(jnp.zeros((6, 6)), jnp.ones((6, 2))))
    assert np.all(Z == 0)


@pytest.mark.slow
def test_gradient_of_the_solution_wrt_image_points(problem):
    obj, img, _ = problem
    obj3, img_j, mask, W, H, L, solver = _pinhole._prepare(obj, img, None, SIZE, None, False)

    def fx(im):
        return _pinhole._core(obj3, im, mask, width=W, height=H, loss=None, solver=solver, max_steps=100)["theta"][0] * max(W, H)

    g = jax.jit(jax.grad(fx))(img_j)
    d = np.asarray(jax.random.normal(jax.random.PRNGKey(5), img_j.shape))
    f = jax.jit(fx)
    h = 1e-3
    fd = (float(f(img_j + h * d)) - float(f(img_j - h * d))) / (2 * h)
    assert float(jnp.sum(g * d)) == pytest.approx(fd, rel=1e-4)
