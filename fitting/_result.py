"""FitResult: the fitted scene, the parameter table, the solver's verdict, timings and history."""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

import numpy as np

from ._free import _ALIASES

__all__ = ["FitResult", "ParameterRow"]


@dataclasses.dataclass(frozen=True)
class ParameterRow:
    """One fitted scalar, in the scene's own units.

    - `name`: e.g. "objects[0].material.diffuse.r"; `path`: its field,
      "objects[0].material.diffuse".
    - `start`, `value`: before and after the fit; `stderr`: the standard error (inf when the
      targets do not determine it).
    - `bound`: the allowed range as text ("[0, 1]", ">= 0", "unit direction", "unbounded");
      `at_bound`: the value sits on a bound (its error then assumes it could cross it).
    - `undetermined`: part of a combination the targets do not determine.
    """

    name: str
    path: str
    start: float
    value: float
    stderr: float
    bound: str
    at_bound: bool
    undetermined: bool

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        for k in ("start", "value", "stderr"):
            d[k] = _jsonable(d[k])
        return d


def _jsonable(x: float):
    x = float(x)
    if math.isnan(x):
        return "nan"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return x


def _fmt(x: float) -> str:
    if not np.isfinite(x):
        return "inf" if x > 0 else str(x)
    return f"{x:.6g}"


@dataclasses.dataclass
class FitResult:
    """What `fitting.fit` returns.

    - `scene`: the fitted scene (every free component replaced); `views`: the fitted view scenes
      (for `views` given as Scenes; callables are applied to `scene`).
    - `parameters`: a `ParameterRow` per fitted scalar; `values` / `starts` / `stderrs`: per
      path, the fitted components as arrays.
    - `result`: short name ("converged", "max_steps", "target_not_reached", "diverged",
      "nonfinite", ...); `code`: optimistix's result code; `message`: one line; `success`.
    - `rms`: the final RMS residual over the weighted residual entries; `loss`: `0.5 * RSS`;
      `n_residuals`: m, the residual entries with non-zero weight.
    - `steps`: solver steps; `compile_time`, `solve_time`, `warm_start_time` (seconds; the solve
      time excludes compilation and includes the warm start and, with `uncertainty`, the
      Jacobian and QR of the standard errors, which run in the same program); `history`: the
      loss per step;
      `param_history`: the fitted components per step (rows), in scene units.
    - `prepare_time`: host preparation (rasterising the views once, effects, light terms,
      with the compilation of those programs the first time a structure is seen: it is not in
      `compile_time`, which is the solver program's);
      `fast_path`: visibility was cached; `terms_path`: only materials were free, so the light
      terms were computed once and each residual re-ran only the materials
      (`difflight.lighting_terms`);
      `compressed_jacobian`: "lm", "gn" or "dogleg" ran on normal equations assembled from a
      compressed Jacobian (one forward-mode product per group of columns that move disjoint
      colour channels, `fitting._sparse_jac`) instead of the materialised one: same iterates;
      `spot_softness`: the spot-edge width used (0: GL's hard edge); `refined_hard_edge`: a
      second solve with GL's hard edge (every free parameter but the cutoffs) improved on the
      soft-edged one and is what the values, errors and verdict are (`history` and
      `param_history` then run through both solves, the first's losses those of its soft edge).
    - `warnings`: undetermined combinations, parameters at bounds; `undetermined`: the
      combinations as tuples of field paths; `sigma`: `sqrt(RSS / (m - n))` over the *live*
      residuals (those some parameter moves: uncovered, masked and saturated pixels carry no
      information, so they count neither in RSS nor in m; the standard errors use this).
    """

    scene: Any
    views: list
    parameters: list[ParameterRow]
    result: str
    code: int
    message: str
    success: bool
    rms: float
    loss: float
    n_residuals: int
    steps: int
    compile_time: float
    solve_time: float
    warm_start_time: float
    history: np.ndarray
    param_history: np.ndarray
    warnings: list[str]
    undetermined: list[tuple[str, ...]]
    sigma: float
    solver: str
    free: tuple[str, ...]
    singular_values: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    prepare_time: float = 0.0
    fast_path: bool = True
    spot_softness: float = 0.0
    terms_path: bool = False
    compressed_jacobian: bool = False
    refined_hard_edge: bool = False

    # --- views of the table ---------------------------------------------------------------
    def _by_path(self, attr: str) -> dict[str, np.ndarray]:
        out: dict[str, list] = {}
        for r in self.parameters:
            out.setdefault(r.path, []).append(getattr(r, attr))
        return {k: np.asarray(v) for k, v in out.items()}

    @property
    def values(self) -> dict[str, np.ndarray]:
        """Fitted components per free path (e.g. `values["objects[0].material.diffuse"]`)."""
        return self._by_path("value")

    @property
    def starts(self) -> dict[str, np.ndarray]:
        return self._by_path("start")

    @property
    def stderrs(self) -> dict[str, np.ndarray]:
        return self._by_path("stderr")

    def value(self, path: str) -> np.ndarray:
        """Fitted components of one path, with `fit`'s shorthands: `material.X` and
        `back_material.X` for objects[0]'s, `light.X` for lights[0]'s, `k_d` and the other
        aliases."""
        v = self.values
        if path in v:
            return v[path]
        alt = _ALIASES.get(path, path)
        if alt.startswith(("material.", "back_material.")):
            alt = "objects[0]." + alt
        elif alt.startswith("light."):
            alt = "lights[0]." + alt[len("light."):]
        if alt in v:
            return v[alt]
        raise KeyError(f"{path!r} is not a fitted path; fitted: {', '.join(v)}")

    def table(self) -> list[dict]:
        """The parameter table as dicts (name, path, start, value, stderr, bound, ...)."""
        return [r.as_dict() for r in self.parameters]

    def as_dict(self) -> dict:
        """Everything but the scenes, JSON-ready (for reports)."""
        return dict(
            solver=self.solver, free=list(self.free), result=self.result, code=self.code,
            message=self.message, success=self.success, rms=_jsonable(self.rms),
            loss=_jsonable(self.loss), n_residuals=self.n_residuals, steps=self.steps,
            compile_time=self.compile_time, solve_time=self.solve_time,
            warm_start_time=self.warm_start_time, prepare_time=self.prepare_time,
            sigma=_jsonable(self.sigma), spot_softness=self.spot_softness,
            refined_hard_edge=self.refined_hard_edge, parameters=self.table(),
            warnings=list(self.warnings),
            undetermined=[list(u) for u in self.undetermined],
            history=[_jsonable(h) for h in self.history])

    def to_json(self, **kw) -> str:
        return json.dumps(self.as_dict(), **kw)

    def summary(self) -> str:
        """A plain-text report: the parameter table, the verdict, RMS, steps and timings."""
        head = ("parameter", "start", "fitted", "std. error", "bound")
        rows = []
        for r in self.parameters:
            err = "undetermined" if r.undetermined else _fmt(r.stderr)
            bound = r.bound + (" (at bound)" if r.at_bound else "")
            rows.append((r.name, _fmt(r.start), _fmt(r.value), err, bound))
        widths = [max(len(h), *(len(row[i]) for row in rows)) if rows else len(h)
                  for i, h in enumerate(head)]
        line = "  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True))
        out = [line, "  ".join("-" * w for w in widths)]
        out += ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)) for row in rows]
        out.append("")
        out.append(f"result: {self.result} ({self.message})")
        out.append(f"solver: {self.solver}, {self.steps} steps; RMS residual {self.rms:.4g} over "
                   f"{self.n_residuals} residuals")
        out.append(f"time: prepare {self.prepare_time:.3f} s, compile {self.compile_time:.3f} s, "
                   f"solve {self.solve_time:.3f} s (warm start {self.warm_start_time:.3f} s)")
        for w in self.warnings:
            out.append(f"warning: {w}")
        return "\n".join(out)

    def __str__(self) -> str:
        return self.summary()
