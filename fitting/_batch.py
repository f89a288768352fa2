"""`fit_batch`: many independent fits of one structure, vmapped and spread over local devices.

Each batch item is one fit (its own targets, masks, weights, and optionally its own start
scene); all items share the structure (free paths, effects, image sizes), so one program is
built for the whole batch: `jax.vmap` of the single fit (solver loop included; a finished
item idles until the last one of its slice stops).

**Devices.** The batch (padded to a multiple of the device count) is split into one slice per
local device; each device gets its slice and one copy of the shared inputs (cached fragments,
the common scene), runs the vmapped program on its own (on accelerators the programs are
dispatched asynchronously, so all devices work at once; CPU devices, which share the host's
cores, run one after the other) and the outputs are assembled into one
`jax.Array` sharded over `NamedSharding(Mesh(devices, ("batch",)), P("batch"))`. No collective
runs inside the solver loop, so a device whose items converge stops early. (A single
SPMD-partitioned program was tried first: with replicated operands inside the solver loop
XLA's partitioned program deadlocked on CPU devices, and `shard_map`/`pmap` fail in lineax,
which compares abstract shapes that carry the manual mesh.) The per-device programs are
compiled in parallel threads; the same code runs on one CPU, many GPUs, or
`XLA_FLAGS=--xla_force_host_platform_device_count=N`.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, SingleDeviceSharding
from jax.sharding import PartitionSpec as P

from difflight._tracing import count_trace

from ._fit import (
    _PLAN_HEADROOM,
    RMS_TOL,
    Config,
    _per_target,
    _plan_overflow,
    _targets_list,
    build_result,
    check_options,
    default_tolerances,
    hard_edge_refit,
    is_compressed,
    prepare,
    quiet_callback_log,
    solve_core,
    solver_for,
    warm_core,
)
from ._hard_edge import refine
from ._result import FitResult
from ._solve import ProgressHook, compiled, history_size
from ._solvers import is_least_squares, make_solver
from ._uncertainty import NOISE_8BIT

__all__ = ["fit_batch", "BatchFitResult"]


@dataclasses.dataclass
class BatchFitResult:
    """What `fit_batch` returns: one `FitResult` per item, and the batch's timings.

    `compile_time` and `solve_time` are for the whole batch (each item's own fields repeat
    them); `devices` is the number of devices the batch was spread over, `sharding` the
    batch axis' `NamedSharding`, `output_devices` the number of devices the fitted values
    (assembled as one sharded array) live on.
    """

    results: list[FitResult]
    compile_time: float
    solve_time: float
    devices: int
    sharding: object = None
    output_devices: int = 1

    def __len__(self):
        return len(self.results)

    def __getitem__(self, i) -> FitResult:
        return self.results[i]

    def __iter__(self):
        return iter(self.results)

    @property
    def success(self) -> np.ndarray:
        return np.asarray([r.success for r in self.results])

    def summary(self) -> str:
        ok = int(self.success.sum())
        rms = np.asarray([r.rms for r in self.results])
        return (f"{len(self)} fits on {self.devices} device(s): {ok} succeeded; RMS residual "
                f"median {np.median(rms):.3g}, max {np.max(rms):.3g}; compile "
                f"{self.compile_time:.3f} s, solve {self.solve_time:.3f} s")


def _batch_solve_program(tree):
    count_trace("fit_batch")
    st, cfg, solver, shared, batched = tree
    return jax.vmap(lambda b: solve_core(st, cfg, solver, {**shared, **b["data"]}, b["z0"]))(
        batched)


def _batch_warm_program(tree):
    count_trace("fit_batch_warm_start")
    st, grid, shared, batched = tree
    return jax.vmap(lambda b: warm_core(st, grid, {**shared, **b["data"]}, b["z0"])[0])(batched)


def _compile_on_devices(name, program, trees):
    """Executables of `program` for each device's inputs (compiled in threads: XLA compiles
    release the GIL), and the compile seconds (wall; 0 when all came from the cache)."""
    t0 = time.perf_counter()
    if len(trees) == 1:
        exes = [compiled(name, program, trees[0])]
    else:
        with ThreadPoolExecutor(len(trees)) as pool:
            exes = list(pool.map(lambda t: compiled(name, program, t), trees))
    seconds = (time.perf_counter() - t0) if any(c > 0 for _, c in exes) else 0.0
    return [e for e, _ in exes], seconds


def _run_on_devices(exes, trees, devices):
    """Run every device's slice and wait.

    On accelerators the slices are dispatched asynchronously, so all devices work at once. CPU
    "devices" share the host's cores and thread pool: there each slice runs after the other
    (running the programs concurrently on two forced host devices of a 2-core machine
    deadlocked XLA:CPU's thread pool).
    """
    if all(d.platform == "cpu" for d in devices):
        return [jax.block_until_ready(exe(t)) for exe, t in zip(exes, trees, strict=True)]
    return jax.block_until_ready([exe(t) for exe, t in zip(exes, trees, strict=True)])


def _stack(trees):
    shapes = [[jnp.shape(x) for x in jax.tree_util.tree_leaves(t)] for t in trees]
    for b, s in enumerate(shapes[1:], 1):
        if s != shapes[0]:
            raise ValueError(f"fit_batch: item {b}'s visibility (its rasterised fragments or "
                             "covered pixels) differs in size from item 0's; give the items one "
                             "geometry and camera, or fit them apart")
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def _place(tree, sharding):
    return jax.tree_util.tree_map(
        lambda x: jax.device_put(x, sharding) if isinstance(x, jax.Array) else x, tree)


def _slice(tree, start, stop):
    return jax.tree_util.tree_map(lambda x: x[start:stop], tree)


def _gather(arrays, sharding):
    """Per-device outputs (batch slices) as one array sharded over the batch axis."""
    shape = (sum(a.shape[0] for a in arrays),) + arrays[0].shape[1:]
    return jax.make_array_from_single_device_arrays(shape, sharding, arrays)


def fit_batch(scenes, targets, free: Sequence[str] | str | None = None, solver="lm", *,
              rtol: float | None = None, atol: float | None = None, max_steps: int = 100,
              masks=None, weights=None, views=None, progress: Callable | None = None,
              warm_start: bool | str = True, learning_rate: float = 1e-2,
              spot_softness: float | None = None, refine_hard_edge: bool = True,
              rms_tol: float | None = RMS_TOL, noise: float | None = NOISE_8BIT,
              uncertainty: bool = True, devices=None, backend=None) -> BatchFitResult:
    """Fit B independent items at once (same structure), sharded over `devices`.

    **Arguments** (as `fit`, per item):

    - `scenes`: one start `Scene` for all items, or a list of B scenes of one structure (their
      geometry may differ: each item is then rasterised on its own).
    - `targets`: a (B, H, W, C) array or a list of B items, each one image or a list of T
      images (one per view; `views` is shared by all items).
    - `masks`, `weights`: None or a list of B entries, each what `fit` takes.
    - `devices`: the devices to spread the batch over (default: all local devices).
    - `refine_hard_edge`: as `fit`'s; an item whose spot edge was softened gets its hard-edged
      solves one by one (`fitting.fit`) after the batch.
    - `progress(step, loss, elapsed)`: called after each step of each item that is still
      running, with that item's step number and loss (scalars; the items' calls interleave,
      in no stated order, and carry no item index).

    **Returns:** a `BatchFitResult`.
    """
    max_steps = check_options(max_steps, rms_tol, noise, warm_start)
    items = _targets_list(targets)
    B = len(items)
    if B == 0:
        raise ValueError("fit_batch: no targets")
    shared_scene = not isinstance(scenes, list | tuple)
    scene_list = [scenes] * B if shared_scene else list(scenes)
    if len(scene_list) != B:
        raise ValueError(f"fit_batch: {len(scene_list)} scenes for {B} targets")
    rtol, atol = default_tolerances(scene_list[0], rtol, atol)
    opt = make_solver(solver, rtol, atol, learning_rate)
    solver_name = solver if isinstance(solver, str) else type(solver).__name__
    # one entry per item, as `fit` takes one per target (a number weights every item alike)
    try:
        masks_l = _per_target(masks, B, "masks")
        weights_l = _per_target(weights, B, "weights")
    except ValueError as e:
        raise ValueError(f"fit_batch: {str(e).replace('targets', 'items')}") from None
    if devices is not None:
        if isinstance(devices, jax.Device):
            devices = [devices]
        try:
            devices = list(devices)       # (an iterator was consumed by a length check)
        except TypeError:
            raise ValueError(f"fit_batch: devices is a {type(devices).__name__}; give a list "
                             "of jax devices, or None for all local devices") from None
        if not devices:
            raise ValueError("fit_batch: devices is empty; give at least one device, or None "
                             "for all local devices")
        if not all(isinstance(d, jax.Device) for d in devices) or len(set(devices)) < len(
                devices):
            raise ValueError("fit_batch: devices must be distinct jax devices (e.g. "
                             "jax.local_devices()[:2]), or None for all local devices")

    problems = []
    for b in range(B):
        # one start scene: the visibility's binning plan of its start (`fit`); several: the
        # rasteriser's fallback sizes (per-item plans would differ in structure)
        try:
            problems.append(prepare(scene_list[b], items[b], free, views=views,
                                    masks=masks_l[b], weights=weights_l[b], backend=backend,
                                    spot_softness=spot_softness,
                                    reuse=problems[0] if shared_scene and b else None,
                                    plan_headroom=_PLAN_HEADROOM if shared_scene else None))
        except ValueError as e:     # name the item: each item's targets count from 0
            raise ValueError(f"fit_batch: item {b}: {e}") from None
    st = problems[0].structure
    opt = solver_for(solver, opt, problems[0], rtol, atol)
    for b, p in enumerate(problems[1:], 1):
        if p.structure != st:
            raise ValueError(f"fit_batch: item {b} has another structure than item 0 (free "
                             "paths, effects, image sizes or views differ); fit it apart")
    item_keys = ("targets", "weights", "live_rows", "dead_rss")
    per_item = (tuple(k for k in item_keys if k in problems[0].data)
                if shared_scene else tuple(problems[0].data))
    shared = {k: v for k, v in problems[0].data.items() if k not in per_item}
    batched = dict(data=_stack([{k: p.data[k] for k in per_item} for p in problems]),
                   z0=jnp.stack([p.z0 for p in problems]))

    devices = list(jax.local_devices() if devices is None else devices)
    n_dev = len(devices)
    pad = (-B) % n_dev
    if pad:
        batched = jax.tree_util.tree_map(
            lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)]), batched)
    per = (B + pad) // n_dev
    shared_on = [_place(shared, SingleDeviceSharding(d)) for d in devices]
    batched_on = [_place(_slice(batched, i * per, (i + 1) * per), SingleDeviceSharding(d))
                  for i, d in enumerate(devices)]

    compile_time = warm_time = 0.0
    grid = warm_start is True or warm_start == "grid"
    if warm_start:
        trees = [(st, grid, shared_on[i], batched_on[i]) for i in range(n_dev)]
        exes, c = _compile_on_devices("fit_batch_warm_start", _batch_warm_program, trees)
        compile_time += c
        t0 = time.perf_counter()
        z0s = _run_on_devices(exes, trees, devices)
        warm_time = time.perf_counter() - t0
        batched_on = [dict(b, z0=z) for b, z in zip(batched_on, z0s, strict=True)]
    cfg = Config(history=history_size(max_steps), least_squares=is_least_squares(opt),
                 progress=progress is not None, uncertainty=uncertainty)
    limit = jnp.asarray(max_steps, jnp.int32)
    shared_on = [dict(sh, max_steps=jax.device_put(limit, SingleDeviceSharding(d)))
                 for sh, d in zip(shared_on, devices, strict=True)]
    trees = [(st, cfg, opt, shared_on[i], batched_on[i]) for i in range(n_dev)]
    exes, c = _compile_on_devices("fit_batch", _batch_solve_program, trees)
    compile_time += c
    if progress is not None:
        ProgressHook.begin(progress)
    try:
        t0 = time.perf_counter()
        with quiet_callback_log():
            outs = _run_on_devices(exes, trees, devices)
        solve_time = time.perf_counter() - t0 + warm_time
    except Exception as e:   # the run-time check of a binning plan the geometry outgrew
        if not _plan_overflow(e):
            raise
        raise ValueError("fit_batch: the fit moved the visibility (geometry, camera or soft "
                         "edge) beyond the rasteriser's binning plan; fit these items one by "
                         "one with fitting.fit (it retries with more headroom)") from None
    finally:
        ProgressHook.end()
    sharding = NamedSharding(Mesh(np.asarray(devices), ("batch",)), P("batch"))
    global_x = _gather([o["x"] for o in outs], sharding)
    out_devices = len(global_x.sharding.device_set)
    out = {k: np.concatenate([np.asarray(o[k]) for o in outs]) for k in outs[0]}
    results = []
    for b in range(B):
        ob = {k: v[b] for k, v in out.items()}
        r = build_result(problems[b], ob, solver_name=solver_name, rms_tol=rms_tol,
                         noise=noise, compile_time=compile_time, solve_time=solve_time,
                         warm_time=warm_time, scene=scene_list[b], views=views,
                         compressed=is_compressed(opt, problems[b]))
        if r.spot_softness > 0 and refine_hard_edge:     # as `fit` does (`_hard_edge`)
            again = hard_edge_refit(items[b], solver, masks_l[b], weights_l[b], rtol=rtol,
                                    atol=atol, max_steps=max_steps,
                                    learning_rate=learning_rate, rms_tol=rms_tol, noise=noise,
                                    uncertainty=uncertainty, backend=backend)
            r = refine(r, problems[b], again, r.spot_softness, rms_tol)
        results.append(r)
    return BatchFitResult(results=results, compile_time=compile_time, solve_time=solve_time,
                          devices=n_dev, sharding=sharding, output_devices=out_devices)
