"""Tiled rasterisation: screen tiles, K candidates per pixel, hard and soft coverage, Fragments.

The data path (all in window coordinates of the *supersampled* raster, `WS = W * S` by
`HS = H * S` pixels, y up, pixel centres at `(i + 0.5, j + 0.5)` as in GL):

1. **Vertices to window.** `clip = P @ V @ M @ v`; `x_w = (x/w + 1) WS/2`, `y_w = (y/w + 1) HS/2`,
   `z_w = (z/w + 1) / 2` (glViewport, glDepthRange(0, 1)). A triangle with any vertex at
   `w <= W_EPS` (at or behind the eye plane) is **dropped**, not clipped. The part of a kept
   triangle in front of the near plane (or behind the far plane) is clipped per fragment:
   a fragment exists only where the interpolated `z_w` lies in `[0, 1)` (for a triangle whose
   three `w` are positive this equals clipping against the near and far planes, and `< 1` is the
   GL_LESS test against the cleared depth 1).
2. **Facing.** Twice the signed area in window coordinates, `A = (x1-x0)(y2-y0) - (x2-x0)(y1-y0)`,
   is positive for counter-clockwise triangles, the front faces under glFrontFace(GL_CCW)
   (negative ones under GL_CW). glCullFace drops faces per `RasterSettings.cull`. Triangles with
   `|A|` below `AREA_EPS` (degenerate or edge-on) cover nothing, in both modes.
3. **Binning (no gradient).** Each triangle's screen bounding box, enlarged in soft mode by the
   distance `m = sqrt(sigma * log(1/eps))` beyond which the sigmoid is below the dtype's eps,
   lists the `T x T` tiles it touches. The (tile, face) pairs are sorted by tile (stable, so a
   tile's faces stay in draw order) and each tile keeps its first `M` faces. `M` (faces per tile)
   and the pair capacity are static; they come from the concrete geometry (exact, rounded up to a
   power of two) or, inside a user's `jit`, from `RasterSettings` / a fallback (see `raster_plan`).
4. **Candidates (no gradient).** `jax.lax.map` over tiles: every pixel of a tile tests its `M`
   faces and keeps the `K` nearest (`jax.lax.top_k` on window depth) that cover it (hard: the
   pixel centre is inside by GL's top-left rule; soft: within `m` of the triangle). Memory is
   `pixels x M` per batch of tiles and `pixels x K` overall; there is no pixels x faces array.
5. **Continuous quantities (differentiable).** For the chosen candidates the barycentrics,
   distances and depths are recomputed from the vertices, so gradients reach vertices and camera:
   - screen barycentrics `l_i = e_i / A` (edge functions), perspective-correct ones
     `b_i = (l_i / w_i) / sum_j (l_j / w_j)`;
   - hard: weight 1 on the nearest covering candidate (GL_LESS), 0 elsewhere;
   - soft (SoftRas): `D_k = sigmoid(s_k d_k^2 / sigma)`, `d_k` the distance in *output* pixels
     from the pixel centre to triangle k, `s_k = +1` inside and `-1` outside;
     `w_k = D_k exp(z_k / gamma) / (sum_j D_j exp(z_j / gamma) + exp(eps / gamma))` with
     `z = 1 - z_w` (window depth reversed: an affine function of 1/depth for a perspective
     camera, near -> 1, far -> 0; exactly GL's depth order) and `eps = BACKGROUND_DEPTH`;
     computed as a softmax of `log D_k + z_k / gamma` (max subtracted); coverage
     `1 - prod_k (1 - D_k)`. Outside a triangle the barycentrics are clamped to the triangle
     (clamp to >= 0, renormalise) before depth and attributes are interpolated.
   As `sigma, gamma -> 0` the soft weights tend to the hard ones (pixel centres not on an edge).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._numerics import float_dtype, safe_divide
from ._params import concrete_value
from ._tracing import count_trace

__all__ = ["Fragments", "RasterPlan", "rasterize", "raster_plan", "W_EPS", "AREA_EPS",
           "BACKGROUND_DEPTH", "clip_vertices", "window_coords"]

W_EPS = 1e-6            # vertices with clip w <= W_EPS are at/behind the eye: face dropped
AREA_EPS = 1e-12        # |2 * signed area| (supersampled pixels^2) below this: degenerate
BACKGROUND_DEPTH = 1e-3  # SoftRas' eps: the background's normalised inverse depth
_FALLBACK_FACES_PER_TILE = 256
_FALLBACK_PAIRS_PER_FACE = 4


class Fragments(eqx.Module):
    """What `rasterize` found per sample: K candidate triangles and their weights.

    Arrays are at the supersampled resolution (`HS = H * S`, `WS = W * S`), row 0 at the top.

    - `face`: (HS, WS, K) int32 index into the scene's concatenated faces (object 0's faces
      first), -1 for no candidate. Candidates are sorted nearest first.
    - `bary`: (HS, WS, K, 3) perspective-correct barycentrics (clamped to the triangle in soft
      mode), differentiable w.r.t. vertices and camera.
    - `weight`: (HS, WS, K) aggregation weight of each candidate (soft: SoftRas' softmax; hard:
      1 for the nearest covering face, else 0).
    - `background`: (HS, WS) weight of the background; `weight.sum(-1) + background == 1`.
    - `coverage`: (HS, WS) alpha (soft: `1 - prod_k (1 - D_k)`; hard: 0 or 1).
    - `front_facing`: (HS, WS, K) bool, the candidate's facing (glFrontFace).
    - `face_offsets`: static, the first global face index of each object (and the total).
    - `samples`: static S.
    """

    face: Int[Array, "HS WS K"]
    bary: Float[Array, "HS WS K 3"]
    weight: Float[Array, "HS WS K"]
    background: Float[Array, "HS WS"]
    coverage: Float[Array, "HS WS"]
    front_facing: Bool[Array, "HS WS K"]
    face_offsets: tuple[int, ...] = eqx.field(static=True)
    samples: int = eqx.field(static=True)

    def object_of(self, i: int) -> tuple[Bool[Array, "HS WS K"], Int[Array, "HS WS K"]]:
        """Mask of candidates on object `i` and their face index local to that object."""
        lo, hi = self.face_offsets[i], self.face_offsets[i + 1]
        mask = (self.face >= lo) & (self.face < hi)
        return mask, jnp.where(mask, self.face - lo, 0)


class RasterPlan(eqx.Module):
    """Static sizes of the binning step (part of the compiled program's structure).

    - `faces_per_tile`: M, faces kept per tile (a power of two, >= K).
    - `pairs`: capacity of the (tile, face) pair list.
    - `exact`: True when taken from concrete geometry (no overflow possible).
    - `phases`: `(first round, end round, tiles)` of the candidate scan (see `_phases`).
    """

    faces_per_tile: int = eqx.field(static=True)
    pairs: int = eqx.field(static=True)
    exact: bool = eqx.field(static=True)
    phases: tuple[tuple[int, int, int], ...] = eqx.field(static=True)


def _pow2(n: int) -> int:
    return 1 << max(0, int(math.ceil(math.log2(max(1, n)))))


# --- geometry -----------------------------------------------------------------------------


def clip_vertices(scene) -> tuple[Float[Array, "V 4"], Int[Array, "F 3"], tuple[int, ...]]:
    """Clip-space vertices of all objects, concatenated faces (global vertex indices), offsets."""
    cam = scene.camera
    clips, faces, offsets = [], [], [0]
    vbase = 0
    for obj in scene.objects:
        m = cam.projection @ cam.view @ obj.transform
        v = obj.mesh.vertices
        clip = v @ m[:3, :3].T + m[:3, 3]
        wrow = v @ m[3, :3] + m[3, 3]
        clips.append(jnp.concatenate([clip, wrow[:, None]], axis=-1))
        faces.append(obj.mesh.faces + vbase)
        vbase += v.shape[0]
        offsets.append(offsets[-1] + obj.mesh.faces.shape[0])
    dtype = jnp.result_type(*clips)
    clip = jnp.concatenate([c.astype(dtype) for c in clips], axis=0)
    return clip, jnp.concatenate(faces, axis=0), tuple(offsets)


def window_coords(clip: Float[Array, "V 4"], width_ss: int, height_ss: int):
    """Window x, y (supersampled pixels, y up), depth z in [0, 1], w and `w > W_EPS` per vertex."""
    w = clip[:, 3]
    ok = w > W_EPS
    inv_w = safe_divide(1.0, jnp.where(ok, w, 1.0))
    x = jnp.where(ok, (clip[:, 0] * inv_w + 1.0) * (0.5 * width_ss), 0.0)
    y = jnp.where(ok, (clip[:, 1] * inv_w + 1.0) * (0.5 * height_ss), 0.0)
    z = jnp.where(ok, (clip[:, 2] * inv_w + 1.0) * 0.5, 0.0)
    return x, y, z, jnp.where(ok, w, 1.0), ok


def _signed_area2(x0, y0, x1, y1, x2, y2):
    return (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)


def _face_setup(scene, clip, faces):
    """Per-face window data (x, y, z, w per corner), facing and validity (culling included)."""
    r = scene.raster
    S = r.samples
    x, y, z, w, ok = window_coords(clip, scene.width * S, scene.height * S)
    xs = tuple(x[faces[:, i]] for i in range(3))
    ys = tuple(y[faces[:, i]] for i in range(3))
    zs = tuple(z[faces[:, i]] for i in range(3))
    ws = tuple(w[faces[:, i]] for i in range(3))
    area = _signed_area2(xs[0], ys[0], xs[1], ys[1], xs[2], ys[2])
    ccw = area > 0
    front = ccw if r.front_face == "ccw" else ~ccw
    valid = ok[faces].all(axis=1) & (jnp.abs(area) > AREA_EPS) & jnp.isfinite(area)
    if r.cull in ("back", "front_and_back"):
        valid &= front if r.cull == "back" else False
    if r.cull == "front":
        valid &= ~front
    return dict(x=xs, y=ys, z=zs, w=ws, area=area, front=front, valid=valid)


def _margin(scene, dtype) -> Float[Array, ""]:
    """Soft mode: the supersampled-pixel distance beyond which `sigmoid(-d^2/sigma) < eps`."""
    r = scene.raster
    if r.mode == "hard":
        return jnp.asarray(1e-3, dtype)  # only widens the bounding boxes
    log_inv_eps = -math.log(float(jnp.finfo(dtype).eps))
    sigma = jnp.asarray(r.sigma, dtype)
    return jnp.sqrt(jnp.maximum(sigma, 0.0) * log_inv_eps) * r.samples + 1e-3


def _tile_ranges(scene, fs, margin):
    """Inclusive tile index ranges (tx0, tx1, ty0, ty1) per face and the tile counts per face.

    Rows are counted from the top of the image: row r has its centre at y = HS - r - 0.5.
    """
    r = scene.raster
    S, T = r.samples, r.tile
    WS, HS = scene.width * S, scene.height * S
    ntx, nty = -(-WS // T), -(-HS // T)
    xmin = jnp.minimum(jnp.minimum(fs["x"][0], fs["x"][1]), fs["x"][2]) - margin
    xmax = jnp.maximum(jnp.maximum(fs["x"][0], fs["x"][1]), fs["x"][2]) + margin
    ymin = jnp.minimum(jnp.minimum(fs["y"][0], fs["y"][1]), fs["y"][2]) - margin
    ymax = jnp.maximum(jnp.maximum(fs["y"][0], fs["y"][1]), fs["y"][2]) + margin
    # Columns c with xmin <= c + 0.5 <= xmax; rows r with ymin <= HS - r - 0.5 <= ymax.
    big = 4.0 * (WS + HS + T)
    c0 = jnp.ceil(jnp.clip(xmin - 0.5, -big, big))
    c1 = jnp.floor(jnp.clip(xmax - 0.5, -big, big))
    r0 = jnp.ceil(jnp.clip(HS - ymax - 0.5, -big, big))
    r1 = jnp.floor(jnp.clip(HS - ymin - 0.5, -big, big))
    c0 = jnp.maximum(c0, 0).astype(jnp.int32)
    c1 = jnp.minimum(c1, WS - 1).astype(jnp.int32)
    r0 = jnp.maximum(r0, 0).astype(jnp.int32)
    r1 = jnp.minimum(r1, HS - 1).astype(jnp.int32)
    hit = fs["valid"] & (c0 <= c1) & (r0 <= r1)
    tx0, tx1, ty0, ty1 = c0 // T, c1 // T, r0 // T, r1 // T
    nx = jnp.where(hit, tx1 - tx0 + 1, 0)
    ny = jnp.where(hit, ty1 - ty0 + 1, 0)
    return (tx0, tx1, ty0, ty1), nx, ny, (ntx, nty)


# --- capacity plan --------------------------------------------------------------------------


@eqx.filter_jit
def _bin_counts(scene):
    """(total tile-face pairs, faces per tile (nty, ntx)) for the scene's current geometry."""
    count_trace("bin_counts")
    clip, faces, _ = clip_vertices(scene)
    fs = _face_setup(scene, clip, faces)
    (tx0, tx1, ty0, ty1), nx, ny, (ntx, nty) = _tile_ranges(scene, fs, _margin(scene, clip.dtype))
    n = nx * ny
    hit = n > 0
    # 2-D difference array: +1 at (ty0, tx0), -1 right of and below the rectangle, +1 diagonal.
    one = jnp.where(hit, 1, 0)
    d = jnp.zeros((nty + 1, ntx + 1), jnp.int32)
    d = d.at[ty0, tx0].add(one)
    d = d.at[ty0, tx1 + 1].add(-one)
    d = d.at[ty1 + 1, tx0].add(-one)
    d = d.at[ty1 + 1, tx1 + 1].add(one)
    per_tile = jnp.cumsum(jnp.cumsum(d, axis=0), axis=1)[:nty, :ntx]
    return jnp.sum(n), per_tile


def _concrete_scene(scene):
    """The scene with gradients stopped, if all its arrays are concrete (else None)."""
    leaves = jax.tree_util.tree_leaves(eqx.filter(scene, eqx.is_array))
    stopped = [jax.lax.stop_gradient(x) for x in leaves]
    if any(concrete_value(x) is None for x in stopped):
        return None
    return jax.tree_util.tree_map(
        lambda x: jax.lax.stop_gradient(x) if eqx.is_array(x) else x, scene)


def _phases(counts: np.ndarray, M: int, n_tiles: int) -> tuple[tuple[int, int, int], ...]:
    """Scan phases `(first round, end round, tiles)` over tiles sorted by face count.

    Round m evaluates the m-th face of every tile that has one; sorted by count (descending),
    those tiles are a prefix, so phase p scans rounds [lo, hi) over only the first N_p tiles
    (N_p rounded up to a multiple of n_tiles / 32 so small changes reuse the program). Work is
    then about `sum_t count_t` rounds of `T^2` pixels instead of `n_tiles * M`.
    """
    q = max(1, n_tiles // 32)
    bounds = [0]
    while bounds[-1] < M:
        bounds.append(min(M, max(8, 2 * bounds[-1])))
    out = []
    for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
        n = int(np.sum(counts > lo))
        if n == 0:
            break
        out.append((lo, hi, min(n_tiles, -(-n // q) * q)))
    return tuple(out)


def raster_plan(scene) -> RasterPlan:
    """The static binning sizes for `scene`.

    From concrete geometry (also under `jax.grad` outside `jit`): the exact number of
    (tile, face) pairs, the largest tile's face count (rounded up to powers of two) and the
    scan phases. Inside a user's `jit` (traced geometry): `RasterSettings.faces_per_tile` /
    `tile_pairs` if set, else a fallback of at most 256 faces per tile and 4 tiles per face,
    all tiles in one phase. Exceeding them inside `jit` raises an error at run time; take
    `difflight.raster_plan(scene)` outside `jit` and set those fields (with headroom).
    """
    r = scene.raster
    n_faces = sum(o.mesh.faces.shape[0] for o in scene.objects)
    n_tiles = -(-scene.width * r.samples // r.tile) * -(-scene.height * r.samples // r.tile)
    fpt = r.faces_per_tile
    pairs = r.tile_pairs
    cs = _concrete_scene(scene)
    if cs is not None:
        total, per_tile = _bin_counts(cs)
        per_tile = np.asarray(per_tile).reshape(-1)
        fpt = max(_pow2(int(per_tile.max(initial=0))), 1)
        pairs = max(_pow2(int(total)), 1)
        return RasterPlan(faces_per_tile=fpt, pairs=pairs, exact=True,
                          phases=_phases(per_tile, fpt, n_tiles))
    if fpt is None:
        fpt = min(_pow2(n_faces), _FALLBACK_FACES_PER_TILE)
    if pairs is None:
        pairs = _pow2(_FALLBACK_PAIRS_PER_FACE * n_faces + n_tiles)
    return RasterPlan(faces_per_tile=int(fpt), pairs=int(pairs), exact=False,
                      phases=((0, int(fpt), n_tiles),))


# --- binning and candidates (no gradient) ------------------------------------------------------


def _bin_faces(scene, fs, margin, plan_: RasterPlan):
    """(n_tiles, M) face indices per tile (draw order, -1 padded) and the overflow flag."""
    (tx0, tx1, ty0, ty1), nx, ny, (ntx, nty) = _tile_ranges(scene, fs, margin)
    n = nx * ny
    ends = jnp.cumsum(n)
    total = ends[-1]
    starts = ends - n
    p = jnp.arange(plan_.pairs, dtype=ends.dtype)
    f = jnp.searchsorted(ends, p, side="right").astype(jnp.int32)
    f = jnp.minimum(f, n.shape[0] - 1)
    local = p - starts[f]
    nxf = jnp.maximum(nx[f], 1)
    tile = (ty0[f] + local // nxf) * ntx + (tx0[f] + local % nxf)
    n_tiles = ntx * nty
    key = jnp.where(p < total, tile, n_tiles).astype(jnp.int32)
    key_sorted, f_sorted = jax.lax.sort((key, f), num_keys=1, is_stable=True)
    t = jnp.arange(n_tiles, dtype=jnp.int32)
    lo = jnp.searchsorted(key_sorted, t, side="left")
    hi = jnp.searchsorted(key_sorted, t, side="right")
    M = plan_.faces_per_tile
    idx = lo[:, None] + jnp.arange(M)[None, :]
    keep = idx < hi[:, None]
    tile_faces = jnp.where(keep, f_sorted[jnp.minimum(idx, plan_.pairs - 1)], -1)
    overflow = (total > plan_.pairs) | jnp.any(hi - lo > M)
    return tile_faces, hi - lo, overflow, (ntx, nty)


def _edge_table(fs):
    """Per face, as separate (F,) arrays: edge coefficients (a, b, c) with `e = a x + b y + c`
    >= 0 inside, top-left flags and 1/|edge| for the three edges, then 1/|A|, the corner depths
    and validity.

    Each edge's coefficients are computed from its endpoints in a canonical order (lexicographic
    on (x, y)) and then negated as needed, so two triangles sharing an edge get exactly opposite
    edge functions: a sample exactly on the edge has e == 0 in both and the top-left rule gives
    it to exactly one of them.
    """
    x, y = fs["x"], fs["y"]
    s = jnp.where(fs["area"] > 0, 1.0, -1.0)
    cols = []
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
        # direction of the edge walked counter-clockwise (inside on the left)
        dx, dy = (qx - px) * s, (qy - py) * s
        top_left = (dy < 0) | ((dy == 0) & (dx < 0))
        inv_len = safe_divide(1.0, jnp.sqrt(dx * dx + dy * dy))
        cols += [a, b, c, top_left.astype(a.dtype), inv_len]
    inv_area = safe_divide(1.0, jnp.abs(fs["area"]))
    cols += [inv_area, fs["z"][0], fs["z"][1], fs["z"][2], fs["valid"].astype(inv_area.dtype)]
    return tuple(cols)  # 20 arrays of shape (F,)


PACKED_TABLE = False  # measured in benchmarks/bench_layout.py: separate arrays are faster


def n_candidates(settings) -> int:
    """K of the Fragments: `candidates` in soft mode, 1 in hard mode (only the visible face
    has a non-zero weight there, so only it is kept)."""
    return 1 if settings.mode == "hard" else settings.candidates


def _tile_candidates(scene, table, tile_faces, tile_counts, plan_: RasterPlan, tiles_xy,
                     margin):
    """Per sample, the K best candidate faces, by scans over the tiles' face lists.

    Round m evaluates face m of every tile on all of that tile's pixels and updates per-pixel
    running results (elementwise; nothing of size pixels x faces is stored):

    - hard: the nearest covering face, `z < z_best` (GL_LESS against the depth cleared to 1;
      ties keep the earlier face, as GL's draw order does);
    - soft: the K largest selection keys `min(0, s |s| / sigma) + (1 - z) / gamma`, an
      estimate of the softmax logit `log D + z_n / gamma` (`s` the signed distance to the
      nearest edge line, output pixels), kept sorted by insertion; a face qualifies within
      the margin distance of the triangle.

    Tiles are sorted by face count (descending) so that the rounds of each phase run over a
    prefix of them only (see `_phases`).
    """
    r = scene.raster
    S, T = r.samples, r.tile
    HS, WS = scene.height * S, scene.width * S
    ntx, nty = tiles_xy
    soft = r.mode == "soft"
    K = n_candidates(r)
    dtype = table[0].dtype
    n_tiles = tile_faces.shape[0]
    order = jnp.argsort(-tile_counts, stable=True).astype(jnp.int32)
    tf = tile_faces[order]
    jj = jnp.tile(jnp.arange(T), T)
    ii = jnp.repeat(jnp.arange(T), T)
    X_all = ((order % ntx)[:, None] * T + jj[None, :]).astype(dtype) + 0.5     # (n_tiles, T*T)
    Y_all = HS - ((order // ntx)[:, None] * T + ii[None, :]).astype(dtype) - 0.5
    packed = jnp.stack(table, axis=-1) if PACKED_TABLE else None

    def fetch(ids):
        i = jnp.maximum(ids, 0)
        if PACKED_TABLE:
            g = packed[i]
            return [g[:, k] for k in range(len(table))]
        return [col[i] for col in table]

    if soft:
        tiny = float(jnp.finfo(dtype).tiny)
        inv_sig = 1.0 / (jnp.maximum(jnp.asarray(r.sigma, dtype), tiny) * (S * S))
        inv_gam = 1.0 / jnp.maximum(jnp.asarray(r.gamma, dtype), tiny)

    def make_step(X, Y):
        def step(carry, ids):
            d = fetch(ids)
            inside = ((ids >= 0) & (d[19] > 0))[:, None]
            es = []
            sd = None
            for i in range(3):
                a, b, c, tl, il = (d[5 * i + k][:, None] for k in range(5))
                e = a * X + b * Y + c
                es.append(e)
                if soft:
                    di = e * il
                    sd = di if sd is None else jnp.minimum(sd, di)
                else:
                    inside = inside & ((e > 0) | ((e == 0) & (tl > 0)))
            z0, z1, z2 = d[16][:, None], d[17][:, None], d[18][:, None]
            if not soft:
                z = (es[0] * z0 + es[1] * z1 + es[2] * z2) * d[15][:, None]
                zbest, fbest = carry
                take = inside & (z >= 0) & (z < zbest)
                return (jnp.where(take, z, zbest), jnp.where(take, ids[:, None], fbest)), None
            lc = [jnp.maximum(e, 0.0) for e in es]
            tot = lc[0] + lc[1] + lc[2]
            good = tot > 0
            z = jnp.where(good, (lc[0] * z0 + lc[1] * z1 + lc[2] * z2)
                          / jnp.where(good, tot, 1.0), (z0 + z1 + z2) / 3.0)
            inside = inside & (sd >= -margin) & (z >= 0) & (z < 1)
            key = jnp.minimum(sd * jnp.abs(sd) * inv_sig, 0.0) + (1.0 - z) * inv_gam
            key = jnp.where(inside, key, -jnp.inf)
            keys, faces = carry
            fid = jnp.broadcast_to(ids[:, None], key.shape)
            new_k, new_f = [], []
            for j in range(K):
                above = key > keys[j]
                if j == 0:
                    new_k.append(jnp.where(above, key, keys[0]))
                    new_f.append(jnp.where(above, fid, faces[0]))
                else:
                    prev = key > keys[j - 1]
                    new_k.append(jnp.where(above, jnp.where(prev, keys[j - 1], key), keys[j]))
                    new_f.append(jnp.where(above, jnp.where(prev, faces[j - 1], fid), faces[j]))
            return (tuple(new_k), tuple(new_f)), None
        return step

    shape = X_all.shape
    if soft:
        state = (tuple(jnp.full(shape, -jnp.inf, dtype) for _ in range(K)),
                 tuple(jnp.full(shape, -1, jnp.int32) for _ in range(K)))
    else:
        state = (jnp.ones(shape, dtype), jnp.full(shape, -1, jnp.int32))
    for lo, hi, n in plan_.phases:
        sub = jax.tree_util.tree_map(lambda a, n=n: a[:n], state)
        sub, _ = jax.lax.scan(make_step(X_all[:n], Y_all[:n]), sub, tf[:n, lo:hi].T)
        state = jax.tree_util.tree_map(lambda a, b, n=n: a.at[:n].set(b), state, sub)
    faces = state[1] if soft else (state[1],)
    out = jnp.stack(faces, axis=-1)
    out = jnp.zeros_like(out).at[order].set(out)       # back to raster order of tiles
    out = out.reshape(nty, ntx, T, T, K).transpose(0, 2, 1, 3, 4)
    out = out.reshape(nty * T, ntx * T, K)
    return out[:HS, :WS]


# --- continuous quantities (differentiable) ------------------------------------------------------


def _segment_dist2(X, Y, ax, ay, bx, by):
    dx, dy = bx - ax, by - ay
    t = jnp.clip(safe_divide((X - ax) * dx + (Y - ay) * dy, dx * dx + dy * dy), 0.0, 1.0)
    ex, ey = X - ax - t * dx, Y - ay - t * dy
    return ex * ex + ey * ey


def _pixel_quantities(scene, fs, face):
    """bary, weight, background, coverage, front_facing for the candidates `face` (HS, WS, K).

    The per-face corner data are packed into one (F, 13) table and gathered once per candidate
    (one row gather is several times faster on XLA:CPU than 13 gathers of (F,) arrays).
    """
    r = scene.raster
    S = r.samples
    HS, WS = scene.height * S, scene.width * S
    has = face >= 0
    f = jnp.where(has, face, 0)
    table = jnp.stack([*fs["x"], *fs["y"], *fs["z"], *fs["w"],
                       fs["front"].astype(fs["x"][0].dtype)], axis=-1)
    g = table[f]                                          # (HS, WS, K, 13)
    x, y, z, w = ([g[..., 3 * j + i] for i in range(3)] for j in range(4))
    front = has & (g[..., 12] > 0)
    dtype = table.dtype
    X = (jnp.arange(WS, dtype=dtype) + 0.5)[None, :, None]
    Y = (HS - jnp.arange(HS, dtype=dtype) - 0.5)[:, None, None]
    area = _signed_area2(x[0], y[0], x[1], y[1], x[2], y[2])
    lam = []
    for i in range(3):
        p, q = (i + 1) % 3, (i + 2) % 3
        e = (x[q] - x[p]) * (Y - y[p]) - (y[q] - y[p]) * (X - x[p])
        lam.append(safe_divide(e, area))
    soft = r.mode == "soft"
    if soft:
        lc = [jnp.maximum(li, 0.0) for li in lam]
        tot = lc[0] + lc[1] + lc[2]
        lam_used = [safe_divide(li, tot, 1.0 / 3.0) for li in lc]
    else:
        lam_used = lam
    pw = [safe_divide(lam_used[i], w[i]) for i in range(3)]
    pt = pw[0] + pw[1] + pw[2]
    bary = jnp.stack([jnp.where(has, safe_divide(p, pt, 1.0 / 3.0), 0.0) for p in pw], axis=-1)

    if not soft:
        first = has[..., 0].astype(dtype)
        return bary, first[..., None], 1.0 - first, first, front

    zw = lam_used[0] * z[0] + lam_used[1] * z[1] + lam_used[2] * z[2]
    d2 = jnp.minimum(jnp.minimum(_segment_dist2(X, Y, x[1], y[1], x[2], y[2]),
                                 _segment_dist2(X, Y, x[2], y[2], x[0], y[0])),
                     _segment_dist2(X, Y, x[0], y[0], x[1], y[1]))
    inside = (lam[0] >= 0) & (lam[1] >= 0) & (lam[2] >= 0)
    sigma = jnp.asarray(r.sigma, dtype)
    gamma = jnp.asarray(r.gamma, dtype)
    # d in output pixels: d_out^2 = d_ss^2 / S^2
    arg = safe_divide(jnp.where(inside, d2, -d2), sigma * (S * S))
    logit = jnp.where(has, jax.nn.log_sigmoid(arg) + safe_divide(1.0 - zw, gamma), -jnp.inf)
    log_1md = jnp.where(has, jax.nn.log_sigmoid(-arg), 0.0)
    bg = safe_divide(jnp.asarray(BACKGROUND_DEPTH, dtype), gamma)
    mx = jax.lax.stop_gradient(jnp.maximum(jnp.max(logit, axis=-1), bg))[..., None]
    ex = jnp.where(has, jnp.exp(jnp.where(has, logit - mx, 0.0)), 0.0)
    ex_bg = jnp.exp(bg - mx[..., 0])
    den = jnp.sum(ex, axis=-1) + ex_bg
    coverage = -jnp.expm1(jnp.sum(log_1md, axis=-1))
    return bary, ex / den[..., None], ex_bg / den, coverage, front


# --- entry point -----------------------------------------------------------------------------


@eqx.filter_jit
def _rasterize_compiled(scene, plan_: RasterPlan) -> Fragments:
    count_trace("rasterize")
    clip, faces, offsets = clip_vertices(scene)
    fs = _face_setup(scene, clip, faces)
    fs_ng = jax.tree_util.tree_map(jax.lax.stop_gradient, fs)
    margin = jax.lax.stop_gradient(_margin(scene, clip.dtype))
    tile_faces, tile_counts, overflow, tiles_xy = _bin_faces(scene, fs_ng, margin, plan_)
    table = _edge_table(fs_ng)
    face = _tile_candidates(scene, table, tile_faces, tile_counts, plan_, tiles_xy, margin)
    if not plan_.exact:
        face = eqx.error_if(
            face, overflow,
            "rasterize: more faces per screen tile than RasterSettings.faces_per_tile / "
            "tile_pairs allow inside jit; set them from difflight.raster_plan(scene) computed outside "
            "jit (or larger)")
    bary, weight, background, coverage, front = _pixel_quantities(scene, fs, face)
    return Fragments(face=face, bary=bary, weight=weight, background=background,
                     coverage=coverage, front_facing=front, face_offsets=offsets,
                     samples=scene.raster.samples)


def rasterize(scene) -> Fragments:
    """Visibility and interpolation for `scene`: which triangles each sample sees, and how much.

    Depends only on geometry, transforms, camera and `scene.raster` (never on materials or
    lights), so a fit of shading parameters rasterises once and calls `shade_fragments` on the
    result. Compiled with `equinox.filter_jit`; the static binning sizes come from `raster_plan(scene)`.

    **Returns:** `Fragments` at the supersampled resolution, row 0 at the top.
    """
    return _rasterize_compiled(scene, raster_plan(scene))
