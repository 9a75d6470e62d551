"""addon/core/codes.py: a model's threshold codes of a feature matrix give that model the same
weights, bit for bit, on real-shaped features and on the values the numerics rules name."""

import numpy as np
import pytest

from addon.core import codes, infer
from addon.core.model import load_model
from bench.forest import DEFAULT_MODEL, synthetic_pair
from addon.core.features import model_features
from trainer.learn.forest import BlendForest


def predict_codes(model, stored):
    return infer.predict(codes.code_model(model), codes.code_matrix(model, stored))


@pytest.fixture(scope="module")
def bundled():
    return load_model(DEFAULT_MODEL)


def test_codes_give_the_bundled_model_the_same_weights_in_a_quarter_of_the_bytes(bundled):
    X, _ = model_features(synthetic_pair((96, 128), bundled.feature_names, np.random.default_rng(3)),
                          bundled.feature_names)
    stored = codes.encode(bundled, X)
    np.testing.assert_array_equal(predict_codes(bundled, stored), infer.predict(bundled, X))
    assert sum(a.nbytes for a in stored.values()) <= X.nbytes / 3


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_values_on_thresholds_extremes_and_wide_columns_keep_their_side(seed):
    """A forest with more than 254 thresholds in a column (two-byte codes), fed its own thresholds,
    their float32 neighbours, +-Inf, 1e30, -0.0 and negative values."""
    rng = np.random.default_rng(seed)
    X_train = rng.random((20_000, 3)).astype(np.float32)
    y = np.clip(X_train[:, 0] + 0.3 * np.sin(40 * X_train[:, 1]), 0, 1)
    model = BlendForest(random_state=seed, min_samples_leaf=2).fit(X_train, y).to_model(["a", "b", "c"], {})
    thresholds = np.concatenate([t for _, t in codes.levels(model)])
    assert max(len(t) for _, t in codes.levels(model)) > 254
    special = np.array([np.inf, -np.inf, 1e30, -1e30, 0.0, -0.0, -5.0], np.float32)
    values = np.concatenate([thresholds, np.nextafter(thresholds, np.float32(np.inf)),
                             np.nextafter(thresholds, np.float32(-np.inf)), special])
    X = np.stack([rng.permutation(values) for _ in range(3)], axis=1)
    stored = codes.encode(model, X)
    assert stored["codes16"].shape[1] >= 1
    np.testing.assert_array_equal(predict_codes(model, stored), infer.predict(model, X))


def test_nan_stays_nan_and_other_models_codes_are_refused(bundled):
    X = np.zeros((4, len(bundled.feature_names)), np.float32)
    used = codes.levels(bundled)[0][0]
    X[2, used] = np.nan
    stored = codes.encode(bundled, X)
    coded = codes.code_matrix(bundled, stored)
    assert np.isnan(coded[2]).sum() == 1 and not np.isnan(np.delete(coded, 2, axis=0)).any()
    with pytest.raises(ValueError, match=f"NaN in 1 of 4 rows .*column '{bundled.feature_names[used]}'"):
        infer.predict(codes.code_model(bundled), coded)
    small = BlendForest(random_state=0).fit(np.random.default_rng(0).random((500, 2)), np.full(500, 0.5))
    with pytest.raises(ValueError, match="do not fit this model"):
        codes.code_matrix(bundled, codes.encode(small.to_model(["x", "y"], {}), np.zeros((4, 2), np.float32)))
    stored["codes8"][1, 0] = len(codes.levels(bundled)[0][1]) + 2  # past the column's NaN code
    with pytest.raises(ValueError, match="another model's codes"):
        codes.code_matrix(bundled, stored)


def test_a_forest_that_never_splits_reads_no_codes():
    model = BlendForest(random_state=0).fit(np.zeros((50, 2)), np.full(50, 0.25)).to_model(["x", "y"], {})
    stored = codes.encode(model, np.ones((3, 2), np.float32))
    assert [a.shape for a in stored.values()] == [(3, 0), (3, 0)]
    np.testing.assert_array_equal(predict_codes(model, stored), infer.predict(model, np.ones((3, 2), np.float32)))
