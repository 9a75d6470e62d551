"""The "Auto-blend" compositor group renders exactly the numpy blend w*A + (1-w)*B.

A, B and w are written as float EXRs through Blender's image API (``addon.images``), the group is
built, and Blender renders with ``write_still`` in background mode to a float EXR that is read back
with OpenEXR and compared with the numpy blend to float32 precision.
"""

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from addon import compositor, images  # noqa: E402
from trainer.data.exr import read_exr, rgb  # noqa: E402

H, W = 12, 16


@pytest.fixture
def empty_scene():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    camera = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(camera)
    scene.camera = camera
    scene.render.engine = "BLENDER_WORKBENCH"  # the render itself is not used, only the compositor
    scene.render.resolution_x, scene.render.resolution_y = W, H
    scene.render.resolution_percentage = 100
    settings = scene.render.image_settings
    settings.file_format, settings.color_depth = "OPEN_EXR", "32"
    return scene


def _inputs(rng):
    a = rng.uniform(0.0, 4.0, (H, W, 3)).astype(np.float32)
    b = rng.uniform(0.0, 4.0, (H, W, 3)).astype(np.float32)
    w = rng.uniform(0.0, 1.0, (H, W)).astype(np.float32)
    # Expected inputs beyond the smooth case: pure A, pure B, black and huge pixels.
    w[0, :4], w[1, :4] = 0.0, 1.0
    a[2, :3], b[2, :3] = 0.0, 0.0
    a[3, 0], b[3, 1] = 1e30, 1e30
    return a, b, w


def _composite(scene, tmp_path, a, b, w):
    paths = {name: tmp_path / f"{name}.exr" for name in ("A", "B", "w")}
    for name, image in zip(paths, (a, b, w)):
        images.write_exr(paths[name], image)
    compositor.build_blend_group(scene, paths["A"], paths["B"], paths["w"])
    scene.render.filepath = str(tmp_path / "composited.exr")
    bpy.ops.render.render(write_still=True)
    return rgb(read_exr(tmp_path / "composited.exr"))


def test_written_exr_keeps_values_and_orientation(empty_scene, tmp_path, rng):
    a = rng.normal(0.0, 10.0, (H, W, 3)).astype(np.float32)
    images.write_exr(tmp_path / "a.exr", a)
    np.testing.assert_array_equal(rgb(read_exr(tmp_path / "a.exr")), a)


def test_composited_output_equals_numpy_blend(empty_scene, tmp_path, rng):
    a, b, w = _inputs(rng)
    out = _composite(empty_scene, tmp_path, a, b, w)
    expected = w[..., None] * a + (1.0 - w[..., None]) * b
    np.testing.assert_allclose(out, expected, rtol=1e-6, atol=1e-6)
    # The wiring direction: w = 1 is exactly A, w = 0 exactly B.
    np.testing.assert_array_equal(out[1, :4], a[1, :4])
    np.testing.assert_array_equal(out[0, :4], b[0, :4])


def test_rebuilding_replaces_the_group(empty_scene, tmp_path, rng):
    a, b, w = _inputs(rng)
    _composite(empty_scene, tmp_path, a, b, w)
    out = _composite(empty_scene, tmp_path, b, a, w)  # swapped inputs, same file names
    assert len([g for g in bpy.data.node_groups if g.name.startswith(compositor.GROUP_NAME)]) == 1
    np.testing.assert_allclose(out, w[..., None] * b + (1.0 - w[..., None]) * a, rtol=1e-6, atol=1e-6)
    assert empty_scene.compositing_node_group.name == compositor.GROUP_NAME


def test_missing_input_names_the_file(empty_scene, tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere.exr"):
        compositor.build_blend_group(empty_scene, tmp_path / "nowhere.exr", tmp_path / "b.exr",
                                     tmp_path / "w.exr")


def test_png_preview_is_srgb_encoded(empty_scene, tmp_path):
    linear = np.array([[[0.0, 0.5, 1.0], [2.0, np.nan, 0.0031308]]], dtype=np.float32)
    images.write_png_preview(tmp_path / "p.png", linear)
    img = bpy.data.images.load(str(tmp_path / "p.png"))
    img.colorspace_settings.name = "Non-Color"
    pixels = np.empty(len(img.pixels), dtype=np.float32)
    img.pixels.foreach_get(pixels)
    got = pixels.reshape(1, 2, 4)[..., :3] * 255
    expected = np.array([[[0, 188, 255], [255, 0, 10]]])  # sRGB(0.5)=0.7354; sRGB(0.0031308)=0.0404
    np.testing.assert_allclose(got, expected, atol=0.51)


def test_group_reproduces_the_numpy_blend_at_non_finite_pixels(empty_scene, tmp_path, rng):
    from addon.core.blend import blend

    a, b, w = _inputs(rng)
    a[5, 0], a[5, 1, 1], b[5, 2], b[6, 0] = np.nan, np.inf, -np.inf, np.nan
    a[6, 0] = np.nan  # both non-finite: stays non-finite, as in the numpy blend
    expected = blend(w, a, b)
    out = _composite(empty_scene, tmp_path, *compositor.finite_inputs(a, b), w)
    np.testing.assert_allclose(out, expected, rtol=1e-6, atol=1e-6, equal_nan=True)
    assert np.isfinite(out[5, :3]).all() and np.isnan(out[6, 0]).all()
