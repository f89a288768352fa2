"""Benchmark: what each lighting effect costs, and what compiling only the used ones saves.

Each row is one lighting structure, compiled with only the effects it uses
(`difflight.shade_effects` / `difflight.scene_structure`) and, for some rows, the same scene
forced to the general program (every effect on: `ShadeEffects.general()`); their ratio is the
gain of specialisation. Two workloads, float32:

- `shade_points` on 1M eye-space points (forward);
- torus-256 (issue 3's reference scene: 2,304 triangles, 256 x 256, hard raster) shaded on its
  cached visibility with `shade_fragments`, Phong (per pixel) and Gouraud (per vertex): forward,
  and forward + backward (gradient of the summed image w.r.t. every material and light field).
  Visibility does not depend on lighting; `rasterize` is timed once apart.

Times: every program is compiled first (a first call; "compile" is its extra time), then all
are called once per round for `--repeats` rounds, interleaved, so every row sees the same
machine load (the machine is shared); medians (and minima) per program, load average recorded.

    python benchmarks/bench_effects.py [--points N] [--repeats R] [--quick]

prints a Markdown table and writes benchmarks/results/effects.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import difflight as dl

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from scenes import cast, torus_256  # noqa: E402


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:  # pragma: no cover
        pass
    return platform.processor() or "unknown CPU"


def code_version() -> dict:
    """The commit and a hash of difflight's and fitting's sources as measured (others may be
    editing the tree between commits)."""
    import hashlib
    import subprocess

    root = os.path.dirname(HERE)
    h = hashlib.sha256()
    for pkg in ("difflight", "fitting"):
        folder = os.path.join(root, pkg)
        for name in sorted(os.listdir(folder)) if os.path.isdir(folder) else []:
            if name.endswith(".py"):
                with open(os.path.join(folder, name), "rb") as f:
                    h.update(name.encode() + f.read())
    try:
        commit = subprocess.run(["git", "-C", root, "rev-parse", "--short", "HEAD"],
                                capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):  # pragma: no cover
        commit = ""
    return {"git_commit": commit, "sources_sha256": h.hexdigest()[:16]}


def machine_meta() -> dict:
    dev = jax.devices()[0]
    return {"jax": jax.__version__, "device": f"{dev.platform}: {dev.device_kind}",
            "cpu_model": cpu_model(), "cpu_count": os.cpu_count(),
            "python": platform.python_version(),
            "load_average": os.getloadavg() if hasattr(os, "getloadavg") else None,
            "gpu": "none lent to this task: CPU run only", **code_version()}


# --- the lighting structures ---------------------------------------------------------------


def lights_for(name: str, rng, centre=(0.0, 0.0, -3.0)):
    """The lights of a row, in the coordinates of `centre` (eye space for shade_points,
    world space for the torus, whose centre is the origin)."""
    c = np.asarray(centre)
    n = 1 if name.startswith("1 ") else 8
    k = 1.0 / n
    col = dict(diffuse=(0.9 * k, 0.9 * k, 0.9 * k, 1.0), ambient=(0.02, 0.02, 0.02, 1.0))
    spec = dict(specular=(0.8 * k, 0.8 * k, 0.8 * k, 1.0))
    att = dict(constant_attenuation=0.5, linear_attenuation=0.1, quadratic_attenuation=0.02)
    out = []
    for _ in range(n):
        d = rng.normal(size=3)
        d[2] = abs(d[2]) + 0.5  # towards the viewer's side
        d /= np.linalg.norm(d)
        where = c + 3.0 * d
        if "directional" in name:
            out.append(dl.Light.directional(d, **col, **({} if "no spec" in name else spec)))
        elif "spot" in name:
            out.append(dl.Light.spot(where, c - where + 0.2 * rng.normal(size=3),
                                     rng.uniform(35.0, 60.0), rng.uniform(2.0, 10.0),
                                     **col, **spec, **att))
        else:
            out.append(dl.Light.point(where, **col, **spec, **(att if "att" in name else {})))
    return out


ROWS = [
    # (row name, light set, light model switches, also time the general program)
    ("1 directional, no specular", "1 directional no spec", {}, True),
    ("8 directional, no specular", "8 directional no spec", {}, True),
    ("8 directional, specular", "8 directional", {}, False),
    ("8 point, specular", "8 point", {}, True),
    ("8 point, specular, local viewer", "8 point", {"local_viewer": True}, False),
    ("8 point, specular, Phong (R.E)", "8 point", {"specular": "phong"}, False),
    ("8 point, attenuated, specular", "8 point att", {}, False),
    ("8 spot, attenuated, specular", "8 spot", {}, True),
    ("8 spot, attenuated, specular, two-sided", "8 spot", {"two_side": True}, False),
]
QUICK_ROWS = {"1 directional, no specular", "8 directional, no specular",
              "8 spot, attenuated, specular"}


def material_for(light_set: str) -> dl.Material:
    spec = "no spec" not in light_set
    return dl.Material(ambient=(0.2, 0.15, 0.1, 1.0), diffuse=(0.6, 0.45, 0.3, 1.0),
                       specular=(0.5, 0.5, 0.5, 1.0) if spec else (0.0, 0.0, 0.0, 1.0),
                       shininess=32.0)


# --- programs and interleaved timing ----------------------------------------------------------


def _points(n_points, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.uniform(-1, 1, (n_points, 3)).astype(np.float32) + np.float32([0, 0, -3])
    nrm = rng.normal(size=(n_points, 3)).astype(np.float32)
    nrm[:, 2] = np.abs(nrm[:, 2])
    ff = rng.integers(0, 2, n_points).astype(bool)
    return jnp.asarray(p), jnp.asarray(nrm), jnp.asarray(ff)


def points_program(light_set, lm_kw, general, pts, seed=0):
    """A zero-argument call of `shade` on the points under the row's lights, and its effects."""
    p, nrm, ff = pts
    m = material_for(light_set)
    lights = lights_for(light_set, np.random.default_rng(seed))
    lm = dl.LightModel(**lm_kw)
    ff = ff if lm.two_side else None
    eff = dl.shade_effects(m, lights, lm)
    eff = eff.general() if general else eff
    fwd = jax.jit(lambda p, n, m, li: dl.shade(eff, p, n, m, li, lm, back_material=m,
                                               front_facing=ff))
    return (lambda: fwd(p, nrm, m, lights)), eff


def torus_programs(light_set, lm_kw, general, shading, frags, seed=0):
    """Zero-argument forward and forward + backward calls of `shade_fragments` on torus-256's
    cached fragments (the gradient of the summed RGB w.r.t. every material and light field)."""
    base = torus_256()
    lights = lights_for(light_set, np.random.default_rng(seed), centre=(0.0, 0.0, 0.0))
    obj = dataclasses.replace(base.objects[0], material=material_for(light_set),
                              shading=shading)
    scene = cast(dataclasses.replace(base, objects=(obj,), lights=tuple(lights),
                                      light_model=dl.LightModel(**lm_kw),
                                      light_space=("world",) * len(lights)), jnp.float32)
    st = dl.scene_structure(scene)
    effects = st.general().shading if general else st.shading
    fwd = jax.jit(lambda s, f: dl.shade_fragments(s, f, effects=effects))

    def loss(mat, lights, s, f):
        s = dataclasses.replace(s, objects=(dataclasses.replace(s.objects[0], material=mat),),
                                lights=lights)
        return jnp.sum(dl.shade_fragments(s, f, effects=effects)[..., :3])

    vg = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
    return ((lambda: fwd(scene, frags)),
            (lambda: vg(scene.objects[0].material, scene.lights, scene, frags)), effects[0])


def interleaved(calls: dict, repeats: int) -> dict:
    """Time every zero-argument call: one first (compiling) call each, then `repeats` rounds
    that call each once in turn, so all see the same machine load. Median and min per call."""
    first, times = {}, {k: [] for k in calls}
    for k, fn in calls.items():
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        first[k] = time.perf_counter() - t0
    for _ in range(repeats):
        for k, fn in calls.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            times[k].append(time.perf_counter() - t0)
    out = {}
    for k in calls:
        med = statistics.median(times[k])
        out[k] = {"ms": med * 1e3, "min_ms": min(times[k]) * 1e3,
                  "compile_s": max(first[k] - med, 0.0), "repeats": repeats}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--quick", action="store_true", help="3 rows, 100k points, 3 repeats")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "effects.json"))
    args = ap.parse_args(argv)
    if args.quick:
        args.points, args.repeats = min(args.points, 100_000), 3
    rows = [r for r in ROWS if not args.quick or r[0] in QUICK_ROWS]

    base = torus_256()
    frags = dl.rasterize(base)
    pts = _points(args.points)
    calls, info = {"rasterize torus-256": lambda: dl.rasterize(base)}, {}
    for name, light_set, lm_kw, with_general in rows:
        for general in (False, True) if with_general else (False,):
            key = (name, "general" if general else "specialised")
            calls[key + ("shade_points",)], eff = points_program(light_set, lm_kw, general, pts)
            for shading in ("phong", "gouraud"):
                f, b, e = torus_programs(light_set, lm_kw, general, shading, frags)
                calls[key + (f"torus_{shading}", "forward")] = f
                calls[key + (f"torus_{shading}", "forward+backward")] = b
            info[key] = {"effects": eff.describe(), "torus_effects": e.describe()}
    print(f"  timing {len(calls)} programs, {args.repeats} interleaved rounds ...",
          file=sys.stderr, flush=True)
    t = interleaved(calls, args.repeats)

    results = []
    for (name, prog), extra in info.items():
        res = {"row": name, "program": prog, **extra,
               "shade_points": t[(name, prog, "shade_points")]}
        res["shade_points"]["ns_per_point"] = res["shade_points"]["ms"] * 1e6 / args.points
        for shading in ("phong", "gouraud"):
            res[f"torus_{shading}"] = {k: t[(name, prog, f"torus_{shading}", k)]
                                       for k in ("forward", "forward+backward")}
        results.append(res)
    meta = {**machine_meta(), "dtype": "float32", "points": args.points,
            "repeats": args.repeats, "timing": "interleaved rounds, median (min kept too)",
            "torus_rasterize_ms": t["rasterize torus-256"]["ms"],
            "torus_rasterize_compile_s": t["rasterize torus-256"]["compile_s"]}
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump({"meta": meta, "results": results}, fh, indent=2)
    print(markdown(meta, results))
    print(f"wrote {os.path.relpath(args.out)}")
    return {"meta": meta, "results": results}


def markdown(meta, results) -> str:
    spec = {r["row"]: r for r in results if r["program"] == "specialised"}
    gen = {r["row"]: r for r in results if r["program"] == "general"}
    lines = [f"Effect costs, float32, {meta['cpu_model']} ({meta['cpu_count']} cores, "
             f"{meta['device']}; {meta['gpu']}); medians of {meta['repeats']} runs. "
             f"torus-256 shading on cached visibility (rasterize: "
             f"{meta['torus_rasterize_ms']:.1f} ms, once).", "",
             f"| lighting | shade_points {meta['points'] / 1e6:g}M pts, ms | torus-256 Phong "
             "fwd, ms | Phong fwd+bwd, ms | Gouraud fwd, ms | Gouraud fwd+bwd, ms | general "
             "program (pts / Phong fwd), x slower |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for name, r in spec.items():
        g = gen.get(name)
        ratio = ""
        if g is not None:
            ratio = (f"{g['shade_points']['ms'] / r['shade_points']['ms']:.2f} / "
                     f"{g['torus_phong']['forward']['ms'] / r['torus_phong']['forward']['ms']:.2f}")
        lines.append(
            f"| {name} | {r['shade_points']['ms']:.1f} | {r['torus_phong']['forward']['ms']:.2f}"
            f" | {r['torus_phong']['forward+backward']['ms']:.2f} | "
            f"{r['torus_gouraud']['forward']['ms']:.2f} | "
            f"{r['torus_gouraud']['forward+backward']['ms']:.2f} | {ratio} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
