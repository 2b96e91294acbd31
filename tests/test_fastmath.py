"""The vectorisable atan2 equals NumPy's within its stated 2e-6 rad, in every octant and on the axes."""

import jax.numpy as jnp
import numpy as np
import pytest

from jfusion._fastmath import atan2


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_atan2_matches_numpy_in_every_octant(dtype):
    rng = np.random.default_rng(0)
    y, x = rng.standard_normal((2, 200_000)).astype(dtype) * np.exp(rng.uniform(-8, 8, (2, 200_000))).astype(dtype)
    got = np.asarray(atan2(jnp.asarray(y), jnp.asarray(x)), np.float64)
    want = np.arctan2(y.astype(np.float64), x.astype(np.float64))
    err = np.abs(got - want)
    assert err.max() <= 2e-6
    assert err.max() > 1e-7  # a polynomial, not a call of arctan2 (the bound above is its real error)
    pi = float(dtype(np.pi))  # π rounded to the dtype
    assert np.all((got >= -pi) & (got <= pi))


def test_atan2_on_the_axes_and_at_the_origin():
    y = np.array([0.0, 0.0, 1.0, -1.0, 0.0, 2.0, -2.0, 3.0, -3.0])
    x = np.array([0.0, 1.0, 0.0, 0.0, -1.0, 2.0, -2.0, -3.0, 3.0])
    got = np.asarray(atan2(jnp.asarray(y), jnp.asarray(x)))
    np.testing.assert_allclose(got, np.arctan2(y, x), atol=2e-6)
    assert got[0] == 0.0 and got[1] == 0.0 and abs(got[4] - np.pi) < 1e-12
