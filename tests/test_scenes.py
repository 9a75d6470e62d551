"""The training scenes: the generator builds every one, each (and each committed .blend) exports to
a scene package with no unsupported part, random scenes are reproducible, and every scene
passes the Cycles/Mitsuba agreement check at 24x24 pixels (one to three seconds per scene, so all of them)."""

import json
import pathlib

import pytest

import bpy

ROOT = pathlib.Path(__file__).resolve().parent.parent
from blend_files import make_scenes
from blend_files import random_scene

from addon.export import export_scene  # noqa: E402
from testing.agreement import judge, render_both, summary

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
    assert path.is_file(), f"{path} missing: run python -m blend_files.make_scenes"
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

# 24x24 px: nine 8x8 regions.  Mitsuba's per-sample variance makes one render enough on its side;
# Cycles needs runs for a per-pixel variance: six, whose five degrees of freedom per pixel keep the
# Welch-t limits honest (testing/agreement.py states them,
# false failure at most 1e-4 per test).
RESOLUTION, RUNS, CYCLES_SPP, MITSUBA_SPP, LENGTH = 24, 6, 32, 384, 6


def _judged(name, tmp_path, cycles_length=LENGTH, mitsuba_length=LENGTH):
    scene = make_scenes.build(name, RESOLUTION, tmp_path)
    return judge(*render_both(scene, tmp_path, RUNS, CYCLES_SPP, MITSUBA_SPP, cycles_length, mitsuba_length))


@pytest.mark.slow
@pytest.mark.parametrize("name", list(make_scenes.SCENES))
def test_cycles_and_mitsuba_agree(name, tmp_path):
    judged = _judged(name, tmp_path)
    assert judged["agree"], summary(judged)


@pytest.mark.slow
def test_agreement_detects_one_bounce_more(tmp_path):
    """The check can fail: Mitsuba with one segment more than Cycles (NOTES.md's off-by-one).

    At paths of 3 against 4 segments the fourth adds 5-19% to the walls.  At 6 against 7 the
    seventh adds about 1% to this box, which these sample counts do not resolve region by region.
    """
    judged = _judged("cornell_diffuse", tmp_path, 3, 4)
    assert not judged["agree"], summary(judged)
