"""Benchmark: what accuracy costs in time, for rendering and for fitting (issue 6, part 2).

Every knob that trades accuracy for time is swept one at a time from a default, and both sides
are measured. Two scenes:

- **torus-256** (issue 3's reference scene: torus R = 1, r = 0.4, one point light, Phong);
- **spot-metal**: a ground plane, a metal sphere (shininess 120) and a plastic torus under an
  attenuated spot light and a dim point light (a highlight and a cone edge to miss).

**Rendering knobs**: resolution; n x n supersampling; soft rasteriser sigma, gamma and K
candidates per pixel; tessellation (Gouraud, against a finely tessellated Phong reference);
shading mode; float32 against float64. **Accuracy**: image RMSE and max error (RGB) against the
scene's reference image (finest tessellation, Phong, hard, 4 x 4 supersampling, float64, at
the default output size; coarser images are compared after pixel replication, finer after a
box filter), and gradient error against float64 central finite differences of the reference:
the gradient of the image's weighted mean `L = mean(w(u, v) * rgb)` (a fixed ramp `w`, so a
moving silhouette changes it) w.r.t. shading parameters (material, light) and one geometry
parameter (an object's x translation: silhouette gradients), reported apart as
`grad_err_shading` and `grad_err_geometry` (relative, RMS over the parameters).
**Time**: ms per forward (`render`) and per forward + backward (`jax.value_and_grad` of `L`),
medians over repeats after compilation (compile time apart).

**Fitting knobs** (torus, material k_a, k_d, k_s, shininess from a clearly wrong start, 8-bit
quantised targets): solver (LM, GN, Dogleg, BFGS, Adam at three learning rates), tolerance,
max steps (the iterates of one run), target resolution, coarse-to-fine schedules, number of
views (with the light position free too). **Accuracy**: the largest relative parameter error.
**Time**: solve wall time (including the one rasterisation), compile reported apart.

    python benchmarks/accuracy_vs_time.py [--quick]

writes benchmarks/results/accuracy_vs_time.json (every point) and pareto.png. Importable:
`run_sweeps(quick=False) -> dict`, `plot_pareto(results, path)`, `recommend(results)`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)  # float64 references; float32 runs cast explicitly

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import difflight as dl  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from bench_effects import machine_meta  # noqa: E402
from scenes import cast  # noqa: E402

WHITE = (1.0, 1.0, 1.0, 1.0)
DTYPES = {"float32": jnp.float32, "float64": jnp.float64}


# --- settings and scenes ---------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Settings:
    """One point of a rendering sweep (tess: index into the scene's tessellation levels)."""

    size: int = 256
    samples: int = 1
    mode: str = "hard"
    sigma: float = 0.1
    gamma: float = 1e-3
    candidates: int = 16
    tess: int = 2
    shading: str = "phong"
    dtype: str = "float32"

    def label(self) -> str:
        s = f"{self.size}px S{self.samples} {self.mode}"
        if self.mode == "soft":
            s += f" s{self.sigma:g} g{self.gamma:g} K{self.candidates}"
        return s + f" t{self.tess} {self.shading} {self.dtype[5:]}"


REFERENCE = Settings(samples=4, tess=4, shading="phong", dtype="float64")
TORUS_TESS = (12, 24, 48, 96, 192)  # major segments (minor = half); 48 is torus-256's


def _camera(angle=0.0):
    c, s = np.cos(np.deg2rad(angle)), np.sin(np.deg2rad(angle))
    eye = (3.0 * s, -3.0 * c, 2.5)
    return dl.Camera.look_at(eye, (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), fovy=45.0, aspect=1.0,
                             near=0.1, far=100.0)


TORUS_MATERIAL = dl.Material(ambient=(0.2, 0.1, 0.05, 1.0), diffuse=(0.7, 0.3, 0.2, 1.0),
                             specular=(0.5, 0.5, 0.5, 1.0), shininess=32.0)


def _raster(st: Settings):
    return dl.RasterSettings(mode=st.mode, sigma=st.sigma, gamma=st.gamma,
                             candidates=st.candidates, samples=st.samples)


def torus_scene(st: Settings, material=TORUS_MATERIAL, angle=0.0):
    n = TORUS_TESS[st.tess]
    obj = dl.Object(mesh=dl.torus(1.0, 0.4, n, n // 2), material=material, shading=st.shading)
    light = dl.Light.point((2.0, -2.0, 3.0), diffuse=WHITE, specular=WHITE)
    sc = dl.Scene(objects=[obj], lights=[light], camera=_camera(angle), width=st.size,
                  height=st.size, raster=_raster(st))
    return cast(sc, DTYPES[st.dtype])


def spot_metal_scene(st: Settings):
    t = st.tess
    ground = dl.Object(mesh=dl.plane(3.6, 2 * 2 ** t), transform=dl.translate((0.0, 0.0, -0.5)),
                       material=dl.Material(ambient=(0.3, 0.3, 0.3, 1.0),
                                            diffuse=(0.5, 0.55, 0.5, 1.0),
                                            specular=(0.1, 0.1, 0.1, 1.0), shininess=8.0),
                       shading=st.shading)
    ball = dl.Object(mesh=dl.icosphere(0.5, t + 1), transform=dl.translate((0.55, 0.3, 0.0)),
                     material=dl.Material(ambient=(0.05, 0.05, 0.05, 1.0),
                                          diffuse=(0.2, 0.2, 0.25, 1.0),
                                          specular=(0.9, 0.9, 0.9, 1.0), shininess=120.0),
                     shading=st.shading)
    n = TORUS_TESS[t] // 2
    ring = dl.Object(mesh=dl.torus(0.45, 0.15, n, max(n // 2, 6)),
                     transform=dl.translate((-0.65, -0.25, -0.2)) @ dl.rotate(60.0, (1, 0, 0)),
                     material=dl.Material(diffuse=(0.7, 0.2, 0.2, 1.0),
                                          specular=(0.5, 0.5, 0.5, 1.0), shininess=60.0),
                     shading=st.shading)
    spot = dl.Light.spot((0.4, -1.0, 3.0), (-0.2, 1.0, -3.2), 28.0, 8.0, diffuse=WHITE,
                         specular=WHITE, linear_attenuation=0.05, quadratic_attenuation=0.02)
    fill = dl.Light.point((-2.0, -2.5, 2.0), diffuse=(0.2, 0.2, 0.25, 1.0))
    sc = dl.Scene(objects=[ground, ball, ring], lights=[spot, fill], camera=_camera(),
                  light_model=dl.LightModel(ambient=(0.1, 0.1, 0.1, 1.0)), width=st.size,
                  height=st.size, raster=_raster(st))
    return cast(sc, DTYPES[st.dtype])


SCENES = {"torus-256": torus_scene, "spot-metal": spot_metal_scene}

# Gradient parameters per scene: name -> (where in the scene, finite-difference step).
# Shading parameters first; the last one ("tx") moves an object (silhouette gradients).
_SET = {
    "kd_r": lambda s, v, i=0: _set_obj(s, i, "material.diffuse", lambda a: a.at[0].set(v)),
    "ks": lambda s, v, i=0: _set_obj(s, i, "material.specular", lambda a: a.at[:3].set(v)),
    "shininess": lambda s, v, i=0: _set_obj(s, i, "material.shininess", lambda a: v),
    "light_x": lambda s, v, i=0: _set_light(s, "position", lambda a: a.at[0].set(v)),
    "spot_exponent": lambda s, v, i=0: _set_light(s, "spot_exponent", lambda a: v),
    "tx": lambda s, v, i=0: _set_obj(s, i, "transform", lambda a: a.at[0, 3].set(v)),
}
GRAD_PARAMS = {
    "torus-256": [("kd_r", 0, 1e-3), ("ks", 0, 1e-3), ("shininess", 0, 0.1),
                  ("light_x", 0, 1e-2), ("tx", 0, 3e-2)],
    "spot-metal": [("kd_r", 0, 1e-3), ("ks", 1, 1e-3), ("shininess", 1, 0.5),
                   ("spot_exponent", 0, 0.05), ("light_x", 0, 1e-2), ("tx", 1, 3e-2)],
}


def _set_obj(scene, i, field, fn):
    obj = scene.objects[i]
    if field == "transform":
        obj = dataclasses.replace(obj, transform=fn(obj.transform))
    else:
        name = field.split(".")[1]
        obj = dataclasses.replace(obj, material=dataclasses.replace(
            obj.material, **{name: fn(getattr(obj.material, name))}))
    objs = list(scene.objects)
    objs[i] = obj
    return dataclasses.replace(scene, objects=tuple(objs))


def _set_light(scene, field, fn):
    li = scene.lights[0]
    li = dataclasses.replace(li, **{field: fn(getattr(li, field))})
    return dataclasses.replace(scene, lights=(li, *scene.lights[1:]))


def theta0(name, scene):
    """The gradient parameters' current values."""
    vals = []
    for p, i, _ in GRAD_PARAMS[name]:
        o = scene.objects[i]
        vals.append({"kd_r": lambda: o.material.diffuse[0], "ks": lambda: o.material.specular[0],
                     "shininess": lambda: o.material.shininess,
                     "light_x": lambda: scene.lights[0].position[0],
                     "spot_exponent": lambda: scene.lights[0].spot_exponent,
                     "tx": lambda: o.transform[0, 3]}[p]())
    return jnp.stack([jnp.asarray(v) for v in vals])


def with_theta(name, scene, theta):
    for k, (p, i, _) in enumerate(GRAD_PARAMS[name]):
        scene = _SET[p](scene, theta[k], i)
    return scene


def ramp(size, dtype):
    c = (np.arange(size) + 0.5) / size * 2 - 1
    u, v = np.meshgrid(c, -c)
    return jnp.asarray(1.0 + 0.5 * u + 0.25 * v, dtype)[..., None]


def weighted_mean(img):
    return jnp.mean(ramp(img.shape[0], img.dtype) * img[..., :3])


def to_size(img: np.ndarray, size: int) -> np.ndarray:
    """Pixel replication (coarser) or box filter (finer) to `size` x `size`."""
    h = img.shape[0]
    if h == size:
        return img
    if h < size:
        f = size // h
        return np.repeat(np.repeat(img, f, axis=0), f, axis=1)
    f = h // size
    return img.reshape(size, f, size, f, -1).mean(axis=(1, 3))


# --- timing ----------------------------------------------------------------------------------


def timed(fn, repeats):
    """(result, median ms, compile s): a first (compiling) call, then up to `repeats` timed
    calls (fewer for slow calls: 5 above 0.1 s, 3 above 1 s)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    times = []
    while len(times) < repeats:
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
        repeats = min(repeats, 3 if times[0] > 1.0 else 5 if times[0] > 0.1 else repeats)
    med = statistics.median(times)
    return out, med * 1e3, max(first - med, 0.0)


# --- rendering -------------------------------------------------------------------------------


def reference(name, ref: Settings):
    """The reference image and float64 central finite-difference gradient of `L`."""
    scene = SCENES[name](ref)
    th = theta0(name, scene)
    img = np.asarray(dl.render(scene))

    def L(t):
        return float(weighted_mean(dl.render(with_theta(name, scene, t))))

    g = []
    for k, (_, _, h) in enumerate(GRAD_PARAMS[name]):
        e = jnp.zeros_like(th).at[k].set(h)
        g.append((L(th + e) - L(th - e)) / (2 * h))
    return img, np.asarray(g)


def grad_errors(g, ref_g):
    rel = (np.asarray(g, np.float64) - ref_g) / np.maximum(np.abs(ref_g), 1e-12)
    return (float(np.sqrt(np.mean(rel[:-1] ** 2))), float(abs(rel[-1])), rel.tolist())


def measure_render(name, st: Settings, ref_img, ref_g, repeats=5, grads=True) -> dict:
    scene = SCENES[name](st)
    img, ms, comp = timed(lambda: dl.render(scene), repeats)
    assert img.dtype == DTYPES[st.dtype], f"{st.label()}: rendered {img.dtype}"
    img = np.asarray(img, np.float64)
    assert np.all(np.isfinite(img)), st.label()
    diff = to_size(img, ref_img.shape[0])[..., :3] - ref_img[..., :3]
    out = {"settings": dataclasses.asdict(st), "label": st.label(),
           "faces": sum(int(o.mesh.faces.shape[0]) for o in scene.objects),
           "rmse": float(np.sqrt(np.mean(diff ** 2))), "max_err": float(np.max(np.abs(diff))),
           "ms_forward": ms, "compile_forward_s": comp}
    if grads:
        th = theta0(name, scene)
        vg = jax.value_and_grad(lambda t: weighted_mean(dl.render(with_theta(name, scene, t))))
        (_, g), ms_b, comp_b = timed(lambda: vg(th), repeats)
        es, eg, rel = grad_errors(g, ref_g)
        out.update(ms_forward_backward=ms_b, compile_forward_backward_s=comp_b,
                   grad_err_shading=es, grad_err_geometry=eg, grad_rel_errors=rel,
                   grad=np.asarray(g, np.float64).tolist())
    return out


# knob: (Settings field, torus-256 values, spot-metal values, --quick values, with gradients)
KNOBS = {
    "resolution": ("size", [64, 128, 256, 512], [], [], True),
    "supersampling": ("samples", [1, 2, 4], [1, 2, 4], [1, 2], True),
    "shading": ("shading", ["flat", "gouraud", "phong"], ["gouraud", "phong"],
                ["gouraud", "phong"], True),
    "dtype": ("dtype", ["float32", "float64"], [], [], True),
    "soft_sigma": ("sigma", [1.0, 0.1, 0.01], [0.1], [], True),
    "soft_gamma": ("gamma", [1e-1, 1e-2, 1e-4], [], [], True),
    "soft_candidates": ("candidates", [1, 4, 8, 16, 32], [], [], True),
    "tessellation": ("tess", [0, 1, 2, 3, 4], [0, 1, 2], [], False),
    # several soft settings at once: what silhouette gradients need (see the README)
    "soft_combo": (None, ["float32 s0.1 g0.003 K16", "float64 s0.1 g0.001 K16",
                          "float32 s0.1 g0.01 K32", "float32 s1 g0.01 K32"], [], [], True),
}
COMBOS = {"float32 s0.1 g0.003 K16": dict(sigma=0.1, gamma=3e-3, candidates=16),
          "float64 s0.1 g0.001 K16": dict(dtype="float64", sigma=0.1, gamma=1e-3, candidates=16),
          "float32 s0.1 g0.01 K32": dict(sigma=0.1, gamma=1e-2, candidates=32),
          "float32 s1 g0.01 K32": dict(sigma=1.0, gamma=1e-2, candidates=32)}


def render_sweeps(name, quick=False, log=print, knobs=None, previous=None) -> dict:
    """Every rendering knob of scene `name`, one at a time from the default settings.

    Soft knobs switch the raster mode to soft (sigma 0.1, gamma 1e-3, K 16 unless swept);
    the tessellation knob uses Gouraud shading (against the fine Phong reference).
    `knobs`: only these (the others' points are taken from `previous`, a former result).
    """
    base = Settings(size=32 if quick else 256)
    ref = dataclasses.replace(REFERENCE, size=base.size, tess=3 if quick else 4)
    t0 = time.perf_counter()
    ref_img, ref_g = reference(name, ref)
    log(f"  {name}: reference {ref.label()} in {time.perf_counter() - t0:.1f} s")
    col = 3 if quick else (1 if name == "torus-256" else 2)
    points, cache = [], {}
    for knob, spec in KNOBS.items():
        if knobs is not None and knob not in knobs:
            points += [p for p in (previous or {}).get("points", []) if p["knob"] == knob]
            continue
        field = spec[0]
        for v in spec[col]:
            st = dataclasses.replace(base, **(COMBOS[v] if field is None else {field: v}))
            grads = spec[4] and (st == base or not quick)  # --quick: the default's only
            if knob.startswith("soft"):
                st = dataclasses.replace(st, mode="soft")
            if knob == "tessellation":
                st = dataclasses.replace(st, shading="gouraud")
            have = cache.get(st)
            if have is None or (grads and "grad_err_shading" not in have):
                t0 = time.perf_counter()
                cache[st] = measure_render(name, st, ref_img, ref_g, repeats=7, grads=grads)
                r = cache[st]
                log(f"  {name} {knob}={v}: rmse {r['rmse']:.2e} fwd {r['ms_forward']:.1f} ms "
                    f"fwd+bwd {r.get('ms_forward_backward', float('nan')):.1f} ms, grad err "
                    f"{r.get('grad_err_shading', float('nan')):.2e} / "
                    f"{r.get('grad_err_geometry', float('nan')):.2e} "
                    f"({time.perf_counter() - t0:.1f} s)")
            points.append({"knob": knob, "value": v, **cache[st]})
    return {"reference": {"settings": dataclasses.asdict(ref), "label": ref.label(),
                          "grad_fd": ref_g.tolist(),
                          "grad_params": [p for p, _, _ in GRAD_PARAMS[name]]},
            "default": dataclasses.asdict(base), "points": points}


# --- fitting ---------------------------------------------------------------------------------

FIT_START = dl.Material(ambient=(0.05, 0.05, 0.05, 1.0), diffuse=(0.4, 0.4, 0.4, 1.0),
                        specular=(0.2, 0.2, 0.2, 1.0), shininess=10.0)
MATERIAL_TRUTH = np.array([0.2, 0.1, 0.05, 0.7, 0.3, 0.2, 0.5, 0.5, 0.5, 32.0])
LIGHT_TRUTH = np.array([2.0, -2.0, 3.0])
NOISE = 1.0 / 255  # camera-like noise of the "noisy" targets, before 8-bit rounding


def _fit_scene(size, material, angle=0.0, light=(2.0, -2.0, 3.0)):
    st = Settings(size=size, dtype="float64")
    sc = torus_scene(st, material=material, angle=angle)
    return _set_light(sc, "position", lambda a: jnp.asarray([*light, 1.0], a.dtype))


def make_target(size, kind="noisy", angle=0.0, seed=0):
    """The truth rendered at `size`: "exact" (float64) or "noisy" (Gaussian noise of 1/255,
    then rounded to 8 bits: an 8-bit camera image; the noise dithers the rounding so that
    more pixels do average it out, which rounding alone would not: a dark channel that is
    constant over a region is rounded the same way everywhere)."""
    img = np.asarray(dl.render(_fit_scene(size, TORUS_MATERIAL, angle)))
    if kind == "exact":
        return img
    rng = np.random.default_rng(seed + int(angle) + 1000 * size)
    noisy = img + rng.normal(0.0, NOISE, img.shape) * (img[..., 3:] > 0)
    return np.round(np.clip(noisy, 0.0, 1.0) * 255).astype(np.uint8)


def _param_error(values, truth):
    return float(np.max(np.abs(np.asarray(values) - truth) / np.abs(truth)))


def run_fit(size=64, solver="lm", rtol=1e-8, max_steps=100, views=1, start=None,
            learning_rate=1e-2, warm_start=False, free_light=False, kind="noisy",
            targets=None, repeats=3):
    """Fits of the torus material (and light position) from a clearly wrong start; the solve
    is repeated `repeats` times (the compiled program is reused) and the median time of the
    runs after the first kept (the first run's preparation compiles the rasteriser and light
    terms programs, which `prepare_time` counts; one run alone is kept as it is)."""
    import fitting

    angles = [0.0, 120.0, 240.0][:views]
    tg = targets if targets is not None else [make_target(size, kind, a) for a in angles]
    start = FIT_START if start is None else start
    light0 = (1.5, -2.5, 2.5) if free_light else (2.0, -2.0, 3.0)
    scene = _fit_scene(size, start, 0.0, light0)
    free = ["material.ambient", "material.diffuse", "material.specular", "material.shininess"]
    free += ["lights[0].position"] if free_light else []
    vs = [dataclasses.replace(scene, camera=_camera(a)) for a in angles] if views > 1 else None
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = fitting.fit(scene, tg if views > 1 else tg[0], free=free, solver=solver,
                          rtol=rtol, atol=rtol, max_steps=max_steps, views=vs,
                          warm_start=warm_start, learning_rate=learning_rate,
                          uncertainty=False, rms_tol=None)
        runs.append((res, time.perf_counter() - t0))
    res = runs[0][0]
    warm = runs[1:] or runs
    truth = np.concatenate([MATERIAL_TRUTH, LIGHT_TRUTH]) if free_light else MATERIAL_TRUTH
    x = np.array([p.value for p in res.parameters])
    hist = [_param_error(row, truth) for row in np.asarray(res.param_history)]
    return res, {"param_error": _param_error(x, truth), "steps": int(res.steps),
                 "result": res.result, "solve_s": statistics.median(r.solve_time for r, _ in warm),
                 "prepare_s": statistics.median(r.prepare_time for r, _ in warm),
                 "compile_s": float(res.compile_time), "history_errors": hist,
                 "wall_first_s": runs[0][1], "size": size, "solver": solver, "rtol": rtol,
                 "views": views, "targets": kind, "repeats": repeats,
                 "rms": float(res.rms)}


def fit_sweeps(quick=False, log=print) -> list:
    """Fitting knobs. Solver, tolerance and max steps on exact targets (how fast each reaches
    the truth); target resolution, coarse-to-fine and views on noisy 8-bit targets (how much
    data it takes to pin the parameters down)."""
    points = []

    def add(knob, value, info, **extra):
        points.append({"knob": knob, "value": value, **info, **extra})
        log(f"  fit {knob}={value}: error {info['param_error']:.2e} in {info['steps']} steps, "
            f"solve {info['solve_s']:.3f} s (+ prepare {info['prepare_s']:.3f} s, compile "
            f"{info['compile_s']:.1f} s) [{info['result']}, {info['targets']}]")
        return info

    size = 32 if quick else 64
    solvers = [("lm", {})] if quick else [
        ("lm", {}), ("gn", {}), ("dogleg", {}), ("bfgs", {}),
        ("adam", {"learning_rate": 3e-2}), ("adam", {"learning_rate": 1e-1}),
        ("lm", {"warm_start": True})]
    exact = [make_target(size, "exact")]
    for solver, kw in solvers:
        steps = 400 if solver == "adam" else 100
        _, info = run_fit(size, solver, max_steps=steps, kind="exact", targets=exact,
                          repeats=2 if quick else 4, **kw)
        label = solver + (f" lr={kw['learning_rate']:g}" if "learning_rate" in kw else "") + (
            " + warm start" if kw.get("warm_start") else "")
        add("solver", label, info, label=label)
        if solver == "lm" and not kw:
            lm = info
    # max steps: the iterates of the LM run (the same program, stopped earlier).
    per_step = lm["solve_s"] / max(lm["steps"], 1)
    for k in (1, 2, 3, 5, 8, 13):
        if k <= len(lm["history_errors"]):
            add("max_steps", k, {**lm, "param_error": lm["history_errors"][k - 1], "steps": k,
                                 "solve_s": per_step * k, "result": "from history"})
    if quick:
        return points
    for tol in (1e-2, 1e-4, 1e-6):
        add("tolerance", tol, run_fit(size, "lm", rtol=tol, kind="exact", targets=exact)[1])
    add("tolerance", 1e-8, lm)
    targets = {s: [make_target(s)] for s in (32, 64, 128, 256)}
    for s in (32, 64, 128, 256):
        add("resolution", s, run_fit(s, "lm", targets=targets[s])[1])
    # Coarse to fine: fit small, start the next resolution from its result (same programs).
    for sched in ((32, 256), (64, 256), (32, 64, 128, 256)):
        start, total, prep, comp, errs, steps = FIT_START, 0.0, 0.0, 0.0, [], []
        for s in sched:
            res, info = run_fit(s, "lm", start=start, targets=targets[s])
            start = res.scene.objects[0].material
            total += info["solve_s"]
            prep += info["prepare_s"]
            comp += info["compile_s"]
            errs.append(info["param_error"])
            steps.append(info["steps"])
        label = "->".join(map(str, sched))
        add("coarse_to_fine", label, {**info, "solve_s": total, "prepare_s": prep,
                                      "compile_s": comp, "steps": sum(steps)},
            stage_errors=errs, stage_steps=steps, label=label)
    for v in (1, 2, 3):
        add("views", v, run_fit(size, "lm", views=v, free_light=True)[1])
    return points


# --- the whole run, fronts, recommendations, plot ----------------------------------------------


def run_id(meta: dict):
    """The run a results file's `meta` describes: its commit and start time (UTC), e.g.
    "cd98508@1217T112005"; the commit alone in files written before runs had ids (two runs of
    one commit, on two machines, were then one run)."""
    return meta.get("run") or meta.get("git_commit")


def _tag_runs(results, run):
    """Give every render and fit point of `results` without a "run" the run id `run`."""
    for scene in (results.get("render") or {}).values():
        for p in scene.get("points", []):
            p.setdefault("run", run)
    for p in results.get("fit") or []:
        p.setdefault("run", run)


def run_sweeps(quick=False, log=print, *, scenes=None, knobs=None, fit=True,
               previous=None) -> dict:
    """Every sweep; returns the JSON-able results (also the notebook's data).

    `scenes`, `knobs`, `fit`: run only these parts; the rest is taken from `previous` (a
    former result, e.g. the JSON this script wrote) so a part can be re-measured alone.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    prev = previous or {}
    out = {"meta": {**machine_meta(), "quick": quick}, "render": {}, "fit": None}
    # every point names the run (commit and start time) that measured it: times of different
    # runs (other days, machines, loads) do not compare, and a partial re-run mixes them
    run = f"{out['meta'].get('git_commit')}@{time.strftime('%m%dT%H%M%S', time.gmtime())}"
    out["meta"]["run"] = run
    _tag_runs(prev, run_id(prev.get("meta", {})))
    for name in (["torus-256"] if quick else list(SCENES)):
        if scenes is not None and name not in scenes:
            out["render"][name] = prev["render"][name]
            continue
        out["render"][name] = render_sweeps(name, quick, log, knobs,
                                            prev.get("render", {}).get(name))
    out["fit"] = fit_sweeps(quick, log) if fit or not prev else prev["fit"]
    _tag_runs(out, run)
    out["recommended"] = recommend(out)
    out["meta"]["total_s"] = time.perf_counter() - t0
    out["meta"]["cpu_s"] = time.process_time() - c0
    if previous is not None:
        out["meta"]["parts_rerun"] = {"scenes": scenes, "knobs": knobs, "fit": fit}
        out["meta"]["earlier_runs"] = [*prev.get("meta", {}).get("earlier_runs", []),
                                       {k: v for k, v in prev.get("meta", {}).items()
                                        if k != "earlier_runs"}]
    return out


def pareto_front(points, x="ms_forward", y="rmse"):
    """The points no other point beats on both `x` and `y` (lower is better), sorted by x."""
    pts = sorted((p for p in points if p.get(x) is not None and p.get(y) is not None),
                 key=lambda p: (p[x], p[y]))
    front, best = [], float("inf")
    for p in pts:
        if p[y] < best:
            front.append(p)
            best = p[y]
    return front


BUDGETS = {  # image RMSE (of [0, 1] RGB), fitting parameter error (max relative)
    "preview": (4 / 255, 1e-2),
    "default": (1 / 255, 1e-3),
}
RENDER_KNOBS = ("resolution", "supersampling", "shading", "dtype", "tessellation")


def _cheapest(points, knob, err_key, budget, time_key):
    ok = [p for p in points if p["knob"] == knob and p.get(err_key, float("inf")) <= budget]
    return min(ok, key=lambda p: p[time_key]) if ok else None


def time_to_reach(p, err):
    """Solve seconds (from the iterates; the one rasterisation apart) until a fit's parameter
    error is <= `err`, or None."""
    h = p["history_errors"]
    k = next((i + 1 for i, e in enumerate(h) if e <= err), None)
    return None if k is None else p["solve_s"] * k / max(len(h), 1)


def isolated_errors(points, knob):
    """Per value of `knob`, its own share of the image error: `sqrt(rmse^2 - floor^2)`, the
    floor being the knob's best value's RMSE (what the other, fixed defaults cost)."""
    kp = [p for p in points if p["knob"] == knob]
    floor = min(p["rmse"] for p in kp)
    return [(p, float(np.sqrt(max(p["rmse"] ** 2 - floor ** 2, 0.0)))) for p in kp]


def recommend(results) -> dict:
    """Data-driven picks from the torus-256 sweeps (each knob swept alone, so its own share of
    the error is used, see `isolated_errors`):

    - rendering knobs: the cheapest value whose share is within the budget (`BUDGETS`:
      preview 4/255, default 1/255 RMSE); "exact": the most accurate value;
    - silhouette gradients (soft): the soft setting with the smallest geometry-gradient error;
    - fitting: the solver that reaches the parameter budget first (exact targets), and the
      cheapest target resolution / schedule within it (noisy 8-bit targets), else the best.
    """
    pts = results["render"]["torus-256"]["points"]
    fit = results["fit"] or []
    rec = {}
    for level in ("preview", "default", "exact"):
        row = {}
        for knob in RENDER_KNOBS:
            if not any(p["knob"] == knob for p in pts):
                continue
            iso = isolated_errors(pts, knob)
            if level == "exact":
                p, e = min(iso, key=lambda pe: (pe[1], pe[0]["ms_forward"]))
            else:
                ok = [pe for pe in iso if pe[1] <= BUDGETS[level][0]]
                p, e = min(ok, key=lambda pe: pe[0]["ms_forward"])
            row[knob] = {"value": p["value"], "own_rmse": e, "rmse": p["rmse"],
                         "ms_forward": p["ms_forward"]}
        soft = [p for p in pts if p["knob"].startswith("soft") and "grad_err_geometry" in p]
        if soft:
            p = min(soft, key=lambda p: (p["grad_err_geometry"], p["ms_forward_backward"]))
            st = p["settings"]
            row["silhouette gradients"] = {
                "value": f"soft sigma={st['sigma']:g} gamma={st['gamma']:g} "
                         f"K={st['candidates']} {st['dtype']}",
                "grad_err_geometry": p["grad_err_geometry"], "rmse": p["rmse"],
                "ms_forward_backward": p["ms_forward_backward"]}
        err = BUDGETS[level][1] if level != "exact" else 1e-8
        reach = [(time_to_reach(p, err), p) for p in fit if p["knob"] == "solver"]
        reach = [(t, p) for t, p in reach if t is not None]
        if reach:
            t, p = min(reach, key=lambda tp: tp[0])
            row["fit solver"] = {"value": p["value"], "error": err, "solve_s": t,
                                 "steps": p["steps"], "compile_s": p["compile_s"]}
        noisy = [p for p in fit if p["knob"] in ("resolution", "coarse_to_fine", "views")]
        if noisy:
            ok = [p for p in noisy if p["param_error"] <= err]
            p = (min(ok, key=lambda p: p["solve_s"] + p["prepare_s"]) if ok and level != "exact"
                 # errors equal to 4 digits tie (rounding, not accuracy): the faster wins
                 else min(noisy, key=lambda p: (float(f"{p['param_error']:.4g}"),
                                                p["solve_s"] + p["prepare_s"])))
            row["fit targets"] = {"knob": p["knob"], "value": p["value"],
                                  "param_error": p["param_error"], "within_budget": bool(ok),
                                  "seconds": p["solve_s"] + p["prepare_s"]}
        rec[level] = row
    return rec


def plot_pareto(results, path):
    """Pareto fronts: image error and gradient error against time per scene, and parameter
    error against solve time for the fits (matplotlib, Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = list(results["render"])
    fig, axes = plt.subplots(2, 2, figsize=(14, 10.5))
    axes = axes.ravel()
    markers = "osD^v<>px*h"
    for si, name in enumerate(scenes):
        pts = results["render"][name]["points"]
        knobs = list(dict.fromkeys(p["knob"] for p in pts))
        for ax, (x, y, title) in zip(axes[:3], (
                ("ms_forward", "rmse", "image RMSE"),
                ("ms_forward_backward", "grad_err_shading", "shading-gradient error"),
                ("ms_forward_backward", "grad_err_geometry", "silhouette-gradient error")),
                strict=True):
            for ki, knob in enumerate(knobs):
                kp = [p for p in pts if p["knob"] == knob and p.get(y) is not None]
                if kp:
                    ax.scatter([p[x] for p in kp], [max(p[y], 1e-16) for p in kp],
                               marker=markers[ki % len(markers)], s=28, alpha=0.75,
                               color=f"C{ki}", label=knob if si == 0 else None,
                               facecolors="none" if si else None)
            fr = pareto_front(pts, x, y)
            ax.plot([p[x] for p in fr], [max(p[y], 1e-16) for p in fr], "-",
                    drawstyle="steps-post", color="k" if si == 0 else "gray", lw=1,
                    label=f"front: {name}" + (" (filled)" if si == 0 else " (open)"))
            ax.set(xscale="log", yscale="log", xlabel=x.replace("_", " ") + " (ms)",
                   ylabel=title, title=f"rendering: {title} vs time")
    axes[0].axhline(1 / 255, color="r", ls=":", lw=0.8)
    axes[0].text(axes[0].get_xlim()[0], 1 / 255, " 1/255", color="r", va="bottom", fontsize=8)
    ax = axes[3]
    fit = results["fit"]
    for ki, p in enumerate([p for p in fit if p["knob"] == "solver"]):
        h = p["history_errors"]
        t = np.arange(1, len(h) + 1) * p["solve_s"] / max(len(h), 1)
        ax.plot(t, h, "-" if len(h) > 1 else "*", lw=1, ms=9, color=f"C{ki}",
                label=f"{p['value']} (exact targets)")
    others = [p for p in fit if p["knob"] in ("tolerance", "resolution", "coarse_to_fine",
                                              "views")]
    for ki, knob in enumerate(dict.fromkeys(p["knob"] for p in others)):
        kp = [p for p in others if p["knob"] == knob]
        ax.scatter([p["solve_s"] for p in kp], [p["param_error"] for p in kp],
                   marker=markers[(ki + 1) % len(markers)], color="k", s=30, alpha=0.7,
                   label=f"{knob} ({kp[0].get('targets', 'noisy')} targets)")
    ax.set(xscale="log", yscale="log",
           xlabel="solve time (s); compile and the one rasterisation apart",
           ylabel="max relative parameter error", title="fitting: parameter error vs time")
    for a in axes:
        a.grid(True, which="both", alpha=0.25)
        a.legend(fontsize=7, loc="best")
    m = results["meta"]
    fig.suptitle(f"accuracy vs time on {m['cpu_model']} ({m['cpu_count']} cores, "
                 f"{m['device']}); {m['gpu']}", fontsize=10)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown(results) -> str:
    lines = []
    for name, r in results["render"].items():
        lines += [f"\n**{name}** (reference: {r['reference']['label']})\n",
                  "| knob | value | RMSE | max err | fwd ms | fwd+bwd ms | grad err (shading) "
                  "| grad err (geometry) | compile s |",
                  "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
        for p in r["points"]:
            lines.append(f"| {p['knob']} | {p['value']} | {p['rmse']:.2e} | {p['max_err']:.2e} | "
                         f"{p['ms_forward']:.1f} | {p.get('ms_forward_backward', float('nan')):.1f}"
                         f" | {p.get('grad_err_shading', float('nan')):.2e} | "
                         f"{p.get('grad_err_geometry', float('nan')):.2e} | "
                         f"{p['compile_forward_s'] + p.get('compile_forward_backward_s', 0):.1f} |")
    lines += ["\n**fitting** (torus material k_a, k_d, k_s, shininess; + light position for "
              "views)\n",
              "| knob | value | targets | max rel. param error | steps | solve s (+ raster) | "
              "compile s | result |", "|---|---|---|---:|---:|---:|---:|---|"]
    for p in results["fit"]:
        lines.append(f"| {p['knob']} | {p['value']} | {p.get('targets', '')} | "
                     f"{p['param_error']:.2e} | {p['steps']} | {p['solve_s']:.3f} (+ "
                     f"{p['prepare_s']:.3f}) | {p['compile_s']:.1f} | {p['result']} |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="a small subset (< ~1 min)")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "accuracy_vs_time.json"))
    ap.add_argument("--plot", default=os.path.join(HERE, "results", "pareto.png"))
    ap.add_argument("--update", action="store_true",
                    help="re-measure only --scenes / --knobs / --fit, keep the rest of --out")
    ap.add_argument("--scenes", help="comma-separated scenes to (re)run")
    ap.add_argument("--knobs", help="comma-separated rendering knobs to (re)run")
    ap.add_argument("--no-fit", action="store_true", help="keep the fitting part of --out")
    args = ap.parse_args(argv)
    previous = None
    if args.update:
        with open(args.out) as f:
            previous = json.load(f)
    split = (lambda x: None if x is None else x.split(","))
    res = run_sweeps(args.quick, log=lambda s: print(s, file=sys.stderr, flush=True),
                     scenes=split(args.scenes), knobs=split(args.knobs), fit=not args.no_fit,
                     previous=previous)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(res, f, indent=1)
    plot_pareto(res, args.plot)
    print(markdown(res))
    print("\nrecommended:", json.dumps(res["recommended"], indent=1))
    print(f"wrote {os.path.relpath(args.out)} and {os.path.relpath(args.plot)} "
          f"in {res['meta']['total_s']:.0f} s (CPU {res['meta']['cpu_s']:.0f} s)")


if __name__ == "__main__":
    main()
