"""A cheap start for the colour terms: they are linear in k_a, k_d, k_s and k_e.

GL's equation before the clamp is affine in the material colours (per channel):

    c = k_e + k_a (a_global + sum_i att spot a_i) + k_d (sum_i att spot max(n.L, 0) d_i)
            + k_s (sum_i att spot f_i max(n.H, 0)^alpha s_i)

and interpolation (Gouraud) and soft compositing are linear too, so the image is
`image(k) = image(k_eps) + B (k - k_eps)` wherever nothing clamps. With the other parameters at
their start, the free material colours are found by one linear least-squares solve over the
residual entries whose target is not saturated (`B` from forward-mode derivatives at
`k_eps = 0.01`, where nothing clamps), then folded into their bounds.

Shininess is not linear. When exactly one shininess is free, the solve is repeated for a grid
of exponents (`SHININESS_GRID` and the start value), then once more at the vertex of a
parabola in log(shininess) through the best grid exponent and its neighbours
(`refined_exponent`), and the candidate with the smallest loss wins ("multi-start"); the
ambient/diffuse/emission columns do not depend on the exponent and are computed once. The
warm start is kept only if its loss beats the start's.

The refinement is there because the grid alone could start LM on a trap: for a metal-like
sphere (true shininess 100, specular red 0.95) the best grid exponent was the bound 128, where
the colour solve clips specular red to its bound 1.0; LM started at that corner of the bounds
made steps that the bound's reflection (`fitting._free`) undid, and crawled to max_steps with
a 28% error, while the cold fit converged. The parabola's vertex was 101.4, and LM converged
from there in 9 steps. Over 36 true materials on the 32 x 32 test sphere (shininess 2 to 127,
dim or bright specular and diffuse), the grid alone failed 2 (both shininess 100, bright
specular) and the refined grid none. The cold start failed 3 (shininess 2 and 5).

Two implementations of the same solve. `warm_start` takes `B` dense, one forward-mode
product per colour column over all residual rows, and ranks candidates by their true loss.
On the terms path `compressed_warm_start` takes the compressed Jacobian's Gram matrices
instead (`fitting._sparse_jac`: channels do not mix, so ambient, diffuse and specular RGB
are 3 products, not 9), runs only the specular products and the residual per candidate, and
ranks candidates by their loss on the kept rows after clipping, read off the Gram
matrices; the winner's true loss decides against the start. In the tests both give the same
start to 1e-8 (tests/test_warm_start.py: views, masks, weights, saturated targets, soft
raster with supersampling, partial free sets).

**Measured** (benchmarks/bench_fit.py, torus-256, float64, 2-core CPU at load 1.4-1.7): the
refined grid warm start costs 0.011-0.022 s (9 colour solves, one more than the grid
alone), the linear one alone (no grid) 0.003-0.005 s.
From the benchmark's moderately wrong start LM needs 6 steps to 1e-4 cold (0.0042 s) and 2
after the refined grid warm start (0.015 s in all; 5 after the grid alone): it still costs
more than the steps it saves. It pays off from far-off exponents: on the 32 x 32 test sphere,
cold LM started at shininess 120 (true 5) or 128 (true 3) stalls at max_steps with 20-40x
relative errors, while the warm-started fit converges in 9 and 1 steps; on torus-256 cold LM
converges from all five far-off starts (8-27 steps), the warm start in 1-7. `fit` uses it by
default for that robustness; pass `warm_start=False` for speed.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from difflight._numerics import safe_divide

from ._free import FreeParam

__all__ = ["linear_slots", "warm_start", "compressed_warm_start", "refined_exponent",
           "SHININESS_GRID"]

SHININESS_GRID = (1.0, 3.0, 8.0, 16.0, 32.0, 64.0, 128.0)
_EPS = 1e-2
SATURATED = 1.0 - 1e-6   # a target at least this bright may be clamped: not in the solve


def refined_exponent(losses, grid=SHININESS_GRID):
    """One step of parabolic interpolation in log(shininess) from the grid's losses.

    `losses[k]` is the loss of the colour solve at `grid[k]` (ascending). The parabola goes
    through the best grid point and its two neighbours (at an end of the grid: the three end
    points); its vertex, kept inside their bracket, is returned. Where the three are not
    convex (or a loss is not finite) the best grid exponent itself is returned."""
    t = jnp.log(jnp.asarray(grid, losses.dtype))
    L = jnp.where(jnp.isfinite(losses), losses, jnp.inf)
    j = jnp.argmin(L)
    b = jnp.clip(j, 1, len(grid) - 2)
    ta, tb, tc = t[b - 1], t[b], t[b + 1]
    la, lb, lc = L[b - 1], L[b], L[b + 1]
    fab = (lb - la) / (tb - ta)                  # divided differences (grid spacing > 0)
    curv = ((lc - lb) / (tc - tb) - fab) / (tc - ta)
    ok = jnp.isfinite(curv) & (curv > 0)
    vertex = 0.5 * (ta + tb) - safe_divide(fab, 2.0 * curv)
    return jnp.exp(jnp.where(ok, jnp.clip(vertex, ta, tc), t[j]))


def linear_slots(params: tuple[FreeParam, ...]):
    """Indices into the internal vector of (all linear colour slots, the specular ones among
    them, the one free shininess slot or None)."""
    lin, spec, shin, i = [], [], [], 0
    for p in params:
        if p.material_colour:
            for k, lab in enumerate(p.labels):
                if lab in ("r", "g", "b"):
                    lin.append(i + k)
                    if p.keys[-1] == "specular":
                        spec.append(i + k)
        if p.keys[-1] == "shininess" and p.keys[0] == "objects" and p.kind == "interval":
            shin.append(i)
        i += p.n_local
    return (np.asarray(lin, int), np.asarray(spec, int),
            shin[0] if len(shin) == 1 else None)


def warm_start(residual, z0, saturated, params: tuple[FreeParam, ...], *, grid: bool = True):
    """The warm-started internal vector (inside a jit).

    `residual(z)` is the weighted residual vector; `saturated` marks residual entries whose
    target is clamped (excluded from the linear solve).
    """
    lin, spec, shin = linear_slots(params)
    if lin.size == 0:
        return z0, jnp.zeros((), z0.dtype)
    scale_shin = params_scale(params, shin)
    keep = (~saturated).astype(z0.dtype)

    def loss(z):
        r = residual(z)
        return 0.5 * jnp.sum(r * r)

    z_eps = z0.at[lin].set(_EPS)  # colour fields are [0, 1] with scale 1: z == x
    other = np.setdiff1d(lin, spec)

    def basis(z, cols):
        def f(k):
            return residual(z.at[cols].set(k))
        r0, lin_f = jax.linearize(f, z[cols])
        eye = jnp.eye(cols.size, dtype=z.dtype)
        return r0, jax.vmap(lin_f, out_axes=1)(eye)

    _, B_other = basis(z_eps, other) if other.size else (None, None)

    def solve_for(z_base):
        """Least-squares colours with the rest of `z_base` held."""
        if spec.size:
            r_e, B_spec = basis(z_base, spec)
            B = B_spec if B_other is None else jnp.concatenate([B_other, B_spec], axis=1)
            cols = np.concatenate([other, spec]).astype(int)
        else:
            # the colour columns do not depend on the exponent, the residual does (a held
            # specular colour times x^s)
            r_e, B, cols = residual(z_base), B_other, other
        Bm = B * keep[:, None]
        rhs = -(r_e * keep)
        # normal equations (a few columns): far cheaper than an SVD/QR of the tall B
        delta = jnp.linalg.pinv(Bm.T @ Bm, hermitian=True) @ (Bm.T @ rhs)
        k = jnp.clip(_EPS + delta, 0.0, 1.0)
        z = z_base.at[cols].set(k)
        # the loss on the kept rows after clipping (`compressed_warm_start`'s ranking): what
        # the exponent's refinement interpolates, in both implementations alike
        pred = 0.5 * jnp.sum(jnp.square(Bm @ (k - _EPS) - rhs))
        return z, loss(z), pred

    candidates = [z_eps]
    if grid and shin is not None:
        for a in SHININESS_GRID:
            candidates.append(z_eps.at[shin].set(a / scale_shin))
    zs = jnp.stack(candidates)
    best_z, best_l, pred = jax.lax.map(solve_for, zs)
    if grid and shin is not None:
        # between the grid's exponents (`refined_exponent`): one more candidate
        z_r, l_r, _ = solve_for(z_eps.at[shin].set(refined_exponent(pred[1:]) / scale_shin))
        best_z = jnp.concatenate([best_z, z_r[None]])
        best_l = jnp.concatenate([best_l, l_r[None]])
    i = jnp.argmin(jnp.where(jnp.isfinite(best_l), best_l, jnp.inf))
    z_ws, l_ws = best_z[i], best_l[i]
    l0 = loss(z0)
    take = l_ws < l0
    return jnp.where(take, z_ws, z0), jnp.where(take, l_ws, l0)


def params_scale(params, slot):
    if slot is None:
        return 1.0
    i = 0
    for p in params:
        if i == slot:
            return p.scale
        i += p.n_local
    raise AssertionError(slot)


def compressed_warm_start(blocks_of_x, x0, z0, keep, pattern, block_channels,
                          params: tuple[FreeParam, ...], *, grid: bool = True):
    """`warm_start` on the terms path's compressed Jacobian (inside a jit): the same linear
    least-squares colours per candidate shininess, from Gram matrices instead of a dense
    (rows x colours) basis.

    `blocks_of_x(x)`: the residual blocks (`fitting._fit.residual_blocks`) of the scene-unit
    vector `x` (here one slot per internal coordinate: colours are `z == x`, the shininess
    `z = x / scale`); `keep`: per block, 1 on the rows whose target is not saturated, 0
    elsewhere; `pattern`, `block_channels`: as for `fitting._sparse_jac.sparse_normal_equations`.

    The ambient, diffuse and emission columns do not depend on the shininess: one forward-mode
    product per channel-disjoint group of them, once. Per candidate exponent only the specular
    columns (one product per group) and the residual are new; all candidates run as one
    batch. Candidates are ranked by their loss on the kept rows after the colours are
    clipped to [0, 1] (exact where nothing clamps: the residual is affine in the colours
    there); the best one's true loss then decides against the start's, as in `warm_start`.
    """
    from ._sparse_jac import ChannelPattern, normal_from_columns

    lin, spec, shin = linear_slots(params)
    dtype = z0.dtype

    def loss(x):
        return 0.5 * sum(jnp.sum(r * r) for r in blocks_of_x(x))

    if lin.size == 0:
        return z0, jnp.zeros((), dtype)
    other = np.setdiff1d(lin, spec).astype(int)
    cols = np.concatenate([other, spec]).astype(int)

    def colouring(slots, first):
        group, used = [], []
        for j in slots:
            c = pattern.channels[j]
            for g, u in enumerate(used):
                if not (u & c):
                    u |= c
                    group.append(first + g)
                    break
            else:
                used.append(set(c))
                group.append(first + len(used) - 1)
        return group, len(used)

    g_other, n_other = colouring(other, 0)
    g_spec, n_spec = colouring(spec, n_other)
    sub = ChannelPattern(channels=tuple(pattern.channels[j] for j in cols),
                         group=tuple(g_other + g_spec))

    def seeds(slots, groups, n_g):
        s = np.zeros((n_g, x0.shape[0]))
        g0 = min(groups) if groups else 0
        for j, g in zip(slots, groups, strict=True):
            s[g - g0, j] = 1.0
        return jnp.asarray(s, dtype)

    x_eps = x0.at[lin].set(_EPS)  # colour fields are [0, 1] with scale 1: x == z

    def columns(x, slots, groups, n_g):
        """The residual blocks at `x` and, per block, the (P, n_g) compressed columns of
        `slots`."""
        rs, f_lin = jax.linearize(lambda y: tuple(blocks_of_x(y)), x)
        if n_g == 0:
            return rs, [jnp.zeros((r.shape[0], 0), dtype) for r in rs]
        return rs, jax.vmap(f_lin, out_axes=1)(seeds(slots, groups, n_g))

    _, T_other = columns(x_eps, other, g_other, n_other)

    def solve_for(a):
        x = x_eps if shin is None else x_eps.at[shin].set(a)
        rs, T_spec = columns(x, spec, g_spec, n_spec)
        rs = [r * k for r, k in zip(rs, keep, strict=True)]
        Ts = [jnp.concatenate([to, ts], axis=1) * k[:, None]
              for to, ts, k in zip(T_other, T_spec, keep, strict=True)]
        g, H, rr = normal_from_columns(rs, Ts, sub, block_channels)
        delta = jnp.linalg.pinv(H, hermitian=True) @ (-g)
        k = jnp.clip(_EPS + delta, 0.0, 1.0)
        d = k - _EPS
        return k, 0.5 * (rr + 2.0 * g @ d + d @ H @ d)

    a0 = x0[shin] if shin is not None else jnp.zeros((), dtype)
    exps = [a0]
    if grid and shin is not None:
        exps += [jnp.asarray(a, dtype) for a in SHININESS_GRID]
    exps = jnp.stack(exps)
    ks, pred = jax.lax.map(solve_for, exps)
    if grid and shin is not None:
        # between the grid's exponents (`refined_exponent`): one more candidate
        a_r = refined_exponent(pred[1:])
        k_r, p_r = solve_for(a_r)
        exps = jnp.concatenate([exps, a_r[None]])
        ks = jnp.concatenate([ks, k_r[None]])
        pred = jnp.concatenate([pred, p_r[None]])
    i = jnp.argmin(jnp.where(jnp.isfinite(pred), pred, jnp.inf))
    x_ws = x_eps.at[cols].set(ks[i])
    if shin is not None:
        x_ws = x_ws.at[shin].set(exps[i])
    l_ws, l0 = loss(x_ws), loss(x0)
    z_ws = z0.at[cols].set(ks[i])
    if shin is not None:
        z_ws = z_ws.at[shin].set(x_ws[shin] / params_scale(params, shin))
    take = l_ws < l0
    return jnp.where(take, z_ws, z0), jnp.where(take, l_ws, l0)
