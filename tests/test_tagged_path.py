"""The Heckbert-tagged path tracer: class sums, agreement with Mitsuba's ``path``, stiff cases.

Agreement is statistical: the tagged image carries its own variance of the mean, Mitsuba's is
estimated from the spread of independent seeds; the per-pixel z-scores of their difference must
average to zero within the noise (|sqrt(n) mean z| < 6) and must not pile up beyond 4.  A
negative control shows the check catches a path length off by one.
"""

import numpy as np
import pytest

import mitsuba as mi
from addon.core import paths
from addon.core import scene_package as sp
from testing import packages as scenes
from trainer.render.mitsuba.scene import load_scene
from trainer.render.mitsuba.tagged_path import TaggedPath, TaggedPathIntegrator
from trainer.render.seeds import derived_seed

# sqrt(n) mean z is not exactly N(0, 1): in skewed pixels a high mean comes with a high variance
# estimate, which pulls z towards zero unevenly (seen: spread ~1.6 over independent runs).  The
# negative control below lands near 60, so 6 keeps both kinds of error rare.
Z_IMAGE = 6.0
Z_PIXEL = 4.0


def _tagged(loaded, spp, passes=1, seed=0):
    algo = TaggedPath(loaded, seed, spp_per_pass=spp)
    for _ in range(passes):
        algo.step()
    return algo.result(), algo


def _rgb(result, prefix=""):
    return np.stack([result[prefix + c] for c in "RGB"], -1).astype(np.float64)


def _classes(result):
    return sorted({k.split(".")[1] for k in result if k.startswith(paths.CLASS_PREFIX)})


def _class_sum(result):
    return sum(_rgb(result, f"{paths.CLASS_PREFIX}{c}.") for c in _classes(result))


def _mitsuba_path(loaded, spp, seeds, max_depth=None):
    """Mean image and variance of that mean from ``seeds`` independent renders."""
    integrator = mi.load_dict({"type": "path", "max_depth": max_depth or loaded.max_depth})
    runs = np.stack([np.array(mi.render(loaded.mi_scene, integrator=integrator, spp=spp,
                                        seed=1000 + s)) for s in range(seeds)]).astype(np.float64)
    return runs.mean(0), runs.var(0, ddof=1) / seeds


def _assert_agree(a, var_a, b, var_b, per_pixel=True):
    var = var_a + var_b
    lit = var > 0
    z = (a - b)[lit] / np.sqrt(var[lit])
    # Mean of per-pixel z-scores (every pixel weighted alike, so a few noisy pixels on a light's
    # edge cannot hide a bias elsewhere); sqrt(n) times it is ~N(0, 1) when both are unbiased.
    z_image = z.mean() * np.sqrt(z.size)
    assert abs(z_image) < Z_IMAGE, f"image-level z = {z_image:.2f}"
    if per_pixel:
        beyond = np.mean(np.abs(z) > Z_PIXEL)
        assert beyond < 0.01, f"{beyond:.3%} of pixels beyond z={Z_PIXEL}"


def _load(tmp_path, builder, **options):
    return load_scene(scenes.write(tmp_path / builder.__name__, builder, **options))


AGREEMENT = {
    "cornell": (scenes.cornell, {}),
    "glass_caustic": (scenes.glass_caustic, {"light_size": 0.5}),
    "mirror_wall": (scenes.mirror_wall, {}),
    "rough_metal": (scenes.rough_metal, {}),
    "enclosed_emitter": (scenes.enclosed_emitter, {}),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", AGREEMENT)
def test_agrees_with_mitsuba_path_and_classes_sum_to_image(tmp_path, name):
    builder, options = AGREEMENT[name]
    loaded = _load(tmp_path, builder, res=16, **options)
    result, _ = _tagged(loaded, spp=64, passes=4)
    image = _rgb(result)
    np.testing.assert_allclose(_class_sum(result), image, rtol=1e-5,
                               atol=1e-5 * image.max())
    reference, var_ref = _mitsuba_path(loaded, spp=16, seeds=16)
    _assert_agree(image, _rgb(result, paths.VARIANCE_PREFIX), reference, var_ref)


def test_agreement_check_detects_a_path_length_off_by_one(tmp_path):
    loaded = _load(tmp_path, scenes.cornell, res=16, max_path_length=4)
    result, _ = _tagged(loaded, spp=64, passes=2)
    reference, var_ref = _mitsuba_path(loaded, spp=16, seeds=8, max_depth=3)
    with pytest.raises(AssertionError, match="image-level z"):
        _assert_agree(_rgb(result), _rgb(result, paths.VARIANCE_PREFIX), reference, var_ref)


def test_class_letters_follow_the_scene(tmp_path):
    diffuse, _ = _tagged(_load(tmp_path, scenes.cornell, res=16), spp=16)
    assert all("S" not in c for c in _classes(diffuse)) and "LDE" in _classes(diffuse)
    enclosed, _ = _tagged(_load(tmp_path, scenes.enclosed_emitter, res=16), spp=16)
    assert _classes(enclosed) and all(c.startswith("LSS") for c in _classes(enclosed))
    mirror, _ = _tagged(_load(tmp_path, scenes.mirror_wall, res=16), spp=16)
    for cls in ("LDE", "LSDE", "LDSE"):
        assert _rgb(mirror, f"class.{cls}.").sum() > 0, cls


def test_light_power_scales_linearly(tmp_path):
    base, _ = _tagged(_load(tmp_path / "1", scenes.cornell, res=16), spp=8)
    for power in (1e-3, 1e6, 1e30):
        scaled, _ = _tagged(_load(tmp_path / f"{power:g}", scenes.cornell, res=16, power=power),
                            spp=8)
        np.testing.assert_allclose(_rgb(scaled) / power, _rgb(base), rtol=1e-4, atol=1e-7)
        variance = _rgb(scaled, paths.VARIANCE_PREFIX)
        assert np.isfinite(variance).all() and (variance >= 0).all()  # saturates, never inf


@pytest.mark.parametrize("scale", [1e-3, 1e3], ids=["mm", "km"])
def test_scene_scale_does_not_change_the_image(tmp_path, scale):
    one, _ = _tagged(_load(tmp_path / "1", scenes.cornell, res=16), spp=32, seed=1)
    other, _ = _tagged(_load(tmp_path / "s", scenes.cornell, res=16, scale=scale), spp=32, seed=2)
    _assert_agree(_rgb(one), _rgb(one, paths.VARIANCE_PREFIX),
                  _rgb(other), _rgb(other, paths.VARIANCE_PREFIX))


def test_roughness_at_the_smooth_threshold(tmp_path):
    edge = np.sqrt(sp.SMOOTH_ALPHA)
    smooth, _ = _tagged(_load(tmp_path / "s", scenes.mirror_wall, res=16,
                              roughness=0.99 * edge), spp=32)
    rough, _ = _tagged(_load(tmp_path / "r", scenes.mirror_wall, res=16,
                             roughness=1.01 * edge), spp=32)
    assert "LSDE" in _classes(smooth) and all("S" not in c for c in _classes(rough))
    for result in (smooth, rough):
        assert np.isfinite(_rgb(result)).all() and np.isfinite(_class_sum(result)).all()
    np.testing.assert_allclose(_class_sum(rough), _rgb(rough), rtol=1e-5, atol=1e-6)


def test_ior_near_one(tmp_path):
    loaded = _load(tmp_path, scenes.glass_caustic, res=16, light_size=0.5, ior=1.0001)
    glass, _ = _tagged(loaded, spp=64, passes=2)
    assert any("S" in c for c in _classes(glass)) and np.isfinite(_rgb(glass)).all()
    reference, var_ref = _mitsuba_path(loaded, spp=16, seeds=16)
    # Under the ball, direct light arrives only through S vertices (by BSDF sampling): rare,
    # heavy-tailed hits whose per-pixel variance estimates are unreliable at this sample count,
    # so only the image-level statistic is tested.  (The ball is not invisible: its two S
    # vertices count towards max_path_length, as transmission bounces do in Cycles.)
    _assert_agree(_rgb(glass), _rgb(glass, paths.VARIANCE_PREFIX), reference, var_ref,
                  per_pixel=False)


def test_grazing_camera(tmp_path):
    package, meshes = scenes.cornell(res=16)
    # Just above the floor, looking along it: primary rays meet it at cos ~ 1e-3.
    package.camera.to_world = scenes.translate(0, -0.999, 0.99)
    sp.write_package(tmp_path / "p", package, meshes)
    loaded = load_scene(tmp_path / "p")
    result, _ = _tagged(loaded, spp=64, passes=2)
    assert np.isfinite(_rgb(result)).all()
    reference, var_ref = _mitsuba_path(loaded, spp=16, seeds=16)
    _assert_agree(_rgb(result), _rgb(result, paths.VARIANCE_PREFIX), reference, var_ref)


@pytest.mark.parametrize("builder", [scenes.empty, scenes.black])
def test_empty_and_black_scenes_give_zero(tmp_path, builder):
    result, algo = _tagged(_load(tmp_path, builder), spp=4, passes=2)
    assert algo.samples == 8 and _classes(result) == []
    for name, channel in result.items():
        assert channel.shape == (16, 16) and np.all(channel == 0.0), name


def test_passes_use_fresh_seeds_and_runs_repeat(tmp_path):
    loaded = _load(tmp_path, scenes.cornell, res=16)
    a, _ = _tagged(loaded, spp=4, passes=2, seed=5)
    b, _ = _tagged(loaded, spp=4, passes=2, seed=5)
    c, _ = _tagged(loaded, spp=4, passes=2, seed=6)
    np.testing.assert_array_equal(_rgb(a), _rgb(b))
    assert not np.array_equal(_rgb(a), _rgb(c))
    for bits in (31, 32):   # Mitsuba's passes, LuxCore's chunks
        seeds = {derived_seed(s, i, bits) for s in range(8) for i in range(512)}
        assert len(seeds) == 8 * 512 and max(seeds) < 2 ** bits


def test_variance_shrinks_like_one_over_samples(tmp_path):
    loaded = _load(tmp_path, scenes.cornell, res=16)
    few, _ = _tagged(loaded, spp=16, passes=1)
    many, _ = _tagged(loaded, spp=16, passes=8)
    ratio = _rgb(few, paths.VARIANCE_PREFIX).mean() / _rgb(many, paths.VARIANCE_PREFIX).mean()
    assert 5.0 < ratio < 12.0   # 8x more samples: 8x smaller variance of the mean


def test_registered_plugin_renders_like_the_algorithm(tmp_path):
    loaded = _load(tmp_path, scenes.cornell, res=16)
    integrator = mi.load_dict({"type": "autoblend_path", "max_depth": loaded.max_depth})
    assert isinstance(integrator, TaggedPathIntegrator)
    assert "max_depth=8" in integrator.to_string()
    image = np.array(mi.render(loaded.mi_scene, integrator=integrator, spp=8, seed=3))
    assert image.shape == (16, 16, 3) and np.isfinite(image).all() and image.mean() > 0
    with pytest.raises((ValueError, RuntimeError), match="max_depth must be an integer"):
        mi.load_dict({"type": "autoblend_path", "max_depth": -1})


def test_an_overflow_list_too_small_only_costs_retraces(tmp_path, monkeypatch):
    """The unmapped-class list of a pass is capped (MAX_OVERFLOW): when it overflows, the pass is
    traced again for the new classes, so the render is the same as with room for everything."""
    from trainer.render.mitsuba import tagged_path
    loaded = load_scene(scenes.write(tmp_path / "s", scenes.glass_caustic, res=16))

    def render():
        tracer = TaggedPath(loaded, 5, spp_per_pass=4)
        for _ in range(2):
            tracer.step()
        return tracer.result(), tracer.reruns

    roomy, roomy_reruns = render()
    monkeypatch.setattr(tagged_path, "MAX_OVERFLOW", 7)
    tight, tight_reruns = render()
    assert tight_reruns > roomy_reruns
    assert tight.keys() == roomy.keys()
    for name in roomy:
        np.testing.assert_allclose(tight[name], roomy[name], rtol=1e-5, atol=1e-7)
