"""Scene documents for the scene-file and command-line tests: a small valid scene and a table of
bad inputs, each with the key and the words its one-line error must contain."""

from __future__ import annotations

import copy
import json
import os

# A 32x32 torus under one point light (and one more light, in eye space), Gouraud, hard mode.
BASE = {
    "width": 32,
    "height": 32,
    "background": [0.0, 0.0, 0.0, 0.0],
    "camera": {
        "view": {"eye": [0.0, -3.0, 2.5], "target": [0.0, 0.0, 0.0], "up": [0.0, 0.0, 1.0]},
        "projection": {"perspective": {"fovy": 45.0, "near": 0.1, "far": 100.0}},
    },
    "light_model": {"ambient": [0.2, 0.2, 0.2, 1.0]},
    "lights": [{"position": [2.0, -2.0, 3.0, 1.0]}],
    "objects": [{
        "mesh": {"primitive": "torus", "n_major": 24, "n_minor": 12},
        "material": {"ambient": [0.25, 0.12, 0.08, 1.0], "diffuse": [0.75, 0.3, 0.15, 1.0],
                     "specular": [0.6, 0.6, 0.6, 1.0], "shininess": 40.0},
        "shading": "gouraud",
    }],
    "raster": {"mode": "hard"},
}

START_MATERIAL = {"ambient": [0.2, 0.2, 0.2, 1.0], "diffuse": [0.8, 0.8, 0.8, 1.0],
                  "specular": [0.1, 0.1, 0.1, 1.0], "shininess": 10.0}


def base_doc() -> dict:
    return copy.deepcopy(BASE)


def write_doc(path, doc) -> str:
    path = os.fspath(path)
    with open(path, "w") as f:
        f.write(doc if isinstance(doc, str) else json.dumps(doc, indent=1))
    return path


def _set(doc, keys, value):
    d = doc
    for k in keys[:-1]:
        d = d[k]
    d[keys[-1]] = value
    return doc


def _edit(keys, value):
    return lambda doc, folder: _set(doc, keys, value)


def _mesh_file(name, text, binary=False):
    def edit(doc, folder):
        with open(os.path.join(folder, name), "w") as f:
            f.write(text)
        doc["objects"][0]["mesh"] = name
        return doc
    return edit


def _raw(text):
    return lambda doc, folder: text


def _raw_value(keys, token):
    """The base document as text with the value at `keys` written as `token` (e.g. NaN)."""
    def edit(doc, folder):
        return json.dumps(_set(doc, keys, "__RAW__"), indent=1).replace('"__RAW__"', token)
    return edit


_PLY_BAD_INDEX = ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                  "property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
                  "end_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n")

M = ("objects", 0, "material")
L = ("lights", 0)

# (id, edit(doc, folder) -> doc or raw text, key in the message (None: none), words it contains)
BAD_SCENES = [
    ("unknown-top-key", _edit(("widht",), 32), "widht", "did you mean 'width'"),
    ("unknown-material-key", _edit(M + ("difuse",), [1, 1, 1, 1]),
     "objects[0].material.difuse", "did you mean 'diffuse'"),
    ("unknown-light-key", _edit(L + ("postion",), [0, 0, 1, 0]), "lights[0].postion",
     "did you mean 'position'"),
    ("unknown-camera-key", _edit(("camera", "veiw"), [[1, 0, 0, 0]] * 4), "camera.veiw",
     "did you mean 'view'"),
    ("unknown-raster-key", _edit(("raster", "sigam"), 1e-4), "raster.sigam",
     "did you mean 'sigma'"),
    ("wrong-type-int", _edit(("width",), "32"), "width", "expected an integer"),
    ("wrong-type-bool", _edit(("light_model", "two_side"), "yes"), "light_model.two_side",
     "expected true or false"),
    ("wrong-type-list", _edit(("lights",), {"position": [0, 0, 1, 0]}), "lights",
     "expected a list of lights"),
    ("wrong-shape-colour", _edit(M + ("diffuse",), [0.5, 0.5, 0.5]),
     "objects[0].material.diffuse", "expected a list of 4"),
    ("wrong-shape-matrix", _edit(("objects", 0, "transform"), [[1, 0, 0], [0, 1, 0], [0, 0, 1]]),
     "objects[0].transform", "4x4 matrix"),
    ("nan", _raw_value(M + ("shininess",), "NaN"), "objects[0].material.shininess",
     "not a finite number"),
    ("inf", _raw_value(L + ("position",), "[Infinity, 0, 1, 0]"), "lights[0].position[0]",
     "not a finite number"),
    ("range-shininess", _edit(M + ("shininess",), 200), "objects[0].material.shininess",
     "outside GL's range [0, 128]"),
    ("range-cutoff", _edit(L + ("spot_cutoff",), 100), "lights[0].spot_cutoff",
     "[0, 90] or exactly 180"),
    ("range-attenuation", _edit(L + ("linear_attenuation",), -1), "lights[0].linear_attenuation",
     "outside GL's range [0, inf)"),
    ("range-spot-exponent", _edit(L + ("spot_exponent",), 129), "lights[0].spot_exponent",
     "outside GL's range [0, 128]"),
    ("range-width", _edit(("width",), 0), "width", "integer >= 1"),
    ("range-sigma", _edit(("raster", "sigma"), -1.0), "raster.sigma", "[0, inf)"),
    # (these were out-of-memory tracebacks deep in the binning or the candidate scan)
    ("range-samples", _edit(("raster", "samples"), 100000), "raster.samples",
     "100000 is too large; give at most 16"),
    ("range-tile", _edit(("raster", "tile"), 100000), "raster.tile", "at most 256"),
    ("huge-integer", _raw_value(("width",), "1" + "0" * 5000), None, "unreadable JSON number"),
    ("enum-shading", _edit(("objects", 0, "shading"), "smooth"), "objects[0].shading",
     "use one of 'flat', 'gouraud', 'phong'"),
    ("enum-space", _edit(L + ("space",), "wrld"), "lights[0].space", "did you mean 'world'"),
    ("unknown-primitive", _edit(("objects", 0, "mesh"), {"primitive": "tors"}),
     "objects[0].mesh.primitive", "did you mean 'torus'"),
    ("unknown-primitive-param", _edit(("objects", 0, "mesh"), {"primitive": "torus",
                                                               "n_majr": 8}),
     "objects[0].mesh.n_majr", "did you mean 'n_major'"),
    ("bad-primitive-param", _edit(("objects", 0, "mesh"), {"primitive": "torus", "n_major": 2}),
     "objects[0].mesh.n_major", "integer >= 3"),
    ("huge-primitive-count", _edit(("objects", 0, "mesh"), {"primitive": "icosphere",
                                                           "subdivisions": 50}),
     "objects[0].mesh.subdivisions", "too large"),
    ("no-mesh", _edit(("objects", 0), {"material": {}}), "objects[0]", "has no 'mesh'"),
    ("no-objects", _edit(("objects",), []), "objects", "no objects"),
    ("inline-mesh-index", _edit(("objects", 0, "mesh"), {"vertices": [[0, 0, 0], [1, 0, 0],
                                                                     [0, 1, 0]],
                                                        "faces": [[0, 1, 5]]}),
     "objects[0].mesh.faces", "index 5 is out of range for 3 vertices"),
    ("inline-mesh-no-faces", _edit(("objects", 0, "mesh"), {"vertices": [[0, 0, 0]],
                                                           "faces": []}),
     "objects[0].mesh", "no faces"),
    ("mesh-file-missing", _edit(("objects", 0, "mesh"), "missing.obj"), "objects[0].mesh",
     "'missing.obj' not found"),
    ("mesh-file-no-faces", _mesh_file("empty.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n"),
     "objects[0].mesh", "no faces"),
    ("mesh-file-bad-index", _mesh_file("bad.ply", _PLY_BAD_INDEX), "objects[0].mesh",
     "face index 7 is out of range for 3 vertices"),
    ("perspective-near", _edit(("camera", "projection"), {"perspective": {"near": 0.0}}),
     "camera.projection.perspective.near", "near plane distance > 0"),
    ("projection-both", _edit(("camera", "projection"), {"perspective": {}, "ortho": {}}),
     "camera.projection", "exactly one of 'perspective' and 'ortho'"),
    ("ortho-flat", _edit(("camera", "projection"), {"ortho": {"left": 1, "right": 1}}),
     "camera.projection.ortho.right", "equals left"),
    ("view-eye-target", _edit(("camera", "view"), {"eye": [1, 2, 3], "target": [1, 2, 3]}),
     "camera.view", "eye and target are the same point"),
    ("singular-transform", _edit(("objects", 0, "transform"), [[0] * 4] * 4),
     "objects[0].transform", "singular"),
    ("flattened-transform", _edit(("objects", 0, "transform"),
                                  [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1e-13, 0], [0, 0, 0, 1]]),
     "objects[0].transform", "singular or nearly so"),
    ("views-lights-count", _edit(("views",), [{"lights": []}]), "views[0].lights",
     "one entry per light"),
    ("views-unknown-key", _edit(("views",), [{"camra": {}}]), "views[0].camra",
     "did you mean 'camera'"),
    ("top-level-list", _raw("[1, 2]"), None, "JSON object"),
    ("malformed", _raw('{\n  "width": 32,,\n}'), None, "malformed JSON at line 2, column 15"),
    ("inline-mesh-no-vertices", _edit(("objects", 0, "mesh"), {"vertices": [],
                                                              "faces": [[0, 1, 2]]}),
     "objects[0].mesh.vertices", "is empty"),
    ("duplicate-key", _raw('{"width": 32, "height": 32, "width": 16}'), None,
     "the key 'width' appears twice"),
    ("not-utf8", _raw("\udcff"), None, "not a UTF-8 text file"),
]


def make_bad(case, folder) -> str:
    """Write the bad scene of `case` into `folder` as bad.json and return its path."""
    _, edit, _, _ = case
    doc = edit(base_doc(), os.fspath(folder))
    path = os.path.join(os.fspath(folder), "bad.json")
    if isinstance(doc, str):
        with open(path, "wb") as f:
            f.write(doc.encode("utf-8", "surrogateescape"))
    else:
        write_doc(path, doc)
    return path
