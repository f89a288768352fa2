"""Writing scene files: `save_scene` and `scene_to_doc` (see `_scene_io` for the format).

Every value is written with the shortest text that reads back to the same float (float32
values as float32 text), meshes from a file or a primitive as that reference. With a `like`
document, unchanged values keep its text and keys it left out stay out while they hold the
default.
"""

from __future__ import annotations

import copy
import json
import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from ._json_io import Ctx, atomic_write_text, dumps_json
from ._mesh import Mesh
from ._params import Light, LightModel, Material, _as_float
from ._scene import Object, RasterSettings, Scene
from ._scene_schema import (
    LIGHT_SCALARS,
    LIGHT_VECTORS,
    MATERIAL_KEYS,
    SOURCES,
    fingerprint,
    projection_matrix,
    view_matrix,
)

__all__ = ["save_scene", "scene_to_doc"]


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
    src = SOURCES.get(fingerprint(mesh))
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

