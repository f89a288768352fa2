"""Rendering benchmarks (issue 3): torus-256 and friends, float32, on this machine's CPU.

Measured (median wall time of repeated calls after a warm-up call that compiles):

- `fwd`: `difflight.render(scene)` (binning plan + visibility + interpolation + shading).
- `fwd_bwd_material_light`: value and gradient of `sum(render * W)` w.r.t. the material and
  the light, through the whole render (`jax.value_and_grad`, outside `jit`).
- `reshade_fwd`: `shade_fragments(scene, fragments)` on cached visibility.
- `reshade_fwd_bwd`: `jax.jit(jax.value_and_grad(loss))(material, light, fragments)`, the hot
  path of material fitting (fragments cached, passed in).
- `fwd_bwd_jit`: the same value and gradient as `fwd_bwd_material_light` under `jax.jit`, the
  scene's binning plan and slots taken outside it (`difflight.plan_for_jit`, headroom 1.25).
- `fwd_bwd_vertices`: value and gradient w.r.t. the mesh vertices (`jax.value_and_grad`).
- `terms_fwd`, `terms_fwd_bwd`: the same re-shade with the light terms cached too
  (`shade_terms(scene, fragments, lighting_terms(...))`; value and gradient w.r.t. the
  material under `jax.jit`): what a fit of materials alone runs (`fitting`'s terms path; its
  residual gathers only the covered pixels and is cheaper still).
- `peak_rss_mib`: peak resident memory (VmHWM of /proc/self/status; `ru_maxrss` would include
  the parent's memory, which Linux carries across fork + exec) of a fresh process that runs
  the configuration, beside the same for a process that only imports jax and difflight and
  runs one tiny op (`baseline_rss_mib`).

Configurations: hard / soft x Gouraud / Phong at 256 x 256; Phong at 512 x 512; the 102,400
face torus at 512 x 512; and a sweep of the torus' tessellation at fixed 256 x 256 pixels
(cost against faces). Soft mode uses sigma = 1 pixel^2, gamma = 1e-4, K = 8 candidates.

Run: `python benchmarks/bench_render.py [--quick]`; writes benchmarks/results/render.json and
prints a Markdown table (`--only TEXT` re-runs the matching rows into an existing file).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from scenes import torus_faces  # noqa: E402

import difflight as dl  # noqa: E402

SOFT = dict(sigma=1.0, gamma=1e-4, candidates=8)


def timeit(f, *args, repeats=10):
    jax.block_until_ready(f(*args))
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t)
    return 1e3 * statistics.median(ts), 1e3 * min(ts)


def make(cfg):
    kw = dict(shading=cfg["shading"], mode=cfg["mode"], tile=cfg.get("tile", 8))
    if cfg["mode"] == "soft":
        kw.update(SOFT)
        kw["candidates"] = cfg.get("K", 8)
    return torus_faces(cfg.get("n_major", 48), cfg.get("n_minor", 24), cfg.get("size", 256),
                       **kw)


def run_config(cfg, parts):
    scene = make(cfg)
    W = jnp.asarray(np.random.default_rng(0).uniform(0.5, 1.5, (scene.height, scene.width, 4)),
                    jnp.float32)
    mat, light = scene.objects[0].material, scene.lights[0]

    def with_params(s, m, li):
        s = eqx.tree_at(lambda s: s.objects[0].material, s, m)
        return eqx.tree_at(lambda s: s.lights[0], s, li)

    out = {}
    frags = dl.rasterize(scene)
    out["filled_slots"] = int(np.count_nonzero(np.asarray(frags.face) >= 0))
    out["faces"] = int(scene.objects[0].mesh.faces.shape[0])
    if "fwd" in parts:
        out["fwd"] = timeit(dl.render, scene)
    if "fwd_bwd_material_light" in parts:
        def loss(m, li):
            return jnp.sum(dl.render(with_params(scene, m, li)) * W)
        out["fwd_bwd_material_light"] = timeit(jax.value_and_grad(loss, argnums=(0, 1)),
                                               mat, light)
    if "fwd_bwd_jit" in parts:
        planned = dl.plan_for_jit(scene)

        def jloss(m, li):
            return jnp.sum(dl.render(with_params(planned, m, li)) * W)
        out["fwd_bwd_jit"] = timeit(jax.jit(jax.value_and_grad(jloss, argnums=(0, 1))),
                                    mat, light)
    if "reshade_fwd" in parts:
        out["reshade_fwd"] = timeit(dl.shade_fragments, scene, frags)
    if "reshade_fwd_bwd" in parts:
        def rloss(m, li, fr):
            return jnp.sum(dl.shade_fragments(with_params(scene, m, li), fr) * W)
        out["reshade_fwd_bwd"] = timeit(jax.jit(jax.value_and_grad(rloss, argnums=(0, 1))),
                                        mat, light, frags)
    if "terms_fwd" in parts or "terms_fwd_bwd" in parts:
        eff = dl.scene_effects(scene, free=[f"material.{f}" for f in
                                            ("ambient", "diffuse", "specular", "shininess")])
        terms = dl.lighting_terms(scene, frags, effects=eff)

        def tloss(m, fr, te):
            s = eqx.tree_at(lambda s: s.objects[0].material, scene, m)
            return jnp.sum(dl.shade_terms(s, fr, te, effects=eff) * W)
        out["terms_fwd"] = timeit(lambda: dl.shade_terms(scene, frags, terms, effects=eff))
        out["terms_fwd_bwd"] = timeit(jax.jit(jax.value_and_grad(tloss)), mat, frags, terms)
    if "fwd_bwd_vertices" in parts:
        v0 = scene.objects[0].mesh.vertices

        def vloss(v):
            return jnp.sum(dl.render(eqx.tree_at(lambda s: s.objects[0].mesh.vertices,
                                                 scene, v)) * W)
        out["fwd_bwd_vertices"] = timeit(jax.value_and_grad(vloss), v0, repeats=5)
    return out


ALL = ("fwd", "fwd_bwd_material_light", "reshade_fwd", "reshade_fwd_bwd", "fwd_bwd_vertices",
       "terms_fwd", "terms_fwd_bwd", "fwd_bwd_jit")
TERMS = ("terms_fwd", "terms_fwd_bwd")


def configs(quick: bool):
    out = []
    for mode in ("hard", "soft"):
        for shading in ("gouraud", "phong"):
            out.append(dict(name=f"torus-256 {mode} {shading}", mode=mode, shading=shading,
                            parts=ALL))
    out[-1]["memory"] = True           # soft phong 256
    out.append(dict(name="torus-256 soft phong K=4", mode="soft", shading="phong", K=4,
                    parts=ALL[:4] + TERMS + ("fwd_bwd_jit",)))
    for mode in ("hard", "soft"):
        out.append(dict(name=f"torus-512 {mode} phong", mode=mode, shading="phong", size=512,
                        parts=ALL[:4] + TERMS, memory=mode == "soft"))
        out.append(dict(name=f"torus-100k-512 {mode} phong", mode=mode, shading="phong",
                        size=512, n_major=320, n_minor=160, memory=True,
                        parts=("fwd", "reshade_fwd", "reshade_fwd_bwd") + TERMS))
    if not quick:
        for nm, nn in ((24, 12), (96, 48), (320, 160)):
            for mode in ("hard", "soft"):
                out.append(dict(name=f"faces-sweep {2 * nm * nn} {mode}", mode=mode,
                                shading="gouraud", n_major=nm, n_minor=nn, parts=("fwd",)))
    return out


def vm_hwm_kib() -> int:
    """Peak resident set of this process (kiB), from /proc/self/status."""
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    raise RuntimeError("no VmHWM in /proc/self/status")


def peak_memory(cfg) -> float:
    """Peak RSS (MiB) of a fresh process running `cfg` (its parts)."""
    code = ("import json, sys; import bench_render as b; cfg = json.loads(sys.argv[1]);"
            " b.run_config(cfg, cfg['parts']); print(b.vm_hwm_kib())")
    res = subprocess.run([sys.executable, "-c", code, json.dumps(cfg)], cwd=HERE,
                         capture_output=True, text=True, check=True)
    return int(res.stdout.strip().splitlines()[-1]) / 1024.0


def baseline_memory() -> float:
    code = ("import jax.numpy as jnp; import bench_render as b; jnp.ones(3).block_until_ready();"
            " print(b.vm_hwm_kib())")
    res = subprocess.run([sys.executable, "-c", code], cwd=HERE, capture_output=True,
                         text=True, check=True)
    return int(res.stdout.strip().splitlines()[-1]) / 1024.0


def memory_only():
    path = os.path.join(HERE, "results", "render.json")
    with open(path) as fh:
        result = json.load(fh)
    by_name = {c["name"]: c for c in configs(True)}
    for r in result["rows"]:
        cfg = by_name.get(r["name"])
        if cfg is not None and cfg.get("memory"):
            r["peak_rss_mib"] = peak_memory(cfg)
            print(r["name"], r["peak_rss_mib"], flush=True)
    result["baseline_rss_mib"] = baseline_memory()
    with open(path, "w") as fh:
        json.dump(result, fh, indent=2)
    print(table(result["rows"]))
    print(f"\nbaseline RSS: {result['baseline_rss_mib']:.0f} MiB")


def only(text: str):
    """Re-measure the configurations whose name contains `text` (a row that runs at an
    unlucky moment of a shared machine's load) and merge them into render.json."""
    path = os.path.join(HERE, "results", "render.json")
    with open(path) as fh:
        result = json.load(fh)
    chosen = [c for c in configs(False) if text in c["name"]]
    if not chosen:
        raise SystemExit(f"no configuration name contains {text!r}")
    for cfg in chosen:
        r = run_config(cfg, cfg["parts"])
        r["name"] = cfg["name"]
        for old in result["rows"]:
            if old["name"] == cfg["name"]:
                if "peak_rss_mib" in old:
                    r["peak_rss_mib"] = old["peak_rss_mib"]
                old.clear()
                old.update(r)
        print(cfg["name"], {k: v for k, v in r.items() if k != "name"}, flush=True)
    result.setdefault("rerun", []).append(dict(only=text, load_average=os.getloadavg()))
    with open(path, "w") as fh:
        json.dump(result, fh, indent=2)
    print(table(result["rows"]))


def _fmt(v):
    return "" if v is None else f"{v[0]:.1f}"


def table(rows):
    cols = list(ALL)
    head = "| config | faces | filled slots | " + " | ".join(c + " (ms)" for c in cols) \
        + " | peak RSS (MiB) |"
    lines = [head, "|" + "---|" * (len(cols) + 4)]
    for r in rows:
        mem = f"{r['peak_rss_mib']:.0f}" if "peak_rss_mib" in r else ""
        lines.append(f"| {r['name']} | {r['faces']} | {r['filled_slots']} | "
                     + " | ".join(_fmt(r.get(c)) for c in cols) + f" | {mem} |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="skip the faces sweep")
    ap.add_argument("--no-memory", action="store_true", help="skip the subprocess memory runs")
    ap.add_argument("--memory-only", action="store_true",
                    help="only the peak-memory runs (merged into an existing render.json)")
    ap.add_argument("--only", metavar="TEXT",
                    help="re-run only the configurations whose name contains TEXT and merge "
                         "their rows into an existing render.json (peak memory kept)")
    args = ap.parse_args()
    if args.memory_only:
        return memory_only()
    if args.only:
        return only(args.only)
    rows = []
    for cfg in configs(args.quick):
        t0 = time.perf_counter()
        r = run_config(cfg, cfg["parts"])
        r["name"] = cfg["name"]
        if not args.no_memory and cfg.get("memory"):
            r["peak_rss_mib"] = peak_memory(cfg)
        r["wall_s"] = time.perf_counter() - t0
        rows.append(r)
        print(cfg["name"], {k: v for k, v in r.items() if k != "name"}, flush=True)
    result = dict(rows=rows, baseline_rss_mib=None if args.no_memory else baseline_memory(),
                  machine=dict(cpu=platform.processor() or platform.machine(),
                               cores=os.cpu_count(), load_average=os.getloadavg(),
                               jax=jax.__version__, device=jax.devices()[0].device_kind),
                  note="times are (median, min) ms of repeated calls, float32")
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    with open(os.path.join(HERE, "results", "render.json"), "w") as fh:
        json.dump(result, fh, indent=2)
    print()
    print(table(rows))
    base = result.get("baseline_rss_mib")
    print("\nbaseline RSS (import jax + difflight): "
          + (f"{base:.0f} MiB" if base is not None else "not measured (--no-memory)")
          + f"; load average {os.getloadavg()}")


if __name__ == "__main__":
    main()
