"""XLA flags that make XLA:CPU compile difflight's programs faster (for short-lived processes).

`XLA_FLAGS` is read when JAX starts its backend (at the first computation, not at `import
jax`), so set it before computing anything:

    os.environ.setdefault("XLA_FLAGS", difflight.quick_compile_flags())

The command-line tools do this themselves unless `XLA_FLAGS` is already set; the notebooks and
the test suite do it too. Measured (2-core CPU): `fit-material --demo` 18.0 s -> 10.1 s of wall
time (its solve 0.17 -> 0.08 s); tests/test_raster.py + tests/test_render_shading.py 70 -> 35 s.
"""

from __future__ import annotations

__all__ = ["quick_compile_flags"]


def quick_compile_flags() -> str:
    """`XLA_FLAGS` for fast compiles on CPU:

    - `--xla_backend_optimization_level=0`: LLVM's optimisation level 0 (programs compile
      faster; they can run slower: worth it where each program runs only a few times);
    - `--xla_cpu_use_fusion_emitters=false`: XLA:CPU's classic loop emitters instead of its
      MLIR fusion emitters, which are slow to compile the gathers and scatters of the
      rasteriser and the shader (same results to float rounding).

    XLA aborts on a flag it does not know, so the second one is only given to jaxlib 0.7 and
    later (measured with 0.10).
    """
    from importlib.metadata import version

    flags = ["--xla_backend_optimization_level=0"]
    try:
        jaxlib = tuple(int(p) for p in version("jaxlib").split(".")[:2])
    except Exception:  # pragma: no cover - an unusual install: keep the safe flag only
        jaxlib = (0, 0)
    if jaxlib >= (0, 7):
        flags.append("--xla_cpu_use_fusion_emitters=false")
    return " ".join(flags)
