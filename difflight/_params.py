"""Material, Light and LightModel: GL's parameters as pytrees, with GL's names and defaults.

Every number is a traced leaf (a JAX array), so any of them can be differentiated or fitted.
Only configuration that decides the shape of the program (local viewer, two-sided lighting,
Phong or Blinn-Phong) is static.

Values given as concrete numbers are checked against the ranges GL accepts (anything else is
GL_INVALID_VALUE in GL); traced values (inside `jit`/`grad`) are not checked.
"""

from __future__ import annotations

import math
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._numerics import at_least_float32

__all__ = ["Material", "Light", "LightModel", "is_concrete", "concrete_value"]

_WHITE = (1.0, 1.0, 1.0, 1.0)
_BLACK = (0.0, 0.0, 0.0, 1.0)


def is_concrete(x) -> bool:
    """True when `x` holds a value known now (not a tracer inside jit/grad/vmap)."""
    return not isinstance(x, jax.core.Tracer)


def concrete_value(x):
    """`x` as a NumPy array if concrete, else None."""
    if not is_concrete(x):
        return None
    try:
        return np.asarray(x)
    except Exception:  # pragma: no cover - an abstract value of another kind
        return None


def _as_float(x) -> Array:
    """`x` as a floating JAX array with a *strong* dtype.

    Python numbers would give weakly typed arrays, and a scene whose leaves change from weak to
    strong types (e.g. after a fit) would recompile every program for nothing. Half precision
    (float16, bfloat16) becomes float32 (`_numerics.at_least_float32`).
    """
    if isinstance(x, jax.core.Tracer):
        if not jnp.issubdtype(x.dtype, jnp.floating):
            return x.astype(jnp.result_type(float))
        return at_least_float32(x)
    a = jnp.asarray(x)
    if not jnp.issubdtype(a.dtype, jnp.floating):
        a = a.astype(jnp.result_type(float))
    elif jnp.finfo(a.dtype).bits < 32:
        a = at_least_float32(a)
    elif a.weak_type:
        a = jnp.asarray(a, dtype=a.dtype)
    return a


def _vec(n: int, what: str):
    def convert(x):
        a = _as_float(x)
        if a.shape[-1:] != (n,):
            raise ValueError(f"{what} must have {n} components (shape (..., {n})), got shape "
                             f"{a.shape}")
        return a

    return convert


def _scalar(x):
    return _as_float(x)


_color = _vec(4, "a colour (RGBA)")
_pos4 = _vec(4, "a light position (x, y, z, w)")
_dir3 = _vec(3, "a direction (x, y, z)")
_xyz = _vec(3, "this constructor's position or direction (x, y, z; it adds GL's w)")


def _check(cls: str, field: str, value, lo: float, hi: float, also: tuple[float, ...] = (),
           textbook: str = "") -> None:
    """Raise ValueError if a concrete `value` is non-finite or outside [lo, hi] (or `also`)."""
    v = concrete_value(value)
    if v is None:
        return
    name = f"{cls}.{field}" + (f" ({textbook})" if textbook else "")
    hi_s = "inf)" if math.isinf(hi) else f"{hi:g}]"
    allowed = f"[{lo:g}, {hi_s}" + "".join(f" or exactly {a:g}" for a in also)
    if not np.all(np.isfinite(v)):
        if math.isinf(lo) and math.isinf(hi):
            raise ValueError(f"{name} = {v.tolist()} is not finite; give finite numbers")
        raise ValueError(f"{name} = {v.tolist()} is not finite; give a number in GL's range "
                         f"{allowed}")
    bad = (v < lo) | (v > hi)
    for a in also:
        bad &= v != a
    if np.any(bad):
        raise ValueError(
            f"{name} = {v.tolist()} is outside GL's range {allowed}; "
            f"GL would reject it with GL_INVALID_VALUE"
        )


def _check_finite(cls: str, field: str, value, textbook: str = "") -> None:
    _check(cls, field, value, -math.inf, math.inf, textbook=textbook)


class Material(eqx.Module):
    """A surface material, as `glMaterialfv(GL_FRONT_AND_BACK, ...)` sets it.

    Colours are RGBA; lighting sums only RGB and the output alpha is `diffuse[3]`.

    **Fields** (textbook name in brackets; GL default):

    - `ambient` (k_a): GL_AMBIENT, default (0.2, 0.2, 0.2, 1).
    - `diffuse` (k_d): GL_DIFFUSE, default (0.8, 0.8, 0.8, 1).
    - `specular` (k_s): GL_SPECULAR, default (0, 0, 0, 1).
    - `emission` (k_e): GL_EMISSION, default (0, 0, 0, 1).
    - `shininess` (alpha, the specular exponent): GL_SHININESS in [0, 128], default 0.
    """

    ambient: Float[Array, "*b 4"] = eqx.field(default=(0.2, 0.2, 0.2, 1.0), converter=_color)
    diffuse: Float[Array, "*b 4"] = eqx.field(default=(0.8, 0.8, 0.8, 1.0), converter=_color)
    specular: Float[Array, "*b 4"] = eqx.field(default=_BLACK, converter=_color)
    emission: Float[Array, "*b 4"] = eqx.field(default=_BLACK, converter=_color)
    shininess: Float[Array, "*b"] = eqx.field(default=0.0, converter=_scalar)

    def __check_init__(self):
        for f in ("ambient", "diffuse", "specular", "emission"):
            _check_finite("Material", f, getattr(self, f))
        _check("Material", "shininess", self.shininess, 0.0, 128.0, textbook="alpha")


class Light(eqx.Module):
    """One light source, as `glLightfv(GL_LIGHTi, ...)` sets it, in eye coordinates.

    `Light()` has the defaults of GL_LIGHT1..7 (black diffuse and specular); `Light.light0()` has
    GL_LIGHT0's (white diffuse and specular). `Light.directional`, `Light.point` and `Light.spot`
    build the same object with the position and spot fields filled in.

    **Fields** (GL default):

    - `position`: GL_POSITION (x, y, z, w), default (0, 0, 1, 0). `w == 0` is a directional light
      shining from direction (x, y, z); otherwise a positional light at (x, y, z) / w.
    - `ambient`, `diffuse`, `specular`: colours, default (0, 0, 0, 1) (diffuse and specular
      (1, 1, 1, 1) for GL_LIGHT0).
    - `spot_direction`: GL_SPOT_DIRECTION, default (0, 0, -1) (normalised when used).
    - `spot_exponent`: GL_SPOT_EXPONENT in [0, 128], default 0.
    - `spot_cutoff`: GL_SPOT_CUTOFF in degrees, [0, 90] or exactly 180 (no spot), default 180.
    - `constant_attenuation`, `linear_attenuation`, `quadratic_attenuation` (k_c, k_l, k_q):
      `>= 0`, default (1, 0, 0). Attenuation is `1 / (k_c + k_l d + k_q d^2)`.
    """

    position: Float[Array, "*b 4"] = eqx.field(default=(0.0, 0.0, 1.0, 0.0), converter=_pos4)
    ambient: Float[Array, "*b 4"] = eqx.field(default=_BLACK, converter=_color)
    diffuse: Float[Array, "*b 4"] = eqx.field(default=_BLACK, converter=_color)
    specular: Float[Array, "*b 4"] = eqx.field(default=_BLACK, converter=_color)
    spot_direction: Float[Array, "*b 3"] = eqx.field(default=(0.0, 0.0, -1.0), converter=_dir3)
    spot_exponent: Float[Array, "*b"] = eqx.field(default=0.0, converter=_scalar)
    spot_cutoff: Float[Array, "*b"] = eqx.field(default=180.0, converter=_scalar)
    constant_attenuation: Float[Array, "*b"] = eqx.field(default=1.0, converter=_scalar)
    linear_attenuation: Float[Array, "*b"] = eqx.field(default=0.0, converter=_scalar)
    quadratic_attenuation: Float[Array, "*b"] = eqx.field(default=0.0, converter=_scalar)

    def __check_init__(self):
        for f in ("position", "ambient", "diffuse", "specular", "spot_direction"):
            _check_finite("Light", f, getattr(self, f))
        _check("Light", "spot_exponent", self.spot_exponent, 0.0, 128.0)
        _check("Light", "spot_cutoff", self.spot_cutoff, 0.0, 90.0, also=(180.0,))
        for f, t in (("constant", "k_c"), ("linear", "k_l"), ("quadratic", "k_q")):
            _check("Light", f"{f}_attenuation", getattr(self, f"{f}_attenuation"), 0.0, math.inf,
                   textbook=t)

    # --- constructors -------------------------------------------------------------------
    @classmethod
    def light0(cls, **kwargs) -> Light:
        """GL_LIGHT0's defaults: white diffuse and specular, directional from +z."""
        kwargs.setdefault("diffuse", _WHITE)
        kwargs.setdefault("specular", _WHITE)
        return cls(**kwargs)

    @classmethod
    def directional(cls, direction: ArrayLike, **kwargs) -> Light:
        """A directional light shining *from* `direction` (GL position (x, y, z, 0))."""
        d = _xyz(direction)
        return cls(position=jnp.concatenate([d, jnp.zeros_like(d[..., :1])], axis=-1), **kwargs)

    @classmethod
    def point(cls, position: ArrayLike, **kwargs) -> Light:
        """A positional, omnidirectional light at `position` (GL position (x, y, z, 1))."""
        p = _xyz(position)
        return cls(position=jnp.concatenate([p, jnp.ones_like(p[..., :1])], axis=-1), **kwargs)

    @classmethod
    def spot(cls, position: ArrayLike, direction: ArrayLike, cutoff: ArrayLike,
             exponent: ArrayLike = 0.0, **kwargs) -> Light:
        """A spot light at `position` pointing along `direction`, cone half-angle `cutoff`
        degrees."""
        p = _xyz(position)
        return cls(position=jnp.concatenate([p, jnp.ones_like(p[..., :1])], axis=-1),
                   spot_direction=direction, spot_cutoff=cutoff, spot_exponent=exponent, **kwargs)


SpecularModel = Literal["blinn-phong", "phong"]


class LightModel(eqx.Module):
    """Global lighting settings, as `glLightModelfv` / `glLightModeli` set them.

    - `ambient`: GL_LIGHT_MODEL_AMBIENT (a_global), default (0.2, 0.2, 0.2, 1).
    - `local_viewer`: GL_LIGHT_MODEL_LOCAL_VIEWER (static). Off (GL's default): the eye
      direction is (0, 0, 1) everywhere; on: `E = normalize(-V)`.
    - `two_side`: GL_LIGHT_MODEL_TWO_SIDE (static). On: back faces use the back material and the
      flipped normal.
    - `specular`: "blinn-phong" (GL's, `max(n.H, 0)^s`) or "phong" (`max(R.E, 0)^s`, the
      lecture's variant; not in GL) (static).
    """

    ambient: Float[Array, 4] = eqx.field(default=(0.2, 0.2, 0.2, 1.0), converter=_color)
    local_viewer: bool = eqx.field(default=False, static=True)
    two_side: bool = eqx.field(default=False, static=True)
    specular: SpecularModel = eqx.field(default="blinn-phong", static=True)

    def __check_init__(self):
        _check_finite("LightModel", "ambient", self.ambient)
        if self.specular not in ("blinn-phong", "phong"):
            raise ValueError(
                f"LightModel.specular = {self.specular!r} is not a specular model; "
                "use 'blinn-phong' (GL's) or 'phong'"
            )
        for f in ("local_viewer", "two_side"):
            if not isinstance(getattr(self, f), (bool, np.bool_)):
                raise ValueError(f"LightModel.{f} = {getattr(self, f)!r} must be True or False")
