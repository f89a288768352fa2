"""The in-program compaction of filled candidate slots (`difflight._compact`)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from difflight._compact import first_true


@pytest.mark.parametrize("p", [0.0, 0.01, 0.5, 0.99, 1.0])
@pytest.mark.parametrize("n", [1, 7, 300, 1000])
def test_first_true_is_nonzero_with_size(p, n):
    rng = np.random.default_rng(int(1000 * p) + n)
    for total in (1, 5, 1000):
        mask = rng.uniform(size=total) < p
        want = np.asarray(jnp.nonzero(mask, size=n, fill_value=total)[0])
        got = jax.jit(first_true, static_argnums=1)(jnp.asarray(mask), n)
        assert got.dtype == jnp.int32
        np.testing.assert_array_equal(np.asarray(got), want)
