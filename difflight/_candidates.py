"""Candidate search (no gradient): per sample, the K best triangles of its tile.

A `jax.lax.scan` over rounds: round m evaluates face m of every tile on that tile's samples
and updates per-sample running results, elementwise, so nothing of size pixels x faces is ever
stored (XLA:CPU runs such a fused loop at a fraction of a nanosecond per face-sample, while a
materialised (pixels, M) array followed by `top_k` costs tens of nanoseconds per element).

- hard: the nearest covering face. A sample centre is inside when every edge function is
  positive, or zero on a *bottom* or *left* edge (Mesa's rule: the top-left rule of its y-down
  memory order; in GL's y-up window a bottom edge is horizontal with the inside above it, a
  left edge has the inside on its right), so a centre exactly on an edge shared by two
  triangles belongs to exactly one of them. Depth test
  GL_LESS on the window depth interpolated linearly in screen space, against the cleared
  depth 1; ties keep the earlier face (draw order). A sample exists only where `z_w >= 0`
  (the near plane clips per fragment).
- soft: the K largest selection keys, kept sorted by insertion (packed with the face's
  position in the tile list into one int32, see `tile_candidates`). The key estimates the
  softmax logit `log D + z_n / gamma` of `_raster.py` as `-d^2 / sigma + (1 - z) / gamma`
  outside the triangle (`d` the distance to it: to its nearest edge *segment*) and `(1 - z) /
  gamma` inside: `min(0, x)` for `log_sigmoid(x)`, within log 2 of it, so the kept candidates
  are those with the largest weights up to that factor. A face qualifies where its coverage
  is at least the cutoff (the triangle within the margin distance `m`; the binning's boxes,
  enlarged by `m`, hold every such sample, so which faces qualify does not depend on the tile
  size). Which K of them are kept can: the packed key gives its low `ceil(log2 M)` bits to the
  position (M = the plan's faces per tile), so keys that differ only in those bits tie and the
  earlier face wins, and M changes with the tile size and with a plan reused from a larger
  scene of the same structure. Where more than K faces qualify, such a near-tie at the K-th
  slot swaps a face of weight ~1e-5 (seen: 4.4e-3 in 2 of 2,304 pixels, sigma 2, K 16).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from ._binning import COVERAGE_CUTOFF, RasterPlan, tile_side
from ._numerics import safe_divide, soft_width
from ._window import signed_area2

__all__ = ["edge_table", "n_candidates", "tile_candidates", "PACKED_TABLE"]


def edge_table(fs, along: bool = False):
    """Per face, as separate (F,) arrays: edge coefficients (a, b, c) with `e = a x + b y + c`
    >= 0 inside, top-left flags and 1/|edge| for the three edges, then 1/|A|, the first corner's
    depth and the other two's differences to it, and validity; with `along`, then per edge
    (alpha, beta, gamma) with `t = alpha x + beta y + gamma` the position along the edge (0 and 1
    at its ends), for the distance to the edge *segment* (soft mode's keys).

    Each edge's coefficients are computed from its endpoints in a canonical order (lexicographic
    on (x, y)) and then negated as needed, so two triangles sharing an edge get exactly opposite
    edge functions: a sample exactly on the edge has e == 0 in both and the fill rule gives it
    to exactly one of them. The corners themselves are taken in that order too (the table's
    edge i is opposite canonical corner i), so the depth sum and 1/|A| do not depend on where
    the face's list starts or on its winding: a triangle listed twice, once reversed (a
    "double-sided" export), ties exactly and the earlier copy wins, as draw order says. Before,
    the reversed copy won a quarter of the pixels by rounding (Mesa: 3 %).
    """
    x, y, z, parity = _canonical_corners(fs["x"], fs["y"], fs["z"])
    # the orientation of the canonical order: the face's, times the permutation's parity
    s = jnp.where(fs["area"] > 0, 1.0, -1.0) * parity
    cols, tcols = [], []
    for i in range(3):
        px, py = x[(i + 1) % 3], y[(i + 1) % 3]
        qx, qy = x[(i + 2) % 3], y[(i + 2) % 3]
        swap = (qx < px) | ((qx == px) & (qy < py))
        ax, ay = jnp.where(swap, qx, px), jnp.where(swap, qy, py)
        bx, by = jnp.where(swap, px, qx), jnp.where(swap, py, qy)
        # e = (bx - ax)(Y - ay) - (by - ay)(X - ax) = a X + b Y + c
        a = -(by - ay)
        b = bx - ax
        c = (by - ay) * ax - (bx - ax) * ay
        sign = jnp.where(swap, -1.0, 1.0) * s
        a, b, c = a * sign, b * sign, c * sign
        # direction of the edge walked counter-clockwise (inside on the left). The fill rule
        # is Mesa's (gallium's top-left rule in y-down memory order): a left edge (inside on
        # its right) or, in GL's y-up window, a *bottom* edge (horizontal, inside above)
        dx, dy = (qx - px) * s, (qy - py) * s
        top_left = (dy < 0) | ((dy == 0) & (dx > 0))
        inv_len = safe_divide(1.0, jnp.sqrt(dx * dx + dy * dy))
        cols += [a, b, c, top_left.astype(a.dtype), inv_len]
        # t = (P - A).(B - A) / |B - A|^2
        ex, ey = bx - ax, by - ay
        il2 = inv_len * inv_len
        tcols += [ex * il2, ey * il2, -(ax * ex + ay * ey) * il2]
    inv_area = safe_divide(1.0, jnp.abs(signed_area2(x[0], y[0], x[1], y[1], x[2], y[2])))
    # depths as z0 and the differences to it: the plane form `z0 + l1 dz1 + l2 dz2` is exact for
    # a face of constant depth (a weighted sum with weights that add up to 1 only to rounding
    # put float32 depths of 0.99999994 at >= 1, past GL_LESS against the cleared 1: 603 of
    # 2,304 pixels of a quad at 1e7 x near were holes, Mesa draws them all)
    cols += [inv_area, z[0], z[1] - z[0], z[2] - z[0], fs["valid"].astype(inv_area.dtype)]
    return tuple(cols + tcols) if along else tuple(cols)   # 20 (29) arrays of shape (F,)


def _before(x, y, i, j):
    """Corner i comes before corner j: lexicographic on (x, y), ties by list position."""
    return (x[i] < x[j]) | ((x[i] == x[j]) & ((y[i] < y[j]) | ((y[i] == y[j]) & (i < j))))


def _canonical_corners(x, y, z):
    """The three corners' x, y, z in the canonical (lexicographic) order, and the order's
    parity: +1 where it is an even permutation of the list's, -1 where odd."""
    rank = [sum(_before(x, y, j, i).astype(jnp.int32) for j in range(3) if j != i)
            for i in range(3)]
    out = [[jnp.where(rank[0] == k, v[0], jnp.where(rank[1] == k, v[1], v[2]))
            for k in range(3)] for v in (x, y, z)]
    r0, r1 = rank[0], rank[1]
    even = ((r0 == 0) & (r1 == 1)) | ((r0 == 1) & (r1 == 2)) | ((r0 == 2) & (r1 == 0))
    return (*out, jnp.where(even, 1.0, -1.0))


_LOG_CUT = math.log(1.0 / COVERAGE_CUTOFF - 1.0)   # D >= cutoff <=> d^2 / sigma <= this

KEY_CHUNK = 1 << 24   # soft mode: selection keys computed at once (int32 entries, 64 MB)

PACKED_TABLE = True  # one row gather of the (F, 20) table per phase (bench_layout.py measured
# the per-round separate columns faster when the keys were computed round by round)


def n_candidates(settings) -> int:
    """K of the Fragments: `candidates` in soft mode, 1 in hard mode (only the visible face
    has a non-zero weight there, so only it is kept)."""
    return 1 if settings.mode == "hard" else settings.candidates


def _sortable(key):
    """float32 -> int32 with the same order (the usual sign-magnitude flip)."""
    b = jax.lax.bitcast_convert_type(key.astype(jnp.float32), jnp.int32)
    return jnp.where(b < 0, b ^ 0x7FFFFFFF, b)


_NONE = -(2 ** 31)  # int32 min: "no candidate" in the packed soft keys


def tile_candidates(scene, table, tile_faces, tile_counts, plan_: RasterPlan, tiles_xy):
    """Per sample, the K best candidate faces, by scans over the tiles' face lists.

    Round m evaluates face m of every tile on all of that tile's pixels and updates per-pixel
    running results (elementwise; nothing of size pixels x faces is stored):

    - hard: the nearest covering face, `z < z_best` (GL_LESS against the depth cleared to 1;
      ties keep the earlier face, as GL's draw order does);
    - soft: the K largest selection keys `-d^2 / sigma + (1 - z) / gamma` (`d` the distance
      outside the triangle, to its nearest edge segment, 0 inside; output pixels), an
      estimate of the softmax logit `log D + z_n / gamma`; a face qualifies where its coverage
      `D = sigmoid(-d^2 / sigma)` is at least the cutoff (`d^2 / sigma <= log(1/c - 1)`).
      The key (float32, mapped to an order-preserving int32) carries the round index in its
      low `ceil(log2 M)` bits (ties then keep the earlier face), so one int32 per slot holds
      key and face, and inserting into the sorted K slots is one `min` and one `max` per
      slot: `new_0 = max(x, k_0)`, `new_j = max(min(x, k_{j-1}), k_j)`.

    Tiles are sorted by face count (descending) so that the rounds of each phase run over a
    prefix of them only (see `_binning._phases`).
    """
    r = scene.raster
    S, T = r.samples, tile_side(scene)
    HS, WS = scene.height * S, scene.width * S
    ntx, nty = tiles_xy
    soft = r.mode == "soft"
    K = n_candidates(r)
    dtype = table[0].dtype
    M = tile_faces.shape[1]
    bits = max(1, int(M - 1).bit_length())
    low = (1 << bits) - 1
    order = jnp.argsort(-tile_counts, stable=True).astype(jnp.int32)
    tf = tile_faces[order]
    jj = jnp.tile(jnp.arange(T), T)
    ii = jnp.repeat(jnp.arange(T), T)
    X_all = ((order % ntx)[:, None] * T + jj[None, :]).astype(dtype) + 0.5     # (n_tiles, T*T)
    Y_all = HS - ((order // ntx)[:, None] * T + ii[None, :]).astype(dtype) - 0.5
    packed = jnp.stack(table, axis=-1) if PACKED_TABLE else None

    def fetch(ids):
        """The table's columns at faces `ids` (any shape), each with a trailing pixel axis."""
        i = jnp.maximum(ids, 0)
        if PACKED_TABLE:
            g = packed[i]
            return [g[..., k][..., None] for k in range(len(table))]
        return [col[i][..., None] for col in table]

    if soft:
        inv_sig = 1.0 / (soft_width(r.sigma, dtype) * (S * S))
        inv_gam = 1.0 / soft_width(r.gamma, dtype)

    def soft_keys(ids, m, X, Y):
        """Packed selection keys of faces `ids` (R, n) (rounds `m` (R,)) on the pixels X, Y
        (n, T*T) of their tiles: (R, n, T*T) int32, `_NONE` where a face does not qualify."""
        d = fetch(ids)
        inside = (ids >= 0)[..., None] & (d[19] > 0)
        es = []
        sd = d2 = None
        for i in range(3):
            a, b, c, _, il = (d[5 * i + k] for k in range(5))
            e = a * X + b * Y + c
            es.append(e)
            di = e * il
            sd = di if sd is None else jnp.minimum(sd, di)
            # squared distance to the edge segment: the line's, plus the part of the edge's
            # direction beyond its ends
            t = d[20 + 3 * i] * X + d[21 + 3 * i] * Y + d[22 + 3 * i]
            beyond = safe_divide(jnp.maximum(jnp.maximum(-t, t - 1.0), 0.0), il)
            di2 = di * di + beyond * beyond
            d2 = di2 if d2 is None else jnp.minimum(d2, di2)
        z0, dz1, dz2 = d[16], d[17], d[18]
        lc = [jnp.maximum(e, 0.0) for e in es]
        tot = lc[0] + lc[1] + lc[2]
        good = tot > 0
        z = z0 + jnp.where(good, (lc[1] * dz1 + lc[2] * dz2) / jnp.where(good, tot, 1.0),
                           (dz1 + dz2) / 3.0)
        # outside, the distance to the triangle is that to its nearest edge segment (the
        # nearest edge *line* can be much nearer: a thin face's key then overestimated its
        # weight by up to 26 nats and pushed out the face holding most of a pixel's weight).
        # A face qualifies where its coverage is at least the cutoff, by its distance to the
        # triangle itself. (Before, within the binning's margin of every edge line: the
        # triangle grown with mitred corners, m / sin(theta/2) beyond a corner of angle
        # theta, cut off wherever the binning's box ended, so a sliver's colour reached 14 px,
        # D = 8e-88, into a farther face with 32-px tiles and not with 8-px ones; and the
        # margin's 1e-3 px of slack became all of it as sigma -> 0, keeping a face whose edge
        # passed 5e-4 px from a centre with D = 0.)
        outside = sd < 0
        near = ~outside | (d2 * inv_sig <= _LOG_CUT)
        inside = inside & near & (z >= 0) & (z < 1)
        key = jnp.where(outside, -d2 * inv_sig, 0.0) + (1.0 - z) * inv_gam
        return jnp.where(inside, (_sortable(key) & ~low) | (low - m[:, None, None]), _NONE)

    def insert(carry, x):
        """The K largest keys, sorted: `new_0 = max(x, k_0)`, `new_j = max(min(x, k_{j-1}),
        k_j)` (elementwise)."""
        new = [jnp.maximum(x, carry[0])]
        for j in range(1, K):
            new.append(jnp.maximum(jnp.minimum(x, carry[j - 1]), carry[j]))
        return tuple(new), None

    def make_step(X, Y):
        def step(carry, xs):
            ids, m = xs
            d = [c[:, 0] for c in fetch(ids)]
            inside = ((ids >= 0) & (d[19] > 0))[:, None]
            es = []
            for i in range(3):
                a, b, c, tl, il = (d[5 * i + k][:, None] for k in range(5))
                e = a * X + b * Y + c
                es.append(e)
                inside = inside & ((e > 0) | ((e == 0) & (tl > 0)))
            z0, dz1, dz2 = d[16][:, None], d[17][:, None], d[18][:, None]
            z = z0 + (es[1] * dz1 + es[2] * dz2) * d[15][:, None]
            zbest, fbest = carry
            take = inside & (z >= 0) & (z < zbest)
            return (jnp.where(take, z, zbest), jnp.where(take, ids[:, None], fbest)), None
        return step

    shape = X_all.shape
    if soft:
        state = tuple(jnp.full(shape, _NONE, jnp.int32) for _ in range(K))
    else:
        state = (jnp.ones(shape, dtype), jnp.full(shape, -1, jnp.int32))
    for lo, hi, n in plan_.phases:
        sub = jax.tree_util.tree_map(lambda a, n=n: a[:n], state)
        ids, rounds = tf[:n, lo:hi].T, jnp.arange(lo, hi, dtype=jnp.int32)
        if soft:
            # all keys of the phase in one vectorised pass ((rounds, tiles, T*T) int32),
            # then only the cheap insertion runs round by round; in chunks of rounds when
            # that array would pass KEY_CHUNK entries (400 stacked screen-filling quads at
            # 512^2 took 2.2 GB, against 0.66 GB in hard mode)
            c = max(1, KEY_CHUNK // (n * shape[1]))
            R = hi - lo
            if R <= c:
                x = soft_keys(ids, rounds, X_all[:n][None], Y_all[:n][None])
                sub, _ = jax.lax.scan(insert, sub, x)
            else:
                nc = -(-R // c)
                pad = nc * c - R          # padding rounds hold no face: their keys are _NONE
                ids_c = jnp.pad(ids, ((0, pad), (0, 0)), constant_values=-1)
                rounds_c = jnp.pad(rounds, (0, pad), constant_values=hi)

                def chunk(carry, xs, n=n):
                    x = soft_keys(xs[0], xs[1], X_all[:n][None], Y_all[:n][None])
                    return jax.lax.scan(insert, carry, x)[0], None
                sub, _ = jax.lax.scan(chunk, sub, (ids_c.reshape(nc, c, n),
                                                   rounds_c.reshape(nc, c)))
        else:
            sub, _ = jax.lax.scan(make_step(X_all[:n], Y_all[:n]), sub, (ids, rounds))
        state = jax.tree_util.tree_map(lambda a, b, n=n: a.at[:n].set(b), state, sub)
    if soft:
        keys = jnp.stack(state, axis=-1)                         # (n_tiles, T*T, K)
        slot = low - (keys & low)
        face = jnp.take_along_axis(tf[:, None, :], jnp.minimum(slot, M - 1), axis=-1)
        out = jnp.where(keys != _NONE, face, -1)
    else:
        out = state[1][..., None]
    # back to raster order of tiles (a row gather by the inverse permutation: XLA:CPU runs
    # the equivalent row scatter element by element)
    inv = jnp.zeros_like(order).at[order].set(jnp.arange(order.shape[0], dtype=order.dtype))
    out = out[inv]
    out = out.reshape(nty, ntx, T, T, K).transpose(0, 2, 1, 3, 4)
    out = out.reshape(nty * T, ntx * T, K)
    return out[:HS, :WS]
