"""Material, Light, LightModel: GL's defaults, the constructors, and GL's range checks.

Defaults are those of /work/shared/reference/gl-lighting-equation.md ("glGet on a fresh
context").
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import tree_allclose

import difflight as dl

BLACK = (0.0, 0.0, 0.0, 1.0)
WHITE = (1.0, 1.0, 1.0, 1.0)


def _eq(x, want):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(want, np.float64))


def test_material_defaults():
    m = dl.Material()
    _eq(m.ambient, (0.2, 0.2, 0.2, 1.0))
    _eq(m.diffuse, (0.8, 0.8, 0.8, 1.0))
    _eq(m.specular, BLACK)
    _eq(m.emission, BLACK)
    _eq(m.shininess, 0.0)


def _light_defaults_common(li):
    _eq(li.ambient, BLACK)
    _eq(li.position, (0.0, 0.0, 1.0, 0.0))
    _eq(li.spot_direction, (0.0, 0.0, -1.0))
    _eq(li.spot_exponent, 0.0)
    _eq(li.spot_cutoff, 180.0)
    _eq(li.constant_attenuation, 1.0)
    _eq(li.linear_attenuation, 0.0)
    _eq(li.quadratic_attenuation, 0.0)


def test_light1_to_7_defaults():
    li = dl.Light()
    _light_defaults_common(li)
    _eq(li.diffuse, BLACK)
    _eq(li.specular, BLACK)


def test_light0_defaults():
    li = dl.Light.light0()
    _light_defaults_common(li)
    _eq(li.diffuse, WHITE)
    _eq(li.specular, WHITE)
    # Overrides keep the rest of GL_LIGHT0's defaults.
    li = dl.Light.light0(diffuse=(0.5, 0.5, 0.5, 1.0))
    _eq(li.diffuse, (0.5, 0.5, 0.5, 1.0))
    _eq(li.specular, WHITE)


def test_light_model_defaults():
    lm = dl.LightModel()
    _eq(lm.ambient, (0.2, 0.2, 0.2, 1.0))
    assert lm.local_viewer is False
    assert lm.two_side is False
    assert lm.specular == "blinn-phong"


def test_every_number_is_a_float_leaf():
    # All numeric fields are traced leaves (differentiable); the light-model switches are static.
    for obj, n in ((dl.Material(), 5), (dl.Light(), 10), (dl.LightModel(), 1)):
        leaves = jax.tree_util.tree_leaves(obj)
        assert len(leaves) == n
        assert all(eqx.is_inexact_array(x) for x in leaves)
    # Integers are accepted and become floats.
    m = dl.Material(shininess=5, diffuse=(1, 0, 0, 1))
    assert jnp.issubdtype(m.shininess.dtype, jnp.floating)
    assert jnp.issubdtype(m.diffuse.dtype, jnp.floating)


# --- constructors -------------------------------------------------------------------------


def test_directional_constructor_equals_fields():
    a = dl.Light.directional((1.0, 2.0, 3.0), diffuse=(0.5, 0.5, 0.5, 1.0))
    b = dl.Light(position=(1.0, 2.0, 3.0, 0.0), diffuse=(0.5, 0.5, 0.5, 1.0))
    assert tree_allclose(a, b, rtol=0)


def test_point_constructor_equals_fields():
    a = dl.Light.point((1.0, -2.0, 3.0), specular=WHITE, quadratic_attenuation=0.25)
    b = dl.Light(position=(1.0, -2.0, 3.0, 1.0), specular=WHITE, quadratic_attenuation=0.25)
    assert tree_allclose(a, b, rtol=0)


def test_spot_constructor_equals_fields():
    a = dl.Light.spot((0.0, 1.0, 2.0), (0.0, -1.0, -1.0), 30.0, 4.0, diffuse=WHITE,
                      linear_attenuation=0.5)
    b = dl.Light(position=(0.0, 1.0, 2.0, 1.0), spot_direction=(0.0, -1.0, -1.0),
                 spot_cutoff=30.0, spot_exponent=4.0, diffuse=WHITE, linear_attenuation=0.5)
    assert tree_allclose(a, b, rtol=0)
    # The default exponent is GL's 0.
    _eq(dl.Light.spot((0, 0, 0), (0, 0, -1), 45).spot_exponent, 0.0)


def test_wrong_vector_length_is_rejected():
    with pytest.raises(ValueError, match="4 components"):
        dl.Material(diffuse=(1.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="3 components"):
        dl.Light(spot_direction=(0.0, 0.0, -1.0, 0.0))


# --- ranges -------------------------------------------------------------------------------

# (constructor, field, bad value, text of the allowed range that the message must contain)
OUT_OF_RANGE = [
    (dl.Material, "shininess", -1.0, "[0, 128]"),
    (dl.Material, "shininess", 128.5, "[0, 128]"),
    (dl.Light, "spot_exponent", -0.5, "[0, 128]"),
    (dl.Light, "spot_exponent", 200.0, "[0, 128]"),
    (dl.Light, "spot_cutoff", -1.0, "[0, 90]"),
    (dl.Light, "spot_cutoff", 90.5, "[0, 90]"),
    (dl.Light, "spot_cutoff", 179.0, "[0, 90]"),
    (dl.Light, "spot_cutoff", 181.0, "[0, 90]"),
    (dl.Light, "constant_attenuation", -0.1, "[0, inf)"),
    (dl.Light, "linear_attenuation", -1.0, "[0, inf)"),
    (dl.Light, "quadratic_attenuation", -1e-3, "[0, inf)"),
]


@pytest.mark.parametrize("cls, field, value, allowed", OUT_OF_RANGE)
def test_out_of_range_raises_naming_field_value_and_range(cls, field, value, allowed):
    with pytest.raises(ValueError) as err:
        cls(**{field: value})
    msg = str(err.value)
    assert f"{cls.__name__}.{field}" in msg
    assert repr(value) in msg or f"{value:g}" in msg
    assert allowed in msg
    assert "\n" not in msg  # one line


def test_cutoff_180_is_accepted_and_ends_of_ranges_are_inside():
    dl.Light(spot_cutoff=180.0)
    dl.Light(spot_cutoff=0.0)
    dl.Light(spot_cutoff=90.0)
    dl.Light(spot_exponent=128.0, constant_attenuation=0.0)
    dl.Material(shininess=128.0)
    dl.Material(shininess=0.0)


NON_FINITE = [
    (dl.Material, "shininess", math.nan, "[0, 128]"),
    (dl.Material, "shininess", math.inf, "[0, 128]"),
    (dl.Light, "spot_cutoff", math.nan, "[0, 90]"),
    (dl.Light, "spot_exponent", math.inf, "[0, 128]"),
    (dl.Light, "constant_attenuation", math.inf, "[0, inf)"),
    (dl.Light, "linear_attenuation", math.nan, "[0, inf)"),
]


@pytest.mark.parametrize("cls, field, value, allowed", NON_FINITE)
def test_nan_and_inf_scalars_raise(cls, field, value, allowed):
    with pytest.raises(ValueError) as err:
        cls(**{field: value})
    msg = str(err.value)
    assert f"{cls.__name__}.{field}" in msg and ("nan" in msg or "inf" in msg)
    assert allowed in msg
    assert "finite" in msg


@pytest.mark.parametrize("cls, field, n", [
    (dl.Material, "diffuse", 4), (dl.Material, "emission", 4), (dl.Light, "position", 4),
    (dl.Light, "specular", 4), (dl.Light, "spot_direction", 3), (dl.LightModel, "ambient", 4)])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_nan_and_inf_vectors_raise(cls, field, n, bad):
    v = [0.5] * n
    v[1] = bad
    with pytest.raises(ValueError, match=rf"{cls.__name__}\.{field} .*not finite"):
        cls(**{field: v})


def test_light_model_bad_switches():
    with pytest.raises(ValueError, match="LightModel.specular"):
        dl.LightModel(specular="phong-blinn")
    with pytest.raises(ValueError, match="LightModel.local_viewer"):
        dl.LightModel(local_viewer=1)


def test_batched_values_are_checked_elementwise():
    dl.Material(shininess=np.array([0.0, 64.0, 128.0]))
    with pytest.raises(ValueError, match="Material.shininess"):
        dl.Material(shininess=np.array([0.0, 129.0]))
    dl.Light(spot_cutoff=np.array([10.0, 180.0, 90.0]))
    with pytest.raises(ValueError, match="Light.spot_cutoff"):
        dl.Light(spot_cutoff=np.array([10.0, 100.0]))


def test_traced_values_are_not_checked():
    # Inside jit the values are unknown: no check, no error (GL's checks are for given numbers).
    @jax.jit
    def build(s, cut, k):
        m = dl.Material(shininess=s)
        li = dl.Light(spot_cutoff=cut, spot_exponent=s, constant_attenuation=k)
        return m.shininess + li.spot_cutoff + li.constant_attenuation

    assert build(500.0, 120.0, -3.0) == 617.0
    assert build(jnp.nan, 0.0, 0.0) != build(jnp.nan, 0.0, 0.0)  # NaN passes through
    # grad traces too.
    assert jax.grad(lambda s: dl.Material(shininess=s).shininess * 2)(1000.0) == 2.0


def test_inputs_that_lit_the_wrong_thing_are_refused():
    """A helper's probe of the public API: each of these gave a silently wrong result or a
    deep JAX error before."""
    m, l0 = dl.Material(), dl.Light.light0()
    p, n = np.zeros((1, 3)), np.ones((1, 3))
    one = dl.shade_effects([m], [l0], dl.LightModel())
    with pytest.raises(ValueError, match="effects are for 1 light"):     # 2 lights dropped
        dl.shade_points(p, n, m, [l0] * 3, effects=one)
    with pytest.raises(ValueError, match="positions has shape"):          # a (1, 2) point lit
        dl.shade_points(np.zeros((1, 2)), np.ones((1, 2)), m, [l0])
    with pytest.raises(ValueError, match="material must be a difflight.Material"):
        dl.shade_points(p, n, dl.Light(), [l0])
    with pytest.raises(ValueError, match="must be \\(V, 3\\)"):           # a (2,) "normal"
        dl.face_normals(np.zeros((4, 2)), np.zeros((1, 3), int))
    with pytest.raises(ValueError, match="translate takes"):
        dl.translate((1.0, 2.0))
    with pytest.raises(ValueError, match="scale takes"):
        dl.scale((2.0, 3.0))
    kw = dict(camera=dl.Camera.look_at((0.0, -3.0, 1.0)), width=8, height=8)
    obj = dl.Object(dl.torus())
    with pytest.raises(ValueError, match="Object.mesh must be a difflight.Mesh"):
        dl.Object(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="Scene.lights must be a list"):
        dl.Scene(objects=[obj], lights=l0, **kw)
    with pytest.raises(ValueError, match="Scene.background has shape"):
        dl.Scene(objects=[obj], lights=[], background=(0.5, 0.5, 0.5), **kw)
    s = dl.Scene(objects=[obj], lights=[l0], **kw)
    for bad in ("material.specualr", "objects[0].materail.specular", "lights[0].posiiton"):
        with pytest.raises(ValueError, match="free path"):             # the term compiled out
            dl.scene_effects(s, [bad])
