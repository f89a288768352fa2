"""Scene files: the schema, GL's defaults, exact round trips, views, and one-line errors."""

from __future__ import annotations

import json
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scene_cases import BAD_SCENES, base_doc, make_bad, write_doc

import difflight as dl
from difflight._errors import UserError
from difflight._json_io import dumps_json
from difflight._scene_io import (
    SCENE_KEYS,
    load_scene,
    load_views,
    read_scene_file,
    save_scene,
    scene_from_doc,
    scene_to_doc,
)
from difflight._scene_write import _py

CUBE_OBJ = ("v -1 -1 0\nv 1 -1 0\nv 1 1 0\nv -1 1 0\nvn 0 0 1\n"
            "f 1//1 2//1 3//1\nf 1//1 3//1 4//1\n")


def full_doc() -> dict:
    """A scene that uses every key of the format."""
    view = [[1.0, 0.0, 0.0, 0.5], [0.0, 1.0, 0.0, -0.25], [0.0, 0.0, 1.0, -6.0],
            [0.0, 0.0, 0.0, 1.0]]
    return {
        "width": 40, "height": 24, "background": [0.1, 0.2, 0.3, 0.0],
        "camera": {"view": view, "projection": {"perspective": {"fovy": 30.0, "near": 0.5,
                                                               "far": 20.0}}},
        "light_model": {"ambient": [0.1, 0.1, 0.15, 1.0], "local_viewer": True,
                        "two_side": True, "specular": "phong"},
        "lights": [
            {},
            {"position": [1.0, 2.0, 3.0, 1.0], "ambient": [0.05, 0.05, 0.05, 1.0],
             "diffuse": [0.9, 0.8, 0.7, 1.0], "specular": [0.3, 0.3, 0.3, 1.0],
             "spot_direction": [-1.0, -2.0, -3.0], "spot_exponent": 12.5, "spot_cutoff": 35.0,
             "constant_attenuation": 0.5, "linear_attenuation": 0.1,
             "quadratic_attenuation": 0.01, "space": "world"},
            {"position": [0.0, 1.0, 1.0, 0.0], "diffuse": [0.2, 0.2, 0.2, 1.0], "space": "eye"},
        ],
        "objects": [
            {"mesh": {"primitive": "torus", "major_radius": 1.0, "minor_radius": 0.3,
                      "n_major": 12, "n_minor": 6},
             "transform": [[1.0, 0.0, 0.0, 0.1], [0.0, 0.0, -1.0, 0.2], [0.0, 1.0, 0.0, 0.3],
                           [0.0, 0.0, 0.0, 1.0]],
             "material": {"ambient": [0.1, 0.2, 0.3, 1.0], "diffuse": [0.4, 0.5, 0.6, 0.9],
                          "specular": [0.7, 0.7, 0.7, 1.0], "emission": [0.01, 0.0, 0.0, 1.0],
                          "shininess": 64.0},
             "back_material": {"diffuse": [0.0, 0.3, 0.0, 1.0]},
             "shading": "phong"},
            {"mesh": "cube.obj", "shading": "flat"},
            {"mesh": {"vertices": [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
                      "faces": [[0, 1, 2]], "normals": [[0.0, 0.0, 1.0]] * 3}},
        ],
        "raster": {"mode": "soft", "sigma": 0.001, "gamma": 0.01, "samples": 2, "cull": "back",
                   "front_face": "cw", "candidates": 4, "tile": 8},
    }


@pytest.fixture
def full_scene_file(tmp_path):
    (tmp_path / "cube.obj").write_text(CUBE_OBJ)
    return write_doc(tmp_path / "full.json", full_doc())


def _same(a, b) -> bool:
    """Same structure (static fields included), dtypes and values, exactly."""
    if jax.tree_util.tree_structure(a) != jax.tree_util.tree_structure(b):
        return False
    return all(np.asarray(x).dtype == np.asarray(y).dtype and np.array_equal(x, y)
               for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b),
                               strict=True))


def _allclose(a, b, **kw):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), **kw)


# --- round trips ---------------------------------------------------------------------------

def test_round_trip_is_exact_and_idempotent(full_scene_file, tmp_path):
    s = load_scene(full_scene_file)
    out = tmp_path / "saved.json"
    save_scene(s, out)
    s2 = load_scene(out)
    assert _same(s, s2)
    assert s2.light_space == ("world", "world", "eye")
    assert s2.objects[1].shading == "flat" and s2.raster.cull == "back"
    doc = json.loads(out.read_text())
    assert doc["objects"][1]["mesh"] == "cube.obj"                 # the reference, kept
    assert doc["objects"][0]["mesh"]["primitive"] == "torus"
    assert "vertices" in doc["objects"][2]["mesh"]                 # inline stays inline
    out2 = tmp_path / "saved2.json"
    save_scene(s2, out2)
    assert out2.read_bytes() == out.read_bytes()


def test_float_text_reads_back_exactly(tmp_path):
    rng = np.random.default_rng(0)
    for dtype in (np.float32, np.float64):
        a = (rng.normal(size=(50,)) * 10.0 ** rng.integers(-8, 8, size=50)).astype(dtype)
        back = np.asarray(json.loads(json.dumps(_py(a))), dtype)
        np.testing.assert_array_equal(back, a)
    assert _py(np.float32(0.2)) == 0.2          # shortest float32 text, not 0.20000000298...


def test_save_into_another_folder_rewrites_the_mesh_path(full_scene_file, tmp_path):
    s = load_scene(full_scene_file)
    (tmp_path / "sub").mkdir()
    out = tmp_path / "sub" / "moved.json"
    save_scene(s, out)
    assert json.loads(out.read_text())["objects"][1]["mesh"] == "../cube.obj"
    assert _same(load_scene(out), s)


def test_a_mesh_changed_in_python_is_saved_inline(full_scene_file, tmp_path):
    s = load_scene(full_scene_file)
    s = eqx.tree_at(lambda s: s.objects[1].mesh.vertices, s, s.objects[1].mesh.vertices * 2)
    out = tmp_path / "edited.json"
    save_scene(s, out)
    mesh = json.loads(out.read_text())["objects"][1]["mesh"]
    assert isinstance(mesh, dict) and "vertices" in mesh
    assert _same(load_scene(out), s)


def test_like_keeps_the_documents_text(full_scene_file, tmp_path):
    sf = read_scene_file(full_scene_file)
    same = scene_to_doc(sf.scene, str(tmp_path), like=sf.doc)
    assert same == sf.doc                       # nothing changed: the document, as written
    new = jnp.asarray([0.3, 0.2, 0.1, 0.9])
    s = eqx.tree_at(lambda s: s.objects[0].material.diffuse, sf.scene, new)
    doc = scene_to_doc(s, str(tmp_path), like=sf.doc)
    assert doc["objects"][0]["material"]["diffuse"] == [0.3, 0.2, 0.1, 0.9]
    doc["objects"][0]["material"]["diffuse"] = sf.doc["objects"][0]["material"]["diffuse"]
    assert doc == sf.doc                        # ... and only that value changed
    doc = scene_to_doc(s, str(tmp_path), like={"objects": [{}, {}, {}]})
    assert "lights" in doc and "camera" in doc  # non-default values are always written
    assert "back_material" in doc["objects"][0]


def test_dumps_json_is_json():
    doc = full_doc()
    assert json.loads(dumps_json(doc)) == doc


# --- GL's defaults ---------------------------------------------------------------------------

def test_every_key_defaults_to_gl():
    s = scene_from_doc({"objects": [{"mesh": {"primitive": "cube"}}]})
    eye = np.eye(4)
    np.testing.assert_array_equal(s.camera.view, eye)             # GL_MODELVIEW = identity
    np.testing.assert_array_equal(s.camera.projection, eye)       # GL_PROJECTION = identity
    assert s.lights == () and s.light_space == ()                 # no light enabled
    assert (s.width, s.height) == (256, 256)
    np.testing.assert_array_equal(s.background, [0, 0, 0, 0])     # glClearColor default
    assert _same(s.objects[0].material, dl.Material())
    assert _same(s.light_model, dl.LightModel())
    assert _same(s.raster, dl.RasterSettings())
    np.testing.assert_array_equal(s.objects[0].transform, eye)
    assert s.objects[0].shading == "gouraud"                      # GL_SMOOTH
    assert s.objects[0].back_material is None


def test_lights_get_gl_defaults_by_index():
    s = scene_from_doc({"lights": [{}, {}], "objects": [{"mesh": {"primitive": "cube"}}]})
    assert _same(s.lights[0], dl.Light.light0())  # GL_LIGHT0: white
    assert _same(s.lights[1], dl.Light())         # GL_LIGHT1..7: black
    np.testing.assert_array_equal(s.lights[0].diffuse, [1, 1, 1, 1])
    np.testing.assert_array_equal(s.lights[1].diffuse, [0, 0, 0, 1])
    assert s.light_space == ("world", "world")


def test_camera_forms():
    obj = [{"mesh": {"primitive": "cube"}}]
    s = scene_from_doc({"camera": {"view": {}, "projection": {"ortho": {}}}, "objects": obj})
    np.testing.assert_allclose(s.camera.view, np.eye(4), atol=1e-15)  # eye/target/up defaults
    np.testing.assert_allclose(s.camera.projection, dl.ortho(-1, 1, -1, 1, -1, 1))
    doc = {"width": 40, "height": 20, "objects": obj,
           "camera": {"view": {"eye": [1, 2, 3], "target": [0, 0, 0], "up": [0, 0, 1]},
                      "projection": {"perspective": {"fovy": 60, "near": 1, "far": 10}}}}
    s = scene_from_doc(doc)
    np.testing.assert_allclose(s.camera.view, dl.look_at([1., 2, 3], [0., 0, 0], [0., 0, 1]),
                               atol=1e-15)
    np.testing.assert_allclose(s.camera.projection, dl.perspective(60.0, 2.0, 1.0, 10.0))
    # far < near is gluPerspective's reversed depth (the API takes it; the file refused it)
    doc["camera"]["projection"]["perspective"].update(near=10, far=1)
    np.testing.assert_allclose(scene_from_doc(doc).camera.projection,
                               dl.perspective(60.0, 2.0, 10.0, 1.0))
    for far in (0, 10, -1):
        doc["camera"]["projection"]["perspective"]["far"] = far
        with pytest.raises(dl.UserError, match="far"):
            scene_from_doc(doc)
    m = [[1, 0, 0, 7], [0, 1, 0, 8], [0, 0, 1, 9], [0, 0, 0, 1]]   # rows, math order
    s = scene_from_doc({"camera": {"view": m}, "objects": obj})
    np.testing.assert_array_equal(s.camera.view[:3, 3], [7, 8, 9])


def test_the_base_scene_is_what_the_python_api_builds():
    s = scene_from_doc(base_doc())
    expected = dl.Scene(
        objects=[dl.Object(mesh=dl.torus(n_major=24, n_minor=12),
                           material=dl.Material(ambient=(0.25, 0.12, 0.08, 1.0),
                                                diffuse=(0.75, 0.3, 0.15, 1.0),
                                                specular=(0.6, 0.6, 0.6, 1.0), shininess=40.0),
                           shading="gouraud")],
        lights=[dl.Light.light0(position=(2.0, -2.0, 3.0, 1.0))],
        camera=dl.Camera.look_at((0.0, -3.0, 2.5), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), fovy=45.0,
                                 aspect=1.0, near=0.1, far=100.0),
        width=32, height=32, raster=dl.RasterSettings(mode="hard"))
    _allclose(s, expected, rtol=1e-14, atol=1e-15)


def test_views_override_camera_and_light_keys(tmp_path):
    doc = base_doc()
    doc["views"] = [
        {},
        {"camera": {"view": {"eye": [3.0, 0.0, 2.0], "target": [0.0, 0.0, 0.0],
                             "up": [0.0, 0.0, 1.0]}}},
        {"lights": [{"diffuse": [0.5, 0.4, 0.3, 1.0], "space": "eye"}]},
    ]
    path = write_doc(tmp_path / "views.json", doc)
    base = load_scene(path)
    v = load_views(path)
    assert len(v) == 3
    assert _same(v[0], base)
    np.testing.assert_allclose(v[1].camera.view, dl.look_at([3., 0, 2], [0., 0, 0], [0., 0, 1]),
                               atol=1e-15)
    np.testing.assert_array_equal(v[1].camera.projection, base.camera.projection)
    np.testing.assert_array_equal(v[2].lights[0].diffuse, [0.5, 0.4, 0.3, 1.0])
    np.testing.assert_array_equal(v[2].lights[0].position, base.lights[0].position)  # kept
    np.testing.assert_array_equal(v[2].lights[0].specular, [1, 1, 1, 1])   # GL_LIGHT0's
    assert v[2].light_space == ("eye",) and base.light_space == ("world",)
    assert _same(v[2].objects, base.objects)
    saved = tmp_path / "saved.json"
    save_scene(base, saved, like=doc)
    assert json.loads(saved.read_text())["views"] == doc["views"]


def test_leaves_are_strongly_typed():
    """A fitted scene (strong leaves) must share compiled programs with the loaded one."""
    s = scene_from_doc(base_doc())
    weak = [x for x in jax.tree_util.tree_leaves(s) if getattr(x, "weak_type", False)]
    assert weak == []


# --- bad input ---------------------------------------------------------------------------------

@pytest.mark.parametrize("case", BAD_SCENES, ids=[c[0] for c in BAD_SCENES])
def test_bad_scene_gives_one_line_naming_file_key_and_fix(case, tmp_path):
    _, _, key, words = case
    path = make_bad(case, tmp_path)
    with pytest.raises(UserError) as info:
        read_scene_file(path)
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(path + ": "), msg
    if key is not None:
        assert msg.startswith(f"{path}: {key}: "), msg
        assert info.value.key == key
    assert words in msg, msg


def test_missing_and_unreadable_files(tmp_path):
    with pytest.raises(UserError, match="file not found"):
        load_scene(tmp_path / "nope.json")
    with pytest.raises(UserError, match="is a folder"):
        load_scene(tmp_path)


def test_user_error_format():
    e = UserError("unknown key", file="a.json", key="lights[0].x", fix="did you mean 'y'?")
    assert str(e) == "a.json: lights[0].x: unknown key; did you mean 'y'?"
    assert str(UserError("no file")) == "no file"
    assert str(e.with_context(key="views[1]")) == \
        "a.json: views[1].lights[0].x: unknown key; did you mean 'y'?"


def test_output_file_is_written_atomically(tmp_path, monkeypatch):
    import difflight._scene_write as sw

    s = scene_from_doc(base_doc())
    out = tmp_path / "s.json"
    out.write_text("old")

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(sw, "dumps_json", boom)          # fails before writing
    with pytest.raises(RuntimeError):
        save_scene(s, out)
    assert out.read_text() == "old"
    monkeypatch.undo()
    monkeypatch.setattr(os, "replace", boom)             # fails at the rename
    with pytest.raises(RuntimeError):
        save_scene(s, out)
    monkeypatch.undo()
    assert out.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.json"]  # no temporary left
    save_scene(s, out)
    assert json.loads(out.read_text())["width"] == 32


def test_the_readme_scene_example_loads_and_round_trips(tmp_path):
    root = os.path.join(os.path.dirname(__file__), "..")
    text = open(os.path.join(root, "README.md")).read()
    assert "<!-- scene-example -->" in text, (
        "the README's full scene example (<!-- scene-example -->) is gone")
    block = text.split("<!-- scene-example -->", 1)[1].split("```json", 1)[1].split("```", 1)[0]
    doc = json.loads(block)
    assert set(doc) == set(SCENE_KEYS) - {"views"}          # every key of the format
    path = write_doc(tmp_path / "example.json", doc)
    s = load_scene(path)
    assert s.light_space == ("world", "eye") and len(s.objects) == 2
    save_scene(s, tmp_path / "again.json")
    assert _same(load_scene(tmp_path / "again.json"), s)


def test_a_new_size_keeps_an_ortho_cameras_vertical_extent(tmp_path):
    """`difflight render --size` (read_scene_file's overrides): ortho follows the new aspect
    as perspective does; before, a 64x32 render of a 32x32 ortho scene stretched it 2:1."""
    from difflight._scene_io import read_scene_file

    doc = {"width": 32, "height": 32, "objects": [{"mesh": {"primitive": "sphere"}}],
           "camera": {"projection": {"ortho": {"left": -1, "right": 3, "bottom": -1,
                                               "top": 1}}}}
    path = tmp_path / "o.json"
    path.write_text(json.dumps(doc))
    same = read_scene_file(path).scene.camera.projection
    wide = read_scene_file(path, {"width": 64, "height": 32}).scene.camera.projection
    np.testing.assert_allclose(np.asarray(wide)[0, 0], np.asarray(same)[0, 0] / 2)   # 2/(r-l)
    w = np.asarray(wide)
    assert abs(w[0, 0] * 1.0 + w[0, 3]) < 1e-12                    # the centre x = 1 stays
    np.testing.assert_allclose(np.asarray(wide)[1], np.asarray(same)[1])
    kept = read_scene_file(path, {"width": 16, "height": 16}).scene.camera.projection
    np.testing.assert_array_equal(np.asarray(kept), np.asarray(same))


def test_a_small_uniform_scale_is_not_singular(tmp_path):
    """Singularity is judged relative to the matrix's scale: a uniform scale of 5e-5
    (determinant 1.25e-13, condition number 1) was refused as "determinant 0"."""
    doc = base_doc()
    t = np.diag([5e-5, 5e-5, 5e-5, 1.0])
    doc["objects"][0]["transform"] = t.tolist()
    s = load_scene(write_doc(tmp_path / "s.json", doc))
    np.testing.assert_allclose(np.asarray(s.objects[0].transform), t)
