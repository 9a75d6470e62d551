"""The model file: exact round trip, atomic writes, size, and a clear error for every bad file."""
import json
import os
import zipfile

import numpy as np
import pytest
from numpy.testing import assert_array_equal

from addon.core.infer import predict
from addon.core.model import FORMAT_VERSION, Model, ModelFileError, Tree, load_model, save_model
from bench.forest import synthetic_features
from trainer.learn.forest import BlendForest


@pytest.fixture(scope="module")
def model():
    X, y = synthetic_features(2000, np.random.default_rng(0), n_columns=12, n_active=10)
    forest = BlendForest(random_state=0, min_samples_leaf=3).fit(X, y)
    return forest.to_model([f"class.C{i}" for i in range(12)], {"scenes": ["cornell"], "budget_s": 2.5})


@pytest.fixture
def saved(model, tmp_path):
    path = tmp_path / "model.npz"
    save_model(path, model)
    return path


def test_round_trip_is_exact(model, saved):
    loaded = load_model(saved)
    assert loaded.feature_names == model.feature_names
    assert loaded.metadata == model.metadata
    assert len(loaded.trees) == len(model.trees)
    for a, b in zip(model.trees, loaded.trees):
        for name in ("feature", "threshold", "left", "right", "value"):
            assert_array_equal(getattr(a, name), getattr(b, name))
            assert getattr(a, name).dtype == getattr(b, name).dtype
    X = synthetic_features(500, np.random.default_rng(1), n_columns=12, n_active=10)[0]
    assert_array_equal(predict(loaded, X), predict(model, X))


def test_save_is_atomic_and_overwrites(model, saved):
    before = saved.read_bytes()
    save_model(saved, model)
    assert saved.read_bytes() == before
    assert sorted(os.listdir(saved.parent)) == ["model.npz"]  # no temporary file left behind
    unwritable = Model(["a"], [Tree([-1], [0], [-1], [-1], [0.5])], {})
    unwritable.metadata["x"] = float("nan")  # made invalid after construction: JSON refuses NaN
    with pytest.raises(ValueError):  # a failed write leaves the old file and no temporary
        save_model(saved, unwritable)
    assert saved.read_bytes() == before and sorted(os.listdir(saved.parent)) == ["model.npz"]


def test_realistic_model_is_at_most_100_kb(tmp_path):
    X, y = synthetic_features(40_000, np.random.default_rng(2))
    forest = BlendForest(random_state=0).fit(X, y)
    assert all(tree.depth() <= 15 for tree in forest.trees_)
    path = tmp_path / "model.npz"
    save_model(path, forest.to_model([f"class.C{i}" for i in range(X.shape[1])], {}))
    assert os.path.getsize(path) <= 100_000
    # The default leaf fraction bounds a tree to 1000 leaves whatever the sample count.
    assert all(np.count_nonzero(tree.feature < 0) <= 1000 for tree in forest.trees_)


def arrays_of(path):
    with np.load(path, allow_pickle=False) as npz:
        return {name: npz[name] for name in npz.files}


def header_of(arrays):
    return json.loads(arrays["header"].tobytes())


def with_header(arrays, **changes):
    header = {**header_of(arrays), **changes}
    return {**arrays, "header": np.frombuffer(json.dumps(header).encode(), np.uint8)}


def with_array(arrays, name, edit):
    values = arrays[name].copy()
    edit(values)
    return {**arrays, name: values}


def first_internal(arrays):
    return int(np.flatnonzero(arrays["feature"] >= 0)[0])


def write_npz(path, arrays):
    np.savez(path, **arrays)


ARRAY_DEFECTS = {
    "wrong version": lambda a: with_header(a, version=FORMAT_VERSION + 1),
    "foreign format": lambda a: with_header(a, format="someone.else"),
    "node count mismatch": lambda a: with_header(a, n_nodes=[n + 1 for n in header_of(a)["n_nodes"]]),
    "empty tree": lambda a: with_header(a, n_nodes=[0] + header_of(a)["n_nodes"]),
    "missing feature names": lambda a: with_header(a, feature_names=[]),
    "duplicate feature names": lambda a: with_header(a, feature_names=["x"] * 12),
    "header without n_nodes": lambda a: {**a, "header": np.frombuffer(
        json.dumps({k: v for k, v in header_of(a).items() if k != "n_nodes"}).encode(), np.uint8)},
    "header not JSON": lambda a: {**a, "header": np.frombuffer(b"\xff{not json", np.uint8)},
    "header of int64": lambda a: {**a, "header": a["header"].astype(np.int64)},
    "missing array": lambda a: {k: v for k, v in a.items() if k != "value"},
    "extra array": lambda a: {**a, "weights": np.zeros(3)},
    "float64 thresholds": lambda a: {**a, "threshold": a["threshold"].astype(np.float64)},
    "float features": lambda a: {**a, "feature": a["feature"].astype(np.float32)},
    "child out of range": lambda a: with_array(a, "right", lambda v: v.__setitem__(first_internal(a), np.iinfo(v.dtype).max)),
    "cycle to the root": lambda a: with_array(a, "left", lambda v: v.__setitem__(first_internal(a), 0)),
    "two parents": lambda a: with_array(a, "right", lambda v: v.__setitem__(
        first_internal(a), a["left"][first_internal(a)])),
    "half a leaf": lambda a: with_array(a, "left", lambda v: v.__setitem__(first_internal(a), -1)),
    "feature beyond names": lambda a: with_array(a, "feature", lambda v: v.__setitem__(first_internal(a), 12)),
    "feature below -1": lambda a: with_array(a, "feature", lambda v: v.__setitem__(first_internal(a), -5)),
    "NaN threshold": lambda a: with_array(a, "threshold", lambda v: v.__setitem__(first_internal(a), np.nan)),
    "leaf value above 1": lambda a: with_array(a, "value", lambda v: v.__setitem__(
        int(np.flatnonzero(a["feature"] < 0)[0]), 2.0)),
    "NaN leaf value": lambda a: with_array(a, "value", lambda v: v.__setitem__(
        int(np.flatnonzero(a["feature"] < 0)[0]), np.nan)),
    "2-D array": lambda a: {**a, "value": np.stack([a["value"], a["value"]])},
}


@pytest.mark.parametrize("defect", sorted(ARRAY_DEFECTS))
def test_inconsistent_file_is_rejected_naming_it(saved, tmp_path, defect):
    bad = tmp_path / "bad.npz"
    write_npz(bad, ARRAY_DEFECTS[defect](arrays_of(saved)))
    with pytest.raises(ModelFileError, match=str(bad)):
        load_model(bad)


def write_truncated(path, valid):
    path.write_bytes(valid.read_bytes()[: len(valid.read_bytes()) // 2])


def write_corrupt_middle(path, valid):
    data = bytearray(valid.read_bytes())
    data[len(data) // 3: len(data) // 3 + 200] = bytes(200)
    path.write_bytes(bytes(data))


def write_random_zip(path, valid):
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("readme.txt", "not a model")


def write_npy(path, valid):
    with open(path, "wb") as f:  # np.save(path) would append ".npy" to the name
        np.save(f, np.zeros(3))


FILE_DEFECTS = {
    "text file": lambda path, valid: path.write_text("feature,threshold\n1,2\n"),
    "empty file": lambda path, valid: path.write_bytes(b""),
    "random bytes": lambda path, valid: path.write_bytes(np.random.default_rng(0).bytes(4096)),
    "truncated": write_truncated,
    "corrupt middle": write_corrupt_middle,
    "random zip": write_random_zip,
    "foreign npz": lambda path, valid: np.savez(path, weights=np.zeros(4), bias=np.ones(1)),
    "single npy": write_npy,
    "pickled objects": lambda path, valid: np.savez(path, **{**arrays_of(valid),
                                                              "header": np.array([{"a": 1}], dtype=object)}),
    "missing file": lambda path, valid: None,
    "a folder": lambda path, valid: path.mkdir(),
}


@pytest.mark.parametrize("defect", sorted(FILE_DEFECTS))
def test_corrupt_or_foreign_file_is_rejected_naming_it(saved, tmp_path, defect):
    bad = tmp_path / "bad.npz"
    FILE_DEFECTS[defect](bad, saved)
    with pytest.raises(ModelFileError, match=str(bad)):
        load_model(bad)


def leaf(value):
    return Tree([-1], [0], [-1], [-1], [value])


def test_model_validation_in_memory():
    with pytest.raises(ValueError, match="duplicate feature names: a"):
        Model(["a", "a"], [leaf(0.5)], {})
    with pytest.raises(ValueError, match="at least one tree"):
        Model(["a"], [], {})
    with pytest.raises(ValueError, match="splits on column 1 but the model has 1"):
        Model(["a"], [Tree([1, -1, -1], [0.5, 0, 0], [1, -1, -1], [2, -1, -1], [0, 0.2, 0.8])], {})
    with pytest.raises(TypeError):
        Model(["a"], [leaf(0.5)], {"when": object()})
    with pytest.raises(TypeError, match="needs a Model"):
        save_model("x.npz", {"trees": []})


def test_used_features_lists_the_split_columns():
    split_on_2 = Tree([2, -1, -1], [0.5, 0, 0], [1, -1, -1], [2, -1, -1], [0, 0.2, 0.8])
    model = Model(["a", "b", "c", "d"], [split_on_2, leaf(0.4)], {})
    assert model.used_features() == [2]
    assert Model(["a"], [leaf(0.1)], {}).used_features() == []


def test_compacted_keeps_the_predictions_and_only_the_split_columns(rng):
    split_on_2 = Tree([2, -1, -1], [0.5, 0, 0], [1, -1, -1], [2, -1, -1], [0, 0.2, 0.8])
    split_on_0 = Tree([0, 3, -1, -1, -1], [0.3, 0.7, 0, 0, 0], [1, 2, -1, -1, -1], [4, 3, -1, -1, -1],
                      [0, 0, 0.1, 0.6, 0.9])
    model = Model(["a", "b", "c", "d"], [split_on_2, split_on_0], {"k": 1})
    small = model.compacted()
    assert small.feature_names == ["a", "c", "d"] and small.metadata == {"k": 1}
    assert small.used_features() == [0, 1, 2]
    X = rng.random((500, 4)).astype(np.float32)
    assert_array_equal(predict(small, X[:, [0, 2, 3]]), predict(model, X))
    assert Model(["a", "b"], [leaf(0.3)], {}).compacted().feature_names == ["a"]


def test_compacting_a_trained_forest_keeps_its_predictions(model):
    small = model.compacted()
    assert len(small.feature_names) == len(model.used_features()) <= len(model.feature_names)
    X = synthetic_features(500, np.random.default_rng(2), n_columns=12, n_active=10)[0]
    picked = [model.feature_names.index(name) for name in small.feature_names]
    assert_array_equal(predict(small, X[:, picked]), predict(model, X))
