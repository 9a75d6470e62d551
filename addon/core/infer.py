"""Blend weights from a forest with numpy alone: what the add-on runs inside Blender's Python.

Each tree is compiled to a *perfect* binary tree of its depth ``D`` stored in heap order (root 1,
node ``k`` has children ``2k`` and ``2k+1``, the bottom row is slots ``2**D .. 2**(D+1)-1``).  A
leaf above the bottom row is copied to every bottom slot under it, so the splits below it may route
a pixel anywhere and still give the leaf's value.  Every pixel then takes exactly ``D`` steps of
pure index arithmetic -- no child-pointer lookup, no test for "already at a leaf" -- over chunks of
rows that fit in the CPU cache, reading only the columns some split uses.

Speed: a step is ~7 numpy passes (3 gathers) over a chunk, so the cost is set by depth x trees x
pixels, not by node count: a 5 x depth-15 forest at 1280x720 is ~69 M pixel-steps, a few hundred
ms in numpy.  ``trainer.fastinfer`` runs the same heaps compiled with numba.

Numerics: X is compared as float32 (any real dtype is cast to float32, as scikit-learn does), a
pixel goes right when ``x >= threshold``; +-Inf compares like the largest / smallest finite value
(it goes to the side a huge value goes).  NaN in a column the model reads raises ``ValueError``;
columns the model never reads are not inspected.  Tree values are summed in float32 in tree order
and divided by the tree count, so ``trainer.fastinfer`` reproduces the result bit for bit.
"""

import numpy as np

from .blend import masked_weights

CHUNK_ROWS = 8192


def predict(model, X):
    """Mean leaf value of the model's trees for every row of ``X`` (n, n_features): float32 (n,)."""
    X = check_input(model, X)
    columns, heaps = compile_forest(model)
    out = np.empty(len(X), np.float32)
    for start in range(0, len(X), CHUNK_ROWS):
        rows = X[start:start + CHUNK_ROWS]
        chunk = rows if columns is None else np.take(rows, columns, axis=1)
        if _has_nan(chunk):
            raise nan_error(model, X)
        out[start:start + len(rows)] = _predict_chunk(np.ascontiguousarray(chunk), heaps)
    return out


def predict_pixels(model, X, valid, predict_rows=None):
    """Blend weights shaped like ``valid``: the forest on the rows of valid pixels, 0.5 elsewhere.

    Rows of pixels without feature information are never evaluated (a black background costs
    nothing).  ``predict_rows(model, rows)`` swaps in a faster predictor giving the same numbers
    (``trainer.fastinfer.predict``); the default is ``predict``.
    """
    rows = np.asarray(valid, dtype=bool).ravel()
    predicted = np.full(rows.size, 0.5, dtype=np.float32)
    if rows.any():
        predicted[rows] = (predict_rows or predict)(model, X[rows])
    return masked_weights(predicted, valid)


def check_input(model, X):
    """``X`` as a 2-D float32 array with the model's column count, or a ``ValueError`` saying why."""
    X = np.asarray(X)
    if X.ndim != 2 or X.shape[1] != len(model.feature_names):
        raise ValueError(f"features must be an (n, {len(model.feature_names)}) array for this model, "
                         f"got shape {X.shape}")
    if X.dtype.kind not in "fiub":
        raise ValueError(f"features must be real numbers, got dtype {X.dtype}")
    return X.astype(np.float32, copy=False)


def nan_error(model, X):
    """The ``ValueError`` for NaN in the columns ``model`` reads (called once NaN was seen)."""
    used = model.used_features()
    bad = np.isnan(X[:, used])
    rows = np.flatnonzero(bad.any(axis=1))
    name = model.feature_names[used[int(np.argmax(bad[rows[0]]))]]
    return ValueError(f"features hold NaN in {len(rows)} of {len(X)} rows (first: row {rows[0]}, "
                      f"column {name!r}); fix the feature extraction or drop those pixels")


def compile_forest(model):
    """(columns read, per-tree (split column, threshold, leaf value, depth) heap arrays).

    ``columns`` is None when the model reads every column in order (no copy is needed); split
    columns index the chunk of read columns.
    """
    used = model.used_features()
    columns = None if used == list(range(len(model.feature_names))) else np.asarray(used, np.intp)
    position = np.zeros(len(model.feature_names), np.intp)
    position[used] = np.arange(len(used))
    return columns, [_heap(tree, position) for tree in model.trees]


def _heap(tree, position):
    depth = tree.depth()
    split = np.zeros(2 ** (depth + 1), np.intp)
    threshold = np.zeros(2 ** (depth + 1), np.float32)
    value = np.zeros(2 ** (depth + 1), np.float32)
    nodes, slots = np.zeros(1, np.intp), np.ones(1, np.intp)
    for level in range(depth + 1):
        leaf = tree.feature[nodes] < 0
        # A leaf at this level fills the 2**(depth - level) bottom slots below its heap slot.
        span = 2 ** (depth - level)
        value[slots[leaf, None] * span + np.arange(span)] = tree.value[nodes[leaf], None]
        inner, inner_slots = nodes[~leaf], slots[~leaf]
        split[inner_slots] = position[tree.feature[inner]]
        threshold[inner_slots] = tree.threshold[inner]
        nodes = np.concatenate([tree.left[inner], tree.right[inner]])
        slots = np.concatenate([2 * inner_slots, 2 * inner_slots + 1])
    return split, threshold, value, depth


def _has_nan(chunk):
    # One summation pass is cheap; only a non-finite sum (NaN, Inf or overflow) needs the exact test.
    with np.errstate(over="ignore"):
        total = chunk.sum(dtype=np.float32)
    return chunk.size and not np.isfinite(total) and np.isnan(chunk).any()


def _predict_chunk(chunk, heaps):
    n, width = chunk.shape
    flat = chunk.reshape(-1)
    row_base = np.arange(n, dtype=np.intp) * width
    node, index, bit = (np.empty(n, np.intp) for _ in range(3))
    x, theta = np.empty(n, np.float32), np.empty(n, np.float32)
    total = np.zeros(n, np.float32)
    for split, threshold, value, depth in heaps:
        node[:] = 1
        for _ in range(depth):
            # mode="wrap" skips numpy's slower bounds clipping; indices are in range by construction.
            np.take(split, node, out=index, mode="wrap")
            index += row_base
            np.take(flat, index, out=x, mode="wrap")
            np.take(threshold, node, out=theta, mode="wrap")
            np.greater_equal(x, theta, out=bit, casting="unsafe")
            node += node
            node += bit
        total += np.take(value, node, mode="wrap")
    return total / np.float32(len(heaps))
