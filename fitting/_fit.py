"""`fit`: recover free scene parameters from target images with an optimistix solver.

The residual is per pixel and channel, `r = w * (render(scene(x)) - target)` over RGB (and
alpha where an alpha component is free), concatenated over all targets, so least-squares
solvers (LM, GN, Dogleg) see its structure; minimisers (BFGS, Adam) get `0.5 * sum(r^2)`.

**Fast path.** When only shading fields are free (materials, lights, light model, background),
visibility does not change: each view is rasterised once, outside the compiled program
(`difflight.rasterize`), and the residual re-shades the cached `Fragments`
(`difflight.shade_fragments`). Effects (`difflight.scene_effects(scene, free=paths)`) are
derived outside too, so the compiled residual is pure shading of only the terms the scene uses.
Free geometry, camera or raster fields use `difflight.render` each evaluation.

**Terms path.** When only materials are free (the default: ambient, diffuse, specular,
shininess), the lights are held too, and GL's colour is affine in the material colours and a
power in the shininess: the light terms (`difflight.lighting_terms`: normals, attenuation,
spots, half vectors) are computed once per fit, in `prepare` with the visibility, and shared by
the warm start and the solve; each residual runs only
`difflight.shade_live_channels`: the materials applied to the terms, gathered into the pixels some
fragment covers. The residual then has only those rows (background pixels cannot change;
their constant sum of squares is added to the reported loss, RMS and history). There "lm",
"gn" and "dogleg" run on normal equations from a compressed Jacobian (`_sparse_jac`,
`_normal_lm`: colour channels do not mix, 4 forward-mode products for 10 columns). Measured on
torus-256 (benchmarks/bench_fit.py, 10 material numbers, float64, 2-core CPU): LM to 1e-4
0.69 -> 0.15 s (terms path; steps of ~25 ms: the materialised 98,304 x 10 Jacobian) -> 0.033 s
(compressed normal equations; steps of ~5 ms) -> 0.011-0.016 s (channel-major rows, the
constant rows summed in `prepare`; steps of ~1.5-2.5 ms), Adam ~5 -> ~2 -> 1.0-1.7 ms per step;
on a quieter machine (2026-12-16) LM to 1e-4 0.0043 s, steps of 0.52 ms, Adam's 0.41-0.44.

**Views.** Each target has a scene: `views[t]` is a `Scene` (the free values are written into
it at the same paths, everything else is its own: camera, lights, size) or a function
`scene -> Scene` applied to the scene with the current values (e.g. `lambda s: eqx.tree_at(
lambda s: s.camera, s, cam2)`). Without `views`, every target is compared with `scene`. A view
function is part of the compiled program: define it once, outside a loop of fits (a new
`lambda` per fit compiles every fit again).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import numbers
import threading
import time
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from difflight._tracing import count_trace

from . import _free as F
from ._cutoff import cutoff_intervals, polish_cutoffs, render_rss
from ._hard_edge import refine
from ._normal_lm import NormalLevenbergMarquardt
from ._result import FitResult, ParameterRow
from ._solve import ProgressHook, compiled, history_size, solve_loop
from ._solvers import (
    check_number,
    extra_message,
    is_least_squares,
    make_solver,
    on_normal_equations,
    result_message,
    result_name,
)
from ._sparse_jac import channel_pattern, sparse_normal_equations
from ._truncation import truncation_warning
from ._uncertainty import NOISE_8BIT, analyse, noise_threshold
from ._views import target_scenes
from ._warmstart import SATURATED as _SATURATED
from ._warmstart import compressed_warm_start
from ._warmstart import warm_start as _warm_start

__all__ = ["fit", "Backend", "default_backend", "prepare", "Problem"]

RMS_TOL = 1.0 / 255.0


@dataclasses.dataclass(frozen=True)
class Backend:
    """The four renderer entry points `fit` uses (difflight's by default).

    A custom differentiable forward model can be fitted by passing one with the same contract.
    """

    rasterize: Callable
    shade_fragments: Callable
    render: Callable
    scene_effects: Callable
    # optional, the material-only path: light terms once, then only the materials (see below)
    lighting_terms: Callable | None = None
    shade_terms: Callable | None = None
    live_pixels: Callable | None = None
    shade_live: Callable | None = None
    shade_live_channels: Callable | None = None   # shade_live as (P,) channels (faster rows)


_DEFAULT: list = []


def default_backend() -> Backend:
    """difflight's `rasterize`, `shade_fragments`, `render` and `scene_effects`."""
    if not _DEFAULT:
        import difflight as dl

        missing = [n for n in ("rasterize", "shade_fragments", "render", "scene_effects")
                   if not hasattr(dl, n)]
        if missing:
            raise RuntimeError("difflight does not provide " + ", ".join(missing)
                               + " (the renderer is not installed); fitting needs it")
        _DEFAULT.append(Backend(dl.rasterize, dl.shade_fragments, dl.render, dl.scene_effects,
                                *(getattr(dl, n, None) for n in (
                                    "lighting_terms", "shade_terms", "live_pixels",
                                    "shade_live", "shade_live_channels"))))
    return _DEFAULT[0]


# --- the problem: static structure and dynamic data ---------------------------------------------

@dataclasses.dataclass(frozen=True)
class Structure:
    """Everything that decides the compiled program (static, hashable)."""

    params: tuple[F.FreeParam, ...]
    effects: tuple  # per target: what backend.scene_effects returned
    view_fns: tuple  # per target: None (a Scene in data) or a callable
    fast: bool
    channels: tuple[tuple[int, ...], ...]  # per target
    backend: Backend
    terms: bool = False  # only materials free: light terms once, then shade_terms
    # the solver's dtype (its iterate, residual and normal equations; `solver_dtype`)
    solver_dtype: str = "float64"


@dataclasses.dataclass
class Problem:
    """A fit prepared on the host: `structure` (static) and `data` (arrays) for the program."""

    structure: Structure
    data: dict
    z0: jax.Array
    x0: list
    m: int
    prepare_time: float


def _image_array(t, dtype, what: str) -> np.ndarray:
    a = np.asarray(t)
    if a.dtype == np.uint8:
        a = a / 255.0
    elif a.dtype == np.uint16:
        a = a / 65535.0
    a = np.asarray(a, np.float64)
    if a.ndim != 3 or a.shape[-1] not in (3, 4):
        raise ValueError(f"{what} must be an image of shape (H, W, 3) or (H, W, 4), got shape "
                         f"{a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} contains NaN or inf; give finite pixel values")
    if a.size and a.max() > 2.0:
        warnings.warn(f"{what} has values up to {a.max():.4g}, but targets are compared with "
                      "renders in [0, 1]; divide 8-bit values by 255 (uint8 and uint16 "
                      "arrays are scaled already)", stacklevel=3)
    return a


def _targets_list(targets) -> list:
    if isinstance(targets, np.ndarray | jax.Array) and np.ndim(targets) == 4:
        return list(targets)
    if isinstance(targets, np.ndarray | jax.Array):
        return [targets]
    return list(targets)


def _per_target(x, n: int, what: str) -> list:
    """One entry per target: None, a number for all, a list, or a stacked (T, ...) array."""
    if x is None:
        return [None] * n
    if isinstance(x, list | tuple):
        # (first: np.ndim of [None, mask] or of masks of two sizes raises NumPy's
        # "inhomogeneous shape")
        if n == 1 and len(x) != 1:    # one target's mask or weights as nested lists
            return [x]
        if len(x) != n:
            raise ValueError(f"{what}: got {len(x)} for {n} targets; give one per target")
        return list(x)
    if np.isscalar(x) or np.ndim(x) == 0:        # a number, a NumPy / JAX scalar or 0-d array
        return [x] * n
    a = np.asarray(x)
    if n == 1:
        # one target: its entry, or a stack of one ((1, H, W) masks, (1, H, W, C) weights)
        stacked = a.ndim == (3 if what == "masks" else 4) and a.shape[0] == 1
        return [a[0] if stacked else x]
    if a.shape[0] == n:
        return list(a)
    raise ValueError(f"{what}: give one per target ({n} targets), as a list")


def _weight_array(mask, weight, shape, n_ch: int, t: int) -> np.ndarray:
    H, W = shape
    w = np.ones((H, W, n_ch))
    if mask is not None:
        m = np.asarray(mask)
        if m.ndim == 3 and m.shape[-1] == 1:
            m = m[..., 0]
        if m.shape != (H, W):
            raise ValueError(f"masks[{t}] has shape {m.shape}; it must be (H, W) = {(H, W)}")
        if m.dtype != bool:
            # a mask selects (0 = left out), whatever its scale: a PNG's 0/255 mask is not a
            # weight of 255 (give weights for that)
            m = np.asarray(m, np.float64)
            if not np.all(np.isfinite(m)) or np.any(m < 0):
                raise ValueError(f"masks[{t}] must be boolean or finite values >= 0 (0 leaves "
                                 "a pixel out); give weights to weight pixels")
        w = w * (m > 0)[..., None]
    if weight is not None:
        g = np.asarray(weight, np.float64)
        if g.ndim == 0:
            g = np.full((H, W, 1), float(g))
        elif g.ndim == 2:
            g = g[..., None]
        if g.shape[:2] != (H, W) or g.shape[-1] not in (1, n_ch, 3, 4):
            raise ValueError(f"weights[{t}] has shape {g.shape}; give a number, (H, W) or "
                             f"(H, W, C) with (H, W) = {(H, W)}")
        if g.shape[-1] != 1:
            g = g[..., :n_ch] if g.shape[-1] >= n_ch else np.concatenate(
                [g, g[..., -1:]], axis=-1)
        if not np.all(np.isfinite(g)) or np.any(g < 0):
            raise ValueError(f"weights[{t}] must be finite and >= 0")
        w = w * g
    return w


def _channels(params, target_channels: int) -> tuple[int, ...]:
    """RGB, plus alpha when a colour's alpha component is free and the target has alpha."""
    alpha = any("a" in p.labels for p in params
                if p.keys[-1] in ("ambient", "diffuse", "specular", "emission"))
    return (0, 1, 2, 3) if alpha and target_channels == 4 else (0, 1, 2)


def _check_same(params, other, t):
    if tuple(p.path for p in params) != tuple(p.path for p in other) or tuple(
            p.components for p in params) != tuple(p.components for p in other):
        raise ValueError(f"views[{t}] does not have the free parameters the scene has "
                         "(same number of objects and lights needed at the free paths)")


_PLAN_HEADROOM = 2.0        # the first binning plan's headroom when the visibility moves
_PLAN_RETRIES = 3           # then doubled this many times (4, 8, 16) on an overflow
_OVERFLOW = ("needs more binning room", "more candidate slots are filled")


def _planned(scene, headroom: float):
    """`scene` with the binning plan and slots of its concrete geometry, every capacity
    scaled by `headroom` (`difflight._raster.plan_for_moving`). Without one the program
    rasterises with the fallback sizes (4 tiles per face), which a soft raster's margin
    outgrows: a pose or sigma fit in soft mode raised from inside the solve."""
    from difflight._raster import plan_for_moving
    return plan_for_moving(scene, headroom)


@dataclasses.dataclass(frozen=True)
class _PlannedView:
    """A `views` function whose scenes rasterise with the plan of its start view (hashable:
    equal functions and plans give one compiled program)."""

    fn: Callable
    plan: Any
    slots: int | None

    def __call__(self, scene):
        v = self.fn(scene)
        return dataclasses.replace(v, raster=dataclasses.replace(v.raster, plan=self.plan,
                                                                 slots=self.slots))


def _plan_overflow(err: Exception) -> bool:
    return any(m in str(err) for m in _OVERFLOW)


class _DropOverflowLog(logging.Filter):
    """Drops JAX's log of a binning-plan overflow while a fit that catches it runs (`depth`)."""

    def __init__(self):
        super().__init__()
        self.depth = 0
        self.lock = threading.Lock()

    def filter(self, record) -> bool:
        if self.depth == 0 or not record.exc_info or record.exc_info[1] is None:
            return True
        return not _plan_overflow(record.exc_info[1])


_DROP_OVERFLOW_LOG = _DropOverflowLog()
logging.getLogger("jax._src.callback").addFilter(_DROP_OVERFLOW_LOG)


@contextlib.contextmanager
def quiet_callback_log():
    """JAX logs an exception raised inside a callback (equinox's run-time checks: a binning
    plan the geometry outgrew) with its whole traceback, then re-raises it. The fit catches
    that one and retries with more headroom, so the log printed a traceback on stderr (in the
    middle of `fit-material`'s output) for a fit that went on to succeed. Inside this context
    only that overflow's log is dropped (other callback errors are logged as before); a
    counter, so fits in several threads do not undo each other."""
    f = _DROP_OVERFLOW_LOG
    with f.lock:
        f.depth += 1
    try:
        yield
    finally:
        with f.lock:
            f.depth -= 1


_HARD_EDGE = "hard"     # `prepare`'s spot_softness for the second, hard-edged solve (_hard_edge)


def _softness(scene, params, x0, spot_softness) -> float:
    """The spot-edge width (cosine units) when a spot's cutoff or direction is free (GL's hard
    edge gives neither a gradient; the direction of a spot with exponent 0 is seen only
    there): given, or by default 2% of the start cone's `1 - cos(cutoff)` (in [1e-4, 1e-2])."""
    if spot_softness is _HARD_EDGE:
        return 0.0
    cuts = []
    for p, x in zip(params, x0, strict=True):
        if p.keys[0] != "lights" or len(p.keys) != 3:
            continue
        if p.keys[-1] == "spot_cutoff":
            cuts.append(float(x[0]))
        elif p.keys[-1] == "spot_direction":
            c = float(np.asarray(scene.lights[p.keys[1]].spot_cutoff))
            if c < 180.0:                    # (180: not a spot, no edge)
                cuts.append(c)
    if spot_softness is not None and not spot_softness > 0:
        raise ValueError(f"spot_softness = {spot_softness!r} must be > 0 (a hard cone edge has "
                         "no gradient)")
    if not cuts:
        if spot_softness is not None:
            raise ValueError("spot_softness is used only when a spot's cutoff or direction is "
                             "free; leave it out")
        return 0.0
    if spot_softness is not None:
        return float(spot_softness)
    widths = [0.02 * (1.0 - np.cos(np.deg2rad(min(c, 90.0)))) for c in cuts]
    return float(np.clip(min(widths), 1e-4, 1e-2))


def prepare(scene, targets, free=None, *, views=None, masks=None, weights=None,
            backend: Backend | None = None, spot_softness: float | None = None,
            reuse: Problem | None = None, plan_headroom: float | None = None) -> Problem:
    """Validate inputs, rasterise once (fast path), derive effects: everything outside the jit.

    `reuse`: a Problem of the same scene and views whose effects and fragments are taken
    as they are (only targets, masks and weights are new). `plan_headroom`: when the
    visibility moves (not the fast path) and the scenes are difflight's, each view renders
    inside the program with a binning plan of its start geometry with this headroom
    (`_planned`); None: the rasteriser's fallback sizes.
    """
    t_start = time.perf_counter()
    backend = backend or default_backend()
    tlist = _targets_list(targets)
    if not tlist:
        raise ValueError("no targets: give at least one image")
    T = len(tlist)
    params = F.parse_free(scene, free)
    dtype = F.dtype_of(scene)
    sdtype = solver_dtype(dtype)
    x0 = F.start_values(scene, params)
    z0, consts = F.to_internal(params, x0, sdtype)
    vlist = [None] * T if views is None else list(views)
    if len(vlist) != T:
        raise ValueError(f"views: got {len(vlist)} for {T} targets; give one view per target")
    masks_l = _per_target(masks, T, "masks")
    weights_l = _per_target(weights, T, "weights")

    paths = tuple(p.path for p in params)
    fast = all(p.shading for p in params)
    terms = (fast and backend.lighting_terms is not None and backend.shade_terms is not None
             and all(p.in_material for p in params))
    plan = (plan_headroom is not None and not fast and reuse is None
            and backend.render is default_backend().render)
    main_scene = (reuse.data["scene"] if reuse is not None
                  else _planned(scene, plan_headroom) if plan else scene)
    view_fns, view_scenes, frags, effects, tgts, wts, chans = [], [], [], [], [], [], []
    backgrounds = []
    term_list = []
    m = 0
    for t, (tgt, v) in enumerate(zip(tlist, vlist, strict=True)):
        if v is None:
            vs, fn = scene, None
        elif callable(v) and not hasattr(v, "objects"):
            vs, fn = v(scene), v
        else:
            if not hasattr(v, "objects"):
                raise ValueError(f"views[{t}] is a {type(v).__name__}; give a Scene, a function "
                                 "of the scene, or None")
            vs, fn = v, None
            try:
                other = F.parse_free(vs, list(paths))
            except ValueError as e:   # (it blamed "the scene", which has the path)
                raise ValueError(f"views[{t}] does not have the free parameters the scene has "
                                 f"({e})") from None
            _check_same(params, other, t)
            vs = F.set_values(vs, params, [jnp.asarray(x, dtype) for x in x0])
        img = _image_array(tgt, dtype, f"targets[{t}]" if T > 1 else "target")
        if img.shape[:2] != (vs.height, vs.width):
            raise ValueError(f"target {t} is {img.shape[1]}x{img.shape[0]} (WxH) but its scene "
                             f"renders {vs.width}x{vs.height}; resize one of them")
        ch = _channels(params, img.shape[-1])
        w = _weight_array(masks_l[t], weights_l[t], img.shape[:2], len(ch), t)
        m += int(np.count_nonzero(np.broadcast_to(w, img.shape[:2] + (len(ch),))))
        if reuse is not None:
            if len(reuse.structure.effects) != T:
                raise ValueError(f"{T} targets where the first item has "
                                 f"{len(reuse.structure.effects)}; every item needs as many "
                                 "targets (views)")
            effects.append(reuse.structure.effects[t])
            frags.append(reuse.data["frags"][t])
            if terms:
                term_list.append(reuse.data["terms"][t])
        else:
            eff = backend.scene_effects(vs, free=paths)
            soft = _softness(scene, params, x0, spot_softness)
            if soft:
                eff = tuple(dataclasses.replace(e, spot_softness=soft) for e in eff)
            effects.append(tuple(eff))
            frags.append(backend.rasterize(vs) if fast else None)
            if terms:   # once per fit, shared by the warm start and the solve (_fit docs)
                term_list.append(backend.lighting_terms(vs, frags[-1], effects=effects[-1]))
        if reuse is not None:       # (its plans too)
            fn = reuse.structure.view_fns[t]
            vs = reuse.data["views"][t] if reuse.data["views"][t] is not None else vs
        elif plan and fn is not None:
            p_vs = _planned(vs, plan_headroom)
            fn = _PlannedView(fn, p_vs.raster.plan, p_vs.raster.slots)
        elif plan and v is not None:
            vs = _planned(vs, plan_headroom)
        view_fns.append(fn)
        backgrounds.append(vs.background)
        view_scenes.append(None if fn is not None else (None if v is None else vs))
        tgts.append(jnp.asarray(img[..., :len(ch)], dtype))
        wts.append(jnp.asarray(w, dtype))
        chans.append(ch)
    if m == 0:
        raise ValueError("the masks and weights leave no pixel to compare (every residual is "
                         "masked out or weighted 0); unmask some pixels or give non-zero weights")
    lives = None
    if reuse is not None and "live" in reuse.data:
        lives = list(reuse.data["live"])
    elif terms and backend.live_pixels is not None and backend.shade_live is not None:
        lives = [backend.live_pixels(f) for f in frags]
    structure = Structure(params=params, effects=tuple(effects), view_fns=tuple(view_fns),
                          fast=fast, channels=tuple(chans), backend=backend, terms=terms,
                          solver_dtype=np.dtype(sdtype).name)
    data = dict(scene=main_scene, views=tuple(view_scenes), frags=tuple(frags), targets=tuple(tgts),
                weights=tuple(wts), consts=consts)
    if terms:
        data["terms"] = tuple(term_list)
    if lives is not None:
        # per target the (C, P) rows of the target and of the weight (0 on padding rows),
        # channel-major like the residual: its constants, gathered here rather than in every
        # evaluation
        data["live_rows"] = tuple(
            (tg.reshape(-1, tg.shape[-1])[lv.pixels].T,
             (jnp.broadcast_to(w, tg.shape).reshape(-1, tg.shape[-1])[lv.pixels]
              * lv.valid[:, None]).T) for tg, w, lv in zip(tgts, wts, lives, strict=True))
        data["live"] = tuple(lives)
        if not any(bool(jnp.any(w != 0)) for _, w in data["live_rows"]):
            # visibility is fixed on this path: the pixels no object covers show the
            # background whatever the free parameters (before: "converged" in one step, every
            # parameter "undetermined" and advice to add light setups)
            if not any(bool(jnp.any(lv.valid)) for lv in lives):
                raise ValueError("no object covers any pixel of the targets' views (the "
                                 "material cannot change the image): check the camera, the "
                                 "objects' transforms and the culling")
            raise ValueError("the masks and weights keep only pixels no object covers (they "
                             "show the background whatever the material): unmask some of the "
                             "object's pixels or give them non-zero weights")
        data["dead_rss"] = jnp.asarray(sum(
            _dead_rss(f, lv, tg, w, bg)
            for f, lv, tg, w, bg in zip(frags, lives, tgts, wts, backgrounds, strict=True)),
            sdtype)
    # JAX dispatches asynchronously: wait for the visibility, terms and rows here, so their
    # time is the preparation's and not charged to the warm start or the solve that follow
    data = jax.block_until_ready(data)
    return Problem(structure=structure, data=data, z0=z0, x0=x0, m=m,
                   prepare_time=time.perf_counter() - t_start)


def _dead_rss(fragments, live, target, weight, background) -> float:
    """The sum of squares of the residual rows of the pixels no fragment covers (the rows
    the live rows leave out). They show the background whatever the material (RGB: the
    fragments' background weight times the background colour, alpha: the coverage,
    box-filtered like the image), so the constant is computed here, once, on the host;
    `tests/test_fit_terms.py` checks it against a render."""
    H, W = target.shape[:2]
    S = int(fragments.samples)
    bgw = np.asarray(fragments.background, np.float64)
    cov = np.asarray(fragments.coverage, np.float64)
    if S > 1:
        bgw = bgw.reshape(H, S, W, S).mean(axis=(1, 3))
        cov = cov.reshape(H, S, W, S).mean(axis=(1, 3))
    img = np.concatenate([bgw[..., None] * np.asarray(background, np.float64)[:3],
                          cov[..., None]], axis=-1)[..., :target.shape[-1]]
    dead = np.ones(H * W, bool)
    dead[np.asarray(live.pixels)[np.asarray(live.valid)]] = False
    r = (img - np.asarray(target, np.float64)) * np.broadcast_to(np.asarray(weight, np.float64),
                                                                 target.shape)
    return float(np.sum(r.reshape(H * W, -1)[dead] ** 2))


def solver_dtype(scene_dtype):
    """The dtype the solver works in: float64 whenever JAX's x64 mode is on, else the scene's.

    The scene is rendered in its own dtype; its residual is cast to this one. optimistix's
    trust-region solvers make float64 scalars (the step size) when x64 is on, and with a
    float32 iterate their carries change dtype: `LevenbergMarquardt` raised "Vector and
    operator structures do not match", `Dogleg` "cond branches must have equal output types"
    (optimistix 0.1.0). With x64 off everything stays in the scene's dtype."""
    return jnp.float64 if jax.config.jax_enable_x64 else jnp.dtype(scene_dtype)


MAX_STEPS = 1_000_000


def check_options(max_steps, rms_tol, noise, warm_start=True) -> int:
    """`max_steps` as an int, after checking it and `rms_tol`, `noise`, `warm_start`
    (ValueError naming the argument; NumPy scalars are numbers too)."""
    if warm_start not in (True, False, "linear", "grid"):
        raise ValueError(f"warm_start = {warm_start!r}; use True, 'linear' or False")
    if (not isinstance(max_steps, numbers.Integral) or isinstance(max_steps, bool)
            or not 1 <= max_steps <= MAX_STEPS):
        raise ValueError(f"max_steps = {max_steps!r} must be a positive integer, at most "
                         f"{MAX_STEPS:,} (the histories hold one entry per step)")
    check_number("rms_tol", rms_tol, none=True)
    check_number("noise", noise, none=True)
    return int(max_steps)


def default_tolerances(scene, rtol, atol) -> tuple[float, float]:
    """`rtol`, `atol` with None replaced by the scene's dtype default: 1e-8 in float64, 1e-5 in
    float32. The solver's steps cannot be smaller than the dtype's resolution, and a
    highlight multiplies it: `x^s` moves by about `s` ulps per ulp of `x` (measured: a float32
    torus fit at shininess 35 jitters by one-ulp steps that move highlight residuals by
    1.3e-6, so with 1e-6 it could only end at max_steps)."""
    tol = 1e-5 if np.dtype(F.dtype_of(scene)).itemsize <= 4 else 1e-8
    return (tol if rtol is None else rtol), (tol if atol is None else atol)


# --- the compiled residual and program -----------------------------------------------------------

def model_residual(st: Structure, data: dict, values: list):
    """The weighted residual vector for the scene-unit values of the free components.

    When only materials are free (the terms path), rows are only the live pixels' (padding
    rows are 0), channel-major per target ((C, P) flattened); the other rows are constant
    (see `dead_rss`). Otherwise whole (H, W, C) images per target."""
    return jnp.concatenate(residual_blocks(st, data, values))


def residual_blocks(st: Structure, data: dict, values: list) -> list:
    """`model_residual`'s rows in blocks: on the live rows one (P,) block per target and
    channel, otherwise one (H * W * C,) block per target."""
    out = []
    for t, sc in enumerate(target_scenes(st, data, values)):
        n_ch = len(st.channels[t])  # (0, 1, 2) or (0, 1, 2, 3): a slice, not a gather
        if "terms" in data and "live" in data:
            args = (sc, data["frags"][t], data["terms"][t], data["live"][t], st.effects[t])
            if st.backend.shade_live_channels is not None:
                chans = st.backend.shade_live_channels(*args)
            else:
                rows = st.backend.shade_live(*args)
                chans = [rows[:, c] for c in range(rows.shape[-1])]
            tgt_rows, w_rows = data["live_rows"][t]
            # channel-major (C, P): each channel's rows contiguous (`_sparse_jac`), built
            # from the channels without a transpose
            out.extend((chans[c] - tgt_rows[c]) * w_rows[c] for c in range(n_ch))
            continue
        if "terms" in data:
            img = st.backend.shade_terms(sc, data["frags"][t], data["terms"][t],
                                         effects=st.effects[t])
        elif st.fast:
            img = st.backend.shade_fragments(sc, data["frags"][t], effects=st.effects[t])
        else:
            img = st.backend.render(sc, effects=st.effects[t])
        r = (img[..., :n_ch] - data["targets"][t]) * data["weights"][t]   # (H, W, C) images
        out.append(r.reshape(-1))
    return [r.astype(st.solver_dtype) for r in out]    # (a float32 scene with x64 on)


def residual_row_weights(st: Structure, data: dict):
    """The weight of each row of `model_residual`, in its order."""
    out = []
    for t in range(len(st.effects)):
        if "terms" in data and "live" in data:
            w_rows = data["live_rows"][t][1]
            out.extend(w_rows[c] for c in range(len(st.channels[t])))
        else:
            tgt = data["targets"][t]
            out.append(jnp.broadcast_to(data["weights"][t], tgt.shape).reshape(-1))
    return jnp.concatenate(out).astype(st.solver_dtype)


def dead_rss(data: dict, dtype):
    """The sum of squares of the residual rows the live rows leave out (constant in the
    material, computed in `prepare`; 0 without the terms path)."""
    return data.get("dead_rss", jnp.zeros((), dtype))


def residual_of_z(st: Structure, data: dict, z):
    # The barrier: the chart's values (bounds folding, a few scalar ops per parameter) are
    # computed once; XLA:CPU would fuse them into the per-pixel loops and recompute them for
    # every residual entry (every solver and the gradient alike).
    return model_residual(st, data, jax.lax.optimization_barrier(
        F.to_scene(st.params, data["consts"], z)))


def saturated_mask(st: Structure, data: dict):
    """Residual entries (in `model_residual`'s order) whose target is saturated."""
    out = []
    for t in range(len(st.effects)):
        if "live_rows" in data:
            sat = data["live_rows"][t][0] >= _SATURATED
        else:
            sat = data["targets"][t] >= _SATURATED
        out.append(sat.reshape(-1))
    return jnp.concatenate(out)


@dataclasses.dataclass(frozen=True)
class Config:
    """Static settings of the solve program."""

    history: int
    least_squares: bool
    progress: bool
    uncertainty: bool


def _flat(values):
    return jnp.concatenate([jnp.reshape(v, (-1,)) for v in values])


def solve_program(tree):
    """The compiled fit (trace counter "fit")."""
    count_trace("fit")
    return solve_core(*tree)


def _normal_equations(st: Structure, data: dict):
    """The sparse normal equations of the terms path's residual (`fitting._sparse_jac`), or
    None where its channel pattern does not hold.

    The forward-mode products are taken in scene units and the chart (bounds folding,
    elementwise for these parameters: `dx/dz` diagonal) is applied to the small `J^T J`
    after: differentiated through inside, its few scalar ops per parameter were fused into the
    per-pixel loops and recomputed for every residual entry and product (most of the step's
    time on XLA:CPU); the values themselves go in through an optimisation barrier."""
    pattern = channel_pattern(st.params) if st.terms else None
    if pattern is None or "live" not in data:
        return None
    block_channels = [c for chans in st.channels for c in chans]   # residual_blocks' order
    sizes = np.cumsum([p.n_comp for p in st.params])[:-1]

    def blocks_of_x(x, d):
        return residual_blocks(st, d, jnp.split(x, sizes))

    normal_x = sparse_normal_equations(blocks_of_x, pattern, block_channels)

    def normal(z, d):
        def chart(zz):
            return _flat(F.to_scene(st.params, d["consts"], zz))
        # the barrier: the same for the chart's values (computed once, not per entry)
        # dx/dz is diagonal (colour components and shininess fold one by one): its diagonal
        # is one forward-mode product with ones
        x, dx = jax.jvp(chart, (z,), (jnp.ones_like(z),))
        x = jax.lax.optimization_barrier(x)
        r, g, H, rr = normal_x(x, d)
        return r, dx * g, dx[:, None] * H * dx[None, :], rr

    return normal


def solver_for(solver, opt, problem: Problem, rtol: float, atol: float):
    """`opt`, or for the names "lm", "gn", "dogleg" the same optimistix descent and search
    on normal equations with the parameters' bounds (`fitting._normal_lm`): sparse ones on
    the terms path, dense ones elsewhere."""
    if isinstance(solver, str) and solver.lower() in ("lm", "gn", "dogleg"):
        return on_normal_equations(solver.lower(), rtol, atol)
    return opt


def is_compressed(opt, problem: Problem) -> bool:
    """Whether `opt` runs on the compressed Jacobian's normal equations."""
    return (isinstance(opt, NormalLevenbergMarquardt)
            and _normal_equations(problem.structure, problem.data) is not None)


def solve_core(st: Structure, cfg: Config, solver, data: dict, z0):
    """Solver loop, final residual, the Jacobian's R factor and the chart Jacobian G."""
    dead = dead_rss(data, z0.dtype)        # constant: the rows the terms path leaves out
    normal = isinstance(solver, NormalLevenbergMarquardt)
    ne = _normal_equations(st, data) if normal else None
    bounds = F.internal_bounds(st.params, z0.dtype) if normal else None
    y, n, res, hist, phist = solve_loop(
        solver, lambda z, d: residual_of_z(st, d, z), z0, data,
        least_squares=cfg.least_squares, max_steps=data["max_steps"], history=cfg.history,
        to_params=lambda z: _flat(F.to_scene(st.params, data["consts"], z)), progress=cfg.progress,
        loss_offset=0.5 * dead, normal_equations=ne, bounds=bounds)
    x = F.to_scene(st.params, data["consts"], y)
    out = dict(z=y, x=_flat(x), steps=n, code=res._value, history=hist, param_history=phist)
    if cfg.uncertainty or not _history_ends_at_y(solver):
        r = residual_of_z(st, data, y)
        out["rss"] = jnp.sum(r * r) + dead
    else:
        # the last history entry is the loss at `y` (the accepted point), dead rows included,
        # unless the last step was not finite (`solve_loop` then keeps the previous `y`):
        # the residual is evaluated again only then
        out["rss"] = jax.lax.cond(
            (res == optx.RESULTS.nonfinite) | (n == 0),
            lambda: jnp.sum(jnp.square(residual_of_z(st, data, y))) + dead,
            lambda: 2.0 * hist[n - 1])
    if cfg.uncertainty:
        n_local = sum(p.n_local for p in st.params)
        zero = jnp.zeros((n_local,), y.dtype)
        J = jax.jacfwd(lambda d: model_residual(st, data, F.local_to_scene(st.params, x, d)))(zero)
        if J.shape[0] < n_local:
            J = jnp.concatenate([J, jnp.zeros((n_local - J.shape[0], n_local), J.dtype)])
        out["R"] = jnp.linalg.qr(J, mode="r")
        # Residuals no parameter can move (background, masked or saturated pixels) carry no
        # information: they count neither as degrees of freedom nor in the noise estimate.
        live = jnp.any(J[: r.shape[0]] != 0, axis=1)
        out["m_live"] = jnp.sum(live)
        out["rss_live"] = jnp.sum(jnp.where(live, r * r, 0.0))
        w = residual_row_weights(st, data)
        out["w2_live"] = jnp.sum(jnp.where(live, w * w, 0.0))
        out["G"] = jax.jacfwd(lambda d: _flat(F.local_to_scene(st.params, x, d)))(zero)
    return out


def _history_ends_at_y(solver) -> bool:
    """True for the solvers whose state keeps the loss of the point each step returns, so that
    `solve_loop`'s last history entry is the loss at the solution (optimistix's Gauss-Newton
    family and quasi-Newton minimisers, `NormalLevenbergMarquardt`); not for optax minimisers
    (their steps compute the loss of the point they start from) or solvers of other kinds."""
    return isinstance(solver, (NormalLevenbergMarquardt, optx.AbstractGaussNewton,
                               optx.AbstractQuasiNewton))


def warm_program(tree):
    """The compiled warm start (trace counter "fit_warm_start")."""
    count_trace("fit_warm_start")
    return warm_core(*tree)


def warm_core(st: Structure, grid: bool, data: dict, z0):
    """The warm start: on the terms path from the compressed Jacobian's Gram matrices
    (`compressed_warm_start`), otherwise from a dense basis of the colour columns."""
    pattern = channel_pattern(st.params) if st.terms else None
    if pattern is not None and "live" in data:
        sizes = np.cumsum([p.n_comp for p in st.params])[:-1]
        # residual_blocks' order: per target, per channel (the target rows are (C, P))
        keep = [(tgt_rows[c] < _SATURATED).astype(z0.dtype)
                for (tgt_rows, _), chans in zip(data["live_rows"], st.channels, strict=True)
                for c in range(len(chans))]
        x0 = _flat(F.to_scene(st.params, data["consts"], z0))
        return compressed_warm_start(
            lambda x: residual_blocks(st, data, jnp.split(x, sizes)), x0, z0, keep, pattern,
            [c for chans in st.channels for c in chans], st.params, grid=grid)
    return _warm_start(lambda z: residual_of_z(st, data, z), z0, saturated_mask(st, data),
                       st.params, grid=grid)


def _effects_softness(effects) -> float:
    vals = [getattr(e, "spot_softness", 0.0) for per in effects for e in per]
    return float(max(vals)) if vals else 0.0


# --- results ---------------------------------------------------------------------------------

def _block(tree):
    return jax.tree_util.tree_map(lambda a: np.asarray(a), jax.block_until_ready(tree))


def _weight_scale(out: dict) -> float:
    """The RMS weight of the informative residual rows (those some parameter moves; 1
    without weights): the factor from the noise of a target's value to the noise of its
    weighted residual, so that scaling every weight by c changes no verdict (before, weights
    0.01 made ambient undetermined), and the weights of rows no parameter moves (background,
    masked-out or saturated pixels) change none either (before, weighting the background 300x
    did). `out`: the solve program's, with the uncertainty's `m_live` and `w2_live`."""
    m_live = int(out["m_live"])
    return float(np.sqrt(float(out["w2_live"]) / m_live)) if m_live > 0 else 1.0


def _frozen_note(param_history: np.ndarray) -> str:
    """What to add to the max_steps message when the last 3 or more steps left the parameters
    exactly where they were. LM and Dogleg (a trust region) and BFGS (a backtracking line
    search) test convergence on accepted steps only, as optimistix does: at an optimum that
    roundoff cannot improve they reject every step until max_steps (a noisy 32 x 32 target:
    steps 10-32 of one LM fit changed nothing; a BFGS fit idled 33), and the message blamed
    the tolerances or the start."""
    n = 0
    for k in range(len(param_history) - 1, 0, -1):
        if not np.array_equal(param_history[k], param_history[k - 1]):
            break
        n += 1
    if n >= 3:
        return (f" (the parameters did not change in the last {n} steps: every step was "
                "rejected, as at an optimum roundoff cannot improve; loosen rtol/atol to have "
                "it called converged)")
    # or jittered within a hair: a spot cutoff fit on its softened edge moved by 1e-6 around
    # 20.0227 for 90 steps, above rtol 1e-8, and ended "max_steps" with the returned scene
    # exact (RMS 0)
    h = np.asarray(param_history, np.float64)
    if len(h) < 11 or not np.all(np.isfinite(h[-11:])):
        return ""
    tail = h[-11:]
    scale = np.maximum(np.abs(tail).max(axis=0), 1e-12)
    spread = float(np.max((tail.max(axis=0) - tail.min(axis=0)) / scale))
    if spread > 1e-5:
        return ""
    return (f" (the parameters moved by at most {spread:.1g} of their size in the last 10 "
            "steps: the solver jitters about an optimum it cannot pin down to rtol/atol; "
            "loosen them to have it called converged)")


def build_result(problem: Problem, out: dict, *, solver_name: str, rms_tol, noise,
                 compile_time: float, solve_time: float, warm_time: float, scene,
                 views, compressed: bool = False) -> FitResult:
    """Host side: fitted scenes, the parameter table, uncertainty, verdict."""
    st = problem.structure
    params = st.params
    x = np.asarray(out["x"], np.float64)
    xs, i = [], 0
    for p in params:
        xs.append(x[i:i + p.n_comp])
        i += p.n_comp
    steps = int(out["steps"])
    code = int(out["code"])
    rss = float(out["rss"])
    softness = _effects_softness(st.effects)
    if softness > 0:
        # the fit saw the cutoff through a soft cone edge; the result is judged as GL renders
        # it (before: RMS 0.0105 and "target_not_reached" for a scene whose GL render was
        # the target's), after the cutoff is moved to the hard edge's best fit
        xs, rss = polish_cutoffs(st, problem.data, xs, softness)
    elif not st.fast:
        # the fit rendered on a binning plan with headroom, whose larger faces-per-tile packs
        # the soft candidates' keys coarser, so near-ties at the K-th slot can differ (2.5e-4
        # in a pixel): the RMS and verdict are the returned scene's, as dl.render renders it
        rss = render_rss(st, problem.data, xs, st.effects)
    m = problem.m
    rms = float(np.sqrt(rss / m)) if m else float("nan")
    name, message = result_name(code), result_message(code)
    success = name == "converged"
    if success and rms_tol is not None and not rms <= rms_tol:
        name, success = "target_not_reached", False
        message = extra_message(name) + f" (RMS {rms:.3g} > rms_tol {rms_tol:.3g})"
    if name == "max_steps":
        message += _frozen_note(np.asarray(out["param_history"])[:steps])
    warnings: list[str] = []
    if "R" in out:
        intervals = {}
        # the noise is per unweighted residual: the Jacobian is of the weighted ones
        noise = None if noise is None else noise * _weight_scale(out)
        if softness > 0:      # a free cutoff's soft cone edge
            thr = noise_threshold(float(out["rss_live"]), int(out["m_live"]),
                                  int(np.asarray(out["R"]).shape[1]), noise)
            intervals = cutoff_intervals(st, problem.data, xs, thr)
        unc = analyse(out["R"], out["G"], F.local_scales(params, xs), float(out["rss_live"]),
                      int(out["m_live"]), params, noise=noise, intervals=intervals)
        stderr, und, sigma = unc.stderr, unc.undetermined, unc.sigma
        warnings += unc.warnings()
        combos = [c[0] for c in unc.combinations]
        dead = unc.dead_field()
        sv = unc.singular_values
    else:
        stderr = np.full(x.shape, np.nan)
        und = np.zeros(x.shape, bool)
        sigma, combos, sv, dead = float("nan"), [], np.zeros(0), False
    rows, bound_hits, j = [], [], 0
    for p, x0p, xp in zip(params, problem.x0, xs, strict=True):
        hits = F.at_bound(p, xp)
        for k, nm in enumerate(p.component_names):
            rows.append(ParameterRow(name=nm, path=p.path, start=float(x0p[k]), value=float(xp[k]),
                                     stderr=float(stderr[j]), bound=p.bound_text,
                                     at_bound=bool(hits[k]), undetermined=bool(und[j])))
            if hits[k]:
                bound_hits.append(f"{nm} = {xp[k]:g}")
            j += 1
    if bound_hits:
        warnings.append("at a bound of its range: " + ", ".join(bound_hits)
                        + " (the standard error ignores the bound)")
    if not success and name not in ("target_not_reached",):
        warnings.append(f"the solver did not converge: {message}")
    if dead and not success:
        warnings.append("the fit did not succeed and some parameters do not change the render "
                        "where it ended: the start may be where they have no effect (a light "
                        "inside the object or turned away, every attenuation factor 0); "
                        "start elsewhere before adding targets")
    fitted = F.set_values(scene, params, [jnp.asarray(v) for v in xs])
    fitted_views = []
    for v in views if views is not None else []:
        if v is None:
            fitted_views.append(fitted)
        elif callable(v) and not hasattr(v, "objects"):
            fitted_views.append(v(fitted))
        else:
            fitted_views.append(F.set_values(v, params, [jnp.asarray(a) for a in xs]))
    if not st.fast:     # the visibility moved: did the soft raster's K candidates truncate?
        w = truncation_warning([fitted] if views is None else fitted_views, st.backend.rasterize)
        if w is not None:
            warnings.append(w)
    hist = np.asarray(out["history"])[:steps]
    phist = np.asarray(out["param_history"])[:steps]
    return FitResult(scene=fitted, views=fitted_views, parameters=rows, result=name, code=code,
                     message=message, success=success, rms=rms, loss=0.5 * rss, n_residuals=m,
                     steps=steps, compile_time=compile_time, solve_time=solve_time,
                     warm_start_time=warm_time, history=hist, param_history=phist,
                     warnings=warnings, undetermined=combos, sigma=sigma, solver=solver_name,
                     free=tuple(p.path for p in params), singular_values=sv,
                     prepare_time=problem.prepare_time, fast_path=st.fast,
                     terms_path=st.terms, compressed_jacobian=compressed,
                     spot_softness=softness)


def _solve(problem: Problem, solver, opt, rtol, atol, warm_start, max_steps, progress,
           uncertainty):
    """The warm start and the solve of a prepared problem: `(out, solver, compile seconds,
    solve seconds (warm start included), warm start seconds)`."""
    st = problem.structure
    opt = solver_for(solver, opt, problem, rtol, atol)
    compile_time = warm_time = 0.0
    z0 = problem.z0
    if warm_start:
        tree = (st, warm_start is True or warm_start == "grid", problem.data, z0)
        exe, c = compiled("fit_warm_start", warm_program, tree)
        compile_time += c
        t0 = time.perf_counter()
        z0, _ = jax.block_until_ready(exe(tree))
        warm_time = time.perf_counter() - t0
    cfg = Config(history=history_size(max_steps), least_squares=is_least_squares(opt),
                 progress=progress is not None, uncertainty=uncertainty)
    data = dict(problem.data, max_steps=jnp.asarray(max_steps, jnp.int32))
    tree = (st, cfg, opt, data, z0)
    exe, c = compiled("fit", solve_program, tree)
    compile_time += c
    t0 = time.perf_counter()
    if progress is not None:
        ProgressHook.begin(progress)
    try:
        out = _block(exe(tree))
    finally:
        ProgressHook.end()
    return out, opt, compile_time, time.perf_counter() - t0 + warm_time, warm_time


# --- the public entry point --------------------------------------------------------------------

def fit(scene, targets, free: Sequence[str] | str | None = None, solver="lm", *,
        rtol: float | None = None, atol: float | None = None, max_steps: int = 100, masks=None,
        weights=None, views=None, progress: Callable | None = None, warm_start: bool | str = True,
        learning_rate: float = 1e-2, spot_softness: float | None = None,
        refine_hard_edge: bool = True, rms_tol: float | None = RMS_TOL,
        noise: float | None = NOISE_8BIT, uncertainty: bool = True,
        backend: Backend | None = None) -> FitResult:
    """Fit the free parameters of `scene` so its renders match `targets`.

    **Arguments:**

    - `scene`: the `difflight.Scene` holding the start values (its free fields) and everything
      held fixed.
    - `targets`: one image (H, W, 3|4) in [0, 1] (uint8/uint16 are scaled), a list of them, or
      a (T, H, W, C) array. RGB is compared; alpha only when an alpha component is free.
    - `free`: paths of the free fields (see `fitting._free`); default the first object's
      material ambient, diffuse, specular (RGB) and shininess. Unknown paths raise ValueError
      listing the valid ones.
    - `solver`: "lm" (default), "gn", "dogleg", "bfgs", "adam" (`learning_rate`), or an
      optimistix solver. `rtol`, `atol`, `max_steps` as optimistix's; never throws. The
      tolerances default to 1e-8 in float64 and 1e-5 in float32 (a float32 fit cannot move
      by less than a step of the dtype, which a highlight amplifies; tighter, it can end at
      max_steps, see `default_tolerances`). With JAX's x64 mode on the solver itself works in
      float64 whatever the scene's dtype (`solver_dtype`); the scene renders in its own.
    - `masks`: per target (H, W), zero/False pixels ignored, every other pixel used as it is
      (a mask selects; it does not weight). `weights`: per target a number,
      (H, W) or (H, W, C), multiplying the residual (1/sigma per pixel; the loss gets w^2).
    - `views`: per target a `Scene` or a function `scene -> Scene` (see the module docs).
    - `progress`: `progress(step, loss, elapsed_seconds)`, called on the host after each step
      (and `progress.started()`, if it has one, once the inputs are checked).
    - `warm_start`: True (linear solve for the material colours and a refined shininess grid),
      "linear" (no grid) or False. It is kept only if it lowers the loss.
    - `spot_softness`: when a spot's cutoff or direction is free, GL's hard cone edge is
      replaced by a logistic of this width (in cosine units) so they have a gradient; default
      2% of the start cone's `1 - cos(cutoff)`, within [1e-4, 1e-2]. The cutoffs are then
      polished on the hard edge, and the other free parameters solved again with it from
      there (`fitting._hard_edge`; kept where it fits better: `refined_hard_edge`), unless
      `refine_hard_edge` is False (for a target rendered with the same soft edge).
    - `rms_tol`: a converged fit whose RMS residual exceeds it is reported as
      "target_not_reached" (not a success); None disables it. Default: one 8-bit step.
    - `noise`: the per-residual noise floor used to decide undetermined combinations.
    - `backend`: the renderer entry points (difflight's by default).

    **Returns:** a `FitResult`. A NaN/inf start value raises ValueError.
    """
    max_steps = check_options(max_steps, rms_tol, noise, warm_start)
    rtol, atol = default_tolerances(scene, rtol, atol)
    opt = make_solver(solver, rtol, atol, learning_rate)
    solver_name = solver if isinstance(solver, str) else type(solver).__name__
    compile_time = 0.0
    headroom = _PLAN_HEADROOM
    for attempt in range(_PLAN_RETRIES + 1):
        t_attempt = time.perf_counter()
        problem = prepare(scene, targets, free, views=views, masks=masks, weights=weights,
                          backend=backend, spot_softness=spot_softness, plan_headroom=headroom)
        if callable(getattr(progress, "started", None)):
            progress.started()          # the inputs are checked: compiling and solving begin
        try:
            with quiet_callback_log():
                out, opt_used, c, solve_time, warm_time = _solve(
                    problem, solver, opt, rtol, atol, warm_start, max_steps, progress,
                    uncertainty)
            compile_time += c
            break
        except Exception as e:   # the run-time check of a binning plan the geometry outgrew
            if not _plan_overflow(e) or problem.structure.fast:
                raise
            compile_time += time.perf_counter() - t_attempt   # (mostly compiling)
            if attempt == _PLAN_RETRIES:
                raise ValueError(
                    f"the fit moved the visibility (geometry, camera or soft edge) beyond the "
                    f"rasteriser's binning plan, taken from the start with {headroom:g}x "
                    "headroom: start closer to the targets or free fewer of those "
                    "parameters") from None
            headroom *= 2.0
    opt = opt_used
    result = build_result(problem, out, solver_name=solver_name, rms_tol=rms_tol, noise=noise,
                          compile_time=compile_time, solve_time=solve_time,
                          warm_time=warm_time, scene=scene, views=views,
                          compressed=is_compressed(opt, problem))
    if result.spot_softness > 0 and refine_hard_edge:
        # the soft cone edge biases the spot's direction and exponent as well as its cutoff:
        # solve them again with GL's edge (`_hard_edge`)
        again = hard_edge_refit(targets, solver, masks, weights, rtol=rtol, atol=atol,
                                max_steps=max_steps, learning_rate=learning_rate,
                                rms_tol=rms_tol, noise=noise, uncertainty=uncertainty,
                                backend=backend)
        result = refine(result, problem, again, result.spot_softness, rms_tol)
    return result


def hard_edge_refit(targets, solver, masks, weights, **options) -> Callable:
    """`_hard_edge.refine`'s `fit_again(scene, views, free)`: `fit` of the same targets with
    GL's hard cone edge and no warm start, the other `options` as the first fit's."""
    def again(scene, views, free):
        return fit(scene, targets, free, solver, masks=masks, weights=weights, views=views,
                   warm_start=False, spot_softness=_HARD_EDGE, **options)
    return again
