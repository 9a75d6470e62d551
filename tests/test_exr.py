"""EXR reading and writing: round trips, Blender-style multi-part files, and the error messages."""
import numpy as np
import OpenEXR
import pytest

from trainer.data.exr import ExrError, read_exr, rgb, write_exr


def _channels(rng, h=5, w=7):
    return {name: rng.random((h, w), dtype=np.float32) for name in
            ["R", "G", "B", "class.LDSE.R", "variance.G"]}


def test_round_trip_keeps_pixels_header_and_size(tmp_path, rng):
    channels = _channels(rng)
    channels["R"][0, :4] = [np.nan, np.inf, -1.0, 1e30]
    write_exr(tmp_path / "a.exr", channels, {"render_time": 1.5, "algorithm": "path", "spp": 16})
    image = read_exr(tmp_path / "a.exr")
    assert image.size == (7, 5)
    assert set(image.channels) == set(channels)
    for name, pixels in channels.items():
        assert image.channels[name].dtype == np.float32
        np.testing.assert_array_equal(image.channels[name], pixels)
    assert image.header["algorithm"] == "path"
    assert image.header["spp"] == 16
    assert image.header["render_time"] == pytest.approx(1.5)


def test_write_is_atomic_and_leaves_no_temp_files(tmp_path, rng):
    write_exr(tmp_path / "a.exr", _channels(rng))
    with pytest.raises(ExrError, match="header 'bad'"):
        write_exr(tmp_path / "a.exr", _channels(rng), {"bad": [1, 2]})
    assert [p.name for p in tmp_path.iterdir()] == ["a.exr"]
    assert read_exr(tmp_path / "a.exr").size == (7, 5)


def test_reads_every_part_of_a_blender_style_multipart_file(tmp_path, rng):
    h, w = 4, 6
    passes = {"ViewLayer.Combined": rng.random((h, w, 3)), "ViewLayer.Diffuse Direct": rng.random((h, w, 3))}
    parts = [OpenEXR.Part({}, {f"{part}.{c}": data[..., i].astype(np.float32) for i, c in enumerate("RGB")},
                          name=part) for part, data in passes.items()]
    OpenEXR.File(parts).write(str(tmp_path / "multi.exr"))
    image = read_exr(tmp_path / "multi.exr")
    assert image.size == (w, h)
    assert len(image.channels) == 6
    for part, data in passes.items():
        np.testing.assert_allclose(rgb(image, part + "."), data.astype(np.float32))


def test_rgb_stacks_and_names_missing_channels(rng):
    channels = _channels(rng)
    assert rgb(channels).shape == (5, 7, 3)
    np.testing.assert_array_equal(rgb(channels)[..., 1], channels["G"])
    with pytest.raises(KeyError, match="class.LDSE.G"):
        rgb(channels, "class.LDSE.")


def test_missing_file_and_non_exr_name_the_file(tmp_path):
    with pytest.raises(ExrError, match="nope.exr: no such"):
        read_exr(tmp_path / "nope.exr")
    (tmp_path / "text.exr").write_text("not an image")
    with pytest.raises(ExrError, match="text.exr: not an OpenEXR"):
        read_exr(tmp_path / "text.exr")


def test_write_rejects_mismatched_sizes_bad_shapes_and_big_ints(tmp_path):
    with pytest.raises(ExrError, match="channel 'G' is 3x2"):
        write_exr(tmp_path / "x.exr", {"R": np.zeros((4, 4)), "G": np.zeros((2, 3))})
    with pytest.raises(ExrError, match="must be 2-D"):
        write_exr(tmp_path / "x.exr", {"R": np.zeros((4, 4, 3))})
    with pytest.raises(ExrError, match="no channels"):
        write_exr(tmp_path / "x.exr", {})
    with pytest.raises(ExrError, match="32-bit"):
        write_exr(tmp_path / "x.exr", {"R": np.zeros((2, 2))}, {"n": 2 ** 40})
    assert not list(tmp_path.iterdir())
