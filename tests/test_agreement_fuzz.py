"""Agreement fuzzing in ``make test``: four hard random scenes (``blend_files/random_scene.py``,
``hard=True``) rendered by Cycles and by Mitsuba's tagged path tracer at fixed sample counts
(``addon.bench.FUZZ``: 24x24 px, 3 runs of 128 and 256 spp, path length 6) agree region by region.

The seeds cover every hard feature at least once: 0 (an emitter inside glass, nested glass,
mirrors facing each other), 15 (mirrors, a light facing the camera, a thin slab, scale 1e-3),
18 (a slab, an emitter inside glass, an open water sheet, scale 1e3), 26 (a water sheet, a facing
light); their lights are seen or hidden by the camera (``visible_camera`` drawn per light).  The
limit is ``addon.bench.fuzz_limit`` over all their region and image z-scores: a false failure has
probability 1e-5 for normal z, below 1e-4 with the pooled variances' heavier tails.  The whole
run of N scenes is ``python -m addon.bench --suite fuzz --scenes N``.
"""

import numpy as np
import pytest

from addon.bench import fuzz_judge, fuzz_renders

SEEDS = (0, 15, 18, 26)
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def rows(tmp_path_factory):
    return fuzz_renders(SEEDS, tmp_path_factory.mktemp("fuzz"))


def test_hard_random_scenes_are_exported(rows):
    assert [row["refused"] for row in rows] == [None] * len(SEEDS)
    features = ",".join(row["features"] for row in rows)
    for name in ("emitter_in_glass", "water_sheet", "facing_light", "nested_glass", "thin_slab",
                 "facing_mirrors", "scale 0.001", "scale 1000"):
        assert name in features


def test_cycles_and_mitsuba_agree_on_hard_random_scenes(rows):
    limit = fuzz_judge(rows)
    failing = [(row["seed"], row["features"], round(row["max_z"], 2)) for row in rows if row["fails"]]
    assert not failing, f"beyond |z| {limit:.2f}: {failing}"


def test_a_five_percent_error_is_detected(rows):
    """Negative control: Mitsuba's images 5% brighter fail on at least one scene."""
    brighter = [dict(row, mitsuba=[image * 1.05 for image in row["mitsuba"]]) for row in rows]
    fuzz_judge(brighter)
    assert any(row["fails"] for row in brighter), [round(row["max_z"], 2) for row in brighter]
    assert np.isfinite([row["max_z"] for row in brighter]).all()
