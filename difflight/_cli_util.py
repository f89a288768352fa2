"""Pieces both command-line tools share: an argument parser whose errors are one line, checks
of output paths before anything runs, and `WxH` sizes."""

from __future__ import annotations

import argparse
import os
import re
import sys
import textwrap
from collections.abc import Iterable, Mapping

from ._errors import EXIT_BAD_INPUT, UserError

__all__ = ["Parser", "HelpFormatter", "check_outputs", "parse_size", "check_input_file"]


class HelpFormatter(argparse.HelpFormatter):
    """Wraps each paragraph of the description on its own (indented lines are kept as they
    are) and shows every option's default."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        out = []
        for para in text.split("\n\n"):
            if any(line.startswith(" ") for line in para.splitlines()):
                out.append("\n".join(indent + line for line in para.splitlines()))
            else:
                out.append(textwrap.fill(" ".join(para.split()), width, initial_indent=indent,
                                         subsequent_indent=indent))
        return "\n\n".join(out)

    def _get_help_string(self, action: argparse.Action) -> str:
        h = action.help or ""
        if ("%(default)" in h or "(default" in h or "(required" in h
                or action.default is argparse.SUPPRESS):
            return h
        if action.option_strings:
            d = action.default
            shown = "none" if d is None or d == [] else ("off" if d is False else
                                                          "on" if d is True else "%(default)s")
            h += f" (default: {shown})"
        return h


class Parser(argparse.ArgumentParser):
    """An `ArgumentParser` whose usage errors are one line on stderr (exit code 2)."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str):  # noqa: D401 - argparse's hook
        print(f"{self.prog}: error: {' '.join(message.split())}; see {self.prog} --help",
              file=sys.stderr)
        raise SystemExit(EXIT_BAD_INPUT)


def parse_size(text: str) -> tuple[int, int]:
    """`"64x48"` -> (64, 48); an `argparse` type."""
    from ._scene_schema import MAX_SIZE

    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m or int(m.group(1)) < 1 or int(m.group(2)) < 1:
        raise argparse.ArgumentTypeError(f"invalid size {text!r}: give WIDTHxHEIGHT, e.g. 64x48")
    if max(int(m.group(1)), int(m.group(2))) > MAX_SIZE:
        # (before, the scene file was named for the option's value)
        raise argparse.ArgumentTypeError(f"size {text!r} is too large: give at most {MAX_SIZE} "
                                         "per side")
    return int(m.group(1)), int(m.group(2))


def check_input_file(path: str, what: str = "file") -> None:
    """A `UserError` unless `path` is a readable file."""
    if not os.path.exists(path):
        raise UserError(f"{what} not found", file=path, fix="check the path")
    if os.path.isdir(path):
        raise UserError(f"is a folder, not a {what}", file=path)
    if not os.access(path, os.R_OK):
        raise UserError(f"cannot read the {what}", file=path, fix="check its permissions")


def _same_file(a: str, b: str) -> bool:
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def check_outputs(outputs: Mapping[str, str | None], inputs: Iterable[str]) -> None:
    """Refuse, before anything runs, outputs that would overwrite an input or each other, that
    are folders, or whose folder does not exist or cannot be written.

    `outputs` maps an option name (`--out`) to a path (None: not requested).
    """
    inputs = [p for p in inputs if p]
    seen: dict[str, str] = {}
    for opt, path in outputs.items():
        if not path:
            continue
        for src in inputs:
            if _same_file(path, src):
                raise UserError(f"{opt} would overwrite the input {src}", file=path,
                                fix="write the output to another file")
        real = os.path.realpath(path)
        if real in seen:
            raise UserError(f"{opt} and {seen[real]} name the same file", file=path,
                            fix="give each output its own file")
        seen[real] = opt
        if os.path.isdir(path):
            raise UserError(f"{opt} is a folder", file=path, fix="give a file name")
        folder = os.path.dirname(os.path.abspath(path))
        if not os.path.isdir(folder):
            raise UserError(f"{opt}: the folder {folder} does not exist", file=path,
                            fix="create it first")
        if not os.access(folder, os.W_OK):
            raise UserError(f"{opt}: cannot write to the folder {folder}", file=path,
                            fix="check its permissions")
