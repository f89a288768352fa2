"""`difflight render` through the installed console script."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
from cli_helpers import assert_bad_input, assert_main_refuses, run_many, snapshot
from scene_cases import base_doc, write_doc

import difflight as dl
from difflight._cli import build_parser, main
from difflight._image_io import quantize
from difflight._png16 import png_header
from difflight._scene_io import read_scene_file


def _options(parser: argparse.ArgumentParser, sub: str | None = None):
    if sub is not None:
        action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = action.choices[sub]
    return [a for a in parser._actions if a.option_strings and a.dest not in ("help",)]


@pytest.fixture
def scene_dir(tmp_path):
    write_doc(tmp_path / "scene.json", base_doc())
    return tmp_path


def test_render_writes_what_difflight_renders(scene_dir):
    r8, r16 = run_many([
        ["difflight", "render", "scene.json", "-o", "out.png"],
        ["difflight", "render", "scene.json", "-o", "wide.png", "--size", "48x24", "--mode",
         "soft", "--bits", "16"],
    ], cwd=scene_dir)
    assert r8.returncode == 0, str(r8)
    assert "wrote out.png (32x32, hard" in r8.stdout
    got = dl.load_image(scene_dir / "out.png")
    assert got.shape == (32, 32, 4)
    # The same scene rendered here (float64, as the command renders) and quantised as GL
    # stores 8 bits
    want = quantize(np.asarray(dl.render(dl.load_scene(scene_dir / "scene.json"))), 8) / 255.0
    np.testing.assert_array_equal(got, want)
    assert 0.1 < got[..., 3].mean() < 0.9 and set(np.unique(got[..., 3])) <= {0.0, 1.0}

    assert r16.returncode == 0, str(r16)
    data = (scene_dir / "wide.png").read_bytes()
    assert png_header(data)["bit_depth"] == 16
    wide = dl.load_image(scene_dir / "wide.png")
    assert wide.shape == (24, 48, 4)
    alpha = wide[..., 3]
    assert np.any((alpha > 0.01) & (alpha < 0.99))     # soft coverage at the silhouette
    # float64: in float32 a soft render's K candidates could differ where two faces' keys
    # are within rounding (fit-material computes in float64)
    wide_scene = read_scene_file(scene_dir / "scene.json",
                                 {"raster": {"mode": "soft"}, "width": 48, "height": 24}).scene
    want16 = quantize(np.asarray(dl.render(wide_scene)), 16)
    np.testing.assert_array_equal(np.round(wide * 65535), want16)
    assert json.loads((scene_dir / "scene.json").read_text()) == base_doc()   # input as it was


def test_help_lists_every_option_with_its_default():
    top, sub = run_many([["difflight", "--help"], ["difflight", "render", "--help"]])
    assert top.returncode == 0 and "render" in top.stdout
    assert sub.returncode == 0
    text = " ".join(sub.stdout.split())
    for action in _options(build_parser(), "render"):
        assert action.option_strings[-1] in text, action.option_strings
        i = text.index(action.option_strings[-1] + " ")
        help_start = text.index(" ".join(action.help.split())[:30], i)
        after = text[help_start: help_start + len(action.help) + 80]
        assert "(default:" in after or "(required)" in after, action.option_strings


@pytest.fixture
def bad_dir(scene_dir):
    d = scene_dir
    (d / "broken.json").write_text('{"width": 32,\n "height": }')
    write_doc(d / "unknown.json", {**base_doc(), "hieght": 3})
    doc = base_doc()
    doc["objects"][0]["material"]["shininess"] = 500
    write_doc(d / "range.json", doc)
    doc = base_doc()
    doc["objects"][0]["mesh"] = "flat.obj"
    (d / "flat.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    write_doc(d / "nofaces.json", doc)
    return d


BAD_RENDER_CASES = [   # through the installed command
    (["scene.json", "-o", "scene.json"], ["scene.json", "would overwrite the input"]),
    (["missing.json", "-o", "x.png"], ["missing.json", "not found"]),
    (["broken.json", "-o", "x.png"], ["broken.json", "line 2, column 12"]),
    (["range.json", "-o", "x.png"], ["range.json", "objects[0].material.shininess",
                                     "[0, 128]"]),
    (["nofaces.json", "-o", "x.png"], ["nofaces.json", "objects[0].mesh", "no faces"]),
]

MORE_BAD_RENDER_CASES = [   # in this process, through main()
    (["unknown.json", "-o", "x.png"], ["unknown.json", "hieght", "did you mean 'height'"]),
    (["scene.json", "-o", "flat.obj"], ["flat.obj", "cannot write .obj"]),
    (["scene.json", "-o", "x.jpg"], ["x.jpg", "cannot write .jpg"]),
    (["scene.json", "-o", "x.exr", "--bits", "16"], ["--bits 16 needs a PNG"]),
    (["scene.json", "-o", "nowhere/x.png"], ["does not exist", "create it first"]),
    (["scene.json", "-o", "x.png", "--size", "big"], ["--size", "WIDTHxHEIGHT"]),
    (["scene.json", "-o", "x.png", "--size", "0x4"], ["--size", "WIDTHxHEIGHT"]),
    (["scene.json", "-o", "x.png", "--size", "20000x1"], ["--size", "too large", "16384"]),
    (["scene.json", "-o", "x.png", "--mode", "fuzzy"], ["--mode", "invalid choice"]),
    (["scene.json"], ["-o/--out"]),
    ([".", "-o", "x.png"], ["is a folder"]),
]


def test_bad_input_is_one_line_and_writes_nothing(bad_dir):
    before = snapshot(bad_dir)
    runs = run_many([["difflight", "render", *args] for args, _ in BAD_RENDER_CASES],
                    cwd=bad_dir)
    for r, (_, words) in zip(runs, BAD_RENDER_CASES, strict=True):
        assert_bad_input(r, *words)
    assert snapshot(bad_dir) == before


@pytest.mark.parametrize("args,words", MORE_BAD_RENDER_CASES,
                         ids=[" ".join(a) for a, _ in MORE_BAD_RENDER_CASES])
def test_more_bad_input(args, words, bad_dir, capsys, monkeypatch):
    monkeypatch.chdir(bad_dir)
    before = snapshot(bad_dir)
    assert_main_refuses(main, ["render", *args], capsys, *words)
    assert snapshot(bad_dir) == before
