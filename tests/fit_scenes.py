"""Known scenes for the fitting tests, and a tiny analytic forward model (a `fitting.Backend`).

- `sphere_scene(...)`: a UV sphere (radius 1, 24 x 12) at the origin seen from (0, -3, 2.5),
  one point light at (2, -2, 3), small images (32 x 32 by default), hard or soft raster.
- `PLASTIC`, `METAL`, `MATTE`, `WRONG`: materials (targets and a clearly wrong start).
- `points_backend()`: the GL equation (`difflight.shade`) on the eye-space points and normals
  of an orthographically seen sphere (no rasteriser), exposing the `Backend` contract. It is
  cheap to compile, so the solver-machinery tests use it; the image tests use difflight.render.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

import difflight as dl
import fitting

MESH = dl.uv_sphere(1.0, 24, 12)
EYE = (0.0, -3.0, 2.5)
LIGHT_AT = (2.0, -2.0, 3.0)

PLASTIC = dl.Material(ambient=(0.15, 0.05, 0.05, 1), diffuse=(0.7, 0.2, 0.15, 1),
                      specular=(0.6, 0.6, 0.6, 1), shininess=20.0)
METAL = dl.Material(ambient=(0.05, 0.05, 0.05, 1), diffuse=(0.15, 0.12, 0.1, 1),
                    specular=(0.95, 0.85, 0.6, 1), shininess=100.0)
MATTE = dl.Material(ambient=(0.1, 0.1, 0.15, 1), diffuse=(0.3, 0.6, 0.4, 1),
                    specular=(0.0, 0.0, 0.0, 1), shininess=20.0)
WRONG = dl.Material(ambient=(0.5, 0.5, 0.5, 1), diffuse=(0.3, 0.5, 0.8, 1),
                    specular=(0.1, 0.2, 0.1, 1), shininess=60.0)
WRONG_FOR_METAL = dl.Material(ambient=(0.4, 0.4, 0.4, 1), diffuse=(0.5, 0.5, 0.5, 1),
                              specular=(0.4, 0.4, 0.4, 1), shininess=30.0)


def white_point(position=LIGHT_AT, **kw) -> dl.Light:
    kw = {"diffuse": (1, 1, 1, 1), "specular": (1, 1, 1, 1), **kw}
    return dl.Light.point(position, **kw)


def sphere_scene(material=PLASTIC, lights=None, *, shading="phong", mode="hard", n=32,
                 sigma=1e-4, gamma=1e-4, **kw) -> dl.Scene:
    """`mode="soft"`: practically hard edges by default (sigma 1e-4 px^2); pass sigma ~0.5-2
    and gamma ~1e-2 for SoftRas-like blur over a pixel or two and blended depth."""
    lights = [white_point()] if lights is None else lights
    raster = (dl.RasterSettings(mode="hard") if mode == "hard"
              else dl.RasterSettings(mode="soft", sigma=sigma, gamma=gamma))
    return dl.Scene(objects=[dl.Object(mesh=MESH, material=material, shading=shading)],
                    lights=lights, camera=dl.Camera.look_at(EYE), width=n, height=n,
                    raster=raster, **kw)


def with_material(scene, material):
    return eqx.tree_at(lambda s: s.objects[0].material, scene, material)


def material_rel_error(result, truth: dl.Material) -> np.ndarray:
    """Relative error of the 10 material numbers (ambient, diffuse, specular RGB, shininess)."""
    v = result.values
    out = []
    for f in ("ambient", "diffuse", "specular"):
        want = np.asarray(getattr(truth, f))[:3]
        out.append(np.abs(v[f"objects[0].material.{f}"] - want) / want)
    s = float(truth.shininess)
    out.append(np.abs(v["objects[0].material.shininess"] - s) / s)
    return np.concatenate([np.ravel(o) for o in out])


# --- an analytic forward model with the Backend contract -----------------------------------

class PointFragments(eqx.Module):
    points: jnp.ndarray
    normals: jnp.ndarray
    coverage: jnp.ndarray


def _rasterize(scene) -> PointFragments:
    """An orthographic view of the unit sphere at the world origin, in eye space."""
    H, W = scene.height, scene.width
    c = (scene.camera.view @ jnp.asarray([0.0, 0.0, 0.0, 1.0]))[:3]
    v, u = jnp.meshgrid(jnp.linspace(1.2, -1.2, H), jnp.linspace(-1.2, 1.2, W), indexing="ij")
    rr = u * u + v * v
    inside = rr < 1.0
    z = jnp.sqrt(jnp.where(inside, 1.0 - rr, 1.0))
    n = jnp.stack([u, v, z], axis=-1)
    return PointFragments(points=c + n, normals=n, coverage=inside.astype(n.dtype))


def _shade_fragments(scene, frags, *, effects=None):
    effects = _scene_effects(scene) if effects is None else effects
    lights = dl.transform_lights(scene.lights, scene.camera.view, scene.light_space)
    obj = scene.objects[0]
    rgba = dl.shade(effects[0], frags.points, frags.normals, obj.material, lights,
                    scene.light_model)
    cov = frags.coverage[..., None]
    rgb = cov * rgba[..., :3] + (1 - cov) * scene.background[:3]
    return jnp.concatenate([rgb, frags.coverage[..., None]], axis=-1)


def _render(scene, *, effects=None):
    return _shade_fragments(scene, _rasterize(scene), effects=effects)


def _scene_effects(scene, free=()):
    mat_free = {p.split(".")[-1] for p in free if ".material." in p}
    light_free = [set() for _ in scene.lights]
    lm_free = {p.split(".")[-1] for p in free if p.startswith("light_model.")}
    for p in free:
        if p.startswith("lights["):
            light_free[int(p[7:p.index("]")])].add(p.split(".")[-1])
    lights = dl.transform_lights(scene.lights, scene.camera.view, scene.light_space)
    return (dl.shade_effects(scene.objects[0].material, lights, scene.light_model,
                             free_lights=[tuple(s) for s in light_free],
                             material_free=tuple(mat_free), light_model_free=tuple(lm_free)),)


_POINTS = fitting.Backend(rasterize=_rasterize, shade_fragments=_shade_fragments,
                          render=_render, scene_effects=_scene_effects)


def points_backend() -> fitting.Backend:
    return _POINTS
