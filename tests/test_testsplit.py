"""The training set's random scenes and the untouched test split: the varied draws leave the plain
scene as it was and export; Cycles and Mitsuba agree on a scene with every varied feature; random
scenes are generated into a set and resumed without a render redone; the training command and
the trainer refuse the test seeds; the test-split evaluation scores exactly the model it is given.
"""

import json
import pathlib

import numpy as np
import pytest

import bpy
from addon.core.blend import blend, firefly_weights
from addon.core.model import Model, Tree, save_model
from addon.export import export_scene
from bench import testsplit
from blend_files import random_scene
from trainer.cli import main
from trainer.data import trainset
from trainer.data.synthetic import SyntheticConfig, make_dataset
from trainer.evaluate.records import errors
from testing.agreement import judge, render_both, summary

TINY = trainset.Config(resolution=12, budgets=(0.05, 0.1), runs=2, reference_time_s=0.1)
# Seed 165 draws every varied feature (Principled and material-board objects, a sphere light, a spot,
# the sky, a window with the sun through it, depth of field) and a light facing the camera, two
# mirrors and a glass pane, at 1e-3 scale: the agreement test's scene.
ALL_VARIED_SEED = 165


def _objects(scene):
    return {o.name: (o.type, tuple(round(v, 6) for v in o.location)) for o in scene.objects}


@pytest.mark.parametrize("seed", [1, 15, 24])
def test_varied_draws_leave_the_plain_and_hard_draws_as_they_were(seed):
    plain = random_scene.build(seed, 16, hard=True)
    hard, before = plain["autoblend_hard"], _objects(plain)
    varied = random_scene.training_scene(seed, 16)
    assert varied["autoblend_hard"] == hard and varied["autoblend_varied"]
    after = _objects(varied)
    assert {name: before[name] for name in before} == {name: after[name] for name in before}
    assert set(after) > set(before), "the varied features add objects (windows, sphere lights)"


def test_test_split_scenes_export_and_cover_every_varied_feature(tmp_path):
    drawn = []
    for seed in trainset.TEST_SEEDS:
        scene = random_scene.training_scene(seed, 16)
        export_scene(scene, bpy.context.evaluated_depsgraph_get(), tmp_path / f"pkg{seed}", 10)
        drawn += scene["autoblend_varied"].split(",")
    assert set(random_scene.VARIED_FEATURES) <= set(drawn)
    description = json.loads((tmp_path / f"pkg{trainset.TEST_SEEDS[0]}" / "scene.json").read_text())
    assert description["camera"]["resolution"] == [16, 16]


def test_a_rescaled_scene_keeps_its_suns_strength():
    """A sun's strength is irradiance: the same at any scale (scaled by 1e-6 with the other lights'
    powers, the sun of a 1e-3 scene was black)."""
    scene = random_scene.training_scene(ALL_VARIED_SEED, 16)
    assert "scale 0.001" in scene["autoblend_hard"]
    assert 1.0 <= bpy.data.objects["Sun"].data.energy <= 4.0, "the drawn 1-4 W/m^2"


@pytest.mark.slow
def test_cycles_and_mitsuba_agree_on_a_scene_with_every_varied_feature(tmp_path):
    """24x24 px, 6 Cycles runs of 32 spp against one Mitsuba render of 384 spp, path length 6, as the
    agreement fuzzing's test (tests/test_agreement_fuzz.py): a false failure has probability at
    most 1e-4; a 10% brighter Mitsuba image is the negative control."""
    scene = random_scene.training_scene(ALL_VARIED_SEED, 24)
    assert set(scene["autoblend_varied"].split(",")) == set(random_scene.VARIED_FEATURES)
    cycles, mitsuba = render_both(scene, tmp_path, 6, 32, 384, 6)
    judged = judge(cycles, mitsuba)
    assert judged["agree"], summary(judged)
    mean, variance, dof = mitsuba
    brighter = judge(cycles, (mean * 1.1, variance * 1.1 ** 2, dof))
    assert not brighter["agree"], summary(brighter)


# ---- the test split is refused for training ---------------------------------------------------

def test_training_command_refuses_test_seeds(tmp_path, capsys):
    assert main(["trainset", "--out", str(tmp_path / "set"), "--random-seeds", "995-1001"]) == 2
    message = capsys.readouterr().err
    assert "1000, 1001" in message and "test split" in message and "999" not in message
    assert not (tmp_path / "set").exists(), "refused before anything is built"
    # The negative control: seeds outside the split get past the check (to the missing folder).
    assert main(["trainset", "--out", str(tmp_path / "set"), "--blend-files", str(tmp_path / "none"),
                 "--random-seeds", "995-999"]) == 2
    assert "no .blend files" in capsys.readouterr().err


def test_training_on_a_set_holding_a_test_scene_is_refused(tmp_path):
    make_dataset(tmp_path, SyntheticConfig(n_scenes=2, size=8, budgets=(1.0, 2.0), runs=1, seed=1))
    (tmp_path / trainset.CONFIG_FILE).write_text(json.dumps(TINY.as_dict()))
    trainset.train_model(tmp_path, tmp_path / "ok.npz", max_pixels_per_capture=64)  # negative control
    index = json.loads((tmp_path / "index.json").read_text())
    first = sorted(index["scenes"])[0]
    index["scenes"][trainset.random_name(1007)] = index["scenes"].pop(first)
    (tmp_path / "index.json").write_text(json.dumps(index))
    with pytest.raises(trainset.TrainsetError, match="random_1007"):
        trainset.train_model(tmp_path, tmp_path / "model.npz", max_pixels_per_capture=64)
    assert not (tmp_path / "model.npz").exists()


# ---- random scenes in a set, and the test-split evaluation --------------------------------------

SPLIT_SEEDS = trainset.TEST_SEEDS[:2]


def _files(root):
    """Renders and generated .blend files (not the scene package, exported again on every build)."""
    return {p: p.stat().st_mtime_ns for p in sorted(pathlib.Path(root).rglob("*"))
            if p.is_file() and p.suffix in (".exr", ".blend") and "package" not in p.parts}


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    """A tiny test-split set of two seeds built, then built again (the resume)."""
    root = tmp_path_factory.mktemp("testsplit")
    first = trainset.build(root, {}, TINY, random_seeds=SPLIT_SEEDS)
    before = _files(root)
    trainset.build(root, {}, TINY, random_seeds=SPLIT_SEEDS)
    return root, first, before, _files(root)


@pytest.mark.slow
def test_random_scenes_are_generated_into_the_set_and_rendered(split):
    root, dataset, _, _ = split
    names = [trainset.random_name(seed) for seed in SPLIT_SEEDS]
    assert dataset.scenes == sorted(names) and dataset.algorithms == {"a": "cycles", "b": "sppm"}
    for name in names:
        assert (root / trainset.WORK / name / "scene.blend").is_file()
        capture = dataset.load(name, TINY.budgets[-1], TINY.runs - 1)
        assert capture.a.size == (TINY.resolution, TINY.resolution) == capture.b.size
        assert capture.a.header["source"] == "cycles" and capture.b.header["algorithm"] == "sppm"


@pytest.mark.slow
def test_rebuilding_the_random_scenes_renders_and_generates_nothing(split):
    _, _, before, after = split
    assert after == before and any(p.suffix == ".blend" for p in before)


def _constant_model(path, weight, dataset):
    """A one-leaf model predicting ``weight`` everywhere, for the set's pair."""
    tree = Tree(feature=[-1], threshold=[0.0], left=[-1], right=[-1], value=[weight])
    save_model(path, Model(["class.LE"], [tree], {"algorithms": dataset.algorithms}))
    return path


@pytest.mark.slow
def test_test_split_scores_the_given_model(split, tmp_path, capsys):
    """A model predicting a constant c is the blend of c, after the firefly rule the product applies
    (``firefly_weights``), whose error the test recomputes: c = 0.5 is the average but where one
    render has a firefly, c = 1 is A alone but where A has one."""
    root, dataset, _, _ = split
    for c in (0.5, 1.0):
        figures = {f["name"]: f["value"] for f in
                   testsplit.evaluate(_constant_model(tmp_path / f"c{c}.npz", c, dataset), root, TINY, SPLIT_SEEDS)}
        assert set(figures) == {"test_scenes_blend_lt_average", "test_scenes_blend_le_worse",
                                "test_scenes_blend_lt_better_fulltime", "test_median_blend_over_average",
                                "test_median_blend_over_expected_optimal", "test_scenes"}
        assert figures["test_scenes"] == 2
        ratios = []
        for scene in dataset.scenes:
            logs = []
            for budget in dataset.budgets(scene):
                captures = [dataset.load(scene, budget, run) for run in dataset.runs(scene, budget)]
                blended = []
                for capture in captures:
                    valid = capture.features()[1]
                    w = firefly_weights(np.where(valid, c, 0.5).astype(np.float32), capture.rgb_a, capture.rgb_b, valid)
                    blended.append(errors(blend(w, capture.rgb_a, capture.rgb_b), capture.reference)[1])
                average = np.mean([errors(0.5 * (c_.rgb_a + c_.rgb_b), c_.reference)[1] for c_ in captures])
                logs.append(np.log(np.mean(blended) / average))
            ratios.append(np.exp(np.mean(logs)))
        assert figures["test_median_blend_over_average"] == pytest.approx(np.median(ratios), rel=1e-6)
        assert figures["test_scenes_blend_lt_average"] == np.mean(np.array(ratios) < 1)
    assert "== test split" in capsys.readouterr().out


def test_a_model_of_another_pair_is_refused(tmp_path):
    dataset = make_dataset(tmp_path / "set", SyntheticConfig(n_scenes=1, size=8, budgets=(1.0,), runs=1, seed=2))
    tree = Tree(feature=[-1], threshold=[0.0], left=[-1], right=[-1], value=[0.5])
    save_model(tmp_path / "m.npz", Model(["class.LE"], [tree], {"algorithms": {"a": "sppm", "b": "lux_bdpt"}}))
    from trainer.evaluate.final import model_errors
    with pytest.raises(ValueError, match="lux_bdpt"):
        model_errors(dataset, tmp_path / "m.npz")


def test_random_seed_ranges_parse_and_reject_backward_ranges():
    import argparse
    from trainer.cli import seed_ranges
    assert seed_ranges("0-2,5,4-4") == [0, 1, 2, 4, 5]
    for bad in ("5-3", "a-b", "-1", "1,,2"):
        with pytest.raises(argparse.ArgumentTypeError):
            seed_ranges(bad)
