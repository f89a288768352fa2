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

__all__ = ["cutoff_intervals"]

_FIRST_STEP = 0.01    # degrees
_BISECTIONS = 8


def _hard_effects(effects):
    """Per target the effects with GL's hard cone edge (`spot_softness` 0)."""
    return tuple(tuple(dataclasses.replace(e, spot_softness=0.0) for e in per)
                 for per in effects)


def _residual_images(st, data, values, effects):
    """Per target the weighted (H, W, C) render with `values` (scene units) under `effects`."""
    out = []
    for t, sc in enumerate(target_scenes(st, data, values)):
        if st.fast:
            img = st.backend.shade_fragments(sc, data["frags"][t], effects=effects[t])
        else:
            img = st.backend.render(sc, effects=effects[t])
        n_ch = len(st.channels[t])
        out.append(np.asarray(img[..., :n_ch], np.float64)
                   * np.asarray(data["weights"][t], np.float64))
    return out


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
