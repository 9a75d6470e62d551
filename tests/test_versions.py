"""Resume keeps a render only if the algorithm that made it still renders the same images."""

import numpy as np
import pytest

from trainer.data.exr import write_exr
from trainer.algorithms import algorithm_version, names
from trainer.data.assemble import PlanStep, complete_render

TRAINER_ALGORITHMS = names("mitsuba") + names("luxcore")


def _complete(path, algorithm, time_s, seed):
    return complete_render(path, PlanStep("x.exr", algorithm, time_s, seed, "a"))


def test_every_trainer_algorithm_has_a_version():
    assert all(algorithm_version(name) >= 1 for name in TRAINER_ALGORITHMS)
    assert algorithm_version("cycles_path") is None


def _render_file(path, **header):
    black = np.zeros((2, 2), np.float32)
    write_exr(path, {"R": black, "G": black, "B": black}, header)
    return path


@pytest.mark.parametrize("algorithm", TRAINER_ALGORITHMS)
def test_a_render_of_another_version_is_redone(tmp_path, algorithm):
    version = algorithm_version(algorithm)
    same = dict(algorithm=algorithm, seed=7, budget_s=0.5, algorithm_version=version)
    assert _complete(_render_file(tmp_path / "same.exr", **same), algorithm, 0.5, 7)
    older = dict(same, algorithm_version=version - 1)
    assert not _complete(_render_file(tmp_path / "old.exr", **older), algorithm, 0.5, 7)
    unversioned = {k: v for k, v in same.items() if k != "algorithm_version"}
    assert not _complete(_render_file(tmp_path / "none.exr", **unversioned), algorithm, 0.5, 7)


def test_renders_made_outside_the_trainer_are_not_versioned(tmp_path):
    # Cycles renders are imported by the add-on; their algorithm, seed and budget still count.
    path = _render_file(tmp_path / "a.exr", algorithm="cycles", seed=1, budget_s=1.0)
    assert algorithm_version("cycles") is None
    assert _complete(path, "cycles", 1.0, 1)
    assert not _complete(path, "cycles", 1.0, 2)
