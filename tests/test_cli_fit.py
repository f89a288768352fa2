"""`fit-material` through the installed console script: render -> fit round trip, views, the
demo, --help, exit codes and every kind of bad input."""

from __future__ import annotations

import inspect
import json
import os
import shutil

import numpy as np
import pytest
from cli_helpers import assert_bad_input, assert_main_refuses, run, run_many, snapshot
from scene_cases import BAD_SCENES, START_MATERIAL, base_doc, make_bad, write_doc

import difflight as dl
import fitting
from difflight._image_io import srgb_to_linear
from fitting._cli import DEFAULT_FREE as CLI_DEFAULT_FREE
from fitting._cli import DEFAULTS, build_parser, main
from fitting._demo import DEMO_SCENE, DEMO_TARGET, DEMO_TRUTH

OUTPUTS = ["--out", "fitted.json", "--report", "report.json", "--render", "fitted.png",
           "--residual", "residual.png", "--plot", "convergence.png"]


def _start_doc() -> dict:
    doc = base_doc()
    doc["objects"][0]["material"] = dict(START_MATERIAL)
    return doc


def _rgb(v):
    return np.asarray(v, float)[:3]


@pytest.fixture(scope="module")
def fit_dir(tmp_path_factory):
    """truth.json rendered by `difflight render` into 16- and 8-bit targets; start.json."""
    d = tmp_path_factory.mktemp("fit")
    write_doc(d / "truth.json", base_doc())
    write_doc(d / "start.json", _start_doc())
    runs = run_many([["difflight", "render", "truth.json", "-o", "target16.png", "--bits", "16"],
                     ["difflight", "render", "truth.json", "-o", "target.png"]], cwd=d)
    for r in runs:
        assert r.returncode == 0, str(r)
    return d


def test_render_then_fit_recovers_the_material(fit_dir):
    d = fit_dir
    r, short = run_many([
        ["fit-material", "start.json", "target16.png", *OUTPUTS],
        ["fit-material", "start.json", "target16.png", "--max-steps", "1", "--out",
         "short.json", "--report", "short_report.json"],
    ], cwd=d)
    assert r.returncode == 0, str(r)
    truth = base_doc()["objects"][0]["material"]
    fitted_doc = json.loads((d / "fitted.json").read_text())
    got = fitted_doc["objects"][0]["material"]
    for k in ("ambient", "diffuse", "specular"):
        np.testing.assert_allclose(_rgb(got[k]), _rgb(truth[k]), rtol=1e-3, err_msg=k)
        assert got[k][3] == START_MATERIAL[k][3]             # alpha is held
    np.testing.assert_allclose(got["shininess"], truth["shininess"], rtol=1e-3)
    # Everything that was not fitted is written back as the start file had it.
    start = _start_doc()
    fitted_doc["objects"][0]["material"] = start["objects"][0]["material"]
    assert fitted_doc == start
    report = json.loads((d / "report.json").read_text())
    assert report["exit_code"] == 0 and report["converged"] is True
    assert report["result"] == "converged" and report["solver"] == "lm"
    names = [p["name"] for p in report["parameters"]]
    assert names[0] == "objects[0].material.ambient.r" and len(names) == 10
    for p in report["parameters"]:
        assert 0 < p["stderr"] < 1e-3 and p["undetermined"] is False
        assert abs(p["value"] - p["start"]) > 0                # it moved from the start
    assert len(report["history"]) == report["steps"] > 0
    assert report["compile_time"] > 0 and report["solve_time"] > 0
    assert report["rms"] < 1e-4
    img = dl.load_image(d / "fitted.png")
    target = dl.load_image(d / "target16.png")
    assert np.abs(img - target).max() <= 1 / 255 + 1e-9      # an 8-bit render of the fit
    res = dl.load_image(d / "residual.png")
    np.testing.assert_array_equal(res[..., 3], target[..., 3] > 0)  # alpha = fitted pixels
    assert (d / "convergence.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # The table on stdout, progress on stderr.
    for col in ("parameter", "start", "fitted", "std. error", "bound", "RMS", "compile"):
        assert col in r.stdout, col
    assert "objects[0].material.shininess" in r.stdout and "[0, 128]" in r.stdout
    assert "fit: step" in r.stderr and "loss" in r.stderr
    # One step cannot converge: exit 1, the best result is still written, and it says so.
    assert short.returncode == 1, str(short)
    assert "did not converge" in short.stdout
    rep = json.loads((d / "short_report.json").read_text())
    assert rep["exit_code"] == 1 and rep["converged"] is False and rep["steps"] == 1
    assert dl.load_scene(d / "short.json").objects[0].material.shininess != 10.0


def test_views_and_masks_are_read_as_documented(fit_dir, tmp_path, monkeypatch):
    """Which scene, target and mask each view gets (no fit is run)."""
    from fitting._cli import Job

    monkeypatch.chdir(tmp_path)
    shutil.copy(fit_dir / "target.png", "t.png")
    side = {"eye": [3.0, 0.0, 1.0], "target": [0.0, 0.0, 0.0], "up": [0.0, 0.0, 1.0]}
    doc = _start_doc()
    doc["views"] = [{}, {"camera": {"view": side}}]
    write_doc("views.json", doc)
    write_doc("a.json", _start_doc())
    mask = np.zeros((32, 32, 4))
    mask[:16] = 1.0
    dl.save_image("half.png", mask)
    job = Job(build_parser().parse_args(["views.json", "t.png", "t.png", "a.json", "t.png",
                                         "--out", "f.json", "--mask", "half.png"]))
    assert [v[1:] for v in job.views] == [("views.json", "t.png"), ("views.json", "t.png"),
                                          ("a.json", "t.png")]
    np.testing.assert_allclose(job.views[1][0].camera.view,
                               dl.look_at([3.0, 0, 1], [0.0, 0, 0], [0.0, 0, 1]), atol=1e-15)
    np.testing.assert_array_equal(job.views[2][0].camera.view, job.views[0][0].camera.view)
    alpha = dl.load_image("t.png")[..., 3] > 0
    assert 0 < alpha.mean() < 1
    for m in job.masks:                           # the target's alpha, and the --mask
        np.testing.assert_array_equal(m, alpha & (np.arange(32) < 16)[:, None])
    job = Job(build_parser().parse_args(["a.json", "t.png", "--out", "f.json",
                                         "--no-alpha-mask"]))
    assert job.masks == [None]
    raw = dl.load_image("t.png")
    np.testing.assert_array_equal(job.targets[0], raw)       # 8 bit: q / 255, no gamma
    job = Job(build_parser().parse_args(["a.json", "t.png", "--out", "f.json", "--srgb"]))
    np.testing.assert_allclose(job.targets[0][..., :3], srgb_to_linear(raw[..., :3]))
    np.testing.assert_array_equal(job.targets[0][..., 3], raw[..., 3])
    assert job.free == CLI_DEFAULT_FREE and len(job.params) == 4


@pytest.mark.slow
def test_views_in_one_file_and_one_file_per_view(fit_dir, tmp_path):
    """Two cameras, fitted together: a views list, and two scene files; same answer."""
    d = tmp_path
    truth = base_doc()
    side = {"eye": [3.0, 0.0, 1.0], "target": [0.0, 0.0, 0.0], "up": [0.0, 0.0, 1.0]}
    truth_side = base_doc()
    truth_side["camera"]["view"] = side
    write_doc(d / "truth.json", truth)
    write_doc(d / "truth_side.json", truth_side)
    views = _start_doc()
    views["views"] = [{}, {"camera": {"view": side}}]
    write_doc(d / "views.json", views)
    side_start = _start_doc()
    side_start["camera"]["view"] = side
    write_doc(d / "a.json", _start_doc())
    write_doc(d / "b.json", side_start)
    for r in run_many([["difflight", "render", "truth.json", "-o", "a.png", "--bits", "16"],
                       ["difflight", "render", "truth_side.json", "-o", "b.png", "--bits", "16"]],
                      cwd=d):
        assert r.returncode == 0, str(r)
    one, two = run_many([
        ["fit-material", "views.json", "a.png", "b.png", "--out", "fit1.json", "--render",
         "fit1.png", "--report", "r1.json"],
        ["fit-material", "a.json", "a.png", "b.json", "b.png", "--out", "fit2.json",
         "--report", "r2.json"],
    ], cwd=d)
    assert one.returncode == 0, str(one)
    assert two.returncode == 0, str(two)
    m1 = json.loads((d / "fit1.json").read_text())["objects"][0]["material"]
    m2 = json.loads((d / "fit2.json").read_text())["objects"][0]["material"]
    want = truth["objects"][0]["material"]
    for m in (m1, m2):
        for k in ("ambient", "diffuse", "specular"):
            np.testing.assert_allclose(_rgb(m[k]), _rgb(want[k]), rtol=1e-3)
        np.testing.assert_allclose(m["shininess"], want["shininess"], rtol=1e-3)
    assert json.loads((d / "fit1.json").read_text())["views"] == views["views"]
    r1 = json.loads((d / "r1.json").read_text())
    assert r1["targets"] == ["a.png", "b.png"] and r1["n_residuals"] > 0
    a = dl.load_image(d / "fit1-0.png")
    b = dl.load_image(d / "fit1-1.png")
    assert np.abs(a - dl.load_image(d / "a.png")).max() <= 1 / 255 + 1e-9
    assert np.abs(b - dl.load_image(d / "b.png")).max() <= 1 / 255 + 1e-9
    assert not os.path.exists(d / "fit1.png")


def test_demo_runs_end_to_end_in_under_a_minute(tmp_path):
    r = run(["fit-material", "--demo", "out"], cwd=tmp_path)
    assert r.returncode == 0, str(r)
    assert r.seconds < 60, f"the demo took {r.seconds:.1f} s"
    files = sorted(os.listdir(tmp_path / "out"))
    assert files == [".fit-material-demo", "convergence.png", "fitted.json", "fitted.png",
                     "report.json", "residual.png", "scene.json", "target.png"]
    truth = json.loads(open(DEMO_TRUTH).read())["objects"][0]["material"]
    got = json.loads((tmp_path / "out" / "fitted.json").read_text())["objects"][0]["material"]
    # An 8-bit target: flat regions round the same way, so the colours carry up to about
    # half a level over the term's light (0.2 for the ambient term) of bias.
    for k in ("ambient", "diffuse", "specular"):
        np.testing.assert_allclose(_rgb(got[k]), _rgb(truth[k]), atol=0.01, err_msg=k)
    np.testing.assert_allclose(got["shininess"], truth["shininess"], atol=1.0)
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["converged"] and report["rms"] < 1 / 255
    assert "fit-material out/scene.json out/target.png --out out/fitted.json" in r.stderr


def test_the_demo_replaces_nothing_of_the_users(tmp_path, capsys, monkeypatch):
    """A folder with the user's files, or a demo folder whose scene the user edited, is
    refused before anything is written (the demo replaced a scene.json it found, then
    refused its own arguments); an earlier demo's folder is taken again."""
    from fitting._cli import main
    from fitting._demo import MARKER, _check_folder

    monkeypatch.chdir(tmp_path)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "scene.json").write_text('{"mine": 1}')
    before = snapshot(tmp_path)
    assert_main_refuses(main, ["--demo", "mine"], capsys, "mine", "is not a folder of an "
                        "earlier demo", "give a new or empty folder")
    assert_main_refuses(main, ["--demo", "mine", "--out", "mine/target.png"], capsys, "mine")
    assert snapshot(tmp_path) == before
    demo = tmp_path / "demo"
    demo.mkdir()
    (demo / MARKER).write_text("")
    shutil.copyfile(DEMO_SCENE, demo / "scene.json")
    shutil.copyfile(DEMO_TARGET, demo / "target.png")
    copies = {str(demo / "scene.json"): DEMO_SCENE, str(demo / "target.png"): DEMO_TARGET}
    _check_folder(str(demo), copies)                 # an earlier demo's: taken
    (demo / "scene.json").write_text('{"edited": 1}')
    with pytest.raises(Exception, match="differs from the demo's own file"):
        _check_folder(str(demo), copies)


def test_the_demo_with_a_bad_option_writes_nothing(tmp_path, capsys, monkeypatch):
    """The demo copied its scene and target into the folder, then refused a bad option with
    "nothing written"; the copies (and a folder it made) are now removed again, and an
    earlier demo's folder is left as it was."""
    from fitting._cli import main
    from fitting._demo import MARKER

    monkeypatch.chdir(tmp_path)
    for bad in (["--plot", "conv.gif"], ["--free", "material.difuse"],
                ["--mask", "missing.png"]):
        assert_main_refuses(main, ["--demo", "new", *bad], capsys)
        assert os.listdir(tmp_path) == []
    old = tmp_path / "old"
    old.mkdir()
    (old / MARKER).write_text("")
    shutil.copyfile(DEMO_SCENE, old / "scene.json")
    before = snapshot(tmp_path)
    assert_main_refuses(main, ["--demo", "old", "--plot", "conv.gif"], capsys)
    after = snapshot(tmp_path)
    assert after.keys() == before.keys()          # (the demo rewrites its own marker's text)
    assert {k: v for k, v in after.items() if MARKER not in k} == {
        k: v for k, v in before.items() if MARKER not in k}


def test_the_demos_same_as_line_repeats_the_options_given():
    """It printed only the inputs and outputs: `--demo --solver adam` was not 'the same as'
    the command it showed."""
    from fitting._cli import build_parser
    from fitting._demo import _other_options

    args = build_parser().parse_args(["--demo", "--solver", "adam", "--free", "k_d", "k_s",
                                      "--mask", "a.png", "--mask", "b.png", "--srgb"])
    assert _other_options(args) == (" --free k_d k_s --solver adam --srgb --mask a.png "
                                    "--mask b.png")
    assert _other_options(build_parser().parse_args(["--demo"])) == ""


def test_the_bundled_target_is_a_render_of_the_bundled_truth():
    want = dl.render(dl.load_scene(DEMO_TRUTH))
    got = dl.load_image(DEMO_TARGET)
    diff = np.abs(got - np.asarray(dl._image_io.quantize(np.asarray(want), 8)) / 255.0)
    assert diff.max() <= 1 / 255 + 1e-12 and np.mean(diff == 0) > 0.99
    start, truth = dl.load_scene(DEMO_SCENE), dl.load_scene(DEMO_TRUTH)
    assert start.width == truth.width == 48              # small: the demo is quick
    assert not np.allclose(start.objects[0].material.diffuse, truth.objects[0].material.diffuse)


def test_help_lists_every_option_with_its_default():
    r = run(["fit-material", "--help"])
    assert r.returncode == 0
    text = " ".join(r.stdout.split())
    for action in build_parser()._actions:
        if not action.option_strings or action.dest == "help":
            continue
        opt = action.option_strings[-1]
        assert opt in text, opt
        start = text.index(" ".join(action.help.split())[:30])
        after = text[start: start + len(action.help) + 120]
        assert "(default:" in after or "(required" in after, opt
    for word in ("lm", "gn", "dogleg", "bfgs", "adam", "Exit codes", "--demo"):
        assert word in text


def test_cli_defaults_are_fits_defaults():
    sig = inspect.signature(fitting.fit).parameters
    for k, v in DEFAULTS.items():
        if k in ("rtol", "atol"):   # fit's follow the dtype; the CLI fits in float64
            from fitting._fit import default_tolerances
            scene64 = dl.Scene(objects=[dl.Object(dl.cube())], lights=[dl.Light.light0()],
                               camera=dl.Camera.look_at((0.0, -3.0, 2.0)))
            assert sig[k].default is None
            assert default_tolerances(scene64, None, None) == (v, v), k
            continue
        assert sig[k].default == pytest.approx(v), k
    assert sig["solver"].default == "lm"
    assert tuple(fitting.DEFAULT_FREE) == CLI_DEFAULT_FREE
    assert tuple(build_parser()._option_string_actions["--solver"].choices) == \
        tuple(fitting.SOLVERS)


# --- bad input ---------------------------------------------------------------------------------

@pytest.fixture
def bad_dir(fit_dir, tmp_path):
    d = tmp_path
    shutil.copy(fit_dir / "target.png", d / "target.png")
    write_doc(d / "start.json", _start_doc())
    (d / "notimage.png").write_text("this is not an image")
    dl.save_image(d / "black.png", np.zeros((32, 32, 4)))
    small = _start_doc()
    small["width"], small["height"] = 16, 8
    write_doc(d / "small.json", small)
    views = _start_doc()
    views["views"] = [{}, {"camera": {"view": {"eye": [3, 0, 1], "target": [0, 0, 0],
                                              "up": [0, 0, 1]}}}]
    write_doc(d / "views.json", views)
    shared = _start_doc()
    shared["views"] = [{"lights": [{"diffuse": [0.5, 0.5, 0.5, 1]}]}]
    write_doc(d / "shared.json", shared)
    two = _start_doc()
    two["objects"] = two["objects"] * 2
    write_doc(d / "two.json", two)
    (d / "sub").mkdir()
    alpha = np.asarray(dl.load_image(d / "target.png"))[..., 3]
    dl.save_image(d / "bgmask.png", np.repeat((alpha == 0)[..., None], 4, axis=-1) * 1.0)
    (d / "broken.json").write_text('{\n  "width": 32\n  "height": 32\n}')
    for name, edit in (("unknown", ("widht", 32)), ("wrongtype", ("height", [32])),
                       ("nan", None)):
        doc = _start_doc()
        if edit:
            doc[edit[0]] = edit[1]
            write_doc(d / f"{name}.json", doc)
        else:
            write_doc(d / f"{name}.json", json.dumps(doc).replace('"shininess": 10.0',
                                                                  '"shininess": NaN'))
    for case_id in ("wrong-shape-colour", "range-cutoff", "mesh-file-no-faces",
                    "inline-mesh-index", "mesh-file-bad-index"):
        case = next(c for c in BAD_SCENES if c[0] == case_id)
        sub = d / case_id
        sub.mkdir()
        make_bad(case, sub)
    return d


# One case per kind of bad input the issue names, through the installed command.
BAD_FIT_CASES = [
    # (arguments, words the one line must contain)
    (["missing.json", "target.png", "--out", "f.json"], ["missing.json", "not found"]),
    (["start.json", "sub/", "--out", "f.json"], ["sub/", "is a folder"]),
    (["start.json", "nothere.png", "--out", "f.json"], ["nothere.png", "not found"]),
    (["start.json", "notimage.png", "--out", "f.json"], ["notimage.png", "not a readable image"]),
    (["small.json", "target.png", "--out", "f.json"],
     ["target.png", "32x32", "16x8", "width x height"]),
    (["broken.json", "target.png", "--out", "f.json"],
     ["broken.json", "malformed JSON at line 3, column 3"]),
    (["unknown.json", "target.png", "--out", "f.json"],
     ["unknown.json", "widht", "did you mean 'width'"]),
    (["wrongtype.json", "target.png", "--out", "f.json"],
     ["wrongtype.json", "height", "expected an integer"]),
    (["wrong-shape-colour/bad.json", "target.png", "--out", "f.json"],
     ["objects[0].material.diffuse", "list of 4"]),
    (["range-cutoff/bad.json", "target.png", "--out", "f.json"],
     ["lights[0].spot_cutoff", "[0, 90] or exactly 180"]),
    (["nan.json", "target.png", "--out", "f.json"],
     ["nan.json", "objects[0].material.shininess", "not a finite number"]),
    (["start.json", "target.png", "--out", "f.json", "--free", "material.difuse"],
     ["--free", "unknown free parameter 'material.difuse'", "valid paths:",
      "objects[0].material.diffuse", "lights[0].position"]),
    (["mesh-file-no-faces/bad.json", "target.png", "--out", "f.json"],
     ["objects[0].mesh", "'empty.obj' has no faces"]),
    (["mesh-file-bad-index/bad.json", "target.png", "--out", "f.json"],
     ["objects[0].mesh", "face index 7 is out of range"]),
    (["start.json", "target.png", "--out", "start.json"],
     ["--out would overwrite the input", "start.json"]),
    # found while the fit prepares (after the progress began: it printed a line before them)
    (["start.json", "target.png", "--out", "f.json", "--free", "lights[0].spot_cutoff"],
     ["lights[0].spot_cutoff is 180", "not a spot", "e.g. 45 degrees"]),
    (["start.json", "target.png", "--mask", "bgmask.png", "--no-alpha-mask", "--out", "f.json"],
     ["keep only pixels no object covers", "unmask"]),
]

# The command's own checks of arguments, views and outputs, run in this process (main()).
MORE_BAD_CASES = [
    (["--free", "material.diffuse", "start.json", "target.png", "--out", "f.json"],
     ["--free took start.json target.png as parameter paths", "put --free after"]),
    (["start.json", "target.png", "--out", "f.png"], ["--out is written as JSON", ".json"]),
    (["start.json", "target.png", "--out", "f.json", "--report", "r.txt"],
     ["--report is written as JSON"]),
    (["sub", "target.png", "--out", "f.json"], ["first input must be a scene file"]),
    (["start.json", "target.png", "two.json", "target.png", "--out", "f.json"],
     ["two.json", "has 2 objects but start.json has 1", "same objects"]),
    (["start.json", "target.png", "--out", "f.json", "--max-steps", "3000000000"],
     ["--max-steps", "too large"]),
    (["inline-mesh-index/bad.json", "target.png", "--out", "f.json"],
     ["objects[0].mesh.faces", "out of range"]),
    (["start.json", "target.png", "--out", "f.json", "--render", "target.png"],
     ["--render would overwrite the input", "target.png"]),
    (["start.json", "target.png", "--out", "f.json", "--report", "f.json"],
     ["--report and --out name the same file"]),
    (["start.json", "target.png", "--out", "f.json", "--plot", "start.json"],
     ["--plot would overwrite the input"]),
    (["start.json", "target.png", "--out", "f.json", "--plot", "p.gif"], ["--plot must be"]),
    (["start.json", "target.png", "--out", "f.json", "--residual", "r.json"],
     ["--residual must be a .png"]),
    (["start.json", "target.png", "--out", "nowhere/f.json"], ["does not exist"]),
    (["start.json", "target.png", "--out", "sub"], ["--out is a folder"]),
    (["start.json", "target.png"], ["--out", "give --out FITTED.json"]),
    ([], ["no --out given"]),
    (["--out", "f.json"], ["no scene and target given", "--demo"]),
    (["start.json", "--out", "f.json"], ["start.json", "no target image follows"]),
    (["views.json", "target.png", "--out", "f.json"],
     ["views.json", "has 2 views but 1 target images"]),
    (["start.json", "target.png", "--out", "f.json", "--mask", "target.png", "--mask",
      "target.png"], ["--mask", "2 --mask images for 1 views"]),
    (["start.json", "target.png", "--out", "f.json", "--mask", "notimage.png"],
     ["notimage.png", "not a readable image"]),
    (["start.json", "target.png", "--out", "f.json", "--mask", "black.png"],
     ["target.png", "every pixel of this target is masked out"]),
    (["shared.json", "target.png", "--out", "f.json", "--free", "lights[0].diffuse"],
     ["shared.json", "views[0]", "sets lights[0].diffuse, which is free"]),
    (["start.json", "target.png", "--out", "f.json", "--free", "lights[3].diffuse"],
     ["--free", "lights[3] does not exist"]),
    (["start.json", "target.png", "--out", "f.json", "--solver", "newton"],
     ["--solver", "invalid choice"]),
    (["start.json", "target.png", "--out", "f.json", "--max-steps", "0"],
     ["--max-steps", "must be >= 1"]),
    (["start.json", "target.png", "--out", "f.json", "--rtol", "nan"],
     ["--rtol", "finite number > 0"]),
    (["--demo", "x", "start.json"], ["--demo", "takes no scene or target"]),
    (["--demo", "start.json"], ["--demo", "exists and is not a folder"]),
]


# the cases run through the installed console script too (each pays JAX's start-up, ~3 s)
_SUBPROCESS = (0, 3, 5, 9, 13, 14)


def test_bad_input_is_one_line_and_writes_nothing(bad_dir):
    cases = [BAD_FIT_CASES[i] for i in _SUBPROCESS]
    before = snapshot(bad_dir)
    runs = run_many([["fit-material", *args] for args, _ in cases], cwd=bad_dir)
    for r, (_, words) in zip(runs, cases, strict=True):
        assert_bad_input(r, *words)
    assert snapshot(bad_dir) == before          # inputs untouched, nothing written


def test_bad_input_in_process(bad_dir, capsys, monkeypatch):
    """Every case of BAD_FIT_CASES through `main()` in this process (the same checks)."""
    monkeypatch.chdir(bad_dir)
    before = snapshot(bad_dir)
    for args, words in BAD_FIT_CASES:
        assert_main_refuses(main, args, capsys, *words)
    assert snapshot(bad_dir) == before


@pytest.mark.parametrize("args,words", MORE_BAD_CASES,
                         ids=[" ".join(a) or "no-args" for a, _ in MORE_BAD_CASES])
def test_more_bad_input(args, words, bad_dir, capsys, monkeypatch):
    monkeypatch.chdir(bad_dir)
    before = snapshot(bad_dir)
    assert_main_refuses(main, args, capsys, *words)
    assert snapshot(bad_dir) == before
    assert not os.path.exists(bad_dir / "x")    # not even the demo folder


@pytest.mark.slow
@pytest.mark.parametrize("case", BAD_SCENES, ids=[c[0] for c in BAD_SCENES])
def test_every_bad_scene_through_the_command(case, fit_dir, tmp_path):
    _, _, key, words = case
    make_bad(case, tmp_path)
    shutil.copy(fit_dir / "target.png", tmp_path / "target.png")
    before = snapshot(tmp_path)
    r = run(["fit-material", "bad.json", "target.png", "--out", "f.json"], cwd=tmp_path)
    assert_bad_input(r, "bad.json", words, *([key] if key else []))
    assert snapshot(tmp_path) == before


def test_progress_in_a_log_and_on_a_terminal():
    import io

    from rich.console import Console

    from fitting._progress import FitProgress

    buf = io.StringIO()
    with FitProgress(50, console=Console(file=buf, force_terminal=False, width=100),
                     min_interval=3600) as p:
        for k in range(1, 21):
            p(k, 1.0 / k, 0.01 * k)
    lines = buf.getvalue().splitlines()
    assert lines[0] == "fit: compiling ..."       # no clock: it would say 0.0 s in a log
    assert len(lines) == 3 and "step 1/50" in lines[1] and "loss 1 " in lines[1]
    assert "s after the start: compiling)" in lines[1]       # how long the phase took
    assert "after the start" not in lines[2]
    assert "step 20/50" in lines[2] and "loss 0.05" in lines[2] and "elapsed 0.20 s" in lines[2]
    buf = io.StringIO()
    with FitProgress(50, console=Console(file=buf, force_terminal=True, width=100)) as p:
        for k in range(1, 4):
            p(k, 1.0 / k, 0.01 * k)
    assert p.live and p.calls == 3 and "step 3/50" in buf.getvalue()


def test_an_exr_output_without_a_backend_is_refused_before_the_fit(bad_dir, capsys,
                                                                   monkeypatch):
    """Before, the fit ran, fitted.json was written, then save_image raised a traceback
    (exit 1, which reads as 'did not converge')."""
    import difflight._image_io as io
    from difflight._cli import main as render_main
    from fitting._cli import main

    monkeypatch.chdir(bad_dir)
    monkeypatch.setattr(io, "exr_writable", lambda: False)
    before = snapshot(bad_dir)
    assert_main_refuses(main, ["start.json", "target.png", "--out", "f.json", "--render",
                               "f.exr"], capsys, "f.exr", "--render: cannot write EXR",
                        "OPENCV_IO_ENABLE_OPENEXR")
    assert_main_refuses(render_main, ["render", "start.json", "-o", "f.exr"], capsys,
                        "f.exr", "cannot write EXR")
    assert snapshot(bad_dir) == before


@pytest.mark.slow
def test_ctrl_c_during_a_fit_stops_at_once_and_writes_nothing(tmp_path):
    """A fit is one XLA program, and Ctrl-C in the thread running it acted only when the
    whole solve returned (a 40,000-step Adam fit ran on for 91 s after the signal)."""
    import signal
    import subprocess
    import sys
    import threading
    import time

    shutil.copyfile(DEMO_SCENE, tmp_path / "scene.json")
    shutil.copyfile(DEMO_TARGET, tmp_path / "target.png")
    (tmp_path / "fitted.json").write_text("the user's\n")
    before = snapshot(tmp_path)
    # The console script's `main`, with Python's Ctrl-C handler put back first: a child of an
    # xdist worker may inherit an ignored SIGINT, and Python then installs no handler (a
    # preexec_fn would do it too, but forks a process that runs JAX's threads)
    boot = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
            "from fitting._cli import main; sys.exit(main(sys.argv[1:]))")
    cmd = [sys.executable, "-c", boot, "scene.json", "target.png", "--out", "fitted.json",
           "--report", "report.json", "--solver", "adam", "--max-steps", "1000000",
           "--rtol", "1e-30", "--atol", "1e-30"]
    p = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(p.stderr.readline, "")),
                              daemon=True)
    reader.start()
    t0 = time.monotonic()
    # wait for the solve itself (the progress counts steps after the compile)
    while not any("step" in ln for ln in lines) and time.monotonic() - t0 < 240:
        assert p.poll() is None, "".join(lines)
        time.sleep(0.2)
    assert any("step" in ln for ln in lines), "".join(lines)
    t_sig = time.monotonic()
    p.send_signal(signal.SIGINT)
    rc = p.wait(timeout=120)
    waited = time.monotonic() - t_sig
    reader.join(5)
    assert rc == 130, "".join(lines)
    assert waited < 10, f"exited {waited:.1f} s after Ctrl-C"
    assert lines[-1].strip() == "fit-material: interrupted", lines[-3:]
    assert snapshot(tmp_path) == before
