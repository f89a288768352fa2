"""Eye-space vertex positions and normals of one object: what Phong shading interpolates.

Shared by the rasteriser (which interpolates them per candidate slot into `Fragments`, a
G-buffer) and by shading (flat and Gouraud light the vertices; Phong falls back to them
when the fragments carry no G-buffer for the object).
"""

from __future__ import annotations

from ._camera import normal_matrix
from ._normals import vertex_normals

__all__ = ["eye_vertices"]


def eye_vertices(view, transform, vertices, faces, normals=None):
    """`(positions, normals, normal matrix)` in eye space: `V_eye = (view @ transform) v`,
    `n_eye = N n` with `N` GL's normal matrix (normals not renormalised). `normals`: the
    mesh's own, else (None) the angle-weighted smooth vertex normals of `faces`."""
    mv = view @ transform
    pos = vertices @ mv[:3, :3].T + mv[:3, 3]
    nmat = normal_matrix(mv)
    if normals is None:
        normals = vertex_normals(vertices, faces)
    return pos, normals @ nmat.T, nmat
