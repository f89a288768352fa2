"""A warning for fits that move a soft raster's visibility while its K candidates truncate.

The soft rasteriser keeps the K candidates with the largest weights per sample
(`RasterSettings.candidates`, `difflight._candidates`). Where the K-th kept candidate still
carries a noticeable share of a pixel's weight, the dropped ones can carry as much, and the
render jumps where a kept and a dropped face swap ranks. A fit that moves the visibility
(pose, vertices, camera, sigma) can stop at such a jump and call it converged: a translation
fit of the 32 x 32 test sphere (sigma 0.5 px^2, K = 8) stopped 4e-3 off with RMS 4e-4, where
the loss fell from 2.8e-4 to 1.2e-6 a tenth of the way to the truth. In that scene the
smallest kept weight reached 12% of a pixel's total with K = 8, 5% with 16 and 0.2% with 32
(which removed the jump). `truncation_warning` measures it on the fitted scenes.
"""

from __future__ import annotations

import numpy as np

__all__ = ["truncation_warning", "kept_weight_share"]

_SHARE = 1e-3   # the smallest kept weight's share of a pixel above which the warning is given


def kept_weight_share(fragments) -> tuple[int, float]:
    """Pixels (samples) whose K slots are all filled and whose smallest kept weight is above
    `_SHARE` of their total, and the largest such share."""
    face = np.asarray(fragments.face)
    w = np.asarray(fragments.weight, np.float64)
    full = (face >= 0).all(-1)
    smallest = np.where(face >= 0, w, np.inf).min(-1)
    share = np.where(full, smallest / np.maximum(w.sum(-1), np.finfo(np.float64).tiny), 0.0)
    return int(np.count_nonzero(share > _SHARE)), float(share.max(initial=0.0))


def truncation_warning(scenes, rasterize) -> str | None:
    """The warning for the fitted `scenes` (one per target) in soft mode, or None."""
    worst, count, K = 0.0, 0, None
    for sc in scenes:
        raster = getattr(sc, "raster", None)
        if raster is None or raster.mode != "soft":
            continue
        frags = rasterize(sc)
        if not hasattr(frags, "weight"):
            return None
        n, share = kept_weight_share(frags)
        count += n
        worst = max(worst, share)
        K = raster.candidates
    if count == 0:
        return None
    return (f"soft raster with K = {K} candidates: in {count} samples the last kept one still "
            f"carries up to {worst:.1%} of the weight, so faces beyond it were dropped and the "
            "render jumps where they swap ranks; a fit that moves the visibility can stop at "
            "such a jump (raise RasterSettings.candidates)")
