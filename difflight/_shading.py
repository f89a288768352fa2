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


def shade_object(scene, obj, index: int, fragments: Fragments, effects: ShadeEffects,
                 lights) -> tuple[Float[Array, "HS WS K 4"], Array]:
    """RGBA of every candidate of `fragments` that lies on object `index` (others arbitrary).

    Per-face data (colours or corner positions and normals) are packed into one table of
    shape (F, C) and gathered once per fragment (a row gather is the fast one on XLA:CPU).
    """
    mask, lf = fragments.object_of(index)
    faces = obj.mesh.faces
    lm = scene.light_model
    two = effects.two_side
    ff = fragments.front_facing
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
        g = jnp.concatenate(cols, axis=-1)[lf]                     # (HS, WS, K, 4 or 8)
        if two:
            return jnp.where(ff[..., None], g[..., :4], g[..., 4:]), mask
        return g, mask
    b = [fragments.bary[..., i:i + 1] for i in range(3)]
    if obj.shading == "gouraud":
        cols = [_lit(effects, pos, nrm, obj, lights, lm, True)[faces].reshape(n_faces, 12)]
        if two:
            cols.append(_lit(effects, pos, nrm, obj, lights, lm, False)[faces]
                        .reshape(n_faces, 12))
        g = jnp.concatenate(cols, axis=-1)[lf]                     # (HS, WS, K, 12 or 24)
        col = b[0] * g[..., 0:4] + b[1] * g[..., 4:8] + b[2] * g[..., 8:12]
        if two:
            back = b[0] * g[..., 12:16] + b[1] * g[..., 16:20] + b[2] * g[..., 20:24]
            col = jnp.where(ff[..., None], col, back)
        return col, mask
    # phong
    tab = jnp.concatenate([pos[faces].reshape(n_faces, 9), nrm[faces].reshape(n_faces, 9)],
                          axis=-1)
    g = tab[lf]                                                    # (HS, WS, K, 18)
    p = b[0] * g[..., 0:3] + b[1] * g[..., 3:6] + b[2] * g[..., 6:9]
    n = b[0] * g[..., 9:12] + b[1] * g[..., 12:15] + b[2] * g[..., 15:18]
    col = shade(effects, p, n, obj.material, lights, lm, back_material=obj.back_material,
                front_facing=ff)
    return col, mask


def composite(scene, fragments: Fragments, effects: tuple[ShadeEffects, ...]) -> Array:
    """The (H, W, 4) image: weighted colours over the background, box-filtered, row 0 on top."""
    lights = transform_lights(scene.lights, scene.camera.view, scene.light_space)
    dtype = fragments.bary.dtype
    rgb = jnp.zeros(fragments.face.shape + (3,), dtype)
    for i, (obj, eff) in enumerate(zip(scene.objects, effects, strict=True)):
        col, mask = shade_object(scene, obj, i, fragments, eff, lights)
        rgb = rgb + jnp.where(mask[..., None], col[..., :3].astype(dtype), 0.0)
    bg = jnp.asarray(scene.background, dtype)
    out = (jnp.sum(fragments.weight[..., None] * rgb, axis=-2)
           + fragments.background[..., None] * bg[:3])
    img = jnp.concatenate([out, fragments.coverage[..., None]], axis=-1)
    S = fragments.samples
    if S > 1:
        HS, WS = img.shape[:2]
        img = img.reshape(HS // S, S, WS // S, S, 4).mean(axis=(1, 3))
    return img
