"""ncc against OpenCV's box-filter NCC and brute-force windows; masks, floors, invariances."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jfusion.errors import DTypeError, InputError, ShapeError
from jfusion.kernels import NO_EVIDENCE, ncc, ncc_batch

H, W = 30, 40


def _pair(seed=0, h=H, w=W):
    rng = np.random.default_rng(seed)
    a = cv2.GaussianBlur(rng.random((h, w)), (0, 0), 1.0)
    b = 0.6 * a + 0.4 * cv2.GaussianBlur(rng.random((h, w)), (0, 0), 1.0) + 0.1
    return a, b


def opencv_ncc(a, b, k, var_floor=1e-4, need=None):
    """NCC from cv2.boxFilter sums (zero border, per-pixel counts), float64."""
    box = lambda x: cv2.boxFilter(x, cv2.CV_64F, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)  # noqa: E731
    n = box(np.ones_like(a))
    sa, sb, saa, sbb, sab = box(a), box(b), box(a * a), box(b * b), box(a * b)
    mu_a, mu_b = sa / n, sb / n
    va, vb = saa / n - mu_a**2, sbb / n - mu_b**2
    cov = sab / n - mu_a * mu_b
    need = (k * k + 1) // 2 if need is None else need
    ok = (n >= need) & (va > var_floor) & (vb > var_floor)
    return np.where(ok, cov / np.sqrt(np.where(ok, va * vb, 1.0)), 0.0), ok


def brute_ncc(a, b, k, valid, var_floor=1e-4, need=None):
    """Explicit windows, valid pixels only."""
    r = k // 2
    need = (k * k + 1) // 2 if need is None else need
    out = np.zeros(a.shape)
    ev = np.zeros(a.shape, bool)
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            sl = (slice(max(i - r, 0), i + r + 1), slice(max(j - r, 0), j + r + 1))
            m = valid[sl]
            if m.sum() < need:
                continue
            x, y = a[sl][m], b[sl][m]
            va, vb = x.var(), y.var()
            if va > var_floor and vb > var_floor:
                ev[i, j] = True
                out[i, j] = np.mean((x - x.mean()) * (y - y.mean())) / np.sqrt(va * vb)
    return out, ev


@pytest.mark.parametrize("k", [3, 7, 11])
def test_matches_opencv_box_filter(k):
    a, b = _pair(1)
    res = ncc(jnp.asarray(a), jnp.asarray(b), window=k)
    ref, ok = opencv_ncc(a, b, k)
    np.testing.assert_array_equal(np.asarray(res.evidence), ok)
    np.testing.assert_allclose(np.asarray(res.ncc), ref, atol=1e-10)
    assert ok.mean() > 0.9


def test_masked_matches_brute_force():
    a, b = _pair(2)
    rng = np.random.default_rng(3)
    valid = rng.random(a.shape) > 0.25
    valid[5:12, 10:20] = False  # a hole: windows inside it have too few pixels
    a_bad = np.where(valid, a, np.nan)  # invalid pixels must never be read into the sums
    res = ncc(jnp.asarray(a_bad), jnp.asarray(b), window=7, valid=jnp.asarray(valid))
    ref, ev = brute_ncc(a, b, 7, valid)
    np.testing.assert_array_equal(np.asarray(res.evidence), ev)
    np.testing.assert_allclose(np.asarray(res.ncc), ref, atol=1e-10)
    assert not bool(res.evidence[8, 15]) and ev.mean() > 0.5
    assert np.all(np.isfinite(np.asarray(res.score)))


def test_flat_regions_have_no_evidence_not_low_ncc():
    a, b = _pair(4)
    b = b.copy()
    b[:, :15] = 0.5  # flat in the warped image: no texture, no verdict
    res = ncc(jnp.asarray(a), jnp.asarray(b), window=7)
    assert not np.any(np.asarray(res.evidence)[:, :12])
    np.testing.assert_array_equal(np.asarray(res.score)[:, :12], NO_EVIDENCE)
    np.testing.assert_array_equal(np.asarray(res.ncc)[:, :12], 0.0)
    assert np.asarray(res.evidence)[:, 20:].mean() > 0.9


def test_identical_and_inverted_images():
    a, _ = _pair(5)
    r1 = ncc(jnp.asarray(a), jnp.asarray(a))
    r2 = ncc(jnp.asarray(a), jnp.asarray(1.0 - a))
    ev = np.asarray(r1.evidence)
    np.testing.assert_allclose(np.asarray(r1.ncc)[ev], 1.0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(r2.ncc)[ev], -1.0, atol=1e-9)


@settings(max_examples=15, deadline=None)
@given(
    alpha=st.floats(0.2, 5.0) | st.floats(-5.0, -0.2),
    beta=st.floats(-3.0, 3.0),
    seed=st.integers(0, 3),
)
def test_range_and_affine_invariance(alpha, beta, seed):
    a, b = _pair(seed)
    # a tiny variance floor: the invariance is of the NCC itself (the floor is absolute by design)
    base = ncc(jnp.asarray(a), jnp.asarray(b), var_floor=1e-10)
    moved = ncc(jnp.asarray(a), jnp.asarray(alpha * b + beta), var_floor=1e-10)
    s = np.asarray(base.score)
    assert np.all((s == NO_EVIDENCE) | ((s >= -1.0) & (s <= 1.0)))
    ev = np.asarray(base.evidence) & np.asarray(moved.evidence)
    assert ev.mean() > 0.95
    np.testing.assert_allclose(np.asarray(moved.ncc)[ev], np.sign(alpha) * np.asarray(base.ncc)[ev], atol=1e-8)


def test_float32_precision_on_offset_images():
    # large mean, small contrast: the case where raw float32 sums of squares lose the variance
    a, b = _pair(6, 60, 80)
    a32, b32 = (200.0 + 20 * a).astype(np.float32), (180.0 + 20 * b).astype(np.float32)
    r64 = ncc(jnp.asarray(a32, jnp.float64), jnp.asarray(b32, jnp.float64))
    r32 = ncc(jnp.asarray(a32), jnp.asarray(b32))
    assert r32.score.dtype == jnp.float32
    ev = np.asarray(r64.evidence)
    np.testing.assert_allclose(np.asarray(r32.ncc)[ev], np.asarray(r64.ncc)[ev], atol=2e-4)


def _score(b, a, valid):
    res = ncc(a, b, valid=valid)
    return jnp.sum(res.ncc) / jnp.maximum(jnp.sum(res.evidence), 1)


def test_gradient_finite_with_masks_and_matches_fd():
    a, b = _pair(7)
    valid = np.ones(a.shape, bool)
    valid[:, :8] = False
    bj = jnp.asarray(np.where(valid, b, np.nan))
    gb = jax.grad(_score)(bj, jnp.asarray(a), jnp.asarray(valid))
    assert np.all(np.isfinite(np.asarray(gb)))
    np.testing.assert_array_equal(np.asarray(gb)[:, :8], 0.0)
    # directional finite difference on valid pixels
    v = np.random.default_rng(8).normal(size=a.shape) * valid
    eps = 1e-6
    bb = jnp.asarray(b)
    fd = (float(_score(bb + eps * v, jnp.asarray(a), jnp.asarray(valid))) - float(_score(bb - eps * v, jnp.asarray(a), jnp.asarray(valid)))) / (2 * eps)
    g_ = jax.grad(_score)(bb, jnp.asarray(a), jnp.asarray(valid))
    np.testing.assert_allclose(float(jnp.sum(g_ * v)), fd, rtol=1e-5)


def test_eager_jit_vmap_agree():
    pairs = [_pair(s) for s in range(3)]
    A = jnp.asarray(np.stack([p[0] for p in pairs]))
    B = jnp.asarray(np.stack([p[1] for p in pairs]))
    vm = jax.vmap(lambda a, b: ncc(a, b, window=5).score)(A, B)
    lm = jax.lax.map(lambda ab: ncc(ab[0], ab[1], window=5).score, (A, B))
    inner = jax.jit(lambda a, b: ncc(a, b, window=5).score)
    for i in range(3):
        e = ncc(A[i], B[i], window=5).score
        np.testing.assert_allclose(np.asarray(vm[i]), np.asarray(e), atol=1e-12)
        np.testing.assert_allclose(np.asarray(lm[i]), np.asarray(e), atol=1e-12)
        np.testing.assert_allclose(np.asarray(inner(A[i], B[i])), np.asarray(e), atol=1e-12)


def test_vmap_rule_masks_mixed_axes_and_gradients():
    """The batching rule (a loop over pairs on a CPU) against per-pair calls: masked, with only
    some arguments batched, and under jax.grad (vmap of grad and grad of vmap)."""
    pairs = [_pair(s, 20, 24) for s in range(3)]
    A = jnp.asarray(np.stack([p[0] for p in pairs]))
    B = jnp.asarray(np.stack([p[1] for p in pairs]))
    M = jnp.asarray(np.random.default_rng(3).random(A.shape) > 0.2)
    floors = jnp.asarray([1e-4, 3e-3, 1e-2])

    def one(a, b, m, v):
        return ncc(a, b, window=5, valid=m, var_floor=v).score

    def loss(b, a, m):
        return jnp.sum(ncc(a, b, window=5, valid=m).ncc)

    vm = jax.jit(jax.vmap(one, in_axes=(0, 0, 0, None))).lower(A, B, M, 1e-4).compile()
    assert ("while" in vm.as_text()) == (jax.default_backend() == "cpu")
    batched = vm(A, B, M, 1e-4)
    mixed = jax.jit(jax.vmap(one, in_axes=(0, None, None, 0)))(A, B[0], M[0], floors)
    grad = jax.jit(jax.grad(loss))
    vg = jax.jit(jax.vmap(jax.grad(loss)))(B, A, M)
    gv = jax.jit(jax.grad(lambda X: jnp.sum(jax.vmap(loss)(X, A, M))))(B)
    single = jax.jit(one)
    for i in range(3):
        np.testing.assert_allclose(np.asarray(batched[i]), np.asarray(single(A[i], B[i], M[i], 1e-4)), atol=1e-12)
        np.testing.assert_allclose(np.asarray(mixed[i]), np.asarray(single(A[i], B[0], M[0], floors[i])), atol=1e-12)
        g = np.asarray(grad(B[i], A[i], M[i]))
        assert np.abs(g).max() > 0
        np.testing.assert_allclose(np.asarray(vg[i]), g, atol=1e-10)
        np.testing.assert_allclose(np.asarray(gv[i]), g, atol=1e-10)


def _same_scores(got, want):
    """Scores equal but for float rounding (on a CPU top-level ``ncc`` and ``ncc_batch`` calls run
    builds for 512-bit vectors, which move a few roundings), with the same evidence."""
    got, want = np.asarray(got), np.asarray(want)
    np.testing.assert_array_equal(got >= -1.0, want >= -1.0)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)


def test_ncc_batch_equals_vmap_and_reuses_its_output():
    """``ncc_batch`` gives ``vmap(ncc)``'s scores (plain and masked), with ``out`` writes them into
    that buffer (donated: the array passed is consumed), and works inside a caller's ``jit``."""
    pairs = [_pair(s) for s in range(3)]
    A = jnp.asarray(np.stack([p[0] for p in pairs]))
    B = jnp.asarray(np.stack([p[1] for p in pairs]))
    M = jnp.asarray(np.random.default_rng(3).random(A.shape) > 0.2)
    vm = jax.vmap(lambda a, b: ncc(a, b, window=5).score)(A, B)
    vmm = jax.vmap(lambda a, b, m: ncc(a, b, window=5, valid=m).score)(A, B, M)
    first = ncc_batch(A, B, window=5).score
    _same_scores(first, vm)
    buf = jnp.full(A.shape, 7.0, A.dtype)
    again = ncc_batch(A, B, window=5, valid=M, out=buf).score
    _same_scores(again, vmm)
    assert buf.is_deleted()  # its buffer now holds the scores
    # nested in a jit (where compiler options cannot apply): the same loop as vmap's, bit for bit
    nested = jax.jit(lambda a, b, m: ncc_batch(a, b, window=5, valid=m).score)(A, B, M)
    np.testing.assert_array_equal(np.asarray(nested), np.asarray(vmm))
    with pytest.raises(ShapeError, match="out"):
        ncc_batch(A, B, window=5, out=jnp.zeros(A.shape[1:], A.dtype))
    with pytest.raises(DTypeError, match="out"):
        ncc_batch(A, B, window=5, out=jnp.zeros(A.shape, jnp.float32 if A.dtype == jnp.float64 else jnp.float64))
    with pytest.raises(InputError, match="own"):
        ncc_batch(A, B, window=5, out=A)
    with pytest.raises(ShapeError, match="a/b"):
        ncc_batch(A[0], B[0])
    with pytest.raises(InputError, match="window"):
        ncc_batch(A, B, window=4)


def test_top_level_ncc_equals_the_traced_one():
    """A top-level call (on a CPU the 512-bit build) and the same NCC traced into a caller's jit give
    the same scores but for rounding, plain and masked."""
    a, b = (jnp.asarray(x) for x in _pair(4))
    m = jnp.asarray(np.random.default_rng(5).random(a.shape) > 0.2)
    _same_scores(ncc(a, b, window=5).score, jax.jit(lambda x, y: ncc(x, y, window=5).score)(a, b))
    _same_scores(ncc(a, b, window=5, valid=m).score,
                 jax.jit(lambda x, y, v: ncc(x, y, window=5, valid=v).score)(a, b, m))
    # constants closed over by a caller's jit: concrete arguments, but a nested call all the same
    # (XLA folds the constants, so the roundings differ from a call with arguments)
    want = ncc(a, b, window=5).score
    _same_scores(jax.jit(lambda: ncc(a, b, window=5).score)(), want)
    _same_scores(jax.jit(lambda: ncc_batch(a[None], b[None], window=5).score)()[0], want)


def test_bad_inputs_raise():
    a, b = _pair(0)
    with pytest.raises(InputError, match="window"):
        ncc(a, b, window=4)
    with pytest.raises(ShapeError, match="a/b"):
        ncc(a, b[:-1])
    with pytest.raises(ShapeError, match="valid"):
        ncc(a, b, valid=np.ones((3, 3), bool))
    with pytest.raises(InputError, match="min_valid"):
        ncc(a, b, window=3, min_valid=10)


def test_uint8_images():
    a, b = _pair(9)
    a8, b8 = (a * 255).astype(np.uint8), (b * 255).astype(np.uint8)
    res = ncc(jnp.asarray(a8), jnp.asarray(b8), var_floor=1.0)
    ref, ok = opencv_ncc(a8.astype(float), b8.astype(float), 7, var_floor=1.0)
    np.testing.assert_allclose(np.asarray(res.ncc)[ok], ref[ok], atol=1e-4)
