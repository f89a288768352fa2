"""Tiled rasterisation: screen tiles, K candidates per sample, hard and soft coverage, Fragments.

The data path (all in window coordinates of the *supersampled* raster, `WS = W * S` by
`HS = H * S` samples, y up, sample centres at `(i + 0.5, j + 0.5)` as in GL):

1. **Vertices to window (`_window.py`).** `clip = P @ V @ M @ v`; `x_w = (x/w + 1) WS/2`,
   `y_w = (y/w + 1) HS/2`, `z_w = (z/w + 1) / 2` (glViewport, glDepthRange(0, 1)). A triangle
   with any vertex at `w <= W_EPS` (at or behind the eye plane) is **dropped**, not clipped.
   The part of a kept triangle in front of the near plane (or behind the far plane) is clipped
   per fragment: a fragment exists only where the interpolated `z_w` lies in `[0, 1)` (for a
   triangle whose three `w` are positive this equals clipping against the near and far
   planes, and `< 1` is the GL_LESS test against the cleared depth 1).
2. **Facing.** Twice the signed area in window coordinates,
   `A = (x1-x0)(y2-y0) - (x2-x0)(y1-y0)`, is positive for counter-clockwise triangles, the
   front faces under glFrontFace(GL_CCW) (negative ones under GL_CW). glCullFace drops faces
   per `RasterSettings.cull`. Triangles with `|A|` below `AREA_EPS` (degenerate or edge-on)
   cover nothing, in both modes.
3. **Binning (no gradient, `_binning.py`).** Each triangle's screen bounding box, enlarged in
   soft mode by the distance `m = sqrt(sigma * log(1/c))` beyond which the sigmoid is below
   `c = COVERAGE_CUTOFF` (2^-23 in every dtype, so float32 and float64 keep the same faces;
   with a small gamma, RGB keeps a face's colour out to `m` at alpha ~ 0: `_binning.margin`),
   lists the `T x T` tiles it touches; each tile keeps its faces in draw order. The static
   capacities come from the concrete geometry (NumPy, see `raster_plan`) or, inside a user's
   `jit`, from `RasterSettings` / a fallback.
4. **Candidates (no gradient, `_candidates.py`).** A `jax.lax.scan` over rounds: round m
   evaluates face m of every tile on that tile's samples and updates per-sample running
   results (hard: the nearest covering face by Mesa's fill rule and GL_LESS, K = 1; soft:
   the K best faces within `m` of the sample, by an estimate of their softmax logit). Tiles
   are sorted by face count so a round runs over only the tiles that have an m-th face.
   Memory is `samples x K`; there is no samples x faces array, and the work is
   `sum over tiles of (faces in the tile) x T^2`.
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
6. **Per slot, not per sample.** Everything but the candidates is stored per processed slot
   (`Fragments.slot_*`), and for Phong objects the slot's eye-space position and normal too
   (`slot_eye`, interpolated with the same barycentrics: a G-buffer), so shading and
   re-shading read flat arrays without a gather. The dense (HS, WS, K) layout is computed
   only on access (`Fragments.bary`, `weight`, `front_facing`).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._binning import (
    RasterPlan,
    _structure_key,
    bin_faces,
    margin,
    phase_overflow,
    raster_plan,
    tile_count,
    with_headroom,
    with_room,
)
from ._candidates import edge_table, n_candidates, tile_candidates
from ._compact import _round_up, capacity, materialize, materialize_index, scatter, select
from ._eye import eye_vertices
from ._numerics import safe_divide, soft_width
from ._params import concrete_value
from ._tracing import count_trace
from ._window import clip_vertices, face_setup, geometry, signed_area2

__all__ = ["Fragments", "rasterize", "raster_plan", "RasterPlan", "plan_for_jit", "n_candidates",
           "BACKGROUND_DEPTH", "visibility"]

BACKGROUND_DEPTH = 1e-3  # SoftRas' eps: the normalised inverse depth given to the background


class Fragments(eqx.Module):
    """What `rasterize` found per sample: K candidate triangles and their weights.

    The candidates are dense (`face`); everything else is stored per processed slot (the
    filled candidate slots, `slots`), which is what shading reads: no dense scatter and
    gather between the two (on XLA:CPU each cost about as much as the lighting).

    - `face`: (HS, WS, K) int32 index into the scene's concatenated faces (object 0's faces
      first), -1 for no candidate. Soft mode: K = `RasterSettings.candidates`, sorted by the
      selection key (largest estimated weight first). Hard mode: K = 1, the visible face (the
      others would all have weight 0). Arrays are at the supersampled resolution (`HS = H *
      S`, `WS = W * S`), row 0 at the top.
    - `slots`: (n,) int32 flat indices (into `face.reshape(-1)`) of the processed slots, in
      increasing order, padded with `face.size`. All slots when the visibility was traced.
    - `slot_face`: (n,) the slot's face (-1 on padding); `slot_bary`: (n, 3)
      perspective-correct barycentrics (clamped to the triangle in soft mode), differentiable
      w.r.t. vertices and camera; `slot_weight`: (n,) the aggregation weight (soft:
      SoftRas' softmax; hard: 1 for the nearest covering face); `slot_front`: (n,) bool, the
      facing (glFrontFace). Padding slots: 0 / False.
    - `slot_eye`: (n, 6) eye-space position (xyz) and interpolated, not renormalised normal
      (xyz) of the slots of the objects flagged in `gbuffer` (Phong objects when rasterised:
      what Phong shading lights, so re-shading gathers nothing per face; a G-buffer); None
      when no object is flagged.
    - `background`: (HS, WS) weight of the background; the weights of a sample plus its
      background sum to 1. `coverage`: (HS, WS) alpha (soft: `1 - prod_k (1 - D_k)`; hard: 0
      or 1).
    - `face_offsets`: static, the first global face index of each object (and the total).
      `samples`: static S. `gbuffer`: static, per object whether its slots carry `slot_eye`.
    - `bary` (HS, WS, K, 3), `weight` (HS, WS, K), `front_facing` (HS, WS, K): the slot data
      in the dense layout (computed on access, 0 / False where no candidate).
    """

    face: Int[Array, "HS WS K"]
    slots: Int[Array, " n"]
    slot_face: Int[Array, " n"]
    slot_bary: Float[Array, "n 3"]
    slot_weight: Float[Array, " n"]
    slot_front: Bool[Array, " n"]
    slot_eye: Float[Array, "n 6"] | None
    background: Float[Array, "HS WS"]
    coverage: Float[Array, "HS WS"]
    face_offsets: tuple[int, ...] = eqx.field(static=True)
    samples: int = eqx.field(static=True)
    gbuffer: tuple[bool, ...] = eqx.field(static=True, default=())

    def _dense(self, values, fill=0.0):
        shape = self.face.shape
        out = scatter(values, self.slots, self.face.size, fill)
        return out.reshape(shape + values.shape[1:])

    @property
    def bary(self) -> Float[Array, "HS WS K 3"]:
        return self._dense(self.slot_bary)

    @property
    def weight(self) -> Float[Array, "HS WS K"]:
        return self._dense(self.slot_weight)

    @property
    def front_facing(self) -> Bool[Array, "HS WS K"]:
        return self._dense(self.slot_front, False)

    def object_of(self, i: int) -> tuple[Bool[Array, "HS WS K"], Int[Array, "HS WS K"]]:
        """Mask of candidates on object `i` and their face index local to that object."""
        lo, hi = self.face_offsets[i], self.face_offsets[i + 1]
        mask = (self.face >= lo) & (self.face < hi)
        return mask, jnp.where(mask, self.face - lo, 0)


# --- continuous quantities (differentiable) ------------------------------------------------------


def _segment_dist2(X, Y, ax, ay, bx, by):
    dx, dy = bx - ax, by - ay
    t = jnp.clip(safe_divide((X - ax) * dx + (Y - ay) * dy, dx * dx + dy * dy), 0.0, 1.0)
    ex, ey = X - ax - t * dx, Y - ay - t * dy
    return ex * ex + ey * ey


def _slot_quantities(scene, fs, f, X, Y):
    """Per candidate slot (flat (n,) arrays): screen and perspective-correct barycentrics,
    window depth, the soft logits, and the facing, from the faces `f` at sample centres X, Y.

    The per-face corner data are packed into one (F, 13) table and gathered once per slot
    (one row gather is several times faster on XLA:CPU than 13 gathers of (F,) arrays).
    """
    r = scene.raster
    S = r.samples
    table = jnp.stack([*fs["x"], *fs["y"], *fs["z"], *fs["w"],
                       fs["front"].astype(fs["x"][0].dtype)], axis=-1)
    g = table[f]                                          # (n, 13)
    x, y, z, w = ([g[:, 3 * j + i] for i in range(3)] for j in range(4))
    front = g[:, 12] > 0
    area = signed_area2(x[0], y[0], x[1], y[1], x[2], y[2])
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
    bary = jnp.stack([safe_divide(p, pt, 1.0 / 3.0) for p in pw], axis=-1)
    if not soft:
        return bary, front, None, None
    zw = lam_used[0] * z[0] + lam_used[1] * z[1] + lam_used[2] * z[2]
    d2 = jnp.minimum(jnp.minimum(_segment_dist2(X, Y, x[1], y[1], x[2], y[2]),
                                 _segment_dist2(X, Y, x[2], y[2], x[0], y[0])),
                     _segment_dist2(X, Y, x[0], y[0], x[1], y[1]))
    inside = (lam[0] >= 0) & (lam[1] >= 0) & (lam[2] >= 0)
    dtype = table.dtype
    sigma = soft_width(r.sigma, dtype)
    gamma = soft_width(r.gamma, dtype)
    # d in output pixels: d_out^2 = d_ss^2 / S^2
    arg = jnp.where(inside, d2, -d2) / (sigma * (S * S))
    logit = jax.nn.log_sigmoid(arg) + (1.0 - zw) / gamma
    return bary, front, logit, jax.nn.log_sigmoid(-arg)


def _pixel_quantities(scene, fs, face, n_slots, slots=None):
    """The processed slots and their data for the candidates `face` (HS, WS, K): `(idx,
    slot_face, bary, weight, front)` per slot, and the dense (HS, WS) background weight and
    coverage.

    Only the filled slots are computed (`n_slots` of them, see `_compact.py`; `slots`: their
    indices when known already, listed on the host); the softmax over each sample's K
    candidates and the background runs on the dense (HS, WS, K) layout.
    """
    r = scene.raster
    S = r.samples
    HS, WS = scene.height * S, scene.width * S
    K = face.shape[-1]
    N0 = HS * WS * K
    flat = face.reshape(-1)
    if slots is None:
        idx, ok = select(flat, n_slots)
    else:
        idx, ok = slots, slots < N0
    safe = jnp.minimum(idx, N0 - 1)
    f = materialize_index(jnp.where(ok, flat[safe], 0))   # (not recomputed per table column)
    dtype = fs["x"][0].dtype
    pix = idx // K
    X = (pix % WS).astype(dtype) + 0.5
    Y = HS - (pix // WS).astype(dtype) - 0.5
    bary, front, logit, log_1md = _slot_quantities(scene, fs, f, X, Y)
    bary = jnp.where(ok[:, None], bary, 0.0)
    front = ok & front
    slot_face = jnp.where(ok, f, -1)
    has = face >= 0
    if r.mode == "hard":
        first = has[..., 0].astype(dtype)
        return idx, slot_face, bary, ok.astype(dtype), front, 1.0 - first, first
    logit = scatter(jnp.where(ok, logit, 0.0), idx, N0).reshape(HS, WS, K)
    log_1md = scatter(jnp.where(ok, log_1md, 0.0), idx, N0).reshape(HS, WS, K)
    bg = jnp.asarray(BACKGROUND_DEPTH, dtype) / soft_width(r.gamma, dtype)
    masked = jnp.where(has, logit, -jnp.inf)
    mx = jax.lax.stop_gradient(jnp.maximum(jnp.max(masked, axis=-1), bg))[..., None]
    ex = jnp.where(has, jnp.exp(jnp.where(has, logit - mx, 0.0)), 0.0)
    ex_bg = jnp.exp(bg - mx[..., 0])
    den = jnp.sum(ex, axis=-1) + ex_bg
    coverage = -jnp.expm1(jnp.sum(jnp.where(has, log_1md, 0.0), axis=-1))
    weight = jnp.where(ok, (ex / den[..., None]).reshape(-1)[safe], 0.0)
    return idx, slot_face, bary, weight, front, ex_bg / den, coverage


# --- entry points ----------------------------------------------------------------------------


@eqx.filter_jit
def visibility(scene, plan: RasterPlan) -> Int[Array, "HS WS K"]:
    """The candidate faces of every sample (no gradient): binning and the candidate scan."""
    count_trace("rasterize")
    scene = jax.tree_util.tree_map(
        lambda x: jax.lax.stop_gradient(x) if eqx.is_array(x) else x, scene)
    clip, faces, _ = clip_vertices(scene)
    fs = face_setup(scene, clip, faces)
    m = margin(scene.raster, clip.dtype)
    tile_faces, counts, overflow, grid = bin_faces(scene, fs, m, plan)
    face = tile_candidates(scene, edge_table(fs, along=scene.raster.mode == "soft"),
                           tile_faces, counts, plan, grid)
    if not plan.exact:
        face = eqx.error_if(
            face, overflow | phase_overflow(plan, counts),
            "rasterize: the geometry is traced (inside jit, vmap, checkpoint or scan) and "
            "needs more binning room than RasterSettings gives (faces_per_tile / tile_pairs / "
            "plan); take difflight.plan_for_jit(scene) outside the transformation, with more "
            "headroom if it was taken already")
    return face


def _gbuffer_table(scene, normals):
    """The (F, 18) per-face table of eye-space corner positions and normals (per corner:
    position xyz, normal xyz) of the objects with an entry in `normals` (the mesh normals, or
    "smooth" for the angle-weighted vertex normals); zero rows for the others. None when no
    object has an entry."""
    if all(n is None for n in normals):
        return None
    dtype = jnp.result_type(*[o.vertices for o in scene.objects])
    rows = []
    for obj, nrm in zip(scene.objects, normals, strict=True):
        F = obj.faces.shape[0]
        if nrm is None:
            rows.append(jnp.zeros((F, 18), dtype))
            continue
        pos, n_eye, _ = eye_vertices(scene.camera.view, obj.transform, obj.vertices, obj.faces,
                                     None if isinstance(nrm, str) else nrm)
        rows.append(jnp.concatenate([pos[obj.faces], n_eye[obj.faces]], axis=-1)
                    .reshape(F, 18).astype(dtype))
    return jnp.concatenate(rows, axis=0)


@eqx.filter_jit
def _interpolate(scene, face, n_slots, normals, slots=None) -> Fragments:
    count_trace("interpolate")
    clip, faces, offsets = clip_vertices(scene)
    fs = face_setup(scene, clip, faces)
    idx, slot_face, bary, weight, front, background, coverage = _pixel_quantities(
        scene, fs, face, n_slots, slots)
    table = _gbuffer_table(scene, normals)
    eye = None
    if table is not None:
        # a gather of its own, consumed by one expression (so XLA fuses it there instead of
        # writing the (n, 18) rows): with the raster table's 13 columns, or written out, the
        # rows of 262,144 slots were a buffer of 19-33 MB, which glibc maps afresh for every
        # call (page faults: 9-12 ms against the gather's 2)
        g = materialize(table)[jnp.maximum(slot_face, 0)]
        eye = (bary[:, 0:1] * g[:, 0:6] + bary[:, 1:2] * g[:, 6:12]
               + bary[:, 2:3] * g[:, 12:18])                                    # (n, 6)
    return Fragments(face=face, slots=idx, slot_face=slot_face, slot_bary=bary,
                     slot_weight=weight, slot_front=front, slot_eye=eye,
                     background=background, coverage=coverage,
                     face_offsets=offsets, samples=scene.raster.samples,
                     gbuffer=tuple(n is not None for n in normals))


def _gbuffer_normals(scene) -> tuple:
    """Per object, what `_gbuffer_table` needs: None unless the object is Phong-shaded (its
    slots then carry eye-space positions and normals), else its mesh normals or "smooth"."""
    out = []
    for obj in getattr(scene, "objects", ()):
        if getattr(obj, "shading", None) != "phong":
            out.append(None)
        else:
            out.append("smooth" if obj.mesh.normals is None else obj.mesh.normals)
    return tuple(out)


def _stopped(scene):
    return jax.tree_util.tree_map(
        lambda x: jax.lax.stop_gradient(x) if eqx.is_array(x) else x, scene)


def rasterize(scene) -> Fragments:
    """Visibility and interpolation for `scene`: which triangles each sample sees, and how much.

    Depends only on geometry, transforms, camera and `scene.raster` (never on materials or
    lights), so a fit of shading parameters rasterises once and calls `shade_fragments` on the
    result. Two compiled steps (`equinox.filter_jit`): `visibility` (binning and candidates,
    without gradient; trace counter "rasterize"; its static sizes from `raster_plan(scene)`)
    and the differentiable interpolation of barycentrics, depths and weights, and of Phong
    objects' eye-space positions and normals ("interpolate"; the only use of the objects'
    shading modes and mesh normals here: a fragment of a Phong object carries what it is lit
    at). Outside `jit`, the visibility step runs on the scene with gradients stopped (concrete even
    under `jax.grad`), so differentiating `rasterize` only differentiates the interpolation.

    **Returns:** `Fragments` at the supersampled resolution, row 0 at the top.
    """
    geo = geometry(scene)
    face = visibility(_stopped(geo), raster_plan(geo))
    normals = _gbuffer_normals(scene)          # (a Geometry: no shading modes, no G-buffer)
    concrete = concrete_value(jax.lax.stop_gradient(face))
    n_slots = capacity(face if concrete is None else concrete,
                       ("interpolate", _structure_key(geo)))
    slots = None
    if concrete is not None and n_slots < concrete.size:
        # the filled slots listed here (the candidates are on the host for `capacity`
        # already): `jnp.nonzero` in the program is a cumulative sum, a slow reduce-window
        # on XLA:CPU (soft Phong forward on torus-256, 524,288 slots: 44-52 -> 28-30 ms)
        filled = np.flatnonzero(concrete.reshape(-1) >= 0).astype(np.int32)
        slots = np.full(n_slots, concrete.size, np.int32)
        slots[:filled.size] = filled
        slots = jnp.asarray(slots)
    if n_slots is None and geo.raster.slots is not None:     # inside jit, given a capacity
        n_slots = min(geo.raster.slots, face.size)
        face = eqx.error_if(
            face, jnp.count_nonzero(face >= 0) > n_slots,
            "rasterize: the geometry is traced (inside jit, vmap, checkpoint or scan) and more "
            "candidate slots are filled than RasterSettings.slots; take "
            "difflight.plan_for_jit(scene) outside the transformation, with more headroom")
    return _interpolate(geo, face, n_slots, normals, slots)


def plan_for_moving(scene, headroom: float):
    """`plan_for_jit`, with every capacity scaled by `headroom` (`_binning.with_room`: faces
    per tile and (tile, face) pairs too, not only the scan's tiles and the slots). For
    `fitting.fit` when the visibility moves (free geometry, camera or soft raster settings)."""
    return _with_plan(scene, headroom, with_room, "plan_for_moving")


def plan_for_jit(scene, headroom: float = 1.25):
    """`scene` with the binning plan and slot count of its concrete geometry in
    `RasterSettings.plan` / `slots`, so `rasterize` and `render` inside a user's `jit` bin,
    scan and interpolate as they do outside it (the fallback scans every tile for the
    largest face count and interpolates every slot: soft Phong on torus-256 1.7x the time).
    Measured there (benchmarks/bench_render.py, 2026-12-16): hard Phong forward+backward under
    `jit` 9.4 ms against 20.8 eager; soft Phong 83 against 59 eager (the headroom's extra work
    and one large program), so for soft mode outside `jit` can be the faster choice.

    Call it outside `jit`. `headroom` (>= 1) scales the tiles of each scan phase and the slots,
    so geometry that moves a little (a fit of vertices or camera) still fits; geometry that
    outgrows the plan raises at run time, naming this function. Only the static sizes are
    stored: the scene's values stay as they are (traced ones may differ).
    """
    return _with_plan(scene, headroom, with_headroom, "plan_for_jit")


def _with_plan(scene, headroom: float, grow, name: str):
    """`scene` with `grow(plan, n_tiles, headroom)` of its concrete geometry's binning plan
    and its filled slot count times `headroom` in `RasterSettings.plan` / `slots`."""
    if not headroom >= 1.0:
        raise ValueError(f"{name}: headroom = {headroom!r} must be >= 1")
    geo = geometry(scene)
    plan = raster_plan(geo)
    if not plan.exact:
        raise ValueError(f"{name}: the scene's geometry is traced; call it outside jit on a "
                         "concrete scene")
    face = np.asarray(visibility(_stopped(geo), plan))
    slots = min(face.size, _round_up(int(np.ceil(np.count_nonzero(face >= 0) * headroom))))
    r = dataclasses.replace(scene.raster, plan=grow(plan, tile_count(geo), headroom),
                            slots=slots)
    return dataclasses.replace(scene, raster=r)
