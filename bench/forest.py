"""Benchmark of the forest: 1280x720 inference time (numpy, numba, scikit-learn) and model size,
and the peak memory of features + inference at 1920x1080.

Data are synthetic but shaped like real path features: 40 of 48 columns hold per-class fractions of
the luminance that sum to 1 per pixel (Dirichlet, a few dominant classes, many near-empty ones),
8 columns are always empty, and the target weight is a nonlinear function of a few fractions plus
noise, clamped to [0, 1] like ``w_opt``.  Timings are the best of a few repeats on a shared machine,
taken in turn in one run so that their ratios hold whatever the load (``load_average`` is printed).
"""

import os
import pathlib
import tempfile
import time
import tracemalloc

import numpy as np

from addon.core import infer
from addon.core.features import model_features
from addon.core.model import load_model, save_model
from addon.core.paths import GROUPS, class_name
from trainer.learn import fastinfer
from trainer.learn.forest import BlendForest

PIXELS_720P = 1280 * 720
SIZE_1080P = (1080, 1920)
DEFAULT_MODEL = pathlib.Path(__file__).resolve().parent.parent / "addon" / "models" / "default.npz"


def synthetic_features(n, rng, n_columns=48, n_active=40):
    """(X float32 (n, n_columns), y float64 (n,)): fractions over ``n_active`` columns, weights."""
    X = np.zeros((n, n_columns), np.float32)
    X[:, :n_active] = rng.dirichlet(0.6 * 0.9 ** np.arange(n_active), size=n)
    signal = 2.0 * (X[:, 0] - X[:, 2]) + 6.0 * X[:, 1] * X[:, 3] + 0.4 * np.sin(20.0 * X[:, 4])
    y = np.clip(0.5 + signal + 0.1 * rng.standard_normal(n), 0.0, 1.0)
    return X, y


def run(quick=False):
    """Figures ``{"name", "value", "unit"}``; ``quick`` trains on fewer samples."""
    rng = np.random.default_rng(0)
    X_train, y_train = synthetic_features(30_000 if quick else 300_000, rng)
    forest = BlendForest(random_state=0).fit(X_train, y_train)
    model = forest.to_model([f"class.{i}" for i in range(X_train.shape[1])], {"bench": True})
    X, _ = synthetic_features(PIXELS_720P, rng)
    repeats = 2 if quick else 3
    fastinfer.predict(model, X[:1])  # compile (or load the cache) outside the timing
    predictors = {"": lambda: infer.predict(model, X)}
    if fastinfer.numba is not None:
        predictors["_numba"] = lambda: fastinfer.predict(model, X)
    predictors["sklearn"] = lambda: [tree.predict(X) for tree in forest.estimators_]
    seconds = _interleaved_best_times(predictors, repeats)
    sklearn_s = seconds.pop("sklearn")
    figures = [{"name": "load_average", "value": os.getloadavg()[0], "unit": "runnable tasks"},
               {"name": "sklearn_predict_ms_720p", "value": 1e3 * sklearn_s, "unit": "ms"}]
    for suffix, spent in seconds.items():
        figures.append({"name": f"infer_ms_720p{suffix}", "value": 1e3 * spent, "unit": "ms"})
        figures.append({"name": f"infer_speedup{suffix}_vs_sklearn", "value": sklearn_s / spent, "unit": "x"})
    figures += [
        {"name": "model_bytes", "value": _model_bytes(model), "unit": "bytes"},
        {"name": "model_nodes", "value": sum(tree.n_nodes for tree in model.trees), "unit": "nodes"},
    ]
    return figures + feature_memory_1080p()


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


def _interleaved_best_times(works, repeats):
    """Best wall time of each work, the works run in turn ``repeats`` times (load drifts alike)."""
    best = {name: float("inf") for name in works}
    for _ in range(repeats):
        for name, work in works.items():
            start = time.perf_counter()
            work()
            best[name] = min(best[name], time.perf_counter() - start)
    return best


def _model_bytes(model):
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "model.npz")
        save_model(path, model)
        return os.path.getsize(path)
