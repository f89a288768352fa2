"""Flat, Gouraud and Phong shading of rasterised fragments, and compositing into an image.

Everything is lit in eye space with `difflight.shade` (the GL equation) under static effects:

- vertices: `V_eye = (view @ transform) v`; normals: `n_eye = N n` with `N` the inverse
  transpose of `(view @ transform)`'s upper 3x3 (GL's normal matrix), renormalised by `shade`;
- lights: `transform_lights(scene.lights, view, scene.light_space)` (glLightfv after the view);
- **flat** (glShadeModel(GL_FLAT)): each triangle takes the colour of its *last* vertex (GL's
  provoking vertex), lit with that vertex's position and normal (the geometric face normal
  when the mesh has no normals);
- **gouraud** (GL_SMOOTH): each vertex is lit once, colours (clamped, as GL clamps before
  interpolation) are interpolated with the perspective-correct barycentrics;
- **phong**: eye-space position and normal are interpolated per fragment and lit there.

Two-sided lighting (GL_LIGHT_MODEL_TWO_SIDE): back-facing fragments (per primitive, from the
window-space winding) use the object's back material (default: front) and `-n`; for flat and
Gouraud both colours are computed per vertex and the primitive picks one, as GL does.

Compositing: `rgb = sum_k w_k c_k + w_bg * background`, `alpha = coverage`; then the `S x S`
samples of each pixel are averaged (a box filter).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

from ._camera import transform_lights
from ._compact import materialize
from ._effects import ShadeEffects
from ._eye import eye_vertices
from ._lighting import shade, shade_channels
from ._normals import face_normals
from ._raster import Fragments
from ._terms import apply_material, light_terms_at

__all__ = ["eye_geometry", "shade_object", "object_terms", "shade_object_terms", "scene_terms",
           "SceneTerms", "slot_channels", "slot_colours", "composite"]


def eye_geometry(scene, obj):
    """Eye-space vertex positions and normals of one object (normals per vertex).

    Normals: the mesh's own, else the angle-weighted smooth vertex normals of its faces.
    """
    return eye_vertices(scene.camera.view, obj.transform, obj.mesh.vertices, obj.mesh.faces,
                        obj.mesh.normals)


def _points(scene, obj, lf, bary, gbuf=None):
    """The points an object is lit at, per its shading mode, as (positions, normals, sides):
    `sides` lists the facing of each lit copy (True front, False back, None per slot).

    - flat: each face's last vertex (GL's provoking vertex), the face normal without mesh
      normals; gouraud: every vertex; both lit as front (and back with two-sided lighting);
    - phong: each candidate slot, position and normal interpolated with `bary` (lit with the
      slot's own facing); `gbuf`: the fragments' `slot_eye` (position, normal), the same
      interpolation done by the rasteriser (then nothing is gathered per face here).
    """
    if obj.shading == "phong" and gbuf is not None:
        return gbuf[:, 0:3], gbuf[:, 3:6], _lit_sides(obj)
    faces = obj.mesh.faces
    pos, nrm, nmat = eye_geometry(scene, obj)
    if obj.shading == "flat":
        last = faces[:, 2]
        if obj.mesh.normals is None:
            n_face = face_normals(obj.mesh.vertices, faces) @ nmat.T
        else:
            n_face = nrm[last]
        return pos[last], n_face, _lit_sides(obj)
    if obj.shading == "gouraud":
        return pos, nrm, _lit_sides(obj)
    n_faces = faces.shape[0]
    b = [bary[:, i:i + 1] for i in range(3)]
    tab = materialize(jnp.concatenate([pos[faces].reshape(n_faces, 9),
                                       nrm[faces].reshape(n_faces, 9)], axis=-1))
    g = tab[lf]                                                    # (n, 18)
    p = b[0] * g[:, 0:3] + b[1] * g[:, 3:6] + b[2] * g[:, 6:9]
    n = b[0] * g[:, 9:12] + b[1] * g[:, 12:15] + b[2] * g[:, 15:18]
    return p, n, _lit_sides(obj)


def _sides(effects, sides):
    """The lit copies to compute: the back copy only with two-sided lighting."""
    return sides if (sides == (None,) or effects.two_side) else sides[:1]


def _channels(col) -> tuple:
    """(R, G, B, A) of an (n, 4) array, or the tuple of channels unchanged."""
    if isinstance(col, tuple):
        return col
    return tuple(col[:, c] for c in range(4))


def _to_slots(obj, effects, cols, lf, bary, ff, store: bool = True) -> tuple:
    """RGBA per candidate slot, as four (n,) channel arrays, from the colours `cols` of the
    lit copies (see `_points`; Phong: the slots' own channels)."""
    return _channels(_to_slots_packed(obj, effects, cols, lf, bary, ff, store))


def _to_slots_packed(obj, effects, cols, lf, bary, ff, store: bool = True):
    """`store`: the Gouraud colour table is written to memory before the per-slot gather
    (`materialize`; it pays when the channels are composited apart, see `composite`)."""
    two = effects.two_side
    if obj.shading == "flat":
        g = jnp.concatenate(cols, axis=-1)[lf]                     # (n, 4 or 8)
        if two:
            return jnp.where(ff[:, None], g[:, :4], g[:, 4:])
        return g
    if obj.shading == "gouraud":
        faces = obj.mesh.faces
        n_faces = faces.shape[0]
        b = [bary[:, i:i + 1] for i in range(3)]
        g = jnp.concatenate([c[faces].reshape(n_faces, 12) for c in cols], axis=-1)
        g = (materialize(g) if store else g)[lf]
        col = b[0] * g[:, 0:4] + b[1] * g[:, 4:8] + b[2] * g[:, 8:12]
        if two:
            back = b[0] * g[:, 12:16] + b[1] * g[:, 16:20] + b[2] * g[:, 20:24]
            col = jnp.where(ff[:, None], col, back)
        return col
    return cols[0]


def _facing(side, ff, shape):
    return ff if side is None else jnp.full(shape, side)


def shade_object(scene, obj, effects: ShadeEffects, lights, lf, bary, ff,
                 store: bool = True, gbuf=None) -> tuple:
    """RGBA of candidate slots that lie on `obj`, as four (n,) channel arrays: local face
    `lf` (n,), perspective-correct barycentrics `bary` (n, 3) and facing `ff` (n,) (slots of
    other objects: arbitrary).

    Per-face data (colours or corner positions and normals) are packed into one table of
    shape (F, C) and gathered once per slot (a row gather is the fast one on XLA:CPU). Phong
    slots keep their channels apart (`shade_channels`) down to the image.
    """
    p, n, sides = _points(scene, obj, lf, bary, gbuf)
    fn = shade_channels if obj.shading == "phong" else shade
    cols = [fn(effects, p, n, obj.material, lights, scene.light_model,
               back_material=obj.back_material, front_facing=_facing(s, ff, p.shape[:-1]))
            for s in _sides(effects, sides)]
    return _to_slots(obj, effects, cols, lf, bary, ff, store)


def object_terms(scene, obj, effects: ShadeEffects, lights, lf, bary, ff,
                 gbuf=None) -> tuple:
    """The `LightTerms` of each lit copy of `obj` (see `_points`): everything but the material."""
    p, n, sides = _points(scene, obj, lf, bary, gbuf)
    return tuple(light_terms_at(effects, p, n, lights, scene.light_model,
                                front_facing=_facing(s, ff, p.shape[:-1]))
                 for s in _sides(effects, sides))


def shade_object_terms(obj, effects: ShadeEffects, terms: tuple, lf, bary, ff,
                       store: bool = True) -> tuple:
    """`shade_object` from the object's precomputed `object_terms` and its current material."""
    cols = [apply_material(effects, t, obj.material, obj.back_material,
                           front_facing=_facing(s, ff, (_n_points(t),)))
            for t, s in zip(terms, _sides(effects, _lit_sides(obj)), strict=True)]
    return _to_slots(obj, effects, cols, lf, bary, ff, store)


def _lit_sides(obj) -> tuple:
    return (None,) if obj.shading == "phong" else (True, False)


def _n_points(terms) -> int:
    return jax.tree_util.tree_leaves(terms)[0].shape[-1]


def _slot_data(fragments: Fragments):
    """The processed candidate slots: indices, their face, validity, barycentrics, facing
    and weight (stored per slot by the rasteriser: nothing is gathered)."""
    f = fragments.slot_face
    ok = f >= 0
    return fragments.slots, f, ok, fragments.slot_bary, fragments.slot_front, \
        jnp.where(ok, fragments.slot_weight, 0.0)


def _gbuf(fragments: Fragments, i: int):
    """Object `i`'s `slot_eye` if the fragments carry it, else None."""
    if i < len(fragments.gbuffer) and fragments.gbuffer[i]:
        return fragments.slot_eye
    return None


def _object_slots(fragments, f, ok, i):
    offs = fragments.face_offsets
    mask = ok & (f >= offs[i]) & (f < offs[i + 1])
    return mask, jnp.where(mask, f - offs[i], 0)


class SceneTerms(eqx.Module):
    """What `shade_terms` needs besides the materials: per object the `LightTerms` of its lit
    copies, and the processed slots' data (gathered once from the fragments: indices, validity
    per object, local faces, barycentrics, facing, weights); `effects`, the `ShadeEffects`
    (static) the terms were made with, which the materials are applied under."""

    objects: tuple
    effects: tuple = eqx.field(static=True)
    idx: Array
    masks: tuple
    local_faces: tuple
    bary: Array
    front_facing: Array
    weight: Array


def scene_terms(scene, fragments: Fragments, effects: tuple[ShadeEffects, ...]) -> SceneTerms:
    """The `SceneTerms` of cached `fragments` (see `difflight.lighting_terms`)."""
    lights = transform_lights(scene.lights, scene.camera.view, scene.light_space)
    idx, f, ok, bary, ff, w = _slot_data(fragments)
    objs, masks, lfs = [], [], []
    for i, (obj, eff) in enumerate(zip(scene.objects, effects, strict=True)):
        mask, lf = _object_slots(fragments, f, ok, i)
        objs.append(object_terms(scene, obj, eff, lights, lf, bary, ff, _gbuf(fragments, i)))
        masks.append(mask)
        lfs.append(lf)
    return SceneTerms(objects=tuple(objs), effects=tuple(effects), idx=idx, masks=tuple(masks),
                      local_faces=tuple(lfs), bary=bary, front_facing=ff, weight=w)


def slot_channels(scene, fragments: Fragments, effects: tuple[ShadeEffects, ...],
                   terms: SceneTerms | None = None, store: bool = True):
    """The weighted `w_k c_k` of every processed slot as three (n,) channel arrays (R, G,
    B), and the slot indices (`store`: see `_to_slots_packed`)."""
    dtype = fragments.slot_bary.dtype
    if terms is None:
        idx, f, ok, bary, ff, w = _slot_data(fragments)
        lights = transform_lights(scene.lights, scene.camera.view, scene.light_space)
    else:
        idx, bary, ff, w = terms.idx, terms.bary, terms.front_facing, terms.weight
    rgb = [jnp.zeros(idx.shape, dtype)] * 3
    for i, (obj, eff) in enumerate(zip(scene.objects, effects, strict=True)):
        if terms is None:
            mask, lf = _object_slots(fragments, f, ok, i)
            col = shade_object(scene, obj, eff, lights, lf, bary, ff, store,
                               _gbuf(fragments, i))
        else:
            mask, lf = terms.masks[i], terms.local_faces[i]
            col = shade_object_terms(obj, eff, terms.objects[i], lf, bary, ff, store)
        rgb = [a + jnp.where(mask, c.astype(dtype), 0.0) for a, c in zip(rgb, col[:3])]
    return [w * c for c in rgb], idx


def slot_colours(scene, fragments: Fragments, effects: tuple[ShadeEffects, ...],
                 terms: SceneTerms | None = None):
    """The weighted RGB `w_k c_k` of every processed slot (n, 3), and the slot indices."""
    rgb, idx = slot_channels(scene, fragments, effects, terms, store=False)
    return jnp.stack(rgb, axis=-1), idx


def composite(scene, fragments: Fragments, effects: tuple[ShadeEffects, ...],
              terms: SceneTerms | None = None) -> Array:
    """The (H, W, 4) image: weighted colours over the background, box-filtered, row 0 on top.

    `terms`: the precomputed `SceneTerms` of these fragments (then only the materials are read
    from `scene`; geometry, camera and lights are those the terms were computed with).
    Only the filled candidate slots `fragments.slots` are shaded (see `_compact.py`); their
    weighted colours are summed into their samples with a scatter-add.
    """
    dtype = fragments.slot_bary.dtype
    HS, WS, K = fragments.face.shape
    N0 = HS * WS * K

    def to_samples(c, idx):
        """Values (n, ...) of the slots `idx` summed into their samples: (HS, WS, ...)."""
        if idx.shape[0] == N0:          # dense (traced visibility): slot i is sample i // K
            return jnp.sum(c.reshape((HS, WS, K) + c.shape[1:]), axis=2)
        out = jnp.zeros((HS * WS,) + c.shape[1:], dtype).at[idx // K].add(c, mode="drop")
        return out.reshape((HS, WS) + c.shape[1:])

    if any(o.shading == "phong" for o in scene.objects):
        # each channel summed into its samples on its own: a stack of the (n,) channels of
        # lit slots would be fused into one loop that recomputes every slot's lighting once
        # per channel
        contrib, idx = slot_channels(scene, fragments, effects, terms)
        out = jnp.stack([to_samples(c, idx) for c in contrib], axis=-1)
    else:
        # flat and Gouraud slots only interpolate stored colours: one scatter of (n, 3) rows
        # is faster than three (measured: Gouraud re-shade forward 2x)
        contrib, idx = slot_colours(scene, fragments, effects, terms)
        out = to_samples(contrib, idx)
    bg = jnp.asarray(scene.background, dtype)
    out = out + fragments.background[..., None] * bg[:3]
    img = jnp.concatenate([out, fragments.coverage[..., None]], axis=-1)
    S = fragments.samples
    if S > 1:
        img = img.reshape(HS // S, S, WS // S, S, 4).mean(axis=(1, 3))
    return img
