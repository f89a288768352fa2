"""Time-to-accuracy of every solver on torus-256: parameter error against wall time.

The target is a render of torus-256 (R = 1, r = 0.4, 48 x 24 segments, eye (0, -3, 2.5), one
point light at (2, -2, 3), 256 x 256, Phong, hard) with a plastic material; every fit starts
from the same clearly wrong material and recovers the 10 material numbers (ambient, diffuse,
specular RGB, shininess). Error = the largest relative error of the 10.

For each solver: compile time (apart); the error after every step against the wall time of
that step (host clock read by the progress hook: the curves in the JSON); the solve time of
clean runs (no progress hook, which syncs the host every step; the fastest of `--repeats`
rounds, default 15, each running every solver in turn, in a new order each round: with 7
the fastest LM run of a round still varied by 1.5x between runs); and the
time to reach 1e-3 and 1e-4, estimated without the hook as the clean warm start plus the
clean loop time pro rata of the steps needed (all steps cost the same). Adam runs with three
learning rates and the best is compared with LM. Writes benchmarks/results/fit.json and
prints a Markdown table.

    python benchmarks/bench_fit.py [--dtype float64|float32] [--adam-steps N] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from scenes import cast  # noqa: E402
from scenes import torus_256 as _torus_256  # noqa: E402

import difflight as dl  # noqa: E402
import fitting  # noqa: E402

# shininess 45 is not on the warm start's grid (fitting._warmstart.SHININESS_GRID)
TRUTH = dl.Material(ambient=(0.2, 0.1, 0.05, 1.0), diffuse=(0.7, 0.3, 0.2, 1.0),
                    specular=(0.5, 0.5, 0.5, 1.0), shininess=45.0)
START = dl.Material(ambient=(0.5, 0.5, 0.5, 1.0), diffuse=(0.3, 0.5, 0.8, 1.0),
                    specular=(0.1, 0.2, 0.1, 1.0), shininess=8.0)
ADAM_RATES = (3e-2, 1e-1, 3e-1)   # bracketing the best rate (0.1 was the best of 0.01-0.1)


def torus_256(dtype=jnp.float64):
    """benchmarks/scenes.py's torus-256 in `dtype` (its material is replaced by every run)."""
    return _torus_256(dtype=dtype)


def with_material(scene, m):
    import equinox as eqx
    return eqx.tree_at(lambda s: s.objects[0].material, scene, cast(m, scene.background.dtype))


def truth_vector():
    return np.concatenate([np.asarray(TRUTH.ambient)[:3], np.asarray(TRUTH.diffuse)[:3],
                           np.asarray(TRUTH.specular)[:3], [float(TRUTH.shininess)]])


def errors(param_history):
    t = truth_vector()
    return np.max(np.abs(param_history - t) / np.abs(t), axis=1)


def time_to(err, elapsed, level):
    hit = np.flatnonzero(err <= level)
    if hit.size == 0:
        return None, None
    return float(elapsed[hit[0]]), int(hit[0] + 1)


def curve(label, scene, target, **kw):
    """One solver's run with the progress hook: its error against wall time per step."""
    times = []
    first = fitting.fit(scene, target, progress=lambda step, loss, e: times.append(e), **kw)
    elapsed = np.asarray(times)
    # the warm start runs before the first step: its time is in `first.warm_start_time`
    elapsed = elapsed + first.warm_start_time
    err = errors(first.param_history)
    t3, s3 = time_to(err, elapsed, 1e-3)
    t4, s4 = time_to(err, elapsed, 1e-4)
    return dict(label=label, solver=kw.get("solver", "lm"), warm_start=kw.get("warm_start"),
                learning_rate=kw.get("learning_rate"), compile_s=first.compile_time,
                steps=first.steps, result=first.result, final_error=float(err[-1]),
                solve_s_with_progress=first.solve_time, warm_start_s=first.warm_start_time,
                **{"time_to_1e-3_s": t3, "steps_to_1e-3": s3,
                   "time_to_1e-4_s": t4, "steps_to_1e-4": s4},
                curve=dict(elapsed_s=elapsed.tolist(), error=err.tolist(),
                           loss=np.asarray(first.history).tolist()))


def clean_times(configs, scene, target, rounds):
    """The fastest of `rounds` clean runs (no progress hook, which syncs the host every step)
    of every configuration, all of them in turn round by round, so the solvers compared see
    the same stretches of a shared machine's load, in a new (seeded) order every round: a
    short fit right after a long one (Adam's) was up to 1.5x slower than when repeated, and
    no solver should always be the one that follows."""
    best = [(np.inf, 0.0)] * len(configs)
    for k in range(rounds):
        for i in np.random.default_rng(k).permutation(len(configs)):
            kw = configs[i][1]
            r = fitting.fit(scene, target, **kw)
            if r.solve_time < best[i][0]:
                best[i] = (r.solve_time, r.warm_start_time)
    return best


def finish(row, solve_s, warm_s):
    """A clean estimate of the time to accuracy: the clean warm start, then the clean loop
    time pro rata of the steps (all steps cost the same)."""
    row["solve_s_clean"] = float(solve_s)
    loop = solve_s - warm_s
    for lvl in ("1e-3", "1e-4"):
        s = row[f"steps_to_{lvl}"]
        row[f"time_to_{lvl}_clean_s"] = (None if s is None else
                                         float(warm_s + loop * s / max(row["steps"], 1)))
    print(f"  {row['label']}: compile {row['compile_s']:.2f} s, {row['steps']} steps, "
          f"{row['result']}, error {row['final_error']:.2e}, solve {solve_s:.3f} s, "
          f"to 1e-3: {_seconds(row['time_to_1e-3_clean_s'])}, "
          f"to 1e-4: {_seconds(row['time_to_1e-4_clean_s'])}"
          + (f" ({row['steps_to_1e-4']} steps)" if row['steps_to_1e-4'] is not None else ""),
          flush=True)
    return row


ROBUST_CASES = ((5.0, 120.0), (3.0, 128.0), (100.0, 2.0), (60.0, 1.0), (20.0, 60.0))


def robustness(scene, target_scene):
    """Where the warm start helps: LM with and without it from far-off shininess starts
    (true, start), the colours from the same wrong start."""
    import equinox as eqx
    out = []
    print("  warm start robustness (true shininess, start shininess): max rel. error, steps, "
          "solve s", flush=True)
    for true_s, start_s in ROBUST_CASES:
        truth = eqx.tree_at(lambda m: m.shininess, TRUTH, jnp.asarray(true_s))
        start = eqx.tree_at(lambda m: m.shininess, START, jnp.asarray(start_s))
        tgt = np.asarray(dl.render(with_material(target_scene, truth)))
        t = np.concatenate([np.asarray(truth.ambient)[:3], np.asarray(truth.diffuse)[:3],
                            np.asarray(truth.specular)[:3], [true_s]])
        row = dict(true_shininess=true_s, start_shininess=start_s)
        for ws in (False, True):
            r = fitting.fit(with_material(scene, start), tgt, warm_start=ws, uncertainty=False,
                            rms_tol=None)
            err = float(np.max(np.abs(r.param_history[-1] - t) / np.abs(t)))
            row[f"warm_{ws}"] = dict(error=err, steps=r.steps, result=r.result,
                                     solve_s=r.solve_time)
        print(f"    ({true_s:g}, {start_s:g}): cold {row['warm_False']['error']:.1e} "
              f"{row['warm_False']['steps']} {row['warm_False']['solve_s']:.2f}; warm "
              f"{row['warm_True']['error']:.1e} {row['warm_True']['steps']} "
              f"{row['warm_True']['solve_s']:.2f}", flush=True)
        out.append(row)
    return out


def _seconds(x) -> str:
    return "not reached" if x is None else f"{x:.4f} s"


def _fmt(x, nd=3):
    if x is None:
        return "not reached"
    return f"{x:.{nd}f}" if isinstance(x, float) else str(x)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dtype", default="float64", choices=("float64", "float32"))
    ap.add_argument("--adam-steps", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=15,
                    help="rounds of clean runs of every solver (the fastest counts)")
    ap.add_argument("--quick", action="store_true", help="small image, few steps (smoke run)")
    ap.add_argument("--solvers", default="lm,gn,dogleg,bfgs,adam")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results",
                                                  "fit.json"))
    a = ap.parse_args(argv)
    dtype = jnp.float64 if a.dtype == "float64" else jnp.float32
    scene = torus_256(dtype)
    if a.quick:
        import dataclasses
        scene = dataclasses.replace(scene, width=64, height=64)
    target = np.asarray(dl.render(with_material(scene, TRUTH)))
    start = with_material(scene, START)
    print(f"torus-256 fit benchmark: {scene.width}x{scene.height}, {a.dtype}, "
          f"{jax.devices()[0].platform}, {os.cpu_count()} cores", flush=True)
    # Standard errors are computed after the loop (one Jacobian and QR): left out of the
    # solver comparison, measured on their own below.
    common = dict(rtol=1e-10, atol=1e-10, rms_tol=None, uncertainty=False)
    configs = []
    want = set(a.solvers.split(","))
    if "lm" in want:
        for ws in (False, "linear", True):
            configs.append((f"lm (warm start {ws})", dict(solver="lm", warm_start=ws,
                                                          max_steps=100, **common)))
    for name in ("gn", "dogleg"):
        if name in want:
            configs.append((name, dict(solver=name, warm_start=False, max_steps=100, **common)))
    if "bfgs" in want:
        configs.append(("bfgs", dict(solver="bfgs", warm_start=False, max_steps=1000, **common)))
    adam_steps = 200 if a.quick else a.adam_steps
    if "adam" in want:
        for lr in ADAM_RATES:
            configs.append((f"adam (lr {lr:g})", dict(solver="adam", learning_rate=lr,
                                                      warm_start=False, max_steps=adam_steps,
                                                      **common)))
    rows = [curve(label, start, target, **kw) for label, kw in configs]
    rows = [finish(row, *t) for row, t in zip(rows, clean_times(configs, start, target,
                                                                 a.repeats), strict=True)]
    unc = []
    for flag in (False, True, False, True):
        r = fitting.fit(start, target, solver="lm", warm_start=False, rtol=1e-10, atol=1e-10,
                        rms_tol=None, uncertainty=flag)
        unc.append((flag, r.solve_time))
    uncertainty_s = (min(t for f, t in unc if f) - min(t for f, t in unc if not f))
    print(f"  standard errors and undetermined combinations (Jacobian + QR after the loop): "
          f"{uncertainty_s:.3f} s", flush=True)
    robust = robustness(scene, target_scene=scene)
    if not rows or not any(r["solver"] == "lm" for r in rows) or not any(
            r["solver"] == "adam" for r in rows):
        print("(lm and adam are both needed for the targets; partial run)")
        return

    lms = [r for r in rows if r["solver"] == "lm"]
    lm = min(lms, key=lambda r: (r["time_to_1e-4_clean_s"] is None,
                                 r["time_to_1e-4_clean_s"] or 0.0))
    adams = [r for r in rows if r["solver"] == "adam"]
    reached = [r for r in adams if r["time_to_1e-3_clean_s"] is not None]
    best_adam = min(reached, key=lambda r: r["time_to_1e-3_clean_s"]) if reached else min(
        adams, key=lambda r: r["final_error"])
    lm_t3 = lm["time_to_1e-3_clean_s"]
    if best_adam["time_to_1e-3_clean_s"] is not None and lm_t3:
        ratio, ratio_kind = best_adam["time_to_1e-3_clean_s"] / lm_t3, "measured"
    else:
        total = best_adam["solve_s_clean"]
        ratio = total / lm_t3 if lm_t3 else None
        ratio_kind = "lower bound (Adam never reached 1e-3)"
    targets = {
        "lm_steps_to_1e-4": lm["steps_to_1e-4"], "lm_steps_target": 15,
        "lm_time_to_1e-4_s": lm["time_to_1e-4_clean_s"], "lm_time_target_s": 1.0,
        "lm_vs_best_adam_to_1e-3": ratio, "ratio_kind": ratio_kind, "ratio_target": 20.0,
        "best_adam": best_adam["label"], "lm_variant": lm["label"]}
    targets["met"] = bool(
        lm["steps_to_1e-4"] is not None and lm["steps_to_1e-4"] <= 15
        and lm["time_to_1e-4_clean_s"] is not None and lm["time_to_1e-4_clean_s"] < 1.0
        and ratio is not None and ratio >= 20.0)
    info = dict(uncertainty_s=uncertainty_s,
                scene=f"torus-256 ({scene.width}x{scene.height}, phong, hard)", dtype=a.dtype,
                platform=jax.devices()[0].platform, device=str(jax.devices()[0]),
                cpu_count=os.cpu_count(), python=platform.python_version(),
                jax=jax.__version__, load_average=os.getloadavg(),
                date=time.strftime("%Y-%m-%d %H:%M:%S"), truth=truth_vector().tolist(),
                start=[0.5, 0.5, 0.5, 0.3, 0.5, 0.8, 0.1, 0.2, 0.1, 8.0])
    os.makedirs(os.path.dirname(a.out), exist_ok=True)
    with open(a.out, "w") as f:
        json.dump(dict(info=info, targets=targets, runs=rows, warm_start_robustness=robust), f,
                  indent=1)

    print()
    print("| solver | compile (s) | steps | result | final error | solve (s) | "
          "to 1e-3 (s) | to 1e-4 (s) | steps to 1e-4 |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['label']} | {r['compile_s']:.2f} | {r['steps']} | {r['result']} | "
              f"{r['final_error']:.1e} | {r['solve_s_clean']:.3f} | "
              f"{_fmt(r['time_to_1e-3_clean_s'])} | {_fmt(r['time_to_1e-4_clean_s'])} | "
              f"{_fmt(r['steps_to_1e-4'])} |")
    print()
    print("| true shininess | start shininess | LM cold: error / steps / s | "
          "LM warm start: error / steps / s |")
    print("|---|---|---|---|")
    for row in robust:
        c, w = row["warm_False"], row["warm_True"]
        print(f"| {row['true_shininess']:g} | {row['start_shininess']:g} | "
              f"{c['error']:.1e} / {c['steps']} / {c['solve_s']:.2f} | "
              f"{w['error']:.1e} / {w['steps']} / {w['solve_s']:.2f} |")
    print(f"standard errors after the loop (Jacobian + QR): {uncertainty_s:.3f} s")
    print()
    print(f"{lm['label']} (the fastest LM to 1e-4): {lm['steps_to_1e-4']} steps and "
          f"{_fmt(lm['time_to_1e-4_clean_s'])} s to 1e-4 (targets <= 15 steps, < 1 s); "
          f"best Adam ({best_adam['label']}) / LM time to 1e-3: "
          f"{_fmt(ratio, 1)}x ({ratio_kind}; target >= 20x); all met: {targets['met']}")
    print(f"load average during the run: {os.getloadavg()}; results in {a.out}")


if __name__ == "__main__":
    main()
