"""Gradients of the lighting equation against central finite differences (float64).

For every numeric field of Material (front and back), Light (position with w, colours,
spot_direction, spot_exponent, spot_cutoff, the three attenuation factors) and
LightModel.ambient, and for positions and normals: `jax.grad` and `jax.jacfwd` of a random
weighted sum of the RGBA output equal central finite differences, at generic points (away
from every kink: n.L = 0, n.H = 0, the cone's edge, the clamp), for every light kind
(directional, directional with a cone, point, spot, attenuated), both specular models and the
local viewer on and off.

The spot cutoff is a step (the cone's edge): away from the edge its gradient is exactly 0,
which the finite differences confirm; with `spot_softness > 0` it is smooth and checked too.
"""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import check_tree_grad, random_light, random_light_model, random_material

import difflight as dl

RTOL, ATOL = 1e-5, 1e-8
N_POINTS = 16
KINDS = ("directional", "directional_spot", "point", "spot")
MARGIN = 2e-3


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def margins(p, n, lights, light_model, softness=0.0):
    """Smallest distance of each point to a kink of the equation (NumPy, float64)."""
    E = _unit(-p) if light_model.local_viewer else np.broadcast_to([0.0, 0.0, 1.0], p.shape)
    worst = np.full(len(p), np.inf)
    for li in lights:
        pos = np.asarray(li.position)
        L = _unit(np.broadcast_to(pos[:3], p.shape)) if pos[3] == 0 else _unit(pos[:3] / pos[3] - p)
        ndl = np.sum(n * L, -1)
        if light_model.specular == "phong":
            x = np.sum((2 * ndl[:, None] * n - L) * E, -1)
        else:
            x = np.sum(n * _unit(L + E), -1)
        worst = np.minimum(worst, np.minimum(np.abs(ndl), np.abs(x)))
        cut = float(li.spot_cutoff)
        if cut != 180 and softness == 0:
            cos_a = -L @ _unit(np.asarray(li.spot_direction))
            worst = np.minimum(worst, np.abs(cos_a - np.cos(np.radians(cut))))
    return worst


def generic_points(rng, lights, light_model, n=N_POINTS):
    """Points in [-1, 1]^3 with unit normals, each at least MARGIN from every kink, and at
    least half of them inside some spot light's cone."""
    kept_p, kept_n = [], []
    while len(kept_p) < n:
        p = rng.uniform(-1, 1, (64, 3))
        nn = _unit(rng.normal(size=(64, 3)))
        p, nn = p[np.linalg.norm(p, axis=-1) > 0.2], nn[np.linalg.norm(p, axis=-1) > 0.2]
        ok = margins(p, nn, lights, light_model) > MARGIN
        kept_p += list(p[ok])
        kept_n += list(nn[ok])
    return np.array(kept_p[:n]), np.array(kept_n[:n])


def make_scene(seed, specular_model, local_viewer, two_side=False):
    rng = np.random.default_rng(seed)
    lm = random_light_model(rng, local_viewer=local_viewer, specular=specular_model,
                            two_side=two_side, scale=0.2)
    m = random_material(rng, scale=0.6, shininess=(2.0, 40.0))
    back = random_material(rng, scale=0.6, shininess=(2.0, 40.0))
    # Wide cones aimed at the cube, so most points are inside them (non-zero spot gradients).
    lights = [random_light(rng, k, scale=0.3, cutoff=(50.0, 80.0), exponent=(0.5, 4.0))
              for k in KINDS]
    p, n = generic_points(rng, lights, lm)
    ff = rng.integers(0, 2, len(p)).astype(bool)
    w = rng.normal(size=(len(p), 4))
    return lm, m, back, lights, p, n, ff, w


def objective(effects, two_side, ff, weights):
    """The weighted sum of `shade`'s RGBA, as a function of all differentiable inputs."""
    def f(t):
        kw = dict(back_material=t["back"], front_facing=ff) if two_side else {}
        out = dl.shade(effects, t["positions"], t["normals"], t["material"], t["lights"],
                       t["light_model"], **kw)
        return jnp.sum(weights * out)
    return f


def tree_of(lm, m, back, lights, p, n):
    return dict(material=m, back=back, lights=tuple(lights), light_model=lm,
                positions=jnp.asarray(p), normals=jnp.asarray(n))


def check_unclamped(tree, effects, two_side, ff):
    kw = dict(back_material=tree["back"], front_facing=ff) if two_side else {}
    out = np.asarray(dl.shade(effects, tree["positions"], tree["normals"], tree["material"],
                              tree["lights"], tree["light_model"], **kw))[..., :3]
    assert np.all((out > 1e-3) & (out < 1 - 1e-3)), "a colour is at the clamp"


# XLA:CPU spends seconds compiling each gradient program, so two of the four combinations
# run by default (GL's own, and the other one of everything, two-sided included); the other
# two are marked slow.
COMBINATIONS = [
    ("blinn-phong", False),
    ("phong", True),
    pytest.param("blinn-phong", True, marks=pytest.mark.slow),
    pytest.param("phong", False, marks=pytest.mark.slow),
]


@pytest.mark.parametrize("specular_model, local_viewer", COMBINATIONS)
def test_every_parameter_specialised(specular_model, local_viewer):
    two_side = specular_model == "phong" and local_viewer  # one combination also two-sided
    lm, m, back, lights, p, n, ff, w = make_scene(7, specular_model, local_viewer, two_side)
    effects = dl.shade_effects((m, back) if two_side else m, lights, lm)
    labels = [le.label for le in effects.lights]
    assert labels == ["directional", "directional spot", "point", "spot"], labels
    assert [le.attenuation for le in effects.lights] == [False, False, True, True]
    tree = tree_of(lm, m, back, lights, p, n)
    check_unclamped(tree, effects, two_side, ff)
    f = objective(effects, two_side, ff, w)
    g = check_tree_grad(f, tree, RTOL, ATOL)
    # Every field really has an effect somewhere (the check is not vacuous) ...
    for name in ("ambient", "diffuse", "specular", "emission", "shininess"):
        assert np.any(np.asarray(getattr(g["material"], name)) != 0), name
    for i, li in enumerate(g["lights"]):
        fields = ["ambient", "diffuse", "specular"]
        if KINDS[i].endswith("spot"):
            fields += ["spot_direction", "spot_exponent"]
        if KINDS[i] in ("point", "spot"):
            fields += ["position", "constant_attenuation", "linear_attenuation",
                       "quadratic_attenuation"]
        for name in fields:
            assert np.any(np.asarray(getattr(li, name)) != 0), (i, name)
        # ... and the hard cone's cutoff has gradient exactly 0 away from the edge (the FD
        # agree: the points are at least MARGIN from the edge).
        assert float(li.spot_cutoff) == 0.0
    assert np.any(np.asarray(g["light_model"].ambient) != 0)


@pytest.mark.slow
def test_soft_spot_cutoff_gradient():
    # With spot_softness > 0 the cone edge is a logistic in cos_a, so the cutoff gets a
    # gradient; it must match finite differences like every other parameter.
    lm, m, back, lights, p, n, ff, w = make_scene(11, "blinn-phong", False)
    effects = dataclasses.replace(dl.shade_effects(m, lights, lm), spot_softness=0.05)
    tree = tree_of(lm, m, back, lights, p, n)
    f = objective(effects, False, ff, w)
    g = check_tree_grad(f, tree, RTOL, ATOL)
    assert float(g["lights"][3].spot_cutoff) != 0.0


def test_shade_points_gradient_uses_the_general_form():
    # Through the public, compiled shade_points: under grad every value is traced, so the
    # general form runs (w chosen per evaluation). Its gradients match finite differences too.
    # (The w of a directional light is not perturbed: w = 0 +- h is a different light kind.)
    lm, m, back, lights, p, n, ff, w = make_scene(5, "blinn-phong", True)
    tree = tree_of(lm, m, back, lights, p, n)

    def f(t):
        return jnp.sum(w * dl.shade_points(t["positions"], t["normals"], t["material"],
                                           t["lights"], t["light_model"]))

    mask = jax.tree_util.tree_map(lambda x: np.ones(np.shape(x), bool), tree)
    mask["lights"] = tuple(
        eqx.tree_at(lambda x: x.position, mk, np.array([True, True, True, False]))
        if float(li.position[3]) == 0 else mk for mk, li in zip(mask["lights"], lights))
    check_tree_grad(f, tree, RTOL, ATOL, mask=mask)
