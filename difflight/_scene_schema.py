"""The scene file schema: its keys, the defaults GL (or difflight) gives them, and one checker
per kind of value. Each checker takes the JSON value and a `Ctx` (file and key path) and returns
what the difflight constructors take, or raises a one-line `UserError` at that key.

Also the mesh source registry: meshes carry no file name (a static field would split compiled
programs by name), so the loader remembers, by content, where each mesh came from, and
`save_scene` writes the same reference back; a mesh with new content is written inline.
"""

from __future__ import annotations

import hashlib
import inspect
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._camera import look_at, ortho, perspective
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
)
from ._mesh import Mesh, validate_mesh
from ._params import Light, Material, _as_float
from ._primitives import PRIMITIVES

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
MAX_SIZE = 16384

# One compiled program each instead of a dozen eagerly dispatched (and compiled) primitives.
_look_at = jax.jit(look_at)
_perspective = jax.jit(perspective)
_ortho = jax.jit(ortho)


def strong(tree):
    """Every array leaf strongly typed. Python-number defaults make weak-typed leaves, and a
    fitted scene (strong leaves) would then not share the compiled renderer with its start."""
    return jax.tree_util.tree_map(
        lambda x: jnp.asarray(x, dtype=x.dtype) if getattr(x, "weak_type", False) else x, tree)


# --- the mesh source registry --------------------------------------------------------------

SOURCES: dict[str, tuple[str, str]] = {}


def fingerprint(mesh: Mesh) -> str:
    h = hashlib.sha1()
    for a in (mesh.vertices, mesh.faces, mesh.normals):
        if a is None:
            h.update(b"none")
            continue
        a = np.asarray(a)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def remember(mesh: Mesh, kind: str, value: str) -> None:
    SOURCES[fingerprint(mesh)] = (kind, value)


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
        # (gluPerspective takes far < near too: a reversed depth order; dl.perspective as well)
        if p["far"] <= 0 or p["far"] == p["near"]:
            raise c.at("far").error(f"{p['far']} is not positive and distinct from near "
                                    f"({p['near']})", "give a far plane distance > 0, != near")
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
    # relative to the matrix's own scale (an absolute determinant test refused a uniform
    # scale of 5e-5, determinant 1.25e-13, as "determinant 0")
    with np.errstate(all="ignore"):
        sv = np.linalg.svd(a[:3, :3], compute_uv=False)
    if not (np.isfinite(sv).all() and sv[0] > 0 and sv[-1] > 1e-12 * sv[0]):
        raise ctx.error("is singular or nearly so (the singular values of its upper 3x3 are "
                        f"{', '.join(f'{x:.3g}' for x in sv)}), so normals cannot be "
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
    if not len(v):
        raise ctx.at("vertices").error("is empty", "give the mesh's vertices as rows of 3")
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
        msg = msg[len(name) + 2:] if msg.startswith(f"{name}: ") else msg
        problem, _, fix = msg.partition("; ")
        raise ctx.error(problem, fix or None) from None


