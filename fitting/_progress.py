"""What `fit-material` shows while it runs (stderr) and the table it prints at the end.

- `FitProgress`: a context manager and `progress(step, loss, elapsed)` callback for
  `fitting.fit`. On a terminal it is a live rich line (spinner, step / max steps, loss,
  elapsed); elsewhere (a log, a pipe) it prints a plain line at the first step, then at most
  one a second, and the last one, so logs show progress without flooding.
- `result_table(result)`: the parameter table (parameter, start, fitted, standard error,
  bound) as a rich `Table`; `print_result` prints it and the verdict, RMS and timings.
"""

from __future__ import annotations

import math
import sys
import threading
import time

from rich.console import Console
from rich.table import Table
from rich.text import Text

__all__ = ["FitProgress", "result_table", "print_result", "fmt_number"]


def fmt_number(x: float) -> str:
    """6 significant digits; inf / nan spelled out."""
    x = float(x)
    if math.isnan(x):
        return "nan"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return f"{x:.6g}"


class FitProgress:
    """Progress of a fit on stderr: `with FitProgress(max_steps) as p: fit(..., progress=p)`.

    `label` names the phase shown before the first step (compilation happens there).
    """

    def __init__(self, max_steps: int, *, console: Console | None = None,
                 label: str = "compiling", min_interval: float = 1.0):
        self.console = console or Console(stderr=True, highlight=False)
        self.max_steps = max_steps
        self.label = label
        self.min_interval = min_interval
        self.live = self.console.is_terminal
        self.step, self.loss, self.elapsed = 0, math.nan, 0.0
        self._last_print = -math.inf
        self._t0 = time.perf_counter()
        self._status = None
        self._lock = threading.Lock()
        self._printed = 0
        self._header = False
        self.calls = 0

    def _line(self) -> str:
        since = time.perf_counter() - self._t0
        if self.step == 0:
            # a log gets this line once, as the phase starts: no clock (it would read 0.0 s)
            return f"fit: {self.label} ..." + (f" {since:.1f} s" if self.live else "")
        line = (f"fit: step {self.step}/{self.max_steps}  loss {fmt_number(self.loss)}  "
                f"elapsed {self.elapsed:.2f} s")
        if not self.live and self._printed == 0:
            line += f"  (first step {since:.1f} s after the start: {self.label})"
        return line

    def __enter__(self) -> FitProgress:
        self._t0 = time.perf_counter()
        if self.live:                          # re-rendered at each refresh: the clock runs
            self._status = self.console.status(_Line(self), spinner="dots")
            self._status.start()
        return self

    def started(self) -> None:
        """`fit` calls this once its inputs are checked and the phase `label` names begins. A
        log gets the phase's line then, not at `__enter__`: a refused input (found while
        preparing) is then the only line on stderr, as the CLI promises."""
        if not self.live and not self._header:
            self._header = True
            self.console.print(self._line())

    def __call__(self, step, loss, elapsed) -> None:
        with self._lock:
            self.started()
            self.calls += 1
            self.step, self.loss, self.elapsed = int(step), float(loss), float(elapsed)
            if self._status is None and (
                    self.step == 1 or time.perf_counter() - self._last_print >= self.min_interval):
                self._last_print = time.perf_counter()
                self.console.print(self._line())
                self._printed = self.step

    def __exit__(self, *exc) -> None:
        if self._status is not None:
            self._status.stop()
        if self.step and (self._status is not None or self._printed != self.step):
            self.console.print(self._line())


class _Line:
    """The progress line as a rich renderable, recomputed each time it is drawn."""

    def __init__(self, progress: FitProgress):
        self.progress = progress

    def __rich__(self) -> Text:
        return Text(self.progress._line())


def result_table(result) -> Table:
    """The parameter table of a `FitResult`: parameter, start, fitted, standard error, bound."""
    t = Table(title=None, show_edge=False, header_style="bold", pad_edge=False)
    for name, justify in (("parameter", "left"), ("start", "right"), ("fitted", "right"),
                          ("std. error", "right"), ("bound", "left")):
        t.add_column(name, justify=justify, no_wrap=True)
    for r in result.parameters:
        err = "undetermined" if r.undetermined else fmt_number(r.stderr)
        bound = r.bound + (" (at bound)" if r.at_bound else "")
        t.add_row(r.name, fmt_number(r.start), fmt_number(r.value), err, bound)
    return t


def print_result(result, console: Console | None = None, extra: list[str] | None = None) -> None:
    """The table, then the solver's result, RMS residual, steps and times, and warnings."""
    c = console or Console(file=sys.stdout, highlight=False,
                           width=None if sys.stdout.isatty() else 120)
    c.print(result_table(result))
    msg = result.message if result.message.startswith(result.result) else \
        f"{result.result}: {result.message}"
    verdict = "" if result.success else " (did NOT converge)"
    style = "green" if result.success else "bold red"
    c.print(Text(f"result: {msg}{verdict}", style=style))
    c.print(f"solver: {result.solver}, {result.steps} steps; RMS residual "
            f"{fmt_number(result.rms)} over {result.n_residuals} residuals")
    c.print(f"time: prepare {result.prepare_time:.2f} s (rasterising, light terms, their "
            f"compilation), compile {result.compile_time:.2f} s, solve {result.solve_time:.2f} s")
    for w in result.warnings:
        c.print(Text(f"warning: {w}", style="yellow"))
    for line in extra or ():
        c.print(line)
