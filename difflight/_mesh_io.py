"""Loading and saving triangle meshes (OBJ, PLY, STL, ...) through trimesh.

`load_mesh` keeps the file's per-vertex normals when it has them (OBJ `vn`, PLY `nx ny nz`),
normalised to unit length; otherwise it computes smooth angle-weighted vertex normals
(`vertex_normals`) for all of them where a part of the file has none (trimesh reads an OBJ's
objects as one mesh, and one whose faces give `vn` for only some vertices as one without
normals). Vertices are taken as stored (`process=False`: nothing merged), except that trimesh
gives an OBJ vertex one copy per texture coordinate or normal it is used with and per material
group (`usemtl`), orders an OBJ's faces by material, and leaves out OBJ vertices no face uses
(so an OBJ's vertex and face indices can differ from the file's; PLY and STL keep every
vertex and face). For an OBJ's computed normals, copies at the same position count as one
vertex, so a UV seam or a material boundary is not a shading crease (use `crease_normals`
for creases); STL and PLY triangles share normals only where they share vertices (STL's
never do: its normals are the faces').

Before trimesh reads an OBJ, its faces are checked (`_obj_check.py`): an index 0 (a 0-based
file) and a polygon that is not convex (trimesh's fan would overlap) are refused.
"""

from __future__ import annotations

import os

import numpy as np

from ._atomic import atomic_write_bytes
from ._mesh import Mesh, validate_mesh
from ._normals import vertex_normals
from ._obj_check import check_obj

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
            if np.linalg.det(t[:3, :3]) < 0:
                # a mirroring node turns the winding around (glTF: its triangles are then
                # clockwise); swapping the first two corners keeps the last (GL's provoking
                # vertex for flat shading)
                f = f[:, [1, 0, 2]]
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
    obj = path.lower().endswith(".obj")
    if obj:
        check_obj(path)
    try:
        scene = trimesh.load_scene(path, process=False)
    except Exception as err:  # trimesh raises many types for unknown or corrupt files
        raise ValueError(f"mesh file {path} could not be read ({type(err).__name__}: {err}); "
                         "give an OBJ, PLY or STL file") from None
    parts = _geometries(scene)
    if not parts:
        raise ValueError(f"mesh file {path} has no faces (triangles) that trimesh could read "
                         "(an empty, points-only or truncated file); a mesh needs at least one")
    offsets = np.cumsum([0] + [len(v) for v, _, _ in parts])
    vertices = np.concatenate([v for v, _, _ in parts])
    faces = np.concatenate([f + o for (_, f, _), o in zip(parts, offsets, strict=False)])
    dt = jnp.result_type(float) if dtype is None else dtype
    mesh = validate_mesh(Mesh(jnp.asarray(vertices, dt), faces.astype(np.int32)), path)
    if all(n is not None for _, _, n in parts):
        n = np.concatenate([n for _, _, n in parts])
        if not np.all(np.isfinite(n)):
            raise ValueError(f"mesh file {path} has non-finite normals (inf or nan in its vn / "
                             "nx ny nz); fix them or remove them to have them computed")
        length = np.linalg.norm(n, axis=1, keepdims=True)
        n = np.where(length > 0, n / np.where(length > 0, length, 1.0), 0.0)
        return Mesh(mesh.vertices, mesh.faces, jnp.asarray(n, dt))
    if obj:
        # trimesh's copies of one OBJ vertex (per texture coordinate, per material) are one
        # vertex for the smooth normals
        welded, weld = np.unique(vertices, axis=0, return_inverse=True)
        weld = weld.reshape(-1)
        normals = vertex_normals(jnp.asarray(welded, dt), weld[faces].astype(np.int32))[weld]
        return Mesh(mesh.vertices, mesh.faces, normals)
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
