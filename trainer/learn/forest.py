"""The regression forest of section 4 of the paper: path features -> blend weight w in [0, 1].

Each tree is grown by scikit-learn's ``DecisionTreeRegressor`` (squared error, i.e. variance
reduction) on one random half of the samples, its *structure* half; then every leaf value is
replaced by the weight that fits the other, disjoint *refinement* half's samples that reach it best
(section 4.3, ``refine_leaves``; a leaf that no refinement sample reaches takes its parent's
value, see the regularisation below).  Every tree draws its own halves, which is where the trees'
diversity comes from: with ``bootstrap=False`` and every feature tried at every split, trees grown
on the same samples are nearly identical.

Weighted regression (a deviation from the paper, which weighs every sample alike): ``fit`` takes
per-sample weights, and the trainer passes ``(Ya - Yb)^2 / (Y^2 + 1e-2)`` (``trainer.data.dataset``).  The
blend's squared error at a pixel is ``(Ia - Ib)^2 (w - w_unclamped)^2``, so a leaf should minimise
the weighted squared error of ``w``: where A and B nearly agree the target is noise in [0, 1] and
the choice costs nothing, and unweighted those pixels drown the ones where it matters.  The
structure half is grown with scikit-learn's ``sample_weight`` (weighted variance reduction) and
the refinement half's leaf values are (shrunk) weighted means.

The exact leaf target (a deviation from the paper, which averages the clamped w_opt).  With targets
``u = (I - Ib) / (Ia - Ib)`` left unclamped and weights ``s (Ia - Ib)^2`` (``s = 1 / (Y^2 + eps)``,
the relMSE normalisation), the weighted mean of a leaf is ``sum(s (I - Ib)(Ia - Ib)) / sum(s (Ia - Ib)^2)``,
the weight minimising the blend's squared error over the leaf's samples, and clamping it afterwards
keeps it the minimiser within [0, 1].  The mean of per-sample clamped targets is pulled towards 0.5
instead (where B is the noisier estimate, clamping cuts off the samples that say "more than 1").
The splits are scikit-learn's weighted variance reduction on the same ``u`` and weights, which *is*
the exact objective: ``sum s d^2 (u - m)^2 = sum s ((I - Ib) - m d)^2``, the blend's squared error
with leaf weight ``m`` (unclamped), so no criterion of our own is needed.

Regularisation (hierarchical shrinkage): every node's estimate is shrunk towards its parent's by a
prior of ``prior_weight`` average samples, the root's towards 0.5, and only leaves are clamped.  A
leaf of a few light samples (Ia ~ Ib everywhere in it: all weights ~ 0) or of none thus keeps
the estimate of the larger region around it, measured on the same independent refinement samples,
rather than 0.5, the worst weight where one algorithm is clearly better, or its structure-half
mean, which is biased by the split search that chose it (measurements: docs/leaf_target.md).

The sample weights are capped at a quantile: uncapped, a few pixels with a huge contrast (fireflies)
carry most of the weight (measured on the bundled set: the top 1% carried 41% of it and the
effective sample size ``(sum w)^2 / sum w^2`` was 2.5% of n).  ``weight_summary`` gives the
effective sample fraction and the top 1%'s share before and after the cap.

Predictions go through ``addon.core.infer`` -- the numbers the add-on computes from the model file.
"""

import math

import numpy as np
from sklearn.tree import DecisionTreeRegressor

from addon.core.infer import predict as infer_predict
from addon.core.model import MAX_DEPTH, Model, Tree


class BlendForest:
    """Forest of variance-reduction trees with leaf refinement.

    ================  =========  ==========================================================  =======
    parameter         type       meaning                                                     default
    ================  =========  ==========================================================  =======
    n_trees           int        trees in the forest                                         5
    max_depth         int        splits on the longest path, at most 20                      15
    min_samples_leaf  int/float  fewest structure samples in a leaf; a float is a fraction   0.001
                                 of the structure half.  The fraction bounds a tree to
                                 ~1/0.001 leaves whatever the sample count, which keeps
                                 the model file under ~100 KB
    refine            bool       refine leaves on the disjoint half; False grows each tree   True
                                 on all samples and keeps its own leaf means
    bootstrap         bool       grow each tree on a with-replacement resample of its        False
                                 structure samples
    max_features      like       features tried per split, as in scikit-learn                None
                      sklearn    (None = all)
    prior_weight      float      weight, in average (capped) samples, of the prior that      1.0
                                 shrinks every node towards its parent (the root towards
                                 0.5); 0: none, an empty node takes its parent's value
    weight_cap        float      sample weights above this quantile of the positive ones     0.99
                                 are cut to it (1.0: no cap)
    random_state      int/None   seed of the halves, resamples and sklearn's feature order   None
    ================  =========  ==========================================================  =======

    Learned state: ``trees_`` (``addon.core.model.Tree``), ``estimators_`` (the fitted
    scikit-learn trees, their leaf values overwritten with the refined float32 values so their
    ``predict`` is a reference), ``tree_seeds_`` (seed of each tree's row draw, see ``tree_rows``),
    ``n_features_in_``, ``n_samples_``, ``weight_summary_`` (``weight_summary`` of the weights
    before and after the cap).
    """

    def __init__(self, n_trees=5, max_depth=15, min_samples_leaf=0.001, refine=True, bootstrap=False,
                 max_features=None, prior_weight=1.0, weight_cap=0.99, random_state=None):
        if int(n_trees) < 1:
            raise ValueError(f"n_trees must be >= 1, got {n_trees}")
        if not 1 <= int(max_depth) <= MAX_DEPTH:
            raise ValueError(f"max_depth must be in 1..{MAX_DEPTH}, got {max_depth}")
        if not (np.isfinite(prior_weight) and prior_weight >= 0):
            raise ValueError(f"prior_weight must be a finite number >= 0, got {prior_weight}")
        if not 0 < weight_cap <= 1:
            raise ValueError(f"weight_cap must be a quantile in (0, 1], got {weight_cap}")
        self.prior_weight = float(prior_weight)
        self.weight_cap = float(weight_cap)
        self.n_trees = int(n_trees)
        self.max_depth = int(max_depth)
        self.min_samples_leaf = min_samples_leaf
        self.refine = bool(refine)
        self.bootstrap = bool(bootstrap)
        self.max_features = max_features
        self.random_state = random_state

    def fit(self, X, y, sample_weight=None):
        """Grow and refine the trees on features ``X`` (n, d), finite per-sample optimal weights ``y``
        (unclamped ``(I - Ib) / (Ia - Ib)`` for the exact target, or w_opt in [0, 1]) and optional
        non-negative ``sample_weight`` (n,) (default: all 1)."""
        X, y = _check_training_data(X, y)
        raw = _check_sample_weight(sample_weight, len(y))
        sample_weight = cap_weights(raw, self.weight_cap)
        _check_weighted_targets(y, sample_weight)
        self.weight_summary_ = {"cap": float(sample_weight.max()), "before": weight_summary(raw),
                                "after": weight_summary(sample_weight)}
        prior = self.prior_weight * float(sample_weight.mean())
        seeds = np.random.SeedSequence(self.random_state).generate_state(self.n_trees)
        self.tree_seeds_ = [int(s) for s in seeds]
        self.estimators_, self.trees_ = [], []
        for seed in self.tree_seeds_:
            structure, refinement = tree_rows(seed, len(X), self.refine, self.bootstrap)
            estimator = DecisionTreeRegressor(max_depth=self.max_depth, min_samples_leaf=self.min_samples_leaf,
                                              max_features=self.max_features, random_state=seed)
            estimator.fit(X[structure], y[structure], sample_weight=sample_weight[structure])
            # Without refinement the leaves are fitted on the rows that grew the tree.
            rows = refinement if self.refine else structure
            values = refine_leaves(estimator, X[rows], y[rows], sample_weight[rows], prior)
            estimator.tree_.value[:, 0, 0] = values  # sklearn's own predict now gives the refined tree
            self.estimators_.append(estimator)
            self.trees_.append(tree_from_sklearn(estimator, values))
        self.n_features_in_ = X.shape[1]
        self.n_samples_ = len(X)
        self._model = self.to_model([f"column{i}" for i in range(X.shape[1])], {})
        return self

    def predict(self, X):
        """Blend weight of every row of ``X``, float32 (n,), computed by ``addon.core.infer``."""
        self._check_fitted()
        return infer_predict(self._model, X)

    def to_model(self, feature_names, metadata):
        """The fitted forest as a ``Model`` with the given column names; the forest's parameters are
        added to ``metadata`` under ``"forest"``."""
        self._check_fitted()
        if len(feature_names) != self.n_features_in_:
            raise ValueError(f"{len(feature_names)} feature names for a forest fitted on "
                             f"{self.n_features_in_} columns")
        forest = {"n_trees": self.n_trees, "max_depth": self.max_depth,
                  "min_samples_leaf": self.min_samples_leaf, "refine": self.refine,
                  "bootstrap": self.bootstrap, "max_features": self.max_features,
                  "prior_weight": self.prior_weight, "weight_cap": self.weight_cap,
                  "random_state": self.random_state, "n_samples": self.n_samples_,
                  "sample_weights": self.weight_summary_}
        return Model(list(feature_names), self.trees_, {**metadata, "forest": forest})

    def _check_fitted(self):
        if not hasattr(self, "trees_"):
            raise RuntimeError("this BlendForest is not fitted yet: call fit(X, y) first")


def tree_rows(seed, n, refine, bootstrap):
    """Row indices (structure, refinement) of one tree: a random split into halves (the structure
    half gets the odd sample), or all rows and none without refinement; ``bootstrap`` resamples the
    structure rows with replacement."""
    rng = np.random.default_rng(seed)
    order = rng.permutation(n)
    cut = math.ceil(n / 2) if refine else n
    structure, refinement = order[:cut], order[cut:]
    if bootstrap:
        structure = rng.choice(structure, size=len(structure), replace=True)
    return structure, refinement


def refine_leaves(estimator, X, y, sample_weight=None, prior=0.0):
    """Node values of a fitted sklearn tree from the rows ``X`` (targets ``y``, weights
    ``sample_weight``, default all 1): each node's ``sample_weight``-weighted mean of the ``y``
    reaching it, shrunk towards its parent's value by ``prior`` more weight (the root's towards 0.5);
    a node of no weight, with ``prior`` 0, takes its parent's value.  Leaves are clamped to [0, 1]
    and rounded to float32; internal nodes get 0 (the model file stores only leaf values)."""
    tree = estimator.tree_
    weight = np.ones(len(X)) if sample_weight is None else np.asarray(sample_weight, np.float64)
    # decision_path: a (rows, nodes) indicator of every node a row passes through.
    path = estimator.decision_path(X) if len(X) else None
    mass = np.zeros(tree.node_count) if path is None else path.T @ weight
    total = np.zeros(tree.node_count) if path is None else path.T @ (weight * y)
    value = np.empty(tree.node_count)
    parent_value = np.full(tree.node_count, 0.5)
    for node in range(tree.node_count):   # sklearn numbers a parent before its children
        denominator = mass[node] + prior
        value[node] = ((total[node] + prior * parent_value[node]) / denominator if denominator > 0
                       else parent_value[node])
        for child in (tree.children_left[node], tree.children_right[node]):
            if child >= 0:
                parent_value[child] = value[node]
    leaf = tree.children_left < 0
    return np.where(leaf, np.clip(value, 0.0, 1.0), 0.0).astype(np.float32)


def cap_weights(weight, quantile):
    """``weight`` with every value above the ``quantile`` of its positive values cut to it."""
    positive = weight[weight > 0]
    if quantile >= 1.0 or positive.size == 0:
        return weight
    return np.minimum(weight, np.quantile(positive, quantile))


def weight_summary(weight):
    """``effective_sample_fraction`` ``(sum w)^2 / (n sum w^2)`` (1: all alike) and ``top_percent_share``,
    the share of the total carried by the heaviest 1% of the samples (at least one), of finite
    weights >= 0 not all 0.  Scaled by the largest weight first, so weights near the float limit
    give the same figures as small ones."""
    scaled = weight / weight.max()
    heaviest = np.sort(scaled)[::-1][:max(1, len(scaled) // 100)]
    return {"effective_sample_fraction": float(scaled.sum() ** 2 / (len(scaled) * np.sum(scaled ** 2))),
            "top_percent_share": float(heaviest.sum() / scaled.sum())}


def tree_from_sklearn(estimator, values):
    """A model ``Tree`` with the structure of a fitted sklearn tree and the given node values.

    sklearn sends ``x <= t`` left, comparing the float32 input with a float64 ``t``; the paper sends
    ``x >= theta`` right.  For float32 ``x``: ``x <= t`` iff ``x <= t_down`` (``t_down`` the largest
    float32 not above ``t``) iff not ``x >= theta`` with ``theta`` the next float32 above ``t_down``.
    """
    tree = estimator.tree_
    leaf = tree.children_left < 0
    return Tree(feature=np.where(leaf, -1, tree.feature), threshold=np.where(leaf, 0, theta_of(tree.threshold)),
                left=tree.children_left, right=tree.children_right, value=values)


def theta_of(threshold):
    """The float32 ``theta`` with ``x >= theta`` iff ``x > threshold`` for every float32 ``x``."""
    threshold = np.asarray(threshold, np.float64)
    nearest = threshold.astype(np.float32)
    down = np.where(nearest.astype(np.float64) > threshold, np.nextafter(nearest, np.float32(-np.inf)), nearest)
    return np.nextafter(down, np.float32(np.inf))


def _check_sample_weight(sample_weight, n):
    if sample_weight is None:
        return np.ones(n)
    weight = np.asarray(sample_weight, dtype=np.float64)
    if weight.shape != (n,):
        raise ValueError(f"sample weights must have shape ({n},) to match the features, got {weight.shape}")
    bad = ~(np.isfinite(weight) & (weight >= 0))
    if bad.any():
        raise ValueError(f"sample weights must be finite and >= 0: {int(bad.sum())} of {n} are not "
                         f"(first: row {int(np.argmax(bad))}, value {weight[np.argmax(bad)]})")
    if not weight.sum() > 0:
        raise ValueError(f"sample weights are all 0 ({n} rows): nothing to fit")
    return weight


def _check_weighted_targets(y, weight):
    """The weighted sums the trees are grown from (``w y``, ``w y^2``) must be finite: an exact target
    ``u`` of 1e200 comes with a weight ``~1 / u^2``; with a weight of 1 it overflows."""
    with np.errstate(over="ignore", invalid="ignore"):
        bad = ~(np.isfinite(weight * y) & np.isfinite(weight * y * y))
    if bad.any():
        row = int(np.argmax(bad))
        raise ValueError(f"training weight x sample weight overflows (or its square does) in {int(bad.sum())} "
                         f"of {len(y)} rows (first: row {row}, training weight {y[row]}, sample weight "
                         f"{weight[row]}): an unclamped u = (I - Ib) / (Ia - Ib) needs a sample weight "
                         f"~ (Ia - Ib)^2")


def _check_training_data(X, y):
    X = np.asarray(X, dtype=np.float32)
    y = np.asarray(y, dtype=np.float64)
    if X.ndim != 2 or X.shape[0] == 0 or X.shape[1] == 0:
        raise ValueError(f"training features must be a non-empty (n, d) array, got shape {X.shape}")
    if y.shape != (len(X),):
        raise ValueError(f"training weights must have shape ({len(X)},) to match the features, got {y.shape}")
    bad = ~np.isfinite(X).all(axis=1)
    if bad.any():
        raise ValueError(f"training features hold NaN or Inf in {int(bad.sum())} of {len(X)} rows "
                         f"(first: row {int(np.argmax(bad))})")
    bad = ~np.isfinite(y)
    if bad.any():
        raise ValueError(f"training weights must be finite: {int(bad.sum())} of {len(y)} are not "
                         f"(first: row {int(np.argmax(bad))}, value {y[np.argmax(bad)]})")
    return X, y
