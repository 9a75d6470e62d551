"""Cycles renders through ``addon.cycles``: the EXR's channels, the pass arithmetic, the budget and
the settings it must leave as the user had them.  Real renders at 24x24, a few samples."""

import numpy as np
import pytest

import bpy
from testing import blender_scenes
from addon import cycles
from addon.core.paths import GROUPS
from trainer.data.exr import read_exr, rgb


def _render(scene, path, **kwargs):
    info = cycles.render_cycles(scene, path, **kwargs)
    return info, read_exr(path)


def _group_sum(image):
    return sum(rgb(image, f"group.{g}.") for g in GROUPS)


@pytest.mark.parametrize("name", ["glass", "mirror", "envmap"])
def test_group_contributions_sum_to_the_image(name, tmp_path):
    scene = blender_scenes.build(name, 24, tmp_path)
    _, image = _render(scene, tmp_path / "c.exr", samples=8)
    total = rgb(image)
    assert np.isfinite(total).all() and total.min() >= 0.0 and total.mean() > 0.0
    # Color x Direct + Color x Indirect + Emission + Environment is the Combined pass.
    np.testing.assert_allclose(_group_sum(image), total, rtol=1e-4, atol=1e-5 * total.max())


def test_passes_are_contributions_not_light(tmp_path):
    """Cycles stores Direct / Indirect divided by the Color pass; the file holds the products."""
    scene = blender_scenes.build("cornell", 24, tmp_path)
    _, image = _render(scene, tmp_path / "c.exr", samples=8)
    diffuse_direct = rgb(image, "group.DiffDir.")
    # Walls of albedo 0.1 in one channel (red wall: G and B) lose that factor in the product.
    red_wall = diffuse_direct[6:16, 3:6]
    assert red_wall[..., 0].mean() > 3.0 * red_wall[..., 1].mean()
    assert rgb(image, "group.GlossDir.").max() == 0.0 and rgb(image, "group.TransInd.").max() == 0.0


def test_specular_first_hits_land_in_their_groups(tmp_path):
    scene = blender_scenes.build("glass", 24, tmp_path)
    _, image = _render(scene, tmp_path / "c.exr", samples=8)
    ball = np.s_[14:18, 10:14]  # the glass ball on the floor, centre bottom of the frame
    trans = rgb(image, "group.TransInd.")[ball].mean() + rgb(image, "group.TransDir.")[ball].mean()
    assert trans > rgb(image, "group.DiffInd.")[ball].mean()


def test_time_budget_and_samples(tmp_path):
    scene = blender_scenes.build("cornell", 16, tmp_path)
    info, _ = _render(scene, tmp_path / "a.exr", samples=6)
    assert info["samples"] == 6
    info, _ = _render(scene, tmp_path / "b.exr", time_s=0.4)
    # Cycles stops on the clock; set-up (scene sync, BVH) comes on top of the budget.
    assert 0.35 <= info["render_s"] <= 3.0
    assert info["samples"] > 6


@pytest.mark.parametrize("first_s, want", [(5.0, 5.0), (5.5, 3.5), (8.0, cycles._MIN_LIMIT_S)])
def test_second_half_limit_charges_the_first_halfs_overhead(first_s, want):
    assert cycles._half_limit(10.0, []) == 5.0
    assert cycles._half_limit(10.0, [{"render_s": first_s, "limit_s": 5.0}]) == pytest.approx(want)


def test_seed_decides_the_noise(tmp_path):
    scene = blender_scenes.build("cornell", 16, tmp_path)
    first = rgb(_render(scene, tmp_path / "a.exr", samples=4, seed=3)[1])
    again = rgb(_render(scene, tmp_path / "b.exr", samples=4, seed=3)[1])
    other = rgb(_render(scene, tmp_path / "c.exr", samples=4, seed=4)[1])
    np.testing.assert_array_equal(first, again)
    assert np.abs(first - other).mean() > 1e-3 * first.mean()


def _user_state(scene):
    layer = scene.view_layers[0]
    return ({k: getattr(scene.cycles, k) for k in cycles.cycles_settings()},
            {k: getattr(scene.render, k) for k in ("engine", "use_compositing", "film_transparent",
                                                  "use_motion_blur", "use_crop_to_border")},
            {k: getattr(layer, k) for k in cycles._VIEW_LAYER_PASSES},
            scene.compositing_node_group, [l.use for l in scene.view_layers], len(bpy.data.node_groups))


def test_user_settings_are_restored(tmp_path):
    scene = blender_scenes.build("cornell", 16, tmp_path)
    scene.cycles.samples, scene.cycles.pixel_filter_type, scene.cycles.filter_width = 7, "GAUSSIAN", 2.5
    scene.cycles.use_denoising, scene.cycles.use_adaptive_sampling, scene.cycles.max_bounces = True, True, 3
    scene.cycles.sample_clamp_indirect, scene.cycles.blur_glossy, scene.cycles.seed = 4.0, 0.7, 11
    scene.render.film_transparent, scene.render.use_motion_blur, scene.render.use_crop_to_border = True, True, False
    scene.view_layers[0].use_pass_diffuse_direct = False
    scene.view_layers.new("Second")
    scene.compositing_node_group = bpy.data.node_groups.new("Mine", "CompositorNodeTree")
    scene.render.engine = "BLENDER_EEVEE"
    block = scene.objects["Block"]
    block.shadow_terminator_geometry_offset, block.shadow_terminator_shading_offset = 0.3, 0.2
    before = _user_state(scene), _terminator(block)
    seen = []
    handler = lambda *_: seen.append(_terminator(block))  # noqa: E731
    bpy.app.handlers.render_pre.append(handler)
    try:
        cycles.render_cycles(scene, tmp_path / "c.exr", samples=2, seed=5, max_path_length=4, guiding=True)
    finally:
        bpy.app.handlers.render_pre.remove(handler)
    assert (_user_state(scene), _terminator(block)) == before
    # Cycles renders without its shadow-terminator offsets, which Mitsuba does not have.
    assert seen and all(values == (0.0, 0.0, 0.0) for values in seen), seen


def _terminator(obj):
    return tuple(getattr(obj, name) for name in cycles._TERMINATOR)


def test_bad_requests_are_refused(tmp_path):
    scene = blender_scenes.build("cornell", 16, tmp_path)
    with pytest.raises(ValueError, match="time budget"):
        cycles.render_cycles(scene, tmp_path / "c.exr")
    with pytest.raises(ValueError, match="max_path_length=1"):
        cycles.render_cycles(scene, tmp_path / "c.exr", samples=1, max_path_length=1)
    with pytest.raises(ValueError, match="time_s"):
        cycles.render_cycles(scene, tmp_path / "c.exr", time_s=0)
    assert not (tmp_path / "c.exr").exists()


def test_two_halves_give_their_weighted_mean_and_its_variance(tmp_path):
    """variance=True is the sample-weighted mean of two plain renders (seeds 2s, 2s+1, samples split
    5 + 4) and (a1 - a2)^2 n1 n2 / (n1 + n2)^2 per pixel; every group pass is averaged the same way."""
    scene = blender_scenes.build("glass", 24, tmp_path)
    info, both = _render(scene, tmp_path / "v.exr", samples=9, seed=3, variance=True)
    first = _render(scene, tmp_path / "h0.exr", samples=5, seed=6)[1]
    second = _render(scene, tmp_path / "h1.exr", samples=4, seed=7)[1]
    assert info["samples"] == 9 and [(h["samples"], h["seed"]) for h in info["halves"]] == [(5, 6), (4, 7)]
    for prefix in ["", *(f"group.{g}." for g in GROUPS)]:
        expected = (5 * rgb(first, prefix) + 4 * rgb(second, prefix)) / 9
        np.testing.assert_allclose(rgb(both, prefix), expected, rtol=1e-5, atol=1e-6, err_msg=prefix)
    variance = (rgb(first) - rgb(second)) ** 2 * 20 / 81
    np.testing.assert_allclose(rgb(both, "variance."), variance, rtol=1e-5, atol=1e-6)
    assert variance.max() > 0  # glass caustics are noisy at 9 spp: the comparison is not of zeros
    plain = _render(scene, tmp_path / "p.exr", samples=4)[1]
    assert not any(name.startswith("variance.") for name in plain.channels)


def test_two_halves_share_the_time_budget(tmp_path):
    scene = blender_scenes.build("cornell", 16, tmp_path)
    info, _ = _render(scene, tmp_path / "t.exr", time_s=0.6, variance=True)
    first, second = info["halves"]
    # The first half stops on the clock at 0.3 s, set-up on top; the second gets what is left once
    # the first one's overhead is charged for it and for combining the two.
    assert first["limit_s"] == pytest.approx(0.3) and 0.25 <= first["render_s"] <= 3.0
    assert second["limit_s"] == pytest.approx(cycles._half_limit(0.6, [first]))
    assert all(h["samples"] > 0 for h in info["halves"])
    assert info["samples"] == sum(h["samples"] for h in info["halves"])
    with pytest.raises(ValueError, match="at least 2"):
        cycles.render_cycles(scene, tmp_path / "c.exr", samples=1, variance=True)
