"""Checks of an OBJ file's faces that trimesh does not make (run before trimesh reads it).

- An index 0: OBJ counts vertices from 1 (negative indices count back from the latest `v`), so
  a 0 means a file written with 0-based indices; trimesh reads it as another mesh, silently.
- A polygon that is not convex: trimesh fans it from its first corner, so the triangles
  overlap and some face backwards; GL_POLYGON too is only defined for convex polygons.
"""

from __future__ import annotations

import numpy as np

__all__ = ["check_obj"]

_CONVEX_EPS = 1e-9   # corner turns below this (relative to the polygon's size) count as straight


def _index(token: str, n_vertices: int, where: str) -> int:
    try:
        i = int(token.split("/")[0])
    except ValueError:
        raise ValueError(f"{where}: {token!r} is not a vertex index") from None
    if i == 0:
        raise ValueError(f"{where}: vertex index 0; OBJ counts vertices from 1 (this file looks "
                         "0-based: add 1 to every face index)")
    return i - 1 if i > 0 else n_vertices + i


def _convex(p: np.ndarray) -> bool:
    """Whether the (planar or nearly planar) polygon `p` (n, 3) turns one way only."""
    nxt = np.roll(p, -1, axis=0)
    newell = np.sum(np.cross(p, nxt), axis=0)          # twice the area vector
    turns = np.cross(p - np.roll(p, 1, axis=0), nxt - p) @ newell
    scale = float(np.sum(newell * newell))
    return scale == 0.0 or bool(np.all(turns >= -_CONVEX_EPS * scale))


def check_obj(path: str) -> None:
    """ValueError naming the file and line for a face with index 0 or a non-convex polygon."""
    vertices: list[tuple[float, float, float]] = []
    with open(path, encoding="utf-8", errors="replace") as fh:
        text = fh.read().replace("\\\n", " ")        # (a trailing backslash continues a line)
    for number, line in enumerate(text.splitlines(), 1):
        parts = line.split("#", 1)[0].split()   # (trimesh then refuses one after a face)
        if not parts:
            continue
        if parts[0] == "v" and len(parts) >= 4:
            try:
                vertices.append((float(parts[1]), float(parts[2]), float(parts[3])))
            except ValueError:
                vertices.append((np.nan, np.nan, np.nan))
        elif parts[0] == "f":
            where = f"mesh file {path}, line {number}"
            ids = [_index(t, len(vertices), where) for t in parts[1:]]
            if len(ids) > 3 and all(0 <= i < len(vertices) for i in ids):
                if not _convex(np.asarray([vertices[i] for i in ids], np.float64)):
                    raise ValueError(f"{where}: a {len(ids)}-sided face that is not convex "
                                     "(split into triangles from its first corner it would "
                                     "overlap itself); triangulate it in your modeller")
