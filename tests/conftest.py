"""The suite runs in float64 (tests of float32 behaviour build float32 inputs on purpose)."""

import os
import sys

import jax

jax.config.update("jax_enable_x64", True)

# tests/ holds shared helpers (helpers.py, mesa_reference.py) imported by the test modules.
sys.path.insert(0, os.path.dirname(__file__))
