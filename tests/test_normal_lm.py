"""`NormalLevenbergMarquardt` and the compressed Jacobian of material fits.

- with dense normal equations it takes optimistix's Levenberg-Marquardt steps (same loop,
  descent, trust region and termination): the iterates agree to rounding;
- the channel pattern of material parameters, and normal equations assembled from the
  compressed Jacobian equal `J^T J`, `J^T r` of the materialised one (float64), for Phong /
  Gouraud, hard / soft with supersampling, two-sided with a free back material, emission,
  a free alpha component with an RGBA target, two views, masks and weights;
- `fit`'s "lm" (default), "gn" and "dogleg" use it on the terms path and give optimistix's
  `LevenbergMarquardt`, `GaussNewton` and `Dogleg` iterates.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
import pytest
from fit_scenes import PLASTIC, WRONG, sphere_scene, with_material

import difflight as dl
import fitting
from fitting import _fit as FF
from fitting._free import parse_free
from fitting._normal_lm import NormalLevenbergMarquardt, normal_dogleg, normal_gauss_newton
from fitting._solve import solve_loop
from fitting._sparse_jac import channel_pattern

OPTX_LM = optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10,
                                  linear_solver=lx.Normal(lx.Cholesky()))


def _decay(y, args):
    """A small nonlinear least-squares problem (sums of exponentials), badly started."""
    t, obs = args
    return y[0] * jnp.exp(-y[1] * t) + y[2] * jnp.exp(-y[3] * t) - obs


def _run(solver, y0, args, max_steps=60):
    return jax.jit(lambda y, a: solve_loop(
        solver, _decay, y, a, least_squares=True, max_steps=max_steps, history=128,
        to_params=lambda z: z, progress=False))(y0, args)


@pytest.mark.parametrize("name", ["lm", "gn", "dogleg"])
def test_dense_normal_equations_take_optimistix_steps(name):
    t = jnp.linspace(0.0, 4.0, 200)
    obs = 2.0 * jnp.exp(-1.3 * t) + 0.5 * jnp.exp(-0.2 * t)
    y0 = jnp.array([1.0, 3.0, 1.0, 0.05]) if name != "gn" else jnp.array([1.5, 1.0, 0.8, 0.1])
    ours = {"lm": NormalLevenbergMarquardt, "gn": normal_gauss_newton,
            "dogleg": normal_dogleg}[name](rtol=1e-10, atol=1e-10)
    ref = {"lm": OPTX_LM, "gn": optx.GaussNewton(1e-10, 1e-10, linear_solver=lx.Normal(
        lx.Cholesky())), "dogleg": optx.Dogleg(1e-10, 1e-10, linear_solver=lx.Normal(
            lx.Cholesky()))}[name]
    ya, na, ra, ha, pa = _run(ours, y0, (t, obs))
    yb, nb, rb, hb, pb = _run(ref, y0, (t, obs))
    assert int(ra._value) == int(rb._value) == int(optx.RESULTS.successful._value)
    assert int(na) == int(nb) > 4
    n = int(na)
    np.testing.assert_allclose(np.asarray(pa)[:n], np.asarray(pb)[:n], rtol=1e-7, atol=1e-10)
    np.testing.assert_allclose(np.asarray(ha)[:n], np.asarray(hb)[:n], rtol=1e-7, atol=1e-14)
    np.testing.assert_allclose(np.sort(np.asarray(ya)[[1, 3]]), [0.2, 1.3], rtol=1e-8)


@pytest.mark.parametrize("norm", [optx.max_norm, optx.rms_norm], ids=["max", "rms"])
@pytest.mark.parametrize("at_solution", [False, True], ids=["wrong start", "zero residual"])
def test_termination_is_optimistix_s(norm, at_solution):
    """The residual-change test runs only where `y` barely moved (`_normal_lm` docs); the
    steps, and the step at which each stops, are optimistix's, from a wrong start and from
    the exact solution (where the first step's test is against optimistix's initial zeros)."""
    t = jnp.linspace(0.0, 4.0, 200)
    obs = 2.0 * jnp.exp(-1.3 * t) + 0.5 * jnp.exp(-0.2 * t)
    y0 = jnp.array([2.0, 1.3, 0.5, 0.2]) if at_solution else jnp.array([1.0, 3.0, 1.0, 0.05])
    ours = NormalLevenbergMarquardt(rtol=1e-10, atol=1e-10, norm=norm)
    ref = optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10, norm=norm,
                                  linear_solver=lx.Normal(lx.Cholesky()))
    ya, na, ra, ha, _ = _run(ours, y0, (t, obs))
    yb, nb, rb, hb, _ = _run(ref, y0, (t, obs))
    assert int(ra._value) == int(rb._value) == int(optx.RESULTS.successful._value)
    assert int(na) == int(nb)
    assert (int(na) <= 2) if at_solution else (int(na) > 4)
    np.testing.assert_allclose(np.asarray(ha)[:int(na)], np.asarray(hb)[:int(nb)], rtol=1e-7,
                               atol=1e-14)


def test_channel_pattern():
    scene = sphere_scene(PLASTIC, n=8)
    p = channel_pattern(parse_free(scene, None))
    assert p.group == (0, 0, 0, 1, 1, 1, 2, 2, 2, 3) and p.n_groups == 4
    assert p.channels[4] == frozenset({1}) and p.channels[9] == frozenset(range(4))
    p = channel_pattern(parse_free(scene, ["material.diffuse.rgba", "material.emission.r",
                                           "material.shininess"]))
    assert p.group == (0, 0, 0, 0, 1, 2)
    assert channel_pattern(parse_free(scene, ["material.diffuse", "lights[0].diffuse"])) is None


def _two_sided(scene):
    """Two-sided lighting, and the sphere's winding reversed (normals from it): every visible
    fragment is a back face, lit with the back material."""
    scene = eqx.tree_at(lambda s: s.light_model, scene,
                        dataclasses.replace(scene.light_model, two_side=True))
    mesh = scene.objects[0].mesh
    inside_out = dl.Mesh(mesh.vertices, np.asarray(mesh.faces)[:, ::-1].copy())
    obj = dataclasses.replace(scene.objects[0], mesh=inside_out, back_material=dl.Material(
        ambient=(0.1, 0.2, 0.3, 1), diffuse=(0.2, 0.6, 0.1, 1), specular=(0.3, 0.3, 0.3, 1),
        shininess=12.0))
    return eqx.tree_at(lambda s: s.objects, scene, [obj])


def _cases():
    hard = sphere_scene(PLASTIC, n=16)
    soft = sphere_scene(PLASTIC, shading="gouraud", mode="soft", n=12)
    soft = eqx.tree_at(lambda s: s.raster, soft, dataclasses.replace(soft.raster, samples=2))
    cam2 = dl.Camera.look_at((2.5, -2.0, 2.0))
    return [
        ("phong hard", hard, None, {}),
        ("gouraud soft 2x2", soft, ["material.diffuse", "material.specular",
                                    "material.emission", "material.shininess"], {}),
        ("rgba target, alpha free", hard, ["material.diffuse.rgba", "material.ambient.g",
                                           "material.shininess"], {}),
        ("two views, mask, weights", hard, None, dict(
            views=[hard, eqx.tree_at(lambda s: s.camera, hard, cam2)],
            masks=[np.arange(256).reshape(16, 16) % 3 > 0, None],
            weights=[2.0, np.linspace(0.5, 1.5, 256).reshape(16, 16)])),
    ]


@pytest.mark.parametrize("name,scene,free,kw", _cases(), ids=[c[0] for c in _cases()])
def test_compressed_normal_equations_equal_the_dense_ones(name, scene, free, kw):
    target = np.asarray(dl.render(scene))
    n_t = len(kw.get("views", [None]))
    start = with_material(scene, WRONG)
    if "views" in kw:
        kw = dict(kw, views=[with_material(v, WRONG) for v in kw["views"]])
        target = [np.asarray(dl.render(v)) for v in (scene, kw["views"][1])]
    pb = FF.prepare(start, target if n_t > 1 else target, free, **kw)
    assert pb.structure.terms
    ne = FF._normal_equations(pb.structure, pb.data)
    assert ne is not None
    z = pb.z0 + 0.01 * jnp.arange(pb.z0.shape[0])
    r, g, H, rr = jax.jit(ne)(z, pb.data)
    res = jax.jit(lambda z, d: FF.residual_of_z(pb.structure, d, z))
    J = jax.jacfwd(lambda zz: res(zz, pb.data))(z)
    np.testing.assert_allclose(np.asarray(r), np.asarray(res(z, pb.data)), rtol=0, atol=1e-14)
    np.testing.assert_allclose(float(rr), float(np.sum(np.asarray(r) ** 2)), rtol=1e-12)
    scale = float(np.max(np.abs(J.T @ J)))
    assert scale > 0
    np.testing.assert_allclose(np.asarray(H), np.asarray(J.T @ J), rtol=0, atol=1e-11 * scale)
    np.testing.assert_allclose(np.asarray(g), np.asarray(J.T @ r), rtol=0,
                               atol=1e-11 * float(np.max(np.abs(J.T @ r))))


def test_two_sided_back_material_pattern():
    scene = _two_sided(sphere_scene(PLASTIC, n=16))
    free = ["material.diffuse", "back_material.diffuse", "back_material.shininess"]
    pb = FF.prepare(with_material(scene, WRONG), np.asarray(dl.render(scene)), free)
    ne = FF._normal_equations(pb.structure, pb.data)
    r, g, H, _ = jax.jit(ne)(pb.z0, pb.data)
    J = jax.jacfwd(lambda zz: FF.residual_of_z(pb.structure, pb.data, zz))(pb.z0)
    assert np.all(np.any(np.asarray(J)[:, 3:] != 0, axis=0))    # the back material is seen
    np.testing.assert_allclose(np.asarray(H), np.asarray(J.T @ J), rtol=0,
                               atol=1e-11 * float(np.max(np.abs(J.T @ J))))


# a start from which no step leaves the bounds (GN's first full step takes the shininess
# below 0 from here: optimistix folds it back, the projected steps clip it to 0)
NEAR = dl.Material(ambient=(0.3, 0.2, 0.2, 1), diffuse=(0.5, 0.35, 0.3, 1),
                   specular=(0.4, 0.4, 0.4, 1), shininess=35.0)


@pytest.mark.parametrize("name", ["lm", "gn", "dogleg"])
def test_fit_uses_it_and_takes_optimistix_steps(name):
    truth = sphere_scene(PLASTIC, n=24)
    target = np.array(dl.render(truth))
    target[..., :3] += np.random.default_rng(1).normal(0.0, 0.01, target[..., :3].shape)
    start = with_material(truth, NEAR)
    kw = dict(warm_start=False, rms_tol=None)
    a = fitting.fit(start, target, solver=name, **kw)
    cls = {"lm": optx.LevenbergMarquardt, "gn": optx.GaussNewton, "dogleg": optx.Dogleg}[name]
    b = fitting.fit(start, target, solver=cls(rtol=1e-8, atol=1e-8,
                                              linear_solver=lx.Normal(lx.Cholesky())), **kw)
    assert a.compressed_jacobian and not b.compressed_jacobian and a.terms_path
    assert a.result == b.result == "converged"
    # the same iterates until the loss is flat, where rounding decides when rtol/atol stop
    # (inside the bounds; GN's first step leaves them, see NEAR)
    n = min(a.steps, b.steps, 8)
    assert n >= 6
    if name != "gn":
        np.testing.assert_allclose(a.param_history[:n], b.param_history[:n], rtol=1e-6,
                                   atol=1e-9)
    else:
        assert b.param_history[1, -1] > 0 and a.param_history[1, -1] == 0.0
    for k, v in a.values.items():
        np.testing.assert_allclose(v, b.values[k], rtol=1e-8, atol=1e-10, err_msg=k)
    sa = np.array([p.stderr for p in a.parameters])
    sb = np.array([p.stderr for p in b.parameters])
    np.testing.assert_allclose(sa, sb, rtol=1e-6)
    if name != "lm":
        return
    # a light makes the pattern unknown: the materialised Jacobian again
    c = fitting.fit(start, target, free=["material.diffuse", "lights[0].diffuse"],
                    warm_start=False, rms_tol=None, max_steps=3, uncertainty=False)
    assert not c.compressed_jacobian


def test_a_float32_iterate_stays_float32_with_x64_on():
    """This suite runs with x64 on, where the trust region's step size is a float64 scalar:
    the damped step came out in float64 and the loop's carry changed dtype (TypeError).
    `fit` hands solvers float64 then (`solver_dtype`); used directly, the solver keeps y's."""
    t = jnp.linspace(0.0, 4.0, 200, dtype=jnp.float32)
    obs = 2.0 * jnp.exp(-1.3 * t) + 0.5 * jnp.exp(-0.2 * t)
    y0 = jnp.array([1.0, 3.0, 1.0, 0.05], jnp.float32)
    y, n, res, _, _ = _run(NormalLevenbergMarquardt(rtol=1e-5, atol=1e-5), y0, (t, obs))
    assert y.dtype == jnp.float32 and int(res._value) == int(optx.RESULTS.successful._value)
    np.testing.assert_allclose(np.sort(np.asarray(y)), [0.2, 0.5, 1.3, 2.0], rtol=1e-3)


@pytest.mark.parametrize("dense", [False, True])
def test_an_optimum_on_a_bound_is_reached(dense):
    """The red diffuse component of the truth is 1, its bound. Before the projected steps LM
    stalled there and reported "converged" at loss 0.29, shininess 55 (truth 20): the fold
    reflected each step that crossed the bound, the trust region shrank until the steps were
    tiny. optimistix's own LM (given as an instance) still does. On the dense path (a light
    free too) the folded steps converged, in 22 steps; the projected ones take 10."""
    mat = dl.Material(ambient=(0.15, 0.05, 0.05, 1), diffuse=(1.0, 0.2, 0.15, 1),
                      specular=(0.3, 0.3, 0.3, 1), shininess=20.0)
    truth = sphere_scene(mat, n=32)
    target = np.asarray(dl.render(truth))
    free = None
    if dense:        # a light makes the Jacobian dense: the same projected steps on it
        free = list(fitting.DEFAULT_FREE) + ["lights[0].position"]
    r = fitting.fit(with_material(truth, WRONG), target, free=free, warm_start=False,
                    max_steps=100)
    assert r.compressed_jacobian != dense
    assert r.result == "converged", r.message
    assert r.rms < 1e-7 and r.steps <= 15
    assert r.values["objects[0].material.diffuse"][0] == pytest.approx(1.0, abs=1e-9)
    assert r.values["objects[0].material.shininess"][0] == pytest.approx(20.0, rel=1e-6)
    assert any("bound" in w for w in r.warnings)
