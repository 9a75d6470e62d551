"""Forest inference compiled with numba, for the training service (Blender's Python has no numba).

Same contract and the same numbers as ``addon.core.infer.predict`` (float32 compares, float32 sum
in tree order, NaN in a read column -> ``ValueError``), bit for bit, on the same compact level-ordered
node arrays (``addon.core.infer.compile_forest``).  Two changes make the walk fast:
- a node's child index and column are packed into one unsigned integer (``left << 16 | column``),
  so a step loads two numbers from the node set (that and the threshold) instead of three, and
  unsigned indices spare numba's negative-index test on each load;
- each tree walks twelve rows at once as twelve independent chains of scalars: the CPU overlaps their
  loads, where a loop over an array of node indices goes through memory at every step (each row's
  columns are read through a view of its row).
Blocks of rows run in parallel on all cores.  Figures: docs/inference.md.  Without numba,
``predict`` is ``addon.core.infer.predict``.
"""

import numpy as np

from addon.core import infer

try:
    import numba
except ImportError:  # the service still works, at numpy speed
    numba = None

BLOCK_ROWS = 256
CHAINS = 12  # rows walked together: 8 took 5-10% more CPU time, 16 no less (docs/inference.md)
_COLUMN_BITS = 16


def predict(model, X):
    """Mean leaf value of the model's trees per row of ``X``: float32 (n,)."""
    if numba is None:
        return infer.predict(model, X)
    X = np.ascontiguousarray(infer.check_input(model, X))
    forest = infer.compile_forest(model)
    out = np.empty(len(X), np.float32)
    if _kernel(X, forest.columns.astype(np.int64), packed_nodes(forest), forest.threshold, forest.value,
               forest.roots.astype(np.uint64), forest.depth, out, BLOCK_ROWS):
        raise infer.nan_error(model, X)
    return out


def packed_nodes(forest):
    """``left << 16 | column`` (uint64) of every node of a ``CompactForest``, with ``column`` the model's own
    column index (the kernel reads X's columns in place)."""
    if forest.columns.size and forest.columns.max() >= 1 << _COLUMN_BITS:
        raise ValueError(f"a split reads column {forest.columns.max()}; the numba kernel packs column "
                         f"indices into {_COLUMN_BITS} bits")
    column = forest.columns[forest.feature] if forest.columns.size else np.zeros_like(forest.feature)
    return (forest.left.astype(np.uint64) << np.uint64(_COLUMN_BITS)) | column.astype(np.uint64)


if numba is not None:
    @numba.njit(inline="always")
    def _step(k, row, packed, threshold):
        # Unsigned indices: numba then skips the negative-index wraparound on every load.
        node = packed[k]
        return (node >> np.uint64(_COLUMN_BITS)) + np.uint64(row[node & np.uint64(0xFFFF)] >= threshold[k])

    @numba.njit(parallel=True, cache=True)
    def _kernel(X, used, packed, threshold, value, roots, depth, out, block):
        n = X.shape[0]
        n_blocks = (n + block - 1) // block
        has_nan = np.zeros(n_blocks, np.bool_)
        lo, hi = (used.min(), used.max() + 1) if used.size else (0, 0)
        for b in numba.prange(n_blocks):
            start = b * block
            stop = min(n, start + block)
            total = np.zeros(stop - start, np.float32)
            for i in range(start, stop):
                row = X[i]
                seen = False
                for j in range(lo, hi):  # a branch-free scan the compiler vectorises
                    seen |= row[j] != row[j]
                if seen:  # NaN somewhere in the span: is it in a column a split reads?
                    for j in used:
                        if np.isnan(row[j]):
                            has_nan[b] = True
            for root in roots:
                i = start
                while i + CHAINS <= stop:
                    k0 = k1 = k2 = k3 = k4 = k5 = k6 = k7 = k8 = k9 = k10 = k11 = root
                    x0, x1, x2, x3, x4, x5 = X[i], X[i + 1], X[i + 2], X[i + 3], X[i + 4], X[i + 5]
                    x6, x7, x8, x9, x10, x11 = X[i + 6], X[i + 7], X[i + 8], X[i + 9], X[i + 10], X[i + 11]
                    for _ in range(depth):
                        # Twelve independent chains, unrolled by hand so they stay in registers.
                        k0 = _step(k0, x0, packed, threshold)
                        k1 = _step(k1, x1, packed, threshold)
                        k2 = _step(k2, x2, packed, threshold)
                        k3 = _step(k3, x3, packed, threshold)
                        k4 = _step(k4, x4, packed, threshold)
                        k5 = _step(k5, x5, packed, threshold)
                        k6 = _step(k6, x6, packed, threshold)
                        k7 = _step(k7, x7, packed, threshold)
                        k8 = _step(k8, x8, packed, threshold)
                        k9 = _step(k9, x9, packed, threshold)
                        k10 = _step(k10, x10, packed, threshold)
                        k11 = _step(k11, x11, packed, threshold)
                    for j, k in enumerate((k0, k1, k2, k3, k4, k5, k6, k7, k8, k9, k10, k11)):
                        total[i - start + j] += value[k]
                    i += CHAINS
                for row in range(i, stop):
                    k = root
                    for _ in range(depth):
                        k = _step(k, X[row], packed, threshold)
                    total[row - start] += value[k]
            for i in range(stop - start):
                out[start + i] = total[i] / np.float32(roots.shape[0])
        return has_nan.any()


def warm_up():
    """Compile the kernel into numba's cache now (``make test`` does it once before its workers
    start: a fresh clone otherwise compiles it in every worker that blends, ~11 s of CPU each)."""
    from addon.core.model import Model, Tree
    split = Tree(feature=[0, -1, -1], threshold=[0.5, 0.0, 0.0], left=[1, -1, -1], right=[2, -1, -1],
                 value=[0.0, 0.25, 0.75])
    predict(Model(["x"], [split]), np.array([[0.0], [1.0]], np.float32))


if __name__ == "__main__":
    warm_up()
