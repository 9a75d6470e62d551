"""The training side of the forest: exact agreement with scikit-learn, (weighted) leaf refinement, diversity."""
import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal
from sklearn.tree import DecisionTreeRegressor

from addon.core import infer
from addon.core.blend import optimal_ratio
from addon.core.model import load_model, save_model
from bench.forest import synthetic_features
from trainer.data.dataset import sample_weights
from trainer.learn import fastinfer
from trainer.learn.forest import BlendForest, cap_weights, refine_leaves, theta_of, tree_rows, weight_summary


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


def node_rows(tree, X, node=0, rows=None):
    """{node: boolean mask of the rows of ``X`` passing through it}, by walking the split rule
    ``x <= threshold`` (float32 ``x``) down from the root: independent of sklearn's own ``apply``."""
    rows = np.ones(len(X), bool) if rows is None else rows
    found = {node: rows}
    if tree.children_left[node] >= 0:
        left = X[:, tree.feature[node]] <= tree.threshold[node]
        found |= node_rows(tree, X, tree.children_left[node], rows & left)
        found |= node_rows(tree, X, tree.children_right[node], rows & ~left)
    return found


def shrunk_values(tree, X, y, weight, prior, node=0, parent=0.5):
    """{node: unclamped estimate}: each node's weighted mean of ``y`` with ``prior`` more weight at
    its parent's estimate (0.5 above the root), the parent's estimate where there is no weight at all."""
    reached = node_rows(tree, X)
    values = {}

    def visit(node, parent):
        mask = reached[node]
        mass = np.sum(weight[mask]) + prior
        values[node] = (np.sum(weight[mask] * y[mask]) + prior * parent) / mass if mass > 0 else parent
        for child in (tree.children_left[node], tree.children_right[node]):
            if child >= 0:
                visit(child, values[node])

    visit(0, 0.5)
    return values


@pytest.mark.parametrize("weighted", [False, True], ids=["unit", "weighted"])
def test_leaf_values_are_shrunk_means_of_the_disjoint_refinement_half(seed, weighted):
    """Every leaf is the weighted mean of its refinement samples shrunk towards its parent (the root
    towards 0.5) by one average sample; a leaf no refinement sample reaches gets its parent's value."""
    X, y = small_data(seed, n=1500)
    raw = np.ones(len(y))
    if weighted:
        raw = np.random.default_rng(seed).exponential(size=len(y))
        raw[::7] = 0.0  # rows of weight 0 must not move a leaf
    forest = BlendForest(n_trees=3, random_state=seed, min_samples_leaf=1).fit(X, y, sample_weight=raw)
    weight = cap_weights(raw, forest.weight_cap)
    if weighted:
        assert 0 < np.sum(weight < raw) <= 0.01 * np.count_nonzero(raw) + 1   # the top 1% is cut
    prior = forest.prior_weight * weight.mean()
    empty_leaves = 0
    for seed_t, estimator, tree in zip(forest.tree_seeds_, forest.estimators_, forest.trees_):
        structure, refinement = tree_rows(seed_t, len(X), refine=True, bootstrap=False)
        assert len(np.intersect1d(structure, refinement)) == 0
        assert_array_equal(np.sort(np.concatenate([structure, refinement])), np.arange(len(X)))
        assert abs(len(structure) - len(refinement)) <= 1
        sk = estimator.tree_
        expected = shrunk_values(sk, X[refinement], y[refinement], weight[refinement], prior)
        reached = node_rows(sk, X[refinement])
        leaves = np.flatnonzero(tree.feature < 0)
        assert_allclose(tree.value[leaves], np.clip([expected[leaf] for leaf in leaves], 0, 1).astype(np.float32),
                        rtol=1e-6)
        parent = {int(c): n for n in range(sk.node_count) for c in (sk.children_left[n], sk.children_right[n])}
        for leaf in leaves:
            if not np.any(weight[refinement][reached[leaf]] > 0):
                empty_leaves += 1
                assert_allclose(tree.value[leaf], np.clip(expected[parent[leaf]], 0, 1), rtol=1e-6)
    assert empty_leaves > 0, "min_samples_leaf=1 should leave some leaves without refinement weight"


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


def test_refine_leaves_empty_rule_and_prior():
    """No rows: every leaf is 0.5 (the root's prior, passed down).  Rows that reach only the left
    subtree, no prior: the right subtree's leaves take the root's value, the mean of those rows."""
    X, y = small_data(7, n=400)
    estimator = DecisionTreeRegressor(max_depth=4, random_state=0).fit(X, y)
    tree = estimator.tree_
    leaf = tree.children_left < 0
    values = refine_leaves(estimator, X[:0], y[:0], prior=1.0)
    assert np.all(values[leaf] == 0.5) and np.all(values[~leaf] == 0)
    reached = node_rows(tree, X)
    left_rows, right = reached[tree.children_left[0]], tree.children_right[0]
    values = refine_leaves(estimator, X[left_rows], y[left_rows], prior=0.0)
    right_leaves = [n for n, mask in node_rows(tree, X[left_rows], right, np.zeros(left_rows.sum(), bool)).items()
                    if tree.children_left[n] < 0]
    assert right_leaves and np.all(values[right_leaves] == np.float32(np.mean(y[left_rows])))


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
    # Without a prior the leaves are the means of the rows that grew the tree: sklearn's own values.
    plain = BlendForest(n_trees=1, refine=False, prior_weight=0, random_state=0).fit(X, y)
    own = DecisionTreeRegressor(min_samples_leaf=plain.min_samples_leaf, max_depth=plain.max_depth,
                                random_state=plain.tree_seeds_[0]).fit(X, y).tree_
    leaf = own.children_left < 0
    assert_allclose(plain.trees_[0].value[leaf], own.value[leaf, 0, 0], rtol=1e-6)


def test_constant_target_predicts_the_constant():
    X, _ = small_data(5, n=500)
    forest = BlendForest(prior_weight=0, random_state=0).fit(X, np.full(len(X), 0.3))
    # sklearn may still split on round-off impurity (~1e-16); every leaf must hold the constant.
    assert all(np.all(tree.value[tree.feature < 0] == np.float32(0.3)) for tree in forest.trees_)
    assert_allclose(forest.predict(small_data(6, n=50)[0]), 0.3, rtol=1e-6)
    shrunk = BlendForest(random_state=0).fit(X, np.full(len(X), 0.3)).predict(X)
    # Only the root is shrunk towards 0.5, by one sample of its 250: every leaf then follows its
    # parent.  A prior at 0.5 in every leaf would move a leaf of one sample by 0.1.
    assert np.all((shrunk >= np.float32(0.3)) & (shrunk <= 0.3 + 0.2 / 251 + 1e-7)) and shrunk.max() > np.float32(0.3)


@pytest.mark.parametrize("prior_weight, expected", [(0.0, 0.75), (1.0, 0.625), (3.0, 0.5625)])
def test_single_refinement_sample_is_shrunk_by_the_prior(prior_weight, expected):
    X, _ = small_data(8, n=2)   # one structure sample (a tree of one leaf), one refinement sample
    forest = BlendForest(prior_weight=prior_weight, random_state=0).fit(X, [0.75, 0.75])
    assert_array_equal(forest.predict(np.zeros((3, X.shape[1]), np.float32)), np.float32(expected))


def gray(values):
    """(n, 3) RGB pixels of luminance ``values``."""
    return np.repeat(np.asarray(values, np.float64)[:, None], 3, axis=1)


def blend_population(rng, n, sigma_b):
    """One pixel population: reference I, A = I + N(0, 1), B = I + N(0, sigma_b), as gray pixels."""
    I = rng.uniform(1, 2, n)
    return gray(I), gray(I + rng.normal(0, 1, n)), gray(I + rng.normal(0, sigma_b, n))


def test_exact_target_gives_a_lower_blend_error_than_the_clamped_one():
    """Two pixel populations told apart by one feature, sigma_a = 1 and sigma_b = 2 or 4: the
    expected blend MSE is w^2 + (1 - w)^2 sigma_b^2, lowest at w* = sigma_b^2 / (1 + sigma_b^2).  The
    default forest, trained as ``train_forest`` trains it (unclamped ratios and the dataset's
    relMSE-normalised, capped sample weights), lands on w* and has a lower blend error than the same
    forest trained on the clamped w_opt (the paper's target), which is pulled towards 0.5 (the
    issue's table: 0.800 against 0.811 and 0.941 against 0.981).  20,000 samples per population:
    the exact leaf's standard error is below 0.005 and the clamped target misses w* by > 0.03, so
    the 0.015 margins are > 3 standard errors (false failure < 1e-3, seed fixed)."""
    rng = np.random.default_rng(0)
    sigmas = (2.0, 4.0)
    populations = [blend_population(rng, 20_000, sigma_b) for sigma_b in sigmas]
    I, a, b = (np.concatenate(images) for images in zip(*populations))
    X = np.repeat(np.arange(len(sigmas), dtype=np.float32), 20_000)[:, None]
    ratio, weight = optimal_ratio(I, a, b), sample_weights(I, a, b)
    exact = BlendForest(random_state=0).fit(X, ratio, weight)
    clamped = BlendForest(random_state=0).fit(X, np.clip(ratio, 0, 1), weight)
    for column, sigma_b in enumerate(sigmas):
        best = sigma_b ** 2 / (1 + sigma_b ** 2)
        mse = lambda forest: (lambda w: w ** 2 + (1 - w) ** 2 * sigma_b ** 2)(
            float(forest.predict(np.float32([[column]]))[0]))
        w_exact, w_clamped = (float(f.predict(np.float32([[column]]))[0]) for f in (exact, clamped))
        assert abs(w_exact - best) < 0.015 and w_clamped < best - abs(w_exact - best) - 0.015
        assert mse(exact) < mse(clamped)


def test_a_leaf_where_a_equals_b_takes_its_parents_value():
    """Pixels with Ia == Ib carry sample weight 0 (any weight blends them alike): the leaves they
    alone reach get the value of the region above them, finite and not 0.5; with no prior they
    still do (no 0 / 0)."""
    rng = np.random.default_rng(3)
    n = 4000
    x = rng.random(n)
    I, a, b = blend_population(rng, n, 4.0)
    degenerate = x >= 0.5
    a[degenerate] = b[degenerate]
    weight = sample_weights(I, a, b)
    assert np.all(weight[degenerate] == 0)
    target = np.where(degenerate, 0.5, optimal_ratio(I, a, b))   # the dataset drops them: any finite value
    X = x[:, None].astype(np.float32)
    capped = cap_weights(weight, BlendForest().weight_cap)
    for prior_weight in (1.0, 0.0):
        forest = BlendForest(n_trees=3, min_samples_leaf=5, prior_weight=prior_weight, random_state=0)
        forest.fit(X, target, weight)
        w = forest.predict(X)
        assert np.all(np.isfinite(w))
        for seed_t, estimator, tree in zip(forest.tree_seeds_, forest.estimators_, forest.trees_):
            refinement = tree_rows(seed_t, n, refine=True, bootstrap=False)[1]
            sk = estimator.tree_
            expected = shrunk_values(sk, X[refinement], target[refinement], capped[refinement],
                                     prior_weight * capped.mean())
            reached = node_rows(sk, X[refinement])
            parent = {int(c): n for n in range(sk.node_count) for c in (sk.children_left[n], sk.children_right[n])}
            weightless = [leaf for leaf in np.flatnonzero(tree.feature < 0)
                          if not np.any(weight[refinement][reached[leaf]] > 0)]
            assert weightless   # the degenerate half forms leaves of its own
            for leaf in weightless:
                assert tree.value[leaf] == np.float32(np.clip(expected[parent[leaf]], 0, 1))
                assert abs(tree.value[leaf] - 0.5) > 0.2   # the region's w* is 16/17, not 0.5


def test_weights_of_all_zero_in_the_refinement_half_give_half():
    """Every refinement sample weightless: the root has nothing but its prior at 0.5, and without a
    prior the 0.5 above the root; no NaN either way."""
    X, y = small_data(4, n=200)
    structure, refinement = tree_rows(np.random.SeedSequence(0).generate_state(1)[0], len(y), True, False)
    weight = np.ones(len(y))
    weight[refinement] = 0.0
    for prior_weight in (1.0, 0.0):
        forest = BlendForest(n_trees=1, prior_weight=prior_weight, random_state=0).fit(X, y, weight)
        assert_array_equal(forest.predict(X), np.float32(0.5))


def test_huge_targets_with_their_tiny_weights_are_fine_and_overflowing_ones_are_named():
    """An unclamped ratio of 1e30 comes with a sample weight ~1e-60 (Ia - Ib tiny): it moves nothing.
    A ratio of 1e200 with weight 1 would overflow the weighted sums: a clear error naming its row."""
    X, y = small_data(5, n=600)
    weight = np.ones(len(y))
    reference = BlendForest(n_trees=2, random_state=0).fit(X, y, weight).predict(X)
    y_huge, weight_tiny = y.copy(), weight.copy()
    y_huge[7], weight_tiny[7] = 1e30, 1e-60
    moved = BlendForest(n_trees=2, random_state=0).fit(X, y_huge, weight_tiny).predict(X)
    assert np.all(np.isfinite(moved)) and np.max(np.abs(moved - reference)) < 0.05
    y_huge[7] = 1e200
    with pytest.raises(ValueError, match=r"overflows .* in 1 of 600 rows \(first: row 7, training weight 1e\+200"):
        BlendForest(n_trees=2, random_state=0).fit(X, y_huge, weight)


def test_weight_cap_cuts_the_top_share_and_raises_the_effective_sample_size(rng):
    weight = rng.pareto(1.0, 5000)   # heavy-tailed, like the contrast weights of real captures
    capped = cap_weights(weight, 0.99)
    assert capped.max() == pytest.approx(np.quantile(weight[weight > 0], 0.99))
    assert np.array_equal(capped[weight <= capped.max()], weight[weight <= capped.max()])
    assert cap_weights(weight, 1.0) is weight and np.array_equal(cap_weights(np.zeros(3), 0.5), np.zeros(3))
    X, y = small_data(1, n=len(weight))
    forest = BlendForest(n_trees=1, random_state=0).fit(X, y, weight)
    ess = lambda w: w.sum() ** 2 / (len(w) * np.sum(w ** 2))
    top = lambda w: np.sort(w)[-len(w) // 100:].sum() / w.sum()
    before, after = forest.weight_summary_["before"], forest.weight_summary_["after"]
    assert before["effective_sample_fraction"] == pytest.approx(ess(weight))
    assert after["effective_sample_fraction"] == pytest.approx(ess(capped))
    assert before["top_percent_share"] == pytest.approx(top(weight))
    assert after["top_percent_share"] == pytest.approx(top(capped))
    assert before["effective_sample_fraction"] < after["effective_sample_fraction"] <= 1
    assert before["top_percent_share"] > after["top_percent_share"] >= 0.01
    uncapped = BlendForest(n_trees=1, weight_cap=1.0, random_state=0).fit(X, y, weight).weight_summary_
    assert uncapped["before"] == uncapped["after"] == before   # the negative control: no cap, no change
    model = forest.to_model([f"c{i}" for i in range(X.shape[1])], {})
    assert model.metadata["forest"]["sample_weights"] == forest.weight_summary_
    # Weights near the float limit give the same figures (the sums are taken after scaling).
    assert weight_summary(weight * 1e300) == pytest.approx(weight_summary(weight))


def test_saved_forest_of_capped_exact_targets_is_what_both_inferences_compute(tmp_path):
    """A forest trained like ``train_forest`` (unclamped ratios, capped weights), saved and loaded:
    the add-on's numpy traversal and the service's numba kernel give its scikit-learn predictions
    (one tree: bit for bit)."""
    rng = np.random.default_rng(6)
    X, _ = small_data(6, n=6000)
    I, a, b = blend_population(rng, len(X), 3.0)
    b += gray(4.0 * X[:, 0])   # B biased where column 0 is large: the weight depends on the features
    ratio, weight = optimal_ratio(I, a, b), sample_weights(I, a, b)
    names = [f"class.C{i}" for i in range(X.shape[1])]
    X_test = small_data(60, n=3000)[0]
    for n_trees in (1, 5):
        forest = BlendForest(n_trees=n_trees, random_state=0).fit(X, ratio, weight)
        path = tmp_path / f"forest{n_trees}.npz"
        save_model(path, forest.to_model(names, {}))
        model = load_model(path)
        X_all = np.concatenate([X_test, threshold_rows(forest, X_test)])
        numpy_w = infer.predict(model, X_all)
        if fastinfer.numba is not None:
            assert_array_equal(fastinfer.predict(model, X_all), numpy_w)
        if n_trees == 1:
            assert_array_equal(numpy_w, forest.estimators_[0].predict(X_all).astype(np.float32))
        assert_allclose(numpy_w, sklearn_mean(forest, X_all), rtol=1e-6, atol=1e-7)
        assert model.metadata["forest"]["sample_weights"] == forest.weight_summary_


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
