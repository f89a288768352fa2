"""Smoke test of benchmarks/accuracy_vs_time.py --quick (the notebook's data source).

Runs the quick sweeps once (about a minute on 2 cores), checks the JSON structure the notebook
reads, that image errors shrink toward the reference settings, that the fit's iterates approach
the truth, and that the plot is written. Timings are not asserted (benchmarks, not timed tests).
"""

import json
import math
import os
import sys

import pytest

BENCH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks")


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    sys.path.insert(0, BENCH)
    try:
        import accuracy_vs_time as avt
    finally:
        sys.path.remove(BENCH)
    res = avt.run_sweeps(quick=True, log=lambda s: None)
    path = tmp_path_factory.mktemp("avt") / "pareto.png"
    avt.plot_pareto(res, str(path))
    return avt, res, path


@pytest.mark.slow
def test_quick_sweeps_structure_and_convergence(quick):
    avt, res, png = quick
    json.loads(json.dumps(res))  # JSON-able as written
    assert res["meta"]["quick"] and res["meta"]["cpu_model"] and "gpu" in res["meta"]
    r = res["render"]["torus-256"]
    assert r["reference"]["settings"]["dtype"] == "float64"
    assert len(r["reference"]["grad_fd"]) == len(r["reference"]["grad_params"])
    by = {(p["knob"], p["value"]): p for p in r["points"]}
    for p in r["points"]:
        for k in ("rmse", "max_err", "ms_forward", "compile_forward_s", "settings", "label"):
            assert k in p, k
        assert 0 <= p["rmse"] <= p["max_err"] <= 1 and p["ms_forward"] > 0
    # Errors decrease toward the reference settings (4x4 supersampled Phong).
    assert by[("supersampling", 2)]["rmse"] < by[("supersampling", 1)]["rmse"]
    assert by[("shading", "phong")]["rmse"] < by[("shading", "gouraud")]["rmse"]
    # The default has gradients: shading parameters close to the float64 finite differences,
    # the hard rasteriser's silhouette gradient (none) far from them.
    d = by[("supersampling", 1)]
    assert d["ms_forward_backward"] > 0 and d["grad_err_shading"] < 0.05
    assert d["grad_err_geometry"] > 0.5
    # Fitting: the iterates approach the truth; the max_steps points are that history.
    fit = {(p["knob"], p["value"]): p for p in res["fit"]}
    lm = fit[("solver", "lm")]
    assert lm["history_errors"][-1] < 0.2 * lm["history_errors"][0]
    assert math.isclose(lm["param_error"], lm["history_errors"][-1], rel_tol=1e-6)
    assert fit[("max_steps", 1)]["param_error"] > fit[("max_steps", 5)]["param_error"]
    assert lm["compile_s"] > 0 and lm["solve_s"] > 0
    # Pareto front: sorted by time, strictly improving error.
    front = avt.pareto_front(r["points"])
    assert all(a["ms_forward"] <= b["ms_forward"] and a["rmse"] > b["rmse"]
               for a, b in zip(front, front[1:], strict=False))
    assert set(res["recommended"]) == {"preview", "default", "exact"}
    # every point names the run that measured it (a partial re-run mixes runs)
    assert all(p["run"] == res["meta"]["git_commit"] for p in r["points"] + res["fit"])
    assert png.stat().st_size > 10_000
