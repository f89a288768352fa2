"""XLA:CPU layout measurements behind the rasteriser's data layout (issue 3).

Three questions, each timed as median wall time of a compiled function (float32):

1. Per-face table gathered per fragment: 13 separate (F,) arrays gathered one by one, or one
   packed (F, 13) table gathered once (rows) and sliced.
2. The candidate scan's face table: separate columns or a packed table (the PACKED_TABLE
   switch of `difflight._candidates`), on torus-256 soft and hard.
3. A Blinn-Phong-like kernel on n points: packed (n, 3) vectors ("AoS", what
   `difflight.shade` takes) or three separate (n,) arrays per vector ("SoA").

Run: `python benchmarks/bench_layout.py` (writes benchmarks/results/layout.json).
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(__file__))


def timeit(f, *a, n=15):
    jax.block_until_ready(f(*a))
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        jax.block_until_ready(f(*a))
        ts.append(time.perf_counter() - t)
    return statistics.median(ts) * 1e3


def gathers(F=2304, N=262144):
    idx = jax.random.randint(jax.random.PRNGKey(0), (N,), 0, F)
    cols = tuple(jax.random.normal(jax.random.PRNGKey(i), (F,)) for i in range(13))
    packed = jnp.stack(cols, -1)
    sep = jax.jit(lambda cols, idx: sum(c[idx] * (i + 1) for i, c in enumerate(cols)))
    pack = jax.jit(lambda p, idx: sum(p[idx][:, i] * (i + 1) for i in range(13)))
    return {"separate_ms": timeit(sep, cols, idx), "packed_ms": timeit(pack, packed, idx)}


def scan_table():
    from scenes import torus_256

    import difflight as dl
    from difflight import _candidates
    from difflight._raster import geometry, raster_plan, visibility
    out = {}
    for mode in ("hard", "soft"):
        geo = geometry(torus_256(mode=mode, sigma=1.0, gamma=1e-4))
        plan = raster_plan(geo)
        res = {}
        for packed in (False, True):
            _candidates.PACKED_TABLE = packed
            dl.reset_trace_counts()
            visibility.__wrapped__ if hasattr(visibility, "__wrapped__") else None
            # a fresh structure key per layout: tile size differs by nothing, so retrace by
            # clearing equinox's cache through a new function object
            import equinox as eqx
            f = eqx.filter_jit(visibility.__wrapped__ if hasattr(visibility, "__wrapped__")
                               else visibility)
            res["packed_ms" if packed else "separate_ms"] = timeit(f, geo, plan)
        _candidates.PACKED_TABLE = False
        out[mode] = res
    return out


def _norm_aos(v):
    return v / jnp.sqrt(jnp.sum(v * v, axis=-1, keepdims=True) + 1e-30)


def blinn_aos(P, N, L, s):
    n = _norm_aos(N)
    lv = _norm_aos(L - P)
    h = _norm_aos(lv + jnp.asarray([0.0, 0.0, 1.0]))
    d = jnp.maximum(jnp.sum(n * lv, -1), 0.0)
    sp = jnp.where(d > 0, jnp.exp(s * jnp.log(jnp.maximum(jnp.sum(n * h, -1), 1e-30))), 0.0)
    return d[:, None] * jnp.asarray([0.8, 0.6, 0.4]) + sp[:, None]


def _norm_soa(x, y, z):
    r = 1.0 / jnp.sqrt(x * x + y * y + z * z + 1e-30)
    return x * r, y * r, z * r


def blinn_soa(P, N, L, s):
    nx, ny, nz = _norm_soa(*N)
    lx, ly, lz = _norm_soa(L[0] - P[0], L[1] - P[1], L[2] - P[2])
    hx, hy, hz = _norm_soa(lx, ly, lz + 1.0)
    d = jnp.maximum(nx * lx + ny * ly + nz * lz, 0.0)
    sp = jnp.where(d > 0, jnp.exp(s * jnp.log(jnp.maximum(nx * hx + ny * hy + nz * hz, 1e-30))),
                   0.0)
    return d * 0.8 + sp, d * 0.6 + sp, d * 0.4 + sp


def lighting(n=262144):
    k = jax.random.split(jax.random.PRNGKey(0), 2)
    P = jax.random.normal(k[0], (n, 3))
    N = jax.random.normal(k[1], (n, 3))
    L = jnp.asarray([2.0, -2.0, 3.0])
    aos = timeit(jax.jit(blinn_aos), P, N, L, 32.0)
    soa = timeit(jax.jit(blinn_soa), tuple(P.T), tuple(N.T), L, 32.0)
    return {"n": n, "aos_ms": aos, "soa_ms": soa}


def main():
    res = {"gather_13_columns_262k": gathers(), "candidate_scan_torus256": scan_table(),
           "blinn_phong_262k": lighting(), "device": jax.devices()[0].device_kind,
           "load_average": os.getloadavg()}
    os.makedirs(os.path.join(os.path.dirname(__file__), "results"), exist_ok=True)
    with open(os.path.join(os.path.dirname(__file__), "results", "layout.json"), "w") as fh:
        json.dump(res, fh, indent=2)
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
