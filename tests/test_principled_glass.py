"""Blender's Principled BSDF as glass (Transmission Weight 1): Cycles and Mitsuba path tracing agree
on the smooth material board, and what the exporter cannot reproduce is refused with the reason.
The rough board (Multiscatter GGX, the node's default) is measured by ``python -m bench.blender
--suite boards`` (``board_glass_principled``; its 5x samples cost a minute); the plugin's white
reflection tint is tests/test_principled_microfacet.py.

Agreement as in ``tests/test_principled_agreement.py`` (its ``_check``: every 8x8 region and the
image judged by z against Student-t limits, false failure at most 1e-4; resolved means within 1%).
The board's panel is diffuse (light through one glass object) and it takes 2x the samples: the 1%
check needs the image mean to 0.2% for the two renderers together.  Negative control: the same board exported as a Glass node of the same colour (which
tints the reflection too and the transmission by the colour, not its square root) disagrees.
"""

import pytest

from blend_files.material_board import board
from testing.agreement import judge, render_both, summary
from tests.test_principled_agreement import CYCLES_SPP, LENGTH, MITSUBA_SPP, RESOLUTION, RUNS, _check

bpy = pytest.importorskip("bpy")
pytestmark = pytest.mark.slow


def test_smooth_principled_glass_agrees_and_is_not_a_glass_node(tmp_path):
    scene = board("glass_principled_smooth", RESOLUTION)
    spp = (2 * CYCLES_SPP, 2 * MITSUBA_SPP)
    principled = render_both(scene, tmp_path / "principled", RUNS, *spp, LENGTH)
    _check(*principled)
    # Negative control: a Glass node of the Base Color, rendered by Mitsuba, against Cycles' Principled.
    node_inputs = scene.objects["Block"].active_material.node_tree.nodes["Principled BSDF"].inputs
    color, ior = tuple(node_inputs["Base Color"].default_value), node_inputs["IOR"].default_value
    glass = bpy.data.materials.new("AsGlassNode")
    node = glass.node_tree.nodes.new("ShaderNodeBsdfGlass")
    node.inputs["Color"].default_value, node.inputs["IOR"].default_value = color, ior
    node.inputs["Roughness"].default_value = 0.0
    output = next(n for n in glass.node_tree.nodes if n.bl_idname == "ShaderNodeOutputMaterial")
    glass.node_tree.links.new(node.outputs[0], output.inputs["Surface"])
    scene.objects["Block"].active_material = glass
    as_node = render_both(scene, tmp_path / "node", 2, CYCLES_SPP // 8, MITSUBA_SPP, LENGTH)
    crossed = judge(principled[0], as_node[1])
    assert not crossed["agree"], summary(crossed)


@pytest.mark.parametrize("inputs, reason", [
    ({"Transmission Weight": 0.5, "Roughness": 0.0}, "Transmission Weight 0.5 and Roughness 0: its smooth glass"),
    ({"Transmission Weight": 1.0, "Metallic": 0.3, "Roughness": 0.0}, "smooth glass lobe beside the metal"),
    ({"Transmission Weight": 1.0, "Specular Tint": (1.0, 0.5, 0.5, 1.0)}, "only white is supported"),
    ({"Transmission Weight": 1.0, "IOR": 1.0}, "IOR 1; it must be > 1"),
])
def test_principled_glass_it_cannot_reproduce_is_refused(inputs, reason):
    from addon.export.materials import Unsupported, gather_material
    from testing import blender_parts as parts
    bpy.ops.wm.read_factory_settings(use_empty=True)
    with pytest.raises(Unsupported, match=reason):
        gather_material(parts.principled("Glassy", **inputs), {})


def test_principled_glass_exports_white_reflection_and_root_tint():
    from addon.export.materials import gather_material
    from testing import blender_parts as parts
    bpy.ops.wm.read_factory_settings(use_empty=True)
    material = gather_material(parts.principled("Glassy", **{"Transmission Weight": 1.0, "Roughness": 0.0,
                                                             "Base Color": (0.64, 0.25, 1.5, 1.0)}), {})
    assert (material.type, material.reflection_color, material.roughness) == ("dielectric", (1.0, 1.0, 1.0), 0.0)
    assert material.color == pytest.approx((0.8, 0.5, 1.0))   # sqrt of the Base Color clamped to [0, 1]
