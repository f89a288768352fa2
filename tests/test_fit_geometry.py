"""Fits whose parameters move the visibility (pose, camera, soft-edge sigma): the program
rasterises inside the solve, on a binning plan taken from the start (`fitting._fit._planned`).

Without one it rasterised with the fallback sizes (4 tiles per face), which a soft raster's
margin outgrows: a sigma or pose fit in soft mode raised an XLA runtime error from inside
the solve."""

import equinox as eqx
import numpy as np
import pytest
from fit_scenes import PLASTIC, sphere_scene

import difflight as dl
import fitting
from fitting import _fit as FF
from fitting._truncation import kept_weight_share, truncation_warning


def _soft(sigma, n=24):
    s = sphere_scene(PLASTIC, mode="soft", n=n)
    return eqx.tree_at(lambda s: s.raster, s, dl.RasterSettings(mode="soft", sigma=sigma,
                                                                gamma=0.1))


def test_a_soft_edge_sigma_fit():
    tgt = np.asarray(dl.render(_soft(1.5)))
    r = fitting.fit(_soft(0.2), tgt, free=["raster.sigma"])
    assert r.success and not r.fast_path, r.summary()
    # K = 8 truncates here (the fit warns), and which faces fill the K-th slot at a near-tie
    # depends on the binning plan, which the fit takes with headroom and `dl.render` may reuse
    # from an earlier scene of this structure: 1.5 to 4e-7 in one process, 1.9e-6 in another
    np.testing.assert_allclose(r.value("raster.sigma"), 1.5, rtol=1e-5)
    assert any("raise RasterSettings.candidates" in w for w in r.warnings), r.warnings
    # the reported RMS is the returned scene's as dl.render renders it (the fit renders on a
    # binning plan with headroom, whose coarser candidate keys can break near-ties otherwise)
    rms = np.sqrt(np.mean((np.asarray(dl.render(r.scene))[..., :3] - tgt[..., :3]) ** 2))
    assert r.rms == pytest.approx(rms, rel=1e-9, abs=1e-15)
    # the fitted scene is the caller's, with no plan of the fit's in it
    assert r.scene.raster.plan is None and r.scene.raster.slots is None


@pytest.mark.slow   # (CI runs the slow tests; the default run stays under 10 min)
def test_a_pose_fit_in_soft_mode():
    truth = eqx.tree_at(lambda s: s.objects[0].transform, _soft(0.3), dl.translate((0.1, -0.05, 0)))
    tgt = np.asarray(dl.render(truth))
    r = fitting.fit(_soft(0.3), tgt, free=["objects[0].transform[0][3]",
                                           "objects[0].transform[1][3]"])
    assert r.success, r.summary()
    np.testing.assert_allclose(r.value("objects[0].transform"), [0.1, -0.05], atol=2e-3)
    # K = 8 truncates on this sphere: the result says so (`fitting._truncation`)
    assert any("raise RasterSettings.candidates" in w for w in r.warnings), r.warnings


def test_the_truncation_warning_follows_the_kept_weights():
    def soft(K):
        s = sphere_scene(PLASTIC, mode="soft", n=24)
        return eqx.tree_at(lambda s: s.raster, s, dl.RasterSettings(mode="soft", sigma=0.3,
                                                                    gamma=0.1, candidates=K))
    n8, share8 = kept_weight_share(dl.rasterize(soft(8)))
    n64, share64 = kept_weight_share(dl.rasterize(soft(64)))
    assert n8 > 100 and share8 > 0.1 and n64 == 0 and share64 < 1e-3
    w = truncation_warning([soft(8)], dl.rasterize)
    assert w is not None and f"in {n8} samples" in w and "K = 8" in w
    assert truncation_warning([soft(64)], dl.rasterize) is None
    assert truncation_warning([sphere_scene(PLASTIC, n=24)], dl.rasterize) is None   # hard


@pytest.mark.slow
def test_an_outgrown_plan_is_retried_with_more_headroom_then_refused(monkeypatch, caplog):
    tgt = np.asarray(dl.render(_soft(1.5)))
    monkeypatch.setattr(FF, "_PLAN_HEADROOM", 1.0)      # sigma 0.2 -> 1.5 outgrows it
    r = fitting.fit(_soft(0.2), tgt, free=["raster.sigma"])
    assert r.success, r.summary()
    # the overflow the fit caught and retried was not logged (JAX logged it with its whole
    # traceback: on stderr in the middle of fit-material's output)
    assert not [rec for rec in caplog.records if "callback failed" in rec.getMessage()]
    np.testing.assert_allclose(r.value("raster.sigma"), 1.5, rtol=1e-5)   # (K-th slot ties)
    monkeypatch.setattr(FF, "_PLAN_RETRIES", 0)
    with pytest.raises(ValueError, match="beyond the rasteriser's binning plan"):
        fitting.fit(_soft(0.2), tgt, free=["raster.sigma"])


@pytest.mark.slow   # (CI runs the slow tests; the default run stays under 10 min)
def test_a_views_function_keeps_its_own_plan_and_one_program():
    def side(s):
        return eqx.tree_at(lambda s: s.camera, s, dl.Camera.look_at((2.5, -2.0, 2.0)))
    tv = [np.asarray(dl.render(_soft(1.5, n=16))), np.asarray(dl.render(side(_soft(1.5, n=16))))]
    a = fitting.fit(_soft(0.2, n=16), tv, free=["raster.sigma"], views=[None, side])
    b = fitting.fit(_soft(0.2, n=16), tv, free=["raster.sigma"], views=[None, side])
    assert a.success and b.compile_time == 0.0     # the wrapped views function is one program
    np.testing.assert_allclose(a.value("raster.sigma"), 1.5, rtol=2e-3)


@pytest.mark.slow
def test_a_batch_of_one_start_scene_shares_its_plan():
    tg = np.stack([np.asarray(dl.render(_soft(s))) for s in (0.8, 1.5)])
    r = fitting.fit_batch(_soft(0.2), tg, free=["raster.sigma"])
    # (K = 8 truncates: near-ties at the K-th slot follow the plan, see the sigma fit above;
    # 0.8 came out 0.80001 or 0.8 to 1e-16 depending on what the process rendered before)
    np.testing.assert_allclose([x.value("raster.sigma")[0] for x in r.results], [0.8, 1.5],
                               rtol=5e-5)


@pytest.mark.slow   # (CI runs the slow tests; the default run stays under 10 min)
def test_the_reported_rms_is_the_returned_scenes():
    """A gamma fit started at the truth: its plan's coarser candidate keys broke near-ties
    otherwise than dl.render, and it reported RMS 4.9e-6 for a scene that dl.render puts at
    4.7e-8 from the target. The fit still drifts by that much (gamma 0.2999945)."""
    s = eqx.tree_at(lambda s: s.raster, sphere_scene(PLASTIC, mode="soft", n=32),
                    dl.RasterSettings(mode="soft", sigma=0.5, gamma=0.3, candidates=32))
    tgt = np.asarray(dl.render(s))
    r = fitting.fit(s, tgt, free=["raster.gamma"])
    rms = np.sqrt(np.mean((np.asarray(dl.render(r.scene))[..., :3] - tgt[..., :3]) ** 2))
    assert r.rms == pytest.approx(rms, rel=1e-9) and rms < 1e-6
    np.testing.assert_allclose(r.value("raster.gamma"), 0.3, rtol=1e-4)
