"""The solver loop, compiled once per structure, with per-step history and a progress hook.

**Why our own loop.** `optimistix.least_squares` runs `solver.init`, then `solver.step` /
`solver.terminate` in a `while_loop`. We run exactly that loop ourselves (the lower-level API,
`throw=False` semantics: a failure is a result code), inside one compiled program, because it
lets every step write its loss and its parameters into preallocated history buffers, and call a
host progress hook with `jax.debug.callback` (only when one is given: the hook is static, so a
fit with a hook and one without are two programs). The whole solve is one dispatch: no
host round trip per step, so it runs the same under `vmap` and on accelerators.

**Compile apart.** Programs are compiled ahead of time (`jax.jit(...).lower(...).compile()`),
cached by the static part of their inputs and the shapes, dtypes and shardings of the arrays,
so the compile time is measured on its own and a repeated fit of the same structure reuses
the executable (`trace_count("fit")` counts the traces).
"""

from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import optimistix as optx

__all__ = ["solve_loop", "compiled", "ProgressHook", "history_size", "clear_cache"]

_CACHE: OrderedDict = OrderedDict()
# At most this many programs are kept (least recently used first out). Functions in the tree
# (a view given as a `lambda` made anew for each fit) are part of the key, so a loop of such
# fits compiles every time; unbounded, each kept its program (18 MB) for the process's life.
CACHE_SIZE = 32


def _aval_key(x):
    sharding = getattr(x, "sharding", None)
    return (tuple(x.shape), str(x.dtype), bool(getattr(x, "weak_type", False)),
            sharding if sharding is not None and getattr(x, "committed", True) else None)


def compiled(name: str, fun: Callable, tree) -> tuple[Callable, float]:
    """An executable of `fun(tree)` for the structure of `tree`, and the seconds spent compiling
    it now (0.0 when it came from the cache).

    The arrays of `tree` are the executable's inputs; everything else (static fields, effects,
    solvers, functions) is part of the program and of the cache key.
    """
    dyn, stat = eqx.partition(tree, eqx.is_array)
    dyn_leaves, dyn_def = jtu.tree_flatten(dyn)
    stat_leaves, stat_def = jtu.tree_flatten(stat)
    try:
        key = (name, fun, stat_def, tuple(stat_leaves), dyn_def,
               tuple(_aval_key(x) for x in dyn_leaves))
        hash(key)
    except TypeError as e:  # pragma: no cover - an unhashable static leaf
        raise TypeError(f"cannot cache the compiled {name} program: {e}") from None
    hit = _CACHE.get(key)
    if hit is not None:
        _CACHE.move_to_end(key)
        return hit, 0.0

    def run(leaves):
        return fun(eqx.combine(jtu.tree_unflatten(dyn_def, leaves), stat))

    t0 = time.perf_counter()
    exe = jax.jit(run).lower(dyn_leaves).compile()
    seconds = time.perf_counter() - t0

    def call(tree_now):
        # the executable takes the array leaves as a flat list (`tree_now` has the structure
        # of `tree`: the cache key says so): ~0.2 ms less per call than filtering the tree
        # and handing over the nested pytree (64 leaves in equinox modules on torus-256)
        return exe([x for x in jtu.tree_leaves(tree_now) if eqx.is_array(x)])

    _CACHE[key] = call
    while len(_CACHE) > CACHE_SIZE:
        _CACHE.popitem(last=False)
    return call, seconds


def clear_cache() -> None:
    """Forget every compiled fitting program (the `CACHE_SIZE` most recently used are kept)."""
    _CACHE.clear()


class ProgressHook:
    """Routes `jax.debug.callback` calls from a running program to the user's `progress`.

    `progress(step, loss, elapsed)` is called on the host after every solver step, with the
    seconds since the solve started. Only one fit runs at a time per process thread.
    """

    current: Callable | None = None
    start: float = 0.0

    @classmethod
    def emit(cls, step, loss):
        if cls.current is not None:
            cls.current(step, loss, time.perf_counter() - cls.start)

    @classmethod
    def begin(cls, fn):
        cls.current, cls.start = fn, time.perf_counter()

    @classmethod
    def end(cls):
        cls.current = None


def _emit_if(running, step, loss):
    if bool(running):
        ProgressHook.emit(step, loss)


def _allfinite(y):
    leaves = [jnp.all(jnp.isfinite(x)) for x in jtu.tree_leaves(y)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.array(True)


def history_size(max_steps: int) -> int:
    """The static size of the history buffers: a power of two >= max_steps (at least 128), so
    fits that differ only in max_steps share a program."""
    return max(128, 1 << (int(max_steps) - 1).bit_length())


def solve_loop(solver, residual_fn, y0, args, *, least_squares: bool, max_steps,
               history: int, to_params: Callable, progress: bool, loss_offset=0.0,
               normal_equations: Callable | None = None, bounds=None):
    """Run `solver` from `y0` on `residual_fn(y, args) -> residual vector` (inside a jit).

    Least-squares solvers see the residual vector, minimisers `0.5 * sum(r^2)`.
    `max_steps` may be traced; `history` (static, >= max_steps) sizes the history buffers.
    Returns `(y, steps, result, loss_history, param_history)`; entry k of the histories is the
    loss and `to_params(y)` of the point step k + 1 returns (the last accepted point for LM,
    GN, Dogleg, BFGS; for Adam the point the step started from, whose loss its step
    computes). Unused entries are NaN. `loss_offset` (constant residual rows left
    out of `residual_fn`, as 0.5 * their sum of squares) is added to the history and to what
    the progress hook sees, not to what the solver sees. `normal_equations(y, args) -> (r,
    J^T r, J^T J, r^T r)` is handed to solvers that take it (`NormalLevenbergMarquardt`), and
    so are `bounds` (`(lower, upper)` arrays for `y`: its projected steps).
    """
    if least_squares:
        def fn(y, a):
            r = residual_fn(y, a)
            return r, 0.5 * jnp.sum(r * r)
    else:
        def fn(y, a):
            r = residual_fn(y, a)
            loss = 0.5 * jnp.sum(r * r)
            return loss, loss

    loss_at_input = isinstance(solver, optx.OptaxMinimiser)
    fn = eqx.filter_closure_convert(fn, y0, args)
    f_struct, aux_struct = fn.out_struct
    options: dict = {}
    if normal_equations is not None:
        def ne(y, a):
            r, g, H, rr = normal_equations(y, a)
            return r, g, H, rr, 0.5 * rr
        options["normal_equations"] = ne
    if bounds is not None:
        options["bounds"] = tuple(jnp.asarray(b, y0.dtype) for b in bounds)
    tags = frozenset()
    state = solver.init(fn, y0, args, options, f_struct, aux_struct, tags)
    terminate, result = solver.terminate(fn, y0, args, options, state, tags)
    dyn_state, static_state = eqx.partition(state, eqx.is_array)
    p0 = to_params(y0)
    hist = jnp.full((history,), jnp.nan, y0.dtype)
    phist = jnp.full((history,) + p0.shape, jnp.nan, p0.dtype)

    def cond(carry):
        _, n, _, term, res, _, _ = carry
        return (~term) & (res == optx.RESULTS.successful) & (n < jnp.minimum(max_steps, history))

    def body(carry):
        y, n, dyn, _, _, hist, phist = carry
        st = eqx.combine(static_state, dyn)
        new_y, new_st, loss = solver.step(fn, y, args, options, st, tags)
        if not loss_at_input and hasattr(new_st, "aux"):
            # optimistix's steps return the aux (here the loss) of their input point; their
            # state holds the one of the point they return
            loss = new_st.aux
        term, res = solver.terminate(fn, new_y, args, options, new_st, tags)
        finite = _allfinite(new_y)
        res = optx.RESULTS.where(finite, res, optx.RESULTS.nonfinite)
        new_dyn, _ = eqx.partition(new_st, eqx.is_array)
        hist = hist.at[n].set(loss + loss_offset)
        # The loss an optax step returns is the one at its input point; the others return the
        # accepted point and its loss.
        phist = phist.at[n].set(to_params(y if loss_at_input else new_y))
        new_y = jtu.tree_map(lambda a, b: jnp.where(finite, a, b), new_y, y)
        if progress:
            # (under fit_batch's vmap the loop runs until the last item stops, and the body
            # runs for every item: one that has stopped reports nothing more)
            running = cond((y, n, dyn, carry[3], carry[4], hist, phist))
            jax.debug.callback(_emit_if, running, n + 1, loss + loss_offset)
        return new_y, n + 1, new_dyn, term, res, hist, phist

    carry = (y0, jnp.array(0), dyn_state, terminate, result, hist, phist)
    y, n, _, term, res, hist, phist = jax.lax.while_loop(cond, body, carry)
    res = optx.RESULTS.where((res == optx.RESULTS.successful) & ~term,
                             optx.RESULTS.nonlinear_max_steps_reached, res)
    return y, n, res, hist, phist
