"""Effects: the specialised program equals the general one, and shade_effects switches off
exactly the terms that are zero (and nothing else)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import (
    LIGHT_KINDS,
    random_light,
    random_light_model,
    random_material,
    random_points,
    stack_trees,
)

import difflight as dl

BLACK = (0.0, 0.0, 0.0, 1.0)
WHITE = (1.0, 1.0, 1.0, 1.0)
S = 8  # numeric draws per structure, batched along a leading axis
P = 24  # points per draw


def random_scene(seed):
    """A random structure (kinds, which terms are zero, light model), drawn S times.

    Returns batched material, back material, lights (leading axis S, then 1 to broadcast over
    the points), the light model, points (S, P, 3), normals and front_facing.
    """
    rng = np.random.default_rng(seed)
    n_lights = int(rng.integers(1, 6))
    kinds = [LIGHT_KINDS[i] for i in rng.integers(0, len(LIGHT_KINDS), n_lights)]
    flags = [dict(attenuation=bool(rng.integers(2)), specular=bool(rng.integers(2)),
                  ambient=bool(rng.integers(2))) for _ in kinds]
    mat_flags = dict(specular=bool(rng.integers(3)), emission=bool(rng.integers(2)))
    lm = random_light_model(rng, local_viewer=bool(rng.integers(2)),
                            specular=("blinn-phong", "phong")[int(rng.integers(2))],
                            two_side=bool(rng.integers(2)),
                            scale=0.3 * int(rng.integers(2)))  # global ambient zero or not
    scale = 1.0 / n_lights
    mats = [random_material(rng, scale=0.8, **mat_flags) for _ in range(S)]
    backs = [random_material(rng, scale=0.8, **mat_flags) for _ in range(S)]
    lights = [stack_trees([random_light(rng, k, scale=scale, **f) for _ in range(S)])
              for k, f in zip(kinds, flags)]
    pts, nrm = zip(*(random_points(rng, P) for _ in range(S)))
    ff = rng.integers(0, 2, (S, P)).astype(bool)
    return (stack_trees(mats), stack_trees(backs), lights, lm, np.stack(pts), np.stack(nrm), ff)


FAST_SEEDS = range(6)
SEEDS = [*FAST_SEEDS, *(pytest.param(s, marks=pytest.mark.slow) for s in range(6, 30))]


@pytest.mark.parametrize("seed", SEEDS)
def test_specialised_equals_general(seed):
    m, back, lights, lm, pts, nrm, ff = random_scene(seed)
    kw = dict(back_material=back, front_facing=ff) if lm.two_side else {}
    eff = dl.shade_effects((m, back) if lm.two_side else m, lights, lm)
    general = dl.general_effects(len(lights), lm)
    spec = dl.shade_points(pts, nrm, m, lights, lm, **kw)
    ref = dl.shade_points(pts, nrm, m, lights, lm, effects=general, **kw)
    assert spec.shape == (S, P, 4)
    err = float(jnp.max(jnp.abs(spec - ref)))
    assert err <= 1e-6, f"{eff.describe()}: specialised differs from general by {err:.2e}"
    # Not a vacuous comparison: some light reaches the points and not everything is clamped.
    lit = (ref[..., :3] > 0) & (ref[..., :3] < 1)
    assert lit.mean() > 0.3


def test_the_random_structures_cover_every_switch():
    # The scenes above specialise every way: each kind, attenuation, spot and term on and off.
    seen = set()
    for seed in FAST_SEEDS:
        m, back, lights, lm, *_ = random_scene(seed)
        eff = dl.shade_effects((m, back), lights, lm)
        for le in eff.lights:
            seen |= {("kind", le.kind), ("spot", le.spot), ("att", le.attenuation),
                     ("spec", le.specular), ("amb", le.ambient)}
        seen |= {("emission", eff.emission), ("global", eff.global_ambient),
                 ("lv", eff.local_viewer), ("model", eff.specular_model),
                 ("two", eff.two_side)}
    want = {("kind", "directional"), ("kind", "positional")} | {
        (k, v) for k in ("spot", "att", "spec", "amb", "emission", "global", "lv", "two")
        for v in (True, False)} | {("model", "phong"), ("model", "blinn-phong")}
    assert want <= seen, want - seen


# --- what shade_effects switches off -------------------------------------------------------

M = dl.Material(specular=(0.5, 0.5, 0.5, 1.0), shininess=10.0, emission=(0.1, 0, 0, 1))
LM = dl.LightModel()


def effects_of(light, material=M, light_model=LM, **kw):
    return dl.shade_effects(material, [light], light_model, **kw).lights[0]


def test_black_specular_removes_the_specular_term():
    lit = dl.Light.light0()
    assert effects_of(lit).specular
    assert not effects_of(lit, dl.Material(shininess=10.0)).specular  # material k_s black
    assert not effects_of(dl.Light.light0(specular=BLACK)).specular  # light s_i black
    # Only RGB decides: a black colour with alpha 1 is still black; one non-zero channel is not.
    assert effects_of(dl.Light.light0(specular=(0.0, 0.0, 1e-9, 0.0))).specular
    # Diffuse and ambient likewise.
    le = effects_of(dl.Light.light0(diffuse=BLACK))
    assert not le.diffuse and not le.ambient and le.specular
    assert effects_of(dl.Light(ambient=(0.1, 0.1, 0.1, 1))).ambient


def test_default_attenuation_removes_attenuation():
    assert not effects_of(dl.Light.point((0.0, 0.0, 1.0), diffuse=WHITE)).attenuation
    for f in ("constant", "linear", "quadratic"):
        value = 2.0 if f == "constant" else 0.1
        light = dl.Light.point((0.0, 0.0, 1.0), diffuse=WHITE, **{f"{f}_attenuation": value})
        assert effects_of(light).attenuation, f


def test_directional_kind():
    le = effects_of(dl.Light.directional((0.0, 1.0, 1.0), diffuse=WHITE,
                                         constant_attenuation=3.0))
    assert le.kind == "directional" and not le.attenuation and not le.spot
    assert le.label == "directional"
    # A directional light with a cone keeps its spot factor (GL and Mesa cone it).
    le = effects_of(dl.Light(position=(0.0, 0.0, 1.0, 0.0), spot_cutoff=30.0, diffuse=WHITE))
    assert le.kind == "directional" and le.spot and le.label == "directional spot"


def test_cutoff_180_is_a_point_light():
    le = effects_of(dl.Light.point((0.0, 0.0, 2.0), diffuse=WHITE))
    assert le.kind == "positional" and not le.spot and le.label == "point"
    le = effects_of(dl.Light.spot((0.0, 0.0, 2.0), (0.0, 0.0, -1.0), 30.0, diffuse=WHITE))
    assert le.kind == "positional" and le.spot and le.label == "spot"


def test_gl_light1_default_contributes_nothing():
    le = effects_of(dl.Light())  # GL_LIGHT1..7: black diffuse and specular, black ambient
    assert not le.contributes
    assert effects_of(dl.Light.light0()).contributes
    eff = dl.shade_effects(M, [dl.Light(), dl.Light.light0(), dl.Light()], LM)
    assert [ix for _, ix in eff.light_groups()] == [(1,)]
    # And shading with the dark lights equals shading without them.
    p, n = random_points(np.random.default_rng(3), 16)
    a = dl.shade_points(p, n, M, [dl.Light(), dl.Light.light0(), dl.Light()], LM)
    b = dl.shade_points(p, n, M, [dl.Light.light0()], LM)
    np.testing.assert_array_equal(a, b)


def test_emission_and_global_ambient_switches():
    assert dl.shade_effects(M, [], LM).emission
    assert not dl.shade_effects(dl.Material(), [], LM).emission
    assert dl.shade_effects(M, [], LM).global_ambient
    assert not dl.shade_effects(M, [], dl.LightModel(ambient=BLACK)).global_ambient
    assert not dl.shade_effects(dl.Material(ambient=BLACK), [], LM).global_ambient
    # A back material's non-zero term keeps it on for both.
    back = dl.Material(emission=(0.0, 0.2, 0.0, 1.0))
    assert dl.shade_effects((dl.Material(), back), [], LM).emission


def test_free_and_traced_values_keep_terms_on():
    dark = dl.Light.point((0.0, 0.0, 1.0), diffuse=WHITE)
    assert effects_of(dark, dl.Material(), free_lights=[("specular",)]).specular is False
    assert effects_of(dark, dl.Material(), free_lights=[("specular",)],
                      material_free=("specular",)).specular
    assert effects_of(dark, free_lights=[("linear_attenuation",)]).attenuation
    assert effects_of(dark, free_lights=[("spot_cutoff",)]).spot
    assert effects_of(dark, free_lights=[("position",)]).kind == "general"
    seen = []

    @jax.jit
    def traced(w, ks):
        li = dl.Light(position=jnp.concatenate([jnp.zeros(3), w[None]]), diffuse=WHITE)
        seen.append(effects_of(li, dl.Material(specular=ks)))
        return w

    traced(jnp.asarray(0.0), jnp.asarray(BLACK))
    assert seen[0].kind == "general" and seen[0].specular and seen[0].spot


def test_effects_are_hashable_and_compare_by_structure():
    a = dl.shade_effects(M, [dl.Light.point((0.0, 0.0, 1.0), diffuse=WHITE)], LM)
    b = dl.shade_effects(M.__class__(specular=(0.1, 0.2, 0.3, 1.0), shininess=99.0,
                                     emission=(0.5, 0.5, 0.5, 1.0)),
                         [dl.Light.point((5.0, 1.0, 1.0), diffuse=(0.2, 0.2, 0.2, 1.0))], LM)
    c = dl.shade_effects(M, [dl.Light.directional((0.0, 0.0, 1.0), diffuse=WHITE)], LM)
    assert a == b and hash(a) == hash(b)
    assert a != c
    assert len({a, b, c}) == 2
    assert "point" in a.describe() and "directional" in c.describe()
