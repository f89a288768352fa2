"""The OpenGL 1.x fixed-function lighting equation (OpenGL 2.1 spec, section 2.14.1).

For an eye-space point `V` with unit normal `n`, material `m` and lights `i`::

    c = e_m + a_m * a_global
        + sum_i att_i * spot_i * ( a_m * a_i
                                 + max(n.L_i, 0) * d_m * d_i
                                 + f_i * max(n.H_i, 0)^s_m * s_m * s_i )
    c = clamp(c, 0, 1);  alpha = d_m.alpha

Each term is computed only where the static `ShadeEffects` says the scene calls for it.
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._effects import LightEffects, ShadeEffects, shade_effects
from ._numerics import (
    float_dtype,
    positive_part,
    safe_divide,
    safe_norm,
    safe_normalize,
    safe_pow,
    tiny,
)
from ._params import Light, LightModel, Material
from ._tracing import count_trace

__all__ = ["shade_points", "shade", "select_material", "light_contribution"]

def _cast(tree, dtype):
    return jax.tree_util.tree_map(
        lambda x: x.astype(dtype) if eqx.is_inexact_array(x) else x, tree)


def select_material(front_facing: ArrayLike, front: Material, back: Material) -> Material:
    """Per point, the front material where `front_facing` and the back one elsewhere."""
    ff = jnp.asarray(front_facing)
    colors = {f: jnp.where(ff[..., None], getattr(front, f), getattr(back, f))
              for f in ("ambient", "diffuse", "specular", "emission")}
    return Material(**colors, shininess=jnp.where(ff, front.shininess, back.shininess))


def _spot_factor(le: LightEffects, light: Light, L: Array, softness: float) -> Array:
    """`max(-L . D, 0)^exponent` inside the cone `-L . D >= cos(cutoff)`, 0 outside, 1 at 180.

    Mirrors glLightf(GL_LIGHTi, GL_SPOT_CUTOFF / GL_SPOT_EXPONENT, ...) and GL_SPOT_DIRECTION.
    """
    D = safe_normalize(light.spot_direction)
    cos_a = -jnp.sum(L * D, axis=-1)
    cut = light.spot_cutoff
    # cos(90 deg) is 6e-17 in floating point; GL's cone of 90 degrees includes cos_a = 0.
    cos_cut = jnp.where(cut == 90, 0.0, jnp.cos(jnp.deg2rad(cut)))
    inner = safe_pow(positive_part(cos_a), light.spot_exponent)
    if softness > 0:
        cone = jax.nn.sigmoid((cos_a - cos_cut) / softness)
    else:
        cone = (cos_a >= cos_cut).astype(cos_a.dtype)
    spot = inner * cone
    return jnp.where(cut == 180, 1.0, spot)


def light_contribution(le: LightEffects, light: Light, V: Array, n: Array, E: Array,
                       m: Material, effects: ShadeEffects) -> Float[Array, "... 3"]:
    """RGB of one light at each point: `att * spot * (ambient + diffuse + specular)`."""
    p = light.position
    xyz, w = p[..., :3], p[..., 3]
    if le.kind == "directional":
        L = jnp.broadcast_to(safe_normalize(xyz), V.shape)
        is_dir = None
    else:
        to_light = safe_divide(xyz, w[..., None]) - V
        L_pos = safe_normalize(to_light)
        if le.kind == "general":
            is_dir = w == 0
            L = jnp.where(is_dir[..., None], safe_normalize(xyz), L_pos)
        else:
            is_dir = None
            L = L_pos

    factor = None
    if le.attenuation:
        d = safe_norm(to_light)
        den = (light.constant_attenuation + light.linear_attenuation * d
               + light.quadratic_attenuation * d * d)
        # GL divides by zero (k_c = 0 at the light, or all three factors 0): the light is
        # infinitely bright and the clamp makes it 1. The fallback keeps that limit, finite.
        att = safe_divide(1.0, den, fallback=1.0 / tiny(V.dtype))
        if is_dir is not None:
            att = jnp.where(is_dir, 1.0, att)
        factor = att
    if le.spot:
        spot = _spot_factor(le, light, L, effects.spot_softness)
        factor = spot if factor is None else factor * spot

    rgb = jnp.zeros(V.shape[:-1] + (3,), V.dtype)
    if le.ambient:
        rgb = rgb + m.ambient[..., :3] * light.ambient[..., :3]
    ndl = jnp.sum(n * L, axis=-1)
    if le.diffuse:
        rgb = rgb + positive_part(ndl)[..., None] * m.diffuse[..., :3] * light.diffuse[..., :3]
    if le.specular:
        if effects.specular_model == "phong":
            R = 2.0 * ndl[..., None] * n - L
            x = positive_part(jnp.sum(R * E, axis=-1))
        else:
            H = safe_normalize(L + E)
            x = positive_part(jnp.sum(n * H, axis=-1))
        # f_i: no highlight on a side facing away from the light.
        s = jnp.where(ndl > 0, safe_pow(x, m.shininess), 0.0)
        rgb = rgb + s[..., None] * m.specular[..., :3] * light.specular[..., :3]
    if factor is not None:
        rgb = rgb * factor[..., None]
    return rgb


def shade(effects: ShadeEffects, positions: Float[Array, "... 3"], normals: Float[Array, "... 3"],
          material: Material, lights: Sequence[Light], light_model: LightModel,
          back_material: Material | None = None,
          front_facing: ArrayLike | None = None) -> Float[Array, "... 4"]:
    """The lighting equation under fixed `effects` (pure; call it inside your own `jit`).

    `normals` are normalised (as with GL_NORMALIZE); a zero normal stays zero. With two-sided
    lighting, points where `front_facing` is False use `back_material` and `-n`.
    """
    dtype = float_dtype(positions, normals)
    V = jnp.asarray(positions, dtype)
    n = safe_normalize(jnp.asarray(normals, dtype))
    material, lights, light_model = _cast((material, tuple(lights), light_model), dtype)
    if front_facing is not None and effects.two_side:
        ff = jnp.asarray(front_facing)
        if back_material is not None:
            material = select_material(ff, material, _cast(back_material, dtype))
        n = jnp.where(ff[..., None], n, -n)

    if effects.local_viewer:
        E = safe_normalize(-V)
    else:
        E = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 1.0], dtype), V.shape)

    rgb = jnp.zeros(V.shape[:-1] + (3,), dtype)
    if effects.emission:
        rgb = rgb + material.emission[..., :3]
    if effects.global_ambient:
        rgb = rgb + material.ambient[..., :3] * light_model.ambient[..., :3]
    for le, idx in effects.light_groups():
        if len(idx) == 1:
            rgb = rgb + light_contribution(le, lights[idx[0]], V, n, E, material, effects)
        else:
            stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *[lights[i] for i in idx])
            per = jax.vmap(lambda li: light_contribution(le, li, V, n, E, material, effects))
            rgb = rgb + jnp.sum(per(stacked), axis=0)
    rgb = jnp.clip(rgb, 0.0, 1.0)
    alpha = jnp.broadcast_to(material.diffuse[..., 3], rgb.shape[:-1])
    return jnp.concatenate([rgb, alpha[..., None]], axis=-1)


@eqx.filter_jit
def _shade_compiled(effects, positions, normals, material, lights, light_model, back_material,
                    front_facing):
    count_trace("shade_points")
    return shade(effects, positions, normals, material, lights, light_model, back_material,
                 front_facing)


def shade_points(positions: Float[ArrayLike, "... 3"], normals: Float[ArrayLike, "... 3"],
                 material: Material, lights: Sequence[Light],
                 light_model: LightModel | None = None, *,
                 back_material: Material | None = None,
                 front_facing: ArrayLike | None = None,
                 effects: ShadeEffects | None = None) -> Float[Array, "... 4"]:
    """The RGBA that GL's lighting stage gives each eye-space point with that normal.

    **Arguments:**

    - `positions`, `normals`: eye-space points and normals, any leading batch shape.
    - `material`: the `Material` (k_a, k_d, k_s, alpha); its fields may carry batch axes that
      broadcast against the points.
    - `lights`: any number of `Light`s, in eye coordinates.
    - `light_model`: the `LightModel` (defaults to GL's).
    - `back_material`, `front_facing`: with `light_model.two_side`, points whose
      `front_facing` is False are lit with `back_material` (default: `material`) and `-n`.
    - `effects`: the structure to compile; derived from the concrete values when omitted.

    **Returns:** RGBA, clamped to [0, 1], alpha from the material's diffuse alpha; the dtype of
    `positions`/`normals`.

    Compiled with `equinox.filter_jit`: a second call with the same structure and new numbers
    reuses the program.
    """
    light_model = LightModel() if light_model is None else light_model
    lights = tuple(lights)
    positions = jnp.asarray(positions)
    normals = jnp.asarray(normals)
    if effects is None:
        mats = (material,) if back_material is None else (material, back_material)
        effects = shade_effects(mats, lights, light_model)
    if front_facing is not None:
        front_facing = jnp.asarray(front_facing, bool)
    return _shade_compiled(effects, positions, normals, material, lights, light_model,
                           back_material, front_facing)
