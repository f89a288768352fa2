"""Trace counters: how often each compiled entry point has been traced (compiled).

A compiled function calls `count_trace(name)` in its Python body, which runs only while JAX
traces it; tests and benchmarks read `trace_count(name)` to prove a change of numbers reuses the
program and a change of structure does not.
"""

from __future__ import annotations

from collections import Counter

__all__ = ["count_trace", "trace_count", "reset_trace_counts"]

_COUNTS: Counter[str] = Counter()


def count_trace(name: str) -> None:
    _COUNTS[name] += 1


def trace_count(name: str) -> int:
    """Number of times the compiled function `name` has been traced so far."""
    return _COUNTS[name]


def reset_trace_counts() -> None:
    _COUNTS.clear()
