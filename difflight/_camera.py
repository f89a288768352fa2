"""GL's matrices (gluLookAt, gluPerspective, glOrtho, glTranslate/glRotate/glScale) and Camera.

All matrices are 4x4 in math order: `clip = projection @ view @ model @ v` for column vectors
`v = (x, y, z, 1)`. (GL stores them column-major; `glLoadMatrixf(M.T)` loads one of ours.)
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._numerics import safe_divide, safe_normalize
from ._params import _as_float, concrete_value

__all__ = ["Camera", "look_at", "perspective", "ortho", "translate", "scale", "rotate",
           "normal_matrix", "transform_points", "transform_lights"]


def _require(value, ok, message: str) -> None:
    """Raise `ValueError(message + got ...)` if a concrete `value` fails `ok` or is not finite."""
    vals = value if isinstance(value, tuple) else (value,)
    conc = [concrete_value(v) for v in vals]
    if any(c is None for c in conc):
        return
    flat = [float(np.asarray(c).reshape(-1)[0]) if np.size(c) == 1 else None for c in conc]
    if any(f is None for f in flat):
        return
    if not all(np.isfinite(flat)) or not ok(tuple(flat) if isinstance(value, tuple) else flat[0]):
        got = ", ".join(f"{f:g}" for f in flat)
        raise ValueError(f"{message}, got {got}")


def look_at(eye: ArrayLike, target: ArrayLike, up: ArrayLike) -> Float[Array, "4 4"]:
    """gluLookAt(eye, target, up): world to eye coordinates (the eye at the origin, looking -z)."""
    eye, target, up = (_as_float(x) for x in (eye, target, up))
    for name, v in (("eye", eye), ("target", target), ("up", up)):
        if v.shape != (3,):
            raise ValueError(f"look_at: {name} must be 3 numbers, got shape {v.shape}")
    e, t, u = (concrete_value(v) for v in (eye, target, up))
    if e is not None and t is not None and u is not None:
        # (traced values, inside a fit, are left to the safe normalisation)
        if not np.any(t - e):
            raise ValueError("look_at: eye and target are the same point; move the target "
                             "away from the eye")
        if not np.any(np.cross(t - e, u)):
            raise ValueError("look_at: up is parallel to the viewing direction (or zero); "
                             "give an up vector not along target - eye")
    f = safe_normalize(target - eye)
    s = safe_normalize(jnp.cross(f, up))
    u = jnp.cross(s, f)
    rot = jnp.stack([s, u, -f])
    t = -rot @ eye
    top = jnp.concatenate([rot, t[:, None]], axis=1)
    return jnp.concatenate([top, jnp.asarray([[0.0, 0.0, 0.0, 1.0]], top.dtype)], axis=0)


def perspective(fovy: ArrayLike, aspect: ArrayLike, near: ArrayLike,
                far: ArrayLike) -> Float[Array, "4 4"]:
    """gluPerspective(fovy degrees, aspect = width / height, near, far).

    `f = cot(fovy / 2)`; rows `(f / aspect, 0, 0, 0)`, `(0, f, 0, 0)`,
    `(0, 0, (far + near) / (near - far), 2 far near / (near - far))`, `(0, 0, -1, 0)`.
    Concrete values must satisfy 0 < fovy < 180, aspect > 0, near > 0, far > 0, near != far
    (glFrustum's GL_INVALID_VALUE conditions), else `ValueError`.
    """
    _require(fovy, lambda v: 0 < v < 180, "perspective: fovy must be in (0, 180) degrees")
    _require(aspect, lambda v: v > 0, "perspective: aspect (width / height) must be > 0")
    _require(near, lambda v: v > 0, "perspective: near must be > 0")
    _require(far, lambda v: v > 0, "perspective: far must be > 0")
    _require((near, far), lambda v: v[0] != v[1], "perspective: near and far must differ")
    fovy, aspect, near, far = (_as_float(x) for x in (fovy, aspect, near, far))
    f = 1.0 / jnp.tan(jnp.deg2rad(fovy) / 2.0)
    z = jnp.zeros_like(f)
    a = safe_divide(far + near, near - far)
    b = safe_divide(2.0 * far * near, near - far)
    return jnp.stack([
        jnp.stack([f / aspect, z, z, z]),
        jnp.stack([z, f, z, z]),
        jnp.stack([z, z, a, b]),
        jnp.stack([z, z, -jnp.ones_like(f), z]),
    ])


def ortho(left, right, bottom, top, near, far) -> Float[Array, "4 4"]:
    """glOrtho(left, right, bottom, top, near, far).

    Rows `(2 / (r - l), 0, 0, -(r + l) / (r - l))`, `(0, 2 / (t - b), 0, -(t + b) / (t - b))`,
    `(0, 0, -2 / (f - n), -(f + n) / (f - n))`, `(0, 0, 0, 1)`. Concrete `left == right`,
    `bottom == top` or `near == far` raise `ValueError` (GL_INVALID_VALUE in GL).
    """
    for a, b, what in ((left, right, "left and right"), (bottom, top, "bottom and top"),
                       (near, far, "near and far")):
        _require((a, b), lambda v: v[0] != v[1], f"ortho: {what} must differ")
    left, right, bottom, top, near, far = (_as_float(x) for x in
                                           (left, right, bottom, top, near, far))
    z = jnp.zeros_like(left)
    one = jnp.ones_like(left)
    return jnp.stack([
        jnp.stack([2.0 / (right - left), z, z, -(right + left) / (right - left)]),
        jnp.stack([z, 2.0 / (top - bottom), z, -(top + bottom) / (top - bottom)]),
        jnp.stack([z, z, -2.0 / (far - near), -(far + near) / (far - near)]),
        jnp.stack([z, z, z, one]),
    ])


def translate(v: ArrayLike) -> Float[Array, "4 4"]:
    """glTranslate(x, y, z)."""
    v = _as_float(v)
    if v.shape != (3,):
        raise ValueError(f"translate takes (x, y, z); got shape {v.shape}")
    return jnp.eye(4, dtype=v.dtype).at[:3, 3].set(v)


def scale(s: ArrayLike) -> Float[Array, "4 4"]:
    """glScale(sx, sy, sz) (a scalar scales uniformly)."""
    s = _as_float(s)
    if s.shape not in ((), (3,)):
        raise ValueError(f"scale takes a number or (sx, sy, sz); got shape {s.shape}")
    s = jnp.broadcast_to(s, (3,))
    return jnp.diag(jnp.concatenate([s, jnp.ones((1,), s.dtype)]))


def rotate(angle: ArrayLike, axis: ArrayLike) -> Float[Array, "4 4"]:
    """glRotate(angle degrees, x, y, z): counter-clockwise about the (normalised) axis.

    A zero axis gives the identity, as Mesa's glRotate does (the formula would give
    cos(angle) times the identity: a point reflection at 180 degrees)."""
    angle, given = _as_float(angle), _as_float(axis)
    axis = safe_normalize(given)
    x, y, z = axis[0], axis[1], axis[2]
    c, s = jnp.cos(jnp.deg2rad(angle)), jnp.sin(jnp.deg2rad(angle))
    C = 1 - c
    r = jnp.stack([
        jnp.stack([x * x * C + c, x * y * C - z * s, x * z * C + y * s]),
        jnp.stack([y * x * C + z * s, y * y * C + c, y * z * C - x * s]),
        jnp.stack([z * x * C - y * s, z * y * C + x * s, z * z * C + c]),
    ])
    r = jnp.where(jnp.all(given == 0), jnp.eye(3, dtype=r.dtype), r)
    return jnp.eye(4, dtype=r.dtype).at[:3, :3].set(r)


def normal_matrix(modelview: Float[ArrayLike, "4 4"]) -> Float[Array, "3 3"]:
    """The inverse transpose of the modelview's upper 3x3, which GL applies to normals.

    By cofactors: with rows `r0, r1, r2`, `inv(M)^T = (r1 x r2, r2 x r0, r0 x r1) / det M`
    (a few multiplies: `jnp.linalg.inv`'s LU is a loop of tiny kernels that cost more than
    Phong-shading a 256 x 256 image's fragments on XLA:CPU). A singular matrix gives 0 (its
    normals are then zero, which the lighting keeps finite), not inf.
    """
    m = _as_float(modelview)[:3, :3]
    r0, r1, r2 = m[0], m[1], m[2]
    cof = jnp.stack([jnp.cross(r1, r2), jnp.cross(r2, r0), jnp.cross(r0, r1)])
    det = jnp.dot(r0, cof[0])
    return safe_divide(cof, det)


def transform_points(m: Float[ArrayLike, "4 4"], p: Float[ArrayLike, "... 3"]) -> Array:
    """Homogeneous `m @ (p, 1)`, returned with all four components."""
    p = _as_float(p)
    ph = jnp.concatenate([p, jnp.ones_like(p[..., :1])], axis=-1)
    return ph @ _as_float(m).T


class Camera(eqx.Module):
    """A view and a projection matrix (GL_MODELVIEW's view part and GL_PROJECTION)."""

    view: Float[Array, "4 4"] = eqx.field(converter=_as_float)
    projection: Float[Array, "4 4"] = eqx.field(converter=_as_float)

    @classmethod
    def look_at(cls, eye, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0), *, fovy=45.0, aspect=1.0,
                near=0.1, far=100.0) -> Camera:
        """gluLookAt followed by gluPerspective."""
        return cls(view=look_at(eye, target, up),
                   projection=perspective(fovy, aspect, near, far))


def transform_lights(lights, view: Float[ArrayLike, "4 4"], spaces):
    """Lights given in world space moved to eye space, as glLightfv does after the view is loaded.

    The position is multiplied by `view`, the spot direction by its upper 3x3; lights whose
    space is "eye" are returned unchanged.
    """
    view = _as_float(view)
    out = []
    for light, space in zip(lights, spaces, strict=True):
        if space == "eye":
            out.append(light)
            continue
        pos = light.position @ view.T
        d = light.spot_direction @ view[:3, :3].T
        out.append(eqx.tree_at(lambda li: (li.position, li.spot_direction), light, (pos, d)))
    return tuple(out)
