"""Blender's Mix Shader: what the exporter writes, what it refuses, and a negative control for the
agreement of the ``mix`` test scene (``testing/blender_scenes.py``; its agreement is
tests/test_agreement.py): Mitsuba given the block's two shaders the other way round disagrees with
Cycles, so that test can see a wrong factor."""

import json

import pytest

bpy = pytest.importorskip("bpy")

from addon.core.scene_package import ScenePackageError, load_package  # noqa: E402
from addon.export.materials import Unsupported, gather_material  # noqa: E402
from testing import blender_scenes  # noqa: E402
from testing.agreement import judge, render_both, summary, tagged_path  # noqa: E402


def _mix_material(first, second, fac=0.3):
    material = bpy.data.materials.new("Mixed")
    tree = material.node_tree
    tree.nodes.clear()
    mix = tree.nodes.new("ShaderNodeMixShader")
    mix.inputs["Fac"].default_value = fac
    for i, (idname, inputs) in enumerate((first, second), start=1):
        if idname is None:
            continue
        node = tree.nodes.new(idname)
        for socket, value in inputs.items():
            node.inputs[socket].default_value = value
        tree.links.new(node.outputs[0], mix.inputs[i])
    tree.links.new(mix.outputs[0], tree.nodes.new("ShaderNodeOutputMaterial").inputs["Surface"])
    return material


DIFFUSE = ("ShaderNodeBsdfDiffuse", {"Color": (0.8, 0.2, 0.1, 1.0)})
ROUGH = ("ShaderNodeBsdfGlossy", {"Roughness": 0.5})
MIRROR = ("ShaderNodeBsdfGlossy", {"Roughness": 0.0})
GLASS = ("ShaderNodeBsdfGlass", {"Roughness": 0.0})


def test_a_mix_is_its_two_layers_and_its_clamped_factor():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    material = gather_material(_mix_material(DIFFUSE, ROUGH, fac=1.7), {})
    assert material.type == "mix" and material.factor == 1.0
    assert [layer.type for layer in material.layers] == ["diffuse", "conductor"]
    both_delta = gather_material(_mix_material(MIRROR, GLASS), {})
    assert [layer.type for layer in both_delta.layers] == ["conductor", "dielectric"] and both_delta.delta()


@pytest.mark.parametrize("first, second, reason", [
    (DIFFUSE, MIRROR, "mixes a smooth"),
    (DIFFUSE, ("ShaderNodeEmission", {"Strength": 2.0}), "mixes an emission"),
    (DIFFUSE, (None, {}), "empty Shader input"),
    (DIFFUSE, ("ShaderNodeBsdfTranslucent", {}), "ShaderNodeBsdfTranslucent"),
])
def test_mixes_it_cannot_reproduce_are_refused(first, second, reason):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    with pytest.raises(Unsupported, match=reason):
        gather_material(_mix_material(first, second), {})


def _edited(package_dir, edit):
    scene_json = package_dir / "scene.json"
    data = json.loads(scene_json.read_text())
    edit(data["materials"])
    scene_json.write_text(json.dumps(data))


def test_the_package_refuses_a_mix_of_delta_and_non_delta_layers(tmp_path):
    scene = blender_scenes.build("mix", 8, tmp_path)
    from addon.export import export_scene
    package = export_scene(scene, bpy.context.evaluated_depsgraph_get(), tmp_path / "pkg")
    mirror = {"type": "conductor", "color": [1, 1, 1], "roughness": 0.0, "multiscatter": False}
    _edited(package, lambda materials: materials["HalfGlossy"]["layers"].__setitem__(1, mirror))
    with pytest.raises(ScenePackageError, match="HalfGlossy.*mixes a smooth"):
        load_package(package)


@pytest.mark.slow
def test_swapped_layers_are_seen_by_the_agreement_check(tmp_path):
    # 4x the agreement test's samples (tests/test_agreement.py): there the swap reached |z| 5.7
    # against a limit of ~4.7, too close to rely on; 4x the samples doubles the z of a real difference.
    scene = blender_scenes.build("mix", 24, tmp_path)
    cycles, mitsuba = render_both(scene, tmp_path, 6, 128, 1536, 6)
    assert judge(cycles, mitsuba)["agree"]
    package = tmp_path / "pkg"
    _edited(package, lambda materials: materials["HalfGlossy"].__setitem__(
        "layers", materials["HalfGlossy"]["layers"][::-1]))
    judged = judge(cycles, tagged_path(package, 1536))
    assert not judged["agree"], summary(judged)
