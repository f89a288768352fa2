"""`fit-material`: fit materials (and lights) of a scene file to target images.

    fit-material SCENE.json TARGET.png [more views] --out FITTED.json [options]
    fit-material --demo [FOLDER]

Views: each SCENE.json is followed by its target images: one image for a scene without a
`views` list, one per view for a scene with one. Several scene files may follow each other
(`a.json a.png b.json b.png`); all views share the free parameters, whose start values come
from the first scene file.

Exit codes: 0 converged; 1 ran but did not converge (the best result is still written); 2 bad
input (one line on stderr naming the file, the key and the fix; nothing written).
"""

from __future__ import annotations

import argparse
import io
import json
import os
import sys
import threading
import time

from difflight._cli_util import Parser, check_input_file, check_outputs
from difflight._errors import EXIT_NOT_CONVERGED, EXIT_OK, UserError, exit_on_user_error
from difflight._xla import quick_compile_flags

__all__ = ["main", "build_parser"]

PROG = "fit-material"
SOLVERS = ("lm", "gn", "dogleg", "bfgs", "adam")
DEFAULT_FREE = ("material.ambient", "material.diffuse", "material.specular",
                "material.shininess")
# fit()'s defaults (tests/test_cli_fit.py checks they match fitting.fit's signature).
DEFAULTS = {"max_steps": 100, "rtol": 1e-8, "atol": 1e-8, "learning_rate": 1e-2,
            "rms_tol": 1.0 / 255.0}
DEMO_FOLDER = "difflight-demo"
_IMAGE_OUT = (".png", ".exr")


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid integer {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"{v} must be >= 1")
    if v > 1_000_000:     # fitting.fit's MAX_STEPS (3e9 was an int32 overflow traceback)
        raise argparse.ArgumentTypeError(f"{v} is too large; give at most 1000000")
    return v


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid number {text!r}") from None
    if not (v > 0 and v < float("inf")):
        raise argparse.ArgumentTypeError(f"{text} must be a finite number > 0")
    return v


def build_parser() -> Parser:
    p = Parser(
        prog=PROG,
        description=(
            "Fit the free parameters of a scene (by default the first object's material: "
            "ambient, diffuse, specular RGB and shininess) so that its renders match target "
            "images, and write the fitted scene.\n\n"
            "Views: follow each SCENE.json by its target images, one for a scene without a "
            "\"views\" list, one per view otherwise; several scene files may follow each "
            "other (a.json a.png b.json b.png). All views share the free parameters; their "
            "start values come from the first scene.\n\n"
            "Targets: 8- and 16-bit values are read as a GL framebuffer holds them (no gamma; "
            "--srgb decodes photographs). Pixels whose alpha is 0 are left out unless "
            "--no-alpha-mask. Computed in float64.\n\n"
            "Exit codes: 0 converged, 1 ran but did not converge (the best result is still "
            "written), 2 bad input (one line on stderr, nothing written).\n\n"
            "Try: fit-material --demo"))
    p.add_argument("inputs", nargs="*", metavar="SCENE.json TARGET.png",
                   help="scene files, each followed by its target image(s)")
    g = p.add_argument_group("what to fit")
    g.add_argument("--free", nargs="+", action="extend", metavar="PATH", default=None,
                   help="free parameter paths, e.g. material.diffuse lights[0].position "
                        "objects[1].material.shininess lights[0].diffuse.rgb; give it after "
                        "the scenes and targets (default: "
                        + " ".join(DEFAULT_FREE) + ")")
    g.add_argument("--solver", choices=SOLVERS, default="lm",
                   help="lm: Levenberg-Marquardt, gn: Gauss-Newton, dogleg, bfgs, adam "
                        "(optimistix)")
    g.add_argument("--max-steps", type=_positive_int, default=DEFAULTS["max_steps"],
                   metavar="N", help="most solver steps")
    g.add_argument("--rtol", type=_positive_float, default=DEFAULTS["rtol"], metavar="R",
                   help="relative tolerance of the solver")
    g.add_argument("--atol", type=_positive_float, default=DEFAULTS["atol"], metavar="A",
                   help="absolute tolerance of the solver")
    g.add_argument("--rms-tol", type=_positive_float, default=DEFAULTS["rms_tol"], metavar="E",
                   help="a converged fit whose RMS residual is above this did not reach the "
                        "target (exit 1) (default: 1/255, one 8-bit step)")
    g.add_argument("--learning-rate", type=_positive_float, default=DEFAULTS["learning_rate"],
                   metavar="LR", help="Adam's learning rate")
    g = p.add_argument_group("targets")
    g.add_argument("--srgb", action="store_true",
                   help="decode the targets' sRGB transfer function (photographs)")
    g.add_argument("--mask", action="append", metavar="MASK.png", default=None,
                   help="leave out pixels that are black (or alpha 0) in MASK.png; give it "
                        "once for every view, or once per view in order")
    g.add_argument("--no-alpha-mask", action="store_true",
                   help="use every pixel, ignoring the targets' alpha channels")
    g = p.add_argument_group("outputs (each written atomically; none may be an input)")
    g.add_argument("--out", metavar="FITTED.json", default=None,
                   help="the fitted scene, in the format and units of the input scene "
                        "(required unless --demo)")
    g.add_argument("--report", metavar="REPORT.json", default=None,
                   help="a JSON report: parameters with standard errors, result, timings, "
                        "history")
    g.add_argument("--render", metavar="FITTED.png", default=None,
                   help="a render of the fitted scene (with several views: FITTED-0.png, "
                        "FITTED-1.png, ...)")
    g.add_argument("--residual", metavar="RESIDUAL.png", default=None,
                   help="the signed residual 0.5 + gain (fit - target), grey = 0, alpha = "
                        "fitted pixels; the gain is printed and in the report (several views: "
                        "RESIDUAL-0.png, ...)")
    g.add_argument("--plot", metavar="CONVERGENCE.png", default=None,
                   help="a plot of the loss against the solver step")
    p.add_argument("--demo", nargs="?", const=DEMO_FOLDER, default=None, metavar="FOLDER",
                   help="fit the bundled example and write every output into FOLDER, "
                        f"./{DEMO_FOLDER}/ when not given (default: off)")
    p.add_argument("--quiet", action="store_true", help="no progress display on stderr")
    return p


# --- inputs --------------------------------------------------------------------------------

def _is_scene(path: str) -> bool:
    return path.lower().endswith(".json")


def group_inputs(inputs: list[str]) -> list[tuple[str, list[str]]]:
    """`[a.json, a.png, b.json, b1.png, b2.png]` -> `[(a.json, [a.png]), (b.json, [b1, b2])]`."""
    if not inputs:
        raise UserError("no scene and target given",
                        fix="give SCENE.json TARGET.png (or try fit-material --demo)")
    if not _is_scene(inputs[0]):
        raise UserError("the first input must be a scene file (.json)", file=inputs[0],
                        fix="give SCENE.json TARGET.png")
    groups: list[tuple[str, list[str]]] = []
    for path in inputs:
        if _is_scene(path):
            groups.append((path, []))
        else:
            groups[-1][1].append(path)
    for scene, targets in groups:
        if not targets:
            raise UserError("no target image follows this scene file", file=scene,
                            fix="give its target image(s) after it")
    return groups


def load_target(path: str, width: int, height: int, scene_path: str, srgb: bool,
                what: str = "target image"):
    """RGBA float64 (H, W, 4), checked to be an image of the scene's size."""
    import numpy as np

    from difflight._image_io import load_image

    check_input_file(path, what)
    try:
        img = load_image(path, srgb=srgb)
    except ValueError as e:
        msg = " ".join(str(e).split()).replace(f"{path}: ", "").replace(f"{path} ", "")
        # load_image's own "is not a readable image (...)": its reason, without the wrapper
        msg = msg.removeprefix("is not a readable image (").removesuffix(")")
        raise UserError(f"not a readable image ({msg})", file=path,
                        fix="give a PNG (8 or 16 bit) or EXR image") from None
    h, w = img.shape[:2]
    if (w, h) != (width, height):
        raise UserError(f"the image is {w}x{h} but {scene_path} renders {width}x{height} "
                        "(width x height)", file=path,
                        fix="resize the image or set width and height in the scene")
    if not np.all(np.isfinite(img)):
        raise UserError("the image has NaN or inf pixels", file=path,
                        fix="give finite pixel values")
    return img


def load_mask(path: str, width: int, height: int, scene_path: str):
    import numpy as np

    img = load_target(path, width, height, scene_path, srgb=False, what="mask image")
    return (np.max(img[..., :3], axis=-1) > 0) & (img[..., 3] > 0)


def _per_view_path(path: str | None, k: int, n: int) -> str | None:
    if path is None or n == 1:
        return path
    stem, ext = os.path.splitext(path)
    return f"{stem}-{k}{ext}"


def _view_overrides(doc: dict) -> list[tuple[int, str]]:
    """(view index, field path) of every key the file's views override."""
    out = []
    for k, v in enumerate(doc.get("views") or []):
        if not isinstance(v, dict):
            continue
        for key in (v.get("camera") or {}):
            out.append((k, f"camera.{key}"))
        for i, light in enumerate(v.get("lights") or []):
            for key in (light if isinstance(light, dict) else {}):
                out.append((k, f"lights[{i}].{key}"))
    return out


class Job:
    """Everything a fit needs, read and checked (no output written yet)."""

    def __init__(self, args):
        import numpy as np

        from difflight._scene_io import read_scene_file

        self.args = args
        files = [f for f in (args.free or []) if os.path.splitext(f)[1].lower() in
                 (".json", ".png", ".exr")]
        if not args.inputs and files:
            # (argparse's --free takes every word after it: it said "no scene and target")
            raise UserError(f"--free took {' '.join(files)} as parameter paths", key="--free",
                            fix="put --free after the scene and target")
        groups = group_inputs(args.inputs)
        self.files = []                      # SceneFile per scene file
        self.views = []                      # (scene, scene_path, target_path)
        for scene_path, targets in groups:
            check_input_file(scene_path, "scene file")
            sf = read_scene_file(scene_path)
            if len(targets) != len(sf.views):
                n = len(sf.views)
                raise UserError(
                    f"has {n} view{'s' if n > 1 else ''} but {len(targets)} target images "
                    "follow it", file=scene_path,
                    fix=f"give {n} target image{'s' if n > 1 else ''} after it, one per view")
            if self.files:             # the README: every file needs the same objects, lights
                first = self.files[0].scene
                for what in ("objects", "lights"):
                    a, b = len(getattr(first, what)), len(getattr(sf.scene, what))
                    if a != b:
                        raise UserError(f"has {b} {what} but {self.files[0].path} has {a}",
                                        file=scene_path,
                                        fix=f"give every scene file the same {what} (the "
                                        "free parameters are shared)")
            self.files.append(sf)
            for scene, tgt in zip(sf.views, targets, strict=True):
                self.views.append((scene, scene_path, tgt))
        self.scene = self.files[0].scene
        n = len(self.views)
        masks = args.mask or []
        if len(masks) not in (0, 1, n):
            raise UserError(f"{len(masks)} --mask images for {n} views", key="--mask",
                            fix="give one mask for every view, or one per view")
        self.targets, self.masks = [], []
        for k, (scene, scene_path, tgt) in enumerate(self.views):
            img = load_target(tgt, scene.width, scene.height, scene_path, args.srgb)
            mask = None
            if not args.no_alpha_mask and np.any(img[..., 3] < 1):
                mask = img[..., 3] > 0
            if masks:
                mpath = masks[k] if len(masks) == n else masks[0]
                m = load_mask(mpath, scene.width, scene.height, scene_path)
                mask = m if mask is None else mask & m
            if mask is not None and not np.any(mask):
                raise UserError("every pixel of this target is masked out (alpha 0 or a black "
                                "--mask)", file=tgt,
                                fix="check the mask, or pass --no-alpha-mask")
            self.targets.append(img)
            self.masks.append(mask)
        self.free = tuple(args.free) if args.free else DEFAULT_FREE
        self._check_free()
        n = len(self.views)
        self.outputs = {"--out": args.out, "--report": args.report, "--plot": args.plot}
        for k in range(n):
            self.outputs[f"--render (view {k})" if n > 1 else "--render"] = _per_view_path(
                args.render, k, n)
            self.outputs[f"--residual (view {k})" if n > 1 else "--residual"] = _per_view_path(
                args.residual, k, n)
        inputs = [p for sf in self.files for p in sf.inputs]
        inputs += [t for _, _, t in self.views] + list(masks)
        check_outputs(self.outputs, inputs)
        for opt in ("--render", "--residual"):
            path = getattr(args, opt[2:])
            if path and os.path.splitext(path)[1].lower() not in _IMAGE_OUT:
                raise UserError(f"{opt} must be a .png or .exr image", file=path,
                                fix="give a .png file name")
            if path and path.lower().endswith(".exr"):
                from difflight._image_io import _EXR_FIX, exr_writable

                if not exr_writable():     # refused before the fit, not after it
                    raise UserError(f"{opt}: cannot write EXR images", file=path, fix=_EXR_FIX)
        if args.plot and os.path.splitext(args.plot)[1].lower() not in (".png", ".pdf",
                                                                        ".svg"):
            raise UserError("--plot must be a .png, .pdf or .svg file", file=args.plot)
        for opt in ("--out", "--report"):
            path = getattr(args, opt[2:])
            if path and not _is_scene(path):   # (--out x.png wrote scene JSON into x.png)
                raise UserError(f"{opt} is written as JSON and must end in .json", file=path,
                                fix="give a .json file name")

    def _check_free(self) -> None:
        from fitting._free import parse_free

        try:
            params = parse_free(self.scene, list(self.free))
        except ValueError as e:
            raise UserError(" ".join(str(e).split()), key="--free") from None
        paths = {p.path for p in params}
        for sf in self.files:
            for k, field in _view_overrides(sf.doc):
                if field in paths:
                    raise UserError(f"sets {field}, which is free (shared by all views)",
                                    file=sf.path, key=f"views[{k}]",
                                    fix=f"remove it from the view, or do not free {field}")
        for k, (scene, scene_path, _) in enumerate(self.views[1:], 1):
            try:
                other = parse_free(scene, [p.path for p in params])
            except ValueError as e:
                raise UserError(f"view {k} cannot take the free parameters ("
                                f"{' '.join(str(e).split())[:200]})", file=scene_path) from None
            if [p.components for p in other] != [p.components for p in params]:
                raise UserError(f"view {k} has other free components than the first scene",
                                file=scene_path,
                                fix="give every scene file the same objects and lights")
        self.params = params


# --- running -------------------------------------------------------------------------------

def _residual_image(render, target, mask):
    import numpy as np

    d = render[..., :3] - target[..., :3]
    m = np.ones(d.shape[:2], bool) if mask is None else mask
    peak = float(np.max(np.abs(d[m]))) if np.any(m) else 0.0
    gain = 0.5 / peak if peak > 0 else 1.0
    out = np.empty(d.shape[:2] + (4,))
    out[..., :3] = np.clip(0.5 + gain * d, 0.0, 1.0)
    out[..., 3] = m
    return out, gain


def _plot(path: str, result) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from difflight._atomic import atomic_write_bytes

    hist = np.asarray(result.history, float)
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=120)
    steps = np.arange(1, len(hist) + 1)
    ok = np.isfinite(hist) & (hist > 0)
    ax.semilogy(steps[ok], hist[ok], marker="o", ms=3)
    ax.set_xlabel("solver step")
    ax.set_ylabel("loss  0.5 * sum(r^2)")
    ax.set_title(f"{result.solver}: {result.result}, RMS {result.rms:.3g}", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format=os.path.splitext(path)[1].lstrip(".").lower())
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def _run(args) -> int:
    undo = note = None
    if args.demo is not None:
        from ._demo import prepare_demo

        undo, note = prepare_demo(args)
    if not args.out:
        raise UserError("no --out given", key="--out",
                        fix="give --out FITTED.json (where the fitted scene is written)")
    try:
        job = Job(args)
    except UserError:
        if undo is not None:
            undo()        # a bad option: the demo's copies go too (nothing left written)
        raise
    if note is not None:
        print(note, file=sys.stderr)

    import numpy as np

    import difflight as dl
    from difflight._json_io import atomic_write_text
    from difflight._scene_io import save_scene
    from fitting import fit

    from ._progress import FitProgress, print_result

    n = len(job.views)
    views = [v[0] for v in job.views] if n > 1 else None
    t0 = time.perf_counter()
    progress = FitProgress(args.max_steps, label="compiling and warm start")
    try:
        if args.quiet:
            result = _interruptible(lambda: _fit(fit, job, views, None))
        else:
            with progress:
                result = _interruptible(lambda: _fit(fit, job, views, progress))
    except ValueError as e:
        raise UserError(" ".join(str(e).split()), file=job.files[0].path) from None
    wall = time.perf_counter() - t0
    code = EXIT_OK if result.success else EXIT_NOT_CONVERGED

    if not all(np.all(np.isfinite(v)) for v in result.values.values()):
        print(f"{PROG}: the fit ended with non-finite values ({result.result}: "
              f"{result.message}); nothing written", file=sys.stderr)
        return EXIT_NOT_CONVERGED
    fitted_views = result.views if n > 1 else [result.scene]
    written, gains = [], []
    sf0 = job.files[0]
    save_scene(result.scene, args.out, like=sf0.doc,
               like_dir=os.path.dirname(os.path.abspath(sf0.path)))
    written.append(args.out)
    if args.render or args.residual:
        for k, scene in enumerate(fitted_views):
            img = np.asarray(dl.render(scene), np.float64)
            if args.render:
                path = _per_view_path(args.render, k, n)
                dl.save_image(path, img)
                written.append(path)
            if args.residual:
                res, gain = _residual_image(img, job.targets[k], job.masks[k])
                path = _per_view_path(args.residual, k, n)
                dl.save_image(path, res)
                written.append(path)
                gains.append(gain)
    if args.plot:
        _plot(args.plot, result)
        written.append(args.plot)
    if args.report:
        report = {
            "command": PROG, "exit_code": code, "converged": bool(result.success),
            "scenes": [sf.path for sf in job.files], "targets": [v[2] for v in job.views],
            "masks": list(args.mask or []), "srgb": bool(args.srgb),
            "alpha_mask": not args.no_alpha_mask, "max_steps": args.max_steps,
            "rtol": args.rtol, "atol": args.atol, "rms_tol": args.rms_tol,
            "learning_rate": args.learning_rate,
            "wall_time": wall, "float": "float64",
            **result.as_dict(),
            "residual_gain": gains, "outputs": {k: v for k, v in job.outputs.items() if v},
        }
        atomic_write_text(args.report, json.dumps(report, indent=2, allow_nan=False) + "\n")
        written.append(args.report)
    extra = []
    if gains:
        extra.append("residual image: 0.5 + gain (fit - target), gain "
                     + ", ".join(f"{g:.3g}" for g in gains))
    extra.append("wrote " + ", ".join(written))
    if not result.success:
        extra.append(f"did not converge ({result.result}): the best result found is written")
    print_result(result, extra=extra)
    return code


_WORKERS: list[threading.Thread] = []


def _interruptible(work):
    """`work()` in a daemon thread while the main thread waits, so that Ctrl-C acts at once.
    A fit is one XLA program: run in the main thread, the KeyboardInterrupt was raised only
    when the whole solve had returned (a 40,000-step Adam fit ran on for 91 s). `main` then
    ends the process without waiting for the abandoned thread; nothing is written before the
    fit returns, so nothing is left half-written."""
    box: dict = {}

    def run():
        try:
            box["result"] = work()
        except BaseException as e:   # re-raised in the main thread
            box["error"] = e

    t = threading.Thread(target=run, name="fit-material solve", daemon=True)
    t.start()
    try:
        while t.is_alive():
            t.join(0.1)
    except KeyboardInterrupt:
        from ._solve import ProgressHook

        ProgressHook.end()          # the running program's progress calls now do nothing
        _WORKERS.append(t)
        raise
    if "error" in box:
        raise box["error"]
    return box["result"]


def _fit(fit, job, views, progress):
    a = job.args
    return fit(job.scene, job.targets if len(job.targets) > 1 else job.targets[0],
               free=list(job.free), solver=a.solver, rtol=a.rtol, atol=a.atol,
               max_steps=a.max_steps, views=views,
               masks=job.masks if len(job.masks) > 1 else job.masks[0],
               progress=progress, learning_rate=a.learning_rate, rms_tol=a.rms_tol)


def main(argv: list[str] | None = None) -> int:
    """The `fit-material` console script."""
    args = build_parser().parse_args(argv)
    # one fit per process: compile time dominates (difflight/_xla.py); the user's XLA_FLAGS win
    os.environ.setdefault("XLA_FLAGS", quick_compile_flags())
    # OpenCV (imageio's EXR backend) prints its warnings to stderr: errors say it in one line
    os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")
    import jax

    jax.config.update("jax_enable_x64", True)
    code = exit_on_user_error(PROG, lambda: _run(args))
    if _WORKERS:
        # interrupted mid-fit: XLA cannot stop the running program, and the interpreter's
        # shutdown under it aborted ("terminate called without an active exception")
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

