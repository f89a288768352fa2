"""Mesh: vertices, triangles and (optional) per-vertex normals.

(Primitives, face normals and crease-angle vertex normals are added beside this class.)
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ._params import _as_float

__all__ = ["Mesh"]


def _faces(x):
    a = np.asarray(x) if not hasattr(x, "aval") else x
    a = jnp.asarray(a, dtype=jnp.int32)
    if a.ndim != 2 or a.shape[-1] != 3:
        raise ValueError(f"Mesh.faces must have shape (F, 3) (triangles), got shape {a.shape}")
    return a


def _normals(x):
    return None if x is None else _as_float(x)


class Mesh(eqx.Module):
    """A triangle mesh. Faces are counter-clockwise when seen from their front side.

    - `vertices`: (V, 3) float, object (model) coordinates.
    - `faces`: (F, 3) int32 vertex indices.
    - `normals`: (V, 3) per-vertex normals, or None (computed when needed).
    """

    vertices: Float[Array, "V 3"] = eqx.field(converter=_as_float)
    faces: Int[Array, "F 3"] = eqx.field(converter=_faces)
    normals: Float[Array, "V 3"] | None = eqx.field(default=None, converter=_normals)

    def __check_init__(self):
        if self.vertices.ndim != 2 or self.vertices.shape[-1] != 3:
            raise ValueError(f"Mesh.vertices must have shape (V, 3), got {self.vertices.shape}")
        if self.normals is not None and self.normals.shape != self.vertices.shape:
            raise ValueError(f"Mesh.normals must have the shape of vertices {self.vertices.shape},"
                             f" got {self.normals.shape}")

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])
