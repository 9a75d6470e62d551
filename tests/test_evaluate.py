"""Leave-one-scene-out evaluation: error definitions, budget pairing, baselines and output files."""
import csv
import json

import numpy as np
import pytest

from trainer.data.dataset import DatasetError, DatasetWriter
from trainer.evaluate.loo import leave_one_out
from trainer.evaluate.records import METHODS, errors, scaled, scene_errors
from trainer.evaluate.report import format_table, write_results
from trainer.learn.train import train_forest
from trainer.data.synthetic import SyntheticConfig, make_dataset, noisy_render, scene_contributions, to_channels

SMALL = SyntheticConfig(n_scenes=3, size=16, budgets=(1.0, 2.0, 4.0), runs=2, seed=5)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("small"), SMALL)


@pytest.fixture(scope="module")
def records(small):
    return leave_one_out(small, max_pixels_per_capture=1024)


def test_errors_definitions(rng):
    I = rng.random((8, 8, 3)) + 0.1
    assert errors(I, I) == (0.0, 0.0)
    x = I + 0.5
    rmse, relmse = errors(x, I)
    assert rmse == pytest.approx(0.5)
    assert relmse == pytest.approx(np.mean(0.25 / (I ** 2 + 1e-2)))
    assert errors(2 * x, I)[0] > rmse
    broken = x.copy()
    broken[0, 0, 0] = np.nan
    assert errors(broken, I) == (np.inf, np.inf)
    no_reference = I.copy()
    no_reference[0, 0, 0] = np.inf
    assert np.isfinite(errors(x, no_reference)).all()
    assert errors(np.full((2, 2, 3), 1e30), np.zeros((2, 2, 3)))[0] == pytest.approx(1e30)


def test_every_method_at_every_budget_with_full_time_only_where_2T_exists(small, records):
    keys = {(r["scene"], r["budget"], r["method"]) for r in records}
    for scene in small.scenes:
        for budget in (1.0, 2.0, 4.0):
            for method in ("average", "inverse_variance", "forest", "oracle"):
                assert (scene, budget, method) in keys
            for method in ("a_full", "b_full"):
                assert ((scene, budget, method) in keys) == (budget in (1.0, 2.0))
    assert all(r["total_time"] == 2 * r["budget"] and r["runs"] == 2 for r in records)


def test_oracle_and_forest_beat_the_average(records):
    for row in scaled(records).values():
        assert row["oracle"] < 1.0 and row["forest"] < 1.0


def test_inverse_variance_uses_variance_channels_when_present_and_needs_runs_otherwise(tmp_path, small):
    forest, names = train_forest(small, small.scenes, 512)
    writer = DatasetWriter(tmp_path / "one-run", {"a": "x", "b": "y"})
    rng = np.random.default_rng(0)
    truth = scene_contributions(rng, 12)
    writer.add_reference("s", to_channels(truth, with_classes=False))
    writer.add_reference("v", to_channels(truth, with_classes=False))
    for scene in ("s", "v"):
        renders = {}
        for g in ("a", "b"):
            channels = to_channels(noisy_render(rng, truth, g, 1.0))
            if scene == "v":   # A claims tiny variance, B huge: the weights must go all to A
                channels.update({f"variance.{c}": np.full((12, 12), 1e-6 if g == "a" else 1e6) for c in "RGB"})
            renders[g] = (channels, {"render_time": 1.0})
        writer.add_render(scene, 1.0, 0, renders)
    dataset = writer.finish()
    assert "inverse_variance" not in {r["method"] for r in scene_errors(dataset, "s", forest, names)}
    by_method = {r["method"]: r for r in scene_errors(dataset, "v", forest, names)}
    capture = dataset.load("v", 1.0, 0)
    assert by_method["inverse_variance"]["rmse"] == pytest.approx(errors(capture.rgb_a, capture.reference)[0], rel=1e-4)


def test_leave_one_out_needs_two_scenes(tmp_path):
    with pytest.raises(DatasetError, match="2\\+ scenes"):
        leave_one_out(make_dataset(tmp_path, SyntheticConfig(n_scenes=1, size=8, budgets=(1.0,), runs=1)))


def test_results_are_written_as_csv_json_and_png(records, tmp_path):
    write_results(records, tmp_path / "out")
    with open(tmp_path / "out/errors.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(records)
    assert {r["method"] for r in rows} == set(METHODS)
    assert json.loads((tmp_path / "out/errors.json").read_text())["records"] == records
    for name in ("errors.png", "scaled.png"):
        assert (tmp_path / "out" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list((tmp_path / "out").glob(".*"))
    table = format_table(records)
    assert "synthetic02" in table and "median forest / average" in table


def test_leave_one_out_of_some_scenes_trained_on_others(small):
    """Held-out scenes give the only records; the training pool changes the forests (its negative
    control: the same held-out scene with the whole set as pool gives other forest errors)."""
    first, second, third = small.scenes
    some = leave_one_out(small, 256, held_out_scenes=[first])
    assert {r["scene"] for r in some} == {first}
    narrow = leave_one_out(small, 256, held_out_scenes=[first], training_scenes=[first, second])
    assert {r["scene"] for r in narrow} == {first}
    forest = lambda records: [r["relmse"] for r in records if r["method"] == "forest"]
    assert forest(narrow) != forest(some)
    baseline = lambda records: [r["relmse"] for r in records if r["method"] == "average"]
    assert baseline(narrow) == baseline(some)
    with pytest.raises(DatasetError, match="no_such_scene"):
        leave_one_out(small, 256, held_out_scenes=["no_such_scene"])
