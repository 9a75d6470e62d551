"""Exporter Blender scene -> scene package: geometry, instancing, lights, camera and the errors."""

import math

import numpy as np
import pytest

import bpy
from testing import blender_scenes
from addon.core import scene_package as sp
from addon.export import ExportError, export_scene
from addon.export.gather import mesh_arrays


def _export(scene, tmp_path, name="pkg"):
    return sp.load_package(export_scene(scene, bpy.context.evaluated_depsgraph_get(), tmp_path / name))


def _ply_fields(path):
    header = path.read_bytes().split(b"end_header")[0].decode()
    return [line.split()[-1] for line in header.splitlines() if line.startswith("property float")]


@pytest.mark.parametrize("name", list(blender_scenes.SCENES))
def test_every_test_scene_exports_and_loads(name, tmp_path):
    scene = blender_scenes.build(name, 32, tmp_path)
    package = _export(scene, tmp_path)
    assert package.camera.resolution == (32, 32) and package.shapes
    assert {s.material for s in package.shapes} <= set(package.materials)


def test_instances_share_one_mesh_and_modifiers_are_applied(tmp_path):
    scene = blender_scenes.build("cornell", 16, tmp_path)
    white = bpy.data.materials["White"]
    grid = blender_scenes.mesh_object(scene, "Grid", [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)], [(0, 1, 2, 3)], white)
    subdivide = grid.modifiers.new("Subdivide", "SUBSURF")
    subdivide.levels = subdivide.render_levels = 2
    copy = bpy.data.objects.new("Copy", bpy.data.objects["Block"].data)
    copy.location = (-0.4, -0.3, 0.0)
    scene.collection.objects.link(copy)
    package = _export(scene, tmp_path)
    by_name = {s.name: s for s in package.shapes}
    assert by_name["Copy"].mesh == by_name["Block"].mesh  # one PLY for a shared, unmodified mesh
    assert by_name["Copy"].to_world != by_name["Block"].to_world
    ply = (package.root / by_name["Grid"].mesh).read_bytes()
    assert b"element face 32" in ply  # 16 quads after two subdivision levels, triangulated


def test_smooth_shading_writes_blender_corner_normals(tmp_path):
    scene = blender_scenes.build("smooth", 16, tmp_path)
    package = _export(scene, tmp_path)
    meshes = {s.name: package.root / s.mesh for s in package.shapes}
    assert _ply_fields(meshes["Ball"])[3:6] == ["nx", "ny", "nz"]
    assert "nx" not in _ply_fields(meshes["Walls.0"])
    data, _ = mesh_arrays(bpy.data.objects["Ball"].evaluated_get(bpy.context.evaluated_depsgraph_get()).data)
    np.testing.assert_allclose(np.linalg.norm(data.normals, axis=1), 1.0, atol=1e-5)
    # An icosphere's smooth normal at a vertex points away from the centre.
    unit = data.positions / np.linalg.norm(data.positions, axis=1, keepdims=True)
    assert np.einsum("ij,ij->i", unit, data.normals).min() > 0.999


def test_textures_and_uvs_are_exported(tmp_path):
    scene = blender_scenes.build("textured", 16, tmp_path)
    package = _export(scene, tmp_path)
    color = package.materials["Checker"].color
    assert isinstance(color, sp.Texture) and color.colorspace == "srgb"
    assert (package.root / color.path).read_bytes() == (tmp_path / "checker.png").read_bytes()
    panel = next(s for s in package.shapes if s.name == "Panel")
    assert _ply_fields(package.root / panel.mesh)[-2:] == ["u", "v"]


def test_objects_fighting_in_one_plane_are_warned_about(tmp_path):
    """A panel laid on the Cornell box's floor, facing up like it (the water_pool defect): the export
    goes on and names both objects; the same panel 1 mm above the floor is no defect."""
    scene = blender_scenes.build("cornell", 16, tmp_path)
    depsgraph, clean = bpy.context.evaluated_depsgraph_get(), []
    export_scene(scene, depsgraph, tmp_path / "clean", warnings=clean)
    floor = next(o for o in scene.objects if o.type == "MESH" and o.name.startswith("Walls"))
    white = bpy.data.materials["White"]
    rug = blender_scenes.mesh_object(scene, "Rug", [(-0.3, -0.3, 0), (0.3, -0.3, 0), (0.3, 0.3, 0), (-0.3, 0.3, 0)],
                                     [(0, 1, 2, 3)], white)
    fighting = []
    export_scene(scene, bpy.context.evaluated_depsgraph_get(), tmp_path / "fighting", warnings=fighting)
    rug.location.z = 1e-3
    lifted = []
    export_scene(scene, bpy.context.evaluated_depsgraph_get(), tmp_path / "lifted", warnings=lifted)
    assert clean == [] and lifted == []
    assert len(fighting) == 1 and "'Rug'" in fighting[0] and floor.name in fighting[0], fighting
    assert "(0.36 square units)" in fighting[0]


def test_hidden_objects_and_dark_lights_are_left_out(tmp_path):
    scene = blender_scenes.build("cornell", 16, tmp_path)
    bpy.data.objects["Block"].hide_render = True
    blender_scenes.light(scene, "POINT", "Off", (0, 0, 1), 0.0, shadow_soft_size=0.0)
    package = _export(scene, tmp_path)
    assert "Block" not in {s.name for s in package.shapes}
    assert [light.name for light in package.lights] == ["Key"]


def test_light_power_becomes_radiance_and_intensity(tmp_path):
    scene = blender_scenes.build("point_spot", 16, tmp_path)
    key = blender_scenes.light(scene, "AREA", "Key", (0, 0, 1.9), 50.0, size=0.4, size_y=0.2, shape="RECTANGLE")
    key.scale = (2.0, 1.0, 1.0)
    package = _export(scene, tmp_path)
    lights = {light.name: light for light in package.lights}
    area = 0.8 * 0.2  # the object scale enlarges the light, Blender keeps its power
    np.testing.assert_allclose(lights["Key"].radiance, 50.0 / (math.pi * area), rtol=1e-6)
    np.testing.assert_allclose(lights["Bulb"].intensity, np.array([1.0, 0.9, 0.7]) * 60.0 / (4 * math.pi), rtol=1e-6)
    assert lights["Spot"].cutoff_deg == pytest.approx(25.0)
    assert lights["Spot"].beam_width_deg == pytest.approx(lights["Spot"].cutoff_deg, abs=1e-4)  # blend 0


def test_light_camera_visibility_is_exported_and_other_switches_are_refused(tmp_path):
    scene = blender_scenes.build("hidden_light", 16, tmp_path)
    assert [light.visible_camera for light in _export(scene, tmp_path).lights] == [False]
    bpy.data.objects["Panel"].visible_glossy = False
    blender_scenes.light(scene, "POINT", "Unshadowed", (0, 0, 1), 10.0, shadow_soft_size=0.0, use_shadow=False)
    scene.world.cycles_visibility.camera = False
    with pytest.raises(ExportError) as error:
        _export(scene, tmp_path, "refused")
    for needle in ("light 'Panel': ray visibility visible_glossy off", "'Unshadowed' casts no shadows",
                   "world 'World': ray visibility camera off"):
        assert needle in str(error.value)


def test_camera_sensor_fit_and_resolution(tmp_path):
    scene = blender_scenes.build("cornell", 16, tmp_path)
    scene.render.resolution_x, scene.render.resolution_percentage = 40, 50
    camera = scene.camera.data
    camera.sensor_fit, camera.sensor_height, camera.lens = "VERTICAL", 24.0, 50.0
    scene.camera.scale = (3.0, 3.0, 3.0)  # a camera's scale does not change its image
    package = _export(scene, tmp_path)
    assert package.camera.resolution == (20, 8) and package.camera.fov_axis == "y"
    assert package.camera.fov_deg == pytest.approx(math.degrees(2 * math.atan(12.0 / 50.0)))
    np.testing.assert_allclose(np.linalg.norm(np.array(package.camera.to_world)[:3, :3], axis=0), 1.0)


def test_principled_pure_diffuse_is_accepted(tmp_path):
    scene = blender_scenes.build("cornell", 16, tmp_path)
    material = blender_scenes.bsdf_material("Matte", "ShaderNodeBsdfPrincipled", **{
        "Base Color": (0.2, 0.4, 0.6, 1.0), "Specular IOR Level": 0.0})
    bpy.data.objects["Block"].data.materials[0] = material
    package = _export(scene, tmp_path)
    assert package.materials["Matte"].type == "diffuse"
    np.testing.assert_allclose(package.materials["Matte"].color, (0.2, 0.4, 0.6), rtol=1e-6)


def test_new_glass_and_glossy_nodes_export_with_their_default_distribution(tmp_path):
    """A Glass or Glossy node as Blender creates it (Multiscatter GGX) is exported as such; GGX is
    kept apart, and a smooth lobe is a delta lobe whatever its distribution."""
    scene = blender_scenes.build("cornell", 16, tmp_path)
    for name, idname in (("Frosted", "ShaderNodeBsdfGlass"), ("Satin", "ShaderNodeBsdfGlossy")):
        material = bpy.data.materials.new(name)
        node = material.node_tree.nodes.new(idname)
        node.inputs["Roughness"].default_value = 0.4
        material.node_tree.links.new(node.outputs[0], material.node_tree.nodes["Material Output"].inputs["Surface"])
    bpy.data.materials["Satin"].node_tree.nodes["Glossy BSDF"].distribution = "GGX"
    bpy.data.objects["Block"].data.materials[0] = bpy.data.materials["Frosted"]
    blender_scenes.box(scene, "Panel", (0.5, 0.05, 0.5), (-0.4, 0.5, 0.3), bpy.data.materials["Satin"])
    assert bpy.data.materials["Frosted"].node_tree.nodes["Glass BSDF"].distribution == "MULTI_GGX"
    package = _export(scene, tmp_path)
    frosted, satin = package.materials["Frosted"], package.materials["Satin"]
    assert (frosted.type, frosted.multiscatter, frosted.roughness) == ("dielectric", True, pytest.approx(0.4))
    assert (satin.type, satin.multiscatter) == ("conductor", False)


def test_one_error_lists_every_unsupported_item(tmp_path):
    scene = blender_scenes.build("mirror", 16, tmp_path)
    bpy.data.materials["Mirror"].node_tree.nodes["Glossy BSDF"].distribution = "BECKMANN"
    bpy.data.materials["Mirror"].node_tree.nodes["Glossy BSDF"].inputs["Roughness"].default_value = 0.3
    mixed = bpy.data.materials.new("Mixed")
    tree = mixed.node_tree
    mix = tree.nodes.new("ShaderNodeMixShader")
    tree.links.new(mix.outputs[0], tree.nodes["Material Output"].inputs["Surface"])
    bpy.data.objects["Block"].data.materials[0] = mixed
    blender_scenes.light(scene, "POINT", "Soft", (0, 0, 1), 10.0, shadow_soft_size=0.1)
    scene.camera.data.dof.use_dof = True
    scene.camera.data.dof.aperture_blades = 6
    with pytest.raises(ExportError) as error:
        _export(scene, tmp_path)
    message = str(error.value)
    for needle in ("'Mirror'", "BECKMANN", "'Mixed'", "objects Block", "empty Shader input",
                   "light 'Soft'", "radius", "6-bladed aperture"):
        assert needle in message
    assert not (tmp_path / "pkg").exists()
