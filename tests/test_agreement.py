"""Cycles and Mitsuba agree on every exported test scene: the converged Cycles image and the tagged
path tracer's image of the exported package have the same mean (1%) and differ by no more than the
noise between independent runs (z-scores of 8x8 region means).  32x32 pixels, path length 6."""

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
    scene = blender_scenes.build(name, RESOLUTION, tmp_path)
    package = export_scene(scene, bpy.context.evaluated_depsgraph_get(), tmp_path / "pkg", mitsuba_length)
    return agreement(_cycles_runs(scene, tmp_path, cycles_length), _mitsuba_runs(package, mitsuba_length))


def _agrees(result):
    z = result["z"]
    # 48 region-channel z-scores: pure noise gives mean z^2 ~ 1 +- 0.2 and max |z| ~ 3.
    return np.abs(result["mean_ratio"] - 1).max() < 0.01 and np.mean(z ** 2) < 2.5 and np.abs(z).max() < 5


@pytest.mark.parametrize("name", list(blender_scenes.SCENES))
def test_cycles_and_mitsuba_agree(name, tmp_path):
    result = _agreement(name, tmp_path, 6, 6)
    assert _agrees(result), (result["mean_ratio"], np.mean(result["z"] ** 2), np.abs(result["z"]).max())


def test_one_bounce_more_is_detected(tmp_path):
    """The check can fail: Mitsuba max_depth L + 1 against Cycles' L (the off-by-one of NOTES.md)."""
    assert not _agrees(_agreement("cornell", tmp_path, 3, 4))
