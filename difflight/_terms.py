"""The lighting equation split at the material: light terms once, materials many times.

With the geometry, the camera and the lights fixed, GL's colour is affine in the material
colours and a sum of powers in the shininess, per channel `c`:

    colour_c = clamp(e_c + k_a,c A_c + k_d,c D_c + k_s,c sum_i G_i,c x_i^s, 0, 1)

    A_c = a_global,c + sum_i att_i spot_i a_i,c          (ambient)
    D_c = sum_i att_i spot_i max(n.L_i, 0) d_i,c         (diffuse)
    x_i = max(n.H_i, 0),   G_i,c = f_i att_i spot_i s_i,c (specular, GL's f_i gate)

`light_terms` computes `A`, `D`, `x` and `G` at a set of points (the geometry, normalisation,
attenuation, spot cones and half vectors: everything but the material); `apply_material`
finishes the equation for any material. `apply_material(light_terms(...), m) == shade(..., m)`
(the same terms, summed in another order). This is what makes a material fit cheap: its
residual re-runs only `apply_material` and the compositing (`difflight.lighting_terms`,
`difflight.shade_terms`).
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._effects import ShadeEffects
from ._lighting import _cast, _split, light_terms, select_material
from ._numerics import clamp01, float_dtype, pow_from_log, safe_log_base, safe_normalize3
from ._params import Light, LightModel, Material

__all__ = ["LightTerms", "light_terms_at", "apply_material"]


class LightTerms(eqx.Module):
    """Material-free lighting at N points (see the module docs). Channels are separate arrays.

    - `ambient`, `diffuse`: three (N,) arrays (R, G, B) or None when no term uses them;
    - `spec_log`, `spec_ok`: `safe_log_base` of the (L, N) bases `x_i` of the L lights with
      specular (`log x_i`, and `x_i > 0`), `spec_gain`: three (L, N) arrays `G_i,c`; all None
      without specular.
    """

    ambient: tuple[Array, Array, Array] | None
    diffuse: tuple[Array, Array, Array] | None
    spec_log: Array | None
    spec_ok: Array | None
    spec_gain: tuple[Array, Array, Array] | None


def _stack_over(le, group, V, n, E, effects):
    """light_terms of each light of a group, stacked along a new first axis."""
    def one(light):
        return light_terms(le, light, V, n, E, effects)
    if len(group) == 1:
        return jax.tree_util.tree_map(lambda a: a[None], one(group[0]))
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *group)
    return jax.lax.map(one, stacked)


def light_terms_at(effects: ShadeEffects, positions: Float[Array, "... 3"],
                   normals: Float[Array, "... 3"], lights: Sequence[Light],
                   light_model: LightModel, front_facing: ArrayLike | None = None) -> LightTerms:
    """`LightTerms` of eye-space points (flattened to N), as `shade` would light them.

    Normals are normalised; with two-sided lighting, points whose `front_facing` is False use
    `-n` (their back material is chosen by `apply_material`).
    """
    dtype = float_dtype(positions, normals)
    shape = jnp.broadcast_shapes(jnp.shape(positions)[:-1], jnp.shape(normals)[:-1])
    pos = jnp.broadcast_to(jnp.asarray(positions, dtype), shape + (3,)).reshape(-1, 3)
    nrm = jnp.broadcast_to(jnp.asarray(normals, dtype), shape + (3,)).reshape(-1, 3)
    N = pos.shape[0]
    V = _split(pos)
    n = safe_normalize3(_split(nrm))
    lights, light_model = _cast((tuple(lights), light_model), dtype)
    if front_facing is not None and effects.two_side:
        ff = jnp.broadcast_to(jnp.asarray(front_facing), shape).reshape(-1)
        n = tuple(jnp.where(ff, c, -c) for c in n)
    E = safe_normalize3(tuple(-c for c in V)) if effects.local_viewer else None

    zero = jnp.zeros((N,), dtype)
    amb = [light_model.ambient[c] + zero for c in range(3)] if effects.global_ambient else None
    dif = None
    xs, gains = [], []
    for le, idx in effects.light_groups():
        group = [lights[i] for i in idx]
        # each term (L, N): a term the same at every point (a directional spot light's
        # factor is) came out (L,), and `a * la[:, None]` an (L, L) product (two such lights:
        # a shape error; three on a 3-vertex mesh: wrong colours, 0.015 off)
        a, d, x, g = (None if t is None else jnp.broadcast_to(
            t.reshape(t.shape + (1,) * (2 - t.ndim)), (len(idx), N))
            for t in _stack_over(le, group, V, n, E, effects))
        cols = [(lights[i].ambient, lights[i].diffuse, lights[i].specular) for i in idx]
        if le.ambient:
            amb = amb or [zero] * 3
            for c in range(3):
                la = jnp.stack([col[0][c] for col in cols])
                amb[c] = amb[c] + (jnp.sum(la) + zero if a is None
                                   else jnp.sum(a * la[:, None], axis=0))
        if le.diffuse:
            dif = dif or [zero] * 3
            for c in range(3):
                ld = jnp.stack([col[1][c] for col in cols])
                dif[c] = dif[c] + jnp.sum(d * ld[:, None], axis=0)
        if le.specular:
            xs.append(x)
            gains.append(jnp.stack([g * jnp.stack([col[2][c] for col in cols])[:, None]
                                    for c in range(3)]))
    if amb is None and dif is None and not xs:
        amb = [zero] * 3          # nothing lights the points (emission only): keep N known
    log_x, ok = safe_log_base(jnp.concatenate(xs), dtype) if xs else (None, None)
    spec_gain = tuple(_bounded(g) for g in jnp.concatenate(gains, axis=1)) if gains else None
    return LightTerms(ambient=None if amb is None else tuple(_bounded(a) for a in amb),
                      diffuse=None if dif is None else tuple(_bounded(d) for d in dif),
                      spec_log=log_x, spec_ok=ok, spec_gain=spec_gain)


def _bounded(x):
    """`x` clipped to +-sqrt(max) of its dtype. GL's zero attenuation (an infinitely bright
    light: `_lighting.light_terms` takes 1/tiny) times a light colour overflowed to inf here,
    and `apply_material`'s `inf * 0` (no highlight, or a zero material colour) made the colour
    NaN where `shade_points` (which multiplies in another order) gives 1. Any bound far above
    1 saturates GL's clamp alike (short of a highlight factor below 1/sqrt(max))."""
    b = float(np.sqrt(jnp.finfo(x.dtype).max))
    return jnp.clip(x, -b, b)


def apply_material(effects: ShadeEffects, terms: LightTerms, material: Material,
                   back_material: Material | None = None,
                   front_facing: ArrayLike | None = None) -> Float[Array, "N 4"]:
    """The clamped RGBA of the points of `terms` under `material` (N, 4).

    With two-sided lighting, points whose `front_facing` is False use `back_material`
    (default: `material`).
    """
    ref = next(a for a in jax.tree_util.tree_leaves(terms) if jnp.issubdtype(a.dtype,
                                                                              jnp.floating))
    dtype = ref.dtype
    N = ref.shape[-1]
    m = _cast(material, dtype)
    if front_facing is not None and effects.two_side and back_material is not None:
        m = select_material(jnp.broadcast_to(jnp.asarray(front_facing), (N,)), m,
                            _cast(back_material, dtype))
    spec = None
    if terms.spec_log is not None:
        powed = pow_from_log(terms.spec_log, terms.spec_ok, m.shininess)  # (L, N)
        spec = [jnp.sum(g * powed, axis=0) for g in terms.spec_gain]
    rgb = []
    for c in range(3):
        total = jnp.zeros((N,), dtype)
        if effects.emission:
            total = total + m.emission[..., c]
        if terms.ambient is not None:
            total = total + m.ambient[..., c] * terms.ambient[c]
        if terms.diffuse is not None:
            total = total + m.diffuse[..., c] * terms.diffuse[c]
        if spec is not None:
            total = total + m.specular[..., c] * spec[c]
        rgb.append(clamp01(total))
    rgb.append(clamp01(jnp.broadcast_to(m.diffuse[..., 3], (N,))))   # (GL clamps alpha too)
    return jnp.stack(rgb, axis=-1)
