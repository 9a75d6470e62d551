"""A feature matrix stored for one model in a quarter of its float32 size, losslessly for that model.

The render-and-blend job hands the add-on its features through a file (``features.npz``); at 1280x720
the float32 matrix of the bundled model's columns was 259 MB, twice the two renders' EXRs.  A forest
only ever asks ``x >= threshold`` with the thresholds of its splits, so what decides a value's path is
how many of its column's distinct thresholds lie at or below it (its *code*).  ``encode`` stores that
count, in one byte for columns with fewer than 255 thresholds and two otherwise; ``decode`` gives back
a float32 matrix whose every split goes the same way as the original's: code 0 becomes -Inf (below
every threshold), code c the c-th threshold.  NaN keeps a code of its own and comes back as NaN, so
the inference still refuses it.  Columns no split reads are not stored and come back as 0 (the
inference never reads them).  The decoded values are not the features: only this model may read them.
"""

import weakref

import numpy as np

_WIDE = 254  # more thresholds than this: two bytes (one byte keeps 255 for NaN)
_TABLES = weakref.WeakKeyDictionary()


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


def decode(model, codes):
    """The float32 (n, n_features) matrix of ``encode``'s codes: the same decisions for ``model``;
    a ``ValueError`` when the codes do not fit the model (another model's file)."""
    widths = _widths(model)
    stored = {key: np.asarray(codes[key]) for key in widths}
    shapes = {key: array.shape for key, array in stored.items()}
    if any(array.shape[1] != len(widths[key]) for key, array in stored.items()) or \
            len(stored["codes8"]) != len(stored["codes16"]):
        raise ValueError(f"feature codes of shapes {shapes['codes8']} and {shapes['codes16']} do not fit this model "
                         f"({len(widths['codes8'])} one-byte and {len(widths['codes16'])} two-byte columns)")
    X = np.zeros((len(stored["codes8"]), len(model.feature_names)), np.float32)
    for key, columns in widths.items():
        for j, (column, thresholds) in enumerate(columns):
            table = np.concatenate([[-np.inf], thresholds, [np.nan]]).astype(np.float32)
            code = stored[key][:, j]
            if code.size and code.max() >= len(table):
                raise ValueError(f"feature code {int(code.max())} of column {model.feature_names[column]!r} is "
                                 f"beyond its {len(thresholds)} thresholds: another model's codes")
            X[:, column] = table[code]
    return X
