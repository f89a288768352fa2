"""User-facing errors: one line that names the file, the key and the fix.

The command-line tools (`difflight render`, `fit-material`) never show a traceback for bad
input. Everything that reads user input raises `UserError`, whose `str()` is one line:

    scene.json: lights[0].spot_cutoff: 100.0 is outside GL's range [0, 90] or exactly 180

and `main()` turns it into that line on stderr and exit code 2 (`exit_on_user_error`).
"""

from __future__ import annotations

import difflib
import re
import sys
from collections.abc import Callable, Iterable, Sequence

__all__ = ["UserError", "closest", "did_you_mean", "key_path", "from_value_error",
           "exit_on_user_error", "EXIT_OK", "EXIT_NOT_CONVERGED", "EXIT_BAD_INPUT"]

EXIT_OK = 0
EXIT_NOT_CONVERGED = 1
EXIT_BAD_INPUT = 2


class UserError(Exception):
    """Bad input from the user: a file, a key inside it, what is wrong and how to fix it.

    **Arguments:**

    - `problem`: what is wrong, e.g. `"unknown key 'difuse'"`.
    - `file`: the file the problem is in (a path as the user gave it), or None.
    - `key`: the key path inside the file, e.g. `"objects[0].material.diffuse"`, or None.
    - `fix`: what to do about it, e.g. `"did you mean 'diffuse'?"`, or None.

    `str(error)` is `"file: key: problem; fix"` on one line (parts that are None are left out).
    """

    def __init__(self, problem: str, *, file: str | None = None, key: str | None = None,
                 fix: str | None = None):
        self.problem = _one_line(problem)
        self.file = None if file is None else str(file)
        self.key = key or None
        self.fix = None if fix is None else _one_line(fix)
        super().__init__(str(self))

    def __str__(self) -> str:
        head = ": ".join(p for p in (self.file, self.key) if p)
        msg = self.problem + (f"; {self.fix}" if self.fix else "")
        return f"{head}: {msg}" if head else msg

    def with_context(self, file: str | None = None, key: str | None = None) -> UserError:
        """The same error with the file (if not set) and an outer key prefix added."""
        k = self.key
        if key:
            k = key if not k else (f"{key}{k}" if k.startswith("[") else f"{key}.{k}")
        return UserError(self.problem, file=self.file or file, key=k, fix=self.fix)


def _one_line(s: str) -> str:
    return " ".join(str(s).split())


def key_path(*parts: str | int) -> str:
    """`key_path("objects", 0, "material")` -> `"objects[0].material"`."""
    out = ""
    for p in parts:
        if isinstance(p, int):
            out += f"[{p}]"
        elif p:
            out += f".{p}" if out else str(p)
    return out


def closest(word: str, options: Iterable[str]) -> str | None:
    """The option most similar to `word` (difflib), or None if none is close."""
    m = difflib.get_close_matches(str(word), list(options), n=1, cutoff=0.5)
    return m[0] if m else None


def did_you_mean(word: str, options: Sequence[str]) -> str:
    """A fix: `"did you mean 'x'?"`, or the list of valid options when nothing is close."""
    c = closest(word, options)
    if c is not None:
        return f"did you mean {c!r}?"
    return "valid keys: " + ", ".join(options) if options else "remove it"


_RANGE = re.compile(r"outside GL's range (\[[^\]\)]*[\]\)])( or exactly [-\d.]+)?")
_FIELD = re.compile(r"^(?:[A-Z]\w*)\.(\w+)(?: \([^)]*\))? = (.*)$")


def from_value_error(err: ValueError, *, file: str | None, key: str | None) -> UserError:
    """A difflight `ValueError` ("Light.spot_cutoff = 100.0 is outside ...") as a `UserError`
    at `key`: the class prefix is dropped and the field it names is appended to the key."""
    msg = _one_line(str(err))
    m = _FIELD.match(msg)
    if m:
        field, rest = m.groups()
        key = key_path(key, field) if key else field
        msg = rest
    fix = None
    rng = _RANGE.search(msg)
    if rng:                                   # "... outside GL's range [0, 128]; GL would ..."
        allowed = rng.group(1) + (rng.group(2) or "")
        return UserError(msg[:rng.end()] + " (GL_INVALID_VALUE)", file=file, key=key,
                         fix=f"give a value in {allowed}")
    for sep in ("; ", ", give ", ", use "):
        if sep in msg:
            msg, fix = msg.split(sep, 1)
            if sep != "; ":
                fix = sep.strip(", ") + " " + fix
            break
    return UserError(msg, file=file, key=key, fix=fix)


def exit_on_user_error(prog: str, main: Callable[[], int]) -> int:
    """Run `main()`; a `UserError` becomes one line `prog: error: ...` on stderr and exit 2."""
    try:
        return main()
    except UserError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
