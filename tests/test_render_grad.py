"""Gradients of the soft render w.r.t. vertices (silhouettes included), camera, light and
material equal central finite differences (float64); the extremes of sigma stay finite."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import difflight as dl

H = 1e-6


def _scene(theta, sigma=1.0, gamma=0.05, size=16):
    """Two overlapping objects (a Phong sphere in front of a Gouraud torus) from parameters
    theta = [eye (3), light position (3), sphere diffuse rgb (3), shininess, sphere offset (3),
    fovy, look-at target x, light diffuse g, sphere specular r, sphere ambient b].
    """
    eye, light_pos, diffuse, shininess, offset = (theta[0:3], theta[3:6], theta[6:9],
                                                  theta[9], theta[10:13])
    fovy, target_x, light_g, ks_r, ka_b = theta[13:18]
    cam = dl.Camera.look_at(eye, jnp.stack([target_x, 0.0, 0.0]), (0.0, 0.0, 1.0), fovy=fovy)
    sphere = dl.uv_sphere(0.55, 8, 5)
    sphere = dl.Mesh(vertices=sphere.vertices + offset, faces=sphere.faces,
                     normals=sphere.normals)
    mat = dl.Material(ambient=jnp.stack([0.2, 0.2, ka_b, 1.0]),
                      diffuse=jnp.concatenate([diffuse, jnp.ones(1)]),
                      specular=jnp.stack([ks_r, 0.5, 0.5, 1.0]), shininess=shininess)
    objs = [dl.Object(sphere, material=mat, shading="phong"),
            dl.Object(dl.torus(0.9, 0.3, 10, 5), material=dl.Material(), shading="gouraud")]
    light = dl.Light.point(light_pos, diffuse=jnp.stack([1.0, light_g, 0.8, 1.0]),
                           specular=(1.0, 1.0, 1.0, 1.0))
    return dl.Scene(objects=objs, lights=[light], camera=cam, width=size, height=size,
                    background=(0.3, 0.2, 0.1, 0.0),
                    raster=dl.RasterSettings(mode="soft", sigma=sigma, gamma=gamma,
                                             candidates=8))


THETA = jnp.asarray([0.3, -2.8, 1.9, 1.5, -1.0, 2.5, 0.6, 0.4, 0.3, 12.0, 0.35, -0.5, 0.2,
                     50.0, 0.05, 0.9, 0.5, 0.2])
NAMES = ["eye.x", "eye.y", "eye.z", "light.x", "light.y", "light.z", "kd.r", "kd.g", "kd.b",
         "shininess", "sphere.dx", "sphere.dy", "sphere.dz", "fovy", "target.x", "light.kd.g",
         "ks.r", "ka.b"]
WEIGHTS = jnp.asarray(np.random.default_rng(0).uniform(0.5, 1.5, (16, 16, 4)))


def _loss(theta, **kw):
    return jnp.sum(dl.render(_scene(theta, **kw)) * WEIGHTS)


def _fd(f, x, idx):
    """Central differences with step H, or 10 H where the step straddles a jump of the
    render: the soft raster keeps K candidates per pixel, and where two faces swap ranks in
    the K-th place the render jumps by the weight of the one leaving (a loss change of 4e-7
    within 1e-6 of THETA's eye.x). A jump shows as one-sided differences that disagree far
    beyond the curvature's `h f''`."""
    f0 = f(x)
    out = []
    for i in idx:
        for h in (H, 10 * H):
            e = jnp.zeros_like(x).at[i].set(h)
            fp, fm = f(x + e), f(x - e)
            fwd, bwd = (fp - f0) / h, (f0 - fm) / h
            if abs(fwd - bwd) <= 1e-3 * (1.0 + abs(fwd + bwd)):
                break
        out.append((fp - fm) / (2 * h))
    return np.asarray(out)


def test_gradients_match_finite_differences():
    g = np.asarray(jax.grad(_loss)(THETA))
    fd = _fd(_loss, THETA, range(len(THETA)))
    for name, a, b in zip(NAMES, g, fd, strict=True):
        assert abs(a - b) <= 1e-6 + 1e-5 * abs(b), f"d/d{name}: AD {a} vs FD {b}"
    assert np.all(np.abs(g) > 1e-6), "every parameter should move this image"


def test_vertex_gradients_at_silhouettes_match_finite_differences():
    scene = _scene(THETA)
    verts = scene.objects[1].mesh.vertices           # the torus, partly hidden by the sphere

    def loss(v):
        s = eqx.tree_at(lambda s: s.objects[1].mesh.vertices, scene, v)
        return jnp.sum(dl.render(s) * WEIGHTS)

    g = np.asarray(jax.grad(loss)(verts)).reshape(-1)
    # the coordinates with the largest gradients: vertices on the torus' outline and where
    # the sphere occludes it (a change there moves coverage, which the soft rasteriser blends)
    idx = np.argsort(-np.abs(g))[:8]
    flat = verts.reshape(-1)
    fd = _fd(lambda x: loss(x.reshape(verts.shape)), flat, idx)
    np.testing.assert_allclose(g[idx], fd, rtol=1e-5, atol=1e-6)
    frags = dl.rasterize(scene)
    cov = np.asarray(frags.coverage)
    assert 0.2 < cov.mean() < 0.9
    # the vertex of largest gradient projects next to partial coverage (a silhouette)
    v = np.asarray(verts)[idx[0] // 3]
    clip = np.asarray(scene.camera.projection @ scene.camera.view) @ np.append(v, 1.0)
    col = int((clip[0] / clip[3] + 1) * 8)
    row = 16 - 1 - int((clip[1] / clip[3] + 1) * 8)
    win = cov[max(row - 2, 0):row + 3, max(col - 2, 0):col + 3]
    assert np.any((win > 0.02) & (win < 0.98)) or np.any(np.asarray(frags.weight[
        max(row - 2, 0):row + 3, max(col - 2, 0):col + 3]).max(-1) < 0.98)


@pytest.mark.parametrize("sigma,gamma", [(1e-8, 1e-8), (1e2, 1e2)])
def test_extreme_sigma_gamma_values_and_gradients_are_finite(sigma, gamma):
    val, g = jax.value_and_grad(lambda t: _loss(t, sigma=sigma, gamma=gamma))(THETA)
    assert np.isfinite(float(val)) and np.all(np.isfinite(np.asarray(g)))
    img = np.asarray(dl.render(_scene(THETA, sigma=sigma, gamma=gamma)))
    assert np.all(np.isfinite(img)) and img.min() >= 0.0 and img.max() <= 1.0 + 1e-12
