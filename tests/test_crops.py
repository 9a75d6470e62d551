"""Training captures as crops of a production frame (``trainset.Config(frame=...)``): real Cycles
(bpy subprocess) and SPPM on a bundled scene, a 16x16 crop of a 48x32 frame.  Each render is the
work the whole frame gets in its budget, from rates measured on the whole frame (``rates.json``);
the headers keep the budget; a resume renders nothing; the crop is Blender's centred render border
(that Cycles and Mitsuba render the same pixels of a border is tests/test_camera_border_ortho.py's)."""

import json

import pytest

from trainer.data import trainset
from trainer.data.dataset import render_path
from trainer.data.exr import read_exr, rgb

pytestmark = pytest.mark.slow
CROPS = trainset.Config(resolution=16, budgets=(0.2, 0.4), runs=1, reference_time_s=0.5, frame=(48, 32))
SCENE = "cornell_diffuse"


@pytest.fixture(scope="module")
def crops(tmp_path_factory):
    root = tmp_path_factory.mktemp("crops")
    files = {SCENE: trainset.blend_scenes()[SCENE]}
    return root, files, trainset.build(root, files, CROPS)


def test_each_render_is_the_frames_work_in_its_budget(crops):
    root, _, _ = crops
    rates = json.loads((root / trainset.WORK / SCENE / "rates.json").read_text())
    assert rates["frame"] == [48, 32] and rates["guiding"] is False and rates["cycles"] > 0 and rates["sppm"] > 0
    for budget in CROPS.budgets:
        for key, rate in (("a", rates["cycles"]), ("b", rates["sppm"])):
            header = read_exr(root / render_path(SCENE, budget, 0, key)).header
            assert header["budget_s"] == pytest.approx(budget)
            assert header["samples"] == max(1, int(budget / rate)), (key, budget, header)
    assert json.loads((root / trainset.CONFIG_FILE).read_text())["frame"] == [48, 32]


def test_the_crop_is_the_centred_square_in_both_renderers(crops):
    root, _, _ = crops
    package = json.loads((root / trainset.WORK / SCENE / "package" / "scene.json").read_text())
    assert package["camera"]["resolution"] == [48, 32] and package["camera"]["crop"] == [16, 8, 16, 16]
    full = json.loads((root / trainset.WORK / SCENE / "package_full" / "scene.json").read_text())
    assert "crop" not in full["camera"]
    for key in ("a", "b"):
        assert rgb(read_exr(root / render_path(SCENE, CROPS.budgets[-1], 0, key))).shape == (16, 16, 3)


def test_a_resume_renders_nothing(crops):
    root, files, _ = crops
    before = {p: p.stat().st_mtime_ns for p in root.glob("*/**/*.exr") if trainset.WORK not in p.parts}
    trainset.build(root, files, CROPS)
    assert {p: p.stat().st_mtime_ns for p in before} == before


def test_a_frame_smaller_than_its_crop_is_refused():
    with pytest.raises(ValueError, match="frame must be"):
        trainset.Config(resolution=64, frame=(48, 32))
