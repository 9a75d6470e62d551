"""Benchmark of the forest: 1280x720 inference time (numpy, numba, scikit-learn) and model size.

Data are synthetic but shaped like real path features: 40 of 48 columns hold per-class fractions of
the luminance that sum to 1 per pixel (Dirichlet, a few dominant classes, many near-empty ones),
8 columns are always empty, and the target weight is a nonlinear function of a few fractions plus
noise, clamped to [0, 1] like ``w_opt``.  Timings are the best of a few repeats on a shared machine.
"""

import os
import tempfile
import time

import numpy as np

from addon.core import infer
from addon.core.model import save_model
from trainer import fastinfer
from trainer.forest import BlendForest

PIXELS_720P = 1280 * 720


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
    numpy_s = _best_time(lambda: infer.predict(model, X), repeats)
    sklearn_s = _best_time(lambda: [tree.predict(X) for tree in forest.estimators_], repeats)
    figures = [
        {"name": "infer_ms_720p", "value": 1e3 * numpy_s, "unit": "ms"},
        {"name": "infer_speedup_vs_sklearn", "value": sklearn_s / numpy_s, "unit": "x"},
        {"name": "model_bytes", "value": _model_bytes(model), "unit": "bytes"},
        {"name": "model_nodes", "value": sum(tree.n_nodes for tree in model.trees), "unit": "nodes"},
    ]
    if fastinfer.numba is not None:
        fastinfer.predict(model, X[:1])  # compile (or load the cache) outside the timing
        numba_s = _best_time(lambda: fastinfer.predict(model, X), repeats)
        figures.append({"name": "infer_ms_720p_numba", "value": 1e3 * numba_s, "unit": "ms"})
        figures.append({"name": "infer_speedup_numba_vs_sklearn", "value": sklearn_s / numba_s, "unit": "x"})
    return figures


def _best_time(work, repeats):
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        work()
        times.append(time.perf_counter() - start)
    return min(times)


def _model_bytes(model):
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "model.npz")
        save_model(path, model)
        return os.path.getsize(path)
