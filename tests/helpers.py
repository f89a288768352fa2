"""Shared test helpers: finite differences, tree comparison, random lighting states.

- `fd_grad(f, x, h)`: central finite differences of `f` at the array `x` (float64).
- `check_grad(f, x, rtol, atol)`: `jax.grad` (scalar `f`) or `jax.jacrev`, and `jax.jacfwd`,
  against `fd_grad`.
- `check_tree_grad(f, tree, ...)`: the same for a function of a pytree, naming the leaf that
  disagrees.
- `tree_allclose(a, b)`.
- `random_material`, `random_light`, `random_points`, `random_light_model`: random GL states
  (NumPy `Generator` in, difflight objects out).
- `material_dict`, `light_dict`, `light_model_dict`: the same states as the dicts
  `tests/mesa_reference.py` takes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

import difflight as dl

# --- finite differences -------------------------------------------------------------------


def fd_grad(f, x, h: float = 1e-6, *, vectorize: bool = True):
    """Central finite differences `(f(x + h e_i) - f(x - h e_i)) / 2h` for every entry of `x`.

    `x` is converted to float64 (the suite runs with x64 on). Returns an array of shape
    `f(x).shape + x.shape` (a Jacobian in `jax.jacfwd`'s layout). With `vectorize` the
    2 * x.size evaluations are one `jax.vmap`-ed call; otherwise a Python loop.
    """
    x = jnp.asarray(x, jnp.float64)
    flat = x.reshape(-1)
    eye = jnp.eye(flat.size, dtype=flat.dtype) * h

    def g(v):
        return jnp.asarray(f(v.reshape(x.shape)), jnp.float64)

    if vectorize:
        plus = jax.vmap(g)(flat[None, :] + eye)
        minus = jax.vmap(g)(flat[None, :] - eye)
    else:
        plus = jnp.stack([g(flat + e) for e in eye])
        minus = jnp.stack([g(flat - e) for e in eye])
    d = (plus - minus) / (2 * h)  # (n, *out)
    out_shape = d.shape[1:]
    return jnp.moveaxis(d, 0, -1).reshape(out_shape + x.shape)


def _assert_close(name, got, want, rtol, atol, labels=None):
    got = np.asarray(got)
    want = np.asarray(want)
    assert got.shape == want.shape, f"{name}: shape {got.shape} != {want.shape}"
    assert np.all(np.isfinite(got)), f"{name}: non-finite entries {got[~np.isfinite(got)]}"
    bad = np.abs(got - want) > atol + rtol * np.abs(want)
    if np.any(bad):
        idx = np.argwhere(bad)
        worst = np.unravel_index(np.argmax(np.abs(got - want)), got.shape)
        where = ""
        if labels is not None:
            where = " at " + ", ".join(sorted({labels[i[-1]] for i in idx})[:8])
        raise AssertionError(
            f"{name} disagrees with central finite differences in {len(idx)} entries{where}; "
            f"worst {worst}: AD {got[worst]!r} vs FD {want[worst]!r}")


def check_grad(f, x, rtol: float = 1e-6, atol: float = 1e-8, h: float = 1e-6, *,
               labels=None, columns=None):
    """Assert AD derivatives of `f` at `x` equal central finite differences (float64).

    Scalar `f`: `jax.grad` and `jax.jacfwd`; array `f`: `jax.jacrev` and `jax.jacfwd`.
    `columns` (indices into the flattened `x`) restricts the check to those inputs.
    Returns `(fd, ad)`: the finite-difference and the reverse-mode Jacobians (over all of `x`).
    """
    x = jnp.asarray(x, jnp.float64)
    fj = jax.jit(f)
    fd = fd_grad(fj, x, h)
    out_shape = fd.shape[: fd.ndim - x.ndim]
    # One compiled program for both modes (XLA:CPU compiles dominate the test time).
    back = jax.grad(f) if out_shape == () else jax.jacrev(f)
    rev, fwd = jax.jit(lambda v: (back(v), jax.jacfwd(f)(v)))(x)

    def sel(a):
        a = np.asarray(a).reshape(out_shape + (-1,))
        return a if columns is None else a[..., np.asarray(columns)]

    lab = None if labels is None else (
        list(labels) if columns is None else [labels[i] for i in columns])
    want = sel(fd)
    _assert_close("jax.grad" if out_shape == () else "jax.jacrev", sel(rev), want, rtol, atol, lab)
    _assert_close("jax.jacfwd", sel(fwd), want, rtol, atol, lab)
    return fd, rev


def _leaf_labels(tree):
    labels = []
    for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
        name = jax.tree_util.keystr(path)
        a = np.asarray(leaf)
        if a.ndim == 0:
            labels.append(name)
        else:
            labels += [f"{name}[{','.join(map(str, i))}]" for i in np.ndindex(a.shape)]
    return labels


def check_tree_grad(f, tree, rtol: float = 1e-6, atol: float = 1e-8, h: float = 1e-6, *,
                    mask=None):
    """`check_grad` for `f(tree)`, where `tree` is a pytree of float64 arrays.

    `mask`, a pytree of the same structure with bool arrays (or None for all), selects the
    entries to check. A failure names the leaf paths (e.g. `[1][0].position[3]`) that disagree.
    Returns the reverse-mode gradient as a pytree like `tree` (scalar `f`).
    """
    flat, unravel = ravel_pytree(tree)
    flat = jnp.asarray(flat, jnp.float64)
    labels = _leaf_labels(tree)
    columns = None
    if mask is not None:
        m, _ = ravel_pytree(jax.tree_util.tree_map(lambda b: jnp.asarray(b, float), mask))
        columns = np.flatnonzero(np.asarray(m) > 0.5)
    _, ad = check_grad(lambda v: f(unravel(v)), flat, rtol, atol, h, labels=labels,
                       columns=columns)
    return unravel(ad) if np.ndim(ad) == 1 else ad


def tree_allclose(a, b, rtol: float = 1e-7, atol: float = 0.0) -> bool:
    """True when `a` and `b` have the same structure and every leaf is close."""
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    if ta != tb:
        return False
    for x, y in zip(la, lb, strict=True):
        x, y = np.asarray(x), np.asarray(y)
        if x.shape != y.shape or x.dtype != y.dtype:
            return False
        if not np.allclose(x, y, rtol=rtol, atol=atol, equal_nan=True):
            return False
    return True


# --- random states ------------------------------------------------------------------------

LIGHT_KINDS = ("directional", "directional_spot", "point", "spot")


def _rgba(rng, lo=0.0, hi=1.0, alpha=None):
    c = rng.uniform(lo, hi, 4)
    c[3] = rng.uniform(0.2, 1.0) if alpha is None else alpha
    return c


def _unit(rng, n=None):
    v = rng.normal(size=(3,) if n is None else (n, 3))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def random_material(rng, *, scale: float = 1.0, specular: bool = True, emission: bool = True,
                    shininess: tuple[float, float] = (1.0, 128.0)) -> dl.Material:
    """A random front material; colours in [0, scale], shininess uniform in `shininess`."""
    black = np.array([0.0, 0.0, 0.0, 1.0])
    return dl.Material(
        ambient=_rgba(rng, 0, scale),
        diffuse=_rgba(rng, 0, scale),
        specular=_rgba(rng, 0, scale) if specular else black,
        emission=_rgba(rng, 0, 0.3 * scale) if emission else black,
        shininess=rng.uniform(*shininess),
    )


def random_light(rng, kind: str, *, scale: float = 1.0, attenuation: bool = True,
                 specular: bool = True, ambient: bool = True, distance: float = 2.5,
                 cutoff: tuple[float, float] = (20.0, 80.0),
                 exponent: tuple[float, float] = (0.0, 8.0)) -> dl.Light:
    """A random light of `kind` ("directional", "directional_spot", "point", "spot").

    Positional lights sit at distance ~`distance` from the origin (outside [-1, 1]^3 by
    default). Spot lights point roughly at the origin so the cube is partly inside the cone.
    Colours are uniform in [0, scale]; attenuation factors, when on, are k_c in [0.5, 1.5],
    k_l in [0, 0.5], k_q in [0, 0.3].
    """
    if kind not in LIGHT_KINDS:
        raise ValueError(f"kind must be one of {LIGHT_KINDS}, got {kind!r}")
    black = np.array([0.0, 0.0, 0.0, 1.0])
    colours = dict(ambient=_rgba(rng, 0, 0.3 * scale, 1.0) if ambient else black,
                   diffuse=_rgba(rng, 0, scale, 1.0),
                   specular=_rgba(rng, 0, scale, 1.0) if specular else black)
    if attenuation and kind in ("point", "spot"):
        colours.update(constant_attenuation=rng.uniform(0.5, 1.5),
                       linear_attenuation=rng.uniform(0.0, 0.5),
                       quadratic_attenuation=rng.uniform(0.0, 0.3))
    where = _unit(rng) * distance * rng.uniform(0.8, 1.2)
    if kind in ("spot", "directional_spot"):
        aim = -where / np.linalg.norm(where) + 0.3 * rng.normal(size=3)
        colours.update(spot_direction=aim * rng.uniform(0.5, 2.0),  # not unit: GL normalises
                       spot_cutoff=rng.uniform(*cutoff), spot_exponent=rng.uniform(*exponent))
    if kind.startswith("directional"):
        return dl.Light.directional(where / distance, **colours)
    return dl.Light.point(where, **colours)


def random_points(rng, n: int, lo: float = -1.0, hi: float = 1.0):
    """`n` points uniform in the cube [lo, hi]^3 and `n` random unit normals, float64."""
    return rng.uniform(lo, hi, (n, 3)), _unit(rng, n)


def random_light_model(rng, *, local_viewer: bool = False, specular: str = "blinn-phong",
                       two_side: bool = False, scale: float = 0.3) -> dl.LightModel:
    return dl.LightModel(ambient=_rgba(rng, 0, scale, 1.0), local_viewer=local_viewer,
                         two_side=two_side, specular=specular)


# --- the same states as tests/mesa_reference.py dicts --------------------------------------

_MATERIAL_FIELDS = ("ambient", "diffuse", "specular", "emission", "shininess")
_LIGHT_FIELDS = ("position", "ambient", "diffuse", "specular", "spot_direction",
                 "spot_exponent", "spot_cutoff", "constant_attenuation", "linear_attenuation",
                 "quadratic_attenuation")


def _np(x):
    a = np.asarray(x, np.float64)
    return float(a) if a.ndim == 0 else tuple(a.tolist())


def material_dict(m: dl.Material) -> dict:
    return {f: _np(getattr(m, f)) for f in _MATERIAL_FIELDS}


def light_dict(light: dl.Light) -> dict:
    return {f: _np(getattr(light, f)) for f in _LIGHT_FIELDS}


def light_model_dict(lm: dl.LightModel) -> dict:
    return dict(ambient=_np(lm.ambient), local_viewer=lm.local_viewer, two_side=lm.two_side)


def cast_floats(tree, dtype):
    """Every floating-point array leaf of `tree` in `dtype`."""
    import equinox as eqx
    return jax.tree_util.tree_map(
        lambda x: x.astype(dtype) if eqx.is_inexact_array(x) else x, tree)


def round_to_float32(tree):
    """Every float leaf rounded to float32 and back to float64 (what GL receives)."""
    return jax.tree_util.tree_map(
        lambda x: jnp.asarray(np.asarray(x, np.float32), jnp.float64)
        if isinstance(x, jax.Array | np.ndarray) and jnp.issubdtype(x.dtype, jnp.floating)
        else x, tree)


def stack_trees(trees, axis_shape=(1,)):
    """Stack equal-structure pytrees along a new leading axis, then add `axis_shape` axes
    after it (so a stacked Material broadcasts against points of shape (S, P, 3))."""
    def stack(*xs):
        s = jnp.stack(xs)
        return s.reshape(s.shape[:1] + axis_shape + s.shape[1:])
    return jax.tree_util.tree_map(stack, *trees)
