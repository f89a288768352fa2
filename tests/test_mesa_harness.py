"""Checks of the Mesa reference harness itself (tests/mesa_reference.py) against hand values."""

import numpy as np
import pytest
from mesa_reference import (
    DEFAULT_LIGHT,
    DEFAULT_LIGHT_MODEL,
    DEFAULT_MATERIAL,
    available,
    mesa_render_frame,
    mesa_vertex_colors,
    unavailable_reason,
)

pytestmark = pytest.mark.mesa

BLACK = (0.0, 0.0, 0.0, 1.0)


@pytest.fixture(scope="module", autouse=True)
def _osmesa():
    # Fail loudly (never skip): the Mesa comparisons are the point of these tests.
    assert available(), unavailable_reason()


def test_feedback_colour_matches_hand_computed_value():
    material = dict(
        ambient=(0.2, 0.2, 0.2, 1.0),
        diffuse=(0.5, 0.5, 0.5, 0.7),
        specular=(0.25, 0.25, 0.25, 1.0),
        emission=(0.1, 0.0, 0.0, 1.0),
        shininess=2.0,
    )
    light = dict(
        DEFAULT_LIGHT,
        position=(0.0, 3.0, 4.0, 0.0),  # directional, L = (0, .6, .8)
        ambient=(0.1, 0.1, 0.1, 1.0),
        diffuse=(1.0, 1.0, 1.0, 1.0),
        specular=(1.0, 1.0, 1.0, 1.0),
    )
    got = mesa_vertex_colors(
        [[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]], material, [light], DEFAULT_LIGHT_MODEL
    )[0]
    # n = (0,0,1): n.L = 0.8. Infinite viewer E = (0,0,1): H ~ L + E = (0, .6, 1.8), so
    # (n.H)^2 = 1.8^2 / (0.36 + 3.24) = 0.9 and with shininess 2 the factor is 0.9.
    #   red   = e 0.1 + a_m*a_global 0.2*0.2 + a_m*a_i 0.2*0.1 + d 0.5*0.8 + s 0.25*0.9
    #         = 0.1 + 0.04 + 0.02 + 0.4 + 0.225 = 0.785
    #   green = blue = 0.785 - 0.1 (no emission) = 0.685;  alpha = diffuse alpha 0.7
    want = np.array([0.785, 0.685, 0.685, 0.7])
    np.testing.assert_allclose(got, want, atol=1e-5)
    # Feedback returns floats: 0.785 * 255 = 200.175 is not quantised to a 1/255 step.
    assert abs(got[0] * 255 - round(got[0] * 255)) > 0.1


def test_feedback_many_points_in_order():
    # More points than one feedback chunk (4096); diffuse-only, so c = 0.2*0.2 + 0.8 max(n_z, 0).
    rng = np.random.default_rng(0)
    p = rng.uniform(-0.95, 0.95, (5000, 3))
    n = rng.normal(size=(5000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    got = mesa_vertex_colors(p, n, DEFAULT_MATERIAL, [DEFAULT_LIGHT], DEFAULT_LIGHT_MODEL)
    want = 0.04 + 0.8 * np.maximum(n[:, 2], 0.0)
    np.testing.assert_allclose(got[:, :3], np.repeat(want[:, None], 3, axis=1), atol=1e-5)
    np.testing.assert_allclose(got[:, 3], 1.0)


def test_points_outside_clip_cube_are_rejected():
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        mesa_vertex_colors(
            [[0.0, 0.0, 1.5]],
            [[0.0, 0.0, 1.0]],
            DEFAULT_MATERIAL,
            [DEFAULT_LIGHT],
            DEFAULT_LIGHT_MODEL,
        )


# A frame test setup: emission-only material, so every covered pixel has one known colour.
W, H = 16, 12
EMISSIVE = dict(
    DEFAULT_MATERIAL, ambient=BLACK, diffuse=(0.0, 0.0, 0.0, 1.0), emission=(0.2, 0.4, 0.6, 1.0)
)
BACKGROUND = (0.0, 0.0, 1.0, 0.0)
# Window coordinates (x right, y UP, as GL's), counter-clockwise, no pixel centre on an edge.
TRI_WIN = np.array([[1.3, 0.7], [14.6, 2.2], [4.1, 10.9]])


def _ndc(win):
    return np.c_[2 * win[:, 0] / W - 1, 2 * win[:, 1] / H - 1, np.zeros(len(win))]


def _frame(verts, **kw):
    return mesa_render_frame(
        verts,
        [[0, 1, 2]],
        None,
        np.eye(4),
        np.eye(4),
        W,
        H,
        EMISSIVE,
        [DEFAULT_LIGHT],
        DEFAULT_LIGHT_MODEL,
        background=BACKGROUND,
        **kw,
    )


def _expected_mask():
    """(H, W) bool, row 0 = top: pixel centres strictly inside TRI_WIN (edge functions)."""
    x, y = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)  # row j = window y = j + 0.5
    inside = np.ones((H, W), bool)
    for a, b in zip(TRI_WIN, np.roll(TRI_WIN, -1, axis=0)):
        e = (b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0])
        assert np.abs(e).min() > 1e-3  # no ties: the fill convention doesn't matter
        inside &= e > 0
    return inside[::-1]  # bottom-first -> top-first


def test_frame_coverage_is_pixel_centres_inside_row0_top():
    img = _frame(_ndc(TRI_WIN))
    assert img.shape == (H, W, 4)
    covered = np.all(np.abs(img - (0.2, 0.4, 0.6, 1.0)) < 0.5 / 255, axis=-1)
    background = np.all(img == BACKGROUND, axis=-1)
    assert np.all(covered | background)
    np.testing.assert_array_equal(covered, _expected_mask())
    # A couple of pixels by hand: window pixel (2, 1) (centre (2.5, 1.5)) is inside, and it is
    # image row H-1-1 = 10. The top image row (window y 11.5 > 10.9) is background.
    assert covered[H - 1 - 1, 2] and not covered[1, 2]
    assert not covered[0].any()


def test_cull_back_removes_cw_triangle():
    cw = _ndc(TRI_WIN[::-1])  # same pixels, clockwise in window coordinates
    assert np.all(_frame(cw, cull="back") == BACKGROUND)
    drawn = np.any(_frame(cw) != BACKGROUND, axis=-1)  # no culling: drawn
    np.testing.assert_array_equal(drawn, _expected_mask())
    assert np.any(_frame(cw, cull="front") != BACKGROUND)
    assert np.any(_frame(cw, cull="back", front_face="cw") != BACKGROUND)
    assert np.all(_frame(_ndc(TRI_WIN), cull="front_and_back") == BACKGROUND)


def test_two_sided_back_material():
    # A CW (back-facing) triangle; its geometric normal is n = (0, 0, -1), away from the light
    # L = (0, 0, 1). Front material: emission only, (0.2, 0.4, 0.6).
    back = dict(EMISSIVE, emission=(0.1, 0.2, 0.0, 1.0), diffuse=(0.5, 0.5, 0.5, 1.0))
    cw = _ndc(TRI_WIN[::-1])
    mask = _expected_mask()
    for two_side, want in (
        # Two-sided: back material with -n = (0,0,1): emission + 0.5 * (-n.L = 1); ambient 0.
        (True, (0.6, 0.7, 0.5, 1.0)),
        # One-sided: front material with n as given, n.L < 0: emission alone.
        (False, (0.2, 0.4, 0.6, 1.0)),
    ):
        img = mesa_render_frame(
            cw,
            [[0, 1, 2]],
            None,
            np.eye(4),
            np.eye(4),
            W,
            H,
            EMISSIVE,
            [DEFAULT_LIGHT],
            dict(DEFAULT_LIGHT_MODEL, two_side=two_side),
            background=BACKGROUND,
            back_material=back,
        )
        np.testing.assert_allclose(img[mask], np.tile(want, (mask.sum(), 1)), atol=0.5 / 255)
        assert np.all(img[~mask] == BACKGROUND)


def test_depth_test_less_keeps_nearest():
    # Two overlapping triangles covering the frame: the near one (NDC z = -0.5) has its normal
    # towards the light, 0.04 + 0.8 = 0.84; the far one (z = 0.5) away from it, 0.04.
    # Whichever is drawn first, GL_LESS keeps the near one everywhere.
    tri = np.array([[-1.0, -1.0], [3.0, -1.0], [-1.0, 3.0]])
    near, far = np.c_[tri, np.full(3, -0.5)], np.c_[tri, np.full(3, 0.5)]
    up, down = np.tile([0.0, 0.0, 1.0], (3, 1)), np.tile([0.0, 0.0, -1.0], (3, 1))
    for verts, normals, colour in (
        (np.r_[near, far], np.r_[up, down], 0.84),
        (np.r_[far, near], np.r_[down, up], 0.84),
        (np.r_[far], down, 0.04),  # control: the far one alone
    ):
        faces = np.arange(len(verts)).reshape(-1, 3)
        img = mesa_render_frame(
            verts,
            faces,
            normals,
            np.eye(4),
            np.eye(4),
            W,
            H,
            DEFAULT_MATERIAL,
            [DEFAULT_LIGHT],
            DEFAULT_LIGHT_MODEL,
            background=BACKGROUND,
        )
        np.testing.assert_allclose(img[..., :3], colour, atol=0.5 / 255)
