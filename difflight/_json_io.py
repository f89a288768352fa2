"""Reading and checking JSON input, and writing outputs atomically.

`read_json` turns every way a file can be bad (missing, unreadable, not UTF-8, malformed with
line and column) into a one-line `UserError`. The `expect_*` checkers validate one value at a
key path (`objects[0].material.diffuse`) against a type and shape, rejecting NaN and inf (Python's
`json` accepts `NaN` and `Infinity`; GL does not). `atomic_write_text` writes through
`_atomic.atomic_write_bytes` (temporary file, then `os.replace`). `dumps_json` writes numbers
so that they read back exactly.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from typing import Any

from ._atomic import atomic_write_bytes
from ._errors import UserError, did_you_mean

__all__ = ["read_json", "Ctx", "expect_number", "expect_int", "expect_bool", "expect_vector",
           "expect_matrix", "expect_enum", "expect_object", "expect_list", "atomic_write_text",
           "dumps_json"]


class _DuplicateKey(Exception):
    pass


def _no_duplicate_keys(pairs):
    """json's object hook: a dict, refusing a key given twice (json.loads silently kept the
    last: `"material": {...}, "material": {}` dropped the material)."""
    out = {}
    for k, v in pairs:
        if k in out:
            raise _DuplicateKey(k)
        out[k] = v
    return out


def read_json(path: str) -> Any:
    """The parsed content of the JSON file at `path`; a `UserError` naming the problem."""
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except FileNotFoundError:
        raise UserError("file not found", file=path, fix="check the path") from None
    except IsADirectoryError:
        raise UserError("is a folder, not a file", file=path, fix="give a .json file") from None
    except OSError as e:
        raise UserError(f"cannot read the file ({e.strerror})", file=path,
                        fix="check its permissions") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise UserError(f"not a UTF-8 text file (byte {e.start})", file=path,
                        fix="give a JSON scene file") from None
    try:
        return json.loads(text, object_pairs_hook=_no_duplicate_keys)
    except _DuplicateKey as e:
        raise UserError(f"the key {e.args[0]!r} appears twice in one object (JSON keeps only "
                        "the last)", file=path, fix="give each key once") from None
    except json.JSONDecodeError as e:
        raise UserError(f"malformed JSON at line {e.lineno}, column {e.colno}: {e.msg}",
                        file=path, fix="fix the JSON syntax there") from None
    except RecursionError:
        raise UserError("JSON nested too deeply", file=path) from None
    except ValueError as e:     # e.g. an integer of more than 4300 digits (Python's limit)
        raise UserError(f"unreadable JSON number ({' '.join(str(e).split())[:80]})", file=path,
                        fix="give numbers of ordinary size") from None


class Ctx:
    """Where a value sits: the file and the key path, for error messages."""

    __slots__ = ("file", "key")

    def __init__(self, file: str | None, key: str = ""):
        self.file = file
        self.key = key

    def at(self, part: str | int) -> Ctx:
        if isinstance(part, int):
            return Ctx(self.file, f"{self.key}[{part}]")
        return Ctx(self.file, f"{self.key}.{part}" if self.key else part)

    def error(self, problem: str, fix: str | None = None) -> UserError:
        return UserError(problem, file=self.file, key=self.key or None, fix=fix)


def _kind(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true/false"
    if isinstance(v, (int, float)):
        return "a number"
    if isinstance(v, str):
        return "a string"
    if isinstance(v, list):
        return f"a list of {len(v)}"
    if isinstance(v, dict):
        return "an object"
    return type(v).__name__


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _finite(v: float, ctx: Ctx) -> float:
    if not math.isfinite(v):
        raise ctx.error(f"{v} is not a finite number", "give a finite number (GL rejects NaN "
                        "and inf)")
    return v


def expect_number(v: Any, ctx: Ctx, lo: float | None = None, hi: float | None = None) -> float:
    """A finite JSON number (not true/false), optionally within [lo, hi]."""
    if not _is_number(v):
        raise ctx.error(f"expected a number, got {_kind(v)}")
    x = _finite(float(v), ctx)
    if (lo is not None and x < lo) or (hi is not None and x > hi):
        rng = (f"{'(-inf' if lo is None else f'[{lo:g}'}, "
               f"{'inf)' if hi is None else f'{hi:g}]'}")
        raise ctx.error(f"{v} is outside the range {rng}", f"give a value in {rng}")
    return v


def expect_int(v: Any, ctx: Ctx, lo: int | None = None) -> int:
    """A JSON integer (`3`, not `3.0` or `true`), optionally `>= lo`."""
    if not (isinstance(v, int) and not isinstance(v, bool)):
        raise ctx.error(f"expected an integer, got {_kind(v)}" +
                        (f" ({v})" if _is_number(v) else ""))
    if lo is not None and v < lo:
        raise ctx.error(f"{v} is too small", f"give an integer >= {lo}")
    return v


def expect_bool(v: Any, ctx: Ctx) -> bool:
    if not isinstance(v, bool):
        raise ctx.error(f"expected true or false, got {_kind(v)}")
    return v


def expect_vector(v: Any, ctx: Ctx, n: int, what: str = "numbers") -> list[float]:
    """A list of exactly `n` finite numbers."""
    if not isinstance(v, list) or len(v) != n:
        raise ctx.error(f"expected a list of {n} {what}, got {_kind(v)}")
    return [expect_number(x, ctx.at(i)) for i, x in enumerate(v)]


def expect_matrix(v: Any, ctx: Ctx, rows: int = 4, cols: int = 4) -> list[list[float]]:
    """A `rows x cols` matrix as a list of rows (math order)."""
    if (not isinstance(v, list) or len(v) != rows
            or not all(isinstance(r, list) and len(r) == cols for r in v)):
        raise ctx.error(f"expected a {rows}x{cols} matrix (a list of {rows} rows of {cols} "
                        f"numbers), got {_kind(v)}")
    return [[expect_number(x, ctx.at(i).at(j)) for j, x in enumerate(r)] for i, r in enumerate(v)]


def expect_enum(v: Any, ctx: Ctx, options: Sequence[str]) -> str:
    opts = ", ".join(repr(o) for o in options)
    if not isinstance(v, str):
        raise ctx.error(f"expected one of {opts}, got {_kind(v)}")
    if v not in options:
        fix = did_you_mean(v, options)
        if not fix.startswith("did"):
            fix = f"use one of {opts}"
        raise ctx.error(f"{v!r} is not valid", fix)
    return v


def expect_object(v: Any, ctx: Ctx, keys: Sequence[str], what: str = "an object") -> dict:
    """A JSON object whose keys are all in `keys` (an unknown key suggests the closest one)."""
    if not isinstance(v, dict):
        raise ctx.error(f"expected {what} ({{...}}), got {_kind(v)}")
    for k in v:
        if k not in keys:
            raise ctx.at(k).error("unknown key", did_you_mean(k, list(keys)))
    return v


def expect_list(v: Any, ctx: Ctx, what: str = "items") -> list:
    if not isinstance(v, list):
        raise ctx.error(f"expected a list of {what}, got {_kind(v)}")
    return v


# --- writing ---------------------------------------------------------------------------------

def atomic_write_text(path: str, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def dumps_json(doc: Mapping[str, Any]) -> str:
    """JSON text with 2-space indent, short numeric lists (vectors, matrix rows) on one line.

    Floats are written with `repr`, the shortest text that reads back to the same double, so a
    file round-trips exactly.
    """
    return _dump(doc, 0) + "\n"


def _dump(v: Any, level: int) -> str:
    pad, inner = "  " * level, "  " * (level + 1)
    if isinstance(v, dict):
        if not v:
            return "{}"
        if all(not isinstance(x, (dict, list)) or (isinstance(x, list) and all(
                _is_number(y) for y in x)) or (isinstance(x, dict) and all(
                not isinstance(y, (dict, list)) for y in x.values())) for x in v.values()):
            flat = "{" + ", ".join(f"{json.dumps(k)}: {_dump(x, level + 1)}"
                                   for k, x in v.items()) + "}"
            if len(flat) + len(inner) <= 100:
                return flat
        items = [f"{inner}{json.dumps(k)}: {_dump(x, level + 1)}" for k, x in v.items()]
        return "{\n" + ",\n".join(items) + f"\n{pad}}}"
    if isinstance(v, (list, tuple)):
        if not v:
            return "[]"
        if all(_is_number(x) or isinstance(x, (str, bool)) or x is None for x in v) or all(
                isinstance(x, (list, tuple)) and all(_is_number(y) for y in x) for x in v):
            flat = "[" + ", ".join(_dump(x, level + 1) for x in v) + "]"
            if len(flat) + len(inner) <= 100 or not all(isinstance(x, (list, tuple)) for x in v):
                return flat
        items = [f"{inner}{_dump(x, level + 1)}" for x in v]
        return "[\n" + ",\n".join(items) + f"\n{pad}]"
    return json.dumps(v, allow_nan=False)
