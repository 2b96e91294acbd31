"""Elementary functions as vectorisable polynomials, where XLA on CPU calls a scalar routine.

XLA CPU evaluates ``atan2`` element by element (15 ns each on this project's 2-core Xeon: 80 µs for
the 5,456 bearings of one round of eight vmapped URG-04LX matches, against 5 µs for the polynomial
below, which is plain multiply-adds and selects).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
from jaxtyping import Array, Float

# odd polynomial approximation of atan on [0, 1] (|error| ≤ 1.7e-6 rad, measured in float64)
_ATAN = (0.99997726, -0.33262347, 0.19354346, -0.11643287, 0.05265332, -0.01172120)


def atan2(y: Float[Array, "*b"], x: Float[Array, "*b"]) -> Float[Array, "*b"]:
    """atan2(y, x) ∈ (−π, π] for finite (x, y), within 2e-6 rad of ``jnp.arctan2``
    (float32 and float64).

    With a = min(|x|, |y|) / max(|x|, |y|) ∈ [0, 1], atan a = a P(a²); the octant is restored by
    π/2 − · (|y| > |x|), π − · (x < 0) and the sign of y. atan2(0, 0) = 0. Not for values that need
    full precision: jfusion uses it where only a rounded bearing index is kept.
    """
    ax, ay = jnp.abs(x), jnp.abs(y)
    hi, lo = jnp.maximum(ax, ay), jnp.minimum(ax, ay)
    a = lo / jnp.where(hi > 0, hi, 1.0)
    s = a * a
    p = _ATAN[-1]
    for c in reversed(_ATAN[:-1]):
        p = c + s * p
    r = a * p
    r = jnp.where(ay > ax, 0.5 * math.pi - r, r)
    r = jnp.where(x < 0, math.pi - r, r)
    return jnp.where(y < 0, -r, r)
