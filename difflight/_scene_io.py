"""Scene files (JSON): `load_scene`, `save_scene`, and the views list of `fit-material`.

**The format** (every key optional; the defaults are GL's, or the Python classes' where GL has
none; unknown keys are errors that suggest the closest valid key):

```
{ "width": 256, "height": 256, "background": [r, g, b, a],
  "camera": {"view": 4x4 | {"eye": [x,y,z], "target": [x,y,z], "up": [x,y,z]},
             "projection": 4x4 | {"perspective": {"fovy", "near", "far"}}
                               | {"ortho": {"left", "right", "bottom", "top", "near", "far"}}},
  "light_model": {"ambient": [..4], "local_viewer": false, "two_side": false,
                  "specular": "blinn-phong" | "phong"},
  "lights": [{"position": [x,y,z,w], "ambient", "diffuse", "specular", "spot_direction",
              "spot_exponent", "spot_cutoff", "constant_attenuation", "linear_attenuation",
              "quadratic_attenuation", "space": "world" | "eye"}],
  "objects": [{"mesh": "file.obj" | {"primitive": "torus", ...} | {"vertices", "faces", "normals"},
               "transform": 4x4, "material": {"ambient", "diffuse", "specular", "emission",
               "shininess"}, "back_material": {..}, "shading": "flat" | "gouraud" | "phong"}],
  "raster": {"mode": "soft" | "hard", "sigma", "gamma", "samples", "cull", "front_face",
             "candidates", "tile"},
  "views": [{"camera": {..}, "lights": [{..}, ..]}] }
```

- 4x4 matrices are lists of 4 rows in math order: `clip = projection . view . transform . v`.
  `camera.view` defaults to the identity (GL's), which `{"eye"}` reproduces with its defaults
  eye (0, 0, 0), target (0, 0, -1), up (0, 1, 0). `camera.projection` defaults to the identity;
  `perspective` is gluPerspective with aspect = width / height (defaults fovy 45, near 0.1,
  far 100); `ortho` is glOrtho (defaults -1, 1, -1, 1, -1, 1).
- Lights have GL's defaults *by index*: `lights[0]` those of GL_LIGHT0 (white diffuse and
  specular), every other light those of GL_LIGHT1..7 (black diffuse and specular); all have
  position (0, 0, 1, 0), ambient (0, 0, 0, 1), cutoff 180. No `lights` key: no light enabled.
  `"space": "world"` (default) moves the light by the view matrix, as glLightfv after loading
  the view; `"eye"` takes it as given in eye coordinates.
- Mesh paths are relative to the scene file; `{"primitive": name, ...}` names one of
  `difflight.PRIMITIVES` with its keyword parameters; `{"vertices", "faces", "normals"}` is an
  inline mesh (what `save_scene` writes for a mesh built in Python). `mesh` is the one key an
  object must have.
- `views` (used by `fit-material`, ignored by `load_scene`): each view is the scene with its
  `camera` keys replaced by the view's, and/or each light's keys replaced by the keys of the
  view's light with the same index (a view's `lights` list has one entry per light; `{}` keeps a
  light as it is). Free parameters are shared by all views.

`save_scene` writes every value with the shortest text that reads back to the same float, so
`load_scene(save_scene(s))` equals `s` exactly; meshes loaded from a file or a primitive are
written back as that reference (paths made relative to the new file's folder). With
`like=document`, keys whose value did not change keep the document's text (a camera given as
eye/target stays so) and keys the document left out stay out when they hold the default.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import inspect
import json
import os
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._camera import Camera, look_at, ortho, perspective
from ._errors import UserError, from_value_error
from ._json_io import (
    Ctx,
    atomic_write_text,
    dumps_json,
    expect_bool,
    expect_enum,
    expect_int,
    expect_list,
    expect_matrix,
    expect_number,
    expect_object,
    expect_vector,
    read_json,
)
from ._mesh import Mesh, validate_mesh
from ._params import Light, LightModel, Material, _as_float
from ._primitives import PRIMITIVES
from ._scene import Object, RasterSettings, Scene

__all__ = ["load_scene", "save_scene", "load_views", "read_scene_file", "scene_from_doc",
           "scene_to_doc", "SceneFile", "SCENE_KEYS"]

SCENE_KEYS = ("width", "height", "background", "camera", "light_model", "lights", "objects",
              "raster", "views")
CAMERA_KEYS = ("view", "projection")
LOOK_AT_KEYS = ("eye", "target", "up")
LOOK_AT_DEFAULTS = {"eye": [0.0, 0.0, 0.0], "target": [0.0, 0.0, -1.0], "up": [0.0, 1.0, 0.0]}
PERSPECTIVE_DEFAULTS = {"fovy": 45.0, "near": 0.1, "far": 100.0}
ORTHO_DEFAULTS = {"left": -1.0, "right": 1.0, "bottom": -1.0, "top": 1.0, "near": -1.0,
                  "far": 1.0}
LIGHT_MODEL_KEYS = ("ambient", "local_viewer", "two_side", "specular")
LIGHT_VECTORS = {"position": 4, "ambient": 4, "diffuse": 4, "specular": 4, "spot_direction": 3}
LIGHT_SCALARS = ("spot_exponent", "spot_cutoff", "constant_attenuation", "linear_attenuation",
                 "quadratic_attenuation")
LIGHT_KEYS = (*LIGHT_VECTORS, *LIGHT_SCALARS, "space")
MATERIAL_KEYS = ("ambient", "diffuse", "specular", "emission", "shininess")
OBJECT_KEYS = ("mesh", "transform", "material", "back_material", "shading")
INLINE_MESH_KEYS = ("vertices", "faces", "normals")
RASTER_KEYS = ("mode", "sigma", "gamma", "samples", "cull", "front_face", "candidates", "tile")
VIEW_KEYS = ("camera", "lights")
_MAX_SIZE = 16384

# One compiled program each instead of a dozen eagerly dispatched (and compiled) primitives.
_look_at = jax.jit(look_at)
_perspective = jax.jit(perspective)
_ortho = jax.jit(ortho)


def _strong(tree):
    """Every array leaf strongly typed. Python-number defaults make weak-typed leaves, and a
    fitted scene (strong leaves) would then not share the compiled renderer with its start."""
    return jax.tree_util.tree_map(
        lambda x: jnp.asarray(x, dtype=x.dtype) if getattr(x, "weak_type", False) else x, tree)


# --- the mesh source registry --------------------------------------------------------------
# Meshes carry no file name (a static field would split compiled programs by name). Instead
# `load_scene` remembers, by content, where each mesh came from, so `save_scene` can write the
# same reference back. A mesh with new content (edited in Python) is written inline.

_SOURCES: dict[str, tuple[str, str]] = {}


def _fingerprint(mesh: Mesh) -> str:
    h = hashlib.sha1()
    for a in (mesh.vertices, mesh.faces, mesh.normals):
        if a is None:
            h.update(b"none")
            continue
        a = np.asarray(a)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _remember(mesh: Mesh, kind: str, value: str) -> None:
    _SOURCES[_fingerprint(mesh)] = (kind, value)


# --- reading -------------------------------------------------------------------------------

@dataclasses.dataclass
class SceneFile:
    """A scene file as read: its path, the parsed document, the scene, one scene per view
    (`[scene]` when the file has no `views`), and every file it read (scene and meshes)."""

    path: str
    doc: dict
    scene: Scene
    views: list[Scene]
    inputs: list[str]


def load_scene(path: str | os.PathLike) -> Scene:
    """The `Scene` described by the JSON file at `path` (its `views`, if any, are ignored).

    Raises `UserError` (one line: file, key, fix) for any problem with the file.
    """
    return read_scene_file(path).scene


def load_views(path: str | os.PathLike) -> list[Scene]:
    """One `Scene` per entry of the file's `views` list, or `[scene]` when it has none."""
    return read_scene_file(path).views


def read_scene_file(path: str | os.PathLike, overrides: Mapping[str, Any] | None = None
                    ) -> SceneFile:
    """Read, check and build a scene file; `overrides` replace top-level keys (or, for
    `raster` and `camera`, single keys inside them) before the scene is built."""
    path = os.fspath(path)
    doc = read_json(path)
    if not isinstance(doc, dict):
        raise UserError("a scene file must hold a JSON object ({...}) at the top level",
                        file=path)
    if overrides:
        doc = copy.deepcopy(doc)
        for k, v in overrides.items():
            if isinstance(v, dict) and isinstance(doc.get(k), dict):
                doc[k] = {**doc[k], **v}
            else:
                doc[k] = v
    builder = _Builder(path)
    scene = builder.scene(doc)
    views = builder.views(doc, scene)
    return SceneFile(path, doc, scene, views, [os.path.abspath(path), *builder.mesh_files])


def scene_from_doc(doc: Mapping[str, Any], *, file: str | None = None,
                   base_dir: str = ".") -> Scene:
    """The `Scene` of an already parsed scene document (mesh paths relative to `base_dir`)."""
    return _Builder(file, base_dir).scene(doc)


class _Builder:
    def __init__(self, file: str | None, base_dir: str | None = None):
        self.file = file
        self.base_dir = base_dir if base_dir is not None else (
            os.path.dirname(os.path.abspath(file)) if file else ".")
        self.meshes: dict[str, Mesh] = {}
        self.mesh_files: list[str] = []

    # top level
    def scene(self, doc: Mapping[str, Any]) -> Scene:
        root = Ctx(self.file)
        expect_object(doc, root, SCENE_KEYS, "a scene")
        width = expect_int(doc.get("width", 256), root.at("width"), 1)
        height = expect_int(doc.get("height", 256), root.at("height"), 1)
        for k, v in (("width", width), ("height", height)):
            if v > _MAX_SIZE:
                raise root.at(k).error(f"{v} is too large", f"give at most {_MAX_SIZE}")
        kwargs: dict[str, Any] = {"width": width, "height": height}
        if "background" in doc:
            kwargs["background"] = expect_vector(doc["background"], root.at("background"), 4,
                                                 "numbers (RGBA)")
        kwargs["camera"] = self.camera(doc.get("camera", {}), root.at("camera"), width / height)
        if "light_model" in doc:
            kwargs["light_model"] = self.light_model(doc["light_model"], root.at("light_model"))
        lights, spaces = [], []
        lctx = root.at("lights")
        for i, d in enumerate(expect_list(doc.get("lights", []), lctx, "lights")):
            kw, space = light_kwargs(d, lctx.at(i))
            lights.append(make_light(i, kw, lctx.at(i)))
            spaces.append(space)
        kwargs["lights"] = lights
        kwargs["light_space"] = tuple(spaces)
        octx = root.at("objects")
        objs = expect_list(doc.get("objects", []), octx, "objects")
        if not objs:
            raise octx.error("the scene has no objects",
                             'add one, e.g. "objects": [{"mesh": {"primitive": "sphere"}}]')
        kwargs["objects"] = [self.object(d, octx.at(i)) for i, d in enumerate(objs)]
        if "raster" in doc:
            kwargs["raster"] = self.raster(doc["raster"], root.at("raster"))
        try:
            return _strong(Scene(**kwargs))
        except ValueError as e:
            raise from_value_error(e, file=self.file, key=None) from None

    def views(self, doc: Mapping[str, Any], scene: Scene) -> list[Scene]:
        if "views" not in doc:
            return [scene]
        vctx = Ctx(self.file).at("views")
        views = expect_list(doc["views"], vctx, "views")
        if not views:
            raise vctx.error("the views list is empty", "list at least one view, or remove it")
        base_lights = [light_kwargs(d, Ctx(self.file).at("lights").at(i))[0]
                       for i, d in enumerate(doc.get("lights", []))]
        out = []
        for k, v in enumerate(views):
            ctx = vctx.at(k)
            expect_object(v, ctx, VIEW_KEYS, "a view")
            cam = scene.camera
            if "camera" in v:
                parts = camera_parts(v["camera"], ctx.at("camera"), scene.width / scene.height)
                base = camera_parts(doc.get("camera", {}), Ctx(self.file).at("camera"),
                                    scene.width / scene.height)
                cam = Camera(view=parts.get("view", base.get("view", jnp.eye(4))),
                             projection=parts.get("projection",
                                                  base.get("projection", jnp.eye(4))))
            lights, spaces = list(scene.lights), list(scene.light_space)
            if "lights" in v:
                lctx = ctx.at("lights")
                vl = expect_list(v["lights"], lctx, "lights")
                if len(vl) != len(lights):
                    raise lctx.error(f"has {len(vl)} lights but the scene has {len(lights)}",
                                     "give one entry per light of the scene ({} keeps one)")
                for i, d in enumerate(vl):
                    kw, space = light_kwargs(d, lctx.at(i), space_default=None)
                    lights[i] = make_light(i, {**base_lights[i], **kw}, lctx.at(i))
                    if space is not None:
                        spaces[i] = space
            out.append(_strong(Scene(objects=scene.objects, lights=lights, camera=cam,
                                     light_model=scene.light_model, width=scene.width,
                                     height=scene.height, background=scene.background,
                                     raster=scene.raster, light_space=tuple(spaces))))
        return out

    # camera
    def camera(self, d: Any, ctx: Ctx, aspect: float) -> Camera:
        parts = camera_parts(d, ctx, aspect)
        return Camera(view=parts.get("view", jnp.eye(4)),
                      projection=parts.get("projection", jnp.eye(4)))

    def light_model(self, d: Any, ctx: Ctx) -> LightModel:
        expect_object(d, ctx, LIGHT_MODEL_KEYS, "a light model")
        kw: dict[str, Any] = {}
        if "ambient" in d:
            kw["ambient"] = expect_vector(d["ambient"], ctx.at("ambient"), 4, "numbers (RGBA)")
        for k in ("local_viewer", "two_side"):
            if k in d:
                kw[k] = expect_bool(d[k], ctx.at(k))
        if "specular" in d:
            kw["specular"] = expect_enum(d["specular"], ctx.at("specular"),
                                         ("blinn-phong", "phong"))
        try:
            return LightModel(**kw)
        except ValueError as e:
            raise from_value_error(e, file=ctx.file, key=ctx.key) from None

    def raster(self, d: Any, ctx: Ctx) -> RasterSettings:
        expect_object(d, ctx, RASTER_KEYS, "raster settings")
        kw: dict[str, Any] = {}
        enums = {"mode": ("soft", "hard"), "cull": ("none", "back", "front", "front_and_back"),
                 "front_face": ("ccw", "cw")}
        for k, opts in enums.items():
            if k in d:
                kw[k] = expect_enum(d[k], ctx.at(k), opts)
        for k in ("sigma", "gamma"):
            if k in d:
                kw[k] = expect_number(d[k], ctx.at(k), 0.0)
        for k in ("samples", "candidates", "tile"):
            if k in d:
                kw[k] = expect_int(d[k], ctx.at(k), 1)
        try:
            return RasterSettings(**kw)
        except ValueError as e:
            raise from_value_error(e, file=ctx.file, key=ctx.key) from None

    # objects
    def object(self, d: Any, ctx: Ctx) -> Object:
        expect_object(d, ctx, OBJECT_KEYS, "an object")
        if "mesh" not in d:
            raise ctx.error("has no 'mesh'", 'give "mesh": "file.obj" or '
                            '{"primitive": "sphere"}')
        kw: dict[str, Any] = {"mesh": self.mesh(d["mesh"], ctx.at("mesh"))}
        if "transform" in d:
            kw["transform"] = invertible(expect_matrix(d["transform"], ctx.at("transform")),
                                         ctx.at("transform"))
        if "material" in d:
            kw["material"] = material(d["material"], ctx.at("material"))
        if d.get("back_material") is not None:
            kw["back_material"] = material(d["back_material"], ctx.at("back_material"))
        if "shading" in d:
            kw["shading"] = expect_enum(d["shading"], ctx.at("shading"),
                                        ("flat", "gouraud", "phong"))
        try:
            return Object(**kw)
        except ValueError as e:
            raise from_value_error(e, file=ctx.file, key=ctx.key) from None

    def mesh(self, d: Any, ctx: Ctx) -> Mesh:
        if isinstance(d, str):
            return self.mesh_file(d, ctx)
        if isinstance(d, dict) and "primitive" in d:
            key = json.dumps(d)
            if key not in self.meshes:
                self.meshes[key] = primitive_mesh(d, ctx)
                _remember(self.meshes[key], "primitive", key)
            return self.meshes[key]
        if isinstance(d, dict):
            return inline_mesh(d, ctx)
        raise ctx.error("expected a mesh file path, {\"primitive\": ...} or an inline mesh "
                        "{\"vertices\", \"faces\"}", None)

    def mesh_file(self, rel: str, ctx: Ctx) -> Mesh:
        path = os.path.normpath(os.path.join(self.base_dir, rel))
        if path in self.meshes:
            return self.meshes[path]
        if not os.path.isfile(path):
            what = "is a folder" if os.path.isdir(path) else "not found"
            raise ctx.error(f"mesh file {rel!r} {what}",
                            "give a path relative to the scene file's folder")
        from ._mesh_io import load_mesh

        try:
            mesh = load_mesh(path)
        except ValueError as e:               # load_mesh names the file by the path we gave
            msg = " ".join(str(e).split())
            msg = msg.replace(f"mesh file {path} ", "").replace(f"{path}: ", "")
            problem, _, fix = msg.partition("; ")
            raise ctx.error(f"mesh file {rel!r}: {problem}", fix or None) from None
        except Exception as e:  # pragma: no cover - load_mesh wraps trimesh's errors
            msg = " ".join(str(e).split()) or type(e).__name__
            raise ctx.error(f"cannot read mesh file {rel!r} ({msg})",
                            "give an OBJ, PLY or STL triangle mesh") from None
        check_mesh(mesh, ctx, repr(rel))
        self.meshes[path] = mesh
        self.mesh_files.append(os.path.abspath(path))
        _remember(mesh, "file", os.path.abspath(path))
        return mesh


def camera_parts(d: Any, ctx: Ctx, aspect: float) -> dict[str, Any]:
    """The view and/or projection matrices a `camera` object gives (only those it gives)."""
    expect_object(d, ctx, CAMERA_KEYS, "a camera")
    out: dict[str, Any] = {}
    if "view" in d:
        out["view"] = view_matrix(d["view"], ctx.at("view"))
    if "projection" in d:
        out["projection"] = projection_matrix(d["projection"], ctx.at("projection"), aspect)
    return out


def view_matrix(v: Any, ctx: Ctx):
    if isinstance(v, list):
        return invertible(expect_matrix(v, ctx), ctx)
    expect_object(v, ctx, LOOK_AT_KEYS, "a 4x4 matrix or {\"eye\", \"target\", \"up\"}")
    p = {k: expect_vector(v.get(k, LOOK_AT_DEFAULTS[k]), ctx.at(k), 3) for k in LOOK_AT_KEYS}
    f = np.subtract(p["target"], p["eye"])
    if not np.any(f):
        raise ctx.error("eye and target are the same point", "move the target away from "
                        "the eye")
    if not np.any(np.cross(f, p["up"])):
        raise ctx.at("up").error("is parallel to the viewing direction (or zero)",
                                 "give an up vector not along target - eye")
    return _look_at(*(np.asarray(p[k], float) for k in LOOK_AT_KEYS))


def projection_matrix(v: Any, ctx: Ctx, aspect: float):
    if isinstance(v, list):
        return _as_float(expect_matrix(v, ctx))
    expect_object(v, ctx, ("perspective", "ortho"),
                  "a 4x4 matrix, {\"perspective\": {...}} or {\"ortho\": {...}}")
    if len(v) != 1:
        raise ctx.error("give exactly one of 'perspective' and 'ortho'", None)
    if "perspective" in v:
        c = ctx.at("perspective")
        expect_object(v["perspective"], c, tuple(PERSPECTIVE_DEFAULTS), "perspective parameters")
        p = {k: expect_number(v["perspective"].get(k, dflt), c.at(k))
             for k, dflt in PERSPECTIVE_DEFAULTS.items()}
        if not 0 < p["fovy"] < 180:
            raise c.at("fovy").error(f"{p['fovy']} is outside (0, 180)",
                                     "give the vertical field of view in degrees")
        if p["near"] <= 0:
            raise c.at("near").error(f"{p['near']} is not positive",
                                     "give a near plane distance > 0 (gluPerspective)")
        if p["far"] <= p["near"]:
            raise c.at("far").error(f"{p['far']} is not beyond near ({p['near']})",
                                    "give far > near")
        return _perspective(*(np.asarray(x, float) for x in
                              (p["fovy"], aspect, p["near"], p["far"])))
    c = ctx.at("ortho")
    expect_object(v["ortho"], c, tuple(ORTHO_DEFAULTS), "ortho parameters")
    p = {k: expect_number(v["ortho"].get(k, dflt), c.at(k)) for k, dflt in ORTHO_DEFAULTS.items()}
    for a, b in (("left", "right"), ("bottom", "top"), ("near", "far")):
        if p[a] == p[b]:
            raise c.at(b).error(f"equals {a} ({p[a]})",
                                f"give different {a} and {b} (glOrtho: GL_INVALID_VALUE)")
    return _ortho(*(np.asarray(p[k], float) for k in ORTHO_DEFAULTS))


def invertible(m: list[list[float]], ctx: Ctx):
    a = np.asarray(m, float)
    if abs(np.linalg.det(a[:3, :3])) < 1e-12 * max(1.0, np.abs(a[:3, :3]).max() ** 3):
        raise ctx.error("is singular (its upper 3x3 has determinant 0), so normals cannot be "
                        "transformed", "give an invertible matrix")
    return _as_float(m)


def light_kwargs(d: Any, ctx: Ctx, space_default: str | None = "world"
                 ) -> tuple[dict[str, Any], str | None]:
    """The keyword arguments of `Light` a light object gives, and its space."""
    expect_object(d, ctx, LIGHT_KEYS, "a light")
    kw: dict[str, Any] = {}
    for k, n in LIGHT_VECTORS.items():
        if k in d:
            kw[k] = expect_vector(d[k], ctx.at(k), n)
    for k in LIGHT_SCALARS:
        if k in d:
            kw[k] = expect_number(d[k], ctx.at(k))
    space = expect_enum(d["space"], ctx.at("space"), ("world", "eye")) if "space" in d \
        else space_default
    return kw, space


def make_light(index: int, kw: dict[str, Any], ctx: Ctx) -> Light:
    """Light number `index` (GL_LIGHT0's defaults for 0, GL_LIGHT1..7's otherwise)."""
    try:
        return Light.light0(**kw) if index == 0 else Light(**kw)
    except ValueError as e:
        raise from_value_error(e, file=ctx.file, key=ctx.key) from None


def material(d: Any, ctx: Ctx) -> Material:
    expect_object(d, ctx, MATERIAL_KEYS, "a material")
    kw: dict[str, Any] = {k: expect_vector(d[k], ctx.at(k), 4, "numbers (RGBA)")
                          for k in MATERIAL_KEYS[:4] if k in d}
    if "shininess" in d:
        kw["shininess"] = expect_number(d["shininess"], ctx.at("shininess"))
    try:
        return Material(**kw)
    except ValueError as e:
        raise from_value_error(e, file=ctx.file, key=ctx.key) from None


def _primitive_params(fn) -> dict[str, Any]:
    return {n: p.default for n, p in inspect.signature(fn).parameters.items()
            if n != "dtype" and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}


def primitive_mesh(d: dict, ctx: Ctx) -> Mesh:
    name = expect_enum(d["primitive"], ctx.at("primitive"), tuple(PRIMITIVES))
    fn = PRIMITIVES[name]
    params = _primitive_params(fn)
    expect_object(d, ctx, ("primitive", *params), f"{name} parameters")
    kw: dict[str, Any] = {}
    for k, v in d.items():
        if k == "primitive":
            continue
        c, default = ctx.at(k), params[k]
        if isinstance(default, bool):
            kw[k] = expect_bool(v, c)
        elif isinstance(default, int):
            kw[k] = expect_int(v, c)
        else:
            kw[k] = expect_number(v, c)
    try:
        mesh = fn(**kw)
    except ValueError as e:
        msg = " ".join(str(e).split())
        first = msg.split(" ", 1)[0]
        if first in params:
            raise UserError(msg.split(" ", 1)[1], file=ctx.file, key=ctx.at(first).key) from None
        raise ctx.error(msg) from None
    check_mesh(mesh, ctx, name)
    return mesh


def inline_mesh(d: dict, ctx: Ctx) -> Mesh:
    expect_object(d, ctx, ("primitive", *INLINE_MESH_KEYS), "a mesh")
    for k in ("vertices", "faces"):
        if k not in d:
            raise ctx.error(f"an inline mesh needs '{k}'",
                            'give "vertices" and "faces", or {"primitive": ...}')
    arrays: dict[str, Any] = {}
    for k in INLINE_MESH_KEYS:
        if k not in d:
            continue
        rows = expect_list(d[k], ctx.at(k), "rows of 3")
        if k == "faces":
            arrays[k] = [[expect_int(x, ctx.at(k).at(i).at(j)) for j, x in
                          enumerate(_row3(r, ctx.at(k).at(i)))] for i, r in enumerate(rows)]
        else:
            arrays[k] = [expect_vector(r, ctx.at(k).at(i), 3) for i, r in enumerate(rows)]
    v = np.asarray(arrays["vertices"], float).reshape(-1, 3)
    f = np.asarray(arrays["faces"], np.int64).reshape(-1, 3)
    n = None if "normals" not in arrays else np.asarray(arrays["normals"], float).reshape(-1, 3)
    if n is not None and n.shape != v.shape:
        raise ctx.at("normals").error(f"has {len(n)} rows for {len(v)} vertices",
                                      "give one normal per vertex")
    if len(f) and (f.max() >= len(v) or f.min() < 0):
        bad = int(f.max()) if f.max() >= len(v) else int(f.min())
        raise ctx.at("faces").error(f"index {bad} is out of range for {len(v)} vertices",
                                    f"use indices 0..{len(v) - 1}")
    mesh = Mesh(jnp.asarray(v, jnp.result_type(float)), f,
                None if n is None else jnp.asarray(n, jnp.result_type(float)))
    check_mesh(mesh, ctx, "the inline mesh")
    return mesh


def _row3(r: Any, ctx: Ctx) -> list:
    if not isinstance(r, list) or len(r) != 3:
        raise ctx.error("expected 3 vertex indices (a triangle)", None)
    return r


def check_mesh(mesh: Mesh, ctx: Ctx, name: str) -> None:
    try:
        validate_mesh(mesh, name)
    except ValueError as e:
        msg = " ".join(str(e).split())
        problem, _, fix = msg.partition("; ")
        raise ctx.error(problem, fix or None) from None


# --- writing -------------------------------------------------------------------------------

def save_scene(scene: Scene, path: str | os.PathLike, *, like: Mapping[str, Any] | None = None,
               like_dir: str | None = None) -> None:
    """Write `scene` as a scene file at `path`, atomically (temporary file, then rename).

    `like`: a scene document (e.g. the one the scene was loaded from, `like_dir` its folder)
    whose text is kept for every value that did not change; without it every key is written.
    """
    path = os.fspath(path)
    doc = scene_to_doc(scene, os.path.dirname(os.path.abspath(path)), like=like,
                       like_dir=like_dir)
    atomic_write_text(path, dumps_json(doc))


def _py(x) -> Any:
    """Plain Python numbers; float32 values as their shortest float32 text (0.2, not
    0.20000000298023224), which reads back to the same float32."""
    a = np.asarray(x)
    if a.dtype == np.float32:
        flat = [float(str(v)) for v in a.ravel()]
        return np.asarray(flat, dtype=object).reshape(a.shape).tolist() if a.ndim else flat[0]
    return a.tolist()


def _same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and bool(np.all(a == b))


class _Merge:
    """Writes one section: like's text where the value is unchanged, defaults left out where
    like left them out, the new value otherwise (everything, without like)."""

    def __init__(self, like: Any):
        self.like = like if isinstance(like, dict) else None
        self.template = like is not None
        self.out: dict[str, Any] = {}

    def put(self, key: str, value: Any, default: Any = None, decode=None) -> None:
        if self.like is not None and key in self.like:
            try:
                old = decode(self.like[key]) if decode else self.like[key]
                if _same(old, value) if not isinstance(value, (str, bool)) else old == value:
                    self.out[key] = self.like[key]
                    return
            except Exception:
                pass
        elif self.template and default is not None and (
                value == default if isinstance(value, (str, bool)) else _same(value, default)):
            return
        self.out[key] = value if isinstance(value, (str, bool, int)) else _py(value)


def _f(x):
    return np.asarray(_as_float(x))


def _sub(like: Any, key: str) -> Any:
    """The template for a section: None (write everything) without a template, else the
    template's section, or {} (leave defaults out) where the template has none."""
    if like is None:
        return None
    v = like.get(key) if isinstance(like, dict) else None
    return v if v is not None else {}


def scene_to_doc(scene: Scene, base_dir: str, *, like: Mapping[str, Any] | None = None,
                 like_dir: str | None = None) -> dict[str, Any]:
    """The scene document of `scene` (mesh paths relative to `base_dir`); see `save_scene`."""
    like_dir = like_dir if like_dir is not None else base_dir
    has = (lambda k: like is None or k in like)          # noqa: E731 - write this section?
    top = _Merge(like)
    top.put("width", scene.width, 256)
    top.put("height", scene.height, 256)
    top.put("background", scene.background, _f([0.0, 0.0, 0.0, 0.0]), _f)
    cam = _camera_doc(scene, _sub(like, "camera"))
    if cam or has("camera"):
        top.out["camera"] = cam
    lm, d = _Merge(_sub(like, "light_model")), LightModel()
    lm.put("ambient", scene.light_model.ambient, _f(d.ambient), _f)
    lm.put("local_viewer", scene.light_model.local_viewer, False)
    lm.put("two_side", scene.light_model.two_side, False)
    lm.put("specular", scene.light_model.specular, "blinn-phong")
    if lm.out or has("light_model"):
        top.out["light_model"] = lm.out
    like_lights = _items(like, "lights", len(scene.lights))
    lights = [_light_doc(i, li, sp, ll) for i, (li, sp, ll) in
              enumerate(zip(scene.lights, scene.light_space, like_lights))]
    if lights or has("lights"):
        top.out["lights"] = lights
    like_objs = _items(like, "objects", len(scene.objects))
    top.out["objects"] = [_object_doc(o, lo, base_dir, like_dir)
                          for o, lo in zip(scene.objects, like_objs)]
    rs, r, dr = _Merge(_sub(like, "raster")), scene.raster, RasterSettings()
    rs.put("mode", r.mode, dr.mode)
    rs.put("sigma", r.sigma, _f(dr.sigma), _f)
    rs.put("gamma", r.gamma, _f(dr.gamma), _f)
    for k in ("samples", "cull", "front_face", "candidates", "tile"):
        rs.put(k, getattr(r, k), getattr(dr, k))
    if rs.out or has("raster"):
        top.out["raster"] = rs.out
    if like is not None and "views" in like:
        top.out["views"] = copy.deepcopy(like["views"])
    return top.out


def _items(like: Any, key: str, n: int) -> list[Any]:
    """Per-item templates for a list section (None each without a template; {} each where the
    template's list is missing or of another length)."""
    if like is None:
        return [None] * n
    v = like.get(key)
    if isinstance(v, list) and len(v) == n:
        return [x if isinstance(x, dict) else {} for x in v]
    return [{}] * n


def _camera_doc(scene: Scene, like: Any) -> dict[str, Any]:
    aspect = scene.width / scene.height
    m = _Merge(like)

    def dec_view(v):
        return np.asarray(view_matrix(v, Ctx(None)))

    def dec_proj(v):
        return np.asarray(projection_matrix(v, Ctx(None), aspect))

    eye = np.eye(4, dtype=np.asarray(scene.camera.view).dtype)
    m.put("view", scene.camera.view, eye, dec_view)
    m.put("projection", scene.camera.projection, eye, dec_proj)
    return m.out


def _light_doc(i: int, light: Light, space: str, like: Any) -> dict[str, Any]:
    d = Light.light0() if i == 0 else Light()
    m = _Merge(like)
    for k in (*LIGHT_VECTORS, *LIGHT_SCALARS):
        m.put(k, getattr(light, k), _f(getattr(d, k)), _f)
    m.put("space", space, "world")
    return m.out


def _material_doc(mat: Material, like: Any) -> dict[str, Any]:
    d = Material()
    m = _Merge(like)
    for k in MATERIAL_KEYS:
        m.put(k, getattr(mat, k), _f(getattr(d, k)), _f)
    return m.out


def _object_doc(obj: Object, like: Any, base_dir: str, like_dir: str) -> dict[str, Any]:
    out: dict[str, Any] = {"mesh": _mesh_doc(obj.mesh, base_dir,
                                             like.get("mesh") if like else None, like_dir)}
    m = _Merge(like)
    m.put("transform", obj.transform, np.eye(4, dtype=np.asarray(obj.transform).dtype), _f)
    out.update(m.out)
    mat = _material_doc(obj.material, _sub(like, "material"))
    if mat or like is None or "material" in like:
        out["material"] = mat
    if obj.back_material is not None:
        out["back_material"] = _material_doc(obj.back_material, _sub(like, "back_material"))
    m2 = _Merge(like)
    m2.put("shading", obj.shading, "gouraud")
    out.update(m2.out)
    return out


def _mesh_doc(mesh: Mesh, base_dir: str, like: Any, like_dir: str) -> Any:
    src = _SOURCES.get(_fingerprint(mesh))
    if src is not None:
        kind, value = src
        if kind == "primitive":
            spec = json.loads(value)
            return like if isinstance(like, dict) and like == spec else spec
        if isinstance(like, str) and os.path.normpath(os.path.join(like_dir, like)) == value \
                and os.path.abspath(like_dir) == os.path.abspath(base_dir):
            return like
        return os.path.relpath(value, base_dir).replace(os.sep, "/")
    out = {"vertices": _py(mesh.vertices), "faces": _py(mesh.faces)}
    if mesh.normals is not None:
        out["normals"] = _py(mesh.normals)
    return out
