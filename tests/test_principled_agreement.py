"""Cycles and Mitsuba path tracing agree on Blender's Principled BSDF, rough Glossy and Glass nodes and sphere lights.

Boards (``blend_files/material_board.py``): a Cornell box whose block and tilted panel wear one
Principled material (Oren-Nayar: the panel a Diffuse BSDF with a Roughness), 24x24 px, path
length 6, Cycles 6 runs x 384 spp against one tagged path tracer render of 6144 spp
(``testing/agreement.py``: every 8x8 region and the image, per channel, judged by z against
Student-t limits; false failure at most 1e-4).  Besides, every mean whose relative standard error
is at most 0.2% (the image always is, else the test fails) must be within 1% of the other
renderer's: for a true ratio of 1 that fails with probability below 30 x 5.7e-7 (5 standard
errors), and a noisier region is left to the z-test.

Negative controls: Cycles' Multiscatter GGX is 5-7% brighter than plain GGX on the rough metal
and on the rough Glossy node; Cycles rendered with GGX does not agree with Mitsuba rendered from
the Multiscatter export.  The rough glass board is noisier (light through two glass objects): it
takes 5x the samples for its image mean to be resolved to 0.2%.
"""

import numpy as np
import pytest

from bench.blender import BLOCK, region_means
from blend_files.material_board import board
from testing import blender_parts as parts
from testing.agreement import judge, render_both, summary

RESOLUTION, RUNS, CYCLES_SPP, MITSUBA_SPP, LENGTH = 24, 6, 384, 6144, 6
RESOLVED = 2e-3
pytestmark = pytest.mark.slow


def within_one_percent(first, second):
    """Means (8x8 regions and the image, per channel) resolved to RESOLVED relative standard error:
    ``(ratios, resolved mask)``."""
    ratios, resolved = [], []
    height, width, _ = first[0].shape
    for block in (BLOCK, min(height, width)):
        means = [region_means(m[None], block)[0] for m, _, _ in (first, second)]
        variance = sum(region_means(v[None], block)[0] / block ** 2 for _, v, _ in (first, second))
        ratios.append(means[0] / means[1])
        resolved.append(np.sqrt(variance) <= RESOLVED * means[1])
    return np.concatenate(ratios), np.concatenate(resolved)


def _check(cycles, mitsuba):
    judged = judge(cycles, mitsuba)
    assert judged["agree"], summary(judged)
    ratios, resolved = within_one_percent(cycles, mitsuba)
    assert resolved[-1].all(), "the image mean is not resolved to 0.2%: render more samples"
    off = resolved & (np.abs(ratios - 1.0) > 0.01)
    assert not off.any(), f"Cycles / Mitsuba beyond 1% in resolved means: {ratios[off]}"


@pytest.mark.parametrize("name, sphere_light", [("default", True), ("rough", False), ("oren_nayar", False)])
def test_principled_board_agrees(name, sphere_light, tmp_path):
    scene = board(name, RESOLUTION, sphere_light=sphere_light)
    _check(*render_both(scene, tmp_path, RUNS, CYCLES_SPP, MITSUBA_SPP, LENGTH))


def test_metal_agrees_with_either_distribution_and_needs_the_right_one(tmp_path):
    # Twice the samples: the glossy highlights leave the image mean at 0.27% standard error otherwise.
    spp = (2 * CYCLES_SPP, 2 * MITSUBA_SPP)
    multi = render_both(board("metal", RESOLUTION), tmp_path / "multi", RUNS, *spp, LENGTH)
    single = render_both(board("metal", RESOLUTION, "GGX"), tmp_path / "single", RUNS, *spp, LENGTH)
    _check(*multi)
    _check(*single)
    crossed = judge(single[0], multi[1])
    assert not crossed["agree"], summary(crossed)


def test_rough_glass_node_with_its_default_multiscatter_agrees(tmp_path):
    spp = (5 * CYCLES_SPP, 5 * MITSUBA_SPP)
    _check(*render_both(board("glass", RESOLUTION), tmp_path, RUNS, *spp, LENGTH))


def test_glossy_node_agrees_with_either_distribution_and_needs_the_right_one(tmp_path):
    multi = render_both(board("glossy", RESOLUTION), tmp_path / "multi", RUNS, CYCLES_SPP, MITSUBA_SPP, LENGTH)
    single = render_both(board("glossy", RESOLUTION, "GGX"), tmp_path / "single", RUNS, CYCLES_SPP, MITSUBA_SPP,
                         LENGTH)
    _check(*multi)
    _check(*single)
    crossed = judge(single[0], multi[1])
    assert not crossed["agree"], summary(crossed)


def test_factory_startup_scene_agrees(tmp_path):
    scene = parts.factory_startup(48, 27)
    _check(*render_both(scene, tmp_path, RUNS, CYCLES_SPP // 2, MITSUBA_SPP // 2, LENGTH))
