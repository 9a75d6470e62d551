"""A feature matrix stored for one model in a quarter of its float32 size, losslessly for that model.

The render-and-blend job hands the add-on its features through a file (``features.npz``); at 1280x720
the float32 matrix of the bundled model's columns was 259 MB, twice the two renders' EXRs.  A forest
only ever asks ``x >= threshold`` with the thresholds of its splits, so what decides a value's path is
how many of its column's distinct thresholds lie at or below it (its *code*).  ``encode`` stores that
count, in one byte for columns with fewer than 255 thresholds and two otherwise.  Columns no split
reads are not stored.

The add-on never turns codes back into values: ``code_model`` is the same forest reading the codes,
every split ``x >= t_k`` (t_k the k-th of its column's sorted thresholds) turned into ``code >= k``,
which is the same decision, so the weights are the same bit for bit; ``code_matrix`` gives it the
codes as float32.  NaN keeps a code of its own and comes back as NaN, so the inference still refuses
it, naming the column.  (Decoding to threshold values first, at 1920x1080: 2.9 s; these: 0.2 s.)
"""

import weakref
from dataclasses import replace

import numpy as np

_WIDE = 254  # more thresholds than this: two bytes (one byte keeps 255 for NaN)
_TABLES = weakref.WeakKeyDictionary()
_CODE_MODELS = weakref.WeakKeyDictionary()


def levels(model):
    """Per column the model's splits read: (column, sorted distinct float32 thresholds)."""
    found = {}
    for tree in model.trees:
        inner = tree.feature >= 0
        for column, threshold in zip(tree.feature[inner], tree.threshold[inner]):
            found.setdefault(int(column), set()).add(np.float32(threshold))
    return [(column, np.array(sorted(found[column]), np.float32)) for column in sorted(found)]


def _widths(model):
    """``{"codes8": [...], "codes16": [...]}``: the ``levels`` of the one-byte and the two-byte
    columns, built once per model object (models are not mutated)."""
    widths = _TABLES.get(model)
    if widths is None:
        columns = levels(model)
        widths = {"codes8": [(c, t) for c, t in columns if len(t) <= _WIDE],
                  "codes16": [(c, t) for c, t in columns if len(t) > _WIDE]}
        _TABLES[model] = widths
    return widths


def encode(model, X):
    """``{"codes8": uint8 (n, k8), "codes16": uint16 (n, k16)}``: the codes of the model's columns
    of ``X``, one-byte columns first, in ``levels`` order within each width."""
    encoder = Encoder(model, len(X))
    encoder.put(0, X)
    return encoder.arrays


class Encoder:
    """The codes of ``n`` rows filled block by block (``put``), so that no float32 matrix of the
    whole image is ever held (a 1920x1080 frame's is 0.4 GB, and numpy's int64 search results of
    every column at once were 0.8 GB more)."""

    def __init__(self, model, n):
        self.widths = _widths(model)
        self.arrays = {key: np.zeros((n, len(columns)), dtype)
                       for (key, columns), dtype in zip(self.widths.items(), (np.uint8, np.uint16))}

    def put(self, start, X):
        """The codes of ``X``'s rows, rows ``start`` .. ``start + len(X)`` of the image."""
        X = np.asarray(X, np.float32)
        for key, columns in self.widths.items():
            out = self.arrays[key][start:start + len(X)]
            for j, (column, thresholds) in enumerate(columns):
                values = X[:, column]
                code = np.searchsorted(thresholds, values, side="right")
                code[np.isnan(values)] = len(thresholds) + 1
                out[:, j] = code


def code_model(model):
    """``model`` reading codes: its columns in the stored order (one-byte, then two-byte) and each
    split's threshold replaced by its rank among its column's thresholds (built once per model)."""
    coded = _CODE_MODELS.get(model)
    if coded is None:
        coded = _CODE_MODELS[model] = _code_model(model, _widths(model))
    return coded


def code_matrix(model, codes):
    """The float32 (n, columns of ``code_model``) matrix of ``encode``'s codes, NaN's code as NaN (the
    inference refuses it, naming the column); a ``ValueError`` when the codes do not fit the model."""
    widths = _widths(model)
    stored = _checked(model, widths, codes)
    columns = widths["codes8"] + widths["codes16"]
    if not columns:  # a forest of single leaves reads nothing; its code model names one column
        return np.zeros((len(stored["codes8"]), 1), np.float32)
    X = np.concatenate([stored[key] for key in widths], axis=1, dtype=np.float32)
    if len(X):
        for j in np.flatnonzero(X.max(axis=0) > [len(t) for _, t in columns]):
            column, thresholds = columns[j]
            nan_code = len(thresholds) + 1
            if X[:, j].max() > nan_code:
                raise _foreign(model, column, X[:, j].max(), thresholds)
            X[X[:, j] == nan_code, j] = np.nan
    return X


def _code_model(model, widths):
    from .model import Model
    columns = widths["codes8"] + widths["codes16"]
    position = {column: j for j, (column, _) in enumerate(columns)}
    rank = {column: {float(t): k + 1 for k, t in enumerate(thresholds)} for column, thresholds in columns}
    trees = []
    for tree in model.trees:
        inner = tree.feature >= 0
        feature, threshold = np.full_like(tree.feature, -1), np.zeros_like(tree.threshold)
        feature[inner] = [position[int(c)] for c in tree.feature[inner]]
        threshold[inner] = [rank[int(c)][float(t)] for c, t in zip(tree.feature[inner], tree.threshold[inner])]
        trees.append(replace(tree, feature=feature, threshold=threshold))
    names = [model.feature_names[column] for column, _ in columns] or model.feature_names[:1]
    return Model(names, trees, dict(model.metadata))


def _checked(model, widths, codes):
    stored = {key: np.asarray(codes[key]) for key in widths}
    shapes = {key: array.shape for key, array in stored.items()}
    if any(array.shape[1] != len(widths[key]) for key, array in stored.items()) or \
            len(stored["codes8"]) != len(stored["codes16"]):
        raise ValueError(f"feature codes of shapes {shapes['codes8']} and {shapes['codes16']} do not fit this model "
                         f"({len(widths['codes8'])} one-byte and {len(widths['codes16'])} two-byte columns)")
    return stored


def _foreign(model, column, code, thresholds):
    return ValueError(f"feature code {int(code)} of column {model.feature_names[column]!r} is "
                      f"beyond its {len(thresholds)} thresholds: another model's codes")
