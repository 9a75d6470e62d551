"""The Principled BSDF's emission and coat: what the exporter writes and refuses, the package, the
Mitsuba side and Cycles against Mitsuba on the material boards ``emission`` and ``coat``.

Agreement: a board (``blend_files/material_board.py``) at 24x24 px, path length 6, Cycles 6 runs x
384 spp against one tagged path tracer render of 6144 spp (``testing/agreement.py``: every 8x8
region and the image, per channel, judged by z against Student-t limits; false failure at most
1e-4), and every mean resolved to 0.2% relative standard error within 1% of the other renderer's
(for a true ratio of 1 that fails with probability below 30 x 5.7e-7: 5 standard errors).
Negative controls render Mitsuba again from an edited package and must disagree with the same
Cycles runs.  Converged figures are in docs/conventions.md (``tests/measure_principled_coat.py``).
"""

import json

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from addon.core import scene_package as sp  # noqa: E402
from addon.export.materials import Unsupported, gather_material  # noqa: E402
from blend_files.material_board import board  # noqa: E402
from testing import blender_parts as parts  # noqa: E402
from testing import packages as scenes  # noqa: E402
from testing.agreement import MITSUBA_SEED, judge, render_both, summary  # noqa: E402
from tests.test_principled_agreement import CYCLES_SPP, LENGTH, MITSUBA_SPP, RESOLUTION, RUNS, _check  # noqa: E402
from trainer.render.luxcore.scene import convert as luxcore_convert  # noqa: E402
from trainer.render.mitsuba.scene import load_scene  # noqa: E402
from trainer.render.mitsuba.tagged_path import TaggedPath  # noqa: E402

GLOW = {"Emission Color": (1.0, 0.5, 0.25, 1.0), "Emission Strength": 2.0}


def _gather(**inputs):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return gather_material(parts.principled("Glow", **inputs), {})


def _mix_of(first, second):
    material = bpy.data.materials.new("Mixed")
    tree = material.node_tree
    tree.nodes.clear()
    mix = tree.nodes.new("ShaderNodeMixShader")
    for i, inputs in enumerate((first, second)):
        node = tree.nodes.new("ShaderNodeBsdfPrincipled")
        for socket, value in inputs.items():
            node.inputs[socket].default_value = value
        tree.links.new(node.outputs[0], mix.inputs[1 + i])
    tree.links.new(mix.outputs[0], tree.nodes.new("ShaderNodeOutputMaterial").inputs["Surface"])
    return material


def _mitsuba(package_dir, spp):
    """One tagged path tracer render of the package: ``from_runs``' (mean, variance, dof)."""
    tracer = TaggedPath(load_scene(package_dir), MITSUBA_SEED, spp_per_pass=min(spp, 128))
    while tracer.samples < spp:
        tracer.step()
    channels = tracer.result()
    mean, variance = (np.stack([channels[p + c] for c in "RGB"], -1).astype(np.float64) for p in ("", "variance."))
    return mean, variance, tracer.samples - 1


def _replace(package_dir, name, edit):
    """Rewrite the package's material ``name`` as ``edit(its JSON)`` returns it."""
    scene_json = package_dir / "scene.json"
    data = json.loads(scene_json.read_text())
    data["materials"][name] = edit(data["materials"][name])
    scene_json.write_text(json.dumps(data))


# ---- emission ----------------------------------------------------------------------------------
def test_emission_is_the_principled_material_with_its_radiance():
    glow = _gather(**GLOW)
    assert glow.type == "principled" and glow.emits()
    assert glow.radiance == pytest.approx((2.0, 1.0, 0.5))
    assert glow.specular_ior_level == pytest.approx(0.5)   # the default layers stay
    # With the specular layer off it would be a plain diffuse, which cannot emit: still principled.
    matte = _gather(**GLOW, **{"Specular IOR Level": 0.0})
    assert matte.type == "principled" and matte.specular_ior_level == 0.0 and matte.emits()
    # Strength 0 emits nothing, whatever drives the colour.
    assert not _gather(**{"Emission Color": (1.0, 1.0, 1.0, 1.0), "Specular IOR Level": 0.0}).emits()


@pytest.mark.parametrize("inputs, reason", [
    ({**GLOW, "Transmission Weight": 1.0}, "emits and has Transmission Weight 1; an emitting glass"),
    ({"Emission Strength": 1.0, "Emission Color": (2.0, 1.0, 0.5, 1.0), "Alpha": 0.5}, "Alpha = 0.5"),
])
def test_emission_it_cannot_reproduce_is_refused(inputs, reason):
    with pytest.raises(Unsupported, match=reason):
        _gather(**inputs)


def test_emission_inside_a_mix_is_refused_by_the_exporter_and_the_package(tmp_path):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    with pytest.raises(Unsupported, match="mixes an emission"):
        gather_material(_mix_of(GLOW, {}), {})
    package, meshes = scenes.cornell(res=16)
    glow = sp.Material("principled", roughness=0.5, radiance=(1.0, 1.0, 1.0))
    package.materials["White"] = sp.Material("mix", factor=0.5, layers=(glow, sp.Material("diffuse")))
    with pytest.raises(sp.ScenePackageError, match="an emission inside a mix"):
        sp.write_package(tmp_path / "p", package, meshes)


def test_an_emitting_principled_is_two_emitting_copies_that_reflect(tmp_path):
    package, meshes = scenes.cornell(res=16)
    package.materials["White"] = sp.Material("principled", color=(0.5, 0.5, 0.5), roughness=0.5,
                                             radiance=(1.0, 2.0, 3.0))
    sp.write_package(tmp_path / "p", package, meshes)
    assert sp.load_package(tmp_path / "p").materials["White"].radiance == (1.0, 2.0, 3.0)
    users = [s for s in package.shapes if s.material == "White"]
    shapes = load_scene(tmp_path / "p").mi_scene.shapes()
    glowing = [s for s in shapes if s.emitter() is not None and "PrincipledBSDF" in str(s.bsdf())]
    assert users and len(glowing) == 2 * len(users)
    with pytest.raises(sp.ScenePackageError, match=r"Principled BSDF.*not supported by the LuxCore"):
        luxcore_convert(tmp_path / "p")


@pytest.mark.slow
def test_cycles_and_mitsuba_agree_on_an_emitting_principled(tmp_path):
    cycles, mitsuba = render_both(board("emission", RESOLUTION), tmp_path, RUNS, CYCLES_SPP, MITSUBA_SPP, LENGTH)
    _check(cycles, mitsuba)
    # Negative control: the same emission from a black surface (Mitsuba without the reflection).
    _replace(tmp_path / "pkg", "Emission", lambda m: {"type": "emission", "radiance": m["radiance"]})
    crossed = judge(cycles, _mitsuba(tmp_path / "pkg", MITSUBA_SPP // 8))
    assert not crossed["agree"], summary(crossed)
