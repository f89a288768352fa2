"""Materials recovered from rendered images (difflight.render), started from clearly wrong values.

Targets are 32 x 32 renders of a known sphere scene; the start material (`WRONG`) is off by
2x-10x in every number. Each (shading, raster mode) pair compiles one program; the other
tests reuse the Phong / hard one (same structure), so they cost only their solve.
"""

import numpy as np
import pytest
from fit_scenes import (
    MATTE,
    METAL,
    PLASTIC,
    WRONG,
    WRONG_FOR_METAL,
    material_rel_error,
    sphere_scene,
)

import difflight as dl
import fitting


def _target(material, **kw):
    return np.asarray(dl.render(sphere_scene(material, **kw)))


# soft: SoftRas-like edges (sigma 0.5 px^2: a silhouette blurred over a pixel or two; gamma
# 1e-2: the depth softmax blends near surfaces), not the practically hard default
_SOFT = dict(sigma=0.5, gamma=1e-2)


@pytest.mark.parametrize("shading,mode", [
    ("phong", "hard"), ("gouraud", "soft"),
    pytest.param("gouraud", "hard", marks=pytest.mark.slow),
    pytest.param("phong", "soft", marks=pytest.mark.slow)])
def test_plastic_recovered(shading, mode):
    kw = dict(shading=shading, mode=mode, **(_SOFT if mode == "soft" else {}))
    tgt = _target(PLASTIC, **kw)
    if mode == "soft":            # the silhouette is blurred: pixels of partial coverage
        assert np.sum((tgt[..., 3] > 0.05) & (tgt[..., 3] < 0.95)) > 40
    r = fitting.fit(sphere_scene(WRONG, **kw), tgt, warm_start=False)
    assert r.success, r.summary()
    err = material_rel_error(r, PLASTIC)
    assert np.max(err) < 1e-3, r.summary()
    assert not r.undetermined and np.all(np.isfinite([p.stderr for p in r.parameters]))
    assert r.fast_path and r.rms < 1e-8


def test_metal_recovered():
    tgt = _target(METAL)
    r = fitting.fit(sphere_scene(WRONG_FOR_METAL), tgt, warm_start=False)
    assert r.success, r.summary()
    assert np.max(material_rel_error(r, METAL)) < 1e-3, r.summary()


def test_metal_recovered_with_the_default_warm_start():
    # the shininess grid alone started LM at shininess 128 and specular red 1.0 (both bounds),
    # from where it crawled to max_steps with a 28% error (`fitting._warmstart`)
    tgt = _target(METAL)
    r = fitting.fit(sphere_scene(WRONG_FOR_METAL), tgt)
    assert r.success, r.summary()
    assert np.max(material_rel_error(r, METAL)) < 1e-3, r.summary()


def test_matte_reports_shininess_undetermined():
    tgt = _target(MATTE)
    r = fitting.fit(sphere_scene(WRONG), tgt, warm_start=False)
    assert r.success, r.summary()
    rows = {p.name: p for p in r.parameters}
    shin = rows["objects[0].material.shininess"]
    assert shin.undetermined and np.isinf(shin.stderr)
    assert any("objects[0].material.shininess" in w and "do not determine" in w
               for w in r.warnings)
    # k_s is determined (zero) and sits on its bound; k_a, k_d are recovered.
    np.testing.assert_allclose(r.value("material.specular"), 0.0, atol=1e-8)
    assert all(rows[f"objects[0].material.specular.{c}"].at_bound for c in "rgb")
    assert not any(rows[f"objects[0].material.{f}.{c}"].undetermined
                   for f in ("ambient", "diffuse", "specular") for c in "rgb")
    for f in ("ambient", "diffuse"):
        np.testing.assert_allclose(r.value(f"material.{f}"), np.asarray(getattr(MATTE, f))[:3],
                                   rtol=1e-6)


def test_zero_residual_target_converges_in_a_few_steps():
    tgt = _target(PLASTIC)
    r = fitting.fit(sphere_scene(PLASTIC), tgt, warm_start=False)
    assert r.success and r.steps <= 3, r.summary()
    assert r.rms < 1e-12


def test_unreachable_target_is_a_clear_non_success():
    # Pure green everywhere, background included: no material in [0, 1] can render it.
    tgt = np.zeros((32, 32, 4))
    tgt[..., 1] = 1.0
    r = fitting.fit(sphere_scene(WRONG), tgt, warm_start=False)
    assert not r.success and r.result == "target_not_reached"
    assert "cannot reproduce" in r.message and "rms_tol" in r.message
    assert np.isfinite(r.rms) and r.rms > 0.1
    assert all(np.isfinite(p.value) for p in r.parameters)
    assert "result: target_not_reached" in r.summary()


def test_max_steps_is_reported_not_hidden():
    tgt = _target(PLASTIC)
    r = fitting.fit(sphere_scene(WRONG), tgt, warm_start=False, max_steps=2)
    assert not r.success and r.result == "max_steps" and r.steps == 2
    assert "max_steps" in r.message
    # optimistix's own code, not a success code under another name
    import optimistix as optx
    assert r.code != 0 and r.code == int(optx.RESULTS.nonlinear_max_steps_reached._value)


def test_repeated_fits_of_one_structure_compile_once():
    tgt = _target(PLASTIC)
    fitting.fit(sphere_scene(WRONG), tgt, warm_start=False)
    n = dl.trace_count("fit")
    for m in (METAL, MATTE):
        r = fitting.fit(sphere_scene(WRONG_FOR_METAL), _target(m), warm_start=False)
        assert r.compile_time == 0.0
    assert dl.trace_count("fit") == n


@pytest.mark.slow
def test_warm_start_then_lm_recovers_plastic():
    tgt = _target(PLASTIC)
    r = fitting.fit(sphere_scene(WRONG), tgt, warm_start=True)
    assert r.success and np.max(material_rel_error(r, PLASTIC)) < 1e-3, r.summary()
    assert r.warm_start_time > 0
