"""`render(scene)`: effects -> rasterise -> shade -> composite, and the pieces callers re-use.

- `rasterize(scene) -> Fragments`: visibility (see `_raster.py`); depends on geometry only.
- `shade_fragments(scene, fragments)`: lighting, compositing and the box filter on cached
  visibility (the hot path of material fitting: no visibility is recomputed).
- `lighting_terms(scene, fragments)` / `shade_terms(scene, fragments, terms)`: the same with
  the geometry and lights also held: the terms are computed once, then only materials change
  (the hot path of fitting materials alone; `_terms.py`).
- `render(scene) == shade_fragments(scene, rasterize(scene))`.
- `scene_effects(scene, free)`: the static lighting effects of each object.

Both compiled entry points are `equinox.filter_jit`-ed: the same structure with new numbers
reuses the program (trace counters "rasterize" and "shade_fragments").
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Collection

import equinox as eqx
from jaxtyping import Array, Float

from ._effects import ShadeEffects, shade_effects
from ._params import Light, LightModel, Material
from ._raster import Fragments, rasterize
from ._shading import SceneTerms, composite, scene_terms
from ._tracing import count_trace

__all__ = ["render", "shade_fragments", "scene_effects", "rasterize", "lighting_terms",
           "shade_terms"]

_MATERIAL_PATH = re.compile(r"^(?:objects\[(\d+)\]\.)?(material|back_material)\.(\w+)")
_LIGHT_PATH = re.compile(r"^(?:lights\[(\d+)\]|light)\.(\w+)")  # "light.X" is lights[0]
_LIGHT_MODEL_PATH = re.compile(r"^light_model\.(\w+)")


_MATERIAL_FIELDS, _LIGHT_FIELDS, _LIGHT_MODEL_FIELDS = (
    tuple(f.name for f in dataclasses.fields(c)) for c in (Material, Light, LightModel))
_GEOMETRY_PATH = re.compile(r"^objects\[\d+\]\.(transform|mesh)\b")


def _field(path: str, name: str, allowed: tuple[str, ...]) -> str:
    """`name` if it is one of `allowed`, else a ValueError naming the path (a misspelt free
    field was taken as no field, and its term compiled out)."""
    if name not in allowed:
        raise ValueError(f"free path {path!r}: {name!r} is not a field there; use one of "
                         + ", ".join(allowed))
    return name


def _parse_free(scene, free: Collection[str]):
    """Per object the free material fields, per light its free fields, and the light model's."""
    n_obj, n_light = len(scene.objects), len(scene.lights)
    mat_free = [set() for _ in range(n_obj)]
    light_free = [set() for _ in range(n_light)]
    lm_free = set()
    for path in free:
        if m := _MATERIAL_PATH.match(path):
            i = int(m.group(1) or 0)
            if i >= n_obj:
                raise ValueError(f"free path {path!r}: the scene has {n_obj} objects")
            mat_free[i].add(_field(path, m.group(3), _MATERIAL_FIELDS))
        elif m := _LIGHT_PATH.match(path):
            j = int(m.group(1) or 0)
            if j >= n_light:
                raise ValueError(f"free path {path!r}: the scene has {n_light} lights")
            light_free[j].add(_field(path, m.group(2), _LIGHT_FIELDS))
        elif m := _LIGHT_MODEL_PATH.match(path):
            lm_free.add(_field(path, m.group(1), _LIGHT_MODEL_FIELDS))
        elif path.startswith("objects[") and not _GEOMETRY_PATH.match(path):
            raise ValueError(f"free path {path!r} is not a parameter path; an object's are "
                             "objects[i].material.X, objects[i].back_material.X, "
                             "objects[i].transform and objects[i].mesh.vertices")
        elif not path.startswith(("objects[", "camera", "raster", "background")):
            raise ValueError(
                f"free path {path!r} is not a parameter path; use e.g. "
                "'objects[0].material.diffuse', 'lights[0].position' or 'light_model.ambient'")
    return mat_free, light_free, lm_free


def scene_effects(scene, free: Collection[str] = ()) -> tuple[ShadeEffects, ...]:
    """The static lighting effects of each object of `scene` (one `ShadeEffects` per object).

    Derived from the concrete values by `difflight.shade_effects` from the object's front and
    back materials, the scene's lights and light model. `free` names the parameters being
    fitted, as paths: "objects[0].material.diffuse", "objects[1].back_material.specular",
    "material.shininess" (the first object's), "lights[2].position", "lights[0].spot_cutoff",
    "light_model.ambient"; a free field counts as possibly non-zero.
    """
    mat_free, light_free, lm_free = _parse_free(scene, free)
    out = []
    for obj, mf in zip(scene.objects, mat_free, strict=True):
        mats = (obj.material,) if obj.back_material is None else (obj.material, obj.back_material)
        out.append(shade_effects(mats, scene.lights, scene.light_model,
                                 free_lights=[tuple(s) for s in light_free],
                                 material_free=tuple(mf), light_model_free=tuple(lm_free)))
    return tuple(out)


@eqx.filter_jit
def _shade_compiled(scene, fragments: Fragments, effects):
    count_trace("shade_fragments")
    return composite(scene, fragments, effects)


def _check_effects(scene, effects):
    effects = tuple(effects)
    if len(effects) != len(scene.objects) or not all(isinstance(e, ShadeEffects)
                                                     for e in effects):
        raise ValueError(f"effects must be a tuple of {len(scene.objects)} ShadeEffects (one per "
                         "object); build it with difflight.scene_effects(scene, free)")
    return effects


def shade_fragments(scene, fragments: Fragments, *,
                    effects: tuple[ShadeEffects, ...] | None = None) -> Float[Array, "H W 4"]:
    """Light and composite cached `fragments` of `scene` into an (H, W, 4) image.

    Per object's shading mode (flat / gouraud / phong), RGB composited over `scene.background`
    with the fragments' weights, alpha = coverage, the S x S samples averaged, row 0 at the top.
    Visibility is not recomputed: pass fragments from `rasterize` of a scene with the same
    geometry, camera and raster settings. `effects`: one `ShadeEffects` per object (default
    `scene_effects(scene)`).
    """
    _check_fragments(scene, fragments)
    effects = scene_effects(scene) if effects is None else _check_effects(scene, effects)
    return _shade_compiled(scene, fragments, effects)


@eqx.filter_jit
def _terms_compiled(scene, fragments: Fragments, effects):
    count_trace("lighting_terms")
    return scene_terms(scene, fragments, effects)


@eqx.filter_jit
def _shade_terms_compiled(scene, fragments: Fragments, terms, effects):
    count_trace("shade_terms")
    return composite(scene, fragments, effects, terms)


def _check_fragments(scene, fragments: Fragments):
    S = scene.raster.samples
    want = (scene.height * S, scene.width * S)
    if tuple(fragments.face.shape[:2]) != want or fragments.samples != S:
        raise ValueError(f"fragments are {fragments.face.shape[:2]} at {fragments.samples} "
                         f"samples but the scene needs {want} at {S}; rasterize this scene")
    if len(fragments.face_offsets) != len(scene.objects) + 1:
        raise ValueError(f"fragments have {len(fragments.face_offsets) - 1} objects, the scene "
                         f"{len(scene.objects)}; rasterize this scene")


def lighting_terms(scene, fragments: Fragments, *,
                   effects: tuple[ShadeEffects, ...] | None = None) -> SceneTerms:
    """Everything of the lighting of cached `fragments` but the materials, per object.

    GL's colour is affine in the material colours and a power in the shininess (`_terms.py`):
    these terms (ambient, diffuse and per-light specular factors at each object's shading
    points: vertices for flat and Gouraud, pixels for Phong) are all `shade_terms` needs to
    re-shade the scene with other materials. Valid while geometry, camera, lights, light model
    and raster settings stay as they are; pass the `effects` the materials will need
    (`scene_effects(scene, free=...)`: a term the start material does not use, e.g. specular
    with k_s = 0, is otherwise left out).
    """
    _check_fragments(scene, fragments)
    effects = scene_effects(scene) if effects is None else _check_effects(scene, effects)
    return _terms_compiled(scene, fragments, effects)


def shade_terms(scene, fragments: Fragments, terms: SceneTerms, *,
                effects: tuple[ShadeEffects, ...] | None = None) -> Float[Array, "H W 4"]:
    """`shade_fragments(scene, fragments)` from `lighting_terms` of a scene that differs from
    `scene` only in its materials: only the materials of `scene` are read (its geometry,
    camera and lights are those the terms hold). The materials are applied under the effects
    the terms were made with (`effects`, if given, must be those).
    """
    _check_fragments(scene, fragments)
    if not isinstance(terms, SceneTerms) or len(terms.objects) != len(scene.objects):
        n = len(terms.objects) if isinstance(terms, SceneTerms) else "no"
        raise ValueError(f"terms hold {n} object(s), the scene has {len(scene.objects)}; make "
                         "them with lighting_terms(scene, fragments)")
    if effects is not None and _check_effects(scene, effects) != terms.effects:
        raise ValueError("effects differ from those the terms were made with; make the terms "
                         "with lighting_terms(scene, fragments, effects=these effects)")
    return _shade_terms_compiled(scene, fragments, terms, terms.effects)


def render(scene, *, effects: tuple[ShadeEffects, ...] | None = None) -> Float[Array, "H W 4"]:
    """Render `scene` to an (H, W, 4) RGBA image, row 0 at the top.

    `== shade_fragments(scene, rasterize(scene), effects=effects)`.
    """
    return shade_fragments(scene, rasterize(scene), effects=effects)
