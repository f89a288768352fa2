"""`fit-material --demo`: the bundled example, and how its files were made.

The example lives inside the package (`fitting/examples/`):

- `demo_truth.json`: a 48 x 48 torus under one point light with a plastic-like material
  (k_a, k_d, k_s, shininess = 40), rasterised in hard mode, Phong shading;
- `demo_target.png`: its render (8 bit, as a GL framebuffer stores it; alpha = coverage);
- `demo_scene.json`: the same scene with GL's default material and a little specular, the
  start of the fit.

`fit-material --demo [FOLDER]` copies the start scene and the target into FOLDER (default
`./difflight-demo/`; a new or empty folder, or one an earlier demo made, marked by the file
`.fit-material-demo`: nothing of the user's is replaced) and runs the same fit as

    fit-material FOLDER/scene.json FOLDER/target.png --out FOLDER/fitted.json
        --report FOLDER/report.json --render FOLDER/fitted.png
        --residual FOLDER/residual.png --plot FOLDER/convergence.png

`python -m fitting._demo` re-renders `demo_target.png` from `demo_truth.json`.
"""

from __future__ import annotations

import contextlib
import os
import shutil

from difflight._errors import UserError

__all__ = ["EXAMPLES", "DEMO_SCENE", "DEMO_TRUTH", "DEMO_TARGET", "prepare_demo",
           "render_demo_target"]

EXAMPLES = os.path.join(os.path.dirname(os.path.abspath(__file__)), "examples")
DEMO_SCENE = os.path.join(EXAMPLES, "demo_scene.json")
DEMO_TRUTH = os.path.join(EXAMPLES, "demo_truth.json")
DEMO_TARGET = os.path.join(EXAMPLES, "demo_target.png")

# Output option -> file name inside the demo folder.
DEMO_OUTPUTS = {"out": "fitted.json", "report": "report.json", "render": "fitted.png",
                "residual": "residual.png", "plot": "convergence.png"}


MARKER = ".fit-material-demo"


def _same_bytes(a: str, b: str) -> bool:
    with open(a, "rb") as fa, open(b, "rb") as fb:
        return fa.read() == fb.read()


def _check_folder(folder: str, copies: dict) -> None:
    """Refuse a folder of the user's: one that has files but is not a demo folder (no
    MARKER), or a demo folder whose scene or target the user changed. (Before, the demo
    replaced a scene.json it found, and then refused its own arguments.)"""
    if not os.path.isdir(folder) or not os.listdir(folder):
        return
    if not os.path.isfile(os.path.join(folder, MARKER)):
        raise UserError("the folder has files and is not a folder of an earlier demo; the demo "
                        "writes scene.json, target.png, " + ", ".join(DEMO_OUTPUTS.values())
                        + " there", file=folder, key="--demo",
                        fix="give a new or empty folder")
    for dst, src in copies.items():
        if os.path.exists(dst) and not (os.path.isfile(dst) and _same_bytes(dst, src)):
            raise UserError("differs from the demo's own file, which would replace it",
                            file=dst, key="--demo", fix="move it away or give a new folder")


def prepare_demo(args):
    """Copy the example into `args.demo` and point the inputs and outputs of `args` there.
    Returns `(undo, note)`: `undo()` removes what the copy created (for the caller to call
    when the other options turn out bad: nothing may be left written then), `note` the
    "same as" line to print once they are good."""
    if args.inputs:
        raise UserError("--demo fits the bundled example and takes no scene or target",
                        key="--demo", fix="drop " + " ".join(args.inputs))
    folder = args.demo
    if os.path.exists(folder) and not os.path.isdir(folder):
        raise UserError("exists and is not a folder", file=folder, key="--demo",
                        fix="give another folder name")
    for path in (DEMO_SCENE, DEMO_TARGET):
        if not os.path.isfile(path):  # pragma: no cover - a broken installation
            raise UserError("the bundled example is missing from the installation",
                            file=path, fix="reinstall difflight")
    scene, target = os.path.join(folder, "scene.json"), os.path.join(folder, "target.png")
    _check_folder(folder, {scene: DEMO_SCENE, target: DEMO_TARGET})
    marker = os.path.join(folder, MARKER)
    new_folder = not os.path.isdir(folder)
    new_files = [p for p in (scene, target, marker) if not os.path.exists(p)]

    def undo():
        for p in new_files:
            with contextlib.suppress(OSError):
                os.remove(p)
        if new_folder:
            with contextlib.suppress(OSError):
                os.rmdir(folder)

    try:
        os.makedirs(folder, exist_ok=True)
        shutil.copyfile(DEMO_SCENE, scene)
        shutil.copyfile(DEMO_TARGET, target)
        with open(marker, "w") as f:
            f.write("made by fit-material --demo: its files here are rewritten by the next "
                    "run\n")
    except OSError as e:
        undo()
        raise UserError(f"cannot write the demo folder ({e.strerror})", file=folder,
                        fix="give a folder you can write to") from None
    args.inputs = [scene, target]
    for opt, name in DEMO_OUTPUTS.items():
        if getattr(args, opt) is None:
            setattr(args, opt, os.path.join(folder, name))
    outs = " ".join(f"--{opt} {getattr(args, opt)}" for opt in DEMO_OUTPUTS)
    note = (f"demo: fitting the bundled example, the same as:\n  fit-material {scene} {target} "
            f"{outs}{_other_options(args)}")
    return undo, note


def _other_options(args) -> str:
    """The options of `args` that differ from the parser's defaults (besides the inputs,
    outputs and --demo), as command-line text: the 'same as' line repeats them."""
    from ._cli import build_parser

    out = []
    for action in build_parser()._actions:
        dest = action.dest
        if dest in ("help", "inputs", "demo", *DEMO_OUTPUTS) or not action.option_strings:
            continue
        v = getattr(args, dest, action.default)
        if v == action.default:
            continue
        flag = action.option_strings[-1]
        if v is True:
            out.append(flag)
        elif isinstance(v, list):
            out += ([flag, *map(str, v)] if action.nargs == "+" else
                    [x for item in v for x in (flag, str(item))])
        else:
            out += [flag, str(v)]
    return "".join(" " + x for x in out)


def render_demo_target(truth: str = DEMO_TRUTH, target: str = DEMO_TARGET) -> None:
    """Render the truth scene to the 8-bit target image (how `demo_target.png` was made)."""
    import numpy as np

    import difflight as dl
    from difflight._scene_io import load_scene

    dl.save_image(target, np.asarray(dl.render(load_scene(truth))), bits=8)


if __name__ == "__main__":  # pragma: no cover
    render_demo_target()
    print(f"wrote {DEMO_TARGET}")
