"""`difflight render SCENE.json -o OUT.png`: render a scene file to an image.

Exit codes: 0 written; 2 bad input (one line on stderr naming the file, the key and the fix;
nothing written).
"""

from __future__ import annotations

import os
import sys
import time

from ._cli_util import Parser, check_input_file, check_outputs, parse_size
from ._errors import EXIT_OK, UserError, exit_on_user_error
from ._xla import quick_compile_flags

__all__ = ["main", "build_parser"]

_IMAGE_EXTS = (".png", ".exr")


def build_parser() -> Parser:
    p = Parser(prog="difflight", description="difflight: a differentiable OpenGL 1.x "
               "fixed-function renderer. `difflight render --help` shows the render command.")
    from . import __version__

    p.add_argument("--version", action="version", version=f"difflight {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    r = sub.add_parser(
        "render", help="render a scene file to an image",
        description="Render SCENE.json (the scene file format is in the README) to an image: "
                    "RGB composited over the background, alpha = coverage, 8-bit values "
                    "quantised as a GL framebuffer stores them (no gamma). Computed in float64 "
                    "(as fit-material).")
    r.add_argument("scene", metavar="SCENE.json", help="the scene file")
    r.add_argument("-o", "--out", metavar="OUT.png", required=True,
                   help="the image to write (.png, or .exr where imageio has an EXR backend); "
                        "written atomically (required)")
    r.add_argument("--mode", choices=("hard", "soft"), default=None,
                   help="rasteriser mode, replacing the scene's raster.mode "
                        "(default: the scene's)")
    r.add_argument("--size", metavar="WxH", type=parse_size, default=None,
                   help="image size, replacing the scene's width and height (a perspective or "
                        "ortho projection follows the new aspect; a 4x4 projection does not) "
                        "(default: the scene's)")
    r.add_argument("--bits", type=int, choices=(8, 16), default=8,
                   help="bits per channel of a PNG")
    return p


def _render(args) -> int:
    check_input_file(args.scene, "scene file")
    check_outputs({"-o": args.out}, [args.scene])
    ext = os.path.splitext(args.out)[1].lower()
    if ext not in _IMAGE_EXTS:
        raise UserError(f"cannot write {ext or 'files without an extension'}", file=args.out,
                        fix="give a .png or .exr file name")
    if args.bits == 16 and ext != ".png":
        raise UserError("--bits 16 needs a PNG", file=args.out, fix="give a .png file name")
    if ext == ".exr":
        from ._image_io import _EXR_FIX, exr_writable

        if not exr_writable():           # before the render, not after it
            raise UserError("cannot write EXR images", file=args.out, fix=_EXR_FIX)
    from ._scene_io import read_scene_file

    overrides: dict = {}
    if args.mode:
        overrides["raster"] = {"mode": args.mode}
    if args.size:
        overrides["width"], overrides["height"] = args.size
    sf = read_scene_file(args.scene, overrides)
    check_outputs({"-o": args.out}, sf.inputs)

    import numpy as np

    from ._image_io import save_image
    from ._render import render

    t0 = time.perf_counter()
    try:
        image = np.asarray(render(sf.scene))
    except ValueError as e:
        raise UserError(" ".join(str(e).split()), file=args.scene) from None
    seconds = time.perf_counter() - t0
    if not np.all(np.isfinite(image)):
        raise UserError("the render has NaN or inf pixels", file=args.scene,
                        fix="check the camera and transforms")
    try:
        save_image(args.out, image, bits=args.bits)
    except ValueError as e:
        raise UserError(" ".join(str(e).split()), file=args.out) from None
    s = sf.scene
    depth = "float" if args.out.lower().endswith(".exr") else f"{args.bits}-bit"
    print(f"wrote {args.out} ({s.width}x{s.height}, {s.raster.mode}, {depth}, "
          f"rendered in {seconds:.2f} s with compilation)")
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    """The `difflight` console script."""
    # one render per process: compile time dominates (see _xla.py); the user's XLA_FLAGS win
    os.environ.setdefault("XLA_FLAGS", quick_compile_flags())
    # OpenCV (imageio's EXR backend) prints its warnings to stderr: errors say it in one line
    os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")
    import jax

    # float64, as fit-material computes: a soft render's K candidates can differ between
    # float32 and float64 where two faces' keys are within rounding, and the pixel then jumps
    # (up to 0.11 on the demo torus in soft mode), so a float32 target did not fit its own
    # scene in fit-material
    jax.config.update("jax_enable_x64", True)
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    return exit_on_user_error("difflight render", lambda: _render(args))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
