"""The OpenGL 1.x fixed-function lighting equation (OpenGL 2.1 spec, section 2.14.1).

For an eye-space point `V` with unit normal `n`, material `m` and lights `i`::

    c = e_m + a_m * a_global
        + sum_i att_i * spot_i * ( a_m * a_i
                                 + max(n.L_i, 0) * d_m * d_i
                                 + f_i * max(n.H_i, 0)^s_m * s_m * s_i )
    c = clamp(c, 0, 1);  alpha = d_m.alpha

Each term is computed only where the static `ShadeEffects` says the scene calls for it.
Internally vectors are kept as separate x, y, z arrays (see `_split`) and lights with equal
effects are summed by a scan (see `_group_contribution`): both measured to be many times faster
on XLA:CPU than packed (..., 3) arrays and a vmap over lights (benchmarks/bench_shade.py).
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._effects import LightEffects, ShadeEffects, shade_effects
from ._numerics import (
    clamp01,
    float_dtype,
    positive_part,
    safe_divide,
    safe_norm3,
    safe_normalize3,
    safe_pow,
    tiny,
)
from ._params import Light, LightModel, Material
from ._tracing import count_trace

__all__ = ["shade_points", "shade", "shade_channels", "select_material", "light_contribution",
           "light_terms"]

Vec3 = tuple[Array, Array, Array]


def _cast(tree, dtype):
    return jax.tree_util.tree_map(
        lambda x: x.astype(dtype) if eqx.is_inexact_array(x) else x, tree)


def _split(a: Array) -> Vec3:
    """(..., 3) -> three (...) arrays: the lighting works on components (XLA:CPU is many times
    faster on separate x, y, z arrays than on packed (..., 3) ones, whose size-3 reductions
    it does not vectorise)."""
    return a[..., 0], a[..., 1], a[..., 2]


def _dot(a: Vec3, b: Vec3) -> Array:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def select_material(front_facing: ArrayLike, front: Material, back: Material) -> Material:
    """Per point, the front material where `front_facing` and the back one elsewhere."""
    ff = jnp.asarray(front_facing)
    colors = {f: jnp.where(ff[..., None], getattr(front, f), getattr(back, f))
              for f in ("ambient", "diffuse", "specular", "emission")}
    return Material(**colors, shininess=jnp.where(ff, front.shininess, back.shininess))


def _spot_factor(light: Light, L: Vec3, softness: float) -> Array:
    """`max(-L . D, 0)^exponent` inside the cone `-L . D >= cos(cutoff)`, 0 outside, 1 at 180.

    Mirrors glLightf(GL_LIGHTi, GL_SPOT_CUTOFF / GL_SPOT_EXPONENT, ...) and GL_SPOT_DIRECTION
    (normalised, as GL keeps it).
    """
    D = safe_normalize3(_split(light.spot_direction))
    cos_a = -_dot(L, D)
    # Per light (not per point): cutoff 180 becomes a cone that holds every direction
    # (cos_a >= -2) with exponent 0 (max(cos_a, 0)^0 = 1), so the spot factor is exactly 1.
    # cos(90 deg) is 6e-17 in floating point; GL's cone of 90 degrees includes cos_a = 0.
    cut = light.spot_cutoff
    omni = cut == 180
    c = jnp.cos(jnp.deg2rad(cut))
    # (exactly 0 at 90, with cos's derivative: a constant 0 there stopped a cutoff fit
    # started at 90, the top of its range)
    cos_cut = jnp.where(omni, -2.0, jnp.where(cut == 90, c - jax.lax.stop_gradient(c), c))
    exponent = jnp.where(omni, 0.0, light.spot_exponent)
    inner = safe_pow(positive_part(cos_a), exponent)
    if softness > 0:
        cone = jnp.where(omni, 1.0, jax.nn.sigmoid((cos_a - cos_cut) / softness))
    else:
        cone = (cos_a >= cos_cut).astype(cos_a.dtype)
    return inner * cone


def light_terms(le: LightEffects, light: Light, V: Vec3, n: Vec3, E: Vec3 | None,
                effects: ShadeEffects):
    """The material-free scalars of one light at each point: `(amb, diff, spec_x, spec_gate)`.

    The light's contribution is `k_a a_i amb + k_d d_i diff + k_s s_i spec_gate spec_x^s_m`
    (per channel), with `amb = att * spot`, `diff = att * spot * max(n.L, 0)`,
    `spec_x = max(n.H, 0)` (or `max(R.E, 0)` for Phong's model) and `spec_gate = att * spot`
    where `n.L > 0` (GL's `f_i`), else 0. A term the effects leave out is None; `amb` is also
    None when the light has neither attenuation nor a spot (the weight is 1).
    """
    p = light.position
    xyz, w = _split(p[..., :3]), p[..., 3]
    if le.kind == "directional":
        L = safe_normalize3(xyz)
        is_dir = None
    else:
        to_light = tuple(safe_divide(c, w) - v for c, v in zip(xyz, V))
        L = safe_normalize3(to_light)
        if le.kind == "general":
            is_dir = w == 0
            L_dir = safe_normalize3(xyz)
            L = tuple(jnp.where(is_dir, a, b) for a, b in zip(L_dir, L))
        else:
            is_dir = None

    factor = None
    if le.attenuation:
        d = safe_norm3(to_light)
        den = (light.constant_attenuation + light.linear_attenuation * d
               + light.quadratic_attenuation * d * d)
        # GL divides by zero (k_c = 0 at the light, or all three factors 0): the light is
        # infinitely bright and the clamp makes it 1. The fallback keeps that limit, finite.
        att = safe_divide(1.0, den, fallback=1.0 / tiny(d.dtype))
        if is_dir is not None:
            att = jnp.where(is_dir, 1.0, att)
        factor = att
    if le.spot:
        spot = _spot_factor(light, L, effects.spot_softness)
        factor = spot if factor is None else factor * spot

    amb = diff = spec_x = spec_gate = None
    if le.ambient:
        amb = factor
    ndl = _dot(n, L)
    if le.diffuse:
        diff = positive_part(ndl) if factor is None else positive_part(ndl) * factor
    if le.specular:
        if effects.specular_model == "phong":
            R = tuple(2.0 * ndl * nc - lc for nc, lc in zip(n, L))
            x = R[2] if E is None else _dot(R, E)
        else:
            H = safe_normalize3((L[0], L[1], L[2] + 1.0) if E is None else
                                tuple(a + b for a, b in zip(L, E)))
            x = _dot(n, H)
        # f_i: no highlight on a side facing away from the light.
        spec_x = positive_part(x)
        spec_gate = jnp.where(ndl > 0, 1.0 if factor is None else factor, 0.0)
    return amb, diff, spec_x, spec_gate


def light_contribution(le: LightEffects, light: Light, V: Vec3, n: Vec3, E: Vec3 | None,
                       m: Material, effects: ShadeEffects) -> Vec3:
    """(R, G, B) of one light at each point: `att * spot * (ambient + diffuse + specular)`.

    `V`, `n`: the points and unit normals as (x, y, z) component arrays; `E` the unit eye
    direction likewise, or None for GL's infinite viewer (0, 0, 1).
    """
    amb, diff, spec_x, spec_gate = light_terms(le, light, V, n, E, effects)
    # Per point, each term's scalar weight (att * spot folded in); the channels share them.
    terms = []
    if le.ambient:
        terms.append((m.ambient, light.ambient, amb))
    if le.diffuse:
        terms.append((m.diffuse, light.diffuse, diff))
    if le.specular:
        terms.append((m.specular, light.specular, spec_gate * safe_pow(spec_x, m.shininess)))
    rgb = []
    for c in range(3):
        total = 0.0
        for mat, lit, weight in terms:
            k = mat[..., c] * lit[..., c]
            total = total + (k if weight is None else weight * k)
        rgb.append(total)
    return tuple(rgb)


def _group_contribution(le, group, V, n, E, m, effects) -> Vec3:
    """The summed (R, G, B) of lights with equal effects.

    Two or more lights are stacked and summed by a `lax.scan` over them, its body
    rematerialised (`jax.checkpoint`) for the backward pass. Measured on XLA:CPU (200k points,
    8 attenuated spot lights with specular, float32): forward 33 ms and gradient 129 ms of CPU
    time, against 367 / 853 ms for a `vmap` over packed (..., 3) vectors, and against 300 /
    200 ms with the lights unrolled, where XLA fuses every light into the output's
    concatenation and stops vectorising beyond about 6 spot lights. The scan also keeps the
    compile time independent of the number of lights.
    """
    if len(group) == 1:
        return light_contribution(le, group[0], V, n, E, m, effects)
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *group)

    def one(light):
        return light_contribution(le, light, V, n, E, m, effects)

    @jax.checkpoint
    def body(acc, light):
        return tuple(a + b for a, b in zip(acc, one(light))), None

    init = tuple(jnp.zeros(o.shape, o.dtype) for o in jax.eval_shape(one, group[0]))
    return jax.lax.scan(body, init, stacked)[0]


def _check_types(material, back_material, lights) -> None:
    """ValueError unless the materials are `Material`s and the lights `Light`s (a Light
    given as the material was an AttributeError deep in the effects)."""
    for name, m in (("material", material), ("back_material", back_material)):
        if m is not None and not isinstance(m, Material):
            raise ValueError(f"{name} must be a difflight.Material, got {type(m).__name__}")
    if not all(isinstance(li, Light) for li in lights):
        raise ValueError("lights must be a list of difflight.Light")


def _check_inputs(effects, positions, normals, material, back_material, lights) -> None:
    """ValueError for what would otherwise light the wrong thing silently: effects made for
    another number of lights (extra lights were dropped, missing ones an IndexError), points
    or normals whose last axis is not 3 (a (..., 2) array was lit as something else), and
    `_check_types`."""
    for name, a in (("positions", positions), ("normals", normals)):
        if jnp.ndim(a) < 1 or jnp.shape(a)[-1] != 3:
            raise ValueError(f"{name} has shape {jnp.shape(a)}; give (..., 3) eye-space "
                             "vectors")
    lights = tuple(lights)
    _check_types(material, back_material, lights)
    if len(effects.lights) != len(lights):
        raise ValueError(f"the effects are for {len(effects.lights)} light(s), but "
                         f"{len(lights)} are given; make them with shade_effects(materials, "
                         "these lights, light_model)")


def shade_channels(effects: ShadeEffects, positions: Float[Array, "... 3"],
                   normals: Float[Array, "... 3"], material: Material, lights: Sequence[Light],
                   light_model: LightModel, back_material: Material | None = None,
                   front_facing: ArrayLike | None = None) -> tuple[Array, Array, Array, Array]:
    """`shade` as its four channels (R, G, B, alpha), separate (...) arrays.

    For many points prefer this and keep the channels apart: XLA:CPU fuses the stack of
    `shade` into one loop over (..., 4) that recomputes the whole lighting for every channel,
    element by element (measured 44 ms against 3.5 ms for 262k points, one point light).
    """
    _check_inputs(effects, positions, normals, material, back_material, lights)
    dtype = float_dtype(positions, normals)
    V = _split(jnp.asarray(positions, dtype))
    n = safe_normalize3(_split(jnp.asarray(normals, dtype)))
    material, lights, light_model = _cast((material, tuple(lights), light_model), dtype)
    if front_facing is not None and effects.two_side:
        ff = jnp.asarray(front_facing)
        if back_material is not None:
            material = select_material(ff, material, _cast(back_material, dtype))
        n = tuple(jnp.where(ff, c, -c) for c in n)

    E = safe_normalize3(tuple(-c for c in V)) if effects.local_viewer else None

    rgb = [0.0, 0.0, 0.0]
    for c in range(3):
        if effects.emission:
            rgb[c] = rgb[c] + material.emission[..., c]
        if effects.global_ambient:
            rgb[c] = rgb[c] + material.ambient[..., c] * light_model.ambient[..., c]
    for le, idx in effects.light_groups():
        group = _group_contribution(le, [lights[i] for i in idx], V, n, E, material, effects)
        rgb = [a + b for a, b in zip(rgb, group)]
    alpha = material.diffuse[..., 3]
    shape = jnp.broadcast_shapes(*(jnp.shape(c) for c in (*V, *n, alpha)),
                                 *(jnp.shape(c) for c in rgb))
    out = [jnp.broadcast_to(clamp01(jnp.asarray(c, dtype)), shape) for c in rgb]
    out.append(clamp01(jnp.broadcast_to(alpha, shape)))       # (GL clamps alpha too)
    return tuple(out)


def shade(effects: ShadeEffects, positions: Float[Array, "... 3"], normals: Float[Array, "... 3"],
          material: Material, lights: Sequence[Light], light_model: LightModel,
          back_material: Material | None = None,
          front_facing: ArrayLike | None = None) -> Float[Array, "... 4"]:
    """The lighting equation under fixed `effects` (pure; call it inside your own `jit`).

    `normals` are normalised (as with GL_NORMALIZE); a zero normal stays zero. With two-sided
    lighting, points where `front_facing` is False use `back_material` and `-n`.
    """
    return jnp.stack(shade_channels(effects, positions, normals, material, lights, light_model,
                                    back_material, front_facing), axis=-1)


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
    `positions`/`normals`. Vectors are normalised safely: a zero, inf or NaN vector is taken
    as the zero vector (no NaN in the colour; check your inputs for NaN yourself). Effects made
    for another number of lights, or vectors not of length 3, raise ValueError.

    Compiled with `equinox.filter_jit`: a second call with the same structure and new numbers
    reuses the program.
    """
    light_model = LightModel() if light_model is None else light_model
    lights = tuple(lights)
    _check_types(material, back_material, lights)      # (before the effects read them)
    positions = jnp.asarray(positions)
    normals = jnp.asarray(normals)
    if effects is None:
        mats = (material,) if back_material is None else (material, back_material)
        effects = shade_effects(mats, lights, light_model)
    if front_facing is not None:
        front_facing = jnp.asarray(front_facing, bool)
    return _shade_compiled(effects, positions, normals, material, lights, light_model,
                           back_material, front_facing)
