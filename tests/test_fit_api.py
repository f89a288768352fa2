"""Fitting machinery: free-parameter paths, bounds, uncertainty maths, solvers, progress, errors.

The solver tests use the analytic `points_backend` (GL's equation on sphere points, no
rasteriser) so each compiled program is small; the image tests are in test_fit_*.py.
"""

import dataclasses
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from fit_scenes import (
    PLASTIC,
    WRONG,
    material_rel_error,
    points_backend,
    sphere_scene,
    white_point,
    with_material,
)

import difflight as dl
import fitting
from fitting import _free as F
from fitting._uncertainty import analyse

# --- paths ---------------------------------------------------------------------------------


def test_default_free_is_first_material_rgb_and_shininess():
    ps = fitting.parse_free(sphere_scene(), None)
    assert [p.path for p in ps] == [f"objects[0].material.{f}" for f in
                                    ("ambient", "diffuse", "specular", "shininess")]
    assert [p.labels for p in ps[:3]] == [("r", "g", "b")] * 3  # alpha held
    assert ps[3].labels == () and ps[3].bound_text == "[0, 128]"


def test_paths_aliases_selectors_and_merging():
    s = sphere_scene()
    (p,) = fitting.parse_free(s, ["material.diffuse", "material.diffuse[3]"])
    assert p.path == "objects[0].material.diffuse" and p.labels == ("r", "g", "b", "a")
    (p,) = fitting.parse_free(s, ["k_s"])
    assert p.path == "objects[0].material.specular"
    (p,) = fitting.parse_free(s, ["light.position"])
    assert p.path == "lights[0].position" and p.labels == ("x", "y", "z") and p.kind == "none"
    (p,) = fitting.parse_free(s, ["lights[0].diffuse.g"])
    assert p.components == (1,) and p.bound_text == ">= 0"
    (p,) = fitting.parse_free(s, ["objects[0].transform[0, 3]"])
    assert p.components == (3,) and not p.shading
    (p,) = fitting.parse_free(s, ["lights[0].spot_direction"])
    assert p.kind == "direction" and p.n_local == 2


def test_directional_light_position_is_a_direction():
    s = sphere_scene(lights=[dl.Light.directional((1.0, 2.0, 2.0), diffuse=(1, 1, 1, 1))])
    (p,) = fitting.parse_free(s, ["lights[0].position"])
    assert p.kind == "direction" and p.labels == ("x", "y", "z")


@pytest.mark.parametrize("bad", ["material.difuse", "lights[3].position", "objects[0].materal",
                                 "material.diffuse.q", "material.diffuse[7]", "camera.fov",
                                 "back_material.diffuse", "@@"])
def test_unknown_path_lists_valid_paths(bad):
    with pytest.raises(ValueError) as e:
        fitting.parse_free(sphere_scene(), [bad])
    msg = str(e.value)
    assert repr(bad) in msg and "valid paths:" in msg and "objects[0].material.diffuse" in msg
    assert "\n" not in msg


def test_did_you_mean():
    with pytest.raises(ValueError, match="did you mean 'objects\\[0\\].material.diffuse'|"
                                         "did you mean 'material.diffuse'"):
        fitting.parse_free(sphere_scene(), ["material.difuse"])


# --- reparametrisation ------------------------------------------------------------------------


def test_fold_is_identity_inside_and_stays_in_bounds():
    s = sphere_scene()
    ps = fitting.parse_free(s, ["material.diffuse", "material.shininess",
                                "lights[0].constant_attenuation", "lights[0].spot_direction"])
    x0 = F.start_values(s, ps)
    z0, consts = F.to_internal(ps, x0, jnp.float64)
    back = F.to_scene(ps, consts, z0)
    for a, b in zip(back, x0, strict=True):
        np.testing.assert_allclose(np.asarray(a), b, rtol=1e-12, atol=1e-12)
    rng = np.random.default_rng(0)
    for _ in range(50):
        z = z0 + rng.normal(scale=20.0, size=z0.shape)
        d, sh, kc, sd = (np.asarray(v) for v in F.to_scene(ps, consts, z))
        assert np.all((d >= 0) & (d <= 1)) and 0 <= sh[0] <= 128 and kc[0] >= 0
        np.testing.assert_allclose(np.linalg.norm(sd), np.linalg.norm(x0[3]), rtol=1e-12)
    # Inside the bounds the map is linear with slope = scale; the gradient is finite at bounds.
    jac = jax.jacfwd(lambda z: jnp.concatenate(F.to_scene(ps, consts, z)))(z0)
    assert np.all(np.isfinite(np.asarray(jac)))
    np.testing.assert_allclose(np.diag(np.asarray(jac))[:3], 1.0)
    at0 = z0.at[0].set(0.0)  # diffuse.r exactly on its lower bound
    j0 = jax.jacfwd(lambda z: F.to_scene(ps, consts, z)[0])(at0)
    assert np.all(np.isfinite(np.asarray(j0))) and abs(float(j0[0, 0])) == 1.0


def test_direction_chart_covers_the_sphere():
    d0 = jnp.asarray([0.0, 0.0, 1.0])
    basis = F.tangent_basis(d0)
    np.testing.assert_allclose(np.asarray(basis.T @ basis), np.eye(2), atol=1e-12)
    np.testing.assert_allclose(np.asarray(basis.T @ d0), 0.0, atol=1e-12)
    far = F._expmap(d0, basis, jnp.asarray([np.pi * 0.999, 0.0]))
    assert float(far[2]) < -0.99  # the antipode is reachable
    g = jax.jacfwd(lambda v: F._expmap(d0, basis, v))(jnp.zeros(2))
    np.testing.assert_allclose(np.asarray(g), np.asarray(basis), atol=1e-12)


def test_start_outside_bounds_or_nan_is_refused():
    s = sphere_scene()
    nan_scene = eqx.tree_at(lambda s: s.objects[0].material.diffuse, s,
                            jnp.asarray([jnp.nan, 0.5, 0.5, 1.0]))
    tgt = np.zeros((32, 32, 3))
    with pytest.raises(ValueError, match="start value of objects\\[0\\].material.diffuse is not "
                                         "finite"):
        fitting.fit(nan_scene, tgt, backend=points_backend())
    big = eqx.tree_at(lambda s: s.lights[0].diffuse, s, jnp.asarray([-0.5, 1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="outside its range >= 0"):
        fitting.fit(big, tgt, free=["lights[0].diffuse"], backend=points_backend())
    # GL's default cutoff 180 (not a spot): say so, not just "outside [0, 90]"
    with pytest.raises(ValueError, match="spot_cutoff is 180 \\(GL's value for a light that is "
                                         "not a spot\\).*e.g. 45 degrees"):
        fitting.fit(s, tgt, free=["lights[0].spot_cutoff"], backend=points_backend())


def test_bad_targets_and_options():
    s = sphere_scene()
    with pytest.raises(ValueError, match="32x32"):
        fitting.fit(s, np.zeros((16, 16, 3)), backend=points_backend())
    with pytest.raises(ValueError, match="NaN or inf"):
        fitting.fit(s, np.full((32, 32, 3), np.nan), backend=points_backend())
    with pytest.raises(ValueError, match="unknown solver 'newton'"):
        fitting.fit(s, np.zeros((32, 32, 3)), solver="newton", backend=points_backend())
    with pytest.raises(ValueError, match="views: got 2 for 1 targets"):
        fitting.fit(s, np.zeros((32, 32, 3)), views=[s, s], backend=points_backend())
    with pytest.raises(ValueError, match="masks\\[0\\] has shape"):
        fitting.fit(s, np.zeros((32, 32, 3)), masks=np.ones((8, 8)), backend=points_backend())
    # Adam with a zero rate never moved and reported "converged"
    with pytest.raises(ValueError, match="learning_rate = 0.0 must be > 0"):
        fitting.fit(s, np.zeros((32, 32, 3)), solver="adam", learning_rate=0.0,
                    backend=points_backend())
    # slips that were a deep AttributeError, or accepted silently
    z = np.zeros((32, 32, 3))
    for kw, msg in ((dict(free=[None]), "free paths must be strings"),
                    (dict(noise=-1.0), "noise = -1.0 must be a finite number >= 0"),
                    (dict(rms_tol=-1), "rms_tol = -1 must be"),
                    (dict(max_steps=True), "max_steps = True must be a positive integer")):
        with pytest.raises(ValueError, match=msg):
            fitting.fit(s, z, backend=points_backend(), **kw)
    with pytest.raises(ValueError, match="fit_batch: item 1: target 0 is 16x16"):
        fitting.fit_batch(s, [z, np.zeros((16, 16, 3))], backend=points_backend())
    with pytest.raises(ValueError, match="devices is empty"):
        fitting.fit_batch(s, [z, z], devices=[], backend=points_backend())
    with pytest.warns(UserWarning, match="values up to 255"):
        fitting.fit(s, np.full((32, 32, 3), 255.0), max_steps=1, uncertainty=False,
                    backend=points_backend())


def test_numpy_scalars_and_a_stack_of_one_are_taken(points_target):
    m = np.ones((1, 32, 32), bool)
    r = fitting.fit(sphere_scene(WRONG), points_target[None], masks=m, max_steps=np.int64(3),
                    rtol=np.float32(1e-6), uncertainty=False, backend=points_backend())
    assert r.steps <= 3


# --- uncertainty maths -------------------------------------------------------------------------


def _params(n):
    return tuple(F.FreeParam(path=f"p{i}", keys=("objects", 0, "material", "shininess"),
                             components=(0,), labels=(), kind="none") for i in range(n))


def test_stderr_equals_sigma2_inverse_normal_matrix():
    rng = np.random.default_rng(1)
    m, n = 200, 4
    J = rng.normal(size=(m, n))
    r = rng.normal(scale=0.01, size=m)
    R = np.linalg.qr(J, mode="r")
    ps = _params(n)
    unc = analyse(R, np.eye(n), np.ones(n), float(r @ r), m, ps, noise=1e-6)
    sigma2 = (r @ r) / (m - n)
    want = np.sqrt(np.diag(sigma2 * np.linalg.inv(J.T @ J)))
    np.testing.assert_allclose(unc.stderr, want, rtol=1e-10)
    assert not unc.undetermined.any() and not unc.combinations


def test_exact_ambiguity_is_named_and_gets_inf():
    rng = np.random.default_rng(2)
    m = 300
    a = rng.uniform(0.1, 1, m)
    b = rng.uniform(0.1, 1, m)
    # r = l * k * a + c * b : columns d/dl = k a, d/dk = l a are parallel.
    lval, kval = 0.8, 0.5
    J = np.stack([kval * a, lval * a, b], axis=1)
    R = np.linalg.qr(J, mode="r")
    ps = _params(3)
    unc = analyse(R, np.eye(3), np.asarray([lval, kval, 1.0]), 1e-20, m, ps)
    assert unc.undetermined.tolist() == [True, True, False]
    assert unc.combinations[0][0] == ("p0", "p1")
    assert np.isinf(unc.stderr[:2]).all() and np.isfinite(unc.stderr[2])
    assert "p0 x p1" in unc.warnings()[0]


def test_a_lopsided_exact_ambiguity_flags_both_fields():
    """r = k_e + 0.2 k_a with scales 1e-2 and 0.5: the null vector's shares are about 0.04
    and 1.0; the emission (below the 0.3 share) got a small finite error before."""
    rng = np.random.default_rng(3)
    m = 300
    b = rng.uniform(0.1, 1, m)
    J = np.stack([np.full(m, 0.2), np.ones(m), b], axis=1)       # d/dk_a, d/dk_e, other
    R = np.linalg.qr(J, mode="r")
    unc = analyse(R, np.eye(3), np.asarray([0.5, 1e-2, 1.0]), 1e-4, m, _params(3))
    assert unc.undetermined.tolist() == [True, True, False]
    assert unc.combinations[0][0] == ("p0", "p1")
    assert np.isinf(unc.stderr[:2]).all() and np.isfinite(unc.stderr[2])


def test_a_weakly_determined_partner_does_not_shrink_the_others_errors():
    """A direction below the noise flags the parameter that dominates it; the others keep
    their marginal errors over every direction (the determined subspace alone halved them)."""
    theta = np.arcsin(0.2)                        # parameter 0's share in the weak direction
    V = np.asarray([[np.cos(theta), np.sin(theta)], [-np.sin(theta), np.cos(theta)]])
    m, noise = 100, 1e-2
    s = np.asarray([10.0, 0.5 * noise])           # the second direction is undetermined
    J = np.vstack([np.diag(s) @ V, np.zeros((m - 2, 2))])
    sigma = noise                                 # RSS / (m - n) = noise^2
    unc = analyse(np.linalg.qr(J, mode="r"), np.eye(2), np.ones(2), sigma ** 2 * (m - 2), m,
                  _params(2), noise=noise)
    assert unc.undetermined.tolist() == [False, True]
    want = sigma * np.sqrt(np.diag(np.linalg.inv(J.T @ J)))[0]      # 0.4 of its scale
    np.testing.assert_allclose(unc.stderr[0], want, rtol=1e-9)
    assert unc.stderr[0] > 10 * sigma * np.cos(theta) / s[0]   # the truncated value


def test_no_degrees_of_freedom_gives_inf_errors_without_a_warning():
    # m <= n live residuals (e.g. only a colour's alpha free: no residual moves with it)
    J = np.asarray([[1.0, 0.0], [0.0, 0.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")      # it was a NaN and a RuntimeWarning
        unc = analyse(np.linalg.qr(J, mode="r"), np.eye(2), np.ones(2), 0.0, 1, _params(2))
    assert np.isinf(unc.stderr).all() and np.isinf(unc.sigma)


# --- solvers on the analytic model ----------------------------------------------------------


@pytest.fixture(scope="module")
def points_target():
    s = sphere_scene(PLASTIC)
    return np.asarray(points_backend().render(s))


@pytest.mark.parametrize("solver", ["lm", "gn", "dogleg", "bfgs"])
def test_every_solver_recovers_plastic_on_points(solver, points_target):
    r = fitting.fit(sphere_scene(WRONG), points_target, solver=solver, max_steps=400,
                    backend=points_backend())
    assert r.success, r.summary()
    assert np.max(material_rel_error(r, PLASTIC)) < 1e-4, r.summary()
    assert r.result == "converged" and r.code == 0


def test_adam_reports_its_result_and_goes_downhill(points_target):
    r = fitting.fit(sphere_scene(WRONG), points_target, solver="adam", learning_rate=3e-2,
                    max_steps=300, warm_start=False, backend=points_backend())
    assert r.steps == len(r.history) and r.steps <= 300
    assert r.history[-1] < 0.05 * r.history[0]
    assert r.result == "max_steps" and not r.success and "max_steps" in r.message
    # with its best rate (benchmarks/bench_fit.py: 0.1) and room, Adam recovers the material
    r = fitting.fit(sphere_scene(WRONG), points_target, solver="adam", learning_rate=0.1,
                    max_steps=3000, warm_start=False, backend=points_backend())
    assert r.success and r.result == "converged", r.summary()
    assert np.max(material_rel_error(r, PLASTIC)) < 1e-3, r.summary()


def test_progress_history_and_timings(points_target):
    calls = []
    r = fitting.fit(sphere_scene(WRONG), points_target, warm_start=False,
                    progress=lambda step, loss, t: calls.append((int(step), float(loss), t)),
                    backend=points_backend())
    assert [c[0] for c in calls] == list(range(1, r.steps + 1))
    np.testing.assert_allclose([c[1] for c in calls], r.history)
    assert all(b[2] >= a[2] >= 0 for a, b in zip(calls, calls[1:], strict=False))
    assert r.param_history.shape == (r.steps, 10)
    np.testing.assert_allclose(r.param_history[-1], np.concatenate(list(r.values.values())),
                               rtol=1e-6)
    assert r.compile_time >= 0 and r.solve_time > 0 and np.all(np.diff(r.history) <= 1e-15)
    d = r.as_dict()
    assert d["result"] == "converged" and len(d["parameters"]) == 10 and d["history"]
    assert set(d["parameters"][0]) == {"name", "path", "start", "value", "stderr", "bound",
                                       "at_bound", "undetermined"}
    text = r.summary()
    assert "objects[0].material.shininess" in text and "result: converged" in text


def test_masks_and_weights(points_target):
    # Corrupt the left half of the target: masked out, the fit is still exact.
    bad = points_target.copy()
    bad[:, :16, :3] = 0.9
    mask = np.ones((32, 32), bool)
    mask[:, :16] = False
    r = fitting.fit(sphere_scene(WRONG), bad, masks=mask, backend=points_backend())
    assert r.success and np.max(material_rel_error(r, PLASTIC)) < 1e-4
    assert r.n_residuals == 32 * 16 * 3
    w = np.where(mask, 1.0, 0.0)
    r2 = fitting.fit(sphere_scene(WRONG), bad, weights=w, backend=points_backend())
    np.testing.assert_allclose(r2.param_history[-1], r.param_history[-1], rtol=1e-6)


def test_a_mask_selects_whatever_its_scale(points_target):
    """A 0/255 mask (as a PNG holds it) selects the same pixels as a boolean one; it scaled
    the residuals by 255 before (RMS 0.5, target_not_reached). NaN or negative masks are
    refused."""
    bad = points_target.copy()
    bad[:, :16, :3] = 0.9
    mask = np.ones((32, 32), bool)
    mask[:, :16] = False
    r = fitting.fit(sphere_scene(WRONG), bad, masks=mask, backend=points_backend())
    r8 = fitting.fit(sphere_scene(WRONG), bad, masks=mask.astype(np.uint8) * 255,
                     backend=points_backend())
    assert r8.success and r8.rms == pytest.approx(r.rms, rel=1e-6, abs=1e-12)
    np.testing.assert_allclose(r8.param_history[-1], r.param_history[-1], rtol=1e-6)
    for m in (np.where(mask, 1.0, np.nan), np.where(mask, 1.0, -1.0)):
        with pytest.raises(ValueError, match="masks\\[0\\] must be boolean or finite"):
            fitting.fit(sphere_scene(WRONG), bad, masks=m, backend=points_backend())


def test_scaling_every_weight_changes_no_verdict(points_target):
    """The 8-bit noise floor is per target value; the Jacobian is of the weighted residual.
    Before, weights 0.01 made material.ambient undetermined and 0.001 every parameter."""
    t = np.round(points_target * 255) / 255
    base = fitting.fit(sphere_scene(WRONG), t, rms_tol=None, backend=points_backend())
    for w in (0.01, 0.001, 100.0):
        r = fitting.fit(sphere_scene(WRONG), t, weights=w, rms_tol=None,
                        backend=points_backend())
        assert r.undetermined == base.undetermined == []
        for k, v in base.stderrs.items():
            np.testing.assert_allclose(r.stderrs[k], v, rtol=1e-6, err_msg=k)


def test_a_zero_d_array_weight_is_a_number_for_every_target(points_target):
    """`weights=np.asarray(2.0)` with two targets raised IndexError (tuple index out of
    range): a 0-d array was not taken for a number."""
    base = fitting.fit(sphere_scene(WRONG), [points_target, points_target], weights=2.0,
                       backend=points_backend())
    for w in (np.asarray(2.0), jnp.asarray(2.0), np.float32(2.0)):
        r = fitting.fit(sphere_scene(WRONG), [points_target, points_target], weights=w,
                        backend=points_backend())
        np.testing.assert_allclose(r.param_history[-1], base.param_history[-1], rtol=1e-6)


def test_a_product_ambiguity_on_a_noisy_target_names_no_dead_start(points_target):
    """Light colour x albedo on a noisy target ("target_not_reached"): the ambiguity is named,
    and the warning that the start may be where the parameters have no effect is not (it
    fired for any undetermined combination of a fit that did not succeed)."""
    noisy = points_target + np.random.default_rng(0).normal(0, 0.02, points_target.shape)
    r = fitting.fit(sphere_scene(WRONG), noisy, free=["material.diffuse", "lights[0].diffuse"],
                    backend=points_backend(), rms_tol=1e-3)
    assert not r.success
    assert any("lights[0].diffuse x objects[0].material.diffuse" in w for w in r.warnings)
    assert not any("the start may be where" in w for w in r.warnings), r.warnings


def test_mask_and_weight_lists_with_none_entries(points_target):
    """A list holding None for one target (what the CLI passes for a target without alpha)
    raised NumPy's "inhomogeneous shape" error (np.ndim of the list ran first)."""
    m = np.ones((32, 32), bool)
    base = fitting.fit(sphere_scene(WRONG), [points_target, points_target],
                       backend=points_backend())
    for kw in (dict(masks=[None, m]), dict(weights=[None, np.ones((32, 32))]),
               dict(weights=[1.0, np.ones((32, 32))])):
        r = fitting.fit(sphere_scene(WRONG), [points_target, points_target],
                        backend=points_backend(), **kw)
        np.testing.assert_allclose(r.param_history[-1], base.param_history[-1], rtol=1e-9)


def test_weights_of_rows_no_parameter_moves_change_no_verdict():
    """The noise floor scales with the weights of the informative rows only. Before, it took
    the RMS of every non-zero weight, so weighting the background (rows no material moves)
    300x raised the floor ~200x and flagged determined parameters undetermined."""
    t = np.asarray(dl.render(sphere_scene(PLASTIC)))
    t = np.round(t * 255) / 255
    covered = t[..., 3] > 0
    assert 0.2 < covered.mean() < 0.8
    base = fitting.fit(sphere_scene(WRONG), t, rms_tol=None)
    w = np.where(covered, 1.0, 300.0)
    r = fitting.fit(sphere_scene(WRONG), t, weights=w, rms_tol=None)
    assert r.undetermined == base.undetermined == []
    for k, v in base.stderrs.items():
        np.testing.assert_allclose(r.stderrs[k], v, rtol=1e-6, err_msg=k)


def test_value_takes_fits_shorthands(points_target):
    r = fitting.fit(sphere_scene(WRONG), points_target, free=["k_d", "light.diffuse"],
                    warm_start=False, max_steps=2, uncertainty=False, rms_tol=None,
                    backend=points_backend())
    kd = r.values["objects[0].material.diffuse"]
    for path in ("k_d", "material.diffuse", "objects[0].material.diffuse"):
        np.testing.assert_array_equal(r.value(path), kd)
    np.testing.assert_array_equal(r.value("light.diffuse"), r.values["lights[0].diffuse"])
    with pytest.raises(KeyError, match="not a fitted path"):
        r.value("material.specular")
    s = sphere_scene(WRONG)
    s = eqx.tree_at(lambda s: s.objects, s, [dataclasses.replace(s.objects[0],
                                                                 back_material=PLASTIC)])
    r = fitting.fit(s, points_target, free=["back_material.diffuse"], warm_start=False,
                    max_steps=1, uncertainty=False, rms_tol=None, backend=points_backend())
    np.testing.assert_array_equal(r.value("back_material.diffuse"),
                                  r.values["objects[0].back_material.diffuse"])


def test_nothing_left_to_compare_is_refused(points_target):
    """Masks or weights that leave no residual: a clear error, not a fit whose RMS is NaN and
    whose every parameter is "undetermined" (what it returned before)."""
    for kw in (dict(masks=np.zeros((32, 32), bool)), dict(weights=0.0)):
        with pytest.raises(ValueError, match="leave no pixel to compare"):
            fitting.fit(sphere_scene(WRONG), points_target, backend=points_backend(), **kw)


def test_a_mask_of_background_only_is_refused_or_named():
    """A mask that keeps only pixels no object covers: with the visibility cached (material
    free) a clear error before anything is solved; with a light free, one warning naming the
    zero Jacobian. Before: "converged" in one step, every parameter undetermined, and one
    warning per field advising another light setup."""
    s = sphere_scene(PLASTIC, n=16)
    target = np.asarray(dl.render(s))
    background = target[..., 3] == 0
    assert background.any() and not background.all()
    with pytest.raises(ValueError, match="keep only pixels no object covers"):
        fitting.fit(with_material(s, WRONG), target, masks=background)
    # a camera that sees no object is not blamed on masks that were never given
    away = eqx.tree_at(lambda s: s.camera, s, dl.Camera.look_at((0, -3, 2.5), (0, -6, 5)))
    with pytest.raises(ValueError, match="no object covers any pixel.*check the camera"):
        fitting.fit(with_material(away, WRONG), target)
    # one target's mask as nested lists (a list was taken for one mask per target)
    with pytest.raises(ValueError, match="keep only pixels no object covers"):
        fitting.fit(with_material(s, WRONG), target, masks=background.tolist())
    # the object's pixels (even one) are enough to pass the check
    one = background.copy()
    one[np.argwhere(~background)[0][0], np.argwhere(~background)[0][1]] = True
    r = fitting.fit(with_material(s, WRONG), target, masks=one, max_steps=1, warm_start=False,
                    rms_tol=None)
    assert not any("no compared pixel" in w for w in r.warnings)
    r = fitting.fit(s, target, masks=background, free=["lights[0].position"], max_steps=3,
                    rms_tol=None)
    assert all(p.undetermined and np.isinf(p.stderr) for p in r.parameters)
    (w,) = [w for w in r.warnings if "no compared pixel depends on any free parameter" in w]
    assert not any("Add targets" in w for w in r.warnings)


def test_an_undetermined_mesh_is_named_in_a_short_warning():
    """A free mesh's undetermined combination has hundreds of components: the warning names
    eight and counts the rest (the parameter rows flag every one)."""
    from fitting._uncertainty import Uncertainty
    comps = [f"objects[0].mesh.vertices.[{i},0]" for i in range(300)]
    u = Uncertainty(stderr=np.zeros(0), undetermined=np.zeros(0, bool),
                    combinations=[(("objects[0].mesh.vertices",), comps, 1e-4, None)],
                    sigma=0.0, singular_values=np.zeros(0), threshold=1e-3)
    (w,) = u.warnings()
    assert "[7,0] and 292 more;" in w and "[8,0]" not in w and len(w) < 600


def test_warm_start_lowers_the_start_loss(points_target):
    cold = fitting.fit(sphere_scene(WRONG), points_target, warm_start=False, max_steps=1,
                       backend=points_backend())
    warm = fitting.fit(sphere_scene(WRONG), points_target, warm_start=True, max_steps=1,
                       backend=points_backend())
    assert warm.history[0] < 0.1 * cold.history[0]
    assert warm.warm_start_time > 0


def test_fitted_scene_holds_the_values_in_scene_units(points_target):
    r = fitting.fit(sphere_scene(WRONG), points_target, backend=points_backend())
    m = r.scene.objects[0].material
    np.testing.assert_allclose(np.asarray(m.diffuse)[:3], np.asarray(PLASTIC.diffuse)[:3],
                               rtol=1e-6)
    assert float(m.diffuse[3]) == float(WRONG.diffuse[3])  # alpha held
    np.testing.assert_allclose(float(m.shininess), 20.0, rtol=1e-6)


def test_repeated_fits_compile_once_on_points(points_target):
    s = sphere_scene(WRONG)
    fitting.fit(s, points_target, backend=points_backend())
    n0, w0 = dl.trace_count("fit"), dl.trace_count("fit_warm_start")
    other = with_material(s, dl.Material(ambient=(0.3, 0.2, 0.1, 1), diffuse=(0.2, 0.6, 0.5, 1),
                                         specular=(0.3, 0.3, 0.2, 1), shininess=10.0))
    r = fitting.fit(other, points_target * 0.9, backend=points_backend())
    assert dl.trace_count("fit") == n0 and dl.trace_count("fit_warm_start") == w0
    assert r.compile_time == 0.0
    # A new structure (another free set) compiles anew.
    fitting.fit(s, points_target, free=["material.diffuse"], backend=points_backend())
    assert dl.trace_count("fit") == n0 + 1


def test_new_starts_of_a_light_position_and_attenuation_compile_once(points_target):
    """A free field's natural scale comes from its start value for a point light's position
    (its distance) and for scalar light fields (an attenuation factor): it was part of the
    compiled structure, so every new start compiled the fit again."""
    from fit_scenes import white_point
    free = ["lights[0].position", "lights[0].linear_attenuation"]
    s = sphere_scene(PLASTIC, lights=[white_point((2.0, -2.0, 3.0), linear_attenuation=0.1)])
    r0 = fitting.fit(s, points_target, free=free, max_steps=3, warm_start=False,
                     backend=points_backend())
    n0 = dl.trace_count("fit")
    s2 = sphere_scene(PLASTIC, lights=[white_point((6.0, -5.0, 9.0), linear_attenuation=0.7)])
    r = fitting.fit(s2, points_target, free=free, max_steps=3, warm_start=False,
                    backend=points_backend())
    assert dl.trace_count("fit") == n0 and r.compile_time == 0.0
    assert r.param_history[0].tolist() == [6.0, -5.0, 9.0, 0.7]     # its own start, in units
    assert r0.param_history[0].tolist() == [2.0, -2.0, 3.0, 0.1]


@pytest.mark.slow
def test_light_colour_fit_on_points():
    truth = sphere_scene(PLASTIC, lights=[white_point(diffuse=(0.9, 0.7, 0.5, 1))])
    tgt = points_backend().render(truth)
    start = sphere_scene(PLASTIC, lights=[white_point(diffuse=(0.3, 0.3, 0.3, 1))])
    r = fitting.fit(start, tgt, free=["lights[0].diffuse"], backend=points_backend())
    np.testing.assert_allclose(r.value("lights[0].diffuse"), [0.9, 0.7, 0.5], rtol=1e-6)


def test_every_result_code_has_a_short_one_line_message():
    """GN's "singular" carried lineax's 17-line text addressed to developers."""
    import optimistix as optx

    from fitting._solvers import result_message, result_name
    for name, item in optx.RESULTS._name_to_item.items():
        code = int(item._value)
        msg = result_message(code)
        assert "\n" not in msg and 0 < len(msg) < 240, (name, msg)
        assert "bug" not in msg
    assert result_name(int(optx.RESULTS._name_to_item["singular"]._value)) == "singular"


def test_max_steps_at_a_frozen_optimum_says_so():
    """LM tests convergence on accepted steps only (as optimistix does): at an optimum that
    roundoff cannot improve it rejects every step until max_steps, and the message blamed the
    tolerances or the start. (Whether a given fit idles so depends on roundoff: a noisy 32 x 32
    target did for 23 steps in one process and not under pytest, so the note is tested on
    parameter histories.)"""
    from fitting._fit import _frozen_note
    moving = np.cumsum(np.ones((6, 2)), axis=0)
    assert _frozen_note(moving) == ""
    idle = np.concatenate([moving, np.repeat(moving[-1:], 3, axis=0)])
    note = _frozen_note(idle)
    assert "did not change in the last 3 steps" in note and "\n" not in note
    assert _frozen_note(idle[:-1]) == ""
    # jitter within a hair for 10 steps (a spot cutoff on its softened edge: 1e-6 about 20.02)
    jitter = 20.0227 + 1e-6 * np.cos(np.arange(30.0))[:, None] * np.ones(2)
    note = _frozen_note(jitter)
    assert "moved by at most 1e-07 of their size in the last 10 steps" in note
    assert _frozen_note(np.concatenate([moving, jitter[:8]])) == ""


def test_the_compiled_program_cache_is_bounded(monkeypatch):
    """Each fit with a fresh `lambda` view compiled a program the cache kept for the process's
    life (+18 MB a fit); the cache now keeps the most recently used `CACHE_SIZE`."""
    from fitting import _solve

    monkeypatch.setattr(_solve, "CACHE_SIZE", 3)
    monkeypatch.setattr(_solve, "_CACHE", type(_solve._CACHE)())
    x = {"a": jnp.ones(3)}
    keep, _ = _solve.compiled("t", (first := lambda t: t["a"] * 2.0), x)
    for k in range(6):
        _solve.compiled("t", lambda t, k=k: t["a"] + k, x)
        _, again = _solve.compiled("t", first, x)      # used again: kept, not recompiled
        assert again == 0.0
    assert len(_solve._CACHE) == 3
    np.testing.assert_allclose(keep(x), 2.0)
