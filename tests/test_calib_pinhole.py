"""Pinhole calibration: model vs OpenCV, Zhang init, Schur solver vs dense, truth recovery, agreement
with cv2.calibrateCamera, the closed-form default solver against the autodiff one, degenerate input,
robust losses, batching (per problem against cv2) and covariance coverage."""

import cv2
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
import pytest

from jfusion.calib import (
    CauchyLoss,
    HuberLoss,
    SchurLeastSquares,
    calibrate_pinhole,
    calibrate_pinhole_batch,
    default_sim_camera,
    default_solver,
    homography_dlt,
    normal_blocks,
    project_opencv,
    random_board_poses,
    rodrigues,
    schur_covariance,
    synthetic_pinhole_problem,
    synthetic_views,
    zhang_init,
)
from jfusion.errors import DegenerateError

NOISE = 0.3
TRUTH = np.array([520.0, 515.0, 322.0, 238.5, -0.21, 0.08, 0.0007, -0.0004, -0.012])
CHI2_9_95 = 16.918977604620448  # scipy.stats.chi2.ppf(0.95, 9)


@pytest.fixture(scope="module")
def problem():
    cam, views = synthetic_pinhole_problem(jax.random.PRNGKey(0), noise_px=NOISE)
    return cam, np.asarray(views.object_points), np.asarray(views.image_points), views


@pytest.fixture(scope="module")
def result(problem):
    _, obj, img, _ = problem
    return calibrate_pinhole(obj, img, image_size=(640, 480))


def _cv2_calibrate(obj, img):
    o = [obj.astype(np.float32)] * img.shape[0]
    i = [v.astype(np.float32) for v in img]
    rms, K, d, _, _ = cv2.calibrateCamera(o, i, (640, 480), None, None)
    return rms, np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], *d.ravel()[:5]])


def test_projection_matches_opencv():
    rng = np.random.default_rng(1)
    P = rng.uniform([-0.4, -0.3, 0.8], [0.4, 0.3, 2.0], size=(50, 3))
    k = TRUTH
    K = np.array([[k[0], 0, k[2]], [0, k[1], k[3]], [0, 0, 1]])
    ref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), K, k[4:])
    np.testing.assert_allclose(np.asarray(project_opencv(jnp.asarray(k), jnp.asarray(P))), ref.reshape(-1, 2), atol=1e-9)
    # and the library's camera model
    uv, _ = default_sim_camera().project(jnp.asarray(P))
    np.testing.assert_allclose(np.asarray(project_opencv(jnp.asarray(k), jnp.asarray(P))), np.asarray(uv), atol=1e-9)


def test_rodrigues_matches_opencv_and_is_smooth_at_zero():
    w = np.array([0.3, -0.5, 0.2])
    np.testing.assert_allclose(np.asarray(rodrigues(jnp.asarray(w))), cv2.Rodrigues(w)[0], atol=1e-12)
    # gradient at the singular point w = 0 is finite and equals the derivative of [w]×
    J = jax.jacfwd(rodrigues)(jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(J)))
    fd = (np.asarray(rodrigues(jnp.array([1e-6, 0, 0]))) - np.asarray(rodrigues(jnp.array([-1e-6, 0, 0])))) / 2e-6
    np.testing.assert_allclose(np.asarray(J[..., 0]), fd, atol=1e-8)


def test_homography_matches_opencv(problem):
    _, obj, _, views = problem
    uv = np.asarray(views.clean_points[3])
    H = np.asarray(homography_dlt(jnp.asarray(obj[:, :2]), jnp.asarray(uv), jnp.ones(obj.shape[0])))
    Hcv, _ = cv2.findHomography(obj[:, :2], uv, 0)
    np.testing.assert_allclose(H / H[2, 2], Hcv / Hcv[2, 2], rtol=2e-3, atol=2e-3 * np.abs(Hcv).max())


def test_zhang_init_close_to_truth(problem):
    _, obj, _, views = problem
    L = np.max(np.linalg.norm(obj - obj.mean(0), axis=1))
    k, poses, used = zhang_init(jnp.asarray(obj[:, :2] / L), views.clean_points, views.mask, width=640, height=480)
    f = np.asarray(k) * 640
    # distortion is ignored by the closed form: a few percent on the focal lengths
    np.testing.assert_allclose(f[:2], TRUTH[:2], rtol=0.05)
    np.testing.assert_allclose(f[2:], TRUTH[2:4], atol=25)
    t_true = np.asarray(views.T_camera_board.translation())
    np.testing.assert_allclose(np.asarray(poses[:, 3:]) * L, t_true, rtol=0.08, atol=0.01)


def test_schur_solver_matches_dense_least_squares():
    rng = np.random.default_rng(0)
    G, V, P, M = 4, 5, 3, 7
    Jt = rng.normal(size=(V, M, G))
    Jp = rng.normal(size=(V, M, P))
    b = rng.normal(size=(V, M))

    def mv(y):
        th, po = y
        return jnp.einsum("vmg,g->vm", Jt, th) + jnp.einsum("vmp,vp->vm", Jp, po)

    struct = (jax.ShapeDtypeStruct((G,), jnp.float64), jax.ShapeDtypeStruct((V, P), jnp.float64))
    op = lx.FunctionLinearOperator(mv, struct)
    sol = lx.linear_solve(op, jnp.asarray(b), SchurLeastSquares()).value
    dense = np.zeros((V * M, G + V * P))
    for v in range(V):
        dense[v * M : (v + 1) * M, :G] = Jt[v]
        dense[v * M : (v + 1) * M, G + v * P : G + (v + 1) * P] = Jp[v]
    ref = np.linalg.lstsq(dense, b.ravel(), rcond=None)[0]
    np.testing.assert_allclose(np.concatenate([np.asarray(sol[0]), np.asarray(sol[1]).ravel()]), ref, atol=1e-10)
    # covariance blocks equal the blocks of the dense (JᵀJ)⁻¹
    blocks = normal_blocks(lambda y, a: mv(y), (jnp.zeros(G), jnp.zeros((V, P))))
    ct, cp = schur_covariance(blocks, 1.0)
    inv = np.linalg.inv(dense.T @ dense)
    np.testing.assert_allclose(np.asarray(ct), inv[:G, :G], atol=1e-10)
    np.testing.assert_allclose(np.asarray(cp[2]), inv[G + 2 * P : G + 3 * P, G + 2 * P : G + 3 * P], atol=1e-10)


def test_recovers_truth(result):
    p = np.asarray(result.params)
    sd = np.asarray(result.stddev)
    assert bool(result.converged)
    assert np.all(np.abs(p - TRUTH) < 4 * sd), (p - TRUTH) / sd
    np.testing.assert_allclose(p[:2], TRUTH[:2], rtol=0.01)
    # the residual std estimates the injected noise
    assert abs(float(result.sigma_px) - NOISE) < 0.05 * NOISE


def test_agrees_with_opencv(problem, result):
    _, obj, img, _ = problem
    rms_cv, p_cv = _cv2_calibrate(obj, img)
    assert abs(float(result.rms_px) - rms_cv) <= 0.01 * rms_cv
    z = np.abs(p_cv - np.asarray(result.params)) / np.asarray(result.stddev)
    assert np.all(z < 3.0), z


def test_autodiff_solver_gives_same_answer(problem, result):
    # the generic path (optx.LevenbergMarquardt + SchurLeastSquares on autodiff Jacobians, used with
    # robust losses) against the default closed-form solver
    _, obj, img, _ = problem
    generic = calibrate_pinhole(obj, img, image_size=(640, 480), solver=default_solver(jnp.float64))
    sd = np.asarray(result.stddev)
    assert np.all(np.abs(np.asarray(result.params) - np.asarray(generic.params)) < 1e-3 * sd)
    np.testing.assert_allclose(float(result.rms_px), float(generic.rms_px), rtol=1e-9)
    np.testing.assert_allclose(np.asarray(result.covariance), np.asarray(generic.covariance), rtol=1e-3)


@pytest.mark.slow
def test_dense_optimistix_solver_gives_same_answer(problem, result):
    _, obj, img, _ = problem
    dense = optx.LevenbergMarquardt(1e-7, 1e-7, linear_solver=lx.Normal(lx.Cholesky()))
    r2 = calibrate_pinhole(obj, img, image_size=(640, 480), solver=dense)
    # equal within the solvers' tolerances, measured in units of the parameter uncertainty
    assert np.all(np.abs(np.asarray(r2.params) - np.asarray(result.params)) < 1e-3 * np.asarray(result.stddev))


def test_too_few_views(problem):
    _, obj, img, _ = problem
    with pytest.raises(DegenerateError, match="at least 3 views"):
        calibrate_pinhole(obj, img[:2], image_size=(640, 480))


def test_collinear_board_points(problem):
    _, _, img, _ = problem
    line = np.stack([np.arange(9) * 0.03, np.zeros(9), np.zeros(9)], axis=1)
    with pytest.raises(DegenerateError, match="collinear"):
        calibrate_pinhole(line, img[:, :9], image_size=(640, 480))


def test_collinear_view_is_reported(problem):
    _, obj, img, _ = problem
    mask = np.ones(img.shape[:2], bool)
    mask[4] = False
    mask[4, :9] = True  # only the first row of corners in view 4
    with pytest.raises(DegenerateError, match="view 4"):
        calibrate_pinhole(obj, img, mask=mask, image_size=(640, 480))


def test_parallel_boards_are_degenerate(problem):
    cam, obj, _, _ = problem
    T = random_board_poses(jax.random.PRNGKey(3), 20, obj, distance=(0.45, 0.75), tilt_deg=(0.0, 0.0))
    # same rotation for every view: all board planes parallel
    import jaxlie

    T = jaxlie.SE3.from_rotation_and_translation(jaxlie.SO3(jnp.broadcast_to(T.rotation().wxyz[0], (20, 4))), T.translation())
    v = synthetic_views(jax.random.PRNGKey(4), cam, obj, T, noise_px=NOISE)
    assert bool(jnp.all(v.mask))
    with pytest.raises(DegenerateError, match="parallel"):
        calibrate_pinhole(obj, np.asarray(v.image_points), image_size=(640, 480))


def test_losses_are_smooth_at_zero_and_consistent():
    for loss in (HuberLoss(delta=1.0), CauchyLoss(delta=1.0)):
        g = jax.grad(lambda r: loss(r))(0.0)
        assert float(g) == pytest.approx(1.0)
        r = jnp.linspace(-5, 5, 41)
        np.testing.assert_allclose(np.asarray(loss(r) ** 2), np.asarray(loss.rho(r * r)), rtol=1e-12, atol=1e-12)
        fd = (loss(1e-4) - loss(-1e-4)) / 2e-4
        assert float(fd) == pytest.approx(1.0, rel=1e-6)
    # Huber is quadratic inside delta, linear growth of rho' outside
    h = HuberLoss(delta=2.0)
    assert float(h(1.5)) == pytest.approx(1.5)
    assert float(h.rho(jnp.asarray(16.0))) == pytest.approx(2 * 2 * 4 - 4)


@pytest.mark.slow
def test_huber_resists_outliers(problem):
    _, obj, img, views = problem
    bad = img.copy()
    rng = np.random.default_rng(7)
    idx = rng.choice(img.shape[0] * img.shape[1], size=30, replace=False)
    flat = bad.reshape(-1, 2)
    flat[idx] += rng.normal(scale=15.0, size=(30, 2))
    plain = calibrate_pinhole(obj, bad, image_size=(640, 480))
    robust = calibrate_pinhole(obj, bad, image_size=(640, 480), loss=HuberLoss(delta=1.0))
    e_plain = np.abs(np.asarray(plain.params[:4]) - TRUTH[:4]).max()
    e_rob = np.abs(np.asarray(robust.params[:4]) - TRUTH[:4]).max()
    assert e_rob < 0.5 * e_plain


# -- batching and covariance coverage -------------------------------------------------------


@pytest.fixture(scope="module")
def batch_truth(problem):
    cam, obj, _, views = problem
    return obj, np.asarray(views.clean_points)


def _mc_coverage(obj, clean, key, n):
    noisy = clean[None] + NOISE * np.asarray(jax.random.normal(key, (n,) + clean.shape))
    res = calibrate_pinhole_batch(obj, noisy, image_size=(640, 480))
    e = np.asarray(res.params) - TRUTH
    cov = np.asarray(res.covariance)
    d2 = np.einsum("bi,bij,bj->b", e, np.linalg.inv(cov), e)
    return res, noisy, d2


def test_batch_matches_single_opencv_and_covariance_covers(batch_truth):
    obj, clean = batch_truth
    res, noisy, d2 = _mc_coverage(obj, clean, jax.random.PRNGKey(11), 64)
    single = calibrate_pinhole(obj, noisy[5], image_size=(640, 480))
    np.testing.assert_allclose(np.asarray(res.params[5]), np.asarray(single.params), rtol=1e-6, atol=1e-8)
    assert bool(jnp.all(res.converged))
    assert int(np.max(np.asarray(res.num_steps))) <= 10
    # the vmapped batch (default mode) gives cv2.calibrateCamera's RMS and parameters per problem
    for b in range(0, 64, 8):
        rms_cv, p_cv = _cv2_calibrate(obj, noisy[b])
        assert abs(float(res.rms_px[b]) - rms_cv) < 1e-4, (b, float(res.rms_px[b]), rms_cv)
        z = np.abs(p_cv - np.asarray(res.params[b])) / np.asarray(res.stddev[b])
        assert np.all(z < 0.05), (b, z)
    cover = float(np.mean(d2 < CHI2_9_95))
    # 64 trials: binomial std 2.7 % about 95 %
    assert 0.85 <= cover <= 1.0, cover


@pytest.mark.slow
def test_covariance_coverage_256_trials(batch_truth):
    obj, clean = batch_truth
    d2 = np.concatenate([_mc_coverage(obj, clean, jax.random.PRNGKey(100 + i), 64)[2] for i in range(4)])
    cover = float(np.mean(d2 < CHI2_9_95))
    assert 0.90 <= cover <= 0.99, cover
