"""An Image Texture on the Roughness of a Glossy, Glass or Principled BSDF node, and on a Principled
BSDF's Metallic: what the exporter writes and refuses, the plugins' per-lookup roughness against the
constant plugins (and the Metallic mix against the Metallic plugin), and Cycles vs Mitsuba agreement
renders of a panel whose roughness ramps 0.2 -> 0.8 (or Metallic 0 -> 1) across its UVs, each with
a negative control."""

import json

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from addon.core.scene_package import Texture  # noqa: E402
from addon.export.materials import Unsupported, gather_material  # noqa: E402
from testing.agreement import judge, render_both, summary, tagged_path  # noqa: E402
from testing.blender_parts import cornell_box, mesh_object, new_scene, write_data_exr  # noqa: E402
from trainer.render.mitsuba import microfacet, principled  # noqa: E402, F401  (register their plugins)
from trainer.render.mitsuba import image_texture  # noqa: E402, F401  (registers autoblend_image)

SIZE = 16


def ramp_texels(low=0.2, high=0.8):
    """(H, W, 4) texels whose luminance ramps ``low`` -> ``high`` along u, coloured so that the
    first channel is 0.1 above it (a reader of one channel would be 0.1 off)."""
    lum = low + (high - low) * (np.arange(SIZE) + 0.5) / SIZE
    rgba = np.ones((SIZE, SIZE, 4), np.float32)
    rgba[..., 0] = lum + 0.1
    rgba[..., 1] = lum - 0.1 * 0.2126 / 0.7152
    rgba[..., 2] = lum
    return rgba


METALLIC_RAMP = ramp_texels(0.0, 1.0)


def rough_material(tmp_path, node="ShaderNodeBsdfGlossy", texels=None, colorspace="Non-Color", socket="Roughness"):
    path = write_data_exr(tmp_path / "rough.exr", ramp_texels() if texels is None else texels)
    material = bpy.data.materials.new("RampMetal")
    tree = material.node_tree
    tree.nodes.clear()
    texture = tree.nodes.new("ShaderNodeTexImage")
    texture.image = bpy.data.images.load(str(path))
    texture.image.colorspace_settings.name = colorspace
    bsdf = tree.nodes.new(node)
    if node == "ShaderNodeBsdfPrincipled":   # a rough metal, as the Glossy node's
        bsdf.inputs["Metallic"].default_value, bsdf.inputs["Roughness"].default_value = 1.0, 0.4
    bsdf.inputs["Base Color" if node == "ShaderNodeBsdfPrincipled" else "Color"].default_value = (0.9, 0.7, 0.4, 1.0)
    tree.links.new(texture.outputs["Color"], bsdf.inputs[socket])
    tree.links.new(bsdf.outputs[0], tree.nodes.new("ShaderNodeOutputMaterial").inputs["Surface"])
    return material


# ---- the exporter ------------------------------------------------------------------------------
@pytest.mark.parametrize("node, kind", [("ShaderNodeBsdfGlossy", "conductor"), ("ShaderNodeBsdfGlass", "dielectric"),
                                        ("ShaderNodeBsdfPrincipled", "principled")])
def test_a_roughness_texture_is_exported_as_a_linear_texture(tmp_path, node, kind):
    new_scene(8)
    textures = {}
    material = gather_material(rough_material(tmp_path, node), textures)
    assert material.type == kind and isinstance(material.roughness, Texture) and material.multiscatter
    assert material.roughness.colorspace == "linear" and material.roughness.path in textures
    assert material.rough() and not material.delta() and material.textured()


@pytest.mark.parametrize("low, high, colorspace, reason", [
    (0.0, 0.8, "Non-Color", r"texels from 0\.025 to 0\.775; every texel must lie in \[0\.03162, 1\]"),
    (0.2, 1.3, "Non-Color", r"texels from 0\.2344 to 1\.266"),
    (0.2, 0.8, "sRGB", "colour space 'sRGB'; set it to Non-Color"),
])
def test_roughness_textures_it_cannot_reproduce_are_refused(tmp_path, low, high, colorspace, reason):
    new_scene(8)
    texels = ramp_texels(low, high)
    texels[..., :3] = texels[..., 2:3]   # grey: the message's range is the ramp's
    with pytest.raises(Unsupported, match=reason):
        gather_material(rough_material(tmp_path, texels=texels, colorspace=colorspace), {})


def test_a_textured_roughness_under_principled_transmission_is_refused(tmp_path):
    new_scene(8)
    material = rough_material(tmp_path, "ShaderNodeBsdfPrincipled")
    material.node_tree.nodes["Principled BSDF"].inputs["Transmission Weight"].default_value = 0.5
    with pytest.raises(Unsupported, match="Roughness input linked"):
        gather_material(material, {})


def test_a_metallic_texture_is_a_mix_of_metallic_0_and_1(tmp_path):
    new_scene(8)
    material = rough_material(tmp_path, "ShaderNodeBsdfPrincipled", METALLIC_RAMP, socket="Metallic")
    bsdf = material.node_tree.nodes["Principled BSDF"]
    bsdf.inputs["Coat Weight"].default_value, bsdf.inputs["Coat Roughness"].default_value = 0.5, 0.2
    mix = gather_material(material, {})
    assert mix.type == "mix" and isinstance(mix.factor, Texture) and mix.factor.colorspace == "linear"
    assert [layer.metallic for layer in mix.layers] == [0.0, 1.0]
    assert all(layer.coat_weight == 0.5 and layer.roughness == pytest.approx(0.4) for layer in mix.layers)
    bsdf.inputs["Coat Weight"].default_value, bsdf.inputs["Emission Strength"].default_value = 0.0, 1.0
    with pytest.raises(Unsupported, match="emits and has a textured Metallic"):
        gather_material(material, {})


def test_the_metallic_mix_is_the_principled_plugin_at_that_metallic():
    common = {"type": "autoblend_principled", "roughness": 0.45, "coat_weight": 0.3, "coat_roughness": 0.2,
              "specular_tint": mi.ScalarColor3f(1, 0.8, 0.6), "base_color": {"type": "rgb", "value": [0.8, 0.5, 0.2]}}
    metallic = 0.35
    mixed = mi.load_dict({"type": "blendbsdf", "weight": metallic, "bsdf_0": {**common, "metallic": 0.0},
                          "bsdf_1": {**common, "metallic": 1.0}})
    single = mi.load_dict({**common, "metallic": metallic})
    rng = np.random.default_rng(3)
    wo = rng.normal(size=(256, 3))
    wo[:, 2] = np.abs(wo[:, 2])
    wo /= np.linalg.norm(wo, axis=1, keepdims=True)
    si = dr.zeros(mi.SurfaceInteraction3f, 256)
    si.wi = dr.normalize(mi.Vector3f(0.3, -0.2, 0.93))
    ctx = mi.BSDFContext()
    values = [np.array(p.eval(ctx, si, mi.Vector3f(wo.T))) for p in (mixed, single)]
    np.testing.assert_allclose(values[0], values[1], rtol=2e-5, atol=1e-7)


def test_a_roughness_driven_by_another_node_is_refused():
    new_scene(8)
    material = bpy.data.materials.new("Noisy")
    tree = material.node_tree
    glossy = tree.nodes.new("ShaderNodeBsdfGlossy")
    tree.links.new(tree.nodes.new("ShaderNodeTexNoise").outputs["Fac"], glossy.inputs["Roughness"])
    tree.links.new(glossy.outputs[0], tree.nodes["Material Output"].inputs["Surface"])
    with pytest.raises(Unsupported, match="Roughness driven by 'Noise Texture'"):
        gather_material(material, {})


# ---- the plugin: per lookup, the constant plugin at the looked-up value ---------------------------
PLUGINS = {"glossy": {"type": "autoblend_microfacet"}, "glass": {"type": "autoblend_microfacet", "ior": 1.5},
           "principled": {"type": "autoblend_principled", "metallic": 0.4, "specular_tint": mi.ScalarColor3f(1, 0.8, 0.6)}}


@pytest.mark.parametrize("plugin", PLUGINS)
def test_per_lookup_roughness_is_the_constant_plugin_at_that_value(tmp_path, plugin):
    path = write_data_exr(tmp_path / "rough.exr", ramp_texels())
    texture = {"type": "autoblend_image", "filename": str(path), "colorspace": "linear"}
    textured = mi.load_dict({**PLUGINS[plugin], "roughness": texture})
    lookup = mi.load_dict(texture)
    rng = np.random.default_rng(7)
    n = 64
    wo = rng.normal(size=(n, 3))
    wo /= np.linalg.norm(wo, axis=1, keepdims=True)
    wo[: n // 2, 2] = np.abs(wo[: n // 2, 2])   # half above (reflection), the rest any side
    ctx = mi.BSDFContext()
    for u in (0.03, 0.41, 0.77):
        si = dr.zeros(mi.SurfaceInteraction3f, n)
        si.uv = mi.Point2f(u, 0.5)
        si.wi = dr.normalize(mi.Vector3f(0.3, -0.2, 0.93))
        roughness = float(lookup.eval_1(si)[0])
        constant = mi.load_dict({**PLUGINS[plugin], "roughness": roughness})
        direction = mi.Vector3f(wo.T)
        sample1, sample2 = mi.Float(rng.random(n)), mi.Point2f(rng.random((2, n)))
        for query in (lambda p: p.eval(ctx, si, direction), lambda p: p.pdf(ctx, si, direction),
                      lambda p: p.sample(ctx, si, sample1, sample2)[0].wo,
                      lambda p: p.sample(ctx, si, sample1, sample2)[1]):
            assert np.array_equal(np.array(query(textured)), np.array(query(constant)))


# ---- Cycles against Mitsuba --------------------------------------------------------------------
def ramp_panel_scene(tmp_path, node="ShaderNodeBsdfGlossy", socket="Roughness", resolution=24):
    """The Cornell box with a rough metal panel tilted to mirror the ceiling light to the camera,
    its roughness an image ramping 0.2 -> 0.8 along u (left to right); or (``socket`` Metallic) a
    Principled BSDF of Roughness 0.4 whose Metallic ramps 0 -> 1."""
    scene = new_scene(resolution)
    cornell_box(scene, 40.0, light_size=0.6)
    centre, across, up = np.array([0.0, 0.6, 0.6]), np.array([0.7, 0.0, 0.0]), np.array([0.0, 0.587, 0.809]) * 0.5
    corners = [centre - across - up, centre + across - up, centre + across + up, centre - across + up]
    texels = METALLIC_RAMP if socket == "Metallic" else None
    panel = mesh_object(scene, "Panel", corners, [(0, 1, 2, 3)], rough_material(tmp_path, node, texels, socket=socket))
    panel.data.uv_layers.new(name="UVMap").data.foreach_set("uv", [0, 0, 1, 0, 1, 1, 0, 1])
    return scene


def mean_roughness(material):
    material["roughness"] = 0.5


@pytest.mark.parametrize("node", ["ShaderNodeBsdfGlossy", "ShaderNodeBsdfPrincipled"])
def test_a_roughness_ramp_agrees_with_cycles_and_its_mean_does_not(tmp_path, node):
    # judge's FALSE_FAILURE (1e-4, testing/agreement.py) for each agreement.  Negative control: the
    # ramp's mean 0.5 as a constant, |z| 7.0 against a limit of 4.65 at these fixed samples and seeds
    # (converged figures: tests/measure_texture_roughness.py, docs/conventions.md).  A Metallic ramp
    # is checked by the plugin test above and converged in the measure script: here neither its
    # mean nor its reverse was seen (|z| 2.7, 3.3 against 4.66), so a render would test nothing.
    judged, wrong = ramp_judgements(tmp_path, node, "Roughness", mean_roughness, 32, 256)
    assert judged["agree"], summary(judged)
    assert not wrong["agree"], summary(wrong)


def ramp_judgements(tmp_path, node, socket, wrong, cycles_spp, mitsuba_spp):
    """``judge`` of Cycles against Mitsuba on ``ramp_panel_scene``, and against Mitsuba on the
    package with its panel material changed by ``wrong`` (a negative control)."""
    cycles, mitsuba = render_both(ramp_panel_scene(tmp_path, node, socket), tmp_path, 6, cycles_spp, mitsuba_spp, 4)
    scene_json = tmp_path / "pkg" / "scene.json"
    data = json.loads(scene_json.read_text())
    wrong(data["materials"]["RampMetal"])
    scene_json.write_text(json.dumps(data))
    return judge(cycles, mitsuba), judge(cycles, tagged_path(tmp_path / "pkg", mitsuba_spp))
