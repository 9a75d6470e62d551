"""Inference: numpy and numba give the same numbers as scikit-learn, and defined results on odd input."""
import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from addon.core import infer
from addon.core.model import Model, Tree
from trainer.learn import fastinfer
from bench.forest import synthetic_features
from trainer.learn.forest import BlendForest

PREDICTORS = {"numpy": infer.predict, "numba": fastinfer.predict}
N_COLUMNS = 16


@pytest.fixture(scope="module")
def fitted():
    X, y = synthetic_features(4000, np.random.default_rng(0), n_columns=N_COLUMNS, n_active=12)
    forest = BlendForest(random_state=0, min_samples_leaf=4).fit(X, y)
    return forest, forest.to_model([f"class.C{i}" for i in range(N_COLUMNS)], {})


def sklearn_mean(forest, X):
    return np.mean([tree.predict(X) for tree in forest.estimators_], axis=0)


@pytest.mark.skipif(fastinfer.numba is None, reason="numba not installed")
def test_numba_is_bit_identical_to_numpy_and_both_match_sklearn(fitted, seed):
    forest, model = fitted
    X = synthetic_features(3000, np.random.default_rng(seed), n_columns=N_COLUMNS, n_active=12)[0]
    # Rows right at split thresholds, where a rounding slip would show.
    tree = forest.estimators_[seed].tree_
    inner = np.flatnonzero(tree.children_left >= 0)
    X[: len(inner), :] = X[0]
    X[np.arange(len(inner)), tree.feature[inner]] = tree.threshold[inner].astype(np.float32)
    numpy_w = infer.predict(model, X)
    assert numpy_w.dtype == np.float32 and numpy_w.shape == (len(X),)
    assert_array_equal(fastinfer.predict(model, X), numpy_w)
    assert_allclose(numpy_w, sklearn_mean(forest, X), rtol=1e-6, atol=1e-7)


def test_without_numba_the_service_uses_numpy(fitted, monkeypatch):
    _, model = fitted
    X = synthetic_features(100, np.random.default_rng(3), n_columns=N_COLUMNS, n_active=12)[0]
    monkeypatch.setattr(fastinfer, "numba", None)
    assert_array_equal(fastinfer.predict(model, X), infer.predict(model, X))


def test_chunks_do_not_change_results(fitted, monkeypatch):
    _, model = fitted
    X = synthetic_features(1000, np.random.default_rng(4), n_columns=N_COLUMNS, n_active=12)[0]
    whole = infer.predict(model, X)
    monkeypatch.setattr(infer, "CHUNK_ROWS", 7)
    assert_array_equal(infer.predict(model, X), whole)


def split_tree(threshold=0.5, left=0.2, right=0.8, feature=1):
    return Tree([feature, -1, -1], [threshold, 0, 0], [1, -1, -1], [2, -1, -1], [0, left, right])


@pytest.mark.parametrize("name", sorted(PREDICTORS))
def test_paper_split_rule_at_the_threshold(name):
    model = Model(["a", "b", "c"], [split_tree()], {})
    x = np.float32(0.5)
    X = np.array([[0, np.nextafter(x, np.float32(0)), 0], [0, x, 0], [9, np.nextafter(x, np.float32(1)), 9]],
                 np.float32)
    assert_array_equal(PREDICTORS[name](model, X), np.float32([0.2, 0.8, 0.8]))


@pytest.mark.parametrize("name", sorted(PREDICTORS))
def test_extreme_values_go_where_the_largest_finite_values_go(fitted, name):
    forest, model = fitted
    X = synthetic_features(200, np.random.default_rng(5), n_columns=N_COLUMNS, n_active=12)[0]
    big = np.finfo(np.float32).max
    for value, finite in ((np.inf, big), (-np.inf, -big), (1e30, 1e30), (-1.0, -1.0), (0.0, 0.0)):
        X_odd, X_finite = X.copy(), X.copy()
        X_odd[::3, 2] = value
        X_finite[::3, 2] = finite
        assert_array_equal(PREDICTORS[name](model, X_odd), infer.predict(model, X_finite))
    assert_allclose(infer.predict(model, X_finite), sklearn_mean(forest, X_finite), rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("name", sorted(PREDICTORS))
def test_nan_in_a_read_column_is_an_error_naming_rows_and_column(fitted, name):
    _, model = fitted
    X = synthetic_features(50, np.random.default_rng(6), n_columns=N_COLUMNS, n_active=12)[0]
    column = model.used_features()[0]
    X[[4, 9], column] = np.nan
    with pytest.raises(ValueError, match=rf"NaN in 2 of 50 rows \(first: row 4, column 'class.C{column}'\)"):
        PREDICTORS[name](model, X)


@pytest.mark.parametrize("name", sorted(PREDICTORS))
def test_nan_in_a_column_no_split_reads_is_ignored(name):
    model = Model(["a", "b", "c"], [split_tree()], {})
    X = np.array([[np.nan, 0.7, np.nan], [np.nan, 0.1, 0]], np.float32)
    assert_array_equal(PREDICTORS[name](model, X), np.float32([0.8, 0.2]))


@pytest.mark.parametrize("name", sorted(PREDICTORS))
def test_nan_between_read_columns_is_ignored(name):
    # Columns 0 and 2 are read, 1 is not: the numba kernel scans the span 0..2 and must look closer.
    model = Model(["a", "b", "c"], [split_tree(feature=0), split_tree(feature=2)], {})
    X = np.array([[0.7, np.nan, 0.1]] * 11, np.float32)
    assert_array_equal(PREDICTORS[name](model, X), np.float32((0.8 + 0.2) / 2))
    X[9, 2] = np.nan
    with pytest.raises(ValueError, match=r"NaN in 1 of 11 rows \(first: row 9, column 'c'\)"):
        PREDICTORS[name](model, X)


@pytest.mark.parametrize("name", sorted(PREDICTORS))
def test_zero_rows_and_one_row(fitted, name):
    forest, model = fitted
    empty = PREDICTORS[name](model, np.zeros((0, N_COLUMNS), np.float32))
    assert empty.shape == (0,) and empty.dtype == np.float32
    row = synthetic_features(1, np.random.default_rng(7), n_columns=N_COLUMNS, n_active=12)[0]
    assert_allclose(PREDICTORS[name](model, row), sklearn_mean(forest, row), rtol=1e-6)


@pytest.mark.parametrize("name", sorted(PREDICTORS))
def test_all_zero_features_and_all_leaf_forest(name):
    model = Model(["a", "b"], [split_tree(feature=0), Tree([-1], [0], [-1], [-1], [0.4])], {})
    assert_array_equal(PREDICTORS[name](model, np.zeros((3, 2), np.float32)), np.float32((0.2 + 0.4) / 2))
    constant = Model(["a", "b"], [Tree([-1], [0], [-1], [-1], [0.25])], {})
    assert_array_equal(PREDICTORS[name](constant, np.full((4, 2), np.nan, np.float32)), np.float32(0.25))


@pytest.mark.parametrize("name", sorted(PREDICTORS))
def test_float64_and_strided_input_give_the_float32_result(fitted, name):
    _, model = fitted
    X = synthetic_features(300, np.random.default_rng(8), n_columns=N_COLUMNS, n_active=12)[0]
    expected = infer.predict(model, X)
    assert_array_equal(PREDICTORS[name](model, X.astype(np.float64)), expected)
    assert_array_equal(PREDICTORS[name](model, np.asfortranarray(X)), expected)
    doubled = np.repeat(X, 2, axis=1)[:, ::2]
    assert_array_equal(PREDICTORS[name](model, doubled), expected)


@pytest.mark.parametrize("name", sorted(PREDICTORS))
def test_wrong_shape_is_an_error(fitted, name):
    _, model = fitted
    with pytest.raises(ValueError, match=rf"\(n, {N_COLUMNS}\) array for this model, got shape \(5, 3\)"):
        PREDICTORS[name](model, np.zeros((5, 3), np.float32))
    with pytest.raises(ValueError, match="got shape"):
        PREDICTORS[name](model, np.zeros(N_COLUMNS, np.float32))
    with pytest.raises(ValueError, match="real numbers"):
        PREDICTORS[name](model, np.full((1, N_COLUMNS), "x"))


def test_compact_form_keeps_every_split_and_leaf(fitted):
    _, model = fitted
    forest = infer.compile_forest(model)
    assert infer.compile_forest(model) is forest  # built once per model
    assert forest.depth == max(tree.depth() for tree in model.trees)
    assert list(forest.columns) == model.used_features()
    bounds = list(forest.roots) + [len(forest.left)]
    for tree, start, stop in zip(model.trees, bounds[:-1], bounds[1:]):
        nodes = np.arange(start, stop)
        leaf = np.isnan(forest.threshold[nodes])
        assert leaf.sum() == (tree.feature < 0).sum()
        assert_array_equal(forest.left[nodes[leaf]], nodes[leaf])  # a leaf points at itself
        assert np.all(forest.left[nodes[~leaf]] > nodes[~leaf]) and np.all(forest.left[nodes[~leaf]] + 1 < stop)
        assert sorted(forest.value[nodes[leaf]]) == sorted(tree.value[tree.feature < 0])
        assert sorted(forest.threshold[nodes[~leaf]]) == sorted(tree.threshold[tree.feature >= 0])


@pytest.mark.parametrize("name", sorted(PREDICTORS))
def test_pixels_without_features_get_half_and_are_never_evaluated(fitted, name):
    _, model = fitted
    X = synthetic_features(12, np.random.default_rng(5), n_columns=N_COLUMNS, n_active=12)[0]
    valid = np.array([[True, False, True], [False, True, True], [True, True, False], [False, False, True]])
    X[~valid.ravel()] = np.nan  # would raise if those rows reached the forest
    w = infer.predict_pixels(model, X, valid, PREDICTORS[name])
    assert w.shape == valid.shape and w.dtype == np.float32
    assert_array_equal(w[~valid], 0.5)
    assert_array_equal(w[valid], infer.predict(model, X[valid.ravel()]))


@pytest.mark.parametrize("name", sorted(PREDICTORS))
def test_weights_of_renders_stream_blocks_into_the_forest(rng, name):
    from addon.core.features import feature_matrix, path_features, used_columns
    from tests.test_features import _stiff_pair
    a, b = _stiff_pair(rng, shape=(13, 9))
    columns, valid = path_features(a, b)
    names = used_columns(columns)[::-1] + ["class.LSSSE"]  # the model's own order, an absent column
    X = feature_matrix(columns, names)
    y = np.clip(X[:, 0] + 0.5 * X[:, -2], 0, 1)
    model = BlendForest(n_trees=3, max_depth=6, min_samples_leaf=2, random_state=0).fit(X, y).to_model(names, {})
    expected = infer.predict_pixels(model, X, valid)
    for chunk_pixels in (9, 20, 1 << 20):  # one row, two rows and a bit, the whole image
        w, mask = infer.predict_renders(model, (a, b), PREDICTORS[name], chunk_pixels=chunk_pixels)
        assert w.shape == valid.shape and w.dtype == np.float32
        assert_array_equal(mask, valid)
        assert_array_equal(w, expected)


def test_threads_do_not_change_results(fitted, monkeypatch):
    _, model = fitted
    X = synthetic_features(2000, np.random.default_rng(9), n_columns=N_COLUMNS, n_active=12)[0]
    monkeypatch.setattr(infer, "CHUNK_ROWS", 64)
    monkeypatch.setattr(infer, "THREADS", 1)
    alone = infer.predict(model, X)
    monkeypatch.setattr(infer, "THREADS", 3)
    assert_array_equal(infer.predict(model, X), alone)
    X[1500, model.used_features()[0]] = np.nan  # a NaN in a chunk another thread ran is still named
    with pytest.raises(ValueError, match="first: row 1500"):
        infer.predict(model, X)


def threshold_rows(model, X):
    """``X`` with, for every split of every tree, one row whose split column sits exactly on the split's
    float32 threshold (the other columns from ``X``'s rows in turn), where a rounding slip would show."""
    splits = [(tree.feature[i], tree.threshold[i]) for tree in model.trees for i in np.flatnonzero(tree.feature >= 0)]
    rows = np.arange(len(splits)) % len(X)
    X = X[rows]
    X[np.arange(len(splits)), [column for column, _ in splits]] = [threshold for _, threshold in splits]
    return X


@pytest.mark.parametrize("min_samples_leaf", [0.002, 0.0005])
def test_larger_forests_match_sklearn_on_their_thresholds(seed, min_samples_leaf):
    # A fresh forest per seed, with leaves as small as the paper-sized bench forest's (~0.04%).
    X, y = synthetic_features(20_000, np.random.default_rng(seed), n_columns=N_COLUMNS, n_active=12)
    forest = BlendForest(random_state=seed, min_samples_leaf=min_samples_leaf).fit(X, y)
    model = forest.to_model([f"class.C{i}" for i in range(N_COLUMNS)], {})
    rows = np.concatenate([threshold_rows(model, X[:500]), X[:1003]])
    expected = sklearn_mean(forest, rows)
    for name, predict in PREDICTORS.items():
        assert_allclose(predict(model, rows), expected, rtol=1e-6, atol=1e-7, err_msg=name)


def test_the_bundled_model_matches_sklearn_on_render_features(seed):
    from addon.core.features import model_features
    from addon.core.model import load_model
    from bench.forest import DEFAULT_MODEL, sklearn_trees, synthetic_pair
    model = load_model(DEFAULT_MODEL)
    renders = synthetic_pair((23, 31), model.feature_names, np.random.default_rng(seed))
    X = model_features(renders, model.feature_names)[0]
    rows = np.concatenate([threshold_rows(model, X), X])
    expected = np.mean([tree.predict(rows) for tree in sklearn_trees(model)], axis=0)
    for name, predict in PREDICTORS.items():
        assert_allclose(predict(model, rows), expected, rtol=1e-6, atol=1e-7, err_msg=name)


def test_sklearn_trees_of_a_model_decide_like_the_fitted_sklearn_trees(fitted):
    # bench.forest times scikit-learn on the bundled model through these: they must be its trees.
    from bench.forest import sklearn_trees
    forest, model = fitted
    X = threshold_rows(model, synthetic_features(300, np.random.default_rng(10), n_columns=N_COLUMNS, n_active=12)[0])
    for rebuilt, fitted_tree in zip(sklearn_trees(model), forest.estimators_):
        assert_array_equal(rebuilt.apply(X), fitted_tree.apply(X))
        assert_array_equal(rebuilt.predict(X), fitted_tree.predict(X))


@pytest.mark.parametrize("n_rows", [1, fastinfer.CHAINS - 1, fastinfer.CHAINS, fastinfer.CHAINS + 1,
                                    fastinfer.BLOCK_ROWS - 1, fastinfer.BLOCK_ROWS + fastinfer.CHAINS + 5])
def test_numba_rows_outside_a_full_group_of_chains(fitted, n_rows):
    # numba is a requirement (requirements.txt): without it this would compare numpy with itself.
    assert fastinfer.numba is not None
    _, model = fitted
    X = synthetic_features(n_rows, np.random.default_rng(n_rows), n_columns=N_COLUMNS, n_active=12)[0]
    assert_array_equal(fastinfer.predict(model, X), infer.predict(model, X))
