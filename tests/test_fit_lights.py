"""Lights recovered from rendered images, and the light-intensity x albedo ambiguity.

Scene size: the sphere's diameter, 2. Targets are 32 x 32 (spots 48 x 48) renders.
"""

import dataclasses

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
from fit_scenes import PLASTIC, sphere_scene, white_point, with_material

import difflight as dl
import fitting

SCENE_SIZE = 2.0


@pytest.mark.parametrize("shading,mode", [
    ("phong", "hard"), pytest.param("gouraud", "soft", marks=pytest.mark.slow)])
def test_point_light_position(shading, mode):
    p = np.array([1.5, -2.0, 2.5])
    tgt = dl.render(sphere_scene(lights=[white_point(p)], shading=shading, mode=mode))
    start = sphere_scene(lights=[white_point(p + [0.6, 0.5, -0.4])], shading=shading, mode=mode)
    r = fitting.fit(start, tgt, free=["lights[0].position"], warm_start=False)
    assert r.success, r.summary()
    assert np.linalg.norm(r.value("lights[0].position") - p) < 1e-3 * SCENE_SIZE
    w = np.asarray(r.scene.lights[0].position)[3]
    assert w == 1.0  # w held


def test_a_start_without_gradient_is_named_as_a_possible_cause():
    """A point light starting inside the sphere lights nothing the camera sees: the fit cannot
    move, and the warning only advised adding targets (which determine the position: from
    outside the same target gives it to 1e-13)."""
    p = np.array([1.5, -2.0, 2.5])
    tgt = dl.render(sphere_scene(lights=[white_point(p)]))
    r = fitting.fit(sphere_scene(lights=[white_point(np.array([0.2, -0.2, 0.5]))]), tgt,
                    free=["lights[0].position"], warm_start=False)
    assert not r.success and any(p.undetermined for p in r.parameters)
    assert any("the start may be where they have no effect" in w for w in r.warnings)


def test_attenuation_factors():
    p = np.array([0.9, -1.2, 1.5])
    att = dict(constant_attenuation=0.5, linear_attenuation=0.3, quadratic_attenuation=0.1)
    tgt = dl.render(sphere_scene(lights=[white_point(p, **att)]))
    start = sphere_scene(lights=[white_point(p, constant_attenuation=1.0, linear_attenuation=0.05,
                                             quadratic_attenuation=0.3)])
    free = [f"lights[0].{k}" for k in att]
    r = fitting.fit(start, tgt, free=free, warm_start=False)
    assert r.success, r.summary()
    for k, v in att.items():
        np.testing.assert_allclose(r.value(f"lights[0].{k}"), v, rtol=1e-6)


# --- spot lights -------------------------------------------------------------------------------

SPOT_AT = np.array([0.9, -1.2, 1.5])
_aim = -SPOT_AT / np.linalg.norm(SPOT_AT)
SPOT_DIR = (_aim + [0.05, 0.0, 0.03]) / np.linalg.norm(_aim + [0.05, 0.0, 0.03])
START_DIR = (_aim + [-0.06, 0.08, 0.0]) / np.linalg.norm(_aim + [-0.06, 0.08, 0.0])
SPOT_FREE = ["lights[0].spot_direction", "lights[0].spot_cutoff", "lights[0].spot_exponent"]
SOFTNESS = 2e-3


def _spot_scene(direction, cutoff, exponent):
    light = dl.Light.spot(SPOT_AT, direction, cutoff, exponent, diffuse=(1, 1, 1, 1),
                          specular=(1, 1, 1, 1))
    return sphere_scene(lights=[light], n=48)


def _angle_deg(a, b):
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    return np.degrees(np.arccos(np.clip(a @ b, -1, 1)))


def test_spot_direction_cutoff_exponent_from_a_soft_edged_target():
    """Target rendered with the model's own soft cone edge: recovered to ~1e-6."""
    truth = _spot_scene(SPOT_DIR, 25.0, 10.0)
    eff = tuple(dataclasses.replace(e, spot_softness=SOFTNESS)
                for e in dl.scene_effects(truth, free=SPOT_FREE))
    tgt = dl.render(truth, effects=eff)
    r = fitting.fit(_spot_scene(START_DIR, 32.0, 3.0), tgt, free=SPOT_FREE,
                    spot_softness=SOFTNESS, warm_start=False, max_steps=200,
                    refine_hard_edge=False)
    assert r.success and r.spot_softness == SOFTNESS, r.summary()
    assert _angle_deg(r.value("lights[0].spot_direction"), SPOT_DIR) < 1e-4
    np.testing.assert_allclose(r.value("lights[0].spot_cutoff"), 25.0, rtol=1e-5)
    np.testing.assert_allclose(r.value("lights[0].spot_exponent"), 10.0, rtol=1e-5)
    # the direction keeps its length (GL normalises it) and stays a unit vector here
    np.testing.assert_allclose(np.linalg.norm(r.value("lights[0].spot_direction")), 1.0)


def test_spot_from_a_gl_hard_edged_target():
    """Target with GL's hard cone edge, from a start 6 degrees off in direction: the soft-edged
    fit, then the hard-edged solves (`fitting._hard_edge`), recover the direction and the
    exponent exactly and the cutoff inside the interval GL's edge cannot tell apart (here
    [24.93, 25.03] on 48 x 48 pixels), which is its reported error."""
    tgt = dl.render(_spot_scene(SPOT_DIR, 25.0, 10.0))
    r = fitting.fit(_spot_scene(START_DIR, 32.0, 3.0), tgt, free=SPOT_FREE,
                    spot_softness=SOFTNESS, warm_start=False, max_steps=200)
    assert r.success and r.refined_hard_edge and r.rms < 1e-9, r.summary()
    assert _angle_deg(r.value("lights[0].spot_direction"), SPOT_DIR) < 1e-6
    np.testing.assert_allclose(r.value("lights[0].spot_exponent"), 10.0, rtol=1e-8)
    (note,) = [w for w in r.warnings if "renders the targets alike" in w]
    lo, hi = (float(x) for x in note.split(" in [")[1].split("]")[0].split(", "))
    cut = float(r.value("lights[0].spot_cutoff")[0])
    assert lo <= 25.0 <= hi and lo <= cut <= hi and hi - lo < 0.2, note
    row = {p.name: p for p in r.parameters}["lights[0].spot_cutoff"]
    assert row.stderr == pytest.approx((hi - lo) / np.sqrt(12.0), rel=0.02)


def test_a_gl_target_fitted_from_the_truth_stays_there():
    """The soft edge's optimum is not GL's: started at the truth, the soft fit moved the
    direction 0.35 degrees and the exponent to 9.82 +- 0.01, 'converged', while the truth
    renders the target exactly. The hard-edged solve after it comes back to the truth."""
    truth = _spot_scene(SPOT_DIR, 25.0, 10.0)
    # one component of a colour free too: its selection was not spelt back for the hard-edged
    # solve, which was skipped without a word (refined_hard_edge False, RMS 2.4e-4)
    r = fitting.fit(truth, dl.render(truth), free=SPOT_FREE + ["material.diffuse.r"],
                    warm_start=False, max_steps=200)
    assert r.success and r.refined_hard_edge and r.spot_softness > 0, r.summary()
    assert r.rms < 1e-9
    assert _angle_deg(r.value("lights[0].spot_direction"), SPOT_DIR) < 1e-6
    np.testing.assert_allclose(r.value("lights[0].spot_exponent"), 10.0, rtol=1e-8)
    assert abs(float(r.value("lights[0].spot_cutoff")[0]) - 25.0) < 0.1


def test_a_free_direction_of_a_spot_with_exponent_0_moves_on_a_soft_edge():
    """With exponent 0 only the cone's edge tells the direction. Before, the edge was soft
    only for a free cutoff: the direction (cutoff held) had no gradient, stayed 6.1 degrees
    off and was called undetermined by the targets."""
    truth = _spot_scene(SPOT_DIR, 25.0, 0.0)
    r = fitting.fit(_spot_scene(START_DIR, 25.0, 0.0), dl.render(truth),
                    free=["lights[0].spot_direction"], max_steps=100)
    assert r.spot_softness > 0
    # 4.5 degrees off at the start; 0.05 at the end, where GL renders the target exactly (only
    # pixels tell the edge: the truth and the result render alike)
    assert _angle_deg(START_DIR, SPOT_DIR) > 4.0
    assert _angle_deg(r.value("lights[0].spot_direction"), SPOT_DIR) < 0.1
    assert r.rms < 1e-9, r.summary()
    assert not any(p.undetermined for p in r.parameters)
    with pytest.raises(ValueError, match="spot_softness is used only when"):
        fitting.fit(truth, dl.render(truth), free=["lights[0].spot_exponent"],
                    spot_softness=1e-3)


@pytest.mark.parametrize("start_dir", [SPOT_DIR, START_DIR], ids=["true dir", "wrong dir"])
def test_cone_edge_outside_the_image_leaves_the_cutoff_undetermined(start_dir):
    """A cone wider than the sphere: no pixel sees its edge, so the cutoff is not determined."""
    tgt = dl.render(_spot_scene(SPOT_DIR, 60.0, 10.0))
    r = fitting.fit(_spot_scene(start_dir, 70.0, 3.0), tgt, free=SPOT_FREE,
                    spot_softness=SOFTNESS, warm_start=False, max_steps=200)
    rows = {p.name: p for p in r.parameters}
    assert rows["lights[0].spot_cutoff"].undetermined
    # ... and says so after the hard-edged solve too (its warning and `undetermined` entry
    # were the second solve's, which holds the cutoff: a row "undetermined", no warning)
    assert r.refined_hard_edge == (start_dir is START_DIR)
    assert any(u == ("lights[0].spot_cutoff",) for u in r.undetermined), r.undetermined
    assert any("do not determine lights[0].spot_cutoff" in w for w in r.warnings), r.warnings
    assert not rows["lights[0].spot_exponent"].undetermined
    np.testing.assert_allclose(r.value("lights[0].spot_exponent"), 10.0, rtol=1e-4)


@pytest.mark.slow   # (CI runs the slow tests; the default run stays under 10 min)
def test_a_cone_edge_no_pixel_sees_gets_the_interval_gl_allows_as_its_error():
    """A spot cone (25 degrees) a little wider than the lit part of a torus: every cutoff
    from ~24 degrees up renders the target alike with GL's hard edge. The soft edge's tails
    reach the lit pixels, so the Jacobian alone gave 28.08 +- 0.06 (`fitting._cutoff`)."""
    def scene(cutoff, exponent, direction, linear):
        light = dl.Light.spot((0.0, -1.5, 3.0), direction, cutoff, exponent,
                              diffuse=(1, 1, 1, 1), specular=(1, 1, 1, 1),
                              linear_attenuation=linear)
        return dl.Scene(objects=[dl.Object(mesh=dl.torus(1.0, 0.4, 32, 16), material=PLASTIC,
                                           shading="phong")],
                        lights=[light], camera=dl.Camera.look_at((0.0, -3.0, 2.5)),
                        width=64, height=64, raster=dl.RasterSettings(mode="hard"))
    tgt = dl.render(scene(25.0, 8.0, (0.0, 0.4, -1.0), 0.1))
    free = ["lights[0].spot_cutoff", "lights[0].spot_exponent", "lights[0].spot_direction",
            "lights[0].linear_attenuation"]
    r = fitting.fit(scene(35.0, 2.0, (0.2, 0.2, -1.0), 0.3), tgt, free=free)
    np.testing.assert_allclose(r.value("lights[0].spot_exponent"), 8.0, rtol=1e-3)
    row = {p.name: p for p in r.parameters}["lights[0].spot_cutoff"]
    note = [w for w in r.warnings if "renders the targets alike" in w]
    assert len(note) == 1 and "[23.7" in note[0] and ", 90]" in note[0], r.warnings
    assert row.stderr == pytest.approx((90.0 - 23.73) / np.sqrt(12.0), rel=1e-3)
    assert abs(row.value - 25.0) < row.stderr


# --- the ambiguity -------------------------------------------------------------------------

_GREY = jnp.asarray([0.3, 0.3, 0.3, 1.0])
_FREE = ["lights[0].diffuse", "material.diffuse"]
_HELPER_ON = dl.Light.directional((0.0, -1.0, 1.0), diffuse=(0.9, 0.9, 0.9, 1))
_HELPER_OFF = dl.Light.directional((0.0, -1.0, 1.0))


def _amb_scene(light_diffuse, material, helper):
    return with_material(sphere_scene(lights=[white_point(diffuse=light_diffuse), helper]),
                         material)


def test_light_times_albedo_from_one_view_is_undetermined():
    tgt = dl.render(_amb_scene((0.8, 0.7, 0.6, 1), PLASTIC, _HELPER_OFF))
    start = _amb_scene((0.4, 0.4, 0.4, 1), eqx.tree_at(lambda m: m.diffuse, PLASTIC, _GREY),
                       _HELPER_OFF)
    r = fitting.fit(start, tgt, free=_FREE, warm_start=False)
    # No divergence, no NaN: the fit reproduces the image with one of the many solutions.
    assert r.success and r.rms < 1e-8, r.summary()
    assert all(np.isfinite(p.value) for p in r.parameters)
    assert all(p.undetermined and np.isinf(p.stderr) for p in r.parameters)
    assert r.undetermined == [("lights[0].diffuse", "objects[0].material.diffuse")]
    assert any("lights[0].diffuse x objects[0].material.diffuse" in w for w in r.warnings)
    # what is determined is the product
    prod = r.value("lights[0].diffuse") * r.value("material.diffuse")
    np.testing.assert_allclose(prod, np.array([0.8, 0.7, 0.6]) * np.asarray(PLASTIC.diffuse)[:3],
                               rtol=1e-6)


def test_a_second_view_with_a_known_light_resolves_it():
    truth = [_amb_scene((0.8, 0.7, 0.6, 1), PLASTIC, h) for h in (_HELPER_OFF, _HELPER_ON)]
    tgts = [dl.render(s) for s in truth]
    grey = eqx.tree_at(lambda m: m.diffuse, PLASTIC, _GREY)
    views = [_amb_scene((0.4, 0.4, 0.4, 1), grey, h) for h in (_HELPER_OFF, _HELPER_ON)]
    r = fitting.fit(views[0], tgts, views=views, free=_FREE, warm_start=False)
    assert r.success, r.summary()
    assert not r.undetermined and not any(p.undetermined for p in r.parameters)
    np.testing.assert_allclose(r.value("lights[0].diffuse"), [0.8, 0.7, 0.6], rtol=1e-6)
    np.testing.assert_allclose(r.value("material.diffuse"), np.asarray(PLASTIC.diffuse)[:3],
                               rtol=1e-6)
    # both fitted views carry the fitted values
    for v in r.views:
        np.testing.assert_allclose(np.asarray(v.lights[0].diffuse)[:3], [0.8, 0.7, 0.6],
                                   rtol=1e-6)


@pytest.mark.slow
def test_views_as_functions_of_the_scene():
    """A second camera given as a function of the fitted scene."""
    cam2 = dl.Camera.look_at((3.0, 0.0, 1.0))
    move = _move_camera(cam2)
    truth = sphere_scene(PLASTIC)
    tgts = [dl.render(truth), dl.render(move(truth))]
    start = with_material(sphere_scene(), eqx.tree_at(lambda m: m.diffuse, PLASTIC, _GREY))
    r = fitting.fit(start, tgts, views=[None, move], free=["material.diffuse"], warm_start=False)
    assert r.success, r.summary()
    np.testing.assert_allclose(r.value("material.diffuse"), np.asarray(PLASTIC.diffuse)[:3],
                               rtol=1e-6)


def _move_camera(cam):
    def move(scene):
        return eqx.tree_at(lambda s: s.camera, scene, cam)
    return move


def test_selections_are_spelt_back_for_the_hard_edged_solve():
    """`free_specs` turns a parsed selection back into paths that parse to it again."""
    from fitting import _free as F
    from fitting._hard_edge import free_specs
    s = _spot_scene(SPOT_DIR, 25.0, 10.0)
    for spec in (["material.diffuse.r"], ["lights[0].position[2]"], ["objects[0].transform[0,3]"],
                 ["lights[0].spot_direction[0]"], ["lights[0].spot_direction"],
                 ["material.shininess"], ["material.diffuse[0]", "material.diffuse[2]"],
                 ["objects[0].transform"], ["material.diffuse"]):
        (p,) = F.parse_free(s, spec)
        back = free_specs(s, p)
        assert back is not None, spec
        assert F.parse_free(s, back) == (p,), (spec, back)
