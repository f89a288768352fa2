"""Levenberg-Marquardt (and Gauss-Newton, Dogleg) on normal equations the problem assembles.

`optimistix.LevenbergMarquardt` is a Gauss-Newton loop with optimistix's
`DampedNewtonDescent` and `ClassicalTrustRegion`. It takes the Jacobian as a linear operator
from `jax.linearize` of the residual; lineax's `Normal(Cholesky())` then materialises it (one
forward-mode product per parameter, an (m x n) matrix) and forms `J^T J`. When the problem
knows a cheaper way to the normal equations (`J^T r`, `J^T J`), e.g. a Jacobian that is sparse
in a known pattern (`fitting._sparse_jac`), `NormalLevenbergMarquardt` runs the same loop on
them: the same descent (`(J^T J + lambda I) step = -J^T r`, through
`optimistix.FunctionInfo.EvalGradHessian`, whose predicted reduction
`g^T d + d^T J^T J d / 2` is the one optimistix computes from `J d`), the same trust region
and the same termination test (optimistix's Cauchy test on `y` and on the residual vector),
so its iterates are `optimistix.LevenbergMarquardt`'s to rounding (tested). With
`descent=optimistix.NewtonDescent(...)`, `search=optimistix.LearningRate(1.0)` it is
`optimistix.GaussNewton`, with `optimistix.DoglegDescent` and the trust region
`optimistix.Dogleg` (`normal_gauss_newton`, `normal_dogleg`).

The residual vector is not carried from step to step. optimistix's Cauchy test compares the
residual at the new point with the one at the last accepted point entry by entry, and passes
only where `y` also barely moved; so the test on `y` comes first, and only where it passes
(the last step or two of a fit) are both residuals evaluated again for the test on `f`. The
decision is optimistix's; what it saves is each step's select, copy and comparison of the
residual vector (98,304 entries on torus-256: ~20% of a traced LM step).

The normal equations come from `options["normal_equations"]`: a function
`(y, args) -> (residual, J^T residual, J^T J, residual^T residual, aux)`. Without it they are
formed densely from `jax.jacfwd` of `fn` (the generic case, and the reference the tests
compare with).

**Bounds** (`options["bounds"] = (lower, upper)`, per coordinate of `y`, +-inf for none): a
projected Levenberg-Marquardt. Each new point is clipped into the box, and a coordinate on a
bound whose gradient points out of the box is held for the step (its row and column of the
damped system become the identity's, its gradient 0: an active set). The trust region
judges the step actually taken (optimistix's predicted reduction of `y_eval - y`). Without
this, a fit whose optimum lies on a bound (a colour component at 1) stalled there: the
reflection chart of `fitting._free` folds every step across the bound back, the trust region
shrank on each rejected step until the Cauchy test called the tiny steps convergence (a
plastic with `k_d` red 1: "converged" at shininess 55 against the true 20). Inside the box
the iterates are optimistix's.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx
from jaxtyping import Array, Bool, PyTree

__all__ = ["NormalLevenbergMarquardt", "dense_normal_equations", "normal_gauss_newton",
           "normal_dogleg"]

_Info = optx.FunctionInfo.EvalGradHessian


def dense_normal_equations(fn: Callable, y: Array, args: PyTree):
    """`(r, J^T r, J^T J, r^T r, aux)` of a least-squares `fn(y, args) -> (r, aux)` with `J`
    materialised by one forward-mode product per coordinate (y a flat vector, r a vector)."""
    r, lin, aux = jax.linearize(lambda z: fn(z, args), y, has_aux=True)
    J = jax.vmap(lin, out_axes=1)(jnp.eye(y.shape[0], dtype=y.dtype))
    return r, J.T @ r, J.T @ J, jnp.sum(r * r), aux


def _small(rtol, atol, norm):
    """optimistix's Cauchy test of one quantity: `norm(|d| / (atol + rtol |x|)) < 1`."""
    if norm is optx.max_norm:
        # max |d| / (atol + rtol |x|) < 1 entry by entry, without a division per residual
        # row (the same answer, 0 / 0 included: not small)
        def small(x, d):
            return jnp.all(jnp.abs(d) < atol + rtol * jnp.abs(x))
    else:
        def small(x, d):
            return norm(jnp.abs(d) / (atol + rtol * jnp.abs(x))) < 1
    return small


def _hold_active(info: _Info, y, bounds) -> _Info:
    """`info` with the coordinates on a bound of `bounds` whose descent direction leaves the
    box held: gradient 0, their rows and columns of `J^T J` those of the identity."""
    lo, hi = bounds
    g = info.grad
    active = ((y <= lo) & (g > 0)) | ((y >= hi) & (g < 0))
    free = ~active
    H = info.hessian.as_matrix()
    H = jnp.where(free[:, None] & free[None, :], H, 0.0) + jnp.diag(active.astype(H.dtype))
    return _Info(info.f, jnp.where(active, 0.0, g),
                 lx.MatrixLinearOperator(H, lx.positive_semidefinite_tag))


class _State(eqx.Module):
    first_step: Bool[Array, ""]
    y_eval: Array
    search_state: Any
    f_info: _Info
    aux: Any
    descent_state: Any
    terminate: Bool[Array, ""]
    result: optx.RESULTS


class NormalLevenbergMarquardt(optx.AbstractLeastSquaresSolver):
    """optimistix's Levenberg-Marquardt (damped-Newton descent, classical trust region,
    Cauchy termination) on normal equations from `options["normal_equations"]` (module
    docs). `y` must be a flat vector and the residual a vector."""

    rtol: float
    atol: float
    norm: Callable = optx.max_norm
    descent: optx.AbstractDescent = optx.DampedNewtonDescent(linear_solver=lx.Cholesky())
    search: optx.AbstractSearch = optx.ClassicalTrustRegion()

    def _normal(self, fn, y, args, options):
        ne = options.get("normal_equations")
        r, g, H, rr, aux = (ne(y, args) if ne is not None
                            else dense_normal_equations(fn, y, args))
        hess = lx.MatrixLinearOperator(H, lx.positive_semidefinite_tag)
        return _Info(0.5 * rr, g, hess), r, aux

    def init(self, fn, y, args, options, f_struct, aux_struct, tags) -> _State:
        info_struct, _, _ = eqx.filter_eval_shape(self._normal, fn, y, args, options)
        info = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), info_struct)
        bounds = options.get("bounds")
        y_eval = y if bounds is None else jnp.clip(y, bounds[0], bounds[1])
        return _State(first_step=jnp.array(True), y_eval=y_eval,
                      search_state=self.search.init(y, info_struct), f_info=info,
                      aux=jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype),
                                                 aux_struct),
                      descent_state=self.descent.init(y, info_struct),
                      terminate=jnp.array(False), result=optx.RESULTS.successful)

    def _terminate(self, fn, args, accept, first_step, y, y_eval, rr_eval, n_rows):
        """optimistix's Cauchy test on an accepted step from `y` to `y_eval` (module docs):
        `y` first, the residuals only where it passes. At the first step the previous
        residual is optimistix's initial zeros; there the test can only pass when every
        entry is below atol / (1 - rtol) (max norm), which `rr_eval` rules out cheaply."""
        small = _small(self.rtol, self.atol, self.norm)
        y_small = small(y_eval, y_eval - y)
        possible = accept & y_small
        if self.norm is optx.max_norm and self.rtol < 1:
            bound = n_rows * (self.atol / (1.0 - self.rtol)) ** 2
            possible = possible & (~first_step | (rr_eval <= bound))

        def f_small():
            r_new = fn(y_eval, args)[0]
            r_old = jax.lax.cond(first_step, lambda: jnp.zeros_like(r_new),
                                 lambda: fn(y, args)[0])
            return small(r_new, r_new - r_old)

        return possible & jax.lax.cond(possible, f_small, lambda: jnp.array(False))

    def step(self, fn, y, args, options, state: _State, tags):
        info_eval, r_eval, aux_eval = self._normal(fn, state.y_eval, args, options)
        step_size, accept, search_result, search_state = self.search.step(
            state.first_step, y, state.y_eval, state.f_info, info_eval, state.search_state)
        # (only r_eval's static size is read: the residual itself is not kept, module docs)
        terminate = self._terminate(fn, args, accept, state.first_step, y, state.y_eval,
                                    2.0 * info_eval.f, r_eval.size)

        bounds = options.get("bounds")

        def accepted(descent_state):
            held = (info_eval if bounds is None
                    else _hold_active(info_eval, state.y_eval, bounds))
            descent_state = self.descent.query(state.y_eval, held, descent_state)
            return state.y_eval, info_eval, aux_eval, descent_state

        def rejected(descent_state):
            return y, state.f_info, state.aux, descent_state

        # both branches, then a select (no residual vector in either: a `lax.cond` made
        # XLA:CPU copy the operands in and out of its branches)
        y, info, aux, descent_state = jax.tree_util.tree_map(
            lambda a, b: jnp.where(accept, a, b), accepted(state.descent_state),
            rejected(state.descent_state))
        y_descent, descent_result = self.descent.step(step_size, descent_state)
        # the trust region's step size is a float64 scalar when x64 is on: the damped system,
        # and so the step, come out in float64 for a float32 `y`; the iterate keeps y's dtype
        y_descent = y_descent.astype(y.dtype)
        result = optx.RESULTS.where(search_result == optx.RESULTS.successful, descent_result,
                                    search_result)
        prev_aux = jax.tree_util.tree_map(lambda a, b: jnp.where(state.first_step, a, b), aux,
                                          state.aux)
        y_eval = y + y_descent
        if bounds is not None:
            y_eval = jnp.clip(y_eval, bounds[0], bounds[1])
        new = _State(first_step=jnp.array(False), y_eval=y_eval,
                     search_state=search_state, f_info=info, aux=aux,
                     descent_state=descent_state, terminate=terminate, result=result)
        return y, new, prev_aux

    def terminate(self, fn, y, args, options, state: _State, tags):
        return state.terminate, state.result

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return y, aux, {}


def normal_gauss_newton(rtol: float, atol: float) -> NormalLevenbergMarquardt:
    """`optimistix.GaussNewton` (full Newton steps, always accepted) on the normal equations."""
    return NormalLevenbergMarquardt(rtol=rtol, atol=atol,
                                    descent=optx.NewtonDescent(linear_solver=lx.Cholesky()),
                                    search=optx.LearningRate(1.0))


def normal_dogleg(rtol: float, atol: float) -> NormalLevenbergMarquardt:
    """`optimistix.Dogleg` (Cauchy point to Newton step in a trust region) on them."""
    return NormalLevenbergMarquardt(rtol=rtol, atol=atol,
                                    descent=optx.DoglegDescent(linear_solver=lx.Cholesky()),
                                    search=optx.ClassicalTrustRegion())
