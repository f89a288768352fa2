"""Hard-mode frames against Mesa's OpenGL frames of the same scenes (llvmpipe via OSMesa).

Same matrices, glShadeModel, glCullFace, glFrontFace, lights given in eye space. A pixel
agrees when every RGBA channel is within 2/255; at least 99% of the pixels must agree, and
every disagreeing pixel must lie on an edge: next to (8-neighbourhood) a change of coverage
(silhouette) in either frame or, for flat shading, a change of the visible triangle (GL snaps
vertices to 1/256 pixel, so samples within that of an edge can fall on the other side).
"""

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import light_dict, light_model_dict, material_dict
from mesa_reference import available, mesa_render_frame, unavailable_reason

import difflight as dl

pytestmark = pytest.mark.mesa

TOL = 2.0 / 255.0


@pytest.fixture(scope="module", autouse=True)
def _osmesa():
    assert available(), unavailable_reason()


def _mesa(scene):
    """Mesa's frame of `scene`; all objects must share material and shading (merged in world
    space into one mesh, drawn in order). Mesa's alpha is the material's diffuse alpha, which
    `compare` takes as coverage: keep it 1."""
    objs = scene.objects
    o0 = objs[0]
    verts, faces, normals, base = [], [], [], 0
    for o in objs:
        v = np.asarray(o.mesh.vertices)
        m = np.asarray(o.transform)
        verts.append(v @ m[:3, :3].T + m[:3, 3])
        n = o.mesh.normals
        normals.append(None if n is None else np.asarray(n) @ np.linalg.inv(m[:3, :3]))
        faces.append(np.asarray(o.mesh.faces) + base)
        base += v.shape[0]
    vn = None if any(n is None for n in normals) else np.concatenate(normals)
    lights = dl.transform_lights(scene.lights, scene.camera.view, scene.light_space)
    r = scene.raster
    return mesa_render_frame(
        np.concatenate(verts), np.concatenate(faces), vn, np.asarray(scene.camera.view),
        np.asarray(scene.camera.projection), scene.width, scene.height,
        material_dict(o0.material), [light_dict(li) for li in lights],
        light_model_dict(scene.light_model),
        shade_model="flat" if o0.shading == "flat" else "smooth",
        cull=None if r.cull == "none" else r.cull, front_face=r.front_face,
        background=tuple(np.asarray(scene.background)), lights_space="eye",
        back_material=None if o0.back_material is None else material_dict(o0.back_material),
        normalize=True)   # difflight renormalises; n @ inv(M) is not unit under a scale


def _edges(mask):
    """Pixels whose 8-neighbourhood contains a different value of `mask` (int or bool)."""
    m = np.pad(mask, 1, mode="edge")
    out = np.zeros(mask.shape, bool)
    h, w = mask.shape
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            out |= m[1 + dy:1 + dy + h, 1 + dx:1 + dx + w] != mask
    return out


def compare(scene):
    ours = np.asarray(dl.render(scene))
    mesa = _mesa(scene)
    frags = dl.rasterize(scene)
    face = np.asarray(frags.face[..., 0])
    bad = np.any(np.abs(ours - mesa) > TOL, axis=-1)
    cov_ours = ours[..., 3] > 0.5
    cov_mesa = mesa[..., 3] > 0.5
    edge = _edges(cov_ours) | _edges(cov_mesa)
    if scene.objects[0].shading == "flat":
        edge |= _edges(face)
    frac = 1.0 - bad.mean()
    off_edge = bad & ~edge
    assert cov_ours.sum() > 0.1 * cov_ours.size, "the scene should cover a good part of the frame"
    assert frac >= 0.99, f"only {frac:.4f} of the pixels agree within 2/255"
    assert not off_edge.any(), (
        f"{off_edge.sum()} disagreeing pixels away from edges, e.g. {np.argwhere(off_edge)[:4]}"
        f" ours {ours[off_edge][:2]} mesa {mesa[off_edge][:2]}")
    return frac, int(bad.sum())


def _camera(eye=(0.0, -3.0, 2.5)):
    return dl.Camera.look_at(eye, (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), fovy=45.0,
                             aspect=1.0, near=0.1, far=100.0)


MAT = dl.Material(ambient=(0.2, 0.15, 0.1, 1.0), diffuse=(0.7, 0.5, 0.3, 1.0),
                  specular=(0.6, 0.6, 0.6, 1.0), shininess=24.0)
LIGHT = dl.Light.point((2.0, -2.0, 3.0), diffuse=(1.0, 1.0, 1.0, 1.0),
                       specular=(1.0, 1.0, 1.0, 1.0), ambient=(0.1, 0.1, 0.1, 1.0))


def _scene(objects, size=48, cull="none", front_face="ccw", lights=(LIGHT,), eye=None,
           two_side=False, background=(0.1, 0.2, 0.3, 0.0)):
    return dl.Scene(objects=objects, lights=lights,
                    camera=_camera() if eye is None else _camera(eye),
                    light_model=dl.LightModel(two_side=two_side), width=size, height=size,
                    background=background,
                    raster=dl.RasterSettings(mode="hard", cull=cull, front_face=front_face))


@pytest.mark.parametrize("shading", ["gouraud", "flat"])
def test_torus_point_light(shading):
    mesh = dl.torus(1.0, 0.4, 24, 12)
    compare(_scene([dl.Object(mesh, material=MAT, shading=shading)]))


@pytest.mark.parametrize("cull", ["back", "front"])
def test_sphere_culling(cull):
    mesh = dl.uv_sphere(1.0, 16, 8)
    # culling the front faces leaves the inside of the far half of the sphere
    compare(_scene([dl.Object(mesh, material=MAT, shading="gouraud")], cull=cull))


def test_clockwise_front_face_culls_the_outside():
    # glFrontFace(GL_CW) + glCullFace(GL_BACK): the outside of a CCW torus is culled, the
    # inner (far) side is what remains.
    mesh = dl.torus(1.0, 0.4, 24, 12)
    compare(_scene([dl.Object(mesh, material=MAT, shading="gouraud")], cull="back",
                   front_face="cw"))


def test_two_objects_directional_and_point_light():
    torus = dl.Object(dl.torus(0.8, 0.3, 24, 12), transform=dl.translate((-0.6, 0.0, 0.0)),
                      material=MAT, shading="gouraud")
    ball = dl.Object(dl.uv_sphere(0.5, 16, 8), transform=dl.translate((0.7, -0.4, 0.3)),
                     material=MAT, shading="gouraud")
    lights = (LIGHT, dl.Light.directional((-1.0, -0.5, 1.0), diffuse=(0.3, 0.3, 0.6, 1.0)))
    compare(_scene([torus, ball], lights=lights))


def test_two_sided_lighting_inside_an_open_cylinder():
    mesh = dl.cylinder(0.8, 1.6, 24, caps=False)
    back = dl.Material(ambient=(0.1, 0.2, 0.1, 1.0), diffuse=(0.2, 0.8, 0.2, 1.0))
    obj = dl.Object(mesh, material=MAT, back_material=back, shading="gouraud")
    compare(_scene([obj], two_side=True, eye=(0.0, -2.2, 2.6)))


def test_flat_cube_scaled_and_rotated():
    tr = dl.rotate(30.0, (0.0, 0.0, 1.0)) @ dl.rotate(20.0, (1.0, 0.0, 0.0))
    obj = dl.Object(dl.cube(1.2), transform=tr, material=MAT, shading="flat")
    compare(_scene([obj], size=40))


def test_mesa_comparison_can_fail():
    # The comparison is sensitive: a wrong light position is detected.
    mesh = dl.torus(1.0, 0.4, 24, 12)
    scene = _scene([dl.Object(mesh, material=MAT, shading="gouraud")])
    wrong = dl.Scene(objects=scene.objects, lights=(dl.Light.point((-2.0, -2.0, 3.0),
                     diffuse=(1.0, 1.0, 1.0, 1.0), specular=(1.0, 1.0, 1.0, 1.0)),),
                     camera=scene.camera, width=48, height=48, background=scene.background,
                     raster=scene.raster)
    ours = np.asarray(dl.render(wrong))
    mesa = _mesa(scene)
    assert np.mean(np.any(np.abs(ours - mesa) > TOL, axis=-1)) > 0.05
    assert jnp.isfinite(ours).all()


def test_floor_through_the_near_plane_is_clipped_as_gl_clips_it():
    # Vertices between the eye and the near plane (0 < w < near): GL clips the triangles,
    # difflight drops the fragments in front of the near plane; the frames agree.
    cam = dl.Camera.look_at((0.0, -1.0, 0.3), (0.0, 2.0, 0.0), (0.0, 0.0, 1.0), fovy=90.0,
                            near=0.5, far=20.0)
    obj = dl.Object(dl.plane(8.0, 4), transform=dl.translate((0.0, 3.0, 0.0)), material=MAT,
                    shading="gouraud")
    scene = dl.Scene(objects=[obj], lights=(LIGHT,), camera=cam, width=40, height=40,
                     background=(0.1, 0.2, 0.3, 0.0), raster=dl.RasterSettings(mode="hard"))
    eye = np.asarray(obj.mesh.vertices) + [0.0, 3.0, 0.0]
    depth = -(eye @ np.asarray(cam.view)[:3, :3].T + np.asarray(cam.view)[:3, 3])[:, 2]
    assert np.any((depth > 0) & (depth < 0.5)) and np.all(depth > 0)
    compare(scene)


def test_edges_through_pixel_centres_fill_the_pixels_mesa_fills():
    """A square whose four edges run through pixel centres (window 4.5 .. 10.5): the same 36
    pixels as Mesa, whose fill rule keeps the left and the bottom edge (y up). Before, the
    top row was kept instead and the whole square sat a row higher."""
    n = 16
    q = np.array([[4.5, 4.5], [10.5, 4.5], [10.5, 10.5], [4.5, 10.5]]) / n * 2 - 1
    mesh = dl.Mesh(np.concatenate([q, np.zeros((4, 1))], axis=1), np.array([[0, 1, 2],
                                                                             [0, 2, 3]]))
    obj = dl.Object(mesh, material=dl.Material(emission=(0.5, 0.5, 0.5, 1.0)), shading="flat")
    scene = dl.Scene(objects=[obj], lights=(dl.Light(),),
                     camera=dl.Camera(view=np.eye(4), projection=np.eye(4)), width=n, height=n,
                     raster=dl.RasterSettings(mode="hard"))
    ours = np.asarray(dl.rasterize(scene).face[..., 0]) >= 0
    mesa = _mesa(scene)[..., 3] > 0.5
    assert ours.sum() == 36
    np.testing.assert_array_equal(ours, mesa)
