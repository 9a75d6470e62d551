"""The training scenes: the generator builds every one, each (and each committed .blend) exports to
a scene package with no unsupported part, random scenes are reproducible, and every scene
passes the Cycles/Mitsuba agreement check at 24x24 pixels (about a second per scene, so all of them)."""

import json
import pathlib
import sys

import numpy as np
import pytest

import bpy

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "blend_files"))
import make_scenes  # noqa: E402
import random_scene  # noqa: E402

from addon.bench import agreement  # noqa: E402
from addon.cycles import render_cycles  # noqa: E402
from addon.export import export_scene  # noqa: E402

TRANSLATABLE = {"diffuse", "conductor", "dielectric", "emission"}
MAX_BLEND_BYTES = 200_000


def _export(scene, out):
    package = export_scene(scene, bpy.context.evaluated_depsgraph_get(), out)
    return json.loads((package / "scene.json").read_text())


def _lit(description):
    return bool(description["lights"]) or description["world"] is not None or any(
        m["type"] == "emission" for m in description["materials"].values())


@pytest.mark.parametrize("name", list(make_scenes.SCENES))
def test_generator_builds_a_lit_exportable_scene(name, tmp_path):
    scene = make_scenes.build(name, 16, tmp_path)
    description = _export(scene, tmp_path / "pkg")
    assert description["shapes"] and _lit(description)
    assert {m["type"] for m in description["materials"].values()} <= TRANSLATABLE
    assert description["camera"]["resolution"] == [16, 16]


@pytest.mark.parametrize("name", list(make_scenes.SCENES))
def test_committed_blend_file_is_small_and_exports(name, tmp_path):
    path = ROOT / "blend_files" / f"{name}.blend"
    assert path.is_file(), f"{path} missing: run python blend_files/make_scenes.py"
    assert path.stat().st_size < MAX_BLEND_BYTES
    bpy.ops.wm.open_mainfile(filepath=str(path))
    assert _lit(_export(bpy.context.scene, tmp_path / "pkg"))


def test_unknown_scene_is_named():
    with pytest.raises(ValueError, match="no_such_scene"):
        make_scenes.build("no_such_scene")


def _random_description(seed, tmp_path):
    description = _export(random_scene.build(seed, 16), tmp_path / f"pkg{seed}")
    return {key: description[key] for key in ("camera", "materials", "shapes", "lights", "world")}


@pytest.mark.parametrize("seed", range(4))
def test_random_scene_is_reproducible_and_exports(seed, tmp_path):
    first = _random_description(seed, tmp_path)
    assert _lit(first) and first["shapes"]
    assert first == _random_description(seed, tmp_path / "again")
    assert first != _random_description(seed + 100, tmp_path)


# ---- agreement -------------------------------------------------------------------------------------

RESOLUTION, RUNS, CYCLES_SPP, MITSUBA_SPP, LENGTH = 24, 3, 128, 256, 6


def _agreement(name, tmp_path, mitsuba_length=LENGTH):
    """(z of 8x8 region means, z of the whole image's mean per channel) of Cycles against Mitsuba."""
    import mitsuba as mi
    import trainer.mitsuba.tagged_path  # noqa: F401  (registers autoblend_path)
    from trainer.exr import read_exr, rgb
    from trainer.mitsuba.scene import load_scene

    scene = make_scenes.build(name, RESOLUTION, tmp_path)
    package = export_scene(scene, bpy.context.evaluated_depsgraph_get(), tmp_path / "pkg", mitsuba_length)
    cycles = []
    for seed in range(RUNS):
        render_cycles(scene, tmp_path / f"c{seed}.exr", samples=CYCLES_SPP, seed=seed, max_path_length=LENGTH)
        cycles.append(rgb(read_exr(tmp_path / f"c{seed}.exr")))
    loaded = load_scene(package)
    integrator = mi.load_dict({"type": "autoblend_path", "max_depth": mitsuba_length})
    mitsuba = [np.array(mi.render(loaded.mi_scene, integrator=integrator, spp=MITSUBA_SPP, seed=100 + s))
               for s in range(RUNS)]
    return agreement(cycles, mitsuba)["z"], agreement(cycles, mitsuba, block=RESOLUTION)["z"]


def _agrees(regions, whole):
    # 27 region-channel z-scores of pure noise: mean z^2 ~ 1 +- 0.3, max |z| ~ 3.  The whole image's
    # mean is judged by its own standard error: caustic scenes are too noisy at this size for a
    # fixed 1% bound on the ratio of means (tests/test_agreement.py's), and a bias still shows.
    return np.mean(regions ** 2) < 2.5 and np.abs(regions).max() < 5 and np.abs(whole).max() < 4


@pytest.mark.slow
@pytest.mark.parametrize("name", list(make_scenes.SCENES))
def test_cycles_and_mitsuba_agree(name, tmp_path):
    regions, whole = _agreement(name, tmp_path)
    assert _agrees(regions, whole), (np.mean(regions ** 2), np.abs(regions).max(), whole)


@pytest.mark.slow
def test_agreement_detects_one_bounce_more(tmp_path):
    """The check can fail: Mitsuba with one segment more than Cycles (NOTES.md's off-by-one)."""
    assert not _agrees(*_agreement("cornell_diffuse", tmp_path, LENGTH + 1))
