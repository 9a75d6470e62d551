"""Exporting Blender's Principled BSDF and point lights with a radius (``addon/export``)."""

import math

import numpy as np
import pytest

import bpy
from addon.core import scene_package as sp
from addon.export import ExportError, export_scene
from addon.export.gather import triangle_distance
from testing import blender_parts as parts
from testing import blender_scenes


def _export(scene, tmp_path):
    return sp.load_package(export_scene(scene, bpy.context.evaluated_depsgraph_get(), tmp_path / "pkg"))


def _cornell_with(tmp_path, make_material):
    """The Cornell scene with its block in the material ``make_material()`` (made after the reset)."""
    scene = blender_scenes.build("cornell", 16, tmp_path)
    bpy.data.objects["Block"].data.materials[0] = make_material()
    return scene


def test_default_principled_becomes_a_principled_material(tmp_path):
    scene = _cornell_with(tmp_path, lambda: bpy.data.materials.new("Default"))
    material = _export(scene, tmp_path).materials["Default"]
    assert material.type == "principled" and material.multiscatter
    assert (material.roughness, material.metallic, material.specular_ior_level) == (0.5, 0.0, 0.5)
    assert material.ior == pytest.approx(1.5) and material.specular_tint == (1.0, 1.0, 1.0)
    np.testing.assert_allclose(material.color, (0.8, 0.8, 0.8), rtol=1e-6)


def test_principled_settings_are_exported(tmp_path):
    def brass():
        material = parts.principled("Brass", **{"Base Color": (0.9, 0.6, 0.3, 1.0), "Metallic": 0.8,
                                                "Roughness": 0.3, "IOR": 1.45, "Specular IOR Level": 0.7,
                                                "Specular Tint": (1.0, 0.5, 0.25, 1.0)})
        material.node_tree.nodes["Principled BSDF"].distribution = "GGX"
        return material
    exported = _export(_cornell_with(tmp_path, brass), tmp_path).materials["Brass"]
    assert not exported.multiscatter
    np.testing.assert_allclose([exported.metallic, exported.roughness, exported.ior, exported.specular_ior_level],
                               [0.8, 0.3, 1.45, 0.7], rtol=1e-6)
    np.testing.assert_allclose(exported.specular_tint, (1.0, 0.5, 0.25), rtol=1e-6)


def test_diffuse_roughness_becomes_oren_nayar(tmp_path):
    scene = _cornell_with(tmp_path, lambda: parts.principled("Clay", **{"Diffuse Roughness": 0.7}))
    rough = parts.bsdf_material("Felt", "ShaderNodeBsdfDiffuse", Color=(0.3, 0.6, 0.8, 1.0), Roughness=0.4)
    bpy.data.objects["Walls"].data.materials[0] = rough
    materials = _export(scene, tmp_path).materials
    assert materials["Clay"].type == "principled" and materials["Clay"].diffuse_roughness == pytest.approx(0.7)
    felt = materials["Felt"]
    assert (felt.type, felt.metallic, felt.specular_ior_level) == ("principled", 0.0, 0.0)
    assert felt.diffuse_roughness == pytest.approx(0.4)
    np.testing.assert_allclose(felt.color, (0.3, 0.6, 0.8), rtol=1e-6)


@pytest.mark.parametrize("inputs, needle", [
    ({"Transmission Weight": 0.3, "Roughness": 0.0}, "its smooth glass lobe beside the diffuse and specular"),
    ({"Coat Weight": 0.5}, "Coat Roughness 0.03 (Blender's default is 0.03); at least 0.0316"),
    ({"Sheen Weight": 0.2}, "Sheen Weight = 0.2"),
    ({"Alpha": 0.5, "Emission Strength": 1.0}, "emits and has Alpha 0.5"),
    ({"Roughness": 0.0}, "Roughness 0; at least 0.0316"),
])
def test_unsupported_principled_settings_are_named(tmp_path, inputs, needle):
    scene = _cornell_with(tmp_path, lambda: parts.principled("Odd", **inputs))
    with pytest.raises(ExportError) as error:
        _export(scene, tmp_path)
    assert "material 'Odd'" in str(error.value) and needle in str(error.value)


def _point(scene, location, radius, soft_falloff, power=100.0):
    light = parts.light(scene, "POINT", "Bulb", location, power, shadow_soft_size=radius)
    light.data.use_soft_falloff = soft_falloff
    return light


def test_point_light_with_radius_is_a_sphere_light_of_cycles_power(tmp_path):
    scene = blender_scenes.build("cornell", 16, tmp_path)
    _point(scene, (0.2, -0.1, 1.5), 0.1, soft_falloff=False).visible_camera = False
    light = next(x for x in _export(scene, tmp_path).lights if x.name == "Bulb")
    assert light.type == "sphere" and light.radius == pytest.approx(0.1) and not light.visible_camera
    np.testing.assert_allclose(light.position, (0.2, -0.1, 1.5), rtol=1e-6)
    # Power = pi x sphere area x radiance.
    np.testing.assert_allclose(light.radiance, 100.0 / (math.pi * 4 * math.pi * 0.1 ** 2), rtol=1e-6)


def test_soft_falloff_is_a_sphere_only_far_from_geometry(tmp_path):
    scene = blender_scenes.build("cornell", 16, tmp_path)
    _point(scene, (0.0, -10.0, 1.0), 0.1, soft_falloff=True)  # 9 units in front of the box: 90 radii
    assert [x.type for x in _export(scene, tmp_path).lights if x.name == "Bulb"] == ["sphere"]
    # 1.5 before the box's open front, 1 from its edges' plane: sqrt(1.5^2 + 1^2) = 1.8 from them, 18 radii.
    bpy.data.objects["Bulb"].location = (0.0, -2.5, 1.0)
    with pytest.raises(ExportError, match=r"light 'Bulb': Soft Falloff is on and geometry lies 1.8 from it"):
        _export(scene, tmp_path)
    bpy.data.objects["Bulb"].data.use_soft_falloff = False
    assert [x.type for x in _export(scene, tmp_path).lights if x.name == "Bulb"] == ["sphere"]


def test_sphere_light_reaching_into_geometry_or_holding_the_camera_is_refused(tmp_path):
    """Cycles lights what lies inside a sphere light; the package's sphere is dark inside (seen on
    random scenes: a spot of radius 7.5 cm 5 cm below the ceiling, Cycles 3-14% brighter)."""
    scene = blender_scenes.build("cornell", 16, tmp_path)
    bulb = _point(scene, (0.3, 0.0, 1.85), 0.2, soft_falloff=False)  # the ceiling is 0.15 above it
    with pytest.raises(ExportError, match=r"light 'Bulb': its sphere \(radius 0.2\) reaches into geometry 0.15 "):
        _export(scene, tmp_path)
    bulb.location = (0.3, 0.0, 1.75)  # 0.25 below: the negative control
    assert [x.type for x in _export(scene, tmp_path).lights if x.name == "Bulb"] == ["sphere"]
    bulb.location, bulb.data.shadow_soft_size = scene.camera.location, 0.05
    with pytest.raises(ExportError, match=r"light 'Bulb': the camera is inside its sphere"):
        _export(scene, tmp_path)


def test_triangle_distance_is_the_nearest_point_of_the_triangles():
    """Against the nearest of 20,000 points spread over each triangle (barycentric grid of step
    1/200: a point of the triangle is at most 0.7% of its longest edge from the grid)."""
    rng = np.random.default_rng(4)
    steps = np.linspace(0.0, 1.0, 201)
    u, v = np.meshgrid(steps, steps)
    keep = u + v <= 1.0
    u, v = u[keep], v[keep]
    for _ in range(20):
        a, b, c = rng.normal(size=(3, 2, 3))
        point = rng.normal(size=3) * 2.0
        grid = np.concatenate([x + u[:, None] * (y - x) + v[:, None] * (z - x) for x, y, z in zip(a, b, c)])
        brute = np.linalg.norm(grid - point, axis=1).min()
        exact = triangle_distance(point, a, b, c)
        longest = max(np.linalg.norm(np.array([b - a, c - b, a - c]), axis=-1).max(), 1.0)
        assert exact <= brute + 1e-12 and brute - exact <= 0.01 * longest
    assert triangle_distance(np.zeros(3), *np.ones((3, 1, 3))) == pytest.approx(3 ** 0.5)  # a degenerate triangle


def test_factory_startup_scene_exports(tmp_path):
    package = _export(parts.factory_startup(), tmp_path)
    assert package.materials["Material"].type == "principled"
    (light,) = package.lights
    assert light.type == "sphere" and light.radius == pytest.approx(0.1) and not light.visible_camera
