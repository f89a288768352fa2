"""Light terms (everything but the material) + apply_material == the lighting equation.

`difflight.lighting_terms` / `shade_terms` are the material-fitting hot path: they must give
the image `shade_fragments` gives, for every shading mode, light kind, both specular models,
local viewer, two-sided lighting with a back material, several lights in a group, emission,
hard and soft rasterisation; and the same gradients with respect to the material.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import random_light, random_light_model, random_material, random_points

import difflight as dl
from difflight._lighting import shade
from difflight._terms import apply_material, light_terms_at

KINDS = ("directional", "directional_spot", "point", "spot")


@pytest.mark.parametrize("model,local_viewer", [("blinn-phong", False), ("phong", True)])
def test_points_terms_equal_shade(model, local_viewer):
    rng = np.random.default_rng(7)
    V, n = random_points(rng, 400)
    V = V + np.array([0.0, 0.0, -4.0])
    lights = [random_light(rng, k) for k in KINDS] + [random_light(rng, "spot")]
    lm = random_light_model(rng, local_viewer=local_viewer, specular=model, two_side=True)
    front, back = random_material(rng), random_material(rng)
    ff = rng.uniform(size=400) < 0.6
    eff = dl.shade_effects((front, back), lights, lm)
    want = shade(eff, V, n, front, lights, lm, back_material=back, front_facing=ff)
    terms = light_terms_at(eff, jnp.asarray(V), jnp.asarray(n), lights, lm, front_facing=ff)
    got = apply_material(eff, terms, front, back, front_facing=ff)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


@pytest.mark.parametrize("n_points", [400, 3])
def test_a_group_of_directional_spot_lights(n_points):
    """A directional spot light's cone factor is the same at every point: for two of them in
    one group the ambient term was an (L, L) product (a shape error), and for three on three
    points silently wrong colours (0.015 off)."""
    rng = np.random.default_rng(11)
    V, n = random_points(rng, n_points)
    V = V + np.array([0.0, 0.0, -4.0])
    lights = [random_light(rng, "directional_spot") for _ in range(3)]
    lm = random_light_model(rng)
    mat = random_material(rng)
    eff = dl.shade_effects((mat,), lights, lm)
    assert len(eff.light_groups()) == 1
    want = shade(eff, V, n, mat, lights, lm)
    got = apply_material(eff, light_terms_at(eff, jnp.asarray(V), jnp.asarray(n), lights, lm),
                         mat)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def test_terms_leave_out_what_the_effects_leave_out():
    rng = np.random.default_rng(1)
    V, n = random_points(rng, 10)
    m = dl.Material(specular=(0, 0, 0, 1))
    light = dl.Light.directional((0.0, 0.0, 1.0), diffuse=(1, 1, 1, 1))
    lm = dl.LightModel(ambient=(0, 0, 0, 1))
    eff = dl.shade_effects(m, [light], lm)
    t = light_terms_at(eff, jnp.asarray(V - [0, 0, 3]), jnp.asarray(n), [light], lm)
    assert t.spec_log is None and t.spec_gain is None and t.ambient is None
    assert t.diffuse is not None


def _scene(mode="hard", two_side=False, n_lights=2):
    """A Gouraud torus, a flat cube and a Phong sphere (each with a back material when
    two-sided) under a point and a spot light."""
    mesh = dl.torus(1.0, 0.4, 16, 8)
    cam = dl.Camera.look_at((0.0, -3.0, 2.5), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), fovy=45.0)
    lights = [dl.Light.point((2.0, -2.0, 3.0), diffuse=(1, 1, 1, 1), specular=(1, 1, 1, 1),
                             linear_attenuation=0.1),
              dl.Light.spot((-2.0, -1.0, 3.0), (1.0, 0.5, -1.5), cutoff=40.0, exponent=2.0,
                            diffuse=(0.6, 0.5, 0.4, 1), specular=(0.5, 0.5, 0.5, 1))][:n_lights]
    front = dl.Material(ambient=(0.2, 0.1, 0.05, 1), diffuse=(0.7, 0.3, 0.2, 1),
                        specular=(0.5, 0.4, 0.3, 1), emission=(0.05, 0.0, 0.02, 1),
                        shininess=30.0)
    back = dl.Material(diffuse=(0.1, 0.6, 0.2, 1), specular=(0.2, 0.2, 0.2, 1), shininess=5.0)
    raster = dl.RasterSettings(mode=mode, sigma=1.0, gamma=1e-2, candidates=4)
    bm = back if two_side else None
    objs = [dl.Object(mesh, material=front, back_material=bm, shading="gouraud"),
            dl.Object(dl.cube(0.5), transform=dl.translate((0.0, 0.0, 0.8)), material=front,
                      back_material=bm, shading="flat"),
            dl.Object(dl.icosphere(0.35, 2), transform=dl.translate((0.9, -0.6, 0.3)),
                      material=front, back_material=bm, shading="phong")]
    return dl.Scene(objects=objs, lights=lights, camera=cam, width=40, height=40,
                    raster=raster, light_model=dl.LightModel(two_side=two_side,
                                                             ambient=(0.1, 0.1, 0.1, 1)))


OTHER = dl.Material(ambient=(0.3, 0.2, 0.1, 1), diffuse=(0.2, 0.8, 0.5, 1),
                    specular=(0.9, 0.9, 0.9, 1), emission=(0.0, 0.1, 0.0, 1), shininess=70.0)
FREE = tuple(f"objects[{i}].material.{f}" for i in range(3) for f in ("specular", "emission"))


def _with_materials(scene, m):
    return eqx.tree_at(lambda s: [o.material for o in s.objects], scene, [m] * 3)


@pytest.mark.parametrize("mode,two_side", [("hard", False), ("hard", True), ("soft", True)])
def test_shade_terms_equals_shade_fragments(mode, two_side):
    scene = _scene(mode, two_side)
    frags = dl.rasterize(scene)
    eff = dl.scene_effects(scene, free=FREE)
    terms = dl.lighting_terms(scene, frags, effects=eff)
    for sc in (scene, _with_materials(scene, OTHER)):      # terms hold for any material
        want = dl.shade_fragments(sc, frags, effects=eff)
        got = dl.shade_terms(sc, frags, terms, effects=eff)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
        assert float(jnp.max(want[..., :3])) > 0.3    # the scene is lit


def test_shade_terms_material_gradient_equals_shade_fragments():
    scene = _scene("soft", two_side=True)
    frags = dl.rasterize(scene)
    eff = dl.scene_effects(scene, free=FREE)
    terms = dl.lighting_terms(scene, frags, effects=eff)
    w = jnp.asarray(np.random.default_rng(3).uniform(0, 1, (40, 40, 4)))

    def loss(ms, fn):
        sc = eqx.tree_at(lambda s: [o.material for o in s.objects], scene, list(ms))
        return jnp.sum(w * fn(sc))

    ms = (OTHER,) * 3
    g_ref = jax.grad(loss)(ms, lambda sc: dl.shade_fragments(sc, frags, effects=eff))
    g_new = jax.grad(loss)(ms, lambda sc: dl.shade_terms(sc, frags, terms, effects=eff))
    for i in range(3):
        for f in ("ambient", "diffuse", "specular", "emission", "shininess"):
            a, b = getattr(g_new[i], f), getattr(g_ref[i], f)
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9, err_msg=f"{i} {f}")
            assert float(jnp.max(jnp.abs(b))) > 0, f"{i} {f}"


def test_shade_terms_refuses_terms_of_another_scene():
    scene = _scene()
    frags = dl.rasterize(scene)
    terms = dl.lighting_terms(scene, frags)
    with pytest.raises(ValueError, match="terms hold 1 object"):
        dl.shade_terms(scene, frags, eqx.tree_at(lambda t: t.objects, terms, terms.objects[:1]))


def test_terms_of_an_unlit_scene_keep_emission():
    """No light and no global ambient: only emission shows, and the terms path agrees."""
    scene = _scene("hard")
    glow = dl.Material(ambient=(0.3, 0.2, 0.1, 1), emission=(0.2, 0.4, 0.1, 1))
    scene = dataclasses.replace(_with_materials(scene, glow), lights=(), light_space=(),
                                light_model=dl.LightModel(ambient=(0, 0, 0, 1)))
    frags = dl.rasterize(scene)
    eff = dl.scene_effects(scene, free=("objects[0].material.emission",))
    terms = dl.lighting_terms(scene, frags, effects=eff)
    want = dl.shade_fragments(scene, frags, effects=eff)
    np.testing.assert_allclose(dl.shade_terms(scene, frags, terms, effects=eff), want, atol=1e-12)
    covered = np.asarray(frags.coverage) > 0
    np.testing.assert_allclose(np.asarray(want)[covered][:, :3], [[0.2, 0.4, 0.1]] * covered.sum(),
                               atol=1e-12)


def test_terms_carry_their_effects():
    """A material the terms' effects leave out (specular, made with k_s = 0) cannot be applied
    silently wrong: shade_terms uses the terms' effects and refuses others."""
    scene = _scene("hard")
    dull = _with_materials(scene, dl.Material(specular=(0, 0, 0, 1)))
    frags = dl.rasterize(dull)
    terms = dl.lighting_terms(dull, frags)                       # no specular terms
    shiny_eff = dl.scene_effects(_with_materials(scene, OTHER))
    assert shiny_eff != terms.effects
    with pytest.raises(ValueError, match="effects differ"):
        dl.shade_terms(_with_materials(scene, OTHER), frags, terms, effects=shiny_eff)
    img = dl.shade_terms(dull, frags, terms)
    np.testing.assert_allclose(img, dl.shade_fragments(dull, frags), atol=1e-12)


@pytest.mark.parametrize("mode,samples,in_order", [("hard", 1, True), ("hard", 2, False),
                                                   ("soft", 1, False)])
def test_shade_live_equals_the_image_at_the_live_pixels(mode, samples, in_order):
    """Hard mode without supersampling has one slot per covered pixel, in pixel order: the
    gather table is the identity and is skipped; the others gather. Same colours either way."""
    scene = _scene(mode)
    scene = eqx.tree_at(lambda s: s.raster, scene,
                        dataclasses.replace(scene.raster, samples=samples))
    scene = eqx.tree_at(lambda s: s.background, scene, jnp.asarray([0.1, 0.2, 0.3, 1.0]))
    frags = dl.rasterize(scene)
    eff = dl.scene_effects(scene, free=FREE)
    terms = dl.lighting_terms(scene, frags, effects=eff)
    live = dl.live_pixels(frags)
    assert live.in_order is in_order
    valid = np.asarray(live.valid)
    assert valid.sum() > 200 and not valid.all()         # padding rows are there
    for sc in (scene, _with_materials(scene, OTHER)):
        img = np.asarray(dl.shade_terms(sc, frags, terms, effects=eff)).reshape(-1, 4)
        got = np.asarray(jax.jit(lambda s: dl.shade_live(s, frags, terms, live, eff))(sc))
        np.testing.assert_allclose(got[valid], img[np.asarray(live.pixels)[valid]], rtol=0,
                                   atol=1e-12)
        np.testing.assert_allclose(got[~valid, :3], np.broadcast_to(
            np.asarray(live.background)[~valid, None] * [0.1, 0.2, 0.3], got[~valid, :3].shape),
            atol=1e-12)
