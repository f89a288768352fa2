"""Rasterising inside a user's `jit` with the plan of the concrete scene (`plan_for_jit`): the
same images and gradients as outside `jit`, and a clear error when geometry outgrows it."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import difflight as dl

LIGHT = dl.Light.point((0.5, -1.0, 3.0), diffuse=(1.0, 1.0, 1.0, 1.0),
                       specular=(1.0, 1.0, 1.0, 1.0))
MAT = dl.Material(diffuse=(0.6, 0.5, 0.4, 1.0), specular=(0.4, 0.4, 0.4, 1.0), shininess=10.0)


def torus_scene(mode, shading, eye=(0.3, -3.0, 2.5), size=32):
    # eye off the torus' mirror plane: from (0, -3, 2.5) one vertex's gradient differed by 1.5%
    # between this suite's quick-compiled whole-program jit and the eager path (or either
    # compile flag alone), jit fallback plan included: a tie the last bits decide
    cam = dl.Camera.look_at(eye, (0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    return dl.Scene(objects=[dl.Object(dl.torus(1.0, 0.4, 24, 12), material=MAT,
                                       shading=shading)],
                    lights=[LIGHT], camera=cam, width=size, height=size,
                    background=(0.2, 0.3, 0.4, 0.0),
                    raster=dl.RasterSettings(mode=mode, sigma=1.0, gamma=1e-2, candidates=4))


@pytest.mark.parametrize("mode,shading", [
    ("soft", "gouraud"), ("hard", "phong"),
    # (the other two pairs take another 25 s: with the slow tests)
    pytest.param("hard", "gouraud", marks=pytest.mark.slow),
    pytest.param("soft", "phong", marks=pytest.mark.slow)])
def test_jit_with_the_plan_renders_and_differentiates_as_outside(mode, shading):
    scene = torus_scene(mode, shading)
    planned = dl.plan_for_jit(scene)
    r = planned.raster
    assert r.plan is not None and r.slots is not None and not r.plan.exact
    eager_plan = dl.raster_plan(scene)
    assert r.plan.faces_per_tile == eager_plan.faces_per_tile
    assert [p[:2] for p in r.plan.phases] == [p[:2] for p in eager_plan.phases]
    filled = int(np.count_nonzero(np.asarray(dl.rasterize(scene).face) >= 0))
    assert filled <= r.slots <= scene.width * scene.height * scene.raster.candidates
    want = np.asarray(dl.render(scene))
    np.testing.assert_array_equal(np.asarray(dl.render(planned)), want)  # eager: plan unread
    np.testing.assert_allclose(np.asarray(jax.jit(dl.render)(planned)), want, atol=1e-12)

    W = jnp.asarray(np.random.default_rng(0).uniform(0.5, 1.5, want.shape))

    def loss(verts, mat, light, sc):
        sc = eqx.tree_at(lambda s: s.objects[0].mesh.vertices, sc, verts)
        sc = eqx.tree_at(lambda s: s.objects[0].material, sc, mat)
        sc = eqx.tree_at(lambda s: s.lights[0], sc, light)
        return jnp.sum(dl.render(sc) * W)

    args = (scene.objects[0].mesh.vertices, scene.objects[0].material, scene.lights[0])
    va, ga = jax.value_and_grad(loss, argnums=(0, 1, 2))(*args, scene)
    vb, gb = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))(*args, planned)
    np.testing.assert_allclose(float(vb), float(va), rtol=1e-12)
    for a, b in zip(jax.tree_util.tree_leaves(ga), jax.tree_util.tree_leaves(gb), strict=True):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-9, atol=1e-9)
    assert np.abs(np.asarray(ga[0])).max() > 0        # the vertices (traced geometry) move it


def test_geometry_that_outgrows_the_plan_raises_naming_the_fix():
    far = torus_scene("soft", "phong", eye=(0.0, -6.0, 5.0))
    planned = dl.plan_for_jit(far, headroom=1.0)
    near_cam = dl.Camera.look_at((0.0, -2.2, 1.6), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0))

    @jax.jit
    def render_from(cam):
        return dl.render(dataclasses.replace(planned, camera=cam))

    # the far plan still fits the far camera inside jit
    np.testing.assert_allclose(np.asarray(render_from(far.camera)), np.asarray(dl.render(far)),
                               atol=1e-12)
    with pytest.raises(Exception, match="traced .inside jit, vmap.*plan_for_jit"):
        jax.block_until_ready(render_from(near_cam))


def test_too_few_slots_raise_naming_the_fix():
    scene = dl.plan_for_jit(torus_scene("soft", "gouraud"))
    small = dataclasses.replace(scene, raster=dataclasses.replace(scene.raster, slots=16))
    with pytest.raises(Exception, match="RasterSettings.slots"):
        jax.block_until_ready(jax.jit(dl.render)(small))


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="slots"):
        dl.RasterSettings(slots=0)
    with pytest.raises(ValueError, match="RasterPlan"):
        dl.RasterSettings(plan="plan")
    with pytest.raises(ValueError, match="headroom"):
        dl.plan_for_jit(torus_scene("hard", "flat"), headroom=0.5)
    with pytest.raises(ValueError, match="outside jit"):
        jax.jit(lambda s: dl.plan_for_jit(s).width)(torus_scene("hard", "flat"))


def test_a_zooming_camera_rarely_needs_a_new_binning_plan():
    """A plan that replaces an outgrown one gets room to grow into: a camera zooming from 6 to
    1.5 units in 12 frames needed a new plan (a recompile, 3-12 s) in 8 of the 11 frames after
    the first; the plans are NumPy-only, so no render is needed to count them."""
    import dataclasses

    from difflight._binning import _PLAN_CACHE
    base = dl.Scene(objects=[dl.Object(dl.torus(1.0, 0.4, 48, 24, dtype=jnp.float32))],
                    lights=[dl.Light()], camera=dl.Camera.look_at((0.0, -4.6, 3.8)),
                    width=128, height=128, raster=dl.RasterSettings(mode="hard"))
    _PLAN_CACHE.clear()
    plans = []
    for i in range(12):
        d = 6.0 - 4.5 * i / 11
        cam = dl.Camera.look_at((0.0, -0.77 * d, 0.64 * d), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0),
                                fovy=45.0, aspect=1.0, near=0.1, far=100.0)
        plans.append(dl.raster_plan(dataclasses.replace(base, camera=cam)))
    changes = sum(a != b for a, b in zip(plans, plans[1:]))
    assert changes <= 4, [(p.faces_per_tile, p.pairs, p.phases) for p in plans]


def test_numpy_integers_are_taken_for_the_static_sizes():
    """`np.int64(24)` (from a shape or a loop) was refused as "must be a positive integer",
    after equinox's warning about a JAX array set as static."""
    import warnings

    scene = torus_scene("hard", "flat")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r = dl.RasterSettings(mode="hard", samples=np.int64(2), candidates=np.int32(4),
                              tile=np.int64(8), slots=np.int64(64))
        s = dataclasses.replace(scene, width=np.int64(24), height=np.asarray(20), raster=r)
    assert (s.width, s.height, r.samples, r.candidates, r.slots) == (24, 20, 2, 4, 64)
    assert all(type(v) is int for v in (s.width, s.height, r.samples, r.candidates, r.tile))
    assert dl.render(s).shape == (20, 24, 4)
    with pytest.raises(ValueError, match="positive integer"), warnings.catch_warnings():
        warnings.simplefilter("ignore")          # (equinox's, about a static array)
        dl.RasterSettings(samples=np.float64(2.0))
