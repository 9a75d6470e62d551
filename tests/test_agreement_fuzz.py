"""Agreement fuzzing in ``make test``: four hard random scenes (``blend_files/random_scene.py``,
``hard=True``) export with no refusal, and Cycles and Mitsuba's tagged path tracer agree on each
one region by region (``testing/agreement.py``: 24x24 px, 6 Cycles runs of 32 spp against
one Mitsuba render of 384 spp, path length 6; a false failure has probability at most 1e-4 per
scene), while Mitsuba's image made 10% brighter fails on seed 15.

The seeds cover every hard feature at least once: 0 (an emitter inside glass, nested glass,
mirrors facing each other), 15 (mirrors, a light facing the camera, a thin slab, scale 1e-3),
18 (a slab, an emitter inside glass, an open water sheet, scale 1e3), 26 (a water sheet, a facing
light); their lights are seen or hidden by the camera (``visible_camera`` drawn per light).

The benchmark's own runner (``python -m bench.blender --suite fuzz``: ``bench.blender.fuzz_renders``
at ``bench.blender.FUZZ``'s sample counts, 3 runs of 128 and 256 spp) renders the control seed:
one Mitsuba subprocess costs about what the other three scenes cost in this process.
"""


import numpy as np
import pytest

import bpy
from bench.blender import FUZZ, fuzz_judge, fuzz_renders
from addon.export import export_scene
from testing.agreement import from_runs, judge, render_both, summary

from blend_files import random_scene

SEEDS = (0, 15, 18, 26)
# The negative control's scene and error: seed 15's noise at these sample counts resolves 10% in
# its regions by more than twice the limit; the other seeds' caustics through glass do not
# (seed 0 not even 20%: its regions' variances rest on a few pixels, with few degrees of freedom).
CONTROL_SEED, CONTROL_ERROR = 15, 1.10
BENCH_FALSE_FAILURE = 1e-5
RESOLUTION, RUNS, CYCLES_SPP, MITSUBA_SPP, LENGTH = 24, 6, 32, 384, 6
pytestmark = pytest.mark.slow


def test_hard_random_scenes_are_exported(tmp_path):
    features = []
    for seed in SEEDS:
        scene = random_scene.build(seed, RESOLUTION, hard=True)
        export_scene(scene, bpy.context.evaluated_depsgraph_get(), tmp_path / f"pkg{seed}", LENGTH)
        features.append(scene["autoblend_hard"])
    for name in ("emitter_in_glass", "water_sheet", "facing_light", "nested_glass", "thin_slab",
                 "facing_mirrors", "scale 0.001", "scale 1000"):
        assert name in ",".join(features)


@pytest.mark.parametrize("seed", [seed for seed in SEEDS if seed != CONTROL_SEED])
def test_cycles_and_mitsuba_agree_on_hard_random_scene(seed, tmp_path):
    judged = judge(*render_both(random_scene.build(seed, RESOLUTION, hard=True), tmp_path,
                                RUNS, CYCLES_SPP, MITSUBA_SPP, LENGTH))
    assert judged["agree"], summary(judged)


def test_bench_fuzz_runner_agrees_and_flags_a_ten_percent_error(tmp_path):
    """The benchmark's runner on the control seed: complete rows that agree (judged as above, from
    the runs' spread on both sides), and 10% brighter Mitsuba images that fail, both by this
    judge and by ``fuzz_judge``."""
    (row,) = fuzz_renders((CONTROL_SEED,), tmp_path)
    assert row["refused"] is None and "facing_light" in row["features"]
    shape = (FUZZ["resolution"], FUZZ["resolution"], 3)
    assert [image.shape for image in row["cycles"] + row["mitsuba"]] == [shape] * (2 * FUZZ["runs"])
    # Three runs give 2 degrees of freedom per pixel on both sides, where the Welch limits are
    # optimistic (2.5x at 1e-2 on synthetic caustic-like noise): judged at 1e-5 to stay below 1e-4.
    judged = judge(from_runs(row["cycles"]), from_runs(row["mitsuba"]), BENCH_FALSE_FAILURE)
    assert judged["agree"], summary(judged)
    brighter = dict(row, mitsuba=[image * CONTROL_ERROR for image in row["mitsuba"]])
    judged = judge(from_runs(brighter["cycles"]), from_runs(brighter["mitsuba"]), BENCH_FALSE_FAILURE)
    assert not judged["agree"], summary(judged)
    fuzz_judge([brighter])
    assert brighter["fails"] and np.isfinite(brighter["max_z"]), brighter["max_z"]
