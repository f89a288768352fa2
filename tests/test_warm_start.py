"""The warm start on the terms path (`compressed_warm_start`: Gram matrices of the compressed
Jacobian) gives the start the dense one (`warm_start`: a rows x colours basis) gives, case by
case: views, masks, weights, saturated targets, soft raster with supersampling, free sets
with and without the shininess or the specular colour."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from fit_scenes import METAL, PLASTIC, WRONG, WRONG_FOR_METAL, sphere_scene, with_material

import difflight as dl
import fitting
from fitting import _fit as FF
from fitting._warmstart import SHININESS_GRID, refined_exponent, warm_start

NO_TERMS = dataclasses.replace(FF.default_backend(), lighting_terms=None,
                               shade_terms=None, live_pixels=None, shade_live=None)


def _starts(start, targets, free=None, grid=True, **kw):
    pb = FF.prepare(start, targets, free, **kw)
    st, data = pb.structure, pb.data
    assert st.terms and "live" in data
    new = jax.jit(lambda d, z: FF.warm_core(st, grid, d, z))(data, pb.z0)
    old = jax.jit(lambda d, z: warm_start(lambda zz: FF.residual_of_z(st, d, zz), z,
                                          FF.saturated_mask(st, d), st.params, grid=grid))(
        data, pb.z0)
    return pb, new, old


def _check(pb, new, old):
    z_new, l_new = (np.asarray(a) for a in new)
    z_old, l_old = (np.asarray(a) for a in old)
    # it moved (the start is clearly wrong), and to the dense warm start's point
    assert not np.allclose(z_new, np.asarray(pb.z0))
    np.testing.assert_allclose(z_new, z_old, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(l_new, l_old, rtol=1e-8)


@pytest.mark.parametrize("free", [None, ["material.diffuse", "material.shininess"],
                                  ["material.specular", "material.ambient"],
                                  ["material.emission", "material.specular",
                                   "material.shininess"]])
def test_compressed_warm_start_equals_the_dense_one(free):
    truth = sphere_scene(PLASTIC, n=24)
    target = np.array(dl.render(truth))
    _check(*_starts(with_material(truth, WRONG), target, free))


def test_with_views_masks_weights_saturation_soft_and_supersampling():
    truth = sphere_scene(PLASTIC, shading="gouraud", mode="soft", n=20)
    truth = eqx.tree_at(lambda s: s.raster, truth, dataclasses.replace(truth.raster, samples=2))
    other = eqx.tree_at(lambda s: s.camera, truth, dl.Camera.look_at((2.5, -2.0, 2.0)))
    targets = [np.array(dl.render(v)) for v in (truth, other)]
    targets[1][..., :3] = np.clip(targets[1][..., :3] * 1.6, 0.0, 1.0)   # saturated rows
    assert np.mean(targets[1][..., :3] >= 1.0) > 0.01
    mask = np.arange(400).reshape(20, 20) % 3 > 0
    weight = np.linspace(0.5, 1.5, 400).reshape(20, 20)
    kw = dict(views=[with_material(v, WRONG) for v in (truth, other)], masks=[mask, None],
              weights=[weight, 2.0])
    _check(*_starts(with_material(truth, WRONG), targets, **kw))


def test_without_the_grid_and_in_a_fit():
    truth = sphere_scene(PLASTIC, n=24)
    target = np.array(dl.render(truth))
    start = with_material(truth, WRONG)
    _check(*_starts(start, target, grid=False))
    # end to end: the terms path's fit starts where the general path's (dense) warm start does
    kw = dict(warm_start=True, max_steps=1, rms_tol=None, uncertainty=False)
    a = fitting.fit(start, target, **kw)
    b = fitting.fit(start, target, backend=NO_TERMS, **kw)
    assert a.terms_path and not b.terms_path
    np.testing.assert_allclose(a.history[0], b.history[0], rtol=1e-8)
    np.testing.assert_allclose(a.param_history[0], b.param_history[0], rtol=1e-8, atol=1e-10)
    cold = fitting.fit(start, target, **dict(kw, warm_start=False))
    assert a.history[0] < 0.1 * cold.history[0]


def test_refined_exponent_is_the_vertex_of_the_parabola_in_log_shininess():
    grid = np.asarray(SHININESS_GRID)
    for best in (2.0, 12.0, 45.0, 100.0):          # inside a bracket, and past the last point
        losses = jnp.asarray((np.log(grid) - np.log(best)) ** 2 + 0.3)
        np.testing.assert_allclose(float(refined_exponent(losses)), best, rtol=1e-10)
    # kept inside the bracket of the three points
    far = jnp.asarray((np.log(grid) - np.log(1000.0)) ** 2)
    assert float(refined_exponent(far)) == pytest.approx(grid[-1])
    # not convex, or a non-finite loss beside the best: the best grid exponent itself
    concave = jnp.asarray([10.0, 9.9, 9.7, 9.4, 9.0, 8.5, 7.9])   # best at the end
    assert float(refined_exponent(concave)) == pytest.approx(grid[-1])
    tie = jnp.asarray([3.0, 2.0, 1.0, 1.0, 1.0, 2.0, 3.0])     # a vertex between the ties
    assert float(refined_exponent(tie)) == pytest.approx(np.sqrt(grid[2] * grid[3]))
    flat = jnp.ones(7)                                          # no curvature
    assert float(refined_exponent(flat)) == pytest.approx(grid[0])
    nan = jnp.asarray([5.0, 4.0, 3.0, 1.0, np.nan, 6.0, 7.0])
    assert float(refined_exponent(nan)) == pytest.approx(grid[3])


def test_the_warm_start_lands_between_the_grid_exponents():
    # metal-like: true shininess 100, between the grid's 64 and 128; the best grid exponent
    # is the bound 128 (specular red clipped to 1.0 there), the refined one is near 100
    truth = sphere_scene(METAL)
    target = np.array(dl.render(truth))
    pb, new, old = _starts(sphere_scene(WRONG_FOR_METAL), target)
    _check(pb, new, old)
    shin = float(np.asarray(new[0])[-1]) * pb.structure.params[-1].scale
    assert abs(shin - 100.0) < 3.0, shin
