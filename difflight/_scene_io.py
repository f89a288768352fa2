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
import json
import os
from collections.abc import Mapping
from typing import Any

import jax.numpy as jnp

from ._camera import Camera
from ._errors import UserError, from_value_error
from ._json_io import (
    Ctx,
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
from ._mesh import Mesh
from ._params import LightModel
from ._scene import Object, RasterSettings, Scene
from ._scene_schema import (
    LIGHT_MODEL_KEYS,
    MAX_SIZE,
    OBJECT_KEYS,
    ORTHO_DEFAULTS,
    RASTER_KEYS,
    SCENE_KEYS,
    VIEW_KEYS,
    camera_parts,
    check_mesh,
    inline_mesh,
    invertible,
    light_kwargs,
    make_light,
    material,
    primitive_mesh,
    remember,
    strong,
)
from ._scene_write import save_scene, scene_to_doc

__all__ = ["load_scene", "save_scene", "load_views", "read_scene_file", "scene_from_doc",
           "scene_to_doc", "SceneFile", "SCENE_KEYS"]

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
        old_size = doc.get("width", 256), doc.get("height", 256)
        doc = copy.deepcopy(doc)
        for k, v in overrides.items():
            if isinstance(v, dict) and isinstance(doc.get(k), dict):
                doc[k] = {**doc[k], **v}
            else:
                doc[k] = v
        _ortho_follows_size(doc, old_size)
    builder = _Builder(path)
    scene = builder.scene(doc)
    views = builder.views(doc, scene)
    return SceneFile(path, doc, scene, views, [os.path.abspath(path), *builder.mesh_files])


def _ortho_follows_size(doc: dict, old_size) -> None:
    """A new width/height (`difflight render --size`) keeps an ortho camera's vertical
    extent and widens or narrows its horizontal one about its centre, as gluPerspective's
    aspect does for a perspective camera (an ortho view was stretched before). Values the
    scene checks later (types, ranges) are left for those checks."""
    try:
        o = doc["camera"]["projection"]["ortho"]
        ow, oh = (float(x) for x in old_size)
        nw, nh = float(doc.get("width", 256)), float(doc.get("height", 256))
        left, right = float(o.get("left", ORTHO_DEFAULTS["left"])), float(
            o.get("right", ORTHO_DEFAULTS["right"]))
    except (KeyError, TypeError, ValueError, AttributeError):
        return
    if not (ow > 0 and oh > 0 and nw > 0 and nh > 0) or (nw / nh) == (ow / oh):
        return
    c, half = 0.5 * (left + right), 0.5 * (right - left) * (nw / nh) / (ow / oh)
    doc["camera"]["projection"]["ortho"] = {**o, "left": c - half, "right": c + half}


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
            if v > MAX_SIZE:
                raise root.at(k).error(f"{v} is too large", f"give at most {MAX_SIZE}")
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
            return strong(Scene(**kwargs))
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
            out.append(strong(Scene(objects=scene.objects, lights=lights, camera=cam,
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
                remember(self.meshes[key], "primitive", key)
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
            what = ("is a folder" if os.path.isdir(path) else
                    "is not a regular file" if os.path.exists(path) else "not found")
            raise ctx.error(f"mesh file {rel!r} {what}",
                            "give a path relative to the scene file's folder")
        from ._mesh_io import load_mesh

        try:
            mesh = load_mesh(path)
        except ValueError as e:               # load_mesh names the file by the path we gave
            msg = " ".join(str(e).split())
            for p in (os.path.abspath(path), path):      # the message names it once, by rel
                for tail in (", ", ": ", " "):
                    msg = msg.replace(f"mesh file {p}{tail}", "").replace(f"{p}{tail}", "")
            msg = msg.removeprefix("mesh ")             # "mesh vertices contain NaN"
            problem, _, fix = msg.partition("; ")
            sep = ": " if problem.startswith("face") else " "
            raise ctx.error(f"mesh file {rel!r}{sep}{problem}", fix or None) from None
        except Exception as e:  # pragma: no cover - load_mesh wraps trimesh's errors
            msg = " ".join(str(e).split()) or type(e).__name__
            raise ctx.error(f"cannot read mesh file {rel!r} ({msg})",
                            "give an OBJ, PLY or STL triangle mesh") from None
        check_mesh(mesh, ctx, repr(rel))
        self.meshes[path] = mesh
        self.mesh_files.append(os.path.abspath(path))
        remember(mesh, "file", os.path.abspath(path))
        return mesh


