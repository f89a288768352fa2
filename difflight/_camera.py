"""GL's matrices (gluLookAt, gluPerspective, glOrtho, glTranslate/glRotate/glScale) and Camera.

All matrices are 4x4 in math order: `clip = projection @ view @ model @ v` for column vectors
`v = (x, y, z, 1)`. (GL stores them column-major; `glLoadMatrixf(M.T)` loads one of ours.)
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._numerics import safe_divide, safe_normalize
from ._params import _as_float

__all__ = ["Camera", "look_at", "perspective", "ortho", "translate", "scale", "rotate",
           "normal_matrix", "transform_points", "transform_lights"]


def look_at(eye: ArrayLike, target: ArrayLike, up: ArrayLike) -> Float[Array, "4 4"]:
    """gluLookAt(eye, target, up): world to eye coordinates (the eye at the origin, looking -z)."""
    eye, target, up = (_as_float(x) for x in (eye, target, up))
    f = safe_normalize(target - eye)
    s = safe_normalize(jnp.cross(f, up))
    u = jnp.cross(s, f)
    rot = jnp.stack([s, u, -f])
    t = -rot @ eye
    top = jnp.concatenate([rot, t[:, None]], axis=1)
    return jnp.concatenate([top, jnp.asarray([[0.0, 0.0, 0.0, 1.0]], top.dtype)], axis=0)


def perspective(fovy: ArrayLike, aspect: ArrayLike, near: ArrayLike,
                far: ArrayLike) -> Float[Array, "4 4"]:
    """gluPerspective(fovy degrees, aspect = width / height, near, far)."""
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
    """glOrtho(left, right, bottom, top, near, far)."""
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
    return jnp.eye(4, dtype=v.dtype).at[:3, 3].set(v)


def scale(s: ArrayLike) -> Float[Array, "4 4"]:
    """glScale(sx, sy, sz) (a scalar scales uniformly)."""
    s = jnp.broadcast_to(_as_float(s), (3,))
    return jnp.diag(jnp.concatenate([s, jnp.ones((1,), s.dtype)]))


def rotate(angle: ArrayLike, axis: ArrayLike) -> Float[Array, "4 4"]:
    """glRotate(angle degrees, x, y, z): counter-clockwise about the (normalised) axis."""
    angle, axis = _as_float(angle), safe_normalize(_as_float(axis))
    x, y, z = axis[0], axis[1], axis[2]
    c, s = jnp.cos(jnp.deg2rad(angle)), jnp.sin(jnp.deg2rad(angle))
    C = 1 - c
    r = jnp.stack([
        jnp.stack([x * x * C + c, x * y * C - z * s, x * z * C + y * s]),
        jnp.stack([y * x * C + z * s, y * y * C + c, y * z * C - x * s]),
        jnp.stack([z * x * C - y * s, z * y * C + x * s, z * z * C + c]),
    ])
    return jnp.eye(4, dtype=r.dtype).at[:3, :3].set(r)


def normal_matrix(modelview: Float[ArrayLike, "4 4"]) -> Float[Array, "3 3"]:
    """The inverse transpose of the modelview's upper 3x3, which GL applies to normals."""
    m = _as_float(modelview)[:3, :3]
    return jnp.linalg.inv(m).T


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
