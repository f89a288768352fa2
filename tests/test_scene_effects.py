"""Scene-level effects (issue 6, part 1): only the effects a scene calls for are compiled.

- The specialised programs equal the general one (every effect on, the scene's own values) to
  1e-6, for `shade_points` and for whole images, on random scenes.
- Trace counts: the same structure with new numbers shares one compiled program; each change of
  structure (a term appearing, a light's kind, attenuation, a spot cone, shading mode, culling,
  raster mode, supersampling) compiles a new one.
- A free parameter keeps its term although its value is 0 (so it gets a gradient).
- Inside a user's `jit` the deciding values are traced: the general form is used, same image.

Visibility depends on geometry only, so the random scenes share one geometry and are shaded on
its cached fragments (`shade_fragments(scene, rasterize(base))` is `render(scene)`: the same
geometry, camera and raster settings); two tests call `render` itself.
"""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import LIGHT_KINDS, random_light, random_light_model, random_material

import difflight as dl

W = H = 24
TOL = 1e-6
WHITE = (1.0, 1.0, 1.0, 1.0)
BLACK = (0.0, 0.0, 0.0, 1.0)

_TORUS = dl.torus(1.0, 0.4, 12, 6)
_BALL = dl.icosphere(0.45, 1)
_BALL_AT = dl.translate((0.9, -0.9, 0.6))
_CAMERA = dl.Camera.look_at((0.0, -3.0, 2.5), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), fovy=45.0,
                            aspect=1.0, near=0.1, far=100.0)


def make_scene(lights, materials, backs=(None, None), shading=("gouraud", "phong"),
               light_model=None, raster=None):
    objs = [dl.Object(mesh=_TORUS, material=materials[0], back_material=backs[0],
                      shading=shading[0]),
            dl.Object(mesh=_BALL, transform=_BALL_AT, material=materials[1],
                      back_material=backs[1], shading=shading[1])]
    return dl.Scene(objects=objs, lights=tuple(lights), camera=_CAMERA,
                    light_model=light_model or dl.LightModel(), width=W, height=H,
                    raster=raster or dl.RasterSettings(mode="hard"))


def base_scene(**kw):
    m = dl.Material(diffuse=(0.7, 0.4, 0.2, 1.0), specular=(0.5, 0.5, 0.5, 1.0), shininess=20.0)
    return make_scene([dl.Light.point((2.0, -2.0, 3.0), diffuse=WHITE, specular=WHITE)],
                      (m, m), **kw)


@pytest.fixture(scope="module")
def hard_fragments():
    return dl.rasterize(base_scene())


@pytest.fixture(scope="module")
def soft_fragments():
    return dl.rasterize(base_scene(raster=dl.RasterSettings(mode="soft", sigma=2e-3, gamma=1e-2,
                                                            candidates=4)))


def random_scene(seed, raster=None):
    """Random lights (every kind, terms and attenuation on or off), materials (specular and
    emission zero or not), light model and per-object shading, on the shared geometry."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 7))
    kinds = [LIGHT_KINDS[i] for i in rng.integers(0, len(LIGHT_KINDS), n)]
    lights = [random_light(rng, k, scale=1.2 / n, attenuation=bool(rng.integers(2)),
                           specular=bool(rng.integers(2)), ambient=bool(rng.integers(2)),
                           distance=3.5, cutoff=(25.0, 70.0)) for k in kinds]
    lm = random_light_model(rng, local_viewer=bool(rng.integers(2)),
                            specular=("blinn-phong", "phong")[int(rng.integers(2))],
                            two_side=bool(rng.integers(2)), scale=0.3 * int(rng.integers(2)))
    flags = [dict(specular=bool(rng.integers(2)), emission=bool(rng.integers(2)))
             for _ in range(2)]
    mats = [random_material(rng, scale=0.8, shininess=(1.0, 100.0), **f) for f in flags]
    backs = [random_material(rng, scale=0.8, **f) if rng.integers(2) else None for f in flags]
    shading = tuple(("flat", "gouraud", "phong")[i] for i in rng.integers(0, 3, 2))
    return make_scene(lights, mats, backs, shading, lm, raster)


def _not_vacuous(img):
    """Some pixels are covered and lit without clamping (the comparison can fail)."""
    rgb = np.asarray(img[..., :3])
    cov = np.asarray(img[..., 3]) > 0.5
    assert cov.mean() > 0.2
    assert ((rgb[cov] > 1e-3) & (rgb[cov] < 1 - 1e-3)).mean() > 0.3


# --- specialised == general ------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(3))
def test_shade_points_specialised_equals_general(seed):
    # The scene's lights in eye space, lit at random eye-space points: the object's effects
    # (with randomly chosen free fields, which keep their terms) against every effect on.
    sc = random_scene(100 + seed)
    rng = np.random.default_rng(seed)
    lights = dl.transform_lights(sc.lights, sc.camera.view, sc.light_space)
    free = [p for p in ("objects[0].material.specular", "objects[0].material.emission",
                        "lights[0].position", "lights[0].linear_attenuation",
                        "light_model.ambient") if rng.integers(2)]
    eff = dl.scene_structure(sc, free).shading[0]
    obj = sc.objects[0]
    pts = rng.uniform(-1.5, 1.5, (512, 3)) + np.array([0.0, 0.0, -3.9])
    nrm = rng.normal(size=(512, 3))
    ff = rng.integers(0, 2, 512).astype(bool)
    kw = dict(back_material=obj.back_material, front_facing=ff)
    spec = dl.shade_points(pts, nrm, obj.material, lights, sc.light_model, effects=eff, **kw)
    ref = dl.shade_points(pts, nrm, obj.material, lights, sc.light_model, effects=eff.general(),
                          **kw)
    assert eff != eff.general()
    err = float(jnp.max(jnp.abs(spec - ref)))
    assert err <= TOL, f"{eff.describe()}: specialised differs from general by {err:.2e}"
    assert ((np.asarray(ref[..., :3]) > 0) & (np.asarray(ref[..., :3]) < 1)).mean() > 0.3


@pytest.mark.parametrize("seed,mode", [(0, "hard"), (2, "soft"),
                                       pytest.param(1, "hard", marks=pytest.mark.slow),
                                       pytest.param(3, "soft", marks=pytest.mark.slow)])
def test_image_specialised_equals_general(seed, mode, hard_fragments, soft_fragments):
    frags = hard_fragments if mode == "hard" else soft_fragments
    raster = None if mode == "hard" else dl.RasterSettings(mode="soft", sigma=2e-3, gamma=1e-2,
                                                           candidates=4)
    sc = random_scene(seed, raster)
    st = dl.scene_structure(sc)
    general = st.general().shading
    assert general == dl.general_scene_effects(sc) and st.shading != general
    spec = dl.shade_fragments(sc, frags, effects=st.shading)
    ref = dl.shade_fragments(sc, frags, effects=general)
    err = float(jnp.max(jnp.abs(spec - ref)))
    assert err <= TOL, f"{st.describe()}\nspecialised image differs from general by {err:.2e}"
    _not_vacuous(ref)


def test_the_random_scenes_cover_every_switch():
    seen = set()
    for seed in range(4):
        for o in dl.scene_structure(random_scene(seed)).objects:
            seen.add(("shading", o.shading))
            e = o.lighting
            for le in e.lights:
                seen |= {("kind", le.kind), ("spot", le.spot), ("att", le.attenuation),
                         ("spec", le.specular)}
            seen |= {("emission", e.emission), ("lv", e.local_viewer), ("two", e.two_side),
                     ("model", e.specular_model)}
    want = {("shading", s) for s in ("flat", "gouraud", "phong")} | {
        ("kind", "directional"), ("kind", "positional"), ("model", "phong"),
        ("model", "blinn-phong")} | {(k, v) for k in ("spot", "att", "spec", "emission", "lv",
                                                       "two") for v in (True, False)}
    assert want <= seen, want - seen


def test_render_specialised_equals_general_and_cached_fragments():
    sc = random_scene(0)  # shaded above on cached fragments: only rasterize compiles here
    img = dl.render(sc)
    ref = dl.render(sc, effects=dl.general_scene_effects(sc))
    assert float(jnp.max(jnp.abs(img - ref))) <= TOL
    # render(scene) is shade_fragments on the fragments of any scene of the same geometry.
    again = dl.shade_fragments(sc, dl.rasterize(base_scene()))
    np.testing.assert_allclose(np.asarray(again), np.asarray(img), atol=1e-12)
    _not_vacuous(ref)


# --- trace counts ----------------------------------------------------------------------------


def counts():
    return dl.trace_count("rasterize"), dl.trace_count("shade_fragments")


def test_same_structure_new_numbers_reuse_one_program():
    a = base_scene()
    m = dl.Material(ambient=(0.1, 0.3, 0.2, 1.0), diffuse=(0.2, 0.6, 0.9, 1.0),
                    specular=(0.9, 0.1, 0.1, 1.0), emission=BLACK, shininess=77.0)
    b = make_scene([dl.Light.point((-1.0, -3.0, 2.0), diffuse=(0.5, 0.9, 0.2, 1.0),
                                   specular=(0.3, 0.3, 0.8, 1.0))],
                   (m, m), light_model=dl.LightModel(ambient=(0.05, 0.1, 0.0, 1.0)))
    sa, sb = dl.scene_structure(a), dl.scene_structure(b)
    assert sa == sb and hash(sa) == hash(sb)
    img_a = dl.render(a)
    before = counts()
    img_b = dl.render(b)
    assert counts() == before, "a change of numbers retraced"
    assert float(jnp.max(jnp.abs(img_a - img_b))) > 0.1


def _edit_light(**kw):
    return lambda s: eqx.tree_at(lambda s: s.lights, s, (dataclasses.replace(s.lights[0], **kw),))


def _no_specular(s):
    return eqx.tree_at(lambda s: (s.objects[0].material.specular, s.objects[1].material.specular),
                       s, (jnp.asarray(BLACK), jnp.asarray(BLACK)))


def _phong_torus(s):
    return eqx.tree_at(lambda s: s.objects[0], s, dataclasses.replace(s.objects[0],
                                                                      shading="phong"))


def _directional(s):
    return _edit_light(position=jnp.asarray([2.0, -2.0, 3.0, 0.0]))(s)


def _same(s):
    return s


LIGHTING_CHANGES = {
    # name: (edit giving scene a, edit giving scene b) of base_scene(); a and b differ in
    # structure only by the named change.
    "specular 0 -> non-zero": (_no_specular, _same),
    "directional -> point": (_directional, _same),
    "attenuation (1,0,0) -> (1,0.1,0)": (_same, _edit_light(linear_attenuation=jnp.asarray(0.1))),
    "spot cutoff 180 -> 30": (_same, _edit_light(spot_cutoff=jnp.asarray(30.0),
                                                 spot_direction=jnp.asarray([-2.0, 2.0, -3.0]))),
    "local viewer off -> on": (_same, lambda s: eqx.tree_at(
        lambda s: s.light_model, s, dl.LightModel(local_viewer=True))),
    "shading mode gouraud -> phong": (_same, _phong_torus),
}


RASTER_CHANGES = {
    "cull none -> back": dict(cull="back"),
    "front face ccw -> cw": dict(front_face="cw"),
    "hard -> soft": dict(mode="soft"),
    "1x1 -> 2x2 samples": dict(samples=2),
}


@pytest.mark.parametrize("name", list(RASTER_CHANGES))
def test_a_change_of_raster_structure_retraces_rasterize(name):
    # Traced only (jax.eval_shape): proves the compiled program's key changes, without paying
    # for compiling it; both sides use the same (fallback) binning plan.
    a = base_scene()
    b = base_scene(raster=dl.RasterSettings(**({"mode": "hard"} | RASTER_CHANGES[name])))
    assert dl.scene_structure(a) != dl.scene_structure(b)
    jax.eval_shape(dl.rasterize, a)
    before = dl.trace_count("rasterize")
    jax.eval_shape(dl.rasterize, a)
    assert dl.trace_count("rasterize") == before
    jax.eval_shape(dl.rasterize, b)
    assert dl.trace_count("rasterize") == before + 1, f"{name}: rasterize was not retraced"


def test_scene_structure_records_the_raster_and_object_choices():
    st = dl.scene_structure(base_scene(raster=dl.RasterSettings(mode="soft", candidates=5,
                                                                samples=3, cull="front")))
    assert (st.mode, st.cull, st.samples, st.candidates, st.width) == ("soft", "front", 3, 5, W)
    assert dl.scene_structure(base_scene()).candidates == 1  # hard mode keeps one per sample
    assert [o.lit_at for o in st.objects] == ["vertex", "fragment"]
    assert "object 1: phong (lit per fragment)" in st.describe()


# --- free parameters and traced values --------------------------------------------------------


def test_a_free_parameter_keeps_its_term(hard_fragments):
    sc = _no_specular(base_scene())
    path = "objects[0].material.specular"
    off = dl.scene_effects(sc)
    on = dl.scene_effects(sc, free=[path])
    assert not any(le.specular for le in off[0].lights)
    assert all(le.specular for le in on[0].lights)
    assert not any(le.specular for le in on[1].lights)  # only the named object's
    st = dl.scene_structure(sc, free=[path])
    assert st.shading == on and st.visibility_fixed
    assert not dl.scene_structure(sc, free=[path, "camera.view"]).visibility_fixed
    # Same image (the value is 0), but only the kept term gives the fit a gradient.
    def brightness(ks, effects):
        s = eqx.tree_at(lambda s: s.objects[0].material.specular, sc, ks)
        return jnp.sum(dl.shade_fragments(s, hard_fragments, effects=effects)[..., :3])

    ks = sc.objects[0].material.specular
    v_on, g_on = jax.value_and_grad(brightness)(ks, on)
    v_off, g_off = jax.value_and_grad(brightness)(ks, off)
    assert abs(float(v_on - v_off)) <= 1e-9 * float(v_off) and float(v_off) > 1.0
    assert float(jnp.min(g_on[:3])) > 0.1 and float(jnp.max(jnp.abs(g_off))) == 0.0


@pytest.mark.parametrize("path", ["material.diffuse", "objects[1].material.shininess",
                                  "lights[0].position", "light.diffuse", "light_model.ambient",
                                  "background", "objects[0].transform", "camera.view",
                                  "raster.sigma", "objects[1].mesh.vertices"])
def test_visibility_fixed_agrees_with_the_fits_fast_path(path):
    fitting = pytest.importorskip("fitting")
    sc = base_scene()
    fast = all(p.shading for p in fitting.parse_free(sc, [path]))
    assert dl.visibility_fixed([path]) == fast
    if not path.startswith("light."):  # fitting's alias of lights[0]; scene_effects wants that
        assert dl.scene_structure(sc, [path]).visibility_fixed == fast


def test_traced_values_use_the_general_form(hard_fragments):
    sc = random_scene(0)
    seen = []

    @jax.jit
    def shade_traced(s):
        seen.append(dl.scene_effects(s))
        return dl.shade_fragments(s, hard_fragments)

    img = shade_traced(sc)
    assert seen[0] == dl.general_scene_effects(sc) != dl.scene_structure(sc).shading
    np.testing.assert_allclose(np.asarray(img), np.asarray(dl.shade_fragments(sc, hard_fragments)),
                               atol=TOL)


@pytest.mark.slow
def test_render_inside_jit_equals_render():
    # A whole render inside the user's jit (traced geometry too: the fallback binning plan).
    sc = random_scene(5)
    np.testing.assert_allclose(np.asarray(jax.jit(dl.render)(sc)), np.asarray(dl.render(sc)),
                               atol=TOL)


def test_each_change_of_structure_compiles_one_new_shading_program(hard_fragments):
    # From no compiled programs: the base scene, then each changed scene, compiles exactly one
    # program each (the shading of cached fragments; visibility is untouched); shading them
    # all again compiles nothing.
    scenes = {"base": base_scene()}
    for name, (make_a, make_b) in LIGHTING_CHANGES.items():
        a, b = make_a(base_scene()), make_b(base_scene())
        assert dl.scene_structure(a) != dl.scene_structure(b), f"{name}: structure unchanged"
        scenes[name] = b if make_a is _same else a
    jax.clear_caches()  # (this test runs last in the file: the others keep their programs)
    for name, sc in scenes.items():
        r0, s0 = counts()
        dl.shade_fragments(sc, hard_fragments)
        assert counts() == (r0, s0 + 1), f"{name}: expected exactly one new shading program"
    before = counts()
    for sc in scenes.values():
        dl.shade_fragments(sc, hard_fragments)
    assert counts() == before, "a structure seen before was recompiled"
