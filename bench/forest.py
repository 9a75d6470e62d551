"""Benchmark of the forest: 1280x720 inference time (numpy, numba, scikit-learn) and model size,
and the peak memory of features + inference at 1920x1080.

Three forests, each timed against scikit-learn's ``predict`` on the same trees and rows:
- the bench forest (no suffix): 5 trees of depth 15 fitted on synthetic data shaped like real path
  features: 40 of 48 columns hold per-class fractions of the luminance that sum to 1 per pixel
  (Dirichlet, a few dominant classes, many near-empty ones), 8 columns are always empty, and the
  target weight is a nonlinear function of a few fractions plus noise, clamped to [0, 1] like ``w_opt``;
- ``_paper``: the same data with smaller leaves, a model file of ~100 KB (the paper's size);
- ``_default``: the bundled model, on the features of a synthetic 1280x720 render pair
  (``synthetic_pair``, through ``model_features``), its trees handed to scikit-learn by ``sklearn_trees``.
Timings are medians of a few repeats on a shared machine, taken in turn in one run so that their
ratios hold whatever the load (``load_average`` at the start and end is printed); the CPU-time
ratios (``infer_cpu_speedup*``) compare the work per core.  Figures: docs/inference.md.
"""

import os
import pathlib
import tempfile
import time
import tracemalloc

import numpy as np
from sklearn.tree import DecisionTreeRegressor
from sklearn.tree._tree import NODE_DTYPE, Tree as SklearnTree

from addon.core import infer
from addon.core.features import model_features
from addon.core.model import load_model, save_model
from addon.core.paths import GROUPS, class_name
from trainer.learn import fastinfer
from trainer.learn.forest import BlendForest

PIXELS_720P = 1280 * 720
SIZE_1080P = (1080, 1920)
DEFAULT_MODEL = pathlib.Path(__file__).resolve().parent.parent / "addon" / "models" / "default.npz"
# Leaves of at least 0.04% of the structure samples: a model file of ~100 KB, the paper's size.
PAPER_MIN_SAMPLES_LEAF = 0.0004
_SKLEARN_UNDEFINED = -2  # scikit-learn's feature and threshold of a leaf


def synthetic_features(n, rng, n_columns=48, n_active=40):
    """(X float32 (n, n_columns), y float64 (n,)): fractions over ``n_active`` columns, weights."""
    X = np.zeros((n, n_columns), np.float32)
    X[:, :n_active] = rng.dirichlet(0.6 * 0.9 ** np.arange(n_active), size=n)
    signal = 2.0 * (X[:, 0] - X[:, 2]) + 6.0 * X[:, 1] * X[:, 3] + 0.4 * np.sin(20.0 * X[:, 4])
    y = np.clip(0.5 + signal + 0.1 * rng.standard_normal(n), 0.0, 1.0)
    return X, y


def run(quick=False):
    """Figures ``{"name", "value", "unit"}``; ``quick`` trains on fewer samples and repeats less."""
    rng = np.random.default_rng(0)
    X_train, y_train = synthetic_features(30_000 if quick else 300_000, rng)
    X, _ = synthetic_features(PIXELS_720P, rng)
    repeats = 2 if quick else 5
    figures = [{"name": "load_average", "value": os.getloadavg()[0], "unit": "runnable tasks"}]
    names = [f"class.{i}" for i in range(X_train.shape[1])]
    for suffix, min_samples_leaf in (("", 0.001), ("_paper", PAPER_MIN_SAMPLES_LEAF)):
        forest = BlendForest(random_state=0, min_samples_leaf=min_samples_leaf).fit(X_train, y_train)
        model = forest.to_model(names, {"bench": True})
        figures += inference_figures(model, forest.estimators_, X, repeats, suffix)
    bundled = load_model(DEFAULT_MODEL)
    X_bundled, _ = model_features(synthetic_pair((720, 1280), bundled.feature_names, rng), bundled.feature_names)
    figures += inference_figures(bundled, sklearn_trees(bundled), X_bundled, repeats, "_default")
    figures.append({"name": "load_average_end", "value": os.getloadavg()[0], "unit": "runnable tasks"})
    return figures + feature_memory_1080p()


def inference_figures(model, sklearn_estimators, X, repeats, suffix):
    """Median wall and CPU times of numpy, numba and scikit-learn's per-tree ``predict`` on ``X``, run in
    turn ``repeats`` times; raises if their predictions differ (a fast wrong answer is no figure)."""
    fastinfer.predict(model, X[:1])  # compile (or load the cache) outside the timing
    works = {"": lambda: infer.predict(model, X)}
    if fastinfer.numba is not None:
        works["_numba"] = lambda: fastinfer.predict(model, X)
    works["sklearn"] = lambda: np.mean([tree.predict(X) for tree in sklearn_estimators], axis=0)
    wall, cpu, results = _interleaved_times(works, repeats)
    _check_same_predictions(results, suffix)
    sklearn_wall, sklearn_cpu = wall.pop("sklearn"), cpu.pop("sklearn")
    figures = [{"name": f"sklearn_predict_ms_720p{suffix}", "value": 1e3 * sklearn_wall, "unit": "ms"}]
    for path, spent in wall.items():
        figures += [{"name": f"infer_ms_720p{path}{suffix}", "value": 1e3 * spent, "unit": "ms"},
                    {"name": f"infer_speedup{path}_vs_sklearn{suffix}", "value": sklearn_wall / spent, "unit": "x"},
                    {"name": f"infer_cpu_speedup{path}_vs_sklearn{suffix}", "value": sklearn_cpu / cpu[path],
                     "unit": "x"}]
    return figures + [
        {"name": f"model_bytes{suffix}", "value": _model_bytes(model), "unit": "bytes"},
        {"name": f"model_nodes{suffix}", "value": sum(tree.n_nodes for tree in model.trees), "unit": "nodes"},
    ]


def sklearn_trees(model):
    """scikit-learn ``DecisionTreeRegressor``s making the same decisions as ``model``'s trees, to time
    scikit-learn's ``predict`` on a model that exists only as a file (the bundled one).

    scikit-learn goes right when ``x > t``, the model when ``x >= threshold`` (float32): for float32
    ``x`` the two agree with ``t`` the largest float32 below ``threshold``."""
    estimators = []
    for tree in model.trees:
        leaf = tree.feature < 0
        nodes = np.zeros(tree.n_nodes, NODE_DTYPE)
        nodes["left_child"], nodes["right_child"] = tree.left, tree.right
        nodes["feature"] = np.where(leaf, _SKLEARN_UNDEFINED, tree.feature)
        below = np.nextafter(tree.threshold, np.float32(-np.inf))
        nodes["threshold"] = np.where(leaf, _SKLEARN_UNDEFINED, below.astype(np.float64))
        nodes["n_node_samples"], nodes["weighted_n_node_samples"] = 1, 1.0
        state = {"max_depth": tree.depth(), "node_count": tree.n_nodes, "nodes": nodes,
                 "values": tree.value.astype(np.float64).reshape(-1, 1, 1)}
        sklearn_tree = SklearnTree(len(model.feature_names), np.ones(1, np.intp), 1)
        sklearn_tree.__setstate__(state)
        estimator = DecisionTreeRegressor()
        estimator.tree_, estimator.n_outputs_ = sklearn_tree, 1
        estimator.n_features_in_ = estimator.max_features_ = len(model.feature_names)
        estimators.append(estimator)
    return estimators


def feature_memory_1080p():
    """Peak bytes allocated by features + inference of the bundled model on a synthetic 1920x1080
    pair (the inputs excluded): streamed into the forest as the service's blend does, and as the
    model's feature matrix the add-on's numpy inference reads."""
    model = load_model(DEFAULT_MODEL)
    renders = synthetic_pair(SIZE_1080P, model.feature_names, np.random.default_rng(0))
    height, width = SIZE_1080P
    figures = []
    for name, work in (("features_peak_bytes_1080p", lambda: infer.predict_renders(model, renders, fastinfer.predict)),
                       ("features_matrix_peak_bytes_1080p", lambda: model_features(renders, model.feature_names))):
        tracemalloc.start()
        work()
        figures.append({"name": name, "value": tracemalloc.get_traced_memory()[1], "unit": "bytes"})
        tracemalloc.stop()
    figures.append({"name": "features_input_bytes_1080p", "unit": "bytes",
                    "value": sum(a.nbytes for a in {id(a): a for r in renders for a in r.values()}.values())})
    figures.append({"name": "features_output_bytes_1080p", "unit": "bytes",
                    "value": height * width * 4 * len(model.feature_names)})
    return figures


def synthetic_pair(shape, names, rng, extra_classes=30):
    """Channel dicts of an A (Cycles: groups) and a B (Mitsuba: the classes in ``names`` and
    ``extra_classes`` more) render with R, G, B.  Channels share a small pool of random images, so
    1080p costs ~0.2 GB of input while every channel is still read and summed on its own."""
    pool = [rng.random(shape, dtype=np.float32) for _ in range(8)]
    classes = [n for n in names if n.startswith("class.")]
    classes += [f"class.{class_name(i)}" for i in range(1, 400)][:extra_classes]
    a = {f"group.{group}.{c}": pool[(i + k) % 8] for i, group in enumerate(GROUPS) for k, c in enumerate("RGB")}
    b = {f"{column}.{c}": pool[(i + k) % 8] for i, column in enumerate(dict.fromkeys(classes))
         for k, c in enumerate("RGB")}
    for render, offset in ((a, 0), (b, 3)):
        render.update({c: pool[offset + k] for k, c in enumerate("RGB")})
    return a, b


def _interleaved_times(works, repeats):
    """Median wall and CPU seconds of each work, the works run in turn ``repeats`` times (load drifts
    alike for all), and each work's last result.  CPU time counts every thread of the process, so a
    ratio of CPU times compares the work done per core, which holds better than wall time when
    other jobs take the cores."""
    wall, cpu, results = ({name: [] for name in works}, {name: [] for name in works}, {})
    for _ in range(repeats):
        for name, work in works.items():
            start_wall, start_cpu = time.perf_counter(), time.process_time()
            results[name] = work()
            wall[name].append(time.perf_counter() - start_wall)
            cpu[name].append(time.process_time() - start_cpu)
    return ({name: float(np.median(times)) for name, times in wall.items()},
            {name: float(np.median(times)) for name, times in cpu.items()}, results)


def _check_same_predictions(results, suffix):
    for path, predicted in results.items():
        error = float(np.max(np.abs(predicted - results["sklearn"]), initial=0.0))
        if error > 1e-6:
            raise AssertionError(f"inference{path}{suffix} differs from scikit-learn's predict by {error}")
    if "_numba" in results and not np.array_equal(results["_numba"], results[""]):
        raise AssertionError(f"numba and numpy inference{suffix} are not bit-identical")


def _model_bytes(model):
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "model.npz")
        save_model(path, model)
        return os.path.getsize(path)
