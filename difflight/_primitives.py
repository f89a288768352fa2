"""Tessellated primitives: UV sphere, icosphere, torus, cube, plane, cylinder.

Every primitive returns a `Mesh` whose faces are counter-clockwise seen from outside (so GL's
default `glFrontFace(GL_CCW)` sees the outside as the front) and whose per-vertex normals are
unit and point outward. Normals are analytic where the surface has one (sphere, torus, cylinder
side); the cube and the cylinder caps have their own vertices per face, so their edges stay sharp.

The geometry is built with numpy (it is not differentiated: the tessellation is structure) and
converted to JAX's default float dtype; pass `dtype=jnp.float64` for double precision.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ._mesh import Mesh

__all__ = ["uv_sphere", "icosphere", "torus", "cube", "plane", "cylinder", "PRIMITIVES"]


def _check_count(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or int(value) != value or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


MAX_FACES = 1 << 25   # 33,554,432 triangles: about 0.9 GB of float32 vertices, normals, faces


def _check_faces(count: int, name: str) -> None:
    """Refuse a tessellation of more than MAX_FACES triangles before allocating it (a torus
    of 10^9 segments gave NumPy's MemoryError traceback; an icosphere of 50 subdivisions ran
    the machine out of memory). `name`: the count to blame."""
    if count > MAX_FACES:
        text = f"{count:,}" if count < 10 ** 15 else f"{float(count):.3g}"
        raise ValueError(f"{name} too large: {text} triangles, more than difflight's limit of "
                         f"{MAX_FACES:,}; give a smaller {name}")


def _check_size(name: str, value) -> float:
    v = float(value)
    if not np.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return v


def _mesh(vertices, faces, normals, dtype) -> Mesh:
    dt = jnp.result_type(float) if dtype is None else dtype
    if not jnp.issubdtype(dt, jnp.floating):
        # (an integer dtype truncated the coordinates and normals: a different shape)
        raise ValueError(f"dtype must be a floating-point type (jnp.float32 or jnp.float64), "
                         f"got {np.dtype(dt).name}")
    # Cast with NumPy first: handing JAX an array of the final dtype needs no eager XLA
    # conversion (which would compile one small program per new mesh shape).
    np_dt = np.dtype(jnp.dtype(dt))
    return Mesh(vertices=jnp.asarray(np.asarray(vertices, np_dt), dt),
                faces=np.asarray(faces, np.int32),
                normals=jnp.asarray(np.asarray(normals, np_dt), dt))


def _grid_quads(rows: int, cols: int, index, wrap_cols: bool, wrap_rows: bool = False):
    """Two triangles per grid quad `(i, j) (i+1, j) (i+1, j+1) (i, j+1)`, CCW when the
    row direction crossed with the column direction points to the front."""
    n_i = rows if wrap_rows else rows - 1
    n_j = cols if wrap_cols else cols - 1
    i, j = np.meshgrid(np.arange(n_i), np.arange(n_j), indexing="ij")
    i, j = i.ravel(), j.ravel()
    i1 = (i + 1) % rows
    j1 = (j + 1) % cols
    a, b, c, d = index(i, j), index(i1, j), index(i1, j1), index(i, j1)
    return np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)])


def uv_sphere(radius: float = 1.0, n_lon: int = 32, n_lat: int = 16, *, dtype=None) -> Mesh:
    """A latitude-longitude sphere centred at the origin, poles on the z axis (gluSphere-like).

    `n_lon` segments around z, `n_lat` bands from pole to pole; one vertex per pole, so there are
    `n_lon (n_lat - 1) + 2` vertices and `2 n_lon (n_lat - 1)` triangles. Normals are exact:
    `n = p / radius`.
    """
    radius = _check_size("radius", radius)
    n_lon = _check_count("n_lon", n_lon, 3)
    n_lat = _check_count("n_lat", n_lat, 2)
    _check_faces(2 * n_lon * (n_lat - 1), "n_lon" if n_lon >= n_lat else "n_lat")
    theta = np.pi * np.arange(1, n_lat) / n_lat           # polar angle of the inner rings
    phi = 2 * np.pi * np.arange(n_lon) / n_lon
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    ring = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
    n = np.concatenate([[[0.0, 0.0, 1.0]], ring.reshape(-1, 3), [[0.0, 0.0, -1.0]]])
    north, south = 0, len(n) - 1

    def idx(i, j):
        return 1 + i * n_lon + j

    rings = n_lat - 1
    faces = [_grid_quads(rings, n_lon, idx, wrap_cols=True)] if rings > 1 else []
    j = np.arange(n_lon)
    j1 = (j + 1) % n_lon
    faces.append(np.stack([np.full(n_lon, north), idx(0, j), idx(0, j1)], -1))
    faces.append(np.stack([np.full(n_lon, south), idx(rings - 1, j1), idx(rings - 1, j)], -1))
    return _mesh(radius * n, np.concatenate(faces), n, dtype)


_PHI = (1.0 + 5.0 ** 0.5) / 2.0
_ICO_V = np.array([[-1, _PHI, 0], [1, _PHI, 0], [-1, -_PHI, 0], [1, -_PHI, 0],
                   [0, -1, _PHI], [0, 1, _PHI], [0, -1, -_PHI], [0, 1, -_PHI],
                   [_PHI, 0, -1], [_PHI, 0, 1], [-_PHI, 0, -1], [-_PHI, 0, 1]], float)
_ICO_F = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11],
                   [1, 5, 9], [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8],
                   [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
                   [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], np.int64)


def icosphere(radius: float = 1.0, subdivisions: int = 2, *, dtype=None) -> Mesh:
    """A geodesic sphere: an icosahedron whose triangles are split in four `subdivisions` times,
    the new vertices pushed onto the sphere. `20 * 4**subdivisions` triangles,
    `10 * 4**subdivisions + 2` vertices, every vertex shared; exact normals `n = p / radius`."""
    radius = _check_size("radius", radius)
    subdivisions = _check_count("subdivisions", subdivisions, 0)
    _check_faces(20 * 4 ** min(subdivisions, 64), "subdivisions")
    verts = _ICO_V / np.linalg.norm(_ICO_V, axis=1, keepdims=True)
    faces = _ICO_F
    for _ in range(subdivisions):
        edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), 1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        mid = verts[uniq[:, 0]] + verts[uniq[:, 1]]
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = len(verts) + inv.reshape(3, -1)              # midpoints of edges 01, 12, 20
        verts = np.concatenate([verts, mid])
        a, b, c = faces[:, 0], faces[:, 1], faces[:, 2]
        m01, m12, m20 = m[0], m[1], m[2]
        faces = np.concatenate([np.stack([a, m01, m20], -1), np.stack([b, m12, m01], -1),
                                np.stack([c, m20, m12], -1), np.stack([m01, m12, m20], -1)])
    return _mesh(radius * verts, faces, verts, dtype)


def torus(major_radius: float = 1.0, minor_radius: float = 0.4, n_major: int = 48,
          n_minor: int = 24, *, dtype=None) -> Mesh:
    """A ring torus about the z axis: `p = ((R + r cos v) cos u, (R + r cos v) sin u, r sin v)`.

    `n_major` segments around z (u), `n_minor` around the tube (v): `n_major n_minor` vertices
    and `2 n_major n_minor` triangles (the defaults give 2,304, the "torus-256" scene). Normals
    are exact: `n = (cos v cos u, cos v sin u, sin v)`.
    """
    major_radius = _check_size("major_radius", major_radius)
    minor_radius = _check_size("minor_radius", minor_radius)
    if minor_radius >= major_radius:
        # (a horn or spindle torus: the tube passes through the axis, faces fold inside out)
        raise ValueError(f"a ring torus needs minor_radius < major_radius, got {minor_radius!r} "
                         f">= {major_radius!r}")
    n_major = _check_count("n_major", n_major, 3)
    n_minor = _check_count("n_minor", n_minor, 3)
    _check_faces(2 * n_major * n_minor, "n_major" if n_major >= n_minor else "n_minor")
    u = 2 * np.pi * np.arange(n_major) / n_major
    v = 2 * np.pi * np.arange(n_minor) / n_minor
    uu, vv = np.meshgrid(u, v, indexing="ij")
    n = np.stack([np.cos(vv) * np.cos(uu), np.cos(vv) * np.sin(uu), np.sin(vv)], -1)
    ring = np.stack([np.cos(uu), np.sin(uu), np.zeros_like(uu)], -1)
    p = major_radius * ring + minor_radius * n

    def idx(i, j):
        return i * n_minor + j

    # d/du x d/dv points outward, with i along u and j along v.
    faces = _grid_quads(n_major, n_minor, idx, wrap_cols=True, wrap_rows=True)
    return _mesh(p.reshape(-1, 3), faces, n.reshape(-1, 3), dtype)


def cube(size: float = 2.0, *, dtype=None) -> Mesh:
    """An axis-aligned cube centred at the origin with edge `size` (default: [-1, 1]^3).

    24 vertices (4 per face, each with the face's normal) and 12 triangles, so the corners stay
    sharp under Gouraud and Phong shading, as a GL program that sends per-face normals.
    """
    h = _check_size("size", size) / 2.0
    verts, normals, faces = [], [], []
    for axis in range(3):
        for sign in (1.0, -1.0):
            nrm = np.zeros(3)
            nrm[axis] = sign
            t1 = np.zeros(3)
            t1[(axis + 1) % 3] = 1.0
            t2 = np.cross(nrm, t1)                        # t1 x t2 = nrm: CCW from outside
            base = len(verts)
            for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                verts.append(h * (nrm + a * t1 + b * t2))
                normals.append(nrm)
            faces += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
    return _mesh(np.array(verts), np.array(faces), np.array(normals), dtype)


def plane(size: float = 2.0, n: int = 1, *, dtype=None) -> Mesh:
    """A square in z = 0 facing +z, `[-size/2, size/2]^2`, split into `n x n` quads
    (`(n+1)^2` vertices, `2 n^2` triangles, CCW seen from +z, normals +z)."""
    h = _check_size("size", size) / 2.0
    n = _check_count("n", n, 1)
    _check_faces(2 * n * n, "n")
    t = np.linspace(-h, h, n + 1)
    x, y = np.meshgrid(t, t, indexing="ij")
    p = np.stack([x, y, np.zeros_like(x)], -1).reshape(-1, 3)

    def idx(i, j):
        return i * (n + 1) + j

    faces = _grid_quads(n + 1, n + 1, idx, wrap_cols=False)   # x cross y = +z
    normals = np.tile([0.0, 0.0, 1.0], (len(p), 1))
    return _mesh(p, faces, normals, dtype)


def cylinder(radius: float = 1.0, height: float = 2.0, n: int = 32, caps: bool = True, *,
             dtype=None) -> Mesh:
    """A cylinder about the z axis from `z = -height/2` to `height/2` (gluCylinder-like).

    The side has `2 n` vertices with exact radial normals `(cos phi, sin phi, 0)` and `2 n`
    triangles; with `caps`, each cap adds its own centre and `n` rim vertices with normal +-z
    and `n` triangles, so the rim stays sharp (`4 n` triangles in all).
    """
    radius = _check_size("radius", radius)
    h = _check_size("height", height) / 2.0
    n = _check_count("n", n, 3)
    _check_faces(4 * n, "n")
    phi = 2 * np.pi * np.arange(n) / n
    rim = np.stack([np.cos(phi), np.sin(phi), np.zeros(n)], -1)
    zs = np.array([-h, h])
    p = radius * rim[None] + zs[:, None, None] * np.array([0.0, 0.0, 1.0])
    verts = [p.reshape(-1, 3)]
    normals = [np.tile(rim, (2, 1))]

    def idx(j, i):                                        # j around, i = 0 bottom / 1 top
        return i * n + j

    faces = [_grid_quads(n, 2, idx, wrap_cols=False, wrap_rows=True)]  # d/dphi x d/dz outward
    if caps:
        j = np.arange(n)
        j1 = (j + 1) % n
        for sign in (-1.0, 1.0):
            base = sum(len(v) for v in verts)
            centre = np.array([[0.0, 0.0, sign * h]])
            verts.append(np.concatenate([centre, radius * rim + centre]))
            normals.append(np.tile([0.0, 0.0, sign], (n + 1, 1)))
            c = np.full(n, base)
            if sign > 0:
                faces.append(np.stack([c, base + 1 + j, base + 1 + j1], -1))
            else:
                faces.append(np.stack([c, base + 1 + j1, base + 1 + j], -1))
    return _mesh(np.concatenate(verts), np.concatenate(faces), np.concatenate(normals), dtype)


PRIMITIVES = {
    "sphere": uv_sphere,
    "icosphere": icosphere,
    "torus": torus,
    "cube": cube,
    "plane": plane,
    "cylinder": cylinder,
}
"""Scene files name primitives by these keys: `{"primitive": "torus", "n_major": 48, ...}`."""
