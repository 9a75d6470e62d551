"""Tiny Blender test scenes built with bpy: a Cornell box and variants that exercise one feature each.

``build(name, resolution, tmp_dir)`` empties the Blender session, builds the scene named ``name``
(one of ``SCENES``) and returns it.  Every scene is a few hundred triangles lit so that 32x32 pixels
converge in a fraction of a second per hundred samples.  Files the scene needs (a texture, an
environment map) are written into ``tmp_dir``.
"""

import math
import pathlib

import bpy
import numpy as np

from testing.blender_parts import (bsdf_material, box, camera, cornell_box, diffuse, environment_world, light,
                                   mesh_object, new_scene, sphere, world_color, write_image)


def build(name, resolution=32, tmp_dir=None):
    """Reset Blender and build scene ``name`` at ``resolution`` x ``resolution`` pixels."""
    if name not in SCENES:
        raise ValueError(f"unknown test scene {name!r}; known: {', '.join(SCENES)}")
    scene = new_scene(resolution)
    SCENES[name](scene, pathlib.Path(tmp_dir) if tmp_dir else None)
    return scene


def cornell(scene, tmp_dir=None, light_power=40.0):
    """Open-front box 2 x 2 x 2 (floor z=0), red left / green right walls, square ceiling light."""
    return cornell_box(scene, light_power, light_size=0.6)


def scene_cornell(scene, tmp_dir):
    white = cornell(scene)
    box(scene, "Block", (0.6, 0.6, 1.2), (0.35, 0.3, 0.6), white, rotation_deg=(0, 0, 20))


def scene_glass(scene, tmp_dir):
    cornell(scene)
    glass = bsdf_material("Glass", "ShaderNodeBsdfGlass", IOR=1.5, Roughness=0.0)
    sphere(scene, "Ball", 0.45, (0.0, 0.0, 0.45), glass, smooth=False, subdivisions=2)


def scene_mirror(scene, tmp_dir):
    white = cornell(scene)
    mirror = bsdf_material("Mirror", "ShaderNodeBsdfGlossy", Color=(0.9, 0.9, 0.9, 1.0), Roughness=0.0)
    box(scene, "Mirror", (0.8, 0.05, 1.4), (-0.3, 0.6, 0.7), mirror, rotation_deg=(0, 0, -25))
    box(scene, "Block", (0.4, 0.4, 0.4), (0.4, -0.2, 0.2), white)


def scene_rough_metal(scene, tmp_dir):
    cornell(scene)
    metal = bsdf_material("Metal", "ShaderNodeBsdfGlossy", Color=(0.9, 0.6, 0.3, 1.0), Roughness=0.4)
    sphere(scene, "Ball", 0.5, (0.0, 0.1, 0.5), metal, smooth=True, subdivisions=2)


def scene_smooth(scene, tmp_dir):
    white = cornell(scene)
    # Smooth shading of a coarse (80-face) icosphere, whose shadow terminator Cycles lit brighter
    # than Mitsuba until render_cycles turned Cycles' terminator offsets off (docs/conventions.md).
    sphere(scene, "Ball", 0.55, (0.0, 0.1, 0.55), white, smooth=True, subdivisions=2)


def scene_textured(scene, tmp_dir):
    cornell(scene)
    path = checker_png(tmp_dir / "checker.png")
    material = bpy.data.materials.new("Checker")
    tree = material.node_tree
    tree.nodes.clear()
    texture = tree.nodes.new("ShaderNodeTexImage")
    texture.image = bpy.data.images.load(str(path))
    texture.image.colorspace_settings.name = "sRGB"
    bsdf = tree.nodes.new("ShaderNodeBsdfDiffuse")
    output = tree.nodes.new("ShaderNodeOutputMaterial")
    tree.links.new(texture.outputs["Color"], bsdf.inputs["Color"])
    tree.links.new(bsdf.outputs[0], output.inputs["Surface"])
    # A quad facing the camera with UVs over the whole image: a misread u or v flips the pattern.
    quad = mesh_object(scene, "Panel", [(-0.8, 0.9, 0.2), (0.8, 0.9, 0.2), (0.8, 0.9, 1.8), (-0.8, 0.9, 1.8)],
                       [(0, 1, 2, 3)], material)
    uv = quad.data.uv_layers.new(name="UVMap")
    uv.data.foreach_set("uv", [0, 0, 1, 0, 1, 1, 0, 1])


def scene_mix(scene, tmp_dir):
    """Mix Shaders: a block half diffuse, half rough Multiscatter glossy (Fac 0.35), and a quad whose
    Fac is a Non-Color image (the ramps of ``checker_png``: Cycles takes a colour's luminance)."""
    cornell(scene)
    block = bpy.data.materials.new("HalfGlossy")
    tree = block.node_tree
    tree.nodes.clear()
    mix = tree.nodes.new("ShaderNodeMixShader")
    mix.inputs["Fac"].default_value = 0.35
    matte = tree.nodes.new("ShaderNodeBsdfDiffuse")
    matte.inputs["Color"].default_value = (0.8, 0.3, 0.2, 1.0)
    shiny = tree.nodes.new("ShaderNodeBsdfGlossy")
    shiny.inputs["Color"].default_value, shiny.inputs["Roughness"].default_value = (0.9, 0.9, 0.7, 1.0), 0.4
    tree.links.new(matte.outputs[0], mix.inputs[1])
    tree.links.new(shiny.outputs[0], mix.inputs[2])
    tree.links.new(mix.outputs[0], tree.nodes.new("ShaderNodeOutputMaterial").inputs["Surface"])
    box(scene, "Block", (0.6, 0.6, 0.6), (-0.35, -0.1, 0.302), block, rotation_deg=(0, 0, 25))
    masked = bpy.data.materials.new("Masked")
    tree = masked.node_tree
    tree.nodes.clear()
    texture = tree.nodes.new("ShaderNodeTexImage")
    texture.image = bpy.data.images.load(str(checker_png(tmp_dir / "mask.png")))
    texture.image.colorspace_settings.name = "Non-Color"
    mix = tree.nodes.new("ShaderNodeMixShader")
    white, blue = (tree.nodes.new("ShaderNodeBsdfDiffuse") for _ in range(2))
    white.inputs["Color"].default_value, blue.inputs["Color"].default_value = (0.9, 0.9, 0.9, 1.0), (0.1, 0.2, 0.8, 1.0)
    tree.links.new(texture.outputs["Color"], mix.inputs["Fac"])
    tree.links.new(white.outputs[0], mix.inputs[1])
    tree.links.new(blue.outputs[0], mix.inputs[2])
    tree.links.new(mix.outputs[0], tree.nodes.new("ShaderNodeOutputMaterial").inputs["Surface"])
    quad = mesh_object(scene, "Panel", [(0.0, 0.9, 0.2), (0.9, 0.9, 0.2), (0.9, 0.9, 1.6), (0.0, 0.9, 1.6)],
                       [(0, 1, 2, 3)], masked)
    uv = quad.data.uv_layers.new(name="UVMap")
    uv.data.foreach_set("uv", [0, 0, 1, 0, 1, 1, 0, 1])


def checker_png(path):
    """A 64x64 sRGB PNG of smooth, asymmetric ramps: red grows along u, blue along v.

    Smooth at the texel scale (before ``autoblend_image`` decoded sRGB after the lookup as Cycles
    does, sharp texel-scale edges differed: an 8x8 checker -4.5%); a flipped u or v reverses a ramp.
    """
    size = 64
    ramp = (np.arange(size) + 0.5) / size
    rgba = np.ones((size, size, 4), np.float32)
    rgba[..., 0] = 0.1 + 0.8 * ramp[None, :]          # along u (columns)
    rgba[..., 1] = 0.5
    rgba[..., 2] = 0.1 + 0.8 * ramp[:, None] ** 2     # along v (Blender rows go bottom-up)
    return write_image(path, rgba, "PNG")


def scene_envmap(scene, tmp_dir):
    """Objects outdoors under an asymmetric equirectangular sky: tests the map's orientation."""
    white = diffuse("White", (0.8, 0.8, 0.8))
    mesh_object(scene, "Ground", [(-3, -3, 0), (3, -3, 0), (3, 3, 0), (-3, 3, 0)], [(0, 1, 2, 3)], white)
    sphere(scene, "Ball", 0.5, (0.0, 0.0, 0.5), white, smooth=True, subdivisions=2)
    camera(scene, (0, -4.0, 1.2), (85, 0, 0), lens=30.0)
    environment_world(scene, sky_exr(tmp_dir / "sky.exr"))


def sky_exr(path, width=128, height=64):
    """An equirectangular map whose colour depends on the azimuth only (+X red, +Y green).

    Mitsuba's envmap places texel rows at v * (height - 1), Blender at v * height - 0.5: any
    variation with elevation shifts by half a texel between them (1.1% on this map's first
    version, docs/conventions.md).  Azimuth alone still exposes a wrong up axis or a mirrored u.
    """
    phi = (0.5 - (np.arange(width) + 0.5) / width) * 2 * np.pi  # Blender: u = 0.5 - atan2(y, x) / 2pi
    rgba = np.ones((height, width, 4), np.float32)
    rgba[..., 0] = 0.05 + 1.2 * np.clip(np.cos(phi), 0, None)[None, :] ** 2
    rgba[..., 1] = 0.05 + 1.2 * np.clip(np.sin(phi), 0, None)[None, :] ** 2
    rgba[..., 2] = 0.3
    return write_image(path, rgba, "OPEN_EXR")


def scene_point_spot(scene, tmp_dir):
    white = cornell(scene, light_power=0.0)
    box(scene, "Block", (0.5, 0.5, 0.5), (0.3, 0.2, 0.25), white)
    light(scene, "POINT", "Bulb", (-0.4, -0.2, 1.6), 60.0, shadow_soft_size=0.0, color=(1.0, 0.9, 0.7))
    light(scene, "SPOT", "Spot", (0.5, -0.5, 1.8), 80.0, rotation_deg=(25, 10, 0), shadow_soft_size=0.0,
          spot_size=math.radians(50), spot_blend=0.0)


def scene_emitter_in_glass(scene, tmp_dir):
    """An area light inside a closed glass cube (IOR 1.5), shining down through it onto the floor:
    Mitsuba's Radiance mode divided what leaves the glass by 1.5^2, Cycles does not (2.25x in
    every region before the fix, docs/conventions.md).  The camera sees the light's dark back,
    not its face, whose few bright pixels would make the image mean noisy."""
    cornell(scene, light_power=0.0)
    glass = bsdf_material("Glass", "ShaderNodeBsdfGlass", IOR=1.5, Roughness=0.0)
    box(scene, "Case", (0.9, 0.9, 0.9), (0.0, 0.0, 0.8), glass)
    light(scene, "AREA", "Inner", (0.0, 0.0, 0.9), 30.0, size=0.5)


def scene_water_sheet(scene, tmp_dir):
    """A floor under one open water sheet (IOR 1.33) in a sky: light reaches the floor through the
    sheet and around it, and the camera sees it through the sheet (region ratios 0.8-1.2 before
    the dielectric convention was fixed)."""
    white = diffuse("White", (0.8, 0.8, 0.8))
    mesh_object(scene, "Floor", [(-2, -2, 0), (2, -2, 0), (2, 2, 0), (-2, 2, 0)], [(0, 1, 2, 3)], white)
    water = bsdf_material("Water", "ShaderNodeBsdfGlass", IOR=1.33, Roughness=0.0)
    mesh_object(scene, "Sheet", [(-1, -1, 0.5), (1, -1, 0.5), (1, 1, 0.5), (-1, 1, 0.5)], [(0, 1, 2, 3)], water)
    camera(scene, (0, -2.5, 3.0), (40, 0, 0), lens=30.0)
    world_color(scene, (0.5, 0.6, 0.7))


def scene_hidden_light(scene, tmp_dir):
    """An area light facing the camera with ``visible_camera`` off (Blender's default): Cycles shows
    the wall behind it to the camera, and the light itself in the glass ball and the mirror."""
    cornell(scene, light_power=0.0)
    light(scene, "AREA", "Panel", (0.0, 0.3, 1.3), 30.0, rotation_deg=(-70, 0, 0), size=0.6,
          visible_camera=False)
    glass = bsdf_material("Glass", "ShaderNodeBsdfGlass", IOR=1.5, Roughness=0.0)
    sphere(scene, "Ball", 0.35, (0.35, -0.2, 0.35), glass, smooth=False, subdivisions=2)
    mirror = bsdf_material("Mirror", "ShaderNodeBsdfGlossy", Color=(0.9, 0.9, 0.9, 1.0), Roughness=0.0)
    box(scene, "Mirror", (0.05, 0.8, 1.2), (-0.9, 0.0, 0.8), mirror, rotation_deg=(0, 0, -20))


SCENES = {
    "cornell": scene_cornell,
    "glass": scene_glass,
    "mirror": scene_mirror,
    "rough_metal": scene_rough_metal,
    "smooth": scene_smooth,
    "textured": scene_textured,
    "mix": scene_mix,
    "envmap": scene_envmap,
    "point_spot": scene_point_spot,
    "emitter_in_glass": scene_emitter_in_glass,
    "water_sheet": scene_water_sheet,
    "hidden_light": scene_hidden_light,
}
