"""Blend weights from a forest with numpy alone: what the add-on runs inside Blender's Python.

Layout (``compile_forest``, shared with the numba kernel of ``trainer.learn.fastinfer``): every tree's
nodes renumbered level by level, so that a node's right child is its left child + 1, all trees in
one set of arrays.  A step is ``k = left[k] + (x[feature[k]] >= threshold[k])``, branch-free; a leaf
points at itself with a NaN threshold (``x >= NaN`` is false), so every row takes the same number
of steps and no test for "at a leaf" is needed.  The arrays are ~12 bytes a node (the bench forest's
5 x ~1400 nodes: 90 KB), so they stay in the CPU cache, where padded heaps of 2**(depth+1) slots a
tree did not.

Traversal: chunks of rows, each walked through all trees at once (one numpy pass covers
rows x trees, so a level costs 6 passes whatever the tree count), the root split read straight from
its column.  Chunks run on a few threads: numpy releases the GIL inside its loops.  Reading only the
columns some split uses keeps a chunk in the cache.  History and figures: docs/inference.md.

Numerics: X is compared as float32 (any real dtype is cast to float32, as scikit-learn does), a
pixel goes right when ``x >= threshold``; +-Inf compares like the largest / smallest finite value
(it goes to the side a huge value goes).  NaN in a column the model reads raises ``ValueError``;
columns the model never reads are not inspected.  Tree values are summed in float32 in tree order
and divided by the tree count, so ``trainer.learn.fastinfer`` reproduces the result bit for bit.
"""

import os
import weakref
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from .blend import masked_weights
from .features import CHUNK_PIXELS, feature_blocks

CHUNK_ROWS = 4096
# Two threads use both cores of a small machine; more gain little on numpy's memory-bound passes.
THREADS = min(2, os.cpu_count() or 1)
_COMPILED = weakref.WeakKeyDictionary()


@dataclass(frozen=True, eq=False)
class CompactForest:
    """A model's trees as one compact level-ordered node set (see the module docstring).

    ``columns``: the model's columns some split reads (``feature`` indexes this list; a leaf's 0
    is never compared, its threshold being NaN); ``roots``: each tree's root node; ``depth``: the
    deepest tree's depth (the steps every row takes).
    """

    columns: np.ndarray
    feature: np.ndarray
    threshold: np.ndarray
    left: np.ndarray
    value: np.ndarray
    roots: np.ndarray
    depth: int


def compile_forest(model):
    """The ``CompactForest`` of ``model``, built once per model object (models are not mutated)."""
    compact = _COMPILED.get(model)
    if compact is None:
        used = np.asarray(model.used_features(), np.intp)
        position = np.zeros(len(model.feature_names), np.intp)
        position[used] = np.arange(len(used))
        parts, roots, offset = [], [], 0
        for tree in model.trees:
            parts.append(_compact_tree(tree, offset, position))
            roots.append(offset)
            offset += tree.n_nodes
        feature, threshold, left, value = (np.concatenate(column) for column in zip(*parts))
        compact = CompactForest(used, feature, threshold, left, value, np.array(roots, np.intp),
                                max(tree.depth() for tree in model.trees))
        _COMPILED[model] = compact
    return compact


def _compact_tree(tree, offset, position):
    # Level order: the children of the nodes at one level, taken in that level's order, left then
    # right, form the next level, so sibling pairs get consecutive new numbers.
    order, level = [], np.zeros(1, np.intp)
    while level.size:
        order.append(level)
        inner = level[tree.feature[level] >= 0]
        level = np.stack([tree.left[inner], tree.right[inner]], axis=1).reshape(-1).astype(np.intp)
    order = np.concatenate(order)
    new = np.empty(len(order), np.intp)
    new[order] = np.arange(len(order))
    is_leaf = tree.feature[order] < 0
    feature = np.where(is_leaf, 0, position[np.maximum(tree.feature[order], 0)]).astype(np.intp)
    threshold = np.where(is_leaf, np.float32(np.nan), tree.threshold[order]).astype(np.float32)
    left = offset + np.where(is_leaf, np.arange(len(order)), new[np.maximum(tree.left[order], 0)])
    value = np.where(is_leaf, tree.value[order], 0).astype(np.float32)
    return feature, threshold, left.astype(np.intp), value


def predict(model, X):
    """Mean leaf value of the model's trees for every row of ``X`` (n, n_features): float32 (n,)."""
    X = check_input(model, X)
    forest = compile_forest(model)
    out = np.empty(len(X), np.float32)
    starts = range(0, len(X), CHUNK_ROWS)
    reads_all = np.array_equal(forest.columns, np.arange(X.shape[1]))  # a compacted model: no copy

    def run(start):
        rows = X[start:start + CHUNK_ROWS]
        chunk = rows if reads_all else np.take(rows, forest.columns, axis=1)
        if _has_nan(chunk):
            return False
        out[start:start + len(chunk)] = _predict_chunk(chunk, forest)
        return True

    if len(starts) > 1 and THREADS > 1:
        with ThreadPoolExecutor(THREADS) as pool:
            finite = all(list(pool.map(run, starts)))
    else:
        finite = all([run(start) for start in starts])
    if not finite:
        raise nan_error(model, X)
    return out


def predict_pixels(model, X, valid, predict_rows=None):
    """Blend weights shaped like ``valid``: the forest on the rows of valid pixels, 0.5 elsewhere.

    Rows of pixels without feature information are never evaluated (a black background costs
    nothing).  ``predict_rows(model, rows)`` swaps in a faster predictor giving the same numbers
    (``trainer.learn.fastinfer.predict``); the default is ``predict``.
    """
    rows = np.asarray(valid, dtype=bool).ravel()
    predicted = np.full(rows.size, 0.5, dtype=np.float32)
    if rows.all():  # no copy of a frame's features when every pixel has some
        predicted = (predict_rows or predict)(model, X)
    elif rows.any():
        predicted[rows] = (predict_rows or predict)(model, X[rows])
    return masked_weights(predicted, valid)


def predict_renders(model, renders, predict_rows=None, chunk_pixels=CHUNK_PIXELS):
    """``(weights, valid)``, both (H, W), of the renders' channel dicts (A, B): their features are
    computed for the model's columns one block of rows at a time (``features.feature_blocks``) and
    handed straight to the forest, so no feature matrix of the whole image is ever held."""
    weights, valid = [], []
    for rows, X, mask in feature_blocks(renders, model.feature_names, chunk_pixels):
        mask = mask.reshape(rows.stop - rows.start, -1)
        weights.append(predict_pixels(model, X, mask, predict_rows))
        valid.append(mask)
    return np.concatenate(weights), np.concatenate(valid)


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


def _has_nan(chunk):
    # One summation pass is cheap; only a non-finite sum (NaN, Inf or overflow) needs the exact test.
    with np.errstate(over="ignore", invalid="ignore"):
        total = chunk.sum(dtype=np.float32)
    return chunk.size and not np.isfinite(total) and np.isnan(chunk).any()


def _predict_chunk(chunk, forest):
    n, width = chunk.shape
    n_trees = len(forest.roots)
    flat = chunk.reshape(-1)
    row_base = np.tile(np.arange(n, dtype=np.intp) * width, n_trees)
    # Tree t's rows are slots t*n .. (t+1)*n; level 0 is read straight from the root's column.
    if forest.depth == 0:
        node = np.repeat(forest.roots, n)
    else:
        node = np.concatenate([(chunk[:, forest.feature[r]] >= forest.threshold[r]) + forest.left[r]
                               for r in forest.roots]).astype(np.intp)
    index, bit = np.empty_like(node), np.empty_like(node)
    x, theta = np.empty(node.size, np.float32), np.empty(node.size, np.float32)
    for _ in range(forest.depth - 1):
        # mode="wrap" skips numpy's slower bounds clipping; indices are in range by construction.
        np.take(forest.feature, node, out=index, mode="wrap")
        index += row_base
        np.take(flat, index, out=x, mode="wrap")
        np.take(forest.threshold, node, out=theta, mode="wrap")
        np.greater_equal(x, theta, out=bit, casting="unsafe")
        np.take(forest.left, node, out=node, mode="wrap")
        node += bit
    values = np.take(forest.value, node, mode="wrap").reshape(n_trees, n)
    total = np.zeros(n, np.float32)
    for tree_values in values:
        total += tree_values
    return total / np.float32(n_trees)
