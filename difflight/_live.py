"""The covered pixels of cached fragments as a gather table: colours without a scatter.

A material fit compares only pixels some fragment covers (the others show the background
whatever the material). `live_pixels(fragments)` lists them once, on the host (the fragments
must be concrete), with, per pixel, the processed slots that land in it (over all its S x S
samples). `shade_live` then gives their RGBA by gathers: on XLA:CPU a forward-mode Jacobian
through the image's scatter-add costs several times the gather table's (batched scatters are
serial loops), and the residual has only the live rows.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from ._compact import _round_up
from ._params import concrete_value
from ._raster import Fragments
from ._shading import SceneTerms, slot_channels

__all__ = ["LivePixels", "live_pixels", "shade_live", "shade_live_channels"]


class LivePixels(eqx.Module):
    """P covered output pixels (padded; `valid` marks the real ones).

    - `pixels`: flat index `row * W + col` of each (padding: 0);
    - `slots`: (P, M) positions in `fragments.slots` of the slots inside the pixel (padding:
      one past the end, gathered as 0);
    - `background`, `coverage`: the pixel's background weight and alpha (box-filtered);
    - `in_order` (static): the table is the identity (hard mode without supersampling: one
      slot per covered pixel, the slots in pixel order, as many, padding weightless), so
      `shade_live` skips the gather.
    """

    pixels: Array
    slots: Array
    valid: Array
    background: Array
    coverage: Array
    in_order: bool = eqx.field(default=False, static=True)


def _round_pow2(n: int) -> int:
    return 1 << max(0, int(n) - 1).bit_length()


def live_pixels(fragments: Fragments) -> LivePixels:
    """The `LivePixels` of concrete `fragments` (raises ValueError inside a `jit`)."""
    face = concrete_value(fragments.face)
    idx = concrete_value(fragments.slots)
    if face is None or idx is None:
        raise ValueError("live_pixels needs concrete fragments: call it outside jit, on the "
                         "result of difflight.rasterize")
    HS, WS, K = face.shape
    S = int(fragments.samples)
    W = WS // S
    n_proc = idx.shape[0]
    N0 = HS * WS * K
    flat_face = face.reshape(-1)
    ok = (idx < N0) & (flat_face[np.minimum(idx, N0 - 1)] >= 0)
    pos = np.flatnonzero(ok)
    sample = idx[pos] // K
    pix = (sample // WS // S) * W + (sample % WS) // S
    order = np.argsort(pix, kind="stable")
    pix, pos = pix[order], pos[order]
    uniq, start, counts = np.unique(pix, return_index=True, return_counts=True)
    P = min(_round_up(max(uniq.size, 1)), (HS // S) * W)
    P = max(P, uniq.size, 1)
    M = _round_pow2(int(counts.max()) if counts.size else 1)
    table = np.full((P, M), n_proc, np.int32)
    rank = np.arange(pix.size) - np.repeat(start, counts)
    table[np.repeat(np.arange(uniq.size), counts), rank] = pos
    pixels = np.zeros(P, np.int32)
    pixels[:uniq.size] = uniq
    valid = np.zeros(P, bool)
    valid[:uniq.size] = True
    dtype = fragments.slot_bary.dtype
    bgw = np.asarray(fragments.background, np.float64)
    cov = np.asarray(fragments.coverage, np.float64)
    if S > 1:
        bgw = bgw.reshape(HS // S, S, W, S).mean(axis=(1, 3))
        cov = cov.reshape(HS // S, S, W, S).mean(axis=(1, 3))
    # hard mode without supersampling: one slot per pixel, the slots already in pixel order
    # (and as many), padding slots weightless: the gather is the identity and is skipped
    n = uniq.size
    in_order = bool(M == 1 and n_proc == P and np.array_equal(table[:n, 0], np.arange(n))
                    and not ok[n:].any())
    return LivePixels(pixels=jnp.asarray(pixels), slots=jnp.asarray(table),
                      valid=jnp.asarray(valid), in_order=in_order,
                      background=jnp.asarray(bgw.reshape(-1)[pixels], dtype),
                      coverage=jnp.asarray(cov.reshape(-1)[pixels], dtype))


def shade_live_channels(scene, fragments: Fragments, terms: SceneTerms, live: LivePixels,
                        effects=None) -> tuple[Array, Array, Array, Array]:
    """The R, G, B, A of the live pixels as four (P,) arrays (padding rows: meaningless, mask
    them with `live.valid`):
    `shade_live` unstacked. A residual built channel by channel from these needs no
    transpose of (P, 4) rows (on XLA:CPU the strided copy cost as much as the shading)."""
    if effects is not None and tuple(effects) != terms.effects:
        raise ValueError("effects differ from those the terms were made with")
    contrib, _ = slot_channels(scene, fragments, terms.effects, terms, store=False)
    S = fragments.samples
    if not live.in_order:
        contrib = [jnp.take(c, live.slots, axis=0, mode="fill", fill_value=0).sum(axis=1)
                   for c in contrib]
    if S > 1:
        contrib = [c / (S * S) for c in contrib]
    bg = jnp.asarray(scene.background, contrib[0].dtype)
    rgb = tuple(c + live.background * bg[i] for i, c in enumerate(contrib))
    return rgb + (live.coverage,)


def shade_live(scene, fragments: Fragments, terms: SceneTerms, live: LivePixels,
               effects=None) -> Array:
    """(P, 4) RGBA of the live pixels (padding rows: meaningless, mask them with `live.valid`),
    `== image.reshape(-1, 4)[live.pixels]` of `shade_terms` (pure: call inside your jit). The
    materials are applied under the terms' effects (`effects`, if given, must be those)."""
    return jnp.stack(shade_live_channels(scene, fragments, terms, live, effects), axis=-1)
