"""fit_batch: independent fits vmapped in one program, and sharded over local devices."""

import os
import subprocess
import sys
import textwrap

import equinox as eqx
import numpy as np
import pytest
from fit_scenes import (
    MATTE,
    METAL,
    PLASTIC,
    WRONG,
    material_rel_error,
    points_backend,
    sphere_scene,
)

import difflight as dl
import fitting

MATERIALS = [PLASTIC, METAL, dl.Material(ambient=(0.2, 0.15, 0.1, 1),
                                         diffuse=(0.4, 0.5, 0.6, 1),
                                         specular=(0.3, 0.2, 0.4, 1), shininess=8.0)]


def test_batch_of_materials_from_images():
    tgts = np.stack([np.asarray(dl.render(sphere_scene(m))) for m in MATERIALS])
    res = fitting.fit_batch(sphere_scene(WRONG), tgts, warm_start=False)
    assert len(res) == 3 and res.success.all(), res.summary()
    for r, m in zip(res, MATERIALS, strict=True):
        assert np.max(material_rel_error(r, m)) < 1e-3, r.summary()
    # the same batch structure again: no new compile
    n = dl.trace_count("fit_batch")
    again = fitting.fit_batch(sphere_scene(WRONG), tgts[::-1], warm_start=False)
    assert dl.trace_count("fit_batch") == n and again.compile_time == 0.0
    assert np.max(material_rel_error(again[0], MATERIALS[2])) < 1e-3
    # progress: each item's steps once (an item that had stopped was reported again on
    # every step of the others)
    calls = []
    res = fitting.fit_batch(sphere_scene(WRONG), tgts, warm_start=False,
                            progress=lambda s, loss, t: calls.append(int(s)))
    assert len(calls) == sum(r.steps for r in res)
    assert sorted(calls) == sorted(k for r in res for k in range(1, r.steps + 1))


@pytest.mark.slow
def test_batch_matches_single_fits_and_reports_per_item():
    be = points_backend()
    tgts = [np.asarray(be.render(sphere_scene(m))) for m in (PLASTIC, MATTE)]
    starts = [sphere_scene(WRONG), sphere_scene(PLASTIC)]
    res = fitting.fit_batch(starts, tgts, backend=be, warm_start=False)
    singles = [fitting.fit(s, t, backend=be, warm_start=False)
               for s, t in zip(starts, tgts, strict=True)]
    for b, s in zip(res, singles, strict=True):
        np.testing.assert_allclose(b.param_history[-1], s.param_history[-1], rtol=1e-6,
                                   atol=1e-9)
        assert b.steps == s.steps and b.result == s.result
    # per item uncertainty: the matte item's shininess is undetermined, the plastic's is not
    assert [p.undetermined for p in res[0].parameters if "shininess" in p.name] == [False]
    assert [p.undetermined for p in res[1].parameters if "shininess" in p.name] == [True]


_SHARDED = textwrap.dedent("""
    import os, sys, json
    import jax
    jax.config.update("jax_enable_x64", True)
    sys.path.insert(0, sys.argv[1])
    import numpy as np
    import fitting
    from fit_scenes import PLASTIC, METAL, MATTE, WRONG, points_backend, sphere_scene
    be = points_backend()
    tgts = np.stack([np.asarray(be.render(sphere_scene(m))) for m in (PLASTIC, METAL, MATTE)])
    kw = dict(backend=be, warm_start=False, uncertainty=False)
    multi = fitting.fit_batch(sphere_scene(WRONG), tgts, **kw)
    one = fitting.fit_batch(sphere_scene(WRONG), tgts, devices=jax.devices()[:1], **kw)
    print(json.dumps(dict(
        n_devices=len(jax.devices()), devices=multi.devices,
        output_devices=multi.output_devices, one_output_devices=one.output_devices,
        spec=str(multi.sharding.spec),
        diff=float(max(np.max(np.abs(a.param_history[-1] - b.param_history[-1]))
                       for a, b in zip(list(multi)[:2], list(one)[:2]))),
        success=[bool(r.success) for r in multi])))
""")


@pytest.mark.slow
def test_sharded_over_two_cpu_devices_in_a_subprocess():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-c", _SHARDED, os.path.dirname(__file__)],
                         capture_output=True, text=True, env=env, timeout=600, cwd=root)
    assert out.returncode == 0, out.stderr[-3000:]
    import json
    info = json.loads(out.stdout.strip().splitlines()[-1])
    assert info["n_devices"] == 2 and info["devices"] == 2
    assert info["output_devices"] == 2 and info["one_output_devices"] == 1
    assert info["spec"] in ("P('batch',)", "PartitionSpec('batch',)")
    assert info["diff"] < 1e-9 and all(info["success"][:2])


def test_items_of_different_geometry_are_refused_with_a_clear_error():
    small = eqx.tree_at(lambda s: s.objects[0].transform, sphere_scene(WRONG), dl.scale(0.5))
    tgts = [np.asarray(dl.render(sphere_scene(PLASTIC)))] * 2
    with pytest.raises(ValueError, match="item 1's visibility .* differs in size"):
        fitting.fit_batch([sphere_scene(WRONG), small], tgts, warm_start=False)


def test_bad_batch_arguments_get_one_line_errors_and_iterators_work():
    be = points_backend()
    z = np.asarray(be.render(sphere_scene(PLASTIC)))[..., :3]
    kw = dict(backend=be, warm_start=False, max_steps=3)
    # items with other numbers of targets: an IndexError from the shared item's lists
    with pytest.raises(ValueError, match="item 1: 2 targets where the first item has 1"):
        fitting.fit_batch(sphere_scene(WRONG), [z, [z, z]], **kw)
    # fit refuses a misspelt warm start; fit_batch ran a linear one
    with pytest.raises(ValueError, match="warm_start = 'grd'"):
        fitting.fit_batch(sphere_scene(WRONG), [z, z], backend=be, warm_start="grd")
    import jax
    # an iterator was consumed by the length check (ZeroDivisionError), one Device not iterable
    for devices in (iter(jax.local_devices()), jax.local_devices()[0]):
        r = fitting.fit_batch(sphere_scene(WRONG), [z, z], devices=devices, **kw)
        assert len(r) == 2
    with pytest.raises(ValueError, match="distinct jax devices"):
        fitting.fit_batch(sphere_scene(WRONG), [z, z], devices=jax.local_devices() * 2, **kw)
    # a 0-d weight array weights every item (a TypeError: iteration over a 0-d array)
    r = fitting.fit_batch(sphere_scene(WRONG), [z, z], weights=np.array(2.0), **kw)
    assert len(r) == 2
    # a list with a None entry (NumPy's "inhomogeneous shape" error before)
    r = fitting.fit_batch(sphere_scene(WRONG), [z, z], weights=[None, np.ones((32, 32))],
                          **kw)
    assert len(r) == 2


def test_views_errors_name_the_view():
    be = points_backend()
    s = sphere_scene(WRONG)
    z = np.asarray(be.render(sphere_scene(PLASTIC)))[..., :3]
    dark = eqx.tree_at(lambda s: s.lights, s, [])
    with pytest.raises(ValueError, match=r"views\[1\] does not have the free parameters"):
        fitting.fit(s, [z, z], ["lights[0].diffuse"], views=[None, dark], backend=be)
    with pytest.raises(ValueError, match=r"views\[1\] is a int"):
        fitting.fit(s, [z, z], views=[None, 3], backend=be)


@pytest.mark.slow   # (CI runs the slow tests; the default run stays under 10 min)
def test_spot_items_get_the_hard_edged_solve_as_fit_does():
    """fit_batch built its results from the soft-edged solve alone, so a spot fit gave other
    values than `fit` (from the truth: 0.35 degrees off in direction)."""
    at = np.array([0.9, -1.2, 1.5])
    aim = -at / np.linalg.norm(at)
    d = (aim + [0.05, 0.0, 0.03]) / np.linalg.norm(aim + [0.05, 0.0, 0.03])
    light = dl.Light.spot(at, d, 25.0, 10.0, diffuse=(1, 1, 1, 1), specular=(1, 1, 1, 1))
    truth = sphere_scene(lights=[light], n=48)
    free = ["lights[0].spot_direction", "lights[0].spot_cutoff", "lights[0].spot_exponent"]
    tgt = np.asarray(dl.render(truth))
    one = fitting.fit(truth, tgt, free=free, warm_start=False, max_steps=200)
    batch = fitting.fit_batch(truth, [tgt, tgt], free=free, warm_start=False, max_steps=200)
    for r in batch.results:
        assert r.refined_hard_edge and r.success and r.rms < 1e-9, r.summary()
        for path, v in one.values.items():
            np.testing.assert_allclose(r.values[path], v, rtol=1e-9, atol=1e-12, err_msg=path)
