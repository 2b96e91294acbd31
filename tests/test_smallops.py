"""Written-out tiny contractions equal NumPy's einsum (broadcasting included)."""

import jax.numpy as jnp
import numpy as np
import pytest

from jfusion._smallops import dot, matmul


@pytest.mark.parametrize("k", [1, 2, 3, 4])
def test_dot_matches_einsum(k):
    rng = np.random.default_rng(k)
    a, b = rng.standard_normal((5, 7, k)), rng.standard_normal((7, k))
    np.testing.assert_allclose(np.asarray(dot(jnp.asarray(a), jnp.asarray(b))), np.einsum("...k,...k->...", a, b), rtol=1e-12)
    with pytest.raises(ValueError, match="last axes"):
        dot(jnp.asarray(a), jnp.zeros((7, k + 1)))


def test_matmul_matches_einsum():
    rng = np.random.default_rng(0)
    a, b = rng.standard_normal((4, 6, 3, 2)), rng.standard_normal((6, 2, 5))
    np.testing.assert_allclose(np.asarray(matmul(jnp.asarray(a), jnp.asarray(b))), a @ b, rtol=1e-12)
