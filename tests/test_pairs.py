"""Algorithm pairs as configuration: parsing, renderers, and which member gives the features."""

import pytest

from trainer import algorithms as pairs
from trainer.algorithms import PairError, parse_pair
from trainer.cli import build_parser
from trainer.render.dispatch import algorithm_class


def test_paper_and_default_pairs():
    assert [p.name for p in pairs.PAPER_PAIRS] == ["sppm+lux_bdpt", "sppm+lux_mlt"]
    assert pairs.DEFAULT_PAIR.name == "cycles_path+sppm"
    assert parse_pair("sppm+lux_bdpt").renderers() == ("mitsuba", "luxcore")


@pytest.mark.parametrize("text,sources", [
    ("sppm+lux_bdpt", (("a",), "classes")), ("lux_mlt+sppm", (("b",), "classes")),
    ("path+sppm", (("a", "b"), "classes")), ("cycles_path+sppm", (("b",), "classes")),
    ("cycles_path+lux_bdpt", (("a",), "groups")), ("cycles_path+cycles_guiding", (("a", "b"), "groups"))])
def test_features_come_from_the_members_with_classes(text, sources):
    assert parse_pair(text).feature_sources() == sources


@pytest.mark.parametrize("text,message", [
    ("sppm", "two algorithm names"), ("sppm+", "two algorithm names"), ("a+b+c", "two algorithm names"),
    ("sppm+lux_nope", "unknown algorithm.*lux_nope"), ("sppm+sppm", "with itself"),
    ("lux_bdpt+lux_mlt", "no features")])
def test_bad_pairs_are_errors_naming_them(text, message):
    with pytest.raises(PairError, match=message):
        parse_pair(text)


def test_table_is_complete_and_every_non_blender_algorithm_renders_here():
    for name, row in pairs.ALGORITHMS.items():
        assert row.name == name and row.renderer in pairs.RENDERERS and row.info in pairs.INFO and row.what
        assert (row.version is None) == (row.renderer == "blender")
        if row.renderer == "mitsuba":
            assert algorithm_class(name).name == name and not row.settings
        if row.renderer == "luxcore":
            assert row.settings["renderengine.type"] and row.implementation is None


def test_cli_render_accepts_luxcore_algorithms(tmp_path):
    args = build_parser().parse_args(["render", "--scene", str(tmp_path), "--algorithm", "lux_bdpt",
                                      "--time", "1", "--out", str(tmp_path / "x.exr")])
    assert args.algorithm == "lux_bdpt"
