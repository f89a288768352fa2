"""Safe numerics (difflight/_numerics.py): value and gradient at each degenerate input, and the
naive formula at generic inputs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import check_grad

from difflight._numerics import (
    eps,
    positive_part,
    safe_divide,
    safe_norm,
    safe_normalize,
    safe_pow,
    safe_sqrt,
    tiny,
)


def _finite(*xs):
    for x in xs:
        assert np.all(np.isfinite(np.asarray(x))), x


def test_eps_and_tiny_come_from_the_dtype():
    assert tiny(jnp.float32) == np.finfo(np.float32).tiny
    assert tiny(jnp.float64) == np.finfo(np.float64).tiny
    assert eps(jnp.float32) == np.finfo(np.float32).eps


# --- safe_divide ---------------------------------------------------------------------------


def test_safe_divide_zero_denominator():
    # 1 / 0: the fallback (0 by default), and gradient 0 in both arguments (not inf / NaN).
    assert safe_divide(1.0, 0.0) == 0.0
    assert safe_divide(1.0, 0.0, fallback=7.0) == 7.0
    g = jax.grad(safe_divide, argnums=(0, 1))(1.0, 0.0)
    assert g == (0.0, 0.0)
    # A denominator below the dtype's tiny counts as 0 (float32: 1e-39 is subnormal).
    assert safe_divide(jnp.float32(1), jnp.float32(1e-39)) == 0.0


def test_safe_divide_generic_equals_naive():
    a, b = 0.7, -1.3
    assert safe_divide(a, b) == a / b
    ga, gb = jax.grad(safe_divide, argnums=(0, 1))(a, b)
    np.testing.assert_allclose([ga, gb], [1 / b, -a / b**2], rtol=1e-15)


# --- safe_sqrt -----------------------------------------------------------------------------


@pytest.mark.parametrize("x", [0.0, -1.0])
def test_safe_sqrt_at_and_below_zero(x):
    # sqrt(max(x, 0)) = 0; jnp.sqrt's gradient at 0 is inf, ours the one-sided value from
    # below (0), and it is finite.
    assert safe_sqrt(x) == 0.0
    assert jax.grad(safe_sqrt)(x) == 0.0


def test_safe_sqrt_generic_equals_naive():
    x = 2.3
    assert safe_sqrt(x) == np.sqrt(x)
    np.testing.assert_allclose(jax.grad(safe_sqrt)(x), 0.5 / np.sqrt(x), rtol=1e-15)


# --- safe_norm / safe_normalize --------------------------------------------------------------


def test_norm_and_normalize_of_zero_vector():
    # |0| = 0 and normalize(0) = 0 (as Mesa's NORMALIZE_3FV leaves it), gradients 0, finite.
    z = jnp.zeros(3)
    assert safe_norm(z) == 0.0
    np.testing.assert_array_equal(safe_normalize(z), np.zeros(3))
    np.testing.assert_array_equal(jax.grad(safe_norm)(z), np.zeros(3))
    jac = jax.jacfwd(safe_normalize)(z)
    np.testing.assert_array_equal(jac, np.zeros((3, 3)))
    np.testing.assert_array_equal(jax.jacrev(safe_normalize)(z), np.zeros((3, 3)))


def test_norm_and_normalize_generic_equal_naive():
    v = jnp.array([0.3, -1.2, 2.0])
    n = np.linalg.norm(np.asarray(v))
    np.testing.assert_allclose(safe_norm(v), n, rtol=1e-15)
    np.testing.assert_allclose(safe_normalize(v), np.asarray(v) / n, rtol=1e-15)
    # d|v|/dv = v/|v|;  d(v/|v|)/dv = (I - u u^T) / |v|
    u = np.asarray(v) / n
    np.testing.assert_allclose(jax.grad(safe_norm)(v), u, rtol=1e-14)
    np.testing.assert_allclose(jax.jacfwd(safe_normalize)(v), (np.eye(3) - np.outer(u, u)) / n,
                               rtol=1e-13, atol=1e-16)
    check_grad(safe_norm, v)
    check_grad(safe_normalize, v)


def test_norm_axis_and_keepdims():
    v = jnp.arange(12.0).reshape(3, 4)
    np.testing.assert_allclose(safe_norm(v, axis=0), np.linalg.norm(v, axis=0), rtol=1e-15)
    assert safe_norm(v, axis=0, keepdims=True).shape == (1, 4)
    np.testing.assert_allclose(np.linalg.norm(safe_normalize(v, axis=0), axis=0), 1.0)


@pytest.mark.parametrize("scale", [1e25, 1e-25, 1e-35])
def test_float32_huge_and_tiny_vectors_normalise(scale):
    # float32: squaring 1e25 overflows (1e50) and 1e-25 underflows (1e-50); the norm scales by
    # the largest component first, so (1, 2, 2) * scale has length 3 * scale and direction
    # (1, 2, 2) / 3 exactly as at scale 1.
    v = jnp.array([1.0, 2.0, -2.0], jnp.float32) * jnp.float32(scale)
    n = safe_normalize(v)
    assert n.dtype == jnp.float32
    np.testing.assert_allclose(n, np.array([1, 2, -2]) / 3, rtol=1e-6)
    np.testing.assert_allclose(safe_norm(v), 3 * scale, rtol=1e-6)
    g = jax.jacfwd(safe_normalize)(v)
    _finite(g)
    # Jacobian (I - u u^T) / |v|, relative to 1 / |v|.
    u = np.array([1, 2, -2]) / 3
    np.testing.assert_allclose(np.asarray(g, np.float64) * 3 * scale, np.eye(3) - np.outer(u, u),
                               atol=1e-5)


def test_float32_subnormal_vector_is_treated_as_zero():
    v = jnp.array([1e-40, 0.0, 0.0], jnp.float32)  # below float32's tiny
    np.testing.assert_array_equal(safe_normalize(v), np.zeros(3))
    _finite(jax.jacfwd(safe_normalize)(v))


# --- positive_part ---------------------------------------------------------------------------


def test_positive_part_kink_is_one_sided_from_below():
    # max(x, 0) at exactly 0: value 0, gradient 0 (the left derivative; jnp.maximum gives 1/2).
    assert positive_part(0.0) == 0.0
    assert jax.grad(positive_part)(0.0) == 0.0
    assert jax.grad(positive_part)(0.3) == 1.0
    assert jax.grad(positive_part)(-0.3) == 0.0
    assert positive_part(-2.0) == 0.0 and positive_part(2.0) == 2.0


# --- safe_pow ---------------------------------------------------------------------------------


@pytest.mark.parametrize("s, value", [(0.0, 1.0), (0.5, 0.0), (1.0, 0.0), (128.0, 0.0)])
def test_safe_pow_at_zero(s, value):
    # GL's 0^0 = 1; 0^s = 0 for s > 0. Both partials are 0 there and finite: d/dx x^s at 0 is
    # inf (s < 1) or 1 from above (s = 1), and the function is only fed max(cos, 0), so the
    # derivative from below (0) is the one we take. d/ds 0^s = 0 for s > 0 (0 for all s near).
    assert safe_pow(0.0, s) == value
    gx, gs = jax.grad(safe_pow, argnums=(0, 1))(0.0, s)
    assert (gx, gs) == (0.0, 0.0)
    fx, fs = jax.jacfwd(safe_pow, argnums=(0, 1))(0.0, s)
    assert (fx, fs) == (0.0, 0.0)


def test_safe_pow_generic_equals_naive():
    for x, s in [(0.3, 0.5), (0.9, 128.0), (0.5, 1.0), (0.7, 0.0), (2.0, 3.0)]:
        np.testing.assert_allclose(safe_pow(x, s), x**s, rtol=1e-13)
        gx, gs = jax.grad(safe_pow, argnums=(0, 1))(x, s)
        np.testing.assert_allclose(gx, s * x ** (s - 1) if s else 0.0, rtol=1e-12, atol=1e-300)
        np.testing.assert_allclose(gs, x**s * np.log(x), rtol=1e-12)
    check_grad(lambda v: safe_pow(v[0], v[1]), jnp.array([0.4, 7.0]))


def test_safe_pow_float32_stays_float32_and_finite():
    x = jnp.array([0.0, 1e-30, 0.5, 1.0], jnp.float32)
    s = jnp.float32(64.0)  # (0.5^128 would be a float32 subnormal)
    y = safe_pow(x, s)
    assert y.dtype == jnp.float32
    np.testing.assert_allclose(y, [0.0, 0.0, 0.5**64, 1.0], rtol=1e-5)
    _finite(jax.vmap(jax.grad(safe_pow, argnums=(0, 1)), (0, None))(x, s))


def test_safe_functions_vmap_and_jit():
    v = jnp.array([[0.0, 0.0, 0.0], [3.0, 4.0, 0.0]])
    np.testing.assert_allclose(jax.jit(jax.vmap(safe_norm))(v), [0.0, 5.0])
    np.testing.assert_allclose(jax.jit(jax.vmap(safe_normalize))(v), [[0, 0, 0], [0.6, 0.8, 0]])
