"""Mesh, primitives, validate_mesh, Mesh.with_normals / transformed, and mesh files."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

import difflight as dl

# name -> (factory, expected vertex count, face count, Euler characteristic, volume)
PRIMS = {
    "sphere": (lambda: dl.uv_sphere(1.5, 20, 10), 20 * 9 + 2, 2 * 20 * 9, 2,
               4 / 3 * math.pi * 1.5**3),
    "icosphere": (lambda: dl.icosphere(0.5, 2), 162, 320, 2, 4 / 3 * math.pi * 0.5**3),
    "torus": (lambda: dl.torus(), 48 * 24, 2304, 0, 2 * math.pi**2 * 1.0 * 0.4**2),
    "cube": (lambda: dl.cube(3.0), 24, 12, 2, 27.0),
    "cylinder": (lambda: dl.cylinder(0.5, 3.0, 40), 2 * 40 + 2 * 41, 4 * 40, 2,
                 math.pi * 0.25 * 3.0),
}


def _np(mesh):
    return (np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces),
            None if mesh.normals is None else np.asarray(mesh.normals, np.float64))


def _weld(v, f):
    """Faces re-indexed so that vertices at the same position share one index."""
    _, inv = np.unique(np.round(v, 9), axis=0, return_inverse=True)
    return inv.reshape(-1)[f]


def _directed_edges(f):
    return np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])


def _signed_volume(v, f):
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.sum(np.einsum("ij,ij->i", a, np.cross(b, c))) / 6.0)


def _face_normals_np(v, f):
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


@pytest.mark.parametrize("name", list(PRIMS))
def test_primitive_counts_closed_outward(name):
    make, n_v, n_f, euler, volume = PRIMS[name]
    m = make()
    v, f, n = _np(m)
    assert (m.n_vertices, m.n_faces) == (n_v, n_f)
    assert m.faces.dtype == jnp.int32
    # Closed and consistently oriented: every directed edge (after welding equal positions)
    # appears once and its reverse once.
    fw = _weld(v, f)
    e = _directed_edges(fw)
    keys = {tuple(x) for x in e.tolist()}
    assert len(keys) == len(e), "a directed edge appears twice: inconsistent winding"
    assert all((b, a) in keys for a, b in keys), "an edge has only one face: not closed"
    n_welded = len(np.unique(fw))
    assert n_welded - len(e) // 2 + n_f == euler
    # Outward: the divergence theorem gives +volume (a tessellated surface is inside the
    # smooth one, so a little smaller).
    vol = _signed_volume(v, f)
    assert 0.95 * volume < vol <= volume * (1 + 1e-9)
    # Unit vertex normals, on the outside of every face that uses them.
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-6)
    fn = _face_normals_np(v, f)
    assert np.min(np.einsum("fkj,fj->fk", n[f], fn)) > 0.95


def test_torus_defaults_are_the_reference_scene():
    t = dl.torus()
    v, f, n = _np(t)
    assert t.n_faces == 48 * 24 * 2 == 2304
    # R = 1, r = 0.4 about the z axis: distance from the tube's centre circle is r.
    rho = np.hypot(v[:, 0], v[:, 1])
    np.testing.assert_allclose(np.hypot(rho - 1.0, v[:, 2]), 0.4, atol=1e-6)
    # Analytic normal: from the tube centre (cos u, sin u, 0) to the point, over r.
    centre = np.stack([v[:, 0] / rho, v[:, 1] / rho, 0 * rho], -1)
    np.testing.assert_allclose(n, (v - centre) / 0.4, atol=1e-5)


@pytest.mark.parametrize("make,r", [(lambda: dl.uv_sphere(2.0), 2.0),
                                    (lambda: dl.icosphere(2.0, 3), 2.0)])
def test_sphere_vertices_on_sphere_normals_exact(make, r):
    v, f, n = _np(make())
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), r, rtol=1e-6)
    np.testing.assert_allclose(n, v / r, atol=1e-6)


def test_icosphere_counts():
    for s in range(4):
        m = dl.icosphere(1.0, s)
        assert (m.n_vertices, m.n_faces) == (10 * 4**s + 2, 20 * 4**s)


def test_cube_has_sharp_corners():
    v, f, n = _np(dl.cube(2.0))
    assert np.all(np.abs(v) == 1.0)
    # Each vertex normal is one axis, equal to the normal of the faces that use it.
    assert np.all(np.sort(np.abs(n), axis=1) == [0, 0, 1])
    fn = _face_normals_np(v, f)
    np.testing.assert_allclose(n[f], np.repeat(fn[:, None], 3, 1), atol=1e-7)


def test_plane_faces_plus_z():
    m = dl.plane(4.0, 3)
    v, f, n = _np(m)
    assert (m.n_vertices, m.n_faces) == (16, 18)
    assert np.all(v[:, 2] == 0) and v[:, :2].min() == -2 and v[:, :2].max() == 2
    np.testing.assert_allclose(_face_normals_np(v, f), np.tile([0, 0, 1.0], (18, 1)), atol=1e-7)
    np.testing.assert_array_equal(n, np.tile([0, 0, 1.0], (16, 1)))
    a = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])[:, 2] / 2
    assert np.isclose(a.sum(), 16.0)


def test_cylinder_without_caps_is_an_open_tube():
    m = dl.cylinder(1.0, 2.0, 16, caps=False)
    v, f, n = _np(m)
    assert (m.n_vertices, m.n_faces) == (32, 32)
    np.testing.assert_allclose(np.hypot(v[:, 0], v[:, 1]), 1.0, atol=1e-6)
    np.testing.assert_allclose(n[:, :2], v[:, :2], atol=1e-6)
    assert np.min(np.einsum("fkj,fj->fk", n[f], _face_normals_np(v, f))) > 0.95


def test_primitives_table_and_dtype():
    assert set(dl.PRIMITIVES) == {"sphere", "icosphere", "torus", "cube", "plane", "cylinder"}
    assert dl.PRIMITIVES["sphere"] is dl.uv_sphere
    assert dl.torus(dtype=jnp.float32).vertices.dtype == jnp.float32
    assert dl.torus().vertices.dtype == jnp.float64          # the suite runs in x64


@pytest.mark.parametrize("call,match", [
    (lambda: dl.torus(n_major=2), "n_major must be an integer >= 3"),
    # refused before allocating (a MemoryError traceback, or all the machine's memory)
    (lambda: dl.torus(n_major=10 ** 9), "n_major too large: 48,000,000,000 triangles"),
    (lambda: dl.icosphere(subdivisions=50), "subdivisions too large"),
    (lambda: dl.uv_sphere(n_lon=3, n_lat=10 ** 8), "n_lat too large"),
    (lambda: dl.plane(n=10 ** 5), "n too large"),
    (lambda: dl.cylinder(n=10 ** 8), "n too large"),
    (lambda: dl.uv_sphere(n_lat=2.5), "n_lat must be an integer"),
    (lambda: dl.icosphere(subdivisions=-1), "subdivisions"),
    (lambda: dl.cube(0.0), "size must be a finite number > 0"),
    (lambda: dl.cylinder(radius=float("nan")), "radius"),
])
def test_bad_tessellation_parameters(call, match):
    with pytest.raises(ValueError, match=match):
        call()


# --- validation --------------------------------------------------------------------------

def test_validate_mesh_errors():
    v = np.zeros((3, 3))
    with pytest.raises(ValueError, match=r"obj\.json: face index 7 is out of range for 3 vertices"):
        dl.validate_mesh(dl.Mesh(v, [[0, 1, 7]]), "obj.json")
    with pytest.raises(ValueError, match="negative"):
        dl.validate_mesh(dl.Mesh(v, [[0, 1, -1]]))
    with pytest.raises(ValueError, match="no faces"):
        dl.validate_mesh(dl.Mesh(v, np.zeros((0, 3), int)))
    with pytest.raises(ValueError, match="NaN or inf"):
        dl.validate_mesh(dl.Mesh(np.full((3, 3), np.nan), [[0, 1, 2]]))
    m = dl.Mesh(np.eye(3), [[0, 1, 2]])
    assert dl.validate_mesh(m) is m


# --- with_normals / transformed ------------------------------------------------------------

def test_with_normals_variants():
    cube = dl.cube()
    shared = dl.Mesh(*_shared_cube())
    smooth = shared.with_normals()
    np.testing.assert_allclose(np.abs(np.asarray(smooth.normals)), 1 / np.sqrt(3), atol=1e-12)
    sharp = shared.with_normals(crease_angle_deg=30.0)
    assert sharp.n_vertices == 24
    given = cube.with_normals(-np.asarray(cube.normals))
    np.testing.assert_array_equal(np.asarray(given.normals), -np.asarray(cube.normals))
    with pytest.raises(ValueError, match="either normals or crease_angle_deg"):
        cube.with_normals(cube.normals, crease_angle_deg=30.0)


def _shared_cube():
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    f = []
    for a, b, c, d in quads:
        f += [(a, b, c), (a, c, d)]
    f = np.array(f)
    assert _signed_volume(v, f) == pytest.approx(8.0)          # outward CCW
    return v, f


def test_transformed_moves_points_and_normals():
    m = dl.torus(n_major=12, n_minor=8)
    M = dl.translate([1.0, 2.0, 3.0]) @ dl.rotate(30.0, [1.0, 1.0, 0.0]) @ dl.scale([2.0, 0.5, 1.0])
    t = m.transformed(M)
    v, f, n = _np(m)
    vt, ft, nt = _np(t)
    Mn = np.asarray(M)
    np.testing.assert_allclose(vt, v @ Mn[:3, :3].T + Mn[:3, 3], atol=1e-12)
    np.testing.assert_array_equal(ft, f)
    np.testing.assert_allclose(np.linalg.norm(nt, axis=1), 1.0, atol=1e-12)
    # The transformed normals stay perpendicular to transformed tangent directions (edges
    # seen from a vertex are only approximately tangent, so compare with the analytic torus:
    # the exact tangents d/du and d/dv).
    u = np.arctan2(v[:, 1], v[:, 0])
    tan_u = np.stack([-np.sin(u), np.cos(u), 0 * u], -1)
    tan_v = np.cross(n, tan_u)
    for tan in (tan_u, tan_v):
        np.testing.assert_allclose(np.einsum("ij,ij->i", tan @ Mn[:3, :3].T, nt), 0, atol=1e-12)
    with pytest.raises(ValueError, match="4x4"):
        m.transformed(np.eye(3))


# --- mesh files -----------------------------------------------------------------------------

QUAD_V = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"


def test_load_obj_with_normals_uses_them(tmp_path):
    p = tmp_path / "quad.obj"
    # File normals deliberately not the geometric ones (and not unit): they must be kept.
    p.write_text(QUAD_V + "vn 0 0.6 0.8\nvn 0 0 -2\nf 1//1 2//1 3//1\nf 1//2 3//2 4//2\n")
    m = dl.load_mesh(p)
    v, f, n = _np(m)
    assert m.n_faces == 2
    corner_n = n[f]
    np.testing.assert_allclose(corner_n[0], np.tile([0, 0.6, 0.8], (3, 1)), atol=1e-12)
    np.testing.assert_allclose(corner_n[1], np.tile([0, 0, -1.0], (3, 1)), atol=1e-12)
    np.testing.assert_allclose(v[f[1]], [[0, 0, 0], [1, 1, 0], [0, 1, 0]])


def test_load_obj_without_normals_computes_smooth_ones(tmp_path):
    p = tmp_path / "tent.obj"
    # Two faces folded 90 degrees along the x axis.
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 4 2\n")
    v, f, n = _np(dl.load_mesh(p))
    # Face normals +z (face 1 2 3) and +y (face 1 4 2); both have equal angles at vertices
    # 1 and 2, so their normal is the bisector whichever weighting.
    for i in (0, 1):
        np.testing.assert_allclose(n[i], [0, 1 / np.sqrt(2), 1 / np.sqrt(2)], atol=1e-12)
    np.testing.assert_allclose(n[2], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(n[3], [0, 1, 0], atol=1e-12)


def test_obj_polygon_is_triangulated(tmp_path):
    p = tmp_path / "quad.obj"
    p.write_text(QUAD_V + "f 1 2 3 4\n")
    m = dl.load_mesh(p)
    v, f, _ = _np(m)
    assert m.n_faces == 2
    assert np.allclose(_face_normals_np(v, f), [0, 0, 1])


@pytest.mark.parametrize("ext", ["obj", "ply", "stl"])
def test_save_load_round_trip(tmp_path, ext):
    m = dl.torus(n_major=10, n_minor=6)
    p = tmp_path / f"t.{ext}"
    dl.save_mesh(m, p)
    back = dl.load_mesh(p)
    v, f, n = _np(m)
    vb, fb, nb = _np(back)
    assert back.n_faces == m.n_faces
    # Compare per corner (STL stores every triangle with its own three vertices).
    np.testing.assert_allclose(vb[fb], v[f], atol=1e-6)
    if ext == "stl":
        # STL has no vertex normals: computed from unshared vertices they are the face normals.
        np.testing.assert_allclose(nb[fb], np.repeat(_face_normals_np(v, f)[:, None], 3, 1),
                                   atol=1e-5)
    else:
        np.testing.assert_allclose(nb[fb], n[f], atol=1e-6)   # the analytic normals survive


def test_ply_with_normals(tmp_path):
    p = tmp_path / "n.ply"
    p.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                 "property float z\nproperty float nx\nproperty float ny\nproperty float nz\n"
                 "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
                 "0 0 0 1 0 0\n1 0 0 0 1 0\n0 1 0 0 0 1\n3 0 1 2\n")
    _, _, n = _np(dl.load_mesh(p))
    np.testing.assert_allclose(n, np.eye(3), atol=1e-12)


def test_load_mesh_bad_files(tmp_path):
    with pytest.raises(ValueError, match="not found"):
        dl.load_mesh(tmp_path / "missing.obj")
    p = tmp_path / "points.obj"
    p.write_text("v 0 0 0\nv 1 0 0\n")
    with pytest.raises(ValueError, match=r"points\.obj has no faces"):
        dl.load_mesh(p)
    p = tmp_path / "bad.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    with pytest.raises(ValueError, match=r"bad\.obj"):
        dl.load_mesh(p)
    p = tmp_path / "junk.xyzzy"
    p.write_bytes(b"\x00\x01junk")
    with pytest.raises(ValueError, match=r"junk\.xyzzy could not be read"):
        dl.load_mesh(p)


def test_save_mesh_is_atomic_and_checks(tmp_path):
    p = tmp_path / "t.obj"
    dl.save_mesh(dl.cube(), p)
    assert [x.name for x in tmp_path.iterdir()] == ["t.obj"]          # no temporary left
    with pytest.raises(ValueError, match="out of range"):
        dl.save_mesh(dl.Mesh(np.zeros((3, 3)), [[0, 1, 3]]), tmp_path / "u.obj")
    with pytest.raises(ValueError, match="does not exist"):
        dl.save_mesh(dl.cube(), tmp_path / "nope" / "c.obj")
    assert sorted(x.name for x in tmp_path.iterdir()) == ["t.obj"]


def test_a_scene_refuses_an_object_without_faces():
    """An empty mesh made in code (files are checked by validate_mesh) used to fail deep in
    the rasteriser (IndexError / TypeError from a gather); the Scene names it instead."""
    good = dl.Object(dl.uv_sphere(1.0, 6, 4))
    empty = dl.Object(dl.Mesh(np.zeros((3, 3)), np.zeros((0, 3), int)))
    cam = dl.Camera.look_at((0.0, -3.0, 2.5))
    with pytest.raises(ValueError, match=r"objects\[1\]\.mesh has no faces"):
        dl.Scene(objects=[good, empty], lights=[], camera=cam, width=8, height=8)
    no_verts = dl.Object(dl.Mesh(np.zeros((0, 3)), np.zeros((1, 3), int)))
    with pytest.raises(ValueError, match=r"objects\[0\]\.mesh has faces but no vertices"):
        dl.Scene(objects=[no_verts], lights=[], camera=cam, width=8, height=8)


def test_rotate_about_a_zero_axis_is_the_identity():
    """As Mesa's glRotate; the formula gave cos(angle) I (a mesh collapsed to a point at 90)."""
    for angle in (30.0, 90.0, 180.0):
        np.testing.assert_array_equal(np.asarray(dl.rotate(angle, (0.0, 0.0, 0.0))), np.eye(4))
    np.testing.assert_allclose(np.asarray(dl.rotate(90.0, (0.0, 0.0, 2.0)))[:3, :3],
                               [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-7)


def test_silent_truncations_are_refused():
    with pytest.raises(ValueError, match="ring torus needs minor_radius < major_radius"):
        dl.torus(1.0, 1.0)
    with pytest.raises(ValueError, match="dtype must be a floating-point type"):
        dl.cylinder(1.0, 2.0, 8, dtype=np.int32)
    with pytest.raises(ValueError, match="non-integer values"):
        dl.Mesh(np.eye(3), [[0, 1, 2.7]])
    with pytest.raises(ValueError, match="beyond int32's range"):
        dl.Mesh(np.eye(3), np.array([[0, 1, 2 ** 32 + 2]], np.int64))
    np.testing.assert_array_equal(np.asarray(dl.Mesh(np.eye(3), [[0, 1, 2.0]]).faces),
                                  [[0, 1, 2]])


def test_obj_face_checks(tmp_path):
    p = tmp_path / "zero.obj"
    p.write_text(QUAD_V + "f 0 1 2\n")
    with pytest.raises(ValueError, match=r"line 5: vertex index 0; OBJ counts vertices from 1"):
        dl.load_mesh(p)
    # a concave pentagon (CCW): trimesh's fan from corner 1 overlaps itself
    p = tmp_path / "concave.obj"
    p.write_text("v 0 0 0\nv 2 0 0\nv 2 2 0\nv 1 0.5 0\nv 0 2 0\nf 1 2 3 4 5\n")
    with pytest.raises(ValueError, match="line 6: a 5-sided face that is not convex"):
        dl.load_mesh(p)
    p = tmp_path / "convex.obj"                      # the same with the dent pushed out
    p.write_text("v 0 0 0\nv 2 0 0\nv 2 2 0\nv 1 2.5 0\nv 0 2 0\nf 1 2 3 4 5\nf -3 -2 -1\n")
    assert dl.load_mesh(p).n_faces == 4


def test_obj_normals_are_smooth_across_uv_seams_and_materials(tmp_path):
    """trimesh splits an OBJ vertex per texture coordinate and per material; the computed
    normals were one-sided there (a shading crease not in the geometry)."""
    body = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nvt 0 0\nvt 1 0\nvt 0 1\nvt 1 1\n"
    for name, faces in [("mtl", "usemtl a\nf 1 2 3\nusemtl b\nf 1 4 2\n"),
                        ("seam", "f 1/1 2/2 3/3\nf 1/4 4/3 2/1\n")]:
        p = tmp_path / f"{name}.obj"
        p.write_text(body + faces)
        v, f, n = _np(dl.load_mesh(p))
        fold = np.flatnonzero(np.all(v == [1.0, 0.0, 0.0], axis=1))
        assert len(fold) >= 1
        for i in fold:
            np.testing.assert_allclose(n[i], [0, 1 / np.sqrt(2), 1 / np.sqrt(2)], atol=1e-6)


def test_mirrored_gltf_node_keeps_faces_outward(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    sph = trimesh.creation.icosphere(subdivisions=1)
    _ = sph.vertex_normals
    sc = trimesh.Scene()
    sc.add_geometry(sph, node_name="n", geom_name="g", transform=np.diag([-1.0, 1, 1, 1]))
    p = tmp_path / "m.glb"
    sc.export(str(p))
    v, f, n = _np(dl.load_mesh(p))
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    assert np.all(np.einsum("ij,ij->i", np.cross(b - a, c - a), a + b + c) > 0)
    assert np.all(np.einsum("ij,ij->i", n, v) > 0)


def test_non_finite_file_normals_are_refused(tmp_path):
    p = tmp_path / "inf.obj"
    p.write_text(QUAD_V + "vn inf 0 0\nvn 0 0 1\nf 1//1 2//2 3//2\n")
    with pytest.raises(ValueError, match="non-finite normals"):
        dl.load_mesh(p)
