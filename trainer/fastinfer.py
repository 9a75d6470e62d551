"""Forest inference compiled with numba, for the training service (Blender's Python has no numba).

Same contract and the same numbers as ``addon.core.infer.predict`` (float32 compares, float32 sum
in tree order, NaN in a read column -> ``ValueError``), bit for bit.

Layout: all trees' nodes in one compact array set, renumbered level by level so that a node's right
child is its left child + 1; a step is then ``k = left[k] + (x[feature[k]] >= threshold[k])``,
branch-free.  A leaf points at itself with a NaN threshold (``x >= NaN`` is always false), so every
row simply takes the tree's depth in steps.  A block of rows walks a tree level by level together,
so independent rows overlap their memory reads.  The compact arrays (about 12 bytes a node, ~85 KB
for a ~100 KB model) stay in the L2 cache; the padded heaps of ``addon.core.infer`` (2**(D+1) slots a
tree, ~5 MB at depth 15) did not, and measured side by side in one run on this machine the compact
walk took 0.45-0.55x the heap walk's time.  Blocks run on all cores.  Without numba, ``predict`` is
``addon.core.infer.predict``.
"""

import numpy as np

from addon.core import infer

try:
    import numba
except ImportError:  # the service still works, at numpy speed
    numba = None

BLOCK_ROWS = 256


def predict(model, X):
    """Mean leaf value of the model's trees per row of ``X``: float32 (n,)."""
    if numba is None:
        return infer.predict(model, X)
    X = np.ascontiguousarray(infer.check_input(model, X))
    out = np.empty(len(X), np.float32)
    used = np.asarray(model.used_features(), np.int64)
    if _kernel(X, used, *compact_forest(model), out, BLOCK_ROWS):
        raise infer.nan_error(model, X)
    return out


def compact_forest(model):
    """(feature, threshold, left, value, roots, depths): every tree renumbered level by level."""
    parts, roots, offset = [], [], 0
    for tree in model.trees:
        parts.append(_compact_tree(tree, offset))
        roots.append(offset)
        offset += len(tree.feature)
    feature, threshold, left, value = (np.concatenate(column) for column in zip(*parts))
    depths = np.array([tree.depth() for tree in model.trees], np.int64)
    return feature, threshold, left, value, np.array(roots, np.int64), depths


def _compact_tree(tree, offset):
    # Level order: the children of the nodes at one level, taken in that level's order, left then
    # right, form the next level, so sibling pairs get consecutive new numbers.
    order, level = [], np.zeros(1, np.int64)
    while level.size:
        order.append(level)
        inner = level[tree.feature[level] >= 0]
        level = np.stack([tree.left[inner], tree.right[inner]], axis=1).reshape(-1).astype(np.int64)
    order = np.concatenate(order)
    new = np.empty(len(order), np.int64)
    new[order] = np.arange(len(order))
    is_leaf = tree.feature[order] < 0
    feature = np.where(is_leaf, 0, tree.feature[order]).astype(np.int64)
    threshold = np.where(is_leaf, np.float32(np.nan), tree.threshold[order]).astype(np.float32)
    left = offset + np.where(is_leaf, np.arange(len(order)), new[np.maximum(tree.left[order], 0)])
    value = np.where(is_leaf, tree.value[order], 0).astype(np.float32)
    return feature, threshold, left.astype(np.int64), value


if numba is not None:
    @numba.njit(parallel=True, cache=True)
    def _kernel(X, used, feature, threshold, left, value, roots, depths, out, block):
        n = X.shape[0]
        n_blocks = (n + block - 1) // block
        has_nan = np.zeros(n_blocks, np.bool_)
        n_trees = roots.shape[0]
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
                node[:] = roots[t]
                for _ in range(depths[t]):
                    for i in range(rows):
                        k = node[i]
                        node[i] = left[k] + (X[start + i, feature[k]] >= threshold[k])
                for i in range(rows):
                    total[i] += value[node[i]]
            for i in range(rows):
                out[start + i] = total[i] / np.float32(n_trees)
        return has_nan.any()
