"""Contractions over tiny axes, written out elementwise.

XLA on CPU lowers a reduction over a minor axis of 2 or 3 elements, or a batched ``dot`` of 3 × 3
matrices, to a loop or one library call per item; the written-out sums below fuse into their
neighbours instead (measured 4× on the colour-ICP residuals, see ``../shared/PERFORMANCE.md``).
"""

from __future__ import annotations

from collections.abc import Sequence

import jax.numpy as jnp
from jaxtyping import Array, Float


def dot(a: Float[Array, "*batch k"], b: Float[Array, "*batch k"]) -> Float[Array, "*batch"]:
    """a · b = Σ_k a_k b_k over a short, static last axis (broadcasting over the rest)."""
    k = a.shape[-1]
    if b.shape[-1] != k:
        raise ValueError(f"last axes differ: {a.shape} vs {b.shape}")
    out = a[..., 0] * b[..., 0]
    for i in range(1, k):
        out = out + a[..., i] * b[..., i]
    return out


def matmul(a: Float[Array, "*batch m k"], b: Float[Array, "*batch k n"]) -> Float[Array, "*batch m n"]:
    """(a b)_ij = Σ_k a_ik b_kj over leading batch axes, as a broadcast multiply and sum."""
    return (a[..., :, :, None] * b[..., None, :, :]).sum(axis=-2)


def gram(cols: Sequence[Float[Array, " n"]], w: Float[Array, " n"] | None = None) -> Float[Array, "k k"]:
    """aᵀ diag(w) a = Σ_n w_n a_n a_nᵀ of the k columns ``cols`` of a: one reduction over n per
    distinct entry (a batched (n, k)ᵀ(n, k) ``dot`` under ``vmap`` is a library call per item on
    XLA CPU)."""
    k = len(cols)
    wc = cols if w is None else [c * w for c in cols]
    upper = {(i, j): jnp.sum(wc[i] * cols[j]) for i in range(k) for j in range(i, k)}
    return jnp.stack([jnp.stack([upper[min(i, j), max(i, j)] for j in range(k)]) for i in range(k)])
