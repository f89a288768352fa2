"""Closed-form tests of each term of GL's lighting equation (shade_points), and of its
behaviour as a JAX function (batching, dtypes, transformations, caching).

Every expected value is worked out by hand in the comment beside it, from
/work/shared/reference/gl-lighting-equation.md.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import difflight as dl

BLACK = (0.0, 0.0, 0.0, 1.0)
WHITE = (1.0, 1.0, 1.0, 1.0)
NO_AMBIENT = dl.LightModel(ambient=BLACK)
UP = (0.0, 0.0, 1.0)


def rgba(c, a=1.0):
    return (*c, a)


def shade1(material, lights, light_model=NO_AMBIENT, v=(0.0, 0.0, 0.0), n=UP, **kw):
    """RGBA at one point as a NumPy array."""
    out = dl.shade_points(jnp.asarray([v]), jnp.asarray([n]), material, lights, light_model, **kw)
    assert out.shape == (1, 4)
    return np.asarray(out[0])


def assert_rgb(got, want, alpha=None, atol=1e-12):
    np.testing.assert_allclose(got[:3], want, atol=atol, rtol=0)
    if alpha is not None:
        np.testing.assert_allclose(got[3], alpha, atol=atol, rtol=0)


# A material that only reflects one kind of light at a time.
def only(**colours):
    base = dict(ambient=BLACK, diffuse=BLACK, specular=BLACK, emission=BLACK)
    base.update(colours)
    return dl.Material(**base)


# --- each term --------------------------------------------------------------------------


def test_emission_only():
    # c = e_m: no ambient, diffuse or specular reflectance; the light changes nothing.
    m = only(emission=(0.1, 0.2, 0.3, 1.0), diffuse=(0.0, 0.0, 0.0, 0.5))
    got = shade1(m, [dl.Light.light0()], dl.LightModel())
    assert_rgb(got, (0.1, 0.2, 0.3), alpha=0.5)


def test_global_ambient_with_no_lights():
    # c = a_m * a_global = (0.5, 0.4, 0.3) * (0.2, 0.4, 0.6), with zero lights.
    m = only(ambient=(0.5, 0.4, 0.3, 1.0))
    got = shade1(m, [], dl.LightModel(ambient=(0.2, 0.4, 0.6, 1.0)))
    assert_rgb(got, (0.1, 0.16, 0.18))


@pytest.mark.parametrize("n", [UP, (0.0, 0.0, -1.0)])
def test_light_ambient_ignores_the_normal(n):
    # c = a_m * a_i = (0.5, 0.5, 1) * (0.3, 0.2, 0.1), facing the light or not.
    m = only(ambient=(0.5, 0.5, 1.0, 1.0))
    li = dl.Light(ambient=(0.3, 0.2, 0.1, 1.0))
    assert_rgb(shade1(m, [li], n=n), (0.15, 0.1, 0.1))


def test_diffuse_directional():
    # L = normalize(0, 3, 4) = (0, .6, .8), n = (0, 0, 1): n.L = 0.8;
    # c = 0.8 * d_m * d_i = 0.8 * (0.5, 1, 0.25) * (1, 0.5, 1) = (0.4, 0.4, 0.2).
    m = only(diffuse=(0.5, 1.0, 0.25, 1.0))
    li = dl.Light.directional((0.0, 3.0, 4.0), diffuse=(1.0, 0.5, 1.0, 1.0))
    assert_rgb(shade1(m, [li]), (0.4, 0.4, 0.2))


def test_diffuse_point_light_direction_from_the_point():
    # Light at (1, 0, 0) + (0, 3, 4), point at (1, 0, 0): L = (0, .6, .8) again; GL's default
    # attenuation (1, 0, 0) leaves it at n.L * d_m * d_i = 0.8 * 0.5.
    m = only(diffuse=(0.5, 0.5, 0.5, 1.0))
    li = dl.Light.point((1.0, 3.0, 4.0), diffuse=WHITE)
    assert_rgb(shade1(m, [li], v=(1.0, 0.0, 0.0)), (0.4,) * 3)
    # A normal is normalised first (GL_NORMALIZE): n = (0, 0, 7) is (0, 0, 1).
    assert_rgb(shade1(m, [li], v=(1.0, 0.0, 0.0), n=(0.0, 0.0, 7.0)), (0.4,) * 3)


def test_blinn_phong_known_half_vector():
    # L = (0, .6, .8), E = (0, 0, 1) (infinite viewer): H = normalize(0, .6, 1.8),
    # n.H = 1.8 / sqrt(3.6), (n.H)^2 = 3.24 / 3.6 = 0.9. Shininess 2: c = 0.9 * s_m * s_i.
    m = only(specular=(0.5, 1.0, 1.0, 1.0), shininess=2.0)
    li = dl.Light.directional((0.0, 3.0, 4.0), specular=(1.0, 1.0, 0.5, 1.0))
    assert_rgb(shade1(m, [li]), (0.45, 0.9, 0.45))


def test_phong_known_reflection_vector():
    # R = 2 (n.L) n - L = (0, -.6, .8); R.E = 0.8; shininess 3: 0.8^3 = 0.512.
    m = only(specular=WHITE, shininess=3.0)
    li = dl.Light.directional((0.0, 3.0, 4.0), specular=WHITE)
    got = shade1(m, [li], dl.LightModel(ambient=BLACK, specular="phong"))
    assert_rgb(got, (0.512,) * 3)


def test_specular_gated_by_n_dot_l():
    # L = (0, .6, -.8): n.L = -0.8 < 0, so f_i = 0. Without the gate, H = normalize(0, .6, .2)
    # has n.H = 0.316 > 0 and shininess 1 would give 0.316.
    m = only(specular=WHITE, diffuse=WHITE, shininess=1.0)
    li = dl.Light.directional((0.0, 3.0, -4.0), specular=WHITE, diffuse=WHITE)
    assert_rgb(shade1(m, [li]), (0.0,) * 3)
    assert_rgb(shade1(m, [li], dl.LightModel(ambient=BLACK, specular="phong")), (0.0,) * 3)


@pytest.mark.parametrize("n, light", [(UP, (1.0, 0.0, 1.0)), ((1.0, 0.0, -2.0), (1.0, 0.0, 0.0))])
def test_shininess_zero_gives_full_specular_where_lit(n, light):
    # 0^0 = 1 and x^0 = 1: wherever n.L > 0 the term is s_m * s_i = 0.3, whether n.H > 0
    # (n = (0, 0, 1), L = (1, 0, 1)/sqrt2) or n.H < 0 (n = normalize(1, 0, -2), L = (1, 0, 0):
    # n.L = .447, n.E = -.894, so n.H ~ n.L + n.E < 0). Mesa gives 0.3 in both
    # (tests/mesa_reference.py).
    m = only(specular=(0.3, 0.3, 0.3, 1.0), shininess=0.0)
    li = dl.Light.directional(light, specular=WHITE)
    assert_rgb(shade1(m, [li], n=n), (0.3,) * 3)
    # Without the f_i gate the n.L = 0 case would be lit as well; it is not.
    assert_rgb(shade1(m, [dl.Light.directional((1.0, 0.0, 0.0), specular=WHITE)]), (0.0,) * 3)


def test_attenuation_scales_light_terms_only():
    # Point light 2 above the point: d = 2, att = 1 / (0.5 + 0.25 * 2 + 0.125 * 4) = 1 / 1.5.
    # Light terms: a_m a_i = 0.3, n.L d_m d_i = 0.6 (n.L = 1), specular (n.H = 1) 0.3;
    # total 1.2 * 2/3 = 0.8. Emission 0.05 and global ambient a_m a_global = 0.3 * 0.25 = 0.075
    # are NOT attenuated: c = 0.05 + 0.075 + 0.8 = 0.925.
    m = dl.Material(ambient=(0.3,) * 3 + (1.0,), diffuse=(0.6,) * 3 + (1.0,),
                    specular=(0.3,) * 3 + (1.0,), emission=(0.05,) * 3 + (1.0,), shininess=5.0)
    lm = dl.LightModel(ambient=(0.25,) * 3 + (1.0,))
    kw = dict(ambient=WHITE, diffuse=WHITE, specular=WHITE)
    li = dl.Light.point((0.0, 0.0, 2.0), constant_attenuation=0.5, linear_attenuation=0.25,
                        quadratic_attenuation=0.125, **kw)
    assert_rgb(shade1(m, [li], lm), (0.925,) * 3)
    # The same with GL's default attenuation (1, 0, 0): 0.125 + 1.2 = 1.325, clamped to 1.
    assert_rgb(shade1(m, [dl.Light.point((0.0, 0.0, 2.0), **kw)], lm), (1.0,) * 3)
    # Directional lights are never attenuated, whatever the factors say.
    far = dl.Light.directional(UP, constant_attenuation=2.0, quadratic_attenuation=5.0, **kw)
    assert_rgb(shade1(m, [far], dl.LightModel(ambient=BLACK)), (1.0,) * 3)
    half = dl.Light.directional(UP, constant_attenuation=2.0, ambient=(0.5,) * 3 + (1.0,))
    assert_rgb(shade1(only(ambient=WHITE), [half]), (0.5,) * 3)


@pytest.mark.parametrize("angle, want", [
    (0.0, 0.5),  # on the axis: cos_a = 1, spot = 1
    (20.0, 0.5 * np.cos(np.radians(20.0)) ** 2),  # inside: spot = cos(20 deg)^2
    (40.0, 0.0),  # outside the 30 degree cone
])
def test_spot_cone_and_exponent(angle, want):
    # Spot at (0, 0, 2) pointing down (0, 0, -1), cutoff 30, exponent 2; only the light's
    # ambient 0.5 (times a_m = 1), so c = 0.5 * spot. The point sits at angle `angle` off the
    # axis: (2 tan(angle), 0, 0).
    li = dl.Light.spot((0.0, 0.0, 2.0), (0.0, 0.0, -1.0), 30.0, 2.0, ambient=(0.5,) * 3 + (1,))
    v = (2 * np.tan(np.radians(angle)), 0.0, 0.0)
    assert_rgb(shade1(only(ambient=WHITE), [li], v=v), (want,) * 3, atol=1e-12)


def test_spot_exponent_zero_is_a_flat_cone():
    # exponent 0: spot = cos_a^0 = 1 everywhere inside the cone.
    li = dl.Light.spot((0.0, 0.0, 2.0), (0.0, 0.0, -1.0), 30.0, 0.0, ambient=(0.5,) * 3 + (1,))
    v = (2 * np.tan(np.radians(25.0)), 0.0, 0.0)
    assert_rgb(shade1(only(ambient=WHITE), [li], v=v), (0.5,) * 3)


def test_spot_on_a_directional_light():
    # GL applies the cone to directional lights too (spec 2.14.1 has no w condition; Mesa
    # agrees): L = (0, 0, 1) for every point, D = (0, 0, -1) gives cos_a = 1 (lit); D 15 deg off
    # with cutoff 10 is outside (0); 5 deg off with exponent 4: cos(5)^4.
    def lit(direction, cutoff, exponent=0.0):
        li = dl.Light(position=(0.0, 0.0, 1.0, 0.0), spot_direction=direction,
                      spot_cutoff=cutoff, spot_exponent=exponent, diffuse=(0.5,) * 3 + (1,))
        return shade1(only(diffuse=WHITE), [li])[0]

    def off(deg):
        return (np.sin(np.radians(deg)), 0.0, -np.cos(np.radians(deg)))

    np.testing.assert_allclose(lit((0.0, 0.0, -1.0), 10.0), 0.5, atol=1e-12)
    np.testing.assert_allclose(lit(off(15.0), 10.0), 0.0, atol=1e-12)
    np.testing.assert_allclose(lit(off(5.0), 10.0, 4.0), 0.5 * np.cos(np.radians(5)) ** 4,
                               rtol=1e-12)
    np.testing.assert_allclose(lit((0.0, 0.0, 1.0), 10.0), 0.0, atol=1e-12)


def test_cutoff_180_is_no_cone():
    # Cutoff 180 is the special value "omnidirectional": a spot direction pointing away and a
    # large exponent change nothing.
    li = dl.Light(position=(0.0, 0.0, 2.0, 1.0), spot_direction=(0.0, 0.0, 1.0),
                  spot_exponent=100.0, spot_cutoff=180.0, ambient=(0.5,) * 3 + (1,))
    assert_rgb(shade1(only(ambient=WHITE), [li]), (0.5,) * 3)


def test_local_viewer():
    # Point (2, 0, -2), n = (0, 0, 1), L = (0, 0, 1), shininess 4.
    # Off: E = (0, 0, 1), H = (0, 0, 1), n.H = 1 -> 1.
    # On: E = normalize(-V) = (-1, 0, 1)/sqrt2, 45 deg from L; H bisects them, so
    # n.H = cos(22.5 deg) -> cos(22.5 deg)^4.
    m = only(specular=WHITE, shininess=4.0)
    li = dl.Light.directional(UP, specular=WHITE)
    v = (2.0, 0.0, -2.0)
    assert_rgb(shade1(m, [li], v=v), (1.0,) * 3)
    got = shade1(m, [li], dl.LightModel(ambient=BLACK, local_viewer=True), v=v)
    assert_rgb(got, (np.cos(np.radians(22.5)) ** 4,) * 3)


def test_clamping_to_unit_interval():
    # Emission 2 -> 1; a negative light colour (GL accepts any colour) pulls below 0 -> 0;
    # channels clamp independently.
    m = only(emission=(2.0, 0.5, 0.0, 1.0), diffuse=WHITE)
    li = dl.Light.directional(UP, diffuse=(0.0, 0.0, -3.0, 1.0))
    assert_rgb(shade1(m, [li]), (1.0, 0.5, 0.0))


def test_alpha_is_the_diffuse_alpha():
    # alpha = d_m.alpha = 0.25, whatever the other alphas, the lights and the clamp do.
    m = dl.Material(ambient=(0.2, 0.2, 0.2, 0.5), diffuse=(0.8, 0.8, 0.8, 0.25),
                    emission=(3.0, 0.0, 0.0, 0.9))
    li = dl.Light.light0(ambient=(1, 1, 1, 0.1))
    got = shade1(m, [li], dl.LightModel())
    assert got[3] == 0.25 and got[0] == 1.0


def test_two_sided_lighting_uses_back_material_and_flipped_normal():
    # Light from +z, normal (0, 0, -1) (facing away). Two-sided, back-facing: lit with the back
    # material and n = (0, 0, 1): n.L = 1 -> back diffuse 0.3. Front-facing: front material and
    # n as given: n.L = -1 -> only ambient 0.1 * 1.
    front = only(diffuse=(0.9, 0.9, 0.9, 1.0), ambient=(0.1,) * 3 + (1.0,))
    back = only(diffuse=(0.3, 0.3, 0.3, 0.5), ambient=(0.2,) * 3 + (1.0,))
    li = dl.Light.directional(UP, diffuse=WHITE, ambient=WHITE)
    lm = dl.LightModel(ambient=BLACK, two_side=True)
    n = (0.0, 0.0, -1.0)
    pts = jnp.zeros((2, 3))
    normals = jnp.asarray([n, n])
    out = dl.shade_points(pts, normals, front, [li], lm, back_material=back,
                          front_facing=jnp.asarray([False, True]))
    assert_rgb(np.asarray(out[0]), (0.2 + 0.3,) * 3, alpha=0.5)
    assert_rgb(np.asarray(out[1]), (0.1,) * 3, alpha=1.0)
    # Without two-sided lighting: front material and n as given for both.
    out = dl.shade_points(pts, normals, front, [li], NO_AMBIENT, back_material=back,
                          front_facing=jnp.asarray([False, True]))
    np.testing.assert_allclose(out[:, :3], 0.1, atol=1e-12)


def test_twenty_lights_sum():
    # Any number of lights (GL caps at 8): the unclamped sum over 20 lights is the sum of the
    # single-light contributions. Diffuse only, small colours so nothing clamps.
    rng = np.random.default_rng(20)
    m = only(diffuse=(0.5, 0.6, 0.7, 1.0))
    lights = [dl.Light.directional(rng.normal(size=3) + [0, 0, 2],
                                   diffuse=(*rng.uniform(0, 0.08, 3), 1.0)) for _ in range(20)]
    v, n = (0.1, 0.2, -0.5), (0.2, 0.1, 1.0)
    total = shade1(m, lights, v=v, n=n)
    parts = sum(shade1(m, [li], v=v, n=n)[:3] for li in lights)
    np.testing.assert_allclose(total[:3], parts, rtol=1e-12)
    # ... and equals the formula: sum_i max(n.L_i, 0) d_m d_i.
    nn = np.asarray(n) / np.linalg.norm(n)
    want = sum(max(nn @ (np.asarray(li.position[:3]) / np.linalg.norm(li.position[:3])), 0)
               * np.asarray(li.diffuse[:3]) for li in lights) * np.array([0.5, 0.6, 0.7])
    np.testing.assert_allclose(total[:3], want, rtol=1e-12)
    assert 0.2 < total[:3].min() and total[:3].max() < 1.0


# --- as a JAX function --------------------------------------------------------------------

RNG = np.random.default_rng(1)
SCENE_M = dl.Material(specular=(0.3, 0.3, 0.3, 1.0), shininess=10.0,
                      diffuse=(0.5, 0.4, 0.3, 1.0))
# (small on purpose: each new shape or dtype compiles the program again)
SCENE_L = [dl.Light.point((1.0, 1.0, 3.0), diffuse=WHITE, specular=WHITE,
                          linear_attenuation=0.2)]


def scene_points(shape, dtype=np.float64):
    p = RNG.uniform(-1, 1, shape + (3,)).astype(dtype)
    n = RNG.normal(size=shape + (3,)).astype(dtype)
    n[..., 2] = np.abs(n[..., 2])
    return p, n


def test_batching_over_leading_axes():
    p, n = scene_points((2, 3, 5))
    out = dl.shade_points(p, n, SCENE_M, SCENE_L)
    assert out.shape == (2, 3, 5, 4)
    flat = dl.shade_points(p.reshape(-1, 3), n.reshape(-1, 3), SCENE_M, SCENE_L)
    np.testing.assert_allclose(out.reshape(-1, 4), flat, rtol=1e-14, atol=1e-15)
    # A batched material broadcasts against the points: (2, 1, 1, 4) colours, one per image.
    kd = np.array([[0.2, 0.2, 0.2, 1.0], [0.6, 0.5, 0.4, 0.5]]).reshape(2, 1, 1, 4)
    mb = dl.Material(diffuse=kd, specular=SCENE_M.specular, shininess=SCENE_M.shininess)
    outb = dl.shade_points(p, n, mb, SCENE_L)
    for i in range(2):
        mi = dl.Material(diffuse=kd[i, 0, 0], specular=SCENE_M.specular, shininess=10.0)
        np.testing.assert_allclose(outb[i], dl.shade_points(p[i], n[i], mi, SCENE_L),
                                   rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_dtype_in_is_dtype_out(dtype):
    # float32 positions/normals give float32 output (the parameters are cast), float64 stays.
    p, n = scene_points((7,), dtype)
    out = dl.shade_points(p, n, SCENE_M, SCENE_L)
    assert out.dtype == dtype
    ref = dl.shade_points(p.astype(np.float64), n.astype(np.float64), SCENE_M, SCENE_L)
    np.testing.assert_allclose(out, ref, atol=1e-5 if dtype == np.float32 else 1e-15)


def test_vmap_jit_grad_jacfwd():
    p, n = scene_points((6,))
    direct = dl.shade_points(p, n, SCENE_M, SCENE_L)
    vm = jax.vmap(lambda pi, ni: dl.shade_points(pi, ni, SCENE_M, SCENE_L))(p, n)
    np.testing.assert_allclose(vm, direct, rtol=1e-13, atol=1e-15)
    jt = jax.jit(lambda pi, ni: dl.shade_points(pi, ni, SCENE_M, SCENE_L))(p, n)
    np.testing.assert_allclose(jt, direct, rtol=1e-13, atol=1e-15)

    # Closed form: a diffuse-only directional light, c_r = e + max(n.L, 0) k_d,r l_d,r, so
    # d c_r / d k_d,r = max(n.L, 0) l_d,r = 0.8 * 0.5 at n = (0, 0, 1), L = (0, .6, .8).
    li = [dl.Light.directional((0.0, 3.0, 4.0), diffuse=(0.5, 0.5, 0.5, 1.0))]

    def red(kd):
        return dl.shade_points(jnp.zeros((1, 3)), jnp.asarray([UP]), only(diffuse=kd), li)[0, 0]

    kd = jnp.array([0.4, 0.4, 0.4, 1.0])
    np.testing.assert_allclose(jax.grad(red)(kd), [0.4, 0, 0, 0], atol=1e-15)
    np.testing.assert_allclose(jax.jacfwd(red)(kd), [0.4, 0, 0, 0], atol=1e-15)
    # (every parameter's gradient is checked against finite differences in test_gradients.py)


def test_no_retrace_on_new_numbers_retrace_on_new_structure():
    p, n = scene_points((5,))
    m = dl.Material(diffuse=(0.1, 0.2, 0.3, 1.0), specular=(0.2, 0.2, 0.2, 1.0), shininess=3.0)
    lights = [dl.Light.point((0.0, 1.0, 2.0), diffuse=(0.4, 0.4, 0.4, 1.0),
                             specular=(0.3, 0.3, 0.3, 1.0), quadratic_attenuation=0.3)] * 3
    dl.shade_points(p, n, m, lights)
    before = dl.trace_count("shade_points")
    for k in range(3):  # new numbers, same structure: no new trace
        m2 = dl.Material(diffuse=(0.3, 0.1 * k, 0.3, 1.0), specular=(0.5, 0.2, 0.2, 1.0),
                         shininess=20.0 + k)
        l2 = [dl.Light.point((k, 1.0, 2.0), diffuse=(0.1, 0.4, 0.4, 1.0),
                             specular=(0.3, 0.3, 0.3, 1.0), quadratic_attenuation=0.1 + k)] * 3
        dl.shade_points(p + k, n, m2, l2)
    assert dl.trace_count("shade_points") == before
    # New structure: one more light; a black specular (the term disappears): one trace each.
    dl.shade_points(p, n, m, lights + lights[:1])
    assert dl.trace_count("shade_points") == before + 1
    dl.shade_points(p, n, dl.Material(diffuse=(0.1, 0.2, 0.3, 1.0), shininess=3.0), lights)
    assert dl.trace_count("shade_points") == before + 2


def test_traced_structure_values_fall_back_to_the_general_form():
    # Inside a user's jit, w, the cutoff and the specular colour are tracers: shade_effects
    # keeps every effect on, and the values equal the concrete (specialised) call.
    p, n = scene_points((8,))
    seen = []

    def scene(w, cut, ks):
        m = dl.Material(diffuse=(0.5, 0.5, 0.5, 1.0), specular=ks, shininess=8.0)
        li = dl.Light(position=jnp.concatenate([jnp.array([0.5, 1.0, 2.0]), w[None]]),
                      spot_direction=(0.0, -0.3, -1.0), spot_cutoff=cut, spot_exponent=3.0,
                      diffuse=WHITE, specular=WHITE, linear_attenuation=0.3)
        return m, [li]

    def traced(w, cut, ks):
        m, lights = scene(w, cut, ks)
        seen.append(dl.shade_effects(m, lights, dl.LightModel()))
        return dl.shade_points(p, n, m, lights)

    f = jax.jit(traced)
    for w, cut, ks in [(1.0, 40.0, (0.4, 0.4, 0.4, 1.0)), (0.0, 180.0, BLACK),
                       (0.5, 180.0, (0.2, 0.0, 0.0, 1.0)), (0.0, 60.0, (0.1, 0.2, 0.3, 1.0))]:
        args = (jnp.asarray(w), jnp.asarray(cut), jnp.asarray(ks))
        got = f(*args)
        want = dl.shade_points(p, n, *scene(*args))
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14)
    le = seen[0].lights[0]
    assert (le.kind, le.spot, le.attenuation, le.specular) == ("general", True, True, True)
    assert len(seen) == 1  # one trace of the user's function for all four states
    # ... and the concrete calls really were specialised differently.
    assert dl.shade_effects(*scene(jnp.asarray(0.0), jnp.asarray(180.0), jnp.asarray(BLACK)),
                            dl.LightModel()).lights[0].kind == "directional"


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_zero_attenuation_on_the_terms_path_saturates_without_nan(dtype):
    """GL's k_c = k_l = k_q = 0 (an infinitely bright light): the terms path's gain (1/tiny
    times the light's specular 4) overflowed to inf, and inf * 0 (no highlight where n.H < 0)
    made the colour NaN where shade_points gives 1 (and Mesa)."""
    from difflight._terms import apply_material, light_terms_at
    P = jnp.zeros((2, 3), dtype)
    N = jnp.asarray([[0.0, 0.0, 1.0], [0.6, 0.0, -0.8]], dtype)    # second: n.L > 0, n.H < 0
    m = dl.Material(ambient=BLACK, diffuse=(0.5, 0.5, 0.5, 1.0), specular=(0.5, 0.5, 0.5, 1.0),
                    shininess=128.0)
    li = dl.Light(position=(1.0, 0.0, 0.05, 1.0), diffuse=(4, 4, 4, 1), specular=(4, 4, 4, 1),
                  constant_attenuation=0.0)
    eff = dl.shade_effects(m, [li], NO_AMBIENT)
    want = np.asarray(dl.shade_points(P, N, m, [li], NO_AMBIENT))
    np.testing.assert_array_equal(want, 1.0)

    def terms_path(m):
        return apply_material(eff, light_terms_at(eff, P, N, [li], NO_AMBIENT), m)
    np.testing.assert_array_equal(np.asarray(terms_path(m)), want)
    g = jax.grad(lambda d: jnp.sum(terms_path(dl.Material(
        ambient=BLACK, diffuse=d, specular=(0.5, 0.5, 0.5, 1.0), shininess=128.0))))(
        jnp.asarray([0.5, 0.5, 0.5, 1.0], dtype))
    assert np.all(np.isfinite(np.asarray(g)))


def test_the_lit_alpha_is_clamped_like_every_channel():
    """GL clamps the lit colour's alpha (the material diffuse's) to [0, 1] as Mesa does."""
    from difflight._terms import apply_material, light_terms_at
    for a, want in ((-0.4, 0.0), (1.6, 1.0), (0.3, 0.3)):
        m = dl.Material(diffuse=(0.5, 0.5, 0.5, a))
        li = [dl.Light.light0()]
        got = shade1(m, li)
        np.testing.assert_allclose(got[3], want, atol=1e-7)
        eff = dl.shade_effects(m, li, NO_AMBIENT)
        t = light_terms_at(eff, jnp.zeros((1, 3)), jnp.asarray([UP]), li, NO_AMBIENT)
        np.testing.assert_allclose(np.asarray(apply_material(eff, t, m))[0, 3], want, atol=1e-7)


def test_light_constructors_name_their_three_components():
    for make in (dl.Light.point, dl.Light.directional,
                 lambda p: dl.Light.spot(p, (0.0, 0.0, -1.0), 30.0)):
        with pytest.raises(ValueError, match="must have 3 components"):
            make((1.0, 2.0, 3.0, 1.0))


def test_a_cutoff_of_90_has_the_soft_edges_derivative():
    """cos(cutoff) was a constant 0 at exactly 90 (the top of a fitted cutoff's range), so its
    derivative was 0 there and a cutoff fit started at 90 never moved."""
    import equinox as eqx
    pos = jnp.asarray([[0.0, 0.0, -1.0], [0.3, 0.0, -1.0]])
    nrm = jnp.asarray([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    m = dl.Material(diffuse=(0.8, 0.8, 0.8, 1.0))

    def colour(cut):
        li = eqx.tree_at(lambda li: li.spot_cutoff,
                         dl.Light.spot((0.0, 0.0, -0.5), (1.0, 0.0, 0.0), 45.0,
                                       diffuse=WHITE), cut)
        eff = dl.shade_effects([m], [li], dl.LightModel(), spot_softness=0.05)
        return dl.shade(eff, pos, nrm, m, [li], dl.LightModel())[..., 0].sum()
    c = jnp.asarray(90.0)
    g = float(jax.grad(colour)(c))
    fd = float((colour(c) - colour(c - 1e-5)) / 1e-5)         # from below: the range's inside
    assert g > 0.05 and abs(g - fd) < 1e-4 * abs(fd) + 1e-7
    np.testing.assert_allclose(g, float(jax.grad(colour)(jnp.asarray(90.0 - 1e-7))), rtol=1e-5)
