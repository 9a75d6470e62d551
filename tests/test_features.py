"""Path features: shares sum to one, stiff pixels have defined results, column selection and order."""
import numpy as np
import pytest

from addon.core.features import (feature_bytes, feature_matrix, luminance, path_features,
                                 used_columns)


def _contribution(name, rgb_image):
    return {f"{name}.{c}": rgb_image[..., i].astype(np.float32) for i, c in enumerate("RGB")}


def _render(rng, classes=("LDE", "LSDE", "LDSE"), shape=(6, 5)):
    channels = {}
    for name in classes:
        channels.update(_contribution(f"class.{name}", rng.random(shape + (3,))))
    return channels


def test_luminance_is_rec709_and_float64():
    rgb = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [1e30, 1e30, 1e30]], dtype=np.float32)
    y = luminance(rgb)
    assert y.dtype == np.float64
    assert y[:3].sum() == pytest.approx(1.0)
    assert y[1] > y[0] > y[2]
    assert np.isfinite(y[3]) and y[3] == pytest.approx(1e30, rel=1e-6)
    with pytest.raises(ValueError, match="RGB"):
        luminance(np.zeros((4, 2)))


def test_class_shares_sum_to_one_and_follow_the_luminance(rng):
    render = _render(rng)
    columns, valid = path_features(render)
    assert valid.all()
    assert set(columns) == {"class.LDE", "class.LSDE", "class.LDSE"}
    np.testing.assert_allclose(sum(columns.values()), 1.0, rtol=1e-6)
    lum = {n: luminance(np.stack([render[f"class.{n}.{c}"] for c in "RGB"], -1)) for n in ("LDE", "LSDE")}
    np.testing.assert_allclose(columns["class.LDE"] / columns["class.LSDE"], lum["LDE"] / lum["LSDE"], rtol=1e-5)


def test_stiff_pixels_have_defined_features(rng):
    render = _render(rng)
    render["class.LDE.R"][0, 0] = np.nan            # one class unusable: the others still give shares
    render["class.LSDE.G"][0, 1] = -5.0              # negative luminance is clipped to 0
    for name in ("LDE", "LSDE", "LDSE"):
        for c in "RGB":
            render[f"class.{name}.{c}"][1, 0] = 0.0   # all black
            render[f"class.{name}.{c}"][1, 1] = np.inf  # nothing finite
            render[f"class.{name}.{c}"][1, 2] = 1e30  # huge but finite
    columns, valid = path_features(render)
    assert valid[0, 0] and valid[0, 1] and valid[1, 2]
    assert not valid[1, 0] and not valid[1, 1]
    assert columns["class.LDE"][0, 0] == 0 and columns["class.LSDE"][0, 1] == 0
    for name in columns:
        assert np.all(np.isfinite(columns[name])) and np.all(columns[name] >= 0)
        assert columns[name][1, 0] == 0 and columns[name][1, 1] == 0
        assert columns[name][1, 2] == pytest.approx(1 / 3, rel=1e-6)
    np.testing.assert_allclose(sum(columns.values())[valid], 1.0, rtol=1e-6)


def test_two_renders_sum_their_contributions(rng):
    a, b = _render(rng), _render(rng, classes=("LDE", "LDDE"))
    columns, _ = path_features(a, b)
    assert set(columns) == {"class.LDE", "class.LSDE", "class.LDSE", "class.LDDE"}
    lum = lambda r, n: luminance(np.stack([r[f"class.{n}.{c}"] for c in "RGB"], -1))
    total = sum(lum(a, n) for n in ("LDE", "LSDE", "LDSE")) + sum(lum(b, n) for n in ("LDE", "LDDE"))
    np.testing.assert_allclose(columns["class.LDE"], (lum(a, "LDE") + lum(b, "LDE")) / total, rtol=1e-5)


def test_groups_are_normalised_on_their_own(rng):
    render = _render(rng, classes=("LDE", "LSDE"))
    render.update(_contribution("group.DiffDir", rng.random((6, 5, 3))))
    render.update(_contribution("group.GlossInd", rng.random((6, 5, 3))))
    columns, valid = path_features(render)
    assert valid.all()
    np.testing.assert_allclose(columns["class.LDE"] + columns["class.LSDE"], 1.0, rtol=1e-6)
    np.testing.assert_allclose(columns["group.DiffDir"] + columns["group.GlossInd"], 1.0, rtol=1e-6)


def test_bad_channels_are_named(rng):
    render = _render(rng)
    del render["class.LSDE.B"]
    with pytest.raises(ValueError, match="class.LSDE.*B"):
        path_features(render)
    with pytest.raises(ValueError, match="Heckbert"):
        path_features(_contribution("class.LXE", np.ones((2, 2, 3))))
    with pytest.raises(ValueError, match="group"):
        path_features(_contribution("group.Sparkle", np.ones((2, 2, 3))))
    with pytest.raises(ValueError, match="no class"):
        path_features({"R": np.ones((2, 2))})


def test_unused_columns_are_left_out_and_the_model_sets_the_order(rng):
    render = _render(rng)
    render.update(_contribution("class.LSSE", np.zeros((6, 5, 3))))
    columns, _ = path_features(render)
    names = used_columns(columns)
    assert names == ["class.LDE", "class.LDSE", "class.LSDE"]
    order = ["class.LSDE", "class.LE", "class.LDE"]
    matrix = feature_matrix(columns, order)
    assert matrix.dtype == np.float32 and matrix.shape == (30, 3)
    np.testing.assert_array_equal(matrix[:, 0], columns["class.LSDE"].ravel())
    np.testing.assert_array_equal(matrix[:, 1], 0.0)
    np.testing.assert_array_equal(matrix[:, 2], columns["class.LDE"].ravel())
    with pytest.raises(ValueError, match="class.LDE.*pixels"):
        feature_matrix({"class.LSDE": np.zeros(4), "class.LDE": np.zeros(5)}, ["class.LSDE", "class.LDE"])


def test_feature_bytes_scale_with_columns():
    assert feature_bytes(1280, 720, 512) == 1280 * 720 * 512 * 4   # the paper's dense 1.9 GB
    assert feature_bytes(1280, 720, 40) * 512 == feature_bytes(1280, 720, 512) * 40
