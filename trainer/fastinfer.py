"""Forest inference compiled with numba, for the training service (Blender's Python has no numba).

Same contract and the same numbers as ``addon.core.infer.predict`` (float32 compares, float32 sum
in tree order, NaN in a read column -> ``ValueError``), bit for bit, and the same compiled heap
form of the trees: every step is branch-free (``k = 2k + (x >= theta)``), and a block of rows
walks a tree level by level together so that the independent rows overlap their memory reads.
Measured against walking child pointers one row at a time until its leaf (fewer steps, but
unpredictable branches and one dependent chain), the blocked heap walk was about twice as fast.
Blocks run on all cores.  Without numba, ``predict`` is ``addon.core.infer.predict``.
"""

import numpy as np

from addon.core import infer

try:
    import numba
except ImportError:  # the service still works, at numpy speed
    numba = None

BLOCK_ROWS = 64


def predict(model, X):
    """Mean leaf value of the model's trees per row of ``X``: float32 (n,)."""
    if numba is None:
        return infer.predict(model, X)
    X = np.ascontiguousarray(infer.check_input(model, X))
    out = np.empty(len(X), np.float32)
    used = np.asarray(model.used_features(), np.int64)
    if _kernel(X, used, *_stacked_heaps(model), out, BLOCK_ROWS):
        raise infer.nan_error(model, X)
    return out


def _stacked_heaps(model):
    """The heaps of ``infer.compile_forest`` as (trees, slots) arrays, split columns indexing X."""
    columns, heaps = infer.compile_forest(model)
    slots = max(len(split) for split, _, _, _ in heaps)
    split = np.zeros((len(heaps), slots), np.int64)
    threshold = np.zeros((len(heaps), slots), np.float32)
    value = np.zeros((len(heaps), slots), np.float32)
    for t, (tree_split, tree_threshold, tree_value, _) in enumerate(heaps):
        # The kernel reads X itself, so heap columns go back to X's numbering; with no column read
        # at all, every tree is a single leaf and the zero split slots are never used.
        if columns is not None and columns.size:
            tree_split = columns[tree_split]
        split[t, :len(tree_split)] = tree_split
        threshold[t, :len(tree_threshold)] = tree_threshold
        value[t, :len(tree_value)] = tree_value
    depth = np.array([d for _, _, _, d in heaps], np.int64)
    return split, threshold, value, depth


if numba is not None:
    @numba.njit(parallel=True, cache=True)
    def _kernel(X, used, split, threshold, value, depth, out, block):
        n = X.shape[0]
        n_blocks = (n + block - 1) // block
        has_nan = np.zeros(n_blocks, np.bool_)
        n_trees = split.shape[0]
        for b in numba.prange(n_blocks):
            start = b * block
            rows = min(n, start + block) - start
            node = np.empty(rows, np.int64)
            total = np.zeros(rows, np.float32)
            for i in range(rows):
                for j in used:
                    if np.isnan(X[start + i, j]):
                        has_nan[b] = True
            for t in range(n_trees):
                node[:] = 1
                for _ in range(depth[t]):
                    for i in range(rows):
                        k = node[i]
                        node[i] = 2 * k + (X[start + i, split[t, k]] >= threshold[t, k])
                for i in range(rows):
                    total[i] += value[t, node[i]]
            for i in range(rows):
                out[start + i] = total[i] / np.float32(n_trees)
        return has_nan.any()
