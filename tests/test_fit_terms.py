"""The terms path of `fitting.fit` (only materials free: light terms once, live pixels only)
gives the fit the general cached-visibility path gives: same steps, values, loss history,
RMS (background rows included), standard errors."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import numpy as np
import pytest
from fit_scenes import PLASTIC, WRONG, sphere_scene, with_material

import difflight as dl
import fitting
from fitting._fit import default_backend

NO_TERMS = dataclasses.replace(default_backend(), lighting_terms=None, shade_terms=None,
                               live_pixels=None, shade_live=None)


def _pair(scene, target, **kw):
    kw = dict(warm_start=False, rms_tol=None, **kw)
    a = fitting.fit(scene, target, **kw)
    b = fitting.fit(scene, target, backend=NO_TERMS, **kw)
    return a, b


def _same(a, b, rtol=1e-6):
    assert a.terms_path and not b.terms_path
    assert a.result == b.result == "converged"
    # the same iterates (rounding apart): equal losses step by step until the loss is flat,
    # where rounding decides the step at which rtol/atol stop the solver
    assert abs(a.steps - b.steps) <= 4
    n = min(a.steps, b.steps, 6)
    np.testing.assert_allclose(a.history[:n], b.history[:n], rtol=1e-6)
    va, vb = a.values, b.values
    for k in va:
        np.testing.assert_allclose(va[k], vb[k], rtol=rtol, atol=1e-10, err_msg=k)
    np.testing.assert_allclose(a.rms, b.rms, rtol=1e-6)
    assert a.n_residuals == b.n_residuals
    sa = np.array([r.stderr for r in a.parameters])
    sb = np.array([r.stderr for r in b.parameters])
    np.testing.assert_allclose(sa, sb, rtol=1e-5)


@pytest.mark.parametrize("shading,mode,samples", [("phong", "hard", 1), ("gouraud", "soft", 2)])
def test_terms_path_equals_the_general_path(shading, mode, samples):
    truth = sphere_scene(PLASTIC, shading=shading, mode=mode, n=24)
    truth = eqx.tree_at(lambda s: s.raster, truth,
                        dataclasses.replace(truth.raster, samples=samples))
    target = np.array(dl.render(truth))
    # a background the scene does not have: the dead rows carry a constant residual
    bg = np.asarray(dl.rasterize(truth).coverage) == 0
    if samples > 1:
        bg = bg.reshape(24, 2, 24, 2).all(axis=(1, 3))
    target[bg, :3] = 0.05
    noise = np.random.default_rng(0).normal(0.0, 0.01, target.shape)
    target[~bg, :3] += noise[~bg, :3]        # noise on the object: standard errors are not 0
    a, b = _pair(with_material(truth, WRONG), target, max_steps=40)
    _same(a, b)
    assert a.rms > 0.01                      # the background mismatch is counted


def test_rms_counts_background_pixels():
    truth = sphere_scene(PLASTIC, n=24)
    target = np.array(dl.render(truth))
    cov = np.asarray(dl.rasterize(truth).coverage)
    target[cov == 0, :3] = 0.2               # scene background is black
    r = fitting.fit(truth, target, warm_start=False, rms_tol=None)
    assert r.terms_path
    img = np.asarray(dl.render(r.scene))[..., :3]
    want = np.sqrt(np.mean((img - target[..., :3]) ** 2))
    np.testing.assert_allclose(r.rms, want, rtol=1e-6)


def test_a_free_light_leaves_the_terms_path():
    scene = sphere_scene(PLASTIC, n=16)
    target = np.asarray(dl.render(scene))
    r = fitting.fit(scene, target, free=["material.diffuse", "lights[0].position"],
                    warm_start=False, max_steps=3, uncertainty=False, rms_tol=None)
    assert r.fast_path and not r.terms_path
