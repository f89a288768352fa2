"""Binning triangles into screen tiles, and the static plan (capacities) that it needs.

Each triangle's screen bounding box (enlarged in soft mode by the margin `m` beyond which
`sigmoid(-d^2 / sigma)` is below `COVERAGE_CUTOFF`, 2^-23 in every dtype) lists the `T x T`
tiles it touches. The (tile, face) pairs are sorted by tile (stable, so each tile's faces stay
in draw order) and each tile keeps its first `M` faces.

`M` (faces per tile), the pair capacity and the scan phases are static (they shape the
program). `raster_plan` takes them from the concrete geometry with NumPy, before compiling and
without compiling anything, *conservatively* (a slightly larger margin, culling ignored where
rounding could flip a face's facing), so the compiled binning can never overflow them. Inside a
user's `jit` the geometry is traced: the plan falls back to `RasterSettings.faces_per_tile` /
`tile_pairs` or defaults, and an overflow raises at run time.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._params import concrete_value
from ._window import AREA_EPS, W_EPS, clip_vertices, face_setup, geometry

__all__ = ["RasterPlan", "raster_plan", "margin", "tile_ranges", "tile_side", "bin_faces"]

_FALLBACK_FACES_PER_TILE = 256
_FALLBACK_PAIRS_PER_FACE = 4
_MAX_PHASES = 4
_SMALL_SCAN = 1 << 20     # face-pixel evaluations below which one scan phase is used
_PLAN_SLACK = 1e-2        # pixels added to the plan's margin (float32 vs float64 rounding)


class RasterPlan(eqx.Module):
    """Static sizes of the binning and candidate steps (part of the compiled program).

    - `faces_per_tile`: M, faces kept per tile (a power of two).
    - `pairs`: capacity of the (tile, face) pair list (a power of two).
    - `exact`: True when taken from concrete geometry (no overflow possible).
    - `phases`: `(first round, end round, tiles)` of the candidate scan.
    """

    faces_per_tile: int = eqx.field(static=True)
    pairs: int = eqx.field(static=True)
    exact: bool = eqx.field(static=True)
    phases: tuple[tuple[int, int, int], ...] = eqx.field(static=True)


def _pow2(n: int) -> int:
    return 1 << max(0, int(math.ceil(math.log2(max(1, n)))))


COVERAGE_CUTOFF = 2.0 ** -23   # soft mode: faces whose coverage D is below this are dropped


def margin(raster, dtype, xp=jnp):
    """Soft mode: the supersampled-pixel distance beyond which `sigmoid(-d^2/sigma)` is below
    `COVERAGE_CUTOFF` (`d^2 > sigma log(1/cutoff)`); hard mode: 1e-3 (only widens the boxes).

    One cutoff for every dtype (float32's eps; SoftRas drops faces below its `dist_eps`, 1e-4,
    the same way). It bounds a dropped face's coverage, not its share of a pixel's colour:
    with a small gamma the depth term `exp(z / gamma)` lets a face of coverage 1e-11 outweigh
    the background (or a farther face that covers the pixel) by e^245, so the nearest face's
    colour reaches out to the margin while alpha falls to 0 (SoftRas' and PyTorch3D's blends do
    the same out to their cutoffs). With the dtype's eps as the cutoff (before), float32 and
    float64 cut that band at 4.0 and 6.0 sqrt(sigma) and their renders differed by up to 0.98
    (torus at 64 x 64, sigma 1, gamma 1e-4: 1,028 of 4,096 pixels above 0.01, 29 of them of
    alpha >= 0.5); now by 1e-4. The price: a colour's fade to the background, where
    `D exp((z - 1e-3) / gamma) ~ 1`, must lie inside the margin for silhouette gradients,
    i.e. `(z - 1e-3) / gamma <~ 16` (float64 at gamma 1e-3 had them from its wider margin).
    A cutoff on that weight instead of on D would be exact, but its margin grows with
    `z / gamma` (18 pixels on torus-256 at gamma 1e-4)."""
    if raster.mode == "hard":
        return xp.asarray(1e-3, dtype)
    log_inv_eps = -math.log(COVERAGE_CUTOFF)      # (not the dtype's eps: see above)
    sigma = xp.maximum(xp.asarray(raster.sigma, dtype), 0.0)
    return xp.sqrt(sigma * log_inv_eps) * raster.samples + 1e-3


def tile_side(scene) -> int:
    """The side T of the screen tiles: `RasterSettings.tile`, but no larger than the
    (supersampled) raster's longer side (a larger tile only scans samples outside the image:
    a tile of 2048 on a 32 x 32 render took 68 s against 2 s)."""
    r = scene.raster
    return max(1, min(r.tile, max(scene.width, scene.height) * r.samples))


def tile_ranges(scene, fs, m, xp=jnp):
    """Inclusive tile ranges `(tx0, tx1, ty0, ty1)` per face, tiles per face along x and y
    (0 for a face that touches none), and the tile grid `(ntx, nty)`.

    Tile rows count from the top of the image: sample row r has its centre at
    `y = HS - r - 0.5`, column c at `x = c + 0.5`.
    """
    r = scene.raster
    S, T = r.samples, tile_side(scene)
    WS, HS = scene.width * S, scene.height * S
    ntx, nty = -(-WS // T), -(-HS // T)
    x, y = fs["x"], fs["y"]
    xmin = xp.minimum(xp.minimum(x[0], x[1]), x[2]) - m
    xmax = xp.maximum(xp.maximum(x[0], x[1]), x[2]) + m
    ymin = xp.minimum(xp.minimum(y[0], y[1]), y[2]) - m
    ymax = xp.maximum(xp.maximum(y[0], y[1]), y[2]) + m
    big = 4.0 * (WS + HS + T)
    # columns with xmin <= c + 0.5 <= xmax; rows with ymin <= HS - r - 0.5 <= ymax
    c0 = xp.maximum(xp.ceil(xp.clip(xmin - 0.5, -big, big)), 0).astype(np.int32)
    c1 = xp.minimum(xp.floor(xp.clip(xmax - 0.5, -big, big)), WS - 1).astype(np.int32)
    r0 = xp.maximum(xp.ceil(xp.clip(HS - ymax - 0.5, -big, big)), 0).astype(np.int32)
    r1 = xp.minimum(xp.floor(xp.clip(HS - ymin - 0.5, -big, big)), HS - 1).astype(np.int32)
    hit = fs["valid"] & (c0 <= c1) & (r0 <= r1)
    tx0, tx1, ty0, ty1 = c0 // T, c1 // T, r0 // T, r1 // T
    nx = xp.where(hit, tx1 - tx0 + 1, 0)
    ny = xp.where(hit, ty1 - ty0 + 1, 0)
    return (tx0, tx1, ty0, ty1), nx, ny, (ntx, nty)


# --- the plan, from concrete geometry (NumPy) --------------------------------------------------


def _numpy_scene(scene):
    """The scene with every array as a float64/int NumPy array, or None if any is traced.

    (Under `jax.grad` outside `jit`, `stop_gradient` of a tracer gives its concrete value.)
    """
    leaves, treedef = jax.tree_util.tree_flatten(scene)
    out = []
    for x in leaves:
        if isinstance(x, jax.Array | np.ndarray):
            v = concrete_value(jax.lax.stop_gradient(x))
            if v is None:
                return None
            out.append(v.astype(np.float64) if np.issubdtype(v.dtype, np.floating) else v)
        else:
            out.append(x)
    return jax.tree_util.tree_unflatten(treedef, out)


def _plan_counts(ns, dtype) -> tuple[int, np.ndarray]:
    """Conservative (total pairs, per-tile face counts) of a NumPy scene."""
    r = ns.raster
    clip, faces, _ = clip_vertices(ns, np)
    scale = float(max(ns.width, ns.height) * r.samples)
    with np.errstate(all="ignore"):
        fs = face_setup(ns, clip, faces, np, w_eps=0.5 * W_EPS, area_eps=0.5 * AREA_EPS,
                        cull_eps=1e-5 * scale * scale)
        m = float(margin(r, dtype, np)) + _PLAN_SLACK
        (tx0, tx1, ty0, ty1), nx, ny, (ntx, nty) = tile_ranges(ns, fs, m, np)
    hit = (nx * ny) > 0
    d = np.zeros((nty + 1, ntx + 1), np.int64)
    for ty, tx, s in ((ty0, tx0, 1), (ty0, tx1 + 1, -1), (ty1 + 1, tx0, -1),
                      (ty1 + 1, tx1 + 1, 1)):
        np.add.at(d, (ty[hit], tx[hit]), s)
    per_tile = np.cumsum(np.cumsum(d, axis=0), axis=1)[:nty, :ntx]
    return int(np.sum(nx * ny)), per_tile.reshape(-1)


def tile_count(scene) -> int:
    """The number of `T x T` screen tiles of the (supersampled) raster."""
    r = scene.raster
    T = tile_side(scene)
    return -(-scene.width * r.samples // T) * -(-scene.height * r.samples // T)


def _phase_tiles(n: int, n_tiles: int) -> int:
    """`n` tiles of a scan phase rounded up to a multiple of `n_tiles / 32` (small changes
    reuse the program), at most all of them."""
    q = max(1, n_tiles // 32)
    return min(n_tiles, -(-int(n) // q) * q)


def with_headroom(plan: RasterPlan, n_tiles: int, headroom: float) -> RasterPlan:
    """`plan` for use inside `jit` (checked at run time, `exact=False`) with the tiles of each
    scan phase scaled by `headroom` and rounded as `_phases` rounds them."""
    return RasterPlan(faces_per_tile=plan.faces_per_tile, pairs=plan.pairs, exact=False,
                      phases=tuple((lo, hi, _phase_tiles(math.ceil(n * headroom), n_tiles))
                                   for lo, hi, n in plan.phases))


def with_room(plan: RasterPlan, n_tiles: int, headroom: float) -> RasterPlan:
    """`with_headroom`, and the faces per tile and (tile, face) pairs scaled by `headroom` too
    (powers of two; the last scan phase runs to the new faces per tile): for geometry that
    moves more than a little, e.g. a fit of a pose or of the soft edge's sigma."""
    M = _pow2(math.ceil(plan.faces_per_tile * headroom))
    grown = with_headroom(plan, n_tiles, headroom)
    phases = grown.phases[:-1] + ((grown.phases[-1][0], M, grown.phases[-1][2]),)
    return RasterPlan(faces_per_tile=M, pairs=_pow2(math.ceil(plan.pairs * headroom)),
                      exact=False, phases=phases)


def _phases(counts: np.ndarray, M: int, n_tiles: int, tile_pixels: int
            ) -> tuple[tuple[int, int, int], ...]:
    """Scan phases `(first round, end round, tiles)` over tiles sorted by face count.

    Round m evaluates the m-th face of every tile that has one; with tiles sorted by count
    (descending) those are a prefix, so phase p scans rounds [lo, hi) over only the first N_p
    tiles (N_p rounded up to a multiple of n_tiles / 32, so small changes reuse the program).
    The work is then about `sum_t count_t * T^2` instead of `n_tiles * M * T^2`. Each phase
    is one more loop to compile, so neighbouring phases are merged while that adds less than
    15% of the work (or the scan is small anyway), and there are at most `_MAX_PHASES`.
    """
    bounds = [0]
    while bounds[-1] < M:
        bounds.append(min(M, max(8, 2 * bounds[-1])))
    ph = []
    for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
        n = int(np.sum(counts > lo))
        if n == 0:
            break
        ph.append([lo, hi, _phase_tiles(n, n_tiles)])
    if not ph:
        return ((0, 1, 1),)

    def work(p):
        return sum(n * (hi - lo) for lo, hi, n in p) * tile_pixels

    while len(ph) > 1:
        total = work(ph)
        extra = [(ph[i - 1][2] - ph[i][2]) * (ph[i][1] - ph[i][0]) * tile_pixels
                 for i in range(1, len(ph))]
        i = int(np.argmin(extra)) + 1
        if len(ph) <= _MAX_PHASES and extra[i - 1] > 0.15 * total and total > _SMALL_SCAN:
            break
        ph[i - 1][1] = ph[i][1]
        del ph[i]
    return tuple(tuple(p) for p in ph)


_PLAN_CACHE: dict = {}
_PLAN_CACHE_SIZE = 64


def _structure_key(scene):
    leaves, treedef = jax.tree_util.tree_flatten(scene)
    return treedef, tuple((getattr(x, "shape", None), str(getattr(x, "dtype", type(x))))
                          for x in leaves)


def _work(plan: RasterPlan, tile_pixels: int) -> int:
    return sum(n * (hi - lo) for lo, hi, n in plan.phases) * tile_pixels


def phase_overflow(plan: RasterPlan, counts, xp=jnp):
    """True where the per-tile face `counts` need more than the plan's scan phases give (a
    tile with more faces than the last phase scans, or more tiles above a phase's first round
    than it holds); traced inside `visibility`, on the host (`xp=numpy`) in `_sufficient`."""
    over = xp.max(counts, initial=0) > plan.phases[-1][1]
    for lo, _, n in plan.phases:
        over = over | (xp.sum(counts > lo) > n)
    return over


def _sufficient(plan: RasterPlan, total: int, counts: np.ndarray) -> bool:
    """True when `plan` can bin geometry with these pair and per-tile face counts."""
    most = int(counts.max(initial=0))
    if not plan.exact or total > plan.pairs or most > plan.faces_per_tile:
        return False
    return not bool(phase_overflow(plan, counts, np))


GROWTH_ROOM = 1.5   # `with_room`'s headroom for a plan that replaces an outgrown one


def raster_plan(scene) -> RasterPlan:
    """The static binning sizes for `scene` (computed with NumPy, nothing is compiled).

    From concrete geometry (also under `jax.grad` outside `jit`): the (conservative) number of
    (tile, face) pairs and largest tile's face count, rounded up to powers of two, and the
    scan phases. The last plan of each scene structure is kept and reused while it suffices
    and costs at most 4x the work of a fresh one, and one that replaces an outgrown plan has
    room to grow (`GROWTH_ROOM`), so moving geometry (a fit of vertices or camera, a zoom)
    rarely recompiles. Inside a user's `jit` (traced geometry):
    `RasterSettings.faces_per_tile` / `tile_pairs` if set, else at most 256 faces per tile and
    4 tiles per face, all tiles in one phase; exceeding them raises at run time. To bin
    inside `jit` as outside it (the same scan phases and slots, less work than the fallback),
    use the scene `difflight.plan_for_jit(scene)` returns (`RasterSettings.plan` / `slots`).
    """
    scene = geometry(scene)
    r = scene.raster
    n_faces = sum(o.faces.shape[0] for o in scene.objects)
    n_tiles = tile_count(scene)
    tile_pixels = tile_side(scene) ** 2
    ns = _numpy_scene(scene)
    if ns is not None:
        dtype = jnp.result_type(*[o.vertices for o in scene.objects])
        total, per_tile = _plan_counts(ns, dtype)
        fpt = _pow2(int(per_tile.max(initial=0)))
        fresh = RasterPlan(faces_per_tile=fpt, pairs=_pow2(total), exact=True,
                           phases=_phases(per_tile, fpt, n_tiles, tile_pixels))
        key = _structure_key(scene)
        old = _PLAN_CACHE.get(key)
        if old is not None and _sufficient(old, total, per_tile):
            if _work(old, tile_pixels) <= max(4 * _work(fresh, tile_pixels), _SMALL_SCAN):
                return old
        elif old is not None:
            # outgrown: the geometry moves and grows (a camera zooming in, a fit of a pose),
            # so the next plan gets room to grow into. Before, a fresh plan without any made
            # 9 of 12 frames of a zoom recompile (3-12 s each, against 9 ms for a frame).
            fresh = dataclasses.replace(with_room(fresh, n_tiles, GROWTH_ROOM), exact=True)
        if len(_PLAN_CACHE) >= _PLAN_CACHE_SIZE:
            _PLAN_CACHE.pop(next(iter(_PLAN_CACHE)))
        _PLAN_CACHE[key] = fresh
        return fresh
    if r.plan is not None:         # a plan taken outside jit (`plan_for_jit`), checked at run time
        return with_headroom(r.plan, n_tiles, 1.0)
    fpt = r.faces_per_tile or min(_pow2(n_faces), _FALLBACK_FACES_PER_TILE)
    pairs = r.tile_pairs or _pow2(_FALLBACK_PAIRS_PER_FACE * n_faces + n_tiles)
    return RasterPlan(faces_per_tile=int(fpt), pairs=int(pairs), exact=False,
                      phases=((0, int(fpt), n_tiles),))


# --- binning (compiled, no gradient) ----------------------------------------------------------


def bin_faces(scene, fs, m, plan: RasterPlan):
    """(n_tiles, M) face indices per tile (draw order, -1 padded), faces per tile, an
    overflow flag (capacity exceeded) and the tile grid `(ntx, nty)`."""
    (tx0, tx1, ty0, ty1), nx, ny, (ntx, nty) = tile_ranges(scene, fs, m)
    n = nx * ny
    ends = jnp.cumsum(n)
    total = ends[-1]
    starts = ends - n
    P = plan.pairs
    # face of pair slot p: #{faces whose pairs end at or before p} (a histogram + cumsum
    # instead of searchsorted: the same result, much less to compile)
    hist = jnp.zeros(P + 1, jnp.int32).at[jnp.minimum(ends, P)].add(1)
    f = jnp.minimum(jnp.cumsum(hist)[:P], n.shape[0] - 1).astype(jnp.int32)
    p = jnp.arange(P, dtype=ends.dtype)
    local = p - starts[f]
    nxf = jnp.maximum(nx[f], 1)
    tile = (ty0[f] + local // nxf) * ntx + (tx0[f] + local % nxf)
    n_tiles = ntx * nty
    key = jnp.where(p < total, tile, n_tiles).astype(jnp.int32)
    n_faces = n.shape[0]
    if (n_tiles + 1) * n_faces < 2 ** 31:
        # one int32 key (tile, face): the same order as the stable sort by tile (faces of a
        # tile stay in draw order), and XLA:CPU sorts a single int32 array ~4x faster
        f_sorted = jax.lax.sort(key * n_faces + f) % n_faces
    else:
        _, f_sorted = jax.lax.sort((key, f), num_keys=1, is_stable=True)
    count = jnp.zeros(n_tiles + 1, jnp.int32).at[key].add(1)[:n_tiles]
    lo = jnp.cumsum(count) - count
    M = plan.faces_per_tile
    idx = lo[:, None] + jnp.arange(M)[None, :]
    tile_faces = jnp.where(jnp.arange(M)[None, :] < count[:, None],
                           f_sorted[jnp.minimum(idx, P - 1)], -1)
    overflow = (total > P) | jnp.any(count > M)
    return tile_faces, count, overflow, (ntx, nty)
