"""Windowed zero-mean normalised cross-correlation at every pixel, by separable box filters.

For the window Ω(p) of k × k pixels around p and the valid pixels m in it (n = Σ m),

    μ_a = Σ m a / n,   σ²_a = Σ m a² / n − μ_a²   (likewise for b),
    c_ab = Σ m a b / n − μ_a μ_b,   NCC(p) = c_ab / sqrt(σ²_a σ²_b)  ∈ [−1, 1].

The five (six with a mask) window sums are two 1D passes of k taps (vertical, then horizontal) over
zero-padded images: pixels outside the image count as invalid, so border windows use the pixels
they have. A window has **evidence** when n ≥ ``min_valid`` and both variances exceed
``var_floor``; elsewhere the NCC is undefined (flat texture, too few pixels) and reported as "no
evidence", which callers must not read as "inconsistent".

Performance (640×480, 7×7, float32, 2-core CPU): ~0.5–1.1 ms per pair (the host's speed varies
2×) against 1.6–2.7 ms for OpenCV's ``sepFilter2D`` formulation. The two passes are separated by a fusion barrier (see
:mod:`._fusion`); without it XLA fuses them into one k²-tap loop (17 ms). ``reduce_window`` passes
cost ~1.7 ms, summed-area tables more and lose float32 precision. The images are shifted by a
coarse mean (of every 16th pixel) before the sums so that float32 sums of squares keep their
precision. The window counts are products of per-row and per-column counts, n = n_r n_c, so the
score needs no per-pixel division for them.

**Batches**: under ``vmap`` on a CPU the pairs run one after the other (a loop that copies each
pair's score into the batch output), since a vmapped NCC materialises the five window sums of
every pair at once (400 MB for 64 pairs) and ran 4–5× slower per pair than a ``lax.map``; on other
backends ``vmap`` vectorises as usual (``lax.platform_dependent``). Derivatives (``jax.grad``,
``vmap`` of them) go through the plain vectorised form (a ``custom_jvp``), so they are unchanged.
:func:`ncc_batch` writes the same loop's scores into a donated output buffer: a fresh 79 MB batch
output costs 19,201 page faults per call on a Linux CPU, a reused one ~2,500 (the temporaries).
Called at top level on a CPU, :func:`ncc` and :func:`ncc_batch` run builds for 512-bit vectors
(:mod:`jfusion._vector_width`: 12–15 % faster on an AVX-512 CPU; the scores move by float
rounding, ≤ 2.4e-7).
Most of a pair's time is the vertical pass (7×7, 640×480, 2 cores: 0.28 of ~0.53 ms; the
horizontal pass and score 0.11, the inputs, level and pads 0.12). It is bound by loads in the core,
not by memory traffic: it scales 1.9× from one core to two, row-aligning its input took it from
0.39 to 0.28 ms, and tiling the pair into row bands that keep the five-channel intermediate in cache
did not help (dynamic and static bands of 16–240 rows, 0–60 % slower). Each of the five sums is its
own loop that reloads the k rows (XLA on a CPU does not fuse sibling outputs into one loop).

Based on: J. P. Lewis, "Fast Normalized Cross-Correlation" (1995), box-filter form; OpenCV
``matchTemplate`` ``TM_CCOEFF_NORMED``.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float

from .._vector_width import dual_jit
from ..errors import DTypeError, InputError, ShapeError
from ._fusion import fusion_barrier
from ._sample import _float_image

__all__ = ["NCCResult", "ncc", "ncc_batch", "NO_EVIDENCE"]

NO_EVIDENCE = -2.0
"""Value of :attr:`NCCResult.score` where the NCC has no evidence (outside [−1, 1])."""


class NCCResult(eqx.Module):
    """Per-pixel NCC with its evidence mask, stored as one array.

    Attributes:
        score: (H, W) NCC ∈ [−1, 1] where there is evidence, :data:`NO_EVIDENCE` (−2) elsewhere.
            One array (rather than two) keeps the kernel a single output pass; ``ncc`` and
            ``evidence`` are derived from it (and fuse into whatever consumes them under ``jit``).
    """

    score: Float[Array, "*b h w"]

    @property
    def evidence(self) -> Bool[Array, "*b h w"]:
        """Where the window had enough valid pixels and texture in both images."""
        return self.score >= -1.0

    @property
    def ncc(self) -> Float[Array, "*b h w"]:
        """The NCC, 0 where there is no evidence (use :attr:`evidence` to tell the two apart)."""
        return jnp.where(self.evidence, self.score, 0.0)


def _box_taps(x, axis: int, k: int):
    """Σ_{j<k} x[i + j] along ``axis`` (a 'valid' 1D box sum: the axis shrinks by k − 1)."""
    n = x.shape[axis] - k + 1
    s = lax.slice_in_dim(x, 0, n, axis=axis)
    for j in range(1, k):
        s = s + lax.slice_in_dim(x, j, j + n, axis=axis)
    return s


def _counts_1d(n: int, k: int, dtype):
    """Number of in-image positions in each length-k window along an axis of length n."""
    i = jnp.arange(n)
    r = k // 2
    return (jnp.minimum(i + r, n - 1) - jnp.maximum(i - r, 0) + 1).astype(dtype)


def _level(x, m):
    """A coarse mean of the valid pixels, from every 16th pixel: the shift that keeps float32
    sums of squares precise (NCC is invariant to it)."""
    xs, ms = x[::16, ::16], m[::16, ::16]
    cnt = jnp.sum(ms)
    return jnp.where(cnt > 0, jnp.sum(jnp.where(ms, xs, 0.0)) / jnp.maximum(cnt, 1), 0.0)


def _check(a, b, window, valid, min_valid, *, batch: bool = False):
    a = _float_image(a, "a")
    b = _float_image(b, "b")
    if a.ndim != 2 + batch or a.shape != b.shape:
        what = "(N, H, W) batches" if batch else "(H, W) images"
        raise ShapeError(f"a/b: expected two {what} of the same shape, got {tuple(a.shape)} and {tuple(b.shape)}")
    if not isinstance(window, int) or window < 3 or window % 2 == 0:
        raise InputError(f"window: must be an odd integer ≥ 3, got {window!r}")
    if valid is not None and tuple(valid.shape) != tuple(a.shape):
        raise ShapeError(f"valid: expected shape {tuple(a.shape)}, got {tuple(valid.shape)}")
    if min_valid is not None and not (1 <= min_valid <= window * window):
        raise InputError(f"min_valid: must be in [1, {window * window}], got {min_valid}")
    dtype = jnp.result_type(a.dtype, b.dtype)
    return a.astype(dtype), b.astype(dtype)


def ncc(
    a: Float[Array, "h w"],
    b: Float[Array, "h w"],
    *,
    window: int = 7,
    valid: Bool[Array, "h w"] | None = None,
    var_floor: float = 1e-4,
    min_valid: int | None = None,
) -> NCCResult:
    """Zero-mean NCC of ``a`` and ``b`` in a ``window`` × ``window`` window around every pixel.

    Args:
        a: (H, W) image (e.g. image 1).
        b: (H, W) image (e.g. image 2 warped into image 1's pixels).
        window: odd window side k (px).
        valid: optional (H, W) mask of usable pixels (e.g. the warp's validity); invalid pixels are
            left out of every window's statistics (their values, even NaN, are never read into
            the sums). Pixels outside the image are always invalid.
        var_floor: smallest window variance (squared intensity units) counted as texture; windows
            flatter than this in either image have no evidence. The default suits intensities in
            [0, 1] (σ = 0.01, i.e. 2.5 grey levels of 255); scale it with the square of your range.
        min_valid: fewest valid pixels a window needs for evidence; default ⌈k²/2⌉.

    Called at top level with CPU arrays, it runs a build for 512-bit vectors (on an AVX-512 CPU
    12–15 % faster, elsewhere unchanged; the scores move by float rounding, ≤ 2.4e-7); inside a
    caller's ``jit``, ``vmap`` or ``grad`` it is traced into the caller's program as usual.

    Returns:
        :class:`NCCResult` with (H, W) ``score``, ``ncc`` and ``evidence``.

    Raises:
        ShapeError: the images differ in shape or are not 2D; ``valid`` has another shape.
        InputError: ``window`` is not an odd integer ≥ 3, or ``min_valid`` is out of range.

    Example:
        >>> res = ncc(image1, warped2, valid=warp_valid)
        >>> inconsistent = res.evidence & (res.ncc < 0.5)
    """
    return _ncc_jit(a, b, window=window, valid=valid, var_floor=var_floor, min_valid=min_valid)


def _ncc_impl(a, b, *, window: int, valid, var_floor, min_valid: int | None) -> NCCResult:
    a, b = _check(a, b, window, valid, min_valid)
    need = (window * window + 1) // 2 if min_valid is None else min_valid
    var_floor = jnp.asarray(var_floor, a.dtype)
    if valid is None:
        score = _batched(window, need, False)(a, b, var_floor)
    else:
        score = _batched(window, need, True)(a, b, var_floor, valid.astype(bool))
    return NCCResult(score=score)


_ncc_jit = dual_jit(_ncc_impl, static_argnames=("window", "min_valid"))


def _ncc_into_impl(out, a, b, valid, var_floor, *, window: int, need: int):
    masked = valid is not None
    args = (a, b, var_floor) + ((valid,) if masked else ())
    return _over_pairs(_plain(window, need, masked), out, args, (True, True, False) + ((True,) if masked else ()))


_ncc_into = dual_jit(_ncc_into_impl, static_argnames=("window", "need"), donate_argnames=("out",))


def ncc_batch(
    a: Float[Array, "n h w"],
    b: Float[Array, "n h w"],
    *,
    window: int = 7,
    valid: Bool[Array, "n h w"] | None = None,
    var_floor: float = 1e-4,
    min_valid: int | None = None,
    out: Float[Array, "n h w"] | None = None,
) -> NCCResult:
    """:func:`ncc` of N image pairs, into a reusable output: for batches evaluated again and again.

    ``jax.vmap(ncc)`` returns a fresh (N, H, W) array per call, and on a Linux CPU the first touch
    of a fresh allocation that large costs a page fault per 4 kB (19,201 per call for 64 maps of
    640×480, ~0.4 ms per pair). With ``out`` — an array of the scores' shape and dtype that the
    caller no longer needs, such as the previous call's ``score`` — the scores are written into
    its buffer (donated: ``out`` must not be used afterwards, nor be ``a``, ``b`` or ``valid``).
    The pairs run one after the other, as under ``vmap`` on a CPU. Called at top level with CPU
    arrays, the loop is compiled for 512-bit vectors like a top-level :func:`ncc`, so the scores
    equal ``vmap(ncc)``'s but for float rounding (≤ 2.4e-7 measured); inside a caller's ``jit``
    (where compiler options do not apply) they equal them bit for bit. For derivatives use
    ``jax.vmap(ncc)`` (its gradients are the tested ones).

    Args:
        a, b: (N, H, W) images.
        window, valid, var_floor, min_valid: as for :func:`ncc` (``valid`` batched like the images).
        out: ``None`` (a new array) or the (N, H, W) buffer to write into.

    Returns:
        :class:`NCCResult` with (N, H, W) ``score``.

    Raises:
        ShapeError: images of different or non-(N, H, W) shapes, ``valid`` or ``out`` of another
            shape; DTypeError: ``out`` of another dtype than the scores; InputError: as :func:`ncc`,
            or ``out`` is one of the inputs.

    Example:
        >>> res = ncc_batch(images1, warped2)
        >>> res = ncc_batch(images1, warped3, out=res.score)   # reuses the buffer
    """
    a, b = _check(a, b, window, valid, min_valid, batch=True)
    dtype = a.dtype
    if out is None:
        out = jnp.zeros(a.shape, dtype)
    else:
        if any(out is x for x in (a, b, valid)):
            raise InputError("out: must be a buffer of its own, not one of the inputs (it is overwritten)")
        if tuple(out.shape) != tuple(a.shape):
            raise ShapeError(f"out: expected shape {tuple(a.shape)}, got {tuple(out.shape)}")
        if out.dtype != dtype:
            raise DTypeError(f"out: expected dtype {dtype}, got {out.dtype}")
    need = (window * window + 1) // 2 if min_valid is None else min_valid
    valid = None if valid is None else valid.astype(bool)
    var_floor = jnp.asarray(var_floor, dtype)
    return NCCResult(score=_ncc_into(out, a, b, valid, var_floor, window=window, need=need))


def _score(
    a: Float[Array, "h w"], b: Float[Array, "h w"], var_floor: Float[Array, ""], m: Bool[Array, "h w"] | None,
    *, k: int, need: int,
) -> Float[Array, "h w"]:
    """The score of one pair (see :func:`ncc`); ``m`` is the valid mask or None. The score is
    materialised (a fusion barrier): consumers (thresholds, 3×3 counts) must not each recompute
    the horizontal pass, and in the CPU batch loop the barrier keeps the score a fusion of its own,
    which XLA runs on all threads, whereas fused into the loop's in-place update it ran on one
    (640×480, 2 cores: 0.70 → 0.63 ms per pair for 7×7, 0.91 → 0.75 for 11×11, before the row
    alignment below)."""
    r = k // 2
    h, w = a.shape
    dtype = a.dtype
    # zero border of r pixels, and the padded rows widened to a multiple of 16 floats (64 bytes)
    # so that the vertical pass's k row taps of a vector share one alignment: with rows of
    # w + 2r = 646 floats, loads split across cache lines (7×7 pass: 0.39 ms instead of 0.28)
    wp = -(-(w + 2 * r) // 16) * 16
    pad = ((r, r), (r, wp - w - r))
    if m is None:
        # coarse means of every 16th pixel (both images in one reduction)
        lv = jnp.mean(jnp.stack([a[::16, ::16], b[::16, ::16]]), axis=(1, 2))
        a = a - lv[0]
        b = b - lv[1]
        ap, bp = jnp.pad(a, pad), jnp.pad(b, pad)
        chans = (ap, bp, ap * ap, bp * bp, ap * bp)
    else:
        a = jnp.where(m, a - _level(a, m), 0.0)
        b = jnp.where(m, b - _level(b, m), 0.0)
        ap, bp, mp = jnp.pad(a, pad), jnp.pad(b, pad), jnp.pad(m.astype(dtype), pad)
        chans = (ap, bp, ap * ap, bp * bp, ap * bp, mp)
    # vertical pass (row taps) of all channels as one stacked array (one fusion, which XLA emits
    # as one loop per channel), materialised; then the horizontal pass fused with the rest
    (cols,) = fusion_barrier(jnp.stack([_box_taps(c, 0, k) for c in chans]))
    sums = [_box_taps(cols[i, :, : w + 2 * r], 1, k) for i in range(len(chans))]
    if m is None:
        # n = n_r n_c: 1/n as a product of two 1D factors, no per-pixel division
        nr, nc = _counts_1d(h, k, dtype), _counts_1d(w, k, dtype)
        has_n = nr[:, None] * nc[None, :] >= need - 0.5
        inv_n = (1.0 / nr)[:, None] * (1.0 / nc)[None, :]
    else:
        n = sums[5]
        has_n = n >= need - 0.5
        inv_n = 1.0 / jnp.where(has_n, n, 1.0)
    mu_a, mu_b = sums[0] * inv_n, sums[1] * inv_n
    var_a = sums[2] * inv_n - mu_a * mu_a
    var_b = sums[3] * inv_n - mu_b * mu_b
    cov = sums[4] * inv_n - mu_a * mu_b
    ok = has_n & (var_a > var_floor) & (var_b > var_floor)
    val = cov * lax.rsqrt(jnp.where(ok, var_a * var_b, 1.0))
    score = jnp.where(ok, jnp.clip(val, -1.0, 1.0), jnp.asarray(NO_EVIDENCE, dtype))
    (score,) = fusion_barrier(score)
    return score


def _plain(k: int, need: int, masked: bool):
    """``plain(a, b, var_floor[, m])``: the score of one pair."""

    def plain(*args):
        return _score(*args[:3], args[3] if masked else None, k=k, need=need)

    return plain


def _over_pairs(plain, out, args, in_batched):
    """The scores of a batch of pairs (``args`` batched on axis 0 where ``in_batched``). On a CPU,
    pair i after pair i − 1, each pair's materialised score copied into row i of ``out`` (a loop
    carry updated in place, so a donated ``out`` is reused); on other backends ``vmap`` (``out``
    only gives the shape)."""

    def sequential(out, *args):
        def body(i, out):
            item = [lax.dynamic_index_in_dim(x, i, 0, keepdims=False) if bt else x for x, bt in zip(args, in_batched)]
            return lax.dynamic_update_index_in_dim(out, plain(*item), i, 0)

        return lax.fori_loop(0, out.shape[0], body, out)

    def vectorised(out, *args):
        return jax.vmap(plain, in_axes=tuple(0 if bt else None for bt in in_batched))(*args)

    return lax.platform_dependent(out, *args, cpu=sequential, default=vectorised)


@functools.cache
def _batched(k: int, need: int, masked: bool):
    """``score(a, b, var_floor[, m])`` with a batching rule that loops over the pairs on a CPU and
    a JVP through the plain (vectorisable) form."""

    plain = _plain(k, need, masked)

    @jax.custom_batching.custom_vmap
    def core(*args):
        return plain(*args)

    @core.def_vmap
    def _rule(axis_size, in_batched, *args):
        out = jnp.zeros((axis_size, *args[0].shape[-2:]), args[0].dtype)
        return _over_pairs(plain, out, args, in_batched), True

    @jax.custom_jvp
    def score(*args):
        return core(*args)

    @score.defjvp
    def _jvp(primals, tangents):
        return jax.jvp(plain, primals, tangents)

    return score
