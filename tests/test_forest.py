"""The training side of the forest: exact agreement with scikit-learn, (weighted) leaf refinement, diversity."""
import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from bench.forest import synthetic_features
from trainer.learn.forest import BlendForest, cap_weights, refine_leaves, theta_of, tree_rows


def small_data(seed, n=3000):
    return synthetic_features(n, np.random.default_rng(seed), n_columns=12, n_active=10)


def sklearn_mean(forest, X):
    return np.mean([tree.predict(X) for tree in forest.estimators_], axis=0)


def threshold_rows(forest, X_base):
    """Rows of ``X_base`` with one split column set exactly at, just below and just above a split's
    float64 threshold, for every split of every tree: the inputs where a wrong rounding shows."""
    rows = []
    for estimator in forest.estimators_:
        tree = estimator.tree_
        for node in np.flatnonzero(tree.children_left >= 0):
            t = tree.threshold[node]
            nearest = np.float32(t)
            for x in (nearest, np.nextafter(nearest, np.float32(-1)), np.nextafter(nearest, np.float32(2)),
                      theta_of(t)):
                row = X_base[len(rows) % len(X_base)].copy()
                row[tree.feature[node]] = x
                rows.append(row)
    return np.array(rows, np.float32)


def test_traversal_equals_sklearn_including_threshold_ties(seed):
    X, y = small_data(seed)
    forest = BlendForest(random_state=seed, min_samples_leaf=5).fit(X, y)
    X_test = np.concatenate([small_data(seed + 100)[0], threshold_rows(forest, X)])
    assert_allclose(forest.predict(X_test), sklearn_mean(forest, X_test), rtol=1e-6, atol=1e-7)


def test_one_tree_is_bit_exact_against_sklearn(seed):
    X, y = small_data(seed)
    forest = BlendForest(n_trees=1, random_state=seed, min_samples_leaf=3).fit(X, y)
    X_test = np.concatenate([X, threshold_rows(forest, X)])
    # The leaf values are float32 on both sides, so any wrong side of a split would show exactly.
    assert_array_equal(forest.predict(X_test), forest.estimators_[0].predict(X_test).astype(np.float32))


def test_theta_sends_exactly_the_values_above_the_threshold_right(rng):
    t = rng.uniform(-2, 2, 2000)
    t[:500] = rng.uniform(0, 1, 500).astype(np.float32)  # thresholds that are themselves float32
    theta = theta_of(t)
    nearest = t.astype(np.float32)
    for x in (nearest, np.nextafter(nearest, np.float32(-np.inf)), np.nextafter(nearest, np.float32(np.inf)),
              theta, np.nextafter(theta, np.float32(-np.inf))):
        assert_array_equal(x >= theta, x.astype(np.float64) > t)


def test_leaf_values_are_means_of_the_disjoint_refinement_half(seed):
    """With unit weights each leaf is the mean of its refinement samples and one prior sample at
    0.5 (prior_weight 1 x the mean weight 1)."""
    X, y = small_data(seed, n=1500)
    forest = BlendForest(n_trees=3, random_state=seed, min_samples_leaf=1).fit(X, y)
    empty_leaves = 0
    for seed_t, estimator, tree in zip(forest.tree_seeds_, forest.estimators_, forest.trees_):
        structure, refinement = tree_rows(seed_t, len(X), refine=True, bootstrap=False)
        assert len(np.intersect1d(structure, refinement)) == 0
        assert_array_equal(np.sort(np.concatenate([structure, refinement])), np.arange(len(X)))
        assert abs(len(structure) - len(refinement)) <= 1
        leaves = np.flatnonzero(tree.feature < 0)
        refine_leaf = estimator.apply(X[refinement])
        structure_leaf = estimator.apply(X[structure])
        for leaf in leaves:
            reached = y[refinement][refine_leaf == leaf]
            if len(reached):
                expected = (reached.sum() + 0.5) / (len(reached) + 1)
            else:  # the empty-leaf rule: the structure half's samples instead
                empty_leaves += 1
                own = y[structure][structure_leaf == leaf]
                expected = (own.sum() + 0.5) / (len(own) + 1)
            assert tree.value[leaf] == np.float32(expected)
    assert empty_leaves > 0, "min_samples_leaf=1 should leave some leaves without refinement samples"


def test_weighted_leaf_values_are_weighted_means_of_the_refinement_half(seed):
    X, y = small_data(seed, n=1500)
    raw = np.random.default_rng(seed).exponential(size=len(y))
    raw[::7] = 0.0  # rows of weight 0 must not move a leaf
    forest = BlendForest(n_trees=2, random_state=seed, min_samples_leaf=1).fit(X, y, sample_weight=raw)
    weight = cap_weights(raw, forest.weight_cap)
    assert 0 < np.sum(weight < raw) <= 0.01 * np.count_nonzero(raw) + 1   # the top 1% is cut
    prior = forest.prior_weight * weight.mean()
    kept_structure_mean = 0
    for seed_t, estimator, tree in zip(forest.tree_seeds_, forest.estimators_, forest.trees_):
        structure, refinement = tree_rows(seed_t, len(X), refine=True, bootstrap=False)
        refine_leaf, structure_leaf = estimator.apply(X[refinement]), estimator.apply(X[structure])
        for leaf in np.flatnonzero(tree.feature < 0):
            w, t = weight[refinement][refine_leaf == leaf], y[refinement][refine_leaf == leaf]
            if w.sum() > 0:
                expected = (np.sum(w * t) + 0.5 * prior) / (np.sum(w) + prior)
            else:  # no refinement mass: the structure half's samples instead
                kept_structure_mean += 1
                ws, ts = weight[structure][structure_leaf == leaf], y[structure][structure_leaf == leaf]
                expected = (np.sum(ws * ts) + 0.5 * prior) / (np.sum(ws) + prior)
            assert tree.value[leaf] == np.float32(expected)
    assert kept_structure_mean > 0


def test_unit_weights_give_the_unweighted_forest(seed):
    X, y = small_data(seed, n=800)
    plain = BlendForest(n_trees=2, random_state=seed).fit(X, y)
    unit = BlendForest(n_trees=2, random_state=seed).fit(X, y, sample_weight=np.ones(len(y)))
    for a, b in zip(plain.trees_, unit.trees_):
        assert_array_equal(a.value, b.value)
        assert_array_equal(a.feature, b.feature)


def test_weights_lower_the_blend_error_when_targets_of_agreeing_pixels_are_noise(seed):
    """Pixels where Ia and Ib nearly agree have a random w_opt; the weighted forest ignores them."""
    rng = np.random.default_rng(seed)
    n = 6000
    X = rng.random((n, 3)).astype(np.float32)
    informative = rng.random(n) < 0.2                 # where A and B disagree, unseen by the features
    d = np.where(informative, 1.0, 1e-3)              # Ia - Ib
    w_true = np.where(X[:, 0] > 0.5, 0.9, 0.1)
    y = np.where(informative, w_true, rng.random(n))  # noise where the choice costs nothing
    train, test = slice(0, n // 2), slice(n // 2, None)
    blend_error = lambda forest: np.sum((d[test] * (forest.predict(X[test]) - w_true[test])) ** 2)
    plain = BlendForest(max_depth=3, random_state=seed).fit(X[train], y[train])
    weighted = BlendForest(max_depth=3, random_state=seed).fit(X[train], y[train], sample_weight=d[train] ** 2)
    assert blend_error(weighted) < 0.5 * blend_error(plain)


@pytest.mark.parametrize("weight, message", [
    (lambda n: -np.ones(n), "row 0, value -1"),
    (lambda n: np.where(np.arange(n) == 4, np.inf, 1.0), "row 4"),
    (lambda n: np.ones(n - 1), "to match the features"),
    (lambda n: np.zeros(n), "all 0"),
])
def test_fit_rejects_bad_sample_weights(weight, message):
    X, y = small_data(12, n=50)
    with pytest.raises(ValueError, match=message):
        BlendForest().fit(X, y, sample_weight=weight(len(y)))


def test_refine_leaves_counts_and_empty_rule():
    X, y = small_data(7, n=400)
    from sklearn.tree import DecisionTreeRegressor
    estimator = DecisionTreeRegressor(max_depth=4, random_state=0).fit(X, y)
    structure_mean = estimator.tree_.value[:, 0, 0].copy()
    values, count = refine_leaves(estimator, X[:0], y[:0])
    leaf = estimator.tree_.children_left < 0
    assert count.sum() == 0
    assert_array_equal(values[leaf], structure_mean[leaf].astype(np.float32))
    assert np.all(values[~leaf] == 0)
    values, count = refine_leaves(estimator, X, np.ones(len(X)))
    assert count[leaf].sum() == len(X)
    assert np.all(values[leaf & (count > 0)] == 1)


def test_trees_differ_with_default_parameters(seed):
    X, y = small_data(seed)
    forest = BlendForest(random_state=seed).fit(X, y)
    per_tree = np.array([tree.predict(X) for tree in forest.estimators_])
    distinct = {per_tree[i].tobytes() for i in range(len(per_tree))}
    assert len(distinct) == forest.n_trees
    # Not just different: the spread between trees is of the order of the noise in y.
    assert np.mean(np.abs(per_tree - per_tree.mean(axis=0))) > 1e-3


def test_random_state_makes_fit_deterministic():
    X, y = small_data(3)
    a, b, c = (BlendForest(random_state=s).fit(X, y) for s in (11, 11, 12))
    for name in ("feature", "threshold", "left", "right", "value"):
        for ta, tb in zip(a.trees_, b.trees_):
            assert_array_equal(getattr(ta, name), getattr(tb, name))
    assert not np.array_equal(a.predict(X), c.predict(X))


def test_without_refinement_leaves_keep_sklearn_means():
    X, y = small_data(4)
    forest = BlendForest(refine=False, bootstrap=True, random_state=0).fit(X, y)
    for estimator in forest.estimators_:
        assert estimator.tree_.n_node_samples[0] == len(X)
    assert_allclose(forest.predict(X), sklearn_mean(forest, X), rtol=1e-6, atol=1e-7)
    rows, refinement = tree_rows(forest.tree_seeds_[0], len(X), refine=False, bootstrap=True)
    assert len(refinement) == 0 and len(np.unique(rows)) < len(X)


def test_constant_target_predicts_the_constant():
    X, _ = small_data(5, n=500)
    forest = BlendForest(prior_weight=0, random_state=0).fit(X, np.full(len(X), 0.3))
    # sklearn may still split on round-off impurity (~1e-16); every leaf must hold the constant.
    assert all(np.all(tree.value[tree.feature < 0] == np.float32(0.3)) for tree in forest.trees_)
    assert_allclose(forest.predict(small_data(6, n=50)[0]), 0.3, rtol=1e-6)
    shrunk = BlendForest(random_state=0).fit(X, np.full(len(X), 0.3)).predict(X)
    # The prior moves a leaf of k samples by 0.2 / (k + 1): at most 0.1 (one sample).
    assert np.all((shrunk > 0.3) & (shrunk <= 0.4))


@pytest.mark.parametrize("prior_weight, expected", [(0.0, 0.75), (1.0, 0.625), (3.0, 0.5625)])
def test_single_sample_fit_is_shrunk_by_the_prior(prior_weight, expected):
    X, _ = small_data(8, n=1)
    forest = BlendForest(prior_weight=prior_weight, random_state=0).fit(X, [0.75])
    assert_array_equal(forest.predict(np.zeros((3, X.shape[1]), np.float32)), np.float32(expected))


@pytest.mark.parametrize("sigma_b", [2.0, 4.0])
def test_exact_target_minimises_the_blend_error(sigma_b):
    """One pixel population, A = I + N(0, 1), B = I + N(0, sigma_b): the best constant weight is
    sigma_b^2 / (1 + sigma_b^2).  Trained on the unclamped ratios with weights (A - B)^2 the leaf finds
    it; trained on the clamped w_opt (the paper's target) it is pulled towards 0.5 (the issue's
    simulation: MSE 0.800 against 0.811, and 0.941 against 0.981).  n = 40,000 samples: the exact
    leaf's standard error is ~0.005, so 0.02 is 4 standard errors (false failure < 1e-4)."""
    rng = np.random.default_rng(0)
    n = 40_000
    I = rng.uniform(1, 2, n)
    a, b = I + rng.normal(0, 1, n), I + rng.normal(0, sigma_b, n)
    ratio, weight = (I - b) / (a - b), (a - b) ** 2
    X = np.zeros((n, 1), np.float32)   # no feature: one leaf
    best = sigma_b ** 2 / (1 + sigma_b ** 2)
    mse = lambda w: np.mean((w * a + (1 - w) * b - I) ** 2)
    settings = dict(n_trees=1, max_depth=1, weight_cap=1.0, random_state=0)
    exact = BlendForest(**settings).fit(X, ratio, weight).predict(X[:1])[0]
    clamped = BlendForest(**settings).fit(X, np.clip(ratio, 0, 1), weight).predict(X[:1])[0]
    assert abs(exact - best) < 0.02 and abs(clamped - best) > abs(exact - best) + 0.02
    assert mse(exact) < mse(clamped)


def test_weight_cap_and_effective_sample_fraction(rng):
    weight = rng.pareto(1.0, 5000)   # heavy-tailed, like the contrast weights of real captures
    capped = cap_weights(weight, 0.99)
    assert capped.max() == pytest.approx(np.quantile(weight[weight > 0], 0.99))
    assert np.array_equal(capped[weight <= capped.max()], weight[weight <= capped.max()])
    assert cap_weights(weight, 1.0) is weight and np.array_equal(cap_weights(np.zeros(3), 0.5), np.zeros(3))
    X, y = small_data(1, n=len(weight))
    forest = BlendForest(n_trees=1, random_state=0).fit(X, y, weight)
    ess = lambda w: w.sum() ** 2 / (len(w) * np.sum(w ** 2))
    assert forest.effective_sample_fraction_ == pytest.approx(ess(capped))
    assert ess(weight) < forest.effective_sample_fraction_ <= 1
    model = forest.to_model([f"c{i}" for i in range(X.shape[1])], {})
    assert model.metadata["forest"]["effective_sample_fraction"] == forest.effective_sample_fraction_


def test_fraction_min_samples_leaf_bounds_the_leaf_count():
    X, y = small_data(9, n=8000)
    forest = BlendForest(min_samples_leaf=0.01, random_state=0).fit(X, y)
    assert all(np.count_nonzero(tree.feature < 0) <= 100 for tree in forest.trees_)


@pytest.mark.parametrize("bad, message", [
    (lambda X, y: (np.where(np.arange(X.size).reshape(X.shape) == 5, np.nan, X), y), "NaN or Inf in 1 of"),
    (lambda X, y: (np.where(np.arange(X.size).reshape(X.shape) < 24, np.inf, X), y), "NaN or Inf in 2 of"),
    (lambda X, y: (X, np.where(np.arange(len(y)) == 3, np.inf, y)), "row 3, value inf"),
    (lambda X, y: (X, np.where(np.arange(len(y)) == 0, np.nan, y)), "must be finite"),
    (lambda X, y: (X, y[:-1]), "to match the features"),
    (lambda X, y: (X[:0], y[:0]), "non-empty"),
])
def test_fit_rejects_bad_training_data(bad, message):
    X, y = small_data(10, n=50)
    with pytest.raises(ValueError, match=message):
        BlendForest().fit(*bad(X, y))


def test_public_methods_need_a_fit():
    forest = BlendForest()
    with pytest.raises(RuntimeError, match="not fitted"):
        forest.predict(np.zeros((1, 3), np.float32))
    with pytest.raises(RuntimeError, match="not fitted"):
        forest.to_model(["a"], {})


def test_to_model_names_and_metadata():
    X, y = small_data(11, n=300)
    forest = BlendForest(n_trees=2, random_state=1).fit(X, y)
    model = forest.to_model([f"class.c{i}" for i in range(X.shape[1])], {"scenes": ["a"]})
    assert model.metadata["scenes"] == ["a"] and model.metadata["forest"]["n_trees"] == 2
    assert model.metadata["forest"]["n_samples"] == 300
    with pytest.raises(ValueError, match="3 feature names for a forest fitted on 12"):
        forest.to_model(["a", "b", "c"], {})
