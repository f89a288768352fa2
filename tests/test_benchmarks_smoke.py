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
    run = res["meta"]["run"]
    assert run.startswith(f"{res['meta']['git_commit']}@") and avt.run_id(res["meta"]) == run
    assert all(p["run"] == run for p in r["points"] + res["fit"])
    assert png.stat().st_size > 10_000


def test_a_partial_rerun_of_the_same_commit_is_another_run(monkeypatch):
    """Points were tagged with the commit alone, so a re-run of one commit on another machine
    or load merged with the earlier run (the notebook keyed runs on the commit)."""
    sys.path.insert(0, BENCH)
    try:
        import accuracy_vs_time as avt
    finally:
        sys.path.remove(BENCH)
    monkeypatch.setattr(avt, "recommend", lambda results: {})
    old_meta = dict(avt.machine_meta(), quick=True)            # a file from before run ids
    prev = {"meta": old_meta, "render": {"torus-256": {"points": [{"knob": "k"}]}},
            "fit": [{"knob": "solver"}]}
    out = avt.run_sweeps(quick=True, log=lambda s: None, previous=prev, scenes=[], fit=False)
    first = avt.run_id(out["meta"])
    assert first != avt.run_id(old_meta) == old_meta["git_commit"]
    assert first.startswith(f"{old_meta['git_commit']}@")
    # the earlier points keep the commit they were measured at
    assert [p["run"] for p in out["render"]["torus-256"]["points"]] == [old_meta["git_commit"]]
    assert [m.get("run") for m in out["meta"]["earlier_runs"]] == [None]
    # a second re-run of the same commit a second later is a third run
    import time
    time.sleep(1.1)
    again = avt.run_sweeps(quick=True, log=lambda s: None, previous=out, scenes=[], fit=False)
    ids = {avt.run_id(m) for m in [*again["meta"]["earlier_runs"], again["meta"]]}
    assert len(ids) == 3
