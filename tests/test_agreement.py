"""Cycles and Mitsuba agree on every exported test scene: the converged Cycles image and the tagged
path tracer's image of the exported package have the same mean (1%, or within the noise where a
scene is too noisy to resolve 1%) and differ by no more than the noise between independent runs
(z-scores of 8x8 region means).  32x32 pixels, path length 6.

The scenes ``emitter_in_glass``, ``water_sheet`` and ``hidden_light`` are the regression tests of
the dielectric radiance convention and of lights hidden from the camera: before those were
matched they failed here with ratios of 2.2 (every region), 0.8-1.2 (regions) and a bright light
in Mitsuba only.
"""

import numpy as np
import pytest

import bpy
import blender_scenes
import mitsuba as mi
import trainer.mitsuba.tagged_path  # noqa: F401  (registers autoblend_path)
from addon.bench import agreement
from addon.cycles import render_cycles
from addon.export import export_scene
from trainer.exr import read_exr, rgb
from trainer.mitsuba.scene import load_scene

RESOLUTION, RUNS, CYCLES_SPP, MITSUBA_SPP = 32, 3, 192, 384
pytestmark = pytest.mark.slow


def _cycles_runs(scene, tmp_path, max_path_length):
    runs = []
    for seed in range(RUNS):
        render_cycles(scene, tmp_path / f"c{seed}.exr", samples=CYCLES_SPP, seed=seed, max_path_length=max_path_length)
        runs.append(rgb(read_exr(tmp_path / f"c{seed}.exr")))
    return runs


def _mitsuba_runs(package, max_depth):
    loaded = load_scene(package)
    integrator = mi.load_dict({"type": "autoblend_path", "max_depth": max_depth})
    return [np.array(mi.render(loaded.mi_scene, integrator=integrator, spp=MITSUBA_SPP, seed=100 + s))
            for s in range(RUNS)]


def _agreement(name, tmp_path, cycles_length, mitsuba_length):
    """(region statistics, whole-image statistics) of ``addon.bench.agreement``."""
    scene = blender_scenes.build(name, RESOLUTION, tmp_path)
    package = export_scene(scene, bpy.context.evaluated_depsgraph_get(), tmp_path / "pkg", mitsuba_length)
    cycles, mitsuba = _cycles_runs(scene, tmp_path, cycles_length), _mitsuba_runs(package, mitsuba_length)
    return agreement(cycles, mitsuba), agreement(cycles, mitsuba, block=RESOLUTION)


def _agrees(regions, image):
    """Pure noise passes with probability above 1 - 1e-4 (union bound over the three checks).

    Regions: 48 region-channel z-scores of pooled per-pixel variances (256 degrees of freedom,
    close to normal): mean z^2 ~ 1 +- 0.2; P(chi2_48 / 48 > 2.5) ~ 1e-7 and 48 P(|z| > 5) ~ 3e-5.
    Image mean: within 1%, or within 4.5 standard errors (3 P(|z| > 4.5) ~ 2e-5) in a scene whose
    noise cannot resolve 1% at these sample counts (light reaching walls only through glass).
    """
    z = regions["z"]
    mean_ok = (np.abs(regions["mean_ratio"] - 1) < 0.01) | (np.abs(image["z"][0]) < 4.5)
    return mean_ok.all() and np.mean(z ** 2) < 2.5 and np.abs(z).max() < 5


@pytest.mark.parametrize("name", list(blender_scenes.SCENES))
def test_cycles_and_mitsuba_agree(name, tmp_path):
    regions, image = _agreement(name, tmp_path, 6, 6)
    assert _agrees(regions, image), (regions["mean_ratio"], image["z"], np.mean(regions["z"] ** 2),
                                     np.abs(regions["z"]).max())


def test_one_bounce_more_is_detected(tmp_path):
    """The check can fail: Mitsuba max_depth L + 1 against Cycles' L (the off-by-one of NOTES.md)."""
    assert not _agrees(*_agreement("cornell", tmp_path, 3, 4))
