"""Solver names -> optimistix solvers, and optimistix result codes -> short names and messages.

| name | solver | sees |
|---|---|---|
| "lm" (default) | `optimistix.LevenbergMarquardt` | the residual vector (per pixel and channel) |
| "gn" | `optimistix.GaussNewton` | the residual vector |
| "dogleg" | `optimistix.Dogleg` | the residual vector |
| "bfgs" | `optimistix.BFGS` | the loss `0.5 * sum(r^2)` |
| "adam" | `optimistix.OptaxMinimiser(optax.adam(learning_rate))` | the loss |

LM, GN and Dogleg solve their linear steps through the normal equations (`normal_solver`).
In `fit` the names "lm", "gn", "dogleg" run the same optimistix descent and search on normal
equations with the parameters' bounds (`on_normal_equations`, `fitting._normal_lm`:
projected steps, so an optimum on a bound is reached instead of stalling at it). On the
terms path (only materials free) these come from a compressed Jacobian: steps ~10x cheaper
than with the materialised Jacobian (~25 -> 1.5-2.5 ms on torus-256; 0.52 ms on a quieter
machine); elsewhere from the materialised one. Inside the bounds the iterates are
optimistix's (tested).

Any `optimistix.AbstractLeastSquaresSolver` or `AbstractMinimiser` instance is accepted too;
it runs on the reflection chart of `fitting._free` alone (no projected steps).
Solvers are cached per (name, rtol, atol, learning_rate) so repeated fits reuse one compiled
program (an optax transformation is a pair of closures, compared by identity).
"""

from __future__ import annotations

import functools
import math
import numbers

import lineax as lx
import optax
import optimistix as optx

from ._normal_lm import NormalLevenbergMarquardt, normal_dogleg, normal_gauss_newton

__all__ = ["make_solver", "is_least_squares", "result_name", "result_message", "SOLVERS"]

SOLVERS = ("lm", "gn", "dogleg", "bfgs", "adam")


def normal_solver():
    """The linear solver of LM / GN / Dogleg steps: the normal equations, by Cholesky.

    optimistix's default for these is a QR of the tall (damped) Jacobian; `jnp.linalg.qr`
    forms the explicit (m x n) Q factor, which on this 2-core CPU costs 384 ms for
    torus-256's 196,608 x 10 Jacobian, against 7 ms for `J^T J`. `lx.Normal(lx.Cholesky())`
    materialises `J` once (n forward-mode products; an SVD inner solver would instead apply
    `J` and its transpose per column). LM's system `J^T J + lambda I` is positive definite;
    GN and Dogleg on a rank-deficient `J` (an undetermined combination) can end the fit with
    the "singular" or "nonfinite" result (use LM there).
    """
    return lx.Normal(lx.Cholesky())


@functools.lru_cache(maxsize=64)
def _named(name: str, rtol: float, atol: float, learning_rate: float):
    if name == "lm":
        return optx.LevenbergMarquardt(rtol=rtol, atol=atol, linear_solver=normal_solver())
    if name == "gn":
        return optx.GaussNewton(rtol=rtol, atol=atol, linear_solver=normal_solver())
    if name == "dogleg":
        return optx.Dogleg(rtol=rtol, atol=atol, linear_solver=normal_solver())
    if name == "bfgs":
        return optx.BFGS(rtol=rtol, atol=atol)
    if name == "adam":
        return optx.OptaxMinimiser(optax.adam(learning_rate), rtol=rtol, atol=atol)
    raise AssertionError(name)


@functools.lru_cache(maxsize=64)
def on_normal_equations(name: str, rtol: float, atol: float):
    """"lm", "gn" or "dogleg" where the problem assembles its own normal equations
    (`fitting._normal_lm`: the same optimistix descents, searches and termination)."""
    make = {"lm": NormalLevenbergMarquardt, "gn": normal_gauss_newton,
            "dogleg": normal_dogleg}[name]
    return make(rtol=float(rtol), atol=float(atol))


def check_number(name: str, v, none: bool = False) -> None:
    """ValueError unless `v` is a finite real number >= 0 (NumPy scalars included, bools
    not), or None where `none`."""
    if none and v is None:
        return
    if not (isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)
            and v >= 0):
        raise ValueError(f"{name} = {v!r} must be a finite number >= 0"
                         + (", or None" if none else ""))


def make_solver(solver, rtol: float, atol: float, learning_rate: float = 1e-2):
    """The optimistix solver for a name in `SOLVERS`, or `solver` itself if it is one."""
    if isinstance(solver, optx.AbstractLeastSquaresSolver | optx.AbstractMinimiser):
        return solver
    if not isinstance(solver, str) or solver.lower() not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; use one of " + ", ".join(SOLVERS)
                         + " or an optimistix least-squares solver or minimiser")
    for n, v in (("rtol", rtol), ("atol", atol), ("learning_rate", learning_rate)):
        check_number(n, v)
    if not learning_rate > 0:   # Adam with a zero rate never moves, and "converges" at once
        raise ValueError(f"learning_rate = {learning_rate!r} must be > 0")
    return _named(solver.lower(), float(rtol), float(atol), float(learning_rate))


def is_least_squares(solver) -> bool:
    """True for solvers that see the residual vector (LM, GN, Dogleg)."""
    return isinstance(solver, optx.AbstractLeastSquaresSolver) and not isinstance(
        solver, optx.AbstractMinimiser)


def _names() -> dict[int, str]:
    return {int(item._value): name for name, item in optx.RESULTS._name_to_item.items()}


_SHORT = {
    "successful": "converged",
    "nonlinear_max_steps_reached": "max_steps",
    "max_steps_reached": "linear_max_steps",
    "nonlinear_divergence": "diverged",
    "nonfinite": "nonfinite",
    "nonfinite_input": "nonfinite",
    "singular": "singular",
    "breakdown": "linear_solve_failed",
    "stagnation": "linear_solve_failed",
    "conlim": "linear_solve_failed",
}

_MESSAGES = {
    "converged": "converged: the step and the change of the residual fell below rtol/atol",
    "max_steps": "stopped at max_steps without meeting rtol/atol; the result is the "
                 "solver's last point (the best accepted one for LM and Dogleg; raise "
                 "max_steps, loosen rtol/atol or start closer)",
    "diverged": "the solver diverged; start closer or use 'lm'",
    "nonfinite": "non-finite values (NaN or inf) appeared during the solve; the last finite "
                 "point is reported",
    "singular": "the step's linear system was singular (the targets do not determine some "
                "combination of the free parameters); use 'lm', or hold some of them fixed",
    "linear_solve_failed": "the step's linear solve failed; use 'lm'",
    "linear_max_steps": "the step's linear solve ran out of iterations; use 'lm'",
    "target_not_reached": "the solver converged, but the RMS residual exceeds rms_tol: a "
                          "local minimum, targets these free parameters cannot reproduce, or "
                          "targets noisier than rms_tol (start elsewhere, free more "
                          "parameters, or raise rms_tol to the targets' noise level)",
}


def result_name(code: int) -> str:
    """A short name for an optimistix result code: converged, max_steps, diverged, ..."""
    name = _names().get(int(code), f"code_{int(code)}")
    return _SHORT.get(name, name)


def result_message(code: int) -> str:
    """A one-line explanation of a result code (optimistix's own text where it has one)."""
    short = result_name(code)
    if short in _MESSAGES:
        return _MESSAGES[short]
    # (optimistix's own texts are many lines addressed to developers)
    return f"the solver stopped with optimistix's result {short!r}; use 'lm'"


def extra_message(name: str) -> str:
    return _MESSAGES[name]
