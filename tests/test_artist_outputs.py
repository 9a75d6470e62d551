"""What the artist sees of a render-and-blend job: PNGs beside the EXRs (the renders through the
scene's view transform, the weights as grey values), a saved .blend whose compositor group still
loads its images when the .blend moves with its output folder, and a progress bar that never goes
back and moves while Cycles renders.

One real batch job (``addon/batch.py`` with the bpy module, a 16 px Cornell box, 1 s per algorithm)
feeds the job-level tests; the PNG writer and the Cycles progress are also tested on their own.
"""

import os
import pathlib
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from addon import images, pipeline  # noqa: E402
from trainer.data.exr import read_exr, rgb  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parent.parent
RES = 16
_LINE = re.compile(r"^\[\s*([0-9.]+)%\] (.*)$")


def _srgb(linear):
    linear = np.clip(linear, 0.0, 1.0)
    return np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * linear ** (1 / 2.4) - 0.055)


def _read_png(path):
    """A PNG's stored values in [0, 1], (H, W, 3), row 0 at the top."""
    image = bpy.data.images.load(str(path))
    try:
        image.colorspace_settings.name = "Non-Color"
        pixels = np.empty(len(image.pixels), dtype=np.float32)
        image.pixels.foreach_get(pixels)
        width, height = image.size
    finally:
        bpy.data.images.remove(image)
    return pixels.reshape(height, width, 4)[::-1, :, :3]


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    """A finished batch job: its folder (the .blend and its outputs), stdout and summary."""
    from testing import blender_scenes

    folder = tmp_path_factory.mktemp("job")
    blender_scenes.build("cornell", resolution=RES)
    bpy.ops.wm.save_as_mainfile(filepath=str(folder / "cornell.blend"))
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(ROOT / ".blender-user"))
    answer = subprocess.run([sys.executable, str(ROOT / "addon" / "batch.py"), str(folder / "cornell.blend"),
                             "--time", "1", "--out", str(folder / "out")],
                            capture_output=True, text=True, env=env, timeout=300, cwd=ROOT)
    assert answer.returncode == 0, answer.stdout[-3000:] + answer.stderr[-3000:]
    return {"out": folder / "out", "stdout": answer.stdout, "summary": pipeline.read_summary(folder / "out" / "summary.json")}


@pytest.mark.slow
def test_pngs_beside_the_exrs_are_listed_in_the_summary(job):
    files = job["summary"]["files"]
    for exr, png in (("a", "a_preview"), ("b", "b_preview"), ("weights", "weights_preview"), ("blended", "preview")):
        assert pathlib.Path(files[png]).stem == pathlib.Path(files[exr]).stem and files[png].endswith(".png")
        assert _read_png(job["out"] / files[png]).shape == (RES, RES, 3)


@pytest.mark.slow
def test_weights_png_holds_the_weights_untransformed(job):
    weights = read_exr(job["out"] / "weights.exr").channel("R")
    stored = _read_png(job["out"] / "weights.png")
    # Half a step of an 8-bit file at most (the file is 16-bit); an sRGB-encoded 0.5 would be 0.735.
    np.testing.assert_allclose(stored, np.repeat(weights[..., None], 3, axis=-1), atol=0.5 / 255 + 1e-6)
    assert weights.std() > 0  # not a constant map, so the comparison can see a transform


@pytest.mark.slow
def test_render_pngs_are_the_scenes_view_of_the_exrs(job, tmp_path):
    """Each render PNG is the EXR saved through the colour management of the job's scene."""
    bpy.ops.wm.open_mainfile(filepath=str(job["out"] / "cornell_blended.blend"))
    scene = bpy.context.scene
    assert scene.view_settings.view_transform == "AgX"  # the factory default the job saw
    for exr, png in (("A.exr", "A.png"), ("B.exr", "B.png"), ("blended.exr", "blended.png")):
        linear = rgb(read_exr(job["out"] / exr))
        images.write_png_view(tmp_path / png, linear, scene)
        np.testing.assert_array_equal(_read_png(job["out"] / png), _read_png(tmp_path / png))
        # Negative control: the plain sRGB encoding of the same EXR is another image.
        assert np.abs(_read_png(job["out"] / png) - _srgb(linear)).max() > 4 / 255


@pytest.fixture
def empty_scene():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    settings = scene.render.image_settings
    settings.file_format, settings.color_depth = "OPEN_EXR", "32"
    return scene


def test_view_png_follows_view_transform_and_exposure(empty_scene, tmp_path):
    ramp = np.linspace(0.0, 1.0, 8 * 32 * 3, dtype=np.float32).reshape(8, 32, 3)
    view = empty_scene.view_settings
    view.view_transform, view.look = "Standard", "None"
    images.write_png_view(tmp_path / "standard.png", ramp, empty_scene)
    standard = _read_png(tmp_path / "standard.png")
    # Standard is the sRGB transfer of the linear value; 8 bits round it by half a step.
    np.testing.assert_allclose(standard, _srgb(ramp), atol=0.5 / 255 + 1e-6)
    view.exposure = 1.0
    images.write_png_view(tmp_path / "exposed.png", ramp, empty_scene)
    np.testing.assert_allclose(_read_png(tmp_path / "exposed.png"), _srgb(2 * ramp), atol=0.5 / 255 + 1e-6)
    view.exposure = 0.0
    for transform in ("AgX", "Filmic"):
        view.view_transform = transform
        images.write_png_view(tmp_path / f"{transform}.png", ramp, empty_scene)
        assert np.abs(_read_png(tmp_path / f"{transform}.png") - standard).max() > 20 / 255, transform
    settings = empty_scene.render.image_settings  # the scene's own output settings are left as they were
    assert (settings.file_format, settings.color_depth) == ("OPEN_EXR", "32")


@pytest.mark.slow
def test_moved_blend_with_its_outputs_still_composites_the_blend(job, tmp_path):
    moved = tmp_path / "elsewhere" / "results"
    shutil.copytree(job["out"], moved)  # a copy: the module's other tests still read the original
    original = job["out"].rename(job["out"].with_name("gone"))
    try:
        bpy.ops.wm.open_mainfile(filepath=str(moved / "cornell_blended.blend"))
        scene = bpy.context.scene
        nodes = [node for node in scene.compositing_node_group.nodes if node.bl_idname == "CompositorNodeImage"]
        assert len(nodes) == 3
        for node in nodes:
            assert node.image.filepath.startswith("//")
            assert pathlib.Path(bpy.path.abspath(node.image.filepath)).parent == moved
            assert tuple(node.image.size) == (RES, RES) and node.image.has_data
        scene.render.filepath = str(tmp_path / "composited.exr")
        settings = scene.render.image_settings
        settings.file_format, settings.color_depth = "OPEN_EXR", "32"
        bpy.ops.render.render(write_still=True)
    finally:
        original.rename(job["out"])
    composited = rgb(read_exr(tmp_path / "composited.exr"))
    np.testing.assert_allclose(composited, rgb(read_exr(moved / "blended.exr")), rtol=1e-6, atol=1e-6)


@pytest.mark.slow
def test_progress_never_goes_back_and_moves_during_the_cycles_render(job):
    lines = [_LINE.match(line) for line in job["stdout"].splitlines()]
    progress = [(float(m.group(1)) / 100, m.group(2)) for m in lines if m]
    fractions = [fraction for fraction, _ in progress]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    # The Cycles render's span: from its step to the step after it (the Mitsuba render's start).
    first = next(i for i, (_, message) in enumerate(progress) if message.startswith("Cycles render"))
    after = next(i for i in range(first, len(progress)) if not progress[i][1].startswith("Cycles render"))
    start, end = progress[first][0], progress[after][0]
    during = {fraction for fraction, _ in progress[first:after] if start < fraction < end}
    assert len(during) >= 3, progress


def test_progress_reporter_never_reports_a_smaller_fraction():
    seen = []
    progress = pipeline.Progress(lambda fraction, message: seen.append(fraction))
    for fraction in (0.1, 0.5, 0.3, 0.6, 0.0):
        progress(fraction, "step")
    assert seen == [0.1, 0.5, 0.5, 0.6, 0.6]


def test_cycles_progress_is_the_share_done_while_its_status_goes_back(tmp_path):
    """A fixed-sample Cycles render in two halves reports an increasing share that ends at 1, while
    Blender's own status line drops back to sample 0 as each half ends (what the share corrects)."""
    from addon.cycles import _SAMPLE_RE, render_cycles
    from testing import blender_scenes

    scene = blender_scenes.build("cornell", resolution=RES)
    shares, status = [], []

    def on_stats(line):
        match = _SAMPLE_RE.search(str(line))
        if match:
            status.append(int(match.group(1)))

    bpy.app.handlers.render_stats.append(on_stats)
    try:
        info = render_cycles(scene, tmp_path / "c.exr", samples=16, variance=True, progress=shares.append)
    finally:
        bpy.app.handlers.render_stats.remove(on_stats)
    assert info["samples"] == 16
    assert all(a < b for a, b in zip(shares, shares[1:])) and shares[-1] == 1.0 and len(shares) >= 2
    assert any(b < a for a, b in zip(status, status[1:])), status  # negative control: the raw status goes back
