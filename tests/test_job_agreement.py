"""The agreement check on real renders: Cycles in two halves (its own variance, 1 dof per pixel)
against Mitsuba path tracing (variance over independent runs), at fixed sample counts and seeds.
The pair agrees; the same pair with B scaled by 1.05 does not."""

import numpy as np
import pytest

import bpy
from testing import blender_scenes
import mitsuba as mi
import trainer.render.mitsuba.tagged_path  # noqa: F401  (registers autoblend_path)
from addon.core import agreement
from addon.cycles import render_cycles
from addon.export import export_scene
from trainer.data.exr import read_exr, rgb
from trainer.render.mitsuba.scene import load_scene

RESOLUTION, CYCLES_SPP, MITSUBA_RUNS, MITSUBA_SPP, LENGTH = 32, 512, 8, 256, 6
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def renders(tmp_path_factory):
    """(A, var A, B, var B, dof B) of the Cornell box at 32x32 (16 regions of 8 px, 48 tests)."""
    tmp = tmp_path_factory.mktemp("cornell")
    scene = blender_scenes.build("cornell", RESOLUTION, tmp)
    package = export_scene(scene, bpy.context.evaluated_depsgraph_get(), tmp / "pkg", LENGTH)
    render_cycles(scene, tmp / "a.exr", samples=CYCLES_SPP, seed=1, max_path_length=LENGTH, variance=True)
    cycles = read_exr(tmp / "a.exr")
    loaded = load_scene(package)
    integrator = mi.load_dict({"type": "autoblend_path", "max_depth": LENGTH})
    runs = np.array([np.array(mi.render(loaded.mi_scene, integrator=integrator, spp=MITSUBA_SPP, seed=50 + s))
                     for s in range(MITSUBA_RUNS)], dtype=np.float64)[..., :3]
    return rgb(cycles), rgb(cycles, "variance."), runs.mean(0), runs.var(0, ddof=1) / MITSUBA_RUNS, MITSUBA_RUNS - 1


def test_agreeing_renders_agree(renders):
    # False-failure probability: at most 1e-4, the Bonferroni bound at false_alarm=1e-4, when both
    # renderers are unbiased and agree (tests/test_agreement.py verifies that on this scene).
    result = agreement.compare(renders[0], renders[1], 1, *renders[2:], false_alarm=1e-4)
    assert result.agrees, result.to_json()
    assert result.tests == 48 and result.invalid_pixels == 0


def test_b_scaled_by_5_percent_is_found(renders):
    a, var_a, b, var_b, dof = renders
    result = agreement.compare(a, var_a, 1, b * 1.05, var_b * 1.05 ** 2, dof)
    assert not result.agrees and result.fraction > 0.5
    assert result.ratio == pytest.approx(1 / 1.05, rel=0.02)
    assert result.message("Cycles", "Mitsuba").startswith("Cycles and Mitsuba disagree by 0.95")
