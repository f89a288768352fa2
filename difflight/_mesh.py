"""Mesh: vertices, triangles and (optional) per-vertex normals; `validate_mesh`.

Primitives live in `_primitives.py`, face / vertex / crease normals in `_normals.py`, file
loading in `_mesh_io.py`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ._params import _as_float

__all__ = ["Mesh", "validate_mesh"]


def _faces(x):
    a = np.asarray(x) if not hasattr(x, "aval") else x
    if isinstance(a, np.ndarray) and a.size:
        # (a cast to int32 truncated 2.7 to 2 and wrapped 2**32 + 2 to 2, silently)
        if not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
            raise ValueError(f"Mesh.faces must be integer vertex indices, got {a.dtype.name}")
        if np.issubdtype(a.dtype, np.floating) and not np.all(np.isfinite(a) & (a == np.round(a))):
            raise ValueError("Mesh.faces must be integer vertex indices, got non-integer values")
        if a.min() < -2 ** 31 or a.max() >= 2 ** 31:
            raise ValueError("Mesh.faces holds indices beyond int32's range; a mesh has fewer "
                             "than 2**31 vertices")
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

    def with_normals(self, normals=None, *, weighting: str = "angle",
                     crease_angle_deg: float | None = None) -> Mesh:
        """This mesh with new per-vertex normals.

        - `normals` given: use them (shape (V, 3)).
        - otherwise, without `crease_angle_deg`: smooth normals `vertex_normals(vertices, faces,
          weighting)` (angle-weighted by default), differentiable w.r.t. the vertices;
        - with `crease_angle_deg`: `crease_normals(self, crease_angle_deg)`, which splits vertices
          along sharper edges and so returns a mesh with more vertices.
        """
        from ._normals import crease_normals, vertex_normals

        if normals is not None:
            if crease_angle_deg is not None:
                raise ValueError("give either normals or crease_angle_deg, not both")
            return Mesh(self.vertices, self.faces, normals)
        if crease_angle_deg is not None:
            return crease_normals(self, crease_angle_deg, weighting=weighting)
        return Mesh(self.vertices, self.faces, vertex_normals(self.vertices, self.faces, weighting))

    def transformed(self, matrix) -> Mesh:
        """The mesh moved by a 4x4 affine model matrix `M` (math order, `p' = M (p, 1)`).

        Normals (if any) go through the inverse transpose of the upper 3x3 and are renormalised,
        as GL does with `GL_NORMALIZE`. The faces are kept as they are: a mirroring matrix
        (negative determinant) turns the front faces into back faces, as it does in GL.
        """
        from ._camera import normal_matrix
        from ._numerics import safe_normalize

        m = _as_float(matrix)
        if m.shape != (4, 4):
            raise ValueError(f"transformed needs a 4x4 matrix, got shape {m.shape}")
        v = self.vertices @ m[:3, :3].T + m[:3, 3]
        n = None
        if self.normals is not None:
            n = safe_normalize(self.normals @ normal_matrix(m).T)
        return Mesh(v, self.faces, n)


def validate_mesh(mesh: Mesh, name: str = "mesh") -> Mesh:
    """Check a mesh's concrete structure and return it; raise `ValueError` naming `name`.

    Errors: no faces; a face index out of range (names the largest index and the vertex count)
    or negative; non-finite vertices or normals. Traced values are not checked.
    """
    if mesh.n_faces == 0:
        raise ValueError(f"{name}: the mesh has no faces (triangles); give at least one face")
    if mesh.n_vertices == 0:
        raise ValueError(f"{name}: the mesh has faces but no vertices")
    if not isinstance(mesh.faces, jax.core.Tracer):
        f = np.asarray(mesh.faces)
        hi, lo = int(f.max()), int(f.min())
        if hi >= mesh.n_vertices:
            raise ValueError(f"{name}: face index {hi} is out of range for {mesh.n_vertices} "
                             f"vertices (indices must be 0..{mesh.n_vertices - 1}; "
                             "OBJ files count from 1, arrays from 0)")
        if lo < 0:
            raise ValueError(f"{name}: face index {lo} is negative; indices must be "
                             f"0..{mesh.n_vertices - 1}")
    for field in ("vertices", "normals"):
        x = getattr(mesh, field)
        if x is not None and not isinstance(x, jax.core.Tracer):
            if not np.all(np.isfinite(np.asarray(x))):
                raise ValueError(f"{name}: mesh {field} contain NaN or inf")
    return mesh
