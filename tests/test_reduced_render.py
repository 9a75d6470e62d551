"""Reduced renders (trainer/render/columns.py): a renderer told a model's columns keeps only those.

Real Mitsuba renders of a small caustic scene, full and reduced with the same seed: the same samples,
so the features a model reads must come out the same (to float32 rounding), the image the same bit
for bit, and the file far smaller.  Deterministic: fixed seeds and iteration counts.
"""

import numpy as np
import pytest

from addon.core import paths
from addon.core.features import (LUMINANCE, REC709, REST_COLUMN, aggregate_keys, feature_columns,
                                 model_features, render_columns)
from testing import packages as scenes
from trainer.render.columns import ReducedColumns
from trainer.render.mitsuba.scene import load_scene
from trainer.render.mitsuba.sppm import SPPM
from trainer.render.mitsuba.tagged_path import TaggedPath

RES = 16
ITERATIONS = 3
PHOTONS = 4_000


@pytest.fixture(scope="module")
def loaded(tmp_path_factory):
    return load_scene(scenes.write(tmp_path_factory.mktemp("caustic"), scenes.glass_caustic, res=RES))


def _sppm(loaded, columns=None):
    sppm = SPPM(loaded, 7, photons_per_iter=PHOTONS, columns=columns)
    for _ in range(ITERATIONS):
        sppm.step()
    return sppm.result()


@pytest.fixture(scope="module")
def full(loaded):
    return _sppm(loaded)


def _model_names(full):
    """A model's kind of column list: every other class with energy, some aggregates, the pair."""
    names = feature_columns(full)
    classes = [n for n in names if n.startswith(paths.CLASS_PREFIX)]
    assert len(classes) >= 6, "the scene should have enough classes to leave some out"
    aggregates = [n for n in names if n.startswith("agg.")]
    return classes[::2] + aggregates[::2]


def test_reduced_features_equal_the_full_renders(loaded, full):
    names = _model_names(full)
    reduced = _sppm(loaded, names)
    for comp in "RGB":
        np.testing.assert_array_equal(reduced[comp], full[comp])
    X_full, valid_full = model_features([full], names)
    X_reduced, valid_reduced = model_features([reduced], names)
    np.testing.assert_array_equal(valid_reduced, valid_full)
    assert np.abs(X_full).max() > 0.1
    # Aggregates are summed over classes in float32 before the share is taken, not after: rounding.
    np.testing.assert_allclose(X_reduced, X_full, rtol=1e-5, atol=1e-6)


def test_reduced_render_keeps_only_the_models_columns(loaded, full):
    names = _model_names(full)
    reduced = _sppm(loaded, names)
    classes, aggregates = render_columns(names)
    want = {f"{c}.{LUMINANCE}" for c in classes + [REST_COLUMN] + aggregates}
    assert {k for k in reduced if k.startswith((paths.CLASS_PREFIX, "agg."))} == want
    assert len(reduced) < len(full) / 2
    # class.rest is everything the model does not read, and the aggregates are over every class.
    kept = {c[len(paths.CLASS_PREFIX):] for c in classes}
    every = {k[len(paths.CLASS_PREFIX):-2] for k in full if k.startswith(paths.CLASS_PREFIX)}

    def luminance(name):
        return np.stack([full[paths.class_channel(name, c)] for c in "RGB"], -1).astype(np.float64) @ REC709

    rest = sum(luminance(n) for n in every - kept)
    np.testing.assert_allclose(reduced[f"{REST_COLUMN}.Y"], rest, rtol=1e-5, atol=1e-7)
    for key in aggregates:
        members = sum(luminance(n) for n in every if key in aggregate_keys(n))
        np.testing.assert_allclose(reduced[f"{key}.Y"], members, rtol=1e-5, atol=1e-7)


def test_a_reduced_render_beside_a_full_one_is_refused(loaded, full):
    reduced = _sppm(loaded, _model_names(full))
    with pytest.raises(ValueError, match="all full or all reduced"):
        model_features([full, reduced], ["agg.caustic"])


def test_unknown_columns_are_refused():
    with pytest.raises(ValueError, match="agg.length.x"):
        render_columns(["agg.length.x"])
    with pytest.raises(ValueError, match="not a Heckbert class"):
        render_columns(["class.LQE"])


def test_every_class_has_one_own_or_rest_slot_and_its_aggregates():
    columns = ReducedColumns(["class.LDE", "agg.caustic", "agg.length.3", "pair.contrast"], max_length=4)
    assert columns.columns == ["class.LDE", REST_COLUMN, "agg.caustic", "agg.length.3"]
    table = columns.table()
    assert table.shape[1] == paths.class_count(4)
    assert columns.targets(paths.class_id("LDE")) == [0]
    assert sorted(columns.targets(paths.class_id("LSDE"))) == [1, 2, 3]     # rest, caustic, length 3
    assert columns.targets(paths.class_id("LDSE")) == [1, 3]


def _tagged(loaded, columns=None):
    tracer = TaggedPath(loaded, 3, spp_per_pass=4, columns=columns)
    for _ in range(2):
        tracer.step()
    return tracer.result()


def test_tagged_path_reduced_features_equal_the_full_renders(loaded):
    full = _tagged(loaded)
    names = _model_names(full)
    reduced = _tagged(loaded, names)
    for comp in "RGB":
        np.testing.assert_array_equal(reduced[comp], full[comp])
    assert len(reduced) < len(full) / 2
    X_full, valid_full = model_features([full], names)
    X_reduced, valid_reduced = model_features([reduced], names)
    np.testing.assert_array_equal(valid_reduced, valid_full)
    np.testing.assert_allclose(X_reduced, X_full, rtol=1e-5, atol=1e-6)


def test_render_package_writes_a_reduced_exr(tmp_path):
    from trainer.data.exr import read_exr
    from trainer.render.dispatch import render_package
    package = scenes.write(tmp_path / "scene", scenes.glass_caustic, res=8)
    names = ["class.LDE", "agg.caustic", "pair.noise.a"]
    header = render_package(package, "sppm", None, 1, tmp_path / "b.exr", samples=2, columns=names)
    image = read_exr(tmp_path / "b.exr")
    assert header["reduced_columns"] == len(names)
    assert sorted(k for k in image.channels if k.startswith(("class.", "agg."))) == \
        ["agg.caustic.Y", "class.LDE.Y", "class.rest.Y"]
