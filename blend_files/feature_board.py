"""The feature board: one scene with an object per supported feature, for ``python -m addon.bench``.

    python -m blend_files.feature_board [--out blend_files/boards/features.blend] [--resolution 256x144]

A grey floor (lit by a sun of Angle 5 deg and a rotated HDRI world, ``sky.exr`` at Strength 0.3)
carries a ball per material of ``material_board``'s ``BOARDS`` and ``NODE_BOARDS`` (the Principled
BSDF's features, the Glossy and Glass nodes' Multiscatter GGX, the Oren-Nayar Diffuse BSDF) and
upright cards for what needs UVs or a graph (an image texture, a Mix Shader with a textured factor,
an Add Shader, a tangent-space normal map on a Mix of a diffuse and a glossy BSDF).  The back wall carries a tile per light type, each lit from 0.6 m by its own light
(point and spot of radius 0.1, area square, rectangle, disk, ellipse), all hidden from the camera as
Blender makes them.  Each measured object has the custom property ``autoblend_feature`` naming its
feature; the floor is the sun's region and the sky above the wall the world's.

Left out on purpose: a smooth glass ball (``glass_principled_smooth``): its sun caustic on the floor
reaches a path tracer only through a BSDF ray that hits the 5 deg sun, and would make the floor's
region noise, not agreement (smooth glass is measured on the bundled scenes and the agreement
tests).  Camera features (depth of field, orthographic, border and resolution percentage) change the
whole frame: ``addon/bench.py`` applies them to this scene as variants.

The board is not part of the training set: ``trainer/data/trainset.py`` trains on the ``.blend``
files directly in ``blend_files/``, not in ``boards/``.
"""

import math
import pathlib
import sys

import bpy
import numpy as np

from blend_files import material_board as boards
from testing import blender_parts as parts

HERE = pathlib.Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "boards" / "features.blend"
SKIPPED = {"glass_principled_smooth"}  # see the module docstring
CARDS = ("image_texture", "mix_texture", "add", "normal_map")  # the upright cards' features
FEATURE = "autoblend_feature"
# (feature, light type, data fields): each shines on its own wall tile from 0.6 m.
LIGHTS = [
    ("point_sphere", "POINT", 40.0, {"shadow_soft_size": 0.1, "use_soft_falloff": False}),
    ("spot_sphere", "SPOT", 40.0, {"shadow_soft_size": 0.1, "use_soft_falloff": False,
                                   "spot_size": math.radians(70), "spot_blend": 0.3}),
    ("area_square", "AREA", 10.0, {"shape": "SQUARE", "size": 0.5}),
    ("area_rectangle", "AREA", 10.0, {"shape": "RECTANGLE", "size": 0.6, "size_y": 0.3}),
    ("area_disk", "AREA", 10.0, {"shape": "DISK", "size": 0.5}),
    ("area_ellipse", "AREA", 10.0, {"shape": "ELLIPSE", "size": 0.6, "size_y": 0.3}),
]


def build(width=256, height=144, out=DEFAULT_OUT):
    """Reset Blender, build the board and save it (with its textures beside it) to ``out``."""
    out = pathlib.Path(out).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    scene = parts.new_scene()
    scene.render.resolution_x, scene.render.resolution_y = int(width), int(height)
    grey = parts.diffuse("Grey", (0.5, 0.5, 0.5))
    _tag(parts.mesh_object(scene, "Floor", [(-4.5, -6.0, 0), (4.5, -6.0, 0), (4.5, 2.6, 0), (-4.5, 2.6, 0)],
                           [(0, 1, 2, 3)], grey), "sun")
    parts.mesh_object(scene, "Wall", [(-4.5, 2.6, 0), (4.5, 2.6, 0), (4.5, 2.6, 1.4), (-4.5, 2.6, 1.4)],
                      [(0, 1, 2, 3)], parts.diffuse("Wall", (0.6, 0.6, 0.6)))
    parts.camera(scene, (0.0, -6.0, 2.5), (72.5, 0, 0), lens=35.0)
    parts.light(scene, "SUN", "Sun", (0.0, 0.0, 5.0), 1.5, rotation_deg=(50, 0, -30), visible_camera=False,
                angle=math.radians(5.0))
    _world(scene, HERE / "sky.exr", rotation_deg=40.0, strength=0.3)
    _balls(scene)
    _cards(scene, out.parent)
    _light_tiles(scene)
    parts.save(out)
    return out


def _tag(obj, feature):
    obj[FEATURE] = feature
    return obj


def _world(scene, path, rotation_deg, strength):
    world = parts.environment_world(scene, path)
    tree = world.node_tree
    coords, mapping = tree.nodes.new("ShaderNodeTexCoord"), tree.nodes.new("ShaderNodeMapping")
    mapping.vector_type = "POINT"
    mapping.inputs["Rotation"].default_value = (0.0, 0.0, math.radians(rotation_deg))
    environment = next(n for n in tree.nodes if n.bl_idname == "ShaderNodeTexEnvironment")
    tree.links.new(coords.outputs["Generated"], mapping.inputs["Vector"])
    tree.links.new(mapping.outputs["Vector"], environment.inputs["Vector"])
    tree.nodes["Background"].inputs["Strength"].default_value = strength


def _balls(scene):
    names = [name for name in [*boards.BOARDS, *boards.NODE_BOARDS] if name not in SKIPPED]
    per_row = math.ceil(len(names) / 2)
    for i, name in enumerate(names):
        row, column = divmod(i, per_row)
        x = (column - (per_row - 1) / 2) * 0.85 + 0.42 * row
        material = boards.board_material(name)
        # 2 mm above the floor (coplanar faces, docs/conventions.md); flat-shaded.
        _tag(parts.sphere(scene, f"Ball_{name}", 0.3, (x, -0.7 + 1.1 * row, 0.302), material), name)


def _cards(scene, folder):
    ramps = _ramp_png(folder / "ramps.png")
    textured = _material("ImageTexture", "ShaderNodeBsdfDiffuse", {}, image=(ramps, "sRGB", "Color"))
    mixed = _mix(ramps)
    added = _add()
    for i, (feature, material) in enumerate([("image_texture", textured), ("mix_texture", mixed), ("add", added)]):
        x = -2.4 + 2.4 * i
        card = parts.mesh_object(scene, f"Card_{feature}", [(-0.35, 0, 0.05), (0.35, 0, 0.05), (0.35, 0, 0.75),
                                                            (-0.35, 0, 0.75)], [(0, 1, 2, 3)], material,
                                 location=(x, 1.6, 0.0), rotation_deg=(0, 0, 10 - 10 * i))
        card.data.uv_layers.new(name="UVMap").data.foreach_set("uv", [0, 0, 1, 0, 1, 1, 0, 1])
        _tag(card, feature)
    # Between the second and third cards: a Mix of a diffuse and a rough glossy BSDF sharing one
    # tangent-space Normal Map of bumps (UVs a quarter turn, so the tangent is not the card's x).
    bumps = _normal_mapped(_mix_of_two("NormalMap"), _bumps_png(folder / "bumps.png"))
    card = parts.mesh_object(scene, "Card_normal_map", [(-0.35, 0, 0.05), (0.35, 0, 0.05), (0.35, 0, 0.75),
                                                        (-0.35, 0, 0.75)], [(0, 1, 2, 3)], bumps,
                             location=(1.2, 1.6, 0.0), rotation_deg=(0, 0, -5))
    card.data.uv_layers.new(name="UVMap").data.foreach_set("uv", [1, 0, 1, 1, 0, 1, 0, 0])
    _tag(card, "normal_map")


def _mix_of_two(name):
    return _graph(name, "Mix", ("ShaderNodeBsdfDiffuse", {"Color": (0.7, 0.55, 0.4, 1.0)}),
                  ("ShaderNodeBsdfGlossy", {"Color": (0.8, 0.8, 0.8, 1.0), "Roughness": 0.35}), factor=0.5)


def _normal_mapped(material, path):
    """``material`` with one Normal Map node (tangent space, the image Non-Color) on every BSDF's Normal."""
    tree = material.node_tree
    texture = tree.nodes.new("ShaderNodeTexImage")
    texture.image = bpy.data.images.load(str(path))
    texture.image.colorspace_settings.name = "Non-Color"
    normal_map = tree.nodes.new("ShaderNodeNormalMap")
    tree.links.new(texture.outputs["Color"], normal_map.inputs["Color"])
    for node in [n for n in tree.nodes if n.bl_idname.startswith("ShaderNodeBsdf")]:
        tree.links.new(normal_map.outputs["Normal"], node.inputs["Normal"])
    return material


def _bumps_png(path):
    """A 64x64 8-bit tangent-space normal map of two sine waves along u and v (tilts up to 35 deg),
    smooth at the texel scale, encoded as (n + 1) / 2."""
    size = 64
    wave = 2.0 * np.pi * 2.0 * (np.arange(size) + 0.5) / size
    n = np.stack(np.broadcast_arrays(0.7 * np.sin(wave)[None, :], 0.7 * np.cos(wave)[:, None], 1.0), -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    rgba = np.ones((size, size, 4), np.float32)
    rgba[..., :3] = (n + 1.0) / 2.0
    return parts.write_image(path, rgba, "PNG")


def _material(name, idname, inputs, image=None):
    """A material of one BSDF node; ``image`` = (path, colour space, socket) feeds it a texture."""
    material = parts.bsdf_material(name, idname, **inputs)
    if image is not None:
        tree = material.node_tree
        path, space, socket = image
        texture = tree.nodes.new("ShaderNodeTexImage")
        texture.image = bpy.data.images.load(str(path))
        texture.image.colorspace_settings.name = space
        bsdf = next(n for n in tree.nodes if n.bl_idname == idname)
        tree.links.new(texture.outputs["Color"], bsdf.inputs[socket])
    return material


def _graph(name, kind, first, second, factor=None):
    """A material whose surface is a ``kind`` shader node ("Mix" or "Add") of two BSDF nodes given as
    (idname, inputs); ``factor`` is a Mix's Fac: a number or an image path (Non-Color)."""
    material = bpy.data.materials.new(name)
    tree = material.node_tree
    tree.nodes.clear()
    node = tree.nodes.new(f"ShaderNode{kind}Shader")
    for index, (idname, inputs) in enumerate([first, second]):
        bsdf = tree.nodes.new(idname)
        if "distribution" in bsdf.bl_rna.properties:
            bsdf.distribution = "MULTI_GGX"
        for socket, value in inputs.items():
            bsdf.inputs[socket].default_value = value
        tree.links.new(bsdf.outputs[0], node.inputs[index + (kind == "Mix")])
    if isinstance(factor, (int, float)):
        node.inputs["Fac"].default_value = factor
    elif factor is not None:
        texture = tree.nodes.new("ShaderNodeTexImage")
        texture.image = bpy.data.images.load(str(factor))
        texture.image.colorspace_settings.name = "Non-Color"
        tree.links.new(texture.outputs["Color"], node.inputs["Fac"])
    tree.links.new(node.outputs[0], tree.nodes.new("ShaderNodeOutputMaterial").inputs["Surface"])
    return material


def _mix(ramps):
    return _graph("MixTexture", "Mix", ("ShaderNodeBsdfDiffuse", {"Color": (0.9, 0.9, 0.9, 1.0)}),
                  ("ShaderNodeBsdfGlossy", {"Color": (0.8, 0.5, 0.2, 1.0), "Roughness": 0.4}), factor=ramps)


def _add():
    return _graph("Add", "Add", ("ShaderNodeBsdfDiffuse", {"Color": (0.2, 0.35, 0.5, 1.0)}),
                  ("ShaderNodeBsdfGlossy", {"Color": (0.5, 0.4, 0.3, 1.0), "Roughness": 0.3}))


def _ramp_png(path):
    """A 64x64 sRGB PNG of smooth ramps (red along u, blue along v): smooth at the texel scale, where
    Cycles' and Mitsuba's 8-bit interpolation orders agree (docs/conventions.md)."""
    size = 64
    ramp = (np.arange(size) + 0.5) / size
    rgba = np.ones((size, size, 4), np.float32)
    rgba[..., 0] = 0.1 + 0.8 * ramp[None, :]
    rgba[..., 1] = 0.45
    rgba[..., 2] = 0.1 + 0.8 * ramp[:, None] ** 2
    return parts.write_image(path, rgba, "PNG")


def _light_tiles(scene):
    tile = parts.diffuse("Tile", (0.75, 0.75, 0.75))
    for i, (feature, kind, power, fields) in enumerate(LIGHTS):
        x = (i - (len(LIGHTS) - 1) / 2) * 1.12
        # The tile 2 cm in front of the wall (not coplanar with it), facing the camera.
        _tag(parts.mesh_object(scene, f"Tile_{feature}", [(-0.4, 0, 0.3), (0.4, 0, 0.3), (0.4, 0, 1.1),
                                                           (-0.4, 0, 1.1)], [(0, 1, 2, 3)], tile,
                               location=(x, 2.58, 0.0)), feature)
        # Rotated 90 deg about X, a light's -Z axis points along +y: at the tile.
        parts.light(scene, kind, f"Light_{feature}", (x, 1.98, 0.7), power, rotation_deg=(90, 0, 0),
                    visible_camera=False, **fields)


def main(argv):
    import argparse
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(DEFAULT_OUT), help="the .blend file to write")
    parser.add_argument("--resolution", default="256x144", help="WxH")
    args = parser.parse_args(argv)
    width, height = (int(v) for v in args.resolution.lower().split("x"))
    print(build(width, height, args.out))


if __name__ == "__main__":
    main(sys.argv[1:])
