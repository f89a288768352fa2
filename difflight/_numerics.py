"""Safe numerics: every guarded division, root, power and normalisation lives here.

Each function uses the *double-where* trick: the unsafe input is replaced by a harmless one
before the dangerous operation, and the result is selected afterwards, so neither the value nor
the gradient of the discarded branch can be NaN or inf::

    ok = x > eps
    safe_x = where(ok, x, 1)
    y = where(ok, f(safe_x), fallback)

The thresholds come from the dtype (`jnp.finfo(dtype).tiny` / `.eps`), never a fixed constant.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike

__all__ = [
    "tiny",
    "eps",
    "soft_width",
    "safe_divide",
    "safe_sqrt",
    "safe_norm",
    "safe_normalize",
    "safe_pow",
    "positive_part",
    "clamp01",
    "float_dtype",
    "at_least_float32",
    "safe_atan2",
    "safe_norm3",
    "safe_normalize3",
]


def at_least_float32(a):
    """`a` (a NumPy or JAX array, or a tracer) in float32 where it is half precision (float16,
    bfloat16), else as it is: depth and edge functions need more than its 8-11 mantissa bits
    (a float16 torus put the wrong face in front at 6 of 576 pixels, bfloat16 at 48, up to 1.0
    off)."""
    return a.astype(np.float32) if jnp.finfo(a.dtype).bits < 32 else a


def float_dtype(*xs: ArrayLike):
    """The floating dtype of the inputs (the default float when none is floating)."""
    dt = jnp.result_type(*xs) if xs else jnp.result_type(float)
    if not jnp.issubdtype(dt, jnp.floating):
        dt = jnp.result_type(float)
    return dt


def tiny(dtype) -> float:
    """Smallest positive normal number of `dtype`."""
    return float(jnp.finfo(dtype).tiny)


def soft_width(x: ArrayLike, dtype) -> Array:
    """A soft raster's sigma or gamma as a divisor: `x` floored at float32's `sqrt(tiny)`
    (1e-19) in every dtype.

    0 is the hard limit, which a width of 1e-19 already renders exactly (safe_divide's
    fallback 0 made every coverage sigmoid(0) = 1/2 and dropped the depth term); the floor
    keeps `d^2 / width` and `1 / width` finite in the candidates' float32 selection keys for
    any image size (float64's own sqrt(tiny), 1e-154, made them inf, so every face tied and
    the draw order picked the candidates: 0.96 off at gamma 0)."""
    return jnp.maximum(jnp.asarray(x, dtype), float(np.sqrt(jnp.finfo(jnp.float32).tiny)))


def eps(dtype) -> float:
    """Machine epsilon of `dtype`."""
    return float(jnp.finfo(dtype).eps)


def safe_divide(num: ArrayLike, den: ArrayLike, fallback: ArrayLike = 0.0) -> Array:
    """`num / den`, and `fallback` where `|den|` is below the dtype's tiny (gradient 0 there)."""
    num = jnp.asarray(num)
    den = jnp.asarray(den)
    ok = jnp.abs(den) > tiny(float_dtype(num, den))
    safe_den = jnp.where(ok, den, 1.0)
    return jnp.where(ok, num / safe_den, fallback)


def safe_sqrt(x: ArrayLike) -> Array:
    """`sqrt(max(x, 0))` with a finite gradient (0) at and below 0 instead of inf."""
    x = jnp.asarray(x)
    ok = x > tiny(float_dtype(x))
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1.0)), 0.0)


def safe_norm(v: ArrayLike, axis: int = -1, keepdims: bool = False) -> Array:
    """Euclidean norm along `axis`; 0 with gradient 0 for the zero vector.

    The vector is scaled by its largest component first, so float32 vectors of length 1e-25
    or 1e25 neither underflow nor overflow when squared.
    """
    v = jnp.asarray(v)
    # The result is exactly invariant to the scale, so it is held constant for the gradient:
    # differentiating through it would form v / scale^2, which underflows to 0 (-> NaN) in
    # float32 for |v| ~ 1e-25.
    scale = jax.lax.stop_gradient(jnp.max(jnp.abs(v), axis=axis, keepdims=True))
    ok = scale > tiny(float_dtype(v))
    safe_scale = jnp.where(ok, scale, 1.0)
    u = jnp.where(ok, v / safe_scale, 0.0)
    n2 = jnp.sum(u * u, axis=axis, keepdims=True)
    n = jnp.where(ok, safe_scale * jnp.sqrt(jnp.where(ok, n2, 1.0)), 0.0)
    return n if keepdims else jnp.squeeze(n, axis=axis)


def safe_normalize(v: ArrayLike, axis: int = -1) -> Array:
    """`v / |v|` along `axis`; the zero vector maps to the zero vector with gradient 0.

    GL normalises a zero vector to zero as well (Mesa's NORMALIZE_3FV leaves it unchanged), so a
    zero normal or a light exactly at the shaded point contributes no diffuse or specular light.
    """
    v = jnp.asarray(v)
    scale = jax.lax.stop_gradient(jnp.max(jnp.abs(v), axis=axis, keepdims=True))  # see safe_norm
    ok = scale > tiny(float_dtype(v))
    safe_scale = jnp.where(ok, scale, 1.0)
    u = v / safe_scale
    n2 = jnp.sum(u * u, axis=axis, keepdims=True)
    return jnp.where(ok, u / jnp.sqrt(jnp.where(ok, n2, 1.0)), 0.0)


def positive_part(x: ArrayLike) -> Array:
    """`max(x, 0)` whose gradient at exactly 0 is the one-sided value from below (0).

    (`jnp.maximum` splits the gradient 1/2 : 1/2 at a tie, which is neither side's derivative.)
    """
    x = jnp.asarray(x)
    return jnp.where(x > 0, x, 0.0)


def clamp01(x: ArrayLike) -> Array:
    """GL's colour clamp to [0, 1]; its derivative is 1 on [0, 1] (ends included: the inside's
    one-sided value) and 0 outside.

    (`jnp.clip` splits the gradient 1/2 : 1/2 at an end, and its forward-mode derivative
    materialises two tie masks per clamped array on XLA:CPU: six per RGB image.)
    """
    x = jnp.asarray(x)
    return jnp.where(x < 0, jnp.zeros_like(x), jnp.where(x > 1, jnp.ones_like(x), x))


def safe_pow(x: ArrayLike, s: ArrayLike) -> Array:
    """`x ** s` for `x >= 0`, with GL's `0 ** 0 = 1` and finite gradients everywhere.

    For `x > 0` this is `exp(s log x)`. At `x = 0` the value is 1 when `s == 0` and 0 otherwise,
    and both partial derivatives are taken as 0 there (the derivative in `x` is infinite for
    `0 < s < 1`, 1 for `s = 1` from above; we return the one-sided value from below, 0, since
    callers feed `positive_part` of a cosine into it).
    """
    x = jnp.asarray(x)
    s = jnp.asarray(s)
    log_x, ok = safe_log_base(x, float_dtype(x, s))
    return pow_from_log(log_x, ok, s)


def safe_log_base(x: ArrayLike, dtype=None) -> tuple[Array, Array]:
    """`(log x, x > tiny)` with `log x` replaced by 0 where `x <= tiny`: the half of
    `safe_pow` that does not depend on the exponent (precompute it when only `s` changes:
    a float64 `log` costs several times an `exp` on XLA:CPU)."""
    x = jnp.asarray(x)
    ok = x > tiny(dtype or float_dtype(x))
    return jnp.log(jnp.where(ok, x, 1.0)), ok


def pow_from_log(log_x: ArrayLike, ok: ArrayLike, s: ArrayLike) -> Array:
    """`safe_pow(x, s)` from `safe_log_base(x)`: `exp(s log x)`, GL's `0 ** 0 = 1`, `0 ** s = 0`
    (both partial derivatives 0 there)."""
    s = jnp.asarray(s)
    at_zero = jnp.where(s == 0, 1.0, 0.0)
    return jnp.where(ok, jnp.exp(s * log_x), at_zero)


def safe_atan2(y: ArrayLike, x: ArrayLike) -> Array:
    """`atan2(y, x)`, and 0 with gradient 0 where both `|x|` and `|y|` are below the dtype's tiny.

    (`jnp.arctan2`'s gradient is `(x, -y) / (x^2 + y^2)`, which is 0/0 = NaN at the origin.)
    """
    y = jnp.asarray(y)
    x = jnp.asarray(x)
    scale = jnp.maximum(jnp.abs(x), jnp.abs(y))
    ok = scale > tiny(float_dtype(x, y))
    # atan2 is invariant to a common positive scale, so dividing by it first (which keeps
    # x^2 + y^2 from underflowing for tiny float32 inputs) changes neither the value nor the
    # derivative; the scale's own derivative is exactly 0 and is stopped (it would be
    # 0 * inf = NaN for tiny inputs).
    safe_scale = jax.lax.stop_gradient(jnp.where(ok, scale, 1.0))
    ys, xs = jnp.where(ok, y / safe_scale, 0.0), jnp.where(ok, x / safe_scale, 1.0)
    return jnp.where(ok, jnp.arctan2(ys, xs), 0.0)


def _scaled3(v):
    """(v / s, s, ok) with s = max |component| held constant for the gradient (see safe_norm)."""
    x, y, z = (jnp.asarray(c) for c in v)
    scale = jax.lax.stop_gradient(jnp.maximum(jnp.maximum(jnp.abs(x), jnp.abs(y)), jnp.abs(z)))
    ok = scale > tiny(float_dtype(x, y, z))
    inv = 1.0 / jnp.where(ok, scale, 1.0)
    return (x * inv, y * inv, z * inv), scale, ok


def safe_norm3(v) -> Array:
    """`safe_norm` of a vector given as its three component arrays `(x, y, z)`."""
    u, scale, ok = _scaled3(v)
    n2 = u[0] * u[0] + u[1] * u[1] + u[2] * u[2]
    return jnp.where(ok, scale * jnp.sqrt(jnp.where(ok, n2, 1.0)), 0.0)


def safe_normalize3(v):
    """`safe_normalize` of a vector given as its three component arrays; returns a tuple.

    (Separate components instead of a packed (..., 3) array: XLA:CPU vectorises the
    arithmetic across points instead of reducing over a length-3 minor axis.)
    """
    u, _, ok = _scaled3(v)
    n2 = u[0] * u[0] + u[1] * u[1] + u[2] * u[2]
    r = jnp.where(ok, 1.0 / jnp.sqrt(jnp.where(ok, n2, 1.0)), 0.0)
    return u[0] * r, u[1] * r, u[2] * r
