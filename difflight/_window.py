"""Vertices to window coordinates, per-face setup (facing, culling, validity).

Written once for both array modules: `xp = jax.numpy` inside the compiled rasteriser and
`xp = numpy` for the capacity plan computed from concrete geometry before compiling.

- `clip = P @ V @ M @ v` per object (math order, column vectors).
- Window coordinates of the supersampled raster (`WS = W * S`, `HS = H * S`), glViewport and
  glDepthRange(0, 1): `x_w = (x/w + 1) WS / 2`, `y_w = (y/w + 1) HS / 2` (y up),
  `z_w = (z/w + 1) / 2`. A vertex with `w <= W_EPS` (at or behind the eye plane) gets
  harmless placeholder coordinates and makes its triangles invalid (dropped, not clipped).
- Twice the signed area `A = (x1-x0)(y2-y0) - (x2-x0)(y1-y0)` is positive for triangles
  counter-clockwise in window coordinates: front faces under glFrontFace(GL_CCW).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ._numerics import at_least_float32

__all__ = ["W_EPS", "AREA_EPS", "Geometry", "GeoObject", "geometry", "clip_vertices",
           "face_setup", "signed_area2"]

W_EPS = 1e-6      # vertices with clip w <= W_EPS are at or behind the eye: their faces drop
AREA_EPS = 1e-12  # |A| (supersampled pixels^2) at or below this: degenerate or edge-on


class GeoObject(eqx.Module):
    """The part of an `Object` that rasterisation sees: vertices, faces, model matrix."""

    vertices: Float[Array, "V 3"]
    faces: Int[Array, "F 3"]
    transform: Float[Array, "4 4"]


class Geometry(eqx.Module):
    """The part of a `Scene` that rasterisation depends on (no materials, lights, shading), so
    a change of those never recompiles or reruns visibility."""

    objects: tuple[GeoObject, ...]
    camera: object
    raster: object
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)


def geometry(scene) -> Geometry:
    """The `Geometry` of a `Scene` (or a `Geometry` unchanged)."""
    if isinstance(scene, Geometry):
        return scene
    objs = tuple(GeoObject(o.mesh.vertices, o.mesh.faces, o.transform) for o in scene.objects)
    return Geometry(objs, scene.camera, scene.raster, scene.width, scene.height)


def clip_vertices(scene, xp=jnp):
    """Clip-space vertices of all objects (V, 4), concatenated faces with global vertex
    indices (F, 3) and the static face offsets of the objects (plus the total)."""
    cam = scene.camera
    clips, faces, offsets = [], [], [0]
    vbase = 0
    for obj in scene.objects:
        # (half precision widened here too: `_params._as_float` widens what the constructors
        # get, not a scene cast leaf by leaf)
        w32 = at_least_float32
        m = w32(cam.projection) @ w32(cam.view) @ w32(obj.transform)
        v = w32(obj.vertices)
        xyz = v @ m[:3, :3].T + m[:3, 3]
        w = v @ m[3, :3] + m[3, 3]
        clips.append(xp.concatenate([xyz, w[:, None]], axis=-1))
        faces.append(obj.faces + vbase)
        vbase += v.shape[0]
        offsets.append(offsets[-1] + obj.faces.shape[0])
    dtype = xp.result_type(*clips)
    clip = xp.concatenate([c.astype(dtype) for c in clips], axis=0)
    return clip, xp.concatenate(faces, axis=0), tuple(offsets)


def signed_area2(x0, y0, x1, y1, x2, y2):
    """Twice the signed area of a triangle (positive when counter-clockwise, y up)."""
    return (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)


def face_setup(scene, clip, faces, xp=jnp, *, w_eps=W_EPS, area_eps=AREA_EPS,
               cull_eps=0.0):
    """Per-face corner window data, facing and validity (culling applied).

    Returns a dict: `x`, `y`, `z`, `w` (tuples of three (F,) arrays, one per corner), `area`
    (A), `front` (glFrontFace) and `valid` (w > w_eps at every corner, |A| > area_eps, finite,
    not culled). Culling is applied only where `|A| > cull_eps` (the conservative plan counts
    faces whose facing rounding could flip).
    """
    r = scene.raster
    S = r.samples
    w = clip[:, 3]
    ok = w > w_eps
    w_safe = xp.where(ok, w, 1.0)
    inv_w = 1.0 / w_safe
    x = xp.where(ok, (clip[:, 0] * inv_w + 1.0) * (0.5 * scene.width * S), 0.0)
    y = xp.where(ok, (clip[:, 1] * inv_w + 1.0) * (0.5 * scene.height * S), 0.0)
    z = xp.where(ok, (clip[:, 2] * inv_w + 1.0) * 0.5, 0.0)
    corner = [faces[:, i] for i in range(3)]
    xs = tuple(x[c] for c in corner)
    ys = tuple(y[c] for c in corner)
    zs = tuple(z[c] for c in corner)
    ws = tuple(w_safe[c] for c in corner)
    area = signed_area2(xs[0], ys[0], xs[1], ys[1], xs[2], ys[2])
    ccw = area > 0
    front = ccw if r.front_face == "ccw" else ~ccw
    valid = ok[corner[0]] & ok[corner[1]] & ok[corner[2]] & xp.isfinite(area)
    valid = valid & (xp.abs(area) > area_eps)
    sure = xp.abs(area) > cull_eps
    if r.cull == "back":
        valid = valid & (front | ~sure)
    elif r.cull == "front":
        valid = valid & (~front | ~sure)
    elif r.cull == "front_and_back":
        valid = valid & ~sure
    return dict(x=xs, y=ys, z=zs, w=ws, area=area, front=front, valid=valid)
