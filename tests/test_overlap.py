"""Coplanar overlapping faces between objects (addon/core/overlap.py), on exact geometry."""

import numpy as np
import pytest

from addon.core.overlap import coplanar_overlaps, world_triangles

SQUARE = np.array([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)], float)
FACES = np.array([(0, 1, 2), (0, 2, 3)])


def _square(dx=0.0, dy=0.0, dz=0.0, flip=False, matrix=np.eye(4)):
    faces = FACES[:, ::-1] if flip else FACES
    return world_triangles(SQUARE + (dx, dy, dz), faces, matrix)


def _rotation(seed):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = q * np.sign(np.linalg.det(q)), (3.0, -2.0, 5.0)
    return matrix


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_same_facing_overlap_is_found_with_its_area(seed):
    matrix = _rotation(seed)
    found = coplanar_overlaps([("Floor", _square(matrix=matrix)), ("Rug", _square(0.5, 0.25, matrix=matrix))])
    assert [(a, b) for a, b, _ in found] == [("Floor", "Rug")]
    assert found[0][2] == pytest.approx(0.5 * 0.75, rel=1e-9)


@pytest.mark.parametrize("other, why", [
    (_square(flip=True), "back to back (a box standing on the floor)"),
    (_square(1.0), "sharing an edge only"),
    (_square(dz=1e-3), "a millimetre above"),
    (_square(2.0), "in the plane, apart"),
])
def test_faces_that_do_not_fight_are_not_reported(other, why):
    assert coplanar_overlaps([("Floor", _square()), ("Other", other)]) == [], why


def test_faces_of_one_object_are_not_compared():
    both = np.concatenate([_square(), _square(0.5)])
    assert coplanar_overlaps([("Floor", both)]) == []
    assert coplanar_overlaps([("Floor", both), ("Empty", np.zeros((0, 3, 3)))]) == []


def test_degenerate_and_non_finite_triangles_are_left_out():
    bad = np.array([[(0, 0, 0), (1, 0, 0), (2, 0, 0)], [(np.nan, 0, 0), (1, 0, 0), (1, 1, 0)],
                    [(0, 0, np.inf), (1, 0, 0), (1, 1, 0)]], float)
    assert coplanar_overlaps([("Floor", _square()), ("Bad", bad)]) == []
    assert coplanar_overlaps([("Bad", bad), ("Worse", bad[1:])]) == []


def test_pairs_are_ordered_by_area():
    parts = [("Floor", _square()), ("Small", _square(0.9, 0.9)), ("Big", _square(0.1, 0.1))]
    found = coplanar_overlaps(parts)
    assert [(a, b) for a, b, _ in found] == [("Floor", "Big"), ("Small", "Big"), ("Floor", "Small")]
    assert found[0][2] == pytest.approx(0.81) and found[2][2] == pytest.approx(0.01)
