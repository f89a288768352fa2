"""Face normals, smooth vertex normals and crease-angle normals, differentiable w.r.t. vertices.

- Face normal: `n_f = (v1 - v0) x (v2 - v0) / |...|`; the winding decides the side (CCW seen
  from the front gives the front normal, as `glFrontFace(GL_CCW)` assumes).
- Vertex normal: the normalised weighted sum of the unit normals of the faces around a vertex,
  `n_v = normalize(sum_f w_f n_f)`, with `w_f` the face's corner angle at the vertex
  (`weighting="angle"`, the default; independent of how a surface is triangulated) or twice the
  face's area (`weighting="area"`, i.e. the plain sum of the un-normalised cross products).
- Crease angle: where the angle between the normals of the two faces of an edge exceeds the
  threshold, the faces do not share a normal at that edge's vertices, so the vertex is split.

Zero-area faces have normal 0 (and weight 0): they contribute nothing, and neither values nor
gradients become NaN (all guarded maths is in `_numerics.py`). "Zero" is relative: a face
whose cross product is below `DEGENERATE_EPS` times the dtype's eps times the product of its
two edge lengths (its sine is rounding noise: three numerically collinear vertices) counts as
zero-area; its normal's direction would be noise, and at a collinear corner its angle is pi.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from ._mesh import Mesh
from ._numerics import eps, safe_atan2, safe_norm, safe_normalize
from ._params import _as_float

__all__ = ["face_normals", "vertex_normals", "crease_split", "crease_normals"]

DEGENERATE_EPS = 16.0   # a face is zero-area below this many eps of |e1| |e2| (its sine)


def _unit_face_normals(a, b, c):
    """(unit normals, raw cross products) of the faces; zero for (numerically) zero-area ones."""
    e1, e2 = b - a, c - a
    cross = jnp.cross(e1, e2)
    tol = DEGENERATE_EPS * eps(cross.dtype)
    flat = safe_norm(cross) <= tol * safe_norm(e1) * safe_norm(e2)
    return jnp.where(flat[..., None], 0.0, safe_normalize(cross)), cross


def _corners(vertices, faces):
    v = _as_float(vertices)
    f = jnp.asarray(faces, jnp.int32)
    # (shapes are static, so this holds under jit too: (V, 2) vertices gave a (2,) "normal")
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"vertices {v.shape} and faces {f.shape} must be (V, 3) and (F, 3)")
    return v, f, v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]


@functools.partial(jax.jit, static_argnames=("normalize",))
def face_normals(vertices: Float[ArrayLike, "V 3"], faces: Int[ArrayLike, "F 3"],
                 normalize: bool = True) -> Float[Array, "F 3"]:
    """`(v1 - v0) x (v2 - v0)` per face, unit length when `normalize` (0 for zero-area faces).

    Un-normalised, its length is twice the face's area. (Compiled with `jax.jit`.)
    """
    _, _, a, b, c = _corners(vertices, faces)
    unit, cross = _unit_face_normals(a, b, c)
    return unit if normalize else cross


def _corner_angles(a, b, c):
    """Interior angle of each triangle at each of its three corners, shape (F, 3)."""
    def angle(p, q, r):                      # angle at p between p->q and p->r
        e1, e2 = q - p, r - p
        return safe_atan2(safe_norm(jnp.cross(e1, e2)), jnp.sum(e1 * e2, axis=-1))
    return jnp.stack([angle(a, b, c), angle(b, c, a), angle(c, a, b)], axis=-1)


@functools.partial(jax.jit, static_argnames=("weighting",))
def vertex_normals(vertices: Float[ArrayLike, "V 3"], faces: Int[ArrayLike, "F 3"],
                   weighting: str = "angle") -> Float[Array, "V 3"]:
    """Smooth per-vertex normals: `normalize(sum over faces at v of w_f n_f)`.

    `weighting="angle"` (default): `w_f` is the face's interior angle at the vertex
    (Thuermer & Wuethrich 1998). `weighting="area"`: `w_f n_f` is the un-normalised cross
    product, so larger faces count more. A vertex used by no face (or only by zero-area faces)
    gets the zero normal. (Compiled with `jax.jit`; `weighting` is static.)
    """
    v, f, a, b, c = _corners(vertices, faces)
    unit, cross = _unit_face_normals(a, b, c)
    if weighting == "angle":
        w = _corner_angles(a, b, c)[..., None] * unit[:, None, :]   # (F, 3, 3)
    elif weighting == "area":
        w = jnp.broadcast_to(cross[:, None, :], (f.shape[0], 3, 3))
    else:
        raise ValueError(f"weighting must be 'angle' or 'area', got {weighting!r}")
    acc = jax.ops.segment_sum(w.reshape(-1, 3), f.reshape(-1), num_segments=v.shape[0])
    return safe_normalize(acc)


def _union_find(n: int, p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Component label (smallest member) of each of `n` items joined by the pairs `(p, q)`."""
    labels = np.arange(n)
    if len(p) == 0:
        return labels
    while True:
        m = np.minimum(labels[p], labels[q])
        new = labels.copy()
        np.minimum.at(new, p, m)
        np.minimum.at(new, q, m)
        new = new[new]                       # pointer jumping
        if np.array_equal(new, labels):
            return labels
        labels = new


def crease_split(vertices: Float[ArrayLike, "V 3"], faces: Int[ArrayLike, "F 3"],
                 crease_angle_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Split vertices along creases. Returns `(index, new_faces)` as numpy arrays.

    Two faces sharing an edge share their corners at its two vertices when the angle between
    their face normals is at most `crease_angle_deg`; the corners of a vertex that are joined this
    way (transitively) become one new vertex. The new mesh is `vertices[index]`, `new_faces`, and
    its smooth vertex normals are the crease normals. This decides structure, so it needs
    concrete vertices (call it outside `jit`; then `vertex_normals(vertices[index], new_faces)`
    is differentiable inside). Zero-area faces are joined to nothing. New vertices are numbered
    in the order of the old ones, so a mesh with nothing to split (and no unused vertex) comes
    back with its own numbering.
    """
    if isinstance(vertices, jax.core.Tracer):
        raise ValueError("crease_split decides the mesh's topology and needs concrete vertices, "
                         "got a traced array: call it outside jit/grad and use "
                         "vertex_normals(vertices[index], new_faces) inside")
    given = np.asarray(vertices)
    # ties at the threshold (a box's edges at 90) are decided at the vertices' own precision
    e = float(np.finfo(given.dtype if np.issubdtype(given.dtype, np.floating)
                       else np.float64).eps)
    v = given.astype(np.float64)
    f = np.asarray(faces, np.int64)
    theta = float(crease_angle_deg)
    if not np.isfinite(theta) or not 0.0 <= theta <= 180.0:
        raise ValueError(f"crease_angle_deg must be in [0, 180], got {crease_angle_deg!r}")
    e1, e2 = v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]
    n = np.cross(e1, e2)
    length = np.linalg.norm(n, axis=1)
    good = length > DEGENERATE_EPS * e * np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
    n = np.where(good[:, None], n / np.where(good, length, 1.0)[:, None], 0.0)
    n_faces = len(f)
    # Half-edges: corner k of face i starts edge (f[i,k], f[i,k+1]).
    start = f.reshape(-1)
    end = np.roll(f, -1, axis=1).reshape(-1)
    face_of = np.repeat(np.arange(n_faces), 3)
    corner = np.arange(3 * n_faces)
    corner_end = (face_of * 3 + (corner % 3 + 1) % 3)
    key = np.minimum(start, end) * (len(v) + 1) + np.maximum(start, end)
    order = np.argsort(key, kind="stable")
    bounds = np.flatnonzero(np.r_[True, np.diff(key[order]) != 0, True])
    sizes = np.diff(bounds)
    # All pairs of half-edges on one edge: vectorised for the usual two, looped for more.
    first = order[bounds[:-1][sizes == 2]]
    h1, h2 = [first], [order[bounds[:-1][sizes == 2] + 1]]
    for b, size in zip(bounds[:-1][sizes > 2], sizes[sizes > 2], strict=True):
        g = order[b:b + size]
        x, y = np.triu_indices(size, 1)
        h1.append(g[x])
        h2.append(g[y])
    h1, h2 = np.concatenate(h1), np.concatenate(h2)
    f1, f2 = face_of[h1], face_of[h2]
    cos_t = np.cos(np.deg2rad(theta))
    cos_12 = np.sum(n[f1] * n[f2], axis=1)
    smooth = good[f1] & good[f2] & (f1 != f2) & (cos_12 >= cos_t - DEGENERATE_EPS * e)
    h1, h2 = h1[smooth], h2[smooth]
    # Join the corners of the two faces at each of the edge's two vertices.
    ps, qs = [], []
    for c1 in (corner[h1], corner_end[h1]):
        ps.append(c1)
        qs.append(np.where(start[h2] == start[c1], corner[h2], corner_end[h2]))
    ps, qs = np.concatenate(ps), np.concatenate(qs)
    labels = _union_find(3 * n_faces, ps, qs)
    uniq, group = np.unique(labels, return_inverse=True)
    index = f.reshape(-1)[uniq]
    # Number the new vertices in the order of the old ones (an unsplit mesh whose vertices are
    # all used keeps its numbering; a split vertex's copies are adjacent).
    order = np.lexsort((uniq, index))
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return index[order].astype(np.int32), rank[group].reshape(-1, 3).astype(np.int32)


def crease_normals(mesh: Mesh, crease_angle_deg: float, weighting: str = "angle",
                   return_index: bool = False):
    """A copy of `mesh` split along creases sharper than `crease_angle_deg`, with smooth normals.

    A cube built from 8 shared vertices gets 24 vertices and sharp corners at 30 degrees, and
    stays one smooth blob at 179; a finely tessellated sphere is not split. The normals are
    computed in JAX from `mesh.vertices[index]`, so they are differentiable w.r.t. the vertices.
    With `return_index`, also returns `index` (numpy int32, new vertex -> old vertex), so a
    changed vertex array can be re-gathered as `vertices[index]`. The mesh's own normals are
    ignored.
    """
    index, new_faces = crease_split(mesh.vertices, mesh.faces, crease_angle_deg)
    verts = mesh.vertices[jnp.asarray(index)]
    out = Mesh(vertices=verts, faces=new_faces,
               normals=vertex_normals(verts, new_faces, weighting=weighting))
    return (out, index) if return_index else out
