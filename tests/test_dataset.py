"""Dataset layout: writing, loading with checks, clear errors naming the file, training samples."""
import json

import numpy as np
import pytest

from addon.core.blend import optimal_weights, weight_defined
from addon.core.features import luminance
from trainer.data.dataset import (INDEX, RELMSE_EPSILON, Dataset, DatasetError, DatasetWriter, _training_columns,
                             sample_weights, training_set)
from trainer.data.exr import read_exr, write_exr
from trainer.data.synthetic import SyntheticConfig, make_dataset

TINY = SyntheticConfig(n_scenes=2, size=12, budgets=(1.0, 2.0), runs=2)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("tiny"), TINY)


def test_layout_and_index_round_trip(tiny):
    assert tiny.scenes == ["synthetic00", "synthetic01"]
    assert tiny.budgets("synthetic00") == [1.0, 2.0]
    assert tiny.runs("synthetic00", 2.0) == [0, 1]
    assert (tiny.root / "synthetic01/budget_2/run_1/b.exr").is_file()
    capture = tiny.load("synthetic01", 2.0, 1)
    assert capture.reference.shape == capture.rgb_a.shape == capture.rgb_b.shape == (12, 12, 3)
    assert capture.a.header["render_time"] == pytest.approx(2.0)
    assert len(list(tiny.captures())) == 2 * 2 * 2


def test_training_set_samples_valid_pixels_with_a_cap(tiny):
    full = training_set(tiny, max_pixels_per_capture=10 ** 6)
    capped = training_set(tiny, max_pixels_per_capture=20)
    assert capped.X.shape == (8 * 20, len(capped.feature_names))
    assert full.X.shape[0] > capped.X.shape[0]
    assert full.X.dtype == np.float32 and full.y.dtype == np.float64 and np.isfinite(full.y).all()
    assert np.any(full.y < 0) or np.any(full.y > 1), "the targets are the unclamped ratios"
    classes = [i for i, name in enumerate(full.feature_names) if name.startswith("class.")]
    np.testing.assert_allclose(full.X[:, classes].sum(axis=1), 1.0, rtol=1e-5)    # only pixels with features
    assert full.feature_names == sorted(full.feature_names)
    assert {name.split(".")[0] for name in full.feature_names} == {"class", "agg", "pair"}
    one = training_set(tiny, ["synthetic00"], max_pixels_per_capture=20)
    assert one.X.shape[0] == 4 * 20


def test_training_weights_are_the_relmse_cost_of_a_wrong_weight(tiny):
    """Each sample weighs what a wrong weight costs, and its target is the unclamped ratio
    (I - Ib) / (Ia - Ib), whose clamp is w_opt (the exact leaf target, trainer/learn/forest.py)."""
    samples = training_set(tiny, max_pixels_per_capture=10 ** 6)
    expected, targets, optimal = [], [], []
    for capture in tiny.captures():
        _, valid = capture.features()
        usable = valid & weight_defined(capture.reference, capture.rgb_a, capture.rgb_b)
        ya, yb, y = (luminance(x)[usable] for x in (capture.rgb_a, capture.rgb_b, capture.reference))
        optimal.append(optimal_weights(capture.reference, capture.rgb_a, capture.rgb_b)[usable])
        expected.append((ya - yb) ** 2 / (y ** 2 + RELMSE_EPSILON))
        targets.append((y - yb) / (ya - yb))
    np.testing.assert_allclose(samples.weight, np.concatenate(expected), rtol=1e-9)
    np.testing.assert_allclose(samples.y, np.concatenate(targets), rtol=1e-9)
    np.testing.assert_allclose(np.clip(samples.y, 0, 1), np.concatenate(optimal), rtol=1e-9, atol=1e-12)
    assert samples.weight.shape == samples.y.shape and np.all(samples.weight > 0)


def test_sample_weights_of_stiff_pixels():
    grey = lambda *y: np.repeat(np.array(y, dtype=np.float64)[:, None], 3, axis=1)
    I, a, b = grey(1.0, 0.0, 1e30, 1.0), grey(3.0, 0.5, 2e30, 1e200), grey(1.0, 0.5, 1e30, 0.0)
    weight = sample_weights(I, a, b)
    assert weight[0] == pytest.approx(4 / (1 + RELMSE_EPSILON))
    assert weight[1] == 0.0                         # Ia == Ib: the choice costs nothing
    assert weight[2] == pytest.approx(1.0)          # 1e30 stays finite
    assert weight[3] == np.inf                      # overflow: training_set leaves the pixel out


def test_rare_classes_are_dropped_but_other_families_kept():
    rare, common = np.zeros(1000, np.float32), np.full(1000, 0.5, np.float32)
    rare[0] = 0.05                                   # mean share 5e-5 < 1e-4
    columns = [{"class.LDE": common, "class.LSDSE": rare, "agg.caustic": rare, "pair.contrast": rare,
                "class.LSE": np.zeros(1000, np.float32)}]
    assert _training_columns(columns, 1e-4) == ["agg.caustic", "class.LDE", "pair.contrast"]
    assert _training_columns(columns, 1e-5) == ["agg.caustic", "class.LDE", "class.LSDSE", "pair.contrast"]


def _copy(tiny, tmp_path):
    import shutil
    root = tmp_path / "copy"
    shutil.copytree(tiny.root, root)
    return root


def test_missing_and_unreadable_files_are_named(tiny, tmp_path):
    root = _copy(tiny, tmp_path)
    (root / "synthetic00/budget_1/run_0/a.exr").unlink()
    (root / "synthetic00/budget_1/run_1/b.exr").write_text("garbage")
    dataset = Dataset.open(root)
    with pytest.raises(DatasetError, match="budget_1/run_0/a.exr: no such"):
        dataset.load("synthetic00", 1.0, 0)
    with pytest.raises(DatasetError, match="budget_1/run_1/b.exr: not an OpenEXR"):
        dataset.load("synthetic00", 1.0, 1)
    with pytest.raises(DatasetError, match="no render at budget 4, run 0"):
        dataset.load("synthetic00", 4.0, 0)
    with pytest.raises(DatasetError, match="no scene 'nope'"):
        dataset.load("nope", 1.0, 0)


def test_mismatched_resolution_and_missing_channels_are_named(tiny, tmp_path):
    root = _copy(tiny, tmp_path)
    a = root / "synthetic01/budget_2/run_0/a.exr"
    write_exr(a, {c: np.zeros((6, 12)) for c in "RGB"}, {"render_time": 2.0})
    b = root / "synthetic01/budget_2/run_0/b.exr"
    image = read_exr(b)
    write_exr(b, {k: v for k, v in image.channels.items() if k != "G"}, {"render_time": 2.0})
    dataset = Dataset.open(root)
    with pytest.raises(DatasetError, match="run_0/a.exr: 12x6 but the reference is 12x12"):
        dataset.load("synthetic01", 2.0, 0)
    write_exr(a, {c: np.zeros((12, 12)) for c in "RGB"})
    with pytest.raises(DatasetError, match="run_0/a.exr: header has no numeric 'render_time'"):
        dataset.load("synthetic01", 2.0, 0)
    write_exr(a, {c: np.zeros((12, 12)) for c in "RGB"}, {"render_time": 2.0})
    with pytest.raises(DatasetError, match="run_0/b.exr: missing channel"):
        dataset.load("synthetic01", 2.0, 0)


@pytest.mark.parametrize("index, message", [
    ("{", "not valid JSON"),
    ('{"format": "other", "version": 1}', "not an autoblend-dataset"),
    ('{"format": "autoblend-dataset", "version": 1, "algorithms": {}, '
     '"scenes": {"s": {"reference": "../outside.exr"}}}', "inside the dataset"),
    ('{"format": "autoblend-dataset", "version": 1, "algorithms": {}, '
     '"scenes": {"s": {"reference": "s/r.exr", "renders": [{"budget": "1", "run": 0}]}}}', "numeric budget"),
])
def test_bad_index_is_named(tmp_path, index, message):
    (tmp_path / INDEX).write_text(index)
    with pytest.raises(DatasetError, match=message):
        Dataset.open(tmp_path)


def test_missing_index(tmp_path):
    with pytest.raises(DatasetError, match="index.json: no dataset index"):
        Dataset.open(tmp_path)


def test_writer_writes_the_index_last_and_atomically(tmp_path):
    writer = DatasetWriter(tmp_path, {"a": "x", "b": "y"})
    channels = {c: np.ones((4, 4)) for c in "RGB"}
    writer.add_reference("s", channels)
    writer.add_render("s", 0.5, 0, {"a": (channels, {"render_time": 0.5}), "b": (channels, {"render_time": 0.5})})
    assert not (tmp_path / INDEX).exists()
    dataset = writer.finish()
    assert json.loads((tmp_path / INDEX).read_text())["scenes"]["s"]["renders"][0]["a"] == "s/budget_0.5/run_0/a.exr"
    assert dataset.budgets("s") == [0.5]
    assert not list(tmp_path.glob(".*.tmp"))
