"""Parity with a real OpenGL: Mesa's fixed-function lighting (OSMesa, feedback mode) against
shade_points, within 1e-4 per channel, over many random states.

72 states: 12 structures (light kinds, 1 to 8 lights, attenuation, spot exponent and cutoff,
local viewer on and off, zero and non-zero specular) x 6 random draws each, 48 random points
with random unit normals in [-1, 1]^3 per state. Our side shades the 6 draws of a structure
in one batched call (parameters with a leading axis), so each structure compiles once.

Both sides get the same numbers: every input is rounded to float32 first (what glLightfv /
glMaterialfv receive). Points within 1e-5 of a discontinuity (n.L = 0, where f_i switches the
highlight; the cone's edge, where Mesa tests cos_a > cos(cutoff) and GL's text >=) are left
out of the comparison: there a float32 rounding decides the side. Shininess is drawn from
(0, 128]: exactly 0 under an attenuated or coned light is Mesa's one documented departure
(tests/mesa_reference.py: it raises n.L to the power n.L instead of using 0^0 = 1).

Also: the hard cases of test_hard_cases.py against Mesa, where they agree (n.L = 0, n.H = 0,
L = -E, zero normal, k_c = 0 at the light) and where Mesa departs from GL's text (exactly on a
spot cone; an attenuated light exactly at the vertex), with both values stated.
"""

import equinox as eqx
import numpy as np
import pytest
from helpers import (
    light_dict,
    light_model_dict,
    material_dict,
    random_light,
    random_light_model,
    random_material,
    round_to_float32,
    stack_trees,
)
from mesa_reference import available, mesa_vertex_colors, unavailable_reason

import difflight as dl

pytestmark = pytest.mark.mesa

TOL = 1e-4
DRAWS = 6
POINTS = 48
EDGE = 1e-5

# (light kinds, local viewer, material specular, positional lights' distance)
STRUCTURES = [
    (["directional"], False, True, 2.5),
    (["point"], True, True, 2.5),
    (["spot"], False, True, 2.5),
    (["directional_spot"], True, True, 2.5),
    (["point", "directional"], False, True, 1.6),
    (["spot", "spot", "point"], True, True, 2.5),
    (["directional", "directional_spot", "point", "spot"], False, True, 2.0),
    (["spot", "spot", "point", "point", "directional"], True, True, 3.0),
    (["point", "point", "point", "spot", "spot", "spot"], False, False, 2.5),
    (["directional_spot", "spot", "point", "directional", "spot", "point", "spot"], True, True,
     2.5),
    (["spot"] * 8, False, True, 2.0),
    (["directional", "directional_spot", "point", "spot"] * 2, True, True, 1.4),
]


@pytest.fixture(scope="module", autouse=True)
def _osmesa():
    # Never skip: without Mesa this comparison, the point of the test, cannot be made.
    assert available(), "the Mesa parity test needs OSMesa: " + unavailable_reason()


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def near_discontinuity(p, n, lights):
    """Points within EDGE of n.L = 0 or of a spot cone's edge, for any light (float64)."""
    bad = np.zeros(len(p), bool)
    for li in lights:
        pos = np.asarray(li.position)
        L = _unit(np.broadcast_to(pos[:3], p.shape)) if pos[3] == 0 else _unit(pos[:3] / pos[3] - p)
        bad |= np.abs(np.sum(_unit(n) * L, -1)) < EDGE
        cut = float(li.spot_cutoff)
        if cut != 180:
            cos_a = -L @ _unit(np.asarray(li.spot_direction))
            bad |= np.abs(cos_a - np.cos(np.radians(cut))) < EDGE
    return bad


def draw_state(rng, kinds, specular, distance):
    n = len(kinds)
    m = random_material(rng, scale=0.9, specular=specular, shininess=(0.0, 1.0))
    # Shininess over all of (0, 128], small values included: 128 u^2 for u uniform in (0, 1].
    m = eqx.tree_at(lambda x: x.shininess, m, np.float64(128 * max(rng.uniform(), 0.01) ** 2))
    lights = []
    for k in kinds:
        li = random_light(rng, k, scale=1.2 / np.sqrt(n), attenuation=bool(rng.integers(3)),
                          distance=distance, cutoff=(5.0, 85.0), exponent=(0.0, 40.0))
        if k.startswith("directional") and rng.integers(2):
            # Attenuation factors on a directional light: GL ignores them.
            li = eqx.tree_at(lambda x: (x.constant_attenuation, x.quadratic_attenuation), li,
                             (np.float64(2.0), np.float64(0.5)))
        lights.append(li)
    return m, lights


@pytest.mark.parametrize("index", range(len(STRUCTURES)))
def test_mesa_parity(index, record_property):
    kinds, local_viewer, specular, distance = STRUCTURES[index]
    rng = np.random.default_rng(1000 + index)
    lm = round_to_float32(random_light_model(rng, local_viewer=local_viewer, scale=0.3))
    states, pts, nrms = [], [], []
    for _ in range(DRAWS):
        m, lights = round_to_float32(draw_state(rng, kinds, specular, distance))
        states.append((m, lights))
        pts.append(np.asarray(rng.uniform(-0.95, 0.95, (POINTS, 3)), np.float32))
        nrms.append(np.asarray(_unit(rng.normal(size=(POINTS, 3))), np.float32))
    pts, nrms = np.stack(pts).astype(np.float64), np.stack(nrms).astype(np.float64)

    # Ours: the DRAWS states at once, parameters batched as (DRAWS, 1, ...).
    m_b = stack_trees([s[0] for s in states])
    lights_b = [stack_trees([s[1][i] for s in states]) for i in range(len(kinds))]
    ours = np.asarray(dl.shade_points(pts, nrms, m_b, lights_b, lm))
    assert ours.shape == (DRAWS, POINTS, 4)

    worst, compared, unclamped = 0.0, 0, 0
    for s, (m, lights) in enumerate(states):
        mesa = mesa_vertex_colors(pts[s], nrms[s], material_dict(m),
                                  [light_dict(li) for li in lights], light_model_dict(lm))
        keep = ~near_discontinuity(pts[s], nrms[s], lights)
        assert keep.mean() > 0.9
        diff = np.abs(ours[s][keep] - mesa[keep])
        worst = max(worst, float(diff.max()))
        compared += int(keep.sum())
        unclamped += int(np.sum((mesa[keep, :3] > 1e-3) & (mesa[keep, :3] < 1 - 1e-3)))
        assert diff.max() <= TOL, (
            f"state {s} of structure {index} ({kinds}, local_viewer={local_viewer}): "
            f"Mesa and shade_points differ by {diff.max():.2e} > {TOL:g}")
    # The comparison is not decided by the clamp: most channels are strictly inside (0, 1).
    assert unclamped > 0.5 * 3 * compared
    record_property("max_abs_diff", worst)
    print(f"\nstructure {index} {kinds}: {DRAWS} states, {compared} points, "
          f"max |Mesa - ours| = {worst:.2e}")


def test_spot_cone_applies_to_directional_lights_as_in_mesa():
    # The one choice the reference leaves to an implementation, checked head on: Mesa cones a
    # directional light (cos_a = -L . D with L = normalize(x, y, z)), and so do we.
    n = np.array([[0.0, 0.0, 1.0]])
    p = np.zeros((1, 3))
    m = dl.Material(ambient=(0, 0, 0, 1), diffuse=(1, 1, 1, 1))
    lm = dl.LightModel(ambient=(0, 0, 0, 1))
    for direction, cutoff, exponent in [((0.0, 0.0, 1.0), 10.0, 0.0),
                                        ((np.sin(0.087), 0.0, -np.cos(0.087)), 10.0, 4.0),
                                        ((np.sin(0.26), 0.0, -np.cos(0.26)), 10.0, 0.0)]:
        li = round_to_float32(dl.Light(position=(0, 0, 1, 0), diffuse=(0.5, 0.5, 0.5, 1),
                                       spot_direction=direction, spot_cutoff=cutoff,
                                       spot_exponent=exponent))
        ours = np.asarray(dl.shade_points(p, n, m, [li], lm))[0]
        mesa = mesa_vertex_colors(p, n, material_dict(m), [light_dict(li)],
                                  light_model_dict(lm))[0]
        np.testing.assert_allclose(ours, mesa, atol=1e-6)
    # (the last state is outside the 10 degree cone: 0 on both sides)
    assert ours[0] == 0.0


# The hard cases of tests/test_hard_cases.py whose values are said to be Mesa's: (material,
# light, point, normal). Identity matrices, no global ambient.
W = (1.0, 1.0, 1.0, 1.0)
K = (0.0, 0.0, 0.0, 1.0)
HALF = (0.5, 0.5, 0.5, 1.0)
SPECULAR = dict(ambient=K, diffuse=K, specular=W)
HARD_AGREE = {
    "n.l=0": (dict(diffuse=W, specular=W, ambient=K, shininess=10.0),
              dict(position=(1, 0, 0, 0), diffuse=HALF), (0, 0, 0), (0, 0, 1)),
    **{f"n.h=0,s={s:g}": (dict(SPECULAR, shininess=s), dict(position=(1, 0, 0, 0)),
                          (0, 0, 0), (2**-0.5, 0, -(2**-0.5))) for s in (0.0, 0.5, 1.0, 128.0)},
    **{f"L=-E,s={s:g}": (dict(ambient=K, diffuse=W, specular=(0.3, 0.3, 0.3, 1), shininess=s),
                         dict(position=(0, 0, -1, 0), diffuse=HALF), (0, 0, 0), (0, 0, -1))
       for s in (0.0, 10.0)},
    "zero-normal": (dict(ambient=W, diffuse=W, specular=W, shininess=5.0),
                    dict(ambient=(0.3, 0.3, 0.3, 1), diffuse=HALF), (0, 0, 0), (0, 0, 0)),
    "light-at-point,k_c=0": (dict(ambient=W, diffuse=W, specular=W, shininess=5.0),
                             dict(position=(0, 0, 0, 1), ambient=HALF, diffuse=HALF,
                                  constant_attenuation=0.0, linear_attenuation=1.0),
                             (0, 0, 0), (0, 0, 1)),
}
# Where Mesa departs from GL's text, with (ours, Mesa's) red value:
# - exactly on a spot cone: the text includes the edge (cos_a >= cos(cutoff)), Mesa tests
#   strictly (>) and gives 0. We follow the text.
# - an attenuated light exactly at the vertex (d = 0): the text gives att = 1 / k_c = 1/2 (and
#   no diffuse: L undefined), so a_m a_i / 2 = 0.25, which is also the limit as the light
#   approaches (Mesa gives 0.24999988 at d = 1e-3); Mesa's 1/sqrt(0) = inf saturates to 1.
HARD_MESA_DEPARTS = {
    "cutoff-90,exp=0": ((dict(ambient=W, diffuse=K), dict(position=(0, 0, 0, 1), ambient=HALF,
                         spot_cutoff=90.0), (1, 0, 0), (0, 0, 1)), 0.5, 0.0),
    "cutoff-0": ((dict(ambient=W, diffuse=K), dict(position=(0, 0, 2, 1), ambient=HALF,
                  spot_cutoff=0.0, spot_exponent=1.0), (0, 0, 0), (0, 0, 1)), 0.5, 0.0),
    "light-at-point": ((dict(ambient=W, diffuse=W, specular=W, shininess=5.0),
                        dict(position=(0, 0, 0, 1), ambient=HALF, diffuse=HALF,
                             constant_attenuation=2.0, quadratic_attenuation=1.0),
                        (0, 0, 0), (0, 0, 1)), 0.25, 1.0),
}


def _hard(material, light):
    from mesa_reference import DEFAULT_LIGHT, DEFAULT_LIGHT_MODEL, DEFAULT_MATERIAL

    md = {**DEFAULT_MATERIAL, **material}
    ld = {**DEFAULT_LIGHT, "specular": W, **light}
    lmd = dict(DEFAULT_LIGHT_MODEL, ambient=K)
    m = dl.Material(**md)
    li = dl.Light(**ld)
    return md, ld, lmd, m, li


@pytest.mark.parametrize("name", list(HARD_AGREE) + list(HARD_MESA_DEPARTS))
def test_hard_cases_against_mesa(name):
    if name in HARD_AGREE:
        material, light, v, n = HARD_AGREE[name]
    else:
        (material, light, v, n), want_ours, want_mesa = HARD_MESA_DEPARTS[name]
    md, ld, lmd, m, li = _hard(material, light)
    ours = np.asarray(dl.shade_points(np.array([v], float), np.array([n], float), m, [li],
                                      dl.LightModel(ambient=K)))[0]
    mesa = mesa_vertex_colors([v], [n], md, [ld], lmd)[0]
    if name in HARD_AGREE:
        np.testing.assert_allclose(ours, mesa, atol=1e-6)
    else:
        np.testing.assert_allclose(ours[:3], want_ours, atol=1e-12)
        np.testing.assert_allclose(mesa[:3], want_mesa, atol=1e-6)
