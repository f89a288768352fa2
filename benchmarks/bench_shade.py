"""Benchmark: shade_points forward and forward+gradient, 1M points x 8 lights, float32.

Two scenes at the two ends of what the lighting equation costs:

- "8 spot (att, spec)": 8 attenuated spot lights with exponent, Blinn-Phong specular;
- "8 directional (no spec)": 8 directional lights, diffuse + ambient only;

each compiled with only the effects it uses (`shade_effects`), and, for comparison, with the
general program (every effect on, `general_effects`). Forward is `shade_points`; forward +
gradient is `jax.value_and_grad` of the summed RGBA w.r.t. every Material and Light field.

Times are medians over repeats after compilation; the first call's extra time is reported
apart as "compile". FLOPs per point per light are counted two ways:

- by hand, from the equation (`hand_flops`): each +, -, *, /, sqrt, max, comparison or select
  counts 1, each exp / log / cos counts 1; work that depends only on the light (x/w, k_d * l_d,
  the spot direction's normalisation) is not counted per point;
- by XLA (`compiled.cost_analysis()["flops"]`, transcendentals apart), which counts what the
  compiled program actually does (the safe-numerics guards included): the program with one
  light minus the program with none, per point (XLA counts a loop body once, and lights of
  equal effects are summed by a scan, so the 8-light program's count would be one light's).

Achieved GFLOP/s = hand FLOPs x points x lights / time (the rate of useful work).

    python benchmarks/bench_shade.py [--points N] [--repeats R]

prints a Markdown table and writes benchmarks/results/shade.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

import difflight as dl

HERE = os.path.dirname(os.path.abspath(__file__))

# --- FLOPs by hand ----------------------------------------------------------------------------
# Per point per light, from gl-lighting-equation.md, textbook operations:
OPS = {
    # V -> light: p/w - V (3 sub); |.|^2 (3 mul 2 add); sqrt; L = v / d (3 div)
    "L_positional": 3 + 5 + 1 + 3,
    # attenuation: d^2 (1 mul), k_l d + k_q d^2 (2 mul 2 add), 1/den (1 div), * (1 mul)
    "attenuation": 1 + 4 + 1 + 1,
    # spot: cos_a = -L.D (3 mul 2 add 1 neg); cone compare + select (2);
    # max(cos_a, 0)^e = exp(e log x) (max, log, mul, exp); * factor (1)
    "spot": 6 + 2 + 4 + 1,
    # n.L (3 mul 2 add), max(., 0) (1)
    "n_dot_l": 5 + 1,
    # + a_m a_i (3 add; the product is per light)
    "ambient": 3,
    # max(n.L, 0) * (k_d l_d) (3 mul), + (3 add)
    "diffuse": 3 + 3,
    # H = normalize(L + E): 3 add, |.|^2 5, sqrt 1, 3 div; n.H 5, max 1;
    # (n.H)^s = exp(s log x) 3; f_i select 1; * (k_s s_i) 3 mul, + 3 add
    "specular": 3 + 5 + 1 + 3 + 5 + 1 + 3 + 1 + 3 + 3,
    # att * spot * (terms): 3 mul
    "factor": 3,
    # accumulate the light into the colour: 3 add
    "accumulate": 3,
}
# Per point, once: normalise n (5 + 1 + 3), emission + global ambient (6 add), clamp (6),
# alpha (0).
PER_POINT = 9 + 6 + 6


def hand_flops(effects: dl.ShadeEffects) -> dict:
    per_light = []
    for le in effects.lights:
        if not le.contributes:
            per_light.append(0)
            continue
        f = OPS["n_dot_l"] + OPS["accumulate"]
        if le.kind != "directional":
            f += OPS["L_positional"]
        if le.attenuation:
            f += OPS["attenuation"]
        if le.spot:
            f += OPS["spot"]
        if le.attenuation or le.spot:
            f += OPS["factor"]
        f += sum(OPS[t] for t in ("ambient", "diffuse", "specular") if getattr(le, t))
        per_light.append(f)
    return {"per_point_per_light": float(np.mean(per_light)), "per_point": PER_POINT}


# --- scenes -----------------------------------------------------------------------------------


def make_scene(name: str, n_points: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    p = rng.uniform(-1, 1, (n_points, 3)).astype(np.float32) + np.float32([0, 0, -3])
    n = rng.normal(size=(n_points, 3)).astype(np.float32)
    n[:, 2] = np.abs(n[:, 2])
    lm = dl.LightModel()
    if name == "8 spot (att, spec)":
        m = dl.Material(diffuse=(0.5, 0.4, 0.3, 1.0), specular=(0.3, 0.3, 0.3, 1.0),
                        shininess=32.0)
        lights = []
        for _ in range(8):
            pos = rng.normal(size=3) * 2 + [0, 0, -1]
            lights.append(dl.Light.spot(pos, [0, 0, -3] - pos, rng.uniform(30, 60),
                                        rng.uniform(2, 10), diffuse=(0.2, 0.2, 0.2, 1.0),
                                        specular=(0.2, 0.2, 0.2, 1.0),
                                        ambient=(0.02, 0.02, 0.02, 1.0),
                                        linear_attenuation=0.1, quadratic_attenuation=0.02))
    elif name == "8 directional (no spec)":
        m = dl.Material(diffuse=(0.5, 0.4, 0.3, 1.0))
        lights = [dl.Light.directional(rng.normal(size=3) + [0, 0, 2],
                                       diffuse=(0.15, 0.15, 0.15, 1.0),
                                       ambient=(0.02, 0.02, 0.02, 1.0)) for _ in range(8)]
    else:
        raise ValueError(name)
    return jnp.asarray(p), jnp.asarray(n), m, lights, lm


# --- timing -----------------------------------------------------------------------------------


def timed(fn, *args, repeats: int):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    times, cpu = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    med = statistics.median(times)
    # CPU time of this process (all its threads): on a shared, loaded machine it is the
    # steadier measure of the work; wall time is what a user waits.
    return {"median_s": med, "min_s": min(times), "compile_s": max(first - med, 0.0),
            "cpu_median_s": statistics.median(cpu), "repeats": repeats}


def xla_cost(fn, *args) -> dict:
    try:
        ca = jax.jit(fn).lower(*args).compile().cost_analysis()
        if isinstance(ca, list):  # older JAX: one dict per computation
            ca = ca[0]
        return {"flops": float(ca.get("flops", float("nan"))),
                "transcendentals": float(ca.get("transcendentals", float("nan"))),
                "bytes_accessed": float(ca.get("bytes accessed", float("nan")))}
    except Exception as err:  # pragma: no cover - backend without cost analysis
        return {"error": f"{type(err).__name__}: {err}"}


def bench(name: str, general: bool, n_points: int, repeats: int) -> dict:
    p, n, m, lights, lm = make_scene(name, n_points)
    specialised = dl.shade_effects(m, lights, lm)
    eff = dl.general_effects(len(lights), lm) if general else specialised

    def forward(p, n, m, lights):
        return dl.shade(eff, p, n, m, lights, lm)

    def loss(m, lights, p, n):
        return jnp.sum(dl.shade(eff, p, n, m, lights, lm))

    fwd = jax.jit(forward)
    vg = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
    # Useful work is the scene's, whichever program computes it.
    hand = hand_flops(specialised)
    useful = (hand["per_point_per_light"] * len(lights) + hand["per_point"]) * n_points
    def programs(k):
        """forward and forward+grad with the first k lights, for XLA's cost analysis."""
        e = dl.general_effects(k, lm) if general else dl.shade_effects(m, lights[:k], lm)

        def f(p, n, m, li):
            return dl.shade(e, p, n, m, li, lm)

        def g(m, li, p, n):
            return jnp.sum(dl.shade(e, p, n, m, li, lm))
        return {"forward": (f, (p, n, m, lights[:k])),
                "forward+grad": (jax.value_and_grad(g, argnums=(0, 1)), (m, lights[:k], p, n))}

    # XLA's cost analysis counts a loop body once, and lights of equal effects are summed by a
    # scan: so count per light as cost(1 light) - cost(0 lights), per point.
    one, none = programs(1), programs(0)
    rows = {}
    for kind, fn, args in (("forward", fwd, (p, n, m, lights)),
                           ("forward+grad", vg, (m, lights, p, n))):
        t = timed(fn, *args, repeats=repeats if kind == "forward" else max(repeats // 2, 3))
        c1, c0 = xla_cost(*one[kind][0:1], *one[kind][1]), xla_cost(*none[kind][0:1],
                                                                    *none[kind][1])
        cost = {"one_light": c1, "no_light": c0}
        row = dict(t)
        row["xla"] = cost
        if "flops" in c1 and "flops" in c0:
            row["xla_flops_per_point_per_light"] = (c1["flops"] - c0["flops"]) / n_points
            row["xla_flops_per_point"] = c0["flops"] / n_points
        row["gflops_hand"] = useful / t["median_s"] / 1e9
        row["ns_per_point_per_light"] = t["median_s"] / (n_points * len(lights)) * 1e9
        rows[kind] = row
    out = fwd(p, n, m, lights)
    assert out.dtype == jnp.float32 and out.shape == (n_points, 4)
    # The public entry point runs the same program (checked once, not timed).
    np.testing.assert_allclose(dl.shade_points(p[:1000], n[:1000], m, lights, lm, effects=eff),
                               out[:1000], atol=1e-6)
    lit = float(jnp.mean((out[:, :3] > 0.01) & (out[:, :3] < 0.99)))
    return {"scene": name, "program": "general" if general else "specialised",
            "effects": eff.describe(), "points": n_points, "lights": len(lights),
            "fraction_lit_unclamped": lit, "hand_flops": hand, **rows}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--out", default=os.path.join(HERE, "results", "shade.json"))
    args = ap.parse_args(argv)

    results = []
    for name in ("8 spot (att, spec)", "8 directional (no spec)"):
        for general in (False, True):
            results.append(bench(name, general, args.points, args.repeats))

    dev = jax.devices()[0]
    meta = {"jax": jax.__version__, "device": f"{dev.platform}: {dev.device_kind}",
            "cpu_count": os.cpu_count(), "machine": platform.machine(),
            "python": platform.python_version(), "dtype": "float32",
            "load_average_at_end": os.getloadavg() if hasattr(os, "getloadavg") else None,
            "flop_rule": "hand: +,-,*,/,sqrt,max,compare,select,exp,log,cos each 1 flop; "
                         "per-light constants not counted per point. xla: cost_analysis()"}
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump({"meta": meta, "results": results}, fh, indent=2)

    print(f"\nshade_points, {args.points:,} points x 8 lights, float32, {meta['device']}, "
          f"{meta['cpu_count']} CPUs, jax {jax.__version__}\n")
    print("| scene | program | pass | median ms | CPU ms | compile s | ns / point / light | "
          "FLOPs / point / light (hand) | (XLA) | GFLOP/s (hand) |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for r in results:
        for kind in ("forward", "forward+grad"):
            row = r[kind]
            hand = r["hand_flops"]["per_point_per_light"]
            xla = row.get("xla_flops_per_point_per_light", float("nan"))
            print(f"| {r['scene']} | {r['program']} | {kind} | {row['median_s'] * 1e3:.1f} | "
                  f"{row['cpu_median_s'] * 1e3:.1f} | {row['compile_s']:.2f} | "
                  f"{row['ns_per_point_per_light']:.2f} | "
                  f"{hand:.0f} | {xla:.0f} | {row['gflops_hand']:.2f} |")
    print("\nHand FLOPs are the scene's forward equation (also for the general program and for "
          "forward+grad: useful work per second); XLA's count what the compiled program does, "
          "guards and the backward pass included.")
    print(f"wrote {os.path.relpath(args.out)}")


if __name__ == "__main__":
    main()
