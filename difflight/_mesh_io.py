"""Loading and saving triangle meshes (OBJ, PLY, STL, ...) through trimesh.

`load_mesh` keeps the file's per-vertex normals when it has them (OBJ `vn`, PLY `nx ny nz`),
normalised to unit length; otherwise it computes smooth angle-weighted vertex normals
(`vertex_normals`) for all of them where a part of the file has none (trimesh reads an OBJ's
objects as one mesh, and one whose faces give `vn` for only some vertices as one without
normals). Vertices are taken as stored (`process=False`: nothing merged or reordered), except
that trimesh gives an OBJ vertex used with several `vn` one vertex per normal and leaves out
OBJ vertices no face uses (so an OBJ's vertex indices can differ from the file's; PLY and STL
keep every vertex).
"""

from __future__ import annotations

import os

import numpy as np

from ._atomic import atomic_write_bytes
from ._mesh import Mesh, validate_mesh
from ._normals import vertex_normals

__all__ = ["load_mesh", "save_mesh"]


def _geometries(scene):
    """(vertices, faces, normals or None) of every triangle mesh in a trimesh Scene, in world
    coordinates (each node's transform applied)."""
    import trimesh

    out = []
    for node in scene.graph.nodes_geometry:
        transform, name = scene.graph[node]
        g = scene.geometry[name]
        if not isinstance(g, trimesh.Trimesh) or len(g.faces) == 0:
            continue
        v = np.asarray(g.vertices, np.float64)
        f = np.asarray(g.faces, np.int64)
        # trimesh keeps normals read from the file in its cache (it would compute them lazily
        # otherwise, so `g.vertex_normals` alone cannot tell the two apart).
        n = np.asarray(g.vertex_normals, np.float64) if "vertex_normals" in g._cache else None
        t = np.asarray(transform, np.float64)
        if not np.allclose(t, np.eye(4)):
            v = v @ t[:3, :3].T + t[:3, 3]
            if n is not None:
                n = n @ np.linalg.inv(t[:3, :3])
        out.append((v, f, n))
    return out


def load_mesh(path: str | os.PathLike, *, dtype=None) -> Mesh:
    """Read a triangle mesh file (any format trimesh reads: OBJ, PLY, STL, OFF, GLB, ...).

    Polygons are triangulated by trimesh; several objects in one file are concatenated. Raises
    `ValueError` naming the file for a missing or unreadable file, and for a file with no faces.
    """
    import jax.numpy as jnp
    import trimesh

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"mesh file {path} not found (or not a file)")
    try:
        scene = trimesh.load_scene(path, process=False)
    except Exception as err:  # trimesh raises many types for unknown or corrupt files
        raise ValueError(f"mesh file {path} could not be read ({type(err).__name__}: {err}); "
                         "give an OBJ, PLY or STL file") from None
    parts = _geometries(scene)
    if not parts:
        raise ValueError(f"mesh file {path} has no faces (triangles); a mesh needs at least one")
    offsets = np.cumsum([0] + [len(v) for v, _, _ in parts])
    vertices = np.concatenate([v for v, _, _ in parts])
    faces = np.concatenate([f + o for (_, f, _), o in zip(parts, offsets, strict=False)])
    dt = jnp.result_type(float) if dtype is None else dtype
    mesh = validate_mesh(Mesh(jnp.asarray(vertices, dt), faces.astype(np.int32)), path)
    if all(n is not None for _, _, n in parts):
        n = np.concatenate([n for _, _, n in parts])
        length = np.linalg.norm(n, axis=1, keepdims=True)
        n = np.where(length > 0, n / np.where(length > 0, length, 1.0), 0.0)
        return Mesh(mesh.vertices, mesh.faces, jnp.asarray(n, dt))
    return Mesh(mesh.vertices, mesh.faces, vertex_normals(mesh.vertices, mesh.faces))


def save_mesh(mesh: Mesh, path: str | os.PathLike) -> None:
    """Write `mesh` (with its normals, where the format stores them) to `path`, atomically.

    The format follows the extension (`.obj`, `.ply`, `.stl`, ...).
    """
    import trimesh

    path = os.fspath(path)
    validate_mesh(mesh, path)
    ext = os.path.splitext(path)[1].lower().lstrip(".")
    if not ext:
        raise ValueError(f"cannot write {path}: give a file extension (.obj, .ply or .stl)")
    kwargs = {}
    if mesh.normals is not None:
        kwargs["vertex_normals"] = np.asarray(mesh.normals, np.float64)
    tm = trimesh.Trimesh(vertices=np.asarray(mesh.vertices, np.float64),
                         faces=np.asarray(mesh.faces, np.int64), process=False, **kwargs)
    try:
        data = tm.export(file_type=ext)
    except Exception as err:
        raise ValueError(f"cannot write {path}: trimesh cannot export {ext!r} "
                         f"({type(err).__name__}: {err}); use .obj, .ply or .stl") from None
    atomic_write_bytes(path, data.encode() if isinstance(data, str) else data)
