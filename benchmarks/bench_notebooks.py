"""Benchmark: how long each notebook takes top to bottom (issue 7: under a minute on 2 cores).

Each notebook in notebooks/ is executed in a fresh `python3` kernel (nbclient, as
tests/test_notebooks.py does) in a temporary copy, so the committed file is never touched; the
kernel gets no XLA or JAX settings from this process (the notebooks run as a user runs them, JAX
defaults, full XLA optimisation). Recorded per notebook: wall time from kernel start to the last
cell, and the load average before and after (the machine is shared: a run under load says
little). Run it on an otherwise idle machine.

    python benchmarks/bench_notebooks.py [NAME ...]

prints a table and writes benchmarks/results/notebooks.json.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import nbformat
from nbclient import NotebookClient

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))

from bench_effects import code_version, cpu_model  # noqa: E402

NOTEBOOK_DIR = ROOT / "notebooks"
LIMIT_S = 60.0


def run_notebook(name: str) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        for f in NOTEBOOK_DIR.glob("*.py"):
            shutil.copy(f, tmp)
        shutil.copy(NOTEBOOK_DIR / name, tmp)
        nb = nbformat.read(Path(tmp) / name, as_version=4)
        env_saved = {v: os.environ.pop(v, None)
                     for v in ("XLA_FLAGS", "JAX_ENABLE_X64", "DIFFLIGHT_BENCH_JSON")}
        os.environ["PYTHONPATH"] = os.pathsep.join(
            [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])
        os.environ["MPLBACKEND"] = "module://matplotlib_inline.backend_inline"
        load_before = os.getloadavg()[0]
        t0 = time.perf_counter()
        NotebookClient(nb, timeout=600, kernel_name="python3",
                       resources={"metadata": {"path": tmp}}).execute()
        wall = time.perf_counter() - t0
        for v, val in env_saved.items():
            if val is not None:
                os.environ[v] = val
    return {"notebook": name, "wall_s": round(wall, 2), "load_before": round(load_before, 2),
            "load_after": round(os.getloadavg()[0], 2), "under_limit": wall < LIMIT_S}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("names", nargs="*", help="notebook file names (default: all)")
    args = p.parse_args(argv)
    names = args.names or sorted(f.name for f in NOTEBOOK_DIR.glob("[0-9][0-9]_*.ipynb"))
    rows = [run_notebook(n) for n in names]
    print("| notebook | wall (s) | load before / after |\n|---|---|---|")
    for r in rows:
        print(f"| {r['notebook']} | {r['wall_s']:.1f} | {r['load_before']:.1f} / "
              f"{r['load_after']:.1f} |")
    out = {"cpu": cpu_model(), "cores": os.cpu_count(), "limit_s": LIMIT_S,
           "code": code_version(), "rows": rows}
    (HERE / "results" / "notebooks.json").write_text(json.dumps(out, indent=1) + "\n")
    return 0 if all(r["under_limit"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
