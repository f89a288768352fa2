"""How far a fitted spot cutoff can move before GL's hard-edged render of the targets changes.

A free spot cutoff is fitted with a soft cone edge (a logistic of width `spot_softness` in
cosine units, `difflight._lighting`), because GL's hard edge has no gradient. The logistic's
tails reach every lit pixel, so the Jacobian at the solution sees the cutoff even where no
pixel is near the cone's edge, and its standard error came out confidently small: a spot whose
cone (25 degrees) was wider than the lit part of a torus was fitted to 28.08 +- 0.06 degrees,
while every cutoff from 23.7 up to 90 degrees rendered the target's pixels alike.

`cutoff_intervals` asks GL's equation instead. From the fitted value it steps the cutoff
outwards (0.01 degrees, doubling) on each side, with the hard edge and everything else as
fitted, until the weighted residual vector of the targets changes by the noise threshold of
the uncertainty analysis (`fitting._uncertainty`) or the bound (0 or 90 degrees) is reached,
then bisects the last step. The interval between the two sides is what the targets say about
the cutoff; `fitting._fit.build_result` reports its spread (the standard deviation of a
uniform distribution over it, `width / sqrt(12)`) where it exceeds the Jacobian's standard
error, and a warning naming the interval.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np

from . import _free as F
from ._views import target_scenes

__all__ = ["cutoff_intervals", "hard_rss", "polish_cutoffs", "render_rss"]

_FIRST_STEP = 0.01    # degrees
_BISECTIONS = 8


def _hard_effects(effects):
    """Per target the effects with GL's hard cone edge (`spot_softness` 0)."""
    return tuple(tuple(dataclasses.replace(e, spot_softness=0.0) for e in per)
                 for per in effects)


def _unplanned(sc):
    """`sc` without the binning plan and slot count a fit that moves the visibility gives it
    (`_fit._planned`): rendered as `difflight.render` renders the returned scene."""
    r = getattr(sc, "raster", None)
    if r is None or (getattr(r, "plan", None) is None and getattr(r, "slots", None) is None):
        return sc
    return dataclasses.replace(sc, raster=dataclasses.replace(r, plan=None, slots=None))


def _residual_images(st, data, values, effects):
    """Per target the weighted (H, W, C) render with `values` (scene units) under `effects`."""
    out = []
    for t, sc in enumerate(target_scenes(st, data, values)):
        if st.fast:
            img = st.backend.shade_fragments(sc, data["frags"][t], effects=effects[t])
        else:
            img = st.backend.render(_unplanned(sc), effects=effects[t])
        n_ch = len(st.channels[t])
        out.append(np.asarray(img[..., :n_ch], np.float64)
                   * np.asarray(data["weights"][t], np.float64))
    return out


def hard_rss(st, data, xs: Sequence[np.ndarray]) -> float:
    """The residual sum of squares of the fitted values `xs` rendered with GL's hard cone
    edge: what the returned scene renders (the fit's own RSS is that of the soft edge)."""
    return render_rss(st, data, xs, _hard_effects(st.effects))


def render_rss(st, data, xs: Sequence[np.ndarray], effects) -> float:
    """The residual sum of squares of the fitted values `xs` as the returned scene renders
    them under `effects` (without the fit's binning plan)."""
    dtype = np.dtype(F.dtype_of(data["scene"]))
    imgs = _residual_images(st, data, [jnp.asarray(x, dtype) for x in xs], effects)
    return float(sum(np.sum((a - np.asarray(t, np.float64) * np.asarray(w, np.float64)) ** 2)
                     for a, t, w in zip(imgs, data["targets"], data["weights"], strict=True)))


def _edge_width(c: float, softness: float) -> float:
    """The soft edge's width in degrees at cutoff `c`: `softness` is in cosine units."""
    return float(np.degrees(softness / max(np.sin(np.radians(c)), 1e-3)))


def polish_cutoffs(st, data, xs: Sequence[np.ndarray], softness: float, n: int = 6,
                   levels: int = 6) -> tuple[list[np.ndarray], float]:
    """`xs` with each free spot cutoff moved to where, within three soft-edge widths of the
    fit, its hard-edged renders fit the targets best, where that beats the fitted value; and
    the hard-edged RSS of the values returned (`hard_rss`, not computed again).

    The soft edge biases the cutoff by a fraction of its width (a plane under a spot of 20
    degrees: fitted 20.0195, whose GL render then missed the target by RMS 0.026 on the cone's
    rim, while every cutoff in [19.98, 20.01] renders it exactly). The hard edge's residual is
    a step function of the cutoff (a pixel enters the cone at each step), about unimodal
    around the best cutoff, so a grid of `2 n + 1` cutoffs zooms in on its best point (`levels`
    times, to each grid's neighbours of it) until the best value spans several grid points:
    the middle of that run is taken.
    """
    xs = [np.asarray(x, np.float64).copy() for x in xs]
    rss = None
    for i, p in enumerate(st.params):
        if p.keys[-1] != "spot_cutoff":
            continue

        def rss_at(c, i=i):
            vals = list(xs)
            vals[i] = np.asarray([c])
            return hard_rss(st, data, vals)

        c0 = float(xs[i][0])
        r0 = rss_at(c0)
        lo, hi = c0 - 3.0 * _edge_width(c0, softness), c0 + 3.0 * _edge_width(c0, softness)
        best_c, best_r = c0, r0
        for _ in range(levels):
            grid = np.clip(np.linspace(lo, hi, 2 * n + 1), p.lo, p.hi)
            r = np.asarray([rss_at(c) for c in grid])
            b = int(np.argmin(r))
            tie = 1e-12 * max(r[b], 1e-300)
            a, e = b, b                    # the run of equal residuals around the best
            while a > 0 and abs(r[a - 1] - r[b]) <= tie:
                a -= 1
            while e < grid.size - 1 and abs(r[e + 1] - r[b]) <= tie:
                e += 1
            if r[b] < best_r:
                best_c, best_r = 0.5 * (grid[a] + grid[e]), float(r[b])
            if e - a >= 2:                 # inside the best step: resolved
                break
            step = grid[1] - grid[0]
            lo, hi = grid[a] - step, grid[e] + step
        if best_r < r0 * (1.0 - 1e-9):
            xs[i][0] = best_c
            rss = best_r
        else:
            rss = r0
    return xs, (hard_rss(st, data, xs) if rss is None else rss)


def cutoff_intervals(st, data, xs: Sequence[np.ndarray], threshold: float) -> dict:
    """Per free spot cutoff (its index in `st.params`): the interval `(lo, hi)` of cutoffs,
    degrees, around the fitted `xs` whose hard-edged renders of all targets differ from the
    fitted one's by less than `threshold` (2-norm of the weighted residual change). For fits
    whose effects soften the cone edge (the caller checks)."""
    eff = _hard_effects(st.effects)
    dtype = np.dtype(F.dtype_of(data["scene"]))
    values = [jnp.asarray(x, dtype) for x in xs]
    ref = _residual_images(st, data, values, eff)

    def alike(i, c):
        vals = list(values)
        vals[i] = jnp.asarray([c], dtype)
        imgs = _residual_images(st, data, vals, eff)
        change = np.sqrt(sum(float(np.sum((a - b) ** 2)) for a, b in zip(imgs, ref,
                                                                          strict=True)))
        return change < threshold

    out = {}
    for i, p in enumerate(st.params):
        if p.keys[-1] != "spot_cutoff":
            continue
        c0 = float(np.asarray(xs[i])[0])
        ends = []
        for sign, bound in ((-1.0, p.lo), (1.0, p.hi)):
            inner, step = c0, _FIRST_STEP
            outer = None
            while True:
                c = c0 + sign * step
                if sign * (c - bound) >= 0:       # reached the bound
                    c = bound
                if not alike(i, c):
                    outer = c
                    break
                inner = c
                if c == bound:
                    break
                step *= 2.0
            if outer is not None:
                for _ in range(_BISECTIONS):
                    mid = 0.5 * (inner + outer)
                    if alike(i, mid):
                        inner = mid
                    else:
                        outer = mid
            ends.append(inner)
        out[i] = (ends[0], ends[1])
    return out
