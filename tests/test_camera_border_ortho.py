"""Blender's render border and orthographic camera, Cycles against Mitsuba.

Render border: the exporter writes it as the package camera's ``crop`` (pixels of the full frame,
y from the top) and the pipeline always renders the crop (``addon/cycles.py`` turns Crop to Border
on).  The window is placed off the vertical centre so that reading Blender's ``min_y`` (the
bottom) as the top row would compare the wrong pixels.  Checked three ways on a 40x32 Cornell
box: Cycles' crop equals the same window of Cycles' full frame (Cycles seeds each pixel by its
full-frame coordinates, so the same seed gives the very same samples); the Mitsuba crop against
the window of a full Mitsuba render, and the Cycles crop against the Mitsuba crop, by
``testing/agreement.py``'s z-test (false failure at most 1e-4 each) and, for the latter, the
within-1% test of resolved means (``tests/test_principled_agreement.py``'s ``_check``).

The camera and light variants of the material board (``blend_files/material_board.py``'s
``SETUP_BOARDS``: border, ortho, sun) agree as the boards do.

Orthographic camera: ``ortho_scale`` across the sensor-fit axis, a Mitsuba ``orthographic``
sensor scaled to it; a 40x24 frame (AUTO fit spans the width) and a VERTICAL fit, judged as the
lights' tests (``tests/test_lights_world_camera.py``).  Negative control: Mitsuba rendered with
the ortho scale 10% larger does not agree.  Panoramic cameras are refused.
"""

import numpy as np
import pytest

from addon.core import scene_package as sp
from testing import blender_parts as parts
from testing.agreement import judge, render_both, summary, tagged_path
from tests.test_principled_agreement import CYCLES_SPP, LENGTH, MITSUBA_SPP, RUNS, _check

pytestmark = pytest.mark.slow

FRAME = (40, 32)
# Border fractions (x0, x1, y0 from the bottom, y1) and the crop they give (x, y from the top, w, h):
# x 0.2 x 40 = 8 .. 0.8 x 40 = 32; y 0.13 x 32 = 4.16 -> 4 .. 0.63 x 32 = 20.16 -> 20, i.e. rows 12..28.
BORDER = (0.2, 0.8, 0.13, 0.63)
CROP = (8, 12, 24, 16)


def _room(width, height):
    scene = parts.new_scene(width)
    scene.render.resolution_y = height
    white = parts.cornell_box(scene, 40.0)
    parts.box(scene, "Block", (0.6, 0.6, 0.6), (0.2, 0.1, 0.302), white, rotation_deg=(0, 0, 25))
    return scene


def border_scene(crop_to_border=False):
    """The room with a render border; Crop to Border as given (the pipeline crops either way)."""
    scene = _room(*FRAME)
    render = scene.render
    render.use_border, render.use_crop_to_border = True, crop_to_border
    render.border_min_x, render.border_max_x, render.border_min_y, render.border_max_y = BORDER
    return scene


def _window(image, crop=CROP):
    x, y, w, h = crop
    return image[..., y:y + h, x:x + w, :]


def _export(scene, folder):
    import bpy
    from addon.export import export_scene
    return export_scene(scene, bpy.context.evaluated_depsgraph_get(), folder, LENGTH)


def test_border_becomes_the_crop_in_pixels_from_the_top(tmp_path):
    package = sp.load_package(_export(border_scene(), tmp_path / "pkg"))
    assert package.camera.crop == CROP and package.camera.resolution == FRAME
    scene = border_scene()
    scene.render.border_min_y, scene.render.border_max_y = 0.0, 1e-3   # under one pixel
    from addon.export.gather import ExportError
    with pytest.raises(ExportError, match="render border is 24 x 0 pixels"):
        _export(scene, tmp_path / "thin")


def test_cycles_crop_is_the_window_of_the_full_frame(tmp_path):
    from addon.cycles import render_cycles
    from trainer.data.exr import read_exr, rgb
    images = {}
    for name, border in (("full", False), ("crop", True)):
        scene = border_scene(crop_to_border=False)   # the pipeline crops whatever the user chose
        scene.render.use_border = border
        render_cycles(scene, tmp_path / f"{name}.exr", samples=16, seed=3, max_path_length=LENGTH)
        images[name] = rgb(read_exr(tmp_path / f"{name}.exr"))
    assert images["crop"].shape == (CROP[3], CROP[2], 3)
    np.testing.assert_allclose(images["crop"], _window(images["full"]), rtol=1e-5, atol=1e-7)
    assert scene.render.use_crop_to_border is False   # the user's setting is put back


def test_border_crop_agrees_between_cycles_and_mitsuba(tmp_path):
    cycles, mitsuba = render_both(border_scene(), tmp_path / "crop", RUNS, CYCLES_SPP, MITSUBA_SPP, LENGTH)
    assert cycles[0].shape == mitsuba[0].shape == (CROP[3], CROP[2], 3)
    _check(cycles, mitsuba)
    # The Mitsuba crop against the same window of a full Mitsuba frame (independent samples).
    scene = border_scene()
    scene.render.use_border = False
    *frame, dof = tagged_path(_export(scene, tmp_path / "full"), MITSUBA_SPP // 4, seed=7)
    judged = judge(mitsuba, (*(_window(a) for a in frame), dof))
    assert judged["agree"], summary(judged)
    # Negative control: the window read with y from the bottom (Blender's own border convention).
    x, y, w, h = CROP
    crossed = judge(mitsuba, (*(_window(a, (x, FRAME[1] - y - h, w, h)) for a in frame), dof))
    assert not crossed["agree"], summary(crossed)


def test_sppm_photons_follow_the_full_frame(tmp_path):
    from trainer.render.mitsuba.scene import load_scene
    from trainer.render.mitsuba.sppm import SPPM, default_photons
    loaded = load_scene(_export(border_scene(), tmp_path / "pkg"))
    assert loaded.resolution == CROP[2:] and loaded.full_resolution == FRAME
    sppm = SPPM(loaded, 0)
    assert sppm._photons == default_photons(FRAME) > default_photons(CROP[2:])
    sppm.step()
    assert sppm.result()["R"].shape == (CROP[3], CROP[2])


# ---- orthographic camera -----------------------------------------------------------------------

def ortho_scene(width=40, height=24, fit="AUTO", scale=2.6):
    scene = _room(width, height)
    cam = scene.camera.data
    cam.type, cam.ortho_scale, cam.sensor_fit = "ORTHO", scale, fit
    return scene


@pytest.mark.parametrize("width, height, fit", [(40, 24, "AUTO"), (24, 32, "VERTICAL")])
def test_orthographic_camera_agrees_and_its_scale_matters(width, height, fit, tmp_path):
    cycles, mitsuba = render_both(ortho_scene(width, height, fit), tmp_path / "ortho", RUNS, CYCLES_SPP,
                                  MITSUBA_SPP, LENGTH)
    _check(cycles, mitsuba)
    if fit == "AUTO":
        wider = render_both(ortho_scene(width, height, fit, 2.6 * 1.1), tmp_path / "wider", 2, 16,
                            MITSUBA_SPP // 4, LENGTH)
        crossed = judge(cycles, wider[1])
        assert not crossed["agree"], summary(crossed)


def test_orthographic_package_and_panoramic_refusal(tmp_path):
    package = sp.load_package(_export(ortho_scene(), tmp_path / "pkg"))
    assert package.camera.type == "orthographic" and package.camera.ortho_scale == pytest.approx(2.6)
    scene = ortho_scene()
    scene.camera.data.type = "PANO"
    from addon.export.gather import ExportError
    with pytest.raises(ExportError, match="panoramic camera"):
        _export(scene, tmp_path / "pano")


# The border board renders 15 x 12 of the 24 x 24 pixels: twice the samples resolve its mean to 0.2%.
@pytest.mark.parametrize("name, factor", [("border", 2), ("ortho", 1), ("sun", 1)])
def test_setup_boards_agree(name, factor, tmp_path):
    from blend_files.material_board import board
    from tests.test_principled_agreement import RESOLUTION
    _check(*render_both(board(name, RESOLUTION), tmp_path, RUNS, factor * CYCLES_SPP, factor * MITSUBA_SPP, LENGTH))


def test_the_pipeline_works_on_the_crop(tmp_path):
    """``addon/batch.py`` on a .blend with a render border: every image of the job is the crop's."""
    import bpy
    from tests.test_batch import TIME, _batch, _one_split_model
    from trainer.data.exr import read_exr, rgb
    border_scene()
    blend = tmp_path / "border.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    out = tmp_path / "out"
    answer = _batch(blend, "--time", TIME, "--model", _one_split_model(tmp_path / "m.npz", "group.DiffDir"),
                    "--out", out)
    assert answer.returncode == 0, answer.stdout[-3000:] + answer.stderr[-3000:]
    shapes = {name: rgb(read_exr(out / f"{name}.exr")).shape for name in ("A", "B", "blended")}
    assert set(shapes.values()) == {(CROP[3], CROP[2], 3)}, shapes
    assert read_exr(out / "weights.exr").size == tuple(CROP[2:])
