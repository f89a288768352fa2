"""The terms path of `fitting.fit` (only materials free: light terms once, live pixels only)
gives the fit the general cached-visibility path gives: same steps, values, loss history,
RMS (background rows included), standard errors."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import numpy as np
import optimistix as optx
import pytest
from fit_scenes import PLASTIC, WRONG, material_rel_error, sphere_scene, with_material
from helpers import cast_floats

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
    # the same iterates (rounding apart): equal losses step by step until the loss is flat.
    # There rounding decides how many steps the trust region rejects before rtol/atol stop
    # the solver, so the step counts may differ, by steps at the final loss only
    n = min(a.steps, b.steps)
    for r in (a, b):
        np.testing.assert_allclose(r.history[n - 1:r.steps], r.history[r.steps - 1],
                                   rtol=1e-9)
    n = min(n, 6)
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


def test_progress_reports_the_loss_the_history_holds():
    truth = sphere_scene(PLASTIC, n=24)
    target = np.array(dl.render(truth))
    target[np.asarray(dl.rasterize(truth).coverage) == 0, :3] = 0.3     # background rows count
    seen = []
    r = fitting.fit(with_material(truth, WRONG), target, warm_start=False, rms_tol=None,
                    uncertainty=False, progress=lambda step, loss, t: seen.append(loss))
    assert r.terms_path and len(seen) == r.steps
    np.testing.assert_allclose(seen, r.history, rtol=1e-12)
    np.testing.assert_allclose(r.history[-1], r.loss, rtol=1e-9)


def test_a_free_light_leaves_the_terms_path():
    scene = sphere_scene(PLASTIC, n=16)
    target = np.asarray(dl.render(scene))
    r = fitting.fit(scene, target, free=["material.diffuse", "lights[0].position"],
                    warm_start=False, max_steps=3, uncertainty=False, rms_tol=None)
    assert r.fast_path and not r.terms_path


def _float32(tree):
    import jax.numpy as jnp
    return cast_floats(tree, jnp.float32)


def test_default_tolerances_follow_the_dtype():
    from fitting._fit import default_tolerances
    s64 = sphere_scene(PLASTIC, n=8)
    assert default_tolerances(s64, None, None) == (1e-8, 1e-8)
    assert default_tolerances(_float32(s64), None, None) == (1e-5, 1e-5)
    assert default_tolerances(_float32(s64), 1e-3, None) == (1e-3, 1e-5)


@pytest.mark.parametrize("solver", ["lm", "gn", "dogleg", "bfgs"])
@pytest.mark.parametrize("free", [None, ["material.diffuse", "lights[0].position"]],
                         ids=["terms-path", "light-free"])
def test_a_float32_scene_fits_with_x64_on(solver, free):
    """A float32 scene with jax_enable_x64 on (this suite's setting). optimistix's trust
    regions make float64 step sizes then: with a float32 iterate, LM and Dogleg did not
    compile (TypeError / ValueError from optimistix, NormalLevenbergMarquardt likewise). The
    solver now works in float64 (`fitting._fit.solver_dtype`), the scene renders in float32."""
    truth = _float32(sphere_scene(PLASTIC, n=16))
    target = np.asarray(dl.render(truth))
    start = _float32(with_material(truth, WRONG))
    if free is not None:
        start = _float32(eqx.tree_at(
            lambda s: (s.objects[0].material, s.lights[0].position), truth,
            (dataclasses.replace(PLASTIC, diffuse=WRONG.diffuse),
             np.asarray([1.0, -3.0, 2.0, 1.0]))))
    r = fitting.fit(start, target, free=free, solver=solver, uncertainty=False, max_steps=200)
    assert r.result == "converged", (r.result, r.message)
    assert r.terms_path == (free is None)
    assert r.param_history.dtype == np.float64
    assert r.scene.objects[0].material.diffuse.dtype == np.float32
    if free is None:
        assert np.max(material_rel_error(r, PLASTIC)) < 1e-3
    else:
        np.testing.assert_allclose(r.value("lights[0].position"), [2.0, -2.0, 3.0], atol=1e-3)
        np.testing.assert_allclose(r.value("material.diffuse"), PLASTIC.diffuse[:3], atol=1e-4)


@pytest.mark.slow   # (CI runs the slow tests; the default run stays under 10 min)
def test_a_float32_fit_of_a_noisy_target_converges():
    """The case of notebook 03, which ended at max_steps with the old fixed 1e-8 at 96 x 96
    (steps of one float32 ulp, 1.2e-7, never meet rtol = 1e-8; whether the last steps are
    exactly 0 or one ulp depends on rounding, i.e. on XLA's flags and the image size): a
    float32 fit of an 8-bit noisy torus, material and light position free."""
    import jax

    white = (1.0, 1.0, 1.0, 1.0)
    with jax.enable_x64(False):                 # JAX's default, as in the notebooks
        def scene(material, light):
            return dl.Scene(objects=[dl.Object(dl.torus(1.0, 0.4, 32, 16), material=material,
                                               shading="phong")], lights=[light],
                            camera=dl.Camera.look_at((0.0, -3.0, 2.5)), width=64, height=64,
                            raster=dl.RasterSettings(mode="hard"))
        truth = scene(dl.Material(ambient=(0.12, 0.06, 0.04, 1), diffuse=(0.7, 0.35, 0.2, 1),
                                  specular=(0.5, 0.5, 0.45, 1), shininess=35.0),
                      dl.Light.point((2.0, -2.0, 3.0), diffuse=white, specular=white))
        clean = np.asarray(dl.render(truth))
        noisy = clean.copy()
        noisy[..., :3] += np.random.default_rng(0).normal(0.0, 0.01, clean[..., :3].shape)
        target = np.round(np.clip(noisy, 0, 1) * 255) / 255          # as an 8-bit PNG
        start = scene(dl.Material(specular=(0.2, 0.2, 0.2, 1), shininess=10.0),
                      dl.Light.point((1.0, -3.0, 2.0), diffuse=white, specular=white))
        free = ["material.ambient", "material.diffuse", "material.specular",
                "material.shininess", "lights[0].position"]
        r = fitting.fit(start, target, free=free, masks=clean[..., 3] > 0, rms_tol=0.015,
                        uncertainty=False)
    assert r.result == "converged" and r.steps < 60, (r.result, r.steps)
    np.testing.assert_allclose(r.value("lights[0].position"), [2.0, -2.0, 3.0], atol=0.02)


def test_dead_rows_with_views_masks_weights_and_a_backend_without_channels():
    """The constant rows (`prepare` computes them on the host) with two views of different
    backgrounds, a mask and weights; a backend that only has `shade_live` (rows split into
    channels by the fit) gives the same fit as difflight's `shade_live_channels`."""
    truth = sphere_scene(PLASTIC, n=20)
    other = eqx.tree_at(lambda s: s.camera, truth, dl.Camera.look_at((2.5, -2.0, 2.0)))
    other = eqx.tree_at(lambda s: s.background, other, np.array([0.3, 0.1, 0.0, 1.0]))
    targets = [np.array(dl.render(v)) for v in (truth, other)]
    targets[0][..., :3] += 0.02             # every row off, the dead ones too
    mask = np.arange(400).reshape(20, 20) % 3 > 0
    weight = np.linspace(0.5, 1.5, 400).reshape(20, 20)
    kw = dict(views=[with_material(v, WRONG) for v in (truth, other)], masks=[mask, None],
              weights=[weight, 2.0], max_steps=40)
    start = with_material(truth, WRONG)
    a, b = _pair(start, targets, **kw)
    _same(a, b)
    assert a.rms > 0.01
    split = dataclasses.replace(default_backend(), shade_live_channels=None)
    c = fitting.fit(start, targets, backend=split, warm_start=False, rms_tol=None, **kw)
    assert c.terms_path and c.steps == a.steps
    np.testing.assert_allclose(c.history, a.history, rtol=1e-12)


@pytest.mark.parametrize("solver,terms", [
    ("lm", True), ("lm", False), ("gn", True), ("bfgs", True), ("adam", True),
    (optx.NonlinearCG(rtol=1e-8, atol=1e-8), True),      # a solver `fit` has no name for
    (optx.GradientDescent(learning_rate=1e-3, rtol=1e-8, atol=1e-8), True)])
def test_history_and_rms_are_the_render_s(solver, terms):
    """Each history entry is the loss of the parameters beside it (a render of them), and with
    `uncertainty=False` the final loss is read off the history (no residual after the loop;
    Adam, whose steps return the loss of the point they start from, evaluates it): the RMS
    equals the one with uncertainty, and the one of a render of the fitted scene."""
    truth = sphere_scene(PLASTIC, n=16)
    target = np.array(dl.render(truth))
    target[..., :3] += 0.01                 # a non-zero final residual, the dead rows too
    kw = dict(solver=solver, warm_start=False, rms_tol=None, max_steps=30,
              backend=None if terms else NO_TERMS)
    a = fitting.fit(with_material(truth, WRONG), target, uncertainty=False, **kw)
    b = fitting.fit(with_material(truth, WRONG), target, uncertainty=True, **kw)
    assert a.terms_path == terms and a.steps == b.steps
    np.testing.assert_allclose(a.rms, b.rms, rtol=1e-9)
    img = np.asarray(dl.render(a.scene))[..., :3]
    want = np.sqrt(np.mean((img - target[..., :3]) ** 2))
    np.testing.assert_allclose(a.rms, want, rtol=1e-6)
    assert a.rms > 0.005
    for k in sorted({0, 1, a.steps // 2, a.steps - 1}):
        row = a.param_history[k]
        m = dl.Material(ambient=(*row[0:3], 1.0), diffuse=(*row[3:6], 1.0),
                        specular=(*row[6:9], 1.0), shininess=float(row[9]))
        img = np.asarray(dl.render(with_material(truth, m)))[..., :3]
        np.testing.assert_allclose(a.history[k], 0.5 * np.sum((img - target[..., :3]) ** 2),
                                   rtol=1e-8, err_msg=f"step {k + 1}")
