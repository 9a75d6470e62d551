"""Synthetic scenes end to end: the noise model, and forests judged on held-out scenes."""
import numpy as np
import pytest

from addon.core.features import luminance
from trainer.evaluate.loo import leave_one_out
from trainer.learn.train import forest_weights, train_forest
from trainer.data.synthetic import CAUSTIC, DIFFUSE, NOISE, SyntheticConfig, make_dataset, noisy_render, scene_contributions

E2E = SyntheticConfig(n_scenes=4, size=24, budgets=(1.0, 2.0, 4.0), runs=2, seed=11)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("e2e"), E2E)


def test_noise_is_unbiased_and_its_variance_falls_as_one_over_budget(rng):
    truth = {"LSDE": np.ones((200, 200, 3))}
    for budget in (1.0, 4.0):
        ratio = noisy_render(rng, truth, "a", budget)["LSDE"][..., 0]
        assert ratio.mean() == pytest.approx(1.0, abs=0.05)
        assert ratio.var() * budget == pytest.approx(NOISE["a"]["LSDE"] ** 2, rel=0.15)


def test_renders_are_the_sum_of_their_classes_and_scenes_have_black_pixels(dataset):
    capture = dataset.load(dataset.scenes[0], 1.0, 0)
    classes = sorted({n.rsplit(".", 1)[0] for n in capture.a.channels if n.startswith("class.")})
    total = sum(np.stack([capture.a.channels[f"{k}.{c}"] for c in "RGB"], -1) for k in classes)
    np.testing.assert_allclose(total, capture.rgb_a, rtol=1e-5, atol=1e-6)
    assert (luminance(capture.reference) == 0).any()
    assert np.isfinite(capture.rgb_a).all()


def test_forest_on_held_out_scenes_beats_the_average_and_never_loses_to_the_worse_algorithm(dataset):
    table = {}
    for r in leave_one_out(dataset, max_pixels_per_capture=2048):
        table.setdefault((r["scene"], r["budget"]), {})[r["method"]] = r["relmse"]
    for key, row in table.items():
        assert row["forest"] < row["average"], key
        if "a_full" in row:
            assert row["forest"] <= max(row["a_full"], row["b_full"]), key


def _dominated(columns, family, share=0.6):
    return sum(columns[f"class.{k}"] for k in family if f"class.{k}" in columns) > share


def test_learned_weights_lean_toward_the_algorithm_that_is_good_at_the_class(dataset):
    held_out, others = dataset.scenes[0], dataset.scenes[1:]
    forest, names = train_forest(dataset, others, 2048)
    caustic_w, diffuse_w = [], []
    for run in (0, 1):
        capture = dataset.load(held_out, 2.0, run)
        w = forest_weights(forest, names, capture)
        truth_like = capture.features()[0]
        caustic_w.append(w[_dominated(truth_like, CAUSTIC)])
        diffuse_w.append(w[_dominated(truth_like, DIFFUSE)])
    caustic_w, diffuse_w = np.concatenate(caustic_w), np.concatenate(diffuse_w)
    assert caustic_w.size > 10 and diffuse_w.size > 10
    assert caustic_w.mean() < 0.5 < diffuse_w.mean()   # A is noisy on caustics, B on diffuse light
    invalid = ~capture.features()[1]
    assert invalid.any() and np.all(forest_weights(forest, names, capture)[invalid] == 0.5)
