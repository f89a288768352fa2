"""Free parameters: paths into a Scene, which components are fitted, bounds by construction.

**Paths.** A free parameter is named by its path into the `Scene`:

    objects[0].material.diffuse       lights[1].position        lights[0].spot_cutoff
    objects[1].back_material.shininess  light_model.ambient     background

`material.X` / `back_material.X` mean the first object's, `light.X` means `lights[0].X`.
Geometry and camera paths (`objects[i].transform`, `objects[i].mesh.vertices`, `camera.view`,
`camera.projection`, `raster.sigma`, `raster.gamma`) are accepted too; they make the fit
re-rasterise every evaluation (the slow path).

**Components.** A vector field is fitted only on the components that carry meaning:

- colours (RGBA): `r, g, b`; the alpha channel is held unless asked for
  (`material.diffuse[3]`, `material.diffuse.a` or `material.diffuse.rgba`);
- a positional light's `position`: `x, y, z` (w is held); a directional light's (w = 0):
  its direction, as a unit vector (2 degrees of freedom, the length is kept);
- `spot_direction`: a unit vector (2 degrees of freedom, the length is kept);
- selectors: `[k]` (one component), `[i, j]` or `[i][j]` (a matrix entry), `.rgb`, `.rgba`,
  `.r .g .b .a`, `.xyz`, `.xyzw`, `.x .y .z .w`.

**Bounds by construction.** The solver works on internal coordinates `z`; the scene value is
`x = fold(s * z)` with `s` a fixed natural scale of the field, and `fold` the reflection
(triangle wave) onto the allowed interval: the identity inside it, a mirror at each bound.
Inside the bounds the map is exactly linear, so the model stays as linear in `k_a, k_d, k_s`
as GL's equation is, and a bound (a matte `k_s = 0`) is reached in finitely many steps, which
a sigmoid or softplus never does. The fold serves BFGS, Adam and solver instances; the named
LM, GN and Dogleg keep their iterates in the box where it is the identity
(`internal_bounds`, projected steps in `fitting._normal_lm`): the fold alone reflected every
step across a bound that the optimum sits on, and LM stalled there. Per field:

| field | range | GL call |
|---|---|---|
| material ambient, diffuse, specular, emission | [0, 1] | glMaterialfv |
| material shininess | [0, 128] | glMaterialf(GL_SHININESS) |
| light ambient, diffuse, specular; light_model.ambient | >= 0 | glLightfv, glLightModelfv |
| spot_exponent | [0, 128] | glLightf(GL_SPOT_EXPONENT) |
| spot_cutoff | [0, 90] | glLightf(GL_SPOT_CUTOFF) |
| constant, linear, quadratic attenuation | >= 0 | glLightf(GL_*_ATTENUATION) |
| position (positional light) | unbounded | glLightfv(GL_POSITION) |
| spot_direction, directional light position | unit sphere | glLightfv(GL_SPOT_DIRECTION) |
| background | [0, 1] | glClearColor |
| transform, view, projection, vertices | unbounded | glLoadMatrix, glVertex |
| raster sigma, gamma | >= 0 | |

A direction is parametrised by the exponential map at its start value `d0` (tangent basis
`t1, t2`): `d(v) = cos|v| d0 + sin|v| / |v| (v1 t1 + v2 t2)`, which covers the whole sphere.
Everything reported (values, standard errors) is in the scene's own units.
"""

from __future__ import annotations

import dataclasses
import difflib
import re
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from difflight._numerics import safe_norm, safe_normalize

__all__ = ["FreeParam", "parse_free", "valid_paths", "DEFAULT_FREE", "get_value", "set_values",
           "to_internal", "to_scene", "local_to_scene", "tangent_basis", "is_shading_path"]

DEFAULT_FREE = ("material.ambient", "material.diffuse", "material.specular", "material.shininess")

_MATERIAL_COLOURS = ("ambient", "diffuse", "specular", "emission")
_MATERIAL_FIELDS = _MATERIAL_COLOURS + ("shininess",)
_LIGHT_FIELDS = ("position", "ambient", "diffuse", "specular", "spot_direction", "spot_exponent",
                 "spot_cutoff", "constant_attenuation", "linear_attenuation",
                 "quadratic_attenuation")
_ALIASES = {"k_a": "material.ambient", "k_d": "material.diffuse", "k_s": "material.specular",
            "k_e": "material.emission", "shininess": "material.shininess",
            "alpha": "material.shininess"}
_RGBA = "rgba"
_XYZW = "xyzw"
_NAMED = {"rgb": (0, 1, 2), "rgba": (0, 1, 2, 3), "xyz": (0, 1, 2), "xyzw": (0, 1, 2, 3),
          **{c: (i,) for i, c in enumerate(_RGBA)}, **{c: (i,) for i, c in enumerate(_XYZW)}}


@dataclasses.dataclass(frozen=True)
class FreeParam:
    """One free field of the scene (static, hashable).

    - `path`: canonical path, e.g. "objects[0].material.diffuse".
    - `keys`: the path as attribute names and indices, e.g. ("objects", 0, "material", "diffuse").
    - `components`: indices into the flattened field that are fitted.
    - `labels`: a name per component, e.g. ("r", "g", "b"); () for a scalar.
    - `kind`: "interval" (lo <= x <= hi), "lower" (x >= lo), "none" or "direction".
    - `lo`, `hi`: the bounds; `scale`: the natural scale `s` of the internal coordinate.
    - `shading`: True when the field changes only shading (visibility can be cached).
    """

    path: str
    keys: tuple
    components: tuple[int, ...]
    labels: tuple[str, ...]
    kind: str
    lo: float = -np.inf
    hi: float = np.inf
    # Not part of the structure: the programs read it from the data (`start`'s consts), and
    # where it comes from the start value (a point light's distance, an attenuation factor,
    # raster.sigma) every new start recompiled the fit (10 s each for a light position).
    scale: float = dataclasses.field(default=1.0, compare=False)
    shading: bool = True

    @property
    def n_comp(self) -> int:
        return len(self.components)

    @property
    def n_local(self) -> int:
        return 2 if self.kind == "direction" else len(self.components)

    @property
    def component_names(self) -> tuple[str, ...]:
        if not self.labels:
            return (self.path,)
        return tuple(f"{self.path}.{lab}" for lab in self.labels)

    @property
    def local_names(self) -> tuple[str, ...]:
        if self.kind == "direction":
            return (f"{self.path}.t1", f"{self.path}.t2")
        return self.component_names

    @property
    def bound_text(self) -> str:
        if self.kind == "direction":
            return "unit direction"
        if self.kind == "interval":
            return f"[{self.lo:g}, {self.hi:g}]"
        if self.kind == "lower":
            return f">= {self.lo:g}"
        return "unbounded"

    @property
    def in_material(self) -> bool:
        """A field of an object's material or back material (`objects[i].material.X`)."""
        return (len(self.keys) >= 4 and self.keys[0] == "objects"
                and self.keys[2] in ("material", "back_material"))

    @property
    def material_colour(self) -> bool:
        return (len(self.keys) >= 2 and self.keys[-2] in ("material", "back_material")
                and self.keys[-1] in _MATERIAL_COLOURS)


# --- paths ---------------------------------------------------------------------------------

def _field_rule(keys: tuple, value: np.ndarray):
    """(kind, lo, hi, scale, shading, default components, labels kind) for a field."""
    head, field = keys[0], keys[-1]
    if head == "objects" and keys[2] in ("material", "back_material"):
        if field == "shininess":
            return "interval", 0.0, 128.0, 32.0, True, None, None
        return "interval", 0.0, 1.0, 1.0, True, (0, 1, 2), _RGBA
    if head == "objects":  # transform, mesh.vertices
        return "none", -np.inf, np.inf, 1.0, False, None, None
    if head == "lights":
        if field in ("ambient", "diffuse", "specular"):
            return "lower", 0.0, np.inf, 1.0, True, (0, 1, 2), _RGBA
        if field == "position":
            if np.all(value[..., 3] == 0):
                return "direction", -np.inf, np.inf, 1.0, True, (0, 1, 2), _XYZW
            scale = max(float(np.linalg.norm(value[:3] / value[3])), 1.0)
            return "none", -np.inf, np.inf, scale, True, (0, 1, 2), _XYZW
        if field == "spot_direction":
            return "direction", -np.inf, np.inf, 1.0, True, (0, 1, 2), _XYZW
        if field == "spot_exponent":
            return "interval", 0.0, 128.0, 32.0, True, None, None
        if field == "spot_cutoff":
            return "interval", 0.0, 90.0, 30.0, True, None, None
        return "lower", 0.0, np.inf, max(float(np.abs(value)), 0.1), True, None, None
    if head == "light_model":
        return "lower", 0.0, np.inf, 1.0, True, (0, 1, 2), _RGBA
    if head == "background":
        return "interval", 0.0, 1.0, 1.0, True, (0, 1, 2), _RGBA
    if head == "raster":
        return "lower", 0.0, np.inf, max(float(np.abs(value)), 1e-6), False, None, None
    return "none", -np.inf, np.inf, 1.0, False, None, None  # camera


def valid_paths(scene) -> list[str]:
    """Every field path of `scene` that can be named as free."""
    out = []
    for i, obj in enumerate(scene.objects):
        out += [f"objects[{i}].material.{f}" for f in _MATERIAL_FIELDS]
        if obj.back_material is not None:
            out += [f"objects[{i}].back_material.{f}" for f in _MATERIAL_FIELDS]
        out += [f"objects[{i}].transform", f"objects[{i}].mesh.vertices"]
    for j in range(len(scene.lights)):
        out += [f"lights[{j}].{f}" for f in _LIGHT_FIELDS]
    out += ["light_model.ambient", "background", "camera.view", "camera.projection",
            "raster.sigma", "raster.gamma"]
    return out


_TOKEN = re.compile(r"\s*(?:\.?\s*([A-Za-z_][A-Za-z_0-9]*)|\[\s*([0-9,\s]+)\s*\])")


def _tokens(path: str) -> list:
    out, pos = [], 0
    while pos < len(path):
        m = _TOKEN.match(path, pos)
        if not m or m.end() == pos:
            raise ValueError
        if m.group(1) is not None:
            out.append(m.group(1))
        else:
            out.append(tuple(int(t) for t in m.group(2).split(",") if t.strip()))
        pos = m.end()
    return out


def _unknown(path: str, scene, why: str = "") -> ValueError:
    valid = valid_paths(scene)
    near = difflib.get_close_matches(path, valid + list(_ALIASES) + ["material.diffuse"], n=1)
    hint = f" (did you mean {near[0]!r}?)" if near else ""
    why = f": {why}" if why else ""
    return ValueError(f"unknown free parameter {path!r}{why}{hint}; valid paths: "
                      + ", ".join(valid) + "; 'material.X' means objects[0].material.X, a "
                      "selector such as [3], .rgb or .xyz picks components")


def _split(path: str, scene):
    """(field keys, selector tokens) of a path, aliases resolved."""
    p = path.strip()
    p = _ALIASES.get(p, p)
    try:
        toks = _tokens(p)
    except ValueError:
        raise _unknown(path, scene, "cannot parse it") from None
    if not toks:
        raise _unknown(path, scene)
    if toks[0] in ("material", "back_material"):
        toks = ["objects", (0,)] + toks
    elif toks[0] == "light":
        toks = ["lights", (0,)] + toks[1:]
    keys: list = []
    rest = list(toks)

    def take_name(allowed):
        if not rest or not isinstance(rest[0], str) or rest[0] not in allowed:
            raise _unknown(path, scene)
        keys.append(rest.pop(0))

    def take_index(n, what):
        if not rest or not isinstance(rest[0], tuple) or len(rest[0]) != 1:
            raise _unknown(path, scene, f"{what} needs an index like {what}[0]")
        i = rest.pop(0)[0]
        if not 0 <= i < n:
            raise _unknown(path, scene, f"{what}[{i}] does not exist (the scene has {n})")
        keys.append(i)

    take_name(("objects", "lights", "light_model", "background", "camera", "raster"))
    head = keys[0]
    if head == "objects":
        take_index(len(scene.objects), "objects")
        obj = scene.objects[keys[1]]
        take_name(("material", "back_material", "transform", "mesh"))
        if keys[2] in ("material", "back_material"):
            if keys[2] == "back_material" and obj.back_material is None:
                raise _unknown(path, scene, f"objects[{keys[1]}] has no back_material")
            take_name(_MATERIAL_FIELDS)
        elif keys[2] == "mesh":
            take_name(("vertices",))
    elif head == "lights":
        take_index(len(scene.lights), "lights")
        take_name(_LIGHT_FIELDS)
    elif head == "light_model":
        take_name(("ambient",))
    elif head == "camera":
        take_name(("view", "projection"))
    elif head == "raster":
        take_name(("sigma", "gamma"))
    return tuple(keys), rest


def get_value(scene, keys: tuple):
    """The array at `keys` in `scene`."""
    x = scene
    for k in keys:
        x = x[k] if isinstance(k, int) else getattr(x, k)
    return x


def _selector(rest: list, value: np.ndarray, path: str, scene):
    """Flat component indices picked by the selector tokens, or None for the default."""
    if not rest:
        return None
    shape = value.shape
    flat: tuple[int, ...]
    if len(rest) == 1 and isinstance(rest[0], str):
        if rest[0] not in _NAMED or value.ndim != 1:
            raise _unknown(path, scene, f"unknown selector .{rest[0]}")
        flat = _NAMED[rest[0]]
        if max(flat) >= shape[0]:
            raise _unknown(path, scene, f"selector .{rest[0]} needs {max(flat) + 1} components")
        return flat
    idx: list[int] = []
    for t in rest:
        if not isinstance(t, tuple):
            raise _unknown(path, scene, "a selector is one [index] or .rgb/.xyz")
        idx += list(t)
    if len(idx) != value.ndim or any(not 0 <= i < n for i, n in zip(idx, shape, strict=False)):
        raise _unknown(path, scene, f"index {idx} does not fit a field of shape {shape}")
    return (int(np.ravel_multi_index(tuple(idx), shape)),)


def _labels(components, value_shape, style):
    if not value_shape:
        return ()
    if style is not None and len(value_shape) == 1:
        return tuple(style[c] for c in components)
    return tuple("[" + ",".join(map(str, np.unravel_index(c, value_shape))) + "]"
                 for c in components)


def _canonical(keys: tuple) -> str:
    s = ""
    for k in keys:
        s += f"[{k}]" if isinstance(k, int) else (("." if s else "") + k)
    return s


def is_shading_path(keys: tuple) -> bool:
    """True when the field changes shading only (materials, lights, light model, background)."""
    return keys[0] in ("lights", "light_model", "background") or (
        keys[0] == "objects" and keys[2] in ("material", "back_material"))


def parse_free(scene, free: Sequence[str] | str | None) -> tuple[FreeParam, ...]:
    """Resolve free-parameter paths against `scene` (ValueError listing valid paths if unknown).

    Components of one field named twice (e.g. "material.diffuse" and "material.diffuse[3]")
    are merged into one `FreeParam`.
    """
    if free is None:
        free = DEFAULT_FREE
    if isinstance(free, str):
        free = (free,)
    if len(free) == 0:
        raise ValueError("no free parameters: name at least one path, e.g. 'material.diffuse'")
    merged: dict[tuple, dict] = {}
    for path in free:
        if not isinstance(path, str):
            raise ValueError(f"free paths must be strings like 'material.diffuse'; got "
                             f"{path!r}")
        keys, rest = _split(path, scene)
        value = np.asarray(get_value(scene, keys))
        kind, lo, hi, scale, shading, default, style = _field_rule(keys, value)
        comps = _selector(rest, value, path, scene)
        if comps is None:
            comps = default if default is not None else tuple(range(max(value.size, 1)))
        elif kind == "direction" and tuple(comps) != (0, 1, 2):
            kind, scale = "none", 1.0  # single components of a direction: plain numbers
        entry = merged.setdefault(keys, dict(kind=kind, lo=lo, hi=hi, scale=scale,
                                             shading=shading, comps=[], style=style,
                                             shape=value.shape))
        if entry["kind"] != kind:
            raise ValueError(f"free parameter {path!r}: {_canonical(keys)} is already free in "
                             f"another form ({entry['kind']} vs {kind}); name the field once")
        entry["comps"] += [c for c in comps if c not in entry["comps"]]
    params = []
    for keys, e in merged.items():
        comps = tuple(sorted(e["comps"]))
        kind = e["kind"]
        if keys[-1] == "position" and 3 in comps:
            e["scale"] = 1.0  # w free: homogeneous coordinates, no natural length
        params.append(FreeParam(path=_canonical(keys), keys=keys, components=comps,
                                labels=_labels(comps, e["shape"], e["style"]), kind=kind,
                                lo=float(e["lo"]), hi=float(e["hi"]), scale=float(e["scale"]),
                                shading=bool(e["shading"])))
    return tuple(params)


# --- values in and out of the scene ------------------------------------------------------------

def _replace(flat, comps: tuple[int, ...], v):
    """`flat` with entries `comps` replaced by `v`, without a scatter.

    Small fields are rebuilt from static slices; large ones with a `where` over a static
    gather (XLA's SPMD partitioner deadlocked on a batched scatter inside the solver loop).
    """
    size = flat.shape[0]
    pos = {c: k for k, c in enumerate(comps)}
    if size <= 64:
        parts = [v[pos[i]] if i in pos else flat[i] for i in range(size)]
        return jnp.stack(parts)
    idx = np.zeros(size, np.int64)
    mask = np.zeros(size, bool)
    for c, k in pos.items():
        idx[c], mask[c] = k, True
    return jnp.where(mask, jnp.take(v, idx), flat)


def set_values(scene, params: Sequence[FreeParam], values: Sequence) -> object:
    """`scene` with each param's components replaced by `values[i]` (a (n_comp,) array)."""
    leaves = []
    for p, v in zip(params, values, strict=True):
        old = get_value(scene, p.keys)
        flat = jnp.reshape(old, (-1,))
        v = jnp.asarray(v, flat.dtype)
        if tuple(p.components) == tuple(range(flat.shape[0])):
            new = v
        else:
            new = _replace(flat, tuple(p.components), v)
        leaves.append(jnp.reshape(new, jnp.shape(old)))
    if not params:
        return scene
    return eqx.tree_at(lambda s: tuple(get_value(s, p.keys) for p in params), scene,
                       tuple(leaves))


def start_values(scene, params: Sequence[FreeParam]) -> list[np.ndarray]:
    """Each param's fitted components at their current value in `scene`, as NumPy arrays."""
    return [np.asarray(get_value(scene, p.keys)).reshape(-1)[list(p.components)]
            for p in params]


# --- reparametrisation -----------------------------------------------------------------------

def tangent_basis(d):
    """Two unit vectors orthogonal to the unit vector `d` and to each other (t1 x t2 = d)."""
    d = safe_normalize(d)
    a = jnp.where(jnp.abs(d[0]) < 0.9, jnp.asarray([1.0, 0.0, 0.0], d.dtype),
                  jnp.asarray([0.0, 1.0, 0.0], d.dtype))
    t1 = safe_normalize(jnp.cross(a, d))
    t2 = jnp.cross(d, t1)
    return jnp.stack([t1, t2], axis=-1)  # (3, 2)


def _expmap(d0, basis, v):
    theta = safe_norm(v)
    return jnp.cos(theta) * d0 + jnp.sinc(theta / jnp.pi) * (basis @ v)


def _fold(u, lo: float, hi: float, kind: str):
    if kind == "lower":
        d = u - lo
        return lo + jnp.where(d >= 0, d, -d)
    if kind == "interval":
        w = hi - lo
        t = jnp.mod(u - lo, 2.0 * w)
        e = w - t
        return lo + w - jnp.where(e >= 0, e, -e)
    return u


def to_internal(params: Sequence[FreeParam], x0: Sequence[np.ndarray], dtype):
    """Internal start vector `z0` and the per-param constants of the reparametrisation.

    Raises ValueError for a non-finite start or a start outside a parameter's bounds.
    """
    zs, consts = [], []
    for p, x in zip(params, x0, strict=True):
        x = np.asarray(x, np.float64)
        if not np.all(np.isfinite(x)):
            raise ValueError(f"the start value of {p.path} is not finite ({x.tolist()}); "
                             "give finite numbers to start the fit from")
        if p.kind == "direction":
            r = float(np.linalg.norm(x))
            if r == 0:
                raise ValueError(f"the start value of {p.path} is a zero vector; a direction "
                                 "needs a non-zero start")
            d0 = jnp.asarray(x / r, dtype)
            zs.append(np.zeros(2))
            consts.append(dict(d0=d0, basis=tangent_basis(d0), r=jnp.asarray(r, dtype)))
            continue
        if p.path.endswith(".spot_cutoff") and np.all(x == 180.0):
            raise ValueError(f"{p.path} is 180 (GL's value for a light that is not a spot); "
                             "a spot cutoff is fitted in [0, 90]: give the light a start "
                             "cutoff there (e.g. 45 degrees), or leave it out of the free "
                             "parameters")
        if np.any(x < p.lo) or np.any(x > p.hi):
            raise ValueError(f"the start value of {p.path} = {x.tolist()} is outside its range "
                             f"{p.bound_text}; start inside it")
        zs.append(x / p.scale)
        consts.append(dict(scale=jnp.asarray(p.scale, dtype)))
    z0 = jnp.asarray(np.concatenate(zs) if zs else np.zeros(0), dtype)
    return z0, tuple(consts)


def internal_bounds(params: Sequence[FreeParam], dtype) -> tuple[np.ndarray, np.ndarray]:
    """Per internal coordinate the box in which `fold` is the identity: `[lo / s, hi / s]`
    for bounded fields (narrowed by a rounding step where `s * bound` would leave the range
    in `dtype`), unbounded for the others and for directions. The projected
    Levenberg-Marquardt of `fitting._normal_lm` keeps its iterates in this box."""
    dtype = np.dtype(dtype)
    lo, hi = [], []
    for p in params:
        if p.kind in ("interval", "lower"):
            s = dtype.type(p.scale)
            a, b = dtype.type(p.lo / p.scale), dtype.type(p.hi / p.scale)
            while a * s < p.lo:
                a = np.nextafter(a, dtype.type(np.inf))
            while np.isfinite(b) and b * s > p.hi:
                b = np.nextafter(b, dtype.type(-np.inf))
            lo += [a] * p.n_local
            hi += [b] * p.n_local
        else:
            lo += [-np.inf] * p.n_local
            hi += [np.inf] * p.n_local
    return np.asarray(lo, dtype), np.asarray(hi, dtype)


def _split_z(params, z):
    out, i = [], 0
    for p in params:
        out.append(z[i:i + p.n_local])
        i += p.n_local
    return out


def to_scene(params: Sequence[FreeParam], consts, z) -> list:
    """Scene-unit values (one (n_comp,) array per param) of the internal vector `z`."""
    vals = []
    for p, c, zp in zip(params, consts, _split_z(params, z), strict=True):
        if p.kind == "direction":
            vals.append(c["r"] * _expmap(c["d0"], c["basis"], zp))
        else:
            vals.append(_fold(c["scale"] * zp, p.lo, p.hi, p.kind))
    return vals


def local_to_scene(params: Sequence[FreeParam], x_sol: Sequence, delta) -> list:
    """The local chart at a solution used for standard errors: `x_sol + delta` for every param
    but directions, which move by the exponential map at their solution (2 local coords)."""
    vals = []
    for p, xs, dp in zip(params, x_sol, _split_z(params, delta), strict=True):
        if p.kind == "direction":
            r = safe_norm(xs)
            d = safe_normalize(xs)
            vals.append(r * _expmap(d, tangent_basis(d), dp))
        else:
            vals.append(xs + dp)
    return vals


def local_scales(params: Sequence[FreeParam], x_sol: Sequence[np.ndarray]) -> np.ndarray:
    """The scale of each local coordinate used to judge whether the targets determine it:
    a combination is undetermined when moving it by its scale hardly changes the residual.

    Colours and attenuation: their magnitude, at least 1e-2; shininess, spot exponent and
    cutoff: their magnitude, at least 1; a position: its length (at least 1e-3) for every
    coordinate; a direction: 1 radian; anything else: the field's largest magnitude (>= 1e-3).
    """
    out: list[float] = []
    for p, x in zip(params, x_sol, strict=True):
        x = np.abs(np.asarray(x, np.float64))
        f = p.keys[-1]
        if p.kind == "direction":
            out += [1.0, 1.0]
        elif f == "position":
            out += [max(float(np.linalg.norm(x)), 1e-3)] * p.n_comp
        elif f in ("shininess", "spot_exponent", "spot_cutoff"):
            out += list(np.maximum(x, 1.0))
        elif f.endswith("attenuation") or f in ("ambient", "diffuse", "specular", "emission",
                                                "background"):
            out += list(np.maximum(x, 1e-2))
        else:
            out += [max(float(np.max(x)) if x.size else 0.0, 1e-3)] * p.n_comp
    return np.asarray(out)


def at_bound(p: FreeParam, x: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Per component: True where the value sits on a bound of its range."""
    x = np.asarray(x, np.float64)
    if p.kind not in ("interval", "lower"):
        return np.zeros(x.shape, bool)
    span = 1.0 if not np.isfinite(p.hi) else max(p.hi - p.lo, 1.0)
    hit = np.abs(x - p.lo) <= tol * span
    if np.isfinite(p.hi):
        hit |= np.abs(x - p.hi) <= tol * span
    return hit


def dtype_of(scene):
    leaves = [x for x in jax.tree_util.tree_leaves(scene) if eqx.is_inexact_array(x)]
    return jnp.result_type(*leaves) if leaves else jnp.result_type(float)
