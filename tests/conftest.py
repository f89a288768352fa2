"""The suite runs in float64 (tests of float32 behaviour build float32 inputs on purpose)."""

import os
import sys

# The suite is dominated by XLA compile time, not run time: compile with fewer optimisation
# passes and XLA:CPU's classic emitters (difflight/_xla.py; measured there). Set before the
# first computation; inherited by the command-line tests' subprocesses.
from difflight._xla import quick_compile_flags  # noqa: E402

os.environ.setdefault("XLA_FLAGS", quick_compile_flags())
# OpenCV (the test extra's EXR backend for imageio) reads and writes EXR only when asked to.
os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

# tests/ holds shared helpers (helpers.py, mesa_reference.py) imported by the test modules.
sys.path.insert(0, os.path.dirname(__file__))
