"""The whole scene's structure in one static, hashable value: what `render` will simulate.

`scene_structure(scene, free)` gathers, outside any compiled function and from concrete values,
every choice that decides the shape of the programs `rasterize` and `shade_fragments` compile:

- per object: its shading mode and so *where* the lighting equation runs (flat: one lit vertex
  per face, glShadeModel(GL_FLAT); Gouraud: every vertex, GL_SMOOTH; Phong: every fragment),
  and its lighting `ShadeEffects` (light kinds, attenuation, spot, which terms exist; see
  `difflight.scene_effects`);
- the rasteriser: soft or hard, glCullFace / glFrontFace, n x n supersampling, the candidates
  kept per pixel (1 in hard mode), the image size;
- for fitting: whether visibility is fixed (no free geometry, transform, camera or raster
  parameter), so the scene is rasterised once and only re-shaded (`fitting.fit`'s fast path).

Two scenes with equal `SceneEffects` (and equal array shapes and dtypes) run the same compiled
programs; a change of numbers never changes it, a change of structure does. Where a deciding
value is traced (inside a user's `jit` or `grad`) the lighting is the general form.
`SceneEffects.shading` is what `render(scene, effects=...)` and `shade_fragments` take.
The rasteriser's binning capacities (`difflight.raster_plan`) are derived from the concrete
geometry as well; they are part of the rasterise program but not an effect, so not listed here.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Collection

from ._effects import ShadeEffects, general_effects
from ._render import scene_effects

__all__ = ["ObjectEffects", "SceneEffects", "scene_structure", "general_scene_effects",
           "visibility_fixed"]

LIT_AT = {"flat": "face", "gouraud": "vertex", "phong": "fragment"}

# Free paths that change only colours, never which triangle a pixel sees.
_SHADING_ONLY = re.compile(
    r"^(?:(?:objects\[\d+\]\.)?(?:material|back_material)\b|lights?\b|light_model\b|background\b)")


@dataclasses.dataclass(frozen=True)
class ObjectEffects:
    """One object's structure: shading mode and lighting effects.

    - `shading`: "flat", "gouraud" or "phong"; `lit_at` ("face", "vertex", "fragment") is where
      the lighting equation is evaluated, i.e. how many times per frame it runs.
    - `lighting`: the object's `ShadeEffects`.
    """

    shading: str
    lighting: ShadeEffects

    @property
    def lit_at(self) -> str:
        return LIT_AT[self.shading]


@dataclasses.dataclass(frozen=True)
class SceneEffects:
    """Every structural choice of a scene's render (all static, hashable).

    - `objects`: one `ObjectEffects` per object, in order.
    - `mode` ("soft" | "hard"), `cull`, `front_face`, `samples` (n of n x n supersampling),
      `candidates` (K kept per sample: `RasterSettings.candidates` in soft mode, 1 in hard),
      `width`, `height`: the rasteriser's.
    - `visibility_fixed`: no free parameter moves geometry or camera: rasterise once, re-shade.
    """

    objects: tuple[ObjectEffects, ...]
    mode: str
    cull: str
    front_face: str
    samples: int
    candidates: int
    width: int
    height: int
    visibility_fixed: bool = True

    @property
    def shading(self) -> tuple[ShadeEffects, ...]:
        """The per-object `ShadeEffects`, as `render(scene, effects=...)` takes them."""
        return tuple(o.lighting for o in self.objects)

    def general(self) -> SceneEffects:
        """The same scene with every lighting effect on (the reference program)."""
        objs = tuple(dataclasses.replace(o, lighting=o.lighting.general()) for o in self.objects)
        return dataclasses.replace(self, objects=objs)

    def describe(self) -> str:
        """A multi-line human summary (reports, benchmark tables)."""
        head = (f"{self.width}x{self.height} {self.mode}, cull {self.cull} ({self.front_face}), "
                f"{self.samples}x{self.samples} samples, K={self.candidates}, visibility "
                + ("fixed (rasterise once)" if self.visibility_fixed else "free (re-rasterise)"))
        rows = [f"  object {i}: {o.shading} (lit per {o.lit_at}): {o.lighting.describe()}"
                for i, o in enumerate(self.objects)]
        return "\n".join([head, *rows])


def visibility_fixed(free: Collection[str]) -> bool:
    """True when every free path is a material, light, light-model or background field."""
    return all(_SHADING_ONLY.match(p) for p in free)


def scene_structure(scene, free: Collection[str] = ()) -> SceneEffects:
    """The `SceneEffects` of `scene` with the parameters at the paths `free` being fitted.

    Decided from the concrete values outside any compiled function; a free or traced value
    keeps its term (see `difflight.scene_effects` for the lighting part and the paths).
    """
    free = tuple(free)
    lighting = scene_effects(scene, free=free)
    r = scene.raster
    objs = tuple(ObjectEffects(shading=o.shading, lighting=e)
                 for o, e in zip(scene.objects, lighting, strict=True))
    k = 1 if r.mode == "hard" else r.candidates  # hard mode keeps only the visible face
    return SceneEffects(objects=objs, mode=r.mode, cull=r.cull, front_face=r.front_face,
                        samples=r.samples, candidates=k, width=scene.width, height=scene.height,
                        visibility_fixed=visibility_fixed(free))


def general_scene_effects(scene) -> tuple[ShadeEffects, ...]:
    """Per object, every lighting effect on: `render(scene, effects=general_scene_effects(
    scene))` is the general program that every specialised one must equal."""
    return tuple(general_effects(len(scene.lights), scene.light_model) for _ in scene.objects)
