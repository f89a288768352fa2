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

import jax.numpy as jnp
from jaxtyping import Array, Float

from ._camera import transform_lights
from ._effects import ShadeEffects
from ._lighting import shade
from ._normals import face_normals, vertex_normals
from ._raster import Fragments

__all__ = ["eye_geometry", "shade_object", "composite"]


def eye_geometry(scene, obj):
    """Eye-space vertex positions and normals of one object (normals per vertex).

    Normals: the mesh's own, else the angle-weighted smooth vertex normals of its faces.
    """
    mv = scene.camera.view @ obj.transform
    v = obj.mesh.vertices
    pos = v @ mv[:3, :3].T + mv[:3, 3]
    nmat = jnp.linalg.inv(mv[:3, :3]).T
    normals = obj.mesh.normals
    if normals is None:
        normals = vertex_normals(v, obj.mesh.faces)
    return pos, normals @ nmat.T, nmat


def _lit(effects, pos, nrm, obj, lights, light_model, front: bool):
    """Colours of points lit as front (or back) faces, whatever the effects' two_side."""
    ff = jnp.full(pos.shape[:-1], front)
    return shade(effects, pos, nrm, obj.material, lights, light_model,
                 back_material=obj.back_material, front_facing=ff)


def shade_object(scene, obj, effects: ShadeEffects, lights, lf, bary, ff
                 ) -> Float[Array, "n 4"]:
    """RGBA of candidate slots that lie on `obj`: local face `lf` (n,), perspective-correct
    barycentrics `bary` (n, 3) and facing `ff` (n,) (slots of other objects: arbitrary).

    Per-face data (colours or corner positions and normals) are packed into one table of
    shape (F, C) and gathered once per slot (a row gather is the fast one on XLA:CPU).
    """
    faces = obj.mesh.faces
    lm = scene.light_model
    two = effects.two_side
    pos, nrm, nmat = eye_geometry(scene, obj)
    n_faces = faces.shape[0]
    if obj.shading == "flat":
        last = faces[:, 2]
        if obj.mesh.normals is None:
            n_face = face_normals(obj.mesh.vertices, faces) @ nmat.T
        else:
            n_face = nrm[last]
        p_face = pos[last]
        cols = [_lit(effects, p_face, n_face, obj, lights, lm, True)]
        if two:
            cols.append(_lit(effects, p_face, n_face, obj, lights, lm, False))
        g = jnp.concatenate(cols, axis=-1)[lf]                     # (n, 4 or 8)
        if two:
            return jnp.where(ff[:, None], g[:, :4], g[:, 4:])
        return g
    b = [bary[:, i:i + 1] for i in range(3)]
    if obj.shading == "gouraud":
        cols = [_lit(effects, pos, nrm, obj, lights, lm, True)[faces].reshape(n_faces, 12)]
        if two:
            cols.append(_lit(effects, pos, nrm, obj, lights, lm, False)[faces]
                        .reshape(n_faces, 12))
        g = jnp.concatenate(cols, axis=-1)[lf]                     # (n, 12 or 24)
        col = b[0] * g[:, 0:4] + b[1] * g[:, 4:8] + b[2] * g[:, 8:12]
        if two:
            back = b[0] * g[:, 12:16] + b[1] * g[:, 16:20] + b[2] * g[:, 20:24]
            col = jnp.where(ff[:, None], col, back)
        return col
    # phong
    tab = jnp.concatenate([pos[faces].reshape(n_faces, 9), nrm[faces].reshape(n_faces, 9)],
                          axis=-1)
    g = tab[lf]                                                    # (n, 18)
    p = b[0] * g[:, 0:3] + b[1] * g[:, 3:6] + b[2] * g[:, 6:9]
    n = b[0] * g[:, 9:12] + b[1] * g[:, 12:15] + b[2] * g[:, 15:18]
    return shade(effects, p, n, obj.material, lights, lm, back_material=obj.back_material,
                 front_facing=ff)


def composite(scene, fragments: Fragments, effects: tuple[ShadeEffects, ...]) -> Array:
    """The (H, W, 4) image: weighted colours over the background, box-filtered, row 0 on top.

    Only the filled candidate slots `fragments.slots` are shaded (see `_compact.py`); their
    weighted colours are summed into their samples with a scatter-add.
    """
    lights = transform_lights(scene.lights, scene.camera.view, scene.light_space)
    dtype = fragments.bary.dtype
    HS, WS, K = fragments.face.shape
    N0 = HS * WS * K
    face = fragments.face.reshape(-1)
    idx = fragments.slots
    safe = jnp.minimum(idx, N0 - 1)
    f = face[safe]
    ok = (idx < N0) & (f >= 0)
    bary = fragments.bary.reshape(-1, 3)[safe]
    ff = fragments.front_facing.reshape(-1)[safe]
    w = jnp.where(ok, fragments.weight.reshape(-1)[safe], 0.0)
    rgb = jnp.zeros(idx.shape + (3,), dtype)
    offs = fragments.face_offsets
    for i, (obj, eff) in enumerate(zip(scene.objects, effects, strict=True)):
        mask = ok & (f >= offs[i]) & (f < offs[i + 1])
        lf = jnp.where(mask, f - offs[i], 0)
        col = shade_object(scene, obj, eff, lights, lf, bary, ff)
        rgb = rgb + jnp.where(mask[:, None], col[:, :3].astype(dtype), 0.0)
    contrib = w[:, None] * rgb
    if idx.shape[0] == N0:          # dense (traced visibility): slot i is sample i // K
        out = jnp.sum(contrib.reshape(HS, WS, K, 3), axis=2)
    else:
        out = jnp.zeros((HS * WS, 3), dtype).at[idx // K].add(contrib, mode="drop")
        out = out.reshape(HS, WS, 3)
    bg = jnp.asarray(scene.background, dtype)
    out = out + fragments.background[..., None] * bg[:3]
    img = jnp.concatenate([out, fragments.coverage[..., None]], axis=-1)
    S = fragments.samples
    if S > 1:
        img = img.reshape(HS // S, S, WS // S, S, 4).mean(axis=(1, 3))
    return img
