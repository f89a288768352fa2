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
of exponents (`SHININESS_GRID` and the start value) and the one with the smallest true loss
wins ("multi-start"); `B`'s ambient/diffuse/emission columns do not depend on the exponent and
are computed once. The warm start is kept only if its loss beats the start's.

**Measured** (benchmarks/bench_fit.py, torus-256, 2-core CPU at load 1.5-1.7, fit's terms
path): from a moderately wrong start LM needs 6 steps to 1e-4 cold (0.011 s) and 5 with the
warm start (0.070 s: the warm start's 8 linear solves cost more than the step they save). It
pays off from far-off exponents: on the 32 x 32 test sphere, cold LM started at shininess 120
(true 5) or 128 (true 3) stalls at max_steps with 20-40x relative errors, while the
warm-started fit converges in 9 and 1 steps; on torus-256 cold LM converges from all five
far-off starts (8-27 steps), the warm start in 1-11. `fit` uses it by default for that
robustness; pass `warm_start=False` for speed.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._free import FreeParam

__all__ = ["linear_slots", "warm_start", "SHININESS_GRID"]

SHININESS_GRID = (1.0, 3.0, 8.0, 16.0, 32.0, 64.0, 128.0)
_EPS = 1e-2
_SATURATED = 1.0 - 1e-6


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

    r_eps, B_other = basis(z_eps, other) if other.size else (None, None)

    def solve_for(z_base):
        """Least-squares colours with the rest of `z_base` held."""
        if spec.size:
            r_e, B_spec = basis(z_base, spec)
            B = B_spec if B_other is None else jnp.concatenate([B_other, B_spec], axis=1)
            cols = np.concatenate([other, spec]).astype(int)
        else:
            r_e, B, cols = r_eps, B_other, other
        Bm = B * keep[:, None]
        rhs = -(r_e * keep)
        # normal equations (a few columns): far cheaper than an SVD/QR of the tall B
        delta = jnp.linalg.pinv(Bm.T @ Bm, hermitian=True) @ (Bm.T @ rhs)
        k = jnp.clip(_EPS + delta, 0.0, 1.0)
        z = z_base.at[cols].set(k)
        return z, loss(z)

    candidates = [z_eps]
    if grid and shin is not None:
        for a in SHININESS_GRID:
            candidates.append(z_eps.at[shin].set(a / scale_shin))
    zs = jnp.stack(candidates)
    best_z, best_l = jax.lax.map(solve_for, zs)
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
