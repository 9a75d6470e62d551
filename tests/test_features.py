"""Path features: shares sum to one, stiff pixels have defined results, aggregates and pair contrast,
column selection and order; a model's columns computed block by block equal the full computation and
take memory bounded by the block, not by the image."""
import tracemalloc

import numpy as np
import pytest

from addon.core.features import (aggregate_keys, feature_blocks, feature_bytes, feature_columns, feature_matrix,
                                 luminance, model_features, pair_columns, path_features, used_columns)


def _contribution(name, rgb_image):
    return {f"{name}.{c}": rgb_image[..., i].astype(np.float32) for i, c in enumerate("RGB")}


def _classes(columns):
    return {name: values for name, values in columns.items() if name.startswith("class.")}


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
    assert set(_classes(columns)) == {"class.LDE", "class.LSDE", "class.LDSE"}
    np.testing.assert_allclose(sum(_classes(columns).values()), 1.0, rtol=1e-6)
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
    columns = _classes(columns)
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
    assert set(_classes(columns)) == {"class.LDE", "class.LSDE", "class.LDSE", "class.LDDE"}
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
    assert [n for n in names if n.startswith("class.")] == ["class.LDE", "class.LDSE", "class.LSDE"]
    assert "agg.specular.2" not in names  # only the empty LSSE has two S vertices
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


@pytest.mark.parametrize("name, keys", [
    ("LE", ["length.1", "specular.0"]),
    ("LDE", ["length.2", "specular.0", "diffuse_only"]),
    ("LSDE", ["length.3", "specular.1", "caustic"]),
    ("LDSE", ["length.3", "specular.1", "specular_seen"]),
    ("LSDSE", ["length.4", "specular.2", "caustic", "specular_seen"]),
])
def test_aggregate_keys(name, keys):
    assert aggregate_keys(name) == [f"agg.{k}" for k in keys]


def test_aggregates_sum_the_class_shares(rng):
    classes = ("LE", "LDE", "LSDE", "LDSE", "LSSE", "LDDDE")
    columns, _ = path_features(_render(rng, classes))
    for key in {k for name in classes for k in aggregate_keys(name)}:
        members = [columns[f"class.{n}"].astype(np.float64) for n in classes if key in aggregate_keys(n)]
        np.testing.assert_allclose(columns[key], sum(members), rtol=1e-6)
    lengths = [v for k, v in columns.items() if k.startswith("agg.length.")]
    np.testing.assert_allclose(sum(lengths), 1.0, rtol=1e-6)


def _rgb(y):
    """An (H, W, 3) grey image of luminance y."""
    return np.repeat(np.asarray(y, dtype=np.float64)[..., None], 3, axis=-1)


def test_pair_contrast_of_stiff_pixels():
    ya = np.array([[2.0, 1.0, 0.0, np.nan, np.inf, 1e30, -1.0]])
    yb = np.array([[1.0, 1.0, 0.0, 1.0, 1.0, 1.0, 1.0]])
    contrast = pair_columns(_rgb(ya), _rgb(yb))["pair.contrast"]
    assert contrast.dtype == np.float32
    # non-finite counts as 0, 0 / 0 is 0, a negative estimate keeps its sign
    np.testing.assert_allclose(contrast[0], [1 / 3, 0, 0, -1, -1, 1, -1], rtol=1e-6)


def test_pair_contrast3x3_uses_box_means_with_repeated_edges(rng):
    ya, yb = rng.random((4, 5)), rng.random((4, 5))
    columns = pair_columns(_rgb(ya), _rgb(yb))
    pad = lambda y: np.pad(y, 1, mode="edge")
    box = lambda y, i, j: pad(y)[i:i + 3, j:j + 3].mean()
    for i, j in ((0, 0), (2, 3), (3, 4)):
        expected = (box(ya, i, j) - box(yb, i, j)) / (box(ya, i, j) + box(yb, i, j))
        assert columns["pair.contrast3x3"][i, j] == pytest.approx(expected, rel=1e-6)
    with pytest.raises(ValueError, match="same"):
        pair_columns(_rgb(ya), _rgb(yb[:3]))


def test_pair_noise_is_zero_on_smooth_images_and_large_on_a_speckle(rng):
    smooth = np.full((5, 6), 2.0)
    speckled = smooth.copy()
    speckled[2, 3] = 20.0
    columns = pair_columns(_rgb(speckled), _rgb(smooth))
    assert not columns["pair.noise.b"].any(), "a flat image has no noise"
    noise = columns["pair.noise.a"]
    assert noise.dtype == np.float32 and noise.min() >= 0 and noise.max() <= 1
    assert noise.argmax() == np.ravel_multi_index((2, 3), smooth.shape)
    assert noise[0, 0] == 0, "pixels whose 3x3 neighbourhood misses the speckle are smooth"
    # A gradient is not noise: a pixel on a linear ramp equals its box mean (edges aside).
    ramp = np.add.outer(np.arange(5.0), np.arange(6.0)) + 1
    assert np.abs(pair_columns(_rgb(ramp), _rgb(ramp))["pair.noise.a"][1:-1, 1:-1]).max() < 1e-6


def test_pair_noise_of_stiff_pixels():
    y = np.array([[1.0, np.nan, np.inf, 1e30, -1.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    columns = pair_columns(_rgb(y), _rgb(np.zeros_like(y)))
    assert np.isfinite(columns["pair.noise.a"]).all() and columns["pair.noise.a"].max() <= 1
    assert not columns["pair.noise.b"].any(), "all black: 0 / 0 is 0"
    assert columns["pair.noise.a"][0, 1] == pytest.approx(1.0), "a NaN pixel counts as 0 beside bright ones"


def test_pair_columns_only_for_two_renders_with_rgb(rng):
    a, b = _render(rng), _render(rng)
    assert not any(n.startswith("pair.") for n in path_features(a, b)[0])
    for render in (a, b):
        render.update({c: rng.random((6, 5)).astype(np.float32) for c in "RGB"})
    columns, valid = path_features(a, b)
    expected = pair_columns(*(np.stack([r[c] for c in "RGB"], -1) for r in (a, b)))
    np.testing.assert_array_equal(columns["pair.contrast"], expected["pair.contrast"])
    assert not any(n.startswith("pair.") for n in path_features(a)[0])
    black = {f"{n}.{c}": np.zeros((6, 5), np.float32) for n in ("class.LDE",) for c in "RGB"}
    columns, valid = path_features({**black, "R": a["R"], "G": a["G"], "B": a["B"]}, {**black, **{c: b[c] for c in "RGB"}})
    assert not valid.any() and "pair.contrast" in columns  # contrast alone does not make a pixel valid


# ---- a model's columns, block by block ------------------------------------------------------------

def _stiff_pair(rng, shape=(11, 7)):
    """Two renders with RGB and classes, and every stiff case on rows that blocks split apart."""
    a = _render(rng, ("LDE", "LSDE", "LDSE", "LSSE"), shape)
    b = _render(rng, ("LDE", "LDDE", "LSDSE"), shape)
    a.update(_contribution("group.DiffDir", rng.random(shape + (3,))))
    b.update(_contribution("class.LDDDE", np.zeros(shape + (3,))))      # a class empty everywhere
    for render in (a, b):
        render.update({c: rng.random(shape).astype(np.float32) for c in "RGB"})
    a["class.LDE.R"][0, 0] = np.nan
    a["class.LSDE.G"][3, 2] = -5.0
    b["class.LDE.B"][4, 6] = np.inf
    for render in (a, b):
        for name in [n for n in render if n.startswith(("class.", "group."))]:
            render[name][5, 1] = 0.0           # all black in every class
            render[name][6, 3] = 1e30
        render["R"][3, 0], render["G"][7, 4], render["B"][10, 6] = np.nan, np.inf, -1.0
        render["R"][6, :] = 1e30               # a bright row right on a block border
    return a, b


def _assert_blocks_equal_full(renders, names, chunk_pixels):
    columns, valid = path_features(*renders)
    X, mask = model_features(renders, names, chunk_pixels=chunk_pixels)
    assert X.dtype == np.float32 and X.shape == (valid.size, len(names))
    np.testing.assert_array_equal(mask, valid)
    for j, name in enumerate(names):
        np.testing.assert_array_equal(X[:, j], columns[name].ravel() if name in columns else 0.0, err_msg=name)


@pytest.mark.parametrize("chunk_pixels", [1, 7, 15, 20, 1 << 20])  # 1 row, a row, 2 rows, 2.9 rows, all
def test_blocks_equal_the_full_computation_with_stiff_pixels(rng, chunk_pixels):
    a, b = _stiff_pair(rng)
    everything = feature_columns(a, b)
    assert set(everything) == set(path_features(a, b)[0])
    assert {"pair.contrast3x3", "pair.noise.a", "agg.caustic", "group.DiffDir"} <= set(everything)
    _assert_blocks_equal_full((a, b), everything, chunk_pixels)
    # A model's own subset and order, with a name these renders do not give (a column of zeros).
    _assert_blocks_equal_full((a, b), ["pair.noise.b", "class.LSE", "agg.length.3", "class.LDDDE",
                                       "pair.contrast3x3", "class.LDE"], chunk_pixels)


def test_blocks_cover_every_row_once_with_the_names_order(rng):
    a, b = _stiff_pair(rng)
    names = ["pair.contrast", "class.LSDE"]
    blocks = list(feature_blocks((a, b), names, chunk_pixels=20))
    assert [(rows.start, rows.stop) for rows, _, _ in blocks] == [(0, 2), (2, 4), (4, 6), (6, 8), (8, 10), (10, 11)]
    X, valid = model_features((a, b), names)
    np.testing.assert_array_equal(np.concatenate([block for _, block, _ in blocks]), X)
    np.testing.assert_array_equal(np.concatenate([mask for _, _, mask in blocks]), valid.ravel())


def test_blocks_of_real_renders_equal_the_full_computation(tmp_path):
    from testing import packages as scenes
    from trainer.data.exr import read_exr, write_exr
    from trainer.render.mitsuba.scene import load_scene
    from trainer.render.mitsuba.tagged_path import TaggedPath
    loaded = load_scene(scenes.write(tmp_path / "caustic", scenes.glass_caustic, res=24))
    renders = []
    for seed in (0, 1):
        algo = TaggedPath(loaded, seed, spp_per_pass=4)
        algo.step()
        write_exr(tmp_path / f"{seed}.exr", algo.result())
        renders.append(read_exr(tmp_path / f"{seed}.exr").channels)
    names = feature_columns(*renders)
    assert sum(n.startswith("class.") for n in names) >= 3 and "pair.noise.a" in names
    for chunk_pixels in (24, 100):  # one row; four rows and a bit
        _assert_blocks_equal_full(renders, names, chunk_pixels)


def test_block_memory_does_not_grow_with_the_image(rng):
    """Peak memory of the model's features beyond their output: set by the block size, not by the
    pixel count or by the classes the model does not read.  tracemalloc counts numpy's buffers."""
    classes = [f"L{'DS'[i % 2]}{'DS'[i // 2 % 2]}{'DS'[i // 4 % 2]}E" for i in range(8)]
    names, chunk = ["class.LDDDE", "pair.noise.a", "agg.caustic"], 4096

    def extra_peak(height, compute):
        renders = [_render(rng, classes, (height, 64)) for _ in range(2)]
        for render in renders:
            render.update({c: rng.random((height, 64)).astype(np.float32) for c in "RGB"})
        tracemalloc.start()
        result = compute(renders)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        return peak - height * 64 * (4 * len(names) + 1)   # less the matrix and the mask it returns

    blocks = lambda renders: model_features(renders, names, chunk_pixels=chunk)
    small, large = extra_peak(256, blocks), extra_peak(1024, blocks)
    # Per block: a few float64 (pixels,) and (pixels, 3) temporaries, ~200 bytes a pixel at most.
    assert large < 200 * chunk and large < 1.1 * small + 64 * 1024, (small, large)
    # Negative control: the full computation of every column grows with the image.
    assert extra_peak(1024, lambda renders: path_features(*renders)) > 4 * large


def test_blocks_name_bad_input(rng):
    a = _render(rng)
    b = _render(rng, shape=(6, 4))
    with pytest.raises(ValueError, match=r"class.LDE.R' has shape \(6, 4\).*\(6, 5\)"):
        model_features((a, b), ["class.LDE"])
    with pytest.raises(ValueError, match="no class"):
        model_features(({"R": np.ones((2, 2))},), ["class.LDE"])
    with pytest.raises(ValueError, match=r"has shape \(5,\)"):
        path_features(_contribution("class.LDE", np.ones((5, 3))))
