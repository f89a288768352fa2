"""GL's matrices against their defining formulas (numpy, written from the GL/GLU manual pages)
and against Mesa's own matrices (glGetDoublev after gluLookAt / gluPerspective / glOrtho /
glRotate / glTranslate / glScale), normal_matrix, transform_lights, Camera."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import check_grad

import difflight as dl

# --- the formulas of the manual pages, independently in numpy --------------------------------


def glu_look_at(eye, center, up):
    """gluLookAt(3G): F = center - eye, f = F/|F|, s = f x UP', u = s' x f, M = [s; u; -f],
    then glTranslate(-eye)."""
    eye, center, up = (np.asarray(x, float) for x in (eye, center, up))
    f = (center - eye) / np.linalg.norm(center - eye)
    s = np.cross(f, up / np.linalg.norm(up))
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = s, u, -f
    t = np.eye(4)
    t[:3, 3] = -eye
    return m @ t


def glu_perspective(fovy, aspect, near, far):
    f = 1.0 / np.tan(np.radians(fovy) / 2)
    return np.array([[f / aspect, 0, 0, 0], [0, f, 0, 0],
                     [0, 0, (far + near) / (near - far), 2 * far * near / (near - far)],
                     [0, 0, -1, 0]])


def gl_ortho(left, r, b, t, n, f):
    return np.array([[2 / (r - left), 0, 0, -(r + left) / (r - left)],
                     [0, 2 / (t - b), 0, -(t + b) / (t - b)],
                     [0, 0, -2 / (f - n), -(f + n) / (f - n)], [0, 0, 0, 1]])


def rodrigues(angle_deg, axis):
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    th = np.radians(angle_deg)
    m = np.eye(4)
    m[:3, :3] = np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K
    return m


CASES_LOOK = [((0, -3, 2.5), (0, 0, 0), (0, 0, 1)), ((1, 2, 3), (-1, 0.5, 2), (0.3, 1, 0.2)),
              ((0, 0, 5), (0, 0, 0), (0, 2, 0)), ((-4, 1, 0), (2, 1, 0), (0, 0, -1))]


@pytest.mark.parametrize("eye,target,up", CASES_LOOK)
def test_look_at_is_glu_look_at(eye, target, up):
    m = np.asarray(dl.look_at(eye, target, up))
    np.testing.assert_allclose(m, glu_look_at(eye, target, up), atol=1e-14)
    # The eye goes to the origin and the target onto -z.
    p = m @ np.array([*target, 1.0])
    np.testing.assert_allclose(p[:2], 0, atol=1e-14)
    assert p[2] < 0
    np.testing.assert_allclose(m @ np.array([*eye, 1.0]), [0, 0, 0, 1], atol=1e-14)


@pytest.mark.parametrize("args", [(45, 1, 0.1, 100), (60, 16 / 9, 0.5, 20), (10, 0.5, 2, 3)])
def test_perspective_is_glu_perspective(args):
    np.testing.assert_allclose(dl.perspective(*args), glu_perspective(*args), rtol=1e-14)
    # near and far map to depth -1 and +1.
    m = np.asarray(dl.perspective(*args))
    for z, ndc in ((-args[2], -1.0), (-args[3], 1.0)):
        c = m @ np.array([0, 0, z, 1.0])
        assert c[2] / c[3] == pytest.approx(ndc, abs=1e-12)


ORTHO_CASES = [(-1, 1, -1, 1, -1, 1), (0, 640, 480, 0, 0.1, 10), (-2, 3, -1, 4, 5, -5)]


@pytest.mark.parametrize("args", ORTHO_CASES)
def test_ortho_is_gl_ortho(args):
    np.testing.assert_allclose(dl.ortho(*args), gl_ortho(*args), rtol=1e-14)


@pytest.mark.parametrize("angle,axis",
                         [(30, (0, 0, 1)), (-75, (1, 2, 3)), (180, (1, 0, 0)), (0, (0, 1, 1))])
def test_rotate_is_rodrigues(angle, axis):
    np.testing.assert_allclose(dl.rotate(angle, axis), rodrigues(angle, axis), atol=1e-15)


def test_rotate_counter_clockwise_translate_scale():
    # glRotate(90, 0, 0, 1) turns +x into +y (counter-clockwise seen from +z).
    np.testing.assert_allclose(np.asarray(dl.rotate(90, (0, 0, 1))) @ [1, 0, 0, 1], [0, 1, 0, 1],
                               atol=1e-15)
    np.testing.assert_allclose(np.asarray(dl.translate((1, 2, 3))) @ [1, 1, 1, 1], [2, 3, 4, 1])
    np.testing.assert_allclose(np.asarray(dl.scale((2, 3, 4))) @ [1, 1, 1, 1], [2, 3, 4, 1])
    np.testing.assert_allclose(dl.scale(2.0), np.diag([2.0, 2, 2, 1]))
    p = np.array([[1.0, 2, 3], [0, 0, 1]])
    np.testing.assert_allclose(dl.transform_points(dl.translate((1, 0, 0)), p),
                               [[2, 2, 3, 1], [1, 0, 1, 1]])


@pytest.mark.parametrize("call,match", [
    (lambda: dl.perspective(0, 1, 0.1, 10), "fovy must be in"),
    (lambda: dl.perspective(45, 0, 0.1, 10), "aspect"),
    (lambda: dl.perspective(45, 1, -0.1, 10), "near must be > 0"),
    (lambda: dl.perspective(45, 1, 1.0, 1.0), "near and far must differ"),
    (lambda: dl.perspective(45, 1, 0.1, float("inf")), "far"),
    (lambda: dl.ortho(1, 1, 0, 1, 0, 1), "left and right must differ"),
    (lambda: dl.ortho(0, 1, 2, 2, 0, 1), "bottom and top must differ"),
    (lambda: dl.ortho(0, 1, 0, 1, 3, 3), "near and far must differ"),
])
def test_bad_projection_parameters(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_projections_trace_and_differentiate():
    # Traced values skip the concrete checks; derivatives match finite differences.
    up, target = [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]
    f = jax.jit(lambda p: dl.perspective(p[0], p[1], p[2], p[3]) @ dl.look_at(p[4:7], target, up))
    x = np.array([45.0, 1.3, 0.1, 100.0, 0.5, -3.0, 2.5])
    np.testing.assert_allclose(f(x), glu_perspective(*x[:4]) @ glu_look_at(x[4:7], target, up),
                               atol=1e-13)
    check_grad(f, x, rtol=1e-6, atol=1e-8, h=1e-5)


# --- normals ------------------------------------------------------------------------------


def test_normal_matrix_is_inverse_transpose_and_keeps_perpendicular():
    m = dl.translate((1, -2, 3)) @ dl.rotate(40, (1, 1, 0)) @ dl.scale((3.0, 0.5, 1.5))
    nm = np.asarray(dl.normal_matrix(m))
    np.testing.assert_allclose(nm, np.linalg.inv(np.asarray(m)[:3, :3]).T, atol=1e-14)
    rng = np.random.default_rng(4)
    n = rng.normal(size=(50, 3))
    t = np.cross(n, rng.normal(size=(50, 3)))                   # tangents: t . n = 0
    tm = t @ np.asarray(m)[:3, :3].T
    nn = n @ nm.T
    np.testing.assert_allclose(np.einsum("ij,ij->i", tm, nn), 0, atol=1e-12)
    # The plain matrix does not keep them perpendicular under non-uniform scale.
    wrong = n @ np.asarray(m)[:3, :3].T
    assert np.max(np.abs(np.einsum("ij,ij->i", tm, wrong))) > 0.1


def test_normal_matrix_of_a_mirror_and_of_a_singular_matrix():
    mirror = dl.scale((-1.0, 2.0, 0.5)) @ dl.rotate(30, (0, 0, 1))     # det < 0: the sign counts
    np.testing.assert_allclose(dl.normal_matrix(mirror),
                               np.linalg.inv(np.asarray(mirror)[:3, :3]).T, atol=1e-14)
    flat = dl.scale((1.0, 1.0, 0.0))                                    # singular: 0, not inf
    nm = np.asarray(dl.normal_matrix(flat))
    assert np.all(nm == 0)
    g = jax.grad(lambda s: jnp.sum(dl.normal_matrix(dl.scale((1.0, 1.0, s)))))(0.0)
    assert np.isfinite(g)
    # gradient against central differences (float64)
    x = np.array([0.3, -1.2, 0.8, 2.0, 0.1, 0.5, -0.4, 0.9, 1.7])
    check_grad(lambda v: jnp.sum(dl.normal_matrix(jnp.eye(4).at[:3, :3].set(v.reshape(3, 3)))
                                 * jnp.arange(9.0).reshape(3, 3)), x, rtol=1e-6, atol=1e-8,
               h=1e-6)


# --- lights -------------------------------------------------------------------------------


def test_transform_lights_world_and_eye():
    view = np.asarray(dl.look_at((1, -4, 3), (0, 0.5, 0), (0, 0, 1)))
    point = dl.Light.point((2.0, -2.0, 3.0))
    spot = dl.Light.spot((0.0, 1.0, 4.0), direction=(0.3, 0.0, -1.0), cutoff=30.0)
    sun = dl.Light.directional((0.0, 0.0, 1.0))
    out = dl.transform_lights([point, sun, point, spot], view, ["world", "world", "eye", "world"])
    np.testing.assert_allclose(out[0].position, view @ [2.0, -2.0, 3.0, 1.0], atol=1e-14)
    # A directional light (w = 0) is rotated, not translated.
    np.testing.assert_allclose(out[1].position, np.r_[view[:3, :3] @ [0, 0, 1.0], 0], atol=1e-14)
    assert out[2] is point                                     # 'eye': unchanged
    # A spot's direction goes through the upper 3x3 only, its position through the whole view.
    np.testing.assert_allclose(out[3].spot_direction, view[:3, :3] @ [0.3, 0.0, -1.0], atol=1e-14)
    np.testing.assert_allclose(out[3].position, view @ [0.0, 1.0, 4.0, 1.0], atol=1e-14)
    # The other fields are untouched.
    np.testing.assert_array_equal(out[0].diffuse, point.diffuse)


def test_camera_look_at():
    cam = dl.Camera.look_at((0, -3, 2.5), fovy=45, aspect=1.5, near=0.1, far=100)
    np.testing.assert_allclose(cam.view, glu_look_at((0, -3, 2.5), (0, 0, 0), (0, 0, 1)),
                               atol=1e-14)
    np.testing.assert_allclose(cam.projection, glu_perspective(45, 1.5, 0.1, 100), rtol=1e-14)


# --- Mesa's own matrices --------------------------------------------------------------------


@pytest.fixture(scope="module")
def gl():
    import mesa_reference

    assert mesa_reference.available(), mesa_reference.unavailable_reason()
    mesa_reference._context(16, 16)
    from OpenGL import GL, GLU

    return GL, GLU


def _gl_matrix(GL, mode, *calls):
    GL.glMatrixMode(mode)
    GL.glLoadIdentity()
    for c in calls:
        c()
    which = GL.GL_MODELVIEW_MATRIX if mode == GL.GL_MODELVIEW else GL.GL_PROJECTION_MATRIX
    return np.asarray(GL.glGetDoublev(which), float).reshape(4, 4).T     # column-major


@pytest.mark.mesa
def test_matrices_equal_mesa(gl):
    # Mesa keeps its matrices in float32: agreement to float32 rounding (rtol ~1e-7).
    GL, GLU = gl
    for eye, target, up in CASES_LOOK:
        want = _gl_matrix(GL, GL.GL_MODELVIEW,
                          lambda e=eye, t=target, u=up: GLU.gluLookAt(*e, *t, *u))
        np.testing.assert_allclose(dl.look_at(eye, target, up), want, atol=2e-6)
    for args in [(45, 1, 0.1, 100), (60, 16 / 9, 0.5, 20)]:
        want = _gl_matrix(GL, GL.GL_PROJECTION, lambda a=args: GLU.gluPerspective(*a))
        np.testing.assert_allclose(dl.perspective(*args), want, rtol=2e-7, atol=1e-7)
    for args in ORTHO_CASES:
        want = _gl_matrix(GL, GL.GL_PROJECTION, lambda a=args: GL.glOrtho(*a))
        np.testing.assert_allclose(dl.ortho(*args), want, rtol=2e-7, atol=1e-7)
    want = _gl_matrix(GL, GL.GL_MODELVIEW, lambda: GL.glTranslated(1, -2, 3),
                      lambda: GL.glRotated(-75, 1, 2, 3), lambda: GL.glScaled(2, 0.5, 3))
    got = dl.translate((1, -2, 3)) @ dl.rotate(-75, (1, 2, 3)) @ dl.scale((2, 0.5, 3))
    np.testing.assert_allclose(got, want, atol=2e-6)


def test_a_degenerate_look_at_is_refused_when_concrete():
    """eye == target, or up along the view, returned a singular matrix silently (scene files
    refused both); traced values (inside a fit) still go through the safe normalisation."""
    with pytest.raises(ValueError, match="eye and target are the same point"):
        dl.look_at((0.0, 0.0, 1.0), (0.0, 0.0, 1.0), (0.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="up is parallel"):
        dl.look_at((0.0, -3.0, 0.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0))
    with pytest.raises(ValueError, match="must be 3 numbers"):
        dl.look_at((0.0, -3.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    m = jax.jit(dl.look_at)(jnp.zeros(3), jnp.zeros(3), jnp.asarray([0.0, 0.0, 1.0]))
    assert np.all(np.isfinite(np.asarray(m)))
