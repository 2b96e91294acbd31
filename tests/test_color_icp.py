"""Colour-constrained ICP: ground truth on textured synthetic corridors, colour vs geometry-only on
a repetitive corridor (the along-corridor slide), Open3D's colored ICP on the same pair, the
cKDTree candidate lists vs brute-force NumPy, gradients vs finite differences, vmap == loop,
float32, and bad input / failure codes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jfusion._bench._color_icp import corridor_pair, open3d_colored_icp
from jfusion.color import rgb_to_yiq
from jfusion.errors import InputError, NonFiniteError, ShapeError
from jfusion.geometry import SE3, se3_from_matrix
from jfusion.losses import SquaredLoss
from jfusion.registration import RESULTS, ColorICPConfig, color_icp, knn_candidates

CFG = ColorICPConfig()
GEO = ColorICPConfig(use_color=False)
N = 6000


def _args(pair, dtype=jnp.float64):
    return (
        jnp.asarray(pair["source_xyz"], dtype),
        rgb_to_yiq(jnp.asarray(pair["source_rgb"], dtype)),
        jnp.asarray(pair["target_xyz"], dtype),
        rgb_to_yiq(jnp.asarray(pair["target_rgb"], dtype)),
    )


def _errors(T: SE3, T_true: np.ndarray):
    E = np.linalg.inv(T_true) @ np.asarray(T.as_matrix())
    ang = np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(np.asarray(T.translation()) - T_true[:3, 3])), float(ang)


def _init(T_true, along=0.0, dx=(0.0, 0.0, 0.0), yaw=0.0):
    M = T_true.copy()
    c, s = np.cos(yaw), np.sin(yaw)
    M[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ M[:3, :3]
    M[:3, 3] += np.asarray(dx) + np.array([-along, 0, 0])
    return se3_from_matrix(jnp.asarray(M))


@pytest.fixture(scope="module")
def closed_pair():
    """Corridor with an end wall (geometry fully constrained), motion known."""
    return corridor_pair(N, slide=0.25, side=0.03, yaw=0.02, end_wall=True, seed=3)


@pytest.fixture(scope="module")
def slide_pair():
    """Open corridor: two long parallel walls + floor, slid 0.3 m along its axis."""
    return corridor_pair(N, slide=0.3, seed=4)


def test_ground_truth_recovered(closed_pair):
    init = _init(closed_pair["T"], dx=(0.03, -0.02, 0.01), yaw=np.radians(1.5))
    res = color_icp(*_args(closed_pair), init=init, config=CFG)
    t_err, r_err = _errors(res.T, closed_pair["T"])
    assert res.message == "success", res.message
    assert t_err < 2e-3 and r_err < 0.05, (t_err, r_err)
    assert 0.8 < float(res.fitness) <= 1.0
    assert 0.0 < float(res.rmse) < 0.07  # point distances: about half the sample spacing
    assert int(res.n_pairs) == round(float(res.fitness) * N)


def test_colour_beats_geometry_on_repetitive_corridor(slide_pair):
    """The key test: geometry alone cannot see an along-corridor error; colour recovers it."""
    init = _init(slide_pair["T"], along=0.08)
    geo = color_icp(*_args(slide_pair), init=init, config=GEO)
    col = color_icp(*_args(slide_pair), init=init, config=CFG)
    t_geo, _ = _errors(geo.T, slide_pair["T"])
    t_col, r_col = _errors(col.T, slide_pair["T"])
    assert t_geo > 0.04, t_geo  # geometry stays (most of) the 8 cm off along the corridor
    assert t_col < 5e-3 and r_col < 0.05, (t_col, r_col)
    assert t_col < 0.1 * t_geo
    # with the continuous colour-gradient term as well
    cg = color_icp(*_args(slide_pair), init=init, config=ColorICPConfig(color_gradient_weight=0.03))
    t_cg, _ = _errors(cg.T, slide_pair["T"])
    assert t_cg < 0.1 * t_geo, (t_cg, t_geo)
    # the error is along the corridor axis (x), not across it
    assert abs(float(geo.T.translation()[0]) - slide_pair["T"][0, 3]) > 0.9 * t_geo


def test_against_open3d_colored_icp(slide_pair):
    pytest.importorskip("open3d")
    init = _init(slide_pair["T"], along=0.08)
    col = color_icp(*_args(slide_pair), init=init, config=CFG)
    T_o3d, _ = open3d_colored_icp(slide_pair, np.asarray(init.as_matrix()))
    t_col, r_col = _errors(col.T, slide_pair["T"])
    t_o3d, r_o3d = _errors(se3_from_matrix(jnp.asarray(T_o3d)), slide_pair["T"])
    assert t_col <= t_o3d + 5e-4, (t_col, t_o3d)
    assert r_col <= r_o3d + 0.01, (r_col, r_o3d)


def test_knn_candidates_vs_brute_force():
    rng = np.random.default_rng(0)
    q = rng.uniform(0, 1, (300, 3))
    p = rng.uniform(0, 1, (500, 3))
    pm = rng.random(500) > 0.2
    qm = rng.random(300) > 0.1
    k, radius = 5, 0.15
    idx, dist = knn_candidates(jnp.asarray(q), jnp.asarray(p), k=k, radius=radius, query_mask=jnp.asarray(qm),
                               point_mask=jnp.asarray(pm))
    idx, dist = np.asarray(idx), np.asarray(dist)
    D = np.linalg.norm(q[:, None] - p[None], axis=-1)
    D[:, ~pm] = np.inf
    order = np.argsort(D, axis=1)[:, :k]
    Dk = np.take_along_axis(D, order, 1)
    want_idx = np.where(Dk <= radius, order, 500)
    want_d = np.where(Dk <= radius, Dk, np.inf)
    np.testing.assert_array_equal(idx[qm], want_idx[qm])
    np.testing.assert_allclose(dist[qm], want_d[qm], rtol=1e-12)
    assert np.all(idx[~qm] == 500) and np.all(np.isinf(dist[~qm]))
    # under jit and vmap (a batch of two target clouds)
    f = jax.jit(jax.vmap(lambda pp: knn_candidates(jnp.asarray(q), pp, k=k, radius=radius)[0]))
    out = np.asarray(f(jnp.stack([jnp.asarray(p), jnp.asarray(p[::-1])])))
    D2 = np.linalg.norm(q[:, None] - p[None], axis=-1)
    assert np.all(out[0][:, 0][np.min(D2, 1) <= radius] == np.argmin(D2, 1)[np.min(D2, 1) <= radius])
    assert np.all((499 - out[1][:, 0])[np.min(D2, 1) <= radius] == np.argmin(D2, 1)[np.min(D2, 1) <= radius])


# exact gradients: no IRLS reweighting, no adaptive distance rule, no fitted colour gradients
GRAD_CFG = ColorICPConfig(loss=SquaredLoss(), distance_k_sigma=None, color_gradient_weight=0.0)


@pytest.fixture(scope="module")
def small_pair():
    return corridor_pair(1500, slide=0.2, end_wall=True, seed=7)


def test_gradient_matches_finite_differences(small_pair):
    """d/ds of a scalar of the result (pose log and rmse) when the target, the source or the
    initial pose move by s along a random direction, against central differences."""
    src, sc, tgt, tc = _args(small_pair)
    init = _init(small_pair["T"], dx=(0.01, 0.0, 0.0))
    rng = np.random.default_rng(1)
    ut = jnp.asarray(rng.standard_normal(tgt.shape))
    us = jnp.asarray(rng.standard_normal(src.shape))
    ui = jnp.asarray([1.0, 0.0, 0.0, 0.0, 0.0, 0.5])
    v = jnp.asarray(rng.standard_normal(6))

    def f(s):
        res = color_icp(src + s[1] * us, sc, tgt + s[0] * ut, tc, init=init @ SE3.exp(s[2] * ui), config=GRAD_CFG)
        return jnp.sum(res.T.log() * v) + res.rmse

    g = np.asarray(jax.grad(f)(jnp.zeros(3)))
    assert np.all(np.isfinite(g))
    eps = 1e-7  # small enough that no pair changes (the pairs are piecewise constant)
    fd = np.array([(f(eps * e) - f(-eps * e)) / (2 * eps) for e in np.eye(3)])
    assert abs(g[0]) > 1e-2 and abs(g[1]) > 1e-2, g
    np.testing.assert_allclose(g[:2], fd[:2], rtol=1e-4)
    # the initial pose: for fixed pairs the minimiser does not depend on it — both are ~0
    assert abs(g[2]) < 1e-8 and abs(fd[2]) < 1e-5, (g[2], fd[2])


def test_vmap_matches_loop_and_float32(small_pair):
    pairs = [small_pair, corridor_pair(1500, slide=0.2, end_wall=True, seed=8)]
    args = [_args(p, jnp.float32) for p in pairs]
    inits = [_init(p["T"], dx=(0.01, 0.0, 0.0)) for p in pairs]
    batched = jax.vmap(lambda a, b, c, d, T: color_icp(a, b, c, d, init=T, config=CFG))(
        *[jnp.stack(x) for x in zip(*args)], jax.tree.map(lambda *x: jnp.stack(x).astype(jnp.float32), *inits))
    for i, (a, p) in enumerate(zip(args, pairs)):
        one = color_icp(*a, init=jax.tree.map(lambda x: x.astype(jnp.float32), inits[i]), config=CFG)
        assert one.T.wxyz_xyz.dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(batched.T.wxyz_xyz[i]), np.asarray(one.T.wxyz_xyz), atol=2e-5)
        assert int(batched.code[i]) == int(one.code)
        t_err, r_err = _errors(one.T, p["T"])
        assert t_err < 5e-3 and r_err < 0.1, (t_err, r_err)


@pytest.mark.slow  # two gradient compiles: ~40 s of CPU
def test_vmap_gradients_match_per_pair(small_pair):
    """Under vmap the ICP loop runs pair after pair (sequential batching rule); the derivative of
    the batched result must still be each pair's own derivative."""
    pairs = [small_pair, corridor_pair(1500, slide=0.2, end_wall=True, seed=8)]
    args = [jnp.stack(x) for x in zip(*[_args(p) for p in pairs])]
    inits = jax.tree.map(lambda *x: jnp.stack(x), *[_init(p["T"], dx=(0.01, 0.0, 0.0)) for p in pairs])
    ut = jnp.asarray(np.random.default_rng(2).standard_normal(args[2].shape))

    def f(s, src, sc, tgt, tc, T0, u):
        res = color_icp(src, sc, tgt + s * u, tc, init=T0, config=GRAD_CFG)
        return jnp.sum(res.T.log()) + res.rmse

    g = jax.jit(jax.vmap(jax.grad(f), in_axes=(None, 0, 0, 0, 0, 0, 0)))(0.0, *args, inits, ut)
    one = jax.jit(jax.grad(f))
    want = [one(0.0, *[x[i] for x in args], jax.tree.map(lambda x: x[i], inits), ut[i]) for i in range(2)]
    assert np.all(np.abs(np.asarray(want)) > 1e-3), want
    np.testing.assert_allclose(np.asarray(g), np.asarray(want), rtol=1e-9)


def test_moment_matrix_is_the_cost():
    """zᵀ M z of the per-point quadratics is the pose step's cost (point-to-plane mix, point-to-point,
    colour rows) at a random pose, and the 6 × 6 information is Σ Jᵀ P J with J = ∂(exp(δ) a)/∂δ."""
    from jfusion.registration._color_icp import _information, _moment_matrix, _quadratics, _z

    rng = np.random.default_rng(3)
    n = 40
    a, b = jnp.asarray(rng.standard_normal((n, 3))), jnp.asarray(rng.standard_normal((n, 3)))
    nrm = jnp.asarray(rng.standard_normal((n, 3)))
    nrm = nrm / jnp.linalg.norm(nrm, axis=-1, keepdims=True)
    w, o = jnp.asarray(rng.random(n)), jnp.asarray(rng.standard_normal((n, 3)))
    g = jnp.asarray(rng.standard_normal((n, 3, 3)))
    wc = w[:, None] * jnp.asarray([0.1, 1.0, 1.0])[None]
    delta = jnp.asarray(rng.standard_normal(6)) * 0.3
    y = jnp.asarray(SE3.exp(delta) @ a)
    e = y - b
    for cfg in (CFG, ColorICPConfig(point_to_plane=False)):
        beta = cfg.tangential_weight if cfg.point_to_plane else 1.0
        geo = jnp.sum(w * ((1 - beta) * jnp.sum(nrm * e, -1) ** 2 + beta * jnp.sum(e * e, -1)))
        col = jnp.sum(wc * (jnp.einsum("nci,ni->nc", g, y) + o) ** 2)
        P, v, q = _quadratics(b, nrm, w, cfg, colour=(g, o, wc))
        cost = _z(delta) @ _moment_matrix(a, P, v, q) @ _z(delta)
        np.testing.assert_allclose(float(cost), float(geo + col), rtol=1e-12)
        P = _quadratics(b, nrm, w, cfg)[0]
        Pm = jnp.asarray([[P[m] for m in row] for row in ((0, 1, 2), (1, 3, 4), (2, 4, 5))])  # (3, 3, n)
        J = jax.vmap(jax.jacfwd(lambda d, p: SE3.exp(d) @ p), in_axes=(None, 0))(jnp.zeros(6), a)
        np.testing.assert_allclose(np.asarray(_information(a, P)), np.asarray(jnp.einsum("nki,kln,nlj->ij", J, Pm, J)),
                                   atol=1e-12)


def test_point_to_point(closed_pair):
    """Pure point-to-point (the paper's residual): pairs of independent samples ~9 cm apart, so a
    few mm instead of the hybrid's sub-mm."""
    cfg = ColorICPConfig(point_to_plane=False)
    init = _init(closed_pair["T"], dx=(0.03, -0.02, 0.01), yaw=np.radians(1.5))
    res = color_icp(*_args(closed_pair), init=init, config=cfg)
    t_err, r_err = _errors(res.T, closed_pair["T"])
    assert res.message == "success", res.message
    assert t_err < 3e-3 and r_err < 0.07, (t_err, r_err)


def test_bad_input_and_failure_codes(small_pair):
    src, sc, tgt, tc = _args(small_pair)
    with pytest.raises(ShapeError, match="source_xyz"):
        color_icp(src[:, :2], sc, tgt, tc)
    with pytest.raises(ShapeError, match="target_yiq"):
        color_icp(src, sc, tgt, tc[:-1])
    with pytest.raises(ShapeError, match="source_xyz"):
        color_icp(src[:0], sc[:0], tgt, tc)
    with pytest.raises(ShapeError, match="target_mask"):
        color_icp(src, sc, tgt, tc, target_mask=jnp.ones(3, bool))
    bad = src.at[5, 1].set(jnp.nan)
    with pytest.raises(NonFiniteError, match="source"):
        color_icp(bad, sc, tgt, tc)
    with pytest.raises(InputError, match="init"):
        color_icp(src, sc, tgt, tc, init=np.eye(4))
    with pytest.raises(InputError, match="max_distance"):
        ColorICPConfig(max_distance=0.0)
    init = _init(small_pair["T"], dx=(0.01, 0.0, 0.0))
    # a NaN in a masked-out row is allowed (padding)
    mask = jnp.ones(src.shape[0], bool).at[5].set(False)
    ok = color_icp(bad, sc, tgt, tc, init=init, source_mask=mask, config=GRAD_CFG)
    assert ok.message == "success" and np.all(np.isfinite(np.asarray(ok.T.wxyz_xyz)))
    # nothing valid: empty_input, init returned
    none = color_icp(src, sc, tgt, tc, init=init, target_mask=jnp.zeros(tgt.shape[0], bool), config=GRAD_CFG)
    assert int(none.code) == RESULTS.empty_input and not bool(none.converged)
    np.testing.assert_array_equal(np.asarray(none.T.wxyz_xyz), np.asarray(init.wxyz_xyz))
    # no correspondences (clouds 10 m apart): no_overlap, init returned, never NaN
    far = color_icp(src, sc, tgt + 10.0, tc, init=init, config=GRAD_CFG)
    assert int(far.code) == RESULTS.no_overlap and int(far.n_pairs) == 0
    np.testing.assert_array_equal(np.asarray(far.T.wxyz_xyz), np.asarray(init.wxyz_xyz))
    assert np.isfinite(float(far.rmse)) and float(far.fitness) == 0.0


def test_result_independent_of_point_order(small_pair):
    """The clouds are re-sorted spatially inside (cell order for the KD-tree's memory locality):
    shuffling the input points, with a masked-out NaN row, must not change the registration."""
    src, sc, tgt, tc = _args(small_pair)
    init = _init(small_pair["T"], dx=(0.01, 0.0, 0.0))
    smask = jnp.ones(src.shape[0], bool).at[7].set(False)
    src = src.at[7].set(jnp.nan)
    ref = color_icp(src, sc, tgt, tc, init=init, source_mask=smask, config=GRAD_CFG)
    rng = np.random.default_rng(5)
    ps, pt = rng.permutation(src.shape[0]), rng.permutation(tgt.shape[0])
    shuf = color_icp(src[ps], sc[ps], tgt[pt], tc[pt], init=init, source_mask=smask[ps], config=GRAD_CFG)
    assert ref.message == "success" and int(shuf.n_pairs) == int(ref.n_pairs)
    np.testing.assert_allclose(np.asarray(shuf.T.wxyz_xyz), np.asarray(ref.T.wxyz_xyz), atol=1e-9)
    np.testing.assert_allclose(float(shuf.rmse), float(ref.rmse), rtol=1e-9)
    t_err, _ = _errors(ref.T, small_pair["T"])
    assert t_err < 5e-3, t_err
