"""Rasteriser rules: fill convention, degenerate input, near-plane clipping, soft -> hard,
weights, supersampling, perspective-correct interpolation, re-shading and trace counts."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import cast_floats

import difflight as dl

LIGHT = dl.Light.point((0.5, -1.0, 3.0), diffuse=(1.0, 1.0, 1.0, 1.0),
                       specular=(1.0, 1.0, 1.0, 1.0))
MAT = dl.Material(diffuse=(0.6, 0.5, 0.4, 1.0), specular=(0.4, 0.4, 0.4, 1.0), shininess=10.0)


def pixel_camera(w, h):
    """Ortho camera whose object x, y are window coordinates (pixel centres at i + 0.5)."""
    return dl.Camera(view=jnp.eye(4), projection=dl.ortho(0.0, w, 0.0, h, -10.0, 10.0))


def tri_scene(vertices, faces, w=8, h=8, mode="hard", **raster):
    mesh = dl.Mesh(vertices=jnp.asarray(vertices, jnp.float64), faces=np.asarray(faces),
                   normals=jnp.tile(jnp.asarray([[0.0, 0.0, 1.0]]), (len(vertices), 1)))
    return dl.Scene(objects=[dl.Object(mesh, material=MAT, shading="gouraud")],
                    lights=[LIGHT], camera=pixel_camera(w, h), width=w, height=h,
                    raster=dl.RasterSettings(mode=mode, **raster))


def coverage(scene):
    return np.asarray(dl.rasterize(scene).coverage)


# --- GL's fill rule -------------------------------------------------------------------------

def test_pixel_centres_on_a_shared_diagonal_are_covered_exactly_once():
    # A square split along its diagonal, with every corner and the whole diagonal on pixel
    # centres (i + 0.5, i + 0.5): each centre is covered by exactly one of the two triangles.
    n = 8
    lo, hi = 0.5, n - 0.5
    v = [(lo, lo, 0.0), (hi, lo, 0.0), (hi, hi, 0.0), (lo, hi, 0.0)]
    a = coverage(tri_scene(v, [(0, 1, 2)], n, n))
    b = coverage(tri_scene(v, [(0, 2, 3)], n, n))
    both = coverage(tri_scene(v, [(0, 1, 2), (0, 2, 3)], n, n))
    # interior diagonal centres (i + .5, i + .5), i = 1 .. n-2; row 0 is the top of the image
    diag = np.array([[r == n - 1 - c and 0 < c < n - 1 for c in range(n)] for r in range(n)])
    assert np.all(a[diag] + b[diag] == 1.0)
    np.testing.assert_array_equal(a + b, both)
    assert set(np.unique(a + b)) <= {0.0, 1.0}
    # Mesa's rule (top-left in its y-down memory order): the left column (x = 0.5) and the
    # bottom row (window y = 0.5, the image's last row) are inside, the right column and the
    # top row (edges through centres too) are not.
    assert both[:, 0][1:].all() and both[-1, :-1].all()
    assert not both[:, -1].any() and not both[0, :].any()


def test_fan_around_a_pixel_centre_covers_it_once():
    # Eight triangles around the centre (8.5, 8.5), with spokes through pixel centres. The
    # image is 16 wide so that window coordinates are exact (no rounding in glOrtho's scale).
    c = (8.5, 8.5, 0.0)
    ring = [(8.5 + dx, 8.5 + dy, 0.0) for dx, dy in
            [(3, 0), (3, 3), (0, 3), (-3, 3), (-3, 0), (-3, -3), (0, -3), (3, -3)]]
    total = np.zeros((16, 16))
    for k in range(8):
        v = [c, ring[k], ring[(k + 1) % 8]]
        total += coverage(tri_scene(v, [(0, 1, 2)], 16, 16))
    assert set(np.unique(total)) <= {0.0, 1.0}
    assert total[16 - 1 - 8, 8] == 1.0       # the centre pixel (row from the top)
    # the 7 x 7 centres of the square [5.5, 11.5]^2 minus its right column and top row
    assert total.sum() == 36
    assert total[5:11, 5:11].all()


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_a_triangle_listed_twice_once_reversed_keeps_the_first_copy(dtype):
    """Exported "double-sided" meshes list each triangle twice, the second time reversed. The
    copies' depths must tie exactly, so draw order keeps the first. Before, the depth was
    summed in each copy's own corner order and the reversed copy won 179 of 680 pixels by
    rounding."""
    m = dl.torus(1.0, 0.4, 16, 8, dtype=dtype)
    f = np.asarray(m.faces)
    mesh = dl.Mesh(m.vertices, np.concatenate([f, f[:, ::-1]]))
    sc = dl.Scene(objects=[dl.Object(mesh, shading="flat")], lights=[dl.Light()],
                  camera=dl.Camera.look_at((0.0, -3.0, 2.5)), width=40, height=40,
                  light_model=dl.LightModel(two_side=True),
                  raster=dl.RasterSettings(mode="hard"))
    ids = np.asarray(dl.rasterize(sc).face[..., 0])
    assert (ids >= 0).sum() > 400
    assert not (ids >= f.shape[0]).any()
    # and a rotation of a face's list (the same winding) changes nothing either
    rot = dl.Mesh(m.vertices, np.concatenate([f, np.roll(f, 1, axis=1)]))
    ids = np.asarray(dl.rasterize(eqx.tree_at(lambda s: s.objects[0].mesh, sc, rot))
                     .face[..., 0])
    assert not (ids >= f.shape[0]).any()


def test_clockwise_triangle_and_culling():
    v = [(1.0, 1.0, 0.0), (7.0, 1.0, 0.0), (1.0, 7.0, 0.0)]
    ccw, cw = [(0, 1, 2)], [(0, 2, 1)]
    assert coverage(tri_scene(v, ccw, cull="back")).sum() > 0
    assert coverage(tri_scene(v, cw, cull="back")).sum() == 0
    assert coverage(tri_scene(v, cw, cull="back", front_face="cw")).sum() > 0
    assert coverage(tri_scene(v, ccw, cull="front_and_back")).sum() == 0
    fr = dl.rasterize(tri_scene(v, cw))
    assert not np.asarray(fr.front_facing)[np.asarray(fr.face) >= 0].any()


# --- degenerate input -------------------------------------------------------------------------

DEGENERATE = [
    [(1.0, 1.0, 0.0), (6.0, 6.0, 0.0), (3.5, 3.5, 0.0)],     # collinear
    [(2.0, 2.0, 0.0), (2.0, 2.0, 0.0), (6.0, 1.0, 0.0)],     # two equal corners
    [(3.3, 3.3, 0.0), (3.3, 3.3, 0.0), (3.3, 3.3, 0.0)],     # a point
    [(1.0, 4.0, -1.0), (7.0, 4.0, -1.0), (4.0, 4.0, 1.0)],   # edge-on: in a plane y = 4
]


@pytest.mark.parametrize("mode", ["hard", "soft"])
def test_degenerate_edge_on_and_behind_the_eye_triangles_are_harmless(mode):
    # Under a perspective camera at z = 3: the four degenerate/edge-on triangles, one with a
    # vertex behind the eye and one with a vertex exactly in the eye plane (w = 0), beside a
    # proper triangle; all in one mesh, values and vertex gradients under jit(value_and_grad)
    # (the traced path: fallback binning plan, every candidate slot).
    cam = dl.Camera.look_at((4.0, 4.0, 3.0), (4.0, 4.0, 0.0), (0.0, 1.0, 0.0), fovy=90.0)
    behind = [(3.0, 3.0, 0.0), (5.0, 3.0, 0.0), (4.0, 5.0, 5.0)]
    at_eye = [(3.0, 3.0, 0.0), (5.0, 3.0, 0.0), (4.0, 4.0, 3.0)]
    good = [(5.0, 5.0, 0.0), (7.0, 5.0, 0.0), (5.0, 7.0, 0.0)]
    tris = DEGENERATE + [behind, at_eye, good]
    v = jnp.asarray(sum(tris, []))
    faces = np.asarray([(3 * k, 3 * k + 1, 3 * k + 2) for k in range(len(tris))])
    bad = np.arange(len(tris) - 1)

    def scene(verts):
        mesh = dl.Mesh(vertices=verts, faces=faces,
                       normals=jnp.tile(jnp.asarray([[0.0, 0.0, 1.0]]), (len(verts), 1)))
        return dl.Scene(objects=[dl.Object(mesh, material=MAT, shading="phong")],
                        lights=[LIGHT], camera=cam, width=16, height=16,
                        raster=dl.RasterSettings(mode=mode, sigma=0.5, gamma=1e-2))

    def loss(verts):
        frags = dl.rasterize(scene(verts))
        return jnp.sum(dl.shade_fragments(scene(verts), frags) ** 2), frags.face

    (val, face), g = jax.jit(jax.value_and_grad(loss, has_aux=True))(v)
    face = np.asarray(face)
    assert not np.isin(face, bad).any()                      # never a candidate
    assert np.isin(face, [len(tris) - 1]).any()              # the good one is drawn
    assert np.isfinite(float(val)) and np.all(np.isfinite(np.asarray(g)))
    assert np.all(np.asarray(g)[:3 * len(bad)] == 0.0)       # and they do not contribute


def test_triangle_through_the_near_plane_is_clipped_per_fragment():
    # A floor from in front of the near plane (0 < w < near) to far away: the part closer than
    # near is cut, exactly as GL clips it (compared with the eye-space depth of each sample).
    near = 0.5
    cam = dl.Camera.look_at((0.0, -1.0, 0.3), (0.0, 2.0, 0.0), (0.0, 0.0, 1.0), fovy=90.0,
                            near=near, far=20.0)
    mesh = dl.plane(8.0, 4)
    scene = dl.Scene(objects=[dl.Object(mesh, material=MAT, transform=dl.translate((0, 3, 0)))],
                     lights=[LIGHT], camera=cam, width=24, height=24,
                     raster=dl.RasterSettings(mode="hard"))
    fr = dl.rasterize(scene)
    cov = np.asarray(fr.coverage)
    assert 0 < cov.mean() < 1
    # every covered sample's eye depth is >= near
    verts = np.asarray(mesh.vertices) + [0, 3, 0]
    eye = verts @ np.asarray(cam.view)[:3, :3].T + np.asarray(cam.view)[:3, 3]
    f = np.asarray(mesh.faces)[np.asarray(fr.face[..., 0])]
    p = np.einsum("hwk,hwkc->hwc", np.asarray(fr.bary[..., 0, :]), eye[f])
    assert np.all(-p[..., 2][cov > 0] >= near * (1 - 1e-9))
    assert np.isfinite(np.asarray(dl.render(scene))).all()


@pytest.mark.parametrize("mode", ["hard", "soft"])
def test_a_far_quad_at_a_large_depth_to_near_ratio_has_no_holes(mode):
    """float32, near 1e-4, a screen-filling quad at distance 1000 (window depth 0.99999994 at
    every corner): the depth interpolated as a weighted sum of the corners' rounded to >= 1 and
    failed GL_LESS against the cleared 1 at 603 of 2,304 pixels; Mesa draws all of them."""
    d = 1000.0
    quad = dl.Mesh(np.asarray([[-0.3 * d, -0.3 * d, -d], [0.3 * d, -0.3 * d, -d],
                               [0.3 * d, 0.3 * d, -d], [-0.3 * d, 0.3 * d, -d]]),
                   np.asarray([(0, 1, 2), (0, 2, 3)], np.int32))
    cam = dl.Camera(view=np.eye(4), projection=dl.perspective(30.0, 1.0, 1e-4, 1e6))
    scene = cast_floats(dl.Scene(objects=[dl.Object(quad, material=MAT, shading="flat")],
                                 lights=[LIGHT], camera=cam, width=48, height=48,
                                 raster=dl.RasterSettings(mode=mode, sigma=0.5, gamma=1e-2)),
                        jnp.float32)
    fr = dl.rasterize(scene)
    assert fr.slot_bary.dtype == jnp.float32
    assert np.all(np.asarray(fr.face[..., 0]) >= 0)


# --- soft mode --------------------------------------------------------------------------------

def _torus_scene(mode, sigma=1.0, gamma=1e-2, size=32, samples=1, shading="gouraud", K=8):
    cam = dl.Camera.look_at((0.0, -3.0, 2.5), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    return dl.Scene(objects=[dl.Object(dl.torus(1.0, 0.4, 16, 8), material=MAT,
                                       shading=shading)],
                    lights=[LIGHT], camera=cam, width=size, height=size,
                    background=(0.2, 0.3, 0.4, 0.0),
                    raster=dl.RasterSettings(mode=mode, sigma=sigma, gamma=gamma,
                                             samples=samples, candidates=K))


def test_float64_gamma_zero_keeps_the_depth_order():
    """The floor of gamma was float64's sqrt(tiny), 1e-154: the float32 selection keys
    (1 - z) / gamma became inf, every face tied and the draw order picked the candidates
    (0.96 off at gamma 0, sphere in front of a torus)."""
    def scene(gamma, dtype):
        objs = [dl.Object(dl.uv_sphere(0.55, 8, 5), shading="phong",
                          material=dl.Material(diffuse=(0.9, 0.1, 0.1, 1))),
                dl.Object(dl.torus(0.9, 0.3, 10, 5), shading="gouraud")]
        s = dl.Scene(objects=objs, lights=[dl.Light.point((1.5, -1.0, 2.5),
                                                          diffuse=(1, 1, 1, 1))],
                     camera=dl.Camera.look_at((0.3, -2.8, 1.9), fovy=50.0), width=16,
                     height=16, background=(0.3, 0.2, 0.1, 0.0),
                     raster=dl.RasterSettings(mode="soft", sigma=1.0, gamma=gamma,
                                              candidates=8))
        return cast_floats(s, dtype)
    ref = np.asarray(dl.render(scene(1e-30, jnp.float64)))
    for dtype in (jnp.float64, jnp.float32):
        for g in (1e-40, 0.0):
            img = np.asarray(dl.render(scene(g, dtype)), np.float64)
            assert np.abs(img - ref).max() < 1e-5, (dtype, g)


def test_float32_and_float64_soft_renders_keep_the_same_faces():
    """The coverage cutoff was the dtype's eps: with gamma 1e-4 the depth term gives a face of
    coverage 1e-11 the whole colour of a pixel (of alpha ~ 0, or covered by a farther face),
    so the float32 and float64 renders cut that band at 4 and 6 sqrt(sigma) and differed by up
    to 0.98."""
    s64 = _torus_scene("soft", sigma=1.0, gamma=1e-4, size=48)
    s32 = cast_floats(s64, jnp.float32)
    a = np.asarray(dl.render(s64))
    b = np.asarray(dl.render(s32), np.float64)
    assert np.abs(a - b).max() < 1e-4
    halo = (a[..., 3] < 1e-6) & np.any(np.abs(a[..., :3] - [0.2, 0.3, 0.4]) > 1e-3, axis=-1)
    assert halo.sum() > 5           # (the band the cutoff bounds is there, in both)


def test_soft_sigma_and_gamma_zero_are_the_hard_limit():
    """0 is accepted; safe_divide's fallback made every coverage sigmoid(0) = 1/2 (alpha 0.75
    where a pixel saw two faces) and gamma 0 dropped the depth order."""
    hard = np.asarray(dl.render(_torus_scene("hard", shading="phong")))
    for sigma, gamma in [(0.0, 0.0), (0.0, 1e-300), (1e-300, 0.0)]:
        s = _torus_scene("soft", sigma=sigma, gamma=gamma, shading="phong")
        img = np.asarray(dl.render(s))
        # (a few pixels where two faces' interpolated colours meet differ by 3e-4)
        np.testing.assert_allclose(img, hard, atol=1e-3)
        assert np.mean(np.abs(img - hard) < 1e-12) > 0.99

        def loss(p, s=s):
            li = eqx.tree_at(lambda li: li.position, s.lights[0], p)
            return jnp.sum(dl.render(eqx.tree_at(lambda s: s.lights[0], s, li)))
        assert np.all(np.isfinite(np.asarray(jax.grad(loss)(s.lights[0].position))))


def test_soft_weights_sum_to_one_and_coverage_in_unit_interval():
    for sigma, gamma in [(1e2, 1.0), (1.0, 1e-2), (1e-8, 1e-8)]:   # largest plan first
        fr = dl.rasterize(_torus_scene("soft", sigma, gamma))
        if sigma == 1.0:   # inside jit (fallback plan, every slot) the fragments are the same
            traced = eqx.filter_jit(dl.rasterize)(_torus_scene("soft", sigma, gamma))
            # (in a pixel's K slots up to order: the packed keys' low bits hold the round
            # index, and the plans' faces per tile differ, so near-equal keys can swap)
            fa, fb = np.asarray(traced.face), np.asarray(fr.face)
            ia, ib = np.argsort(fa, axis=-1), np.argsort(fb, axis=-1)
            np.testing.assert_array_equal(np.take_along_axis(fa, ia, -1),
                                          np.take_along_axis(fb, ib, -1))
            wa = np.take_along_axis(np.asarray(traced.weight), ia, -1)
            wb = np.take_along_axis(np.asarray(fr.weight), ib, -1)
            np.testing.assert_allclose(wa, wb, rtol=0, atol=1e-14)
        total = np.asarray(fr.weight.sum(-1) + fr.background)
        np.testing.assert_allclose(total, 1.0, atol=1e-12)
        cov = np.asarray(fr.coverage)
        assert cov.min() >= 0.0 and cov.max() <= 1.0
        assert np.all(np.asarray(fr.weight) >= 0.0)
        assert np.all(np.asarray(fr.weight)[np.asarray(fr.face) < 0] == 0.0)


@pytest.mark.parametrize("tile", [8, 32])
def test_a_sharp_corner_reaches_no_farther_than_the_margin(tile):
    """A face is a candidate within the margin of the triangle (coverage >= the cutoff), not
    of its edge lines: a sliver's mitred corner reached 14 px (D = 8e-88) into a farther quad
    and, at gamma 1e-4, turned 115 of its 224 pixels red with 32-px tiles (none with 8)."""
    from difflight._binning import COVERAGE_CUTOFF
    n = 32
    cam = dl.Camera(view=jnp.eye(4), projection=dl.ortho(0.0, n, 0.0, n, -10.0, 10.0))

    def em(c):
        return dl.Material(diffuse=(0, 0, 0, 1), ambient=(0, 0, 0, 1), emission=c)

    up = jnp.asarray([[0.0, 0.0, 1.0]])
    sliver = dl.Mesh(jnp.asarray([[0.0, 29.0, 1.0], [1.0, 30.0, 1.0], [12.0, 18.0, 1.0]]),
                     np.array([[0, 2, 1]]), jnp.tile(up, (3, 1)))
    quad = dl.Mesh(jnp.asarray([[16.0, 0.0, -1.0], [32.0, 0.0, -1.0], [32.0, 14.0, -1.0],
                                [16.0, 14.0, -1.0]]), np.array([[0, 1, 2], [0, 2, 3]]),
                   jnp.tile(up, (4, 1)))
    sc = dl.Scene(objects=[dl.Object(sliver, material=em((1, 0, 0, 1))),
                           dl.Object(quad, material=em((0, 0, 1, 1)))], lights=[], camera=cam,
                  width=n, height=n, raster=dl.RasterSettings(mode="soft", sigma=1.0,
                                                              gamma=1e-4, candidates=16,
                                                              tile=tile))
    img = np.asarray(dl.render(sc))
    inner = img[19:, 17:]             # the quad's pixels at least a pixel from its edges
    np.testing.assert_allclose(inner[..., :3], np.broadcast_to([0.0, 0.0, 1.0], inner[..., :3]
                                                               .shape), atol=1e-6)
    # and no pixel farther than the margin from the sliver has its face as a candidate
    fr = dl.rasterize(sc)
    m = np.sqrt(-np.log(COVERAGE_CUTOFF))        # D = sigmoid(-d^2 / sigma) at the cutoff
    ys, xs = np.nonzero(np.any(np.asarray(fr.face) == 0, axis=-1))
    P = np.stack([xs + 0.5, n - ys - 0.5], -1)
    a, b, c = np.array([0.0, 29.0]), np.array([1.0, 30.0]), np.array([12.0, 18.0])

    def seg(p, q):
        t = np.clip(((P - p) @ (q - p)) / ((q - p) @ (q - p)), 0.0, 1.0)
        return np.linalg.norm(P - p - t[:, None] * (q - p), axis=1)
    assert np.min([seg(a, c), seg(c, b), seg(b, a)], axis=0).max() <= m + 1e-6


@pytest.mark.parametrize("sigma", [0.0, 1e-8])
def test_a_face_just_beside_a_centre_is_not_kept_as_sigma_vanishes(sigma):
    """A near face whose edge passes 5e-4 px beside a pixel centre has coverage 0 there (below
    the cutoff): the far face covering the centre keeps the pixel, as in hard mode. The
    binning margin's 1e-3 px of slack qualified it, and it took the pixel."""
    n = 8
    cam = dl.Camera(view=jnp.eye(4), projection=dl.ortho(0.0, n, 0.0, n, -10.0, 10.0))
    up = jnp.tile(jnp.asarray([[0.0, 0.0, 1.0]]), (3, 1))
    e = 5e-4

    def obj(v, c):
        return dl.Object(dl.Mesh(jnp.asarray(v), np.array([[0, 1, 2]]), up),
                         material=dl.Material(diffuse=(0, 0, 0, 1), ambient=(0, 0, 0, 1),
                                              emission=c))
    objs = [obj([[0.0, 0.0, -1.0], [8.0, 0.0, -1.0], [0.0, 8.0, -1.0]], (0, 1, 0, 1)),
            obj([[3.5 + e, 0.0, 1.0], [8.0, 0.0, 1.0], [3.5 + e, 8.0, 1.0]], (1, 0, 0, 1))]
    sc = dl.Scene(objects=objs, lights=[], camera=cam, width=n, height=n,
                  raster=dl.RasterSettings(mode="soft", sigma=sigma, gamma=1e-3, candidates=4))
    np.testing.assert_allclose(np.asarray(dl.render(sc))[n - 1 - 3, 3], [0, 1, 0, 1],
                               atol=1e-6)


def test_soft_keys_in_chunks_of_rounds_give_the_same_candidates(monkeypatch):
    """Above `KEY_CHUNK` entries a scan phase's selection keys are computed a chunk of rounds
    at a time (memory grew with pixels x faces per tile): the candidates are the same."""
    import difflight._candidates as C

    def scene(k):   # (another K is another program; no pixel has K faces within reach)
        return dl.Scene(objects=[dl.Object(dl.torus(1.0, 0.4, 12, 6, dtype=jnp.float32))],
                        lights=[dl.Light()], camera=dl.Camera.look_at((0.0, -3.0, 2.5)),
                        width=47, height=39,
                        raster=dl.RasterSettings(mode="soft", sigma=0.3, gamma=1e-2,
                                                 candidates=k))
    whole = np.asarray(dl.rasterize(scene(24)).face)
    assert (whole[..., -1] < 0).all() and (whole[..., 2] >= 0).any()
    monkeypatch.setattr(C, "KEY_CHUNK", 3 * 64)     # 3 rounds of a one-tile phase at a time
    n = dl.trace_count("rasterize")
    chunked = np.asarray(dl.rasterize(scene(25)).face)
    assert dl.trace_count("rasterize") == n + 1     # traced anew, in chunks
    assert (chunked[..., -1] < 0).all()
    np.testing.assert_array_equal(chunked[..., :24], whole)


def test_soft_candidates_keep_the_faces_with_the_largest_weights():
    """The K kept candidates hold (nearly) the K largest weights of the K = 32 raster. The
    selection key used the distance to the nearest edge *line* outside a triangle, which a
    thin face's extended edge makes far too small: K = 4 and K = 8 each dropped, somewhere,
    the face holding all of a pixel's weight (lost weight 1.0 against the best choice)."""
    cam = dl.Camera.look_at((0.0, -3.0, 2.5), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), fovy=45.0)

    def scene(K):
        return dl.Scene(objects=[dl.Object(dl.uv_sphere(0.6, 12, 6),
                                           transform=dl.translate((0.8, -0.3, 0.4)))],
                        lights=[dl.Light.point((2.0, -2.0, 3.0))], camera=cam, width=32,
                        height=32, raster=dl.RasterSettings(mode="soft", sigma=1.0,
                                                            gamma=1e-4, candidates=K))

    ref = dl.rasterize(scene(32))
    f_ref, w_ref = np.asarray(ref.face), np.asarray(ref.weight)
    for K in (4, 8):
        f = np.asarray(dl.rasterize(scene(K)).face)
        kept = (f_ref[..., :, None] == f[..., None, :]).any(-1) & (f_ref >= 0)
        best = -np.sort(-w_ref, axis=-1)[..., :K].sum(-1)
        lost = best - (w_ref * kept).sum(-1)
        assert lost.max() < 0.05, (K, lost.max())


@pytest.mark.parametrize("mode", ["hard", "soft"])
def test_a_tile_larger_than_the_image_is_the_image(mode):
    """`tile` is clamped to the raster's longer side (a 2048 tile on a 32 x 32 render
    scanned 4M samples per face: 68 s against 2 s), with the same image."""
    from difflight._binning import tile_side

    s = dl.Scene(objects=[dl.Object(dl.uv_sphere(0.6, 10, 5))], lights=[dl.Light.light0()],
                 camera=dl.Camera.look_at((0.0, -3.0, 1.0)), width=20, height=12,
                 raster=dl.RasterSettings(mode=mode, sigma=0.5, gamma=1e-2))
    big = dataclasses.replace(s, raster=dataclasses.replace(s.raster, tile=256))
    assert tile_side(big) == 20 and tile_side(s) == 8
    # (soft: equal keys are ordered by their place in the tile's list, which the tiles
    # change, so sums can round differently)
    np.testing.assert_allclose(np.asarray(dl.render(big)), np.asarray(dl.render(s)), rtol=0,
                               atol=1e-6)


def test_soft_tends_to_hard_as_sigma_and_gamma_vanish():
    hard = np.asarray(dl.render(_torus_scene("hard")))
    errs = []
    for s in (1e-1, 1e-3, 1e-6):
        soft = np.asarray(dl.render(_torus_scene("soft", sigma=s, gamma=s)))
        errs.append(np.abs(soft - hard).mean())
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 1e-4
    soft = np.asarray(dl.render(_torus_scene("soft", sigma=1e-8, gamma=1e-8)))
    close = np.all(np.abs(soft - hard) < 1e-6, axis=-1)
    assert close.mean() > 0.99


def test_supersampling_is_the_box_filter_of_the_finer_raster():
    a = np.asarray(dl.render(_torus_scene("hard", size=16, samples=2)))
    fine = np.asarray(dl.render(_torus_scene("hard", size=32)))
    np.testing.assert_allclose(a, fine.reshape(16, 2, 16, 2, 4).mean(axis=(1, 3)), atol=1e-12)


def test_perspective_correct_interpolation():
    # The interpolated eye-space point of each covered sample projects back onto that sample's
    # centre (screen-linear barycentrics would not, on this strongly slanted plane).
    cam = dl.Camera.look_at((0.0, -4.0, 1.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), fovy=60.0)
    mesh = dl.plane(4.0, 1)
    scene = dl.Scene(objects=[dl.Object(mesh, material=MAT)], lights=[LIGHT], camera=cam,
                     width=20, height=20, raster=dl.RasterSettings(mode="hard"))
    fr = dl.rasterize(scene)
    cov = np.asarray(fr.coverage) > 0
    eye = np.asarray(mesh.vertices) @ np.asarray(cam.view)[:3, :3].T + np.asarray(cam.view)[:3, 3]
    f = np.asarray(mesh.faces)[np.asarray(fr.face[..., 0])]
    p = np.einsum("hwc,hwcd->hwd", np.asarray(fr.bary[..., 0, :]), eye[f])
    clip = np.concatenate([p, np.ones_like(p[..., :1])], -1)[cov] @ np.asarray(cam.projection).T
    x = (clip[:, 0] / clip[:, 3] + 1) * 10
    y = (clip[:, 1] / clip[:, 3] + 1) * 10
    cols, rows = np.meshgrid(np.arange(20) + 0.5, 20 - np.arange(20) - 0.5)
    assert cov.mean() > 0.2
    np.testing.assert_allclose(x, cols[cov], atol=1e-9)
    np.testing.assert_allclose(y, rows[cov], atol=1e-9)


# --- caching and tracing ----------------------------------------------------------------------

@pytest.mark.parametrize("mode", ["hard", "soft"])
def test_reshading_cached_fragments_equals_render_and_does_not_retrace(mode):
    scene = _torus_scene(mode, shading="phong")
    frags = dl.rasterize(scene)
    np.testing.assert_array_equal(np.asarray(dl.shade_fragments(scene, frags)),
                                  np.asarray(dl.render(scene)))
    r0, s0 = dl.trace_count("rasterize"), dl.trace_count("shade_fragments")
    new = eqx.tree_at(lambda s: s.objects[0].material,
                      scene, dl.Material(diffuse=(0.1, 0.9, 0.2, 1.0),
                                         specular=(0.9, 0.1, 0.1, 1.0), shininess=60.0))
    img = dl.shade_fragments(new, frags)
    again = dl.render(new)
    assert dl.trace_count("rasterize") == r0 and dl.trace_count("shade_fragments") == s0
    np.testing.assert_array_equal(np.asarray(img), np.asarray(again))
    assert not np.allclose(np.asarray(img), np.asarray(dl.render(scene)))


def test_shade_fragments_rejects_fragments_of_another_size():
    frags = dl.rasterize(_torus_scene("hard", size=16))
    with pytest.raises(ValueError, match="rasterize this scene"):
        dl.shade_fragments(_torus_scene("hard", size=32), frags)


def test_scene_effects_free_paths():
    scene = _torus_scene("hard")
    off = dl.scene_effects(scene)[0]
    assert not off.emission
    on = dl.scene_effects(scene, free=["objects[0].material.emission"])[0]
    assert on.emission
    with pytest.raises(ValueError, match="not a parameter path"):
        dl.scene_effects(scene, free=["material_diffuse"])
    with pytest.raises(ValueError, match="1 lights"):
        dl.scene_effects(scene, free=["lights[3].position"])


def _lit_torus(shading, mode):
    scene = dl.Scene(objects=[dl.Object(dl.torus(1.0, 0.4, 16, 8), shading=shading,
                                        material=dl.Material(specular=(0.6, 0.6, 0.6, 1.0),
                                                             shininess=20.0))],
                     lights=[dl.Light.point((2.0, -2.0, 3.0))],
                     camera=dl.Camera.look_at((0.3, -3.0, 2.5)), width=24, height=24,
                     raster=dl.RasterSettings(mode=mode, sigma=0.5, gamma=1e-2))
    return scene


@pytest.mark.parametrize("mode", ["hard", "soft"])
def test_fragments_per_slot_and_the_phong_gbuffer(mode):
    """Fragments keep their data per processed slot; the dense views are those slots
    scattered; a Phong object's slots carry its eye-space position and normal (the G-buffer),
    and shading the same fragments without it (rasterised as Gouraud, then shaded as Phong:
    the table fallback) gives the same image."""
    phong = _lit_torus("phong", mode)
    fr = dl.rasterize(phong)
    assert fr.gbuffer == (True,) and fr.slot_eye.shape == (fr.slots.shape[0], 6)
    face, slots = np.asarray(fr.face).reshape(-1), np.asarray(fr.slots)
    ok = np.asarray(fr.slot_face) >= 0          # processed slots may include empty ones
    assert np.all(slots[ok] < face.size)
    np.testing.assert_array_equal(np.asarray(fr.slot_face)[ok], face[slots[ok]])
    assert np.all((slots[~ok] == face.size) | (face[np.minimum(slots[~ok], face.size - 1)] < 0))
    np.testing.assert_array_equal(np.sort(slots[ok]), np.flatnonzero(face >= 0))
    assert not np.asarray(fr.slot_weight)[~ok].any()
    dense_w = np.asarray(fr.weight).reshape(-1)
    np.testing.assert_array_equal(dense_w[slots[ok]], np.asarray(fr.slot_weight)[ok])
    assert np.all(dense_w[face < 0] == 0.0)
    np.testing.assert_allclose(np.asarray(fr.bary).reshape(-1, 3)[slots[ok]],
                               np.asarray(fr.slot_bary)[ok])
    as_gouraud = dataclasses.replace(
        phong, objects=(dataclasses.replace(phong.objects[0], shading="gouraud"),))
    gouraud_fr = dl.rasterize(as_gouraud)
    assert gouraud_fr.gbuffer == (False,) and gouraud_fr.slot_eye is None
    np.testing.assert_allclose(np.asarray(dl.shade_fragments(phong, gouraud_fr)),
                               np.asarray(dl.shade_fragments(phong, fr)), atol=2e-6)


@pytest.mark.parametrize("half", [jnp.float16, jnp.bfloat16])
def test_half_precision_geometry_is_rasterised_in_float32(half):
    """A bfloat16 scene (cast leaf by leaf) put the wrong face in front at 48 of 576 pixels of
    a torus, up to 1.0 off; the constructors took float16 as it was. Both now widen to float32
    (the inputs' own rounding stays: compared with the same rounded values in float32)."""
    m = dl.Mesh(np.asarray(dl.torus(1.0, 0.4, 8, 4).vertices).astype(np.float16),
                dl.torus(1.0, 0.4, 8, 4).faces)
    assert m.vertices.dtype == jnp.float32
    scene = _torus_scene("hard", size=24)
    rounded = cast_floats(cast_floats(scene, half), jnp.float32)
    a = dl.render(cast_floats(scene, half))
    assert a.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(dl.rasterize(cast_floats(scene, half)).face),
                                  np.asarray(dl.rasterize(rounded).face))
