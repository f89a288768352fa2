"""Running the installed console scripts (`difflight`, `fit-material`) in subprocesses.

Each run pays JAX's start-up (about 2 s), so independent runs go through `run_many`, which
runs them side by side.
"""

from __future__ import annotations

import concurrent.futures
import hashlib
import os
import shutil
import subprocess
import time
from dataclasses import dataclass

WORKERS = max(2, min(4, os.cpu_count() or 2))


def script(name: str) -> str:
    path = shutil.which(name)
    assert path is not None, (f"the console script {name!r} is not installed; run "
                              "`pip install -e .` in the repository first")
    return path


@dataclass
class Run:
    args: list[str]
    returncode: int
    stdout: str
    stderr: str
    seconds: float

    def __str__(self) -> str:
        return (f"$ {' '.join(self.args)}\n[exit {self.returncode}, {self.seconds:.1f} s]\n"
                f"--- stdout\n{self.stdout}\n--- stderr\n{self.stderr}")


def run(args: list[str], cwd=None, timeout: float = 300) -> Run:
    """Run `args` (args[0] a console script name) and capture everything."""
    cmd = [script(args[0]), *map(str, args[1:])]
    env = dict(os.environ)
    env.pop("JAX_ENABLE_X64", None)
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)
    return Run([args[0], *map(str, args[1:])], p.returncode, p.stdout, p.stderr,
               time.perf_counter() - t0)


def run_many(arg_lists: list[list[str]], cwd=None, timeout: float = 300) -> list[Run]:
    with concurrent.futures.ThreadPoolExecutor(WORKERS) as pool:
        return list(pool.map(lambda a: run(a, cwd=cwd, timeout=timeout), arg_lists))


def snapshot(folder) -> dict[str, str]:
    """Relative path -> sha1 of every file under `folder`."""
    out = {}
    for root, _, files in os.walk(folder):
        for f in files:
            p = os.path.join(root, f)
            with open(p, "rb") as fh:
                out[os.path.relpath(p, folder)] = hashlib.sha1(fh.read()).hexdigest()
    return out


def assert_bad_input(r: Run, *words: str) -> None:
    """Exit 2, exactly one line on stderr containing `words`, no traceback, no stdout."""
    assert r.returncode == 2, str(r)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, str(r)
    assert "Traceback" not in r.stderr and "Traceback" not in r.stdout, str(r)
    assert r.stdout.strip() == "", str(r)
    for w in words:
        assert w in lines[0], f"{w!r} not in the message\n{r}"


def assert_main_refuses(main, args: list[str], capsys, *words: str) -> None:
    """In-process `main(args)` exits 2 with one stderr line containing `words`, nothing on
    stdout."""
    try:
        code = main(args)
    except SystemExit as e:                     # argparse's usage errors
        code = e.code
    out, err = capsys.readouterr()
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and out == "", err
    for w in words:
        assert w in lines[0], f"{w!r} not in {lines[0]!r}"
