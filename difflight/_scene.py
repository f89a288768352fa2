"""Scene, Object and RasterSettings: everything `render` needs, as one pytree.

Numbers (vertices, matrices, materials, lights, sigma, gamma, background) are traced leaves;
structure (image size, shading modes, culling, raster mode, supersampling, candidates per pixel,
light spaces) is static, so it decides the compiled program.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._camera import Camera
from ._mesh import Mesh
from ._params import Light, LightModel, Material, _as_float, _check, _check_finite


def _as_int(v):
    """A NumPy integer (e.g. `np.int64(2)` from an array's shape or a loop) as a Python int,
    for the static sizes; anything else as it is, for the checks to judge."""
    if isinstance(v, np.integer) or (isinstance(v, np.ndarray) and v.ndim == 0
                                     and np.issubdtype(v.dtype, np.integer)):
        return int(v)
    return v

__all__ = ["Object", "RasterSettings", "Scene"]

Shading = Literal["flat", "gouraud", "phong"]
_SHADINGS = ("flat", "gouraud", "phong")
_CULLS = ("none", "back", "front", "front_and_back")


def _mat4(x):
    a = _as_float(x)
    if a.shape != (4, 4):
        raise ValueError(f"a transform must be a 4x4 matrix, got shape {a.shape}")
    return a


def _one_of(cls: str, field: str, value, allowed) -> None:
    if value not in allowed:
        raise ValueError(f"{cls}.{field} = {value!r} is not valid; use one of "
                         + ", ".join(repr(a) for a in allowed))


class Object(eqx.Module):
    """One mesh in the scene with its model matrix, material(s) and shading mode.

    - `transform`: the model matrix (object to world), default identity.
    - `material`: the front material; `back_material`: used for back faces when the light model
      is two-sided (default: the front material).
    - `shading`: "flat" (glShadeModel(GL_FLAT): the last vertex's colour fills the triangle),
      "gouraud" (GL_SMOOTH: vertex colours interpolated) or "phong" (per-pixel lighting of the
      interpolated eye-space position and normal).
    """

    mesh: Mesh
    transform: Float[Array, "4 4"] = eqx.field(default_factory=lambda: jnp.eye(4), converter=_mat4)
    material: Material = eqx.field(default_factory=Material)
    back_material: Material | None = None
    shading: Shading = eqx.field(default="gouraud", static=True)

    def __check_init__(self):
        _one_of("Object", "shading", self.shading, _SHADINGS)
        if not isinstance(self.mesh, Mesh):
            raise ValueError(f"Object.mesh must be a difflight.Mesh, got "
                             f"{type(self.mesh).__name__}; build one with difflight.Mesh or a "
                             "primitive (difflight.torus(), ...)")
        for f in ("material", "back_material"):
            v = getattr(self, f)
            if v is not None and not isinstance(v, Material):
                raise ValueError(f"Object.{f} must be a difflight.Material, got "
                                 f"{type(v).__name__}")


_RASTER_MAX = {"samples": 16, "candidates": 256, "tile": 256}


class RasterSettings(eqx.Module):
    """How triangles become pixels.

    - `mode`: "soft" (SoftRas-style coverage `sigmoid(+-d^2 / sigma)` and a softmax over depth
      with temperature `gamma`) or "hard" (GL's rules: pixel centres, GL_LESS, the sigma -> 0
      limit).
    - `sigma`: the soft edge width, in *output pixels squared* (`d` is the distance from a pixel
      centre to the triangle in output pixels); about 0.5 to 2 gives silhouette gradients over
      a pixel or two, 1e-4 is practically hard. `gamma`: the depth temperature, in units of
      the normalised inverse depth `1 - z_window` (0 at the far plane, 1 at the near one).
    - `samples`: n for n x n supersampling per pixel (at most 16).
    - `cull`: glCullFace mode, or "none" (GL_CULL_FACE disabled, GL's default).
    - `front_face`: glFrontFace, "ccw" (GL's default) or "cw".
    - `candidates`: K, the triangles kept per pixel (at most 256): soft mode keeps those of
      largest estimated weight (coverage and depth), hard mode the nearest covering one.
    - `tile`: the side, in (supersampled) pixels, of the screen tiles faces are binned into
      (8 was fastest on XLA:CPU for torus-256, see benchmarks/bench_render.py); at most 256,
      and no more than the raster's longer side is used.
    - `faces_per_tile`, `tile_pairs`: static binning capacities (faces kept per tile, (tile,
      face) pairs). None (default): exact from the concrete geometry, or a fallback inside a
      user's `jit`; see `difflight.raster_plan`.
    - `plan`, `slots`: only read inside a user's `jit` (traced geometry): the whole binning
      plan (a `difflight.RasterPlan`: capacities and scan phases) and the number of candidate
      slots to interpolate, as `difflight.plan_for_jit(scene)` takes them from the concrete
      scene. Without them `jit` uses the fallback (one scan phase, every slot), which is
      correct but does more work. Geometry that outgrows them raises at run time.
    """

    mode: Literal["soft", "hard"] = eqx.field(default="soft", static=True)
    sigma: Float[Array, ""] = eqx.field(default=1e-4, converter=_as_float)
    gamma: Float[Array, ""] = eqx.field(default=1e-4, converter=_as_float)
    samples: int = eqx.field(default=1, static=True, converter=_as_int)
    cull: str = eqx.field(default="none", static=True)
    front_face: str = eqx.field(default="ccw", static=True)
    candidates: int = eqx.field(default=8, static=True, converter=_as_int)
    tile: int = eqx.field(default=8, static=True, converter=_as_int)
    faces_per_tile: int | None = eqx.field(default=None, static=True, converter=_as_int)
    tile_pairs: int | None = eqx.field(default=None, static=True, converter=_as_int)
    plan: Any = eqx.field(default=None, static=True)
    slots: int | None = eqx.field(default=None, static=True, converter=_as_int)

    def __check_init__(self):
        _one_of("RasterSettings", "mode", self.mode, ("soft", "hard"))
        _one_of("RasterSettings", "cull", self.cull, _CULLS)
        _one_of("RasterSettings", "front_face", self.front_face, ("ccw", "cw"))
        _check("RasterSettings", "sigma", self.sigma, 0.0, float("inf"))
        _check("RasterSettings", "gamma", self.gamma, 0.0, float("inf"))
        for f in ("samples", "candidates", "tile"):
            v = getattr(self, f)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"RasterSettings.{f} = {v!r} must be a positive integer")
            if v > _RASTER_MAX[f]:
                # (a huge value was an out-of-memory error deep in the binning or the scan)
                raise ValueError(f"RasterSettings.{f} = {v!r} is too large; give at most "
                                 f"{_RASTER_MAX[f]}")
        for f in ("faces_per_tile", "tile_pairs", "slots"):
            v = getattr(self, f)
            if v is not None and (not isinstance(v, int) or v < 1):
                raise ValueError(f"RasterSettings.{f} = {v!r} must be None or a positive integer")
        if self.plan is not None and not all(
                hasattr(self.plan, a) for a in ("faces_per_tile", "pairs", "phases")):
            raise ValueError(f"RasterSettings.plan = {self.plan!r} must be None or a "
                             "difflight.RasterPlan (from difflight.plan_for_jit or raster_plan)")


def _lights(x):
    if isinstance(x, Light):     # (a single Light was iterated as its fields)
        raise ValueError("Scene.lights must be a list of Lights; give [light]")
    return tuple(x)


class Scene(eqx.Module):
    """A camera, lights, objects and raster settings: the input of `render`.

    - `lights`: in world space by default (moved by the view as glLightfv after loading the
      view matrix); `light_space[i] == "eye"` keeps light i in eye space.
    - `background`: RGBA behind the objects (glClearColor).
    """

    objects: tuple[Object, ...] = eqx.field(converter=tuple)
    lights: tuple[Light, ...] = eqx.field(converter=_lights)
    camera: Camera
    light_model: LightModel = eqx.field(default_factory=LightModel)
    width: int = eqx.field(default=256, static=True, converter=_as_int)
    height: int = eqx.field(default=256, static=True, converter=_as_int)
    background: Float[Array, 4] = eqx.field(default=(0.0, 0.0, 0.0, 0.0), converter=_as_float)
    raster: RasterSettings = eqx.field(default_factory=RasterSettings)
    light_space: tuple[str, ...] | None = eqx.field(default=None, static=True)

    def __post_init__(self):
        _lights(self.lights)
        if self.light_space is None:
            object.__setattr__(self, "light_space", ("world",) * len(self.lights))
        else:
            object.__setattr__(self, "light_space", tuple(self.light_space))

    def __check_init__(self):
        if len(self.light_space) != len(self.lights):
            raise ValueError(f"Scene.light_space has {len(self.light_space)} entries for "
                             f"{len(self.lights)} lights; give one 'world' or 'eye' per light "
                             "(dataclasses.replace keeps the old ones: pass light_space=None "
                             "with new lights)")
        for s in self.light_space:
            _one_of("Scene", "light_space", s, ("world", "eye"))
        _check_finite("Scene", "background", self.background)
        if jnp.shape(self.background) != (4,):
            raise ValueError(f"Scene.background has shape {jnp.shape(self.background)}; give "
                             "RGBA, 4 numbers (glClearColor)")
        for f in ("width", "height"):
            v = getattr(self, f)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"Scene.{f} = {v!r} must be a positive integer")
        if not self.objects:
            raise ValueError("Scene.objects is empty; add at least one Object")
        for i, o in enumerate(self.objects):     # static shapes: also checked under a trace
            mesh = o.mesh
            if mesh.faces.shape[0] == 0:
                raise ValueError(f"Scene.objects[{i}].mesh has no faces (triangles); give it at "
                                 "least one face or leave the object out")
            if mesh.vertices.shape[0] == 0:
                raise ValueError(f"Scene.objects[{i}].mesh has faces but no vertices")


def make_scene(objects: Sequence[Object], lights: Sequence[Light], camera: Camera,
               **kwargs) -> Scene:
    """`Scene(...)` with sequences accepted for objects and lights."""
    return Scene(objects=tuple(objects), lights=tuple(lights), camera=camera, **kwargs)
