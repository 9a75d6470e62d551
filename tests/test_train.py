"""``train_and_save`` on a tiny synthetic dataset: the sample-weight cap and the effective sample size
it records in the model and prints in the training log."""
import re

import numpy as np
import pytest

from addon.core.model import load_model
from trainer.data.dataset import Dataset, training_set
from trainer.data.synthetic import SyntheticConfig, make_dataset
from trainer.learn.forest import cap_weights, weight_summary
from trainer.learn.train import WEIGHT_CAP, train_and_save

TINY = SyntheticConfig(n_scenes=2, size=16, budgets=(1.0, 2.0), runs=2, seed=5)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("train"), TINY)


@pytest.mark.parametrize("weight_cap", [WEIGHT_CAP, 0.9, 1.0])
def test_model_and_log_record_the_effective_sample_size_before_and_after_the_cap(tiny, tmp_path, capsys,
                                                                                 weight_cap):
    out = tmp_path / "model.npz"
    train_and_save(tiny.root, out, max_pixels_per_capture=256, seed=0, weight_cap=weight_cap)
    recorded = load_model(out).metadata["forest"]
    raw = training_set(Dataset.open(tiny.root), max_pixels_per_capture=256, seed=0).weight
    capped = cap_weights(raw, weight_cap)
    assert recorded["weight_cap"] == weight_cap
    assert recorded["sample_weights"]["before"] == pytest.approx(weight_summary(raw))
    assert recorded["sample_weights"]["after"] == pytest.approx(weight_summary(capped))
    before, after = (recorded["sample_weights"][k]["effective_sample_fraction"] for k in ("before", "after"))
    if weight_cap < 1.0:
        assert before < after
    else:   # the negative control: no cap, nothing changes
        assert before == after
    log = capsys.readouterr().err
    n = len(raw)
    match = re.search(rf"sample weights capped at the {weight_cap:g} quantile .*: effective sample size "
                      rf"(\d+) -> (\d+) of {n}, heaviest 1% carry (\d+)% -> (\d+)%", log)
    assert match, log
    assert [int(match[1]), int(match[2])] == [round(before * n), round(after * n)]
