"""Face normals, vertex normals (angle / area weighted), crease-angle splitting, gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import check_grad

import difflight as dl
from difflight._numerics import safe_atan2

TRI = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 3.0, 0.0]])


def _shared_cube():
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    f = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
    return v, np.array(f)


# --- face normals ---------------------------------------------------------------------------

def test_face_normal_winding_decides_side():
    n = dl.face_normals(TRI, [[0, 1, 2], [0, 2, 1], [1, 2, 0]])
    np.testing.assert_allclose(n, [[0, 0, 1], [0, 0, -1], [0, 0, 1]], atol=1e-15)
    raw = dl.face_normals(TRI, [[0, 1, 2]], normalize=False)
    np.testing.assert_allclose(raw, [[0, 0, 6.0]])            # length = 2 * area (area 3)


def test_face_normals_of_degenerate_faces_are_zero_with_finite_gradients():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 0, 0]])   # collinear and coincident
    faces = jnp.array([[0, 1, 2], [0, 3, 0], [0, 0, 0]])
    n = dl.face_normals(v, faces)
    np.testing.assert_array_equal(n, np.zeros((3, 3)))
    for fun in (jax.jacfwd, jax.jacrev):
        j = jax.jit(fun(lambda x: dl.face_normals(x, faces)))(jnp.asarray(v))
        assert np.all(np.isfinite(j))


def test_face_normals_gradient_matches_finite_differences():
    rng = np.random.default_rng(1)
    v = rng.normal(size=(5, 3))
    faces = jnp.array([[0, 1, 2], [1, 3, 2], [4, 0, 3]])
    check_grad(lambda x: dl.face_normals(x, faces), v, rtol=1e-6, atol=1e-8)
    check_grad(lambda x: dl.face_normals(x, faces, normalize=False), v, rtol=1e-7, atol=1e-9)


# --- vertex normals -------------------------------------------------------------------------

def _normal_error(mesh, weighting):
    n = np.asarray(dl.vertex_normals(mesh.vertices, mesh.faces, weighting=weighting))
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
    return np.max(np.linalg.norm(n - np.asarray(mesh.normals), axis=1))


# Measured max |n - n_exact| at the finer mesh: UV sphere 64 x 32 angle 1.5e-3, area 1.6e-2;
# icosphere level 4 angle 2.6e-3, area 5.9e-3. Tolerances are these plus ~30%.
@pytest.mark.parametrize("weighting,coarse,fine,tol,rate", [
    ("angle", lambda: dl.uv_sphere(1.7, 32, 16), lambda: dl.uv_sphere(1.7, 64, 32), 2e-3, 3.5),
    ("area", lambda: dl.uv_sphere(1.7, 32, 16), lambda: dl.uv_sphere(1.7, 64, 32), 2.1e-2, 1.8),
    ("angle", lambda: dl.icosphere(1.7, 3), lambda: dl.icosphere(1.7, 4), 3.4e-3, 1.8),
    ("area", lambda: dl.icosphere(1.7, 3), lambda: dl.icosphere(1.7, 4), 7.7e-3, 1.8),
])
def test_sphere_vertex_normals_converge_to_analytic(weighting, coarse, fine, tol, rate):
    # Halving the edge length divides the error by `rate` (about 4 for the angle-weighted
    # UV sphere, second order; about 2 otherwise).
    e_coarse, e_fine = _normal_error(coarse(), weighting), _normal_error(fine(), weighting)
    assert e_fine < tol
    assert e_coarse / e_fine > rate


def test_torus_vertex_normals_near_analytic():
    m = dl.torus()
    n = np.asarray(dl.vertex_normals(m.vertices, m.faces))
    assert np.max(np.linalg.norm(n - np.asarray(m.normals), axis=1)) < 1e-2


def test_angle_weighting_is_independent_of_triangulation():
    # The cube from 8 shared corners: each corner touches 3 faces, each with a 90 degree total
    # angle there, but one or two triangles per face depending on the diagonal.
    v, f = _shared_cube()
    n_angle = np.asarray(dl.vertex_normals(v, f, weighting="angle"))
    np.testing.assert_allclose(n_angle, v / np.sqrt(3), atol=1e-12)
    # Area weighting counts a face twice where two of its triangles meet the corner.
    n_area = np.asarray(dl.vertex_normals(v, f, weighting="area"))
    tri_count = np.zeros((8, 3))
    fn = np.asarray(dl.face_normals(v, f))
    for face, nrm in zip(f, fn, strict=True):
        for i in face:
            tri_count[i] += np.abs(nrm)
    want = v * tri_count
    want /= np.linalg.norm(want, axis=1, keepdims=True)
    np.testing.assert_allclose(n_area, want, atol=1e-12)
    assert np.max(np.abs(n_area - n_angle)) > 0.1


def test_vertex_normals_closed_form():
    # Fan around vertex 0: face A (normal +z, angle 90 at v0), face B (normal +x, angle 45).
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 1, 1]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    fn = np.asarray(dl.face_normals(v, f))
    np.testing.assert_allclose(fn, [[0, 0, 1], [1, 0, 0]], atol=1e-15)
    n0 = np.asarray(dl.vertex_normals(v, f))[0]
    want = np.array([np.pi / 4, 0, np.pi / 2])
    np.testing.assert_allclose(n0, want / np.linalg.norm(want), atol=1e-14)
    # Area weighting: areas 0.5 and 0.5.
    n0a = np.asarray(dl.vertex_normals(v, f, weighting="area"))[0]
    np.testing.assert_allclose(n0a, [1 / np.sqrt(2), 0, 1 / np.sqrt(2)], atol=1e-14)
    with pytest.raises(ValueError, match="weighting must be 'angle' or 'area'"):
        dl.vertex_normals(v, f, weighting="mean")


def test_zero_area_faces_contribute_nothing():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0.5, 0, 0], [0, 0, 0]])
    good = np.array([[0, 1, 2]])
    bad = np.array([[0, 1, 2], [0, 3, 1], [0, 4, 4], [4, 0, 3]])     # collinear, point, sliver
    for w in ("angle", "area"):
        a = np.asarray(dl.vertex_normals(v, good, weighting=w))
        b = np.asarray(dl.vertex_normals(v, bad, weighting=w))
        np.testing.assert_array_equal(b[:3], a[:3])
        np.testing.assert_array_equal(b[3:], 0.0)            # used only by zero-area faces
        for fun in (jax.jacfwd, jax.jacrev):
            j = jax.jit(fun(lambda x, w=w: dl.vertex_normals(x, bad, weighting=w)))(jnp.asarray(v))
            assert np.all(np.isfinite(j))


@pytest.mark.parametrize("weighting", ["angle", "area"])
def test_vertex_normals_gradient_matches_finite_differences(weighting):
    rng = np.random.default_rng(2)
    m = dl.icosphere(1.0, 0)
    v = np.asarray(m.vertices) * rng.uniform(0.8, 1.2, (12, 1)) + 0.05 * rng.normal(size=(12, 3))
    check_grad(lambda x: dl.vertex_normals(x, m.faces, weighting=weighting), v,
               rtol=1e-6, atol=1e-8)


def test_vertex_normals_gradient_next_to_a_degenerate_face():
    # A zero-area face (v0, v3, v1 on one line) beside a good one. Where a nudge keeps it
    # degenerate (x of v0, v1, v3, and all of v2) the normals are smooth and AD must equal FD.
    # (A nudge off the line gives the sliver a normal whose sign flips with the nudge's, a
    # kink; there AD returns 0, the degenerate face's contribution, and is only checked finite.)
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0.2, 1, 0.3], [0.5, 0, 0]])
    f = np.array([[0, 1, 2], [0, 3, 1]])
    check_grad(lambda x: dl.vertex_normals(x, f)[:3], v, rtol=1e-6, atol=1e-8,
               columns=[0, 3, 6, 7, 8, 9])
    for fun in (jax.jacfwd, jax.jacrev):
        assert np.all(np.isfinite(jax.jit(fun(lambda x: dl.vertex_normals(x, f)))(jnp.asarray(v))))


# --- safe_atan2 (used by the corner angles) ------------------------------------------------

@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_safe_atan2_degenerate_point(dtype):
    z = jnp.zeros((), dtype)
    assert safe_atan2(z, z) == 0
    g = jax.grad(lambda a: safe_atan2(a[0], a[1]))(jnp.zeros(2, dtype))
    np.testing.assert_array_equal(g, [0, 0])
    # Tiny but representable inputs (squares underflow in float32): still the right angle and
    # the right gradient (d atan2(y, x)/dy = x / (x^2 + y^2) = 1 / x at y = 0).
    t = jnp.asarray(1e-30 if dtype == jnp.float32 else 1e-200, dtype)
    np.testing.assert_allclose(safe_atan2(t, t), np.pi / 4, rtol=1e-6)
    gy = jax.grad(lambda y: safe_atan2(y, t))(jnp.zeros((), dtype))
    np.testing.assert_allclose(gy, 1 / float(t), rtol=1e-5)
    np.testing.assert_allclose(safe_atan2(jnp.asarray(1.0, dtype), jnp.asarray(-1.0, dtype)),
                               3 * np.pi / 4, rtol=1e-6)


# --- crease angle ---------------------------------------------------------------------------

def test_crease_splits_cube_corners():
    v, f = _shared_cube()
    m = dl.Mesh(v, f)
    sharp, index = dl.crease_normals(m, 30.0, return_index=True)
    assert sharp.n_vertices == 24 and sharp.n_faces == 12
    np.testing.assert_array_equal(np.asarray(sharp.vertices), v[index])
    vs, fs, ns = (np.asarray(x) for x in (sharp.vertices, sharp.faces, sharp.normals))
    # Same triangles (same positions, same winding), and each corner's normal is its face's.
    np.testing.assert_array_equal(vs[fs], v[f])
    fn = np.asarray(dl.face_normals(v, f))
    np.testing.assert_allclose(ns[fs], np.repeat(fn[:, None], 3, 1), atol=1e-12)
    smooth, index = dl.crease_normals(m, 179.0, return_index=True)
    assert smooth.n_vertices == 8
    np.testing.assert_array_equal(index, np.arange(8))          # nothing split: same numbering
    np.testing.assert_array_equal(np.asarray(smooth.faces), f)
    np.testing.assert_allclose(np.asarray(smooth.normals), v / np.sqrt(3), atol=1e-12)
    # The threshold is on the dihedral angle between face normals: 90 degrees here.
    assert dl.crease_normals(m, 89.0).n_vertices == 24
    assert dl.crease_normals(m, 91.0).n_vertices == 8


def test_crease_keeps_smooth_surfaces_and_splits_cylinder_rim():
    s = dl.uv_sphere(1.0, 32, 16)
    c = dl.crease_normals(s, 30.0)
    assert c.n_vertices == s.n_vertices
    np.testing.assert_array_equal(np.asarray(c.faces), np.asarray(s.faces))
    np.testing.assert_allclose(c.normals, dl.vertex_normals(s.vertices, s.faces), atol=1e-12)
    # A cylinder welded to shared vertices gets its rims split back (90 degrees there) while
    # the side (11.25 degrees between neighbours at n = 32) stays smooth.
    cyl = dl.cylinder(1.0, 2.0, 32)
    v = np.asarray(cyl.vertices)
    uniq, inv = np.unique(np.round(v, 9), axis=0, return_inverse=True)
    welded = dl.Mesh(uniq, inv.reshape(-1)[np.asarray(cyl.faces)])
    assert welded.n_vertices == 2 * 32 + 2
    split = dl.crease_normals(welded, 30.0)
    assert split.n_vertices == cyl.n_vertices
    vs, ns = np.asarray(split.vertices), np.asarray(split.normals)
    side = np.abs(ns[:, 2]) < 0.5
    np.testing.assert_allclose(ns[side][:, :2], vs[side][:, :2], atol=1e-3)


def test_crease_normals_are_differentiable_through_the_index():
    v, f = _shared_cube()
    rng = np.random.default_rng(3)
    v = v + 0.05 * rng.normal(size=v.shape)
    mesh, index_from_mesh = dl.crease_normals(dl.Mesh(v, f), 30.0, return_index=True)
    index, new_faces = dl.crease_split(v, f, 30.0)
    np.testing.assert_array_equal(index, index_from_mesh)
    np.testing.assert_array_equal(np.asarray(mesh.faces), new_faces)

    def normals(x):
        return dl.vertex_normals(x[index], new_faces)

    np.testing.assert_allclose(normals(jnp.asarray(v)), mesh.normals, atol=1e-14)
    check_grad(normals, v, rtol=1e-6, atol=1e-8)


def test_crease_split_needs_concrete_vertices_and_valid_angle():
    v, f = _shared_cube()
    with pytest.raises(ValueError, match="needs concrete vertices"):
        jax.jit(lambda x: dl.crease_split(x, f, 30.0)[0])(jnp.asarray(v))
    with pytest.raises(ValueError, match=r"crease_angle_deg must be in \[0, 180\]"):
        dl.crease_split(v, f, 200.0)


def test_crease_with_degenerate_and_non_manifold_faces():
    # Three faces on one edge (non-manifold): two coplanar ones join, the upright one splits.
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, -1, 0], [0.5, 0, 1], [0.5, 0, 0]])
    f = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4], [0, 5, 1]])   # last: zero area
    m = dl.crease_normals(dl.Mesh(v, f), 30.0)
    ns, fs = np.asarray(m.normals), np.asarray(m.faces)
    np.testing.assert_allclose(ns[fs[0]], np.tile([0, 0, 1.0], (3, 1)), atol=1e-12)
    np.testing.assert_allclose(ns[fs[1]], np.tile([0, 0, 1.0], (3, 1)), atol=1e-12)
    np.testing.assert_allclose(ns[fs[2]], np.tile([0, -1.0, 0], (3, 1)), atol=1e-12)
    assert fs[0, 0] == fs[1, 1] and fs[0, 0] != fs[2, 0]            # v0 shared by faces 0, 1
    np.testing.assert_array_equal(ns[fs[3]], 0.0)                   # degenerate: isolated
    assert np.all(np.isfinite(ns))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_a_numerically_collinear_face_contributes_nothing(dtype):
    """A T-junction fill A, M = 2A, B = 3A: its cross product is rounding noise, not zero, so
    its "normal" was a random unit vector and, at M, its corner angle pi tilted M's angle-
    weighted normal 62 degrees off the plane."""
    a = np.array([0.1, 0.2, 0.3])
    u = np.cross(a, [0.3, -0.2, 0.5])               # a direction in the plane, across A-B
    v = np.stack([a, 2 * a, 3 * a, 2 * a + u, 2 * a - u])
    plane = np.cross(a, u) / np.linalg.norm(np.cross(a, u))
    faces = np.array([[0, 1, 3], [1, 2, 3], [0, 4, 1], [1, 4, 2], [0, 1, 2]])   # last: A M B
    vv = jnp.asarray(v, dtype)
    fn = np.asarray(dl.face_normals(vv, faces), np.float64)
    np.testing.assert_array_equal(fn[4], 0.0)
    for w in ("angle", "area"):
        n = np.asarray(dl.vertex_normals(vv, faces, weighting=w), np.float64)
        assert abs(abs(float(n[1] @ plane)) - 1.0) < 1e-5, (w, n[1])


@pytest.mark.parametrize("angle", [0.0, 10.0, 37.0, 60.0])
def test_crease_ties_at_the_threshold_follow_the_vertices_precision(angle):
    """A float32 box rotated off the axes has dihedral angles 90 +- 1e-5 degrees: at a
    threshold of exactly 90, every edge is joined (8 vertices), as in float64, not some."""
    v, f = _shared_cube()
    r = np.asarray(dl.rotate(angle, (1.0, 2.0, 0.5)))[:3, :3]
    for dt in (np.float32, np.float64):
        index, _ = dl.crease_split(np.asarray(v @ r.T, dt), f, 90.0)
        assert len(index) == 8, (dt, len(index))
        index, _ = dl.crease_split(np.asarray(v @ r.T, dt), f, 89.9)
        assert len(index) == 24, (dt, len(index))
