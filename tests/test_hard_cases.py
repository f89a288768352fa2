"""Hard cases: values and gradients stay finite, and are right where the equation is smooth.

Each case moves one scalar `t` through the difficult configuration and states, beside it, the
right value at `t = 0` and why. Where the equation has a kink or a jump at `t = 0`, the
gradient we return is the one-sided derivative of the side named in the case (checked with a
one-sided finite difference), and the other side is shown to differ, so the choice is explicit.

Notation: E = (0, 0, 1) (infinite viewer), lights directional unless said otherwise, no
global ambient, and the material reflects only the term under test.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import difflight as dl

BLACK = (0.0, 0.0, 0.0, 1.0)
WHITE = (1.0, 1.0, 1.0, 1.0)
NO_AMBIENT = dl.LightModel(ambient=BLACK)
H = 1e-7  # one-sided finite-difference step (float64)


def only(**colours):
    base = dict(ambient=BLACK, diffuse=BLACK, specular=BLACK, emission=BLACK)
    base.update(colours)
    return dl.Material(**base)


@dataclasses.dataclass
class Case:
    """`f(t, *args) -> RGB` at one point; the value at t = 0 and the derivative we return.

    `f` is a module-level function shared by the cases of one family (so their compiled
    programs are shared too); `args` are its numbers for this case.
    `side`: which finite difference the derivative must equal: "central" (smooth at 0),
    "minus" / "plus" (one-sided from t < 0 / t > 0), or None (a jump: only finite).
    `other`: for a one-sided case, the derivative from the other side (to show it differs);
    None when it is infinite.
    """

    f: object
    args: tuple
    value: object
    grad: object
    side: str | None
    other: object = None


def shade(material, lights, v=(0.0, 0.0, 0.0), n=(0.0, 0.0, 1.0), lm=NO_AMBIENT):
    return dl.shade_points(jnp.asarray(v)[None], jnp.asarray(n)[None], material, lights,
                           lm)[0, :3]


def vec(*xs):
    return jnp.stack([jnp.asarray(x, jnp.float64) for x in xs])


# --- the families of cases ---------------------------------------------------------------------

LIGHT = dict(specular=WHITE, diffuse=(0.5, 0.5, 0.5, 1.0))


def grazing(t, offset):
    """n = (0, 0, 1), L = normalize(1, 0, offset + t): n.L = (offset + t) / sqrt(1 + ...)."""
    m = only(shininess=10.0, specular=WHITE, diffuse=WHITE)
    return shade(m, [dl.Light.directional(vec(1.0, 0.0, offset + t), **LIGHT)])


def n_dot_l_zero():
    """n.L exactly 0 (offset 0): the light grazes the surface. Diffuse max(n.L, 0) = 0 and
    f_i = 0 (no highlight): the colour is 0 (Mesa: 0). max(., 0) has a kink: we return the
    unlit side's (t < 0) derivative, 0; from the lit side the diffuse derivative is
    d_m d_i = 0.5, and the highlight jumps on (n.H = cos 45 deg, 0.707^10 = 0.031)."""
    return Case(grazing, (0.0,), np.zeros(3), np.zeros(3), "minus", other=None)


def n_dot_l_plus_1e7():
    """n.L = +1e-7: lit, 1e-7 from the kink, so smooth: diffuse 0.5 n.L plus the highlight
    (n.H)^10 with n.H = (1 + n.L) / |L + E|, both with their ordinary derivatives (central
    differences with a step of 1e-9 stay on the lit side)."""
    t = 1e-7
    r = np.sqrt(1 + t * t)
    nl = t / r
    nh = (1 + nl) / np.sqrt((1 / r) ** 2 + (1 + nl) ** 2)
    return Case(grazing, (1e-7,), np.full(3, 0.5 * nl + nh**10), None, "central")


def n_dot_l_minus_1e7():
    """n.L = -1e-7: just below the horizon. Unlit: 0, and locally constant, so the
    derivative is 0 from both sides."""
    return Case(grazing, (-1e-7,), np.zeros(3), np.zeros(3), "central")


def perpendicular_half_vector(t, shininess):
    """n = (1, 0, -1)/sqrt2, L = normalize(1, 0, t), E = (0, 0, 1): at t = 0, H = (1, 0, 1)/sqrt2
    is perpendicular to n while n.L = 1/sqrt2 > 0. For t > 0, n.H < 0; for t < 0, n.H ~ -t/2."""
    m = only(specular=WHITE, shininess=shininess)
    return shade(m, [dl.Light.directional(vec(1.0, 0.0, t), specular=WHITE)],
                 n=(1.0, 0.0, -1.0))


def n_dot_h_zero(shininess):
    """n.H = 0 exactly, with n.L > 0 (lit).
    - shininess 0: 0^0 = 1 (and x^0 = 1 on both sides): the full s_m s_i = 1, smooth, 0.
    - shininess 0.5, 1: 0^s = 0; a kink: we return the clamped side's (t > 0) derivative 0;
      the lit side's is infinite (s = 0.5) or d(n.H)/dt = -1/2 (s = 1).
    - shininess 128: 0, and smooth (x^128 is flat at 0): derivative 0.
    Mesa gives the same values (1, 0, 0, 0).
    """
    value = np.full(3, 1.0 if shininess == 0 else 0.0)
    if shininess in (0.0, 128.0):
        return Case(perpendicular_half_vector, (shininess,), value, np.zeros(3), "central")
    return Case(perpendicular_half_vector, (shininess,), value, np.zeros(3), "plus",
                other=None if shininess < 1 else np.full(3, -0.5))


def opposite_light(t, shininess):
    """Light from (0, 0, -1) tilted by t, L = normalize(t, 0, -1); n = (0, 0, -1) = -E."""
    m = only(specular=(0.3, 0.3, 0.3, 1.0), diffuse=WHITE, shininess=shininess)
    return shade(m, [dl.Light.directional(vec(t, 0.0, -1.0), **LIGHT)], n=(0.0, 0.0, -1.0))


def zero_half_vector(shininess):
    """L = -E, so L + E = 0 and H is undefined. n.L = 1: lit, diffuse 0.5. We take
    H = normalize(0) = 0, so n.H = 0 and the highlight is 0.3 * 0^s: 0.3 for shininess 0, else 0
    (Mesa gives the same). That is also the limit: for t != 0, H ~ (sign t, 0, |t|/2) and
    n.H ~ -|t|/2 < 0 is clamped. So the colour is smooth in t with derivative 0 (the diffuse
    n.L = 1/sqrt(1 + t^2) is flat at 0 too)."""
    return Case(opposite_light, (shininess,), np.full(3, 0.5 + (0.3 if shininess == 0 else 0.0)),
                np.zeros(3), "central")


def scaled_normal(t):
    """Normal t (0, 0, 1), light from +z with ambient 0.3."""
    m = only(ambient=WHITE, shininess=5.0, specular=WHITE, diffuse=WHITE)
    li = dl.Light.directional((0.0, 0.0, 1.0), ambient=(0.3, 0.3, 0.3, 1.0), **LIGHT)
    return shade(m, [li], n=vec(0.0, 0.0, t))


def zero_normal():
    """A zero-length normal (t = 0): normalize(0) = 0 (GL leaves a zero normal unchanged; Mesa
    gives the same), so n.L = 0: no diffuse, no highlight; the light's ambient a_m a_i = 0.3
    remains. It is a jump (any t > 0 is fully lit, n.L = 1, +0.5 diffuse); the derivative is
    finite (0)."""
    return Case(scaled_normal, (), np.full(3, 0.3), np.zeros(3), None)


def light_moving_through_point(t, kc, kl, kq):
    """A point light at (t, 0, 0), the shaded point at the origin, n = (0, 0, 1)."""
    m = only(ambient=WHITE, shininess=5.0, specular=WHITE, diffuse=WHITE)
    li = dl.Light.point(vec(t, 0.0, 0.0), ambient=(0.5, 0.5, 0.5, 1.0),
                        constant_attenuation=kc, linear_attenuation=kl,
                        quadratic_attenuation=kq, **LIGHT)
    return shade(m, [li])


def light_at_point():
    """The light exactly at the shaded point (t = 0), attenuation (2, 0, 1): d = 0 and
    L = normalize(0) = 0: no diffuse or highlight; attenuation 1 / (k_c + k_q d^2) = 1/2, so
    the colour is a_m a_i / 2 = 0.25, also the limit of the ambient term as the light comes
    (Mesa: 0.24999988 at d = 1e-3; at d = 0 exactly its 1/sqrt(0) = inf saturates to 1, see
    test_mesa_parity.py). The ambient part is smooth in t (d^2 = t^2), derivative 0; the diffuse
    part jumps (the direction to the light is undefined at the point), so the derivative is
    only required to be finite."""
    return Case(light_moving_through_point, (2.0, 0.0, 1.0), np.full(3, 0.25), np.zeros(3), None)


def light_at_point_infinite():
    """The same with k_c = 0, k_l = 1: attenuation 1 / (k_l d) = 1/0 at the point. GL's light
    is infinitely bright there and the clamp makes the colour 1 (Mesa: 1); we keep that limit
    (finite, clamped) instead of a NaN."""
    return Case(light_moving_through_point, (0.0, 1.0, 0.0), np.ones(3), np.zeros(3), None)


def level_with_spot(t, exponent):
    """Spot at (0, 0, 0) pointing down (0, 0, -1), cutoff 90, ambient 0.5; the point (1, 0, t),
    so cos_a = -L.D = -t/sqrt(1 + t^2): t = 0 is exactly on the cone."""
    li = dl.Light.spot((0.0, 0.0, 0.0), (0.0, 0.0, -1.0), 90.0, exponent,
                       ambient=(0.5, 0.5, 0.5, 1.0))
    return shade(only(ambient=WHITE), [li], v=vec(1.0, 0.0, t))


def cutoff_90_plane(exponent):
    """Cutoff 90 is a half-space. GL's cone includes its edge (cos_a >= cos 90 = 0): spot =
    cos_a^e = 0^e, so the colour is 0.5 for exponent 0 and 0 for exponent 2 (Mesa tests
    strictly, cos_a > cos(cutoff), and gives 0 in both: tests/mesa_reference.py).
    Exponent 0: a step at t = 0 (lit for t <= 0, dark above): we return the inside (t < 0)
    derivative, 0. Exponent 2: 0.5 cos_a^2 ~ 0.5 t^2 inside and 0 outside: smooth, 0."""
    if exponent == 0:
        return Case(level_with_spot, (0.0,), np.full(3, 0.5), np.zeros(3), "minus", other=None)
    return Case(level_with_spot, (exponent,), np.zeros(3), np.zeros(3), "central")


def on_narrow_spot_axis(t):
    """Spot at (0, 0, 2), cutoff 0, pointing at the point (t, 0, 0)."""
    li = dl.Light.spot((0.0, 0.0, 2.0), (0.0, 0.0, -1.0), 0.0, 1.0, ambient=(0.5, 0.5, 0.5, 1.0))
    return shade(only(ambient=WHITE), [li], v=vec(t, 0.0, 0.0))


def cutoff_0_axis():
    """Cutoff 0: only the spot's axis is lit. At t = 0 the point is on the axis: cos_a = 1 =
    cos 0 exactly, so it is inside (GL's >=) and the colour is the light's ambient 0.5 (Mesa,
    testing strictly, gives 0). Any t != 0 is outside: a jump; the derivative is finite (0)."""
    return Case(on_narrow_spot_axis, (), np.full(3, 0.5), np.zeros(3), None)


CASES = {
    "n.l=0": n_dot_l_zero,
    "n.l=+1e-7": n_dot_l_plus_1e7,
    "n.l=-1e-7": n_dot_l_minus_1e7,
    **{f"n.h=0,s={s:g}": (lambda s=s: n_dot_h_zero(s)) for s in (0.0, 0.5, 1.0, 128.0)},
    **{f"L=-E,s={s:g}": (lambda s=s: zero_half_vector(s)) for s in (0.0, 10.0)},
    "zero-normal": zero_normal,
    "light-at-point": light_at_point,
    "light-at-point,k_c=0": light_at_point_infinite,
    "cutoff-90,exp=0": lambda: cutoff_90_plane(0.0),
    "cutoff-90,exp=2": lambda: cutoff_90_plane(2.0),
    "cutoff-0": cutoff_0_axis,
}

_DERIVATIVES = {}


def derivatives(f):
    """One compiled program per family: the traced value, jacfwd and jacrev in t."""
    if f not in _DERIVATIVES:
        _DERIVATIVES[f] = jax.jit(lambda t, *a: (f(t, *a), jax.jacfwd(f)(t, *a),
                                                 jax.jacrev(f)(t, *a)))
    return _DERIVATIVES[f]


@pytest.mark.parametrize("name", list(CASES))
def test_hard_case(name):
    case = CASES[name]()
    args = tuple(jnp.asarray(a) for a in case.args)

    def f(t):
        return np.asarray(case.f(jnp.asarray(t), *args))

    value = f(0.0)
    assert np.all(np.isfinite(value))
    np.testing.assert_allclose(value, case.value, atol=1e-12, rtol=1e-12)
    # Under jit / jacfwd / jacrev the values are traced, so the general form runs: same value.
    traced, fwd, rev = derivatives(case.f)(jnp.asarray(0.0), *args)
    np.testing.assert_allclose(traced, value, atol=1e-12, rtol=1e-12)
    fwd, rev = np.asarray(fwd), np.asarray(rev)
    assert np.all(np.isfinite(fwd)) and np.all(np.isfinite(rev)), (fwd, rev)
    np.testing.assert_allclose(fwd, rev, atol=1e-12)
    if case.grad is not None:
        np.testing.assert_allclose(fwd, case.grad, atol=1e-12)
    plus = (f(H) - value) / H
    minus = (value - f(-H)) / H
    if case.side == "central":
        h = 1e-9
        fd = (f(h) - f(-h)) / (2 * h)
        np.testing.assert_allclose(fwd, fd, atol=1e-5, rtol=1e-5)
    elif case.side in ("minus", "plus"):
        same, other = (minus, plus) if case.side == "minus" else (plus, minus)
        np.testing.assert_allclose(fwd, same, atol=1e-5)
        # The other side really is different (a kink or a jump, not a smooth point).
        if case.other is None:
            assert np.max(np.abs(other - fwd)) > 1e-2
        else:
            np.testing.assert_allclose(other, case.other, rtol=1e-4, atol=1e-5)


def test_on_a_generic_cutoff_cone():
    """Spot at (0, 0, 1) pointing down, cutoff 60 deg, exponent 2, ambient 0.5; the point
    (x, 0, 0) is on the cone where cos_a = 1/sqrt(1 + x^2) = cos 60, x = tan 60 = sqrt 3.

    Bisection on x finds the last lit float x_in (the next float is outside). There, the
    colour is 0.5 cos_a^2 = 0.5 cos(60)^2 = 0.125 (GL's cone includes its edge), and the
    derivative is the inside one (x < x_in): d/dx 0.5 (1 + x^2)^-1 = -x / (1 + x^2)^2 =
    -sqrt3 / 16; from outside it is 0 after a jump of 0.125.
    """
    def f(x):
        li = dl.Light.spot((0.0, 0.0, 1.0), (0.0, 0.0, -1.0), 60.0, 2.0,
                           ambient=(0.5, 0.5, 0.5, 1.0))
        return shade(only(ambient=WHITE), [li], v=vec(x, 0.0, 0.0))[0]

    lo, hi = 1.7, 1.8
    assert f(lo) > 0 and f(hi) == 0
    while np.nextafter(lo, hi) < hi:
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        lo, hi = (mid, hi) if f(mid) > 0 else (lo, mid)
    x_in = lo
    np.testing.assert_allclose(x_in, np.sqrt(3.0), rtol=1e-14)
    np.testing.assert_allclose(f(x_in), 0.125, rtol=1e-13)
    assert f(np.nextafter(x_in, 2.0)) == 0.0
    g = float(jax.grad(f)(jnp.asarray(x_in)))
    np.testing.assert_allclose(g, -np.sqrt(3.0) / 16, rtol=1e-10)
    inside = (f(x_in) - f(x_in - 1e-7)) / 1e-7
    np.testing.assert_allclose(g, inside, rtol=1e-5)
    # The cutoff's own gradient is 0: the cone's edge is a step (inside side: flat).
    def of_cutoff(c):
        li = dl.Light.spot((0.0, 0.0, 1.0), (0.0, 0.0, -1.0), c, 2.0, ambient=(0.5,) * 3 + (1,))
        return shade(only(ambient=WHITE), [li], v=vec(x_in, 0.0, 0.0))[0]
    assert float(jax.grad(of_cutoff)(jnp.asarray(60.0))) == 0.0


# --- float32 at extreme scales ----------------------------------------------------------------


def scaled_scene(scale, dtype):
    """A lit spot-and-point scene of size ~1 scaled by `scale`; attenuation rescaled (k_l / s,
    k_q / s^2) so the colours are the same at every scale."""
    s = scale
    m = dl.Material(ambient=(0.2, 0.1, 0.1, 1.0), diffuse=(0.5, 0.4, 0.3, 1.0),
                    specular=(0.4, 0.4, 0.4, 1.0), shininess=20.0)
    lights = [dl.Light.spot(np.array([0.5, 0.5, 1.0]) * s, (-0.4, -0.4, -1.0), 50.0, 2.0,
                            diffuse=(0.6, 0.6, 0.6, 1.0), specular=WHITE, ambient=(0.1,) * 3 + (1,),
                            linear_attenuation=0.2 / s, quadratic_attenuation=0.1 / s**2),
              dl.Light.point(np.array([-1.0, 0.5, 0.5]) * s, diffuse=(0.3, 0.3, 0.3, 1.0),
                             specular=(0.5, 0.5, 0.5, 1.0), quadratic_attenuation=0.3 / s**2)]
    rng = np.random.default_rng(4)
    p = rng.uniform(-0.5, 0.5, (32, 3)) + [0.0, 0.0, -1.0]
    n = rng.normal(size=(32, 3)) + [0.0, 0.0, 2.0]
    lm = dl.LightModel(local_viewer=True)
    return jnp.asarray(p * s, dtype), jnp.asarray(n, dtype), m, lights, lm


@jax.jit
def _grads(m, p, n, lights, lm):
    """d(sum RGBA) / d(material, positions): one program for every scale of a dtype."""
    return jax.grad(lambda mat, q: jnp.sum(dl.shade_points(q, n, mat, lights, lm)),
                    argnums=(0, 1))(m, p)


@pytest.mark.parametrize("scale", [1e6, 1e-6])
def test_float32_at_extreme_coordinates(scale):
    """Coordinates of 1e6 and 1e-6 in float32 (1e-6 squared is 1e-12, 1e6 squared 1e12 and
    the attenuation factors 1e-12 / 1e12: nothing over- or underflows thanks to the scaled
    norms). The right value is the result at scale 1 (the equation is scale-invariant with
    the attenuation rescaled): float32 must match float64 at scale 1 to ~1e-5, and its
    gradients w.r.t. the material and the positions (times the scale) must match float32's at
    scale 1."""
    p32, n32, m, lights, lm = scaled_scene(scale, jnp.float32)
    q32, _, _, lights1, _ = scaled_scene(1.0, jnp.float32)
    p64, n64, *_ = scaled_scene(1.0, jnp.float64)
    out32 = dl.shade_points(p32, n32, m, lights, lm)
    out64 = dl.shade_points(p64, n64, m, lights1, lm)
    assert out32.dtype == jnp.float32 and np.all(np.isfinite(out32))
    lit = np.asarray(out64[:, :3])
    assert np.mean((lit > 0.05) & (lit < 0.95)) > 0.5  # a lit, unclamped scene
    np.testing.assert_allclose(out32, out64, atol=2e-5)

    g_s = _grads(m, p32, n32, lights, lm)
    g_1 = _grads(m, q32, n32, lights1, lm)
    for a, b in zip(jax.tree_util.tree_leaves(g_s[0]), jax.tree_util.tree_leaves(g_1[0])):
        assert np.all(np.isfinite(a))
        np.testing.assert_allclose(a, b, rtol=2e-3, atol=2e-4)
    assert np.any(np.abs(np.asarray(g_1[0].diffuse)) > 0.1)
    # d/dp at scale s is (d/dp at scale 1) / s.
    gp = np.asarray(g_s[1], np.float64) * scale
    assert np.all(np.isfinite(gp))
    np.testing.assert_allclose(gp, g_1[1], rtol=2e-3, atol=2e-3)
    assert np.max(np.abs(np.asarray(g_1[1]))) > 0.05
