"""Heckbert class ids and channel names (addon/core/paths.py): the contract every side uses."""
import pytest

from addon.core import paths


def test_id_round_trip_over_every_class_of_length_up_to_ten():
    names = paths.all_classes()
    assert len(names) == paths.class_count() == 1023
    assert len(set(names)) == 1023
    for cid, name in enumerate(names):
        assert paths.class_id(name) == cid
        assert paths.class_name(cid) == name


def test_ids_are_ordered_by_length_and_stable_when_the_maximum_grows():
    assert paths.all_classes(3)[:7] == ["LE", "LDE", "LSE", "LDDE", "LDSE", "LSDE", "LSSE"]
    lengths = [paths.class_length(n) for n in paths.all_classes()]
    assert lengths == sorted(lengths)
    assert lengths[0] == 1 and lengths[-1] == 10
    assert paths.all_classes(10)[:paths.class_count(4)] == paths.all_classes(4)
    for k in range(1, 11):
        assert sum(1 for n in lengths if n == k) == 2 ** (k - 1)


def test_vertex_nearest_the_light_is_most_significant():
    assert paths.class_id("LSDDE") > paths.class_id("LDSSE")   # S first -> high bit


@pytest.mark.parametrize("bad", ["", "LE ", "le", "LXE", "DE", "LD", "ELDL", "LGE"])
def test_bad_class_names_are_refused(bad):
    with pytest.raises(ValueError, match="Heckbert"):
        paths.class_id(bad)


@pytest.mark.parametrize("bad", [-1, 1.5])
def test_bad_ids_are_refused(bad):
    with pytest.raises(ValueError, match="non-negative integer"):
        paths.class_name(bad)


@pytest.mark.parametrize("bad", [0, 25])
def test_bad_maximum_lengths_are_refused(bad):
    with pytest.raises(ValueError, match="1..24"):
        paths.class_count(bad)


def test_channel_names():
    assert paths.class_channel("LDSE", "G") == "class.LDSE.G"
    assert paths.group_channel("DiffDir", "R") == "group.DiffDir.R"
    with pytest.raises(ValueError, match="Heckbert"):
        paths.class_channel("LQE", "R")
    with pytest.raises(ValueError, match="unknown class group"):
        paths.group_channel("Sparkle", "R")
