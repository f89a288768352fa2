"""A second solve with GL's hard cone edge, after a fit that saw a spot through a soft edge.

A free spot cutoff (or a free spot direction) is fitted with a soft cone edge
(`ShadeEffects.spot_softness`), since GL's hard edge has no gradient. The optimum of the soft
model is not GL's: the soft edge biases the direction and the exponent too, not only the
cutoff that `_cutoff.polish_cutoffs` moves to the hard edge's best. From a GL render of a
spot (cutoff 25, exponent 10) on a 48 px sphere the soft fit ended 0.45 degrees off in
direction and at exponent 9.74 +- 0.015, "converged", while the true scene renders the target
exactly.

`refine` runs the fit again from the polished result with the hard edge and every free
parameter but the cutoffs (which have no gradient there), polishes the cutoffs again on the
new values, and keeps the second solve where it lowers the hard-edged residual. Inside the cone
the exponent and the direction move the falloff smoothly, so the second solve sees them in GL's
own model, and its standard errors are GL's. Where nothing but the edge tells the direction
(exponent 0) the hard solve cannot move it, does not lower the residual, and the first result
stands. The cutoff keeps the first solve's standard error (from the interval of cutoffs GL
renders alike, `_cutoff.cutoff_intervals`).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from . import _free as F
from ._cutoff import polish_cutoffs
from ._solvers import result_message

__all__ = ["refine", "free_specs"]


def free_specs(scene, p) -> list[str] | None:
    """Path strings that `parse_free` turns into `p` again (its components), or None."""
    if p.kind == "direction" or not p.labels:      # a unit vector, or a scalar
        specs = [p.path]
    else:      # each component: `[k]` of a vector (`.r` is `[0]`), a matrix entry's `[i,j]`
        specs = [p.path + (lab if lab.startswith("[") else f"[{k}]")
                 for k, lab in zip(p.components, p.labels, strict=True)]
    try:
        back = F.parse_free(scene, specs)
    except ValueError:
        return None
    if len(back) != 1 or back[0].components != p.components or back[0].kind != p.kind:
        return None
    return specs


_AT_BOUND = "at a bound of its range: "    # (`fit`'s warning, listing the components)
_ROUNDS = 4    # hard-edged solves, each after the cutoffs' polish on the last one's values


def _values(params, second, cut_values):
    """Per parameter of the first fit: the second solve's values, `cut_values` for cutoffs."""
    by_path: dict[str, list] = {}
    for r in second.parameters:
        by_path.setdefault(r.path, []).append(r.value)
    return [np.asarray(cut_values[p.path] if p.keys[-1] == "spot_cutoff" else by_path[p.path],
                       np.float64) for p in params]


def _history(params, second, xs):
    """The second solve's parameter history with the cutoffs' columns (held at `xs`)."""
    out = np.empty((second.param_history.shape[0], sum(p.n_comp for p in params)))
    j = j2 = 0
    for p, x in zip(params, xs, strict=True):
        for k in range(p.n_comp):
            if p.keys[-1] == "spot_cutoff":
                out[:, j] = x[k]
            else:
                out[:, j] = second.param_history[:, j2]
                j2 += 1
            j += 1
    return out


def _cutoff_spread(st, cut, cut_values, first_rows, scene, views, specs, fit_again) -> dict:
    """Per component name of the other parameters, how far their hard-edged solution moves
    when each cutoff moves by its standard error (half the difference of solves at `c +- se`).

    The hard-edged solves hold the cutoffs, so their standard errors are conditional on them;
    the cutoff's own error (the interval of cutoffs GL renders alike) moves the direction and
    exponent that fit best, and the reported errors add this in quadrature. (From a GL render of
    a 25-degree spot, exponent 10: exponent 9.849 +- 0.005 conditional, 28 errors off the
    truth, with the cutoff 24.87 +- 0.12.)"""
    out: dict[str, float] = {}
    for p in cut:
        se = first_rows[p.component_names[0]].stderr
        if not (np.isfinite(se) and se > 0):
            continue
        c = float(np.asarray(cut_values[p.path])[0])
        ends = []
        for sign in (1.0, -1.0):
            cv = [jnp.asarray([float(np.clip(c + sign * se, p.lo, p.hi))])]
            r = fit_again(F.set_values(scene, [p], cv), views and
                          [F.set_values(v, [p], cv) for v in views], specs)
            ends.append({row.name: row.value for row in r.parameters})
        half = abs(float(np.clip(c + se, p.lo, p.hi) - np.clip(c - se, p.lo, p.hi))) / 2.0
        scale = se / half if half > 0 else 0.0
        for nm, v in ends[0].items():
            d = 0.5 * abs(v - ends[1][nm]) * scale
            out[nm] = float(np.hypot(out.get(nm, 0.0), d))
    return out


def refine(first, problem, fit_again, softness: float, rms_tol):
    """`first` (a FitResult of a soft-edged fit of `problem`) improved by hard-edged solves of
    its non-cutoff parameters, `fit_again(scene, views, free) -> FitResult`, each followed by
    the cutoffs' polish (up to `_ROUNDS`, while they lower the hard-edged residual); `first`
    where the first of them does not or there is nothing to solve. The verdict is the last
    solve's, judged on the RMS after the polish against `rms_tol`."""
    st = problem.structure
    if not any(p.keys[-1] != "spot_cutoff" for p in st.params):
        return first
    specs = []
    for p in st.params:
        if p.keys[-1] == "spot_cutoff":
            continue
        s = free_specs(first.scene, p)
        if s is None:              # (a selection `parse_free` cannot spell back)
            return dataclasses.replace(first, warnings=list(first.warnings) + [
                f"{p.path}: this selection of components could not be solved again with "
                "GL's hard cone edge; the values are the soft edge's optimum (free the whole "
                "field, or pass refine_hard_edge=False to silence this)"])
        specs += s
    cut = [p for p in st.params if p.keys[-1] == "spot_cutoff"]
    cut_values = {p.path: first.values[p.path] for p in cut}
    scene, views, loss = first.scene, first.views or None, first.loss
    rounds = []
    for _ in range(_ROUNDS):
        second = fit_again(scene, views, specs)
        if not np.isfinite(second.loss) or not second.loss < loss * (1.0 - 1e-9):
            break
        xs, rss = polish_cutoffs(st, problem.data, _values(st.params, second, cut_values),
                                 softness)
        rss = min(rss, 2.0 * second.loss)        # (the polish only takes improvements)
        moved = any(not np.array_equal(x, cut_values[p.path])
                    for p, x in zip(st.params, xs, strict=True) if p in cut)
        cut_values = {p.path: x for p, x in zip(st.params, xs, strict=True) if p in cut}
        cut_x = [jnp.asarray(cut_values[p.path]) for p in cut]
        scene = F.set_values(second.scene, cut, cut_x)
        views = [F.set_values(v, cut, cut_x) for v in second.views] or None
        rounds.append((second, xs, rss))
        loss = 0.5 * rss
        if not moved:          # the next solve would start where this one ended
            break
    if not rounds:
        return first
    second, xs, rss = rounds[-1]
    rows, first_rows = [], {r.name: r for r in first.parameters}
    second_rows = {r.name: r for r in second.parameters}
    spread = _cutoff_spread(st, cut, cut_values, first_rows, scene, views, specs, fit_again)
    for p, x in zip(st.params, xs, strict=True):
        for k, nm in enumerate(p.component_names):
            if p.keys[-1] == "spot_cutoff":
                rows.append(dataclasses.replace(first_rows[nm], value=float(x[k]),
                                                at_bound=bool(F.at_bound(p, x)[k])))
            else:
                r2 = second_rows[nm]
                rows.append(dataclasses.replace(
                    r2, start=first_rows[nm].start,
                    stderr=float(np.hypot(r2.stderr, spread.get(nm, 0.0)))))
    m = first.n_residuals
    rms = float(np.sqrt(rss / m)) if m else float("nan")
    name, message, success = second.result, second.message, second.success
    if name == "target_not_reached" and rms_tol is not None and rms <= rms_tol:
        name, message, success = "converged", result_message(second.code), True
    # the cutoffs are not free in the hard-edged solves: what the first fit found about them
    # (undetermined, the interval GL renders alike) stands, their bounds are the polish's
    cut_paths = [p.path for p in cut]
    cut_warnings = [w for w in first.warnings if any(c in w for c in cut_paths)
                    and not w.startswith(_AT_BOUND)]
    cut_hits = [f"{nm} = {x[k]:g}" for p, x in zip(st.params, xs, strict=True) if p in cut
                for k, nm in enumerate(p.component_names) if F.at_bound(p, x)[k]]
    if cut_hits:
        cut_warnings.append(_AT_BOUND + ", ".join(cut_hits)
                            + " (the standard error ignores the bound)")
    undetermined = [u for u in first.undetermined if any(c in u for c in cut_paths)]
    undetermined += [u for u in second.undetermined if u not in undetermined]
    runs = [first] + [r[0] for r in rounds]
    phist = [first.param_history] + [_history(st.params, r, x) for r, x, _ in rounds]
    return dataclasses.replace(
        second, scene=scene, views=views or [], parameters=rows, rms=rms, loss=0.5 * rss,
        n_residuals=m, result=name, message=message, success=success,
        steps=sum(r.steps for r in runs), compile_time=sum(r.compile_time for r in runs),
        solve_time=sum(r.solve_time for r in runs),
        warm_start_time=sum(r.warm_start_time for r in runs),
        prepare_time=sum(r.prepare_time for r in runs),
        history=np.concatenate([r.history for r in runs]),
        param_history=np.concatenate([h for h in phist if h.size] or [phist[-1]]),
        warnings=cut_warnings + list(second.warnings), undetermined=undetermined,
        free=first.free,
        spot_softness=softness, refined_hard_edge=True)
