"""Cycles and Mitsuba path tracing agree on Blender's Principled BSDF and on sphere lights.

Boards: a Cornell box whose block and tilted panel wear one Principled material (Oren-Nayar: the
panel a Diffuse BSDF with a Roughness), 24x24 px, path
length 6, Cycles 6 runs x 384 spp against one tagged path tracer render of 6144 spp
(``testing/agreement.py``: every 8x8 region and the image, per channel, judged by z against
Student-t limits; false failure at most 1e-4).  Besides, every mean whose relative standard error
is at most 0.2% (the image always is, else the test fails) must be within 1% of the other
renderer's: for a true ratio of 1 that fails with probability below 30 x 5.7e-7 (5 standard
errors), and a noisier region is left to the z-test.

Negative control: Cycles' Multiscatter GGX is 5-7% brighter than plain GGX on the rough metal;
Cycles rendered with GGX does not agree with Mitsuba rendered from the Multiscatter export.
"""

import numpy as np
import pytest

from bench.blender import BLOCK, region_means
from testing import blender_parts as parts
from testing.agreement import judge, render_both, summary

RESOLUTION, RUNS, CYCLES_SPP, MITSUBA_SPP, LENGTH = 24, 6, 384, 6144, 6
RESOLVED = 2e-3
pytestmark = pytest.mark.slow

BOARDS = {
    "default": {},
    "rough": {"Base Color": (0.2, 0.5, 0.8, 1.0), "Roughness": 0.9, "Specular IOR Level": 1.0},
    "metal": {"Base Color": (0.9, 0.6, 0.3, 1.0), "Metallic": 1.0, "Roughness": 0.35,
              "Specular Tint": (1.0, 0.8, 0.6, 1.0)},
    "oren_nayar": {"Base Color": (0.8, 0.5, 0.3, 1.0), "Diffuse Roughness": 1.0},
}
# The panel of a board wears the block's material, or this one.
PANELS = {"oren_nayar": lambda: parts.bsdf_material("Felt", "ShaderNodeBsdfDiffuse", Color=(0.3, 0.6, 0.8, 1.0),
                                                    Roughness=0.7)}


def board(name, distribution="MULTI_GGX", sphere_light=False):
    """The board of ``BOARDS[name]``; lit by the ceiling area light, or by a sphere light (point
    light of radius 0.15, Soft Falloff off).  Both are hidden from the camera (Blender's default)."""
    scene = parts.new_scene(RESOLUTION)
    parts.cornell_box(scene, None if sphere_light else 40.0, light_size=0.6)
    if sphere_light:
        bulb = parts.light(scene, "POINT", "Bulb", (0.3, -0.4, 1.6), 60.0, shadow_soft_size=0.15)
        bulb.data.use_soft_falloff = False
    for light in (o for o in scene.objects if o.type == "LIGHT"):
        light.visible_camera = False
    material = parts.principled(name.title(), **BOARDS[name])
    material.node_tree.nodes["Principled BSDF"].distribution = distribution
    parts.box(scene, "Block", (0.9, 0.9, 0.9), (0.0, 0.1, 0.45), material, rotation_deg=(0, 0, 30))
    panel = PANELS[name]() if name in PANELS else material
    parts.box(scene, "Panel", (1.6, 0.05, 1.2), (0.0, 0.8, 0.9), panel, rotation_deg=(-20, 0, 0))
    return scene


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
    _check(*render_both(board(name, sphere_light=sphere_light), tmp_path, RUNS, CYCLES_SPP, MITSUBA_SPP, LENGTH))


def test_metal_agrees_with_either_distribution_and_needs_the_right_one(tmp_path):
    # Twice the samples: the glossy highlights leave the image mean at 0.27% standard error otherwise.
    spp = (2 * CYCLES_SPP, 2 * MITSUBA_SPP)
    multi = render_both(board("metal"), tmp_path / "multi", RUNS, *spp, LENGTH)
    single = render_both(board("metal", "GGX"), tmp_path / "single", RUNS, *spp, LENGTH)
    _check(*multi)
    _check(*single)
    crossed = judge(single[0], multi[1])
    assert not crossed["agree"], summary(crossed)


def test_factory_startup_scene_agrees(tmp_path):
    scene = parts.factory_startup(48, 27)
    _check(*render_both(scene, tmp_path, RUNS, CYCLES_SPP // 2, MITSUBA_SPP // 2, LENGTH))
