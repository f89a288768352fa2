"""Shading modes on whole images: the lecture's missed highlights, flat's provoking vertex."""

import jax.numpy as jnp
import numpy as np

import difflight as dl

SIZE = 32
CAM = dl.Camera.look_at((0.0, 0.0, 2.4), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), fovy=45.0)
SHINY = dl.Material(ambient=(0.0, 0.0, 0.0, 1.0), diffuse=(0.1, 0.1, 0.1, 1.0),
                    specular=(1.0, 1.0, 1.0, 1.0), shininess=60.0)
CLOSE = dl.Light.point((0.0, 0.0, 0.4), diffuse=(1.0, 1.0, 1.0, 1.0),
                       specular=(1.0, 1.0, 1.0, 1.0))


def padded_plane(n, n_max=16):
    """`plane(2, n)` padded with unused vertices and zero-area faces to the size of
    `plane(2, n_max)`, so every tessellation shares one compiled program (and the degenerate
    faces are shown harmless on the way)."""
    m = dl.plane(2.0, n)
    nv, nf = (n_max + 1) ** 2, 2 * n_max * n_max
    v = jnp.zeros((nv, 3)).at[:m.vertices.shape[0]].set(m.vertices)
    nrm = jnp.tile(jnp.asarray([[0.0, 0.0, 1.0]]), (nv, 1))
    f = np.zeros((nf, 3), np.int32)
    f[:m.faces.shape[0]] = np.asarray(m.faces)
    return dl.Mesh(vertices=v, faces=f, normals=nrm)


def quad_image(n, shading):
    scene = dl.Scene(objects=[dl.Object(padded_plane(n), material=SHINY, shading=shading)],
                     lights=[CLOSE], camera=CAM, width=SIZE, height=SIZE,
                     light_model=dl.LightModel(ambient=(0.0, 0.0, 0.0, 1.0)),
                     raster=dl.RasterSettings(mode="hard"))
    return np.asarray(dl.render(scene))


def test_missed_highlight_and_tessellation_convergence(capsys):
    p16 = quad_image(16, "phong")     # the largest binning plan first: the others reuse it
    phong = quad_image(1, "phong")
    gouraud = quad_image(1, "gouraud")
    c = SIZE // 2
    # The light sits 0.4 above the quad's centre: n.H = 1 there, so Phong shows a full
    # highlight; the corners see n.H = 0.87, 0.87^60 ~ 2e-4, so Gouraud misses it.
    assert phong[c, c, 0] > 0.95
    assert gouraud[c, c, 0] < 0.1
    covered = phong[..., 3] > 0
    errors = {}
    # Phong of a flat quad does not depend on the tessellation
    np.testing.assert_allclose(p16, phong, atol=1e-12)
    for n in (16, 8, 4, 2, 1):
        g = quad_image(n, "gouraud")
        diff = (g - phong)[covered][:, :3]
        errors[n] = (float(np.sqrt(np.mean(diff ** 2))), float(np.abs(diff).max()))
    with capsys.disabled():
        print("\nGouraud vs Phong on the quad (RMSE, max):",
              ", ".join(f"n={n}: {r:.4f}, {m:.4f}" for n, (r, m) in errors.items()))
    rmse = [errors[n][0] for n in (1, 2, 4, 8, 16)]
    # n = 2 puts a vertex under the light: its full highlight is spread linearly over four
    # triangles, a larger error than missing it (n = 1); from there on the error falls.
    assert rmse[1] > rmse[2] > rmse[3] > rmse[4], rmse
    assert rmse[0] > 0.1 and rmse[-1] < 0.1 * max(rmse)


def test_flat_uses_the_last_vertex():
    # One triangle whose three vertex normals differ: flat shading lights the whole triangle
    # with the third vertex's normal (GL's provoking vertex), at the third vertex's position.
    v = jnp.asarray([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [0.0, 1.0, 0.0]])
    n = jnp.asarray([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [0.0, -0.6, 0.8]])
    mesh = dl.Mesh(vertices=v, faces=np.asarray([[0, 1, 2]]), normals=n)
    light = dl.Light.directional((0.3, 0.2, 1.0), diffuse=(1.0, 1.0, 1.0, 1.0))
    mat = dl.Material(diffuse=(0.8, 0.6, 0.4, 1.0))
    scene = dl.Scene(objects=[dl.Object(mesh, material=mat, shading="flat")], lights=[light],
                     camera=CAM, width=SIZE, height=SIZE, raster=dl.RasterSettings(mode="hard"))
    img = np.asarray(dl.render(scene))
    cov = img[..., 3] > 0
    eye_n = n[2] @ np.asarray(CAM.view)[:3, :3].T
    want = np.asarray(dl.shade_points(v[2:] @ np.asarray(CAM.view)[:3, :3].T
                                      + np.asarray(CAM.view)[:3, 3], eye_n[None], mat,
                                      dl.transform_lights([light], CAM.view, ["world"]),
                                      dl.LightModel()))[0]
    assert cov.sum() > 20
    np.testing.assert_allclose(img[cov][:, :3], np.broadcast_to(want[:3], (cov.sum(), 3)),
                               atol=1e-12)
