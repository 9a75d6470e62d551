"""The blend-weight forest as plain data, and its file format (numpy + stdlib, no pickle).

A ``Model`` is what the trainer hands to the add-on: the feature column names it reads, a list of
regression trees, and JSON metadata saying how it was trained, among it ``"algorithms"``, the pair
(``{"a": "cycles", "b": "sppm"}``) that the add-on checks against the pair of a job (``Model.algorithms``).  A pixel's weight is the mean of the
trees' leaf values (``addon.core.infer.predict``).

Tree nodes follow the paper's split rule: at an internal node a pixel goes to ``right`` when
``phi[feature] >= threshold`` and to ``left`` otherwise, compared in float32.  Leaves have
``feature == left == right == -1``; ``value`` is the leaf's weight in [0, 1] and is 0 (unused) at
internal nodes.  Children always have larger indices than their parent, which makes every valid
tree acyclic by construction and lets a reader check it in one pass.

File format (``.npz``, a zip of ``.npy`` arrays, read with ``allow_pickle=False``):
- ``header``: uint8 UTF-8 JSON ``{"format": "autoblend.forest", "version": 1, "feature_names": [...],
  "metadata": {...}, "n_nodes": [nodes of tree 0, ...]}``;
- ``feature``, ``left``, ``right``: integer arrays, the trees' nodes concatenated (local indices),
  stored in the smallest signed integer type that holds them;
- ``threshold``, ``value``: float32, concatenated the same way.
Writes are atomic (temporary file + ``os.replace``).  Every way a file can be wrong -- not a zip,
truncated, another program's npz, another version, arrays that disagree -- raises
``ModelFileError`` naming the file.  A file whose arrays would need more than ``MAX_ARRAY_BYTES``
(256 MiB; the bundled model needs 64 kB, a 100-tree forest of depth 20 would need a few MB per tree)
is refused from its ``.npy`` headers and zip sizes alone, before any array is read.
"""

import json
import math
import zipfile
import zlib
from dataclasses import dataclass, field, replace

import numpy as np

from .atomic import atomic_path

FORMAT_NAME = "autoblend.forest"
FORMAT_VERSION = 1
# Inference compiles a tree to a perfect binary tree of 2**depth leaves; 20 keeps that in memory.
MAX_DEPTH = 20
_ARRAYS = ("feature", "threshold", "left", "right", "value")
MAX_ARRAY_BYTES = 256 << 20
_NPY_HEADER_READERS = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
_INTEGER_ARRAYS = ("feature", "left", "right")


class ModelFileError(ValueError):
    """A model file that cannot be used: corrupt, foreign, of another version, or inconsistent."""


@dataclass(eq=False)
class Tree:
    """One regression tree as parallel node arrays (see the module docstring for the rules)."""

    feature: np.ndarray
    threshold: np.ndarray
    left: np.ndarray
    right: np.ndarray
    value: np.ndarray

    def __post_init__(self):
        self.feature = _as_1d(self.feature, np.int32, "feature")
        self.threshold = _as_1d(self.threshold, np.float32, "threshold")
        self.left = _as_1d(self.left, np.int32, "left")
        self.right = _as_1d(self.right, np.int32, "right")
        self.value = _as_1d(self.value, np.float32, "value")
        _check_structure(self)

    @property
    def n_nodes(self):
        return len(self.feature)

    def depth(self):
        """Number of splits on the longest root-to-leaf path (0 for a single leaf)."""
        return int(node_depths(self).max())


@dataclass(eq=False)
class Model:
    """A forest plus the column names it reads and JSON metadata about its training."""

    feature_names: list
    trees: list
    metadata: dict = field(default_factory=dict)

    def __post_init__(self):
        if not isinstance(self.feature_names, (list, tuple)) or not isinstance(self.trees, (list, tuple)):
            raise ValueError("feature_names and trees must be lists")
        self.feature_names = [str(name) for name in self.feature_names]
        self.trees = list(self.trees)
        _check_names(self.feature_names)
        if not self.trees:
            raise ValueError("a model needs at least one tree")
        for i, tree in enumerate(self.trees):
            if not isinstance(tree, Tree):
                raise ValueError(f"tree {i} is a {type(tree).__name__}, not a Tree")
            if tree.feature.max() >= len(self.feature_names):
                raise ValueError(f"tree {i} splits on column {tree.feature.max()} but the model has "
                                 f"{len(self.feature_names)} feature names")
        if not isinstance(self.metadata, dict):
            raise ValueError(f"metadata must be a dict, got {type(self.metadata).__name__}")
        json.dumps(self.metadata, allow_nan=False)  # raises on anything a JSON reader cannot load

    def algorithms(self):
        """``{"a": name, "b": name}``, the algorithm pair the model was trained for, as the training set
        names it (``metadata["algorithms"]``; trainer/algorithms.py); None when the model does not
        record it.  A record of another shape raises ``ModelFileError``."""
        recorded = self.metadata.get("algorithms")
        if recorded is None:
            return None
        if not (isinstance(recorded, dict) and all(isinstance(recorded.get(key), str) for key in "ab")):
            raise ModelFileError(f"metadata 'algorithms' is {recorded!r}, expected {{'a': name, 'b': name}}")
        return {"a": recorded["a"], "b": recorded["b"]}

    def used_features(self):
        """Sorted indices of the columns some split reads."""
        used = np.unique(np.concatenate([tree.feature for tree in self.trees]))
        return [int(i) for i in used if i >= 0]

    def compacted(self):
        """The same forest reading only the columns some split uses, names kept in their order:
        the same predictions from a smaller feature matrix (a model that never splits keeps its
        first column, since a model names at least one)."""
        used = self.used_features() or [0]
        remap = np.full(len(self.feature_names), -1, np.int32)
        remap[used] = np.arange(len(used), dtype=np.int32)
        trees = [replace(tree, feature=np.where(tree.feature >= 0, remap[np.maximum(tree.feature, 0)], -1))
                 for tree in self.trees]
        return Model([self.feature_names[i] for i in used], trees, dict(self.metadata))


def node_depths(tree):
    """Depth of every node (root 0), one numpy step per level; needs a checked structure."""
    depth = np.zeros(tree.n_nodes, np.int64)
    frontier, level = np.zeros(1, np.int64), 0
    while frontier.size:
        depth[frontier] = level
        inner = frontier[tree.feature[frontier] >= 0]
        frontier, level = np.concatenate([tree.left[inner], tree.right[inner]]), level + 1
    return depth


def save_model(path, model):
    """Write ``model`` to ``path`` atomically in the versioned npz format."""
    if not isinstance(model, Model):
        raise TypeError(f"save_model(path, model) needs a Model, got {type(model).__name__}")
    header = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "feature_names": model.feature_names,
              "metadata": model.metadata, "n_nodes": [tree.n_nodes for tree in model.trees]}
    arrays = {"header": np.frombuffer(json.dumps(header, allow_nan=False).encode("utf-8"), np.uint8)}
    for name in _ARRAYS:
        joined = np.concatenate([getattr(tree, name) for tree in model.trees])
        arrays[name] = _smallest_int(joined) if name in _INTEGER_ARRAYS else joined
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)


def load_model(path):
    """Read and fully validate a model file; any defect raises ``ModelFileError`` naming ``path``."""
    try:
        header, arrays = _read_npz(path)
        return _model_from(header, arrays)
    except ModelFileError:
        raise
    # zipfile raises NotImplementedError for an unknown compression or zip version and RuntimeError
    # for an "encrypted" member: in a damaged file, one flipped bit away.
    except (OSError, EOFError, ValueError, KeyError, TypeError, RecursionError, NotImplementedError,
            RuntimeError, zipfile.BadZipFile, zlib.error) as error:
        raise ModelFileError(f"{path}: not a usable Auto-blend model file ({error})") from error


def _read_npz(path):
    if not zipfile.is_zipfile(path):
        with open(path, "rb") as stream:
            start = stream.read(len(np.lib.format.MAGIC_PREFIX))
        kind = "a single .npy array" if start == np.lib.format.MAGIC_PREFIX else "not a zip file (or a truncated one)"
        raise ModelFileError(f"{path}: {kind}, not an Auto-blend model (.npz)")
    with zipfile.ZipFile(path) as archive:
        members = {info.filename.removesuffix(".npy"): info for info in archive.infolist()}
        expected = {"header", *_ARRAYS}
        if set(members) != expected or len(members) != len(archive.infolist()):
            raise ModelFileError(f"{path}: not an Auto-blend model: arrays {sorted(members)}, "
                                 f"expected {sorted(expected)}")
        _check_sizes(path, archive, members.values())
        arrays = {}
        for name, info in members.items():
            with archive.open(info) as stream:
                arrays[name] = np.lib.format.read_array(stream, allow_pickle=False)
    header = json.loads(arrays.pop("header").astype(np.uint8, casting="safe").tobytes().decode("utf-8"))
    if not isinstance(header, dict) or header.get("format") != FORMAT_NAME:
        raise ModelFileError(f"{path}: not an Auto-blend model (format "
                             f"{header.get('format') if isinstance(header, dict) else header!r})")
    if header.get("version") != FORMAT_VERSION:
        raise ModelFileError(f"{path}: model file version {header.get('version')!r}; this reader "
                             f"supports version {FORMAT_VERSION}")
    missing = [key for key in ("feature_names", "metadata", "n_nodes") if key not in header]
    if missing:
        raise ModelFileError(f"{path}: model header lacks {', '.join(missing)}")
    return header, arrays


def _check_sizes(path, archive, members):
    """Refuse arrays that would need more than ``MAX_ARRAY_BYTES``, from their headers only."""
    total = 0
    for info in members:
        with archive.open(info) as stream:
            reader = _NPY_HEADER_READERS.get(np.lib.format.read_magic(stream))
            if reader is None:
                raise ModelFileError(f"{path}: array {info.filename!r} has an unsupported .npy version")
            shape, _, dtype = reader(stream)
        declared = math.prod(shape) * dtype.itemsize
        total += max(declared, info.file_size)
        if total > MAX_ARRAY_BYTES:
            raise ModelFileError(f"{path}: array {info.filename!r} ({'x'.join(map(str, shape)) or 'scalar'} "
                                 f"{dtype}) brings the model to {total} bytes, more than the limit of "
                                 f"{MAX_ARRAY_BYTES} (MAX_ARRAY_BYTES)")


def _model_from(header, arrays):
    for name in _INTEGER_ARRAYS:
        if arrays[name].dtype.kind != "i":
            raise ValueError(f"array {name!r} has dtype {arrays[name].dtype}, expected signed integers")
    for name in ("threshold", "value"):
        if arrays[name].dtype != np.float32:
            raise ValueError(f"array {name!r} has dtype {arrays[name].dtype}, expected float32")
    n_nodes = [int(n) for n in header["n_nodes"]]
    if any(n < 1 for n in n_nodes) or any(len(arrays[name]) != sum(n_nodes) for name in _ARRAYS):
        raise ValueError(f"node arrays of lengths {[len(arrays[n]) for n in _ARRAYS]} do not match "
                         f"the header's tree sizes {n_nodes}")
    bounds = np.cumsum([0] + n_nodes)
    trees = [Tree(*(arrays[name][a:b] for name in _ARRAYS)) for a, b in zip(bounds[:-1], bounds[1:])]
    return Model(header["feature_names"], trees, header["metadata"])


def _as_1d(values, dtype, name):
    values = np.asarray(values)
    if values.ndim != 1:
        raise ValueError(f"tree array {name!r} must be 1-D, got shape {values.shape}")
    if dtype is np.int32 and values.size and (values.dtype.kind not in "iu" or
                                              values.min() < -1 or values.max() > np.iinfo(np.int32).max):
        raise ValueError(f"tree array {name!r} must hold integers >= -1, got {values.dtype}")
    return np.ascontiguousarray(values, dtype=dtype)


def _check_structure(tree):
    n = len(tree.feature)
    if n == 0 or any(len(getattr(tree, name)) != n for name in _ARRAYS):
        raise ValueError(f"tree arrays must be non-empty and equally long, got lengths "
                         f"{[len(getattr(tree, name)) for name in _ARRAYS]}")
    leaf = tree.feature < 0
    if np.any((tree.left < 0) != leaf) or np.any((tree.right < 0) != leaf):
        raise ValueError("a node must be a leaf (feature, left, right all -1) or have both children")
    internal = np.flatnonzero(~leaf)
    if np.any(tree.left[internal] <= internal) or np.any(tree.right[internal] <= internal) \
            or np.any(tree.left[internal] >= n) or np.any(tree.right[internal] >= n):
        raise ValueError(f"child indices must lie after their parent and below the node count {n}")
    parents = np.bincount(np.concatenate([tree.left[internal], tree.right[internal]]), minlength=n)
    if parents[0] != 0 or np.any(parents[1:] != 1):
        raise ValueError("every node but the root must have exactly one parent")
    if np.any(np.isnan(tree.threshold[internal])):
        raise ValueError("a split threshold is NaN")
    values = tree.value[leaf]
    if not np.all((values >= 0) & (values <= 1)):
        raise ValueError("leaf values must be blend weights in [0, 1] (no NaN)")
    if tree.depth() > MAX_DEPTH:
        raise ValueError(f"tree depth {tree.depth()} exceeds the supported {MAX_DEPTH}")


def _check_names(names):
    if not names or any(not name for name in names):
        raise ValueError("a model needs at least one non-empty feature name")
    if len(set(names)) != len(names):
        duplicates = sorted({name for name in names if names.count(name) > 1})
        raise ValueError(f"duplicate feature names: {', '.join(duplicates)}")


def _smallest_int(values):
    for dtype in (np.int8, np.int16, np.int32):
        info = np.iinfo(dtype)
        if values.min() >= info.min and values.max() <= info.max:
            return values.astype(dtype)
    raise ValueError("node index beyond int32")
