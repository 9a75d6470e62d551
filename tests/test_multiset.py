"""Training from several sets at once (issue 12: the same scenes at several resolutions): one set
through ``Sets`` is the set itself; a scene is one scene in every set, so leave-one-scene-out holds it
out of all of them; no capture gives more samples than the smallest capture has pixels; the model
records every set; the bench's 256x256 leave-one-out on two real tiny sets (8x8 and 16x16)."""

import json

import numpy as np
import pytest

from addon.core.model import load_model
from bench import loo as bench_loo
from trainer.data import trainset
from trainer.data.dataset import Dataset, DatasetError, training_set
from trainer.data.synthetic import SyntheticConfig, make_dataset
from trainer.evaluate.loo import leave_one_out
from trainer.evaluate.records import scene_errors
from trainer.learn.train import Sets, pixels_per_capture, train_and_save, train_forest

# Same scene names (synthetic00..) at two sizes; the 16x16 set holds fewer scenes, so one scene is
# only in the small set.
SMALL = SyntheticConfig(n_scenes=3, size=8, budgets=(1.0, 2.0), runs=2, seed=3)
LARGE = SyntheticConfig(n_scenes=2, size=16, budgets=(2.0, 4.0), runs=2, seed=4)


@pytest.fixture(scope="module")
def sets(tmp_path_factory):
    root = tmp_path_factory.mktemp("multiset")
    return make_dataset(root / "small", SMALL), make_dataset(root / "large", LARGE)


def _forest_errors(records):
    return [r["relmse"] for r in records if r["method"] == "forest"]


def test_one_set_through_sets_gives_the_sets_own_samples(sets):
    small, _ = sets
    alone, through = training_set(small, None, 40, 0), training_set(Sets([small]), None, 40, 0)
    assert through.feature_names == alone.feature_names
    for name in ("X", "y", "weight"):
        np.testing.assert_array_equal(getattr(through, name), getattr(alone, name))


def test_a_scene_gives_the_captures_of_every_set_holding_it(sets):
    small, large = sets
    both = Sets([small, large])
    assert both.scenes == small.scenes and set(large.scenes) < set(small.scenes)
    shared, only_small = large.scenes[0], sorted(set(small.scenes) - set(large.scenes))[0]
    sizes = [c.reference.shape[:2] for c in both.captures([shared])]
    assert sizes == [(8, 8)] * 4 + [(16, 16)] * 4
    assert [c.reference.shape[:2] for c in both.captures([only_small])] == [(8, 8)] * 4
    assert both.budgets(shared) == [1.0, 2.0, 4.0]
    with pytest.raises(DatasetError, match="no_such_scene"):
        list(both.captures(["no_such_scene"]))


def test_no_capture_gives_more_samples_than_the_smallest_has_pixels(sets):
    small, large = sets
    both = Sets([small, large])
    assert pixels_per_capture(both, both.scenes, 4096) == 8 * 8
    assert pixels_per_capture(both, both.scenes, 10) == 10
    assert pixels_per_capture(Sets([large]), large.scenes, 4096) == 16 * 16   # one resolution: the cap alone
    # Every 16x16 capture is cut to at most 64 samples, the 8x8 ones give what they have.
    n = len(training_set(both, None, pixels_per_capture(both, both.scenes, 4096), 0).y)
    each = [len(training_set(dataset, None, 64, 0).y) for dataset in sets]
    assert n == sum(each) and len(training_set(large, None, 4096, 0).y) > each[1]


def test_leave_one_out_holds_the_scene_out_of_every_set(sets):
    """The forest of a held-out scene is the one trained on the other scenes of both sets; the
    negative control, a forest that also saw the held-out scene, gives other errors."""
    small, large = sets
    held_out = large.scenes[0]
    records = leave_one_out(small, 64, held_out_scenes=[held_out], also_train_on=[large])
    assert {r["scene"] for r in records} == {held_out}
    both = Sets([small, large])
    others = [s for s in both.scenes if s != held_out]
    expected = scene_errors(small, held_out, *train_forest(both, others, 64))
    assert _forest_errors(records) == _forest_errors(expected)
    leaked = scene_errors(small, held_out, *train_forest(both, both.scenes, 64))
    assert _forest_errors(leaked) != _forest_errors(records)
    # The second set changes the forests: without it the same held-out scene scores otherwise.
    alone = leave_one_out(small, 64, held_out_scenes=[held_out])
    assert _forest_errors(alone) != _forest_errors(records)


def test_sets_of_different_pairs_are_refused(sets, tmp_path):
    small, _ = sets
    other = make_dataset(tmp_path / "other", SyntheticConfig(n_scenes=2, size=8, budgets=(1.0,), runs=1, seed=6))
    index = json.loads((other.root / "index.json").read_text())
    index["algorithms"] = {"a": "sppm", "b": "lux_bdpt"}
    (other.root / "index.json").write_text(json.dumps(index))
    with pytest.raises(DatasetError, match="lux_bdpt"):
        train_forest([small, Dataset.open(other.root)], small.scenes, 64)


def test_model_of_several_sets_records_them_all(sets, tmp_path):
    small, large = sets
    record = train_and_save([small.root, large.root], tmp_path / "m.npz", max_pixels_per_capture=4096)
    metadata = load_model(tmp_path / "m.npz").metadata
    assert metadata["dataset"] == [str(small.root), str(large.root)] == record["dataset"]
    assert metadata["scenes"] == small.scenes
    assert metadata["budgets"][large.scenes[0]] == [1.0, 2.0, 4.0]
    assert metadata["budgets"][sorted(set(small.scenes) - set(large.scenes))[0]] == [1.0, 2.0]
    assert (metadata["max_pixels_per_capture"], metadata["pixels_per_capture"]) == (4096, 64)
    one = train_and_save(small.root, tmp_path / "one.npz", max_pixels_per_capture=4096)
    assert one["dataset"] == str(small.root) and one["pixels_per_capture"] == 64


# ---- two real tiny sets: the 256x256 leave-one-out's plumbing ---------------------------------

SCENES = ("cornell_diffuse", "caustic_sphere")
# Plumbing, not image quality: the shortest budgets that still double (the "full time" needs 2T).
LOW = trainset.Config(resolution=8, budgets=(0.05, 0.1), runs=2, reference_time_s=0.1)
HIGH = trainset.Config(resolution=16, budgets=(0.1, 0.2), runs=2, reference_time_s=0.2)


@pytest.fixture(scope="module")
def real(tmp_path_factory):
    root = tmp_path_factory.mktemp("real")
    files = {name: trainset.blend_scenes()[name] for name in SCENES}
    return trainset.build(root / "low", files, LOW), trainset.build(root / "high", files, HIGH)


@pytest.mark.slow
def test_a_model_trained_on_two_real_sets_records_both_settings(real, tmp_path):
    low, high = real
    trainset.train_model([low.root, high.root], tmp_path / "model.npz", max_pixels_per_capture=4096)
    metadata = load_model(tmp_path / "model.npz").metadata
    assert metadata["trainset"] == [LOW.as_dict(), HIGH.as_dict()]
    assert metadata["scenes"] == sorted(SCENES) and metadata["pixels_per_capture"] == 8 * 8
    assert metadata["budgets"][SCENES[0]] == [0.05, 0.1, 0.2]
    assert (tmp_path / "model.npz").stat().st_size < 100_000


@pytest.mark.slow
def test_a_built_set_is_opened_only_with_its_settings_and_every_scene(real, tmp_path):
    low, _ = real
    assert trainset.open_built(low.root, LOW, SCENES).scenes == sorted(SCENES)
    assert trainset.open_built(low.root, LOW, SCENES[:1]) is not None
    assert trainset.open_built(low.root, HIGH, SCENES) is None
    assert trainset.open_built(low.root, LOW, [*SCENES, "glass_torus"]) is None
    assert trainset.open_built(tmp_path / "none", LOW, SCENES) is None


@pytest.mark.slow
def test_a_test_scene_in_any_of_the_sets_is_refused(real, tmp_path):
    low, high = real
    index = json.loads((high.root / "index.json").read_text())
    index["scenes"][trainset.random_name(1003)] = index["scenes"][SCENES[0]]
    copy = tmp_path / "high"
    copy.mkdir()
    (copy / "index.json").write_text(json.dumps(index))
    (copy / trainset.CONFIG_FILE).write_text(json.dumps(HIGH.as_dict()))
    with pytest.raises(trainset.TrainsetError, match="random_1003"):
        trainset.train_model([low.root, copy], tmp_path / "model.npz")
    assert not (tmp_path / "model.npz").exists()


LOO_FIGURES = ("loo_scenes_blend_lt_average", "loo_scenes_blend_le_worse", "loo_scenes_blend_lt_better_fulltime",
               "loo_median_blend_over_average", "loo_median_blend_over_expected_optimal", "train_s")


@pytest.mark.slow
def test_bench_prints_the_256_figures_when_both_sets_exist(real, monkeypatch, capsys, tmp_path):
    low, high = real
    monkeypatch.setenv("AUTOBLEND_MANYSCENES", str(tmp_path / "none"))
    monkeypatch.setenv("AUTOBLEND_BUNDLED256", str(high.root))
    assert bench_loo.run_high_resolution() == []
    assert "no 256x256 leave-one-out" in capsys.readouterr().err
    monkeypatch.setenv("AUTOBLEND_MANYSCENES", str(low.root))
    monkeypatch.setenv("AUTOBLEND_CROPS720", str(tmp_path / "no-crops"))
    figures = {f["name"]: f["value"] for f in bench_loo.run_high_resolution()}
    assert set(figures) == {name + "_256" for name in LOO_FIGURES}
    captured = capsys.readouterr()
    assert "no 720p-crop leave-one-out" in captured.err and "held out of" in captured.out
    assert all(0 <= figures[k] <= 1 for k in figures if k.startswith("loo_scenes_blend"))
    assert figures["train_s_256"] > 0
    records = json.loads((high.root / "results" / "errors.json").read_text())["records"]
    assert {r["scene"] for r in records} == set(SCENES)
