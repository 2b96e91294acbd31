"""The choice between the 512-bit CPU build and the plain one (jfusion._vector_width)."""

import jax
import jax.numpy as jnp
import numpy as np

from jfusion._vector_width import dual_jit, top_level_cpu


def test_tuned_build_only_outside_every_trace():
    x = jnp.ones(3)
    assert top_level_cpu(x) == (jax.default_backend() == "cpu")
    assert top_level_cpu(np.ones(3), {"k": 7}) == (jax.default_backend() == "cpu")
    seen = []
    jax.jit(lambda y: seen.append(top_level_cpu(y)) or y)(x)
    jax.jit(lambda: seen.append(top_level_cpu(x)) or x)()  # a closed-over constant, still nested
    jax.vmap(lambda y: seen.append(top_level_cpu(y)) or y)(x)
    jax.grad(lambda y: (seen.append(top_level_cpu(x)) or y).sum())(x)
    assert seen == [False] * 4


def test_dual_jit_is_one_function_at_top_level_and_nested():
    f = dual_jit(lambda a, *, s: jnp.cumsum(a * s), static_argnames=("s",))
    x = jnp.linspace(0.0, 1.0, 257)
    top, nested = f(x, s=3.0), jax.jit(lambda a: f(a, s=3.0))(x)
    np.testing.assert_allclose(np.asarray(top), np.asarray(nested), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(top), np.cumsum(np.asarray(x) * 3.0), rtol=1e-5)
